//! The HTML report: one self-contained file (inline SVG drawn with plotters, inline CSS,
//! no scripts, no network) with what a user looks at first — the error before and after
//! over time per axis, the worst layer's path coloured by error, the error spectrum — and
//! the tables of the JSON report.

use std::fmt::Write as _;

use plotters::prelude::*;

use super::sim::{ErrorStats, RunReport};

/// What the page shows besides the two runs.
pub struct HtmlInput<'a> {
    /// Input file name.
    pub file: &'a str,
    /// Controller name.
    pub controller: &'a str,
    /// Profile name.
    pub profile: &'a str,
    /// Unshaped run.
    pub original: &'a RunReport,
    /// Shaped run.
    pub shaped: &'a RunReport,
    /// Segment statistics as `(label, value)` rows.
    pub segments: Vec<(String, String)>,
    /// Other controllers (and the firmware's own shaper): name, duration, x, y, plane,
    /// contour error while printing.
    pub compare: Vec<(
        String,
        f64,
        ErrorStats,
        ErrorStats,
        ErrorStats,
        super::contour::ContourStats,
    )>,
    /// Sample time (s).
    pub ts_s: f64,
    /// The peer: the original with the firmware's own input shaper, its settings in words
    /// and its run.
    pub peer: Option<(String, &'a RunReport)>,
    /// Where the static offset the shaped command holds comes from, in words.
    pub static_source: &'a str,
}

const BLUE: RGBColor = RGBColor(0x1f, 0x77, 0xb4);
const RED: RGBColor = RGBColor(0xd6, 0x27, 0x28);

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// The whole page.
pub fn report_html(inp: &HtmlInput) -> Result<String, String> {
    let mut h = String::with_capacity(1 << 20);
    let title = format!("hfbf-gcode report — {}", inp.file);
    let _ = writeln!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{}</title>\n<style>{}</style></head><body>",
        esc(&title),
        CSS
    );
    let (o, s) = (inp.original, inp.shaped);
    let _ = writeln!(
        h,
        "<h1>{}</h1><p class=\"sub\">controller <b>{}</b> · profile <b>{}</b> · simulated on the virtual printer: the original as the printer would run it unshaped, and the shaped file read back, re-planned and run</p>",
        esc(inp.file),
        esc(inp.controller),
        esc(inp.profile)
    );
    // Headline numbers.
    let pct = |a: f64, b: f64| if a > 0.0 { 100.0 * (1.0 - b / a) } else { 0.0 };
    let time_card = format!(
        "<div class=\"card\"><div class=\"k\">print time</div><div class=\"v\">{} → {}</div><div class=\"d\">{:+.2} %</div></div>",
        hms(o.duration_s),
        hms(s.duration_s),
        100.0 * (s.duration_s / o.duration_s.max(1e-9) - 1.0)
    );
    let peer_card = inp.peer.as_ref().map_or(String::new(), |(_, p)| {
        let ratio = s.contour.rms_um / p.contour.rms_um.max(1e-12);
        format!(
            "<div class=\"card\"><div class=\"k\">contour error while printing, against the firmware's own shaper</div><div class=\"v\">{:.2} vs {:.2} µm</div><div class=\"d\">{ratio:.2}× the firmware's (RMS; p99 {:.1} vs {:.1} µm)</div></div>",
            s.contour.rms_um, p.contour.rms_um, s.contour.p99_um, p.contour.p99_um
        )
    });
    let _ = writeln!(
        h,
        "<div class=\"cards\">{peer_card}{}{}{}{time_card}</div>",
        card(
            "RMS error while printing",
            o.printing.rms_error_um,
            s.printing.rms_error_um,
            pct(o.printing.rms_error_um, s.printing.rms_error_um)
        ),
        card(
            "RMS error x",
            o.axes.x.rms_error_um,
            s.axes.x.rms_error_um,
            pct(o.axes.x.rms_error_um, s.axes.x.rms_error_um)
        ),
        card(
            "RMS error y",
            o.axes.y.rms_error_um,
            s.axes.y.rms_error_um,
            pct(o.axes.y.rms_error_um, s.axes.y.rms_error_um)
        ),
    );
    h.push_str("<h2>Tracking error over time</h2>\n");
    h.push_str(&time_svg(o, s)?);
    if let Some((layer, path)) = &s.plots.worst_layer {
        let _ = writeln!(
            h,
            "<h2>Worst layer (shaped): layer {layer}, RMS {:.2} µm while printing</h2>",
            s.plots.worst_layer_rms_um
        );
        h.push_str(&layer_svg(path)?);
    }
    h.push_str("<h2>Error spectrum (while printing)</h2>\n");
    h.push_str(&spectrum_svg(o, s, inp.ts_s)?);
    h.push_str("<h2>Errors</h2>\n<table><tr><th></th><th>original RMS</th><th>original max</th><th>shaped RMS</th><th>shaped max</th></tr>\n");
    for (name, a, b) in [
        ("x", o.axes.x.total(), s.axes.x.total()),
        ("y", o.axes.y.total(), s.axes.y.total()),
        ("plane", o.plane, s.plane),
        ("while printing", o.printing, s.printing),
    ] {
        row(&mut h, name, a, b);
    }
    h.push_str("</table>\n<h2>Contour error while printing: what shows on a wall</h2>\n<p>Distance from the simulated nozzle to the planned path (along-path lag does not count), while extruding. The peer is the original file with the firmware's own input shaper on, what the printer prints today.</p>\n<table><tr><th>run</th><th>RMS (µm)</th><th>99th percentile (µm)</th><th>max (µm)</th></tr>\n");
    let mut runs = vec![("original, unshaped".to_string(), &o.contour)];
    if let Some((what, p)) = &inp.peer {
        runs.push((
            format!("original with the firmware's shaper ({what})"),
            &p.contour,
        ));
    }
    runs.push(("shaped file".to_string(), &s.contour));
    for (name, c) in runs {
        let _ = writeln!(
            h,
            "<tr><td>{}</td><td>{:.2}</td><td>{:.1}</td><td>{:.1}</td></tr>",
            esc(&name),
            c.rms_um,
            c.p99_um,
            c.max_um
        );
    }
    let _ = write!(h, "</table>\n<h2>Static offset and vibration, per axis</h2>\n<p>Each error split by two moving averages of two periods of the slowest mode: the static part (offsets against cable, friction and drag forces, slow lag) and the vibration part (the rest). The static offset compensated is the shaped command's departure from the path, filtered the same way; it comes from {}.</p>\n<table><tr><th></th><th>original static RMS / max</th><th>original vibration RMS / max</th><th>shaped static RMS / max</th><th>shaped vibration RMS / max</th><th>static offset compensated RMS / max</th></tr>\n", esc(inp.static_source));
    for (name, a, b) in [("x", &o.axes.x, &s.axes.x), ("y", &o.axes.y, &s.axes.y)] {
        let pair = |e: ErrorStats| format!("{:.2} / {:.1}", e.rms_error_um, e.max_error_um);
        let offset = b.static_offset.map_or("—".to_string(), |c| {
            format!("{:.2} / {:.1}", c.rms_um, c.max_um)
        });
        let _ = writeln!(
            h,
            "<tr><td>{name}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{offset}</td></tr>",
            pair(a.static_error),
            pair(a.vibration_error),
            pair(b.static_error),
            pair(b.vibration_error),
        );
    }
    h.push_str("</table>\n<h2>Per feature (plane error)</h2>\n<table><tr><th>feature</th><th>original RMS</th><th>original max</th><th>shaped RMS</th><th>shaped max</th></tr>\n");
    for (name, b) in &s.features {
        let a = o.features.get(name).copied().unwrap_or_default();
        row(&mut h, name, a, *b);
    }
    h.push_str("</table>\n<h2>Worst places while printing (shaped)</h2>\n<table><tr><th>G-code line</th><th>time</th><th>x (mm)</th><th>y (mm)</th><th>error (µm)</th></tr>\n");
    for w in &s.worst {
        let _ = writeln!(
            h,
            "<tr><td>{}</td><td>{}</td><td>{:.3}</td><td>{:.3}</td><td>{:.1}</td></tr>",
            w.line,
            hms(w.t_s),
            w.x_mm,
            w.y_mm,
            w.error_um
        );
    }
    h.push_str("</table>\n");
    let mut layers: Vec<_> = s.layers.iter().collect();
    layers.sort_by(|a, b| b.plane.rms_error_um.total_cmp(&a.plane.rms_error_um));
    h.push_str("<h2>Layers with the largest error while printing (shaped)</h2>\n<table><tr><th>layer</th><th>z (mm)</th><th>RMS (µm)</th><th>max (µm)</th></tr>\n");
    for l in layers.iter().take(10) {
        let _ = writeln!(
            h,
            "<tr><td>{}</td><td>{:.3}</td><td>{:.2}</td><td>{:.1}</td></tr>",
            l.layer, l.z_mm, l.plane.rms_error_um, l.plane.max_error_um
        );
    }
    h.push_str("</table>\n");
    if !inp.compare.is_empty() {
        h.push_str("<h2>Other controllers on this file</h2>\n<table><tr><th>controller</th><th>print time</th><th>x RMS</th><th>y RMS</th><th>plane RMS</th><th>plane max</th><th>contour RMS while printing</th><th>contour p99</th></tr>\n");
        for (name, d, x, y, p, c) in &inp.compare {
            let _ = writeln!(
                h,
                "<tr><td>{}</td><td>{}</td><td>{:.2}</td><td>{:.2}</td><td>{:.2}</td><td>{:.1}</td><td>{:.2}</td><td>{:.1}</td></tr>",
                esc(name),
                hms(*d),
                x.rms_error_um,
                y.rms_error_um,
                p.rms_error_um,
                p.max_error_um,
                c.rms_um,
                c.p99_um
            );
        }
        h.push_str("</table>\n");
    }
    h.push_str("<h2>Shaped G-code</h2>\n<table>\n");
    for (k, v) in &inp.segments {
        let _ = writeln!(h, "<tr><td>{}</td><td>{}</td></tr>", esc(k), esc(v));
    }
    h.push_str("</table>\n<p class=\"sub\">All figures are simulated; reproduce with the same command. Errors in µm.</p>\n</body></html>\n");
    Ok(h)
}

const CSS: &str = "body{font-family:system-ui,sans-serif;margin:24px auto;max-width:1060px;color:#222}\
h1{font-size:22px;margin-bottom:2px}h2{font-size:17px;margin-top:28px;border-bottom:1px solid #ddd}\
.sub{color:#666;font-size:13px}.cards{display:flex;gap:12px;flex-wrap:wrap}\
.card{border:1px solid #ddd;border-radius:6px;padding:10px 14px;min-width:200px}\
.k{color:#666;font-size:12px}.v{font-size:20px;font-weight:600}.d{color:#2a7;font-size:13px}\
table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ddd;padding:3px 8px;text-align:right}\
td:first-child,th:first-child{text-align:left}svg{max-width:100%;height:auto}";

fn card(label: &str, before: f64, after: f64, reduction_pct: f64) -> String {
    format!(
        "<div class=\"card\"><div class=\"k\">{label}</div><div class=\"v\">{before:.1} → {after:.1} µm</div><div class=\"d\">{reduction_pct:.1} % less</div></div>"
    )
}

fn row(h: &mut String, name: &str, a: ErrorStats, b: ErrorStats) {
    let _ = writeln!(
        h,
        "<tr><td>{}</td><td>{:.2}</td><td>{:.1}</td><td>{:.2}</td><td>{:.1}</td></tr>",
        esc(name),
        a.rms_error_um,
        a.max_error_um,
        b.rms_error_um,
        b.max_error_um
    );
}

fn hms(t: f64) -> String {
    let t = t.max(0.0);
    let (h, m, s) = ((t / 3600.0) as u64, ((t % 3600.0) / 60.0) as u64, t % 60.0);
    if h > 0 {
        format!("{h}:{m:02}:{s:04.1}")
    } else {
        format!("{m}:{s:04.1}")
    }
}

fn e<E: std::fmt::Display>(x: E) -> String {
    x.to_string()
}

/// Error vs time, x and y panels, original and shaped.
fn time_svg(o: &RunReport, s: &RunReport) -> Result<String, String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (1000, 520)).into_drawing_area();
        root.fill(&WHITE).map_err(e)?;
        let panels = root.split_evenly((2, 1));
        let t_end = o
            .plots
            .series
            .last()
            .map_or(1.0, |p| p[0] as f64)
            .max(s.plots.series.last().map_or(1.0, |p| p[0] as f64));
        for (i, area) in panels.iter().enumerate() {
            let lim = o
                .plots
                .series
                .iter()
                .chain(&s.plots.series)
                .map(|p| p[1 + i].abs() as f64)
                .fold(1.0, f64::max);
            let mut c = ChartBuilder::on(area)
                .margin(8)
                .x_label_area_size(30)
                .y_label_area_size(60)
                .caption(if i == 0 { "x axis" } else { "y axis" }, ("sans-serif", 16))
                .build_cartesian_2d(0.0..t_end, -lim * 1.05..lim * 1.05)
                .map_err(e)?;
            c.configure_mesh()
                .x_desc("time (s)")
                .y_desc("error (µm)")
                .light_line_style(WHITE.mix(0.0))
                .draw()
                .map_err(e)?;
            for (run, color, label) in [(o, RED, "original"), (s, BLUE, "shaped")] {
                c.draw_series(LineSeries::new(
                    run.plots
                        .series
                        .iter()
                        .map(|p| (p[0] as f64, p[1 + i] as f64)),
                    color.stroke_width(1),
                ))
                .map_err(e)?
                .label(label)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3))
                });
            }
            c.configure_series_labels()
                .background_style(WHITE.mix(0.9))
                .border_style(BLACK.mix(0.3))
                .position(SeriesLabelPosition::UpperRight)
                .draw()
                .map_err(e)?;
        }
        root.present().map_err(e)?;
    }
    Ok(svg)
}

/// A colour from blue (0) through yellow to red (1).
fn heat(f: f64) -> RGBColor {
    let f = f.clamp(0.0, 1.0);
    let (r, g, b) = if f < 0.5 {
        let u = f / 0.5;
        (30.0 + u * 220.0, 80.0 + u * 140.0, 200.0 - u * 170.0)
    } else {
        let u = (f - 0.5) / 0.5;
        (250.0, 220.0 - u * 190.0, 30.0)
    };
    RGBColor(r as u8, g as u8, b as u8)
}

/// The printed path of a layer, coloured by error (colour scale to the 99th percentile).
fn layer_svg(path: &[[f32; 3]]) -> Result<String, String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (760, 700)).into_drawing_area();
        root.fill(&WHITE).map_err(e)?;
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for p in path {
            x0 = x0.min(p[0] as f64);
            x1 = x1.max(p[0] as f64);
            y0 = y0.min(p[1] as f64);
            y1 = y1.max(p[1] as f64);
        }
        let span = (x1 - x0).max(y1 - y0).max(1.0) * 1.05;
        let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        let mut errs: Vec<f32> = path.iter().map(|p| p[2]).collect();
        errs.sort_by(f32::total_cmp);
        let top = errs
            .get((errs.len() as f64 * 0.99) as usize)
            .copied()
            .unwrap_or(1.0)
            .max(1e-3) as f64;
        let (plot, legend) = root.split_horizontally(660);
        let mut c = ChartBuilder::on(&plot)
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(50)
            .build_cartesian_2d(
                cx - span / 2.0..cx + span / 2.0,
                cy - span / 2.0..cy + span / 2.0,
            )
            .map_err(e)?;
        c.configure_mesh()
            .x_desc("x (mm)")
            .y_desc("y (mm)")
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(e)?;
        for w in path.windows(2) {
            let (a, b) = (w[0], w[1]);
            // Printed samples are consecutive unless a travel lies between: skip long jumps.
            if ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)) > 4.0 {
                continue;
            }
            let col = heat(b[2] as f64 / top);
            c.draw_series(std::iter::once(PathElement::new(
                vec![(a[0] as f64, a[1] as f64), (b[0] as f64, b[1] as f64)],
                col.stroke_width(2),
            )))
            .map_err(e)?;
        }
        // Colour legend.
        let steps = 20;
        for k in 0..steps {
            let f = k as f64 / (steps - 1) as f64;
            let y = 620 - k * 28;
            legend
                .draw(&Rectangle::new([(10, y - 28), (40, y)], heat(f).filled()))
                .map_err(e)?;
        }
        let style = ("sans-serif", 13).into_font();
        legend
            .draw(&Text::new(format!("{top:.1} µm"), (44, 60), style.clone()))
            .map_err(e)?;
        legend
            .draw(&Text::new("0 µm", (44, 612), style))
            .map_err(e)?;
        root.present().map_err(e)?;
    }
    Ok(svg)
}

/// Amplitude spectrum (single-sided, µm) of the x and y error at 0.5 Hz steps up to 100 Hz,
/// by direct DFT of the samples (Hann window).
pub fn amplitude_spectrum(
    samples: &[f32],
    ts_s: f64,
    f_max_hz: f64,
    df_hz: f64,
) -> Vec<(f64, f64)> {
    let n = samples.len();
    if n < 16 {
        return Vec::new();
    }
    let mean = samples.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
    let w: Vec<f64> = (0..n)
        .map(|k| 0.5 - 0.5 * (std::f64::consts::TAU * k as f64 / (n - 1) as f64).cos())
        .collect();
    let wsum: f64 = w.iter().sum();
    let mut out = Vec::new();
    let mut f = df_hz;
    while f <= f_max_hz {
        // Goertzel-free direct sum with a rotating phasor.
        let (dc, ds) = (
            (std::f64::consts::TAU * f * ts_s).cos(),
            (std::f64::consts::TAU * f * ts_s).sin(),
        );
        let (mut c, mut s) = (1.0f64, 0.0f64);
        let (mut re, mut im) = (0.0, 0.0);
        for k in 0..n {
            let x = (samples[k] as f64 - mean) * w[k];
            re += x * c;
            im -= x * s;
            let c2 = c * dc - s * ds;
            s = s * dc + c * ds;
            c = c2;
        }
        out.push((f, 2.0 * (re * re + im * im).sqrt() / wsum));
        f += df_hz;
    }
    out
}

fn spectrum_svg(o: &RunReport, s: &RunReport, ts_s: f64) -> Result<String, String> {
    let mut curves = Vec::new();
    for (run, label, color) in [(o, "original", RED), (s, "shaped", BLUE)] {
        for axis in 0..2 {
            let v: Vec<f32> = run.plots.spectrum_samples.iter().map(|p| p[axis]).collect();
            curves.push((
                format!("{label} {}", if axis == 0 { "x" } else { "y" }),
                color,
                axis,
                amplitude_spectrum(&v, ts_s, 100.0, 0.5),
            ));
        }
    }
    let top = curves
        .iter()
        .flat_map(|c| c.3.iter().map(|p| p.1))
        .fold(1e-3, f64::max);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (1000, 340)).into_drawing_area();
        root.fill(&WHITE).map_err(e)?;
        let mut c = ChartBuilder::on(&root)
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..100.0, 0.0..top * 1.05)
            .map_err(e)?;
        c.configure_mesh()
            .x_desc("frequency (Hz)")
            .y_desc("amplitude (µm)")
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(e)?;
        for (label, color, axis, pts) in &curves {
            let color = *color;
            let style = if *axis == 0 {
                color.stroke_width(2)
            } else {
                color.mix(0.5).stroke_width(1)
            };
            c.draw_series(LineSeries::new(pts.iter().copied(), style))
                .map_err(e)?
                .label(label.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
        }
        c.configure_series_labels()
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK.mix(0.3))
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(e)?;
        root.present().map_err(e)?;
    }
    Ok(svg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_spectrum_finds_a_sine() {
        let ts = 0.001;
        let v: Vec<f32> = (0..8192)
            .map(|k| (3.0 * (std::f64::consts::TAU * 25.0 * k as f64 * ts).sin()) as f32)
            .collect();
        let s = amplitude_spectrum(&v, ts, 100.0, 0.5);
        let peak = s
            .iter()
            .copied()
            .fold((0.0, 0.0), |a, b| if b.1 > a.1 { b } else { a });
        assert!((peak.0 - 25.0).abs() < 0.6, "{peak:?}");
        assert!((peak.1 - 3.0).abs() < 0.3, "{peak:?}");
    }
}
