use hfbf_gcode::control::fbs::{full_preview, FbfConfig};
use hfbf_gcode::control::hybrid::HybridConfig;
use hfbf_gcode::control::paper::{reference, CaseOptions, PaperCase};
use hfbf_gcode::control::track::{error_um, run_axis, Controller};
use hfbf_gcode::model::{DiscreteAxis, SimOptions};
use hfbf_gcode::profile::Profile;

fn main() {
    let p = Profile::paper_profile();
    let mut linear = p.axes.x.clone();
    linear.effects.clear();
    for case in [PaperCase::Staircase, PaperCase::Spiral] {
        let r = reference(
            case,
            CaseOptions {
                lead_s: 0.0,
                ..CaseOptions::default()
            },
        );
        for kappa in [10usize, 5] {
            let cfg = FbfConfig {
                knot_spacing: kappa,
                ..FbfConfig::default()
            };
            let t = std::time::Instant::now();
            let u_full = full_preview(&p.axes.x.model, 0.001, cfg, &r);
            let dt = t.elapsed();
            let y_full = DiscreteAxis::from_model(&p.axes.x.model, 0.001)
                .filter_from_rest(u_full[0], &u_full);
            let (rf, mf) = error_um(&r, &y_full);
            let lp = run_axis(
                &r,
                &p.axes.x.model,
                &linear,
                0.001,
                Controller::Fbs(cfg),
                SimOptions::default(),
            )
            .unwrap();
            let (rl, ml) = error_um(&r, &lp.output);
            let hy = run_axis(
                &r,
                &p.axes.x.model,
                &linear,
                0.001,
                Controller::Hybrid(cfg, HybridConfig::paper()),
                SimOptions::default(),
            )
            .unwrap();
            let (rh, mh) = error_um(&r, &hy.output);
            let hi = run_axis(
                &r,
                &p.axes.x.model,
                &linear,
                0.001,
                Controller::Hybrid(FbfConfig { batch: 20, ..cfg }, HybridConfig::improved()),
                SimOptions::default(),
            )
            .unwrap();
            let (ri, mi) = error_um(&r, &hi.output);
            println!("{} kappa {kappa}: full LS rms {rf:.4} max {mf:.3} ({dt:?}) | LPFBS rms {rl:.4} max {ml:.3} | hybrid {rh:.4} max {mh:.3} | improved {ri:.4} max {mi:.3}", case.name());
        }
    }
}
