//! `wavecrab run`: starts the stack's four processes (the real binaries), supervises them,
//! shows progress, stops them cleanly, and summarises the run.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::Serialize;
use wavecrab_gait::Event;
use wavecrab_messages::ipc::Stack;
use wavecrab_messages::{process, reason, state, Feedback, GaitEvent, Health, Setpoints, Topic, VERSION};
use wavecrab_sim::runner::{build_report, End, Report};
use wavecrab_sim::{RunOptions, Scenario};

pub(crate) use crate::children::{binary, Children};

/// `--debounce`, checked: the contact monitor's bound, which the offline simulator models
/// too (default: the monitor's).
pub(crate) fn checked_debounce(debounce: Option<u32>) -> Result<u32, String> {
    match debounce {
        None => Ok(wavecrab_gait::sensor::DEFAULT_DEBOUNCE),
        Some(d) if (1..=wavecrab_gait::sensor::MAX_DEBOUNCE).contains(&d) => Ok(d),
        Some(d) => {
            Err(format!("--debounce must be from 1 to {} samples, got {d}", wavecrab_gait::sensor::MAX_DEBOUNCE))
        }
    }
}

/// The built-in scenario: the paper's O-type terrain (Fig 18).
pub(crate) const BUILT_IN: &str = include_str!("../../scenarios/o-type.toml");

/// Options of `wavecrab run`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Scenario file (default: the built-in O-type terrain of the paper's Fig 18).
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Stop after this much gait time, s (`--duration`, the old spelling, still works).
    #[arg(long = "duration-s", alias = "duration", value_name = "S", conflicts_with = "cycles")]
    pub duration: Option<f64>,
    /// Stop after this many locomotion cycles (default: the scenario's).
    #[arg(long)]
    pub cycles: Option<u32>,
    /// Simulated time advances one tick per exchanged message: deterministic, faster than
    /// real time.
    #[arg(long)]
    pub lockstep: bool,
    /// In real time: run gait and plant this many times faster than the wall clock (default
    /// 4; with --hardware 1: real buses refuse any other).
    #[arg(long)]
    pub time_scale: Option<f64>,
    /// Coordinator loop rate, Hz (default 500; with --hardware the description's loop-hz:
    /// real buses refuse any other).
    #[arg(long)]
    pub tick_hz: Option<f64>,
    /// Write the summary as JSON to PATH, or to standard output with `-`.
    #[arg(long, value_name = "PATH|-")]
    pub json: Option<String>,
    /// Stack instance name (default: `default`, as for top, ctl and the services; a run refuses
    /// an instance where a stack is running).
    #[arg(long)]
    pub instance: Option<String>,
    /// Recording file, MCAP (default: recordings/<UTC time>-<scenario>.mcap in the working
    /// directory).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Do not ask for SCHED_FIFO and locked memory.
    #[arg(long)]
    pub no_rt: bool,
    /// The servo bridge drives the hardware of this description (buses, actuators, leg
    /// kinematics) instead of the fake robot.
    #[arg(long)]
    pub hardware: Option<PathBuf>,
    /// With --hardware: emulate its buses (emulated servos, drives or motors moving the
    /// simulated robot of the scenario), for a bench run without the hardware.
    #[arg(long, requires = "hardware")]
    pub emulate: bool,
    /// Fresh feedback samples the contact monitor needs to confirm a touch-down or a lift
    /// (default: the monitor's, 2).
    #[arg(long)]
    pub debounce: Option<u32>,
    /// Serve the stack to Foxglove over WebSocket on [ADDR:]PORT (the address defaults to
    /// 127.0.0.1: this machine only). Read-only: no operator commands.
    #[arg(long, value_name = "[ADDR:]PORT")]
    pub telemetry: Option<String>,
    /// CPU of the coordinator's loop (default: the last this process may use); the servo
    /// bridge and the contact monitor go on another. Nothing is pinned in lockstep, with
    /// --no-rt, or where only one CPU is allowed.
    #[arg(long)]
    pub cpu: Option<usize>,
}

/// SCHED_FIFO priorities of a real-time run, as deployed (deploy/etc/wavecrab.toml): the
/// bridge above the coordinator and the monitor below it. Threads of one FIFO priority do
/// not preempt each other, so with one priority for all three a loop that woke on a CPU
/// where another was running waited for it.
pub(crate) const COORDINATOR_PRIORITY: i32 = 80;
/// The servo bridge's priority (see [`COORDINATOR_PRIORITY`]).
pub(crate) const BRIDGE_PRIORITY: i32 = 81;
/// The contact monitor's priority (see [`COORDINATOR_PRIORITY`]).
pub(crate) const MONITOR_PRIORITY: i32 = 79;

/// Where the real-time loops of a run are pinned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Placement {
    /// The coordinator's CPU.
    pub coordinator: Option<usize>,
    /// The servo bridge's and the contact monitor's CPU: never the coordinator's.
    pub peers: Option<usize>,
}

/// The coordinator on `cpu` (default: the last of `allowed`, the CPUs this process may
/// use), the bridge and the monitor on the first other allowed CPU. With one allowed CPU
/// (and no `cpu`) nothing is pinned. A `cpu` not allowed is an error naming the allowed ones.
pub(crate) fn placement(allowed: &[usize], cpu: Option<usize>) -> Result<Placement, String> {
    let coordinator = match cpu {
        Some(c) if allowed.contains(&c) => Some(c),
        Some(c) => return Err(format!("--cpu {c}: this process may run on CPUs {allowed:?} only")),
        None if allowed.len() > 1 => allowed.iter().max().copied(),
        None => None,
    };
    let peers = coordinator.and_then(|c| allowed.iter().copied().filter(|o| *o != c).min());
    Ok(Placement { coordinator, peers })
}

#[derive(Serialize)]
struct ProcessSummary {
    process: &'static str,
    ticks: u64,
    /// Measured only by a loop that paces itself (the coordinator in real time): `null`
    /// for the others, which react to samples and have no deadline.
    deadline_misses: Option<u64>,
    lateness_p50_us: Option<f64>,
    lateness_p99_us: Option<f64>,
    lateness_p999_us: Option<f64>,
    lateness_max_us: Option<f64>,
    dropped: u64,
    loop_allocations: u64,
    rt_granted: bool,
    bus_errors: u64,
    reason: &'static str,
}

#[derive(Serialize)]
struct RunSummary<'a> {
    mode: &'static str,
    instance: &'a str,
    recording: String,
    #[serde(flatten)]
    report: &'a Report,
    processes: Vec<ProcessSummary>,
    /// Per leg: how early each touch-down was reported against its planned end (the
    /// coordinator's figures; bins at `landing_edges_mm`).
    landings: Vec<wavecrab_messages::LandingHistogram>,
    landing_edges_mm: [f64; 8],
    landing_tolerance_mm: f64,
    /// On world-frame ground: feedback samples the leg odometry could not use (lost on the
    /// way; their steps are missing from `measured`'s travel).
    #[serde(skip_serializing_if = "Option::is_none")]
    leg_odometry_gaps: Option<u64>,
    /// On world-frame ground: setpoints and feedback samples that did not reach the
    /// measurements (in real time the logger relays the first and the newest samples of a
    /// backlog to observers; a lockstep walk waits for this process, and loses none).
    #[serde(skip_serializing_if = "Option::is_none")]
    measured_samples_lost: Option<u64>,
}

/// Takes every setpoints and feedback sample that came in: the newest setpoints into `last`,
/// both into the meter (setpoints first: feedback waits for the setpoints it answers).
fn drain_motion(
    setpoints: &wavecrab_messages::ipc::Sub<Setpoints>,
    feedback: &Option<wavecrab_messages::ipc::Sub<Feedback>>,
    meter: &mut Option<crate::measure::LiveMeter>,
    last: &mut Setpoints,
) -> anyhow::Result<()> {
    while let Some(s) = setpoints.try_recv()? {
        if let Some(m) = meter.as_mut() {
            m.setpoints(&s);
        }
        *last = s;
    }
    if let (Some(sub), Some(m)) = (feedback, meter.as_mut()) {
        while let Some(f) = sub.try_recv()? {
            m.feedback(&f);
        }
    }
    Ok(())
}

/// Takes every gait event that came in (of this protocol version).
fn drain_events(sub: &wavecrab_messages::ipc::Sub<GaitEvent>, events: &mut Vec<Event>) -> anyhow::Result<()> {
    while let Some(e) = sub.try_recv()? {
        if let Some(ev) = e.to_event().filter(|_| e.version == VERSION) {
            events.push(ev);
        }
    }
    Ok(())
}

/// Keeps the newest health sample of each process.
fn drain_health(sub: &wavecrab_messages::ipc::Sub<Health>, health: &mut [Option<Health>]) -> anyhow::Result<()> {
    while let Some(h) = sub.try_recv()? {
        if let Some(slot) = health.get_mut(h.process as usize) {
            *slot = Some(h);
        }
    }
    Ok(())
}

/// One process's line of the summary: only what it measured.
fn process_line(p: &ProcessSummary) -> String {
    let what = if p.process == process::name(process::LOGGER) {
        format!("recorded through tick {}", p.ticks)
    } else {
        format!("{} ticks", p.ticks)
    };
    let timing = match (p.deadline_misses, p.lateness_p50_us, p.lateness_p99_us, p.lateness_p999_us, p.lateness_max_us)
    {
        (Some(m), Some(a), Some(b), Some(c), Some(d)) => format!(
            ", {m} deadline misses, wake-up lateness p50 {a:.0} us, p99 {b:.0} us, p99.9 {c:.0} us, max {d:.0} us"
        ),
        _ => String::new(),
    };
    let bus = if p.bus_errors > 0 { format!(", {} bus errors", p.bus_errors) } else { String::new() };
    format!("  {:<16} {what}{timing}, {} dropped{bus}\n", p.process, p.dropped)
}

/// What deadline misses mean and what avoids them, when there were any.
fn deadline_hint(p: &ProcessSummary) -> Option<String> {
    let misses = p.deadline_misses.filter(|m| *m > 0)?;
    let share = misses as f64 / p.ticks.max(1) as f64 * 100.0;
    Some(format!(
        "  {misses} deadline misses ({share:.2} % of ticks): the {} woke more than one period late (the machine did not run it in time; \
the gait stays exact, the setpoints of those ticks came late). Fewer with --time-scale 1, a core of its own (--cpu, isolcpus) and SCHED_FIFO (run as root, without --no-rt).\n",
        p.process
    ))
}

/// `YYYYMMDDTHHMMSSZ` of now (UTC).
fn utc_stamp() -> String {
    let t = time::OffsetDateTime::now_utc();
    format!("{:04}{:02}{:02}T{:02}{:02}{:02}Z", t.year(), t.month() as u8, t.day(), t.hour(), t.minute(), t.second())
}

/// Runs the stack; exit 2 on bad input (nothing started).
pub fn run(args: RunArgs) -> anyhow::Result<ExitCode> {
    let instance = args.instance.clone().unwrap_or_else(|| "default".to_owned());
    if let Err(e) = wavecrab_messages::check_instance(&instance) {
        eprintln!("--instance: {e}");
        return Ok(ExitCode::from(2));
    }
    let (scenario_path, scenario) = match &args.scenario {
        Some(p) => match Scenario::load(p) {
            Ok(s) => (p.clone(), s),
            Err(e) => {
                eprintln!("{e}");
                return Ok(ExitCode::from(2));
            }
        },
        None => {
            let p = std::env::temp_dir().join(format!("wavecrab-{instance}-o-type.toml"));
            std::fs::write(&p, BUILT_IN).with_context(|| format!("writing {}", p.display()))?;
            let s = Scenario::from_toml_str(BUILT_IN, "o-type.toml")
                .map_err(|e| anyhow::anyhow!("built-in scenario: {e}"))?;
            (p, s)
        }
    };
    let cycles = args.cycles.unwrap_or(scenario.cycles);
    if cycles == 0 || cycles > 250 {
        eprintln!("--cycles must be from 1 to 250, got {cycles}");
        return Ok(ExitCode::from(2));
    }
    if let Some(d) = args.duration {
        if !(d.is_finite() && d > 0.0) {
            eprintln!("--duration-s must be a positive number of seconds, got {d}");
            return Ok(ExitCode::from(2));
        }
    }
    if let Err(e) = checked_debounce(args.debounce) {
        eprintln!("{e}");
        return Ok(ExitCode::from(2));
    }
    let rt = !(args.lockstep || args.no_rt);
    let place = match placement(&wavecrab_rt::allowed_cpus(), args.cpu) {
        Ok(p) if rt => p,
        Ok(_) => Placement { coordinator: None, peers: None },
        Err(e) => {
            eprintln!("{e}");
            return Ok(ExitCode::from(2));
        }
    };
    // A bad hardware description is refused before anything starts (no recording is made).
    let hw = match &args.hardware {
        Some(h) => match wavecrab_servo::hardware::Hardware::load(h) {
            Ok(hw) => Some(hw),
            Err(e) => {
                eprintln!("{e}");
                return Ok(ExitCode::from(2));
            }
        },
        None => None,
    };
    // Real buses run at the description's loop rate in real time; emulated ones can carry
    // no more cycles per second than it either (the bridge would hold, over budget).
    let (tick_hz, time_scale) = match &hw {
        Some(h) => (args.tick_hz.unwrap_or(h.loop_hz), args.time_scale.unwrap_or(1.0)),
        None => (args.tick_hz.unwrap_or(500.0), args.time_scale.unwrap_or(4.0)),
    };
    if !(tick_hz.is_finite() && (10.0..=20_000.0).contains(&tick_hz)) {
        eprintln!("--tick-hz must be from 10 to 20000, got {tick_hz}");
        return Ok(ExitCode::from(2));
    }
    if !(time_scale.is_finite() && time_scale > 0.0 && time_scale <= 1000.0) {
        eprintln!("--time-scale must be above 0 and at most 1000, got {time_scale}");
        return Ok(ExitCode::from(2));
    }
    if let (Some(h), false) = (&hw, args.lockstep) {
        if !args.emulate && (time_scale != 1.0 || tick_hz != h.loop_hz) {
            eprintln!(
                "--hardware {}: real buses run in real time at the description's loop-hz: --time-scale must be 1 and --tick-hz {} (got {time_scale} and {tick_hz})",
                h.file, h.loop_hz
            );
            return Ok(ExitCode::from(2));
        }
        if args.emulate && tick_hz * time_scale > h.loop_hz * (1.0 + 1e-9) {
            eprintln!(
                "--hardware {} --emulate: the buses carry {} cycles/s; --tick-hz {tick_hz} at --time-scale {time_scale} asks for {} (the bridge would hold the legs)",
                h.file,
                h.loop_hz,
                tick_hz * time_scale
            );
            return Ok(ExitCode::from(2));
        }
    }
    let bins = [
        binary("wavecrab-logger")?,
        binary("wavecrab-servo-bridge")?,
        binary("wavecrab-contact-monitor")?,
        binary("wavecrab-coordinator")?,
    ];
    let record = args
        .record
        .clone()
        .unwrap_or_else(|| PathBuf::from("recordings").join(format!("{}-{}.mcap", utc_stamp(), scenario.name)));
    if record.exists() {
        eprintln!(
            "--record {}: the file exists; a recording is never overwritten (choose another path or remove it)",
            record.display()
        );
        return Ok(ExitCode::from(2));
    }

    // One stack per instance: another one running there would mix its topics with ours.
    let ours = ["front-door", "coordinator", "servo-bridge", "contact-monitor", "logger"]
        .map(|p| format!("wavecrab-{instance}-{p}"));
    let running: Vec<String> = wavecrab_messages::ipc::nodes_of(&instance)
        .into_iter()
        .filter(|(name, alive)| *alive && ours.contains(name))
        .map(|(name, _)| name)
        .collect();
    if !running.is_empty() {
        eprintln!(
            "--instance {instance}: a stack is running there ({}); stop it, or pass --instance NAME",
            running.join(", ")
        );
        return Ok(ExitCode::from(2));
    }
    let stop = wavecrab_rt::termination_flag()?;
    let stack = Stack::open(&instance, "front-door")?;
    if args.instance.is_none() {
        eprintln!("wavecrab run: instance {instance} (wavecrab top and ctl find it without --instance)");
    } else {
        eprintln!("wavecrab run: instance {instance}");
    }
    let health_sub = stack.observer::<Health>(Topic::Health)?;
    let events_sub = stack.observer::<GaitEvent>(Topic::GaitEvents)?;
    let setpoints_sub = stack.observer::<Setpoints>(Topic::Setpoints)?;
    // On world-frame ground: what the paper measured, from the setpoints and the feedback.
    let mut meter = scenario
        .terrain
        .ground
        .is_declared()
        .then(|| crate::measure::LiveMeter::new(&scenario.params, scenario.terrain.clone()));
    let feedback_sub = match meter {
        Some(_) => Some(stack.observer::<Feedback>(Topic::Feedback)?),
        None => None,
    };
    // In lockstep nothing else paces the walk: the coordinator keeps within reach of what
    // this process has read (its progress, on the health topic), so that the walk's gait
    // events and measurements lose no sample however the machine shares its cores. Made
    // before any service starts, so that no publisher joins a control loop.
    let progress_pub = if args.lockstep { Some(stack.publisher::<Health>(Topic::Health)?) } else { None };
    let mut progress =
        Health { version: VERSION, process: process::FRONT_DOOR, state: state::RUNNING, ..Health::default() };

    let scen = scenario_path.display().to_string();
    let inst = instance.as_str();
    let mut children = Children { list: Vec::new() };
    let spawn = |bin: &Path, extra: &[&str]| -> anyhow::Result<Child> {
        use std::os::unix::process::CommandExt;
        Command::new(bin)
            .args(["--instance", inst])
            .args(extra)
            .stdin(Stdio::null())
            // Their own process group: a terminal's Ctrl-C reaches the front door only, which
            // then stops them in order (coordinator first, logger last).
            .process_group(0)
            .spawn()
            .with_context(|| format!("starting {}", bin.display()))
    };
    let record_s = record.display().to_string();
    let tick_hz_s = tick_hz.to_string();
    let scale = time_scale.to_string();
    // The coordinator ends the walk itself (at the same tick in every lockstep run).
    let end_s = match args.duration {
        Some(d) => d.to_string(),
        None => cycles.to_string(),
    };
    let end_flag = if args.duration.is_some() { "--end-time-s" } else { "--end-cycles" };
    let mut coord: Vec<&str> = vec!["--scenario", &scen, "--tick-hz", &tick_hz_s, end_flag, &end_s];
    let coord_cpu = place.coordinator.map(|c| c.to_string());
    let peer_cpu = place.peers.map(|c| c.to_string());
    let (coord_prio, bridge_prio, monitor_prio) =
        (COORDINATOR_PRIORITY.to_string(), BRIDGE_PRIORITY.to_string(), MONITOR_PRIORITY.to_string());
    if args.lockstep {
        coord.extend(["--lockstep", "--priority", "0", "--no-mlock"]);
    } else {
        coord.extend(["--time-scale", &scale]);
        if args.no_rt {
            coord.extend(["--priority", "0", "--no-mlock"]);
        } else {
            coord.extend(["--priority", &coord_prio]);
        }
    }
    if let Some(c) = &coord_cpu {
        coord.extend(["--cpu", c]);
    }
    let hardware_s =
        args.hardware.as_ref().map(|p| std::path::absolute(p).unwrap_or_else(|_| p.clone()).display().to_string());
    let mut bridge: Vec<&str> = vec!["--scenario", &scen];
    if let Some(h) = &hardware_s {
        bridge.extend(["--hardware", h]);
        if args.emulate {
            bridge.push("--emulate");
        }
    }
    let debounce_s = args.debounce.map(|d| d.to_string());
    let mut monitor: Vec<&str> = vec![];
    if let Some(d) = &debounce_s {
        monitor.extend(["--debounce", d]);
    }
    // The bridge and the monitor are on the control path: real time like the coordinator,
    // except in lockstep (ticks have no deadline) or with --no-rt.
    if rt {
        bridge.extend(["--priority", &bridge_prio]);
        monitor.extend(["--priority", &monitor_prio]);
    } else {
        bridge.extend(["--priority", "0", "--no-mlock"]);
        monitor.extend(["--priority", "0", "--no-mlock"]);
    }
    if let Some(c) = &peer_cpu {
        bridge.extend(["--cpu", c]);
        monitor.extend(["--cpu", c]);
    }
    // Each process's settings go into the recording's header (replay starts the same).
    let settings_path = std::env::temp_dir().join(format!("wavecrab-{instance}-settings.json"));
    let settings = serde_json::json!({
        "coordinator": coord,
        "servo-bridge": bridge,
        "contact-monitor": monitor,
    });
    std::fs::write(&settings_path, settings.to_string())
        .with_context(|| format!("writing {}", settings_path.display()))?;
    let settings_s = settings_path.display().to_string();
    let name_arg = if args.scenario.is_none() { "o-type" } else { scenario.name.as_str() };
    let logger: [&str; 8] =
        ["--record", &record_s, "--scenario", &scen, "--scenario-name", name_arg, "--settings", &settings_s];
    // Telemetry (an observer beside the logger, at normal priority) is checked like the others.
    let telemetry_args: Option<Vec<&str>> = args.telemetry.as_deref().map(|l| vec!["--scenario", &scen, "--listen", l]);
    let telemetry_bin = match &telemetry_args {
        Some(_) => Some(binary("wavecrab-telemetry")?),
        None => None,
    };
    // One validation path: each service runs the checks of its start (ranges, scenario,
    // hardware against the gait, bus budgets) with the arguments it is about to be started
    // with. A refusal starts nothing and leaves nothing behind.
    let mut checks: Vec<(&Path, &[&str])> =
        vec![(&bins[0], &logger[..]), (&bins[1], &bridge), (&bins[2], &monitor), (&bins[3], &coord)];
    if let (Some(bin), Some(a)) = (&telemetry_bin, &telemetry_args) {
        checks.push((bin, a));
    }
    for (bin, a) in checks {
        let out = Command::new(bin)
            .args(["--instance", inst])
            .args(a)
            .arg("--check-config")
            .stdin(Stdio::null())
            .output()
            .with_context(|| format!("checking {}", bin.display()))?;
        if !out.status.success() {
            let _ = std::fs::remove_file(&settings_path);
            if args.scenario.is_none() {
                let _ = std::fs::remove_file(&scenario_path);
            }
            eprint!("{}", String::from_utf8_lossy(&out.stderr));
            eprintln!("nothing was started");
            return Ok(ExitCode::from(2));
        }
    }
    children.list.push(("logger", spawn(&bins[0], &logger)?));
    if let (Some(bin), Some(a)) = (&telemetry_bin, &telemetry_args) {
        children.list.push(("telemetry", spawn(bin, a)?));
    }
    children.list.push(("servo-bridge", spawn(&bins[1], &bridge)?));
    children.list.push(("contact-monitor", spawn(&bins[2], &monitor)?));
    // The coordinator starts once the others report healthy.
    let mut seen = [false; 5];
    let t0 = Instant::now();
    while !(seen[process::LOGGER as usize]
        && seen[process::SERVO_BRIDGE as usize]
        && seen[process::CONTACT_MONITOR as usize])
    {
        if let Some((name, st)) = children.dead() {
            anyhow::bail!("{name} exited during start-up ({st})");
        }
        if t0.elapsed() > Duration::from_secs(30) || wavecrab_rt::terminated(&stop) {
            anyhow::bail!("the stack did not come up within 30 s");
        }
        std::thread::sleep(Duration::from_millis(20));
        while let Some(h) = health_sub.try_recv()? {
            if (h.process as usize) < seen.len() {
                seen[h.process as usize] = true;
            }
        }
    }
    children.list.push(("coordinator", spawn(&bins[3], &coord)?));

    let mut events: Vec<Event> = Vec::new();
    let mut last = Setpoints::default();
    let mut health: [Option<Health>; 5] = [None; 5];
    let mut last_progress = Instant::now();
    let tty = std::io::stderr().is_terminal();
    let mut failure = None;
    loop {
        // Often enough that the observers' buffers (1024 samples) hold what comes in between,
        // also while the logger relays a backlog at once.
        std::thread::sleep(Duration::from_millis(5));
        drain_events(&events_sub, &mut events)?;
        drain_motion(&setpoints_sub, &feedback_sub, &mut meter, &mut last)?;
        if let Some(p) = progress_pub.as_ref().filter(|_| last.tick > progress.tick) {
            progress.tick = last.tick;
            p.send(&progress)?;
        }
        drain_health(&health_sub, &mut health)?;
        if wavecrab_rt::terminated(&stop) {
            eprintln!("\nwavecrab run: interrupted, stopping the stack");
            break;
        }
        if let Some(st) = children.observer_ended() {
            eprintln!("\nwavecrab run: the telemetry service ended ({st}); the walk goes on without it");
        }
        if let Some((name, st)) = children.dead() {
            if name == "coordinator" && st.success() {
                // The walk ended: the coordinator stopped itself past its end.
                break;
            }
            failure = Some(format!("{name} exited unexpectedly ({st})"));
            break;
        }
        if let Some(h) = health[process::SERVO_BRIDGE as usize] {
            if h.reason == reason::SAFE_HOLD || h.reason == reason::OVER_BUDGET {
                failure = Some(format!(
                    "the servo bridge holds the legs: {}{} (its log says why)",
                    reason::name(h.reason),
                    if h.fault_bus > 0 {
                        format!(", device {} on bus {}", h.fault_device, h.fault_bus)
                    } else {
                        String::new()
                    }
                ));
                break;
            }
        }
        if last_progress.elapsed() >= Duration::from_secs(if tty { 1 } else { 5 }) {
            last_progress = Instant::now();
            let adaptations = events
                .iter()
                .filter(|e| {
                    matches!(
                        e.kind,
                        wavecrab_gait::EventKind::HollowControl { .. }
                            | wavecrab_gait::EventKind::ProtrusionControl { .. }
                    )
                })
                .count();
            let line = format!(
                "t {:7.1} s  cycle {:.2}  walked {:7.1} mm  LSM {:6.1} mm  stroke {:6.1} mm  adaptations {adaptations}",
                last.t_s, last.gait_time, last.travel_mm, last.lsm_mm, last.stroke_mm
            );
            if tty {
                eprint!("\r{line}");
            } else {
                eprintln!("{line}");
            }
        }
    }
    if tty {
        eprintln!();
    }
    // The logger last, once its relay brought the health every other process sent on its way
    // out (with its final tick count), or 3 s passed, or the logger itself is gone (nothing
    // more is relayed). A process that had already failed (a crash, a kill) sends nothing on
    // its way out: it is not waited for.
    let stopping = [process::COORDINATOR, process::SERVO_BRIDGE, process::CONTACT_MONITOR];
    let silent = stopping.map(|p| children.failed(process::name(p)));
    children.stop_all_but_logger();
    let deadline = Instant::now() + Duration::from_secs(3);
    loop {
        drain_events(&events_sub, &mut events)?;
        drain_motion(&setpoints_sub, &feedback_sub, &mut meter, &mut last)?;
        drain_health(&health_sub, &mut health)?;
        let told = stopping
            .iter()
            .zip(silent)
            .all(|(p, silent)| silent || health[*p as usize].is_none_or(|h| h.state == state::STOPPING));
        if told || Instant::now() >= deadline || children.exited("logger") {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    children.stop_all();
    // What the logger relayed on its own way out.
    std::thread::sleep(Duration::from_millis(50));
    drain_health(&health_sub, &mut health)?;
    drain_events(&events_sub, &mut events)?;
    drain_motion(&setpoints_sub, &feedback_sub, &mut meter, &mut last)?;
    let end = End { t_s: last.t_s, gait_time: last.gait_time, travel_mm: last.travel_mm, tick: last.tick };
    let mut report =
        build_report(&scenario, RunOptions::new(tick_hz, cycles), events, Vec::new(), end, 0, Default::default());
    let odometry_gaps = meter.as_ref().map(|m| m.gaps());
    let samples_lost = meter.as_ref().map(|m| m.lost());
    report.measured = meter.map(crate::measure::LiveMeter::finish);
    let processes: Vec<ProcessSummary> =
        [process::COORDINATOR, process::SERVO_BRIDGE, process::CONTACT_MONITOR, process::LOGGER]
            .iter()
            .filter_map(|p| health[*p as usize].map(|h| (p, h)))
            .map(|(p, h)| {
                // Only the coordinator paces itself, and only by the wall clock.
                let paced = *p == process::COORDINATOR && !args.lockstep;
                let us = |ns: u64| paced.then_some(ns as f64 / 1e3);
                ProcessSummary {
                    process: process::name(*p),
                    ticks: h.tick,
                    deadline_misses: paced.then_some(h.deadline_misses),
                    lateness_p50_us: us(h.lateness_p50_ns),
                    lateness_p99_us: us(h.lateness_p99_ns),
                    lateness_p999_us: us(h.lateness_p999_ns),
                    lateness_max_us: us(h.lateness_max_ns),
                    dropped: h.dropped,
                    loop_allocations: h.loop_allocations,
                    rt_granted: h.rt_granted != 0,
                    bus_errors: h.bus_errors,
                    reason: reason::name(h.reason),
                }
            })
            .collect();
    let coordinator = health[process::COORDINATOR as usize];
    let legs = scenario.params.legs;
    let summary = RunSummary {
        mode: if args.lockstep { "lockstep" } else { "real_time" },
        instance: &instance,
        recording: record_s.clone(),
        report: &report,
        processes,
        landings: coordinator.map_or(Vec::new(), |h| h.landings[..legs].to_vec()),
        landing_edges_mm: wavecrab_messages::LANDING_EDGES_MM,
        landing_tolerance_mm: coordinator.map_or(f64::NAN, |h| h.landing_tolerance_mm),
        leg_odometry_gaps: odometry_gaps,
        measured_samples_lost: samples_lost,
    };
    let text = crate::human_summary(&report);
    let mut human = text;
    for p in &summary.processes {
        human.push_str(&process_line(p));
    }
    if let Some(hint) = summary.processes.iter().find_map(deadline_hint) {
        human.push_str(&hint);
    }
    if let Some(h) = &coordinator {
        human.push_str(&format!(
            "  landings against their planned ends (mm of descent, early positive; on time within {:.4} mm):\n",
            h.landing_tolerance_mm
        ));
        for l in crate::landings::lines(h, legs) {
            human.push_str(&format!("    {l}\n"));
        }
    }
    if let Some(lost) = samples_lost.filter(|n| *n > 0) {
        human.push_str(&format!(
            "  measurements: {lost} setpoints and feedback samples did not reach them (relayed to observers \
             only in part while the logger caught up)\n"
        ));
    }
    if let Some(gaps) = odometry_gaps.filter(|g| *g > 0) {
        human.push_str(&format!(
            "  leg odometry: {gaps} feedback samples not paired with the previous one (lost on the way): \
             their steps are missing from the measured travel\n"
        ));
    }
    human.push_str(&format!("  recording: {record_s}\n"));
    crate::print_human(args.json.as_deref(), &human);
    if let Some(dest) = &args.json {
        crate::write_json(dest, &summary)?;
    }
    if args.scenario.is_none() {
        let _ = std::fs::remove_file(&scenario_path);
    }
    let _ = std::fs::remove_file(&settings_path);
    if let Some(f) = failure {
        eprintln!("wavecrab run: {f}");
        return Ok(ExitCode::FAILURE);
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_coordinator_gets_a_cpu_of_its_own_and_the_peers_share_another() {
        let p = |allowed: &[usize], cpu| placement(allowed, cpu);
        assert_eq!(p(&[0, 1], None), Ok(Placement { coordinator: Some(1), peers: Some(0) }));
        assert_eq!(p(&[0, 1, 2, 3], Some(0)), Ok(Placement { coordinator: Some(0), peers: Some(1) }));
        // A cpuset that leaves out CPU 0 and 1.
        assert_eq!(p(&[2, 5, 7], None), Ok(Placement { coordinator: Some(7), peers: Some(2) }));
        // One CPU: nothing pinned unless asked; asked, the peers cannot go elsewhere.
        assert_eq!(p(&[3], None), Ok(Placement { coordinator: None, peers: None }));
        assert_eq!(p(&[3], Some(3)), Ok(Placement { coordinator: Some(3), peers: None }));
        let e = p(&[0, 1], Some(4)).unwrap_err();
        assert!(e.contains("--cpu 4") && e.contains("[0, 1]"), "{e}");
    }

    #[test]
    fn the_deployed_priorities_put_the_bridge_above_the_coordinator_and_the_monitor_below() {
        let conf: toml::Table = include_str!("../../deploy/etc/wavecrab.toml").parse().unwrap();
        let prio = |t: &str| conf[t]["priority"].as_integer().unwrap() as i32;
        assert_eq!(prio("coordinator"), COORDINATOR_PRIORITY);
        assert_eq!(prio("servo-bridge"), BRIDGE_PRIORITY);
        assert_eq!(prio("contact-monitor"), MONITOR_PRIORITY);
    }

    fn summary(process: u8, misses: Option<u64>) -> ProcessSummary {
        let t = misses.map(|_| 12.0);
        ProcessSummary {
            process: process::name(process),
            ticks: 110_000,
            deadline_misses: misses,
            lateness_p50_us: t,
            lateness_p99_us: t,
            lateness_p999_us: t,
            lateness_max_us: t,
            dropped: 0,
            loop_allocations: 0,
            rt_granted: false,
            bus_errors: 0,
            reason: "none",
        }
    }

    #[test]
    fn the_summary_prints_only_measured_values_and_explains_misses() {
        let bridge = process_line(&summary(process::SERVO_BRIDGE, None));
        assert!(!bridge.contains("lateness") && !bridge.contains("deadline"), "{bridge}");
        let logger = process_line(&summary(process::LOGGER, None));
        assert!(logger.contains("recorded through tick 110000"), "{logger}");
        let coord = process_line(&summary(process::COORDINATOR, Some(153)));
        assert!(coord.contains("153 deadline misses, wake-up lateness p50 12 us"), "{coord}");
        assert!(deadline_hint(&summary(process::COORDINATOR, Some(0))).is_none());
        let hint = deadline_hint(&summary(process::COORDINATOR, Some(153))).unwrap();
        assert!(
            hint.contains("153 deadline misses (0.14 % of ticks)")
                && hint.contains("--time-scale 1")
                && hint.contains("--cpu"),
            "{hint}"
        );
    }
}
