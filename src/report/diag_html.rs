//! The `diagnose --html` page: per axis a summary of the residual before and after the
//! findings, the findings with their parameters and explanations (or the statement that
//! the profile already explains the axis to the sensor noise), the candidates that were
//! turned down, where the mismatch lives, the residual's RMS over the whole recording,
//! and zooms on the largest mismatch windows. Self-contained (inline SVG), readable
//! offline.

use plotters::style::RGBColor;

use super::calib_html::{chart, Line, BLUE, RED};
use crate::diag::{AxisDiagnosis, Diagnosis, Finding, MismatchWindow};
use crate::profile::Effect;

const BLACK: RGBColor = RGBColor(0, 0, 0);
const LIGHT_GREY: RGBColor = RGBColor(0xb4, 0xb4, 0xb4);

/// Most points per line in the overview chart.
const MAX_BLOCKS: usize = 1500;
/// Most points per line in a zoom (min/max pairs beyond that).
const MAX_ZOOM_POINTS: usize = 2000;
/// Shortest block of the overview chart (s).
const MIN_BLOCK_S: f64 = 0.05;
/// Shortest zoom (s).
const MIN_ZOOM_S: f64 = 0.3;

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// `v` with about `digits` significant digits, in plain notation where readable.
fn num(v: f64, digits: i32) -> String {
    if !v.is_finite() {
        return format!("{v}");
    }
    if v == 0.0 {
        return "0".into();
    }
    let mag = v.abs().log10().floor() as i32;
    if !(-4..6).contains(&mag) {
        return format!("{:.*e}", (digits - 1).max(0) as usize, v);
    }
    format!("{:.*}", (digits - 1 - mag).max(0) as usize, v)
}

fn unit(channel: &str) -> &'static str {
    match channel {
        "pos" => "mm",
        _ => "mm/s²",
    }
}

fn channel_name(channel: &str) -> &'static str {
    match channel {
        "pos" => "position",
        _ => "acceleration",
    }
}

/// Decimals for times on a clock with sample rate `hz`.
fn time_decimals(hz: f64) -> usize {
    if hz.is_finite() && hz > 0.0 {
        (hz.log10().ceil() as usize).clamp(1, 6)
    } else {
        3
    }
}

/// The parameters of a finding in plain units.
fn parameters(f: &Finding) -> String {
    match f.as_effect {
        Effect::CoulombFriction { force } => format!("force {} mN", num(force, 3)),
        Effect::QuadraticDrag { coefficient } => {
            format!("coefficient {:.3e} kg/mm", coefficient)
        }
        Effect::CableStiffness { coefficient } => {
            format!("coefficient {:.3e} kg/(mm·s²)", coefficient)
        }
        Effect::Backlash { width } => format!("width {} µm", num(1e3 * width, 3)),
        Effect::SecondMode {
            frequency_hz,
            damping_ratio,
            mass_ratio,
        } => format!(
            "frequency {} Hz, damping ratio {}, modal mass {} % of the axis",
            num(frequency_hz, 4),
            num(damping_ratio, 3),
            num(100.0 * mass_ratio, 3)
        ),
        Effect::StiffnessVariation { slope } => {
            format!("slope {} % per 100 mm", num(1e4 * slope, 3))
        }
        Effect::TimeDelay { seconds } => format!("delay {} ms", num(1e3 * seconds, 3)),
        Effect::AxisCoupling {
            source_axis,
            coefficient,
        } => format!(
            "{} % of {}'s inertial force",
            num(100.0 * coefficient, 3),
            ["x", "y"][source_axis.min(1)]
        ),
    }
}

/// The residual's RMS per block over the compared samples: `(block centre time, rms)`
/// for `measured − sim`, blocks without a compared sample left out.
fn block_rms(a: &AxisDiagnosis, sim: &[f64], block: usize) -> Vec<(f64, f64)> {
    let p = &a.plot;
    let n = p.t_s.len().min(p.measured.len()).min(sim.len());
    let mut out = Vec::with_capacity(n / block.max(1) + 1);
    let mut i = 0;
    while i < n {
        let j = (i + block).min(n);
        let (mut s, mut c) = (0.0, 0usize);
        let compared = (i..j).filter(|&k| p.used.get(k).copied().unwrap_or(true));
        for r in compared.map(|k| p.measured[k] - sim[k]) {
            if r.is_finite() {
                s += r * r;
                c += 1;
            }
        }
        if c > 0 {
            out.push((0.5 * (p.t_s[i] + p.t_s[j - 1]), (s / c as f64).sqrt()));
        }
        i = j;
    }
    out
}

/// Samples `lo..hi` of `v(k)` against `t`: all of them when few enough, otherwise the
/// minimum and maximum of each bucket in time order (the envelope stays visible).
fn window_points(t: &[f64], v: impl Fn(usize) -> f64, lo: usize, hi: usize) -> Vec<(f64, f64)> {
    let hi = hi.min(t.len());
    if lo >= hi {
        return Vec::new();
    }
    let n = hi - lo;
    if n <= MAX_ZOOM_POINTS {
        return (lo..hi).map(|k| (t[k], v(k))).collect();
    }
    let buckets = MAX_ZOOM_POINTS / 2;
    let mut out = Vec::with_capacity(2 * buckets);
    for b in 0..buckets {
        let (s, e) = (lo + b * n / buckets, lo + (b + 1) * n / buckets);
        if s >= e {
            continue;
        }
        let (mut kmin, mut kmax) = (s, s);
        let (mut vmin, mut vmax) = (v(s), v(s));
        for k in s + 1..e {
            let x = v(k);
            if x < vmin {
                (kmin, vmin) = (k, x);
            }
            if x > vmax {
                (kmax, vmax) = (k, x);
            }
        }
        if kmin <= kmax {
            out.push((t[kmin], vmin));
            if kmax != kmin {
                out.push((t[kmax], vmax));
            }
        } else {
            out.push((t[kmax], vmax));
            out.push((t[kmin], vmin));
        }
    }
    out
}

fn summary(d: &Diagnosis, a: &AxisDiagnosis) -> String {
    let u = unit(a.channel);
    let mut h = String::from("<table>\n");
    let row = |k: &str, v: String| format!("<tr><th>{k}</th><td>{v}</td></tr>\n");
    h.push_str(&row(
        "channel",
        format!("{} ({}), in {u}", esc(a.channel), channel_name(a.channel)),
    ));
    let rms = if a.findings.is_empty() {
        format!(
            "<b>{}</b> {u} <span class=\"small\">(profile alone, all compared samples; no finding changes it)</span>",
            num(a.residual_rms_before, 4)
        )
    } else {
        let lower = if a.residual_rms_before > 0.0 {
            format!(
                " ({:.1} % lower)",
                100.0 * (1.0 - a.residual_rms_after / a.residual_rms_before)
            )
        } else {
            String::new()
        };
        format!(
            "{} → <b>{}</b> {u}{lower} <span class=\"small\">(profile alone → with the findings; all compared samples)</span>",
            num(a.residual_rms_before, 4),
            num(a.residual_rms_after, 4)
        )
    };
    h.push_str(&row("residual RMS", rms));
    h.push_str(&row(
        "sensor noise floor",
        format!(
            "{} {u} RMS <span class=\"small\">(estimated from the data alone; a residual at this level is explained)</span>",
            num(a.noise_rms, 4)
        ),
    ));
    h.push_str(&row(
        "sensor bias removed",
        format!("{} {u}", num(a.sensor_bias, 4)),
    ));
    let [cmp, fit, held] = a.samples;
    h.push_str(&row(
        "samples",
        format!(
            "{cmp} compared ({:.1} s at {} Hz), {fit} fitted, {held} held out for validation",
            cmp as f64 / d.sample_rate_hz.max(1e-300),
            num(d.sample_rate_hz, 4)
        ),
    ));
    h.push_str(&row("where the mismatch is", esc(&a.shared_condition)));
    h.push_str("</table>\n");
    h
}

fn findings(a: &AxisDiagnosis) -> String {
    let u = unit(a.channel);
    let mut h = String::from("<h3>Findings</h3>\n");
    if a.findings.is_empty() {
        h.push_str(
            "<p class=\"none\">No finding: the profile explains this axis down to the sensor noise.</p>\n",
        );
    } else {
        h.push_str(&format!(
            "<table>\n<tr><th>#</th><th>effect</th><th>parameters</th><th>held-out RMS before → after ({u})</th>\
             <th>contribution RMS ({u})</th><th>explanation</th></tr>\n"
        ));
        for (i, f) in a.findings.iter().enumerate() {
            h.push_str(&format!(
                "<tr><td>{}</td><td><b>{}</b></td><td>{}</td><td class=\"nw\">{} → {}</td><td>{}<br><span class=\"small\">BIC gain {} nats</span></td><td>{}</td></tr>\n",
                i + 1,
                esc(f.effect),
                esc(&parameters(f)),
                num(f.validation_rms_before, 4),
                num(f.validation_rms_after, 4),
                num(f.contribution_rms, 3),
                num(f.bic_gain, 3),
                esc(&f.explanation)
            ));
        }
        h.push_str("</table>\n");
    }
    if !a.rejected.is_empty() {
        h.push_str("<p class=\"small\">Candidates not taken:</p>\n<ul class=\"small\">\n");
        for r in &a.rejected {
            h.push_str(&format!(
                "<li><b>{}</b>: {}</li>\n",
                esc(r.effect),
                esc(&r.reason)
            ));
        }
        h.push_str("</ul>\n");
    }
    h
}

fn windows_table(a: &AxisDiagnosis, dec: usize) -> String {
    let mut h = String::from("<h3>Mismatch windows</h3>\n");
    if a.mismatch_windows.is_empty() {
        h.push_str("<p>No window: the residual does not concentrate anywhere.</p>\n");
        return h;
    }
    h.push_str(
        "<table>\n<tr><th>#</th><th>time span (s)</th><th>share of the mismatch</th><th>condition</th></tr>\n",
    );
    for (i, w) in a.mismatch_windows.iter().enumerate() {
        h.push_str(&format!(
            "<tr><td>{}</td><td class=\"nw\">{:.dec$}–{:.dec$}</td><td>{:.1} %</td><td>{}</td></tr>\n",
            i + 1,
            w.t_start,
            w.t_end,
            100.0 * w.residual_share,
            esc(&w.condition)
        ));
    }
    h.push_str("</table>\n");
    h
}

fn overview(d: &Diagnosis, a: &AxisDiagnosis) -> String {
    let p = &a.plot;
    let n = p.t_s.len();
    if n == 0 {
        return "<p>No samples to plot.</p>\n".into();
    }
    let ts = 1.0 / d.sample_rate_hz.max(1e-300);
    let block = ((MIN_BLOCK_S / ts).round() as usize)
        .max(n.div_ceil(MAX_BLOCKS))
        .max(1);
    let before = block_rms(a, &p.before, block);
    let after = block_rms(a, &p.after, block);
    let (t0, t1) = (p.t_s[0], p.t_s[n - 1]);
    let mut lines = Vec::new();
    if a.findings.is_empty() {
        lines.push(Line {
            label: "measured − profile (no finding)",
            points: before,
            color: RED,
            width: 2,
        });
    } else {
        lines.push(Line {
            label: "before: measured − profile",
            points: before,
            color: RED,
            width: 2,
        });
        lines.push(Line {
            label: "after: measured − profile with findings",
            points: after,
            color: BLUE,
            width: 2,
        });
    }
    lines.push(Line {
        label: "sensor noise floor",
        points: vec![(t0, a.noise_rms), (t1, a.noise_rms)],
        color: BLACK,
        width: 2,
    });
    let spans: Vec<(f64, f64)> = a
        .mismatch_windows
        .iter()
        .map(|w| (w.t_start, w.t_end))
        .collect();
    let title = format!(
        "axis {}: residual RMS per {} ms block",
        a.axis,
        num(1e3 * block as f64 * ts, 3)
    );
    let svg = chart(&title, "s", unit(a.channel), &lines, &[], &spans);
    let mut h = String::new();
    h.push_str(&format!(
        "<h3>Residual over the recording</h3>\n<p class=\"small\">The RMS of measured − simulated over each block of compared samples{}; \
         the black line is the sensor noise floor{}.</p>\n",
        if a.findings.is_empty() {
            ""
        } else {
            ", with the profile alone (red) and with the findings (blue)"
        },
        if spans.is_empty() {
            ""
        } else {
            "; the mismatch windows are shaded"
        }
    ));
    h.push_str(&figure(svg));
    h
}

fn figure(svg: String) -> String {
    if svg.is_empty() {
        "<p>Nothing to plot.</p>\n".into()
    } else {
        format!("<div class=\"fig\">{svg}</div>\n")
    }
}

fn zoom(a: &AxisDiagnosis, w: &MismatchWindow, rank: usize, dec: usize) -> String {
    let p = &a.plot;
    let n = p
        .t_s
        .len()
        .min(p.measured.len())
        .min(p.before.len())
        .min(p.after.len());
    if n == 0 {
        return String::new();
    }
    let width = (w.t_end - w.t_start).max(0.0);
    let span = (2.0 * width).max(MIN_ZOOM_S);
    let centre = 0.5 * (w.t_start + w.t_end);
    let (z0, z1) = (centre - 0.5 * span, centre + 0.5 * span);
    let t = &p.t_s[..n];
    let lo = t.partition_point(|&x| x < z0);
    let hi = t.partition_point(|&x| x <= z1);
    let u = unit(a.channel);
    let spans = [(w.t_start, w.t_end)];
    let found = !a.findings.is_empty();
    let mut lines = vec![Line {
        label: "measured",
        points: window_points(t, |k| p.measured[k], lo, hi),
        color: LIGHT_GREY,
        width: 6,
    }];
    lines.push(Line {
        label: if found {
            "simulated before (profile)"
        } else {
            "simulated (profile)"
        },
        points: window_points(t, |k| p.before[k], lo, hi),
        color: RED,
        width: 2,
    });
    if found {
        lines.push(Line {
            label: "simulated after (with findings)",
            points: window_points(t, |k| p.after[k], lo, hi),
            color: BLUE,
            width: 2,
        });
    }
    let title = format!(
        "axis {}: window {rank}, {:.dec$}–{:.dec$} s ({:.1} % of the mismatch)",
        a.axis,
        w.t_start,
        w.t_end,
        100.0 * w.residual_share
    );
    let mut h = format!(
        "<h3>Window {rank}: {:.dec$}–{:.dec$} s</h3>\n<p class=\"small\">{} — shown with context ({:.dec$}–{:.dec$} s, {} raw samples), the window shaded.</p>\n",
        w.t_start,
        w.t_end,
        esc(&w.condition),
        z0,
        z1,
        hi.saturating_sub(lo),
    );
    h.push_str(&figure(chart(&title, "s", u, &lines, &[], &spans)));
    // The residuals in the same window: what the findings change is often small beside
    // the signal itself.
    let mut rlines = vec![Line {
        label: if found {
            "before: measured − profile"
        } else {
            "measured − profile"
        },
        points: window_points(t, |k| p.measured[k] - p.before[k], lo, hi),
        color: RED,
        width: 2,
    }];
    if found {
        rlines.push(Line {
            label: "after: measured − profile with findings",
            points: window_points(t, |k| p.measured[k] - p.after[k], lo, hi),
            color: BLUE,
            width: 1,
        });
    }
    let rtitle = format!("axis {}: window {rank}, residual", a.axis);
    h.push_str(&figure(chart(&rtitle, "s", u, &rlines, &[], &spans)));
    h
}

fn axis_section(d: &Diagnosis, a: &AxisDiagnosis) -> String {
    let dec = time_decimals(d.sample_rate_hz);
    let mut h = format!(
        "<h2>Axis {} — {} finding{}</h2>\n",
        esc(a.axis),
        a.findings.len(),
        if a.findings.len() == 1 { "" } else { "s" }
    );
    h.push_str(&summary(d, a));
    h.push_str(&findings(a));
    h.push_str(&windows_table(a, dec));
    h.push_str(&overview(d, a));
    let mut order: Vec<&MismatchWindow> = a.mismatch_windows.iter().collect();
    order.sort_by(|x, y| y.residual_share.total_cmp(&x.residual_share));
    for (i, w) in order.iter().take(2).enumerate() {
        h.push_str(&zoom(a, w, i + 1, dec));
    }
    h
}

/// The whole page.
pub fn page(d: &Diagnosis) -> String {
    let mut h = String::from(
        "<!doctype html><html><head><meta charset=\"utf-8\"><title>hfbf-gcode diagnosis</title>\
         <style>body{font-family:sans-serif;max-width:960px;margin:auto}table{border-collapse:collapse;margin:6px 0}\
         th,td{border:1px solid #ccc;padding:4px 8px;text-align:left;vertical-align:top}th{background:#f4f4f4}\
         .small{font-size:85%;color:#555}.none{font-weight:bold;color:#2c7a2c}.fig svg{max-width:100%;height:auto}.nw{white-space:nowrap}</style>\
         </head><body>\n",
    );
    let dec = time_decimals(d.sample_rate_hz);
    let n = d.axes.iter().map(|a| a.plot.t_s.len()).max().unwrap_or(0);
    h.push_str(&format!(
        "<h1>Model-mismatch diagnosis</h1>\n<p>Recording <code>{}</code>; command from {}; {} Hz from {:.dec$} s ({:.1} s). \
         Each axis' measured channel is compared with the profile's virtual printer driven by the same command; \
         where the residual exceeds the sensor noise, effects of the vocabulary are fitted as explanations and \
         kept only when they improve held-out samples.</p>\n",
        esc(&d.recording),
        esc(&d.command),
        num(d.sample_rate_hz, 4),
        d.t_start_s,
        n as f64 / d.sample_rate_hz.max(1e-300)
    ));
    for a in &d.axes {
        h.push_str(&axis_section(d, a));
    }
    h.push_str("</body></html>\n");
    h
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diag::{PlotSignals, Rejected};

    fn axis(findings: bool) -> AxisDiagnosis {
        let n = 3000;
        let ts = 1e-3;
        let t_s: Vec<f64> = (0..n).map(|k| k as f64 * ts).collect();
        let measured: Vec<f64> = t_s
            .iter()
            .map(|t| 1000.0 * (40.0 * t).sin() + 30.0 * (313.0 * t).sin())
            .collect();
        let before: Vec<f64> = t_s.iter().map(|t| 1000.0 * (40.0 * t).sin()).collect();
        let after: Vec<f64> = measured.iter().map(|m| m - 1.0).collect();
        AxisDiagnosis {
            axis: "x",
            channel: "acc",
            residual_rms_before: 21.2,
            residual_rms_after: if findings { 10.1 } else { 21.2 },
            noise_rms: 10.0,
            sensor_bias: 0.5,
            mismatch_windows: if findings {
                vec![
                    MismatchWindow {
                        t_start: 1.2,
                        t_end: 1.25,
                        residual_share: 0.12,
                        condition: "velocity reversal of x at 10.0 mm <&>".into(),
                        conditions: vec!["velocity_reversal"],
                    },
                    MismatchWindow {
                        t_start: 2.0,
                        t_end: 2.1,
                        residual_share: 0.08,
                        condition: "high speed (up to 300 mm/s)".into(),
                        conditions: vec!["high_speed"],
                    },
                ]
            } else {
                Vec::new()
            },
            shared_condition: "at velocity reversals of x (60 %)".into(),
            findings: if findings {
                vec![Finding {
                    effect: "coulomb_friction",
                    parameters: serde_json::json!({ "force": 50.0 }),
                    residual_rms_after: 10.1,
                    validation_rms_before: 21.0,
                    validation_rms_after: 10.2,
                    explanation: "Coulomb friction of 50 mN opposes every motion of x.".into(),
                    contribution_rms: 18.0,
                    bic_gain: 420.0,
                    as_effect: Effect::CoulombFriction { force: 50.0 },
                }]
            } else {
                Vec::new()
            },
            rejected: vec![Rejected {
                effect: "backlash",
                reason: "not supported by the information criterion (BIC gain -8.8)".into(),
            }],
            samples: [n, 2250, 750],
            plot: PlotSignals {
                used: vec![true; n],
                t_s,
                measured,
                before,
                after,
            },
        }
    }

    fn diagnosis(findings: bool) -> Diagnosis {
        Diagnosis {
            recording: "rec<1>.csv".into(),
            command: "the recording's cmd columns".into(),
            sample_rate_hz: 1000.0,
            t_start_s: 0.0,
            axes: vec![axis(findings)],
        }
    }

    #[test]
    fn page_shows_findings_windows_and_charts() {
        let h = page(&diagnosis(true));
        assert!(h.starts_with("<!doctype html>"));
        assert!(h.contains("<svg"));
        // Overview, and signal + residual zooms of the two windows.
        assert_eq!(h.matches("<svg").count(), 5);
        assert!(h.contains("coulomb_friction"));
        assert!(h.contains("force 50.0 mN"));
        assert!(h.contains("21.00 → 10.20"));
        assert!(h.contains("1.200–1.250"));
        assert!(h.contains("12.0 %"));
        assert!(h.contains("backlash"));
        // The shaded windows: translucent filled rectangles.
        assert!(h.contains("<rect") && h.contains("opacity=\"0.18\""));
        assert!(h.contains("simulated before (profile)"));
        assert!(h.contains("simulated after (with findings)"));
        // Text is escaped.
        assert!(h.contains("rec&lt;1&gt;.csv"));
        assert!(h.contains("10.0 mm &lt;&amp;&gt;"));
        assert!(!h.contains("rec<1>"));
    }

    #[test]
    fn page_without_findings_says_so() {
        let h = page(&diagnosis(false));
        assert!(h.contains("<svg"));
        assert!(h.contains("No finding: the profile explains this axis down to the sensor noise"));
        assert!(!h.contains("simulated after"));
        assert_eq!(h.matches("<svg").count(), 1);
    }

    #[test]
    fn plots_stay_small_for_long_recordings() {
        let n = 600_000;
        let mut d = diagnosis(true);
        let a = &mut d.axes[0];
        a.plot.t_s = (0..n).map(|k| k as f64 * 1e-3).collect();
        a.plot.measured = a.plot.t_s.iter().map(|t| (3.0 * t).sin()).collect();
        a.plot.before = vec![0.0; n];
        a.plot.after = a.plot.measured.clone();
        a.plot.used = vec![true; n];
        a.mismatch_windows[0].t_start = 100.0;
        a.mismatch_windows[0].t_end = 160.0;
        let h = page(&d);
        assert!(h.len() < 2_000_000, "{} bytes", h.len());
        for w in window_points_counts(&d.axes[0]) {
            assert!(w <= MAX_ZOOM_POINTS, "{w}");
        }
    }

    fn window_points_counts(a: &AxisDiagnosis) -> Vec<usize> {
        a.mismatch_windows
            .iter()
            .map(|w| {
                let t = &a.plot.t_s;
                let lo = t.partition_point(|&x| x < w.t_start);
                let hi = t.partition_point(|&x| x <= w.t_end);
                window_points(t, |k| a.plot.measured[k], lo, hi).len()
            })
            .collect()
    }

    #[test]
    fn numbers_read_well() {
        assert_eq!(num(83.80469, 4), "83.80");
        assert_eq!(num(0.0012345, 3), "0.00123");
        assert_eq!(num(0.0, 3), "0");
        assert_eq!(num(12345.6, 3), "12346");
        assert_eq!(num(-0.05664, 4), "-0.05664");
    }
}
