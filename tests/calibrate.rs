//! `calibrate gen` → `simulate` → `calibrate fit` round trips, and the bad inputs a
//! calibration run must refuse.

use std::path::{Path, PathBuf};

use assert_cmd::Command;
use predicates::prelude::*;
use serde_json::Value;

fn bin() -> Command {
    Command::cargo_bin("hfbf-gcode").unwrap()
}

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The K1 Max profile without its effects (the base a user calibrates from).
fn base(dir: &Path) -> (PathBuf, Value) {
    let mut v: Value = serde_json::from_str(
        &std::fs::read_to_string(root().join("machine-profiles/creality-k1-max.json")).unwrap(),
    )
    .unwrap();
    for a in ["x", "y"] {
        v["axes"][a]["effects"] = serde_json::json!([]);
    }
    let p = dir.join("base.json");
    std::fs::write(&p, v.to_string()).unwrap();
    (p, v)
}

/// A plant: the base with these modes and Coulomb friction (mN) per axis.
fn plant(dir: &Path, base: &Value, modes: [(f64, f64, f64); 2]) -> PathBuf {
    let mut v = base.clone();
    for (i, a) in ["x", "y"].iter().enumerate() {
        let (f, z, friction) = modes[i];
        let m = v["axes"][a]["model"]["mass_kg"].as_f64().unwrap();
        let w = std::f64::consts::TAU * f;
        v["axes"][a]["model"]["stiffness_kg_s2"] = (m * w * w).into();
        v["axes"][a]["model"]["damping_kg_s"] = (2.0 * z * m * w).into();
        if friction > 0.0 {
            v["axes"][a]["effects"] = serde_json::json!([
                { "effect": "coulomb_friction", "parameters": { "force": friction } }
            ]);
        }
    }
    let p = dir.join("plant.json");
    std::fs::write(&p, v.to_string()).unwrap();
    p
}

struct Case {
    modes: [(f64, f64, f64); 2],
    rate_hz: f64,
    noise_mm_s2: f64,
    axis: &'static str,
}

/// Runs the round trip and returns the fit report.
fn round_trip(c: &Case) -> Value {
    let dir = tempfile::tempdir().unwrap();
    let (base_path, base_v) = base(dir.path());
    let plant_path = plant(dir.path(), &base_v, c.modes);
    let gcode = dir.path().join("calib.gcode");
    bin()
        .args([
            "calibrate",
            "gen",
            "--hz-per-sec",
            "2",
            "--axis",
            c.axis,
            "--profile",
        ])
        .arg(&base_path)
        .arg("-o")
        .arg(&gcode)
        .assert()
        .success();
    let rec = dir.path().join("r.csv");
    bin()
        .arg("simulate")
        .arg(&gcode)
        .arg("--out")
        .arg(&rec)
        .arg("--profile")
        .arg(&base_path)
        .arg("--plant")
        .arg(&plant_path)
        .args([
            "--channels",
            "acc",
            "--t0",
            "700",
            "--bias-x",
            "35",
            "--bias-y",
            "-20",
        ])
        .args(["--sample-rate", &c.rate_hz.to_string()])
        .args([
            "--acceleration-noise",
            &c.noise_mm_s2.to_string(),
            "--seed",
            "7",
        ])
        .assert()
        .success();
    let fitted = dir.path().join("fitted.json");
    let report = dir.path().join("fit.json");
    bin()
        .args(["calibrate", "fit", "-q", "--recording"])
        .arg(&rec)
        .arg("--profile")
        .arg(&base_path)
        .arg("-o")
        .arg(&fitted)
        .arg(format!("--json={}", report.display()))
        .assert()
        .success();
    // The fitted profile plugs straight into the planner and the main job.
    bin()
        .arg("plan")
        .arg(root().join("gcode-samples/vase-spiral.gcode"))
        .arg("--profile")
        .arg(&fitted)
        .arg("-q")
        .assert()
        .success();
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    let f: Value = serde_json::from_str(&std::fs::read_to_string(&fitted).unwrap()).unwrap();
    assert!(f["calibration"].is_object());
    // The firmware shaper it would configure, per identified axis: Klipper's pick (the
    // fit report's) when there is one, at a frequency near the fitted one.
    for (axis, a) in r["axes"].as_object().unwrap() {
        let s = &f["firmware"]["input_shaper"][axis];
        let kind = s["type"].as_str().unwrap();
        assert!(
            ["zv", "mzv", "ei", "2hump_ei", "3hump_ei"].contains(&kind),
            "{axis}: {s}"
        );
        let fs = s["frequency_hz"].as_f64().unwrap();
        let fa = a["frequency_hz"].as_f64().unwrap();
        assert!(
            fs > 0.5 * fa && fs < 2.0 * fa,
            "{axis}: shaper {fs} Hz, mode {fa} Hz"
        );
        if let Some(pick) = a["klipper_shaper"]["recommended"].as_object() {
            assert_eq!(pick["shaper"].as_str(), Some(kind), "{axis}");
        }
        assert_eq!(s["damping_ratio"].as_f64(), Some(0.1));
    }
    r
}

fn check(r: &Value, axis: &str, f_n: f64, zeta: f64, zeta_tol: f64) {
    let a = &r["axes"][axis];
    let f = a["frequency_hz"].as_f64().unwrap();
    let z = a["damping_ratio"].as_f64().unwrap();
    assert!((f / f_n - 1.0).abs() <= 0.01, "{axis}: f {f} vs {f_n}");
    assert!(
        (z / zeta - 1.0).abs() <= zeta_tol,
        "{axis}: ζ {z} vs {zeta}"
    );
    assert!(a["frequency_se_hz"].as_f64().unwrap() > 0.0);
    assert!(a["variance_accounted_pct"].as_f64().unwrap() > 95.0);
    assert!(a["klipper_psd_peak_hz"].as_f64().is_some());
}

#[test]
fn both_axes_at_1_khz() {
    // Noise 60 mm/s²: about 2 % of the recording's acceleration RMS.
    let r = round_trip(&Case {
        modes: [(35.0, 0.08, 0.0), (80.0, 0.04, 0.0)],
        rate_hz: 1000.0,
        noise_mm_s2: 60.0,
        axis: "both",
    });
    check(&r, "x", 35.0, 0.08, 0.10);
    check(&r, "y", 80.0, 0.04, 0.10);
}

#[test]
fn one_axis_at_3_2_khz_light_damping() {
    let r = round_trip(&Case {
        modes: [(62.0, 0.03, 0.0), (40.0, 0.1, 0.0)],
        rate_hz: 3200.0,
        noise_mm_s2: 90.0,
        axis: "x",
    });
    check(&r, "x", 62.0, 0.03, 0.10);
    // y only moved to park: left out, with the reason.
    assert!(r["axes"]["y"].is_null());
    assert!(r["skipped"][0].as_str().unwrap().contains("axis y"));
}

#[test]
fn with_coulomb_friction() {
    // 150 and 100 mN of friction: a fit that reads the friction's energy loss as damping
    // would over-estimate ζ; friction is part of the model (stick and slip at reversals).
    let r = round_trip(&Case {
        modes: [(35.0, 0.08, 150.0), (90.0, 0.15, 100.0)],
        rate_hz: 1000.0,
        noise_mm_s2: 60.0,
        axis: "both",
    });
    check(&r, "x", 35.0, 0.08, 0.10);
    check(&r, "y", 90.0, 0.15, 0.10);
    let fx = r["axes"]["x"]["friction_mn"].as_f64().unwrap();
    assert!((fx / 150.0 - 1.0).abs() < 0.15, "friction {fx} mN");
}

#[test]
fn bad_inputs_are_refused_and_nothing_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let (base_path, _) = base(dir.path());
    // gen: a profile without a travel range.
    bin()
        .args(["calibrate", "gen", "--profile"])
        .arg(root().join("machine-profiles/paper-3d-printer.json"))
        .arg("-o")
        .arg(dir.path().join("c.gcode"))
        .assert()
        .code(1)
        .stderr(predicate::str::contains("axes.x.limits.position_min_mm"));
    assert!(!dir.path().join("c.gcode").exists());
    let fit = |csv: &str, extra: &[&str]| {
        let rec = dir.path().join("r.csv");
        std::fs::write(&rec, csv).unwrap();
        let out = dir.path().join("fitted.json");
        let a = bin()
            .args(["calibrate", "fit", "--recording"])
            .arg(&rec)
            .arg("--profile")
            .arg(&base_path)
            .arg("-o")
            .arg(&out)
            .args(extra)
            .assert()
            .code(1);
        assert!(!out.exists());
        a
    };
    // No motion.
    let mut still = String::from("t,cmd_x,acc_x\n");
    for k in 0..3000 {
        still.push_str(&format!(
            "{},{},{}\n",
            k as f64 * 1e-3,
            150.0,
            (k % 7) as f64
        ));
    }
    fit(&still, &[]).stderr(predicate::str::contains("does not move"));
    // The wrong axis: x moved, y asked for.
    let mut xonly = String::from("t,cmd_x,cmd_y,acc_x,acc_y\n");
    for k in 0..3000 {
        let t = k as f64 * 1e-3;
        let x = (std::f64::consts::TAU * 20.0 * t).sin();
        xonly.push_str(&format!("{t},{x},150,{},0\n", -x * 15791.0));
    }
    fit(&xonly, &["--axis", "y"]).stderr(predicate::str::contains("cmd_y does not move"));
    // A clipped sensor.
    let mut clipped = String::from("t,cmd_x,acc_x\n");
    for k in 0..3000 {
        let t = k as f64 * 1e-3;
        let x = (std::f64::consts::TAU * 20.0 * t).sin();
        clipped.push_str(&format!(
            "{t},{x},{}\n",
            (-x * 15791.0).clamp(-8000.0, 8000.0)
        ));
    }
    fit(&clipped, &[]).stderr(predicate::str::contains("clipped"));
    // Shorter than a second.
    let mut short = String::from("t,cmd_x,acc_x\n");
    for k in 0..500 {
        short.push_str(&format!("{},{},0\n", k as f64 * 1e-3, k as f64 * 1e-3));
    }
    fit(&short, &[]).stderr(predicate::str::contains("at least a second"));
}

fn fit_klipper(path: &Path, extra: &[&str]) -> Value {
    let dir = path.parent().unwrap();
    let (base_path, _) = base(dir);
    let report = dir.join("k.json");
    bin()
        .args(["calibrate", "fit", "-q", "--recording"])
        .arg(path)
        .arg("--profile")
        .arg(&base_path)
        .arg("-o")
        .arg(dir.join("fitted.json"))
        .arg(format!("--json={}", report.display()))
        .args(extra)
        .assert()
        .success();
    serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap()
}

#[test]
fn klipper_raw_files_of_test_resonances() {
    use hfbf_gcode::calib::data::KlipperTest;
    use hfbf_gcode::calib::synth::klipper_raw_text;
    let dir = tempfile::tempdir().unwrap();
    // The default test (5–135 Hz, 1 Hz/s, sweeping), a LIS2DW at 1.6 kHz, x axis named in
    // the file name.
    let p = dir.path().join("raw_data_x_20261216_120000.csv");
    std::fs::write(
        &p,
        klipper_raw_text(0, (48.0, 0.07, 80.0), &KlipperTest::default(), 1600.0, 3),
    )
    .unwrap();
    let r = fit_klipper(&p, &[]);
    let a = &r["axes"]["x"];
    let (f, z) = (
        a["frequency_hz"].as_f64().unwrap(),
        a["damping_ratio"].as_f64().unwrap(),
    );
    assert!(
        (f / 48.0 - 1.0).abs() <= 0.01 && (z / 0.07 - 1.0).abs() <= 0.10,
        "{f} {z}"
    );
    let k = a["klipper_psd_peak_hz"].as_f64().unwrap();
    assert!(
        (f - 48.0).abs() < (k - 48.0).abs(),
        "ours {f}, Klipper's {k}"
    );
    // Gravity found along the sensor's −y … rotated: |g| and the axis direction.
    let o = &a["orientation"];
    assert!((o["gravity_mm_s2"].as_f64().unwrap() - 9806.65).abs() < 50.0);
    // A faster sweep on y at 3.2 kHz (an ADXL345), --axis given, options matching the test.
    let p = dir.path().join("adxl345-y.csv");
    let t = KlipperTest {
        hz_per_s: 2.0,
        freq_end_hz: 120.0,
        ..KlipperTest::default()
    };
    std::fs::write(&p, klipper_raw_text(1, (31.0, 0.12, 0.0), &t, 3200.0, 5)).unwrap();
    let r = fit_klipper(
        &p,
        &[
            "--axis",
            "y",
            "--klipper-hz-per-sec",
            "2",
            "--klipper-freq-end",
            "120",
        ],
    );
    let a = &r["axes"]["y"];
    let (f, z) = (
        a["frequency_hz"].as_f64().unwrap(),
        a["damping_ratio"].as_f64().unwrap(),
    );
    assert!(
        (f / 31.0 - 1.0).abs() <= 0.01 && (z / 0.12 - 1.0).abs() <= 0.10,
        "{f} {z}"
    );
    let rate = a["clock"]["sample_rate_hz"].as_f64().unwrap();
    assert!((rate - 3200.0).abs() < 1.0, "{rate}");
}

#[test]
fn klipper_files_across_the_band_beat_klippers_psd_peak() {
    use hfbf_gcode::calib::data::KlipperTest;
    use hfbf_gcode::calib::synth::klipper_raw_text;
    let dir = tempfile::tempdir().unwrap();
    let test = KlipperTest {
        hz_per_s: 2.0,
        ..KlipperTest::default()
    };
    // (axis, f_n, ζ, friction mN): low, high and heavily damped modes; at 110 Hz the
    // first offset landed in a neighbouring valley of the offset's periodic objective.
    for (i, &(axis, f_n, zeta, friction)) in [
        (0, 25.0, 0.05, 0.0),
        (1, 85.0, 0.12, 0.0),
        (0, 130.0, 0.05, 40.0),
        (1, 20.0, 0.1, 100.0),
        (1, 110.0, 0.06, 60.0),
    ]
    .iter()
    .enumerate()
    {
        let name = ["x", "y"][axis];
        let p = dir.path().join(format!("raw_data_{name}_{i}.csv"));
        std::fs::write(
            &p,
            klipper_raw_text(axis, (f_n, zeta, friction), &test, 3200.0, 11 + i as u64),
        )
        .unwrap();
        let r = fit_klipper(&p, &["--klipper-hz-per-sec", "2"]);
        let a = &r["axes"][name];
        let (f, z) = (
            a["frequency_hz"].as_f64().unwrap(),
            a["damping_ratio"].as_f64().unwrap(),
        );
        assert!((f / f_n - 1.0).abs() <= 0.01, "{name} {f_n} Hz: {f}");
        assert!(
            (z / zeta - 1.0).abs() <= 0.10,
            "{name} {f_n} Hz: ζ {z} vs {zeta}"
        );
        let k = a["klipper_psd_peak_hz"].as_f64().unwrap();
        assert!(
            (f - f_n).abs() <= (k - f_n).abs() + 0.01,
            "{f_n} Hz: ours {f}, Klipper's {k}"
        );
    }
}

/// A §4 recording's `t`, `acc_x`, `acc_y` columns.
fn read_acc(path: &Path) -> (Vec<f64>, Vec<[f64; 2]>) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines().filter(|l| !l.starts_with('#'));
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |n: &str| head.iter().position(|h| *h == n).unwrap();
    let (it, ix, iy) = (col("t"), col("acc_x"), col("acc_y"));
    let mut t = Vec::new();
    let mut a = Vec::new();
    for l in lines {
        let c: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
        t.push(c[it]);
        a.push([c[ix], c[iy]]);
    }
    (t, a)
}

/// A Klipper log of a print (`ACCELEROMETER_MEASURE` while printing): the printed G-code's
/// motion through a plant (sensor noise 50 mm/s²), read by a rotated sensor on its side
/// with gravity, counts, jitter, on a host clock 700 s in, the print starting 2.3 s after
/// the log. The simulation's own §4 recording stays beside it as `print.csv`.
/// Returns the log and the host time of the print's start.
fn print_log(dir: &Path, gcode: &Path, base_path: &Path, plant_path: &Path) -> (PathBuf, f64) {
    let rec = dir.join("print.csv");
    bin()
        .arg("simulate")
        .arg(gcode)
        .arg("--out")
        .arg(&rec)
        .arg("--profile")
        .arg(base_path)
        .arg("--plant")
        .arg(plant_path)
        .args([
            "--channels",
            "acc",
            "--sample-rate",
            "3200",
            "--acceleration-noise",
            "0",
        ])
        .assert()
        .success();
    let (t, mut acc) = read_acc(&rec);
    let ts = (t[t.len() - 1] - t[0]) / (t.len() - 1) as f64;
    // The log starts 2.3 s before the print and ends 1 s after it.
    let pad = (2.3 / ts) as usize;
    let mut xy = vec![[0.0; 2]; pad];
    xy.append(&mut acc);
    xy.extend(std::iter::repeat_n([0.0; 2], (1.0 / ts) as usize));
    // The simulation's sensor noise (50 mm/s²) is the log's: no more is added.
    let path = dir.join("adxl345-print.csv");
    std::fs::write(
        &path,
        hfbf_gcode::calib::synth::sensor_text(700.0, ts, &xy, 0.0, 3),
    )
    .unwrap();
    (path, 700.0 + pad as f64 * ts)
}

#[test]
fn klipper_log_of_a_print_with_its_gcode() {
    let dir = tempfile::tempdir().unwrap();
    let (base_path, base_v) = base(dir.path());
    let plant_path = plant(dir.path(), &base_v, [(45.0, 0.06, 0.0), (70.0, 0.05, 0.0)]);
    let gcode = root().join("gcode-samples/vase-spiral.gcode");
    let (log, start_s) = print_log(dir.path(), &gcode, &base_path, &plant_path);
    let report = dir.path().join("fit.json");
    bin()
        .args(["calibrate", "fit", "-q", "--recording"])
        .arg(&log)
        .arg("--gcode")
        .arg(&gcode)
        .arg("--profile")
        .arg(&base_path)
        .arg("-o")
        .arg(dir.path().join("fitted.json"))
        .arg(format!("--json={}", report.display()))
        .assert()
        .success();
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    // The sensor: rotated 35° about the vertical, on its side (synth::sensor_text).
    let (c, s) = (35f64.to_radians().cos(), 35f64.to_radians().sin());
    let truth = [[c, 0.0, s], [-s, 0.0, c]];
    for (i, (a, f_n, zeta)) in [("x", 45.0, 0.06), ("y", 70.0, 0.05)]
        .into_iter()
        .enumerate()
    {
        let x = &r["axes"][a];
        let dir: Vec<f64> = (0..3)
            .map(|k| x["orientation"]["axis_dir"][k].as_f64().unwrap())
            .collect();
        let cos: f64 = (0..3).map(|k| dir[k] * truth[i][k]).sum();
        assert!(cos > 1f64.to_radians().cos(), "{a}: axis {dir:?}");
        let f = x["frequency_hz"].as_f64().unwrap();
        let z = x["damping_ratio"].as_f64().unwrap();
        assert!((f / f_n - 1.0).abs() <= 0.01, "{a}: f {f} vs {f_n}");
        assert!((z / zeta - 1.0).abs() <= 0.10, "{a}: ζ {z} vs {zeta}");
    }
    // The command starts 2.3 s into the log, on the host clock 700 s in.
    let offset = r["axes"]["x"]["clock"]["offset_s"].as_f64().unwrap();
    assert!(
        (offset - start_s).abs() < 5e-5,
        "offset {offset} vs {start_s}"
    );
}

#[test]
fn main_job_trains_on_a_klipper_log_of_a_print() {
    let dir = tempfile::tempdir().unwrap();
    let (base_path, base_v) = base(dir.path());
    let plant_path = plant(dir.path(), &base_v, [(45.0, 0.06, 0.0), (70.0, 0.05, 0.0)]);
    let gcode = root().join("gcode-samples/vase-spiral.gcode");
    let (log, _) = print_log(dir.path(), &gcode, &base_path, &plant_path);
    // The same run as a §4 recording (print_log's own simulation, on the command's clock).
    let native = dir.path().join("print.csv");
    let shape = |recording: &Path, extra: &[&str]| -> (Value, String) {
        let report = dir.path().join("r.json");
        let out = bin()
            .arg(&gcode)
            .arg("-o")
            .arg(dir.path().join("shaped.gcode"))
            .arg("--profile")
            .arg(&base_path)
            .arg("--plant")
            .arg(&plant_path)
            .arg("--recording")
            .arg(recording)
            .args(extra)
            .arg("--report")
            .arg(&report)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let r = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
        (r, String::from_utf8_lossy(&out.stderr).into_owned())
    };
    let (from_log, err_log) = shape(&log, &[]);
    let (from_native, _) = shape(&native, &[]);
    assert!(
        !err_log.contains("not be trusted") && !err_log.contains("not trained"),
        "{err_log}"
    );
    for a in ["x", "y"] {
        let rms = |r: &Value, k: &str| r[k]["axes"][a]["rms_error_um"].as_f64().unwrap();
        let (log_um, native_um, original_um) = (
            rms(&from_log, "shaped"),
            rms(&from_native, "shaped"),
            rms(&from_log, "original"),
        );
        eprintln!("{a}: original {original_um:.2} µm, trained on the §4 recording {native_um:.2}, on the Klipper log {log_um:.2}");
        // The log trains the controller as well as the same run's §4 recording does
        // (same motion, same noise; the log adds counts, jitter, rotation, clock offset).
        // Whether that training helps is the hybrid's business, not the reader's: on
        // this run (accelerations only) it does on x and not on y.
        assert!(
            (log_um - native_um).abs() < 0.05 * native_um + 0.1,
            "{a}: {log_um} vs {native_um}"
        );
    }
    // Without the printed G-code, a Klipper log of another file is refused as unrelated.
    let other = root().join("gcode-samples/cube.gcode");
    bin()
        .arg(&other)
        .arg("-o")
        .arg(dir.path().join("s2.gcode"))
        .arg("--profile")
        .arg(&base_path)
        .arg("--recording")
        .arg(&log)
        .assert()
        .failure()
        .stderr(
            predicate::str::contains("do not correlate")
                .or(predicate::str::contains("not determine")),
        );
}
