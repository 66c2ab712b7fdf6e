//! `hfbf-gcode simulate (INPUT.gcode | --reference REF.csv) --out R.csv [--profile P.json]
//! [--plant PLANT.json] [--channels pos,acc] [--sample-rate HZ] [--t0 S] [--bias-x A]
//! [--bias-y A] [--position-noise-um S] [--acceleration-noise S] [--seed N]`: a recording
//! (CONTRACTS §4) of the file (or the reference trajectory) run unshaped through the
//! virtual printer — test data for `--recording`, `calibrate fit` and `diagnose` while no
//! real recording can be shared.

use std::io::BufReader;
use std::path::PathBuf;

use clap::Args;

use super::output::{ensure_not_input, open_input, plan_error, AtomicFile};
use crate::io::reference::read_reference;
use crate::model::SimOptions;
use crate::profile::Profile;
use crate::report::sim::{record_run, Recorder, RecordingOptions, ReportError};

#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// G-code file to run.
    #[arg(
        value_name = "INPUT.gcode",
        required_unless_present = "reference",
        conflicts_with = "reference"
    )]
    input: Option<PathBuf>,
    /// Run a reference trajectory (CONTRACTS §5: `t_s`, `x_mm`, `y_mm`) as the command
    /// instead of a G-code file.
    #[arg(long, value_name = "REF.csv")]
    reference: Option<PathBuf>,
    /// Where to write the recording.
    #[arg(long, value_name = "R.csv")]
    out: PathBuf,
    /// Profile the motion is planned with [default: the embedded generic-printer].
    #[arg(long, value_name = "P.json")]
    profile: Option<PathBuf>,
    /// Profile whose effects are the simulated truth [default: the --profile].
    #[arg(long, value_name = "PLANT.json")]
    plant: Option<PathBuf>,
    /// Measured channels to write: `pos`, `acc` or both.
    #[arg(long, value_name = "LIST", default_value = "pos,acc", value_delimiter = ',',
          value_parser = ["pos", "acc"])]
    channels: Vec<String>,
    /// Position sensor noise, standard deviation (µm).
    #[arg(long, value_name = "UM", default_value_t = 1.0)]
    position_noise_um: f64,
    /// Accelerometer noise, standard deviation (mm/s²).
    #[arg(long, value_name = "MM_S2", default_value_t = 50.0)]
    acceleration_noise: f64,
    /// Seed of the noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Sample rate of the recording (Hz) [default: 1 / the profile's sample_time_s]. The
    /// motion is planned and the printer simulated at this rate.
    #[arg(long, value_name = "HZ")]
    sample_rate: Option<f64>,
    /// Time of the first row (s): a recording starts anywhere on its clock.
    #[arg(
        long,
        value_name = "S",
        default_value_t = 0.0,
        allow_hyphen_values = true
    )]
    t0: f64,
    /// Constant accelerometer bias on acc_x (mm/s²).
    #[arg(
        long,
        value_name = "MM_S2",
        default_value_t = 0.0,
        allow_hyphen_values = true
    )]
    bias_x: f64,
    /// Constant accelerometer bias on acc_y (mm/s²).
    #[arg(
        long,
        value_name = "MM_S2",
        default_value_t = 0.0,
        allow_hyphen_values = true
    )]
    bias_y: f64,
}

pub fn run(args: SimulateArgs) -> anyhow::Result<()> {
    let mut profile = super::load_profile(args.profile.as_deref())?;
    let mut plant = match &args.plant {
        Some(p) => Profile::from_file(p)?,
        None => profile.clone(),
    };
    let source = args
        .input
        .as_ref()
        .or(args.reference.as_ref())
        .expect("clap");
    ensure_not_input(&args.out, source)?;
    for (name, v) in [
        ("--position-noise-um", args.position_noise_um),
        ("--acceleration-noise", args.acceleration_noise),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            anyhow::bail!("{name} must be a non-negative number, got {v}");
        }
    }
    for (name, v) in [
        ("--t0", args.t0),
        ("--bias-x", args.bias_x),
        ("--bias-y", args.bias_y),
    ] {
        if !v.is_finite() {
            anyhow::bail!("{name} must be a finite number, got {v}");
        }
    }
    if let Some(hz) = args.sample_rate {
        if !(hz.is_finite() && (10.0..=100_000.0).contains(&hz)) {
            anyhow::bail!("--sample-rate must be between 10 and 100000 Hz, got {hz}");
        }
        profile.sample_time_s = 1.0 / hz;
        plant.sample_time_s = 1.0 / hz;
    } else {
        plant.sample_time_s = profile.sample_time_s;
    }
    let opts = RecordingOptions {
        position: args.channels.iter().any(|c| c == "pos"),
        acceleration: args.channels.iter().any(|c| c == "acc"),
        position_noise_mm: args.position_noise_um * 1e-3,
        acceleration_noise_mm_s2: args.acceleration_noise,
        seed: args.seed,
        t0_s: args.t0,
        bias_mm_s2: [args.bias_x, args.bias_y],
    };
    let mut out = AtomicFile::create(&args.out)?;
    if let Some(input) = &args.input {
        record_run(
            BufReader::with_capacity(1 << 20, open_input(input)?),
            &profile,
            &plant,
            SimOptions::default(),
            opts,
            &mut out,
        )
        .map_err(|e| match e {
            ReportError::Plan(p) => plan_error(input, p),
            other => anyhow::Error::new(other),
        })?;
    } else {
        let path = args.reference.as_ref().expect("clap");
        let r = read_reference(path)?;
        let ts = plant.sample_time_s;
        let n_ref = r.len();
        let at = |axis: Option<&[f64]>, t: f64| -> f64 {
            let Some(v) = axis else { return 0.0 };
            let x = (t / r.ts_s).clamp(0.0, (n_ref - 1) as f64);
            let i = (x.floor() as usize).min(n_ref - 2);
            let f = x - i as f64;
            v[i] + (v[i + 1] - v[i]) * f
        };
        let [rx, ry] = r.axes();
        let source = format!("reference {}", path.display());
        let mut rec = Recorder::new(&plant, SimOptions::default(), opts, &source, &mut out)?;
        let duration = (n_ref - 1) as f64 * r.ts_s;
        let n = (duration / ts).round() as u64;
        // One more sample at rest, so the last row's acceleration is known.
        for k in 0..=n + 1 {
            let t = k as f64 * ts;
            rec.push(r.t0_s + t, [at(rx, t), at(ry, t)])?;
        }
    }
    out.commit()
}
