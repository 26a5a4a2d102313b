//! Landing classification across sensor models and backends, in lockstep with the real
//! processes (`wavecrab run`): each cell walks a scenario with the simulated robot read
//! through one sensor model (scenario `[plant.sensor]` for the fake backend, the hardware
//! description's `[sensor]` for the emulated buses) and checks
//! - `flat`: no adaptation at all;
//! - `hollows`, `o-type`: the offline simulator's Section 7 controls (same kinds, legs, cycles
//!   and steps) with strokes and each cycle's minimum LSM within 0.5 mm;
//! - the contact stream never holds a no-contact followed by a touch-down of the same
//!   landing (one that began before it).
//!
//! A representative subset runs by default (every model, backend and scenario at least
//! once); the whole matrix runs with `WAVECRAB_FULL_MATRIX=1` (until then the run says how
//! many cells it left out). The terrain map of `o-type` is checked against the scenario.

mod common;

use std::path::{Path, PathBuf};

use common::{inst, repo, same_results, scenario, tmp, wavecrab};
use libtest_mimic::{Arguments, Failed, Trial};
use serde_json::Value;

/// A sensor model as the two kinds of file say it.
struct Model {
    name: &'static str,
    /// `[plant.sensor]` lines for the fake backend.
    fake: &'static str,
    /// `[sensor]` lines for a hardware description (positions are whole counts there, and
    /// the buses carry no edge timestamps).
    hw: &'static str,
    debounce: u32,
}

const MODELS: &[Model] = &[
    Model {
        name: "rigid",
        fake: "foot = \"rigid\"\nedge-timestamp = false",
        hw: "foot = \"rigid\"",
        debounce: 2,
    },
    Model {
        name: "timestamped",
        fake: "edge-timestamp = true",
        hw: "",
        debounce: 2,
    },
    Model {
        name: "compliant-0.05",
        fake: "compliance-mm = 0.05\nedge-timestamp = false",
        hw: "compliance-mm = 0.05",
        debounce: 2,
    },
    Model {
        name: "compliant-0.5",
        fake: "compliance-mm = 0.5\nedge-timestamp = false",
        hw: "compliance-mm = 0.5",
        debounce: 2,
    },
    Model {
        name: "quantized",
        fake: "position-quantum-mm = 0.0049\nedge-timestamp = false",
        hw: "",
        debounce: 2,
    },
    Model {
        name: "noise",
        fake: "compliance-mm = 0.05\nload-noise-n = 8.0\nedge-timestamp = false",
        hw: "compliance-mm = 0.05\nload-noise-n = 8.0",
        debounce: 2,
    },
    Model {
        name: "delay-1",
        fake: "feedback-delay-samples = 1\nedge-timestamp = false",
        hw: "feedback-delay-samples = 1",
        debounce: 2,
    },
    Model {
        name: "delay-3",
        fake: "feedback-delay-samples = 3\nedge-timestamp = false",
        hw: "feedback-delay-samples = 3",
        debounce: 2,
    },
    Model {
        name: "debounce-1",
        fake: "edge-timestamp = false",
        hw: "",
        debounce: 1,
    },
    Model {
        name: "debounce-3",
        fake: "edge-timestamp = false",
        hw: "",
        debounce: 3,
    },
    Model {
        name: "every-2",
        fake: "feedback-every-ticks = 2\nedge-timestamp = false",
        hw: "feedback-every-ticks = 2",
        debounce: 2,
    },
    Model {
        name: "harsh",
        fake: "compliance-mm = 0.5\nposition-quantum-mm = 0.0049\nload-noise-n = 5.0\nfeedback-delay-samples = 3\nfeedback-every-ticks = 2\nedge-timestamp = false",
        hw: "compliance-mm = 0.5\nload-noise-n = 5.0\nfeedback-delay-samples = 3\nfeedback-every-ticks = 2",
        debounce: 3,
    },
];

/// Backends: the fake robot, or a shipped hardware description with its buses emulated.
const BACKENDS: &[(&str, Option<&str>)] = &[
    ("fake", None),
    ("dynamixel", Some("rimho-dynamixel")),
    ("cia402", Some("revolute-canopen")),
    ("mit", Some("revolute-mit")),
];

const SCENARIOS: &[&str] = &["flat", "hollows", "o-type"];

/// The cells CI runs: every model, backend and scenario at least once, the harsh model on
/// every scenario, and the issue's own case (a stiff, quantized Dynamixel foot on flat ground).
const CI: &[(&str, &str, &str)] = &[
    ("harsh", "fake", "flat"),
    ("harsh", "fake", "hollows"),
    ("harsh", "fake", "o-type"),
    ("compliant-0.5", "fake", "o-type"),
    ("delay-3", "fake", "o-type"),
    ("every-2", "fake", "hollows"),
    ("debounce-1", "fake", "o-type"),
    ("quantized", "fake", "hollows"),
    ("timestamped", "fake", "o-type"),
    ("rigid", "dynamixel", "flat"),
    ("harsh", "dynamixel", "o-type"),
    ("compliant-0.05", "cia402", "o-type"),
    ("debounce-3", "cia402", "flat"),
    ("noise", "mit", "o-type"),
    ("delay-1", "mit", "hollows"),
];

const CYCLES: u32 = 2;

fn main() {
    let args = Arguments::from_args();
    let full = std::env::var_os("WAVECRAB_FULL_MATRIX").is_some();
    let mut trials = Vec::new();
    let mut index = 0;
    let mut left_out = 0;
    for m in MODELS {
        for (backend, hw) in BACKENDS {
            for sc in SCENARIOS {
                let name = format!("{sc}/{backend}/{}", m.name);
                let in_ci = CI.contains(&(m.name, *backend, *sc));
                index += 1;
                if full || in_ci {
                    trials.push(Trial::test(name.clone(), move || cell(index, m, backend, *hw, sc)));
                } else {
                    left_out += 1;
                }
            }
        }
    }
    trials.push(Trial::test("o-type terrain map matches the scenario", terrain_map));
    trials.push(Trial::test(
        "flat in real time (--time-scale 1), a rigid quantized Dynamixel foot: no adaptation",
        real_time_flat,
    ));
    if left_out > 0 {
        // Not tests of this run, and not counted as passed: said on the terminal, so that
        // nobody reads the subset as the whole matrix.
        println!(
            "landing: the representative subset of the matrix; {left_out} more cells NOT RUN (WAVECRAB_FULL_MATRIX=1 runs them)"
        );
    }
    libtest_mimic::run(&args, trials).exit();
}

/// Runs a front-door command; its standard error is the failure when it does not succeed.
fn succeed(cmd: &mut std::process::Command) -> Result<std::process::Output, String> {
    let out = cmd.output().unwrap();
    if out.status.success() {
        Ok(out)
    } else {
        Err(String::from_utf8_lossy(&out.stderr).into_owned())
    }
}

/// A copy of `src` with `table` appended holding `lines`.
fn with_table(src: &Path, table: &str, lines: &str, name: &str) -> PathBuf {
    let mut text = std::fs::read_to_string(src).unwrap();
    if !lines.is_empty() {
        text.push_str(&format!("\n[{table}]\n{lines}\n"));
    }
    let p = tmp(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// `wavecrab sim` of a scenario at the stack's tick rate for `CYCLES` cycles.
fn sim(name: &str) -> Value {
    let out = wavecrab()
        .args(["sim", "--tick-hz", "500", "--cycles", &CYCLES.to_string(), "--json", "-"])
        .arg(scenario(name))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

fn cell(index: usize, m: &Model, backend: &str, hw: Option<&str>, sc: &str) -> Result<(), Failed> {
    let tag = format!("{sc}-{backend}-{}", m.name);
    let instance = inst(&format!("land{index}"));
    let mut cmd = wavecrab();
    cmd.args(["run", "--lockstep", "--cycles", &CYCLES.to_string(), "--instance", &instance]);
    cmd.args(["--debounce", &m.debounce.to_string()]);
    match hw {
        None => {
            let s = with_table(&scenario(sc), "plant.sensor", m.fake, &format!("{tag}.toml"));
            cmd.arg("--scenario").arg(s);
        }
        Some(h) => {
            let src = repo().join(format!("deploy/hardware/{h}.toml"));
            let d = with_table(&src, "sensor", m.hw, &format!("{tag}-hw.toml"));
            cmd.arg("--scenario").arg(scenario(sc));
            cmd.arg("--hardware").arg(d).arg("--emulate");
        }
    }
    let json = tmp(&format!("{tag}.json"));
    let rec = tmp(&format!("{tag}.mcap"));
    let _ = std::fs::remove_file(&rec);
    succeed(cmd.arg("--json").arg(&json).arg("--record").arg(&rec))
        .map_err(|e| format!("{tag}: wavecrab run failed\n{e}"))?;
    let got: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let controls = got["controls"].as_array().unwrap();
    if sc == "flat" {
        if !controls.is_empty() {
            return Err(format!("{tag}: flat ground gave adaptations: {controls:?}").into());
        }
    } else {
        let want = sim(sc);
        let r = std::panic::catch_unwind(|| same_results(&got, &want, 0.5));
        if r.is_err() {
            return Err(format!("{tag}: not the offline simulator's Section 7 controls (see the panic above)").into());
        }
    }
    no_contradictory_contacts(&rec).map_err(|e| format!("{tag}: {e}"))?;
    let _ = std::fs::remove_file(&rec);
    Ok(())
}

/// Contact events of a recording in order: (tick, leg, kind, t_s).
fn contact_events(rec: &Path) -> Vec<(u64, u64, u64, f64)> {
    let r = wavecrab_recording::read(rec).unwrap();
    let mut out = Vec::new();
    for m in r.of("contacts") {
        let b: Value = serde_json::from_slice(&m.data).unwrap();
        let n = b["count"].as_u64().unwrap() as usize;
        for e in &b["events"].as_array().unwrap()[..n] {
            out.push((
                b["tick"].as_u64().unwrap(),
                e["leg"].as_u64().unwrap(),
                e["kind"].as_u64().unwrap(),
                e["t_s"].as_f64().unwrap(),
            ));
        }
    }
    out
}

/// No no-contact followed by a touch-down of the same landing: a touch-down reported after a
/// no-contact of its leg must have begun after it (a foot reaching the bottom of a hole).
fn no_contradictory_contacts(rec: &Path) -> Result<(), String> {
    let events = contact_events(rec);
    if events.is_empty() {
        return Err("the recording holds no contact events".into());
    }
    let mut last_nc: [Option<(u64, f64)>; 9] = [None; 9];
    for (tick, leg, kind, t) in events {
        let l = leg as usize;
        match kind {
            3 => last_nc[l] = Some((tick, t)),
            1 | 2 => {
                if let Some((nc_tick, nc_t)) = last_nc[l].take() {
                    if t < nc_t {
                        return Err(format!(
                            "leg {leg}: no contact at tick {nc_tick} ({nc_t:.5} s), then a touch-down at tick {tick} that began before it ({t:.5} s)"
                        ));
                    }
                }
            }
            _ => {}
        }
    }
    Ok(())
}

/// The terrain map `wavecrab plot` draws for an `o-type` walk: holes only under leg 4's
/// footholds, protrusions (footholds above the base plane) only under legs 2 and 3, the
/// bottom of the holes only under leg 4, and leg 1 on the base plane.
fn terrain_map() -> Result<(), Failed> {
    let instance = inst("l-map");
    let rec = tmp("map.mcap");
    let _ = std::fs::remove_file(&rec);
    succeed(
        wavecrab()
            .args(["run", "--lockstep", "--cycles", "2", "--instance", &instance, "--scenario"])
            .arg(scenario("o-type"))
            .arg("--record")
            .arg(&rec),
    )?;
    let dir = tmp("map-plots");
    let _ = std::fs::remove_dir_all(&dir);
    succeed(wavecrab().arg("plot").arg(&rec).arg("--out-dir").arg(&dir))?;
    // The export names the contact kinds the map is drawn from.
    let csv = succeed(wavecrab().args(["log", "export", "--topic", "contacts", "--format", "csv"]).arg(&rec))?;
    let csv = String::from_utf8_lossy(&csv.stdout);
    for kind in [",no_contact,", ",early_contact,", ",touch_down,"] {
        if !csv.contains(kind) {
            return Err(format!("`log export` of the contacts names no {kind}").into());
        }
    }
    let svg = std::fs::read_to_string(dir.join("terrain.svg")).unwrap();
    let doc = roxmltree::Document::parse(&svg).unwrap();
    let (mut holes, mut bumps, mut bottoms, mut flat) = (0, 0, 0, 0);
    for t in doc.descendants().filter(|n| n.has_tag_name("text")) {
        let text = t.text().unwrap_or("").trim();
        let mut w = text.split_whitespace();
        let (Some(leg), Some(what), None) = (w.next(), w.next(), w.next()) else {
            continue;
        };
        let Ok(leg) = leg.parse::<u32>() else { continue };
        if what == "hole" {
            if leg != 4 {
                return Err(format!("a hole under leg {leg}: `{text}`").into());
            }
            holes += 1;
            continue;
        }
        let Ok(dz) = what.parse::<f64>() else { continue };
        // Heights relative to the base plane: +20 protrusions, -30 hole bottoms.
        match dz {
            z if z > 1.0 => {
                if !(leg == 2 || leg == 3) || (z - 20.0).abs() > 1.0 {
                    return Err(format!("a protrusion under leg {leg}: `{text}`").into());
                }
                bumps += 1;
            }
            z if z < -1.0 => {
                if leg != 4 || (z + 30.0).abs() > 1.0 {
                    return Err(format!("a hole bottom under leg {leg}: `{text}`").into());
                }
                bottoms += 1;
            }
            _ => {
                if leg != 1 {
                    return Err(format!("leg {leg} on the base plane in o-type: `{text}`").into());
                }
                flat += 1;
            }
        }
    }
    if holes < 2 || bumps < 4 || bottoms < 2 || flat < 2 {
        return Err(format!(
            "the map misses footholds: {holes} holes, {bumps} protrusions, {bottoms} hole bottoms, {flat} on the base plane"
        )
        .into());
    }
    let _ = std::fs::remove_file(&rec);
    Ok(())
}

/// Three cycles of flat ground in real time at 500 Hz (about 3.6 minutes), the feet read
/// through the emulated Dynamixel bus: stiff feet, whole encoder counts (4.9 um of foot
/// travel each), no edge timestamps, wall-clock delivery between the processes.
fn real_time_flat() -> Result<(), Failed> {
    let instance = inst("land-rt");
    let json = tmp("rt-flat.json");
    let rec = tmp("rt-flat.mcap");
    let _ = std::fs::remove_file(&rec);
    succeed(
        wavecrab()
            .args(["run", "--time-scale", "1", "--cycles", "3", "--instance", &instance, "--scenario"])
            .arg(scenario("flat"))
            .arg("--hardware")
            .arg(repo().join("deploy/hardware/rimho-dynamixel.toml"))
            .arg("--emulate")
            .arg("--json")
            .arg(&json)
            .arg("--record")
            .arg(&rec),
    )?;
    let got: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    if got["mode"] != "real_time" {
        return Err(format!("not a real-time run: {}", got["mode"]).into());
    }
    let controls = got["controls"].as_array().unwrap();
    if !controls.is_empty() {
        return Err(format!("flat ground gave adaptations in real time: {controls:?}").into());
    }
    if got["cycles"].as_array().unwrap().len() != 3 {
        return Err(format!("not three cycles: {}", got["cycles"]).into());
    }
    // Every leg landed on time each cycle (the coordinator's landing figures).
    for (i, l) in got["landings"].as_array().unwrap().iter().enumerate() {
        let on_time = l["on_time"].as_u64().unwrap();
        if on_time < 3 || l["early"].as_u64().unwrap() != 0 {
            return Err(format!("leg {}: {l}", i + 1).into());
        }
    }
    no_contradictory_contacts(&rec)?;
    let _ = std::fs::remove_file(&rec);
    Ok(())
}
