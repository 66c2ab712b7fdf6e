//! `track` and `paper` as scripts use them (CONTRACTS §6).

use std::path::Path;

use assert_cmd::Command;
use hfbf_gcode::control::paper::{reference, CaseOptions, PaperCase};
use hfbf_gcode::io::reference_csv;
use predicates::prelude::*;

fn bin() -> Command {
    Command::cargo_bin("hfbf-gcode").unwrap()
}

fn staircase_csv(dir: &Path, both_axes: bool) -> std::path::PathBuf {
    let r = reference(PaperCase::Staircase, CaseOptions::default());
    let y: Vec<f64> = r.iter().map(|v| 5.0 + 0.5 * v).collect();
    let path = dir.join("ref.csv");
    let text = reference_csv(0.001, Some(&r), both_axes.then_some(&y[..]));
    std::fs::write(&path, text).unwrap();
    path
}

fn json(out: &[u8]) -> serde_json::Value {
    serde_json::from_slice(out).unwrap()
}

/// The paper's printer (Section IV), whose staircase these tests track.
fn paper_profile() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("machine-profiles/paper-3d-printer.json")
}

#[test]
fn track_reports_each_axis_per_the_contract() {
    let dir = tempfile::tempdir().unwrap();
    let r = staircase_csv(dir.path(), true);
    let out_csv = dir.path().join("result.csv");
    let out = bin()
        .args(["track", "--controller", "fbs", "--json", "--reference"])
        .arg(&r)
        .arg("--profile")
        .arg(paper_profile())
        .arg("--out")
        .arg(&out_csv)
        .assert()
        .success()
        .get_output()
        .stdout
        .clone();
    let v = json(&out);
    assert_eq!(v["controller"], "fbs");
    let x = v["axes"]["x"]["rms_error_um"].as_f64().unwrap();
    assert!((x - 21.6).abs() < 0.5, "x {x}");
    assert!(v["axes"]["x"]["max_error_um"].as_f64().unwrap() > x);
    assert!(v["axes"]["y"]["rms_error_um"].as_f64().unwrap() > 0.0);
    let text = std::fs::read_to_string(&out_csv).unwrap();
    let header = text.lines().next().unwrap();
    assert_eq!(
        header,
        "t_s,x_ref_mm,x_cmd_mm,x_sim_mm,y_ref_mm,y_cmd_mm,y_sim_mm"
    );
    assert_eq!(
        text.lines().count(),
        1 + reference(PaperCase::Staircase, CaseOptions::default()).len()
    );
}

#[test]
fn hybrid_beats_standard_and_plant_effects_matter() {
    let dir = tempfile::tempdir().unwrap();
    let r = staircase_csv(dir.path(), false);
    let rms = |controller: &str, plant: Option<&Path>| -> f64 {
        let mut cmd = bin();
        cmd.args(["track", "--json", "--controller", controller, "--reference"])
            .arg(&r)
            .arg("--profile")
            .arg(paper_profile());
        if let Some(p) = plant {
            cmd.arg("--plant").arg(p);
        }
        let v = json(&cmd.assert().success().get_output().stdout);
        assert!(v["axes"].get("y").is_none(), "only x was given");
        v["axes"]["x"]["rms_error_um"].as_f64().unwrap()
    };
    let fbs = rms("fbs", None);
    let hybrid = rms("hybrid", None);
    let paper = rms("hybrid-paper", None);
    assert!(
        hybrid < 0.25 * fbs && paper < 0.4 * fbs,
        "{fbs} {paper} {hybrid}"
    );
    // Without effects the plant is the model: standard FBF leaves only the basis error.
    let mut v: serde_json::Value =
        serde_json::from_str(hfbf_gcode::profile::PAPER_PROFILE_JSON).unwrap();
    v["axes"]["x"]["effects"] = serde_json::json!([]);
    let linear = dir.path().join("linear.json");
    std::fs::write(&linear, v.to_string()).unwrap();
    assert!(rms("fbs", Some(&linear)) < 5.0);
    // A coupled plant (x drives y) is simulated with both axes together.
    v["axes"]["y"]["effects"] = serde_json::json!([{ "effect": "axis_coupling", "parameters": { "source_axis": "x", "coefficient": 0.05 } }]);
    let coupled = dir.path().join("coupled.json");
    std::fs::write(&coupled, v.to_string()).unwrap();
    assert!(rms("hybrid", Some(&coupled)) < 5.0);
}

#[test]
fn every_baseline_runs() {
    let dir = tempfile::tempdir().unwrap();
    let r = staircase_csv(dir.path(), false);
    for c in ["none", "zv", "mzv", "zvd", "ei", "2hump_ei", "3hump_ei"] {
        let out = bin()
            .args(["track", "--json", "--controller", c, "--reference"])
            .arg(&r)
            .assert()
            .success();
        let v = json(&out.get_output().stdout);
        assert_eq!(v["controller"], c);
    }
}

#[test]
fn track_input_errors() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.csv");
    std::fs::write(&bad, "t_s,x_mm\n0,0\n0.001,oops\n").unwrap();
    bin()
        .args(["track", "--controller", "fbs", "--reference"])
        .arg(&bad)
        .assert()
        .code(1)
        .stderr(predicate::str::contains(
            "bad.csv:3:2: not a number: 'oops' in column 'x_mm'",
        ));
    bin()
        .args(["track", "--controller", "magic", "--reference"])
        .arg(&bad)
        .assert()
        .code(2)
        .stderr(predicate::str::contains("possible values"));
}

#[test]
fn paper_prints_the_contract_json_and_writes_series_and_plot() {
    let dir = tempfile::tempdir().unwrap();
    let series = dir.path().join("s.csv");
    let svg = dir.path().join("p.svg");
    let out = bin()
        .args(["paper", "spiral", "--json", "--out"])
        .arg(&series)
        .arg("--svg")
        .arg(&svg)
        .assert()
        .success();
    let v = json(&out.get_output().stdout);
    assert_eq!(v["case"], "spiral");
    let (s, h, red) = (
        v["standard_rms_um"].as_f64().unwrap(),
        v["hybrid_rms_um"].as_f64().unwrap(),
        v["reduction_pct"].as_f64().unwrap(),
    );
    assert!((red - 100.0 * (1.0 - h / s)).abs() < 1e-9);
    assert!(v["improved"]["reduction_pct"].as_f64().unwrap() >= 75.0);
    assert!(std::fs::read_to_string(&series)
        .unwrap()
        .starts_with("t_s,ref_mm,standard_cmd_mm"));
    assert!(std::fs::read_to_string(&svg).unwrap().contains("<svg"));
}
