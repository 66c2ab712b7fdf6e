//! Writing shaped motion back as G-code: points of the shaped command in time become `G1`
//! segments with feedrates that reproduce their timing, merged while the merged segment
//! stays within the tolerance of every point it replaces; coordinates in the file's own
//! frame (units, `G90`/`G91`, `M82`/`M83`, `G92` offsets).
//!
//! The firmware must be able to take the stream in: a host that reads G-code slower than
//! the printer runs it stops the machine to wait (Klipper's look-ahead "runout"; Marlin's
//! planner buffer draining). A byte budget ([`ByteBudget`], a token bucket in bytes per
//! second of print time with a burst allowance) bounds the file's byte rate everywhere:
//! while the budget is low, segments are merged with a larger tolerance, and when it is
//! spent a segment lasts until the budget has refilled for it.

use std::io::{self, Write};

use crate::gcode::{write_line, LineEnding};
use crate::plan::CoordFrame;

/// A line without a command (a comment, a blank line) met inside a run of motion lines: it
/// does not end the run (the segments may merge across it) and is written after the
/// segment that reaches the point before it.
#[derive(Debug, Clone, PartialEq)]
pub struct Note {
    /// How many of the run's points come before it.
    pub after_points: usize,
    /// The line as read.
    pub bytes: Vec<u8>,
    /// Its line ending.
    pub ending: LineEnding,
}

/// One point of the shaped command: time (s, original timeline or tail time) and the
/// machine position `[x, y, z, e]` (mm) the segment ending there reaches.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    /// s.
    pub t_s: f64,
    /// Machine position (mm).
    pub pos: [f64; 4],
    /// The segment ending here is written alone with this feedrate (file units per minute,
    /// as the original line had it) instead of the one its timing gives: a z move that the
    /// firmware runs with its own z limits, accelerating from rest, exactly as it ran the
    /// original line.
    pub feed: Option<f64>,
}

/// Writes segments and counts what it wrote.
pub struct SegmentWriter {
    /// Last emitted machine position, as the firmware sees it (after rounding).
    last: [f64; 4],
    /// Last emitted file values (rounded), for modal words and relative increments.
    last_file: [f64; 4],
    /// Extruder position in the file's frame (absolute) carried exactly, for relative E.
    e_file_exact: f64,
    /// Feedrate in force in the firmware (file units per minute).
    pub feed_file_per_min: Option<f64>,
    tolerance_mm: f64,
    /// Segments written.
    pub segments: u64,
    /// Segments whose feedrate had to be clamped to [1 mm/s, the velocity limit set].
    pub clamped: u64,
    /// The velocity limit set in the firmware (mm/min).
    pub max_feed_mm_min: f64,
    /// The firmware's speed limit of extruder-only moves (mm/min of filament).
    pub max_extrude_only_feed_mm_min: f64,
    /// The firmware's z speed limit (mm/min): a segment that climbs is never asked to
    /// climb faster (the firmware would slow the whole segment).
    pub max_z_feed_mm_min: f64,
    /// Output lines written (for the time map).
    pub lines_out: u64,
    /// Per-second segment counts (segment start times binned by whole seconds of shaped time).
    pub rate: SegmentRate,
    /// The byte budget, if any.
    pub budget: Option<ByteBudget>,
    /// Largest tolerance the budget made a segment use (mm).
    pub max_tolerance_used_mm: f64,
    /// Segments merged beyond the tolerance because the budget was spent.
    pub budget_stretched: u64,
    /// Stand-still time at the ends of written stretches, not written (s).
    pub still_dropped_s: f64,
    /// The travel range of x, y, z (machine mm): a rounded coordinate never leaves it.
    pub range: [(f64, f64); 3],
    /// The acceleration the shaped file sets in the firmware (mm/s²), for the feedrates.
    pub accel_mm_s2: Option<f64>,
}

/// A token bucket of output bytes: `rate_b_s` bytes per second of print time, at most
/// `burst_bytes` saved up. Every line written spends its bytes.
///
/// After the firmware has flushed its look-ahead (the start of the motion, a dwell, a wait
/// for moves) the bucket starts empty and refills slowly for [`SPARSE_S`]: Klipper's host
/// then commits nothing until a second of motion is queued, and the 4096-byte read in
/// which that happens must bring it past 1.5 s (its batch-mode flush timer runs that far
/// behind), or the look-ahead runs dry and keeps doing so for many reads.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ByteBudget {
    /// Bytes per second of print time.
    pub rate_b_s: f64,
    /// Capacity (bytes).
    pub burst_bytes: f64,
    /// Bytes available now (negative: owed).
    pub tokens: f64,
    /// Print time left in the sparse stretch after a flush (s).
    pub sparse_left_s: f64,
    /// Whether flushes start sparse stretches (Klipper's host).
    pub sparse_after_flush: bool,
}

/// Length of the sparse stretch after a firmware flush (s of print time).
pub const SPARSE_S: f64 = 2.0;
/// Byte rate and capacity during it (bytes per second, bytes).
const SPARSE_RATE_B_S: f64 = 300.0;
const SPARSE_BURST_BYTES: f64 = 150.0;

/// What [`SegmentWriter::segment`] did.
enum Wrote {
    /// A line.
    Line,
    /// Nothing moved: the time is carried to the next segment.
    Carried,
}

/// Longest stand-still carried into the next segment instead of a dwell (s).
const MAX_CARRIED_STILL_S: f64 = 0.05;

/// Bytes a shaped segment line takes, about (for planning its duration).
const SEGMENT_BYTES: f64 = 34.0;
/// Largest factor by which a low budget widens the tolerance.
const MAX_TOLERANCE_SCALE: f64 = 64.0;

impl ByteBudget {
    /// A bucket at the start of a file (in its sparse stretch).
    pub fn new(rate_b_s: f64, burst_bytes: f64) -> ByteBudget {
        ByteBudget {
            rate_b_s,
            burst_bytes,
            tokens: burst_bytes,
            sparse_left_s: 0.0,
            sparse_after_flush: false,
        }
    }

    /// With sparse stretches after the firmware's flushes (Klipper), starting with one.
    pub fn with_sparse_starts(mut self) -> ByteBudget {
        self.sparse_after_flush = true;
        self.after_flush();
        self
    }

    /// The firmware flushed its look-ahead here: a sparse stretch starts (if asked for).
    pub fn after_flush(&mut self) {
        if self.sparse_after_flush {
            self.sparse_left_s = SPARSE_S;
            self.tokens = self.tokens.min(SPARSE_BURST_BYTES);
        }
    }

    fn rate_and_cap(&self) -> (f64, f64) {
        if self.sparse_left_s > 0.0 {
            (SPARSE_RATE_B_S, SPARSE_BURST_BYTES)
        } else {
            (self.rate_b_s, self.burst_bytes)
        }
    }

    fn elapse(&mut self, dt_s: f64) {
        let dt = dt_s.max(0.0);
        let sparse = dt.min(self.sparse_left_s.max(0.0));
        self.sparse_left_s -= sparse;
        let (_, cap) = self.rate_and_cap();
        self.tokens =
            (self.tokens + sparse * SPARSE_RATE_B_S + (dt - sparse) * self.rate_b_s).min(cap);
    }

    fn spend(&mut self, bytes: usize) {
        // Debt beyond a burst (a long verbatim block of comments) is forgiven.
        self.tokens = (self.tokens - bytes as f64).max(-self.burst_bytes);
    }

    /// Tolerance multiplier for the budget left: 1 above half full, doubling for every
    /// tenth of the bucket below that.
    fn tolerance_scale(&self) -> f64 {
        let f = self.tokens / self.rate_and_cap().1;
        if f >= 0.5 {
            1.0
        } else {
            2f64.powf((0.5 - f) * 10.0).min(MAX_TOLERANCE_SCALE)
        }
    }

    /// Shortest duration the next segment may have so the budget is not overdrawn (s).
    fn min_duration_s(&self) -> f64 {
        ((SEGMENT_BYTES - self.tokens) / self.rate_and_cap().0).max(0.0)
    }
}

/// Segments per second of print time.
#[derive(Debug, Default, Clone)]
pub struct SegmentRate {
    bin: i64,
    count: u64,
    /// Highest count in one second.
    pub peak_per_s: u64,
}

impl SegmentRate {
    fn add(&mut self, t_s: f64) {
        let b = t_s.floor() as i64;
        if b != self.bin {
            self.bin = b;
            self.count = 0;
        }
        self.count += 1;
        self.peak_per_s = self.peak_per_s.max(self.count);
    }
}

/// Slowest feedrate written (mm/min): a feed must be positive for the firmware. Slow
/// segments keep their exact feed (a settling creep of 0.2 µm over 1 s runs at
/// 0.012 mm/min), so their duration is exact; nothing slower than this is written.
const MIN_FEED_MM_MIN: f64 = 1e-4;
/// Significant digits of a written feedrate (relative error 5·10⁻⁵ at most).
const FEED_DIGITS: i32 = 5;

/// Decimal places of emitted values: 0.1 µm in x/y/z (where the firmware shaper leaves
/// tenths of a micrometre of contour error, 1 µm rounding alone would lose to it), 10⁻⁵
/// mm of filament.
const XYZ_DECIMALS: usize = 4;
const E_DECIMALS: usize = 5;

fn round(v: f64, decimals: usize) -> f64 {
    let s = 10f64.powi(decimals as i32);
    (v * s).round() / s
}

impl SegmentWriter {
    /// A writer whose firmware is at machine position `start`.
    pub fn new(start: [f64; 4], tolerance_mm: f64, max_velocity_mm_s: f64) -> SegmentWriter {
        SegmentWriter {
            last: start,
            last_file: [f64::NAN; 4],
            e_file_exact: f64::NAN,
            feed_file_per_min: None,
            tolerance_mm,
            segments: 0,
            clamped: 0,
            max_feed_mm_min: 60.0 * max_velocity_mm_s,
            max_extrude_only_feed_mm_min: f64::INFINITY,
            max_z_feed_mm_min: f64::INFINITY,
            lines_out: 0,
            rate: SegmentRate::default(),
            budget: None,
            max_tolerance_used_mm: tolerance_mm,
            budget_stretched: 0,
            still_dropped_s: 0.0,
            range: [(f64::NEG_INFINITY, f64::INFINITY); 3],
            accel_mm_s2: None,
        }
    }

    /// Limits the byte rate of what is written (see [`ByteBudget`]).
    pub fn with_budget(mut self, budget: ByteBudget) -> SegmentWriter {
        self.budget = Some(budget);
        self
    }

    /// Feedrates account for the firmware accelerating into each segment at `accel_mm_s2`.
    pub fn with_accel(mut self, accel_mm_s2: f64) -> SegmentWriter {
        self.accel_mm_s2 = Some(accel_mm_s2);
        self
    }

    /// Extruder-only segments are kept at or below the firmware's extrude-only speed limit
    /// (`max_extrude_only_velocity`, mm/s of filament).
    pub fn with_extrude_only_velocity(mut self, velocity_mm_s: f64) -> SegmentWriter {
        self.max_extrude_only_feed_mm_min = 60.0 * velocity_mm_s;
        self
    }

    /// Segments with z motion keep z at or below the firmware's z speed limit (mm/s).
    pub fn with_z_velocity(mut self, velocity_mm_s: f64) -> SegmentWriter {
        self.max_z_feed_mm_min = 60.0 * velocity_mm_s;
        self
    }

    /// Keeps rounded coordinates inside the travel range `[min, max]` of x, y, z (mm).
    pub fn with_range(mut self, range: [(f64, f64); 3]) -> SegmentWriter {
        self.range = range;
        self
    }

    /// A line of `bytes` bytes (with its ending) was written by the caller.
    pub fn spend(&mut self, bytes: usize) {
        if let Some(b) = &mut self.budget {
            b.spend(bytes);
        }
    }

    /// The firmware flushes its look-ahead at the line just written.
    pub fn after_flush(&mut self) {
        if let Some(b) = &mut self.budget {
            b.after_flush();
        }
    }

    /// Print time passed outside segments (a line run as written).
    pub fn elapse(&mut self, dt_s: f64) {
        if let Some(b) = &mut self.budget {
            b.elapse(dt_s);
        }
    }

    /// The firmware's position after everything written.
    pub fn position(&self) -> [f64; 4] {
        self.last
    }

    /// Tells the writer the firmware is now at `pos` (after an original line ran).
    pub fn moved_to(&mut self, pos: [f64; 4], frame: &CoordFrame) {
        let unit = if frame.inches { 25.4 } else { 1.0 };
        let step = 10f64.powi(-(XYZ_DECIMALS as i32));
        for (i, &p) in pos.iter().enumerate() {
            let v = (p - frame.offset_mm[i]) / unit;
            // An axis the line left where the last segment put it keeps the value written
            // there (the firmware is at the rounded coordinate): the next segment then
            // repeats no X or Y word for nothing.
            let kept = i < 3
                && p == self.last[i]
                && !self.last_file[i].is_nan()
                && (self.last_file[i] - v).abs() <= 0.5 * step;
            if !kept {
                self.last_file[i] = v;
            }
        }
        self.last = pos;
        self.e_file_exact = self.last_file[3];
    }

    /// Merges `points` (after the writer's current position, at time `t_from_s`) into as
    /// few segments as the tolerance allows and writes them; appends the output line and
    /// the (start, end) times of each written segment or dwell to `spans`.
    pub fn write_points<W: Write>(
        &mut self,
        out: &mut W,
        t_from_s: f64,
        points: &[Point],
        frame: &CoordFrame,
        spans: &mut Vec<(u64, f64, f64)>,
        shaped_clock_s: &mut f64,
    ) -> io::Result<()> {
        self.write_points_with_notes(out, t_from_s, points, &[], frame, spans, shaped_clock_s)
    }

    /// [`SegmentWriter::write_points`] with the run's [`Note`]s (in order) written between
    /// the segments, each after the first segment that reaches the point before it.
    #[allow(clippy::too_many_arguments)]
    pub fn write_points_with_notes<W: Write>(
        &mut self,
        out: &mut W,
        t_from_s: f64,
        points: &[Point],
        notes: &[Note],
        frame: &CoordFrame,
        spans: &mut Vec<(u64, f64, f64)>,
        shaped_clock_s: &mut f64,
    ) -> io::Result<()> {
        let mut notes = notes.iter().peekable();
        // The notes due once the points up to index `reached` are written.
        let mut write_notes =
            |w: &mut SegmentWriter, out: &mut W, reached: usize| -> io::Result<()> {
                while let Some(n) = notes.next_if(|n| n.after_points <= reached + 1) {
                    write_line(out, &n.bytes, n.ending)?;
                    w.lines_out += 1;
                    w.spend(n.bytes.len() + n.ending.as_bytes().len());
                }
                Ok(())
            };
        let mut anchor = Point {
            t_s: t_from_s,
            pos: self.last,
            feed: None,
        };
        let mut i = 0;
        while i < points.len() {
            // Extend the segment from the anchor as far as every interior point stays
            // within the tolerance of it (linear in time, as the firmware runs it):
            // doubling steps, then bisection — O(n log n) checks instead of O(n²).
            const MAX_MERGE: usize = 1000;
            // A point with its own feedrate ends a segment of its own: nothing merges into
            // it or across it.
            let barrier = points[i..]
                .iter()
                .position(|p| p.feed.is_some())
                .map(|k| i + k);
            if barrier == Some(i) {
                let end = points[i];
                if let Wrote::Line = self.segment(out, &anchor, &end, frame, shaped_clock_s)? {
                    spans.push((self.lines_out, anchor.t_s, end.t_s));
                }
                anchor = end;
                write_notes(self, out, i)?;
                i += 1;
                continue;
            }
            let last = (points.len() - 1)
                .min(i + MAX_MERGE - 1)
                .min(barrier.map_or(usize::MAX, |b| b - 1));
            let (scale, min_dur) = match &self.budget {
                Some(b) => (b.tolerance_scale(), b.min_duration_s()),
                None => (1.0, 0.0),
            };
            let tol = self.tolerance_mm * scale;
            self.max_tolerance_used_mm = self.max_tolerance_used_mm.max(tol);
            let ok = |j: usize| fits(&anchor, &points[i..=j], tol);
            let (mut good, mut step) = (i, 1);
            let mut bad = None;
            while good < last {
                let j = (good + step).min(last);
                if ok(j) {
                    good = j;
                    step *= 2;
                } else {
                    bad = Some(j);
                    break;
                }
            }
            if let Some(mut hi) = bad {
                // good fits, hi does not: bisect between them.
                while hi - good > 1 {
                    let mid = (good + hi) / 2;
                    if ok(mid) {
                        good = mid;
                    } else {
                        hi = mid;
                    }
                }
            }
            let mut j = good;
            if points[j].t_s - anchor.t_s < min_dur && j < last {
                // The budget is spent: this segment lasts until it has refilled — as far as
                // it stays within the largest tolerance (a gross chord on a printed line is
                // worse than a little debt).
                let hard = self.tolerance_mm * MAX_TOLERANCE_SCALE;
                let before = j;
                while j < last
                    && points[j].t_s - anchor.t_s < min_dur
                    && fits(&anchor, &points[i..=j + 1], hard)
                {
                    j += 1;
                }
                if j > before {
                    self.budget_stretched += 1;
                }
            }
            let end = points[j];
            match self.segment(out, &anchor, &end, frame, shaped_clock_s)? {
                Wrote::Line => {
                    spans.push((self.lines_out, anchor.t_s, end.t_s));
                    anchor = end;
                }
                // Standing still: the time goes to the next segment (a dwell would make
                // Klipper flush its look-ahead and stop the machine).
                Wrote::Carried => anchor.pos = end.pos,
            }
            write_notes(self, out, j)?;
            i = j + 1;
        }
        write_notes(self, out, usize::MAX - 1)?;
        if points.last().is_some_and(|p| p.t_s > anchor.t_s) {
            // Still time at the very end with nothing to carry it: not written.
            self.still_dropped_s += points[points.len() - 1].t_s - anchor.t_s;
        }
        Ok(())
    }

    /// Writes one `G1` from `a` to `b` (their time difference is its duration).
    fn segment<W: Write>(
        &mut self,
        out: &mut W,
        a: &Point,
        b: &Point,
        frame: &CoordFrame,
        shaped_clock_s: &mut f64,
    ) -> io::Result<Wrote> {
        let dt = b.t_s - a.t_s;
        let unit = if frame.inches { 25.4 } else { 1.0 };
        let file: [f64; 4] = std::array::from_fn(|i| (b.pos[i] - frame.offset_mm[i]) / unit);
        let mut fx = [
            round(file[0], XYZ_DECIMALS),
            round(file[1], XYZ_DECIMALS),
            round(file[2], XYZ_DECIMALS),
        ];
        // Rounding must not step over the travel range (the command is inside it).
        let step = 10f64.powi(-(XYZ_DECIMALS as i32));
        for (k, v) in fx.iter_mut().enumerate() {
            let (lo, hi) = self.range[k];
            let machine = |v: f64| v * unit + frame.offset_mm[k];
            if machine(*v) > hi && b.pos[k] <= hi {
                *v = round(*v - step, XYZ_DECIMALS);
            } else if machine(*v) < lo && b.pos[k] >= lo {
                *v = round(*v + step, XYZ_DECIMALS);
            }
        }
        let prev: [f64; 3] = std::array::from_fn(|i| {
            if self.last_file[i].is_nan() {
                round((self.last[i] - frame.offset_mm[i]) / unit, XYZ_DECIMALS)
            } else {
                self.last_file[i]
            }
        });
        let d: [f64; 3] = std::array::from_fn(|i| fx[i] - prev[i]);
        // E: exact in the file frame, rounded so that relative increments telescope.
        let e_prev_exact = if self.e_file_exact.is_nan() {
            (self.last[3] - frame.offset_mm[3]) / unit
        } else {
            self.e_file_exact
        };
        let de = round(file[3], E_DECIMALS) - round(e_prev_exact, E_DECIMALS);
        let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let mut line = String::with_capacity(64);
        if len == 0.0 && de == 0.0 {
            self.last = b.pos;
            self.e_file_exact = file[3];
            if dt <= MAX_CARRIED_STILL_S {
                // Nothing moves: the next segment takes this time.
                return Ok(Wrote::Carried);
            }
            // A long stand-still: a dwell (which makes the firmware come to rest).
            line.push_str(&format!("G4 P{}", (dt * 1000.0).round() as u64));
            *shaped_clock_s += dt;
            writeln!(out, "{line}")?;
            self.lines_out += 1;
            if let Some(b) = &mut self.budget {
                b.elapse(dt);
                b.spend(line.len() + 1);
            }
            return Ok(Wrote::Line);
        }
        line.push_str("G1");
        let abs = frame.absolute_xyz;
        for (k, letter) in ['X', 'Y', 'Z'].into_iter().enumerate() {
            if d[k] != 0.0 || (k < 2 && self.last_file[k].is_nan()) {
                let v = if abs { fx[k] } else { d[k] };
                line.push(' ');
                line.push(letter);
                push_num(&mut line, v, XYZ_DECIMALS);
            }
        }
        if de != 0.0 {
            let v = if frame.absolute_e {
                round(file[3], E_DECIMALS)
            } else {
                de
            };
            line.push_str(" E");
            push_num(&mut line, v, E_DECIMALS);
        }
        // The feedrate that makes the firmware take dt for this segment (file units/min,
        // before the M220 multiplier the firmware applies).
        let dist = if len > 0.0 { len } else { de.abs() };
        // Feedrates are kept within [1 mm/s, the velocity limit set]; a feedrate above
        // the limit would not be obeyed. Clamped segments are counted.
        let unit = if frame.inches { 25.4 } else { 1.0 };
        let mult = frame.feed_multiplier.max(1e-9);
        let extrude_only = len == 0.0;
        let raw = match b.feed {
            Some(f) => f,
            // The x/y command holds still (within the rounding) while filament moves: the
            // firmware runs an extruder-only move, entered and left at rest (Klipper joins
            // no other move to one), at the speed its filament needs — not at the speed of
            // the segment before, which for a travel is far over the extruder's limit.
            None if extrude_only => dist * unit / dt.max(1e-9) * 60.0 / unit / mult,
            None => {
                // Speed the segment needs (mm/s). The firmware enters it at the previous
                // segment's speed and accelerates to its feedrate at the acceleration set:
                // when that is faster, the ramp costs time, won back by a feedrate a little
                // higher: L/F + (F − v)²/(2·A·F) = dt.
                let mut v = dist * unit / dt.max(1e-9);
                if let (Some(prev), Some(a)) = (self.feed_file_per_min, self.accel_mm_s2) {
                    let v_in = prev * unit * mult / 60.0;
                    let l = dist * unit;
                    let b = v_in + a * dt;
                    let disc = b * b - v_in * v_in - 2.0 * a * l;
                    if v > v_in && disc > 0.0 {
                        v = (b - disc.sqrt()).max(v);
                    }
                }
                v * 60.0 / unit / mult
            }
        };
        let mut max_feed = if extrude_only {
            self.max_extrude_only_feed_mm_min.min(self.max_feed_mm_min)
        } else {
            self.max_feed_mm_min
        };
        if d[2] != 0.0 && len > 0.0 {
            // The firmware scales the whole move so that z stays within its limit.
            max_feed = max_feed.min(self.max_z_feed_mm_min * len / d[2].abs());
        }
        let (lo, hi) = (MIN_FEED_MM_MIN / unit, max_feed / unit);
        if raw > hi {
            self.clamped += 1;
        }
        let (mut feed, decimals) = feed_digits(raw.clamp(lo, hi));
        if feed > hi {
            // Rounded over the limit: one unit of the last digit down.
            feed = round(feed - 10f64.powi(-(decimals as i32)), decimals);
        }
        if self.feed_file_per_min != Some(feed) {
            line.push_str(" F");
            push_num(&mut line, feed, decimals);
            self.feed_file_per_min = Some(feed);
        }
        writeln!(out, "{line}")?;
        self.lines_out += 1;
        self.segments += 1;
        self.rate.add(*shaped_clock_s);
        *shaped_clock_s += dt;
        if let Some(b) = &mut self.budget {
            b.elapse(dt);
            b.spend(line.len() + 1);
        }
        self.last_file = [fx[0], fx[1], fx[2], round(file[3], E_DECIMALS)];
        self.e_file_exact = file[3];
        self.last = b.pos;
        Ok(Wrote::Line)
    }
}

/// The extruder's share of the segment tolerance: e may depart from its original timing by
/// this many times the x/y/z tolerance (5 µm of filament is 0.012 mm³, a few hundredths
/// of a percent of what a millimetre of line carries); every move's E total stays exact.
const E_TOLERANCE_FACTOR: f64 = 5.0;

/// Whether the straight, constant-speed segment from `anchor` to the last of `pts`
/// passes within `tol` (mm, in x, y and z; [`E_TOLERANCE_FACTOR`]·`tol` in e) of every
/// point before it at its time.
fn fits(anchor: &Point, pts: &[Point], tol: f64) -> bool {
    let end = pts[pts.len() - 1];
    let span = end.t_s - anchor.t_s;
    if span <= 0.0 {
        return false;
    }
    let tol2 = tol * tol;
    pts[..pts.len() - 1].iter().all(|p| {
        let f = (p.t_s - anchor.t_s) / span;
        let mut d2 = 0.0;
        for i in 0..3 {
            let lin = anchor.pos[i] + (end.pos[i] - anchor.pos[i]) * f;
            d2 += (lin - p.pos[i]).powi(2);
        }
        let de = anchor.pos[3] + (end.pos[3] - anchor.pos[3]) * f - p.pos[3];
        d2 <= tol2 && de.abs() <= E_TOLERANCE_FACTOR * tol
    })
}

/// A feedrate rounded to [`FEED_DIGITS`] significant digits, and its decimal places.
fn feed_digits(f: f64) -> (f64, usize) {
    let mag = f.abs().max(1e-12).log10().floor() as i32;
    let decimals = (FEED_DIGITS - 1 - mag).clamp(0, 9) as usize;
    (round(f, decimals), decimals)
}

/// Appends `v` with at most `decimals` places, no trailing zeros, no `-0`, no leading zero
/// before the point (`.5`, `-.5`: what slicers write and firmware reads) — the fast path of
/// [`fmt`], for the millions of segment coordinates.
pub fn push_num(line: &mut String, v: f64, decimals: usize) {
    let mut buf = Vec::with_capacity(24);
    crate::report::push_fixed(&mut buf, v, decimals as u32);
    if buf.contains(&b'.') {
        while buf.last() == Some(&b'0') {
            buf.pop();
        }
        if buf.last() == Some(&b'.') {
            buf.pop();
        }
    }
    if buf == b"-0" {
        buf = b"0".to_vec();
    }
    let s = std::str::from_utf8(&buf).expect("ASCII digits");
    if let Some(rest) = s.strip_prefix("0.") {
        line.push('.');
        line.push_str(rest);
    } else if let Some(rest) = s.strip_prefix("-0.") {
        line.push_str("-.");
        line.push_str(rest);
    } else {
        line.push_str(s);
    }
}

/// A number with at most `decimals` places, no trailing zeros, no `-0`.
pub fn fmt(v: f64, decimals: usize) -> String {
    let s = format!("{v:.decimals$}");
    let s = if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    };
    if s == "-0" {
        "0".into()
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> CoordFrame {
        CoordFrame {
            offset_mm: [0.0; 4],
            inches: false,
            absolute_xyz: true,
            absolute_e: false,
            feed_mm_s: 10.0,
            feed_multiplier: 1.0,
        }
    }

    #[test]
    fn a_straight_constant_speed_run_is_one_segment() {
        let mut w = SegmentWriter::new([0.0, 0.0, 0.2, 0.0], 0.001, 1000.0);
        let pts: Vec<Point> = (1..=100)
            .map(|k| Point {
                t_s: k as f64 * 0.001,
                pos: [k as f64 * 0.05, 0.0, 0.2, k as f64 * 0.002],
                feed: None,
            })
            .collect();
        let mut out = Vec::new();
        let mut spans = Vec::new();
        let mut clock = 0.0;
        w.write_points(&mut out, 0.0, &pts, &frame(), &mut spans, &mut clock)
            .unwrap();
        let text = String::from_utf8(out).unwrap();
        assert_eq!(text, "G1 X5 Y0 E.2 F3000\n");
        assert_eq!(spans, vec![(1, 0.0, 0.1)]);
    }

    #[test]
    fn filament_moved_while_the_head_holds_still_runs_at_its_own_speed() {
        // A travel at 250 mm/s, then 5 ms in which x/y stay within the 1 µm rounding while
        // 0.0064 mm of filament moves (the shaped command settling as a print starts):
        // an extruder-only move for the firmware, at 1.28 mm/s of filament — once written
        // at the travel's feed (F22500 clamped), which the firmware refuses to run so fast.
        let mut w = SegmentWriter::new([0.0; 4], 0.001, 250.0)
            .with_accel(12000.0)
            .with_extrude_only_velocity(80.0);
        let travel: Vec<Point> = (1..=40)
            .map(|k| Point {
                t_s: k as f64 * 0.001,
                pos: [k as f64 * 0.25, 0.0, 0.0, 0.0],
                feed: None,
            })
            .collect();
        let hold = Point {
            t_s: 0.045,
            pos: [10.00002, 0.0, 0.0, 0.0064],
            feed: None,
        };
        let mut out = Vec::new();
        let (mut spans, mut clock) = (Vec::new(), 0.0);
        w.write_points(&mut out, 0.0, &travel, &frame(), &mut spans, &mut clock)
            .unwrap();
        w.write_points(&mut out, 0.04, &[hold], &frame(), &mut spans, &mut clock)
            .unwrap();
        let text = String::from_utf8(out).unwrap();
        assert_eq!(text, "G1 X10 Y0 F15000\nG1 E.0064 F76.8\n");
        // Faster than the extrude-only limit allows: held to it (and counted).
        let mut w = SegmentWriter::new([0.0; 4], 0.001, 250.0).with_extrude_only_velocity(80.0);
        let fast = Point {
            t_s: 0.001,
            pos: [0.0, 0.0, 0.0, 0.5],
            feed: None,
        };
        let mut out = Vec::new();
        w.write_points(&mut out, 0.0, &[fast], &frame(), &mut spans, &mut clock)
            .unwrap();
        assert_eq!(String::from_utf8(out).unwrap(), "G1 X0 Y0 E.5 F4800\n");
        assert_eq!(w.clamped, 1);
    }

    #[test]
    fn relative_extrusion_increments_sum_to_the_total() {
        let mut w = SegmentWriter::new([0.0; 4], 1e-6, 1000.0);
        // A curved path with extrusion: many segments, E must still sum exactly.
        let pts: Vec<Point> = (1..=300)
            .map(|k| {
                let t = k as f64 * 0.001;
                Point {
                    t_s: t,
                    pos: [
                        10.0 * (t * 20.0).sin(),
                        10.0 * (t * 20.0).cos(),
                        0.0,
                        0.0333333 * k as f64,
                    ],
                    feed: None,
                }
            })
            .collect();
        let mut out = Vec::new();
        let mut spans = Vec::new();
        let mut clock = 0.0;
        w.write_points(&mut out, 0.0, &pts, &frame(), &mut spans, &mut clock)
            .unwrap();
        let text = String::from_utf8(out).unwrap();
        let e: f64 = text
            .lines()
            .filter_map(|l| l.split(' ').find(|w| w.starts_with('E')))
            .map(|w| w[1..].parse::<f64>().unwrap())
            .sum();
        assert!((e - 0.0333333 * 300.0).abs() < 1e-5, "{e}");
        assert!(spans.len() > 10);
    }
}
