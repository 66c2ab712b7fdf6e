//! The JSON summary of a plan (CONTRACTS §6 `plan --json`): duration, moves, segment
//! counts, per-axis peaks taken from the planned profiles (exact, not finite differences),
//! the largest velocity step at corners, stops, and what was not interpreted.

use std::collections::BTreeMap;

use serde::Serialize;

use super::{InterpreterStats, MoveKind, PlanItem};
use crate::profile::{Profile, AXIS_NAMES};

/// Peak kinematics of one axis.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct AxisPeaks {
    /// Largest |velocity| within moves (mm/s).
    pub velocity_mm_s: f64,
    /// Largest |acceleration| within moves (mm/s²).
    pub acceleration_mm_s2: f64,
    /// Largest |jerk| within moves (mm/s³).
    pub jerk_mm_s3: f64,
    /// Largest velocity step at a corner (mm/s), bounded by the junction rule.
    pub corner_velocity_step_mm_s: f64,
}

/// Segment counts.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SegmentCounts {
    /// Straight moves planned.
    pub total: u64,
    /// Of which chords of arcs.
    pub arc_chords: u64,
    /// x/y/z moves without extrusion.
    pub travel: u64,
    /// x/y/z moves with extrusion.
    pub print: u64,
    /// Extruder-only moves.
    pub extrude_only: u64,
    /// Homing moves.
    pub homing: u64,
}

/// What `plan --json` prints.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct PlanSummary {
    /// Profile name.
    pub profile: String,
    /// Planned print time (s).
    pub duration_s: f64,
    /// G-code motion commands that moved.
    pub moves: u64,
    /// Straight segments by kind.
    pub segments: SegmentCounts,
    /// `G2`/`G3` commands.
    pub arcs: u64,
    /// Samples produced (0 when not sampled).
    pub samples: u64,
    /// Sample time (s).
    pub sample_time_s: f64,
    /// Lines read.
    pub lines: u64,
    /// Bytes read.
    pub bytes: u64,
    /// Peaks per axis (`x`, `y`, `z`, `e`).
    pub peaks: BTreeMap<String, AxisPeaks>,
    /// Path distance travelled without extrusion (mm).
    pub travel_distance_mm: f64,
    /// Path distance travelled while extruding (mm).
    pub print_distance_mm: f64,
    /// Net extruder motion (mm).
    pub extruded_mm: f64,
    /// Times the machine came to rest, by reason.
    pub stops: BTreeMap<String, u64>,
    /// Programmed dwell time (s).
    pub dwell_s: f64,
    /// Slicer named in the file.
    pub slicer: Option<String>,
    /// The slicer's own print-time estimate (s).
    pub slicer_estimate_s: Option<f64>,
    /// Commands passed through without interpretation, by name.
    pub unknown_commands: BTreeMap<String, u64>,
    /// Human-readable warnings.
    pub warnings: Vec<String>,
    /// The motion law planned with (`scurve`, `klipper`, `klipper-batch`, `marlin`).
    pub motion_law: &'static str,
    /// What Klipper's host did, when planned with Klipper's batch timing.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub firmware_host: Option<super::firmware::HostStats>,
    #[serde(skip)]
    peaks_arr: [AxisPeaks; 4],
    #[serde(skip)]
    last_velocity: [f64; 4],
}

impl PlanSummary {
    /// An empty summary for `profile`.
    pub fn new(profile: &Profile) -> Self {
        PlanSummary {
            profile: profile.name.clone(),
            sample_time_s: profile.sample_time_s,
            ..Default::default()
        }
    }

    /// Accounts for one plan item.
    pub fn observe(&mut self, item: &PlanItem) {
        match item {
            PlanItem::Move(pm) => {
                let mv = &pm.mv;
                let c = &pm.curve;
                let r = mv.axis_ratios();
                for (i, &r_i) in r.iter().enumerate() {
                    let ri = r_i.abs();
                    let p = &mut self.peaks_arr[i];
                    p.velocity_mm_s = p
                        .velocity_mm_s
                        .max(c.v_peak.max(c.v_entry).max(c.v_exit) * ri);
                    p.acceleration_mm_s2 = p.acceleration_mm_s2.max(c.a_peak * ri);
                    p.jerk_mm_s3 = p.jerk_mm_s3.max(c.j_peak * ri);
                    let step = (c.v_entry * r_i - self.last_velocity[i]).abs();
                    p.corner_velocity_step_mm_s = p.corner_velocity_step_mm_s.max(step);
                    self.last_velocity[i] = c.v_exit * r_i;
                }
                self.duration_s = pm.t_start_s + c.duration_s;
                self.segments.total += 1;
                if mv.arc {
                    self.segments.arc_chords += 1;
                }
                match mv.kind {
                    MoveKind::Travel => {
                        self.segments.travel += 1;
                        self.travel_distance_mm += mv.length_mm;
                    }
                    MoveKind::Print => {
                        self.segments.print += 1;
                        self.print_distance_mm += mv.length_mm;
                    }
                    MoveKind::Extrude => self.segments.extrude_only += 1,
                    MoveKind::Homing => {
                        self.segments.homing += 1;
                        self.travel_distance_mm += mv.length_mm;
                    }
                }
                self.extruded_mm += mv.end[3] - mv.start[3];
            }
            PlanItem::Dwell {
                t_s, duration_s, ..
            } => {
                self.duration_s = t_s + duration_s;
                self.last_velocity = [0.0; 4];
            }
            PlanItem::Stop { t_s, .. } => {
                self.duration_s = self.duration_s.max(*t_s);
                self.last_velocity = [0.0; 4];
            }
        }
    }

    /// Adds the interpreter's counts.
    pub fn finish(&mut self, stats: &InterpreterStats, bytes: u64) {
        for (i, name) in AXIS_NAMES.iter().enumerate() {
            self.peaks.insert((*name).to_owned(), self.peaks_arr[i]);
        }
        self.moves = stats.motion_commands;
        self.arcs = stats.arcs;
        self.lines = stats.lines;
        self.bytes = bytes;
        self.dwell_s = stats.dwell_s;
        self.stops = stats
            .stops
            .iter()
            .map(|(k, v)| ((*k).to_owned(), *v))
            .collect();
        self.slicer = stats.slicer.slicer.clone();
        self.slicer_estimate_s = stats.slicer.estimated_time_s;
        self.unknown_commands = stats.unknown.clone();
        if !stats.unknown.is_empty() {
            let total: u64 = stats.unknown.values().sum();
            let list: Vec<String> = stats
                .unknown
                .iter()
                .map(|(k, v)| {
                    if *v > 1 {
                        format!("{k} ×{v}")
                    } else {
                        k.clone()
                    }
                })
                .collect();
            self.warnings.push(format!(
                "{total} command(s) passed through without interpretation: {}; unknown G-codes and macros are planned as full stops, their own motion is not modelled",
                list.join(", ")
            ));
        }
        if !stats.unreadable_args.is_empty() {
            let list: Vec<String> = stats
                .unreadable_args
                .iter()
                .map(|(k, v)| format!("{k} ×{v}"))
                .collect();
            self.warnings.push(format!(
                "arguments not readable as words, passed through untouched: {}",
                list.join(", ")
            ));
        }
    }
}
