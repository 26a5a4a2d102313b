//! wavecrab-servo-bridge: maps leg setpoints to the motion controllers and publishes their
//! feedback. Backends: `fake` (a simulated robot on the scenario's terrain) and `hardware`
//! (the buses of a hardware description: Dynamixel, CiA 402, MIT motors).

use wavecrab_servo_bridge::{backend, hw};

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use clap::{Parser, ValueEnum};
use wavecrab_gait::{Gait, Vec3};
use wavecrab_messages::ipc::reconnect;
use wavecrab_messages::{
    process, reason, state, CoordinatorConfig, Feedback, Health, Setpoints, Topic, MAX_LEGS, VERSION,
};
use wavecrab_sim::Scenario;

use backend::{Backend, Fake, FakeSensor};

mod follow;
use follow::Bridge;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum BackendKind {
    /// A simulated robot on the scenario's terrain.
    Fake,
    /// The buses and legs of the hardware description given by --hardware.
    Hardware,
}

/// Drives the legs and publishes their feedback.
#[derive(Parser, Debug)]
#[command(name = "wavecrab-servo-bridge", version)]
struct Args {
    /// Scenario file: gait geometry (working volumes) and, for the fake backend, the terrain.
    #[arg(long)]
    scenario: PathBuf,
    #[command(flatten)]
    common: wavecrab_service::Common,
    /// Backend (default: `hardware` with --hardware, else `fake`).
    #[arg(long, value_enum)]
    backend: Option<BackendKind>,
    /// Hardware description file: buses (Dynamixel, CANopen CiA 402, MIT motors), the
    /// actuators on them and each leg's kinematics (see the README and deploy/hardware/).
    #[arg(long)]
    hardware: Option<PathBuf>,
    /// Emulate every bus of the hardware description (a pty pair with emulated servos, an
    /// in-memory CAN bus with emulated drives or motors), driving the simulated robot of the
    /// scenario: a bench run of the real description without the hardware.
    #[arg(long)]
    emulate: bool,
    /// Check the hardware description against the scenario (legs, reach over the working
    /// volume, bus budgets), print each bus's budget, and exit.
    #[arg(long)]
    check_hardware: bool,
    /// Fake contact sensor: force of a loaded foot, N.
    #[arg(long, default_value_t = 100.0)]
    contact_force_n: f64,
    /// Fake contact sensor: noise amplitude, N (default: the scenario's
    /// `plant.sensor.load-noise-n`).
    #[arg(long)]
    contact_noise_n: Option<f64>,
    /// Fake contact sensor: one-sample bounce this many samples after each touch-down (0: none).
    #[arg(long, default_value_t = 0)]
    contact_bounce_after: u32,
    /// Fake contact sensor: the sensor of this leg (1-based) is stuck reading loaded (0: none).
    #[arg(long, default_value_t = 0)]
    contact_stuck_leg: u32,
    /// Scripted fault (for tests): the feedback publish after this many followed setpoints
    /// fails as a broken IPC would (0: none).
    #[arg(long, default_value_t = 0, hide = true)]
    fault_ipc_after: u64,
    /// Fake contact sensor: noise seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Spin on the setpoints topic instead of sleeping until woken (lower latency; give the
    /// bridge a core of its own with --cpu).
    #[arg(long)]
    busy_poll: bool,
    #[command(flatten)]
    rt: wavecrab_service::RtArgs,
    /// Dead-man switch: with no fresh setpoints for this many of the coordinator's periods
    /// (wall clock; in lockstep, where ticks have no period, after one second), hold the
    /// legs (0: off). Never shorter than 50 ms.
    #[arg(long, default_value_t = 50)]
    deadman_periods: u32,
    /// Resume after a hold only on setpoints within this distance of every held target, mm.
    #[arg(long, default_value_t = 5.0)]
    resume_tolerance_mm: f64,
    /// While holding, lower each foot that is off the ground at this speed until it bears
    /// load (a settle to a stance on every leg), mm/s (0: hold in place).
    #[arg(long, default_value_t = 0.0)]
    settle_mm_s: f64,
    /// Contact force above which a foot bears load, N (for the settle).
    #[arg(long, default_value_t = 20.0)]
    force_threshold_n: f64,
}

// Counts the loop's heap allocations after warm-up (reported on the health topic; must be 0).
#[global_allocator]
static ALLOC: wavecrab_rt::alloc_count::Counting = wavecrab_rt::alloc_count::Counting;

/// Shortest dead-man time, whatever the period.
const DEADMAN_MIN: Duration = Duration::from_millis(50);

/// Loop iterations before allocations are counted (first samples map shared memory).
const WARMUP_ITERATIONS: u64 = 100;

fn main() -> ExitCode {
    wavecrab_service::main("servo-bridge", run)
}

fn run(args: Args) -> anyhow::Result<ExitCode> {
    let scenario = match Scenario::load(&args.scenario) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("{e}");
            return Ok(ExitCode::from(2));
        }
    };
    if let Err(code) = wavecrab_service::check_instance(&args.common.instance) {
        return Ok(code);
    }
    let gait = Gait::new(scenario.params);
    let mut model = scenario.sensor;
    if let Some(n) = args.contact_noise_n {
        if !(n.is_finite() && (0.0..=wavecrab_gait::sensor::bounds::LOAD_NOISE_N).contains(&n)) {
            return wavecrab_service::usage(format!(
                "--contact-noise-n must be from 0 to {} N, got {n}",
                wavecrab_gait::sensor::bounds::LOAD_NOISE_N
            ));
        }
        model.load_noise_n = n;
    }
    let in_range = |v: f64, lo: f64, hi: f64| v.is_finite() && v >= lo && v <= hi;
    for (flag, v, lo, hi, unit) in [
        ("--contact-force-n", args.contact_force_n, f64::MIN_POSITIVE, 100_000.0, "N"),
        ("--resume-tolerance-mm", args.resume_tolerance_mm, f64::MIN_POSITIVE, 1000.0, "mm"),
        ("--settle-mm-s", args.settle_mm_s, 0.0, 1000.0, "mm/s"),
        ("--force-threshold-n", args.force_threshold_n, f64::MIN_POSITIVE, 100_000.0, "N"),
    ] {
        if !in_range(v, lo, hi) {
            let lo = if lo > 0.0 { "above 0".to_owned() } else { format!("from {lo}") };
            return wavecrab_service::usage(format!("{flag} must be {lo} and at most {hi} {unit}, got {v}"));
        }
    }
    if args.deadman_periods > 1_000_000 {
        return wavecrab_service::usage(format!(
            "--deadman-periods must be at most 1000000, got {}",
            args.deadman_periods
        ));
    }
    let sensor = FakeSensor {
        model,
        force_n: args.contact_force_n,
        bounce_after: args.contact_bounce_after,
        stuck_leg: args.contact_stuck_leg,
        seed: args.seed,
    };
    let kind = args.backend.unwrap_or(if args.hardware.is_some() { BackendKind::Hardware } else { BackendKind::Fake });
    let mut hw_rate_hz = f64::INFINITY;
    let mut backend: Box<dyn Backend> = match (kind, &args.hardware) {
        (BackendKind::Fake, None) if args.emulate || args.check_hardware => {
            eprintln!("--emulate and --check-hardware need --hardware FILE (the hardware description)");
            return Ok(ExitCode::from(2));
        }
        (BackendKind::Fake, None) => Box::new(Fake::new(&scenario, sensor)),
        (BackendKind::Fake, Some(_)) => {
            eprintln!(
                "--hardware: the fake backend drives no hardware (use --backend hardware, or leave --backend out)"
            );
            return Ok(ExitCode::from(2));
        }
        (BackendKind::Hardware, None) => {
            eprintln!("--backend hardware needs --hardware FILE (the hardware description)");
            return Ok(ExitCode::from(2));
        }
        (BackendKind::Hardware, Some(path)) => {
            let mut hw = match wavecrab_servo::hardware::Hardware::load(path) {
                Ok(h) => h,
                Err(e) => {
                    eprintln!("{e}");
                    return Ok(ExitCode::from(2));
                }
            };
            if let Err(e) = check_hardware(&hw, &gait, path) {
                eprintln!("{e}");
                return Ok(ExitCode::from(2));
            }
            if args.check_hardware {
                for k in 0..hw.buses.len() {
                    let l = hw.load_of(k);
                    let period_s = 1.0 / hw.loop_hz;
                    println!(
                        "bus `{}`: {} devices, {} frames and {:.0} bits per cycle, busy {:.3} ms of the {:.3} ms period ({:.0} %; limit {:.0} %)",
                        hw.buses[k].name,
                        hw.devices_on(k),
                        l.frames,
                        l.bits,
                        l.busy_s * 1e3,
                        period_s * 1e3,
                        l.busy_s / period_s * 100.0,
                        hw.max_bus_load * 100.0
                    );
                    let (lo_s, hi_s) = hw.timeout_range_s(k);
                    println!(
                        "bus `{}`: answer timeout {:.0} us (a cycle with one failing device fits with {:.0} to {:.0} us)",
                        hw.buses[k].name,
                        hw.buses[k].timeout_s * 1e6,
                        (lo_s * 1e6).ceil(),
                        (hi_s * 1e6).floor()
                    );
                }
                println!("{}: fits the scenario's gait", path.display());
                return Ok(ExitCode::SUCCESS);
            }
            // Every check of a start has run: --check-config ends here, before any bus opens.
            if let Some(code) = wavecrab_service::validated("servo-bridge") {
                return Ok(code);
            }
            if args.emulate {
                for b in &mut hw.buses {
                    b.emulate = true;
                }
            }
            hw_rate_hz = hw.loop_hz;
            let start = wavecrab_gait::engine::initial_pose(scenario.params);
            // The emulated robot reads as the description says the real one does (its
            // positions are whole units of each bus already).
            let emulated = FakeSensor { model: wavecrab_gait::SensorModel { quantum_mm: 0.0, ..hw.sensor }, ..sensor };
            match hw::HardwareBackend::open(hw, || Fake::new(&scenario, emulated), &start[..gait.legs]) {
                Ok(b) => Box::new(b),
                Err(e) => {
                    eprintln!("{}: bring-up failed, nothing moved: {e}", path.display());
                    return Ok(ExitCode::FAILURE);
                }
            }
        }
    };
    let wavecrab_service::Started { stop, stack } = wavecrab_service::open(&args.common.instance, "servo-bridge")?;
    let setpoints_sub = if args.busy_poll {
        stack.polled_subscriber::<Setpoints>(Topic::Setpoints)?
    } else {
        stack.subscriber::<Setpoints>(Topic::Setpoints)?
    };
    if let Err(code) = wavecrab_service::preflight(&args.rt) {
        return Ok(code);
    }
    let feedback_pub = stack.publisher::<Feedback>(Topic::Feedback)?;
    let health_pub = stack.publisher::<Health>(Topic::Health)?;
    let config_sub = stack.polled_subscriber::<CoordinatorConfig>(Topic::Config)?;
    // The coordinator's last health says whether it ended its run (then a hold is the
    // normal end, not a lost coordinator).
    let health_sub = stack.polled_subscriber::<Health>(Topic::Health)?;
    let mut coordinator_stopped = false;
    tracing::info!("backend {} on instance `{}`", backend.name(), args.common.instance);
    let (heartbeat, supervisor) = wavecrab_service::supervise(&stop)?;

    let legs = gait.legs;
    // What the coordinator sizes its contact latency window and landing tolerance from.
    let (sensor_model, quantum_mm) = backend.sensor();
    let landing_tolerance_mm = sensor_model.landing_tolerance_mm(quantum_mm);
    tracing::info!(
        "sensors: {} foot{}, positions to {:.4} mm, load noise {} N, feedback {} sample(s) late every {} tick(s), {}: landings within {:.4} mm of a transfer's planned end are on time",
        if sensor_model.compliance_mm > 0.0 { "compliant" } else { "rigid" },
        if sensor_model.compliance_mm > 0.0 { format!(" ({} mm)", sensor_model.compliance_mm) } else { String::new() },
        sensor_model.quantum_mm.max(quantum_mm),
        sensor_model.load_noise_n,
        sensor_model.delay_samples,
        sensor_model.every_ticks,
        if sensor_model.edge_timestamp { "timestamped edges" } else { "no edge timestamps" },
        landing_tolerance_mm
    );
    let mut health = Health {
        version: VERSION,
        process: process::SERVO_BRIDGE,
        state: state::HOLDING,
        feedback_delay_samples: sensor_model.delay_samples,
        feedback_every_ticks: sensor_model.every_ticks.max(1),
        landing_tolerance_mm,
        ..Health::default()
    };
    let mut bridge = Bridge::new(
        legs,
        backend.measured_feet().unwrap_or_else(|| wavecrab_gait::engine::initial_pose(scenario.params)),
    );
    let mut fb = Feedback { version: VERSION, source_id: wavecrab_messages::wall_ns(), ..Feedback::default() };
    let mut last_fb = fb;
    // The coordinator's wall-clock period (from its config topic); none yet: no dead-man.
    let mut period: Option<Duration> = None;
    let mut tick_s = 0.0;
    let mut last_fresh = Instant::now();
    let mut last_hold_report = Instant::now() - Duration::from_secs(1);
    let mut last_health = Instant::now() - Duration::from_secs(1);
    let mut loaded = [true; MAX_LEGS];
    let mut reconnect_max_ns = 0u64;
    // An IPC call that fails inside the loop yields `$otherwise` and latches the safe hold.
    macro_rules! ipc {
        ($call:expr, $otherwise:expr) => {
            match $call {
                Ok(v) => v,
                Err(e) => {
                    bridge.ipc_failed(&e);
                    $otherwise
                }
            }
        };
    }
    let mut followed = 0u64;
    while !wavecrab_rt::terminated(&stop) {
        heartbeat.beat();
        if last_health.elapsed() >= Duration::from_millis(100) {
            health.tick = bridge.last_tick;
            health.dropped = bridge.rejected;
            health.reason = bridge.reason;
            health.state = if bridge.safe_hold {
                state::FAULT
            } else if bridge.holding {
                state::HOLDING
            } else if bridge.reason == reason::BACKEND {
                state::FAULT
            } else {
                state::RUNNING
            };
            health.bus_errors = backend.bus_errors();
            health.skipped_setpoints = bridge.skipped;
            health.ipc_errors = bridge.ipc_errors;
            if let Some(c) = backend.cycle_time() {
                let p = c.percentiles();
                health.bus_cycle_p50_ns = p.p50_ns;
                health.bus_cycle_p99_ns = p.p99_ns;
                health.bus_cycle_max_ns = p.max_ns;
                health.bus_cycle_overruns = c.deadline_misses;
            }
            health.loop_allocations = wavecrab_rt::alloc_count::allocations();
            health.reconnect_allocations = wavecrab_rt::alloc_count::housekeeping_allocations();
            health.reconnect_max_ns = reconnect_max_ns;
            ipc!(health_pub.send(&health), ());
            last_health = Instant::now();
        }
        while let Some(h) = ipc!(health_sub.try_recv(), None) {
            if h.version == VERSION && h.process == process::COORDINATOR {
                coordinator_stopped = h.state == state::STOPPING;
            }
        }
        while let Some(c) = ipc!(config_sub.try_recv(), None) {
            if c.version == VERSION && c.tick_hz > 0.0 {
                tick_s = 1.0 / c.tick_hz;
                bridge.realtime = c.lockstep == 0;
                // The buses are budgeted for the hardware's loop rate; a faster coordinator
                // would overrun them (lockstep has no wall-clock rate).
                let rate_hz = if c.lockstep != 0 { 0.0 } else { c.tick_hz * c.time_scale };
                let over = rate_hz > hw_rate_hz * (1.0 + 1e-9);
                if over && !bridge.over_budget {
                    tracing::error!(
                        "the coordinator runs at {rate_hz} Hz; the hardware's buses are budgeted for {hw_rate_hz} Hz (loop-hz): holding"
                    );
                }
                bridge.over_budget = over;
                // Lockstep has no wall-clock period: its dead-man waits one second.
                period = if args.deadman_periods == 0 {
                    None
                } else if c.lockstep != 0 {
                    Some(Duration::from_secs(1) / args.deadman_periods)
                } else if c.time_scale > 0.0 {
                    Some(Duration::from_secs_f64(1.0 / (c.tick_hz * c.time_scale)))
                } else {
                    None
                };
            }
        }
        // Never shorter than DEADMAN_MIN: a faster-than-real-time run must not hold on
        // every scheduling hiccup of a loaded machine.
        let deadman = period.map(|p| (p * args.deadman_periods).max(DEADMAN_MIN));
        if args.busy_poll {
            std::hint::spin_loop();
        } else {
            let mut timeout = Duration::from_millis(20);
            if let (Some(d), false) = (deadman, bridge.holding) {
                timeout = timeout.min(d.saturating_sub(last_fresh.elapsed()).max(Duration::from_micros(100)));
            }
            if let Err(e) = setpoints_sub.wait(timeout) {
                bridge.ipc_failed(&e);
                std::thread::sleep(Duration::from_millis(1)); // it fails at once: do not spin
            }
        }
        // The dead-man is judged as of this look at the setpoints: a bridge preempted after
        // it (by a higher priority, or a kernel that does not preempt) has not missed
        // setpoints that arrive meanwhile, and must not hold against a coordinator that
        // walks on.
        let looked = Instant::now();
        // Connect to peers that joined or restarted before handling anything (allocates,
        // counted apart from the loop's own allocations).
        let took_ns = ipc!(reconnect(&[&setpoints_sub, &config_sub, &health_sub, &feedback_pub, &health_pub]), 0);
        reconnect_max_ns = reconnect_max_ns.max(took_ns);
        let foreign = |s: &Setpoints| s.version != VERSION || s.legs as usize != legs;
        while let Some(mut sp) = ipc!(setpoints_sub.try_recv(), None) {
            if bridge.realtime {
                // In real time only the newest valid setpoint counts: after a stall the
                // backlog is skipped (and counted), never driven back to back. A foreign
                // sample (another protocol version, another robot) is rejected and counted,
                // and never displaces a valid one. Lockstep answers every tick.
                while let Some(newer) = ipc!(setpoints_sub.try_recv(), None) {
                    if foreign(&newer) {
                        bridge.rejected += 1;
                        continue;
                    }
                    if foreign(&sp) {
                        bridge.rejected += 1;
                    } else {
                        bridge.skipped += 1;
                    }
                    sp = newer;
                }
            }
            if foreign(&sp) {
                bridge.rejected += 1;
                continue;
            }
            if bridge.safe_hold || bridge.over_budget {
                // Nothing is followed until the bridge is restarted (safe hold) or the
                // coordinator runs within the bus budget.
                bridge.holding = true;
                bridge.reason = match (bridge.safe_hold, bridge.ipc_errors) {
                    (true, 0) => reason::SAFE_HOLD,
                    (true, _) => reason::IPC_FAILED,
                    (false, _) => reason::OVER_BUDGET,
                };
                continue;
            }
            if sp.run_id == bridge.run_id && sp.tick == bridge.last_tick && bridge.ever {
                // A re-sent tick (its sender heard nothing back): answer it again, unchanged,
                // for a reader that missed the answer (a restarted contact monitor); the same
                // sample, sequence number included, so the logger keeps it once. Its sender is
                // alive: a dead-man hold ends if the legs are still where it puts them.
                if bridge.holding {
                    if bridge.off_held(&sp, &gait) > args.resume_tolerance_mm {
                        bridge.reason = reason::START_MISMATCH;
                        continue;
                    }
                    bridge.holding = false;
                    bridge.reason = reason::NONE;
                }
                ipc!(feedback_pub.send(&last_fb), ());
                last_fresh = Instant::now();
                continue;
            }
            let Some(targets) = bridge.accept(&sp, &gait, &mut *backend, args.resume_tolerance_mm) else {
                continue;
            };
            let dt = sp.t_s - bridge.last_t;
            fb.tick = sp.tick;
            fb.run_id = sp.run_id;
            fb.holding = 0;
            fb.seq += 1;
            let cycled = backend.cycle(bridge.last_t, dt.max(0.0), &targets[..legs], &mut fb);
            bridge.report(&fb);
            if let Err(e) = cycled {
                bridge.fault(&e, &mut health);
                tracing::error!("backend fault at tick {}: {e}", sp.tick);
                if bridge.safe_hold {
                    fb.holding = 1;
                    heartbeat.set_reason(reason::SAFE_HOLD);
                }
            }
            fb.sample_tick = sp.tick.saturating_sub(backend.sample_lag());
            followed += 1;
            let sent = if args.fault_ipc_after > 0 && followed == args.fault_ipc_after {
                let what = "scripted fault (--fault-ipc-after)".to_owned();
                Err(wavecrab_messages::ipc::IpcError { service: feedback_pub.name().to_owned(), what })
            } else {
                feedback_pub.send(&fb)
            };
            ipc!(sent, ());
            last_fb = fb;
            bridge.last_tick = sp.tick;
            bridge.last_t = sp.t_s;
            last_fresh = Instant::now();
            health.iterations += 1;
            if health.iterations == WARMUP_ITERATIONS {
                wavecrab_rt::alloc_count::start_counting_this_thread();
            }
        }
        if let (Some(d), false) = (deadman, bridge.holding) {
            if looked.saturating_duration_since(last_fresh) > d {
                // Dead-man: the coordinator is gone or hung (or ended its run). Hold the last
                // valid targets.
                bridge.holding = true;
                bridge.reason = if coordinator_stopped { reason::COORDINATOR_STOPPED } else { reason::NO_SETPOINTS };
                heartbeat.set_reason(bridge.reason);
            }
        }
        // While holding, keep reporting the legs' state (a restarted coordinator starts from
        // it), at the coordinator's period or every 20 ms; settle feet that bear no load.
        let every = period.unwrap_or(Duration::from_millis(20)).max(Duration::from_millis(1));
        if bridge.holding && last_hold_report.elapsed() >= every {
            last_hold_report = Instant::now();
            let mut dt = 0.0;
            if args.settle_mm_s > 0.0 && tick_s > 0.0 {
                dt = tick_s;
                let bottom = scenario.params.min_foot_z_mm;
                for i in 0..legs {
                    if !loaded[i] {
                        bridge.held[i].z = (bridge.held[i].z - args.settle_mm_s * dt).max(bottom);
                    }
                }
            }
            fb.tick = bridge.last_tick;
            fb.sample_tick = bridge.last_tick;
            fb.run_id = bridge.run_id;
            fb.holding = 1;
            fb.seq += 1;
            let cycled = backend.cycle(bridge.last_t, dt, &bridge.held[..legs], &mut fb);
            bridge.report(&fb);
            if let Err(e) = cycled {
                bridge.fault(&e, &mut health);
                tracing::error!("backend fault while holding: {e}");
            }
            bridge.last_t += dt;
            for i in 0..legs {
                loaded[i] = fb.contact_force_n[i] > args.force_threshold_n;
            }
            ipc!(feedback_pub.send(&fb), ());
        }
        heartbeat.set_reason(bridge.reason);
    }
    // The cycle in progress has finished: every bus goes to its configured safe state.
    for line in backend.stop() {
        match line {
            Ok(l) => tracing::info!("{l}"),
            Err(e) => tracing::error!("safe state not confirmed: {e}"),
        }
    }
    // The final figures, for the front door's summary (the periodic ones may be 100 ms old).
    health.tick = bridge.last_tick;
    health.dropped = bridge.rejected;
    health.reason = bridge.reason;
    health.bus_errors = backend.bus_errors();
    health.state = state::STOPPING;
    let _ = health_pub.send(&health);
    tracing::info!(
        "stopped at tick {}, {} setpoints rejected, {} skipped for a newer one, {} bus errors",
        bridge.last_tick,
        bridge.rejected,
        bridge.skipped,
        backend.bus_errors()
    );
    for line in backend.report().lines() {
        tracing::info!("{line}");
    }
    let _ = supervisor.join();
    Ok(ExitCode::SUCCESS)
}

/// The hardware must have the gait's legs, and every leg must reach every point of its
/// working volume (checked on a grid, corners included).
fn check_hardware(hw: &wavecrab_servo::hardware::Hardware, gait: &Gait, path: &std::path::Path) -> Result<(), String> {
    if hw.legs.len() != gait.legs {
        return Err(format!(
            "{}: describes {} legs; the scenario's gait has {}",
            path.display(),
            hw.legs.len(),
            gait.legs
        ));
    }
    let p = gait.p;
    let [ax, ay] = p.max_working_area_mm;
    const N: usize = 6;
    for (i, l) in hw.legs.iter().enumerate() {
        let c = gait.centre_mm[i];
        for a in 0..=N {
            for b in 0..=N {
                for z in 0..=N {
                    let u = a as f64 / N as f64 - 0.5;
                    let v = b as f64 / N as f64 - 0.5;
                    // The same box as Gait::in_working_volume.
                    let q = Vec3::new(
                        c.x + u * ax,
                        c.y + v * ay,
                        p.min_foot_z_mm + p.working_height_mm * z as f64 / N as f64,
                    );
                    if let Err(e) = l.kinematics.to_actuators(q) {
                        return Err(format!(
                            "{}: leg {} cannot reach ({:.1}, {:.1}, {:.1}) mm of its working volume: {e}",
                            path.display(),
                            i + 1,
                            q.x,
                            q.y,
                            q.z
                        ));
                    }
                }
            }
        }
    }
    Ok(())
}
