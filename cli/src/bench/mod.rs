//! `wavecrab bench`: latency figures of this machine, each beside the baseline it is judged
//! against, measured in the same invocation.
//!
//! - compute: one gait-engine tick (in this process);
//! - loop lateness: a bare `clock_nanosleep(TIMER_ABSTIME)` loop, a `std::thread::sleep`
//!   loop and a spin-margin loop in this process (interleaved period by period), then the
//!   real coordinator (with the servo bridge and contact monitor) beside the bare loop at the
//!   same rate, priority and core, half a period apart;
//! - setpoint delivery across two processes: wavecrab's IPC layer, raw iceoryx2 with the same
//!   payload, and a Unix-domain datagram socket, each with the receiver woken by an event and
//!   busy-polling on its own core, in interleaved rounds;
//! - reaction across the three processes during the stack run: a feedback sample published,
//!   its contact batch published, the setpoints computed with that batch published;
//! - heap allocations per loop iteration and resident memory of each process.
//!
//! Ratios between two measurements are taken per group of interleaved rounds or periods, and
//! reported as the median over the groups with its interquartile range: a target is met
//! when the whole range is within it, missed when the whole range is outside it, and
//! undecided otherwise.

mod measure;
pub mod peer;
mod report;

pub use report::{svg, table};

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context};
use hdrhistogram::Histogram;
use serde::Serialize;
use wavecrab_rt::RtRequest;

use measure::{coordinator_interleaved, engine_tick, interleaved_loops, stack_run};
use peer::delivery_in_sets;

/// Receiver modes.
pub const MODES: [&str; 2] = ["event", "poll"];

/// The spin margin measured beside the sleeping loops, µs (the coordinator's `--spin-us`).
pub const SPIN_US: u64 = 200;

/// Options of `wavecrab bench`.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    /// A short run (about 3 minutes): fewer samples, same measurements.
    #[arg(long)]
    pub quick: bool,
    /// Write the results as JSON to PATH, or to standard output with `-`.
    #[arg(long, value_name = "PATH|-")]
    pub json: Option<String>,
    /// Write an SVG of the latency percentiles.
    #[arg(long, value_name = "PATH.svg")]
    pub plot: Option<PathBuf>,
    /// Loop rate, Hz.
    #[arg(long, default_value_t = 500.0)]
    pub tick_hz: f64,
    /// CPU for the loops and the busy-polling receivers (default: the last one).
    #[arg(long)]
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority of the loops (0: none).
    #[arg(long, default_value_t = 80)]
    pub priority: i32,
    /// Soak test instead: run the stack in real time this many minutes and report deadline
    /// misses, lateness and resident memory over time (`--soak`, the old spelling, still
    /// works).
    #[arg(long = "soak-min", alias = "soak", value_name = "MINUTES")]
    pub soak: Option<f64>,
}

/// One sample of a soak run.
#[derive(Debug, Clone, Serialize)]
pub struct SoakSample {
    /// Since the start, s.
    pub t_s: f64,
    /// Coordinator tick.
    pub tick: u64,
    /// Coordinator deadline misses so far.
    pub deadline_misses: u64,
    /// Coordinator lateness p99 so far, µs.
    pub lateness_p99_us: f64,
    /// Coordinator lateness max so far, µs.
    pub lateness_max_us: f64,
    /// Resident memory per process, KiB.
    pub rss_kib: BTreeMap<String, u64>,
}

/// Percentiles of one measurement, µs.
#[derive(Debug, Clone, Serialize, serde::Deserialize, Default)]
pub struct Stats {
    /// Samples.
    pub samples: u64,
    /// Median, µs.
    pub p50_us: f64,
    /// 99th percentile, µs.
    pub p99_us: f64,
    /// 99.9th percentile, µs.
    pub p999_us: f64,
    /// Largest, µs.
    pub max_us: f64,
    /// The distribution: `[quantile, µs]` pairs (empty where only percentiles were reported).
    pub cdf: Vec<[f64; 2]>,
}

/// Quantiles of the `cdf` of [`Stats`].
const CDF_QUANTILES: [f64; 15] =
    [0.0, 0.01, 0.05, 0.1, 0.25, 0.5, 0.75, 0.9, 0.95, 0.99, 0.995, 0.999, 0.9995, 0.9999, 1.0];

impl Stats {
    fn of(h: &Histogram<u64>) -> Self {
        if h.is_empty() {
            return Self::default();
        }
        Self {
            samples: h.len(),
            p50_us: h.value_at_quantile(0.5) as f64 / 1e3,
            p99_us: h.value_at_quantile(0.99) as f64 / 1e3,
            p999_us: h.value_at_quantile(0.999) as f64 / 1e3,
            max_us: h.max() as f64 / 1e3,
            cdf: CDF_QUANTILES.iter().map(|q| [*q, h.value_at_quantile(*q) as f64 / 1e3]).collect(),
        }
    }
}

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("valid bounds")
}

fn histogram_of(ns: &[u64]) -> Histogram<u64> {
    let mut h = histogram();
    for &v in ns {
        h.saturating_record(v.max(1));
    }
    h
}

fn merged(hs: &[Histogram<u64>]) -> Histogram<u64> {
    let mut h = histogram();
    for x in hs {
        h.add(x).expect("same bounds");
    }
    h
}

/// A ratio between two measurements over interleaved blocks: the median of the per-block
/// ratios and its interquartile range.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Spread {
    /// Median of the per-block ratios.
    pub median: f64,
    /// First quartile.
    pub q25: f64,
    /// Third quartile.
    pub q75: f64,
    /// Block pairs.
    pub blocks: usize,
}

impl Spread {
    /// The spread of `ratios` (one per block pair); `None` when there is none.
    pub fn of(ratios: &[f64]) -> Option<Self> {
        let mut v: Vec<f64> = ratios.iter().copied().filter(|r| r.is_finite()).collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        // Linear interpolation between order statistics (the "type 7" quantile).
        let q = |p: f64| {
            let h = p * (v.len() - 1) as f64;
            let (lo, hi) = (h.floor() as usize, h.ceil() as usize);
            v[lo] + (v[hi] - v[lo]) * (h - lo as f64)
        };
        Some(Self { median: q(0.5), q25: q(0.25), q75: q(0.75), blocks: v.len() })
    }
}

/// A target and whether this run met it.
#[derive(Debug, Clone, Serialize)]
pub struct Target {
    /// What is compared.
    pub what: String,
    /// Measured ratio or value (a ratio's median over the interleaved blocks).
    pub measured: f64,
    /// The interquartile range of a ratio over the interleaved blocks.
    pub interval: Option<[f64; 2]>,
    /// Limit.
    pub limit: f64,
    /// Met? (for a ratio: its whole interval within the limit)
    pub met: bool,
    /// `met`, `missed`, or `undecided` (a ratio's interval straddles the limit).
    pub verdict: &'static str,
}

impl Target {
    fn verdict(met: bool, missed: bool) -> &'static str {
        match (met, missed) {
            (true, _) => "met",
            (false, true) => "missed",
            (false, false) => "undecided",
        }
    }

    /// Met when `measured <= limit`.
    fn at_most(what: impl Into<String>, measured: f64, limit: f64) -> Self {
        let met = measured <= limit;
        Self { what: what.into(), measured, interval: None, limit, met, verdict: Self::verdict(met, !met) }
    }

    /// A ratio met when its whole interquartile range is at most `limit` (`at_least`: at
    /// least `limit`), missed when the whole range is beyond it.
    fn spread(what: impl Into<String>, s: Option<Spread>, limit: f64, at_least: bool) -> Self {
        let s = s.unwrap_or(Spread { median: f64::NAN, q25: f64::NAN, q75: f64::NAN, blocks: 0 });
        let (met, missed) = if at_least { (s.q25 >= limit, s.q75 < limit) } else { (s.q75 <= limit, s.q25 > limit) };
        Self {
            what: what.into(),
            measured: s.median,
            interval: Some([s.q25, s.q75]),
            limit,
            met,
            verdict: Self::verdict(met, missed),
        }
    }
}

/// Per-process figures of the stack run.
#[derive(Debug, Clone, Serialize)]
pub struct ProcessFigures {
    /// Loop iterations.
    pub iterations: u64,
    /// Heap allocations in the loop after warm-up.
    pub loop_allocations: u64,
    /// Allocations per iteration.
    pub allocations_per_iteration: f64,
    /// Resident memory once up, KiB.
    pub rss_start_kib: u64,
    /// Resident memory at the end, KiB (the sum of the three below).
    pub rss_end_kib: u64,
    /// Of it, the process's own pages (heap, stacks: `RssAnon`), KiB.
    pub private_end_kib: u64,
    /// Of it, the binary and its libraries (page cache, shared: `RssFile`), KiB.
    pub file_end_kib: u64,
    /// Of it, the topics' shared-memory segments (`RssShmem`): one physical copy, mapped and
    /// locked by every process that uses the topic, KiB.
    pub shmem_end_kib: u64,
    /// CPU time used over wall time while it ran (1.0: one core all the time).
    pub cpu_share: f64,
}

/// Everything `wavecrab bench` reports.
#[derive(Debug, Clone, Serialize)]
pub struct Results {
    /// The machine.
    pub machine: wavecrab_rt::Fingerprint,
    /// Whether SCHED_FIFO, pinning and mlockall were granted to the bare loop.
    pub rt_granted: bool,
    /// What the kernel said to each request.
    pub rt: String,
    /// Loop rate, Hz.
    pub tick_hz: f64,
    /// Quick mode.
    pub quick: bool,
    /// The share of the machine's CPU time its hypervisor took over the run (`steal` in
    /// `/proc/stat`; 0 on bare metal). Read it beside the latency tails.
    pub steal_share: f64,
    /// Every measurement by name.
    pub metrics: BTreeMap<String, Stats>,
    /// Ratios between measurements over interleaved blocks, by name.
    pub ratios: BTreeMap<String, Spread>,
    /// Figures measured per group that compare nothing (a cost, and what it follows): their
    /// median and interquartile range over the groups, by name. They follow the machine
    /// (its timer's lateness) from run to run, so they are read beside the ratios, not as one.
    pub per_group: BTreeMap<String, Spread>,
    /// Per process of the stack run.
    pub processes: BTreeMap<String, ProcessFigures>,
    /// The targets of the project and how this run did.
    pub targets: Vec<Target>,
    /// A soak run's samples over time (empty otherwise).
    pub soak: Vec<SoakSample>,
}

/// Backends whose setpoint-to-wire latency is measured: the fake backend (its whole cycle,
/// the baseline) and the shipped hardware descriptions with their buses emulated.
pub const WIRE_BACKENDS: [(&str, &str, Option<&str>); 4] = [
    ("fake_cycle", "fake", None),
    ("dynamixel_pty", "rimho-dynamixel.toml", Some(include_str!("../../../deploy/hardware/rimho-dynamixel.toml"))),
    ("canopen_memory", "revolute-canopen.toml", Some(include_str!("../../../deploy/hardware/revolute-canopen.toml"))),
    ("mit_memory", "revolute-mit.toml", Some(include_str!("../../../deploy/hardware/revolute-mit.toml"))),
];

/// Delivery transports measured.
pub const TRANSPORTS: [&str; 3] = ["wavecrab", "iceoryx2", "uds"];

fn ratio(a: f64, b: f64) -> f64 {
    if b > 0.0 {
        a / b
    } else {
        f64::INFINITY
    }
}

/// The ratio of two measurements' quantile `q`, group by group: its median and range.
fn quantile_ratios(num: &[Histogram<u64>], den: &[Histogram<u64>], q: f64) -> Option<Spread> {
    let r: Vec<f64> =
        num.iter().zip(den).map(|(n, d)| ratio(n.value_at_quantile(q) as f64, d.value_at_quantile(q) as f64)).collect();
    Spread::of(&r)
}

/// Runs every measurement.
pub fn run(args: &BenchArgs) -> anyhow::Result<Results> {
    let cores = wavecrab_rt::fingerprint().cores;
    let cpu = args.cpu.unwrap_or(cores - 1);
    if cpu >= cores {
        bail!("--cpu {cpu}: this machine has {cores} CPUs");
    }
    let send_cpu = if cores > 1 { (cpu + cores - 1) % cores } else { 0 };
    // Interleaved groups: (groups, messages per transport in each) for delivery, and the s
    // of each pacing in each of the in-process loops' groups (one per stack run, below).
    let (loop_s, compute_n) = if args.quick { (4.0, 20_000) } else { (30.0, 200_000) };
    // The in-process loops' groups are measured one before each stack run of the
    // coordinator, so that their ratios sample the machine over minutes, not one stretch.
    let (blocks, block_n, loop_block_s) = if args.quick { (32, 1500, 0.5) } else { (32, 2000, 1.0) };
    // The coordinator beside the bare loop: (stack runs, groups per run, s per group).
    let (coord_runs, coord_groups, coord_group_s) = if args.quick { (48, 1, 1.5) } else { (48, 2, 2.0) };
    let loop_blocks = coord_runs;
    let req = RtRequest {
        fifo_priority: (args.priority > 0).then_some(args.priority),
        cpu: Some(cpu),
        lock_memory: false,
        prefault_stack_bytes: 256 * 1024,
    };
    let steal_start = measure::steal_ticks();
    let mut metrics = BTreeMap::new();
    let mut ratios = BTreeMap::new();
    eprintln!("wavecrab bench: engine tick ({compute_n} ticks)");
    metrics.insert("compute.engine_tick".to_owned(), Stats::of(&engine_tick(compute_n)));
    eprintln!(
        "wavecrab bench: bare clock_nanosleep, std::thread::sleep and a {SPIN_US} us spin margin, interleaved period by period, {loop_blocks} groups of {loop_block_s} s each at {} Hz on CPU {cpu}, one before each stack run below",
        args.tick_hz
    );
    eprintln!(
        "wavecrab bench: the coordinator's loop with the stack beside the bare loop, half a period apart, {coord_runs} stack runs of {coord_groups} groups of {coord_group_s} s"
    );
    let mut loops: Option<measure::Loops> = None;
    let mut loop_group = |r: usize| {
        let got = interleaved_loops(args.tick_hz, r..r + 1, loop_blocks, loop_block_s, SPIN_US, &req);
        match &mut loops {
            Some(l) => l.absorb(got),
            None => loops = Some(got),
        }
    };
    let pairs = coordinator_interleaved(args, coord_runs, coord_groups, coord_group_s, cpu, &req, &mut loop_group)?;
    let loops = loops.context("no loop group")?;
    let rt = loops.rt.clone();
    metrics.insert("loop.bare".to_owned(), Stats::of(&merged(&loops.bare)));
    metrics.insert("loop.sleep".to_owned(), Stats::of(&merged(&loops.sleep)));
    metrics.insert("loop.spin".to_owned(), Stats::of(&merged(&loops.spin)));
    for (q, name) in [(0.5, "p50"), (0.99, "p99")] {
        if let Some(sp) = quantile_ratios(&loops.sleep, &loops.bare, q) {
            ratios.insert(format!("loop lateness {name}, std::thread::sleep loop / bare loop"), sp);
        }
    }
    // The spin margin's lateness is a few hundred nanoseconds, so its ratio to the bare
    // loop's tens of microseconds is the clock's granularity; it is judged in microseconds,
    // per group, against the 60 us target.
    let spin_p99_us: Vec<f64> = loops.spin.iter().map(|h| h.value_at_quantile(0.99) as f64 / 1e3).collect();
    // What the spinning costs is what the timer's wake-up leaves of the margin: the bare
    // loop's lateness of the same groups is printed beside it.
    let mut per_group = BTreeMap::new();
    if let Some(sp) = Spread::of(&loops.spin_share) {
        per_group.insert("CPU share spun by the spin-margin loop".to_owned(), sp);
    }
    let bare_p50_us: Vec<f64> = loops.bare.iter().map(|h| h.value_at_quantile(0.5) as f64 / 1e3).collect();
    if let Some(sp) = Spread::of(&bare_p50_us) {
        per_group.insert("bare loop lateness p50 beside it, us".to_owned(), sp);
    }
    metrics.insert("loop.bare_beside_coordinator".to_owned(), Stats::of(&merged(&pairs.bare)));
    for (q, name) in [(0.5, "p50"), (0.99, "p99")] {
        if let Some(sp) = quantile_ratios(&pairs.coordinator, &pairs.bare, q) {
            ratios.insert(format!("loop lateness {name}, coordinator / bare loop"), sp);
        }
    }
    let stack = pairs.run;
    metrics.insert("loop.coordinator".to_owned(), stack.coordinator);
    metrics.insert("reaction.feedback_to_setpoints".to_owned(), Stats::of(&stack.reaction));
    metrics.insert("reaction.ipc_and_compute".to_owned(), Stats::of(&stack.reaction_work));
    metrics.insert("reaction.wait_for_tick".to_owned(), Stats::of(&stack.reaction_wait));
    metrics.insert("reaction.feedback_to_contacts".to_owned(), Stats::of(&stack.monitor_stage));
    eprintln!("wavecrab bench: the coordinator's loop with a {SPIN_US} us spin margin (--spin-us), {loop_s} s");
    let spun = stack_run(args, loop_s, cpu, None, SPIN_US, None, None)?;
    metrics.insert("loop.coordinator_spin".to_owned(), spun.coordinator.clone());
    let spin_cpu = spun.processes.get("coordinator").map_or(0.0, |p| p.cpu_share);
    let plain_cpu = stack.processes.get("coordinator").map_or(0.0, |p| p.cpu_share);
    for m in MODES {
        eprintln!(
            "wavecrab bench: delivery, {m}: {blocks} groups of {block_n} messages per transport at {} Hz, in interleaved rounds of {}, {} groups per sending process",
            peer::RATE_HZ,
            peer::ROUND_N,
            peer::SET_GROUPS
        );
        let plan = peer::Delivery {
            mode: (*m).to_owned(),
            groups: blocks,
            group_n: block_n,
            peer_cpu: cpu,
            send_cpu,
            priority: args.priority,
        };
        let got = delivery_in_sets(&plan)?;
        let block_stats: BTreeMap<&str, Vec<Stats>> =
            got.iter().map(|(t, bl)| (*t, bl.iter().map(|b| Stats::of(&histogram_of(b))).collect())).collect();
        for (t, bl) in &got {
            let all: Vec<u64> = bl.iter().flatten().copied().collect();
            metrics.insert(format!("delivery.{t}.{m}"), Stats::of(&histogram_of(&all)));
        }
        let per_block = |a: &str, b: &str, f: fn(&Stats) -> f64| -> Option<Spread> {
            let r: Vec<f64> = block_stats[a].iter().zip(&block_stats[b]).map(|(x, y)| ratio(f(x), f(y))).collect();
            Spread::of(&r)
        };
        if let Some(sp) = per_block("wavecrab", "iceoryx2", |s| s.p50_us) {
            ratios.insert(format!("delivery ({m}) p50, wavecrab / raw iceoryx2"), sp);
        }
        if let Some(sp) = per_block("wavecrab", "iceoryx2", |s| s.p99_us) {
            ratios.insert(format!("delivery ({m}) p99, wavecrab / raw iceoryx2"), sp);
        }
        if let Some(sp) = per_block("uds", "wavecrab", |s| s.p50_us) {
            ratios.insert(format!("delivery ({m}) p50, Unix socket / wavecrab (speed-up)"), sp);
        }
    }
    let wire_n = if args.quick { 2000 } else { 20_000 };
    for (name, file, src) in WIRE_BACKENDS {
        eprintln!("wavecrab bench: setpoint to wire, {name} ({wire_n} cycles)");
        let scenario = wavecrab_sim::Scenario::from_toml_str(crate::run::BUILT_IN, "o-type.toml")
            .map_err(|e| anyhow::anyhow!("built-in scenario: {e}"))?;
        let hw = match src {
            Some(src) => Some(
                wavecrab_servo::hardware::Hardware::from_toml_str(src, file, std::path::Path::new("."))
                    .map_err(|e| anyhow::anyhow!("{e}"))?,
            ),
            None => None,
        };
        let is_bus = hw.is_some();
        let c = wavecrab_servo_bridge::bench::backend_cycles(hw, &scenario, args.tick_hz, wire_n)
            .map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
        let stats = |ns: &[u64]| Stats::of(&histogram_of(ns));
        metrics.insert(format!("wire.{name}"), stats(&c.wire_ns));
        if is_bus {
            metrics.insert(format!("bus_cycle.{name}"), stats(&c.cycle_ns));
        }
    }
    let m = |k: &str| metrics.get(k).cloned().unwrap_or_default();
    let mut targets = Vec::new();
    for mode in MODES {
        for what in [
            format!("delivery ({mode}) p50, wavecrab / raw iceoryx2"),
            format!("delivery ({mode}) p99, wavecrab / raw iceoryx2"),
        ] {
            let sp = ratios.get(&what).copied();
            targets.push(Target::spread(what, sp, 1.1, false));
        }
        let what = format!("delivery ({mode}) p50, Unix socket / wavecrab (speed-up)");
        let sp = ratios.get(&what).copied();
        targets.push(Target::spread(what, sp, 2.0, true));
    }
    targets.push(Target::spread(
        format!("loop lateness p99 with a {SPIN_US} us spin margin, interleaved with the bare loop, us"),
        Spread::of(&spin_p99_us),
        60.0,
        false,
    ));
    let what = "loop lateness p99, coordinator / bare loop";
    targets.push(Target::spread(what, ratios.get(what).copied(), 1.1, false));
    targets.push(Target::at_most(
        format!(
            "coordinator loop lateness p99 with a {SPIN_US} us spin margin, us (CPU {:.1} % vs {:.1} % without)",
            spin_cpu * 100.0,
            plain_cpu * 100.0
        ),
        m("loop.coordinator_spin").p99_us,
        60.0,
    ));
    // Contact event to corrected setpoint: its IPC and compute part within one period plus
    // the IPC's own p99 (the rest is the wait for the next tick, reported beside it).
    let period_us = 1e6 / args.tick_hz;
    let ipc_p99 = m("delivery.wavecrab.event").p99_us;
    targets.push(Target::at_most(
        format!(
            "reaction p99, IPC and compute, us (the wait for the next tick apart: p50 {:.0} us, p99 {:.0} us)",
            m("reaction.wait_for_tick").p50_us,
            m("reaction.wait_for_tick").p99_us
        ),
        m("reaction.ipc_and_compute").p99_us,
        period_us + ipc_p99,
    ));
    for (name, p) in &stack.processes {
        targets.push(allocation_target(name, p, (coord_runs * coord_groups) as f64 * coord_group_s));
        targets.push(Target::at_most(format!("RSS at the end, {name}, MiB"), p.rss_end_kib as f64 / 1024.0, 16.0));
        targets.push(Target::at_most(
            format!("RSS at the end without the topics' shared memory, {name}, MiB"),
            (p.private_end_kib + p.file_end_kib) as f64 / 1024.0,
            16.0,
        ));
    }
    let tick = m("compute.engine_tick").p50_us;
    targets.push(Target::at_most("engine tick p50, us", tick, 1.0));
    Ok(Results {
        machine: wavecrab_rt::fingerprint(),
        rt_granted: rt.all_granted(),
        rt: rt.to_string(),
        tick_hz: args.tick_hz,
        quick: args.quick,
        steal_share: measure::steal_share(steal_start, measure::steal_ticks()),
        metrics,
        ratios,
        per_group,
        processes: stack.processes,
        targets,
        soak: Vec::new(),
    })
}

/// A process's allocation target over a stack run of `run_s`: none per loop iteration for a
/// control service; per MCAP chunk (one per 100 ms flush) for the logger, which is not a
/// control loop and allocates nothing per message (the recording crate's allocation test).
fn allocation_target(name: &str, p: &ProcessFigures, run_s: f64) -> Target {
    if name == "logger" {
        Target::at_most(
            "allocations per MCAP chunk (one every 100 ms), logger",
            p.loop_allocations as f64 / (run_s * 10.0).max(1.0),
            1.0,
        )
    } else {
        Target::at_most(format!("allocations per loop iteration, {name}"), p.allocations_per_iteration, 0.0)
    }
}

/// `--soak-min MINUTES`: the stack in real time, sampled every minute (every 5 s for short runs).
fn soak(args: &BenchArgs, minutes: f64) -> anyhow::Result<Results> {
    let cores = wavecrab_rt::fingerprint().cores;
    let cpu = args.cpu.unwrap_or(cores - 1);
    let steal_start = measure::steal_ticks();
    let seconds = minutes * 60.0;
    let every = Duration::from_secs_f64((seconds / 20.0).clamp(5.0, 60.0));
    eprintln!("wavecrab bench: soak, the stack in real time for {minutes} min at {} Hz on CPU {cpu}", args.tick_hz);
    let run = stack_run(args, seconds, cpu, Some(every), 0, None, None)?;
    let mut metrics = BTreeMap::new();
    metrics.insert("loop.coordinator".to_owned(), run.coordinator);
    metrics.insert("reaction.feedback_to_setpoints".to_owned(), Stats::of(&run.reaction));
    let mut targets = Vec::new();
    for (name, p) in &run.processes {
        // Flat memory: the last sample within 1 MiB of the first one taken after start-up.
        let series: Vec<u64> = run.soak.iter().filter_map(|s| s.rss_kib.get(name).copied()).collect();
        let growth = match (series.first(), series.last()) {
            (Some(a), Some(b)) => *b as f64 - *a as f64,
            _ => 0.0,
        };
        targets.push(Target::at_most(format!("RSS growth over the soak, {name}, KiB"), growth, 1024.0));
        targets.push(allocation_target(name, p, seconds));
    }
    let misses = run.soak.last().map(|s| s.deadline_misses).unwrap_or(0);
    targets.push(Target::at_most("coordinator deadline misses", misses as f64, 0.0));
    Ok(Results {
        machine: wavecrab_rt::fingerprint(),
        rt_granted: false,
        rt: "see the coordinator's health".into(),
        tick_hz: args.tick_hz,
        quick: false,
        steal_share: measure::steal_share(steal_start, measure::steal_ticks()),
        metrics,
        ratios: BTreeMap::new(),
        per_group: BTreeMap::new(),
        processes: run.processes,
        targets,
        soak: run.soak,
    })
}

/// `wavecrab bench`.
pub fn command(args: &BenchArgs) -> anyhow::Result<()> {
    if !(args.tick_hz.is_finite() && (10.0..=20_000.0).contains(&args.tick_hz)) {
        bail!("--tick-hz must be from 10 to 20000, got {}", args.tick_hz);
    }
    let r = match args.soak {
        Some(m) if !(m.is_finite() && m > 0.0 && m <= 7.0 * 24.0 * 60.0) => {
            bail!("--soak-min must be a positive number of minutes, at most a week, got {m}")
        }
        Some(m) => soak(args, m)?,
        None => run(args)?,
    };
    crate::print_human(args.json.as_deref(), &table(&r));
    if let Some(dest) = &args.json {
        crate::write_json(dest, &r)?;
    }
    if let Some(p) = &args.plot {
        std::fs::write(p, svg(&r)).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_spread_is_the_median_and_quartiles_of_the_block_ratios() {
        // Five block ratios, given out of order, one of them from a block that measured
        // nothing (infinite: left out).
        let s = Spread::of(&[1.4, 1.0, f64::INFINITY, 1.2, 0.9, 1.1]).unwrap();
        assert_eq!(s.blocks, 5);
        // Sorted 0.9 1.0 1.1 1.2 1.4: the median is the middle one, the quartiles the 2nd
        // and 4th (positions 1 and 3 of 0..4).
        assert!((s.median - 1.1).abs() < 1e-12 && (s.q25 - 1.0).abs() < 1e-12 && (s.q75 - 1.2).abs() < 1e-12, "{s:?}");
        // Between order statistics the quartile interpolates: 1 2 3 4 gives q25 = 1.75.
        let s = Spread::of(&[4.0, 3.0, 2.0, 1.0]).unwrap();
        assert!((s.q25 - 1.75).abs() < 1e-12 && (s.median - 2.5).abs() < 1e-12 && (s.q75 - 3.25).abs() < 1e-12);
        assert_eq!(Spread::of(&[f64::NAN]), None);
    }

    #[test]
    fn a_ratio_target_is_judged_on_its_whole_range() {
        let s = |lo, hi| Some(Spread { median: (lo + hi) / 2.0, q25: lo, q75: hi, blocks: 10 });
        assert_eq!(Target::spread("r", s(0.9, 1.05), 1.1, false).verdict, "met");
        assert_eq!(Target::spread("r", s(1.0, 1.2), 1.1, false).verdict, "undecided");
        assert_eq!(Target::spread("r", s(1.15, 1.3), 1.1, false).verdict, "missed");
        assert_eq!(Target::spread("r", s(2.1, 2.5), 2.0, true).verdict, "met");
        assert_eq!(Target::spread("r", s(1.5, 2.5), 2.0, true).verdict, "undecided");
        assert_eq!(Target::spread("r", s(1.5, 1.9), 2.0, true).verdict, "missed");
        // No blocks at all is never met.
        let none = Target::spread("r", None, 1.1, false);
        assert!(!none.met && none.verdict == "undecided");
    }
}
