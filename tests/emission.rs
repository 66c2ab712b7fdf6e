//! What the shaped file does on the way from the planned command to the printer: the
//! firmware's own input shaper switched off and restored, retractions and z moves held
//! still where the controllers planned them, and the report's error by cause.

use std::path::{Path, PathBuf};

use assert_cmd::Command;
use predicates::prelude::*;

fn bin() -> Command {
    Command::cargo_bin("hfbf-gcode").unwrap()
}

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn sample(name: &str) -> PathBuf {
    root().join("gcode-samples").join(name)
}

/// A bundled profile with `edit` applied, written to `dir`.
fn profile_with(dir: &Path, name: &str, edit: impl FnOnce(&mut serde_json::Value)) -> PathBuf {
    let mut v: serde_json::Value = serde_json::from_slice(
        &std::fs::read(root().join("machine-profiles").join(format!("{name}.json"))).unwrap(),
    )
    .unwrap();
    edit(&mut v);
    let p = dir.join(format!("{name}-edited.json"));
    std::fs::write(&p, v.to_string()).unwrap();
    p
}

fn shape(input: &Path, profile: &Path, extra: &[&str]) -> (String, String) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("s.gcode");
    let assert = bin()
        .arg(input)
        .arg("-o")
        .arg(&out)
        .arg("--profile")
        .arg(profile)
        .args(extra)
        .assert()
        .success();
    let stderr = String::from_utf8_lossy(&assert.get_output().stderr).into_owned();
    (std::fs::read_to_string(&out).unwrap(), stderr)
}

/// `verify` of the shaped `text` (written to a file) on `profile`, against `original`.
fn verify(text: &str, profile: &Path, original: &Path) -> assert_cmd::assert::Assert {
    let dir = tempfile::tempdir().unwrap();
    let shaped = dir.path().join("s.gcode");
    std::fs::write(&shaped, text).unwrap();
    bin()
        .arg("verify")
        .arg(&shaped)
        .arg("--profile")
        .arg(profile)
        .arg("--original")
        .arg(original)
        .assert()
}

#[test]
fn klipper_input_shaper_is_switched_off_for_the_shaped_motion_and_restored_at_the_end() {
    let dir = tempfile::tempdir().unwrap();
    let p = profile_with(dir.path(), "creality-k1-max", |v| {
        v["firmware"]["input_shaper"] = serde_json::json!({
            "x": {"type": "mzv", "frequency_hz": 58.0, "damping_ratio": 0.1},
            "y": {"type": "ei", "frequency_hz": 42.5}
        });
    });
    let off_report = dir.path().join("off.json");
    let (text, stderr) = shape(
        &sample("benchy-layers.gcode"),
        &p,
        &["-q", "--report", off_report.to_str().unwrap()],
    );
    assert!(!stderr.contains("warning"), "{stderr}");
    let lines: Vec<&str> = text.lines().collect();
    let off = lines
        .iter()
        .position(|l| *l == "SET_INPUT_SHAPER SHAPER_FREQ_X=0 SHAPER_FREQ_Y=0")
        .expect("switched off");
    // Before any shaped segment, after no x/y motion of the input.
    let first_segment = lines
        .iter()
        .position(|l| l.starts_with("G1 X") || l.starts_with("G1 Y"))
        .unwrap();
    assert!(off < first_segment);
    // Restored as configured (the default damping ratio 0.1 where none is given), after
    // the last line.
    assert_eq!(
        *lines.last().unwrap(),
        "SET_INPUT_SHAPER SHAPER_TYPE_X=mzv SHAPER_FREQ_X=58 DAMPING_RATIO_X=0.1 SHAPER_TYPE_Y=ei SHAPER_FREQ_Y=42.5 DAMPING_RATIO_Y=0.1"
    );
    // Kept on: nothing about the shaper is written; the controllers design through it
    // and the report's virtual printer shapes the shaped file with it, as the firmware
    // will.
    let keep_report = dir.path().join("keep.json");
    let (text, _) = shape(
        &sample("benchy-layers.gcode"),
        &p,
        &[
            "-q",
            "--firmware-shaper",
            "keep",
            "--report",
            keep_report.to_str().unwrap(),
        ],
    );
    assert!(!text.contains("SET_INPUT_SHAPER"));
    let read = |p: &Path| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
    };
    let (off, keep) = (read(&off_report), read(&keep_report));
    assert_eq!(off["shaped_file_firmware_shaper"], "off");
    assert_eq!(keep["shaped_file_firmware_shaper"], "kept");
    assert_eq!(off["segments"]["firmware_shaper"], "off");
    assert_eq!(keep["segments"]["firmware_shaper"], "kept");
    let rms = |r: &serde_json::Value| r["shaped"]["contour"]["rms_um"].as_f64().unwrap();
    // The same peer both times (12.2 µm). Designed through the kept shaper the file beats
    // it by far (4.3 µm; shaped for a firmware that shapes nothing, then shaped again by
    // it, it was 16.7), if not by as much as with the shaper off (1.8).
    assert_eq!(off["firmware_shaper"], keep["firmware_shaper"]);
    let peer = keep["firmware_shaper"]["run"]["contour"]["rms_um"]
        .as_f64()
        .unwrap();
    assert!(
        rms(&keep) < 0.5 * peer && rms(&off) < rms(&keep),
        "kept {} µm, off {} µm, the firmware's shaper alone {peer} µm",
        rms(&keep),
        rms(&off)
    );
    // Every stage of the report runs the kept shaper: the command's own error is no
    // larger than the printer's.
    let command = keep["segments"]["error_by_cause"]["command"]["contour"]["rms_um"]
        .as_f64()
        .unwrap();
    assert!(command <= rms(&keep), "command {command} µm");
}

#[test]
fn marlin_m593_is_switched_off_per_axis_and_the_files_own_shaper_lines_are_answered() {
    let dir = tempfile::tempdir().unwrap();
    let p = profile_with(dir.path(), "prusa-mk3s", |v| {
        v["firmware"]["input_shaper"] =
            serde_json::json!({"x": {"type": "zv", "frequency_hz": 52.0, "damping_ratio": 0.15}});
    });
    // A file that sets the firmware's shaper itself half way.
    let src = std::fs::read_to_string(sample("cube.gcode")).unwrap();
    let mut lines: Vec<&str> = src.lines().collect();
    let mid = lines.len() / 2;
    lines.insert(mid, "M593 X F40 D0.1 ; the slicer's own shaper setting");
    let input = dir.path().join("in.gcode");
    std::fs::write(&input, lines.join("\n")).unwrap();
    let (text, _) = shape(&input, &p, &["-q", "--controller", "fbs"]);
    let out: Vec<&str> = text.lines().collect();
    assert_eq!(out.iter().filter(|l| **l == "M593 X F0").count(), 2);
    let own = out
        .iter()
        .position(|l| l.starts_with("M593 X F40"))
        .unwrap();
    assert_eq!(out[own + 1], "M593 X F0", "switched off again right after");
    assert_eq!(*out.last().unwrap(), "M593 X F52 D0.15");
}

#[test]
fn a_profile_that_does_not_say_gets_one_warning_naming_the_command() {
    let (text, stderr) = shape(
        &sample("cube.gcode"),
        &root().join("machine-profiles/creality-k1-max.json"),
        &[],
    );
    assert_eq!(
        stderr.matches("warning: the profile").count(),
        1,
        "{stderr}"
    );
    assert!(stderr.contains("SET_INPUT_SHAPER SHAPER_FREQ_X=0 SHAPER_FREQ_Y=0"));
    assert!(
        !text.contains("SET_INPUT_SHAPER"),
        "nothing to restore: nothing written"
    );
}

#[test]
fn retractions_and_z_moves_are_written_as_sliced_with_x_and_y_standing_still() {
    let (text, _) = shape(
        &sample("benchy-layers.gcode"),
        &root().join("machine-profiles/creality-k1-max.json"),
        &["-q"],
    );
    let src = std::fs::read_to_string(sample("benchy-layers.gcode")).unwrap();
    // Every extruder-only and z-only line of the input, in order, as the slicer wrote it.
    let still = |l: &&str| {
        let t = l.split(';').next().unwrap().trim();
        (t.starts_with("G1 ") || t.starts_with("G0 "))
            && !t.contains('X')
            && !t.contains('Y')
            && (t.contains('E') || t.contains('Z'))
    };
    let want: Vec<&str> = src.lines().filter(still).collect();
    let got: Vec<&str> = text.lines().filter(still).collect();
    assert!(want.len() > 50);
    let mut it = got.iter();
    for w in &want {
        assert!(it.any(|g| g == w), "{w:?} missing or out of order");
    }
}

#[test]
fn the_report_says_where_the_commands_accuracy_goes() {
    let dir = tempfile::tempdir().unwrap();
    let report = dir.path().join("r.json");
    let (_, _) = shape(
        &sample("benchy-layers.gcode"),
        &root().join("machine-profiles/creality-k1-max.json"),
        &["-q", "--report", report.to_str().unwrap()],
    );
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    let e = &r["segments"]["error_by_cause"];
    let rms = |v: &serde_json::Value| v["rms_um"].as_f64().unwrap();
    let (command, written, firmware) = (
        rms(&e["command"]["contour"]),
        rms(&e["as_written"]),
        rms(&e["firmware"]),
    );
    assert!(command > 0.0 && written > 0.0 && firmware > 0.0);
    // The last stage is the report's own shaped run.
    assert_eq!(firmware, rms(&r["shaped"]["contour"]));
    // Each step's share is the root of the difference of the mean squares.
    let share = |a: f64, b: f64| (b * b - a * a).max(0.0).sqrt();
    assert!((e["segments_um"].as_f64().unwrap() - share(command, written)).abs() < 1e-9);
    assert!((e["firmware_um"].as_f64().unwrap() - share(written, firmware)).abs() < 1e-9);
    assert!(e["holds_um"].as_f64().unwrap() >= 0.0);
    // Near-hold and elsewhere samples partition the command's printing samples.
    let n = |v: &serde_json::Value| v["samples"].as_u64().unwrap();
    assert_eq!(
        n(&e["command"]["contour_near_holds"]) + n(&e["command"]["contour_elsewhere"]),
        n(&e["command"]["contour"])
    );
    assert_eq!(r["segments"]["firmware_shaper"], "unknown");
}

#[test]
fn a_climbing_segment_never_asks_z_to_go_faster_than_the_firmware_allows() {
    // The OrcaSlicer K1 Max file's travels lift z while they move (a slope of z over x/y):
    // no shaped segment may ask for more z speed than max_z_velocity (20 mm/s).
    let f = root().join("tests/data/gcode/orcaslicer-2.3.0b2_k1max_klipper.gcode");
    let (text, _) = shape(
        &f,
        &root().join("machine-profiles/creality-k1-max.json"),
        &["-q", "--controller", "fbs"],
    );
    verify(
        &text,
        &root().join("machine-profiles/creality-k1-max.json"),
        &f,
    )
    .success()
    .stdout(predicate::str::contains("axis_feedrate").not())
    .stderr(predicate::str::contains("axis_feedrate").not());
}

/// Machine-coordinate moves of a shaped file's `G1` lines (absolute X/Y/Z, M83 E).
fn g1_words(line: &str) -> Option<Vec<(char, f64)>> {
    let t = line.split(';').next().unwrap().trim();
    if !t.starts_with("G1 ") {
        return None;
    }
    Some(
        t.split_whitespace()
            .skip(1)
            .map(|w| (w.chars().next().unwrap(), w[1..].parse().unwrap()))
            .collect(),
    )
}

#[test]
fn a_travel_that_changes_layer_lifts_first_and_lowers_last() {
    // Klipper caps a move's acceleration at max_z_accel · length / |Δz|: a layer-change
    // travel climbing 0.2 mm over 6 mm would get 15 000 mm/s² instead of the shaped
    // segments' 320 000, and smooth the controllers' command away. The z change is taken
    // out: a z-only move before the x/y motion when it climbs, after it when it descends.
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("layers.gcode");
    let mut g = String::from("G21\nG90\nM83\nG1 Z0.2 F600\nG1 X100 Y100 F12000\n");
    let square = |g: &mut String, z_label: &str| {
        g.push_str(&format!("; layer {z_label}\nG1 F6000\n"));
        for (x, y) in [(130, 100), (130, 130), (100, 130), (100, 100)] {
            g.push_str(&format!("G1 X{x} Y{y} E1.2\n"));
        }
        g.push_str("G1 E-0.8 F2400\n");
    };
    square(&mut g, "1");
    // Climbs while it moves (a layer change), then descends while it moves (the end of a
    // slope lift).
    g.push_str("G1 X106 Y100 Z0.4 F30000\nG1 E0.8 F2400\n");
    square(&mut g, "2");
    g.push_str("G1 Z1.0 F600\nG1 X130 Y110 Z0.6 F30000\nG1 E0.8 F2400\nG1 X100 Y110 E1.2 F6000\n");
    std::fs::write(&f, &g).unwrap();
    let report = dir.path().join("r.json");
    let k1 = root().join("machine-profiles/creality-k1-max.json");
    let (text, _) = shape(&f, &k1, &["-q", "--report", report.to_str().unwrap()]);
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(r["segments"]["lifts"], 2, "{}", r["segments"]);
    assert!(r["segments"]["lift_time_s"].as_f64().unwrap() > 0.02);
    assert!(
        r["firmware"]["shaped_vs_command_pct"]
            .as_f64()
            .unwrap()
            .abs()
            < 1.0,
        "{}",
        r["firmware"]
    );
    // No segment moves x/y and z together.
    let moves: Vec<Vec<(char, f64)>> = text.lines().filter_map(g1_words).collect();
    let has = |m: &[(char, f64)], c: char| m.iter().any(|w| w.0 == c);
    assert!(
        !moves
            .iter()
            .any(|m| has(m, 'Z') && (has(m, 'X') || has(m, 'Y'))),
        "a segment moves x/y and z together"
    );
    // The climb to 0.4 comes while x/y stand at the first layer's end (100, 100), within
    // the command's settling; the descent to 0.6 comes once x/y are at (130, 110).
    let lines: Vec<&str> = text.lines().collect();
    let xy_before = |i: usize| -> (f64, f64) {
        let (mut x, mut y) = (f64::NAN, f64::NAN);
        for l in &lines[..i] {
            for (c, v) in g1_words(l).unwrap_or_default() {
                match c {
                    'X' => x = v,
                    'Y' => y = v,
                    _ => {}
                }
            }
        }
        (x, y)
    };
    let z_only = |z: f64| {
        lines
            .iter()
            .position(|l| g1_words(l).is_some_and(|m| m.first() == Some(&('Z', z))))
    };
    let climb = z_only(0.4).expect("the climb");
    let (x, y) = xy_before(climb);
    assert!(
        (x - 100.0).abs() < 0.1 && (y - 100.0).abs() < 0.1,
        "climb at {x}, {y}"
    );
    let descent = z_only(0.6).expect("the descent");
    let (x, y) = xy_before(descent);
    assert!(
        (x - 130.0).abs() < 0.1 && (y - 110.0).abs() < 0.1,
        "descent at {x}, {y}"
    );
    // At the z limit (20 mm/s), as the firmware runs a z-only move.
    assert!(lines[climb].ends_with(" F1200"), "{}", lines[climb]);
    // The firmware accepts every line.
    verify(&text, &k1, &f).success();
}

#[test]
fn comments_between_motion_lines_do_not_cut_the_segments() {
    // Slicers write `; LINE_WIDTH` and `G1 F…` before every short gap-fill line; each
    // once ended the run of segments, so a stretch of them cost a segment per line where
    // the byte budget is tightest. Now the segments merge across them; the comments come
    // out in order, between segments.
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("notes.gcode");
    let mut g = String::from("G21\nG90\nM83\nG1 X10 Y50 F6000\nG1 X20 Y50 E0.5 F6000\n");
    for k in 0..60 {
        g.push_str(&format!("; LINE_WIDTH: 0.{}\nG1 F6000\n", 400 + k));
        g.push_str(&format!("G1 X{} Y50 E0.05\n", 20 + 2 * (k + 1)));
    }
    g.push_str("G1 E-0.8 F2400\n");
    std::fs::write(&f, &g).unwrap();
    let (text, _) = shape(
        &f,
        &root().join("machine-profiles/creality-k1-max.json"),
        &["-q", "--controller", "fbs"],
    );
    let comments: Vec<&str> = text
        .lines()
        .filter(|l| l.starts_with("; LINE_WIDTH"))
        .collect();
    let want: Vec<String> = (0..60)
        .map(|k| format!("; LINE_WIDTH: 0.{}", 400 + k))
        .collect();
    assert_eq!(comments, want);
    // A straight line at constant speed: far fewer segments than lines (the command
    // rings only where the speed changes).
    let segments = text.lines().filter(|l| l.starts_with("G1 X")).count();
    assert!(segments < 40, "{segments} segments for 61 lines");
}
