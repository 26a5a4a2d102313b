//! The `wavecrab` binary as a user runs it.

use std::path::PathBuf;
use std::process::Command;

fn wavecrab() -> Command {
    Command::new(env!("CARGO_BIN_EXE_wavecrab"))
}

fn scenario(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..").join("scenarios").join(format!("{name}.toml"))
}

fn temp(dir: &wavecrab_testkit::TempDir, name: &str) -> PathBuf {
    dir.path().join(name)
}

#[test]
fn sim_json_to_stdout_is_the_documented_document() {
    let out = wavecrab().arg("sim").arg(scenario("o-type")).args(["--json", "-"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("stdout is only the JSON");
    assert_eq!(v["scenario"], "o-type");
    assert_eq!(v["tick_hz"], 1000.0);
    assert_eq!(v["params"]["duty_factor"], 0.77);
    assert_eq!(v["cycles"].as_array().unwrap().len(), 3);
    let c = &v["cycles"][0];
    assert!(c["min_lsm_mm"].is_f64() && c["min_lsm_event"].is_string() && c["index"] == 1);
    let controls = v["controls"].as_array().unwrap();
    let hollow = controls.iter().find(|c| c["kind"] == "hollow").unwrap();
    for key in ["leg", "t_s", "cycle", "stroke_mm", "h_e_mm", "steps"] {
        assert!(!hollow[key].is_null(), "hollow control lacks {key}");
    }
    assert!(hollow["t_m_s"].is_null());
    let prot = controls.iter().find(|c| c["kind"] == "protrusion").unwrap();
    assert!(prot["t_m_s"].is_f64() && prot["h_e_mm"].is_null() && prot["steps"].is_null());
    let kinds: Vec<&str> = v["events"].as_array().unwrap().iter().map(|e| e["kind"].as_str().unwrap()).collect();
    for k in ["lift_off", "touch_down", "no_contact", "contact", "extra_transfer_end"] {
        assert!(kinds.contains(&k), "no {k} event");
    }
    let e = &v["events"][0];
    for key in ["t_s", "cycle", "leg", "lsm_before_mm", "lsm_after_mm"] {
        assert!(!e[key].is_null(), "event lacks {key}");
    }
    assert!(v["lsm"][0].as_array().unwrap().len() == 2);
    // The human summary goes to stderr when stdout carries the JSON.
    let summary = String::from_utf8_lossy(&out.stderr);
    assert!(summary.contains("hollow control, leg 4"), "{summary}");
}

#[test]
fn sim_writes_json_and_plot_files() {
    let dir = wavecrab_testkit::scratch();
    let json = temp(&dir, "flat.json");
    let svg = temp(&dir, "flat.svg");
    let out = wavecrab()
        .args(["sim", "--cycles", "1", "--tick-hz", "500"])
        .arg(scenario("flat"))
        .arg("--json")
        .arg(&json)
        .arg("--plot")
        .arg(&svg)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("cycle 1: min LSM 12.987 mm at fs4"), "{stdout}");
    // It says where it wrote.
    assert!(stdout.contains(&format!("json: {}", json.display())), "{stdout}");
    assert!(stdout.contains(&format!("plot: {}", svg.display())), "{stdout}");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["tick_hz"], 500.0);
    assert_eq!(v["cycles"].as_array().unwrap().len(), 1);
    let doc = std::fs::read_to_string(&svg).unwrap();
    assert!(doc.starts_with("<svg") && doc.trim_end().ends_with("</svg>"), "not an SVG document");
    assert!(doc.contains("longitudinal stability margin") && doc.contains("gait diagram"));
    assert!(doc.contains(">\nfs4\n</text>"), "event points are labelled");
    assert!(doc.contains("<polyline"), "the LSM curve is drawn");
    let problems = wavecrab_testkit::svg_text_problems(&doc);
    assert!(problems.is_empty(), "labels overprint or leave the canvas:\n{}", problems.join("\n"));
    assert!(doc.contains(">\nfsN lift-off of leg N\n</text>"), "the legend explains the labels");
}

#[test]
fn a_bad_scenario_exits_2_naming_file_line_and_key_and_runs_nothing() {
    let dir = wavecrab_testkit::scratch();
    let bad = temp(&dir, "bad.toml");
    std::fs::write(&bad, "name = \"bad\"\n[gait]\nduty-factor = 0.7\nstroke-mm = -5\n").unwrap();
    let json = temp(&dir, "bad.json");
    let out = wavecrab().arg("sim").arg(&bad).arg("--json").arg(&json).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    let file = bad.display().to_string();
    assert!(err.contains(&format!("{file}:3:15: gait.duty-factor")), "{err}");
    assert!(err.contains(&format!("{file}:4:13: gait.stroke-mm")), "{err}");
    assert!(out.stdout.is_empty());
    assert!(!json.exists(), "nothing may run on an invalid file");
}

#[test]
fn every_misspelt_key_of_a_scenario_is_named_with_its_table() {
    let dir = wavecrab_testkit::scratch();
    let bad = temp(&dir, "typos.toml");
    std::fs::write(&bad, "name = \"typos\"\n[gait]\nduty-facter = 0.8\nspeed-mm-s = 9.0\n[plant]\nvz-max-mms = 50.0\n")
        .unwrap();
    let out = wavecrab().arg("sim").arg(&bad).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    let file = bad.display().to_string();
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(lines.len(), 2, "{err}");
    assert!(lines[0].starts_with(&format!("{file}:3:1: gait.duty-facter: unknown key")), "{err}");
    assert!(lines[1].starts_with(&format!("{file}:6:1: plant.vz-max-mms: unknown key")), "{err}");
}

#[test]
fn negative_and_out_of_range_numbers_get_the_range_error() {
    let dir = wavecrab_testkit::scratch();
    for (args, msg) in [
        (vec!["run", "--time-scale", "-1"], "--time-scale must be above 0 and at most 1000, got -1"),
        (vec!["run", "--duration-s", "-3"], "--duration-s must be a positive number of seconds, got -3"),
        // The old spelling still works.
        (vec!["run", "--duration", "-3"], "--duration-s must be a positive number of seconds, got -3"),
        (vec!["sim", "--tick-hz", "-5"], "--tick-hz must be from 10 to 100000, got -5"),
        // The offline simulator models the contact monitor's debounce over the monitor's range.
        (vec!["sim", "--debounce", "0"], "--debounce must be from 1 to 50 samples, got 0"),
        (vec!["run", "--debounce", "51"], "--debounce must be from 1 to 50 samples, got 51"),
        (vec!["run", "--cpu", "4096"], "--cpu 4096: this process may run on CPUs"),
    ] {
        let mut c = wavecrab();
        c.args(&args).current_dir(temp(&dir, ""));
        if args[0] == "sim" {
            c.arg(scenario("flat"));
        }
        let out = c.output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(msg), "{args:?}: {err}");
    }
}

#[test]
fn sim_plots_of_a_stair_walk_are_readable() {
    let dir = wavecrab_testkit::scratch();
    let svg = temp(&dir, "stairs.svg");
    let out = wavecrab()
        .args(["sim", "--cycles", "2", "--tick-hz", "500"])
        .arg(scenario("stairs-up"))
        .arg("--plot")
        .arg(&svg)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let velocity = temp(&dir, "stairs-velocity.svg");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains(&format!("velocity plot: {}", velocity.display())), "{stdout}");
    for p in [&svg, &velocity] {
        let doc = std::fs::read_to_string(p).unwrap();
        let problems = wavecrab_testkit::svg_text_problems(&doc);
        assert!(problems.is_empty(), "{}:\n{}", p.display(), problems.join("\n"));
    }
}

#[test]
fn the_old_spellings_still_work_and_say_what_to_write_instead() {
    let old = wavecrab().args(["sim", "--cycles", "1", "--scenario"]).arg(scenario("flat")).output().unwrap();
    let new = wavecrab().args(["sim", "--cycles", "1"]).arg(scenario("flat")).output().unwrap();
    assert!(old.status.success(), "{}", String::from_utf8_lossy(&old.stderr));
    assert_eq!(old.stdout, new.stdout, "the same run");
    assert!(String::from_utf8_lossy(&old.stderr).contains(
        "wavecrab sim: --scenario is deprecated and goes in the next release: write the file as the first argument"
    ));
    assert!(!String::from_utf8_lossy(&new.stderr).contains("deprecated"));
    let dir = wavecrab_testkit::scratch();
    for (args, note) in [
        (
            vec!["run", "--duration", "-3"],
            "wavecrab run: --duration is deprecated and goes in the next release: write --duration-s",
        ),
        (
            vec!["bench", "--soak=-1"],
            "wavecrab bench: --soak is deprecated and goes in the next release: write --soak-min",
        ),
        (
            vec!["plot", "none.mcap", "--out", "x"],
            "wavecrab plot: --out is deprecated and goes in the next release: write --out-dir",
        ),
    ] {
        // Each refused (bad value, no such file): nothing is started or written.
        let out = wavecrab().args(&args).current_dir(dir.path()).output().unwrap();
        assert_ne!(out.status.code(), Some(0), "{args:?}");
        assert!(
            String::from_utf8_lossy(&out.stderr).contains(note),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

#[test]
fn malformed_truncated_and_wrong_type_files_exit_2() {
    let dir = wavecrab_testkit::scratch();
    for (name, text, needle) in [
        ("syntax.toml", "[gait\nlegs = 4\n", ":1:"),
        ("type.toml", "[gait]\nlegs = \"four\"\n", ":2:8:"),
        ("unknown.toml", "[gait]\nduty = 0.8\n", "gait.duty: unknown key"),
        ("truncated.toml", "[[terrain.cell]]\nleg = 2\n", "height-mm"),
    ] {
        let f = temp(&dir, name);
        std::fs::write(&f, text).unwrap();
        let out = wavecrab().arg("sim").arg(&f).output().unwrap();
        assert_eq!(out.status.code(), Some(2), "{name}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(&f.display().to_string()) && err.contains(needle), "{name}: {err}");
    }
    let out = wavecrab().args(["sim", "no/such/file.toml"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no/such/file.toml: cannot read"));
}

#[test]
fn the_deep_hole_stop_is_reported() {
    let out = wavecrab().arg("sim").arg(scenario("deep-hole")).output().unwrap();
    assert!(out.status.success());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("STOPPED: deadlock"), "{stdout}");
}

#[test]
fn bench_quick_reports_every_metric_with_samples_as_json() {
    let svg = std::env::temp_dir().join(format!("wavecrab-bench-{}.svg", std::process::id()));
    let out = Command::new(env!("CARGO_BIN_EXE_wavecrab"))
        .args(["bench", "--quick", "--json", "-", "--plot"])
        .arg(&svg)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("only JSON on stdout");
    for k in ["cores", "kernel", "preemption", "cpu_model"] {
        assert!(v["machine"].get(k).is_some(), "machine.{k}: {}", v["machine"]);
    }
    assert!(v["rt"].is_string() && v["rt_granted"].is_boolean());
    let mut names = vec![
        "compute.engine_tick".to_owned(),
        "loop.bare".to_owned(),
        "loop.sleep".to_owned(),
        "loop.coordinator".to_owned(),
        "reaction.feedback_to_contacts".to_owned(),
        "reaction.feedback_to_setpoints".to_owned(),
    ];
    for t in ["wavecrab", "iceoryx2", "uds"] {
        for m in ["event", "poll"] {
            names.push(format!("delivery.{t}.{m}"));
        }
    }
    names.push("wire.fake_cycle".to_owned());
    for b in ["dynamixel_pty", "canopen_memory", "mit_memory"] {
        names.push(format!("wire.{b}"));
        names.push(format!("bus_cycle.{b}"));
    }
    let metrics = v["metrics"].as_object().unwrap();
    for n in &names {
        let m = &metrics.get(n).unwrap_or_else(|| panic!("metric {n} missing: {metrics:?}"));
        assert!(m["samples"].as_u64().unwrap() > 0, "{n} has samples: {m}");
        for p in ["p50_us", "p99_us", "p999_us", "max_us"] {
            assert!(m[p].is_number(), "{n}.{p}");
        }
        if n != "loop.coordinator" {
            // Measured here: the whole distribution (the coordinator reports percentiles).
            assert_eq!(m["cdf"].as_array().unwrap().len(), 15, "{n}: {m}");
        }
    }
    // The plot: one distribution per metric.
    let text = std::fs::read_to_string(&svg).unwrap();
    let doc = roxmltree::Document::parse(&text).expect("well-formed SVG");
    let labels: Vec<String> = doc
        .descendants()
        .filter(|n| n.tag_name().name() == "text")
        .filter_map(|n| n.text().map(|t| t.trim().to_owned()))
        .collect();
    for n in &names {
        assert!(labels.contains(n), "{n} in the plot's legend: {labels:?}");
    }
    for p in ["coordinator", "servo-bridge", "contact-monitor", "logger"] {
        let f = &v["processes"][p];
        assert!(f["iterations"].as_u64().unwrap() > 0, "{p}: {f}");
        assert!(f["rss_start_kib"].as_u64().unwrap() > 0, "{p}: {f}");
        assert!(f["loop_allocations"].is_u64());
    }
    let targets = v["targets"].as_array().unwrap();
    assert!(targets.len() >= 8);
    assert!(targets.iter().all(|t| t["met"].is_boolean() && t["what"].is_string()));
    // Ratios over interleaved blocks: a median inside its interquartile range, in the JSON,
    // the targets and the plot.
    let ratios = v["ratios"].as_object().unwrap();
    for m in ["event", "poll"] {
        for q in ["p50", "p99"] {
            let k = format!("delivery ({m}) {q}, wavecrab / raw iceoryx2");
            let r = ratios.get(&k).unwrap_or_else(|| panic!("ratio {k} missing: {ratios:?}"));
            let (lo, med, hi) = (r["q25"].as_f64().unwrap(), r["median"].as_f64().unwrap(), r["q75"].as_f64().unwrap());
            assert!(lo <= med && med <= hi && lo > 0.0, "{k}: {r}");
            assert!(r["blocks"].as_u64().unwrap() >= 5, "{k}: {r}");
            let t = targets.iter().find(|t| t["what"] == k.as_str()).unwrap_or_else(|| panic!("target {k}"));
            assert_eq!(t["interval"], serde_json::json!([lo, hi]), "{k}: the target is judged on the interval");
            let verdict = t["verdict"].as_str().unwrap();
            let expected = if hi <= 1.1 {
                "met"
            } else if lo > 1.1 {
                "missed"
            } else {
                "undecided"
            };
            assert_eq!(verdict, expected, "{k}: {t}");
            assert!(labels.iter().any(|l| l.starts_with(&format!("{k}: "))), "{k} in the plot: {labels:?}");
        }
    }
    // The in-process loops: one group before each of the 48 stack runs, so their ratios
    // sample the machine over the whole run.
    let k = "loop lateness p99, std::thread::sleep loop / bare loop";
    assert_eq!(ratios.get(k).map(|r| r["blocks"].clone()), Some(serde_json::json!(48)), "{k}: {ratios:?}");
    // The coordinator beside the bare loop: --quick's 48 stack runs of one group of 1.5 s,
    // judged on their range. At the default 500 Hz each group holds 750 of the bare loop's
    // periods (fewer only by the periods an overrun skipped).
    let k = "loop lateness p99, coordinator / bare loop";
    let r = &ratios[k];
    assert_eq!(r["blocks"], 48, "{k}: {r}");
    let bare_n = metrics["loop.bare_beside_coordinator"]["samples"].as_u64().unwrap();
    assert!((32_400..=36_000).contains(&bare_n), "the bare loop beside the coordinator: {bare_n} periods");
    let t = targets.iter().find(|t| t["what"] == k).unwrap_or_else(|| panic!("target {k}"));
    assert_eq!(t["interval"], serde_json::json!([r["q25"], r["q75"]]), "{k}: {t}");
    // Every message of every round arrived and was measured: --quick sends 32 groups of 1500
    // per transport and mode, and a round that lost one fails the run instead.
    for t in ["wavecrab", "iceoryx2", "uds"] {
        for m in ["event", "poll"] {
            assert_eq!(metrics[&format!("delivery.{t}.{m}")]["samples"], 48_000, "delivery.{t}.{m}");
        }
    }
    // The spin margin is judged in microseconds per group, with its range.
    let spin = targets
        .iter()
        .find(|t| t["what"].as_str().unwrap().contains("spin margin, interleaved with the bare loop"))
        .expect("the interleaved spin-margin target");
    let r = spin["interval"].as_array().unwrap();
    assert!(r[0].as_f64().unwrap() <= spin["measured"].as_f64().unwrap(), "{spin}");
    assert_eq!(spin["limit"], 60.0, "{spin}");
    // What the spinning costs, per group beside the bare loop's lateness: a 200 us margin of
    // a 2 ms period spins at most a tenth of the time, and less the later the timer wakes.
    // It compares nothing, so it is not among the ratios.
    let per_group = v["per_group"].as_object().unwrap();
    let share = &per_group["CPU share spun by the spin-margin loop"];
    let (lo, med, hi) =
        (share["q25"].as_f64().unwrap(), share["median"].as_f64().unwrap(), share["q75"].as_f64().unwrap());
    assert!(0.0 < lo && lo <= med && med <= hi && hi <= 0.1 + 1e-9, "{share}");
    assert_eq!(share["blocks"], per_group["bare loop lateness p50 beside it, us"]["blocks"], "{per_group:?}");
    assert!(!ratios.keys().any(|k| k.contains("CPU share")), "{ratios:?}");
    assert!(labels.iter().any(|l| l.starts_with("per group: CPU share spun")), "the cost in the plot: {labels:?}");
}

#[test]
fn a_short_soak_reports_memory_and_misses_over_time() {
    let out = Command::new(env!("CARGO_BIN_EXE_wavecrab"))
        .args(["bench", "--soak-min", "0.2", "--json", "-"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let samples = v["soak"].as_array().unwrap();
    assert!(samples.len() >= 2, "samples over time: {samples:?}");
    let ticks: Vec<u64> = samples.iter().map(|s| s["tick"].as_u64().unwrap()).collect();
    assert!(ticks.windows(2).all(|w| w[1] > w[0]), "{ticks:?}");
    for s in samples {
        for p in ["coordinator", "servo-bridge", "contact-monitor", "logger"] {
            assert!(s["rss_kib"][p].as_u64().unwrap() > 0, "{s}");
        }
        assert!(s["deadline_misses"].is_u64() && s["lateness_p99_us"].is_number());
    }
    let targets = v["targets"].as_array().unwrap();
    assert!(targets.iter().any(|t| t["what"].as_str().unwrap().starts_with("RSS growth")));
}
