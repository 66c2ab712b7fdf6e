//! Controller speed per batch (`cargo bench --bench control`): standard FBF (LPFBS) and
//! hybrid FBF, solve plus model update, on the paper's axis at Ts = 1 ms. Real-time factor
//! = batch duration / time per batch (a 100-sample batch is 100 ms of motion).

use std::hint::black_box;
use std::sync::Arc;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use hfbf_gcode::control::fbs::{FbfBasis, FbfConfig, StandardFbf};
use hfbf_gcode::control::hybrid::{HybridConfig, HybridFbf};
use hfbf_gcode::control::paper::{reference, CaseOptions, PaperCase};
use hfbf_gcode::model::{SimOptions, VirtualAxis};
use hfbf_gcode::profile::Profile;

/// Windows of the spiral reference, one per batch (cycled by the benchmark loop).
fn windows(cfg: FbfConfig) -> Vec<Vec<f64>> {
    let r = reference(PaperCase::Spiral, CaseOptions::default());
    let last = *r.last().unwrap();
    (0..r.len() / cfg.batch)
        .map(|j| {
            (0..cfg.window)
                .map(|k| r.get(j * cfg.batch + k).copied().unwrap_or(last))
                .collect()
        })
        .collect()
}

fn benches(c: &mut Criterion) {
    let p = Profile::paper_profile();
    let ts = p.sample_time_s;
    let mut g = c.benchmark_group("per_batch");
    for (name, cfg, hybrid) in [
        ("standard_fbf_np100", FbfConfig::default(), None),
        (
            "hybrid_paper_np100",
            FbfConfig::default(),
            Some(HybridConfig::paper()),
        ),
        (
            "hybrid_improved_np20",
            HybridConfig::improved_fbf(),
            Some(HybridConfig::improved()),
        ),
    ] {
        let basis = Arc::new(FbfBasis::new(&p.axes.x.model, ts, cfg));
        let ws = windows(cfg);
        g.throughput(Throughput::Elements(cfg.batch as u64));
        match hybrid {
            None => {
                g.bench_function(name, |b| {
                    let mut ctl = StandardFbf::new(basis.clone());
                    let mut out = Vec::new();
                    let mut j = 0;
                    b.iter(|| {
                        ctl.next_batch(black_box(&ws[j % ws.len()]), &mut out);
                        j += 1;
                        black_box(&out);
                    })
                });
            }
            Some(hc) => {
                // Measured positions come from the virtual printer, simulated outside the
                // timed loop (its own speed is benches/model.rs).
                g.bench_function(name, |b| {
                    b.iter_custom(|iters| {
                        let mut ctl = HybridFbf::new(basis.clone(), hc);
                        let mut plant =
                            VirtualAxis::new(&p.axes.x, ts, SimOptions::default()).unwrap();
                        let mut out = Vec::new();
                        let mut y = Vec::new();
                        let mut timed = std::time::Duration::ZERO;
                        for j in 0..iters as usize {
                            let t = std::time::Instant::now();
                            ctl.next_batch(black_box(&ws[j % ws.len()]), &mut out);
                            timed += t.elapsed();
                            y.clear();
                            if j == 0 {
                                y.push(plant.start(out[0]).unwrap());
                                plant.run_batch_into(&out[1..], &mut y);
                            } else {
                                plant.run_batch_into(&out, &mut y);
                            }
                            let t = std::time::Instant::now();
                            ctl.observe(black_box(&y));
                            timed += t.elapsed();
                            if (j + 1) % ws.len() == 0 {
                                // Start over on the reference (and the plant) after a full pass.
                                ctl = HybridFbf::new(basis.clone(), hc);
                                plant =
                                    VirtualAxis::new(&p.axes.x, ts, SimOptions::default()).unwrap();
                            }
                        }
                        timed
                    })
                });
            }
        }
    }
    g.finish();
}

criterion_group!(control, benches);
criterion_main!(control);
