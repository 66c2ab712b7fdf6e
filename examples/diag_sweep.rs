//! A sweep of `diagnose` over random concealed effects, paths, rates, noise levels and
//! offsets (docs/DIAGNOSE.md): `cargo run --release --example diag_sweep -- [N] [SEED]`.
//! Prints one line per case: the hidden effect, what was found first, the parameter ratio.

use hfbf_gcode::diag::synth::{recording, Concealed};
use hfbf_gcode::diag::{diagnose, Channel};
use hfbf_gcode::profile::{Effect, Profile};
use hfbf_gcode::report::sim::Noise;

/// Uniform draws from the recorder's generator.
struct Rng(Noise);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0.uniform()
    }
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next()
    }
    fn log_range(&mut self, lo: f64, hi: f64) -> f64 {
        (lo.ln() + (hi.ln() - lo.ln()) * self.next()).exp()
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let n: usize = args.get(1).and_then(|v| v.parse().ok()).unwrap_or(16);
    let mut rng = Rng(Noise(
        args.get(2).and_then(|v| v.parse().ok()).unwrap_or(7) | 1,
    ));
    let root = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let cases = [
        ("cube.gcode", "prusa-mk3s.json"),
        ("benchy-layers.gcode", "prusa-mk3s.json"),
        ("vase-spiral.gcode", "prusa-mk3s.json"),
        ("klipper-exclude-object.gcode", "creality-k1-max.json"),
    ];
    let (mut ok, mut total) = (0, 0);
    for i in 0..n {
        let (g, p) = cases[i % cases.len()];
        let profile = Profile::from_file(&root.join("machine-profiles").join(p)).unwrap();
        let gcode = std::fs::read(root.join("gcode-samples").join(g)).unwrap();
        let kind = (i / cases.len() + i) % 9;
        let (effect, key, value): (Option<Effect>, &str, f64) = match kind {
            0 => {
                let v = rng.log_range(20.0, 120.0);
                (Some(Effect::CoulombFriction { force: v }), "force", v)
            }
            1 => {
                let v = rng.log_range(5e-4, 5e-3);
                (
                    Some(Effect::QuadraticDrag { coefficient: v }),
                    "coefficient",
                    v,
                )
            }
            2 => {
                let v = rng.log_range(1e-3, 1e-2);
                (
                    Some(Effect::CableStiffness { coefficient: v }),
                    "coefficient",
                    v,
                )
            }
            3 => {
                let v = rng.log_range(0.005, 0.05);
                (Some(Effect::Backlash { width: v }), "width", v)
            }
            4 => {
                let v = rng.range(70.0, 250.0);
                let z = rng.range(0.02, 0.08);
                (
                    Some(Effect::SecondMode {
                        frequency_hz: v,
                        damping_ratio: z,
                        mass_ratio: rng.range(0.02, 0.1),
                    }),
                    "frequency_hz",
                    v,
                )
            }
            5 => {
                let v = rng.log_range(2e-4, 2e-3);
                (Some(Effect::StiffnessVariation { slope: v }), "slope", v)
            }
            6 => {
                let v = rng.log_range(3e-4, 3e-3);
                (Some(Effect::TimeDelay { seconds: v }), "seconds", v)
            }
            7 => {
                let v = rng.range(0.005, 0.04) * if rng.next() < 0.5 { -1.0 } else { 1.0 };
                (
                    Some(Effect::AxisCoupling {
                        source_axis: 1,
                        coefficient: v,
                    }),
                    "coefficient",
                    v,
                )
            }
            _ => (None, "", 0.0),
        };
        let axis = if matches!(effect, Some(Effect::AxisCoupling { .. })) {
            0
        } else {
            (rng.next() < 0.5) as usize
        };
        let rate = [1000.0, 1600.0, 3200.0][(rng.next() * 3.0) as usize % 3];
        let c = Concealed {
            rate_hz: rate,
            skip_s: rng.range(0.0, 10.0).round(),
            seconds: 40.0,
            t0_s: rng.range(0.0, 5000.0),
            channel: if rng.next() < 0.75 {
                Channel::Acc
            } else {
                Channel::Pos
            },
            hidden: effect.map(|e| vec![(axis, e)]).unwrap_or_default(),
            ratio: if effect.is_some() {
                rng.range(0.3, 0.9)
            } else {
                rng.range(0.01, 0.08)
            },
            bias: [rng.range(-80.0, 80.0), rng.range(-80.0, 80.0)],
            seed: i as u64 + 100,
        };
        if args
            .get(3)
            .and_then(|v| v.parse::<usize>().ok())
            .is_some_and(|only| only != i)
        {
            continue;
        }
        let (data, _) = recording(&gcode, &profile, &c).unwrap();
        let t = std::time::Instant::now();
        let d = diagnose(&data, &profile).unwrap();
        let secs = t.elapsed().as_secs_f64();
        let name = effect.map(|e| e.name()).unwrap_or("none");
        let a = &d.axes[axis];
        let others: usize = d
            .axes
            .iter()
            .filter(|x| x.axis != a.axis)
            .map(|x| x.findings.len())
            .sum();
        let (first, ratio) = match a.findings.first() {
            Some(f) => (
                f.effect,
                if key.is_empty() {
                    f64::NAN
                } else {
                    f.parameters[key].as_f64().unwrap_or(f64::NAN) / value
                },
            ),
            None => ("-", f64::NAN),
        };
        let good = if effect.is_none() {
            d.axes.iter().all(|x| x.findings.is_empty())
        } else {
            let tol = if key == "frequency_hz" { 0.05 } else { 0.2 };
            first == name && (ratio - 1.0).abs() <= tol && others == 0
        };
        total += 1;
        ok += good as usize;
        println!(
            "{i:2} {g:30} {rate:5.0} Hz {:3} ratio {:.2} axis {} hidden {name:20} first {first:20} param/truth {ratio:.3} other-axis findings {others} {:.1} s {}",
            data.meas[axis].as_ref().unwrap().channel.name(),
            c.ratio,
            ["x", "y"][axis],
            secs,
            if good { "ok" } else { "MISS" }
        );
    }
    println!("{ok}/{total} as expected");
}
