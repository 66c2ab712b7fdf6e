//! Every real file in `tests/data/gcode`, shaped with its printer's profile whose travel
//! range is tight around the file's own extent, must run on the firmware as written:
//! - nothing the firmware refuses (Klipper's extrusion cross-section, extrude-only
//!   distance, travel range), checked independently of the main job's own check, and
//!   nothing it would slow down except lines copied unchanged from the input;
//! - no command outside the travel range (the range leaves no room for compensation at
//!   the edges: the controller gives it up there, which the report counts);
//! - the firmware's time within 1 % of the time the shaper meant, the print time within
//!   ±1.5 % of the original's, and for Klipper no look-ahead stall the original does not
//!   have (its batch-mode host emulated, see firmware_laws.rs).

mod common;

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use assert_cmd::Command;
use hfbf_gcode::plan::{self, Law};
use hfbf_gcode::profile::Profile;
use hfbf_gcode::verify::{self, Severity};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The bundled profile of the printer a file was sliced for.
fn profile_name(file: &str) -> &'static str {
    if file.contains("k1max") || file.contains("superslicer") {
        "creality-k1-max"
    } else if file.contains("prusaslicer") {
        "prusa-mk3s"
    } else {
        // A printer with no bundled profile: the embedded default.
        "generic-printer"
    }
}

/// x/y/z extent of everything the file visits: the end points of its moves (the range is
/// checked there, as Klipper checks it) and its start position.
fn extent(gcode: &[u8], profile: &Profile) -> [(f64, f64); 3] {
    struct Ext([(f64, f64); 3]);
    impl plan::ItemSink for Ext {
        fn item(&mut self, item: &plan::PlanItem) -> Result<(), plan::PlanError> {
            if let plan::PlanItem::Move(pm) = item {
                for p in [pm.mv.start, pm.mv.end] {
                    for (i, e) in self.0.iter_mut().enumerate() {
                        e.0 = e.0.min(p[i]);
                        e.1 = e.1.max(p[i]);
                    }
                }
            }
            Ok(())
        }
    }
    let ext = Ext([(f64::INFINITY, f64::NEG_INFINITY); 3]);
    let (_, ext) = plan::plan_items_with(gcode, profile, Law::of_profile(profile), ext).unwrap();
    ext.0
}

fn check_file(name: &str) {
    let src = root().join("tests/data/gcode").join(name);
    let gcode = std::fs::read(&src).unwrap();
    let pname = profile_name(name);
    let unbounded = common::unbounded_profile(pname);
    let ext = extent(&gcode, &unbounded);
    // The profile, with the travel range exactly the file's extent.
    let mut json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            root()
                .join("machine-profiles")
                .join(format!("{pname}.json")),
        )
        .unwrap(),
    )
    .unwrap();
    for (i, axis) in ["x", "y", "z"].iter().enumerate() {
        let l = &mut json["axes"][axis]["limits"];
        if l.is_null() {
            json["axes"][axis]["limits"] = serde_json::json!({
                "velocity_mm_s": unbounded.axes.limits()[i].velocity_mm_s,
                "acceleration_mm_s2": unbounded.axes.limits()[i].acceleration_mm_s2,
                "jerk_mm_s3": unbounded.axes.limits()[i].jerk_mm_s3,
            });
        }
        let l = &mut json["axes"][axis]["limits"];
        l["position_min_mm"] = ext[i].0.into();
        l["position_max_mm"] = ext[i].1.into();
    }
    let dir = tempfile::tempdir().unwrap();
    let profile_path = dir.path().join("tight.json");
    std::fs::write(&profile_path, json.to_string()).unwrap();
    let tight = Profile::from_file(&profile_path).unwrap();
    let out: PathBuf = dir.path().join("shaped.gcode");
    let report = dir.path().join("r.json");
    Command::cargo_bin("hfbf-gcode")
        .unwrap()
        .arg(&src)
        .arg("-o")
        .arg(&out)
        .arg("--profile")
        .arg(&profile_path)
        .arg("--controller")
        .arg("fbs")
        .arg("--report")
        .arg(&report)
        .arg("-q")
        .assert()
        .success();
    // The firmware's rules, checked here on the file as written.
    // Lines of the input as written, and as the shaper writes a move without x/y motion
    // (its X/Y words left out, so the head stays where the shaped command holds it).
    let mut input_lines: HashSet<String> = HashSet::new();
    for l in String::from_utf8_lossy(&gcode).lines() {
        let l = l.trim_end_matches('\r');
        input_lines.insert(l.to_owned());
        if l.starts_with("G1 ") || l.starts_with("G0 ") {
            let (code, comment) = l.split_once(';').map_or((l, None), |(a, b)| (a, Some(b)));
            let kept: Vec<&str> = code
                .split_whitespace()
                .filter(|w| !w.starts_with(['X', 'Y']))
                .collect();
            let mut t = kept.join(" ");
            if let Some(c) = comment {
                t.push_str(" ;");
                t.push_str(c);
            }
            input_lines.insert(t);
        }
    }
    let shaped = std::fs::read(&out).unwrap();
    let r = verify::verify_reader(&shaped[..], &tight, |v| {
        v.severity == Severity::Refused || !input_lines.contains(&v.text)
    })
    .unwrap();
    assert!(
        r.passed(),
        "{name}: {} refused, {} stretched: {:?}",
        r.refused,
        r.stretched,
        r.violations.first()
    );
    assert_eq!(r.by_rule.get("out_of_range"), None, "{name}");
    // Timing as the shaper meant it, as the firmware runs it.
    let rep: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    let pct = rep["print_time_change_pct"].as_f64().unwrap();
    assert!(pct.abs() <= 1.5, "{name}: print time {pct:+.2} %");
    let fw = &rep["firmware"];
    let vs = fw["shaped_vs_command_pct"].as_f64().unwrap();
    assert!(vs.abs() <= 1.0, "{name}: firmware vs command {vs:+.2} %");
    if fw["law"] == "klipper-batch" {
        let runouts = |k: &str| fw[k]["runout_flushes"].as_u64().unwrap();
        assert!(
            runouts("shaped_host") <= runouts("original_host"),
            "{name}: {} look-ahead runouts, the original has {}",
            runouts("shaped_host"),
            runouts("original_host")
        );
    }
}

macro_rules! real_file_tests {
    ($($test:ident => $file:literal,)*) => {
        $(
            #[test]
            fn $test() {
                check_file($file);
            }
        )*

        #[test]
        fn every_real_file_has_a_test() {
            let mut have: Vec<&str> = vec![$($file),*];
            have.sort_unstable();
            let mut files: Vec<String> = common::real_gcode_files()
                .iter()
                .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
                .collect();
            files.sort();
            assert_eq!(files, have);
        }
    };
}

real_file_tests! {
    bambustudio => "bambustudio-1.10.2_k1max_klipper.gcode",
    cura => "cura-5.9.1_k1max_start_print.gcode",
    ideamaker => "ideamaker-5.1.4_k1max.gcode",
    kisslicer => "kisslicer-2.0.6.gcode",
    orcaslicer => "orcaslicer-2.3.0b2_k1max_klipper.gcode",
    prusaslicer_benchy => "prusaslicer-2.3.3_3dbenchy.gcode",
    prusaslicer_cube => "prusaslicer-2.5.2_cube.gcode",
    simplify3d => "simplify3d-5.1.2.gcode",
    slic3rpe_arcwelder => "slic3rpe-1.33.3_benchy_arcwelder.gcode",
    superslicer => "superslicer-2.3.56_klipper.gcode",
}
