//! Prints the README table: planned print time per bundled profile vs the slicer's own
//! estimate, for every real file in tests/data/gcode. Each profile plans with its own
//! motion law (`planner.motion_law`: the K1 Max and MK3S profiles use their firmware's,
//! the embedded default and the paper printer jerk-limited S-curves); the last column is the K1 Max planned with
//! S-curves instead, what the reference costs a Klipper user. Travel ranges are left out:
//! the files are planned on printers they were not sliced for.
//!
//! `cargo run --release --example estimate_table`

use std::path::Path;

use hfbf_gcode::plan::{self, Law, PlanError, Sample};
use hfbf_gcode::profile::Profile;

fn hms(s: f64) -> String {
    let s = s.round() as u64;
    let (h, m, s) = (s / 3600, s / 60 % 60, s % 60);
    if h > 0 {
        format!("{h}h {m:02}m {s:02}s")
    } else {
        format!("{m}m {s:02}s")
    }
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let load = |n: &str| {
        let mut p =
            Profile::from_file(&root.join("machine-profiles").join(format!("{n}.json"))).unwrap();
        for l in [&mut p.axes.x.limits, &mut p.axes.y.limits, &mut p.axes.z] {
            l.position_min_mm = f64::NEG_INFINITY;
            l.position_max_mm = f64::INFINITY;
        }
        p
    };
    let columns: Vec<(String, Profile, Law)> = [
        "generic-printer",
        "paper-3d-printer",
        "prusa-mk3s",
        "creality-k1-max",
    ]
    .iter()
    .map(|n| {
        let p = load(n);
        (n.to_string(), p.clone(), Law::of_profile(&p))
    })
    .chain(std::iter::once((
        "creality-k1-max, S-curve".to_string(),
        load("creality-k1-max"),
        Law::SCurve,
    )))
    .collect();
    let mut files: Vec<_> = std::fs::read_dir(root.join("tests/data/gcode"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "gcode"))
        .collect();
    files.sort();
    print!("| file | slicer estimate |");
    for (name, _, _) in &columns {
        print!(" {name} |");
    }
    println!();
    println!("|---|---|{}", "---|".repeat(columns.len()));
    for f in files {
        let data = std::fs::read(&f).unwrap();
        let mut row = format!("| `{}` |", f.file_name().unwrap().to_string_lossy());
        let mut estimate = None;
        let mut cells = Vec::new();
        for (_, p, law) in &columns {
            let s =
                plan::plan_reader_with(&data[..], p, *law, |_: &Sample| -> Result<(), PlanError> {
                    Ok(())
                })
                .unwrap();
            estimate = s.slicer_estimate_s;
            let rel = s
                .slicer_estimate_s
                .map(|e| format!(" ({:+.0} %)", 100.0 * (s.duration_s - e) / e))
                .unwrap_or_default();
            cells.push(format!(" {}{rel} |", hms(s.duration_s)));
        }
        row += &format!(" {} |", estimate.map(hms).unwrap_or_else(|| "—".into()));
        for c in cells {
            row += &c;
        }
        println!("{row}");
    }
}
