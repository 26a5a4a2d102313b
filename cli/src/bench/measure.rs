//! The measurements of `wavecrab bench`: each run beside its baseline.

use std::collections::BTreeMap;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use hdrhistogram::Histogram;
use wavecrab_gait::{Engine, GaitParams};
use wavecrab_messages::ipc::Stack;
use wavecrab_messages::{process, ContactBatch, Feedback, Health, Setpoints, Topic};
use wavecrab_rt::{now_ns, FixedRate, RtRequest};

use super::*;

pub(super) fn engine_tick(samples: usize) -> Histogram<u64> {
    let params = GaitParams::section7();
    let mut engine = Engine::new(params, 500.0, 4);
    let mut h = histogram();
    for _ in 0..samples {
        let t0 = now_ns();
        let out = engine.step(&[]);
        let dt = now_ns() - t0;
        std::hint::black_box(out);
        h.saturating_record(dt.max(1));
    }
    h
}

/// CPU time a process has used (user and system), in clock ticks; 0 when unreadable.
fn cpu_ticks(pid: u32) -> u64 {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return 0;
    };
    // The fields after the command name, which is in parentheses and may hold spaces.
    let Some(rest) = stat.rsplit_once(')').map(|(_, r)| r) else {
        return 0;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    // utime and stime are fields 14 and 15 of the whole line: 12 and 13 after the name.
    let get = |i: usize| f.get(i).and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
    get(11) + get(12)
}

/// The unit of `/proc/<pid>/stat`'s times: USER_HZ, which Linux fixes at 100 for that
/// interface whatever the kernel's own tick.
fn clock_ticks_per_s() -> f64 {
    100.0
}

/// The machine's CPU time so far from the first line of `/proc/stat`: (stolen, all), in
/// USER_HZ ticks; (0, 0) when unreadable. Steal is time a hypervisor ran something else while
/// this machine's virtual CPUs had work: on a VM it makes latency tails no code here can.
pub(super) fn steal_ticks() -> (u64, u64) {
    let text = std::fs::read_to_string("/proc/stat").unwrap_or_default();
    let Some(cpu) = text.lines().find(|l| l.starts_with("cpu ")) else {
        return (0, 0);
    };
    // user nice system idle iowait irq softirq steal (guest time is counted in user already).
    let f: Vec<u64> = cpu.split_whitespace().skip(1).take(8).filter_map(|v| v.parse().ok()).collect();
    if f.len() < 8 {
        return (0, 0);
    }
    (f[7], f.iter().sum())
}

/// The share of CPU time stolen between two [`steal_ticks`] readings.
pub(super) fn steal_share(start: (u64, u64), end: (u64, u64)) -> f64 {
    let all = end.1.saturating_sub(start.1);
    if all == 0 {
        0.0
    } else {
        end.0.saturating_sub(start.0) as f64 / all as f64
    }
}

fn str_refs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

pub(super) fn rss_kib(pid: u32) -> u64 {
    memory(pid).rss_kib
}

/// A process's resident memory by kind, from `/proc/<pid>/status`, KiB.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Memory {
    /// All of it (`VmRSS`).
    pub(super) rss_kib: u64,
    /// Heap, stacks and other private pages (`RssAnon`).
    pub(super) anon_kib: u64,
    /// The binary and libraries (`RssFile`): page cache, shared with every process that maps it.
    pub(super) file_kib: u64,
    /// Shared memory (`RssShmem`): the iceoryx2 segments, one physical copy mapped by every
    /// process of the stack that uses the topic.
    pub(super) shmem_kib: u64,
}

pub(super) fn memory(pid: u32) -> Memory {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let field = |key: &str| {
        text.lines()
            .find(|l| l.starts_with(key))
            .and_then(|l| l.split_whitespace().nth(1).and_then(|v| v.parse().ok()))
            .unwrap_or(0)
    };
    Memory {
        rss_kib: field("VmRSS:"),
        anon_kib: field("RssAnon:"),
        file_kib: field("RssFile:"),
        shmem_kib: field("RssShmem:"),
    }
}

pub(super) struct StackRun {
    /// Stack runs merged into this one ([`StackRun::absorb`]).
    pub(super) runs: usize,
    pub(super) soak: Vec<SoakSample>,
    /// With a phase to publish ([`stack_run`]): every tick's deadline and wake-up lateness
    /// from the setpoints, ns.
    pub(super) ticks: Vec<(u64, u64)>,
    pub(super) coordinator: Stats,
    pub(super) reaction: Histogram<u64>,
    /// The reaction's IPC and compute: feedback to its batch published, plus the tick's work
    /// (woken to setpoints published).
    pub(super) reaction_work: Histogram<u64>,
    /// The reaction's wait: the batch published to the coordinator's next tick starting.
    pub(super) reaction_wait: Histogram<u64>,
    pub(super) monitor_stage: Histogram<u64>,
    pub(super) processes: BTreeMap<String, ProcessFigures>,
}

/// The real coordinator with the bridge and the monitor, in real time; the reaction path is
/// read from the publication stamps of the samples. With `phase`, the coordinator's first
/// tick deadline is stored there as soon as it is seen, and every tick's deadline and
/// lateness is kept ([`StackRun::ticks`]). With `tick_phase_us`, the coordinator ticks that
/// far into each period (`--tick-phase-us`).
pub(super) fn stack_run(
    args: &BenchArgs,
    seconds: f64,
    cpu: usize,
    sample_every: Option<Duration>,
    spin_us: u64,
    phase: Option<&AtomicU64>,
    tick_phase_us: Option<u64>,
) -> anyhow::Result<StackRun> {
    let instance = format!("bench-{}-{spin_us}", std::process::id());
    let scen = std::env::temp_dir().join(format!("wavecrab-{instance}.toml"));
    std::fs::write(&scen, crate::run::BUILT_IN).with_context(|| format!("writing {}", scen.display()))?;
    let scen_s = scen.display().to_string();
    let stack = Stack::open(&instance, "bench")?;
    let health_sub = stack.observer::<Health>(Topic::Health)?;
    let fb_sub = stack.observer::<Feedback>(Topic::Feedback)?;
    let cb_sub = stack.observer::<ContactBatch>(Topic::Contacts)?;
    let sp_sub = stack.observer::<Setpoints>(Topic::Setpoints)?;
    let spawn = |bin: &str, extra: &[&str]| -> anyhow::Result<Child> {
        use std::os::unix::process::CommandExt;
        let path = crate::run::binary(bin)?;
        Command::new(&path)
            .args(["--instance", &instance])
            .args(extra)
            .stdin(Stdio::null())
            .stderr(Stdio::null())
            .process_group(0)
            .spawn()
            .with_context(|| format!("starting {}", path.display()))
    };
    let mut procs = crate::run::Children { list: Vec::new() };
    // As deployed: with the logger recording every topic.
    let rec = std::env::temp_dir().join(format!("wavecrab-{instance}.mcap"));
    let rec_s = rec.display().to_string();
    procs.list.push(("logger", spawn("wavecrab-logger", &["--record", &rec_s, "--scenario", &scen_s])?));
    // As deployed (deploy/etc/wavecrab.toml): the bridge one priority above the coordinator and
    // the monitor one below, both on another core than the coordinator's, so that none of them
    // waits behind the coordinator's spin (SCHED_FIFO threads of one priority do not preempt
    // each other) and the coordinator never waits behind them.
    let other = crate::run::placement(&wavecrab_rt::allowed_cpus(), Some(cpu)).map_err(anyhow::Error::msg)?.peers;
    let other_s = other.map(|c| c.to_string());
    let peer = |offset: i32| -> Vec<String> {
        let prio = if args.priority > 0 { (args.priority + offset).clamp(1, 99) } else { 0 };
        let mut a = vec!["--priority".to_owned(), prio.to_string()];
        if let Some(c) = &other_s {
            a.extend(["--cpu".to_owned(), c.clone()]);
        }
        a
    };
    let bridge_args = [vec!["--scenario".to_owned(), scen_s.clone()], peer(1)].concat();
    let monitor_args = peer(-1);
    procs.list.push(("servo-bridge", spawn("wavecrab-servo-bridge", &str_refs(&bridge_args))?));
    procs.list.push(("contact-monitor", spawn("wavecrab-contact-monitor", &str_refs(&monitor_args))?));
    let max_ticks = (args.tick_hz * seconds) as u64;
    // Memory is read until the last half second of the run, while the whole stack is in its
    // steady state: the coordinator's exit (its own segments unmapped, then the others
    // unmapping its topics) would otherwise land in some runs' figures and not in others.
    let rss_until_tick = max_ticks.saturating_sub((args.tick_hz * 0.5) as u64);
    let mut last_tick = 0u64;
    let ticks = max_ticks.to_string();
    let hz = args.tick_hz.to_string();
    let prio = args.priority.to_string();
    let cpu_s = cpu.to_string();
    let spin_s = spin_us.to_string();
    let mut coordinator_args = vec![
        "--scenario",
        &scen_s,
        "--tick-hz",
        &hz,
        "--max-ticks",
        &ticks,
        "--priority",
        &prio,
        "--cpu",
        &cpu_s,
        "--spin-us",
        &spin_s,
    ];
    let tick_phase_s = tick_phase_us.map(|p| p.to_string());
    if let Some(p) = &tick_phase_s {
        coordinator_args.extend(["--tick-phase-us", p]);
    }
    procs.list.push(("coordinator", spawn("wavecrab-coordinator", &coordinator_args)?));
    let mut last: [Option<Health>; 5] = [None; 5];
    let mut rss_start: BTreeMap<&str, u64> = BTreeMap::new();
    let mut cpu_start: BTreeMap<&str, (Instant, u64)> = BTreeMap::new();
    let mut cpu_end: BTreeMap<&str, (Instant, u64)> = BTreeMap::new();
    // The last memory figures read before the run's last half second (see `rss_until_tick`).
    let mut rss_end: BTreeMap<&str, Memory> = BTreeMap::new();
    let mut feedback_ns: BTreeMap<u64, u64> = BTreeMap::new();
    let mut reaction = histogram();
    let mut reaction_work = histogram();
    let mut reaction_wait = histogram();
    let mut monitor_stage = histogram();
    let mut batch_ns: BTreeMap<u64, u64> = BTreeMap::new();
    let mut through = 0u64;
    let mut ticks = Vec::new();
    let mut soak = Vec::new();
    let mut last_sample = Instant::now();
    let started = Instant::now();
    let limit = Duration::from_secs_f64(seconds + 60.0);
    loop {
        std::thread::sleep(Duration::from_millis(1));
        while let Some(h) = health_sub.try_recv()? {
            if (h.process as usize) < last.len() {
                last[h.process as usize] = Some(h);
            }
        }
        while let Some(f) = fb_sub.try_recv()? {
            feedback_ns.insert(f.tick, f.publish_mono_ns);
        }
        while let Some(b) = cb_sub.try_recv()? {
            if let Some(f) = feedback_ns.get(&b.tick) {
                monitor_stage.saturating_record(b.publish_mono_ns.saturating_sub(*f).max(1));
            }
            batch_ns.insert(b.tick, b.publish_mono_ns);
        }
        while let Some(s) = sp_sub.try_recv()? {
            last_tick = last_tick.max(s.tick);
            if let (Some(p), true) = (phase, s.tick_deadline_mono_ns > 0) {
                let _ = p.compare_exchange(0, s.tick_deadline_mono_ns, Ordering::AcqRel, Ordering::Relaxed);
                ticks.push((s.tick_deadline_mono_ns, s.tick_start_mono_ns.saturating_sub(s.tick_deadline_mono_ns)));
            }
            // Every feedback tick whose batch this tick consumed for the first time.
            for k in (through + 1)..=s.contacts_through_tick {
                if let Some(f) = feedback_ns.remove(&k) {
                    let total = s.publish_mono_ns.saturating_sub(f);
                    reaction.saturating_record(total.max(1));
                    // A batch that came in after the tick woke (before it read its
                    // contacts) waited for nothing.
                    if let (Some(b), true) = (batch_ns.get(&k), s.tick_start_mono_ns > 0) {
                        let wait = s.tick_start_mono_ns.saturating_sub(*b).min(total);
                        reaction_wait.saturating_record(wait.max(1));
                        reaction_work.saturating_record((total - wait).max(1));
                    }
                }
            }
            through = through.max(s.contacts_through_tick);
            batch_ns.retain(|k, _| *k > through);
        }
        for (name, c) in &procs.list {
            if !rss_start.contains_key(name) && started.elapsed() > Duration::from_secs(1) {
                rss_start.insert(name, rss_kib(c.id()));
                cpu_start.insert(name, (Instant::now(), cpu_ticks(c.id())));
            }
            // The CPU time so far, every 100 ms (the process may end before the loop does;
            // reading it every millisecond would load the machine being measured).
            let due = cpu_end.get(name).is_none_or(|(at, _)| at.elapsed() >= Duration::from_millis(100));
            if due {
                if let Some(t) = Some(cpu_ticks(c.id())).filter(|t| *t > 0) {
                    cpu_end.insert(name, (Instant::now(), t));
                }
                if let Some(m) = Some(memory(c.id())).filter(|m| m.rss_kib > 0 && last_tick < rss_until_tick) {
                    rss_end.insert(name, m);
                }
            }
        }
        if let (Some(every), Some(h)) = (sample_every, last[process::COORDINATOR as usize]) {
            if last_sample.elapsed() >= every {
                last_sample = Instant::now();
                let rss_kib = procs.list.iter().map(|(n, c)| (n.to_string(), rss_kib(c.id()))).collect();
                let s = SoakSample {
                    t_s: started.elapsed().as_secs_f64(),
                    tick: h.tick,
                    deadline_misses: h.deadline_misses,
                    lateness_p99_us: h.lateness_p99_ns as f64 / 1e3,
                    lateness_max_us: h.lateness_max_ns as f64 / 1e3,
                    rss_kib,
                };
                eprintln!(
                    "  {:7.0} s  tick {:>9}  misses {:>6}  p99 {:>8.1} us  max {:>8.1} us  RSS {:?} KiB",
                    s.t_s, s.tick, s.deadline_misses, s.lateness_p99_us, s.lateness_max_us, s.rss_kib
                );
                soak.push(s);
            }
        }
        // One look at every process: the coordinator ends the run when its ticks are done,
        // any other exit before that fails it (two looks would take a coordinator that ended
        // between them for one that exited early).
        let exits: Vec<(&str, Option<std::process::ExitStatus>)> =
            procs.list.iter_mut().map(|(name, c)| (*name, c.try_wait().ok().flatten())).collect();
        if exits.iter().any(|(name, st)| *name == "coordinator" && st.is_some()) {
            break;
        }
        if let Some((name, Some(st))) = exits.iter().find(|(_, st)| st.is_some()) {
            bail!("{name} exited during the benchmark ({st})");
        }
        if started.elapsed() > limit {
            bail!("the stack run did not end within {limit:?}");
        }
        if started.elapsed() > Duration::from_secs(20) && last[process::COORDINATOR as usize].is_none() {
            bail!("the coordinator did not come up within 20 s");
        }
    }
    std::thread::sleep(Duration::from_millis(150));
    while let Some(h) = health_sub.try_recv()? {
        if (h.process as usize) < last.len() {
            last[h.process as usize] = Some(h);
        }
    }
    // Every process's RSS at the end is the last one read before the run's last half second.
    // Read later, one run gave the bridge and the monitor 8 MiB less at the end than at the
    // start (the coordinator's topics unmapped) and another the coordinator no topics at all.
    drop(procs);
    let _ = std::fs::remove_file(&scen);
    let _ = std::fs::remove_file(&rec);
    let coord = last[process::COORDINATOR as usize].context("no health from the coordinator")?;
    let mut processes = BTreeMap::new();
    for (code, name) in [
        (process::COORDINATOR, "coordinator"),
        (process::SERVO_BRIDGE, "servo-bridge"),
        (process::CONTACT_MONITOR, "contact-monitor"),
        (process::LOGGER, "logger"),
    ] {
        let h = last[code as usize].unwrap_or_default();
        let end = rss_end
            .get(name)
            .copied()
            .filter(|m| m.rss_kib > 0)
            .unwrap_or(Memory { rss_kib: rss_start.get(name).copied().unwrap_or(0), ..Memory::default() });
        processes.insert(
            name.to_owned(),
            ProcessFigures {
                iterations: h.iterations,
                loop_allocations: h.loop_allocations,
                allocations_per_iteration: h.loop_allocations as f64 / (h.iterations.max(1)) as f64,
                rss_start_kib: rss_start.get(name).copied().unwrap_or(0),
                cpu_share: match (cpu_start.get(name), cpu_end.get(name)) {
                    (Some((t0, c0)), Some((t1, c1))) if t1 > t0 => {
                        c1.saturating_sub(*c0) as f64 / clock_ticks_per_s() / (*t1 - *t0).as_secs_f64()
                    }
                    _ => 0.0,
                },
                rss_end_kib: end.rss_kib,
                private_end_kib: end.anon_kib,
                file_end_kib: end.file_kib,
                shmem_end_kib: end.shmem_kib,
            },
        );
    }
    Ok(StackRun {
        runs: 1,
        soak,
        ticks,
        coordinator: Stats {
            samples: coord.iterations,
            p50_us: coord.lateness_p50_ns as f64 / 1e3,
            p99_us: coord.lateness_p99_ns as f64 / 1e3,
            p999_us: coord.lateness_p999_ns as f64 / 1e3,
            max_us: coord.lateness_max_ns as f64 / 1e3,
            cdf: Vec::new(),
        },
        reaction,
        reaction_work,
        reaction_wait,
        monitor_stage,
        processes,
    })
}

/// The coordinator's loop with its stack against the bare loop, interleaved period by
/// period, in `runs` stack runs of `groups` windows of `group_s` seconds each.
///
/// In each run the bare `clock_nanosleep` loop runs beside the coordinator: on its core, at
/// its priority and rate, each of its deadlines half a period after one of the
/// coordinator's (read from the setpoints' deadlines). Each wakes in the other's idle half, so
/// the two meet the same machine at the same moments. After a second of warm-up both loops'
/// lateness is grouped by deadline. A run keeps one phase to the machine's periodic work (a
/// kernel tick, the other processes' timers) from start to end, so the runs' phases are
/// chosen, spread evenly over the period (the coordinator's `--tick-phase-us`): run r ticks
/// r/runs of a period into each period of the monotonic clock, and every bench measures the
/// same phases. The runs' other figures are merged ([`StackRun::absorb`]). `before_each(r)`
/// runs before stack run r (the bench measures its in-process loops there).
pub(super) fn coordinator_interleaved(
    args: &BenchArgs,
    runs: usize,
    groups: usize,
    group_s: f64,
    cpu: usize,
    req: &RtRequest,
    before_each: &mut dyn FnMut(usize),
) -> anyhow::Result<CoordinatorPairs> {
    let mut merged: Option<StackRun> = None;
    let mut per_run = Vec::new();
    let mut coordinator = Vec::new();
    let mut bare = Vec::new();
    let period_us = 1e6 / args.tick_hz;
    for r in 0..runs {
        before_each(r);
        let tick_phase_us = (period_us * r as f64 / runs as f64) as u64;
        let (run, c, b) = coordinator_beside_bare(args, groups, group_s, cpu, req, tick_phase_us)?;
        per_run.push(run.coordinator.clone());
        coordinator.extend(c);
        bare.extend(b);
        match &mut merged {
            Some(m) => m.absorb(run),
            None => merged = Some(run),
        }
    }
    let mut run = merged.context("no stack run")?;
    // The coordinator reports percentiles over its run, not its samples: over the runs, the
    // median of each percentile, and the largest maximum.
    let median =
        |f: fn(&Stats) -> f64| Spread::of(&per_run.iter().map(f).collect::<Vec<_>>()).map_or(0.0, |s| s.median);
    run.coordinator = Stats {
        samples: per_run.iter().map(|s| s.samples).sum(),
        p50_us: median(|s| s.p50_us),
        p99_us: median(|s| s.p99_us),
        p999_us: median(|s| s.p999_us),
        max_us: per_run.iter().map(|s| s.max_us).fold(0.0, f64::max),
        cdf: Vec::new(),
    };
    Ok(CoordinatorPairs { run, coordinator, bare })
}

/// One stack run of [`coordinator_interleaved`]: the run, and per window the coordinator's
/// and the bare loop's lateness.
type BesideRun = (StackRun, Vec<Histogram<u64>>, Vec<Histogram<u64>>);

fn coordinator_beside_bare(
    args: &BenchArgs,
    groups: usize,
    group_s: f64,
    cpu: usize,
    req: &RtRequest,
    tick_phase_us: u64,
) -> anyhow::Result<BesideRun> {
    const WARMUP_S: f64 = 1.0;
    let seconds = WARMUP_S + groups as f64 * group_s + 0.5;
    let phase = AtomicU64::new(0);
    let done = AtomicBool::new(false);
    let capacity = (args.tick_hz * seconds * 1.2) as usize + 16;
    let (run, bare) = std::thread::scope(|s| {
        let bare = s.spawn(|| bare_beside(args.tick_hz, &phase, &done, req, capacity));
        let run = stack_run(args, seconds, cpu, None, 0, Some(&phase), Some(tick_phase_us));
        done.store(true, Ordering::Release);
        (run, bare.join().expect("bare loop thread"))
    });
    let mut run = run?;
    let first_ns = phase.load(Ordering::Acquire);
    let period_ns = (1e9 / args.tick_hz).round() as u64;
    if first_ns % period_ns != tick_phase_us * 1000 {
        bail!(
            "the coordinator's first tick deadline lies {} us into its period, not the {tick_phase_us} us of its --tick-phase-us",
            (first_ns % period_ns) as f64 / 1e3
        );
    }
    let start_ns = first_ns + (WARMUP_S * 1e9) as u64;
    let group_ns = (group_s * 1e9) as u64;
    let coordinator = by_window(&run.ticks, start_ns, group_ns, groups);
    let bare = by_window(&bare, start_ns, group_ns, groups);
    for (g, (c, b)) in coordinator.iter().zip(&bare).enumerate() {
        if c.is_empty() || b.is_empty() {
            bail!(
                "group {g} of the coordinator against the bare loop holds {} coordinator ticks and {} bare periods",
                c.len(),
                b.len()
            );
        }
    }
    run.ticks = Vec::new();
    Ok((run, coordinator, bare))
}

/// What [`coordinator_interleaved`] measured.
pub(super) struct CoordinatorPairs {
    /// The stack runs merged (the coordinator's percentiles: medians over the runs).
    pub(super) run: StackRun,
    /// Per group, the coordinator's wake-up lateness, ns.
    pub(super) coordinator: Vec<Histogram<u64>>,
    /// Per group, the bare loop's.
    pub(super) bare: Vec<Histogram<u64>>,
}

/// The bare `clock_nanosleep` loop at `hz` with `req`'s scheduling, half a period out of
/// phase with the deadline stored in `phase` (waits for it), until `done`: each period's
/// deadline and lateness, ns.
fn bare_beside(hz: f64, phase: &AtomicU64, done: &AtomicBool, req: &RtRequest, capacity: usize) -> Vec<(u64, u64)> {
    let _ = wavecrab_rt::preflight(req);
    let mut first = phase.load(Ordering::Acquire);
    while first == 0 {
        if done.load(Ordering::Acquire) {
            return Vec::new();
        }
        std::thread::sleep(Duration::from_millis(5));
        first = phase.load(Ordering::Acquire);
    }
    let rate = FixedRate::new(hz);
    let period = rate.period_ns();
    // Half a period after one of the coordinator's deadlines, at least a period from now.
    let soonest = now_ns() + period;
    let mut first_ns = first + period / 2;
    if first_ns < soonest {
        first_ns += (soonest - first_ns).div_ceil(period) * period;
    }
    let mut rate = rate.starting_at(first_ns);
    // Written through before the first period, so that no page of it is first touched (a
    // page fault, on a VM an exit to the hypervisor) inside the loop the coordinator, locked
    // in memory, is compared with.
    let mut out = Vec::with_capacity(capacity);
    out.resize(capacity, (u64::MAX, u64::MAX));
    std::hint::black_box(&mut out);
    out.clear();
    while !done.load(Ordering::Acquire) {
        let late = rate.wait();
        out.push((rate.last_deadline_ns(), late));
    }
    out
}

/// `(deadline, lateness)` pairs grouped by deadline into `groups` windows of `group_ns` from
/// `start_ns`: each window's lateness histogram (pairs outside every window left out).
fn by_window(ticks: &[(u64, u64)], start_ns: u64, group_ns: u64, groups: usize) -> Vec<Histogram<u64>> {
    let mut out: Vec<Histogram<u64>> = (0..groups).map(|_| histogram()).collect();
    for &(deadline, late) in ticks {
        let Some(since) = deadline.checked_sub(start_ns) else { continue };
        if let Some(h) = out.get_mut((since / group_ns.max(1)) as usize) {
            h.saturating_record(late.max(1));
        }
    }
    out
}

impl StackRun {
    /// Adds a later run's figures: histograms merged, loop iterations and allocations summed,
    /// CPU shares averaged, resident memory at the start from the first run and at the end
    /// from the last.
    fn absorb(&mut self, later: StackRun) {
        for (h, l) in [
            (&mut self.reaction, &later.reaction),
            (&mut self.reaction_work, &later.reaction_work),
            (&mut self.reaction_wait, &later.reaction_wait),
            (&mut self.monitor_stage, &later.monitor_stage),
        ] {
            h.add(l).expect("same bounds");
        }
        self.runs += later.runs;
        for (name, l) in later.processes {
            let Some(p) = self.processes.get_mut(&name) else {
                self.processes.insert(name, l);
                continue;
            };
            p.iterations += l.iterations;
            p.loop_allocations += l.loop_allocations;
            p.allocations_per_iteration = p.loop_allocations as f64 / p.iterations.max(1) as f64;
            let n = (self.runs - later.runs) as f64;
            p.cpu_share = (p.cpu_share * n + l.cpu_share * later.runs as f64) / self.runs as f64;
            p.rss_end_kib = l.rss_end_kib;
            p.private_end_kib = l.private_end_kib;
            p.file_end_kib = l.file_end_kib;
            p.shmem_end_kib = l.shmem_end_kib;
        }
    }
}

/// How a period of [`interleaved_loops`] is paced.
#[derive(Clone, Copy)]
enum Pacing {
    /// `clock_nanosleep` to the absolute deadline (the bare loop).
    Bare,
    /// `std::thread::sleep` for what is left of the period (a relative sleep), the way most
    /// robotics frameworks pace.
    Sleep,
    /// `clock_nanosleep` to the spin margin before the deadline, then a spin on the clock
    /// (`wavecrab_rt::sleep_then_spin_until_ns`, as [`FixedRate::with_spin`] paces).
    Spin,
}

/// The loops of [`interleaved_loops`]: per group, each pacing's lateness.
pub(super) struct Loops {
    pub(super) bare: Vec<Histogram<u64>>,
    pub(super) sleep: Vec<Histogram<u64>>,
    pub(super) spin: Vec<Histogram<u64>>,
    /// Per group, the share of the spin-paced periods' time spent spinning.
    pub(super) spin_share: Vec<f64>,
    pub(super) rt: wavecrab_rt::RtReport,
}

impl Loops {
    /// Adds the groups of a later call (the first call's real-time report is kept).
    pub(super) fn absorb(&mut self, later: Loops) {
        self.bare.extend(later.bare);
        self.sleep.extend(later.sleep);
        self.spin.extend(later.spin);
        self.spin_share.extend(later.spin_share);
    }
}

/// Three ways of pacing one fixed-rate loop at `hz`, interleaved period by period on one
/// thread and one chain of absolute deadlines (same rate, priority and core): the bare
/// `clock_nanosleep` loop, a `std::thread::sleep` loop, and `clock_nanosleep` with a spin
/// margin of `spin_us` before the deadline. The period's pacing goes A B C C B A ..., so
/// whatever a shared machine does (another tenant, a timer storm, frequency) hits the three
/// alike within milliseconds. Groups `groups` of `of`, each of `group_s` seconds of every
/// pacing, group g with its deadlines g/of of a period into each period of the monotonic
/// clock. A run measures its groups one at a time between its stack runs
/// ([`coordinator_interleaved`]), so that they sample the machine over the whole run.
pub(super) fn interleaved_loops(
    hz: f64,
    groups: std::ops::Range<usize>,
    of: usize,
    group_s: f64,
    spin_us: u64,
    req: &RtRequest,
) -> Loops {
    let req = *req;
    std::thread::scope(|s| {
        s.spawn(move || {
            let rt = wavecrab_rt::preflight(&req);
            let period_ns = (1e9 / hz).round() as u64;
            let spin_ns = (spin_us * 1000).min(period_ns / 2);
            let n = (hz * group_s).max(1.0) as u64;
            let mut out = Loops { bare: Vec::new(), sleep: Vec::new(), spin: Vec::new(), spin_share: Vec::new(), rt };
            const ORDER: [Pacing; 6] =
                [Pacing::Bare, Pacing::Sleep, Pacing::Spin, Pacing::Spin, Pacing::Sleep, Pacing::Bare];
            let mut next_ns = now_ns() + period_ns;
            for g in groups {
                // Each group at its own phase to the monotonic clock, spread evenly over the
                // period: the loops' lateness depends on where their deadlines fall against
                // the machine's periodic work (the kernel's tick), which a free-running start
                // would leave to chance.
                let phase_ns = period_ns * g as u64 / of.max(1) as u64;
                next_ns = wavecrab_rt::next_at_phase_ns(next_ns.max(now_ns() + period_ns), period_ns, phase_ns);
                let (mut bare, mut sleep, mut spin) = (histogram(), histogram(), histogram());
                let mut spun_ns = 0;
                for k in 0..3 * n {
                    let pacing = ORDER[(k % 6) as usize];
                    match pacing {
                        Pacing::Bare => wavecrab_rt::sleep_until_ns(next_ns),
                        Pacing::Sleep => {
                            let now = now_ns();
                            if next_ns > now {
                                std::thread::sleep(Duration::from_nanos(next_ns - now));
                            }
                        }
                        Pacing::Spin => spun_ns += wavecrab_rt::sleep_then_spin_until_ns(next_ns, spin_ns),
                    }
                    let late = now_ns().saturating_sub(next_ns);
                    let h = match pacing {
                        Pacing::Bare => &mut bare,
                        Pacing::Sleep => &mut sleep,
                        Pacing::Spin => &mut spin,
                    };
                    h.saturating_record(late.max(1));
                    // After an overrun, on to the next deadline in the future (as FixedRate).
                    next_ns += period_ns * (1 + late / period_ns);
                }
                out.spin_share.push(spun_ns as f64 / (spin.len().max(1) * period_ns) as f64);
                out.bare.push(bare);
                out.sleep.push(sleep);
                out.spin.push(spin);
            }
            out
        })
        .join()
        .expect("loop thread")
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run_of(iterations: u64, allocations: u64, cpu_share: f64, rss_kib: (u64, u64), reaction_ns: u64) -> StackRun {
        let mut reaction = histogram();
        reaction.record(reaction_ns).unwrap();
        let figures = ProcessFigures {
            iterations,
            loop_allocations: allocations,
            allocations_per_iteration: allocations as f64 / iterations as f64,
            rss_start_kib: rss_kib.0,
            cpu_share,
            rss_end_kib: rss_kib.1,
            private_end_kib: rss_kib.1 / 2,
            file_end_kib: rss_kib.1 / 4,
            shmem_end_kib: rss_kib.1 / 4,
        };
        StackRun {
            runs: 1,
            soak: Vec::new(),
            ticks: Vec::new(),
            coordinator: Stats::default(),
            reaction,
            reaction_work: histogram(),
            reaction_wait: histogram(),
            monitor_stage: histogram(),
            processes: [("coordinator".to_owned(), figures)].into_iter().collect(),
        }
    }

    #[test]
    fn stack_runs_merge_into_sums_averages_and_the_last_memory() {
        let mut m = run_of(1000, 0, 0.02, (30_000, 31_000), 50_000);
        m.absorb(run_of(1000, 4, 0.04, (32_000, 33_000), 70_000));
        m.absorb(run_of(2000, 0, 0.06, (34_000, 35_000), 90_000));
        let c = &m.processes["coordinator"];
        assert_eq!((m.runs, c.iterations, c.loop_allocations), (3, 4000, 4));
        assert!((c.allocations_per_iteration - 0.001).abs() < 1e-12, "{}", c.allocations_per_iteration);
        // The CPU share is the runs' mean; memory at the start is the first run's, at the
        // end the last run's.
        assert!((c.cpu_share - 0.04).abs() < 1e-12, "{}", c.cpu_share);
        assert_eq!((c.rss_start_kib, c.rss_end_kib, c.private_end_kib), (30_000, 35_000, 17_500));
        // Every reaction sample of every run is kept.
        assert_eq!(m.reaction.len(), 3);
        assert!(m.reaction.max() >= 89_000 && m.reaction.min() <= 50_100);
    }

    #[test]
    fn ticks_are_grouped_by_their_deadline_into_windows_and_the_rest_left_out() {
        let ms = 1_000_000;
        // Deadlines every 2 ms from 0 to 38 ms, lateness = its index in us.
        let ticks: Vec<(u64, u64)> = (0..20).map(|k| (k * 2 * ms, k * 1000 + 1000)).collect();
        // Windows [10, 20) and [20, 30) ms: before, between and after are left out.
        let g = by_window(&ticks, 10 * ms, 10 * ms, 2);
        assert_eq!((g.len(), g[0].len(), g[1].len()), (2, 5, 5));
        // The first window holds the deadlines 10..18 ms (indices 5..9), the second 20..28.
        let same = |h: &Histogram<u64>, lo: u64, hi: u64| h.equivalent(h.min(), lo) && h.equivalent(h.max(), hi);
        assert!(same(&g[0], 6000, 10_000), "{} {}", g[0].min(), g[0].max());
        assert!(same(&g[1], 11_000, 15_000), "{} {}", g[1].min(), g[1].max());
        // A window no deadline fell into is empty, and lateness 0 is kept as 1 ns.
        let g = by_window(&[(5, 0)], 0, 10, 3);
        assert_eq!((g[0].len(), g[1].len(), g[2].len(), g[0].max()), (1, 0, 0, 1));
    }

    #[test]
    fn the_interleaved_loops_give_every_pacing_the_same_periods_in_every_group() {
        let req = RtRequest { fifo_priority: None, cpu: None, lock_memory: false, prefault_stack_bytes: 0 };
        // 1 kHz, 3 groups of 20 ms of each pacing: 20 periods each per group.
        let mut l = interleaved_loops(1000.0, 0..1, 3, 0.02, 200, &req);
        l.absorb(interleaved_loops(1000.0, 1..3, 3, 0.02, 200, &req));
        assert_eq!((l.bare.len(), l.sleep.len(), l.spin.len(), l.spin_share.len()), (3, 3, 3, 3));
        for g in 0..3 {
            assert_eq!((l.bare[g].len(), l.sleep[g].len(), l.spin[g].len()), (20, 20, 20), "group {g}");
            // A 200 us margin of a 1 ms period: a spin starts at the wake-up, no earlier than
            // the margin before its deadline, so it spins at most 20 % of the spin-paced time.
            assert!(l.spin_share[g] > 0.0 && l.spin_share[g] <= 0.2 + 1e-9, "group {g}: {}", l.spin_share[g]);
        }
    }
}
