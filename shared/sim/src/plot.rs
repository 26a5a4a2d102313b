//! SVG plots of a report: the LSM against time with its event points labelled (as the
//! paper's Figs 16-18) above a gait diagram (support and transfer bars per leg).

use plotters::prelude::*;
use wavecrab_gait::LegState;

use crate::runner::Report;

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
    let (top, bottom) = root.split_vertically(HEIGHT * 3 / 5);
    let t_end = r.summary.duration_s.max(1.0);
    let (lo, hi) = r.lsm.iter().fold((0.0f64, 1.0f64), |(lo, hi), p| (lo.min(p[1]), hi.max(p[1])));
    let mut lsm = ChartBuilder::on(&top)
        .caption(format!("{}: longitudinal stability margin", r.scenario), ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..t_end, (lo - 10.0)..(hi * 1.08))?;
    lsm.configure_mesh().x_desc("time (s)").y_desc("LSM (mm)").draw()?;
    lsm.draw_series(LineSeries::new(r.lsm.iter().map(|p| (p[0], p[1])), &BLUE))?
        .label("LSM")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
    lsm.draw_series(LineSeries::new([(0.0, 0.0), (t_end, 0.0)], BLACK.mix(0.4)))?;
    // Label the event points near the bottom of the curve, as the paper's figures do.
    let label_below = lo + (hi - lo) * 0.2;
    for e in &r.events {
        let (prefix, lsm_v) = match e.kind {
            "lift_off" => ("fs", e.lsm_after_mm),
            "touch_down" => ("ft", e.lsm_before_mm),
            "no_contact" => ("nc", e.lsm_before_mm),
            "contact" => ("c", e.lsm_before_mm),
            _ => continue,
        };
        lsm.draw_series([Circle::new((e.t_s, lsm_v), 3, RED.filled())])?;
        if lsm_v < label_below {
            lsm.draw_series([Text::new(
                format!("{prefix}{}", e.leg),
                (e.t_s, lsm_v - (hi - lo) * 0.04),
                ("sans-serif", 11),
            )])?;
        }
    }
    for c in &r.controls {
        let color = if c.kind == "hollow" { GREEN } else { MAGENTA };
        lsm.draw_series(LineSeries::new([(c.t_s, lo - 10.0), (c.t_s, hi * 1.08)], color.mix(0.5)))?;
    }
    lsm.configure_series_labels().border_style(BLACK).background_style(WHITE.mix(0.8)).draw()?;

    let legs = r.params.legs as u32;
    let mut diagram = ChartBuilder::on(&bottom)
        .caption("gait diagram (bar: support; thin: transfer; red: extra-transfer)", ("sans-serif", 16))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..t_end, 0.0..(legs as f64 + 1.0))?;
    diagram
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc("leg")
        .y_labels(legs as usize + 2)
        .y_label_formatter(&|y| {
            let leg = legs as f64 + 1.0 - *y;
            if (leg - leg.round()).abs() < 1e-9 && leg >= 1.0 && leg <= legs as f64 {
                format!("{}", leg.round())
            } else {
                String::new()
            }
        })
        .draw()?;
    for p in &r.phases {
        let y = legs as f64 + 1.0 - p.leg as f64;
        let (h, color) = match p.state {
            LegState::Support => (0.3, BLACK.filled()),
            LegState::Transfer => (0.05, BLUE.filled()),
            LegState::ExtraTransfer => (0.15, RED.filled()),
        };
        diagram.draw_series([Rectangle::new([(p.from_s, y - h), (p.to_s, y + h)], color)])?;
    }
    Ok(())
}
