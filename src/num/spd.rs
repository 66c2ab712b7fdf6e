//! Solving small dense symmetric positive-definite systems A x = b by Cholesky
//! factorisation (A = L Lᵀ, then two triangular solves; no inverse).
//!
//! The controllers solve one such system per batch (ridge weights, n = 17…55; window
//! normal equations, n ≈ 20) within a budget of a few microseconds. nalgebra's
//! `Cholesky` (used elsewhere, and the reference in the tests) builds a column view for
//! every multiply-add pass, which costs about five instructions per multiply-add at these
//! sizes; this row-oriented version on a flat buffer runs the inner products as plain
//! slice loops that the compiler vectorises.

/// Solves A x = b in place for SPD `a` (row-major n × n, only the lower triangle is
/// read; overwritten by L) and `b` (overwritten by x). Returns `false`, leaving `b`
/// unspecified, when A is not numerically positive definite.
pub fn solve_spd_in_place(a: &mut [f64], b: &mut [f64]) -> bool {
    let n = b.len();
    let mut inv = [0.0f64; 64];
    let mut inv_heap = Vec::new();
    let inv: &mut [f64] = if n <= inv.len() {
        &mut inv[..n]
    } else {
        inv_heap.resize(n, 0.0);
        &mut inv_heap
    };
    if !factor_spd_in_place(a, inv) {
        return false;
    }
    solve_factored(a, inv, b);
    true
}

/// The Cholesky factor of SPD `a` (row-major n × n, lower triangle read) in place: L in
/// the lower triangle and the reciprocals of its diagonal in `inv` (length n). `false`
/// when A is not numerically positive definite. [`solve_factored`] then solves with it,
/// as many times as needed.
pub fn factor_spd_in_place(a: &mut [f64], inv: &mut [f64]) -> bool {
    let n = inv.len();
    assert_eq!(a.len(), n * n, "A must be n × n");
    // L[i][j] = (A[i][j] − Σ_{k<j} L[i][k] L[j][k]) / L[j][j], with the
    // reciprocals of the diagonal kept (a multiply instead of a divide per entry).
    // Column by column: once L[j][j] is known, every L[i][j] below it is an independent
    // inner product of two finished row prefixes (row by row, each entry waited for the
    // one before it: a chain of n²/2 dot-product latencies; this order computes the same
    // values, bit for bit, 20–40 % faster at n = 17…20).
    for j in 0..n {
        let (done, rest) = a.split_at_mut((j + 1) * n);
        let row_j = &mut done[j * n..];
        let d = row_j[j] - dot(&row_j[..j], &row_j[..j]);
        if !(d > 0.0 && d.is_finite()) {
            return false;
        }
        let l = d.sqrt();
        row_j[j] = l;
        inv[j] = 1.0 / l;
        let row_j = &row_j[..j];
        for row_i in rest.chunks_exact_mut(n) {
            let s = dot(&row_i[..j], row_j);
            row_i[j] = (row_i[j] - s) * inv[j];
        }
    }
    true
}

/// Solves L Lᵀ x = b in place with the factor of [`factor_spd_in_place`].
pub fn solve_factored(l: &[f64], inv: &[f64], b: &mut [f64]) {
    let n = inv.len();
    assert_eq!(b.len(), n, "b must have n entries");
    // L y = b.
    for i in 0..n {
        let s = dot(&l[i * n..i * n + i], &b[..i]);
        b[i] = (b[i] - s) * inv[i];
    }
    // Lᵀ x = y, column-oriented: once x_i is known, remove it from the rows above.
    for i in (0..n).rev() {
        b[i] *= inv[i];
        let xi = b[i];
        let row = &l[i * n..i * n + i];
        for (bk, &li) in b[..i].iter_mut().zip(row) {
            *bk -= li * xi;
        }
    }
}

/// Σ x_k y_k over the common length, with four independent accumulators (vectorisable).
#[inline(always)]
pub fn dot(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len().min(y.len());
    let (x, y) = (&x[..n], &y[..n]);
    let (xc, yc) = (x.chunks_exact(4), y.chunks_exact(4));
    let tail: f64 = xc
        .remainder()
        .iter()
        .zip(yc.remainder())
        .map(|(a, b)| a * b)
        .sum();
    let mut acc = [0.0f64; 4];
    for (a, b) in xc.zip(yc) {
        acc[0] += a[0] * b[0];
        acc[1] += a[1] * b[1];
        acc[2] += a[2] * b[2];
        acc[3] += a[3] * b[3];
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// [`dot`] of four vectors with one: `[dot(x[0], y), …, dot(x[3], y)]`, bit for bit, in
/// one pass that loads each element of `y` once and keeps sixteen independent sums (a
/// product Qᵀb of a thin matrix runs at about twice the speed of one [`dot`] per column).
#[inline]
pub fn dot4(x: [&[f64]; 4], y: &[f64]) -> [f64; 4] {
    let n = x.iter().fold(y.len(), |n, xi| n.min(xi.len()));
    let y = &y[..n];
    let x = x.map(|xi| &xi[..n]);
    let full = n / 4 * 4;
    let mut acc = [[0.0f64; 4]; 4];
    for (i, yc) in y[..full].chunks_exact(4).enumerate() {
        for (a, xi) in acc.iter_mut().zip(&x) {
            let xc = &xi[4 * i..4 * i + 4];
            a[0] += xc[0] * yc[0];
            a[1] += xc[1] * yc[1];
            a[2] += xc[2] * yc[2];
            a[3] += xc[3] * yc[3];
        }
    }
    let mut out = [0.0; 4];
    for ((o, a), xi) in out.iter_mut().zip(&acc).zip(&x) {
        let tail: f64 = xi[full..].iter().zip(&y[full..]).map(|(a, b)| a * b).sum();
        *o = (a[0] + a[1]) + (a[2] + a[3]) + tail;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn agrees_with_nalgebra(n in 1usize..40, seed in 0u64..500) {
            let mut s = seed.wrapping_add(1);
            let mut rnd = || { s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407); ((s >> 11) as f64 / (1u64 << 53) as f64) - 0.5 };
            let m = DMatrix::from_fn(n + 3, n, |_, _| rnd());
            let a = m.transpose() * &m + DMatrix::identity(n, n) * 1e-3;
            let b = DVector::from_fn(n, |_, _| rnd());
            let expect = a.clone().cholesky().unwrap().solve(&b);
            let mut flat: Vec<f64> = (0..n * n).map(|k| a[(k / n, k % n)]).collect();
            let mut x: Vec<f64> = b.iter().copied().collect();
            prop_assert!(solve_spd_in_place(&mut flat, &mut x));
            for i in 0..n {
                prop_assert!((x[i] - expect[i]).abs() <= 1e-8 * (1.0 + expect.amax()));
            }
        }
    }

    proptest! {
        #[test]
        fn four_dots_at_once_equal_one_at_a_time_bit_for_bit(n in 0usize..40, seed in 0u64..200) {
            let mut s = seed.wrapping_add(3);
            let mut rnd = || { s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407); ((s >> 11) as f64 / (1u64 << 53) as f64) - 0.5 };
            let xs: Vec<Vec<f64>> = (0..4).map(|_| (0..n).map(|_| rnd()).collect()).collect();
            let y: Vec<f64> = (0..n).map(|_| rnd()).collect();
            let four = dot4([&xs[0], &xs[1], &xs[2], &xs[3]], &y);
            for (f, x) in four.iter().zip(&xs) {
                prop_assert_eq!(f.to_bits(), dot(x, &y).to_bits());
            }
        }
    }

    #[test]
    fn rejects_indefinite() {
        let mut a = vec![1.0, 2.0, 2.0, 1.0];
        let mut b = vec![1.0, 1.0];
        assert!(!solve_spd_in_place(&mut a, &mut b));
    }
}
