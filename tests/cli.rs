//! The command line as users and scripts see it: outputs, messages, exit codes, and that a
//! failed run leaves no output file behind.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command as StdCommand, Stdio};

use assert_cmd::Command;
use predicates::prelude::*;

fn bin() -> Command {
    Command::cargo_bin("hfbf-gcode").unwrap()
}

fn sample(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/gcode")
        .join(name)
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn plan_writes_csv_and_json_per_the_contract() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("traj.csv");
    let out = bin()
        .arg("plan")
        .arg(sample("prusaslicer-2.5.2_cube.gcode"))
        .arg("--csv")
        .arg(&csv)
        .arg("--json")
        .assert()
        .success()
        .get_output()
        .stdout
        .clone();
    let json: serde_json::Value = serde_json::from_slice(&out).unwrap();
    let duration = json["duration_s"].as_f64().unwrap();
    assert!(duration > 600.0, "{duration}");
    assert!(json["moves"].as_u64().unwrap() > 7000);
    assert!(json["slicer_estimate_s"].as_f64().unwrap() > 1000.0);
    for axis in ["x", "y", "z", "e"] {
        assert!(json["peaks"][axis]["velocity_mm_s"].as_f64().unwrap() > 0.0);
    }
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("t_s,x_mm,y_mm,z_mm,e_mm,line"));
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len() as u64, json["samples"].as_u64().unwrap());
    let second: Vec<&str> = rows[1].split(',').collect();
    assert_eq!(second.len(), 6);
    assert_eq!(second[0], "0.001000");
    let last: Vec<f64> = rows[rows.len() - 1]
        .split(',')
        .map(|v| v.parse().unwrap())
        .collect();
    assert!(last[0] >= duration);
    // Source lines are 1-based and within the file.
    let n_lines = std::fs::read_to_string(sample("prusaslicer-2.5.2_cube.gcode"))
        .unwrap()
        .lines()
        .count();
    assert!(rows.iter().all(|r| {
        let l: usize = r.rsplit(',').next().unwrap().parse().unwrap();
        l <= n_lines
    }));
}

#[test]
fn json_can_go_to_a_file() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("s.json");
    bin()
        .arg("plan")
        .arg(sample("superslicer-2.3.56_klipper.gcode"))
        .arg(format!("--json={}", json.display()))
        .assert()
        .success()
        .stderr(predicate::str::contains("TIMELAPSE_TAKE_FRAME ×25"));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
    assert_eq!(v["unknown_commands"]["TIMELAPSE_TAKE_FRAME"], 25);
}

/// Runs `plan` on a one-file program expected to fail; checks the message and that the
/// CSV output was not created.
fn assert_input_error(program: &str, expected: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let input = write(dir.path(), "bad.gcode", program);
    let csv = dir.path().join("out.csv");
    let assert = bin()
        .arg("plan")
        .arg(&input)
        .arg("--csv")
        .arg(&csv)
        .assert()
        .code(1);
    let stderr = String::from_utf8_lossy(&assert.get_output().stderr).into_owned();
    for e in expected {
        assert!(stderr.contains(e), "expected {e:?} in:\n{stderr}");
    }
    assert!(!csv.exists(), "no output on failure");
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(leftovers.len(), 1, "only the input remains: {leftovers:?}");
}

#[test]
fn bad_number_names_file_line_column_and_text() {
    assert_input_error(
        "G21\nG1 X10 F3000\nG1 X1.2.3 Y5\n",
        &[
            "bad.gcode:3:4: error: bad number 'X1.2.3' for X",
            "3 | G1 X1.2.3 Y5",
            "  |    ^",
        ],
    );
}

#[test]
fn bad_checksum() {
    assert_input_error(
        "N1 G1 X10*99\n",
        &["bad.gcode:1:10: error: bad checksum: line says *99, its bytes give *80"],
    );
}

#[test]
fn arc_with_no_centre() {
    assert_input_error(
        "G1 X10 Y10 F3000\nG2 X20 Y10 E1\n",
        &["bad.gcode:2:1: error: arc with no centre: G2/G3 needs I/J (centre offset) or R (radius)"],
    );
}

#[test]
fn unknown_units() {
    assert_input_error(
        "G70\nG1 X1\n",
        &["bad.gcode:1:1: error: unknown unit command G70"],
    );
    assert_input_error(
        "G1 X10mm F3000\n",
        &["bad.gcode:1:4: error: unknown unit 'mm' in 'X10mm'"],
    );
}

#[test]
fn absurd_feedrates() {
    assert_input_error(
        "G1 X10 F9000000\n",
        &["bad.gcode:1:8: error: absurd feedrate F9000000"],
    );
    assert_input_error(
        "G1 X10 F0\n",
        &["bad.gcode:1:8: error: feedrate must be positive, got F0"],
    );
    assert_input_error(
        "G1 X10 F-60\n",
        &["error: feedrate must be positive, got F-60"],
    );
}

#[test]
fn missing_value_and_absurd_coordinate() {
    assert_input_error("G1 X Y10\n", &["bad.gcode:1:4: error: missing value for X"]);
    assert_input_error(
        "G1 X1000000\n",
        &["bad.gcode:1:4: error: absurd coordinate X1000000"],
    );
}

#[test]
fn missing_file() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("out.csv");
    bin()
        .arg("plan")
        .arg(dir.path().join("nope.gcode"))
        .arg("--csv")
        .arg(&csv)
        .assert()
        .code(1)
        .stderr(
            predicate::str::contains("error: cannot open")
                .and(predicate::str::contains("nope.gcode")),
        );
    assert!(!csv.exists());
}

#[test]
fn bad_profile_names_the_json_path() {
    let dir = tempfile::tempdir().unwrap();
    let mut v: serde_json::Value =
        serde_json::from_str(hfbf_gcode::profile::DEFAULT_PROFILE_JSON).unwrap();
    v["axes"]["y"]["model"]["stiffness_kg_s2"] = serde_json::json!(0.0);
    let p = write(dir.path(), "p.json", &v.to_string());
    let csv = dir.path().join("out.csv");
    bin()
        .arg("plan")
        .arg(sample("prusaslicer-2.5.2_cube.gcode"))
        .arg("--profile")
        .arg(&p)
        .arg("--csv")
        .arg(&csv)
        .assert()
        .code(1)
        .stderr(predicate::str::contains(
            "p.json: axes.y.model.stiffness_kg_s2: must be positive, got 0",
        ));
    assert!(!csv.exists());
    let p = write(
        dir.path(),
        "broken.json",
        "{\n  \"name\": \"x\",\n  oops\n}",
    );
    bin()
        .arg("plan")
        .arg(sample("prusaslicer-2.5.2_cube.gcode"))
        .arg("--profile")
        .arg(&p)
        .assert()
        .code(1)
        .stderr(predicate::str::contains("broken.json:3:3: invalid JSON"));
}

#[test]
fn an_existing_output_survives_a_failed_run() {
    let dir = tempfile::tempdir().unwrap();
    let input = write(dir.path(), "bad.gcode", "G1 X10 F3000\nG1 X--1\n");
    let csv = write(dir.path(), "keep.csv", "precious\n");
    bin()
        .arg("plan")
        .arg(&input)
        .arg("--csv")
        .arg(&csv)
        .assert()
        .code(1);
    assert_eq!(std::fs::read_to_string(&csv).unwrap(), "precious\n");
}

#[test]
fn never_writes_over_the_input() {
    let dir = tempfile::tempdir().unwrap();
    let input = write(dir.path(), "part.gcode", "G1 X10 F3000\n");
    bin()
        .arg("plan")
        .arg(&input)
        .arg("--csv")
        .arg(&input)
        .assert()
        .code(1)
        .stderr(predicate::str::contains("refusing to write"));
    bin()
        .arg("plan")
        .arg("--json")
        .arg(dir.path().join("other.gcode"))
        .arg(&input)
        .assert()
        .code(1)
        .stderr(predicate::str::contains("looks like G-code"));
    assert_eq!(std::fs::read_to_string(&input).unwrap(), "G1 X10 F3000\n");
}

#[test]
fn usage_errors_exit_2() {
    bin().arg("plan").assert().code(2);
    bin().arg("--frobnicate").assert().code(2);
    // A bare word is the main job's input file.
    bin()
        .args(["frobnicate", "-o", "x.gcode"])
        .assert()
        .code(1)
        .stderr(predicate::str::contains("cannot open frobnicate"));
    bin().arg("--help").assert().success();
}

#[test]
fn unknown_commands_warn_but_pass() {
    let dir = tempfile::tempdir().unwrap();
    let input = write(
        dir.path(),
        "m.gcode",
        "G1 X10 F3000\nM999 frob\nMY_MACRO A=1\nG1 X20\n",
    );
    bin()
        .arg("plan")
        .arg(&input)
        .assert()
        .success()
        .stderr(predicate::str::contains(
            "2 command(s) passed through without interpretation: M999, MY_MACRO",
        ));
}

#[test]
fn a_closed_stdout_pipe_is_not_an_error() {
    let mut child = StdCommand::new(assert_cmd::cargo::cargo_bin("hfbf-gcode"))
        .arg("plan")
        .arg(sample("prusaslicer-2.5.2_cube.gcode"))
        .args(["--csv", "-"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut first)
        .unwrap();
    assert_eq!(first.trim_end(), "t_s,x_mm,y_mm,z_mm,e_mm,line");
    // The reader is dropped here: the pipe closes while the tool is still writing.
    let out = child.wait_with_output().unwrap();
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(!String::from_utf8_lossy(&out.stderr).contains("error"));
}

#[test]
fn verify_names_line_column_and_rule_and_tolerates_what_the_original_has() {
    let dir = tempfile::tempdir().unwrap();
    let profile =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("machine-profiles/creality-k1-max.json");
    // A retraction merged into 0.1 mm of x/y motion (what issue 7 found), a move off the bed.
    let bad = write(
        dir.path(),
        "bad.gcode",
        "G90\nM82\nG1 X10 Y10 F3000\nG1 X10.1 Y10 E6.5 F60\nG1 X400 Y10\n",
    );
    bin()
        .arg("verify")
        .arg(&bad)
        .arg("--profile")
        .arg(&profile)
        .assert()
        .code(1)
        .stderr(predicate::str::contains(
            "bad.gcode:4:14: error: extrusion_cross_section (refused): move exceeds maximum extrusion",
        ))
        .stderr(predicate::str::contains(
            "bad.gcode:5:4: error: out_of_range (refused): move out of range: x = 400.0000 mm",
        ));
    // A z lift faster than the profile's z limit: stretched; tolerated only when the
    // original has the same line.
    let original = write(
        dir.path(),
        "orig.gcode",
        "G90\nG1 Z5 F3000\nG1 X20 Y20 F3000\n",
    );
    let shaped = write(
        dir.path(),
        "shaped.gcode",
        "G90\nG1 Z5 F3000\nG1 X10 Y10 F3000\nG1 X20 Y20\n",
    );
    bin()
        .arg("verify")
        .arg(&shaped)
        .arg("--profile")
        .arg(&profile)
        .assert()
        .code(1)
        .stderr(predicate::str::contains(
            "shaped.gcode:2:7: error: axis_feedrate (stretched)",
        ));
    bin()
        .arg("verify")
        .arg(&shaped)
        .arg("--profile")
        .arg(&profile)
        .arg("--original")
        .arg(&original)
        .assert()
        .success()
        .stdout(predicate::str::contains(
            "0 refused, 0 stretched, 1 stretched as in the original (passed)",
        ));
    // A zero-length move with a trace of extrusion at a travel feed (an extruder-only move
    // over its speed limit): the shaper writes it without its X/Y words; still the
    // original's line.
    let original = write(
        dir.path(),
        "orig2.gcode",
        "G90\nM83\nG1 X20 Y20 F12000\nG1 X20 Y20 E.00001\n",
    );
    let shaped = write(
        dir.path(),
        "shaped2.gcode",
        "G90\nM83\nG1 X20 Y20 F12000\nG1 E.00001\n",
    );
    bin()
        .arg("verify")
        .arg(&shaped)
        .arg("--profile")
        .arg(&profile)
        .arg("--original")
        .arg(&original)
        .assert()
        .success()
        .stdout(predicate::str::contains(
            "1 stretched as in the original (passed)",
        ));
}

#[test]
fn binary_gcode_is_refused_naming_the_slicer_setting() {
    // A PrusaSlicer 2.7+ .bgcode file header: magic, version 1, checksum type CRC32.
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("part.bgcode");
    let mut bytes = b"GCDE".to_vec();
    bytes.extend_from_slice(&1u32.to_le_bytes());
    bytes.extend_from_slice(&1u16.to_le_bytes());
    bytes.extend_from_slice(&[0u8; 64]);
    std::fs::write(&input, &bytes).unwrap();
    let out = dir.path().join("shaped.gcode");
    let assert = bin().arg(&input).arg("-o").arg(&out).assert().failure();
    let err = String::from_utf8_lossy(&assert.get_output().stderr).to_string();
    assert!(
        err.contains("part.bgcode")
            && err.contains("binary G-code")
            && err.contains("Supports binary G-code"),
        "{err}"
    );
    assert!(!out.exists(), "nothing may be written");
    let assert = bin()
        .arg("plan")
        .arg(&input)
        .arg("--json")
        .assert()
        .failure();
    let err = String::from_utf8_lossy(&assert.get_output().stderr).to_string();
    assert!(err.contains("binary G-code"), "{err}");
    // The input is untouched.
    assert_eq!(std::fs::read(&input).unwrap(), bytes);
}

#[test]
fn a_file_that_shapes_into_nothing_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("shaped.gcode");
    // Empty, or only comments: an error, nothing written.
    for (name, text) in [
        ("empty.gcode", ""),
        ("comments.gcode", "; a note\n\n;another\n"),
    ] {
        let input = dir.path().join(name);
        std::fs::write(&input, text).unwrap();
        let assert = bin().arg(&input).arg("-o").arg(&out).assert().failure();
        let err = String::from_utf8_lossy(&assert.get_output().stderr).to_string();
        assert!(
            err.contains(name)
                && err.contains("no G-code command")
                && err.contains("nothing written"),
            "{err}"
        );
        assert!(!out.exists(), "{name}: nothing may be written");
        assert_eq!(std::fs::read_to_string(&input).unwrap(), text);
    }
    // Commands but no x/y move (a heater macro, a z/e-only test): written as it was, with
    // a warning; exit 0 (a post-processing hook must not fail a legitimate file).
    let input = dir.path().join("heat.gcode");
    let text = "M104 S200\nG28\nG1 Z5 F300\nG1 E5 F100\n";
    std::fs::write(&input, text).unwrap();
    let assert = bin().arg(&input).arg("-o").arg(&out).assert().success();
    let err = String::from_utf8_lossy(&assert.get_output().stderr).to_string();
    assert!(
        err.contains("warning") && err.contains("heat.gcode") && err.contains("nothing was shaped"),
        "{err}"
    );
    let shaped = std::fs::read_to_string(&out).unwrap();
    for l in text.lines() {
        assert!(shaped.contains(l), "{l} kept");
    }
    // Quiet means quiet.
    let assert = bin()
        .arg(&input)
        .arg("-o")
        .arg(&out)
        .arg("-q")
        .assert()
        .success();
    assert!(assert.get_output().stderr.is_empty());
}
