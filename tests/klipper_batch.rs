//! Optional: shaped files run through real Klipper.
//!
//! Skips unless `HFBF_KLIPPER_DIR` names a Klipper clone (kept outside this repository)
//! whose Linux MCU target is built (`out/klipper.dict`: `make menuconfig` → Linux process,
//! or `CONFIG_MACH_LINUX=y` + `make olddefconfig && make`). `HFBF_KLIPPER_PYTHON` is a
//! Python with klippy's packages (cffi greenlet jinja2 pyserial; default `python3`).
//!
//! ```sh
//! HFBF_KLIPPER_DIR=/path/to/klipper HFBF_KLIPPER_PYTHON=/path/to/venv/bin/python \
//!     cargo test --release --test klipper_batch -- --nocapture
//! ```
//!
//! Each case writes a `printer.cfg` from the profile the file is shaped with (a cartesian
//! printer with the profile's limits, travel range and extruder checks at Klipper's
//! defaults unless the profile sets them), runs Klipper's batch mode the way its own
//! regression tests do (`klippy.py printer.cfg -i FILE -o /dev/null -d out/klipper.dict`),
//! homed by a first `SET_KINEMATIC_POSITION` line with `G28` turned into comments, and
//! asserts that Klipper runs the original and the shaped file to their end without an
//! error, and that its print time is the one this project's emulation of Klipper gives
//! (which the report uses) — for the shaped file also within 1 % of the shaped command's.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command as Process;

use assert_cmd::Command;
use hfbf_gcode::plan::{self, firmware::HostTiming, Law, Sample};
use hfbf_gcode::profile::Profile;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

struct Klipper {
    dir: PathBuf,
    python: String,
}

fn klipper() -> Option<Klipper> {
    let dir = PathBuf::from(std::env::var_os("HFBF_KLIPPER_DIR")?);
    assert!(
        dir.join("klippy/klippy.py").is_file() && dir.join("out/klipper.dict").is_file(),
        "HFBF_KLIPPER_DIR={} is not a Klipper clone with out/klipper.dict built",
        dir.display()
    );
    let python = std::env::var("HFBF_KLIPPER_PYTHON").unwrap_or_else(|_| "python3".into());
    Some(Klipper { dir, python })
}

/// A Klipper configuration with the profile's printer.
fn printer_cfg(p: &Profile) -> String {
    let ax = p.axes.limits();
    let fw = plan::FirmwareLimits::from_profile(p);
    let ex = &p.extruder;
    let mut s = String::new();
    s += "[mcu]\nserial: /tmp/hfbf_klipper_batch_mcu\n\n";
    s += &format!(
        "[printer]\nkinematics: cartesian\nmax_velocity: {}\nmax_accel: {}\n\
         square_corner_velocity: {}\nminimum_cruise_ratio: {}\nmax_z_velocity: {}\n\
         max_z_accel: {}\n\n",
        fw.velocity_mm_s,
        fw.accel_mm_s2,
        fw.square_corner_velocity_mm_s,
        fw.minimum_cruise_ratio,
        ax[2].velocity_mm_s,
        ax[2].acceleration_mm_s2
    );
    for (i, name) in ["x", "y", "z"].iter().enumerate() {
        let finite_or = |v: f64, d: f64| if v.is_finite() { v } else { d };
        let lo = finite_or(ax[i].position_min_mm, -10_000.0);
        let hi = finite_or(ax[i].position_max_mm, 10_000.0);
        let pins = 4 * i;
        s += &format!(
            "[stepper_{name}]\nstep_pin: gpio{}\ndir_pin: gpio{}\nenable_pin: !gpio{}\n\
             microsteps: 16\nrotation_distance: {}\nendstop_pin: gpio{}\n\
             position_endstop: {lo}\nposition_min: {lo}\nposition_max: {hi}\n\
             homing_positive_dir: False\n\n",
            pins,
            pins + 1,
            pins + 2,
            if i == 2 { 8 } else { 40 },
            pins + 3
        );
    }
    s += &format!(
        "[extruder]\nstep_pin: gpio12\ndir_pin: gpio13\nenable_pin: !gpio14\nmicrosteps: 16\n\
         rotation_distance: 7.7\nnozzle_diameter: {}\nfilament_diameter: {}\n\
         max_extrude_cross_section: {}\nmax_extrude_only_distance: {}\n\
         max_extrude_only_velocity: {}\nmax_extrude_only_accel: {}\n\
         instantaneous_corner_velocity: {}\n\
         heater_pin: gpio15\nsensor_type: EPCOS 100K B57560G104F\nsensor_pin: analog0\n\
         control: pid\npid_Kp: 22.2\npid_Ki: 1.08\npid_Kd: 114\nmin_temp: 0\nmax_temp: 300\n\
         min_extrude_temp: 0\n\n",
        ex.nozzle_diameter_mm,
        ex.filament_diameter_mm,
        ex.max_extrude_cross_section_mm2,
        ex.max_extrude_only_distance_mm,
        ex.max_extrude_only_velocity_mm_s,
        ex.max_extrude_only_accel_mm_s2,
        p.planner.extruder_corner_velocity_mm_s
    );
    s += "[heater_bed]\nheater_pin: gpio16\nsensor_type: EPCOS 100K B57560G104F\n\
          sensor_pin: analog1\ncontrol: watermark\nmin_temp: 0\nmax_temp: 130\n\n";
    s += "[fan]\npin: gpio17\n\n[force_move]\nenable_force_move: True\n\n";
    // The firmware's own input shaper, as the profile says the printer has it.
    if let Some(axes) = &p.firmware.input_shaper {
        let mut section = String::new();
        for (a, sh) in ["x", "y"].iter().zip(axes) {
            if let Some(sh) = sh {
                section += &format!(
                    "shaper_type_{a}: {}\nshaper_freq_{a}: {}\ndamping_ratio_{a}: {}\n",
                    sh.kind, sh.frequency_hz, sh.damping_ratio
                );
            }
        }
        if !section.is_empty() {
            s += &format!("[input_shaper]\n{section}\n");
        }
    }
    s += &format!(
        "[gcode_arcs]\nresolution: {}\n\n[exclude_object]\n\n[display_status]\n\n",
        p.firmware.arc_resolution_mm
    );
    // Slicer start/end macros as no-ops (a template that queues nothing).
    for m in [
        "START_PRINT",
        "END_PRINT",
        "PRINT_START",
        "PRINT_END",
        "TIMELAPSE_TAKE_FRAME",
        "M191",
        "M141",
        "T0",
        "T1",
    ] {
        s += &format!("[gcode_macro {m}]\ngcode:\n  {{% set _noop = 0 %}}\n\n");
    }
    s
}

/// Klipper's print time at its exit, or the tail of its log.
fn run_klipper(k: &Klipper, dir: &Path, cfg: &str, gcode: &str) -> Result<f64, String> {
    run_klipper_responses(k, dir, cfg, gcode).map(|(t, _)| t)
}

/// [`run_klipper`] and klippy.log, which holds what Klipper answered (one line each).
fn run_klipper_responses(
    k: &Klipper,
    dir: &Path,
    cfg: &str,
    gcode: &str,
) -> Result<(f64, String), String> {
    let cfg_path = dir.join("printer.cfg");
    let gcode_path = dir.join("batch.gcode");
    let log = dir.join("klippy.log");
    std::fs::write(&cfg_path, cfg).unwrap();
    std::fs::write(&gcode_path, gcode).unwrap();
    let run = Process::new(&k.python)
        .arg(k.dir.join("klippy/klippy.py"))
        .arg(&cfg_path)
        .arg("-i")
        .arg(&gcode_path)
        .arg("-o")
        .arg("/dev/null")
        .arg("-d")
        .arg(k.dir.join("out/klipper.dict"))
        .arg("-l")
        .arg(&log)
        .output()
        .expect("klippy runs");
    let status = run.status;
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    // In batch mode Klipper's answers to commands reach only its log (respond_info logs
    // every message; the input file takes no output).
    let responses = text.clone();
    let tail = || {
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(30)..].join("\n")
    };
    if !status.success() {
        return Err(format!("klippy exited with {status}:\n{}", tail()));
    }
    let t = text
        .lines()
        .filter_map(|l| l.split("Exiting (print time ").nth(1))
        .filter_map(|r| r.split('s').next()?.parse::<f64>().ok())
        .next_back();
    t.map(|t| (t, responses))
        .ok_or_else(|| format!("no print time in klippy.log:\n{}", tail()))
}

/// Our emulation of Klipper's batch host on the same prepared file: its move span.
fn emulated_s(p: &Profile, gcode: &str) -> f64 {
    plan::plan_reader_with(
        gcode.as_bytes(),
        p,
        Law::firmware(p, HostTiming::Batch),
        |_: &Sample| Ok(()),
    )
    .unwrap()
    .duration_s
}

/// Klipper's exit print time is the move span plus its 0.25 s start offset, the exit
/// dwells (≈ 0.25 s) and any dwell at the end of the file.
fn assert_klipper_time(what: &str, klipper_s: f64, ours_s: f64) {
    let d = klipper_s - ours_s;
    println!(
        "{what}: Klipper {klipper_s:.3} s, emulated span {ours_s:.3} s (difference {d:+.3} s)"
    );
    assert!(
        (0.0..=0.6 + 1e-4 * ours_s).contains(&d),
        "{what}: Klipper {klipper_s} s vs emulated {ours_s} s"
    );
}

fn case(file: &Path, profile: &Path, controller: &str) {
    let Some(k) = klipper() else {
        eprintln!("skipped: set HFBF_KLIPPER_DIR to a Klipper clone with out/klipper.dict");
        return;
    };
    let p = Profile::from_file(profile).unwrap();
    let cfg = printer_cfg(&p);
    let dir = tempfile::tempdir().unwrap();
    let shaped = dir.path().join("shaped.gcode");
    let report = dir.path().join("r.json");
    Command::cargo_bin("hfbf-gcode")
        .unwrap()
        .arg(file)
        .arg("-o")
        .arg(&shaped)
        .arg("--profile")
        .arg(profile)
        .arg("--controller")
        .arg(controller)
        .arg("--report")
        .arg(&report)
        .arg("-q")
        .assert()
        .success();
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    let name = file.file_name().unwrap().to_string_lossy();
    for (what, path) in [("original", file), ("shaped", shaped.as_path())] {
        let text = String::from_utf8_lossy(&std::fs::read(path).unwrap()).into_owned();
        let prepared = common::prepare_for_batch(&text);
        let klipper_s = run_klipper(&k, dir.path(), &cfg, &prepared)
            .unwrap_or_else(|e| panic!("{name} ({what}): {e}"));
        let ours = emulated_s(&p, &prepared);
        assert_klipper_time(&format!("{name} ({what})"), klipper_s, ours);
        if what == "shaped" {
            let command_s = r["firmware"]["command_s"].as_f64().unwrap();
            assert!(
                (ours / command_s - 1.0).abs() <= 0.01,
                "{name}: Klipper runs the shaped file in {ours} s, the command takes {command_s} s"
            );
        }
    }
}

#[test]
fn cube_on_the_batch_test_printer() {
    case(
        &root().join("gcode-samples/cube.gcode"),
        &root().join("tests/data/profiles/klipper-batch-test.json"),
        "hybrid",
    );
}

#[test]
fn superslicer_on_the_k1_max() {
    case(
        &root().join("tests/data/gcode/superslicer-2.3.56_klipper.gcode"),
        &root().join("machine-profiles/creality-k1-max.json"),
        "hybrid",
    );
}

#[test]
fn bambustudio_on_the_k1_max() {
    case(
        &root().join("tests/data/gcode/bambustudio-1.10.2_k1max_klipper.gcode"),
        &root().join("machine-profiles/creality-k1-max.json"),
        "fbs",
    );
}

#[test]
fn the_firmwares_own_shaper_is_off_for_the_shaped_motion_and_back_after() {
    // The K1 Max as it ships: Klipper's [input_shaper] on (here MZV at 58 Hz on x, EI at
    // 42 Hz on y, in the profile's firmware.input_shaper). The shaped file switches it off
    // before its first segment and restores it after its last line: Klipper answers every
    // SET_INPUT_SHAPER with the values in force.
    let Some(k) = klipper() else {
        eprintln!("skipped: set HFBF_KLIPPER_DIR to a Klipper clone with out/klipper.dict");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let mut v: serde_json::Value = serde_json::from_slice(
        &std::fs::read(root().join("machine-profiles/creality-k1-max.json")).unwrap(),
    )
    .unwrap();
    v["firmware"]["input_shaper"] = serde_json::json!({
        "x": {"type": "mzv", "frequency_hz": 58.0, "damping_ratio": 0.1},
        "y": {"type": "ei", "frequency_hz": 42.0, "damping_ratio": 0.1}
    });
    let profile = dir.path().join("k1-shaped.json");
    std::fs::write(&profile, v.to_string()).unwrap();
    let p = Profile::from_file(&profile).unwrap();
    let file = root().join("tests/data/gcode/superslicer-2.3.56_klipper.gcode");
    let shaped = dir.path().join("shaped.gcode");
    Command::cargo_bin("hfbf-gcode")
        .unwrap()
        .arg(&file)
        .arg("-o")
        .arg(&shaped)
        .arg("--profile")
        .arg(&profile)
        .arg("-q")
        .assert()
        .success();
    let text = std::fs::read_to_string(&shaped).unwrap();
    let prepared = common::prepare_for_batch(&text);
    let (_, responses) = run_klipper_responses(&k, dir.path(), &printer_cfg(&p), &prepared)
        .unwrap_or_else(|e| panic!("shaped: {e}"));
    let freqs: Vec<&str> = responses
        .lines()
        .filter(|l| l.contains("shaper_type_") && l.contains("shaper_freq_"))
        .collect();
    println!("{}", freqs.join("\n"));
    assert_eq!(
        freqs.len(),
        4,
        "off (x, y) once, restored (x, y) once: {freqs:?}"
    );
    assert!(freqs[0].contains("shaper_type_x:mzv shaper_freq_x:0.000"));
    assert!(freqs[1].contains("shaper_type_y:ei shaper_freq_y:0.000"));
    assert!(freqs[2].contains("shaper_type_x:mzv shaper_freq_x:58.000"));
    assert!(freqs[3].contains("shaper_type_y:ei shaper_freq_y:42.000"));
    // Off before the first shaped segment, restored after the last.
    let lines: Vec<&str> = text.lines().collect();
    let off = lines
        .iter()
        .position(|l| l.starts_with("SET_INPUT_SHAPER"))
        .unwrap();
    let on = lines
        .iter()
        .rposition(|l| l.starts_with("SET_INPUT_SHAPER"))
        .unwrap();
    let first = lines
        .iter()
        .position(|l| l.starts_with("G1 X") || l.starts_with("G1 Y"));
    let last = lines
        .iter()
        .rposition(|l| l.starts_with("G1 X") || l.starts_with("G1 Y"));
    assert!(off < first.unwrap() && on > last.unwrap());
    // Kept on (`--firmware-shaper keep`, the command designed through the shaper): the
    // file says nothing about the shaper, and Klipper runs it with its [input_shaper] on,
    // in the time our emulation of its batch host gives.
    let kept = dir.path().join("kept.gcode");
    Command::cargo_bin("hfbf-gcode")
        .unwrap()
        .arg(&file)
        .arg("-o")
        .arg(&kept)
        .arg("--profile")
        .arg(&profile)
        .args(["--firmware-shaper", "keep", "-q"])
        .assert()
        .success();
    let text = std::fs::read_to_string(&kept).unwrap();
    assert!(!text.contains("SET_INPUT_SHAPER"));
    let prepared = common::prepare_for_batch(&text);
    let kept_dir = dir.path().join("kept");
    std::fs::create_dir(&kept_dir).unwrap();
    let (klipper_s, responses) = run_klipper_responses(&k, &kept_dir, &printer_cfg(&p), &prepared)
        .unwrap_or_else(|e| panic!("kept: {e}"));
    // (No SET_INPUT_SHAPER answered: the settings stay as configured throughout.)
    assert!(!responses
        .lines()
        .any(|l| l.contains("shaper_type_") && l.contains("shaper_freq_")));
    assert_klipper_time("kept shaper", klipper_s, emulated_s(&p, &prepared));
}
