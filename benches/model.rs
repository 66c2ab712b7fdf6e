//! Speed of the axis models: the streaming FOH filter and the virtual printer.
//!
//! `cargo bench --bench model`. Throughput is in command samples per second; at Ts = 1 ms,
//! N samples/s is N/1000 times real time. Before the criterion runs, a short report gives
//! the same figures in CPU time of the benchmark thread (Linux), which stays meaningful
//! when other jobs share the cores and wall-clock timings wander. The axis is the paper
//! printer's x axis with its plant (docs/PERFORMANCE.md measures that one).

use std::hint::black_box;

use criterion::{criterion_group, BenchmarkId, Criterion, Throughput};
use hfbf_gcode::model::{DiscreteAxis, SimOptions, VirtualAxis, VirtualPrinter, DEFAULT_SUBSTEPS};
use hfbf_gcode::profile::{Effect, Profile};

/// A staircase 0 → 10 → 20 → 30 → 20 → 10 → 0 mm with cosine-blended 150 ms moves and
/// 100 ms rests, repeated to `n` samples at Ts = 1 ms.
fn command(n: usize) -> Vec<f64> {
    let levels = [0.0, 10.0, 20.0, 30.0, 20.0, 10.0, 0.0];
    let mut out = Vec::with_capacity(n);
    while out.len() < n {
        for w in levels.windows(2) {
            for k in 0..150 {
                let s = 0.5 - 0.5 * (std::f64::consts::PI * k as f64 / 150.0).cos();
                out.push(w[0] + (w[1] - w[0]) * s);
            }
            out.extend(std::iter::repeat_n(w[1], 100));
        }
    }
    out.truncate(n);
    out
}

fn bench_models(c: &mut Criterion) {
    let profile = Profile::paper_profile();
    let ts = profile.sample_time_s;
    let n = 10_000;
    let u = command(n);

    let mut group = c.benchmark_group("model");
    group.throughput(Throughput::Elements(n as u64));

    let filter = DiscreteAxis::from_model(&profile.axes.x.model, ts);
    group.bench_function("foh_filter_push", |b| {
        b.iter(|| {
            let mut f = filter.filter_at_rest(0.0);
            let mut acc = 0.0;
            for &x in &u {
                acc += f.push(x);
            }
            black_box(acc)
        })
    });

    let mut axes = vec![
        ("no_effects", profile.axes.x.clone()),
        ("paper_effects", profile.axes.x.clone()),
        ("all_single_axis_effects", profile.axes.x.clone()),
    ];
    axes[0].1.effects.clear();
    axes[2].1.effects.extend([
        Effect::CoulombFriction { force: 200.0 },
        Effect::Backlash { width: 0.05 },
        Effect::SecondMode {
            frequency_hz: 60.0,
            damping_ratio: 0.03,
            mass_ratio: 0.05,
        },
        Effect::StiffnessVariation { slope: 0.002 },
        Effect::TimeDelay { seconds: 0.0025 },
    ]);
    for substeps in [1, DEFAULT_SUBSTEPS] {
        for (name, axis) in &axes {
            let opts = SimOptions {
                substeps,
                ..SimOptions::default()
            };
            let sim = VirtualAxis::new(axis, ts, opts).unwrap();
            group.bench_with_input(
                BenchmarkId::new(
                    format!("virtual_axis_{name}"),
                    format!("{substeps}_substeps"),
                ),
                &u,
                |b, u| {
                    b.iter(|| {
                        let mut s = sim.clone();
                        s.start(u[0]).unwrap();
                        let mut acc = 0.0;
                        for &x in &u[1..] {
                            acc += s.step(x);
                        }
                        black_box(acc)
                    })
                },
            );
        }
    }

    let mut coupled = profile.axes.clone();
    coupled.y.effects.push(Effect::AxisCoupling {
        source_axis: 0,
        coefficient: 0.05,
    });
    let uxy: Vec<[f64; 2]> = u.iter().map(|&x| [x, 0.5 * x]).collect();
    for (name, axes) in [("independent", &profile.axes), ("coupled", &coupled)] {
        let printer = VirtualPrinter::new(axes, ts, SimOptions::default()).unwrap();
        group.bench_function(format!("virtual_printer_xy_{name}"), |b| {
            b.iter(|| {
                let mut p = printer.clone();
                p.start(uxy[0]).unwrap();
                let mut acc = 0.0;
                for &x in &uxy[1..] {
                    let y = p.step(x);
                    acc += y[0] + y[1];
                }
                black_box(acc)
            })
        });
    }
    group.finish();
}

/// CPU time (ns) this thread has run, from `/proc/thread-self/schedstat`.
fn thread_cpu_ns() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

/// Prints ns per sample and samples per second (CPU time) for the default settings.
fn cpu_time_report() {
    if thread_cpu_ns().is_none() {
        return;
    }
    let profile = Profile::paper_profile();
    let ts = profile.sample_time_s;
    let u = command(10_000);
    let reps = 100;
    let report = |name: &str, mut run: Box<dyn FnMut() -> f64>| {
        black_box(run());
        let t0 = thread_cpu_ns().unwrap_or(0);
        let mut acc = 0.0;
        for _ in 0..reps {
            acc += run();
        }
        let dt = thread_cpu_ns().unwrap_or(0).saturating_sub(t0) as f64;
        black_box(acc);
        let ns = dt / (reps * u.len()) as f64;
        println!(
            "cpu-time {name:40} {ns:8.1} ns/sample {:8.2} Msamples/s",
            1e3 / ns
        );
    };
    let filter = DiscreteAxis::from_model(&profile.axes.x.model, ts);
    let uu = u.clone();
    report(
        "foh_filter_push",
        Box::new(move || {
            let mut f = filter.filter_at_rest(0.0);
            uu.iter().map(|&x| f.push(x)).sum()
        }),
    );
    let mut linear = profile.axes.x.clone();
    linear.effects.clear();
    for (name, axis) in [
        ("no_effects", linear),
        ("paper_effects", profile.axes.x.clone()),
    ] {
        let sim = VirtualAxis::new(&axis, ts, SimOptions::default()).unwrap();
        let uu = u.clone();
        report(
            &format!("virtual_axis_{name} ({DEFAULT_SUBSTEPS} substeps)"),
            Box::new(move || {
                let mut s = sim.clone();
                s.start(uu[0]).unwrap();
                uu[1..].iter().map(|&x| s.step(x)).sum()
            }),
        );
    }
}

criterion_group!(benches, bench_models);

fn main() {
    cpu_time_report();
    benches();
    Criterion::default().configure_from_args().final_summary();
}
