//! The whole control path is real time: the coordinator, the servo bridge and the contact
//! monitor each run their loop under SCHED_FIFO at the configured priority, pinned to the
//! configured CPU, while their supervisor threads run under SCHED_OTHER off that CPU. Checked
//! with `chrt -p` and `taskset -p`, as an engineer checks a deployed robot.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{inst, pid_of, run_flat, scenario, service_exe, tmp};

/// `chrt -p ID` and `taskset -p ID`: (policy line, priority, affinity mask).
fn sched_of(id: i32) -> (String, i32, u64) {
    let chrt = Command::new("chrt").args(["-p", &id.to_string()]).output().unwrap();
    let text = String::from_utf8_lossy(&chrt.stdout).into_owned();
    let policy = text
        .lines()
        .find(|l| l.contains("scheduling policy"))
        .unwrap_or_else(|| panic!("chrt -p {id}: {text}"))
        .to_owned();
    let prio = text
        .lines()
        .find(|l| l.contains("scheduling priority"))
        .and_then(|l| l.rsplit(':').next())
        .and_then(|p| p.trim().parse().ok())
        .unwrap_or_else(|| panic!("chrt -p {id}: {text}"));
    let ts = Command::new("taskset").args(["-p", &id.to_string()]).output().unwrap();
    let t = String::from_utf8_lossy(&ts.stdout).into_owned();
    let mask = t
        .rsplit(':')
        .next()
        .and_then(|m| u64::from_str_radix(m.trim(), 16).ok())
        .unwrap_or_else(|| panic!("taskset -p {id}: {t}"));
    (policy, prio, mask)
}

/// The thread of process `pid` called `name`.
fn thread_named(pid: i32, name: &str) -> Option<i32> {
    std::fs::read_dir(format!("/proc/{pid}/task")).ok()?.find_map(|e| {
        let tid: i32 = e.ok()?.file_name().to_str()?.parse().ok()?;
        let comm = std::fs::read_to_string(format!("/proc/{pid}/task/{tid}/comm")).ok()?;
        (comm.trim() == name).then_some(tid)
    })
}

/// The loop of `service` (process `pid`) runs SCHED_FIFO at `prio`, pinned to `cpu` when
/// one is given.
fn assert_loop(service: &str, pid: i32, prio: i32, cpu: Option<usize>) {
    let (policy, p, mask) = sched_of(pid);
    assert!(policy.contains("SCHED_FIFO"), "{service}: {policy}");
    assert_eq!(p, prio, "{service}: priority");
    if let Some(cpu) = cpu {
        assert_eq!(mask, 1 << cpu, "{service}: pinned to CPU {cpu}");
    }
}

struct Stop(Vec<Child>);

impl Drop for Stop {
    fn drop(&mut self) {
        for c in &mut self.0 {
            // SAFETY: kill() with a child's own pid and SIGTERM has no memory effects.
            unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
        }
        for c in &mut self.0 {
            let _ = c.wait();
        }
    }
}

fn control_path_is_real_time() {
    let instance = inst("rt-path");
    let scen = scenario("flat").display().to_string();
    // (service, priority, cpu): distinct priorities, so each shows its own configuration.
    let cpus = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let last = cpus - 1;
    let plan = [("servo-bridge", 71, 0), ("contact-monitor", 72, 0), ("coordinator", 73, last)];
    let mut procs = Stop(Vec::new());
    for (service, prio, cpu) in plan {
        let mut cmd = Command::new(service_exe(service));
        cmd.args(["--instance", &instance, "--priority", &prio.to_string(), "--cpu", &cpu.to_string()])
            .arg("--require-rt")
            .stdin(Stdio::null())
            .stdout(Stdio::null());
        if service != "contact-monitor" {
            cmd.args(["--scenario", &scen]);
        }
        if service == "coordinator" {
            cmd.args(["--time-scale", "20"]);
        }
        procs.0.push(cmd.spawn().unwrap());
    }
    // Every process up, with its loop running (the coordinator last, once the others report).
    let start = Instant::now();
    let pids: Vec<i32> = procs.0.iter().map(|c| c.id() as i32).collect();
    loop {
        let supervisors = pids.iter().filter(|p| thread_named(**p, "supervisor").is_some()).count();
        if supervisors == pids.len() {
            break;
        }
        for c in &mut procs.0 {
            if let Some(st) = c.try_wait().unwrap() {
                panic!("a control process exited during start-up: {st}");
            }
        }
        assert!(start.elapsed() < Duration::from_secs(30), "the stack did not start");
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(500));
    for ((service, prio, cpu), pid) in plan.iter().zip(&pids) {
        assert_loop(service, *pid, *prio, Some(*cpu));
        let tid = thread_named(*pid, "supervisor").expect("a supervisor thread");
        let (policy, p, mask) = sched_of(tid);
        assert!(policy.contains("SCHED_OTHER"), "{service} supervisor: {policy}");
        assert_eq!(p, 0, "{service} supervisor: priority");
        if cpus > 1 {
            assert_eq!(mask & (1 << cpu), 0, "{service} supervisor: off the loop's CPU {cpu}");
            assert_ne!(mask, 0);
        }
    }
    drop(procs);
}

/// `wavecrab run` starts the loops as deployed (deploy/etc/wavecrab.toml): the bridge one
/// priority above the coordinator and the monitor one below, the coordinator on the last CPU
/// and the other two on the first. With one priority for all three and no pinning, a loop
/// that woke where another ran waited for it (FIFO threads of one priority do not preempt
/// each other).
fn run_places_loops_as_deployed() {
    let instance = inst("rt-run");
    let run = run_flat(&["--duration-s", "600", "--instance", &instance], &tmp("rt-run.mcap"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let _stop = Stop(vec![run]);
    // The CPUs this test may use (a cpuset may leave some out): the run's are the same.
    let (_, _, allowed) = sched_of(std::process::id() as i32);
    let (first, last) = (allowed.trailing_zeros() as usize, 63 - allowed.leading_zeros() as usize);
    let pinned = first != last;
    let plan = [("servo-bridge", 81, first), ("contact-monitor", 79, first), ("coordinator", 80, last)];
    let start = Instant::now();
    let pids: Vec<i32> = loop {
        let pids: Vec<Option<i32>> = plan.iter().map(|(s, _, _)| pid_of(&instance, &format!("wavecrab-{s}"))).collect();
        if pids.iter().all(|p| p.is_some_and(|p| thread_named(p, "supervisor").is_some())) {
            break pids.into_iter().flatten().collect();
        }
        assert!(start.elapsed() < Duration::from_secs(60), "the stack did not start: {pids:?}");
        std::thread::sleep(Duration::from_millis(50));
    };
    std::thread::sleep(Duration::from_millis(500));
    for ((service, prio, cpu), pid) in plan.iter().zip(&pids) {
        assert_loop(service, *pid, *prio, pinned.then_some(*cpu));
    }
}

/// Runs the test, or lists it as ignored with the reason where it cannot run (not root: no
/// SCHED_FIFO). Under CI (`CI` set) that is a failure: CI runs as root.
fn main() {
    let args = libtest_mimic::Arguments::from_args();
    // SAFETY: geteuid() has no preconditions.
    let root = unsafe { libc::geteuid() } == 0;
    let tests: [(&'static str, fn()); 2] = [
        ("the_control_path_runs_fifo_on_its_cores_and_supervisors_do_not", control_path_is_real_time),
        ("wavecrab_run_gives_the_loops_the_deployed_priorities_and_cores", run_places_loops_as_deployed),
    ];
    let trials = tests
        .into_iter()
        .map(|(name, f)| {
            if root {
                libtest_mimic::Trial::test(name, move || {
                    f();
                    Ok(())
                })
            } else if std::env::var_os("CI").is_some() {
                libtest_mimic::Trial::test(name, || Err("CI must run this test as root (SCHED_FIFO)".into()))
            } else {
                libtest_mimic::Trial::test(format!("{name} -- NOT RUN: SCHED_FIFO needs root"), || Ok(()))
                    .with_ignored_flag(true)
            }
        })
        .collect();
    libtest_mimic::run(&args, trials).exit();
}
