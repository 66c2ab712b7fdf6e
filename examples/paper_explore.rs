//! Exploration of the paper case: `cargo run --release --example paper_explore`, with the
//! choices as environment variables (see the code). Prints RMS errors and the per-batch
//! comparison with standard FBF.
use hfbf_gcode::control::fbs::FbfConfig;
use hfbf_gcode::control::hybrid::{Features, Gate, HybridConfig};
use hfbf_gcode::control::paper::{reference, CaseOptions, PaperCase};
use hfbf_gcode::control::track::{error_um, run_axis, Controller};
use hfbf_gcode::model::SimOptions;
use hfbf_gcode::profile::Profile;

fn env(name: &str, default: f64) -> f64 {
    std::env::var(name)
        .ok()
        .map(|s| s.parse().unwrap())
        .unwrap_or(default)
}

fn main() {
    let improved = env("IMPROVED", 0.0) > 0.0;
    let base = if improved {
        HybridConfig::improved()
    } else {
        HybridConfig::paper()
    };
    let base_fbf = if improved {
        HybridConfig::improved_fbf()
    } else {
        FbfConfig::default()
    };
    let dwell = env("DWELL", 0.5);
    let verbose = env("VERBOSE", 0.0) > 0.0;
    let p = Profile::paper_profile();
    for case in [PaperCase::Staircase, PaperCase::Spiral] {
        let r = reference(
            case,
            CaseOptions {
                dwell_s: dwell,
                lead_s: env("LEAD", 0.0),
                ts_s: 0.001,
            },
        );
        let fbf = FbfConfig {
            degree: env("DEGREE", base_fbf.degree as f64) as usize,
            batch: env("NP", base_fbf.batch as f64) as usize,
            window: env("NW", base_fbf.window as f64) as usize,
            ..base_fbf
        };
        let gate = env("GATE", -1.0);
        let hc = HybridConfig {
            lambda: env("LAMBDA", base.lambda),
            p: env("PLAGS", base.p as f64) as usize,
            q: env("QLAGS", base.q as f64) as usize,
            gate: if gate < 0.0 {
                base.gate
            } else if gate == 0.0 {
                Gate::Warmup(env("WARMUP", 5.0) as usize)
            } else {
                Gate::Trust {
                    ratio: gate,
                    samples: env("GATEN", 100.0) as usize,
                }
            },
            features: match env("FEATURES", -1.0) as i64 {
                0 => Features::Paper,
                1 => Features::Reference,
                2 => Features::FilteredReference,
                _ => base.features,
            },
            guarded: env("GUARDED", if base.guarded { 1.0 } else { 0.0 }) > 0.0,
            memory_s: env("MEMORY_S", base.memory_s),
            refresh_batches: env("REFRESH", base.refresh_batches as f64) as usize,
        };
        let std_run = run_axis(
            &r,
            &p.axes.x.model,
            &p.axes.x,
            0.001,
            Controller::Fbs(FbfConfig::default()),
            SimOptions::default(),
        )
        .unwrap();
        let hyb = run_axis(
            &r,
            &p.axes.x.model,
            &p.axes.x,
            0.001,
            Controller::Hybrid(fbf, hc),
            SimOptions::default(),
        )
        .unwrap();
        let (rs, _) = error_um(&r, &std_run.output);
        let (rh, mh) = error_um(&r, &hyb.output);
        let mut worse = 0;
        let mut worst = 0.0f64;
        for b in 0..r.len().div_ceil(100) {
            let (lo, hi) = (b * 100, ((b + 1) * 100).min(r.len()));
            let (s, _) = error_um(&r[lo..hi], &std_run.output[lo..hi]);
            let (h, _) = error_um(&r[lo..hi], &hyb.output[lo..hi]);
            if b >= 5 && h > s * 1.1 && h > s + 0.5 {
                worse += 1;
                worst = worst.max(h - s);
            }
            if verbose {
                println!("  batch {b:3}: std {s:6.2} hyb {h:6.2}");
            }
        }
        println!("{:10} std {rs:.2} hybrid {rh:.2} (max {mh:.1}) reduction {:.1}% | worse batches {worse} (worst +{worst:.2} um)", case.name(), 100.0 * (1.0 - rh / rs));
    }
}
