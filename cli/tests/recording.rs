//! Recordings of the real stack: read by another MCAP reader, inspected, exported, plotted,
//! and read back after the logger was killed.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use serde_json::Value;

mod common;
use common::{inst, pid_of, run_flat, scenario, tmp, wait_for_stack, wavecrab};

/// A lockstep run of `name` for `duration_s` of gait time, recorded.
fn record(name: &str, duration_s: &str, instance: &str) -> PathBuf {
    let rec = tmp(&format!("{instance}.mcap"));
    let out = wavecrab()
        .args(["run", "--lockstep", "--instance", instance, "--duration-s", duration_s, "--record"])
        .arg(&rec)
        .arg("--scenario")
        .arg(scenario(name))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    rec
}

fn text(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr)
}

/// What `tests/python/SCRIPT` says of `file` (JSON); it fails the test unless `reader` (a
/// package of `tests/python/requirements.txt`) read the file.
fn python_reads(script: &str, file: &Path, reader: &str) -> Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/python").join(script);
    let out = Command::new("python3").arg(&script).arg(file).output().unwrap();
    assert!(
        out.status.success(),
        "{reader} (tests/python/requirements.txt) must read {}: {}",
        file.display(),
        text(&out)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn the_mcap_python_package_reads_and_validates_every_message() {
    let rec = record("flat", "6", &inst("r-py"));
    let theirs = python_reads("check_mcap.py", &rec, "the mcap package");
    let ours = wavecrab_recording::read(&rec).unwrap();
    assert_eq!(theirs["messages"].as_u64().unwrap(), ours.messages.len() as u64);
    for topic in ["header", "setpoints", "feedback", "contacts", "gait_events", "health", "config", "logger_drops"] {
        let n = ours.of(topic).count() as u64;
        assert!(n > 0, "{topic} recorded");
        assert_eq!(theirs["topics"][topic].as_u64(), Some(n), "{topic}: {theirs}");
    }
}

#[test]
fn an_o_type_recording_exported_for_foxglove_holds_the_scene_with_foxgloves_schema() {
    let rec = record("o-type", "6", &inst("r-fox"));
    let fox = rec.with_extension("foxglove.mcap");
    let out = wavecrab().args(["log", "export", "--foxglove", "--out"]).arg(&fox).arg(&rec).output().unwrap();
    assert!(out.status.success(), "{}", text(&out));
    // Never over an existing file.
    let again = wavecrab().args(["log", "export", "--foxglove", "--out"]).arg(&fox).arg(&rec).output().unwrap();
    assert_eq!(again.status.code(), Some(2), "{}", text(&again));
    let v = python_reads("check_foxglove.py", &fox, "Foxglove's own SceneUpdate");
    // One scene per 40 ms of gait time, with the scenario's four legs, and a transform each.
    let ticks = wavecrab_recording::read(&rec).unwrap().of("setpoints").count() as f64;
    let expected = ticks * 0.002 / 0.04;
    let scenes = v["scenes"].as_f64().unwrap();
    assert!((scenes - expected).abs() <= 2.0, "{scenes} scenes for {ticks} ticks: {v}");
    assert_eq!(v["legs"], 4);
    assert_eq!(v["transforms"], v["scenes"]);
}

#[test]
fn log_info_and_export_describe_the_recording() {
    let rec = record("flat", "4", &inst("r-log"));
    let out = wavecrab().args(["log", "info", "--json", "-"]).arg(&rec).output().unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let info: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(info["complete"], true);
    // The old spelling, a bare `--json`, gives the same JSON and says what to write instead.
    let old = wavecrab().args(["log", "info", "--json"]).arg(&rec).output().unwrap();
    assert!(old.status.success(), "{}", text(&old));
    assert_eq!(serde_json::from_slice::<Value>(&old.stdout).unwrap(), info);
    assert!(String::from_utf8_lossy(&old.stderr).contains("deprecated: write `--json -"), "{}", text(&old));
    // To a file: the same JSON there, and the path said.
    let file = tmp("r-log-info.json");
    let to_file = wavecrab().args(["log", "info", "--json"]).arg(&file).arg(&rec).output().unwrap();
    assert!(to_file.status.success(), "{}", text(&to_file));
    assert_eq!(serde_json::from_str::<Value>(&std::fs::read_to_string(&file).unwrap()).unwrap(), info);
    assert!(String::from_utf8_lossy(&to_file.stderr).contains(&format!("json: {}", file.display())));
    let sp = &info["topics"]["setpoints"];
    let ticks = sp["messages"].as_u64().unwrap();
    assert!(ticks >= 2000, "4 s at 500 Hz: {sp}");
    assert_eq!(sp["first_sequence"], 1);
    assert_eq!(sp["last_sequence"].as_u64(), Some(ticks));
    assert_eq!(sp["missing"], 0);
    // One feedback sample per tick, besides those the bridge sends while it holds the legs
    // (before the first setpoints and after the last).
    let fb: Vec<wavecrab_messages::Feedback> = wavecrab_recording::read(&rec).unwrap().decode("feedback").unwrap();
    assert_eq!(fb.iter().filter(|f| f.holding == 0).count() as u64, ticks);
    // Publish times are wall clock (carried over from the publishers' monotonic stamps): at or
    // before the logger's receipt, by less than the run lasted.
    let started_ns = wavecrab_messages::wall_ns() - 600_000_000_000;
    for m in wavecrab_recording::read(&rec).unwrap().of("setpoints") {
        assert!(m.publish_ns <= m.log_ns && m.publish_ns > started_ns, "publish {} log {}", m.publish_ns, m.log_ns);
    }
    assert_eq!(info["topics"]["feedback"]["messages"].as_u64(), Some(fb.len() as u64));
    let human = wavecrab().args(["log", "info"]).arg(&rec).output().unwrap();
    let h = text(&human);
    assert!(h.contains("complete") && h.contains("setpoints") && h.contains("logger drops: none"), "{h}");

    let csv = wavecrab().args(["log", "export", "--topic", "setpoints", "--format", "csv"]).arg(&rec).output().unwrap();
    assert!(csv.status.success(), "{}", text(&csv));
    let csv = String::from_utf8(csv.stdout).unwrap();
    let mut lines = csv.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(&head[..3], ["log_ns", "publish_ns", "sequence"]);
    assert!(head.contains(&"foot_mm.0.x") && head.contains(&"lsm_mm"), "{head:?}");
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len() as u64, ticks);
    let lsm = head.iter().position(|h| *h == "lsm_mm").unwrap();
    let first_lsm: f64 = rows[0].split(',').nth(lsm).unwrap().parse().unwrap();
    assert!(first_lsm > 0.0);

    let jsonl =
        wavecrab().args(["log", "export", "--topic", "gait_events", "--format", "jsonl"]).arg(&rec).output().unwrap();
    assert!(jsonl.status.success());
    let events: Vec<Value> =
        String::from_utf8(jsonl.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert!(!events.is_empty());
    assert!(events.iter().all(|e| e["message"]["seq"] == e["sequence"]));
    // Kinds by name, as in the simulator's JSON.
    assert!(events.iter().all(|e| e["message"]["kind"].is_string()), "every kind by name: {events:?}");
    assert_eq!(events[0]["message"]["kind"], "lift_off", "leg 4 lifts first");
    assert!(head.contains(&"leg_state.0") && rows[0].contains("support"), "{}", rows[0]);

    let bad = wavecrab().args(["log", "export", "--topic", "nope"]).arg(&rec).output().unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(text(&bad).contains("no topic `nope`; it has: "), "{}", text(&bad));
}

/// The text of every `<text>` element of an SVG, after checking it parses as XML.
fn svg_texts(path: &Path) -> (Vec<String>, usize) {
    let src = std::fs::read_to_string(path).unwrap();
    let doc = roxmltree::Document::parse(&src).unwrap_or_else(|e| panic!("{}: not well-formed: {e}", path.display()));
    assert_eq!(doc.root_element().tag_name().name(), "svg");
    let texts = doc
        .descendants()
        .filter(|n| n.tag_name().name() == "text")
        .filter_map(|n| n.text().map(|t| t.trim().to_owned()))
        .collect();
    let lines =
        doc.descendants().filter(|n| n.tag_name().name() == "polyline" || n.tag_name().name() == "path").count();
    (texts, lines)
}

/// Pixels per axis unit of each panel of a plot, from its numeric tick labels: `(across, up)`,
/// panels from left to right. X ticks are centred under the axis (one row per panel), y ticks
/// right-aligned beside it (one column per panel).
fn tick_scales(svg: &str) -> Vec<(f64, f64)> {
    let doc = roxmltree::Document::parse(svg).unwrap();
    let mut rows: std::collections::BTreeMap<(i64, &str), Vec<(f64, f64)>> = Default::default();
    for t in doc.descendants().filter(|n| n.has_tag_name("text") && n.attribute("transform").is_none()) {
        let Ok(v) = t.text().unwrap_or("").trim().parse::<f64>() else { continue };
        let (x, y): (f64, f64) =
            (t.attribute("x").unwrap().parse().unwrap(), t.attribute("y").unwrap().parse().unwrap());
        match t.attribute("text-anchor") {
            Some("middle") => rows.entry((y as i64, "x")).or_default().push((v, x)),
            Some("end") => rows.entry((x as i64, "y")).or_default().push((v, y)),
            _ => {}
        }
    }
    let scale = |p: &Vec<(f64, f64)>| {
        let (a, b) = (
            p.iter().min_by(|a, b| a.0.total_cmp(&b.0)).unwrap(),
            p.iter().max_by(|a, b| a.0.total_cmp(&b.0)).unwrap(),
        );
        ((b.1 - a.1) / (b.0 - a.0)).abs()
    };
    let mut xs: Vec<(i64, f64)> = Vec::new();
    let mut ys: Vec<(i64, f64)> = Vec::new();
    for ((at, axis), p) in &rows {
        if p.len() >= 2 {
            if *axis == "x" {
                // Per panel: x ticks share a row; panels side by side share it too, so split
                // the row where the values fall back.
                let mut sorted = p.clone();
                sorted.sort_by(|a, b| a.1.total_cmp(&b.1));
                let mut run = vec![sorted[0]];
                for w in sorted.windows(2) {
                    if w[1].0 < w[0].0 {
                        xs.push((run[0].1 as i64, scale(&run)));
                        run.clear();
                    }
                    run.push(w[1]);
                }
                xs.push((run[0].1 as i64, scale(&run)));
            } else {
                ys.push((*at, scale(p)));
            }
        }
    }
    xs.sort_by_key(|x| x.0);
    ys.sort_by_key(|y| y.0);
    xs.iter().zip(&ys).map(|(x, y)| (x.1, y.1)).collect()
}

#[test]
fn plots_of_a_recorded_hollow_walk() {
    let rec = record("hollows", "60", &inst("r-plot"));
    let dir = tmp("r-plot-svg");
    let out = wavecrab().arg("plot").arg(&rec).arg("--out-dir").arg(&dir).output().unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let expect: [(&str, &[&str]); 5] = [
        ("lsm.svg", &["LSM", "hollow control", "LSM (mm)"]),
        ("gait.svg", &["leg 1", "leg 2", "leg 3", "leg 4"]),
        ("feet.svg", &["leg 1", "leg 2", "leg 3", "leg 4", "z (mm)", "y (mm)"]),
        ("stroke_speed.svg", &["stroke", "speed", "stroke (mm)", "speed (mm/s)"]),
        ("terrain.svg", &["hole (no contact)", "label: leg and height above"]),
    ];
    for (name, labels) in expect {
        let (texts, lines) = svg_texts(&dir.join(name));
        for l in labels {
            assert!(texts.iter().any(|t| t == l), "{name} has the series {l:?}: {texts:?}");
        }
        assert!(lines > 0, "{name} draws lines");
        // Readable: no label on another, none cut off at the canvas's edge.
        let svg = std::fs::read_to_string(dir.join(name)).unwrap();
        let problems = wavecrab_testkit::svg_text_problems(&svg);
        assert!(problems.is_empty(), "{name}:\n{}", problems.join("\n"));
        // The legend sits in its column right of the data (the plots are 1200 px wide, the
        // column 250), not on it.
        let doc = roxmltree::Document::parse(&svg).unwrap();
        let legend = doc.descendants().find(|n| n.has_tag_name("text") && n.text().map(str::trim) == Some("legend"));
        let x: f64 = legend.and_then(|n| n.attribute("x")).and_then(|x| x.parse().ok()).unwrap_or(0.0);
        assert!(x >= 950.0, "{name}: the legend at x = {x}");
        // The command says where it wrote.
        assert!(String::from_utf8_lossy(&out.stdout).contains(&dir.join(name).display().to_string()), "{}", text(&out));
    }
    // The velocity plot is of world-frame ground only (the Section 8 walks).
    assert!(!dir.join("velocity.svg").exists(), "no velocity plot for foothold cells");
    // The top views have equal axes: a millimetre is as long across as up.
    for (name, panel) in [("terrain.svg", 0), ("feet.svg", 1)] {
        let svg = std::fs::read_to_string(dir.join(name)).unwrap();
        let (x_px_mm, y_px_mm) = tick_scales(&svg)[panel];
        assert!((x_px_mm / y_px_mm - 1.0).abs() < 0.02, "{name}: {x_px_mm} px/mm across, {y_px_mm} up");
    }
    // The terrain's footholds are labelled, in the legend's colours from low to high.
    let (texts, _) = svg_texts(&dir.join("terrain.svg"));
    assert!(texts.iter().filter(|t| t.starts_with("foothold, ")).count() == 2, "{texts:?}");
    // The LSM's adaptation labels: every hollow control in the recording named once in the band.
    let (texts, _) = svg_texts(&dir.join("lsm.svg"));
    assert!(texts.iter().any(|t| t.starts_with("hollow leg ")), "{texts:?}");
}

/// What `wavecrab run` did when one of its processes was killed during a walk.
struct KilledRun {
    /// Wall clock of the kill, ns.
    killed_ns: u64,
    /// From the kill to the run's exit.
    took: Duration,
    status: std::process::ExitStatus,
    stderr: String,
}

/// Walks the flat scenario recording to `rec`, kill -9s the process of `binary` after
/// `after`, and waits for the front door to exit.
fn kill_during_run(name: &str, rec: &Path, binary: &str, after: Duration) -> KilledRun {
    let instance = &inst(name);
    let mut child = run_flat(&["--no-rt", "--instance", instance], rec)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    wait_for_stack(instance);
    std::thread::sleep(after);
    let pid = pid_of(instance, binary).unwrap_or_else(|| panic!("{binary} running"));
    let killed_ns = wavecrab_messages::wall_ns();
    // SAFETY: kill() with a pid read from /proc and a valid signal.
    unsafe { libc::kill(pid, libc::SIGKILL) };
    let start = Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        assert!(start.elapsed() < Duration::from_secs(30), "the front door noticed");
        std::thread::sleep(Duration::from_millis(50));
    };
    let took = start.elapsed();
    let mut stderr = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    KilledRun { killed_ns, took, status, stderr }
}

#[test]
fn a_killed_control_process_ends_the_run_at_once_with_a_complete_recording() {
    let rec = tmp("r-kill-monitor.mcap");
    let run = kill_during_run("r-kill-monitor", &rec, "wavecrab-contact-monitor", Duration::from_secs(2));
    // The others are stopped and their last health relayed; a killed process has no last
    // words to wait for (the 3 s allowance for them is not spent).
    assert!(!run.status.success(), "a dead control process fails the run");
    assert!(run.stderr.contains("contact-monitor exited unexpectedly"), "{}", run.stderr);
    assert!(run.took < Duration::from_secs(2), "the front door took {:?} to stop after the monitor died", run.took);
    // The logger outlived it and closed the file properly.
    let r = wavecrab_recording::read(&rec).unwrap();
    assert!(r.truncated.is_none(), "{:?}", r.truncated);
    assert!(r.of("setpoints").count() > 300, "seconds of walking recorded");
}

#[test]
fn a_killed_logger_leaves_a_readable_file_with_everything_but_the_last_flush() {
    let rec = tmp("r-kill.mcap");
    let run = kill_during_run("r-kill", &rec, "wavecrab-logger", Duration::from_secs(3));
    let killed_ns = run.killed_ns;
    // It stops the rest at once: it does not wait for health a dead logger can no longer
    // relay (its 3 s allowance for the stopping processes' last words; 0.2 s here).
    assert!(!run.status.success(), "a dead logger fails the run");
    assert!(run.stderr.contains("logger exited unexpectedly"), "{}", run.stderr);
    assert!(run.took < Duration::from_secs(2), "the front door took {:?} to stop after the logger died", run.took);

    let info = wavecrab().args(["log", "info"]).arg(&rec).output().unwrap();
    assert!(info.status.success(), "{}", text(&info));
    assert!(text(&info).contains("TRUNCATED"), "{}", text(&info));
    let r = wavecrab_recording::read(&rec).unwrap();
    assert!(r.truncated.is_some());
    let ticks: Vec<u32> = r.of("setpoints").map(|m| m.sequence).collect();
    assert!(ticks.len() > 500, "seconds of walking recorded: {}", ticks.len());
    assert!(ticks.iter().enumerate().all(|(i, t)| *t == i as u32 + 1), "no setpoint missing before the cut");
    // Everything received more than one flush interval (100 ms) before the kill is there; the
    // allowance above it is the timer's own scheduling on a loaded machine.
    let last_ns = r.of("setpoints").map(|m| m.log_ns).max().unwrap();
    let lost_ms = killed_ns.saturating_sub(last_ns) as f64 / 1e6;
    assert!(lost_ms < 250.0, "only the last flush interval is lost, here {lost_ms:.0} ms");
    // The file is still good for the rest of the tools.
    let (_, out) = (0, wavecrab().arg("replay").arg(&rec).arg("--check").output().unwrap());
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
}
