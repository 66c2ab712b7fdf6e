//! `hfbf-gcode check DIR --baseline BASE/ [--update] [--threshold PCT]`: shapes every
//! G-code file in DIR, compares the simulated figures with committed baselines, prints a
//! table, and fails on a regression beyond the threshold — for this project's CI and for
//! users' own.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::output::write_text;
use super::shape::{shape_file, Job, ShapeSettings};

#[derive(Debug, Args)]
pub struct CheckArgs {
    /// Directory of G-code samples (every `*.gcode` in it).
    #[arg(value_name = "DIR")]
    dir: PathBuf,
    /// Directory of baselines (`<name>.json` per sample).
    #[arg(long, value_name = "BASE", default_value = "tests/baselines")]
    baseline: PathBuf,
    /// Largest allowed worsening of a figure, in per cent of its baseline.
    #[arg(long, value_name = "PCT", default_value_t = 5.0)]
    threshold: f64,
    /// Rewrite the baselines with the figures of this run.
    #[arg(long)]
    update: bool,
    #[command(flatten)]
    settings: ShapeSettings,
}

/// The figures a baseline keeps (lower is better for all of them).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Baseline {
    pub controller: String,
    pub profile: String,
    pub tolerance_mm: f64,
    pub figures: BTreeMap<String, f64>,
}

fn figures(r: &super::shape::ShapeReport) -> BTreeMap<String, f64> {
    let s = &r.shaped;
    BTreeMap::from([
        ("x_rms_error_um".into(), s.axes.x.rms_error_um),
        ("y_rms_error_um".into(), s.axes.y.rms_error_um),
        ("x_max_error_um".into(), s.axes.x.max_error_um),
        ("y_max_error_um".into(), s.axes.y.max_error_um),
        ("printing_rms_error_um".into(), s.printing.rms_error_um),
        ("contour_rms_um".into(), s.contour.rms_um),
        ("contour_p99_um".into(), s.contour.p99_um),
        (
            "contour_rms_vs_firmware_shaper".into(),
            r.versus_firmware_shaper.contour_rms_ratio,
        ),
        ("duration_s".into(), s.duration_s),
        ("segments".into(), r.segments.segments as f64),
    ])
}

/// Absolute slack below which a change is noise (in the figure's unit).
fn slack(name: &str) -> f64 {
    match name {
        "segments" => 10.0,
        "duration_s" => 0.05,
        _ => 0.01,
    }
}

pub fn run(args: CheckArgs) -> anyhow::Result<()> {
    let job = Job::from_settings(&args.settings, None)?;
    let mut files: Vec<PathBuf> = std::fs::read_dir(&args.dir)
        .with_context(|| format!("cannot read {}", args.dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .is_some_and(|x| x.eq_ignore_ascii_case("gcode"))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        anyhow::bail!("no .gcode files in {}", args.dir.display());
    }
    let scratch = tempfile::tempdir()?;
    let results: Vec<anyhow::Result<(PathBuf, BTreeMap<String, f64>)>> = files
        .par_iter()
        .map(|f| {
            let dest = scratch.path().join(f.file_name().unwrap());
            let (_, r) = shape_file(&job, f, &dest, true, false)?;
            Ok((f.clone(), figures(&r.expect("asked for a report"))))
        })
        .collect();
    let mut table = vec![format!(
        "{:<34} {:<22} {:>12} {:>12} {:>8}  status",
        "sample", "figure", "baseline", "now", "change"
    )];
    let mut failures = 0;
    for res in results {
        let (file, now) = res?;
        let stem = file.file_stem().unwrap().to_string_lossy().into_owned();
        let bpath = args.baseline.join(format!("{stem}.json"));
        if args.update {
            let b = Baseline {
                controller: job.controller_name.clone(),
                profile: job.model.name.clone(),
                tolerance_mm: job.tolerance_mm,
                figures: now.clone(),
            };
            std::fs::create_dir_all(&args.baseline)?;
            write_text(&bpath, &serde_json::to_string_pretty(&b)?)?;
            for (k, v) in &now {
                table.push(format!(
                    "{stem:<34} {k:<22} {:>12} {v:>12.3} {:>8}  written",
                    "", ""
                ));
            }
            continue;
        }
        let base: Baseline = match std::fs::read_to_string(&bpath) {
            Ok(text) => serde_json::from_str(&text)
                .with_context(|| format!("{}: not a baseline", bpath.display()))?,
            Err(_) => {
                failures += 1;
                table.push(format!(
                    "{stem:<34} {:<22} {:>12} {:>12} {:>8}  MISSING ({} — run with --update)",
                    "-",
                    "-",
                    "-",
                    "-",
                    bpath.display()
                ));
                continue;
            }
        };
        if base.controller != job.controller_name
            || (base.tolerance_mm - job.tolerance_mm).abs() > 1e-12
        {
            anyhow::bail!(
                "{}: baseline is for controller {} tolerance {} mm, this run is {} {} mm",
                bpath.display(),
                base.controller,
                base.tolerance_mm,
                job.controller_name,
                job.tolerance_mm
            );
        }
        for (k, b) in &base.figures {
            let Some(v) = now.get(k) else { continue };
            let change = if *b != 0.0 {
                100.0 * (v / b - 1.0)
            } else {
                0.0
            };
            let worse = *v > b * (1.0 + args.threshold / 100.0) + slack(k);
            if worse {
                failures += 1;
            }
            table.push(format!(
                "{stem:<34} {k:<22} {b:>12.3} {v:>12.3} {change:>+7.2}%  {}",
                if worse { "REGRESSION" } else { "ok" }
            ));
        }
    }
    println!("{}", table.join("\n"));
    if failures > 0 {
        anyhow::bail!(
            "{failures} figure(s) worse than the baselines in {} by more than {} %",
            args.baseline.display(),
            args.threshold
        );
    }
    Ok(())
}
