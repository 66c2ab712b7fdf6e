//! `hfbf-gcode plan INPUT.gcode [--profile P.json] [--csv traj.csv] [--json[=FILE]]`

use std::io::{BufReader, Write};
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use serde::Serialize;

use super::output::{ensure_not_input, open_input, plan_error, write_text, AtomicFile};
use crate::plan::{self, PlanSummary, Sample};
use crate::report::TrajectoryCsv;

#[derive(Debug, Args)]
pub struct PlanArgs {
    /// G-code file to plan.
    input: PathBuf,
    /// Machine profile (JSON, CONTRACTS §2) [default: the embedded generic-printer].
    #[arg(long, value_name = "P.json")]
    profile: Option<PathBuf>,
    /// Write the sampled trajectory (t_s,x_mm,y_mm,z_mm,e_mm,line; one row per Ts; `-` for stdout).
    #[arg(long, value_name = "traj.csv")]
    csv: Option<PathBuf>,
    /// Print the summary as JSON (to stdout, or to FILE with --json=FILE).
    #[arg(long, value_name = "FILE", num_args = 0..=1, default_missing_value = "-")]
    json: Option<PathBuf>,
    /// Motion law: `profile` (the profile's `planner.motion_law`), `scurve` (jerk-limited),
    /// `firmware` (the profile's firmware: Klipper or Marlin constant acceleration, its
    /// look-ahead and junction rules), `firmware-batch` (Klipper with its host fed as in
    /// batch mode, `klippy.py -i FILE`: look-ahead stalls included).
    #[arg(long, value_name = "LAW", default_value = "profile")]
    motion_law: LawArg,
    /// No warnings on stderr.
    #[arg(long, short)]
    quiet: bool,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum LawArg {
    Profile,
    Scurve,
    Firmware,
    FirmwareBatch,
}

impl LawArg {
    fn law(self, p: &crate::profile::Profile) -> plan::Law {
        use plan::firmware::HostTiming;
        match self {
            LawArg::Profile => plan::Law::of_profile(p),
            LawArg::Scurve => plan::Law::SCurve,
            LawArg::Firmware => plan::Law::firmware(p, HostTiming::Ideal),
            LawArg::FirmwareBatch => plan::Law::firmware(p, HostTiming::Batch),
        }
    }
}

#[derive(Serialize)]
struct PlanJson<'a> {
    input: String,
    #[serde(flatten)]
    summary: &'a PlanSummary,
}

pub fn run(args: PlanArgs) -> anyhow::Result<()> {
    let csv_to_stdout = args.csv.as_deref() == Some(Path::new("-"));
    if csv_to_stdout && args.json.as_deref() == Some(Path::new("-")) {
        anyhow::bail!(
            "--csv - and --json both write to stdout: give one of them a file (--json=FILE)"
        );
    }
    let profile = super::load_profile(args.profile.as_deref())?;
    let law = args.motion_law.law(&profile);
    let file = open_input(&args.input)?;
    let input = BufReader::with_capacity(1 << 16, file);
    let summary = match &args.csv {
        Some(path) if path == Path::new("-") => {
            let stdout = std::io::stdout().lock();
            let mut csv = TrajectoryCsv::new(std::io::BufWriter::with_capacity(1 << 16, stdout))?;
            let summary = plan::plan_reader_with(input, &profile, law, plan::Lend(&mut csv))
                .map_err(|e| plan_error(&args.input, e))?;
            csv.finish()?;
            summary
        }
        Some(path) => {
            ensure_not_input(path, &args.input)?;
            let mut csv = TrajectoryCsv::new(AtomicFile::create(path)?)
                .with_context(|| format!("writing {}", path.display()))?;
            let summary = plan::plan_reader_with(input, &profile, law, plan::Lend(&mut csv))
                .map_err(|e| plan_error(&args.input, e))?;
            csv.finish()
                .with_context(|| format!("writing {}", path.display()))?
                .commit()?;
            summary
        }
        None => plan::plan_reader_with(input, &profile, law, |_: &Sample| Ok(()))
            .map_err(|e| plan_error(&args.input, e))?,
    };
    if !args.quiet {
        for w in &summary.warnings {
            eprintln!("warning: {}: {w}", args.input.display());
        }
    }
    match &args.json {
        Some(path) => {
            super::output::ensure_report_path(path, &args.input)?;
            let json = PlanJson {
                input: args.input.display().to_string(),
                summary: &summary,
            };
            write_text(path, &serde_json::to_string_pretty(&json)?)
        }
        None => {
            let mut out = std::io::stdout().lock();
            writeln!(
                out,
                "{}",
                human(&args.input.display().to_string(), &summary)
            )?;
            out.flush()?;
            Ok(())
        }
    }
}

/// `1h 2m 3.4s`.
pub fn hms(seconds: f64) -> String {
    let total = seconds.max(0.0);
    let h = (total / 3600.0).floor();
    let m = ((total - h * 3600.0) / 60.0).floor();
    let s = total - h * 3600.0 - m * 60.0;
    if h > 0.0 {
        format!("{h:.0}h {m:.0}m {s:.1}s")
    } else if m > 0.0 {
        format!("{m:.0}m {s:.1}s")
    } else {
        format!("{s:.3}s")
    }
}

fn human(name: &str, s: &PlanSummary) -> String {
    let mut t = format!(
        "{name}: planned {} with profile {}",
        hms(s.duration_s),
        s.profile
    );
    if let Some(est) = s.slicer_estimate_s {
        t += &format!(
            " (slicer estimate {}{})",
            hms(est),
            s.slicer
                .as_ref()
                .map(|n| format!(", {n}"))
                .unwrap_or_default()
        );
    }
    t += &format!(
        "\n  {} moves, {} segments ({} arc chords from {} arcs), {} samples every {} ms",
        s.moves,
        s.segments.total,
        s.segments.arc_chords,
        s.arcs,
        s.samples,
        s.sample_time_s * 1e3
    );
    t += &format!(
        "\n  distance: {:.1} mm printing, {:.1} mm travel; extruder {:.1} mm",
        s.print_distance_mm, s.travel_distance_mm, s.extruded_mm
    );
    for (axis, p) in &s.peaks {
        t += &format!(
            "\n  {axis}: peak {:.1} mm/s, {:.0} mm/s², {:.3e} mm/s³; corner step {:.2} mm/s",
            p.velocity_mm_s, p.acceleration_mm_s2, p.jerk_mm_s3, p.corner_velocity_step_mm_s
        );
    }
    if !s.stops.is_empty() {
        let stops: Vec<String> = s.stops.iter().map(|(k, v)| format!("{k} {v}")).collect();
        t += &format!("\n  stops: {}", stops.join(", "));
    }
    t
}
