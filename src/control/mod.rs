//! Per-axis feedforward controllers: the input shapers printers use today, standard
//! limited-preview filtered B-splines (LPFBS), and the hybrid FBF of the paper — designed
//! through the firmware's own shaper when it stays on (`chain`).

pub mod chain;
pub mod fbs;
pub mod hybrid;
pub mod paper;
pub mod settings;
pub mod shaper;
pub mod stream;
pub mod track;
