//! Jerk-limited (S-curve) speed profiles along one straight move.
//!
//! A move of length L is run as: a ramp from the entry speed v0 up to a peak speed vp, a
//! cruise at vp, and a ramp down to the exit speed v1. Each ramp starts and ends with zero
//! acceleration and is either a "triangle" (jerk +J then −J, when the speed change is too
//! small to reach the acceleration limit A) or a "trapezoid" (jerk +J, constant A, jerk −J).
//! Acceleration is therefore zero at both ends of every move, so consecutive moves join
//! with continuous acceleration, and the only discontinuity a move boundary can carry is
//! the direction change at a corner (bounded by the junction rule in `lookahead`).
//!
//! A ramp between speeds va and vb takes T(|vb − va|) and covers (va + vb)/2 · T, because
//! its acceleration pulse is symmetric in time:
//!   T(Δv) = 2 √(Δv/J)        if Δv ≤ A²/J,
//!   T(Δv) = Δv/A + A/J       otherwise.

/// Relative tolerance for the peak-speed solve (fraction of the move length).
const SOLVE_TOLERANCE: f64 = 1e-13;
/// Relative slack (fraction of the move length) when checking that a ramp computed at the
/// edge of feasibility fits: covers rounding of the closed-form inverse, ~1e-15 relative.
const FIT_TOLERANCE: f64 = 1e-9;

/// Time (s) of a ramp changing speed by `dv` (mm/s) with limits `a` (mm/s²), `j` (mm/s³).
#[inline]
pub fn ramp_time_s(dv: f64, a: f64, j: f64) -> f64 {
    if dv <= 0.0 {
        0.0
    } else if dv * j <= a * a {
        2.0 * (dv / j).sqrt()
    } else {
        dv / a + a / j
    }
}

/// Distance (mm) of a ramp between speeds `va` and `vb`.
#[inline]
pub fn ramp_distance_mm(va: f64, vb: f64, a: f64, j: f64) -> f64 {
    0.5 * (va + vb) * ramp_time_s((vb - va).abs(), a, j)
}

/// d/dvb of [`ramp_distance_mm`] for vb ≥ va.
#[inline]
fn ramp_distance_slope(va: f64, vb: f64, a: f64, j: f64) -> f64 {
    let dv = vb - va;
    if dv <= 0.0 {
        return f64::INFINITY;
    }
    let t = ramp_time_s(dv, a, j);
    let dt = if dv * j <= a * a {
        1.0 / (dv * j).sqrt()
    } else {
        1.0 / a
    };
    0.5 * t + 0.5 * (va + vb) * dt
}

/// The highest speed reachable from `v_from` within `length` (equivalently: the highest
/// speed from which `v_from` can still be reached), i.e. the largest v ≥ v_from with
/// `ramp_distance_mm(v_from, v) ≤ length`. Closed form of the cubic/quadratic in Δv.
pub fn max_reachable_speed(v_from: f64, length: f64, a: f64, j: f64) -> f64 {
    if length <= 0.0 {
        return v_from;
    }
    let dv_corner = a * a / j;
    let l_corner = (2.0 * v_from + dv_corner) * a / j;
    let dv = if length <= l_corner {
        // Triangle: L = (2 v + Δv) √(Δv/J). With s = √Δv: s³ + 2v s − L√J = 0, one
        // positive root, taken by the hyperbolic form of Cardano's formula (stable for
        // any v ≥ 0).
        let p = 2.0 * v_from;
        let q = length * j.sqrt();
        let s = if p <= 0.0 {
            q.cbrt()
        } else {
            let k = 2.0 * (p / 3.0).sqrt();
            k * ((3.0 * q / (p * k)).asinh() / 3.0).sinh()
        };
        s * s
    } else {
        // Trapezoid: L = (2v + Δv)/2 · (Δv/A + A/J), a quadratic in Δv.
        let qa = 1.0 / a;
        let qb = a / j + 2.0 * v_from / a;
        let qc = 2.0 * v_from * a / j - 2.0 * length;
        (-qb + (qb * qb - 4.0 * qa * qc).sqrt()) / (2.0 * qa)
    };
    v_from + dv.max(0.0)
}

/// The highest entry speed of a move of `length` whose exit may be any speed up to
/// `v_next_max` (the next move accepts any lower entry too).
///
/// With zero acceleration at both ends, a ramp's duration depends only on its speed change,
/// so slowing from v to a small non-zero u can take *more* distance than slowing to a stop
/// ((u + v)/2·T(v − u) grows with u while u < v/3). [`max_reachable_speed`] is therefore not
/// monotone in its start speed; it is quasi-convex (falling, then rising), so its maximum
/// over exits u ∈ [0, v_next_max] is at one of the two ends.
pub fn max_entry_speed(v_next_max: f64, length: f64, a: f64, j: f64) -> f64 {
    max_reachable_speed(0.0, length, a, j).max(max_reachable_speed(v_next_max, length, a, j))
}

/// The highest exit speed ≤ `v_next_max` that a move of `length` entered at `v_entry` can
/// reach, given `v_entry ≤ max_entry_speed(v_next_max, …)`.
pub fn best_exit_speed(v_entry: f64, v_next_max: f64, length: f64, a: f64, j: f64) -> f64 {
    if v_next_max >= v_entry {
        return v_next_max.min(max_reachable_speed(v_entry, length, a, j));
    }
    // The backward pass put v_entry exactly at the edge of what fits; allow its rounding.
    let fits = |d: f64| d <= length * (1.0 + FIT_TOLERANCE);
    if fits(ramp_distance_mm(v_next_max, v_entry, a, j))
        || !fits(ramp_distance_mm(0.0, v_entry, a, j))
    {
        // (The second case cannot happen for a valid entry; keep the next move's speed.)
        return v_next_max;
    }
    // Slowing to v_next_max does not fit, slowing to rest does: the exits that fit form
    // [0, u1] within [0, v_next_max]; bisect for u1.
    let (mut lo, mut hi) = (0.0, v_next_max);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if ramp_distance_mm(mid, v_entry, a, j) <= length {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo <= 1e-12 * v_entry.max(1.0) {
            break;
        }
    }
    lo
}

/// One piece of constant jerk.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Phase {
    /// Start time within the move (s).
    pub t0: f64,
    /// Distance along the move at the start (mm).
    pub s0: f64,
    /// Speed at the start (mm/s).
    pub v0: f64,
    /// Acceleration at the start (mm/s²).
    pub a0: f64,
    /// Jerk (mm/s³).
    pub j: f64,
}

impl Phase {
    /// Distance, speed, acceleration at `tau` seconds into this phase.
    #[inline]
    pub fn eval(&self, tau: f64) -> (f64, f64, f64) {
        let s = self.s0 + tau * (self.v0 + tau * (0.5 * self.a0 + tau * self.j / 6.0));
        let v = self.v0 + tau * (self.a0 + 0.5 * tau * self.j);
        let a = self.a0 + tau * self.j;
        (s, v, a)
    }
}

/// The speed profile of one move.
#[derive(Debug, Clone, PartialEq)]
pub struct SCurve {
    phases: [Phase; 7],
    ends: [f64; 7],
    count: usize,
    /// Duration (s).
    pub duration_s: f64,
    /// Length (mm).
    pub length_mm: f64,
    /// Entry speed (mm/s).
    pub v_entry: f64,
    /// Peak speed (mm/s).
    pub v_peak: f64,
    /// Exit speed (mm/s).
    pub v_exit: f64,
    /// Largest |acceleration| reached (mm/s²).
    pub a_peak: f64,
    /// Largest |jerk| used (mm/s³), 0 for a pure cruise.
    pub j_peak: f64,
}

impl SCurve {
    /// Plans a move of `length` mm from `v0` to `v1` with cruise speed at most `v_max`,
    /// acceleration at most `a`, jerk at most `j`. `v0` and `v1` must be mutually
    /// reachable within `length` (the look-ahead guarantees it); tiny violations from
    /// rounding are absorbed.
    pub fn plan(length: f64, v0: f64, v1: f64, v_max: f64, a: f64, j: f64) -> SCurve {
        let v_lo = v0.max(v1);
        let need = |vp: f64| ramp_distance_mm(v0, vp, a, j) + ramp_distance_mm(vp, v1, a, j);
        let vp = if v_max <= v_lo {
            v_lo
        } else if need(v_max) <= length {
            v_max
        } else if need(v_lo) >= length {
            v_lo
        } else {
            // Safeguarded Newton on need(vp) = length; need is increasing in vp.
            let (mut lo, mut hi) = (v_lo, v_max);
            let mut vp = 0.5 * (lo + hi);
            for _ in 0..100 {
                let g = need(vp) - length;
                if g.abs() <= SOLVE_TOLERANCE * length {
                    break;
                }
                if g > 0.0 {
                    hi = vp;
                } else {
                    lo = vp;
                }
                let slope = ramp_distance_slope(v0, vp, a, j) + ramp_distance_slope(v1, vp, a, j);
                let next = vp - g / slope;
                vp = if next.is_finite() && next > lo && next < hi {
                    next
                } else {
                    0.5 * (lo + hi)
                };
                if hi - lo <= 1e-15 * hi {
                    break;
                }
            }
            // Never overshoot: near v_lo a ramp's length grows like √Δv, so the root can
            // lie between two adjacent floats; take the side that fits and cruise the rest.
            // Newton may converge from above, leaving `lo` at v_lo (a move of no duration):
            // step down from vp instead, by the overshoot and then doubling steps.
            let mut fit = vp;
            let mut step = (fit * f64::EPSILON).max(
                (need(fit) - length)
                    / (ramp_distance_slope(v0, fit, a, j) + ramp_distance_slope(v1, fit, a, j)),
            );
            while need(fit) > length && fit > lo {
                fit -= step;
                step *= 2.0;
            }
            fit.max(lo)
        };
        let mut curve = SCurve {
            phases: [Phase::default(); 7],
            ends: [0.0; 7],
            count: 0,
            duration_s: 0.0,
            length_mm: length,
            v_entry: v0,
            v_peak: vp,
            v_exit: v1,
            a_peak: 0.0,
            j_peak: 0.0,
        };
        let mut t = 0.0;
        let mut s = 0.0;
        let mut v = v0;
        curve.ramp(&mut t, &mut s, &mut v, vp, a, j);
        let d_down = ramp_distance_mm(vp, v1, a, j);
        let cruise = length - s - d_down;
        if cruise > 0.0 && vp > 0.0 {
            curve.push(&mut t, &mut s, &mut v, 0.0, 0.0, cruise / vp);
        }
        curve.ramp(&mut t, &mut s, &mut v, v1, a, j);
        curve.duration_s = t;
        curve
    }

    /// A constant-acceleration (trapezoidal) profile as Marlin and Klipper run a move:
    /// `accel_t` s accelerating at `accel` from `v0`, `cruise_t` s at `v_cruise`, `decel_t` s
    /// decelerating at `accel`; jerk is unbounded at the phase changes.
    pub fn trapezoid(
        length: f64,
        v0: f64,
        v_cruise: f64,
        v1: f64,
        accel: f64,
        [accel_t, cruise_t, decel_t]: [f64; 3],
    ) -> SCurve {
        let mut curve = SCurve {
            phases: [Phase::default(); 7],
            ends: [0.0; 7],
            count: 0,
            duration_s: 0.0,
            length_mm: length,
            v_entry: v0,
            v_peak: v_cruise,
            v_exit: v1,
            a_peak: 0.0,
            j_peak: 0.0,
        };
        let (mut t, mut s, mut v) = (0.0, 0.0, v0);
        if accel_t > 0.0 {
            curve.push(&mut t, &mut s, &mut v, accel, 0.0, accel_t);
            curve.a_peak = accel;
        }
        v = v_cruise;
        if cruise_t > 0.0 {
            curve.push(&mut t, &mut s, &mut v, 0.0, 0.0, cruise_t);
        }
        if decel_t > 0.0 {
            curve.push(&mut t, &mut s, &mut v, -accel, 0.0, decel_t);
            curve.a_peak = accel;
        }
        curve.duration_s = t;
        curve
    }

    /// A ramp from `*v` to `target` (up or down).
    fn ramp(&mut self, t: &mut f64, s: &mut f64, v: &mut f64, target: f64, a: f64, j: f64) {
        let dv = target - *v;
        if dv.abs() <= 0.0 {
            return;
        }
        let sign = dv.signum();
        let dv = dv.abs();
        let (tj, tc, ap) = if dv * j <= a * a {
            let tj = (dv / j).sqrt();
            (tj, 0.0, j * tj)
        } else {
            (a / j, dv / a - a / j, a)
        };
        self.a_peak = self.a_peak.max(ap);
        self.j_peak = j;
        self.push(t, s, v, 0.0, sign * j, tj);
        if tc > 0.0 {
            self.push(t, s, v, sign * ap, 0.0, tc);
        }
        self.push(t, s, v, sign * ap, -sign * j, tj);
        *v = target; // remove rounding drift
    }

    fn push(&mut self, t: &mut f64, s: &mut f64, v: &mut f64, a0: f64, jerk: f64, dur: f64) {
        let phase = Phase {
            t0: *t,
            s0: *s,
            v0: *v,
            a0,
            j: jerk,
        };
        let (s1, v1, _) = phase.eval(dur);
        self.phases[self.count] = phase;
        *t += dur;
        self.ends[self.count] = *t;
        self.count += 1;
        *s = s1;
        *v = v1;
    }

    /// The phases in time order.
    pub fn phases(&self) -> &[Phase] {
        &self.phases[..self.count]
    }

    /// End time of phase `i`.
    #[inline]
    pub fn phase_end(&self, i: usize) -> f64 {
        self.ends[i]
    }

    /// Distance, speed and acceleration at time `t` into the move (clamped to the move).
    pub fn eval(&self, t: f64) -> (f64, f64, f64) {
        if self.count == 0 || t >= self.duration_s {
            return (self.length_mm, self.v_exit, 0.0);
        }
        let t = t.max(0.0);
        let i = self.ends[..self.count]
            .iter()
            .position(|&e| t < e)
            .unwrap_or(self.count - 1);
        let (s, v, a) = self.phases[i].eval(t - self.phases[i].t0);
        (s.min(self.length_mm), v, a)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const A: f64 = 8000.0;
    const J: f64 = 1e6;

    #[test]
    fn trapezoid_covers_its_length_in_its_time() {
        // 10 mm: 0 → 100 mm/s at 2000 mm/s² (2.5 mm, 0.05 s), cruise 5 mm, down to 0.
        let c = SCurve::trapezoid(10.0, 0.0, 100.0, 0.0, 2000.0, [0.05, 0.05, 0.05]);
        assert!((c.duration_s - 0.15).abs() < 1e-12);
        let (s_mid, v_mid, a_mid) = c.eval(0.075);
        assert!((s_mid - 5.0).abs() < 1e-9 && (v_mid - 100.0).abs() < 1e-9 && a_mid == 0.0);
        let (s_end, v_end, _) = c.eval(0.15 - 1e-12);
        assert!((s_end - 10.0).abs() < 1e-6 && v_end.abs() < 1e-6);
    }

    #[test]
    fn ramp_shapes() {
        // Δv = 64 = A²/J is the boundary: both formulas agree.
        let dv = A * A / J;
        assert!((2.0 * (dv / J).sqrt() - (dv / A + A / J)).abs() < 1e-15);
        assert!((ramp_time_s(80.0, A, J) - (0.01 + 0.008)).abs() < 1e-15);
        assert!((ramp_distance_mm(0.0, 80.0, A, J) - 40.0 * 0.018).abs() < 1e-12);
    }

    #[test]
    fn long_move_cruises_at_max() {
        let c = SCurve::plan(100.0, 0.0, 0.0, 80.0, A, J);
        assert_eq!(c.v_peak, 80.0);
        assert!((c.duration_s - (2.0 * 0.018 + (100.0 - 2.0 * 0.72) / 80.0)).abs() < 1e-12);
        let (s, v, a) = c.eval(c.duration_s);
        assert_eq!((s, v, a), (100.0, 0.0, 0.0));
        assert_eq!(c.a_peak, A);
    }

    #[test]
    fn a_peak_speed_found_from_above_is_kept_between_corners_too() {
        // Entered and left at a corner speed, the same fall-back made the move crawl at
        // that speed over its whole length (the paper printer planned the KISSlicer file
        // 17 % slower than it runs).
        let (l, v, a, j) = (11.205580, 2.0, 500.0, 1311361.0);
        let c = SCurve::plan(l, v, v, 327.84, a, j);
        let ramps = 2.0 * ramp_distance_mm(v, c.v_peak, a, j);
        assert!(c.v_peak > 10.0 * v && (ramps - l).abs() < 1e-6 * l, "{c:?}");
    }

    #[test]
    fn a_peak_speed_found_from_above_still_moves() {
        // A BambuStudio travel (11.2 mm at M204 S500, from and to rest: an extruder-only
        // move on either side): Newton converges on the peak speed from above, so its
        // lower bracket stays at rest. The profile once fell back to it and the move took
        // no time at all (the planned path jumped 11 mm in one sample).
        let (l, a, j) = (11.205580, 500.0, 1311361.0);
        let c = SCurve::plan(l, 0.0, 0.0, 327.84, a, j);
        let v = max_reachable_speed(0.0, l / 2.0, a, j);
        assert!(c.v_peak > 0.0 && (c.v_peak - v).abs() < 1e-6 * v, "{c:?}");
        let t_min = 2.0 * 2.0 * (l / 2.0) / v; // the mean speed of a ramp is at most v/2
        assert!(c.duration_s >= 0.99 * t_min, "{} s", c.duration_s);
        let (s, v_end, _) = c.eval(c.duration_s);
        assert!((s - l).abs() < 1e-9 && v_end.abs() < 1e-6);
    }

    proptest! {
        #[test]
        fn reachable_speed_inverts_ramp_distance(v in 0.0f64..300.0, l in 1e-4f64..100.0,
                                                 a in 100.0f64..30000.0, j in 1e4f64..1e8) {
            let w = max_reachable_speed(v, l, a, j);
            let d = ramp_distance_mm(v, w, a, j);
            prop_assert!((d - l).abs() <= 1e-9 * l.max(1.0), "d={d} l={l}");
        }

        #[test]
        fn entry_speed_is_monotone_and_exits_are_feasible(b1 in 0.0f64..200.0, b2 in 0.0f64..200.0,
                                                          l in 1e-3f64..20.0, a in 100.0f64..30000.0,
                                                          j in 1e4f64..1e8, f in 0.0f64..1.0) {
            let (lo, hi) = (b1.min(b2), b1.max(b2));
            let e_lo = max_entry_speed(lo, l, a, j);
            let e_hi = max_entry_speed(hi, l, a, j);
            prop_assert!(e_lo <= e_hi * (1.0 + 1e-12));
            // Any entry up to the bound has an exit ≤ hi that fits in the length.
            let v = f * e_hi;
            let u = best_exit_speed(v, hi, l, a, j);
            prop_assert!(u <= hi * (1.0 + 1e-12));
            let d = if u >= v { ramp_distance_mm(v, u, a, j) } else { ramp_distance_mm(u, v, a, j) };
            prop_assert!(d <= l * (1.0 + 1e-9), "v={v} u={u} d={d} l={l}");
        }

        #[test]
        fn profiles_cover_the_length_within_limits(l in 1e-3f64..50.0, f0 in 0.0f64..1.0, f1 in 0.0f64..1.0,
                                                   vmax in 1.0f64..300.0, a in 100.0f64..30000.0,
                                                   j in 1e4f64..1e8) {
            // Entry/exit speeds that are mutually reachable and below vmax.
            let v1_max = f1 * vmax;
            let v0 = f0 * vmax.min(max_entry_speed(v1_max, l, a, j));
            let v1 = best_exit_speed(v0, v1_max, l, a, j);
            let c = SCurve::plan(l, v0, v1, vmax, a, j);
            // A move of some length takes some time (its phases cover it).
            prop_assert!(!c.phases().is_empty() && c.duration_s > 0.0, "{c:?}");
            let (s_end, v_end, a_end) = c.phases().last().map(|p| p.eval(c.phase_end(c.phases().len() - 1) - p.t0)).unwrap();
            prop_assert!((s_end - l).abs() <= 1e-9 * l.max(1.0), "s_end={s_end} l={l}");
            prop_assert!((v_end - v1).abs() <= 1e-9 * vmax);
            prop_assert!(a_end.abs() <= 1e-6 * a);
            prop_assert!(c.v_peak <= vmax * (1.0 + 1e-12));
            // Below the cruise limit, the peak is the highest the length allows: the ramps
            // take all of it (a move never crawls at its entry or exit speed).
            if c.v_peak < vmax * (1.0 - 1e-9) {
                let ramps = ramp_distance_mm(v0, c.v_peak, a, j) + ramp_distance_mm(c.v_peak, v1, a, j);
                prop_assert!(ramps >= l * (1.0 - 1e-6), "ramps {ramps} of {l}: {c:?}");
            }
            prop_assert!(c.a_peak <= a * (1.0 + 1e-12));
            for p in c.phases() {
                prop_assert!(p.j.abs() <= j);
                prop_assert!(p.a0.abs() <= a * (1.0 + 1e-9));
                prop_assert!(p.v0 >= -1e-9 && p.v0 <= vmax * (1.0 + 1e-9));
            }
        }
    }
}
