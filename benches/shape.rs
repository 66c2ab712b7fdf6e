//! The main job end to end (`cargo bench --bench shape`): parse, plan, shape both axes and
//! write the shaped G-code, in memory, for the largest shared real file (3DBenchy,
//! PrusaSlicer 2.3.3: a 1 h 02 min 53 s print as planned with the paper printer's profile,
//! as in docs/PERFORMANCE.md). Real-time factor = print duration / time per iteration; the
//! figures (best of three, with the hybrid job's ratio to the fbs job in the same run) are
//! printed before the measurements. The hybrid job runs each axis on a worker thread of its
//! own, pipelined with the writing.

use std::hint::black_box;
use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion};
use hfbf_gcode::control::track::Controller;
use hfbf_gcode::model::SimOptions;
use hfbf_gcode::profile::Profile;
use hfbf_gcode::shape::{shape_reader, ShapeOptions};

const FILE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/data/gcode/prusaslicer-2.3.3_3dbenchy.gcode"
);

fn shape(input: &[u8], p: &Profile, controllers: [Controller; 2]) -> (usize, f64) {
    let opts = ShapeOptions {
        controllers,
        tolerance_mm: hfbf_gcode::shape::DEFAULT_TOLERANCE_MM,
        sim: SimOptions::default(),
        max_deviation_mm: 5.0,
        settle_s: hfbf_gcode::shape::default_settle_s(p),
        firmware_shaper: hfbf_gcode::shape::FirmwareShaperMode::Off,
    };
    let mut out = Vec::with_capacity(input.len() * 8);
    let mut map = Vec::new();
    let stats = shape_reader(input, p, p, &opts, &mut out, &mut map, |_| {}).unwrap();
    (out.len(), stats.original_duration_s)
}

fn benches(c: &mut Criterion) {
    let input = std::fs::read(FILE).unwrap();
    let p = Profile::paper_profile();
    let mut g = c.benchmark_group("shape_benchy");
    g.sample_size(10);
    let mut fbs_s = f64::NAN;
    for name in ["fbs", "hybrid"] {
        let controller = Controller::for_printer(name, &p).unwrap();
        // Best of three one-shot runs, for the same-run ratio (the machine's speed cancels).
        let mut dt = f64::INFINITY;
        let mut print_s = 0.0;
        for _ in 0..3 {
            let t0 = Instant::now();
            print_s = shape(&input, &p, controller).1;
            dt = dt.min(t0.elapsed().as_secs_f64());
        }
        if name == "fbs" {
            fbs_s = dt;
        }
        eprintln!(
            "{name}: {print_s:.0} s print shaped in {dt:.2} s = {:.0}× real time, {:.2}× the fbs job",
            print_s / dt,
            dt / fbs_s
        );
        g.bench_function(name, |b| {
            b.iter(|| black_box(shape(&input, &p, controller)))
        });
    }
    g.finish();
}

criterion_group!(shape_benches, benches);
criterion_main!(shape_benches);
