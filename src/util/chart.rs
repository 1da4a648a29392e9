//! The harness's PNG charts (loss curves, learning curves, success-rate bars), drawn with
//! `plotters` into an RGB buffer that the caller writes with the project's PNG writer.
//!
//! Text is set in DejaVu Sans, embedded in the binary (`assets/fonts`, its licence beside it) and
//! rendered by `ab_glyph`, so a chart looks the same on every machine and needs no system fonts.
//! The numbers in the JSON and CSV files stay the reference; the charts are for reading.

use std::sync::OnceLock;

use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{register_font, FontStyle};

/// The embedded font and the family name charts ask for.
const FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
const FAMILY: &str = "sans-serif";

/// Distinct colours for bars and curves, in order.
pub const PALETTE: [[u8; 3]; 8] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
];

#[derive(Debug, thiserror::Error)]
pub enum ChartError {
    #[error("chart: the embedded font does not load")]
    Font,
    #[error("chart: drawing failed")]
    Draw(#[source] Box<dyn std::error::Error + Send + Sync>),
}

fn draw_err<E: std::error::Error + Send + Sync + 'static>(e: E) -> ChartError {
    ChartError::Draw(Box::new(e))
}

fn font() -> Result<(), ChartError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    REGISTERED
        .get_or_init(|| register_font(FAMILY, FontStyle::Normal, FONT).is_ok())
        .then_some(())
        .ok_or(ChartError::Font)
}

fn rgb(c: [u8; 3]) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

/// How a legend entry shows its colour.
#[derive(Clone, Copy)]
enum Swatch {
    /// A short thick line (a curve).
    Line,
    /// A filled square (a bar).
    Block,
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// A white `width` x `height` image with `title` across the top and, when `legend` has entries,
/// a column right of the plot naming each in its colour; `draw` fills the plot area (it also gets
/// the whole image, for text placed in absolute pixels).
fn render(
    width: u32,
    height: u32,
    title: &str,
    legend: &[(&str, RGBColor)],
    swatch: Swatch,
    draw: impl FnOnce(&Area<'_>, &Area<'_>) -> Result<(), ChartError>,
) -> Result<Vec<[u8; 3]>, ChartError> {
    font()?;
    let mut buf = vec![255u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        let body = root.titled(title, (FAMILY, 18)).map_err(draw_err)?;
        let legend_width = if legend.is_empty() {
            0
        } else {
            220.min(width / 3)
        };
        let (plot, side) = body.split_horizontally(width - legend_width);
        draw(&root, &plot)?;
        let text = (FAMILY, 13).into_font().color(&RGBColor(60, 60, 60));
        for (i, (name, color)) in legend.iter().enumerate() {
            let y = 12 + 22 * i as i32;
            match swatch {
                Swatch::Line => side.draw(&PathElement::new(
                    vec![(6, y + 6), (24, y + 6)],
                    color.stroke_width(3),
                )),
                Swatch::Block => side.draw(&Rectangle::new([(8, y), (22, y + 12)], color.filled())),
            }
            .map_err(draw_err)?;
            side.draw(&Text::new(name.to_string(), (30, y - 1), text.clone()))
                .map_err(draw_err)?;
        }
        root.present().map_err(draw_err)?;
    }
    // plotters' flat RGB buffer as the pixel triples `sensor::output::write_rgb_png` takes.
    Ok(buf.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect())
}

/// An axis number, short: integers as they are, small or large values in exponent form.
fn number(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if v.fract() == 0.0 && v.abs() < 1e7 {
        format!("{v:.0}")
    } else if v.abs() < 1e-2 || v.abs() >= 1e5 {
        format!("{v:.1e}")
    } else if v.abs() >= 100.0 {
        format!("{v:.0}")
    } else {
        // At most three decimals, trailing zeros dropped (0.7, not 0.7000000001).
        let s = format!("{v:.3}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    }
}

/// One curve: points (x, y), its colour, and its legend entry (none: not in the legend).
pub struct Series<'a> {
    pub points: &'a [(f64, f64)],
    pub color: [u8; 3],
    pub label: Option<&'a str>,
}

/// A line chart's title, axis names and scale.
pub struct Axes<'a> {
    pub title: &'a str,
    pub x: &'a str,
    pub y: &'a str,
    /// A logarithmic y axis (non-positive y are left out).
    pub log_y: bool,
}

/// Renders `series` into a `width` x `height` RGB image (row-major).
/// Non-finite points are left out; with no point left the axes are drawn on [0, 1].
pub fn line_chart(
    width: u32,
    height: u32,
    axes: &Axes<'_>,
    series: &[Series<'_>],
) -> Result<Vec<[u8; 3]>, ChartError> {
    // A log axis is a linear axis over log10(y), labelled with 10^v: ticks wherever the range
    // lies (plotters' own log scale labels only whole decades, none within one).
    let to_axis = |y: f64| if axes.log_y { y.log10() } else { y };
    let keep = |&(x, y): &(f64, f64)| x.is_finite() && y.is_finite() && (!axes.log_y || y > 0.0);
    let curves: Vec<(Vec<(f64, f64)>, &Series<'_>)> = series
        .iter()
        .map(|s| {
            let points = s.points.iter().filter(|p| keep(p));
            (points.map(|&(x, y)| (x, to_axis(y))).collect(), s)
        })
        .collect();
    let all = || curves.iter().flat_map(|(p, _)| p.iter());
    let (mut x0, mut x1) = all().fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let (mut y0, mut y1) = all().fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
    if x0 > x1 {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    // A little headroom; a flat curve gets half a unit (a decade on a log axis) either side.
    let pad = if y1 > y0 { 0.05 * (y1 - y0) } else { 0.5 };
    (y0, y1) = (y0 - pad, y1 + pad);
    let y_label = |v: &f64| number(if axes.log_y { 10f64.powf(*v) } else { *v });
    let names: Vec<(&str, RGBColor)> = curves
        .iter()
        .filter_map(|(_, s)| Some((s.label?, rgb(s.color))))
        .collect();
    render(
        width,
        height,
        axes.title,
        &names,
        Swatch::Line,
        |_, plot| {
            let mut chart = ChartBuilder::on(plot)
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(64)
                .build_cartesian_2d(x0..x1, y0..y1)
                .map_err(draw_err)?;
            chart
                .configure_mesh()
                .x_desc(axes.x)
                .y_desc(axes.y)
                .x_label_formatter(&|v| number(*v))
                .y_label_formatter(&y_label)
                .label_style((FAMILY, 13))
                .light_line_style(WHITE)
                .draw()
                .map_err(draw_err)?;
            for (points, s) in &curves {
                let color = rgb(s.color);
                if points.len() == 1 {
                    chart.draw_series(std::iter::once(Circle::new(points[0], 3, color.filled())))
                } else {
                    chart.draw_series(LineSeries::new(
                        points.iter().copied(),
                        color.stroke_width(2),
                    ))
                }
                .map_err(draw_err)?;
            }
            Ok(())
        },
    )
}

/// One bar: a value, an optional interval drawn as a whisker, and an optional reference value
/// (e.g. the paper's number) drawn as a black tick across the bar.
#[derive(Clone, Copy, Debug, Default)]
pub struct Bar {
    pub value: f64,
    pub interval: Option<(f64, f64)>,
    pub reference: Option<f64>,
}

/// Bars of one group (one x-axis label), one per legend entry; `None` leaves a gap.
pub struct BarGroup<'a> {
    pub label: &'a str,
    pub bars: Vec<Option<Bar>>,
}

/// A grouped bar chart on [0, `y_max`]: a title, one cluster per group, a legend to the right
/// with one colour per bar position (from [`PALETTE`]); RGB, row-major.
pub fn bar_chart(
    width: u32,
    height: u32,
    title: &str,
    groups: &[BarGroup<'_>],
    legend: &[&str],
    y_max: f64,
) -> Result<Vec<[u8; 3]>, ChartError> {
    let y_max = if y_max > 0.0 { y_max } else { 1.0 };
    let n = groups.len().max(1);
    let per_group = legend
        .len()
        .max(groups.iter().map(|g| g.bars.len()).max().unwrap_or(0))
        .max(1);
    // Bars share the middle 80 % of their group's unit interval [i, i + 1).
    let bw = 0.8 / per_group as f64;
    let axis = RGBColor(60, 60, 60);
    let names: Vec<(&str, RGBColor)> = legend
        .iter()
        .enumerate()
        .map(|(i, name)| (*name, rgb(PALETTE[i % PALETTE.len()])))
        .collect();
    render(width, height, title, &names, Swatch::Block, |root, plot| {
        let mut chart = ChartBuilder::on(plot)
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..n as f64, 0.0..y_max)
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_label_formatter(&|_| String::new())
            .y_label_formatter(&|v| number(*v))
            .light_line_style(WHITE)
            .label_style((FAMILY, 13))
            .y_desc("success rate")
            .draw()
            .map_err(draw_err)?;
        // Group names under their groups' centres (a numeric axis has no category labels).
        let label_style = (FAMILY, 13)
            .into_font()
            .color(&axis)
            .pos(Pos::new(HPos::Center, VPos::Top));
        for (gi, g) in groups.iter().enumerate() {
            let (x, y) = chart.backend_coord(&(gi as f64 + 0.5, 0.0));
            root.draw(&Text::new(
                g.label.to_string(),
                (x, y + 10),
                label_style.clone(),
            ))
            .map_err(draw_err)?;
        }
        // A zero-height bar keeps a sliver so that "measured, zero" differs from "not run".
        let sliver = y_max / 150.0;
        for (gi, g) in groups.iter().enumerate() {
            for (bi, bar) in g.bars.iter().enumerate() {
                let Some(bar) = bar else { continue };
                let left = gi as f64 + 0.1 + bw * bi as f64;
                let (l, r) = (left + bw * 0.06, left + bw * 0.94);
                let colour = rgb(PALETTE[bi % PALETTE.len()]);
                let top = bar.value.clamp(0.0, y_max).max(sliver);
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(l, 0.0), (r, top)],
                        colour.filled(),
                    )))
                    .map_err(draw_err)?;
                let (mid, cap) = ((l + r) / 2.0, bw * 0.2);
                if let Some((lo, hi)) = bar.interval {
                    let (lo, hi) = (lo.clamp(0.0, y_max), hi.clamp(0.0, y_max));
                    let whisker = [
                        vec![(mid, lo), (mid, hi)],
                        vec![(mid - cap, lo), (mid + cap, lo)],
                        vec![(mid - cap, hi), (mid + cap, hi)],
                    ];
                    chart
                        .draw_series(whisker.into_iter().map(|p| PathElement::new(p, axis)))
                        .map_err(draw_err)?;
                }
                if let Some(v) = bar.reference {
                    let v = v.clamp(0.0, y_max);
                    chart
                        .draw_series(std::iter::once(PathElement::new(
                            vec![(left, v), (left + bw, v)],
                            BLACK.stroke_width(3),
                        )))
                        .map_err(draw_err)?;
                }
            }
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const RED: [u8; 3] = [200, 40, 40];

    /// Pixels of exactly colour `c`.
    fn count(img: &[[u8; 3]], c: [u8; 3]) -> usize {
        img.iter().filter(|p| **p == c).count()
    }

    fn axes(log_y: bool) -> Axes<'static> {
        Axes {
            title: "loss",
            x: "step",
            y: "loss",
            log_y,
        }
    }

    #[test]
    fn a_curve_is_drawn_in_its_colour_and_text_is_rendered() {
        let points: Vec<(f64, f64)> = (1..50).map(|i| (i as f64, 1.0 / i as f64)).collect();
        for log_y in [false, true] {
            let s = [Series {
                points: &points,
                color: RED,
                label: Some("loss"),
            }];
            let img = line_chart(400, 300, &axes(log_y), &s).unwrap();
            assert_eq!(img.len(), 400 * 300);
            assert!(count(&img, RED) > 200, "log_y {log_y}: the curve is drawn");
            // Antialiased glyphs give grey levels that are neither white nor the axis colour.
            let greys = img
                .iter()
                .filter(|p| p[0] == p[1] && p[1] == p[2] && p[0] > 40 && p[0] < 220)
                .count();
            assert!(greys > 50, "text is rendered");
        }
    }

    #[test]
    fn a_log_axis_within_one_decade_has_tick_labels() {
        // Losses between 0.4 and 0.9: no power of ten in range, still labelled.
        let points: Vec<(f64, f64)> = (0..60)
            .map(|i| (i as f64, 0.9 - i as f64 / 150.0))
            .collect();
        let s = [Series {
            points: &points,
            color: RED,
            label: None,
        }];
        let axes = Axes {
            title: "",
            x: "",
            y: "",
            log_y: true,
        };
        let img = line_chart(400, 300, &axes, &s).unwrap();
        // Grey text pixels in the strip left of the plot, where only y tick labels are drawn.
        let left_strip_text = (0..300)
            .flat_map(|y| (0..60).map(move |x| y * 400 + x))
            .filter(|&i| {
                let p = img[i];
                p[0] == p[1] && p[1] == p[2] && p[0] < 200
            })
            .count();
        assert!(left_strip_text > 30, "{left_strip_text}");
    }

    #[test]
    fn nothing_drawable_gives_empty_axes_not_an_error() {
        let points = [(f64::NAN, 1.0), (1.0, -2.0)];
        let s = [Series {
            points: &points,
            color: RED,
            label: None,
        }];
        let img = line_chart(300, 200, &axes(true), &s).unwrap();
        assert_eq!(count(&img, RED), 0);
        let img = line_chart(300, 200, &axes(false), &[]).unwrap();
        assert_eq!(img.len(), 300 * 200);
    }

    #[test]
    fn bar_heights_follow_their_values() {
        let bar = |value| {
            Some(Bar {
                value,
                interval: Some((value * 0.5, (value * 1.5).min(1.0))),
                reference: Some(0.5),
            })
        };
        let groups = [
            BarGroup {
                label: "1st-1",
                bars: vec![bar(1.0), bar(0.0)],
            },
            BarGroup {
                label: "3rd-1",
                bars: vec![bar(0.25), None],
            },
        ];
        let img = bar_chart(600, 400, "success", &groups, &["iDP3", "DP"], 1.0).unwrap();
        let blue = count(&img, PALETTE[0]);
        let orange = count(&img, PALETTE[1]);
        // The 1.0 and 0.25 bars of the first colour dwarf the zero-height one of the second
        // (which keeps a sliver, and its legend swatch).
        assert!(blue > 10 * orange, "{blue} vs {orange}");
        assert!(orange > 0);
        let tall_only = [BarGroup {
            label: "a",
            bars: vec![bar(1.0)],
        }];
        let short_only = [BarGroup {
            label: "a",
            bars: vec![bar(0.2)],
        }];
        let tall = count(
            &bar_chart(600, 400, "t", &tall_only, &["x"], 1.0).unwrap(),
            PALETTE[0],
        );
        let short = count(
            &bar_chart(600, 400, "t", &short_only, &["x"], 1.0).unwrap(),
            PALETTE[0],
        );
        assert!(tall > 3 * short, "{tall} vs {short}");
    }
}
