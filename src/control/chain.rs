//! The model a controller designs through: the firmware's own input shaper, when it is
//! left on (`--firmware-shaper keep`), ahead of G_pb.
//!
//! The firmware shapes the command time-centred (Klipper's `shift_pulses`): the axis is
//! driven by s(t) = Σ A_i u(t − (t_i − t̄)). Its first impulses act ahead of the command,
//! which a causal controller cannot model, so the chain delays the shaper by its *lead*
//! c = ⌈t̄/Ts⌉ samples: s′(k) = s(k − c) = Σ_j w_j u(k − j), every w_j at j ≥ 0, with u
//! linearly interpolated between samples as [`InputShaper::apply`] does. A controller
//! that tracks the reference delayed by c through this causal chain produces the command
//! whose time-centred shaping by the firmware tracks the reference itself (G_pb is time
//! invariant: G_pb s′ (k) = (G_pb s)(k − c)).

use crate::control::shaper::InputShaper;
use crate::model::{AxisFilter, DiscreteAxis, FohState};

/// Most taps of a firmware shaper the chain carries (samples): a three-hump EI, two
/// periods long, down to 16 Hz at 1 kHz.
pub const MAX_SHAPER_TAPS: usize = 128;

/// A firmware input shaper at sample resolution, causal: s′(k) = Σ_j w_j u(k − j).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleShaper {
    taps: [f64; MAX_SHAPER_TAPS],
    len: usize,
    lead: usize,
}

/// A shaper longer than [`MAX_SHAPER_TAPS`] samples.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("the firmware shaper lasts {samples} samples, more than the {MAX_SHAPER_TAPS} a controller can design through")]
pub struct ShaperTooLong {
    /// Its length (samples).
    pub samples: usize,
}

impl SampleShaper {
    /// The causal taps of `shaper` (time-centred as Klipper applies it, then delayed by
    /// its lead) at sample time `ts_s`.
    pub fn new(shaper: &InputShaper, ts_s: f64) -> Result<SampleShaper, ShaperTooLong> {
        SampleShaper::with_lead(shaper, ts_s, Some(Self::own_lead(shaper, ts_s)))
    }

    /// The shapers of x and y as the firmware applies them: time-centred (`centred`,
    /// Klipper) with one lead for both, the larger of theirs (both axes track the same
    /// delayed reference), or causal with no lead (Marlin's `M593`).
    pub fn pair(
        shapers: &[InputShaper; 2],
        ts_s: f64,
        centred: bool,
    ) -> Result<[SampleShaper; 2], ShaperTooLong> {
        let lead = centred.then(|| {
            shapers
                .iter()
                .map(|s| Self::own_lead(s, ts_s))
                .max()
                .unwrap_or(0)
        });
        Ok([
            SampleShaper::with_lead(&shapers[0], ts_s, lead)?,
            SampleShaper::with_lead(&shapers[1], ts_s, lead)?,
        ])
    }

    /// The smallest lead that makes `shaper` causal (samples).
    fn own_lead(shaper: &InputShaper, ts_s: f64) -> usize {
        (shaper.centroid_s() / ts_s - 1e-9).ceil().max(0.0) as usize
    }

    /// The taps centred and delayed by `lead` (at least [`Self::own_lead`]), or the causal
    /// shaper's (`None`).
    fn with_lead(
        shaper: &InputShaper,
        ts_s: f64,
        lead: Option<usize>,
    ) -> Result<SampleShaper, ShaperTooLong> {
        let times = match lead {
            Some(_) => shaper.centred_times_s(),
            None => shaper.times_s.clone(),
        };
        let lead = lead.unwrap_or(0);
        let mut taps = [0.0; MAX_SHAPER_TAPS];
        let mut len = 1;
        for (&a, &t) in shaper.amplitudes.iter().zip(&times) {
            // u(k − δ), δ = n + f: (1 − f)·u(k − n) + f·u(k − n − 1).
            let delay = (t / ts_s + lead as f64).max(0.0);
            let n = delay.floor();
            let f = delay - n;
            let n = n as usize;
            let last = if f > 0.0 { n + 1 } else { n };
            if last >= MAX_SHAPER_TAPS {
                return Err(ShaperTooLong { samples: last + 1 });
            }
            taps[n] += a * (1.0 - f);
            if f > 0.0 {
                taps[n + 1] += a * f;
            }
            len = len.max(last + 1);
        }
        Ok(SampleShaper { taps, len, lead })
    }

    /// The delay c (samples) the causal chain adds to the firmware's time-centred shaping.
    pub fn lead_samples(&self) -> usize {
        self.lead
    }

    /// The taps w_0, …, w_{L−1}.
    pub fn taps(&self) -> &[f64] {
        &self.taps[..self.len]
    }
}

/// The shaper alone, streaming: what the firmware makes of each command sample (delayed
/// by the lead), for a virtual printer in the loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShaperStream {
    state: ShaperState,
}

impl ShaperStream {
    /// At rest at the command `u0_mm`.
    pub fn at_rest(shaper: SampleShaper, u0_mm: f64) -> ShaperStream {
        ShaperStream {
            state: ShaperState::filled(shaper, u0_mm),
        }
    }

    /// The shaped command s′(k) for the command sample u(k).
    pub fn push(&mut self, u_mm: f64) -> f64 {
        self.state.push(u_mm)
    }
}

/// The streaming chain: the shaper's history of commands, then G_pb's FOH filter. `Copy`
/// (like [`AxisFilter`]) so a controller can save and restore it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelFilter {
    plant: AxisFilter,
    shaper: Option<ShaperState>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct ShaperState {
    shaper: SampleShaper,
    /// The taps oldest first: `reversed[i] = w_{L−1−i}`.
    reversed: [f64; MAX_SHAPER_TAPS],
    /// Every command written twice, at `head` and `head + L`, so the last L are always
    /// contiguous, oldest first, at `head + 1 .. head + 1 + L`.
    history: [f64; 2 * MAX_SHAPER_TAPS],
    head: usize,
}

impl ShaperState {
    fn filled(shaper: SampleShaper, u_mm: f64) -> ShaperState {
        let l = shaper.len;
        let mut reversed = [0.0; MAX_SHAPER_TAPS];
        for (i, r) in reversed[..l].iter_mut().enumerate() {
            *r = shaper.taps[l - 1 - i];
        }
        ShaperState {
            shaper,
            reversed,
            history: [u_mm; 2 * MAX_SHAPER_TAPS],
            head: l - 1,
        }
    }

    #[inline]
    fn push(&mut self, u_mm: f64) -> f64 {
        let l = self.shaper.len;
        self.head = (self.head + 1) % l;
        self.history[self.head] = u_mm;
        self.history[self.head + l] = u_mm;
        let window = &self.history[self.head + 1..self.head + 1 + l];
        self.reversed[..l]
            .iter()
            .zip(window)
            .map(|(w, u)| w * u)
            .sum()
    }

    /// u(k − j) for the last command k pushed (j < L).
    fn past(&self, j: usize) -> f64 {
        let l = self.shaper.len;
        self.history[self.head + l - j]
    }
}

impl ModelFilter {
    /// The chain with G_pb in `state` and the shaper's history all at `history_mm`.
    pub fn new(
        axis: &DiscreteAxis,
        shaper: Option<SampleShaper>,
        state: FohState,
        history_mm: f64,
    ) -> ModelFilter {
        ModelFilter {
            plant: axis.filter(state),
            shaper: shaper.map(|s| ShaperState::filled(s, history_mm)),
        }
    }

    /// At rest in static equilibrium with the command `u0_mm` (the shaper's history too).
    pub fn at_rest(axis: &DiscreteAxis, shaper: Option<SampleShaper>, u0_mm: f64) -> ModelFilter {
        ModelFilter::new(axis, shaper, FohState::at_rest(u0_mm), u0_mm)
    }

    /// Advances one command sample; returns the position (mm).
    #[inline]
    pub fn push(&mut self, u_mm: f64) -> f64 {
        let s = match &mut self.shaper {
            Some(st) => st.push(u_mm),
            None => u_mm,
        };
        self.plant.push(s)
    }

    /// G_pb's state (its input is the shaped command).
    pub fn plant_state(&self) -> FohState {
        self.plant.state()
    }

    /// The command j samples before the last one pushed (j = 0 is the last), for
    /// j < the shaper's length; `None` without a shaper.
    pub fn past_command(&self, j: usize) -> Option<f64> {
        self.shaper.as_ref().map(|s| s.past(j))
    }

    /// The shaper, if any.
    pub fn shaper(&self) -> Option<&SampleShaper> {
        self.shaper.as_ref().map(|s| &s.shaper)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::shaper::ShaperKind;

    #[test]
    fn the_causal_chain_is_the_firmwares_centred_shaping_delayed_by_its_lead() {
        let ts = 1e-3;
        let u: Vec<f64> = (0..400)
            .map(|k| {
                let t = (k as f64 - 100.0).clamp(0.0, 150.0) / 150.0;
                10.0 * t * t * (3.0 - 2.0 * t)
            })
            .collect();
        for kind in [ShaperKind::Zv, ShaperKind::Mzv, ShaperKind::Ei] {
            let shaper = InputShaper::design(kind, 41.7, 0.05).unwrap();
            let s = SampleShaper::new(&shaper, ts).unwrap();
            assert!((s.taps().iter().sum::<f64>() - 1.0).abs() < 1e-12);
            let centred = shaper.apply(&u, ts);
            let mut st = ShaperState::filled(s, u[0]);
            let causal: Vec<f64> = u.iter().map(|&x| st.push(x)).collect();
            let c = s.lead_samples();
            assert!(c > 0);
            for k in c..u.len() {
                approx::assert_abs_diff_eq!(causal[k], centred[k - c], epsilon = 1e-12);
            }
        }
    }

    #[test]
    fn fbf_through_the_kept_firmware_shaper_beats_the_shaper_and_is_not_undone_by_it() {
        use crate::control::fbs::{FbfBasis, StandardFbf};
        use std::sync::Arc;
        // The K1 Max profile with Klipper's shaper left on at each axis's mode, the
        // plant exactly the profile's axis. RMS tracking error, µm, through the shaper /
        // the shaper alone / designed without it: ZV 58 Hz 3.2 / 10.2 / 48.2, MZV 42 Hz
        // 4.3 / 45.1 / 103.0, EI 42 Hz 3.2 / 105.5 / 148.9.
        let k1 = crate::profile::Profile::from_file(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/machine-profiles/creality-k1-max.json"
        )))
        .unwrap();
        let ts = k1.sample_time_s;
        let [cfg, _] =
            crate::control::settings::printer_configs(&k1, crate::control::settings::FBS_BATCH_S);
        let r = crate::control::hybrid::tests::trapezoid_moves(40);
        assert_eq!(ts, 1e-3, "the moves are sampled at 1 kHz");
        let rms_um = |y: &[f64]| {
            1e3 * (r.iter().zip(y).map(|(a, b)| (a - b).powi(2)).sum::<f64>() / r.len() as f64)
                .sqrt()
        };
        for (axis, kind) in [
            (&k1.axes.x, ShaperKind::Zv),
            (&k1.axes.y, ShaperKind::Mzv),
            (&k1.axes.y, ShaperKind::Ei),
        ] {
            let model = axis.model;
            let plant = DiscreteAxis::from_model(&model, ts);
            let shaper = InputShaper::for_axis(kind, &model).unwrap();
            let firmware = |u: &[f64]| plant.filter_from_rest(u[0], &shaper.apply(u, ts));
            let peer = rms_um(&firmware(&r));
            let unaware = StandardFbf::new(Arc::new(FbfBasis::new(&model, ts, cfg))).run(&r);
            let unaware = rms_um(&firmware(&unaware));
            let s = SampleShaper::new(&shaper, ts).unwrap();
            let c = s.lead_samples();
            let delayed: Vec<f64> = (0..r.len()).map(|k| r[k.saturating_sub(c)]).collect();
            let aware =
                StandardFbf::new(Arc::new(FbfBasis::with_firmware_shaper(&model, s, ts, cfg)))
                    .run(&delayed);
            let aware = rms_um(&firmware(&aware));
            assert!(
                aware < 0.5 * peer && aware < 0.5 * unaware,
                "{kind:?} at {:.0} Hz: through the shaper {aware:.2} µm, the shaper alone {peer:.2}, designed without it {unaware:.2}",
                model.natural_frequency_hz()
            );
        }
    }
}
