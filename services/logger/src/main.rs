//! wavecrab-logger: records every topic of a stack to an MCAP file (format: the
//! wavecrab-recording crate).
//!
//! The logger reads with iceoryx2's safe overflow: a slow logger loses the oldest samples, it
//! never blocks a publisher. Samples lost that way are found from the tick numbers of the
//! per-tick topics and the event numbers of the gait events, and are recorded on the
//! `logger_drops` topic, on the health topic and in the log.

use clap::Parser;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use schemars::JsonSchema;
use serde::Serialize;
use wavecrab_messages::ipc::{Port, Relay, Sub};
use wavecrab_messages::{
    mono_ns, process, state, wall_ns, ContactBatch, CoordinatorConfig, Feedback, GaitEvent, Health, Payload, Setpoints,
    Topic, VERSION,
};
use wavecrab_recording::{Drops, Header, Rotation, Writer, DROPS_TOPIC};

/// Records every topic of a wavecrab stack to MCAP.
#[derive(Parser, Debug)]
#[command(name = "wavecrab-logger", version)]
struct Args {
    #[command(flatten)]
    common: wavecrab_service::Common,
    /// Recording to write (MCAP). Rotated parts are written beside it as <stem>.<n>.mcap.
    #[arg(long)]
    record: PathBuf,
    /// Scenario file the stack runs: its text goes into the recording's header (replay
    /// needs it).
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Scenario name for the header (default: the scenario's own).
    #[arg(long)]
    scenario_name: Option<String>,
    /// JSON file with each process's command-line settings, `{"process": ["--flag", ...]}`,
    /// for the header.
    #[arg(long)]
    settings: Option<PathBuf>,
    /// Data at risk on a crash: the recording is flushed this often, ms.
    #[arg(long, default_value_t = 100)]
    flush_ms: u64,
    /// fsync the recording at every flush, so that a power loss loses at most one flush
    /// interval (default: a flush hands the data to the kernel; a crash of the logger or of
    /// the stack loses nothing flushed, a power loss may lose the kernel's unwritten pages).
    #[arg(long)]
    fsync: bool,
    /// Start a new part at this size, MiB (0: never).
    #[arg(long, default_value_t = 1024)]
    rotate_mib: u64,
    /// Start a new part after this many seconds (0: never).
    #[arg(long, default_value_t = 0)]
    rotate_s: u64,
}

// Counts the loop's heap allocations after warm-up, reported on the health topic. The logger
// is not a control loop: encoding and compressing may allocate, and the figure says how much.
#[global_allocator]
static ALLOC: wavecrab_rt::alloc_count::Counting = wavecrab_rt::alloc_count::Counting;

fn main() -> ExitCode {
    wavecrab_service::main("logger", run)
}

/// A drain that took fewer samples than this waits 1 ms before the next.
const BATCH: usize = 64;

/// Samples of one topic taken per drain, at most. A logger that falls behind its inflow (a
/// loaded machine, a fast loop rate) still goes round its loop, beating its heartbeat and
/// sending its health, while the buffers overwrite what it cannot take (counted as lost
/// from the senders' sequence numbers): it is never ended by its watchdog for being slow.
/// A quarter of the per-tick topics' buffer depth ([`Topic::buffer`]).
const DRAIN_MAX: usize = 1024;

/// Samples of one topic relayed to observers per drain, at most (then only the newest), in
/// real time. A lockstep walk waits for its front door (`run` reports what it has read), so
/// there the observers get every sample.
const RELAY_PER_DRAIN: usize = 64;

struct Recorder {
    out: Writer,
    counts: BTreeMap<&'static str, u64>,
    drops: Drops,
    /// Last sequence number per topic and sender (a coordinator run, a bridge or monitor
    /// process): a gap within one sender is a lost sample; a new sender starts its own.
    last_seq: BTreeMap<(&'static str, u64), u64>,
    /// The newest coordinator tick recorded.
    last_tick: u64,
    /// A forward to the observers failed (they miss samples; the recording does not).
    relay_failed: bool,
    /// The coordinator run followed is in lockstep: observers get every sample.
    relay_all: bool,
}

/// How a sample is recorded.
struct Meta {
    /// The publisher's stamp, CLOCK_MONOTONIC ns.
    publish_mono_ns: u64,
    /// The MCAP message sequence (the tick, or the event number).
    sequence: Option<u64>,
    /// (sender, number): the sender's own count of what it sent, for loss accounting.
    counted: Option<(u64, u64)>,
}

fn meta(publish_mono_ns: u64, sequence: u64, sender: u64, n: u64) -> Meta {
    Meta { publish_mono_ns, sequence: Some(sequence), counted: Some((sender, n)) }
}

fn unsequenced(publish_mono_ns: u64) -> Meta {
    Meta { publish_mono_ns, sequence: None, counted: None }
}

impl Recorder {
    fn write<T: Serialize + JsonSchema>(&mut self, name: &'static str, sample: &T, meta: Meta) -> anyhow::Result<()> {
        if let Some((sender, n)) = meta.counted {
            let last = self.last_seq.entry((name, sender)).or_insert(0);
            if n <= *last {
                return Ok(()); // sent again (nothing came back to its sender): kept once
            }
            if *last != 0 && n > *last + 1 {
                *self.drops.per_topic.entry(name.to_owned()).or_insert(0) += n - *last - 1;
                self.drops.total += n - *last - 1;
            }
            *last = n;
        }
        if name == "setpoints" {
            self.last_tick = meta.sequence.unwrap_or(self.last_tick);
        }
        // The recording keeps wall time (MCAP log and publish times): the publication stamp
        // is carried over from the monotonic clock at the age it has now.
        let log_ns = wall_ns();
        let age_ns = mono_ns().saturating_sub(meta.publish_mono_ns);
        self.out.write(name, meta.sequence, log_ns, log_ns.saturating_sub(age_ns), sample)?;
        *self.counts.entry(name).or_insert(0) += 1;
        Ok(())
    }

    fn drain<T: Payload + Serialize + JsonSchema>(
        &mut self,
        topic: Topic,
        sub: &Sub<T>,
        relay: &Relay<T>,
        meta: impl Fn(&T) -> Meta,
    ) -> anyhow::Result<usize> {
        let mut n = 0;
        let mut last = None;
        while n < DRAIN_MAX {
            let Some(s) = sub.try_recv()? else { break };
            // Observers are served while the logger keeps up; the recording comes first: when
            // it is behind (a long backlog in one drain), they get the first and the newest
            // samples of it, not all (an observer sees the gap in the ticks).
            if self.relay_all || n < RELAY_PER_DRAIN {
                self.relay_failed |= relay.forward(&s).is_err();
            } else {
                last = Some(s);
            }
            let m = meta(&s);
            self.write(topic.name(), &s, m)?;
            n += 1;
        }
        if let Some(s) = last {
            self.relay_failed |= relay.forward(&s).is_err();
        }
        Ok(n)
    }

    fn write_drops(&mut self) -> anyhow::Result<()> {
        let d = self.drops.clone();
        let now = wall_ns();
        self.out.write(DROPS_TOPIC, None, now, now, &d)?;
        Ok(())
    }
}

use wavecrab_service::usage;

fn run(args: Args) -> anyhow::Result<ExitCode> {
    if let Err(code) = wavecrab_service::check_instance(&args.common.instance) {
        return Ok(code);
    }
    if args.flush_ms == 0 || args.flush_ms > 10_000 {
        return usage(format!("--flush-ms must be from 1 to 10000, got {}", args.flush_ms));
    }
    let (scenario_toml, mut scenario_name) = match &args.scenario {
        Some(p) => {
            let text = match std::fs::read_to_string(p) {
                Ok(t) => t,
                Err(e) => return usage(format!("{}: cannot read the scenario: {e}", p.display())),
            };
            match wavecrab_scenario::Scenario::from_toml_str(&text, &p.display().to_string()) {
                Ok(s) => (text, s.name),
                Err(e) => return usage(e.to_string()),
            }
        }
        None => (String::new(), String::new()),
    };
    if let Some(n) = &args.scenario_name {
        scenario_name = n.clone();
    }
    let processes: BTreeMap<String, Vec<String>> = match &args.settings {
        Some(p) => {
            let text = match std::fs::read_to_string(p) {
                Ok(t) => t,
                Err(e) => return usage(format!("{}: cannot read the settings: {e}", p.display())),
            };
            match serde_json::from_str(&text) {
                Ok(v) => v,
                Err(e) => {
                    return usage(format!(
                        "{}:{}:{}: settings must be a JSON object of string arrays: {e}",
                        p.display(),
                        e.line(),
                        e.column()
                    ))
                }
            }
        }
        None => BTreeMap::new(),
    };
    let header = Header {
        format: wavecrab_recording::FORMAT.into(),
        format_version: wavecrab_recording::FORMAT_VERSION,
        software_version: env!("CARGO_PKG_VERSION").into(),
        protocol_version: VERSION,
        instance: args.common.instance.clone(),
        scenario_name,
        scenario_file: args.scenario.as_ref().map(|p| p.display().to_string()).unwrap_or_default(),
        scenario_toml,
        processes,
        fingerprint: wavecrab_rt::fingerprint(),
        started_ns: wall_ns(),
        part: 0,
    };
    let rotation = Rotation {
        max_bytes: args.rotate_mib.saturating_mul(1 << 20),
        max_duration: (args.rotate_s > 0).then(|| Duration::from_secs(args.rotate_s)),
    };
    // A recording is never overwritten: a restarted logger (systemd restarts it with the same
    // --record) writes beside the earlier file.
    let record = wavecrab_recording::free_path(&args.record);
    if record != args.record {
        tracing::info!("{} exists: recording to {} instead", args.record.display(), record.display());
    }
    let wavecrab_service::Started { stop, stack } = wavecrab_service::open(&args.common.instance, "logger")?;
    let setpoints = stack.subscriber::<Setpoints>(Topic::Setpoints)?;
    let feedback = stack.polled_subscriber::<Feedback>(Topic::Feedback)?;
    let contacts = stack.polled_subscriber::<ContactBatch>(Topic::Contacts)?;
    let events = stack.polled_subscriber::<GaitEvent>(Topic::GaitEvents)?;
    let healths = stack.polled_subscriber::<Health>(Topic::Health)?;
    let configs = stack.polled_subscriber::<CoordinatorConfig>(Topic::Config)?;
    let health_pub = stack.publisher::<Health>(Topic::Health)?;
    // The relays to observers: they read the stack here, never from a control loop.
    let relay_setpoints = stack.relay::<Setpoints>(Topic::Setpoints)?;
    let relay_feedback = stack.relay::<Feedback>(Topic::Feedback)?;
    let relay_contacts = stack.relay::<ContactBatch>(Topic::Contacts)?;
    let relay_events = stack.relay::<GaitEvent>(Topic::GaitEvents)?;
    let relay_health = stack.relay::<Health>(Topic::Health)?;
    let relay_config = stack.relay::<CoordinatorConfig>(Topic::Config)?;
    let mut rec = Recorder {
        out: Writer::create(&record, header, rotation)?,
        counts: BTreeMap::new(),
        drops: Drops::default(),
        last_seq: BTreeMap::new(),
        last_tick: 0,
        relay_failed: false,
        relay_all: false,
    };
    rec.out.fsync_every_flush(args.fsync)?;
    // Every channel is in the recording from the start, even one that never sees a sample.
    rec.out.declare::<Setpoints>(Topic::Setpoints.name())?;
    rec.out.declare::<Feedback>(Topic::Feedback.name())?;
    rec.out.declare::<ContactBatch>(Topic::Contacts.name())?;
    rec.out.declare::<GaitEvent>(Topic::GaitEvents.name())?;
    rec.out.declare::<Health>(Topic::Health.name())?;
    rec.out.declare::<CoordinatorConfig>(Topic::Config.name())?;
    rec.out.declare::<Drops>(DROPS_TOPIC)?;
    let mut health = Health { version: VERSION, process: process::LOGGER, state: state::RUNNING, ..Health::default() };
    let flush_every = Duration::from_millis(args.flush_ms);
    let mut last_flush = Instant::now();
    let mut last_health = Instant::now() - Duration::from_secs(1);
    let mut last_drops = Instant::now();
    let mut draining_since: Option<Instant> = None;
    let mut iterations = 0u64;
    let mut relay_warned = false;
    let mut reported_tick = 0u64;
    let mut last_reconnect = Instant::now() - Duration::from_secs(1);
    let heartbeat = wavecrab_rt::supervisor::Heartbeat::new();
    let supervisor = wavecrab_rt::supervisor::spawn(heartbeat.clone(), stop.clone(), |_| "recording", |_| true)?;
    heartbeat.ready();
    loop {
        heartbeat.beat();
        iterations += 1;
        if iterations == 100 {
            wavecrab_rt::alloc_count::start_counting_this_thread();
        }
        if wavecrab_rt::terminated(&stop) && draining_since.is_none() {
            draining_since = Some(Instant::now());
        }
        // Observers that joined are connected here, counted apart from the recording's
        // allocations (as a control loop's housekeeping is).
        if last_reconnect.elapsed() >= Duration::from_millis(10) {
            last_reconnect = Instant::now();
            let relays: [&dyn Port; 6] =
                [&relay_setpoints, &relay_feedback, &relay_contacts, &relay_events, &relay_health, &relay_config];
            if wavecrab_messages::ipc::reconnect(&relays).is_err() {
                rec.relay_failed = true;
            }
        }
        let mut n = 0;
        n += rec.drain(Topic::Setpoints, &setpoints, &relay_setpoints, |s| {
            meta(s.publish_mono_ns, s.tick, s.run_id, s.tick)
        })?;
        n += rec.drain(Topic::Feedback, &feedback, &relay_feedback, |s| {
            meta(s.publish_mono_ns, s.tick, s.source_id, s.seq)
        })?;
        n += rec.drain(Topic::Contacts, &contacts, &relay_contacts, |s| {
            meta(s.publish_mono_ns, s.tick, s.source_id, s.seq)
        })?;
        n +=
            rec.drain(Topic::GaitEvents, &events, &relay_events, |s| meta(s.publish_mono_ns, s.seq, s.run_id, s.seq))?;
        n += rec.drain(Topic::Health, &healths, &relay_health, |s| unsequenced(s.publish_mono_ns))?;
        let lockstep = std::cell::Cell::new(None);
        n += rec.drain(Topic::Config, &configs, &relay_config, |s| {
            lockstep.set(Some(s.lockstep != 0));
            unsequenced(s.publish_mono_ns)
        })?;
        rec.relay_all = lockstep.get().unwrap_or(rec.relay_all);
        if rec.relay_failed && !relay_warned {
            tracing::warn!(
                "relaying to observers failed: top, run's summary and telemetry miss samples (the recording does not)"
            );
            relay_warned = true;
        }
        if last_drops.elapsed() >= Duration::from_secs(1) {
            rec.write_drops()?;
            last_drops = Instant::now();
        }
        if last_flush.elapsed() >= flush_every {
            rec.out.flush()?;
            last_flush = Instant::now();
        }
        // Every 100 ms, and every 512 ticks recorded: a lockstep coordinator keeps within
        // reach of this figure (it never outruns the recording).
        if last_health.elapsed() >= Duration::from_millis(100) || rec.last_tick >= reported_tick + 512 {
            reported_tick = rec.last_tick;
            health.dropped = rec.drops.total;
            health.iterations = rec.counts.values().sum();
            health.loop_allocations = wavecrab_rt::alloc_count::allocations();
            health.tick = rec.last_tick;
            // Observers see the logger's own health too (it does not read it back in time).
            let sent = health_pub.send_stamped(&health)?;
            rec.relay_failed |= relay_health.forward(&sent).is_err();
            last_health = Instant::now();
        }
        if let Some(since) = draining_since {
            // Take what is still in the buffers, then stop.
            if n == 0 || since.elapsed() > Duration::from_secs(2) {
                break;
            }
            continue;
        }
        if n == 0 {
            setpoints.wait(Duration::from_millis(5))?;
        } else if n < BATCH {
            // A few samples came: let more gather before the next drain. Every drain costs a
            // receive and a relay check per topic whatever it finds, so small drains are what
            // makes a logger fall behind a lockstep walk; 1 ms is a quarter of the buffer's
            // depth at the fastest lockstep rates.
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    rec.write_drops()?;
    let files = rec.out.finish()?;
    let total: u64 = rec.counts.values().sum();
    let lost = rec.drops.total;
    let names: Vec<String> = files.iter().map(|f| f.display().to_string()).collect();
    tracing::info!("wrote {total} samples to {}, {lost} dropped", names.join(", "));
    // The last health carries the final figures (the periodic one may be 100 ms old).
    health.state = state::STOPPING;
    health.dropped = lost;
    health.tick = rec.last_tick;
    health.iterations = total;
    if let Ok(sent) = health_pub.send_stamped(&health) {
        let _ = relay_health.forward(&sent);
    }
    let _ = supervisor.join();
    Ok(ExitCode::SUCCESS)
}
