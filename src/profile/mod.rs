//! Machine profiles (CONTRACTS §2): the linear axis model the controllers use, the
//! kinematic limits the planner obeys, the planner's corner and arc settings, and the
//! extra physics (`effects`, CONTRACTS §3) the virtual printer adds.
//!
//! A profile is read from JSON and validated in one place, so every later stage can
//! trust it: masses and stiffnesses are positive, limits positive and finite, every
//! effect is one of the vocabulary with its required parameters. Errors name the file
//! and the JSON path (`axes.x.model.mass_kg`). Keys this module does not know are kept
//! in [`Profile::raw`] so a profile written back loses nothing.
//!
//! ```
//! use hfbf_gcode::profile::Profile;
//! // The embedded default: a plausible, uncalibrated mid-range printer.
//! let profile = Profile::default_profile();
//! assert_eq!(profile.name, "generic-printer");
//! assert!((profile.axes.x.model.natural_frequency_hz() - 50.0).abs() < 0.01);
//! // The paper's printer (Section IV), for the case study and demos.
//! assert_eq!(Profile::paper_profile().axes.x.model.mass_kg, 1.0);
//! ```
//!
//! Not here: what the limits mean for a move (see `plan`), how effects are simulated
//! (see `model`).

mod effect;
mod json;

pub use effect::Effect;

use std::path::{Path, PathBuf};

use json::{Node, PathError};

/// The default profile embedded in the binary: a plausible mid-range printer with effects
/// sized over a whole bed (`machine-profiles/generic-printer.json`; docs/PROFILES.md). Not
/// a calibration of any printer: the main job refuses `--in-place` without `--profile`.
pub const DEFAULT_PROFILE_JSON: &str = include_str!("../../machine-profiles/generic-printer.json");

/// The paper's printer (Section IV), embedded too: its plant for the case study (`paper`),
/// the tests and benchmarks that reproduce it, and demos. Its nonlinear terms are sized for
/// a few-millimetre case study, not for a printer's bed.
pub const PAPER_PROFILE_JSON: &str = include_str!("../../machine-profiles/paper-3d-printer.json");

/// Index of an axis in `[x, y, z, e]` arrays.
pub const X: usize = 0;
/// Index of the y axis.
pub const Y: usize = 1;
/// Index of the z axis.
pub const Z: usize = 2;
/// Index of the extruder axis.
pub const E: usize = 3;
/// Axis names in array order.
pub const AXIS_NAMES: [&str; 4] = ["x", "y", "z", "e"];

/// Errors while reading a profile.
#[derive(Debug, thiserror::Error)]
pub enum ProfileError {
    /// The file could not be read.
    #[error("{}: cannot read profile: {source}", file.display())]
    Io {
        /// The profile path.
        file: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The file is not JSON.
    #[error("{}:{line}:{column}: invalid JSON: {message}", file.display())]
    Syntax {
        /// The profile path.
        file: PathBuf,
        /// 1-based line of the JSON error.
        line: usize,
        /// 1-based column of the JSON error.
        column: usize,
        /// What serde_json reported.
        message: String,
    },
    /// A value is missing, of the wrong type or out of range.
    #[error("{}: {path}: {message}", file.display())]
    Invalid {
        /// The profile path.
        file: PathBuf,
        /// JSON path of the offending value, e.g. `axes.x.model.mass_kg`.
        path: String,
        /// What is wrong with it.
        message: String,
    },
}

/// The linear physics model of one axis, G_pb(s) = (c s + k)/(m s² + c s + k) (paper Eq. 32).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisModel {
    /// Moving mass m (kg).
    pub mass_kg: f64,
    /// Damping c (kg/s).
    pub damping_kg_s: f64,
    /// Stiffness k (kg/s², numerically N/m).
    pub stiffness_kg_s2: f64,
}

impl AxisModel {
    /// Undamped natural frequency √(k/m) in Hz.
    pub fn natural_frequency_hz(&self) -> f64 {
        (self.stiffness_kg_s2 / self.mass_kg).sqrt() / (2.0 * std::f64::consts::PI)
    }

    /// Damping ratio ζ = c / (2 √(k m)).
    pub fn damping_ratio(&self) -> f64 {
        self.damping_kg_s / (2.0 * (self.stiffness_kg_s2 * self.mass_kg).sqrt())
    }
}

/// Kinematic limits of one axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisLimits {
    /// Maximum speed (mm/s).
    pub velocity_mm_s: f64,
    /// Maximum acceleration (mm/s²).
    pub acceleration_mm_s2: f64,
    /// Maximum jerk d³x/dt³ (mm/s³).
    pub jerk_mm_s3: f64,
    /// Lowest position the axis may be commanded to (mm; Klipper's `position_min`, Marlin's
    /// software endstop), −∞ when the profile gives none.
    pub position_min_mm: f64,
    /// Highest position (mm; Klipper's `position_max`), +∞ when the profile gives none.
    pub position_max_mm: f64,
}

/// Rounding room of every travel-range check (mm): coordinates converted from inches and
/// relative increments summed in floating point land a few ulps past a bound that the file
/// reaches exactly. Far below the 1 µm a file can express.
pub const RANGE_SLACK_MM: f64 = 1e-9;

impl AxisLimits {
    /// Whether the profile gives this axis a travel range.
    pub fn has_travel_range(&self) -> bool {
        self.position_min_mm.is_finite() || self.position_max_mm.is_finite()
    }

    /// Whether `pos_mm` lies inside the travel range (with `slack_mm` of rounding room).
    pub fn in_range(&self, pos_mm: f64, slack_mm: f64) -> bool {
        pos_mm >= self.position_min_mm - slack_mm && pos_mm <= self.position_max_mm + slack_mm
    }
}

/// A motion axis the controllers shape (x or y).
#[derive(Debug, Clone, PartialEq)]
pub struct MotionAxis {
    /// Linear model used by the controllers.
    pub model: AxisModel,
    /// Planner limits.
    pub limits: AxisLimits,
    /// Known extra physics, simulated by the virtual printer only.
    pub effects: Vec<Effect>,
}

/// All axes of a profile.
#[derive(Debug, Clone, PartialEq)]
pub struct Axes {
    /// The x axis.
    pub x: MotionAxis,
    /// The y axis.
    pub y: MotionAxis,
    /// Limits of the z axis (optional in the file; defaults documented in `docs/PROFILES.md`).
    pub z: AxisLimits,
    /// Limits of the extruder (optional in the file).
    pub e: AxisLimits,
}

impl Axes {
    /// Limits of all four axes in `[x, y, z, e]` order.
    pub fn limits(&self) -> [AxisLimits; 4] {
        [self.x.limits, self.y.limits, self.z, self.e]
    }

    /// The motion axis by name (`"x"` or `"y"`).
    pub fn motion(&self, name: &str) -> Option<&MotionAxis> {
        match name {
            "x" => Some(&self.x),
            "y" => Some(&self.y),
            _ => None,
        }
    }
}

/// Planner settings that are not per-axis limits.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannerSettings {
    /// Klipper's square-corner velocity (mm/s): the speed allowed through a 90° corner.
    /// `None` when the profile uses classic per-axis velocity steps only.
    pub square_corner_velocity_mm_s: Option<f64>,
    /// Marlin's classic jerk: the largest velocity step each axis may take at a corner
    /// (mm/s, `[x, y, z, e]`; infinite where not set).
    pub max_velocity_step_mm_s: Option<[f64; 4]>,
    /// Largest step of the extruder velocity allowed at a junction (mm/s), Klipper's
    /// `instantaneous_corner_velocity`.
    pub extruder_corner_velocity_mm_s: f64,
    /// Largest distance between an arc and its chords (mm).
    pub arc_tolerance_mm: f64,
    /// Speed of a `G28` homing move (mm/s).
    pub homing_velocity_mm_s: f64,
    /// Machine position after homing, also the position at the start of a file (mm).
    pub home_position_mm: [f64; 3],
    /// Firmware retraction (`G10`/`G11`) length (mm).
    pub retract_length_mm: f64,
    /// Firmware retraction speed (mm/s).
    pub retract_velocity_mm_s: f64,
    /// Which motion law plans the file (`motion_law`: `"scurve"` or `"firmware"`).
    pub motion_law: MotionLaw,
}

/// How the planner turns moves into motion (`planner.motion_law`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MotionLaw {
    /// Jerk-limited S-curves with exact look-ahead (the project's own planner, the default).
    SCurve,
    /// The firmware's own: constant-acceleration trapezoids with its look-ahead and junction
    /// rules (`firmware.flavor` says which firmware), as the printer really runs the file.
    Firmware,
}

/// The extruder as the firmware checks moves against it (Klipper `[extruder]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExtruderSettings {
    /// Nozzle diameter (mm).
    pub nozzle_diameter_mm: f64,
    /// Filament diameter (mm).
    pub filament_diameter_mm: f64,
    /// Largest extrusion cross-section a move may ask for (mm²; Klipper's
    /// `max_extrude_cross_section`, default 4·nozzle²).
    pub max_extrude_cross_section_mm2: f64,
    /// Longest extruder-only move (mm; Klipper's `max_extrude_only_distance`, default 50).
    pub max_extrude_only_distance_mm: f64,
    /// Speed limit of extruder-only moves and retractions (mm/s of filament; Klipper's
    /// `max_extrude_only_velocity`; default the extruder's velocity limit).
    pub max_extrude_only_velocity_mm_s: f64,
    /// Acceleration limit of extruder-only moves and retractions (mm/s²; default the
    /// extruder's acceleration limit).
    pub max_extrude_only_accel_mm_s2: f64,
}

impl ExtruderSettings {
    /// Filament cross-section area (mm²).
    pub fn filament_area_mm2(&self) -> f64 {
        std::f64::consts::PI * 0.25 * self.filament_diameter_mm * self.filament_diameter_mm
    }

    /// Largest mm of filament per mm of path (Klipper's `max_extrude_ratio`).
    pub fn max_extrude_ratio(&self) -> f64 {
        self.max_extrude_cross_section_mm2 / self.filament_area_mm2()
    }
}

/// Firmware the shaped file is written for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flavor {
    /// Marlin and RepRap-style firmware (`M204`/`M205`).
    Marlin,
    /// Klipper (`SET_VELOCITY_LIMIT`).
    Klipper,
    /// RepRapFirmware (mm/min feedrates in `M203`).
    RepRap,
}

/// Firmware settings (for emission).
#[derive(Debug, Clone, PartialEq)]
pub struct FirmwareSettings {
    /// Command dialect.
    pub flavor: Flavor,
    /// Most G-code segments per second the firmware executes without stalling.
    pub max_segments_per_s: f64,
    /// Limits the shaped file sets for x/y (`M201`/`M203`/`M204`/`M205` or
    /// `SET_VELOCITY_LIMIT`) so the firmware runs the shaped segments as timed; `None`:
    /// derived from the axis limits ([`FirmwareSettings::shaped_limits`]).
    pub max_velocity_mm_s: Option<f64>,
    /// See `max_velocity_mm_s`.
    pub max_acceleration_mm_s2: Option<f64>,
    /// Square-corner velocity (Klipper) or classic jerk (Marlin `M205 X/Y`) the shaped
    /// file sets (mm/s).
    pub corner_velocity_mm_s: Option<f64>,
    /// Klipper's `minimum_cruise_ratio` in the printer's configuration (default 0.5, as in
    /// Klipper): the firmware law of the original file uses it until the file sets another.
    pub minimum_cruise_ratio: f64,
    /// Marlin's planner buffer (`BLOCK_BUFFER_SIZE`, default 16): its look-ahead spans only
    /// the moves in the buffer.
    pub block_buffer_size: usize,
    /// Length of the chords the firmware cuts `G2`/`G3` into (mm; Klipper's `[gcode_arcs]
    /// resolution`, Marlin's `MM_PER_ARC_SEGMENT`; default 1).
    pub arc_resolution_mm: f64,
    /// Most bytes of G-code per second of print time the firmware's host takes in without
    /// stopping to wait (default 6144: Klipper's batch-mode host needs about 0.4 s of motion
    /// in every 4096-byte read; a 115200-baud serial link carries about 11 kB/s).
    pub max_bytes_per_s: f64,
    /// Bytes the shaped stream may run ahead of that rate in a burst (default 1024).
    pub burst_bytes: f64,
    /// The input shaper the firmware applies itself, per axis `[x, y]`
    /// (`firmware.input_shaper`, CONTRACTS §2: Klipper `[input_shaper]`, Prusa/Marlin
    /// `M593`); `None` when the profile does not say (none, or unknown), an axis `None`
    /// when the firmware does not shape it.
    pub input_shaper: Option<[Option<FirmwareShaper>; 2]>,
}

/// Input shaper names a firmware can be configured with (Klipper's `shaper_type`; the
/// shapers `track` offers).
pub const SHAPER_NAMES: [&str; 6] = ["zv", "mzv", "zvd", "ei", "2hump_ei", "3hump_ei"];

/// Klipper's default shaper damping ratio (`damping_ratio_x/y`, 0.1).
pub const DEFAULT_SHAPER_DAMPING_RATIO: f64 = 0.1;

/// One axis of `firmware.input_shaper`: `{"type": "mzv", "frequency_hz": 58.0,
/// "damping_ratio": 0.1}`.
#[derive(Debug, Clone, PartialEq)]
pub struct FirmwareShaper {
    /// One of [`SHAPER_NAMES`].
    pub kind: String,
    /// Hz (`shaper_freq_x/y`).
    pub frequency_hz: f64,
    /// `damping_ratio_x/y` (default [`DEFAULT_SHAPER_DAMPING_RATIO`]).
    pub damping_ratio: f64,
}

/// Factor on the profile's x/y acceleration limit of the acceleration a shaped file sets in
/// the firmware. The shaped command is piecewise linear in time (`control::settings`): the
/// firmware ramps between its segments' feedrates at this acceleration, and a ramp of
/// Δv takes Δv/A, bending the command's corner in time by about Δv²/(8A). At the
/// profile's own acceleration a 5 ms knot spacing makes Δv = a·5 ms, and the ramps would
/// fill a quarter of every segment; at 16× they take a sixty-fourth and shift the
/// command by a few micrometres (docs/SHAPING.md, "Firmware acceleration"). The motion's own
/// acceleration stays the command's; only the short ramps between segments are this fast
/// (a 100 mm/s change in 0.3 ms at 20000 mm/s² × 16 moves the motor 14 µm).
pub const SHAPED_ACCELERATION_FACTOR: f64 = 16.0;

/// Where an effect of a profile came from (its `source`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum EffectSource {
    /// Fitted from a recording with a position channel (which sees static forces).
    Position(String),
    /// Fitted from a recording of accelerations only (blind to static forces).
    Acceleration(String),
    /// From a calibration.
    Calibration(String),
    /// From a publication.
    Published(String),
    /// No source: typed in.
    TypedIn,
}

impl EffectSource {
    /// Whether the static forces of the effect were seen by what it came from.
    pub fn sees_static(&self) -> bool {
        matches!(
            self,
            EffectSource::Position(_) | EffectSource::Calibration(_) | EffectSource::Published(_)
        )
    }

    /// In words.
    pub fn describe(&self) -> String {
        match self {
            EffectSource::Position(r) => format!("recording {r}, position channel"),
            EffectSource::Acceleration(r) => format!("recording {r}, accelerations only"),
            EffectSource::Calibration(t) => format!("calibration: {t}"),
            EffectSource::Published(t) => format!("published: {t}"),
            EffectSource::TypedIn => "typed in, no source".into(),
        }
    }
}

/// The x/y limits a shaped file sets in the firmware.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShapedLimits {
    /// mm/s.
    pub velocity_mm_s: f64,
    /// mm/s².
    pub acceleration_mm_s2: f64,
    /// Square-corner velocity or classic jerk (mm/s).
    pub corner_velocity_mm_s: f64,
}

impl FirmwareSettings {
    /// The limits to set for shaped motion: the profile's `firmware` values, or by default
    /// as velocity the larger of 1.5× the fastest x/y velocity limit and that limit plus
    /// twice what inverting the slower mode adds to it (2ζa/ω + j/ω²: 91 mm/s on the
    /// paper printer's S-curves, where 1.5× clamped 16 segments of benchy-layers), [`SHAPED_ACCELERATION_FACTOR`]× the largest x/y
    /// acceleration limit, and as corner velocity the larger of 2× the planner's
    /// square-corner velocity (5 mm/s when it has none) and the velocity step between two
    /// segments of the shaped command: the largest x/y acceleration over a quarter period
    /// of the slower axis' mode (the knots' spacing, docs/CONTROL.md). Below that the
    /// firmware slows the segments where the command turns (Klipper's junction deviation,
    /// Marlin's jerk): 20000 mm/s² over 6 ms on the K1 Max is 119 mm/s.
    pub fn shaped_limits(&self, axes: &Axes, planner: &PlannerSettings) -> ShapedLimits {
        let v = axes.x.limits.velocity_mm_s.max(axes.y.limits.velocity_mm_s);
        let a = axes
            .x
            .limits
            .acceleration_mm_s2
            .max(axes.y.limits.acceleration_mm_s2);
        let f_slow = axes
            .x
            .model
            .natural_frequency_hz()
            .min(axes.y.model.natural_frequency_hz());
        let step = if f_slow.is_finite() && f_slow > 0.0 {
            a * 0.25 / f_slow
        } else {
            0.0
        };
        // What inverting an axis' mode adds to the reference's velocity, at most: the
        // command u ≈ r + (2ζ/ω) ṙ + ṙ̇/ω² moves at up to v + 2ζa/ω + j/ω².
        let lead = [&axes.x, &axes.y]
            .iter()
            .map(|ax| {
                let w = 2.0 * std::f64::consts::PI * ax.model.natural_frequency_hz();
                let l = &ax.limits;
                2.0 * ax.model.damping_ratio() * l.acceleration_mm_s2 / w + l.jerk_mm_s3 / (w * w)
            })
            .filter(|x| x.is_finite())
            .fold(0.0, f64::max);
        ShapedLimits {
            velocity_mm_s: self
                .max_velocity_mm_s
                .unwrap_or((1.5 * v).max(v + 2.0 * lead)),
            acceleration_mm_s2: self
                .max_acceleration_mm_s2
                .unwrap_or(SHAPED_ACCELERATION_FACTOR * a),
            corner_velocity_mm_s: self
                .corner_velocity_mm_s
                .unwrap_or((2.0 * planner.square_corner_velocity_mm_s.unwrap_or(5.0)).max(step)),
        }
    }
}

/// A validated machine profile.
#[derive(Debug, Clone, PartialEq)]
pub struct Profile {
    /// Name (`name`).
    pub name: String,
    /// Sample time Ts (s).
    pub sample_time_s: f64,
    /// Axis models and limits.
    pub axes: Axes,
    /// Planner settings.
    pub planner: PlannerSettings,
    /// Firmware settings.
    pub firmware: FirmwareSettings,
    /// The extruder's move checks.
    pub extruder: ExtruderSettings,
    /// The JSON it was read from, with every key (including ones this crate ignores).
    pub raw: serde_json::Value,
}

const DEFAULT_Z_LIMITS: AxisLimits = AxisLimits {
    velocity_mm_s: 10.0,
    acceleration_mm_s2: 500.0,
    jerk_mm_s3: 100_000.0,
    position_min_mm: f64::NEG_INFINITY,
    position_max_mm: f64::INFINITY,
};
const DEFAULT_E_LIMITS: AxisLimits = AxisLimits {
    velocity_mm_s: 60.0,
    acceleration_mm_s2: 5000.0,
    jerk_mm_s3: 1_000_000.0,
    position_min_mm: f64::NEG_INFINITY,
    position_max_mm: f64::INFINITY,
};
const DEFAULT_SQUARE_CORNER_VELOCITY_MM_S: f64 = 5.0;

impl Profile {
    /// The embedded default profile: a plausible, uncalibrated printer
    /// ([`DEFAULT_PROFILE_JSON`]).
    pub fn default_profile() -> Profile {
        Profile::from_json_str(
            DEFAULT_PROFILE_JSON,
            Path::new("<embedded generic-printer.json>"),
        )
        .expect("the embedded default profile is valid")
    }

    /// The paper's printer (Section IV), embedded ([`PAPER_PROFILE_JSON`]).
    pub fn paper_profile() -> Profile {
        Profile::from_json_str(
            PAPER_PROFILE_JSON,
            Path::new("<embedded paper-3d-printer.json>"),
        )
        .expect("the embedded paper profile is valid")
    }

    /// Reads and validates a profile file.
    pub fn from_file(path: &Path) -> Result<Profile, ProfileError> {
        let text = std::fs::read_to_string(path).map_err(|source| ProfileError::Io {
            file: path.to_path_buf(),
            source,
        })?;
        Profile::from_json_str(&text, path)
    }

    /// Parses and validates profile JSON; `file` is used in error messages only.
    pub fn from_json_str(text: &str, file: &Path) -> Result<Profile, ProfileError> {
        let raw: serde_json::Value =
            serde_json::from_str(text).map_err(|e| ProfileError::Syntax {
                file: file.to_path_buf(),
                line: e.line(),
                column: e.column(),
                message: strip_serde_position(&e.to_string()),
            })?;
        Profile::from_value(raw).map_err(|e| ProfileError::Invalid {
            file: file.to_path_buf(),
            path: e.path,
            message: e.message,
        })
    }

    fn from_value(raw: serde_json::Value) -> Result<Profile, PathError> {
        let root = Node::root(&raw);
        let root = root.object()?;
        let name = root.req("name")?.string()?.to_owned();
        let sample_time_s = match root.opt("sample_time_s") {
            Some(n) => n.positive()?,
            None => 0.001,
        };
        if sample_time_s > 0.1 {
            return Err(root.req("sample_time_s")?.error(format!(
                "sample time {sample_time_s} s is longer than 0.1 s; give it in seconds"
            )));
        }
        let axes = root.req("axes")?.object()?;
        let x = motion_axis(&axes.req("x")?)?;
        let y = motion_axis(&axes.req("y")?)?;
        let z = match axes.opt("z") {
            Some(n) => limits(&n.object()?.req("limits")?)?,
            None => DEFAULT_Z_LIMITS,
        };
        let e = match axes.opt("e") {
            Some(n) => {
                let l = n.object()?.req("limits")?;
                let e = limits(&l)?;
                if e.has_travel_range() {
                    let o = l.object()?;
                    let key = if o.opt("position_min_mm").is_some() {
                        "position_min_mm"
                    } else {
                        "position_max_mm"
                    };
                    return Err(o
                        .req(key)?
                        .error("the extruder has no travel range; give it for x, y or z"));
                }
                e
            }
            None => DEFAULT_E_LIMITS,
        };
        let planner = match root.opt("planner") {
            Some(n) => planner(&n)?,
            None => planner_defaults(),
        };
        let firmware = match root.opt("firmware") {
            Some(n) => firmware(&n)?,
            None => firmware_defaults(),
        };
        let extruder = extruder(root.opt("extruder"), &e)?;
        Ok(Profile {
            name,
            sample_time_s,
            axes: Axes { x, y, z, e },
            planner,
            firmware,
            extruder,
            raw,
        })
    }

    /// Where effect `i` of axis `axis` (0 = x, 1 = y) came from, as its `source` says:
    /// `{"recording": FILE, "channel": "pos"|"acc"|"pos+acc"}` (written by `diagnose
    /// --write-profile`), `{"published": TEXT}`, `{"calibration": TEXT}`; none given: typed
    /// in.
    pub fn effect_source(&self, axis: usize, i: usize) -> EffectSource {
        let name = ["x", "y"][axis.min(1)];
        let Some(src) = self
            .raw
            .pointer(&format!("/axes/{name}/effects/{i}/source"))
        else {
            return EffectSource::TypedIn;
        };
        let text = |k: &str| src.get(k).and_then(|v| v.as_str()).map(str::to_owned);
        if let Some(t) = text("published") {
            return EffectSource::Published(t);
        }
        if let Some(t) = text("calibration") {
            return EffectSource::Calibration(t);
        }
        match (text("recording"), text("channel")) {
            (Some(r), Some(c)) if c.contains("pos") => EffectSource::Position(r),
            (Some(r), _) => EffectSource::Acceleration(r),
            _ => EffectSource::TypedIn,
        }
    }

    /// This profile with only the effects whose static forces a measurement could see
    /// (a position channel, a calibration, a publication: [`EffectSource::sees_static`]) —
    /// what the controllers compensate by default — and the ones left out, as
    /// `axis: effect (source)`.
    pub fn with_observable_effects(&self) -> (Profile, Vec<String>) {
        let mut p = self.clone();
        let mut dropped = Vec::new();
        for (a, axis) in [&mut p.axes.x, &mut p.axes.y].into_iter().enumerate() {
            let mut kept = Vec::new();
            for (i, e) in axis.effects.iter().enumerate() {
                let src = self.effect_source(a, i);
                if src.sees_static() {
                    kept.push(*e);
                } else {
                    dropped.push(format!(
                        "{}: {} ({})",
                        ["x", "y"][a],
                        e.name(),
                        src.describe()
                    ));
                }
            }
            axis.effects = kept;
        }
        (p, dropped)
    }

    /// The effects kept by [`Profile::with_observable_effects`] in words, grouped by
    /// source: `x: cable_stiffness, y: cable_stiffness (published: …)`; empty if none.
    pub fn observable_effects(&self) -> String {
        let mut groups: Vec<(String, Vec<String>)> = Vec::new();
        for (a, axis) in [&self.axes.x, &self.axes.y].into_iter().enumerate() {
            for (i, e) in axis.effects.iter().enumerate() {
                let src = self.effect_source(a, i);
                if !src.sees_static() {
                    continue;
                }
                let what = format!("{}: {}", ["x", "y"][a], e.name());
                match groups.iter_mut().find(|g| g.0 == src.describe()) {
                    Some(g) => g.1.push(what),
                    None => groups.push((src.describe(), vec![what])),
                }
            }
        }
        groups
            .iter()
            .map(|(src, es)| format!("{} ({src})", es.join(", ")))
            .collect::<Vec<_>>()
            .join("; ")
    }

    /// The JSON of this profile with `effects` of x and y replaced by the ones held here
    /// (everything else as read).
    pub fn to_json_value(&self) -> serde_json::Value {
        let mut raw = self.raw.clone();
        for (name, axis) in [("x", &self.axes.x), ("y", &self.axes.y)] {
            if let Some(a) = raw.pointer_mut(&format!("/axes/{name}")) {
                if let Some(obj) = a.as_object_mut() {
                    obj.insert(
                        "effects".into(),
                        serde_json::Value::Array(
                            axis.effects.iter().map(Effect::to_json).collect(),
                        ),
                    );
                }
            }
        }
        raw
    }
}

fn strip_serde_position(message: &str) -> String {
    match message.rfind(" at line ") {
        Some(i) => message[..i].to_owned(),
        None => message.to_owned(),
    }
}

fn motion_axis(node: &Node) -> Result<MotionAxis, PathError> {
    let obj = node.object()?;
    let m = obj.req("model")?.object()?;
    let model = AxisModel {
        mass_kg: m.req("mass_kg")?.positive()?,
        damping_kg_s: m.req("damping_kg_s")?.non_negative()?,
        stiffness_kg_s2: m.req("stiffness_kg_s2")?.positive()?,
    };
    let limits = limits(&obj.req("limits")?)?;
    let effects = match obj.opt("effects") {
        Some(list) => list
            .array()?
            .into_iter()
            .map(|n| Effect::from_node(&n))
            .collect::<Result<Vec<_>, _>>()?,
        None => Vec::new(),
    };
    Ok(MotionAxis {
        model,
        limits,
        effects,
    })
}

fn limits(node: &Node) -> Result<AxisLimits, PathError> {
    let l = node.object()?;
    let position_min_mm = match l.opt("position_min_mm") {
        Some(n) => n.finite()?,
        None => f64::NEG_INFINITY,
    };
    let position_max_mm = match l.opt("position_max_mm") {
        Some(n) => n.finite()?,
        None => f64::INFINITY,
    };
    if position_max_mm <= position_min_mm {
        return Err(l.req("position_max_mm")?.error(format!(
            "position_max_mm {position_max_mm} must be above position_min_mm {position_min_mm}"
        )));
    }
    Ok(AxisLimits {
        velocity_mm_s: l.req("velocity_mm_s")?.positive()?,
        acceleration_mm_s2: l.req("acceleration_mm_s2")?.positive()?,
        jerk_mm_s3: l.req("jerk_mm_s3")?.positive()?,
        position_min_mm,
        position_max_mm,
    })
}

fn planner_defaults() -> PlannerSettings {
    PlannerSettings {
        square_corner_velocity_mm_s: Some(DEFAULT_SQUARE_CORNER_VELOCITY_MM_S),
        max_velocity_step_mm_s: None,
        extruder_corner_velocity_mm_s: 1.0,
        arc_tolerance_mm: 0.005,
        homing_velocity_mm_s: 50.0,
        home_position_mm: [0.0; 3],
        retract_length_mm: 0.8,
        retract_velocity_mm_s: 35.0,
        motion_law: MotionLaw::SCurve,
    }
}

fn planner(node: &Node) -> Result<PlannerSettings, PathError> {
    let p = node.object()?;
    let mut s = planner_defaults();
    let steps = match p.opt("max_velocity_step_mm_s") {
        Some(n) => {
            let o = n.object()?;
            let mut steps = [f64::INFINITY; 4];
            for (i, axis) in AXIS_NAMES.iter().enumerate() {
                if let Some(v) = o.opt(axis) {
                    steps[i] = v.positive()?;
                }
            }
            Some(steps)
        }
        None => None,
    };
    s.max_velocity_step_mm_s = steps;
    s.square_corner_velocity_mm_s = match p.opt("square_corner_velocity_mm_s") {
        Some(n) => Some(n.non_negative()?),
        // A profile with classic jerk only uses that rule alone, as Marlin does.
        None if steps.is_some() => None,
        None => Some(DEFAULT_SQUARE_CORNER_VELOCITY_MM_S),
    };
    if let Some(n) = p.opt("extruder_corner_velocity_mm_s") {
        s.extruder_corner_velocity_mm_s = n.positive()?;
    }
    if let Some(n) = p.opt("arc_tolerance_mm") {
        s.arc_tolerance_mm = n.positive()?;
    }
    if let Some(n) = p.opt("homing_velocity_mm_s") {
        s.homing_velocity_mm_s = n.positive()?;
    }
    if let Some(n) = p.opt("home_position_mm") {
        let o = n.object()?;
        for (i, axis) in ["x", "y", "z"].iter().enumerate() {
            if let Some(v) = o.opt(axis) {
                s.home_position_mm[i] = v.finite()?;
            }
        }
    }
    if let Some(n) = p.opt("motion_law") {
        s.motion_law = match n.string()? {
            "scurve" => MotionLaw::SCurve,
            "firmware" => MotionLaw::Firmware,
            other => {
                return Err(n.error(format!(
                    "unknown motion law '{other}' (expected scurve or firmware)"
                )))
            }
        };
    }
    if let Some(n) = p.opt("firmware_retract") {
        let o = n.object()?;
        if let Some(v) = o.opt("length_mm") {
            s.retract_length_mm = v.non_negative()?;
        }
        if let Some(v) = o.opt("velocity_mm_s") {
            s.retract_velocity_mm_s = v.positive()?;
        }
    }
    Ok(s)
}

fn firmware_defaults() -> FirmwareSettings {
    FirmwareSettings {
        flavor: Flavor::Marlin,
        max_segments_per_s: 1000.0,
        max_velocity_mm_s: None,
        max_acceleration_mm_s2: None,
        corner_velocity_mm_s: None,
        minimum_cruise_ratio: 0.5,
        block_buffer_size: 16,
        arc_resolution_mm: 1.0,
        max_bytes_per_s: 6144.0,
        burst_bytes: 1024.0,
        input_shaper: None,
    }
}

/// Klipper's defaults where the profile is silent, with the extruder's limits for the
/// extruder-only speed and acceleration (what the planner already uses for such moves).
fn extruder(node: Option<Node>, e: &AxisLimits) -> Result<ExtruderSettings, PathError> {
    let mut s = ExtruderSettings {
        nozzle_diameter_mm: 0.4,
        filament_diameter_mm: 1.75,
        max_extrude_cross_section_mm2: f64::NAN,
        max_extrude_only_distance_mm: 50.0,
        max_extrude_only_velocity_mm_s: e.velocity_mm_s,
        max_extrude_only_accel_mm_s2: e.acceleration_mm_s2,
    };
    if let Some(n) = node {
        let o = n.object()?;
        if let Some(v) = o.opt("nozzle_diameter_mm") {
            s.nozzle_diameter_mm = v.positive()?;
        }
        if let Some(v) = o.opt("filament_diameter_mm") {
            s.filament_diameter_mm = v.positive()?;
        }
        if let Some(v) = o.opt("max_extrude_cross_section_mm2") {
            s.max_extrude_cross_section_mm2 = v.positive()?;
        }
        if let Some(v) = o.opt("max_extrude_only_distance_mm") {
            s.max_extrude_only_distance_mm = v.non_negative()?;
        }
        if let Some(v) = o.opt("max_extrude_only_velocity_mm_s") {
            s.max_extrude_only_velocity_mm_s = v.positive()?;
        }
        if let Some(v) = o.opt("max_extrude_only_accel_mm_s2") {
            s.max_extrude_only_accel_mm_s2 = v.positive()?;
        }
    }
    if s.max_extrude_cross_section_mm2.is_nan() {
        s.max_extrude_cross_section_mm2 = 4.0 * s.nozzle_diameter_mm * s.nozzle_diameter_mm;
    }
    Ok(s)
}

fn firmware(node: &Node) -> Result<FirmwareSettings, PathError> {
    let f = node.object()?;
    let flavor = match f.opt("flavor") {
        Some(n) => match n.string()? {
            "marlin" => Flavor::Marlin,
            "klipper" => Flavor::Klipper,
            "reprap" | "reprapfirmware" => Flavor::RepRap,
            other => {
                return Err(n.error(format!(
                    "unknown firmware flavor '{other}' (expected marlin, klipper or reprap)"
                )))
            }
        },
        None => Flavor::Marlin,
    };
    let max_segments_per_s = match f.opt("max_segments_per_s") {
        Some(n) => n.positive()?,
        None => 1000.0,
    };
    let opt = |key: &str| f.opt(key).map(|n| n.positive()).transpose();
    let d = firmware_defaults();
    let minimum_cruise_ratio = match f.opt("minimum_cruise_ratio") {
        Some(n) => {
            let r = n.non_negative()?;
            if r >= 1.0 {
                return Err(n.error(format!("minimum_cruise_ratio must be below 1, got {r}")));
            }
            r
        }
        None => d.minimum_cruise_ratio,
    };
    let block_buffer_size = match f.opt("block_buffer_size") {
        Some(n) => {
            let b = n.positive()?;
            if b < 2.0 || b.fract() != 0.0 || b > 4096.0 {
                return Err(n.error(format!(
                    "block_buffer_size must be a whole number from 2 to 4096, got {b}"
                )));
            }
            b as usize
        }
        None => d.block_buffer_size,
    };
    Ok(FirmwareSettings {
        flavor,
        max_segments_per_s,
        max_velocity_mm_s: opt("max_velocity_mm_s")?,
        max_acceleration_mm_s2: opt("max_acceleration_mm_s2")?,
        corner_velocity_mm_s: opt("corner_velocity_mm_s")?,
        minimum_cruise_ratio,
        block_buffer_size,
        arc_resolution_mm: opt("arc_resolution_mm")?.unwrap_or(d.arc_resolution_mm),
        max_bytes_per_s: opt("max_bytes_per_s")?.unwrap_or(d.max_bytes_per_s),
        burst_bytes: opt("burst_bytes")?.unwrap_or(d.burst_bytes),
        input_shaper: f
            .opt("input_shaper")
            .map(|n| input_shaper(&n))
            .transpose()?,
    })
}

/// `firmware.input_shaper`: per axis `{type, frequency_hz, damping_ratio}`.
fn input_shaper(node: &Node) -> Result<[Option<FirmwareShaper>; 2], PathError> {
    let o = node.object()?;
    if let Some(k) = o.keys().find(|k| !["x", "y"].contains(&k.as_str())) {
        return Err(o.req(k)?.error(format!(
            "unknown axis '{k}' (the input shaper is given for x and y)"
        )));
    }
    let axis = |name: &str| -> Result<Option<FirmwareShaper>, PathError> {
        let Some(n) = o.opt(name) else {
            return Ok(None);
        };
        let a = n.object()?;
        let t = a.req("type")?;
        let kind = t.string()?.trim().to_ascii_lowercase().replace('-', "_");
        if !SHAPER_NAMES.contains(&kind.as_str()) {
            return Err(t.error(format!(
                "unknown input shaper '{kind}' (expected one of {})",
                SHAPER_NAMES.join(", ")
            )));
        }
        let frequency_hz = a.req("frequency_hz")?.positive()?;
        let damping_ratio = match a.opt("damping_ratio") {
            Some(d) => {
                let z = d.non_negative()?;
                if z >= 1.0 {
                    return Err(d.error(format!("damping ratio must be below 1, got {z}")));
                }
                z
            }
            None => DEFAULT_SHAPER_DAMPING_RATIO,
        };
        Ok(Some(FirmwareShaper {
            kind,
            frequency_hz,
            damping_ratio,
        }))
    };
    Ok([axis("x")?, axis("y")?])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Profile, ProfileError> {
        Profile::from_json_str(text, Path::new("p.json"))
    }

    fn default_with(edit: impl FnOnce(&mut serde_json::Value)) -> String {
        let mut v: serde_json::Value = serde_json::from_str(DEFAULT_PROFILE_JSON).unwrap();
        edit(&mut v);
        v.to_string()
    }

    #[test]
    fn default_profile_is_a_plausible_uncalibrated_printer() {
        let p = Profile::default_profile();
        assert_eq!(p.name, "generic-printer");
        assert_eq!(p.sample_time_s, 0.001);
        // Ringing inside the 35-60 Hz accelerometers usually find, damping 5-10 %.
        let (x, y) = (&p.axes.x, &p.axes.y);
        assert!((x.model.natural_frequency_hz() - 50.0).abs() < 0.01);
        assert!((y.model.natural_frequency_hz() - 40.0).abs() < 0.01);
        for axis in [x, y] {
            let zeta = axis.model.damping_ratio();
            assert!((zeta - 0.07).abs() < 1e-3, "{zeta}");
            // A mid-range printer's limits, planned with S-curves, and no travel range:
            // no file is refused for its extent.
            assert_eq!(axis.limits.velocity_mm_s, 250.0);
            assert_eq!(axis.limits.acceleration_mm_s2, 3000.0);
            assert_eq!(axis.limits.jerk_mm_s3, 1e6);
            assert!(!axis.limits.has_travel_range());
            // Only measured physics is shipped: no published measurement gives forces
            // for a printer like this, so it has none.
            assert!(axis.effects.is_empty(), "{:?}", axis.effects);
        }

        assert_eq!(p.planner.motion_law, MotionLaw::SCurve);
        assert!(!p.axes.z.has_travel_range());
    }

    #[test]
    fn paper_profile_is_the_papers_printer() {
        let p = Profile::paper_profile();
        assert_eq!(p.name, "paper-3d-printer");
        for axis in [&p.axes.x, &p.axes.y] {
            assert_eq!(axis.model.mass_kg, 1.0);
            assert_eq!(axis.model.damping_kg_s, 15.7);
            assert_eq!(axis.model.stiffness_kg_s2, 24674.0);
            assert!((axis.model.natural_frequency_hz() - 25.0).abs() < 0.01);
            assert!((axis.model.damping_ratio() - 0.05).abs() < 1e-3);
            assert_eq!(axis.limits.velocity_mm_s, 80.0);
            assert_eq!(axis.limits.acceleration_mm_s2, 8000.0);
            assert_eq!(axis.limits.jerk_mm_s3, 1e6);
            assert_eq!(
                axis.effects,
                vec![
                    Effect::QuadraticDrag { coefficient: 0.1 },
                    Effect::CableStiffness { coefficient: 1.0 }
                ]
            );
        }
        assert_eq!(p.sample_time_s, 0.001);
    }

    #[test]
    fn bundled_profiles_are_valid() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("machine-profiles");
        let mut n = 0;
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "json") {
                Profile::from_file(&path).unwrap();
                n += 1;
            }
        }
        assert!(n >= 3);
    }

    #[test]
    fn negative_mass_names_the_path() {
        let text = default_with(|v| v["axes"]["x"]["model"]["mass_kg"] = (-1.0).into());
        let err = parse(&text).unwrap_err().to_string();
        assert_eq!(
            err,
            "p.json: axes.x.model.mass_kg: must be positive, got -1"
        );
    }

    #[test]
    fn missing_key_names_the_path() {
        let text = default_with(|v| {
            v["axes"]["y"]["limits"]
                .as_object_mut()
                .unwrap()
                .remove("jerk_mm_s3");
        });
        let err = parse(&text).unwrap_err().to_string();
        assert_eq!(
            err,
            "p.json: axes.y.limits: missing required key 'jerk_mm_s3'"
        );
    }

    #[test]
    fn unknown_effect_names_the_path() {
        let text = default_with(|v| {
            v["axes"]["x"]["effects"] = serde_json::json!([
                {"effect": "coulomb_friction", "parameters": {"force": 100.0}},
                {"effect": "magic", "parameters": {}}
            ])
        });
        let err = parse(&text).unwrap_err().to_string();
        assert!(
            err.starts_with("p.json: axes.x.effects[1].effect: unknown effect 'magic'"),
            "{err}"
        );
    }

    #[test]
    fn wrong_type_names_the_path() {
        let text = default_with(|v| v["axes"]["x"]["model"]["stiffness_kg_s2"] = "stiff".into());
        let err = parse(&text).unwrap_err().to_string();
        assert_eq!(
            err,
            "p.json: axes.x.model.stiffness_kg_s2: expected a number, got a string"
        );
    }

    #[test]
    fn out_of_range_number_is_a_syntax_error_with_position() {
        let err = parse("{\"name\": 1e999}").unwrap_err().to_string();
        assert!(err.starts_with("p.json:1:"), "{err}");
        assert!(err.contains("number out of range"), "{err}");
    }

    #[test]
    fn extra_keys_are_kept() {
        let text = default_with(|v| v["calibrated_on"] = "2026-12-01".into());
        let p = parse(&text).unwrap();
        assert_eq!(p.raw["calibrated_on"], "2026-12-01");
        assert_eq!(p.to_json_value()["calibrated_on"], "2026-12-01");
    }

    #[test]
    fn effects_round_trip_through_json() {
        let p = Profile::default_profile();
        let v = p.to_json_value();
        let back = Profile::from_json_str(&v.to_string(), Path::new("p.json")).unwrap();
        assert_eq!(back.axes, p.axes);
    }
}
