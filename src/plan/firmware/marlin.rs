//! Marlin's motion law, re-implemented from its documented behaviour (`planner.cpp`):
//! constant-acceleration trapezoids planned over the moves in its block buffer only.
//!
//! Per move ("block"): the nominal speed is the feedrate, scaled down as a whole until no
//! axis — the extruder included — exceeds its maximum feedrate (`M203`; Marlin's
//! `speed_factor`: a line asking for too much is *stretched*, not refused); the
//! acceleration is `M204` P (printing), T (travel) or R (extruder only), lowered until no
//! axis exceeds its `M201` maximum. Junction speeds: junction deviation (`M205 J`, or the
//! profile's square-corner velocity as its equivalent) or classic jerk (`M205 X/Y/Z/E`), the
//! extruder's corner rule, and both nominal speeds; an extruder-only move stops the head.
//!
//! Look-ahead is what the buffer holds: when a block starts, the planner knows at most the
//! next `BLOCK_BUFFER_SIZE − 1` blocks and must be able to stop at the end of them, so long
//! runs of very short segments run slower than their feedrate. The buffer is assumed kept
//! full (SD printing or a fast host); `SLOWDOWN` (Marlin stretching short segments while
//! the buffer is draining) and `MIN_STEPS_PER_SEGMENT` are not modelled.

use std::collections::VecDeque;

use crate::plan::lookahead::junction_speed;
use crate::plan::scurve::SCurve;
use crate::plan::{
    CornerLimits, FirmwareLimits, ItemSink, Move, MoveKind, PlanError, PlanItem, PlannedMove,
    StopReason,
};

/// Marlin's `MINIMUM_PLANNER_SPEED` (mm/s): the exit speed assumed at the end of the buffer.
const MINIMUM_PLANNER_SPEED_MM_S: f64 = 0.05;

struct Block {
    mv: Move,
    length: f64,
    nominal: f64,
    accel: f64,
    /// Largest entry speed from the junction with the previous block (mm/s).
    max_entry: f64,
}

impl Block {
    fn new(mv: &Move, lim: &FirmwareLimits, prev: Option<&Block>, icv: f64) -> Option<Block> {
        let d = mv.delta();
        let xyz = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let (length, e_only) = if xyz > 1e-9 {
            (xyz, false)
        } else {
            (d[3].abs(), true)
        };
        if length <= 0.0 || mv.feed_mm_s <= 0.0 {
            return None;
        }
        // Nominal speed: the feedrate, scaled so that every axis stays within M203.
        let mut speed = mv.feed_mm_s;
        for (i, di) in d.iter().enumerate() {
            let axis_speed = speed * di.abs() / length;
            if axis_speed > lim.axis_velocity_mm_s[i] {
                speed *= lim.axis_velocity_mm_s[i] / axis_speed;
            }
        }
        let mut accel = if e_only {
            lim.retract_accel_mm_s2
        } else if d[3] != 0.0 {
            lim.print_accel_mm_s2
        } else {
            lim.travel_accel_mm_s2
        };
        for (i, di) in d.iter().enumerate() {
            let r = di.abs() / length;
            if r > 0.0 {
                accel = accel.min(lim.axis_accel_mm_s2[i] / r);
            }
        }
        let mut kmv = *mv;
        kmv.length_mm = length;
        kmv.kind = if e_only { MoveKind::Extrude } else { mv.kind };
        kmv.max_velocity_mm_s = speed;
        kmv.max_accel_mm_s2 = accel;
        kmv.corner = CornerLimits {
            square_corner_velocity_mm_s: lim.junction_deviation_mm.map(|jd| {
                // The same rule: v² = a·jd·sin/(1 − sin) = scv²(√2 − 1)·sin/(1 − sin).
                (jd * accel / (std::f64::consts::SQRT_2 - 1.0)).sqrt()
            }),
            max_velocity_step_mm_s: lim.jerk_mm_s,
            extruder_corner_velocity_mm_s: icv,
        };
        let max_entry = match prev {
            Some(p) => junction_speed(&p.mv, &kmv),
            None => 0.0,
        };
        Some(Block {
            mv: kmv,
            length,
            nominal: speed,
            accel,
            max_entry,
        })
    }
}

/// Marlin's planner with a block buffer of a given size, streaming plan items to a sink.
pub struct MarlinPlanner<S> {
    limits: FirmwareLimits,
    buffer: usize,
    icv: f64,
    queue: VecDeque<Block>,
    /// Entry speed of the queue's first block (fixed when the block before it started).
    entry: f64,
    clock_s: f64,
    sink: S,
}

impl<S: ItemSink> MarlinPlanner<S> {
    /// A planner holding `buffer` blocks (Marlin's `BLOCK_BUFFER_SIZE`), with the
    /// extruder's corner velocity `icv` (mm/s, used when classic jerk is not set for E).
    pub fn new(limits: FirmwareLimits, buffer: usize, icv: f64, sink: S) -> MarlinPlanner<S> {
        MarlinPlanner {
            limits,
            buffer: buffer.max(2),
            icv,
            queue: VecDeque::new(),
            entry: 0.0,
            clock_s: 0.0,
            sink,
        }
    }

    /// End of everything released (s).
    pub fn clock_s(&self) -> f64 {
        self.clock_s
    }

    /// The sink.
    pub fn sink_mut(&mut self) -> &mut S {
        &mut self.sink
    }

    /// Takes the sink out.
    pub fn into_sink(self) -> S {
        self.sink
    }

    /// New limits from the file (`M201`, `M203`, `M204`, `M205`).
    pub fn set_limits(&mut self, limits: FirmwareLimits) {
        self.limits = limits;
    }

    /// A move.
    pub fn push_move(&mut self, mv: Move) -> Result<(), PlanError> {
        if mv.kind == MoveKind::Homing {
            self.release(self.queue.len())?;
        }
        let Some(b) = Block::new(&mv, &self.limits, self.queue.back(), self.icv) else {
            return Ok(());
        };
        self.queue.push_back(b);
        // The ring buffer holds BLOCK_BUFFER_SIZE − 1 blocks: when it is full, the oldest
        // one runs, planned with what the buffer holds.
        while self.queue.len() >= self.buffer {
            self.release(1)?;
        }
        if mv.kind == MoveKind::Homing {
            self.release(self.queue.len())?;
        }
        Ok(())
    }

    /// Comes to rest after the queued blocks, then a stop item.
    pub fn stop(&mut self, line: u64, reason: StopReason) -> Result<(), PlanError> {
        self.release(self.queue.len())?;
        self.sink.item(&PlanItem::Stop {
            t_s: self.clock_s,
            line,
            reason,
        })
    }

    /// `G4`.
    pub fn dwell(&mut self, seconds: f64, line: u64) -> Result<(), PlanError> {
        self.release(self.queue.len())?;
        self.sink.item(&PlanItem::Dwell {
            t_s: self.clock_s,
            duration_s: seconds,
            line,
        })?;
        self.clock_s += seconds.max(0.0);
        Ok(())
    }

    /// Everything left.
    pub fn finish(&mut self) -> Result<(), PlanError> {
        self.release(self.queue.len())
    }

    /// Runs the first `n` blocks, each planned with the blocks behind it in the buffer
    /// and a (near) stop after the last.
    fn release(&mut self, n: usize) -> Result<(), PlanError> {
        for _ in 0..n {
            let len = self.queue.len();
            if len == 0 {
                break;
            }
            // Backward pass: the highest entry of block 1 from which the buffer can stop.
            let mut v_next = if len == 1 {
                0.0
            } else {
                MINIMUM_PLANNER_SPEED_MM_S
            };
            for i in (1..len).rev() {
                let b = &self.queue[i];
                let reach = (v_next * v_next + 2.0 * b.accel * b.length).sqrt();
                v_next = b.max_entry.min(reach).min(b.nominal);
            }
            let b = self.queue.pop_front().expect("non-empty");
            let v0 = self.entry.min(b.nominal);
            let forward = (v0 * v0 + 2.0 * b.accel * b.length).sqrt();
            let v1 = if len == 1 {
                0.0
            } else {
                v_next.min(forward).min(b.nominal)
            };
            // Peak: what fits between the two ramps, at most the nominal speed.
            let vp2 = ((2.0 * b.accel * b.length + v0 * v0 + v1 * v1) * 0.5)
                .min(b.nominal * b.nominal)
                .max(v0.max(v1).powi(2));
            let vp = vp2.sqrt();
            let accel_d = (vp2 - v0 * v0) / (2.0 * b.accel);
            let decel_d = (vp2 - v1 * v1) / (2.0 * b.accel);
            let cruise_d = (b.length - accel_d - decel_d).max(0.0);
            let t = |d: f64, va: f64, vb: f64| {
                if va + vb > 0.0 {
                    2.0 * d / (va + vb)
                } else {
                    0.0
                }
            };
            let curve = SCurve::trapezoid(
                b.length,
                v0,
                vp,
                v1,
                b.accel,
                [
                    t(accel_d, v0, vp),
                    if vp > 0.0 { cruise_d / vp } else { 0.0 },
                    t(decel_d, vp, v1),
                ],
            );
            let dur = curve.duration_s;
            self.sink.item(&PlanItem::Move(PlannedMove {
                mv: b.mv,
                t_start_s: self.clock_s,
                curve,
            }))?;
            self.clock_s += dur;
            self.entry = v1;
        }
        if self.queue.is_empty() {
            self.entry = 0.0;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Default)]
    struct Items(Vec<PlanItem>);
    impl ItemSink for Items {
        fn item(&mut self, item: &PlanItem) -> Result<(), PlanError> {
            self.0.push(item.clone());
            Ok(())
        }
    }

    fn limits() -> FirmwareLimits {
        FirmwareLimits {
            velocity_mm_s: 200.0,
            accel_mm_s2: 1000.0,
            square_corner_velocity_mm_s: 5.0,
            minimum_cruise_ratio: 0.0,
            axis_velocity_mm_s: [200.0, 200.0, 12.0, 120.0],
            axis_accel_mm_s2: [1000.0, 1000.0, 200.0, 5000.0],
            print_accel_mm_s2: 1000.0,
            travel_accel_mm_s2: 1000.0,
            retract_accel_mm_s2: 1500.0,
            jerk_mm_s: Some([8.0, 8.0, 0.4, 4.5]),
            junction_deviation_mm: None,
        }
    }

    fn mv(start: [f64; 4], end: [f64; 4], feed: f64) -> Move {
        let d: [f64; 4] = std::array::from_fn(|i| end[i] - start[i]);
        let xyz = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        Move {
            line: 1,
            start,
            end,
            length_mm: xyz,
            kind: MoveKind::Print,
            arc: false,
            max_velocity_mm_s: feed,
            max_accel_mm_s2: 1000.0,
            max_jerk_mm_s3: 1e9,
            corner: CornerLimits {
                square_corner_velocity_mm_s: None,
                max_velocity_step_mm_s: None,
                extruder_corner_velocity_mm_s: 4.5,
            },
            feed_mm_s: feed,
        }
    }

    fn total(buffer: usize, n: usize, seg_mm: f64) -> f64 {
        let mut m = MarlinPlanner::new(limits(), buffer, 4.5, Items::default());
        let mut p = [0.0; 4];
        for _ in 0..n {
            let q = [p[0] + seg_mm, 0.0, 0.0, p[3] + seg_mm * 0.03];
            m.push_move(mv(p, q, 150.0)).unwrap();
            p = q;
        }
        m.finish().unwrap();
        m.clock_s()
    }

    #[test]
    fn a_short_buffer_slows_runs_of_tiny_segments() {
        // 100 mm in 0.1 mm segments at 150 mm/s: with 16 blocks the planner sees 1.5 mm
        // ahead and must be able to stop there: v ≤ √(2·1000·1.5) ≈ 55 mm/s.
        let t16 = total(16, 1000, 0.1);
        let t_inf = total(100_000, 1000, 0.1);
        assert!(t16 > 1.5 * t_inf, "{t16} vs {t_inf}");
        // Long segments are not affected.
        let a = total(16, 10, 10.0);
        let b = total(100_000, 10, 10.0);
        assert!((a - b).abs() < 1e-9, "{a} {b}");
    }

    #[test]
    fn an_axis_over_its_maximum_feedrate_stretches_the_move() {
        // E at 0.5 mm per mm and 300 mm/s asks 150 mm/s of E (limit 120): the whole move
        // runs at 240 mm/s... then capped by x (200): 200 mm/s, E 100 mm/s.
        let mut m = MarlinPlanner::new(limits(), 16, 4.5, Items::default());
        m.push_move(mv([0.0; 4], [100.0, 0.0, 0.0, 50.0], 300.0))
            .unwrap();
        m.finish().unwrap();
        let items = m.into_sink().0;
        let PlanItem::Move(pm) = &items[0] else {
            panic!()
        };
        assert!(
            (pm.curve.v_peak - 200.0).abs() < 1e-9,
            "{}",
            pm.curve.v_peak
        );
    }
}
