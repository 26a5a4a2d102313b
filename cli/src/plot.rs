//! `wavecrab plot FILE [--out-dir DIR]`: SVG plots of a recording.
//!
//! - `lsm.svg`: the LSM against time, adaptations (hollow, protrusion and velocity control,
//!   stops) marked;
//! - `gait.svg`: the gait diagram, support / transfer / extra-transfer per leg;
//! - `feet.svg`: foot trajectories in the body frame, commanded and measured (side and top);
//! - `stroke_speed.svg`: stroke and body speed against time;
//! - `terrain.svg`: the terrain as the feet found it (the paper's Section 3 a-posteriori
//!   map): every foothold in the world frame with its height, and every hole (no contact);
//! - `velocity.svg`, on world-frame ground: the body's velocity (41-point median) and height
//!   as the paper plotted them (Figs 20 and 21), measured as `wavecrab run` measures them.

use std::path::{Path, PathBuf};

use anyhow::Context;
use plotters::prelude::*;
use wavecrab_messages::{contact_kind, ContactBatch, EventCode, Feedback, GaitEvent, Setpoints};
use wavecrab_recording::{read, Recording};
use wavecrab_sim::plot::layout::{self, Frame, Mark, Placer, Rect, LEGEND_W};
use wavecrab_sim::runner::{build_report, End};
use wavecrab_sim::Scenario;

const W: u32 = 1200;
const H: u32 = 700;
/// Points per drawn series at most (the recording keeps every tick).
const MAX_POINTS: usize = 2000;

const LEG_COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

struct Data {
    name: String,
    legs: usize,
    /// Depth of the base plane below the body, mm (heights are drawn relative to it).
    base_height_mm: f64,
    setpoints: Vec<Setpoints>,
    feedback: Vec<Feedback>,
    contacts: Vec<ContactBatch>,
    events: Vec<GaitEvent>,
    /// The recorded scenario, when the header holds one that parses.
    scenario: Option<Scenario>,
}

fn thin<T>(v: &[T]) -> impl Iterator<Item = &T> {
    let step = (v.len() / MAX_POINTS).max(1);
    v.iter().step_by(step)
}

fn range(vals: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) =
        vals.filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1.0);
    (lo - pad, hi + pad)
}

type Res<DB> = Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// The label and colour of an adaptation or a stop on the LSM plot; `None` for other events.
fn adaptation(e: &GaitEvent) -> Option<(&'static str, RGBColor)> {
    match e.kind {
        k if k == EventCode::HollowControl as u8 => Some(("hollow", GREEN)),
        k if k == EventCode::ProtrusionControl as u8 => Some(("protrusion", MAGENTA)),
        k if k == EventCode::VelocityControl as u8 => Some(("velocity", CYAN)),
        k if k == EventCode::Stop as u8 => Some(("stop", RED)),
        _ => None,
    }
}

/// Font size of the labels on the data.
const LABEL: f64 = 13.0;

fn lsm<DB: DrawingBackend>(root: &DrawingArea<DB, plotters::coord::Shift>, d: &Data) -> Res<DB> {
    root.fill(&WHITE)?;
    let (plot, side) = root.split_horizontally(W - LEGEND_W);
    let t_end = d.setpoints.last().map(|s| s.t_s).unwrap_or(1.0).max(1e-3);
    let (lo, hi) = range(d.setpoints.iter().map(|s| s.lsm_mm));
    let lo = lo.min(0.0);
    // A band above the curve for the adaptations' labels, so that none sits on the data.
    let top = hi + (hi - lo) * 0.6;
    let mut c = Frame::titled(&format!("{}: longitudinal stability margin", d.name), 20).build(
        &plot,
        (0.0, t_end),
        (lo, top),
    )?;
    c.configure_mesh().x_desc("time (s)").y_desc("LSM (mm)").draw()?;
    c.draw_series(LineSeries::new(thin(&d.setpoints).map(|s| (s.t_s, s.lsm_mm)), &BLUE))?;
    c.draw_series(LineSeries::new([(0.0, 0.0), (t_end, 0.0)], BLACK.mix(0.4)))?;
    let area = Rect::of(c.plotting_area());
    let band_bottom = c.backend_coord(&(0.0, hi)).1;
    let mut placer = Placer::new(Rect { y1: band_bottom, ..area });
    let mut shown = Vec::new();
    for e in &d.events {
        let Some((name, color)) = adaptation(e) else { continue };
        c.draw_series(LineSeries::new([(e.t_s, lo), (e.t_s, top)], color.mix(0.6)))?;
        if !shown.contains(&name) {
            shown.push(name);
        }
        // Staggered rows in the band: right of the event's line, else left of it.
        let text = format!("{name} leg {}", e.leg);
        let (w, h) = layout::text_size(&text, LABEL);
        let x = c.backend_coord(&(e.t_s, hi)).0;
        let rows = (area.y0 + 4..band_bottom - h).step_by(h as usize + 2);
        let candidates: Vec<(i32, i32)> = rows.flat_map(|y| [(x + 3, y), (x - 3 - w, y)]).collect();
        if let Some(at) = placer.place(&text, LABEL, candidates) {
            root.draw(&Text::new(text, at, layout::top_left(LABEL)))?;
        }
    }
    let mut entries =
        vec![("LSM".to_owned(), Mark::Line(BLUE)), ("LSM = 0: stability limit".to_owned(), Mark::Faint(BLACK))];
    for (name, color) in [("hollow", GREEN), ("protrusion", MAGENTA), ("velocity", CYAN), ("stop", RED)] {
        if shown.contains(&name) {
            entries.push((format!("{name} control"), Mark::Line(color)));
        }
    }
    if !shown.is_empty() {
        entries.push(("label: control and its leg".to_owned(), Mark::Note));
    }
    if placer.omitted > 0 {
        entries.push((format!("{} labels left out (no room)", placer.omitted), Mark::Note));
    }
    layout::legend(&side, Some("legend"), &entries)?;
    Ok(())
}

fn gait<DB: DrawingBackend>(root: &DrawingArea<DB, plotters::coord::Shift>, d: &Data) -> Res<DB> {
    root.fill(&WHITE)?;
    let (plot, side) = root.split_horizontally(W - LEGEND_W);
    let t_end = d.setpoints.last().map(|s| s.t_s).unwrap_or(1.0).max(1e-3);
    let legs = d.legs;
    layout::legend(
        &side,
        Some("legend"),
        &[
            ("support".to_owned(), Mark::Bar(BLACK, 6)),
            ("transfer".to_owned(), Mark::Bar(BLUE, 1)),
            ("extra-transfer".to_owned(), Mark::Bar(RED, 3)),
        ],
    )?;
    // Each leg's spans of one state, from the recorded leg states.
    let mut phases = Vec::new();
    for leg in 0..legs {
        let mut start = 0usize;
        for i in 1..=d.setpoints.len() {
            let state = d.setpoints[start].leg_state[leg];
            if i < d.setpoints.len() && d.setpoints[i].leg_state[leg] == state {
                continue;
            }
            // A code no version writes draws no bar.
            if let Some(state) = wavecrab_messages::leg_state_of(state) {
                phases.push((leg + 1, state, d.setpoints[start].t_s, d.setpoints[i - 1].t_s));
            }
            start = i;
        }
    }
    let caption = format!("{}: gait diagram", d.name);
    layout::gait_diagram(&plot, Frame::titled(&caption, 18), t_end, legs, phases)?;
    Ok(())
}

fn feet<DB: DrawingBackend>(root: &DrawingArea<DB, plotters::coord::Shift>, d: &Data) -> Res<DB> {
    root.fill(&WHITE)?;
    let (plots, side) = root.split_horizontally(W - LEGEND_W);
    let plots = plots.titled(&format!("{}: foot trajectories, body frame", d.name), ("sans-serif", 18))?;
    let (pw, _) = plots.dim_in_pixel();
    let (side_view, top_view) = plots.split_horizontally(pw / 2);
    let all = || d.setpoints.iter().flat_map(|s| s.foot_mm[..d.legs].iter().copied());
    let (x0, x1) = range(all().map(|p| p.x));
    let (y0, y1) = range(all().map(|p| p.y));
    let (z0, z1) =
        range(all().map(|p| p.z).chain(d.feedback.iter().flat_map(|f| f.foot_mm[..d.legs].iter().map(|p| p.z))));
    for (area, title, vertical) in [(&side_view, "side view (x, z)", true), (&top_view, "top view (x, y)", false)] {
        let frame = Frame::titled(title, 14).labels(35, 55);
        let (xr, vr) =
            if vertical { ((x0, x1), (z0, z1)) } else { frame.equal_axes(area.dim_in_pixel(), (x0, x1), (y0, y1))? };
        let mut c = frame.build(area, xr, vr)?;
        c.configure_mesh().x_desc("x (mm)").y_desc(if vertical { "z (mm)" } else { "y (mm)" }).draw()?;
        for leg in 0..d.legs {
            let color = LEG_COLORS[leg % LEG_COLORS.len()];
            let pick = |p: wavecrab_messages::PointMm| (p.x, if vertical { p.z } else { p.y });
            c.draw_series(LineSeries::new(thin(&d.setpoints).map(|s| pick(s.foot_mm[leg])), color))?;
            c.draw_series(
                thin(&d.feedback)
                    .step_by(4)
                    .map(|f| pick(f.foot_mm[leg]))
                    .filter(|p| p.0.is_finite() && p.1.is_finite())
                    .map(|p| Circle::new(p, 1, color.mix(0.5).filled())),
            )?;
        }
    }
    let mut entries: Vec<(String, Mark)> =
        (0..d.legs).map(|leg| (format!("leg {}", leg + 1), Mark::Line(LEG_COLORS[leg % LEG_COLORS.len()]))).collect();
    entries.push(("line: commanded".to_owned(), Mark::Note));
    entries.push(("dots: measured".to_owned(), Mark::Dot(RGBColor(128, 128, 128))));
    layout::legend(&side, Some("legend"), &entries)?;
    Ok(())
}

fn stroke_speed<DB: DrawingBackend>(root: &DrawingArea<DB, plotters::coord::Shift>, d: &Data) -> Res<DB> {
    root.fill(&WHITE)?;
    let (plots, side) = root.split_horizontally(W - LEGEND_W);
    let t_end = d.setpoints.last().map(|s| s.t_s).unwrap_or(1.0).max(1e-3);
    let (upper, lower) = plots.split_vertically(H / 2);
    let (s0, s1) = range(d.setpoints.iter().map(|s| s.stroke_mm));
    let mut c =
        Frame::titled(&format!("{}: stroke", d.name), 18).labels(30, 60).build(&upper, (0.0, t_end), (s0, s1))?;
    c.configure_mesh().x_desc("time (s)").y_desc("stroke (mm)").draw()?;
    c.draw_series(LineSeries::new(thin(&d.setpoints).map(|s| (s.t_s, s.stroke_mm)), &BLUE))?;
    let (v0, v1) = range(d.setpoints.iter().map(|s| s.speed_mm_s));
    let mut c = Frame::titled("body speed", 18).labels(30, 60).build(&lower, (0.0, t_end), (v0.min(0.0), v1))?;
    c.configure_mesh().x_desc("time (s)").y_desc("speed (mm/s)").draw()?;
    c.draw_series(LineSeries::new(thin(&d.setpoints).map(|s| (s.t_s, s.speed_mm_s)), &RED))?;
    layout::legend(
        &side,
        Some("legend"),
        &[("stroke".to_owned(), Mark::Line(BLUE)), ("speed".to_owned(), Mark::Line(RED))],
    )?;
    Ok(())
}

/// A foothold (or a hole) in the world frame: the body-frame contact point plus the body's
/// travel along the crab direction at that tick.
struct Foothold {
    leg: u8,
    x_mm: f64,
    y_mm: f64,
    z_mm: f64,
    hole: bool,
}

fn footholds(d: &Data) -> Vec<Foothold> {
    // Where the body stood in the world at a tick (the setpoints' world position).
    let body_at = |tick: u64| -> [f64; 2] {
        let i = d.setpoints.partition_point(|s| s.tick < tick);
        d.setpoints.get(i.min(d.setpoints.len().saturating_sub(1))).map(|s| s.body_xy_mm).unwrap_or([0.0; 2])
    };
    let mut out = Vec::new();
    for b in &d.contacts {
        for e in &b.events[..(b.count as usize).min(b.events.len())] {
            let body = body_at(b.tick);
            out.push(Foothold {
                leg: e.leg,
                x_mm: e.pos_mm.x + body[0],
                y_mm: e.pos_mm.y + body[1],
                // Relative to the base plane: the heights scenario files give.
                z_mm: e.pos_mm.z + d.base_height_mm,
                hole: e.kind == contact_kind::NO_CONTACT,
            });
        }
    }
    out
}

fn terrain<DB: DrawingBackend>(root: &DrawingArea<DB, plotters::coord::Shift>, d: &Data) -> Res<DB> {
    root.fill(&WHITE)?;
    let (plot, side) = root.split_horizontally(W - LEGEND_W);
    let f = footholds(d);
    let (x0, x1) = range(f.iter().map(|p| p.x_mm));
    let (y0, y1) = range(f.iter().map(|p| p.y_mm));
    let (z0, z1) = range(f.iter().filter(|p| !p.hole).map(|p| p.z_mm));
    let caption = format!("{}: terrain found by the feet (world frame)", d.name);
    let frame = Frame::titled(&caption, 18);
    let (xr, yr) = frame.equal_axes(plot.dim_in_pixel(), (x0, x1), (y0, y1))?;
    let mut c = frame.build(&plot, xr, yr)?;
    c.configure_mesh().x_desc("x (mm)").y_desc("y (mm)").draw()?;
    let shade = |z: f64| {
        let u = ((z - z0) / (z1 - z0).max(1e-9)).clamp(0.0, 1.0);
        RGBColor((40.0 + 200.0 * u) as u8, 80, (240.0 - 200.0 * u) as u8)
    };
    c.draw_series(f.iter().filter(|p| !p.hole).map(|p| Circle::new((p.x_mm, p.y_mm), 6, shade(p.z_mm).filled())))?;
    c.draw_series(
        f.iter().filter(|p| p.hole).map(|p| Cross::new((p.x_mm, p.y_mm), 7, ShapeStyle::from(&BLACK).stroke_width(2))),
    )?;
    // Labels beside their marks, never on another label or mark: every mark is blocked first.
    let mut placer = Placer::new(Rect::of(c.plotting_area()));
    let at: Vec<(i32, i32)> = f.iter().map(|p| c.backend_coord(&(p.x_mm, p.y_mm))).collect();
    for &(x, y) in &at {
        placer.block(Rect { x0: x - 7, y0: y - 7, x1: x + 8, y1: y + 8 });
    }
    for (p, &point) in f.iter().zip(&at) {
        let label = if p.hole { format!("{} hole", p.leg) } else { format!("{} {:+.0}", p.leg, p.z_mm) };
        if let Some(pos) = placer.place(&label, LABEL, layout::around(point, &label, LABEL)) {
            layout::draw_label(root, &label, LABEL, pos, point, 9)?;
        }
    }
    let mut entries = vec![
        (format!("foothold, {z0:+.0} mm"), Mark::Dot(shade(z0))),
        (format!("foothold, {z1:+.0} mm"), Mark::Dot(shade(z1))),
        ("hole (no contact)".to_owned(), Mark::Cross(BLACK)),
        ("label: leg and height above".to_owned(), Mark::Note),
        ("the base plane (mm), or hole".to_owned(), Mark::Note),
    ];
    if placer.omitted > 0 {
        entries.push((format!("{} labels left out (no room)", placer.omitted), Mark::Note));
    }
    layout::legend(&side, Some("legend"), &entries)?;
    Ok(())
}

const PLOTS: [&str; 5] = ["lsm.svg", "gait.svg", "feet.svg", "stroke_speed.svg", "terrain.svg"];

fn render(which: &str, d: &Data) -> anyhow::Result<String> {
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, (W, H)).into_drawing_area();
        let r = match which {
            "lsm.svg" => lsm(&root, d),
            "gait.svg" => gait(&root, d),
            "feet.svg" => feet(&root, d),
            "stroke_speed.svg" => stroke_speed(&root, d),
            _ => terrain(&root, d),
        };
        r.map_err(|e| anyhow::anyhow!("{e}"))?;
        root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    Ok(out)
}

fn data(rec: &Recording) -> anyhow::Result<Data> {
    let h =
        rec.header.as_ref().with_context(|| format!("{}: no header: not a wavecrab recording", rec.path.display()))?;
    let scenario = if h.scenario_toml.is_empty() {
        None
    } else {
        Scenario::from_toml_str(&h.scenario_toml, "header scenario").ok()
    };
    let params = scenario.as_ref().map(|s| s.params);
    let base_height_mm = params.map_or(wavecrab_gait::GaitParams::section7().base_height_mm, |p| p.base_height_mm);
    // The first coordinator run (a restart begins another, with its own ticks).
    let runs = crate::replay::runs(rec)?;
    let Some(&run) = runs.first() else {
        anyhow::bail!("{}: no setpoints recorded", rec.path.display());
    };
    if runs.len() > 1 {
        eprintln!("{}: {} coordinator runs recorded; plotting the first", rec.path.display(), runs.len());
    }
    let setpoints = crate::replay::recorded_setpoints(rec, run)?;
    anyhow::ensure!(!setpoints.is_empty(), "{}: no setpoints recorded", rec.path.display());
    let legs = (setpoints[0].legs as usize).clamp(1, wavecrab_messages::MAX_LEGS);
    Ok(Data {
        name: h.scenario_name.clone(),
        legs,
        base_height_mm,
        setpoints,
        feedback: rec.decode("feedback")?,
        contacts: rec.decode("contacts")?,
        events: rec.decode("gait_events")?,
        scenario,
    })
}

/// On world-frame ground: the body velocity (41-point median) and height as the paper
/// plotted them (Figs 20 and 21), measured from the recorded setpoints and feedback as
/// `wavecrab run` measures them.
fn velocity(d: &Data) -> Option<String> {
    let scenario = d.scenario.as_ref().filter(|s| s.terrain.ground.is_declared())?;
    let run = d.setpoints[0].run_id;
    let mut meter = crate::measure::LiveMeter::new(&scenario.params, scenario.terrain.clone());
    let mut feedback = d.feedback.iter().filter(|f| f.run_id == run).peekable();
    for sp in &d.setpoints {
        meter.setpoints(sp);
        while let Some(f) = feedback.next_if(|f| f.tick <= sp.tick) {
            meter.feedback(f);
        }
    }
    for f in feedback {
        meter.feedback(f);
    }
    let last = d.setpoints.last()?;
    let tick_hz = match d.setpoints.as_slice() {
        [a, b, ..] if b.t_s > a.t_s => 1.0 / (b.t_s - a.t_s),
        _ => 0.0,
    };
    let events = d.events.iter().filter(|e| e.run_id == run).filter_map(|e| e.to_event()).collect();
    let end = End { t_s: last.t_s, gait_time: last.gait_time, travel_mm: last.travel_mm, tick: last.tick };
    let opts = wavecrab_sim::RunOptions::new(tick_hz, last.gait_time.ceil().max(1.0) as u32);
    let mut report = build_report(scenario, opts, events, Vec::new(), end, 0, Default::default());
    report.measured = Some(meter.finish());
    wavecrab_sim::plot::measured_svg(&report)
}

/// Writes the plots of `file` into `out` (default: beside the recording, in
/// `<stem>-plots/`); returns the files written.
pub fn command(file: &Path, out: Option<&Path>) -> anyhow::Result<Vec<PathBuf>> {
    let rec = read(file)?;
    if let Some(t) = &rec.truncated {
        eprintln!("{}: the file is truncated ({}): plotting what it holds", file.display(), t.reason);
    }
    let d = data(&rec)?;
    let dir = match out {
        Some(o) => o.to_owned(),
        None => {
            let stem = file.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            file.with_file_name(format!("{stem}-plots"))
        }
    };
    std::fs::create_dir_all(&dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    let mut written = Vec::new();
    for name in PLOTS {
        let svg = render(name, &d).with_context(|| format!("plotting {name}"))?;
        let p = dir.join(name);
        std::fs::write(&p, svg).with_context(|| format!("{}: cannot write", p.display()))?;
        written.push(p);
    }
    if let Some(svg) = velocity(&d) {
        let p = dir.join("velocity.svg");
        std::fs::write(&p, svg).with_context(|| format!("{}: cannot write", p.display()))?;
        written.push(p);
    }
    Ok(written)
}
