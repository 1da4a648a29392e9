//! Small PNG line charts (loss curves, success rates) drawn directly into an RGB buffer, with a
//! 3x5 bitmap font for the axis numbers. Enough for a run directory's pictures without a plotting
//! stack; the numbers in the JSON files stay the reference.

/// One curve: points (x, y) and its colour.
pub struct Series<'a> {
    pub points: &'a [(f64, f64)],
    pub color: [u8; 3],
}

/// 3x5 glyphs for digits, '.', '-', 'e', each row 3 bits (MSB left).
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        'e' => [0, 7, 7, 4, 7],
        'A' => [2, 5, 7, 5, 5],
        'B' => [6, 5, 6, 5, 6],
        'C' => [3, 4, 4, 4, 3],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 6, 4, 7],
        'F' => [7, 4, 6, 4, 4],
        'G' => [3, 4, 5, 5, 3],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'J' => [1, 1, 1, 5, 2],
        'K' => [5, 5, 6, 5, 5],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [6, 5, 5, 5, 5],
        'O' => [2, 5, 5, 5, 2],
        'P' => [6, 5, 6, 4, 4],
        'Q' => [2, 5, 5, 6, 3],
        'R' => [6, 5, 6, 5, 5],
        'S' => [3, 4, 2, 1, 6],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'V' => [5, 5, 5, 5, 2],
        'W' => [5, 5, 7, 7, 5],
        'X' => [5, 5, 2, 5, 5],
        'Y' => [5, 5, 2, 2, 2],
        'Z' => [7, 1, 2, 4, 7],
        '/' => [1, 1, 2, 4, 4],
        '(' => [2, 4, 4, 4, 2],
        ')' => [2, 1, 1, 1, 2],
        '+' => [0, 2, 7, 2, 0],
        '&' => [2, 5, 2, 5, 3],
        '_' => [0, 0, 0, 0, 7],
        ':' => [0, 2, 0, 2, 0],
        '%' => [5, 1, 2, 4, 5],
        '=' => [0, 7, 0, 7, 0],
        _ => return None,
    })
}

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

struct Canvas {
    w: usize,
    h: usize,
    px: Vec<[u8; 3]>,
}

impl Canvas {
    fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            self.px[y as usize * self.w + x as usize] = c;
        }
    }

    fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: [u8; 3]) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
            self.set(x.round() as i64, y.round() as i64, c);
            self.set(x.round() as i64, y.round() as i64 + 1, c);
        }
    }

    fn rect(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, c: [u8; 3]) {
        for y in y0.min(y1).round() as i64..=y0.max(y1).round() as i64 {
            for x in x0.min(x1).round() as i64..=x0.max(x1).round() as i64 {
                self.set(x, y, c);
            }
        }
    }

    /// Text at scale 2 with its top-left corner at (x, y).
    fn text(&mut self, x: i64, y: i64, s: &str, c: [u8; 3]) {
        for (k, ch) in s.chars().enumerate() {
            if let Some(g) = glyph(ch) {
                for (r, bits) in g.iter().enumerate() {
                    for col in 0..3 {
                        if bits & (4 >> col) != 0 {
                            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                                self.set(x + k as i64 * 8 + col * 2 + dx, y + r as i64 * 2 + dy, c);
                            }
                        }
                    }
                }
            }
        }
    }
}

fn label(v: f64) -> String {
    if v.fract() == 0.0 && v.abs() < 1e7 {
        format!("{v:.0}")
    } else if v != 0.0 && (v.abs() < 1e-2 || v.abs() >= 1e4) {
        format!("{v:.1e}")
    } else if v.abs() >= 100.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.3}")
    }
}

/// Renders series into a `width` x `height` RGB image; `log_y` plots log10(y) (non-positive y
/// are skipped). Axis ends are labelled with their values.
pub fn line_chart(width: u32, height: u32, series: &[Series<'_>], log_y: bool) -> Vec<[u8; 3]> {
    let (w, h) = (width as usize, height as usize);
    let mut c = Canvas {
        w,
        h,
        px: vec![[255, 255, 255]; w * h],
    };
    let tf = |y: f64| if log_y { y.log10() } else { y };
    let pts: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|s| s.points.iter().copied())
        .filter(|&(x, y)| x.is_finite() && y.is_finite() && (!log_y || y > 0.0))
        .collect();
    let (l, r, t, b) = (70.0, w as f64 - 20.0, 20.0, h as f64 - 40.0);
    let axis = [60, 60, 60];
    c.line((l, b), (r, b), axis);
    c.line((l, t), (l, b), axis);
    if pts.is_empty() {
        return c.px;
    }
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in &pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(tf(y));
        y1 = y1.max(tf(y));
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    if y1 <= y0 {
        y1 = y0 + 1.0;
    }
    let px = |x: f64| l + (x - x0) / (x1 - x0) * (r - l);
    let py = |y: f64| b - (tf(y) - y0) / (y1 - y0) * (b - t);
    for k in 1..5 {
        let yy = t + (b - t) * k as f64 / 5.0;
        c.line((l + 1.0, yy), (r, yy), [230, 230, 230]);
    }
    for s in series {
        let good: Vec<(f64, f64)> = s
            .points
            .iter()
            .copied()
            .filter(|&(x, y)| x.is_finite() && y.is_finite() && (!log_y || y > 0.0))
            .collect();
        for p in good.windows(2) {
            c.line((px(p[0].0), py(p[0].1)), (px(p[1].0), py(p[1].1)), s.color);
        }
        if good.len() == 1 {
            c.line(
                (px(good[0].0) - 2.0, py(good[0].1)),
                (px(good[0].0) + 2.0, py(good[0].1)),
                s.color,
            );
        }
    }
    let ylab = |v: f64| label(if log_y { 10f64.powf(v) } else { v });
    c.text(4, t as i64 - 4, &ylab(y1), axis);
    c.text(4, b as i64 - 8, &ylab(y0), axis);
    c.text(l as i64, b as i64 + 10, &label(x0), axis);
    let xl = label(x1);
    c.text(r as i64 - 8 * xl.len() as i64, b as i64 + 10, &xl, axis);
    c.px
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

/// A grouped bar chart on [0, `y_max`]: a title, one cluster per group, a legend with one colour
/// per bar position (from [`PALETTE`]). Text is drawn upper-case with the bitmap font.
pub fn bar_chart(
    width: u32,
    height: u32,
    title: &str,
    groups: &[BarGroup<'_>],
    legend: &[&str],
    y_max: f64,
) -> Vec<[u8; 3]> {
    let (w, h) = (width as usize, height as usize);
    let mut c = Canvas {
        w,
        h,
        px: vec![[255, 255, 255]; w * h],
    };
    let axis = [60, 60, 60];
    let legend_rows = legend.len().div_ceil(3).max(1) as f64;
    let (l, r, t, b) = (
        60.0,
        w as f64 - 20.0,
        40.0,
        h as f64 - 40.0 - 18.0 * legend_rows,
    );
    c.text(l as i64, 10, &title.to_uppercase(), axis);
    let y_max = if y_max > 0.0 { y_max } else { 1.0 };
    let py = |v: f64| b - (v.clamp(0.0, y_max) / y_max) * (b - t);
    for k in 0..=4 {
        let v = y_max * k as f64 / 4.0;
        let yy = py(v);
        if k > 0 {
            c.line((l + 1.0, yy), (r, yy), [230, 230, 230]);
        }
        c.text(4, yy as i64 - 5, &label(v), axis);
    }
    c.line((l, b), (r, b), axis);
    c.line((l, t), (l, b), axis);
    let n = groups.len().max(1) as f64;
    let slot = (r - l) / n;
    let bars = legend.len().max(1) as f64;
    let bw = (slot * 0.8 / bars).max(1.0);
    for (gi, g) in groups.iter().enumerate() {
        let x0 = l + slot * gi as f64 + slot * 0.1;
        for (bi, bar) in g.bars.iter().enumerate() {
            let Some(bar) = bar else { continue };
            let bx = x0 + bw * bi as f64;
            let colour = PALETTE[bi % PALETTE.len()];
            if bar.value > 0.0 {
                c.rect(bx + 1.0, py(bar.value), bx + bw - 2.0, b - 1.0, colour);
            } else {
                c.rect(bx + 1.0, b - 2.0, bx + bw - 2.0, b - 1.0, colour);
            }
            let mid = bx + bw / 2.0 - 0.5;
            if let Some((lo, hi)) = bar.interval {
                c.line((mid, py(lo)), (mid, py(hi)), axis);
                c.line((mid - 3.0, py(lo)), (mid + 3.0, py(lo)), axis);
                c.line((mid - 3.0, py(hi)), (mid + 3.0, py(hi)), axis);
            }
            if let Some(v) = bar.reference {
                c.rect(bx, py(v) - 1.0, bx + bw - 1.0, py(v) + 1.0, [0, 0, 0]);
            }
        }
        let text = g.label.to_uppercase();
        let tx = l + slot * (gi as f64 + 0.5) - 4.0 * text.len() as f64;
        c.text(tx as i64, b as i64 + 8, &text, axis);
    }
    for (i, name) in legend.iter().enumerate() {
        let (col, row) = ((i % 3) as f64, (i / 3) as f64);
        let x = l + col * (r - l) / 3.0;
        let y = b + 30.0 + row * 18.0;
        c.rect(x, y, x + 12.0, y + 10.0, PALETTE[i % PALETTE.len()]);
        c.text(x as i64 + 18, y as i64, &name.to_uppercase(), axis);
    }
    c.px
}
