//! Bus masters: one per bus, each speaking its protocol to the devices in its slots,
//! behind one trait ([`BusMaster`]) the servo bridge cycles.

mod can;
mod dynamixel;

pub use can::CanBus;
pub use dynamixel::DxlBus;

use wavecrab_gait::MAX_LEGS;

use crate::kinematics::AXES;

/// How long bring-up and shutdown wait for a device's answer at the least, whatever the
/// bus's `timeout-us`: they run outside the control loop, and a device slow to answer then
/// is not a failed cycle (a loaded machine may leave an emulator unscheduled for a while).
pub const SETUP_WAIT: std::time::Duration = std::time::Duration::from_millis(100);

/// One value per actuator of every leg (counts, or the protocol's units).
pub type Axes = [[f64; AXES]; MAX_LEGS];

/// Counters of one device.
#[derive(Debug, Default, Clone, Copy)]
pub struct DeviceStats {
    /// Replies with a wrong CRC.
    pub bad_crc: u64,
    /// Replies that did not come in time.
    pub no_reply: u64,
    /// Replies that came a cycle late.
    pub late: u64,
    /// Frames cut short.
    pub short: u64,
    /// Status packets with an error, or drives reporting a fault.
    pub status_errors: u64,
    /// EMCY messages (CANopen).
    pub emcy: u64,
    /// Cycles failed in a row.
    pub in_a_row: u32,
    /// The last EMCY code (CANopen).
    pub last_emcy: u16,
}

impl DeviceStats {
    /// Every failed exchange (EMCY messages aside).
    pub fn errors(&self) -> u64 {
        self.bad_crc + self.no_reply + self.late + self.short + self.status_errors
    }
}

/// Where an actuator of a bus sits.
#[derive(Debug, Clone, Copy)]
pub struct Slot {
    /// Servo ID, CANopen node or MIT motor ID.
    pub id: u8,
    /// Leg, 0-based.
    pub leg: usize,
    /// Axis of the leg.
    pub axis: usize,
}

/// Why a bus puts the bridge into safe hold.
#[derive(Debug, Clone, Copy)]
pub enum Failure {
    /// The device at this index failed `max-failures` cycles in a row.
    InARow(usize),
    /// The drive at this index sent no heartbeat for `heartbeat-timeout-ms`.
    Lost(usize),
    /// The serial port or CAN interface itself failed (its error is kept on the bus).
    Link,
}

/// What every bus master keeps of its bus: name, devices, their counters, the link's error.
#[derive(Debug, Clone)]
pub struct BusState {
    /// The bus's name in the hardware description.
    pub name: String,
    /// Its devices.
    pub slots: Vec<Slot>,
    /// Their counters, one per slot.
    pub stats: Vec<DeviceStats>,
    /// What the port or interface reported when it failed.
    pub link_error: Option<String>,
}

impl BusState {
    /// Bus `name` with the devices in `slots`, no errors yet.
    pub fn new(name: &str, slots: Vec<Slot>) -> Self {
        let n = slots.len();
        Self { name: name.to_owned(), slots, stats: vec![DeviceStats::default(); n], link_error: None }
    }
}

pub use crate::hardware::SafeState;

/// A master of one bus.
pub trait BusMaster {
    /// The bus's name, devices, counters and link error.
    fn state(&self) -> &BusState;
    /// The bus's name in the hardware description.
    fn name(&self) -> &str {
        &self.state().name
    }
    /// Its devices.
    fn slots(&self) -> &[Slot] {
        &self.state().slots
    }
    /// Their counters, one per slot.
    fn stats(&self) -> &[DeviceStats] {
        &self.state().stats
    }
    /// What the port or interface reported when it failed.
    fn link_error(&self) -> Option<&str> {
        self.state().link_error.as_deref()
    }
    /// Brings every device up where it stands; its positions go into `present`.
    fn bring_up(&mut self, present: &mut Axes) -> Result<(), String>;
    /// Sends the cycle's `targets`. A serial bus also reads its answers here.
    fn command(&mut self, targets: &Axes, present: &mut Axes, load: &mut Axes) -> Result<(), Failure>;
    /// Reads the cycle's answers once every bus's targets are out (CAN: after the SYNC).
    fn collect(&mut self, _present: &mut Axes, _load: &mut Axes, _fault: &mut [u32; MAX_LEGS]) -> Result<(), Failure> {
        Ok(())
    }
    /// Frames missing from the bus's candump log.
    fn log_dropped(&self) -> u64 {
        0
    }
    /// Frames the bus's adapter refused to send.
    fn refused(&self) -> u64 {
        0
    }
    /// Leaves every device in `state` as the bridge stops, `hold` being the actuator values
    /// to hold (the last targets). Not for the control loop: it waits for answers.
    fn stop(&mut self, state: SafeState, hold: &Axes) -> Result<(), String>;
}

/// An error message that names the bus.
pub fn bus_err(bus: &str, msg: impl std::fmt::Display) -> String {
    format!("bus `{bus}`: {msg}")
}
