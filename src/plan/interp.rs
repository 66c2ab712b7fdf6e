//! Modal interpretation: lexed lines → machine moves, dwells and stops.
//!
//! State is what firmware keeps between lines: units (`G20`/`G21`), absolute or relative
//! coordinates (`G90`/`G91`) and extrusion (`M82`/`M83`; E is relative under `G91` or `M83`,
//! as in Marlin and Klipper), `G92` offsets, the feedrate and its `M220` override, the arc
//! plane, firmware retraction, and the limits set by `M201`/`M203`/`M204`/`M205`/`M566`
//! and Klipper's `SET_VELOCITY_LIMIT` — always capped by the profile's.
//!
//! Positions are machine positions: logical = machine − offset, where `G92` sets the
//! offset and `G28` clears it for the homed axes.
//!
//! Commands are treated in four ways:
//! - interpreted (motion, modes, limits): their arguments must be well formed;
//! - stops (`G4`, `G28`, `M109`/`M190`/`M191`/`M116`, `M400`, `M84`/`M18`, `M0`/`M1`/`M25`/`M600`,
//!   `T<n>`, `TEMPERATURE_WAIT`, `PAUSE`): the machine comes to rest first;
//! - known non-motion commands (temperatures, fans, progress, `EXCLUDE_OBJECT_*`, …):
//!   passed through without effect on motion;
//! - anything else is passed through and counted in a warning. Unknown G-codes and
//!   unknown extended commands (macros such as `START_PRINT`) may move the tool head, so
//!   the machine is brought to rest around them; unknown M-codes do not stop it.

use std::collections::BTreeMap;

use super::arc::{self, Centre, Segmentation};
use super::{Block, CornerLimits, FirmwareLimits, Move, MoveKind, PlanError, StopReason};
use crate::gcode::{SlicerInfo, Statement, SyntaxError};
use crate::profile::{AxisLimits, Flavor, PlannerSettings, Profile, E, RANGE_SLACK_MM, X, Y, Z};

/// Feedrates at or above this are rejected as absurd (mm/s; 10 m/s = 600 000 mm/min).
pub const MAX_FEED_MM_S: f64 = 10_000.0;
/// Coordinates beyond ±this are rejected as absurd (mm; 100 m).
pub const MAX_COORDINATE_MM: f64 = 100_000.0;
/// Feedrate before the first `F` (mm/s), Marlin's and Klipper's default.
pub const DEFAULT_FEED_MM_S: f64 = 25.0;
/// Moves shorter than this in x/y/z are extruder-only (mm; Klipper's threshold).
const MIN_XYZ_MM: f64 = 1e-9;
/// Extruder moves shorter than this are no move at all (mm).
const MIN_E_MM: f64 = 1e-9;
const MM_PER_INCH: f64 = 25.4;

/// Known non-motion M-codes: passed through without a warning.
const KNOWN_M: &[u32] = &[
    17, 73, 75, 76, 77, 78, 104, 105, 106, 107, 108, 110, 111, 114, 115, 117, 118, 119, 140, 141,
    145, 149, 150, 155, 163, 164, 221, 280, 300, 301, 302, 304, 355, 412, 413, 420, 486, 500, 501,
    502, 503, 569, 572, 593, 851, 862, 900, 907,
];
/// Known non-motion extended commands.
const KNOWN_EXTENDED: &[&str] = &[
    "EXCLUDE_OBJECT_DEFINE",
    "EXCLUDE_OBJECT_START",
    "EXCLUDE_OBJECT_END",
    "EXCLUDE_OBJECT",
    "SET_PRESSURE_ADVANCE",
    "SET_FAN_SPEED",
    "SET_HEATER_TEMPERATURE",
    "SET_LED",
    "SET_PIN",
    "SET_PRINT_STATS_INFO",
    "SET_IDLE_TIMEOUT",
    "SET_INPUT_SHAPER",
    "SET_RETRACTION",
    "RESPOND",
    "M117",
    "UPDATE_DELAYED_GCODE",
    "SET_DISPLAY_TEXT",
];

/// Counters and warnings from interpretation.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct InterpreterStats {
    /// Lines read.
    pub lines: u64,
    /// Lines with a command.
    pub commands: u64,
    /// Motion commands that moved (`G0`–`G3`, `G10`/`G11`, `G28`).
    pub motion_commands: u64,
    /// Straight moves planned (arcs count one per chord).
    pub segments: u64,
    /// `G2`/`G3` commands.
    pub arcs: u64,
    /// Chords the arcs became.
    pub arc_segments: u64,
    /// Stops by reason.
    pub stops: BTreeMap<&'static str, u64>,
    /// Dwell time programmed with `G4` (s).
    pub dwell_s: f64,
    /// Commands not interpreted and not known, by name.
    pub unknown: BTreeMap<String, u64>,
    /// Passed-through commands whose arguments could not be read, by name.
    pub unreadable_args: BTreeMap<String, u64>,
    /// Slicer metadata from comments.
    pub slicer: SlicerInfo,
}

/// The file's coordinate system at a line: file value = (machine − offset) / unit, in
/// absolute mode; increments in relative mode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoordFrame {
    /// `G92` offsets `[x, y, z, e]` (mm).
    pub offset_mm: [f64; 4],
    /// `G20` in force.
    pub inches: bool,
    /// `G90` (else `G91`).
    pub absolute_xyz: bool,
    /// E absolute (`M82` and `G90`).
    pub absolute_e: bool,
    /// Modal feedrate (mm/s, before the `M220` multiplier).
    pub feed_mm_s: f64,
    /// `M220` feed multiplier.
    pub feed_multiplier: f64,
}

/// The modal interpreter.
pub struct Interpreter {
    axis: [AxisLimits; 4],
    planner: PlannerSettings,
    flavor: Flavor,
    /// Per-axis velocity and acceleration set in the file (`M203`, `M201`).
    file_velocity: [f64; 4],
    file_accel: [f64; 4],
    /// Path accelerations by move kind (`M204`, `SET_VELOCITY_LIMIT`).
    print_accel: f64,
    travel_accel: f64,
    retract_accel: f64,
    /// Path velocity limit (`SET_VELOCITY_LIMIT VELOCITY`).
    path_velocity: f64,
    corner: CornerLimits,
    feed_mm_s: f64,
    feed_multiplier: f64,
    inches: bool,
    absolute_xyz: bool,
    absolute_e: bool,
    plane_xy: bool,
    pos: [f64; 4],
    offset: [f64; 4],
    retracted: bool,
    stats: InterpreterStats,
    chords: Vec<([f64; 2], f64)>,
    /// The limits the firmware has in force (set by the file, not capped).
    fw: FirmwareLimits,
    arcs: Segmentation,
    range_check: bool,
}

/// Builds the error for a syntax problem of a line.
pub fn syntax_error(line: u64, bytes: &[u8], e: &SyntaxError) -> PlanError {
    PlanError::Input {
        line,
        column: e.span.column(),
        message: e.to_string(),
        source_line: String::from_utf8_lossy(bytes).into_owned(),
    }
}

fn input_error(line: u64, bytes: &[u8], column: u32, message: String) -> PlanError {
    PlanError::Input {
        line,
        column,
        message,
        source_line: String::from_utf8_lossy(bytes).into_owned(),
    }
}

type Out<'a> = dyn FnMut(Block) -> Result<(), PlanError> + 'a;

impl Interpreter {
    /// A machine at its home position with the profile's limits.
    pub fn new(profile: &Profile) -> Interpreter {
        let planner = profile.planner.clone();
        let home = planner.home_position_mm;
        Interpreter {
            axis: profile.axes.limits(),
            corner: CornerLimits {
                square_corner_velocity_mm_s: planner.square_corner_velocity_mm_s,
                max_velocity_step_mm_s: planner.max_velocity_step_mm_s,
                extruder_corner_velocity_mm_s: planner.extruder_corner_velocity_mm_s,
            },
            planner,
            flavor: profile.firmware.flavor,
            file_velocity: [f64::INFINITY; 4],
            file_accel: [f64::INFINITY; 4],
            print_accel: f64::INFINITY,
            travel_accel: f64::INFINITY,
            retract_accel: f64::INFINITY,
            path_velocity: f64::INFINITY,
            feed_mm_s: DEFAULT_FEED_MM_S,
            feed_multiplier: 1.0,
            inches: false,
            absolute_xyz: true,
            absolute_e: true,
            plane_xy: true,
            pos: [home[0], home[1], home[2], 0.0],
            offset: [0.0; 4],
            retracted: false,
            stats: InterpreterStats::default(),
            chords: Vec::new(),
            fw: FirmwareLimits::from_profile(profile),
            arcs: Segmentation::Tolerance(profile.planner.arc_tolerance_mm),
            range_check: true,
        }
    }

    /// Whether moves outside the profile's travel range are refused (default: yes). A
    /// checker that reports them itself turns it off.
    pub fn set_range_check(&mut self, on: bool) {
        self.range_check = on;
    }

    /// Cuts arcs as the firmware does (fixed-length chords) instead of within the
    /// profile's chord tolerance.
    pub fn firmware_arcs(&mut self, chord_mm: f64) {
        self.arcs = Segmentation::Length(chord_mm);
    }

    /// The limits the firmware has in force now.
    pub fn firmware_limits(&self) -> FirmwareLimits {
        self.fw
    }

    /// Current machine position `[x, y, z, e]` (mm).
    pub fn machine_position(&self) -> [f64; 4] {
        self.pos
    }

    /// Current logical position (what the G-code calls it).
    pub fn logical_position(&self) -> [f64; 4] {
        std::array::from_fn(|i| self.pos[i] - self.offset[i])
    }

    /// How the file's coordinates relate to the machine's right now, for writing moves
    /// back in the file's own terms.
    pub fn frame(&self) -> CoordFrame {
        CoordFrame {
            offset_mm: self.offset,
            inches: self.inches,
            absolute_xyz: self.absolute_xyz,
            absolute_e: self.absolute_xyz && self.absolute_e,
            feed_mm_s: self.feed_mm_s,
            feed_multiplier: self.feed_multiplier,
        }
    }

    /// Counters so far.
    pub fn stats(&self) -> &InterpreterStats {
        &self.stats
    }

    /// Number of the last line seen.
    pub fn last_line(&self) -> u64 {
        self.stats.lines
    }

    /// Called after the last line.
    pub fn finish(&mut self, _out: &mut Out) -> Result<(), PlanError> {
        Ok(())
    }

    /// Interprets one lexed line, handing blocks to `out`.
    pub fn interpret(
        &mut self,
        line_no: u64,
        bytes: &[u8],
        st: &Statement,
        out: &mut Out,
    ) -> Result<(), PlanError> {
        self.stats.lines = line_no;
        if let Some(c) = st.comment {
            self.stats.slicer.observe_comment(line_no, c.of(bytes));
        }
        let Some(command) = st.command else {
            if !st.words.is_empty() || st.args_error.is_some() {
                *self
                    .stats
                    .unknown
                    .entry("(words without a command)".into())
                    .or_default() += 1;
            }
            return Ok(());
        };
        self.stats.commands += 1;
        let column = command.span().column();
        let checked = || match &st.args_error {
            Some(e) => Err(syntax_error(line_no, bytes, e)),
            None => Ok(()),
        };
        match st.code() {
            Some((b'G', n, sub)) => match (n, sub) {
                (0 | 1, None) => {
                    checked()?;
                    self.linear(line_no, bytes, st, out)
                }
                (2 | 3, None) => {
                    checked()?;
                    self.arc(line_no, bytes, st, n == 2, column, out)
                }
                (4, None) => {
                    checked()?;
                    self.dwell(line_no, bytes, st, out)
                }
                (10 | 11, None) => {
                    checked()?;
                    self.firmware_retract(line_no, st, n == 10, out)
                }
                (17, None) => {
                    self.plane_xy = true;
                    Ok(())
                }
                (18 | 19, None) => {
                    self.plane_xy = false;
                    Ok(())
                }
                (20, None) => {
                    self.inches = true;
                    Ok(())
                }
                (21, None) => {
                    self.inches = false;
                    Ok(())
                }
                (70 | 71, None) => Err(input_error(
                    line_no,
                    bytes,
                    column,
                    format!("unknown unit command G{n}: use G20 for inches or G21 for millimetres"),
                )),
                (28, None) => {
                    checked()?;
                    self.home(line_no, st, out)
                }
                (90, None) => {
                    self.absolute_xyz = true;
                    Ok(())
                }
                (91, None) => {
                    self.absolute_xyz = false;
                    Ok(())
                }
                (92, None) => {
                    checked()?;
                    self.set_position(st);
                    Ok(())
                }
                _ => {
                    self.unknown(format!("G{}", code_text(n, sub)));
                    out(Block::Stop {
                        line: line_no,
                        reason: StopReason::Unknown,
                    })?;
                    self.count_stop(StopReason::Unknown);
                    Ok(())
                }
            },
            Some((b'M', n, sub)) => self.m_code(line_no, bytes, st, n, sub, column, out),
            Some((b'T', _, _)) => self.stop(line_no, StopReason::ToolChange, out),
            Some((letter, n, sub)) => {
                self.unknown(format!("{}{}", letter as char, code_text(n, sub)));
                Ok(())
            }
            None => {
                let name = st.extended_name(bytes).unwrap_or_default();
                self.extended(line_no, bytes, st, &name, out)
            }
        }
    }

    fn limits_changed(&mut self, out: &mut Out) -> Result<(), PlanError> {
        out(Block::Limits(self.fw))
    }

    /// Refuses a move whose end lies outside the profile's travel range, as Klipper does
    /// ("Move out of range"); `column` points at the offending word, or the command.
    fn check_range(
        &self,
        line_no: u64,
        bytes: &[u8],
        st: &Statement,
        default_column: u32,
        target: &[f64; 4],
    ) -> Result<(), PlanError> {
        if !self.range_check {
            return Ok(());
        }
        for (i, letter) in [(X, b'X'), (Y, b'Y'), (Z, b'Z')] {
            let l = &self.axis[i];
            if l.in_range(target[i], RANGE_SLACK_MM) {
                continue;
            }
            let column = st.word(letter).map_or(default_column, |w| w.span.column());
            let (side, bound) = if target[i] < l.position_min_mm {
                ("below position_min_mm", l.position_min_mm)
            } else {
                ("above position_max_mm", l.position_max_mm)
            };
            return Err(input_error(
                line_no,
                bytes,
                column,
                format!(
                    "move out of range: {} = {} mm is {side} {bound} of the profile (axes.{}.limits)",
                    ['x', 'y', 'z'][i],
                    fmt_mm(target[i]),
                    ['x', 'y', 'z'][i],
                ),
            ));
        }
        Ok(())
    }

    fn unknown(&mut self, name: String) {
        *self.stats.unknown.entry(name).or_default() += 1;
    }

    fn count_stop(&mut self, reason: StopReason) {
        *self.stats.stops.entry(reason.name()).or_default() += 1;
    }

    fn stop(&mut self, line: u64, reason: StopReason, out: &mut Out) -> Result<(), PlanError> {
        self.count_stop(reason);
        out(Block::Stop { line, reason })
    }

    #[allow(clippy::too_many_arguments)]
    fn m_code(
        &mut self,
        line_no: u64,
        bytes: &[u8],
        st: &Statement,
        n: u32,
        sub: Option<u32>,
        column: u32,
        out: &mut Out,
    ) -> Result<(), PlanError> {
        let checked = || match &st.args_error {
            Some(e) => Err(syntax_error(line_no, bytes, e)),
            None => Ok(()),
        };
        match n {
            82 => self.absolute_e = true,
            83 => self.absolute_e = false,
            0 | 1 | 25 | 226 | 600 | 601 => return self.stop(line_no, StopReason::Pause, out),
            109 | 190 | 191 | 116 => {
                return self.stop(line_no, StopReason::WaitForTemperature, out)
            }
            400 | 84 | 18 => return self.stop(line_no, StopReason::WaitForMoves, out),
            201 => {
                checked()?;
                for (i, v) in self.axis_values(line_no, bytes, st, 1.0)? {
                    self.file_accel[i] = v;
                    self.fw.axis_accel_mm_s2[i] = v;
                }
                self.limits_changed(out)?;
            }
            203 => {
                checked()?;
                let scale = if self.flavor == Flavor::RepRap {
                    1.0 / 60.0
                } else {
                    1.0
                };
                for (i, v) in self.axis_values(line_no, bytes, st, scale)? {
                    self.file_velocity[i] = v;
                    self.fw.axis_velocity_mm_s[i] = v;
                }
                self.limits_changed(out)?;
            }
            204 => {
                checked()?;
                self.m204(line_no, bytes, st)?;
                self.limits_changed(out)?;
            }
            205 | 566 => {
                checked()?;
                let scale = if n == 566 { 1.0 / 60.0 } else { 1.0 };
                let steps = self.axis_values(line_no, bytes, st, scale)?;
                if !steps.is_empty() {
                    let mut j = self.fw.jerk_mm_s.unwrap_or([f64::INFINITY; 4]);
                    for &(i, v) in &steps {
                        j[i] = v;
                    }
                    self.fw.jerk_mm_s = Some(j);
                    if st.word(b'J').is_none() {
                        // Classic jerk set: Marlin builds with one rule or the other.
                        self.fw.junction_deviation_mm = None;
                    }
                    let mut s = self
                        .corner
                        .max_velocity_step_mm_s
                        .unwrap_or([f64::INFINITY; 4]);
                    let profile = self
                        .planner
                        .max_velocity_step_mm_s
                        .unwrap_or([f64::INFINITY; 4]);
                    for (i, v) in steps {
                        s[i] = v.min(profile[i]);
                    }
                    self.corner.max_velocity_step_mm_s = Some(s);
                }
                if n == 205 {
                    if let Some(jd) = positive_word(line_no, bytes, st, b'J')? {
                        self.fw.junction_deviation_mm = Some(jd);
                        self.fw.jerk_mm_s = None;
                        // Marlin's junction deviation, as the equivalent square-corner velocity.
                        let accel = self
                            .print_accel
                            .min(self.axis[X].acceleration_mm_s2)
                            .min(self.axis[Y].acceleration_mm_s2);
                        let scv = (jd * accel / (std::f64::consts::SQRT_2 - 1.0)).sqrt();
                        self.corner.square_corner_velocity_mm_s =
                            Some(match self.planner.square_corner_velocity_mm_s {
                                Some(p) => scv.min(p),
                                None => scv,
                            });
                    }
                }
                self.limits_changed(out)?;
            }
            220 => {
                checked()?;
                if let Some(pct) = positive_word(line_no, bytes, st, b'S')? {
                    self.feed_multiplier = pct / 100.0;
                }
            }
            _ if KNOWN_M.contains(&n) => {
                if st.args_error.is_some() {
                    *self
                        .stats
                        .unreadable_args
                        .entry(format!("M{}", code_text(n, sub)))
                        .or_default() += 1;
                }
            }
            _ => {
                let _ = column;
                if st.args_error.is_some() {
                    *self
                        .stats
                        .unreadable_args
                        .entry(format!("M{}", code_text(n, sub)))
                        .or_default() += 1;
                }
                self.unknown(format!("M{}", code_text(n, sub)));
            }
        }
        Ok(())
    }

    fn m204(&mut self, line_no: u64, bytes: &[u8], st: &Statement) -> Result<(), PlanError> {
        let s = positive_word(line_no, bytes, st, b'S')?;
        let p = positive_word(line_no, bytes, st, b'P')?;
        let t = positive_word(line_no, bytes, st, b'T')?;
        let r = positive_word(line_no, bytes, st, b'R')?;
        if self.flavor == Flavor::Klipper {
            // Klipper: S, or the lower of P and T, sets the one acceleration.
            let accel = s.or(match (p, t) {
                (Some(p), Some(t)) => Some(p.min(t)),
                _ => None,
            });
            if let Some(a) = accel {
                self.print_accel = a;
                self.travel_accel = a;
                self.retract_accel = a;
                self.fw.accel_mm_s2 = a;
            }
        } else {
            if let Some(s) = s {
                self.print_accel = s;
                self.travel_accel = s;
                self.fw.print_accel_mm_s2 = s;
                self.fw.travel_accel_mm_s2 = s;
            }
            if let Some(p) = p {
                self.print_accel = p;
                self.fw.print_accel_mm_s2 = p;
            }
            if let Some(t) = t {
                self.travel_accel = t;
                self.fw.travel_accel_mm_s2 = t;
            }
            if let Some(r) = r {
                self.retract_accel = r;
                self.fw.retract_accel_mm_s2 = r;
            }
        }
        Ok(())
    }

    /// `X/Y/Z/E` values of a limit command, each positive, scaled.
    fn axis_values(
        &self,
        line_no: u64,
        bytes: &[u8],
        st: &Statement,
        scale: f64,
    ) -> Result<Vec<(usize, f64)>, PlanError> {
        let mut v = Vec::new();
        for (i, letter) in [(X, b'X'), (Y, b'Y'), (Z, b'Z'), (E, b'E')] {
            if let Some(x) = positive_word(line_no, bytes, st, letter)? {
                v.push((i, x * scale));
            }
        }
        Ok(v)
    }

    fn extended(
        &mut self,
        line_no: u64,
        bytes: &[u8],
        st: &Statement,
        name: &str,
        out: &mut Out,
    ) -> Result<(), PlanError> {
        match name {
            "SET_VELOCITY_LIMIT" => {
                if let Some(e) = &st.args_error {
                    return Err(syntax_error(line_no, bytes, e));
                }
                if let Some(v) = param_value(line_no, bytes, st, "VELOCITY")? {
                    self.path_velocity = v;
                    self.fw.velocity_mm_s = v;
                }
                if let Some(a) = param_value(line_no, bytes, st, "ACCEL")? {
                    self.print_accel = a;
                    self.travel_accel = a;
                    self.retract_accel = a;
                    self.fw.accel_mm_s2 = a;
                }
                if let Some(scv) = param_value(line_no, bytes, st, "SQUARE_CORNER_VELOCITY")? {
                    self.corner.square_corner_velocity_mm_s =
                        Some(match self.planner.square_corner_velocity_mm_s {
                            Some(p) => scv.min(p),
                            None => scv,
                        });
                    self.fw.square_corner_velocity_mm_s = scv;
                }
                if let Some(r) = ratio_value(line_no, bytes, st, "MINIMUM_CRUISE_RATIO")? {
                    self.fw.minimum_cruise_ratio = r;
                }
                self.limits_changed(out)
            }
            "TEMPERATURE_WAIT" => self.stop(line_no, StopReason::WaitForTemperature, out),
            "PAUSE" | "M600" => self.stop(line_no, StopReason::Pause, out),
            n if KNOWN_EXTENDED.contains(&n) => Ok(()),
            _ => {
                self.unknown(name.to_owned());
                self.stop(line_no, StopReason::Unknown, out)
            }
        }
    }

    fn unit(&self) -> f64 {
        if self.inches {
            MM_PER_INCH
        } else {
            1.0
        }
    }

    /// Reads `F` (if present) into the modal feedrate.
    fn read_feed(&mut self, line_no: u64, bytes: &[u8], st: &Statement) -> Result<(), PlanError> {
        if let Some(w) = st.word(b'F') {
            let Some(f) = w.value else {
                return Err(input_error(
                    line_no,
                    bytes,
                    w.span.column(),
                    "missing value for F".into(),
                ));
            };
            if f <= 0.0 {
                return Err(input_error(
                    line_no,
                    bytes,
                    w.span.column(),
                    format!("feedrate must be positive, got F{f}"),
                ));
            }
            let mm_s = f * self.unit() / 60.0;
            if mm_s >= MAX_FEED_MM_S {
                return Err(input_error(
                    line_no,
                    bytes,
                    w.span.column(),
                    format!(
                        "absurd feedrate F{f} ({mm_s:.0} mm/s): no printer moves at {MAX_FEED_MM_S:.0} mm/s or more"
                    ),
                ));
            }
            self.feed_mm_s = mm_s;
        }
        Ok(())
    }

    /// Machine target of the X/Y/Z/E words of a move.
    fn target(&self, line_no: u64, bytes: &[u8], st: &Statement) -> Result<[f64; 4], PlanError> {
        let mut t = self.pos;
        let unit = self.unit();
        for (i, letter) in [(X, b'X'), (Y, b'Y'), (Z, b'Z'), (E, b'E')] {
            let Some(w) = st.word(letter) else { continue };
            let Some(v) = w.value else {
                return Err(input_error(
                    line_no,
                    bytes,
                    w.span.column(),
                    format!("missing value for {}", letter as char),
                ));
            };
            let v = v * unit;
            if v.abs() > MAX_COORDINATE_MM {
                return Err(input_error(
                    line_no,
                    bytes,
                    w.span.column(),
                    format!(
                        "absurd coordinate {}{} ({v} mm)",
                        letter as char,
                        w.value.unwrap()
                    ),
                ));
            }
            let absolute = if i == E {
                self.absolute_xyz && self.absolute_e
            } else {
                self.absolute_xyz
            };
            t[i] = if absolute {
                v + self.offset[i]
            } else {
                self.pos[i] + v
            };
        }
        Ok(t)
    }

    fn linear(
        &mut self,
        line_no: u64,
        bytes: &[u8],
        st: &Statement,
        out: &mut Out,
    ) -> Result<(), PlanError> {
        self.read_feed(line_no, bytes, st)?;
        let target = self.target(line_no, bytes, st)?;
        let column = st.command.map_or(1, |c| c.span().column());
        self.check_range(line_no, bytes, st, column, &target)?;
        if self.move_to(
            line_no,
            target,
            self.feed_mm_s * self.feed_multiplier,
            false,
            None,
            out,
        )? {
            self.stats.motion_commands += 1;
        }
        Ok(())
    }

    /// Emits one straight move to `target`; returns whether anything moved.
    fn move_to(
        &mut self,
        line: u64,
        target: [f64; 4],
        feed_mm_s: f64,
        arc: bool,
        kind_override: Option<MoveKind>,
        out: &mut Out,
    ) -> Result<bool, PlanError> {
        let d: [f64; 4] = std::array::from_fn(|i| target[i] - self.pos[i]);
        let xyz = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let (length, kind) = if xyz > MIN_XYZ_MM {
            (
                xyz,
                if d[3] != 0.0 {
                    MoveKind::Print
                } else {
                    MoveKind::Travel
                },
            )
        } else if d[3].abs() > MIN_E_MM {
            (d[3].abs(), MoveKind::Extrude)
        } else {
            self.pos = target;
            return Ok(false);
        };
        let kind = kind_override.unwrap_or(kind);
        let path_accel = match kind {
            MoveKind::Print => self.print_accel,
            MoveKind::Travel | MoveKind::Homing => self.travel_accel,
            MoveKind::Extrude => self.retract_accel,
        };
        let mut v = feed_mm_s.min(self.path_velocity);
        let mut a = path_accel;
        let mut j = f64::INFINITY;
        for (i, di) in d.iter().enumerate() {
            let r = di.abs() / length;
            if r > 0.0 {
                v = v.min(self.axis[i].velocity_mm_s.min(self.file_velocity[i]) / r);
                a = a.min(self.axis[i].acceleration_mm_s2.min(self.file_accel[i]) / r);
                j = j.min(self.axis[i].jerk_mm_s3 / r);
            }
        }
        let mv = Move {
            line,
            start: self.pos,
            end: target,
            length_mm: length,
            kind,
            arc,
            max_velocity_mm_s: v,
            max_accel_mm_s2: a,
            max_jerk_mm_s3: j,
            corner: self.corner,
            feed_mm_s,
        };
        self.pos = target;
        self.stats.segments += 1;
        out(Block::Move(mv))?;
        Ok(true)
    }

    fn arc(
        &mut self,
        line_no: u64,
        bytes: &[u8],
        st: &Statement,
        clockwise: bool,
        column: u32,
        out: &mut Out,
    ) -> Result<(), PlanError> {
        if !self.plane_xy {
            return Err(input_error(
                line_no,
                bytes,
                column,
                "arcs in the XZ or YZ plane (G18/G19) are not supported; use G17".into(),
            ));
        }
        self.read_feed(line_no, bytes, st)?;
        let target = self.target(line_no, bytes, st)?;
        let unit = self.unit();
        let value = |letter: u8| -> Result<Option<f64>, PlanError> {
            match st.word(letter) {
                None => Ok(None),
                Some(w) => match w.value {
                    Some(v) => Ok(Some(v * unit)),
                    None => Err(input_error(
                        line_no,
                        bytes,
                        w.span.column(),
                        format!("missing value for {}", letter as char),
                    )),
                },
            }
        };
        let (i, j, r) = (value(b'I')?, value(b'J')?, value(b'R')?);
        let centre = match (i, j, r) {
            (None, None, None) => {
                return Err(input_error(
                    line_no,
                    bytes,
                    column,
                    "arc with no centre: G2/G3 needs I/J (centre offset) or R (radius)".into(),
                ))
            }
            (Some(_), _, Some(_)) | (_, Some(_), Some(_)) => {
                return Err(input_error(
                    line_no,
                    bytes,
                    column,
                    "arc gives both I/J and R: use one way to define its centre".into(),
                ))
            }
            (None, None, Some(r)) => Centre::Radius(r),
            (i, j, None) => Centre::Offset([i.unwrap_or(0.0), j.unwrap_or(0.0)]),
        };
        let turns = st.value(b'P').map_or(0, |p| p.max(0.0) as u32);
        let start = self.pos;
        let mut chords = std::mem::take(&mut self.chords);
        let result = arc::chords(
            [start[0], start[1]],
            [target[0], target[1]],
            centre,
            clockwise,
            turns,
            self.arcs,
            &mut chords,
        );
        if let Err(message) = result {
            self.chords = chords;
            return Err(input_error(line_no, bytes, column, message));
        }
        let feed = self.feed_mm_s * self.feed_multiplier;
        let mut moved = false;
        for &(p, f) in &chords {
            let to = [
                p[0],
                p[1],
                start[2] + (target[2] - start[2]) * f,
                start[3] + (target[3] - start[3]) * f,
            ];
            if let Err(e) = self.check_range(line_no, bytes, st, column, &to) {
                self.chords = chords;
                return Err(e);
            }
            moved |= self.move_to(line_no, to, feed, true, None, out)?;
            self.stats.arc_segments += 1;
        }
        self.chords = chords;
        self.pos = target;
        self.stats.arcs += 1;
        if moved {
            self.stats.motion_commands += 1;
        }
        Ok(())
    }

    fn dwell(
        &mut self,
        line_no: u64,
        bytes: &[u8],
        st: &Statement,
        out: &mut Out,
    ) -> Result<(), PlanError> {
        let mut seconds = 0.0;
        for (letter, scale) in [(b'P', 1e-3), (b'S', 1.0)] {
            if let Some(w) = st.word(letter) {
                let v = w.value.unwrap_or(0.0);
                if v < 0.0 {
                    return Err(input_error(
                        line_no,
                        bytes,
                        w.span.column(),
                        format!("negative dwell {}{v}", letter as char),
                    ));
                }
                seconds = v * scale;
            }
        }
        self.count_stop(StopReason::Dwell);
        self.stats.dwell_s += seconds;
        out(Block::Dwell {
            seconds,
            line: line_no,
        })
    }

    fn firmware_retract(
        &mut self,
        line_no: u64,
        st: &Statement,
        retract: bool,
        out: &mut Out,
    ) -> Result<(), PlanError> {
        if retract && (st.has(b'P') || st.has(b'L')) {
            // RepRapFirmware/Marlin G10 P/L sets tool or work offsets: no motion.
            return Ok(());
        }
        if retract == self.retracted {
            return Ok(());
        }
        self.retracted = retract;
        let mut target = self.pos;
        let len = self.planner.retract_length_mm;
        target[E] += if retract { -len } else { len };
        if self.move_to(
            line_no,
            target,
            self.planner.retract_velocity_mm_s,
            false,
            Some(MoveKind::Extrude),
            out,
        )? {
            self.stats.motion_commands += 1;
        }
        Ok(())
    }

    fn home(&mut self, line_no: u64, st: &Statement, out: &mut Out) -> Result<(), PlanError> {
        let named: Vec<usize> = [(X, b'X'), (Y, b'Y'), (Z, b'Z')]
            .into_iter()
            .filter(|(_, l)| st.has(*l))
            .map(|(i, _)| i)
            .collect();
        let axes = if named.is_empty() {
            vec![X, Y, Z]
        } else {
            named
        };
        self.stop(line_no, StopReason::Homing, out)?;
        let mut target = self.pos;
        for &i in &axes {
            target[i] = self.planner.home_position_mm[i];
            self.offset[i] = 0.0;
        }
        if self.move_to(
            line_no,
            target,
            self.planner.homing_velocity_mm_s,
            false,
            Some(MoveKind::Homing),
            out,
        )? {
            self.stats.motion_commands += 1;
        }
        out(Block::Stop {
            line: line_no,
            reason: StopReason::Homing,
        })
    }

    fn set_position(&mut self, st: &Statement) {
        let unit = self.unit();
        let mut any = false;
        for (i, letter) in [(X, b'X'), (Y, b'Y'), (Z, b'Z'), (E, b'E')] {
            if let Some(w) = st.word(letter) {
                let v = w.value.unwrap_or(0.0) * unit;
                self.offset[i] = self.pos[i] - v;
                any = true;
            }
        }
        if !any {
            // Klipper: G92 alone makes the current position the origin of every axis.
            self.offset = self.pos;
        }
    }
}

fn code_text(n: u32, sub: Option<u32>) -> String {
    match sub {
        Some(s) => format!("{n}.{s}"),
        None => n.to_string(),
    }
}

/// A positive word value, if present.
fn positive_word(
    line_no: u64,
    bytes: &[u8],
    st: &Statement,
    letter: u8,
) -> Result<Option<f64>, PlanError> {
    match st.word(letter) {
        None => Ok(None),
        Some(w) => match w.value {
            Some(v) if v > 0.0 => Ok(Some(v)),
            Some(v) => Err(input_error(
                line_no,
                bytes,
                w.span.column(),
                format!("{} must be positive, got {v}", letter as char),
            )),
            None => Err(input_error(
                line_no,
                bytes,
                w.span.column(),
                format!("missing value for {}", letter as char),
            )),
        },
    }
}

fn fmt_mm(v: f64) -> String {
    let s = format!("{v:.4}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    s.to_owned()
}

/// A numeric extended parameter in [0, 1), if present.
fn ratio_value(
    line_no: u64,
    bytes: &[u8],
    st: &Statement,
    name: &str,
) -> Result<Option<f64>, PlanError> {
    let Some(p) = st
        .params
        .iter()
        .rev()
        .find(|p| p.name.of(bytes).eq_ignore_ascii_case(name.as_bytes()))
    else {
        return Ok(None);
    };
    let column = p.value.map_or(p.name.column(), |v| v.column());
    let text = p
        .value
        .map(|v| String::from_utf8_lossy(v.of(bytes)).into_owned())
        .unwrap_or_default();
    match text.parse::<f64>() {
        Ok(v) if (0.0..1.0).contains(&v) => Ok(Some(v)),
        Ok(v) => Err(input_error(
            line_no,
            bytes,
            column,
            format!("{name} must be at least 0 and below 1, got {v}"),
        )),
        Err(_) => Err(input_error(
            line_no,
            bytes,
            column,
            format!("bad number '{text}' for {name}"),
        )),
    }
}

/// A positive numeric extended parameter, if present.
fn param_value(
    line_no: u64,
    bytes: &[u8],
    st: &Statement,
    name: &str,
) -> Result<Option<f64>, PlanError> {
    let Some(p) = st
        .params
        .iter()
        .rev()
        .find(|p| p.name.of(bytes).eq_ignore_ascii_case(name.as_bytes()))
    else {
        return Ok(None);
    };
    let column = p.value.map_or(p.name.column(), |v| v.column());
    let text = p
        .value
        .map(|v| String::from_utf8_lossy(v.of(bytes)).into_owned())
        .unwrap_or_default();
    match text.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(Some(v)),
        Ok(v) => Err(input_error(
            line_no,
            bytes,
            column,
            format!("{name} must be positive, got {v}"),
        )),
        Err(_) => Err(input_error(
            line_no,
            bytes,
            column,
            format!("bad number '{text}' for {name}"),
        )),
    }
}
