//! `calibrate fit` as a library call: read the recording, rebuild or take the command,
//! identify every recorded axis, and gather what the report shows.

use std::path::Path;

use rustfft::num_complex::Complex64;
use serde::Serialize;

use super::data::{self, ClockInfo, DataError, Format, KlipperTest, Orientation};
use super::fit::{self, AxisData, AxisFit, Channel};
use super::spectrum::{self, CrossSpectra};
use crate::plan::{self, PlanError, Sample};
use crate::profile::Profile;

/// Where the command comes from for a Klipper raw file.
#[derive(Debug, Clone)]
pub enum CommandSource {
    /// Klipper's `TEST_RESONANCES` motion with these parameters.
    KlipperTest(KlipperTest),
    /// The planned motion of this G-code (bytes) with the profile.
    Gcode(Vec<u8>),
}

/// Settings of a fit.
#[derive(Debug, Clone)]
pub struct FitOptions {
    /// Only this axis (0 = x, 1 = y); required for a Klipper raw file unless its name says.
    pub axis: Option<usize>,
    /// For Klipper raw files.
    pub command: CommandSource,
}

/// One point of the frequency response.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct FrfPoint {
    /// Hz.
    pub frequency_hz: f64,
    /// Measured |H1| and phase (degrees).
    pub gain: f64,
    /// Degrees.
    pub phase_deg: f64,
    /// Coherence.
    pub coherence: f64,
    /// The fitted model's gain and phase.
    pub model_gain: f64,
    /// Degrees.
    pub model_phase_deg: f64,
}

/// Everything known about one identified axis.
#[derive(Debug, Clone, Serialize)]
pub struct AxisReport {
    /// `"x"` or `"y"`.
    pub axis: &'static str,
    /// `"acc"` or `"pos"`.
    pub channel: &'static str,
    /// Natural frequency (Hz) and standard error.
    pub frequency_hz: f64,
    /// Hz.
    pub frequency_se_hz: f64,
    /// Damping ratio and standard error.
    pub damping_ratio: f64,
    /// See `damping_ratio`.
    pub damping_ratio_se: f64,
    /// Approximate 95 % intervals (±1.96 SE).
    pub frequency_interval_hz: [f64; 2],
    /// See `frequency_interval_hz`.
    pub damping_ratio_interval: [f64; 2],
    /// Residual RMS (channel units).
    pub residual_rms: f64,
    /// %.
    pub variance_accounted_pct: f64,
    /// How the values were obtained.
    pub method: String,
    /// The whole fit (friction, sensor gain and bias, iterations).
    pub fit: AxisFit,
    /// Coulomb friction with BASE's mass (mN).
    pub friction_mn: f64,
    /// Damping and stiffness with BASE's mass.
    pub damping_kg_s: f64,
    /// kg/s².
    pub stiffness_kg_s2: f64,
    /// Klipper's method on the same data: the peak of its PSD (Hz).
    pub klipper_psd_peak_hz: Option<f64>,
    /// The usual damping estimate from that PSD's half-power bandwidth.
    pub half_power_damping_ratio: Option<f64>,
    /// The input shaper Klipper's auto-tuning (`SHAPER_CALIBRATE`) picks from that PSD,
    /// and each shaper at its best frequency.
    pub klipper_shaper: Option<super::autotune::Autotune>,
    /// Band the command excited (Hz).
    pub excited_band_hz: [f64; 2],
    /// Clock of the recording and the command's offset on it.
    pub clock: ClockInfo,
    /// The sensor's orientation (Klipper raw files).
    pub orientation: Option<Orientation>,
    /// What the command was.
    pub command: String,
    /// What the data cannot determine.
    pub undetermined: Vec<String>,
    /// Measured and model frequency response over the excited band.
    pub frequency_response: Vec<FrfPoint>,
    /// Klipper's PSD of the measured channel (Hz, value) up to 200 Hz.
    pub psd: Vec<[f64; 2]>,
    /// Residual over time, decimated to at most 2000 points (s, value).
    pub residual: Vec<[f64; 2]>,
}

/// The fit of a whole recording.
#[derive(Debug, Clone, Serialize)]
pub struct FitReport {
    /// The recording.
    pub recording: String,
    /// `"native"` or `"klipper_raw"`.
    pub format: &'static str,
    /// Per axis.
    pub axes: Vec<AxisReport>,
    /// Axes the recording has but that could not be identified (why).
    pub skipped: Vec<String>,
}

/// The axis a Klipper raw file's name says (`raw_data_x_…`, `raw_data_y_…`).
pub fn axis_from_name(path: &Path) -> Option<usize> {
    let n = path.file_name()?.to_string_lossy().to_lowercase();
    if n.starts_with("raw_data_x") {
        Some(0)
    } else if n.starts_with("raw_data_y") {
        Some(1)
    } else {
        None
    }
}

/// Why a fit fails.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// Input data.
    #[error(transparent)]
    Data(#[from] DataError),
    /// The printed G-code.
    #[error(transparent)]
    Plan(#[from] PlanError),
    /// The data cannot identify the axis.
    #[error("{0}")]
    Unidentifiable(String),
}

/// Fits every axis of `path`.
pub fn fit_recording(
    path: &Path,
    profile: &Profile,
    o: &FitOptions,
) -> Result<FitReport, RunError> {
    let format = data::detect(path)?;
    let mut axes = Vec::new();
    let mut skipped = Vec::new();
    match format {
        Format::Native => {
            let (list, clock) = data::native_axes(path, o.axis)?;
            for (a, d) in list {
                let prep = Prepared {
                    command: "the recording's cmd column".to_string(),
                    pick_shaper: true,
                    ..Prepared::default()
                };
                keep(
                    identify(a, d, profile, clock, prep),
                    o.axis,
                    &mut axes,
                    &mut skipped,
                )?;
            }
            if axes.is_empty() {
                return Err(RunError::Unidentifiable(skipped.join("; ")));
            }
        }
        Format::KlipperRaw if matches!(o.command, CommandSource::Gcode(_)) => {
            // A log of a print: both axes moved, the command is the printed file's plan.
            let CommandSource::Gcode(bytes) = &o.command else {
                unreachable!("matched above")
            };
            let raw = data::read_klipper_raw(path)?;
            // Each axis' fit below determines the offset itself.
            let (log, planned) = aligned_print_log(&raw, profile, bytes, false)?;
            let ts = log.ts_s;
            let n = log.cmd_mm[0].len();
            for a in (0..2).filter(|&a| o.axis.is_none_or(|x| x == a)) {
                let d = log.axis_data(a);
                let retime = |delta: f64| data::shift(&planned[a], log.lag_samples + delta / ts, n);
                let prep = Prepared {
                    orientation: Some(log.orientation[a]),
                    command: "the printed G-code's planned motion, on the log's clock".into(),
                    retime: Some(&retime),
                    pick_shaper: true,
                    ..Prepared::default()
                };
                keep(
                    identify(a, d, profile, log.clock, prep),
                    o.axis,
                    &mut axes,
                    &mut skipped,
                )?;
            }
            if axes.is_empty() {
                return Err(RunError::Unidentifiable(skipped.join("; ")));
            }
        }
        Format::KlipperRaw => {
            let Some(a) = o.axis.or_else(|| axis_from_name(path)) else {
                return Err(RunError::Unidentifiable(format!(
                    "{}: a Klipper raw file does not say which axis moved: give --axis x or --axis y (or name it raw_data_x_….csv)",
                    path.display()
                )));
            };
            let raw = data::read_klipper_raw(path)?;
            let (meas, mut clock, orient) = data::klipper_projection(&raw)?;
            let ts = 1.0 / clock.sample_rate_hz;
            let (cmd_own, describe, pieces) = match &o.command {
                CommandSource::KlipperTest(k) => {
                    let pieces = data::klipper_test_pieces(k);
                    let n = (data::pieces_duration_s(&pieces) / ts).ceil() as usize + 2;
                    (
                        data::sample_pieces(&pieces, 0.0, ts, n),
                        format!(
                            "Klipper's TEST_RESONANCES motion rebuilt: {}–{} Hz, {} mm/s² per Hz, {} Hz/s, sweeping {} mm/s² every {} s",
                            k.freq_start_hz, k.freq_end_hz, k.accel_per_hz, k.hz_per_s, k.sweeping_accel_mm_s2, k.sweeping_period_s
                        ),
                        Some(pieces),
                    )
                }
                CommandSource::Gcode(_) => unreachable!("print logs are read above"),
            };
            // Klipper's PSD (the sign of the signal does not change it) beside the alignment.
            let (aligned, psd) = rayon::join(
                || data::align(&cmd_own, &meas, ts),
                || spectrum::klipper_psd(&meas, 1.0 / ts),
            );
            let (cmd, lag, sign) = aligned.ok_or_else(|| {
                RunError::Unidentifiable(
                    "the command and the recording do not correlate: no motion in the recording?"
                        .into(),
                )
            })?;
            // Klipper's shaper pick needs only its PSD: it runs beside all that follows.
            let pick_psd = psd.clone();
            let (report, pick) = rayon::join(
                || {
                    let meas: Vec<f64> = meas.iter().map(|m| sign * m).collect();
                    let mut orient = orient;
                    if sign < 0.0 {
                        orient.axis_dir = orient.axis_dir.map(|v| -v);
                    }
                    // The command at the measurement's instants for a clock offset.
                    let n_meas = meas.len();
                    let command_at = |lag: f64| -> Vec<f64> {
                        match &pieces {
                            // Exact samples of the rebuilt motion.
                            Some(pieces) => data::sample_pieces(pieces, -lag, ts, n_meas),
                            None => data::shift(&cmd_own, lag / ts, n_meas),
                        }
                    };
                    let mut d = AxisData {
                        ts_s: ts,
                        t0_s: clock.t_start_s,
                        cmd_mm: if pieces.is_some() {
                            command_at(lag)
                        } else {
                            cmd
                        },
                        meas,
                        channel: Channel::Acc,
                    };
                    // The correlation of the command's acceleration with the measured one peaks late
                    // by the axis' own delay (up to a quarter period near resonance): correlate the
                    // measurement with the model's response instead, the mode taken from Klipper's
                    // PSD peak and its half-power width.
                    let mut lag = lag;
                    if let Some((fk, _, ik)) = spectrum::peak(&psd.0, &psd.1, 5.0, 200.0) {
                        let zk = spectrum::half_power_damping(&psd.0, &psd.1, ik)
                            .unwrap_or(0.05)
                            .clamp(0.01, 0.3);
                        let predicted = fit::model_response(&d, fk, zk);
                        if let Some((delta, sign)) =
                            data::best_lag(&predicted, &d.meas, (0.05 / ts) as i64)
                        {
                            lag += delta * ts;
                            d.cmd_mm = command_at(lag);
                            if sign < 0.0 {
                                d.meas.iter_mut().for_each(|m| *m = -*m);
                                orient.axis_dir = orient.axis_dir.map(|v| -v);
                            }
                        }
                    }
                    // Then the offset that aligns the measured response's phase with the model's
                    // guessed from its magnitude; the fit takes the offset from there as a parameter.
                    let mut start = None;
                    let s0 = fit::frequency_response(&d);
                    if let Some((f0, z0)) = fit::initial_guess_from(&s0) {
                        lag += phase_delay_s(&s0, f0, z0);
                        d.cmd_mm = command_at(lag);
                        start = Some((f0, z0));
                    }
                    clock.offset_s = clock.t_start_s + lag;
                    let retime = |delta: f64| command_at(lag + delta);
                    identify(
                        a,
                        d,
                        profile,
                        clock,
                        Prepared {
                            orientation: Some(orient),
                            command: describe,
                            start,
                            retime: Some(&retime),
                            psd: Some(psd),
                            frf: Some(s0),
                            pick_shaper: false,
                        },
                    )
                },
                || super::autotune::klipper_pick(&pick_psd.0, &pick_psd.1),
            );
            let mut report = report?;
            report.klipper_shaper = pick;
            axes.push(report);
        }
    }
    Ok(FitReport {
        recording: path.display().to_string(),
        format: match format {
            Format::Native => "native",
            Format::KlipperRaw => "klipper_raw",
        },
        axes,
        skipped,
    })
}

/// Keeps an axis' report; without `--axis` (`only`), an axis that cannot be identified
/// (one that only moved to park) is listed with the reason instead.
fn keep(
    report: Result<AxisReport, RunError>,
    only: Option<usize>,
    axes: &mut Vec<AxisReport>,
    skipped: &mut Vec<String>,
) -> Result<(), RunError> {
    match report {
        Ok(r) => axes.push(r),
        Err(e) if only.is_none() => skipped.push(e.to_string()),
        Err(e) => return Err(e),
    }
    Ok(())
}

/// A Klipper accelerometer log of a print (`ACCELEROMETER_MEASURE`, or any raw file logged
/// while printing) with the printed G-code's planned x/y motion aligned to its clock and
/// the sensor's rotation removed ([`data::print_log`]); with `refine_offset`, the clock
/// offset then refined by fitting each axis with the offset as a parameter (weighted by
/// the fits' standard errors). Returns the log and the plan (x, y at the log's sample
/// time).
pub fn aligned_print_log(
    raw: &data::KlipperRaw,
    profile: &Profile,
    gcode: &[u8],
    refine_offset: bool,
) -> Result<(data::PrintLog, [Vec<f64>; 2]), RunError> {
    let n_raw = raw.t_s.len();
    let ts = (raw.t_s[n_raw - 1] - raw.t_s[0]) / (n_raw - 1) as f64;
    let mut p = profile.clone();
    p.sample_time_s = ts;
    let mut planned = Vec::new();
    plan::plan_reader(gcode, &p, |s: &Sample| -> Result<(), PlanError> {
        planned.push([s.pos[0], s.pos[1]]);
        Ok(())
    })?;
    if planned.len() < 3 {
        return Err(RunError::Unidentifiable(
            "the printed G-code has no motion".into(),
        ));
    }
    let mut log = data::print_log(raw, &planned)?;
    let plan_axis: [Vec<f64>; 2] = std::array::from_fn(|a| planned.iter().map(|q| q[a]).collect());
    if !refine_offset {
        return Ok((log, plan_axis));
    }
    let n = log.cmd_mm[0].len();
    let (mut num, mut den) = (0.0, 0.0);
    #[allow(clippy::needless_range_loop)] // a indexes the log's and the plan's axes
    for a in 0..2 {
        let d = log.axis_data(a);
        let retime = |delta: f64| data::shift(&plan_axis[a], log.lag_samples + delta / ts, n);
        let Some((f0, z0)) = fit::initial_guess(&d) else {
            continue;
        };
        if let Ok(fit) = fit::fit_axis(&d, f0, z0, Some(&retime)) {
            let se = fit.clock_offset_se_s;
            if se > 0.0 && se < ts && fit.variance_accounted_pct > 50.0 {
                num += fit.clock_offset_s / (se * se);
                den += 1.0 / (se * se);
            }
        }
    }
    if den > 0.0 {
        let delta = num / den;
        log.lag_samples += delta / ts;
        log.clock.offset_s += delta;
        log.clock.offset_se_s = den.sqrt().recip();
        for (cmd, plan) in log.cmd_mm.iter_mut().zip(&plan_axis) {
            *cmd = data::shift(plan, log.lag_samples, n);
        }
    }
    Ok((log, plan_axis))
}

/// The command's extra delay against the measurement (s): the shift that best aligns the
/// measured frequency response's phase with the model's (coherence-weighted, robust to
/// phase wrapping: minimises Σ w·(1 − s·cos(φ_measured − φ_model + ωΔ))) — with s = ±1:
/// the fit's sensor gain takes either sign, and a sign flipped upstream (a sensor mounted
/// the other way, or an alignment that chose the other sign) must not be mistaken for a
/// delay (for a narrowband response, half a period).
fn phase_delay_s(s: &CrossSpectra, f_n: f64, zeta: f64) -> f64 {
    let Some((lo, hi)) = fit::excited_band(s) else {
        return 0.0;
    };
    let bins: Vec<(f64, f64, f64)> = (0..s.freq_hz.len())
        .filter(|&i| s.freq_hz[i] >= lo && s.freq_hz[i] <= hi && s.coherence(i) > 0.5)
        .map(|i| {
            let r = s.h1(i).arg() - model_h(s.freq_hz[i], f_n, zeta, 1.0).arg();
            (std::f64::consts::TAU * s.freq_hz[i], r, s.coherence(i))
        })
        .collect();
    let cost = |sign: f64, delta: f64| -> f64 {
        bins.iter()
            .map(|&(w, r, c)| c * (1.0 - sign * (r + w * delta).cos()))
            .sum()
    };
    // Coarse scan over ±20 ms in 0.1 ms steps, shared by both signs: Σ c·cos(r + ωΔ) by
    // turning each bin's phasor one step at a time (no cosines); then, per sign, ten
    // times finer around its best, down to 0.1 ns.
    const COARSE: i64 = 200;
    let (span0, step0) = (0.02, 0.02 / COARSE as f64);
    let mut phasor: Vec<(Complex64, Complex64, f64)> = bins
        .iter()
        .map(|&(w, r, c)| {
            (
                Complex64::from_polar(1.0, r - w * span0),
                Complex64::from_polar(1.0, w * step0),
                c,
            )
        })
        .collect();
    let total: f64 = bins.iter().map(|b| b.2).sum();
    let (mut same, mut flipped) = ((0.0, f64::INFINITY), (0.0, f64::INFINITY));
    for k in -COARSE..=COARSE {
        let delta = step0 * k as f64;
        let sum_cos: f64 = phasor.iter().map(|(z, _, c)| c * z.re).sum();
        if total - sum_cos < same.1 {
            same = (delta, total - sum_cos);
        }
        if total + sum_cos < flipped.1 {
            flipped = (delta, total + sum_cos);
        }
        for (z, turn, _) in phasor.iter_mut() {
            *z *= *turn;
        }
    }
    let refine = |sign: f64, start: f64| -> (f64, f64) {
        let mut best = (start, cost(sign, start));
        let (mut span, points) = (2.0 * step0, 10);
        while span > 1e-9 {
            let centre = best.0;
            for k in -points..=points {
                let delta = centre + span * k as f64 / points as f64;
                let c = cost(sign, delta);
                if c < best.1 {
                    best = (delta, c);
                }
            }
            span *= 2.0 / points as f64;
        }
        best
    };
    let (same, flipped) = rayon::join(|| refine(1.0, same.0), || refine(-1.0, flipped.0));
    if flipped.1 < same.1 {
        flipped.0
    } else {
        same.0
    }
}

fn model_h(f_hz: f64, fn_hz: f64, zeta: f64, gain: f64) -> Complex64 {
    let s = Complex64::new(0.0, std::f64::consts::TAU * f_hz);
    let w = std::f64::consts::TAU * fn_hz;
    let num = Complex64::new(w * w, 0.0) + s * (2.0 * zeta * w);
    let den = s * s + s * (2.0 * zeta * w) + w * w;
    num / den * gain
}

/// What the caller knows already when it hands an axis to [`identify`].
#[derive(Default)]
struct Prepared<'a> {
    /// The sensor's orientation (Klipper raw files).
    orientation: Option<Orientation>,
    /// What the command was.
    command: String,
    /// Starting (Hz, ζ) for the fit; else from the frequency response.
    start: Option<(f64, f64)>,
    /// Fit the clock offset too, re-timing the command with this.
    retime: Option<fit::Retime<'a>>,
    /// Klipper's PSD of the measured channel, if computed.
    psd: Option<(Vec<f64>, Vec<f64>)>,
    /// The frequency response with the command as given, if computed.
    frf: Option<CrossSpectra>,
    /// Pick Klipper's shaper here (else the caller does, beside the preparation).
    pick_shaper: bool,
}

fn identify(
    a: usize,
    mut d: AxisData,
    profile: &Profile,
    mut clock: ClockInfo,
    prep: Prepared,
) -> Result<AxisReport, RunError> {
    let name = ["x", "y"][a];
    let s = match prep.frf {
        Some(s) => s,
        None => fit::frequency_response(&d),
    };
    let Some((lo, hi)) = fit::excited_band(&s) else {
        return Err(RunError::Unidentifiable(format!(
            "axis {name}: the command does not move: no motion to identify the axis from"
        )));
    };
    let Some((f0, z0)) = prep.start.or_else(|| fit::initial_guess_from(&s)) else {
        return Err(RunError::Unidentifiable(format!(
            "axis {name}: the measured response does not follow the command (coherence below 0.5 everywhere the command excites, {lo:.0}–{hi:.0} Hz): a recording of another axis, or of no motion?"
        )));
    };
    let (kf, kp) = match prep.psd {
        Some(p) => p,
        None => spectrum::klipper_psd(&d.meas, 1.0 / d.ts_s),
    };
    // Klipper's shaper pick needs only the spectrum: it runs beside the fit.
    let (fit, klipper_shaper) = rayon::join(
        || fit::fit_axis(&d, f0, z0, prep.retime),
        || {
            prep.pick_shaper
                .then(|| super::autotune::klipper_pick(&kf, &kp))
                .flatten()
        },
    );
    let mut fit = fit.map_err(|e| RunError::Unidentifiable(format!("axis {name}: {e}")))?;
    // The offset's objective repeats every period of the mode: if the fitted model's
    // phase still disagrees with the measured response's by over 1/20 period, the fit
    // started in a neighbouring valley; it is fitted again from the phase's offset and
    // the better fit kept.
    // (H1 of a command delayed by δ more is H1·e^{jωδ}: the spectra need not be computed
    // again.)
    if let Some(rt) = prep.retime {
        let delta = phase_delay_s(
            &s.delayed(fit.clock_offset_s),
            fit.frequency_hz,
            fit.damping_ratio,
        );
        if delta.abs() > 0.05 / fit.frequency_hz {
            let base = fit.clock_offset_s + delta;
            let mut d1 = d.clone();
            d1.cmd_mm = rt(base);
            let rt2 = |x: f64| rt(base + x);
            if let Ok(mut f2) = fit::fit_axis(&d1, fit.frequency_hz, fit.damping_ratio, Some(&rt2))
            {
                if f2.variance_accounted_pct > fit.variance_accounted_pct {
                    f2.clock_offset_s += base;
                    fit = f2;
                }
            }
        }
    }
    // The fitted clock offset: the command re-timed, the frequency response's phase
    // turned by it (H1 of a command delayed by δ more is H1·e^{jωδ}).
    let offset = fit.clock_offset_s;
    if let (Some(rt), true) = (prep.retime, offset != 0.0) {
        d.cmd_mm = rt(offset);
        clock.offset_s += offset;
    }
    clock.offset_se_s = fit.clock_offset_se_s;
    let s = s.delayed(offset);
    let f = fit.frequency_hz;
    // The resonance must lie where the command excites the axis, with a margin of a few
    // half-power bandwidths, or the sweep did not reach it.
    let bw = 2.0 * fit.damping_ratio * f;
    if f + 2.0 * bw > hi || f - 2.0 * bw < lo {
        return Err(RunError::Unidentifiable(format!(
            "axis {name}: the command excites {lo:.0}–{hi:.0} Hz but the resonance found is at {f:.1} Hz: the sweep is too short to identify it — sweep to at least {:.0} Hz (and from at most {:.0} Hz)",
            f + 3.0 * bw,
            (f - 3.0 * bw).max(1.0)
        )));
    }
    if fit.frequency_se_hz > 0.05 * f || fit.variance_accounted_pct < 50.0 {
        return Err(RunError::Unidentifiable(format!(
            "axis {name}: the data do not determine the axis (f = {f:.1} ± {:.1} Hz, {:.0} % of the variance accounted for)",
            fit.frequency_se_hz, fit.variance_accounted_pct
        )));
    }
    let m = profile.axes.motion(name).expect("x or y").model.mass_kg;
    let w = std::f64::consts::TAU * f;
    let mut undetermined = vec![format!(
        "mass: {} data fix c/m and k/m only; mass_kg {m} is kept from the base profile",
        d.channel.name()
    )];
    if d.channel == Channel::Acc {
        undetermined.push(
            "static offsets (cable stiffness, a constant force): an accelerometer does not see them".into(),
        );
    }
    if fit.friction_per_mass_se_mm_s2 > 0.3 * fit.friction_per_mass_mm_s2.abs() {
        undetermined.push(format!(
            "friction: {:.0} ± {:.0} mN is not resolved by this motion",
            fit.friction_per_mass_mm_s2 * m,
            fit.friction_per_mass_se_mm_s2 * m
        ));
    }
    // Up to where the response says something: 2.5 f_n, at least 200 Hz, within the band.
    let f_top = hi.min((2.5 * f).max(200.0));
    let frequency_response = (0..s.freq_hz.len())
        .filter(|&i| s.freq_hz[i] >= lo && s.freq_hz[i] <= f_top)
        .map(|i| {
            let h = s.h1(i);
            let hm = model_h(s.freq_hz[i], f, fit.damping_ratio, fit.sensor_gain);
            FrfPoint {
                frequency_hz: s.freq_hz[i],
                gain: h.norm(),
                phase_deg: h.arg().to_degrees(),
                coherence: s.coherence(i),
                model_gain: hm.norm(),
                model_phase_deg: hm.arg().to_degrees(),
            }
        })
        .collect();
    let kpeak = spectrum::peak(&kf, &kp, 5.0, 200.0);
    let half = kpeak.and_then(|(_, _, i)| spectrum::half_power_damping(&kf, &kp, i));
    let psd = kf
        .iter()
        .zip(&kp)
        .filter(|(f, _)| **f <= 200.0)
        .map(|(&f, &p)| [f, p])
        .collect();
    // Residual over time (decimated by taking the largest magnitude of each block).
    let residual = {
        let r = fit::residual(&d, &fit);
        let step = r.len().div_ceil(2000).max(1);
        r.chunks(step)
            .enumerate()
            .map(|(j, c)| {
                let v = c
                    .iter()
                    .cloned()
                    .fold(0.0f64, |m, x| if x.abs() > m.abs() { x } else { m });
                [d.t0_s + (j * step) as f64 * d.ts_s, v]
            })
            .collect()
    };
    Ok(AxisReport {
        axis: name,
        channel: d.channel.name(),
        frequency_hz: f,
        frequency_se_hz: fit.frequency_se_hz,
        damping_ratio: fit.damping_ratio,
        damping_ratio_se: fit.damping_ratio_se,
        frequency_interval_hz: [f - 1.96 * fit.frequency_se_hz, f + 1.96 * fit.frequency_se_hz],
        damping_ratio_interval: [
            fit.damping_ratio - 1.96 * fit.damping_ratio_se,
            fit.damping_ratio + 1.96 * fit.damping_ratio_se,
        ],
        residual_rms: fit.residual_rms,
        variance_accounted_pct: fit.variance_accounted_pct,
        method: format!(
            "time-domain output-error fit of the FOH-discretised axis to the measured {} (variable projection: Levenberg–Marquardt on f and ζ{}; sensor gain, sensor bias and Coulomb friction by least squares), started from a grid fit of the measured H1 frequency response; command: {}",
            if d.channel == Channel::Acc { "acceleration" } else { "position" },
            if prep.retime.is_some() { " and the clock offset" } else { "" },
            prep.command
        ),
        friction_mn: fit.friction_per_mass_mm_s2 * m,
        damping_kg_s: 2.0 * fit.damping_ratio * w * m,
        stiffness_kg_s2: w * w * m,
        fit,
        klipper_psd_peak_hz: kpeak.map(|p| p.0),
        half_power_damping_ratio: half,
        klipper_shaper,
        excited_band_hz: [lo, hi],
        clock,
        orientation: prep.orientation,
        command: prep.command,
        undetermined,
        frequency_response,
        psd,
        residual,
    })
}

/// BASE's JSON with every identified axis' model replaced and a `calibration` block.
pub fn fitted_profile(base: &serde_json::Value, report: &FitReport) -> serde_json::Value {
    let mut v = base.clone();
    let mut cal = serde_json::Map::new();
    for a in &report.axes {
        let m = &mut v["axes"][a.axis]["model"];
        m["damping_kg_s"] = a.damping_kg_s.into();
        m["stiffness_kg_s2"] = a.stiffness_kg_s2.into();
        cal.insert(
            a.axis.to_string(),
            serde_json::json!({
                "recording": report.recording,
                "channel": a.channel,
                "frequency_hz": a.frequency_hz,
                "frequency_se_hz": a.frequency_se_hz,
                "damping_ratio": a.damping_ratio,
                "damping_ratio_se": a.damping_ratio_se,
                "friction_mn": a.friction_mn,
                "variance_accounted_pct": a.variance_accounted_pct,
                "method": a.method,
                "mass_kg": "kept from the base profile (acceleration data fix c/m and k/m only)",
                "tool": format!("hfbf-gcode {} calibrate fit", env!("CARGO_PKG_VERSION")),
            }),
        );
    }
    v["calibration"] = serde_json::Value::Object(cal);
    // The shaper the firmware would be configured with from this recording: what Klipper's
    // SHAPER_CALIBRATE picks from the same spectrum, or (without one) MZV at the fitted
    // frequency, Klipper's most frequent pick. The main job's peer is this shaper, and the
    // shaped file turns it off for the shaped motion (docs/SHAPING.md).
    for a in &report.axes {
        let (kind, frequency_hz, source) = match &a.klipper_shaper {
            Some(k) => (
                k.recommended.shaper,
                k.recommended.frequency_hz,
                "Klipper's SHAPER_CALIBRATE pick from the recording's spectrum",
            ),
            None => ("mzv", a.frequency_hz, "MZV at the fitted frequency"),
        };
        if !v["firmware"].is_object() {
            v["firmware"] = serde_json::json!({});
        }
        if !v["firmware"]["input_shaper"].is_object() {
            v["firmware"]["input_shaper"] = serde_json::json!({});
        }
        v["firmware"]["input_shaper"][a.axis] = serde_json::json!({
            "type": kind,
            "frequency_hz": (frequency_hz * 10.0).round() / 10.0,
            "damping_ratio": crate::profile::DEFAULT_SHAPER_DAMPING_RATIO,
        });
        v["calibration"][a.axis]["firmware_shaper"] = source.into();
    }
    v
}
