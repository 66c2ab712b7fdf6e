//! The main job: shape a G-code file's x/y motion and write it back.
//!
//! ```text
//! lines ─► Interpreter ─► Lookahead ─► Sampler ─► StreamShaper (x, y) ─► commands
//!   │                                                                      │
//!   └──────────── pending lines (in order) ──────► emission ◄──────────────┘
//! ```
//!
//! Every input line waits in a queue until the shaped command covering its time exists,
//! then is written in order: a line without x/y motion byte for byte, a move as `G1`
//! segments of the shaped command over the move's own time span (so its extrusion, z and
//! line order stay where they were in time; `emit`). Motion is split into chunks at sync
//! points (dwell, heat-and-wait, homing, tool change, pause, end of file): the shaper ends
//! each chunk at rest at exactly the original position, with a settling tail written
//! before the sync line when the command needs one. Memory is bounded by the look-ahead
//! queue and the controller's preview, not by the print.

pub mod emit;

use std::collections::VecDeque;
use std::io::{BufRead, Write};

use crate::control::stream::StreamShaper;
use crate::control::track::{Controller, TrackError};
use crate::gcode::{lex_line, write_line, LineEnding, LineReader, Statement};
use crate::model::SimOptions;
use crate::plan::{
    Block, CoordFrame, Interpreter, ItemSink, Lookahead, MoveKind, PlanError, PlanItem,
    PlannedMove, Sample, SampleSink, Sampler, StopReason,
};
use crate::profile::{Flavor, Profile, ShapedLimits};
use emit::{fmt, Point, SegmentWriter};

/// Settings of a shaping run.
#[derive(Debug, Clone, Copy)]
pub struct ShapeOptions {
    /// The controller of both axes.
    pub controller: Controller,
    /// Largest distance between the emitted segments and the shaped command (mm).
    pub tolerance_mm: f64,
    /// Virtual printer settings (the hybrid controller's plant).
    pub sim: SimOptions,
    /// Largest distance the shaped command may be from the planned path (mm): a safety
    /// limit against a controller that has gone unstable.
    pub max_deviation_mm: f64,
}

/// What a shaping run did.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct ShapeStats {
    /// Input lines.
    pub lines_in: u64,
    /// Output lines.
    pub lines_out: u64,
    /// Input lines replaced by shaped segments.
    pub lines_rewritten: u64,
    /// `G1` segments written.
    pub segments: u64,
    /// Most segments started in one second of print time.
    pub peak_segments_per_s: u64,
    /// Segments whose feedrate was clamped to [1 mm/s, the velocity limit set].
    pub clamped_segments: u64,
    /// Segments per second of shaped motion time.
    pub mean_segments_per_s: f64,
    /// Time covered by the written segments and tails (s).
    pub segment_time_s: f64,
    /// Chunks (motion between sync points).
    pub chunks: u64,
    /// Settling tails written before sync points, and their total time (s).
    pub tails: u64,
    /// s.
    pub tail_time_s: f64,
    /// Planned duration of the original (s).
    pub original_duration_s: f64,
    /// The firmware's segment limit (from the profile).
    pub max_segments_per_s: f64,
    /// Largest distance between the shaped command and the planned path (mm), and where.
    pub max_command_deviation_mm: f64,
    /// 1-based input line of `max_command_deviation_mm`.
    pub max_command_deviation_line: u64,
    /// Hybrid batches where the sanity bound fell back to standard FBF (both axes).
    pub hybrid_fallbacks: u64,
    /// The controller asked for, when it went off the path and this file was shaped with
    /// `fbs` instead.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fallback_from: Option<String>,
    /// Training from a recording, when `--recording` was given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub training: Option<crate::control::stream::PretrainSummary>,
}

/// Errors of a shaping run.
#[derive(Debug, thiserror::Error)]
pub enum ShapeError {
    /// The input could not be planned.
    #[error(transparent)]
    Plan(#[from] PlanError),
    /// The controller could not be built.
    #[error(transparent)]
    Control(#[from] TrackError),
    /// The shaped command left the path by more than the allowed deviation (a controller
    /// that has gone unstable): nothing is written.
    #[error("line {line}: the shaped command is {deviation_mm:.2} mm off the path (limit {limit_mm} mm, --max-deviation)")]
    Diverged {
        /// 1-based input line.
        line: u64,
        /// mm.
        deviation_mm: f64,
        /// mm.
        limit_mm: f64,
    },
    /// The recording to train from is malformed.
    #[error(transparent)]
    Recording(#[from] crate::io::recording::RecordingError),
    /// Writing failed.
    #[error("{0}")]
    Io(#[from] std::io::Error),
}

/// Where an emitted line's motion sits on the original timeline: output line `line_out`
/// runs the original's time span `[t_a_s, t_b_s]` (equal for a settling tail).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimeMapRecord {
    /// 1-based output line.
    pub line_out: u64,
    /// s.
    pub t_a_s: f64,
    /// s.
    pub t_b_s: f64,
}

impl TimeMapRecord {
    /// Binary form: three little-endian 8-byte values.
    pub fn write<W: Write>(&self, w: &mut W) -> std::io::Result<()> {
        w.write_all(&self.line_out.to_le_bytes())?;
        w.write_all(&self.t_a_s.to_le_bytes())?;
        w.write_all(&self.t_b_s.to_le_bytes())
    }

    /// Reads one record, `None` at the end.
    pub fn read<R: std::io::Read>(r: &mut R) -> std::io::Result<Option<TimeMapRecord>> {
        let mut b = [0u8; 24];
        match r.read_exact(&mut b) {
            Ok(()) => Ok(Some(TimeMapRecord {
                line_out: u64::from_le_bytes(b[0..8].try_into().unwrap()),
                t_a_s: f64::from_le_bytes(b[8..16].try_into().unwrap()),
                t_b_s: f64::from_le_bytes(b[16..24].try_into().unwrap()),
            })),
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => Ok(None),
            Err(e) => Err(e),
        }
    }
}

/// The profile the shaped file is re-planned with: the x/y limits it sets in the
/// firmware (constant acceleration, as Marlin and Klipper run; jerk not limited).
pub fn firmware_profile(profile: &Profile) -> Profile {
    let lim = shaped_limits(profile);
    let mut p = profile.clone();
    for a in [&mut p.axes.x, &mut p.axes.y] {
        a.limits.velocity_mm_s = lim.velocity_mm_s;
        a.limits.acceleration_mm_s2 = lim.acceleration_mm_s2;
        a.limits.jerk_mm_s3 = 1e12;
    }
    // Firmware runs every axis at constant acceleration: the z and e jerk limits of the
    // motion profile would otherwise slow every speed change between short segments.
    p.axes.z.jerk_mm_s3 = 1e12;
    p.axes.e.jerk_mm_s3 = 1e12;
    if p.planner.square_corner_velocity_mm_s.is_some() || profile.firmware.flavor == Flavor::Klipper
    {
        p.planner.square_corner_velocity_mm_s = Some(lim.corner_velocity_mm_s);
    }
    if let Some(steps) = &mut p.planner.max_velocity_step_mm_s {
        steps[0] = lim.corner_velocity_mm_s;
        steps[1] = lim.corner_velocity_mm_s;
    }
    p
}

/// The x/y limits the shaped file sets.
pub fn shaped_limits(profile: &Profile) -> ShapedLimits {
    profile
        .firmware
        .shaped_limits(&profile.axes, &profile.planner)
}

/// The limit commands that make the firmware run shaped segments as timed.
pub fn limit_lines(profile: &Profile) -> Vec<String> {
    let l = shaped_limits(profile);
    let (v, a, c) = (
        fmt(l.velocity_mm_s, 3),
        fmt(l.acceleration_mm_s2, 3),
        fmt(l.corner_velocity_mm_s, 3),
    );
    match profile.firmware.flavor {
        Flavor::Klipper => vec![format!(
            "SET_VELOCITY_LIMIT VELOCITY={v} ACCEL={a} SQUARE_CORNER_VELOCITY={c} MINIMUM_CRUISE_RATIO=0"
        )],
        Flavor::Marlin => vec![
            format!("M201 X{a} Y{a}"),
            format!("M203 X{v} Y{v}"),
            format!("M204 P{a} T{a}"),
            format!("M205 X{c} Y{c}"),
        ],
        Flavor::RepRap => vec![
            format!("M201 X{a} Y{a}"),
            format!("M203 X{} Y{}", fmt(l.velocity_mm_s * 60.0, 3), fmt(l.velocity_mm_s * 60.0, 3)),
            format!("M204 P{a} T{a}"),
            format!("M566 X{} Y{}", fmt(l.corner_velocity_mm_s * 60.0, 3), fmt(l.corner_velocity_mm_s * 60.0, 3)),
        ],
    }
}

/// Whether a lexed line sets motion limits.
fn is_limit_command(bytes: &[u8], st: &Statement) -> bool {
    match st.code() {
        Some((b'M', 201 | 203 | 204 | 205 | 566, None)) => true,
        None => st
            .extended_name(bytes)
            .is_some_and(|n| n.eq_ignore_ascii_case("SET_VELOCITY_LIMIT")),
        _ => false,
    }
}

enum LineKind {
    /// Written as read.
    Text { limit: bool, has_f: bool },
    /// Produced `n` moves.
    Motion { n: usize, has_f: bool },
    /// A settling tail of chunk `chunk` (not an input line).
    Tail { chunk: u64 },
}

struct PendingLine {
    bytes: Vec<u8>,
    ending: LineEnding,
    kind: LineKind,
    frame_before: CoordFrame,
    frame_after: CoordFrame,
    pos_after: [f64; 4],
}

struct MoveEntry {
    pm: PlannedMove,
    chunk: u64,
}

/// Commands of one chunk.
struct Chunk {
    id: u64,
    /// Global sample index of `cmds[0]`.
    start: u64,
    cmds: VecDeque<[f64; 2]>,
    finished: bool,
    /// The command beyond the chunk's last sample (the tail's first, or the rest value).
    after: [f64; 2],
    tail: Vec<[f64; 2]>,
    /// Time of the chunk's end (s) and global index one past its last sample.
    t_end_s: f64,
    end_index: u64,
    /// z and e at the chunk end, for the tail.
    ze_end: [f64; 2],
}

#[derive(Default)]
struct Items(Vec<PlanItem>);
impl ItemSink for Items {
    fn item(&mut self, item: &PlanItem) -> Result<(), PlanError> {
        self.0.push(item.clone());
        Ok(())
    }
}

#[derive(Default)]
struct Samples(Vec<Sample>);
impl SampleSink for Samples {
    fn sample(&mut self, s: &Sample) -> Result<(), PlanError> {
        self.0.push(*s);
        Ok(())
    }
}

struct Engine<'w, W: Write, M: Write> {
    ts: f64,
    tolerance_mm: f64,
    max_deviation_mm: f64,
    pending: VecDeque<PendingLine>,
    moves: VecDeque<MoveEntry>,
    chunks: VecDeque<Chunk>,
    chunk_id: u64,
    sample_index: u64,
    sampler: Sampler<Samples>,
    shaper: StreamShaper,
    writer: SegmentWriter,
    out: &'w mut W,
    map: &'w mut M,
    shaped_clock_s: f64,
    header_written: bool,
    header: Vec<String>,
    limits: Vec<String>,
    last_ze: [f64; 2],
    /// x/y where the motion so far ends (the last move's exact end).
    rest_xy: [f64; 2],
    stats: ShapeStats,
    cmd_buf: Vec<[f64; 2]>,
    spans: Vec<(f64, f64)>,
}

/// Shapes `input` into `out`; writes the time map of every emitted motion line to `map`.
pub fn shape_reader<R: BufRead, W: Write, M: Write>(
    input: R,
    model: &Profile,
    plant: &Profile,
    opts: &ShapeOptions,
    out: &mut W,
    map: &mut M,
    progress: impl FnMut(u64),
) -> Result<ShapeStats, ShapeError> {
    shape_reader_with(input, model, plant, opts, out, map, progress, |_| Ok(None))
}

/// [`shape_reader`] with a step that prepares the controllers first (training from a
/// recording: [`StreamShaper::pretrain`]).
#[allow(clippy::too_many_arguments)]
pub fn shape_reader_with<R: BufRead, W: Write, M: Write>(
    input: R,
    model: &Profile,
    plant: &Profile,
    opts: &ShapeOptions,
    out: &mut W,
    map: &mut M,
    mut progress: impl FnMut(u64),
    prepare: impl FnOnce(
        &mut StreamShaper,
    ) -> Result<Option<crate::control::stream::PretrainSummary>, ShapeError>,
) -> Result<ShapeStats, ShapeError> {
    let ts = model.sample_time_s;
    let mut interp = Interpreter::new(model);
    let start = interp.machine_position();
    let settle = (opts.tolerance_mm * 0.1).max(1e-6);
    let mut shaper = StreamShaper::new(opts.controller, model, plant, opts.sim, settle)?;
    let training = prepare(&mut shaper)?;
    let mut header = vec![format!(
        "; shaped by hfbf-gcode {}: controller={} tolerance_mm={} profile={} sample_time_s={}",
        env!("CARGO_PKG_VERSION"),
        opts.controller.name(),
        fmt(opts.tolerance_mm, 6),
        model.name,
        fmt(ts, 6)
    )];
    header.push("; hfbf-gcode: x/y motion below is the shaped command; firmware limits set so it runs as timed".into());
    let mut e = Engine {
        ts,
        tolerance_mm: opts.tolerance_mm,
        max_deviation_mm: opts.max_deviation_mm,
        pending: VecDeque::new(),
        moves: VecDeque::new(),
        chunks: VecDeque::new(),
        chunk_id: 0,
        sample_index: 0,
        sampler: Sampler::new(ts, start, Samples::default()),
        shaper,
        writer: SegmentWriter::new(start, opts.tolerance_mm, shaped_limits(model).velocity_mm_s),
        out,
        map,
        shaped_clock_s: 0.0,
        header_written: false,
        header,
        limits: limit_lines(model),
        last_ze: [start[2], start[3]],
        rest_xy: [start[0], start[1]],
        stats: ShapeStats {
            max_segments_per_s: model.firmware.max_segments_per_s,
            training,
            ..ShapeStats::default()
        },
        cmd_buf: Vec::new(),
        spans: Vec::new(),
    };
    let mut la = Lookahead::new(Items::default());
    let mut reader = LineReader::new(input);
    let mut st = Statement::default();
    let mut n_lines = 0;
    while let Some((line_no, bytes, ending)) = reader.next_line()? {
        n_lines = line_no;
        lex_line(bytes, &mut st).map_err(|err| crate::plan::syntax_error(line_no, bytes, &err))?;
        let frame_before = interp.frame();
        let (mut moves, mut homing) = (0usize, 0usize);
        interp.interpret(line_no, bytes, &st, &mut |b| {
            match &b {
                Block::Move(m) if m.kind == MoveKind::Homing => homing += 1,
                Block::Move(_) => moves += 1,
                Block::Dwell { .. } | Block::Stop { .. } | Block::Limits(_) => {}
            }
            la.push(b)
        })?;
        let has_f = st.has(b'F');
        let kind = if moves > 0 && homing == 0 {
            LineKind::Motion { n: moves, has_f }
        } else {
            LineKind::Text {
                limit: is_limit_command(bytes, &st),
                has_f,
            }
        };
        // Homing moves are run by the firmware itself: their planned moves are skipped.
        let skip_moves = if homing > 0 { moves + homing } else { 0 };
        e.pending.push_back(PendingLine {
            bytes: bytes.to_vec(),
            ending,
            kind,
            frame_before,
            frame_after: interp.frame(),
            pos_after: interp.machine_position(),
        });
        let items = std::mem::take(&mut la.sink_mut().0);
        e.items(items, skip_moves)?;
        e.emit_ready()?;
        if line_no % 4096 == 0 {
            progress(reader.bytes_read());
        }
    }
    interp.finish(&mut |b| la.push(b))?;
    la.stop(n_lines, StopReason::EndOfFile)?;
    let items = std::mem::take(&mut la.sink_mut().0);
    e.items(items, 0)?;
    e.emit_ready()?;
    debug_assert!(e.pending.is_empty(), "every line written");
    progress(reader.bytes_read());
    e.stats.lines_in = n_lines;
    e.stats.lines_out = e.writer.lines_out;
    e.stats.segments = e.writer.segments;
    e.stats.clamped_segments = e.writer.clamped;
    e.stats.hybrid_fallbacks = e.shaper.hybrid_fallbacks();
    e.stats.peak_segments_per_s = e.writer.rate.peak_per_s;
    e.stats.segment_time_s = e.shaped_clock_s;
    e.stats.mean_segments_per_s = if e.shaped_clock_s > 0.0 {
        e.writer.segments as f64 / e.shaped_clock_s
    } else {
        0.0
    };
    e.stats.original_duration_s = la.clock_s();
    e.out.flush()?;
    Ok(e.stats)
}

impl<W: Write, M: Write> Engine<'_, W, M> {
    /// Takes planned items: samples them into the shaper, ends chunks at sync points.
    fn items(&mut self, items: Vec<PlanItem>, mut skip_moves: usize) -> Result<(), ShapeError> {
        for item in items {
            match &item {
                PlanItem::Move(pm) if pm.mv.kind == MoveKind::Homing => {
                    // The firmware homes by itself (between two sync points): the motion is
                    // not shaped, only the clock and the position move on.
                    self.sampler.item(&item)?;
                    let n = self.sampler_samples().len();
                    self.sample_index += n as u64;
                    skip_moves = skip_moves.saturating_sub(1);
                    self.last_ze = [pm.mv.end[2], pm.mv.end[3]];
                    self.rest_xy = [pm.mv.end[0], pm.mv.end[1]];
                }
                PlanItem::Move(pm) => {
                    self.sample(&item)?;
                    if skip_moves > 0 {
                        skip_moves -= 1;
                    } else {
                        self.moves.push_back(MoveEntry {
                            pm: pm.clone(),
                            chunk: self.chunk_id,
                        });
                    }
                    self.last_ze = [pm.mv.end[2], pm.mv.end[3]];
                    self.rest_xy = [pm.mv.end[0], pm.mv.end[1]];
                }
                PlanItem::Dwell { t_s, .. } => {
                    self.end_chunk(*t_s);
                    self.sample(&item)?;
                }
                PlanItem::Stop { t_s, .. } => {
                    self.sample(&item)?;
                    self.end_chunk(*t_s);
                }
            }
        }
        Ok(())
    }

    fn current_chunk(&mut self) -> &mut Chunk {
        if self.chunks.back().is_none_or(|c| c.id != self.chunk_id) {
            self.chunks.push_back(Chunk {
                id: self.chunk_id,
                start: self.sample_index,
                cmds: VecDeque::new(),
                finished: false,
                after: [0.0; 2],
                tail: Vec::new(),
                t_end_s: 0.0,
                end_index: 0,
                ze_end: [0.0; 2],
            });
        }
        self.chunks.back_mut().unwrap()
    }

    fn sample(&mut self, item: &PlanItem) -> Result<(), ShapeError> {
        self.sampler.item(item)?;
        let samples = self.sampler_samples();
        if !samples.is_empty() {
            // The chunk starts at its first sample (commands arrive later, by the preview).
            self.current_chunk();
        }
        let mut cmds = std::mem::take(&mut self.cmd_buf);
        for s in &samples {
            self.shaper.push([s.pos[0], s.pos[1]], &mut cmds);
        }
        self.sample_index += samples.len() as u64;
        if !samples.is_empty() || !cmds.is_empty() {
            let c = self.current_chunk();
            c.cmds.extend(cmds.drain(..));
        }
        self.cmd_buf = cmds;
        Ok(())
    }

    /// What the sampler collected since the last call.
    fn sampler_samples(&mut self) -> Vec<Sample> {
        std::mem::take(&mut self.sampler.sink_mut().0)
    }

    fn end_chunk(&mut self, t_s: f64) {
        let mut cmds = Vec::new();
        let mut tail = Vec::new();
        self.shaper
            .finish_chunk_at(self.rest_xy, &mut cmds, &mut tail);
        let end_index = self.sample_index;
        let ze = self.last_ze;
        let id = self.chunk_id;
        let has = self.chunks.back().is_some_and(|c| c.id == id);
        if !has && cmds.is_empty() {
            return; // nothing moved in this chunk
        }
        let c = self.current_chunk();
        c.cmds.extend(cmds);
        c.finished = true;
        c.after = tail
            .first()
            .copied()
            .or_else(|| c.cmds.back().copied())
            .unwrap_or([0.0; 2]);
        c.t_end_s = t_s;
        c.end_index = end_index;
        c.ze_end = ze;
        let has_tail = !tail.is_empty();
        c.tail = tail;
        self.stats.chunks += 1;
        if has_tail {
            // The tail runs right after the chunk's last move: before every line after it.
            let at = self
                .pending
                .iter()
                .rposition(|p| matches!(p.kind, LineKind::Motion { .. }))
                .map_or(0, |i| i + 1);
            // A line whose moves are all written already is no longer pending: the tail
            // then goes first.
            let last = &self.pending.get(at.saturating_sub(1));
            let frame = last.map_or(self.pending.front().map(|p| p.frame_before), |p| {
                Some(p.frame_after)
            });
            let frame = frame.unwrap_or(CoordFrame {
                offset_mm: [0.0; 4],
                inches: false,
                absolute_xyz: true,
                absolute_e: true,
                feed_mm_s: 0.0,
                feed_multiplier: 1.0,
            });
            self.pending.insert(
                at,
                PendingLine {
                    bytes: Vec::new(),
                    ending: LineEnding::Lf,
                    kind: LineKind::Tail { chunk: id },
                    frame_before: frame,
                    frame_after: frame,
                    pos_after: [0.0; 4],
                },
            );
        }
        self.chunk_id += 1;
    }

    /// The command at global sample index `k` of chunk `chunk`, if known.
    fn cmd_at(&self, chunk: u64, k: i64) -> Option<[f64; 2]> {
        let c = self.chunks.iter().find(|c| c.id == chunk)?;
        let rel = k - c.start as i64;
        if rel < 0 {
            return c.cmds.front().copied();
        }
        match c.cmds.get(rel as usize) {
            Some(u) => Some(*u),
            None if c.finished => Some(c.after),
            None => None,
        }
    }

    /// The command at time t (first-order hold between samples).
    fn command(&self, chunk: u64, t_s: f64) -> Option<[f64; 2]> {
        let x = t_s / self.ts;
        let k = x.floor();
        let f = x - k;
        let a = self.cmd_at(chunk, k as i64)?;
        if f == 0.0 {
            return Some(a);
        }
        let b = self.cmd_at(chunk, k as i64 + 1)?;
        Some([a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f])
    }

    fn write_header(&mut self) -> Result<(), ShapeError> {
        if !self.header_written {
            self.header_written = true;
            for l in self.header.iter().chain(&self.limits) {
                writeln!(self.out, "{l}")?;
                self.writer.lines_out += 1;
            }
        }
        Ok(())
    }

    fn record(&mut self, t_a_s: f64, t_b_s: f64) -> Result<(), ShapeError> {
        TimeMapRecord {
            line_out: self.writer.lines_out,
            t_a_s,
            t_b_s,
        }
        .write(self.map)?;
        Ok(())
    }

    /// Writes every pending line whose shaped motion is known, in order.
    fn emit_ready(&mut self) -> Result<(), ShapeError> {
        while let Some(front) = self.pending.front() {
            match front.kind {
                LineKind::Text { limit, has_f } => {
                    let p = self.pending.pop_front().unwrap();
                    write_line(self.out, &p.bytes, p.ending)?;
                    self.writer.lines_out += 1;
                    if limit && self.header_written {
                        // The shaped motion already obeys the file's limits; keep the
                        // firmware at the ones the segments need.
                        for l in &self.limits {
                            writeln!(self.out, "{l}")?;
                            self.writer.lines_out += 1;
                        }
                    }
                    if has_f {
                        self.writer.feed_file_per_min = None;
                    }
                    self.writer.moved_to(p.pos_after, &p.frame_after);
                }
                LineKind::Tail { chunk } => {
                    let p = self.pending.pop_front().unwrap();
                    self.emit_tail(chunk, &p.frame_after)?;
                }
                LineKind::Motion { n, has_f } => {
                    if self.moves.len() < n {
                        return Ok(());
                    }
                    let last = &self.moves[n - 1];
                    let t1 = last.pm.t_start_s + last.pm.curve.duration_s;
                    if self.command(last.chunk, t1).is_none() {
                        return Ok(());
                    }
                    let p = self.pending.pop_front().unwrap();
                    let entries: Vec<MoveEntry> = self.moves.drain(..n).collect();
                    self.emit_motion(&p, &entries, has_f)?;
                    self.trim(&entries);
                }
            }
        }
        Ok(())
    }

    /// Drops commands no longer needed once `entries` are written.
    fn trim(&mut self, entries: &[MoveEntry]) {
        let Some(last) = entries.last() else { return };
        let t1 = last.pm.t_start_s + last.pm.curve.duration_s;
        let keep_from = (t1 / self.ts).floor() as i64 - 1;
        while self
            .chunks
            .front()
            .is_some_and(|c| c.id < last.chunk && c.tail.is_empty())
        {
            self.chunks.pop_front();
        }
        if let Some(c) = self.chunks.iter_mut().find(|c| c.id == last.chunk) {
            while c.cmds.len() > 1 && (c.start as i64) < keep_from {
                c.cmds.pop_front();
                c.start += 1;
            }
        }
    }

    fn emit_motion(
        &mut self,
        line: &PendingLine,
        entries: &[MoveEntry],
        has_f: bool,
    ) -> Result<(), ShapeError> {
        // Points of the shaped command over each move: every sample instant inside it and
        // its end; x/y from the command, z/e from the original move at the same time.
        let mut per_move: Vec<Vec<Point>> = Vec::with_capacity(entries.len());
        let mut at_rest = true;
        for m in entries {
            let (t0, t1) = (m.pm.t_start_s, m.pm.t_start_s + m.pm.curve.duration_s);
            let mut pts = Vec::new();
            let mut k = (t0 / self.ts).floor() as i64 + 1;
            let mut worst = (0.0f64, 0u64);
            let mut push = |t: f64, pts: &mut Vec<Point>| -> bool {
                let Some(u) = self.command(m.chunk, t) else {
                    return false;
                };
                let p = m.pm.position_at(t);
                let d2 = (u[0] - p[0]).powi(2) + (u[1] - p[1]).powi(2);
                if d2 > worst.0 {
                    worst = (d2, m.pm.mv.line);
                }
                let moves_xy = m.pm.mv.delta()[0] != 0.0 || m.pm.mv.delta()[1] != 0.0;
                if moves_xy || d2 > self.tolerance_mm * self.tolerance_mm {
                    at_rest = false;
                }
                pts.push(Point {
                    t_s: t,
                    pos: [u[0], u[1], p[2], p[3]],
                });
                true
            };
            // Sample instants closer than a tenth of Ts to either end would make
            // vanishingly short segments; the end points cover them.
            let margin = 0.1 * self.ts;
            while (k as f64) * self.ts < t1 - margin {
                let t = k as f64 * self.ts;
                if t > t0 + margin {
                    push(t, &mut pts);
                }
                k += 1;
            }
            push(t1, &mut pts);
            let dev = worst.0.sqrt();
            if dev > self.stats.max_command_deviation_mm {
                self.stats.max_command_deviation_mm = dev;
                self.stats.max_command_deviation_line = worst.1;
            }
            if dev > self.max_deviation_mm {
                return Err(ShapeError::Diverged {
                    line: worst.1,
                    deviation_mm: dev,
                    limit_mm: self.max_deviation_mm,
                });
            }
            if m.pm.mv.delta()[0] == 0.0 && m.pm.mv.delta()[1] == 0.0 && pts.len() > 1 {
                // A retract, unretract or z move while the command still settles: one
                // segment, so the firmware runs it at the extruder's (or z's) own speed
                // and acceleration as the original did, the x/y creep riding along.
                // Split into many short segments, every junction would be limited by
                // the extruder's corner velocity and the move would take many times longer.
                pts.drain(..pts.len() - 1);
            }
            // The move's exact end for z and e (and x/y when the chunk ends at rest here).
            if let Some(last) = pts.last_mut() {
                last.pos[2] = m.pm.mv.end[2];
                last.pos[3] = m.pm.mv.end[3];
            }
            per_move.push(pts);
        }
        let (t_a, t_b) = (
            entries[0].pm.t_start_s,
            entries
                .last()
                .map_or(0.0, |m| m.pm.t_start_s + m.pm.curve.duration_s),
        );
        if at_rest {
            // No x/y motion in the original and none in the command: the line as it was.
            if !has_f {
                let want = round_feed(line.frame_before.feed_mm_s, &line.frame_before);
                if self.writer.feed_file_per_min != Some(want) {
                    writeln!(self.out, "G1 F{}", fmt(want, 3))?;
                    self.writer.lines_out += 1;
                }
            }
            write_line(self.out, &line.bytes, line.ending)?;
            self.writer.lines_out += 1;
            self.record(t_a, t_b)?;
            self.writer.feed_file_per_min =
                Some(round_feed(line.frame_after.feed_mm_s, &line.frame_after));
            self.writer.moved_to(line.pos_after, &line.frame_after);
            self.shaped_clock_s += t_b - t_a;
            return Ok(());
        }
        self.write_header()?;
        self.stats.lines_rewritten += 1;
        let frame = line.frame_before;
        for (m, pts) in entries.iter().zip(&per_move) {
            self.spans.clear();
            let t0 = m.pm.t_start_s;
            let mut spans = std::mem::take(&mut self.spans);
            let first_out = self.writer.lines_out;
            self.writer.write_points(
                self.out,
                t0,
                pts,
                &frame,
                &mut spans,
                &mut self.shaped_clock_s,
            )?;
            // One record per written line, in order.
            debug_assert_eq!(spans.len() as u64, self.writer.lines_out - first_out);
            for (i, (a, b)) in spans.iter().enumerate() {
                TimeMapRecord {
                    line_out: first_out + i as u64 + 1,
                    t_a_s: *a,
                    t_b_s: *b,
                }
                .write(self.map)?;
            }
            self.spans = spans;
        }
        // The file's modal feedrate after the original line, for the lines that follow.
        self.writer
            .moved_to(self.writer.position(), &line.frame_after);
        Ok(())
    }

    fn emit_tail(&mut self, chunk: u64, frame: &CoordFrame) -> Result<(), ShapeError> {
        let Some(c) = self.chunks.iter().find(|c| c.id == chunk) else {
            return Ok(());
        };
        if c.tail.is_empty() {
            return Ok(());
        }
        // Tail sample m sits at padded index end_index + m, i.e. (end_index + m)·Ts on the
        // chunk's clock; on the shaped clock it follows the chunk's end.
        let t_end = c.t_end_s;
        let pts: Vec<Point> = c
            .tail
            .iter()
            .enumerate()
            .map(|(m, u)| Point {
                t_s: t_end + ((c.end_index + m as u64) as f64 * self.ts - t_end).max(1e-6),
                pos: [u[0], u[1], c.ze_end[0], c.ze_end[1]],
            })
            .collect();
        let tail_s = pts.last().map_or(0.0, |p| p.t_s - t_end);
        self.write_header()?;
        let mut spans = std::mem::take(&mut self.spans);
        spans.clear();
        let first_out = self.writer.lines_out;
        self.writer.write_points(
            self.out,
            t_end,
            &pts,
            frame,
            &mut spans,
            &mut self.shaped_clock_s,
        )?;
        for i in 0..(self.writer.lines_out - first_out) {
            TimeMapRecord {
                line_out: first_out + i + 1,
                t_a_s: t_end,
                t_b_s: t_end,
            }
            .write(self.map)?;
        }
        self.spans = spans;
        self.stats.tails += 1;
        self.stats.tail_time_s += tail_s;
        // The chunk's commands are no longer needed.
        if let Some(i) = self.chunks.iter().position(|c| c.id == chunk) {
            self.chunks[i].tail.clear();
        }
        Ok(())
    }
}

fn round_feed(feed_mm_s: f64, frame: &CoordFrame) -> f64 {
    let unit = if frame.inches { 25.4 } else { 1.0 };
    (feed_mm_s * 60.0 / unit * 1000.0).round() / 1000.0
}
