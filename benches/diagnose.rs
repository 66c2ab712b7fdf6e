//! `diagnose` on a 60 s, 1 kHz, two-axis recording of a real print path (issue 9: under
//! 5 s): the first minute of `gcode-samples/cube.gcode` planned with the Prusa MK3S
//! profile, a plant with Coulomb friction hidden on x and a second mode on y, below the
//! accelerometer noise. Beside it, in the same run, one simulation of that recording's
//! command through the profile (both axes), the unit the diagnosis is made of; and the
//! diagnosis of a noise-only recording of the same path (nothing to find).

use criterion::{criterion_group, criterion_main, Criterion};
use hfbf_gcode::diag::synth::{self, Concealed};
use hfbf_gcode::diag::{diagnose, Channel};
use hfbf_gcode::profile::{Effect, Profile};

fn bench(c: &mut Criterion) {
    let root = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let profile = Profile::from_file(&root.join("machine-profiles/prusa-mk3s.json")).unwrap();
    let gcode = std::fs::read(root.join("gcode-samples/cube.gcode")).unwrap();
    let case = Concealed {
        rate_hz: 1000.0,
        skip_s: 0.0,
        seconds: 60.0,
        t0_s: 0.0,
        channel: Channel::Acc,
        hidden: vec![
            (0, Effect::CoulombFriction { force: 50.0 }),
            (
                1,
                Effect::SecondMode {
                    frequency_hz: 95.0,
                    damping_ratio: 0.04,
                    mass_ratio: 0.05,
                },
            ),
        ],
        ratio: 0.6,
        bias: [35.0, -20.0],
        seed: 21,
    };
    let (data, _) = synth::recording(&gcode, &profile, &case).unwrap();
    let quiet = Concealed {
        hidden: Vec::new(),
        ratio: 0.02,
        ..case.clone()
    };
    let (noise_only, _) = synth::recording(&gcode, &profile, &quiet).unwrap();
    let mut g = c.benchmark_group("diagnose");
    g.sample_size(10);
    g.bench_function("two_effects_60s_1k_2axes", |b| {
        b.iter(|| diagnose(&data, &profile).unwrap())
    });
    g.bench_function("noise_only_60s_1k_2axes", |b| {
        b.iter(|| diagnose(&noise_only, &profile).unwrap())
    });
    g.bench_function("one_simulation_60s_1k_2axes", |b| {
        b.iter(|| synth::run(&profile, 1000.0, &data.cmd_mm).unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
