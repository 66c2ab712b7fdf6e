//! The main job: shape a G-code file's x/y motion and write it back.
//!
//! ```text
//! lines ─► Interpreter ─► Planner ─► Sampler ─► StreamShaper (x, y) ─► commands
//!   │                                                                      │
//!   └──────────── pending lines (in order) ──────► emission ◄──────────────┘
//! ```
//!
//! Every input line waits in a queue until the shaped command covering its time exists,
//! then is written in order: a line without x/y motion byte for byte, a move as `G1`
//! segments of the shaped command over the move's own time span (so its extrusion, z and
//! line order stay where they were in time; `emit`). Motion is split into chunks at sync
//! points (dwell, heat-and-wait, homing, tool change, pause, end of file): the shaper ends
//! each chunk at rest at exactly the original position, with a settling tail written
//! before the sync line when the command needs one. Memory is bounded by the look-ahead
//! queue and the controller's preview, not by the print.

pub mod emit;

use std::collections::VecDeque;
use std::io::{BufRead, Write};

use crate::control::stream::StreamShaper;
use crate::control::track::{Controller, TrackError};
use crate::gcode::{lex_line, write_line, LineEnding, LineReader, Statement};
use crate::model::SimOptions;
use crate::plan::{
    Block, CoordFrame, Interpreter, ItemSink, Law, MoveKind, PlanError, PlanItem, PlannedMove,
    Planner, Sample, SampleSink, Sampler, StopReason,
};
use crate::profile::{Flavor, Profile, ShapedLimits};
use emit::{fmt, Point, SegmentWriter};

/// Settings of a shaping run.
#[derive(Debug, Clone, Copy)]
pub struct ShapeOptions {
    /// The controllers of the x and y axes (of one kind, with their own settings:
    /// [`Controller::for_printer`]).
    pub controllers: [Controller; 2],
    /// Largest distance between the emitted segments and the shaped command (mm).
    pub tolerance_mm: f64,
    /// Virtual printer settings (the hybrid controller's plant).
    pub sim: SimOptions,
    /// Largest distance the shaped command may be from the planned path (mm): a safety
    /// limit against a controller that has gone unstable.
    pub max_deviation_mm: f64,
    /// Rest the x/y command gets before a hold (an extruder-only or z-only move, during
    /// which the firmware keeps x/y still) when the path has just stopped there (s): the
    /// command settles in it, then stands still for the whole hold, as the controller
    /// planned. Extra print time, at most [`REST_SHARE`] of it ([`default_settle_s`]).
    pub settle_s: f64,
    /// What to do with the input shaper the firmware applies itself
    /// (`firmware.input_shaper`).
    pub firmware_shaper: FirmwareShaperMode,
}

/// What the shaped file does with the firmware's own input shaper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FirmwareShaperMode {
    /// Switch it off for the shaped motion and restore the profile's settings at the end
    /// (Klipper `SET_INPUT_SHAPER`, Marlin/Prusa `M593`, RepRapFirmware `M593 P`): the
    /// shaped command is the motion, shaping it again would undo the compensation.
    #[default]
    Off,
    /// Leave it on: the shaped file does not touch it (the controllers and the report must
    /// then include it).
    Keep,
}

/// The axes (`"X"`, `"Y"`) the profile's `firmware.input_shaper` shapes, with their
/// settings (none when the profile does not say or names none).
fn configured_shapers(profile: &Profile) -> Vec<(&'static str, &crate::profile::FirmwareShaper)> {
    let Some(axes) = &profile.firmware.input_shaper else {
        return Vec::new();
    };
    ["X", "Y"]
        .into_iter()
        .zip(axes)
        .filter_map(|(a, s)| s.as_ref().map(|s| (a, s)))
        .collect()
}

/// The lines that switch the firmware's input shaper off on the axes the profile says it
/// shapes (none when the profile does not say).
pub fn shaper_off_lines(profile: &Profile) -> Vec<String> {
    let on: Vec<&str> = configured_shapers(profile)
        .iter()
        .map(|(a, _)| *a)
        .collect();
    if on.is_empty() {
        return Vec::new();
    }
    match profile.firmware.flavor {
        Flavor::Klipper => vec![format!(
            "SET_INPUT_SHAPER {}",
            on.iter()
                .map(|a| format!("SHAPER_FREQ_{a}=0"))
                .collect::<Vec<_>>()
                .join(" ")
        )],
        Flavor::Marlin => on.iter().map(|a| format!("M593 {a} F0")).collect(),
        Flavor::RepRap => vec!["M593 P\"none\"".into()],
    }
}

/// The lines that restore the firmware's input shaper as the profile configures it.
pub fn shaper_restore_lines(profile: &Profile) -> Vec<String> {
    let on = configured_shapers(profile);
    if on.is_empty() {
        return Vec::new();
    }
    match profile.firmware.flavor {
        Flavor::Klipper => vec![format!(
            "SET_INPUT_SHAPER {}",
            on.iter()
                .map(|(a, s)| format!(
                    "SHAPER_TYPE_{a}={} SHAPER_FREQ_{a}={} DAMPING_RATIO_{a}={}",
                    s.kind,
                    fmt(s.frequency_hz, 3),
                    fmt(s.damping_ratio, 4)
                ))
                .collect::<Vec<_>>()
                .join(" ")
        )],
        Flavor::Marlin => on
            .iter()
            .map(|(a, s)| {
                format!(
                    "M593 {a} F{} D{}",
                    fmt(s.frequency_hz, 3),
                    fmt(s.damping_ratio, 4)
                )
            })
            .collect(),
        // RepRapFirmware has one shaper for all axes.
        Flavor::RepRap => {
            let s = on[0].1;
            vec![format!(
                "M593 P\"{}\" F{} S{}",
                s.kind,
                fmt(s.frequency_hz, 3),
                fmt(s.damping_ratio, 4)
            )]
        }
    }
}

/// Whether a lexed line configures the firmware's input shaper (`SET_INPUT_SHAPER`,
/// `M593`).
fn is_shaper_command(bytes: &[u8], st: &Statement) -> bool {
    match st.code() {
        Some((b'M', 593, None)) => true,
        None => st
            .extended_name(bytes)
            .is_some_and(|n| n.eq_ignore_ascii_case("SET_INPUT_SHAPER")),
        _ => false,
    }
}

/// Share of the print time the rests before holds may take (1 %), and how many full rests
/// may be saved up.
pub const REST_SHARE: f64 = 0.01;

/// Default largest distance between the emitted segments and the shaped command (mm):
/// 0.2 µm, two steps of the emitted coordinates' 0.1 µm resolution. The firmware's byte
/// budget widens it where the command is dense.
pub const DEFAULT_TOLERANCE_MM: f64 = 0.0002;
const REST_TOKENS_MAX: f64 = 25.0;

/// Around a hold, a command this close to the hold's value counts as still (mm): twice the
/// 1 µm resolution of written coordinates.
const REST_QUIET_MM: f64 = 0.002;

/// Default [`ShapeOptions::settle_s`] for a profile: a quarter of the slower axis' mode
/// period (s), between 5 and 20 ms.
pub fn default_settle_s(model: &Profile) -> f64 {
    let f = model
        .axes
        .x
        .model
        .natural_frequency_hz()
        .min(model.axes.y.model.natural_frequency_hz());
    (0.25 / f).clamp(0.005, 0.02)
}

/// A tail sample this close to the one written before it counts as settled (mm) and is
/// left out; the tail's last sample, the rest itself, is always written.
const TAIL_STILL_MM: f64 = 0.0005;

/// Most points gathered before a run of motion lines is written out.
const MAX_RUN_POINTS: usize = 4096;

/// What a shaping run did.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct ShapeStats {
    /// Input lines.
    pub lines_in: u64,
    /// Output lines.
    pub lines_out: u64,
    /// Input lines replaced by shaped segments.
    pub lines_rewritten: u64,
    /// `G1` segments written.
    pub segments: u64,
    /// Most segments started in one second of print time.
    pub peak_segments_per_s: u64,
    /// Segments whose feedrate was clamped to [1 mm/s, the velocity limit set].
    pub clamped_segments: u64,
    /// Segments per second of shaped motion time.
    pub mean_segments_per_s: f64,
    /// Time covered by the written segments and tails (s).
    pub segment_time_s: f64,
    /// Chunks (motion between sync points).
    pub chunks: u64,
    /// Moves without x/y motion (retractions, unretractions, primes, z moves) written as the
    /// slicer wrote them while the x/y command stands still (the controllers plan for it:
    /// holds), and their total time (s).
    pub holds: u64,
    /// s.
    pub hold_time_s: f64,
    /// x/y settling written before holds where the path had just stopped (s): print time
    /// the shaped file adds.
    pub hold_rest_s: f64,
    /// Travels whose z change was taken out of their x/y motion and written as a z move of
    /// its own (lift first, lower last: the firmware would otherwise cap the shaped
    /// segments' acceleration at its z limit), and the print time those z moves add (s).
    pub lifts: u64,
    /// s.
    pub lift_time_s: f64,
    /// Such travels left as they are because the print-time share for lifts was spent.
    pub lifts_not_split: u64,
    /// `G1 F…` lines of the input left out (the segments carry their own feedrates).
    pub feed_lines_dropped: u64,
    /// Settling tails written before sync points, and their total time (s).
    pub tails: u64,
    /// s.
    pub tail_time_s: f64,
    /// Planned duration of the original (s).
    pub original_duration_s: f64,
    /// The firmware's segment limit (from the profile).
    pub max_segments_per_s: f64,
    /// Largest tolerance the byte budget made a segment use (mm), and the segments that had
    /// to last longer than the tolerance allowed because the budget was spent.
    pub max_tolerance_used_mm: f64,
    /// See `max_tolerance_used_mm`.
    pub budget_stretched_segments: u64,
    /// Stand-still time at the end of a written stretch (the command at rest with no
    /// segment after it to carry the time; a dwell would make Klipper flush), left out (s).
    pub still_dropped_s: f64,
    /// Compensation the travel range made the controllers give up (per axis: command
    /// samples that would have left it, and the most given up at one, mm).
    pub range_limited: crate::control::stream::RangeLimits,
    /// Largest distance between the shaped command and the planned path (mm), and where.
    pub max_command_deviation_mm: f64,
    /// 1-based input line of `max_command_deviation_mm`.
    pub max_command_deviation_line: u64,
    /// Hybrid batches where the sanity bound fell back to standard FBF (both axes).
    pub hybrid_fallbacks: u64,
    /// The controller asked for, when it went off the path and this file was shaped with
    /// `fbs` instead.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fallback_from: Option<String>,
    /// Output lines that are input lines as the slicer wrote them (X/Y words of a hold
    /// aside): a firmware check tolerates there what the original has too.
    #[serde(skip)]
    pub verbatim: LineSet,
    /// Training from a recording, when `--recording` was given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub training: Option<crate::control::stream::PretrainSummary>,
    /// What the shaped file does with the firmware's own input shaper: `"off"` (switched
    /// off for the shaped motion, the profile's settings restored at the end), `"kept"`
    /// (left on), `"unknown"` (the profile does not say whether there is one: nothing
    /// written).
    pub firmware_shaper: &'static str,
    /// Lines of the input that configure the firmware's shaper, each followed by the
    /// lines that switch it off again.
    pub shaper_lines_reasserted: u64,
    /// Where the command's accuracy goes on its way to the printer (with a report).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error_by_cause: Option<ErrorByCause>,
}

/// The contour error while printing at each stage from the planned command to the printer,
/// and what each step adds (µm; a step's share is the root of the difference of the mean
/// squares, errors adding in quadrature).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct ErrorByCause {
    /// The controllers' command, holds and rests included, on the virtual printer against
    /// the reference it was given.
    pub command: crate::report::sim::CommandAccuracy,
    /// The shaped file executed exactly as written: each segment at its own feedrate, no
    /// acceleration ramps or junction limits (the segment tolerance, the byte budget's
    /// wider tolerance, rounding of coordinates and feedrates).
    pub as_written: crate::report::contour::ContourStats,
    /// The shaped file as the firmware runs it (its acceleration and corner rules, its
    /// host): the report's shaped run.
    pub firmware: crate::report::contour::ContourStats,
    /// RMS contour error the holds add to the command (µm): the error within
    /// `NEAR_HOLD_S` after them beyond the command's error elsewhere.
    pub holds_um: f64,
    /// What writing the command as segments adds (µm).
    pub segments_um: f64,
    /// What the firmware's planning of the segments adds (µm).
    pub firmware_um: f64,
}

impl ErrorByCause {
    /// From the three stages' contour errors.
    pub fn from_stages(
        command: crate::report::sim::CommandAccuracy,
        as_written: crate::report::contour::ContourStats,
        firmware: crate::report::contour::ContourStats,
    ) -> ErrorByCause {
        let extra = |a: f64, b: f64| (b * b - a * a).max(0.0).sqrt();
        let (near, far) = (command.contour_near_holds, command.contour_elsewhere);
        let n = (near.samples + far.samples).max(1) as f64;
        let holds = (near.samples as f64 / n * (near.rms_um.powi(2) - far.rms_um.powi(2))).max(0.0);
        ErrorByCause {
            holds_um: holds.sqrt(),
            segments_um: extra(command.contour.rms_um, as_written.rms_um),
            firmware_um: extra(as_written.rms_um, firmware.rms_um),
            command,
            as_written,
            firmware,
        }
    }
}

/// Errors of a shaping run.
#[derive(Debug, thiserror::Error)]
pub enum ShapeError {
    /// The input could not be planned.
    #[error(transparent)]
    Plan(#[from] PlanError),
    /// The controller could not be built.
    #[error(transparent)]
    Control(#[from] TrackError),
    /// The shaped command left the path by more than the allowed deviation (a controller
    /// that has gone unstable): nothing is written.
    #[error("line {line}: the shaped command is {deviation_mm:.2} mm off the path (limit {limit_mm} mm, --max-deviation)")]
    Diverged {
        /// 1-based input line.
        line: u64,
        /// mm.
        deviation_mm: f64,
        /// mm.
        limit_mm: f64,
    },
    /// The recording to train from is malformed.
    #[error(transparent)]
    Recording(#[from] crate::io::recording::RecordingError),
    /// Writing failed.
    #[error("{0}")]
    Io(#[from] std::io::Error),
}

/// A set of line numbers (a bit per line).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LineSet(Vec<u64>);

impl LineSet {
    /// Adds line `n`.
    pub fn insert(&mut self, n: u64) {
        let (w, b) = ((n / 64) as usize, n % 64);
        if self.0.len() <= w {
            self.0.resize(w + 1, 0);
        }
        self.0[w] |= 1 << b;
    }

    /// Whether line `n` is in the set.
    pub fn contains(&self, n: u64) -> bool {
        let (w, b) = ((n / 64) as usize, n % 64);
        self.0.get(w).is_some_and(|x| x & (1 << b) != 0)
    }
}

/// Where an emitted line's motion sits on the original timeline: output line `line_out`
/// runs the original's time span `[t_a_s, t_b_s]` (equal for a settling tail).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimeMapRecord {
    /// 1-based output line.
    pub line_out: u64,
    /// s.
    pub t_a_s: f64,
    /// s.
    pub t_b_s: f64,
}

impl TimeMapRecord {
    /// Binary form: three little-endian 8-byte values.
    pub fn write<W: Write>(&self, w: &mut W) -> std::io::Result<()> {
        w.write_all(&self.line_out.to_le_bytes())?;
        w.write_all(&self.t_a_s.to_le_bytes())?;
        w.write_all(&self.t_b_s.to_le_bytes())
    }

    /// Reads one record, `None` at the end.
    pub fn read<R: std::io::Read>(r: &mut R) -> std::io::Result<Option<TimeMapRecord>> {
        let mut b = [0u8; 24];
        match r.read_exact(&mut b) {
            Ok(()) => Ok(Some(TimeMapRecord {
                line_out: u64::from_le_bytes(b[0..8].try_into().unwrap()),
                t_a_s: f64::from_le_bytes(b[8..16].try_into().unwrap()),
                t_b_s: f64::from_le_bytes(b[16..24].try_into().unwrap()),
            })),
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => Ok(None),
            Err(e) => Err(e),
        }
    }
}

/// One sample of the x/y command as the controllers planned it, beside the reference they
/// were given (both on the x/y command's clock): what the report runs through the virtual
/// printer to tell the command's own accuracy from what emission adds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandRecord {
    /// Reference x, y (mm).
    pub reference: [f64; 2],
    /// Command x, y (mm).
    pub command: [f64; 2],
    /// The reference extrudes along the path here.
    pub printing: bool,
    /// A hold (the firmware's extruder-only or z-only move) or the rests around it.
    pub hold: bool,
}

impl CommandRecord {
    /// Binary form: four little-endian f64 and a flag byte.
    pub fn write<W: Write>(&self, w: &mut W) -> std::io::Result<()> {
        for v in self.reference.iter().chain(&self.command) {
            w.write_all(&v.to_le_bytes())?;
        }
        w.write_all(&[u8::from(self.printing) | (u8::from(self.hold) << 1)])
    }

    /// Reads one record, `None` at the end.
    pub fn read<R: std::io::Read>(r: &mut R) -> std::io::Result<Option<CommandRecord>> {
        let mut b = [0u8; 33];
        match r.read_exact(&mut b) {
            Ok(()) => {
                let f = |i: usize| f64::from_le_bytes(b[8 * i..8 * i + 8].try_into().unwrap());
                Ok(Some(CommandRecord {
                    reference: [f(0), f(1)],
                    command: [f(2), f(3)],
                    printing: b[32] & 1 != 0,
                    hold: b[32] & 2 != 0,
                }))
            }
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => Ok(None),
            Err(e) => Err(e),
        }
    }
}

/// The profile the shaped file is re-planned with: the x/y limits it sets in the
/// firmware (constant acceleration, as Marlin and Klipper run; jerk not limited).
pub fn firmware_profile(profile: &Profile) -> Profile {
    let lim = shaped_limits(profile);
    let mut p = profile.clone();
    for a in [&mut p.axes.x, &mut p.axes.y] {
        a.limits.velocity_mm_s = lim.velocity_mm_s;
        a.limits.acceleration_mm_s2 = lim.acceleration_mm_s2;
        a.limits.jerk_mm_s3 = 1e12;
    }
    // Firmware runs every axis at constant acceleration: the z and e jerk limits of the
    // motion profile would otherwise slow every speed change between short segments.
    p.axes.z.jerk_mm_s3 = 1e12;
    p.axes.e.jerk_mm_s3 = 1e12;
    if p.planner.square_corner_velocity_mm_s.is_some() || profile.firmware.flavor == Flavor::Klipper
    {
        p.planner.square_corner_velocity_mm_s = Some(lim.corner_velocity_mm_s);
    }
    if let Some(steps) = &mut p.planner.max_velocity_step_mm_s {
        steps[0] = lim.corner_velocity_mm_s;
        steps[1] = lim.corner_velocity_mm_s;
    }
    p
}

/// The x/y limits the shaped file sets.
pub fn shaped_limits(profile: &Profile) -> ShapedLimits {
    profile
        .firmware
        .shaped_limits(&profile.axes, &profile.planner)
}

/// The limit commands that make the firmware run shaped segments as timed.
pub fn limit_lines(profile: &Profile) -> Vec<String> {
    let l = shaped_limits(profile);
    let (v, a, c) = (
        fmt(l.velocity_mm_s, 3),
        fmt(l.acceleration_mm_s2, 3),
        fmt(l.corner_velocity_mm_s, 3),
    );
    match profile.firmware.flavor {
        Flavor::Klipper => vec![format!(
            "SET_VELOCITY_LIMIT VELOCITY={v} ACCEL={a} SQUARE_CORNER_VELOCITY={c} MINIMUM_CRUISE_RATIO=0"
        )],
        Flavor::Marlin => vec![
            format!("M201 X{a} Y{a}"),
            format!("M203 X{v} Y{v}"),
            format!("M204 P{a} T{a}"),
            format!("M205 X{c} Y{c}"),
        ],
        Flavor::RepRap => vec![
            format!("M201 X{a} Y{a}"),
            format!("M203 X{} Y{}", fmt(l.velocity_mm_s * 60.0, 3), fmt(l.velocity_mm_s * 60.0, 3)),
            format!("M204 P{a} T{a}"),
            format!("M566 X{} Y{}", fmt(l.corner_velocity_mm_s * 60.0, 3), fmt(l.corner_velocity_mm_s * 60.0, 3)),
        ],
    }
}

/// Whether a line is a `G0`/`G1` that only sets the feedrate (no axis word, no comment).
fn is_feed_only(bytes: &[u8]) -> bool {
    let mut st = Statement::default();
    lex_line(bytes, &mut st).is_ok()
        && matches!(st.code(), Some((b'G', 0 | 1, None)))
        && st.comment.is_none()
        && st.words.len() == 1
        && st.has(b'F')
}

/// Whether a line has no command (a comment, a blank line).
fn is_note(bytes: &[u8]) -> bool {
    let mut st = Statement::default();
    lex_line(bytes, &mut st).is_ok()
        && st.command.is_none()
        && st.words.is_empty()
        && st.params.is_empty()
        && st.line_number.is_none()
}

/// Whether a stop makes the firmware flush its look-ahead (in Klipper's batch runs: heater
/// waits do not wait, unknown macros and tool changes queue nothing).
fn flushes_firmware(reason: StopReason) -> bool {
    matches!(
        reason,
        StopReason::Dwell
            | StopReason::WaitForMoves
            | StopReason::Homing
            | StopReason::Pause
            | StopReason::FirmwareStall
    )
}

/// The limit commands that restore, after the file's own limit command `bytes`, the
/// limits the shaped segments need — only the ones that command changed.
fn reassert_lines(l: &ShapedLimits, flavor: Flavor, bytes: &[u8]) -> Vec<String> {
    let mut st = Statement::default();
    if lex_line(bytes, &mut st).is_err() {
        return Vec::new();
    }
    let (v, a, c) = (
        fmt(l.velocity_mm_s, 3),
        fmt(l.acceleration_mm_s2, 3),
        fmt(l.corner_velocity_mm_s, 3),
    );
    let xy = |st: &Statement| st.has(b'X') || st.has(b'Y');
    let per_min = |x: f64| fmt(x * 60.0, 3);
    match (flavor, st.code()) {
        (Flavor::Klipper, Some((b'M', 204, None))) => {
            vec![format!("SET_VELOCITY_LIMIT ACCEL={a}")]
        }
        (Flavor::Klipper, Some(_)) => Vec::new(),
        (Flavor::Klipper, None) => {
            let has = |name: &str| {
                st.params
                    .iter()
                    .any(|p| p.name.of(bytes).eq_ignore_ascii_case(name.as_bytes()))
            };
            let mut parts = Vec::new();
            if has("VELOCITY") {
                parts.push(format!("VELOCITY={v}"));
            }
            if has("ACCEL") {
                parts.push(format!("ACCEL={a}"));
            }
            if has("SQUARE_CORNER_VELOCITY") {
                parts.push(format!("SQUARE_CORNER_VELOCITY={c}"));
            }
            if has("MINIMUM_CRUISE_RATIO") || has("ACCEL_TO_DECEL") {
                parts.push("MINIMUM_CRUISE_RATIO=0".into());
            }
            if parts.is_empty() {
                Vec::new()
            } else {
                vec![format!("SET_VELOCITY_LIMIT {}", parts.join(" "))]
            }
        }
        (_, Some((b'M', 201, None))) if xy(&st) => vec![format!("M201 X{a} Y{a}")],
        (Flavor::RepRap, Some((b'M', 203, None))) if xy(&st) => {
            vec![format!(
                "M203 X{} Y{}",
                per_min(l.velocity_mm_s),
                per_min(l.velocity_mm_s)
            )]
        }
        (_, Some((b'M', 203, None))) if xy(&st) => vec![format!("M203 X{v} Y{v}")],
        (_, Some((b'M', 204, None))) if st.has(b'S') || st.has(b'P') || st.has(b'T') => {
            vec![format!("M204 P{a} T{a}")]
        }
        (Flavor::Marlin, Some((b'M', 205, None))) if xy(&st) => vec![format!("M205 X{c} Y{c}")],
        (Flavor::RepRap, Some((b'M', 566, None))) if xy(&st) => vec![format!(
            "M566 X{} Y{}",
            per_min(l.corner_velocity_mm_s),
            per_min(l.corner_velocity_mm_s)
        )],
        _ => Vec::new(),
    }
}

/// Whether a lexed line sets motion limits.
fn is_limit_command(bytes: &[u8], st: &Statement) -> bool {
    match st.code() {
        Some((b'M', 201 | 203 | 204 | 205 | 566, None)) => true,
        None => st
            .extended_name(bytes)
            .is_some_and(|n| n.eq_ignore_ascii_case("SET_VELOCITY_LIMIT")),
        _ => false,
    }
}

enum LineKind {
    /// Written as read.
    Text {
        limit: bool,
        /// Configures the firmware's input shaper.
        shaper: bool,
        has_f: bool,
        homing: bool,
        /// The firmware flushes its look-ahead here (a dwell, a wait for the moves, homing).
        flush: bool,
    },
    /// Produced `n` moves.
    Motion { n: usize, has_f: bool },
    /// A settling tail of chunk `chunk` (not an input line).
    Tail { chunk: u64 },
}

struct PendingLine {
    bytes: Vec<u8>,
    ending: LineEnding,
    kind: LineKind,
    frame_before: CoordFrame,
    frame_after: CoordFrame,
    pos_after: [f64; 4],
}

struct MoveEntry {
    pm: PlannedMove,
    chunk: u64,
    /// The x/y command's clock minus the original's at this move (s): the rests given
    /// before holds so far.
    shift_s: f64,
    /// A move without x/y motion (retraction, unretraction, prime, z move): written as the
    /// slicer wrote it while the x/y command stands still (a hold).
    hold: bool,
    /// For a hold: the rest on the x/y clock before it, where the command settles (s).
    rest_s: f64,
    /// For a hold: the rest on the x/y clock after it, where the command may start ahead
    /// of the path (s).
    lead_s: f64,
    /// For a hold that stands for no original time (a travel's z change taken out of it):
    /// its duration on the x/y clock (s); on the original clock it is an instant.
    extra_s: f64,
    /// A travel's z change taken out of it ([`LiftRule`]).
    lift: Option<Box<Lift>>,
}

/// The z-only hold taken out of a travel, and whether it comes before the x/y motion
/// (climbing) or after it (descending).
struct Lift {
    hold: MoveEntry,
    before: bool,
}

impl MoveEntry {
    /// The time on the x/y command's clock at which this move is complete (with the z move
    /// taken out of it, when that comes after).
    fn xy_end_s(&self) -> f64 {
        let own =
            self.pm.t_start_s + self.pm.curve.duration_s + self.shift_s + self.rest_s + self.lead_s;
        match &self.lift {
            Some(l) if !l.before => own.max(l.hold.xy_end_s()),
            _ => own,
        }
    }
}

/// When a travel's z change is taken out of its x/y motion. Firmware caps a move's
/// acceleration at its z limit scaled by the move's length over its z distance (Klipper's
/// `max_z_accel · move_d / |z_d|`, Marlin's per-axis limits); a layer-change travel that
/// climbs 0.2 mm over 5 mm is capped at 25× the z acceleration, far below what the shaped
/// segments need — the firmware would smooth the controllers' command away and the head
/// rings where the print resumes. Such a travel is split: a z-only move (at the z limits,
/// a hold of the x/y command) before it when it climbs, after it when it descends, as a
/// slicer's "lift first, lower last" z hop does. Arcs and moves that extrude keep their z.
#[derive(Debug, Clone, Copy)]
struct LiftRule {
    z_velocity_mm_s: f64,
    z_accel_mm_s2: f64,
    z_jerk_mm_s3: f64,
    /// The acceleration the shaped file sets for x/y (mm/s²).
    shaped_accel_mm_s2: f64,
}

/// Share of the print time the z moves taken out of travels may add (0.5 %), and how
/// much may be saved up (s).
const LIFT_SHARE: f64 = 0.005;
const LIFT_TOKENS_MAX_S: f64 = 1.0;

impl LiftRule {
    fn new(model: &Profile, law: Law) -> LiftRule {
        let z = &model.axes.z;
        LiftRule {
            z_velocity_mm_s: z.velocity_mm_s,
            z_accel_mm_s2: z.acceleration_mm_s2,
            // Firmware runs a z move at constant acceleration.
            z_jerk_mm_s3: if law == Law::SCurve {
                z.jerk_mm_s3
            } else {
                1e12
            },
            shaped_accel_mm_s2: shaped_limits(model).acceleration_mm_s2,
        }
    }

    /// Whether `mv` is a travel whose z change caps the firmware's acceleration below the
    /// one set for the shaped segments.
    fn splits(&self, mv: &crate::plan::Move) -> bool {
        let d = mv.delta();
        let xy = d[0].hypot(d[1]);
        mv.kind == MoveKind::Travel
            && !mv.arc
            && d[3] == 0.0
            && xy > 0.0
            && d[2] != 0.0
            && self.z_accel_mm_s2 * mv.length_mm / d[2].abs() < self.shaped_accel_mm_s2
    }

    /// The z-only move of travel `mv`, from rest to rest at the z limits, starting at
    /// `t_s` on the original clock, where x/y stand (at the travel's start when it climbs,
    /// its end when it descends).
    fn z_move(&self, mv: &crate::plan::Move, t_s: f64) -> PlannedMove {
        let climbs = mv.end[2] > mv.start[2];
        let at = if climbs { mv.start } else { mv.end };
        let dz = (mv.end[2] - mv.start[2]).abs();
        let v = self.z_velocity_mm_s.min(mv.feed_mm_s.max(1e-6));
        let mut z = *mv;
        z.start = [at[0], at[1], mv.start[2], at[3]];
        z.end = [at[0], at[1], mv.end[2], at[3]];
        z.length_mm = dz;
        z.max_velocity_mm_s = v;
        z.max_accel_mm_s2 = self.z_accel_mm_s2;
        z.max_jerk_mm_s3 = self.z_jerk_mm_s3;
        PlannedMove {
            curve: crate::plan::scurve::SCurve::plan(
                dz,
                0.0,
                0.0,
                v,
                self.z_accel_mm_s2,
                self.z_jerk_mm_s3,
            ),
            mv: z,
            t_start_s: t_s,
        }
    }
}

/// Whether a planned move is a hold of the x/y command: no x/y motion, but extrusion or z
/// (a retraction, unretraction or prime, a layer change or z hop). Firmware runs such a
/// move with x/y standing still, at the extruder's or z's own limits; merged with x/y
/// motion it would become a move with a huge extrusion ratio (refused by Klipper), be
/// stretched, or change its timing. The controllers plan the x/y command to stand still
/// over it ([`StreamShaper::hold`]).
fn is_hold(mv: &crate::plan::Move) -> bool {
    let d = mv.delta();
    d[0] == 0.0 && d[1] == 0.0 && (d[2] != 0.0 || d[3] != 0.0)
}

/// Commands of one chunk.
struct Chunk {
    id: u64,
    /// Global sample index of `cmds[0]`.
    start: u64,
    cmds: VecDeque<[f64; 2]>,
    finished: bool,
    /// The command beyond the chunk's last sample (the tail's first, or the rest value).
    after: [f64; 2],
    tail: Vec<[f64; 2]>,
    /// Time of the chunk's end (s) and global index one past its last sample.
    t_end_s: f64,
    end_index: u64,
    /// z and e at the chunk end, for the tail.
    ze_end: [f64; 2],
    /// The x/y clock minus the original's at the chunk's end (s).
    shift_s: f64,
}

#[derive(Default)]
struct Items(Vec<PlanItem>);
impl ItemSink for Items {
    fn item(&mut self, item: &PlanItem) -> Result<(), PlanError> {
        self.0.push(item.clone());
        Ok(())
    }
}

#[derive(Default)]
struct Samples(Vec<Sample>);
impl SampleSink for Samples {
    fn sample(&mut self, s: &Sample) -> Result<(), PlanError> {
        self.0.push(*s);
        Ok(())
    }
}

struct Engine<'w, W: Write, M: Write> {
    ts: f64,
    tolerance_mm: f64,
    max_deviation_mm: f64,
    pending: VecDeque<PendingLine>,
    moves: VecDeque<MoveEntry>,
    chunks: VecDeque<Chunk>,
    chunk_id: u64,
    sample_index: u64,
    sampler: Sampler<Samples>,
    shaper: StreamShaper,
    writer: SegmentWriter,
    out: &'w mut W,
    map: &'w mut M,
    shaped_clock_s: f64,
    header_written: bool,
    header: Vec<String>,
    limits: Vec<String>,
    /// The lines that switch the firmware's shaper off (empty: leave it as it is).
    shaper_off: Vec<String>,
    /// The ending of the last input line written as read.
    last_ending: Option<LineEnding>,
    shaped: ShapedLimits,
    flavor: Flavor,
    last_ze: [f64; 2],
    /// x/y where the motion so far ends (the last move's exact end).
    rest_xy: [f64; 2],
    /// The x/y command's clock minus the original's (s): rests given before holds so far.
    shift_s: f64,
    /// x/y clock time since which the path has stood still (s).
    still_since_s: f64,
    settle_s: f64,
    /// Rest time the holds may still take (s), and the original time it was counted at.
    rest_tokens_s: f64,
    rest_clock_s: f64,
    /// When a travel's z change is taken out of it; the print time it may still add (s),
    /// and the original time that was counted at.
    lift_rule: LiftRule,
    lift_tokens_s: f64,
    lift_clock_s: f64,
    /// Points of consecutive motion lines not yet written, from `run_t0` (s), in the frame
    /// `run_frame` (the frame after the run: `run_frame_after`).
    run: Vec<Point>,
    run_t0: f64,
    run_frame: CoordFrame,
    run_frame_after: CoordFrame,
    stats: ShapeStats,
    cmd_buf: Vec<[f64; 2]>,
    spans: Vec<(u64, f64, f64)>,
    /// Lines without a command met inside the pending run, written between its segments.
    run_notes: Vec<emit::Note>,
    /// Where the planned command goes, with its reference ([`CommandRecord`]), if asked.
    trace: Option<&'w mut dyn Write>,
    /// Reference samples pushed whose command has not come yet: x, y, printing, hold.
    trace_refs: VecDeque<([f64; 2], bool, bool)>,
    /// Extruder position of the last sample pushed.
    last_e: f64,
}

/// Shapes `input` into `out`; writes the time map of every emitted motion line to `map`.
pub fn shape_reader<R: BufRead, W: Write, M: Write>(
    input: R,
    model: &Profile,
    plant: &Profile,
    opts: &ShapeOptions,
    out: &mut W,
    map: &mut M,
    progress: impl FnMut(u64),
) -> Result<ShapeStats, ShapeError> {
    shape_reader_with(input, model, plant, opts, out, map, progress, |_| Ok(None))
}

/// [`shape_reader`] with a step that prepares the controllers first (training from a
/// recording: [`StreamShaper::pretrain`]).
#[allow(clippy::too_many_arguments)]
pub fn shape_reader_with<R: BufRead, W: Write, M: Write>(
    input: R,
    model: &Profile,
    plant: &Profile,
    opts: &ShapeOptions,
    out: &mut W,
    map: &mut M,
    progress: impl FnMut(u64),
    prepare: impl FnOnce(
        &mut StreamShaper,
    ) -> Result<Option<crate::control::stream::PretrainSummary>, ShapeError>,
) -> Result<ShapeStats, ShapeError> {
    shape_reader_traced(input, model, plant, opts, out, map, None, progress, prepare)
}

/// [`shape_reader_with`] that also writes every planned command sample with its reference
/// to `trace` ([`CommandRecord`], in order).
#[allow(clippy::too_many_arguments)]
pub fn shape_reader_traced<'w, R: BufRead, W: Write, M: Write>(
    input: R,
    model: &Profile,
    plant: &Profile,
    opts: &ShapeOptions,
    out: &'w mut W,
    map: &'w mut M,
    trace: Option<&'w mut dyn Write>,
    mut progress: impl FnMut(u64),
    prepare: impl FnOnce(
        &mut StreamShaper,
    ) -> Result<Option<crate::control::stream::PretrainSummary>, ShapeError>,
) -> Result<ShapeStats, ShapeError> {
    let ts = model.sample_time_s;
    let mut interp = Interpreter::new(model);
    let start = interp.machine_position();
    let settle = (opts.tolerance_mm * 0.1).max(1e-6);
    let kept = crate::control::shaper::InputShaper::configured(model).map_err(TrackError::from)?;
    let mut shaper = match (opts.firmware_shaper, kept) {
        // Left on, the firmware shapes the command again: the controllers design through
        // its shaper (time-centred, as the report simulates it) and the printer in the
        // loop runs it.
        (FirmwareShaperMode::Keep, Some(f)) => StreamShaper::through_firmware_shaper(
            opts.controllers,
            model,
            plant,
            opts.sim,
            settle,
            &f,
            true,
        )?,
        _ => StreamShaper::new(opts.controllers, model, plant, opts.sim, settle)?,
    };
    let training = prepare(&mut shaper)?;
    let mut header = vec![format!(
        "; shaped by hfbf-gcode {}: controller={} tolerance_mm={} profile={} sample_time_s={}",
        env!("CARGO_PKG_VERSION"),
        opts.controllers[0].name(),
        fmt(opts.tolerance_mm, 6),
        model.name,
        fmt(ts, 6)
    )];
    header.push("; hfbf-gcode: x/y motion below is the shaped command; firmware limits set so it runs as timed".into());
    if opts.firmware_shaper == FirmwareShaperMode::Off && !shaper_off_lines(model).is_empty() {
        header.push("; hfbf-gcode: the firmware's input shaper is off for the shaped motion (it is the shaping) and restored at the end".into());
    }
    let mut e = Engine {
        ts,
        tolerance_mm: opts.tolerance_mm,
        max_deviation_mm: opts.max_deviation_mm,
        pending: VecDeque::new(),
        moves: VecDeque::new(),
        chunks: VecDeque::new(),
        chunk_id: 0,
        sample_index: 0,
        sampler: Sampler::new(ts, start, Samples::default()),
        shaper,
        writer: SegmentWriter::new(start, opts.tolerance_mm, shaped_limits(model).velocity_mm_s)
            .with_budget({
                let b = emit::ByteBudget::new(
                    model.firmware.max_bytes_per_s,
                    model.firmware.burst_bytes,
                );
                // Klipper's host waits for a second of motion after every flush, and must
                // then commit 1.5 s in one read (its batch-mode timing): the stream starts
                // sparse there.
                if model.firmware.flavor == Flavor::Klipper {
                    b.with_sparse_starts()
                } else {
                    b
                }
            })
            .with_accel(shaped_limits(model).acceleration_mm_s2)
            .with_extrude_only_velocity(model.extruder.max_extrude_only_velocity_mm_s)
            .with_z_velocity(model.axes.z.velocity_mm_s)
            .with_range(std::array::from_fn(|i| {
                let l = model.axes.limits()[i];
                (l.position_min_mm, l.position_max_mm)
            })),
        out,
        map,
        shaped_clock_s: 0.0,
        header_written: false,
        header,
        limits: limit_lines(model),
        last_ending: None,
        shaper_off: match opts.firmware_shaper {
            FirmwareShaperMode::Off => shaper_off_lines(model),
            FirmwareShaperMode::Keep => Vec::new(),
        },
        shaped: shaped_limits(model),
        flavor: model.firmware.flavor,
        last_ze: [start[2], start[3]],
        rest_xy: [start[0], start[1]],
        shift_s: 0.0,
        still_since_s: 0.0,
        settle_s: opts.settle_s.max(0.0),
        rest_tokens_s: REST_TOKENS_MAX * opts.settle_s.max(0.0),
        rest_clock_s: 0.0,
        lift_rule: LiftRule::new(model, Law::of_profile(model)),
        lift_tokens_s: LIFT_TOKENS_MAX_S,
        lift_clock_s: 0.0,
        run: Vec::new(),
        run_t0: 0.0,
        run_frame: interp.frame(),
        run_frame_after: interp.frame(),
        stats: ShapeStats {
            max_segments_per_s: model.firmware.max_segments_per_s,
            training,
            firmware_shaper: match (opts.firmware_shaper, &model.firmware.input_shaper) {
                (_, None) => "unknown",
                (FirmwareShaperMode::Off, Some(_)) => "off",
                (FirmwareShaperMode::Keep, Some(_)) => "kept",
            },
            ..ShapeStats::default()
        },
        cmd_buf: Vec::new(),
        spans: Vec::new(),
        run_notes: Vec::new(),
        trace,
        trace_refs: VecDeque::new(),
        last_e: start[3],
    };
    // The reference: the profile's motion law (the firmware's own, where it says so).
    let law = Law::of_profile(model);
    if law != Law::SCurve {
        interp.firmware_arcs(model.firmware.arc_resolution_mm);
    }
    let mut la = Planner::new(law, model, Items::default());
    let mut reader = LineReader::new(input);
    let mut st = Statement::default();
    let mut n_lines = 0;
    while let Some((line_no, bytes, ending)) = reader.next_line()? {
        n_lines = line_no;
        lex_line(bytes, &mut st).map_err(|err| crate::plan::syntax_error(line_no, bytes, &err))?;
        let frame_before = interp.frame();
        let (mut moves, mut homing, mut flush) = (0usize, 0usize, false);
        interp.interpret(line_no, bytes, &st, &mut |b| {
            match &b {
                Block::Move(m) if m.kind == MoveKind::Homing => homing += 1,
                Block::Move(_) => moves += 1,
                Block::Dwell { .. } => flush = true,
                Block::Stop { reason, .. } => flush |= flushes_firmware(*reason),
                Block::Limits(_) => {}
            }
            la.push(b)
        })?;
        let has_f = st.has(b'F');
        let kind = if moves > 0 && homing == 0 {
            LineKind::Motion { n: moves, has_f }
        } else {
            LineKind::Text {
                limit: is_limit_command(bytes, &st),
                shaper: is_shaper_command(bytes, &st),
                has_f,
                homing: homing > 0,
                flush,
            }
        };
        e.pending.push_back(PendingLine {
            bytes: bytes.to_vec(),
            ending,
            kind,
            frame_before,
            frame_after: interp.frame(),
            pos_after: interp.machine_position(),
        });
        let items = std::mem::take(&mut la.sink_mut().0);
        e.items(items)?;
        e.emit_ready()?;
        if line_no % 4096 == 0 {
            progress(reader.bytes_read());
        }
    }
    interp.finish(&mut |b| la.push(b))?;
    la.stop(n_lines, StopReason::EndOfFile)?;
    let items = std::mem::take(&mut la.sink_mut().0);
    e.items(items)?;
    e.emit_ready()?;
    e.flush_run()?;
    debug_assert!(e.pending.is_empty(), "every line written");
    if e.header_written && !e.shaper_off.is_empty() {
        // After the shaped motion, the firmware's shaper as the printer is configured (on
        // a line of its own: the input's last line may have had no newline).
        if e.last_ending == Some(LineEnding::None) {
            writeln!(e.out)?;
        }
        for l in shaper_restore_lines(model) {
            writeln!(e.out, "{l}")?;
            e.writer.lines_out += 1;
        }
    }
    progress(reader.bytes_read());
    e.stats.lines_in = n_lines;
    e.stats.lines_out = e.writer.lines_out;
    e.stats.segments = e.writer.segments;
    e.stats.clamped_segments = e.writer.clamped;
    e.stats.max_tolerance_used_mm = e.writer.max_tolerance_used_mm;
    e.stats.budget_stretched_segments = e.writer.budget_stretched;
    e.stats.still_dropped_s = e.writer.still_dropped_s;
    e.stats.range_limited = e.shaper.range_limits();
    e.stats.hybrid_fallbacks = e.shaper.hybrid_fallbacks();
    e.stats.peak_segments_per_s = e.writer.rate.peak_per_s;
    e.stats.segment_time_s = e.shaped_clock_s;
    e.stats.mean_segments_per_s = if e.shaped_clock_s > 0.0 {
        e.writer.segments as f64 / e.shaped_clock_s
    } else {
        0.0
    };
    e.stats.original_duration_s = la.clock_s();
    e.out.flush()?;
    Ok(e.stats)
}

impl<W: Write, M: Write> Engine<'_, W, M> {
    /// Takes planned items: samples them into the shaper, ends chunks at sync points.
    /// Takes released plan items (of this line or earlier ones: the planner releases a move
    /// once it is final). Homing moves are run by the firmware itself: not shaped, only the
    /// clock and the position move on.
    fn items(&mut self, items: Vec<PlanItem>) -> Result<(), ShapeError> {
        for item in items {
            let xy_item = self.on_xy_clock(&item);
            match &item {
                PlanItem::Move(pm) if pm.mv.kind == MoveKind::Homing => {
                    // The firmware homes by itself (between two sync points): the motion is
                    // not shaped, only the clock and the position move on.
                    self.sampler.item(&xy_item)?;
                    let n = self.sampler_samples().len();
                    self.sample_index += n as u64;
                    self.last_ze = [pm.mv.end[2], pm.mv.end[3]];
                    self.rest_xy = [pm.mv.end[0], pm.mv.end[1]];
                    self.still_since_s = pm.t_start_s + pm.curve.duration_s + self.shift_s;
                }
                PlanItem::Move(pm) if is_hold(&pm.mv) => {
                    let entry = self.plan_hold(pm.clone(), 0.0)?;
                    self.moves.push_back(entry);
                }
                PlanItem::Move(pm) if self.lift_rule.splits(&pm.mv) => {
                    self.plan_lifted_travel(pm)?;
                }
                PlanItem::Move(pm) => self.plan_move(pm.clone())?,
                PlanItem::Dwell { t_s, .. } => {
                    self.end_chunk(*t_s + self.shift_s);
                    self.sample(&xy_item)?;
                }
                PlanItem::Stop { t_s, .. } => {
                    self.sample(&xy_item)?;
                    self.end_chunk(*t_s + self.shift_s);
                }
            }
        }
        Ok(())
    }

    /// A hold: x/y stand still while the firmware runs `pm`. Where the path has only just
    /// stopped, the command first gets a rest to settle in (extra time, within its share of
    /// the print); then it stands still from the sample at or before the hold's start to
    /// the one at or after its end (first-order hold between samples). The samples before
    /// are pushed, their batches not yet solved: the controllers plan the stop and the
    /// start around it. `extra_s` is the hold's duration when it stands for no original
    /// time (a travel's z change taken out of it, [`LiftRule`]): the x/y clock moves on by
    /// it too.
    fn plan_hold(&mut self, pm: PlannedMove, extra_s: f64) -> Result<MoveEntry, ShapeError> {
        let xy_item = self.on_xy_clock(&PlanItem::Move(pm.clone()));
        let (t0, d) = (pm.t_start_s, pm.curve.duration_s);
        self.rest_tokens_s = (self.rest_tokens_s + (t0 - self.rest_clock_s).max(0.0) * REST_SHARE)
            .min(REST_TOKENS_MAX * self.settle_s);
        self.rest_clock_s = t0;
        let still_s = (t0 + self.shift_s - self.still_since_s).max(0.0);
        let rest_s = (self.settle_s - still_s)
            .max(0.0)
            .min(self.rest_tokens_s.max(0.0));
        self.rest_tokens_s -= rest_s;
        // After it, the command may start ahead of the path (the inverse of the axis leads
        // a start from rest); where it does not move, no time is written.
        let lead_s = self.settle_s;
        let x0 = (t0 + self.shift_s + rest_s) / self.ts;
        let x1 = x0 + d / self.ts;
        let (f0, f1) = (x0.floor().max(0.0) as i64, x1.ceil() as i64);
        self.shaper
            .hold(f0 - self.sample_index as i64, (f1 - f0 + 1) as usize);
        self.stats.holds += 1;
        self.stats.hold_time_s += d;
        self.sample(&xy_item)?;
        let entry = MoveEntry {
            pm: pm.clone(),
            chunk: self.chunk_id,
            shift_s: self.shift_s,
            hold: true,
            rest_s,
            lead_s,
            extra_s,
            lift: None,
        };
        // The rests come around the hold on the x/y clock; what follows moves up.
        self.shift_s += rest_s + lead_s + extra_s;
        self.last_ze = [pm.mv.end[2], pm.mv.end[3]];
        Ok(entry)
    }

    /// A travel whose z change would cap the firmware's acceleration of its shaped
    /// segments ([`LiftRule`]): the z change becomes a z-only hold of its own, before the
    /// x/y motion when it climbs and after it when it descends (lift first, lower last),
    /// if the print-time share for it allows; otherwise the travel is shaped as it is.
    fn plan_lifted_travel(&mut self, pm: &PlannedMove) -> Result<(), ShapeError> {
        let climbs = pm.mv.end[2] > pm.mv.start[2];
        let t_at = if climbs {
            pm.t_start_s
        } else {
            pm.t_start_s + pm.curve.duration_s
        };
        let lift = self.lift_rule.z_move(&pm.mv, t_at);
        let d = lift.curve.duration_s;
        self.lift_tokens_s = (self.lift_tokens_s
            + (t_at - self.lift_clock_s).max(0.0) * LIFT_SHARE)
            .min(LIFT_TOKENS_MAX_S);
        self.lift_clock_s = t_at;
        if d > self.lift_tokens_s {
            self.stats.lifts_not_split += 1;
            return self.plan_move(pm.clone());
        }
        self.lift_tokens_s -= d;
        self.stats.lifts += 1;
        self.stats.lift_time_s += d;
        let mut xy = pm.clone();
        let (entry, hold) = if climbs {
            xy.mv.start[2] = pm.mv.end[2];
            let hold = self.plan_hold(lift, d)?;
            (self.move_entry(xy)?, hold)
        } else {
            // The x/y part first, then the lift.
            xy.mv.end[2] = pm.mv.start[2];
            let entry = self.move_entry(xy)?;
            (entry, self.plan_hold(lift, d)?)
        };
        self.moves.push_back(MoveEntry {
            lift: Some(Box::new(Lift {
                hold,
                before: climbs,
            })),
            ..entry
        });
        Ok(())
    }

    /// A move with x/y motion.
    fn plan_move(&mut self, pm: PlannedMove) -> Result<(), ShapeError> {
        let entry = self.move_entry(pm)?;
        self.moves.push_back(entry);
        Ok(())
    }

    fn move_entry(&mut self, pm: PlannedMove) -> Result<MoveEntry, ShapeError> {
        let xy_item = self.on_xy_clock(&PlanItem::Move(pm.clone()));
        self.sample(&xy_item)?;
        self.last_ze = [pm.mv.end[2], pm.mv.end[3]];
        self.rest_xy = [pm.mv.end[0], pm.mv.end[1]];
        let d = pm.mv.delta();
        if d[0] != 0.0 || d[1] != 0.0 {
            self.still_since_s = pm.t_start_s + pm.curve.duration_s + self.shift_s;
        }
        Ok(MoveEntry {
            chunk: self.chunk_id,
            shift_s: self.shift_s,
            hold: false,
            rest_s: 0.0,
            lead_s: 0.0,
            extra_s: 0.0,
            lift: None,
            pm,
        })
    }

    /// The item on the x/y command's clock (the rests before holds put in).
    fn on_xy_clock(&self, item: &PlanItem) -> PlanItem {
        let h = self.shift_s;
        match item {
            PlanItem::Move(pm) => {
                let mut pm = pm.clone();
                pm.t_start_s += h;
                PlanItem::Move(pm)
            }
            PlanItem::Dwell {
                t_s,
                duration_s,
                line,
            } => PlanItem::Dwell {
                t_s: t_s + h,
                duration_s: *duration_s,
                line: *line,
            },
            PlanItem::Stop { t_s, line, reason } => PlanItem::Stop {
                t_s: t_s + h,
                line: *line,
                reason: *reason,
            },
        }
    }

    fn current_chunk(&mut self) -> &mut Chunk {
        if self.chunks.back().is_none_or(|c| c.id != self.chunk_id) {
            self.chunks.push_back(Chunk {
                id: self.chunk_id,
                start: self.sample_index,
                cmds: VecDeque::new(),
                finished: false,
                after: [0.0; 2],
                tail: Vec::new(),
                t_end_s: 0.0,
                end_index: 0,
                ze_end: [0.0; 2],
                shift_s: 0.0,
            });
        }
        self.chunks.back_mut().unwrap()
    }

    fn sample(&mut self, item: &PlanItem) -> Result<(), ShapeError> {
        self.sampler.item(item)?;
        let samples = self.sampler_samples();
        if !samples.is_empty() {
            // The chunk starts at its first sample (commands arrive later, by the preview).
            self.current_chunk();
        }
        let hold = matches!(item, PlanItem::Move(pm) if is_hold(&pm.mv));
        let mut cmds = std::mem::take(&mut self.cmd_buf);
        for s in &samples {
            if self.trace.is_some() {
                // Printing as the report's runs count it: filament going out, an
                // unretraction at rest included (the nozzle's place then is the blob's).
                let printing = s.pos[3] > self.last_e + 1e-9;
                self.trace_refs
                    .push_back(([s.pos[0], s.pos[1]], printing, hold));
            }
            self.last_e = s.pos[3];
            self.shaper.push([s.pos[0], s.pos[1]], &mut cmds);
        }
        self.sample_index += samples.len() as u64;
        self.trace_commands(&cmds, false)?;
        if !samples.is_empty() || !cmds.is_empty() {
            let c = self.current_chunk();
            c.cmds.extend(cmds.drain(..));
        }
        self.cmd_buf = cmds;
        Ok(())
    }

    /// Writes commands with the reference samples they answer to the trace (a tail's, past
    /// the chunk's last sample, with the chunk's rest).
    fn trace_commands(&mut self, cmds: &[[f64; 2]], tail: bool) -> Result<(), ShapeError> {
        let Some(w) = self.trace.as_mut() else {
            return Ok(());
        };
        for u in cmds {
            let (reference, printing, hold) = if tail {
                (self.rest_xy, false, false)
            } else {
                self.trace_refs
                    .pop_front()
                    .unwrap_or((self.rest_xy, false, false))
            };
            CommandRecord {
                reference,
                command: *u,
                printing,
                hold,
            }
            .write(w)?;
        }
        Ok(())
    }

    /// What the sampler collected since the last call.
    fn sampler_samples(&mut self) -> Vec<Sample> {
        std::mem::take(&mut self.sampler.sink_mut().0)
    }

    fn end_chunk(&mut self, t_s: f64) {
        let mut cmds = Vec::new();
        let mut tail = Vec::new();
        self.shaper
            .finish_chunk_at(self.rest_xy, &mut cmds, &mut tail);
        // (A trace error shows again when the trace is flushed.)
        let _ = self.trace_commands(&cmds, false);
        let _ = self.trace_commands(&tail, true);
        let end_index = self.sample_index;
        let ze = self.last_ze;
        let shift_s = self.shift_s;
        let id = self.chunk_id;
        let has = self.chunks.back().is_some_and(|c| c.id == id);
        if !has && cmds.is_empty() {
            return; // nothing moved in this chunk
        }
        let c = self.current_chunk();
        c.cmds.extend(cmds);
        c.finished = true;
        c.after = tail
            .first()
            .copied()
            .or_else(|| c.cmds.back().copied())
            .unwrap_or([0.0; 2]);
        c.t_end_s = t_s;
        c.end_index = end_index;
        c.ze_end = ze;
        c.shift_s = shift_s;
        let has_tail = !tail.is_empty();
        c.tail = tail;
        self.stats.chunks += 1;
        if has_tail {
            // The tail runs right after the chunk's last move: before every line after it.
            let at = self
                .pending
                .iter()
                .rposition(|p| matches!(p.kind, LineKind::Motion { .. }))
                .map_or(0, |i| i + 1);
            // A line whose moves are all written already is no longer pending: the tail
            // then goes first.
            let last = &self.pending.get(at.saturating_sub(1));
            let frame = last.map_or(self.pending.front().map(|p| p.frame_before), |p| {
                Some(p.frame_after)
            });
            let frame = frame.unwrap_or(CoordFrame {
                offset_mm: [0.0; 4],
                inches: false,
                absolute_xyz: true,
                absolute_e: true,
                feed_mm_s: 0.0,
                feed_multiplier: 1.0,
            });
            self.pending.insert(
                at,
                PendingLine {
                    bytes: Vec::new(),
                    ending: LineEnding::Lf,
                    kind: LineKind::Tail { chunk: id },
                    frame_before: frame,
                    frame_after: frame,
                    pos_after: [0.0; 4],
                },
            );
        }
        self.chunk_id += 1;
    }

    /// The command at global sample index `k` of chunk `chunk`, if known.
    fn cmd_at(&self, chunk: u64, k: i64) -> Option<[f64; 2]> {
        let c = self.chunks.iter().find(|c| c.id == chunk)?;
        let rel = k - c.start as i64;
        if rel < 0 {
            return c.cmds.front().copied();
        }
        match c.cmds.get(rel as usize) {
            Some(u) => Some(*u),
            None if c.finished => Some(c.after),
            None => None,
        }
    }

    /// The command at time t (first-order hold between samples).
    fn command(&self, chunk: u64, t_s: f64) -> Option<[f64; 2]> {
        let x = t_s / self.ts;
        let k = x.floor();
        let f = x - k;
        let a = self.cmd_at(chunk, k as i64)?;
        if f == 0.0 {
            return Some(a);
        }
        let b = self.cmd_at(chunk, k as i64 + 1)?;
        Some([a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f])
    }

    fn write_header(&mut self) -> Result<(), ShapeError> {
        if !self.header_written {
            self.header_written = true;
            for l in self
                .header
                .iter()
                .chain(&self.limits)
                .chain(&self.shaper_off)
            {
                writeln!(self.out, "{l}")?;
                self.writer.lines_out += 1;
                self.writer.spend(l.len() + 1);
            }
        }
        Ok(())
    }

    fn record(&mut self, t_a_s: f64, t_b_s: f64) -> Result<(), ShapeError> {
        TimeMapRecord {
            line_out: self.writer.lines_out,
            t_a_s,
            t_b_s,
        }
        .write(self.map)?;
        Ok(())
    }

    /// Writes every pending line whose shaped motion is known, in order.
    fn emit_ready(&mut self) -> Result<(), ShapeError> {
        while let Some(front) = self.pending.front() {
            if !matches!(front.kind, LineKind::Motion { .. }) {
                let text = matches!(front.kind, LineKind::Text { .. });
                if text && !self.run.is_empty() && is_feed_only(&front.bytes) {
                    // Left out (see below) without ending the run of segments.
                    self.pending.pop_front();
                    self.stats.feed_lines_dropped += 1;
                    continue;
                }
                if text
                    && !self.run.is_empty()
                    && front.ending != LineEnding::None
                    && is_note(&front.bytes)
                {
                    // A comment between motion lines (a slicer's `; LINE_WIDTH` before
                    // every gap-fill line): the segments merge across it, as the byte
                    // budget needs, and it is written between them.
                    let p = self.pending.pop_front().unwrap();
                    self.run_notes.push(emit::Note {
                        after_points: self.run.len(),
                        bytes: p.bytes,
                        ending: p.ending,
                    });
                    continue;
                }
                self.flush_run()?;
            }
            let Some(front) = self.pending.front() else {
                break;
            };
            match front.kind {
                LineKind::Text {
                    limit,
                    shaper,
                    has_f,
                    homing,
                    flush,
                } => {
                    let p = self.pending.pop_front().unwrap();
                    if is_feed_only(&p.bytes) {
                        // `G1 F…` alone: the shaped segments carry their own feedrates, and
                        // a line run as written restores its own (`emit_hold`); written, it
                        // would only cost the firmware's host bytes.
                        self.stats.feed_lines_dropped += 1;
                        continue;
                    }
                    // A G0/G1 that does not move (its X/Y are where the path already is)
                    // would pull the head from the shaped command to the path: its X/Y
                    // words are left out. Homing lines are written as they are.
                    let bytes = if homing {
                        std::borrow::Cow::Borrowed(&p.bytes[..])
                    } else {
                        without_xy_words(&p.bytes)
                    };
                    write_line(self.out, &bytes, p.ending)?;
                    self.last_ending = Some(p.ending);
                    self.writer.lines_out += 1;
                    self.stats.verbatim.insert(self.writer.lines_out);
                    self.writer.spend(bytes.len() + p.ending.as_bytes().len());
                    if p.ending == LineEnding::None && (limit || shaper) {
                        // The file's last line, with no newline: what follows gets its own.
                        writeln!(self.out)?;
                        self.last_ending = Some(LineEnding::Lf);
                    }
                    if flush {
                        self.writer.after_flush();
                    }
                    if limit && self.header_written {
                        // The shaped motion already obeys the file's limits; keep the
                        // firmware at the ones the segments need (only what this line
                        // changed: bytes count, see the byte budget).
                        for l in reassert_lines(&self.shaped, self.flavor, &p.bytes) {
                            writeln!(self.out, "{l}")?;
                            self.writer.lines_out += 1;
                            self.writer.spend(l.len() + 1);
                        }
                    }
                    if shaper && !self.shaper_off.is_empty() {
                        // The file turns the firmware's shaper on again: off it goes, the
                        // shaped motion must not be shaped twice.
                        for l in &self.shaper_off {
                            writeln!(self.out, "{l}")?;
                            self.writer.lines_out += 1;
                            self.writer.spend(l.len() + 1);
                        }
                        self.stats.shaper_lines_reasserted += 1;
                    }
                    if has_f {
                        self.writer.feed_file_per_min = None;
                    }
                    // A line without motion leaves the machine where the shaped command
                    // put it (which may hold an offset from the path); homing moves it.
                    let pos = if homing {
                        p.pos_after
                    } else {
                        self.writer.position()
                    };
                    self.writer.moved_to(pos, &p.frame_after);
                }
                LineKind::Tail { chunk } => {
                    let p = self.pending.pop_front().unwrap();
                    self.emit_tail(chunk, &p.frame_after)?;
                }
                LineKind::Motion { n, has_f } => {
                    if self.moves.len() < n {
                        return Ok(());
                    }
                    let last = &self.moves[n - 1];
                    if self.command(last.chunk, last.xy_end_s()).is_none() {
                        return Ok(());
                    }
                    let p = self.pending.pop_front().unwrap();
                    let entries: Vec<MoveEntry> = self.moves.drain(..n).collect();
                    self.emit_motion(&p, &entries, has_f)?;
                    self.trim(&entries);
                }
            }
        }
        Ok(())
    }

    /// Drops commands no longer needed once `entries` are written.
    fn trim(&mut self, entries: &[MoveEntry]) {
        let Some(last) = entries.last() else { return };
        let t1 = last.xy_end_s();
        let keep_from = (t1 / self.ts).floor() as i64 - 1;
        while self
            .chunks
            .front()
            .is_some_and(|c| c.id < last.chunk && c.tail.is_empty())
        {
            self.chunks.pop_front();
        }
        if let Some(c) = self.chunks.iter_mut().find(|c| c.id == last.chunk) {
            while c.cmds.len() > 1 && (c.start as i64) < keep_from {
                c.cmds.pop_front();
                c.start += 1;
            }
        }
    }

    fn emit_motion(
        &mut self,
        line: &PendingLine,
        entries: &[MoveEntry],
        has_f: bool,
    ) -> Result<(), ShapeError> {
        let (t_a, t_b) = (
            entries[0].pm.t_start_s,
            entries
                .last()
                .map_or(0.0, |m| m.pm.t_start_s + m.pm.curve.duration_s),
        );
        if entries.len() == 1 && entries[0].hold {
            // Retraction, unretraction, prime, z move: the line as the slicer wrote it (its
            // own speed), after the command's settling rest, x/y standing still where the
            // shaped command stands (the controllers planned the hold).
            return self.emit_hold_move(line, &entries[0], has_f);
        }
        // A travel's z change taken out of it: written before its x/y motion when it
        // climbs, after it when it descends.
        let lift = entries[0].lift.as_deref().filter(|_| entries.len() == 1);
        if let Some(l) = lift.filter(|l| l.before) {
            self.emit_lift(&l.hold, &line.frame_before)?;
        }
        // Points of the shaped command over each move: every sample instant inside it and
        // its end; x/y from the command, z/e from the original move at the same time.
        let mut per_move: Vec<Vec<Point>> = Vec::with_capacity(entries.len());
        let mut at_rest = true;
        for m in entries {
            let (t0, t1) = (m.pm.t_start_s, m.pm.t_start_s + m.pm.curve.duration_s);
            let mut pts = Vec::new();
            let mut worst = (0.0f64, 0u64);
            let moves_xy = m.pm.mv.delta()[0] != 0.0 || m.pm.mv.delta()[1] != 0.0;
            let sh = m.shift_s;
            let mut push = |t: f64, pts: &mut Vec<Point>| -> bool {
                let Some(u) = self.command(m.chunk, t + sh) else {
                    return false;
                };
                let p = m.pm.position_at(t);
                let d2 = (u[0] - p[0]).powi(2) + (u[1] - p[1]).powi(2);
                if d2 > worst.0 {
                    worst = (d2, m.pm.mv.line);
                }
                if moves_xy || d2 > self.tolerance_mm * self.tolerance_mm {
                    at_rest = false;
                }
                pts.push(Point {
                    t_s: t,
                    pos: [u[0], u[1], p[2], p[3]],
                    feed: None,
                });
                true
            };
            // Sample instants closer than a tenth of Ts to either end would make
            // vanishingly short segments; the end points cover them.
            let margin = 0.1 * self.ts;
            let (x0, x1) = (t0 + sh, t1 + sh);
            let mut k = (x0 / self.ts).floor() as i64 + 1;
            while (k as f64) * self.ts < x1 - margin {
                let tk = k as f64 * self.ts;
                if tk > x0 + margin {
                    push(tk - sh, &mut pts);
                }
                k += 1;
            }
            push(t1, &mut pts);
            let dev = worst.0.sqrt();
            if dev > self.stats.max_command_deviation_mm {
                self.stats.max_command_deviation_mm = dev;
                self.stats.max_command_deviation_line = worst.1;
            }
            if dev > self.max_deviation_mm {
                return Err(ShapeError::Diverged {
                    line: worst.1,
                    deviation_mm: dev,
                    limit_mm: self.max_deviation_mm,
                });
            }
            // The move's exact end for z and e (and x/y when the chunk ends at rest here).
            if let Some(last) = pts.last_mut() {
                last.pos[2] = m.pm.mv.end[2];
                last.pos[3] = m.pm.mv.end[3];
            }
            per_move.push(pts);
        }
        if at_rest {
            // No x/y motion in the original and none in the command: the line as it was.
            return self.emit_hold(line, has_f, t_a, t_b);
        }
        self.stats.lines_rewritten += 1;
        // Consecutive motion lines form one run of points, merged into segments together
        // (a segment may span several short original moves: the stream must stay within
        // the firmware's byte budget where the slicer wrote many tiny moves).
        if self.run.is_empty() {
            self.run_t0 = entries[0].pm.t_start_s;
            self.run_frame = line.frame_before;
        }
        for pts in per_move {
            self.run.extend(pts);
        }
        self.run_frame_after = line.frame_after;
        if let Some(l) = lift.filter(|l| !l.before) {
            self.emit_lift(&l.hold, &line.frame_after)?;
        } else if self.run.len() >= MAX_RUN_POINTS {
            self.flush_run()?;
        }
        Ok(())
    }

    /// The z move taken out of a travel ([`LiftRule`]), a hold that stands for no original
    /// time: the command's settling rest before it, the z move alone at the z limits from
    /// rest (its own feedrate, as the firmware runs a z-only line), the command's lead
    /// after it; every line mapped to the instant it was taken out at.
    fn emit_lift(&mut self, m: &MoveEntry, frame: &CoordFrame) -> Result<(), ShapeError> {
        self.flush_run()?;
        let t_map = m.pm.t_start_s;
        // On the x/y clock: the rest [x0, x1), the z move [x1, x2), the lead [x2, x3].
        let x0 = t_map + m.shift_s;
        let x1 = x0 + m.rest_s;
        let x2 = x1 + m.extra_s;
        let x3 = x2 + m.lead_s;
        let held = self.command(m.chunk, x1).unwrap_or(self.rest_xy);
        let (pre, pre_end) = self.rest_before(m, x0, x1, held);
        // Where x/y stand for the z move: where the rest ends, or (no rest: the command
        // is already within REST_QUIET_MM of it) where the head is.
        let at = if pre.is_empty() {
            let p = self.writer.position();
            [p[0], p[1]]
        } else {
            held
        };
        let mut pts = pre;
        let unit = if frame.inches { 25.4 } else { 1.0 };
        let z_end = pre_end + m.extra_s;
        pts.push(Point {
            t_s: z_end,
            pos: [at[0], at[1], m.pm.mv.end[2], m.pm.mv.end[3]],
            feed: Some(m.pm.mv.max_velocity_mm_s * 60.0 / unit / frame.feed_multiplier.max(1e-9)),
        });
        let post = self.lead_after(m, x2, x3, held, z_end);
        let rest_s = (pre_end - x0) + post.last().map_or(0.0, |p| p.t_s - z_end);
        pts.extend(post);
        self.stats.hold_rest_s += rest_s;
        self.write_unmapped(x0, &pts, frame, t_map)
    }

    /// The command's settling rest before a hold on the x/y clock [x0, x1): the samples up
    /// to the last one away from where the command stands (`held`), then one sample on to
    /// it; points timed from `x0`, with the time the rest ends.
    fn rest_before(&self, m: &MoveEntry, x0: f64, x1: f64, held: [f64; 2]) -> (Vec<Point>, f64) {
        let ze0 = [m.pm.mv.start[2], m.pm.mv.start[3]];
        let taus = self.sample_times(x0, x1);
        let us: Vec<[f64; 2]> = taus
            .iter()
            .map(|&t| self.command(m.chunk, t).unwrap_or(held))
            .collect();
        let mut pre: Vec<Point> = Vec::new();
        let far = |u: &[f64; 2]| (u[0] - held[0]).abs().max((u[1] - held[1]).abs()) > REST_QUIET_MM;
        let mut end = x0;
        if let Some(last_far) = us.iter().rposition(far) {
            for i in 0..=last_far {
                pre.push(Point {
                    t_s: taus[i],
                    pos: [us[i][0], us[i][1], ze0[0], ze0[1]],
                    feed: None,
                });
            }
            end = taus[last_far] + self.ts;
            pre.push(Point {
                t_s: end,
                pos: [held[0], held[1], ze0[0], ze0[1]],
                feed: None,
            });
        }
        (pre, end)
    }

    /// The command's lead after a hold on the x/y clock (x2, x3]: from one sample before
    /// the command leaves where it stood, points timed from `t_from` on.
    fn lead_after(
        &self,
        m: &MoveEntry,
        x2: f64,
        x3: f64,
        held: [f64; 2],
        t_from: f64,
    ) -> Vec<Point> {
        let ze1 = [m.pm.mv.end[2], m.pm.mv.end[3]];
        let taus = self.sample_times(x2, x3 + 0.5 * self.ts);
        let us: Vec<[f64; 2]> = taus
            .iter()
            .map(|&t| self.command(m.chunk, t).unwrap_or(held))
            .collect();
        let far = |u: &[f64; 2]| (u[0] - held[0]).abs().max((u[1] - held[1]).abs()) > REST_QUIET_MM;
        let mut post: Vec<Point> = Vec::new();
        if let Some(first_far) = us.iter().position(far) {
            let from = if first_far == 0 {
                x2
            } else {
                taus[first_far - 1]
            };
            for i in first_far..us.len() {
                post.push(Point {
                    t_s: t_from + (taus[i] - from),
                    pos: [us[i][0], us[i][1], ze1[0], ze1[1]],
                    feed: None,
                });
            }
        }
        post
    }

    /// The sample instants strictly inside (a, b), a tenth of Ts clear of b.
    fn sample_times(&self, a: f64, b: f64) -> Vec<f64> {
        let mut v = Vec::new();
        let mut k = (a / self.ts).floor() as i64 + 1;
        while (k as f64) * self.ts < b - 0.1 * self.ts {
            v.push(k as f64 * self.ts);
            k += 1;
        }
        v
    }

    /// Writes the pending run of motion points as merged segments.
    fn flush_run(&mut self) -> Result<(), ShapeError> {
        if self.run.is_empty() {
            return Ok(());
        }
        self.write_header()?;
        let run = std::mem::take(&mut self.run);
        let mut spans = std::mem::take(&mut self.spans);
        spans.clear();
        let frame = self.run_frame;
        let notes = std::mem::take(&mut self.run_notes);
        if let Some(n) = notes.last() {
            self.last_ending = Some(n.ending);
        }
        self.writer.write_points_with_notes(
            self.out,
            self.run_t0,
            &run,
            &notes,
            &frame,
            &mut spans,
            &mut self.shaped_clock_s,
        )?;
        // One record per written motion line, in order.
        for &(line_out, a, b) in &spans {
            TimeMapRecord {
                line_out,
                t_a_s: a,
                t_b_s: b,
            }
            .write(self.map)?;
        }
        self.spans = spans;
        self.run = run;
        self.run.clear();
        // The file's frame after the run's last line, for the lines that follow.
        let after = self.run_frame_after;
        self.writer.moved_to(self.writer.position(), &after);
        Ok(())
    }

    /// A hold: the command's settling rest before it, the line as the slicer wrote it with
    /// x/y standing where the command stands, and the command's lead after it — of the
    /// rests only where the command moves (extra print time, mapped to no original time).
    fn emit_hold_move(
        &mut self,
        line: &PendingLine,
        m: &MoveEntry,
        has_f: bool,
    ) -> Result<(), ShapeError> {
        self.flush_run()?;
        let (t0, t1) = (m.pm.t_start_s, m.pm.t_start_s + m.pm.curve.duration_s);
        // On the x/y clock: the rest [x0, x1), the hold from x1 for the move's time, the
        // lead (x2, x3].
        let x0 = t0 + m.shift_s;
        let x1 = x0 + m.rest_s;
        let x2 = x1 + (t1 - t0);
        let x3 = x2 + m.lead_s;
        let held = self.command(m.chunk, x1).unwrap_or(self.rest_xy);
        // Before: the rest, timed on the original clock from the hold's start; after: the
        // lead, from its end.
        let (mut pre, _) = self.rest_before(m, x0, x1, held);
        for p in &mut pre {
            p.t_s = t0 + (p.t_s - x0);
        }
        let post = self.lead_after(m, x2, x3, held, t1);
        self.stats.hold_rest_s +=
            pre.last().map_or(0.0, |p| p.t_s - t0) + post.last().map_or(0.0, |p| p.t_s - t1);
        self.write_rest(&pre, t0, &line.frame_before)?;
        self.emit_hold(line, has_f, t0, t1)?;
        self.write_rest(&post, t1, &line.frame_after)?;
        Ok(())
    }

    /// x/y-only segments of the command resting around a hold: extra time, mapped to the
    /// original instant `t_map_s` (the points' own times give the segments' durations).
    fn write_rest(
        &mut self,
        pts: &[Point],
        t_map_s: f64,
        frame: &CoordFrame,
    ) -> Result<(), ShapeError> {
        self.write_unmapped(t_map_s, pts, frame, t_map_s)
    }

    /// Segments through `pts` (timed from `t_from_s`) that stand for no original time:
    /// every line written is mapped to the original instant `t_map_s`.
    fn write_unmapped(
        &mut self,
        t_from_s: f64,
        pts: &[Point],
        frame: &CoordFrame,
        t_map_s: f64,
    ) -> Result<(), ShapeError> {
        if pts.is_empty() {
            return Ok(());
        }
        self.write_header()?;
        let mut spans = std::mem::take(&mut self.spans);
        spans.clear();
        let first_out = self.writer.lines_out;
        self.writer.write_points(
            self.out,
            t_from_s,
            pts,
            frame,
            &mut spans,
            &mut self.shaped_clock_s,
        )?;
        for i in 0..(self.writer.lines_out - first_out) {
            TimeMapRecord {
                line_out: first_out + i + 1,
                t_a_s: t_map_s,
                t_b_s: t_map_s,
            }
            .write(self.map)?;
        }
        self.spans = spans;
        Ok(())
    }

    /// Writes a line whose x/y stay where the command is (an extruder-only move, or a z
    /// move at rest) as the slicer wrote it; X/Y words that would move the head to the
    /// path instead of the command are left out.
    fn emit_hold(
        &mut self,
        line: &PendingLine,
        has_f: bool,
        t_a: f64,
        t_b: f64,
    ) -> Result<(), ShapeError> {
        self.flush_run()?;
        if !has_f {
            // The line runs at the modal feedrate the slicer set, which segments changed.
            let want = round_feed(line.frame_before.feed_mm_s, &line.frame_before);
            if self.writer.feed_file_per_min != Some(want) {
                let l = format!("G1 F{}", fmt(want, 3));
                writeln!(self.out, "{l}")?;
                self.writer.lines_out += 1;
                self.writer.spend(l.len() + 1);
            }
        }
        let bytes = without_xy_words(&line.bytes);
        write_line(self.out, &bytes, line.ending)?;
        self.last_ending = Some(line.ending);
        self.writer.lines_out += 1;
        self.stats.verbatim.insert(self.writer.lines_out);
        self.writer
            .spend(bytes.len() + line.ending.as_bytes().len());
        self.writer.elapse(t_b - t_a);
        self.record(t_a, t_b)?;
        self.writer.feed_file_per_min =
            Some(round_feed(line.frame_after.feed_mm_s, &line.frame_after));
        let here = self.writer.position();
        let pos = [here[0], here[1], line.pos_after[2], line.pos_after[3]];
        self.writer.moved_to(pos, &line.frame_after);
        self.shaped_clock_s += t_b - t_a;
        Ok(())
    }

    fn emit_tail(&mut self, chunk: u64, frame: &CoordFrame) -> Result<(), ShapeError> {
        let Some(c) = self.chunks.iter().find(|c| c.id == chunk) else {
            return Ok(());
        };
        if c.tail.is_empty() {
            return Ok(());
        }
        // Tail sample m sits at padded index end_index + m, i.e. (end_index + m)·Ts on the
        // chunk's clock; on the shaped clock it follows the chunk's end.
        let t_end = c.t_end_s;
        let t_end_original = t_end - c.shift_s;
        // The tail ends once the command has settled; a stretch where the command no longer
        // moves takes time for nothing (and written as a dwell it would make Klipper flush
        // its look-ahead): its samples are left out and the ones after move up.
        let mut pts: Vec<Point> = Vec::with_capacity(c.tail.len());
        let mut at = 0u64;
        let mut prev: Option<[f64; 2]> = None;
        for u in &c.tail {
            if prev.is_some_and(|p| (u[0] - p[0]).abs().max((u[1] - p[1]).abs()) <= TAIL_STILL_MM) {
                continue;
            }
            prev = Some(*u);
            pts.push(Point {
                t_s: t_end + ((c.end_index + at) as f64 * self.ts - t_end).max(1e-6),
                pos: [u[0], u[1], c.ze_end[0], c.ze_end[1]],
                feed: None,
            });
            at += 1;
        }
        // The chunk ends exactly at its rest (the sync point): the last sample is written
        // even when it is within TAIL_STILL_MM of the one before.
        if let (Some(last), Some(p)) = (c.tail.last(), prev) {
            if *last != p {
                pts.push(Point {
                    t_s: t_end + ((c.end_index + at) as f64 * self.ts - t_end).max(1e-6),
                    pos: [last[0], last[1], c.ze_end[0], c.ze_end[1]],
                    feed: None,
                });
            }
        }
        let tail_s = pts.last().map_or(0.0, |p| p.t_s - t_end);
        self.write_header()?;
        let mut spans = std::mem::take(&mut self.spans);
        spans.clear();
        let first_out = self.writer.lines_out;
        self.writer.write_points(
            self.out,
            t_end,
            &pts,
            frame,
            &mut spans,
            &mut self.shaped_clock_s,
        )?;
        for i in 0..(self.writer.lines_out - first_out) {
            TimeMapRecord {
                line_out: first_out + i + 1,
                t_a_s: t_end_original,
                t_b_s: t_end_original,
            }
            .write(self.map)?;
        }
        self.spans = spans;
        self.stats.tails += 1;
        self.stats.tail_time_s += tail_s;
        // The chunk's commands are no longer needed.
        if let Some(i) = self.chunks.iter().position(|c| c.id == chunk) {
            self.chunks[i].tail.clear();
        }
        Ok(())
    }
}

/// The line without its X and Y words (a move without x/y motion whose X/Y repeat the
/// path position: written as it is, they would pull the head from the shaped command's
/// position back to the path). Lines without X/Y come back unchanged.
pub fn without_xy_words(bytes: &[u8]) -> std::borrow::Cow<'_, [u8]> {
    let mut st = Statement::default();
    if lex_line(bytes, &mut st).is_err()
        || !matches!(st.code(), Some((b'G', 0 | 1, None)))
        || !(st.has(b'X') || st.has(b'Y'))
    {
        return std::borrow::Cow::Borrowed(bytes);
    }
    let mut cut: Vec<(usize, usize)> = st
        .words
        .iter()
        .filter(|w| w.letter == b'X' || w.letter == b'Y')
        .map(|w| (w.span.start as usize, w.span.end as usize))
        .collect();
    cut.sort_unstable();
    let mut out = Vec::with_capacity(bytes.len());
    let mut at = 0;
    for (a, b) in cut {
        out.extend_from_slice(&bytes[at..a]);
        at = b;
        // Drop one separating space after the word.
        if bytes.get(at) == Some(&b' ') {
            at += 1;
        }
    }
    out.extend_from_slice(&bytes[at..]);
    while out.last() == Some(&b' ') {
        out.pop();
    }
    std::borrow::Cow::Owned(out)
}

fn round_feed(feed_mm_s: f64, frame: &CoordFrame) -> f64 {
    let unit = if frame.inches { 25.4 } else { 1.0 };
    (feed_mm_s * 60.0 / unit * 1000.0).round() / 1000.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn xy_words_are_cut_out_of_a_hold_line() {
        assert_eq!(&*without_xy_words(b"G1 E-0.8 F2400"), b"G1 E-0.8 F2400");
        assert_eq!(
            &*without_xy_words(b"G1 X10.5 Y20 E-0.8 F2400 ; retract"),
            b"G1 E-0.8 F2400 ; retract"
        );
        assert_eq!(&*without_xy_words(b"G1 E1 X10"), b"G1 E1");
        assert_eq!(
            &*without_xy_words(b"G0 F9000 X150.745 Y146.521"),
            b"G0 F9000"
        );
        // Other commands' X/Y mean something else.
        assert_eq!(&*without_xy_words(b"G92 X0 Y0"), b"G92 X0 Y0");
    }
}
