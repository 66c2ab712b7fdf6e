//! `G2`/`G3` arcs in the XY plane, linearised into chords that stay within a tolerance of
//! the true arc: a chord spanning the angle δ deviates by r·(1 − cos(δ/2)), so
//! δ = 2·acos(1 − tol/r).
//!
//! Like Marlin, the radius is taken at the start point and, when the end point lies a
//! little off that circle (rounded coordinates), the radius blends linearly to it; an end
//! point far off the circle is an error.

use std::f64::consts::{PI, TAU};

/// Largest end-point radius mismatch accepted (mm), plus [`RADIUS_MISMATCH_REL`]·r.
const RADIUS_MISMATCH_ABS_MM: f64 = 0.02;
/// Relative part of the accepted radius mismatch.
const RADIUS_MISMATCH_REL: f64 = 0.05;
/// Below this, start and end are the same point (a full circle with I/J).
const SAME_POINT_MM: f64 = 1e-9;
/// Most chords one arc may become.
const MAX_CHORDS: usize = 1_000_000;

/// Where an arc's centre comes from.
#[derive(Debug, Clone, Copy)]
pub enum Centre {
    /// I/J: offsets from the start point.
    Offset([f64; 2]),
    /// R: radius; negative for the arc longer than half a circle.
    Radius(f64),
}

/// How an arc is cut into chords.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Segmentation {
    /// As few equal chords as keep within this distance of the arc (mm).
    Tolerance(f64),
    /// As the firmware does: ⌊arc length / this⌋ equal chords, at least one (mm;
    /// Klipper's `[gcode_arcs] resolution`, Marlin's `MM_PER_ARC_SEGMENT`). With I/J, the
    /// angle is computed exactly as Klipper's `gcode_arcs.py` does (same operations, so the
    /// same rounding: an I/J arc whose end is its start is a full circle only when the
    /// computed angle is exactly zero); `P` turns are ignored, as Klipper ignores them.
    Length(f64),
}

/// Chord end points (excluding the start, the last one exactly `end`) and, for each, the
/// fraction of the arc's angle covered so far.
pub fn chords(
    start: [f64; 2],
    end: [f64; 2],
    centre: Centre,
    clockwise: bool,
    extra_turns: u32,
    segmentation: Segmentation,
    out: &mut Vec<([f64; 2], f64)>,
) -> Result<(), String> {
    out.clear();
    if let (Segmentation::Length(mm), Centre::Offset(ij)) = (segmentation, centre) {
        klipper_chords(start, end, ij, clockwise, mm, out);
        return Ok(());
    }
    let c = match centre {
        Centre::Offset([i, j]) => [start[0] + i, start[1] + j],
        Centre::Radius(r) => radius_centre(start, end, r, clockwise)?,
    };
    let r0 = (start[0] - c[0]).hypot(start[1] - c[1]);
    let r1 = (end[0] - c[0]).hypot(end[1] - c[1]);
    if r0 < SAME_POINT_MM {
        return Err("arc has zero radius (its centre is its start point)".into());
    }
    if (r1 - r0).abs() > RADIUS_MISMATCH_ABS_MM + RADIUS_MISMATCH_REL * r0 {
        return Err(format!(
            "arc end point is {:.4} mm off the circle of radius {:.4} mm through the start point",
            (r1 - r0).abs(),
            r0
        ));
    }
    let a0 = (start[1] - c[1]).atan2(start[0] - c[0]);
    let a1 = (end[1] - c[1]).atan2(end[0] - c[0]);
    let mut sweep = a1 - a0;
    let same = (end[0] - start[0]).hypot(end[1] - start[1]) < SAME_POINT_MM;
    if clockwise {
        if sweep > 0.0 || same {
            sweep -= TAU;
        }
        if sweep < -TAU {
            sweep += TAU;
        }
    } else {
        if sweep < 0.0 || same {
            sweep += TAU;
        }
        if sweep > TAU {
            sweep -= TAU;
        }
    }
    sweep += if clockwise { -TAU } else { TAU } * extra_turns as f64;
    let r_max = r0.max(r1);
    let n = match segmentation {
        Segmentation::Tolerance(tolerance_mm) => {
            let step = if tolerance_mm >= r_max {
                PI / 2.0
            } else {
                2.0 * (1.0 - tolerance_mm / r_max).acos()
            };
            ((sweep.abs() / step).ceil() as usize).clamp(1, MAX_CHORDS)
        }
        Segmentation::Length(mm) => ((r0 * sweep.abs() / mm).floor() as usize).clamp(1, MAX_CHORDS),
    };
    for k in 1..=n {
        if k == n {
            out.push((end, 1.0));
            break;
        }
        let f = k as f64 / n as f64;
        let a = a0 + sweep * f;
        let r = r0 + (r1 - r0) * f;
        out.push(([c[0] + r * a.cos(), c[1] + r * a.sin()], f));
    }
    Ok(())
}

/// Klipper's `planArc` in the XY plane (z and e follow the fraction, as there).
fn klipper_chords(
    start: [f64; 2],
    end: [f64; 2],
    offset: [f64; 2],
    clockwise: bool,
    mm_per_segment: f64,
    out: &mut Vec<([f64; 2], f64)>,
) {
    let (r_p, r_q) = (-offset[0], -offset[1]);
    let center_p = start[0] - r_p;
    let center_q = start[1] - r_q;
    let rt_alpha = end[0] - center_p;
    let rt_beta = end[1] - center_q;
    let mut angular_travel = (r_p * rt_beta - r_q * rt_alpha).atan2(r_p * rt_alpha + r_q * rt_beta);
    if angular_travel < 0.0 {
        angular_travel += TAU;
    }
    if clockwise {
        angular_travel -= TAU;
    }
    if angular_travel == 0.0 && start == end {
        angular_travel = TAU;
    }
    let radius = r_p.hypot(r_q);
    let flat_mm = radius * angular_travel;
    let segments = (flat_mm.abs() / mm_per_segment).floor().max(1.0);
    let n = (segments as usize).min(MAX_CHORDS);
    let theta_per_segment = angular_travel / segments;
    for i in 1..=n {
        if i == n {
            out.push((end, 1.0));
            break;
        }
        let c_theta = i as f64 * theta_per_segment;
        let (sin_ti, cos_ti) = c_theta.sin_cos();
        let rp = -offset[0] * cos_ti + offset[1] * sin_ti;
        let rq = -offset[0] * sin_ti - offset[1] * cos_ti;
        out.push(([center_p + rp, center_q + rq], i as f64 / segments));
    }
}

/// Centre of the R-form arc: on the perpendicular bisector of the chord, to the right of
/// start→end for a clockwise arc shorter than half a circle (R > 0), mirrored for R < 0
/// or counter-clockwise.
fn radius_centre(
    start: [f64; 2],
    end: [f64; 2],
    r: f64,
    clockwise: bool,
) -> Result<[f64; 2], String> {
    let dx = end[0] - start[0];
    let dy = end[1] - start[1];
    let d = dx.hypot(dy);
    if d < SAME_POINT_MM {
        return Err("an R-form arc needs distinct start and end points".into());
    }
    let half = d / 2.0;
    let h2 = r * r - half * half;
    if h2 < -1e-6 * r * r - 1e-9 {
        return Err(format!(
            "arc radius {:.4} mm is smaller than half the distance between its end points ({:.4} mm)",
            r.abs(),
            half
        ));
    }
    let h = h2.max(0.0).sqrt();
    // Left normal of the chord.
    let (nx, ny) = (-dy / d, dx / d);
    let left = clockwise == (r < 0.0);
    let s = if left { h } else { -h };
    Ok([start[0] + dx / 2.0 + s * nx, start[1] + dy / 2.0 + s * ny])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(start: [f64; 2], end: [f64; 2], c: Centre, cw: bool, tol: f64) -> Vec<([f64; 2], f64)> {
        let mut out = Vec::new();
        chords(start, end, c, cw, 0, Segmentation::Tolerance(tol), &mut out).unwrap();
        out
    }

    #[test]
    fn quarter_circle_ccw_within_tolerance() {
        let tol = 0.001;
        let pts = run(
            [10.0, 0.0],
            [0.0, 10.0],
            Centre::Offset([-10.0, 0.0]),
            false,
            tol,
        );
        assert_eq!(pts.last().unwrap().0, [0.0, 10.0]);
        let mut prev = [10.0, 0.0];
        for (p, _) in &pts {
            let r = p[0].hypot(p[1]);
            assert!((r - 10.0).abs() < 1e-9);
            assert!(
                p[0] >= -1e-9 && p[1] >= -1e-9,
                "stays in the first quadrant"
            );
            // Chord midpoint deviation.
            let m = [(p[0] + prev[0]) / 2.0, (p[1] + prev[1]) / 2.0];
            assert!(10.0 - m[0].hypot(m[1]) <= tol + 1e-12);
            prev = *p;
        }
    }

    #[test]
    fn clockwise_goes_the_other_way() {
        let pts = run(
            [10.0, 0.0],
            [0.0, 10.0],
            Centre::Offset([-10.0, 0.0]),
            true,
            0.01,
        );
        // Three quarters of a circle, through negative y.
        assert!(pts.iter().any(|(p, _)| p[1] < -9.0));
    }

    #[test]
    fn full_circle_with_same_end_point() {
        let pts = run(
            [1.0, 0.0],
            [1.0, 0.0],
            Centre::Offset([-1.0, 0.0]),
            false,
            0.001,
        );
        assert!(pts.len() > 10);
        assert!(pts.iter().any(|(p, _)| p[0] < -0.99));
    }

    #[test]
    fn klipper_segments_arcs_by_length_and_ignores_turns() {
        // A half circle of radius 10 (31.4 mm): ⌊31.4⌋ = 31 chords of 1 mm resolution.
        let mut out = Vec::new();
        chords(
            [0.0, 0.0],
            [20.0, 0.0],
            Centre::Offset([10.0, 0.0]),
            true,
            3,
            Segmentation::Length(1.0),
            &mut out,
        )
        .unwrap();
        assert_eq!(out.len(), 31);
        assert_eq!(out.last().unwrap().0, [20.0, 0.0]);
        for (p, _) in &out {
            assert!(((p[0] - 10.0).hypot(p[1]) - 10.0).abs() < 1e-9);
            assert!(p[1] >= -1e-9, "clockwise from (0,0) over the top: {p:?}");
        }
    }

    #[test]
    fn radius_form_matches_offset_form() {
        for (cw, r) in [(true, 10.0), (false, 10.0), (true, -10.0), (false, -10.0)] {
            let c = radius_centre([0.0, 0.0], [10.0, 10.0], r, cw).unwrap();
            // Both candidate centres are (10, 0) and (0, 10).
            let near = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]) < 1e-9;
            assert!(near(c, [10.0, 0.0]) || near(c, [0.0, 10.0]));
            // The short arc (R > 0) sweeps 90°, the long one 270°.
            let mut out = Vec::new();
            chords(
                [0.0, 0.0],
                [10.0, 10.0],
                Centre::Radius(r),
                cw,
                0,
                Segmentation::Tolerance(0.001),
                &mut out,
            )
            .unwrap();
            let len: f64 = out
                .iter()
                .scan([0.0, 0.0], |p, (q, _)| {
                    let d = (q[0] - p[0]).hypot(q[1] - p[1]);
                    *p = *q;
                    Some(d)
                })
                .sum();
            let expect = if r > 0.0 {
                PI / 2.0 * 10.0
            } else {
                1.5 * PI * 10.0
            };
            assert!((len - expect).abs() < 0.01, "cw={cw} r={r} len={len}");
        }
    }

    #[test]
    fn bad_arcs() {
        let mut out = Vec::new();
        assert!(chords(
            [0.0, 0.0],
            [10.0, 0.0],
            Centre::Radius(2.0),
            true,
            0,
            Segmentation::Tolerance(0.01),
            &mut out
        )
        .is_err());
        assert!(chords(
            [0.0, 0.0],
            [10.0, 0.0],
            Centre::Offset([1.0, 0.0]),
            true,
            0,
            Segmentation::Tolerance(0.01),
            &mut out
        )
        .unwrap_err()
        .contains("off the circle"));
        assert!(chords(
            [0.0, 0.0],
            [1.0, 0.0],
            Centre::Offset([0.0, 0.0]),
            true,
            0,
            Segmentation::Tolerance(0.01),
            &mut out
        )
        .is_err());
    }
}
