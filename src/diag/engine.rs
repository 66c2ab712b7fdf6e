//! The diagnosis of one axis: the profile's simulation against the measured channel, the
//! sensor-noise floor, every candidate effect fitted on the full nonlinear simulator, and
//! forward selection by held-out validation and the Bayesian information criterion.
//!
//! Choices the method leaves open, made here (docs/DIAGNOSE.md says why):
//! - Samples are split into blocks of 0.25 s; every fourth block is held out (the others
//!   are fitted), so both halves see the same kinds of motion.
//! - A constant sensor bias is a nuisance parameter of every fit (it is not physics).
//! - Each candidate's parameters are fitted by Levenberg–Marquardt with forward-difference
//!   Jacobians of the simulator, updated by Broyden's rank-one formula after each step
//!   (for one parameter: the secant method), inside physical bounds.
//! - A candidate is accepted only if (a) its BIC gain is positive, (b) it lowers the
//!   held-out residual energy by more than ten noise variances, and (c) its contribution is
//!   at least 5 % of the noise RMS: below that a difference between simulators, not
//!   physics, is the likelier cause.

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;
use rustfft::num_complex::Complex64;
use rustfft::FftPlanner;

use super::{
    explain, locate, AxisDiagnosis, Channel, DiagData, DiagError, Finding, PlotSignals, Rejected,
};
use crate::model::{ModelError, SimOptions, VirtualAxis, VirtualPrinter};
use crate::profile::{Axes, AxisModel, Effect, Profile};

/// Held-out pattern: blocks of this length (s), every `HOLD_OUT_EVERY`-th held out.
const BLOCK_S: f64 = 0.25;
const HOLD_OUT_EVERY: usize = 4;
/// Acceptance: held-out energy drop in noise variances.
const MIN_VALIDATION_GAIN: f64 = 10.0;
/// Acceptance: contribution RMS relative to the noise RMS.
const MIN_CONTRIBUTION: f64 = 0.05;
/// The same for a Klipper log, whose command is aligned from the data and whose samples
/// are re-timed from a jittered clock: those steps leave motion-correlated errors of a few
/// tenths of the noise that a small effect would otherwise "explain".
const MIN_CONTRIBUTION_ALIGNED: f64 = 0.3;
/// Candidates fitted in full per round (best linearised gains first).
const FULL_FITS: usize = 2;
/// Most findings per axis.
const MAX_FINDINGS: usize = 4;
/// Below this variance accounted for (with a residual well above the noise) the profile's
/// linear model is too far off to diagnose.
const MIN_VAF: f64 = 0.5;
/// The second-mode scan: frequencies per octave and damping ratios.
const MODE_STEPS_PER_OCTAVE: f64 = 16.0;
const MODE_DAMPING: [f64; 4] = [0.01, 0.025, 0.06, 0.15];
/// Simulations run (for the debug summary).
static EVALS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
static EVAL_US: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
/// Default modal mass ratio a second mode starts from.
const MODE_MASS_RATIO: f64 = 0.05;

/// The candidate effects.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// `coulomb_friction`.
    Friction,
    /// `quadratic_drag`.
    Drag,
    /// `cable_stiffness`.
    Cable,
    /// `backlash`.
    Backlash,
    /// `second_mode`.
    Mode,
    /// `stiffness_variation`.
    Slope,
    /// `time_delay`.
    Delay,
    /// `axis_coupling` from the other axis.
    Coupling,
}

const ALL_KINDS: [Kind; 8] = [
    Kind::Friction,
    Kind::Drag,
    Kind::Cable,
    Kind::Backlash,
    Kind::Mode,
    Kind::Slope,
    Kind::Delay,
    Kind::Coupling,
];

impl Kind {
    /// Vocabulary name.
    pub fn name(self) -> &'static str {
        match self {
            Kind::Friction => "coulomb_friction",
            Kind::Drag => "quadratic_drag",
            Kind::Cable => "cable_stiffness",
            Kind::Backlash => "backlash",
            Kind::Mode => "second_mode",
            Kind::Slope => "stiffness_variation",
            Kind::Delay => "time_delay",
            Kind::Coupling => "axis_coupling",
        }
    }

    /// The effect with parameters `p` (`other` = the other axis' index).
    fn effect(self, p: &[f64], other: usize) -> Effect {
        match self {
            Kind::Friction => Effect::CoulombFriction { force: p[0] },
            Kind::Drag => Effect::QuadraticDrag { coefficient: p[0] },
            Kind::Cable => Effect::CableStiffness { coefficient: p[0] },
            Kind::Backlash => Effect::Backlash { width: p[0] },
            Kind::Mode => Effect::SecondMode {
                frequency_hz: p[0],
                damping_ratio: p[1],
                mass_ratio: p[2],
            },
            Kind::Slope => Effect::StiffnessVariation { slope: p[0] },
            Kind::Delay => Effect::TimeDelay { seconds: p[0] },
            Kind::Coupling => Effect::AxisCoupling {
                source_axis: other,
                coefficient: p[0],
            },
        }
    }
}

/// Checks what every axis needs: enough samples and time.
pub(crate) fn check_data(d: &DiagData) -> Result<(), DiagError> {
    let n = d.len();
    let duration = n.saturating_sub(1) as f64 * d.ts_s;
    if n < 50 || duration < 1.0 {
        return Err(DiagError::Unusable(format!(
            "{}: {duration:.2} s of data ({n} samples): a diagnosis needs at least one second",
            d.file
        )));
    }
    Ok(())
}

/// Simulates axis `a` of `axes` (with the other axis when `a` is coupled to it) and returns
/// its measured channel: positions, or accelerations at the sample instants as the mean of
/// the left and right limits (CONTRACTS §1).
pub fn simulate_channel(
    axes: &Axes,
    a: usize,
    ts_s: f64,
    cmd: &[Vec<f64>; 2],
    channel: Channel,
) -> Result<Vec<f64>, ModelError> {
    let opts = SimOptions::default();
    let coupled = axis_of(axes, a)
        .effects
        .iter()
        .any(|e| matches!(e, Effect::AxisCoupling { source_axis, coefficient } if *source_axis != a && *coefficient != 0.0));
    if !coupled {
        let mut v = VirtualAxis::from_axes(axes, a, ts_s, opts)?;
        return match channel {
            Channel::Pos => v.simulate(&cmd[a]),
            Channel::Acc => Ok(v.simulate_trace(&cmd[a])?.acceleration_mm_s2),
        };
    }
    let pairs: Vec<[f64; 2]> = cmd[0].iter().zip(&cmd[1]).map(|(&x, &y)| [x, y]).collect();
    let mut p = VirtualPrinter::new(axes, ts_s, opts)?;
    let tr = p.simulate_trace(&pairs)?;
    let v = match channel {
        Channel::Pos => tr.position_mm,
        Channel::Acc => tr.acceleration_mm_s2,
    };
    Ok(v.iter().map(|q| q[a]).collect())
}

fn axis_of(axes: &Axes, a: usize) -> &crate::profile::MotionAxis {
    if a == 0 {
        &axes.x
    } else {
        &axes.y
    }
}

fn axis_of_mut(axes: &mut Axes, a: usize) -> &mut crate::profile::MotionAxis {
    if a == 0 {
        &mut axes.x
    } else {
        &mut axes.y
    }
}

/// Per sample: 0 not compared, 1 fitted, 2 held out.
#[derive(Debug, Clone)]
struct Split {
    class: Vec<u8>,
    n_fit: usize,
    n_val: usize,
}

const FIT: u8 = 1;
const VAL: u8 = 2;

impl Split {
    fn new(n: usize, ts: f64, skip_start: usize) -> Split {
        let block = ((BLOCK_S / ts).round() as usize).max(20);
        let mut class = vec![0u8; n];
        let (mut n_fit, mut n_val) = (0, 0);
        // The last sample's acceleration depends on what follows the recording.
        for (k, c) in class.iter_mut().enumerate().take(n - 1).skip(skip_start) {
            if (k / block) % HOLD_OUT_EVERY == HOLD_OUT_EVERY - 1 {
                *c = VAL;
                n_val += 1;
            } else {
                *c = FIT;
                n_fit += 1;
            }
        }
        Split {
            class,
            n_fit,
            n_val,
        }
    }
}

/// Residual energies with the sensor bias (the fitted samples' mean residual) removed.
#[derive(Debug, Clone, Copy)]
struct Stats {
    bias: f64,
    rss_fit: f64,
    rss_val: f64,
}

fn stats(meas: &[f64], sim: &[f64], s: &Split) -> Stats {
    let mut sum = 0.0;
    for k in 0..meas.len() {
        if s.class[k] == FIT {
            sum += meas[k] - sim[k];
        }
    }
    let bias = sum / s.n_fit.max(1) as f64;
    let (mut rf, mut rv) = (0.0, 0.0);
    for k in 0..meas.len() {
        let r = meas[k] - sim[k] - bias;
        match s.class[k] {
            FIT => rf += r * r,
            VAL => rv += r * r,
            _ => {}
        }
    }
    Stats {
        bias,
        rss_fit: rf,
        rss_val: rv,
    }
}

impl Stats {
    fn rms_fit(&self, s: &Split) -> f64 {
        (self.rss_fit / s.n_fit.max(1) as f64).sqrt()
    }
    fn rms_val(&self, s: &Split) -> f64 {
        (self.rss_val / s.n_val.max(1) as f64).sqrt()
    }
    fn rms_all(&self, s: &Split) -> f64 {
        ((self.rss_fit + self.rss_val) / (s.n_fit + s.n_val).max(1) as f64).sqrt()
    }
}

/// The sensor-noise RMS from the data alone: the fourth difference of the residual over
/// runs of compared samples suppresses anything smooth (a component at a tenth of the
/// sample rate by 0.15) while white noise keeps a variance of 70 σ²; the median absolute
/// value makes it robust to the steps that friction puts into an acceleration.
fn noise_rms(residual: &[f64], s: &Split) -> f64 {
    let mut d = Vec::with_capacity(residual.len());
    for k in 4..residual.len() {
        if (k - 4..=k).all(|j| s.class[j] != 0) {
            let r = &residual[k - 4..=k];
            d.push((r[0] - 4.0 * r[1] + 6.0 * r[2] - 4.0 * r[3] + r[4]).abs());
        }
    }
    if d.is_empty() {
        return 0.0;
    }
    let mid = d.len() / 2;
    let (_, med, _) = d.select_nth_unstable_by(mid, f64::total_cmp);
    1.482_602_2 * *med / 70f64.sqrt()
}

/// Typical magnitudes of the axis' motion, for step sizes and bounds.
#[derive(Debug, Clone, Copy)]
struct Scales {
    force_mn: f64,
    speed_mm_s: f64,
    position_mm: f64,
    deflection_mm: f64,
}

fn scales(cmd: &[f64], ts: f64, model: &AxisModel) -> Scales {
    let n = cmd.len();
    let (mut v2, mut a2, mut p2) = (0.0, 0.0, 0.0);
    for k in 1..n - 1 {
        let v = (cmd[k + 1] - cmd[k - 1]) / (2.0 * ts);
        let a = (cmd[k + 1] - 2.0 * cmd[k] + cmd[k - 1]) / (ts * ts);
        v2 += v * v;
        a2 += a * a;
        p2 += cmd[k] * cmd[k];
    }
    let m = (n - 2).max(1) as f64;
    let force = (model.mass_kg * (a2 / m).sqrt()).max(1.0);
    Scales {
        force_mn: force,
        speed_mm_s: (v2 / m).sqrt().max(1.0),
        position_mm: (p2 / m).sqrt().max(1.0),
        deflection_mm: force / model.stiffness_kg_s2,
    }
}

/// One axis' fitting problem: the model is `base` plus the effects a parameter vector
/// builds; the data is the measured channel.
struct Problem<'a> {
    data: &'a DiagData,
    a: usize,
    channel: Channel,
    meas: &'a [f64],
    split: &'a Split,
    base: Axes,
}

impl Problem<'_> {
    fn eval(&self, extra: &[Effect]) -> Result<Vec<f64>, ModelError> {
        EVALS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let t = std::time::Instant::now();
        let mut axes = self.base.clone();
        axis_of_mut(&mut axes, self.a)
            .effects
            .extend_from_slice(extra);
        let r = simulate_channel(
            &axes,
            self.a,
            self.data.ts_s,
            &self.data.cmd_mm,
            self.channel,
        );
        EVAL_US.fetch_add(
            t.elapsed().as_micros() as usize,
            std::sync::atomic::Ordering::Relaxed,
        );
        r
    }
}

/// A fitted parameter vector with its simulation.
#[derive(Debug, Clone)]
struct Fitted {
    theta: Vec<f64>,
    sim: Vec<f64>,
    stats: Stats,
}

/// Lower and upper bounds of the parameters, and their finite-difference steps.
#[derive(Debug, Clone)]
struct Bounds {
    lo: Vec<f64>,
    hi: Vec<f64>,
    h: Vec<f64>,
}

/// Bounded Levenberg–Marquardt on the fitted samples (bias removed), forward-difference
/// Jacobian at the start (steps `h`, turned inwards at a bound), Broyden updates after.
fn levenberg_marquardt(
    p: &Problem,
    build: &(dyn Fn(&[f64]) -> Vec<Effect> + Sync),
    theta0: &[f64],
    bounds: &Bounds,
    max_iter: usize,
    start: Option<(Vec<f64>, Vec<Vec<f64>>)>,
) -> Result<Fitted, ModelError> {
    let (lo, hi, h) = (&bounds.lo[..], &bounds.hi[..], &bounds.h[..]);
    let np = theta0.len();
    let clamp = |t: &mut [f64]| {
        for j in 0..np {
            t[j] = t[j].clamp(lo[j], hi[j]);
        }
    };
    let mut theta = theta0.to_vec();
    clamp(&mut theta);
    let (mut y, mut jac) = match start {
        Some(known) => known,
        None => {
            let (y, cols) = rayon::join(
                || p.eval(&build(&theta)),
                || {
                    (0..np)
                        .into_par_iter()
                        .map(|j| {
                            let mut t = theta.clone();
                            let step = if t[j] + h[j] <= hi[j] { h[j] } else { -h[j] };
                            t[j] += step;
                            Ok((step, p.eval(&build(&t))?))
                        })
                        .collect::<Result<Vec<(f64, Vec<f64>)>, ModelError>>()
                },
            );
            let y = y?;
            let jac = cols?
                .into_iter()
                .map(|(step, mut c)| {
                    c.iter_mut().zip(&y).for_each(|(v, b)| *v = (*v - b) / step);
                    c
                })
                .collect();
            (y, jac)
        }
    };
    let mut st = stats(p.meas, &y, p.split);
    let scale: Vec<f64> = h.iter().map(|v| 1.0 / (v * v)).collect();
    let mut lambda = 1e-4;
    let fit_rows: Vec<usize> = (0..y.len()).filter(|&k| p.split.class[k] == FIT).collect();
    for _ in 0..max_iter {
        // Normal equations on the centred fitted rows.
        let nf = fit_rows.len() as f64;
        let mean_j: Vec<f64> = jac
            .iter()
            .map(|c| fit_rows.iter().map(|&k| c[k]).sum::<f64>() / nf)
            .collect();
        let mut a = DMatrix::<f64>::zeros(np, np);
        let mut g = DVector::<f64>::zeros(np);
        for &k in &fit_rows {
            let r = p.meas[k] - y[k] - st.bias;
            for i in 0..np {
                let ji = jac[i][k] - mean_j[i];
                g[i] += ji * r;
                for j in 0..=i {
                    a[(i, j)] += ji * (jac[j][k] - mean_j[j]);
                }
            }
        }
        for i in 0..np {
            for j in 0..i {
                a[(j, i)] = a[(i, j)];
            }
        }
        let mut accepted = false;
        for _ in 0..8 {
            let mut m = a.clone();
            for i in 0..np {
                m[(i, i)] += lambda * a[(i, i)].max(1e-300);
            }
            let Some(chol) = m.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let step = chol.solve(&g);
            let mut t = theta.clone();
            for j in 0..np {
                t[j] += step[j];
            }
            clamp(&mut t);
            let moved = (0..np).any(|j| (t[j] - theta[j]).abs() > 1e-9 * h[j]);
            if !moved {
                break;
            }
            let yn = p.eval(&build(&t))?;
            let sn = stats(p.meas, &yn, p.split);
            if sn.rss_fit < st.rss_fit {
                // Broyden: J += (Δy − J Δθ) (D Δθ)ᵀ / (Δθᵀ D Δθ), D = diag(1/h²).
                let dt: Vec<f64> = (0..np).map(|j| t[j] - theta[j]).collect();
                let den: f64 = (0..np).map(|j| dt[j] * dt[j] * scale[j]).sum();
                if den > 0.0 {
                    for k in 0..y.len() {
                        let pred: f64 = (0..np).map(|j| jac[j][k] * dt[j]).sum();
                        let e = (yn[k] - y[k]) - pred;
                        if e != 0.0 {
                            for j in 0..np {
                                jac[j][k] += e * dt[j] * scale[j] / den;
                            }
                        }
                    }
                }
                let gain = (st.rss_fit - sn.rss_fit) / st.rss_fit.max(1e-300);
                theta = t;
                y = yn;
                st = sn;
                lambda = (lambda / 3.0).max(1e-9);
                accepted = gain > 2e-5;
                break;
            }
            lambda *= 8.0;
        }
        if !accepted {
            break;
        }
    }
    Ok(Fitted {
        theta,
        sim: y,
        stats: st,
    })
}

/// A candidate's fit against the current model.
#[derive(Debug, Clone)]
struct Trial {
    kind: Kind,
    fitted: Option<Fitted>,
    bic_gain: f64,
    validation_gain: f64,
    contribution_rms: f64,
    /// The information criterion's price of its parameters (nats).
    penalty: f64,
}

/// Start, bounds and steps of a candidate.
fn setup(kind: Kind, s: &Scales, ts: f64) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
    let inf = f64::INFINITY;
    match kind {
        Kind::Friction => (
            vec![0.0],
            vec![0.0],
            vec![3.0 * s.force_mn],
            vec![0.03 * s.force_mn],
        ),
        Kind::Drag => {
            let c = s.force_mn / (s.speed_mm_s * s.speed_mm_s);
            (vec![0.0], vec![0.0], vec![inf], vec![1e-3 * c])
        }
        Kind::Cable => {
            let c = s.force_mn / (s.position_mm * s.position_mm);
            (vec![0.0], vec![-inf], vec![inf], vec![1e-3 * c])
        }
        Kind::Backlash => (vec![0.0], vec![0.0], vec![10.0], vec![s.deflection_mm]),
        Kind::Slope => {
            let b = 5.0 / s.position_mm;
            (vec![0.0], vec![-b], vec![b], vec![1e-3 / s.position_mm])
        }
        Kind::Delay => (vec![0.0], vec![0.0], vec![0.5], vec![0.05 * ts]),
        Kind::Coupling => (vec![0.0], vec![-0.9], vec![0.9], vec![1e-3]),
        Kind::Mode => unreachable!("the second mode starts from its scan"),
    }
}

/// The second-mode scan. To first order in the modal mass ratio μ, a mode of frequency ω
/// and damping ζ changes the measured channel by two terms: the mode's own displacement
/// q = (G − 1)·y, G = (2ζωs + ω²)/(s² + 2ζωs + ω²), and the carriage's response to the
/// mode mass's inertia, −μ·G²·(m s²/(m s² + c s + k))·y (the reaction force is −μ m times
/// the mode mass's acceleration G·ÿ, and it is seen through G again). For each (f, ζ) on a
/// grid both amplitudes are fitted by least squares (positive), and the grid point that
/// removes the most fitted residual energy starts the full fit. Returns (f, ζ, μ) and the
/// number of grid points.
fn mode_scan(
    sim: &[f64],
    meas: &[f64],
    st: &Stats,
    split: &Split,
    ts: f64,
    axis_model: &AxisModel,
) -> Option<((f64, f64, f64), usize, f64)> {
    let f_lo = 5.0;
    let f_hi = (0.4 / ts).min(1000.0);
    let octaves = (f_hi / f_lo).log2();
    let steps = (octaves * MODE_STEPS_PER_OCTAVE).ceil() as usize;
    let grid: Vec<(f64, f64)> = (0..=steps)
        .flat_map(|i| {
            let f = f_lo * 2f64.powf(i as f64 / MODE_STEPS_PER_OCTAVE);
            MODE_DAMPING.iter().map(move |&z| (f, z))
        })
        .collect();
    // Inner products by Parseval: x = the simulation (from its first value), q = the fitted
    // samples' residual (zero elsewhere), padded to a power of two (the wrap-around of a
    // circular transform only blurs a start, which is all the scan gives). Σ s² over the
    // fitted samples is taken as their share of the whole.
    let n = sim.len();
    let nfft = n.next_power_of_two();
    let mut z: Vec<Complex64> = vec![Complex64::new(0.0, 0.0); nfft];
    for k in 0..n {
        let q = if split.class[k] == FIT {
            meas[k] - sim[k] - st.bias
        } else {
            0.0
        };
        z[k] = Complex64::new(sim[k] - sim[0], q);
    }
    FftPlanner::<f64>::new()
        .plan_fft_forward(nfft)
        .process(&mut z);
    let half = nfft / 2;
    let dw = std::f64::consts::TAU / (nfft as f64 * ts);
    let (m, c, k_s) = (
        axis_model.mass_kg,
        axis_model.damping_kg_s,
        axis_model.stiffness_kg_s2,
    );
    // Per bin: ω, X, Q, and X seen through the carriage's inertial part m s²/(m s² + c s + k).
    let bins: Vec<(f64, Complex64, Complex64, Complex64, f64)> = (0..=half)
        .map(|j| {
            let zj = z[j];
            let zc = z[(nfft - j) % nfft].conj();
            let x = (zj + zc) * 0.5;
            let q = (zj - zc) * Complex64::new(0.0, -0.5);
            let w = dw * j as f64;
            let inertial = Complex64::new(-m * w * w, 0.0) / Complex64::new(k_s - m * w * w, c * w);
            let weight = if j == 0 || j == half { 1.0 } else { 2.0 };
            (w, x, q, x * inertial, weight)
        })
        .collect();
    let share = split.n_fit as f64 / n as f64;
    let best = grid
        .par_iter()
        .filter_map(|&(f, zeta)| {
            let w0 = std::f64::consts::TAU * f;
            let (mut a11, mut a12, mut a22, mut b1, mut b2) = (0.0, 0.0, 0.0, 0.0, 0.0);
            for &(w, x, q, xi, weight) in &bins {
                let num = Complex64::new(w0 * w0, 2.0 * zeta * w0 * w);
                let g = num / Complex64::new(w0 * w0 - w * w, 2.0 * zeta * w0 * w);
                let s1 = (g - 1.0) * x;
                let s2 = -(g * g) * xi;
                a11 += weight * s1.norm_sqr();
                a12 += weight * (s1 * s2.conj()).re;
                a22 += weight * s2.norm_sqr();
                b1 += weight * (s1 * q.conj()).re;
                b2 += weight * (s2 * q.conj()).re;
            }
            let norm = 1.0 / nfft as f64;
            let (a11, a12, a22) = (a11 * norm * share, a12 * norm * share, a22 * norm * share);
            let (b1, b2) = (b1 * norm, b2 * norm);
            let det = a11 * a22 - a12 * a12;
            if det.is_nan() || det <= 0.0 {
                return None;
            }
            let c1 = (a22 * b1 - a12 * b2) / det;
            let c2 = (a11 * b2 - a12 * b1) / det;
            if c1 <= 0.0 || c2 <= 0.0 {
                // One term alone, the other's coefficient at zero.
                let one = [(b1, a11), (b2, a22)]
                    .into_iter()
                    .filter(|(b, a)| *b > 0.0 && *a > 0.0)
                    .map(|(b, a)| b * b / a)
                    .fold(0.0, f64::max);
                let mu = if b2 > 0.0 && a22 > 0.0 && b2 * b2 / a22 >= one {
                    b2 / a22
                } else {
                    MODE_MASS_RATIO
                };
                return (one > 0.0).then_some((one, f, zeta, mu));
            }
            Some((c1 * b1 + c2 * b2, f, zeta, c2))
        })
        .max_by(|a, b| a.0.total_cmp(&b.0))?;
    Some((
        (best.1, best.2, best.3.clamp(0.005, 0.3)),
        grid.len(),
        best.0,
    ))
}

/// A candidate's first look: its start, and the fitted residual energy the linearised
/// model says it removes.
struct Screen {
    kind: Kind,
    predicted: f64,
    theta0: Vec<f64>,
    bounds: Bounds,
    /// The forward-difference sensitivity (one-parameter candidates).
    jac: Option<Vec<f64>>,
    /// The simulation at `theta0` when it is not the current model's.
    start_sim: Option<Vec<f64>>,
    penalty: f64,
}

/// Screens candidate `kind` on top of the current model: one simulation with a small
/// parameter step for a one-parameter effect (the base point is the current model), the
/// frequency scan for a second mode.
fn screen(
    p: &Problem,
    kind: Kind,
    current: &Fitted,
    s: &Scales,
) -> Result<Option<Screen>, ModelError> {
    let ts = p.data.ts_s;
    let nf = p.split.n_fit as f64;
    if kind == Kind::Mode {
        let model = axis_of(&p.base, p.a).model;
        let t = std::time::Instant::now();
        let scan = mode_scan(&current.sim, p.meas, &current.stats, p.split, ts, &model);
        if std::env::var_os("HFBF_DIAG_DEBUG").is_some() {
            eprintln!("[diag] mode scan {} ms", t.elapsed().as_millis());
        }
        let Some(((f0, z0, mu0), n_grid, gain)) = scan else {
            return Ok(None);
        };
        return Ok(Some(Screen {
            kind,
            predicted: gain,
            theta0: vec![f0, z0, mu0],
            bounds: Bounds {
                lo: vec![0.7 * f0, 0.002, 0.005],
                hi: vec![(1.4 * f0).min(0.45 / ts), 0.7, 0.3],
                h: vec![1e-3 * f0, 0.02 * z0, 0.02 * mu0],
            },
            jac: None,
            start_sim: None,
            penalty: 3.0 * nf.ln() + 2.0 * (n_grid as f64).ln(),
        }));
    }
    let (theta0, lo, hi, h) = setup(kind, s, ts);
    let other = 1 - p.a;
    let mut t = theta0.clone();
    t[0] += h[0];
    let y = p.eval(&[kind.effect(&t, other)])?;
    let mut col: Vec<f64> = y
        .iter()
        .zip(&current.sim)
        .map(|(a, b)| (a - b) / h[0])
        .collect();
    let (mut step, mut predicted) = line_fit(p, &col, current);
    // Friction and play act far from linearly at small sizes (a carriage held by the
    // friction already in the profile hides a small play, and the linearised step can even
    // have the wrong sign): they are probed at 4, 16 (friction) or up to 256 (play) times the first size too, by
    // their actual residual, and the best probe starts the fit with its secant.
    let mut start_sim = None;
    let mut theta0 = theta0;
    if matches!(kind, Kind::Friction | Kind::Backlash) {
        // (Friction is probed less far: the simulator's cost grows with the force.)
        let sizes: &[f64] = if kind == Kind::Friction {
            &[4.0, 16.0]
        } else {
            &[4.0, 16.0, 64.0, 256.0]
        };
        let probes: Vec<(f64, Vec<f64>, Stats)> = sizes
            .par_iter()
            .map(|&f| {
                let t = (f * h[0]).min(hi[0]);
                let y = p.eval(&[kind.effect(&[t], other)])?;
                let st = stats(p.meas, &y, p.split);
                Ok((t, y, st))
            })
            .collect::<Result<_, ModelError>>()?;
        let first = stats(p.meas, &y, p.split);
        let mut best = (h[0], first.rss_fit);
        let mut best_sim = None;
        for (t, y, st) in probes {
            if st.rss_fit < best.1 {
                best = (t, st.rss_fit);
                best_sim = Some(y);
            }
        }
        if let Some(y) = best_sim {
            col = y
                .iter()
                .zip(&current.sim)
                .map(|(a, b)| (a - b) / best.0)
                .collect();
            predicted = (current.stats.rss_fit - best.1).max(0.0);
            step = best.0;
            theta0 = vec![best.0];
            start_sim = Some(y);
        } else if first.rss_fit < current.stats.rss_fit {
            predicted = predicted.max(current.stats.rss_fit - first.rss_fit);
            step = step.max(h[0]);
        }
    }
    if start_sim.is_none() && theta0[0] + step <= lo[0] {
        predicted = 0.0;
    }
    Ok(Some(Screen {
        kind,
        predicted,
        theta0,
        bounds: Bounds { lo, hi, h },
        jac: Some(col),
        start_sim,
        penalty: nf.ln(),
    }))
}

/// Centred one-column least squares of the fitted rows' residual on `col`: the step and
/// the residual energy it removes.
fn line_fit(p: &Problem, col: &[f64], current: &Fitted) -> (f64, f64) {
    let rows = || (0..col.len()).filter(|&k| p.split.class[k] == FIT);
    let n = rows().count().max(1) as f64;
    let mx = rows().map(|k| col[k]).sum::<f64>() / n;
    let mr = rows().map(|k| p.meas[k] - current.sim[k]).sum::<f64>() / n;
    let (mut xx, mut xr) = (0.0, 0.0);
    for k in rows() {
        let x = col[k] - mx;
        xx += x * x;
        xr += x * (p.meas[k] - current.sim[k] - mr);
    }
    if xx > 0.0 {
        (xr / xx, xr * xr / xx)
    } else {
        (0.0, 0.0)
    }
}

/// Fits a screened candidate on top of the current model (`p.base`).
fn try_candidate(
    p: &Problem,
    sc: &Screen,
    current: &Fitted,
    noise: f64,
) -> Result<Trial, ModelError> {
    let other = 1 - p.a;
    let kind = sc.kind;
    let build = move |t: &[f64]| vec![kind.effect(t, other)];
    let start = match &sc.jac {
        Some(c) => Some((
            sc.start_sim.clone().unwrap_or_else(|| current.sim.clone()),
            vec![c.clone()],
        )),
        None => {
            // The scan's first-order start must beat the current model in full before a
            // fit is spent on it; its Jacobian is formed beside that check.
            let (y0, cols) = rayon::join(
                || p.eval(&build(&sc.theta0)),
                || {
                    (0..sc.theta0.len())
                        .into_par_iter()
                        .map(|j| {
                            let mut t = sc.theta0.clone();
                            t[j] += sc.bounds.h[j];
                            p.eval(&build(&t))
                        })
                        .collect::<Result<Vec<_>, ModelError>>()
                },
            );
            let y0 = y0?;
            if stats(p.meas, &y0, p.split).rss_fit >= current.stats.rss_fit {
                return Ok(Trial::none(kind));
            }
            let jac = cols?
                .into_iter()
                .zip(&sc.bounds.h)
                .map(|(mut c, h)| {
                    c.iter_mut().zip(&y0).for_each(|(v, b)| *v = (*v - b) / h);
                    c
                })
                .collect();
            Some((y0, jac))
        }
    };
    let iters = if kind == Kind::Mode { 8 } else { 10 };
    let fitted = levenberg_marquardt(p, &build, &sc.theta0, &sc.bounds, iters, start)?;
    if kind != Kind::Mode && fitted.theta[0] == 0.0 {
        return Ok(Trial::none(kind));
    }
    let nf = p.split.n_fit as f64;
    let bic_gain = nf * (current.stats.rss_fit / fitted.stats.rss_fit).ln() - sc.penalty;
    let validation_gain =
        (current.stats.rss_val - fitted.stats.rss_val) / (noise * noise).max(1e-300);
    let mut c2 = 0.0;
    let mut n = 0usize;
    for k in 0..fitted.sim.len() {
        if p.split.class[k] != 0 {
            let d = fitted.sim[k] - current.sim[k];
            c2 += d * d;
            n += 1;
        }
    }
    Ok(Trial {
        kind,
        contribution_rms: (c2 / n.max(1) as f64).sqrt(),
        fitted: Some(fitted),
        bic_gain,
        validation_gain,
        penalty: sc.penalty,
    })
}

impl Trial {
    fn none(kind: Kind) -> Trial {
        Trial {
            kind,
            fitted: None,
            bic_gain: f64::NEG_INFINITY,
            validation_gain: 0.0,
            contribution_rms: 0.0,
            penalty: 0.0,
        }
    }

    /// `None` if accepted, else why not.
    fn rejection(&self, noise: f64, min_contribution: f64) -> Option<String> {
        if self.fitted.is_none() {
            return Some("its best fit is zero (or of the wrong sign)".into());
        }
        if self.bic_gain <= 0.0 {
            return Some(format!(
                "not supported by the information criterion (BIC gain {:.1})",
                self.bic_gain
            ));
        }
        if self.validation_gain < MIN_VALIDATION_GAIN {
            return Some(format!(
                "does not improve the held-out samples enough ({:.1} noise variances)",
                self.validation_gain
            ));
        }
        if self.contribution_rms < min_contribution * noise {
            return Some(format!(
                "too small to be physics ({:.3} of the noise RMS)",
                self.contribution_rms / noise
            ));
        }
        None
    }
}

/// Diagnoses axis `a`.
pub(crate) fn diagnose_axis(
    data: &DiagData,
    profile: &Profile,
    a: usize,
) -> Result<AxisDiagnosis, DiagError> {
    let name = ["x", "y"][a];
    let rec = data.meas[a].as_ref().expect("caller checked");
    let meas = &rec.values;
    let n = data.len();
    let ts = data.ts_s;
    let model = axis_of(&profile.axes, a).model;
    // A recording that starts in motion starts with a transient the simulation (from rest)
    // does not have: skip five time constants of the axis, at most a third of the data.
    let moving_at_start =
        (0..2).any(|b| data.has_cmd[b] && (data.cmd_mm[b][1] - data.cmd_mm[b][0]).abs() > 1e-9);
    let skip = if moving_at_start {
        let decay = model.damping_kg_s / (2.0 * model.mass_kg);
        (((5.0 / decay.max(1e-3)) / ts) as usize).min(n / 3)
    } else {
        0
    };
    let split = Split::new(n, ts, skip);
    let base = profile.axes.clone();
    let p0 = Problem {
        data,
        a,
        channel: rec.channel,
        meas,
        split: &split,
        base: base.clone(),
    };
    let sim0 = p0.eval(&[])?;
    let st0 = stats(meas, &sim0, &split);
    let residual0: Vec<f64> = meas
        .iter()
        .zip(&sim0)
        .map(|(m, s)| m - s - st0.bias)
        .collect();
    let noise = noise_rms(&residual0, &split);
    let before_rms = st0.rms_all(&split);
    // Is the linear model itself far off?
    let used: Vec<usize> = (0..n).filter(|&k| split.class[k] != 0).collect();
    let mean_m = used.iter().map(|&k| meas[k]).sum::<f64>() / used.len() as f64;
    let var_m = used
        .iter()
        .map(|&k| (meas[k] - mean_m).powi(2))
        .sum::<f64>()
        / used.len() as f64;
    let vaf = 1.0 - before_rms * before_rms / var_m.max(1e-300);
    if vaf < MIN_VAF && before_rms > 3.0 * noise {
        return Err(DiagError::Unusable(format!(
            "{}: axis {name}: the profile's model explains only {:.0} % of the measured {} (residual RMS {:.4} against a noise floor of {:.4}): its mass, damping or stiffness is far off — run `hfbf-gcode calibrate fit` on a calibration recording first, then diagnose with the fitted profile",
            data.file,
            100.0 * vaf.max(0.0),
            if rec.channel == Channel::Acc { "acceleration" } else { "position" },
            before_rms,
            noise
        )));
    }
    let sc = scales(&data.cmd_mm[a], ts, &model);
    let other_moves = {
        let b = 1 - a;
        data.has_cmd[b] && {
            let c = &data.cmd_mm[b];
            let lo = c.iter().cloned().fold(f64::INFINITY, f64::min);
            let hi = c.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            hi - lo > 1e-3
        }
    };
    let kinds: Vec<Kind> = ALL_KINDS
        .iter()
        .copied()
        .filter(|&k| match k {
            Kind::Delay => !data.clock_from_data,
            Kind::Coupling => other_moves,
            _ => true,
        })
        .collect();
    let mut accepted: Vec<(Kind, Vec<f64>, Trial)> = Vec::new();
    let mut current = Fitted {
        theta: Vec::new(),
        sim: sim0.clone(),
        stats: st0,
    };
    let mut rejected = Vec::new();
    let mut negligible: Vec<Kind> = Vec::new();
    let min_contribution = if data.clock_from_data {
        MIN_CONTRIBUTION_ALIGNED
    } else {
        MIN_CONTRIBUTION
    };
    let mut problem = p0;
    while accepted.len() < MAX_FINDINGS {
        let todo: Vec<Kind> = kinds
            .iter()
            .copied()
            .filter(|k| !accepted.iter().any(|(a, _, _)| a == k))
            .collect();
        if todo.is_empty() {
            break;
        }
        // Screen everything; fit in full the few the linearised model ranks first (whose
        // linearised gain is at least a quarter of their penalty: the linearisation of
        // friction or backlash can understate them).
        let todo: Vec<Kind> = todo
            .into_iter()
            .filter(|k| negligible.iter().all(|n| n != k))
            .collect();
        let mut screens: Vec<Screen> = todo
            .par_iter()
            .map(|&k| screen(&problem, k, &current, &sc))
            .collect::<Result<Vec<_>, _>>()?
            .into_iter()
            .flatten()
            .collect();
        let var = (noise * noise).max(1e-300);
        if std::env::var_os("HFBF_DIAG_DEBUG").is_some() {
            for sc in &screens {
                eprintln!(
                    "[diag {name} screen {}] {:>20} predicted {:.1} σ² (penalty {:.1}) from {:?}",
                    accepted.len(),
                    sc.kind.name(),
                    sc.predicted / var,
                    sc.penalty,
                    sc.theta0
                );
            }
        }
        // A candidate that explains almost nothing now will not after a finding is added:
        // it is not screened again.
        negligible.extend(
            screens
                .iter()
                .filter(|s| s.predicted / var < 0.1 * s.penalty)
                .map(|s| s.kind),
        );
        screens.sort_by(|x, y| {
            (y.predicted / var - y.penalty).total_cmp(&(x.predicted / var - x.penalty))
        });
        let chosen: Vec<&Screen> = screens
            .iter()
            .enumerate()
            .filter(|(i, s)| *i < FULL_FITS && s.predicted / var > 0.25 * s.penalty)
            .map(|(_, s)| s)
            .collect();
        let trials: Vec<Trial> = chosen
            .par_iter()
            .map(|s| try_candidate(&problem, s, &current, noise))
            .collect::<Result<_, _>>()?;
        if std::env::var_os("HFBF_DIAG_DEBUG").is_some() {
            for t in &trials {
                eprintln!(
                    "[diag {name} round {}] {:>20} θ={:?} bic={:.1} val={:.1} contrib={:.3e} ({:.3} σ)",
                    accepted.len(),
                    t.kind.name(),
                    t.fitted.as_ref().map(|f| f.theta.clone()),
                    t.bic_gain,
                    t.validation_gain,
                    t.contribution_rms,
                    t.contribution_rms / noise
                );
            }
        }
        let best = trials
            .iter()
            .filter(|t| t.rejection(noise, min_contribution).is_none())
            .max_by(|x, y| x.bic_gain.total_cmp(&y.bic_gain))
            .cloned();
        rejected = kinds
            .iter()
            .filter(|k| !accepted.iter().any(|(a, _, _)| a == *k))
            .filter(|k| best.as_ref().is_none_or(|b| b.kind != **k))
            .map(|&k| {
                let reason = if let Some(t) = trials.iter().find(|t| t.kind == k) {
                    t.rejection(noise, min_contribution).unwrap_or_else(|| "a better candidate was taken".into())
                } else if let Some(s) = screens.iter().find(|s| s.kind == k) {
                    format!(
                        "its linearised gain ({:.1} noise variances) is below what the information criterion asks ({:.1})",
                        s.predicted / var,
                        s.penalty
                    )
                } else {
                    "explains nothing here (screened out earlier, or no start for it)".into()
                };
                Rejected {
                    effect: k.name(),
                    reason,
                }
            })
            .collect();
        let Some(best) = best else { break };
        let fitted = best.fitted.clone().expect("accepted trials are fitted");
        let effect = best.kind.effect(&fitted.theta, 1 - a);
        axis_of_mut(&mut problem.base, a).effects.push(effect);
        current = Fitted {
            theta: Vec::new(),
            sim: fitted.sim.clone(),
            stats: fitted.stats,
        };
        accepted.push((best.kind, fitted.theta.clone(), best));
    }
    // Several findings: refit them together (each was fitted with the later ones absent),
    // then drop any that the others make redundant (its own held-out gain or BIC gain in
    // the joint model too small), and order them by what each adds to the rest.
    let jp = Problem {
        data,
        a,
        channel: rec.channel,
        meas,
        split: &split,
        base: base.clone(),
    };
    for _pass in 0..3 {
        if accepted.len() < 2 {
            break;
        }
        let joint = joint_refine(&jp, &accepted, &sc)?;
        if joint.stats.rss_fit < current.stats.rss_fit {
            let mut i = 0;
            for (_, theta, _) in accepted.iter_mut() {
                let sz = theta.len();
                theta.copy_from_slice(&joint.theta[i..i + sz]);
                i += sz;
            }
            current = joint;
        }
        let without: Vec<Stats> = (0..accepted.len())
            .into_par_iter()
            .map(|i| {
                let rest: Vec<Effect> = accepted
                    .iter()
                    .enumerate()
                    .filter(|(j, _)| *j != i)
                    .map(|(_, (k, t, _))| k.effect(t, 1 - a))
                    .collect();
                jp.eval(&rest).map(|y| stats(meas, &y, &split))
            })
            .collect::<Result<_, _>>()?;
        let nf = split.n_fit as f64;
        let var = (noise * noise).max(1e-300);
        let marginal: Vec<(f64, f64, f64)> = without
            .iter()
            .zip(&accepted)
            .map(|(w, (_, _, trial))| {
                (
                    w.rss_fit - current.stats.rss_fit,
                    (w.rss_val - current.stats.rss_val) / var,
                    nf * (w.rss_fit / current.stats.rss_fit).ln() - trial.penalty,
                )
            })
            .collect();
        let keep: Vec<bool> = accepted
            .iter()
            .zip(&marginal)
            .map(|((k, t, _), m)| {
                let zero = *k != Kind::Mode && t[0] == 0.0;
                !zero && m.1 >= MIN_VALIDATION_GAIN && m.2 > 0.0
            })
            .collect();
        if keep.iter().all(|&k| k) {
            let mut order: Vec<usize> = (0..accepted.len()).collect();
            order.sort_by(|&i, &j| marginal[j].0.total_cmp(&marginal[i].0));
            let mut sorted = Vec::new();
            for i in order {
                let mut entry = accepted[i].clone();
                entry.2.bic_gain = marginal[i].2;
                sorted.push(entry);
            }
            accepted = sorted;
            break;
        }
        let mut i = 0;
        accepted.retain(|_| {
            let k = keep[i];
            i += 1;
            k
        });
        let effects: Vec<Effect> = accepted
            .iter()
            .map(|(k, t, _)| k.effect(t, 1 - a))
            .collect();
        let y = jp.eval(&effects)?;
        current = Fitted {
            theta: Vec::new(),
            stats: stats(meas, &y, &split),
            sim: y,
        };
    }
    // Cumulative figures per finding, in order.
    let effects: Vec<Effect> = accepted
        .iter()
        .map(|(k, t, _)| k.effect(t, 1 - a))
        .collect();
    let prefix_sims: Vec<Vec<f64>> = (1..effects.len())
        .into_par_iter()
        .map(|i| {
            let p = Problem {
                data,
                a,
                channel: rec.channel,
                meas,
                split: &split,
                base: base.clone(),
            };
            p.eval(&effects[..i])
        })
        .collect::<Result<_, _>>()?;
    let mut prev_stats = st0;
    let mut prev_sim: &[f64] = &sim0;
    let mut findings = Vec::new();
    let final_sim = current.sim.clone();
    let t_s: Vec<f64> = (0..n).map(|k| data.t0_s + k as f64 * ts).collect();
    let used_mask: Vec<bool> = split.class.iter().map(|&c| c != 0).collect();
    for (i, ((kind, _, trial), effect)) in accepted.iter().zip(&effects).enumerate() {
        let sim_i: &[f64] = if i + 1 == effects.len() {
            &final_sim
        } else {
            &prefix_sims[i]
        };
        let st_i = stats(meas, sim_i, &split);
        let contribution: Vec<f64> = sim_i.iter().zip(prev_sim).map(|(x, y)| x - y).collect();
        let c_rms = {
            let s: f64 = used.iter().map(|&k| contribution[k].powi(2)).sum();
            (s / used.len() as f64).sqrt()
        };
        let (windows, shared) =
            locate::windows(&t_s, &used_mask, &contribution, &data.cmd_mm, a, ts, None);
        findings.push(Finding {
            effect: kind.name(),
            parameters: effect.parameters_json(),
            residual_rms_after: st_i.rms_fit(&split),
            validation_rms_before: prev_stats.rms_val(&split),
            validation_rms_after: st_i.rms_val(&split),
            explanation: explain::sentence(
                *effect,
                name,
                rec.channel,
                c_rms,
                noise,
                &model,
                &sc_summary(&sc),
                &shared,
                windows.len(),
            ),
            contribution_rms: c_rms,
            bic_gain: trial.bic_gain,
            as_effect: *effect,
        });
        prev_stats = st_i;
        prev_sim = sim_i;
    }
    let st_final = stats(meas, &final_sim, &split);
    if std::env::var_os("HFBF_DIAG_DEBUG").is_some() {
        eprintln!(
            "[diag {name}] {} simulations so far, {} ms in them",
            EVALS.load(std::sync::atomic::Ordering::Relaxed),
            EVAL_US.load(std::sync::atomic::Ordering::Relaxed) / 1000
        );
    }
    let mismatch: Vec<f64> = final_sim.iter().zip(&sim0).map(|(x, y)| x - y).collect();
    let (mismatch_windows, shared_condition) = if findings.is_empty() {
        locate::windows(
            &t_s,
            &used_mask,
            &residual0,
            &data.cmd_mm,
            a,
            ts,
            Some(noise),
        )
    } else {
        locate::windows(&t_s, &used_mask, &mismatch, &data.cmd_mm, a, ts, None)
    };
    Ok(AxisDiagnosis {
        axis: name,
        channel: rec.channel.name(),
        residual_rms_before: before_rms,
        residual_rms_after: st_final.rms_all(&split),
        noise_rms: noise,
        sensor_bias: st_final.bias,
        mismatch_windows,
        shared_condition,
        findings,
        rejected,
        samples: [used.len(), split.n_fit, split.n_val],
        plot: PlotSignals {
            t_s,
            measured: meas.iter().map(|m| m - st_final.bias).collect(),
            before: sim0.iter().map(|s| s + st0.bias - st_final.bias).collect(),
            after: final_sim,
            used: used_mask,
        },
    })
}

/// Refits the parameters of all `accepted` findings together.
fn joint_refine(
    p: &Problem,
    accepted: &[(Kind, Vec<f64>, Trial)],
    sc: &Scales,
) -> Result<Fitted, ModelError> {
    let ts = p.data.ts_s;
    let other = 1 - p.a;
    let sizes: Vec<usize> = accepted.iter().map(|(_, t, _)| t.len()).collect();
    let kinds: Vec<Kind> = accepted.iter().map(|(k, _, _)| *k).collect();
    let build = |t: &[f64]| {
        let mut out = Vec::new();
        let mut i = 0;
        for (k, &sz) in kinds.iter().zip(&sizes) {
            out.push(k.effect(&t[i..i + sz], other));
            i += sz;
        }
        out
    };
    let (mut t0, mut lo, mut hi, mut h) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (k, theta, _) in accepted {
        if *k == Kind::Mode {
            lo.extend([0.8 * theta[0], 0.002, 0.005]);
            hi.extend([(1.25 * theta[0]).min(0.45 / ts), 0.7, 0.3]);
            h.extend([1e-3 * theta[0], 0.02 * theta[1], 0.02 * theta[2]]);
        } else {
            let (_, l, u, s) = setup(*k, sc, ts);
            lo.extend(l);
            hi.extend(u);
            h.extend(s.iter().zip(theta).map(|(s, t)| s.max(1e-2 * t.abs())));
        }
        t0.extend_from_slice(theta);
    }
    levenberg_marquardt(p, &build, &t0, &Bounds { lo, hi, h }, 8, None)
}

/// The motion's scale in words-ready numbers.
pub(crate) struct MotionScale {
    pub force_mn: f64,
    pub speed_mm_s: f64,
    pub position_mm: f64,
}

fn sc_summary(s: &Scales) -> MotionScale {
    MotionScale {
        force_mn: s.force_mn,
        speed_mm_s: s.speed_mm_s,
        position_mm: s.position_mm,
    }
}
