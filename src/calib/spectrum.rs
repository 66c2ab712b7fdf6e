//! Spectra of uniformly sampled signals (Welch's method): power spectral densities, the H1
//! frequency-response estimate with its coherence, and Klipper's PSD and peak pick.

use rustfft::num_complex::Complex64;
use rustfft::FftPlanner;

/// Welch estimate of the auto- and cross-spectra of an input `x` and an output `y`.
#[derive(Debug, Clone, Default)]
pub struct CrossSpectra {
    /// Hz.
    pub freq_hz: Vec<f64>,
    /// Input PSD.
    pub sxx: Vec<f64>,
    /// Output PSD.
    pub syy: Vec<f64>,
    /// Cross spectrum conj(X)·Y.
    pub sxy: Vec<Complex64>,
}

impl CrossSpectra {
    /// H1 = Sxy / Sxx at bin `i` (output per input).
    pub fn h1(&self, i: usize) -> Complex64 {
        self.sxy[i] / self.sxx[i].max(f64::MIN_POSITIVE)
    }

    /// The spectra of the same data with the input delayed by `delay_s` more: the cross
    /// spectrum turned by e^{jωδ} (so H1 too; the power spectra and the coherence stay).
    pub fn delayed(&self, delay_s: f64) -> CrossSpectra {
        let mut s = self.clone();
        for (x, f) in s.sxy.iter_mut().zip(&s.freq_hz) {
            *x *= Complex64::from_polar(1.0, std::f64::consts::TAU * f * delay_s);
        }
        s
    }

    /// Magnitude-squared coherence at bin `i`, in [0, 1].
    pub fn coherence(&self, i: usize) -> f64 {
        let d = self.sxx[i] * self.syy[i];
        if d > 0.0 {
            (self.sxy[i].norm_sqr() / d).min(1.0)
        } else {
            0.0
        }
    }
}

/// Hann window of `n` points.
pub fn hann(n: usize) -> Vec<f64> {
    (0..n)
        .map(|i| 0.5 - 0.5 * (std::f64::consts::TAU * i as f64 / n as f64).cos())
        .collect()
}

/// Kaiser window of `n` points with shape `beta` (NumPy's `kaiser`).
pub fn kaiser(n: usize, beta: f64) -> Vec<f64> {
    let i0 = |x: f64| {
        // Modified Bessel function of the first kind, order 0 (power series).
        let mut sum = 1.0;
        let mut term = 1.0;
        let q = 0.25 * x * x;
        for k in 1..200 {
            term *= q / (k as f64 * k as f64);
            sum += term;
            if term < 1e-17 * sum {
                break;
            }
        }
        sum
    };
    let d = i0(beta);
    if n == 1 {
        return vec![1.0];
    }
    (0..n)
        .map(|i| {
            let r = 2.0 * i as f64 / (n - 1) as f64 - 1.0;
            i0(beta * (1.0 - r * r).max(0.0).sqrt()) / d
        })
        .collect()
}

/// Welch's cross-spectral estimate: segments of `nseg` samples overlapping by half, each
/// with its mean removed and `window` applied. One-sided, scaled as a density.
pub fn welch(x: &[f64], y: &[f64], fs_hz: f64, nseg: usize, window: &[f64]) -> CrossSpectra {
    use rayon::prelude::*;
    let n = x.len().min(y.len());
    if nseg < 4 || n < nseg {
        return CrossSpectra::default();
    }
    let step = nseg / 2;
    let fft = FftPlanner::<f64>::new().plan_fft_forward(nseg);
    let bins = nseg / 2 + 1;
    let count = (n - nseg) / step + 1;
    // Sums over a run of segments: (Σ|X|², Σ|Y|², Σ conj(X)·Y) per bin.
    type Sums = (Vec<f64>, Vec<f64>, Vec<Complex64>);
    let segments = |range: std::ops::Range<usize>| -> Sums {
        let mut sxx = vec![0.0; bins];
        let mut syy = vec![0.0; bins];
        let mut sxy = vec![Complex64::new(0.0, 0.0); bins];
        let mut z = vec![Complex64::new(0.0, 0.0); nseg];
        let mut scratch = vec![Complex64::new(0.0, 0.0); fft.get_inplace_scratch_len()];
        for j in range {
            let start = j * step;
            let (sx, sy) = (&x[start..start + nseg], &y[start..start + nseg]);
            let mx = sx.iter().sum::<f64>() / nseg as f64;
            let my = sy.iter().sum::<f64>() / nseg as f64;
            // Both real signals in one complex transform, z = x + j·y:
            // X[k] = (Z[k] + conj Z[N−k]) / 2, Y[k] = (Z[k] − conj Z[N−k]) / 2j.
            for i in 0..nseg {
                z[i] = Complex64::new((sx[i] - mx) * window[i], (sy[i] - my) * window[i]);
            }
            fft.process_with_scratch(&mut z, &mut scratch);
            for k in 0..bins {
                let (a, b) = (z[k], z[(nseg - k) % nseg].conj());
                let xk = (a + b) * 0.5;
                let yk = (a - b) * Complex64::new(0.0, -0.5);
                sxx[k] += xk.norm_sqr();
                syy[k] += yk.norm_sqr();
                sxy[k] += xk.conj() * yk;
            }
        }
        (sxx, syy, sxy)
    };
    // Fixed runs of segments in parallel, added in order (the same sums on any number of
    // threads).
    const RUNS: usize = 8;
    let per = count.div_ceil(RUNS);
    let parts: Vec<Sums> = (0..count.div_ceil(per))
        .into_par_iter()
        .map(|r| segments(r * per..((r + 1) * per).min(count)))
        .collect();
    let (mut sxx, mut syy, mut sxy) = (
        vec![0.0; bins],
        vec![0.0; bins],
        vec![Complex64::new(0.0, 0.0); bins],
    );
    for (px, py, pxy) in &parts {
        for k in 0..bins {
            sxx[k] += px[k];
            syy[k] += py[k];
            sxy[k] += pxy[k];
        }
    }
    let wsum: f64 = window.iter().map(|w| w * w).sum();
    let scale = 1.0 / (wsum * fs_hz * count as f64);
    for k in 0..bins {
        let one_sided = if k == 0 || k == bins - 1 { 1.0 } else { 2.0 };
        sxx[k] *= scale * one_sided;
        syy[k] *= scale * one_sided;
        sxy[k] *= scale * one_sided;
    }
    CrossSpectra {
        freq_hz: (0..bins).map(|k| k as f64 * fs_hz / nseg as f64).collect(),
        sxx,
        syy,
        sxy,
    }
}

/// Klipper's power spectral density of one accelerometer channel, as its
/// `shaper_calibrate.py` computes it: Welch with a Kaiser (β = 6) window of the power of
/// two just above half a second of samples, half overlap, each window's mean removed; then
/// divided by (f + 0.1) with the low-frequency suppression below 10 Hz that Klipper applies
/// ("normalize_to_frequencies").
pub fn klipper_psd(acc: &[f64], fs_hz: f64) -> (Vec<f64>, Vec<f64>) {
    let m = (fs_hz * 0.5 - 1.0).max(1.0) as u64;
    let nfft = 1usize << (64 - m.leading_zeros());
    let w = kaiser(nfft, 6.0);
    let s = welch(acc, acc, fs_hz, nfft, &w);
    let mut psd = s.syy;
    for (p, &f) in psd.iter_mut().zip(&s.freq_hz) {
        *p /= f + 0.1;
        if f < 10.0 {
            *p *= (-(10.0 / (f + 0.1)).powi(2) + 1.0).exp();
        }
    }
    (s.freq_hz, psd)
}

/// The highest bin of a PSD between `lo_hz` and `hi_hz`: (frequency, value, index).
pub fn peak(freq_hz: &[f64], psd: &[f64], lo_hz: f64, hi_hz: f64) -> Option<(f64, f64, usize)> {
    freq_hz
        .iter()
        .zip(psd)
        .enumerate()
        .filter(|(_, (&f, _))| f >= lo_hz && f <= hi_hz)
        .max_by(|a, b| a.1 .1.total_cmp(b.1 .1))
        .map(|(i, (&f, &p))| (f, p, i))
}

/// Damping ratio from the half-power bandwidth around a PSD peak (the usual estimate,
/// Shake&Tune's): ζ ≈ (f₂ − f₁) / (2 f_peak), f₁, f₂ where the PSD falls to half the peak
/// (linear interpolation between bins).
pub fn half_power_damping(freq_hz: &[f64], psd: &[f64], i_peak: usize) -> Option<f64> {
    let half = 0.5 * psd[i_peak];
    let mut lo = None;
    for i in (0..i_peak).rev() {
        if psd[i] <= half {
            let f = freq_hz[i]
                + (half - psd[i]) / (psd[i + 1] - psd[i]) * (freq_hz[i + 1] - freq_hz[i]);
            lo = Some(f);
            break;
        }
    }
    let mut hi = None;
    for i in i_peak + 1..psd.len() {
        if psd[i] <= half {
            let f = freq_hz[i - 1]
                + (psd[i - 1] - half) / (psd[i - 1] - psd[i]) * (freq_hz[i] - freq_hz[i - 1]);
            hi = Some(f);
            break;
        }
    }
    Some((hi? - lo?) / (2.0 * freq_hz[i_peak]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sine_has_its_power_at_its_frequency() {
        let fs = 1000.0;
        let x: Vec<f64> = (0..20_000)
            .map(|i| (std::f64::consts::TAU * 50.0 * i as f64 / fs).sin())
            .collect();
        let (f, p) = klipper_psd(&x, fs);
        let (fp, _, _) = peak(&f, &p, 5.0, 200.0).unwrap();
        assert!((fp - 50.0).abs() <= 1.0, "{fp}");
        // Parseval: the density integrates to the variance (0.5).
        let s = welch(&x, &x, fs, 1024, &hann(1024));
        let df = s.freq_hz[1];
        let var: f64 = s.syy.iter().sum::<f64>() * df;
        assert!((var - 0.5).abs() < 0.02, "{var}");
        // A signal against itself: H1 = 1, coherence 1.
        let i = s.freq_hz.iter().position(|&f| f >= 50.0).unwrap();
        assert!((s.h1(i).re - 1.0).abs() < 1e-9 && s.coherence(i) > 0.999);
    }

    #[test]
    fn packed_transform_gives_each_signals_own_spectra() {
        // Two different real signals through one complex FFT per segment, against one
        // FFT per signal (the definition).
        let n = 5000;
        let x: Vec<f64> = (0..n)
            .map(|i| ((i * 7919) % 1000) as f64 / 500.0 - 1.0 + (i as f64 * 0.05).sin())
            .collect();
        let y: Vec<f64> = (0..n)
            .map(|i| 0.3 * x[(i + n - 3) % n] + (i as f64 * 0.011).cos() + 2.0)
            .collect();
        let nseg = 256;
        let w = hann(nseg);
        let s = welch(&x, &y, 1000.0, nseg, &w);
        let fft = FftPlanner::<f64>::new().plan_fft_forward(nseg);
        let spectrum = |v: &[f64]| -> Vec<Complex64> {
            let m = v.iter().sum::<f64>() / nseg as f64;
            let mut b: Vec<Complex64> = v
                .iter()
                .zip(&w)
                .map(|(a, w)| Complex64::new((a - m) * w, 0.0))
                .collect();
            fft.process(&mut b);
            b
        };
        let bins = nseg / 2 + 1;
        let (mut sxx, mut syy) = (vec![0.0; bins], vec![0.0; bins]);
        let mut sxy = vec![Complex64::new(0.0, 0.0); bins];
        let mut count = 0;
        let mut start = 0;
        while start + nseg <= n {
            let (bx, by) = (
                spectrum(&x[start..start + nseg]),
                spectrum(&y[start..start + nseg]),
            );
            for k in 0..bins {
                sxx[k] += bx[k].norm_sqr();
                syy[k] += by[k].norm_sqr();
                sxy[k] += bx[k].conj() * by[k];
            }
            count += 1;
            start += nseg / 2;
        }
        assert_eq!(count, (n - nseg) / (nseg / 2) + 1);
        let scale = |k: usize| {
            let one_sided = if k == 0 || k == bins - 1 { 1.0 } else { 2.0 };
            one_sided / (w.iter().map(|w| w * w).sum::<f64>() * 1000.0 * count as f64)
        };
        let big = sxx.iter().chain(&syy).fold(0.0f64, |m, v| m.max(*v)) * scale(1);
        for k in 0..bins {
            assert!((s.sxx[k] - sxx[k] * scale(k)).abs() < 1e-12 * big, "{k}");
            assert!((s.syy[k] - syy[k] * scale(k)).abs() < 1e-12 * big, "{k}");
            assert!((s.sxy[k] - sxy[k] * scale(k)).norm() < 1e-12 * big, "{k}");
        }
    }

    #[test]
    fn kaiser_matches_numpy() {
        // I0(β·√(1 − r²))/I0(β): I0(6) = 67.2344, I0(6·√0.75) = 32.4716
        let w = kaiser(5, 6.0);
        for (a, b) in w
            .iter()
            .zip([0.014_872_9, 0.482_955_6, 1.0, 0.482_955_6, 0.014_872_9])
        {
            assert!((a - b).abs() < 1e-5, "{a} {b}");
        }
    }
}
