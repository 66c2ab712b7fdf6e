//! `calibrate gen`: a G-code motion program that identifies each axis.
//!
//! Per axis, in this order (the header comment of the file lists each part with its time):
//! 1. **Swept pulses** over `freq_start_hz`…`freq_end_hz` (default 5–135 Hz, Klipper's
//!    `TEST_RESONANCES` band): the acceleration is a square wave at a frequency that rises
//!    by `hz_per_s` per second, of amplitude `accel_per_hz × f` (capped at the axis limit),
//!    as Klipper's pulse generator makes it. Every half period is two straight moves, each
//!    at constant acceleration (`M204`/`SET_VELOCITY_LIMIT ACCEL=` set when it changes),
//!    so the firmware runs exactly the planned motion.
//! 2. **Ringing moves** at 25, 50 and 100 % of the axis acceleration limit, out and back,
//!    each followed by a 0.6 s dwell in which the axis rings down.
//! 3. **Slow reversals** at 2 and 5 mm/s (friction shows where the velocity changes sign).
//! 4. The ringing moves again at a quarter and three quarters of the travel range
//!    (position-dependent stiffness).
//!
//! Everything stays inside the profile's limits and travel range; the program parks at the
//! middle of the travel range at the start and at the end.

use std::fmt::Write as _;

use crate::profile::{Flavor, Profile};

/// Settings of the program.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GenOptions {
    /// Which axes: `[x, y]`.
    pub axes: [bool; 2],
    /// Lowest swept frequency (Hz).
    pub freq_start_hz: f64,
    /// Highest swept frequency (Hz).
    pub freq_end_hz: f64,
    /// Pulse acceleration per Hz (mm/s² per Hz; Klipper's `accel_per_hz`).
    pub accel_per_hz: f64,
    /// Sweep rate (Hz/s; Klipper's `hz_per_sec`).
    pub hz_per_s: f64,
}

impl Default for GenOptions {
    /// Klipper's `TEST_RESONANCES` defaults (5–135 Hz, 60 mm/s² per Hz, 1 Hz/s).
    fn default() -> GenOptions {
        GenOptions {
            axes: [true, true],
            freq_start_hz: 5.0,
            freq_end_hz: 135.0,
            accel_per_hz: 60.0,
            hz_per_s: 1.0,
        }
    }
}

/// Why no program can be made.
#[derive(Debug, thiserror::Error)]
pub enum GenError {
    /// The profile lacks what the program needs.
    #[error("{0}")]
    Profile(String),
    /// An option is out of range.
    #[error("{0}")]
    Option(String),
}

/// Constant-acceleration pieces `(duration_s, accel_mm_s2, freq_hz)` of the swept pulses,
/// starting and ending at rest: Klipper's pulse sequence (a square wave of acceleration
/// whose frequency rises steadily).
pub fn pulse_pieces(o: &GenOptions, accel_cap_mm_s2: f64) -> Vec<(f64, f64, f64)> {
    let mut out = Vec::new();
    let mut f = o.freq_start_hz;
    let mut sign = 1.0;
    while f <= o.freq_end_hz + 1e-6 {
        let t_seg = 0.25 / f;
        let a = (o.accel_per_hz * f).min(accel_cap_mm_s2);
        out.push((t_seg, sign * a, f));
        out.push((t_seg, -sign * a, f));
        f += 2.0 * t_seg * o.hz_per_s;
        sign = -sign;
    }
    out
}

struct Writer<'a> {
    text: String,
    profile: &'a Profile,
    /// Machine position of x, y (mm).
    pos: [f64; 2],
    accel: f64,
    /// Program time so far (s), for the header.
    t_s: f64,
    parts: Vec<String>,
}

impl Writer<'_> {
    fn set_accel(&mut self, a: f64) {
        if (a - self.accel).abs() <= 0.005 * self.accel {
            return;
        }
        self.accel = a;
        match self.profile.firmware.flavor {
            Flavor::Klipper => {
                let _ = writeln!(self.text, "SET_VELOCITY_LIMIT ACCEL={a:.0}");
            }
            Flavor::Marlin | Flavor::RepRap => {
                let _ = writeln!(self.text, "M204 P{a:.0} T{a:.0}");
            }
        }
    }

    /// A straight move of axis `i` to `x_mm` at feed `v_mm_s`, taking `t_s` (for the header).
    fn move_to(&mut self, i: usize, x_mm: f64, v_mm_s: f64, t_s: f64) {
        let letter = ['X', 'Y'][i];
        let _ = writeln!(
            self.text,
            "G1 {letter}{:.4} F{:.1}",
            x_mm,
            (v_mm_s * 60.0).max(0.1)
        );
        self.pos[i] = x_mm;
        self.t_s += t_s;
    }

    fn dwell(&mut self, t_s: f64) {
        let _ = writeln!(self.text, "G4 P{}", (t_s * 1000.0).round() as u64);
        self.t_s += t_s;
    }

    fn comment(&mut self, s: &str) {
        let _ = writeln!(self.text, "; {s}");
    }

    /// A trapezoidal out-and-back move of axis `i` by `d_mm` at `a` and top speed `v`.
    fn out_and_back(&mut self, i: usize, d_mm: f64, v: f64, a: f64) {
        self.set_accel(a);
        let v_top = v.min((a * d_mm.abs()).sqrt());
        let t = d_mm.abs() / v_top + v_top / a;
        let start = self.pos[i];
        self.move_to(i, start + d_mm, v_top, t);
        self.dwell(0.6);
        self.move_to(i, start, v_top, t);
        self.dwell(0.6);
    }
}

/// The calibration program for `profile`.
pub fn calibration_program(profile: &Profile, o: &GenOptions) -> Result<String, GenError> {
    let mut missing = Vec::new();
    for (name, l) in [("x", &profile.axes.x.limits), ("y", &profile.axes.y.limits)] {
        for (key, v) in [
            ("position_min_mm", l.position_min_mm),
            ("position_max_mm", l.position_max_mm),
        ] {
            if !v.is_finite() {
                missing.push(format!("axes.{name}.limits.{key}"));
            }
        }
    }
    if !missing.is_empty() {
        return Err(GenError::Profile(format!(
            "profile {}: the calibration program stays inside the travel range, which the profile does not give: add {}",
            profile.name,
            missing.join(", ")
        )));
    }
    if !(o.freq_start_hz >= 1.0 && o.freq_end_hz > o.freq_start_hz && o.freq_end_hz <= 300.0) {
        return Err(GenError::Option(format!(
            "the swept band must satisfy 1 ≤ start < end ≤ 300 Hz, got {}–{} Hz",
            o.freq_start_hz, o.freq_end_hz
        )));
    }
    if !(o.accel_per_hz > 0.0 && o.hz_per_s > 0.0 && o.hz_per_s <= 2.0) {
        return Err(GenError::Option(format!(
            "accel_per_hz must be positive and hz_per_s in (0, 2], got {} and {}",
            o.accel_per_hz, o.hz_per_s
        )));
    }
    let lim = [profile.axes.x.limits, profile.axes.y.limits];
    let centre: [f64; 2] =
        std::array::from_fn(|i| 0.5 * (lim[i].position_min_mm + lim[i].position_max_mm));
    let mut w = Writer {
        text: String::new(),
        profile,
        pos: centre,
        accel: f64::NAN,
        t_s: 0.0,
        parts: Vec::new(),
    };
    let travel_v = lim[0].velocity_mm_s.min(lim[1].velocity_mm_s).min(100.0);
    let travel_a = lim[0]
        .acceleration_mm_s2
        .min(lim[1].acceleration_mm_s2)
        .min(2000.0);
    w.text.push_str("G21\nG90\nM83\n");
    if profile.firmware.flavor == Flavor::Klipper {
        w.text
            .push_str("SET_VELOCITY_LIMIT MINIMUM_CRUISE_RATIO=0\n");
    }
    let z = &profile.axes.z;
    if z.position_min_mm.is_finite() {
        let park_z = (z.position_min_mm.max(0.0) + 10.0).min(z.position_max_mm);
        let _ = writeln!(
            w.text,
            "G1 Z{park_z:.3} F{:.0} ; lift clear of the bed",
            z.velocity_mm_s.min(10.0) * 60.0
        );
    }
    w.set_accel(travel_a);
    let _ = writeln!(
        w.text,
        "G1 X{:.4} Y{:.4} F{:.0} ; park at the middle of the travel range",
        centre[0],
        centre[1],
        travel_v * 60.0
    );
    w.dwell(1.0);
    for i in 0..2 {
        if !o.axes[i] {
            continue;
        }
        let name = ["x", "y"][i];
        let l = lim[i];
        let span = l.position_max_mm - l.position_min_mm;
        // Part 1: swept pulses, centred on the park position.
        let t0 = w.t_s;
        let pieces = pulse_pieces(o, l.acceleration_mm_s2);
        w.comment(&format!(
            "{name}: swept pulses {}–{} Hz, {} mm/s² per Hz (at most {} mm/s²), {} Hz/s",
            o.freq_start_hz, o.freq_end_hz, o.accel_per_hz, l.acceleration_mm_s2, o.hz_per_s
        ));
        let mut v = 0.0f64;
        let mut x = w.pos[i];
        for &(t, a, _) in &pieces {
            let v1 = v + a * t;
            let v1 = if v1.abs() < 1e-9 { 0.0 } else { v1 };
            let d = (v1 * v1 - v * v) / (2.0 * a);
            x += d;
            w.set_accel(a.abs());
            w.move_to(i, x, v.abs().max(v1.abs()), t);
            v = v1;
        }
        w.dwell(1.0);
        w.parts.push(format!(
            "{name} swept pulses {}–{} Hz: t = {:.1}–{:.1} s",
            o.freq_start_hz, o.freq_end_hz, t0, w.t_s
        ));
        // Part 2: ringing moves at several accelerations.
        let t0 = w.t_s;
        let d = (0.2 * span).min(40.0);
        w.comment(&format!(
            "{name}: ringing moves of {d:.1} mm at 25, 50, 100 % of {} mm/s²",
            l.acceleration_mm_s2
        ));
        for share in [0.25, 0.5, 1.0] {
            w.out_and_back(i, d, l.velocity_mm_s, share * l.acceleration_mm_s2);
        }
        w.parts
            .push(format!("{name} ringing moves: t = {t0:.1}–{:.1} s", w.t_s));
        // Part 3: slow reversals.
        let t0 = w.t_s;
        let a_slow = (0.25 * l.acceleration_mm_s2).min(1000.0);
        w.set_accel(a_slow);
        w.comment(&format!(
            "{name}: slow reversals at 2 and 5 mm/s over 10 mm (friction)"
        ));
        let start = w.pos[i];
        for v in [2.0f64, 5.0] {
            let v = v.min(l.velocity_mm_s);
            for _ in 0..3 {
                w.move_to(i, start + 10.0, v, 10.0 / v);
                w.move_to(i, start, v, 10.0 / v);
            }
        }
        w.dwell(0.6);
        w.parts
            .push(format!("{name} slow reversals: t = {t0:.1}–{:.1} s", w.t_s));
        // Part 4: ringing moves across the travel range.
        let t0 = w.t_s;
        for frac in [0.25, 0.75] {
            let target = l.position_min_mm + frac * span;
            w.set_accel(travel_a);
            w.comment(&format!("{name}: ringing moves at {target:.1} mm"));
            let t = (target - w.pos[i]).abs() / travel_v + travel_v / travel_a;
            w.move_to(i, target, travel_v, t);
            w.dwell(0.6);
            let d = (0.1 * span).min(20.0).copysign(centre[i] - target);
            for share in [0.5, 1.0] {
                w.out_and_back(i, d, l.velocity_mm_s, share * l.acceleration_mm_s2);
            }
        }
        w.set_accel(travel_a);
        let t = (centre[i] - w.pos[i]).abs() / travel_v + travel_v / travel_a;
        w.move_to(i, centre[i], travel_v, t);
        w.dwell(1.0);
        w.parts.push(format!(
            "{name} ringing moves across the travel range: t = {t0:.1}–{:.1} s",
            w.t_s
        ));
    }
    w.comment("park at the middle of the travel range");
    let _ = writeln!(
        w.text,
        "G1 X{:.4} Y{:.4} F{:.0}",
        centre[0],
        centre[1],
        travel_v * 60.0
    );
    let mut head = String::new();
    let _ = writeln!(
        head,
        "; hfbf-gcode {} calibration program for profile {} (calibrate gen)",
        env!("CARGO_PKG_VERSION"),
        profile.name
    );
    head.push_str(
        "; Record the tool head's accelerometer from before the first move to after the last,\n",
    );
    head.push_str("; then run `hfbf-gcode calibrate fit --recording R.csv --gcode THIS.gcode --profile P.json`.\n");
    head.push_str("; Parts (times from the park at the start, approximate):\n");
    for p in &w.parts {
        let _ = writeln!(head, ";   {p}");
    }
    head.push_str("G28 ; home\n");
    Ok(head + &w.text)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bounded() -> Profile {
        let mut p = Profile::default_profile();
        for l in [&mut p.axes.x.limits, &mut p.axes.y.limits, &mut p.axes.z] {
            l.position_min_mm = 0.0;
            l.position_max_mm = 200.0;
        }
        p
    }

    #[test]
    fn refuses_a_profile_without_travel_range() {
        let e = calibration_program(&Profile::default_profile(), &GenOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("axes.x.limits.position_min_mm"), "{e}");
        assert!(e.contains("axes.y.limits.position_max_mm"), "{e}");
    }

    #[test]
    fn pulses_are_klippers_square_wave_and_end_at_rest() {
        let o = GenOptions::default();
        let p = pulse_pieces(&o, 1e9);
        // 5 Hz first: two quarter periods of +300 then −300 mm/s².
        assert!((p[0].0 - 0.05).abs() < 1e-12 && (p[0].1 - 300.0).abs() < 1e-9);
        assert!((p[1].1 + 300.0).abs() < 1e-9);
        let v: f64 = p.iter().map(|(t, a, _)| t * a).sum();
        assert!(v.abs() < 1e-9);
        let f_last = p.last().unwrap().2;
        assert!(f_last <= 135.0 + 1e-6 && f_last > 134.0, "{f_last}");
    }

    #[test]
    fn the_program_stays_inside_the_range_and_the_limits() {
        let p = bounded();
        let g = calibration_program(&p, &GenOptions::default()).unwrap();
        let r = crate::verify::verify_reader(g.as_bytes(), &p, |_| true).unwrap();
        assert!(r.passed(), "{:?}", r.violations.first());
        assert!(g.starts_with("; hfbf-gcode"));
        assert!(g.contains("swept pulses 5–135 Hz: t ="));
    }
}
