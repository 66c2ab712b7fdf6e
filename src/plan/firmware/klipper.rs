//! Klipper's motion law and host timing, re-implemented from its documented behaviour and
//! public sources (`klippy/toolhead.py`, `klippy/extras/motion_queuing.py`,
//! `klippy/kinematics/extruder.py`), so that a file's time on a Klipper printer can be
//! predicted and a shaped file checked against it.
//!
//! Motion law: every move is a constant-acceleration trapezoid. A move's limits are
//! `min(F, max_velocity)` and `max_accel` (both as `SET_VELOCITY_LIMIT`/`M204` set them),
//! lowered for z motion by `max_z_velocity`/`max_z_accel` scaled by the z share of the move,
//! and for extruder-only moves and retractions by the extruder's extrude-only limits.
//! Junction speeds: square-corner velocity as junction deviation, the "centripetal" cap of
//! both moves, the extruder's instantaneous corner velocity, the cruise speeds, what the
//! previous move can reach, and `minimum_cruise_ratio` (a pseudo-acceleration that keeps
//! short zig-zags from reaching their peak). Extruder-only moves stop the tool head.
//!
//! Look-ahead: the queue is planned backward from an assumed stop at its end; a *lazy*
//! flush, run whenever 0.15 s of moves (by their cruise time) have been queued since the
//! last, commits every move before the last point where the speed is set by a junction
//! (not by the assumed stop), so committed moves never change.
//!
//! Host timing ([`HostTiming::Batch`]): Klipper generates steps a while behind the moves it
//! has committed. When step generation catches up with the committed moves, the look-ahead
//! is flushed with a full stop ("runout"), and the next move waits for the step generator:
//! a stall. In batch mode (`klippy.py -i FILE -o OUT`, how Klipper's own regression tests run
//! a file) the host reads the file 4096 bytes at a time and its flush timer runs between
//! reads, 1.5 s of print time behind the committed moves, in 0.25 s batches; a read that
//! commits less new motion than the timer's last overshoot finds nothing to do, flushes
//! everything and stalls. That is emulated exactly here; on a real printer the same stop
//! happens whenever the host cannot commit moves as fast as the printer runs them.
//!
//! Not modelled: `M221` flow, input shaping and pressure-advance smoothing (they do not
//! change move timing; smoothing widens the step-generation window a little), the priming
//! timer and the first second of print time (both depend on the host's wall clock).

use std::collections::VecDeque;

use crate::plan::scurve::SCurve;
use crate::plan::{
    FirmwareLimits, ItemSink, Move, MoveKind, PlanError, PlanItem, PlannedMove, StopReason,
};
use crate::profile::Profile;

/// Cruise time queued between lazy flushes (s; Klipper's `LOOKAHEAD_FLUSH_TIME`).
const LOOKAHEAD_FLUSH_TIME_S: f64 = 0.150;
/// Queued cruise time before the first commit after the queue was flushed (s;
/// `BUFFER_TIME_HIGH`).
const BUFFER_TIME_HIGH_S: f64 = 1.0;
/// Start of the first move after the host resynchronised (s; `BUFFER_TIME_START`).
const BUFFER_TIME_START_S: f64 = 0.250;
/// Batch mode: how far step generation stays behind the committed moves (s;
/// `_flush_handler_debug`'s faux time).
const BATCH_LAG_S: f64 = 1.5;
/// Step-generation batch (s; `BGFLUSH_SG_HIGH_TIME − BGFLUSH_SG_LOW_TIME`).
const STEP_BATCH_S: f64 = 0.25;
/// Extra flush after the last move when nothing is left to do (s; `BGFLUSH_EXTRA_TIME`).
const FLUSH_EXTRA_S: f64 = 0.250;
/// Step-compress flush lead (s; `STEPCOMPRESS_FLUSH_TIME`).
const STEPCOMPRESS_FLUSH_S: f64 = 0.050;
/// Minimum step-generation lead after a resync (s; `MIN_KIN_TIME`).
const MIN_KIN_TIME_S: f64 = 0.100;
/// Step-generation scan window (s; `SDS_CHECK_TIME`, with no input shaper or pressure
/// advance smoothing configured).
pub const KIN_FLUSH_DELAY_S: f64 = 0.001;
/// Bytes the batch-mode host reads at a time (`os.read(fd, 4096)`).
pub const BATCH_READ_BYTES: u64 = 4096;
/// Moves shorter than this in x/y/z are extruder-only (mm; Klipper's test).
const MIN_MOVE_MM: f64 = 1e-9;
/// Acceleration of an extruder-only move before the extruder's limit (Klipper's value).
const EXTRUDE_ONLY_ACCEL: f64 = 99_999_999.9;

/// How the host feeds the look-ahead.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HostTiming {
    /// Never runs dry: the motion law alone (the reference a file is planned with).
    Ideal,
    /// Klipper's batch mode, reading the file 4096 bytes at a time (stalls emulated).
    Batch,
}

/// The printer configuration the law needs beyond the limits the file can change.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KlipperConfig {
    /// `max_z_velocity` (mm/s).
    pub max_z_velocity_mm_s: f64,
    /// `max_z_accel` (mm/s²).
    pub max_z_accel_mm_s2: f64,
    /// `max_extrude_only_velocity` (mm/s).
    pub max_extrude_only_velocity_mm_s: f64,
    /// `max_extrude_only_accel` (mm/s²).
    pub max_extrude_only_accel_mm_s2: f64,
    /// `instantaneous_corner_velocity` (mm/s).
    pub instantaneous_corner_velocity_mm_s: f64,
    /// How the host is fed.
    pub host: HostTiming,
}

impl KlipperConfig {
    /// From a profile: z and extruder limits, the extruder's corner velocity.
    pub fn from_profile(p: &Profile, host: HostTiming) -> KlipperConfig {
        KlipperConfig {
            max_z_velocity_mm_s: p.axes.z.velocity_mm_s,
            max_z_accel_mm_s2: p.axes.z.acceleration_mm_s2,
            max_extrude_only_velocity_mm_s: p.extruder.max_extrude_only_velocity_mm_s,
            max_extrude_only_accel_mm_s2: p.extruder.max_extrude_only_accel_mm_s2,
            instantaneous_corner_velocity_mm_s: p.planner.extruder_corner_velocity_mm_s,
            host,
        }
    }
}

/// What the host did (batch timing).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct HostStats {
    /// Look-ahead flushes because step generation caught up ("runout").
    pub runout_flushes: u64,
    /// Times the print time jumped ahead of the committed moves — the machine at rest,
    /// waiting for the step generator, though the file did not ask for it — and their
    /// total (s).
    pub stalls: u64,
    /// s.
    pub stall_time_s: f64,
    /// Moves that ended at rest with another move after them.
    pub full_stops: u64,
    /// Lazy look-ahead commits.
    pub lazy_flushes: u64,
}

/// One move as Klipper's toolhead holds it (`toolhead.Move`), speeds squared.
#[derive(Debug, Clone)]
struct KMove {
    mv: Move,
    move_d: f64,
    kinematic: bool,
    axes_r: [f64; 4],
    accel: f64,
    junction_deviation: f64,
    max_cruise_v2: f64,
    min_move_t: f64,
    delta_v2: f64,
    max_start_v2: f64,
    next_junction_v2: f64,
    max_mcr_start_v2: f64,
    mcr_delta_v2: f64,
}

impl KMove {
    fn new(mv: &Move, lim: &FirmwareLimits, cfg: &KlipperConfig) -> Option<KMove> {
        let d: [f64; 4] = std::array::from_fn(|i| mv.end[i] - mv.start[i]);
        let xyz = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let speed = mv.feed_mm_s;
        let (move_d, kinematic, accel, velocity) = if xyz < MIN_MOVE_MM {
            (d[3].abs(), false, EXTRUDE_ONLY_ACCEL, speed)
        } else {
            (xyz, true, lim.accel_mm_s2, speed.min(lim.velocity_mm_s))
        };
        if move_d <= 0.0 || velocity <= 0.0 {
            return None;
        }
        let inv = 1.0 / move_d;
        let axes_r = if kinematic {
            std::array::from_fn(|i| d[i] * inv)
        } else {
            [0.0, 0.0, 0.0, d[3] * inv]
        };
        let mcr_pseudo_accel = lim.accel_mm_s2 * (1.0 - lim.minimum_cruise_ratio);
        let scv = lim.square_corner_velocity_mm_s;
        let mut kmv = *mv;
        kmv.length_mm = move_d;
        if !kinematic {
            kmv.kind = MoveKind::Extrude;
        }
        let mut m = KMove {
            mv: kmv,
            move_d,
            kinematic,
            axes_r,
            accel,
            junction_deviation: scv * scv * (std::f64::consts::SQRT_2 - 1.0) / lim.accel_mm_s2,
            max_cruise_v2: velocity * velocity,
            min_move_t: move_d / velocity,
            delta_v2: 2.0 * move_d * accel,
            max_start_v2: 0.0,
            next_junction_v2: f64::INFINITY,
            max_mcr_start_v2: 0.0,
            mcr_delta_v2: 2.0 * move_d * mcr_pseudo_accel,
        };
        // Kinematics (cartesian, CoreXY): z motion is limited by the z share of the move.
        if kinematic && d[2] != 0.0 {
            let z_ratio = move_d / d[2].abs();
            m.limit_speed(
                cfg.max_z_velocity_mm_s * z_ratio,
                cfg.max_z_accel_mm_s2 * z_ratio,
            );
        }
        // Extruder: extruder-only moves and retractions run at its extrude-only limits.
        let r_e = m.axes_r[3];
        if d[3] != 0.0 && ((d[0] == 0.0 && d[1] == 0.0) || r_e < 0.0) {
            let inv_r = 1.0 / r_e.abs();
            m.limit_speed(
                cfg.max_extrude_only_velocity_mm_s * inv_r,
                cfg.max_extrude_only_accel_mm_s2 * inv_r,
            );
        }
        Some(m)
    }

    fn limit_speed(&mut self, speed: f64, accel: f64) {
        let v2 = speed * speed;
        if v2 < self.max_cruise_v2 {
            self.max_cruise_v2 = v2;
            self.min_move_t = self.move_d / speed;
        }
        self.accel = self.accel.min(accel);
        self.delta_v2 = 2.0 * self.move_d * self.accel;
        self.mcr_delta_v2 = self.mcr_delta_v2.min(self.delta_v2);
    }

    /// The junction with the previous move (`Move.calc_junction`).
    fn calc_junction(&mut self, prev: &KMove, icv: f64) {
        if !self.kinematic || !prev.kinematic {
            return;
        }
        let diff_r = self.axes_r[3] - prev.axes_r[3];
        let extruder_v2 = if diff_r != 0.0 {
            (icv / diff_r.abs()).powi(2)
        } else {
            self.max_cruise_v2
        };
        let mut max_start_v2 = self
            .max_cruise_v2
            .min(prev.max_cruise_v2)
            .min(prev.next_junction_v2)
            .min(prev.max_start_v2 + prev.delta_v2)
            .min(extruder_v2);
        let (a, b) = (&self.axes_r, &prev.axes_r);
        let junction_cos_theta = -(a[0] * b[0] + a[1] * b[1] + a[2] * b[2]);
        let sin_theta_d2 = (0.5 * (1.0 - junction_cos_theta)).max(0.0).sqrt();
        let cos_theta_d2 = (0.5 * (1.0 + junction_cos_theta)).max(0.0).sqrt();
        let one_minus_sin_theta_d2 = 1.0 - sin_theta_d2;
        if one_minus_sin_theta_d2 > 0.0 && cos_theta_d2 > 0.0 {
            let r_jd = sin_theta_d2 / one_minus_sin_theta_d2;
            let move_jd_v2 = r_jd * self.junction_deviation * self.accel;
            let pmove_jd_v2 = r_jd * prev.junction_deviation * prev.accel;
            let quarter_tan_theta_d2 = 0.25 * sin_theta_d2 / cos_theta_d2;
            let move_centripetal_v2 = self.delta_v2 * quarter_tan_theta_d2;
            let pmove_centripetal_v2 = prev.delta_v2 * quarter_tan_theta_d2;
            max_start_v2 = max_start_v2
                .min(move_jd_v2)
                .min(pmove_jd_v2)
                .min(move_centripetal_v2)
                .min(pmove_centripetal_v2);
        }
        self.max_start_v2 = max_start_v2;
        self.max_mcr_start_v2 = max_start_v2.min(prev.max_mcr_start_v2 + prev.mcr_delta_v2);
    }

    /// The trapezoid for the chosen junction speeds (`Move.set_junction`).
    fn profile(&self, start_v2: f64, cruise_v2: f64, end_v2: f64) -> SCurve {
        let half_inv_accel = 0.5 / self.accel;
        let accel_d = (cruise_v2 - start_v2) * half_inv_accel;
        let decel_d = (cruise_v2 - end_v2) * half_inv_accel;
        let cruise_d = self.move_d - accel_d - decel_d;
        let (start_v, cruise_v, end_v) = (start_v2.sqrt(), cruise_v2.sqrt(), end_v2.sqrt());
        let accel_t = accel_d / ((start_v + cruise_v) * 0.5);
        let cruise_t = cruise_d / cruise_v;
        let decel_t = decel_d / ((end_v + cruise_v) * 0.5);
        let fin = |t: f64| if t.is_finite() { t.max(0.0) } else { 0.0 };
        SCurve::trapezoid(
            self.move_d,
            start_v,
            cruise_v,
            end_v,
            self.accel,
            [fin(accel_t), fin(cruise_t), fin(decel_t)],
        )
    }
}

/// The state of the toolhead's queue (`special_queuing_state`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Queuing {
    /// After a flush: the next commit resynchronises the print time.
    NeedPrime,
    /// Moves are being committed.
    Main,
}

/// Klipper's toolhead, look-ahead and (in batch mode) flush timer, streaming plan items
/// to a sink. Times start at 0 with the first move (Klipper's own print time starts at
/// `BUFFER_TIME_START`).
pub struct KlipperPlanner<S> {
    cfg: KlipperConfig,
    limits: FirmwareLimits,
    queue: VecDeque<KMove>,
    junction_flush: f64,
    state: Queuing,
    /// Klipper's print time: the end of the committed moves (s).
    print_time: f64,
    /// Motion queuing: what must be flushed, and what was (s).
    need_flush_time: f64,
    last_flush_time: f64,
    last_step_gen_time: f64,
    timer_active: bool,
    do_kick: bool,
    /// Print time of t = 0 of the emitted timeline, once the first move was committed.
    origin: Option<f64>,
    /// End of the emitted timeline (s, from `origin`).
    clock_s: f64,
    /// Chunks read so far (batch host).
    chunk: u64,
    stats: HostStats,
    sink: S,
}

impl<S: ItemSink> KlipperPlanner<S> {
    /// A toolhead with the printer's limits, emitting to `sink`.
    pub fn new(limits: FirmwareLimits, cfg: KlipperConfig, sink: S) -> KlipperPlanner<S> {
        KlipperPlanner {
            cfg,
            limits,
            queue: VecDeque::new(),
            junction_flush: BUFFER_TIME_HIGH_S,
            state: Queuing::NeedPrime,
            print_time: 0.0,
            need_flush_time: 0.0,
            last_flush_time: 0.0,
            last_step_gen_time: 0.0,
            timer_active: false,
            do_kick: true,
            origin: None,
            clock_s: 0.0,
            chunk: 0,
            stats: HostStats::default(),
            sink,
        }
    }

    /// End of everything released (s).
    pub fn clock_s(&self) -> f64 {
        self.clock_s
    }

    /// What the host did so far.
    pub fn host_stats(&self) -> HostStats {
        self.stats
    }

    /// The sink.
    pub fn sink_mut(&mut self) -> &mut S {
        &mut self.sink
    }

    /// Takes the sink out.
    pub fn into_sink(self) -> S {
        self.sink
    }

    /// New limits from the file (`SET_VELOCITY_LIMIT`, `M204`).
    pub fn set_limits(&mut self, limits: FirmwareLimits) {
        self.limits = limits;
    }

    /// A move (`toolhead.move`).
    pub fn push_move(&mut self, mv: Move) -> Result<(), PlanError> {
        if mv.kind == MoveKind::Homing {
            // Homing runs as the firmware's own drip move: at rest before and after.
            self.flush_lookahead(false)?;
        }
        let Some(mut m) = KMove::new(&mv, &self.limits, &self.cfg) else {
            return Ok(());
        };
        let icv = self.cfg.instantaneous_corner_velocity_mm_s;
        let want_flush = match self.queue.back() {
            None => false,
            Some(prev) => {
                m.calc_junction(prev, icv);
                self.junction_flush -= m.min_move_t;
                self.junction_flush <= 0.0
            }
        };
        self.queue.push_back(m);
        if want_flush {
            self.process_lookahead(true)?;
        }
        if mv.kind == MoveKind::Homing {
            self.flush_lookahead(false)?;
        }
        Ok(())
    }

    /// Comes to rest and releases everything (`M400`, a wait, the end of the file), then a
    /// stop item.
    pub fn stop(&mut self, line: u64, reason: StopReason) -> Result<(), PlanError> {
        if self.cfg.host == HostTiming::Batch
            && matches!(
                reason,
                StopReason::Unknown | StopReason::WaitForTemperature | StopReason::ToolChange
            )
        {
            // Batch mode: heaters do not wait, and a macro Klipper does not know (or a
            // tool-change macro) queues nothing; the look-ahead is not flushed.
            return Ok(());
        }
        self.flush_lookahead(false)?;
        self.sink.item(&PlanItem::Stop {
            t_s: self.clock_s,
            line,
            reason,
        })
    }

    /// `G4`: rest, then stand still.
    pub fn dwell(&mut self, seconds: f64, line: u64) -> Result<(), PlanError> {
        self.flush_lookahead(false)?;
        // get_last_move_time() in the NeedPrime state resynchronises first.
        self.calc_print_time()?;
        self.ensure_origin();
        self.sink.item(&PlanItem::Dwell {
            t_s: self.clock_s,
            duration_s: seconds,
            line,
        })?;
        self.print_time += seconds.max(0.0);
        self.clock_s += seconds.max(0.0);
        Ok(())
    }

    /// The host has read the file up to `bytes` (batch mode): the flush timer runs once
    /// after every 4096-byte read.
    pub fn bytes_read(&mut self, bytes: u64) -> Result<(), PlanError> {
        if self.cfg.host != HostTiming::Batch {
            return Ok(());
        }
        // A line ending at byte `bytes` (exclusive) was complete after read number
        // (bytes − 1) / 4096: every read before that one ran the timer afterwards.
        let chunk = bytes.saturating_sub(1) / BATCH_READ_BYTES;
        while self.chunk < chunk {
            self.chunk += 1;
            self.flush_timer()?;
        }
        Ok(())
    }

    /// Everything left, at the end of the file.
    pub fn finish(&mut self) -> Result<(), PlanError> {
        self.flush_lookahead(false)
    }

    // ---- toolhead.py ----

    /// The print time of t = 0 (fixed when time first advances).
    fn ensure_origin(&mut self) -> f64 {
        *self.origin.get_or_insert(self.print_time)
    }

    fn calc_print_time(&mut self) -> Result<(), PlanError> {
        // Batch mode: the estimated print time is 0, so only the step generator matters.
        let kin_time = MIN_KIN_TIME_S.max(self.last_step_gen_time) + KIN_FLUSH_DELAY_S;
        let min_print_time = BUFFER_TIME_START_S.max(kin_time);
        if min_print_time > self.print_time {
            self.print_time = min_print_time;
        }
        // The emitted timeline: a jump in print time is time at rest.
        if let Some(origin) = self.origin {
            let gap = self.print_time - origin - self.clock_s;
            if gap > 1e-12 {
                // Time at rest the file did not ask for: waiting for step generation.
                self.stats.stalls += 1;
                self.stats.stall_time_s += gap;
                self.sink.item(&PlanItem::Dwell {
                    t_s: self.clock_s,
                    duration_s: gap,
                    line: 0,
                })?;
                self.clock_s += gap;
            }
        }
        Ok(())
    }

    fn process_lookahead(&mut self, lazy: bool) -> Result<(), PlanError> {
        let moves = self.flush_queue(lazy);
        if moves.is_empty() {
            return Ok(());
        }
        if lazy {
            self.stats.lazy_flushes += 1;
        }
        if self.state == Queuing::NeedPrime {
            self.state = Queuing::Main;
            self.calc_print_time()?;
        }
        let origin = self.ensure_origin();
        for (m, curve) in moves {
            let dur = curve.duration_s;
            let ends_at_rest = curve.v_exit == 0.0 && m.kinematic;
            self.sink.item(&PlanItem::Move(PlannedMove {
                mv: m.mv,
                t_start_s: self.print_time - origin,
                curve,
            }))?;
            self.print_time += dur;
            self.clock_s = self.print_time - origin;
            if ends_at_rest {
                self.stats.full_stops += 1;
            }
        }
        // note_mcu_movequeue_activity
        let mq_time = self.print_time + KIN_FLUSH_DELAY_S;
        self.need_flush_time = self.need_flush_time.max(mq_time);
        if self.do_kick {
            self.do_kick = false;
            self.timer_active = true;
        }
        Ok(())
    }

    fn flush_lookahead(&mut self, is_runout: bool) -> Result<(), PlanError> {
        let before = self.stats.full_stops;
        self.process_lookahead(false)?;
        self.state = Queuing::NeedPrime;
        self.junction_flush = BUFFER_TIME_HIGH_S;
        if is_runout {
            self.stats.runout_flushes += 1;
            if self.stats.full_stops > before {
                let t = self.clock_s;
                self.sink.item(&PlanItem::Stop {
                    t_s: t,
                    line: 0,
                    reason: StopReason::FirmwareStall,
                })?;
            }
        }
        Ok(())
    }

    fn handle_step_flush(&mut self, step_gen_time: f64) -> Result<(), PlanError> {
        if self.state != Queuing::Main {
            return Ok(());
        }
        if step_gen_time >= self.print_time - KIN_FLUSH_DELAY_S - 0.001 {
            self.flush_lookahead(true)?;
        }
        Ok(())
    }

    // ---- motion_queuing.py ----

    fn advance_flush_time(
        &mut self,
        want_flush_time: f64,
        want_step_gen_time: f64,
    ) -> Result<(), PlanError> {
        let flush_time = want_flush_time
            .max(self.last_flush_time)
            .max(want_step_gen_time - STEPCOMPRESS_FLUSH_S);
        let step_gen_time = want_step_gen_time
            .max(self.last_step_gen_time)
            .max(flush_time);
        self.handle_step_flush(step_gen_time)?;
        self.last_flush_time = flush_time;
        self.last_step_gen_time = step_gen_time;
        Ok(())
    }

    /// `_flush_handler_debug`, run after a read when the timer is due.
    fn flush_timer(&mut self) -> Result<(), PlanError> {
        if !self.timer_active {
            return Ok(());
        }
        let faux_time = self.need_flush_time - BATCH_LAG_S;
        let mut flush_count = 0u64;
        while self.last_step_gen_time < faux_time {
            let mut target = self.last_step_gen_time + STEP_BATCH_S;
            if flush_count > 100 && faux_time > target {
                target += ((faux_time - target) / STEP_BATCH_S).floor() * STEP_BATCH_S;
            }
            self.advance_flush_time(0.0, target)?;
            flush_count += 1;
        }
        if flush_count > 0 {
            return Ok(()); // runs again after the next read
        }
        self.advance_flush_time(self.need_flush_time + FLUSH_EXTRA_S, 0.0)?;
        self.do_kick = true;
        self.timer_active = false;
        Ok(())
    }

    // ---- LookAheadQueue.flush ----

    /// Plans the queue backward from a stop at its end and takes the moves that are
    /// final (all of them unless `lazy`), with their profiles.
    fn flush_queue(&mut self, lazy: bool) -> Vec<(KMove, SCurve)> {
        self.junction_flush = LOOKAHEAD_FLUSH_TIME_S;
        let n = self.queue.len();
        let mut update_flush_count = lazy;
        let mut flush_count = n;
        // (start_v2, cruise_v2 if known, next_start_v2) per move.
        let mut info: Vec<(f64, Option<f64>, f64)> = vec![(0.0, None, 0.0); n];
        let (mut next_start_v2, mut next_mcr_start_v2, mut peak_cruise_v2) = (0.0f64, 0.0, 0.0);
        let mut pending_cv2_assign = 0usize;
        for i in (0..n).rev() {
            let m = &self.queue[i];
            let reachable_start_v2 = next_start_v2 + m.delta_v2;
            let start_v2 = m.max_start_v2.min(reachable_start_v2);
            let mut cruise_v2 = None;
            pending_cv2_assign += 1;
            let reach_mcr_start_v2 = next_mcr_start_v2 + m.mcr_delta_v2;
            let mcr_start_v2 = m.max_mcr_start_v2.min(reach_mcr_start_v2);
            if mcr_start_v2 < reach_mcr_start_v2 {
                // This move can accelerate.
                if mcr_start_v2 + m.mcr_delta_v2 > next_mcr_start_v2 || pending_cv2_assign > 1 {
                    // It can both accelerate and decelerate, or a full acceleration is
                    // followed by a full deceleration: a peak.
                    if update_flush_count && peak_cruise_v2 != 0.0 {
                        flush_count = i + pending_cv2_assign;
                        update_flush_count = false;
                    }
                    peak_cruise_v2 = (mcr_start_v2 + reach_mcr_start_v2) * 0.5;
                }
                cruise_v2 = Some(
                    ((start_v2 + reachable_start_v2) * 0.5)
                        .min(m.max_cruise_v2)
                        .min(peak_cruise_v2),
                );
                pending_cv2_assign = 0;
            }
            info[i] = (start_v2, cruise_v2, next_start_v2);
            next_start_v2 = start_v2;
            next_mcr_start_v2 = mcr_start_v2;
        }
        if update_flush_count || flush_count == 0 {
            return Vec::new();
        }
        let mut out = Vec::with_capacity(flush_count);
        let mut prev_cruise_v2 = 0.0f64;
        for (start_v2, cruise_v2, next_start_v2) in info.into_iter().take(flush_count) {
            let m = self
                .queue
                .pop_front()
                .expect("queue holds flush_count moves");
            // A move that cannot accelerate keeps the previous cruise speed.
            let cruise_v2 = cruise_v2.unwrap_or_else(|| prev_cruise_v2.min(start_v2));
            let curve = m.profile(
                start_v2.min(cruise_v2),
                cruise_v2,
                next_start_v2.min(cruise_v2),
            );
            prev_cruise_v2 = cruise_v2;
            out.push((m, curve));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::CornerLimits;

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
            velocity_mm_s: 300.0,
            accel_mm_s2: 3000.0,
            square_corner_velocity_mm_s: 5.0,
            minimum_cruise_ratio: 0.0,
            axis_velocity_mm_s: [300.0; 4],
            axis_accel_mm_s2: [3000.0; 4],
            print_accel_mm_s2: 3000.0,
            travel_accel_mm_s2: 3000.0,
            retract_accel_mm_s2: 3000.0,
            jerk_mm_s: None,
            junction_deviation_mm: None,
        }
    }

    fn cfg(host: HostTiming) -> KlipperConfig {
        KlipperConfig {
            max_z_velocity_mm_s: 10.0,
            max_z_accel_mm_s2: 100.0,
            max_extrude_only_velocity_mm_s: 50.0,
            max_extrude_only_accel_mm_s2: 1000.0,
            instantaneous_corner_velocity_mm_s: 1.0,
            host,
        }
    }

    fn mv(start: [f64; 4], end: [f64; 4], feed: f64) -> Move {
        let d: [f64; 4] = std::array::from_fn(|i| end[i] - start[i]);
        let xyz = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        Move {
            line: 1,
            start,
            end,
            length_mm: if xyz > 0.0 { xyz } else { d[3].abs() },
            kind: if xyz > 0.0 {
                MoveKind::Travel
            } else {
                MoveKind::Extrude
            },
            arc: false,
            max_velocity_mm_s: feed,
            max_accel_mm_s2: 3000.0,
            max_jerk_mm_s3: 1e9,
            corner: CornerLimits {
                square_corner_velocity_mm_s: Some(5.0),
                max_velocity_step_mm_s: None,
                extruder_corner_velocity_mm_s: 1.0,
            },
            feed_mm_s: feed,
        }
    }

    fn moves(items: &[PlanItem]) -> Vec<&PlannedMove> {
        items
            .iter()
            .filter_map(|i| match i {
                PlanItem::Move(m) => Some(m),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn a_single_move_is_a_trapezoid() {
        // 100 mm at 100 mm/s, 3000 mm/s²: ramps of 1/30 s and 5/3 mm each.
        let mut k = KlipperPlanner::new(limits(), cfg(HostTiming::Ideal), Items::default());
        k.push_move(mv([0.0; 4], [100.0, 0.0, 0.0, 0.0], 100.0))
            .unwrap();
        k.finish().unwrap();
        let items = k.into_sink().0;
        let m = moves(&items);
        assert_eq!(m.len(), 1);
        let want = 2.0 / 30.0 + (100.0 - 10.0 / 3.0) / 100.0;
        assert!((m[0].curve.duration_s - want).abs() < 1e-12);
        assert_eq!(m[0].t_start_s, 0.0);
    }

    #[test]
    fn a_square_corner_is_taken_at_the_square_corner_velocity() {
        let mut k = KlipperPlanner::new(limits(), cfg(HostTiming::Ideal), Items::default());
        k.push_move(mv([0.0; 4], [50.0, 0.0, 0.0, 0.0], 100.0))
            .unwrap();
        k.push_move(mv([50.0, 0.0, 0.0, 0.0], [50.0, 50.0, 0.0, 0.0], 100.0))
            .unwrap();
        k.finish().unwrap();
        let items = k.into_sink().0;
        let m = moves(&items);
        assert!(
            (m[0].curve.v_exit - 5.0).abs() < 1e-9,
            "{}",
            m[0].curve.v_exit
        );
        assert!((m[1].curve.v_entry - 5.0).abs() < 1e-9);
    }

    #[test]
    fn an_extruder_only_move_stops_the_head_and_runs_at_its_own_limits() {
        let mut k = KlipperPlanner::new(limits(), cfg(HostTiming::Ideal), Items::default());
        k.push_move(mv([0.0; 4], [50.0, 0.0, 0.0, 0.0], 100.0))
            .unwrap();
        // A 2 mm retraction asked at 100 mm/s: limited to 50 mm/s and 1000 mm/s².
        k.push_move(mv([50.0, 0.0, 0.0, 0.0], [50.0, 0.0, 0.0, -2.0], 100.0))
            .unwrap();
        k.push_move(mv([50.0, 0.0, 0.0, -2.0], [0.0, 0.0, 0.0, -2.0], 100.0))
            .unwrap();
        k.finish().unwrap();
        let items = k.into_sink().0;
        let m = moves(&items);
        assert_eq!(m[0].curve.v_exit, 0.0);
        // 2 mm at 1000 mm/s²: a triangle to √(2·1000·1) = 44.7 mm/s, below 50.
        assert!((m[1].curve.v_peak - 2000f64.sqrt()).abs() < 1e-9);
        assert_eq!(m[2].curve.v_entry, 0.0);
    }

    #[test]
    fn minimum_cruise_ratio_slows_short_zig_zags() {
        let zigzag = |mcr: f64| {
            let mut lim = limits();
            lim.minimum_cruise_ratio = mcr;
            let mut k = KlipperPlanner::new(lim, cfg(HostTiming::Ideal), Items::default());
            let mut p = [0.0; 4];
            for i in 0..20 {
                let q = [p[0] + 2.0, if i % 2 == 0 { 2.0 } else { 0.0 }, 0.0, 0.0];
                k.push_move(mv(p, q, 300.0)).unwrap();
                p = q;
            }
            k.finish().unwrap();
            k.clock_s()
        };
        assert!(zigzag(0.5) > zigzag(0.0) * 1.01);
    }

    #[test]
    fn batch_host_stalls_when_reads_commit_too_little_motion() {
        // 2000 short collinear moves of 10 ms each, 60 bytes each: a 4096-byte read holds
        // 0.68 s of motion and never stalls; 600 bytes each (0.068 s a read) stalls.
        let run = |bytes_per_move: u64| {
            let mut k = KlipperPlanner::new(limits(), cfg(HostTiming::Batch), Items::default());
            let mut p = [0.0; 4];
            let mut bytes = 0;
            for i in 0..2000 {
                let q = [p[0] + 0.5, 0.0, 0.0, 0.0];
                k.push_move(mv(p, q, 50.0 + (i % 2) as f64)).unwrap();
                bytes += bytes_per_move;
                k.bytes_read(bytes).unwrap();
                p = q;
            }
            k.finish().unwrap();
            k.host_stats()
        };
        assert_eq!(run(60).stalls, 0);
        let s = run(600);
        assert!(s.stalls > 10, "{s:?}");
        assert!(s.stall_time_s > 1.0, "{s:?}");
    }
}
