//! `hfbf-gcode paper staircase|spiral [--json[=FILE]] [--out series.csv] [--svg plot.svg]`

use std::io::Write;
use std::path::PathBuf;

use clap::Args;
use serde::Serialize;

use super::output::{write_text, AtomicFile};
use crate::control::fbs::FbfConfig;
use crate::control::hybrid::HybridConfig;
use crate::control::paper::{reference, CaseOptions, PaperCase};
use crate::control::track::{error_um, run_axis, AxisRun, Controller};
use crate::model::SimOptions;
use crate::profile::Profile;
use crate::report::plot::{tracking_svg, Series};

#[derive(Debug, Args)]
pub struct PaperArgs {
    /// `staircase` (Fig. 6) or `spiral` (Fig. 7).
    #[arg(value_parser = ["staircase", "spiral"])]
    case: String,
    /// Print the result as JSON (to stdout, or to FILE with --json=FILE).
    #[arg(long, value_name = "FILE", num_args = 0..=1, default_missing_value = "-")]
    json: Option<PathBuf>,
    /// Write the time series (reference, commands, simulated positions) as CSV.
    #[arg(long, value_name = "series.csv")]
    out: Option<PathBuf>,
    /// Write an SVG plot of the tracking errors (like the paper's Fig. 6b/7b).
    #[arg(long, value_name = "plot.svg")]
    svg: Option<PathBuf>,
    /// Rest after every staircase step and after the spiral (s).
    #[arg(long, default_value_t = 0.5, value_name = "S")]
    dwell_s: f64,
    /// Rest before the first motion (s).
    #[arg(long, default_value_t = 0.0, value_name = "S")]
    lead_s: f64,
    /// B-spline degree.
    #[arg(long, default_value_t = 5)]
    degree: usize,
    /// Ridge factor λ of the paper's hybrid model (mm²).
    #[arg(long, default_value_t = 1e-6)]
    lambda: f64,
}

#[derive(Serialize)]
struct Improved {
    hybrid_rms_um: f64,
    hybrid_max_um: f64,
    reduction_pct: f64,
    batches_worse_than_standard: usize,
}

#[derive(Serialize)]
struct Published {
    standard_rms_um: f64,
    hybrid_rms_um: f64,
    reduction_pct: f64,
}

#[derive(Serialize)]
struct Settings {
    ts_s: f64,
    dwell_s: f64,
    lead_s: f64,
    degree: usize,
    knot_spacing: usize,
    window: usize,
    batch: usize,
    q: usize,
    p: usize,
    lambda: f64,
    warmup_batches: usize,
}

#[derive(Serialize)]
struct PaperJson {
    case: &'static str,
    standard_rms_um: f64,
    hybrid_rms_um: f64,
    reduction_pct: f64,
    standard_max_um: f64,
    hybrid_max_um: f64,
    improved: Improved,
    paper: Published,
    samples: usize,
    settings: Settings,
}

/// Batches of 100 samples (after the first five) where `b` is worse than `a` by more
/// than 10 % and 0.5 µm.
fn worse_batches(r: &[f64], a: &[f64], b: &[f64]) -> usize {
    (5..r.len().div_ceil(100))
        .filter(|&k| {
            let (lo, hi) = (k * 100, ((k + 1) * 100).min(r.len()));
            let (ea, _) = error_um(&r[lo..hi], &a[lo..hi]);
            let (eb, _) = error_um(&r[lo..hi], &b[lo..hi]);
            eb > 1.1 * ea && eb > ea + 0.5
        })
        .count()
}

pub fn run(args: PaperArgs) -> anyhow::Result<()> {
    if !(args.dwell_s >= 0.0
        && args.lead_s >= 0.0
        && args.dwell_s.is_finite()
        && args.lead_s.is_finite())
    {
        anyhow::bail!("--dwell-s and --lead-s must be non-negative");
    }
    if !(args.lambda > 0.0 && args.lambda.is_finite()) || args.degree == 0 || args.degree > 9 {
        anyhow::bail!("--lambda must be positive and --degree between 1 and 9");
    }
    let case = PaperCase::from_name(&args.case).expect("clap checked the name");
    // The paper's own printer (Section IV), whatever the default profile is.
    let profile = Profile::paper_profile();
    let opts = CaseOptions {
        dwell_s: args.dwell_s,
        lead_s: args.lead_s,
        ts_s: profile.sample_time_s,
    };
    let r = reference(case, opts);
    let fbf = FbfConfig {
        degree: args.degree,
        ..FbfConfig::default()
    };
    let paper = HybridConfig {
        lambda: args.lambda,
        ..HybridConfig::paper()
    };
    let improved_fbf = FbfConfig {
        degree: args.degree,
        ..HybridConfig::improved_fbf()
    };
    let axis = &profile.axes.x;
    let ts = profile.sample_time_s;
    let sim = SimOptions::default();
    let controllers = [
        Controller::Fbs(fbf),
        Controller::Hybrid(fbf, paper),
        Controller::Hybrid(improved_fbf, HybridConfig::improved()),
    ];
    let r_ref = &r;
    let runs: Vec<AxisRun> = std::thread::scope(|s| {
        let handles: Vec<_> = controllers
            .iter()
            .map(|&c| s.spawn(move || run_axis(r_ref, &axis.model, axis, ts, c, sim)))
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("controller thread"))
            .collect::<Result<_, _>>()
    })?;
    let [standard, hybrid, improved] = [&runs[0], &runs[1], &runs[2]];
    let (s_rms, s_max) = standard.error_um(&r);
    let (h_rms, h_max) = hybrid.error_um(&r);
    let (i_rms, i_max) = improved.error_um(&r);
    let published = match case {
        PaperCase::Staircase => Published {
            standard_rms_um: 20.3,
            hybrid_rms_um: 7.0,
            reduction_pct: 65.4,
        },
        PaperCase::Spiral => Published {
            standard_rms_um: 16.8,
            hybrid_rms_um: 6.1,
            reduction_pct: 63.8,
        },
    };
    let result = PaperJson {
        case: case.name(),
        standard_rms_um: s_rms,
        hybrid_rms_um: h_rms,
        reduction_pct: 100.0 * (1.0 - h_rms / s_rms),
        standard_max_um: s_max,
        hybrid_max_um: h_max,
        improved: Improved {
            hybrid_rms_um: i_rms,
            hybrid_max_um: i_max,
            reduction_pct: 100.0 * (1.0 - i_rms / s_rms),
            batches_worse_than_standard: worse_batches(&r, &standard.output, &improved.output),
        },
        paper: published,
        samples: r.len(),
        settings: Settings {
            ts_s: ts,
            dwell_s: args.dwell_s,
            lead_s: args.lead_s,
            degree: fbf.degree,
            knot_spacing: fbf.knot_spacing,
            window: fbf.window,
            batch: fbf.batch,
            q: paper.q,
            p: paper.p,
            lambda: paper.lambda,
            warmup_batches: 5,
        },
    };
    if let Some(path) = &args.out {
        let mut f = AtomicFile::create(path)?;
        writeln!(f, "t_s,ref_mm,standard_cmd_mm,standard_sim_mm,hybrid_cmd_mm,hybrid_sim_mm,improved_cmd_mm,improved_sim_mm")?;
        for (k, rk) in r.iter().enumerate() {
            writeln!(
                f,
                "{:.6},{:.9},{:.9},{:.9},{:.9},{:.9},{:.9},{:.9}",
                k as f64 * ts,
                rk,
                standard.command[k],
                standard.output[k],
                hybrid.command[k],
                hybrid.output[k],
                improved.command[k],
                improved.output[k]
            )?;
        }
        f.commit()?;
    }
    if let Some(path) = &args.svg {
        let err = |run: &AxisRun| -> Vec<f64> {
            r.iter()
                .zip(&run.output)
                .map(|(a, b)| (a - b) * 1e3)
                .collect()
        };
        let (es, eh, ei) = (err(standard), err(hybrid), err(improved));
        let l_std = format!("standard FBF (RMS {s_rms:.1} µm)");
        let l_hyb = format!("hybrid FBF, paper (RMS {h_rms:.1} µm)");
        let l_imp = format!("hybrid FBF, improved (RMS {i_rms:.1} µm)");
        let svg = tracking_svg(
            &format!(
                "Paper Section IV, {}: tracking error on the virtual printer",
                case.name()
            ),
            ts,
            &r,
            &[
                Series {
                    label: &l_std,
                    error_um: &es,
                },
                Series {
                    label: &l_hyb,
                    error_um: &eh,
                },
                Series {
                    label: &l_imp,
                    error_um: &ei,
                },
            ],
        )
        .map_err(|e| anyhow::anyhow!("drawing the plot: {e}"))?;
        let mut f = AtomicFile::create(path)?;
        f.write_all(svg.as_bytes())?;
        f.commit()?;
    }
    match &args.json {
        Some(path) => write_text(path, &serde_json::to_string_pretty(&result)?),
        None => {
            let mut out = std::io::stdout().lock();
            writeln!(
                out,
                "paper case {} ({} samples at {} ms):",
                case.name(),
                r.len(),
                ts * 1e3
            )?;
            writeln!(
                out,
                "  {:<24} {:>10} {:>10} {:>10}",
                "controller", "RMS µm", "max µm", "reduction"
            )?;
            writeln!(
                out,
                "  {:<24} {:>10.2} {:>10.1} {:>10}",
                "standard FBF", s_rms, s_max, ""
            )?;
            writeln!(
                out,
                "  {:<24} {:>10.2} {:>10.1} {:>9.1}%",
                "hybrid FBF (paper)", h_rms, h_max, result.reduction_pct
            )?;
            writeln!(
                out,
                "  {:<24} {:>10.2} {:>10.1} {:>9.1}%",
                "hybrid FBF (improved)", i_rms, i_max, result.improved.reduction_pct
            )?;
            writeln!(
                out,
                "  published: standard {:.1} µm, hybrid {:.1} µm, reduction {:.1}%",
                result.paper.standard_rms_um,
                result.paper.hybrid_rms_um,
                result.paper.reduction_pct
            )?;
            out.flush()?;
            Ok(())
        }
    }
}
