//! The hardware description file: the robot's buses, which actuators are on them, and each
//! leg's kinematics. Checked whole at load (values, references, bus budgets); every error
//! names the file, line and key.
//!
//! ```toml
//! name = "rimho"
//! loop-hz = 500            # the control rate the buses must carry
//! max-bus-load = 0.8       # share of a period a bus may be busy (default 0.8)
//!
//! [[bus]]
//! name = "rs485"
//! protocol = "dynamixel"   # dynamixel | canopen | mit
//! port = "/dev/ttyUSB0"    # dynamixel: serial device
//! baud = 4000000
//! # canopen, mit: interface = "can0", bitrate = 1000000
//! # emulate = true: an emulated bus (a pty pair, or an in-memory CAN bus) driving the
//! #                 simulated robot of the scenario
//!
//! [[leg]]                  # legs 1, 2, ... in order
//! bus = "rs485"
//! ids = [1, 2, 3]          # actuators of axes x, y, z (or abduction, hip, knee)
//! kinematics = "pantograph"   # or "revolute"
//! ```
//! The full key list is in `Raw*` below and in the README.

mod parse;
#[cfg(test)]
mod tests;

use std::path::{Path, PathBuf};

use wavecrab_gait::SensorModel;

use crate::budget::{self, Load};
use crate::fault::Fault;
use crate::kinematics::{Leg, AXES};
use crate::mit::Ranges;

/// Most legs a description may have.
pub const MAX_LEGS: usize = 8;

/// A validated hardware description.
#[derive(Debug, Clone)]
pub struct Hardware {
    /// Name (the file stem when the file gives none).
    pub name: String,
    /// The file it came from.
    pub file: String,
    /// Control rate the buses are budgeted for, Hz.
    pub loop_hz: f64,
    /// Share of a period a bus may be busy.
    pub max_bus_load: f64,
    /// Buses.
    pub buses: Vec<Bus>,
    /// Legs, in order.
    pub legs: Vec<LegHw>,
    /// The feet's sensors and the feedback path (`[sensor]`): the bridge derives the landing
    /// tolerance and its feedback's sample ticks from it, and `--emulate` reproduces it.
    /// Positions are whole units of each bus, so the quantum follows from the kinematics.
    pub sensor: SensorModel,
}

/// One bus.
#[derive(Debug, Clone)]
pub struct Bus {
    /// Its name in the file.
    pub name: String,
    /// An emulated bus driving the simulated robot.
    pub emulate: bool,
    /// Protocol and link settings.
    pub link: Link,
    /// A device failing this many cycles in a row puts the bridge into safe hold.
    pub max_failures: u32,
    /// How long to wait for an answer, s.
    pub timeout_s: f64,
    /// Faults the emulator injects on this bus.
    pub faults: Vec<Fault>,
    /// What the bus's devices are left in when the bridge stops (SIGTERM, or a failure in
    /// its loop).
    pub safe_state: SafeState,
}

/// The state a bus is put in when the bridge stops.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SafeState {
    /// Torque on, every actuator held where it stands (the default: a standing robot stays
    /// standing).
    Hold,
    /// Torque off: Dynamixel Torque Enable 0, CiA 402 "shutdown" (power disabled), MIT exit
    /// motor mode. The legs go limp.
    TorqueOff,
    /// CiA 402 only: the drives' quick stop (controlword 0x0002), then they stay in "quick
    /// stop active" or disable by their own quick-stop option code (0x605A).
    QuickStop,
}

impl SafeState {
    /// The name used in hardware descriptions.
    pub fn name(self) -> &'static str {
        match self {
            SafeState::Hold => "hold",
            SafeState::TorqueOff => "torque-off",
            SafeState::QuickStop => "quick-stop",
        }
    }
}

/// Protocol and link of a bus.
#[derive(Debug, Clone)]
pub enum Link {
    /// Dynamixel Protocol 2.0 on a serial port.
    Dynamixel {
        /// Serial device.
        port: String,
        /// Baud rate.
        baud: u32,
        /// A parity bit per byte.
        parity: bool,
        /// Stop bits per byte.
        stop_bits: u32,
        /// The servos' Bus Watchdog (control table address 98, units of 20 ms), set at
        /// bring-up: a servo that receives no instruction packet for this long stops, ms.
        watchdog_ms: u32,
        /// The servos' return delay time, us (written at bring-up).
        return_delay_us: u32,
    },
    /// CANopen CiA 402 drives in cyclic synchronous position.
    Canopen {
        /// The CAN link.
        can: CanLink,
        /// Heartbeat period asked of each drive, ms.
        heartbeat_ms: u16,
        /// A drive with no heartbeat for this long is lost, ms; the drives also consume the
        /// master's heartbeat (0x1016) with this time, and quick stop on its loss (0x6007).
        heartbeat_timeout_ms: u32,
        /// The master's own node ID, under which it produces its heartbeat every
        /// `heartbeat_ms`.
        master_node: u8,
    },
    /// MIT-protocol motors.
    Mit {
        /// The CAN link.
        can: CanLink,
        /// ID the motors answer to.
        master_id: u16,
        /// The motor model's ranges.
        ranges: Ranges,
        /// Position gain sent with each command.
        kp: f64,
        /// Damping sent with each command.
        kd: f64,
        /// The motors' CAN timeout, ms (0: none), as set in their firmware: a motor that
        /// receives no command for this long zeroes its gains and torque (goes limp).
        can_timeout_ms: u32,
    },
}

/// A CAN link.
#[derive(Debug, Clone)]
pub struct CanLink {
    /// SocketCAN interface name (also the name in logs).
    pub interface: String,
    /// Bit rate, bit/s.
    pub bitrate: u32,
    /// Write every frame to this `candump -l` log.
    pub log: Option<PathBuf>,
    /// Read the bus from this `candump -l` log instead of an interface.
    pub replay: Option<PathBuf>,
    /// Reach the bus through a serial-line (SLCAN) adapter on this tty instead of a SocketCAN
    /// interface.
    pub slcan: Option<String>,
}

/// One leg's hardware.
#[derive(Debug, Clone, Copy)]
pub struct LegHw {
    /// Index of its bus.
    pub bus: usize,
    /// Device IDs of its three actuators.
    pub ids: [u8; AXES],
    /// Kinematics.
    pub kinematics: Leg,
    /// Actuator whose load reading gives the contact force (None: no force reading).
    pub load_axis: Option<usize>,
    /// Contact force per unit of that reading, N.
    pub newtons_per_unit: f64,
}

impl Hardware {
    /// Resolution of the feet the legs report, mm: the largest foot travel of one step of
    /// an actuator reading (an encoder count; a 16-bit packed MIT position).
    pub fn foot_resolution_mm(&self) -> f64 {
        self.legs
            .iter()
            .map(|l| {
                let q = match &self.buses[l.bus].link {
                    Link::Mit { ranges, .. } => 2.0 * ranges.p_max_rad / 65535.0,
                    _ => 1.0,
                };
                l.kinematics.foot_resolution_mm([q; AXES])
            })
            .fold(0.0, f64::max)
    }

    /// Reads and checks a description file.
    pub fn load(path: &Path) -> Result<Self, String> {
        let src = std::fs::read_to_string(path)
            .map_err(|e| format!("{}: cannot read the hardware description: {e}", path.display()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        Self::from_toml_str(&src, &path.display().to_string(), base).map_err(|e| e.to_string())
    }
    /// Actuators on bus `k`.
    pub fn devices_on(&self, k: usize) -> usize {
        self.legs.iter().filter(|l| l.bus == k).count() * AXES
    }

    /// The load of bus `k` per cycle at the description's loop rate.
    pub fn load_of(&self, k: usize) -> Load {
        let n = self.devices_on(k);
        let period_s = 1.0 / self.loop_hz;
        match &self.buses[k].link {
            Link::Dynamixel { baud, parity, stop_bits, return_delay_us, .. } => {
                budget::dynamixel(n, *baud, *parity, *stop_bits, *return_delay_us as f64 * 1e-6)
            }
            Link::Canopen { can, heartbeat_ms, .. } => {
                budget::canopen(n, can.bitrate, period_s, *heartbeat_ms as f64 * 1e-3)
            }
            Link::Mit { can, .. } => budget::mit(n, can.bitrate),
        }
    }

    /// Why bus `k` cannot carry the loop rate, with the numbers; `None` when it can. A cycle
    /// must fit in `max-bus-load` of the period twice over: as it is meant to run, and in the
    /// worst case the bridge is built to ride through, one device failing in it (on
    /// Dynamixel: a whole `timeout-us` waited for its missing answer, and one retry of it,
    /// which may time out too; on CAN: the whole answer window of `timeout-us`).
    pub fn over_budget(&self, k: usize) -> Option<String> {
        let l = self.load_of(k);
        let period_s = 1.0 / self.loop_hz;
        let allowed = period_s * self.max_bus_load;
        let b = &self.buses[k];
        let (what, rate) = match &b.link {
            Link::Dynamixel { baud, .. } => ("servos", budget::rate_text(*baud, "baud")),
            Link::Canopen { can, .. } => ("drives", budget::rate_text(can.bitrate, "bit/s")),
            Link::Mit { can, .. } => ("motors", budget::rate_text(can.bitrate, "bit/s")),
        };
        let on = match &b.link {
            Link::Dynamixel { port, .. } if !port.is_empty() => port.clone(),
            Link::Canopen { can, .. } | Link::Mit { can, .. } => can.interface.clone(),
            _ => b.name.clone(),
        };
        let loop_allows = format!(
            "the {} Hz loop allows {:.2} ms ({:.0} % of its {:.2} ms period)",
            self.loop_hz,
            allowed * 1e3,
            self.max_bus_load * 100.0,
            period_s * 1e3
        );
        let n = self.devices_on(k);
        if l.busy_s > allowed {
            return Some(format!(
                "{n} {what} on {on} need {:.2} ms per cycle at {rate} ({} frames, {:.0} bits); {loop_allows}",
                l.busy_s * 1e3,
                l.frames,
                l.bits,
            ));
        }
        let (lo_s, hi_s) = self.timeout_range_s(k);
        if b.timeout_s >= lo_s && b.timeout_s <= hi_s {
            return None;
        }
        let range = if lo_s > 0.0 {
            format!("from {:.0} (the answers' wire time) to {:.0} us", (lo_s * 1e6).ceil(), (hi_s * 1e6).floor())
        } else {
            format!("at most {:.0} us", (hi_s * 1e6).floor().max(0.0))
        };
        let t_us = b.timeout_s * 1e6;
        Some(match &b.link {
            Link::Dynamixel { baud, parity, stop_bits, return_delay_us, .. } => {
                let retry_s = budget::dynamixel_retry_s(*baud, *parity, *stop_bits, *return_delay_us as f64 * 1e-6);
                format!(
                    "{n} {what} on {on}: a cycle in which one of them fails needs {:.2} ms ({:.2} ms on the wire at \
                     {rate}, 2 x timeout-us {t_us:.0} us for its missed answer and its one retry, {:.3} ms for the \
                     retry's exchange); {loop_allows}: timeout-us can be {range} here",
                    (l.busy_s + 2.0 * b.timeout_s + retry_s) * 1e3,
                    l.busy_s * 1e3,
                    retry_s * 1e3,
                )
            }
            _ if b.timeout_s < lo_s => format!(
                "{n} {what} on {on}: timeout-us {t_us:.0} us is shorter than their answers take on the wire at {rate} \
                 ({:.0} us): no cycle could complete",
                lo_s * 1e6
            ),
            _ => {
                let sent_s = allowed - hi_s;
                format!(
                    "{n} {what} on {on}: a cycle in which one of them fails needs {:.2} ms ({:.2} ms of frames sent at \
                     {rate}, then the whole timeout-us {t_us:.0} us waited for the answers); {loop_allows}: timeout-us \
                     can be {range} here",
                    (sent_s + b.timeout_s) * 1e3,
                    sent_s * 1e3,
                )
            }
        })
    }

    /// The answer timeouts bus `k` can have, s: the least a cycle needs (a CAN bus waits for
    /// every answer in one window, which must hold their wire time) and the most with which a
    /// cycle where one device fails still fits in `max-bus-load` of the period (Dynamixel: its
    /// missed answer and its one retry each wait a timeout; CAN: the whole window is waited).
    pub fn timeout_range_s(&self, k: usize) -> (f64, f64) {
        let l = self.load_of(k);
        let allowed = self.max_bus_load / self.loop_hz;
        let n = self.devices_on(k);
        match &self.buses[k].link {
            Link::Dynamixel { baud, parity, stop_bits, return_delay_us, .. } => {
                let retry_s = budget::dynamixel_retry_s(*baud, *parity, *stop_bits, *return_delay_us as f64 * 1e-6);
                (0.0, (allowed - l.busy_s - retry_s) / 2.0)
            }
            Link::Canopen { can, .. } | Link::Mit { can, .. } => {
                let len = if matches!(self.buses[k].link, Link::Canopen { .. }) { 8 } else { 6 };
                let answers_s = budget::can_answers_s(n, len, can.bitrate);
                (answers_s, allowed - (l.busy_s - answers_s))
            }
        }
    }
}
