//! Tracking sampled references with any controller against a virtual printer: the command
//! each controller produces, the simulated position, and the error statistics.
//!
//! Open-loop controllers (none, input shapers, standard FBF) compute the whole command
//! first; the hybrid FBF runs batch by batch, each batch simulated and fed back (Eq.
//! 27–28). Axes run independently (in parallel) unless the plant couples them
//! (`axis_coupling`), in which case both are simulated together, batch by batch.

use std::sync::Arc;

use super::fbs::{FbfBasis, FbfConfig, StandardFbf};
use super::hybrid::{BatchStats, HybridConfig, HybridFbf};
use super::shaper::{InputShaper, ShaperError, ShaperKind};
use crate::model::{ModelError, SimOptions, VirtualAxis, VirtualPrinter};
use crate::profile::{AxisModel, MotionAxis, Profile};

/// Which controller shapes the command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Controller {
    /// The reference as the command.
    None,
    /// An input shaper tuned to the axis model (time-centred, as Klipper applies it).
    Shaper(ShaperKind),
    /// Standard FBF (LPFBS).
    Fbs(FbfConfig),
    /// Hybrid FBF.
    Hybrid(FbfConfig, HybridConfig),
}

impl Controller {
    /// Name as on the command line.
    pub fn name(&self) -> &'static str {
        match self {
            Controller::None => "none",
            Controller::Shaper(k) => k.name(),
            Controller::Fbs(_) => "fbs",
            Controller::Hybrid(_, h) if *h == HybridConfig::paper() => "hybrid-paper",
            Controller::Hybrid(..) => "hybrid",
        }
    }

    /// From a command-line name, with settings that do not depend on a printer: `none`,
    /// `fbs`/`fbs-paper` (the paper's standard FBF), `hybrid` (the improved controller on
    /// the paper's B-splines with N_p = 20), `hybrid-paper` (the paper's), or a shaper
    /// (`zv`, `mzv`, `zvd`, `ei`, `2hump_ei`, `3hump_ei`). What a printer runs is
    /// [`Controller::for_printer`].
    pub fn from_name(name: &str) -> Option<Controller> {
        match name {
            "none" => Some(Controller::None),
            "fbs" | "fbs-paper" => Some(Controller::Fbs(FbfConfig::default())),
            "hybrid" => Some(Controller::Hybrid(
                HybridConfig::improved_fbf(),
                HybridConfig::improved(),
            )),
            "hybrid-paper" => Some(Controller::Hybrid(
                FbfConfig::default(),
                HybridConfig::paper(),
            )),
            other => ShaperKind::from_name(other).map(Controller::Shaper),
        }
    }

    /// Every controller name accepted by [`Controller::from_name`] and
    /// [`Controller::for_printer`].
    pub fn names() -> Vec<&'static str> {
        let mut v = vec!["none"];
        v.extend(ShaperKind::ALL.iter().map(|k| k.name()));
        v.extend(["fbs", "fbs-paper", "hybrid-paper", "hybrid"]);
        v
    }

    /// The controller `name` with its settings for each axis `[x, y]` of `profile`: `fbs`
    /// and `hybrid` from the printer ([`super::settings::printer_configs`]), `fbs-paper`
    /// and `hybrid-paper` the paper's (degree 5, knots every 10 samples, N_w = 200,
    /// N_p = 100), shapers and `none` alike on both axes.
    pub fn for_printer(name: &str, profile: &Profile) -> Option<[Controller; 2]> {
        use super::settings::{printer_configs, FBS_BATCH_S, HYBRID_BATCH_S};
        Some(match name {
            "fbs" => printer_configs(profile, FBS_BATCH_S).map(Controller::Fbs),
            "fbs-paper" => [Controller::Fbs(FbfConfig::default()); 2],
            "hybrid" => printer_configs(profile, HYBRID_BATCH_S)
                .map(|c| Controller::Hybrid(c, HybridConfig::improved())),
            other => [Controller::from_name(other)?; 2],
        })
    }
}

/// What one axis did.
#[derive(Debug, Clone, PartialEq)]
pub struct AxisRun {
    /// The command sent to the plant (mm).
    pub command: Vec<f64>,
    /// The simulated position (mm).
    pub output: Vec<f64>,
    /// Per-batch statistics of the hybrid controller (empty for the others).
    pub batches: Vec<BatchStats>,
}

impl AxisRun {
    /// RMS and largest tracking error (µm) against `reference`.
    pub fn error_um(&self, reference: &[f64]) -> (f64, f64) {
        error_um(reference, &self.output)
    }
}

/// Errors of a tracking run.
#[derive(Debug, thiserror::Error)]
pub enum TrackError {
    /// The plant could not be built or started.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// The shaper could not be designed.
    #[error(transparent)]
    Shaper(#[from] ShaperError),
    /// The firmware's kept shaper is too long to design through.
    #[error(transparent)]
    FirmwareShaper(#[from] crate::control::chain::ShaperTooLong),
}

/// RMS and largest |reference − output| (µm).
pub fn error_um(reference: &[f64], output: &[f64]) -> (f64, f64) {
    let n = reference.len().min(output.len()).max(1);
    let mut sq = 0.0;
    let mut max = 0.0f64;
    for (r, y) in reference.iter().zip(output) {
        let e = (r - y) * 1e3;
        sq += e * e;
        max = max.max(e.abs());
    }
    ((sq / n as f64).sqrt(), max)
}

/// The open-loop command of a non-hybrid controller.
fn open_loop_command(
    reference: &[f64],
    model: &AxisModel,
    ts_s: f64,
    controller: Controller,
) -> Result<Vec<f64>, TrackError> {
    Ok(match controller {
        Controller::None => reference.to_vec(),
        Controller::Shaper(kind) => InputShaper::for_axis(kind, model)?.apply(reference, ts_s),
        Controller::Fbs(cfg) => {
            StandardFbf::new(Arc::new(FbfBasis::new(model, ts_s, cfg))).run(reference)
        }
        Controller::Hybrid(..) => unreachable!("the hybrid controller is closed-loop"),
    })
}

/// Runs one axis: `model` is what the controller knows (G_pb), `plant` the simulated truth.
pub fn run_axis(
    reference: &[f64],
    model: &AxisModel,
    plant: &MotionAxis,
    ts_s: f64,
    controller: Controller,
    sim: SimOptions,
) -> Result<AxisRun, TrackError> {
    let mut printer = VirtualAxis::new(plant, ts_s, sim)?;
    let Controller::Hybrid(cfg, hcfg) = controller else {
        let command = open_loop_command(reference, model, ts_s, controller)?;
        let output = printer.simulate(&command)?;
        return Ok(AxisRun {
            command,
            output,
            batches: Vec::new(),
        });
    };
    let mut ctl = HybridFbf::new(Arc::new(FbfBasis::new(model, ts_s, cfg)), hcfg);
    let mut output = Vec::with_capacity(reference.len() + cfg.batch);
    let mut failure = None;
    let command = ctl.run(reference, |u| {
        let mut y = Vec::with_capacity(u.len());
        if output.is_empty() {
            match printer.start(u[0]) {
                Ok(y0) => y.push(y0),
                Err(e) => {
                    failure = Some(e);
                    y.push(u[0]);
                }
            }
            printer.run_batch_into(&u[1..], &mut y);
        } else {
            printer.run_batch_into(u, &mut y);
        }
        output.extend_from_slice(&y);
        y
    });
    if let Some(e) = failure {
        return Err(e.into());
    }
    output.truncate(reference.len());
    Ok(AxisRun {
        command,
        output,
        batches: ctl.stats().to_vec(),
    })
}

/// Runs the x and/or y references (same length when both are given) of `control`'s models
/// against `plant`'s axes. Uncoupled axes run in parallel; coupled ones together.
pub fn run_axes(
    references: [Option<&[f64]>; 2],
    control: &Profile,
    plant: &Profile,
    ts_s: f64,
    controllers: [Controller; 2],
    sim: SimOptions,
) -> Result<[Option<AxisRun>; 2], TrackError> {
    let models = [control.axes.x.model, control.axes.y.model];
    let printer = VirtualPrinter::new(&plant.axes, ts_s, sim)?;
    if !printer.is_coupled() {
        let plants = [&plant.axes.x, &plant.axes.y];
        let run = |i: usize| -> Result<Option<AxisRun>, TrackError> {
            references[i]
                .map(|r| run_axis(r, &models[i], plants[i], ts_s, controllers[i], sim))
                .transpose()
        };
        let (x, y) = rayon::join(|| run(0), || run(1));
        return Ok([x?, y?]);
    }
    run_coupled(references, &models, printer, ts_s, controllers)
}

/// Both axes through one coupled printer, batch by batch. An axis without a reference is
/// held at rest at 0 mm (its origin).
fn run_coupled(
    references: [Option<&[f64]>; 2],
    models: &[AxisModel; 2],
    mut printer: VirtualPrinter,
    ts_s: f64,
    controllers: [Controller; 2],
) -> Result<[Option<AxisRun>; 2], TrackError> {
    let n = references
        .iter()
        .flatten()
        .map(|r| r.len())
        .max()
        .unwrap_or(0);
    let held: Vec<f64> = vec![0.0; n];
    let refs: [&[f64]; 2] = [
        references[0].unwrap_or(&held),
        references[1].unwrap_or(&held),
    ];
    let (Controller::Hybrid(cfg, hcfg), Controller::Hybrid(cfg_y, _)) =
        (controllers[0], controllers[1])
    else {
        let cmd = [
            open_loop_command(refs[0], &models[0], ts_s, controllers[0])?,
            open_loop_command(refs[1], &models[1], ts_s, controllers[1])?,
        ];
        let pairs: Vec<[f64; 2]> = (0..n).map(|k| [cmd[0][k], cmd[1][k]]).collect();
        let out = printer.simulate(&pairs)?;
        let [cx, cy] = cmd;
        let mk = |i: usize, command: Vec<f64>| AxisRun {
            command,
            output: out.iter().map(|p| p[i]).collect(),
            batches: Vec::new(),
        };
        return Ok([
            references[0].map(|_| mk(0, cx)),
            references[1].map(|_| mk(1, cy)),
        ]);
    };
    assert_eq!(
        (cfg.window, cfg.batch),
        (cfg_y.window, cfg_y.batch),
        "both axes run the same windows and batches"
    );
    let cfgs = [cfg, cfg_y];
    let mut ctls: [HybridFbf; 2] = std::array::from_fn(|a| {
        HybridFbf::new(Arc::new(FbfBasis::new(&models[a], ts_s, cfgs[a])), hcfg)
    });
    let mut command = [Vec::with_capacity(n), Vec::with_capacity(n)];
    let mut output = [Vec::with_capacity(n), Vec::with_capacity(n)];
    let mut window = [vec![0.0; cfg.window], vec![0.0; cfg.window]];
    let mut batch = [Vec::new(), Vec::new()];
    let mut w0 = 0;
    while w0 < n {
        for a in 0..2 {
            let last = *refs[a].last().unwrap_or(&0.0);
            for (k, w) in window[a].iter_mut().enumerate() {
                *w = refs[a].get(w0 + k).copied().unwrap_or(last);
            }
            ctls[a].next_batch(&window[a], &mut batch[a]);
        }
        let mut y = [Vec::with_capacity(cfg.batch), Vec::with_capacity(cfg.batch)];
        for (k, (&ux, &uy)) in batch[0].iter().zip(&batch[1]).enumerate() {
            let u = [ux, uy];
            let p = if w0 == 0 && k == 0 {
                printer.start(u)?
            } else {
                printer.step(u)
            };
            y[0].push(p[0]);
            y[1].push(p[1]);
        }
        for a in 0..2 {
            ctls[a].observe(&y[a]);
            command[a].extend_from_slice(&batch[a]);
            output[a].extend_from_slice(&y[a]);
        }
        w0 += cfg.batch;
    }
    let [cx, cy] = command;
    let [ox, oy] = output;
    let [sx, sy] = ctls.map(|c| c.stats().to_vec());
    let mk = |mut c: Vec<f64>, mut o: Vec<f64>, s| {
        c.truncate(n);
        o.truncate(n);
        AxisRun {
            command: c,
            output: o,
            batches: s,
        }
    };
    Ok([
        references[0].map(|_| mk(cx, ox, sx.clone())),
        references[1].map(|_| mk(cy, oy, sy.clone())),
    ])
}
