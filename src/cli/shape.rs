//! The main job: `hfbf-gcode INPUT.gcode -o SHAPED.gcode [options]` (or `--in-place`),
//! and `hfbf-gcode shape FILES… --out-dir DIR` for many files on every core.

use std::io::{BufReader, IsTerminal, Seek, Write};
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use rayon::prelude::*;
use serde::Serialize;

use super::output::{
    ensure_not_input, ensure_report_path, open_input, plan_error, write_text, AtomicFile,
};
use crate::control::track::Controller;
use crate::io::recording::{Channels, RecordingReader, Row};
use crate::model::SimOptions;
use crate::plan::firmware::{HostStats, HostTiming};
use crate::plan::Law;
use crate::profile::Profile;
use crate::report::sim::{
    firmware_shaper_peer, profile_firmware_shapers, simulate_as_written, simulate_commands,
    simulate_original, simulate_pair, PeerReport, ReportError, RunReport,
};
use crate::shape::{ErrorByCause, ShapeError, ShapeOptions, ShapeStats};
use crate::verify::{self, Severity};

/// Options shared by every shaping command.
#[derive(Debug, Args, Clone)]
pub struct ShapeSettings {
    /// Machine profile [default: the embedded generic-printer, a plausible uncalibrated
    /// printer; required with --in-place].
    #[arg(long, value_name = "P.json")]
    pub profile: Option<PathBuf>,
    /// Profile whose effects are the virtual printer the hybrid controller learns from and
    /// the report simulates [default: the --profile].
    #[arg(long, value_name = "PLANT.json")]
    pub plant: Option<PathBuf>,
    /// Controller of both axes.
    #[arg(long, value_name = "C", default_value = "hybrid",
          value_parser = clap::builder::PossibleValuesParser::new(Controller::names()))]
    pub controller: String,
    /// Train the hybrid controller on this recording of a real (or simulated) run first
    /// (CONTRACTS §4, or a Klipper raw accelerometer file logged while printing), then
    /// shape on its own predictions, without a virtual printer.
    #[arg(long, value_name = "R.csv")]
    pub recording: Option<PathBuf>,
    /// For a Klipper raw --recording: the G-code that was printed while it was logged
    /// (its planned motion is the command; the clock offset and the sensor's rotation are
    /// found from the data) [default: the input G-code].
    #[arg(long, value_name = "PRINTED.gcode", requires = "recording")]
    pub recording_gcode: Option<PathBuf>,
    /// Safety limit: largest distance the shaped command may be from the planned path (mm).
    /// A hybrid run that exceeds it is redone with fbs (and says so). Legitimate
    /// compensation of static errors reached 3.4 mm on the shared real files.
    #[arg(long, value_name = "MM", default_value_t = 5.0)]
    pub max_deviation: f64,
    /// Largest distance between the emitted segments and the shaped command (mm); the
    /// firmware's byte budget widens it where the command is dense.
    #[arg(long, value_name = "MM", default_value_t = crate::shape::DEFAULT_TOLERANCE_MM)]
    pub tolerance: f64,
    /// Rest the x/y command gets to settle before a retraction, unretraction, prime or z
    /// move where the path has just stopped (ms): the firmware keeps x/y still during such
    /// a move, and the controllers plan the command to stand still there. Extra print time,
    /// at most 1 % of it. [default: a quarter of the slower axis' mode period, 5 to 20 ms]
    #[arg(long, value_name = "MS")]
    pub hold_rest_ms: Option<f64>,
    /// The firmware's own input shaper (the profile's firmware.input_shaper): `off`
    /// switches it off for the shaped motion and restores it at the end (the shaped
    /// command is the shaping: shaped twice, the compensation is undone); `keep` leaves
    /// it on, and the controllers and the report include it.
    #[arg(long, value_name = "MODE", default_value = "off",
          value_parser = clap::builder::PossibleValuesParser::new(["off", "keep"]))]
    pub firmware_shaper: String,
    /// No progress bar and no warnings on stderr.
    #[arg(short, long)]
    pub quiet: bool,
}

/// `hfbf-gcode INPUT.gcode -o SHAPED.gcode`.
#[derive(Debug, Args, Clone)]
pub struct MainArgs {
    /// G-code file to shape.
    #[arg(value_name = "INPUT.gcode")]
    pub input: Option<PathBuf>,
    /// Where to write the shaped G-code.
    #[arg(short, long, value_name = "SHAPED.gcode", conflicts_with = "in_place")]
    pub output: Option<PathBuf>,
    /// Replace INPUT with the shaped file (atomically), as slicer post-processing expects.
    /// Needs --profile: the embedded default is not a calibration of your printer.
    #[arg(long)]
    pub in_place: bool,
    /// Write the simulated error report as JSON.
    #[arg(long, value_name = "R.json")]
    pub report: Option<PathBuf>,
    /// Write the report as one self-contained HTML page with plots.
    #[arg(long, value_name = "R.html")]
    pub html: Option<PathBuf>,
    /// Also report every other controller side by side (slower).
    #[arg(long)]
    pub compare: bool,
    #[command(flatten)]
    pub settings: ShapeSettings,
}

/// `hfbf-gcode shape FILES… --out-dir DIR`.
#[derive(Debug, Args)]
pub struct ShapeManyArgs {
    /// G-code files.
    #[arg(value_name = "FILE.gcode", required = true)]
    files: Vec<PathBuf>,
    /// Directory for the shaped files (same names) and, with --report, `<name>.report.json`.
    #[arg(long, value_name = "DIR")]
    out_dir: PathBuf,
    /// Write a report per file.
    #[arg(long)]
    report: bool,
    #[command(flatten)]
    settings: ShapeSettings,
}

/// The report of CONTRACTS §6, with more.
#[derive(Debug, Clone, Serialize)]
pub struct ShapeReport {
    pub controller: String,
    pub duration_s: Durations,
    pub print_time_change_pct: f64,
    pub original: RunReport,
    pub shaped: RunReport,
    pub segments: ShapeStats,
    /// How the printer's own firmware runs both files.
    pub firmware: FirmwareTiming,
    /// The peer: the original with the firmware's own input shaper on, what the printer
    /// owner prints today, in the same simulation.
    pub firmware_shaper: PeerReport,
    /// The shaped file against that peer: contour error while printing.
    pub versus_firmware_shaper: VersusPeer,
    /// What the firmware's own shaper does to the shaped file in the simulation: `off`
    /// (the file turns it off), `kept` (`--firmware-shaper keep`: the controllers design
    /// through the profile's `firmware.input_shaper` and the virtual printer applies it to
    /// the shaped motion), `none` (kept, but the profile names no shaper) or
    /// `unknown` (the profile does not say; simulated without).
    pub shaped_file_firmware_shaper: String,
    /// Where the static offset the shaped command holds (`shaped.axes.*.static_offset`)
    /// comes from: the measured effects compensated, the recording trained on, or the
    /// printer given as `--plant`.
    pub static_offset_source: String,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub compare: Vec<CompareRow>,
    pub settings: ReportSettings,
}

/// Print times as the firmware runs the files (its motion law and, for Klipper, its
/// host's look-ahead flushes as in batch mode) beside the time the shaper intended.
#[derive(Debug, Clone, Serialize)]
pub struct FirmwareTiming {
    /// The firmware law (`klipper-batch`, `marlin`).
    pub law: &'static str,
    /// The original file (s).
    pub original_s: f64,
    /// The shaped file (s).
    pub shaped_s: f64,
    /// The shaped command's own duration: what the shaper meant the shaped file to take (s).
    pub command_s: f64,
    /// `shaped_s` against `command_s` (%): how faithfully the firmware runs the timing.
    pub shaped_vs_command_pct: f64,
    /// `shaped_s` against `original_s` (%).
    pub shaped_vs_original_pct: f64,
    /// Klipper's host on the original and on the shaped file (stalls, full stops).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub original_host: Option<HostStats>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shaped_host: Option<HostStats>,
}

/// The shaped file's contour error while printing against the peer's (ratios below 1: the
/// shaped file is better).
#[derive(Debug, Clone, Serialize)]
pub struct VersusPeer {
    /// Shaped RMS / peer RMS.
    pub contour_rms_ratio: f64,
    /// Shaped 99th percentile / peer 99th percentile.
    pub contour_p99_ratio: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Durations {
    pub original: f64,
    pub shaped: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct CompareRow {
    pub controller: String,
    pub duration_s: f64,
    pub axes: crate::report::sim::AxesErrors,
    pub plane: crate::report::sim::ErrorStats,
    /// Contour error while printing.
    pub contour: crate::report::contour::ContourStats,
}

#[derive(Debug, Clone, Serialize)]
pub struct ReportSettings {
    pub profile: String,
    pub plant: String,
    pub tolerance_mm: f64,
    pub sample_time_s: f64,
}

/// Everything a shaping run needs, resolved.
pub struct Job {
    pub model: Profile,
    /// The virtual printer the report simulates: `--plant`, or the profile with all its
    /// effects.
    pub plant: Profile,
    /// The virtual printer the hybrid controller learns from: `--plant`, or the profile
    /// with only the effects whose static forces a measurement saw
    /// ([`Profile::with_observable_effects`]).
    pub controller_plant: Profile,
    /// Where a static offset the shaping holds comes from, in words.
    pub static_source: String,
    /// Of the x and y axes.
    pub controller: [Controller; 2],
    pub controller_name: String,
    pub tolerance_mm: f64,
    pub quiet: bool,
    pub recording: Option<PathBuf>,
    /// A Klipper raw --recording, read and aligned with its printed G-code.
    pub klipper_log: Option<(Channels, Vec<Row>)>,
    pub max_deviation_mm: f64,
    /// Rest before holds (s), see [`crate::shape::ShapeOptions::settle_s`].
    pub settle_s: f64,
    /// The firmware's own input shaper.
    pub firmware_shaper: crate::shape::FirmwareShaperMode,
}

impl Job {
    /// `input`: the file being shaped (the default printed G-code of a Klipper log).
    pub fn from_settings(s: &ShapeSettings, input: Option<&Path>) -> anyhow::Result<Job> {
        let model = super::load_profile(s.profile.as_deref())?;
        let (plant, controller_plant, static_source) = match &s.plant {
            Some(p) => {
                let plant = Profile::from_file(p)?;
                let effects = plant.axes.x.effects.len() + plant.axes.y.effects.len();
                let what = if effects > 0 {
                    format!(
                        "the effects of --plant {} (given as the printer)",
                        p.display()
                    )
                } else {
                    "none: the printer (--plant) has no static force".into()
                };
                (plant.clone(), plant, what)
            }
            None => {
                let (observable, dropped) = model.with_observable_effects();
                if !dropped.is_empty() && !s.quiet {
                    eprintln!(
                        "note: no measurement saw the static forces of the profile's {}: simulated in the report, not compensated (fit them from a recording with a position channel, hfbf-gcode diagnose --write-profile, or give the printer as --plant to compensate them)",
                        dropped.join(", ")
                    );
                }
                let kept = model.observable_effects();
                let what = if kept.is_empty() {
                    "no static force (none measured): the offset is the command leading the axis through slow accelerations".into()
                } else {
                    format!("the profile's {kept}")
                };
                (model.clone(), observable, what)
            }
        };
        if !(s.max_deviation.is_finite() && s.max_deviation > 0.0) {
            anyhow::bail!(
                "--max-deviation must be a positive distance, got {}",
                s.max_deviation
            );
        }
        if !(s.tolerance.is_finite() && s.tolerance > 0.0 && s.tolerance <= 1.0) {
            anyhow::bail!(
                "--tolerance must be a positive distance up to 1 mm, got {}",
                s.tolerance
            );
        }
        if let Some(ms) = s.hold_rest_ms {
            if !(ms.is_finite() && (0.0..=1000.0).contains(&ms)) {
                anyhow::bail!("--hold-rest-ms must be from 0 to 1000 ms, got {ms}");
            }
        }
        let settle_s = s
            .hold_rest_ms
            .map_or_else(|| crate::shape::default_settle_s(&model), |ms| ms * 1e-3);
        let controller = Controller::for_printer(&s.controller, &model).expect("validated by clap");
        if s.recording.is_some() && !matches!(controller[0], Controller::Hybrid(..)) {
            anyhow::bail!(
                "--recording trains the hybrid controller; --controller {} does not learn",
                s.controller
            );
        }
        let klipper_log = match &s.recording {
            Some(path)
                if crate::calib::data::detect(path)? == crate::calib::data::Format::KlipperRaw =>
            {
                let printed = s.recording_gcode.as_deref().or(input).ok_or_else(|| {
                    anyhow::anyhow!("{}: a Klipper accelerometer log needs the G-code that was printed: give --recording-gcode", path.display())
                })?;
                Some(klipper_training_rows(path, printed, &model)?)
            }
            _ => None,
        };
        let static_source = match &s.recording {
            Some(r) => format!(
                "the recording {} (static errors learnt only from a position channel)",
                r.display()
            ),
            None => static_source,
        };
        Ok(Job {
            model,
            plant,
            controller_plant,
            static_source,
            controller,
            controller_name: s.controller.clone(),
            tolerance_mm: s.tolerance,
            quiet: s.quiet,
            recording: s.recording.clone(),
            klipper_log,
            max_deviation_mm: s.max_deviation,
            settle_s,
            firmware_shaper: if s.firmware_shaper == "keep" {
                crate::shape::FirmwareShaperMode::Keep
            } else {
                crate::shape::FirmwareShaperMode::Off
            },
        })
    }
}

/// Rows (t, cmd, acc) of a Klipper accelerometer log of a print, in the printer's axes,
/// with the printed G-code's planned motion on the log's clock
/// ([`crate::calib::run::aligned_print_log`]).
fn klipper_training_rows(
    log_path: &Path,
    printed: &Path,
    profile: &Profile,
) -> anyhow::Result<(Channels, Vec<Row>)> {
    let raw = crate::calib::data::read_klipper_raw(log_path)?;
    let gcode = std::fs::read(printed)
        .map_err(|e| anyhow::anyhow!("{}: cannot read: {e}", printed.display()))?;
    let (log, _) = crate::calib::run::aligned_print_log(&raw, profile, &gcode, true)
        .map_err(|e| anyhow::anyhow!("{}: {e}", log_path.display()))?;
    let t0 = log.clock.t_start_s;
    let rows = (0..log.cmd_mm[0].len())
        .map(|i| Row {
            t_s: t0 + i as f64 * log.ts_s,
            cmd: [log.cmd_mm[0][i], log.cmd_mm[1][i]],
            pos: [f64::NAN; 2],
            acc: [log.acc_mm_s2[0][i], log.acc_mm_s2[1][i]],
        })
        .collect();
    let channels = Channels {
        cmd: [true, true],
        pos: [false, false],
        acc: [true, true],
    };
    Ok((channels, rows))
}

fn map_shape_error(input: &Path, e: ShapeError) -> anyhow::Error {
    match e {
        ShapeError::Plan(p) => plan_error(input, p),
        ShapeError::Control(c) => anyhow::Error::new(c).context("cannot build the controller"),
        ShapeError::Io(io) => anyhow::Error::new(io).context("writing the shaped G-code"),
        ShapeError::Recording(r) => anyhow::Error::new(r),
        ShapeError::Diverged { .. } => anyhow::anyhow!("{}: {e}", input.display()),
    }
}

fn map_report_error(input: &Path, e: ReportError) -> anyhow::Error {
    match e {
        ReportError::Plan(p) => plan_error(input, p),
        other => anyhow::Error::new(other).context("simulating the report"),
    }
}

fn progress_bar(path: &Path, quiet: bool) -> Option<indicatif::ProgressBar> {
    if quiet || !std::io::stderr().is_terminal() {
        return None;
    }
    let len = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    let pb = indicatif::ProgressBar::new(len);
    pb.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {bytes}/{total_bytes} {eta}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    pb.set_message(path.display().to_string());
    Some(pb)
}

/// Lines of `input` that have a command (G/M/T codes, firmware macros).
fn count_commands(input: &Path) -> anyhow::Result<u64> {
    let mut reader = crate::gcode::LineReader::new(BufReader::new(open_input(input)?));
    let mut st = crate::gcode::Statement::default();
    let mut n = 0;
    while let Some((_, line, _)) = reader
        .next_line()
        .with_context(|| format!("reading {}", input.display()))?
    {
        if crate::gcode::lex_line(line, &mut st).is_ok() && st.command.is_some() {
            n += 1;
        }
    }
    Ok(n)
}

/// Shapes `input` into `dest` (atomically; `dest` may be `input` for in-place), and
/// returns the report when asked for one.
pub fn shape_file(
    job: &Job,
    input: &Path,
    dest: &Path,
    want_report: bool,
    compare: bool,
) -> anyhow::Result<(ShapeStats, Option<ShapeReport>)> {
    let ts = job.model.sample_time_s;
    let sim = SimOptions::default();
    // An input the firmware would refuse cannot be made to run by shaping it.
    let input_check = verify::verify_reader(
        BufReader::with_capacity(1 << 20, open_input(input)?),
        &job.model,
        |v| v.severity == Severity::Refused,
    )
    .map_err(|e| plan_error(input, e))?;
    if !input_check.passed() {
        return Err(firmware_failure(
            input,
            &input_check,
            "the input",
            "(if the printer allows it, say so in the profile's extruder or limits section)",
        ));
    }
    let mut out = AtomicFile::create(dest)?;
    let mut map = tempfile::tempfile().context("cannot create a temporary file")?;
    // The planned command beside its reference, for the report's error by cause.
    let mut trace = if want_report {
        Some(tempfile::tempfile().context("cannot create a temporary file")?)
    } else {
        None
    };
    let pb = progress_bar(input, job.quiet);
    let mut stats = if job.controller[0] == Controller::None {
        // Byte-identical: copy, after checking the input plans.
        let check = crate::plan::plan_reader(
            BufReader::new(open_input(input)?),
            &job.model,
            |_: &crate::plan::Sample| Ok(()),
        )
        .map_err(|e| plan_error(input, e))?;
        std::io::copy(&mut open_input(input)?, &mut out)
            .with_context(|| format!("writing {}", dest.display()))?;
        ShapeStats {
            lines_in: check.lines,
            lines_out: check.lines,
            original_duration_s: check.duration_s,
            max_segments_per_s: job.model.firmware.max_segments_per_s,
            ..ShapeStats::default()
        }
    } else {
        let recording = job.recording.clone();
        let attempt = |controllers: [Controller; 2],
                       out: &mut AtomicFile,
                       map: &mut std::fs::File,
                       trace: Option<&mut std::fs::File>|
         -> Result<ShapeStats, ShapeError> {
            let opts = ShapeOptions {
                controllers,
                tolerance_mm: job.tolerance_mm,
                sim,
                max_deviation_mm: job.max_deviation_mm,
                settle_s: job.settle_s,
                firmware_shaper: job.firmware_shaper,
            };
            let mut map_w = std::io::BufWriter::new(map);
            let mut trace_w = trace.map(std::io::BufWriter::new);
            let stats = crate::shape::shape_reader_traced(
                BufReader::with_capacity(1 << 20, std::fs::File::open(input)?),
                &job.model,
                &job.controller_plant,
                &opts,
                out,
                &mut map_w,
                trace_w.as_mut().map(|w| w as &mut dyn Write),
                |b| {
                    if let Some(pb) = &pb {
                        pb.set_position(b)
                    }
                },
                |shaper| match (&job.klipper_log, &recording) {
                    (Some((channels, rows)), _) => {
                        let mut it = rows.iter().copied();
                        Ok(Some(shaper.pretrain_rows(*channels, || Ok(it.next()))?))
                    }
                    (None, None) => Ok(None),
                    (None, Some(path)) => {
                        let mut rec = RecordingReader::open(path)?;
                        Ok(Some(shaper.pretrain(&mut rec)?))
                    }
                },
            )?;
            map_w.flush()?;
            if let Some(w) = &mut trace_w {
                w.flush()?;
            }
            Ok(stats)
        };
        let stats = match attempt(job.controller, &mut out, &mut map, trace.as_mut()) {
            Err(ShapeError::Diverged {
                line, deviation_mm, ..
            }) if matches!(job.controller[0], Controller::Hybrid(..)) => {
                // Never write a command that has left the path: start again with standard
                // FBF, which has no learnt model to go wrong.
                if !job.quiet {
                    eprintln!(
                        "warning: {}:{line}: the {} controller's command went {deviation_mm:.2} mm off the path (limit {} mm); shaping this file with fbs instead",
                        input.display(),
                        job.controller_name,
                        job.max_deviation_mm
                    );
                }
                out = AtomicFile::create(dest)?;
                map = tempfile::tempfile().context("cannot create a temporary file")?;
                if trace.is_some() {
                    trace = Some(tempfile::tempfile().context("cannot create a temporary file")?);
                }
                let mut s = attempt(
                    Controller::for_printer("fbs", &job.model).expect("known"),
                    &mut out,
                    &mut map,
                    trace.as_mut(),
                )
                .map_err(|e| map_shape_error(input, e))?;
                s.fallback_from = Some(job.controller_name.clone());
                s
            }
            other => other.map_err(|e| map_shape_error(input, e))?,
        };
        if let (Some(t), false) = (&stats.training, job.quiet) {
            for (a, name) in ["x", "y"].iter().enumerate() {
                match t.channel[a] {
                    None => eprintln!("warning: the recording has no command and measurement for {name}: that axis was not trained"),
                    Some("acc") => eprintln!(
                        "note: {name} was trained from accelerations only: static and slow position errors (offsets, cable stiffness at rest, below ≈ 1.6 Hz) are not observable by an accelerometer and were not learnt"
                    ),
                    Some(_) => {}
                }
                if t.channel[a].is_some() && !t.trusted[a] {
                    eprintln!("warning: {name}: the model learnt from the recording does not predict it well enough to be trusted; {name} is shaped by standard FBF");
                }
            }
        }
        stats
    };
    if let Some(pb) = pb {
        pb.finish_and_clear();
    }
    out.flush()?;
    if job.controller[0] != Controller::None {
        // The firmware must take what was written: nothing it refuses, and nothing of ours
        // it would slow down (lines copied from the input may be slowed as in the original,
        // where the planner already accounts for it).
        let verbatim = &stats.verbatim;
        let report = verify::verify_reader(
            BufReader::with_capacity(1 << 20, open_input(out.temp_path())?),
            &job.model,
            |v| v.severity == Severity::Refused || !verbatim.contains(v.line),
        )
        .map_err(|e| plan_error(dest, e))?;
        if !report.passed() {
            return Err(firmware_failure(
                dest,
                &report,
                "the shaped file",
                "(not written)",
            ));
        }
    }
    let report = if want_report {
        let expected = (stats.original_duration_s / ts) as u64;
        // Left on (`--firmware-shaper keep`), the firmware's shaper shapes the shaped file
        // too: the virtual printer applies it.
        let kept = match job.firmware_shaper {
            crate::shape::FirmwareShaperMode::Keep if job.controller[0] != Controller::None => {
                profile_firmware_shapers(&job.model).map_err(|e| map_report_error(input, e))?
            }
            _ => None,
        };
        let (original, shaped) = if job.controller[0] == Controller::None {
            let r = simulate_original(
                BufReader::new(open_input(input)?),
                &job.model,
                &job.plant,
                sim,
                expected,
            )
            .map_err(|e| map_report_error(input, e))?;
            (r.clone(), r)
        } else {
            map.rewind()?;
            let shaped_path = out.temp_path().to_path_buf();
            let pair = simulate_pair(
                BufReader::with_capacity(1 << 20, open_input(input)?),
                BufReader::with_capacity(1 << 20, open_input(&shaped_path)?),
                BufReader::new(&mut map),
                &job.model,
                &job.model,
                Law::firmware(&job.model, HostTiming::Batch),
                &job.plant,
                sim,
                kept.as_ref(),
                expected,
            )
            .map_err(|e| map_report_error(&shaped_path, e))?;
            // Where the accuracy goes between the planned command and the printer: the
            // command itself, the file executed exactly as written, the firmware's run.
            map.rewind()?;
            let written = simulate_as_written(
                BufReader::with_capacity(1 << 20, open_input(input)?),
                BufReader::with_capacity(1 << 20, open_input(&shaped_path)?),
                BufReader::new(&mut map),
                &job.model,
                &job.plant,
                sim,
                kept.as_ref(),
                expected,
            )
            .map_err(|e| map_report_error(&shaped_path, e))?;
            if let Some(t) = &mut trace {
                t.rewind()?;
                let command = simulate_commands(BufReader::new(t), &job.plant, sim, kept.as_ref())
                    .map_err(|e| map_report_error(input, e))?;
                stats.error_by_cause = Some(ErrorByCause::from_stages(
                    command,
                    written.contour,
                    pair.1.contour,
                ));
            }
            pair
        };
        let peer = firmware_shaper_peer(
            || {
                Ok(BufReader::with_capacity(
                    1 << 20,
                    std::fs::File::open(input)?,
                ))
            },
            &job.model,
            &job.plant,
            sim,
            expected,
        )
        .map_err(|e| map_report_error(input, e))?;
        let versus = VersusPeer {
            contour_rms_ratio: shaped.contour.rms_um / peer.run.contour.rms_um.max(1e-12),
            contour_p99_ratio: shaped.contour.p99_um / peer.run.contour.p99_um.max(1e-12),
        };
        let mut rows = Vec::new();
        if compare {
            rows = compare_rows(job, input)?;
        }
        let law = Law::firmware(&job.model, HostTiming::Batch);
        let (fw_original, _) = crate::plan::plan_items_with(
            BufReader::with_capacity(1 << 20, open_input(input)?),
            &job.model,
            law,
            Discard,
        )
        .map_err(|e| plan_error(input, e))?;
        let unshaped = job.controller[0] == Controller::None;
        let (command_s, shaped_s, shaped_host) = if unshaped {
            // The file written is the input itself.
            (
                original.duration_s,
                fw_original.duration_s,
                fw_original.firmware_host,
            )
        } else {
            (
                stats.segment_time_s,
                shaped.duration_s,
                shaped.firmware_host,
            )
        };
        let firmware = FirmwareTiming {
            law: law.name(),
            original_s: fw_original.duration_s,
            shaped_s,
            command_s,
            shaped_vs_command_pct: 100.0 * (shaped_s / command_s.max(1e-9) - 1.0),
            shaped_vs_original_pct: 100.0 * (shaped_s / fw_original.duration_s.max(1e-9) - 1.0),
            original_host: fw_original.firmware_host,
            shaped_host,
        };
        Some(ShapeReport {
            controller: if stats.fallback_from.is_some() {
                "fbs".into()
            } else {
                job.controller_name.clone()
            },
            duration_s: Durations {
                original: original.duration_s,
                shaped: shaped.duration_s,
            },
            print_time_change_pct: 100.0
                * (shaped.duration_s / original.duration_s.max(1e-9) - 1.0),
            original,
            shaped,
            segments: stats.clone(),
            firmware,
            firmware_shaper: peer,
            versus_firmware_shaper: versus,
            shaped_file_firmware_shaper: match (job.firmware_shaper, &kept) {
                (_, _) if job.model.firmware.input_shaper.is_none() => "unknown",
                (crate::shape::FirmwareShaperMode::Off, _) => "off",
                (crate::shape::FirmwareShaperMode::Keep, Some(_)) => "kept",
                (crate::shape::FirmwareShaperMode::Keep, None) => "none",
            }
            .into(),
            static_offset_source: job.static_source.clone(),
            compare: rows,
            settings: ReportSettings {
                profile: job.model.name.clone(),
                plant: job.plant.name.clone(),
                tolerance_mm: job.tolerance_mm,
                sample_time_s: ts,
            },
        })
    } else {
        None
    };
    if stats.lines_rewritten == 0 {
        // Nothing was shaped: never say nothing about it.
        let commands = count_commands(input)?;
        if commands == 0 {
            anyhow::bail!(
                "{}: no G-code command in its {} lines (empty, or only comments): nothing to shape (nothing written)",
                input.display(),
                stats.lines_in
            );
        }
        if !job.quiet && job.controller[0] != Controller::None {
            eprintln!(
                "warning: {}: no G0/G1/G2/G3 move in x or y among its {commands} commands: nothing was shaped, the output is the input as written (is this the slicer's G-code of a print?)",
                input.display()
            );
        }
    }
    out.commit()?;
    if !job.quiet && job.controller[0] != Controller::None && stats.firmware_shaper == "unknown" {
        let off = match job.model.firmware.flavor {
            crate::profile::Flavor::Klipper => "SET_INPUT_SHAPER SHAPER_FREQ_X=0 SHAPER_FREQ_Y=0",
            crate::profile::Flavor::Marlin => "M593 F0",
            crate::profile::Flavor::RepRap => "M593 P\"none\"",
        };
        eprintln!(
            "warning: the profile ({}) does not say whether the firmware shapes its own motion (firmware.input_shaper): if it does, switch it off for this print ({off}) or the shaped motion is shaped twice; with firmware.input_shaper in the profile the file does it and restores the settings at the end",
            job.model.name
        );
    }
    if !job.quiet && stats.peak_segments_per_s as f64 > stats.max_segments_per_s {
        eprintln!(
            "warning: {}: up to {} segments per second (mean {:.0}), above the firmware's {} (profile firmware.max_segments_per_s); raise --tolerance or check the firmware keeps up",
            dest.display(),
            stats.peak_segments_per_s,
            stats.mean_segments_per_s,
            stats.max_segments_per_s
        );
    }
    Ok((stats, report))
}

/// The error for a file the firmware would not run as written: the first violations,
/// each with its line and a caret, and the counts.
fn firmware_failure(
    file: &Path,
    r: &verify::VerifyReport,
    what: &str,
    note: &str,
) -> anyhow::Error {
    let mut text = String::new();
    for v in r.violations.iter().take(5) {
        let sev = match v.severity {
            Severity::Refused => "refused",
            Severity::Stretched => "stretched",
        };
        text.push_str(&super::output::render_at(
            file,
            v.line,
            v.column,
            &format!("{} ({sev}): {}", v.rule.name(), v.message),
            &v.text,
        ));
        text.push('\n');
    }
    text.push_str(&format!(
        "error: {what} would not run as written on the firmware: {} line(s) refused, {} stretched {note}",
        r.refused, r.stretched
    ));
    anyhow::Error::new(super::output::InputError(text))
}

/// An item sink that keeps nothing (the plan summary is what is wanted).
struct Discard;
impl crate::plan::ItemSink for Discard {
    fn item(&mut self, _: &crate::plan::PlanItem) -> Result<(), crate::plan::PlanError> {
        Ok(())
    }
}

/// Every other controller on the same file, shaped to a scratch file and simulated.
fn compare_rows(job: &Job, input: &Path) -> anyhow::Result<Vec<CompareRow>> {
    let names: Vec<&str> = ["none", "zv", "mzv", "ei", "fbs", "hybrid-paper", "hybrid"]
        .into_iter()
        .filter(|n| *n != job.controller_name)
        .collect();
    let dir = tempfile::tempdir()?;
    names
        .par_iter()
        .map(|name| {
            let other = Job {
                model: job.model.clone(),
                plant: job.plant.clone(),
                controller_plant: job.controller_plant.clone(),
                static_source: job.static_source.clone(),
                controller: Controller::for_printer(name, &job.model).expect("known"),
                controller_name: name.to_string(),
                tolerance_mm: job.tolerance_mm,
                quiet: true,
                recording: None,
                klipper_log: None,
                max_deviation_mm: job.max_deviation_mm,
                settle_s: job.settle_s,
                firmware_shaper: job.firmware_shaper,
            };
            let dest = dir.path().join(format!("{name}.gcode"));
            let (_, r) = shape_file(&other, input, &dest, true, false)?;
            let r = r.expect("asked for");
            Ok(CompareRow {
                controller: name.to_string(),
                duration_s: r.shaped.duration_s,
                axes: r.shaped.axes,
                plane: r.shaped.plane,
                contour: r.shaped.contour,
            })
        })
        .collect()
}

/// The HTML page of a report.
pub fn html_page(file: &str, r: &ShapeReport) -> anyhow::Result<String> {
    let s = &r.segments;
    let segments = vec![
        ("input lines".to_string(), s.lines_in.to_string()),
        ("output lines".into(), s.lines_out.to_string()),
        ("lines rewritten".into(), s.lines_rewritten.to_string()),
        ("G1 segments".into(), s.segments.to_string()),
        (
            "segments per second (peak / mean)".into(),
            format!(
                "{} / {:.0} (firmware limit {})",
                s.peak_segments_per_s, s.mean_segments_per_s, s.max_segments_per_s
            ),
        ),
        (
            "feedrates clamped to the firmware range".into(),
            s.clamped_segments.to_string(),
        ),
        (
            "motion chunks (between sync points)".into(),
            s.chunks.to_string(),
        ),
        (
            "settling tails (total time)".into(),
            format!("{} ({:.3} s)", s.tails, s.tail_time_s),
        ),
        (
            "tolerance".into(),
            format!("{} mm", r.settings.tolerance_mm),
        ),
        ("plant".into(), r.settings.plant.clone()),
    ];
    let mut compare: Vec<_> = r
        .compare
        .iter()
        .map(|c| {
            (
                c.controller.clone(),
                c.duration_s,
                c.axes.x.total(),
                c.axes.y.total(),
                c.plane,
                c.contour,
            )
        })
        .collect();
    if !compare.is_empty() {
        let p = &r.firmware_shaper.run;
        compare.insert(
            0,
            (
                format!(
                    "original with the firmware's shaper ({})",
                    peer_words(&r.firmware_shaper)
                ),
                p.duration_s,
                p.axes.x.total(),
                p.axes.y.total(),
                p.plane,
                p.contour,
            ),
        );
    }
    crate::report::html::report_html(&crate::report::html::HtmlInput {
        file,
        controller: &r.controller,
        profile: &r.settings.profile,
        original: &r.original,
        shaped: &r.shaped,
        segments,
        compare,
        ts_s: r.settings.sample_time_s,
        peer: Some((peer_words(&r.firmware_shaper), &r.firmware_shaper.run)),
        static_source: &r.static_offset_source,
    })
    .map_err(|e| anyhow::anyhow!("drawing the HTML report: {e}"))
}

/// A static offset the shaped command holds larger than this (µm) is said in the summary
/// line with where it comes from.
const STATIC_OFFSET_NOTE_UM: f64 = 20.0;

/// The peer's shapers in words: `zv 58.0 Hz (x), zv 42.0 Hz (y), as in the profile`.
fn peer_words(p: &PeerReport) -> String {
    let axis = |s: &Option<crate::report::sim::PeerShaper>, a: &str| {
        s.as_ref().map_or(format!("off ({a})"), |s| {
            format!("{} {:.1} Hz ({a})", s.kind, s.frequency_hz)
        })
    };
    format!(
        "{}, {}, {}",
        axis(&p.shapers.x, "x"),
        axis(&p.shapers.y, "y"),
        if p.source == "profile" {
            "as in the profile"
        } else {
            "the best of zv, mzv, ei at the profile's modes"
        }
    )
}

fn summary_line(path: &Path, s: &ShapeStats, r: Option<&ShapeReport>) -> String {
    let mut t = format!(
        "{}: {} lines → {} ({} rewritten as {} segments, peak {}/s)",
        path.display(),
        s.lines_in,
        s.lines_out,
        s.lines_rewritten,
        s.segments,
        s.peak_segments_per_s
    );
    if let Some(r) = r {
        t.push_str(&format!(
            "; RMS error x {:.2} → {:.2} µm, y {:.2} → {:.2} µm; print time {:+.2} %",
            r.original.axes.x.rms_error_um,
            r.shaped.axes.x.rms_error_um,
            r.original.axes.y.rms_error_um,
            r.shaped.axes.y.rms_error_um,
            r.print_time_change_pct
        ));
        let p = &r.firmware_shaper;
        t.push_str(&format!(
            "; contour error while printing {:.2} µm RMS, {:.1} µm p99 against the original with the firmware's shaper ({}) {:.2} / {:.1} µm: {:.2}× RMS, {:.2}× p99",
            r.shaped.contour.rms_um,
            r.shaped.contour.p99_um,
            peer_words(p),
            p.run.contour.rms_um,
            p.run.contour.p99_um,
            r.versus_firmware_shaper.contour_rms_ratio,
            r.versus_firmware_shaper.contour_p99_ratio,
        ));
        if r.shaped_file_firmware_shaper == "kept" {
            t.push_str("; the firmware's own shaper kept on: simulated on the shaped file too");
        }
        if let (Some(ox), Some(oy)) = (r.shaped.axes.x.static_offset, r.shaped.axes.y.static_offset)
        {
            t.push_str(&format!(
                "; static offset compensated x ≤ {:.1} µm (RMS {:.1}), y ≤ {:.1} µm (RMS {:.1})",
                ox.max_um, ox.rms_um, oy.max_um, oy.rms_um
            ));
            if ox.max_um.max(oy.max_um) > STATIC_OFFSET_NOTE_UM {
                t.push_str(&format!(", from {}", r.static_offset_source));
            }
        }
    }
    t
}

/// Why `--in-place` needs `--profile`.
const UNCALIBRATED_IN_PLACE: &str = "--in-place without --profile: the embedded default profile (generic-printer) is a plausible printer, not a calibration of this one, and shaping for modes the printer does not have can make the print worse
  calibrate it: hfbf-gcode calibrate gen --profile BASE.json -o CALIB.gcode, print that while logging an accelerometer, then hfbf-gcode calibrate fit --recording R.csv --profile BASE.json -o FITTED.json (docs/CALIBRATION.md), and post-process with --in-place --profile FITTED.json
  or pass --profile with the bundled profile of your printer (machine-profiles/prusa-mk3s.json, creality-k1-max.json; generic-printer.json to accept the default knowingly)
  the input was not changed";

/// The main job.
pub fn run_main(args: MainArgs) -> anyhow::Result<()> {
    let Some(input) = args.input.clone() else {
        anyhow::bail!("no input file: hfbf-gcode INPUT.gcode -o SHAPED.gcode (see --help)");
    };
    let dest = match (&args.output, args.in_place) {
        (Some(o), false) => {
            ensure_not_input(o, &input)?;
            o.clone()
        }
        (None, true) => input.clone(),
        _ => anyhow::bail!("give -o SHAPED.gcode, or --in-place to replace the input"),
    };
    if args.in_place && args.settings.profile.is_none() {
        // In place is slicer post-processing: the file goes to a real printer.
        anyhow::bail!("{UNCALIBRATED_IN_PLACE}");
    }
    if !input.is_file() {
        // Named before anything is created.
        open_input(&input)?;
    }
    for r in args.report.iter().chain(&args.html) {
        ensure_report_path(r, &input)?;
        ensure_not_input(r, &dest)?;
    }
    let job = Job::from_settings(&args.settings, Some(&input))?;
    let want = args.report.is_some() || args.html.is_some();
    let (stats, report) = shape_file(&job, &input, &dest, want, args.compare)?;
    if let (Some(path), Some(r)) = (&args.report, &report) {
        write_text(path, &serde_json::to_string_pretty(r)?)?;
    }
    if let (Some(path), Some(r)) = (&args.html, &report) {
        let name = input.file_name().map_or_else(
            || input.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        write_text(path, &html_page(&name, r)?)?;
    }
    if !job.quiet {
        eprintln!("{}", summary_line(&dest, &stats, report.as_ref()));
    }
    Ok(())
}

/// Many files, on every core.
pub fn run_many(args: ShapeManyArgs) -> anyhow::Result<()> {
    let job = Job::from_settings(&args.settings, None)?;
    std::fs::create_dir_all(&args.out_dir)
        .with_context(|| format!("cannot create {}", args.out_dir.display()))?;
    let results: Vec<anyhow::Result<String>> = args
        .files
        .par_iter()
        .map(|f| {
            let name = f
                .file_name()
                .with_context(|| format!("{} is not a file name", f.display()))?;
            let dest = args.out_dir.join(name);
            ensure_not_input(&dest, f)?;
            let (stats, report) = shape_file(&job, f, &dest, args.report, false)?;
            if let Some(r) = &report {
                let stem = Path::new(name).file_stem().unwrap_or(name);
                let rp = args
                    .out_dir
                    .join(format!("{}.report.json", stem.to_string_lossy()));
                write_text(&rp, &serde_json::to_string_pretty(r)?)?;
            }
            Ok(summary_line(&dest, &stats, report.as_ref()))
        })
        .collect();
    let mut failed = 0;
    for r in results {
        match r {
            Ok(line) => {
                if !job.quiet {
                    eprintln!("{line}");
                }
            }
            Err(e) => {
                failed += 1;
                eprintln!("{}", super::output::render_error(&e));
            }
        }
    }
    if failed > 0 {
        anyhow::bail!(
            "{failed} of {} files failed (the others were written)",
            args.files.len()
        );
    }
    Ok(())
}
