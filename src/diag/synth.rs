//! Synthetic recordings for `diagnose` tests and benchmarks: a G-code file's planned x/y
//! motion run through a plant with hidden effects, the measured channel with white noise
//! sized so that the hidden effects' contribution is a given fraction of it (concealed
//! below the noise), plus a constant sensor bias.

use super::{Channel, DiagData, Recorded};
use crate::model::{ModelError, SimOptions, VirtualPrinter};
use crate::plan::{self, PlanError, Sample};
use crate::profile::{Effect, Profile};
use crate::report::sim::Noise;

/// What to synthesise.
#[derive(Debug, Clone)]
pub struct Concealed {
    /// Recording rate (Hz); the motion is planned and simulated at it.
    pub rate_hz: f64,
    /// Planned motion skipped before the recording starts (s).
    pub skip_s: f64,
    /// Length (s).
    pub seconds: f64,
    /// The first sample's time on the recording's clock (s).
    pub t0_s: f64,
    /// The measured channel.
    pub channel: Channel,
    /// Effects of the plant beyond the profile's: (axis, effect).
    pub hidden: Vec<(usize, Effect)>,
    /// The largest hidden contribution's RMS over the noise RMS; with nothing hidden, the
    /// noise RMS as a fraction of each channel's RMS.
    pub ratio: f64,
    /// Constant accelerometer bias per axis (mm/s²; not applied to positions).
    pub bias: [f64; 2],
    /// Seed of the noise.
    pub seed: u64,
}

/// Planned x/y of `gcode` with `p` at `rate_hz`, from `skip_s` for `seconds`.
pub fn planned(
    gcode: &[u8],
    p: &Profile,
    rate_hz: f64,
    skip_s: f64,
    seconds: f64,
) -> Result<[Vec<f64>; 2], PlanError> {
    let mut p = p.clone();
    p.sample_time_s = 1.0 / rate_hz;
    let mut xy: [Vec<f64>; 2] = [Vec::new(), Vec::new()];
    let (k0, k1) = (
        (skip_s * rate_hz) as usize,
        ((skip_s + seconds) * rate_hz) as usize,
    );
    let mut k = 0usize;
    plan::plan_reader(gcode, &p, |s: &Sample| -> Result<(), PlanError> {
        if k >= k0 && k < k1 {
            xy[0].push(s.pos[0]);
            xy[1].push(s.pos[1]);
        }
        k += 1;
        Ok(())
    })?;
    Ok(xy)
}

/// Per axis x, y: one value per sample.
pub type PerAxis = [Vec<f64>; 2];

/// Measured positions and accelerations (CONTRACTS §1) of both axes of `plant`.
pub fn run(plant: &Profile, rate_hz: f64, cmd: &PerAxis) -> Result<(PerAxis, PerAxis), ModelError> {
    let mut pr = VirtualPrinter::new(&plant.axes, 1.0 / rate_hz, SimOptions::default())?;
    let u: Vec<[f64; 2]> = cmd[0].iter().zip(&cmd[1]).map(|(&x, &y)| [x, y]).collect();
    let tr = pr.simulate_trace(&u)?;
    let split = |v: &[[f64; 2]]| -> [Vec<f64>; 2] {
        [
            v.iter().map(|q| q[0]).collect(),
            v.iter().map(|q| q[1]).collect(),
        ]
    };
    Ok((split(&tr.position_mm), split(&tr.acceleration_mm_s2)))
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

/// Why a synthetic recording cannot be made.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    /// The G-code.
    #[error(transparent)]
    Plan(#[from] PlanError),
    /// The plant.
    #[error(transparent)]
    Model(#[from] ModelError),
}

/// The recording of `gcode` (planned with `base`) on `base` plus `c.hidden`, and each
/// axis' noise RMS.
pub fn recording(
    gcode: &[u8],
    base: &Profile,
    c: &Concealed,
) -> Result<(DiagData, [f64; 2]), SynthError> {
    let mut plant = base.clone();
    for &(a, e) in &c.hidden {
        if a == 0 {
            plant.axes.x.effects.push(e);
        } else {
            plant.axes.y.effects.push(e);
        }
    }
    let cmd = planned(gcode, base, c.rate_hz, c.skip_s, c.seconds)?;
    let pick = |(p, a): ([Vec<f64>; 2], [Vec<f64>; 2])| match c.channel {
        Channel::Pos => p,
        Channel::Acc => a,
    };
    let truth = pick(run(&plant, c.rate_hz, &cmd)?);
    let noise: [f64; 2] = if c.hidden.is_empty() {
        std::array::from_fn(|a| {
            let m = truth[a].iter().sum::<f64>() / truth[a].len().max(1) as f64;
            let centred: Vec<f64> = truth[a].iter().map(|v| v - m).collect();
            c.ratio * rms(&centred)
        })
    } else {
        let nominal = pick(run(base, c.rate_hz, &cmd)?);
        // A recording that starts in motion starts with a transient that `diagnose` skips:
        // the concealment is measured without its first half second.
        let from = if c.skip_s > 0.0 {
            ((0.5 * c.rate_hz) as usize).min(cmd[0].len() / 3)
        } else {
            0
        };
        let largest = c
            .hidden
            .iter()
            .map(|&(a, _)| {
                let d: Vec<f64> = truth[a][from..]
                    .iter()
                    .zip(&nominal[a][from..])
                    .map(|(x, y)| x - y)
                    .collect();
                rms(&d)
            })
            .fold(0.0, f64::max);
        [largest / c.ratio; 2]
    };
    let mut rng = Noise(c.seed.wrapping_mul(7919).wrapping_add(17));
    let bias = match c.channel {
        Channel::Acc => c.bias,
        Channel::Pos => [0.0, 0.0],
    };
    let meas: [Option<Recorded>; 2] = std::array::from_fn(|a| {
        Some(Recorded {
            channel: c.channel,
            values: truth[a]
                .iter()
                .map(|v| v + bias[a] + noise[a] * rng.gauss())
                .collect(),
        })
    });
    Ok((
        DiagData {
            file: "synthetic recording".into(),
            ts_s: 1.0 / c.rate_hz,
            t0_s: c.t0_s,
            cmd_mm: cmd,
            has_cmd: [true, true],
            meas,
            clock_from_data: false,
            command: "the G-code's planned motion".into(),
        },
        noise,
    ))
}
