//! `hfbf-gcode calibrate gen|fit`: the calibration program and the identification of each
//! axis from a recording of it (CONTRACTS §6; [`crate::calib`]).

use std::path::PathBuf;

use clap::{Args, Subcommand, ValueEnum};

use super::output::{ensure_not_input, write_text, AtomicFile};
use crate::calib::data::KlipperTest;
use crate::calib::gen::{calibration_program, GenOptions};
use crate::calib::run::{fit_recording, fitted_profile, CommandSource, FitOptions};

#[derive(Debug, Args)]
pub struct CalibrateArgs {
    #[command(subcommand)]
    command: CalibrateCommand,
}

#[derive(Debug, Subcommand)]
enum CalibrateCommand {
    /// Write the calibration motion program (G-code) for a profile.
    Gen(GenArgs),
    /// Identify each recorded axis and write the fitted profile.
    Fit(FitArgs),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum AxisArg {
    X,
    Y,
    Both,
}

#[derive(Debug, Args)]
struct GenArgs {
    /// Base profile: limits and travel range (`limits.position_min_mm`/`position_max_mm`).
    #[arg(long, value_name = "BASE.json")]
    profile: PathBuf,
    /// Output G-code.
    #[arg(short, long, value_name = "CALIB.gcode")]
    output: PathBuf,
    /// Which axes to identify.
    #[arg(long, value_enum, default_value = "both")]
    axis: AxisArg,
    /// Lowest swept frequency (Hz).
    #[arg(long, default_value_t = 5.0)]
    freq_start: f64,
    /// Highest swept frequency (Hz).
    #[arg(long, default_value_t = 135.0)]
    freq_end: f64,
    /// Pulse acceleration per Hz (mm/s² per Hz), capped at the axis limit.
    #[arg(long, default_value_t = 60.0)]
    accel_per_hz: f64,
    /// Sweep rate (Hz per second).
    #[arg(long, default_value_t = 1.0)]
    hz_per_sec: f64,
}

#[derive(Debug, Args)]
struct FitArgs {
    /// Recording: CONTRACTS §4 CSV, or a Klipper raw accelerometer file.
    #[arg(long, value_name = "R.csv")]
    recording: PathBuf,
    /// Base profile (its masses are kept).
    #[arg(long, value_name = "BASE.json")]
    profile: PathBuf,
    /// Fitted profile to write.
    #[arg(short, long, value_name = "FITTED.json")]
    output: PathBuf,
    /// Only this axis (a Klipper raw file: the axis that moved, unless its name says).
    #[arg(long, value_enum)]
    axis: Option<AxisArg>,
    /// For a Klipper raw file logged while printing: the G-code that was printed (its
    /// planned motion is the command).
    #[arg(long, value_name = "PRINTED.gcode")]
    gcode: Option<PathBuf>,
    /// Print the report as JSON (to stdout, or to FILE with --json=FILE).
    #[arg(long, value_name = "FILE", num_args = 0..=1, default_missing_value = "-")]
    json: Option<PathBuf>,
    /// Write the report as an HTML page with plots.
    #[arg(long, value_name = "FIT.html")]
    html: Option<PathBuf>,
    /// Klipper test: FREQ_START (Hz).
    #[arg(long, default_value_t = 5.0)]
    klipper_freq_start: f64,
    /// Klipper test: FREQ_END (Hz).
    #[arg(long, default_value_t = 135.0)]
    klipper_freq_end: f64,
    /// Klipper test: ACCEL_PER_HZ.
    #[arg(long, default_value_t = 60.0)]
    klipper_accel_per_hz: f64,
    /// Klipper test: HZ_PER_SEC.
    #[arg(long, default_value_t = 1.0)]
    klipper_hz_per_sec: f64,
    /// Klipper test: SWEEPING_ACCEL (mm/s²).
    #[arg(long, default_value_t = 400.0)]
    klipper_sweeping_accel: f64,
    /// Klipper test: SWEEPING_PERIOD (s; 0 for the pulse-only test of older Klipper).
    #[arg(long, default_value_t = 1.2)]
    klipper_sweeping_period: f64,
    /// The printer's max_accel, with which Klipper's test stops (mm/s²).
    #[arg(long, default_value_t = 5000.0)]
    klipper_max_accel: f64,
    /// No summary on stderr.
    #[arg(long, short)]
    quiet: bool,
}

pub fn run(args: CalibrateArgs) -> anyhow::Result<()> {
    match args.command {
        CalibrateCommand::Gen(a) => gen(a),
        CalibrateCommand::Fit(a) => fit(a),
    }
}

fn gen(a: GenArgs) -> anyhow::Result<()> {
    let profile = crate::profile::Profile::from_file(&a.profile)?;
    let o = GenOptions {
        axes: match a.axis {
            AxisArg::X => [true, false],
            AxisArg::Y => [false, true],
            AxisArg::Both => [true, true],
        },
        freq_start_hz: a.freq_start,
        freq_end_hz: a.freq_end,
        accel_per_hz: a.accel_per_hz,
        hz_per_s: a.hz_per_sec,
    };
    let text = calibration_program(&profile, &o).map_err(|e| anyhow::anyhow!("{e}"))?;
    // The program must pass the firmware's own checks before it is written.
    let r = crate::verify::verify_reader(text.as_bytes(), &profile, |_| true).map_err(|e| {
        anyhow::anyhow!("internal error: the calibration program does not parse: {e}")
    })?;
    if let Some(v) = r.violations.first() {
        anyhow::bail!(
            "internal error: the calibration program breaks the firmware's rule {} at line {}: {}",
            v.rule.name(),
            v.line,
            v.message
        );
    }
    let mut out = AtomicFile::create(&a.output)?;
    std::io::Write::write_all(&mut out, text.as_bytes())?;
    out.commit()
}

fn fit(a: FitArgs) -> anyhow::Result<()> {
    let base_text = std::fs::read_to_string(&a.profile)
        .map_err(|e| anyhow::anyhow!("{}: cannot read: {e}", a.profile.display()))?;
    let profile = crate::profile::Profile::from_json_str(&base_text, &a.profile)?;
    ensure_not_input(&a.output, &a.recording)?;
    ensure_not_input(&a.output, &a.profile)?;
    let command = match &a.gcode {
        Some(g) => CommandSource::Gcode(
            std::fs::read(g).map_err(|e| anyhow::anyhow!("{}: cannot read: {e}", g.display()))?,
        ),
        None => CommandSource::KlipperTest(KlipperTest {
            freq_start_hz: a.klipper_freq_start,
            freq_end_hz: a.klipper_freq_end,
            accel_per_hz: a.klipper_accel_per_hz,
            hz_per_s: a.klipper_hz_per_sec,
            sweeping_accel_mm_s2: a.klipper_sweeping_accel,
            sweeping_period_s: a.klipper_sweeping_period,
            max_accel_mm_s2: a.klipper_max_accel,
        }),
    };
    let axis = match a.axis {
        Some(AxisArg::X) => Some(0),
        Some(AxisArg::Y) => Some(1),
        _ => None,
    };
    let report = fit_recording(&a.recording, &profile, &FitOptions { axis, command })
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let base: serde_json::Value = serde_json::from_str(&base_text)?;
    let fitted = fitted_profile(&base, &report);
    // The fitted profile must read back as a valid profile.
    let text = serde_json::to_string_pretty(&fitted)? + "\n";
    crate::profile::Profile::from_json_str(&text, &a.output)?;
    if let Some(h) = &a.html {
        ensure_not_input(h, &a.recording)?;
        write_text(h, &crate::report::calib_html::page(&report))?;
    }
    let mut out = AtomicFile::create(&a.output)?;
    std::io::Write::write_all(&mut out, text.as_bytes())?;
    out.commit()?;
    if let Some(path) = &a.json {
        let mut axes = serde_json::Map::new();
        for r in &report.axes {
            axes.insert(r.axis.to_string(), serde_json::to_value(r)?);
        }
        let json = serde_json::json!({
            "recording": report.recording,
            "format": report.format,
            "fitted_profile": a.output.display().to_string(),
            "axes": axes,
            "skipped": report.skipped,
        });
        let text = serde_json::to_string_pretty(&json)? + "\n";
        if path.as_os_str() == "-" {
            print!("{text}");
        } else {
            write_text(path, &text)?;
        }
    }
    if !a.quiet {
        for s in &report.skipped {
            eprintln!("warning: not identified: {s}");
        }
        for r in &report.axes {
            eprintln!(
                "{}: f = {:.2} ± {:.2} Hz, ζ = {:.4} ± {:.4}, friction {:.0} mN, VAF {:.2} %{}",
                r.axis,
                r.frequency_hz,
                r.frequency_se_hz,
                r.damping_ratio,
                r.damping_ratio_se,
                r.friction_mn,
                r.variance_accounted_pct,
                r.klipper_psd_peak_hz
                    .map(|k| format!(" (Klipper's PSD peak: {k:.1} Hz)"))
                    .unwrap_or_default()
            );
        }
    }
    Ok(())
}
