//! Controller settings from the printer, not from the paper: the B-spline degree, knot
//! spacing, window and batch of each axis, chosen from the profile's modes and the
//! firmware's byte budget (docs/CONTROL.md, "Settings from the printer").
//!
//! The paper's settings (degree 5, knots every 10 samples, N_w = 200, N_p = 100) were made
//! for its 25 Hz printer. On a 58 Hz axis a 10 ms knot spacing cannot carry what the
//! inverse of the axis needs (the command must lead the carriage by m·a/k wherever the
//! acceleration changes, within a fraction of the mode's period), and a degree-5 command
//! has to be cut into many more G-code segments than the firmware's host takes in. The
//! rule here:
//!
//! - **degree 1**: the command is piecewise linear in time, which is exactly what `G1`
//!   segments at constant feedrate carry, so the file executes the command the solve
//!   planned (the segment tolerance merges collinear pieces);
//! - **knot spacing** κ: each axis asks for a quarter of its mode's period (the command
//!   must be able to move within a fraction of the period it cancels); a `G1` moves both
//!   axes at once, so the knots are shared (vertices of the two axes at different times
//!   would double the segments): the geometric mean of the two quarter periods, but no
//!   shorter than the firmware's byte budget allows a segment on average
//!   ([`SEGMENT_BYTES`] per segment at `firmware.max_bytes_per_s`), within
//!   [`MIN_KNOT_SAMPLES`]…[`MAX_KNOT_SAMPLES`] samples;
//! - **batch** N_p: a multiple of κ near the controller's batch time; **window** N_w: the
//!   smallest multiple covering [`WINDOW_S`].
//!
//! The motion law (constant acceleration or jerk-limited S-curves) was measured and did
//! not change the best spacing on the bundled profiles (the knot spacing bounds what the
//! command can do near the mode, and the byte budget what the file can carry), so it does
//! not enter the rule.
//!
//! ```
//! use hfbf_gcode::control::settings::printer_configs;
//! use hfbf_gcode::profile::Profile;
//!
//! // The embedded default: x at 50 Hz, y at 40 Hz (quarter periods 5 and 6.25 ms).
//! let [x, y] = printer_configs(&Profile::default_profile(), 0.02);
//! assert_eq!((x.degree, x.knot_spacing, y.knot_spacing), (1, 6, 6));
//! assert_eq!((x.batch, x.window), (18, 204));
//! ```

use super::fbs::FbfConfig;
use crate::profile::{AxisModel, Profile};

/// Bytes of a typical shaped segment line (`G1 X146.5436 Y150.3779 E.00514 F1283` and its
/// newline: 36.6 on average over the BambuStudio K1 file's shaped output), for the byte
/// budget's knot spacing.
pub const SEGMENT_BYTES: f64 = 36.0;
/// Shortest knot spacing (samples).
pub const MIN_KNOT_SAMPLES: usize = 2;
/// Longest knot spacing (samples).
pub const MAX_KNOT_SAMPLES: usize = 20;
/// Shortest preview window (s): the paper's 200 samples at 1 kHz.
pub const WINDOW_S: f64 = 0.2;
/// Batch time of the standard FBF (s): the paper's 100 samples.
pub const FBS_BATCH_S: f64 = 0.1;
/// Batch time of the improved hybrid FBF (s): it retrains after every batch.
pub const HYBRID_BATCH_S: f64 = 0.02;

/// The shared knot spacing of a printer (samples): the geometric mean of the axes' quarter
/// mode periods, but no shorter than the byte budget's spacing (rounded up: the knots alone
/// never overdraw it).
pub fn knot_spacing(profile: &Profile) -> usize {
    let ts = profile.sample_time_s;
    let quarter = |m: &AxisModel| 0.25 / m.natural_frequency_hz() / ts;
    let mode = (quarter(&profile.axes.x.model) * quarter(&profile.axes.y.model)).sqrt();
    let budget = SEGMENT_BYTES / profile.firmware.max_bytes_per_s / ts;
    let k = mode.round().max(budget.ceil());
    if k.is_finite() {
        (k as usize).clamp(MIN_KNOT_SAMPLES, MAX_KNOT_SAMPLES)
    } else {
        MAX_KNOT_SAMPLES
    }
}

/// The B-spline settings of both axes for a printer, batches of about `batch_s` seconds.
pub fn printer_configs(profile: &Profile, batch_s: f64) -> [FbfConfig; 2] {
    let ts = profile.sample_time_s;
    let k = knot_spacing(profile);
    let batch = ((batch_s / ts / k as f64).round() as usize).max(1) * k;
    let window = ((WINDOW_S / ts / k as f64).ceil() as usize).max(1) * k;
    let window = window.max(batch + k);
    let c = FbfConfig {
        degree: 1,
        knot_spacing: k,
        window,
        batch,
    };
    [c, c]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_paper_printer_keeps_the_papers_knot_spacing() {
        // 25 Hz: a quarter period is 10 ms, the paper's spacing.
        let [x, y] = printer_configs(&Profile::paper_profile(), FBS_BATCH_S);
        assert_eq!((x.knot_spacing, y.knot_spacing), (10, 10));
        assert_eq!((x.window, x.batch), (200, 100));
    }

    #[test]
    fn fast_axes_get_the_budgets_spacing() {
        let mut p = Profile::default_profile();
        // Both axes at 100 Hz: a quarter period is 2.5 ms, but the byte budget allows a
        // segment only every 5.9 ms on average.
        for a in [&mut p.axes.x, &mut p.axes.y] {
            a.model.stiffness_kg_s2 =
                a.model.mass_kg * (2.0 * std::f64::consts::PI * 100.0).powi(2);
        }
        let [x, y] = printer_configs(&p, HYBRID_BATCH_S);
        assert_eq!((x.knot_spacing, y.knot_spacing), (6, 6));
        assert_eq!(x.batch % 6, 0);
        assert_eq!(x.window % 6, 0);
        assert!(x.window as f64 * p.sample_time_s >= WINDOW_S);
        // A larger budget lets them have their quarter period.
        p.firmware.max_bytes_per_s = 20_000.0;
        assert_eq!(knot_spacing(&p), 3);
    }

    #[test]
    fn the_knots_sit_between_the_axes_quarter_periods() {
        // The K1 Max profile: 58 and 42 Hz (4.3 and 6.0 ms): 5 ms (its budget allows 4.4).
        let k1 = Profile::from_file(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/machine-profiles/creality-k1-max.json"
        )))
        .unwrap();
        assert_eq!(knot_spacing(&k1), 5);
    }
}
