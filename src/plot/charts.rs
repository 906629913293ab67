//! The chart types ccl's reports need, each a grid of panels in one [`Figure`]: recall
//! heatmaps with their values written in, line charts over the steps, scatter plots of
//! embeddings, and stacked bars.

use super::figure::{Anchor, Color, Figure, GREY, LIGHT, PALETTE, WHITE};

/// One heatmap panel: a matrix with row and column labels.
pub struct Heatmap {
    pub title: String,
    pub rows: Vec<String>,
    pub columns: Vec<String>,
    /// Values in [0, 100]; `None` cells stay blank.
    pub values: Vec<Vec<Option<f64>>>,
}

/// One line-chart panel.
pub struct Lines {
    pub title: String,
    pub x_labels: Vec<String>,
    pub y_label: String,
    /// (name, one value per x label).
    pub series: Vec<(String, Vec<Option<f64>>)>,
}

/// One scatter panel: points and their class (an index into the figure's class names).
pub struct Scatter {
    pub title: String,
    pub points: Vec<[f64; 2]>,
    pub classes: Vec<usize>,
}

/// One stacked-bar panel: a bar per x label, a segment per stack.
pub struct Bars {
    pub title: String,
    pub x_labels: Vec<String>,
    pub stacks: Vec<String>,
    /// values[x][stack].
    pub values: Vec<Vec<f64>>,
}

const TITLE: u32 = 16;
const LABEL: u32 = 8;
const MARGIN: f64 = 16.0;

/// White → blue for 0 → 100.
fn ramp(v: f64) -> Color {
    let t = (v / 100.0).clamp(0.0, 1.0);
    let mix = |a: f64, b: f64| (a + t * (b - a)).round() as u8;
    [mix(247.0, 8.0), mix(251.0, 69.0), mix(255.0, 148.0)]
}

fn grid(n: usize, columns: usize) -> (usize, usize) {
    let c = columns.clamp(1, n.max(1));
    (c, n.div_ceil(c).max(1))
}

fn figure_with_title(title: &str, width: f64, height: f64) -> Figure {
    let width = width.max(Figure::text_width(title, TITLE) + 32.0);
    let mut f = Figure::new(width.ceil() as u32, height.ceil() as u32);
    f.text([width / 2.0, 26.0], title, TITLE, Anchor::Middle);
    f
}

/// Heatmaps side by side (`columns` per row of panels).
pub fn heatmaps(title: &str, panels: &[Heatmap], columns: usize) -> Figure {
    let cell = 44.0;
    let label_w = panels
        .iter()
        .flat_map(|p| p.rows.iter())
        .map(|r| Figure::text_width(r, LABEL))
        .fold(0.0, f64::max)
        + 8.0;
    let (nr, nc) = panels.iter().fold((1, 1), |(r, c), p| {
        (r.max(p.rows.len()), c.max(p.columns.len()))
    });
    let pw = label_w + nc as f64 * cell + MARGIN * 2.0;
    let ph = 40.0 + nr as f64 * cell + 28.0;
    let (gc, gr) = grid(panels.len(), columns);
    let mut f = figure_with_title(title, pw * gc as f64, 44.0 + ph * gr as f64 + 24.0);
    for (k, p) in panels.iter().enumerate() {
        let ox = (k % gc) as f64 * pw + MARGIN;
        let oy = 44.0 + (k / gc) as f64 * ph;
        f.text(
            [ox + label_w + nc as f64 * cell / 2.0, oy + 16.0],
            &p.title,
            LABEL,
            Anchor::Middle,
        );
        let top = oy + 28.0;
        for (j, c) in p.columns.iter().enumerate() {
            let x = ox + label_w + (j as f64 + 0.5) * cell;
            f.text([x, top + 10.0], &truncate(c, 5), LABEL, Anchor::Middle);
        }
        for (i, r) in p.rows.iter().enumerate() {
            let y = top + 14.0 + i as f64 * cell;
            f.text(
                [ox + label_w - 6.0, y + cell / 2.0 + 4.0],
                r,
                LABEL,
                Anchor::End,
            );
            for j in 0..p.columns.len() {
                let x = ox + label_w + j as f64 * cell;
                let v = p
                    .values
                    .get(i)
                    .and_then(|row| row.get(j))
                    .copied()
                    .flatten();
                let fill = v.map_or(WHITE, ramp);
                f.rect(x, y, cell, cell, fill, Some(LIGHT));
                if let Some(v) = v {
                    let ink = if v > 55.0 { WHITE } else { [0, 0, 0] };
                    f.text_in(
                        [x + cell / 2.0, y + cell / 2.0 + 4.0],
                        &format!("{v:.0}"),
                        LABEL,
                        Anchor::Middle,
                        ink,
                        false,
                    );
                }
            }
        }
    }
    let h = f.height as f64;
    f.text(
        [MARGIN, h - 8.0],
        "rows: after training on; columns: tested on; Recall@1 (%)",
        LABEL,
        Anchor::Start,
    );
    f
}

fn truncate(s: &str, n: usize) -> String {
    s.chars().take(n).collect()
}

/// A frame with y ticks from `lo` to `hi`; returns the plot area (x, y, w, h).
fn axes(
    f: &mut Figure,
    origin: [f64; 2],
    size: [f64; 2],
    lo: f64,
    hi: f64,
    title: &str,
    y_label: &str,
) -> [f64; 4] {
    let (x, y) = (origin[0] + 56.0, origin[1] + 28.0);
    let (w, h) = (size[0] - 72.0, size[1] - 64.0);
    f.text(
        [origin[0] + size[0] / 2.0, origin[1] + 16.0],
        title,
        LABEL,
        Anchor::Middle,
    );
    f.rect(x, y, w, h, WHITE, Some(GREY));
    let step = tick_step(hi - lo);
    let mut v = (lo / step).ceil() * step;
    while v <= hi + 1e-9 {
        let py = y + h - h * (v - lo) / (hi - lo);
        f.line([x - 4.0, py], [x, py], GREY, 1.0);
        if v > lo + 1e-9 && v < hi - 1e-9 {
            f.line([x + 1.0, py], [x + w - 1.0, py], LIGHT, 1.0);
        }
        f.text([x - 6.0, py + 4.0], &format!("{v:.0}"), LABEL, Anchor::End);
        v += step;
    }
    f.text_in(
        [origin[0] + 12.0, y + h / 2.0],
        y_label,
        LABEL,
        Anchor::Middle,
        [0, 0, 0],
        true,
    );
    [x, y, w, h]
}

fn legend(f: &mut Figure, at: [f64; 2], names: &[String]) {
    let mut x = at[0];
    for (k, n) in names.iter().enumerate() {
        f.rect(x, at[1] - 8.0, 10.0, 10.0, PALETTE[k % PALETTE.len()], None);
        f.text([x + 14.0, at[1] + 1.0], n, LABEL, Anchor::Start);
        x += 24.0 + Figure::text_width(n, LABEL);
    }
}

/// A round tick spacing giving 3–6 ticks over `span`.
fn tick_step(span: f64) -> f64 {
    let raw = (span / 4.0).max(1e-9);
    let magnitude = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * magnitude)
        .find(|&s| s >= raw)
        .unwrap_or(10.0 * magnitude)
}

fn range(values: impl Iterator<Item = f64>, floor_zero: bool) -> (f64, f64) {
    let (mut lo, mut hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    if !lo.is_finite() {
        return (0.0, 100.0);
    }
    if floor_zero {
        lo = lo.min(0.0);
    }
    let step = tick_step((hi - lo).max(1.0));
    lo = (lo / step).floor() * step;
    hi = ((hi / step).ceil() * step).max(lo + step);
    (lo, hi)
}

/// Line charts side by side, one legend for all (series share names and colours).
pub fn lines(title: &str, panels: &[Lines]) -> Figure {
    let size = [420.0, 300.0];
    let mut f = figure_with_title(title, size[0] * panels.len().max(1) as f64, size[1] + 80.0);
    for (k, p) in panels.iter().enumerate() {
        let all = p
            .series
            .iter()
            .flat_map(|(_, v)| v.iter().flatten().copied());
        let (lo, hi) = range(all, true);
        let [x, y, w, h] = axes(
            &mut f,
            [k as f64 * size[0], 40.0],
            size,
            lo,
            hi,
            &p.title,
            &p.y_label,
        );
        let n = p.x_labels.len().max(1);
        let px = |i: usize| x + w * (i as f64 + 0.5) / n as f64;
        let py = |v: f64| y + h - h * (v - lo) / (hi - lo);
        for (i, l) in p.x_labels.iter().enumerate() {
            f.text([px(i), y + h + 14.0], l, LABEL, Anchor::Middle);
        }
        for (s, (_, values)) in p.series.iter().enumerate() {
            let c = PALETTE[s % PALETTE.len()];
            let pts: Vec<[f64; 2]> = values
                .iter()
                .enumerate()
                .filter_map(|(i, v)| v.map(|v| [px(i), py(v)]))
                .collect();
            for w in pts.windows(2) {
                f.line(w[0], w[1], c, 2.0);
            }
            for p in &pts {
                f.circle(*p, 3.0, c);
            }
        }
    }
    let names: Vec<String> = panels
        .first()
        .map_or(vec![], |p| p.series.iter().map(|s| s.0.clone()).collect());
    let h = f.height as f64;
    legend(&mut f, [MARGIN, h - 12.0], &names);
    f
}

/// Scatter plots side by side (`columns` per row), one legend of class names.
pub fn scatters(title: &str, panels: &[Scatter], classes: &[String], columns: usize) -> Figure {
    let side = 300.0;
    let (gc, gr) = grid(panels.len(), columns);
    let mut f = figure_with_title(
        title,
        side * gc as f64,
        44.0 + (side + 24.0) * gr as f64 + 28.0,
    );
    for (k, p) in panels.iter().enumerate() {
        let ox = (k % gc) as f64 * side;
        let oy = 44.0 + (k / gc) as f64 * (side + 24.0);
        f.text(
            [ox + side / 2.0, oy + 12.0],
            &p.title,
            LABEL,
            Anchor::Middle,
        );
        let (x, y, s) = (ox + 12.0, oy + 20.0, side - 24.0);
        f.rect(x, y, s, s, WHITE, Some(GREY));
        let bound = |d: usize| {
            p.points
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), q| {
                    (a.min(q[d]), b.max(q[d]))
                })
        };
        let ((x0, x1), (y0, y1)) = (bound(0), bound(1));
        let span = (x1 - x0).max(y1 - y0).max(1e-9);
        for (q, &c) in p.points.iter().zip(&p.classes) {
            let u = x + 6.0 + (s - 12.0) * (q[0] - x0) / span;
            let v = y + 6.0 + (s - 12.0) * (q[1] - y0) / span;
            f.circle([u, v], 2.0, PALETTE[c % PALETTE.len()]);
        }
    }
    let h = f.height as f64;
    legend(&mut f, [MARGIN, h - 12.0], classes);
    f
}

/// Stacked bars side by side, one legend of stack names.
pub fn bars(title: &str, panels: &[Bars]) -> Figure {
    let size = [360.0, 280.0];
    let mut f = figure_with_title(title, size[0] * panels.len().max(1) as f64, size[1] + 80.0);
    for (k, p) in panels.iter().enumerate() {
        let hi = p
            .values
            .iter()
            .map(|v| v.iter().sum::<f64>())
            .fold(0.0, f64::max);
        let (_, hi) = range(std::iter::once(hi), true);
        let [x, y, w, h] = axes(
            &mut f,
            [k as f64 * size[0], 40.0],
            size,
            0.0,
            hi,
            &p.title,
            "pairs",
        );
        let n = p.x_labels.len().max(1);
        let bw = w / n as f64 * 0.6;
        for (i, l) in p.x_labels.iter().enumerate() {
            let cx = x + w * (i as f64 + 0.5) / n as f64;
            f.text([cx, y + h + 14.0], l, LABEL, Anchor::Middle);
            let mut base = 0.0;
            for (s, v) in p.values[i].iter().enumerate() {
                let top = y + h - h * (base + v) / hi;
                let bottom = y + h - h * base / hi;
                if *v > 0.0 {
                    f.rect(
                        cx - bw / 2.0,
                        top,
                        bw,
                        bottom - top,
                        PALETTE[s % PALETTE.len()],
                        None,
                    );
                }
                base += v;
            }
        }
    }
    let names: Vec<String> = panels.first().map_or(vec![], |p| p.stacks.clone());
    let h = f.height as f64;
    legend(&mut f, [MARGIN, h - 12.0], &names);
    f
}
