//! The integrator of the virtual printer: an exponential time-differencing fourth-order
//! Runge–Kutta scheme (ETDRK4, Cox & Matthews 2002) on the augmented state [x, p, ṗ].
//!
//! The linear part — carriage, second modes, axis coupling, and the FOH command (or the
//! backlash attachment point, or the delayed command) which is linear on each segment —
//! is propagated by its exact exponential; the nonlinear forces (friction, drag, cable
//! stiffness, stiffness variation) enter through the φ-functions of the linear part, so
//! the scheme is exact when the forces are constant over a substep (a loaded axis at rest
//! stays at rest) and, with no such force, exact up to rounding whatever the substep count.
//!
//! Each sample interval is cut into segments on which every input is linear: the
//! fractional part of a time delay puts a kink at the same offset in every interval (its
//! propagators are precomputed), and a backlash gap closing puts one at the instant of
//! contact (computed when it happens, once per direction reversal).
//!
//! ETDRK4 for ẇ = M w + b N(w), E = e^{M h/2}, Q = (h/2)·φ1(M h/2)·b, φ_k at M h
//! (Cox & Matthews 2002, Eq. 26–29, in φ-function form):
//! ```text
//! N1 = N(w)
//! a = E w + Q N1                         N2 = N(a)
//! b = E w + Q N2                         N3 = N(b)
//! c = E a + Q (2 N3 − N1)                N4 = N(c)
//! w⁺ = E² w + h [(φ1 − 3φ2 + 4φ3) N1 + 2(φ2 − 2φ3)(N2 + N3) + (4φ3 − φ2) N4] b
//! ```
//! Here b = [BF; 0; 0], so every φ_k(M h)·b reduces to φ_k(A h)·BF.

use std::collections::VecDeque;
use std::sync::{Arc, OnceLock};

use nalgebra::{DMatrix, SMatrix, SVector};

use super::expm::expm;
use super::plant::{AxisForces, LinearPlant, MIN_STIFFNESS_FACTOR};

/// Two segment boundaries closer than this fraction of Ts are one (a kink that close to
/// another moves by under 1e-12 s, i.e. under 1e-10 mm at 100 mm/s).
const SNAP_FRACTION_OF_TS: f64 = 1e-9;

/// A backlash gap whose remaining width is below this (mm per mm of position) is closed:
/// a few ulps of positions, far below any physical play.
const CONTACT_TOL_PER_MM: f64 = 1e-12;

/// A substep that crosses a force kink (a velocity or position sign change under drag or
/// cable stiffness: sgn(v)·v² has a jump in its second derivative, where RK4 loses an
/// order) is redone as two halves, recursively, down to 1/2^KINK_LEVELS of the substep
/// around the kink: that cuts the local error there by (2^4)³. Crossings are rare (two per
/// vibration period near rest) and the bisection only refines the half holding the kink.
const KINK_LEVELS: usize = 4;

/// Regularised friction F·tanh(v/v_s) is stiff only for |v| below this many v_s (its slope
/// there is above sech²(4) ≈ 1.3e-3 of the peak F/v_s).
const FRICTION_ZONE_SCALES: f64 = 4.0;

/// In the friction zone a substep is bisected until h·F/(m·v_s) is at most this (RK4 then
/// damps the fast friction-relaxation mode by R(1) = 0.375 per step against e^(−1) = 0.368;
/// its stability limit is 2.78)… Stricter limits put more force evaluations into the zone
/// for hardly any accuracy: 0.25, 0.5 and 1.0 give the kitchen-sink axis' difference to
/// plain RK4 at 1000 substeps of 2.18e-8, 2.19e-8 and 2.86e-8 mm (`model::tests`), and at
/// 1.0 the default printer's y axis (F/(m·v_s) = 3000/s at Ts/3) rests without bisection.
const FRICTION_RATE_LIMIT: f64 = 1.0;

/// …and the velocity changes by at most this many v_s in it, so the tanh transition of a
/// reversal is resolved.
const FRICTION_PASS_LIMIT: f64 = 0.5;

/// Deepest bisection: 1/2^14 of a substep (about 20 ns at Ts = 1 ms and 3 substeps).
const MAX_LEVELS: usize = 14;

/// The propagators of one substep of length `h_s`.
#[derive(Debug, Clone)]
struct Prop<const N: usize, const R: usize> {
    h_s: f64,
    substeps: usize,
    phi_half: SMatrix<f64, N, N>,
    g0_half: SMatrix<f64, N, R>,
    g1_half: SMatrix<f64, N, R>,
    phi: SMatrix<f64, N, N>,
    g0: SMatrix<f64, N, R>,
    g1: SMatrix<f64, N, R>,
    /// Q = (h/2)·φ1(A h/2)·BF.
    q: SMatrix<f64, N, R>,
    /// Φ_{h/2}·Q − Q: with it c = E a + Q(2 N3 − N1) = E² w + (Φ_{h/2} Q − Q) N1 + 2 Q N3.
    eq_minus_q: SMatrix<f64, N, R>,
    /// h(φ1 − 3φ2 + 4φ3)·BF, weight of N1.
    w1: SMatrix<f64, N, R>,
    /// 2h(φ2 − 2φ3)·BF, weight of N2 + N3.
    w2: SMatrix<f64, N, R>,
    /// h(4φ3 − φ2)·BF, weight of N4.
    w4: SMatrix<f64, N, R>,
    /// The propagators of half this substep, built the first time a force kink or the
    /// friction zone needs them (then shared by every clone of the engine).
    half: OnceLock<Box<Prop<N, R>>>,
}

fn to_s<const A: usize, const B: usize>(
    d: &DMatrix<f64>,
    row: usize,
    col: usize,
) -> SMatrix<f64, A, B> {
    SMatrix::from_fn(|i, j| d[(row + i, col + j)])
}

impl<const N: usize, const R: usize> Prop<N, R> {
    /// Propagators for a segment of length `len_s` cut into `substeps` equal substeps.
    ///
    /// One exponential of the generator of z = [x, p, ṗ, s0, s1, s2] with
    /// ẋ = A x + B0 p + B1 ṗ + BF s0, ṗ' = 0, s0' = s1, s1' = s2, s2' = 0 gives, at step t,
    /// the FOH blocks [Φ, Γ0, Γ1] and t·φ1(A t)·BF, t²·φ2(A t)·BF, t³·φ3(A t)·BF (the
    /// responses to s0 = 1, s0 = τ, s0 = τ²/2).
    fn new(plant: &LinearPlant, len_s: f64, substeps: usize) -> Self {
        let h = len_s / substeps as f64;
        let dim = N + 5 * R;
        let mut m = DMatrix::<f64>::zeros(dim, dim);
        m.view_mut((0, 0), (N, N)).copy_from(&plant.a);
        m.view_mut((0, N), (N, R)).copy_from(&plant.b0);
        m.view_mut((0, N + R), (N, R)).copy_from(&plant.b1);
        m.view_mut((0, N + 2 * R), (N, R)).copy_from(&plant.bf);
        for i in 0..R {
            m[(N + i, N + R + i)] = 1.0;
            m[(N + 2 * R + i, N + 3 * R + i)] = 1.0;
            m[(N + 3 * R + i, N + 4 * R + i)] = 1.0;
        }
        let half = expm(&(m * (0.5 * h)));
        let full = &half * &half;
        let p1: SMatrix<f64, N, R> = to_s(&full, 0, N + 2 * R);
        let p2: SMatrix<f64, N, R> = to_s(&full, 0, N + 3 * R);
        let p3: SMatrix<f64, N, R> = to_s(&full, 0, N + 4 * R);
        let phi_half: SMatrix<f64, N, N> = to_s(&half, 0, 0);
        let q: SMatrix<f64, N, R> = to_s(&half, 0, N + 2 * R);
        Prop {
            h_s: h,
            substeps,
            phi_half,
            g0_half: to_s(&half, 0, N),
            g1_half: to_s(&half, 0, N + R),
            phi: to_s(&full, 0, 0),
            g0: to_s(&full, 0, N),
            g1: to_s(&full, 0, N + R),
            q,
            eq_minus_q: phi_half * q - q,
            w1: p1 - p2 * (3.0 / h) + p3 * (4.0 / (h * h)),
            w2: (p2 * (1.0 / h) - p3 * (2.0 / (h * h))) * 2.0,
            w4: p3 * (4.0 / (h * h)) - p2 * (1.0 / h),
            half: OnceLock::new(),
        }
    }
}

/// Per axis, what makes a substep need bisection.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Trigger {
    /// Drag: a velocity sign change.
    velocity_kink: bool,
    /// Cable stiffness: a position sign change.
    position_kink: bool,
    /// Stiffness variation: 1 + slope·y crossing its lower limit.
    slope_per_mm: f64,
    /// Friction: v_s (mm/s), 0 without friction.
    friction_velocity_mm_s: f64,
    /// Friction: F/(m·v_s) (1/s).
    friction_rate_per_s: f64,
}

impl Trigger {
    fn new(f: &AxisForces, friction_rate_per_s: f64) -> Trigger {
        Trigger {
            velocity_kink: f.drag_kg_mm != 0.0,
            position_kink: f.cable_kg_mm_s2 != 0.0,
            slope_per_mm: f.slope_per_mm,
            friction_velocity_mm_s: if f.friction_mn != 0.0 {
                1.0 / f.inv_friction_velocity_s_mm
            } else {
                0.0
            },
            friction_rate_per_s,
        }
    }

    /// Whether a substep of length `h_s` starting at velocity `v0` inside the friction zone
    /// is too long for the friction's slope.
    #[inline]
    fn too_stiff(&self, h_s: f64, v0: f64) -> bool {
        let vs = self.friction_velocity_mm_s;
        vs > 0.0
            && v0.abs() < FRICTION_ZONE_SCALES * vs
            && h_s * self.friction_rate_per_s > FRICTION_RATE_LIMIT
    }

    /// Whether a substep of length `h_s` at bisection `level` from (y0, v0) to (y1, v1)
    /// must be bisected.
    #[inline]
    fn fires(&self, level: usize, h_s: f64, y0: f64, v0: f64, y1: f64, v1: f64) -> bool {
        let sign_change = (v0 < 0.0) != (v1 < 0.0);
        if level < KINK_LEVELS {
            let clamp = |y: f64| 1.0 + self.slope_per_mm * y < MIN_STIFFNESS_FACTOR;
            if (self.velocity_kink && sign_change)
                || (self.position_kink && (y0 < 0.0) != (y1 < 0.0))
                || (self.slope_per_mm != 0.0 && clamp(y0) != clamp(y1))
            {
                return true;
            }
        }
        let vs = self.friction_velocity_mm_s;
        vs > 0.0
            && (sign_change || v0.abs().min(v1.abs()) < FRICTION_ZONE_SCALES * vs)
            && (h_s * self.friction_rate_per_s > FRICTION_RATE_LIMIT
                || (v1 - v0).abs() > FRICTION_PASS_LIMIT * vs)
    }
}

/// A delay τ = (whole + frac)·Ts.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Delay {
    whole: usize,
    frac: f64,
}

/// What does not change while running.
#[derive(Debug)]
struct Consts<const N: usize, const R: usize> {
    ts_s: f64,
    substeps: usize,
    plant: LinearPlant,
    a: SMatrix<f64, N, N>,
    b0: SMatrix<f64, N, R>,
    b1: SMatrix<f64, N, R>,
    bf: SMatrix<f64, N, R>,
    out_pos: SMatrix<f64, R, N>,
    out_vel: SMatrix<f64, R, N>,
    forces: [AxisForces; R],
    has_forces: bool,
    triggers: [Trigger; R],
    delay: [Delay; R],
    half_gap_mm: [f64; R],
    /// No delay and no backlash: one segment per interval, no history.
    simple: bool,
    history_len: usize,
    full: Prop<N, R>,
    /// Propagators of the fixed segments the fractional delays cut, by length.
    cached: Vec<(f64, Prop<N, R>)>,
}

/// A linear piece p(t) = p0 + v (t − t0) on [t0, t1] (times from the interval start).
#[derive(Debug, Clone, Copy, Default)]
struct Piece {
    t0: f64,
    t1: f64,
    p0: f64,
    v: f64,
}

/// At most four pieces per axis per interval: two from a fractional delay, each split once
/// by a closing backlash gap.
#[derive(Debug, Clone, Copy, Default)]
struct Pieces {
    n: usize,
    items: [Piece; 4],
}

impl Pieces {
    fn push(&mut self, p: Piece) {
        self.items[self.n] = p;
        self.n += 1;
    }
    fn as_slice(&self) -> &[Piece] {
        &self.items[..self.n]
    }
}

/// The physical parameters of one axis an engine needs besides the linear plant.
#[derive(Debug, Clone, Copy)]
pub(crate) struct AxisRuntime {
    pub forces: AxisForces,
    pub delay_s: f64,
    pub backlash_mm: f64,
    /// F/(m·v_s) of its friction (1/s), 0 without.
    pub friction_rate_per_s: f64,
}

/// Integrator state and constants for R axes with N linear states.
#[derive(Debug, Clone)]
pub(crate) struct Engine<const N: usize, const R: usize> {
    c: Arc<Consts<N, R>>,
    x: SVector<f64, N>,
    /// Spring/damper attachment point per axis at the current sample (mm): the backlash
    /// state, or the delayed command without backlash.
    p: [f64; R],
    /// Slope of p just before the current sample (mm/s), for the acceleration there.
    v_left: [f64; R],
    /// The last `history_len` command samples, newest at the back.
    hist: VecDeque<[f64; R]>,
}

/// Most segment boundaries in one interval (two axes with four pieces each, plus Ts).
const MAX_BOUNDS: usize = 9;

impl<const N: usize, const R: usize> Consts<N, R> {
    #[inline(always)]
    fn forces(&self, x: &SVector<f64, N>, p: &SVector<f64, R>) -> SVector<f64, R> {
        SVector::from_fn(|r, _| self.forces[r].eval(x[2 * r], x[2 * r + 1], p[r]))
    }

    /// Measured accelerations (mm/s²) for state x with inputs p and slope v.
    fn measured_acc(
        &self,
        x: &SVector<f64, N>,
        p: &SVector<f64, R>,
        v: &SVector<f64, R>,
    ) -> [f64; R] {
        let dx = self.a * x + self.b0 * p + self.b1 * v + self.bf * self.forces(x, p);
        (self.out_vel * dx).into()
    }

    /// One ETDRK4 substep (see the module docs) with inputs p (at the substep start) and
    /// slope v.
    #[inline(always)]
    fn substep(
        &self,
        prop: &Prop<N, R>,
        x: &mut SVector<f64, N>,
        p: &SVector<f64, R>,
        v: &SVector<f64, R>,
    ) {
        let xf = prop.phi * *x + prop.g0 * p + prop.g1 * v;
        if !self.has_forces {
            *x = xf;
            return;
        }
        let h = prop.h_s;
        let xh = prop.phi_half * *x + prop.g0_half * p + prop.g1_half * v;
        let p_half = p + v * (0.5 * h);
        let p_end = p + v * h;
        let n1 = self.forces(x, p);
        let a = xh + prop.q * n1;
        let n2 = self.forces(&a, &p_half);
        let b = xh + prop.q * n2;
        let n3 = self.forces(&b, &p_half);
        let c = xf + prop.eq_minus_q * n1 + prop.q * (n3 * 2.0);
        let n4 = self.forces(&c, &p_end);
        *x = xf + prop.w1 * n1 + prop.w2 * (n2 + n3) + prop.w4 * n4;
    }

    fn run_segment(
        &self,
        prop: &Prop<N, R>,
        x: &mut SVector<f64, N>,
        p0: &SVector<f64, R>,
        v: &SVector<f64, R>,
    ) {
        for i in 0..prop.substeps {
            let p = if i == 0 {
                *p0
            } else {
                p0 + v * (i as f64 * prop.h_s)
            };
            if self.has_forces {
                self.advance(prop, 0, x, &p, v);
            } else {
                self.substep(prop, x, &p, v);
            }
        }
    }

    /// One substep at bisection `level`, bisected (recursively) where it crosses a force
    /// kink or runs in the friction zone too coarsely.
    #[inline(always)]
    fn advance(
        &self,
        prop: &Prop<N, R>,
        level: usize,
        x: &mut SVector<f64, N>,
        p: &SVector<f64, R>,
        v: &SVector<f64, R>,
    ) {
        if level >= MAX_LEVELS {
            self.substep(prop, x, p, v);
            return;
        }
        let start = *x;
        // Resting in the friction zone with too long a step: bisect without trying.
        let split_now = (0..R).any(|r| self.triggers[r].too_stiff(prop.h_s, start[2 * r + 1]));
        if !split_now {
            self.substep(prop, x, p, v);
            let refine = (0..R).any(|r| {
                self.triggers[r].fires(
                    level,
                    prop.h_s,
                    start[2 * r],
                    start[2 * r + 1],
                    x[2 * r],
                    x[2 * r + 1],
                )
            });
            if !refine {
                return;
            }
            *x = start;
        }
        self.bisect(prop, level, x, p, v);
    }

    /// Replaces a substep at `level` by its two halves at `level + 1`.
    #[inline(never)]
    fn bisect(
        &self,
        prop: &Prop<N, R>,
        level: usize,
        x: &mut SVector<f64, N>,
        p: &SVector<f64, R>,
        v: &SVector<f64, R>,
    ) {
        let half = prop
            .half
            .get_or_init(|| Box::new(Prop::new(&self.plant, 0.5 * prop.h_s, 1)));
        self.advance(half, level + 1, x, p, v);
        let p_mid = p + v * half.h_s;
        self.advance(half, level + 1, x, &p_mid, v);
    }

    /// The delayed command of axis r on the coming interval, as linear pieces; `hist`
    /// ends with the new sample u_{k+1}.
    fn command_pieces(&self, hist: &VecDeque<[f64; R]>, r: usize) -> Pieces {
        let ts = self.ts_s;
        let len = hist.len();
        // u_{k+1−j}: the newest sample is u_{k+1}.
        let at = |j: usize| hist[len - 1 - j][r];
        let d = self.delay[r];
        let mut out = Pieces::default();
        if d.frac == 0.0 {
            let (ua, ub) = (at(d.whole + 1), at(d.whole));
            out.push(Piece {
                t0: 0.0,
                t1: ts,
                p0: ua,
                v: (ub - ua) / ts,
            });
        } else {
            // t − τ crosses the sample u_{k−whole} at offset frac·Ts into the interval.
            let (ua, ub, uc) = (at(d.whole + 2), at(d.whole + 1), at(d.whole));
            let tf = d.frac * ts;
            out.push(Piece {
                t0: 0.0,
                t1: tf,
                p0: ua + (1.0 - d.frac) * (ub - ua),
                v: (ub - ua) / ts,
            });
            out.push(Piece {
                t0: tf,
                t1: ts,
                p0: ub,
                v: (uc - ub) / ts,
            });
        }
        out
    }
}

/// Passes command pieces through the play operator of half-width `g` (mm), starting from
/// the attachment point `p`: p follows u only while u pushes against one side of the gap,
/// p ∈ [u − g, u + g]. Returns the attachment-point pieces and p at the interval end.
fn play(pieces: &Pieces, mut p: f64, g: f64, ts: f64) -> (Pieces, f64) {
    let snap = SNAP_FRACTION_OF_TS * ts;
    let mut out = Pieces::default();
    for pc in pieces.as_slice() {
        let len = pc.t1 - pc.t0;
        if pc.v == 0.0 {
            out.push(Piece {
                v: 0.0,
                p0: p,
                ..*pc
            });
            continue;
        }
        let s = pc.v.signum();
        // Gap left before the command pushes the attachment point (mm).
        let remaining = s * (p - pc.p0) + g;
        let tol = CONTACT_TOL_PER_MM * (1.0 + pc.p0.abs());
        let t_contact = if remaining <= tol {
            0.0
        } else {
            remaining / pc.v.abs()
        };
        if t_contact <= snap {
            // In contact: p = u ∓ g throughout.
            let p0 = pc.p0 - s * g;
            out.push(Piece { p0, ..*pc });
            p = p0 + pc.v * len;
        } else if t_contact >= len - snap {
            out.push(Piece {
                v: 0.0,
                p0: p,
                ..*pc
            });
        } else {
            let tc = pc.t0 + t_contact;
            out.push(Piece {
                t0: pc.t0,
                t1: tc,
                p0: p,
                v: 0.0,
            });
            out.push(Piece {
                t0: tc,
                t1: pc.t1,
                p0: p,
                v: pc.v,
            });
            p += pc.v * (len - t_contact);
        }
    }
    (out, p)
}

impl<const N: usize, const R: usize> Engine<N, R> {
    /// Builds the engine; `substeps` per Ts (≥ 1).
    pub fn new(plant: LinearPlant, axes: [AxisRuntime; R], ts_s: f64, substeps: usize) -> Self {
        assert!(R <= 2, "at most two axes");
        assert_eq!(plant.a.nrows(), N);
        assert_eq!(plant.b0.ncols(), R);
        let bf: SMatrix<f64, N, R> = to_s(&plant.bf, 0, 0);
        let delay = axes.map(|a| {
            let samples = a.delay_s / ts_s;
            let mut whole = samples.floor();
            let mut frac = samples - whole;
            if frac < SNAP_FRACTION_OF_TS {
                frac = 0.0;
            } else if frac > 1.0 - SNAP_FRACTION_OF_TS {
                frac = 0.0;
                whole += 1.0;
            }
            Delay {
                whole: whole as usize,
                frac,
            }
        });
        let history_len = delay
            .iter()
            .map(|d| d.whole + if d.frac > 0.0 { 3 } else { 2 })
            .max()
            .unwrap_or(2);
        let forces = axes.map(|a| a.forces);
        let has_forces = forces.iter().any(|f| !f.is_zero());
        let full = Prop::new(&plant, ts_s, substeps);
        // Fixed boundaries from fractional delays, and the segment lengths between them.
        let snap = SNAP_FRACTION_OF_TS * ts_s;
        let mut bounds: Vec<f64> = delay
            .iter()
            .filter(|d| d.frac > 0.0)
            .map(|d| d.frac * ts_s)
            .collect();
        bounds.push(0.0);
        bounds.push(ts_s);
        bounds.sort_by(f64::total_cmp);
        bounds.dedup_by(|a, b| (*a - *b).abs() < snap);
        let mut cached: Vec<(f64, Prop<N, R>)> = Vec::new();
        for w in bounds.windows(2) {
            let len = w[1] - w[0];
            if (len - ts_s).abs() > snap && !cached.iter().any(|(l, _)| (l - len).abs() < snap) {
                let n = substeps_for(len, ts_s, substeps);
                cached.push((len, Prop::new(&plant, len, n)));
            }
        }
        let c = Consts {
            ts_s,
            substeps,
            a: to_s(&plant.a, 0, 0),
            b0: to_s(&plant.b0, 0, 0),
            b1: to_s(&plant.b1, 0, 0),
            bf,
            out_pos: to_s(&plant.out_pos, 0, 0),
            out_vel: to_s(&plant.out_vel, 0, 0),
            has_forces,
            triggers: std::array::from_fn(|r| {
                Trigger::new(&axes[r].forces, axes[r].friction_rate_per_s)
            }),
            forces,
            delay,
            half_gap_mm: axes.map(|a| 0.5 * a.backlash_mm),
            simple: delay.iter().all(|d| d.whole == 0 && d.frac == 0.0)
                && axes.iter().all(|a| a.backlash_mm == 0.0),
            history_len,
            full,
            cached,
            plant,
        };
        Engine {
            c: Arc::new(c),
            x: SVector::zeros(),
            p: [0.0; R],
            v_left: [0.0; R],
            hist: VecDeque::from(vec![[0.0; R]; history_len]),
        }
    }

    /// Substeps per full sample interval.
    pub fn substeps(&self) -> usize {
        self.c.substeps
    }

    /// Resets to rest: command `u0` held forever before, carriages at `y_eq`, modes
    /// unloaded, backlash gaps centred on the command.
    pub fn start(&mut self, u0: [f64; R], y_eq: [f64; R]) {
        self.x = SVector::zeros();
        for (r, &y) in y_eq.iter().enumerate() {
            self.x[2 * r] = y;
        }
        self.p = u0;
        self.v_left = [0.0; R];
        self.hist.clear();
        self.hist
            .extend(std::iter::repeat_n(u0, self.c.history_len));
    }

    /// Measured positions (mm) at the current sample.
    pub fn measured(&self) -> [f64; R] {
        (self.c.out_pos * self.x).into()
    }

    /// Carriage positions and velocities (mm, mm/s) at the current sample.
    pub fn carriage(&self) -> [(f64, f64); R] {
        std::array::from_fn(|r| (self.x[2 * r], self.x[2 * r + 1]))
    }

    /// Advances one sample to the command `u_next` (mm per axis). Returns the measured
    /// positions at the new sample and, if `with_acc`, the measured accelerations at the
    /// sample the step started from (mean of the values just before and after it,
    /// CONTRACTS §1); zeros otherwise.
    pub fn step(&mut self, u_next: [f64; R], with_acc: bool) -> ([f64; R], [f64; R]) {
        if self.c.simple {
            return self.step_simple(u_next, with_acc);
        }
        self.hist.pop_front();
        self.hist.push_back(u_next);
        let c: &Consts<N, R> = &self.c;
        let ts = c.ts_s;
        let mut pieces = [Pieces::default(); R];
        let mut p_end = [0.0; R];
        for r in 0..R {
            let cmd = c.command_pieces(&self.hist, r);
            if c.half_gap_mm[r] > 0.0 {
                let (pp, pe) = play(&cmd, self.p[r], c.half_gap_mm[r], ts);
                pieces[r] = pp;
                p_end[r] = pe;
            } else {
                let last = cmd.items[cmd.n - 1];
                p_end[r] = last.p0 + last.v * (last.t1 - last.t0);
                pieces[r] = cmd;
            }
        }
        // Segment boundaries: every piece end of every axis.
        let snap = SNAP_FRACTION_OF_TS * ts;
        let mut bounds = [0.0_f64; MAX_BOUNDS];
        let mut nb = 1;
        for pc in pieces.iter() {
            for piece in pc.as_slice() {
                let t = piece.t1;
                if t < ts - snap && !bounds[..nb].iter().any(|&b| (b - t).abs() < snap) {
                    bounds[nb] = t;
                    nb += 1;
                }
            }
        }
        bounds[..nb].sort_by(f64::total_cmp);
        bounds[nb] = ts;
        let seg_inputs = |ta: f64, tb: f64| -> (SVector<f64, R>, SVector<f64, R>) {
            let mid = 0.5 * (ta + tb);
            let mut p0 = SVector::<f64, R>::zeros();
            let mut v = SVector::<f64, R>::zeros();
            for r in 0..R {
                let list = pieces[r].as_slice();
                let piece = list
                    .iter()
                    .find(|pc| mid < pc.t1)
                    .unwrap_or(&list[list.len() - 1]);
                p0[r] = piece.p0 + piece.v * (ta - piece.t0);
                v[r] = piece.v;
            }
            (p0, v)
        };
        let mut acc_out = [0.0; R];
        if with_acc {
            let left = c.measured_acc(&self.x, &SVector::from(self.p), &SVector::from(self.v_left));
            let (p0, v) = seg_inputs(bounds[0], bounds[1]);
            let right = c.measured_acc(&self.x, &p0, &v);
            for r in 0..R {
                acc_out[r] = 0.5 * (left[r] + right[r]);
            }
        }
        let mut x = self.x;
        let mut last_v = SVector::<f64, R>::zeros();
        for i in 0..nb {
            let (ta, tb) = (bounds[i], bounds[i + 1]);
            let (p0, v) = seg_inputs(ta, tb);
            let len = tb - ta;
            if (len - ts).abs() < snap {
                c.run_segment(&c.full, &mut x, &p0, &v);
            } else if let Some((_, prop)) = c.cached.iter().find(|(l, _)| (l - len).abs() < snap) {
                c.run_segment(prop, &mut x, &p0, &v);
            } else {
                let prop = Prop::new(&c.plant, len, substeps_for(len, ts, c.substeps));
                c.run_segment(&prop, &mut x, &p0, &v);
            }
            last_v = v;
        }
        self.x = x;
        self.p = p_end;
        self.v_left = last_v.into();
        (self.measured(), acc_out)
    }

    /// The measured acceleration at the current sample if the command stays at its last
    /// sample from now on.
    pub fn acc_if_held(&self) -> [f64; R] {
        let mut probe = self.clone();
        let last = if self.c.simple {
            self.p
        } else {
            *self.hist.back().expect("history is never empty")
        };
        probe.step(last, true).1
    }

    /// [`step`](Self::step) without delay or backlash: p is the command itself, linear
    /// over the whole interval.
    #[inline]
    fn step_simple(&mut self, u_next: [f64; R], with_acc: bool) -> ([f64; R], [f64; R]) {
        let c: &Consts<N, R> = &self.c;
        let p0 = SVector::from(self.p);
        let v = (SVector::from(u_next) - p0) / c.ts_s;
        let mut acc_out = [0.0; R];
        if with_acc {
            let left = c.measured_acc(&self.x, &p0, &SVector::from(self.v_left));
            let right = c.measured_acc(&self.x, &p0, &v);
            for r in 0..R {
                acc_out[r] = 0.5 * (left[r] + right[r]);
            }
        }
        let mut x = self.x;
        c.run_segment(&c.full, &mut x, &p0, &v);
        self.x = x;
        self.p = u_next;
        self.v_left = v.into();
        (self.measured(), acc_out)
    }
}

/// Substeps for a segment of length `len_s`: as many as a full interval has per Ts, at
/// least one.
fn substeps_for(len_s: f64, ts_s: f64, substeps: usize) -> usize {
    ((substeps as f64 * len_s / ts_s) - 1e-9).ceil().max(1.0) as usize
}
