//! Observers that come and go (`wavecrab top`, raw iceoryx2 subscribers) against a walking
//! stack cost its control loops nothing: they read the logger's relay, and the control
//! services have no place for them.

use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;

mod common;
use common::{inst, rank_p_value, run_flat, tmp, wavecrab, MissBlocks};
use wavecrab_messages::ipc::Stack;
use wavecrab_messages::{process, Health, Setpoints, Topic, VERSION};

/// The newest health of the three control loops, read through the relay.
struct Loops {
    sub: wavecrab_messages::ipc::Sub<Health>,
    last: [Option<Health>; 4],
}

impl Loops {
    fn poll(&mut self) {
        while let Some(h) = self.sub.try_recv().unwrap() {
            if h.version == VERSION && (h.process as usize) < self.last.len() {
                self.last[h.process as usize] = Some(h);
            }
        }
    }

    /// Fresh health of every control loop, once the coordinator is past tick `after`.
    fn after(&mut self, after: u64) -> [Health; 3] {
        let start = Instant::now();
        loop {
            self.poll();
            let l = &self.last;
            if let (Some(c), Some(b), Some(m)) = (
                l[process::COORDINATOR as usize],
                l[process::SERVO_BRIDGE as usize],
                l[process::CONTACT_MONITOR as usize],
            ) {
                if c.tick > after && b.tick > after && m.tick > after {
                    return [c, b, m];
                }
            }
            assert!(start.elapsed() < Duration::from_secs(60), "no health past tick {after}: {:?}", self.last);
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// A small deterministic generator for the raw subscribers' moments (xorshift).
struct Moments(u64);

impl Moments {
    fn next_ms(&mut self, below: u64) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0 % below
    }
}

/// A raw iceoryx2 subscriber: refused on the control service, served by the relay for a
/// random while. Returns how many setpoints it got.
fn raw_subscriber(instance: &str, n: usize, hold_ms: u64) -> usize {
    let node = NodeBuilder::new()
        .name(&NodeName::new(&format!("raw-observer-{n}")).unwrap())
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .unwrap();
    let control: ServiceName = Topic::Setpoints.service(instance).as_str().try_into().unwrap();
    let service = node.service_builder(&control).publish_subscribe::<Setpoints>().open().unwrap();
    assert!(
        service.subscriber_builder().create().is_err(),
        "a raw subscriber found a place on the coordinator's own setpoints service"
    );
    drop(service);
    let observed: ServiceName = Topic::Setpoints.observed(instance).as_str().try_into().unwrap();
    let service = node.service_builder(&observed).publish_subscribe::<Setpoints>().open().unwrap();
    let sub = service.subscriber_builder().create().unwrap();
    let start = Instant::now();
    let mut got = 0;
    while start.elapsed() < Duration::from_millis(hold_ms) || got == 0 {
        while let Ok(Some(_)) = sub.receive() {
            got += 1;
        }
        assert!(start.elapsed() < Duration::from_secs(10), "the relay served raw subscriber {n} nothing");
        std::thread::sleep(Duration::from_millis(5));
    }
    got
}

/// Waits for a `top` view; whether it showed the coordinator's line (seen through the relay).
fn top_showed_coordinator(t: Child) -> bool {
    let out = t.wait_with_output().unwrap();
    assert!(out.status.success(), "top: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).lines().any(|l| l.starts_with("coordinator") && !l.contains("not seen"))
}

fn top(instance: &str) -> Child {
    wavecrab()
        .args(["top", "--instance", instance, "--frames", "1", "--interval-ms", "300"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

#[test]
fn fifty_observers_joining_and_leaving_add_no_allocation_to_any_control_tick() {
    let instance = inst("t-observers");
    let rec = tmp("t-observers.mcap");
    let mut run = run_flat(&["--duration-s", "300", "--instance", &instance], &rec)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stack = Stack::open_with(&instance, "observers-test", false).unwrap();
    let mut loops = Loops { sub: stack.observer::<Health>(Topic::Health).unwrap(), last: [None; 4] };
    // Past warm-up (allocation counting starts a few hundred ticks in).
    let a0 = loops.after(1500);
    // 16 blocks, A B B A four times: A nobody else watches for a second; B a share of the
    // 50 observers, 25 `top` views and 25 raw subscribers, come and go at random moments.
    let mut moments = Moments(0x9e37_79b9_7f4a_7c15 ^ u64::from(std::process::id()));
    let mut blocks = MissBlocks::default();
    let (mut tops_done, mut saw_coordinator, mut got) = (0, false, Vec::new());
    let mut from = a0;
    let mut next = 0;
    for block in 0..16 {
        let with = matches!(block % 4, 1 | 2);
        if with {
            // The k-th of the 8 B blocks takes its share of the 25 pairs.
            let k = block / 2;
            let share = 25 * (k + 1) / 8 - 25 * k / 8;
            let mut tops: Vec<Child> = Vec::new();
            let mut raw = Vec::new();
            for _ in 0..share {
                let (inst2, hold, n) = (instance.clone(), 20 + moments.next_ms(400), next);
                next += 1;
                raw.push(std::thread::spawn(move || raw_subscriber(&inst2, n, hold)));
                tops.push(top(&instance));
                std::thread::sleep(Duration::from_millis(moments.next_ms(300)));
                loops.poll();
                // At most three views at once.
                while tops.len() >= 3 {
                    saw_coordinator |= top_showed_coordinator(tops.remove(0));
                    tops_done += 1;
                }
            }
            for t in tops {
                saw_coordinator |= top_showed_coordinator(t);
                tops_done += 1;
            }
            got.extend(raw.into_iter().map(|h| h.join().unwrap()));
        } else {
            std::thread::sleep(Duration::from_secs(1));
        }
        let to = loops.after(from[0].tick);
        blocks.add(with, &from[0], &to[0]);
        from = to;
    }
    assert_eq!((tops_done, got.len()), (25, 25));
    assert!(saw_coordinator, "top showed the coordinator through the relay");
    assert!(got.iter().all(|g| *g > 0), "every raw subscriber was served: {got:?}");

    for (i, name) in ["coordinator", "servo-bridge", "contact-monitor"].iter().enumerate() {
        assert_eq!(
            from[i].loop_allocations, a0[i].loop_allocations,
            "{name}: no allocation in its ticks while 50 observers came and went"
        );
    }
    // Deadline misses: within the rate of the same run without observers (a join made
    // inside a tick costs about a period, so 50 of them would show in every B block).
    blocks.assert_no_more_misses("50 observers");

    // The stack stops cleanly.
    // SAFETY: signalling a child process this test started.
    unsafe { libc::kill(run.id() as i32, libc::SIGTERM) };
    let status = run.wait().unwrap();
    let mut err = String::new();
    use std::io::Read as _;
    run.stderr.take().unwrap().read_to_string(&mut err).unwrap();
    assert!(status.success(), "{err}");
}

#[test]
fn the_rank_judgement_sees_a_load_in_every_block_and_not_a_burst_in_one() {
    let quiet = [0.0, 0.5, 0.0, 4.0, 0.0, 0.1, 0.0, 0.9];
    // One more miss per 1000 ticks in each block with the load: every one ranks on top.
    let loaded: Vec<f64> = quiet.iter().map(|r| r + 5.0).collect();
    assert!((rank_p_value(&loaded, &quiet) - 1.0 / 12870.0).abs() < 1e-12);
    // A burst of the machine in one block with the load, the others like the quiet ones.
    let burst = [0.0, 0.5, 0.0, 40.0, 0.0, 0.1, 0.0, 0.9];
    assert!(rank_p_value(&burst, &quiet) > 0.1);
    // The same figures on both sides: no evidence either way.
    assert!(rank_p_value(&quiet, &quiet) > 0.4);
    assert_eq!(rank_p_value(&[0.0; 8], &[0.0; 8]), 1.0);
}
