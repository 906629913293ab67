//! The chart types ccl's reports need, each a grid of panels in one figure: recall heatmaps
//! with their values written in, line charts over the steps with mean ± std error bars,
//! scatter plots of embeddings, and stacked bars. Axes, ticks and series come from
//! `plotters`; every label is laid out at its measured width, so none is cut.

use super::style::{font, rgb, text_width, Color, BLACK, GREY, LIGHT, PALETTE, WHITE};
use plotters::coord::ranged1d::SegmentedCoord;
use plotters::coord::types::{RangedCoordf64, RangedCoordi32};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{Color as _, FontTransform};

/// One heatmap panel: a matrix with row and column labels.
#[derive(Clone, Debug)]
pub struct Heatmap {
    pub title: String,
    pub rows: Vec<String>,
    pub columns: Vec<String>,
    /// Values in [0, 100]; `None` cells stay blank.
    pub values: Vec<Vec<Option<f64>>>,
}

/// One curve: a mean per x label and, where several seeds made it, their standard deviation.
#[derive(Clone, Debug)]
pub struct Series {
    pub name: String,
    pub mean: Vec<Option<f64>>,
    /// Empty, or one entry per x label; an error bar is drawn where it is `Some`.
    pub std: Vec<Option<f64>>,
}

impl Series {
    /// (x index, mean − std, mean, mean + std) of every error bar.
    pub fn error_bars(&self) -> Vec<(usize, f64, f64, f64)> {
        self.mean
            .iter()
            .zip(&self.std)
            .enumerate()
            .filter_map(|(i, (m, s))| Some((i, (*m)? - (*s)?, (*m)?, (*m)? + (*s)?)))
            .collect()
    }
}

/// One line-chart panel.
#[derive(Clone, Debug)]
pub struct Lines {
    pub title: String,
    pub x_labels: Vec<String>,
    pub y_label: String,
    pub series: Vec<Series>,
}

/// One scatter panel: points and their class (an index into the figure's class names).
#[derive(Clone, Debug)]
pub struct Scatter {
    pub title: String,
    pub points: Vec<[f64; 2]>,
    pub classes: Vec<usize>,
}

/// One stacked-bar panel: a bar per x label, a segment per stack.
#[derive(Clone, Debug)]
pub struct Bars {
    pub title: String,
    pub x_labels: Vec<String>,
    pub stacks: Vec<String>,
    /// values[x][stack].
    pub values: Vec<Vec<f64>>,
}

/// What a figure shows; the figure's size follows from it.
#[derive(Clone, Debug)]
pub enum Chart {
    Heatmaps {
        title: String,
        /// What the rows and the columns are (axis titles).
        axes: [String; 2],
        panels: Vec<Heatmap>,
        columns: usize,
    },
    Lines {
        title: String,
        x_axis: String,
        panels: Vec<Lines>,
    },
    Scatters {
        title: String,
        panels: Vec<Scatter>,
        classes: Vec<String>,
        columns: usize,
    },
    Bars {
        title: String,
        x_axis: String,
        y_axis: String,
        panels: Vec<Bars>,
    },
}

/// Text sizes and spacing, in logical pixels (the SVG's).
const TITLE: f64 = 16.0;
const LABEL: f64 = 12.0;
const TICK: f64 = 11.0;
const MARGIN: f64 = 16.0;
const HEAD: f64 = 40.0;
const LINE_PANEL: [f64; 2] = [440.0, 320.0];
const BAR_PANEL: [f64; 2] = [380.0, 300.0];
const SCATTER_SIDE: f64 = 320.0;

type Drawn<DB> = Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// Draws in logical pixels on an area `scale` times as large.
struct Pen<'a, DB: DrawingBackend> {
    area: &'a DrawingArea<DB, Shift>,
    s: f64,
}

impl<DB: DrawingBackend> Pen<'_, DB> {
    fn px(&self, v: f64) -> i32 {
        (v * self.s).round() as i32
    }

    fn rect(
        &self,
        x: f64,
        y: f64,
        w: f64,
        h: f64,
        fill: Option<Color>,
        stroke: Option<Color>,
    ) -> Drawn<DB> {
        let corners = [(self.px(x), self.px(y)), (self.px(x + w), self.px(y + h))];
        if let Some(fill) = fill {
            self.area
                .draw(&Rectangle::new(corners, rgb(fill).filled()))?;
        }
        if let Some(c) = stroke {
            let style = rgb(c).stroke_width(self.px(1.0).max(1) as u32);
            self.area.draw(&Rectangle::new(corners, style))?;
        }
        Ok(())
    }

    fn text(
        &self,
        at: [f64; 2],
        text: &str,
        size: f64,
        color: Color,
        h: HPos,
        vertical: bool,
    ) -> Drawn<DB> {
        let mut style = font(size, self.s)
            .color(&rgb(color))
            .pos(Pos::new(h, VPos::Center));
        if vertical {
            style = style.transform(FontTransform::Rotate270);
        }
        let at = (self.px(at[0]), self.px(at[1]));
        self.area.draw(&Text::new(text.to_string(), at, style))
    }

    fn title(&self, width: f64, title: &str) -> Drawn<DB> {
        self.text(
            [width / 2.0, 22.0],
            title,
            TITLE,
            BLACK,
            HPos::Center,
            false,
        )
    }

    /// Swatches and names in rows from `top`, as [`legend_rows`] laid them out.
    fn legend(&self, top: f64, width: f64, names: &[String]) -> Drawn<DB> {
        for (r, row) in legend_rows(names, width).iter().enumerate() {
            let y = top + 10.0 + r as f64 * 20.0;
            for &(k, x) in row {
                self.rect(
                    x,
                    y - 6.0,
                    12.0,
                    12.0,
                    Some(PALETTE[k % PALETTE.len()]),
                    None,
                )?;
                self.text([x + 18.0, y], &names[k], LABEL, BLACK, HPos::Left, false)?;
            }
        }
        Ok(())
    }

    /// A sub-area at logical (x, y) of logical size (w, h).
    fn panel(&self, x: f64, y: f64, w: f64, h: f64) -> DrawingArea<DB, Shift> {
        self.area
            .clone()
            .shrink((self.px(x), self.px(y)), (self.px(w), self.px(h)))
    }
}

/// The legend's items in rows that fit `width`: (name index, x of its swatch).
fn legend_rows(names: &[String], width: f64) -> Vec<Vec<(usize, f64)>> {
    let mut rows: Vec<Vec<(usize, f64)>> = vec![];
    let mut x = MARGIN;
    for (k, n) in names.iter().enumerate() {
        let w = 18.0 + text_width(n, LABEL) + 20.0;
        if rows.is_empty() || (x + w > width - MARGIN && x > MARGIN) {
            rows.push(vec![]);
            x = MARGIN;
        }
        rows.last_mut().expect("pushed above").push((k, x));
        x += w;
    }
    rows
}

fn legend_height(names: &[String], width: f64) -> f64 {
    legend_rows(names, width).len() as f64 * 20.0 + 16.0
}

fn grid(n: usize, columns: usize) -> (usize, usize) {
    let c = columns.clamp(1, n.max(1));
    (c, n.div_ceil(c).max(1))
}

/// White → blue for 0 → 100.
fn ramp(v: f64) -> Color {
    let t = (v / 100.0).clamp(0.0, 1.0);
    let mix = |a: f64, b: f64| (a + t * (b - a)).round() as u8;
    [mix(247.0, 8.0), mix(251.0, 69.0), mix(255.0, 148.0)]
}

/// Where a heatmap figure puts things, from its labels' measured widths.
#[derive(Clone, Copy, Debug)]
pub struct HeatmapLayout {
    /// Width left of the cells: the rows' axis title and the widest row label.
    pub row_labels: f64,
    pub cell_width: f64,
    pub cell_height: f64,
    pub panel_width: f64,
    pub panel_height: f64,
}

/// Space between a column label and its cell's edges.
pub const LABEL_PADDING: f64 = 6.0;

impl HeatmapLayout {
    pub fn of(panels: &[Heatmap]) -> HeatmapLayout {
        let widest = |labels: &mut dyn Iterator<Item = &String>| {
            labels.map(|l| text_width(l, LABEL)).fold(0.0, f64::max)
        };
        let (nr, nc) = panels.iter().fold((1, 1), |(r, c), p| {
            (r.max(p.rows.len()), c.max(p.columns.len()))
        });
        let row_labels = 24.0 + widest(&mut panels.iter().flat_map(|p| p.rows.iter())) + 10.0;
        let mut cell_width = (widest(&mut panels.iter().flat_map(|p| p.columns.iter()))
            + 2.0 * LABEL_PADDING)
            .max(text_width("100", LABEL) + 2.0 * LABEL_PADDING)
            .max(44.0);
        let title = widest(&mut panels.iter().map(|p| &p.title));
        cell_width = cell_width.max((title - row_labels) / nc as f64);
        HeatmapLayout {
            row_labels,
            cell_width,
            cell_height: 32.0,
            panel_width: row_labels + nc as f64 * cell_width + MARGIN,
            panel_height: 64.0 + nr as f64 * 32.0 + 12.0,
        }
    }
}

/// Height of the colour bar under a heatmap figure.
const COLOUR_BAR: f64 = 56.0;

impl Chart {
    /// The figure's size in logical pixels.
    pub fn size(&self) -> (f64, f64) {
        let title_width = |t: &str| text_width(t, TITLE) + 2.0 * MARGIN;
        match self {
            Chart::Heatmaps {
                title,
                panels,
                columns,
                ..
            } => {
                let l = HeatmapLayout::of(panels);
                let (gc, gr) = grid(panels.len(), *columns);
                let w = (gc as f64 * l.panel_width + MARGIN).max(title_width(title));
                (w, HEAD + gr as f64 * l.panel_height + COLOUR_BAR)
            }
            Chart::Lines { title, panels, .. } => {
                let w = (panels.len().max(1) as f64 * LINE_PANEL[0]).max(title_width(title));
                (w, HEAD + LINE_PANEL[1] + legend_height(&self.legend(), w))
            }
            Chart::Scatters {
                title,
                panels,
                columns,
                ..
            } => {
                let (gc, gr) = grid(panels.len(), *columns);
                let w = (gc as f64 * SCATTER_SIDE).max(title_width(title));
                let legend = legend_height(&self.legend(), w);
                (w, HEAD + gr as f64 * SCATTER_SIDE + legend)
            }
            Chart::Bars { title, panels, .. } => {
                let w = (panels.len().max(1) as f64 * BAR_PANEL[0]).max(title_width(title));
                (w, HEAD + BAR_PANEL[1] + legend_height(&self.legend(), w))
            }
        }
    }

    /// The names the legend lists: the series, classes or stacks (heatmaps have a colour bar).
    fn legend(&self) -> Vec<String> {
        match self {
            Chart::Heatmaps { .. } => vec![],
            Chart::Lines { panels, .. } => panels.first().map_or(vec![], |p| {
                p.series.iter().map(|s| s.name.clone()).collect()
            }),
            Chart::Scatters { classes, .. } => classes.clone(),
            Chart::Bars { panels, .. } => panels.first().map_or(vec![], |p| p.stacks.clone()),
        }
    }

    /// Draws the chart on `area`, which is `scale` times the logical size.
    pub fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>, scale: f64) -> Drawn<DB> {
        let pen = Pen { area, s: scale };
        area.fill(&rgb(WHITE))?;
        let (width, height) = self.size();
        match self {
            Chart::Heatmaps {
                title,
                axes,
                panels,
                columns,
            } => {
                pen.title(width, title)?;
                draw_heatmaps(&pen, axes, panels, *columns)?;
                colour_bar(&pen, [MARGIN, height - COLOUR_BAR + 8.0])
            }
            Chart::Lines {
                title,
                x_axis,
                panels,
            } => {
                pen.title(width, title)?;
                for (k, p) in panels.iter().enumerate() {
                    let area =
                        pen.panel(k as f64 * LINE_PANEL[0], HEAD, LINE_PANEL[0], LINE_PANEL[1]);
                    draw_lines(&area, scale, x_axis, p)?;
                }
                pen.legend(HEAD + LINE_PANEL[1], width, &self.legend())
            }
            Chart::Scatters {
                title,
                panels,
                classes,
                columns,
            } => {
                pen.title(width, title)?;
                let (gc, gr) = grid(panels.len(), *columns);
                for (k, p) in panels.iter().enumerate() {
                    let (x, y) = ((k % gc) as f64, (k / gc) as f64);
                    let area = pen.panel(
                        x * SCATTER_SIDE,
                        HEAD + y * SCATTER_SIDE,
                        SCATTER_SIDE,
                        SCATTER_SIDE,
                    );
                    draw_scatter(&area, scale, p)?;
                }
                pen.legend(HEAD + gr as f64 * SCATTER_SIDE, width, classes)
            }
            Chart::Bars {
                title,
                x_axis,
                y_axis,
                panels,
            } => {
                pen.title(width, title)?;
                for (k, p) in panels.iter().enumerate() {
                    let area = pen.panel(k as f64 * BAR_PANEL[0], HEAD, BAR_PANEL[0], BAR_PANEL[1]);
                    draw_bars(&area, scale, [x_axis, y_axis], p)?;
                }
                pen.legend(HEAD + BAR_PANEL[1], width, &self.legend())
            }
        }
    }
}

fn draw_heatmaps<DB: DrawingBackend>(
    pen: &Pen<DB>,
    axes: &[String; 2],
    panels: &[Heatmap],
    columns: usize,
) -> Drawn<DB> {
    let l = HeatmapLayout::of(panels);
    let (gc, _) = grid(panels.len(), columns);
    for (k, p) in panels.iter().enumerate() {
        let ox = MARGIN + (k % gc) as f64 * l.panel_width;
        let oy = HEAD + (k / gc) as f64 * l.panel_height;
        let left = ox + l.row_labels;
        let cells_w = p.columns.len() as f64 * l.cell_width;
        let top = oy + 64.0;
        pen.text(
            [left + cells_w / 2.0, oy + 12.0],
            &p.title,
            LABEL,
            BLACK,
            HPos::Center,
            false,
        )?;
        pen.text(
            [left + cells_w / 2.0, oy + 32.0],
            &axes[1],
            TICK,
            GREY,
            HPos::Center,
            false,
        )?;
        for (j, c) in p.columns.iter().enumerate() {
            let x = left + (j as f64 + 0.5) * l.cell_width;
            pen.text([x, oy + 50.0], c, LABEL, BLACK, HPos::Center, false)?;
        }
        let rows_h = p.rows.len() as f64 * l.cell_height;
        pen.text(
            [ox + 8.0, top + rows_h / 2.0],
            &axes[0],
            TICK,
            GREY,
            HPos::Center,
            true,
        )?;
        for (i, r) in p.rows.iter().enumerate() {
            let y = top + i as f64 * l.cell_height;
            pen.text(
                [left - 6.0, y + l.cell_height / 2.0],
                r,
                LABEL,
                BLACK,
                HPos::Right,
                false,
            )?;
            for j in 0..p.columns.len() {
                let x = left + j as f64 * l.cell_width;
                let v = p
                    .values
                    .get(i)
                    .and_then(|row| row.get(j))
                    .copied()
                    .flatten();
                pen.rect(
                    x,
                    y,
                    l.cell_width,
                    l.cell_height,
                    Some(v.map_or(WHITE, ramp)),
                    Some(LIGHT),
                )?;
                if let Some(v) = v {
                    let ink = if v > 55.0 { WHITE } else { BLACK };
                    let at = [x + l.cell_width / 2.0, y + l.cell_height / 2.0];
                    pen.text(at, &format!("{v:.1}"), TICK, ink, HPos::Center, false)?;
                }
            }
        }
    }
    Ok(())
}

/// The 0–100 colour scale of the heatmaps, with its unit.
fn colour_bar<DB: DrawingBackend>(pen: &Pen<DB>, at: [f64; 2]) -> Drawn<DB> {
    let (w, h) = (200.0, 10.0);
    let x0 = at[0] + 96.0;
    pen.text(
        [at[0], at[1] + h / 2.0],
        "Recall@1 (%)",
        LABEL,
        BLACK,
        HPos::Left,
        false,
    )?;
    for i in 0..100 {
        let x = x0 + w * i as f64 / 100.0;
        pen.rect(
            x,
            at[1],
            w / 100.0 + 0.5,
            h,
            Some(ramp(i as f64 + 0.5)),
            None,
        )?;
    }
    pen.rect(x0, at[1], w, h, None, Some(GREY))?;
    for v in [0.0, 25.0, 50.0, 75.0, 100.0] {
        let x = x0 + w * v / 100.0;
        pen.text(
            [x, at[1] + h + 10.0],
            &format!("{v:.0}"),
            TICK,
            BLACK,
            HPos::Center,
            false,
        )?;
    }
    Ok(())
}

/// A round axis range over `values` (with 0 in it when `floor_zero`).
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
    let span = (hi - lo).max(1.0);
    let step = 10f64.powf((span / 4.0).log10().floor());
    lo = (lo / step).floor() * step;
    hi = ((hi / step).ceil() * step).max(lo + step);
    (lo, hi)
}

/// A chart over the categories `x_labels` (one per step) and `y`, with its axes, ticks and
/// axis titles drawn.
fn category_chart<'a, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, Shift>,
    s: f64,
    title: &str,
    x_labels: &[String],
    y: std::ops::Range<f64>,
    axes: [&str; 2],
) -> Result<CategoryChart<'a, DB>, DrawingAreaErrorKind<DB::ErrorType>> {
    let px = |v: f64| (v * s).round() as u32;
    let n = x_labels.len().max(1) as i32;
    // A segmented range holds both of its ends: 0..n - 1 is n categories.
    let mut chart = ChartBuilder::on(area)
        .caption(title, font(LABEL, s))
        .margin(px(10.0))
        .x_label_area_size(px(40.0))
        .y_label_area_size(px(56.0))
        .build_cartesian_2d((0..n - 1).into_segmented(), y)?;
    let name = |v: &SegmentValue<i32>| match v {
        SegmentValue::CenterOf(i) => x_labels.get(*i as usize).cloned().unwrap_or_default(),
        _ => String::new(),
    };
    chart
        .configure_mesh()
        .disable_x_mesh()
        .light_line_style(rgb(WHITE))
        .bold_line_style(rgb(LIGHT).stroke_width(px(1.0)))
        .axis_style(rgb(GREY).stroke_width(px(1.0)))
        .x_labels(n as usize)
        .x_label_formatter(&name)
        .y_labels(6)
        .y_label_formatter(&|v| format!("{v:.0}"))
        .x_desc(axes[0])
        .y_desc(axes[1])
        .label_style(font(TICK, s))
        .axis_desc_style(font(LABEL, s))
        .draw()?;
    Ok(chart)
}

type CategoryChart<'a, DB> =
    ChartContext<'a, DB, Cartesian2d<SegmentedCoord<RangedCoordi32>, RangedCoordf64>>;

fn draw_lines<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    s: f64,
    x_axis: &str,
    p: &Lines,
) -> Drawn<DB> {
    let px = |v: f64| (v * s).round() as u32;
    let all = p.series.iter().flat_map(|series| {
        let bars = series
            .error_bars()
            .into_iter()
            .flat_map(|(_, lo, _, hi)| [lo, hi]);
        series.mean.iter().flatten().copied().chain(bars)
    });
    let (lo, hi) = range(all, true);
    let mut chart = category_chart(area, s, &p.title, &p.x_labels, lo..hi, [x_axis, &p.y_label])?;
    for (k, series) in p.series.iter().enumerate() {
        let color = rgb(PALETTE[k % PALETTE.len()]);
        let points: Vec<(SegmentValue<i32>, f64)> = series
            .mean
            .iter()
            .enumerate()
            .filter_map(|(i, v)| Some((SegmentValue::CenterOf(i as i32), (*v)?)))
            .collect();
        chart.draw_series(LineSeries::new(points.clone(), color.stroke_width(px(2.0))))?;
        chart.draw_series(
            points
                .iter()
                .map(|at| Circle::new(at.clone(), px(3.0), color.filled())),
        )?;
        chart.draw_series(series.error_bars().into_iter().map(|(i, lo, m, hi)| {
            let x = SegmentValue::CenterOf(i as i32);
            ErrorBar::new_vertical(x, lo, m, hi, color.stroke_width(px(1.5)), px(8.0))
        }))?;
    }
    Ok(())
}

fn draw_bars<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    s: f64,
    axes: [&String; 2],
    p: &Bars,
) -> Drawn<DB> {
    let px = |v: f64| (v * s).round() as u32;
    let top = p
        .values
        .iter()
        .map(|v| v.iter().sum::<f64>())
        .fold(0.0, f64::max);
    let (_, hi) = range(std::iter::once(top), true);
    let mut chart = category_chart(area, s, &p.title, &p.x_labels, 0.0..hi, [axes[0], axes[1]])?;
    let n = p.x_labels.len().max(1);
    let gap = px(BAR_PANEL[0] / n as f64 * 0.2);
    for (i, values) in p.values.iter().enumerate() {
        let mut base = 0.0;
        for (k, v) in values.iter().enumerate() {
            if *v > 0.0 {
                let corners = [
                    (SegmentValue::Exact(i as i32), base),
                    (SegmentValue::Exact(i as i32 + 1), base + v),
                ];
                let mut bar = Rectangle::new(corners, rgb(PALETTE[k % PALETTE.len()]).filled());
                bar.set_margin(0, 0, gap, gap);
                chart.draw_series(std::iter::once(bar))?;
            }
            base += v;
        }
    }
    Ok(())
}

fn draw_scatter<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    s: f64,
    p: &Scatter,
) -> Drawn<DB> {
    let px = |v: f64| (v * s).round() as u32;
    let bound = |d: usize| {
        let (a, b) = p
            .points
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), q| {
                (a.min(q[d]), b.max(q[d]))
            });
        if a.is_finite() {
            let pad = ((b - a) * 0.05).max(1e-9);
            (a - pad)..(b + pad)
        } else {
            -1.0..1.0
        }
    };
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, font(LABEL, s))
        .margin(px(10.0))
        .x_label_area_size(px(24.0))
        .y_label_area_size(px(24.0))
        .build_cartesian_2d(bound(0), bound(1))?;
    chart
        .configure_mesh()
        .disable_mesh()
        .axis_style(rgb(GREY).stroke_width(px(1.0)))
        .x_labels(0)
        .y_labels(0)
        .x_desc("t-SNE 1")
        .y_desc("t-SNE 2")
        .axis_desc_style(font(TICK, s))
        .draw()?;
    chart.draw_series(p.points.iter().zip(&p.classes).map(|(q, &c)| {
        Circle::new(
            (q[0], q[1]),
            px(2.0),
            rgb(PALETTE[c % PALETTE.len()]).filled(),
        )
    }))?;
    Ok(())
}

/// Heatmaps side by side (`columns` per row of panels); `axes` say what rows and columns are.
pub fn heatmaps(title: &str, axes: [&str; 2], panels: Vec<Heatmap>, columns: usize) -> Chart {
    Chart::Heatmaps {
        title: title.into(),
        axes: axes.map(String::from),
        panels,
        columns,
    }
}

/// Line charts side by side over the same x labels, one legend for all (series share names
/// and colours).
pub fn lines(title: &str, x_axis: &str, panels: Vec<Lines>) -> Chart {
    Chart::Lines {
        title: title.into(),
        x_axis: x_axis.into(),
        panels,
    }
}

/// Scatter plots side by side (`columns` per row), one legend of class names.
pub fn scatters(title: &str, panels: Vec<Scatter>, classes: &[String], columns: usize) -> Chart {
    Chart::Scatters {
        title: title.into(),
        panels,
        classes: classes.to_vec(),
        columns,
    }
}

/// Stacked bars side by side, one legend of stack names.
pub fn bars(title: &str, axes: [&str; 2], panels: Vec<Bars>) -> Chart {
    Chart::Bars {
        title: title.into(),
        x_axis: axes[0].into(),
        y_axis: axes[1].into(),
        panels,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plot::Figure;

    fn names(n: &[&str]) -> Vec<String> {
        n.iter().map(|s| s.to_string()).collect()
    }

    /// The texts of an SVG's `<text>` elements.
    fn svg_texts(svg: &str) -> Vec<String> {
        svg.split("<text")
            .skip(1)
            .filter_map(|t| {
                Some(
                    t.split_once('>')?
                        .1
                        .split_once("</text>")?
                        .0
                        .trim()
                        .to_string(),
                )
            })
            .collect()
    }

    #[test]
    fn every_heatmap_label_fits_its_cell() {
        let envs = names(&[
            "oxford",
            "dcc",
            "riverside",
            "inhouse",
            "a-much-longer-site-name",
        ]);
        let panel = Heatmap {
            title: "fine-tuning (n=3)".into(),
            rows: envs.clone(),
            columns: envs.clone(),
            values: vec![vec![Some(99.9); 5]; 5],
        };
        let l = HeatmapLayout::of(std::slice::from_ref(&panel));
        for c in &envs {
            let w = text_width(c, LABEL);
            assert!(w > 10.0, "{c}: measured {w} px");
            assert!(
                w + 2.0 * LABEL_PADDING <= l.cell_width + 1e-9,
                "{c}: {w} in {}",
                l.cell_width
            );
            assert!(w + 24.0 < l.row_labels, "{c}: {w} beside {}", l.row_labels);
        }
        assert!(text_width("99.9", TICK) < l.cell_width);
        // A proportional font: "riverside" is wider than "dcc" by more than its 6 letters'
        // share of a monospaced width would make it.
        assert!(text_width("riverside", LABEL) > 2.0 * text_width("dcc", LABEL));
        let fig = Figure::new(heatmaps("t", ["trained on", "tested on"], vec![panel], 4));
        let svg = fig.to_svg().unwrap();
        let texts = svg_texts(&svg);
        for c in &envs {
            assert!(texts.contains(c), "{c} is not drawn whole: {texts:?}");
        }
        assert!(svg.contains("font-family=\"DejaVu Sans\""));
    }

    #[test]
    fn error_bars_where_seeds_spread_and_the_same_bytes_twice() {
        let series = |std: Vec<Option<f64>>| Series {
            name: "fine-tuning".into(),
            mean: vec![Some(50.0), Some(40.0), None],
            std,
        };
        assert!(series(vec![]).error_bars().is_empty());
        let spread = series(vec![Some(2.0), Some(3.0), Some(1.0)]);
        assert_eq!(
            spread.error_bars(),
            vec![(0, 48.0, 50.0, 52.0), (1, 37.0, 40.0, 43.0)]
        );
        let fig = |s: Series| {
            Figure::new(lines(
                "curves",
                "after training on",
                vec![Lines {
                    title: "R@1".into(),
                    x_labels: names(&["oxford", "dcc", "riverside"]),
                    y_label: "R@1 (%)".into(),
                    series: vec![s],
                }],
            ))
        };
        let with = fig(spread).to_png().unwrap();
        let without = fig(series(vec![])).to_png().unwrap();
        assert_eq!(
            (with.width(), with.height()),
            (without.width(), without.height())
        );
        assert!(with != without, "error bars drew nothing");
        assert_eq!(fig(series(vec![])).to_png().unwrap(), without);
        let texts = svg_texts(&fig(series(vec![])).to_svg().unwrap());
        for t in ["after training on", "R@1 (%)", "riverside", "fine-tuning"] {
            assert!(texts.iter().any(|x| x == t), "{t}: {texts:?}");
        }
    }
}
