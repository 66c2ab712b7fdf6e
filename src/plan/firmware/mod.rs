//! The firmware's own motion laws: how Klipper and Marlin really run a file (constant
//! acceleration, their junction rules and look-ahead), for the report's re-plan of a
//! shaped file, for `plan` when the profile asks for it (`planner.motion_law: "firmware"`),
//! and as the reference the shaper follows then.
//!
//! [`Planner`] puts the project's S-curve look-ahead and the two firmware planners behind
//! one interface: blocks in, plan items out to a sink.
//!
//! # References
//! Klipper `klippy/toolhead.py`, `klippy/extras/motion_queuing.py`,
//! `klippy/kinematics/extruder.py`; Marlin `src/module/planner.cpp`.

pub mod klipper;
pub mod marlin;

use super::{Block, FirmwareLimits, ItemSink, Lookahead, PlanError, StopReason};
use crate::profile::{Flavor, MotionLaw, Profile};
pub use klipper::{HostStats, HostTiming, KlipperConfig, KlipperPlanner};
pub use marlin::MarlinPlanner;

/// Which planner runs a file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Law {
    /// The project's jerk-limited S-curves.
    SCurve,
    /// Klipper's, with the given host timing.
    Klipper(HostTiming),
    /// Marlin's (RepRapFirmware is planned as Marlin: trapezoids and a block buffer).
    Marlin,
}

impl Law {
    /// The law a profile plans files with (`planner.motion_law`), reference timing.
    pub fn of_profile(p: &Profile) -> Law {
        match p.planner.motion_law {
            MotionLaw::SCurve => Law::SCurve,
            MotionLaw::Firmware => Law::firmware(p, HostTiming::Ideal),
        }
    }

    /// The firmware of a profile (`firmware.flavor`).
    pub fn firmware(p: &Profile, host: HostTiming) -> Law {
        match p.firmware.flavor {
            Flavor::Klipper => Law::Klipper(host),
            Flavor::Marlin | Flavor::RepRap => Law::Marlin,
        }
    }

    /// Name for reports.
    pub fn name(&self) -> &'static str {
        match self {
            Law::SCurve => "scurve",
            Law::Klipper(HostTiming::Ideal) => "klipper",
            Law::Klipper(HostTiming::Batch) => "klipper-batch",
            Law::Marlin => "marlin",
        }
    }
}

/// One of the planners, with its sink.
#[allow(clippy::large_enum_variant)]
pub enum Planner<S> {
    /// S-curves.
    SCurve(Lookahead<S>),
    /// Klipper.
    Klipper(KlipperPlanner<S>),
    /// Marlin.
    Marlin(MarlinPlanner<S>),
}

impl<S: ItemSink> Planner<S> {
    /// A planner of `law` for a profile.
    pub fn new(law: Law, profile: &Profile, sink: S) -> Planner<S> {
        let limits = FirmwareLimits::from_profile(profile);
        match law {
            Law::SCurve => Planner::SCurve(Lookahead::new(sink)),
            Law::Klipper(host) => Planner::Klipper(KlipperPlanner::new(
                limits,
                KlipperConfig::from_profile(profile, host),
                sink,
            )),
            Law::Marlin => Planner::Marlin(MarlinPlanner::new(
                limits,
                profile.firmware.block_buffer_size,
                profile.planner.extruder_corner_velocity_mm_s,
                sink,
            )),
        }
    }

    /// Takes one block.
    pub fn push(&mut self, block: Block) -> Result<(), PlanError> {
        match self {
            Planner::SCurve(la) => la.push(block),
            Planner::Klipper(k) => match block {
                Block::Move(mv) => k.push_move(mv),
                Block::Dwell { seconds, line } => k.dwell(seconds, line),
                Block::Stop { line, reason } => k.stop(line, reason),
                Block::Limits(l) => {
                    k.set_limits(l);
                    Ok(())
                }
            },
            Planner::Marlin(m) => match block {
                Block::Move(mv) => m.push_move(mv),
                Block::Dwell { seconds, line } => m.dwell(seconds, line),
                Block::Stop { line, reason } => m.stop(line, reason),
                Block::Limits(l) => {
                    m.set_limits(l);
                    Ok(())
                }
            },
        }
    }

    /// The input has been read up to byte `bytes` (the Klipper batch host's reads).
    pub fn bytes_read(&mut self, bytes: u64) -> Result<(), PlanError> {
        match self {
            Planner::Klipper(k) => k.bytes_read(bytes),
            _ => Ok(()),
        }
    }

    /// Comes to rest and releases everything, then a stop item.
    pub fn stop(&mut self, line: u64, reason: StopReason) -> Result<(), PlanError> {
        match self {
            Planner::SCurve(la) => la.stop(line, reason),
            Planner::Klipper(k) => k.stop(line, reason),
            Planner::Marlin(m) => m.stop(line, reason),
        }
    }

    /// End of everything released (s).
    pub fn clock_s(&self) -> f64 {
        match self {
            Planner::SCurve(la) => la.clock_s(),
            Planner::Klipper(k) => k.clock_s(),
            Planner::Marlin(m) => m.clock_s(),
        }
    }

    /// What Klipper's host did (batch timing), if this is Klipper.
    pub fn host_stats(&self) -> Option<HostStats> {
        match self {
            Planner::Klipper(k) => Some(k.host_stats()),
            _ => None,
        }
    }

    /// The sink.
    pub fn sink_mut(&mut self) -> &mut S {
        match self {
            Planner::SCurve(la) => la.sink_mut(),
            Planner::Klipper(k) => k.sink_mut(),
            Planner::Marlin(m) => m.sink_mut(),
        }
    }

    /// Takes the sink out.
    pub fn into_sink(self) -> S {
        match self {
            Planner::SCurve(la) => la.into_sink(),
            Planner::Klipper(k) => k.into_sink(),
            Planner::Marlin(m) => m.into_sink(),
        }
    }
}
