//! Helpers shared by the integration tests: real fixture files, and a plan run that
//! keeps both the planned moves and the samples so tests can check one against the other.
#![allow(dead_code)]

use std::cell::Cell;
use std::path::{Path, PathBuf};
use std::rc::Rc;

use hfbf_gcode::plan::{
    self, ItemSink, PlanError, PlanItem, PlanSummary, PlannedMove, Sample, Sampler,
};
use hfbf_gcode::profile::Profile;

/// The real slicer files under `tests/data/gcode/`, sorted.
pub fn real_gcode_files() -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/gcode");
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "gcode"))
        .collect();
    files.sort();
    assert!(files.len() >= 10, "fixtures missing: {files:?}");
    files
}

/// A bundled profile by file stem.
pub fn bundled_profile(name: &str) -> Profile {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("machine-profiles")
        .join(format!("{name}.json"));
    Profile::from_file(&path).unwrap()
}

/// A bundled profile without its travel range (for programs that wander anywhere).
pub fn unbounded_profile(name: &str) -> Profile {
    let mut p = bundled_profile(name);
    for l in [&mut p.axes.x.limits, &mut p.axes.y.limits, &mut p.axes.z] {
        l.position_min_mm = f64::NEG_INFINITY;
        l.position_max_mm = f64::INFINITY;
    }
    p
}

/// Everything a plan produced.
pub struct Recorded {
    pub summary: PlanSummary,
    pub moves: Vec<PlannedMove>,
    /// Samples (empty unless asked for).
    pub samples: Vec<Sample>,
    pub items: Vec<PlanItem>,
    /// Finite-difference peaks inside moves: `[axis][v, a, j]`.
    pub fd_peaks: [[f64; 3]; 4],
    /// Number of 4-sample windows inside one move that were checked.
    pub fd_windows: usize,
    /// Number of samples.
    pub sample_count: u64,
    /// The last two samples.
    pub last_two: [Sample; 2],
    /// Whether every sample was finite.
    pub all_finite: bool,
}

struct Recorder<S> {
    moves: Vec<PlannedMove>,
    items: Vec<PlanItem>,
    keep_items: bool,
    current: Rc<Cell<(f64, f64, usize)>>,
    sampler: S,
}

impl<S: ItemSink> ItemSink for Recorder<S> {
    fn item(&mut self, item: &PlanItem) -> Result<(), PlanError> {
        if let PlanItem::Move(m) = item {
            self.moves.push(m.clone());
            self.current.set((
                m.t_start_s,
                m.t_start_s + m.curve.duration_s,
                self.moves.len(),
            ));
        }
        if self.keep_items {
            self.items.push(item.clone());
        }
        self.sampler.item(item)
    }
}

/// Finite differences of samples over windows of four samples inside one planned move
/// (within a move the profile is C², so the differences are averages of the true
/// derivatives and must respect the limits).
struct FdCheck {
    ts: f64,
    window: [(Sample, usize); 4],
    filled: usize,
    peaks: [[f64; 3]; 4],
    windows: usize,
}

impl FdCheck {
    fn push(&mut self, s: Sample, owner: usize) {
        self.window.rotate_left(1);
        self.window[3] = (s, owner);
        self.filled = (self.filled + 1).min(4);
        if self.filled < 4 || owner == 0 || self.window.iter().any(|w| w.1 != owner) {
            return;
        }
        self.windows += 1;
        let ts = self.ts;
        for i in 0..4 {
            let [a, b, c, d] = self.window.map(|w| w.0.pos[i]);
            let v = ((c - b) / ts).abs();
            let acc = ((c - 2.0 * b + a) / (ts * ts)).abs();
            let jerk = ((d - 3.0 * c + 3.0 * b - a) / (ts * ts * ts)).abs();
            let p = &mut self.peaks[i];
            p[0] = p[0].max(v);
            p[1] = p[1].max(acc);
            p[2] = p[2].max(jerk);
        }
    }
}

/// Plans `gcode`, checking finite differences on the fly; keeps samples and all items
/// only when asked.
pub fn record_with(
    gcode: &[u8],
    profile: &Profile,
    keep_samples: bool,
    keep_items: bool,
) -> Result<Recorded, PlanError> {
    let mut samples = Vec::new();
    let current = Rc::new(Cell::new((0.0, 0.0, 0usize)));
    let mut fd = FdCheck {
        ts: profile.sample_time_s,
        window: [(
            Sample {
                t_s: 0.0,
                pos: [0.0; 4],
                line: 0,
            },
            0,
        ); 4],
        filled: 0,
        peaks: [[0.0; 3]; 4],
        windows: 0,
    };
    let mut last_two = [Sample {
        t_s: 0.0,
        pos: [0.0; 4],
        line: 0,
    }; 2];
    let mut all_finite = true;
    let start = plan::Interpreter::new(profile).machine_position();
    let cur = current.clone();
    let sampler = Sampler::new(profile.sample_time_s, start, |s: &Sample| {
        let (t0, t1, idx) = cur.get();
        let owner = if s.t_s >= t0 && s.t_s < t1 { idx } else { 0 };
        fd.push(*s, owner);
        last_two = [last_two[1], *s];
        all_finite &= s.pos.iter().all(|v| v.is_finite());
        if keep_samples {
            samples.push(*s);
        }
        Ok(())
    });
    let rec = Recorder {
        moves: Vec::new(),
        items: Vec::new(),
        keep_items,
        current,
        sampler,
    };
    // The project's S-curve planner, whatever law the profile asks for: these tests check
    // its guarantees (limits, continuity).
    let (mut summary, rec) = plan::plan_items_with(gcode, profile, plan::Law::SCurve, rec)?;
    let (_, n) = rec.sampler.finish()?;
    summary.samples = n;
    let (moves, items) = (rec.moves, rec.items);
    Ok(Recorded {
        summary,
        moves,
        samples,
        items,
        fd_peaks: fd.peaks,
        fd_windows: fd.windows,
        sample_count: n,
        last_two,
        all_finite,
    })
}

/// Plans `gcode` keeping samples (and all items when `keep_items`).
pub fn record(gcode: &[u8], profile: &Profile, keep_items: bool) -> Result<Recorded, PlanError> {
    record_with(gcode, profile, true, keep_items)
}

/// A dense stream of short moves (a circle of radius 40 mm at 100 ± 20 mm/s, one line every
/// `seg_ms` milliseconds for `seconds`): what a shaped file looks like to the firmware's
/// host. Klipper's batch-mode timing of these streams is measured in firmware_laws.rs.
/// It starts with 5 s of slow travel: in the first second of a batch run Klipper's timing
/// depends on the host's wall clock, which no emulation can reproduce.
pub fn synthetic_stream(seg_ms: u32, seconds: f64) -> String {
    let mut g = String::from("G90\nM83\nG1 X10 Y10 F600\nG1 X190 Y150 F6000\nG1 X190 Y150 F6000\n");
    let dt = seg_ms as f64 * 1e-3;
    let mut t = 0.0;
    let mut k = 0u64;
    while t < seconds {
        let v = 100.0 + 20.0 * (t * 3.0).sin();
        let th = t * 100.0 / 40.0;
        let (x, y) = (150.0 + 40.0 * th.cos(), 150.0 + 40.0 * th.sin());
        g.push_str(&format!("G1 X{x:.4} Y{y:.4} E0.00300 F{:.3}\n", v * 60.0));
        k += 1;
        t = k as f64 * dt;
    }
    g
}

/// The file as a batch run feeds it to Klipper: homed by a first line, no `G28`.
pub fn prepare_for_batch(text: &str) -> String {
    let mut out = String::from("SET_KINEMATIC_POSITION X=0 Y=0 Z=0 ; kbatch preamble\n");
    for line in text.lines() {
        let l = line.trim_start();
        let l = l
            .strip_prefix(['N', 'n'])
            .map(|r| {
                r.trim_start_matches(|c: char| c.is_ascii_digit())
                    .trim_start()
            })
            .unwrap_or(l);
        let g28 = (l.starts_with("G28") || l.starts_with("g28"))
            && !l[3..].starts_with(|c: char| c.is_ascii_digit() || c == '.');
        if g28 {
            out.push_str("; kbatch: ");
        }
        out.push_str(line);
        out.push('\n');
    }
    out
}
