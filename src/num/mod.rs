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
