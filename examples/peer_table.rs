//! The shaped file against the firmware's own input shaper, by contour error while printing,
//! on every shared real file on its printer's profile and every bundled sample on every
//! bundled profile: with the plant exactly the profile, with its natural frequencies 5 %
//! low and 5 % high, and with its effects removed. Prints a Markdown table (docs/SHAPING.md, "Against the firmware's
//! own shaper").
//!
//! ```sh
//! cargo build --release && cargo run --release --example peer_table [-- FILTER] > table.md
//! ```
//!
//! Runs `target/release/hfbf-gcode` (the main job with `--report`) once per file and
//! variant, two at a time; FILTER keeps the files whose name contains it.

use std::path::{Path, PathBuf};
use std::process::Command;

use rayon::prelude::*;
use serde_json::Value;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The bundled profile a file was sliced for (as tests/firmware_checks.rs pairs them).
fn profile_for(file: &str) -> &'static str {
    if file.contains("k1max") || file.contains("superslicer") {
        "creality-k1-max"
    } else if file.contains("prusaslicer") {
        "prusa-mk3s"
    } else {
        "generic-printer"
    }
}

/// The profile JSON with its modes scaled by `scale` (stiffness by scale², damping by
/// scale) and, when `strip`, its effects removed.
fn variant(profile: &Value, scale: f64, strip: bool) -> Value {
    let mut p = profile.clone();
    for a in ["x", "y"] {
        let axis = &mut p["axes"][a];
        let m = &mut axis["model"];
        m["stiffness_kg_s2"] = (m["stiffness_kg_s2"].as_f64().unwrap() * scale * scale).into();
        m["damping_kg_s"] = (m["damping_kg_s"].as_f64().unwrap() * scale).into();
        if strip {
            axis.as_object_mut().unwrap().remove("effects");
        }
    }
    p
}

/// Every bundled profile.
const PROFILES: [&str; 4] = [
    "generic-printer",
    "prusa-mk3s",
    "creality-k1-max",
    "paper-3d-printer",
];

struct Row {
    file: String,
    profile: &'static str,
    plant: &'static str,
    report: Value,
}

fn main() {
    let filter = std::env::args().nth(1).unwrap_or_default();
    let bin = root().join("target/release/hfbf-gcode");
    assert!(bin.exists(), "build first: cargo build --release");
    let mut files: Vec<PathBuf> = ["gcode-samples", "tests/data/gcode"]
        .iter()
        .flat_map(|d| std::fs::read_dir(root().join(d)).unwrap())
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "gcode"))
        .filter(|p| p.to_string_lossy().contains(&filter))
        .collect();
    files.sort();
    let dir = tempfile::tempdir().unwrap();
    let variants: [(&str, f64, bool); 4] = [
        ("the profile", 1.0, false),
        ("modes 5 % low", 0.95, false),
        ("modes 5 % high", 1.05, false),
        ("no effects", 1.0, true),
    ];
    // The shared real files on their printer's profile; the bundled samples on every
    // bundled profile.
    let jobs: Vec<(PathBuf, &str, (&str, f64, bool))> = files
        .iter()
        .flat_map(|f| {
            let name = f.file_name().unwrap().to_string_lossy().into_owned();
            let profiles: Vec<&'static str> = if f.starts_with(root().join("gcode-samples")) {
                PROFILES.to_vec()
            } else {
                vec![profile_for(&name)]
            };
            profiles
                .into_iter()
                .flat_map(move |p| variants.into_iter().map(move |v| (f.clone(), p, v)))
                .collect::<Vec<_>>()
        })
        .collect();
    let rows: Vec<Row> = jobs
        .par_iter()
        .filter_map(|(file, pname, (vname, scale, strip))| {
            let profile_path = root().join(format!("machine-profiles/{pname}.json"));
            let profile: Value =
                serde_json::from_slice(&std::fs::read(&profile_path).unwrap()).unwrap();
            let has_effects = ["x", "y"].iter().any(|a| {
                profile["axes"][a]["effects"]
                    .as_array()
                    .is_some_and(|e| !e.is_empty())
            });
            if *strip && !has_effects {
                return None; // the same as the profile itself
            }
            let stem = file.file_stem().unwrap().to_string_lossy().into_owned();
            let tag = format!("{stem}-{pname}-{scale}-{strip}");
            let plant = dir.path().join(format!("{tag}.plant.json"));
            std::fs::write(&plant, variant(&profile, *scale, *strip).to_string()).unwrap();
            let report = dir.path().join(format!("{tag}.report.json"));
            let out = Command::new(&bin)
                .arg(file)
                .arg("-o")
                .arg(dir.path().join(format!("{tag}.gcode")))
                .arg("--profile")
                .arg(&profile_path)
                .arg("--plant")
                .arg(&plant)
                .arg("--report")
                .arg(&report)
                .arg("-q")
                .output()
                .unwrap();
            if !out.status.success() {
                eprintln!("{stem} ({vname}): {}", String::from_utf8_lossy(&out.stderr));
                return None;
            }
            let report: Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
            eprintln!("{stem} ({vname}) done");
            Some(Row {
                file: stem,
                profile: pname,
                plant: vname,
                report,
            })
        })
        .collect();
    println!("| file | profile | plant | unshaped | firmware shaper (which) | shaped | RMS ratio | p99 ratio | met |");
    println!("|---|---|---|---|---|---|---|---|---|");
    let (mut met, mut all) = (0, 0);
    for r in &rows {
        let c = |run: &Value| {
            (
                run["contour"]["rms_um"].as_f64().unwrap(),
                run["contour"]["p99_um"].as_f64().unwrap(),
            )
        };
        let o = c(&r.report["original"]);
        let p = c(&r.report["firmware_shaper"]["run"]);
        let s = c(&r.report["shaped"]);
        let sh = &r.report["firmware_shaper"]["shapers"];
        let which = ["x", "y"]
            .iter()
            .map(|a| sh[a]["type"].as_str().unwrap_or("off").to_string())
            .collect::<Vec<_>>()
            .join("/");
        let ok = s.0 <= 0.7 * p.0 && s.1 <= p.1;
        all += 1;
        met += usize::from(ok);
        println!(
            "| {} | {} | {} | {:.2} / {:.1} | {:.2} / {:.1} ({which}) | {:.2} / {:.1} | {:.2} | {:.2} | {} |",
            r.file,
            r.profile,
            r.plant,
            o.0,
            o.1,
            p.0,
            p.1,
            s.0,
            s.1,
            s.0 / p.0,
            s.1 / p.1,
            if ok { "yes" } else { "no" }
        );
    }
    println!("\nContour error while printing, RMS / 99th percentile (µm); met: RMS ≤ 0.7× and p99 ≤ the firmware shaper's. {met} of {all} met.");
}
