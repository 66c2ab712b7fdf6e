//! `hfbf-gcode diagnose --profile P.json --recording R.csv [--gcode PRINTED.gcode]
//! [--json[=FILE]] [--html D.html] [--write-profile OUT.json]`: where the profile's
//! simulation and a recording disagree, which missing physics explains it, and how much
//! better the model gets with it (CONTRACTS §6; [`crate::diag`]).

use std::path::PathBuf;

use clap::{Args, ValueEnum};

use super::output::{ensure_not_input, write_text, AtomicFile};
use crate::diag::load::{load, Prefer};
use crate::diag::{diagnose, profile_with_findings};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum ChannelArg {
    Pos,
    Acc,
}

#[derive(Debug, Args)]
pub struct DiagnoseArgs {
    /// The profile whose simulation is compared with the recording.
    #[arg(long, value_name = "P.json")]
    profile: PathBuf,
    /// Recording: CONTRACTS §4 CSV, or a Klipper raw accelerometer file (with --gcode).
    #[arg(long, value_name = "R.csv")]
    recording: PathBuf,
    /// For a Klipper raw file: the G-code that was printed (its planned motion is the
    /// command).
    #[arg(long, value_name = "PRINTED.gcode")]
    gcode: Option<PathBuf>,
    /// Channel compared when the recording has both [default: acc].
    #[arg(long, value_enum)]
    channel: Option<ChannelArg>,
    /// Print the diagnosis as JSON (to stdout, or to FILE with --json=FILE).
    #[arg(long, value_name = "FILE", num_args = 0..=1, default_missing_value = "-")]
    json: Option<PathBuf>,
    /// Write an HTML page: measured vs simulated before and after, mismatch windows marked.
    #[arg(long, value_name = "D.html")]
    html: Option<PathBuf>,
    /// Write the profile with the findings added to its axes' effects.
    #[arg(long, value_name = "OUT.json")]
    write_profile: Option<PathBuf>,
    /// No summary on stderr.
    #[arg(long, short)]
    quiet: bool,
}

pub fn run(a: DiagnoseArgs) -> anyhow::Result<()> {
    let base_text = std::fs::read_to_string(&a.profile)
        .map_err(|e| anyhow::anyhow!("{}: cannot read: {e}", a.profile.display()))?;
    let profile = crate::profile::Profile::from_json_str(&base_text, &a.profile)?;
    for out in [&a.write_profile, &a.html, &a.json].into_iter().flatten() {
        if out.as_os_str() != "-" {
            ensure_not_input(out, &a.recording)?;
            ensure_not_input(out, &a.profile)?;
            if let Some(g) = &a.gcode {
                ensure_not_input(out, g)?;
            }
        }
    }
    let gcode = match &a.gcode {
        Some(g) => Some(
            std::fs::read(g).map_err(|e| anyhow::anyhow!("{}: cannot read: {e}", g.display()))?,
        ),
        None => None,
    };
    let prefer = match a.channel {
        Some(ChannelArg::Pos) => Prefer::Position,
        _ => Prefer::Acceleration,
    };
    let data = load(&a.recording, &profile, gcode.as_deref(), prefer)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let d = diagnose(&data, &profile).map_err(|e| anyhow::anyhow!("{e}"))?;
    if let Some(path) = &a.write_profile {
        let base: serde_json::Value = serde_json::from_str(&base_text)?;
        let text = serde_json::to_string_pretty(&profile_with_findings(&base, &d))? + "\n";
        // What is written must read back as a valid profile.
        crate::profile::Profile::from_json_str(&text, path)?;
        let mut out = AtomicFile::create(path)?;
        std::io::Write::write_all(&mut out, text.as_bytes())?;
        out.commit()?;
    }
    if let Some(h) = &a.html {
        write_text(h, &crate::report::diag_html::page(&d))?;
    }
    if let Some(path) = &a.json {
        let text = serde_json::to_string_pretty(&d)? + "\n";
        write_text(path, &text)?;
    }
    if !a.quiet {
        for ax in &d.axes {
            eprintln!(
                "{} ({}): residual RMS {:.4} → {:.4}, noise floor {:.4}; {} finding(s)",
                ax.axis,
                ax.channel,
                ax.residual_rms_before,
                ax.residual_rms_after,
                ax.noise_rms,
                ax.findings.len()
            );
            for f in &ax.findings {
                eprintln!(
                    "  {} {}: held-out RMS {:.4} → {:.4}",
                    f.effect, f.parameters, f.validation_rms_before, f.validation_rms_after
                );
            }
        }
    }
    Ok(())
}
