//! The real slicer files (tests/data/gcode, credited in SOURCES.md there): every one reads,
//! writes back byte for byte, and plans within every limit of every bundled profile.

mod common;

use common::{bundled_profile, real_gcode_files, record_with, unbounded_profile};
use hfbf_gcode::gcode::{lex_line, write_line, LineReader, Statement};
use hfbf_gcode::profile::{Profile, AXIS_NAMES};

#[test]
fn every_file_round_trips_byte_for_byte() {
    for path in real_gcode_files() {
        let original = std::fs::read(&path).unwrap();
        let mut reader = LineReader::new(&original[..]);
        let mut out = Vec::with_capacity(original.len());
        let mut st = Statement::default();
        while let Some((_, line, ending)) = reader.next_line().unwrap() {
            lex_line(line, &mut st).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            write_line(&mut out, line, ending).unwrap();
        }
        assert!(
            out == original,
            "{} changed on read → write",
            path.display()
        );
    }
}

#[test]
fn crlf_files_keep_crlf() {
    let crlf: Vec<_> = real_gcode_files()
        .into_iter()
        .filter(|p| std::fs::read(p).unwrap().windows(2).any(|w| w == b"\r\n"))
        .collect();
    assert!(
        crlf.len() >= 2,
        "KISSlicer and SuperSlicer files are CRLF: {crlf:?}"
    );
}

// One test per bundled profile, so the harness runs them in parallel.
#[test]
fn every_file_plans_within_limits_with_the_default_profile() {
    every_file_plans_within_limits(&Profile::default_profile());
}

#[test]
fn every_file_plans_within_limits_with_the_paper_profile() {
    every_file_plans_within_limits(&Profile::paper_profile());
}

// Every file with every profile, so without the profiles' travel ranges: most files were
// sliced for another printer (the ranges are tested in firmware_checks.rs).
#[test]
fn every_file_plans_within_limits_with_the_bed_slinger_profile() {
    every_file_plans_within_limits(&unbounded_profile("prusa-mk3s"));
}

#[test]
fn every_file_plans_within_limits_with_the_corexy_profile() {
    every_file_plans_within_limits(&unbounded_profile("creality-k1-max"));
}

fn every_file_plans_within_limits(profile: &Profile) {
    for path in real_gcode_files() {
        let gcode = std::fs::read(&path).unwrap();
        {
            let name = format!("{} with {}", path.display(), profile.name);
            let rec = record_with(&gcode, profile, false, false)
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            let s = &rec.summary;
            assert!(s.duration_s > 0.0 && s.moves > 100, "{name}");
            assert_eq!(s.segments.total as usize, rec.moves.len(), "{name}");
            // Samples: one per Ts, through the end and then two at rest.
            let ts = profile.sample_time_s;
            assert!(rec.sample_count as f64 >= s.duration_s / ts, "{name}");
            assert!(rec.all_finite, "{name}: NaN");
            assert_eq!(
                rec.last_two[0].pos, rec.last_two[1].pos,
                "{name}: ends at rest"
            );
            // Derivatives from the samples stay within the axis limits.
            let (peaks, windows) = (rec.fd_peaks, rec.fd_windows);
            assert!(
                windows as f64 > 0.5 * rec.sample_count as f64,
                "{name}: only {windows} windows inside moves"
            );
            let limits = profile.axes.limits();
            for i in 0..4 {
                let l = limits[i];
                let [v, a, j] = peaks[i];
                let axis = AXIS_NAMES[i];
                // Sample times k·Ts are exact to a few ulp of t, so a position is exact to
                // about v·4ε·t; differences amplify that by 2/Ts, 4/Ts², 8/Ts³.
                let dpos = l.velocity_mm_s * 4.0 * f64::EPSILON * s.duration_s;
                assert!(
                    v <= l.velocity_mm_s * (1.0 + 1e-9) + 2.0 * dpos / ts,
                    "{name}: {axis} velocity {v}"
                );
                assert!(
                    a <= l.acceleration_mm_s2 * (1.0 + 1e-9) + 4.0 * dpos / (ts * ts),
                    "{name}: {axis} accel {a}"
                );
                assert!(
                    j <= l.jerk_mm_s3 * (1.0 + 1e-9) + 8.0 * dpos / (ts * ts * ts),
                    "{name}: {axis} jerk {j}"
                );
            }
            // Speeds are continuous from move to move, and every move ends where the next starts.
            for w in rec.moves.windows(2) {
                let (a, b) = (&w[0], &w[1]);
                assert!(
                    (a.curve.v_exit - b.curve.v_entry).abs() < 1e-9,
                    "{name}: speed jump at line {}",
                    b.mv.line
                );
                assert!(b.t_start_s >= a.t_start_s + a.curve.duration_s - 1e-9);
                if b.t_start_s > a.t_start_s + a.curve.duration_s + 1e-9 {
                    assert_eq!(a.curve.v_exit, 0.0, "{name}: a gap in time only at rest");
                }
            }
        }
    }
}

#[test]
fn slicer_estimates_are_found() {
    let mut found = 0;
    for path in real_gcode_files() {
        let gcode = std::fs::read(&path).unwrap();
        let rec = record_with(&gcode, &Profile::default_profile(), false, false).unwrap();
        let name = path.file_name().unwrap().to_string_lossy();
        if name.starts_with("slic3rpe") {
            assert!(rec.summary.slicer_estimate_s.is_none());
        } else {
            assert!(rec.summary.slicer_estimate_s.is_some(), "{name}");
            found += 1;
        }
        assert!(rec.summary.slicer.is_some(), "{name}: slicer name");
    }
    assert_eq!(found, 9);
}

#[test]
fn limit_commands_in_files_are_applied_but_never_above_the_profile() {
    // The Orca file sets SET_VELOCITY_LIMIT ACCEL=10000/5000/2000 and SCV 20; the K1 Max
    // profile allows 20000 mm/s² and SCV 20, the default profile only SCV 5.
    let path = real_gcode_files()
        .into_iter()
        .find(|p| p.to_string_lossy().contains("orcaslicer"))
        .unwrap();
    let gcode = std::fs::read(&path).unwrap();
    let profile = bundled_profile("creality-k1-max");
    let rec = record_with(&gcode, &profile, false, false).unwrap();
    let max_path_accel = rec
        .moves
        .iter()
        .filter(|m| m.mv.kind != hfbf_gcode::plan::MoveKind::Extrude)
        .map(|m| m.curve.a_peak)
        .fold(0.0, f64::max);
    assert!(max_path_accel <= 10000.0 + 1e-6, "{max_path_accel}");
    // After the start G-code's SET_VELOCITY_LIMIT SQUARE_CORNER_VELOCITY=20 (line 143).
    assert!(rec.moves.iter().filter(|m| m.mv.line > 143).all(|m| m
        .mv
        .corner
        .square_corner_velocity_mm_s
        == Some(20.0)));
    // The default profile caps it at its own 5 mm/s.
    let rec = record_with(&gcode, &Profile::default_profile(), false, false).unwrap();
    assert!(rec
        .moves
        .iter()
        .all(|m| m.mv.corner.square_corner_velocity_mm_s == Some(5.0)));
}
