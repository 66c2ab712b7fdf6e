//! Writes a synthetic Klipper raw accelerometer file of `TEST_RESONANCES` (to try
//! `calibrate fit` without a printer): `cargo run --release --example synth_klipper --
//! OUT.csv [AXIS x|y] [F_HZ] [ZETA] [FRICTION_MN] [RATE_HZ] [HZ_PER_SEC] [SEED]`.
use hfbf_gcode::calib::data::KlipperTest;
use hfbf_gcode::calib::synth::klipper_raw_text;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let num = |i: usize, d: f64| a.get(i).and_then(|s| s.parse().ok()).unwrap_or(d);
    let axis = usize::from(a.get(2).is_some_and(|s| s == "y"));
    let test = KlipperTest {
        hz_per_s: num(7, 1.0),
        ..KlipperTest::default()
    };
    let text = klipper_raw_text(
        axis,
        (num(3, 48.0), num(4, 0.07), num(5, 80.0)),
        &test,
        num(6, 3200.0),
        num(8, 1.0) as u64,
    );
    std::fs::write(&a[1], text).expect("write");
}
