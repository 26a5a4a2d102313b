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
    let (top, bottom) = root.split_vertically(HEIGHT / 2);
    let t_end = r.summary.duration_s.max(1.0);
    let v0 = r.summary.commanded_speed_mm_s;
    let (lo, hi) = m.velocity.iter().fold((0.0f64, v0 * 1.5), |(lo, hi), p| (lo.min(p[1]), hi.max(p[1])));
    let mut v = ChartBuilder::on(&top)
        .caption(
            format!("{}: body velocity (median of 41, every {} s)", r.scenario, m.sample_period_s),
            ("sans-serif", 20),
        )
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..t_end, lo..(hi * 1.1))?;
    v.configure_mesh().x_desc("time (s)").y_desc("velocity (mm/s)").draw()?;
    v.draw_series(LineSeries::new(m.velocity.iter().map(|p| (p[0], p[1])), &BLUE))?
        .label("measured")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
    let mean = m.mean_velocity_mm_s;
    v.draw_series(LineSeries::new([(0.0, mean), (t_end, mean)], RED))?
        .label(format!("mean {mean:.3} mm/s"))
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
    v.draw_series(LineSeries::new([(0.0, v0), (t_end, v0)], BLACK.mix(0.4)))?
        .label(format!("commanded {v0} mm/s"))
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.mix(0.4)));
    v.configure_series_labels().position(SeriesLabelPosition::LowerRight).background_style(WHITE).draw()?;
    let (zlo, zhi) = m
        .body_height
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p[1]).min(p[2]), hi.max(p[1]).max(p[2])));
    let pad = ((zhi - zlo) * 0.05).max(10.0);
    let mut z = ChartBuilder::on(&bottom)
        .caption("body height and the base plane under it (world z)", ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..t_end, (zlo - pad)..(zhi + pad))?;
    z.configure_mesh().x_desc("time (s)").y_desc("z (mm)").draw()?;
    z.draw_series(LineSeries::new(m.body_height.iter().map(|p| (p[0], p[1])), &BLUE))?
        .label("body")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
    z.draw_series(LineSeries::new(m.body_height.iter().map(|p| (p[0], p[2])), &GREEN))?
        .label("base plane under the body")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], GREEN));
    z.configure_series_labels().position(SeriesLabelPosition::UpperLeft).background_style(WHITE).draw()?;
    Ok(())
}
