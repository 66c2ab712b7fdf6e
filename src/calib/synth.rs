//! Synthetic calibration data: Klipper raw accelerometer files of `TEST_RESONANCES` on a
//! simulated axis, for tests, benchmarks and trying the tool without a printer.

use super::data::{klipper_test_pieces, pieces_duration_s, sample_pieces, KlipperTest};
use crate::model::{SimOptions, VirtualAxis};
use crate::profile::{AxisModel, Effect, MotionAxis, Profile};

/// The text of a Klipper raw accelerometer file of `TEST_RESONANCES` on printer axis `axis`
/// (0 = x, 1 = y) with this mode (Hz, damping ratio, Coulomb friction in mN; 0.7 kg): the
/// test motion rebuilt from Klipper's generators, the axis simulated,
/// read by a sensor mounted rotated and on its side (gravity included), with noise,
/// quantised to ADXL345 counts (3.9 mg), timestamps with jitter on the host's clock.
pub fn klipper_raw_text(
    axis: usize,
    (f_n, zeta, friction_mn): (f64, f64, f64),
    test: &KlipperTest,
    rate_hz: f64,
    seed: u64,
) -> String {
    let ts = 1.0 / rate_hz;
    let pieces = klipper_test_pieces(test);
    let (pre, post) = (1.7, 1.2);
    let n = ((pieces_duration_s(&pieces) + pre + post) / ts) as usize;
    let cmd = sample_pieces(&pieces, -pre, ts, n + 1);
    let m = 0.7;
    let w = std::f64::consts::TAU * f_n;
    let def = MotionAxis {
        model: AxisModel {
            mass_kg: m,
            damping_kg_s: 2.0 * zeta * m * w,
            stiffness_kg_s2: m * w * w,
        },
        limits: Profile::default_profile().axes.x.limits,
        effects: if friction_mn > 0.0 {
            vec![Effect::CoulombFriction { force: friction_mn }]
        } else {
            vec![]
        },
    };
    let mut ax = VirtualAxis::new(&def, ts, SimOptions::default()).expect("a valid axis");
    ax.start(cmd[0]).expect("at rest");
    let acc: Vec<f64> = (1..=n)
        .map(|i| ax.step_with_acceleration(cmd[i]).1)
        .collect();
    let rms = (acc.iter().map(|a| a * a).sum::<f64>() / n as f64).sqrt();
    let printer: Vec<[f64; 2]> = acc
        .iter()
        .map(|&a| {
            let mut p = [0.0; 2];
            p[axis] = a;
            p
        })
        .collect();
    sensor_text(8_123.456_789, ts, &printer, 0.02 * rms, seed)
}

/// A Klipper raw file's text from the printer's x/y accelerations (mm/s², one row per
/// sample `ts` from host time `t_host`): a sensor mounted rotated 35° about the vertical
/// and on its side, gravity, white noise of `noise_mm_s2`, ADXL345 counts (3.9 mg),
/// timestamp jitter of 30 µs.
pub fn sensor_text(
    t_host: f64,
    ts: f64,
    printer_xy: &[[f64; 2]],
    noise_mm_s2: f64,
    seed: u64,
) -> String {
    // Sensor axes: rotated 35° about the vertical, then on its side (90° about x).
    let (c, s) = (35f64.to_radians().cos(), 35f64.to_radians().sin());
    let rz = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
    let rx = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]];
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = (0..3).map(|k| rx[i][k] * rz[k][j]).sum();
        }
    }
    let mut state = seed.max(1);
    let mut uniform = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut gauss = move || {
        let (a, b) = (uniform().max(1e-300), uniform());
        (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
    };
    let count = 0.0039 * 9806.65;
    let mut text = String::from("#time,accel_x,accel_y,accel_z\n");
    for (k, a) in printer_xy.iter().enumerate() {
        let printer = [a[0], a[1], 9806.65];
        let mut row = format!("{:.6}", t_host + k as f64 * ts + 3e-5 * gauss());
        for rr in &r {
            let v: f64 = (0..3).map(|j| rr[j] * printer[j]).sum::<f64>() + noise_mm_s2 * gauss();
            row.push_str(&format!(",{:.6}", (v / count).round() * count));
        }
        text.push_str(&row);
        text.push('\n');
    }
    text
}
