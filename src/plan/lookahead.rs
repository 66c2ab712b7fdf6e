//! Streaming look-ahead: junction speeds, then entry/exit speeds for every move such
//! that no move ever has to brake harder than its jerk and acceleration limits allow.
//!
//! Junction rule (documented in `docs/PLANNER.md`): at a corner the direction changes at
//! once, as in every firmware, and the speed through it is the lowest of
//! - Klipper's square-corner velocity: v² = scv²·(√2 − 1)·sin(θ/2)/(1 − sin(θ/2)), θ the
//!   angle between the reversed incoming and the outgoing direction (θ = 90° gives scv),
//!   with Klipper's "centripetal" caps ½·L·a·tan(θ/2) of both moves;
//! - Klipper's extruder rule: the extrusion ratio step Δr (mm of E per mm of path) allows
//!   v = icv/|Δr|;
//! - Marlin's classic jerk where configured: every axis velocity step |v·Δu_i| ≤ jerk_i;
//! - both moves' cruise limits. A move without x/y/z motion (retract) joins at rest.
//!
//! Look-ahead runs backward from an assumed stop at the end of the queue, with
//! [`max_entry_speed`] (which accounts for a jerk-limited ramp needing *more* room to slow
//! to a low non-zero speed than to a stop), so the assumed stop is the most restrictive
//! future there can be. A move whose backward-limited entry speed equals its own junction
//! cap cannot be raised by any later move, so everything before it is final and is
//! released (forward pass with [`best_exit_speed`], then profiles).
//! Memory is the queue, bounded by [`MAX_QUEUE`].

use std::collections::VecDeque;

use super::scurve::{best_exit_speed, max_entry_speed, SCurve};
use super::{Move, PlanError, PlanItem, PlannedMove, StopReason};

/// Most queued moves before the planner releases the older half with conservative speeds
/// (an assumed stop MAX_QUEUE moves ahead; never reached on real prints, where a long
/// move or a corner bounds the look-ahead much sooner).
pub const MAX_QUEUE: usize = 16384;
/// How many pushes between flush attempts.
const FLUSH_EVERY: usize = 32;

/// Receives planned items in time order.
pub trait ItemSink {
    /// One planned item.
    fn item(&mut self, item: &PlanItem) -> Result<(), PlanError>;
}

struct Entry {
    mv: Move,
    /// Cap on the entry speed from the junction with the previous move (mm/s).
    max_entry: f64,
    /// Entry speed from the backward pass.
    back: f64,
    /// Entry speed once final.
    fixed: Option<f64>,
}

/// The look-ahead planner.
pub struct Lookahead<S> {
    queue: VecDeque<Entry>,
    since_flush: usize,
    clock_s: f64,
    sink: S,
}

impl<S: ItemSink> Lookahead<S> {
    /// A planner releasing items to `sink`, starting at t = 0.
    pub fn new(sink: S) -> Self {
        Lookahead {
            queue: VecDeque::new(),
            since_flush: 0,
            clock_s: 0.0,
            sink,
        }
    }

    /// Time of the end of everything released so far (s).
    pub fn clock_s(&self) -> f64 {
        self.clock_s
    }

    /// The sink.
    pub fn sink(&self) -> &S {
        &self.sink
    }

    /// The sink, mutably.
    pub fn sink_mut(&mut self) -> &mut S {
        &mut self.sink
    }

    /// Takes the sink out.
    pub fn into_sink(self) -> S {
        self.sink
    }

    /// Adds a move.
    pub fn push_move(&mut self, mv: Move) -> Result<(), PlanError> {
        let max_entry = match self.queue.back() {
            Some(prev) => junction_speed(&prev.mv, &mv),
            None => 0.0,
        };
        self.queue.push_back(Entry {
            mv,
            max_entry,
            back: 0.0,
            fixed: None,
        });
        if self.queue.len() == 1 {
            self.queue[0].fixed = Some(0.0);
        }
        self.since_flush += 1;
        if self.since_flush >= FLUSH_EVERY {
            self.since_flush = 0;
            self.flush(false)?;
        }
        Ok(())
    }

    /// Brings the machine to rest after the queued moves and releases everything, then a
    /// stop item.
    pub fn stop(&mut self, line: u64, reason: StopReason) -> Result<(), PlanError> {
        self.flush(true)?;
        self.sink.item(&PlanItem::Stop {
            t_s: self.clock_s,
            line,
            reason,
        })
    }

    /// A dwell at rest (after a stop).
    pub fn dwell(&mut self, seconds: f64, line: u64) -> Result<(), PlanError> {
        self.flush(true)?;
        let t = self.clock_s;
        self.clock_s += seconds;
        self.sink.item(&PlanItem::Dwell {
            t_s: t,
            duration_s: seconds,
            line,
        })
    }

    /// Backward pass; release what is final (everything, with `all`).
    fn flush(&mut self, all: bool) -> Result<(), PlanError> {
        let n = self.queue.len();
        if n == 0 {
            return Ok(());
        }
        // Backward pass from a stop at the end of the queue.
        let mut v_next = 0.0;
        let mut release_to = if all { n } else { 0 };
        for i in (0..n).rev() {
            let e = &mut self.queue[i];
            let reach = max_entry_speed(
                v_next,
                e.mv.length_mm,
                e.mv.max_accel_mm_s2,
                e.mv.max_jerk_mm_s3,
            );
            e.back = e.max_entry.min(reach);
            if release_to == 0 && i > 0 && e.fixed.is_none() && e.back >= e.max_entry {
                release_to = i;
            }
            if let Some(f) = e.fixed {
                // Earlier decisions stay (they were made with less room, so f ≤ back).
                e.back = f.min(e.back);
                break;
            }
            v_next = e.back;
        }
        if release_to == 0 {
            if n < MAX_QUEUE {
                return Ok(());
            }
            release_to = n / 2;
        }
        // Forward pass over the released moves.
        let mut v_entry = self.queue[0].fixed.unwrap_or(0.0);
        for _ in 0..release_to {
            let e = self
                .queue
                .pop_front()
                .expect("queue holds release_to moves");
            let mv = &e.mv;
            let v_exit = match self.queue.front() {
                Some(next) => best_exit_speed(
                    v_entry,
                    next.back,
                    mv.length_mm,
                    mv.max_accel_mm_s2,
                    mv.max_jerk_mm_s3,
                ),
                None => 0.0,
            };
            let curve = SCurve::plan(
                mv.length_mm,
                v_entry,
                v_exit,
                mv.max_velocity_mm_s,
                mv.max_accel_mm_s2,
                mv.max_jerk_mm_s3,
            );
            let t_start_s = self.clock_s;
            self.clock_s += curve.duration_s;
            let planned = PlannedMove {
                mv: e.mv,
                t_start_s,
                curve,
            };
            self.sink.item(&PlanItem::Move(planned))?;
            v_entry = v_exit;
        }
        if let Some(front) = self.queue.front_mut() {
            front.fixed = Some(v_entry);
        }
        Ok(())
    }
}

/// The highest speed (mm/s) through the junction from `prev` into `next`.
pub fn junction_speed(prev: &Move, next: &Move) -> f64 {
    if !prev.is_kinematic() || !next.is_kinematic() {
        return 0.0;
    }
    let a = prev.unit();
    let b = next.unit();
    let mut v2 = next.max_velocity_mm_s.min(prev.max_velocity_mm_s).powi(2);
    // Square-corner velocity (Klipper toolhead.py calc_junction).
    let cos_theta = -(a[0] * b[0] + a[1] * b[1] + a[2] * b[2]);
    let sin_d2 = (0.5 * (1.0 - cos_theta)).max(0.0).sqrt();
    let cos_d2 = (0.5 * (1.0 + cos_theta)).max(0.0).sqrt();
    let one_minus_sin = 1.0 - sin_d2;
    if one_minus_sin > 1e-12 && cos_d2 > 0.0 {
        let r_jd = sin_d2 / one_minus_sin;
        if let Some(scv) = next.corner.square_corner_velocity_mm_s {
            v2 = v2.min(r_jd * scv * scv * (std::f64::consts::SQRT_2 - 1.0));
        }
        let tan_d2 = sin_d2 / cos_d2;
        v2 = v2
            .min(0.5 * next.length_mm * tan_d2 * next.max_accel_mm_s2)
            .min(0.5 * prev.length_mm * tan_d2 * prev.max_accel_mm_s2);
    } else if one_minus_sin <= 1e-12 {
        // Straight through: no corner limit.
    } else {
        // Full reversal.
        return 0.0;
    }
    // Extruder: step in mm of E per mm of path.
    let dr = next.e_ratio() - prev.e_ratio();
    if dr != 0.0 {
        v2 = v2.min((next.corner.extruder_corner_velocity_mm_s / dr.abs()).powi(2));
    }
    let mut v = v2.max(0.0).sqrt();
    // Classic jerk: per-axis velocity steps.
    if let Some(steps) = next.corner.max_velocity_step_mm_s {
        let ra = prev.axis_ratios();
        let rb = next.axis_ratios();
        for i in 0..4 {
            let du = (rb[i] - ra[i]).abs();
            if du > 0.0 {
                v = v.min(steps[i] / du);
            }
        }
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::{CornerLimits, MoveKind};

    fn mv(start: [f64; 2], end: [f64; 2], e: f64) -> Move {
        let length_mm = (end[0] - start[0]).hypot(end[1] - start[1]);
        Move {
            line: 1,
            start: [start[0], start[1], 0.0, 0.0],
            end: [end[0], end[1], 0.0, e],
            length_mm,
            kind: if e != 0.0 {
                MoveKind::Print
            } else {
                MoveKind::Travel
            },
            arc: false,
            max_velocity_mm_s: 80.0,
            max_accel_mm_s2: 8000.0,
            max_jerk_mm_s3: 1e6,
            corner: CornerLimits {
                square_corner_velocity_mm_s: Some(5.0),
                max_velocity_step_mm_s: None,
                extruder_corner_velocity_mm_s: 1.0,
            },
            feed_mm_s: 80.0,
        }
    }

    #[test]
    fn square_corner_runs_at_the_square_corner_velocity() {
        let a = mv([0.0, 0.0], [50.0, 0.0], 0.0);
        let b = mv([50.0, 0.0], [50.0, 50.0], 0.0);
        assert!((junction_speed(&a, &b) - 5.0).abs() < 1e-12);
    }

    #[test]
    fn straight_on_is_limited_by_cruise_only_and_reversal_stops() {
        let a = mv([0.0, 0.0], [50.0, 0.0], 0.0);
        let b = mv([50.0, 0.0], [100.0, 0.0], 0.0);
        assert_eq!(junction_speed(&a, &b), 80.0);
        let back = mv([50.0, 0.0], [0.0, 0.0], 0.0);
        assert_eq!(junction_speed(&a, &back), 0.0);
    }

    #[test]
    fn extrusion_steps_are_limited_by_the_extruder_corner_velocity() {
        // Travel into printing at 0.05 mm of E per mm: at most 1 / 0.05 = 20 mm/s.
        let a = mv([0.0, 0.0], [50.0, 0.0], 0.0);
        let b = mv([50.0, 0.0], [100.0, 0.0], 2.5);
        assert!((junction_speed(&a, &b) - 20.0).abs() < 1e-9);
    }

    #[test]
    fn classic_jerk_bounds_every_axis_step() {
        let a = mv([0.0, 0.0], [50.0, 0.0], 0.0);
        let mut b = mv([50.0, 0.0], [50.0, 50.0], 0.0);
        b.corner.square_corner_velocity_mm_s = None;
        b.corner.max_velocity_step_mm_s = Some([8.0, 8.0, 0.4, 4.5]);
        // A 90° corner changes x and y velocity by v each.
        assert!((junction_speed(&a, &b) - 8.0).abs() < 1e-12);
    }

    #[test]
    fn short_moves_limit_corners_by_their_centripetal_term() {
        // Klipper: the virtual arc must touch the moves no further than half-way.
        // A 45° turn between 1 µm moves: the square-corner rule alone would allow 11.2 mm/s.
        let h = 0.001 / 2f64.sqrt();
        let a = mv([0.0, 0.0], [0.001, 0.0], 0.0);
        let b = mv([0.001, 0.0], [0.001 + h, h], 0.0);
        let v = junction_speed(&a, &b);
        let tan_half = (67.5f64).to_radians().tan();
        let centripetal = (0.5 * 0.001 * tan_half * 8000.0).sqrt();
        assert!(centripetal < 5.0);
        assert!((v - centripetal).abs() < 1e-9, "{v} vs {centripetal}");
    }
}
