//! The paper's Section IV case study, reproduced and beaten (issue 3 acceptance):
//! standard FBF ≈ 20.3 / 16.8 µm RMS, hybrid ≈ 7.0 / 6.1 µm, reductions ≈ 65 %; the
//! improved hybrid ≥ 75 % on both cases with no batch worse than standard FBF's; and the
//! linear sanity case: without effects, standard FBF's error is the basis's own best fit.

use hfbf_gcode::control::fbs::{full_preview, FbfConfig};
use hfbf_gcode::control::hybrid::HybridConfig;
use hfbf_gcode::control::paper::{reference, staircase, CaseOptions, PaperCase};
use hfbf_gcode::control::track::{error_um, run_axis, AxisRun, Controller};
use hfbf_gcode::model::{DiscreteAxis, SimOptions};
use hfbf_gcode::profile::Profile;

const TS: f64 = 0.001;

fn run(case: PaperCase, controller: Controller) -> (Vec<f64>, AxisRun) {
    let p = Profile::paper_profile();
    let r = reference(case, CaseOptions::default());
    let run = run_axis(
        &r,
        &p.axes.x.model,
        &p.axes.x,
        TS,
        controller,
        SimOptions::default(),
    )
    .unwrap();
    (r, run)
}

/// Batches (of 100 samples, after the first five) where `b` is worse than `a` by more than
/// 10 % and 0.5 µm.
fn worse_batches(r: &[f64], a: &AxisRun, b: &AxisRun) -> Vec<(usize, f64, f64)> {
    (5..r.len().div_ceil(100))
        .filter_map(|k| {
            let (lo, hi) = (k * 100, ((k + 1) * 100).min(r.len()));
            let (ea, _) = error_um(&r[lo..hi], &a.output[lo..hi]);
            let (eb, _) = error_um(&r[lo..hi], &b.output[lo..hi]);
            (eb > 1.1 * ea && eb > ea + 0.5).then_some((k, ea, eb))
        })
        .collect()
}

fn check_case(
    case: PaperCase,
    paper_standard_um: f64,
    paper_hybrid_um: f64,
    paper_reduction_pct: f64,
) {
    let (r, standard) = run(case, Controller::Fbs(FbfConfig::default()));
    let (_, hybrid) = run(
        case,
        Controller::Hybrid(FbfConfig::default(), HybridConfig::paper()),
    );
    let (_, improved) = run(
        case,
        Controller::Hybrid(HybridConfig::improved_fbf(), HybridConfig::improved()),
    );
    let (s, _) = standard.error_um(&r);
    let (h, _) = hybrid.error_um(&r);
    let (i, _) = improved.error_um(&r);
    let reduction = 100.0 * (1.0 - h / s);
    let improved_reduction = 100.0 * (1.0 - i / s);
    let name = case.name();
    // Absolute figures within 10 % of the paper's (its rest times are not given).
    assert!(
        (s / paper_standard_um - 1.0).abs() < 0.10,
        "{name}: standard {s} µm"
    );
    assert!(
        (h / paper_hybrid_um - 1.0).abs() < 0.10,
        "{name}: hybrid {h} µm"
    );
    // The reduction within 4 percentage points.
    assert!(
        (reduction - paper_reduction_pct).abs() < 4.0,
        "{name}: reduction {reduction} %"
    );
    // Beaten: ≥ 75 %, and never worse than standard by more than 10 % and 0.5 µm.
    assert!(
        improved_reduction >= 75.0,
        "{name}: improved reduction {improved_reduction} %"
    );
    let worse = worse_batches(&r, &standard, &improved);
    assert!(
        worse.is_empty(),
        "{name}: batches worse than standard: {worse:?}"
    );
    // The paper's controller does have such batches on the staircase (the final rest).
    if case == PaperCase::Staircase {
        assert!(!worse_batches(&r, &standard, &hybrid).is_empty());
    }
}

#[test]
fn staircase_is_reproduced_and_beaten() {
    check_case(PaperCase::Staircase, 20.3, 7.0, 65.4);
}

#[test]
fn spiral_is_reproduced_and_beaten() {
    check_case(PaperCase::Spiral, 16.8, 6.1, 63.8);
}

#[test]
fn without_effects_standard_fbf_leaves_only_the_basis_approximation_error() {
    // A shortened staircase (0 → 10 → 20 mm) keeps the dense best-fit computation quick.
    let p = Profile::paper_profile();
    let mut linear = p.axes.x.clone();
    linear.effects.clear();
    let r = staircase(&[0.0, 10.0, 20.0], CaseOptions::default());
    for (kappa, bound_um) in [(10usize, 5.0), (5, 0.1)] {
        let cfg = FbfConfig {
            knot_spacing: kappa,
            ..FbfConfig::default()
        };
        let u = full_preview(&p.axes.x.model, TS, cfg, &r);
        let y = DiscreteAxis::from_model(&p.axes.x.model, TS).filter_from_rest(u[0], &u);
        let (best, _) = error_um(&r, &y);
        let lp = run_axis(
            &r,
            &p.axes.x.model,
            &linear,
            TS,
            Controller::Fbs(cfg),
            SimOptions::default(),
        )
        .unwrap();
        let (got, _) = lp.error_um(&r);
        assert!(got <= bound_um, "κ={kappa}: LPFBS {got} µm");
        assert!(
            got >= best * (1.0 - 1e-9),
            "κ={kappa}: cannot beat the best fit ({got} < {best})"
        );
        assert!(
            got <= best * 1.05,
            "κ={kappa}: LPFBS {got} µm vs best fit {best} µm"
        );
        for hybrid in [
            Controller::Hybrid(cfg, HybridConfig::paper()),
            Controller::Hybrid(FbfConfig { batch: 20, ..cfg }, HybridConfig::improved()),
        ] {
            let hy = run_axis(
                &r,
                &p.axes.x.model,
                &linear,
                TS,
                hybrid,
                SimOptions::default(),
            )
            .unwrap();
            let (h, _) = hy.error_um(&r);
            assert!(
                h <= got * 1.02 + 1e-3,
                "κ={kappa}: {} makes it worse: {h} vs {got}",
                hybrid.name()
            );
        }
    }
}
