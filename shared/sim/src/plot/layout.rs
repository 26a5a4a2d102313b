//! Layout for the plots: chart frames, labels that never overprint each other or leave the
//! canvas, legends drawn beside the data instead of on it, axis ranges of equal scale, and the
//! gait diagram both plotters draw.

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

/// Width of the legend column beside a plot, pixels.
pub const LEGEND_W: u32 = 250;
/// Font size of the legend's entries (plotters' size; the SVG's is this / 1.24).
const LEGEND_FONT: f64 = 14.0;
/// Height of one legend entry, pixels.
const LEGEND_ROW: i32 = 20;

/// A box on the canvas, pixels: left, top (inclusive), right, bottom (exclusive).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Rect {
    /// Left edge.
    pub x0: i32,
    /// Top edge.
    pub y0: i32,
    /// Right edge (exclusive).
    pub x1: i32,
    /// Bottom edge (exclusive).
    pub y1: i32,
}

impl Rect {
    /// The box of a drawing area or a chart's plotting area.
    pub fn of<DB: DrawingBackend, CT: plotters::coord::CoordTranslate>(area: &DrawingArea<DB, CT>) -> Rect {
        let (x, y) = area.get_pixel_range();
        Rect { x0: x.start, y0: y.start, x1: x.end, y1: y.end }
    }

    fn overlaps(&self, o: &Rect) -> bool {
        self.x0 < o.x1 && o.x0 < self.x1 && self.y0 < o.y1 && o.y0 < self.y1
    }

    fn within(&self, o: &Rect) -> bool {
        self.x0 >= o.x0 && self.y0 >= o.y0 && self.x1 <= o.x1 && self.y1 <= o.y1
    }
}

/// The box a one-line label of plotters' font `size` takes, pixels, generous for any
/// sans-serif font (0.62 em a character; a renderer's real font fits inside it).
pub fn text_size(text: &str, size: f64) -> (i32, i32) {
    let em = size / 1.24;
    ((text.chars().count() as f64 * 0.62 * em).ceil() as i32 + 2, (em * 1.25).ceil() as i32)
}

/// The style of a (black) label drawn from its top-left corner, as [`Placer::place`] returns it.
pub fn top_left(size: f64) -> TextStyle<'static> {
    TextStyle::from(("sans-serif", size).into_font()).color(&BLACK).pos(Pos::new(HPos::Left, VPos::Top))
}

/// Places labels one by one, each at the first candidate position where it stays inside the
/// bounds and clear of every label (and blocked box) before it.
pub struct Placer {
    bounds: Rect,
    taken: Vec<Rect>,
    /// Labels that found no place (drawn nowhere; a legend entry says how many).
    pub omitted: usize,
}

impl Placer {
    /// A placer for labels inside `bounds` (a plotting area).
    pub fn new(bounds: Rect) -> Self {
        Placer { bounds, taken: Vec::new(), omitted: 0 }
    }

    /// Keeps labels off `r` (a marker, a curve's band).
    pub fn block(&mut self, r: Rect) {
        self.taken.push(r);
    }

    /// The top-left corner of the first candidate (top-left corners) where `text` fits, now
    /// taken; `None` (and counted as omitted) when none does.
    pub fn place(
        &mut self,
        text: &str,
        size: f64,
        candidates: impl IntoIterator<Item = (i32, i32)>,
    ) -> Option<(i32, i32)> {
        let (w, h) = text_size(text, size);
        for (x, y) in candidates {
            let r = Rect { x0: x, y0: y, x1: x + w, y1: y + h };
            if r.within(&self.bounds) && !self.taken.iter().any(|t| t.overlaps(&r)) {
                self.taken.push(r);
                return Some((x, y));
            }
        }
        self.omitted += 1;
        None
    }
}

/// Candidate top-left corners for a label of `text` beside a point at `(x, y)`: right of it,
/// left of it, above, below, then the same farther out (drawn with a leader line).
pub fn around((x, y): (i32, i32), text: &str, size: f64) -> Vec<(i32, i32)> {
    let (w, h) = text_size(text, size);
    let mut out = Vec::new();
    for r in [7, 18, 32, 50] {
        out.extend([
            (x + r, y - h / 2),
            (x - r - w, y - h / 2),
            (x - w / 2, y - r - h),
            (x - w / 2, y + r),
            (x + r, y - r - h),
            (x + r, y + r),
            (x - r - w, y - r - h),
            (x - r - w, y + r),
        ]);
    }
    out
}

/// A label at `at` (top-left) for a point at `point`, with a grey leader line from the point to
/// the label's nearest edge when it sits farther than `near` pixels away.
pub fn draw_label<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    text: &str,
    size: f64,
    at: (i32, i32),
    point: (i32, i32),
    near: i32,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let (w, h) = text_size(text, size);
    let tx = point.0.clamp(at.0, at.0 + w);
    let ty = point.1.clamp(at.1, at.1 + h);
    if (tx - point.0).abs().max((ty - point.1).abs()) > near {
        root.draw(&PathElement::new(vec![point, (tx, ty)], BLACK.mix(0.35)))?;
    }
    root.draw(&Text::new(text.to_owned(), at, top_left(size)))
}

/// What a legend entry shows beside its text.
#[derive(Clone, Copy, Debug)]
pub enum Mark {
    /// A line of this colour.
    Line(RGBColor),
    /// A faint line (a reference such as zero).
    Faint(RGBColor),
    /// A filled dot.
    Dot(RGBColor),
    /// A cross.
    Cross(RGBColor),
    /// A horizontal bar of this half-height, pixels.
    Bar(RGBColor, i32),
    /// Nothing (a note on the entry above).
    Note,
}

/// Draws a legend into `area` (the column beside the data): an optional title, then one row per
/// entry.
pub fn legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    title: Option<&str>,
    entries: &[(String, Mark)],
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let mut y = 50;
    let x = 8;
    if let Some(t) = title {
        area.draw(&Text::new(t.to_owned(), (x, y), top_left(LEGEND_FONT)))?;
        y += LEGEND_ROW + 4;
    }
    for (text, mark) in entries {
        let mid = y + LEGEND_ROW / 2 - 3;
        match *mark {
            Mark::Line(c) => area.draw(&PathElement::new(vec![(x, mid), (x + 24, mid)], c.stroke_width(2)))?,
            Mark::Faint(c) => area.draw(&PathElement::new(vec![(x, mid), (x + 24, mid)], c.mix(0.4)))?,
            Mark::Dot(c) => area.draw(&Circle::new((x + 12, mid), 4, c.filled()))?,
            Mark::Cross(c) => area.draw(&Cross::new((x + 12, mid), 5, c.stroke_width(2)))?,
            Mark::Bar(c, h) => area.draw(&Rectangle::new([(x, mid - h), (x + 24, mid + h)], c.filled()))?,
            Mark::Note => {}
        }
        area.draw(&Text::new(text.clone(), (x + 32, y), top_left(LEGEND_FONT)))?;
        y += LEGEND_ROW;
    }
    Ok(())
}

/// Widens one of two axis ranges so that a millimetre is as long on both axes of a plotting
/// area of `px` (width, height) pixels: the top views keep the robot's true shape.
pub fn equal_scale(x: (f64, f64), y: (f64, f64), px: (u32, u32)) -> ((f64, f64), (f64, f64)) {
    let (w, h) = (px.0.max(1) as f64, px.1.max(1) as f64);
    let (sx, sy) = ((x.1 - x.0) / w, (y.1 - y.0) / h);
    if sx > sy {
        let mid = (y.0 + y.1) / 2.0;
        let half = sx * h / 2.0;
        (x, (mid - half, mid + half))
    } else {
        let mid = (x.0 + x.1) / 2.0;
        let half = sy * w / 2.0;
        ((mid - half, mid + half), y)
    }
}

/// The x and y ranges of a chart.
pub type Ranges = ((f64, f64), (f64, f64));

/// A chart's caption and label areas: one layout for the chart and for its dry run.
#[derive(Clone, Copy)]
pub struct Frame<'a> {
    /// The caption above the chart.
    pub caption: &'a str,
    /// Its font size.
    pub caption_px: u32,
    /// Height of the x axis' label area, pixels.
    pub x_label_px: u32,
    /// Width of the y axis' label area, pixels.
    pub y_label_px: u32,
}

/// A chart of f64 axes.
pub type Chart<'b, DB> =
    ChartContext<'b, DB, Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>>;

impl<'a> Frame<'a> {
    /// A frame with caption `caption` in `caption_px` type and the plots' usual label areas
    /// (35 px under the x axis, 60 px beside the y axis).
    pub fn titled(caption: &'a str, caption_px: u32) -> Self {
        Frame { caption, caption_px, x_label_px: 35, y_label_px: 60 }
    }

    /// The same frame with label areas of `x_label_px` and `y_label_px`.
    pub fn labels(self, x_label_px: u32, y_label_px: u32) -> Self {
        Frame { x_label_px, y_label_px, ..self }
    }

    /// The chart of ranges `x`, `y` on `area`.
    pub fn build<'b, DB: DrawingBackend>(
        &self,
        area: &'b DrawingArea<DB, Shift>,
        x: (f64, f64),
        y: (f64, f64),
    ) -> Result<Chart<'b, DB>, DrawingAreaErrorKind<DB::ErrorType>> {
        ChartBuilder::on(area)
            .caption(self.caption, ("sans-serif", self.caption_px))
            .margin(10)
            .x_label_area_size(self.x_label_px)
            .y_label_area_size(self.y_label_px)
            .build_cartesian_2d(x.0..x.1, y.0..y.1)
    }

    /// Ranges `x`, `y` widened to equal axes (a top view keeps the true shape) on an area of
    /// `area_px` pixels: the plotting area's size comes from a dry run of the same layout.
    pub fn equal_axes<E: std::error::Error + Send + Sync>(
        &self,
        area_px: (u32, u32),
        x: (f64, f64),
        y: (f64, f64),
    ) -> Result<Ranges, DrawingAreaErrorKind<E>> {
        let mut dry = String::new();
        let px = {
            let scratch = SVGBackend::with_string(&mut dry, area_px).into_drawing_area();
            let probe = self.build(&scratch, x, y).map_err(|_| DrawingAreaErrorKind::LayoutError)?;
            probe.plotting_area().dim_in_pixel()
        };
        Ok(equal_scale(x, y, px))
    }
}

/// Draws a gait diagram in `frame` on `area`: a row per leg (`leg 1` at the top), and a bar per
/// phase `(leg from 1, state, from_s, to_s)`: support thick and black, transfer thin and
/// blue, extra-transfer (a hollow search) medium and red.
pub fn gait_diagram<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    frame: Frame,
    t_end_s: f64,
    legs: usize,
    phases: impl IntoIterator<Item = (usize, wavecrab_gait::LegState, f64, f64)>,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    use wavecrab_gait::LegState;
    let rows = legs as f64 + 1.0;
    let mut c = frame.build(area, (0.0, t_end_s), (0.0, rows))?;
    c.configure_mesh()
        .x_desc("time (s)")
        .y_desc("leg")
        .y_labels(legs + 2)
        .y_label_formatter(&|y| {
            let leg = rows - *y;
            if (leg - leg.round()).abs() < 1e-9 && leg >= 1.0 && leg <= legs as f64 {
                format!("leg {}", leg.round())
            } else {
                String::new()
            }
        })
        .draw()?;
    for (leg, state, from_s, to_s) in phases {
        let y = rows - leg as f64;
        let (h, color) = match state {
            LegState::Support => (0.3, BLACK.filled()),
            LegState::Transfer => (0.05, BLUE.filled()),
            LegState::ExtraTransfer => (0.15, RED.filled()),
        };
        c.draw_series([Rectangle::new([(from_s, y - h), (to_s, y + h)], color)])?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_label_takes_the_next_free_place_and_none_leaves_the_bounds() {
        let mut p = Placer::new(Rect { x0: 0, y0: 0, x1: 100, y1: 40 });
        let a = p.place("leg 4", 11.0, [(10, 0)]).unwrap();
        assert_eq!(a, (10, 0));
        // The same place is taken; the next candidate is used.
        let b = p.place("leg 4", 11.0, [(12, 2), (10, 20)]).unwrap();
        assert_eq!(b, (10, 20));
        // Past the right edge: no place, counted.
        assert_eq!(p.place("a long label that cannot fit", 11.0, [(90, 0)]), None);
        assert_eq!(p.omitted, 1);
    }

    #[test]
    fn equal_scale_gives_both_axes_one_mm_per_pixel_ratio() {
        let (x, y) = equal_scale((0.0, 1000.0), (0.0, 100.0), (500, 250));
        assert_eq!(x, (0.0, 1000.0));
        assert!(((x.1 - x.0) / 500.0 - (y.1 - y.0) / 250.0).abs() < 1e-9);
        assert!((y.0 + y.1 - 100.0).abs() < 1e-9, "centred on the data");
        let (x, y) = equal_scale((0.0, 10.0), (0.0, 100.0), (500, 250));
        assert_eq!(y, (0.0, 100.0));
        assert!(((x.1 - x.0) / 500.0 - (y.1 - y.0) / 250.0).abs() < 1e-9);
    }
}
