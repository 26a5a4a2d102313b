//! `wavecrab bench`: latency figures of this machine, each beside the baseline it is judged
//! against, measured in the same invocation.
//!
//! - compute: one gait-engine tick (in this process);
//! - loop lateness: a bare `clock_nanosleep(TIMER_ABSTIME)` loop in this process, then the
//!   real coordinator (with the servo bridge and contact monitor) at the same rate, priority
//!   and core;
//! - setpoint delivery across two processes: wavecrab's IPC layer, raw iceoryx2 with the same
//!   payload, and a Unix-domain datagram socket, each with the receiver woken by an event and
//!   busy-polling on its own core;
//! - reaction across the three processes during the stack run: a feedback sample published,
//!   its contact batch published, the setpoints computed with that batch published;
//! - heap allocations per loop iteration and resident memory of each process.

mod measure;
mod report;

pub use report::{svg, table};

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context};
use hdrhistogram::Histogram;
use serde::Serialize;
use wavecrab_rt::RtRequest;

pub use measure::peer;
use measure::{bare_loop, delivery, engine_tick, stack_run};

/// Receiver modes.
pub const MODES: [&str; 2] = ["event", "poll"];

/// Options of `wavecrab bench`.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    /// A short run (under a minute): fewer samples, same measurements.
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
    /// misses, lateness and resident memory over time.
    #[arg(long, value_name = "MINUTES")]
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

/// A target and whether this run met it.
#[derive(Debug, Clone, Serialize)]
pub struct Target {
    /// What is compared.
    pub what: String,
    /// Measured ratio or value.
    pub measured: f64,
    /// Limit.
    pub limit: f64,
    /// Met?
    pub met: bool,
}

impl Target {
    /// Met when `measured <= limit`.
    fn at_most(what: impl Into<String>, measured: f64, limit: f64) -> Self {
        Self { what: what.into(), measured, limit, met: measured <= limit }
    }

    /// Met when `measured >= limit`.
    fn at_least(what: impl Into<String>, measured: f64, limit: f64) -> Self {
        Self { what: what.into(), measured, limit, met: measured >= limit }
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
    /// Resident memory at the end, KiB.
    pub rss_end_kib: u64,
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
    /// Every measurement by name.
    pub metrics: BTreeMap<String, Stats>,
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

/// Runs every measurement.
pub fn run(args: &BenchArgs) -> anyhow::Result<Results> {
    let cores = wavecrab_rt::fingerprint().cores;
    let cpu = args.cpu.unwrap_or(cores - 1);
    if cpu >= cores {
        bail!("--cpu {cpu}: this machine has {cores} CPUs");
    }
    let send_cpu = if cores > 1 { (cpu + cores - 1) % cores } else { 0 };
    let (loop_s, delivery_n, compute_n) = if args.quick { (4.0, 1500, 20_000) } else { (30.0, 20_000, 200_000) };
    let req = RtRequest {
        fifo_priority: (args.priority > 0).then_some(args.priority),
        cpu: Some(cpu),
        lock_memory: false,
        prefault_stack_bytes: 256 * 1024,
    };
    let mut metrics = BTreeMap::new();
    eprintln!("wavecrab bench: engine tick ({compute_n} ticks)");
    metrics.insert("compute.engine_tick".to_owned(), Stats::of(&engine_tick(compute_n)));
    eprintln!("wavecrab bench: bare clock_nanosleep loop, {loop_s} s at {} Hz on CPU {cpu}", args.tick_hz);
    let (bare, rt) = bare_loop(args.tick_hz, loop_s, &req);
    metrics.insert("loop.bare".to_owned(), Stats::of(&bare));
    eprintln!("wavecrab bench: the coordinator's loop with the stack, {loop_s} s");
    let stack = stack_run(args, loop_s, cpu, None)?;
    metrics.insert("loop.coordinator".to_owned(), stack.coordinator);
    metrics.insert("reaction.feedback_to_setpoints".to_owned(), Stats::of(&stack.reaction));
    metrics.insert("reaction.feedback_to_contacts".to_owned(), Stats::of(&stack.monitor_stage));
    for t in TRANSPORTS {
        for m in MODES {
            eprintln!("wavecrab bench: delivery {t}, {m} ({delivery_n} messages)");
            let s = delivery(t, m, delivery_n, cpu, send_cpu, args.priority)?;
            metrics.insert(format!("delivery.{t}.{m}"), s);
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
        let stats = |ns: &[u64]| {
            let mut h = histogram();
            for &v in ns {
                h.record(v.max(1)).expect("within bounds");
            }
            Stats::of(&h)
        };
        metrics.insert(format!("wire.{name}"), stats(&c.wire_ns));
        if is_bus {
            metrics.insert(format!("bus_cycle.{name}"), stats(&c.cycle_ns));
        }
    }
    let m = |k: &str| metrics.get(k).cloned().unwrap_or_default();
    let mut targets = Vec::new();
    for mode in MODES {
        let (w, raw, uds) = (
            m(&format!("delivery.wavecrab.{mode}")),
            m(&format!("delivery.iceoryx2.{mode}")),
            m(&format!("delivery.uds.{mode}")),
        );
        let r50 = ratio(w.p50_us, raw.p50_us);
        let r99 = ratio(w.p99_us, raw.p99_us);
        targets.push(Target::at_most(format!("delivery ({mode}) p50, wavecrab / raw iceoryx2"), r50, 1.1));
        targets.push(Target::at_most(format!("delivery ({mode}) p99, wavecrab / raw iceoryx2"), r99, 1.1));
        let speedup = ratio(uds.p50_us, w.p50_us);
        targets.push(Target::at_least(
            format!("delivery ({mode}) p50, Unix socket / wavecrab (speed-up)"),
            speedup,
            2.0,
        ));
    }
    let lat = ratio(m("loop.coordinator").p99_us, m("loop.bare").p99_us);
    targets.push(Target::at_most("loop lateness p99, coordinator / bare loop", lat, 1.1));
    for (name, p) in &stack.processes {
        targets.push(Target::at_most(
            format!("allocations per loop iteration, {name}"),
            p.allocations_per_iteration,
            0.0,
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
        metrics,
        processes: stack.processes,
        targets,
        soak: Vec::new(),
    })
}

/// `--soak MINUTES`: the stack in real time, sampled every minute (every 5 s for short runs).
fn soak(args: &BenchArgs, minutes: f64) -> anyhow::Result<Results> {
    let cores = wavecrab_rt::fingerprint().cores;
    let cpu = args.cpu.unwrap_or(cores - 1);
    let seconds = minutes * 60.0;
    let every = Duration::from_secs_f64((seconds / 20.0).clamp(5.0, 60.0));
    eprintln!("wavecrab bench: soak, the stack in real time for {minutes} min at {} Hz on CPU {cpu}", args.tick_hz);
    let run = stack_run(args, seconds, cpu, Some(every))?;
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
        targets.push(Target::at_most(
            format!("allocations per loop iteration, {name}"),
            p.allocations_per_iteration,
            0.0,
        ));
    }
    let misses = run.soak.last().map(|s| s.deadline_misses).unwrap_or(0);
    targets.push(Target::at_most("coordinator deadline misses", misses as f64, 0.0));
    Ok(Results {
        machine: wavecrab_rt::fingerprint(),
        rt_granted: false,
        rt: "see the coordinator's health".into(),
        tick_hz: args.tick_hz,
        quick: false,
        metrics,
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
            bail!("--soak must be a positive number of minutes, at most a week, got {m}")
        }
        Some(m) => soak(args, m)?,
        None => run(args)?,
    };
    let text = table(&r);
    let json_stdout = args.json.as_deref() == Some("-");
    if json_stdout {
        eprint!("{text}");
    } else {
        print!("{text}");
    }
    if let Some(dest) = &args.json {
        crate::write_json(dest, &r)?;
    }
    if let Some(p) = &args.plot {
        std::fs::write(p, svg(&r)).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}
