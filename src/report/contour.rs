//! Contour error: the distance from the simulated nozzle to the planned path — what shows
//! on a printed wall (ringing, corner rounding, bulges), where the error along the path
//! (the nozzle a little early or late on its own line) does not.
//!
//! The path is the planned x/y motion sampled every Ts; between samples it is the straight
//! segment joining them. A nozzle sample's contour error is its distance to the nearest
//! point of that polyline within [`CONTOUR_SEARCH_S`] of the path time it stands for (a
//! local search: a part whose walls lie close together would otherwise measure the
//! distance to the neighbouring wall). Statistics are streamed in bounded memory: RMS,
//! largest, and the 99th percentile from a histogram with 0.5 % wide bins.
//!
//! ```
//! use hfbf_gcode::report::contour::ContourTracker;
//!
//! // A straight path along x at 100 mm/s, the nozzle 5 µm beside it and 2 ms late.
//! let mut t = ContourTracker::new(0.001);
//! for k in 0..200 {
//!     t.push_path([k as f64 * 0.1, 0.0]);
//!     let late = (k as f64 - 2.0).max(0.0);
//!     t.push_nozzle(k as f64, [late * 0.1, 0.005], true);
//! }
//! let s = t.finish();
//! assert!((s.rms_um - 5.0).abs() < 1e-6, "{}", s.rms_um);
//! ```

use std::collections::VecDeque;

use serde::Serialize;

/// Half-width of the search along the path (s): the nozzle is compared with the path
/// from this long before to this long after the time it stands for. Covers the lag of a
/// causal firmware shaper (a ZV echo half a period late at 20 Hz is 25 ms) and of the
/// plant, and is short enough that at printing speeds the neighbouring wall of a part
/// (0.4 mm away) stays out of reach unless the error is that large.
pub const CONTOUR_SEARCH_S: f64 = 0.03;

/// Bits of an f64's mantissa kept in a histogram bin: 2⁷ bins per octave (0.5 % wide),
/// read straight off the number's bit pattern.
const BIN_MANTISSA_BITS: u32 = 7;
/// Smallest error binned (µm); below it counts in the first bin.
const HIST_MIN_UM: f64 = 1e-3;
/// Largest error binned (µm): 100 mm.
const HIST_MAX_UM: f64 = 1e5;

/// The histogram bin of a value (µm), clamped to the range.
fn bin_of(um: f64) -> usize {
    let v = um.clamp(HIST_MIN_UM, HIST_MAX_UM);
    ((v.to_bits() - HIST_MIN_UM.to_bits()) >> (52 - BIN_MANTISSA_BITS)) as usize
}

/// The smallest value of the bin after `b` (µm): bin `b`'s upper edge.
fn bin_upper_um(b: usize) -> f64 {
    let first = HIST_MIN_UM.to_bits() >> (52 - BIN_MANTISSA_BITS);
    f64::from_bits((first + b as u64 + 1) << (52 - BIN_MANTISSA_BITS))
}

/// Contour error statistics (µm).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct ContourStats {
    /// Root mean square (µm).
    pub rms_um: f64,
    /// 99th percentile (µm; 0.5 % bins).
    pub p99_um: f64,
    /// Largest (µm).
    pub max_um: f64,
    /// Samples.
    pub samples: u64,
}

/// Streams distances into [`ContourStats`].
#[derive(Debug, Clone)]
pub struct ContourAcc {
    sq: f64,
    max: f64,
    n: u64,
    hist: Vec<u64>,
}

impl Default for ContourAcc {
    fn default() -> Self {
        ContourAcc {
            sq: 0.0,
            max: 0.0,
            n: 0,
            hist: vec![0; bin_of(HIST_MAX_UM) + 1],
        }
    }
}

impl ContourAcc {
    /// One distance (mm).
    pub fn add(&mut self, d_mm: f64) {
        let um = 1e3 * d_mm;
        self.sq += um * um;
        self.max = self.max.max(um);
        self.n += 1;
        self.hist[bin_of(um)] += 1;
    }

    /// Adds what `other` gathered.
    pub fn merge(&mut self, other: &ContourAcc) {
        self.sq += other.sq;
        self.max = self.max.max(other.max);
        self.n += other.n;
        for (a, b) in self.hist.iter_mut().zip(&other.hist) {
            *a += b;
        }
    }

    /// The statistics so far.
    pub fn stats(&self) -> ContourStats {
        if self.n == 0 {
            return ContourStats::default();
        }
        // The 99th percentile: the upper edge of the bin where the cumulative count
        // reaches 99 % (never above the largest value seen).
        let want = (0.99 * self.n as f64).ceil() as u64;
        let mut seen = 0;
        let mut p99 = self.max;
        for (b, &c) in self.hist.iter().enumerate() {
            seen += c;
            if seen >= want {
                p99 = bin_upper_um(b).min(self.max);
                break;
            }
        }
        ContourStats {
            rms_um: (self.sq / self.n as f64).sqrt(),
            p99_um: p99,
            max_um: self.max,
            samples: self.n,
        }
    }
}

/// How far beyond the best distance so far the path may wander before the search stops
/// going that way (mm): the path could come back nearer only after leaving by more than
/// this, and then what it comes back to is another part of the print.
pub const SEARCH_MARGIN_MM: f64 = 0.5;

/// Squared distance (mm²) from `p` to the polyline through `point(lo)…point(hi)`,
/// searched outward from `point(centre)` in both directions, each direction until the path
/// is more than [`SEARCH_MARGIN_MM`] farther from `p` than the nearest point found.
pub fn polyline_distance_sq(
    p: [f64; 2],
    centre: usize,
    lo: usize,
    hi: usize,
    point: impl Fn(usize) -> [f64; 2],
) -> f64 {
    let centre = centre.clamp(lo, hi);
    let c = point(centre);
    let mut best = (c[0] - p[0]).powi(2) + (c[1] - p[1]).powi(2);
    // The segment from a to b, its start's squared distance from p known.
    let seg = |a: [f64; 2], b: [f64; 2]| -> f64 {
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let (px, py) = (p[0] - a[0], p[1] - a[1]);
        let l2 = dx * dx + dy * dy;
        let t = if l2 > 0.0 {
            ((px * dx + py * dy) / l2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        (px - t * dx).powi(2) + (py - t * dy).powi(2)
    };
    for dir in [1i64, -1] {
        let mut a = c;
        let mut i = centre as i64;
        loop {
            let j = i + dir;
            if j < lo as i64 || j > hi as i64 {
                break;
            }
            let b = point(j as usize);
            best = best.min(seg(a, b));
            let d_b = ((b[0] - p[0]).powi(2) + (b[1] - p[1]).powi(2)).sqrt();
            if d_b > best.sqrt() + SEARCH_MARGIN_MM {
                break;
            }
            a = b;
            i = j;
        }
    }
    best
}

/// The contour error of a nozzle whose path samples arrive in step with it (the same
/// clock, possibly ahead): each nozzle sample waits until the path is known
/// [`CONTOUR_SEARCH_S`] beyond the time it stands for.
#[derive(Debug, Clone)]
pub struct ContourTracker {
    half: usize,
    path: VecDeque<[f64; 2]>,
    /// Global index of `path[0]`.
    base: u64,
    /// (path index it stands for, nozzle position, class).
    pending: VecDeque<(f64, [f64; 2], u8)>,
    /// One accumulator per class of sample (class 0 unless [`ContourTracker::classes`]).
    acc: Vec<ContourAcc>,
}

impl ContourTracker {
    /// A tracker for paths sampled every `ts_s`.
    pub fn new(ts_s: f64) -> ContourTracker {
        Self::classes(ts_s, 1)
    }

    /// A tracker whose counted samples fall in `n` classes, each with its own statistics
    /// ([`ContourTracker::push_nozzle_in`], [`ContourTracker::finish_classes`]).
    pub fn classes(ts_s: f64, n: usize) -> ContourTracker {
        ContourTracker {
            half: (CONTOUR_SEARCH_S / ts_s).round().max(1.0) as usize,
            path: VecDeque::new(),
            base: 0,
            pending: VecDeque::new(),
            acc: vec![ContourAcc::default(); n.max(1)],
        }
    }

    /// The next path sample (mm).
    pub fn push_path(&mut self, xy: [f64; 2]) {
        self.path.push_back(xy);
        self.evaluate(false);
    }

    /// A nozzle position (mm) standing for path index `at` (fractional: between samples);
    /// `counted` says whether it enters the statistics (e.g. only while printing).
    pub fn push_nozzle(&mut self, at: f64, xy: [f64; 2], counted: bool) {
        if counted {
            self.push_nozzle_in(at, xy, 0);
        }
    }

    /// [`ContourTracker::push_nozzle`] of a counted sample of class `class`.
    pub fn push_nozzle_in(&mut self, at: f64, xy: [f64; 2], class: u8) {
        self.pending.push_back((at, xy, class));
        self.evaluate(false);
    }

    fn evaluate(&mut self, all: bool) {
        let known = self.base + self.path.len() as u64;
        while let Some(&(at, xy, class)) = self.pending.front() {
            let centre = at.max(0.0).round() as u64;
            if !all && centre + (self.half as u64) >= known {
                break;
            }
            self.pending.pop_front();
            if self.path.is_empty() {
                continue;
            }
            let last = self.base + self.path.len() as u64 - 1;
            let lo = centre
                .saturating_sub(self.half as u64)
                .clamp(self.base, last);
            let hi = (centre + self.half as u64).clamp(self.base, last);
            let d2 = polyline_distance_sq(
                xy,
                (centre.clamp(self.base, last) - self.base) as usize,
                (lo - self.base) as usize,
                (hi - self.base) as usize,
                |i| self.path[i],
            );
            self.acc[class as usize].add(d2.sqrt());
        }
        // Keep what the oldest waiting (or the next) sample may search.
        let oldest = self
            .pending
            .front()
            .map_or(known, |p| p.0.max(0.0).round() as u64);
        let keep_from = oldest.saturating_sub(self.half as u64 + 1);
        while self.base < keep_from && self.path.len() > 1 {
            self.path.pop_front();
            self.base += 1;
        }
    }

    /// Evaluates what is left and returns the statistics.
    pub fn finish(self) -> ContourStats {
        self.finish_classes()[0]
    }

    /// Evaluates what is left; the statistics of each class and of all together (last).
    pub fn finish_classes(mut self) -> Vec<ContourStats> {
        self.evaluate(true);
        let mut all = ContourAcc::default();
        for a in &self.acc {
            all.merge(a);
        }
        self.acc
            .iter()
            .chain([&all])
            .map(ContourAcc::stats)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_corner_cut_is_its_distance_to_the_nearest_leg() {
        // An L-shaped path; a nozzle point inside the corner, 0.01 mm from both legs.
        let pts = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]];
        let d2 = polyline_distance_sq([0.99, 0.01], 0, 0, 2, |i| pts[i]);
        assert!((d2.sqrt() - 0.01).abs() < 1e-12);
        // Beyond the end: the distance to the end point.
        let d2 = polyline_distance_sq([1.0, 1.5], 2, 0, 2, |i| pts[i]);
        assert!((d2.sqrt() - 0.5).abs() < 1e-12);
    }

    #[test]
    fn the_search_stays_local() {
        // Out along y = 0, back along y = 0.4 (a wall 0.4 mm away): a nozzle 0.3 mm off
        // its own line is 0.3 mm off, not 0.1 mm from the other wall it passed long ago.
        let mut t = ContourTracker::new(0.001);
        let n = 2000;
        for k in 0..n {
            let s = k as f64 * 0.1;
            let xy = if s < 100.0 {
                [s, 0.0]
            } else {
                [200.0 - s, 0.4]
            };
            t.push_path(xy);
            let off = if s < 100.0 { -0.3 } else { 0.7 };
            t.push_nozzle(k as f64, [xy[0], off], k > 1500);
        }
        let s = t.finish();
        assert_eq!(s.samples, 499);
        assert!((s.max_um - 300.0).abs() < 1e-6, "{}", s.max_um);
    }

    #[test]
    fn the_99th_percentile_is_within_a_bin() {
        let mut a = ContourAcc::default();
        for k in 0..10_000 {
            // 1 … 10000 nm: the 99th percentile is 9.9 µm.
            a.add(k as f64 * 1e-6 + 1e-6);
        }
        let s = a.stats();
        assert!((s.p99_um / 9.9 - 1.0).abs() < 0.01, "{}", s.p99_um);
        assert!((s.max_um - 10.0).abs() < 1e-9);
    }
}
