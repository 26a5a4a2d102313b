//! The measurements of `wavecrab bench`: each run beside its baseline.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use hdrhistogram::Histogram;
use wavecrab_gait::{Engine, GaitParams};
use wavecrab_messages::ipc::Stack;
use wavecrab_messages::{mono_ns, process, ContactBatch, Feedback, Health, Setpoints, Topic};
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
    pub(super) soak: Vec<SoakSample>,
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
/// read from the publication stamps of the samples.
pub(super) fn stack_run(
    args: &BenchArgs,
    seconds: f64,
    cpu: usize,
    sample_every: Option<Duration>,
    spin_us: u64,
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
    let cores = wavecrab_rt::fingerprint().cores;
    let other = if cores > 1 { Some(if cpu == 0 { 1 } else { 0 }) } else { None };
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
    let ticks = ((args.tick_hz * seconds) as u64).to_string();
    let hz = args.tick_hz.to_string();
    let prio = args.priority.to_string();
    let cpu_s = cpu.to_string();
    let spin_s = spin_us.to_string();
    procs.list.push((
        "coordinator",
        spawn(
            "wavecrab-coordinator",
            &[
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
            ],
        )?,
    ));
    let mut last: [Option<Health>; 5] = [None; 5];
    let mut rss_start: BTreeMap<&str, u64> = BTreeMap::new();
    let mut cpu_start: BTreeMap<&str, (Instant, u64)> = BTreeMap::new();
    let mut cpu_end: BTreeMap<&str, (Instant, u64)> = BTreeMap::new();
    // The last memory figures read while each process ran (the coordinator ends the run).
    let mut rss_end: BTreeMap<&str, Memory> = BTreeMap::new();
    let mut feedback_ns: BTreeMap<u64, u64> = BTreeMap::new();
    let mut reaction = histogram();
    let mut reaction_work = histogram();
    let mut reaction_wait = histogram();
    let mut monitor_stage = histogram();
    let mut batch_ns: BTreeMap<u64, u64> = BTreeMap::new();
    let mut through = 0u64;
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
                if let Some(m) = Some(memory(c.id())).filter(|m| m.rss_kib > 0) {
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
        let coord_done = matches!(procs.list[3].1.try_wait(), Ok(Some(_)));
        if coord_done {
            break;
        }
        for (name, c) in procs.list.iter_mut() {
            if let Ok(Some(st)) = c.try_wait() {
                bail!("{name} exited during the benchmark ({st})");
            }
        }
        if started.elapsed() > limit {
            bail!("the stack run did not end within {limit:?}");
        }
        if started.elapsed() > Duration::from_secs(20) && last[process::COORDINATOR as usize].is_none() {
            bail!("the coordinator did not come up within 20 s");
        }
    }
    for (name, c) in &procs.list {
        if let Some(m) = Some(memory(c.id())).filter(|m| m.rss_kib > 0) {
            rss_end.insert(name, m);
        }
    }
    std::thread::sleep(Duration::from_millis(150));
    while let Some(h) = health_sub.try_recv()? {
        if (h.process as usize) < last.len() {
            last[h.process as usize] = Some(h);
        }
    }
    // The coordinator has exited: its RSS is the last one read while it ran.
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
        soak,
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

/// One block of a delivery measurement: this process sends `samples` setpoint-sized messages
/// at 1 kHz, a peer process (`wavecrab bench-peer`) receives them and reports each latency, ns.
pub(super) fn delivery(
    transport: &str,
    mode: &str,
    samples: usize,
    peer_cpu: usize,
    send_cpu: usize,
    priority: i32,
) -> anyhow::Result<Vec<u64>> {
    static BLOCK: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let block = BLOCK.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let instance = format!("bp-{}-{block}-{transport}-{mode}", std::process::id());
    let me = std::env::current_exe().context("locating wavecrab")?;
    let mut child = Command::new(me)
        .args(["bench-peer", "--transport", transport, "--mode", mode, "--instance", &instance])
        .args(["--samples", &samples.to_string(), "--cpu", &peer_cpu.to_string()])
        .args(["--priority", &priority.to_string()])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .spawn()
        .context("starting the bench peer")?;
    let mut out = BufReader::new(child.stdout.take().context("peer stdout")?);
    let mut line = String::new();
    out.read_line(&mut line)?;
    if line.trim() != "ready" {
        let _ = child.kill();
        bail!("bench peer ({transport}, {mode}) did not start: {line:?}");
    }
    let _ = core_affinity::set_for_current(core_affinity::CoreId { id: send_cpu });
    let sender = peer::Sender::open(transport, &instance)?;
    // Let the connection settle (first samples map shared memory).
    std::thread::sleep(Duration::from_millis(200));
    let mut rate = FixedRate::new(1000.0);
    for i in 0..(samples + 50) as u64 {
        rate.wait();
        sender.send(i + 1)?;
    }
    line.clear();
    let waited = Instant::now();
    out.read_line(&mut line)?;
    let _ = child.wait();
    if line.trim().is_empty() {
        bail!("bench peer ({transport}, {mode}) gave no result after {:?}", waited.elapsed());
    }
    serde_json::from_str(line.trim()).context("bench peer result")
}

/// Latencies of the transports in `order`, measured in `blocks` interleaved rounds (the order,
/// then reversed: A B C C B A ...) of `block_n` messages each: slow drifts of a shared machine
/// (another tenant, frequency, cache) then hit every transport alike. Per transport, the
/// per-block samples, ns.
pub(super) fn interleaved_delivery(
    order: &[&'static str],
    mode: &str,
    blocks: usize,
    block_n: usize,
    peer_cpu: usize,
    send_cpu: usize,
    priority: i32,
) -> anyhow::Result<BTreeMap<&'static str, Vec<Vec<u64>>>> {
    let mut out: BTreeMap<&'static str, Vec<Vec<u64>>> = order.iter().map(|t| (*t, Vec::new())).collect();
    for round in 0..blocks {
        let mut this: Vec<&'static str> = order.to_vec();
        if round % 2 == 1 {
            this.reverse();
        }
        for t in this {
            let samples = delivery(t, mode, block_n, peer_cpu, send_cpu, priority)?;
            out.get_mut(t).expect("listed").push(samples);
        }
    }
    Ok(out)
}

/// A fixed-rate loop paced the way most robotics frameworks pace: `std::thread::sleep` for
/// what is left of the period (a relative sleep), each wake-up's lateness against its
/// deadline, ns, for `n` periods.
fn sleep_paced(hz: f64, n: u64, h: &mut Histogram<u64>) {
    let period = Duration::from_secs_f64(1.0 / hz);
    let mut next = Instant::now() + period;
    for _ in 0..n {
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        }
        let late = Instant::now().saturating_duration_since(next);
        h.saturating_record((late.as_nanos() as u64).max(1));
        next += period;
    }
}

/// The loops of [`interleaved_loops`], each block's lateness.
pub(super) struct Loops {
    pub(super) bare: Vec<Histogram<u64>>,
    pub(super) sleep: Vec<Histogram<u64>>,
    pub(super) spin: Vec<Histogram<u64>>,
    /// Per block of the spin-margin loop, the share of the time it spun.
    pub(super) spin_share: Vec<f64>,
    pub(super) rt: wavecrab_rt::RtReport,
}

/// Three loops in `blocks` interleaved rounds of `block_s` each, on one thread (same rate,
/// priority and core): the bare `clock_nanosleep` loop, a `std::thread::sleep` loop, and the
/// `clock_nanosleep` loop with a spin margin of `spin_us` before each deadline.
pub(super) fn interleaved_loops(hz: f64, blocks: usize, block_s: f64, spin_us: u64, req: &RtRequest) -> Loops {
    let req = *req;
    std::thread::scope(|s| {
        s.spawn(move || {
            let rt = wavecrab_rt::preflight(&req);
            let n = (hz * block_s) as u64;
            let mut out = Loops { bare: Vec::new(), sleep: Vec::new(), spin: Vec::new(), spin_share: Vec::new(), rt };
            for round in 0..blocks {
                let mut order = [0, 1, 2];
                if round % 2 == 1 {
                    order.reverse();
                }
                for which in order {
                    let mut h = histogram();
                    match which {
                        0 | 2 => {
                            let spin = if which == 2 { spin_us * 1000 } else { 0 };
                            let mut rate = FixedRate::with_spin(hz, spin);
                            let t0 = Instant::now();
                            for _ in 0..n {
                                h.saturating_record(rate.wait().max(1));
                            }
                            if which == 2 {
                                out.spin_share.push(rate.spun_ns() as f64 / t0.elapsed().as_nanos() as f64);
                                out.spin.push(h);
                            } else {
                                out.bare.push(h);
                            }
                        }
                        _ => {
                            sleep_paced(hz, n, &mut h);
                            out.sleep.push(h);
                        }
                    }
                }
            }
            out
        })
        .join()
        .expect("loop thread")
    })
}

/// The receiving side of a delivery measurement, and the sending half it talks to.
pub mod peer {
    use super::*;
    use iceoryx2::prelude::*;
    use std::os::unix::net::UnixDatagram;

    fn uds_path(instance: &str) -> PathBuf {
        std::env::temp_dir().join(format!("wavecrab-{instance}.sock"))
    }

    type RawPub = iceoryx2::port::publisher::Publisher<ipc::Service, Setpoints, ()>;
    type RawSub = iceoryx2::port::subscriber::Subscriber<ipc::Service, Setpoints, ()>;

    fn raw_node(instance: &str, who: &str) -> anyhow::Result<Node<ipc::Service>> {
        wavecrab_messages::ipc::quiet_iceoryx2();
        let name = NodeName::new(&format!("raw-{instance}-{who}")).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        NodeBuilder::new()
            .name(&name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| anyhow::anyhow!("iceoryx2 node: {e:?}"))
    }

    fn raw_services(
        node: &Node<ipc::Service>,
        instance: &str,
    ) -> anyhow::Result<(
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, Setpoints, ()>,
        iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
    )> {
        let sn: ServiceName =
            format!("raw/{instance}/setpoints").as_str().try_into().map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let en: ServiceName =
            format!("raw/{instance}/wakeup").as_str().try_into().map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let ps = node
            .service_builder(&sn)
            .publish_subscribe::<Setpoints>()
            .enable_safe_overflow(true)
            .subscriber_max_buffer_size(wavecrab_messages::ipc::BUFFER)
            .history_size(0)
            // The same settings as the stack's setpoints service.
            .max_publishers(4)
            .max_subscribers(Topic::Setpoints.reader_slots())
            .open_or_create()
            .map_err(|e| anyhow::anyhow!("raw iceoryx2 service: {e:?}"))?;
        let ev = node
            .service_builder(&en)
            .event()
            .max_notifiers(8)
            .max_listeners(Topic::Setpoints.reader_slots())
            .open_or_create()
            .map_err(|e| anyhow::anyhow!("raw iceoryx2 event: {e:?}"))?;
        Ok((ps, ev))
    }

    /// The sending half.
    pub enum Sender {
        /// wavecrab's IPC layer.
        Wavecrab {
            /// Keeps the node alive.
            _stack: Stack,
            /// The publisher.
            publisher: wavecrab_messages::ipc::Pub<Setpoints>,
        },
        /// iceoryx2 directly.
        Raw {
            /// Keeps the node alive.
            _node: Node<ipc::Service>,
            /// The publisher.
            publisher: RawPub,
            /// Its wake-up.
            notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
        },
        /// A Unix datagram socket.
        Uds(UnixDatagram, PathBuf),
    }

    impl Sender {
        /// Connects to the peer of `instance`.
        pub fn open(transport: &str, instance: &str) -> anyhow::Result<Self> {
            Ok(match transport {
                "wavecrab" => {
                    let stack = Stack::open_with(instance, "bench-send", false)?;
                    let publisher = stack.publisher::<Setpoints>(Topic::Setpoints)?;
                    Sender::Wavecrab { _stack: stack, publisher }
                }
                "iceoryx2" => {
                    let node = raw_node(instance, "send")?;
                    let (ps, ev) = raw_services(&node, instance)?;
                    let publisher = ps.publisher_builder().create().map_err(|e| anyhow::anyhow!("{e:?}"))?;
                    let notifier = ev.notifier_builder().create().map_err(|e| anyhow::anyhow!("{e:?}"))?;
                    Sender::Raw { _node: node, publisher, notifier }
                }
                _ => Sender::Uds(UnixDatagram::unbound()?, uds_path(instance)),
            })
        }

        /// Sends message `seq`, stamped now.
        pub fn send(&self, seq: u64) -> anyhow::Result<()> {
            let sp = Setpoints { tick: seq, ..Setpoints::default() };
            match self {
                Sender::Wavecrab { publisher, .. } => publisher.send(&sp)?,
                Sender::Raw { publisher, notifier, .. } => {
                    let s = publisher.loan_uninit().map_err(|e| anyhow::anyhow!("{e:?}"))?;
                    let mut v = sp;
                    v.publish_mono_ns = mono_ns();
                    s.write_payload(v).send().map_err(|e| anyhow::anyhow!("{e:?}"))?;
                    notifier.notify().map_err(|e| anyhow::anyhow!("{e:?}"))?;
                }
                Sender::Uds(sock, path) => {
                    // A datagram of the payload's size: the stamp, then zeros.
                    let mut buf = [0u8; core::mem::size_of::<Setpoints>()];
                    buf[..8].copy_from_slice(&mono_ns().to_le_bytes());
                    buf[8..16].copy_from_slice(&seq.to_le_bytes());
                    sock.send_to(&buf, path)?;
                }
            }
            Ok(())
        }
    }

    /// `wavecrab bench-peer`: receives `samples` messages (after 50 of warm-up) and prints
    /// the latency of each, ns, as one JSON array.
    pub fn run(
        transport: &str,
        mode: &str,
        instance: &str,
        samples: usize,
        cpu: usize,
        priority: i32,
    ) -> anyhow::Result<()> {
        let poll = mode == "poll";
        // Woken: deployed like the servo bridge, at SCHED_FIFO. Busy-polling: pinned to its own
        // core at normal priority (a FIFO task that never sleeps is throttled by the kernel's
        // real-time bandwidth limit, 50 ms in every second by default).
        let _ = wavecrab_rt::preflight(&RtRequest {
            fifo_priority: (priority > 0 && !poll).then_some(priority),
            cpu: poll.then_some(cpu),
            lock_memory: false,
            prefault_stack_bytes: 0,
        });
        let mut h: Vec<u64> = Vec::with_capacity(samples);
        let want = samples as u64 + 50;
        let mut got = 0u64;
        fn record(got: &mut u64, publish_mono_ns: u64, h: &mut Vec<u64>) {
            *got += 1;
            if *got > 50 {
                h.push(mono_ns().saturating_sub(publish_mono_ns).max(1));
            }
        }
        let deadline = Instant::now() + Duration::from_secs(60);
        match transport {
            "wavecrab" => {
                let stack = Stack::open_with(instance, "bench-recv", false)?;
                let sub = if poll {
                    stack.polled_subscriber::<Setpoints>(Topic::Setpoints)?
                } else {
                    stack.subscriber::<Setpoints>(Topic::Setpoints)?
                };
                println!("ready");
                while got < want && Instant::now() < deadline {
                    if !poll {
                        sub.wait(Duration::from_millis(100))?;
                    }
                    while let Some(s) = sub.try_recv()? {
                        record(&mut got, s.publish_mono_ns, &mut h);
                    }
                }
            }
            "iceoryx2" => {
                let node = raw_node(instance, "recv")?;
                let (ps, ev) = raw_services(&node, instance)?;
                let sub: RawSub = ps.subscriber_builder().create().map_err(|e| anyhow::anyhow!("{e:?}"))?;
                let listener = if poll {
                    None
                } else {
                    Some(ev.listener_builder().create().map_err(|e| anyhow::anyhow!("{e:?}"))?)
                };
                println!("ready");
                while got < want && Instant::now() < deadline {
                    if let Some(l) = &listener {
                        if let Ok(Some(_)) = l.timed_wait_one(Duration::from_millis(100)) {
                            while let Ok(Some(_)) = l.try_wait_one() {}
                        }
                    }
                    while let Ok(Some(s)) = sub.receive() {
                        record(&mut got, s.payload().publish_mono_ns, &mut h);
                    }
                }
            }
            _ => {
                let path = uds_path(instance);
                let _ = std::fs::remove_file(&path);
                let sock = UnixDatagram::bind(&path)?;
                if poll {
                    sock.set_nonblocking(true)?;
                } else {
                    sock.set_read_timeout(Some(Duration::from_millis(100)))?;
                }
                println!("ready");
                let mut buf = [0u8; core::mem::size_of::<Setpoints>()];
                while got < want && Instant::now() < deadline {
                    if let Ok(n) = sock.recv(&mut buf) {
                        if n >= 8 {
                            let mut stamp = [0u8; 8];
                            stamp.copy_from_slice(&buf[..8]);
                            record(&mut got, u64::from_le_bytes(stamp), &mut h);
                        }
                    }
                }
                let _ = std::fs::remove_file(&path);
            }
        }
        println!("{}", serde_json::to_string(&h)?);
        Ok(())
    }
}
