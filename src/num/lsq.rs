//! Linear least squares min ‖b − M x‖₂ for a matrix factored once and many right-hand
//! sides (the filtered basis of a window is time-invariant, paper Eq. 14).
//!
//! QR factorisation (Householder, nalgebra); x = R⁻¹ Qᵀ b by back substitution — no
//! explicit inverse. A column that adds nothing (|R_jj| below a relative tolerance) makes
//! the factorisation fall back to SVD with the same tolerance (minimum-norm solution).

use nalgebra::{DMatrix, DVector, SVD};

/// Columns whose |R_jj| is below this fraction of the largest are treated as dependent.
pub const RANK_TOLERANCE: f64 = 1e-12;

/// A factored least-squares problem.
#[derive(Debug, Clone)]
pub enum LeastSquares {
    /// Full column rank: thin Q (rows × n) and R (n × n, upper triangular).
    Qr {
        /// Thin Q, column-major: Qᵀb is one contiguous dot product per column.
        q: DMatrix<f64>,
        /// Upper-triangular R.
        r: DMatrix<f64>,
    },
    /// Rank-deficient: the SVD, solved with the tolerance.
    Svd(Box<SVD<f64, nalgebra::Dyn, nalgebra::Dyn>>),
}

impl LeastSquares {
    /// Factors `m` (rows ≥ columns).
    pub fn new(m: &DMatrix<f64>) -> LeastSquares {
        LeastSquares::factor_qr(m)
            .unwrap_or_else(|()| LeastSquares::Svd(Box::new(m.clone().svd(true, true))))
    }

    /// The QR factorisation of `m` when it has full column rank, else `None` (no SVD).
    pub fn try_qr(m: &DMatrix<f64>) -> Option<LeastSquares> {
        LeastSquares::factor_qr(m).ok()
    }

    fn factor_qr(m: &DMatrix<f64>) -> Result<LeastSquares, ()> {
        let qr = m.clone().qr();
        let r = qr.r();
        let max = (0..r.ncols()).map(|j| r[(j, j)].abs()).fold(0.0, f64::max);
        if (0..r.ncols()).all(|j| r[(j, j)].abs() > RANK_TOLERANCE * max) {
            Ok(LeastSquares::Qr { q: qr.q(), r })
        } else {
            Err(())
        }
    }

    /// The least-squares solution for `b`.
    pub fn solve(&self, b: &DVector<f64>) -> DVector<f64> {
        match self {
            LeastSquares::Qr { q, r } => {
                let b = b.as_slice();
                let (rows, cols) = q.shape();
                let col = |c: usize| &q.as_slice()[c * rows..(c + 1) * rows];
                let mut qtb = DVector::zeros(cols);
                let mut c = 0;
                while c + 4 <= cols {
                    let d = super::spd::dot4([col(c), col(c + 1), col(c + 2), col(c + 3)], b);
                    qtb.as_mut_slice()[c..c + 4].copy_from_slice(&d);
                    c += 4;
                }
                for c in c..cols {
                    qtb[c] = super::spd::dot(col(c), b);
                }
                r.solve_upper_triangular(&qtb)
                    .expect("R has a non-zero diagonal")
            }
            LeastSquares::Svd(svd) => {
                let eps = RANK_TOLERANCE * svd.singular_values.max();
                svd.solve(b, eps).expect("SVD was computed with U and V")
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn residual_is_orthogonal_to_the_columns() {
        let m = DMatrix::from_fn(30, 4, |i, j| {
            ((i * (j + 1)) as f64 * 0.37).sin() + j as f64 * 0.1
        });
        let b = DVector::from_fn(30, |i, _| (i as f64 * 0.21).cos());
        let x = LeastSquares::new(&m).solve(&b);
        let r = &b - &m * &x;
        let g = m.transpose() * r;
        assert!(g.norm() < 1e-12, "{g}");
    }

    #[test]
    fn rank_deficient_columns_use_svd() {
        let mut m = DMatrix::from_fn(20, 3, |i, j| (i as f64 + 1.0).powi(j as i32 % 2));
        m.set_column(2, &(m.column(0) * 2.0));
        let ls = LeastSquares::new(&m);
        assert!(matches!(ls, LeastSquares::Svd(_)));
        let b = DVector::from_fn(20, |i, _| i as f64);
        let x = ls.solve(&b);
        assert!(x.iter().all(|v| v.is_finite()));
        let g = m.transpose() * (&b - &m * &x);
        assert!(g.norm() < 1e-8);
    }
}
