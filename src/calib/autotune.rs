//! Which input shaper Klipper would pick: its auto-tuning (`shaper_calibrate.py`,
//! `find_best_shaper`) reimplemented over a power spectrum, so a calibration report can
//! say what `SHAPER_CALIBRATE` would configure beside the model it fitted.
//!
//! For each shaper Klipper auto-tunes (zv, mzv, ei, 2hump_ei, 3hump_ei) and each test
//! frequency from the shaper's lowest to 150 Hz in 0.2 Hz steps, the shaper is designed
//! for damping ratio 0.1 and scored on the spectrum:
//! - remaining vibrations: Σ max(V(f)·P(f) − P_max/20, 0) / Σ max(P(f) − P_max/20, 0)
//!   over the bins up to 200 Hz, V the shaper's residual vibration at a mode of that
//!   frequency, the worst over damping ratios 0.075, 0.1 and 0.15;
//! - smoothing: the larger of the 90° and 180° corner offsets at 5000 mm/s² and square
//!   corner velocity 5 mm/s;
//! - score = smoothing·(vibr^1.5 + 0.2·vibr + 0.01).
//!
//! The shaper's frequency is the one with the fewest vibrations, or a lower-scored one
//! whose vibrations are within 10 % + 0.05 points of it; then the shapers are compared
//! as Klipper compares them (a 20 % better score, or 5 % better with 10 % less
//! smoothing; zv is replaced by a shaper with 10 % fewer vibrations). `max_accel` is the
//! acceleration at which the smoothing reaches 0.12 mm, found by bisection.
//!
//! V(f) is evaluated over equally spaced bins by a recurrence: each impulse's term
//! A_i·e^{−ζω(t_n−t_i)}·e^{jω_d t_i} is a power of one complex number in f.

use rustfft::num_complex::Complex64;
use serde::Serialize;

use crate::control::shaper::{InputShaper, ShaperKind};

/// The shapers Klipper auto-tunes, with its lowest test frequency for each (Hz).
const AUTOTUNE: [(ShaperKind, f64); 5] = [
    (ShaperKind::Zv, 21.0),
    (ShaperKind::Mzv, 23.0),
    (ShaperKind::Ei, 29.0),
    (ShaperKind::TwoHumpEi, 39.0),
    (ShaperKind::ThreeHumpEi, 48.0),
];
/// Klipper's `MAX_SHAPER_FREQ` (Hz), `MAX_FREQ` (Hz), default and test damping ratios.
const MAX_SHAPER_FREQ_HZ: f64 = 150.0;
const MAX_FREQ_HZ: f64 = 200.0;
const DESIGN_DAMPING_RATIO: f64 = 0.1;
const TEST_DAMPING_RATIOS: [f64; 3] = [0.075, 0.1, 0.15];
/// Smoothing is measured at this acceleration (mm/s²) and square corner velocity (mm/s).
const SMOOTHING_ACCEL_MM_S2: f64 = 5000.0;
const SCV_MM_S: f64 = 5.0;
/// `max_accel` is where the smoothing reaches this (mm).
const TARGET_SMOOTHING_MM: f64 = 0.12;

/// One shaper tuned to the spectrum.
#[derive(Debug, Clone, Serialize)]
pub struct ShaperChoice {
    /// Klipper's `shaper_type`.
    pub shaper: &'static str,
    /// `shaper_freq` (Hz).
    pub frequency_hz: f64,
    /// Remaining vibrations (% of the spectrum's vibrations).
    pub vibrations_pct: f64,
    /// Smoothing (mm) at 5000 mm/s².
    pub smoothing_mm: f64,
    /// The acceleration Klipper suggests with it (mm/s²).
    pub max_accel_mm_s2: f64,
    /// Klipper's score (lower is better).
    pub score: f64,
}

/// Klipper's pick and every shaper's own best, from a power spectrum `(Hz, value)` with
/// equally spaced bins (as [`super::spectrum::klipper_psd`] gives).
#[derive(Debug, Clone, Serialize)]
pub struct Autotune {
    /// The shaper Klipper would configure.
    pub recommended: ShaperChoice,
    /// Each auto-tuned shaper at its own best frequency.
    pub shapers: Vec<ShaperChoice>,
}

/// Klipper's `_get_shaper_smoothing` (mm).
fn smoothing(s: &InputShaper, accel_mm_s2: f64) -> f64 {
    let half = 0.5 * accel_mm_s2;
    let inv_d = 1.0 / s.amplitudes.iter().sum::<f64>();
    let ts: f64 = s
        .amplitudes
        .iter()
        .zip(&s.times_s)
        .map(|(a, t)| a * t)
        .sum::<f64>()
        * inv_d;
    let (mut o90, mut o180) = (0.0, 0.0);
    for (&a, &t) in s.amplitudes.iter().zip(&s.times_s) {
        if t >= ts {
            o90 += a * (SCV_MM_S + half * (t - ts)) * (t - ts);
        }
        o180 += a * half * (t - ts) * (t - ts);
    }
    (o90 * inv_d * std::f64::consts::SQRT_2).max(o180 * inv_d)
}

/// Klipper's `find_shaper_max_accel`: bisection for smoothing = 0.12 mm.
fn max_accel(s: &InputShaper) -> f64 {
    let ok = |a: f64| smoothing(s, a) <= TARGET_SMOOTHING_MM;
    let (mut left, mut right) = (1.0f64, 1.0f64);
    if !ok(1e-9) {
        return 0.0;
    }
    while !ok(left) {
        right = left;
        left *= 0.5;
    }
    if right == left {
        while ok(right) {
            right *= 2.0;
        }
    }
    while right - left > 1e-8 {
        let mid = 0.5 * (left + right);
        if ok(mid) {
            left = mid;
        } else {
            right = mid;
        }
    }
    left
}

/// V(f)² at the bins `f0 + k·df`, k < n, for a mode of damping ratio `zeta`, added into
/// `out` as the running maximum over damping ratios (squared: the square root, a tenth
/// of the whole auto-tuning's time as `hypot`, is taken once per bin by the caller).
fn residual_sq_max_into(s: &InputShaper, zeta: f64, f0: f64, df: f64, out: &mut [f64]) {
    let t_n = s.times_s.last().copied().unwrap_or(0.0);
    let inv_sum = 1.0 / s.amplitudes.iter().sum::<f64>();
    let inv_sum_sq = inv_sum * inv_sum;
    let dd = (1.0 - zeta * zeta).sqrt();
    let tau = std::f64::consts::TAU;
    // Term i at frequency f: A_i·exp(2πf·(−ζ(t_n − t_i) + j·d·t_i)) = A_i·z_i^f.
    let mut terms: Vec<(Complex64, Complex64)> = s
        .amplitudes
        .iter()
        .zip(&s.times_s)
        .map(|(&a, &t)| {
            let e = Complex64::new(-zeta * (t_n - t), dd * t) * tau;
            (a * (e * f0).exp(), (e * df).exp())
        })
        .collect();
    for o in out.iter_mut() {
        let mut sum = Complex64::new(0.0, 0.0);
        for (w, step) in terms.iter_mut() {
            sum += *w;
            *w *= *step;
        }
        *o = o.max(sum.norm_sqr() * inv_sum_sq);
    }
}

/// Every test frequency of one shaper, as Klipper's `fit_shaper`.
fn fit_shaper(kind: ShaperKind, min_freq: f64, f0: f64, df: f64, psd: &[f64]) -> Vec<ShaperChoice> {
    let p_max = psd.iter().cloned().fold(0.0, f64::max);
    let threshold = p_max / crate::control::shaper::SHAPER_VIBRATION_REDUCTION;
    let all: f64 = psd.iter().map(|p| (p - threshold).max(0.0)).sum();
    let mut results = Vec::new();
    let steps = ((MAX_SHAPER_FREQ_HZ - min_freq) / 0.2).ceil() as usize;
    // A bin whose power is at most the threshold adds nothing (V ≤ 1): only the bins
    // from the first to the last above it are evaluated.
    let lo = psd.iter().position(|&p| p > threshold).unwrap_or(0);
    let hi = psd
        .iter()
        .rposition(|&p| p > threshold)
        .map_or(0, |i| i + 1);
    let (psd, f_lo) = (&psd[lo..hi.max(lo)], f0 + lo as f64 * df);
    let mut vals = vec![0.0; psd.len()];
    // Klipper goes from the highest test frequency down.
    for k in (0..steps).rev() {
        let f = min_freq + 0.2 * k as f64;
        let Ok(s) = InputShaper::design(kind, f, DESIGN_DAMPING_RATIO) else {
            continue;
        };
        let mut vibrations = 0.0f64;
        for &zeta in &TEST_DAMPING_RATIOS {
            vals.iter_mut().for_each(|v| *v = 0.0);
            residual_sq_max_into(&s, zeta, f_lo, df, &mut vals);
            let remaining: f64 = vals
                .iter()
                .zip(psd)
                .map(|(v, p)| (v.sqrt() * p - threshold).max(0.0))
                .sum();
            vibrations = vibrations.max(if all > 0.0 { remaining / all } else { 0.0 });
        }
        let sm = smoothing(&s, SMOOTHING_ACCEL_MM_S2);
        results.push(ShaperChoice {
            shaper: kind.name(),
            frequency_hz: f,
            vibrations_pct: 100.0 * vibrations,
            smoothing_mm: sm,
            // The choice does not depend on it: found for the chosen ones only.
            max_accel_mm_s2: f64::NAN,
            score: sm * (vibrations.powf(1.5) + 0.2 * vibrations + 0.01),
        });
    }
    results
}

/// Klipper's choice over the spectrum `(freq_hz, psd)`; `None` without bins.
pub fn klipper_pick(freq_hz: &[f64], psd: &[f64]) -> Option<Autotune> {
    let keep: Vec<usize> = (0..freq_hz.len())
        .filter(|&i| freq_hz[i] <= MAX_FREQ_HZ)
        .collect();
    if keep.len() < 2 {
        return None;
    }
    let (f0, df) = (freq_hz[keep[0]], freq_hz[keep[1]] - freq_hz[keep[0]]);
    let p: Vec<f64> = keep.iter().map(|&i| psd[i]).collect();
    let per_shaper: Vec<Vec<ShaperChoice>> = {
        use rayon::prelude::*;
        AUTOTUNE
            .par_iter()
            .map(|&(kind, min_freq)| fit_shaper(kind, min_freq, f0, df, &p))
            .collect()
    };
    let mut best: Option<ShaperChoice> = None;
    let mut shapers = Vec::new();
    for results in per_shaper {
        // Klipper: the frequency with the fewest vibrations (the first, going down in
        // frequency, on ties), then the lowest score among those not much worse.
        let Some(best_res) = results
            .iter()
            .fold(None::<&ShaperChoice>, |b, r| match b {
                Some(b) if b.vibrations_pct <= r.vibrations_pct => Some(b),
                _ => Some(r),
            })
            .cloned()
        else {
            continue;
        };
        let mut shaper = best_res.clone();
        for r in results.iter().rev() {
            if r.vibrations_pct < best_res.vibrations_pct * 1.1 + 0.05 && r.score < shaper.score {
                shaper = r.clone();
            }
        }
        let better = match &best {
            None => true,
            Some(b) => {
                shaper.score * 1.2 < b.score
                    || (shaper.score * 1.05 < b.score && shaper.smoothing_mm * 1.1 < b.smoothing_mm)
            }
        };
        if better {
            best = Some(shaper.clone());
        }
        for r in results.iter().rev() {
            let b = best.as_ref().expect("set above");
            if r.vibrations_pct < b.vibrations_pct && r.smoothing_mm < b.smoothing_mm {
                best = Some(r.clone());
                shaper = r.clone();
            }
        }
        shapers.push(shaper);
    }
    let mut recommended = best?;
    if recommended.shaper == "zv" {
        if let Some(s) = shapers
            .iter()
            .find(|s| s.shaper != "zv" && s.vibrations_pct * 1.1 < recommended.vibrations_pct)
        {
            recommended = s.clone();
        }
    }
    for c in shapers.iter_mut().chain(std::iter::once(&mut recommended)) {
        let kind = AUTOTUNE
            .iter()
            .map(|a| a.0)
            .find(|k| k.name() == c.shaper)
            .expect("an auto-tuned shaper");
        c.max_accel_mm_s2 = InputShaper::design(kind, c.frequency_hz, DESIGN_DAMPING_RATIO)
            .map_or(0.0, |s| max_accel(&s));
    }
    Some(Autotune {
        recommended,
        shapers,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The PSD of a mode at `f_n`, ζ driven by white acceleration: |H|² (acceleration out).
    fn mode_psd(f_n: f64, zeta: f64) -> (Vec<f64>, Vec<f64>) {
        let f: Vec<f64> = (0..200).map(|k| k as f64 * 1.5625).collect();
        let p = f
            .iter()
            .map(|&x| {
                let r = x / f_n;
                (1.0 + (2.0 * zeta * r).powi(2))
                    / ((1.0 - r * r).powi(2) + (2.0 * zeta * r).powi(2))
            })
            .collect();
        (f, p)
    }

    /// Klipper's own `find_best_shaper` (master, `klippy/extras/shaper_calibrate.py` with
    /// numpy, `scv=5`) on `mode_psd(f_n, 0.08)` as `psd_sum`: per f_n the recommended
    /// shaper, then each shaper's (name, Hz, vibrations %, smoothing mm, max_accel).
    /// Reproduce: docs/CALIBRATION.md, "Klipper's shaper pick".
    /// (name, Hz, vibrations %, smoothing mm, max_accel mm/s²).
    type Row = (&'static str, f64, f64, f64, f64);
    const KLIPPER: [(f64, &str, [Row; 5]); 3] = [
        (
            35.0,
            "mzv",
            [
                ("zv", 34.6, 1.422, 0.1302, 4514.0),
                ("mzv", 35.6, 0.018, 0.1607, 3734.0),
                ("ei", 43.6, 0.0, 0.1733, 3462.0),
                ("2hump_ei", 56.2, 0.015, 0.1793, 3347.0),
                ("3hump_ei", 70.6, 0.016, 0.1814, 3308.0),
            ],
        ),
        (
            50.0,
            "mzv",
            [
                ("zv", 49.8, 1.366, 0.0682, 9665.0),
                ("mzv", 50.8, 0.0, 0.0789, 7602.0),
                ("ei", 62.8, 0.049, 0.0835, 7182.0),
                ("2hump_ei", 80.6, 0.03, 0.0872, 6883.0),
                ("3hump_ei", 101.2, 0.025, 0.0883, 6796.0),
            ],
        ),
        (
            80.0,
            "mzv",
            [
                ("zv", 79.6, 1.329, 0.0308, 24693.0),
                ("mzv", 81.4, 0.001, 0.0332, 19520.0),
                ("ei", 100.2, 0.013, 0.0347, 18283.0),
                ("2hump_ei", 128.6, 0.002, 0.0371, 17524.0),
                ("3hump_ei", 149.8, 0.0, 0.0425, 14891.0),
            ],
        ),
    ];

    #[test]
    fn same_pick_as_klipper() {
        for (f_n, pick, shapers) in KLIPPER {
            let (f, p) = mode_psd(f_n, 0.08);
            let t = klipper_pick(&f, &p).unwrap();
            assert_eq!(t.recommended.shaper, pick, "{f_n}");
            assert_eq!(t.shapers.len(), 5);
            for (got, want) in t.shapers.iter().zip(shapers) {
                assert_eq!(got.shaper, want.0, "{f_n}");
                assert!((got.frequency_hz - want.1).abs() < 0.05, "{f_n}: {got:?}");
                assert!(
                    (got.vibrations_pct - want.2).abs() < 0.001,
                    "{f_n}: {got:?}"
                );
                assert!((got.smoothing_mm - want.3).abs() < 0.0001, "{f_n}: {got:?}");
                assert!((got.max_accel_mm_s2 - want.4).abs() < 1.0, "{f_n}: {got:?}");
            }
        }
    }

    #[test]
    fn max_accel_is_where_smoothing_reaches_the_target() {
        let s = InputShaper::design(ShaperKind::Mzv, 50.0, 0.1).unwrap();
        let a = max_accel(&s);
        assert!((smoothing(&s, a) - TARGET_SMOOTHING_MM).abs() < 1e-6, "{a}");
        let zv = InputShaper::design(ShaperKind::Zv, 50.0, 0.1).unwrap();
        assert!(smoothing(&zv, 5000.0) < smoothing(&s, 5000.0));
    }

    #[test]
    fn recurrence_matches_the_direct_residual() {
        let s = InputShaper::design(ShaperKind::ThreeHumpEi, 60.0, 0.1).unwrap();
        let mut out = vec![0.0; 128];
        residual_sq_max_into(&s, 0.075, 3.0, 1.5625, &mut out);
        for (k, v) in out.iter().map(|v| v.sqrt()).enumerate() {
            let direct = s.residual_vibration(3.0 + 1.5625 * k as f64, 0.075);
            assert!((v - direct).abs() < 1e-9, "{k}: {v} vs {direct}");
        }
    }

    #[test]
    fn picks_a_shaper_tuned_near_the_resonance() {
        for f_n in [35.0, 50.0, 80.0] {
            let (f, p) = mode_psd(f_n, 0.08);
            let t = klipper_pick(&f, &p).unwrap();
            let r = &t.recommended;
            assert!(
                r.frequency_hz > 0.6 * f_n && r.frequency_hz < 1.6 * f_n,
                "{f_n}: {r:?}"
            );
            assert!(r.vibrations_pct < 10.0, "{f_n}: {r:?}");
            assert_eq!(t.shapers.len(), 5);
        }
    }
}
