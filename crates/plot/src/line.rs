//! Line charts: several series, a legend, log or linear axes, an optional second y axis.

use crate::colour::{Rgb, PALETTE};
use crate::{ensure_font, format_tick, Area, PlotError, FONT};
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use std::path::Path;

/// Which y axis a series is drawn against.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Axis {
    #[default]
    Left,
    Right,
}

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LineStyle {
    #[default]
    Solid,
    Dashed,
    /// Unconnected dots (a scatter).
    Points,
    /// A filled, translucent polygon (the points go along the upper edge and back along the
    /// lower one): a ± std band. Push bands before the lines they surround.
    Band,
}

/// One named series of (x, y) points.
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    /// `None` takes the next colour of [`PALETTE`].
    pub colour: Option<Rgb>,
    pub axis: Axis,
    pub style: LineStyle,
    pub width: u32,
}

impl Series {
    pub fn line(name: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Series {
            name: name.into(),
            points,
            colour: None,
            axis: Axis::Left,
            style: LineStyle::Solid,
            width: 2,
        }
    }
    pub fn dashed(name: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Series::line(name, points).style(LineStyle::Dashed)
    }
    pub fn points(name: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Series::line(name, points).style(LineStyle::Points)
    }
    /// The region between `lower` and `upper` (same x values), filled translucently.
    pub fn band(name: impl Into<String>, lower: &[(f64, f64)], upper: &[(f64, f64)]) -> Self {
        let mut pts = upper.to_vec();
        pts.extend(lower.iter().rev().copied());
        Series::line(name, pts).style(LineStyle::Band)
    }
    pub fn colour(mut self, c: Rgb) -> Self {
        self.colour = Some(c);
        self
    }
    pub fn axis(mut self, a: Axis) -> Self {
        self.axis = a;
        self
    }
    pub fn style(mut self, s: LineStyle) -> Self {
        self.style = s;
        self
    }
    pub fn width(mut self, w: u32) -> Self {
        self.width = w;
        self
    }
}

/// Where the legend goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Legend {
    UpperLeft,
    UpperRight,
    LowerLeft,
    #[default]
    LowerRight,
    MiddleRight,
    /// To the right of the plot (and of a second y axis), clear of the data.
    Outside,
    Hidden,
}

/// A line chart. Log axes take log10 of the data (points ≤ 0 are dropped) and label the ticks
/// with the original values.
#[derive(Debug, Clone, Default)]
pub struct LineChart {
    title: String,
    x_label: String,
    y_label: String,
    y2_label: String,
    x_log: bool,
    y_log: bool,
    y2_log: bool,
    x_range: Option<(f64, f64)>,
    y_range: Option<(f64, f64)>,
    y2_range: Option<(f64, f64)>,
    legend: Legend,
    series: Vec<Series>,
}

impl LineChart {
    pub fn new(title: impl Into<String>) -> Self {
        LineChart {
            title: title.into(),
            ..Default::default()
        }
    }
    pub fn x_label(mut self, s: impl Into<String>) -> Self {
        self.x_label = s.into();
        self
    }
    pub fn y_label(mut self, s: impl Into<String>) -> Self {
        self.y_label = s.into();
        self
    }
    /// The label of the second y axis (shown when a series uses [`Axis::Right`]).
    pub fn y2_label(mut self, s: impl Into<String>) -> Self {
        self.y2_label = s.into();
        self
    }
    pub fn x_log(mut self, on: bool) -> Self {
        self.x_log = on;
        self
    }
    pub fn y_log(mut self, on: bool) -> Self {
        self.y_log = on;
        self
    }
    pub fn y2_log(mut self, on: bool) -> Self {
        self.y2_log = on;
        self
    }
    /// Fixes the x range (data units); otherwise it fits the data.
    pub fn x_range(mut self, lo: f64, hi: f64) -> Self {
        self.x_range = Some((lo, hi));
        self
    }
    pub fn y_range(mut self, lo: f64, hi: f64) -> Self {
        self.y_range = Some((lo, hi));
        self
    }
    pub fn y2_range(mut self, lo: f64, hi: f64) -> Self {
        self.y2_range = Some((lo, hi));
        self
    }
    pub fn legend(mut self, l: Legend) -> Self {
        self.legend = l;
        self
    }
    pub fn series(mut self, s: Series) -> Self {
        self.series.push(s);
        self
    }
    pub fn push(&mut self, s: Series) {
        self.series.push(s);
    }

    /// Draws the chart alone to a PNG of `size` pixels.
    pub fn save_png(&self, path: impl AsRef<Path>, size: (u32, u32)) -> Result<(), PlotError> {
        crate::Figure::new(1, 1)
            .panel(self.clone())
            .save_png(path, size)
    }

    pub(crate) fn validate(&self) -> Result<(), PlotError> {
        let what = format!("line chart '{}'", self.title);
        for (name, r, log) in [
            ("x range", self.x_range, self.x_log),
            ("y range", self.y_range, self.y_log),
            ("y2 range", self.y2_range, self.y2_log),
        ] {
            if let Some((lo, hi)) = r {
                if !(lo < hi) || !lo.is_finite() || !hi.is_finite() || (log && lo <= 0.0) {
                    return Err(PlotError::input(
                        &what,
                        format!("{name} [{lo}, {hi}] is empty, not finite, or ≤ 0 on a log axis"),
                    ));
                }
            }
        }
        Ok(())
    }

    pub(crate) fn draw(&self, area: &Area<'_>) -> Result<(), String> {
        ensure_font().map_err(|e| e.to_string())?;
        let (w, h) = area.dim_in_pixel();
        let fs = (w.min(h) / 32).clamp(11, 17) as i32;
        let tf = |log: bool, v: f64| if log { v.log10() } else { v };
        // Data in plot coordinates, non-finite points dropped.
        let mut left = Vec::new();
        let mut right = Vec::new();
        for (i, s) in self.series.iter().enumerate() {
            let y_log = if s.axis == Axis::Left {
                self.y_log
            } else {
                self.y2_log
            };
            let pts: Vec<(f64, f64)> = s
                .points
                .iter()
                .map(|&(x, y)| (tf(self.x_log, x), tf(y_log, y)))
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .collect();
            let c = s.colour.unwrap_or(PALETTE[i % PALETTE.len()]);
            let item = (s, pts, RGBColor(c.0, c.1, c.2));
            match s.axis {
                Axis::Left => left.push(item),
                Axis::Right => right.push(item),
            }
        }
        let fit = |given: Option<(f64, f64)>, log: bool, vals: &mut dyn Iterator<Item = f64>| {
            if let Some((lo, hi)) = given {
                return (tf(log, lo), tf(log, hi));
            }
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for v in vals {
                lo = lo.min(v);
                hi = hi.max(v);
            }
            if !lo.is_finite() {
                return (0.0, 1.0);
            }
            if hi - lo < 1e-12 {
                let d = if lo.abs() > 1e-12 {
                    lo.abs() * 0.1
                } else {
                    1.0
                };
                return (lo - d, hi + d);
            }
            let pad = (hi - lo) * 0.05;
            (lo - pad, hi + pad)
        };
        let xr = fit(
            self.x_range,
            self.x_log,
            &mut left
                .iter()
                .chain(right.iter())
                .flat_map(|(_, p, _)| p.iter().map(|q| q.0)),
        );
        let xr = if self.x_range.is_none() {
            // No padding on x: curves start and end at the frame.
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for (_, p, _) in left.iter().chain(right.iter()) {
                for q in p {
                    lo = lo.min(q.0);
                    hi = hi.max(q.0);
                }
            }
            if lo.is_finite() && hi > lo {
                (lo, hi)
            } else {
                xr
            }
        } else {
            xr
        };
        let yr = fit(
            self.y_range,
            self.y_log,
            &mut left.iter().flat_map(|(_, p, _)| p.iter().map(|q| q.1)),
        );
        let y2r = fit(
            self.y2_range,
            self.y2_log,
            &mut right.iter().flat_map(|(_, p, _)| p.iter().map(|q| q.1)),
        );
        let e = |e: DrawingAreaErrorKind<_>| e.to_string();
        // Room for a legend outside the plot: the longest name at about 0.55 em per
        // character, the marker and the box's margins.
        let outside =
            self.legend == Legend::Outside && self.series.iter().any(|s| !s.name.is_empty());
        let legend_w = if outside {
            let chars = self
                .series
                .iter()
                .map(|s| s.name.chars().count())
                .max()
                .unwrap_or(0);
            chars as i32 * fs * 55 / 100 + 64
        } else {
            0
        };
        // A legend outside gets its own strip on the right (plotters clamps what a chart
        // draws to its plotting area, so it cannot go there).
        let (plot_area, legend_area) = if outside {
            let (a, b) = area.split_horizontally(w.saturating_sub(legend_w as u32));
            (a, Some(b))
        } else {
            (area.clone(), None)
        };
        let mut b = ChartBuilder::on(&plot_area);
        b.caption(&self.title, (FONT, fs + 3))
            .margin(8)
            .margin_right(if right.is_empty() { 16 } else { 8 })
            .x_label_area_size(fs * 3)
            .y_label_area_size(fs * 4);
        if !right.is_empty() {
            b.right_y_label_area_size(fs * 4);
        }
        let chart = b.build_cartesian_2d(xr.0..xr.1, yr.0..yr.1).map_err(e)?;
        let mut chart = chart.set_secondary_coord(xr.0..xr.1, y2r.0..y2r.1);
        let fx = |v: &f64| format_tick(if self.x_log { 10f64.powf(*v) } else { *v });
        let fy = |v: &f64| format_tick(if self.y_log { 10f64.powf(*v) } else { *v });
        let fy2 = |v: &f64| format_tick(if self.y2_log { 10f64.powf(*v) } else { *v });
        chart
            .configure_mesh()
            .x_desc(&self.x_label)
            .y_desc(&self.y_label)
            .x_label_formatter(&fx)
            .y_label_formatter(&fy)
            .x_labels(7)
            .y_labels(7)
            .label_style((FONT, fs))
            .axis_desc_style((FONT, fs))
            .light_line_style(RGBColor(238, 238, 238))
            .bold_line_style(RGBColor(215, 215, 215))
            .draw()
            .map_err(e)?;
        if !right.is_empty() {
            chart
                .configure_secondary_axes()
                .y_desc(&self.y2_label)
                .y_label_formatter(&fy2)
                .y_labels(7)
                .label_style((FONT, fs))
                .axis_desc_style((FONT, fs))
                .draw()
                .map_err(e)?;
        }
        macro_rules! draw_all {
            ($items:expr, $draw:ident) => {
                for (s, pts, c) in $items {
                    let c: RGBColor = *c;
                    let style = c.stroke_width(s.width);
                    let width = s.width;
                    let name = s.name.clone();
                    match s.style {
                        LineStyle::Solid => {
                            let a = chart
                                .$draw(LineSeries::new(pts.iter().copied(), style))
                                .map_err(e)?;
                            if !name.is_empty() {
                                a.label(name).legend(move |(x, y)| {
                                    PathElement::new(
                                        vec![(x, y), (x + 20, y)],
                                        c.stroke_width(width),
                                    )
                                });
                            }
                        }
                        LineStyle::Dashed => {
                            let a = chart
                                .$draw(DashedLineSeries::new(pts.iter().copied(), 8, 5, style))
                                .map_err(e)?;
                            if !name.is_empty() {
                                a.label(name).legend(move |(x, y)| {
                                    DashedPathElement::new(
                                        vec![(x, y), (x + 20, y)],
                                        6,
                                        3,
                                        c.stroke_width(width),
                                    )
                                });
                            }
                        }
                        LineStyle::Band => {
                            let a = chart
                                .$draw(std::iter::once(Polygon::new(
                                    pts.clone(),
                                    c.mix(0.18).filled(),
                                )))
                                .map_err(e)?;
                            if !name.is_empty() {
                                a.label(name).legend(move |(x, y)| {
                                    Rectangle::new(
                                        [(x, y - 5), (x + 20, y + 5)],
                                        c.mix(0.18).filled(),
                                    )
                                });
                            }
                        }
                        LineStyle::Points => {
                            let r = 2 + width as i32 / 2;
                            let a = chart
                                .$draw(pts.iter().map(|&p| Circle::new(p, r, c.filled())))
                                .map_err(e)?;
                            if !name.is_empty() {
                                a.label(name)
                                    .legend(move |(x, y)| Circle::new((x + 10, y), r, c.filled()));
                            }
                        }
                    }
                }
            };
        }
        draw_all!(left.iter(), draw_series);
        draw_all!(right.iter(), draw_secondary_series);
        let pos = match self.legend {
            Legend::UpperLeft => Some(SeriesLabelPosition::UpperLeft),
            Legend::UpperRight => Some(SeriesLabelPosition::UpperRight),
            Legend::LowerLeft => Some(SeriesLabelPosition::LowerLeft),
            Legend::LowerRight => Some(SeriesLabelPosition::LowerRight),
            Legend::MiddleRight => Some(SeriesLabelPosition::MiddleRight),
            Legend::Outside | Legend::Hidden => None,
        };
        if let Some(la) = &legend_area {
            // Top aligned with the plot's frame: below the caption and the margin.
            let mut y = fs + 3 + 8 + fs / 2;
            let x0 = 4;
            for (i, s) in self
                .series
                .iter()
                .enumerate()
                .filter(|(_, s)| !s.name.is_empty())
            {
                let c = s.colour.unwrap_or(PALETTE[i % PALETTE.len()]);
                let c = RGBColor(c.0, c.1, c.2);
                let ym = y + fs / 2;
                match s.style {
                    LineStyle::Solid => la
                        .draw(&PathElement::new(
                            vec![(x0, ym), (x0 + 22, ym)],
                            c.stroke_width(s.width),
                        ))
                        .map_err(e)?,
                    LineStyle::Dashed => la
                        .draw(&DashedPathElement::new(
                            vec![(x0, ym), (x0 + 22, ym)],
                            6,
                            3,
                            c.stroke_width(s.width),
                        ))
                        .map_err(e)?,
                    LineStyle::Band => la
                        .draw(&Rectangle::new(
                            [(x0, ym - 5), (x0 + 22, ym + 5)],
                            c.mix(0.18).filled(),
                        ))
                        .map_err(e)?,
                    LineStyle::Points => la
                        .draw(&Circle::new(
                            (x0 + 11, ym),
                            2 + s.width as i32 / 2,
                            c.filled(),
                        ))
                        .map_err(e)?,
                }
                la.draw(&Text::new(s.name.clone(), (x0 + 30, y), (FONT, fs)))
                    .map_err(e)?;
                y += fs + 7;
            }
        }
        if let Some(pos) = pos {
            if self.series.iter().any(|s| !s.name.is_empty()) {
                chart
                    .configure_series_labels()
                    .position(pos)
                    .label_font((FONT, fs))
                    .background_style(WHITE.mix(0.85))
                    .border_style(RGBColor(160, 160, 160))
                    .draw()
                    .map_err(e)?;
            }
        }
        Ok(())
    }
}
