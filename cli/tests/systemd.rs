//! The units under a real systemd: a Debian container (debootstrap, cached in the target
//! folder) booted with systemd-nspawn, the stack installed into it with `install.sh --root`,
//! then: `systemctl start wavecrab.target` with all five services active (Type=notify), the
//! coordinator's FIFO priority and CPU affinity as configured, kill -9 of each service
//! followed by its restart and the stack walking again, and a hung coordinator (SIGSTOP)
//! caught by the watchdog while the servo bridge holds the legs. Needs root, systemd-nspawn
//! and debootstrap (`.ci/run` installs them) and the Debian mirror of the machine's apt
//! sources.

mod common;

use common::{bin_dir, repo};

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const SERVICES: [&str; 5] = ["logger", "servo-bridge", "contact-monitor", "coordinator", "telemetry"];

fn os_release(key: &str) -> Option<String> {
    std::fs::read_to_string("/etc/os-release")
        .ok()?
        .lines()
        .find_map(|l| l.strip_prefix(&format!("{key}=")).map(|v| v.trim_matches('"').to_owned()))
}

/// The first `URIs:` (deb822) or `deb URL` (one-line) source of the machine's apt config.
fn debian_mirror() -> String {
    let mut files = vec![PathBuf::from("/etc/apt/sources.list")];
    if let Ok(d) = std::fs::read_dir("/etc/apt/sources.list.d") {
        files.extend(d.flatten().map(|e| e.path()));
    }
    for f in files {
        let name = f.display().to_string();
        if !(name.ends_with(".list") || name.ends_with(".sources")) {
            continue;
        }
        let Ok(text) = std::fs::read_to_string(&f) else {
            continue;
        };
        for l in text.lines().map(str::trim) {
            let url = l
                .strip_prefix("URIs:")
                .map(str::trim)
                .or_else(|| l.strip_prefix("deb ").and_then(|r| r.split_whitespace().find(|w| w.starts_with("http"))));
            if let Some(u) = url.and_then(|u| u.split_whitespace().next()) {
                if u.starts_with("http") && !u.contains("security") {
                    return u.to_owned();
                }
            }
        }
    }
    "http://deb.debian.org/debian".to_owned()
}

fn found(tool: &str) -> bool {
    Command::new("sh").args(["-c", &format!("command -v {tool}")]).output().is_ok_and(|o| o.status.success())
}

/// Why the test cannot run on this machine (None: it can).
fn cannot_run() -> Option<String> {
    // SAFETY: geteuid() has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        return Some("it boots a container: run it as root".into());
    }
    let missing: Vec<&str> = ["systemd-nspawn", "debootstrap", "nsenter"].into_iter().filter(|t| !found(t)).collect();
    (!missing.is_empty()).then(|| format!("{} not installed (tests/setup installs them)", missing.join(", ")))
}

/// Runs the test, or lists it as ignored with the reason where it cannot run. Under CI
/// (`CI` set) a missing prerequisite is a failure: CI installs them.
fn main() {
    let args = libtest_mimic::Arguments::from_args();
    const NAME: &str = "the_stack_runs_under_systemd_and_recovers_from_kills_and_a_hang";
    let trial = match cannot_run() {
        None => libtest_mimic::Trial::test(NAME, || {
            the_stack_runs_under_systemd_and_recovers_from_kills_and_a_hang();
            Ok(())
        }),
        Some(why) if std::env::var_os("CI").is_some() => {
            libtest_mimic::Trial::test(NAME, move || Err(format!("CI must run this test: {why}").into()))
        }
        Some(why) => libtest_mimic::Trial::test(format!("{NAME} -- NOT RUN: {why}"), || Ok(())).with_ignored_flag(true),
    };
    libtest_mimic::run(&args, vec![trial]).exit();
}

/// A minimal Debian of this machine's release with systemd, built once per target folder.
fn rootfs() -> PathBuf {
    let codename = os_release("VERSION_CODENAME").unwrap_or_else(|| "bookworm".into());
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("nspawn-{codename}"));
    let done = dir.join(".wavecrab-rootfs-complete");
    if done.exists() {
        return dir;
    }
    let _ = std::fs::remove_dir_all(&dir);
    let mirror = debian_mirror();
    let out = Command::new("debootstrap")
        .args(["--variant=minbase", "--include=systemd,systemd-sysv,dbus,procps,util-linux", &codename])
        .arg(&dir)
        .arg(&mirror)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "debootstrap {codename} from {mirror} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    std::fs::write(&done, "").unwrap();
    dir
}

/// A booted container; powered off and cleaned up when dropped.
struct Container {
    nspawn: Child,
    init: i32,
    log: PathBuf,
}

impl Container {
    fn boot(root: &Path) -> Self {
        let log = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("nspawn-console.log");
        let nspawn = Command::new("systemd-nspawn")
            // CAP_IPC_LOCK is not in a container's default capability set (and nspawn's own
            // system call filter refuses mlockall without it); the robot's systemd has it, and
            // the units hand it to their processes.
            .args(["-q", "--boot", "--register=no", "--keep-unit", "--console=pipe", "--capability=CAP_IPC_LOCK", "-D"])
            .arg(root)
            .stdin(Stdio::null())
            .stdout(std::fs::File::create(&log).unwrap())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        let start = Instant::now();
        let init = loop {
            if let Some(p) = child_named(nspawn.id() as i32, "systemd") {
                break p;
            }
            assert!(start.elapsed() < Duration::from_secs(30), "the container's systemd did not start");
            std::thread::sleep(Duration::from_millis(100));
        };
        let c = Self { nspawn, init, log };
        c.wait_for("the container boots", Duration::from_secs(60), |c| {
            let s = c.sh("systemctl is-system-running").0;
            s.contains("running") || s.contains("degraded")
        });
        c
    }

    /// Runs a shell command inside the container: (stdout, success).
    fn sh(&self, cmd: &str) -> (String, bool) {
        let out =
            Command::new("nsenter").args(["-t", &self.init.to_string(), "-a", "/bin/sh", "-c", cmd]).output().unwrap();
        (
            String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr),
            out.status.success(),
        )
    }

    fn prop(&self, unit: &str, p: &str) -> String {
        self.sh(&format!("systemctl show -P {p} {unit}")).0.trim().to_owned()
    }

    fn wait_for(&self, what: &str, timeout: Duration, pred: impl Fn(&Self) -> bool) {
        let start = Instant::now();
        while !pred(self) {
            if start.elapsed() > timeout {
                let status = self.sh("systemctl --no-pager status 'wavecrab*' 2>&1 | tail -60").0;
                let journal =
                    self.sh("journalctl --no-pager -n 300 2>&1 | grep -v -e runuser -e pam_unix | tail -120").0;
                panic!("{what}: not within {timeout:?}\n--- status\n{status}\n--- journal\n{journal}");
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    fn main_pid(&self, service: &str) -> i32 {
        self.prop(&format!("wavecrab-{service}.service"), "MainPID").parse().unwrap_or(0)
    }

    fn all_active(&self) -> bool {
        SERVICES.iter().all(|s| self.sh(&format!("systemctl is-active wavecrab-{s}.service")).0.trim() == "active")
    }

    /// Two frames of `wavecrab top` a second apart: the coordinator's ticks and the gait mode.
    fn top(&self) -> (Option<u64>, Option<u64>, String) {
        // As the stack's user: the shared memory is the `wavecrab` user's.
        let out = self
            .sh("runuser -u wavecrab -- /usr/local/bin/wavecrab top --instance robot --frames 2 --interval-ms 1000")
            .0;
        let ticks: Vec<u64> = out
            .lines()
            .filter(|l| l.starts_with("coordinator"))
            .filter_map(|l| l.split_whitespace().nth(2).and_then(|t| t.parse().ok()))
            .collect();
        let mode = out.lines().rfind(|l| l.starts_with("gait: ")).unwrap_or("").to_owned();
        (ticks.first().copied(), ticks.last().copied(), mode)
    }

    fn walking(&self) -> bool {
        let (a, b, mode) = self.top();
        matches!((a, b), (Some(a), Some(b)) if b > a) && mode.starts_with("gait: walking")
    }
}

impl Drop for Container {
    fn drop(&mut self) {
        let _ = self.sh("systemctl poweroff");
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(20) {
            if let Ok(Some(_)) = self.nspawn.try_wait() {
                break;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        if let Ok(None) = self.nspawn.try_wait() {
            // The container did not power off. Killing nspawn alone would leave it running,
            // its services at their real-time priorities (they would starve whatever runs
            // next): end its init first, and with it every process of its PID namespace.
            // SAFETY: kill(2) with the pid of the container's init, found under this nspawn,
            // which has not exited (so neither has the container it waits for).
            unsafe { libc::kill(self.init, libc::SIGKILL) };
            let _ = self.nspawn.kill();
            let _ = self.nspawn.wait();
        }
        // What nspawn leaves behind on a host whose systemd is not PID 1: empty `payload`
        // and `supervisor` cgroups in each hierarchy it used.
        for d in nspawn_cgroups() {
            remove_empty_dirs(&d);
        }
        let _ = std::fs::remove_dir_all("/run/systemd/nspawn");
        let _ = &self.log;
    }
}

/// The cgroups nspawn creates for a container booted with `--keep-unit` from a process in
/// the root cgroup: `payload` and `supervisor` in the unified hierarchy and in each named or
/// controller hierarchy mounted under /sys/fs/cgroup.
fn nspawn_cgroups() -> Vec<PathBuf> {
    let base = Path::new("/sys/fs/cgroup");
    let mut roots = vec![base.to_owned()];
    if let Ok(d) = std::fs::read_dir(base) {
        roots.extend(d.flatten().map(|e| e.path()).filter(|p| p.is_dir()));
    }
    roots.iter().flat_map(|r| [r.join("payload"), r.join("supervisor")]).filter(|p| p.is_dir()).collect()
}

fn remove_empty_dirs(d: &Path) {
    if let Ok(entries) = std::fs::read_dir(d) {
        for e in entries.flatten() {
            if e.file_type().is_ok_and(|t| t.is_dir()) {
                remove_empty_dirs(&e.path());
            }
        }
    }
    let _ = std::fs::remove_dir(d);
}

/// A descendant of `parent` whose command is `name`.
fn child_named(parent: i32, name: &str) -> Option<i32> {
    let mut frontier = vec![parent];
    for _ in 0..4 {
        let mut next = Vec::new();
        for e in std::fs::read_dir("/proc").ok()?.flatten() {
            let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
                continue;
            };
            let Ok(stat) = std::fs::read_to_string(e.path().join("stat")) else {
                continue;
            };
            let Some(close) = stat.rfind(')') else { continue };
            let comm = &stat[stat.find('(').unwrap_or(0) + 1..close];
            let ppid: i32 = stat[close + 2..].split_whitespace().nth(1).and_then(|p| p.parse().ok()).unwrap_or(0);
            if frontier.contains(&ppid) {
                if comm == name {
                    return Some(pid);
                }
                next.push(pid);
            }
        }
        frontier = next;
    }
    None
}

fn the_stack_runs_under_systemd_and_recovers_from_kills_and_a_hang() {
    let root = rootfs();
    // A fresh install into the container (an earlier run's config and recordings removed).
    let _ = std::fs::remove_dir_all(root.join("etc/wavecrab"));
    let _ = std::fs::remove_dir_all(root.join("var/lib/wavecrab"));
    let out = Command::new("sh")
        .arg(repo().join("deploy/install.sh"))
        .arg("--root")
        .arg(&root)
        .arg("--bin")
        .arg(bin_dir())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // The shipped config, faster than the wall clock so that a test walks far enough.
    let conf = root.join("etc/wavecrab/wavecrab.toml");
    let text = std::fs::read_to_string(&conf).unwrap().replace("tick-hz = 500\n", "tick-hz = 500\ntime-scale = 10\n");
    std::fs::write(&conf, text).unwrap();

    let c = Container::boot(&root);
    // The system user (declared in sysusers.d) and the runtime folder (tmpfiles.d), as a
    // first boot of an image creates them.
    let (out, ok) =
        c.sh("systemd-sysusers && systemd-tmpfiles --create /usr/lib/tmpfiles.d/wavecrab.conf && id wavecrab");
    assert!(ok, "{out}");
    let (_, ok) = c.sh("systemctl start wavecrab.target");
    assert!(ok, "systemctl start wavecrab.target");
    c.wait_for("all five services active", Duration::from_secs(60), Container::all_active);
    for s in SERVICES {
        assert_eq!(c.prop(&format!("wavecrab-{s}.service"), "Type"), "notify");
    }
    c.wait_for("the stack walks", Duration::from_secs(60), |c| {
        let w = c.walking();
        if !w {
            eprintln!("{}", c.sh("runuser -u wavecrab -- /usr/local/bin/wavecrab top --instance robot --frames 1").0);
        }
        w
    });

    // Real time as configured: SCHED_FIFO 80 on CPU 1 for the coordinator's loop.
    let pid = c.main_pid("coordinator");
    let (chrt, _) = c.sh(&format!("chrt -p {pid}"));
    assert!(chrt.contains("SCHED_FIFO") && chrt.contains(": 80"), "{chrt}");
    let (mask, _) = c.sh(&format!("taskset -p {pid}"));
    assert!(mask.trim().ends_with(": 2"), "pinned to CPU 1: {mask}");
    // Memory locked in the three control processes, as their units' capabilities allow.
    for s in ["coordinator", "servo-bridge", "contact-monitor"] {
        let (j, _) = c.sh(&format!("journalctl --no-pager -b -u wavecrab-{s}.service | grep 'real time:'"));
        assert!(j.contains("mlockall granted"), "{s}: {j}");
    }

    // kill -9 of each service: systemd restarts it and the stack walks again.
    for s in SERVICES {
        let unit = format!("wavecrab-{s}.service");
        let (pid, restarts) = (c.main_pid(s), c.prop(&unit, "NRestarts"));
        let (_, ok) = c.sh(&format!("kill -9 {pid}"));
        assert!(ok);
        c.wait_for(&format!("{unit} restarted after kill -9"), Duration::from_secs(30), |c| {
            let p = c.main_pid(s);
            p != 0 && p != pid && c.prop(&unit, "NRestarts") != restarts && c.all_active()
        });
        c.wait_for(&format!("walking again after {unit} was killed"), Duration::from_secs(90), Container::walking);
    }

    // A hung coordinator: the bridge holds the legs at once, the watchdog (2 s) ends the
    // coordinator, systemd restarts it, and the stack walks again.
    let restarts = c.prop("wavecrab-coordinator.service", "NRestarts");
    let (_, ok) = c.sh("systemctl kill -s SIGSTOP wavecrab-coordinator.service");
    assert!(ok);
    c.wait_for("the servo bridge holds while the coordinator hangs", Duration::from_secs(10), |c| {
        c.prop("wavecrab-servo-bridge.service", "StatusText") == "no setpoints"
    });
    c.wait_for("the watchdog restarts the hung coordinator", Duration::from_secs(30), |c| {
        c.prop("wavecrab-coordinator.service", "NRestarts") != restarts && c.all_active()
    });
    let (journal, _) = c.sh("journalctl --no-pager -u wavecrab-coordinator.service");
    assert!(journal.to_lowercase().contains("watchdog"), "{journal}");
    c.wait_for("walking again after the watchdog", Duration::from_secs(90), Container::walking);
    // With every peer back, the coordinator's ticks allocate nothing (reconnections are
    // housekeeping, counted apart): its count stands still over three seconds of walking.
    // `top` reads through the logger's relay, so its own joining costs the coordinator
    // nothing either: every frame shows the same count, the first included.
    let (top, _) =
        c.sh("runuser -u wavecrab -- /usr/local/bin/wavecrab top --instance robot --frames 6 --interval-ms 500");
    let counts: Vec<u64> = top
        .lines()
        .filter(|l| l.starts_with("coordinator"))
        .filter_map(|l| l.split_whitespace().nth(9).and_then(|a| a.parse().ok()))
        .collect();
    assert!(counts.len() >= 5, "{top}");
    assert!(counts.iter().all(|n| *n == counts[0]), "no allocation in the coordinator's ticks: {counts:?}");
    // What the recoveries took, for the record: the restarts per unit, and the coordinator
    // runs the bridge refused after a hold (each ended with an error and was restarted).
    let restarts: Vec<String> =
        SERVICES.iter().map(|s| format!("{s} {}", c.prop(&format!("wavecrab-{s}.service"), "NRestarts"))).collect();
    let (journal, _) = c.sh("journalctl --no-pager -u wavecrab-coordinator.service");
    eprintln!(
        "restarts: {}; coordinator runs refused by the bridge: {}",
        restarts.join(", "),
        journal.matches("refuses this run's setpoints").count()
    );
    // No unit restarted but for the kills and the hang (a watchdog that ends a slow logger
    // loses the recording's tail): the journal of one that did says why.
    for s in SERVICES {
        let unit = format!("wavecrab-{s}.service");
        let n: u32 = c.prop(&unit, "NRestarts").parse().unwrap_or(0);
        let expected = 1 + (s == "coordinator") as u32;
        if n != expected {
            let (j, _) =
                c.sh(&format!("journalctl --no-pager -b -u {unit} | grep -v -e runuser -e pam_unix | tail -40"));
            panic!("{unit} restarted {n} times, not {expected}:\n{j}");
        }
    }
    drop(c);
    assert!(nspawn_cgroups().is_empty(), "the container's cgroups are cleaned up: {:?}", nspawn_cgroups());
    assert!(!Path::new("/run/systemd/nspawn").exists());
}
