//! SVG plots of a report: the LSM against time with its event points labelled (as the
//! paper's Figs 16-18) above a gait diagram (support and transfer bars per leg).

use plotters::prelude::*;

use crate::runner::Report;

pub mod layout;

use layout::{Frame, Mark, Placer, Rect, LEGEND_W};

const WIDTH: u32 = 1200;
const HEIGHT: u32 = 800;

/// Renders the report as an SVG document.
pub fn svg(r: &Report) -> String {
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, (WIDTH, HEIGHT)).into_drawing_area();
        // Drawing into a string cannot fail for I/O reasons; a failure here is a bug in the
        // ranges, reported in the SVG as text rather than a panic.
        if let Err(e) = draw(&root, r) {
            let _ = root.draw(&Text::new(format!("plot failed: {e}"), (20, 20), ("sans-serif", 16)));
        }
        let _ = root.present();
    }
    out
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, plotters::coord::Shift>,
    r: &Report,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    root.fill(&WHITE)?;
    let (plots, side) = root.split_horizontally(WIDTH - LEGEND_W);
    let (top, bottom) = plots.split_vertically(HEIGHT * 3 / 5);
    let t_end = r.summary.duration_s.max(1.0);
    let (lo, hi) = r.lsm.iter().fold((0.0f64, 1.0f64), |(lo, hi), p| (lo.min(p[1]), hi.max(p[1])));
    let (y0, y1) = (lo - 10.0 - (hi - lo) * 0.05, hi * 1.08);
    let mut lsm = Frame::titled(&format!("{}: longitudinal stability margin", r.scenario), 20).build(
        &top,
        (0.0, t_end),
        (y0, y1),
    )?;
    lsm.configure_mesh().x_desc("time (s)").y_desc("LSM (mm)").draw()?;
    lsm.draw_series(LineSeries::new(r.lsm.iter().map(|p| (p[0], p[1])), &BLUE))?;
    lsm.draw_series(LineSeries::new([(0.0, 0.0), (t_end, 0.0)], BLACK.mix(0.4)))?;
    // Label the event points below the curve, as the paper's figures do: each label at the
    // first place below its point that no other label takes, with a leader line when it is
    // not right under its point.
    let mut placer = Placer::new(Rect::of(lsm.plotting_area()));
    let label_below = lo + (hi - lo) * 0.2;
    let mut labels = Vec::new();
    for e in &r.events {
        let (prefix, lsm_v) = match e.kind {
            "lift_off" => ("fs", e.lsm_after_mm),
            "touch_down" => ("ft", e.lsm_before_mm),
            "no_contact" => ("nc", e.lsm_before_mm),
            "contact" => ("c", e.lsm_before_mm),
            _ => continue,
        };
        lsm.draw_series([Circle::new((e.t_s, lsm_v), 3, RED.filled())])?;
        let p = lsm.backend_coord(&(e.t_s, lsm_v));
        placer.block(Rect { x0: p.0 - 3, y0: p.1 - 3, x1: p.0 + 4, y1: p.1 + 4 });
        if lsm_v < label_below {
            labels.push((format!("{prefix}{}", e.leg), p));
        }
    }
    const SIZE: f64 = 13.0;
    for (text, p) in &labels {
        let (w, h) = layout::text_size(text, SIZE);
        let mut candidates = vec![(p.0 - w / 2, p.1 + 5), (p.0 + 6, p.1 - h / 2), (p.0 - 6 - w, p.1 - h / 2)];
        candidates.extend((1..6).flat_map(|k| [(p.0 - w / 2, p.1 + 5 + 14 * k), (p.0 + 4, p.1 + 5 + 14 * k)]));
        candidates.extend((0..4).map(|k| (p.0 - w / 2, p.1 - 5 - h - 14 * k)));
        if let Some(at) = placer.place(text, SIZE, candidates) {
            layout::draw_label(root, text, SIZE, at, *p, 8)?;
        }
    }
    for c in &r.controls {
        let color = if c.kind == "hollow" { GREEN } else { MAGENTA };
        lsm.draw_series(LineSeries::new([(c.t_s, y0), (c.t_s, y1)], color.mix(0.5)))?;
    }

    let phases = r.phases.iter().map(|p| (p.leg as usize, p.state, p.from_s, p.to_s));
    layout::gait_diagram(&bottom, Frame::titled("gait diagram", 16), t_end, r.params.legs, phases)?;
    let mut entries = vec![
        ("LSM".to_owned(), Mark::Line(BLUE)),
        ("LSM = 0: stability limit".to_owned(), Mark::Faint(BLACK)),
        ("event point, labelled:".to_owned(), Mark::Dot(RED)),
        ("fsN lift-off of leg N".to_owned(), Mark::Note),
        ("ftN touch-down of leg N".to_owned(), Mark::Note),
        ("ncN no contact (a hole)".to_owned(), Mark::Note),
        ("cN contact after a hole".to_owned(), Mark::Note),
        ("hollow control".to_owned(), Mark::Line(GREEN)),
        ("protrusion control".to_owned(), Mark::Line(MAGENTA)),
        ("support".to_owned(), Mark::Bar(BLACK, 5)),
        ("transfer".to_owned(), Mark::Bar(BLUE, 1)),
        ("extra-transfer".to_owned(), Mark::Bar(RED, 3)),
    ];
    if placer.omitted > 0 {
        entries.push((format!("{} labels left out (no room)", placer.omitted), Mark::Note));
    }
    layout::legend(&side, Some("legend"), &entries)?;
    Ok(())
}

/// The measurements of a run on world-frame ground as an SVG document, as the paper's Figs 20
/// and 21: the body's velocity (41-point median) and its mean against the commanded speed,
/// above the body's height and the base-plane estimate under it. `None` without measurements.
pub fn measured_svg(r: &Report) -> Option<String> {
    let m = r.measured.as_ref()?;
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, (WIDTH, HEIGHT)).into_drawing_area();
        if let Err(e) = draw_measured(&root, r, m) {
            let _ = root.draw(&Text::new(format!("plot failed: {e}"), (20, 20), ("sans-serif", 16)));
        }
        let _ = root.present();
    }
    Some(out)
}

fn draw_measured<DB: DrawingBackend>(
    root: &DrawingArea<DB, plotters::coord::Shift>,
    r: &Report,
    m: &crate::measure::Measured,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    root.fill(&WHITE)?;
    let (plots, side) = root.split_horizontally(WIDTH - LEGEND_W);
    let (top, bottom) = plots.split_vertically(HEIGHT / 2);
    let t_end = r.summary.duration_s.max(1.0);
    let v0 = r.summary.commanded_speed_mm_s;
    let (lo, hi) = m.velocity.iter().fold((0.0f64, v0 * 1.5), |(lo, hi), p| (lo.min(p[1]), hi.max(p[1])));
    let caption = format!("{}: body velocity (median of 41, every {} s)", r.scenario, m.sample_period_s);
    let mut v = Frame::titled(&caption, 20).build(&top, (0.0, t_end), (lo, hi * 1.1))?;
    v.configure_mesh().x_desc("time (s)").y_desc("velocity (mm/s)").draw()?;
    v.draw_series(LineSeries::new(m.velocity.iter().map(|p| (p[0], p[1])), &BLUE))?;
    let mean = m.mean_velocity_mm_s;
    v.draw_series(LineSeries::new([(0.0, mean), (t_end, mean)], RED))?;
    v.draw_series(LineSeries::new([(0.0, v0), (t_end, v0)], BLACK.mix(0.4)))?;
    let (zlo, zhi) = m
        .body_height
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p[1]).min(p[2]), hi.max(p[1]).max(p[2])));
    let pad = ((zhi - zlo) * 0.05).max(10.0);
    let mut z = Frame::titled("body height and the base plane under it (world z)", 18).build(
        &bottom,
        (0.0, t_end),
        (zlo - pad, zhi + pad),
    )?;
    z.configure_mesh().x_desc("time (s)").y_desc("z (mm)").draw()?;
    z.draw_series(LineSeries::new(m.body_height.iter().map(|p| (p[0], p[1])), &BLUE))?;
    z.draw_series(LineSeries::new(m.body_height.iter().map(|p| (p[0], p[2])), &GREEN))?;
    layout::legend(
        &side,
        Some("velocity"),
        &[
            ("measured".to_owned(), Mark::Line(BLUE)),
            (format!("mean {mean:.3} mm/s"), Mark::Line(RED)),
            (format!("commanded {v0} mm/s"), Mark::Faint(BLACK)),
            ("body height".to_owned(), Mark::Line(BLUE)),
            ("base plane under the body".to_owned(), Mark::Line(GREEN)),
        ],
    )?;
    Ok(())
}
