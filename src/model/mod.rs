//! Axis models: the linear physics model G_pb (paper Eq. 32) discretised exactly under
//! first-order hold, in recursive and lifted form, and the virtual printer — the continuous
//! nonlinear axis of Eq. 29–31 with every effect of CONTRACTS §3.
//!
//! * [`DiscreteAxis`] / [`AxisFilter`]: the exact FOH discretisation of
//!   G_pb(s) = (c s + k)/(m s² + c s + k), its impulse response and lifted (lower-triangular
//!   Toeplitz) operator, and a `Copy` streaming filter the controllers can save and restore.
//! * [`VirtualAxis`] / [`VirtualPrinter`]: simulate m ÿ + c ẏ + k y + Σ effects = c u̇ + k u
//!   with the command linear between samples, from rest in static equilibrium with the
//!   first sample. An exponential Runge–Kutta scheme (ETDRK4) propagates the linear part
//!   (carriage, second modes, coupling, FOH command) exactly, so with no nonlinear effect
//!   the printer equals the discrete model to rounding, and the fourth-order stages only
//!   integrate the nonlinear forces (exactly when they are constant over a substep).
//!
//! How each effect is modelled (forces in mN on the left-hand side, as in CONTRACTS §3):
//!
//! | effect | model |
//! |---|---|
//! | `coulomb_friction` | force·tanh(ẏ / v_s), v_s = [`SimOptions::friction_velocity_mm_s`] (default 0.1 mm/s) |
//! | `quadratic_drag` | coefficient·ẏ·\|ẏ\| (Eq. 30, first term) |
//! | `cable_stiffness` | coefficient·y·\|y\| with y from the axis origin (Eq. 30, second term) |
//! | `backlash` | play operator of that total width between u and the spring/damper attachment p; the gap starts centred |
//! | `second_mode` | mass μ·m on the carriage through a spring/damper of that frequency and damping; measured position = carriage + mode displacement |
//! | `stiffness_variation` | spring force k·max(1 + slope·y, 0.1)·(y − p): the belt's stiffness changes, its rest length does not |
//! | `time_delay` | the axis sees u(t − τ), FOH-interpolated, any τ ≥ 0; the first sample before the start |
//! | `axis_coupling` | coefficient·m·(carriage acceleration of the source axis), through the mass matrix |
//!
//! Not here: fitting these parameters (see `ident`), choosing commands (see `control`),
//! the kinematic planning that produces them (see `plan`).
//!
//! ```
//! use hfbf_gcode::model::{DiscreteAxis, SimOptions, VirtualAxis};
//! use hfbf_gcode::profile::Profile;
//!
//! let profile = Profile::paper_profile();
//! let ts = profile.sample_time_s;
//! // A 1 mm move in 20 ms, then 1.5 s of rest.
//! let u: Vec<f64> = (0..1500).map(|k| (k as f64 / 20.0).min(1.0)).collect();
//!
//! // Linear model (what the controllers use) and virtual printer (the paper's H_NL on).
//! let linear = DiscreteAxis::from_model(&profile.axes.x.model, ts).filter_from_rest(0.0, &u);
//! let mut printer = VirtualAxis::new(&profile.axes.x, ts, SimOptions::default())?;
//! let y = printer.simulate(&u)?;
//! assert_eq!(y.len(), u.len());
//! // Settled, cable stiffness (Eq. 30, sgn(y)·y²) holds the axis back by y²/k ≈ 4.05e-5 mm.
//! let pulled_back = linear[1499] - y[1499];
//! assert!((pulled_back - 1.0 / 24674.0).abs() < 2e-6, "{pulled_back}");
//! # Ok::<(), hfbf_gcode::model::ModelError>(())
//! ```
//!
//! # References
//! * M. Chou, M. Duan, C. E. Okwudire, "A linear hybrid model-based filtered B-spline
//!   feedforward controller…" (shared/paper): Eq. 29 (axis equation), Eq. 30 (H_NL),
//!   Eq. 31 (combined nonlinear dynamics), Eq. 32 (G_pb and its lifted form).
//! * S. M. Cox, P. C. Matthews, "Exponential time differencing for stiff systems",
//!   J. Comput. Phys. 176 (2002) — ETDRK4, Eq. 26–29.
//! * M. Hochbruck, A. Ostermann, "Exponential integrators", Acta Numerica 19 (2010) — the
//!   φ-functions and their computation from one augmented matrix exponential.
//! * N. J. Higham, "The scaling and squaring method for the matrix exponential revisited",
//!   SIAM J. Matrix Anal. Appl. 26 (2005) — the exponential nalgebra implements.

mod discrete;
mod engine;
mod expm;
mod plant;
mod printer;
#[cfg(test)]
mod reference;
#[cfg(test)]
mod tests;

pub use discrete::{AxisFilter, DiscreteAxis, FohState};
pub use plant::MIN_STIFFNESS_FACTOR;
pub use printer::{
    SimOptions, Trace, VirtualAxis, VirtualPrinter, DEFAULT_FRICTION_VELOCITY_MM_S,
    DEFAULT_SUBSTEPS,
};

/// Why a virtual printer cannot be built or started from the given axes.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    /// The sample time is not positive and finite.
    #[error("sample time must be positive and finite, got {ts_s} s")]
    InvalidSampleTime {
        /// The offending sample time (s).
        ts_s: f64,
    },
    /// A numerical option is out of range.
    #[error("{message}")]
    InvalidOptions {
        /// What is wrong.
        message: String,
    },
    /// The linear axis model is not physical.
    #[error("{axis}: model: {message}")]
    InvalidModel {
        /// Axis label (`x`, `y`, or `axis` when unknown).
        axis: &'static str,
        /// What is wrong.
        message: String,
    },
    /// An effect parameter is out of range.
    #[error("{axis}: {effect}: {message}")]
    InvalidEffect {
        /// Axis label.
        axis: &'static str,
        /// Effect name (CONTRACTS §3).
        effect: &'static str,
        /// What is wrong.
        message: String,
    },
    /// More second modes than the simulator carries.
    #[error("{axis}: second_mode: {count} modes given, at most {max} are simulated per axis")]
    TooManyModes {
        /// Axis label.
        axis: &'static str,
        /// Modes in the profile.
        count: usize,
        /// The limit.
        max: usize,
    },
    /// An axis couples to an axis that is not simulated with it.
    #[error("{axis}: axis_coupling from {source_axis} needs both axes simulated together (use VirtualPrinter)")]
    NeedsTwoAxes {
        /// Axis label.
        axis: &'static str,
        /// The source axis.
        source_axis: &'static str,
    },
    /// Coupling coefficients leave the accelerations undetermined.
    #[error(
        "axis_coupling coefficients make the mass matrix singular (det M / (m_x m_y) = {ratio})"
    )]
    SingularCoupling {
        /// det M / (m_x m_y).
        ratio: f64,
    },
    /// Coupling coefficients make the coupled axes unstable.
    #[error("axis_coupling coefficients make the coupled axes unstable (growth rate {growth_rate_per_s} 1/s)")]
    UnstableCoupling {
        /// Largest eigenvalue real part (1/s).
        growth_rate_per_s: f64,
    },
    /// A negative cable stiffness leaves no static equilibrium at the start command.
    #[error("{axis}: cable_stiffness {cable} has no static equilibrium at command {u0_mm} mm")]
    NoEquilibrium {
        /// Axis label.
        axis: &'static str,
        /// The start command (mm).
        u0_mm: f64,
        /// The cable stiffness coefficient.
        cable: f64,
    },
}
