//! # wavecrab-rt
//!
//! The operating-system side of a real-time loop: SCHED_FIFO, CPU pinning, locked memory,
//! a prefaulted stack, a fixed-rate loop paced by `clock_nanosleep(CLOCK_MONOTONIC,
//! TIMER_ABSTIME)`, wake-up lateness and overrun accounting, and a preflight that says which
//! of these the kernel granted. All `unsafe` of the stack lives here.

#![warn(missing_docs)]

pub mod alloc_count;
mod fingerprint;
pub mod supervisor;
pub use fingerprint::{fingerprint, Fingerprint};

use std::fmt;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use hdrhistogram::Histogram;

/// What a process asks of the kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RtRequest {
    /// SCHED_FIFO priority (1-99); `None`: leave the scheduler alone.
    pub fifo_priority: Option<i32>,
    /// CPU to pin the calling thread to.
    pub cpu: Option<usize>,
    /// Lock all current and future memory.
    pub lock_memory: bool,
    /// Bytes of stack to touch so the loop never faults on it.
    pub prefault_stack_bytes: usize,
}

impl Default for RtRequest {
    fn default() -> Self {
        Self { fifo_priority: Some(80), cpu: None, lock_memory: true, prefault_stack_bytes: 256 * 1024 }
    }
}

/// What the kernel granted; `None` where nothing was asked.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct RtReport {
    /// SCHED_FIFO: Ok(priority) or the error.
    pub fifo: Option<Result<i32, String>>,
    /// Pinning: Ok(cpu) or the error.
    pub affinity: Option<Result<usize, String>>,
    /// mlockall: Ok or the error.
    pub mlock: Option<Result<(), String>>,
    /// Bytes of stack prefaulted.
    pub prefaulted_bytes: usize,
}

impl RtReport {
    /// Whether everything asked for was granted.
    pub fn all_granted(&self) -> bool {
        self.refused().is_empty()
    }

    /// One line per refusal.
    pub fn refused(&self) -> Vec<String> {
        let mut v = Vec::new();
        if let Some(Err(e)) = &self.fifo {
            v.push(format!("SCHED_FIFO refused: {e}"));
        }
        if let Some(Err(e)) = &self.affinity {
            v.push(format!("CPU pinning refused: {e}"));
        }
        if let Some(Err(e)) = &self.mlock {
            v.push(format!("mlockall refused: {e}"));
        }
        v
    }
}

impl fmt::Display for RtReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let show = |o: &Option<Result<String, String>>| match o {
            None => "not asked".to_owned(),
            Some(Ok(s)) => format!("granted ({s})"),
            Some(Err(e)) => format!("REFUSED ({e})"),
        };
        let fifo = self.fifo.as_ref().map(|r| r.as_ref().map(|p| format!("priority {p}")).map_err(Clone::clone));
        let aff = self.affinity.as_ref().map(|r| r.as_ref().map(|c| format!("cpu {c}")).map_err(Clone::clone));
        let ml = self.mlock.as_ref().map(|r| r.as_ref().map(|_| "all memory".to_owned()).map_err(Clone::clone));
        write!(
            f,
            "SCHED_FIFO {}, pinning {}, mlockall {}, stack prefault {} KiB",
            show(&fifo),
            show(&aff),
            show(&ml),
            self.prefaulted_bytes / 1024
        )
    }
}

/// The CPUs the calling thread may run on (its affinity mask), ascending.
pub fn allowed_cpus() -> Vec<usize> {
    let mut ids: Vec<usize> = core_affinity::get_core_ids().unwrap_or_default().iter().map(|c| c.id).collect();
    ids.sort_unstable();
    ids
}

/// Applies `req` to the calling thread and process and reports what was granted.
pub fn preflight(req: &RtRequest) -> RtReport {
    let mut r = RtReport::default();
    if let Some(prio) = req.fifo_priority {
        r.fifo = Some(set_fifo(prio).map(|_| prio));
    }
    if let Some(cpu) = req.cpu {
        let ids = core_affinity::get_core_ids().unwrap_or_default();
        r.affinity = Some(match ids.iter().find(|c| c.id == cpu) {
            Some(id) if core_affinity::set_for_current(*id) => Ok(cpu),
            Some(_) => Err(format!("sched_setaffinity to cpu {cpu} failed")),
            None => Err(format!("no cpu {cpu} (this machine has {})", ids.len())),
        });
    }
    if req.lock_memory {
        // SAFETY: mlockall takes flags only and has no memory-safety preconditions.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        r.mlock = Some(if rc == 0 { Ok(()) } else { Err(std::io::Error::last_os_error().to_string()) });
    }
    if req.prefault_stack_bytes > 0 {
        prefault_stack(req.prefault_stack_bytes);
        r.prefaulted_bytes = req.prefault_stack_bytes;
    }
    r
}

fn set_fifo(priority: i32) -> Result<(), String> {
    let param = libc::sched_param { sched_priority: priority };
    // SAFETY: `param` is a valid, initialised sched_param that outlives the call;
    // pthread_self() is always a valid thread handle for the calling thread.
    let rc = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::from_raw_os_error(rc).to_string())
    }
}

/// Stack size of a service's housekeeping threads (supervisor, operator commands), bytes.
/// A service that locks its memory (`mlockall(MCL_FUTURE)`) makes every page of a new
/// thread's stack resident, and Rust's default stack is 2 MiB: two threads at that size
/// would be a quarter of the coordinator's 16 MiB target. The command thread of a debug
/// build overflows 512 KiB while it opens its ports and starts within 640 KiB; 1 MiB leaves
/// room beside that for serving operator commands (the stack tests send a debug build stop,
/// speed and crab-angle).
pub const HOUSEKEEPING_STACK_BYTES: usize = 1024 * 1024;

/// Starts a housekeeping thread named `name`: a [`HOUSEKEEPING_STACK_BYTES`] stack, made a
/// normal thread beside the loop ([`housekeeping_thread`]) before `body` runs. A failure to
/// leave the loop's policy or CPU is logged, not fatal: the thread still does its work.
pub fn spawn_housekeeping<T: Send + 'static>(
    name: &str,
    body: impl FnOnce() -> T + Send + 'static,
) -> std::io::Result<std::thread::JoinHandle<T>> {
    let label = name.to_owned();
    std::thread::Builder::new().name(label.clone()).stack_size(HOUSEKEEPING_STACK_BYTES).spawn(move || {
        if let Err(e) = housekeeping_thread() {
            tracing::warn!("{label} thread: {e}");
        }
        body()
    })
}

/// Makes the calling thread a normal one beside a real-time loop: SCHED_OTHER, and off the
/// loop's CPU when it inherited a pinning to a single CPU and the machine has others. For a
/// process's supervisor and command threads, which must never delay the loop (threads
/// inherit the policy and the CPU of the thread that spawns them).
pub fn housekeeping_thread() -> Result<(), String> {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: `param` is a valid, initialised sched_param that outlives the call;
    // pthread_self() is always a valid thread handle for the calling thread.
    let rc = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_OTHER, &param) };
    if rc != 0 {
        return Err(format!("SCHED_OTHER: {}", std::io::Error::from_raw_os_error(rc)));
    }
    // SAFETY: an all-zero cpu_set_t is a valid empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    let size = std::mem::size_of::<libc::cpu_set_t>();
    // SAFETY: `set` is a valid, writable cpu_set_t of `size` bytes; 0 names this thread.
    if unsafe { libc::sched_getaffinity(0, size, &mut set) } != 0 {
        return Err(format!("sched_getaffinity: {}", std::io::Error::last_os_error()));
    }
    // SAFETY: CPU_COUNT reads the set only.
    let pinned = unsafe { libc::CPU_COUNT(&set) } == 1;
    // The machine's CPUs, not this thread's (an affinity mask of one CPU says nothing of
    // the others): the kernel keeps only the online ones allowed to the process.
    // SAFETY: sysconf has no preconditions.
    let configured =
        unsafe { libc::sysconf(libc::_SC_NPROCESSORS_CONF) }.clamp(1, libc::CPU_SETSIZE as libc::c_long) as usize;
    if pinned && configured > 1 {
        // SAFETY: an all-zero cpu_set_t is a valid empty set.
        let mut others: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        for cpu in 0..configured {
            // SAFETY: CPU_ISSET and CPU_SET read and write a valid set at an index below
            // CPU_SETSIZE.
            unsafe {
                if !libc::CPU_ISSET(cpu, &set) {
                    libc::CPU_SET(cpu, &mut others);
                }
            }
        }
        // SAFETY: `others` is a valid cpu_set_t of `size` bytes; 0 names this thread.
        if unsafe { libc::sched_setaffinity(0, size, &others) } != 0 {
            return Err(format!("sched_setaffinity: {}", std::io::Error::last_os_error()));
        }
    }
    Ok(())
}

#[inline(never)]
fn prefault_stack(bytes: usize) {
    const CHUNK: usize = 16 * 1024;
    fn touch(left: usize) {
        let mut buf = [0u8; CHUNK];
        std::hint::black_box(&mut buf);
        if left > CHUNK {
            touch(left - CHUNK);
        }
    }
    touch(bytes);
}

/// Monotonic time, ns.
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid timespec to write to; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleeps until monotonic time `deadline_ns` (absolute), resuming after signals.
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is a valid timespec; the remaining-time pointer may be null with
        // TIMER_ABSTIME.
        let rc =
            unsafe { libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, std::ptr::null_mut()) };
        if rc != libc::EINTR {
            return;
        }
    }
}

/// Wake-up lateness and overrun accounting. Recording allocates nothing.
#[derive(Debug, Clone)]
pub struct Lateness {
    hist: Histogram<u64>,
    /// Wake-ups later than one period.
    pub deadline_misses: u64,
    /// Periods skipped after overruns.
    pub skipped_periods: u64,
}

/// Lateness percentiles, ns.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Percentiles {
    /// Samples.
    pub count: u64,
    /// Median.
    pub p50_ns: u64,
    /// 99th.
    pub p99_ns: u64,
    /// 99.9th.
    pub p999_ns: u64,
    /// Largest.
    pub max_ns: u64,
}

impl Default for Lateness {
    fn default() -> Self {
        Self::new()
    }
}

impl Lateness {
    /// Up to 10 s of lateness at 3 significant digits, all buckets allocated now.
    pub fn new() -> Self {
        Self {
            hist: Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("valid histogram bounds"),
            deadline_misses: 0,
            skipped_periods: 0,
        }
    }

    /// Records one wake-up `late_ns` after its deadline.
    pub fn record(&mut self, late_ns: u64) {
        self.hist.saturating_record(late_ns.max(1));
    }

    /// Percentiles so far.
    pub fn percentiles(&self) -> Percentiles {
        if self.hist.is_empty() {
            return Percentiles::default();
        }
        Percentiles {
            count: self.hist.len(),
            p50_ns: self.hist.value_at_quantile(0.5),
            p99_ns: self.hist.value_at_quantile(0.99),
            p999_ns: self.hist.value_at_quantile(0.999),
            max_ns: self.hist.max(),
        }
    }
}

/// Sleeps until `spin_ns` before monotonic time `deadline_ns` (absolute), then spins on the
/// clock until the deadline (0: sleeps to the deadline). Returns the time spent spinning, ns.
pub fn sleep_then_spin_until_ns(deadline_ns: u64, spin_ns: u64) -> u64 {
    if spin_ns == 0 {
        sleep_until_ns(deadline_ns);
        return 0;
    }
    sleep_until_ns(deadline_ns.saturating_sub(spin_ns));
    let from = now_ns();
    let mut now = from;
    while now < deadline_ns {
        std::hint::spin_loop();
        now = now_ns();
    }
    now - from
}

/// The first instant at or after `after_ns` that lies `phase_ns` (modulo the period) into a
/// period of `period_ns` counted from CLOCK_MONOTONIC's zero.
pub fn next_at_phase_ns(after_ns: u64, period_ns: u64, phase_ns: u64) -> u64 {
    let period = period_ns.max(1);
    let phase = phase_ns % period;
    let base = after_ns - after_ns % period + phase;
    if base >= after_ns {
        base
    } else {
        base + period
    }
}

/// A fixed-rate loop: each [`FixedRate::wait`] sleeps to the next absolute deadline and
/// accounts how late the wake-up was. After an overrun it skips to the next deadline in the
/// future instead of bursting to catch up.
///
/// With a spin margin ([`FixedRate::with_spin`]) it sleeps only to that margin before the
/// deadline and then spins on the clock: the wake-up's own lateness (the timer's slack and
/// the scheduler's) is absorbed by the margin, at the cost of the CPU spinning meanwhile
/// ([`FixedRate::spun_ns`]).
#[derive(Debug, Clone)]
pub struct FixedRate {
    period_ns: u64,
    next_ns: u64,
    spin_ns: u64,
    spun_ns: u64,
    last_deadline_ns: u64,
    /// Lateness so far.
    pub lateness: Lateness,
}

impl FixedRate {
    /// A loop at `hz`, first deadline one period from now.
    pub fn new(hz: f64) -> Self {
        Self::with_spin(hz, 0)
    }

    /// A loop at `hz` that sleeps to `spin_ns` before each deadline and spins from there
    /// (0: sleep to the deadline). The margin is capped at half the period.
    pub fn with_spin(hz: f64, spin_ns: u64) -> Self {
        let period_ns = (1e9 / hz).round() as u64;
        Self {
            period_ns,
            next_ns: now_ns() + period_ns,
            spin_ns: spin_ns.min(period_ns / 2),
            spun_ns: 0,
            last_deadline_ns: 0,
            lateness: Lateness::new(),
        }
    }

    /// The same loop with its first deadline at monotonic time `first_deadline_ns` (absolute),
    /// so that it runs in a chosen phase to another loop of the same period.
    pub fn starting_at(mut self, first_deadline_ns: u64) -> Self {
        self.next_ns = first_deadline_ns;
        self
    }

    /// The same loop with its deadlines `phase_ns` into each period of CLOCK_MONOTONIC (the
    /// first one at least a period from now): its phase to the machine's other fixed-rate
    /// clocks (the kernel's tick, a bus cycle) is then chosen, not set by when it started.
    /// A phase of a period or more is taken modulo the period.
    pub fn at_phase(self, phase_ns: u64) -> Self {
        let first = next_at_phase_ns(now_ns() + self.period_ns, self.period_ns, phase_ns);
        self.starting_at(first)
    }

    /// Period, ns.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// The spin margin, ns (0: none).
    pub fn spin_ns(&self) -> u64 {
        self.spin_ns
    }

    /// Time spent spinning so far, ns: the CPU the margin costs.
    pub fn spun_ns(&self) -> u64 {
        self.spun_ns
    }

    /// The deadline the last [`FixedRate::wait`] woke for, CLOCK_MONOTONIC ns (0 before the
    /// first).
    pub fn last_deadline_ns(&self) -> u64 {
        self.last_deadline_ns
    }

    /// Sleeps until the next deadline (with a spin margin: sleeps to the margin, then spins);
    /// returns the lateness of this wake-up, ns.
    pub fn wait(&mut self) -> u64 {
        self.spun_ns += sleep_then_spin_until_ns(self.next_ns, self.spin_ns);
        self.last_deadline_ns = self.next_ns;
        let now = now_ns();
        let late = now.saturating_sub(self.next_ns);
        self.lateness.record(late);
        if late > self.period_ns {
            self.lateness.deadline_misses += 1;
            let skip = late / self.period_ns;
            self.lateness.skipped_periods += skip;
            self.next_ns += skip * self.period_ns;
        }
        self.next_ns += self.period_ns;
        late
    }
}

/// Diagnostics of a service to standard error through `tracing`, each line starting with
/// the process name, in colour only on a terminal, filtered by the
/// `WAVECRAB_LOG` environment variable (default `info`). Never call `tracing` macros inside a
/// control tick: they format and may allocate.
pub fn init_diagnostics(process: &'static str) {
    use std::io::IsTerminal;
    let filter = tracing_subscriber::EnvFilter::try_from_env("WAVECRAB_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let ansi = std::io::stderr().is_terminal();
    let format = tracing_subscriber::fmt::format().with_target(false).with_ansi(ansi);
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(ansi)
        .event_format(Named { process, inner: format })
        .try_init();
}

/// Every log line names the process that wrote it (several share one terminal or journal).
struct Named<F> {
    process: &'static str,
    inner: F,
}

impl<S, N, F> tracing_subscriber::fmt::FormatEvent<S, N> for Named<F>
where
    S: tracing::Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>,
    N: for<'a> tracing_subscriber::fmt::FormatFields<'a> + 'static,
    F: tracing_subscriber::fmt::FormatEvent<S, N>,
{
    fn format_event(
        &self,
        ctx: &tracing_subscriber::fmt::FmtContext<'_, S, N>,
        mut writer: tracing_subscriber::fmt::format::Writer<'_>,
        event: &tracing::Event<'_>,
    ) -> std::fmt::Result {
        write!(writer, "{}: ", self.process)?;
        self.inner.format_event(ctx, writer, event)
    }
}

/// A flag set by SIGTERM or SIGINT (checking it allocates nothing).
pub fn termination_flag() -> std::io::Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGTERM, Arc::clone(&flag))?;
    signal_hook::flag::register(signal_hook::consts::SIGINT, Arc::clone(&flag))?;
    Ok(flag)
}

/// Whether the flag from [`termination_flag`] is set.
pub fn terminated(flag: &AtomicBool) -> bool {
    flag.load(Ordering::Relaxed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn preflight_reports_each_request() {
        let r = preflight(&RtRequest {
            fifo_priority: None,
            cpu: Some(9999),
            lock_memory: false,
            prefault_stack_bytes: 64 * 1024,
        });
        assert!(r.fifo.is_none() && r.mlock.is_none());
        assert!(matches!(r.affinity, Some(Err(ref e)) if e.contains("no cpu 9999")));
        assert_eq!(r.refused().len(), 1);
        assert!(!r.all_granted());
        assert!(r.to_string().contains("pinning REFUSED"));
    }

    #[test]
    fn the_loop_keeps_its_rate_and_counts_lateness() {
        // Timed from before the loop is made: its first deadline is one period after that.
        let start = now_ns();
        let mut l = FixedRate::new(1000.0);
        for _ in 0..50 {
            l.wait();
        }
        let elapsed = now_ns() - start;
        // 50 periods of 1 ms: never shorter (absolute deadlines), skips only on overruns.
        assert!(elapsed >= 49_000_000, "{elapsed}");
        let p = l.lateness.percentiles();
        assert_eq!(p.count, 50);
        assert!(p.p50_ns <= p.p99_ns && p.p99_ns <= p.max_ns);
    }

    #[test]
    fn a_loop_started_at_a_deadline_keeps_its_phase_and_names_each_deadline_it_woke_for() {
        let period = 1_000_000;
        // Half a period out of phase with a chain of deadlines that began earlier.
        let first = now_ns() + 5 * period + period / 2;
        let mut l = FixedRate::new(1000.0).starting_at(first);
        assert_eq!(l.last_deadline_ns(), 0);
        for _ in 0..20 {
            let late = l.wait();
            let d = l.last_deadline_ns();
            assert!(d >= first && (d - first).is_multiple_of(period), "deadline {d} off the chain from {first}");
            // It woke at or after the deadline it names, by what it returned.
            assert!(now_ns() >= d + late);
        }
        assert!(l.last_deadline_ns() >= first + 19 * period);
    }

    #[test]
    fn a_loop_at_a_phase_wakes_for_deadlines_that_far_into_each_period() {
        // The next instant at a phase: never before the given time, less than a period after.
        for (after, phase, want) in [
            (10_000, 300, 10_300),
            (10_300, 300, 10_300),
            (10_301, 300, 11_300),
            (10_999, 0, 11_000),
            (10_000, 1_250, 10_250),
        ] {
            assert_eq!(next_at_phase_ns(after, 1_000, phase), want, "after {after}, phase {phase}");
        }
        let period = 1_000_000;
        let start = now_ns();
        let mut l = FixedRate::new(1000.0).at_phase(250_000);
        for _ in 0..10 {
            l.wait();
            assert_eq!(l.last_deadline_ns() % period, 250_000);
        }
        // The first deadline was at least a period after the loop was made.
        assert!(l.last_deadline_ns() >= start + 10 * period);
    }

    #[test]
    fn a_spin_margin_never_wakes_before_the_deadline_and_counts_what_it_spins() {
        let start = now_ns();
        let mut l = FixedRate::with_spin(1000.0, 200_000);
        assert_eq!(l.spin_ns(), 200_000);
        for k in 1..=50u64 {
            l.wait();
            // Absolute deadlines: the k-th wake-up is at least k periods after the start
            // (an overrun skips ahead, which only makes it later).
            assert!(now_ns() - start >= k * 1_000_000, "wake-up {k} early");
        }
        // What it spun is part of the time that passed (how much depends on how late each
        // sleep woke: a loaded machine may leave nothing to spin).
        assert!(l.spun_ns() <= now_ns() - start, "{}", l.spun_ns());
        assert_eq!(l.lateness.percentiles().count, 50);
        // The margin is capped at half the period.
        assert_eq!(FixedRate::with_spin(1000.0, 900_000).spin_ns(), 500_000);
        assert_eq!(FixedRate::new(1000.0).spun_ns(), 0);
    }
}
