//! Input shapers, the vibration cancellers 3D-printer firmware uses today, as baselines
//! for the feedforward controllers.
//!
//! An input shaper is a short train of impulses with amplitudes `A_i` (summing to 1) at
//! times `t_i ≥ 0`; the shaped command is the convolution of the command with it,
//! `u_s(t) = Σ A_i · u(t − t_i)`. The impulses are placed so that the vibrations each of
//! them excites in a lightly damped mode cancel. This module designs the six shapers of
//! Klipper (`zv`, `mzv`, `zvd`, `ei`, `2hump_ei`, `3hump_ei`) exactly as Klipper's
//! `shaper_defs.py` defines them, tunes them to an axis model, applies them to a sampled
//! command, and evaluates the vibration they leave at any mode.
//!
//! Applying follows Klipper's `kin_shaper.c`: the impulses are shifted by their
//! amplitude-weighted mean time `t̄ = Σ A_i t_i`, so the shaper is time-centred and a
//! constant-velocity motion passes through unchanged (no lag); a firmware can do that
//! because it plans ahead, and so can we because the whole command is known.
//! [`InputShaper::apply_extended`] gives the plain causal shaper instead (delayed by `t̄`,
//! output extended by the shaper's duration).
//!
//! What it does not do: choose a shaper or frequency from accelerometer data (Klipper's
//! `shaper_calibrate.py` auto-tuning), estimate smoothing or a maximum acceleration, or
//! know about G-code; it shapes one axis' position samples.
//!
//! ```
//! use hfbf_gcode::control::shaper::{InputShaper, ShaperKind};
//!
//! // The paper's axis: 25 Hz, damping ratio 0.05.
//! let shaper = InputShaper::design(ShaperKind::Zv, 25.0, 0.05)?;
//! assert!(shaper.residual_vibration(25.0, 0.05) < 1e-9);
//!
//! // A 1 mm step sampled every millisecond, at rest long enough at both ends.
//! let step_mm: Vec<f64> = (0..200).map(|k| if k < 100 { 0.0 } else { 1.0 }).collect();
//! let shaped_mm = shaper.apply(&step_mm, 0.001);
//! assert_eq!(shaped_mm.len(), step_mm.len());
//! assert_eq!(shaped_mm[0], 0.0);
//! assert!((shaped_mm[199] - 1.0).abs() < 1e-12);
//! # Ok::<(), hfbf_gcode::control::shaper::ShaperError>(())
//! ```
//!
//! # References
//! - Klipper, `klippy/extras/shaper_defs.py` (shaper definitions: amplitudes and times),
//!   `klippy/chelper/kin_shaper.c` (normalisation, time-centring `shift_pulses`, shaped
//!   position as a weighted sum of delayed positions), `klippy/extras/input_shaper.py`
//!   (configuration), `klippy/extras/shaper_calibrate.py` (`_estimate_shaper`: the
//!   remaining-vibration estimate used by [`InputShaper::residual_vibration`]).
//! - N. C. Singer and W. P. Seering, "Preshaping command inputs to reduce system
//!   vibration", ASME J. Dyn. Syst. Meas. Control 112(1):76–82, 1990 (ZV, ZVD).
//! - W. Singhose, W. Seering and N. Singer, "Residual vibration reduction using vector
//!   diagrams to generate shaping inputs", ASME J. Mech. Des. 116(2):654–659, 1994 (EI).
//! - W. Singhose, S. Derezinski and N. Singer, "Extra-insensitive input shapers for
//!   controlling flexible spacecraft", J. Guid. Control Dyn. 19(2):385–391, 1996
//!   (multi-hump EI and their damped curve fits, as used by Klipper).
//! - W. Singhose, "Command shaping for flexible systems: a review of the first 50 years",
//!   Int. J. Precis. Eng. Manuf. 10(4):153–168, 2009 (survey; the zero-placement idea
//!   behind Klipper's MZV, which is Klipper's own design, D. Butyugin, 2020).

use std::f64::consts::{PI, SQRT_2};
use std::fmt;
use std::str::FromStr;

use crate::profile::AxisModel;

/// Klipper's `SHAPER_VIBRATION_REDUCTION`: a shaper is taken to reduce vibrations at most
/// 20 times, so EI shapers are designed to leave 1/20 of the vibration (`v_tol`).
pub const SHAPER_VIBRATION_REDUCTION: f64 = 20.0;

/// Vibration tolerance `V` of the EI shapers (Klipper's default `v_tol`, 5 %): the fraction
/// of vibration EI allows at its design point in exchange for a wide insensitive band.
pub const EI_VIBRATION_TOLERANCE: f64 = 1.0 / SHAPER_VIBRATION_REDUCTION;

/// One of Klipper's input shapers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ShaperKind {
    /// Zero vibration: 2 impulses over half a damped period (Singer & Seering 1990).
    Zv,
    /// Klipper's modified ZV: 3 impulses over 0.75 of a damped period.
    Mzv,
    /// Zero vibration and derivative: 3 impulses over one damped period.
    Zvd,
    /// Extra-insensitive: 3 impulses over one period, 5 % vibration left at the design point.
    Ei,
    /// Two-hump extra-insensitive: 4 impulses over 1.5 periods.
    TwoHumpEi,
    /// Three-hump extra-insensitive: 5 impulses over 2 periods.
    ThreeHumpEi,
}

impl ShaperKind {
    /// Every shaper, in Klipper's order (`INPUT_SHAPERS` in `shaper_defs.py`).
    pub const ALL: [ShaperKind; 6] = [
        ShaperKind::Zv,
        ShaperKind::Mzv,
        ShaperKind::Zvd,
        ShaperKind::Ei,
        ShaperKind::TwoHumpEi,
        ShaperKind::ThreeHumpEi,
    ];

    /// Klipper's name (`shaper_type`): `zv`, `mzv`, `zvd`, `ei`, `2hump_ei`, `3hump_ei`.
    pub fn name(self) -> &'static str {
        match self {
            ShaperKind::Zv => "zv",
            ShaperKind::Mzv => "mzv",
            ShaperKind::Zvd => "zvd",
            ShaperKind::Ei => "ei",
            ShaperKind::TwoHumpEi => "2hump_ei",
            ShaperKind::ThreeHumpEi => "3hump_ei",
        }
    }

    /// The shaper with this name, ignoring ASCII case; `-` is accepted for `_`
    /// (`2hump-ei`). `None` for any other name.
    pub fn from_name(name: &str) -> Option<ShaperKind> {
        let name = name.trim().to_ascii_lowercase().replace('-', "_");
        ShaperKind::ALL.into_iter().find(|k| k.name() == name)
    }

    /// Largest damping ratio the shaper is defined for (Klipper's `max_damping_ratio`):
    /// the EI family's curve fits hold only for light damping.
    pub fn max_damping_ratio(self) -> f64 {
        match self {
            ShaperKind::Zv | ShaperKind::Mzv | ShaperKind::Zvd => 0.99,
            ShaperKind::Ei => 0.4,
            ShaperKind::TwoHumpEi => 0.3,
            ShaperKind::ThreeHumpEi => 0.2,
        }
    }

    /// Fraction of vibration the shaper is designed to leave at its design mode: 0 for
    /// ZV, MZV, ZVD and two-hump EI (whose design point sits between its two humps),
    /// [`EI_VIBRATION_TOLERANCE`] for EI and three-hump EI (a hump sits on the design point).
    /// Klipper's EI family comes from curve fits, so the actual value is within about
    /// 0.003 of this for damping ratios up to 0.1.
    pub fn design_vibration(self) -> f64 {
        match self {
            ShaperKind::Zv | ShaperKind::Mzv | ShaperKind::Zvd | ShaperKind::TwoHumpEi => 0.0,
            ShaperKind::Ei | ShaperKind::ThreeHumpEi => EI_VIBRATION_TOLERANCE,
        }
    }
}

impl fmt::Display for ShaperKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for ShaperKind {
    type Err = ShaperError;

    fn from_str(s: &str) -> Result<ShaperKind, ShaperError> {
        ShaperKind::from_name(s).ok_or_else(|| ShaperError::UnknownKind { name: s.to_owned() })
    }
}

/// Errors while designing a shaper.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ShaperError {
    /// The name is not one of Klipper's shapers.
    #[error("unknown input shaper '{name}' (expected zv, mzv, zvd, ei, 2hump_ei or 3hump_ei)")]
    UnknownKind {
        /// The name given.
        name: String,
    },
    /// The frequency is not positive and finite.
    #[error("{kind} shaper frequency must be positive and finite, got {frequency_hz} Hz")]
    InvalidFrequency {
        /// The shaper.
        kind: ShaperKind,
        /// The frequency given (Hz).
        frequency_hz: f64,
    },
    /// The damping ratio is negative, not finite or above what the shaper is defined for.
    #[error("{kind} shaper damping ratio must be in [0, {max}], got {damping_ratio}")]
    InvalidDamping {
        /// The shaper.
        kind: ShaperKind,
        /// The damping ratio given.
        damping_ratio: f64,
        /// [`ShaperKind::max_damping_ratio`] of the shaper.
        max: f64,
    },
}

/// An impulse train: `amplitudes[i]` at `times_s[i]`.
///
/// As designed, amplitudes are positive and sum to 1 and times increase from 0 (the
/// traditional, causal definition; [`apply`](InputShaper::apply) time-centres them).
/// A shaper built by hand should keep that form: at least one impulse, times
/// non-decreasing from 0, amplitudes summing to 1 (otherwise `apply` scales the command).
#[derive(Debug, Clone, PartialEq)]
pub struct InputShaper {
    /// Impulse amplitudes `A_i` (dimensionless, sum 1).
    pub amplitudes: Vec<f64>,
    /// Impulse times `t_i` (s), increasing, the first 0.
    pub times_s: Vec<f64>,
}

// Klipper's two-hump EI (`get_2hump_ei_shaper`): impulse i's time in undamped periods
// 1/f and its amplitude are cubic polynomials in the damping ratio ζ, coefficients
// [c0, c1, c2, c3] of c0 + c1 ζ + c2 ζ² + c3 ζ³ (Singhose et al. 1996 curve fits, V = 5 %).
const TWO_HUMP_EI_TIMES: [[f64; 4]; 4] = [
    [0.0, 0.0, 0.0, 0.0],
    [0.49890, 0.16270, -0.54262, 6.16180],
    [0.99748, 0.18382, -1.58270, 8.17120],
    [1.49920, -0.09297, -0.28338, 1.85710],
];
const TWO_HUMP_EI_AMPLITUDES: [[f64; 4]; 4] = [
    [0.16054, 0.76699, 2.26560, -1.22750],
    [0.33911, 0.45081, -2.58080, 1.73650],
    [0.34089, -0.61533, -0.68765, 0.42261],
    [0.15997, -0.60246, 1.00280, -0.93145],
];

// Klipper's three-hump EI (`get_3hump_ei_shaper`), same form as the two-hump tables.
const THREE_HUMP_EI_TIMES: [[f64; 4]; 5] = [
    [0.0, 0.0, 0.0, 0.0],
    [0.49974, 0.23834, 0.44559, 12.4720],
    [0.99849, 0.29808, -2.36460, 23.3990],
    [1.49870, 0.10306, -2.01390, 17.0320],
    [1.99960, -0.28231, 0.61536, 5.40450],
];
const THREE_HUMP_EI_AMPLITUDES: [[f64; 4]; 5] = [
    [0.11275, 0.76632, 3.29160, -1.44380],
    [0.23698, 0.61164, -2.57850, 4.85220],
    [0.30008, -0.19062, -2.14560, 0.13744],
    [0.23775, -0.73297, 0.46885, -2.08650],
    [0.11244, -0.45439, 0.96382, -1.46000],
];

/// c0 + c1 x + c2 x² + c3 x³ (Horner).
fn cubic(c: &[f64; 4], x: f64) -> f64 {
    c[0] + x * (c[1] + x * (c[2] + x * c[3]))
}

impl InputShaper {
    /// No shaping: one unit impulse at 0.
    pub fn identity() -> InputShaper {
        InputShaper {
            amplitudes: vec![1.0],
            times_s: vec![0.0],
        }
    }

    /// Designs `kind` for a mode of undamped natural frequency `frequency_hz` (Klipper's
    /// `shaper_freq`) and damping ratio `damping_ratio`, as Klipper's `shaper_defs.py`
    /// does, with the amplitudes then normalised to sum 1 (as `kin_shaper.c` does).
    ///
    /// With `d = √(1 − ζ²)`, damped period `t_d = 1/(f·d)` and `K = exp(−ζπ/d)` (the decay
    /// of the mode over half a damped period):
    /// - ZV: `A = [1, K]`, `t = [0, t_d/2]`;
    /// - ZVD: `A = [1, 2K, K²]`, `t = [0, t_d/2, t_d]`;
    /// - MZV: `A = [a, (√2 − 1)·K', a·K'²]` with `a = 1 − 1/√2`, `K' = exp(−0.75·ζπ/d)`,
    ///   `t = [0, 0.375·t_d, 0.75·t_d]`;
    /// - EI (`V` = [`EI_VIBRATION_TOLERANCE`]): Klipper's curve fit in ζ and V,
    ///   `A = [a1, 1 − a1 − a3, a3]` at `t = [0, t2·t_d, t_d]` with
    ///   `a1 = (0.24968 + 0.24961V) + (0.80008 + 1.23328V)ζ + (0.49599 + 3.17316V)ζ²`,
    ///   `a3 = (0.25149 + 0.21474V) + (−0.83249 + 1.41498V)ζ + (0.85181 − 4.90094V)ζ²`,
    ///   `t2 = 0.4999 + V·[(0.46159 + 8.57843V)ζ + (4.26169 − 108.644V)ζ²
    ///   + (1.75601 + 336.989V)ζ³]`;
    /// - 2-hump and 3-hump EI: per-impulse cubic polynomials in ζ for the amplitudes and
    ///   for the times in undamped periods `1/f` (Klipper's tables, V = 5 %).
    ///
    /// The design mode is cancelled exactly by ZV, MZV and ZVD; Klipper's EI family
    /// leaves about [`ShaperKind::design_vibration`] there.
    ///
    /// Errors: a frequency that is not positive and finite, a damping ratio that is not
    /// in `[0, kind.max_damping_ratio()]`.
    pub fn design(
        kind: ShaperKind,
        frequency_hz: f64,
        damping_ratio: f64,
    ) -> Result<InputShaper, ShaperError> {
        if !(frequency_hz.is_finite() && frequency_hz > 0.0) {
            return Err(ShaperError::InvalidFrequency { kind, frequency_hz });
        }
        let max = kind.max_damping_ratio();
        if !(damping_ratio.is_finite() && (0.0..=max).contains(&damping_ratio)) {
            return Err(ShaperError::InvalidDamping {
                kind,
                damping_ratio,
                max,
            });
        }
        let zeta = damping_ratio;
        // Damped-frequency factor d = √(1 − ζ²): the mode rings at f_d = f·d.
        let d = (1.0 - zeta * zeta).sqrt();
        // Damped period t_d = 1 / f_d (s).
        let t_d_s = 1.0 / (frequency_hz * d);
        let (amplitudes, times_s) = match kind {
            ShaperKind::Zv => {
                // Singer & Seering: two impulses half a damped period apart whose
                // vibrations cancel: 1 − K·e^{ζω t_d/2} = 0 gives K = e^{−ζπ/d}.
                let k = (-zeta * PI / d).exp();
                (vec![1.0, k], vec![0.0, 0.5 * t_d_s])
            }
            ShaperKind::Zvd => {
                // ZV convolved with itself: zero vibration and zero derivative with
                // respect to frequency at the design mode.
                let k = (-zeta * PI / d).exp();
                (vec![1.0, 2.0 * k, k * k], vec![0.0, 0.5 * t_d_s, t_d_s])
            }
            ShaperKind::Mzv => Self::mzv(zeta, d, t_d_s),
            ShaperKind::Ei => Self::ei(zeta, t_d_s),
            ShaperKind::TwoHumpEi => Self::from_expansion(
                &TWO_HUMP_EI_TIMES,
                &TWO_HUMP_EI_AMPLITUDES,
                zeta,
                frequency_hz,
            ),
            ShaperKind::ThreeHumpEi => Self::from_expansion(
                &THREE_HUMP_EI_TIMES,
                &THREE_HUMP_EI_AMPLITUDES,
                zeta,
                frequency_hz,
            ),
        };
        let sum: f64 = amplitudes.iter().sum();
        Ok(InputShaper {
            amplitudes: amplitudes.into_iter().map(|a| a / sum).collect(),
            times_s,
        })
    }

    /// Klipper's MZV (`get_mzv_shaper` with its defaults n = 3 impulses, duration
    /// t = 0.75 damped periods).
    ///
    /// Klipper places the impulses evenly at `t_j = j·t/(n − 1)` (in damped periods) and
    /// solves `Σ A = 1` with zero vibration at the frequencies `1 + i/τ` (i = 0…n − 2),
    /// `τ = t(n − 2)/(n − 2t − 1) = 1.5`, i.e. at 1 and 5/3 times the design frequency.
    /// For n = 3, t = 0.75 the phases are 0, 3π/4, 3π/2 (and 0, 5π/4, 5π/2), and the
    /// solution is `A = [a, √2·a, a]`, `a = 1 − 1/√2` (so `√2·a = √2 − 1`). Damping then
    /// scales impulse j by `K'^j`, `K' = exp(−2tζπ/((n − 1)d)) = exp(−0.75·ζπ/d)`, which
    /// makes the vibration at the damped design mode exactly zero again.
    fn mzv(zeta: f64, d: f64, t_d_s: f64) -> (Vec<f64>, Vec<f64>) {
        let a = 1.0 - 1.0 / SQRT_2;
        let k = (-0.75 * zeta * PI / d).exp();
        (
            vec![a, (SQRT_2 - 1.0) * k, a * k * k],
            vec![0.0, 0.375 * t_d_s, 0.75 * t_d_s],
        )
    }

    /// Klipper's EI (`get_ei_shaper`, `v_tol` = V = [`EI_VIBRATION_TOLERANCE`]): the
    /// Singhose et al. curve fit of the damped EI shaper, quadratic in ζ for the outer
    /// amplitudes and cubic in ζ for the middle time:
    /// - `a1 = (0.24968 + 0.24961V) + (0.80008 + 1.23328V)ζ + (0.49599 + 3.17316V)ζ²`,
    /// - `a3 = (0.25149 + 0.21474V) + (−0.83249 + 1.41498V)ζ + (0.85181 − 4.90094V)ζ²`,
    /// - `a2 = 1 − a1 − a3`,
    /// - `t2 = 0.4999 + (0.46159 + 8.57843V)Vζ + (4.26169 − 108.644V)Vζ²
    ///   + (1.75601 + 336.989V)Vζ³`,
    ///
    /// at times `[0, t2·t_d, t_d]`. Undamped it tends to the exact EI,
    /// `A = [(1 + V)/4, (1 − V)/2, (1 + V)/4]` at `[0, t_d/2, t_d]`.
    fn ei(zeta: f64, t_d_s: f64) -> (Vec<f64>, Vec<f64>) {
        let v = EI_VIBRATION_TOLERANCE;
        let a1 = cubic(
            &[
                0.24968 + 0.24961 * v,
                0.80008 + 1.23328 * v,
                0.49599 + 3.17316 * v,
                0.0,
            ],
            zeta,
        );
        let a3 = cubic(
            &[
                0.25149 + 0.21474 * v,
                -0.83249 + 1.41498 * v,
                0.85181 - 4.90094 * v,
                0.0,
            ],
            zeta,
        );
        let a2 = 1.0 - a1 - a3;
        let t2 = cubic(
            &[
                0.4999,
                (0.46159 + 8.57843 * v) * v,
                (4.26169 - 108.644 * v) * v,
                (1.75601 + 336.989 * v) * v,
            ],
            zeta,
        );
        (vec![a1, a2, a3], vec![0.0, t2 * t_d_s, t_d_s])
    }

    /// Klipper's multi-hump EI (`_get_shaper_from_expansion_coeffs`): impulse i at
    /// `T_i(ζ)/f` with amplitude `A_i(ζ)`, each a cubic polynomial in ζ from the tables.
    /// Times are in undamped periods `1/f` here; the polynomials absorb the damped-period
    /// stretch.
    fn from_expansion<const N: usize>(
        times: &[[f64; 4]; N],
        amplitudes: &[[f64; 4]; N],
        zeta: f64,
        frequency_hz: f64,
    ) -> (Vec<f64>, Vec<f64>) {
        let period_s = 1.0 / frequency_hz;
        (
            amplitudes.iter().map(|c| cubic(c, zeta)).collect(),
            times.iter().map(|c| cubic(c, zeta) * period_s).collect(),
        )
    }

    /// `kind` tuned to an axis model: its undamped natural frequency √(k/m)/(2π) and its
    /// damping ratio c/(2√(km)).
    /// The firmware's own shapers of x and y as a profile configures them
    /// (`firmware.input_shaper`; an axis without one is the identity), or `None` when it
    /// configures none.
    pub fn configured(
        profile: &crate::profile::Profile,
    ) -> Result<Option<[InputShaper; 2]>, ShaperError> {
        let Some(axes) = profile
            .firmware
            .input_shaper
            .as_ref()
            .filter(|a| a.iter().any(Option::is_some))
        else {
            return Ok(None);
        };
        let design = |s: &Option<crate::profile::FirmwareShaper>| match s {
            None => Ok(InputShaper::identity()),
            Some(s) => {
                let kind =
                    ShaperKind::from_name(&s.kind).ok_or_else(|| ShaperError::UnknownKind {
                        name: s.kind.clone(),
                    })?;
                InputShaper::design(kind, s.frequency_hz, s.damping_ratio)
            }
        };
        Ok(Some([design(&axes[0])?, design(&axes[1])?]))
    }

    pub fn for_axis(kind: ShaperKind, model: &AxisModel) -> Result<InputShaper, ShaperError> {
        InputShaper::design(kind, model.natural_frequency_hz(), model.damping_ratio())
    }

    /// Time from the first to the last impulse (s).
    pub fn duration_s(&self) -> f64 {
        match (self.times_s.first(), self.times_s.last()) {
            (Some(first), Some(last)) => last - first,
            _ => 0.0,
        }
    }

    /// Amplitude-weighted mean impulse time `t̄ = Σ A_i t_i / Σ A_i` (s): the mean delay
    /// of the causal shaper, which [`apply`](Self::apply) removes (Klipper's
    /// `shift_pulses`).
    pub fn centroid_s(&self) -> f64 {
        let sum: f64 = self.amplitudes.iter().sum();
        let moment: f64 = self
            .amplitudes
            .iter()
            .zip(&self.times_s)
            .map(|(a, t)| a * t)
            .sum();
        moment / sum
    }

    /// Impulse times shifted so that their amplitude-weighted mean is 0 (s): negative
    /// times act ahead of the command, positive ones behind it.
    pub fn centred_times_s(&self) -> Vec<f64> {
        let centroid_s = self.centroid_s();
        self.times_s.iter().map(|t| t - centroid_s).collect()
    }

    /// Shapes a command `u` (mm) sampled every `ts_s` seconds, time-centred: sample k of
    /// the result is `Σ A_i · u(k·Ts − (t_i − t̄))`, with `t̄` = [`centroid_s`](Self::centroid_s).
    ///
    /// Because the amplitudes sum to 1 and `Σ A_i (t_i − t̄) = 0`, a constant and a
    /// constant-velocity ramp pass through unchanged: the shaped motion is not delayed on
    /// average (Klipper shifts its impulses the same way; it can because it plans ahead).
    /// Impulse times are not multiples of Ts, so `u` between samples is linearly
    /// interpolated (the first-order hold of CONTRACTS §1), and `u` is taken as constant
    /// (at rest) before its first and after its last sample.
    ///
    /// The result has the same length as `u`. That keeps the whole shaped motion only if
    /// `u` rests at its first value for at least `t̄` and at its last value for at least
    /// `duration_s() − t̄`. Otherwise the shaped command's start is cut (its first sample
    /// is no longer `u[0]`: the shaper would have moved ahead of the command's start) and
    /// its end is cut (its last sample has not yet reached `u[n − 1]`); use
    /// [`apply_extended`](Self::apply_extended) or pad `u` with rest samples then.
    ///
    /// # Panics
    /// If `ts_s` is not positive and finite.
    pub fn apply(&self, u: &[f64], ts_s: f64) -> Vec<f64> {
        let delays_s = self.centred_times_s();
        self.convolve(u, ts_s, &delays_s, u.len())
    }

    /// Shapes `u` with the causal shaper, `Σ A_i · u(k·Ts − t_i)`, and extends the result
    /// by `⌈t_n/Ts⌉` samples at the end (`t_n` the last impulse time, the shaper's
    /// duration), so it starts at `u[0]` and ends at `u[n − 1]` whatever the command does
    /// near its ends. It lags the command by `t̄` on average; otherwise as
    /// [`apply`](Self::apply) (linear interpolation, constant outside `u`). An empty `u`
    /// gives an empty result.
    ///
    /// # Panics
    /// If `ts_s` is not positive and finite.
    pub fn apply_extended(&self, u: &[f64], ts_s: f64) -> Vec<f64> {
        assert!(
            ts_s.is_finite() && ts_s > 0.0,
            "sample time must be positive and finite, got {ts_s} s"
        );
        if u.is_empty() {
            return Vec::new();
        }
        // The last impulse acts t_n after the command's last sample; t_n is the duration
        // for a shaper whose first impulse is at 0.
        let t_last_s = self.times_s.iter().copied().fold(0.0, f64::max);
        let extra = (t_last_s / ts_s).ceil() as usize;
        self.convolve(u, ts_s, &self.times_s, u.len() + extra)
    }

    /// `y[k] = Σ A_i · u(k − delays_s[i]/Ts)` for k < `len`, u linearly interpolated
    /// between samples and held constant outside them.
    fn convolve(&self, u: &[f64], ts_s: f64, delays_s: &[f64], len: usize) -> Vec<f64> {
        assert!(
            ts_s.is_finite() && ts_s > 0.0,
            "sample time must be positive and finite, got {ts_s} s"
        );
        if u.is_empty() {
            return Vec::new();
        }
        let last = u.len() as i64 - 1;
        let at = |j: i64| u[j.clamp(0, last) as usize];
        let mut y = vec![0.0; len];
        for (&a, &delay_s) in self.amplitudes.iter().zip(delays_s) {
            // Sample k reads u at index k − delay/Ts = k + whole + frac, frac in [0, 1).
            let shift = -delay_s / ts_s;
            let whole = shift.floor();
            let frac = shift - whole;
            let whole = whole as i64;
            for (k, yk) in y.iter_mut().enumerate() {
                let j = k as i64 + whole;
                *yk += a * ((1.0 - frac) * at(j) + frac * at(j + 1));
            }
        }
        y
    }

    /// Fraction of vibration left in a mode of undamped natural frequency `frequency_hz`
    /// and damping ratio `damping_ratio` (0 ≤ ζ < 1) after a step is shaped, relative to
    /// the unshaped step, measured after the last impulse (Singer & Seering 1990; as
    /// Klipper's `_estimate_shaper`):
    ///
    /// `V = |Σ A_i · e^{−ζω(t_n − t_i)} · e^{jω_d t_i}| / Σ A_i`, ω = 2πf, ω_d = ω√(1 − ζ²).
    ///
    /// 1 for [`identity`](Self::identity). Shifting every impulse by the same time (as
    /// the time-centring of [`apply`](Self::apply) does) leaves V unchanged: it compares
    /// the vibration after the last impulse with that of a step at the first impulse.
    pub fn residual_vibration(&self, frequency_hz: f64, damping_ratio: f64) -> f64 {
        let omega = 2.0 * PI * frequency_hz;
        let decay = damping_ratio * omega;
        let omega_d = omega * (1.0 - damping_ratio * damping_ratio).sqrt();
        let t_last_s = self.times_s.last().copied().unwrap_or(0.0);
        let (mut re, mut im, mut sum) = (0.0, 0.0, 0.0);
        for (&a, &t_s) in self.amplitudes.iter().zip(&self.times_s) {
            let w = a * (-decay * (t_last_s - t_s)).exp();
            re += w * (omega_d * t_s).cos();
            im += w * (omega_d * t_s).sin();
            sum += a;
        }
        re.hypot(im) / sum
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::profile::Profile;

    /// The project's default axis (m = 1 kg, c = 15.7 kg/s, k = 24674 kg/s²), rounded.
    const F_HZ: f64 = 25.0;
    const ZETA: f64 = 0.05;
    const TS_S: f64 = 0.001;

    fn design(kind: ShaperKind) -> InputShaper {
        InputShaper::design(kind, F_HZ, ZETA).unwrap()
    }

    #[test]
    fn amplitudes_sum_to_one_and_times_increase() {
        for kind in ShaperKind::ALL {
            for zeta in [0.0, 0.05, 0.1, kind.max_damping_ratio()] {
                let s = InputShaper::design(kind, F_HZ, zeta).unwrap();
                assert_eq!(s.amplitudes.len(), s.times_s.len(), "{kind}");
                let sum: f64 = s.amplitudes.iter().sum();
                assert!((sum - 1.0).abs() < 1e-12, "{kind} ζ={zeta}: sum {sum}");
                assert!(s.amplitudes.iter().all(|&a| a > 0.0), "{kind} ζ={zeta}");
                assert_eq!(s.times_s[0], 0.0, "{kind}");
                assert!(
                    s.times_s.windows(2).all(|w| w[1] > w[0]),
                    "{kind} ζ={zeta}: {:?}",
                    s.times_s
                );
            }
        }
    }

    #[test]
    fn impulse_counts_and_durations_are_klippers() {
        // Durations in damped periods t_d (ZV…EI) or undamped periods 1/f (multi-hump).
        let t_d_s = 1.0 / (F_HZ * (1.0 - ZETA * ZETA).sqrt());
        let expected = [
            (ShaperKind::Zv, 2, 0.5 * t_d_s),
            (ShaperKind::Mzv, 3, 0.75 * t_d_s),
            (ShaperKind::Zvd, 3, t_d_s),
            (ShaperKind::Ei, 3, t_d_s),
            (ShaperKind::TwoHumpEi, 4, 0.0597630075),
            (ShaperKind::ThreeHumpEi, 5, 0.0795079385),
        ];
        for (kind, n, duration_s) in expected {
            let s = design(kind);
            assert_eq!(s.amplitudes.len(), n, "{kind}");
            assert!(
                (s.duration_s() - duration_s).abs() < 1e-12,
                "{kind}: {} s vs {duration_s} s",
                s.duration_s()
            );
        }
    }

    #[test]
    fn zero_vibration_shapers_cancel_their_design_mode() {
        for kind in [ShaperKind::Zv, ShaperKind::Mzv, ShaperKind::Zvd] {
            for (f_hz, zeta) in [(F_HZ, ZETA), (25.0, 0.0), (40.0, 0.1), (60.0, 0.3)] {
                let s = InputShaper::design(kind, f_hz, zeta).unwrap();
                let v = s.residual_vibration(f_hz, zeta);
                assert!(v < 1e-9, "{kind} at {f_hz} Hz ζ={zeta}: {v}");
                assert!(kind.design_vibration() == 0.0);
            }
        }
    }

    #[test]
    fn ei_family_leaves_its_design_vibration_at_the_design_point() {
        // Klipper's EI shapers are curve fits: V ≈ 5 % at the design mode for EI and
        // three-hump EI, ≈ 0 for two-hump EI (design mode between its two humps).
        // Computed from Klipper's definitions: EI 0.04878/0.05034/0.05062, 2-hump
        // 0.00323/0.00111/0.00051, 3-hump 0.05054/0.04966/0.04920 for ζ = 0/0.05/0.1.
        for kind in [
            ShaperKind::Ei,
            ShaperKind::TwoHumpEi,
            ShaperKind::ThreeHumpEi,
        ] {
            for zeta in [0.0, 0.05, 0.1] {
                let s = InputShaper::design(kind, F_HZ, zeta).unwrap();
                let v = s.residual_vibration(F_HZ, zeta);
                let want = kind.design_vibration();
                assert!((v - want).abs() < 0.0035, "{kind} ζ={zeta}: {v} vs {want}");
            }
        }
        assert_eq!(ShaperKind::Ei.design_vibration(), 0.05);
    }

    #[test]
    fn undamped_ei_tends_to_the_exact_ei() {
        // Exact undamped EI: [(1+V)/4, (1−V)/2, (1+V)/4] at [0, T/2, T].
        let s = InputShaper::design(ShaperKind::Ei, F_HZ, 0.0).unwrap();
        let v = EI_VIBRATION_TOLERANCE;
        for (a, want) in
            s.amplitudes
                .iter()
                .zip([(1.0 + v) / 4.0, (1.0 - v) / 2.0, (1.0 + v) / 4.0])
        {
            assert!((a - want).abs() < 1e-3, "{a} vs {want}");
        }
        // Middle impulse at 0.4999 periods (Klipper's fit) instead of 0.5.
        assert!((s.times_s[1] * F_HZ - 0.5).abs() < 2e-4);
    }

    #[test]
    fn insensitive_shapers_tolerate_frequency_error() {
        // ±20 % frequency error (20 and 30 Hz) at ζ = 0.05: the EI family stays at about
        // the 5 % design tolerance, ZV leaves over a quarter of the vibration.
        for kind in [
            ShaperKind::Ei,
            ShaperKind::TwoHumpEi,
            ShaperKind::ThreeHumpEi,
        ] {
            let s = design(kind);
            for f_hz in [20.0, 30.0] {
                let v = s.residual_vibration(f_hz, ZETA);
                assert!(v < 0.055, "{kind} at {f_hz} Hz: {v}");
            }
        }
        let zv = design(ShaperKind::Zv);
        assert!(zv.residual_vibration(20.0, ZETA) > 0.25);
        assert!(zv.residual_vibration(30.0, ZETA) > 0.25);
        // Robustness grows ZV < MZV < ZVD < EI at +20 %.
        let at_30: Vec<f64> = [
            ShaperKind::Zv,
            ShaperKind::Mzv,
            ShaperKind::Zvd,
            ShaperKind::Ei,
        ]
        .into_iter()
        .map(|k| design(k).residual_vibration(30.0, ZETA))
        .collect();
        assert!(at_30.windows(2).all(|w| w[1] < w[0]), "{at_30:?}");
    }

    #[test]
    fn zv_and_zvd_match_hand_values_for_the_default_axis() {
        // f = 25 Hz, ζ = 0.05: d = √(1 − 0.0025) = 0.998749217771909,
        // K = exp(−0.05π/d) = 0.8544678930067565, t_d/2 = 0.5/(25 d) = 0.020025046972870355 s.
        let half_s = 0.020025046972870355;
        let zv = design(ShaperKind::Zv);
        // A = [1, K]/(1 + K).
        let want_zv = [0.5392382385109088, 0.4607617614890911];
        for (a, w) in zv.amplitudes.iter().zip(want_zv) {
            assert!((a - w).abs() < 1e-12, "{a} vs {w}");
        }
        assert!((zv.times_s[1] - half_s).abs() < 1e-15);
        // t̄ = K/(1 + K) · t_d/2.
        assert!((zv.centroid_s() - 0.009226775917121536).abs() < 1e-15);

        let zvd = design(ShaperKind::Zvd);
        // A = [1, 2K, K²]/(1 + K)².
        let want_zvd = [0.2907778778723478, 0.49692072127712206, 0.2123014008505301];
        for (a, w) in zvd.amplitudes.iter().zip(want_zvd) {
            assert!((a - w).abs() < 1e-12, "{a} vs {w}");
        }
        assert!((zvd.times_s[1] - half_s).abs() < 1e-15);
        assert!((zvd.times_s[2] - 2.0 * half_s).abs() < 1e-15);
        // t̄ = K/(1 + K) · t_d, twice ZV's.
        assert!((zvd.centroid_s() - 0.018453551834243076).abs() < 1e-15);
    }

    #[test]
    fn mzv_matches_klippers_zero_placement() {
        // Undamped, Klipper's MZV cancels 1 and 5/3 times its design frequency.
        let s = InputShaper::design(ShaperKind::Mzv, F_HZ, 0.0).unwrap();
        let a = 1.0 - 1.0 / SQRT_2;
        for (got, want) in s.amplitudes.iter().zip([a, SQRT_2 - 1.0, a]) {
            assert!((got - want).abs() < 1e-15);
        }
        assert!(s.residual_vibration(F_HZ, 0.0) < 1e-12);
        assert!(s.residual_vibration(F_HZ * 5.0 / 3.0, 0.0) < 1e-12);
        assert!(s.residual_vibration(F_HZ * 4.0 / 3.0, 0.0) > 0.1);
    }

    #[test]
    fn for_axis_tunes_to_the_axis_mode() {
        let model = Profile::paper_profile().axes.x.model;
        for kind in ShaperKind::ALL {
            let s = InputShaper::for_axis(kind, &model).unwrap();
            let direct =
                InputShaper::design(kind, model.natural_frequency_hz(), model.damping_ratio())
                    .unwrap();
            assert_eq!(s, direct);
        }
        let zv = InputShaper::for_axis(ShaperKind::Zv, &model).unwrap();
        let f_hz = (model.stiffness_kg_s2 / model.mass_kg).sqrt() / (2.0 * PI);
        let zeta = model.damping_kg_s / (2.0 * (model.stiffness_kg_s2 * model.mass_kg).sqrt());
        assert!(zv.residual_vibration(f_hz, zeta) < 1e-9);
        // And it is the 25 Hz / 0.05 shaper to within the model's rounding.
        assert!((zv.times_s[1] - design(ShaperKind::Zv).times_s[1]).abs() < 1e-6);
    }

    #[test]
    fn design_rejects_bad_parameters() {
        let err = InputShaper::design(ShaperKind::Zv, 0.0, 0.05).unwrap_err();
        assert_eq!(
            err.to_string(),
            "zv shaper frequency must be positive and finite, got 0 Hz"
        );
        assert!(InputShaper::design(ShaperKind::Zv, f64::NAN, 0.05).is_err());
        assert!(InputShaper::design(ShaperKind::Zv, f64::INFINITY, 0.05).is_err());
        assert!(InputShaper::design(ShaperKind::Ei, 25.0, -0.01).is_err());
        assert!(InputShaper::design(ShaperKind::Zvd, 25.0, 1.0).is_err());
        let err = InputShaper::design(ShaperKind::ThreeHumpEi, 25.0, 0.25).unwrap_err();
        assert_eq!(
            err.to_string(),
            "3hump_ei shaper damping ratio must be in [0, 0.2], got 0.25"
        );
    }

    #[test]
    fn from_name_round_trips_every_kind() {
        for kind in ShaperKind::ALL {
            assert_eq!(ShaperKind::from_name(kind.name()), Some(kind));
            assert_eq!(kind.name().parse::<ShaperKind>(), Ok(kind));
            assert_eq!(kind.to_string(), kind.name());
        }
        assert_eq!(
            ShaperKind::from_name("2hump-ei"),
            Some(ShaperKind::TwoHumpEi)
        );
        assert_eq!(
            ShaperKind::from_name("3HUMP_EI"),
            Some(ShaperKind::ThreeHumpEi)
        );
        assert_eq!(ShaperKind::from_name("MZV"), Some(ShaperKind::Mzv));
        assert_eq!(ShaperKind::from_name("zvdd"), None);
        assert_eq!(
            "fbs".parse::<ShaperKind>().unwrap_err().to_string(),
            "unknown input shaper 'fbs' (expected zv, mzv, zvd, ei, 2hump_ei or 3hump_ei)"
        );
    }

    #[test]
    fn shaping_a_constant_leaves_it_unchanged() {
        let u = vec![3.7; 300];
        for kind in ShaperKind::ALL {
            let s = design(kind);
            for y in [s.apply(&u, TS_S), s.apply_extended(&u, TS_S)] {
                assert!(y.iter().all(|v| (v - 3.7).abs() < 1e-12), "{kind}");
            }
        }
    }

    /// Rest 0.2 s at 5 mm, ramp 1 s at 50 mm/s, rest 0.2 s.
    fn ramp_mm() -> Vec<f64> {
        (0..1400)
            .map(|k| {
                let t = (k as f64 - 200.0) * TS_S;
                5.0 + 50.0 * t.clamp(0.0, 1.0)
            })
            .collect()
    }

    #[test]
    fn time_centred_shaping_does_not_lag_a_ramp() {
        let u = ramp_mm();
        for kind in ShaperKind::ALL {
            let s = design(kind);
            let y = s.apply(&u, TS_S);
            assert_eq!(y.len(), u.len());
            // Away from the ramp's corners (every impulse within the ramp) the shaped
            // command equals the command: no lag.
            for k in 300..1100 {
                assert!(
                    (y[k] - u[k]).abs() < 1e-9,
                    "{kind} sample {k}: {} vs {}",
                    y[k],
                    u[k]
                );
            }
            // Rest long enough at both ends: starts and ends exactly at rest.
            assert!((y[0] - 5.0).abs() < 1e-12, "{kind}");
            assert!((y[1399] - 55.0).abs() < 1e-12, "{kind}");
            // The corners are smoothed, not copied.
            assert!((y[200] - u[200]).abs() > 1e-3, "{kind}");
        }
    }

    #[test]
    fn causal_shaping_lags_a_ramp_by_the_centroid() {
        let u = ramp_mm();
        for kind in ShaperKind::ALL {
            let s = design(kind);
            let y = s.apply_extended(&u, TS_S);
            let lag_mm = 50.0 * s.centroid_s();
            for k in 300..1100 {
                assert!((y[k] - (u[k] - lag_mm)).abs() < 1e-9, "{kind} sample {k}");
            }
        }
    }

    #[test]
    fn apply_extended_keeps_the_whole_shaped_motion() {
        // A step 5 samples before the end: too close for the same-length result.
        let mut u = vec![0.0; 100];
        u[95..].fill(1.0);
        for kind in ShaperKind::ALL {
            let s = design(kind);
            let y = s.apply_extended(&u, TS_S);
            let extra = (s.duration_s() / TS_S).ceil() as usize;
            assert_eq!(y.len(), u.len() + extra, "{kind}");
            assert_eq!(y[0], 0.0);
            assert!((y[y.len() - 1] - 1.0).abs() < 1e-12, "{kind}");
            // The same-length, time-centred result is cut before it reaches the end.
            let cut = s.apply(&u, TS_S);
            assert!((cut[99] - 1.0).abs() > 1e-3, "{kind}");
        }
    }

    #[test]
    fn impulses_between_samples_read_the_linear_interpolation() {
        // One impulse 2.5 samples late: reads halfway between samples k−3 and k−2.
        let s = InputShaper {
            amplitudes: vec![1.0],
            times_s: vec![2.5 * TS_S],
        };
        let u: Vec<f64> = (0..10).map(|k| (k * k) as f64).collect();
        let y = s.apply_extended(&u, TS_S);
        assert_eq!(y.len(), 13);
        for (k, yk) in y.iter().enumerate() {
            let at = |j: i64| u[j.clamp(0, 9) as usize];
            let want = 0.5 * (at(k as i64 - 3) + at(k as i64 - 2));
            assert!((yk - want).abs() < 1e-12, "sample {k}: {yk} vs {want}");
        }
        // Centred, a single impulse is no shaping at all.
        assert_eq!(s.apply(&u, TS_S), u);
        assert_eq!(InputShaper::identity().apply(&u, TS_S), u);
        assert!(s.apply(&[], TS_S).is_empty());
    }

    /// Simulates the paper's axis m·ÿ + c·ẏ + k·y = c·u̇ + k·u (25 Hz, ζ = 0.05) driven by
    /// the first-order hold of `u`, from rest at u[0], with RK4 at Ts/10; returns y at
    /// the samples.
    fn simulate_axis_mm(u: &[f64]) -> Vec<f64> {
        let omega = 2.0 * PI * F_HZ;
        let (c_per_m, k_per_m) = (2.0 * ZETA * omega, omega * omega);
        const SUBSTEPS: usize = 10;
        let h = TS_S / SUBSTEPS as f64;
        let (mut y, mut v) = (u[0], 0.0);
        let mut out = vec![y];
        for w in u.windows(2) {
            let du = (w[1] - w[0]) / TS_S;
            let accel =
                |tau: f64, y: f64, v: f64| c_per_m * (du - v) + k_per_m * (w[0] + du * tau - y);
            for i in 0..SUBSTEPS {
                let tau = i as f64 * h;
                let (k1y, k1v) = (v, accel(tau, y, v));
                let (k2y, k2v) = (
                    v + 0.5 * h * k1v,
                    accel(tau + 0.5 * h, y + 0.5 * h * k1y, v + 0.5 * h * k1v),
                );
                let (k3y, k3v) = (
                    v + 0.5 * h * k2v,
                    accel(tau + 0.5 * h, y + 0.5 * h * k2y, v + 0.5 * h * k2v),
                );
                let (k4y, k4v) = (v + h * k3v, accel(tau + h, y + h * k3y, v + h * k3v));
                y += h / 6.0 * (k1y + 2.0 * k2y + 2.0 * k3y + k4y);
                v += h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v);
            }
            out.push(y);
        }
        out
    }

    #[test]
    fn shaped_step_leaves_little_vibration_in_the_axis() {
        // A 1 mm step at 0.1 s; vibration measured as the largest |y − 1| over 0.3–1 s,
        // after every shaper has finished.
        let step_mm: Vec<f64> = (0..1000).map(|k| if k < 100 { 0.0 } else { 1.0 }).collect();
        let vibration = |u: &[f64]| {
            simulate_axis_mm(u)[300..]
                .iter()
                .fold(0.0_f64, |m, y| m.max((y - 1.0).abs()))
        };
        let unshaped = vibration(&step_mm);
        assert!(unshaped > 0.1, "{unshaped}");
        for kind in ShaperKind::ALL {
            let s = design(kind);
            let ratio = vibration(&s.apply(&step_mm, TS_S)) / unshaped;
            // In continuous time the centred shaper's impulses start t̄ earlier than the
            // step, so at equal absolute time the ratio is V·e^{ζω(t_n − t̄)}; sampling
            // and interpolation add under 1e-4 (simulated: zv 8e-5, ei 0.0595 vs 0.0596).
            let omega = 2.0 * PI * F_HZ;
            let expected = s.residual_vibration(F_HZ, ZETA)
                * (ZETA * omega * (s.duration_s() - s.centroid_s())).exp();
            assert!(ratio < 0.1, "{kind}: ratio {ratio}");
            assert!(
                (ratio - expected).abs() < 1e-3,
                "{kind}: simulated {ratio}, formula {expected}"
            );
        }
        // And the identity leaves it all.
        let same = vibration(&InputShaper::identity().apply(&step_mm, TS_S)) / unshaped;
        assert!((same - 1.0).abs() < 1e-12);
    }
}
