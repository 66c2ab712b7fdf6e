//! `calibrate fit` on a Klipper raw file of `TEST_RESONANCES`: 60 s at 3.2 kHz, three sensor
//! axes (issue 8: under 0.2 s). Beside it, in the same run, the same file through Klipper's
//! own method as this project implements it (read, project, Welch PSD, peak pick), the
//! output-only estimate that `calibrate_shaper.py` makes.

use criterion::{criterion_group, criterion_main, Criterion};
use hfbf_gcode::calib::data::{self, KlipperTest};
use hfbf_gcode::calib::run::{fit_recording, CommandSource, FitOptions};
use hfbf_gcode::calib::spectrum;
use hfbf_gcode::calib::synth::klipper_raw_text;
use hfbf_gcode::profile::Profile;

fn bench(c: &mut Criterion) {
    let test = KlipperTest {
        hz_per_s: 2.0,
        freq_end_hz: 125.0,
        ..KlipperTest::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("raw_data_x_bench.csv");
    std::fs::write(
        &path,
        klipper_raw_text(0, (48.0, 0.07, 80.0), &test, 3200.0, 1),
    )
    .unwrap();
    let mut profile = Profile::default_profile();
    profile.name = "bench".into();
    let opts = FitOptions {
        axis: Some(0),
        command: CommandSource::KlipperTest(test),
    };
    let mut g = c.benchmark_group("calibrate");
    g.sample_size(10);
    g.bench_function("fit_60s_3k2", |b| {
        b.iter(|| fit_recording(&path, &profile, &opts).unwrap())
    });
    g.bench_function("klipper_psd_peak_60s_3k2", |b| {
        b.iter(|| {
            let raw = data::read_klipper_raw(&path).unwrap();
            let (proj, clock, _) = data::klipper_projection(&raw).unwrap();
            let (f, p) = spectrum::klipper_psd(&proj, clock.sample_rate_hz);
            spectrum::peak(&f, &p, 5.0, 200.0)
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
