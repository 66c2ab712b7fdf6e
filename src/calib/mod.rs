//! Calibration: the motion program that identifies a printer's axes (`calibrate gen`) and
//! the identification of each axis from an accelerometer (or position) recording of it
//! (`calibrate fit`).
//!
//! Data flow: recording (CONTRACTS §4, or a Klipper raw accelerometer file) → per-axis
//! command and measured channel on one uniform clock → initial guess from the measured
//! frequency response (H1, Welch) → time-domain output-error fit ([`fit`]) → report.

pub mod autotune;
pub mod data;
pub mod fit;
pub mod gen;
pub mod run;
pub mod spectrum;
pub mod synth;
