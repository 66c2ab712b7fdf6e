//! Controllers as streams: reference samples of both axes go in one at a time, command
//! samples come out in order, a fixed number of samples later (the controller's preview),
//! so a print of any length is shaped in bounded memory.
//!
//! A *chunk* is the motion between two sync points: it starts and ends at rest. At the end
//! of a chunk [`StreamShaper::finish_chunk`] pads the reference with its final rest value
//! until every sample has its command, then keeps going until the command itself has
//! settled onto that value (FBF commands keep correcting for a moment after the reference
//! stops): those extra samples are the chunk's *tail*. The controllers then start a new
//! horizon from rest; the hybrid controller keeps what it has learnt.
//!
//! The hybrid controller learns from a virtual printer run in the loop, batch by batch
//! (paper Eq. 27–28), on exactly the command stream that is emitted, tails included.
//!
//! When that printer's axes are independent, each axis runs whole blocks of batches on a
//! worker thread of its own (the axis loop travels with the blocks) while the calling
//! thread goes on planning and writing; commands come out a few blocks later, bit for bit
//! those of the one-thread loop ([`AxisMode`]).

use std::collections::VecDeque;
use std::sync::{mpsc, Arc};

use super::fbs::{FbfBasis, Hold, StandardFbf};
use super::hybrid::{HybridFbf, Measured};
use super::shaper::InputShaper;
use super::track::{Controller, TrackError};
use crate::control::chain::{SampleShaper, ShaperStream};
use crate::io::recording::{Channels, RecordingError, RecordingReader, Resampler, Row};
use crate::model::{SimOptions, VirtualAxis, VirtualPrinter};
use crate::profile::Profile;

/// What training from a recording did, per axis `[x, y]`.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct PretrainSummary {
    /// The measured channel used (`"pos"` or `"acc"`), if the axis was trained.
    pub channel: [Option<&'static str>; 2],
    /// Samples (at Ts) trained on.
    pub samples: [u64; 2],
    /// Whether the trust gate accepted the model at the end of the recording.
    pub trusted: [bool; 2],
}

/// Longest settling tail after a chunk (s).
pub const MAX_TAIL_S: f64 = 0.3;

/// Hybrid work shorter than this (samples) runs both axes on the calling thread: waking a
/// second thread costs more than half of a 20-sample batch (measured: a 2-core run of the
/// improved hybrid spent half its time in the scheduler with `rayon::join` per 20-sample
/// batch).
pub const PARALLEL_MIN_SAMPLES: usize = 50;

/// Reference samples the hybrid stream collects before the two axes run their batches on
/// two threads (when the printer in the loop has no x–y coupling, the axes are
/// independent): one hand-over per second of motion at 1 kHz, against ≈ 5 ms of work per
/// axis, so the hand-over costs well under 1 %. The command comes out this much later
/// than the preview alone; nothing else changes (the commands are the same, bit for bit).
pub const PARALLEL_BLOCK_SAMPLES: usize = 1000;

/// Runs `a` and `b`, on two threads when `parallel` (and the pool has two).
fn both(parallel: bool, a: impl FnOnce() + Send, b: impl FnOnce() + Send) {
    if parallel && rayon::current_num_threads() > 1 {
        rayon::join(a, b);
    } else {
        a();
        b();
    }
}

/// How the hybrid loop runs its axes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum AxisMode {
    /// One printer for both axes, stepped batch by batch (printers whose x and y are
    /// coupled; the reference the other modes are tested against).
    Lockstep,
    /// Whole blocks of [`PARALLEL_BLOCK_SAMPLES`], both axes at once on two threads while
    /// the caller waits.
    Blocks,
    /// Whole blocks on two worker threads of the stream's own while the caller goes on
    /// planning and writing: a block's commands are collected when the next block is
    /// handed over (or the chunk ends), one block later than [`AxisMode::Blocks`] gives
    /// them. Same commands, bit for bit.
    Pipelined,
}

impl AxisMode {
    /// Pipelined when the calling thread has cores to share with two workers; blocks on
    /// the caller's thread pool inside a parallel job (files shaped in parallel already
    /// fill the cores) or with one thread (`RAYON_NUM_THREADS=1`).
    fn for_this_thread() -> AxisMode {
        if rayon::current_thread_index().is_none() && rayon::current_num_threads() > 1 {
            AxisMode::Pipelined
        } else {
            AxisMode::Blocks
        }
    }
}

/// Blocks the pipeline may have queued before the caller waits for the oldest: the workers
/// never wait for each other, nor for the caller while it plans and writes, and commands
/// come out at most this many blocks later than [`AxisMode::Blocks`] gives them.
pub const PIPELINE_DEPTH: usize = 4;

/// One block of one axis for a worker: the axis loop goes along when the worker does not
/// hold it; `give_back` asks for it back after the block.
struct AxisJob {
    axis: Option<AxisLoop>,
    refs: Vec<f64>,
    /// Hold ranges relative to `refs[0]`.
    holds: Vec<(i64, i64)>,
    batches: usize,
    window: usize,
    batch: usize,
    give_back: bool,
}

/// A finished block: its commands, and the axis loop when it was asked back.
struct AxisDone {
    cmd: Vec<f64>,
    axis: Option<AxisLoop>,
}

/// A thread that runs one axis' blocks in the order they come, holding the axis loop
/// between them.
struct AxisWorker {
    jobs: Option<mpsc::Sender<AxisJob>>,
    done: mpsc::Receiver<AxisDone>,
    thread: Option<std::thread::JoinHandle<()>>,
    /// A finished block received before the other axis' one.
    staged: Option<AxisDone>,
}

impl AxisWorker {
    fn spawn(name: &str) -> std::io::Result<AxisWorker> {
        let (jobs, inbox) = mpsc::channel::<AxisJob>();
        let (finished, done) = mpsc::channel();
        let thread = std::thread::Builder::new()
            .name(format!("hfbf-axis-{name}"))
            .spawn(move || {
                let mut held: Option<AxisLoop> = None;
                for job in inbox {
                    if job.axis.is_some() {
                        held = job.axis;
                    }
                    let mut cmd = Vec::with_capacity(job.batches * job.batch);
                    if job.batches > 0 {
                        let axis = held.as_mut().expect("the axis loop came with a job");
                        axis.run(
                            &job.refs,
                            &job.holds,
                            job.batches,
                            job.window,
                            job.batch,
                            &mut cmd,
                        );
                    }
                    let axis = if job.give_back { held.take() } else { None };
                    if finished.send(AxisDone { cmd, axis }).is_err() {
                        break;
                    }
                }
            })?;
        Ok(AxisWorker {
            jobs: Some(jobs),
            done,
            thread: Some(thread),
            staged: None,
        })
    }

    fn send(&mut self, job: AxisJob) {
        let jobs = self.jobs.as_ref().expect("worker running");
        if jobs.send(job).is_err() {
            self.rethrow();
        }
    }

    /// Stages the next finished block, waiting for it when `wait`; whether one is staged.
    fn stage(&mut self, wait: bool) -> bool {
        if self.staged.is_none() {
            self.staged = if wait {
                match self.done.recv() {
                    Ok(d) => Some(d),
                    Err(_) => self.rethrow(),
                }
            } else {
                match self.done.try_recv() {
                    Ok(d) => Some(d),
                    Err(mpsc::TryRecvError::Empty) => None,
                    Err(mpsc::TryRecvError::Disconnected) => self.rethrow(),
                }
            };
        }
        self.staged.is_some()
    }

    /// The worker has stopped, which only a panic in it does: raise it here.
    fn rethrow(&mut self) -> ! {
        match self.thread.take().map(std::thread::JoinHandle::join) {
            Some(Err(payload)) => std::panic::resume_unwind(payload),
            _ => panic!("an axis worker stopped"),
        }
    }
}

impl Drop for AxisWorker {
    fn drop(&mut self) {
        self.jobs = None; // ends the worker's loop
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The two workers of a pipelined hybrid loop and the blocks queued with them.
struct Pipeline {
    workers: [AxisWorker; 2],
    /// Blocks sent and not yet received (the same for both axes).
    outstanding: usize,
}

impl Pipeline {
    fn start() -> std::io::Result<Pipeline> {
        Ok(Pipeline {
            workers: [AxisWorker::spawn("x")?, AxisWorker::spawn("y")?],
            outstanding: 0,
        })
    }

    /// Queues a block of `batches` batches over `refs` (per axis), with the axis loops
    /// when the workers do not hold them.
    fn send(
        &mut self,
        axes: Option<[AxisLoop; 2]>,
        refs: [Vec<f64>; 2],
        holds: &[(i64, i64)],
        (batches, window, batch): (usize, usize, usize),
        give_back: bool,
    ) {
        let mut axes = axes.map(|[x, y]| [Some(x), Some(y)]).unwrap_or_default();
        for ((w, refs), axis) in self.workers.iter_mut().zip(refs).zip(&mut axes) {
            w.send(AxisJob {
                axis: axis.take(),
                refs,
                holds: holds.to_vec(),
                batches,
                window,
                batch,
                give_back,
            });
        }
        self.outstanding += 1;
    }

    /// Moves the commands of finished blocks to `ready`, in order, waiting until at most
    /// `keep` blocks are outstanding; returns the axis loops if they came back.
    fn receive(&mut self, keep: usize, ready: &mut Vec<[f64; 2]>) -> Option<[AxisLoop; 2]> {
        let mut back = None;
        while self.outstanding > 0 {
            let wait = self.outstanding > keep;
            let [wx, wy] = &mut self.workers;
            // Both staged (evaluated in full: each axis stages what it has).
            if !(wx.stage(wait) & wy.stage(wait)) {
                break;
            }
            let (dx, dy) = (wx.staged.take().unwrap(), wy.staged.take().unwrap());
            ready.extend(dx.cmd.iter().zip(&dy.cmd).map(|(&x, &y)| [x, y]));
            if let (Some(x), Some(y)) = (dx.axis, dy.axis) {
                back = Some([x, y]);
            }
            self.outstanding -= 1;
        }
        back
    }
}

/// Where the command of both axes must stand still: ranges of chunk samples (inclusive),
/// in order — the firmware runs an extruder-only or z-only move there.
#[derive(Debug, Clone, Default)]
struct HoldRanges(VecDeque<(u64, u64)>);

impl HoldRanges {
    fn add(&mut self, from: u64, to: u64) {
        match self.0.back_mut() {
            Some(last) if from <= last.1 + 1 => last.1 = last.1.max(to),
            _ => self.0.push_back((from, to)),
        }
    }

    /// The ranges meeting samples `start..start + len`, relative to `start` (a range that
    /// began before has a negative start).
    fn within(&self, start: u64, len: usize) -> Vec<(i64, i64)> {
        let end = start + len as u64;
        self.0
            .iter()
            .filter(|(f, t)| *t >= start && *f < end)
            .map(|&(f, t)| (f as i64 - start as i64, t as i64 - start as i64))
            .collect()
    }

    /// Forgets ranges that end before sample `before`.
    fn prune(&mut self, before: u64) {
        while self.0.front().is_some_and(|r| r.1 < before) {
            self.0.pop_front();
        }
    }
}

/// How one axis stands in a hold that runs on past its last applied batch: the value it
/// stands at.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct HoldState {
    value: Option<f64>,
}

impl HoldState {
    /// The holds of a window from ranges relative to its start. `start` is the position the
    /// machine rests at when this is a chunk's first window (a hold from its first sample
    /// stands there: the machine has not moved yet).
    fn window(&self, ranges: &[(i64, i64)], window: usize, start: Option<f64>) -> Vec<Hold> {
        let mut holds: Vec<Hold> = ranges
            .iter()
            .filter(|(_, t)| *t >= 0)
            .map(|&(f, t)| Hold {
                from: f.max(0) as usize,
                to: (t as usize).min(window - 1),
                value: match (f, start) {
                    (f, _) if f < 0 => self.value,
                    (0, Some(r0)) => Some(r0),
                    _ => None,
                },
            })
            .collect();
        // A chunk's first window models the axis at rest in equilibrium with the first
        // command sample, whatever it is; with a hold ahead the solve could start the
        // command away from where the machine stands: it starts there.
        if let (Some(r0), Some(first)) = (start, holds.first()) {
            if first.from > 0 {
                holds.insert(
                    0,
                    Hold {
                        from: 0,
                        to: 0,
                        value: Some(r0),
                    },
                );
            }
        }
        holds
    }

    /// Makes a batch's commands stand still over the ranges (relative to the batch start):
    /// at the value the command had where the hold began. Returns whether anything changed.
    fn apply(&mut self, ranges: &[(i64, i64)], cmd: &mut [f64]) -> bool {
        let n = cmd.len() as i64;
        let mut changed = false;
        let mut next = None;
        for &(f, t) in ranges {
            if t < 0 || f >= n {
                continue;
            }
            let c = if f < 0 {
                self.value.unwrap_or(cmd[0])
            } else {
                cmd[f as usize]
            };
            for u in &mut cmd[f.max(0) as usize..=(t.min(n - 1) as usize)] {
                if *u != c {
                    *u = c;
                    changed = true;
                }
            }
            if t >= n {
                next = Some(c);
            }
        }
        self.value = next;
        changed
    }
}

/// Hold ranges relative to batch `i` of a block whose ranges are relative to its start.
fn shifted(ranges: &[(i64, i64)], by: usize) -> Vec<(i64, i64)> {
    ranges
        .iter()
        .map(|&(f, t)| (f - by as i64, t - by as i64))
        .collect()
}

/// A two-axis (x, y) streaming controller.
pub struct StreamShaper {
    kind: Kind,
    /// Reference samples waiting for their command.
    pending: VecDeque<[f64; 2]>,
    /// Chunk index of `pending[0]` (the padding after a chunk's end counts on).
    pending_base: u64,
    /// Samples pushed in the current chunk.
    chunk_samples: u64,
    /// The settle threshold of tails (mm).
    settle_mm: f64,
    /// The last reference sample pushed, and the last command produced.
    last_seen: Option<[f64; 2]>,
    last_cmd: Option<[f64; 2]>,
    ts_s: f64,
    /// The travel range of x and y (mm): no command leaves it.
    range: [(f64, f64); 2],
    /// What the travel range cost, per axis.
    range_limits: RangeLimits,
    /// Where the command must stand still (holds), in chunk samples.
    holds: HoldRanges,
    /// With the firmware's shaper kept on: its lead (samples, [`crate::control::chain`]),
    /// by which the controllers' reference is delayed.
    lead: usize,
}

/// Compensation given up at the edges of the travel range, per axis `[x, y]`.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct RangeLimits {
    /// Command samples that would have left the travel range.
    pub samples: [u64; 2],
    /// The most compensation given up at one sample (mm).
    pub max_mm: [f64; 2],
}

#[allow(clippy::large_enum_variant)]
enum Kind {
    None,
    Shaper {
        /// Reference history for the convolution: index 0 is sample `base` of the chunk.
        history: VecDeque<[f64; 2]>,
        /// Per axis and impulse: amplitude, whole-sample shift, fraction.
        taps: [Vec<(f64, i64, f64)>; 2],
        /// Largest look-ahead (samples) and look-back over all taps.
        ahead: i64,
        behind: i64,
        /// Chunk index of the next command sample to produce.
        next: i64,
        /// Chunk index of `history[0]`.
        base: i64,
        /// The command of each axis while it stands in a hold.
        held: [Option<f64>; 2],
    },
    Fbs {
        ctl: [StandardFbf; 2],
        window: usize,
        batch: usize,
        hold: [HoldState; 2],
    },
    Hybrid {
        /// The axis loops; `None` while the pipeline's workers hold them.
        axes: Option<Box<[AxisLoop; 2]>>,
        /// How the axes run (lockstep exactly when `coupled` is set).
        mode: AxisMode,
        /// The pipeline's threads, started with its first block.
        pipeline: Option<Box<Pipeline>>,
        /// Commands collected from the workers, not yet handed out.
        ready: Vec<[f64; 2]>,
        /// The printer the controller learns from when its x and y are coupled (both axes
        /// step together, batch by batch); independent axes carry their own.
        coupled: Option<Box<VirtualPrinter>>,
        coupled_started: bool,
        window: usize,
        batch: usize,
        /// Padding a chunk's end: batches run as soon as their window is complete.
        finishing: bool,
    },
}

/// One axis of the hybrid loop run on its own: the controller, the printer axis it learns
/// from, and the axis' travel range. Axes whose virtual printer has no coupling between x
/// and y are independent, so each runs a whole block of batches on its own thread.
#[derive(Debug, Clone)]
struct AxisLoop {
    ctl: HybridFbf,
    /// The printer axis in the loop; `None` when the printer is coupled (stepped by the
    /// stream for both axes) or after training from a recording.
    plant: Option<VirtualAxis>,
    plant_started: bool,
    /// The axis' travel range (mm).
    range: (f64, f64),
    /// Compensation given up at the range edges: samples, and the most at one sample (mm).
    limited_samples: u64,
    limited_max_mm: f64,
    /// Scratch buffers of one batch.
    cmd: Vec<f64>,
    measured: Vec<f64>,
    /// How the axis stands in a hold running on past the last batch.
    hold: HoldState,
    /// The firmware's shaper kept on, and its state ahead of `plant` (started with it).
    firmware: Option<SampleShaper>,
    firmware_state: Option<ShaperStream>,
}

impl AxisLoop {
    /// The commands of one batch for the window reference `window_ref`, standing still over
    /// the hold ranges (relative to the window start) and kept inside the travel range
    /// (the controller told what is really applied).
    fn command(&mut self, window_ref: &[f64], holds: &[(i64, i64)]) -> &[f64] {
        let start = self.ctl.is_first_window().then(|| window_ref[0]);
        let h = self.hold.window(holds, window_ref.len(), start);
        self.ctl.next_batch_holding(window_ref, &h, &mut self.cmd);
        let limited = limit_axis_to_range(
            self.range,
            &mut self.cmd,
            window_ref,
            &mut self.limited_samples,
            &mut self.limited_max_mm,
        );
        if self.hold.apply(holds, &mut self.cmd) | limited {
            self.ctl.override_batch(&self.cmd);
        }
        &self.cmd
    }

    /// What the printer's axis receives for the command sample `u`: `u` itself, or what
    /// the kept firmware shaper makes of it (started at rest at `u` when `start`).
    fn firmware_input(&mut self, u: f64, start: bool) -> f64 {
        match self.firmware {
            None => u,
            Some(s) => {
                if start || self.firmware_state.is_none() {
                    self.firmware_state = Some(ShaperStream::at_rest(s, u));
                }
                self.firmware_state.as_mut().expect("started").push(u)
            }
        }
    }

    /// One whole batch on this axis' own printer (or the model's own predictions).
    fn batch(&mut self, window_ref: &[f64], holds: &[(i64, i64)], out: &mut Vec<f64>) {
        self.command(window_ref, holds);
        self.measured.clear();
        if self.plant.is_some() {
            let mut rest = 0;
            if !self.plant_started {
                self.plant_started = true;
                // CONTRACTS §1: the axis starts at rest in equilibrium.
                let u0 = self.firmware_input(self.cmd[0], true);
                let plant = self.plant.as_mut().expect("checked");
                self.measured.push(plant.start(u0).unwrap_or(u0));
                rest = 1;
            }
            if self.firmware.is_some() {
                let shaped: Vec<f64> = (rest..self.cmd.len())
                    .map(|k| self.firmware_input(self.cmd[k], false))
                    .collect();
                let plant = self.plant.as_mut().expect("checked");
                plant.run_batch_into(&shaped, &mut self.measured);
            } else {
                let plant = self.plant.as_mut().expect("checked");
                plant.run_batch_into(&self.cmd[rest..], &mut self.measured);
            }
        }
        match &mut self.plant {
            Some(_) => {}
            None => self.measured = self.ctl.predict_pending(),
        }
        self.ctl.observe(&self.measured);
        self.ctl.take_stats();
        out.extend_from_slice(&self.cmd);
    }

    /// `batches` batches over `refs` (this axis' pending reference): batch i shapes the
    /// window starting at sample i·N_p. `holds` are relative to `refs[0]`.
    fn run(
        &mut self,
        refs: &[f64],
        holds: &[(i64, i64)],
        batches: usize,
        window: usize,
        batch: usize,
        out: &mut Vec<f64>,
    ) {
        for i in 0..batches {
            let h = shifted(holds, i * batch);
            self.batch(&refs[i * batch..i * batch + window], &h, out);
        }
    }
}

/// Keeps one axis' batch of commands inside its travel range `(lo, hi)`: where a command
/// would leave it, the compensation (command − reference) is cut back to what the range
/// leaves room for. The reference is inside the range (the interpreter refuses moves
/// outside it). Counts what was given up; returns whether anything changed.
fn limit_axis_to_range(
    (lo, hi): (f64, f64),
    cmd: &mut [f64],
    refs: &[f64],
    samples: &mut u64,
    max_mm: &mut f64,
) -> bool {
    if !(lo.is_finite() || hi.is_finite()) {
        return false;
    }
    let mut changed = false;
    for (u, &r) in cmd.iter_mut().zip(refs) {
        let v = u.clamp(lo.min(r), hi.max(r));
        if v != *u {
            *samples += 1;
            *max_mm = max_mm.max((v - *u).abs());
            *u = v;
            changed = true;
        }
    }
    changed
}

impl StreamShaper {
    /// A streaming controller for both axes: `model` gives the linear models the
    /// controllers use, `plant` the virtual printer the hybrid controller learns from.
    /// `settle_mm` is how close the command must come to the final rest value before a
    /// chunk's tail ends.
    pub fn new(
        controllers: [Controller; 2],
        model: &Profile,
        plant: &Profile,
        sim: SimOptions,
        settle_mm: f64,
    ) -> Result<StreamShaper, TrackError> {
        Self::build(
            controllers,
            model,
            plant,
            sim,
            settle_mm,
            AxisMode::for_this_thread(),
        )
    }

    /// [`StreamShaper::new`] for a firmware that keeps its own input shaper on
    /// (`firmware`, x and y; time-centred as Klipper applies it, or causal as Marlin's
    /// `M593`): the FBF controllers design through it
    /// ([`crate::control::chain`]) and the printer in the loop runs it.
    pub fn through_firmware_shaper(
        controllers: [Controller; 2],
        model: &Profile,
        plant: &Profile,
        sim: SimOptions,
        settle_mm: f64,
        firmware: &[InputShaper; 2],
        centred: bool,
    ) -> Result<StreamShaper, TrackError> {
        let shapers = SampleShaper::pair(firmware, model.sample_time_s, centred)?;
        Self::build_through(
            controllers,
            model,
            plant,
            sim,
            settle_mm,
            AxisMode::for_this_thread(),
            Some(shapers),
        )
    }

    /// [`StreamShaper::new`] with the hybrid loop's axes run as `mode` says (a printer
    /// with coupled axes always runs in lockstep).
    fn build(
        controllers: [Controller; 2],
        model: &Profile,
        plant: &Profile,
        sim: SimOptions,
        settle_mm: f64,
        mode: AxisMode,
    ) -> Result<StreamShaper, TrackError> {
        Self::build_through(controllers, model, plant, sim, settle_mm, mode, None)
    }

    fn build_through(
        controllers: [Controller; 2],
        model: &Profile,
        plant: &Profile,
        sim: SimOptions,
        settle_mm: f64,
        mode: AxisMode,
        firmware: Option<[SampleShaper; 2]>,
    ) -> Result<StreamShaper, TrackError> {
        let ts_s = model.sample_time_s;
        let basis = |a: usize, cfg: crate::control::fbs::FbfConfig| {
            let m = [&model.axes.x.model, &model.axes.y.model][a];
            Arc::new(match firmware {
                Some(f) => FbfBasis::with_firmware_shaper(m, f[a], ts_s, cfg),
                None => FbfBasis::new(m, ts_s, cfg),
            })
        };
        let fbf = matches!(controllers[0], Controller::Fbs(_) | Controller::Hybrid(..));
        let lead = match firmware {
            Some(f) if fbf => f[0].lead_samples(),
            _ => 0,
        };
        let axes = [&model.axes.x.model, &model.axes.y.model];
        // Both axes run the same kind of controller, the same windows and batches (their
        // knot spacings may differ).
        let cfgs = controllers.map(|c| match c {
            Controller::Fbs(cfg) | Controller::Hybrid(cfg, _) => Some(cfg),
            _ => None,
        });
        if let [Some(x), Some(y)] = cfgs {
            assert_eq!(
                (x.window, x.batch),
                (y.window, y.batch),
                "both axes run the same windows and batches"
            );
        }
        let cfg_of = |a: usize| cfgs[a].expect("an FBF controller on both axes");
        let kind = match controllers[0] {
            Controller::None => Kind::None,
            Controller::Shaper(k) => Self::shaper_kind(
                &[
                    InputShaper::for_axis(k, axes[0])?,
                    InputShaper::for_axis(k, axes[1])?,
                ],
                ts_s,
                true,
            ),
            Controller::Fbs(cfg) => Kind::Fbs {
                ctl: std::array::from_fn(|a| StandardFbf::new(basis(a, cfg_of(a)))),
                window: cfg.window,
                batch: cfg.batch,
                hold: Default::default(),
            },
            Controller::Hybrid(cfg, hcfg) => {
                let lim = [&model.axes.x.limits, &model.axes.y.limits];
                let printer = VirtualPrinter::from_profile(plant, sim)?;
                let mode = if printer.is_coupled() {
                    AxisMode::Lockstep
                } else {
                    mode
                };
                let (coupled, plants) = if mode == AxisMode::Lockstep {
                    (Some(Box::new(printer)), [None, None])
                } else {
                    let [px, py] = printer.into_axes().expect("independent axes");
                    (None, [Some(px), Some(py)])
                };
                let mut plants = plants.into_iter();
                Kind::Hybrid {
                    mode,
                    pipeline: None,
                    ready: Vec::new(),
                    axes: Some(Box::new(std::array::from_fn(|a| AxisLoop {
                        ctl: HybridFbf::new(basis(a, cfg_of(a)), hcfg),
                        plant: plants.next().flatten(),
                        plant_started: false,
                        range: (lim[a].position_min_mm, lim[a].position_max_mm),
                        limited_samples: 0,
                        limited_max_mm: 0.0,
                        cmd: Vec::with_capacity(cfg.batch),
                        measured: Vec::with_capacity(cfg.batch),
                        hold: HoldState::default(),
                        firmware: firmware.map(|f| f[a]),
                        firmware_state: None,
                    }))),
                    coupled,
                    coupled_started: false,
                    window: cfg.window,
                    batch: cfg.batch,
                    finishing: false,
                }
            }
        };
        let lim = [&model.axes.x.limits, &model.axes.y.limits];
        Ok(StreamShaper {
            kind,
            pending: VecDeque::new(),
            pending_base: 0,
            chunk_samples: 0,
            settle_mm,
            last_seen: None,
            last_cmd: None,
            ts_s,
            range: std::array::from_fn(|a| (lim[a].position_min_mm, lim[a].position_max_mm)),
            range_limits: RangeLimits::default(),
            holds: HoldRanges::default(),
            lead,
        })
    }

    /// A stream that applies `shapers` (x, y) to the reference as a firmware applies its
    /// own input shaper: time-centred (`centred`, Klipper's `kin_shaper.c`) or causal
    /// (each impulse after the command, Marlin's `M593` echo). `ts_s` is the sample time.
    pub fn with_shapers(shapers: &[InputShaper; 2], centred: bool, ts_s: f64) -> StreamShaper {
        StreamShaper {
            kind: Self::shaper_kind(shapers, ts_s, centred),
            pending: VecDeque::new(),
            pending_base: 0,
            chunk_samples: 0,
            settle_mm: 1e-6,
            last_seen: None,
            last_cmd: None,
            ts_s,
            range: [(f64::NEG_INFINITY, f64::INFINITY); 2],
            range_limits: RangeLimits::default(),
            holds: HoldRanges::default(),
            lead: 0,
        }
    }

    /// The streaming convolution of `shapers` (linear interpolation between samples).
    fn shaper_kind(shapers: &[InputShaper; 2], ts_s: f64, centred: bool) -> Kind {
        let taps: [Vec<(f64, i64, f64)>; 2] = std::array::from_fn(|a| {
            let s = &shapers[a];
            let delays = if centred {
                s.centred_times_s()
            } else {
                s.times_s.clone()
            };
            s.amplitudes
                .iter()
                .zip(delays)
                .map(|(&amp, delay_s)| {
                    let shift = -delay_s / ts_s;
                    let whole = shift.floor();
                    (amp, whole as i64, shift - whole)
                })
                .collect()
        });
        let ahead = taps
            .iter()
            .flatten()
            .map(|t| t.1 + 1)
            .max()
            .unwrap_or(0)
            .max(0);
        let behind = taps
            .iter()
            .flatten()
            .map(|t| -t.1)
            .max()
            .unwrap_or(0)
            .max(0);
        Kind::Shaper {
            history: VecDeque::new(),
            taps,
            ahead,
            behind,
            next: 0,
            base: 0,
            held: [None; 2],
        }
    }

    /// Trains the hybrid controllers on a recorded run (CONTRACTS §4), resampled to Ts,
    /// then freezes them: shaping continues on the model's own predictions instead of a
    /// virtual printer. Axes without a command and a measured channel are not trained.
    pub fn pretrain<R: std::io::BufRead>(
        &mut self,
        rec: &mut RecordingReader<R>,
    ) -> Result<PretrainSummary, RecordingError> {
        let ch = rec.channels;
        self.pretrain_rows(ch, || rec.next_row())
    }

    /// [`StreamShaper::pretrain`] from rows of any source (`next` gives them in time
    /// order, `Ok(None)` at the end), with these channels present.
    pub fn pretrain_rows(
        &mut self,
        ch: Channels,
        mut next: impl FnMut() -> Result<Option<Row>, RecordingError>,
    ) -> Result<PretrainSummary, RecordingError> {
        self.land();
        let Kind::Hybrid {
            axes: Some(axes),
            coupled,
            mode,
            batch,
            ..
        } = &mut self.kind
        else {
            return Ok(PretrainSummary::default());
        };
        let mut summary = PretrainSummary::default();
        for a in 0..2 {
            summary.channel[a] = if ch.cmd[a] && ch.pos[a] {
                Some("pos")
            } else if ch.cmd[a] && ch.acc[a] {
                Some("acc")
            } else {
                None
            };
        }
        let mut rs = Resampler::new(self.ts_s);
        let mut grid = Vec::new();
        let mut buf: Vec<Row> = Vec::with_capacity(*batch);
        let train = |rows: &[Row], axes: &mut [AxisLoop; 2], summary: &mut PretrainSummary| {
            for (a, c) in axes.iter_mut().map(|l| &mut l.ctl).enumerate() {
                let Some(channel) = summary.channel[a] else {
                    continue;
                };
                let cmd: Vec<f64> = rows.iter().map(|r| r.cmd[a]).collect();
                let m: Vec<f64> = rows
                    .iter()
                    .map(|r| if channel == "pos" { r.pos[a] } else { r.acc[a] })
                    .collect();
                c.pretrain(
                    &cmd,
                    if channel == "pos" {
                        Measured::Position(&m)
                    } else {
                        Measured::Acceleration(&m)
                    },
                );
                summary.samples[a] += rows.len() as u64;
            }
        };
        while let Some(row) = next()? {
            rs.push(row, &mut grid);
            for r in grid.drain(..) {
                buf.push(r);
                if buf.len() == *batch {
                    train(&buf, axes, &mut summary);
                    buf.clear();
                }
            }
        }
        if !buf.is_empty() {
            train(&buf, axes, &mut summary);
        }
        for (a, l) in axes.iter_mut().enumerate() {
            summary.trusted[a] = l.ctl.trusted();
            l.ctl.freeze();
            l.plant = None;
        }
        // No printer in the loop any more: each axis runs on its own predictions.
        *coupled = None;
        if *mode == AxisMode::Lockstep {
            *mode = AxisMode::for_this_thread();
        }
        Ok(summary)
    }

    /// The hybrid axis loops once back from the workers (a block with them is collected
    /// first: its commands wait for the next push or chunk end); `None` for the other
    /// controllers.
    fn loops(&mut self) -> Option<&mut [AxisLoop; 2]> {
        self.land();
        match &mut self.kind {
            Kind::Hybrid { axes, .. } => Some(axes.as_deref_mut().expect("landed")),
            _ => None,
        }
    }

    /// Takes the axis loops back from the pipeline's workers, if they hold them, once
    /// every block queued with them is done (its commands to `ready`).
    fn land(&mut self) {
        let Kind::Hybrid {
            axes: axes @ None,
            pipeline: Some(pipe),
            ready,
            window,
            batch,
            ..
        } = &mut self.kind
        else {
            return;
        };
        pipe.send(None, Default::default(), &[], (0, *window, *batch), true);
        let back = pipe
            .receive(0, ready)
            .expect("the workers give the axis loops back");
        *axes = Some(Box::new(back));
    }

    /// Hands out the commands collected from the workers.
    fn take_ready(&mut self, out: &mut Vec<[f64; 2]>) {
        if let Kind::Hybrid { ready, .. } = &mut self.kind {
            out.append(ready);
        }
    }

    /// Batches in which the hybrid controllers' sanity bound replaced the hybrid command by
    /// the standard one (both axes), so far.
    pub fn hybrid_fallbacks(&mut self) -> u64 {
        self.loops()
            .map_or(0, |axes| axes.iter().map(|l| l.ctl.fallbacks()).sum())
    }

    /// The compensation the travel range made the controllers give up so far.
    pub fn range_limits(&mut self) -> RangeLimits {
        let mut r = self.range_limits;
        if let Some(axes) = self.loops() {
            for (a, l) in axes.iter().enumerate() {
                r.samples[a] += l.limited_samples;
                r.max_mm[a] = r.max_mm[a].max(l.limited_max_mm);
            }
        }
        r
    }

    /// Keeps a batch of commands of both axes inside the travel range (see
    /// [`limit_axis_to_range`]) before they are applied, so the controllers' models and the
    /// printer in the loop run what is emitted and the next windows correct for it.
    /// Returns whether anything changed.
    fn limit_to_range(&mut self, cmd: &mut [Vec<f64>; 2], refs: &[Vec<f64>; 2]) -> bool {
        let mut changed = false;
        for a in 0..2 {
            changed |= limit_axis_to_range(
                self.range[a],
                &mut cmd[a],
                &refs[a],
                &mut self.range_limits.samples[a],
                &mut self.range_limits.max_mm[a],
            );
        }
        changed
    }

    /// Sample time (s).
    pub fn ts_s(&self) -> f64 {
        self.ts_s
    }

    /// How many samples the command lags the reference at most (the preview).
    pub fn latency_samples(&self) -> usize {
        match &self.kind {
            Kind::None => 0,
            Kind::Shaper { ahead, .. } => *ahead as usize,
            Kind::Fbs { window, .. } | Kind::Hybrid { window, .. } => *window,
        }
    }

    /// Pushes the next reference sample (x, y in mm); appends the commands that became
    /// final to `out`.
    pub fn push(&mut self, r: [f64; 2], out: &mut Vec<[f64; 2]>) {
        if self.chunk_samples == 0 && self.last_cmd.is_some_and(|u| u != r) {
            // The machine was moved between chunks (homing): the virtual printer starts
            // again at rest there.
            if let Some(axes) = self.loops() {
                axes.iter_mut().for_each(|l| l.plant_started = false);
            }
            if let Kind::Hybrid {
                coupled_started, ..
            } = &mut self.kind
            {
                *coupled_started = false;
            }
        }
        let before = out.len();
        if self.chunk_samples == 0 {
            // Through a kept firmware shaper the controllers track the reference delayed
            // by its lead: the chunk starts with that many samples at rest.
            for _ in 0..self.lead {
                self.push_inner(r, out);
            }
        }
        self.chunk_samples += 1;
        self.last_seen = Some(r);
        self.push_inner(r, out);
        if out.len() > before {
            self.last_cmd = out.last().copied();
        }
    }

    fn push_inner(&mut self, r: [f64; 2], out: &mut Vec<[f64; 2]>) {
        match &mut self.kind {
            Kind::None => out.push(r),
            Kind::Shaper { .. } => {
                self.shaper_push(r);
                self.shaper_drain(out);
            }
            Kind::Fbs { window, .. } => {
                let window = *window;
                self.pending.push_back(r);
                while self.pending.len() >= window {
                    self.batch(out);
                }
            }
            Kind::Hybrid { .. } => {
                self.pending.push_back(r);
                self.hybrid_blocks(out);
                self.take_ready(out);
            }
        }
    }

    /// Runs the hybrid batches whose windows are complete: a coupled printer batch by
    /// batch for both axes together; independent axes once [`PARALLEL_BLOCK_SAMPLES`] are
    /// waiting (or at once while a chunk's end is padded), each axis over the whole block
    /// on its own thread — pipelined, the block goes to the workers and this returns at
    /// once (the previous block collected first, its commands to `ready`).
    fn hybrid_blocks(&mut self, out: &mut Vec<[f64; 2]>) {
        let Kind::Hybrid {
            mode,
            window,
            batch,
            finishing,
            ..
        } = &self.kind
        else {
            unreachable!("only the hybrid controller runs in blocks")
        };
        let (window, batch, finishing) = (*window, *batch, *finishing);
        let mode = *mode;
        if mode == AxisMode::Lockstep {
            while self.pending.len() >= window {
                self.batch(out);
            }
            return;
        }
        let n = self.pending.len();
        if n < window {
            return;
        }
        let available = (n - window) / batch + 1;
        let block = PARALLEL_BLOCK_SAMPLES.div_ceil(batch).max(1);
        if available < block && !finishing {
            return;
        }
        let len = (available - 1) * batch + window;
        let refs: [Vec<f64>; 2] =
            std::array::from_fn(|a| self.pending.iter().take(len).map(|r| r[a]).collect());
        let start = self.pending_start();
        let holds = self.holds.within(start, len);
        self.pending.drain(..available * batch);
        self.pending_base += (available * batch) as u64;
        self.holds.prune(self.pending_start());
        if mode == AxisMode::Pipelined && !finishing {
            let Kind::Hybrid {
                axes,
                pipeline,
                ready,
                mode: stored_mode,
                ..
            } = &mut self.kind
            else {
                unreachable!()
            };
            if pipeline.is_none() {
                match Pipeline::start() {
                    Ok(p) => *pipeline = Some(Box::new(p)),
                    Err(_) => {
                        // No threads to be had: the caller's thread runs the blocks.
                        *stored_mode = AxisMode::Blocks;
                    }
                }
            }
            if let Some(pipe) = pipeline {
                let carry = axes.take().map(|b| *b);
                pipe.send(carry, refs, &holds, (available, window, batch), false);
                pipe.receive(PIPELINE_DEPTH, ready);
                return;
            }
        }
        self.land();
        let Kind::Hybrid { axes, ready, .. } = &mut self.kind else {
            unreachable!()
        };
        let mut cmd: [Vec<f64>; 2] = std::array::from_fn(|_| Vec::with_capacity(available * batch));
        let [lx, ly] = &mut **axes.as_mut().expect("landed");
        let [cx, cy] = &mut cmd;
        both(
            available * batch >= PARALLEL_MIN_SAMPLES,
            || lx.run(&refs[0], &holds, available, window, batch, cx),
            || ly.run(&refs[1], &holds, available, window, batch, cy),
        );
        ready.extend(cmd[0].iter().zip(&cmd[1]).map(|(&x, &y)| [x, y]));
    }

    /// Ends the chunk at rest at its last reference sample: appends the commands of every
    /// pushed sample to `out` and the settling tail to `tail` (whose last sample is that
    /// rest value exactly, when there is a tail). Then starts a new horizon.
    pub fn finish_chunk(&mut self, out: &mut Vec<[f64; 2]>, tail: &mut Vec<[f64; 2]>) {
        let Some(last) = self.last_seen else {
            return;
        };
        self.finish_chunk_at(last, out, tail);
    }

    /// [`finish_chunk`](Self::finish_chunk) at rest at `rest` (mm): the exact end of the
    /// chunk's last move, which the last sample (taken just before it) may not reach.
    pub fn finish_chunk_at(
        &mut self,
        rest: [f64; 2],
        out: &mut Vec<[f64; 2]>,
        tail: &mut Vec<[f64; 2]>,
    ) {
        if self.last_seen.is_none() {
            return;
        }
        let last = rest;
        // The block with the workers is of pushed samples: its commands come first.
        self.land();
        let before = out.len();
        self.take_ready(out);
        if out.len() > before {
            self.last_cmd = out.last().copied();
        }
        // The commands of the lead's samples at the chunk's end belong after it: they go
        // to the tail.
        let mut owed = self.unproduced().saturating_sub(self.lead);
        let max_tail = (MAX_TAIL_S / self.ts_s).ceil() as usize;
        let need_run = self.latency_samples().max(1);
        let mut extra: Vec<[f64; 2]> = Vec::new();
        let mut settled_run = 0usize;
        let mut got = Vec::new();
        self.set_finishing(true);
        // Pad until every pushed sample has its command, then until the command settles.
        while owed > 0 || (settled_run < need_run && extra.len() < max_tail) {
            // One rest sample beyond the chunk's end (not counted in the chunk).
            self.push_inner(last, &mut got);
            for u in got.drain(..) {
                if owed > 0 {
                    out.push(u);
                    owed -= 1;
                    self.last_cmd = Some(u);
                } else {
                    // Settled: the command has stopped moving — the trailing samples all
                    // lie within `settle_mm` of the newest. (Its rest value need not be the
                    // reference's: a hybrid command holds an offset against static forces.)
                    extra.push(u);
                    let near = |v: &[f64; 2]| {
                        (v[0] - u[0]).abs().max((v[1] - u[1]).abs()) <= self.settle_mm
                    };
                    settled_run = extra
                        .iter()
                        .rev()
                        .take(need_run + 1)
                        .take_while(|v| near(v))
                        .count()
                        .saturating_sub(1);
                }
            }
        }
        self.set_finishing(false);
        // Drop the settled end of the tail, keep the part that still moves, and end
        // exactly at the reference's rest (the sync point's position).
        let keep = extra.len() - (settled_run + 1).min(extra.len());
        tail.extend_from_slice(&extra[..keep]);
        if keep > 0 || self.last_cmd.is_some_and(|u| u != last) {
            tail.push(last);
            // The printer in the loop runs what is emitted: the step back to the exact
            // rest position too (a hybrid command may have held an offset against static
            // forces until here).
            if let Kind::Hybrid {
                axes,
                coupled,
                coupled_started,
                ..
            } = &mut self.kind
            {
                let axes = axes.as_deref_mut().expect("landed");
                match coupled {
                    Some(plant) if *coupled_started => {
                        let [lx, ly] = axes;
                        plant.step([
                            lx.firmware_input(last[0], false),
                            ly.firmware_input(last[1], false),
                        ]);
                    }
                    _ => {
                        for (l, &u) in axes.iter_mut().zip(&last) {
                            if l.plant.is_some() && l.plant_started {
                                let s = l.firmware_input(u, false);
                                l.plant.as_mut().expect("checked").step(s);
                            }
                        }
                    }
                }
            }
        }
        self.last_cmd = Some(last);
        self.restart();
    }

    fn set_finishing(&mut self, on: bool) {
        if let Kind::Hybrid { finishing, .. } = &mut self.kind {
            *finishing = on;
        }
    }

    /// Reference samples pushed in this chunk whose command is still owed.
    fn unproduced(&self) -> usize {
        match &self.kind {
            Kind::None => 0,
            Kind::Shaper { next, .. } => self.chunk_samples as usize - *next as usize,
            Kind::Fbs { .. } | Kind::Hybrid { .. } => self.pending.len(),
        }
    }

    fn restart(&mut self) {
        self.pending.clear();
        self.pending_base = 0;
        self.chunk_samples = 0;
        self.holds = HoldRanges::default();
        match &mut self.kind {
            Kind::None => {}
            Kind::Shaper {
                history,
                next,
                base,
                held,
                ..
            } => {
                history.clear();
                *next = 0;
                *base = 0;
                *held = [None; 2];
            }
            Kind::Fbs { ctl, hold, .. } => {
                ctl.iter_mut().for_each(StandardFbf::restart);
                *hold = Default::default();
            }
            Kind::Hybrid { axes, .. } => {
                axes.as_deref_mut()
                    .expect("landed")
                    .iter_mut()
                    .for_each(|l| {
                        l.ctl.restart();
                        l.hold = HoldState::default();
                    })
            }
        }
    }

    /// One receding-horizon batch of both axes from the first N_w pending samples: standard
    /// FBF, or the hybrid controller learning from a printer whose x and y are coupled.
    fn batch(&mut self, out: &mut Vec<[f64; 2]>) {
        let (window, batch) = match &self.kind {
            Kind::Fbs { window, batch, .. } | Kind::Hybrid { window, batch, .. } => {
                (*window, *batch)
            }
            _ => unreachable!("only the FBF controllers run in batches"),
        };
        let refs: [Vec<f64>; 2] =
            std::array::from_fn(|a| self.pending.iter().take(window).map(|r| r[a]).collect());
        let mut cmd: [Vec<f64>; 2] = [Vec::with_capacity(batch), Vec::with_capacity(batch)];
        let holds = self.holds.within(self.pending_start(), window);
        if let Kind::Fbs { ctl, hold, .. } = &mut self.kind {
            // A standard-FBF batch is a few microseconds: never worth a second thread.
            for a in 0..2 {
                let start = ctl[a].is_first_window().then(|| refs[a][0]);
                let h = hold[a].window(&holds, window, start);
                ctl[a].next_batch_holding(&refs[a], &h, &mut cmd[a]);
            }
            // Inside the travel range, standing still over the holds, and the controllers
            // told what is really applied.
            let limited = self.limit_to_range(&mut cmd, &refs);
            let Kind::Fbs { ctl, hold, .. } = &mut self.kind else {
                unreachable!()
            };
            for a in 0..2 {
                if hold[a].apply(&holds, &mut cmd[a]) | limited {
                    ctl[a].override_batch(&cmd[a]);
                }
            }
        }
        // The hybrid controller learns from the coupled printer running what is applied.
        if let Kind::Hybrid {
            axes: Some(axes),
            coupled: Some(plant),
            coupled_started,
            ..
        } = &mut self.kind
        {
            for (a, l) in axes.iter_mut().enumerate() {
                cmd[a].extend_from_slice(l.command(&refs[a], &holds));
            }
            let mut measured: [Vec<f64>; 2] =
                [Vec::with_capacity(batch), Vec::with_capacity(batch)];
            for (&ux, &uy) in cmd[0].iter().zip(&cmd[1]) {
                let start = !*coupled_started;
                let [lx, ly] = &mut **axes;
                let u = [lx.firmware_input(ux, start), ly.firmware_input(uy, start)];
                let y = if *coupled_started {
                    plant.step(u)
                } else {
                    *coupled_started = true;
                    // CONTRACTS §1: the axis starts at rest in equilibrium.
                    plant.start(u).unwrap_or(u)
                };
                measured[0].push(y[0]);
                measured[1].push(y[1]);
            }
            for (l, m) in axes.iter_mut().zip(&measured) {
                l.ctl.observe(m);
                l.ctl.take_stats();
            }
        }
        out.extend(cmd[0].iter().zip(&cmd[1]).map(|(&x, &y)| [x, y]));
        self.pending.drain(..batch);
        self.pending_base += batch as u64;
        self.holds.prune(self.pending_start());
    }

    /// Chunk index of the first pending reference sample.
    fn pending_start(&self) -> u64 {
        self.pending_base
    }

    /// The command must stand still over `len` samples starting `offset` samples after the
    /// next one pushed (negative: before it) — a hold: the firmware runs an extruder-only or
    /// z-only move there. Register it before pushing its samples, at most a batch after
    /// its first one (the batches that meet it are still to come then).
    pub fn hold(&mut self, offset: i64, len: usize) {
        if len == 0 {
            return;
        }
        let from = self.chunk_samples as i64 + offset;
        let to = from + len as i64 - 1;
        if to >= 0 {
            self.holds.add(from.max(0) as u64, to as u64);
        }
    }

    fn shaper_push(&mut self, r: [f64; 2]) {
        if let Kind::Shaper { history, .. } = &mut self.kind {
            history.push_back(r);
        }
    }

    /// Produces every command whose look-ahead is available; over a hold, each axis stands
    /// at the value it had where the hold began.
    fn shaper_drain(&mut self, out: &mut Vec<[f64; 2]>) {
        let StreamShaper { kind, holds, .. } = self;
        let Kind::Shaper {
            history,
            taps,
            ahead,
            behind,
            next,
            base,
            held,
        } = kind
        else {
            return;
        };
        let avail = *base + history.len() as i64; // chunk indices < avail are known
        while *next + *ahead < avail {
            let k = *next;
            let at = |j: i64, a: usize| {
                // Before the chunk start the axis rests at the first sample.
                let j = (j - *base).clamp(0, history.len() as i64 - 1) as usize;
                history[j][a]
            };
            let mut u = [0.0; 2];
            for (a, ua) in u.iter_mut().enumerate() {
                for &(amp, whole, frac) in &taps[a] {
                    let j = k + whole;
                    *ua += amp * ((1.0 - frac) * at(j, a) + frac * at(j + 1, a));
                }
            }
            let in_hold = holds
                .0
                .iter()
                .any(|&(f, t)| (f as i64..=t as i64).contains(&k));
            for (ua, h) in u.iter_mut().zip(held.iter_mut()) {
                *h = if in_hold {
                    Some(*h.get_or_insert(*ua))
                } else {
                    None
                };
                if let Some(c) = h {
                    *ua = *c;
                }
            }
            out.push(u);
            *next += 1;
            holds.prune(*next as u64);
            // Keep `behind` samples of history before the next command (never drop the
            // first sample while it is still the rest value before the chunk).
            while *base < *next - *behind - 1 && history.len() > 1 {
                history.pop_front();
                *base += 1;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::paper::{reference, CaseOptions, PaperCase};
    use crate::control::track::run_axis;

    fn stream(controller: Controller, r: &[f64]) -> (Vec<[f64; 2]>, Vec<[f64; 2]>) {
        let p = Profile::paper_profile();
        let mut s =
            StreamShaper::new([controller; 2], &p, &p, SimOptions::default(), 1e-5).unwrap();
        let mut out = Vec::new();
        for &x in r {
            s.push([x, 0.5 * x], &mut out);
        }
        let mut tail = Vec::new();
        s.finish_chunk(&mut out, &mut tail);
        (out, tail)
    }

    #[test]
    fn streams_equal_the_whole_reference_runs() {
        let p = Profile::paper_profile();
        let r = reference(PaperCase::Staircase, CaseOptions::default());
        for name in ["none", "zv", "ei", "fbs", "hybrid"] {
            let c = Controller::from_name(name).unwrap();
            let (out, tail) = stream(c, &r);
            assert_eq!(out.len(), r.len(), "{name}");
            let whole = run_axis(
                &r,
                &p.axes.x.model,
                &p.axes.x,
                p.sample_time_s,
                c,
                SimOptions::default(),
            )
            .unwrap();
            let worst = out
                .iter()
                .zip(&whole.command)
                .map(|(a, b)| (a[0] - b).abs())
                .fold(0.0, f64::max);
            // The hybrid streams learn from a two-axis printer whose y axis moves half as
            // far; the x axis sees the same plant, so the commands agree as well.
            assert!(
                worst < 1e-9,
                "{name}: stream vs whole run differ by {worst} mm"
            );
            // y is shaped independently: half the motion, so for the linear controllers half
            // the command.
            if name != "hybrid" {
                for (a, b) in out.iter().zip(&whole.command) {
                    assert!((a[1] - 0.5 * b).abs() < 1e-9, "{name}: y");
                }
            }
            // Every tail ends exactly at the final rest value.
            if let Some(t) = tail.last() {
                assert_eq!(*t, [0.0, 0.0], "{name}");
            }
        }
    }

    /// The first `seconds` of a bundled print's planned x/y motion (paper printer).
    fn print_path(file: &str, seconds: f64) -> Vec<[f64; 2]> {
        let p = Profile::paper_profile();
        let path = format!("{}/gcode-samples/{file}", env!("CARGO_MANIFEST_DIR"));
        let gcode = std::fs::read(path).unwrap();
        let mut r = Vec::new();
        let _ = crate::plan::plan_reader(&gcode[..], &p, |s: &crate::plan::Sample| {
            if s.t_s < seconds {
                r.push([s.pos[0], s.pos[1]]);
            }
            Ok(())
        });
        r
    }

    #[test]
    fn parallel_and_pipelined_axis_blocks_equal_the_lockstep_loop_bit_for_bit() {
        // Independent axes run whole blocks of batches on two threads, with the caller
        // waiting or (pipelined) going on; the lockstep loop steps one two-axis printer
        // batch by batch. Same commands, same learning, same tails, including chunks that
        // end inside a block and travel-range cuts.
        let r = print_path("benchy-layers.gcode", 12.0);
        assert!(r.len() > 10_000);
        let mut p = Profile::paper_profile();
        let (lo, hi) = r.iter().fold((f64::MAX, f64::MIN), |(lo, hi), v| {
            (lo.min(v[0]), hi.max(v[0]))
        });
        // The reference touches both ends of x: the compensation is cut there.
        p.axes.x.limits.position_min_mm = lo;
        p.axes.x.limits.position_max_mm = hi;
        let c = Controller::from_name("hybrid").unwrap();
        let run = |mode: AxisMode| {
            let mut s =
                StreamShaper::build([c; 2], &p, &p, SimOptions::default(), 1e-5, mode).unwrap();
            let (mut out, mut tail) = (Vec::new(), Vec::new());
            for (k, &v) in r.iter().enumerate() {
                s.push(v, &mut out);
                // Chunk ends at 3.4 s and 7.77 s (inside a block, not on a batch edge).
                if k == 3400 || k == 7770 {
                    s.finish_chunk(&mut out, &mut tail);
                }
            }
            s.finish_chunk(&mut out, &mut tail);
            (out, tail, s.range_limits(), s.hybrid_fallbacks())
        };
        let lockstep = run(AxisMode::Lockstep);
        for mode in [AxisMode::Blocks, AxisMode::Pipelined] {
            let split = run(mode);
            assert!(split.2.samples[0] > 0, "the range cut some compensation");
            assert_eq!(split.0.len(), r.len());
            assert_eq!(split.0, lockstep.0, "{mode:?}: commands");
            assert_eq!(split.1, lockstep.1, "{mode:?}: tails");
            assert_eq!(split.2, lockstep.2, "{mode:?}: range limits");
            assert_eq!(split.3, lockstep.3, "{mode:?}: fallbacks");
        }
    }

    #[test]
    fn the_pipeline_hands_out_every_command_in_order_and_survives_queries() {
        // Commands of a block with the workers come out later than the preview alone
        // would give them, never lost, never out of order; asking for the counters in
        // the middle of a chunk collects the block without losing its commands.
        let r = print_path("cube.gcode", 6.0);
        let p = Profile::paper_profile();
        let c = Controller::from_name("hybrid").unwrap();
        let run = |mode: AxisMode, query: bool| {
            let mut s =
                StreamShaper::build([c; 2], &p, &p, SimOptions::default(), 1e-5, mode).unwrap();
            let (mut out, mut tail) = (Vec::new(), Vec::new());
            let mut most_owed = 0;
            for (k, &v) in r.iter().enumerate() {
                s.push(v, &mut out);
                most_owed = most_owed.max(k + 1 - out.len());
                if query && k % 1777 == 0 {
                    let _ = (s.range_limits(), s.hybrid_fallbacks());
                }
            }
            s.finish_chunk(&mut out, &mut tail);
            (out, tail, most_owed)
        };
        let blocks = run(AxisMode::Blocks, false);
        let piped = run(AxisMode::Pipelined, true);
        assert_eq!(piped.0, blocks.0);
        assert_eq!(piped.1, blocks.1);
        // The pipeline holds at most its depth in blocks back.
        assert!(piped.2 > blocks.2, "{} vs {}", piped.2, blocks.2);
        let most = blocks.2 + PIPELINE_DEPTH * (PARALLEL_BLOCK_SAMPLES + 20);
        assert!(piped.2 <= most, "{} > {most}", piped.2);
    }

    #[test]
    fn a_coupled_printer_trained_from_a_recording_still_gives_every_command() {
        // Training from a recording drops the printer in the loop: a coupled printer's
        // stream then shapes on the model's own predictions, axis by axis.
        use crate::profile::Effect;
        let mut p = Profile::paper_profile();
        p.axes.x.effects.push(Effect::AxisCoupling {
            source_axis: 1,
            coefficient: 0.02,
        });
        let c = Controller::from_name("hybrid").unwrap();
        let mut s = StreamShaper::new([c; 2], &p, &p, SimOptions::default(), 1e-5).unwrap();
        let ch = Channels {
            cmd: [true, true],
            pos: [true, true],
            acc: [false, false],
        };
        let mut k = 0;
        s.pretrain_rows(ch, || {
            k += 1;
            let t = k as f64 * 1e-3;
            let u = (t * 3.0).sin();
            Ok((k <= 4000).then_some(Row {
                t_s: t,
                cmd: [u, 0.5 * u],
                pos: [0.99 * u, 0.5 * u],
                acc: [f64::NAN; 2],
            }))
        })
        .unwrap();
        let r = print_path("cube.gcode", 3.0);
        let (mut out, mut tail) = (Vec::new(), Vec::new());
        for &v in &r {
            s.push(v, &mut out);
        }
        s.finish_chunk(&mut out, &mut tail);
        assert_eq!(out.len(), r.len());
    }

    #[test]
    fn a_chunk_that_ends_moving_gets_a_settling_tail() {
        // A reference cut right after its motion: the FBF command still corrects, so the
        // chunk needs a tail, which ends exactly at rest.
        let r: Vec<f64> = (0..300)
            .map(|k| {
                let x = ((k as f64 - 50.0) / 200.0).clamp(0.0, 1.0);
                5.0 * x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)
            })
            .collect();
        let (out, tail) = stream(Controller::from_name("fbs").unwrap(), &r);
        assert_eq!(out.len(), r.len());
        assert!(!tail.is_empty());
        assert_eq!(*tail.last().unwrap(), [5.0, 2.5]);
        assert!(tail.len() < 1000);
    }

    /// A move, a rest of `rest` samples, a hold of `hold` samples inside it from `at`, then
    /// another move: (reference, hold start, hold length).
    fn hold_case(rest: usize, at: usize, hold: usize) -> (Vec<f64>, usize, usize) {
        let smooth = |k: usize, n: usize, a: f64, b: f64| {
            let x = k as f64 / n as f64;
            a + (b - a) * x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)
        };
        let mut r = vec![0.0; 50];
        r.extend((0..150).map(|k| smooth(k, 150, 0.0, 10.0)));
        let start = r.len() + at;
        r.extend(std::iter::repeat_n(10.0, rest));
        r.extend((0..150).map(|k| smooth(k, 150, 10.0, 25.0)));
        r.extend(std::iter::repeat_n(25.0, 400));
        (r, start, hold)
    }

    #[test]
    fn every_controller_stands_still_over_a_hold_and_plans_around_it() {
        // Printers with a fast mode: the K1 Max profile's x (58 Hz), its own settings.
        let p = Profile::from_file(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/machine-profiles/creality-k1-max.json"
        )))
        .unwrap();
        let (r, at, len) = hold_case(80, 10, 60);
        for name in ["none", "zv", "fbs", "hybrid"] {
            let c = Controller::for_printer(name, &p).unwrap();
            let mut s = StreamShaper::new(c, &p, &p, SimOptions::default(), 1e-6).unwrap();
            let mut out = Vec::new();
            for (k, &v) in r.iter().enumerate() {
                if k == at {
                    s.hold(0, len);
                }
                s.push([v, 0.0], &mut out);
            }
            let mut tail = Vec::new();
            s.finish_chunk(&mut out, &mut tail);
            assert_eq!(out.len(), r.len(), "{name}");
            let held = out[at][0];
            for (k, u) in out.iter().enumerate().skip(at).take(len) {
                assert_eq!(u[0], held, "{name}: sample {k} moves during the hold");
            }
            // The controllers settled the move before the hold: the axis is where it
            // should be while the firmware holds it still.
            assert!((held - 10.0).abs() < 0.01, "{name}: holds at {held}");
            if name == "fbs" || name == "hybrid" {
                // And the axis follows the path on both sides of it.
                let mut axis =
                    VirtualAxis::new(&p.axes.x, p.sample_time_s, SimOptions::default()).unwrap();
                let cmd: Vec<f64> = out.iter().map(|u| u[0]).collect();
                let y = axis.simulate(&cmd).unwrap();
                let (rms, _) = crate::control::track::error_um(&r, &y);
                assert!(rms < 5.0, "{name}: {rms} µm");
            }
        }
    }

    #[test]
    fn a_hold_the_solve_does_not_know_of_would_let_the_axis_ring() {
        // The same hold applied after the fact (the command frozen where it was, as the
        // firmware does with a move it was not planned for) against planned around: the
        // planned hold leaves far less error after it.
        let p = Profile::from_file(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/machine-profiles/creality-k1-max.json"
        )))
        .unwrap();
        // A constant-acceleration move (Klipper's law: 20 m/s², 100 mm/s) and a hold right
        // where it stops: the command is still moving there.
        let mut r = vec![0.0; 50];
        let (mut x, mut v) = (0.0f64, 0.0f64);
        for k in 0..120 {
            let a = match k {
                0..5 => 20_000.0,
                5..115 => 0.0,
                _ => -20_000.0,
            };
            v += a * 1e-3;
            x += v * 1e-3;
            r.push(x);
        }
        let (at, len) = (r.len(), 60);
        r.extend(std::iter::repeat_n(x, 500));
        let c = Controller::for_printer("fbs", &p).unwrap();
        let run = |planned: bool| {
            let mut s = StreamShaper::new(c, &p, &p, SimOptions::default(), 1e-6).unwrap();
            let mut out = Vec::new();
            for (k, &v) in r.iter().enumerate() {
                if k == at && planned {
                    s.hold(0, len);
                }
                s.push([v, 0.0], &mut out);
            }
            let mut tail = Vec::new();
            s.finish_chunk(&mut out, &mut tail);
            let mut cmd: Vec<f64> = out.iter().map(|u| u[0]).collect();
            let c0 = cmd[at];
            cmd[at..at + len].fill(c0);
            let mut axis =
                VirtualAxis::new(&p.axes.x, p.sample_time_s, SimOptions::default()).unwrap();
            let y = axis.simulate(&cmd).unwrap();
            crate::control::track::error_um(&r[at + len..], &y[at + len..]).0
        };
        let (planned, frozen) = (run(true), run(false));
        assert!(
            planned < 0.5 * frozen,
            "planned {planned} µm, frozen {frozen} µm"
        );
    }
}
