//! `hfbf-gcode verify FILE.gcode [--profile P.json] [--original IN.gcode] [--json[=FILE]]` — would the firmware run
//! this file as written? (the checks of [`crate::verify`]).

use std::collections::HashSet;
use std::io::BufReader;
use std::path::PathBuf;

use clap::Args;
use serde::Serialize;

use super::output::{open_input, plan_error, render_at, write_text};
use crate::gcode::LineReader;
use crate::verify::{self, Severity, VerifyReport};

#[derive(Debug, Args)]
pub struct VerifyArgs {
    /// G-code file to check.
    input: PathBuf,
    /// Machine profile: nozzle, filament and extruder limits (`extruder`), travel range
    /// (`limits.position_min_mm`/`position_max_mm`), feed limits, firmware flavor
    /// [default: the embedded generic-printer].
    #[arg(long, value_name = "P.json")]
    profile: Option<PathBuf>,
    /// The file INPUT was shaped from: a line the firmware would slow down (not refuse)
    /// that is copied unchanged from it (or, for a zero-length G0/G1, without its X/Y
    /// words) is tolerated, since the original runs it the same way (the main job checks
    /// its output so).
    #[arg(long, value_name = "ORIGINAL.gcode")]
    original: Option<PathBuf>,
    /// Print the report as JSON (to stdout, or to FILE with --json=FILE).
    #[arg(long, value_name = "FILE", num_args = 0..=1, default_missing_value = "-")]
    json: Option<PathBuf>,
    /// Only the summary line, not every violation.
    #[arg(long, short)]
    quiet: bool,
}

#[derive(Serialize)]
struct VerifyJson<'a> {
    input: String,
    passed: bool,
    #[serde(flatten)]
    report: &'a VerifyReport,
}

pub fn run(args: VerifyArgs) -> anyhow::Result<()> {
    let profile = super::load_profile(args.profile.as_deref())?;
    let original: HashSet<Vec<u8>> = match &args.original {
        Some(path) => {
            let mut reader = LineReader::new(BufReader::with_capacity(1 << 16, open_input(path)?));
            let mut lines = HashSet::new();
            while let Some((_, bytes, _)) = reader
                .next_line()
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?
            {
                lines.insert(bytes.to_vec());
                // A zero-length G0/G1 is written without its X/Y words (the head stays
                // where the shaped command holds it): the same move for the firmware.
                lines.insert(crate::shape::without_xy_words(bytes).into_owned());
            }
            lines
        }
        None => HashSet::new(),
    };
    let file = open_input(&args.input)?;
    let report = verify::verify_reader(BufReader::with_capacity(1 << 16, file), &profile, |v| {
        v.severity == Severity::Refused || !original.contains(v.text.as_bytes())
    })
    .map_err(|e| plan_error(&args.input, e))?;
    if !args.quiet {
        for v in &report.violations {
            let what = match v.severity {
                Severity::Refused => "refused",
                Severity::Stretched => "stretched",
            };
            eprintln!(
                "{}",
                render_at(
                    &args.input,
                    v.line,
                    v.column,
                    &format!("{} ({what}): {}", v.rule.name(), v.message),
                    &v.text
                )
            );
        }
        let shown = report.violations.len() as u64;
        let total = report.refused + report.stretched;
        if total > shown {
            eprintln!("… and {} more", total - shown);
        }
    }
    let summary = format!(
        "{}: {} lines, {} moves: {} refused, {} stretched{} ({})",
        args.input.display(),
        report.lines,
        report.moves,
        report.refused,
        report.stretched,
        if report.tolerated > 0 {
            format!(", {} stretched as in the original", report.tolerated)
        } else {
            String::new()
        },
        if report.passed() { "passed" } else { "FAILED" }
    );
    match &args.json {
        Some(path) => {
            let json = VerifyJson {
                input: args.input.display().to_string(),
                passed: report.passed(),
                report: &report,
            };
            let text = serde_json::to_string_pretty(&json)? + "\n";
            if path.as_os_str() == "-" {
                print!("{text}");
            } else {
                super::output::ensure_report_path(path, &args.input)?;
                write_text(path, &text)?;
                eprintln!("{summary}");
            }
        }
        None => println!("{summary}"),
    }
    if report.passed() {
        Ok(())
    } else {
        Err(anyhow::anyhow!(
            "{} would not run as written: {} refused, {} stretched line(s)",
            args.input.display(),
            report.refused,
            report.stretched
        ))
    }
}
