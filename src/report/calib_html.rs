//! The `calibrate fit --html` page: per axis the fitted values with their intervals, the
//! measured and model frequency response (gain, phase, coherence), Klipper's PSD with its
//! peak beside the fitted resonance, and the residual over time. Self-contained (inline
//! SVG), readable offline.

use plotters::prelude::*;

use crate::calib::run::{AxisReport, FitReport};

pub(crate) const BLUE: RGBColor = RGBColor(0x1f, 0x77, 0xb4);
pub(crate) const RED: RGBColor = RGBColor(0xd6, 0x27, 0x28);
pub(crate) const GREEN: RGBColor = RGBColor(0x2c, 0xa0, 0x2c);
pub(crate) const ORANGE: RGBColor = RGBColor(0xff, 0x7f, 0x0e);

/// One labelled line of a [`chart`].
pub(crate) struct Line<'a> {
    pub(crate) label: &'a str,
    pub(crate) points: Vec<(f64, f64)>,
    pub(crate) color: RGBColor,
    /// Stroke width (px).
    pub(crate) width: u32,
}

/// An SVG line chart (900 × 300) of `lines`, with labelled vertical markers `vlines` and
/// light shaded x spans `spans` (x0, x1) behind the lines. The legend goes to the corner
/// where it hides the least, with room made above the data when every corner is taken.
/// Empty when nothing is finite.
pub(crate) fn chart(
    title: &str,
    x_desc: &str,
    y_desc: &str,
    lines: &[Line],
    vlines: &[(f64, &str, RGBColor)],
    spans: &[(f64, f64)],
) -> String {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (900, 300)).into_drawing_area();
        let _ = root.fill(&WHITE);
        let pts = lines.iter().flat_map(|l| l.points.iter());
        let (mut x0, mut x1, mut y0, mut y1) = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for &(x, y) in pts {
            if x.is_finite() && y.is_finite() {
                x0 = x0.min(x);
                x1 = x1.max(x);
                y0 = y0.min(y);
                y1 = y1.max(y);
            }
        }
        if !x0.is_finite() {
            return String::new();
        }
        if x1 <= x0 {
            x1 = x0 + 1.0;
        }
        let pad = ((y1 - y0) * 0.05).max(1e-9);
        let (ylo, mut yhi) = (y0 - pad, y1 + pad);
        let (position, headroom) = legend_place(lines, vlines, (x0, x1), (ylo, yhi));
        yhi += headroom * (yhi - ylo);
        let Ok(mut c) = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(70)
            .build_cartesian_2d(x0..x1, ylo..yhi)
        else {
            return String::new();
        };
        let _ = c.configure_mesh().x_desc(x_desc).y_desc(y_desc).draw();
        // Spans narrower than ~3 px are widened so that they stay visible.
        let min_w = (x1 - x0) * 0.004;
        let _ = c.draw_series(spans.iter().filter_map(|&(a, b)| {
            let (a, b) = (a.min(b), a.max(b));
            let grow = ((min_w - (b - a)) / 2.0).max(0.0);
            let (a, b) = ((a - grow).max(x0), (b + grow).min(x1));
            (b > a).then(|| Rectangle::new([(a, ylo), (b, yhi)], ORANGE.mix(0.18).filled()))
        }));
        for l in lines {
            let (color, width) = (l.color, l.width);
            if let Ok(s) = c.draw_series(LineSeries::new(
                l.points.iter().cloned(),
                color.stroke_width(width),
            )) {
                s.label(l.label).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(width))
                });
            }
        }
        for &(x, label, color) in vlines {
            if let Ok(s) = c.draw_series(LineSeries::new(
                vec![(x, ylo), (x, yhi)],
                color.stroke_width(1),
            )) {
                s.label(label)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
            }
        }
        let _ = c
            .configure_series_labels()
            .position(position)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw();
        let _ = root.present();
    }
    svg
}

/// Where the legend of a [`chart`] goes: the corner of the plotting area (about 810 × 220
/// px) where its box covers the fewest drawn points, and how much to raise the top of the
/// y range (as a fraction of it) when even that corner is crowded.
fn legend_place(
    lines: &[Line],
    vlines: &[(f64, &str, RGBColor)],
    (x0, x1): (f64, f64),
    (y0, y1): (f64, f64),
) -> (SeriesLabelPosition, f64) {
    let labels: Vec<&str> = lines
        .iter()
        .map(|l| l.label)
        .chain(vlines.iter().map(|v| v.1))
        .collect();
    let font = ("sans-serif", 12).into_font();
    let text_w = labels
        .iter()
        .map(|s| {
            font.box_size(s)
                .map(|b| b.0 as f64)
                .unwrap_or(7.0 * s.chars().count() as f64)
        })
        .fold(0.0, f64::max);
    // The legend box as plotters lays it out: 30 px of sample line, 10 px margins, 5 px
    // from the area's edge.
    let (aw, ah) = (810.0, 220.0);
    let (w, h) = (text_w + 50.0, 15.0 * labels.len() as f64 + 20.0);
    let corners = [
        (SeriesLabelPosition::UpperRight, aw - w - 5.0, 5.0),
        (SeriesLabelPosition::UpperLeft, 5.0, 5.0),
        (SeriesLabelPosition::LowerRight, aw - w - 5.0, ah - h - 5.0),
        (SeriesLabelPosition::LowerLeft, 5.0, ah - h - 5.0),
    ];
    let to_px = |p: &(f64, f64)| {
        (
            (p.0 - x0) / (x1 - x0) * aw,
            (1.0 - (p.1 - y0) / (y1 - y0)) * ah,
        )
    };
    let mut hits = [0usize; 4];
    let mut count = |(px, py): (f64, f64)| {
        for (k, &(_, bx, by)) in corners.iter().enumerate() {
            if px >= bx && px <= bx + w && py >= by && py <= by + h {
                hits[k] += 1;
            }
        }
    };
    for l in lines {
        let pts: Vec<(f64, f64)> = l
            .points
            .iter()
            .filter(|p| p.0.is_finite() && p.1.is_finite())
            .map(to_px)
            .collect();
        for (i, &p) in pts.iter().enumerate() {
            count(p);
            // Segments are followed every few pixels, so that long ones count too.
            if let Some(&q) = pts.get(i + 1) {
                let steps = ((q.0 - p.0).abs().max((q.1 - p.1).abs()) / 4.0).min(400.0) as usize;
                for s in 1..steps {
                    let f = s as f64 / steps as f64;
                    count((p.0 + (q.0 - p.0) * f, p.1 + (q.1 - p.1) * f));
                }
            }
        }
    }
    for &(x, _, _) in vlines {
        let px = to_px(&(x, y0)).0;
        for (k, &(_, bx, _)) in corners.iter().enumerate() {
            if px >= bx && px <= bx + w {
                hits[k] += 1000;
            }
        }
    }
    let best = (0..4).min_by_key(|&k| hits[k]).unwrap_or(0);
    if hits[best] > 3 && h + 10.0 < 0.4 * ah {
        // Raise the top so that the data stays below the legend box.
        let frac = (h + 10.0) / (ah - h - 10.0);
        let pos = if hits[0] <= hits[1] || hits[1] >= 1000 {
            SeriesLabelPosition::UpperRight
        } else {
            SeriesLabelPosition::UpperLeft
        };
        return (pos, frac);
    }
    let pos = corners
        .into_iter()
        .nth(best)
        .map_or(SeriesLabelPosition::UpperRight, |c| c.0);
    (pos, 0.0)
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

fn axis_section(a: &AxisReport) -> String {
    let mut h = String::new();
    h.push_str(&format!("<h2>Axis {}</h2>\n<table>\n", a.axis));
    let row = |k: &str, v: String| format!("<tr><th>{k}</th><td>{v}</td></tr>\n");
    h.push_str(&row(
        "natural frequency",
        format!(
            "{:.3} Hz ± {:.2e} (95 %: {:.4}–{:.4})",
            a.frequency_hz,
            a.frequency_se_hz,
            a.frequency_interval_hz[0],
            a.frequency_interval_hz[1]
        ),
    ));
    h.push_str(&row(
        "damping ratio",
        format!(
            "{:.4} ± {:.2e} (95 %: {:.5}–{:.5})",
            a.damping_ratio,
            a.damping_ratio_se,
            a.damping_ratio_interval[0],
            a.damping_ratio_interval[1]
        ),
    ));
    h.push_str(&row(
        "with the base mass",
        format!(
            "c = {:.2} kg/s, k = {:.0} kg/s²; Coulomb friction {:.0} mN",
            a.damping_kg_s, a.stiffness_kg_s2, a.friction_mn
        ),
    ));
    h.push_str(&row(
        "fit quality",
        format!(
            "{:.3} % of the variance accounted for, residual RMS {:.3} ({}), sensor gain {:.4}, bias {:.2}",
            a.variance_accounted_pct, a.residual_rms, a.channel, a.fit.sensor_gain, a.fit.sensor_bias
        ),
    ));
    h.push_str(&row(
        "Klipper's method",
        match (a.klipper_psd_peak_hz, a.half_power_damping_ratio) {
            (Some(f), Some(z)) => format!("PSD peak {f:.1} Hz; half-power damping {z:.3}"),
            (Some(f), None) => format!("PSD peak {f:.1} Hz"),
            _ => "no peak".into(),
        },
    ));
    if let Some(t) = &a.klipper_shaper {
        let r = &t.recommended;
        let others: Vec<String> = t
            .shapers
            .iter()
            .map(|s| {
                format!(
                    "{} {:.1} Hz ({:.1} %, {:.3} mm)",
                    s.shaper, s.frequency_hz, s.vibrations_pct, s.smoothing_mm
                )
            })
            .collect();
        h.push_str(&row(
            "Klipper's shaper pick",
            format!(
                "<b>{} at {:.1} Hz</b> (vibrations {:.1} %, smoothing {:.3} mm, max_accel ≤ {:.0} mm/s²); each shaper at its best: {}",
                r.shaper,
                r.frequency_hz,
                r.vibrations_pct,
                r.smoothing_mm,
                (r.max_accel_mm_s2 / 100.0).round() * 100.0,
                esc(&others.join(", "))
            ),
        ));
    }
    let offset_se = if a.clock.offset_se_s > 0.0 {
        format!(" ± {:.1} µs", a.clock.offset_se_s * 1e6)
    } else {
        String::new()
    };
    h.push_str(&row(
        "clock",
        format!(
            "starts at {:.6} s, {:.1} Hz, jitter {:.1} µs RMS; command t = 0 at {:.6} s{offset_se}",
            a.clock.t_start_s,
            a.clock.sample_rate_hz,
            a.clock.jitter_rms_s * 1e6,
            a.clock.offset_s
        ),
    ));
    if let Some(o) = &a.orientation {
        h.push_str(&row(
            "sensor orientation",
            format!(
                "gravity along ({:.3}, {:.3}, {:.3}) of the sensor ({:.0} mm/s²); axis {} along ({:.3}, {:.3}, {:.3}) ({:.1} % of the motion)",
                o.gravity_dir[0], o.gravity_dir[1], o.gravity_dir[2], o.gravity_mm_s2, a.axis,
                o.axis_dir[0], o.axis_dir[1], o.axis_dir[2], o.axis_variance_pct
            ),
        ));
    }
    h.push_str(&row("command", esc(&a.command)));
    h.push_str(&row("method", esc(&a.method)));
    h.push_str(&row("not determined", esc(&a.undetermined.join("; "))));
    h.push_str("</table>\n");
    let fr = &a.frequency_response;
    let db = |g: f64| 20.0 * g.max(1e-12).log10();
    h.push_str(&chart(
        "gain (measured H1 vs fitted model)",
        "Hz",
        "dB",
        &[
            Line {
                label: "measured",
                points: fr.iter().map(|p| (p.frequency_hz, db(p.gain))).collect(),
                color: BLUE,
                width: 2,
            },
            Line {
                label: "model",
                points: fr
                    .iter()
                    .map(|p| (p.frequency_hz, db(p.model_gain)))
                    .collect(),
                color: RED,
                width: 2,
            },
        ],
        &[(a.frequency_hz, "fitted f_n", GREEN)],
        &[],
    ));
    h.push_str(&chart(
        "phase",
        "Hz",
        "degrees",
        &[
            Line {
                label: "measured",
                points: fr.iter().map(|p| (p.frequency_hz, p.phase_deg)).collect(),
                color: BLUE,
                width: 2,
            },
            Line {
                label: "model",
                points: fr
                    .iter()
                    .map(|p| (p.frequency_hz, p.model_phase_deg))
                    .collect(),
                color: RED,
                width: 2,
            },
        ],
        &[(a.frequency_hz, "fitted f_n", GREEN)],
        &[],
    ));
    h.push_str(&chart(
        "coherence",
        "Hz",
        "γ²",
        &[Line {
            label: "coherence",
            points: fr.iter().map(|p| (p.frequency_hz, p.coherence)).collect(),
            color: BLUE,
            width: 2,
        }],
        &[],
        &[],
    ));
    let mut v = vec![(a.frequency_hz, "fitted f_n", GREEN)];
    if let Some(k) = a.klipper_psd_peak_hz {
        v.push((k, "Klipper's PSD peak", ORANGE));
    }
    h.push_str(&chart(
        "power spectral density (Klipper's method)",
        "Hz",
        "PSD",
        &[Line {
            label: "PSD",
            points: a.psd.iter().map(|p| (p[0], p[1])).collect(),
            color: BLUE,
            width: 2,
        }],
        &v,
        &[],
    ));
    h.push_str(&chart(
        "residual over time (measured − model)",
        "s",
        a.channel,
        &[Line {
            label: "residual",
            points: a.residual.iter().map(|p| (p[0], p[1])).collect(),
            color: BLUE,
            width: 2,
        }],
        &[],
        &[],
    ));
    h
}

/// The whole page.
pub fn page(r: &FitReport) -> String {
    let mut h = String::from(
        "<!doctype html><html><head><meta charset=\"utf-8\"><title>hfbf-gcode calibration</title>\
         <style>body{font-family:sans-serif;max-width:960px;margin:auto}table{border-collapse:collapse}\
         th,td{border:1px solid #ccc;padding:4px 8px;text-align:left;vertical-align:top}th{background:#f4f4f4}</style>\
         </head><body>\n",
    );
    h.push_str(&format!(
        "<h1>Calibration fit</h1><p>Recording <code>{}</code> ({} format).</p>\n",
        esc(&r.recording),
        r.format
    ));
    for a in &r.axes {
        h.push_str(&axis_section(a));
    }
    h.push_str("</body></html>\n");
    h
}
