//! wavecrab-coordinator: the gait engine in a fixed-rate real-time loop (or in lockstep),
//! publishing leg setpoints over iceoryx2.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use clap::Parser;
use wavecrab_gait::{ContactReport, Engine, GaitParams};
use wavecrab_messages::ipc::Stack;
use wavecrab_messages::{
    command_kind, process, state, Command, CommandReply, ContactBatch, CoordinatorConfig, Feedback, GaitEvent, Health,
    Setpoints, Topic, MAX_LEGS, VERSION,
};
use wavecrab_rt::{alloc_count, FixedRate, RtRequest};
use wavecrab_sim::Scenario;

#[global_allocator]
static ALLOC: wavecrab_rt::alloc_count::Counting = wavecrab_rt::alloc_count::Counting;

#[derive(Parser, Debug)]
#[command(
    name = "wavecrab-coordinator",
    version,
    about = "Runs the gait engine and publishes leg setpoints"
)]
struct Args {
    /// Scenario or configuration file with the `[gait]` table.
    #[arg(long)]
    scenario: PathBuf,
    /// Stack instance: separates the iceoryx2 services of stacks on one machine.
    #[arg(long, default_value = "default")]
    instance: String,
    /// Loop rate, Hz.
    #[arg(long, default_value_t = 500.0)]
    tick_hz: f64,
    /// Advance one tick per exchanged message instead of by the wall clock.
    #[arg(long)]
    lockstep: bool,
    /// Run gait and plant this many times faster than the wall clock (same tick rate).
    #[arg(long, default_value_t = 1.0)]
    time_scale: f64,
    /// Ticks by which contact reports may arrive late and still be applied exactly (default:
    /// 4 ticks of debounce and handling plus 2 ms of wall-clock delivery at this rate and
    /// time scale).
    #[arg(long)]
    contact_latency_ticks: Option<u32>,
    /// Stop after this many ticks (0: run until terminated).
    #[arg(long, default_value_t = 0)]
    max_ticks: u64,
    /// SCHED_FIFO priority of the loop (0: do not ask).
    #[arg(long, default_value_t = 80)]
    priority: i32,
    /// CPU to pin the loop to.
    #[arg(long)]
    cpu: Option<usize>,
    /// Do not lock memory.
    #[arg(long)]
    no_mlock: bool,
    /// Refuse to start unless every real-time request was granted.
    #[arg(long)]
    require_rt: bool,
}

fn main() -> ExitCode {
    let args = Args::parse();
    wavecrab_rt::init_diagnostics();
    match run(args) {
        Ok(code) => code,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}

fn usage(msg: String) -> anyhow::Result<ExitCode> {
    eprintln!("{msg}");
    Ok(ExitCode::from(2))
}

/// A command the loop applies (validated already).
#[derive(Debug, Clone, Copy)]
enum Apply {
    Start,
    Stop,
    Speed(f64),
}

fn run(args: Args) -> anyhow::Result<ExitCode> {
    let scenario = match Scenario::load(&args.scenario) {
        Ok(s) => s,
        Err(e) => return usage(e),
    };
    if !(args.tick_hz.is_finite() && (10.0..=20_000.0).contains(&args.tick_hz)) {
        return usage(format!("--tick-hz must be from 10 to 20000, got {}", args.tick_hz));
    }
    if !(args.time_scale.is_finite() && args.time_scale > 0.0 && args.time_scale <= 1000.0) {
        return usage(format!(
            "--time-scale must be above 0 and at most 1000, got {}",
            args.time_scale
        ));
    }
    if let Err(e) = wavecrab_messages::check_instance(&args.instance) {
        return usage(format!("--instance: {e}"));
    }
    let params = scenario.params;
    let stop = wavecrab_rt::termination_flag()?;
    let stack = Stack::open(&args.instance, "coordinator")?;
    let setpoints_pub = stack.publisher::<Setpoints>(Topic::Setpoints)?;
    let events_pub = stack.publisher::<GaitEvent>(Topic::GaitEvents)?;
    let health_pub = stack.publisher::<Health>(Topic::Health)?;
    let config_pub = stack.publisher::<CoordinatorConfig>(Topic::Config)?;
    // Polled, not woken: iceoryx2 0.9.3's listener waits allocate, and the loop must not.
    let contacts_sub = stack.polled_subscriber::<ContactBatch>(Topic::Contacts)?;
    let feedback_sub = stack.polled_subscriber::<Feedback>(Topic::Feedback)?;
    let health_sub = stack.subscriber::<Health>(Topic::Health)?;

    // Operator commands: a non-real-time thread owns the request-response server, checks
    // each request against the paper's constraints, answers it, and hands valid ones to the
    // loop through a preallocated channel.
    let (cmd_tx, cmd_rx) = crossbeam_channel::bounded::<Apply>(16);
    let instance = args.instance.clone();
    let stop_cmd = stop.clone();
    let commands = std::thread::Builder::new().name("commands".into()).spawn(move || {
        if let Err(e) = serve_commands(&instance, params, cmd_tx, &stop_cmd) {
            tracing::error!("command service stopped: {e}");
        }
    })?;

    // Wait until the servo bridge and the contact monitor are up: their first samples would
    // otherwise be lost and the first ticks walk blind.
    let started = Instant::now();
    let (mut bridge, mut monitor) = (false, false);
    while !(bridge && monitor) {
        if wavecrab_rt::terminated(&stop) {
            return Ok(ExitCode::SUCCESS);
        }
        if started.elapsed() > Duration::from_secs(30) {
            anyhow::bail!(
                "no health from the {} after 30 s on instance `{}`: start it first (or use `wavecrab run`)",
                if bridge { "contact monitor" } else { "servo bridge" },
                args.instance
            );
        }
        health_sub.wait(Duration::from_millis(100))?;
        while let Some(h) = health_sub.try_recv()? {
            bridge |= h.process == process::SERVO_BRIDGE;
            monitor |= h.process == process::CONTACT_MONITOR;
        }
    }

    drop(health_sub);
    let rt = wavecrab_rt::preflight(&RtRequest {
        fifo_priority: (args.priority > 0).then_some(args.priority),
        cpu: args.cpu,
        lock_memory: !args.no_mlock,
        prefault_stack_bytes: 256 * 1024,
    });
    tracing::info!("real time: {rt}");
    if args.require_rt && !rt.all_granted() {
        tracing::error!("--require-rt: {}", rt.refused().join("; "));
        return Ok(ExitCode::from(2));
    }

    let latency = args
        .contact_latency_ticks
        .unwrap_or_else(|| 4 + (0.002 * args.tick_hz * args.time_scale).ceil() as u32);
    if latency > wavecrab_gait::engine::MAX_LATENCY_TICKS {
        return usage(format!(
            "--contact-latency-ticks: {latency} exceeds the engine's window of {} ticks",
            wavecrab_gait::engine::MAX_LATENCY_TICKS
        ));
    }
    tracing::info!("contact reports are applied exactly up to {latency} ticks late");
    let mut engine = Engine::new(params, args.tick_hz, latency);
    let config = CoordinatorConfig {
        version: VERSION,
        legs: params.legs as u32,
        tick_hz: args.tick_hz,
        time_scale: if args.lockstep { 0.0 } else { args.time_scale },
        contact_latency_ticks: latency,
        lockstep: args.lockstep as u8,
        publish_ns: 0,
    };
    config_pub.send(&config)?;
    let config_every = (args.tick_hz.round() as u64).max(1);
    let mut event_seq: u64 = 0;
    let mut rate = FixedRate::new(args.tick_hz * args.time_scale);
    let mut health = Health {
        version: VERSION,
        process: process::COORDINATOR,
        state: state::RUNNING,
        rt_granted: rt.all_granted() as u8,
        ..Health::default()
    };
    let health_every = ((args.tick_hz / 10.0).round() as u64).max(1);
    let mut inputs = [ContactReport {
        leg: 1,
        t_s: 0.0,
        pos_mm: Default::default(),
    }; 64];
    let mut last_batch: u64 = 0;
    let mut dropped: u64 = 0;

    // Allocations are counted from the end of a short warm-up (first samples on fresh
    // connections map shared memory); from then on the loop must not allocate.
    let warmup_ticks = ((args.tick_hz * 0.1) as u64).max(10);
    let mut tick: u64 = 0;
    let mut last_sent = Setpoints::from_output(engine.output());
    let result = loop {
        if wavecrab_rt::terminated(&stop) || (args.max_ticks > 0 && tick >= args.max_ticks) {
            break Ok(());
        }
        let mut n = 0;
        if args.lockstep {
            // Tick k needs the contact monitor's batch for tick k-1.
            let mut waited = 0u32;
            loop {
                drain(&contacts_sub, &mut inputs, &mut n, &mut last_batch, &mut dropped)?;
                if tick == 0 || last_batch >= tick || wavecrab_rt::terminated(&stop) {
                    break;
                }
                wavecrab_rt::sleep_until_ns(wavecrab_rt::now_ns() + 20_000);
                waited += 1;
                if last_batch == 0 && waited.is_multiple_of(10_000) {
                    // Nothing has come back yet: the servo bridge may have joined after the
                    // first setpoints went out, so send them again (the bridge ignores a
                    // re-sent tick). Once batches flow, every sample arrives (lockstep keeps
                    // one in flight), and a slow monitor is just waited for.
                    setpoints_pub.send(&last_sent)?;
                }
                if waited > 1_500_000 {
                    break;
                }
            }
            if tick > 0 && last_batch < tick && !wavecrab_rt::terminated(&stop) {
                break Err(anyhow::anyhow!(
                    "lockstep: no contact batch for tick {tick} within 30 s: is the contact monitor running on instance `{}`?",
                    args.instance
                ));
            }
        } else {
            rate.wait();
            drain(&contacts_sub, &mut inputs, &mut n, &mut last_batch, &mut dropped)?;
        }
        while let Ok(Some(_)) = feedback_sub.try_recv() {}
        // What the engine is given this tick is recorded with its setpoints (for replay).
        let mut applied = ([0u8; 4], [0.0f64; 4]);
        let mut n_applied = 0;
        while n_applied < applied.0.len() {
            let Ok(cmd) = cmd_rx.try_recv() else { break };
            let (kind, value) = match cmd {
                Apply::Start => {
                    engine.request_start();
                    (command_kind::START, 0.0)
                }
                Apply::Stop => {
                    engine.request_stop();
                    (command_kind::STOP, 0.0)
                }
                Apply::Speed(v) => {
                    let _ = engine.request_speed(v);
                    (command_kind::SET_SPEED, v)
                }
            };
            applied.0[n_applied] = kind;
            applied.1[n_applied] = value;
            n_applied += 1;
        }
        if tick == warmup_ticks {
            alloc_count::start_counting_this_thread();
        }
        let out = engine.step(&inputs[..n]);
        tick = out.tick;
        let mut sp = Setpoints::from_output(out);
        sp.contacts_through_tick = last_batch;
        sp.commands_applied = applied.0;
        sp.command_values = applied.1;
        setpoints_pub.send(&sp)?;
        last_sent = sp;
        for e in out.events.as_slice() {
            event_seq += 1;
            let mut m = GaitEvent::from_event(tick, e);
            m.seq = event_seq;
            events_pub.send(&m)?;
        }
        if tick.is_multiple_of(config_every) {
            config_pub.send(&config)?;
        }
        if tick.is_multiple_of(health_every) {
            let p = rate.lateness.percentiles();
            health.tick = tick;
            health.iterations = tick;
            health.deadline_misses = rate.lateness.deadline_misses;
            health.lateness_p50_ns = p.p50_ns;
            health.lateness_p99_ns = p.p99_ns;
            health.lateness_p999_ns = p.p999_ns;
            health.lateness_max_ns = p.max_ns;
            health.dropped = dropped;
            health.loop_allocations = alloc_count::allocations();
            health.state = if engine.output().mode == wavecrab_gait::GaitMode::Halted {
                state::HOLDING
            } else {
                state::RUNNING
            };
            health_pub.send(&health)?;
        }
    };
    alloc_count::stop_counting();
    let allocs = alloc_count::allocations();
    let p = rate.lateness.percentiles();
    // A last health sample, so the front door sees the final figures.
    health.state = state::STOPPING;
    health.tick = tick;
    health.deadline_misses = rate.lateness.deadline_misses;
    health.lateness_p50_ns = p.p50_ns;
    health.lateness_p99_ns = p.p99_ns;
    health.lateness_p999_ns = p.p999_ns;
    health.lateness_max_ns = p.max_ns;
    health.loop_allocations = allocs;
    let _ = health_pub.send(&health);
    tracing::info!(
        "stopped at tick {tick}: {} deadline misses, lateness p50 {} us p99 {} us max {} us, {allocs} heap allocations in the loop after warm-up, {dropped} invalid samples",
        rate.lateness.deadline_misses,
        p.p50_ns / 1000,
        p.p99_ns / 1000,
        p.max_ns / 1000
    );
    // Let the command thread drop its node and service before the process ends.
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let _ = commands.join();
    result.map(|_| ExitCode::SUCCESS)
}

fn drain(
    sub: &wavecrab_messages::ipc::Sub<ContactBatch>,
    inputs: &mut [ContactReport; 64],
    n: &mut usize,
    last_batch: &mut u64,
    dropped: &mut u64,
) -> Result<(), wavecrab_messages::ipc::IpcError> {
    while let Some(b) = sub.try_recv()? {
        if b.version != VERSION {
            *dropped += 1;
            continue;
        }
        *last_batch = (*last_batch).max(b.tick);
        let mut buf = [ContactReport {
            leg: 1,
            t_s: 0.0,
            pos_mm: Default::default(),
        }; MAX_LEGS];
        let k = b.touchdowns(&mut buf);
        for c in &buf[..k] {
            if *n < inputs.len() {
                inputs[*n] = *c;
                *n += 1;
            } else {
                *dropped += 1;
            }
        }
    }
    Ok(())
}

fn serve_commands(
    instance: &str,
    params: GaitParams,
    tx: crossbeam_channel::Sender<Apply>,
    stop: &std::sync::atomic::AtomicBool,
) -> anyhow::Result<()> {
    use iceoryx2::prelude::*;
    let stack = Stack::open(instance, "coordinator-commands")?;
    let name = Topic::Commands.service(instance);
    let sn: ServiceName = name.as_str().try_into().map_err(|e| anyhow::anyhow!("{name}: {e:?}"))?;
    // Clients probing for the service while it is being created can make one attempt fail:
    // retry for a few seconds before giving up.
    let mut attempt = 0;
    let service = loop {
        match stack
            .node()
            .service_builder(&sn)
            .request_response::<Command, CommandReply>()
            .open_or_create()
        {
            Ok(s) => break s,
            Err(e) if attempt < 50 && !wavecrab_rt::terminated(stop) => {
                tracing::debug!("iceoryx2 service `{name}`: {e:?}, retrying");
                attempt += 1;
                std::thread::sleep(Duration::from_millis(100));
            }
            Err(e) => anyhow::bail!("iceoryx2 service `{name}`: {e:?}"),
        }
    };
    let server = service
        .server_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("iceoryx2 service `{name}`: {e:?}"))?;
    while !wavecrab_rt::terminated(stop) {
        std::thread::sleep(Duration::from_millis(10));
        while let Some(req) = server.receive().map_err(|e| anyhow::anyhow!("{name}: {e:?}"))? {
            let c = *req.payload();
            let reply = if c.version != VERSION {
                CommandReply::new(false, &format!("protocol version {} != {VERSION}", c.version))
            } else {
                match c.kind {
                    command_kind::START => send(&tx, Apply::Start, "start: resuming at the current tick"),
                    command_kind::STOP => send(&tx, Apply::Stop, "stop: holding at the next four-leg stance"),
                    command_kind::SET_SPEED => match params.check_speed(c.value) {
                        Err(e) => CommandReply::new(false, &e.to_string()),
                        Ok(()) => send(&tx, Apply::Speed(c.value), &format!("speed {} mm/s from the next cycle boundary", c.value)),
                    },
                    command_kind::SET_CRAB_ANGLE => CommandReply::new(
                        false,
                        "changing the crab angle while running is not supported yet: restart the coordinator with the new crab-angle-deg",
                    ),
                    k => CommandReply::new(false, &format!("unknown command kind {k}")),
                }
            };
            req.send_copy(reply)
                .map_err(|e| anyhow::anyhow!("{name}: reply failed: {e:?}"))?;
        }
    }
    Ok(())
}

fn send(tx: &crossbeam_channel::Sender<Apply>, a: Apply, ok: &str) -> CommandReply {
    match tx.try_send(a) {
        Ok(()) => CommandReply::new(true, ok),
        Err(_) => CommandReply::new(false, "the loop has too many commands pending; try again"),
    }
}
