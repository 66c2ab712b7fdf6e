//! # hfbf-gcode
//!
//! Makes 3D printers print more accurately by pre-shaping the x/y motion in their G-code
//! with a hybrid filtered B-spline (FBF) feedforward controller (Chou, Duan & Okwudire).
//!
//! The pipeline, one stage per module, data flowing one way:
//!
//! 1. [`gcode`] reads lines exactly and lexes them (commands, words, spans, checksums);
//! 2. [`plan`] interprets them (modes, offsets, limit commands), linearises arcs, runs the
//!    look-ahead with a junction rule and jerk-limited S-curve profiles, and samples the
//!    motion every Ts;
//! 3. `model` (axis models, virtual printer) and `control` (filtered B-splines, hybrid
//!    FBF, input shapers) shape each axis; *(later issues)*
//! 4. `emit` writes the shaped G-code and [`report`] the error report.
//!
//! [`profile`] holds the machine description every stage reads. Only `cli` prints.

pub mod calib;
pub mod cli;
pub mod control;
pub mod diag;
pub mod gcode;
pub mod io;
pub mod model;
pub mod num;
pub mod plan;
pub mod profile;
pub mod report;
pub mod shape;
pub mod verify;
