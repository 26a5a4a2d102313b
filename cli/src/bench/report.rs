//! The report of `wavecrab bench`: a table and an SVG chart.

use super::*;

/// The report as a table.
pub fn table(r: &Results) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let f = &r.machine;
    let _ = writeln!(
        s,
        "machine: {} | {} cores | kernel {} | preemption {} | clocksource {} | governor {} | real time: {}",
        f.cpu_model.as_deref().unwrap_or("unknown CPU"),
        f.cores,
        f.kernel.as_deref().unwrap_or("?"),
        f.preemption,
        f.clocksource.as_deref().unwrap_or("unreadable"),
        f.governor.as_deref().unwrap_or("unreadable"),
        r.rt
    );
    let _ =
        writeln!(s, "{:<38} {:>9} {:>10} {:>10} {:>10} {:>10}", "metric (us)", "samples", "p50", "p99", "p99.9", "max");
    for (k, v) in &r.metrics {
        let _ = writeln!(
            s,
            "{:<38} {:>9} {:>10.2} {:>10.2} {:>10.2} {:>10.2}",
            k, v.samples, v.p50_us, v.p99_us, v.p999_us, v.max_us
        );
    }
    let _ = writeln!(
        s,
        "{:<38} {:>12} {:>14} {:>12} {:>12}",
        "process", "iterations", "allocs/iter", "RSS start", "RSS end"
    );
    for (k, p) in &r.processes {
        let _ = writeln!(
            s,
            "{:<38} {:>12} {:>14} {:>9} KiB {:>9} KiB",
            k, p.iterations, p.allocations_per_iteration, p.rss_start_kib, p.rss_end_kib
        );
    }
    if let Some(base) = r.metrics.get("wire.fake_cycle") {
        for (prefix, title) in [
            ("wire.", "setpoint to wire, against the fake backend's cycle (same run):"),
            ("bus_cycle.", "bus cycle (setpoints in to feedback out, buses emulated), against the same:"),
        ] {
            let _ = writeln!(s, "{title}");
            for (k, v) in r.metrics.iter().filter(|(k, _)| k.starts_with(prefix) && *k != "wire.fake_cycle") {
                let _ = writeln!(
                    s,
                    "  {:<36} p50 {:>8.2} us ({:>6.2}x)  p99 {:>8.2} us ({:>6.2}x)  max {:>9.2} us",
                    &k[prefix.len()..],
                    v.p50_us,
                    ratio(v.p50_us, base.p50_us),
                    v.p99_us,
                    ratio(v.p99_us, base.p99_us),
                    v.max_us
                );
            }
        }
    }
    let _ = writeln!(s, "targets:");
    for t in &r.targets {
        let _ = writeln!(
            s,
            "  {:<60} {:>9.3} (limit {}) {}",
            t.what,
            t.measured,
            t.limit,
            if t.met { "met" } else { "MISSED" }
        );
    }
    s
}

/// An SVG of the latency distributions: for each metric, the fraction of samples at or below
/// a latency (log scale); metrics with percentiles only are drawn through those.
pub fn svg(r: &Results) -> String {
    use plotters::prelude::*;
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, (1200, 700)).into_drawing_area();
        let draw = || -> Result<(), Box<dyn std::error::Error + '_>> {
            root.fill(&WHITE)?;
            let hi = r.metrics.values().map(|s| s.max_us).fold(1.0f64, f64::max) * 2.0;
            let mut c = ChartBuilder::on(&root)
                .caption("wavecrab bench: latency distributions", ("sans-serif", 20))
                .margin(10)
                .x_label_area_size(35)
                .y_label_area_size(60)
                .build_cartesian_2d((0.05f64..hi).log_scale(), 0.0f64..1.0f64)?;
            c.configure_mesh().x_desc("latency (us, log scale)").y_desc("fraction of samples at or below").draw()?;
            for (i, (k, v)) in r.metrics.iter().enumerate() {
                let color = Palette99::pick(i).to_rgba();
                let pts: Vec<(f64, f64)> = if v.cdf.is_empty() {
                    vec![(v.p50_us, 0.5), (v.p99_us, 0.99), (v.p999_us, 0.999), (v.max_us, 1.0)]
                } else {
                    v.cdf.iter().map(|[q, us]| (*us, *q)).collect()
                };
                c.draw_series(LineSeries::new(pts.into_iter().map(|(x, y)| (x.max(0.05), y)), color))?
                    .label(k.clone())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
            }
            c.configure_series_labels()
                .position(SeriesLabelPosition::LowerRight)
                .border_style(BLACK)
                .background_style(WHITE.mix(0.8))
                .draw()?;
            root.present()?;
            Ok(())
        };
        if let Err(e) = draw() {
            let _ = root.draw(&Text::new(format!("plot failed: {e}"), (20, 20), ("sans-serif", 16)));
        }
    }
    out
}
