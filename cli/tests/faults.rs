//! Fault injection against the real processes, started one by one as systemd would start
//! them: kill -9 of each in turn while walking, a hung coordinator (SIGSTOP), NaN and
//! out-of-volume setpoints, a flooded topic, a bouncing and a stuck contact sensor. Each test
//! watches the stack's own topics (health, setpoints, feedback) from this process, and the
//! recordings must lose no sample but those a dead process never produced.

mod common;

use std::collections::HashMap;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::{inst, scenario, tmp};
use wavecrab_messages::ipc::Stack;
use wavecrab_messages::{process, reason, state, Feedback, Health, Setpoints, Topic, VERSION};

const SERVICES: [&str; 4] = ["logger", "servo-bridge", "contact-monitor", "coordinator"];

/// The logger's arguments: recording to `rec`, with the scenario in its header.
fn logger(rec: &Path, scen: &str) -> (&'static str, Vec<String>) {
    ("logger", args(&["--record", &rec.display().to_string(), "--scenario", scen]))
}

/// A coordinator at 5x the wall clock (a 0.4 ms period) with a 200 ms feedback timeout,
/// at normal priority.
fn coordinator_at_5x(scen: &str) -> Vec<String> {
    args(&[
        "--scenario",
        scen,
        "--time-scale",
        "5",
        "--priority",
        "0",
        "--no-mlock",
        "--feedback-timeout-periods",
        "500",
    ])
}

fn args(list: &[&str]) -> Vec<String> {
    list.iter().map(|s| s.to_string()).collect()
}

/// The four services of one instance, each started, killed and restarted on its own.
struct Services {
    instance: String,
    args: HashMap<&'static str, Vec<String>>,
    children: HashMap<&'static str, Child>,
}

impl Services {
    fn new(instance: &str, args: &[(&'static str, Vec<String>)]) -> Self {
        Self { instance: instance.to_owned(), args: args.iter().cloned().collect(), children: HashMap::new() }
    }

    fn start(&mut self, service: &'static str) {
        let mut a = vec!["--instance".to_owned(), self.instance.clone()];
        a.extend(self.args.get(service).cloned().unwrap_or_default());
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(tmp(&format!("{}-{service}.log", self.instance)))
            .unwrap();
        let child =
            Command::new(common::service_exe(service)).args(&a).stdout(Stdio::null()).stderr(log).spawn().unwrap();
        self.children.insert(service, child);
    }

    /// Starts the whole stack: the logger first, and the others once it reports (its
    /// subscribers exist), so that it records each run from its first tick.
    fn start_all(&mut self, watch: &Watch) {
        self.start("logger");
        watch.wait_for("the logger is up", Duration::from_secs(30), |s| s.health_of(process::LOGGER).is_some());
        for s in SERVICES.iter().filter(|s| **s != "logger") {
            self.start(s);
        }
    }

    fn signal(&mut self, service: &str, sig: i32) {
        let pid = self.children[service].id() as i32;
        // SAFETY: kill() with the pid of our own child and a valid signal.
        unsafe { libc::kill(pid, sig) };
        if sig == libc::SIGKILL || sig == libc::SIGTERM {
            let _ = self.children.get_mut(service).unwrap().wait();
            self.children.remove(service);
        }
    }

    /// Waits up to `timeout` for `service` to exit by itself; its exit status.
    fn exited_within(&mut self, service: &str, timeout: Duration) -> Option<std::process::ExitStatus> {
        let start = Instant::now();
        while start.elapsed() < timeout {
            if let Some(st) = self.children.get_mut(service).unwrap().try_wait().unwrap() {
                self.children.remove(service);
                return Some(st);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }

    fn log(&self, service: &str) -> String {
        std::fs::read_to_string(tmp(&format!("{}-{service}.log", self.instance))).unwrap_or_default()
    }
}

impl Drop for Services {
    fn drop(&mut self) {
        // Coordinator first, logger last: nothing new is commanded while the rest stop.
        for s in SERVICES.iter().rev() {
            if self.children.contains_key(s) {
                let pid = self.children[s].id() as i32;
                // SAFETY: kill() with the pid of our own child and a valid signal.
                unsafe {
                    libc::kill(pid, libc::SIGCONT);
                    libc::kill(pid, libc::SIGTERM);
                }
                let _ = self.children.get_mut(s).unwrap().wait();
            }
        }
    }
}

/// What this process has seen of the stack.
#[derive(Debug, Default, Clone)]
struct Seen {
    health: HashMap<u8, Health>,
    setpoints: Option<Setpoints>,
    runs: Vec<u64>,
    /// Modes seen per run.
    modes: HashMap<u64, Vec<u8>>,
    /// (process, reason) pairs seen on health.
    reasons: Vec<(u8, u8)>,
    /// Feedback samples, and those with a foot NaN or outside every sane bound.
    feedback: u64,
    bad_feedback: u64,
    last_feedback: Option<Feedback>,
}

impl Seen {
    fn health_of(&self, p: u8) -> Option<&Health> {
        self.health.get(&p)
    }

    fn run(&self) -> u64 {
        self.runs.last().copied().unwrap_or(0)
    }
}

/// Watches health, setpoints and feedback of an instance from a thread of this process.
struct Watch {
    seen: Arc<Mutex<Seen>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Watch {
    /// Through the logger's relay, as every observer reads a running stack.
    fn new(instance: &str) -> Self {
        Self::start(instance, true)
    }

    /// For a rig without a logger: its reader places are free, and the watch takes them.
    fn in_loggers_place(instance: &str) -> Self {
        Self::start(instance, false)
    }

    fn start(instance: &str, observe: bool) -> Self {
        let seen = Arc::new(Mutex::new(Seen::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let (s2, st2, i2) = (seen.clone(), stop.clone(), instance.to_owned());
        let thread = std::thread::spawn(move || {
            let stack = Stack::open_with(&i2, "fault-watch", false).unwrap();
            let (health, sps, fbs) = if observe {
                (
                    stack.observer::<Health>(Topic::Health).unwrap(),
                    stack.observer::<Setpoints>(Topic::Setpoints).unwrap(),
                    stack.observer::<Feedback>(Topic::Feedback).unwrap(),
                )
            } else {
                (
                    stack.polled_subscriber::<Health>(Topic::Health).unwrap(),
                    stack.polled_subscriber::<Setpoints>(Topic::Setpoints).unwrap(),
                    stack.polled_subscriber::<Feedback>(Topic::Feedback).unwrap(),
                )
            };
            while !st2.load(Ordering::Relaxed) {
                {
                    let mut s = s2.lock().unwrap();
                    while let Ok(Some(h)) = health.try_recv() {
                        if !s.reasons.contains(&(h.process, h.reason)) {
                            s.reasons.push((h.process, h.reason));
                        }
                        s.health.insert(h.process, h);
                    }
                    while let Ok(Some(sp)) = sps.try_recv() {
                        if sp.version != VERSION {
                            continue;
                        }
                        if !s.runs.contains(&sp.run_id) {
                            s.runs.push(sp.run_id);
                        }
                        let modes = s.modes.entry(sp.run_id).or_default();
                        if modes.last() != Some(&sp.mode) {
                            modes.push(sp.mode);
                        }
                        s.setpoints = Some(sp);
                    }
                    while let Ok(Some(fb)) = fbs.try_recv() {
                        s.feedback += 1;
                        let bad = (0..fb.legs as usize).any(|i| {
                            ![fb.foot_mm[i].x, fb.foot_mm[i].y, fb.foot_mm[i].z]
                                .iter()
                                .all(|v| v.is_finite() && v.abs() < 2000.0)
                        });
                        s.bad_feedback += bad as u64;
                        s.last_feedback = Some(fb);
                    }
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        });
        Self { seen, stop, thread: Some(thread) }
    }

    fn now(&self) -> Seen {
        self.seen.lock().unwrap().clone()
    }

    /// Waits up to `timeout` for `pred`; panics with `what` and the last state otherwise.
    fn wait_for(&self, what: &str, timeout: Duration, pred: impl Fn(&Seen) -> bool) -> Seen {
        let start = Instant::now();
        loop {
            let s = self.now();
            if pred(&s) {
                return s;
            }
            if start.elapsed() > timeout {
                let h: Vec<String> = s
                    .health
                    .values()
                    .map(|h| format!("process {} state {} reason {} tick {}", h.process, h.state, h.reason, h.tick))
                    .collect();
                panic!(
                    "{what}: not within {timeout:?}. health: {h:?}; last setpoints tick {:?} mode {:?} run {:?}; runs {:?}; reasons {:?}",
                    s.setpoints.map(|p| p.tick),
                    s.setpoints.map(|p| p.mode),
                    s.setpoints.map(|p| p.run_id),
                    s.runs,
                    s.reasons
                );
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Waits until the current run's setpoints advance by `ticks` in walking mode.
    fn walking(&self, what: &str, ticks: u64, timeout: Duration) -> Seen {
        let s = self.wait_for(&format!("{what}: setpoints"), timeout, |s| s.setpoints.is_some_and(|p| p.mode == 0));
        let (run, from) = (s.run(), s.setpoints.unwrap().tick);
        self.wait_for(&format!("{what}: walking on"), timeout, move |s| {
            s.setpoints.is_some_and(|p| p.run_id == run && p.mode == 0 && p.tick >= from + ticks)
        })
    }
}

impl Drop for Watch {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn bridge_state(s: &Seen) -> Option<(u8, u8)> {
    s.health_of(process::SERVO_BRIDGE).map(|h| (h.state, h.reason))
}

fn coordinator_state(s: &Seen) -> Option<(u8, u8)> {
    s.health_of(process::COORDINATOR).map(|h| (h.state, h.reason))
}

/// Every coordinator run in a recording has contiguous setpoint ticks (from 1 when the
/// logger saw the run start), the logger lost nothing, and no feedback foot is NaN.
fn nothing_lost(rec: &Path, from_first_tick: bool) -> Vec<u64> {
    let (runs, missing) = recorded_runs(rec, from_first_tick);
    let drops = wavecrab_recording::read(rec).unwrap().drops().unwrap();
    assert_eq!(drops.total, 0, "{}: {drops:?}", rec.display());
    assert_eq!(missing, 0);
    runs
}

/// Lockstep runs as fast as the machine allows and never waits for the logger: on a loaded
/// machine the logger may fall behind and lose samples. None may be lost silently: every
/// setpoint tick missing from a run is counted in the logger's drops.
fn nothing_lost_silently(rec: &Path, from_first_tick: bool) -> Vec<u64> {
    let (runs, missing) = recorded_runs(rec, from_first_tick);
    let drops = wavecrab_recording::read(rec).unwrap().drops().unwrap();
    let counted = drops.per_topic.get("setpoints").copied().unwrap_or(0);
    assert!(missing <= counted, "{}: {missing} setpoints missing, {drops:?}", rec.display());
    runs
}

/// The coordinator runs of a recording in order, and the setpoint ticks missing inside them.
/// Checks that each run starts at tick 1 when the logger saw it start, and that no feedback
/// foot is NaN.
fn recorded_runs(rec: &Path, from_first_tick: bool) -> (Vec<u64>, u64) {
    let r = wavecrab_recording::read(rec).unwrap();
    let sps: Vec<Setpoints> = r.decode("setpoints").unwrap();
    let mut runs: Vec<u64> = Vec::new();
    let mut last: HashMap<u64, u64> = HashMap::new();
    let mut missing = 0;
    for sp in &sps {
        match last.get(&sp.run_id) {
            None => {
                runs.push(sp.run_id);
                if from_first_tick || runs.len() > 1 {
                    assert_eq!(sp.tick, 1, "{}: run {} starts at tick 1", rec.display(), sp.run_id);
                }
            }
            Some(&t) => {
                assert!(sp.tick >= t, "{}: run {} goes back from tick {t}", rec.display(), sp.run_id);
                missing += sp.tick.saturating_sub(t + 1);
            }
        }
        last.insert(sp.run_id, sp.tick);
    }
    let fbs: Vec<Feedback> = r.decode("feedback").unwrap();
    assert!(fbs.iter().all(|f| (0..f.legs as usize).all(|i| f.foot_mm[i].z.is_finite())));
    (runs, missing)
}

#[test]
fn real_time_kill_9_and_hang_of_each_process_hold_the_legs_and_the_stack_walks_again() {
    let instance = inst("f-rt");
    let scen = scenario("flat").display().to_string();
    let rec1 = tmp("f-rt.mcap");
    let rec2 = tmp("f-rt-2.mcap");
    // A 100 ms dead-man (250 of its periods) in the bridge, below.
    let coordinator = coordinator_at_5x(&scen);
    let mut svc = Services::new(
        &instance,
        &[
            logger(rec1.as_path(), &scen),
            ("servo-bridge", vec!["--scenario".into(), scen.clone(), "--deadman-periods".into(), "250".into()]),
            ("contact-monitor", vec![]),
            ("coordinator", coordinator),
        ],
    );
    let watch = Watch::new(&instance);
    svc.start_all(&watch);
    let t = Duration::from_secs(30);
    watch.walking("the stack starts", 2500, t);

    // 1. The coordinator is killed: the bridge holds; a new coordinator starts from the
    //    held pose (repositioning when it is not the initial one) and walks.
    let run1 = watch.now().run();
    svc.signal("coordinator", libc::SIGKILL);
    watch.wait_for("the bridge holds after the coordinator died", t, |s| {
        bridge_state(s) == Some((state::HOLDING, reason::NO_SETPOINTS))
    });
    svc.start("coordinator");
    watch.wait_for("a second coordinator run", t, |s| s.runs.len() == 2);
    let s = watch.walking("after the coordinator's restart", 2500, Duration::from_secs(60));
    let run2 = s.run();
    assert_ne!(run1, run2);
    assert!(
        s.modes[&run2].first() == Some(&4),
        "the restarted coordinator first moves the feet to the initial pose: modes {:?}",
        s.modes[&run2]
    );
    assert_eq!(bridge_state(&s).map(|b| b.0), Some(state::RUNNING));

    // 2. The coordinator hangs: the bridge holds, and takes the same run back on resume.
    svc.signal("coordinator", libc::SIGSTOP);
    watch.wait_for("the bridge holds while the coordinator hangs", t, |s| {
        bridge_state(s) == Some((state::HOLDING, reason::NO_SETPOINTS))
    });
    svc.signal("coordinator", libc::SIGCONT);
    watch.wait_for("the bridge follows the resumed coordinator", t, |s| {
        bridge_state(s).map(|b| b.0) == Some(state::RUNNING)
    });
    let s = watch.walking("after the hang", 1000, t);
    assert_eq!(s.run(), run2, "the same run goes on");

    // 3. and 4. The servo bridge, then the contact monitor, are killed: the coordinator
    //    stops at the next four-leg stance and holds; restarted, the stack walks on.
    for dead in ["servo-bridge", "contact-monitor"] {
        svc.signal(dead, libc::SIGKILL);
        watch.wait_for(&format!("the coordinator notices the {dead} is gone"), t, |s| {
            coordinator_state(s) == Some((state::HOLDING, reason::NO_FEEDBACK))
        });
        let s = watch.wait_for(&format!("the gait stops at a four-leg stance without the {dead}"), t, |s| {
            s.setpoints.is_some_and(|p| p.mode == 3 && p.leg_state[..4].iter().all(|l| *l == 0))
        });
        assert_eq!(s.run(), run2);
        svc.start(dead);
        watch.wait_for(&format!("the coordinator sees feedback again after the {dead}'s restart"), t, |s| {
            coordinator_state(s) == Some((state::RUNNING, reason::NONE))
        });
        let s = watch.walking(&format!("after the {dead}'s restart"), 2500, t);
        assert_eq!(s.run(), run2, "the same coordinator run walks on");
    }

    // 5. The logger is killed and restarted as systemd restarts it, with the same --record:
    //    it writes beside the first file, never over it, and the loop never waited for it.
    let misses_before = watch.now().health_of(process::COORDINATOR).unwrap().deadline_misses;
    svc.signal("logger", libc::SIGKILL);
    std::thread::sleep(Duration::from_millis(300));
    svc.start("logger");
    watch.wait_for("the restarted logger reports", t, |s| {
        s.health_of(process::LOGGER).is_some_and(|h| h.iterations > 1000)
    });
    let s = watch.walking("while the logger reconnects", 1000, t);
    let coord = *s.health_of(process::COORDINATOR).unwrap();
    // The reconnections (bridge, monitor, logger) are made in the loop's housekeeping,
    // before a tick's work, and counted apart; one that lands between the housekeeping and
    // the tick's send (a preempted loop) is made by the send. Once the peers are back, the
    // ticks allocate nothing.
    assert!(coord.reconnect_allocations > 0, "the reconnects were counted apart");
    let s = watch.walking("with every peer back", 2500, t);
    let quiet = s.health_of(process::COORDINATOR).unwrap();
    assert_eq!(
        quiet.loop_allocations, coord.loop_allocations,
        "no allocation in the ticks once the peers are connected"
    );
    eprintln!(
        "coordinator across the restarts: deadline misses {} -> {}, lateness max {} us, longest reconnect {} us ({} allocations; {} in ticks)",
        misses_before,
        coord.deadline_misses,
        coord.lateness_max_ns / 1000,
        coord.reconnect_max_ns / 1000,
        coord.reconnect_allocations,
        coord.loop_allocations
    );
    assert!(s.bad_feedback == 0 && s.feedback > 0, "no NaN or wild foot in any feedback");
    assert!(
        !s.reasons.contains(&(process::SERVO_BRIDGE, reason::START_MISMATCH)),
        "no restart asked the legs to jump: {:?}",
        s.reasons
    );
    drop(svc);
    drop(watch);

    // The first recording holds both coordinator runs, each complete from tick 1; the
    // second starts mid-run and is contiguous from there.
    let runs = nothing_lost(&rec1, true);
    assert_eq!(runs, vec![run1, run2]);
    assert_eq!(nothing_lost(&rec2, false), vec![run2]);
    let out = common::wavecrab().arg("replay").arg(&rec1).arg("--check").output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(text.matches("identical:").count(), 2, "both runs replay: {text}");
}

#[test]
fn a_coordinator_whose_setpoints_the_bridge_refuses_after_a_hold_ends_and_a_new_run_walks() {
    // A hang while a foot is in the air: the bridge holds and settles that foot to the ground
    // (--settle-mm-s), so the walk the coordinator takes up again no longer starts from the
    // held pose. Nothing that run sends can end the hold; it must end with an error, and a
    // new run (systemd restarts it) walks from the measured pose.
    let instance = inst("f-refused");
    let scen = scenario("flat").display().to_string();
    let rec = tmp("f-refused.mcap");
    let coordinator = coordinator_at_5x(&scen);
    let bridge = args(&["--scenario", &scen, "--deadman-periods", "250", "--settle-mm-s", "100"]);
    let mut svc = Services::new(
        &instance,
        &[
            logger(rec.as_path(), &scen),
            ("servo-bridge", bridge),
            ("contact-monitor", vec![]),
            ("coordinator", coordinator),
        ],
    );
    let watch = Watch::new(&instance);
    svc.start_all(&watch);
    let t = Duration::from_secs(30);
    let run1 = watch.walking("the stack starts", 2500, t).run();

    // Stop the coordinator at a moment when a foot is well off the ground (a stop shorter
    // than the dead-man time otherwise, and the walk goes on).
    let mut lifted = None;
    for attempt in 0..60 {
        svc.signal("coordinator", libc::SIGSTOP);
        std::thread::sleep(Duration::from_millis(30));
        let s = watch.now();
        let fb = s.last_feedback.unwrap();
        let ground = (0..4).map(|i| fb.foot_mm[i].z).fold(f64::INFINITY, f64::min);
        let up = (0..4).find(|&i| fb.holding == 0 && fb.foot_mm[i].z > ground + 15.0 && fb.contact_force_n[i] < 1.0);
        if up.is_some() {
            lifted = up;
            break;
        }
        svc.signal("coordinator", libc::SIGCONT);
        std::thread::sleep(Duration::from_millis(23 + 7 * (attempt % 5)));
    }
    let leg = lifted.expect("a moment with a foot in the air, within 60 tries");
    // The bridge holds, and the hold lowers that foot until it bears load.
    watch.wait_for("the foot settles under the hold", t, |s| {
        bridge_state(s) == Some((state::HOLDING, reason::NO_SETPOINTS))
            && s.last_feedback.is_some_and(|f| f.holding == 1 && f.contact_force_n[leg] > 20.0)
    });
    svc.signal("coordinator", libc::SIGCONT);
    watch.wait_for("the bridge refuses the setpoints that go on from the air", t, |s| {
        bridge_state(s) == Some((state::HOLDING, reason::START_MISMATCH))
    });
    let st = svc.exited_within("coordinator", Duration::from_secs(20)).expect("the refused coordinator ends");
    assert!(!st.success(), "it ends with an error (systemd restarts it on failure): {st}");
    let log = svc.log("coordinator");
    assert!(
        log.contains("refuses this run's setpoints") && log.contains("setpoints do not start from the held pose"),
        "it names the bridge's refusal: {log}"
    );
    // Restarted (as systemd does), a new run starts from the measured pose and walks; the
    // bridge follows it.
    svc.start("coordinator");
    watch.wait_for("a second coordinator run", t, |s| s.runs.len() == 2);
    let s = watch.walking("after the restart", 2500, Duration::from_secs(60));
    assert_ne!(s.run(), run1);
    assert_eq!(bridge_state(&s), Some((state::RUNNING, reason::NONE)));
    assert!(s.bad_feedback == 0, "no NaN or wild foot in any feedback");
}

#[test]
fn lockstep_kill_9_of_each_process_then_the_walk_goes_on() {
    let instance = inst("f-lock");
    let scen = scenario("flat").display().to_string();
    let rec = tmp("f-lock.mcap");
    let mut svc = Services::new(
        &instance,
        &[
            logger(rec.as_path(), &scen),
            ("servo-bridge", vec!["--scenario".into(), scen.clone()]),
            ("contact-monitor", vec![]),
            ("coordinator", args(&["--scenario", &scen, "--lockstep", "--priority", "0", "--no-mlock"])),
        ],
    );
    let watch = Watch::new(&instance);
    svc.start_all(&watch);
    let t = Duration::from_secs(60);
    watch.walking("the lockstep stack starts", 5000, t);
    for dead in ["servo-bridge", "contact-monitor", "logger", "coordinator"] {
        let before = watch.now();
        svc.signal(dead, libc::SIGKILL);
        // Down for longer than the bridge's lockstep dead-man (1 s): it holds meanwhile, and
        // takes the walk back from the coordinator's re-sent tick.
        std::thread::sleep(Duration::from_millis(1500));
        svc.start(dead);
        if dead == "coordinator" {
            watch.wait_for("a new lockstep run", t, |s| s.runs.len() > before.runs.len());
        }
        watch.walking(&format!("lockstep, after the {dead}'s restart"), 5000, t);
    }
    let s = watch.now();
    assert_eq!(s.bad_feedback, 0);
    assert!(
        !s.reasons.contains(&(process::SERVO_BRIDGE, reason::START_MISMATCH)),
        "{:?}\n{}",
        s.reasons,
        svc.log("servo-bridge")
    );
    drop(svc);
    // The logger's first file holds the start; its restart wrote the second, beside it.
    // Neither lost a sample without counting it.
    assert_eq!(nothing_lost_silently(&rec, true).len(), 1);
    let runs = nothing_lost_silently(&tmp("f-lock-2.mcap"), false);
    assert_eq!(runs.len(), 2, "the restarted coordinator's run is recorded too");
}

/// A bridge and a monitor driven by this process's own setpoints.
fn bridge_alone(instance: &str, extra: &[&str]) -> (Services, Watch) {
    let scen = scenario("flat").display().to_string();
    let mut bridge = vec!["--scenario".to_owned(), scen];
    bridge.extend(extra.iter().map(|s| s.to_string()));
    let mut svc = Services::new(instance, &[("servo-bridge", bridge), ("contact-monitor", vec![])]);
    let watch = Watch::in_loggers_place(instance);
    svc.start("servo-bridge");
    svc.start("contact-monitor");
    watch.wait_for("the bridge reports", Duration::from_secs(30), |s| {
        s.health_of(process::SERVO_BRIDGE).is_some() && s.last_feedback.is_some()
    });
    (svc, watch)
}

#[test]
fn nan_and_out_of_volume_setpoints_never_reach_the_legs() {
    let instance = inst("f-nan");
    let (_svc, watch) = bridge_alone(&instance, &[]);
    let params = wavecrab_gait::GaitParams::section7();
    let pose = wavecrab_gait::engine::initial_pose(params);
    let stack = Stack::open_with(&instance, "fault-injector", false).unwrap();
    let pub_sp = stack.publisher::<Setpoints>(Topic::Setpoints).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let mut sp = Setpoints { version: VERSION, legs: 4, run_id: 77, ..Setpoints::default() };
    let send = |sp: &mut Setpoints, tick: u64, change: &dyn Fn(&mut Setpoints)| {
        sp.tick = tick;
        sp.t_s = tick as f64 * 0.002;
        for i in 0..4 {
            sp.foot_mm[i] = pose[i].into();
        }
        change(sp);
        pub_sp.send(sp).unwrap();
        std::thread::sleep(Duration::from_millis(5));
    };
    for tick in 1..=20 {
        send(&mut sp, tick, &|_| {});
    }
    watch.wait_for("the bridge follows", Duration::from_secs(10), |s| {
        bridge_state(s) == Some((state::RUNNING, reason::NONE))
    });
    type Corrupt = fn(&mut Setpoints);
    let bad: [(&str, Corrupt); 4] = [
        ("NaN x", |s| s.foot_mm[0].x = f64::NAN),
        ("infinite z", |s| s.foot_mm[1].z = f64::NEG_INFINITY),
        ("beyond the working area", |s| s.foot_mm[2].y += 1000.0),
        ("above the working volume", |s| s.foot_mm[3].z += 500.0),
    ];
    let mut tick = 21;
    for (what, change) in bad {
        send(&mut sp, tick, &|s| change(s));
        tick += 1;
        let s = watch.wait_for(what, Duration::from_secs(10), |s| {
            s.last_feedback.is_some_and(|f| f.tick == tick - 1)
                && s.health_of(process::SERVO_BRIDGE).is_some_and(|h| h.reason == reason::REJECTED_SETPOINT)
        });
        let fb = s.last_feedback.unwrap();
        for i in 0..4 {
            let p: wavecrab_gait::Vec3 = fb.foot_mm[i].into();
            assert!((p - pose[i]).norm() < 1e-6, "{what}: leg {} held where it was, at {p:?}", i + 1);
        }
    }
    // Valid setpoints again: the fault clears, and the count says what was refused.
    send(&mut sp, tick, &|_| {});
    let s = watch.wait_for("valid setpoints clear the fault", Duration::from_secs(10), |s| {
        s.health_of(process::SERVO_BRIDGE).is_some_and(|h| h.reason == reason::NONE && h.dropped == 4)
    });
    assert_eq!(s.bad_feedback, 0);
    // A new coordinator run that does not start where the legs are is not followed: the
    // legs hold (no jump) until setpoints start from the held pose.
    sp.run_id = 78;
    send(&mut sp, 1, &|s| {
        for i in 0..4 {
            s.foot_mm[i].x += 20.0;
        }
    });
    let s = watch.wait_for("a run starting elsewhere is refused", Duration::from_secs(10), |s| {
        bridge_state(s) == Some((state::HOLDING, reason::START_MISMATCH))
    });
    let fb = s.last_feedback.unwrap();
    assert!((wavecrab_gait::Vec3::from(fb.foot_mm[0]) - pose[0]).norm() < 1e-6, "no jump");
    send(&mut sp, 2, &|_| {});
    watch.wait_for("a run starting at the held pose is followed", Duration::from_secs(10), |s| {
        bridge_state(s) == Some((state::RUNNING, reason::NONE)) && s.last_feedback.is_some_and(|f| f.run_id == 78)
    });
}

#[test]
fn a_dead_man_hold_settles_a_lifted_foot_to_the_ground() {
    let instance = inst("f-settle");
    // A one-second dead-man (500 periods): a loaded machine's delays while this test sends
    // do not trip it early.
    let (_svc, watch) = bridge_alone(&instance, &["--settle-mm-s", "50", "--deadman-periods", "500"]);
    let params = wavecrab_gait::GaitParams::section7();
    let pose = wavecrab_gait::engine::initial_pose(params);
    let stack = Stack::open_with(&instance, "fault-injector", false).unwrap();
    let pub_sp = stack.publisher::<Setpoints>(Topic::Setpoints).unwrap();
    let pub_cfg = stack.publisher::<wavecrab_messages::CoordinatorConfig>(Topic::Config).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    // A coordinator at 500 Hz in real time.
    pub_cfg
        .send(&wavecrab_messages::CoordinatorConfig {
            version: VERSION,
            legs: 4,
            tick_hz: 500.0,
            time_scale: 1.0,
            run_id: 5,
            ..Default::default()
        })
        .unwrap();
    let mut sp = Setpoints { version: VERSION, legs: 4, run_id: 5, ..Setpoints::default() };
    // Standing, then leg 1 lifted 30 mm, 0.05 mm a tick (25 mm/s), then the setpoints stop.
    for tick in 1..=620u64 {
        sp.tick = tick;
        sp.t_s = tick as f64 * 0.002;
        for i in 0..4 {
            sp.foot_mm[i] = pose[i].into();
        }
        sp.foot_mm[0].z += (tick.saturating_sub(20) as f64 * 0.05).min(30.0);
        pub_sp.send(&sp).unwrap();
        std::thread::sleep(Duration::from_micros(1500));
    }
    let lifted = watch
        .wait_for("leg 1 in the air", Duration::from_secs(10), |s| {
            s.last_feedback.is_some_and(|f| {
                f.tick == 620 && f.holding == 0 && f.foot_mm[0].z > pose[0].z + 29.0 && f.contact_force_n[0] < 1.0
            })
        })
        .last_feedback
        .unwrap();
    assert_eq!(lifted.run_id, 5);
    // The dead-man trips, and the hold lowers the unloaded foot until it bears load.
    let s = watch.wait_for("the foot settles on the ground", Duration::from_secs(10), |s| {
        bridge_state(s) == Some((state::HOLDING, reason::NO_SETPOINTS))
            && s.last_feedback.is_some_and(|f| f.holding == 1 && f.contact_force_n[0] > 20.0)
    });
    let fb = s.last_feedback.unwrap();
    assert!((fb.foot_mm[0].z - pose[0].z).abs() < 1.0, "on the ground: {:?}", fb.foot_mm[0]);
    for i in 1..4 {
        assert!((wavecrab_gait::Vec3::from(fb.foot_mm[i]) - pose[i]).norm() < 1e-6, "leg {} held", i + 1);
    }
}

#[test]
fn a_logger_behind_its_inflow_keeps_its_heartbeat_and_counts_what_it_lost() {
    // Setpoints as fast as this process can send them, for 3 s: faster than the logger can
    // encode them. It must go round its loop all the while (under systemd a loop that stops
    // for 2 s is ended by the watchdog, and the recording's tail with it), and count what the
    // buffers overwrote.
    let instance = inst("f-behind");
    let rec = tmp("f-behind.mcap");
    let scen = scenario("flat").display().to_string();
    let mut svc = Services::new(&instance, &[logger(rec.as_path(), &scen)]);
    let watch = Watch::new(&instance);
    svc.start("logger");
    let t = Duration::from_secs(30);
    watch.wait_for("the logger reports", t, |s| s.health_of(process::LOGGER).is_some());
    let stop = Arc::new(AtomicBool::new(false));
    let (stop2, inst2) = (stop.clone(), instance.clone());
    let flood = std::thread::spawn(move || {
        let stack = Stack::open_with(&inst2, "fault-flood", false).unwrap();
        let sp_pub = stack.publisher::<Setpoints>(Topic::Setpoints).unwrap();
        std::thread::sleep(Duration::from_millis(300));
        let mut sp = Setpoints { version: VERSION, legs: 4, run_id: 42, ..Setpoints::default() };
        while !stop2.load(Ordering::Relaxed) {
            sp.tick += 1;
            sp_pub.send(&sp).unwrap();
        }
        sp.tick
    });
    // The logger's health, as observers see it: the longest time without a new sample.
    let start = Instant::now();
    let (mut stamp, mut changed, mut longest) = (0u64, Instant::now(), Duration::ZERO);
    while start.elapsed() < Duration::from_secs(4) {
        if let Some(h) = watch.now().health_of(process::LOGGER) {
            if h.publish_mono_ns != stamp {
                stamp = h.publish_mono_ns;
                longest = longest.max(changed.elapsed());
                changed = Instant::now();
            }
        }
        if start.elapsed() > Duration::from_millis(3300) {
            stop.store(true, Ordering::Relaxed);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    longest = longest.max(changed.elapsed());
    let sent = flood.join().unwrap();
    let s = watch.wait_for("the logger counts what it lost", t, |s| {
        s.health_of(process::LOGGER).is_some_and(|h| h.dropped > 0 && h.iterations > 1000)
    });
    let h = *s.health_of(process::LOGGER).unwrap();
    eprintln!(
        "{sent} setpoints sent; the logger recorded {} samples and counted {} lost; longest without its health: {longest:?}",
        h.iterations, h.dropped
    );
    assert!(longest < Duration::from_millis(1500), "the logger's loop went round: {longest:?} without its health");
    assert!(h.iterations + h.dropped >= sent, "every setpoint recorded or counted: {h:?}");
    assert!(common::pid_of(&instance, "wavecrab-logger").is_some(), "the logger is alive");
    // The recording: every setpoint missing from it is counted in its drops, and the last
    // one sent is there (the logger caught up once the flood ended).
    drop(svc);
    assert_eq!(nothing_lost_silently(&rec, false), vec![42]);
    let sps: Vec<Setpoints> = wavecrab_recording::read(&rec).unwrap().decode("setpoints").unwrap();
    assert_eq!(sps.last().map(|s| s.tick), Some(sent), "the flood's last setpoint is recorded");
}

#[test]
fn a_flooded_topic_is_counted_and_the_walk_goes_on() {
    let instance = inst("f-flood");
    let scen = scenario("flat").display().to_string();
    let mut svc = Services::new(
        &instance,
        &[
            ("servo-bridge", vec!["--scenario".into(), scen.clone()]),
            ("contact-monitor", vec![]),
            ("coordinator", args(&["--scenario", &scen, "--time-scale", "2", "--priority", "0", "--no-mlock"])),
        ],
    );
    let watch = Watch::in_loggers_place(&instance);
    for s in ["servo-bridge", "contact-monitor", "coordinator"] {
        svc.start(s);
    }
    let t = Duration::from_secs(30);
    watch.walking("the stack starts", 1000, t);
    // 2 s of setpoints and contact batches of a foreign protocol version, as fast as this
    // process can send them.
    let stack = Stack::open_with(&instance, "fault-flood", false).unwrap();
    let sp_pub = stack.publisher::<Setpoints>(Topic::Setpoints).unwrap();
    let cb_pub = stack.publisher::<wavecrab_messages::ContactBatch>(Topic::Contacts).unwrap();
    let junk_sp = Setpoints { version: VERSION + 100, ..Setpoints::default() };
    let junk_cb = wavecrab_messages::ContactBatch { version: VERSION + 100, ..Default::default() };
    let start = Instant::now();
    let mut sent = 0u64;
    while start.elapsed() < Duration::from_secs(2) {
        sp_pub.send(&junk_sp).unwrap();
        cb_pub.send(&junk_cb).unwrap();
        sent += 1;
    }
    assert!(sent > 1000);
    let s = watch.walking("during and after the flood", 1000, t);
    let bridge = s.health_of(process::SERVO_BRIDGE).unwrap();
    let coord = s.health_of(process::COORDINATOR).unwrap();
    assert!(bridge.dropped > 0, "the bridge counts the foreign setpoints");
    assert!(coord.dropped > 0, "the coordinator counts the foreign batches");
    assert_eq!(coord.loop_allocations, 0);
    drop(svc);
}

/// A lockstep walk with the given fake-sensor flags; its JSON report.
fn lockstep_with_sensor(name: &str, scen: &str, sensor: &[&str]) -> (serde_json::Value, Seen) {
    let instance = inst(name);
    let scen = scenario(scen).display().to_string();
    let mut bridge = vec!["--scenario".to_owned(), scen.clone()];
    bridge.extend(sensor.iter().map(|s| s.to_string()));
    let rec = tmp(&format!("{name}.mcap"));
    let mut svc = Services::new(
        &instance,
        &[
            logger(rec.as_path(), &scen),
            ("servo-bridge", bridge),
            ("contact-monitor", vec![]),
            (
                "coordinator",
                args(&["--scenario", &scen, "--lockstep", "--priority", "0", "--no-mlock", "--max-ticks", "40000"]),
            ),
        ],
    );
    let watch = Watch::new(&instance);
    svc.start_all(&watch);
    let start = Instant::now();
    while svc.children.get_mut("coordinator").unwrap().try_wait().unwrap().is_none() {
        assert!(start.elapsed() < Duration::from_secs(120), "the walk ends");
        std::thread::sleep(Duration::from_millis(50));
    }
    // The watch reads through the logger's relay, which may be behind a lockstep walk: the
    // coordinator's last health comes after its last setpoints.
    let seen = watch.wait_for("the logger relayed the walk's end", Duration::from_secs(60), |s| {
        s.health_of(process::COORDINATOR)
            .is_some_and(|h| h.state == state::STOPPING && s.setpoints.is_some_and(|sp| sp.tick >= h.tick))
    });
    drop(svc);
    nothing_lost_silently(&rec, true);
    let r = wavecrab_recording::read(&rec).unwrap();
    let events: Vec<wavecrab_messages::GaitEvent> = r.decode("gait_events").unwrap();
    let kinds: Vec<serde_json::Value> =
        events.iter().map(|e| serde_json::json!({"kind": e.kind, "leg": e.leg, "tick": e.tick})).collect();
    (serde_json::Value::Array(kinds), seen)
}

#[test]
fn a_bouncing_sensor_changes_nothing_and_a_stuck_one_is_found_and_worked_around() {
    // A one-sample bounce three samples after each touch-down: the monitor's debounce
    // filters it, so the gait sees exactly what a clean sensor gives.
    let (clean, _) = lockstep_with_sensor("f-clean", "o-type", &[]);
    let (bouncy, _) = lockstep_with_sensor("f-bounce", "o-type", &["--contact-bounce-after", "3"]);
    assert_eq!(clean, bouncy, "the same gait events with a bouncing sensor");
    // Leg 2's sensor stuck loaded on flat ground: found on its first transfer and reported,
    // touch-downs read from the tracking error; the walk goes on, never halting.
    let (stuck, seen) = lockstep_with_sensor("f-stuck", "flat", &["--contact-stuck-leg", "2"]);
    assert!(
        seen.reasons.contains(&(process::CONTACT_MONITOR, reason::SENSOR_STUCK)),
        "the monitor reports the stuck sensor: {:?}",
        seen.reasons
    );
    let sp = seen.setpoints.unwrap();
    assert_eq!(sp.tick, 40000, "walked to the end");
    assert_ne!(sp.mode, 3, "not halted");
    // Leg 2 lands again: read late from its tracking error, the landing comes as a contact
    // in the extra-transfer (a hollow of no depth), and the walk goes on.
    let landed = |code: wavecrab_messages::EventCode| {
        stuck.as_array().unwrap().iter().filter(|e| e["leg"] == 2 && e["kind"] == code as u8).count()
    };
    assert!(
        landed(wavecrab_messages::EventCode::TouchDown) + landed(wavecrab_messages::EventCode::Contact) >= 1,
        "leg 2 keeps landing: {stuck}"
    );
    let events = stuck.as_array().unwrap();
    let last_of_leg_2 = events.iter().filter(|e| e["leg"] == 2).filter_map(|e| e["tick"].as_u64()).max();
    let lift_after = events.iter().any(|e| {
        e["leg"] != 2 && e["kind"] == wavecrab_messages::EventCode::LiftOff as u8 && e["tick"].as_u64() > last_of_leg_2
    });
    assert!(lift_after, "the other legs walk on after it: {stuck}");
}

/// A coordinator of this test's own that stands in the Section 7 initial pose: each
/// [`Stand::send`] publishes the setpoints of one tick (500 Hz gait time).
struct Stand {
    publisher: wavecrab_messages::ipc::Pub<Setpoints>,
    pose: Vec<wavecrab_gait::Vec3>,
    run_id: u64,
    /// After the port: fields drop in order, and a node dropped before its ports leaves
    /// its directory under the iceoryx2 root.
    stack: Stack,
}

impl Stand {
    fn new(instance: &str, run_id: u64) -> Self {
        let pose = wavecrab_gait::engine::initial_pose(wavecrab_gait::GaitParams::section7());
        let stack = Stack::open_with(instance, "fault-injector", false).unwrap();
        let publisher = stack.publisher::<Setpoints>(Topic::Setpoints).unwrap();
        std::thread::sleep(Duration::from_millis(300));
        Self { pose: pose[..4].to_vec(), publisher, stack, run_id }
    }

    /// Tells the bridge that its coordinator runs at 500 Hz in real time; keep the publisher
    /// while the bridge is to hear it.
    fn announce_real_time(&self) -> wavecrab_messages::ipc::Pub<wavecrab_messages::CoordinatorConfig> {
        let pub_cfg = self.stack.publisher::<wavecrab_messages::CoordinatorConfig>(Topic::Config).unwrap();
        std::thread::sleep(Duration::from_millis(100));
        let cfg = wavecrab_messages::CoordinatorConfig {
            version: VERSION,
            legs: 4,
            tick_hz: 500.0,
            time_scale: 1.0,
            run_id: self.run_id,
            ..Default::default()
        };
        pub_cfg.send(&cfg).unwrap();
        pub_cfg
    }

    fn send(&self, tick: u64) {
        let mut sp = Setpoints { version: VERSION, legs: 4, run_id: self.run_id, tick, ..Setpoints::default() };
        sp.t_s = tick as f64 * 0.002;
        for i in 0..4 {
            sp.foot_mm[i] = self.pose[i].into();
        }
        self.publisher.send(&sp).unwrap();
    }
}

#[test]
fn after_a_stall_the_bridge_drives_the_newest_setpoint_and_counts_the_skipped() {
    let instance = inst("f-newest");
    // A ten-second dead-man: the stall below must not read as a lost coordinator.
    let (_svc, watch) = bridge_alone(&instance, &["--deadman-periods", "5000"]);
    let stand = Stand::new(&instance, 9);
    let _cfg = stand.announce_real_time();
    for tick in 1..=20 {
        stand.send(tick);
        std::thread::sleep(Duration::from_millis(5));
    }
    let before = watch
        .wait_for("the bridge follows tick 20", Duration::from_secs(10), |s| {
            bridge_state(s) == Some((state::RUNNING, reason::NONE)) && s.last_feedback.is_some_and(|f| f.tick == 20)
        })
        .last_feedback
        .unwrap();
    // The bridge stalls (stopped by a signal) while ten setpoints arrive.
    let pid = common::pid_of(&instance, "wavecrab-servo-bridge").expect("the bridge's pid");
    // SAFETY: kill(2) on the pid of a bridge this test started.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGSTOP) }, 0);
    std::thread::sleep(Duration::from_millis(100));
    for tick in 21..=30 {
        stand.send(tick);
    }
    std::thread::sleep(Duration::from_millis(100));
    // SAFETY: as above.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGCONT) }, 0);
    let s = watch.wait_for("the newest setpoint is driven", Duration::from_secs(10), |s| {
        s.last_feedback.is_some_and(|f| f.tick == 30)
            && s.health_of(process::SERVO_BRIDGE).is_some_and(|h| h.skipped_setpoints > 0)
    });
    let after = s.last_feedback.unwrap();
    assert_eq!(after.seq, before.seq + 1, "one cycle for the ten: the backlog was not driven");
    assert_eq!(s.health_of(process::SERVO_BRIDGE).unwrap().skipped_setpoints, 9);

    // Stalled again, while a valid setpoint and then foreign samples (another protocol
    // version, as a flood of them) arrive: the valid one is driven, the others rejected and
    // counted.
    let rejected = s.health_of(process::SERVO_BRIDGE).unwrap().dropped;
    // SAFETY: as above.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGSTOP) }, 0);
    std::thread::sleep(Duration::from_millis(50));
    stand.send(31);
    let junk = Setpoints { version: VERSION + 100, legs: 4, run_id: 9, tick: 32, ..Setpoints::default() };
    for _ in 0..10 {
        stand.publisher.send(&junk).unwrap();
    }
    std::thread::sleep(Duration::from_millis(50));
    // SAFETY: as above.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGCONT) }, 0);
    let s = watch.wait_for("the valid setpoint behind the foreign ones is driven", Duration::from_secs(10), |s| {
        s.last_feedback.is_some_and(|f| f.tick == 31)
            && s.health_of(process::SERVO_BRIDGE).is_some_and(|h| h.dropped >= rejected + 10)
    });
    let h = s.health_of(process::SERVO_BRIDGE).unwrap();
    assert_eq!(h.dropped, rejected + 10, "each foreign sample counted once");
    assert_eq!(h.skipped_setpoints, 9, "a foreign sample is not a skipped setpoint");
}

#[test]
fn an_ipc_failure_in_the_bridge_loop_is_a_safe_hold_not_an_exit() {
    let instance = inst("f-ipc");
    let (_svc, watch) = bridge_alone(&instance, &["--fault-ipc-after", "10"]);
    let stand = Stand::new(&instance, 11);
    for tick in 1..=20 {
        stand.send(tick);
        std::thread::sleep(Duration::from_millis(5));
    }
    // The tenth feedback publish fails: the bridge holds, names why, and counts it.
    let s = watch.wait_for("the safe hold", Duration::from_secs(10), |s| {
        bridge_state(s) == Some((state::FAULT, reason::IPC_FAILED))
    });
    assert_eq!(s.health_of(process::SERVO_BRIDGE).unwrap().ipc_errors, 1);
    let seen = s.feedback;
    // It is still running, and its buses keep cycling at the held pose (hold reports).
    let s = watch.wait_for("hold reports go on", Duration::from_secs(10), |s| {
        s.feedback > seen + 5 && s.last_feedback.is_some_and(|f| f.holding == 1)
    });
    let fb = s.last_feedback.unwrap();
    for i in 0..4 {
        assert!((wavecrab_gait::Vec3::from(fb.foot_mm[i]) - stand.pose[i]).norm() < 1e-6, "leg {} held", i + 1);
    }
    assert!(common::pid_of(&instance, "wavecrab-servo-bridge").is_some(), "the bridge did not exit");
}

#[test]
fn an_ipc_failure_in_the_coordinator_or_the_monitor_stops_the_gait_and_neither_exits() {
    // Real time at 5x the wall clock (a 0.4 ms period): tick 1000 is 2 s of gait time.
    for (who, process, code) in [
        ("coordinator", process::COORDINATOR, "wavecrab-coordinator"),
        ("contact-monitor", process::CONTACT_MONITOR, "wavecrab-contact-monitor"),
    ] {
        let instance = inst(&format!("f-ipc-{}", who.len()));
        let scen = scenario("flat").display().to_string();
        let rec = tmp(&format!("{instance}.mcap"));
        let fault = args(&["--fault-ipc-after", "1000"]);
        let with = |service: &str, mut a: Vec<String>| {
            if service == who {
                a.extend(fault.clone());
                a
            } else {
                a
            }
        };
        let coordinator = args(&["--scenario", &scen, "--time-scale", "5", "--priority", "0", "--no-mlock"]);
        let mut svc = Services::new(
            &instance,
            &[
                logger(rec.as_path(), &scen),
                ("servo-bridge", vec!["--scenario".into(), scen.clone()]),
                ("contact-monitor", with("contact-monitor", vec![])),
                ("coordinator", with("coordinator", coordinator)),
            ],
        );
        let watch = Watch::new(&instance);
        svc.start_all(&watch);
        let t = Duration::from_secs(30);
        // The failing process reports why and counts the failure...
        let s = watch.wait_for(&format!("{who}: the IPC failure"), t, |s| {
            s.health_of(process).is_some_and(|h| h.state == state::FAULT && h.reason == reason::IPC_FAILED)
        });
        assert_eq!(s.health_of(process).unwrap().ipc_errors, 1, "{who}");
        // ...and the gait stops (the coordinator stops it itself; a monitor that sends no
        // more contact batches trips the coordinator's feedback watch), at a four-leg stance.
        // (Mode 3: halted, as by an operator's stop.)
        let s = watch.wait_for(&format!("{who}: the gait stops"), t, |s| s.setpoints.is_some_and(|p| p.mode == 3));
        let sp = s.setpoints.unwrap();
        assert!((0..4).all(|i| sp.leg_state[i] == 0), "{who}: stopped with every foot on the ground: {sp:?}");
        if who == "contact-monitor" {
            watch.wait_for("the coordinator names the lost feedback", t, |s| {
                coordinator_state(s) == Some((state::HOLDING, reason::NO_FEEDBACK))
            });
        }
        // It stays stopped, and no process exited.
        std::thread::sleep(Duration::from_millis(500));
        let s = watch.now();
        assert_eq!(s.setpoints.map(|p| p.mode), Some(3), "{who}: still stopped");
        for exe in [code, "wavecrab-coordinator", "wavecrab-servo-bridge", "wavecrab-contact-monitor"] {
            assert!(common::pid_of(&instance, exe).is_some(), "{who}: {exe} did not exit");
        }
        assert_ne!(bridge_state(&s).map(|b| b.0), Some(state::FAULT), "{who}: the bridge did not fault");
        drop(svc);
    }
}

#[test]
fn a_new_coordinator_starting_where_the_feet_stand_is_followed_though_a_held_target_was_below_ground() {
    // A hole search ends with a foot's target below the ground it stands on (a rigid foot on
    // flat ground stops there). When the bridge then holds and a new coordinator starts from
    // the measured pose, that pose is where the legs are: it is followed, not refused as a
    // start mismatch.
    let instance = inst("f-below");
    let (_svc, watch) = bridge_alone(&instance, &[]);
    let mut deep = Stand::new(&instance, 21);
    // The bridge's dead-man: 50 periods (100 ms).
    let _cfg = deep.announce_real_time();
    for tick in 1..=60 {
        if tick == 11 {
            // Followed from the stand; then leg 1 is sent 20 mm into the ground.
            deep.pose[0].z -= 20.0;
        }
        deep.send(tick);
        std::thread::sleep(Duration::from_millis(5));
    }
    let stand = Stand::new(&instance, 22);
    let s = watch.wait_for("the dead-man hold", Duration::from_secs(10), |s| {
        bridge_state(s) == Some((state::HOLDING, reason::NO_SETPOINTS))
    });
    let fb = s.last_feedback.unwrap();
    let z = fb.foot_mm[0].z;
    assert!((z - stand.pose[0].z).abs() < 0.5, "leg 1 stands on the ground ({z} mm), not at its target");
    for tick in 1..=20 {
        stand.send(tick);
        std::thread::sleep(Duration::from_millis(5));
    }
    watch.wait_for("the new run is followed", Duration::from_secs(10), |s| {
        bridge_state(s) == Some((state::RUNNING, reason::NONE))
            && s.last_feedback.is_some_and(|f| f.run_id == 22 && f.holding == 0)
    });
    assert!(!watch.now().reasons.contains(&(process::SERVO_BRIDGE, reason::START_MISMATCH)));
}
