//! The command line: clap definitions, turning arguments into validated settings, one
//! file per subcommand. The only module that prints.

mod calibrate;
mod check;
mod diagnose;
mod output;
mod paper;
mod plan;
mod shape;
mod simulate;
mod track;
mod verify;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

pub use output::{AtomicFile, InputError};

/// Shape 3D-printer G-code with a hybrid filtered B-spline feedforward controller.
#[derive(Debug, Parser)]
#[command(name = "hfbf-gcode", version, about, long_about = None)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    /// The main job: `hfbf-gcode INPUT.gcode -o SHAPED.gcode [options]`.
    #[command(flatten)]
    main: shape::MainArgs,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Shape many files at once, on every core: `shape FILES… --out-dir DIR`.
    Shape(shape::ShapeManyArgs),
    /// Shape every sample in DIR and compare the simulated figures with baselines.
    Check(check::CheckArgs),
    /// Record a simulated print run (unshaped, on the virtual printer) as CSV.
    Simulate(simulate::SimulateArgs),
    /// Plan the motion of a G-code file: jerk-limited x/y/z/e trajectory and its summary.
    Plan(plan::PlanArgs),
    /// Track a reference trajectory with a controller on a virtual printer.
    Track(track::TrackArgs),
    /// Check a G-code file against the firmware's move rules (Klipper and Marlin).
    Verify(verify::VerifyArgs),
    /// The paper's Section IV case study: standard vs hybrid FBF.
    Paper(paper::PaperArgs),
    /// Calibration: `calibrate gen` writes the motion program, `calibrate fit` identifies
    /// each axis from an accelerometer recording of it.
    Calibrate(calibrate::CalibrateArgs),
    /// Find where a recording and the profile's simulation disagree, name the missing
    /// physics, fit it, and show the held-out improvement.
    Diagnose(diagnose::DiagnoseArgs),
}

/// Parses the process arguments, runs, and maps the outcome to an exit code.
pub fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() {
                ExitCode::from(2)
            } else {
                ExitCode::SUCCESS
            };
        }
    };
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if output::is_broken_pipe(&e) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{}", output::render_error(&e));
            ExitCode::from(1)
        }
    }
}

/// The profile at `path`, or the embedded default.
pub fn load_profile(path: Option<&std::path::Path>) -> anyhow::Result<crate::profile::Profile> {
    match path {
        Some(p) => Ok(crate::profile::Profile::from_file(p)?),
        None => Ok(crate::profile::Profile::default_profile()),
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        None => shape::run_main(cli.main),
        Some(Command::Shape(args)) => shape::run_many(args),
        Some(Command::Check(args)) => check::run(args),
        Some(Command::Simulate(args)) => simulate::run(args),
        Some(Command::Plan(args)) => plan::run(args),
        Some(Command::Track(args)) => track::run(args),
        Some(Command::Verify(args)) => verify::run(args),
        Some(Command::Paper(args)) => paper::run(args),
        Some(Command::Calibrate(args)) => calibrate::run(args),
        Some(Command::Diagnose(args)) => diagnose::run(args),
    }
}
