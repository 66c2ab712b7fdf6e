//! Acceptance and physics tests of the model module (the virtual printer against the lifted
//! model, against an independent plain RK4 integrator, and one sanity check per effect).

use nalgebra::DVector;

use super::reference::{self, jerk_limited_move, staircase};
use super::*;
use crate::profile::{Axes, AxisModel, Effect, MotionAxis, Profile};

const TS: f64 = 1e-3;

fn paper() -> Profile {
    Profile::paper_profile()
}

fn axis_with(model: AxisModel, effects: Vec<Effect>) -> MotionAxis {
    MotionAxis {
        model,
        limits: paper().axes.x.limits,
        effects,
    }
}

fn paper_model() -> AxisModel {
    paper().axes.x.model
}

/// The paper's axis with half its critical damping, so transients settle in ~0.1 s.
fn damped_model() -> AxisModel {
    AxisModel {
        damping_kg_s: 157.0,
        ..paper_model()
    }
}

fn paper_effects() -> Vec<Effect> {
    paper().axes.x.effects.clone()
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

fn sim(axis: &MotionAxis, substeps: usize, u: &[f64]) -> Vec<f64> {
    let opts = SimOptions {
        substeps,
        ..SimOptions::default()
    };
    VirtualAxis::new(axis, TS, opts)
        .unwrap()
        .simulate(u)
        .unwrap()
}

fn hold(u: &mut Vec<f64>, seconds: f64) {
    let last = *u.last().unwrap();
    u.extend(std::iter::repeat_n(last, (seconds / TS).round() as usize));
}

fn then_move(u: &mut Vec<f64>, d_mm: f64, v: f64, a: f64, j: f64) {
    let at = *u.last().unwrap();
    u.extend(
        jerk_limited_move(d_mm, v, a, j, TS)
            .iter()
            .skip(1)
            .map(|x| at + x),
    );
}

#[test]
fn staircase_reference_is_jerk_limited() {
    let u = staircase(TS, 0.3);
    let vel: Vec<f64> = u.windows(2).map(|w| (w[1] - w[0]) / TS).collect();
    let acc: Vec<f64> = vel.windows(2).map(|w| (w[1] - w[0]) / TS).collect();
    let jerk: Vec<f64> = acc.windows(2).map(|w| (w[1] - w[0]) / TS).collect();
    assert!(vel.iter().all(|v| v.abs() <= 80.0 * 1.01));
    assert!(acc.iter().all(|a| a.abs() <= 8000.0 * 1.01));
    assert!(jerk.iter().all(|j| j.abs() <= 1e6 * 1.01), "jerk too high");
    assert_eq!(u[0], 0.0);
    assert_eq!(*u.last().unwrap(), 0.0);
    assert!((u.iter().cloned().fold(0.0, f64::max) - 30.0).abs() < 1e-12);
}

/// Key acceptance criterion: with every effect off the virtual printer and the lifted
/// model agree to 1e-9 mm on the paper's staircase.
#[test]
fn no_effects_printer_equals_lifted_model() {
    let u = staircase(TS, 0.3);
    let n = u.len();
    let d = DiscreteAxis::from_model(&paper_model(), TS);
    let lifted = d.lifted(n) * DVector::from_column_slice(&u);
    let filtered = d.filter_from_rest(u[0], &u);
    assert!(max_abs_diff(lifted.as_slice(), &filtered) < 1e-11);
    let linear = axis_with(paper_model(), vec![]);
    for substeps in [1, 2, 7] {
        let y = sim(&linear, substeps, &u);
        let err = max_abs_diff(&y, lifted.as_slice());
        eprintln!(
            "no effects, {substeps} substeps: printer vs lifted {err:.2e} mm over {n} samples"
        );
        assert!(
            err <= 1e-9,
            "printer vs lifted model {err:e} mm with {substeps} substeps"
        );
    }
}

#[test]
fn paper_effects_converge_in_substeps() {
    let u = staircase(TS, 0.3);
    let axis = axis_with(paper_model(), paper_effects());
    let runs: Vec<Vec<f64>> = [1, 2, 4, 8, 3, 6]
        .iter()
        .map(|&n| sim(&axis, n, &u))
        .collect();
    let d12 = max_abs_diff(&runs[0], &runs[1]);
    let d24 = max_abs_diff(&runs[1], &runs[2]);
    let d48 = max_abs_diff(&runs[2], &runs[3]);
    let d36 = max_abs_diff(&runs[4], &runs[5]);
    eprintln!(
        "paper effects, substeps 1 vs 2: {d12:.2e} mm, 2 vs 4: {d24:.2e} mm, 3 vs 6: {d36:.2e} mm, 4 vs 8: {d48:.2e} mm"
    );
    let default = sim(&axis, DEFAULT_SUBSTEPS, &u);
    let doubled = sim(&axis, 2 * DEFAULT_SUBSTEPS, &u);
    assert!(max_abs_diff(&default, &doubled) <= 1e-9);
    // Fourth order: halving the step cuts the difference by about 16.
    assert!(d24 < d12 / 8.0 || d24 < 1e-12, "{d12:e} then {d24:e}");
    // The nonlinearity itself is far above these figures.
    let linear = sim(&axis_with(paper_model(), vec![]), 1, &u);
    let effect = max_abs_diff(&default, &linear);
    eprintln!("paper effects change the response by up to {effect:.3e} mm");
    assert!(effect > 1e-3);
}

#[test]
fn paper_effects_match_plain_rk4() {
    let u = staircase(TS, 0.3);
    let axis = axis_with(paper_model(), paper_effects());
    let y = sim(&axis, DEFAULT_SUBSTEPS, &u);
    let idle = axis_with(paper_model(), vec![]);
    let cmd: Vec<[f64; 2]> = u.iter().map(|&x| [x, 0.0]).collect();
    let r = reference::simulate(
        [&axis, &idle],
        TS,
        &cmd,
        100,
        DEFAULT_FRICTION_VELOCITY_MM_S,
    );
    let rx: Vec<f64> = r.iter().map(|p| p[0]).collect();
    let err = max_abs_diff(&y, &rx);
    eprintln!("paper effects: ETDRK4 ({DEFAULT_SUBSTEPS} substeps) vs plain RK4 (100 substeps) {err:.2e} mm");
    assert!(err <= 1e-7, "{err:e} mm");
}

fn kitchen_sink_axes() -> Axes {
    let mut axes = paper().axes;
    axes.x.effects = vec![
        Effect::CoulombFriction { force: 300.0 },
        Effect::QuadraticDrag { coefficient: 0.1 },
        Effect::CableStiffness { coefficient: 1.0 },
        Effect::Backlash { width: 0.05 },
        Effect::SecondMode {
            frequency_hz: 60.0,
            damping_ratio: 0.03,
            mass_ratio: 0.05,
        },
        Effect::StiffnessVariation { slope: 0.002 },
        Effect::TimeDelay { seconds: 0.0025 },
        Effect::AxisCoupling {
            source_axis: 1,
            coefficient: 0.05,
        },
    ];
    axes.y.effects = vec![
        Effect::QuadraticDrag { coefficient: 0.05 },
        Effect::Backlash { width: 0.02 },
        Effect::SecondMode {
            frequency_hz: 45.0,
            damping_ratio: 0.02,
            mass_ratio: 0.08,
        },
        Effect::TimeDelay { seconds: 0.0013 },
        Effect::AxisCoupling {
            source_axis: 0,
            coefficient: -0.03,
        },
    ];
    axes
}

fn two_axis_command() -> Vec<[f64; 2]> {
    let mut x = vec![2.0];
    hold(&mut x, 0.05);
    then_move(&mut x, 8.0, 80.0, 8000.0, 1e6);
    hold(&mut x, 0.1);
    then_move(&mut x, -5.0, 60.0, 8000.0, 1e6);
    hold(&mut x, 0.25);
    let mut y = vec![-1.0];
    hold(&mut y, 0.12);
    then_move(&mut y, 6.0, 80.0, 8000.0, 1e6);
    then_move(&mut y, -6.0, 80.0, 8000.0, 1e6);
    y.resize(x.len(), *y.last().unwrap());
    x.resize(y.len(), *x.last().unwrap());
    x.iter().zip(&y).map(|(&a, &b)| [a, b]).collect()
}

#[test]
fn every_effect_two_axes_match_plain_rk4() {
    let axes = kitchen_sink_axes();
    let u = two_axis_command();
    let opts = SimOptions::default();
    let mut printer = VirtualPrinter::new(&axes, TS, opts).unwrap();
    assert!(printer.is_coupled());
    let y = printer.simulate(&u).unwrap();
    let r = reference::simulate(
        [&axes.x, &axes.y],
        TS,
        &u,
        1000,
        opts.friction_velocity_mm_s,
    );
    for a in 0..2 {
        let ya: Vec<f64> = y.iter().map(|p| p[a]).collect();
        let ra: Vec<f64> = r.iter().map(|p| p[a]).collect();
        let err = max_abs_diff(&ya, &ra);
        eprintln!("all effects, axis {a}: ETDRK4 vs plain RK4 (1000 substeps) {err:.2e} mm");
        assert!(err <= 1e-7, "axis {a}: {err:e} mm");
    }
}

#[test]
fn uncoupled_printer_runs_axes_independently() {
    let mut axes = paper().axes;
    axes.y.effects.push(Effect::TimeDelay { seconds: 0.004 });
    let u = two_axis_command();
    let mut printer = VirtualPrinter::new(&axes, TS, SimOptions::default()).unwrap();
    assert!(!printer.is_coupled());
    let y = printer.simulate(&u).unwrap();
    for a in 0..2 {
        let ua: Vec<f64> = u.iter().map(|p| p[a]).collect();
        let mut single = VirtualAxis::from_axes(&axes, a, TS, SimOptions::default()).unwrap();
        let ys = single.simulate(&ua).unwrap();
        assert!(y.iter().zip(&ys).all(|(p, s)| p[a] == *s));
    }
}

#[test]
fn coulomb_friction_lags_by_force_over_stiffness_at_constant_velocity() {
    // m ÿ + c(ẏ − u̇) + k(y − u) + F sgn(ẏ) = 0 with u̇ = V, ẏ = V: the damper carries no
    // force, so y = u − F/k (the regularised level F·tanh(V/v_s)).
    let force = 500.0;
    let axis = axis_with(damped_model(), vec![Effect::CoulombFriction { force }]);
    let v = 20.0;
    let mut u = vec![0.0];
    then_move(&mut u, 100.0, v, 2000.0, 1e5);
    let y = sim(&axis, DEFAULT_SUBSTEPS, &u);
    let k = damped_model().stiffness_kg_s2;
    let expected = -force * (v / DEFAULT_FRICTION_VELOCITY_MM_S).tanh() / k;
    for t in [1.5, 2.5, 4.0] {
        let i = (t / TS) as usize;
        let lag = y[i] - u[i];
        assert!(
            (lag - expected).abs() < 1e-3 * expected.abs(),
            "t={t}: lag {lag} mm, expected {expected} mm"
        );
    }
    // Without friction the lag vanishes at constant velocity.
    let y0 = sim(&axis_with(damped_model(), vec![]), 1, &u);
    assert!((y0[2500] - u[2500]).abs() < 1e-9);
}

#[test]
fn backlash_loses_its_width_on_reversal() {
    let width = 0.2;
    let axis = axis_with(paper_model(), vec![Effect::Backlash { width }]);
    let mut u = vec![0.0];
    hold(&mut u, 0.05);
    then_move(&mut u, 5.0, 80.0, 8000.0, 1e6);
    hold(&mut u, 1.5);
    let i_fwd = u.len() - 1;
    then_move(&mut u, -5.0, 80.0, 8000.0, 1e6);
    hold(&mut u, 1.5);
    let y = sim(&axis, DEFAULT_SUBSTEPS, &u);
    // The gap starts centred: half the play is lost on the first move, the whole play on
    // the reversal.
    assert!(
        (y[i_fwd] - (5.0 - width / 2.0)).abs() < 1e-4,
        "{}",
        y[i_fwd]
    );
    let y_back = *y.last().unwrap();
    assert!((y_back - width / 2.0).abs() < 1e-4, "{y_back}");
    let lost = 5.0 - (y[i_fwd] - y_back);
    assert!((lost - width).abs() < 2e-4, "lost motion {lost} mm");
    // Before the command crosses the half gap nothing moves.
    let first = u.iter().position(|&x| x > width / 2.0).unwrap();
    assert!(y[..first].iter().all(|&p| p.abs() < 1e-12));
}

#[test]
fn time_delay_shifts_the_output() {
    let u = staircase(TS, 0.2);
    let base = axis_with(paper_model(), paper_effects());
    let y = sim(&base, DEFAULT_SUBSTEPS, &u);
    // Whole samples: an exact shift.
    let mut delayed = base.clone();
    delayed.effects.push(Effect::TimeDelay { seconds: 0.003 });
    let yd = sim(&delayed, DEFAULT_SUBSTEPS, &u);
    assert!(yd[..3].iter().all(|&p| p == y[0]));
    assert!(max_abs_diff(&yd[3..], &y[..u.len() - 3]) < 1e-12);
    // A fractional delay of 2.5 ms equals the undelayed axis at Ts/2 shifted by 5 samples
    // (the FOH command upsampled by linear interpolation is the same continuous command).
    let mut fine_u = Vec::with_capacity(2 * u.len());
    for w in u.windows(2) {
        fine_u.push(w[0]);
        fine_u.push(0.5 * (w[0] + w[1]));
    }
    fine_u.push(*u.last().unwrap());
    for (effects, tol) in [(paper_effects(), 1e-9), (vec![], 1e-11)] {
        let mut a = axis_with(paper_model(), effects.clone());
        let fine = VirtualAxis::new(&a, TS / 2.0, SimOptions::default())
            .unwrap()
            .simulate(&fine_u)
            .unwrap();
        a.effects.push(Effect::TimeDelay { seconds: 0.0025 });
        let coarse = sim(&a, DEFAULT_SUBSTEPS, &u);
        let err = (3..u.len())
            .map(|k| (coarse[k] - fine[2 * k - 5]).abs())
            .fold(0.0, f64::max);
        eprintln!(
            "fractional delay vs shifted fine run ({} effects): {err:.2e} mm",
            effects.len()
        );
        assert!(err < tol, "{err:e}");
    }
}

#[test]
fn second_mode_rings_at_its_frequency() {
    let (f2, zeta2, mu) = (60.0, 0.005, 0.05);
    let axis = axis_with(
        paper_model(),
        vec![Effect::SecondMode {
            frequency_hz: f2,
            damping_ratio: zeta2,
            mass_ratio: mu,
        }],
    );
    let mut u = vec![0.0];
    then_move(&mut u, 1.0, 80.0, 8000.0, 1e6);
    hold(&mut u, 2.0);
    let mut sim = VirtualAxis::new(&axis, TS, SimOptions::default()).unwrap();
    sim.start(0.0).unwrap();
    let mut q = Vec::new();
    for &x in &u[1..] {
        let tool = sim.step(x);
        q.push(tool - sim.carriage().0);
    }
    // Zero crossings of the mode displacement between 1 s and 2 s (the 25 Hz main mode has
    // decayed by e^{-7.85} by then).
    let (a, b) = (1000, 2000);
    let crossings: Vec<f64> = (a..b)
        .filter(|&i| q[i] == 0.0 || (q[i] > 0.0) != (q[i + 1] > 0.0))
        .map(|i| i as f64 + q[i] / (q[i] - q[i + 1]))
        .collect();
    let periods = (crossings.len() - 1) as f64 / 2.0;
    let freq = periods / ((crossings[crossings.len() - 1] - crossings[0]) * TS);
    // Undamped two-mass frequencies: masses m, μm; spring k to the (still) command, k2
    // between them; absolute coordinates.
    let m = 1.0;
    let k = 24674.0;
    let m2 = mu * m;
    let k2 = m2 * (2.0 * std::f64::consts::PI * f2).powi(2);
    let (a11, a12, a21, a22) = ((k + k2) / m, -k2 / m, -k2 / m2, k2 / m2);
    let tr = a11 + a22;
    let det = a11 * a22 - a12 * a21;
    let w_hi = (0.5 * (tr + (tr * tr - 4.0 * det).sqrt())).sqrt();
    let expected = w_hi / (2.0 * std::f64::consts::PI);
    eprintln!("second mode: rings at {freq:.3} Hz, two-mass model {expected:.3} Hz, tuned {f2} Hz");
    assert!(
        (freq - expected).abs() < 2e-3 * expected,
        "{freq} Hz vs {expected} Hz"
    );
    // It decays.
    let amp = |r: std::ops::Range<usize>| q[r].iter().fold(0.0_f64, |m, v| m.max(v.abs()));
    assert!(amp(1900..2000) < amp(1000..1100));
    assert!(amp(1000..1100) > 1e-6);
}

#[test]
fn coupling_moves_the_uncommanded_axis_in_proportion() {
    let run = |coef: f64| -> (Vec<f64>, Vec<f64>) {
        let mut axes = paper().axes;
        axes.x.effects.clear();
        axes.y.effects = vec![Effect::AxisCoupling {
            source_axis: 0,
            coefficient: coef,
        }];
        let u: Vec<[f64; 2]> = staircase(TS, 0.2).iter().map(|&x| [x, 0.0]).collect();
        let y = VirtualPrinter::new(&axes, TS, SimOptions::default())
            .unwrap()
            .simulate(&u)
            .unwrap();
        (
            y.iter().map(|p| p[0]).collect(),
            y.iter().map(|p| p[1]).collect(),
        )
    };
    let (x1, y1) = run(0.02);
    let (x2, y2) = run(0.04);
    let peak = y1.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
    eprintln!("coupling 0.02: peak y motion {peak:.3e} mm");
    assert!(peak > 1e-3);
    // The source axis does not feel a one-way coupling; the target is linear in it.
    assert!(max_abs_diff(&x1, &x2) < 1e-12);
    let scaled: Vec<f64> = y1.iter().map(|v| 2.0 * v).collect();
    assert!(max_abs_diff(&scaled, &y2) < 1e-12 * peak.max(1.0) * 10.0);
    // F = a·m·ẍ on the left-hand side: when x accelerates forward, y is pushed backward.
    let first = y1.iter().find(|v| v.abs() > 1e-6).unwrap();
    assert!(*first < 0.0);
}

#[test]
fn stiffness_variation_changes_the_friction_offset_with_position() {
    // With friction F at constant velocity the spring carries F: y − u = −F/(k·(1 + s·y)).
    let force = 500.0;
    let slope = 0.01;
    let axis = axis_with(
        damped_model(),
        vec![
            Effect::CoulombFriction { force },
            Effect::StiffnessVariation { slope },
        ],
    );
    let mut u = vec![0.0];
    then_move(&mut u, 60.0, 20.0, 2000.0, 1e5);
    let y = sim(&axis, DEFAULT_SUBSTEPS, &u);
    let k = damped_model().stiffness_kg_s2;
    let level = force * (20.0 / DEFAULT_FRICTION_VELOCITY_MM_S).tanh();
    let mut lags = Vec::new();
    for target in [10.0, 50.0] {
        let i = u.iter().position(|&x| x >= target).unwrap();
        let lag = y[i] - u[i];
        let expected = -level / (k * (1.0 + slope * y[i]));
        assert!(
            (lag - expected).abs() < 2e-3 * expected.abs(),
            "at {target} mm: {lag} vs {expected}"
        );
        lags.push(lag);
    }
    // The offset shrinks as the belt stiffens: ratio (1 + 0.5)/(1 + 0.1).
    assert!(lags[0] / lags[1] > 1.3, "{lags:?}");
}

#[test]
fn equilibrium_start_with_cable_stiffness_stays_at_rest() {
    let mut effects = paper_effects();
    effects.push(Effect::StiffnessVariation { slope: 0.003 });
    effects.push(Effect::Backlash { width: 0.1 });
    effects.push(Effect::TimeDelay { seconds: 0.0017 });
    effects.push(Effect::CoulombFriction { force: 100.0 });
    effects.push(Effect::SecondMode {
        frequency_hz: 80.0,
        damping_ratio: 0.02,
        mass_ratio: 0.05,
    });
    let axis = axis_with(paper_model(), effects);
    let u = vec![20.0; 2000];
    let y = sim(&axis, DEFAULT_SUBSTEPS, &u);
    // k(1 + s y)(y − u) + y² = 0, solved here by fixed-point iteration.
    let mut eq = 20.0;
    for _ in 0..100 {
        eq = 20.0 - eq * eq / (24674.0 * (1.0 + 0.003 * eq));
    }
    assert!((y[0] - eq).abs() < 1e-12, "{} vs {eq}", y[0]);
    let drift = y.iter().map(|v| (v - y[0]).abs()).fold(0.0, f64::max);
    assert!(drift < 1e-12, "drift {drift:e} mm at rest");
}

#[test]
fn moving_to_a_point_settles_at_its_static_equilibrium() {
    let axis = axis_with(paper_model(), paper_effects());
    let mut u = vec![0.0];
    then_move(&mut u, 25.0, 80.0, 8000.0, 1e6);
    hold(&mut u, 2.5);
    let y = sim(&axis, DEFAULT_SUBSTEPS, &u);
    let mut at_rest = VirtualAxis::new(&axis, TS, SimOptions::default()).unwrap();
    let eq = at_rest.start(25.0).unwrap();
    assert!(
        (y.last().unwrap() - eq).abs() < 1e-6,
        "{} vs {eq}",
        y.last().unwrap()
    );
    assert!(
        (25.0 - eq) > 0.02,
        "cable stiffness pulls back by ~625/k mm"
    );
}

#[test]
fn accelerations_follow_the_contract_convention() {
    // Linear axis: ÿ(t_k) = (k(u_k − y_k) − c ẏ_k + c (u_{k+1} − u_{k−1})/(2Ts))/m.
    let model = paper_model();
    let (m, c, k) = (model.mass_kg, model.damping_kg_s, model.stiffness_kg_s2);
    let u = staircase(TS, 0.1);
    let axis = axis_with(model, vec![]);
    let trace = VirtualAxis::new(&axis, TS, SimOptions::default())
        .unwrap()
        .simulate_trace(&u)
        .unwrap();
    let d = DiscreteAxis::from_model(&model, TS);
    let mut f = d.filter_at_rest(u[0]);
    let n = u.len();
    let mut worst = 0.0_f64;
    for i in 0..n {
        f.push(u[i]);
        let s = f.state();
        let before = if i == 0 { u[0] } else { u[i - 1] };
        let after = if i + 1 < n { u[i + 1] } else { u[i] };
        let udot = (after - before) / (2.0 * TS);
        let acc = (k * (u[i] - s.y_mm) - c * s.v_mm_s + c * udot) / m;
        worst = worst.max((trace.acceleration_mm_s2[i] - acc).abs());
    }
    assert!(worst < 1e-6, "{worst:e} mm/s²");
    assert_eq!(trace.position_mm.len(), n);
    assert_eq!(trace.acceleration_mm_s2.len(), n);
}

#[test]
fn tool_acceleration_with_a_second_mode_is_the_second_derivative() {
    let axis = axis_with(
        paper_model(),
        vec![Effect::SecondMode {
            frequency_hz: 70.0,
            damping_ratio: 0.05,
            mass_ratio: 0.1,
        }],
    );
    let u = staircase(0.25e-3, 0.05);
    let ts = 0.25e-3;
    let trace = VirtualAxis::new(&axis, ts, SimOptions::default())
        .unwrap()
        .simulate_trace(&u)
        .unwrap();
    let y = &trace.position_mm;
    let peak = trace
        .acceleration_mm_s2
        .iter()
        .fold(0.0_f64, |m, v| m.max(v.abs()));
    let mut worst = 0.0_f64;
    for i in 1..y.len() - 1 {
        let dd = (y[i + 1] - 2.0 * y[i] + y[i - 1]) / (ts * ts);
        worst = worst.max((dd - trace.acceleration_mm_s2[i]).abs());
    }
    assert!(worst < 1e-2 * peak, "{worst} vs peak {peak}");
}

#[test]
fn snapshots_replay_identically() {
    let axis = axis_with(paper_model(), paper_effects());
    let mut a = VirtualAxis::new(&axis, TS, SimOptions::default()).unwrap();
    let u = staircase(TS, 0.05);
    a.run_batch(&u[..400]);
    let snapshot = a.clone();
    let first = a.run_batch(&u[400..]);
    let mut b = snapshot;
    assert_eq!(first, b.run_batch(&u[400..]));
}

#[test]
fn invalid_setups_are_errors() {
    let mut axes = paper().axes;
    axes.y.effects.push(Effect::AxisCoupling {
        source_axis: 0,
        coefficient: 0.1,
    });
    let err = VirtualAxis::new(&axes.y, TS, SimOptions::default()).unwrap_err();
    assert!(matches!(err, ModelError::NeedsTwoAxes { .. }), "{err}");
    assert!(VirtualAxis::from_axes(&axes, 1, TS, SimOptions::default()).is_err());
    assert!(VirtualAxis::from_axes(&axes, 0, TS, SimOptions::default()).is_ok());
    // a_xy·a_yx = 1: the accelerations are undetermined.
    axes.y.effects = vec![Effect::AxisCoupling {
        source_axis: 0,
        coefficient: 2.0,
    }];
    axes.x.effects = vec![Effect::AxisCoupling {
        source_axis: 1,
        coefficient: 0.5,
    }];
    let err = VirtualPrinter::new(&axes, TS, SimOptions::default()).unwrap_err();
    assert!(matches!(err, ModelError::SingularCoupling { .. }), "{err}");
    let mode = Effect::SecondMode {
        frequency_hz: 50.0,
        damping_ratio: 0.1,
        mass_ratio: 0.1,
    };
    let three = axis_with(paper_model(), vec![mode; 3]);
    let err = VirtualAxis::new(&three, TS, SimOptions::default()).unwrap_err();
    assert_eq!(
        err.to_string(),
        "axis: second_mode: 3 modes given, at most 2 are simulated per axis"
    );
    let pushing = axis_with(
        paper_model(),
        vec![Effect::CableStiffness { coefficient: -10.0 }],
    );
    let mut a = VirtualAxis::new(&pushing, TS, SimOptions::default()).unwrap();
    assert!(a.start(100.0).is_ok());
    assert!(matches!(
        a.start(1000.0),
        Err(ModelError::NoEquilibrium { .. })
    ));
    let bad = SimOptions {
        substeps: 0,
        ..SimOptions::default()
    };
    assert!(VirtualAxis::new(&pushing, TS, bad).is_err());
    assert!(VirtualAxis::new(&pushing, 0.0, SimOptions::default()).is_err());
}

fn modes_first() -> Effect {
    Effect::SecondMode {
        frequency_hz: 50.0,
        damping_ratio: 0.02,
        mass_ratio: 0.05,
    }
}

#[test]
fn two_modes_per_axis_are_simulated() {
    let modes = vec![
        Effect::SecondMode {
            frequency_hz: 50.0,
            damping_ratio: 0.02,
            mass_ratio: 0.05,
        },
        Effect::SecondMode {
            frequency_hz: 120.0,
            damping_ratio: 0.02,
            mass_ratio: 0.02,
        },
    ];
    let axis = axis_with(paper_model(), modes);
    let u = staircase(TS, 0.2);
    // Linear effects only: exact for any substep count.
    let a = sim(&axis, 1, &u);
    let b = sim(&axis, 3, &u);
    assert!(max_abs_diff(&a, &b) < 1e-10);
    let one = sim(&axis_with(paper_model(), vec![modes_first()]), 1, &u);
    assert!(max_abs_diff(&a, &one) > 1e-4, "the second mode matters");
}

mod properties {
    use super::*;
    use proptest::prelude::*;

    fn effects() -> impl Strategy<Value = Vec<Effect>> {
        (
            (0.0..800.0f64, 0.0..0.3f64, 0.0..3.0f64, 0.0..0.4f64),
            (20.0..300.0f64, 0.005..0.5f64, 0.01..0.3f64),
            (-0.01..0.01f64, 0.0..0.02f64, -0.3..0.3f64),
        )
            .prop_map(
                |((fr, drag, cable, gap), (f2, z2, mu), (slope, delay, coup))| {
                    vec![
                        Effect::CoulombFriction { force: fr },
                        Effect::QuadraticDrag { coefficient: drag },
                        Effect::CableStiffness { coefficient: cable },
                        Effect::Backlash { width: gap },
                        Effect::SecondMode {
                            frequency_hz: f2,
                            damping_ratio: z2,
                            mass_ratio: mu,
                        },
                        Effect::StiffnessVariation { slope },
                        Effect::TimeDelay { seconds: delay },
                        Effect::AxisCoupling {
                            source_axis: 1,
                            coefficient: coup,
                        },
                    ]
                },
            )
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 12, ..ProptestConfig::default() })]
        #[test]
        fn random_valid_effects_give_finite_bounded_motion(
            ex in effects(),
            mut ey in effects(),
            targets in proptest::collection::vec(-40.0..40.0f64, 3),
        ) {
            if let Some(Effect::AxisCoupling { source_axis, .. }) = ey.last_mut() {
                *source_axis = 0;
            }
            let mut axes = paper().axes;
            axes.x.effects = ex;
            axes.y.effects = ey;
            let mut ux = vec![0.0];
            for &t in &targets {
                let at = *ux.last().unwrap();
                then_move(&mut ux, t - at, 80.0, 8000.0, 1e6);
                hold(&mut ux, 0.05);
            }
            let u: Vec<[f64; 2]> = ux.iter().map(|&x| [x, -0.5 * x]).collect();
            let mut printer = match VirtualPrinter::new(&axes, TS, SimOptions::default()) {
                Ok(p) => p,
                Err(ModelError::UnstableCoupling { .. }) => return Ok(()),
                Err(e) => return Err(TestCaseError::fail(e.to_string())),
            };
            let trace = printer.simulate_trace(&u).unwrap();
            for (p, a) in trace.position_mm.iter().zip(&trace.acceleration_mm_s2) {
                prop_assert!(p.iter().all(|v| v.is_finite() && v.abs() < 100.0), "{p:?}");
                prop_assert!(a.iter().all(|v| v.is_finite()), "{a:?}");
            }
        }
    }
}

#[test]
fn simulators_can_move_between_threads() {
    fn send_sync<T: Send + Sync>() {}
    send_sync::<AxisFilter>();
    send_sync::<VirtualAxis>();
    send_sync::<VirtualPrinter>();
    let [x, y] = VirtualPrinter::from_profile(&paper(), SimOptions::default())
        .unwrap()
        .into_axes()
        .expect("the paper's axes are independent");
    let u = staircase(TS, 0.05);
    let (a, b) = std::thread::scope(|s| {
        let ha = s.spawn(|| x.clone().simulate(&u).unwrap());
        let hb = s.spawn(|| y.clone().simulate(&u).unwrap());
        (ha.join().unwrap(), hb.join().unwrap())
    });
    assert_eq!(a, b);
}
