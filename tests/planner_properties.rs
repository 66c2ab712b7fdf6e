//! Property tests: random valid programs are planned within every limit (checked by finite
//! differences on the samples), pass through every programmed endpoint, and end at rest.

mod common;

use common::record;
use hfbf_gcode::plan::PlanItem;
use hfbf_gcode::profile::{Profile, AXIS_NAMES};
use proptest::prelude::*;

/// One generated command; `end` is the programmed x/y end point when it moves there.
#[derive(Debug, Clone)]
enum Cmd {
    Line {
        x: f64,
        y: f64,
        z: Option<f64>,
        e: f64,
        f: Option<f64>,
    },
    Arc {
        cw: bool,
        sweep: f64,
        i: f64,
        j: f64,
        e: f64,
    },
    Relative {
        dx: f64,
        dy: f64,
    },
    Dwell {
        ms: u32,
    },
    Accel {
        a: f64,
        klipper: bool,
    },
    ResetE,
}

fn cmd() -> impl Strategy<Value = Cmd> {
    prop_oneof![
        6 => (0.0..200.0f64, 0.0..200.0f64, prop::option::weighted(0.1, 0.2..5.0f64), 0.0..0.1f64,
              prop::option::weighted(0.5, 60.0..15000.0f64))
            .prop_map(|(x, y, z, e, f)| Cmd::Line { x, y, z, e, f }),
        // Short moves and reversals stress the look-ahead.
        2 => (-0.05..0.05f64, -0.05..0.05f64).prop_map(|(dx, dy)| Cmd::Relative { dx, dy }),
        2 => (any::<bool>(), 1.0..60.0f64, 0.0..std::f64::consts::TAU, 0.1..3.0f64, 0.0..0.1f64)
            .prop_map(|(cw, r, a, sweep, e)| {
                // Centre offset from the start; the end is placed by the test harness.
                Cmd::Arc { cw, sweep, i: r * a.cos(), j: r * a.sin(), e }
            }),
        1 => (0u32..50).prop_map(|ms| Cmd::Dwell { ms }),
        1 => (200.0..20000.0f64, any::<bool>()).prop_map(|(a, klipper)| Cmd::Accel { a, klipper }),
        1 => Just(Cmd::ResetE),
    ]
}

/// Writes the program; returns it and the programmed x/y end points of motion commands.
fn program(cmds: &[Cmd]) -> (String, Vec<[f64; 2]>) {
    let mut g = String::from("G21\nG90\nM83\nG1 X100 Y100 F6000\n");
    let mut pos = [100.0, 100.0];
    let mut ends = vec![pos];
    for c in cmds {
        match *c {
            Cmd::Line { x, y, z, e, f } => {
                g += &format!("G1 X{x:.3} Y{y:.3}");
                if let Some(z) = z {
                    g += &format!(" Z{z:.2}");
                }
                if e > 0.0 {
                    g += &format!(" E{e:.4}");
                }
                if let Some(f) = f {
                    g += &format!(" F{f:.0}");
                }
                g += "\n";
                pos = [(x * 1e3).round() / 1e3, (y * 1e3).round() / 1e3];
                ends.push(pos);
            }
            Cmd::Relative { dx, dy } => {
                g += &format!("G91\nG1 X{dx:.4} Y{dy:.4}\nG90\n");
                pos = [
                    pos[0] + (dx * 1e4).round() / 1e4,
                    pos[1] + (dy * 1e4).round() / 1e4,
                ];
                ends.push(pos);
            }
            Cmd::Arc { cw, sweep, i, j, e } => {
                // End on the circle, `sweep` radians on from the start.
                let c = [pos[0] + i, pos[1] + j];
                let r = i.hypot(j);
                let a0 = (-j).atan2(-i);
                let a1 = if cw { a0 - sweep } else { a0 + sweep };
                let end = [c[0] + r * a1.cos(), c[1] + r * a1.sin()];
                let end = [(end[0] * 1e3).round() / 1e3, (end[1] * 1e3).round() / 1e3];
                g += &format!(
                    "{} X{:.3} Y{:.3} I{i:.4} J{j:.4} E{e:.4}\n",
                    if cw { "G2" } else { "G3" },
                    end[0],
                    end[1]
                );
                pos = end;
                ends.push(pos);
            }
            Cmd::Dwell { ms } => g += &format!("G4 P{ms}\n"),
            Cmd::Accel { a, klipper } => {
                if klipper {
                    g += &format!("SET_VELOCITY_LIMIT ACCEL={a:.0}\n");
                } else {
                    g += &format!("M204 S{a:.0}\n");
                }
            }
            Cmd::ResetE => g += "G92 E0\n",
        }
    }
    (g, ends)
}

fn check(cmds: &[Cmd], profile: &Profile) -> Result<(), TestCaseError> {
    let (gcode, ends) = program(cmds);
    let rec = record(gcode.as_bytes(), profile, true)
        .map_err(|e| TestCaseError::fail(format!("{e}\n{gcode}")))?;
    let ts = profile.sample_time_s;
    // Within every limit, by finite differences on the samples.
    let dpos = 400.0 * 4.0 * f64::EPSILON * rec.summary.duration_s.max(1.0);
    for (i, l) in profile.axes.limits().iter().enumerate() {
        let [v, a, j] = rec.fd_peaks[i];
        let axis = AXIS_NAMES[i];
        prop_assert!(
            v <= l.velocity_mm_s * (1.0 + 1e-9) + 2.0 * dpos / ts,
            "{axis} v {v}"
        );
        prop_assert!(
            a <= l.acceleration_mm_s2 * (1.0 + 1e-9) + 4.0 * dpos / (ts * ts),
            "{axis} a {a}"
        );
        prop_assert!(
            j <= l.jerk_mm_s3 * (1.0 + 1e-9) + 8.0 * dpos / ts.powi(3),
            "{axis} j {j}"
        );
    }
    prop_assert!(rec.all_finite);
    // At every corner the speed obeys the square-corner rule, computed here independently:
    // v² ≤ scv²·(√2−1)·sin(θ/2)/(1−sin(θ/2)), θ between reversed incoming and outgoing.
    let scv = profile.planner.square_corner_velocity_mm_s.unwrap();
    for w in rec.moves.windows(2) {
        let (a, b) = (&w[0].mv, &w[1].mv);
        if !a.is_kinematic() || !b.is_kinematic() || w[0].curve.v_exit == 0.0 {
            continue;
        }
        let (ua, ub) = (a.unit(), b.unit());
        let cos_theta = -(ua[0] * ub[0] + ua[1] * ub[1] + ua[2] * ub[2]);
        let sin_half = (0.5 * (1.0 - cos_theta)).max(0.0).sqrt();
        if 1.0 - sin_half < 1e-9 {
            continue; // straight on
        }
        let bound = (scv * scv * (2f64.sqrt() - 1.0) * sin_half / (1.0 - sin_half)).sqrt();
        prop_assert!(
            w[1].curve.v_entry <= bound * (1.0 + 1e-9) + 1e-12,
            "corner at line {}: {} mm/s > {bound}",
            b.line,
            w[1].curve.v_entry
        );
    }
    // Every programmed end point is the end of a planned move, in order, and the samples
    // pass it within one sample's travel.
    let mut m = 0;
    for end in &ends {
        let here = |k: usize| {
            let e = rec.moves[k].mv.end;
            (e[0] - end[0]).abs() < 1e-9 && (e[1] - end[1]).abs() < 1e-9
        };
        // A programmed point equal to the current position is no move at all.
        while m < rec.moves.len() && !here(m) {
            m += 1;
        }
        if m == rec.moves.len() {
            // Only acceptable when the point did not move the machine.
            prop_assert!(
                rec.moves.iter().any(|pm| {
                    let e = pm.mv.end;
                    (e[0] - end[0]).abs() < 1e-9 && (e[1] - end[1]).abs() < 1e-9
                }) || ends.first() == Some(end),
                "end point {end:?} never reached"
            );
            m = 0;
            continue;
        }
        let pm = &rec.moves[m];
        let t_end = pm.t_start_s + pm.curve.duration_s;
        let at = pm.position_at(t_end);
        prop_assert!((at[0] - end[0]).abs() < 1e-9 && (at[1] - end[1]).abs() < 1e-9);
        let k = (t_end / ts).round() as usize;
        if let Some(s) = rec.samples.get(k) {
            let d = (s.pos[0] - end[0]).hypot(s.pos[1] - end[1]);
            let v_max = profile
                .axes
                .x
                .limits
                .velocity_mm_s
                .hypot(profile.axes.y.limits.velocity_mm_s);
            prop_assert!(d <= v_max * ts, "sample {d} mm from the end point");
        }
    }
    // Ends at rest at the last programmed point, and every dwell is at rest.
    let n = rec.samples.len();
    let last = rec.samples[n - 1].pos;
    prop_assert_eq!(last, rec.samples[n - 2].pos);
    let fin = ends.last().unwrap();
    prop_assert!((last[0] - fin[0]).abs() < 1e-9 && (last[1] - fin[1]).abs() < 1e-9);
    for item in &rec.items {
        if let PlanItem::Dwell {
            t_s, duration_s, ..
        } = item
        {
            let k0 = (t_s / ts).ceil() as usize;
            let k1 = ((t_s + duration_s) / ts).floor() as usize;
            for k in k0..k1.min(n - 1) {
                prop_assert_eq!(
                    rec.samples[k].pos,
                    rec.samples[k + 1].pos,
                    "moving during a dwell"
                );
            }
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    #[test]
    fn random_programs_with_the_default_profile(cmds in prop::collection::vec(cmd(), 1..40)) {
        check(&cmds, &Profile::default_profile())?;
    }

    #[test]
    fn random_programs_with_the_corexy_profile(cmds in prop::collection::vec(cmd(), 1..40)) {
        // Random programs go anywhere: the travel range is not what is tested here.
        check(&cmds, &common::unbounded_profile("creality-k1-max"))?;
    }
}

#[test]
fn a_very_long_chain_of_tiny_moves_is_released_within_limits() {
    // 20 000 collinear moves of 2 µm cannot reach the cruise speed within the look-ahead
    // queue, so the planner releases with its conservative speeds: still within limits.
    let mut g = String::from("G1 X10 Y10 F6000\n");
    for k in 1..=20_000 {
        g += &format!("G1 X{:.3} Y10\n", 10.0 + k as f64 * 0.002);
    }
    let profile = Profile::default_profile();
    let rec = record(g.as_bytes(), &profile, false).unwrap();
    assert_eq!(rec.moves.len(), 20_001);
    let [v, a, j] = rec.fd_peaks[0];
    let l = profile.axes.x.limits;
    assert!(
        v <= l.velocity_mm_s
            && a <= l.acceleration_mm_s2 * (1.0 + 1e-9)
            && j <= l.jerk_mm_s3 * (1.0 + 1e-6),
        "{v} {a} {j}"
    );
    assert!(rec
        .moves
        .iter()
        .all(|m| m.curve.v_peak <= m.mv.max_velocity_mm_s));
    // The chain accelerates all the same: it does not crawl.
    assert!(rec.moves.iter().map(|m| m.curve.v_peak).fold(0.0, f64::max) > 20.0);
}
