//! The project's plotting layer: heatmaps with a colour bar and line/point charts with error bars,
//! optional log–log axes, reference slopes and legends, all drawn by plotters into a bitmap and
//! written as PNG atomically.
//!
//! Text uses DejaVu Sans embedded in the binary (assets/, Bitstream Vera licence), registered with
//! plotters' ab_glyph backend, so figures render the same on a machine without any fonts.
//! [`theory`] builds the segregation-theory figures on these primitives.

pub mod campaign;
pub mod link;
pub mod stats;
pub mod theory;

use crate::io::atomic::write_atomic_bytes;
use crate::table::Profiles;
use plotters::coord::Shift;
use plotters::coord::ranged1d::{AsRangedCoord, ValueFormatter};
use plotters::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::Once;

static FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");
const FAMILY: &str = "sans-serif";

/// Errors drawing or writing a figure.
#[derive(Debug, thiserror::Error)]
pub enum FigureError {
    #[error("figure `{title}`: {problem}")]
    Data { title: String, problem: String },
    #[error("figure `{title}`: drawing failed: {source}")]
    Draw { title: String, source: Box<dyn std::error::Error + Send + Sync> },
    #[error("figure `{title}`: PNG encoding failed: {source}")]
    Encode { title: String, source: image::ImageError },
    #[error("{}: cannot write figure: {source}", path.display())]
    Write { path: PathBuf, source: std::io::Error },
}

fn ensure_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The embedded file is a valid TTF; a failure would leave text undrawn, not crash.
        let _ = plotters::style::register_font(FAMILY, FontStyle::Normal, FONT);
    });
}

/// Tick labels: whole numbers without ".0", others with at most four significant digits.
fn tick(v: &f64) -> String {
    let v = *v;
    if v == 0.0 || !v.is_finite() {
        return "0".into();
    }
    if (v - v.round()).abs() < 1e-9 * v.abs().max(1.0) && v.abs() < 1e6 {
        return format!("{}", v.round() as i64);
    }
    let digits = (3 - v.abs().log10().floor() as i32).clamp(0, 12) as usize;
    let s = format!("{v:.digits$}");
    if s.contains('.') { s.trim_end_matches('0').trim_end_matches('.').to_string() } else { s }
}

/// Plotters' errors are generic over the drawing backend: boxed.
fn draw_err<E: std::error::Error + Send + Sync + 'static>(title: &str) -> impl Fn(E) -> FigureError + '_ {
    move |e| FigureError::Draw { title: title.to_string(), source: Box::new(e) }
}

/// Render with `draw` into an RGB buffer of `size` pixels and encode it as PNG.
fn render_png(
    title: &str,
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend, Shift>) -> Result<(), FigureError>,
) -> Result<Vec<u8>, FigureError> {
    ensure_font();
    let (w, h) = size;
    if w < 100 || h < 100 || w > 10_000 || h > 10_000 {
        return Err(FigureError::Data {
            title: title.into(),
            problem: format!("size {w}×{h} px outside 100..10000"),
        });
    }
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, size).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err(title))?;
        draw(&root)?;
        root.present().map_err(draw_err(title))?;
    }
    let mut png = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut png),
        &buf,
        w,
        h,
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|source| FigureError::Encode { title: title.into(), source })?;
    Ok(png)
}

/// Panels in a grid of `cols` columns, one PNG of `size` pixels: every panel checked before any is
/// drawn, each then drawn into its own cell.
fn grid_png<T>(
    items: &[T],
    cols: usize,
    size: (u32, u32),
    title: impl Fn(&T) -> &str,
    check: impl Fn(&T) -> Result<(), FigureError>,
    draw: impl Fn(&T, &DrawingArea<BitMapBackend, Shift>) -> Result<(), FigureError>,
) -> Result<Vec<u8>, FigureError> {
    let joined = items.iter().map(&title).collect::<Vec<_>>().join(" | ");
    if items.is_empty() || cols == 0 {
        return Err(FigureError::Data { title: joined, problem: "no panels".into() });
    }
    for item in items {
        check(item)?;
    }
    let rows = items.len().div_ceil(cols);
    render_png(&joined, size, |root| {
        for (area, item) in root.split_evenly((rows, cols)).iter().zip(items) {
            draw(item, area)?;
        }
        Ok(())
    })
}

fn write_png(path: &Path, png: &[u8]) -> Result<(), FigureError> {
    write_atomic_bytes(path, png).map_err(|source| FigureError::Write { path: path.to_path_buf(), source })
}

/// The viridis colour map at t in [0, 1] (9 control points, linear in between).
pub fn viridis(t: f64) -> RGBColor {
    const C: [(u8, u8, u8); 9] = [
        (68, 1, 84),
        (71, 44, 122),
        (59, 81, 139),
        (44, 113, 142),
        (33, 144, 141),
        (39, 173, 129),
        (92, 200, 99),
        (170, 220, 50),
        (253, 231, 37),
    ];
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    let x = t * (C.len() - 1) as f64;
    let i = (x.floor() as usize).min(C.len() - 2);
    let f = x - i as f64;
    let mix = |a: u8, b: u8| (a as f64 + f * (b as f64 - a as f64)).round() as u8;
    RGBColor(mix(C[i].0, C[i + 1].0), mix(C[i].1, C[i + 1].1), mix(C[i].2, C[i + 1].2))
}

/// Colours for series, distinguishable and colour-blind safe (Okabe–Ito).
pub const PALETTE: [RGBColor; 7] = [
    RGBColor(0, 0, 0),
    RGBColor(0, 114, 178),
    RGBColor(213, 94, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
    RGBColor(230, 159, 0),
    RGBColor(86, 180, 233),
];

/// A field on a regular (x, y) grid: x = cycle, y = height, value e.g. φ.
#[derive(Debug, Clone, PartialEq)]
pub struct Heatmap {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    /// Colour-bar label, with units.
    pub value_label: String,
    /// Column centres (increasing, evenly spaced).
    pub x: Vec<f64>,
    /// Row centres (increasing, evenly spaced).
    pub y: Vec<f64>,
    /// `values[col][row]`; `None` is drawn grey (no data).
    pub values: Vec<Vec<Option<f64>>>,
    /// Colour range; values outside are clamped.
    pub range: (f64, f64),
    pub size: (u32, u32),
    /// Column edges (`x.len() + 1`, non-decreasing) for uneven columns such as equal-count bins;
    /// None: columns centred on `x`, evenly spaced.
    pub x_edges: Option<Vec<f64>>,
    /// A second height scale on the right: `(factor, label)`, showing y·factor (e.g. z/h beside z).
    pub y_secondary: Option<(f64, String)>,
    /// Curves drawn over the map (e.g. a conditional mean with error bars), with a legend.
    pub overlay: Vec<Series>,
}

impl Heatmap {
    /// A φ(z, t) map of a profiles table: x = frame (cycles), y = z·`y_scale` (e.g. 1/h for z/h).
    pub fn from_profiles(table: &Profiles, y_scale: f64, title: &str, y_label: &str) -> Self {
        let frames: Vec<(u32, &[crate::table::ProfileRow])> = table.frames().collect();
        let y: Vec<f64> =
            frames.first().map(|(_, r)| r.iter().map(|r| r.z * y_scale).collect()).unwrap_or_default();
        let values = frames
            .iter()
            .map(|(_, rows)| {
                let mut col: Vec<Option<f64>> = vec![None; y.len()];
                for (slot, r) in col.iter_mut().zip(rows.iter()) {
                    *slot = r.phi;
                }
                col
            })
            .collect();
        Self {
            title: title.into(),
            x_label: "time (cycles)".into(),
            y_label: y_label.into(),
            value_label: "small-particle fraction φ".into(),
            x: frames.iter().map(|(f, _)| *f as f64).collect(),
            y,
            values,
            range: (0.0, 1.0),
            size: (900, 520),
            x_edges: None,
            y_secondary: None,
            overlay: Vec::new(),
        }
    }

    fn check(&self) -> Result<(), FigureError> {
        let bad = |problem: String| Err(FigureError::Data { title: self.title.clone(), problem });
        if self.x.is_empty() || self.y.is_empty() {
            return bad("no data".into());
        }
        if self.values.len() != self.x.len() || self.values.iter().any(|c| c.len() != self.y.len()) {
            return bad(format!("values are not {} columns × {} rows", self.x.len(), self.y.len()));
        }
        let (lo, hi) = self.range;
        if !(lo.is_finite() && hi.is_finite() && hi > lo) {
            return bad(format!("colour range {lo}..{hi} is empty"));
        }
        if self.x.iter().chain(&self.y).any(|v| !v.is_finite()) {
            return bad("non-finite axis value".into());
        }
        if let Some(e) = &self.x_edges
            && (e.len() != self.x.len() + 1
                || e.iter().any(|v| !v.is_finite())
                || e.windows(2).any(|w| w[1] < w[0])
                || e[e.len() - 1] <= e[0])
        {
            return bad(format!(
                "x edges must be {} non-decreasing finite values spanning a range",
                self.x.len() + 1
            ));
        }
        if let Some((f, _)) = &self.y_secondary
            && !(f.is_finite() && *f > 0.0)
        {
            return bad(format!("secondary axis factor {f} must be > 0"));
        }
        Ok(())
    }

    /// Encode as PNG bytes.
    pub fn to_png(&self) -> Result<Vec<u8>, FigureError> {
        self.check()?;
        render_png(&self.title, self.size, |root| self.draw(root))
    }

    /// Write as a PNG file, atomically.
    pub fn write(&self, path: &Path) -> Result<(), FigureError> {
        write_png(path, &self.to_png()?)
    }

    /// Several maps in a grid of `cols` columns, one PNG of `size` pixels, written atomically; each
    /// map keeps its own colour range (give them the same one to compare them).
    pub fn write_panels(
        path: &Path,
        maps: &[Heatmap],
        cols: usize,
        size: (u32, u32),
    ) -> Result<(), FigureError> {
        let png = grid_png(maps, cols, size, |m| &m.title, Heatmap::check, |m, area| m.draw(area))?;
        write_png(path, &png)
    }

    fn draw(&self, root: &DrawingArea<BitMapBackend, Shift>) -> Result<(), FigureError> {
        let e = draw_err(&self.title);
        let half = |v: &[f64]| if v.len() > 1 { 0.5 * (v[1] - v[0]) } else { 0.5 };
        let (hx, hy) = (half(&self.x), half(&self.y));
        let edges: Vec<f64> = match &self.x_edges {
            Some(v) => v.clone(),
            None => self.x.iter().map(|x| x - hx).chain(self.x.last().map(|x| x + hx)).collect(),
        };
        let (x0, x1) = (edges[0], edges[edges.len() - 1]);
        let (y0, y1) = (self.y[0] - hy, self.y[self.y.len() - 1] + hy);
        let (w, _) = root.dim_in_pixel();
        // A second height axis needs its own strip left of the colour bar's label.
        let gap = if self.y_secondary.is_some() { 30 } else { 0 };
        let (main, bar) = root.split_horizontally(w.saturating_sub(130 + gap));
        let mut chart = ChartBuilder::on(&main)
            .caption(&self.title, (FAMILY, 22))
            .margin(12)
            .x_label_area_size(48)
            .y_label_area_size(64)
            .right_y_label_area_size(if self.y_secondary.is_some() { 64 } else { 0 })
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(&e)?
            .set_secondary_coord(x0..x1, {
                let f = self.y_secondary.as_ref().map_or(1.0, |s| s.0);
                (y0 * f)..(y1 * f)
            });
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc(&self.x_label)
            .y_desc(&self.y_label)
            .x_label_formatter(&tick)
            .y_label_formatter(&tick)
            .label_style((FAMILY, 15))
            .axis_desc_style((FAMILY, 18))
            .draw()
            .map_err(&e)?;
        if let Some((_, label)) = &self.y_secondary {
            chart
                .configure_secondary_axes()
                .y_desc(label)
                .y_label_formatter(&tick)
                .label_style((FAMILY, 15))
                .axis_desc_style((FAMILY, 18))
                .draw()
                .map_err(&e)?;
        }
        let (lo, hi) = self.range;
        let grey = RGBColor(200, 200, 200);
        let cells = edges.windows(2).zip(&self.values).flat_map(|(xe, col)| {
            self.y.iter().zip(col).map(move |(&y, v)| {
                let colour = v.map_or(grey, |v| viridis((v - lo) / (hi - lo)));
                Rectangle::new([(xe[0], y - hy), (xe[1], y + hy)], colour.filled())
            })
        });
        chart.draw_series(cells).map_err(&e)?;
        let mut labelled = false;
        for s in &self.overlay {
            let usable = |p: &[f64; 2]| p[0].is_finite() && p[1].is_finite();
            labelled |= draw_one_series(&mut chart, s, &usable, false, &e)?;
        }
        if labelled {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(160, 160, 160))
                .label_font((FAMILY, 15))
                .draw()
                .map_err(&e)?;
        }
        // Colour bar.
        let mut cb = ChartBuilder::on(&bar)
            .margin_left(gap)
            .margin_top(40)
            .margin_bottom(60)
            .margin_right(12)
            .y_label_area_size(70)
            .build_cartesian_2d(0.0..1.0, lo..hi)
            .map_err(&e)?;
        cb.configure_mesh()
            .disable_mesh()
            .disable_x_axis()
            .y_desc(&self.value_label)
            .y_label_formatter(&tick)
            .label_style((FAMILY, 15))
            .axis_desc_style((FAMILY, 17))
            .draw()
            .map_err(&e)?;
        let n = 200;
        cb.draw_series((0..n).map(|i| {
            let a = lo + (hi - lo) * i as f64 / n as f64;
            let b = lo + (hi - lo) * (i + 1) as f64 / n as f64;
            Rectangle::new([(0.0, a), (1.0, b)], viridis((i as f64 + 0.5) / n as f64).filled())
        }))
        .map_err(&e)?;
        Ok(())
    }
}

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mark {
    Line,
    Dashed,
    Points,
    LinePoints,
}

/// One series of a [`LineChart`].
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub label: String,
    pub points: Vec<[f64; 2]>,
    /// Optional ± error on y for each point (drawn as error bars).
    pub y_err: Option<Vec<f64>>,
    pub mark: Mark,
    /// Index into [`PALETTE`].
    pub colour: usize,
}

impl Series {
    pub fn line(label: &str, points: Vec<[f64; 2]>, colour: usize) -> Self {
        Self { label: label.into(), points, y_err: None, mark: Mark::Line, colour }
    }
    pub fn points(label: &str, points: Vec<[f64; 2]>, y_err: Option<Vec<f64>>, colour: usize) -> Self {
        Self { label: label.into(), points, y_err, mark: Mark::Points, colour }
    }
}

/// A reference line: y = y₀ (x/x₀)^slope on log–log axes, y = y₀ + slope (x − x₀) otherwise.
#[derive(Debug, Clone, PartialEq)]
pub struct SlopeLine {
    pub slope: f64,
    pub through: [f64; 2],
    pub label: String,
}

/// Where the legend goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LegendPosition {
    UpperLeft,
    UpperRight,
    LowerLeft,
    LowerRight,
    MiddleRight,
}

impl LegendPosition {
    fn plotters(self) -> SeriesLabelPosition {
        match self {
            LegendPosition::UpperLeft => SeriesLabelPosition::UpperLeft,
            LegendPosition::UpperRight => SeriesLabelPosition::UpperRight,
            LegendPosition::LowerLeft => SeriesLabelPosition::LowerLeft,
            LegendPosition::LowerRight => SeriesLabelPosition::LowerRight,
            LegendPosition::MiddleRight => SeriesLabelPosition::MiddleRight,
        }
    }
}

/// A line/point chart.
#[derive(Debug, Clone)]
pub struct LineChart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub log_x: bool,
    pub log_y: bool,
    pub x_range: Option<(f64, f64)>,
    pub y_range: Option<(f64, f64)>,
    pub series: Vec<Series>,
    pub slopes: Vec<SlopeLine>,
    pub legend: LegendPosition,
    pub size: (u32, u32),
}

impl LineChart {
    pub fn new(title: &str, x_label: &str, y_label: &str) -> Self {
        Self {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            log_x: false,
            log_y: false,
            x_range: None,
            y_range: None,
            series: Vec::new(),
            slopes: Vec::new(),
            legend: LegendPosition::UpperRight,
            size: (800, 560),
        }
    }

    fn usable(&self, p: &[f64; 2]) -> bool {
        p[0].is_finite() && p[1].is_finite() && (!self.log_x || p[0] > 0.0) && (!self.log_y || p[1] > 0.0)
    }

    fn auto_range(&self, axis: usize, log: bool) -> Result<(f64, f64), FigureError> {
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        for s in &self.series {
            for (i, p) in s.points.iter().enumerate() {
                if !self.usable(p) {
                    continue;
                }
                let err = if axis == 1 {
                    s.y_err.as_ref().and_then(|e| e.get(i)).copied().unwrap_or(0.0)
                } else {
                    0.0
                };
                let (a, b) = (p[axis] - err.abs(), p[axis] + err.abs());
                lo = lo.min(if log && a <= 0.0 { p[axis] } else { a });
                hi = hi.max(b);
            }
        }
        if !(lo.is_finite() && hi.is_finite()) {
            return Err(FigureError::Data {
                title: self.title.clone(),
                problem: "no plottable points".into(),
            });
        }
        Ok(if log {
            let (l, h) = (lo.log10(), hi.log10().max(lo.log10() + 1e-3));
            let pad = 0.05 * (h - l);
            // plotters labels a log axis from the first power of ten inside it: start at the one
            // below when the axis spans under two decades, or it carries a single label.
            let l = if h - l < 2.0 { l.floor().min(l - pad) } else { l - pad };
            (10f64.powf(l), 10f64.powf(h + pad))
        } else {
            let span = if hi > lo { hi - lo } else { lo.abs().max(1.0) };
            (lo - 0.05 * span, hi + 0.05 * span)
        })
    }

    fn range(&self, axis: usize) -> Result<(f64, f64), FigureError> {
        let log = if axis == 0 { self.log_x } else { self.log_y };
        let given = if axis == 0 { self.x_range } else { self.y_range };
        let (lo, hi) = match given {
            Some(r) => r,
            None => self.auto_range(axis, log)?,
        };
        if !(lo.is_finite() && hi.is_finite() && hi > lo && (!log || lo > 0.0)) {
            return Err(FigureError::Data {
                title: self.title.clone(),
                problem: format!("axis range {lo}..{hi} unusable"),
            });
        }
        Ok((lo, hi))
    }

    pub fn to_png(&self) -> Result<Vec<u8>, FigureError> {
        self.range(0)?;
        self.range(1)?;
        render_png(&self.title, self.size, |root| self.draw_on(root))
    }

    fn draw_on(&self, root: &DrawingArea<BitMapBackend, Shift>) -> Result<(), FigureError> {
        let (x, y) = (self.range(0)?, self.range(1)?);
        match (self.log_x, self.log_y) {
            (false, false) => self.draw(root, x.0..x.1, y.0..y.1),
            (true, false) => self.draw(root, (x.0..x.1).log_scale(), y.0..y.1),
            (false, true) => self.draw(root, x.0..x.1, (y.0..y.1).log_scale()),
            (true, true) => self.draw(root, (x.0..x.1).log_scale(), (y.0..y.1).log_scale()),
        }
    }

    /// Several charts side by side in one PNG of `size` pixels.
    pub fn panels_png(charts: &[LineChart], size: (u32, u32)) -> Result<Vec<u8>, FigureError> {
        grid_png(
            charts,
            charts.len().max(1),
            size,
            |c| &c.title,
            LineChart::check_ranges,
            |c, area| c.draw_on(area),
        )
    }

    /// Write several charts side by side as one PNG, atomically.
    pub fn write_panels(path: &Path, charts: &[LineChart], size: (u32, u32)) -> Result<(), FigureError> {
        write_png(path, &Self::panels_png(charts, size)?)
    }

    pub fn write(&self, path: &Path) -> Result<(), FigureError> {
        write_png(path, &self.to_png()?)
    }

    /// Several charts in a grid of `cols` columns, one PNG of `size` pixels, written atomically.
    pub fn write_grid(
        path: &Path,
        charts: &[LineChart],
        cols: usize,
        size: (u32, u32),
    ) -> Result<(), FigureError> {
        let png =
            grid_png(charts, cols, size, |c| &c.title, LineChart::check_ranges, |c, area| c.draw_on(area))?;
        write_png(path, &png)
    }

    fn check_ranges(&self) -> Result<(), FigureError> {
        self.range(0)?;
        self.range(1)?;
        Ok(())
    }

    fn draw<X, Y>(&self, root: &DrawingArea<BitMapBackend, Shift>, xr: X, yr: Y) -> Result<(), FigureError>
    where
        X: AsRangedCoord<Value = f64>,
        Y: AsRangedCoord<Value = f64>,
        X::CoordDescType: ValueFormatter<f64>,
        Y::CoordDescType: ValueFormatter<f64>,
    {
        let e = draw_err(&self.title);
        let (xlo, xhi) = self.range(0)?;
        let mut chart = ChartBuilder::on(root)
            .caption(&self.title, (FAMILY, 22))
            .margin(14)
            .x_label_area_size(50)
            .y_label_area_size(72)
            .build_cartesian_2d(xr, yr)
            .map_err(&e)?;
        chart
            .configure_mesh()
            .light_line_style(RGBColor(235, 235, 235))
            .bold_line_style(RGBColor(215, 215, 215))
            // Log axes spanning less than a couple of decades need a denser key-point budget to get
            // labels between the powers of ten.
            .x_labels(if self.log_x { 20 } else { 10 })
            .y_labels(if self.log_y { 20 } else { 10 })
            .x_desc(&self.x_label)
            .y_desc(&self.y_label)
            .x_label_formatter(&tick)
            .y_label_formatter(&tick)
            .label_style((FAMILY, 15))
            .axis_desc_style((FAMILY, 18))
            .draw()
            .map_err(&e)?;
        let mut labelled = false;
        for s in &self.series {
            labelled |= draw_one_series(&mut chart, s, &|p| self.usable(p), self.log_y, &e)?;
        }
        for sl in &self.slopes {
            let [x0, y0] = sl.through;
            let n = 50;
            let line: Vec<(f64, f64)> = (0..=n)
                .map(|i| {
                    let t = i as f64 / n as f64;
                    let x = if self.log_x { xlo * (xhi / xlo).powf(t) } else { xlo + t * (xhi - xlo) };
                    let y = if self.log_y { y0 * (x / x0).powf(sl.slope) } else { y0 + sl.slope * (x - x0) };
                    (x, y)
                })
                .filter(|&(x, y)| self.usable(&[x, y]))
                .collect();
            let grey = RGBColor(120, 120, 120);
            // The guides look alike in the legend: name each at its last point inside the plot.
            let (ylo, yhi) = self.range(1)?;
            let end = line.iter().rev().find(|p| p.1 >= ylo && p.1 <= yhi).copied();
            if let (Some(at), false) = (end, sl.label.is_empty()) {
                let style = TextStyle::from((FAMILY, 15).into_font()).color(&grey).pos(
                    plotters::style::text_anchor::Pos::new(
                        plotters::style::text_anchor::HPos::Right,
                        plotters::style::text_anchor::VPos::Bottom,
                    ),
                );
                chart.draw_series(std::iter::once(Text::new(sl.label.clone(), at, style))).map_err(&e)?;
            }
            let anno =
                chart.draw_series(DashedLineSeries::new(line, 4, 4, grey.stroke_width(1))).map_err(&e)?;
            if !sl.label.is_empty() {
                labelled = true;
                anno.label(&sl.label).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], grey));
            }
        }
        if labelled {
            chart
                .configure_series_labels()
                .position(self.legend.plotters())
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(160, 160, 160))
                .label_font((FAMILY, 15))
                .draw()
                .map_err(&e)?;
        }
        Ok(())
    }
}

/// Draw one series (error bars, line or points, legend entry) into a chart with f64 axes; returns
/// whether it added a legend entry. Shared by [`LineChart`] and the overlays of [`Heatmap`].
fn draw_one_series<'a, 'b: 'a, XC, YC>(
    chart: &mut ChartContext<'a, BitMapBackend<'b>, Cartesian2d<XC, YC>>,
    s: &Series,
    usable: &dyn Fn(&[f64; 2]) -> bool,
    log_y: bool,
    e: &dyn Fn(DrawingAreaErrorKind<<BitMapBackend<'b> as DrawingBackend>::ErrorType>) -> FigureError,
) -> Result<bool, FigureError>
where
    XC: Ranged<ValueType = f64>,
    YC: Ranged<ValueType = f64>,
{
    let c = PALETTE[s.colour % PALETTE.len()];
    let pts: Vec<(f64, f64)> = s.points.iter().filter(|p| usable(p)).map(|p| (p[0], p[1])).collect();
    if let Some(errs) = &s.y_err {
        // Drawn as paths (plotters' ErrorBar sits behind a feature the crate does not enable).
        let ends: Vec<(f64, f64, f64)> = s
            .points
            .iter()
            .zip(errs)
            .filter(|(p, _)| usable(p))
            .map(|(p, &err)| {
                let lo = if log_y && p[1] - err.abs() <= 0.0 { p[1] } else { p[1] - err.abs() };
                (p[0], lo, p[1] + err.abs())
            })
            .collect();
        let stroke = c.stroke_width(1);
        chart
            .draw_series(ends.iter().map(|&(x, lo, hi)| PathElement::new(vec![(x, lo), (x, hi)], stroke)))
            .map_err(&e)?;
        let caps = ends.iter().flat_map(|&(x, lo, hi)| [(x, lo), (x, hi)]);
        chart
            .draw_series(
                caps.map(|at| EmptyElement::at(at) + PathElement::new(vec![(-4, 0), (4, 0)], stroke)),
            )
            .map_err(&e)?;
    }
    let style = c.stroke_width(2);
    // A thick polyline is joined with mitres, which at a sharp reversal (a random walk's path in
    // the plane) spike far out of the plot, across the next panel: each segment is drawn on its
    // own instead.
    let segments = |pts: &[(f64, f64)]| {
        pts.windows(2).map(|w| PathElement::new(vec![w[0], w[1]], style)).collect::<Vec<_>>()
    };
    let anno: &mut plotters::chart::SeriesAnno<'a, BitMapBackend<'b>> = match s.mark {
        Mark::Line => chart.draw_series(segments(&pts)),
        Mark::Dashed => chart.draw_series(DashedLineSeries::new(pts.clone(), 10, 6, style)),
        Mark::Points => chart.draw_series(pts.iter().map(|&p| Circle::new(p, 4, c.filled()))),
        Mark::LinePoints => {
            chart.draw_series(segments(&pts)).map_err(&e)?;
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 4, c.filled())))
        }
    }
    .map_err(&e)?;
    if !s.label.is_empty() {
        let mark = s.mark;
        anno.label(&s.label).legend(move |(x, y)| -> DynElement<BitMapBackend, (i32, i32)> {
            match mark {
                Mark::Points => Circle::new((x + 10, y), 4, c.filled()).into_dyn(),
                Mark::Dashed => PathElement::new(vec![(x, y), (x + 8, y)], c.stroke_width(2)).into_dyn(),
                _ => PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)).into_dyn(),
            }
        });
    }
    Ok(!s.label.is_empty())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn viridis_ends() {
        assert_eq!(viridis(0.0), RGBColor(68, 1, 84));
        assert_eq!(viridis(1.0), RGBColor(253, 231, 37));
        assert_eq!(viridis(f64::NAN), RGBColor(68, 1, 84));
    }
}
