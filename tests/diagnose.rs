//! `diagnose` on concealed effects: recordings of ordinary print paths (the bundled real
//! G-code files, planned with real printer profiles) run through a plant that has one more
//! effect than the profile, its contribution below the sensor noise; the diagnosis must
//! name it first, fit its main parameter within 20 % (a frequency within 5 %), and lower
//! the held-out residual. Recordings with nothing missing must give no finding.

use std::path::{Path, PathBuf};

use assert_cmd::Command;
use hfbf_gcode::diag::{self, synth, Channel, DiagData, Diagnosis, Recorded};
use hfbf_gcode::profile::{Effect, Profile};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn profile(name: &str) -> Profile {
    Profile::from_file(&root().join("machine-profiles").join(name)).expect("bundled profile")
}

/// Measured position and acceleration (mean of the left and right limits) per axis.
fn run(plant: &Profile, rate_hz: f64, cmd: &[Vec<f64>; 2]) -> ([Vec<f64>; 2], [Vec<f64>; 2]) {
    synth::run(plant, rate_hz, cmd).expect("simulates")
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

/// A recording test case.
struct Case {
    gcode: &'static str,
    profile: &'static str,
    rate_hz: f64,
    skip_s: f64,
    seconds: f64,
    t0_s: f64,
    channel: Channel,
    /// Extra effects of the plant (axis, effect).
    hidden: Vec<(usize, Effect)>,
    /// Contribution RMS of the hidden effects / noise RMS; without hidden effects, the
    /// noise as a fraction of the channel's RMS.
    ratio: f64,
    bias: [f64; 2],
    seed: u64,
}

impl Case {
    fn new(gcode: &'static str, hidden: Vec<(usize, Effect)>) -> Case {
        Case {
            gcode,
            profile: "prusa-mk3s.json",
            rate_hz: 1000.0,
            skip_s: 0.0,
            seconds: 60.0,
            t0_s: 0.0,
            channel: Channel::Acc,
            hidden,
            ratio: 0.6,
            bias: [35.0, -20.0],
            seed: 1,
        }
    }

    /// The profile, the recording, and each axis' noise RMS.
    fn make(&self) -> (Profile, DiagData, [f64; 2]) {
        let base = profile(self.profile);
        let gcode = std::fs::read(root().join("gcode-samples").join(self.gcode)).expect("sample");
        let c = synth::Concealed {
            rate_hz: self.rate_hz,
            skip_s: self.skip_s,
            seconds: self.seconds,
            t0_s: self.t0_s,
            channel: self.channel,
            hidden: self.hidden.clone(),
            ratio: self.ratio,
            bias: self.bias,
            seed: self.seed,
        };
        let (mut data, noise) = synth::recording(&gcode, &base, &c).expect("synthesises");
        data.file = format!("{} (simulated)", self.gcode);
        (base, data, noise)
    }
}

fn param(d: &serde_json::Value, key: &str) -> f64 {
    d[key]
        .as_f64()
        .unwrap_or_else(|| panic!("parameter {key} in {d}"))
}

/// Asserts that axis `a`'s first finding is `effect` with `key` within `tol` of `want`
/// (relative), that it lowers the held-out residual, and that the other axis has none.
fn check_first(d: &Diagnosis, a: &str, effect: &str, key: &str, want: f64, tol: f64) {
    let ax = d.axes.iter().find(|x| x.axis == a).expect("axis diagnosed");
    let names: Vec<String> = ax
        .findings
        .iter()
        .map(|f| format!("{} {}", f.effect, f.parameters))
        .collect();
    let first = ax.findings.first().unwrap_or_else(|| {
        panic!(
            "axis {a}: no finding (wanted {effect}); rejected: {:?}",
            ax.rejected
        )
    });
    assert_eq!(first.effect, effect, "axis {a}: findings {names:?}");
    let got = param(&first.parameters, key);
    assert!(
        ((got - want) / want).abs() <= tol,
        "axis {a}: {effect}.{key} = {got}, want {want} ± {:.0} %",
        100.0 * tol
    );
    assert!(
        first.validation_rms_after < first.validation_rms_before,
        "held-out RMS {} → {}",
        first.validation_rms_before,
        first.validation_rms_after
    );
    for other in d.axes.iter().filter(|x| x.axis != a) {
        assert!(
            other.findings.is_empty(),
            "axis {}: unexpected findings {:?}",
            other.axis,
            other.findings.iter().map(|f| f.effect).collect::<Vec<_>>()
        );
    }
}

fn concealed(case: Case, a: &str, effect: &str, key: &str, want: f64, tol: f64) -> Diagnosis {
    let (p, data, noise) = case.make();
    let d = diag::diagnose(&data, &p).expect("diagnoses");
    let ax = d.axes.iter().find(|x| x.axis == a).unwrap();
    // The test is only meaningful if the effect is concealed: it must not stand out of
    // the noise, and the data-only noise estimate must see that noise.
    assert!(
        (ax.noise_rms / noise[0] - 1.0).abs() < 0.05,
        "noise floor {} vs {}",
        ax.noise_rms,
        noise[0]
    );
    check_first(&d, a, effect, key, want, tol);
    let f = &ax.findings[0];
    assert!(
        f.contribution_rms < noise[0],
        "not concealed: {} ≥ {}",
        f.contribution_rms,
        noise[0]
    );
    d
}

#[test]
fn concealed_coulomb_friction_is_found() {
    let c = Case::new(
        "cube.gcode",
        vec![(0, Effect::CoulombFriction { force: 60.0 })],
    );
    concealed(c, "x", "coulomb_friction", "force", 60.0, 0.2);
}

#[test]
fn concealed_coulomb_friction_is_found_in_a_position_channel() {
    let mut c = Case::new(
        "benchy-layers.gcode",
        vec![(1, Effect::CoulombFriction { force: 40.0 })],
    );
    c.channel = Channel::Pos;
    c.ratio = 0.5;
    c.seed = 2;
    concealed(c, "y", "coulomb_friction", "force", 40.0, 0.2);
}

#[test]
fn concealed_quadratic_drag_is_found() {
    let mut c = Case::new(
        "vase-spiral.gcode",
        vec![(0, Effect::QuadraticDrag { coefficient: 0.003 })],
    );
    c.ratio = 0.7;
    c.seed = 3;
    concealed(c, "x", "quadratic_drag", "coefficient", 0.003, 0.2);
}

#[test]
fn concealed_cable_stiffness_is_found() {
    let mut c = Case::new(
        "cube.gcode",
        vec![(1, Effect::CableStiffness { coefficient: 0.004 })],
    );
    c.skip_s = 20.0;
    c.seed = 4;
    concealed(c, "y", "cable_stiffness", "coefficient", 0.004, 0.2);
}

#[test]
fn concealed_backlash_is_found() {
    let mut c = Case::new(
        "benchy-layers.gcode",
        vec![(0, Effect::Backlash { width: 0.015 })],
    );
    c.ratio = 0.5;
    c.seed = 5;
    concealed(c, "x", "backlash", "width", 0.015, 0.2);
}

#[test]
fn concealed_second_mode_is_found() {
    let c = Case::new(
        "cube.gcode",
        vec![(
            0,
            Effect::SecondMode {
                frequency_hz: 140.0,
                damping_ratio: 0.05,
                mass_ratio: 0.05,
            },
        )],
    );
    concealed(c, "x", "second_mode", "frequency_hz", 140.0, 0.05);
}

#[test]
fn concealed_stiffness_variation_is_found() {
    let mut c = Case::new(
        "vase-spiral.gcode",
        vec![(1, Effect::StiffnessVariation { slope: 0.0008 })],
    );
    c.ratio = 0.8;
    c.seed = 6;
    concealed(c, "y", "stiffness_variation", "slope", 0.0008, 0.2);
}

#[test]
fn concealed_time_delay_is_found() {
    let mut c = Case::new(
        "cube.gcode",
        vec![(0, Effect::TimeDelay { seconds: 0.0015 })],
    );
    c.ratio = 0.5;
    c.seed = 7;
    concealed(c, "x", "time_delay", "seconds", 0.0015, 0.2);
}

#[test]
fn concealed_axis_coupling_is_found() {
    let mut c = Case::new(
        "benchy-layers.gcode",
        vec![(
            0,
            Effect::AxisCoupling {
                source_axis: 1,
                coefficient: 0.02,
            },
        )],
    );
    c.seed = 8;
    concealed(c, "x", "axis_coupling", "coefficient", 0.02, 0.2);
}

#[test]
fn no_missing_effect_gives_no_finding() {
    for (ratio, channel, gcode, seed) in [
        (0.02, Channel::Acc, "cube.gcode", 11),
        (0.05, Channel::Acc, "benchy-layers.gcode", 12),
        (0.02, Channel::Pos, "vase-spiral.gcode", 13),
        (0.05, Channel::Pos, "cube.gcode", 14),
    ] {
        let mut c = Case::new(gcode, vec![]);
        c.ratio = ratio;
        c.channel = channel;
        c.seed = seed;
        let (p, data, _) = c.make();
        let d = diag::diagnose(&data, &p).expect("diagnoses");
        for ax in &d.axes {
            assert!(
                ax.findings.is_empty(),
                "{gcode} noise {ratio} {:?}: axis {} found {:?}",
                channel,
                ax.axis,
                ax.findings
                    .iter()
                    .map(|f| format!("{} {}", f.effect, f.parameters))
                    .collect::<Vec<_>>()
            );
            assert!(
                ax.mismatch_windows.len() <= 1,
                "windows in noise: {:?}",
                ax.mismatch_windows
            );
        }
    }
}

#[test]
fn two_effects_on_two_axes_are_both_found() {
    let mut c = Case::new(
        "cube.gcode",
        vec![
            (0, Effect::CoulombFriction { force: 50.0 }),
            (
                1,
                Effect::SecondMode {
                    frequency_hz: 95.0,
                    damping_ratio: 0.04,
                    mass_ratio: 0.05,
                },
            ),
        ],
    );
    c.seed = 21;
    let (p, data, _) = c.make();
    let d = diag::diagnose(&data, &p).expect("diagnoses");
    let x = &d.axes[0];
    let y = &d.axes[1];
    assert_eq!(
        x.findings.first().map(|f| f.effect),
        Some("coulomb_friction"),
        "{:?}",
        x.findings
    );
    assert_eq!(
        y.findings.first().map(|f| f.effect),
        Some("second_mode"),
        "{:?}",
        y.findings
    );
    let f = param(&y.findings[0].parameters, "frequency_hz");
    assert!((f / 95.0 - 1.0).abs() < 0.05, "{f} Hz");
    let force = param(&x.findings[0].parameters, "force");
    assert!((force / 50.0 - 1.0).abs() < 0.2, "{force} mN");
}

/// Writes `data` as a CONTRACTS §4 recording.
fn write_recording(path: &Path, data: &DiagData) {
    let mut s = String::from("# test recording\nt,cmd_x,cmd_y,acc_x,acc_y\n");
    let m = |a: usize| &data.meas[a].as_ref().unwrap().values;
    for k in 0..data.len() {
        s.push_str(&format!(
            "{:.6},{:.6},{:.6},{:.3},{:.3}\n",
            data.t0_s + k as f64 * data.ts_s,
            data.cmd_mm[0][k],
            data.cmd_mm[1][k],
            m(0)[k],
            m(1)[k]
        ));
    }
    std::fs::write(path, s).unwrap();
}

#[test]
fn a_3200_hz_recording_starting_at_700_s_works() {
    let mut c = Case::new(
        "vase-spiral.gcode",
        vec![(0, Effect::CoulombFriction { force: 50.0 })],
    );
    c.rate_hz = 3200.0;
    c.t0_s = 700.0;
    c.seconds = 30.0;
    c.seed = 31;
    let (p, data, _) = c.make();
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("r.csv");
    write_recording(&rec, &data);
    let loaded = diag::load::load(&rec, &p, None, diag::load::Prefer::Acceleration).unwrap();
    assert!((1.0 / loaded.ts_s - 3200.0).abs() < 0.5);
    assert!((loaded.t0_s - 700.0).abs() < 1e-6);
    let d = diag::diagnose(&loaded, &p).expect("diagnoses");
    check_first(&d, "x", "coulomb_friction", "force", 50.0, 0.2);
    for w in &d.axes[0].mismatch_windows {
        assert!(w.t_start >= 700.0 && w.t_end <= 730.0, "{w:?}");
    }
}

#[test]
fn written_profile_reproduces_the_recording_to_the_noise_floor() {
    // Diagnose from the command line, then run the recording's command through the
    // written profile as the plant of `track` and of the main job.
    let mut c = Case::new(
        "vase-spiral.gcode",
        vec![(0, Effect::QuadraticDrag { coefficient: 0.004 })],
    );
    c.seconds = 75.2; // the whole file: the command ends at rest
    c.ratio = 0.6;
    c.seed = 41;
    let (p, data, noise) = c.make();
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("r.csv");
    write_recording(&rec, &data);
    let prof = root().join("machine-profiles/prusa-mk3s.json");
    let out = dir.path().join("fitted.json");
    let json = dir.path().join("d.json");
    Command::cargo_bin("hfbf-gcode")
        .unwrap()
        .args(["diagnose", "--profile"])
        .arg(&prof)
        .arg("--recording")
        .arg(&rec)
        .arg(format!("--json={}", json.display()))
        .arg("--write-profile")
        .arg(&out)
        .assert()
        .success();
    let d: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(
        d["axes"]["x"]["findings"][0]["effect"], "quadratic_drag",
        "{d}"
    );
    assert_eq!(d["axes"]["x"]["channel"], "acc");
    let fitted = Profile::from_file(&out).expect("a valid profile");
    assert!(fitted.axes.x.effects.len() > p.axes.x.effects.len());
    // The written profile as the simulated truth reproduces the recording to the noise.
    let (_, acc) = run(&fitted, 1000.0, &data.cmd_mm);
    let (_, acc_profile) = run(&p, 1000.0, &data.cmd_mm);
    let meas = &data.meas[0].as_ref().unwrap().values;
    let resid = |sim: &[f64]| {
        let r: Vec<f64> = meas.iter().zip(sim).map(|(m, s)| m - s).collect();
        let mean = r.iter().sum::<f64>() / r.len() as f64;
        rms(&r.iter().map(|v| v - mean).collect::<Vec<_>>())
    };
    let (after, before) = (resid(&acc[0]), resid(&acc_profile[0]));
    assert!(
        after < 1.01 * noise[0],
        "residual {after} vs noise {}",
        noise[0]
    );
    assert!(
        before > 1.1 * noise[0],
        "the effect was not visible: {before} vs {}",
        noise[0]
    );
    // `track` with the written profile as the plant: the unshaped run reproduces the
    // recording's x position to the noise floor of a position sensor (here: exactly).
    let reference = dir.path().join("ref.csv");
    let mut s = String::from("t_s,x_mm,y_mm\n");
    for k in 0..data.len() {
        s.push_str(&format!(
            "{:.6},{:.6},{:.6}\n",
            k as f64 * data.ts_s,
            data.cmd_mm[0][k],
            data.cmd_mm[1][k]
        ));
    }
    std::fs::write(&reference, s).unwrap();
    let result = dir.path().join("track.csv");
    Command::cargo_bin("hfbf-gcode")
        .unwrap()
        .args(["track", "--reference"])
        .arg(&reference)
        .arg("--profile")
        .arg(&prof)
        .arg("--plant")
        .arg(&out)
        .args(["--controller", "none", "--json", "--out"])
        .arg(&result)
        .assert()
        .success();
    let (pos, _) = run(&fitted, 1000.0, &data.cmd_mm);
    let text = std::fs::read_to_string(&result).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = header
        .iter()
        .position(|h| *h == "x_sim_mm")
        .expect("x_sim_mm");
    let sim: Vec<f64> = lines
        .map(|l| l.split(',').nth(col).unwrap().parse().unwrap())
        .collect();
    let n = sim.len().min(pos.len());
    let worst = (0..n)
        .map(|k| (sim[k] - pos[0][k]).abs())
        .fold(0.0, f64::max);
    assert!(
        worst < 1e-6,
        "track's plant run differs from the written profile's by {worst} mm"
    );
    // The main job accepts it as its plant.
    let shaped = dir.path().join("s.gcode");
    Command::cargo_bin("hfbf-gcode")
        .unwrap()
        .arg(root().join("gcode-samples/vase-spiral.gcode"))
        .arg("-o")
        .arg(&shaped)
        .arg("--profile")
        .arg(&prof)
        .arg("--plant")
        .arg(&out)
        .args(["--controller", "fbs"])
        .assert()
        .success();
}

#[test]
fn bad_inputs_get_clear_messages() {
    let dir = tempfile::tempdir().unwrap();
    let prof = root().join("machine-profiles/prusa-mk3s.json");
    let diagnose = |rec: &Path| {
        let out = Command::cargo_bin("hfbf-gcode")
            .unwrap()
            .args(["diagnose", "--profile"])
            .arg(&prof)
            .arg("--recording")
            .arg(rec)
            .arg("--json")
            .assert()
            .failure();
        String::from_utf8_lossy(&out.get_output().stderr).to_string()
    };
    // No command column, no --gcode.
    let r = dir.path().join("nocmd.csv");
    std::fs::write(&r, "t,acc_x\n0.000,1\n0.001,2\n").unwrap();
    let e = diagnose(&r);
    assert!(
        e.contains("nocmd.csv:1") && e.contains("no command column") && e.contains("--gcode"),
        "{e}"
    );
    // Shorter than one second.
    let r = dir.path().join("short.csv");
    let mut s = String::from("t,cmd_x,acc_x\n");
    for k in 0..500 {
        s.push_str(&format!(
            "{:.3},{:.3},0\n",
            k as f64 * 0.001,
            k as f64 * 0.01
        ));
    }
    std::fs::write(&r, s).unwrap();
    let e = diagnose(&r);
    assert!(
        e.contains("short.csv") && e.contains("at least one second"),
        "{e}"
    );
    // A Klipper raw file without --gcode.
    let r = dir.path().join("raw_data_x_a.csv");
    std::fs::write(&r, "#time,accel_x,accel_y,accel_z\n1.0,0,0,9800\n").unwrap();
    let e = diagnose(&r);
    assert!(e.contains("--gcode"), "{e}");
    // A malformed cell: file, line and column.
    let r = dir.path().join("bad.csv");
    std::fs::write(&r, "t,cmd_x,acc_x\n0.000,0,0\n0.001,zero,0\n").unwrap();
    let e = diagnose(&r);
    assert!(e.contains("bad.csv:3:2"), "{e}");
    // A profile whose model is far off: the recording's plant is twice as stiff.
    let mut c = Case::new("vase-spiral.gcode", vec![]);
    c.ratio = 0.02;
    c.seconds = 20.0;
    let (p, mut data, _) = c.make();
    let mut stiff = p.clone();
    stiff.axes.x.model.stiffness_kg_s2 *= 2.0;
    let (_, acc) = run(&stiff, 1000.0, &data.cmd_mm);
    data.meas[0] = Some(Recorded {
        channel: Channel::Acc,
        values: acc[0].clone(),
    });
    let r = dir.path().join("far.csv");
    write_recording(&r, &data);
    let e = diagnose(&r);
    assert!(e.contains("calibrate fit") && e.contains("far off"), "{e}");
}

#[test]
fn klipper_accelerometer_log_of_a_print_with_its_gcode() {
    // A Klipper ACCELEROMETER_MEASURE log (1.6 kHz, a rotated sensor on its side, gravity,
    // counts, jitter, host clock 700 s in, the print starting 2.3 s into the log) of the
    // whole vase print on a plant with hidden friction on y: the command comes from the
    // G-code, the clock offset and the sensor's orientation from the data.
    let base = profile("prusa-mk3s.json");
    let gcode_path = root().join("gcode-samples/vase-spiral.gcode");
    let gcode = std::fs::read(&gcode_path).unwrap();
    let rate = 1600.0;
    let cmd = synth::planned(&gcode, &base, rate, 0.0, 1e9).unwrap();
    let mut plant = base.clone();
    plant
        .axes
        .y
        .effects
        .push(Effect::CoulombFriction { force: 60.0 });
    let (_, acc) = run(&plant, rate, &cmd);
    let (_, acc0) = run(&base, rate, &cmd);
    let c: Vec<f64> = acc[1].iter().zip(&acc0[1]).map(|(a, b)| a - b).collect();
    let noise = rms(&c) / 0.6;
    let ts = 1.0 / rate;
    let pad = (2.3 / ts) as usize;
    let mut xy = vec![[0.0; 2]; pad];
    xy.extend(acc[0].iter().zip(&acc[1]).map(|(&x, &y)| [x, y]));
    xy.extend(std::iter::repeat_n([0.0; 2], (1.0 / ts) as usize));
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("adxl345-print.csv");
    std::fs::write(
        &log,
        hfbf_gcode::calib::synth::sensor_text(700.0, ts, &xy, noise, 5),
    )
    .unwrap();
    let json = dir.path().join("d.json");
    Command::cargo_bin("hfbf-gcode")
        .unwrap()
        .args(["diagnose", "-q", "--profile"])
        .arg(root().join("machine-profiles/prusa-mk3s.json"))
        .arg("--recording")
        .arg(&log)
        .arg("--gcode")
        .arg(&gcode_path)
        .arg(format!("--json={}", json.display()))
        .assert()
        .success();
    let d: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let y = &d["axes"]["y"];
    assert_eq!(y["findings"][0]["effect"], "coulomb_friction", "{d}");
    let force = y["findings"][0]["parameters"]["force"].as_f64().unwrap();
    assert!((force / 60.0 - 1.0).abs() < 0.2, "{force} mN");
    assert_eq!(
        d["axes"]["x"]["findings"].as_array().map(|a| a.len()),
        Some(0),
        "{d}"
    );
    assert!((d["t_start_s"].as_f64().unwrap() - 700.0).abs() < 0.01);
}
