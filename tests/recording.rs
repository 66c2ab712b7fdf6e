//! Training the hybrid controller from a recording (`--recording`, CONTRACTS §4), with
//! recordings made by the simulator (`simulate`): a model that knows none of the printer's
//! nonlinear physics learns it from a run of another part, then shapes on its own
//! predictions; accelerometer-only data cannot show static errors, and the tool says so.

use std::path::{Path, PathBuf};

use assert_cmd::Command;
use predicates::prelude::*;

fn bin() -> Command {
    Command::cargo_bin("hfbf-gcode").unwrap()
}

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The paper's printer without its effects: the controller's model knows only G_pb.
fn linear_profile(dir: &Path) -> PathBuf {
    let text =
        std::fs::read_to_string(root().join("machine-profiles/paper-3d-printer.json")).unwrap();
    let mut p: serde_json::Value = serde_json::from_str(&text).unwrap();
    for a in ["x", "y"] {
        p["axes"][a]["effects"] = serde_json::json!([]);
    }
    p["name"] = serde_json::json!("paper-linear");
    let path = dir.join("linear.json");
    std::fs::write(&path, p.to_string()).unwrap();
    path
}

fn printing_rms(report: &Path) -> (f64, f64) {
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(report).unwrap()).unwrap();
    (
        r["original"]["printing"]["rms_error_um"].as_f64().unwrap(),
        r["shaped"]["printing"]["rms_error_um"].as_f64().unwrap(),
    )
}

#[test]
fn a_model_trained_on_another_parts_recording_shapes_this_one() {
    let dir = tempfile::tempdir().unwrap();
    let linear = linear_profile(dir.path());
    let truth = root().join("machine-profiles/paper-3d-printer.json");
    let rec = dir.path().join("vase.csv");
    bin()
        .arg("simulate")
        .arg(root().join("gcode-samples/vase-spiral.gcode"))
        .arg("--profile")
        .arg(root().join("machine-profiles/paper-3d-printer.json"))
        .arg("--out")
        .arg(&rec)
        .args(["--channels", "pos"])
        .assert()
        .success();
    let text = std::fs::read_to_string(&rec).unwrap();
    assert!(text.starts_with("# simulated by hfbf-gcode"));
    assert_eq!(text.lines().nth(1), Some("t,cmd_x,cmd_y,pos_x,pos_y"));
    let part = root().join("gcode-samples/benchy-layers.gcode");
    let run = |extra: &[&str], report: &Path| {
        bin()
            .arg(&part)
            .arg("-o")
            .arg(dir.path().join("s.gcode"))
            .arg("--profile")
            .arg(&linear)
            .arg("--plant")
            .arg(&truth)
            .arg("--report")
            .arg(report)
            .arg("-q")
            .args(extra)
            .assert()
            .success();
    };
    let fbs = dir.path().join("fbs.json");
    run(&["--controller", "fbs"], &fbs);
    let trained = dir.path().join("trained.json");
    run(&["--recording", rec.to_str().unwrap()], &trained);
    let (none, fbs_rms) = printing_rms(&fbs);
    let (_, hybrid_rms) = printing_rms(&trained);
    assert!(
        hybrid_rms < 0.3 * fbs_rms,
        "fbs {fbs_rms} µm, trained hybrid {hybrid_rms} µm (unshaped {none})"
    );
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&trained).unwrap()).unwrap();
    assert_eq!(
        r["segments"]["training"]["channel"],
        serde_json::json!(["pos", "pos"])
    );
}

#[test]
fn accelerometer_only_training_says_what_it_cannot_see() {
    let dir = tempfile::tempdir().unwrap();
    let linear = linear_profile(dir.path());
    let rec = dir.path().join("acc.csv");
    bin()
        .arg("simulate")
        .arg(root().join("gcode-samples/vase-spiral.gcode"))
        .arg("--profile")
        .arg(root().join("machine-profiles/paper-3d-printer.json"))
        .arg("--out")
        .arg(&rec)
        .args(["--channels", "acc"])
        .assert()
        .success();
    bin()
        .arg(root().join("gcode-samples/vase-spiral.gcode"))
        .arg("-o")
        .arg(dir.path().join("s.gcode"))
        .arg("--profile")
        .arg(&linear)
        .arg("--recording")
        .arg(&rec)
        .assert()
        .success()
        .stderr(
            predicate::str::contains("accelerations only")
                .and(predicate::str::contains("not observable")),
        );
}

#[test]
fn a_bad_recording_is_an_error_at_its_line_and_column_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("bad.csv");
    std::fs::write(&rec, "# x\nt,cmd_x,pos_x\n0,0,0\n0.001,0,zero\n").unwrap();
    let out = dir.path().join("s.gcode");
    bin()
        .arg(root().join("gcode-samples/vase-spiral.gcode"))
        .arg("-o")
        .arg(&out)
        .arg("--recording")
        .arg(&rec)
        .assert()
        .code(1)
        .stderr(predicate::str::contains(
            "bad.csv:4:3: not a number: 'zero' in column 'pos_x'",
        ));
    assert!(!out.exists());
    bin()
        .arg(root().join("gcode-samples/vase-spiral.gcode"))
        .arg("-o")
        .arg(&out)
        .args(["--controller", "fbs", "--recording"])
        .arg(&rec)
        .assert()
        .code(1)
        .stderr(predicate::str::contains("does not learn"));
}
