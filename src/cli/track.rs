//! `hfbf-gcode track --reference REF.csv [--profile P.json] [--plant PLANT.json]
//! --controller C [--json[=FILE]] [--out result.csv] [--svg plot.svg]`

use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use serde::Serialize;

use super::output::{write_text, AtomicFile};
use crate::control::track::{run_axes, Controller};
use crate::io::read_reference;
use crate::model::SimOptions;
use crate::report::plot::{tracking_svg, Series};

#[derive(Debug, Args)]
pub struct TrackArgs {
    /// Reference trajectory CSV (t_s plus x_mm and/or y_mm, uniform Ts, rest at both ends).
    #[arg(long, value_name = "REF.csv")]
    reference: PathBuf,
    /// Profile whose linear models the controller uses [default: the embedded
    /// generic-printer].
    #[arg(long, value_name = "P.json")]
    profile: Option<PathBuf>,
    /// Profile whose effects define the simulated truth [default: the --profile].
    #[arg(long, value_name = "PLANT.json")]
    plant: Option<PathBuf>,
    /// Controller: none, an input shaper (zv, mzv, zvd, ei, 2hump_ei, 3hump_ei), fbs
    /// (standard FBF), hybrid-paper (the paper's hybrid FBF), hybrid (the improved one).
    #[arg(long, value_name = "C", value_parser = clap::builder::PossibleValuesParser::new(Controller::names()))]
    controller: String,
    /// Print the result as JSON (to stdout, or to FILE with --json=FILE).
    #[arg(long, value_name = "FILE", num_args = 0..=1, default_missing_value = "-")]
    json: Option<PathBuf>,
    /// Write t_s and per axis <a>_ref_mm,<a>_cmd_mm,<a>_sim_mm as CSV.
    #[arg(long, value_name = "result.csv")]
    out: Option<PathBuf>,
    /// Write an SVG plot of the tracking errors.
    #[arg(long, value_name = "plot.svg")]
    svg: Option<PathBuf>,
}

#[derive(Serialize)]
struct AxisJson {
    rms_error_um: f64,
    max_error_um: f64,
    samples: usize,
}

#[derive(Serialize)]
struct TrackJson {
    controller: String,
    axes: BTreeMap<&'static str, AxisJson>,
    ts_s: f64,
    profile: String,
    plant: String,
}

pub fn run(args: TrackArgs) -> anyhow::Result<()> {
    let profile = super::load_profile(args.profile.as_deref())?;
    let controller = Controller::for_printer(&args.controller, &profile).ok_or_else(|| {
        anyhow::anyhow!(
            "unknown controller '{}' (expected one of: {})",
            args.controller,
            Controller::names().join(", ")
        )
    })?;
    let plant = match &args.plant {
        Some(p) => super::load_profile(Some(p))?,
        None => profile.clone(),
    };
    let reference = read_reference(&args.reference)?;
    let runs = run_axes(
        reference.axes(),
        &profile,
        &plant,
        reference.ts_s,
        controller,
        SimOptions::default(),
    )
    .with_context(|| format!("tracking {}", args.reference.display()))?;
    let names = ["x", "y"];
    let mut axes = BTreeMap::new();
    for (i, run) in runs.iter().enumerate() {
        if let (Some(run), Some(r)) = (run, reference.axes()[i]) {
            let (rms, max) = run.error_um(r);
            axes.insert(
                names[i],
                AxisJson {
                    rms_error_um: rms,
                    max_error_um: max,
                    samples: r.len(),
                },
            );
        }
    }
    if let Some(path) = &args.out {
        let mut f = AtomicFile::create(path)?;
        let mut header = String::from("t_s");
        for (i, run) in runs.iter().enumerate() {
            if run.is_some() {
                let a = names[i];
                header += &format!(",{a}_ref_mm,{a}_cmd_mm,{a}_sim_mm");
            }
        }
        writeln!(f, "{header}")?;
        for k in 0..reference.len() {
            let mut row = format!("{:.6}", reference.t0_s + k as f64 * reference.ts_s);
            for (i, run) in runs.iter().enumerate() {
                if let (Some(run), Some(r)) = (run, reference.axes()[i]) {
                    row += &format!(",{:.9},{:.9},{:.9}", r[k], run.command[k], run.output[k]);
                }
            }
            writeln!(f, "{row}")?;
        }
        f.commit()?;
    }
    if let Some(path) = &args.svg {
        let errors: Vec<(String, Vec<f64>)> = runs
            .iter()
            .enumerate()
            .filter_map(|(i, run)| {
                let (run, r) = (run.as_ref()?, reference.axes()[i]?);
                let e: Vec<f64> = r
                    .iter()
                    .zip(&run.output)
                    .map(|(a, b)| (a - b) * 1e3)
                    .collect();
                Some((
                    format!("{} error, {}", names[i], args.controller.as_str()),
                    e,
                ))
            })
            .collect();
        let series: Vec<Series> = errors
            .iter()
            .map(|(l, e)| Series {
                label: l,
                error_um: e,
            })
            .collect();
        let first = reference.axes().into_iter().flatten().next().unwrap_or(&[]);
        let svg = tracking_svg(
            &format!("{} on {}", args.controller.as_str(), plant.name),
            reference.ts_s,
            first,
            &series,
        )
        .map_err(|e| anyhow::anyhow!("drawing the plot: {e}"))?;
        let mut f = AtomicFile::create(path)?;
        f.write_all(svg.as_bytes())?;
        f.commit()?;
    }
    let result = TrackJson {
        controller: args.controller.clone(),
        axes,
        ts_s: reference.ts_s,
        profile: profile.name.clone(),
        plant: plant.name.clone(),
    };
    match &args.json {
        Some(path) => write_text(path, &serde_json::to_string_pretty(&result)?),
        None => {
            let mut out = std::io::stdout().lock();
            for (a, s) in &result.axes {
                writeln!(
                    out,
                    "{a}: {}: RMS {:.3} µm, max {:.2} µm ({} samples)",
                    result.controller, s.rms_error_um, s.max_error_um, s.samples
                )?;
            }
            out.flush()?;
            Ok(())
        }
    }
}
