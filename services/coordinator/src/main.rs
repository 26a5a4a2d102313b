//! wavecrab-coordinator: the gait engine in a fixed-rate real-time loop (or in lockstep),
//! publishing leg setpoints over iceoryx2.

use clap::Parser;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use wavecrab_gait::{ContactReport, Vec3, Walk};
use wavecrab_messages::ipc::Stack;
use wavecrab_messages::ipc::{reconnect, Port};
use wavecrab_messages::{
    command_kind, process, reason, state, ContactBatch, CoordinatorConfig, Feedback, GaitEvent, Health, Setpoints,
    Topic, MAX_LEGS, VERSION,
};
use wavecrab_rt::{alloc_count, FixedRate};
use wavecrab_scenario::Scenario;

#[global_allocator]
static ALLOC: wavecrab_rt::alloc_count::Counting = wavecrab_rt::alloc_count::Counting;

/// Runs the gait engine and publishes leg setpoints.
#[derive(Parser, Debug)]
#[command(name = "wavecrab-coordinator", version)]
struct Args {
    /// Scenario or configuration file with the `[gait]` table.
    #[arg(long)]
    scenario: PathBuf,
    #[command(flatten)]
    common: wavecrab_service::Common,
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
    /// what the sensors need to confirm a touch-down, from the servo bridge's feedback delay
    /// and period and the contact monitor's debounce, plus 2 ticks of handling and, in real
    /// time, 20 ms of wall-clock delivery at this rate and time scale).
    #[arg(long)]
    contact_latency_ticks: Option<u32>,
    /// A touch-down reported within this descent of a transfer's planned end is on time, mm
    /// (default: the larger of the scenario's `gait.touchdown-tolerance-mm` and what the
    /// servo bridge's sensors call for).
    #[arg(long)]
    landing_tolerance_mm: Option<f64>,
    /// End the walk by itself once the gait time passes this many cycles (or the gait
    /// halts), after the ticks that make its last events final: a run that ends at the same
    /// tick every time.
    #[arg(long)]
    end_cycles: Option<f64>,
    /// End the walk by itself at this time, s (as --end-cycles).
    #[arg(long)]
    end_time_s: Option<f64>,
    /// Stop after this many ticks (0: run until terminated).
    #[arg(long, default_value_t = 0)]
    max_ticks: u64,
    /// Test aid: report the setpoints publish of this tick as failed (0: never).
    #[arg(long, default_value_t = 0, hide = true)]
    fault_ipc_after: u64,
    #[command(flatten)]
    rt: wavecrab_service::RtArgs,
    /// With no feedback answered by the contact monitor for this many periods, stop the
    /// gait at the next four-leg stance and hold; walk on when it returns (0: off; lockstep
    /// runs wait instead). Never shorter than 100 ms of wall clock.
    #[arg(long, default_value_t = 100)]
    feedback_timeout_periods: u64,
    /// How long to wait for the servo bridge's report of where the feet are, ms.
    #[arg(long, default_value_t = 3000)]
    start_timeout_ms: u64,
    /// A foot bears load above this contact force, N (for the start pose).
    #[arg(long, default_value_t = 20.0)]
    force_threshold_n: f64,
    /// In real time: sleep only to this many microseconds before each tick's deadline, then
    /// spin on the clock to it (absorbs the timer's wake-up lateness at the cost of that CPU;
    /// at most half the period; 0: off).
    #[arg(long, default_value_t = 0)]
    spin_us: u64,
    /// In real time: put each tick's deadline this many microseconds into a period of the
    /// monotonic clock (ticks fall on multiples of the period plus this), so that the loop's
    /// phase to the machine's other fixed-rate work (the kernel's tick, a bus cycle) is chosen
    /// rather than set by when the coordinator started; less than one period (default: the
    /// first tick one period after the start).
    #[arg(long)]
    tick_phase_us: Option<u64>,
}

fn main() -> ExitCode {
    wavecrab_service::main("coordinator", run)
}

/// Wall-clock allowance for a contact report's way from the bridge through the monitor, s.
const DELIVERY_S: f64 = 0.02;

/// Wall clock for which the servo bridge may hold the legs against this run's setpoints
/// (they do not start from its held pose) before the coordinator ends with an error, s: a
/// new run then starts from the measured pose (systemd restarts it). A bridge that held for
/// a moment takes the run back at once when the walk has not moved on.
const REFUSED_EXIT_S: f64 = 1.0;

use wavecrab_service::usage;

mod pacer;
use pacer::{Pacer, FRONT_DOOR_LEAD, LOGGER_LEAD};

mod commands;
use commands::{serve_commands, Apply, BridgeWatch};

fn run(args: Args) -> anyhow::Result<ExitCode> {
    let scenario = match Scenario::load(&args.scenario) {
        Ok(s) => s,
        Err(e) => return usage(e),
    };
    if !(args.tick_hz.is_finite() && (10.0..=20_000.0).contains(&args.tick_hz)) {
        return usage(format!("--tick-hz must be from 10 to 20000, got {}", args.tick_hz));
    }
    if !(args.time_scale.is_finite() && args.time_scale > 0.0 && args.time_scale <= 1000.0) {
        return usage(format!("--time-scale must be above 0 and at most 1000, got {}", args.time_scale));
    }
    if let Err(code) = wavecrab_service::check_instance(&args.common.instance) {
        return Ok(code);
    }
    let mut params = scenario.params;
    if let Some(t) = args.landing_tolerance_mm {
        if !(wavecrab_gait::sensor::MIN_TOLERANCE_MM..=50.0).contains(&t) {
            return usage(format!(
                "--landing-tolerance-mm must be from {} to 50 mm, got {t}",
                wavecrab_gait::sensor::MIN_TOLERANCE_MM
            ));
        }
    }
    for (flag, v) in [("--end-cycles", args.end_cycles), ("--end-time-s", args.end_time_s)] {
        if v.is_some_and(|v| !(v.is_finite() && v > 0.0)) {
            return usage(format!("{flag} must be a positive number, got {}", v.unwrap_or_default()));
        }
    }
    let period_us = 1e6 / (args.tick_hz * args.time_scale);
    if let Some(phase) = args.tick_phase_us.filter(|&p| p as f64 >= period_us) {
        return usage(format!(
            "--tick-phase-us must be less than the period ({period_us:.0} us at {} Hz), got {phase}",
            args.tick_hz * args.time_scale
        ));
    }
    let wavecrab_service::Started { stop, stack } = wavecrab_service::open(&args.common.instance, "coordinator")?;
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
    let instance = args.common.instance.clone();
    let stop_cmd = stop.clone();
    let bridge_watch = std::sync::Arc::new(BridgeWatch::default());
    let watch_cmd = bridge_watch.clone();
    let commands = wavecrab_rt::spawn_housekeeping("commands", move || {
        if let Err(e) = serve_commands(&instance, params, cmd_tx, &stop_cmd, &watch_cmd) {
            tracing::error!("command service stopped: {e}");
        }
    })?;

    // Wait until the servo bridge and the contact monitor are up: their first samples would
    // otherwise be lost and the first ticks walk blind.
    let started = Instant::now();
    let (mut bridge, mut monitor) = (false, false);
    let mut sensor = wavecrab_gait::SensorModel::IDEAL;
    let mut debounce = 1;
    let mut bridge_tolerance_mm = 0.0;
    while !(bridge && monitor) {
        if wavecrab_rt::terminated(&stop) {
            return Ok(ExitCode::SUCCESS);
        }
        if started.elapsed() > Duration::from_secs(30) {
            anyhow::bail!(
                "no health from the {} after 30 s on instance `{}`: start it first (or use `wavecrab run`)",
                if bridge { "contact monitor" } else { "servo bridge" },
                args.common.instance
            );
        }
        health_sub.wait(Duration::from_millis(100))?;
        while let Some(h) = health_sub.try_recv()? {
            if h.version != VERSION {
                continue;
            }
            if h.process == process::SERVO_BRIDGE {
                bridge = true;
                sensor.delay_samples = h.feedback_delay_samples;
                sensor.every_ticks = h.feedback_every_ticks.max(1);
                bridge_tolerance_mm = h.landing_tolerance_mm;
            }
            if h.process == process::CONTACT_MONITOR {
                monitor = true;
                debounce = h.debounce.max(1);
            }
        }
    }
    // What the sensors need: every transfer's end is decided with the report of a touch-down
    // at that end in hand, and a landing within the sensors' tolerance of it is on time.
    params.touchdown_tolerance_mm =
        args.landing_tolerance_mm.unwrap_or(params.touchdown_tolerance_mm.max(bridge_tolerance_mm));

    drop(health_sub);
    // In lockstep nothing paces the walk but the stack: the coordinator keeps within
    // LOGGER_LEAD ticks of what the logger has recorded and FRONT_DOOR_LEAD of what the front
    // door has measured (their health says), so that neither the recording nor `run`'s
    // measurements lose anything however the machine shares its cores. In real time the
    // command thread reads the health topic instead (whether the bridge refuses this run's
    // setpoints), so no health publisher that comes or goes is ever connected in a tick.
    let progress_sub = if args.lockstep { Some(stack.polled_subscriber::<Health>(Topic::Health)?) } else { None };
    if !args.lockstep {
        bridge_watch.reading.store(true, std::sync::atomic::Ordering::Relaxed);
    }
    let rt = match wavecrab_service::preflight(&args.rt) {
        Ok(r) => r,
        Err(code) => return Ok(code),
    };

    // 20 ms of wall clock for the delivery from the bridge through the monitor: a
    // normal-priority process on a loaded machine can wait that long to run. The window only
    // delays when decisions become final (the setpoints follow the provisional present),
    // so it is cheap. Lockstep waits for each batch: none.
    let delivery = if args.lockstep { 0 } else { (DELIVERY_S * args.tick_hz * args.time_scale).ceil() as u32 };
    let latency = args.contact_latency_ticks.unwrap_or_else(|| sensor.contact_latency_ticks(debounce, delivery));
    if latency > wavecrab_gait::engine::MAX_LATENCY_TICKS {
        return usage(format!(
            "--contact-latency-ticks: {latency} exceeds the engine's window of {} ticks",
            wavecrab_gait::engine::MAX_LATENCY_TICKS
        ));
    }
    tracing::info!(
        "contact reports are applied exactly up to {latency} ticks late (feedback {} sample(s) late every {} tick(s), debounce {debounce}); landings from {:.4} mm above to {:.4} mm below a transfer's planned end are on time",
        sensor.delay_samples,
        sensor.every_ticks,
        params.touchdown_tolerance_mm,
        params.touchdown_tolerance_mm.max(wavecrab_gait::gait::LATE_LANDING_MM)
    );
    let run_id = wavecrab_messages::wall_ns();
    // Where the robot stands: a restarted coordinator walks on from there.
    let start = match measured_pose(&stack, &args, params.legs, &stop)? {
        Ok(p) => Some(p),
        Err(code) => return Ok(code),
    };
    let mut walk = match Walk::new(
        params,
        args.tick_hz,
        latency,
        start.as_ref().map(|(p, g)| (&p[..params.legs], &g[..params.legs])),
    ) {
        Ok(w) => w,
        Err(e) => anyhow::bail!("cannot start from the measured pose: {e}"),
    };
    if walk.reposition_ticks() > 0 {
        let order: Vec<String> = walk.plan().order().map(|l| (l + 1).to_string()).collect();
        tracing::info!(
            "the feet are not in the gait's initial pose: moving legs {} there first ({:.1} s)",
            order.join(", "),
            walk.reposition_ticks() as f64 / args.tick_hz
        );
    }
    let mut start_pose_mm = [wavecrab_messages::PointMm::default(); MAX_LEGS];
    for (i, p) in walk.output().setpoints_mm.iter().enumerate().take(params.legs) {
        start_pose_mm[i] = (*p).into();
    }
    let config = CoordinatorConfig {
        version: VERSION,
        legs: params.legs as u32,
        tick_hz: args.tick_hz,
        time_scale: if args.lockstep { 0.0 } else { args.time_scale },
        contact_latency_ticks: latency,
        lockstep: args.lockstep as u8,
        run_id,
        start_pose_mm,
        start_loaded: {
            let mut l = [1u8; MAX_LEGS];
            if let Some((_, g)) = &start {
                for i in 0..params.legs {
                    l[i] = g[i] as u8;
                }
            }
            l
        },
        reposition_ticks: walk.reposition_ticks(),
        landing_tolerance_mm: params.touchdown_tolerance_mm,
        feedback_delay_samples: sensor.delay_samples,
        feedback_every_ticks: sensor.every_ticks,
        debounce,
        publish_mono_ns: 0,
    };
    config_pub.send(&config)?;
    let (heartbeat, supervisor) = wavecrab_service::supervise(&stop)?;
    let config_every = (args.tick_hz.round() as u64).max(1);
    let mut event_seq: u64 = 0;
    let mut rate = FixedRate::with_spin(args.tick_hz * args.time_scale, args.spin_us.saturating_mul(1000));
    if let Some(phase_us) = args.tick_phase_us {
        rate = rate.at_phase(phase_us * 1000);
    }
    let mut health = Health {
        version: VERSION,
        process: process::COORDINATOR,
        state: state::RUNNING,
        rt_granted: rt.all_granted() as u8,
        landing_tolerance_mm: params.touchdown_tolerance_mm,
        vz_mm_s: params.vz_mm_s,
        ..Health::default()
    };
    // The walk ends by itself at this tick (the first past the end, plus the latency window
    // that makes its events final).
    let mut end_tick: Option<u64> = None;
    let health_every = ((args.tick_hz / 10.0).round() as u64).max(1);
    let mut inputs = [ContactReport { leg: 1, t_s: 0.0, pos_mm: Default::default() }; 64];
    let mut last_batch: u64 = 0;
    let mut dropped: u64 = 0;

    // Allocations are counted from the end of a short warm-up (first samples on fresh
    // connections map shared memory); from then on the loop must not allocate.
    let warmup_ticks = ((args.tick_hz * 0.1) as u64).max(10);
    let mut tick: u64 = 0;
    let mut last_sent = Setpoints::from_output(walk.output());
    last_sent.run_id = run_id;
    // The feedback watch (wall-clock runs): stopped for lack of feedback, and whether the
    // operator stopped the gait (then a returning feedback does not restart it).
    let watch_feedback = !args.lockstep && args.feedback_timeout_periods > 0;
    // At least 100 ms of wall clock, whatever the rate and time scale.
    let feedback_timeout_ticks =
        args.feedback_timeout_periods.max((0.1 * args.tick_hz * args.time_scale).ceil() as u64);
    let mut fault_stopped = false;
    // The refused-setpoints watch (wall-clock runs): the bridge's last health named a start
    // mismatch (the command thread reads it), and its last feedback of this run was a hold
    // report; since which tick.
    let (mut held_for_run, mut refused_since, mut refused) = (false, None::<u64>, false);
    let refused_exit_ticks = (REFUSED_EXIT_S * args.tick_hz * args.time_scale).ceil() as u64;
    let mut crab_failure_reported = false;
    let mut operator_stopped = false;
    // An IPC call of the loop failed (counted): the gait stops at the next four-leg stance and
    // stays stopped until the coordinator is restarted; the loop goes on (the bridge keeps
    // its setpoints, or holds by its dead-man when they stop coming).
    let mut ipc_errors = 0u64;
    let mut ipc_failed = false;
    let mut ipc_stopped = false;
    macro_rules! ipc {
        ($call:expr) => {
            if let Err(e) = $call {
                if !ipc_failed {
                    tracing::error!("{e}: the gait stops at the next four-leg stance");
                }
                ipc_failed = true;
                ipc_errors += 1;
            }
        };
    }
    // Housekeeping, before a tick's work: connect to peers that joined or restarted (this
    // maps their shared memory and allocates, counted apart), so that the tick's sends and
    // receives find nothing new to connect.
    let mut reconnect_max_ns = 0u64;
    // The contact batches that came in, into this tick's inputs.
    macro_rules! take_contacts {
        ($n:ident) => {
            ipc!(drain(&contacts_sub, run_id, &mut inputs, &mut $n, &mut last_batch, &mut dropped))
        };
    }
    macro_rules! housekeep {
        () => {{
            let ports: [&dyn Port; 6] =
                [&setpoints_pub, &events_pub, &health_pub, &config_pub, &contacts_sub, &feedback_sub];
            match reconnect(&ports) {
                Ok(ns) => reconnect_max_ns = reconnect_max_ns.max(ns),
                Err(e) => ipc!(Err::<(), _>(e)),
            }
        }};
    }
    let mut pacers = [Pacer::new(process::LOGGER, LOGGER_LEAD), Pacer::new(process::FRONT_DOOR, FRONT_DOOR_LEAD)];
    let result = loop {
        heartbeat.beat();
        if wavecrab_rt::terminated(&stop)
            || (args.max_ticks > 0 && tick >= args.max_ticks)
            || end_tick.is_some_and(|e| tick >= e)
        {
            break Ok(());
        }
        let mut n = 0;
        let tick_start_ns;
        // Lockstep ticks have no clock deadline (0).
        let mut tick_deadline_ns = 0;
        if args.lockstep {
            housekeep!();
            if let Some(w) = &progress_sub {
                let poll = |pacers: &mut [Pacer; 2]| {
                    while let Ok(Some(h)) = w.try_recv() {
                        pacers.iter_mut().for_each(|p| p.heard(&h));
                    }
                };
                poll(&mut pacers);
                // Every pacer is asked each time (`|`, not `||`): each keeps its own state.
                while pacers.iter_mut().fold(false, |wait, p| p.holds(tick) | wait) && !wavecrab_rt::terminated(&stop) {
                    wavecrab_rt::sleep_until_ns(wavecrab_rt::now_ns() + 200_000);
                    heartbeat.beat();
                    poll(&mut pacers);
                }
            }
            // Tick k needs the contact monitor's batch for tick k-1.
            let mut waited = 0u32;
            loop {
                take_contacts!(n);
                if tick == 0 || last_batch >= tick || wavecrab_rt::terminated(&stop) {
                    break;
                }
                wavecrab_rt::sleep_until_ns(wavecrab_rt::now_ns() + 20_000);
                heartbeat.beat();
                waited += 1;
                if waited.is_multiple_of(10_000) {
                    // Nothing came back for 0.2 s: a reader may have joined (or restarted)
                    // after these setpoints went out, so send them again. The bridge carries
                    // out a tick once and answers a re-sent one with the same feedback; a
                    // recording holds the repeat, which replay takes as one sample.
                    housekeep!();
                    ipc!(setpoints_pub.send(&last_sent));
                }
                if waited > 1_500_000 {
                    break;
                }
            }
            if wavecrab_rt::terminated(&stop) {
                // Stopped while waiting: a tick is never computed without its batch (a last
                // tick stepped without it would make two runs differ at their end).
                break Ok(());
            }
            if tick > 0 && last_batch < tick {
                break Err(anyhow::anyhow!(
                    "lockstep: no contact batch for tick {tick} within 30 s: is the contact monitor running on instance `{}`?",
                    args.common.instance
                ));
            }
            tick_start_ns = wavecrab_messages::mono_ns();
        } else {
            rate.wait();
            tick_start_ns = wavecrab_messages::mono_ns();
            tick_deadline_ns = rate.last_deadline_ns();
            housekeep!();
            take_contacts!(n);
        }
        while let Ok(Some(fb)) = feedback_sub.try_recv() {
            if fb.version == VERSION && fb.run_id == run_id {
                held_for_run = fb.holding != 0;
            }
        }
        // The bridge holds the legs and refuses this run's setpoints: they no longer start
        // from its held pose (it held while they did not reach it, and the walk went on).
        // Nothing this run sends can end that; a new run starts from the measured pose.
        if held_for_run && bridge_watch.refuses.load(std::sync::atomic::Ordering::Relaxed) {
            let since = *refused_since.get_or_insert(tick);
            if tick - since >= refused_exit_ticks {
                refused = true;
                break Ok(());
            }
        } else {
            refused_since = None;
        }
        // What the engine is given this tick is recorded with its setpoints (for replay).
        let mut applied = ([0u8; 4], [0.0f64; 4]);
        let mut n_applied = 0;
        // Two operator commands a tick at most: the feedback watch below may add two inputs.
        while n_applied < applied.0.len() - 2 {
            let Ok(cmd) = cmd_rx.try_recv() else { break };
            let (kind, value) = match cmd {
                Apply::Start => {
                    operator_stopped = false;
                    if !fault_stopped {
                        walk.engine_mut().request_start();
                    }
                    (command_kind::START, 0.0)
                }
                Apply::Stop => {
                    operator_stopped = true;
                    walk.engine_mut().request_stop();
                    (command_kind::STOP, 0.0)
                }
                Apply::Speed(v) => {
                    let _ = walk.engine_mut().request_speed(v);
                    (command_kind::SET_SPEED, v)
                }
                Apply::CrabAngle(deg) => {
                    // Checked by the command server already (the same check).
                    let _ = walk.request_crab_angle(deg);
                    crab_failure_reported = false;
                    (command_kind::SET_CRAB_ANGLE, deg)
                }
            };
            applied.0[n_applied] = kind;
            applied.1[n_applied] = value;
            n_applied += 1;
        }
        // No feedback answered for the timeout (the bridge or the monitor is gone or hung), or
        // an IPC failure of this loop: stop at the next four-leg stance, walking blind to it
        // (transfers end in on-time touch-downs). The stop and the blind mode are recorded as
        // engine inputs (replay sees them). A returning feedback lifts the first, never the
        // second.
        let silent = watch_feedback && tick.saturating_sub(last_batch) > feedback_timeout_ticks;
        let stop_for = if ipc_failed && !ipc_stopped {
            Some(reason::IPC_FAILED)
        } else if silent && !fault_stopped {
            Some(reason::NO_FEEDBACK)
        } else {
            None
        };
        let room = n_applied + 2 <= applied.0.len();
        if let (Some(why), true) = (stop_for, room) {
            ipc_stopped |= why == reason::IPC_FAILED;
            fault_stopped = true;
            walk.assume_ground(true);
            walk.engine_mut().request_stop();
            applied.0[n_applied] = command_kind::ASSUME_GROUND;
            applied.1[n_applied] = 1.0;
            applied.0[n_applied + 1] = command_kind::STOP;
            n_applied += 2;
            health.reason = why;
            heartbeat.set_reason(why);
        } else if stop_for.is_none() && watch_feedback && !silent && fault_stopped && !ipc_stopped && room {
            fault_stopped = false;
            walk.assume_ground(false);
            applied.0[n_applied] = command_kind::ASSUME_GROUND;
            applied.1[n_applied] = 0.0;
            n_applied += 1;
            if !operator_stopped {
                walk.engine_mut().request_start();
                applied.0[n_applied] = command_kind::START;
                n_applied += 1;
            }
            health.reason = reason::NONE;
            heartbeat.set_reason(reason::NONE);
        }
        let _ = n_applied;
        if tick == warmup_ticks {
            alloc_count::start_counting_this_thread();
        }
        walk.step(&inputs[..n]);
        if let wavecrab_gait::CrabChange::Failed(alpha, e) = walk.crab_change() {
            // Once per refused change (an exceptional path, like an IPC failure).
            if !crab_failure_reported {
                tracing::warn!(
                    "crab angle {:.1} deg not carried out: {e}; holding in the stance (ctl start walks on at the old angle)",
                    alpha.to_degrees()
                );
                crab_failure_reported = true;
            }
        }
        let out = walk.output();
        tick = out.tick;
        let mut sp = Setpoints::from_output(out);
        sp.run_id = run_id;
        sp.contacts_through_tick = last_batch;
        sp.commands_applied = applied.0;
        sp.command_values = applied.1;
        sp.tick_start_mono_ns = tick_start_ns;
        sp.tick_deadline_mono_ns = tick_deadline_ns;
        if args.fault_ipc_after > 0 && tick == args.fault_ipc_after {
            let what = "scripted fault (--fault-ipc-after)".to_owned();
            ipc!(Err::<(), _>(wavecrab_messages::ipc::IpcError { service: setpoints_pub.name().to_owned(), what }));
        } else {
            ipc!(setpoints_pub.send(&sp));
        }
        last_sent = sp;
        if end_tick.is_none()
            && (args.end_cycles.is_some_and(|c| out.gait_time > c)
                || args.end_time_s.is_some_and(|t| out.t_s >= t)
                || ((args.end_cycles.is_some() || args.end_time_s.is_some())
                    && out.mode == wavecrab_gait::GaitMode::Halted
                    && !matches!(walk.crab_change(), wavecrab_gait::CrabChange::Pending(_))))
        {
            end_tick = Some(tick + latency as u64);
        }
        for e in out.events.as_slice() {
            if let wavecrab_gait::EventKind::TouchDown { early, early_mm } = e.kind {
                if let Some(h) = health.landings.get_mut(e.leg as usize - 1) {
                    h.add(early_mm, early);
                }
            }
            event_seq += 1;
            let mut m = GaitEvent::from_event(tick, e);
            m.seq = event_seq;
            m.run_id = run_id;
            ipc!(events_pub.send(&m));
        }
        if tick.is_multiple_of(config_every) {
            ipc!(config_pub.send(&config));
        }
        if tick.is_multiple_of(health_every) {
            health.tick = tick;
            health.iterations = tick;
            health.set_lateness(&rate.lateness);
            health.dropped = dropped;
            health.loop_allocations = alloc_count::allocations();
            health.reconnect_allocations = alloc_count::housekeeping_allocations();
            health.reconnect_max_ns = reconnect_max_ns;
            health.ipc_errors = ipc_errors;
            health.state = if ipc_stopped {
                state::FAULT
            } else if fault_stopped || walk.output().mode == wavecrab_gait::GaitMode::Halted {
                state::HOLDING
            } else {
                state::RUNNING
            };
            ipc!(health_pub.send(&health));
        }
    };
    alloc_count::stop_counting();
    let allocs = alloc_count::allocations();
    let p = rate.lateness.percentiles();
    // A last health sample, so the front door sees the final figures.
    health.state = state::STOPPING;
    health.tick = tick;
    health.set_lateness(&rate.lateness);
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
    let _ = supervisor.join();
    if refused {
        anyhow::bail!(
            "the servo bridge on instance `{}` has held the legs for {REFUSED_EXIT_S} s and refuses this run's setpoints (\"{}\"): it held (setpoints that did not reach it for its dead-man time, or a hang) and the walk no longer starts where the legs are; ending, so that a new coordinator run starts from the measured pose (systemd restarts it)",
            args.common.instance,
            reason::name(reason::START_MISMATCH)
        );
    }
    result.map(|_| ExitCode::SUCCESS)
}

fn drain(
    sub: &wavecrab_messages::ipc::Sub<ContactBatch>,
    run_id: u64,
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
        if b.run_id != run_id {
            continue; // concluded from another run's setpoints
        }
        *last_batch = (*last_batch).max(b.tick);
        let mut buf = [ContactReport { leg: 1, t_s: 0.0, pos_mm: Default::default() }; MAX_LEGS];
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

/// The feet as the servo bridge reports them while it holds (a fresh bridge reports its
/// start pose), and which of them bear load. `Err(code)`: stop with that exit status.
#[allow(clippy::type_complexity)]
fn measured_pose(
    stack: &Stack,
    args: &Args,
    legs: usize,
    stop: &std::sync::atomic::AtomicBool,
) -> anyhow::Result<Result<([Vec3; MAX_LEGS], [bool; MAX_LEGS]), ExitCode>> {
    let sub = stack.subscriber::<Feedback>(Topic::Feedback)?;
    let started = Instant::now();
    loop {
        if wavecrab_rt::terminated(stop) {
            return Ok(Err(ExitCode::SUCCESS));
        }
        if started.elapsed() > Duration::from_millis(args.start_timeout_ms) {
            anyhow::bail!(
                "no feedback from the servo bridge within {} ms on instance `{}`: the coordinator does not move legs it cannot see",
                args.start_timeout_ms,
                args.common.instance
            );
        }
        sub.wait(Duration::from_millis(20))?;
        while let Some(fb) = sub.try_recv()? {
            if fb.version != VERSION || fb.legs as usize != legs {
                continue;
            }
            if fb.holding == 0 {
                anyhow::bail!(
                    "the servo bridge on instance `{}` is following another coordinator's setpoints (run {}): stop that coordinator first",
                    args.common.instance,
                    fb.run_id
                );
            }
            let mut pose = [Vec3::zeros(); MAX_LEGS];
            let mut loaded = [true; MAX_LEGS];
            for i in 0..legs {
                pose[i] = fb.foot_mm[i].into();
                loaded[i] = fb.contact_force_n[i] > args.force_threshold_n;
            }
            return Ok(Ok((pose, loaded)));
        }
    }
}
