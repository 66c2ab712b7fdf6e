//! From a profile's axes to the continuous model the virtual printer integrates: the
//! effects of CONTRACTS §3 collected per axis, the linear part (carriage, second modes,
//! coupling through the mass matrix) as state-space matrices, and the forces left for the
//! integrator.
//!
//! State layout: the carriages first, `[y_0, ẏ_0, …, y_{R−1}, ẏ_{R−1}]`, then the second
//! modes `[q, q̇]` in axis order. Inputs: per axis the spring/damper attachment point p
//! (mm, equal to the delayed command u(t − τ) without backlash) and its slope ṗ (mm/s).
//! Force inputs: per axis the nonlinear force F of [`AxisForces`] (mN) on the left-hand side.

use nalgebra::DMatrix;

use super::ModelError;
use crate::profile::{Effect, MotionAxis};

/// Most second modes per axis the printer simulates.
pub(crate) const MAX_MODES_PER_AXIS: usize = 2;

/// Lower limit of the stiffness factor 1 + slope·y: a belt cannot push, so far outside the
/// range where `stiffness_variation` was fitted the spring keeps 10 % of its stiffness
/// instead of reaching zero or a negative value.
pub const MIN_STIFFNESS_FACTOR: f64 = 0.1;

/// The mass matrix of coupled axes must keep |det M| / (m_x m_y) above this (dimensionless):
/// below it the accelerations are not determined by the forces.
const MIN_MASS_DETERMINANT_RATIO: f64 = 1e-6;

/// A coupled system with an eigenvalue real part above this fraction of the largest
/// eigenvalue magnitude (plus 1/s) grows without bound; below it is rounding of an
/// undamped axis.
const MAX_RELATIVE_GROWTH: f64 = 1e-9;

/// A second mode: a mass μ·m on the carriage through a spring/damper tuned to
/// `frequency_hz` and `damping_ratio` (with the carriage held still).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Mode {
    pub frequency_hz: f64,
    pub damping_ratio: f64,
    pub mass_ratio: f64,
}

/// From this many v_s the regularised friction F·tanh(v/v_s) is taken as the full
/// Coulomb level ±F: 1 − tanh 9 = 3.0e-8, i.e. 9 nN of a 300 mN friction, a static
/// deflection of 1.5e-10 mm on a 60 N/mm axis (below the integrator's own error). Slow
/// prints spend most of their samples between 4 and 19 v_s (0.4–1.9 mm/s at the default
/// v_s), where tanh costs an `exp` in each of the twelve force evaluations of a sample:
/// saturating from 9 v_s removes three in five of them on the ArcWelder sample.
pub(crate) const FRICTION_SATURATION_SCALES: f64 = 9.0;

/// The nonlinear forces of one axis (mN), left-hand side of Eq. 29.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct AxisForces {
    /// Coulomb friction level (mN).
    pub friction_mn: f64,
    /// 1 / velocity scale of the friction regularisation (s/mm).
    pub inv_friction_velocity_s_mm: f64,
    /// Quadratic drag coefficient (kg/mm), paper Eq. 30 first term.
    pub drag_kg_mm: f64,
    /// Cable stiffness coefficient (kg/(mm·s²)), paper Eq. 30 second term.
    pub cable_kg_mm_s2: f64,
    /// Stiffness k (kg/s²), used by the stiffness variation.
    pub stiffness_kg_s2: f64,
    /// Stiffness variation slope (1/mm).
    pub slope_per_mm: f64,
}

impl AxisForces {
    /// Total nonlinear force (mN) at carriage position `y_mm`, velocity `v_mm_s`, spring
    /// attachment point `p_mm`. The linear spring k(y − p) is part of the linear model; the
    /// stiffness variation adds k·(f(y) − 1)·(y − p) with f(y) = max(1 + slope·y, 0.1).
    #[inline]
    pub fn eval(&self, y_mm: f64, v_mm_s: f64, p_mm: f64) -> f64 {
        // Paper Eq. 30: 0.1 sgn(ẏ) ẏ² + sgn(y) y² (here with the profile's coefficients).
        let mut f =
            self.drag_kg_mm * v_mm_s * v_mm_s.abs() + self.cable_kg_mm_s2 * y_mm * y_mm.abs();
        if self.friction_mn != 0.0 {
            let x = v_mm_s * self.inv_friction_velocity_s_mm;
            f += self.friction_mn
                * if x.abs() >= FRICTION_SATURATION_SCALES {
                    1.0f64.copysign(x)
                } else {
                    crate::num::tanh_abs_accurate(x)
                };
        }
        if self.slope_per_mm != 0.0 {
            let factor = (1.0 + self.slope_per_mm * y_mm).max(MIN_STIFFNESS_FACTOR);
            f += self.stiffness_kg_s2 * (factor - 1.0) * (y_mm - p_mm);
        }
        f
    }

    /// Whether every force is identically zero.
    pub fn is_zero(&self) -> bool {
        self.friction_mn == 0.0
            && self.drag_kg_mm == 0.0
            && self.cable_kg_mm_s2 == 0.0
            && self.slope_per_mm == 0.0
    }
}

/// The effects of one axis, collected (same-kind entries add up).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct AxisPhysics {
    pub label: &'static str,
    pub mass_kg: f64,
    pub damping_kg_s: f64,
    pub stiffness_kg_s2: f64,
    pub forces: AxisForces,
    /// Total backlash width (mm).
    pub backlash_mm: f64,
    /// Total delay (s).
    pub delay_s: f64,
    pub modes: Vec<Mode>,
    /// Coupling coefficient per source axis (0 = x, 1 = y).
    pub coupling: [f64; 2],
}

fn check(
    ok: bool,
    label: &'static str,
    effect: &'static str,
    message: String,
) -> Result<(), ModelError> {
    if ok {
        Ok(())
    } else {
        Err(ModelError::InvalidEffect {
            axis: label,
            effect,
            message,
        })
    }
}

impl AxisPhysics {
    /// Collects and checks the model and effects of `axis`, labelled `label` in errors.
    pub fn from_axis(
        axis: &MotionAxis,
        label: &'static str,
        friction_velocity_mm_s: f64,
    ) -> Result<AxisPhysics, ModelError> {
        let model = axis.model;
        let (m, c, k) = (model.mass_kg, model.damping_kg_s, model.stiffness_kg_s2);
        if !(m > 0.0 && m.is_finite() && k > 0.0 && k.is_finite() && c >= 0.0 && c.is_finite()) {
            return Err(ModelError::InvalidModel {
                axis: label,
                message: format!(
                    "mass {m} kg and stiffness {k} kg/s² must be positive, damping {c} kg/s non-negative"
                ),
            });
        }
        let mut p = AxisPhysics {
            label,
            mass_kg: m,
            damping_kg_s: c,
            stiffness_kg_s2: k,
            forces: AxisForces {
                friction_mn: 0.0,
                inv_friction_velocity_s_mm: 1.0 / friction_velocity_mm_s,
                drag_kg_mm: 0.0,
                cable_kg_mm_s2: 0.0,
                stiffness_kg_s2: k,
                slope_per_mm: 0.0,
            },
            backlash_mm: 0.0,
            delay_s: 0.0,
            modes: Vec::new(),
            coupling: [0.0; 2],
        };
        for effect in &axis.effects {
            let name = effect.name();
            match *effect {
                Effect::CoulombFriction { force } => {
                    check(
                        force >= 0.0 && force.is_finite(),
                        label,
                        name,
                        format!("force must be non-negative, got {force} mN"),
                    )?;
                    p.forces.friction_mn += force;
                }
                Effect::QuadraticDrag { coefficient } => {
                    check(
                        coefficient >= 0.0 && coefficient.is_finite(),
                        label,
                        name,
                        format!("coefficient must be non-negative, got {coefficient} kg/mm"),
                    )?;
                    p.forces.drag_kg_mm += coefficient;
                }
                Effect::CableStiffness { coefficient } => {
                    check(
                        coefficient.is_finite(),
                        label,
                        name,
                        format!("coefficient must be finite, got {coefficient}"),
                    )?;
                    p.forces.cable_kg_mm_s2 += coefficient;
                }
                Effect::Backlash { width } => {
                    check(
                        width >= 0.0 && width.is_finite(),
                        label,
                        name,
                        format!("width must be non-negative, got {width} mm"),
                    )?;
                    p.backlash_mm += width;
                }
                Effect::SecondMode {
                    frequency_hz,
                    damping_ratio,
                    mass_ratio,
                } => {
                    check(
                        frequency_hz > 0.0 && frequency_hz.is_finite(),
                        label,
                        name,
                        format!("frequency must be positive, got {frequency_hz} Hz"),
                    )?;
                    check(
                        (0.0..1.0).contains(&damping_ratio),
                        label,
                        name,
                        format!("damping ratio must be in [0, 1), got {damping_ratio}"),
                    )?;
                    check(
                        mass_ratio > 0.0 && mass_ratio.is_finite(),
                        label,
                        name,
                        format!("mass ratio must be positive, got {mass_ratio}"),
                    )?;
                    p.modes.push(Mode {
                        frequency_hz,
                        damping_ratio,
                        mass_ratio,
                    });
                }
                Effect::StiffnessVariation { slope } => {
                    check(
                        slope.is_finite(),
                        label,
                        name,
                        format!("slope must be finite, got {slope} 1/mm"),
                    )?;
                    p.forces.slope_per_mm += slope;
                }
                Effect::TimeDelay { seconds } => {
                    check(
                        (0.0..=10.0).contains(&seconds),
                        label,
                        name,
                        format!("delay must be in [0, 10] s, got {seconds} s"),
                    )?;
                    p.delay_s += seconds;
                }
                Effect::AxisCoupling {
                    source_axis,
                    coefficient,
                } => {
                    check(
                        source_axis < 2,
                        label,
                        name,
                        format!("source axis must be x (0) or y (1), got {source_axis}"),
                    )?;
                    check(
                        coefficient.is_finite(),
                        label,
                        name,
                        format!("coefficient must be finite, got {coefficient}"),
                    )?;
                    p.coupling[source_axis] += coefficient;
                }
            }
        }
        if p.modes.len() > MAX_MODES_PER_AXIS {
            return Err(ModelError::TooManyModes {
                axis: label,
                count: p.modes.len(),
                max: MAX_MODES_PER_AXIS,
            });
        }
        Ok(p)
    }

    /// Static equilibrium position (mm) with the command held at `u0_mm`: the root of
    /// k·f(y)·(y − u0) + cable·sgn(y)·y² = 0 nearest to u0 (backlash gap centred, so the
    /// attachment point is u0; friction and drag vanish at rest; second modes unloaded).
    pub fn equilibrium_mm(&self, u0_mm: f64) -> Result<f64, ModelError> {
        let f = &self.forces;
        let k = self.stiffness_kg_s2;
        if f.cable_kg_mm_s2 == 0.0 {
            return Ok(u0_mm);
        }
        let g = |y: f64| {
            let factor = (1.0 + f.slope_per_mm * y).max(MIN_STIFFNESS_FACTOR);
            k * factor * (y - u0_mm) + f.cable_kg_mm_s2 * y * y.abs()
        };
        let dg = |y: f64| {
            let raw = 1.0 + f.slope_per_mm * y;
            let (factor, dfactor) = if raw > MIN_STIFFNESS_FACTOR {
                (raw, f.slope_per_mm)
            } else {
                (MIN_STIFFNESS_FACTOR, 0.0)
            };
            k * factor + k * dfactor * (y - u0_mm) + 2.0 * f.cable_kg_mm_s2 * y.abs()
        };
        let no_equilibrium = || ModelError::NoEquilibrium {
            axis: self.label,
            u0_mm,
            cable: f.cable_kg_mm_s2,
        };
        let g0 = g(u0_mm);
        if g0 == 0.0 {
            return Ok(u0_mm);
        }
        // Bracket: step away from u0 downhill, doubling, until g changes sign.
        let slope0 = dg(u0_mm);
        let dir = if slope0 > 0.0 {
            -g0.signum()
        } else {
            g0.signum()
        };
        let mut step = (g0 / slope0).abs().max(1e-9 * (1.0 + u0_mm.abs()));
        let (mut a, mut b) = (u0_mm, u0_mm);
        let mut found = false;
        for _ in 0..200 {
            b = u0_mm + dir * step;
            if !b.is_finite() {
                break;
            }
            if g(b).signum() != g0.signum() {
                found = true;
                break;
            }
            a = b;
            step *= 2.0;
        }
        if !found {
            return Err(no_equilibrium());
        }
        // Safeguarded Newton in [a, b] (g(a) has the sign of g0, g(b) the other).
        let ga_sign = g(a).signum();
        let mut y = 0.5 * (a + b);
        for _ in 0..200 {
            let gy = g(y);
            if gy == 0.0 {
                return Ok(y);
            }
            if gy.signum() == ga_sign {
                a = y;
            } else {
                b = y;
            }
            let d = dg(y);
            let newton = y - gy / d;
            let lo = a.min(b);
            let hi = a.max(b);
            let next = if d != 0.0 && newton > lo && newton < hi {
                newton
            } else {
                0.5 * (a + b)
            };
            if (next - y).abs() <= 4.0 * f64::EPSILON * y.abs().max(1.0) {
                return Ok(next);
            }
            y = next;
        }
        Ok(y)
    }

    /// The slope of the regularised friction over the mass, F_c/(m·v_s) (1/s): the rate of
    /// the fast mode it adds near zero velocity.
    pub fn friction_rate_per_s(&self) -> f64 {
        self.forces.friction_mn * self.forces.inv_friction_velocity_s_mm / self.mass_kg
    }
}

/// The continuous model of R axes: ẋ = A x + B0 p + B1 ṗ + BF F.
#[derive(Debug, Clone)]
pub(crate) struct LinearPlant {
    pub a: DMatrix<f64>,
    pub b0: DMatrix<f64>,
    pub b1: DMatrix<f64>,
    pub bf: DMatrix<f64>,
    /// Measured positions (carriage + its relative mode displacements), R×N.
    pub out_pos: DMatrix<f64>,
    /// Measured velocities, R×N (the derivative of the measured position).
    pub out_vel: DMatrix<f64>,
}

impl LinearPlant {
    /// Builds the model of `axes` (1 or 2). Axis r's coupling coefficients refer to
    /// `indices` (the profile index of each simulated axis); coupling to an axis that is
    /// not simulated is an error.
    pub fn build(axes: &[&AxisPhysics], indices: &[usize]) -> Result<LinearPlant, ModelError> {
        let r_count = axes.len();
        let n_modes: usize = axes.iter().map(|a| a.modes.len()).sum();
        let n = 2 * r_count + 2 * n_modes;
        // Mass matrix M_rs = m_r (δ_rs + a_rs) (CONTRACTS §3 axis_coupling).
        let mut mass = DMatrix::<f64>::zeros(r_count, r_count);
        for (r, ax) in axes.iter().enumerate() {
            mass[(r, r)] = ax.mass_kg;
            for (src, &coef) in ax.coupling.iter().enumerate() {
                if coef == 0.0 {
                    continue;
                }
                match indices.iter().position(|&i| i == src) {
                    Some(s) => mass[(r, s)] += coef * ax.mass_kg,
                    None => {
                        return Err(ModelError::NeedsTwoAxes {
                            axis: ax.label,
                            source_axis: if src == 0 { "x" } else { "y" },
                        })
                    }
                }
            }
        }
        let mass_product: f64 = axes.iter().map(|a| a.mass_kg).product();
        let det = mass.determinant();
        let ratio_ok = det.abs() / mass_product > MIN_MASS_DETERMINANT_RATIO;
        if !ratio_ok {
            return Err(ModelError::SingularCoupling {
                ratio: det / mass_product,
            });
        }
        // Right-hand side of the carriage force balances, as coefficients of
        // [x (n), p (R), ṗ (R), F (R)]: c(ṗ − ẏ) + k(p − y) + Σ (k2 q + c2 q̇) − F.
        let cols = n + 3 * r_count;
        let mut rhs = DMatrix::<f64>::zeros(r_count, cols);
        let mut mode_rows = Vec::new(); // (mode state index, axis, ω, ζ)
        let mut next_mode = 2 * r_count;
        for (r, ax) in axes.iter().enumerate() {
            let (c, k) = (ax.damping_kg_s, ax.stiffness_kg_s2);
            rhs[(r, 2 * r)] = -k;
            rhs[(r, 2 * r + 1)] = -c;
            rhs[(r, n + r)] = k;
            rhs[(r, n + r_count + r)] = c;
            rhs[(r, n + 2 * r_count + r)] = -1.0;
            for mode in &ax.modes {
                let w = 2.0 * std::f64::consts::PI * mode.frequency_hz;
                let m2 = mode.mass_ratio * ax.mass_kg;
                rhs[(r, next_mode)] = m2 * w * w;
                rhs[(r, next_mode + 1)] = 2.0 * mode.damping_ratio * m2 * w;
                mode_rows.push((next_mode, r, w, mode.damping_ratio));
                next_mode += 2;
            }
        }
        // Carriage accelerations ÿ = M⁻¹·rhs, by LU solve (no explicit inverse).
        let acc = mass.lu().solve(&rhs).ok_or(ModelError::SingularCoupling {
            ratio: det / mass_product,
        })?;
        let mut full = DMatrix::<f64>::zeros(n, cols);
        for r in 0..r_count {
            full[(2 * r, 2 * r + 1)] = 1.0;
            full.row_mut(2 * r + 1).copy_from(&acc.row(r));
        }
        // Second mode, relative coordinate q = y2 − y: q̈ = −ω² q − 2ζω q̇ − ÿ.
        for &(i, r, w, zeta) in &mode_rows {
            full[(i, i + 1)] = 1.0;
            let mut row = -acc.row(r);
            row[i] -= w * w;
            row[i + 1] -= 2.0 * zeta * w;
            full.row_mut(i + 1).copy_from(&row);
        }
        let mut out_pos = DMatrix::<f64>::zeros(r_count, n);
        let mut out_vel = DMatrix::<f64>::zeros(r_count, n);
        for r in 0..r_count {
            out_pos[(r, 2 * r)] = 1.0;
            out_vel[(r, 2 * r + 1)] = 1.0;
        }
        for &(i, r, _, _) in &mode_rows {
            out_pos[(r, i)] = 1.0;
            out_vel[(r, i + 1)] = 1.0;
        }
        let plant = LinearPlant {
            a: full.columns(0, n).into_owned(),
            b0: full.columns(n, r_count).into_owned(),
            b1: full.columns(n + r_count, r_count).into_owned(),
            bf: full.columns(n + 2 * r_count, r_count).into_owned(),
            out_pos,
            out_vel,
        };
        if axes.iter().any(|a| a.coupling.iter().any(|&c| c != 0.0)) {
            // The QR iteration converges in a few dozen sweeps on these small matrices; if it
            // ever did not, the check is skipped rather than guessed.
            if let Some(schur) =
                nalgebra::linalg::Schur::try_new(plant.a.clone(), f64::EPSILON, 10_000)
            {
                let eig = schur.complex_eigenvalues();
                let size = eig.iter().map(|l| l.norm()).fold(0.0, f64::max);
                let growth = eig.iter().map(|l| l.re).fold(f64::NEG_INFINITY, f64::max);
                if growth > MAX_RELATIVE_GROWTH * (1.0 + size) {
                    return Err(ModelError::UnstableCoupling {
                        growth_rate_per_s: growth,
                    });
                }
            }
        }
        Ok(plant)
    }
}
