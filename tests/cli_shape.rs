//! The main job as users run it: shaped G-code that does everything the original did,
//! the report of CONTRACTS §6, `--in-place`, many files at once, and bad input.

use std::path::{Path, PathBuf};

use assert_cmd::Command;
use predicates::prelude::*;

fn bin() -> Command {
    Command::cargo_bin("hfbf-gcode").unwrap()
}

fn cube() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("gcode-samples/cube.gcode")
}

/// A bundled profile by file stem.
fn bundled(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("machine-profiles")
        .join(format!("{name}.json"))
}

/// Lines the shaping must keep: everything that is not a motion command.
fn kept_lines(text: &str) -> Vec<&str> {
    text.lines()
        .filter(|l| {
            let t = l.trim_start();
            let motion = ["G0 ", "G1 ", "G2 ", "G3 "]
                .iter()
                .any(|g| t.starts_with(g));
            let ours = t.starts_with("; shaped by hfbf-gcode") || t.starts_with("; hfbf-gcode:");
            !motion && !ours
        })
        .collect()
}

/// The E word values of motion lines, in order.
fn e_word(l: &str) -> Option<String> {
    if !(l.starts_with("G1 ") || l.starts_with("G0 ")) {
        return None;
    }
    l.split(';')
        .next()
        .unwrap()
        .split_whitespace()
        .find(|w| w.starts_with('E'))
        .map(|w| format!("{:.5}", w[1..].parse::<f64>().unwrap()))
}

fn e_values(text: &str) -> Vec<String> {
    text.lines().filter_map(e_word).collect()
}

/// E values of the motion lines that end a run of motion lines (the next line is not a
/// move): shaped segments may merge across consecutive moves, but every run ends exactly.
fn run_end_e_values(text: &str) -> Vec<String> {
    let lines: Vec<&str> = text.lines().collect();
    let is_move = |l: &str| {
        l.starts_with("G1 ") || l.starts_with("G0 ") || l.starts_with("G2 ") || l.starts_with("G3 ")
    };
    lines
        .iter()
        .enumerate()
        .filter(|(i, l)| is_move(l) && !lines.get(i + 1).is_some_and(|n| is_move(n)))
        .filter_map(|(_, l)| e_word(l))
        .collect()
}

#[test]
fn controller_none_writes_the_input_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("same.gcode");
    let report = dir.path().join("r.json");
    bin()
        .arg(cube())
        .arg("-o")
        .arg(&out)
        .args(["--controller", "none", "-q", "--report"])
        .arg(&report)
        .assert()
        .success();
    assert_eq!(std::fs::read(&out).unwrap(), std::fs::read(cube()).unwrap());
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(r["controller"], "none");
    assert_eq!(r["original"]["axes"]["x"], r["shaped"]["axes"]["x"]);
}

#[test]
fn hybrid_shaping_keeps_every_other_line_and_every_extrusion_and_reduces_the_error() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("shaped.gcode");
    let report = dir.path().join("r.json");
    let html = dir.path().join("r.html");
    bin()
        .arg(cube())
        .arg("-o")
        .arg(&out)
        .arg("--report")
        .arg(&report)
        .arg("--html")
        .arg(&html)
        .assert()
        .success()
        .stderr(predicate::str::contains("rewritten"));
    let original = std::fs::read_to_string(cube()).unwrap();
    let shaped = std::fs::read_to_string(&out).unwrap();
    assert!(shaped.contains("; shaped by hfbf-gcode"));
    // Every non-motion line in the same order (limit lines may be re-asserted between).
    let want = kept_lines(&original);
    let got = kept_lines(&shaped);
    let mut it = got.iter();
    for w in &want {
        assert!(it.any(|g| g == w), "line {w:?} missing or out of order");
    }
    // Absolute extrusion (M82): every original E value at the end of a run of moves is
    // reached, in order, exactly.
    let we = run_end_e_values(&original);
    let ge = e_values(&shaped);
    let mut it = ge.iter();
    for w in &we {
        assert!(it.any(|g| g == w), "E{w} never reached, or out of order");
    }
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    for key in ["controller", "duration_s", "original", "shaped"] {
        assert!(r.get(key).is_some(), "report lacks {key}");
    }
    assert_eq!(r["controller"], "hybrid");
    for axis in ["x", "y"] {
        let before = r["original"]["axes"][axis]["rms_error_um"]
            .as_f64()
            .unwrap();
        let after = r["shaped"]["axes"][axis]["rms_error_um"].as_f64().unwrap();
        assert!(after < 0.2 * before, "{axis}: {before} → {after} µm");
        assert!(r["shaped"]["axes"][axis]["max_error_um"].as_f64().unwrap() > 0.0);
    }
    assert!(r["duration_s"]["shaped"].as_f64().unwrap() > 0.0);
    assert!(!r["shaped"]["worst"].as_array().unwrap().is_empty());
    let printing_before = r["original"]["printing"]["rms_error_um"].as_f64().unwrap();
    let printing_after = r["shaped"]["printing"]["rms_error_um"].as_f64().unwrap();
    // On the default printer (micrometres of static error, tens of micrometres of ringing)
    // the error while printing falls to an eighth (45 → 5.7 µm on this cube); on the
    // paper's plant, whose cable term is millimetres, it fell to a twentieth.
    assert!(
        printing_after < 0.2 * printing_before,
        "{printing_before} → {printing_after}"
    );
    // The shaped file runs as long as the original, within a few per cent.
    let (d0, d1) = (
        r["duration_s"]["original"].as_f64().unwrap(),
        r["duration_s"]["shaped"].as_f64().unwrap(),
    );
    assert!((d1 / d0 - 1.0).abs() < 0.03, "{d0} s → {d1} s");
    // One self-contained page: inline SVG plots, no scripts, nothing fetched.
    let page = std::fs::read_to_string(&html).unwrap();
    assert!(page.starts_with("<!DOCTYPE html>"));
    assert_eq!(
        page.matches("<svg").count(),
        3,
        "time, layer and spectrum plots"
    );
    for s in [
        "Tracking error over time",
        "Worst layer",
        "Error spectrum",
        "Per feature",
    ] {
        assert!(page.contains(s), "{s}");
    }
    let without_ns = page.replace("xmlns=\"http://www.w3.org/2000/svg\"", "");
    assert!(!without_ns.contains("<script") && !without_ns.contains("http"));
}

#[test]
fn in_place_replaces_the_file_and_bad_input_leaves_it_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("part.gcode");
    std::fs::write(&f, "G21\nG90\nG1 X10 Y5 F3000\nG1 X20 Y5\nM400\n").unwrap();
    let profile = bundled("generic-printer");
    bin()
        .args(["--in-place", "-q", "--profile"])
        .arg(&profile)
        .arg(&f)
        .assert()
        .success();
    let text = std::fs::read_to_string(&f).unwrap();
    assert!(text.contains("; shaped by hfbf-gcode"), "{text}");
    assert!(text.ends_with("M400\n"));
    let bad = "G21\nG1 X10 Y5 F3000\nG1 X1.2.3\n";
    std::fs::write(&f, bad).unwrap();
    bin()
        .args(["--in-place", "-q", "--profile"])
        .arg(&profile)
        .arg(&f)
        .assert()
        .code(1)
        .stderr(predicate::str::contains("part.gcode:3:"));
    assert_eq!(std::fs::read_to_string(&f).unwrap(), bad);
    // No temporary file is left behind.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
}

#[test]
fn in_place_without_a_profile_is_refused_and_points_to_calibration() {
    // Slicer post-processing shapes a real print: the embedded default is no calibration
    // of the printer, so it is not used for one.
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("part.gcode");
    let text = "G21\nG90\nG1 X10 Y5 F3000\nG1 X20 Y5\nM400\n";
    std::fs::write(&f, text).unwrap();
    for quiet in [false, true] {
        let mut cmd = bin();
        cmd.arg("--in-place").arg(&f);
        if quiet {
            cmd.arg("-q");
        }
        cmd.assert().code(1).stderr(
            predicate::str::contains("error: --in-place without --profile")
                .and(predicate::str::contains("not a calibration of this one"))
                .and(predicate::str::contains("hfbf-gcode calibrate gen"))
                .and(predicate::str::contains("calibrate fit"))
                .and(predicate::str::contains("docs/CALIBRATION.md"))
                .and(predicate::str::contains(
                    "--profile with the bundled profile",
                ))
                .and(predicate::str::contains("the input was not changed")),
        );
        assert_eq!(std::fs::read_to_string(&f).unwrap(), text);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
    // -o with the default is a preview, not a print: allowed.
    bin()
        .arg(&f)
        .arg("-o")
        .arg(dir.path().join("preview.gcode"))
        .arg("-q")
        .assert()
        .success();
}

#[test]
fn usage_errors() {
    bin()
        .arg(cube())
        .assert()
        .code(1)
        .stderr(predicate::str::contains("-o SHAPED.gcode"));
    bin()
        .arg(cube())
        .args(["-o", "/tmp/x.gcode", "--controller", "bogus"])
        .assert()
        .code(2);
    bin()
        .arg(cube())
        .arg("-o")
        .arg(cube())
        .assert()
        .code(1)
        .stderr(predicate::str::contains("over the input"));
}

#[test]
fn shape_many_files_into_a_directory() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.gcode");
    let b = dir.path().join("b.gcode");
    std::fs::write(&a, "G21\nG90\nG1 X10 Y5 F3000\nG1 X20 Y5\n").unwrap();
    std::fs::write(&b, "G21\nG90\nG1 X5 Y10 F3000\nG1 X5 Y20\n").unwrap();
    let out = dir.path().join("out");
    bin()
        .arg("shape")
        .arg(&a)
        .arg(&b)
        .arg("--out-dir")
        .arg(&out)
        .args(["--controller", "fbs", "--report", "-q"])
        .assert()
        .success();
    for n in ["a.gcode", "b.gcode", "a.report.json", "b.report.json"] {
        assert!(out.join(n).is_file(), "{n}");
    }
}

/// The last X and Y written before line `marker` (the firmware's position there).
fn position_before(text: &str, marker: &str) -> (f64, f64) {
    let (mut x, mut y) = (f64::NAN, f64::NAN);
    for l in text.lines() {
        if l.starts_with(marker) {
            return (x, y);
        }
        if l.starts_with("G1 ") || l.starts_with("G0 ") {
            for w in l.split(';').next().unwrap().split_whitespace() {
                if let Some(v) = w.strip_prefix('X') {
                    x = v.parse().unwrap();
                }
                if let Some(v) = w.strip_prefix('Y') {
                    y = v.parse().unwrap();
                }
            }
        }
    }
    panic!("{marker} not found");
}

#[test]
fn every_sync_point_is_reached_exactly_and_relative_extrusion_is_kept_per_move() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("sync.gcode");
    let mut g = String::from("G21\nG90\nM83\nG1 X10 Y0 F6000\n");
    // A zig-zag at speed (it rings), a dwell, more, a heat-and-wait, more.
    for k in 0..20 {
        g.push_str(&format!("G1 X{} Y{} E0.5 F4800\n", 10 + 5 * (k % 2), 5 * k));
    }
    g.push_str("G4 P200\n");
    for k in 0..10 {
        g.push_str(&format!("G1 X{} Y{} E0.25\n", 40 + 7 * (k % 2), 3 * k));
    }
    g.push_str("M109 S200\nG1 X0 Y0 F6000\n");
    std::fs::write(&f, &g).unwrap();
    let out = dir.path().join("s.gcode");
    for controller in ["fbs", "hybrid", "zv"] {
        bin()
            .arg(&f)
            .arg("-o")
            .arg(&out)
            .args(["--controller", controller, "-q"])
            .assert()
            .success();
        let text = std::fs::read_to_string(&out).unwrap();
        assert_eq!(
            position_before(&text, "G4 P200"),
            (15.0, 95.0),
            "{controller}"
        );
        assert_eq!(position_before(&text, "M109"), (47.0, 27.0), "{controller}");
        // Relative E: the total between sync points is the original's, to 1e-5 mm.
        let e_sum = |from: &str, to: &str| -> f64 {
            let a = text.find(from).unwrap_or(0);
            let b = text.find(to).unwrap();
            text[a..b]
                .lines()
                .filter(|l| l.starts_with("G1"))
                .filter_map(|l| l.split_whitespace().find(|w| w.starts_with('E')))
                .map(|w| w[1..].parse::<f64>().unwrap())
                .sum()
        };
        assert!(
            (e_sum("M83", "G4 P200") - 10.0).abs() < 1e-5,
            "{controller}"
        );
        assert!(
            (e_sum("G4 P200", "M109") - 2.5).abs() < 1e-5,
            "{controller}"
        );
    }
}

#[test]
fn klipper_macros_and_exclude_object_lines_keep_their_order() {
    let dir = tempfile::tempdir().unwrap();
    let input =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("gcode-samples/klipper-exclude-object.gcode");
    let out = dir.path().join("k.gcode");
    bin()
        .arg(&input)
        .arg("-o")
        .arg(&out)
        .args(["--controller", "fbs", "-q"])
        .assert()
        .success();
    let original = std::fs::read_to_string(&input).unwrap();
    let shaped = std::fs::read_to_string(&out).unwrap();
    let want = kept_lines(&original);
    let got = kept_lines(&shaped);
    let mut it = got.iter();
    for w in &want {
        assert!(it.any(|g| g == w), "line {w:?} missing or out of order");
    }
    assert!(
        want.iter()
            .filter(|l| l.starts_with("EXCLUDE_OBJECT"))
            .count()
            >= 5
    );
}

#[test]
fn a_command_that_leaves_the_path_is_never_written() {
    // With a deviation limit no compensation can meet, the hybrid run is refused and the
    // file is shaped with standard FBF instead, saying so. On the paper's printer, whose
    // cable term needs millimetres of compensation over a part.
    let dir = tempfile::tempdir().unwrap();
    let input = Path::new(env!("CARGO_MANIFEST_DIR")).join("gcode-samples/vase-spiral.gcode");
    let out = dir.path().join("v.gcode");
    let report = dir.path().join("v.json");
    let paper = bundled("paper-3d-printer");
    bin()
        .arg(&input)
        .arg("-o")
        .arg(&out)
        .arg("--report")
        .arg(&report)
        .arg("--profile")
        .arg(&paper)
        .args(["--max-deviation", "0.5"])
        .assert()
        .success()
        .stderr(
            predicate::str::contains("off the path")
                .and(predicate::str::contains("with fbs instead")),
        );
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(r["controller"], "fbs");
    assert_eq!(r["segments"]["fallback_from"], "hybrid");
    // fbs itself is held to the limit too: it has nothing to fall back to.
    bin()
        .arg(&input)
        .arg("-o")
        .arg(&out)
        .arg("--profile")
        .arg(&paper)
        .args(["--controller", "fbs", "--max-deviation", "0.0001", "-q"])
        .assert()
        .code(1)
        .stderr(predicate::str::contains("off the path"));
}

#[test]
fn the_report_gives_the_static_offset_compensated_apart_from_the_vibration() {
    // The paper's plant: cable stiffness F = 1.0·y|y| (mN, y in mm) against k = 24674
    // kg/s², so holding the head at y takes a static offset of y²/24674 mm. The report's
    // static offset compensated is that figure at the part's far corner, the unshaped
    // error's static part is the same size, and vibration is reported apart from it.
    let dir = tempfile::tempdir().unwrap();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let report = dir.path().join("r.json");
    bin()
        .arg(cube())
        .arg("-o")
        .arg(dir.path().join("s.gcode"))
        .arg("--profile")
        .arg(root.join("machine-profiles/paper-3d-printer.json"))
        .arg("--report")
        .arg(&report)
        .assert()
        .success()
        .stderr(predicate::str::contains("static offset compensated x ≤"));
    // The farthest the path goes on each axis, from the planner.
    let profile = hfbf_gcode::profile::Profile::from_file(
        &root.join("machine-profiles/paper-3d-printer.json"),
    )
    .unwrap();
    let gcode = std::fs::read(cube()).unwrap();
    let mut far = [0.0f64; 2];
    hfbf_gcode::plan::plan_reader(&gcode[..], &profile, |s: &hfbf_gcode::plan::Sample| {
        far[0] = far[0].max(s.pos[0].abs());
        far[1] = far[1].max(s.pos[1].abs());
        Ok(())
    })
    .unwrap();
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    for (a, name) in ["x", "y"].iter().enumerate() {
        let expected_um = 1e3 * far[a] * far[a] / 24674.0;
        let shaped = &r["shaped"]["axes"][name];
        let original = &r["original"]["axes"][name];
        let offset = shaped["static_offset"]["max_um"].as_f64().unwrap();
        assert!(
            (offset - expected_um).abs() < 0.05 * expected_um,
            "{name}: static offset {offset:.1} µm, the cable needs {expected_um:.1} µm"
        );
        let rms = shaped["static_offset"]["rms_um"].as_f64().unwrap();
        assert!(rms > 0.3 * offset && rms <= offset, "{name}: RMS {rms}");
        // Unshaped, the error is mostly that offset; shaped, the static part is gone and
        // what is left is reported apart from the vibration.
        let o_static = original["static_error"]["rms_error_um"].as_f64().unwrap();
        let o_vib = original["vibration_error"]["rms_error_um"]
            .as_f64()
            .unwrap();
        let s_static = shaped["static_error"]["rms_error_um"].as_f64().unwrap();
        let s_vib = shaped["vibration_error"]["rms_error_um"].as_f64().unwrap();
        assert!(
            (o_static - rms).abs() < 0.1 * rms,
            "{name}: {o_static} vs {rms}"
        );
        // (What is left is where a chunk starts at a sync point with a z move: the command
        // starts where the firmware stands and stands still while z moves.)
        assert!(
            s_static < 0.15 * o_static,
            "{name}: static {o_static} → {s_static}"
        );
        assert!(
            o_vib > 0.0 && s_vib < 0.5 * o_vib,
            "{name}: vibration {o_vib} → {s_vib}"
        );
        // The split covers the whole error.
        let total = shaped["rms_error_um"].as_f64().unwrap();
        assert!(total <= s_static + s_vib + 1e-9 && total >= s_static.max(s_vib));
        assert!(
            original["static_offset"].is_null(),
            "the original holds no offset"
        );
    }
}

#[test]
fn homing_moves_are_not_counted_as_tracking_error() {
    // A few printed lines, then `G28 X0`. The firmware homes with the acceleration the
    // shaped file sets (raised so its segments run as timed), the intended path with the
    // profile's: compared point for point, the homing move alone once made the shaped x
    // error ten times the original's (78 µm RMS, 489 µm max against 7.8 µm, 61 µm).
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("home.gcode");
    let mut g = String::from("G21\nG90\nM83\nG28\nG1 Z0.2 F600\nG1 X20 Y20 F6000\n");
    for k in 0..30 {
        g.push_str(&format!(
            "G1 X{} Y{} E0.5 F3000\n",
            20 + 60 * (k % 2),
            20 + 2 * k
        ));
    }
    g.push_str("G28 X0\nG1 Z10 F600\n");
    std::fs::write(&f, g).unwrap();
    let report = dir.path().join("r.json");
    bin()
        .arg(&f)
        .arg("-o")
        .arg(dir.path().join("s.gcode"))
        .args(["--controller", "fbs", "-q", "--report"])
        .arg(&report)
        .assert()
        .success();
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    let rms = |run: &str| r[run]["axes"]["x"]["rms_error_um"].as_f64().unwrap();
    assert!(
        rms("shaped") < rms("original"),
        "x RMS {} → {} µm",
        rms("original"),
        rms("shaped")
    );
}
