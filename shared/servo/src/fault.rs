//! Scripted faults of emulated devices, as a hardware description's `[emulator]` table
//! declares them.

/// A fault to inject.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FaultKind {
    /// Replies of the device carry a wrong CRC (Dynamixel).
    CorruptCrc,
    /// The device does not answer.
    DropReply,
    /// The device answers this many microseconds late (Dynamixel) or after the host's next
    /// frame (CAN).
    DelayReply(u32),
    /// The drive goes to "fault" with this EMCY code (CiA 402).
    DriveFault(u16),
    /// The device stops sending its heartbeat (CANopen); it goes on answering.
    HeartbeatLoss,
}

/// When a fault acts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fault {
    /// Servo ID, CANopen node or MIT motor ID.
    pub device: u8,
    /// What happens.
    pub kind: FaultKind,
    /// It starts after this many answers (Dynamixel, MIT) or SYNCs (CANopen) of the device.
    pub after: u64,
    /// It lasts this many (0: for ever).
    pub count: u64,
}

impl Fault {
    /// Whether the fault acts on the device's `n`-th answer (or SYNC).
    pub fn active(&self, n: u64) -> bool {
        n >= self.after && (self.count == 0 || n < self.after + self.count)
    }
}
