//! # wavecrab-service
//!
//! The start every wavecrab service shares, so that the four behave alike: arguments from
//! the command line and the `--config` file, diagnostics named after the process, the
//! instance name checked, the termination flag (SIGTERM, SIGINT) and the IPC node. A usage
//! error prints one line and exits 2 with nothing started; any other error is logged and
//! exits 1.

use std::fmt::Display;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use clap::{CommandFactory, FromArgMatches};
use wavecrab_messages::ipc::Stack;
use wavecrab_rt::supervisor::Heartbeat;

/// Runs service `name`: parses its arguments, sets up its diagnostics and calls `run`.
pub fn main<A: CommandFactory + FromArgMatches>(
    name: &'static str,
    run: impl FnOnce(A) -> anyhow::Result<ExitCode>,
) -> ExitCode {
    let args: A = match wavecrab_config::parse(name) {
        wavecrab_config::Parsed::Run(a) => a,
        wavecrab_config::Parsed::Exit(code) => return ExitCode::from(code as u8),
    };
    wavecrab_rt::init_diagnostics(name);
    match run(args) {
        Ok(code) => code,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}

/// A usage error: the message on stderr, exit status 2. A message about an option
/// (`--tick-hz must be ...`) whose value came from the configuration file starts with where
/// it stands there: `FILE:LINE: table.key: --tick-hz must be ...`.
pub fn usage(msg: impl Display) -> anyhow::Result<ExitCode> {
    let msg = msg.to_string();
    let flag = msg.split(|c: char| !(c.is_ascii_alphanumeric() || c == '-')).next().filter(|f| f.starts_with("--"));
    match flag.and_then(wavecrab_config::origin) {
        Some(at) => eprintln!("{at}: {msg}"),
        None => eprintln!("{msg}"),
    }
    Ok(ExitCode::from(2))
}

/// Call once every check a start runs has passed, before the process opens anything (a
/// port, a bus, an IPC node, a file): under `--check-config` it says the configuration is
/// valid and the process exits 0 here (`Some`).
pub fn validated(name: &str) -> Option<ExitCode> {
    wavecrab_config::check_only().then(|| {
        println!("{name}: configuration ok");
        ExitCode::SUCCESS
    })
}

/// `--instance` checked: `Err` is the usage error's exit status.
pub fn check_instance(instance: &str) -> Result<(), ExitCode> {
    wavecrab_messages::check_instance(instance).map_err(|e| {
        eprintln!("--instance: {e}");
        ExitCode::from(2)
    })
}

/// What a service holds once it started.
pub struct Started {
    /// Set by SIGTERM or SIGINT.
    pub stop: Arc<AtomicBool>,
    /// The process's IPC node.
    pub stack: Stack,
}

/// Sets up the termination flag and opens process `name`'s IPC node of `instance`. Under
/// `--check-config` the process instead prints `name: configuration ok` and exits 0 here,
/// before any IPC is opened: a service calls this once every check of its start has run.
/// (A service that opens something else first, as the servo bridge opens its buses, calls
/// [`validated`] before that.)
pub fn open(instance: &str, name: &str) -> anyhow::Result<Started> {
    if let Some(code) = validated(name) {
        std::process::exit(if code == ExitCode::SUCCESS { 0 } else { 1 });
    }
    let stop = wavecrab_rt::termination_flag()?;
    let stack = Stack::open(instance, name)?;
    Ok(Started { stop, stack })
}

/// Starts the supervisor thread of a control process (systemd readiness, watchdog and
/// status from the loop's heartbeat, health reasons named by [`wavecrab_messages::reason`])
/// and declares the process ready.
pub fn supervise(stop: &Arc<AtomicBool>) -> anyhow::Result<(Arc<Heartbeat>, std::thread::JoinHandle<()>)> {
    let heartbeat = Heartbeat::new();
    let supervisor = wavecrab_rt::supervisor::spawn(
        heartbeat.clone(),
        stop.clone(),
        wavecrab_messages::reason::name,
        wavecrab_messages::reason::is_fault,
    )?;
    heartbeat.ready();
    Ok((heartbeat, supervisor))
}

/// The options every service takes.
#[derive(clap::Args, Debug, Clone)]
pub struct Common {
    /// Stack instance: separates the iceoryx2 services of stacks on one machine.
    #[arg(long, default_value = "default")]
    pub instance: String,
}

/// The real-time options of a control process (coordinator, servo bridge, contact monitor).
#[derive(clap::Args, Debug, Clone)]
pub struct RtArgs {
    /// SCHED_FIFO priority of the loop (0: do not ask).
    #[arg(long, default_value_t = 80)]
    pub priority: i32,
    /// CPU to pin the loop to.
    #[arg(long)]
    pub cpu: Option<usize>,
    /// Do not lock memory.
    #[arg(long)]
    pub no_mlock: bool,
    /// Refuse to start unless every real-time request was granted.
    #[arg(long)]
    pub require_rt: bool,
}

/// The real-time preflight of the calling (loop) thread: SCHED_FIFO, pinning, mlockall and
/// a prefaulted stack, as `rt` asks. What was granted is logged; with `--require-rt`, a
/// refusal is an error (`Err`: exit status 2), logged with what was refused.
pub fn preflight(rt: &RtArgs) -> Result<wavecrab_rt::RtReport, ExitCode> {
    if !(0..=99).contains(&rt.priority) {
        eprintln!("--priority must be from 0 to 99, got {}", rt.priority);
        return Err(ExitCode::from(2));
    }
    let report = wavecrab_rt::preflight(&wavecrab_rt::RtRequest {
        fifo_priority: (rt.priority > 0).then_some(rt.priority),
        cpu: rt.cpu,
        lock_memory: !rt.no_mlock,
        prefault_stack_bytes: 256 * 1024,
    });
    tracing::info!("real time: {report}");
    if rt.require_rt && !report.all_granted() {
        tracing::error!("--require-rt: {}", report.refused().join("; "));
        return Err(ExitCode::from(2));
    }
    Ok(report)
}
