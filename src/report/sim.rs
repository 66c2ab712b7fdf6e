//! The simulated error report: a G-code file as the printer would run it, through the
//! virtual printer, compared with the intended path.
//!
//! The *original* is the input planned with the profile and run unshaped. The *shaped*
//! run reads the emitted file back, re-plans it with the limits it sets in the firmware,
//! and runs that through the same virtual printer. Its error at shaped time T is measured
//! against the intended path at the original time t(T) that the emitted line stands for
//! (the time map written while shaping: each segment's original time span), so a shaped
//! file that runs slightly slower or faster than the original is compared point for
//! point, not smeared by the accumulated time shift. Both streams run chunk by chunk in
//! bounded memory: the original in a second thread feeding the reference through a
//! bounded channel.
//!
//! Homing moves (`G28`) are simulated but not compared: no sample of a homing move in
//! either run, nor a shaped sample while the intended path homes. The firmware runs them
//! itself with whatever acceleration is set (the shaped file raises it so its segments run
//! as timed, so it homes sooner), no part is printed there, and the intended path is no
//! reference for them.

use std::collections::{BTreeMap, VecDeque};
use std::io::{BufRead, Read};
use std::sync::mpsc::{sync_channel, Receiver};

use serde::Serialize;

use crate::control::shaper::{InputShaper, ShaperKind};
use crate::control::stream::StreamShaper;
use crate::gcode::{lex_line, LineReader, Statement};
use crate::model::{ModelError, SimOptions, VirtualPrinter};
use crate::plan::firmware::{HostStats, HostTiming};
use crate::plan::{
    Interpreter, ItemSink, Law, MoveKind, PlanError, PlanItem, Planner, Sample, SampleSink,
    Sampler, StopReason,
};
use crate::profile::Profile;
use crate::shape::TimeMapRecord;

use super::contour::{
    polyline_distance_sq, ContourAcc, ContourStats, ContourTracker, CONTOUR_SEARCH_S,
};

/// RMS and max of an error (µm).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct ErrorStats {
    /// µm.
    pub rms_error_um: f64,
    /// µm.
    pub max_error_um: f64,
}

/// One axis' error, whole and split into its slow and its vibrating part, and (shaped runs)
/// the static offset the command held.
///
/// The split is two cascaded moving averages, each two periods of the plant's lowest mode
/// long ([`slow_filter_samples`]): the *static* part is what they pass (below about a
/// sixth of the mode frequency: offsets against cable, friction and drag forces, slow
/// lag), the *vibration* part the rest (the mode and anything faster are removed from the
/// static part: the filter's zeros fall on the mode and its half multiples).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct AxisErrors {
    /// µm.
    pub rms_error_um: f64,
    /// µm.
    pub max_error_um: f64,
    /// The error's static part.
    pub static_error: ErrorStats,
    /// The error's vibration part (the error minus its static part).
    pub vibration_error: ErrorStats,
    /// Shaped runs: the command's compensation (command − intended path) filtered the same
    /// way: the static offset the shaping held against static forces.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub static_offset: Option<OffsetStats>,
}

impl AxisErrors {
    /// The whole error.
    pub fn total(&self) -> ErrorStats {
        ErrorStats {
            rms_error_um: self.rms_error_um,
            max_error_um: self.max_error_um,
        }
    }
}

/// RMS and largest magnitude of an offset (µm).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct OffsetStats {
    /// µm.
    pub rms_um: f64,
    /// µm.
    pub max_um: f64,
}

/// Per-axis errors.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct AxesErrors {
    /// x.
    pub x: AxisErrors,
    /// y.
    pub y: AxisErrors,
}

/// Samples of each of the two moving averages that split an error into its static and
/// vibration parts: two periods of the lowest natural frequency of the plant's x and y.
pub fn slow_filter_samples(plant: &Profile) -> usize {
    let f_hz = [&plant.axes.x.model, &plant.axes.y.model]
        .iter()
        .map(|m| (m.stiffness_kg_s2 / m.mass_kg).sqrt() / (2.0 * std::f64::consts::PI))
        .filter(|f| f.is_finite() && *f > 0.0)
        .fold(f64::INFINITY, f64::min);
    if !f_hz.is_finite() {
        return 1;
    }
    ((2.0 / f_hz) / plant.sample_time_s).round().max(1.0) as usize
}

/// Streams a signal into its static part (two cascaded moving averages of `len` samples)
/// and the rest (the signal `len − 1` samples back, the filter's delay, minus it).
struct SlowSplit {
    len: usize,
    raw: VecDeque<f64>,
    box1: VecDeque<f64>,
    sum1: f64,
    box2: VecDeque<f64>,
    sum2: f64,
    slow: Acc,
    fast: Acc,
}

impl SlowSplit {
    fn new(len: usize) -> SlowSplit {
        SlowSplit {
            len: len.max(1),
            raw: VecDeque::new(),
            box1: VecDeque::new(),
            sum1: 0.0,
            box2: VecDeque::new(),
            sum2: 0.0,
            slow: Acc::default(),
            fast: Acc::default(),
        }
    }

    fn push(&mut self, x: f64) {
        let l = self.len;
        self.raw.push_back(x);
        if self.raw.len() > 2 * l - 1 {
            self.raw.pop_front();
        }
        self.box1.push_back(x);
        self.sum1 += x;
        if self.box1.len() > l {
            self.sum1 -= self.box1.pop_front().unwrap_or(0.0);
        }
        if self.box1.len() < l {
            return;
        }
        let m1 = self.sum1 / l as f64;
        self.box2.push_back(m1);
        self.sum2 += m1;
        if self.box2.len() > l {
            self.sum2 -= self.box2.pop_front().unwrap_or(0.0);
        }
        if self.box2.len() < l {
            return;
        }
        let slow = self.sum2 / l as f64;
        // The centre of the two averages: `l − 1` samples back (raw holds 2l − 1).
        let centre = self.raw[self.raw.len() - l];
        self.slow.add(slow);
        self.fast.add(centre - slow);
    }
}

/// Errors of one layer.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LayerErrors {
    /// 0-based layer index (slicer layer comments, else z steps).
    pub layer: u32,
    /// z at the layer's first sample (mm).
    pub z_mm: f64,
    /// In the plane: √(e_x² + e_y²).
    pub plane: ErrorStats,
    /// Samples.
    pub samples: u64,
}

/// One of the worst places.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WorstPlace {
    /// 1-based line of the original G-code.
    pub line: u64,
    /// Original time (s).
    pub t_s: f64,
    /// Plane error (µm).
    pub error_um: f64,
    /// Intended position there (mm).
    pub x_mm: f64,
    /// mm.
    pub y_mm: f64,
}

/// What one run did, as reported.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct RunReport {
    /// Print duration as planned (s).
    pub duration_s: f64,
    /// Per axis.
    pub axes: AxesErrors,
    /// In the plane.
    pub plane: ErrorStats,
    /// In the plane, only while extruding (the error that ends up in the part).
    pub printing: ErrorStats,
    /// Contour error while extruding: the distance from the nozzle to the planned path
    /// (`report::contour`), what shows on a printed wall.
    pub contour: ContourStats,
    /// Per feature type (`;TYPE:` and similar comments), plane error.
    pub features: BTreeMap<String, ErrorStats>,
    /// Per layer, while printing.
    pub layers: Vec<LayerErrors>,
    /// The worst places while printing, worst first, one per line.
    pub worst: Vec<WorstPlace>,
    /// Samples compared.
    pub samples: u64,
    /// The motion law the file was planned with (`scurve`, `klipper`, `klipper-batch`,
    /// `marlin`).
    pub motion_law: &'static str,
    /// What Klipper's host did feeding this file (batch timing), when planned so.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub firmware_host: Option<HostStats>,
    /// Data for plots (not in the JSON).
    #[serde(skip)]
    pub plots: PlotData,
}

/// What the HTML report draws, gathered in bounded memory.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PlotData {
    /// `[t_s, e_x_um, e_y_um]`: per stretch of samples, the errors of largest magnitude.
    pub series: Vec<[f32; 3]>,
    /// The layer with the largest RMS plane error while printing: its index and
    /// `[x_mm, y_mm, plane_error_um]` along its printed path (decimated).
    pub worst_layer: Option<(u32, Vec<[f32; 3]>)>,
    /// RMS plane error of that layer while printing (µm).
    pub worst_layer_rms_um: f64,
    /// The first printing samples' errors `[e_x_um, e_y_um]` (up to 2¹⁶), for the spectrum.
    pub spectrum_samples: Vec<[f32; 2]>,
}

/// Samples kept for the spectrum.
const SPECTRUM_SAMPLES: usize = 1 << 16;
/// Path points kept per layer.
const LAYER_POINTS: usize = 20_000;

/// Errors of the report.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// Planning failed.
    #[error(transparent)]
    Plan(#[from] PlanError),
    /// The virtual printer could not be built.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// Reading failed.
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// The firmware's input shaper could not be designed.
    #[error(transparent)]
    Shaper(#[from] crate::control::shaper::ShaperError),
    /// The firmware's kept shaper is too long to run at sample resolution.
    #[error(transparent)]
    FirmwareShaper(#[from] crate::control::chain::ShaperTooLong),
}

const WORST_PLACES: usize = 10;
/// Points of the error series kept for plots (decimated).
const SERIES_POINTS: usize = 4000;

#[derive(Default)]
struct Acc {
    sq: f64,
    max: f64,
    n: u64,
}

impl Acc {
    fn add(&mut self, e_mm: f64) {
        self.sq += e_mm * e_mm;
        self.max = self.max.max(e_mm.abs());
        self.n += 1;
    }

    fn stats(&self) -> ErrorStats {
        ErrorStats {
            rms_error_um: if self.n > 0 {
                1e3 * (self.sq / self.n as f64).sqrt()
            } else {
                0.0
            },
            max_error_um: 1e3 * self.max,
        }
    }
}

/// One intended-path sample with what the report needs about it.
#[derive(Debug, Clone, Copy)]
pub struct RefSample {
    /// Original time (s).
    pub t_s: f64,
    /// x, y (mm).
    pub xy: [f64; 2],
    /// z (mm).
    pub z_mm: f64,
    /// Original line.
    pub line: u64,
    /// Feature index, layer index.
    pub feature: u16,
    /// Layer index.
    pub layer: u32,
    /// Whether the intended motion extrudes here.
    pub printing: bool,
    /// Whether the intended motion is a homing move here (not compared).
    pub homing: bool,
}

/// Gathers error statistics sample by sample.
struct Gather {
    x: Acc,
    y: Acc,
    plane: Acc,
    printing: Acc,
    features: Vec<Acc>,
    layers: Vec<(f64, Acc)>,
    worst: Vec<WorstPlace>,
    series: Vec<[f32; 3]>,
    series_max: [f32; 2],
    series_every: u64,
    series_k: u64,
    /// Printed path of the current layer, every `layer_stride`-th printing sample.
    layer_path: Vec<[f32; 3]>,
    layer_stride: u64,
    layer_k: u64,
    layer_sq: f64,
    layer_n: u64,
    layer_id: Option<u32>,
    worst_layer: Option<(u32, Vec<[f32; 3]>)>,
    worst_layer_rms_um: f64,
    worst_layer_n: u64,
    spectrum: Vec<[f32; 2]>,
    /// Static / vibration split of the x and y errors, and of the command's compensation.
    split_error: [SlowSplit; 2],
    split_offset: Option<[SlowSplit; 2]>,
    slow_len: usize,
}

impl Gather {
    fn new(expected_samples: u64, slow_len: usize) -> Gather {
        Gather {
            split_error: [SlowSplit::new(slow_len), SlowSplit::new(slow_len)],
            split_offset: None,
            slow_len,
            x: Acc::default(),
            y: Acc::default(),
            plane: Acc::default(),
            printing: Acc::default(),
            features: Vec::new(),
            layers: Vec::new(),
            worst: Vec::new(),
            series: Vec::new(),
            series_max: [0.0; 2],
            series_every: (expected_samples / SERIES_POINTS as u64).max(1),
            series_k: 0,
            layer_path: Vec::new(),
            layer_stride: 1,
            layer_k: 0,
            layer_sq: 0.0,
            layer_n: 0,
            layer_id: None,
            worst_layer: None,
            worst_layer_rms_um: 0.0,
            worst_layer_n: 0,
            spectrum: Vec::new(),
        }
    }

    /// Closes the current layer's path: kept when it is the worst so far.
    fn close_layer(&mut self) {
        if let Some(id) = self.layer_id.take() {
            // A layer of at least a second of printing (start-up fragments are not
            // layers a user would look at), or anything while there is nothing better.
            let substantial = self.layer_n >= 1000;
            let have_substantial = self.worst_layer_n >= 1000;
            if self.layer_n >= 100 && (substantial || !have_substantial) {
                let rms = 1e3 * (self.layer_sq / self.layer_n as f64).sqrt();
                if rms > self.worst_layer_rms_um || (substantial && !have_substantial) {
                    self.worst_layer_n = self.layer_n;
                    self.worst_layer_rms_um = rms;
                    self.worst_layer = Some((id, std::mem::take(&mut self.layer_path)));
                }
            }
        }
        self.layer_path.clear();
        self.layer_stride = 1;
        self.layer_k = 0;
        self.layer_sq = 0.0;
        self.layer_n = 0;
    }

    fn plot_sample(&mut self, r: &RefSample, e: [f64; 2], p: f64) {
        let (ex, ey) = ((1e3 * e[0]) as f32, (1e3 * e[1]) as f32);
        for (m, v) in self.series_max.iter_mut().zip([ex, ey]) {
            if v.abs() > m.abs() {
                *m = v;
            }
        }
        self.series_k += 1;
        if self.series_k % self.series_every == 0 {
            self.series
                .push([r.t_s as f32, self.series_max[0], self.series_max[1]]);
            self.series_max = [0.0; 2];
        }
        if !r.printing {
            return;
        }
        if self.spectrum.len() < SPECTRUM_SAMPLES {
            self.spectrum.push([ex, ey]);
        }
        if self.layer_id != Some(r.layer) {
            self.close_layer();
            self.layer_id = Some(r.layer);
        }
        self.layer_sq += p * p;
        self.layer_n += 1;
        if self.layer_k % self.layer_stride == 0 {
            self.layer_path
                .push([r.xy[0] as f32, r.xy[1] as f32, (1e3 * p) as f32]);
            if self.layer_path.len() >= LAYER_POINTS {
                // Halve the resolution and keep going.
                let kept: Vec<[f32; 3]> = self.layer_path.iter().step_by(2).copied().collect();
                self.layer_path = kept;
                self.layer_stride *= 2;
            }
        }
        self.layer_k += 1;
    }

    /// The command's compensation (command − intended path, mm) at the sample just added.
    fn add_offset(&mut self, c: [f64; 2]) {
        let len = self.slow_len;
        let split = self
            .split_offset
            .get_or_insert_with(|| [SlowSplit::new(len), SlowSplit::new(len)]);
        split[0].push(c[0]);
        split[1].push(c[1]);
    }

    fn add(&mut self, r: &RefSample, e: [f64; 2]) {
        self.x.add(e[0]);
        self.y.add(e[1]);
        self.split_error[0].push(e[0]);
        self.split_error[1].push(e[1]);
        let p = (e[0] * e[0] + e[1] * e[1]).sqrt();
        self.plane.add(p);
        if r.printing {
            self.printing.add(p);
        }
        let f = r.feature as usize;
        if self.features.len() <= f {
            self.features.resize_with(f + 1, Acc::default);
        }
        self.features[f].add(p);
        // Layers and worst places are about the part: printing samples only.
        if r.printing {
            let l = r.layer as usize;
            while self.layers.len() <= l {
                self.layers.push((r.z_mm, Acc::default()));
            }
            self.layers[l].1.add(p);
        }
        let err_um = 1e3 * p;
        if r.printing
            && (self.worst.len() < WORST_PLACES
                || err_um > self.worst[self.worst.len() - 1].error_um)
        {
            if let Some(w) = self.worst.iter_mut().find(|w| w.line == r.line) {
                if err_um > w.error_um {
                    *w = WorstPlace {
                        line: r.line,
                        t_s: r.t_s,
                        error_um: err_um,
                        x_mm: r.xy[0],
                        y_mm: r.xy[1],
                    };
                }
            } else {
                self.worst.push(WorstPlace {
                    line: r.line,
                    t_s: r.t_s,
                    error_um: err_um,
                    x_mm: r.xy[0],
                    y_mm: r.xy[1],
                });
            }
            self.worst.sort_by(|a, b| b.error_um.total_cmp(&a.error_um));
            self.worst.truncate(WORST_PLACES);
        }
        // Decimated series (the largest errors of each stretch, so peaks stay visible),
        // the worst layer's path, the spectrum's samples.
        self.plot_sample(r, e, p);
    }

    fn finish(
        mut self,
        names: &[String],
        planned: &Planned,
        law: Law,
        contour: ContourStats,
    ) -> RunReport {
        self.close_layer();
        let duration_s = planned.duration_s;
        RunReport {
            duration_s,
            contour,
            motion_law: law.name(),
            firmware_host: planned.host,
            axes: AxesErrors {
                x: axis_errors(
                    &self.x,
                    &self.split_error[0],
                    self.split_offset.as_ref().map(|s| &s[0]),
                ),
                y: axis_errors(
                    &self.y,
                    &self.split_error[1],
                    self.split_offset.as_ref().map(|s| &s[1]),
                ),
            },
            plane: self.plane.stats(),
            printing: self.printing.stats(),
            features: self
                .features
                .iter()
                .enumerate()
                .filter(|(_, a)| a.n > 0)
                .map(|(i, a)| (names.get(i).cloned().unwrap_or_default(), a.stats()))
                .collect(),
            layers: self
                .layers
                .iter()
                .enumerate()
                .filter(|(_, (_, a))| a.n > 0)
                .map(|(i, (z, a))| LayerErrors {
                    layer: i as u32,
                    z_mm: *z,
                    plane: a.stats(),
                    samples: a.n,
                })
                .collect(),
            worst: self.worst,
            samples: self.plane.n,
            plots: PlotData {
                series: self.series,
                worst_layer: self.worst_layer,
                worst_layer_rms_um: self.worst_layer_rms_um,
                spectrum_samples: self.spectrum,
            },
        }
    }
}

fn axis_errors(whole: &Acc, split: &SlowSplit, offset: Option<&SlowSplit>) -> AxisErrors {
    let w = whole.stats();
    AxisErrors {
        rms_error_um: w.rms_error_um,
        max_error_um: w.max_error_um,
        static_error: split.slow.stats(),
        vibration_error: split.fast.stats(),
        static_offset: offset.map(|o| {
            let s = o.slow.stats();
            OffsetStats {
                rms_um: s.rms_error_um,
                max_um: s.max_error_um,
            }
        }),
    }
}

/// Feature and layer tracking from comments.
#[derive(Default)]
struct Annotations {
    names: Vec<String>,
    /// (line from which it applies, feature, layer)
    changes: VecDeque<(u64, u16, u32)>,
    feature: u16,
    layer: u32,
    seen_layer_comment: bool,
    layer_z: Option<f64>,
}

impl Annotations {
    fn new() -> Annotations {
        Annotations {
            names: vec!["(none)".into()],
            ..Annotations::default()
        }
    }

    fn observe(&mut self, line_no: u64, bytes: &[u8], st: &Statement) {
        let Some(c) = st.comment else { return };
        let text = String::from_utf8_lossy(c.of(bytes));
        let t = text.trim();
        let feature = ["TYPE:", "FEATURE: ", "FEATURE:", "feature ", "; feature "]
            .iter()
            .find_map(|p| t.strip_prefix(p));
        let mut changed = false;
        if let Some(name) = feature {
            let name = name.trim().to_string();
            let id = match self.names.iter().position(|n| *n == name) {
                Some(i) => i,
                None => {
                    self.names.push(name);
                    self.names.len() - 1
                }
            };
            self.feature = id.min(u16::MAX as usize) as u16;
            changed = true;
        }
        let is_layer = t == "LAYER_CHANGE"
            || t.starts_with("LAYER:")
            || t.starts_with("layer ")
            || t.starts_with("LAYER ");
        if is_layer {
            if self.seen_layer_comment {
                self.layer += 1;
            }
            self.seen_layer_comment = true;
            changed = true;
        }
        if changed {
            self.changes.push_back((line_no, self.feature, self.layer));
        }
    }

    /// Without layer comments: a new layer whenever z rises 0.05 mm above the layer's.
    fn z_layer(&mut self, z: f64) -> Option<u32> {
        if self.seen_layer_comment {
            return None;
        }
        match self.layer_z {
            Some(z0) if z > z0 + 0.05 => {
                self.layer_z = Some(z);
                self.layer += 1;
            }
            None => self.layer_z = Some(z),
            _ => {}
        }
        Some(self.layer)
    }
}

struct Collect(Vec<PlanItem>);
impl ItemSink for Collect {
    fn item(&mut self, item: &PlanItem) -> Result<(), PlanError> {
        self.0.push(item.clone());
        Ok(())
    }
}

struct Buf(Vec<Sample>);
impl SampleSink for Buf {
    fn sample(&mut self, s: &Sample) -> Result<(), PlanError> {
        self.0.push(*s);
        Ok(())
    }
}

/// What planning a stream gave besides its samples.
struct Planned {
    duration_s: f64,
    names: Vec<String>,
    host: Option<HostStats>,
}

/// Plans `input` with a motion law and calls `each` for every planned item with the
/// samples it produced (annotated with feature and layer) — the streaming core of both runs.
fn plan_stream<R: BufRead>(
    input: R,
    profile: &Profile,
    law: Law,
    each: impl FnMut(&PlanItem, &[Sample], &mut Annotations) -> Result<(), PlanError>,
) -> Result<Planned, PlanError> {
    plan_stream_with(input, profile, law, true, each)
}

/// [`plan_stream`]; `file_limits` false ignores the file's own limit commands (the
/// profile's limits hold throughout).
fn plan_stream_with<R: BufRead>(
    input: R,
    profile: &Profile,
    law: Law,
    file_limits: bool,
    mut each: impl FnMut(&PlanItem, &[Sample], &mut Annotations) -> Result<(), PlanError>,
) -> Result<Planned, PlanError> {
    let mut interp = Interpreter::new(profile);
    if law != Law::SCurve {
        interp.firmware_arcs(profile.firmware.arc_resolution_mm);
    }
    let mut sampler = Sampler::new(
        profile.sample_time_s,
        interp.machine_position(),
        Buf(Vec::new()),
    );
    let mut la = Planner::new(law, profile, Collect(Vec::new()));
    let mut reader = LineReader::new(input);
    let mut st = Statement::default();
    let mut ann = Annotations::new();
    let mut last = 0;
    let mut read = 0u64;
    let mut drain =
        |la: &mut Planner<Collect>, sampler: &mut Sampler<Buf>, ann: &mut Annotations| {
            for item in std::mem::take(&mut la.sink_mut().0) {
                sampler.item(&item)?;
                let samples = std::mem::take(&mut sampler.sink_mut().0);
                each(&item, &samples, ann)?;
            }
            Ok::<(), PlanError>(())
        };
    while let Some((line_no, bytes, ending)) = reader.next_line()? {
        last = line_no;
        read += (bytes.len() + ending.as_bytes().len()) as u64;
        la.bytes_read(read)?;
        lex_line(bytes, &mut st).map_err(|e| crate::plan::syntax_error(line_no, bytes, &e))?;
        ann.observe(line_no, bytes, &st);
        interp.interpret(line_no, bytes, &st, &mut |b| match b {
            crate::plan::Block::Limits(_) if !file_limits => Ok(()),
            b => la.push(b),
        })?;
        drain(&mut la, &mut sampler, &mut ann)?;
    }
    interp.finish(&mut |b| la.push(b))?;
    la.stop(last, StopReason::EndOfFile)?;
    drain(&mut la, &mut sampler, &mut ann)?;
    let duration = la.clock_s();
    let host = la.host_stats();
    let (Buf(rest), _) = sampler.finish()?;
    let end = PlanItem::Stop {
        t_s: duration,
        line: last,
        reason: StopReason::EndOfFile,
    };
    each(&end, &rest, &mut ann)?;
    Ok(Planned {
        duration_s: duration,
        names: ann.names,
        host,
    })
}

/// Annotates samples with the feature and layer in force at their line.
fn annotate(
    samples: &[Sample],
    homing: bool,
    ann: &mut Annotations,
    cur: &mut (u16, u32),
    last_e: &mut f64,
    out: &mut Vec<RefSample>,
) {
    for s in samples {
        let printing = s.pos[3] > *last_e + 1e-9;
        *last_e = s.pos[3];
        while ann.changes.front().is_some_and(|c| c.0 <= s.line) {
            let c = ann.changes.pop_front().unwrap();
            *cur = (c.1, c.2);
        }
        let layer = ann.z_layer(s.pos[2]).unwrap_or(cur.1);
        out.push(RefSample {
            t_s: s.t_s,
            xy: [s.pos[0], s.pos[1]],
            z_mm: s.pos[2],
            line: s.line,
            feature: cur.0,
            layer,
            printing,
            homing,
        });
    }
}

/// The original, unshaped, through the virtual printer. `reference` receives the intended
/// path in batches (for the shaped run's comparison); `None` to skip that.
pub fn simulate_original<R: BufRead>(
    input: R,
    profile: &Profile,
    plant: &Profile,
    sim: SimOptions,
    expected_samples: u64,
) -> Result<RunReport, ReportError> {
    Ok(original_run(input, profile, plant, sim, None, expected_samples)?.0)
}

fn original_run<R: BufRead>(
    input: R,
    profile: &Profile,
    plant: &Profile,
    sim: SimOptions,
    reference: Option<std::sync::mpsc::SyncSender<Vec<RefSample>>>,
    expected_samples: u64,
) -> Result<(RunReport, Vec<String>), ReportError> {
    original_run_with(
        input,
        profile,
        plant,
        sim,
        reference,
        expected_samples,
        true,
    )
}

/// [`original_run`]; `simulate` false only plans and sends the reference (the report of
/// the run is then empty).
fn original_run_with<R: BufRead>(
    input: R,
    profile: &Profile,
    plant: &Profile,
    sim: SimOptions,
    reference: Option<std::sync::mpsc::SyncSender<Vec<RefSample>>>,
    expected_samples: u64,
    simulate: bool,
) -> Result<(RunReport, Vec<String>), ReportError> {
    let mut printer = VirtualPrinter::from_profile(plant, sim)?;
    let mut started = false;
    let mut g = Gather::new(expected_samples, slow_filter_samples(plant));
    let mut contour = ContourTracker::new(profile.sample_time_s);
    let mut index = 0u64;
    let mut cur = (0u16, 0u32);
    let mut last_e = f64::NEG_INFINITY;
    let mut batch = Vec::new();
    let law = Law::of_profile(profile);
    let planned = plan_stream(input, profile, law, |item, samples, ann| {
        annotate(
            samples,
            is_homing(item),
            ann,
            &mut cur,
            &mut last_e,
            &mut batch,
        );
        for r in batch.iter().filter(|_| simulate) {
            let y = if started {
                printer.step(r.xy)
            } else {
                started = true;
                printer.start(r.xy).unwrap_or(r.xy)
            };
            if !r.homing {
                g.add(r, [y[0] - r.xy[0], y[1] - r.xy[1]]);
            }
            contour.push_path(r.xy);
            contour.push_nozzle(index as f64, y, r.printing && !r.homing);
            index += 1;
        }
        if let Some(tx) = &reference {
            if !batch.is_empty() {
                // A closed receiver means the other side failed; it reports that itself.
                let _ = tx.send(std::mem::take(&mut batch));
            }
        }
        batch.clear();
        Ok(())
    })?;
    Ok((
        g.finish(&planned.names, &planned, law, contour.finish()),
        planned.names.clone(),
    ))
}

/// Whether a planned item is a homing move (run by the firmware, not compared).
fn is_homing(item: &PlanItem) -> bool {
    matches!(item, PlanItem::Move(pm) if pm.mv.kind == MoveKind::Homing)
}

/// The intended path, read from the original's stream, at any original time.
struct ReferenceWindow {
    rx: Receiver<Vec<RefSample>>,
    buf: VecDeque<RefSample>,
    ts: f64,
    /// Global index of `buf[0]`.
    base: u64,
    done: bool,
    /// Samples of path searched on either side for the contour error.
    half: u64,
}

impl ReferenceWindow {
    fn new(rx: Receiver<Vec<RefSample>>, ts: f64) -> ReferenceWindow {
        ReferenceWindow {
            rx,
            buf: VecDeque::new(),
            ts,
            base: 0,
            done: false,
            half: (CONTOUR_SEARCH_S / ts).round().max(1.0) as u64,
        }
    }

    /// Distance (mm) from `p` to the intended path near original time `t_s`
    /// ([`CONTOUR_SEARCH_S`] either side); call after [`ReferenceWindow::at`] for `t_s`.
    fn contour_mm(&self, t_s: f64, p: [f64; 2]) -> f64 {
        let Some(last) = self.buf.len().checked_sub(1) else {
            return 0.0;
        };
        let k = (t_s / self.ts).max(0.0).round() as u64;
        let lo = (k.saturating_sub(self.half).max(self.base) - self.base) as usize;
        let hi = ((k + self.half).saturating_sub(self.base) as usize).min(last);
        let centre = (k.saturating_sub(self.base) as usize).min(last);
        polyline_distance_sq(p, centre, lo.min(hi), hi, |i| self.buf[i].xy).sqrt()
    }

    fn at(&mut self, t_s: f64) -> Option<(RefSample, [f64; 2])> {
        let x = (t_s / self.ts).max(0.0);
        let k = x.floor() as u64;
        let f = x - k as f64;
        while !self.done && self.base + (self.buf.len() as u64) < k + self.half + 2 {
            match self.rx.recv() {
                Ok(v) => self.buf.extend(v),
                Err(_) => self.done = true,
            }
        }
        // Keep the history the contour search needs; drop what lies well behind.
        while self.buf.len() > 2 && self.base + self.half + 1 < k {
            self.buf.pop_front();
            self.base += 1;
        }
        let last = self.buf.len().checked_sub(1)?;
        let i = (k.saturating_sub(self.base) as usize).min(last);
        let j = (i + 1).min(last);
        let (a, b) = (self.buf[i], self.buf[j]);
        let xy = [
            a.xy[0] + (b.xy[0] - a.xy[0]) * f,
            a.xy[1] + (b.xy[1] - a.xy[1]) * f,
        ];
        Some((a, xy))
    }
}

/// Both runs: the original (planned with the profile's motion law) and the shaped file
/// (with its time map, planned with `shaped_law` — the firmware's own, as the printer runs
/// it), through the same virtual printer.
#[allow(clippy::too_many_arguments)]
pub fn simulate_pair<R1, R2, M>(
    original: R1,
    shaped: R2,
    time_map: M,
    profile: &Profile,
    shaped_profile: &Profile,
    shaped_law: Law,
    plant: &Profile,
    sim: SimOptions,
    firmware_shapers: Option<&[InputShaper; 2]>,
    expected_samples: u64,
) -> Result<(RunReport, RunReport), ReportError>
where
    R1: BufRead + Send,
    R2: BufRead,
    M: Read,
{
    simulate_pair_with(
        original,
        shaped,
        time_map,
        profile,
        shaped_profile,
        shaped_law,
        true,
        true,
        plant,
        sim,
        firmware_shapers,
        expected_samples,
    )
}

/// The firmware's own input shaper as the profile configures it (`firmware.input_shaper`),
/// designed per axis (identity for an axis it does not shape); `None` when it shapes
/// neither axis or the profile does not say.
pub fn profile_firmware_shapers(
    profile: &Profile,
) -> Result<Option<[InputShaper; 2]>, ReportError> {
    Ok(InputShaper::configured(profile)?)
}

/// The profile a shaped file is run with exactly as written: every segment at its own
/// feedrate from its start, with no acceleration ramp and no junction limit (what the
/// segments ask for, before the firmware plans them).
pub fn as_written_profile(profile: &Profile) -> Profile {
    let mut p = profile.clone();
    for l in [
        &mut p.axes.x.limits,
        &mut p.axes.y.limits,
        &mut p.axes.z,
        &mut p.axes.e,
    ] {
        l.velocity_mm_s = 1e7;
        l.acceleration_mm_s2 = 1e12;
        l.jerk_mm_s3 = 1e18;
    }
    p.planner.square_corner_velocity_mm_s = Some(1e7);
    if let Some(steps) = &mut p.planner.max_velocity_step_mm_s {
        *steps = [1e7; 4];
    }
    p.planner.extruder_corner_velocity_mm_s = 1e7;
    p.firmware.minimum_cruise_ratio = 0.0;
    p
}

/// The shaped file executed exactly as written ([`as_written_profile`], the file's limit
/// commands ignored, Klipper's law with its look-ahead never running dry), compared with
/// the original's intended path.
#[allow(clippy::too_many_arguments)]
pub fn simulate_as_written<R1, R2, M>(
    original: R1,
    shaped: R2,
    time_map: M,
    profile: &Profile,
    plant: &Profile,
    sim: SimOptions,
    firmware_shapers: Option<&[InputShaper; 2]>,
    expected_samples: u64,
) -> Result<RunReport, ReportError>
where
    R1: BufRead + Send,
    R2: BufRead,
    M: Read,
{
    Ok(simulate_pair_with(
        original,
        shaped,
        time_map,
        profile,
        &as_written_profile(profile),
        Law::Klipper(HostTiming::Ideal),
        false,
        false,
        plant,
        sim,
        firmware_shapers,
        expected_samples,
    )?
    .1)
}

#[allow(clippy::too_many_arguments)]
fn simulate_pair_with<R1, R2, M>(
    original: R1,
    shaped: R2,
    mut time_map: M,
    profile: &Profile,
    shaped_profile: &Profile,
    shaped_law: Law,
    file_limits: bool,
    simulate_original: bool,
    plant: &Profile,
    sim: SimOptions,
    firmware_shapers: Option<&[InputShaper; 2]>,
    expected_samples: u64,
) -> Result<(RunReport, RunReport), ReportError>
where
    R1: BufRead + Send,
    R2: BufRead,
    M: Read,
{
    let ts = profile.sample_time_s;
    let (tx, rx) = sync_channel::<Vec<RefSample>>(64);
    std::thread::scope(|scope| {
        let orig = scope.spawn(move || {
            original_run_with(
                original,
                profile,
                plant,
                sim,
                Some(tx),
                expected_samples,
                simulate_original,
            )
        });
        let shaped_result = (|| {
            let mut window = ReferenceWindow::new(rx, ts);
            let mut contour = ContourAcc::default();
            let mut printer = VirtualPrinter::from_profile(plant, sim)?;
            let mut started = false;
            let mut g = Gather::new(expected_samples, slow_filter_samples(plant));
            // The firmware's own input shaper, when it is left on: the planned motion goes
            // through it (time-centred, as Klipper's kin_shaper.c applies it) before the
            // motors; the samples wait for their shaped command.
            let mut firmware = firmware_shapers.map(|s| StreamShaper::with_shapers(s, true, ts));
            let mut waiting: VecDeque<(f64, bool, [f64; 2])> = VecDeque::new();
            let mut cmds = Vec::new();
            // One printer step: command `u` at original time `t_orig`, the file's own
            // position `pos` (before any firmware shaping).
            let mut step = |u: [f64; 2], t_orig: f64, homing: bool, pos: [f64; 2]| {
                let y = if started {
                    printer.step(u)
                } else {
                    started = true;
                    printer.start(u).unwrap_or(u)
                };
                if let Some((r, xy)) = window.at(t_orig) {
                    let mut r = r;
                    r.t_s = t_orig;
                    // Homing in either run: the shaped file homes faster (and is at
                    // rest sooner) than the intended path does.
                    if !homing && !r.homing {
                        g.add(&r, [y[0] - xy[0], y[1] - xy[1]]);
                        g.add_offset([pos[0] - xy[0], pos[1] - xy[1]]);
                        if r.printing {
                            contour.add(window.contour_mm(t_orig, y));
                        }
                    }
                }
            };
            let mut rec = TimeMapRecord::read(&mut time_map)?;
            // Mapping state: original time at the shaped time `anchor_shaped`.
            let (mut anchor_shaped, mut anchor_orig) = (0.0f64, 0.0f64);
            let planned = plan_stream_with(
                shaped,
                shaped_profile,
                shaped_law,
                file_limits,
                |item, samples, _| {
                    // The span this item stands for on the original timeline.
                    let mut span: Option<(f64, f64, f64, f64)> = None;
                    if let PlanItem::Move(pm) = item {
                        while rec.as_ref().is_some_and(|r| r.line_out < pm.mv.line) {
                            rec = TimeMapRecord::read(&mut time_map)?;
                        }
                        let (t0, t1) = (pm.t_start_s, pm.t_start_s + pm.curve.duration_s);
                        if let Some(r) = rec.filter(|r| r.line_out == pm.mv.line) {
                            span = Some((t0, t1, r.t_a_s, r.t_b_s));
                        }
                    }
                    let homing = is_homing(item);
                    // A firmware stall (a dwell the file does not have: line 0) is time at
                    // rest that stands for no original time.
                    let stall = match item {
                        PlanItem::Dwell {
                            t_s,
                            duration_s,
                            line: 0,
                        } => Some(t_s + duration_s),
                        _ => None,
                    };
                    for s in samples {
                        let t_orig = match span {
                            Some((t0, t1, a, b)) if s.t_s >= t0 => {
                                let f = if t1 > t0 {
                                    ((s.t_s - t0) / (t1 - t0)).min(1.0)
                                } else {
                                    1.0
                                };
                                a + (b - a) * f
                            }
                            _ if stall.is_some() => anchor_orig,
                            _ => anchor_orig + (s.t_s - anchor_shaped),
                        };
                        let pos = [s.pos[0], s.pos[1]];
                        match &mut firmware {
                            None => step(pos, t_orig, homing, pos),
                            Some(f) => {
                                waiting.push_back((t_orig, homing, pos));
                                f.push(pos, &mut cmds);
                                for u in cmds.drain(..) {
                                    if let Some((t, h, p)) = waiting.pop_front() {
                                        step(u, t, h, p);
                                    }
                                }
                            }
                        }
                    }
                    if let Some((_, t1, _, b)) = span {
                        anchor_shaped = t1;
                        anchor_orig = b;
                    }
                    if let Some(end) = stall {
                        anchor_shaped = end;
                    }
                    Ok(())
                },
            )
            .map_err(|e| match e {
                PlanError::Io(io) => ReportError::Io(io),
                other => ReportError::Plan(other),
            })?;
            if let Some(f) = &mut firmware {
                // The shaper's last impulses act after the file's end, at rest.
                let mut tail = Vec::new();
                f.finish_chunk(&mut cmds, &mut tail);
                let mut last = None;
                for u in cmds.drain(..) {
                    if let Some((t, h, p)) = waiting.pop_front() {
                        step(u, t, h, p);
                        last = Some((t, p));
                    }
                }
                if let Some((t, p)) = last {
                    for u in tail {
                        step(u, t, true, p);
                    }
                }
            }
            // Drain the reference so the original's thread can finish.
            while window.rx.recv().is_ok() {}
            Ok::<_, ReportError>((g, planned, contour.stats()))
        })();
        let (original, names) = orig.join().expect("reference thread panicked")?;
        let (g, planned, contour) = shaped_result?;
        Ok((original, g.finish(&names, &planned, shaped_law, contour)))
    })
}

/// Which measured channels a simulated recording has, and their sensor noise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordingOptions {
    /// Write `pos_x`, `pos_y` (mm).
    pub position: bool,
    /// Write `acc_x`, `acc_y` (mm/s²).
    pub acceleration: bool,
    /// Gaussian noise on positions, standard deviation (mm).
    pub position_noise_mm: f64,
    /// Gaussian noise on accelerations, standard deviation (mm/s²).
    pub acceleration_noise_mm_s2: f64,
    /// Seed of the noise.
    pub seed: u64,
    /// Added to every written time (s): a recording starts anywhere on its clock.
    pub t0_s: f64,
    /// Constant sensor bias added to `acc_x`, `acc_y` (mm/s²).
    pub bias_mm_s2: [f64; 2],
}

/// A small deterministic Gaussian generator (xorshift64* and Box–Muller).
pub struct Noise(pub u64);
impl Noise {
    /// Uniform in (0, 1).
    pub fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        let v = self.0.wrapping_mul(0x2545_F491_4F6C_DD1D);
        ((v >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }
    /// Standard normal.
    pub fn gauss(&mut self) -> f64 {
        let (u, v) = (self.uniform(), self.uniform());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

/// Writes a recording (CONTRACTS §4) row by row from commanded positions: the virtual
/// printer steps with every command sample, and each row is written one step late, when
/// its acceleration (the mean of its left and right limits, CONTRACTS §1) is known.
pub struct Recorder<'w, W: std::io::Write> {
    printer: VirtualPrinter,
    noise: Noise,
    opts: RecordingOptions,
    out: &'w mut W,
    prev: Option<(f64, [f64; 2], [f64; 2])>,
    line: Vec<u8>,
    /// Rows written.
    pub rows: u64,
}

impl<'w, W: std::io::Write> Recorder<'w, W> {
    /// Writes the comment and header lines; `source` says what was run.
    pub fn new(
        plant: &Profile,
        sim: SimOptions,
        opts: RecordingOptions,
        source: &str,
        out: &'w mut W,
    ) -> Result<Recorder<'w, W>, ReportError> {
        let printer = VirtualPrinter::from_profile(plant, sim)?;
        writeln!(
            out,
            "# simulated by hfbf-gcode {}: {source}; plant {} with its effects; {} Hz; noise {} mm (pos), {} mm/s² (acc); bias x {} y {} mm/s²; seed {}",
            env!("CARGO_PKG_VERSION"),
            plant.name,
            1.0 / plant.sample_time_s,
            opts.position_noise_mm,
            opts.acceleration_noise_mm_s2,
            opts.bias_mm_s2[0],
            opts.bias_mm_s2[1],
            opts.seed,
        )?;
        let mut header = String::from("t,cmd_x,cmd_y");
        if opts.position {
            header.push_str(",pos_x,pos_y");
        }
        if opts.acceleration {
            header.push_str(",acc_x,acc_y");
        }
        writeln!(out, "{header}")?;
        Ok(Recorder {
            printer,
            noise: Noise(opts.seed.max(1)),
            opts,
            out,
            prev: None,
            line: Vec::with_capacity(128),
            rows: 0,
        })
    }

    /// The command at time `t_s` (s, before the recording's t0 is added).
    pub fn push(&mut self, t_s: f64, u: [f64; 2]) -> std::io::Result<()> {
        let (y_next, acc) = match self.prev {
            None => {
                let y0 = self.printer.start(u).unwrap_or(u);
                self.prev = Some((t_s, u, y0));
                return Ok(());
            }
            Some(_) => self.printer.step_with_acceleration(u),
        };
        let (t, cmd, y) = self.prev.unwrap();
        let line = &mut self.line;
        line.clear();
        crate::report::push_fixed(line, t + self.opts.t0_s, 6);
        for v in cmd {
            line.push(b',');
            crate::report::push_fixed(line, v, 6);
        }
        if self.opts.position {
            for v in y {
                line.push(b',');
                let n = self.opts.position_noise_mm * self.noise.gauss();
                crate::report::push_fixed(line, v + n, 6);
            }
        }
        if self.opts.acceleration {
            for (i, v) in acc.into_iter().enumerate() {
                line.push(b',');
                let n = self.opts.acceleration_noise_mm_s2 * self.noise.gauss();
                crate::report::push_fixed(line, v + n + self.opts.bias_mm_s2[i], 3);
            }
        }
        line.push(b'\n');
        self.out.write_all(line)?;
        self.rows += 1;
        self.prev = Some((t_s, u, y_next));
        Ok(())
    }
}

/// Simulates a print run of `input` (unshaped, as planned with `profile`) on the virtual
/// printer built from `plant` and writes it as a recording (CONTRACTS §4) to `out`, one row
/// per sample of the profile's Ts (set it to the recording's rate). Returns the number of
/// rows.
pub fn record_run<R: BufRead, W: std::io::Write>(
    input: R,
    profile: &Profile,
    plant: &Profile,
    sim: SimOptions,
    opts: RecordingOptions,
    out: &mut W,
) -> Result<u64, ReportError> {
    let source = format!("G-code planned with profile {}", profile.name);
    let mut rec = Recorder::new(plant, sim, opts, &source, out)?;
    let mut io_err = None;
    plan_stream(input, profile, Law::of_profile(profile), |_, samples, _| {
        for s in samples {
            if let Err(e) = rec.push(s.t_s, [s.pos[0], s.pos[1]]) {
                io_err.get_or_insert(e);
            }
        }
        Ok(())
    })?;
    if let Some(e) = io_err {
        return Err(e.into());
    }
    Ok(rec.rows)
}

/// One axis of the firmware's input shaper in a peer run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PeerShaper {
    /// Klipper's shaper name.
    #[serde(rename = "type")]
    pub kind: String,
    /// Hz.
    pub frequency_hz: f64,
    /// Damping ratio the shaper is designed for.
    pub damping_ratio: f64,
}

impl From<&crate::profile::FirmwareShaper> for PeerShaper {
    fn from(s: &crate::profile::FirmwareShaper) -> PeerShaper {
        PeerShaper {
            kind: s.kind.clone(),
            frequency_hz: s.frequency_hz,
            damping_ratio: s.damping_ratio,
        }
    }
}

/// Per-axis shaper settings of a peer run (`null` for an axis the firmware does not shape).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PeerShapers {
    /// x.
    pub x: Option<PeerShaper>,
    /// y.
    pub y: Option<PeerShaper>,
}

/// The original file with the firmware's own input shaper on — what a printer owner
/// prints today — through the same virtual printer.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PeerReport {
    /// Where the settings come from: `"profile"` (its `firmware.input_shaper`) or
    /// `"best of zv, mzv, ei at the profile's modes"` (the profile does not say, or its
    /// firmware shapes nothing: the best it could have).
    pub source: String,
    /// The shapers.
    pub shapers: PeerShapers,
    /// How they are applied: `"time-centred"` (as Klipper's `kin_shaper.c` and Prusa's
    /// Buddy firmware do; Marlin's `M593` echo after the command would only be worse).
    pub applied: &'static str,
    /// The candidates tried when the profile does not say: shaper name, contour error while
    /// printing.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub tried: Vec<(String, ContourStats)>,
    /// The run (planned with the firmware's motion law).
    pub run: RunReport,
}

/// Where the peer's settings come from, and the candidates (one when the profile says).
fn peer_candidates(profile: &Profile) -> (String, Vec<PeerShapers>) {
    // A firmware that shapes nothing itself (an empty `input_shaper`) is measured against
    // the best shaper it could have: the stronger peer.
    if let Some([x, y]) = profile
        .firmware
        .input_shaper
        .as_ref()
        .filter(|a| a.iter().any(Option::is_some))
    {
        return (
            "profile".into(),
            vec![PeerShapers {
                x: x.as_ref().map(PeerShaper::from),
                y: y.as_ref().map(PeerShaper::from),
            }],
        );
    }
    let at_mode = |kind: &str, m: &crate::profile::AxisModel| {
        Some(PeerShaper {
            kind: kind.into(),
            frequency_hz: m.natural_frequency_hz(),
            damping_ratio: m.damping_ratio(),
        })
    };
    let c = ["zv", "mzv", "ei"]
        .iter()
        .map(|k| PeerShapers {
            x: at_mode(k, &profile.axes.x.model),
            y: at_mode(k, &profile.axes.y.model),
        })
        .collect();
    ("best of zv, mzv, ei at the profile's modes".into(), c)
}

fn design_peer(s: &Option<PeerShaper>) -> Result<InputShaper, ReportError> {
    match s {
        None => Ok(InputShaper::identity()),
        Some(p) => {
            let kind = ShaperKind::from_name(&p.kind).ok_or_else(|| {
                ReportError::Shaper(crate::control::shaper::ShaperError::UnknownKind {
                    name: p.kind.clone(),
                })
            })?;
            Ok(InputShaper::design(kind, p.frequency_hz, p.damping_ratio)?)
        }
    }
}

/// The peer a shaped file is measured against: the original with the firmware's own input
/// shaper (the profile's `firmware.input_shaper`; when absent, the best by contour error of
/// ZV, MZV and EI at the profile's modes), planned with the firmware's motion law, shaped
/// as that firmware shapes, through `plant`. `open` opens the original (once per candidate).
pub fn firmware_shaper_peer<R, F>(
    open: F,
    profile: &Profile,
    plant: &Profile,
    sim: SimOptions,
    expected_samples: u64,
) -> Result<PeerReport, ReportError>
where
    R: BufRead,
    F: Fn() -> std::io::Result<R> + Sync,
{
    use rayon::prelude::*;
    let (source, candidates) = peer_candidates(profile);
    // Time-centred for every firmware: Klipper's kin_shaper.c and Prusa's Buddy firmware
    // centre the impulses on the command; Marlin's own M593 echo comes after it, which delays
    // the shaped axes against the others and distorts corners — the centred form is the
    // stronger peer, and the one measured against.
    let centred = true;
    let runs: Vec<Result<RunReport, ReportError>> = candidates
        .par_iter()
        .map(|c| {
            let shapers = [design_peer(&c.x)?, design_peer(&c.y)?];
            simulate_with_shaper(
                open()?,
                profile,
                plant,
                sim,
                &shapers,
                centred,
                expected_samples,
            )
        })
        .collect();
    let mut tried = Vec::new();
    let mut best: Option<(usize, RunReport)> = None;
    for (i, r) in runs.into_iter().enumerate() {
        let r = r?;
        if candidates.len() > 1 {
            let name = candidates[i]
                .x
                .as_ref()
                .map_or("none".to_string(), |s| s.kind.clone());
            tried.push((name, r.contour));
        }
        if best
            .as_ref()
            .is_none_or(|(_, b)| r.contour.rms_um < b.contour.rms_um)
        {
            best = Some((i, r));
        }
    }
    let (i, run) = best.expect("at least one candidate");
    Ok(PeerReport {
        source,
        shapers: candidates[i].clone(),
        applied: if centred { "time-centred" } else { "causal" },
        tried,
        run,
    })
}

/// `input` planned with the firmware's motion law, each axis shaped by `shapers` as the
/// firmware applies them (time-centred or causal), through the virtual printer, compared
/// with the planned path.
pub fn simulate_with_shaper<R: BufRead>(
    input: R,
    profile: &Profile,
    plant: &Profile,
    sim: SimOptions,
    shapers: &[InputShaper; 2],
    centred: bool,
    expected_samples: u64,
) -> Result<RunReport, ReportError> {
    let ts = profile.sample_time_s;
    let mut shaper = StreamShaper::with_shapers(shapers, centred, ts);
    let mut printer = VirtualPrinter::from_profile(plant, sim)?;
    let mut started = false;
    let mut g = Gather::new(expected_samples, slow_filter_samples(plant));
    let mut contour = ContourTracker::new(ts);
    let mut waiting: VecDeque<(u64, RefSample)> = VecDeque::new();
    let mut index = 0u64;
    let mut cur = (0u16, 0u32);
    let mut last_e = f64::NEG_INFINITY;
    let mut batch = Vec::new();
    let mut cmds = Vec::new();
    let mut step = |u: [f64; 2], r: &(u64, RefSample), g: &mut Gather, c: &mut ContourTracker| {
        let y = if started {
            printer.step(u)
        } else {
            started = true;
            printer.start(u).unwrap_or(u)
        };
        let (k, r) = r;
        if !r.homing {
            g.add(r, [y[0] - r.xy[0], y[1] - r.xy[1]]);
        }
        c.push_nozzle(*k as f64, y, r.printing && !r.homing);
    };
    let law = Law::firmware(profile, HostTiming::Ideal);
    let planned = plan_stream(input, profile, law, |item, samples, ann| {
        annotate(
            samples,
            is_homing(item),
            ann,
            &mut cur,
            &mut last_e,
            &mut batch,
        );
        for r in batch.drain(..) {
            contour.push_path(r.xy);
            shaper.push(r.xy, &mut cmds);
            waiting.push_back((index, r));
            index += 1;
            for u in cmds.drain(..) {
                if let Some(r) = waiting.pop_front() {
                    step(u, &r, &mut g, &mut contour);
                }
            }
        }
        Ok(())
    })?;
    let mut tail = Vec::new();
    shaper.finish_chunk(&mut cmds, &mut tail);
    let mut last = None;
    for u in cmds.drain(..) {
        if let Some(r) = waiting.pop_front() {
            step(u, &r, &mut g, &mut contour);
            last = Some(r);
        }
    }
    // The shaper's last impulses act after the path's end: compared with its end point,
    // not printing.
    if let Some((k, mut r)) = last {
        r.printing = false;
        for u in tail {
            step(u, &(k, r), &mut g, &mut contour);
        }
    }
    let contour = contour.finish();
    Ok(g.finish(&planned.names, &planned, law, contour))
}

/// How long after a hold the command's error still counts as the hold's (s): the start of
/// a print move after an unretraction, where a command that could not lead shows.
pub const NEAR_HOLD_S: f64 = 0.1;

/// The planned command's own accuracy: the controllers' command (holds included) through
/// the virtual printer, against the reference they were given, both on the command's clock.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct CommandAccuracy {
    /// Contour error while printing.
    pub contour: ContourStats,
    /// Of that, within [`NEAR_HOLD_S`] after a hold.
    pub contour_near_holds: ContourStats,
    /// Of that, elsewhere.
    pub contour_elsewhere: ContourStats,
    /// RMS tracking error per axis (µm).
    pub rms_error_um: [f64; 2],
}

/// Runs the command trace the shaping wrote ([`crate::shape::CommandRecord`]) through
/// the virtual printer built from `plant` — behind the firmware's own shaper when it is
/// kept on (`firmware_shapers`, time-centred: run causally, delayed by its lead, and
/// compared with the reference that much earlier).
pub fn simulate_commands<R: Read>(
    mut trace: R,
    plant: &Profile,
    sim: SimOptions,
    firmware_shapers: Option<&[InputShaper; 2]>,
) -> Result<CommandAccuracy, ReportError> {
    use crate::control::chain::{SampleShaper, ShaperStream};
    use crate::shape::CommandRecord;
    let ts = plant.sample_time_s;
    let mut printer = VirtualPrinter::from_profile(plant, sim)?;
    let chain = firmware_shapers
        .map(|f| SampleShaper::pair(f, ts, true))
        .transpose()?;
    let lead = chain.map_or(0, |c| c[0].lead_samples());
    let mut streams: Option<[ShaperStream; 2]> = None;
    // The records the shaped command's output still lags (the lead).
    let mut lagging: VecDeque<CommandRecord> = VecDeque::new();
    // Classes: 0 near a hold, 1 elsewhere.
    let mut contour = ContourTracker::classes(ts, 2);
    let near_n = (NEAR_HOLD_S / ts).round() as u64;
    let mut since_hold = u64::MAX;
    let (mut sq, mut n) = ([0.0; 2], 0u64);
    let mut k = 0u64;
    while let Some(now) = CommandRecord::read(&mut trace)? {
        let u = match (chain, &mut streams) {
            (None, _) => now.command,
            (Some(c), st) => {
                let st = st.get_or_insert_with(|| {
                    [
                        ShaperStream::at_rest(c[0], now.command[0]),
                        ShaperStream::at_rest(c[1], now.command[1]),
                    ]
                });
                [st[0].push(now.command[0]), st[1].push(now.command[1])]
            }
        };
        let y = if k == 0 {
            printer.start(u).unwrap_or(u)
        } else {
            printer.step(u)
        };
        lagging.push_back(now);
        if lagging.len() <= lead {
            k += 1;
            continue;
        }
        let r = lagging.pop_front().expect("lead + 1 records");
        since_hold = if r.hold {
            0
        } else {
            since_hold.saturating_add(1)
        };
        contour.push_path(r.reference);
        if r.printing {
            contour.push_nozzle_in((k - lead as u64) as f64, y, u8::from(since_hold > near_n));
        }
        for a in 0..2 {
            sq[a] += (y[a] - r.reference[a]).powi(2);
        }
        n += 1;
        k += 1;
    }
    let n = n.max(1) as f64;
    let c = contour.finish_classes();
    Ok(CommandAccuracy {
        contour: c[2],
        contour_near_holds: c[0],
        contour_elsewhere: c[1],
        rms_error_um: sq.map(|s| 1e3 * (s / n).sqrt()),
    })
}
