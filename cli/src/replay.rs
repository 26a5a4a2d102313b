//! `wavecrab replay`: re-runs a recording.
//!
//! - `--check`: the coordinator's gait engine on the recorded engine inputs (the contact
//!   batches each tick consumed, and the operator commands it applied, both recorded with the
//!   setpoints), every produced setpoint and gait event compared with the recorded one.
//! - `--against fake`: the recorded setpoints played into a fresh fake servo bridge and
//!   contact monitor (the real processes, started with the recorded settings), their contact
//!   events compared with the recorded ones, tick by tick.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use wavecrab_gait::{ContactReport, Vec3, Walk};
use wavecrab_messages::ipc::Stack;
use wavecrab_messages::{
    command_kind, process, ContactBatch, ContactEvent, CoordinatorConfig, GaitEvent, Health, Setpoints, Topic, MAX_LEGS,
};
use wavecrab_recording::{read, Recording};
use wavecrab_sim::Scenario;

/// What to replay against.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum Against {
    /// The fake servo bridge and the contact monitor, as real processes.
    Fake,
}

/// Outcome of a replay: `Ok(None)` identical, `Ok(Some(text))` the first difference.
pub type Outcome = anyhow::Result<Option<String>>;

fn scenario_of(rec: &Recording) -> anyhow::Result<Scenario> {
    let h =
        rec.header.as_ref().with_context(|| format!("{}: no header: not a wavecrab recording", rec.path.display()))?;
    if h.scenario_toml.is_empty() {
        bail!(
            "{}: the header holds no scenario (recorded without --scenario): nothing to replay against",
            rec.path.display()
        );
    }
    Scenario::from_toml_str(&h.scenario_toml, &format!("{} (header scenario)", rec.path.display()))
        .map_err(|e| anyhow::anyhow!("{e}"))
}

fn same(a: f64, b: f64) -> bool {
    a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())
}

/// The first field in which two setpoints differ, with both values.
fn diff(recorded: &Setpoints, replayed: &Setpoints) -> Option<String> {
    let mut f: Vec<(String, f64, f64)> = vec![
        ("tick".into(), recorded.tick as f64, replayed.tick as f64),
        ("legs".into(), recorded.legs as f64, replayed.legs as f64),
        ("t_s".into(), recorded.t_s, replayed.t_s),
        ("mode".into(), recorded.mode as f64, replayed.mode as f64),
    ];
    for i in 0..(recorded.legs as usize).min(MAX_LEGS) {
        let (a, b) = (recorded.foot_mm[i], replayed.foot_mm[i]);
        f.push((format!("leg_state[{i}]"), recorded.leg_state[i] as f64, replayed.leg_state[i] as f64));
        f.push((format!("foot_mm[{i}].x"), a.x, b.x));
        f.push((format!("foot_mm[{i}].y"), a.y, b.y));
        f.push((format!("foot_mm[{i}].z"), a.z, b.z));
        f.push((format!("local_phase[{i}]"), recorded.local_phase[i], replayed.local_phase[i]));
    }
    f.extend([
        ("stroke_mm".into(), recorded.stroke_mm, replayed.stroke_mm),
        ("period_s".into(), recorded.period_s, replayed.period_s),
        ("speed_mm_s".into(), recorded.speed_mm_s, replayed.speed_mm_s),
        ("lsm_mm".into(), recorded.lsm_mm, replayed.lsm_mm),
        ("travel_mm".into(), recorded.travel_mm, replayed.travel_mm),
        ("gait_time".into(), recorded.gait_time, replayed.gait_time),
    ]);
    f.into_iter()
        .find(|(_, a, b)| !same(*a, *b))
        .map(|(name, a, b)| format!("field {name}: recorded {a:?}, replayed {b:?}"))
}

fn event_key(e: &GaitEvent) -> (u64, u8, u8, u8, [u64; 4], u64, u64, u64) {
    (
        e.tick,
        e.kind,
        e.leg,
        e.code,
        e.values.map(f64::to_bits),
        e.t_s.to_bits(),
        e.lsm_before_mm.to_bits(),
        e.lsm_after_mm.to_bits(),
    )
}

/// The recorded setpoints, one per tick. The coordinator sends its first setpoints again
/// while nothing has come back (a reader may have joined late), so the logger can hold the
/// same tick twice; a repeat is dropped when it is the same sample, and is an error when it
/// is not.
pub(crate) fn recorded_setpoints(rec: &Recording, run: u64) -> anyhow::Result<Vec<Setpoints>> {
    let mut out: Vec<Setpoints> = Vec::new();
    for (i, m) in rec.of("setpoints").enumerate() {
        let sp: Setpoints = m.decode().map_err(|e| anyhow::anyhow!("{}: {e}", rec.path.display()))?;
        if sp.run_id != run {
            continue;
        }
        if let Some(last) = out.last() {
            if sp.tick == last.tick {
                let same = Setpoints { publish_mono_ns: last.publish_mono_ns, ..sp };
                // NaN-free comparison of the recorded values: the JSON text is the sample.
                if serde_json::to_value(same).ok() != serde_json::to_value(last).ok() {
                    bail!(
                        "{}: setpoints message {i}: tick {} recorded twice with different contents",
                        rec.path.display(),
                        sp.tick
                    );
                }
                continue;
            }
        }
        out.push(sp);
    }
    Ok(out)
}

/// The coordinator runs in a recording, in the order they began (a coordinator restarted
/// while the logger kept recording starts a new one).
pub(crate) fn runs(rec: &Recording) -> anyhow::Result<Vec<u64>> {
    let mut runs: Vec<u64> = Vec::new();
    for m in rec.of("setpoints") {
        let sp: Setpoints = m.decode().map_err(|e| anyhow::anyhow!("{}: {e}", rec.path.display()))?;
        if !runs.contains(&sp.run_id) {
            runs.push(sp.run_id);
        }
    }
    Ok(runs)
}

/// The samples of coordinator run `run`.
fn of_run<T>(all: Vec<T>, run: u64, run_of: impl Fn(&T) -> u64) -> Vec<T> {
    all.into_iter().filter(|x| run_of(x) == run).collect()
}

/// `--check`: the engine on the recorded inputs of coordinator run `run`.
pub fn check(rec: &Recording, run: u64) -> Outcome {
    let scenario = scenario_of(rec)?;
    let mut config: Option<CoordinatorConfig> = None;
    for m in rec.of("config") {
        let c: CoordinatorConfig = m.decode().map_err(|e| anyhow::anyhow!("{}: {e}", rec.path.display()))?;
        if c.run_id == run {
            config = Some(c);
            break;
        }
    }
    let config = config
        .with_context(|| format!("{}: no coordinator config of run {run} in the recording", rec.path.display()))?;
    let setpoints = recorded_setpoints(rec, run)?;
    let batches = of_run(rec.decode::<ContactBatch>("contacts")?, run, |b| b.run_id);
    let events = of_run(rec.decode::<GaitEvent>("gait_events")?, run, |e| e.run_id);
    let Some(first) = setpoints.first() else {
        bail!("{}: no setpoints recorded", rec.path.display());
    };
    if first.tick != 1 {
        bail!(
            "{}: the setpoints start at tick {}: a replay needs them from tick 1 (was the logger started after the coordinator?)",
            rec.path.display(),
            first.tick
        );
    }
    // The run began where the robot stood (recorded), and moved its feet to the initial pose
    // first when they were elsewhere.
    let legs = scenario.params.legs;
    let mut start = [Vec3::zeros(); wavecrab_messages::MAX_LEGS];
    for (i, p) in config.start_pose_mm.iter().enumerate().take(legs) {
        start[i] = (*p).into();
    }
    let on_ground = config.start_loaded.map(|l| l != 0);
    // The landing tolerance the coordinator ran with (what its sensors called for).
    let mut params = scenario.params;
    params.touchdown_tolerance_mm = config.landing_tolerance_mm;
    let mut walk = Walk::new(
        params,
        config.tick_hz,
        config.contact_latency_ticks,
        (config.reposition_ticks > 0).then_some((&start[..legs], &on_ground[..legs])),
    )
    .map_err(|e| anyhow::anyhow!("{}: the recorded start pose: {e}", rec.path.display()))?;
    if walk.reposition_ticks() != config.reposition_ticks {
        bail!(
            "{}: the recorded start pose takes {} ticks to reposition here, {} in the recording",
            rec.path.display(),
            walk.reposition_ticks(),
            config.reposition_ticks
        );
    }
    let mut next_batch = 0usize;
    let mut through = 0u64;
    let mut produced: Vec<GaitEvent> = Vec::new();
    let mut inputs: Vec<ContactReport> = Vec::new();
    for (k, sp) in setpoints.iter().enumerate() {
        if sp.tick != k as u64 + 1 {
            return Ok(Some(format!(
                "the recording has no setpoints for tick {}: the engine cannot be replayed past it",
                k + 1
            )));
        }
        inputs.clear();
        while next_batch < batches.len() && batches[next_batch].tick <= sp.contacts_through_tick {
            let b = &batches[next_batch];
            if b.tick <= through {
                next_batch += 1;
                continue;
            }
            let mut buf = [ContactReport { leg: 1, t_s: 0.0, pos_mm: Default::default() }; MAX_LEGS];
            let n = b.touchdowns(&mut buf);
            inputs.extend_from_slice(&buf[..n]);
            next_batch += 1;
        }
        if sp.contacts_through_tick > through {
            let recorded_through = batches[..next_batch].last().map(|b| b.tick).unwrap_or(0);
            if recorded_through < sp.contacts_through_tick {
                return Ok(Some(format!(
                    "tick {}: the coordinator had contact batches through tick {}, the recording only through {}: a contact batch was lost",
                    sp.tick, sp.contacts_through_tick, recorded_through
                )));
            }
            through = sp.contacts_through_tick;
        }
        for (kind, value) in sp.commands_applied.iter().zip(sp.command_values) {
            match *kind {
                0 => {}
                command_kind::START => {
                    walk.engine_mut().request_start();
                }
                command_kind::STOP => walk.engine_mut().request_stop(),
                command_kind::ASSUME_GROUND => walk.assume_ground(value != 0.0),
                command_kind::SET_SPEED => {
                    let _ = walk.engine_mut().request_speed(value);
                }
                command_kind::SET_CRAB_ANGLE => {
                    let _ = walk.request_crab_angle(value);
                }
                k => bail!("tick {}: unknown command kind {k} in the recording", sp.tick),
            }
        }
        let out = walk.step(&inputs);
        let mine = Setpoints::from_output(out);
        if let Some(d) = diff(sp, &mine) {
            return Ok(Some(format!("first difference at tick {}: {d}", sp.tick)));
        }
        for e in out.events.as_slice() {
            produced.push(GaitEvent::from_event(out.tick, e));
        }
    }
    let last_tick = setpoints.last().map(|s| s.tick).unwrap_or(0);
    let recorded: Vec<&GaitEvent> = events.iter().filter(|e| e.tick <= last_tick).collect();
    for (i, mine) in produced.iter().enumerate() {
        match recorded.get(i) {
            Some(r) if event_key(r) == event_key(mine) => {}
            Some(r) => {
                return Ok(Some(format!(
                    "first difference at tick {}: gait event {} recorded {:?}, replayed {:?}",
                    mine.tick.min(r.tick),
                    i + 1,
                    r.to_event(),
                    mine.to_event()
                )))
            }
            None => {
                return Ok(Some(format!(
                    "first difference at tick {}: gait event {} ({:?}) is not in the recording",
                    mine.tick,
                    i + 1,
                    mine.to_event()
                )))
            }
        }
    }
    if recorded.len() > produced.len() {
        let r = recorded[produced.len()];
        return Ok(Some(format!(
            "first difference at tick {}: recorded gait event {} ({:?}) was not produced",
            r.tick,
            produced.len() + 1,
            r.to_event()
        )));
    }
    println!("identical: {} setpoints (ticks 1 to {last_tick}) and {} gait events", setpoints.len(), produced.len());
    Ok(None)
}

fn events_of(b: &ContactBatch) -> impl Iterator<Item = (u64, ContactEvent)> + '_ {
    b.events[..(b.count as usize).min(MAX_LEGS)].iter().map(move |e| (b.tick, *e))
}

fn kind_name(k: u8) -> &'static str {
    match k {
        wavecrab_messages::contact_kind::TOUCH_DOWN => "touch-down",
        wavecrab_messages::contact_kind::EARLY_CONTACT => "early contact",
        wavecrab_messages::contact_kind::NO_CONTACT => "no contact",
        _ => "unknown",
    }
}

/// `--against fake`: recorded setpoints of coordinator run `run` into the real bridge and
/// monitor.
pub fn against_fake(rec: &Recording, run: u64) -> Outcome {
    // The recorded scenario must parse: the bridge is started with it.
    scenario_of(rec)?;
    let header = rec.header.as_ref().expect("scenario_of checked it");
    let setpoints = recorded_setpoints(rec, run)?;
    let batches = of_run(rec.decode::<ContactBatch>("contacts")?, run, |b| b.run_id);
    if setpoints.is_empty() {
        bail!("{}: no setpoints recorded", rec.path.display());
    }
    let instance = format!("replay-{}", std::process::id());
    let scen_path: PathBuf = std::env::temp_dir().join(format!("wavecrab-{instance}-scenario.toml"));
    std::fs::write(&scen_path, &header.scenario_toml).with_context(|| format!("writing {}", scen_path.display()))?;
    let scen_s = scen_path.display().to_string();
    // The recorded settings, with the scenario replaced by the recorded text.
    let settings = |name: &str| -> Vec<String> {
        let mut a = header.processes.get(name).cloned().unwrap_or_default();
        if let Some(i) = a.iter().position(|x| x == "--scenario") {
            if i + 1 < a.len() {
                a[i + 1] = scen_s.clone();
            }
        } else if name == "servo-bridge" {
            a.extend(["--scenario".to_owned(), scen_s.clone()]);
        }
        // Replay steps tick by tick, with no deadline: no real-time scheduling, pinning or
        // locked memory, whatever the recorded run asked for.
        let mut kept = Vec::with_capacity(a.len() + 3);
        let mut it = a.into_iter();
        while let Some(x) = it.next() {
            match x.as_str() {
                "--priority" | "--cpu" => {
                    it.next();
                }
                "--no-mlock" | "--require-rt" => {}
                _ => kept.push(x),
            }
        }
        kept.extend(["--priority".to_owned(), "0".to_owned(), "--no-mlock".to_owned()]);
        kept
    };
    let stack = Stack::open(&instance, "replay")?;
    let setpoints_pub = stack.publisher::<Setpoints>(Topic::Setpoints)?;
    let contacts_sub = stack.polled_subscriber::<ContactBatch>(Topic::Contacts)?;
    let health_sub = stack.polled_subscriber::<Health>(Topic::Health)?;
    let spawn = |bin: &Path, args: &[String]| -> anyhow::Result<Child> {
        use std::os::unix::process::CommandExt;
        Command::new(bin)
            .args(["--instance", &instance])
            .args(args)
            .stdin(Stdio::null())
            .process_group(0)
            .spawn()
            .with_context(|| format!("starting {}", bin.display()))
    };
    let mut procs = crate::run::Children { list: Vec::new() };
    procs.list.push(("servo-bridge", spawn(&crate::run::binary("wavecrab-servo-bridge")?, &settings("servo-bridge"))?));
    procs.list.push((
        "contact-monitor",
        spawn(&crate::run::binary("wavecrab-contact-monitor")?, &settings("contact-monitor"))?,
    ));
    let t0 = Instant::now();
    let (mut bridge, mut monitor) = (false, false);
    while !(bridge && monitor) {
        if let Some((name, st)) = procs.dead() {
            bail!("{name} exited during start-up ({st})");
        }
        if t0.elapsed() > Duration::from_secs(30) {
            bail!("the servo bridge and contact monitor did not come up within 30 s");
        }
        std::thread::sleep(Duration::from_millis(20));
        while let Some(h) = health_sub.try_recv()? {
            bridge |= h.process == process::SERVO_BRIDGE;
            monitor |= h.process == process::CONTACT_MONITOR;
        }
    }
    let mut replayed: Vec<(u64, ContactEvent)> = Vec::new();
    for sp in &setpoints {
        setpoints_pub.send(sp)?;
        let sent = Instant::now();
        let mut last_send = sent;
        'wait: loop {
            while let Some(b) = contacts_sub.try_recv()? {
                replayed.extend(events_of(&b));
                if b.tick >= sp.tick {
                    break 'wait;
                }
            }
            if sent.elapsed() > Duration::from_secs(30) {
                bail!("no contact batch for tick {} within 30 s", sp.tick);
            }
            if last_send.elapsed() > Duration::from_secs(1) {
                // A reader that joined late: send again (the bridge ignores re-sent ticks).
                setpoints_pub.send(sp)?;
                last_send = Instant::now();
            }
            wavecrab_rt::sleep_until_ns(wavecrab_rt::now_ns() + 20_000);
        }
    }
    drop(procs);
    let _ = std::fs::remove_file(&scen_path);
    let last_tick = setpoints.last().map(|s| s.tick).unwrap_or(0);
    let recorded: Vec<(u64, ContactEvent)> =
        batches.iter().filter(|b| b.tick <= last_tick).flat_map(events_of).collect();
    let n = recorded.len().max(replayed.len());
    for i in 0..n {
        let (r, p) = (recorded.get(i), replayed.get(i));
        let same_event = match (r, p) {
            (Some((rt, re)), Some((pt, pe))) => rt == pt && re.leg == pe.leg && re.kind == pe.kind,
            _ => false,
        };
        if !same_event {
            let show = |e: Option<&(u64, ContactEvent)>| match e {
                Some((t, e)) => format!("leg {} {} at tick {t}", e.leg, kind_name(e.kind)),
                None => "nothing".to_owned(),
            };
            let tick = r.map(|x| x.0).into_iter().chain(p.map(|x| x.0)).min().unwrap_or(0);
            return Ok(Some(format!(
                "first difference at tick {tick}: contact event {} recorded {}, replayed {}",
                i + 1,
                show(r),
                show(p)
            )));
        }
    }
    println!(
        "identical: {} contact events reproduced at the same ticks over {} setpoints",
        recorded.len(),
        setpoints.len()
    );
    Ok(None)
}

/// `wavecrab replay FILE (--check | --against fake)`: exit 0 identical, 1 different.
pub fn command(file: &Path, check_only: bool, against: Option<Against>) -> anyhow::Result<bool> {
    let rec = read(file)?;
    if let Some(t) = &rec.truncated {
        eprintln!("{}: the file is truncated ({}): replaying what it holds", file.display(), t.reason);
    }
    let runs = runs(&rec)?;
    if runs.is_empty() {
        bail!("{}: no setpoints recorded", file.display());
    }
    let mut ok = true;
    for (k, &run) in runs.iter().enumerate() {
        if runs.len() > 1 {
            println!("coordinator run {} of {} (run {run}):", k + 1, runs.len());
        }
        if check_only {
            if let Some(d) = check(&rec, run)? {
                println!("different: {d}");
                ok = false;
            }
        }
        if let Some(Against::Fake) = against {
            if let Some(d) = against_fake(&rec, run)? {
                println!("different (against fake): {d}");
                ok = false;
            }
        }
    }
    Ok(ok)
}
