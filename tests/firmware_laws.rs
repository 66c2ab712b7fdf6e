//! The firmware motion laws against the firmware itself: Klipper's planner and batch-mode
//! host emulated here give the print times and look-ahead stalls that real Klipper
//! (current master, `klippy.py printer.cfg -i FILE -o /dev/null -d out/klipper.dict`)
//! measured on the same files.
//!
//! The measured figures were taken with the printer of `tests/data/profiles/
//! klipper-batch-test.json` (a cartesian printer with max_velocity 800, max_accel 20000,
//! square_corner_velocity 5, Klipper's default extruder limits), each file prepared as
//! a batch run needs it: a first line `SET_KINEMATIC_POSITION X=0 Y=0 Z=0` (homed without
//! homing) and every `G28` turned into a comment (`common::prepare_for_batch`). Klipper's "move
//! span" is the time from the start of the first move to the end of the last.
//! `tests/klipper_batch.rs` re-measures them when a Klipper clone is at hand.

mod common;

use std::path::Path;

use hfbf_gcode::plan::{self, firmware::HostTiming, Law, Sample};
use hfbf_gcode::profile::Profile;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn batch_profile() -> Profile {
    Profile::from_file(&root().join("tests/data/profiles/klipper-batch-test.json")).unwrap()
}

fn klipper_batch(gcode: &str) -> plan::PlanSummary {
    let p = batch_profile();
    plan::plan_reader_with(
        gcode.as_bytes(),
        &p,
        Law::firmware(&p, HostTiming::Batch),
        |_: &Sample| Ok(()),
    )
    .unwrap()
}

fn close(ours: f64, klipper: f64) -> bool {
    (ours - klipper).abs() <= 1e-9 * klipper.max(1.0)
}

#[test]
fn the_cube_takes_as_long_as_in_klipper() {
    // Klipper: move span 834.6049615691667 s, 230 full stops (before every retraction and
    // unretraction, and one reversal), no runout.
    let text = std::fs::read_to_string(root().join("gcode-samples/cube.gcode")).unwrap();
    let s = klipper_batch(&common::prepare_for_batch(&text));
    assert!(
        close(s.duration_s, 834.604_961_569_166_7),
        "{}",
        s.duration_s
    );
    let host = s.firmware_host.unwrap();
    assert_eq!(host.runout_flushes, 0);
    // Ours counts the final stop too.
    assert_eq!(host.full_stops, 231);
}

#[test]
fn an_orcaslicer_file_with_arcs_and_limit_commands_takes_as_long_as_in_klipper() {
    // 4057 G2/G3 arcs (cut into chords exactly as Klipper's gcode_arcs, including its
    // rounding: Orca's `G3 Z.8 I.044 J-1.216 P1` spiral lifts become one z move),
    // SET_VELOCITY_LIMIT ACCEL/SQUARE_CORNER_VELOCITY changes on every feature.
    // Klipper: move span 5439.347656754632 s, one runout (in the comment block at the end).
    let path = common::real_gcode_files()
        .into_iter()
        .find(|p| p.to_string_lossy().contains("orcaslicer"))
        .unwrap();
    let text = std::fs::read_to_string(path).unwrap();
    let s = klipper_batch(&common::prepare_for_batch(&text));
    assert!(
        close(s.duration_s, 5_439.347_656_754_632),
        "{}",
        s.duration_s
    );
}

#[test]
fn a_dense_stream_stalls_as_in_klipper_and_a_sparser_one_does_not() {
    // 3 ms lines (37 bytes each, 12 kB per second of print): 4096-byte reads commit too
    // little motion, the look-ahead runs dry. Klipper: 12.806533332454181 s, 5 runouts
    // with 0.9498 s at rest; 5 ms lines: 11.828335240789814 s, none.
    let s = klipper_batch(&common::prepare_for_batch(&common::synthetic_stream(
        3, 8.0,
    )));
    assert!(
        close(s.duration_s, 12.806_533_332_454_181),
        "{}",
        s.duration_s
    );
    let h = s.firmware_host.unwrap();
    assert_eq!(h.runout_flushes, 5);
    assert!(
        (h.stall_time_s - 0.949_812_183_704_377_6).abs() < 1e-9,
        "{h:?}"
    );
    let s = klipper_batch(&common::prepare_for_batch(&common::synthetic_stream(
        5, 8.0,
    )));
    assert!(
        close(s.duration_s, 11.828_335_240_789_814),
        "{}",
        s.duration_s
    );
    assert_eq!(s.firmware_host.unwrap().runout_flushes, 0);
}

#[test]
fn the_ideal_host_never_stalls() {
    let p = batch_profile();
    let s = plan::plan_reader_with(
        common::prepare_for_batch(&common::synthetic_stream(3, 8.0)).as_bytes(),
        &p,
        Law::firmware(&p, HostTiming::Ideal),
        |_: &Sample| Ok(()),
    )
    .unwrap();
    // The motion alone: shorter than the batch run without its 0.95 s at rest (each runout
    // also cost a stop and a new start).
    assert_eq!(s.firmware_host.unwrap().runout_flushes, 0);
    assert!(s.duration_s < 12.806_533_332_454_181 - 0.949_812_183_704_377_6);
    assert!(s.duration_s > 11.0, "{}", s.duration_s);
}
