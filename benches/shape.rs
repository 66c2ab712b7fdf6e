//! The main job end to end (`cargo bench --bench shape`): parse, plan, shape both axes and
//! write the shaped G-code, in memory, for the largest shared real file (3DBenchy,
//! PrusaSlicer 2.3.3: a 1 h 02 min 53 s print as planned with the paper printer's profile, as in
//! docs/PERFORMANCE.md).
//! Real-time factor = print duration / time per iteration; the figures are printed once
//! before the measurements.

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

fn shape(input: &[u8], p: &Profile, controller: Controller) -> (usize, f64) {
    let opts = ShapeOptions {
        controller,
        tolerance_mm: 0.001,
        sim: SimOptions::default(),
        max_deviation_mm: 5.0,
        hold_rest_s: hfbf_gcode::shape::default_hold_rest_s(p),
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
    for name in ["fbs", "hybrid"] {
        let controller = Controller::from_name(name).unwrap();
        let t0 = Instant::now();
        let (_, print_s) = shape(&input, &p, controller);
        let dt = t0.elapsed().as_secs_f64();
        eprintln!(
            "{name}: {print_s:.0} s print shaped in {dt:.2} s = {:.0}× real time",
            print_s / dt
        );
        g.bench_function(name, |b| {
            b.iter(|| black_box(shape(&input, &p, controller)))
        });
    }
    g.finish();
}

criterion_group!(shape_benches, benches);
criterion_main!(shape_benches);
