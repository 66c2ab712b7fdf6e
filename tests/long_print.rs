//! Any print length: the 11-hour ArcWelder Benchy (Slic3r PE 1.33.3, tests/data/gcode,
//! credited in SOURCES.md there) on the paper's printer, where the improved hybrid with the
//! paper's infinite memory went 9.8 mm off the path 7 hours in and the whole file fell back
//! to `fbs` (docs/CONTROL.md, "Any print length"). About 2 minutes on two cores, so it is
//! not part of the default suite:
//! `cargo test --release --test long_print -- --ignored`.

use std::path::Path;

use assert_cmd::Command;

#[test]
#[ignore = "an 11-hour print: about 2 minutes; run with --ignored"]
fn an_eleven_hour_print_keeps_its_learnt_model_bounded() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().unwrap();
    let report = dir.path().join("r.json");
    let assert = Command::cargo_bin("hfbf-gcode")
        .unwrap()
        .arg(root.join("tests/data/gcode/slic3rpe-1.33.3_benchy_arcwelder.gcode"))
        .arg("-o")
        .arg(dir.path().join("s.gcode"))
        .arg("--profile")
        .arg(root.join("machine-profiles/paper-3d-printer.json"))
        .arg("--report")
        .arg(&report)
        .assert()
        .success();
    let err = String::from_utf8_lossy(&assert.get_output().stderr).to_string();
    assert!(!err.contains("instead"), "fell back: {err}");
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(r["controller"], "hybrid", "no fallback to fbs");
    assert!(r["duration_s"]["original"].as_f64().unwrap() > 11.0 * 3600.0);
    let seg = &r["segments"];
    // Not one batch refused by the guards over 11 hours (1597 with an infinite memory).
    assert_eq!(seg["hybrid_fallbacks"], 0, "{seg}");
    let dev = seg["max_command_deviation_mm"].as_f64().unwrap();
    assert!(dev < 1.5, "largest departure from the path {dev} mm");
    // The part: a few µm RMS while printing, as at the start of the print.
    let printing = r["shaped"]["printing"]["rms_error_um"].as_f64().unwrap();
    assert!(printing < 5.0, "RMS while printing {printing} µm");
}
