//! The service manager's side of a control loop: readiness and the watchdog (systemd's
//! `sd_notify`), from a thread of its own. The loop only bumps an atomic heartbeat, which
//! costs nothing; this thread tells systemd the service is alive only while the heartbeat
//! moves, so a hung loop (deadlock, SIGSTOP, a stuck driver) lets `WatchdogSec=` fire even
//! though the process still exists. It also reports the loop's hold or fault reason to the
//! log when it changes: the loop itself never formats or logs. Outside systemd
//! (`NOTIFY_SOCKET` unset) notifications are no-ops.

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// What the loop shares with its supervisor: lock-free counters only.
#[derive(Debug, Default)]
pub struct Heartbeat {
    beats: AtomicU64,
    ready: AtomicBool,
    reason: AtomicU8,
}

impl Heartbeat {
    /// A new heartbeat.
    pub fn new() -> Arc<Self> {
        Arc::new(Self::default())
    }

    /// Called by the loop on every iteration (one relaxed atomic add).
    #[inline]
    pub fn beat(&self) {
        self.beats.fetch_add(1, Ordering::Relaxed);
    }

    /// The service is ready: ports open, real-time set-up done.
    pub fn ready(&self) {
        self.ready.store(true, Ordering::Release);
    }

    /// Sets the loop's current hold or fault reason (a code the caller's `describe` names).
    #[inline]
    pub fn set_reason(&self, code: u8) {
        self.reason.store(code, Ordering::Relaxed);
    }

    /// Iterations so far.
    pub fn beats(&self) -> u64 {
        self.beats.load(Ordering::Relaxed)
    }
}

/// Starts the supervisor thread of a service: it sends `READY=1` once the loop is ready,
/// `WATCHDOG=1` at half the watchdog period while the heartbeat moves, logs reason changes
/// (named by `describe`), and ends when `stop` is set, sending `STOPPING=1`.
pub fn spawn(
    heartbeat: Arc<Heartbeat>,
    stop: Arc<AtomicBool>,
    describe: fn(u8) -> &'static str,
    is_fault: fn(u8) -> bool,
) -> std::io::Result<JoinHandle<()>> {
    let watchdog = sd_notify::watchdog_enabled();
    crate::spawn_housekeeping("supervisor", move || {
        let every = watchdog.map(|w| w / 2).unwrap_or(Duration::from_millis(100)).min(Duration::from_millis(100));
        let mut told_ready = false;
        let mut last_beats = 0u64;
        let mut since_ping = Duration::ZERO;
        let ping_every = watchdog.map(|w| w / 2);
        let mut reason = 0u8;
        while !stop.load(Ordering::Relaxed) {
            std::thread::sleep(every);
            if !told_ready && heartbeat.ready.load(Ordering::Acquire) {
                told_ready = true;
                if let Err(e) = sd_notify::notify(&[sd_notify::NotifyState::Ready]) {
                    tracing::warn!("sd_notify READY: {e}");
                }
            }
            let r = heartbeat.reason.load(Ordering::Relaxed);
            if r != reason {
                if r == 0 {
                    tracing::info!("{} cleared", describe(reason));
                } else if is_fault(r) {
                    tracing::warn!("{}", describe(r));
                } else {
                    tracing::info!("{}", describe(r));
                }
                let status = if r == 0 { "running" } else { describe(r) };
                let _ = sd_notify::notify(&[sd_notify::NotifyState::Status(status)]);
                reason = r;
            }
            since_ping += every;
            if let Some(p) = ping_every {
                if since_ping >= p {
                    since_ping = Duration::ZERO;
                    let beats = heartbeat.beats();
                    // Only a loop that moved since the last ping counts as alive.
                    if told_ready && beats != last_beats {
                        let _ = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]);
                    }
                    last_beats = beats;
                }
            }
        }
        let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
    })
}
