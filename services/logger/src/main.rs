//! wavecrab-logger: records every topic of a stack to a JSON-lines file.
//!
//! Format (one JSON object per line):
//! - first line: `{"format": "wavecrab-jsonl", "version": 1, "instance": ..., "scenario": ...}`
//! - then one line per sample: `{"topic": "setpoints"|"feedback"|"contacts"|"gait_events"|"health",
//!   "rx_ns": <monotonic receive time>, "sample": {<the payload's fields>}}`
//! - last line: `{"end": true, "counts": {topic: n}, "dropped": {topic: n}}`
//!
//! The logger reads with iceoryx2's safe overflow: a slow logger loses the oldest samples, it
//! never blocks a publisher. Samples lost that way are found from the tick sequence of the
//! per-tick topics and reported in the last line and on the health topic.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use clap::Parser;
use serde::Serialize;
use wavecrab_messages::ipc::{Stack, Sub};
use wavecrab_messages::{process, state, ContactBatch, Feedback, GaitEvent, Health, Setpoints, Topic, VERSION};

#[derive(Parser, Debug)]
#[command(name = "wavecrab-logger", version, about = "Records every topic of a wavecrab stack")]
struct Args {
    /// Stack instance.
    #[arg(long, default_value = "default")]
    instance: String,
    /// Recording to write (JSON lines).
    #[arg(long)]
    record: PathBuf,
    /// Scenario name for the header.
    #[arg(long, default_value = "")]
    scenario_name: String,
}

#[derive(Serialize)]
struct Line<'a, T: Serialize> {
    topic: &'a str,
    rx_ns: u64,
    sample: &'a T,
}

fn main() -> ExitCode {
    let args = Args::parse();
    wavecrab_rt::init_diagnostics();
    match run(args) {
        Ok(c) => c,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}

struct Recorder {
    out: BufWriter<File>,
    counts: BTreeMap<&'static str, u64>,
    dropped: BTreeMap<&'static str, u64>,
    last_tick: BTreeMap<&'static str, u64>,
}

impl Recorder {
    fn write<T: Serialize>(&mut self, topic: Topic, sample: &T, tick: Option<u64>) -> anyhow::Result<()> {
        let name = topic.name();
        if let Some(t) = tick {
            let last = self.last_tick.entry(name).or_insert(0);
            if t <= *last {
                return Ok(()); // a re-sent tick
            }
            if *last != 0 && t > *last + 1 {
                *self.dropped.entry(name).or_insert(0) += t - *last - 1;
            }
            *last = t;
        }
        serde_json::to_writer(
            &mut self.out,
            &Line {
                topic: name,
                rx_ns: wavecrab_rt::now_ns(),
                sample,
            },
        )?;
        self.out.write_all(b"\n")?;
        *self.counts.entry(name).or_insert(0) += 1;
        Ok(())
    }

    fn drain<T: std::fmt::Debug + Copy + Default + Serialize + iceoryx2::prelude::ZeroCopySend + 'static>(
        &mut self,
        topic: Topic,
        sub: &Sub<T>,
        tick: impl Fn(&T) -> Option<u64>,
    ) -> anyhow::Result<usize> {
        let mut n = 0;
        while let Some(s) = sub.try_recv()? {
            self.write(topic, &s, tick(&s))?;
            n += 1;
        }
        Ok(n)
    }
}

fn run(args: Args) -> anyhow::Result<ExitCode> {
    if let Err(e) = wavecrab_messages::check_instance(&args.instance) {
        eprintln!("--instance: {e}");
        return Ok(ExitCode::from(2));
    }
    if let Some(dir) = args.record.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("{}: cannot create: {e}", dir.display()))?;
    }
    let file =
        File::create(&args.record).map_err(|e| anyhow::anyhow!("{}: cannot create: {e}", args.record.display()))?;
    let stop = wavecrab_rt::termination_flag()?;
    let stack = Stack::open(&args.instance, "logger")?;
    let setpoints = stack.subscriber::<Setpoints>(Topic::Setpoints)?;
    let feedback = stack.polled_subscriber::<Feedback>(Topic::Feedback)?;
    let contacts = stack.polled_subscriber::<ContactBatch>(Topic::Contacts)?;
    let events = stack.polled_subscriber::<GaitEvent>(Topic::GaitEvents)?;
    let healths = stack.polled_subscriber::<Health>(Topic::Health)?;
    let health_pub = stack.publisher::<Health>(Topic::Health)?;
    let mut rec = Recorder {
        out: BufWriter::with_capacity(1 << 20, file),
        counts: BTreeMap::new(),
        dropped: BTreeMap::new(),
        last_tick: BTreeMap::new(),
    };
    serde_json::to_writer(
        &mut rec.out,
        &serde_json::json!({"format": "wavecrab-jsonl", "version": VERSION, "instance": args.instance, "scenario": args.scenario_name}),
    )?;
    rec.out.write_all(b"\n")?;
    let mut health = Health {
        version: VERSION,
        process: process::LOGGER,
        state: state::RUNNING,
        ..Health::default()
    };
    let mut last_flush = Instant::now();
    let mut last_health = Instant::now() - Duration::from_secs(1);
    let mut draining_since: Option<Instant> = None;
    loop {
        if wavecrab_rt::terminated(&stop) && draining_since.is_none() {
            draining_since = Some(Instant::now());
        }
        let mut n = 0;
        n += rec.drain(Topic::Setpoints, &setpoints, |s| Some(s.tick))?;
        n += rec.drain(Topic::Feedback, &feedback, |s| Some(s.tick))?;
        n += rec.drain(Topic::Contacts, &contacts, |s| Some(s.tick))?;
        n += rec.drain(Topic::GaitEvents, &events, |_| None)?;
        n += rec.drain(Topic::Health, &healths, |_| None)?;
        if last_flush.elapsed() >= Duration::from_millis(100) {
            rec.out.flush()?;
            last_flush = Instant::now();
        }
        if last_health.elapsed() >= Duration::from_millis(100) {
            health.dropped = rec.dropped.values().sum();
            health.iterations = rec.counts.values().sum();
            health.tick = rec.last_tick.get("setpoints").copied().unwrap_or(0);
            health_pub.send(&health)?;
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
        }
    }
    serde_json::to_writer(
        &mut rec.out,
        &serde_json::json!({"end": true, "counts": rec.counts, "dropped": rec.dropped}),
    )?;
    rec.out.write_all(b"\n")?;
    rec.out.flush()?;
    let total: u64 = rec.counts.values().sum();
    let lost: u64 = rec.dropped.values().sum();
    tracing::info!("wrote {total} samples to {}, {lost} dropped", args.record.display());
    health.state = state::STOPPING;
    health.dropped = lost;
    let _ = health_pub.send(&health);
    Ok(ExitCode::SUCCESS)
}
