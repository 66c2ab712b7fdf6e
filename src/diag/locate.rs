//! Where a mismatch lives: the time windows that hold most of its energy, and the motion
//! condition they share (velocity reversals, high speed, high acceleration, a position
//! range, the other axis moving, a frequency band).

use super::MismatchWindow;

/// Windows cover at least this share of the mismatch energy.
const COVER: f64 = 0.6;
/// Windows listed (the shared condition uses all of them).
const MAX_LISTED: usize = 8;
/// A tag is shared when windows holding this share of the covered energy carry it.
const SHARED: f64 = 0.6;

#[derive(Debug, Clone, Copy)]
struct Motion {
    v_pct80: f64,
    a_pct90: f64,
    pos_pct75: f64,
}

fn percentile(mut v: Vec<f64>, q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let i = ((v.len() - 1) as f64 * q).round() as usize;
    let (_, x, _) = v.select_nth_unstable_by(i, f64::total_cmp);
    *x
}

fn derivatives(c: &[f64], ts: f64) -> (Vec<f64>, Vec<f64>) {
    let n = c.len();
    let mut v = vec![0.0; n];
    let mut a = vec![0.0; n];
    for k in 1..n.saturating_sub(1) {
        v[k] = (c[k + 1] - c[k - 1]) / (2.0 * ts);
        a[k] = (c[k + 1] - 2.0 * c[k] + c[k - 1]) / (ts * ts);
    }
    (v, a)
}

/// The strongest frequency of `x` (Hz) if one dominates: its DFT power on a log grid at
/// least four times the grid's mean.
fn dominant_frequency(x: &[f64], ts: f64) -> Option<f64> {
    let n = x.len();
    if n < 16 {
        return None;
    }
    let mean = x.iter().sum::<f64>() / n as f64;
    let f_lo = (2.0 / (n as f64 * ts)).max(2.0);
    let f_hi = 0.4 / ts;
    if f_hi <= f_lo {
        return None;
    }
    let steps = 60;
    let mut powers = Vec::with_capacity(steps);
    for i in 0..steps {
        let f = f_lo * (f_hi / f_lo).powf(i as f64 / (steps - 1) as f64);
        let w = std::f64::consts::TAU * f * ts;
        let (mut re, mut im) = (0.0, 0.0);
        for (k, v) in x.iter().enumerate() {
            let (s, c) = (w * k as f64).sin_cos();
            re += (v - mean) * c;
            im += (v - mean) * s;
        }
        powers.push((re * re + im * im, f));
    }
    let avg = powers.iter().map(|p| p.0).sum::<f64>() / steps as f64;
    let best = powers.iter().cloned().max_by(|a, b| a.0.total_cmp(&b.0))?;
    (avg > 0.0 && best.0 > 4.0 * avg).then_some(best.1)
}

/// Windows of `signal` (a mismatch on the recording's samples, `used` marking the compared
/// ones) and the condition most of them share. With `noise` (the signal is a raw residual),
/// only blocks whose energy exceeds that noise by five standard deviations count.
pub(crate) fn windows(
    t_s: &[f64],
    used: &[bool],
    signal: &[f64],
    cmd: &[Vec<f64>; 2],
    a: usize,
    ts: f64,
    noise: Option<f64>,
) -> (Vec<MismatchWindow>, String) {
    let name = ["x", "y"][a];
    let other = ["x", "y"][1 - a];
    let n = signal.len();
    let block = ((0.05 / ts).round() as usize).max(10);
    let nb = n.div_ceil(block);
    let mut energy = vec![0.0; nb];
    #[allow(clippy::needless_range_loop)] // b also sets the block's sample range
    for b in 0..nb {
        let (lo, hi) = (b * block, ((b + 1) * block).min(n));
        let mut e = 0.0;
        let mut m = 0usize;
        for k in lo..hi {
            if used[k] {
                e += signal[k] * signal[k];
                m += 1;
            }
        }
        energy[b] = match noise {
            Some(s) => {
                let expect = m as f64 * s * s;
                let sd = (2.0 * m as f64).sqrt() * s * s;
                if m > 0 && e - expect > 5.0 * sd {
                    e - expect
                } else {
                    0.0
                }
            }
            None => e,
        };
    }
    let total: f64 = energy.iter().sum();
    if total <= 0.0 {
        return (
            Vec::new(),
            "nowhere: the residual is sensor noise throughout".into(),
        );
    }
    let mut order: Vec<usize> = (0..nb).filter(|&b| energy[b] > 0.0).collect();
    order.sort_by(|&x, &y| energy[y].total_cmp(&energy[x]));
    let mut chosen = vec![false; nb];
    let mut acc = 0.0;
    for &b in &order {
        if acc >= COVER * total {
            break;
        }
        chosen[b] = true;
        acc += energy[b];
    }
    // Merge chosen blocks separated by at most one block.
    let mut spans: Vec<(usize, usize)> = Vec::new();
    for b in (0..nb).filter(|&b| chosen[b]) {
        match spans.last_mut() {
            Some((_, end)) if b <= *end + 2 => *end = b,
            _ => spans.push((b, b)),
        }
    }
    let (va, aa) = derivatives(&cmd[a], ts);
    let (_, ab) = derivatives(&cmd[1 - a], ts);
    let idx: Vec<usize> = (0..n).filter(|&k| used[k]).collect();
    let motion = Motion {
        v_pct80: percentile(
            idx.iter()
                .map(|&k| va[k].abs())
                .filter(|v| *v > 0.5)
                .collect(),
            0.8,
        ),
        a_pct90: percentile(idx.iter().map(|&k| aa[k].abs()).collect(), 0.9),
        pos_pct75: percentile(idx.iter().map(|&k| cmd[a][k].abs()).collect(), 0.75),
    };
    let mut all: Vec<(MismatchWindow, Option<f64>)> = spans
        .iter()
        .map(|&(b0, b1)| {
            let (lo, hi) = (b0 * block, ((b1 + 1) * block).min(n));
            let share = energy[b0..=b1].iter().sum::<f64>() / total;
            let mut tags = Vec::new();
            let mut words = Vec::new();
            // Reversal: the commanded velocity changes sign (ignoring |v| < 1 mm/s), from
            // three blocks before (what rings after it shows late) to one block after.
            let (rlo, rhi) = (lo.saturating_sub(3 * block), (hi + block).min(n));
            let mut sign = 0.0;
            let mut reversal = None;
            for k in rlo..rhi {
                if va[k].abs() > 1.0 {
                    let s = va[k].signum();
                    if sign != 0.0 && s != sign {
                        reversal = Some(cmd[a][k]);
                    }
                    sign = s;
                }
            }
            if let Some(at) = reversal {
                tags.push("velocity_reversal");
                words.push(format!("velocity reversal of {name} at {at:.1} mm"));
            } else {
                // A start or a stop: moving (|v| > 1 mm/s) and at rest (|v| < 0.05 mm/s)
                // both in the same span.
                let (slo, shi) = (rlo, rhi);
                let moving = (slo..shi).any(|k| va[k].abs() > 1.0);
                let resting = (slo..shi).any(|k| va[k].abs() < 0.05);
                if moving && resting {
                    tags.push("start_stop");
                    words.push(format!("{name} starting or stopping"));
                }
            }
            let vmax = (lo..hi).map(|k| va[k].abs()).fold(0.0, f64::max);
            if motion.v_pct80 > 0.0 && vmax >= motion.v_pct80 {
                tags.push("high_speed");
                words.push(format!("high speed (up to {vmax:.0} mm/s)"));
            }
            let amax = (lo..hi).map(|k| aa[k].abs()).fold(0.0, f64::max);
            if motion.a_pct90 > 0.0 && amax >= motion.a_pct90 {
                tags.push("high_acceleration");
                words.push(format!("high acceleration (up to {amax:.0} mm/s²)"));
            }
            let rms = |v: &[f64]| {
                ((lo..hi).map(|k| v[k] * v[k]).sum::<f64>() / (hi - lo).max(1) as f64).sqrt()
            };
            let (own, oth) = (rms(&aa), rms(&ab));
            if oth > 0.0 && oth > 2.0 * own {
                tags.push("other_axis_moving");
                words.push(format!("{other} accelerating while {name} is nearly still"));
            }
            let (pmin, pmax) = (lo..hi).fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), k| {
                (l.min(cmd[a][k]), h.max(cmd[a][k]))
            });
            let pmean = (lo..hi).map(|k| cmd[a][k].abs()).sum::<f64>() / (hi - lo).max(1) as f64;
            if motion.pos_pct75 > 0.0 && pmean > motion.pos_pct75 {
                tags.push("far_from_origin");
            }
            words.push(format!("{name} {pmin:.1}–{pmax:.1} mm"));
            let f = dominant_frequency(&signal[lo..hi], ts);
            if let Some(f) = f {
                tags.push("frequency_band");
                words.push(format!("mismatch oscillating near {f:.0} Hz"));
            }
            (
                MismatchWindow {
                    t_start: t_s[lo],
                    t_end: t_s[hi - 1],
                    residual_share: share,
                    condition: words.join("; "),
                    conditions: tags,
                },
                f,
            )
        })
        .collect();
    all.sort_by(|x, y| y.0.residual_share.total_cmp(&x.0.residual_share));
    let covered: f64 = all.iter().map(|w| w.0.residual_share).sum();
    let weight = |tag: &str| -> f64 {
        all.iter()
            .filter(|w| w.0.conditions.contains(&tag))
            .map(|w| w.0.residual_share)
            .sum::<f64>()
            / covered.max(1e-300)
    };
    let mut phrases = Vec::new();
    for (tag, phrase) in [
        (
            "velocity_reversal",
            format!("at velocity reversals of {name}"),
        ),
        ("high_speed", "at high speed".to_string()),
        ("high_acceleration", "during high acceleration".to_string()),
        ("far_from_origin", format!("far from {name} = 0")),
        ("other_axis_moving", format!("while {other} accelerates")),
    ] {
        let w = weight(tag);
        if w >= SHARED {
            phrases.push(format!("{phrase} ({:.0} %)", 100.0 * w));
        }
    }
    if weight("frequency_band") >= SHARED {
        let mut fs: Vec<(f64, f64)> = all
            .iter()
            .filter_map(|w| w.1.map(|f| (f, w.0.residual_share)))
            .collect();
        fs.sort_by(|x, y| x.0.total_cmp(&y.0));
        let half = fs.iter().map(|p| p.1).sum::<f64>() / 2.0;
        let mut run = 0.0;
        let median = fs
            .iter()
            .find(|p| {
                run += p.1;
                run >= half
            })
            .map(|p| p.0)
            .unwrap_or(0.0);
        phrases.push(format!(
            "in a band near {median:.0} Hz ({:.0} %)",
            100.0 * weight("frequency_band")
        ));
    }
    let count = all.len();
    let shared = if phrases.is_empty() {
        format!(
            "spread over {count} windows with no single shared condition ({:.0} % of the mismatch energy in them)",
            100.0 * covered
        )
    } else {
        format!(
            "{} — {count} windows hold {:.0} % of the mismatch energy",
            phrases.join(", "),
            100.0 * covered
        )
    };
    let listed = all.into_iter().take(MAX_LISTED).map(|w| w.0).collect();
    (listed, shared)
}
