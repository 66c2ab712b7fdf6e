//! `diagnose`: model-mismatch discovery (CONTRACTS §6). The recording's command is run
//! through the profile's virtual printer and compared with each measured channel; where
//! the residual exceeds the sensor noise, every effect of the vocabulary (CONTRACTS §3) is
//! fitted as an explanation by grey-box least squares on the full nonlinear simulator,
//! chosen by held-out validation and an information criterion, and the ones that pass are
//! reported most important first, with where the mismatch lives and what it means.
//!
//! Data flow: [`load`] (recording, or Klipper log + printed G-code → [`DiagData`]) →
//! [`engine`] (per axis: simulate, noise floor, candidates, selection) → [`locate`]
//! (mismatch windows and their shared condition) → [`explain`] (plain text) → the report.

pub mod engine;
pub mod explain;
pub mod load;
pub mod locate;
pub mod synth;

use serde::Serialize;

pub use crate::calib::fit::Channel;
use crate::profile::{Effect, Profile};

/// A measured channel of one axis.
#[derive(Debug, Clone)]
pub struct Recorded {
    /// Position (mm) or acceleration (mm/s²).
    pub channel: Channel,
    /// One value per sample.
    pub values: Vec<f64>,
}

/// A recording on a uniform clock, ready to diagnose.
#[derive(Debug, Clone)]
pub struct DiagData {
    /// The file (for messages).
    pub file: String,
    /// Sample time (s).
    pub ts_s: f64,
    /// Time of the first sample on the recording's clock (s).
    pub t0_s: f64,
    /// Commanded x and y (mm) at every sample (an axis without a command column holds 0).
    pub cmd_mm: [Vec<f64>; 2],
    /// Whether each axis has a command.
    pub has_cmd: [bool; 2],
    /// The measured channel per axis, where there is one.
    pub meas: [Option<Recorded>; 2],
    /// The command's clock was aligned to the measurement from the data (a Klipper raw
    /// file): a constant delay is then part of that offset and cannot be told apart.
    pub clock_from_data: bool,
    /// Where the command came from.
    pub command: String,
}

impl DiagData {
    /// Number of samples.
    pub fn len(&self) -> usize {
        self.cmd_mm[0].len()
    }

    /// Whether there are no samples.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A time window where the residual concentrates.
#[derive(Debug, Clone, Serialize)]
pub struct MismatchWindow {
    /// Start and end on the recording's clock (s).
    pub t_start: f64,
    /// See `t_start`.
    pub t_end: f64,
    /// Share of the mismatch energy inside the window (0–1).
    pub residual_share: f64,
    /// What the motion does there, in words.
    pub condition: String,
    /// The same as tags: `velocity_reversal`, `start_stop`, `high_speed`, `high_acceleration`,
    /// `far_from_origin`, `other_axis_moving`, `frequency_band`.
    pub conditions: Vec<&'static str>,
}

/// One named, fitted effect.
#[derive(Debug, Clone, Serialize)]
pub struct Finding {
    /// Vocabulary name (CONTRACTS §3).
    pub effect: &'static str,
    /// Its parameters as a profile writes them.
    pub parameters: serde_json::Value,
    /// Residual RMS on the fitted samples with this and the earlier findings.
    pub residual_rms_after: f64,
    /// Residual RMS on the held-out samples before this finding (with the earlier ones).
    pub validation_rms_before: f64,
    /// Residual RMS on the held-out samples with this finding added.
    pub validation_rms_after: f64,
    /// One or two plain sentences.
    pub explanation: String,
    /// RMS of this effect's contribution to the channel (channel units).
    pub contribution_rms: f64,
    /// Information-criterion gain (BIC, nats) over the model without it.
    pub bic_gain: f64,
    /// The effect as a profile entry.
    #[serde(skip)]
    pub as_effect: Effect,
}

/// A candidate that was tried and not accepted, with why (for the report's readers).
#[derive(Debug, Clone, Serialize)]
pub struct Rejected {
    /// Vocabulary name.
    pub effect: &'static str,
    /// Why it was not accepted.
    pub reason: String,
}

/// The diagnosis of one axis.
#[derive(Debug, Clone, Serialize)]
pub struct AxisDiagnosis {
    /// `"x"` or `"y"`.
    #[serde(skip)]
    pub axis: &'static str,
    /// `"pos"` or `"acc"`.
    pub channel: &'static str,
    /// Residual RMS of the profile (sensor bias removed), all compared samples.
    pub residual_rms_before: f64,
    /// Residual RMS with every finding (all compared samples).
    pub residual_rms_after: f64,
    /// Sensor noise floor estimated from the data alone (channel units).
    pub noise_rms: f64,
    /// Constant sensor bias removed (channel units).
    pub sensor_bias: f64,
    /// Where the mismatch lives.
    pub mismatch_windows: Vec<MismatchWindow>,
    /// The condition most of the mismatch shares, in words.
    pub shared_condition: String,
    /// Most important first; empty when the profile explains the recording to the noise.
    pub findings: Vec<Finding>,
    /// Candidates tested in the last round and why each was not taken.
    pub rejected: Vec<Rejected>,
    /// Samples compared, fitted and held out.
    pub samples: [usize; 3],
    /// Signals for the plots (not in the JSON).
    #[serde(skip)]
    pub plot: PlotSignals,
}

/// What the HTML page plots for an axis.
#[derive(Debug, Clone, Default)]
pub struct PlotSignals {
    /// Recording-clock times (s) of every sample.
    pub t_s: Vec<f64>,
    /// Measured channel, bias removed.
    pub measured: Vec<f64>,
    /// The profile's simulation.
    pub before: Vec<f64>,
    /// With the findings.
    pub after: Vec<f64>,
    /// Whether each sample was compared.
    pub used: Vec<bool>,
}

/// The diagnosis of a recording.
#[derive(Debug, Clone, Serialize)]
pub struct Diagnosis {
    /// The recording.
    pub recording: String,
    /// Where the command came from.
    pub command: String,
    /// Sample rate (Hz) and the first sample's time (s).
    pub sample_rate_hz: f64,
    /// See `sample_rate_hz`.
    pub t_start_s: f64,
    /// Per axis.
    #[serde(serialize_with = "axes_map")]
    pub axes: Vec<AxisDiagnosis>,
}

fn axes_map<S: serde::Serializer>(axes: &[AxisDiagnosis], s: S) -> Result<S::Ok, S::Error> {
    use serde::ser::SerializeMap;
    let mut m = s.serialize_map(Some(axes.len()))?;
    for a in axes {
        m.serialize_entry(a.axis, a)?;
    }
    m.end()
}

/// Why a diagnosis cannot be made.
#[derive(Debug, thiserror::Error)]
pub enum DiagError {
    /// The data cannot be diagnosed (with what to do).
    #[error("{0}")]
    Unusable(String),
    /// Reading the recording or the G-code.
    #[error(transparent)]
    Run(#[from] crate::calib::run::RunError),
    /// The profile cannot be simulated.
    #[error("the profile cannot be simulated: {0}")]
    Model(#[from] crate::model::ModelError),
}

/// Diagnoses every axis of `data` that has a command and a measured channel.
pub fn diagnose(data: &DiagData, profile: &Profile) -> Result<Diagnosis, DiagError> {
    engine::check_data(data)?;
    let axes: Vec<usize> = (0..2)
        .filter(|&a| data.has_cmd[a] && data.meas[a].is_some())
        .collect();
    if axes.is_empty() {
        return Err(DiagError::Unusable(format!(
            "{}: no axis has both a command and a measured channel (cmd_x with pos_x or acc_x, or the same for y)",
            data.file
        )));
    }
    let results: Vec<Result<AxisDiagnosis, DiagError>> = {
        use rayon::prelude::*;
        axes.par_iter()
            .map(|&a| engine::diagnose_axis(data, profile, a))
            .collect()
    };
    let mut out = Vec::new();
    for r in results {
        out.push(r?);
    }
    Ok(Diagnosis {
        recording: data.file.clone(),
        command: data.command.clone(),
        sample_rate_hz: 1.0 / data.ts_s,
        t_start_s: data.t0_s,
        axes: out,
    })
}

/// `base` (a profile's JSON) with every finding appended to its axis' `effects`.
pub fn profile_with_findings(base: &serde_json::Value, d: &Diagnosis) -> serde_json::Value {
    let mut p = base.clone();
    for a in &d.axes {
        if a.findings.is_empty() {
            continue;
        }
        let Some(axis) = p
            .get_mut("axes")
            .and_then(|x| x.get_mut(a.axis))
            .and_then(|x| x.as_object_mut())
        else {
            continue;
        };
        let effects = axis
            .entry("effects")
            .or_insert_with(|| serde_json::Value::Array(Vec::new()));
        if let Some(list) = effects.as_array_mut() {
            for f in &a.findings {
                // Where it came from: whether a measurement saw its static forces
                // (`Profile::effect_source`).
                let mut e = f.as_effect.to_json();
                e["source"] = serde_json::json!({
                    "recording": d.recording,
                    "channel": a.channel,
                });
                list.push(e);
            }
        }
    }
    if let Some(obj) = p.as_object_mut() {
        let notes: Vec<serde_json::Value> = d
            .axes
            .iter()
            .flat_map(|a| {
                a.findings.iter().map(move |f| {
                    serde_json::json!({
                        "axis": a.axis,
                        "effect": f.effect,
                        "parameters": f.parameters,
                        "validation_rms_before": f.validation_rms_before,
                        "validation_rms_after": f.validation_rms_after,
                    })
                })
            })
            .collect();
        obj.insert(
            "diagnosis".into(),
            serde_json::json!({ "recording": d.recording, "added_effects": notes }),
        );
    }
    p
}
