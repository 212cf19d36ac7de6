//! Percentile plots as SVG, in the style of HdrHistogram's plotter.
//!
//! Why this shape: a latency distribution's interesting part is its tail, which a linear
//! percentile axis squeezes into the last pixel. As in HdrHistogram's plotter, the x axis is
//! `log10(1/(1-p))`, so 90%, 99%, 99.9%, 99.99% are equally spaced, and the y axis is the latency
//! in µs. Several series (e.g. iceoryx2 against sockets) share one plot. The SVG is written by
//! hand (no plotting dependency) and every text is XML-escaped, so the output is well-formed XML.

use crate::{Histogram, NS_PER_US};
use std::fmt::Write as _;

/// Series colours, in order.
const COLOURS: [&str; 8] = [
    "#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf",
];

const WIDTH: f64 = 900.0;
const HEIGHT: f64 = 540.0;
const LEFT: f64 = 80.0;
const RIGHT: f64 = 30.0;
const TOP: f64 = 50.0;
const BOTTOM: f64 = 70.0;
/// Largest x decade drawn (99.9999%).
const MAX_DECADES: u32 = 6;
/// Percentile ticks per half distance used for the curves (finer than the `.hgrm` files).
const PLOT_TICKS: u32 = 20;

/// One curve of a plot.
#[derive(Debug, Clone, Copy)]
pub struct Series<'a> {
    /// Legend label.
    pub label: &'a str,
    /// The histogram, ns.
    pub hist: &'a Histogram,
}

/// Escapes the five XML special characters.
pub fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            c if (c as u32) < 0x20 && c != '\t' && c != '\n' && c != '\r' => out.push(' '),
            c => out.push(c),
        }
    }
    out
}

/// Label of the x decade `k`: 0%, 90%, 99%, 99.9%, ...
pub fn decade_label(k: u32) -> String {
    match k {
        0 => "0%".to_owned(),
        1 => "90%".to_owned(),
        2 => "99%".to_owned(),
        k => format!("99.{}%", "9".repeat(k as usize - 2)),
    }
}

/// `(log10(1/(1-q)), value in µs)` points of a histogram's percentile curve (finite ones only).
pub fn curve(hist: &Histogram) -> Vec<(f64, f64)> {
    if hist.is_empty() {
        return Vec::new();
    }
    let mut points = Vec::new();
    for v in hist.iter_quantiles(PLOT_TICKS) {
        let q = v.quantile_iterated_to();
        if q < 1.0 {
            points.push((
                (1.0 / (1.0 - q)).log10(),
                v.value_iterated_to() as f64 / NS_PER_US,
            ));
        }
    }
    // The maximum at the last decade reached, so the tail ends at the true max.
    if let Some(&(x, _)) = points.last() {
        points.push((x, hist.max() as f64 / NS_PER_US));
    }
    points
}

/// A "nice" step (1, 2 or 5 times a power of ten) for about `target` intervals over `span`.
fn nice_step(span: f64, target: f64) -> f64 {
    let raw = span / target;
    let mag = 10_f64.powf(raw.log10().floor());
    let norm = raw / mag;
    let f = if norm <= 1.0 {
        1.0
    } else if norm <= 2.0 {
        2.0
    } else if norm <= 5.0 {
        5.0
    } else {
        10.0
    };
    f * mag
}

fn fmt_us(v: f64) -> String {
    if v >= 100.0 || v == 0.0 {
        format!("{v:.0}")
    } else if v >= 1.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.3}")
    }
}

/// An SVG percentile plot of `series` under `title` (module docs).
pub fn percentile_plot(title: &str, series: &[Series<'_>]) -> String {
    let curves: Vec<Vec<(f64, f64)>> = series.iter().map(|s| curve(s.hist)).collect();
    let x_max_data = curves.iter().flatten().map(|p| p.0).fold(0.0_f64, f64::max);
    let decades = (x_max_data.ceil() as u32).clamp(4, MAX_DECADES);
    let y_data = curves.iter().flatten().map(|p| p.1).fold(0.0_f64, f64::max);
    let y_step = nice_step(if y_data > 0.0 { y_data * 1.05 } else { 1.0 }, 6.0);
    let y_max = ((if y_data > 0.0 { y_data * 1.05 } else { 1.0 }) / y_step).ceil() * y_step;
    let plot_w = WIDTH - LEFT - RIGHT;
    let plot_h = HEIGHT - TOP - BOTTOM;
    let sx = |x: f64| LEFT + x.min(f64::from(decades)) / f64::from(decades) * plot_w;
    let sy = |y: f64| TOP + plot_h - y.min(y_max) / y_max * plot_h;

    let mut s = String::new();
    let _ = writeln!(s, r#"<?xml version="1.0" encoding="UTF-8"?>"#);
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{HEIGHT}" viewBox="0 0 {WIDTH} {HEIGHT}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(
        s,
        r#"<rect x="0" y="0" width="{WIDTH}" height="{HEIGHT}" fill="white"/>"#
    );
    let _ = writeln!(
        s,
        r#"<text x="{}" y="28" text-anchor="middle" font-size="16">{}</text>"#,
        WIDTH / 2.0,
        escape(title)
    );
    // Grid and axes.
    let _ = writeln!(s, r##"<g stroke="#dddddd" stroke-width="1">"##);
    for k in 0..=decades {
        let x = sx(f64::from(k));
        let _ = writeln!(
            s,
            r#"<line x1="{x:.2}" y1="{TOP}" x2="{x:.2}" y2="{:.2}"/>"#,
            TOP + plot_h
        );
    }
    let mut y = 0.0;
    while y <= y_max + y_step * 1e-9 {
        let py = sy(y);
        let _ = writeln!(
            s,
            r#"<line x1="{LEFT}" y1="{py:.2}" x2="{:.2}" y2="{py:.2}"/>"#,
            LEFT + plot_w
        );
        y += y_step;
    }
    let _ = writeln!(s, "</g>");
    let _ = writeln!(
        s,
        r#"<rect x="{LEFT}" y="{TOP}" width="{plot_w}" height="{plot_h}" fill="none" stroke="black"/>"#
    );
    for k in 0..=decades {
        let _ = writeln!(
            s,
            r#"<text x="{:.2}" y="{:.2}" text-anchor="middle">{}</text>"#,
            sx(f64::from(k)),
            TOP + plot_h + 18.0,
            escape(&decade_label(k))
        );
    }
    let mut y = 0.0;
    while y <= y_max + y_step * 1e-9 {
        let _ = writeln!(
            s,
            r#"<text x="{:.2}" y="{:.2}" text-anchor="end">{}</text>"#,
            LEFT - 6.0,
            sy(y) + 4.0,
            fmt_us(y)
        );
        y += y_step;
    }
    let _ = writeln!(
        s,
        r#"<text x="{:.2}" y="{:.2}" text-anchor="middle">Percentile</text>"#,
        LEFT + plot_w / 2.0,
        HEIGHT - 22.0
    );
    let _ = writeln!(
        s,
        r#"<text x="18" y="{:.2}" text-anchor="middle" transform="rotate(-90 18 {:.2})">Latency (µs)</text>"#,
        TOP + plot_h / 2.0,
        TOP + plot_h / 2.0
    );
    // Curves and legend.
    for (i, (serie, points)) in series.iter().zip(&curves).enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        if !points.is_empty() {
            let mut pts = String::new();
            for (x, y) in points {
                let _ = write!(pts, "{:.2},{:.2} ", sx(*x), sy(*y));
            }
            let _ = writeln!(
                s,
                r#"<polyline fill="none" stroke="{colour}" stroke-width="2" points="{}"/>"#,
                pts.trim_end()
            );
        }
        let ly = TOP + 16.0 + 18.0 * i as f64;
        let lx = LEFT + 14.0;
        let stats = if serie.hist.is_empty() {
            "no samples".to_owned()
        } else {
            format!(
                "n = {}, p50 = {} µs, p99.9 = {} µs, max = {} µs",
                serie.hist.len(),
                fmt_us(serie.hist.value_at_quantile(0.5) as f64 / NS_PER_US),
                fmt_us(serie.hist.value_at_quantile(0.999) as f64 / NS_PER_US),
                fmt_us(serie.hist.max() as f64 / NS_PER_US)
            )
        };
        let _ = writeln!(
            s,
            r#"<line x1="{lx:.2}" y1="{ly:.2}" x2="{:.2}" y2="{ly:.2}" stroke="{colour}" stroke-width="3"/>"#,
            lx + 24.0
        );
        let _ = writeln!(
            s,
            r#"<text x="{:.2}" y="{:.2}">{} ({})</text>"#,
            lx + 30.0,
            ly + 4.0,
            escape(serie.label),
            escape(&stats)
        );
    }
    let _ = writeln!(s, "</svg>");
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::new_histogram;

    fn hist(scale: u64, n: u64) -> Histogram {
        let mut h = new_histogram().unwrap();
        for i in 1..=n {
            h.record(i * scale).unwrap();
        }
        h
    }

    #[test]
    fn labels() {
        let labels: Vec<String> = (0..=5).map(decade_label).collect();
        assert_eq!(labels, ["0%", "90%", "99%", "99.9%", "99.99%", "99.999%"]);
        assert_eq!(escape(r#"a<b>&"c'"#), "a&lt;b&gt;&amp;&quot;c&apos;");
    }

    #[test]
    fn svg_is_well_formed_with_several_series() {
        let a = hist(1_000, 100_000);
        let b = hist(3_000, 50_000);
        let empty = new_histogram().unwrap();
        let svg = percentile_plot(
            "e2e <iceoryx2> & \"sockets\"",
            &[
                Series {
                    label: "iceoryx2",
                    hist: &a,
                },
                Series {
                    label: "sockets & <udp>",
                    hist: &b,
                },
                Series {
                    label: "none",
                    hist: &empty,
                },
            ],
        );
        let doc = roxmltree::Document::parse(&svg).unwrap();
        let root = doc.root_element();
        assert_eq!(root.tag_name().name(), "svg");
        let polylines: Vec<_> = doc
            .descendants()
            .filter(|n| n.has_tag_name("polyline"))
            .collect();
        assert_eq!(polylines.len(), 2);
        let texts: Vec<String> = doc
            .descendants()
            .filter(|n| n.has_tag_name("text"))
            .filter_map(|n| n.text().map(str::to_owned))
            .collect();
        for want in [
            "90%",
            "99%",
            "99.9%",
            "99.99%",
            "Percentile",
            "Latency (µs)",
        ] {
            assert!(
                texts.iter().any(|t| t == want),
                "{want} missing in {texts:?}"
            );
        }
        assert!(texts.iter().any(|t| t.starts_with("sockets & <udp>")));
        assert!(texts.iter().any(|t| t == "e2e <iceoryx2> & \"sockets\""));
        assert!(texts.iter().any(|t| t.contains("no samples")));
        // Points lie inside the plot area, x increasing.
        for p in polylines {
            let pts: Vec<(f64, f64)> = p
                .attribute("points")
                .unwrap()
                .split_whitespace()
                .map(|xy| {
                    let (x, y) = xy.split_once(',').unwrap();
                    (x.parse().unwrap(), y.parse().unwrap())
                })
                .collect();
            assert!(pts.len() > 20);
            for w in pts.windows(2) {
                assert!(w[1].0 >= w[0].0);
            }
            for (x, y) in pts {
                assert!((LEFT..=WIDTH - RIGHT).contains(&x));
                assert!((TOP..=HEIGHT - BOTTOM).contains(&y));
            }
        }
    }

    #[test]
    fn curve_follows_the_percentiles() {
        let h = hist(1_000, 10_000);
        let c = curve(&h);
        // Each point is (log10(1/(1-q)), value at q): the value is about q * 10000 µs.
        assert!(c.iter().any(|(x, _)| (*x - 2.0).abs() < 0.01));
        for (x, v) in &c[..c.len() - 1] {
            let q = 1.0 - 10_f64.powf(-x);
            let want = (q * 10_000.0).ceil().max(1.0);
            assert!((v - want).abs() <= want * 1e-3 + 1.0, "{x} {v} {want}");
        }
        assert!((c.last().unwrap().1 - 10_000.0).abs() < 10.0);
        assert!(curve(&new_histogram().unwrap()).is_empty());
        // All-empty plot is still valid XML.
        let e = new_histogram().unwrap();
        let svg = percentile_plot(
            "x",
            &[Series {
                label: "e",
                hist: &e,
            }],
        );
        assert!(roxmltree::Document::parse(&svg).is_ok());
    }
}
