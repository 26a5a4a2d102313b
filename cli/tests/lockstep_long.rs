//! A whole Section 8 walk through the live stack in lockstep against `wavecrab sim`. It is
//! a test binary of its own, so that it runs alone: its stack keeps both cores busy for
//! minutes, which would starve the real-time stacks of tests running beside it.

mod common;

use common::{inst, same_measurements, same_results, scenario, sim_cycles, tmp, wavecrab};
use serde_json::Value;

/// One stack at a time: each keeps both cores busy.
static ALONE: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Walks `name` ten cycles at `tick_hz` through the live stack in lockstep (recorded, as a
/// walk is) and checks it against the offline simulator's walk.
fn walks_as_offline(name: &str, tick_hz: u32) {
    let _alone = ALONE.lock().unwrap_or_else(|e| e.into_inner());
    let instance = inst(&format!("t-s8-long-{tick_hz}"));
    let (json, rec) = (tmp(&format!("{instance}.json")), tmp(&format!("{instance}.mcap")));
    let hz = tick_hz.to_string();
    let out = wavecrab()
        .args(["run", "--instance", &instance, "--lockstep", "--cycles", "10", "--tick-hz", &hz, "--json"])
        .arg(&json)
        .arg("--record")
        .arg(&rec)
        .arg("--scenario")
        .arg(scenario(name))
        .output()
        .unwrap();
    // The recording (some 400 MB at 1 kHz) is only written, not read.
    let _ = std::fs::remove_file(&rec);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let offline = sim_cycles(name, 10, tick_hz);
    assert_eq!(v["cycles"].as_array().unwrap().len(), 10, "{name}: {}", v["summary"]);
    same_results(&v, &offline, 0.05);
    same_measurements(name, &v, &offline);
    assert_eq!(v["summary"]["stop"], Value::Null, "{name}: {}", v["summary"]);
}

#[test]
fn slope_then_stairs_down_walks_all_ten_cycles_as_the_offline_simulator_does() {
    // At cycle 8 a foot lands 0.02 mm below its tread, after its transfer's planned end: the
    // stack's contact latency window (4 ticks) once judged that landing otherwise than the
    // simulator's narrower one, and the walks parted there (decision: late-landing).
    walks_as_offline("slope-then-stairs-down", 1000);
}

#[test]
fn stairs_up_at_500_hz_walks_all_ten_cycles_as_the_offline_simulator_does() {
    // At 500 Hz a foot still pushing for the tick before its touch-down is confirmed lifts
    // the body by 0.07 mm: the simulator models that confirmation, or by cycle 8 its body is
    // 0.03 mm further along, and a foot meets a riser's face 0.17 mm higher than the stack's.
    walks_as_offline("stairs-up", 500);
}
