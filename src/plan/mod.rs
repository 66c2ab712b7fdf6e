//! From G-code to the motion the printer executes: modal interpretation (units, absolute
//! or relative coordinates, `G92` offsets, feedrates, limit commands), arcs linearised
//! within a chord tolerance, streaming look-ahead with a documented junction rule,
//! jerk-limited (S-curve) speed profiles per move, and sampling every Ts.
//!
//! The pipeline is push-based and streams: a line goes in, and whatever became final comes
//! out of the other end, so memory does not grow with the length of a print.
//!
//! ```text
//! lines ─► Interpreter ─► Block (Move | Dwell | Stop) ─► Lookahead ─► PlanItem ─► Sampler ─► Sample
//! ```
//!
//! ```
//! use hfbf_gcode::{plan, profile::Profile};
//! let gcode = b"G21\nG90\nG1 X10 F3000\nG1 Y10\n";
//! let mut samples = Vec::new();
//! let summary = plan::plan_reader(&gcode[..], &Profile::default_profile(), |s: &plan::Sample| {
//!     samples.push(*s);
//!     Ok(())
//! })
//! .unwrap();
//! assert_eq!(summary.moves, 2);
//! let last = samples.last().unwrap();
//! assert_eq!((last.pos[0], last.pos[1]), (10.0, 10.0));
//! ```
//!
//! # References
//! Klipper `klippy/toolhead.py` (look-ahead, square-corner velocity) and
//! `klippy/extras/gcode_arcs.py`; Marlin `planner.cpp` (classic jerk, junction deviation).

mod arc;
pub mod firmware;
mod interp;
mod lookahead;
mod sample;
pub mod scurve;
mod summary;

use std::io::BufRead;

pub use firmware::{Law, Planner};
pub use interp::{syntax_error, CoordFrame, Interpreter, InterpreterStats};
pub use lookahead::{junction_speed, ItemSink, Lookahead, MAX_QUEUE};
pub use sample::{Lend, Sample, SampleSink, Sampler};
pub use scurve::SCurve;
pub use summary::{AxisPeaks, PlanSummary};

use crate::gcode::{lex_line, LineReader, Statement};
use crate::profile::Profile;

/// Errors of interpretation and planning.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    /// The input is malformed at a line and column.
    #[error("{line}:{column}: {message}")]
    Input {
        /// 1-based line.
        line: u64,
        /// 1-based byte column.
        column: u32,
        /// What is wrong, naming the offending text.
        message: String,
        /// The source line (lossy UTF-8).
        source_line: String,
    },
    /// Reading the input or writing an output failed.
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// A downstream consumer failed.
    #[error("{0}")]
    Sink(String),
}

/// What a move is, for accelerations and reporting.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MoveKind {
    /// x/y/z motion without extrusion.
    Travel,
    /// x/y/z motion with extrusion (or retraction while moving, "wipe").
    Print,
    /// Extruder only: retract or unretract (also firmware `G10`/`G11`).
    Extrude,
    /// A `G28` homing move.
    Homing,
}

/// Corner rule parameters in force for a move.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CornerLimits {
    /// Square-corner velocity (mm/s), if that rule is active.
    pub square_corner_velocity_mm_s: Option<f64>,
    /// Per-axis velocity steps (mm/s), if classic jerk is active.
    pub max_velocity_step_mm_s: Option<[f64; 4]>,
    /// Extruder instantaneous corner velocity (mm/s).
    pub extruder_corner_velocity_mm_s: f64,
}

/// One straight piece of machine motion with its resolved path limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Move {
    /// 1-based source line.
    pub line: u64,
    /// Machine position at the start `[x, y, z, e]` (mm).
    pub start: [f64; 4],
    /// Machine position at the end (mm).
    pub end: [f64; 4],
    /// Path length: x/y/z distance, or |Δe| for an extruder-only move (mm).
    pub length_mm: f64,
    /// What it is.
    pub kind: MoveKind,
    /// Whether it is one chord of a linearised arc.
    pub arc: bool,
    /// Cruise speed limit along the path (mm/s).
    pub max_velocity_mm_s: f64,
    /// Acceleration limit along the path (mm/s²).
    pub max_accel_mm_s2: f64,
    /// Jerk limit along the path (mm/s³).
    pub max_jerk_mm_s3: f64,
    /// Corner rule for the junction into this move.
    pub corner: CornerLimits,
    /// The speed the line asks for (mm/s): its feedrate times the `M220` factor, before
    /// any limit (firmware planners apply their own limits to it).
    pub feed_mm_s: f64,
}

impl Move {
    /// `end − start`.
    #[inline]
    pub fn delta(&self) -> [f64; 4] {
        [
            self.end[0] - self.start[0],
            self.end[1] - self.start[1],
            self.end[2] - self.start[2],
            self.end[3] - self.start[3],
        ]
    }

    /// Per-axis displacement per mm of path (the x/y/z part is the unit direction).
    #[inline]
    pub fn axis_ratios(&self) -> [f64; 4] {
        let d = self.delta();
        let inv = 1.0 / self.length_mm;
        [d[0] * inv, d[1] * inv, d[2] * inv, d[3] * inv]
    }

    /// Unit direction in x/y/z (zero for an extruder-only move).
    #[inline]
    pub fn unit(&self) -> [f64; 3] {
        if self.is_kinematic() {
            let r = self.axis_ratios();
            [r[0], r[1], r[2]]
        } else {
            [0.0; 3]
        }
    }

    /// mm of extrusion per mm of path.
    #[inline]
    pub fn e_ratio(&self) -> f64 {
        self.axis_ratios()[3]
    }

    /// Whether the tool head moves.
    #[inline]
    pub fn is_kinematic(&self) -> bool {
        self.kind != MoveKind::Extrude
    }
}

/// The motion limits a firmware has in force, as the file sets them (`M201`, `M203`,
/// `M204`, `M205`, `M566`, `SET_VELOCITY_LIMIT`): unlike the planner's own limits these are
/// not capped by the profile — a firmware obeys what the file sets. Starts from the
/// printer's configuration (the profile).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FirmwareLimits {
    /// Klipper's `max_velocity`: the path speed limit (mm/s).
    pub velocity_mm_s: f64,
    /// Klipper's `max_accel` (mm/s²).
    pub accel_mm_s2: f64,
    /// Klipper's `square_corner_velocity` (mm/s).
    pub square_corner_velocity_mm_s: f64,
    /// Klipper's `minimum_cruise_ratio`.
    pub minimum_cruise_ratio: f64,
    /// Marlin's per-axis maximum feedrates `[x, y, z, e]` (mm/s, `M203`).
    pub axis_velocity_mm_s: [f64; 4],
    /// Marlin's per-axis maximum accelerations (mm/s², `M201`).
    pub axis_accel_mm_s2: [f64; 4],
    /// Marlin's print, travel and retract accelerations (mm/s², `M204 P/T/R`).
    pub print_accel_mm_s2: f64,
    /// See `print_accel_mm_s2`.
    pub travel_accel_mm_s2: f64,
    /// See `print_accel_mm_s2`.
    pub retract_accel_mm_s2: f64,
    /// Marlin's classic jerk per axis (mm/s, `M205 X/Y/Z/E`), when that rule is in force.
    pub jerk_mm_s: Option<[f64; 4]>,
    /// Marlin's junction deviation (mm, `M205 J`), when that rule is in force.
    pub junction_deviation_mm: Option<f64>,
}

impl FirmwareLimits {
    /// The printer's configured limits, from the profile.
    pub fn from_profile(p: &Profile) -> FirmwareLimits {
        let ax = p.axes.limits();
        let v = ax[0].velocity_mm_s.max(ax[1].velocity_mm_s);
        let a = ax[0].acceleration_mm_s2.max(ax[1].acceleration_mm_s2);
        let scv = p.planner.square_corner_velocity_mm_s;
        let jerk = p.planner.max_velocity_step_mm_s;
        FirmwareLimits {
            velocity_mm_s: v,
            accel_mm_s2: a,
            square_corner_velocity_mm_s: scv.unwrap_or(5.0),
            minimum_cruise_ratio: p.firmware.minimum_cruise_ratio,
            axis_velocity_mm_s: std::array::from_fn(|i| ax[i].velocity_mm_s),
            axis_accel_mm_s2: std::array::from_fn(|i| ax[i].acceleration_mm_s2),
            print_accel_mm_s2: a,
            travel_accel_mm_s2: a,
            retract_accel_mm_s2: ax[3].acceleration_mm_s2,
            jerk_mm_s: jerk,
            // Marlin's junction deviation equivalent to the square-corner velocity (the
            // two rules are the same formula: jd = scv²(√2 − 1)/a).
            junction_deviation_mm: match (jerk, scv) {
                (None, Some(scv)) => Some(scv * scv * (std::f64::consts::SQRT_2 - 1.0) / a),
                _ => None,
            },
        }
    }
}

/// Why the machine comes to rest.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// `G4`.
    Dwell,
    /// `M109`/`M190`/`M191`/`M116`/`TEMPERATURE_WAIT`.
    WaitForTemperature,
    /// `G28`.
    Homing,
    /// `T<n>`.
    ToolChange,
    /// `M600`, `M0`, `M1`, `M25`, `PAUSE`.
    Pause,
    /// `M400`, `M84`/`M18`.
    WaitForMoves,
    /// A macro or G-code whose motion is unknown.
    Unknown,
    /// End of file.
    EndOfFile,
    /// The firmware's look-ahead ran dry and it stopped to re-synchronise (Klipper's
    /// runout flush): not in the file, an artefact of how the firmware was fed.
    FirmwareStall,
}

impl StopReason {
    /// Lower-case name for reports.
    pub fn name(self) -> &'static str {
        match self {
            StopReason::Dwell => "dwell",
            StopReason::WaitForTemperature => "wait_for_temperature",
            StopReason::Homing => "homing",
            StopReason::ToolChange => "tool_change",
            StopReason::Pause => "pause",
            StopReason::WaitForMoves => "wait_for_moves",
            StopReason::Unknown => "unknown_command",
            StopReason::EndOfFile => "end_of_file",
            StopReason::FirmwareStall => "firmware_stall",
        }
    }
}

/// What the interpreter produces.
#[derive(Debug, Clone, PartialEq)]
pub enum Block {
    /// A straight move.
    Move(Move),
    /// Stand still for a time (after coming to rest).
    Dwell {
        /// Duration (s).
        seconds: f64,
        /// Source line.
        line: u64,
    },
    /// Come to rest.
    Stop {
        /// Source line.
        line: u64,
        /// Why.
        reason: StopReason,
    },
    /// The firmware's limits changed (read only by the firmware planners).
    Limits(FirmwareLimits),
}

/// A move with its timing.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedMove {
    /// The move.
    pub mv: Move,
    /// When it starts (s).
    pub t_start_s: f64,
    /// Its speed profile.
    pub curve: SCurve,
}

impl PlannedMove {
    /// Machine position at absolute time `t_s` (clamped to the move).
    pub fn position_at(&self, t_s: f64) -> [f64; 4] {
        let (s, _, _) = self.curve.eval(t_s - self.t_start_s);
        let f = (s / self.mv.length_mm).clamp(0.0, 1.0);
        let d = self.mv.delta();
        std::array::from_fn(|i| {
            if f >= 1.0 {
                self.mv.end[i]
            } else {
                self.mv.start[i] + d[i] * f
            }
        })
    }
}

/// What the look-ahead releases, in time order.
// Items are handed on by reference one at a time, never stored in bulk, so the size of
// the move variant costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum PlanItem {
    /// A move.
    Move(PlannedMove),
    /// Standing still.
    Dwell {
        /// Start (s).
        t_s: f64,
        /// Duration (s).
        duration_s: f64,
        /// Source line.
        line: u64,
    },
    /// The machine is at rest here.
    Stop {
        /// Time (s).
        t_s: f64,
        /// Source line.
        line: u64,
        /// Why.
        reason: StopReason,
    },
}

/// Forwards blocks from the interpreter to the look-ahead.
impl<S: ItemSink> Lookahead<S> {
    /// Takes one block.
    pub fn push(&mut self, block: Block) -> Result<(), PlanError> {
        match block {
            Block::Move(mv) => self.push_move(mv),
            Block::Dwell { seconds, line } => self.dwell(seconds, line),
            Block::Stop { line, reason } => self.stop(line, reason),
            Block::Limits(_) => Ok(()),
        }
    }
}

/// Passes every item to the summary and then to `next`.
pub struct Tee<'a, S> {
    summary: &'a mut PlanSummary,
    next: S,
}

impl<S: ItemSink> ItemSink for Tee<'_, S> {
    fn item(&mut self, item: &PlanItem) -> Result<(), PlanError> {
        self.summary.observe(item);
        self.next.item(item)
    }
}

/// Runs interpretation and look-ahead over a whole G-code stream, handing every plan
/// item to `sink`, with the profile's motion law. Returns the summary and the sink.
pub fn plan_items<R: BufRead, S: ItemSink>(
    input: R,
    profile: &Profile,
    sink: S,
) -> Result<(PlanSummary, S), PlanError> {
    plan_items_with(input, profile, Law::of_profile(profile), sink)
}

/// [`plan_items`] with a given motion law (the firmware's, to predict how a printer runs
/// a file).
pub fn plan_items_with<R: BufRead, S: ItemSink>(
    input: R,
    profile: &Profile,
    law: Law,
    sink: S,
) -> Result<(PlanSummary, S), PlanError> {
    let mut interp = Interpreter::new(profile);
    if law != Law::SCurve {
        interp.firmware_arcs(profile.firmware.arc_resolution_mm);
    }
    let mut summary = PlanSummary::new(profile);
    let mut reader = LineReader::new(input);
    let mut st = Statement::default();
    let (sink, host) = {
        let mut la = Planner::new(
            law,
            profile,
            Tee {
                summary: &mut summary,
                next: sink,
            },
        );
        let mut read = 0u64;
        while let Some((line_no, bytes, ending)) = reader.next_line()? {
            read += (bytes.len() + ending.as_bytes().len()) as u64;
            la.bytes_read(read)?;
            lex_line(bytes, &mut st).map_err(|e| interp::syntax_error(line_no, bytes, &e))?;
            interp.interpret(line_no, bytes, &st, &mut |b| la.push(b))?;
        }
        let last = interp.last_line();
        interp.finish(&mut |b| la.push(b))?;
        la.stop(last, StopReason::EndOfFile)?;
        let host = la.host_stats();
        (la.into_sink().next, host)
    };
    summary.finish(interp.stats(), reader.bytes_read());
    summary.motion_law = law.name();
    summary.firmware_host = host;
    Ok((summary, sink))
}

/// Plans a whole G-code stream and samples it every Ts of the profile.
pub fn plan_reader<R: BufRead, S: SampleSink>(
    input: R,
    profile: &Profile,
    samples: S,
) -> Result<PlanSummary, PlanError> {
    plan_reader_with(input, profile, Law::of_profile(profile), samples)
}

/// [`plan_reader`] with a given motion law.
pub fn plan_reader_with<R: BufRead, S: SampleSink>(
    input: R,
    profile: &Profile,
    law: Law,
    samples: S,
) -> Result<PlanSummary, PlanError> {
    let start = Interpreter::new(profile).machine_position();
    let sampler = Sampler::new(profile.sample_time_s, start, samples);
    let (mut summary, sampler) = plan_items_with(input, profile, law, sampler)?;
    let (_, n) = sampler.finish()?;
    summary.samples = n;
    Ok(summary)
}
