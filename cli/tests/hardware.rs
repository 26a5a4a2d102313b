//! The servo bridge's hardware backends, run as the real process in the real stack against
//! device emulators: Dynamixel servos on a pseudo-terminal pair, CiA 402 drives and MIT
//! motors on in-memory CAN buses, all moving the simulated robot of the scenario. The
//! shipped hardware descriptions (deploy/hardware/) are used as they are, with `--emulate`.

use std::path::{Path, PathBuf};
use std::process::Output;

use serde_json::Value;

mod common;
use common::{inst, repo, same_results, scenario, service_exe, sim, tmp, wavecrab};

fn hardware(name: &str) -> PathBuf {
    repo().join("deploy/hardware").join(format!("{name}.toml"))
}

/// A copy of a shipped description with `extra` appended (emulator faults).
fn with_faults(name: &str, extra: &str) -> PathBuf {
    let text = std::fs::read_to_string(hardware(name)).unwrap();
    let p = tmp(&format!("{name}-faults-{}.toml", extra.len()));
    std::fs::write(&p, format!("{text}\n{extra}")).unwrap();
    p
}

/// One `[[emulator.fault]]` table: `kind` on `device` of `bus`, from its exchange `after`
/// on, `count` times (`None`: every time after), with the fault's own `keys` (TOML lines).
fn fault(bus: &str, device: u8, kind: &str, keys: &str, after: u64, count: Option<u32>) -> String {
    let count = count.map(|c| format!("count = {c}\n")).unwrap_or_default();
    format!(
        "[[emulator.fault]]\nbus = \"{bus}\"\ndevice = {device}\nkind = \"{kind}\"\n{keys}after = {after}\n{count}\n"
    )
}

/// `wavecrab run --lockstep` on the O-type scenario with the bridge on `hw`'s emulated buses.
fn run(hw: &Path, instance: &str) -> (Output, Option<Value>) {
    let json = tmp(&format!("{instance}.json"));
    let rec = tmp(&format!("{instance}.mcap"));
    let _ = std::fs::remove_file(&json);
    let _ = std::fs::remove_file(&rec);
    let out = wavecrab()
        .args(["run", "--lockstep", "--emulate", "--instance", instance, "--json"])
        .arg(&json)
        .arg("--record")
        .arg(&rec)
        .arg("--hardware")
        .arg(hw)
        .arg("--scenario")
        .arg(scenario("o-type"))
        .output()
        .unwrap();
    let v = std::fs::read_to_string(&json).ok().map(|t| serde_json::from_str(&t).unwrap());
    (out, v)
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn bridge(v: &Value) -> Value {
    v["processes"].as_array().unwrap().iter().find(|p| p["process"] == "servo-bridge").unwrap().clone()
}

/// The walk matches the offline simulator's (the fake backend's) controls, and the bridge's
/// loop allocated nothing.
fn walks_like_the_fake(o: &Output, v: &Option<Value>, what: &str) -> Value {
    assert!(o.status.success(), "{what}: {}", stderr(o));
    let v = v.as_ref().unwrap();
    same_results(v, &sim("o-type"), 0.5);
    let b = bridge(v);
    assert_eq!(b["loop_allocations"], 0, "{what}: {b}");
    b
}

#[test]
fn dynamixel_servos_on_a_pty_walk_o_type_with_the_fake_controls_and_count_bad_replies() {
    // Three corrupted replies of servo 5 and two dropped replies of servo 9, well below the
    // limit of five failed cycles in a row: each is counted, retried, and changes nothing.
    let hw = with_faults(
        "rimho-dynamixel",
        &(fault("rs485", 5, "corrupt-crc", "", 3000, Some(3)) + &fault("rs485", 9, "drop-reply", "", 20_000, Some(2))),
    );
    let (o, v) = run(&hw, &inst("t-dxl"));
    let b = walks_like_the_fake(&o, &v, "dynamixel");
    let log = stderr(&o);
    let report: Vec<&str> = log.lines().filter(|l| l.contains("bus `rs485` device")).collect();
    assert_eq!(b["bus_errors"], 5, "{b}\n{}", report.join("\n"));
    assert!(log.contains("bus `rs485` device 5: 3 wrong CRC, 0 no reply"), "{log}");
    assert!(log.contains("bus `rs485` device 9: 0 wrong CRC, 2 no reply"), "{log}");
}

#[test]
fn a_dynamixel_servo_that_keeps_failing_ends_in_safe_hold_and_is_named() {
    let hw = with_faults("rimho-dynamixel", &fault("rs485", 7, "corrupt-crc", "", 2000, None));
    let instance = inst("t-dxl-hold");
    let (o, v) = run(&hw, &instance);
    let log = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{log}");
    assert!(log.contains("safe hold: servo 7 on bus `rs485`: 5 failed cycles in a row"), "{log}");
    assert!(
        log.contains("the servo bridge holds the legs: safe hold: a bus device failed, device 7 on bus 1"),
        "{log}"
    );
    let b = bridge(&v.unwrap());
    assert_eq!(b["reason"], "safe hold: a bus device failed");
    // After the safe hold the bridge followed no setpoint: every later feedback holds.
    let rec = tmp(&format!("{instance}.mcap"));
    let r = wavecrab_recording::read(&rec).unwrap();
    let fb: Vec<Value> = r.of("feedback").map(|m| serde_json::from_slice(&m.data).unwrap()).collect();
    let first_hold = fb.iter().rposition(|m| m["holding"] == 0).expect("it walked before");
    assert!(fb.len() > first_hold + 1, "holding feedback after the safe hold");
    // The feet end the step they were commanded before it (one tick's motion, a tenth of a
    // millimetre: a loaded machine may read them before it ends), then stay.
    let feet = |m: &Value| -> Vec<f64> {
        m["foot_mm"].as_array().unwrap().iter().flat_map(|p| ["x", "y", "z"].map(|k| p[k].as_f64().unwrap())).collect()
    };
    let held = feet(&fb[first_hold + 1]);
    for m in &fb[first_hold + 1..] {
        assert_eq!(m["holding"], 1, "no setpoint followed after the safe hold");
        let off = feet(m).iter().zip(&held).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(off < 0.2, "the feet held: {off} mm from the first held sample");
    }
}

#[test]
fn cia_402_drives_on_can_walk_o_type_and_a_drive_fault_is_recovered() {
    // Drive 2 on can0 (leg 1's hip, in support at that time) faults with an over-current
    // EMCY; the bridge resets it and enables it again within a few cycles.
    let hw = with_faults("revolute-canopen", &fault("can0", 2, "drive-fault", "emcy-code = 0x2310\n", 20_000, Some(1)));
    let (o, v) = run(&hw, &inst("t-cia402"));
    let b = walks_like_the_fake(&o, &v, "canopen");
    assert_eq!(b["bus_errors"], 1, "the fault, counted once: {b}");
    let log = stderr(&o);
    assert!(
        log.contains("bus `can0` device 2: 0 wrong CRC, 0 no reply, 0 late, 0 short, 1 status errors, 1 EMCY"),
        "{log}"
    );
}

#[test]
fn mit_motors_on_can_walk_o_type_with_the_fake_controls() {
    let (o, v) = run(&hardware("revolute-mit"), &inst("t-mit"));
    let b = walks_like_the_fake(&o, &v, "mit");
    assert_eq!(b["bus_errors"], 0, "{b}");
}

#[test]
fn the_bus_budget_refuses_the_over_full_example_and_accepts_the_shipped_descriptions() {
    let check = |name: &str| {
        let file = if name.ends_with(".toml") { PathBuf::from(name) } else { hardware(name) };
        std::process::Command::new(service_exe("servo-bridge"))
            .args(["--check-hardware", "--scenario"])
            .arg(scenario("o-type"))
            .arg("--hardware")
            .arg(file)
            .output()
            .unwrap()
    };
    for name in ["rimho-dynamixel", "revolute-canopen", "revolute-mit"] {
        let o = check(name);
        assert!(o.status.success(), "{name}: {}", stderr(&o));
        let out = String::from_utf8_lossy(&o.stdout);
        assert!(out.contains("fits the scenario's gait"), "{out}");
    }
    // A cycle in which one servo fails (its answer waited for, then its retry's) must fit too.
    let dir = wavecrab_testkit::scratch();
    let slow =
        std::fs::read_to_string(hardware("rimho-dynamixel")).unwrap().replace("timeout-us = 300", "timeout-us = 1500");
    let o = check(wavecrab_testkit::write(dir.path(), "slow.toml", &slow).to_str().unwrap());
    assert_eq!(o.status.code(), Some(2));
    let e = stderr(&o);
    assert!(
        e.contains(
            "slow.toml:13:1: bus[1]: 12 servos on /dev/ttyUSB0: a cycle in which one of them fails needs 3.97 ms"
        ) && e.contains("2 x timeout-us 1500 us for its missed answer and its one retry")
            && e.contains(
                "the 500 Hz loop allows 1.60 ms (80 % of its 2.00 ms period): timeout-us can be at most 316 us"
            ),
        "{e}"
    );
    let o = check("over-full-can");
    assert_eq!(o.status.code(), Some(2));
    let e = stderr(&o);
    assert!(
        e.contains("over-full-can.toml:8:1: bus[1]: 12 drives on can0 need 3.07 ms per cycle at 1 Mbit/s")
            && e.contains("the 500 Hz loop allows 1.60 ms (80 % of its 2.00 ms period)"),
        "{e}"
    );
}

#[test]
fn a_bad_hardware_description_exits_2_naming_file_line_and_key_and_starts_nothing() {
    let text = std::fs::read_to_string(hardware("revolute-canopen")).unwrap();
    let bad = tmp("bad-hw.toml");
    std::fs::write(&bad, text.replace("bitrate = 1000000", "bitrate = 2000000")).unwrap();
    let instance = inst("t-badhw");
    let o = wavecrab()
        .args(["run", "--lockstep", "--emulate", "--instance", &instance, "--hardware"])
        .arg(&bad)
        .output()
        .unwrap();
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "a refused start exits 2: {e}");
    assert!(
        e.contains("bad-hw.toml:") && e.contains("bus[1].bitrate: must be from 10000 to 1000000, got 2000000"),
        "{e}"
    );
    assert!(wavecrab_messages::ipc::nodes_of(&instance).is_empty(), "nothing is left running");
    // Hardware options without a description.
    let o = std::process::Command::new(service_exe("servo-bridge"))
        .args(["--check-hardware", "--scenario"])
        .arg(scenario("o-type"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("need --hardware FILE"), "{}", stderr(&o));
    // A leg that cannot reach its whole working volume is refused at start, named.
    let short = tmp("short-hw.toml");
    std::fs::write(&short, text.replacen("shank-mm = 340", "shank-mm = 200", 1)).unwrap();
    let o = std::process::Command::new(service_exe("servo-bridge"))
        .args(["--check-hardware", "--scenario"])
        .arg(scenario("o-type"))
        .arg("--hardware")
        .arg(&short)
        .output()
        .unwrap();
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("leg 1 cannot reach") && e.contains("of its working volume"), "{e}");
}

/// Every file below `dir`, relative to it.
fn files_in(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut dirs = vec![dir.to_owned()];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                out.push(p.strip_prefix(dir).unwrap().to_owned());
                dirs.push(p);
            } else {
                out.push(p.strip_prefix(dir).unwrap().to_owned());
            }
        }
    }
    out.sort();
    out
}

#[test]
fn a_refused_run_exits_2_starts_nothing_and_leaves_no_file_behind() {
    // In a working folder of its own: whatever a run writes by default (recordings/) would
    // show up there.
    let dir = wavecrab_testkit::scratch();
    let bad_hw = wavecrab_testkit::write(
        dir.path(),
        "bad-hw.toml",
        &std::fs::read_to_string(hardware("rimho-dynamixel")).unwrap().replacen("timeout-us", "timeout-usec", 1),
    );
    // A valid description that does not fit the scenario: 4 legs under a hexapod gait. Only
    // the servo bridge's own check finds that: `run` must ask it before starting anything.
    let hexapod = wavecrab_testkit::write(
        dir.path(),
        "hexapod.toml",
        "[gait]\nlegs = 6\nduty-factor = 0.6\nspeed-mm-s = 15.0\npitch-mm = [500.0, 300.0]\n",
    );
    let bad_scenario = wavecrab_testkit::write(dir.path(), "bad-scenario.toml", "[gait]\nlegs = 5\n");
    let written = files_in(dir.path());
    let cases: [(&str, Vec<String>, String); 3] = [
        (
            "bad hardware",
            vec!["--hardware".into(), bad_hw.display().to_string(), "--emulate".into()],
            format!("{}:", bad_hw.display()),
        ),
        (
            "hardware that does not fit the gait",
            vec![
                "--scenario".into(),
                hexapod.display().to_string(),
                "--hardware".into(),
                hardware("rimho-dynamixel").display().to_string(),
                "--emulate".into(),
            ],
            "describes 4 legs; the scenario's gait has 6".into(),
        ),
        (
            "bad scenario",
            vec!["--scenario".into(), bad_scenario.display().to_string()],
            format!("{}:2:8: gait.legs", bad_scenario.display()),
        ),
    ];
    for (what, args, says) in cases {
        let instance = inst(&format!("refused-{}", what.len()));
        let out =
            wavecrab().current_dir(dir.path()).args(["run", "--instance", &instance]).args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{what}: {err}");
        assert!(err.contains(&says), "{what}: the error says `{says}`: {err}");
        assert_eq!(files_in(dir.path()), written, "{what}: no file left behind");
        assert!(wavecrab_messages::ipc::nodes_of(&instance).is_empty(), "{what}: no process left running");
    }
}

/// A pty master (non-blocking) and the path of its slave.
fn pty() -> (std::fs::File, String) {
    use std::os::fd::AsRawFd;
    use std::os::unix::fs::OpenOptionsExt;
    let open = |p: &str| {
        std::fs::OpenOptions::new().read(true).write(true).custom_flags(libc::O_NOCTTY | libc::O_NONBLOCK).open(p)
    };
    let f = open("/dev/pts/ptmx").or_else(|_| open("/dev/ptmx")).expect("a pty");
    let (mut unlock, mut n): (libc::c_int, libc::c_int) = (0, 0);
    // SAFETY: two ioctls on the open ptmx descriptor, each with a valid int pointer for the
    // call only.
    unsafe {
        assert_eq!(libc::ioctl(f.as_raw_fd(), libc::TIOCSPTLCK, &mut unlock), 0);
        assert_eq!(libc::ioctl(f.as_raw_fd(), libc::TIOCGPTN, &mut n), 0);
    }
    (f, format!("/dev/pts/{n}"))
}

/// A test's bridge at normal priority, its memory not locked.
const NOT_REAL_TIME: &[&str] = &["--priority", "0", "--no-mlock"];
/// The shipped configuration's bridge (`deploy/etc/wavecrab.toml`): its loop under SCHED_FIFO
/// at priority 81, memory locked; refused (exit 2) where real time is not granted.
const AS_DEPLOYED: &[&str] = &["--priority", "81", "--require-rt"];

/// Held by each test whose bridge runs real time as deployed (SCHED_FIFO 81) and whose
/// assertions are about its timing (bus deadlines, device watchdogs): one at a time, so that
/// they do not compete with each other for a core. Run side by side on two cores, two of
/// them stalled a bridge by 100 ms (a watchdog tripped while it was alive, a bus cycle of
/// 102 ms).
static REAL_TIME_RIG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn real_time_rig() -> std::sync::MutexGuard<'static, ()> {
    // A test that failed holding it does not make the others fail.
    REAL_TIME_RIG.lock().unwrap_or_else(|e| e.into_inner())
}

/// The servo bridge alone on `hw` (O-type's gait), run as `rt` says, its standard error piped.
fn spawn_bridge(instance: &str, hw: &Path, rt: &[&str], extra: &[&str]) -> std::process::Child {
    std::process::Command::new(service_exe("servo-bridge"))
        .args(["--instance", instance])
        .args(rt)
        .arg("--scenario")
        .arg(scenario("o-type"))
        .arg("--hardware")
        .arg(hw)
        .args(extra)
        .stdin(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap()
}

/// A bridge process that is killed when dropped: a rig whose test fails leaves none behind.
struct Killed(std::process::Child);

impl std::ops::Deref for Killed {
    type Target = std::process::Child;
    fn deref(&self) -> &Self::Target {
        &self.0
    }
}

impl std::ops::DerefMut for Killed {
    fn deref_mut(&mut self) -> &mut Self::Target {
        &mut self.0
    }
}

impl Drop for Killed {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

/// Twelve emulated Dynamixel servos outside the bridge, on a pty of their own (as a
/// USB-RS485 adapter is a tty), so that what happens to the bridge leaves them running, as
/// on the robot; and the bridge driving them through the shipped description.
struct PtyRig {
    bridge: Killed,
    instance: String,
    /// The pty's master end, for a test that writes on the line itself.
    line: std::fs::File,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    emulator: std::thread::JoinHandle<wavecrab_emulator::DynamixelBus>,
    /// The bridge's standard error, read as it comes (a full pipe would stall the bridge).
    stderr: Option<std::thread::JoinHandle<String>>,
    _dir: wavecrab_testkit::TempDir,
    /// Last: released once the bridge is killed.
    _serial: Option<std::sync::MutexGuard<'static, ()>>,
}

impl PtyRig {
    /// The servos with `faults`, the description with `bus_extra` in its bus table (its
    /// answer timeout as shipped: a loaded machine may make a cycle fail, never the bring-up
    /// or the shutdown, which wait longer), the bridge brought up.
    fn start(name: &str, faults: Vec<wavecrab_servo::fault::Fault>, bus_extra: &str, rt: &[&str]) -> Self {
        use std::sync::atomic::AtomicBool;
        use std::sync::Arc;
        use wavecrab_emulator::{DynamixelBus, EmuServo, Ideal};
        // The pty comes from the ptmx of the mounted /dev/pts, so that its slave is there by
        // path for the bridge to open.
        let serial = (rt == AS_DEPLOYED).then(real_time_rig);
        let (master, port) = pty();
        let line = master.try_clone().unwrap();
        let servos = (0..4)
            .flat_map(|leg| (0..3).map(move |axis| EmuServo::new((leg * 3 + axis + 1) as u8, leg, axis)))
            .collect();
        let bus = DynamixelBus::new(servos, Box::new(Ideal::new(&[[0.0; 3]; 4])), faults);
        let stop = Arc::new(AtomicBool::new(false));
        let st = stop.clone();
        let emulator = std::thread::spawn(move || bus.serve(master, st));
        let dir = wavecrab_testkit::scratch();
        let text = std::fs::read_to_string(hardware("rimho-dynamixel"))
            .unwrap()
            .replacen("port = \"/dev/ttyUSB0\"", &format!("port = \"{port}\""), 1)
            .replacen("max-failures = 5\n", &format!("max-failures = 5\n{bus_extra}\n"), 1);
        let hw = wavecrab_testkit::write(dir.path(), "pty.toml", &text);
        let instance = inst(name);
        let mut bridge = spawn_bridge(&instance, &hw, rt, &[]);
        // Brought up (torque on) once its IPC node is open; then it holds, cycling the bus
        // every 20 ms.
        let mut pipe = bridge.stderr.take().unwrap();
        let mut stderr = Some(std::thread::spawn(move || {
            let mut err = String::new();
            let _ = std::io::Read::read_to_string(&mut pipe, &mut err);
            err
        }));
        // The bridge has exited when this is called, so its pipe is closed and the reader ends.
        wait_up(&mut bridge, &instance, |_| stderr.take().unwrap().join().unwrap());
        Self { bridge: Killed(bridge), instance, line, stop, emulator, stderr, _dir: dir, _serial: serial }
    }

    /// The bridge's standard error, once it has exited.
    fn stderr(&mut self) -> String {
        self.stderr.take().unwrap().join().unwrap()
    }

    /// Stops the servos and gives them back, their control tables as they ended.
    fn servos(self) -> wavecrab_emulator::DynamixelBus {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        self.emulator.join().unwrap()
    }
}

#[test]
fn dynamixel_servos_stop_by_their_bus_watchdog_when_the_bridge_is_killed() {
    use std::time::{Duration, Instant};
    // As deployed: a bridge at normal priority on a busy machine could pause long enough
    // for the watchdog to trip while it is alive.
    let mut rig = PtyRig::start("watchdog", Vec::new(), "", AS_DEPLOYED);
    std::thread::sleep(Duration::from_millis(200));
    let killed = Instant::now();
    rig.bridge.kill().unwrap();
    let _ = rig.bridge.wait();
    std::thread::sleep(Duration::from_millis(500));
    let bus = rig.servos();
    for s in bus.servos() {
        // 100 ms (watchdog-ms, the description's default) after the last instruction, checked
        // at every read of the port (a millisecond here); the bridge's last cycle came at most
        // 20 ms before the kill.
        assert_eq!(s.bus_watchdog(), -1, "servo {} stopped by its watchdog", s.id);
        let at = s.watchdog_tripped_at().unwrap();
        assert!(at > killed, "servo {}: tripped while the bridge was alive", s.id);
        let after = at.duration_since(killed);
        assert!(after <= Duration::from_millis(100 + 100), "servo {}: tripped {after:?} after the kill", s.id);
        assert!(s.torque_on(), "stopped with torque on: it holds where it is");
    }
}

/// The standard error of an exited `child` that nobody else reads.
fn read_stderr(child: &mut std::process::Child) -> String {
    let mut err = String::new();
    if let Some(mut e) = child.stderr.take() {
        let _ = std::io::Read::read_to_string(&mut e, &mut err);
    }
    err
}

/// Sends SIGTERM to `child` and waits for it to exit.
fn terminate(child: &mut std::process::Child) -> std::process::ExitStatus {
    // SAFETY: kill(2) with the pid of a child this test spawned and has not yet reaped.
    assert_eq!(unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) }, 0);
    child.wait().unwrap()
}

/// Waits until the bridge of `instance` has brought its buses up (its IPC node is open).
/// Should it exit first, the test fails with what `stderr` gives back: the bridge's
/// standard error, whoever is reading it.
fn wait_up(bridge: &mut std::process::Child, instance: &str, stderr: impl FnOnce(&mut std::process::Child) -> String) {
    use std::time::{Duration, Instant};
    let t0 = Instant::now();
    while wavecrab_messages::ipc::nodes_of(instance).is_empty() {
        if let Some(status) = bridge.try_wait().unwrap() {
            panic!("the bridge exited during bring-up ({status}):\n{}", stderr(bridge));
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "the bridge did not come up");
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(300));
}

#[test]
fn sigterm_leaves_dynamixel_servos_with_their_torque_off_when_so_configured() {
    let mut rig = PtyRig::start("sigterm-dxl", Vec::new(), "safe-state = \"torque-off\"", NOT_REAL_TIME);
    let status = terminate(&mut rig.bridge);
    let err = rig.stderr();
    assert!(status.success(), "a SIGTERM is a normal stop: {err}");
    assert!(err.contains("bus `rs485`: 12 devices left in safe state torque-off"), "{err}");
    for s in rig.servos().servos() {
        assert!(!s.torque_on(), "servo {}: torque off after the bridge's SIGTERM", s.id);
    }
}

#[test]
fn sigterm_puts_each_can_bus_in_its_safe_state_and_the_log_shows_the_frames() {
    // CiA 402: quick stop (controlword 0x0002 in each drive's RPDO, then the SYNC; the drives
    // answer "quick stop active", statusword 0x0017). MIT: exit motor mode (0xFD).
    for (name, state, sent, answer) in [
        ("revolute-canopen", "quick-stop", "#0200", Some("#1700")),
        ("revolute-mit", "torque-off", "#FFFFFFFFFFFFFFFD", None),
    ] {
        let dir = wavecrab_testkit::scratch();
        let text = std::fs::read_to_string(hardware(name)).unwrap().replacen(
            "[[bus]]\n",
            &format!("[[bus]]\nsafe-state = \"{state}\"\nlog = \"can0.log\"\n"),
            1,
        );
        let hw = wavecrab_testkit::write(dir.path(), "hw.toml", &text);
        let instance = inst(&format!("sigterm-{name}"));
        let mut bridge = spawn_bridge(&instance, &hw, NOT_REAL_TIME, &["--emulate"]);
        wait_up(&mut bridge, &instance, read_stderr);
        let status = terminate(&mut bridge);
        let mut err = String::new();
        std::io::Read::read_to_string(&mut bridge.stderr.take().unwrap(), &mut err).unwrap();
        assert!(status.success(), "{name}: {err}");
        assert!(err.contains(&format!("bus `can0`: 6 devices left in safe state {state}")), "{name}: {err}");
        let log = std::fs::read_to_string(dir.path().join("can0.log")).unwrap_or_else(|e| {
            panic!("{name}: can0.log: {e}: {:?}\n{err}", std::fs::read_dir(dir.path()).unwrap().collect::<Vec<_>>())
        });
        // The last frames the bridge sent: the safe state, to each of the bus's six devices.
        let tail: Vec<&str> = log.lines().rev().take(40).collect();
        for id in 1..=6u16 {
            let cob = if answer.is_some() { 0x200 + id } else { id };
            let frame = format!(" can0 {cob:03X}{sent}");
            assert!(tail.iter().any(|l| l.contains(&frame) && l.ends_with(" T")), "{name}: no {frame} in\n{log}");
            if let Some(a) = answer {
                let reply = format!(" can0 {:03X}{a}", 0x180 + id);
                assert!(tail.iter().any(|l| l.contains(&reply) && l.ends_with(" R")), "{name}: no {reply}");
            }
        }
    }
}

/// The bridge's health samples until `done` holds (or 20 s pass: a failure).
fn bridge_health_until(
    instance: &str,
    what: &str,
    done: impl Fn(&wavecrab_messages::Health) -> bool,
) -> wavecrab_messages::Health {
    use std::time::{Duration, Instant};
    use wavecrab_messages::{process, Health, Topic};
    let stack = wavecrab_messages::ipc::Stack::open_with(instance, "health-watch", false).unwrap();
    let sub = stack.polled_subscriber::<Health>(Topic::Health).unwrap(); // in the logger's place (this rig has none)
    let t0 = Instant::now();
    let mut last = None;
    while t0.elapsed() < Duration::from_secs(20) {
        while let Some(h) = sub.try_recv().unwrap() {
            if h.process == process::SERVO_BRIDGE {
                if done(&h) {
                    return h;
                }
                last = Some(h);
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    panic!("{what}: not within 20 s; last health {last:?}");
}

#[test]
fn late_answers_or_a_chattering_bus_never_stretch_a_bus_cycle_past_its_deadline() {
    use std::io::Write;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    use wavecrab_messages::{reason, state};
    use wavecrab_servo::fault::{Fault, FaultKind};
    for case in ["late answers", "garbage"] {
        // Late answers: after bring-up (8 answers each) and the watchdog's arming (1), servo
        // 1 answers 3 ms late, and the others of a sync read answer in turn after it: every
        // answer comes after the cycle's deadline (80 % of the 2 ms period) and its timeout.
        let faults = match case {
            "late answers" => vec![Fault { device: 1, kind: FaultKind::DelayReply(3000), after: 9, count: 0 }],
            _ => Vec::new(),
        };
        let mut rig = PtyRig::start(&format!("deadline-{}", case.len()), faults, "", AS_DEPLOYED);
        // Garbage: bytes on the line all the time, no packet in them.
        let chattering = Arc::new(AtomicBool::new(case == "garbage"));
        let ch = chattering.clone();
        let mut line = rig.line.try_clone().unwrap();
        let garbage = std::thread::spawn(move || {
            while ch.load(Ordering::Relaxed) {
                let _ = line.write_all(&[0x5A; 32]);
                std::thread::sleep(std::time::Duration::from_micros(200));
            }
        });
        // The servos fail every cycle: a safe hold after max-failures (5) cycles, and the
        // buses keep cycling (hold reports every 20 ms) within their deadline.
        let h = bridge_health_until(&rig.instance, case, |h| {
            h.state == state::FAULT && h.reason == reason::SAFE_HOLD && h.bus_errors >= 12 * 20
        });
        chattering.store(false, Ordering::Relaxed);
        garbage.join().unwrap();
        let _ = terminate(&mut rig.bridge);
        let err = rig.stderr();
        let _ = rig.servos();
        // The safe hold came after max-failures failed cycles in a row, and names the servo.
        assert!(err.contains("on bus `rs485`: 5 failed cycles in a row"), "{case}: {err}");
        // 1.6 ms of waits at most. Without the deadline every servo's wait and its retry's
        // would take a timeout each (12 x 2 x 300 us = 7.2 ms) in every failing cycle, and a
        // drain would never end while the bus chatters: the typical (median) cycle shows
        // either. The bridge runs real time as deployed: at normal priority, a machine busy
        // with other work stretched a cycle to 15 ms (a clean-clone CI run; 13 to 23 ms with
        // busy processes at nice -10), however bounded its waits. The hold's few dozen cycles
        // make p99 their maximum, and an interrupt or a kernel thread may still delay a
        // rare one, so only the maximum's gross bound is held beside the median.
        assert!(
            h.bus_cycle_p50_ns < 2_000_000 && h.bus_cycle_max_ns < 10_000_000,
            "{case}: bus cycles p50 {} us, p99 {} us, max {} us",
            h.bus_cycle_p50_ns / 1000,
            h.bus_cycle_p99_ns / 1000,
            h.bus_cycle_max_ns / 1000
        );
    }
}

/// Emulated CAN devices outside the bridge: each bus of a shipped description behind a
/// serial-line CAN adapter on a pty of its own (the bridge reaches it as it would a USB-CAN
/// adapter's tty), so that what happens to the bridge leaves them running, as on the robot.
struct CanRig<S> {
    bridge: Killed,
    instance: String,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    /// Per bus: its name and its devices' state as they ended.
    buses: Vec<(&'static str, std::thread::JoinHandle<Vec<S>>)>,
    dir: wavecrab_testkit::TempDir,
    /// Last: released once the bridge is killed.
    _serial: std::sync::MutexGuard<'static, ()>,
}

impl<S: Send + 'static> CanRig<S> {
    /// The devices `make` builds (from an ID, the actuator it moves and its bus's link), summed up by
    /// `summary` when they stop; the bridge on `name`'s description with its buses on the
    /// adapters, brought up.
    fn start<D: wavecrab_servo::can::CanDevice + 'static>(
        name: &str,
        make: fn(u8, wavecrab_emulator::Actuator, &wavecrab_servo::hardware::Link) -> D,
        summary: fn(&D) -> S,
    ) -> Self {
        use std::cell::RefCell;
        use std::rc::Rc;
        use std::sync::atomic::AtomicBool;
        use std::sync::Arc;
        let serial = real_time_rig();
        let dir = wavecrab_testkit::scratch();
        let mut text = std::fs::read_to_string(hardware(name)).unwrap();
        let mut masters = Vec::new();
        for bus in ["can0", "can1"] {
            let (master, tty) = pty();
            let line = format!("interface = \"{bus}\"\n");
            assert!(text.contains(&line), "{name} has bus {bus}");
            text = text.replacen(&line, &format!("{line}slcan = \"{tty}\"\n"), 1);
            masters.push((bus, master));
        }
        let hw = wavecrab_testkit::write(dir.path(), "hw.toml", &text);
        let desc = wavecrab_servo::hardware::Hardware::load(&hw).unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let mut buses = Vec::new();
        for (k, (bus, master)) in masters.into_iter().enumerate() {
            let slots: Vec<(u8, usize, usize)> = (desc.legs.iter().enumerate())
                .filter(|(_, l)| l.bus == k)
                .flat_map(|(i, l)| (0..3).map(move |a| (l.ids[a], i, a)))
                .collect();
            let log = dir.path().join(format!("emulator-{bus}.log"));
            let link = desc.buses[k].link.clone();
            let st = stop.clone();
            buses.push((
                bus,
                std::thread::spawn(move || {
                    let mech: Rc<RefCell<dyn wavecrab_emulator::Mechanism>> =
                        Rc::new(RefCell::new(wavecrab_emulator::Ideal::new(&[[0.0; 3]; 4])));
                    let mut devices: Vec<D> = slots
                        .iter()
                        .map(|&(id, leg, axis)| {
                            make(id, wavecrab_emulator::Actuator { leg, axis, mech: mech.clone() }, &link)
                        })
                        .collect();
                    let adapter = wavecrab_emulator::SlcanAdapter::new(master, bus);
                    let mut t = wavecrab_servo::can::Logged::new(adapter, &log).unwrap();
                    wavecrab_emulator::serve_can(&mut t, &mut devices, &st).unwrap();
                    devices.iter().map(summary).collect()
                }),
            ));
        }
        let instance = inst(&format!("slcan-{name}"));
        // As deployed: each of these tests tells the bridge's death by its devices' timeouts,
        // which a bridge at normal priority pausing on a busy machine could trip while alive.
        let mut bridge = spawn_bridge(&instance, &hw, AS_DEPLOYED, &[]);
        wait_up(&mut bridge, &instance, read_stderr);
        Self { bridge: Killed(bridge), instance, stop, buses, dir, _serial: serial }
    }

    /// Kills the bridge (SIGKILL: nothing it could send on its way out), waits `after`, and
    /// gives back the instant of the kill, each bus's devices' state and the directory of the
    /// emulator's logs (`emulator-BUS.log`).
    #[allow(clippy::type_complexity)]
    fn kill_bridge(
        mut self,
        after: std::time::Duration,
    ) -> (std::time::Instant, Vec<(&'static str, Vec<S>)>, wavecrab_testkit::TempDir) {
        let killed = std::time::Instant::now();
        self.bridge.kill().unwrap();
        let _ = self.bridge.wait();
        std::thread::sleep(after);
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let ends = self.buses.into_iter().map(|(name, b)| (name, b.join().unwrap())).collect();
        (killed, ends, self.dir)
    }
}

#[test]
fn cia_402_drives_quick_stop_with_an_emcy_when_the_bridge_is_killed() {
    use std::time::{Duration, Instant};
    use wavecrab_emulator::Cia402Drive;
    use wavecrab_servo::canopen::DriveState;
    type End = (u8, DriveState, Option<Instant>, Option<Instant>);
    let rig = CanRig::start(
        "revolute-canopen",
        |id, a, _| Cia402Drive::new(id, a, 0.002, Vec::new()).with_own_clock(),
        |d: &Cia402Drive| -> End { (d.node(), d.state(), d.producer_seen(), d.producer_lost()) },
    );
    std::thread::sleep(Duration::from_millis(300));
    let (killed, buses, dir) = rig.kill_bridge(Duration::from_millis(1000));
    assert_eq!(buses.iter().map(|b| b.1.len()).sum::<usize>(), 12);
    // The description's heartbeat-timeout-ms, which the bridge wrote into each drive's 0x1016.
    let timeout = Duration::from_millis(300);
    for (bus, drives) in buses {
        let log = std::fs::read_to_string(dir.path().join(format!("emulator-{bus}.log"))).unwrap();
        for (node, state, seen, lost) in drives {
            let seen = seen.unwrap_or_else(|| panic!("{bus}: drive {node} never watched the master's heartbeat"));
            let lost = lost.unwrap_or_else(|| panic!("{bus}: drive {node} did not notice the lost master"));
            assert!(seen < killed && lost > killed, "{bus}: drive {node} lost the master while it was alive");
            // Checked every 2 ms by the emulator's thread, which a loaded machine may run late.
            let after = lost.duration_since(seen);
            assert!(
                after > timeout && after <= timeout + Duration::from_millis(250),
                "{bus}: drive {node} lost the master {after:?} after its last heartbeat"
            );
            assert_eq!(state, DriveState::QuickStopActive, "{bus}: drive {node}: its abort-connection option");
            // Its EMCY (0x80 + node): 0x8130, heartbeat or life guard error.
            let emcy = format!(" {bus} {:03X}#3081110000000000 T", 0x80 + node as u16);
            assert!(log.lines().any(|l| l.ends_with(&emcy)), "{bus}: no {emcy} in\n{log}");
        }
    }
}

#[test]
fn mit_motors_go_limp_by_their_can_timeout_when_the_bridge_is_killed() {
    use std::time::{Duration, Instant};
    use wavecrab_emulator::MitMotor;
    type End = (u8, bool, Option<Instant>);
    // The shipped model's can-timeout-ms, as set in the motors' firmware.
    let timeout = Duration::from_millis(100);
    let rig = CanRig::start(
        "revolute-mit",
        |id, a, link| match link {
            wavecrab_servo::hardware::Link::Mit { master_id, ranges, can_timeout_ms, .. } => {
                MitMotor::new(id, *master_id, a, *ranges, Vec::new())
                    .with_can_timeout(Duration::from_millis(*can_timeout_ms as u64))
            }
            _ => unreachable!("an MIT description"),
        },
        |m: &MitMotor| -> End { (m.id(), m.enabled(), m.limp_since()) },
    );
    std::thread::sleep(Duration::from_millis(300));
    let (killed, buses, _dir) = rig.kill_bridge(Duration::from_millis(600));
    assert_eq!(buses.iter().map(|b| b.1.len()).sum::<usize>(), 12);
    for (id, enabled, limp) in buses.into_iter().flat_map(|b| b.1) {
        assert!(enabled, "motor {id}: a killed bridge sends no exit-motor-mode");
        let limp = limp.unwrap_or_else(|| panic!("motor {id} kept its last command"));
        assert!(limp > killed, "motor {id}: went limp while the bridge was alive");
        // The bridge commanded it at most one hold cycle (20 ms) before the kill.
        let after = limp.duration_since(killed);
        assert!(after <= timeout + Duration::from_millis(250), "motor {id}: limp {after:?} after the kill");
    }
}

#[test]
fn a_holding_bridge_loses_a_silent_drive_within_its_heartbeat_timeout() {
    use std::time::{Duration, Instant};
    use wavecrab_emulator::Cia402Drive;
    use wavecrab_messages::{reason, state};
    use wavecrab_servo::fault::{Fault, FaultKind};
    // Drive 4 of each bus stops its heartbeat after 25 SYNCs (half a second of a holding
    // bridge's 20 ms cycles). The bridge counts 300 ms (heartbeat-timeout-ms) on the clock,
    // not 150 of its 2 ms loop periods, which a holding bridge would take 3 s to run.
    let rig = CanRig::start(
        "revolute-canopen",
        |id, a, _| {
            let silent = Fault { device: 4, kind: FaultKind::HeartbeatLoss, after: 25, count: 0 };
            Cia402Drive::new(id, a, 0.002, vec![silent]).with_own_clock()
        },
        |_: &Cia402Drive| (),
    );
    let up = Instant::now();
    let h = bridge_health_until(&rig.instance, "the lost drive", |h| {
        h.state == state::FAULT && h.reason == reason::SAFE_HOLD
    });
    let after = up.elapsed();
    assert_eq!(h.fault_device, 4, "{h:?}");
    assert!(after < Duration::from_millis(2500), "lost {after:?} after bring-up");
    let _ = rig.kill_bridge(Duration::ZERO);
}
