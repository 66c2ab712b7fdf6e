//! Input–output identification of one axis from its command and a measured channel.
//!
//! Model (per unit mass, CONTRACTS §1, paper Eq. 29 with Coulomb friction):
//! ÿ + 2ζω ẏ + ω² y = 2ζω u̇ + ω² u − φ·sgn(ẏ), u the command under first-order hold,
//! φ = F/m the friction per unit mass. The measured channel is
//! `acc = g·ÿ + b` (accelerometer: gain g, constant bias b) or `pos = g·y + b`.
//!
//! The fit is a time-domain output-error fit by variable projection: for a given (ω, ζ) the
//! model is exactly discretised under FOH and run over the command, which gives two
//! regressors — the response to u and the response to the friction force −sgn(ẏ) (the
//! sign of the linear response's velocity) — and the linear parameters (g, g·φ, b) follow
//! by least squares (Cholesky of the 3×3 normal equations). Levenberg–Marquardt moves
//! (ln ω, ζ) on the projected residual. Because friction and bias are in the model, they
//! do not bias ω and ζ (a ringdown-only fit would read the friction's energy loss as
//! damping). Accelerations at sample instants are the mean of their left and right limits
//! (u̇ from the central difference), as the simulator and CONTRACTS §1 define them.
//!
//! Standard errors: σ² (JᵀJ)⁻¹ over all five parameters at the optimum, σ² the residual
//! variance — correct for white measurement noise; unmodelled dynamics make them optimistic.

// Loops run over several sample arrays at once; an index reads best there.
#![allow(clippy::needless_range_loop)]

use nalgebra::{Cholesky, Matrix3, SMatrix, SVector, Vector3, U3};
use rayon::prelude::*;

use super::spectrum::{hann, welch, CrossSpectra};
use crate::model::DiscreteAxis;
use crate::profile::AxisModel;

/// The measured channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Channel {
    /// Acceleration (mm/s²).
    Acc,
    /// Position (mm).
    Pos,
}

impl Channel {
    /// `"acc"` or `"pos"`.
    pub fn name(self) -> &'static str {
        match self {
            Channel::Acc => "acc",
            Channel::Pos => "pos",
        }
    }
}

/// One axis' uniformly sampled data.
#[derive(Debug, Clone)]
pub struct AxisData {
    /// Sample time (s).
    pub ts_s: f64,
    /// Time of the first sample (s).
    pub t0_s: f64,
    /// Commanded position (mm).
    pub cmd_mm: Vec<f64>,
    /// Measured channel.
    pub meas: Vec<f64>,
    /// Which channel `meas` is.
    pub channel: Channel,
}

/// The identified axis.
#[derive(Debug, Clone, serde::Serialize)]
pub struct AxisFit {
    /// Natural frequency (Hz) and its standard error.
    pub frequency_hz: f64,
    /// Hz.
    pub frequency_se_hz: f64,
    /// Damping ratio and its standard error.
    pub damping_ratio: f64,
    /// See `damping_ratio`.
    pub damping_ratio_se: f64,
    /// The clock offset fitted beyond the command given (s; 0 when not fitted) and its
    /// standard error.
    pub clock_offset_s: f64,
    /// See `clock_offset_s`.
    pub clock_offset_se_s: f64,
    /// Coulomb friction per unit mass φ = F/m (mm/s²) and its standard error.
    pub friction_per_mass_mm_s2: f64,
    /// See `friction_per_mass_mm_s2`.
    pub friction_per_mass_se_mm_s2: f64,
    /// Sensor gain g (1 for a calibrated sensor) and its standard error.
    pub sensor_gain: f64,
    /// See `sensor_gain`.
    pub sensor_gain_se: f64,
    /// Constant sensor bias (channel units).
    pub sensor_bias: f64,
    /// RMS of the residual (channel units).
    pub residual_rms: f64,
    /// 100·(1 − var(residual)/var(measured)).
    pub variance_accounted_pct: f64,
    /// Samples used.
    pub samples: usize,
    /// Levenberg–Marquardt iterations.
    pub iterations: u32,
}

/// Why an axis cannot be fitted.
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    /// The data cannot determine the model.
    #[error("{0}")]
    Data(String),
}

/// One sample interval of the unit-mass axis at (ω, ζ) under first-order hold, as scalars
/// (the recursions are a few multiply-adds per sample): state transition Φ = [p00 p01;
/// p10 p11], the command's Γ0 = (a0, a1) and its slope's Γ1 = (b0, b1), c = 2ζω, k = ω².
#[derive(Clone, Copy)]
struct Step {
    p00: f64,
    p01: f64,
    p10: f64,
    p11: f64,
    a0: f64,
    a1: f64,
    b0: f64,
    b1: f64,
    c: f64,
    k: f64,
}

impl Step {
    fn new(omega: f64, zeta: f64, ts_s: f64) -> Step {
        let model = AxisModel {
            mass_kg: 1.0,
            damping_kg_s: 2.0 * zeta * omega,
            stiffness_kg_s2: omega * omega,
        };
        let disc = DiscreteAxis::from_model(&model, ts_s);
        let (ph, g0, g1) = (disc.phi(), disc.gamma0(), disc.gamma1());
        Step {
            p00: ph[(0, 0)],
            p01: ph[(0, 1)],
            p10: ph[(1, 0)],
            p11: ph[(1, 1)],
            a0: g0[0],
            a1: g0[1],
            b0: g1[0],
            b1: g1[1],
            c: model.damping_kg_s,
            k: model.stiffness_kg_s2,
        }
    }
}

/// u̇ at sample i as CONTRACTS §1 defines it at a sample instant (the mean of its left and
/// right limits, the central difference; one-sided at the last sample, 0 at the first,
/// where the axis starts at rest).
fn command_slope(u: &[f64], i: usize, inv_ts: f64) -> f64 {
    if i == 0 {
        0.0
    } else if i + 1 == u.len() {
        0.5 * (u[i] - u[i - 1]) * inv_ts
    } else {
        0.5 * (u[i + 1] - u[i - 1]) * inv_ts
    }
}

/// Outputs of the model at (ω, ζ): the two regressors.
#[derive(Default)]
struct Responses {
    /// Channel response to the command.
    u: Vec<f64>,
    /// Channel response to the unit friction force −sgn(ẏ) (per unit mass).
    f: Vec<f64>,
}

/// What [`respond_range`] needs besides the state: one interval's coefficients and the
/// command.
struct Recursion<'a> {
    s: Step,
    inv_k: f64,
    inv_ts: f64,
    acc: bool,
    /// The friction per mass that decides the force's sign (0: the linear response's).
    phi_s: f64,
    /// Velocity change over one interval from the friction φ_s, and its inverse.
    b: f64,
    inv_b: f64,
    u: &'a [f64],
}

/// The state at a sample instant: linear and friction responses, and the friction force
/// over the interval before it (NaN at the first sample).
#[derive(Debug, Clone, Copy)]
struct RecState {
    y: f64,
    v: f64,
    yf: f64,
    vf: f64,
    w_prev: f64,
}

impl RecState {
    /// At rest, in equilibrium with the command `u` (CONTRACTS §1), no friction response.
    fn at_rest(u: f64) -> RecState {
        RecState {
            y: u,
            v: 0.0,
            yf: 0.0,
            vf: 0.0,
            w_prev: f64::NAN,
        }
    }
}

/// `phi_sign_mm_s2`: the friction per mass whose effect on the velocity decides the
/// friction force's sign (the previous estimate; 0 = the linear response's velocity).
///
/// Long records run in two halves at once: the second starts from rest a warm-up before
/// its first sample, long enough (40 time constants 1/(ζω)) for the initial state to be
/// forgotten to rounding, and is kept if its state there agrees with the first half's
/// end (else it is run again from that end).
fn responses(
    d: &AxisData,
    cmd_mm: &[f64],
    omega: f64,
    zeta: f64,
    phi_sign_mm_s2: f64,
    r: &mut Responses,
) {
    let s = Step::new(omega, zeta, d.ts_s);
    let inv_k = 1.0 / s.k;
    let b = phi_sign_mm_s2 * s.a1 * inv_k;
    let rec = Recursion {
        inv_k,
        inv_ts: 1.0 / d.ts_s,
        acc: d.channel == Channel::Acc,
        phi_s: phi_sign_mm_s2,
        b,
        inv_b: if b != 0.0 { 1.0 / b } else { 0.0 },
        u: cmd_mm,
        s,
    };
    let u = cmd_mm;
    let n = u.len();
    // Every sample is written below: only the length needs setting.
    r.u.resize(n, 0.0);
    r.f.resize(n, 0.0);
    let (out_u, out_f) = (&mut r.u[..n], &mut r.f[..n]);
    let start = RecState::at_rest(u[0]);
    let warm = (40.0 / (zeta * omega) / d.ts_s).ceil() as usize;
    let m = n / 2;
    if n < 20_000 || warm > m / 2 {
        respond_range(&rec, start, 0, out_u, out_f);
        return;
    }
    let (ua, ub) = out_u.split_at_mut(m);
    let (fa, fb) = out_f.split_at_mut(m);
    let (end_a, guess) = rayon::join(
        || respond_range(&rec, start, 0, ua, fa),
        || {
            let (mut su, mut sf) = (vec![0.0; warm], vec![0.0; warm]);
            let at_m = respond_range(
                &rec,
                RecState::at_rest(u[m - warm]),
                m - warm,
                &mut su,
                &mut sf,
            );
            respond_range(&rec, at_m, m, &mut *ub, &mut *fb);
            at_m
        },
    );
    // Agreement to rounding: positions against the command's scale, velocities against
    // ω times it; the friction responses (per unit force per unit mass) against 1/ω².
    let scale = u.iter().fold(1.0f64, |a, x| a.max(x.abs()));
    let tol_y = 1e-11 * scale;
    let tol_f = 1e-11 * inv_k;
    let agrees = (end_a.y - guess.y).abs() <= tol_y
        && (end_a.v - guess.v).abs() <= tol_y * omega
        && (end_a.yf - guess.yf).abs() <= tol_f
        && (end_a.vf - guess.vf).abs() <= tol_f * omega
        && (end_a.w_prev - guess.w_prev).abs() <= 1e-9;
    if !agrees {
        respond_range(&rec, end_a, m, ub, fb);
    }
}

/// Runs the recursion of [`responses`] from `st` at sample `i0` over `out_u.len()`
/// samples, writing the two responses; returns the state at the sample after the range.
fn respond_range(
    rec: &Recursion,
    st: RecState,
    i0: usize,
    out_u: &mut [f64],
    out_f: &mut [f64],
) -> RecState {
    let Step {
        p00,
        p01,
        p10,
        p11,
        a0,
        a1,
        b0,
        b1,
        c,
        k,
    } = rec.s;
    let (inv_k, inv_ts, acc, phi_s, b, inv_b, u) = (
        rec.inv_k, rec.inv_ts, rec.acc, rec.phi_s, rec.b, rec.inv_b, rec.u,
    );
    let n = u.len();
    let len = out_u.len().min(out_f.len());
    let RecState {
        mut y,
        mut v,
        mut yf,
        mut vf,
        mut w_prev,
    } = st;
    for j in 0..len {
        let i = i0 + j;
        let last = i + 1 == n;
        let (y1, v1) = if last {
            (y, v)
        } else {
            // The command's terms do not depend on the state: added last, they leave the
            // recursion's critical path one product and two sums.
            let slope = (u[i + 1] - u[i]) * inv_ts;
            let (in_y, in_v) = (a0 * u[i] + b0 * slope, a1 * u[i] + b1 * slope);
            (p00 * y + p01 * v + in_y, p10 * y + p11 * v + in_v)
        };
        // The friction force over the interval [i, i + 1] (a unit force −sgn(ẏ), ẏ the
        // velocity of the model with friction φ). Coulomb friction is set-valued at rest:
        // where the velocity would reverse inside the interval, or the axis is at rest, the
        // force is what brings it to rest at the interval's end if friction can supply it
        // (sticking), else full friction against the motion (slipping). Held at the sign
        // of the start, the force would lag every reversal by half a sample on average and
        // chatter at rest, which reads as extra damping.
        let w_int = if phi_s > 0.0 {
            let v_tot = v + phi_s * vf;
            let v_free = v1 + phi_s * (p10 * yf + p11 * vf);
            // Slipping on, the common case, decided by branches the processor predicts
            // (as selects they would lengthen the recursion's critical path).
            if v_tot > SIGN_EPS && v_free - b > SIGN_EPS {
                -1.0
            } else if v_tot < -SIGN_EPS && v_free + b < -SIGN_EPS {
                1.0
            } else {
                friction_at_rest(v_tot, v_free, b, inv_b)
            }
        } else {
            // First steps: the linear response's velocity, the reversal interpolated.
            if v > SIGN_EPS && v1 > SIGN_EPS {
                -1.0
            } else if v < -SIGN_EPS && v1 < -SIGN_EPS {
                1.0
            } else {
                linear_reversal(v, v1)
            }
        };
        // The force at the sample instant: the mean of its left and right limits.
        let w_here = if w_prev.is_nan() {
            w_int
        } else {
            0.5 * (w_prev + w_int)
        };
        if acc {
            let ud = command_slope(u, i, inv_ts);
            out_u[j] = (k * u[i] + c * ud) - (c * v + k * y);
            out_f[j] = w_here - (c * vf + k * yf);
        } else {
            out_u[j] = y;
            out_f[j] = yf;
        }
        if !last {
            // A constant force over the interval is the model's constant command w/ω².
            let cf = w_int * inv_k;
            let (yf1, vf1) = (
                p00 * yf + (p01 * vf + a0 * cf),
                p10 * yf + (p11 * vf + a1 * cf),
            );
            (y, v, yf, vf) = (y1, v1, yf1, vf1);
            // States decaying at rest would become subnormal (100× slower arithmetic);
            // they take thousands of samples to get there from 1e-150.
            if i % 64 == 0 {
                let flush = |x: f64| if x.abs() < 1e-150 { 0.0 } else { x };
                (v, yf, vf) = (flush(v), flush(yf), flush(vf));
            }
        }
        w_prev = w_int;
    }
    RecState {
        y,
        v,
        yf,
        vf,
        w_prev,
    }
}

/// The channel's response to the command alone (no friction): what the Jacobian's
/// finite differences need, a quarter of [`responses`]' work.
fn linear_response(d: &AxisData, cmd_mm: &[f64], omega: f64, zeta: f64, out: &mut Vec<f64>) {
    let Step {
        p00,
        p01,
        p10,
        p11,
        a0,
        a1,
        b0,
        b1,
        c,
        k,
    } = Step::new(omega, zeta, d.ts_s);
    let u = cmd_mm;
    let n = u.len();
    let inv_ts = 1.0 / d.ts_s;
    out.resize(n, 0.0);
    let out = &mut out[..n];
    let (mut y, mut v) = (u[0], 0.0f64);
    let acc = d.channel == Channel::Acc;
    for i in 0..n {
        out[i] = if acc {
            let ud = command_slope(u, i, inv_ts);
            (k * u[i] + c * ud) - (c * v + k * y)
        } else {
            y
        };
        if i + 1 < n {
            let slope = (u[i + 1] - u[i]) * inv_ts;
            let (in_y, in_v) = (a0 * u[i] + b0 * slope, a1 * u[i] + b1 * slope);
            (y, v) = (p00 * y + p01 * v + in_y, p10 * y + p11 * v + in_v);
        }
    }
}

/// The fused pass over the samples runs in this many blocks (in parallel).
const FUSED_BLOCKS: usize = 8;

/// Velocities within this of zero (mm/s) count as rest.
const SIGN_EPS: f64 = 1e-9;

/// The friction force over an interval where the axis reverses or rests (see
/// [`responses`]): what brings it to rest at the interval's end if friction can supply it
/// (sticking), else full friction against the motion (slipping).
#[cold]
#[inline(never)]
fn friction_at_rest(v_tot: f64, v_free: f64, b: f64, inv_b: f64) -> f64 {
    let s0 = sign(v_tot);
    let stick = -v_free * inv_b;
    if s0 != 0.0 {
        if sign(v_free - b * s0) == s0 {
            -s0
        } else {
            stick.clamp(-1.0, 1.0)
        }
    } else if stick.abs() <= 1.0 {
        stick
    } else {
        -sign(v_free)
    }
}

/// The unit friction force over an interval where the linear response's velocity changes
/// sign (or rests): the reversal interpolated.
#[cold]
#[inline(never)]
fn linear_reversal(v: f64, v1: f64) -> f64 {
    let (w0, w1) = (-sign(v), -sign(v1));
    if w1 != w0 && v != v1 {
        let theta = (v / (v - v1)).clamp(0.0, 1.0);
        theta * w0 + (1.0 - theta) * w1
    } else {
        w0
    }
}

fn sign(v: f64) -> f64 {
    if v > SIGN_EPS {
        1.0
    } else if v < -SIGN_EPS {
        -1.0
    } else {
        0.0
    }
}

/// The projected fit at (ω, ζ): linear parameters (g, g·φ, b), the residual sum of
/// squares, and the Cholesky factor of the regressors' normal matrix.
fn project(meas: &[f64], ru: &[f64], rf: &[f64]) -> (Vector3<f64>, f64, Option<Cholesky<f64, U3>>) {
    let n = meas.len();
    let (ru, rf) = (&ru[..n], &rf[..n]);
    let block = n.div_ceil(FUSED_BLOCKS).max(1);
    let t = crate::num::ordered_block_sums(n, block, |range| {
        let mut s = [0.0f64; 8];
        for i in range {
            let (x, w, m) = (ru[i], rf[i], meas[i]);
            s[0] += x * x;
            s[1] += x * w;
            s[2] += w * w;
            s[3] += x;
            s[4] += w;
            s[5] += x * m;
            s[6] += w * m;
            s[7] += m;
        }
        s
    });
    let [suu, suf, sff, su, sf, sum, sfm, sm] = t;
    let a = Matrix3::new(suu, suf, su, suf, sff, sf, su, sf, n as f64);
    let Some(ch) = a.cholesky() else {
        return (Vector3::zeros(), f64::INFINITY, None);
    };
    let theta = ch.solve(&Vector3::new(sum, sfm, sm));
    // Summed explicitly: eᵀe = mᵀm − θᵀXᵀm loses the digits that decide steps near the
    // optimum when the fit explains nearly all of the variance.
    let [rss] = crate::num::ordered_block_sums(n, block, |range| {
        let mut s = [0.0f64; 4];
        for (j, i) in range.enumerate() {
            let e = meas[i] - theta[0] * ru[i] - theta[1] * rf[i] - theta[2];
            s[j % 4] += e * e;
        }
        [(s[0] + s[1]) + (s[2] + s[3])]
    });
    (theta, rss, Some(ch))
}

/// The measured frequency response of an axis: H1 from the commanded acceleration (or
/// position, for a position channel) to the measured channel, with its coherence.
pub fn frequency_response(d: &AxisData) -> CrossSpectra {
    let fs = 1.0 / d.ts_s;
    let u = &d.cmd_mm;
    let n = u.len().min(d.meas.len());
    let input: Vec<f64> = match d.channel {
        Channel::Acc => (0..n)
            .map(|i| {
                if i == 0 || i + 1 >= n {
                    0.0
                } else {
                    (u[i + 1] - 2.0 * u[i] + u[i - 1]) / (d.ts_s * d.ts_s)
                }
            })
            .collect(),
        Channel::Pos => u[..n].to_vec(),
    };
    // Windows of about a second (1 Hz resolution), fewer for short recordings.
    let mut nseg = 1usize << (usize::BITS - 1 - (fs as usize).max(16).leading_zeros());
    while nseg > 64 && n < 8 * nseg {
        nseg /= 2;
    }
    welch(&input, &d.meas[..n], fs, nseg, &hann(nseg))
}

/// Frequency band the command excites: where its spectrum is within 30 dB of its largest
/// value between 2 Hz and the Nyquist frequency (Hz).
pub fn excited_band(s: &CrossSpectra) -> Option<(f64, f64)> {
    let idx: Vec<usize> = (0..s.freq_hz.len())
        .filter(|&i| s.freq_hz[i] >= 2.0)
        .collect();
    let max = idx.iter().map(|&i| s.sxx[i]).fold(0.0, f64::max);
    if max <= 0.0 {
        return None;
    }
    let on: Vec<usize> = idx
        .into_iter()
        .filter(|&i| s.sxx[i] >= 1e-3 * max)
        .collect();
    Some((s.freq_hz[*on.first()?], s.freq_hz[*on.last()?]))
}

/// A starting point (Hz, ζ) from the measured frequency response: the mode whose
/// response, with the best real gain, is closest to the measured H1 (coherence-weighted,
/// where the command excites the axis and the coherence exceeds 0.3), over a grid of
/// 1 % steps in frequency (2–250 Hz) and damping ratios 0.01–0.3. Global, so the
/// time-domain fit starts in the right valley.
pub fn initial_guess(d: &AxisData) -> Option<(f64, f64)> {
    initial_guess_from(&frequency_response(d))
}

/// [`initial_guess`] from an axis' measured frequency response ([`frequency_response`]).
pub fn initial_guess_from(s: &CrossSpectra) -> Option<(f64, f64)> {
    let (lo, hi) = excited_band(s)?;
    let bins: Vec<(f64, rustfft::num_complex::Complex64, f64)> = (0..s.freq_hz.len())
        .filter(|&i| {
            let f = s.freq_hz[i];
            f >= lo.max(2.0) && f <= hi.min(300.0) && s.coherence(i) > 0.3
        })
        .map(|i| (s.freq_hz[i], s.h1(i), s.coherence(i)))
        .collect();
    if bins.len() < 5 {
        return None;
    }
    let total: f64 = bins.iter().map(|(_, h, c)| c * h.norm_sqr()).sum();
    // The grid's frequencies (1 % steps), each scored over the damping ratios in parallel.
    let mut grid = Vec::new();
    let mut f_n = 2.0f64;
    while f_n <= 250.0 {
        grid.push(f_n);
        f_n *= 1.01;
    }
    let scored: Vec<(f64, f64, f64)> = grid
        .par_iter()
        .map(|&f_n| {
            let w = std::f64::consts::TAU * f_n;
            let mut best = (f_n, 0.0, f64::INFINITY);
            for &zeta in &[0.01, 0.02, 0.035, 0.05, 0.07, 0.1, 0.14, 0.2, 0.3] {
                let (mut hm_h, mut hm_hm) = (0.0, 0.0);
                let model: Vec<rustfft::num_complex::Complex64> = bins
                    .iter()
                    .map(|&(f, _, _)| {
                        let sj =
                            rustfft::num_complex::Complex64::new(0.0, std::f64::consts::TAU * f);
                        let num = rustfft::num_complex::Complex64::new(w * w, 0.0)
                            + sj * (2.0 * zeta * w);
                        num / (sj * sj + sj * (2.0 * zeta * w) + w * w)
                    })
                    .collect();
                for (m, (_, h, c)) in model.iter().zip(&bins) {
                    hm_h += c * (h * m.conj()).re;
                    hm_hm += c * m.norm_sqr();
                }
                let g = if hm_hm > 0.0 { hm_h / hm_hm } else { 0.0 };
                let cost: f64 = model
                    .iter()
                    .zip(&bins)
                    .map(|(m, (_, h, c))| c * (h - m * g).norm_sqr())
                    .sum::<f64>()
                    / total.max(f64::MIN_POSITIVE);
                if cost < best.2 {
                    best = (f_n, zeta, cost);
                }
            }
            best
        })
        .collect();
    // The first of the lowest, in grid order (as one sequential scan).
    let mut best: Option<(f64, f64, f64)> = None;
    for c in scored {
        if best.is_none_or(|b| c.2 < b.2) {
            best = Some(c);
        }
    }
    best.map(|(f, z, _)| (f, z))
}

/// The command delayed by a further clock offset (s) than `AxisData::cmd_mm`, on the
/// measurement's samples: lets [`fit_axis`] fit the offset between two clocks.
pub type Retime<'a> = &'a (dyn Fn(f64) -> Vec<f64> + Sync);

/// Fits the axis starting from `f0_hz`, `zeta0`; with `retime`, the clock offset between
/// command and measurement is a parameter too (starting at 0, i.e. at `d.cmd_mm`).
///
/// The friction force's sign follows the velocity the friction itself changes: the first
/// steps take the linear response's velocity, then every accepted step re-simulates with
/// the friction just found (a fixed point, reached when the friction settles and the step
/// is negligible).
///
/// Jacobian: forward differences of the projected model in ln ω and ζ (the two runs in
/// parallel); the offset's column is the model's time derivative (shifting the command
/// shifts the response of a time-invariant model), with the regressors projected out.
pub fn fit_axis(
    d: &AxisData,
    f0_hz: f64,
    zeta0: f64,
    retime: Option<Retime>,
) -> Result<AxisFit, FitError> {
    let n = d.meas.len();
    if n < 100 || d.cmd_mm.len() != n {
        return Err(FitError::Data(format!("{n} samples are too few to fit")));
    }
    let np = if retime.is_some() { 3 } else { 2 };
    let clamp_zeta = |z: f64| z.clamp(1e-4, 0.95);
    let eval = |cmd: &[f64], p: [f64; 3], phi_sign: f64, r: &mut Responses| {
        responses(d, cmd, p[0].exp(), clamp_zeta(p[1]), phi_sign, r);
        project(&d.meas, &r.u, &r.f)
    };
    let friction_of = |th: &Vector3<f64>| {
        if th[0] != 0.0 {
            (th[1] / th[0]).max(0.0)
        } else {
            0.0
        }
    };
    let (mut r, mut sa, mut sb) = (
        Responses::default(),
        Responses::default(),
        Responses::default(),
    );
    let mut cmd = d.cmd_mm.clone();
    let mut p = [(std::f64::consts::TAU * f0_hz).ln(), clamp_zeta(zeta0), 0.0];
    let mut phi_sign = 0.0;
    let h = 1e-4;
    // The start, and beside it the first iteration's differences of the command's response.
    let (qa, qb) = ([p[0] + h, p[1], p[2]], [p[0], p[1] + h, p[2]]);
    let ((mut theta, mut rss, mut chol), _) = rayon::join(
        || eval(&cmd, p, phi_sign, &mut r),
        || {
            rayon::join(
                || linear_response(d, &cmd, qa[0].exp(), clamp_zeta(qa[1]), &mut sa.u),
                || linear_response(d, &cmd, qb[0].exp(), clamp_zeta(qb[1]), &mut sb.u),
            )
        },
    );
    let mut fd_ready = true;
    let mut lambda = 1e-3;
    let mut iterations = 0;
    // Columns of the Jacobian with θ held (for the standard errors).
    let mut held = [vec![0.0; n], vec![0.0; n]];
    let mut offset_col = vec![0.0; n];
    for _ in 0..60 {
        iterations += 1;
        let (qa, qb) = ([p[0] + h, p[1], p[2]], [p[0], p[1] + h, p[2]]);
        // The friction response's own change is left out of these differences (it is
        // the friction's share of the signal, a few per cent, times the relative change):
        // the steps stay Gauss–Newton steps to that accuracy, at a quarter of the work.
        // (Already run beside the previous iteration's re-simulation, if there was one.)
        if !fd_ready {
            let fd = |q: [f64; 3], out: &mut Vec<f64>| {
                linear_response(d, &cmd, q[0].exp(), clamp_zeta(q[1]), out);
            };
            rayon::join(|| fd(qa, &mut sa.u), || fd(qb, &mut sb.u));
        }
        fd_ready = false;
        let (tha, thb) = rayon::join(
            || project(&d.meas, &sa.u, &r.f).0,
            || project(&d.meas, &sb.u, &r.f).0,
        );
        // One pass: the model, the Jacobian's columns and their normal equations. The
        // offset's column j = −d(model)/dt enters projected, P⊥j = j − X·c with
        // c = (XᵀX)⁻¹Xᵀj, X the regressors (u, f, 1): its products follow from j's own and
        // from Xᵀj, Xᵀ(columns), Xᵀe, accumulated alongside.
        let model = |i: usize| theta[0] * r.u[i] + theta[1] * r.f[i] + theta[2];
        let inv_2ts = 0.5 / d.ts_s;
        // Scalar sums (the compiler keeps them in registers): JᵀJ's upper triangle, Jᵀe,
        // and Xᵀj for the three columns (Xᵀe is zero at the projection's solution); over
        // fixed blocks in parallel, added in block order (the same sums on any number
        // of threads).
        let (ru, rf, au, bu) = (&r.u[..n], &r.f[..n], &sa.u[..n], &sb.u[..n]);
        let block = n.div_ceil(FUSED_BLOCKS);
        let [held0, held1] = &mut held;
        let partial: Vec<[f64; 18]> = held0
            .par_chunks_mut(block)
            .zip(held1.par_chunks_mut(block))
            .zip(offset_col.par_chunks_mut(block))
            .enumerate()
            .map(|(b, ((h0, h1), oc))| {
                let i0 = b * block;
                let mut acc = [0.0f64; 18];
                let at = |i: usize| if i < n { model(i) } else { model(n - 1) };
                let mut m_prev = if i0 == 0 { model(0) } else { model(i0 - 1) };
                let mut m_here = model(i0);
                for k in 0..h0.len() {
                    let i = i0 + k;
                    let m_next = if i + 1 < n { at(i + 1) } else { m_here };
                    let (u_i, f_i) = (ru[i], rf[i]);
                    let ja = (tha[0] * au[i] + tha[1] * f_i + tha[2] - m_here) / h;
                    let jb = (thb[0] * bu[i] + thb[1] * f_i + thb[2] - m_here) / h;
                    h0[k] = theta[0] * (au[i] - u_i) / h;
                    h1[k] = theta[0] * (bu[i] - u_i) / h;
                    let slope = if i == 0 || i + 1 == n { 2.0 } else { 1.0 };
                    let jo = -(m_next - m_prev) * inv_2ts * slope;
                    oc[k] = jo;
                    let e = d.meas[i] - m_here;
                    acc[0] += ja * ja;
                    acc[1] += ja * jb;
                    acc[2] += ja * jo;
                    acc[3] += jb * jb;
                    acc[4] += jb * jo;
                    acc[5] += jo * jo;
                    acc[6] += ja * e;
                    acc[7] += jb * e;
                    acc[8] += jo * e;
                    acc[9] += u_i * ja;
                    acc[10] += f_i * ja;
                    acc[11] += ja;
                    acc[12] += u_i * jb;
                    acc[13] += f_i * jb;
                    acc[14] += jb;
                    acc[15] += u_i * jo;
                    acc[16] += f_i * jo;
                    acc[17] += jo;
                    (m_prev, m_here) = (m_here, m_next);
                }
                acc
            })
            .collect();
        let mut acc = [0.0f64; 18];
        for p in &partial {
            for (a, x) in acc.iter_mut().zip(p) {
                *a += x;
            }
        }
        let mut jtj = Matrix3::new(
            acc[0], acc[1], acc[2], acc[1], acc[3], acc[4], acc[2], acc[4], acc[5],
        );
        let mut jtr = Vector3::new(acc[6], acc[7], acc[8]);
        let xtj = [
            Vector3::new(acc[9], acc[10], acc[11]),
            Vector3::new(acc[12], acc[13], acc[14]),
            Vector3::new(acc[15], acc[16], acc[17]),
        ];
        if np == 3 {
            match &chol {
                Some(ch) => {
                    let c = ch.solve(&xtj[2]);
                    jtj[(0, 2)] -= xtj[0].dot(&c);
                    jtj[(1, 2)] -= xtj[1].dot(&c);
                    jtj[(2, 2)] -= xtj[2].dot(&c);
                    jtj[(2, 0)] = jtj[(0, 2)];
                    jtj[(2, 1)] = jtj[(1, 2)];
                }
                None => {
                    jtj[(2, 2)] = 1.0;
                    jtr[2] = 0.0;
                }
            }
        } else {
            for k in 0..2 {
                jtj[(2, k)] = 0.0;
                jtj[(k, 2)] = 0.0;
            }
            jtj[(2, 2)] = 1.0;
            jtr[2] = 0.0;
        }
        let mut step = None;
        for _ in 0..12 {
            let mut m = jtj;
            for k in 0..np {
                m[(k, k)] *= 1.0 + lambda;
            }
            let Some(ch) = m.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let mut dp = ch.solve(&jtr);
            // Converged: the step's predicted decrease is a negligible part of the sum
            // (parameters within a few hundredths of their standard errors).
            if dp.dot(&jtr) < 1e-8 * rss {
                break;
            }
            // The objective repeats in the offset every period of the mode: a step of
            // more than 1/50 period could land in the next valley (a quarter period off
            // with the sign of the response flipped); such steps are shortened.
            let max_offset_step = 0.02 * std::f64::consts::TAU / p[0].exp();
            if dp[2].abs() > max_offset_step {
                dp *= max_offset_step / dp[2].abs();
            }
            let q = [p[0] + dp[0], clamp_zeta(p[1] + dp[1]), p[2] + dp[2]];
            let cmd_q = match retime {
                Some(rt) if dp[2] != 0.0 => Some(rt(q[2])),
                _ => None,
            };
            let (th, rss_q, ch_q) = eval(cmd_q.as_deref().unwrap_or(&cmd), q, phi_sign, &mut sa);
            if rss_q < rss {
                step = Some((q, th, rss_q, ch_q, dp, cmd_q));
                break;
            }
            lambda *= 10.0;
        }
        let Some((q, th, rss_q, ch_q, dp, cmd_q)) = step else {
            break;
        };
        let small = (rss - rss_q) < 1e-9 * rss
            || (dp[0].abs() < 1e-7 && dp[1].abs() < 1e-7 && dp[2].abs() < 1e-8);
        p = q;
        if let Some(c) = cmd_q {
            cmd = c;
        }
        lambda = (lambda * 0.3).max(1e-9);
        let phi_new = friction_of(&th);
        let settled = (phi_new - phi_sign).abs() <= 0.01 * phi_new.max(1e-9) + 1e-6;
        if settled {
            std::mem::swap(&mut r, &mut sa);
            (theta, rss, chol) = (th, rss_q, ch_q);
            if small {
                break;
            }
        } else {
            // Re-simulate with the friction found: the objective moves with it. The next
            // iteration's differences of the command's response (which friction does not
            // change) run beside it.
            phi_sign = phi_new;
            let (qa, qb) = ([p[0] + h, p[1], p[2]], [p[0], p[1] + h, p[2]]);
            let ((th, rss_p, ch_p), _) = rayon::join(
                || eval(&cmd, p, phi_sign, &mut r),
                || {
                    rayon::join(
                        || linear_response(d, &cmd, qa[0].exp(), clamp_zeta(qa[1]), &mut sa.u),
                        || linear_response(d, &cmd, qb[0].exp(), clamp_zeta(qb[1]), &mut sb.u),
                    )
                },
            );
            (theta, rss, chol) = (th, rss_p, ch_p);
            fd_ready = true;
        }
    }
    // Standard errors from the last Jacobian (its point within a negligible step of p).
    let jtj_full = normal_matrix(&held, (np == 3).then_some(&offset_col), &r);
    Ok(finish(d, p, theta, rss, iterations, np, &jtj_full))
}

/// Σ gᵀg over the samples, g = (∂/∂ln ω, ∂/∂ζ, ∂/∂offset, u-response, friction
/// response, 1), θ held; without an offset its row and column are the identity's.
fn normal_matrix(
    held: &[Vec<f64>; 2],
    offset: Option<&Vec<f64>>,
    r: &Responses,
) -> SMatrix<f64, 6, 6> {
    let n = held[0].len();
    let block = n.div_ceil(FUSED_BLOCKS).max(1);
    // The 21 products of the upper triangle.
    let sums = crate::num::ordered_block_sums(n, block, |range| {
        let mut s = [0.0f64; 21];
        for i in range {
            let g = [
                held[0][i],
                held[1][i],
                offset.map_or(0.0, |o| o[i]),
                r.u[i],
                r.f[i],
                1.0,
            ];
            let mut k = 0;
            for a in 0..6 {
                for c in a..6 {
                    s[k] += g[a] * g[c];
                    k += 1;
                }
            }
        }
        s
    });
    let mut m = SMatrix::<f64, 6, 6>::zeros();
    let mut k = 0;
    for a in 0..6 {
        for c in a..6 {
            m[(a, c)] = sums[k];
            k += 1;
        }
    }
    for a in 0..6 {
        for c in 0..a {
            m[(a, c)] = m[(c, a)];
        }
    }
    if offset.is_none() {
        m[(2, 2)] = 1.0;
    }
    m
}

fn finish(
    d: &AxisData,
    p: [f64; 3],
    theta: Vector3<f64>,
    rss: f64,
    iterations: u32,
    nonlinear: usize,
    jtj: &SMatrix<f64, 6, 6>,
) -> AxisFit {
    let n = d.meas.len();
    let sigma2 = rss / (n as f64 - (nonlinear + 3) as f64).max(1.0);
    // Diagonal of σ²(JᵀJ)⁻¹ by solves with the one Cholesky factor.
    let ch = jtj.cholesky();
    let var = |k: usize| -> f64 {
        match &ch {
            Some(ch) => {
                let mut e = SVector::<f64, 6>::zeros();
                e[k] = 1.0;
                (ch.solve(&e)[k] * sigma2).max(0.0)
            }
            None => f64::INFINITY,
        }
    };
    let omega = p[0].exp();
    let f = omega / std::f64::consts::TAU;
    let mean = d.meas.iter().sum::<f64>() / n as f64;
    let var_meas = d.meas.iter().map(|m| (m - mean).powi(2)).sum::<f64>() / n as f64;
    let g = theta[0];
    let phi = if g != 0.0 { theta[1] / g } else { 0.0 };
    AxisFit {
        frequency_hz: f,
        frequency_se_hz: f * var(0).sqrt(),
        damping_ratio: p[1],
        damping_ratio_se: var(1).sqrt(),
        clock_offset_s: p[2],
        clock_offset_se_s: if nonlinear == 3 { var(2).sqrt() } else { 0.0 },
        friction_per_mass_mm_s2: phi,
        friction_per_mass_se_mm_s2: var(4).sqrt() / g.abs().max(1e-12),
        sensor_gain: g,
        sensor_gain_se: var(3).sqrt(),
        sensor_bias: theta[2],
        residual_rms: (rss / n as f64).sqrt(),
        variance_accounted_pct: 100.0 * (1.0 - rss / n as f64 / var_meas.max(f64::MIN_POSITIVE)),
        samples: n,
        iterations,
    }
}

/// Measured minus fitted, per sample.
pub fn residual(d: &AxisData, fit: &AxisFit) -> Vec<f64> {
    let mut r = Responses::default();
    responses(
        d,
        &d.cmd_mm,
        std::f64::consts::TAU * fit.frequency_hz,
        fit.damping_ratio,
        fit.friction_per_mass_mm_s2.max(0.0),
        &mut r,
    );
    let gphi = fit.sensor_gain * fit.friction_per_mass_mm_s2;
    (0..d.meas.len())
        .map(|i| d.meas[i] - fit.sensor_gain * r.u[i] - gphi * r.f[i] - fit.sensor_bias)
        .collect()
}

/// The linear model's response (channel units, unit gain, no friction) at f_n, ζ.
pub fn model_response(d: &AxisData, f_hz: f64, zeta: f64) -> Vec<f64> {
    let mut out = Vec::new();
    linear_response(d, &d.cmd_mm, std::f64::consts::TAU * f_hz, zeta, &mut out);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{SimOptions, VirtualAxis};
    use crate::profile::{AxisModel, Effect, MotionAxis, Profile};

    /// A chirp-like command: Klipper's swept pulses, integrated.
    fn sweep(ts: f64, f_end: f64) -> Vec<f64> {
        let o = crate::calib::gen::GenOptions {
            freq_end_hz: f_end,
            hz_per_s: 2.0,
            ..Default::default()
        };
        let pieces = crate::calib::gen::pulse_pieces(&o, 1e9);
        let mut u = vec![0.0; 200];
        let (mut x, mut v) = (0.0f64, 0.0f64);
        let mut t_in = 0.0;
        for (t, a, _) in pieces {
            while t_in + ts <= t {
                t_in += ts;
                x += v * ts + 0.5 * a * ts * ts;
                v += a * ts;
                u.push(x);
            }
            // Remainder of the piece carried into the next sample (approximately).
            t_in -= t;
        }
        u.extend(std::iter::repeat_n(x, 500));
        u
    }

    #[test]
    fn recovers_frequency_and_damping_despite_friction_and_bias() {
        let ts = 1.0 / 3200.0;
        let (f_n, zeta, m) = (47.0, 0.06, 0.8);
        let w = std::f64::consts::TAU * f_n;
        let model = AxisModel {
            mass_kg: m,
            damping_kg_s: 2.0 * zeta * m * w,
            stiffness_kg_s2: m * w * w,
        };
        let u = sweep(ts, 110.0);
        let axis_def = MotionAxis {
            model,
            limits: Profile::default_profile().axes.x.limits,
            effects: vec![Effect::CoulombFriction { force: 100.0 }],
        };
        let mut axis = VirtualAxis::new(&axis_def, ts, SimOptions::default()).unwrap();
        axis.start(u[0]).unwrap();
        let mut meas = Vec::with_capacity(u.len());
        for i in 1..u.len() {
            let (_, a) = axis.step_with_acceleration(u[i]);
            meas.push(a + 25.0);
        }
        let u = u[..u.len() - 1].to_vec();
        let d = AxisData {
            ts_s: ts,
            t0_s: 0.0,
            cmd_mm: u,
            meas,
            channel: Channel::Acc,
        };
        let (f0, z0) = initial_guess(&d).unwrap();
        assert!((f0 / f_n - 1.0).abs() < 0.05, "{f0}");
        let fit = fit_axis(&d, f0, z0, None).unwrap();
        assert!((fit.frequency_hz / f_n - 1.0).abs() < 0.002, "{fit:?}");
        assert!((fit.damping_ratio / zeta - 1.0).abs() < 0.03, "{fit:?}");
        // The simulator smooths the friction's sign near zero velocity: within 20 %.
        assert!(
            (fit.friction_per_mass_mm_s2 - 100.0 / m).abs() < 0.2 * 100.0 / m,
            "{fit:?}"
        );
        assert!((fit.sensor_bias - 25.0).abs() < 2.0, "{fit:?}");
        assert!(fit.variance_accounted_pct > 99.0, "{fit:?}");
    }
}
