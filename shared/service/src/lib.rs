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

/// A usage error: the message on stderr, exit status 2.
pub fn usage(msg: impl Display) -> anyhow::Result<ExitCode> {
    eprintln!("{msg}");
    Ok(ExitCode::from(2))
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

/// Sets up the termination flag and opens process `name`'s IPC node of `instance`.
pub fn open(instance: &str, name: &str) -> anyhow::Result<Started> {
    let stop = wavecrab_rt::termination_flag()?;
    let stack = Stack::open(instance, name)?;
    Ok(Started { stop, stack })
}

/// Starts the supervisor thread of control process `name` (systemd readiness, watchdog and
/// status from the loop's heartbeat, health reasons named by [`wavecrab_messages::reason`])
/// and declares the process ready.
pub fn supervise(
    name: &'static str,
    stop: &Arc<AtomicBool>,
) -> anyhow::Result<(Arc<Heartbeat>, std::thread::JoinHandle<()>)> {
    let heartbeat = Heartbeat::new();
    let supervisor = wavecrab_rt::supervisor::spawn(
        name,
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
