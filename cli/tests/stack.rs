//! The multi-process stack, started through `wavecrab run` with the real binaries over real
//! iceoryx2 shared memory. Each test uses its own instance, so they run in parallel; but a
//! lockstep walk runs flat out on both cores, and beside it a paced walk's logger falls
//! behind and drops samples (5836 of 212698 in one run), so the two kinds take turns.

use std::path::{Path, PathBuf};
use std::process::{Output, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

mod common;
use common::{
    inst, pids_of, run_flat, same_measurements, same_results, scenario, sim, sim_cycles, tmp, wait_for_stack, wavecrab,
};

/// Paced walks (real time, or a multiple of it) share the machine with each other; a
/// lockstep walk has it to itself.
static MACHINE: std::sync::RwLock<()> = std::sync::RwLock::new(());

/// For a paced walk: shared with other paced walks.
fn paced() -> std::sync::RwLockReadGuard<'static, ()> {
    MACHINE.read().unwrap_or_else(|e| e.into_inner())
}

/// For lockstep walks: the machine alone.
fn flat_out() -> std::sync::RwLockWriteGuard<'static, ()> {
    MACHINE.write().unwrap_or_else(|e| e.into_inner())
}

fn run(args: &[&str], instance: &str) -> (Output, Value, PathBuf) {
    let json = tmp(&format!("{instance}.json"));
    let rec = tmp(&format!("{instance}.mcap"));
    let out = wavecrab()
        .args(["run", "--instance", instance, "--json"])
        .arg(&json)
        .arg("--record")
        .arg(&rec)
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{instance}: {}\n{}",
        String::from_utf8_lossy(&out.stderr),
        String::from_utf8_lossy(&out.stdout)
    );
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    (out, v, rec)
}

/// The messages of one topic in a recording.
fn samples(rec: &Path, topic: &str) -> Vec<Value> {
    let r = wavecrab_recording::read(rec).unwrap();
    r.of(topic).map(|m| serde_json::from_slice(&m.data).unwrap()).collect()
}

/// `wavecrab replay FILE ARGS`: (exit code, stdout).
fn replay(rec: &Path, args: &[&str]) -> (Option<i32>, String) {
    let out = wavecrab().arg("replay").arg(rec).args(args).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    (out.status.code(), text + &String::from_utf8_lossy(&out.stderr))
}

/// A lockstep recording replays identically through the engine and through the fake
/// servo bridge and contact monitor.
fn replays_identically(rec: &Path) {
    let (code, out) = replay(rec, &["--check"]);
    assert_eq!(code, Some(0), "{out}");
    assert!(out.contains("identical:"), "{out}");
    let (code, out) = replay(rec, &["--against", "fake"]);
    assert_eq!(code, Some(0), "{out}");
    assert!(out.contains("contact events reproduced at the same ticks"), "{out}");
    let events: usize =
        out.split("identical: ").nth(1).and_then(|t| t.split_whitespace().next()).and_then(|n| n.parse().ok()).unwrap();
    assert_eq!(events, contact_events(rec).len(), "every recorded contact event: {out}");
    assert!(events > 0);
}

/// Every contact event in a recording's contact batches.
fn contact_events(rec: &Path) -> Vec<Value> {
    samples(rec, "contacts")
        .iter()
        .flat_map(|b| b["events"].as_array().unwrap()[..b["count"].as_u64().unwrap() as usize].to_vec())
        .collect()
}

#[test]
fn lockstep_hollows_matches_the_offline_simulator() {
    let _turn = flat_out();
    let (_, v, rec) = run(&["--lockstep", "--scenario", scenario("hollows").to_str().unwrap()], &inst("t-hollows"));
    same_results(&v, &sim("hollows"), 0.05);
    assert_eq!(v["mode"], "lockstep");
    // Lockstep has no wall-clock deadlines: no lateness is printed or reported.
    for p in v["processes"].as_array().unwrap() {
        assert!(p["lateness_p50_us"].is_null() && p["deadline_misses"].is_null(), "{p}");
    }
    // A hole: the monitor reports no-contact for leg 2, then the coordinator's hollow control.
    let nc = contact_events(&rec).into_iter().find(|e| e["kind"] == 3 && e["leg"] == 2);
    let nc = nc.expect("no-contact of leg 2 in the recording");
    let hollow = samples(&rec, "gait_events")
        .into_iter()
        .find(|e| e["kind"] == 7 && e["leg"] == 2)
        .expect("hollow control of leg 2");
    assert!(nc["t_s"].as_f64().unwrap() <= hollow["t_s"].as_f64().unwrap());
    assert!((hollow["values"][0].as_f64().unwrap() - 512.0).abs() < 0.05);
    // The logger lost nothing and closed the file.
    let r = wavecrab_recording::read(&rec).unwrap();
    assert!(r.truncated.is_none());
    assert_eq!(r.drops().unwrap().total, 0, "{:?}", r.drops());
    replays_identically(&rec);
}

#[test]
fn lockstep_o_type_matches_the_offline_simulator_and_repeats_exactly() {
    let _turn = flat_out();
    let (_, a, rec_a) = run(&["--lockstep", "--scenario", scenario("o-type").to_str().unwrap()], &inst("t-otype-a"));
    same_results(&a, &sim("o-type"), 0.05);
    // A protrusion: early contact of leg 2 reported by the monitor, then protrusion control.
    let early = contact_events(&rec_a).into_iter().find(|e| e["kind"] == 2 && e["leg"] == 2);
    assert!(early.is_some(), "early contact of leg 2");
    assert!(samples(&rec_a, "gait_events").iter().any(|e| e["kind"] == 8 && e["leg"] == 2));
    let (_, b, rec_b) = run(&["--lockstep", "--scenario", scenario("o-type").to_str().unwrap()], &inst("t-otype-b"));
    same_results(&a, &b, 1e-9);
    same_streams(&rec_a, &rec_b);
    replays_identically(&rec_a);
    an_altered_contact_event_is_found_by_replay(&rec_a);
    a_resent_tick_is_one_sample(&rec_a);
}

#[test]
fn lockstep_section8_walks_match_the_offline_simulator() {
    let _turn = flat_out();
    // World-frame ground and altitude control through the live stack: the fake bridge's robot
    // stands on the stairs and the slope, the coordinator's base plane follows its supports.
    for (name, hz) in [("stairs-up", 500), ("slope-then-stairs-down", 1000)] {
        let args = ["--lockstep", "--cycles", "2", "--tick-hz", &hz.to_string(), "--scenario"];
        let path = scenario(name);
        let mut all: Vec<&str> = args.to_vec();
        all.push(path.to_str().unwrap());
        let (_, v, rec) = run(&all, &inst(&format!("t-s8-{hz}")));
        let offline = sim_cycles(name, 2, hz);
        same_results(&v, &offline, 0.05);
        same_body_height(name, &rec, &offline);
        same_measurements(name, &v, &offline);
        if name == "stairs-up" {
            velocity_plot_of(&rec);
        }
        assert!(!v["controls"].as_array().unwrap().is_empty(), "{name}: the stairs and slope call for controls");
        assert_eq!(v["summary"]["stop"], Value::Null, "{name}: {}", v["summary"]);
    }
}

/// The setpoints carry the body's height (what the 3D scene's body frame follows): it
/// changes as the simulated robot's body does at the same ticks, and on stairs up it climbs.
fn same_body_height(name: &str, rec: &Path, offline: &Value) {
    let sp = samples(rec, "setpoints");
    let at = |t: f64| sp.iter().find(|s| (s["t_s"].as_f64().unwrap() - t).abs() < 1e-9);
    let truth = offline["measured"]["body_height"].as_array().unwrap();
    let mut compared = 0;
    let mut start: Option<(f64, f64)> = None;
    let mut climb_mm = f64::NEG_INFINITY;
    for h in truth {
        let (t, z) = (h[0].as_f64().unwrap(), h[1].as_f64().unwrap());
        let Some(s) = at(t) else { continue };
        let body = s["body_z_mm"].as_f64().unwrap();
        let (z0, b0) = *start.get_or_insert((z, body));
        assert!(
            ((body - b0) - (z - z0)).abs() < 0.1,
            "{name} at {t} s: setpoints' body height {body} mm from {b0}, the robot's body {z} mm from {z0}"
        );
        climb_mm = climb_mm.max(body - b0);
        compared += 1;
    }
    assert!(compared >= 10, "{name}: {compared} samples at the same ticks");
    if name == "stairs-up" {
        assert!(climb_mm > 5.0, "{name}: the body climbed {climb_mm} mm in two cycles");
    }
}

/// `wavecrab plot` of a Section 8 recording draws the measured velocity and height (as the
/// paper's Figs 20 and 21), readable, with the measured mean.
fn velocity_plot_of(rec: &Path) {
    let dir = tmp("s8-plots");
    let out = wavecrab().arg("plot").arg(rec).arg("--out-dir").arg(&dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let path = dir.join("velocity.svg");
    assert!(String::from_utf8_lossy(&out.stdout).contains(&path.display().to_string()));
    let svg = std::fs::read_to_string(&path).unwrap();
    for label in ["mean 6.000 mm/s", "body height", "base plane under the body"] {
        assert!(svg.contains(label), "velocity.svg has {label:?}");
    }
    let problems = wavecrab_testkit::svg_text_problems(&svg);
    assert!(problems.is_empty(), "velocity.svg:\n{}", problems.join("\n"));
}

/// Two lockstep recordings hold the same walk from the first tick to the last: the same
/// number of ticks, and identical setpoint, contact and gait-event streams (one sample per
/// tick: setpoints re-sent while nothing came back are the same sample; publication, tick-start and deadline stamps,
/// run and process ids are each run's own).
fn same_streams(rec_a: &Path, rec_b: &Path) {
    let strip = |v: Vec<Value>, topic: &str| -> Vec<Value> {
        let mut out: Vec<Value> = Vec::new();
        for s in v {
            let mut s = s.clone();
            let o = s.as_object_mut().unwrap();
            for k in ["publish_mono_ns", "tick_start_mono_ns", "tick_deadline_mono_ns", "run_id", "source_id"] {
                o.remove(k);
            }
            if topic == "setpoints" && out.last().is_some_and(|l| l["tick"] == s["tick"]) {
                assert_eq!(out.last().unwrap(), &s, "a re-sent tick is the same sample");
                continue;
            }
            out.push(s);
        }
        out
    };
    for topic in ["setpoints", "contacts", "gait_events"] {
        let a = strip(samples(rec_a, topic), topic);
        let b = strip(samples(rec_b, topic), topic);
        if let Some(k) = (0..a.len().min(b.len())).find(|&k| a[k] != b[k]) {
            panic!("two lockstep runs differ in `{topic}` at sample {k}:\n{}\n{}", a[k], b[k]);
        }
        assert_eq!(
            a.len(),
            b.len(),
            "two lockstep runs hold different numbers of `{topic}` samples (last: {} vs {})",
            a.last().map_or(Value::Null, |v| v["tick"].clone()),
            b.last().map_or(Value::Null, |v| v["tick"].clone())
        );
        assert!(!a.is_empty(), "no `{topic}` recorded");
    }
    let ticks = |r: &Path| samples(r, "setpoints").last().unwrap()["tick"].as_u64().unwrap();
    assert_eq!(ticks(rec_a), ticks(rec_b), "both runs end at the same tick");
    assert!(ticks(rec_a) > 100_000, "the whole walk: {} ticks", ticks(rec_a));
}

#[test]
fn lockstep_flat_and_hollows_repeat_exactly() {
    let _turn = flat_out();
    for name in ["flat", "hollows"] {
        let mut recs = Vec::new();
        for run_name in ["a", "b"] {
            let (_, v, rec) = run(
                &["--lockstep", "--scenario", scenario(name).to_str().unwrap()],
                &inst(&format!("t-rep-{name}-{run_name}")),
            );
            same_results(&v, &sim(name), 0.05);
            recs.push(rec);
        }
        same_streams(&recs[0], &recs[1]);
    }
}

/// Copies a recording (header, setpoints, contacts, config, gait events) to `name`; `edit`
/// writes a message itself and returns true, or leaves it to be copied as it is.
fn rewrite(
    rec: &Path,
    name: &str,
    mut edit: impl FnMut(&wavecrab_recording::Message, &mut wavecrab_recording::Writer) -> bool,
) -> PathBuf {
    let r = wavecrab_recording::read(rec).unwrap();
    let out = tmp(name);
    let mut w = wavecrab_recording::Writer::create(&out, r.header.clone().unwrap(), Default::default()).unwrap();
    for m in r.messages.iter().skip(1) {
        if edit(m, &mut w) {
            continue;
        }
        macro_rules! copy {
            ($t:ty) => {{
                let v: $t = m.decode().unwrap();
                w.write(&m.topic, Some(m.sequence as u64), m.log_ns, m.publish_ns, &v).unwrap();
            }};
        }
        match m.topic.as_str() {
            "contacts" => copy!(wavecrab_messages::ContactBatch),
            "setpoints" => copy!(wavecrab_messages::Setpoints),
            "config" => copy!(wavecrab_messages::CoordinatorConfig),
            "gait_events" => copy!(wavecrab_messages::GaitEvent),
            _ => {}
        }
    }
    w.finish().unwrap();
    out
}

/// The coordinator sends its first setpoints again until the bridge answers, so a
/// recording may hold a tick twice: replay takes an identical repeat as one sample, and
/// refuses a repeat that differs.
fn a_resent_tick_is_one_sample(rec: &Path) {
    use wavecrab_messages::Setpoints;
    let twice = |name: &str, change: fn(&mut Setpoints)| {
        rewrite(rec, name, |m, w| {
            if m.topic != "setpoints" || m.sequence > 2 {
                return false;
            }
            let mut sp: Setpoints = m.decode().unwrap();
            w.write("setpoints", Some(sp.tick), m.log_ns, m.publish_ns, &sp).unwrap();
            change(&mut sp);
            w.write("setpoints", Some(sp.tick), m.log_ns + 1000, m.publish_ns + 1000, &sp).unwrap();
            true
        })
    };
    let resent = twice("resent.mcap", |sp| sp.publish_mono_ns += 1000);
    let (code, out) = replay(&resent, &["--check"]);
    assert_eq!(code, Some(0), "{out}");
    assert!(out.contains("identical:"), "{out}");
    let differs = twice("resent-differs.mcap", |sp| sp.stroke_mm += 1.0);
    let (code, out) = replay(&differs, &["--check"]);
    assert_eq!(code, Some(2), "{out}");
    assert!(out.contains("tick 1 recorded twice with different contents"), "{out}");
}

/// Removes the first early contact from a recording: `replay --check` must name the first
/// tick whose setpoints were computed with it.
fn an_altered_contact_event_is_found_by_replay(rec: &Path) {
    use wavecrab_messages::{contact_kind, ContactBatch};
    let mut altered_tick = None;
    let altered = rewrite(rec, "altered.mcap", |m, w| {
        if m.topic != "contacts" || altered_tick.is_some() {
            return false;
        }
        let mut b: ContactBatch = m.decode().unwrap();
        let n = b.count as usize;
        let Some(i) = b.events[..n].iter().position(|e| e.kind == contact_kind::EARLY_CONTACT) else {
            return false;
        };
        b.events.copy_within(i + 1..n, i);
        b.count -= 1;
        altered_tick = Some(b.tick);
        w.write("contacts", Some(b.tick), m.log_ns, m.publish_ns, &b).unwrap();
        true
    });
    let altered_tick = altered_tick.expect("the o-type walk has an early contact");
    // The coordinator applied that batch first to the setpoints whose recorded inputs reach it.
    let first_use = samples(rec, "setpoints")
        .iter()
        .find(|s| s["contacts_through_tick"].as_u64().unwrap() >= altered_tick)
        .map(|s| s["tick"].as_u64().unwrap())
        .unwrap();
    let (code, out) = replay(&altered, &["--check"]);
    assert_eq!(code, Some(1), "{out}");
    assert!(
        out.contains(&format!("first difference at tick {first_use}: field ")),
        "the early contact of tick {altered_tick} was first used at tick {first_use}: {out}"
    );
}

#[test]
fn lockstep_flat_walk() {
    let _turn = flat_out();
    let (_, v, rec) = run(&["--lockstep", "--scenario", scenario("flat").to_str().unwrap()], &inst("t-flat"));
    assert!(v["controls"].as_array().unwrap().is_empty());
    assert!((v["cycles"][0]["min_lsm_mm"].as_f64().unwrap() - 12.987).abs() < 0.01);
    assert!((v["summary"]["mean_speed_mm_s"].as_f64().unwrap() - 9.0).abs() < 0.01);
    assert_eq!(v["processes"].as_array().unwrap().len(), 4);
    // Each process's count is from the health it sent on its way out: in lockstep the bridge
    // and the monitor answered every tick the coordinator sent (the last one perhaps not
    // before the stop).
    let ticks = |name: &str| {
        let p = v["processes"].as_array().unwrap().iter().find(|p| p["process"] == name).unwrap();
        p["ticks"].as_u64().unwrap()
    };
    let sent = ticks("coordinator");
    for name in ["servo-bridge", "contact-monitor"] {
        let t = ticks(name);
        assert!(t <= sent && t + 1 >= sent, "{name}: {t} ticks of the coordinator's {sent}: {}", v["processes"]);
    }
    assert!(wavecrab_messages::ipc::nodes_of(&inst("t-flat")).is_empty(), "every process left cleanly");
    replays_identically(&rec);
}

#[test]
fn real_time_o_type_walks_with_the_lockstep_controls() {
    let _turn = paced();
    let (_, rt, _) =
        run(&["--time-scale", "1", "--scenario", scenario("o-type").to_str().unwrap()], &inst("t-otype-rt"));
    assert_eq!(rt["mode"], "real_time");
    same_results(&rt, &sim("o-type"), 0.5);
    let coord = rt["processes"].as_array().unwrap().iter().find(|p| p["process"] == "coordinator").unwrap().clone();
    assert!(coord["ticks"].as_u64().unwrap() > 100_000);
    for k in ["lateness_p50_us", "lateness_p99_us", "lateness_p999_us", "lateness_max_us"] {
        assert!(coord[k].as_f64().unwrap() > 0.0, "{k} measured: {coord}");
    }
    // The others react to samples and have no deadline: nothing is reported as measured.
    for p in rt["processes"].as_array().unwrap() {
        if p["process"] != "coordinator" {
            assert!(p["lateness_p99_us"].is_null() && p["deadline_misses"].is_null(), "{p}");
        }
    }
}

/// A flat walk at 20x the wall clock for operator commands (`extra` flags besides), on
/// instance `t-NAME`: (instance, JSON report, recording, the running front door).
fn operator_walk(name: &str, extra: &[&str]) -> (String, PathBuf, PathBuf, std::process::Child) {
    let instance = inst(&format!("t-{name}"));
    let (json, rec) = (tmp(&format!("t-{name}.json")), tmp(&format!("t-{name}.mcap")));
    let json_s = json.display().to_string();
    let mut args = vec!["--no-rt", "--time-scale", "20", "--instance", &instance, "--json", &json_s];
    args.extend(extra);
    let child = run_flat(&args, &rec).stdout(Stdio::null()).spawn().unwrap();
    (instance, json, rec, child)
}

#[test]
fn an_operator_stop_ends_in_a_four_leg_stance() {
    let _turn = paced();
    let (instance, json, rec, mut child) = operator_walk("stop", &[]);
    let instance = &instance;
    // Wait for the coordinator's command service (a harmless command), let the robot walk
    // into a three-leg phase, then ask for the stop.
    let start = Instant::now();
    loop {
        let out = wavecrab().args(["ctl", "--instance", instance, "speed", "9"]).output().unwrap();
        if out.status.success() {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(30), "no coordinator: {}", String::from_utf8_lossy(&out.stderr));
        std::thread::sleep(Duration::from_millis(200));
    }
    // A second stack on the same instance is refused, naming the one running there.
    let second = wavecrab().args(["run", "--lockstep", "--instance", instance]).output().unwrap();
    let err = String::from_utf8_lossy(&second.stderr);
    assert_eq!(second.status.code(), Some(2), "{err}");
    assert!(err.contains(&format!("--instance {instance}: a stack is running there (")), "{err}");
    assert!(err.contains(&format!("wavecrab-{instance}-coordinator")), "{err}");
    std::thread::sleep(Duration::from_millis(1500));
    let out = wavecrab().args(["ctl", "--instance", instance, "stop"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("four-leg stance"));
    let rejected = wavecrab().args(["ctl", "--instance", instance, "speed", "500"]).output().unwrap();
    assert_eq!(rejected.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&rejected.stderr).contains("eq 8"));
    // A crab angle is refused with its reason, the scenario file's own: at 30 deg this
    // robot's 500 mm stroke leaves its working area; at 20 deg it fits, but the gait would
    // tip: refused with the angles it walks at.
    let outside = wavecrab().args(["ctl", "--instance", instance, "crab-angle", "30"]).output().unwrap();
    let err = String::from_utf8_lossy(&outside.stderr);
    assert_eq!(outside.status.code(), Some(1), "{err}");
    assert!(err.contains("at 30 deg the stroke 500.000 mm leaves the working area"), "{err}");
    let tips = wavecrab().args(["ctl", "--instance", instance, "crab-angle", "20"]).output().unwrap();
    let err = String::from_utf8_lossy(&tips.stderr);
    assert_eq!(tips.status.code(), Some(1), "{err}");
    assert!(err.contains("not statically stable") && err.contains("walks from -8.1 to 8.1 deg"), "{err}");
    assert!(child.wait().unwrap().success());
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["summary"]["stop"], "operator");
    // It walked first, and halted with no leg in transfer: every lift-off before the halt
    // has its touch-down before it too.
    let events = v["events"].as_array().unwrap();
    let stop = events.iter().find(|e| e["kind"] == "stop").unwrap();
    let t_stop = stop["t_s"].as_f64().unwrap();
    assert!(t_stop > 10.0, "walked before stopping: {stop}");
    // Flat ground at 20x the wall clock: contact reports arrive many ticks late, and the
    // engine's latency window still places every foot on time (no spurious hollow control).
    assert!(!events.iter().any(|e| e["kind"] == "no_contact"), "spurious no-contact on flat ground");
    for leg in 1..=4u64 {
        let before = |kind: &str| {
            events
                .iter()
                .filter(|e| e["kind"] == kind && e["leg"] == leg && e["t_s"].as_f64().unwrap() <= t_stop)
                .count()
        };
        assert_eq!(before("lift_off"), before("touch_down"), "leg {leg} in the air at the halt");
    }
    let last = samples(&rec, "setpoints").pop().unwrap();
    assert_eq!(last["mode"], 3, "halted");
    assert_eq!(last["leg_state"].as_array().unwrap()[..4], [0, 0, 0, 0], "all four legs on the ground");
}

/// `ctl crab-angle` while walking: the robot stops at a four-leg stance, moves its feet to
/// the new angle's pose one at a time, and walks on along the new direction, statically
/// stable throughout; the recording replays identically.
#[test]
fn a_crab_angle_change_while_walking_stops_repositions_and_walks_on() {
    let _turn = paced();
    let (instance, json, rec, mut child) = operator_walk("crab", &["--cycles", "2"]);
    let instance = &instance;
    let start = Instant::now();
    let reply = loop {
        let out = wavecrab().args(["ctl", "--instance", instance, "crab-angle", "5"]).output().unwrap();
        if out.status.success() {
            break String::from_utf8_lossy(&out.stdout).into_owned();
        }
        assert!(start.elapsed() < Duration::from_secs(30), "no coordinator: {}", String::from_utf8_lossy(&out.stderr));
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(reply.contains("stopping at the next four-leg stance"), "{reply}");
    assert!(child.wait().unwrap().success());

    let sps = samples(&rec, "setpoints");
    let alpha = 5f64.to_radians();
    let f = |v: &Value, k: &str| v[k].as_f64().unwrap();
    let modes: Vec<u64> = sps.iter().map(|s| s["mode"].as_u64().unwrap()).collect();
    let halt = modes.iter().rposition(|m| *m == 3).expect("halted at a stance");
    let first_reposition = halt + 1;
    assert_eq!(modes[first_reposition], 4, "repositions after the stance: {:?}", &modes[halt..halt + 3]);
    let resumed = first_reposition + modes[first_reposition..].iter().position(|m| *m == 0).expect("walks on");
    assert!(modes[first_reposition..resumed].iter().all(|m| *m == 4));
    assert!(sps[..=halt].iter().all(|s| f(s, "crab_angle_rad") == 0.0));
    assert!(sps[resumed..].iter().all(|s| (f(s, "crab_angle_rad") - alpha).abs() < 1e-12));
    // Statically stable at every tick: at least three feet down, the body's centre inside.
    let mut last_travel = 0.0;
    for s in &sps {
        let state = s["leg_state"].as_array().unwrap();
        let feet: Vec<wavecrab_gait::Vec2> = (0..4)
            .filter(|&i| state[i] == 0)
            .map(|i| wavecrab_gait::Vec2::new(f(&s["foot_mm"][i], "x"), f(&s["foot_mm"][i], "y")))
            .collect();
        let margin = wavecrab_gait::reposition::static_margin(&feet);
        assert!(margin > 0.0, "tick {}: static margin {margin} with feet {feet:?}", s["tick"]);
        assert!(f(s, "travel_mm") >= last_travel - 1e-9, "the travel goes on");
        last_travel = f(s, "travel_mm");
    }
    // The body travels along 5 deg from the resumption on, and not before the stance.
    let xy = |s: &Value| (s["body_xy_mm"][0].as_f64().unwrap(), s["body_xy_mm"][1].as_f64().unwrap());
    let ((x0, y0), (x1, y1)) = (xy(&sps[resumed]), xy(sps.last().unwrap()));
    assert!(x1 - x0 > 100.0, "walked on: {x0} -> {x1}");
    assert!(((y1 - y0).atan2(x1 - x0) - alpha).abs() < 1e-6, "direction {}", (y1 - y0).atan2(x1 - x0).to_degrees());
    assert!(xy(&sps[halt]).1.abs() < 1e-9, "straight ahead before the change");
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let events = v["events"].as_array().unwrap();
    assert!(!events.iter().any(|e| e["kind"] == "no_contact"), "every foot found the flat ground on time");
    let (code, out) = replay(&rec, &["--check"]);
    assert_eq!(code, Some(0), "{out}");
    assert!(out.contains("identical:"), "{out}");
}

/// The only test on the default instance: `run`, `top` and `ctl` agree on it without
/// `--instance`, and `run` says which it is when it starts.
#[test]
fn a_bare_run_is_on_the_instance_top_and_ctl_default_to() {
    let _turn = flat_out();
    let out = wavecrab()
        .args(["run", "--lockstep", "--cycles", "1", "--record"])
        .arg(tmp("t-default.mcap"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("wavecrab run: instance default (wavecrab top and ctl find it without --instance)"), "{err}");
    for cmd in [&["top", "--help"][..], &["ctl", "--help"][..]] {
        let help = wavecrab().args(cmd).output().unwrap();
        assert!(String::from_utf8_lossy(&help.stdout).contains("[default: default]"), "{cmd:?}");
    }
}

#[test]
fn a_malformed_scenario_exits_2_and_starts_nothing() {
    let bad = tmp("bad-run.toml");
    std::fs::write(&bad, "[gait]\nlegs = 5\n").unwrap();
    let rec = tmp("bad-run.mcap");
    let out = wavecrab()
        .args(["run", "--instance", &inst("t-bad"), "--record"])
        .arg(&rec)
        .arg("--scenario")
        .arg(&bad)
        .output()
        .unwrap();
    let at = format!("{}:2:8: gait.legs", bad.display());
    wavecrab_testkit::assert_refused(&out, &at, &inst("t-bad"));
    assert!(!rec.exists(), "the logger was not started");
}

#[test]
fn an_existing_recording_is_never_overwritten() {
    let rec = tmp("existing.mcap");
    std::fs::write(&rec, b"an earlier recording").unwrap();
    let out =
        wavecrab().args(["run", "--lockstep", "--instance", &inst("t-exists"), "--record"]).arg(&rec).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("the file exists"), "{err}");
    assert_eq!(std::fs::read(&rec).unwrap(), b"an earlier recording");
    assert!(wavecrab_messages::ipc::nodes_of(&inst("t-exists")).is_empty());
}

#[test]
fn sigterm_stops_cleanly_and_a_run_after_kill_9_starts_fine() {
    let _turn = paced();
    let instance = &inst("t-kill");
    let mut child = run_flat(&["--no-rt", "--instance", instance], &tmp("t-kill-1.mcap")).spawn().unwrap();
    wait_for_stack(instance);
    // kill -9 the front door and every process of the stack.
    // SAFETY: kill() with our child's pid and a valid signal.
    unsafe { libc::kill(child.id() as i32, libc::SIGKILL) };
    for pid in pids_of(instance) {
        // SAFETY: kill() with a pid read from /proc and a valid signal.
        unsafe { libc::kill(pid, libc::SIGKILL) };
    }
    let _ = child.wait();
    std::thread::sleep(Duration::from_millis(200));
    assert!(!wavecrab_messages::ipc::nodes_of(instance).is_empty(), "kill -9 leaves dead nodes behind");
    let dirs = wavecrab_messages::ipc::node_dirs_of(instance);
    assert!(!dirs.is_empty() && dirs.iter().all(|d| d.is_dir()), "the dead nodes' directories: {dirs:?}");
    // A second run on the same instance cleans them up and walks (in lockstep: on its turn).
    drop(_turn);
    let turn = flat_out();
    let (_, v, _) = run(&["--lockstep", "--cycles", "1", "--scenario", scenario("flat").to_str().unwrap()], instance);
    assert!(v["summary"]["completed"].as_bool().unwrap());
    // Nothing of the killed stack is left under the iceoryx2 root: a directory left per
    // process grows every later process's memory.
    let left: Vec<_> = dirs.iter().filter(|d| d.exists()).collect();
    assert!(left.is_empty(), "the killed processes' node directories are left: {left:?}");
    drop(turn);
    let _turn = paced();
    // SIGTERM to a running stack: everything exits and nothing is left.
    let child = run_flat(&["--no-rt", "--instance", instance], &tmp("t-kill-3.mcap"))
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    wait_for_stack(instance);
    let dirs = wavecrab_messages::ipc::node_dirs_of(instance);
    assert!(!dirs.is_empty() && dirs.iter().all(|d| d.is_dir()), "the running nodes' directories: {dirs:?}");
    // SAFETY: kill() with our child's pid and a valid signal.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("coordinator"), "a summary was printed");
    assert!(pids_of(instance).is_empty(), "every process exited");
    assert!(wavecrab_messages::ipc::nodes_of(instance).is_empty(), "no stale iceoryx2 nodes");
    let left: Vec<_> = dirs.iter().filter(|d| d.exists()).collect();
    assert!(left.is_empty(), "a clean stop leaves its node directories: {left:?}");
}

/// The coordinator's tick on a `wavecrab top` screen.
fn top_tick(screen: &str) -> Option<u64> {
    screen
        .lines()
        .find(|l| l.starts_with("coordinator"))
        .and_then(|l| l.split_whitespace().nth(2))
        .and_then(|t| t.parse().ok())
}

#[test]
fn top_shows_a_running_stack_in_a_terminal_and_updates() {
    let _turn = paced();
    let instance = &inst("t-top");
    let mut child = run_flat(&["--no-rt", "--instance", instance], &tmp("t-top.mcap"))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    wait_for_stack(instance);
    let session = format!("wavecrab-top-{}", std::process::id());
    let top = format!("{} top --instance {instance} --interval-ms 300", env!("CARGO_BIN_EXE_wavecrab"));
    let tmux = |args: &[&str]| {
        std::process::Command::new("tmux")
            .args(args)
            .output()
            .expect("tmux (the test runs `wavecrab top` in a tmux terminal; install it)")
    };
    let started = tmux(&["new-session", "-d", "-s", &session, "-x", "200", "-y", "40", &top]);
    assert!(started.status.success(), "{}", String::from_utf8_lossy(&started.stderr));
    let capture = || String::from_utf8_lossy(&tmux(&["capture-pane", "-p", "-t", &session]).stdout).into_owned();
    // Two screens some time apart: both show the stack, the second a later tick.
    let mut first = String::new();
    let start = Instant::now();
    while top_tick(&first).is_none_or(|t| t == 0) && start.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(300));
        first = capture();
    }
    std::thread::sleep(Duration::from_millis(1500));
    let second = capture();
    // The first landing (leg 4, 19.5 s of gait time) shows with its margin to the tolerance.
    let mut landed = second.clone();
    let start = Instant::now();
    while !landed.contains("leg 4: 1 on time") && start.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(300));
        landed = capture();
    }
    tmux(&["kill-session", "-t", &session]);
    // SAFETY: kill() with our child's pid and a valid signal.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let _ = child.wait();
    for name in ["coordinator", "servo-bridge", "contact-monitor", "logger", "running", "LSM", "legs:"] {
        assert!(first.contains(name), "top shows {name}:\n{first}");
    }
    let (a, b) = (top_tick(&first).unwrap(), top_tick(&second).unwrap_or(0));
    assert!(b > a, "the view updates (tick {a} then {b}):\n{first}\n---\n{second}");
    assert!(
        landed.contains("landings (mm of descent before the planned end; on time within")
            && landed.contains("leg 4: 1 on time, 0 early")
            && landed.contains("margin"),
        "top shows each leg's landings:\n{landed}"
    );
}
