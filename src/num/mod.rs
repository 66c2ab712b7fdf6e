//! Numerics with no G-code or printer knowledge: uniform B-splines, least squares, ridge
//! regression and recursive least squares, small SPD solves.

pub mod bspline;
pub mod lsq;
pub mod ridge;
pub mod spd;

pub use bspline::UniformBSpline;
pub use lsq::LeastSquares;
pub use ridge::{RecursiveRidge, Rls};

/// Σ over `0..n` of a per-sample contribution of `K` sums, computed by `part` over fixed
/// blocks of `block` samples in parallel and added in block order: the same sums on any
/// number of threads.
pub fn ordered_block_sums<const K: usize>(
    n: usize,
    block: usize,
    part: impl Fn(std::ops::Range<usize>) -> [f64; K] + Sync,
) -> [f64; K] {
    use rayon::prelude::*;
    let block = block.max(1);
    let parts: Vec<[f64; K]> = (0..n.div_ceil(block))
        .into_par_iter()
        .map(|b| part(b * block..((b + 1) * block).min(n)))
        .collect();
    let mut total = [0.0; K];
    for p in &parts {
        for (t, x) in total.iter_mut().zip(p) {
            *t += x;
        }
    }
    total
}

/// tanh x to within a few 1e-16 absolute: (1 − e^(−2|x|)) / (1 + e^(−2|x|)) with the sign of
/// x, exactly ±1 from |x| = 19 (where tanh rounds to ±1) and exactly 0 at 0.
///
/// The virtual printer's regularised friction F·tanh(v/v_s) evaluates it four times per
/// integrator substep, and the friction zone is integrated in 1/8 substeps: the library's
/// tanh (an expm1, kept to a relative error near 0 that a force does not need) was 15 % of
/// a hybrid job. The absolute error here is below 3e-16 (tested), i.e. below 1e-13 mN of
/// any printer's friction.
#[inline]
pub fn tanh_abs_accurate(x: f64) -> f64 {
    let a = x.abs();
    if a >= 19.0 {
        return 1.0f64.copysign(x);
    }
    let t = (-2.0 * a).exp();
    ((1.0 - t) / (1.0 + t)).copysign(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tanh_is_accurate_in_absolute_terms_odd_and_saturates() {
        let mut worst = 0.0f64;
        for k in -400_000..=400_000 {
            let x = k as f64 * 1e-4 * (1.0 + 1e-7 * k as f64);
            let d = (tanh_abs_accurate(x) - x.tanh()).abs();
            worst = worst.max(d);
            assert_eq!(tanh_abs_accurate(-x), -tanh_abs_accurate(x));
        }
        assert!(worst < 3e-16, "{worst}");
        assert_eq!(tanh_abs_accurate(0.0), 0.0);
        assert_eq!(tanh_abs_accurate(19.0), 1.0);
        assert_eq!(tanh_abs_accurate(-1e300), -1.0);
        assert!(tanh_abs_accurate(f64::NAN).is_nan());
    }
}
