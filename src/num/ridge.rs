//! Ridge regression, solved recursively as data arrives (paper Eq. 5 and 27):
//! w = argmin Σ_k (y_k − wᵀφ_k)² + λ‖w‖².
//!
//! [`RecursiveRidge`] keeps the normal equations (Σφφᵀ, Σφy) and solves (Σφφᵀ + λI) w =
//! Σφy by Cholesky when asked: the same estimator as recursive least squares started from
//! the ridge solution, at O(n²) per sample plus one O(n³/3) factorisation per solve.
//! [`Rls`] is the textbook recursion (gain and covariance updated by rank one per sample),
//! kept as the reference the fast form is tested against. An optional forgetting factor
//! ρ ≤ 1 down-weights old data (ρ = 1: the paper's estimator).

use nalgebra::{Cholesky, DMatrix, DVector, Dyn};

/// Normal-equation ridge regression, updated sample by sample or batch by batch.
#[derive(Debug, Clone)]
pub struct RecursiveRidge {
    lambda: f64,
    a: DMatrix<f64>,
    b: DVector<f64>,
    samples: u64,
}

impl RecursiveRidge {
    /// `n` features, ridge factor `lambda` > 0.
    pub fn new(n: usize, lambda: f64) -> RecursiveRidge {
        RecursiveRidge {
            lambda,
            a: DMatrix::zeros(n, n),
            b: DVector::zeros(n),
            samples: 0,
        }
    }

    /// Number of features.
    pub fn len(&self) -> usize {
        self.b.len()
    }

    /// Whether there are no features.
    pub fn is_empty(&self) -> bool {
        self.b.is_empty()
    }

    /// Samples added so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// The ridge factor λ.
    pub fn lambda(&self) -> f64 {
        self.lambda
    }

    /// Multiplies all past data by `rho` (exponential forgetting; 1 = keep everything).
    pub fn forget(&mut self, rho: f64) {
        if rho != 1.0 {
            self.a *= rho;
            self.b *= rho;
        }
    }

    /// Adds one sample (only the lower triangle of Σφφᵀ is accumulated).
    pub fn add(&mut self, phi: &[f64], y: f64) {
        let n = self.b.len();
        debug_assert_eq!(phi.len(), n);
        for j in 0..n {
            let pj = phi[j];
            if pj == 0.0 {
                continue;
            }
            let col = &mut self.a.column_mut(j);
            for i in j..n {
                col[i] += phi[i] * pj;
            }
            self.b[j] += pj * y;
        }
        self.samples += 1;
    }

    /// Adds the rows of `phi` (one sample per row) with targets `y`.
    pub fn add_batch(&mut self, phi: &DMatrix<f64>, y: &[f64]) {
        debug_assert_eq!(phi.nrows(), y.len());
        // Σφφᵀ += ΦᵀΦ, Σφy += Φᵀy (full products; the lower triangle is what is read).
        self.a.gemm_tr(1.0, phi, phi, 1.0);
        self.b
            .gemv_tr(1.0, phi, &DVector::from_column_slice(y), 1.0);
        self.samples += y.len() as u64;
    }

    /// The Cholesky factor of Σφφᵀ + λI, or `None` if it is not positive definite.
    pub fn factor(&self) -> Option<Cholesky<f64, Dyn>> {
        let n = self.b.len();
        let mut m = self.a.clone();
        for j in 0..n {
            m[(j, j)] += self.lambda;
            for i in 0..j {
                m[(i, j)] = m[(j, i)];
            }
        }
        Cholesky::new(m)
    }

    /// The ridge weights: (Σφφᵀ + λI) w = Σφy by Cholesky.
    pub fn solve(&self) -> Option<DVector<f64>> {
        let (mut a, mut w) = (Vec::new(), Vec::new());
        self.solve_into(&mut a, &mut w)
            .then(|| DVector::from_vec(w))
    }

    /// [`RecursiveRidge::solve`] into `w`, with `scratch` for the factorisation (both
    /// resized; nothing is allocated once they have the size). `false` when the system is
    /// not positive definite (`w` is then unspecified).
    pub fn solve_into(&self, scratch: &mut Vec<f64>, w: &mut Vec<f64>) -> bool {
        let n = self.b.len();
        scratch.clear();
        scratch.resize(n * n, 0.0);
        for i in 0..n {
            for j in 0..=i {
                scratch[i * n + j] = self.a[(i, j)];
            }
            scratch[i * n + i] += self.lambda;
        }
        w.clear();
        w.extend_from_slice(self.b.as_slice());
        super::spd::solve_spd_in_place(scratch, w)
    }
}

/// Textbook recursive least squares from the ridge prior (w = 0, P = I/λ).
#[derive(Debug, Clone)]
pub struct Rls {
    p: DMatrix<f64>,
    w: DVector<f64>,
}

impl Rls {
    /// `n` features, ridge factor `lambda` > 0.
    pub fn new(n: usize, lambda: f64) -> Rls {
        Rls {
            p: DMatrix::identity(n, n) / lambda,
            w: DVector::zeros(n),
        }
    }

    /// One update: gain k = Pφ/(1 + φᵀPφ), w += k(y − wᵀφ), P −= k φᵀP.
    pub fn add(&mut self, phi: &[f64], y: f64) {
        let phi = DVector::from_column_slice(phi);
        let p_phi = &self.p * &phi;
        let denom = 1.0 + phi.dot(&p_phi);
        let k = &p_phi / denom;
        let err = y - self.w.dot(&phi);
        self.w += &k * err;
        self.p -= &k * p_phi.transpose();
    }

    /// The weights.
    pub fn weights(&self) -> &DVector<f64> {
        &self.w
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn rls_equals_batch_ridge(n in 1usize..8, m in 1usize..60, lambda in 1e-6f64..10.0, seed in 0u64..1000) {
            // Deterministic pseudo-random data from the seed.
            let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let mut rnd = || {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
            };
            let rows: Vec<Vec<f64>> = (0..m).map(|_| (0..n).map(|_| rnd()).collect()).collect();
            let ys: Vec<f64> = (0..m).map(|_| rnd()).collect();
            let mut rr = RecursiveRidge::new(n, lambda);
            let mut rls = Rls::new(n, lambda);
            for (r, &y) in rows.iter().zip(&ys) {
                rr.add(r, y);
                rls.add(r, y);
            }
            // Batch ridge by QR of the stacked system [Φ; √λ I] w ≈ [y; 0].
            let mut big = DMatrix::zeros(m + n, n);
            let mut rhs = DVector::zeros(m + n);
            for (i, r) in rows.iter().enumerate() {
                for j in 0..n {
                    big[(i, j)] = r[j];
                }
                rhs[i] = ys[i];
            }
            for j in 0..n {
                big[(m + j, j)] = lambda.sqrt();
            }
            let qr = big.qr();
            let qtb = qr.q().transpose() * &rhs;
            let w_batch = qr.r().solve_upper_triangular(&qtb).unwrap();
            let w_fast = rr.solve().unwrap();
            let scale = 1.0 + w_batch.norm();
            prop_assert!((&w_fast - &w_batch).norm() <= 1e-8 * scale, "{w_fast} vs {w_batch}");
            prop_assert!((rls.weights() - &w_batch).norm() <= 1e-6 * scale);
            // The batch form gives the same normal equations.
            let mut rb = RecursiveRidge::new(n, lambda);
            let phi = DMatrix::from_fn(m, n, |i, j| rows[i][j]);
            rb.add_batch(&phi, &ys);
            prop_assert!((rb.solve().unwrap() - &w_batch).norm() <= 1e-8 * scale);
        }
    }

    #[test]
    fn residual_is_orthogonal_to_the_features_for_small_lambda() {
        let rows = [[1.0, 0.0], [1.0, 1.0], [1.0, 2.0], [1.0, 3.5]];
        let ys = [1.0, 2.9, 5.2, 8.0];
        let mut rr = RecursiveRidge::new(2, 1e-12);
        for (r, y) in rows.iter().zip(ys) {
            rr.add(r, y);
        }
        let w = rr.solve().unwrap();
        for j in 0..2 {
            let dot: f64 = rows
                .iter()
                .zip(ys)
                .map(|(r, y)| r[j] * (y - (w[0] * r[0] + w[1] * r[1])))
                .sum();
            assert!(dot.abs() < 1e-9, "{dot}");
        }
    }

    #[test]
    fn forgetting_weighs_recent_data() {
        let mut rr = RecursiveRidge::new(1, 1e-9);
        for _ in 0..100 {
            rr.add(&[1.0], 0.0);
        }
        rr.forget(1e-6);
        for _ in 0..10 {
            rr.add(&[1.0], 1.0);
        }
        assert!((rr.solve().unwrap()[0] - 1.0).abs() < 1e-3);
    }
}

/// S[i][j] = Σ_{k<n} a[k+i]·b[k+j] for i < na, j < nb: sums of products of lagged
/// copies of two sequences, in O((na + nb)·n + na·nb) instead of O(na·nb·n), by
/// S[i+1][j+1] = S[i][j] + a[n+i]·b[n+j] − a[i]·b[j] along each diagonal.
///
/// Needs `a.len() ≥ n + na − 1` and `b.len() ≥ n + nb − 1`. The Gram matrix of features
/// made of lags of a few signals (the hybrid model's, paper Eq. 4) is made of such blocks.
pub fn lagged_products(a: &[f64], b: &[f64], na: usize, nb: usize, n: usize) -> DMatrix<f64> {
    let mut s = vec![0.0; na * nb];
    lagged_products_into(a, b, na, nb, n, &mut s);
    DMatrix::from_row_slice(na, nb, &s)
}

/// [`lagged_products`] into `s`, row-major na × nb (the hybrid model's training fills
/// reused buffers with it every batch).
pub fn lagged_products_into(a: &[f64], b: &[f64], na: usize, nb: usize, n: usize, s: &mut [f64]) {
    assert!(
        a.len() + 1 >= n + na && b.len() + 1 >= n + nb,
        "sequences too short for the lags"
    );
    assert_eq!(s.len(), na * nb, "output size");
    if na > 0 && nb > 0 {
        for j in 0..nb {
            s[j] = super::spd::dot(&a[..n], &b[j..j + n]);
        }
        for i in 1..na {
            s[i * nb] = super::spd::dot(&a[i..i + n], &b[..n]);
        }
        for i in 1..na {
            let (prev, cur) = s.split_at_mut(i * nb);
            let prev = &prev[(i - 1) * nb..];
            let (ai0, ain) = (a[i - 1], a[n + i - 1]);
            for j in 1..nb {
                cur[j] = prev[j - 1] + ain * b[n + j - 1] - ai0 * b[j - 1];
            }
        }
    }
}

impl RecursiveRidge {
    /// Forgets and adds in one pass over the lower triangle: Σφφᵀ ← ρ·Σφφᵀ + `phi_phi`,
    /// Σφy ← ρ·Σφy + `phi_y`, for precomputed sums over `samples` samples (`phi_phi` n × n
    /// column-major, its lower triangle read). The same values as [`RecursiveRidge::forget`]
    /// followed by adding the sums.
    pub fn forget_and_add_sums(&mut self, rho: f64, phi_phi: &[f64], phi_y: &[f64], samples: u64) {
        let n = self.b.len();
        assert!(
            phi_phi.len() == n * n && phi_y.len() == n,
            "sums of {n} features"
        );
        let a = self.a.as_mut_slice();
        for j in 0..n {
            let col = j * n + j..(j + 1) * n;
            for (x, g) in a[col.clone()].iter_mut().zip(&phi_phi[col]) {
                *x = rho * *x + g;
            }
        }
        for (x, g) in self.b.iter_mut().zip(phi_y) {
            *x = rho * *x + g;
        }
        self.samples += samples;
    }
}

#[cfg(test)]
mod lag_tests {
    use super::*;

    #[test]
    fn lagged_products_equal_direct_sums() {
        let a: Vec<f64> = (0..40).map(|k| (k as f64 * 0.7).sin()).collect();
        let b: Vec<f64> = (0..45)
            .map(|k| (k as f64 * 0.3).cos() + 0.1 * k as f64)
            .collect();
        let (na, nb, n) = (6, 9, 30);
        let s = lagged_products(&a, &b, na, nb, n);
        for i in 0..na {
            for j in 0..nb {
                let d: f64 = (0..n).map(|k| a[k + i] * b[k + j]).sum();
                assert!((s[(i, j)] - d).abs() < 1e-12, "({i},{j})");
            }
        }
    }
}
