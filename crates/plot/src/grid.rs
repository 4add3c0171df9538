//! Grid plots: a rows × cols board of cells, filled as a heatmap (one value per cell, or four
//! per cell drawn as triangles toward the four edges), with a colour bar, arrows and labels.

use crate::colour::{Colormap, Rgb};
use crate::{ensure_font, format_tick, Area, PlotError, FONT};
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::path::Path;

/// What fills the cells. Row 0 is the top row; values are row-major. NaN leaves a cell (or a
/// quarter) grey, for masked entries such as terminal states.
#[derive(Debug, Clone, Default)]
pub enum Fill {
    #[default]
    None,
    /// One value per cell.
    Cells(Vec<f64>),
    /// Four values per cell, `[up, down, left, right]`, drawn as the triangle between the
    /// cell's centre and that edge (per-state-action values of a grid world).
    Quarters(Vec<[f64; 4]>),
    /// A fixed colour per cell (`None`: white).
    Colours(Vec<Option<Rgb>>),
}

/// An arrow from a cell's centre, `dx` to the right and `dy` upward, in cell widths.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Arrow {
    pub row: usize,
    pub col: usize,
    pub dx: f64,
    pub dy: f64,
    pub colour: Rgb,
}

impl Arrow {
    pub fn new(row: usize, col: usize, dx: f64, dy: f64) -> Self {
        Arrow {
            row,
            col,
            dx,
            dy,
            colour: (20, 20, 20),
        }
    }
    pub fn colour(mut self, c: Rgb) -> Self {
        self.colour = c;
        self
    }
}

/// Text centred in a cell (or, with [`corner`](CellLabel::corner), small in its upper-left
/// corner, out of the way of arrows).
#[derive(Debug, Clone, PartialEq)]
pub struct CellLabel {
    pub row: usize,
    pub col: usize,
    pub text: String,
    pub colour: Rgb,
    pub corner: bool,
}

impl CellLabel {
    pub fn new(row: usize, col: usize, text: impl Into<String>) -> Self {
        CellLabel {
            row,
            col,
            text: text.into(),
            colour: (0, 0, 0),
            corner: false,
        }
    }
    pub fn colour(mut self, c: Rgb) -> Self {
        self.colour = c;
        self
    }
    pub fn corner(mut self) -> Self {
        self.corner = true;
        self
    }
}

const MASKED: RGBColor = RGBColor(205, 205, 205);
const LINES: RGBColor = RGBColor(150, 150, 150);

/// A board of cells with a heatmap fill, a colour bar, arrows, labels and highlighted cells.
#[derive(Debug, Clone)]
pub struct GridPlot {
    title: String,
    rows: usize,
    cols: usize,
    fill: Fill,
    colormap: Colormap,
    range: Option<(f64, f64)>,
    log_colour: bool,
    colour_bar: Option<String>,
    arrows: Vec<Arrow>,
    labels: Vec<CellLabel>,
    highlights: Vec<(usize, usize, Rgb)>,
}

impl GridPlot {
    pub fn new(title: impl Into<String>, rows: usize, cols: usize) -> Self {
        GridPlot {
            title: title.into(),
            rows,
            cols,
            fill: Fill::None,
            colormap: Colormap::default(),
            range: None,
            log_colour: false,
            colour_bar: None,
            arrows: Vec::new(),
            labels: Vec::new(),
            highlights: Vec::new(),
        }
    }
    pub fn fill(mut self, f: Fill) -> Self {
        self.fill = f;
        self
    }
    pub fn colormap(mut self, m: Colormap) -> Self {
        self.colormap = m;
        self
    }
    /// Fixes the colour range; otherwise it spans the finite values.
    pub fn range(mut self, lo: f64, hi: f64) -> Self {
        self.range = Some((lo, hi));
        self
    }
    /// Colours by log10 of the value (values ≤ 0 get the low end).
    pub fn log_colour(mut self, on: bool) -> Self {
        self.log_colour = on;
        self
    }
    /// Draws a colour bar with this label beside the board.
    pub fn colour_bar(mut self, label: impl Into<String>) -> Self {
        self.colour_bar = Some(label.into());
        self
    }
    pub fn arrow(mut self, a: Arrow) -> Self {
        self.arrows.push(a);
        self
    }
    pub fn arrows(mut self, a: impl IntoIterator<Item = Arrow>) -> Self {
        self.arrows.extend(a);
        self
    }
    pub fn label(mut self, l: CellLabel) -> Self {
        self.labels.push(l);
        self
    }
    pub fn labels(mut self, l: impl IntoIterator<Item = CellLabel>) -> Self {
        self.labels.extend(l);
        self
    }
    /// Paints a cell in a solid colour over the fill (e.g. terminal states).
    pub fn highlight(mut self, row: usize, col: usize, c: Rgb) -> Self {
        self.highlights.push((row, col, c));
        self
    }

    /// Draws the plot alone to a PNG of `size` pixels.
    pub fn save_png(&self, path: impl AsRef<Path>, size: (u32, u32)) -> Result<(), PlotError> {
        crate::Figure::new(1, 1)
            .panel(self.clone())
            .save_png(path, size)
    }

    pub(crate) fn validate(&self) -> Result<(), PlotError> {
        let what = format!("grid plot '{}'", self.title);
        let n = self.rows * self.cols;
        if n == 0 {
            return Err(PlotError::input(&what, "rows and cols must be at least 1"));
        }
        let len = match &self.fill {
            Fill::None => n,
            Fill::Cells(v) => v.len(),
            Fill::Quarters(v) => v.len(),
            Fill::Colours(v) => v.len(),
        };
        if len != n {
            return Err(PlotError::input(
                &what,
                format!(
                    "the fill has {len} entries, the {}×{} board needs {n}",
                    self.rows, self.cols
                ),
            ));
        }
        let inside = |r: usize, c: usize| r < self.rows && c < self.cols;
        let bad = self
            .arrows
            .iter()
            .map(|a| (a.row, a.col))
            .chain(self.labels.iter().map(|l| (l.row, l.col)))
            .chain(self.highlights.iter().map(|h| (h.0, h.1)))
            .find(|&(r, c)| !inside(r, c));
        if let Some((r, c)) = bad {
            return Err(PlotError::input(
                &what,
                format!(
                    "cell ({r}, {c}) is outside the {}×{} board",
                    self.rows, self.cols
                ),
            ));
        }
        if let Some((lo, hi)) = self.range {
            if !(lo < hi) || (self.log_colour && lo <= 0.0) {
                return Err(PlotError::input(
                    &what,
                    format!("colour range [{lo}, {hi}] is empty (or ≤ 0 with a log colour scale)"),
                ));
            }
        }
        Ok(())
    }

    fn values(&self) -> Vec<f64> {
        match &self.fill {
            Fill::Cells(v) => v.clone(),
            Fill::Quarters(v) => v.iter().flatten().copied().collect(),
            _ => Vec::new(),
        }
    }

    /// The colour range in colour-scale units (log10 when `log_colour`).
    fn scale_range(&self) -> (f64, f64) {
        let t = |v: f64| if self.log_colour { v.log10() } else { v };
        if let Some((lo, hi)) = self.range {
            return (t(lo), t(hi));
        }
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for v in self.values() {
            let x = t(v);
            if x.is_finite() {
                lo = lo.min(x);
                hi = hi.max(x);
            }
        }
        if !lo.is_finite() {
            return (0.0, 1.0);
        }
        if hi - lo < 1e-12 {
            return (lo - 0.5, hi + 0.5);
        }
        (lo, hi)
    }

    fn colour_of(&self, v: f64, (lo, hi): (f64, f64)) -> RGBColor {
        if v.is_nan() {
            return MASKED;
        }
        let x = if self.log_colour {
            if v <= 0.0 {
                lo
            } else {
                v.log10()
            }
        } else {
            v
        };
        let c = self.colormap.at((x - lo) / (hi - lo));
        RGBColor(c.0, c.1, c.2)
    }

    pub(crate) fn draw(&self, area: &Area<'_>) -> Result<(), String> {
        ensure_font().map_err(|e| e.to_string())?;
        let e = |e: DrawingAreaErrorKind<_>| e.to_string();
        let (w, h) = area.dim_in_pixel();
        let fs = (w.min(h) / 26).clamp(10, 17);
        let title_h = if self.title.is_empty() { 4 } else { fs * 2 };
        let (title_area, rest) = area.split_vertically(title_h);
        if !self.title.is_empty() {
            let style = (FONT, fs as f64 + 2.0)
                .into_font()
                .into_text_style(&title_area)
                .pos(Pos::new(HPos::Center, VPos::Center));
            title_area
                .draw(&Text::new(
                    self.title.clone(),
                    ((w / 2) as i32, (title_h / 2) as i32),
                    style,
                ))
                .map_err(e)?;
        }
        let numeric = matches!(self.fill, Fill::Cells(_) | Fill::Quarters(_));
        let bar_w = if numeric && self.colour_bar.is_some() {
            fs * 6
        } else {
            0
        };
        let (rw, rh) = rest.dim_in_pixel();
        let (board, bar) = rest.split_horizontally(rw.saturating_sub(bar_w));
        let pad = 6u32;
        let (bw, bh) = board.dim_in_pixel();
        // Square cells: the board's pixel size is proportional to cols × rows.
        let cell = ((bw.saturating_sub(2 * pad)) as f64 / self.cols as f64)
            .min((bh.saturating_sub(2 * pad)) as f64 / self.rows as f64)
            .max(1.0);
        let gw = (cell * self.cols as f64) as u32;
        let gh = (cell * self.rows as f64) as u32;
        let ml = (bw.saturating_sub(gw)) / 2;
        let mt = (bh.saturating_sub(gh)) / 2;
        let mut chart = ChartBuilder::on(&board)
            .margin_left(ml)
            .margin_right(bw.saturating_sub(gw + ml))
            .margin_top(mt)
            .margin_bottom(bh.saturating_sub(gh + mt))
            .build_cartesian_2d(0f64..self.cols as f64, 0f64..self.rows as f64)
            .map_err(e)?;
        let range = self.scale_range();
        let rows = self.rows;
        let corners = |r: usize, c: usize| {
            let x0 = c as f64;
            let y0 = (rows - r - 1) as f64;
            (x0, y0, x0 + 1.0, y0 + 1.0)
        };
        // Fill.
        for r in 0..self.rows {
            for c in 0..self.cols {
                let i = r * self.cols + c;
                let (x0, y0, x1, y1) = corners(r, c);
                let (cx, cy) = (x0 + 0.5, y0 + 0.5);
                match &self.fill {
                    Fill::None => {}
                    Fill::Cells(v) => {
                        let col = self.colour_of(v[i], range);
                        chart
                            .draw_series(std::iter::once(Rectangle::new(
                                [(x0, y0), (x1, y1)],
                                col.filled(),
                            )))
                            .map_err(e)?;
                    }
                    Fill::Colours(v) => {
                        if let Some(k) = v[i] {
                            chart
                                .draw_series(std::iter::once(Rectangle::new(
                                    [(x0, y0), (x1, y1)],
                                    RGBColor(k.0, k.1, k.2).filled(),
                                )))
                                .map_err(e)?;
                        }
                    }
                    Fill::Quarters(v) => {
                        let tris = [
                            [(x0, y1), (x1, y1), (cx, cy)], // up
                            [(x0, y0), (x1, y0), (cx, cy)], // down
                            [(x0, y0), (x0, y1), (cx, cy)], // left
                            [(x1, y0), (x1, y1), (cx, cy)], // right
                        ];
                        for (k, t) in tris.iter().enumerate() {
                            let col = self.colour_of(v[i][k], range);
                            chart
                                .draw_series(std::iter::once(Polygon::new(
                                    t.to_vec(),
                                    col.filled(),
                                )))
                                .map_err(e)?;
                        }
                        chart
                            .draw_series([
                                PathElement::new(vec![(x0, y0), (x1, y1)], WHITE.stroke_width(1)),
                                PathElement::new(vec![(x0, y1), (x1, y0)], WHITE.stroke_width(1)),
                            ])
                            .map_err(e)?;
                    }
                }
            }
        }
        for &(r, c, k) in &self.highlights {
            let (x0, y0, x1, y1) = corners(r, c);
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(x0, y0), (x1, y1)],
                    RGBColor(k.0, k.1, k.2).filled(),
                )))
                .map_err(e)?;
        }
        // Cell borders.
        for r in 0..self.rows {
            for c in 0..self.cols {
                let (x0, y0, x1, y1) = corners(r, c);
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(x0, y0), (x1, y1)],
                        LINES.stroke_width(1),
                    )))
                    .map_err(e)?;
            }
        }
        // Arrows: a shaft and a triangular head, head size proportional to the length.
        for a in &self.arrows {
            let len = (a.dx * a.dx + a.dy * a.dy).sqrt();
            if len < 1e-3 {
                continue;
            }
            let (x0, y0, _, _) = corners(a.row, a.col);
            let (cx, cy) = (x0 + 0.5, y0 + 0.5);
            let (ux, uy) = (a.dx / len, a.dy / len);
            let head = (0.35 * len).clamp(0.04, 0.14);
            let tip = (cx + a.dx, cy + a.dy);
            let base = (tip.0 - ux * head, tip.1 - uy * head);
            let half = head * 0.55;
            let col = RGBColor(a.colour.0, a.colour.1, a.colour.2);
            let width = if cell > 40.0 { 2 } else { 1 };
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![(cx, cy), base],
                    col.stroke_width(width),
                )))
                .map_err(e)?;
            chart
                .draw_series(std::iter::once(Polygon::new(
                    vec![
                        tip,
                        (base.0 - uy * half, base.1 + ux * half),
                        (base.0 + uy * half, base.1 - ux * half),
                    ],
                    col.filled(),
                )))
                .map_err(e)?;
        }
        // Labels.
        let label_size = (cell * 0.42).clamp(8.0, fs as f64 + 2.0);
        for l in &self.labels {
            let (x0, y0, _, _) = corners(l.row, l.col);
            let (size, at) = if l.corner {
                (label_size * 0.75, (x0 + 0.2, y0 + 0.78))
            } else {
                (label_size, (x0 + 0.5, y0 + 0.5))
            };
            let style = (FONT, size)
                .into_font()
                .color(&RGBColor(l.colour.0, l.colour.1, l.colour.2))
                .pos(Pos::new(HPos::Center, VPos::Center));
            chart
                .draw_series(std::iter::once(Text::new(l.text.clone(), at, style)))
                .map_err(e)?;
        }
        // Colour bar.
        if bar_w > 0 {
            let (lo, hi) = range;
            let label = self.colour_bar.clone().unwrap_or_default();
            // The label sits above the bar, horizontally, so it never spills into a
            // neighbouring panel.
            let (bw_px, _) = bar.dim_in_pixel();
            let label_style = (FONT, fs as f64)
                .into_font()
                .into_text_style(&bar)
                .pos(Pos::new(HPos::Center, VPos::Bottom));
            bar.draw(&Text::new(
                label,
                ((bw_px / 2) as i32, (mt + pad) as i32 - 2),
                label_style,
            ))
            .map_err(e)?;
            let mut cb = ChartBuilder::on(&bar)
                .margin_top(mt + pad + 6)
                .margin_bottom(mt + pad)
                .margin_right(4)
                .right_y_label_area_size(fs * 4)
                .build_cartesian_2d(0f64..1f64, lo..hi)
                .map_err(e)?;
            let steps = 64;
            cb.draw_series((0..steps).map(|k| {
                let a = lo + (hi - lo) * k as f64 / steps as f64;
                let b = lo + (hi - lo) * (k + 1) as f64 / steps as f64;
                let c = self.colormap.at((k as f64 + 0.5) / steps as f64);
                Rectangle::new([(0.0, a), (1.0, b)], RGBColor(c.0, c.1, c.2).filled())
            }))
            .map_err(e)?;
            let log = self.log_colour;
            let fmt = move |v: &f64| format_tick(if log { 10f64.powf(*v) } else { *v });
            cb.configure_mesh()
                .disable_x_mesh()
                .disable_y_mesh()
                .x_labels(0)
                .y_labels(5)
                .y_label_formatter(&fmt)
                .label_style((FONT, fs))
                .draw()
                .map_err(e)?;
        }
        let _ = rh;
        Ok(())
    }
}
