//! Helpers shared by the tests that start the real binaries.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

use serde_json::Value;

/// An instance name of this test process: runs never share iceoryx2 services.
pub fn inst(name: &str) -> String {
    format!("{name}-{}", std::process::id())
}

/// The front door, run in this test process's temporary folder: whatever a command writes
/// by default (recordings/, plots) never lands in the source tree.
pub fn wavecrab() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_wavecrab"));
    c.current_dir(tmp_dir());
    c
}

/// The checkout.
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Where the built binaries are (the services beside `wavecrab`).
pub fn bin_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_wavecrab")).parent().unwrap().to_owned()
}

/// A service's binary (`coordinator`, `servo-bridge`, `contact-monitor`, `logger`).
pub fn service_exe(service: &str) -> PathBuf {
    bin_dir().join(format!("wavecrab-{service}"))
}

/// `wavecrab run ARGS --record REC --scenario flat`, to be spawned.
pub fn run_flat(args: &[&str], rec: &std::path::Path) -> Command {
    let mut c = wavecrab();
    c.arg("run").args(args).arg("--record").arg(rec).arg("--scenario").arg(scenario("flat"));
    c
}

pub fn scenario(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..").join("scenarios").join(format!("{name}.toml"))
}

/// This test process's temporary folder.
pub fn tmp_dir() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("wavecrab-stack-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

pub fn tmp(name: &str) -> PathBuf {
    tmp_dir().join(name)
}

/// Waits until the four processes of `instance` run.
pub fn wait_for_stack(instance: &str) {
    let start = Instant::now();
    while pids_of(instance).len() < 4 {
        assert!(start.elapsed() < Duration::from_secs(30), "stack did not start");
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_millis(500));
}

pub fn pids_of(instance: &str) -> Vec<i32> {
    let mut pids = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<&[u8]> = cmd.split(|b| *b == 0).collect();
        let is_service = args.first().is_some_and(|a| String::from_utf8_lossy(a).contains("wavecrab-"));
        if is_service && args.windows(2).any(|w| w[0] == b"--instance" && w[1] == instance.as_bytes()) {
            pids.push(pid);
        }
    }
    pids
}

/// The pid of the `binary` process (e.g. `wavecrab-logger`) of `instance`.
pub fn pid_of(instance: &str, binary: &str) -> Option<i32> {
    pids_of(instance).into_iter().find(|pid| {
        std::fs::read(format!("/proc/{pid}/cmdline"))
            .ok()
            .and_then(|c| c.split(|b| *b == 0).next().map(|a| String::from_utf8_lossy(a).into_owned()))
            .is_some_and(|a| a.ends_with(binary))
    })
}

/// The offline simulator's JSON report of a scenario at 500 Hz.
pub fn sim(name: &str) -> Value {
    let out = wavecrab().args(["sim", "--tick-hz", "500", "--json", "-"]).arg(scenario(name)).output().unwrap();
    assert!(out.status.success());
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Two reports have the same cycles and controls (values within `tol_mm`).
pub fn same_results(a: &Value, b: &Value, tol_mm: f64) {
    let (ca, cb) = (a["cycles"].as_array().unwrap(), b["cycles"].as_array().unwrap());
    assert_eq!(ca.len(), cb.len());
    for (x, y) in ca.iter().zip(cb) {
        assert_eq!(x["min_lsm_event"], y["min_lsm_event"]);
        assert!((x["min_lsm_mm"].as_f64().unwrap() - y["min_lsm_mm"].as_f64().unwrap()).abs() < tol_mm, "{x} vs {y}");
    }
    let (ka, kb) = (a["controls"].as_array().unwrap(), b["controls"].as_array().unwrap());
    assert_eq!(ka.len(), kb.len(), "{ka:?}\nvs\n{kb:?}");
    for (x, y) in ka.iter().zip(kb) {
        assert_eq!(
            (&x["kind"], &x["leg"], &x["cycle"], &x["steps"]),
            (&y["kind"], &y["leg"], &y["cycle"], &y["steps"])
        );
        assert!((x["stroke_mm"].as_f64().unwrap() - y["stroke_mm"].as_f64().unwrap()).abs() < tol_mm, "{x} vs {y}");
    }
}

/// The coordinator's deadline misses in blocks of one run, each block with or without the
/// load under test (observers, a stalled client). A shared VM misses ticks in bursts that
/// come and go by themselves (0 to 47 misses in 6 s windows of one quiet run), so one
/// window before against one window after judges the machine, not the load: the blocks
/// alternate (A B B A …) and are compared by their ranks.
#[derive(Default)]
pub struct MissBlocks {
    /// Misses per 1000 ticks of each block without the load.
    pub without: Vec<f64>,
    /// The same with it.
    pub with: Vec<f64>,
}

impl MissBlocks {
    /// Adds a block between two health samples of the coordinator.
    pub fn add(&mut self, with: bool, from: &wavecrab_messages::Health, to: &wavecrab_messages::Health) {
        let ticks = (to.tick - from.tick).max(1) as f64;
        let rate = (to.deadline_misses - from.deadline_misses) as f64 * 1000.0 / ticks;
        if with {
            self.with.push(rate)
        } else {
            self.without.push(rate)
        }
    }

    /// The load did not raise the miss rate: the blocks with it do not rank above those
    /// without it (one-sided Mann-Whitney test, exact over every labelling of the blocks,
    /// p below 0.001 fails). A join or a stall that reached the control loop costs it
    /// periods in every block with the load, and ranks them all on top (p = 1/12870 for 8
    /// and 8 blocks); a burst of the machine lands in either kind.
    pub fn assert_no_more_misses(&self, what: &str) {
        let p = rank_p_value(&self.with, &self.without);
        eprintln!(
            "{what}: deadline misses per 1000 ticks, blocks without: {:.2?}, with: {:.2?}: p = {p:.5}",
            self.without, self.with
        );
        assert!(
            p >= 0.001,
            "{what}: the blocks with it miss more ticks than those without (p = {p:.5}): without {:.2?}, with {:.2?}",
            self.without,
            self.with
        );
    }
}

/// One-sided exact p-value that `hi` ranks above `lo`: the share of the ways to pick
/// `hi.len()` of all the values whose rank sum (midranks for ties) is at least `hi`'s.
pub fn rank_p_value(hi: &[f64], lo: &[f64]) -> f64 {
    let all: Vec<f64> = hi.iter().chain(lo).copied().collect();
    // Twice the midrank of each value, an integer.
    let rank2 = |v: f64| -> usize {
        let below = all.iter().filter(|x| **x < v).count();
        let equal = all.iter().filter(|x| **x == v).count();
        2 * below + equal + 1
    };
    let ranks: Vec<usize> = all.iter().map(|v| rank2(*v)).collect();
    let observed: usize = hi.iter().map(|v| rank2(*v)).sum();
    let k = hi.len();
    let max_sum: usize = ranks.iter().sum();
    // ways[j][s]: subsets of j values whose doubled rank sum is s.
    let mut ways = vec![vec![0f64; max_sum + 1]; k + 1];
    ways[0][0] = 1.0;
    for r in &ranks {
        for j in (1..=k).rev() {
            for s in (*r..=max_sum).rev() {
                ways[j][s] += ways[j - 1][s - r];
            }
        }
    }
    let total: f64 = ways[k].iter().sum();
    ways[k][observed..].iter().sum::<f64>() / total
}

/// `wavecrab sim` of a shipped scenario for `cycles` cycles at `tick_hz`.
pub fn sim_cycles(name: &str, cycles: u32, tick_hz: u32) -> Value {
    let out = wavecrab()
        .args(["sim", "--tick-hz", &tick_hz.to_string(), "--cycles", &cycles.to_string(), "--json", "-"])
        .arg(scenario(name))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// `wavecrab run` measures what the paper measured (leg odometry from the feedback, the
/// terrain map from the setpoints) and finds what `wavecrab sim` finds on its robot.
pub fn same_measurements(name: &str, live: &Value, offline: &Value) {
    let (m, o) = (&live["measured"], &offline["measured"]);
    let f = |v: &Value| v.as_f64().unwrap_or_else(|| panic!("{name}: not a number: {v} in {m}"));
    let v = f(&m["mean_velocity_mm_s"]);
    assert!((v - 6.0).abs() < 0.06, "{name}: measured mean body velocity {v} mm/s, commanded 6");
    // The same robot's feet, every sample of them: the same figure (it was 0.016 mm/s off while
    // `run` lost samples on the way).
    assert!((v - f(&o["mean_velocity_mm_s"])).abs() < 1e-6, "{name}: {v} against {}", o["mean_velocity_mm_s"]);
    let (mine, theirs) = (m["cycle_heights"].as_array().unwrap(), o["cycle_heights"].as_array().unwrap());
    // The same cycle ends: both step their latency window on past the end of the walk, so
    // the last cycle's four-leg stance is measured by both or by neither.
    assert_eq!(mine.len(), theirs.len(), "{name}: cycle ends measured: {mine:?} against {theirs:?}");
    for (a, b) in mine.iter().zip(theirs) {
        let h = f(&a["body_above_ground_mm"]);
        assert!((h - 350.0).abs() < 5.0, "{name}: cycle {}: body {h} mm above its supports", a["index"]);
        assert_eq!(a["index"], b["index"], "{name}: {mine:?} against {theirs:?}");
        assert!((h - f(&b["body_above_ground_mm"])).abs() < 0.1, "{name}: {a} against {b}");
    }
    // A lockstep walk waits for the front door: its measurements saw every sample.
    assert_eq!(live["measured_samples_lost"], 0, "{name}: {}", live["leg_odometry_gaps"]);
    assert_eq!(live["leg_odometry_gaps"], 0, "{name}: the odometry used every feedback sample");
    let map = &m["terrain_map"];
    assert!(f(&map["footholds"]) >= 4.0 && f(&map["rms_error_mm"]) < 1.0, "{name}: terrain map {map}");
}
