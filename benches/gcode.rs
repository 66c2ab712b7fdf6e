//! Front-end speed: G-code parsing (MB/s) and planning + sampling (samples/s).
//!
//! `cargo bench --bench gcode`. Inputs are the largest real file in tests/data/gcode
//! (PrusaSlicer 3DBenchy, 1.9 MB) and that print twice over (a 2 h 05 min print at the
//! paper printer's limits, 7.5 M samples), the "2-hour print".

use std::hint::black_box;
use std::path::Path;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use hfbf_gcode::gcode::{lex_line, LineReader, Statement};
use hfbf_gcode::plan::{self, PlanError, Sample};
use hfbf_gcode::profile::Profile;

fn largest_file() -> Vec<u8> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/gcode");
    let mut best: Option<(u64, std::path::PathBuf)> = None;
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "gcode") {
            let len = p.metadata().unwrap().len();
            if best.as_ref().is_none_or(|(l, _)| len > *l) {
                best = Some((len, p));
            }
        }
    }
    std::fs::read(best.unwrap().1).unwrap()
}

fn parse(data: &[u8]) -> usize {
    let mut reader = LineReader::new(data);
    let mut st = Statement::default();
    let mut words = 0;
    while let Some((_, line, _)) = reader.next_line().unwrap() {
        lex_line(line, &mut st).unwrap();
        words += st.words.len();
    }
    words
}

fn plan_and_sample(data: &[u8], profile: &Profile) -> (f64, u64) {
    let mut acc = 0.0;
    let summary = plan::plan_reader(data, profile, |s: &Sample| -> Result<(), PlanError> {
        acc += s.pos[0] + s.pos[1];
        Ok(())
    })
    .unwrap();
    (acc, summary.samples)
}

fn benches(c: &mut Criterion) {
    let data = largest_file();
    // The paper printer, as in docs/PERFORMANCE.md (the default plans faster: fewer samples).
    let profile = Profile::paper_profile();
    let mut g = c.benchmark_group("parse");
    g.throughput(Throughput::Bytes(data.len() as u64));
    g.bench_function("lex_largest_file", |b| {
        b.iter(|| black_box(parse(black_box(&data))))
    });
    g.finish();

    let (_, samples) = plan_and_sample(&data, &profile);
    let mut g = c.benchmark_group("plan");
    g.sample_size(10);
    g.throughput(Throughput::Elements(samples));
    g.bench_function("parse_plan_sample_largest_file", |b| {
        b.iter(|| black_box(plan_and_sample(black_box(&data), &profile)))
    });
    let twice = [data.as_slice(), data.as_slice()].concat();
    let (_, samples) = plan_and_sample(&twice, &profile);
    g.throughput(Throughput::Elements(samples));
    g.bench_function("parse_plan_sample_2h_print", |b| {
        b.iter(|| black_box(plan_and_sample(black_box(&twice), &profile)))
    });
    g.finish();
}

criterion_group!(gcode, benches);
criterion_main!(gcode);
