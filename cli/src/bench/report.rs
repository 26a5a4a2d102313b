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
    let _ = writeln!(s, "CPU time taken by the hypervisor over the run (steal): {:.1} %", r.steal_share * 100.0);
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
        "{:<38} {:>12} {:>14} {:>12} {:>12} {:>30}",
        "process", "iterations", "allocs/iter", "RSS start", "RSS end", "of it: own + binary + topics"
    );
    for (k, p) in &r.processes {
        let _ = writeln!(
            s,
            "{:<38} {:>12} {:>14.4} {:>8} KiB {:>8} KiB {:>8} + {:>6} + {:>8} KiB",
            k,
            p.iterations,
            p.allocations_per_iteration,
            p.rss_start_kib,
            p.rss_end_kib,
            p.private_end_kib,
            p.file_end_kib,
            p.shmem_end_kib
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
    if !r.ratios.is_empty() {
        let _ = writeln!(s, "ratios over interleaved blocks (median [interquartile range], block pairs):");
        for (k, v) in &r.ratios {
            let _ = writeln!(s, "  {:<66} {:>7.3} [{:.3}, {:.3}] n={}", k, v.median, v.q25, v.q75, v.blocks);
        }
    }
    if !r.per_group.is_empty() {
        let _ = writeln!(s, "per group, not comparisons (median [interquartile range], groups):");
        for (k, v) in &r.per_group {
            let _ = writeln!(s, "  {:<66} {:>7.3} [{:.3}, {:.3}] n={}", k, v.median, v.q25, v.q75, v.blocks);
        }
    }
    let _ = writeln!(s, "targets:");
    for t in &r.targets {
        let interval = match t.interval {
            Some([lo, hi]) => format!(" [{lo:.3}, {hi:.3}]"),
            None => String::new(),
        };
        let _ = writeln!(
            s,
            "  {:<66} {:>9.3}{} (limit {}) {}",
            t.what,
            t.measured,
            interval,
            t.limit,
            if t.met { "met".to_owned() } else { t.verdict.to_uppercase() }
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
        let root = SVGBackend::with_string(&mut out, (1200, 1000)).into_drawing_area();
        let (top, bottom) = root.split_vertically(700);
        let draw = || -> Result<(), Box<dyn std::error::Error + '_>> {
            root.fill(&WHITE)?;
            let hi = r.metrics.values().map(|s| s.max_us).fold(1.0f64, f64::max) * 2.0;
            let mut c = ChartBuilder::on(&top)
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
            draw_ratios(&bottom, r)?;
            root.present()?;
            Ok(())
        };
        if let Err(e) = draw() {
            let _ = root.draw(&Text::new(format!("plot failed: {e}"), (20, 20), ("sans-serif", 16)));
        }
    }
    out
}

/// The ratios over interleaved blocks: each median as a dot, its interquartile range as a bar,
/// one row per ratio, named on the left.
fn draw_ratios<DB: plotters::prelude::DrawingBackend>(
    area: &plotters::prelude::DrawingArea<DB, plotters::coord::Shift>,
    r: &Results,
) -> Result<(), Box<dyn std::error::Error>>
where
    DB::ErrorType: 'static,
{
    use plotters::prelude::*;
    let rows: Vec<(&String, &Spread)> = r.ratios.iter().collect();
    if rows.is_empty() {
        return Ok(());
    }
    let hi = rows.iter().map(|(_, s)| s.q75).filter(|v| v.is_finite()).fold(1.2f64, f64::max) * 1.1;
    let (labels, plot) = area.split_horizontally(480);
    let n = rows.len() as f64;
    let mut c = ChartBuilder::on(&plot)
        .caption("ratios over interleaved blocks: median and interquartile range", ("sans-serif", 16))
        .margin(10)
        .x_label_area_size(30)
        .build_cartesian_2d(0.0f64..hi, -0.5f64..n - 0.5)?;
    c.configure_mesh().disable_y_mesh().y_labels(0).x_desc("ratio").draw()?;
    c.draw_series(std::iter::once(PathElement::new(vec![(1.0, -0.5), (1.0, n - 0.5)], BLACK.mix(0.4))))?;
    for (i, (_, s)) in rows.iter().enumerate() {
        let y = n - 1.0 - i as f64;
        c.draw_series(std::iter::once(PathElement::new(vec![(s.q25, y), (s.q75, y)], BLUE.stroke_width(3))))?;
        c.draw_series(std::iter::once(Circle::new((s.median, y), 4, BLUE.filled())))?;
    }
    // The row names, aligned with the rows of the chart (its plotting area starts below the
    // caption and ends above the x labels).
    let (_, h) = labels.dim_in_pixel();
    let (y0, y1) = (38.0, h as f64 - 40.0);
    for (i, (k, s)) in rows.iter().enumerate() {
        let y = y0 + (y1 - y0) * (i as f64 + 0.5) / n;
        let text = format!("{k}: {:.2} [{:.2}, {:.2}]", s.median, s.q25, s.q75);
        labels.draw(&Text::new(text, (8, y as i32 - 6), ("sans-serif", 11)))?;
    }
    // The figures per group that compare nothing, below the names.
    for (i, (k, s)) in r.per_group.iter().take(2).enumerate() {
        let text = format!("per group: {k}: {:.3} [{:.3}, {:.3}]", s.median, s.q25, s.q75);
        labels.draw(&Text::new(text, (8, (y1 + 8.0 + 14.0 * i as f64) as i32), ("sans-serif", 11)))?;
    }
    Ok(())
}
