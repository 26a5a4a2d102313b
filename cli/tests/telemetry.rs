//! The telemetry service, checked from outside by an independent Foxglove WebSocket client
//! (`tests/node/check_telemetry.js`: the npm package `@foxglove/ws-protocol` run by Node),
//! against a walking stack started with `wavecrab run --telemetry`.
//!
//! Needs Node and `tests/node/node_modules` (`tests/setup` installs them); the network
//! namespace test needs root and `ip`. Where they are missing the tests say NOT RUN (under
//! CI they fail instead).

use std::net::TcpStream;
use std::path::PathBuf;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

mod common;
use common::{inst, repo, run_flat, scenario, tmp, MissBlocks};
use wavecrab_messages::ipc::{Stack, Sub};
use wavecrab_messages::{process, Health, Setpoints, Topic, VERSION};

fn client_script() -> PathBuf {
    repo().join("tests/node/check_telemetry.js")
}

/// What keeps these tests from running here, if anything.
fn missing_node() -> Option<String> {
    let node = Command::new("node").arg("--version").output();
    if !node.is_ok_and(|o| o.status.success()) {
        return Some("Node is not installed".into());
    }
    if !repo().join("tests/node/node_modules/@foxglove/ws-protocol").exists() {
        return Some("tests/node/node_modules is missing (run tests/setup)".into());
    }
    None
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A walking stack (`wavecrab run`) serving telemetry on `listen`; stopped when dropped.
struct Walking {
    run: Child,
    instance: String,
}

impl Walking {
    fn start(name: &str, listen: &str) -> Self {
        let instance = inst(name);
        let args = ["--duration-s", "600", "--instance", &instance, "--telemetry", listen];
        let run =
            run_flat(&args, &tmp(&format!("{name}.mcap"))).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
        Self { run, instance }
    }

    /// Waits until something listens on `addr`.
    fn reachable(&self, addr: &str) {
        let start = Instant::now();
        while TcpStream::connect(addr).is_err() {
            assert!(start.elapsed() < Duration::from_secs(60), "telemetry never listened on {addr}");
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn stop(mut self) {
        // SAFETY: signalling a child process this test started.
        unsafe { libc::kill(self.run.id() as i32, libc::SIGTERM) };
        let st = self.run.wait().unwrap();
        assert!(st.success(), "wavecrab run ended with {st}");
        std::mem::forget(self);
    }
}

impl Drop for Walking {
    fn drop(&mut self) {
        // SAFETY: signalling a child process this test started.
        unsafe { libc::kill(self.run.id() as i32, libc::SIGTERM) };
        let _ = self.run.wait();
    }
}

fn client(prefix: &[&str], url: &str, seconds: u32, mode: &[&str]) -> Command {
    let mut c = Command::new(prefix.first().copied().unwrap_or("node"));
    c.args(prefix.iter().skip(1));
    if !prefix.is_empty() {
        c.arg("node");
    }
    c.arg(client_script()).arg(url).arg(seconds.to_string()).args(mode);
    c.stdin(Stdio::null());
    c
}

fn report(out: &Output) -> Value {
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().rev().find(|l| l.starts_with('{')).unwrap_or("{}");
    serde_json::from_str(line).unwrap_or(Value::Null)
}

/// A telemetry service the test started beside a walking stack; killed when dropped.
struct Served(Child);

impl Served {
    /// `wavecrab-telemetry` on `listen`, with `extra` arguments.
    fn start(instance: &str, listen: &str, extra: &[&str]) -> Self {
        let child = Command::new(common::service_exe("telemetry"))
            .args(["--instance", instance, "--listen", listen])
            .args(extra)
            .arg("--scenario")
            .arg(scenario("flat"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        Self(child)
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The newest health of every process, through the logger's relay.
struct Healths {
    sub: Sub<Health>,
    last: [Option<Health>; 5],
}

impl Healths {
    fn new(stack: &Stack) -> Self {
        Self { sub: stack.observer::<Health>(Topic::Health).unwrap(), last: [None; 5] }
    }

    fn coordinator_past(&mut self, tick: u64) -> Health {
        let start = Instant::now();
        loop {
            while let Some(h) = self.sub.try_recv().unwrap() {
                if h.version == VERSION && (h.process as usize) < self.last.len() {
                    self.last[h.process as usize] = Some(h);
                }
            }
            if let Some(h) = self.last[process::COORDINATOR as usize].filter(|h| h.tick > tick) {
                return h;
            }
            assert!(start.elapsed() < Duration::from_secs(60), "no coordinator health past tick {tick}");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// A block of `ms` from the coordinator's health `from` on, into `blocks`; `from`
    /// becomes its end.
    fn block(&mut self, with: bool, from: &mut Health, blocks: &mut MissBlocks, ms: u64) {
        std::thread::sleep(Duration::from_millis(ms));
        let to = self.coordinator_past(from.tick);
        blocks.add(with, from, &to);
        *from = to;
    }

    fn of(&self, p: u8) -> Health {
        self.last[p as usize].unwrap_or_default()
    }
}

fn every_channel_with_its_schema_at_its_rate() {
    let port = free_port();
    let addr = format!("127.0.0.1:{port}");
    let stack_run = Walking::start("t-tel", &port.to_string());
    stack_run.reachable(&addr);
    let stack = Stack::open_with(&stack_run.instance, "telemetry-test", false).unwrap();
    let mut h = Healths::new(&stack);
    let a0 = h.coordinator_past(1500);
    let url = format!("ws://{addr}");

    // Deadline misses with a stalled client against the same run's without one, in blocks
    // of 1.5 s: four times A, a stalled client (B B, from 1.5 s after it started), A.
    let mut blocks = MissBlocks::default();
    let mut from = a0;
    for _ in 0..4 {
        h.block(false, &mut from, &mut blocks, 1500);
        let mut stalled = client(&[], &url, 5, &["stall"]).stdout(Stdio::null()).spawn().unwrap();
        std::thread::sleep(Duration::from_millis(1500));
        from = h.coordinator_past(from.tick);
        h.block(true, &mut from, &mut blocks, 1500);
        h.block(true, &mut from, &mut blocks, 1500);
        let _ = stalled.wait();
        from = h.coordinator_past(from.tick);
        h.block(false, &mut from, &mut blocks, 1500);
    }
    blocks.assert_no_more_misses("a stalled client");
    let a1 = h.coordinator_past(from.tick);
    let logger_dropped = h.of(process::LOGGER).dropped;
    let allocations = a1.loop_allocations;

    // A client that subscribes to everything and then stops reading, and beside it one that
    // checks every message against its channel's schema.
    let mut stalled = client(&[], &url, 14, &["stall"]).stdout(Stdio::null()).spawn().unwrap();
    std::thread::sleep(Duration::from_secs(2));
    let out = client(&[], &url, 6, &["check"]).output().unwrap();
    let r = report(&out);
    assert!(out.status.success(), "{r}\n{}", String::from_utf8_lossy(&out.stderr));
    let rate = |t: &str| r["rates"][t].as_f64().unwrap_or(0.0);
    let count = |t: &str| r["counts"][t].as_u64().unwrap_or(0);
    // At most the documented rate (the decimation's promise); at least a fifth of it (a
    // loaded machine slows the stack itself).
    for t in ["/setpoints", "/feedback", "/contacts", "/scalars"] {
        assert!((10.0..=60.0).contains(&rate(t)), "{t} at {} Hz, documented 50: {r}", rate(t));
    }
    for t in ["/scene", "/tf"] {
        assert!((5.0..=30.0).contains(&rate(t)), "{t} at {} Hz, documented 25: {r}", rate(t));
    }
    for t in ["/gait_events", "/health", "/config", "/telemetry"] {
        assert!(count(t) > 0, "{t}: nothing in 6 s: {r}");
    }
    assert!(r["scene_ticks_compared"].as_u64().unwrap() >= 50, "{r}");
    assert_eq!(r["mismatches"].as_array().unwrap().len(), 0, "{r}");
    let _ = stalled.wait();
    let b1 = h.coordinator_past(a1.tick);
    assert_eq!(b1.loop_allocations, allocations, "the coordinator's ticks allocated nothing");
    assert_eq!(h.of(process::LOGGER).dropped, logger_dropped, "nothing lost on the control topics (recorded whole)");

    // kill -9 of the telemetry service costs the walk nothing. Eight rounds: a block of
    // 0.75 s with the service serving, kill -9, a block of 0.75 s from the kill on; between
    // rounds (outside the blocks) the test starts the service again. Interleaved, so that a
    // burst of the machine, which on a shared VM lasts seconds, lands in either kind: a
    // window after a single kill, against one measured half a minute before it, failed so.
    let mut kills = MissBlocks::default();
    let mut served: Option<Served> = None;
    let mut addr = addr;
    let mut from = h.coordinator_past(b1.tick);
    for round in 0..8 {
        h.block(false, &mut from, &mut kills, 750);
        let pid = match &served {
            Some(s) => s.0.id() as i32,
            None => common::pid_of(&stack_run.instance, "wavecrab-telemetry").expect("telemetry runs"),
        };
        // SAFETY: signalling a process of this test's own stack.
        unsafe { libc::kill(pid, libc::SIGKILL) };
        h.block(true, &mut from, &mut kills, 750);
        drop(served.take());
        assert!(TcpStream::connect(&addr).is_err(), "the killed service no longer listens on {addr}");
        if round < 7 {
            addr = format!("127.0.0.1:{}", free_port());
            served = Some(Served::start(&stack_run.instance, &addr, &[]));
            stack_run.reachable(&addr);
            std::thread::sleep(Duration::from_millis(250));
            from = h.coordinator_past(from.tick);
        }
    }
    kills.assert_no_more_misses("kill -9 of the telemetry service");
    assert_eq!(from.loop_allocations, allocations);
    assert_eq!(from.ipc_errors, b1.ipc_errors, "no IPC call of the coordinator failed");
    stack_run.stop();
}

fn commands_only_when_offered() {
    let port = free_port();
    let addr = format!("127.0.0.1:{port}");
    let stack_run = Walking::start("t-tel-cmd", &port.to_string());
    stack_run.reachable(&addr);
    // Read-only (as `wavecrab run --telemetry` starts it): no service, a call is refused.
    let out = client(&[], &format!("ws://{addr}"), 3, &["call", "stop"]).output().unwrap();
    let r = report(&out);
    assert!(!out.status.success(), "{r}");
    assert_eq!(r["offered"].as_array().map(|a| a.len()), Some(0), "{r}");
    assert!(
        r["failures"].as_array().is_some_and(|f| !f.is_empty())
            || r["statuses"].as_array().is_some_and(|s| !s.is_empty()),
        "the call is refused with a reason: {r}"
    );
    // With --allow-commands: stop brings the robot to a four-leg stance, as `wavecrab ctl stop`.
    let port2 = free_port();
    let addr2 = format!("127.0.0.1:{port2}");
    let served = Served::start(&stack_run.instance, &addr2, &["--allow-commands"]);
    stack_run.reachable(&addr2);
    let stack = Stack::open_with(&stack_run.instance, "telemetry-cmd-test", false).unwrap();
    let sps = stack.observer::<Setpoints>(Topic::Setpoints).unwrap();
    let out = client(&[], &format!("ws://{addr2}"), 3, &["call", "stop"]).output().unwrap();
    let r = report(&out);
    assert!(out.status.success(), "{r}\n{}", String::from_utf8_lossy(&out.stderr));
    let reply: Value = serde_json::from_str(r["replies"][0].as_str().unwrap()).unwrap();
    assert_eq!(reply["accepted"], true, "{reply}");
    let start = Instant::now();
    loop {
        let mut last = None;
        while let Some(s) = sps.try_recv().unwrap() {
            last = Some(s);
        }
        if let Some(s) = last {
            if s.mode == 3 && s.leg_state[..4] == [0, 0, 0, 0] {
                break;
            }
        }
        assert!(start.elapsed() < Duration::from_secs(60), "no four-leg halt after the stop service");
        std::thread::sleep(Duration::from_millis(50));
    }
    drop(served);
    stack_run.stop();
}

/// A network namespace joined to this one by a veth pair; removed when dropped.
struct Netns {
    name: String,
    host: String,
}

impl Netns {
    fn sh(cmd: &str) -> bool {
        Command::new("sh").arg("-c").arg(cmd).status().is_ok_and(|s| s.success())
    }

    fn make() -> Self {
        let id = std::process::id() % 10_000;
        let (name, host, peer) = (format!("wct{id}"), format!("wcth{id}"), format!("wctn{id}"));
        let n = Self { name: name.clone(), host: host.clone() };
        for cmd in [
            format!("ip netns add {name}"),
            format!("ip link add {host} type veth peer name {peer}"),
            format!("ip link set {peer} netns {name}"),
            format!("ip addr add 10.77.0.1/30 dev {host}"),
            format!("ip link set {host} up"),
            format!("ip netns exec {name} ip addr add 10.77.0.2/30 dev {peer}"),
            format!("ip netns exec {name} ip link set {peer} up"),
            format!("ip netns exec {name} ip link set lo up"),
        ] {
            assert!(Self::sh(&cmd), "{cmd} failed");
        }
        n
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        Self::sh(&format!("ip link del {} 2>/dev/null", self.host));
        Self::sh(&format!("ip netns del {}", self.name));
    }
}

fn only_the_configured_interface_is_reachable() {
    let ns = Netns::make();
    let prefix = ["ip", "netns", "exec", ns.name.as_str()];
    // Bound to the veth's address: the client in the other namespace reaches it.
    let port = free_port();
    let addr = format!("10.77.0.1:{port}");
    let stack_run = Walking::start("t-tel-ns", &addr);
    stack_run.reachable(&addr);
    let out = client(&prefix, &format!("ws://{addr}"), 4, &["check"]).output().unwrap();
    let r = report(&out);
    assert!(out.status.success(), "{r}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(r["counts"]["/setpoints"].as_u64().unwrap_or(0) > 0, "{r}");
    stack_run.stop();
    // On the default address (loopback): the same client is refused.
    let port = free_port();
    let stack_run = Walking::start("t-tel-lo", &port.to_string());
    stack_run.reachable(&format!("127.0.0.1:{port}"));
    let out = client(&prefix, &format!("ws://10.77.0.1:{port}"), 3, &["check"]).output().unwrap();
    let r = report(&out);
    assert!(!out.status.success(), "a loopback-bound stack served another namespace: {r}");
    assert_eq!(r["counts"].as_object().map(|c| c.len()), Some(0), "{r}");
    stack_run.stop();
}

fn main() {
    let mut args = libtest_mimic::Arguments::from_args();
    // One at a time: each test walks a real-time stack of its own, and the stalled-client
    // test compares the coordinator's misses with its own run's figures without clients.
    // Another test's stack starting or stopping on this machine's two cores in between
    // would be load that neither window shares (a CI run failed so: 170 misses in the
    // first window, 1480 in the second, while the other two tests' stacks came and went).
    args.test_threads.get_or_insert(1);
    // SAFETY: geteuid() has no preconditions.
    let root = unsafe { libc::geteuid() } == 0;
    let ci = std::env::var_os("CI").is_some();
    let tests: [(&str, fn(), bool); 3] = [
        (
            "an_independent_client_gets_every_channel_with_its_schema_at_its_rate_and_a_stalled_one_costs_nothing",
            every_channel_with_its_schema_at_its_rate,
            false,
        ),
        (
            "operator_commands_are_refused_unless_offered_and_stop_ends_in_a_four_leg_stance",
            commands_only_when_offered,
            false,
        ),
        (
            "a_client_in_another_network_namespace_reaches_only_a_stack_bound_to_that_interface",
            only_the_configured_interface_is_reachable,
            true,
        ),
    ];
    let mut trials = Vec::new();
    for (name, f, needs_root) in tests {
        let missing =
            missing_node().or_else(|| (needs_root && !root).then(|| "network namespaces need root".to_owned()));
        trials.push(match missing {
            None => libtest_mimic::Trial::test(name, move || {
                f();
                Ok(())
            }),
            Some(why) if ci => {
                libtest_mimic::Trial::test(name, move || Err(format!("CI must run this test: {why}").into()))
            }
            Some(why) => {
                libtest_mimic::Trial::test(format!("{name} -- NOT RUN: {why}"), || Ok(())).with_ignored_flag(true)
            }
        });
    }
    libtest_mimic::run(&args, trials).exit();
}
