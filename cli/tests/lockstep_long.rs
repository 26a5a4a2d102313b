//! A whole Section 8 walk through the live stack in lockstep against `wavecrab sim`. It is
//! a test binary of its own, so that it runs alone: its stack keeps both cores busy for
//! minutes, which would starve the real-time stacks of tests running beside it.

mod common;

use common::{inst, same_measurements, same_results, scenario, sim_cycles, tmp, wavecrab};
use serde_json::Value;

#[test]
fn slope_then_stairs_down_walks_all_ten_cycles_as_the_offline_simulator_does() {
    // At cycle 8 a foot lands 0.02 mm below its tread, after its transfer's planned end: the
    // stack's contact latency window (4 ticks) once judged that landing otherwise than the
    // simulator's (1 tick), and the walks parted there (decision: late-landing).
    let name = "slope-then-stairs-down";
    let instance = inst("t-s8-long");
    let (json, rec) = (tmp(&format!("{instance}.json")), tmp(&format!("{instance}.mcap")));
    let out = wavecrab()
        .args(["run", "--instance", &instance, "--lockstep", "--cycles", "10", "--tick-hz", "1000", "--json"])
        .arg(&json)
        .arg("--record")
        .arg(&rec)
        .arg("--scenario")
        .arg(scenario(name))
        .output()
        .unwrap();
    // The recording (some 400 MB) is only written, not read.
    let _ = std::fs::remove_file(&rec);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let offline = sim_cycles(name, 10, 1000);
    assert_eq!(v["cycles"].as_array().unwrap().len(), 10, "{name}: {}", v["summary"]);
    same_results(&v, &offline, 0.05);
    same_measurements(name, &v, &offline);
    assert_eq!(v["summary"]["stop"], Value::Null, "{name}: {}", v["summary"]);
}
