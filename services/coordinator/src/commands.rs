//! The coordinator's command thread: operator commands validated and answered off the loop,
//! which only applies them; and the servo bridge's health read for the loop (so that no health
//! publisher is ever connected inside a tick).

use std::time::Duration;

use wavecrab_gait::GaitParams;
use wavecrab_messages::ipc::Stack;
use wavecrab_messages::{command_kind, process, reason, state, Command, CommandReply, Health, Topic, VERSION};

/// A command the loop applies (validated already).
#[derive(Debug, Clone, Copy)]
pub(crate) enum Apply {
    Start,
    Stop,
    Speed(f64),
    /// Degrees.
    CrabAngle(f64),
}

/// What the command thread reads of the servo bridge's health for the loop.
#[derive(Default)]
pub(crate) struct BridgeWatch {
    /// Set by the loop once it runs in real time: read the health topic (the loop's start-up
    /// reader is gone by then, so the coordinator holds one reader place).
    pub(crate) reading: std::sync::atomic::AtomicBool,
    /// The bridge's last health: holding, refusing setpoints that do not start from the held
    /// pose.
    pub(crate) refuses: std::sync::atomic::AtomicBool,
}

pub(crate) fn serve_commands(
    instance: &str,
    params: GaitParams,
    tx: crossbeam_channel::Sender<Apply>,
    stop: &std::sync::atomic::AtomicBool,
    bridge: &BridgeWatch,
) -> anyhow::Result<()> {
    use iceoryx2::prelude::*;
    use std::sync::atomic::Ordering::Relaxed;
    let stack = Stack::open(instance, "coordinator-commands")?;
    let name = Topic::Commands.service(instance);
    let sn: ServiceName = name.as_str().try_into().map_err(|e| anyhow::anyhow!("{name}: {e:?}"))?;
    // Clients probing for the service while it is being created can make one attempt fail:
    // retry for a few seconds before giving up.
    let mut attempt = 0;
    let service = loop {
        match stack.node().service_builder(&sn).request_response::<Command, CommandReply>().open_or_create() {
            Ok(s) => break s,
            Err(e) if attempt < 50 && !wavecrab_rt::terminated(stop) => {
                tracing::debug!("iceoryx2 service `{name}`: {e:?}, retrying");
                attempt += 1;
                std::thread::sleep(Duration::from_millis(100));
            }
            Err(e) => anyhow::bail!("iceoryx2 service `{name}`: {e:?}"),
        }
    };
    let server = service.server_builder().create().map_err(|e| anyhow::anyhow!("iceoryx2 service `{name}`: {e:?}"))?;
    let mut health: Option<wavecrab_messages::ipc::Sub<Health>> = None;
    while !wavecrab_rt::terminated(stop) {
        std::thread::sleep(Duration::from_millis(10));
        if health.is_none() && bridge.reading.load(Relaxed) {
            match stack.polled_subscriber::<Health>(Topic::Health) {
                Ok(sub) => health = Some(sub),
                Err(e) => {
                    tracing::warn!("{e}: a bridge that refuses this run's setpoints is not noticed");
                    bridge.reading.store(false, Relaxed);
                }
            }
        }
        if let Some(sub) = &health {
            while let Some(h) = sub.try_recv()? {
                if h.version == VERSION && h.process == process::SERVO_BRIDGE {
                    bridge.refuses.store(h.state == state::HOLDING && h.reason == reason::START_MISMATCH, Relaxed);
                }
            }
        }
        while let Some(req) = server.receive().map_err(|e| anyhow::anyhow!("{name}: {e:?}"))? {
            let c = *req.payload();
            let reply = if c.version != VERSION {
                CommandReply::new(false, &format!("protocol version {} != {VERSION}", c.version))
            } else {
                match c.kind {
                    command_kind::START => send(&tx, Apply::Start, "start: resuming at the current tick"),
                    command_kind::STOP => send(&tx, Apply::Stop, "stop: holding at the next four-leg stance"),
                    command_kind::SET_SPEED => match params.check_speed(c.value) {
                        Err(e) => CommandReply::new(false, &e.to_string()),
                        Ok(()) => send(&tx, Apply::Speed(c.value), &format!("speed {} mm/s from the next cycle boundary", c.value)),
                    },
                    command_kind::SET_CRAB_ANGLE => match params.check_crab_angle(c.value) {
                        Err(e) => CommandReply::new(false, &format!("crab angle refused: {e}")),
                        Ok(m) => send(
                            &tx,
                            Apply::CrabAngle(c.value),
                            &format!(
                                "crab angle {} deg (flat-ground LSM at least {m:.1} mm): stopping at the next four-leg stance, then the feet move to its pose one at a time and the gait walks on",
                                c.value
                            ),
                        ),
                    },
                    k => CommandReply::new(false, &format!("unknown command kind {k}")),
                }
            };
            req.send_copy(reply).map_err(|e| anyhow::anyhow!("{name}: reply failed: {e:?}"))?;
        }
    }
    Ok(())
}

fn send(tx: &crossbeam_channel::Sender<Apply>, a: Apply, ok: &str) -> CommandReply {
    match tx.try_send(a) {
        Ok(()) => CommandReply::new(true, ok),
        Err(_) => CommandReply::new(false, "the loop has too many commands pending; try again"),
    }
}
