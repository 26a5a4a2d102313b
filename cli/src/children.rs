//! The stack's processes as the front door's children: found beside the `wavecrab` binary,
//! watched while they run, and stopped in the reverse of their start order.

use std::path::PathBuf;
use std::process::Child;
use std::time::{Duration, Instant};

use anyhow::Context;

/// Processes started by the front door, stopped (SIGTERM, then SIGKILL after 5 s) in the
/// reverse of their start order when dropped.
pub(crate) struct Children {
    pub(crate) list: Vec<(&'static str, Child)>,
}

impl Children {
    pub(crate) fn stop_all(&mut self) {
        self.stop(|_| true);
    }

    /// Stops every process but the logger, whose relay then still brings the health each
    /// sent on its way out.
    pub(crate) fn stop_all_but_logger(&mut self) {
        self.stop(|name| name != "logger");
    }

    /// Whether the process `name` was started and has exited.
    pub(crate) fn exited(&mut self, name: &str) -> bool {
        self.list.iter_mut().any(|(n, c)| *n == name && matches!(c.try_wait(), Ok(Some(_))))
    }

    /// Whether the process `name` was started and has ended other than by exiting with
    /// success: it crashed, was killed or gave up.
    pub(crate) fn failed(&mut self, name: &str) -> bool {
        self.list.iter_mut().any(|(n, c)| *n == name && matches!(c.try_wait(), Ok(Some(st)) if !st.success()))
    }

    fn stop(&mut self, which: impl Fn(&str) -> bool) {
        // The last started first: in a stack the coordinator (nothing new is commanded), the
        // logger last (it records all).
        for (_, c) in self.list.iter_mut().rev().filter(|(name, _)| which(name)) {
            if let Ok(Some(_)) = c.try_wait() {
                continue;
            }
            // SAFETY: kill() with a pid we spawned and a valid signal number.
            unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
            let deadline = Instant::now() + Duration::from_secs(5);
            while Instant::now() < deadline {
                if let Ok(Some(_)) = c.try_wait() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            if let Ok(None) = c.try_wait() {
                let _ = c.kill();
                let _ = c.wait();
            }
        }
    }

    /// The first process of the stack that exited. The telemetry service is not the
    /// stack's: when it ends it is reported once and left out ([`Children::observer_ended`]).
    pub(crate) fn dead(&mut self) -> Option<(&'static str, std::process::ExitStatus)> {
        for (name, c) in &mut self.list {
            if *name == "telemetry" {
                continue;
            }
            if let Ok(Some(st)) = c.try_wait() {
                return Some((name, st));
            }
        }
        None
    }

    /// The telemetry service's exit status, once, if it ended (the walk goes on without it).
    pub(crate) fn observer_ended(&mut self) -> Option<std::process::ExitStatus> {
        let i = self.list.iter_mut().position(|(n, c)| *n == "telemetry" && matches!(c.try_wait(), Ok(Some(_))))?;
        let (_, mut c) = self.list.remove(i);
        c.try_wait().ok().flatten()
    }
}

impl Drop for Children {
    fn drop(&mut self) {
        self.stop_all();
    }
}

/// The path of the service binary `name`, beside the `wavecrab` binary.
pub(crate) fn binary(name: &str) -> anyhow::Result<PathBuf> {
    let me = std::env::current_exe().context("locating the wavecrab binary")?;
    let dir = me.parent().context("the wavecrab binary has no folder")?;
    // Integration tests run from target/*/deps: the binaries are one level up.
    for d in [dir, dir.parent().unwrap_or(dir)] {
        let p = d.join(name);
        if p.exists() {
            return Ok(p);
        }
    }
    anyhow::bail!(
        "{name} not found beside {}: build the workspace first (cargo build --release --workspace)",
        me.display()
    )
}
