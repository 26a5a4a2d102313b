//! CANopen (CiA 301) frames the bridge uses — NMT, SYNC, expedited SDO, heartbeat, EMCY,
//! PDOs — and the CiA 402 drive state machine with cyclic synchronous position (mode 8).
//!
//! PDO layout (configured by SDO at bring-up):
//! - RPDO1 (0x200 + node): controlword 0x6040 (u16), target position 0x607A (i32).
//! - TPDO1 (0x180 + node, sent on every SYNC): statusword 0x6041 (u16), position actual
//!   0x6064 (i32), torque actual 0x6077 (i16, per mille of rated torque).

use crate::can::Frame;

/// Function codes (COB-ID bases).
pub mod cob {
    /// NMT command.
    pub const NMT: u16 = 0x000;
    /// SYNC.
    pub const SYNC: u16 = 0x080;
    /// EMCY base (+ node).
    pub const EMCY: u16 = 0x080;
    /// TPDO1 base (+ node).
    pub const TPDO1: u16 = 0x180;
    /// RPDO1 base (+ node).
    pub const RPDO1: u16 = 0x200;
    /// SDO server-to-client base (+ node).
    pub const SDO_TX: u16 = 0x580;
    /// SDO client-to-server base (+ node).
    pub const SDO_RX: u16 = 0x600;
    /// Heartbeat base (+ node).
    pub const HEARTBEAT: u16 = 0x700;
}

/// NMT command specifiers.
pub mod nmt {
    /// Start remote node (to operational).
    pub const START: u8 = 0x01;
    /// Stop remote node.
    pub const STOP: u8 = 0x02;
    /// Enter pre-operational.
    pub const PRE_OPERATIONAL: u8 = 0x80;
    /// Reset node.
    pub const RESET_NODE: u8 = 0x81;
    /// Reset communication.
    pub const RESET_COMMUNICATION: u8 = 0x82;
}

/// NMT states in a heartbeat.
pub mod nmt_state {
    /// Boot-up message.
    pub const BOOT_UP: u8 = 0x00;
    /// Stopped.
    pub const STOPPED: u8 = 0x04;
    /// Operational.
    pub const OPERATIONAL: u8 = 0x05;
    /// Pre-operational.
    pub const PRE_OPERATIONAL: u8 = 0x7F;
}

/// Object dictionary entries used.
pub mod od {
    /// Producer heartbeat time, ms (u16).
    pub const PRODUCER_HEARTBEAT: u16 = 0x1017;
    /// Consumer heartbeat time, sub 1 (u32): bits 16-23 the producer's node ID, bits 0-15
    /// the time in ms (0: not monitored). Monitoring starts at the first heartbeat received.
    pub const CONSUMER_HEARTBEAT: u16 = 0x1016;
    /// Abort connection option code (i16): what the drive does when it loses the master
    /// (heartbeat): 0 nothing, 1 fault, 2 disable voltage, 3 quick stop.
    pub const ABORT_CONNECTION: u16 = 0x6007;
    /// Abort connection option: quick stop.
    pub const ABORT_QUICK_STOP: u32 = 3;
    /// RPDO1 communication parameter.
    pub const RPDO1_COMM: u16 = 0x1400;
    /// RPDO1 mapping.
    pub const RPDO1_MAP: u16 = 0x1600;
    /// TPDO1 communication parameter.
    pub const TPDO1_COMM: u16 = 0x1800;
    /// TPDO1 mapping.
    pub const TPDO1_MAP: u16 = 0x1A00;
    /// Controlword (u16).
    pub const CONTROLWORD: u16 = 0x6040;
    /// Statusword (u16).
    pub const STATUSWORD: u16 = 0x6041;
    /// Modes of operation (i8).
    pub const MODES_OF_OPERATION: u16 = 0x6060;
    /// Modes of operation display (i8).
    pub const MODES_DISPLAY: u16 = 0x6061;
    /// Position actual value (i32).
    pub const POSITION_ACTUAL: u16 = 0x6064;
    /// Torque actual value (i16).
    pub const TORQUE_ACTUAL: u16 = 0x6077;
    /// Target position (i32).
    pub const TARGET_POSITION: u16 = 0x607A;
    /// Mode 8: cyclic synchronous position.
    pub const MODE_CSP: u8 = 8;
}

/// An NMT command to `node` (0: every node).
pub fn nmt(command: u8, node: u8) -> Frame {
    Frame::new(cob::NMT, &[command, node])
}

/// A SYNC without counter.
pub fn sync() -> Frame {
    Frame::new(cob::SYNC, &[])
}

/// An expedited SDO download (write) of `size` bytes (1, 2 or 4) of `value`.
pub fn sdo_write(node: u8, index: u16, sub: u8, value: u32, size: u8) -> Frame {
    // Command: 001 (initiate download), n = 4 - size unused bytes, e = 1, s = 1.
    let ccs = 0x23 | ((4 - size) << 2);
    let i = index.to_le_bytes();
    let v = value.to_le_bytes();
    Frame::new(cob::SDO_RX + node as u16, &[ccs, i[0], i[1], sub, v[0], v[1], v[2], v[3]])
}

/// An SDO upload (read) request.
pub fn sdo_read(node: u8, index: u16, sub: u8) -> Frame {
    let i = index.to_le_bytes();
    Frame::new(cob::SDO_RX + node as u16, &[0x40, i[0], i[1], sub, 0, 0, 0, 0])
}

/// A server's answer to an SDO request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SdoReply {
    /// Download (write) confirmed.
    Written {
        /// Index.
        index: u16,
        /// Sub-index.
        sub: u8,
    },
    /// Upload (read) data.
    Read {
        /// Index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Value (little-endian, zero-extended).
        value: u32,
    },
    /// Aborted with a CiA 301 abort code.
    Abort {
        /// Index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Abort code (e.g. 0x0602_0000: object does not exist).
        code: u32,
    },
}

/// Decodes a frame from `node`'s SDO server; `None` if it is not one.
pub fn parse_sdo(node: u8, f: &Frame) -> Option<SdoReply> {
    if f.id != cob::SDO_TX + node as u16 || f.len != 8 {
        return None;
    }
    let d = f.data;
    let index = u16::from_le_bytes([d[1], d[2]]);
    let sub = d[3];
    let value = u32::from_le_bytes([d[4], d[5], d[6], d[7]]);
    match d[0] {
        0x60 => Some(SdoReply::Written { index, sub }),
        0x80 => Some(SdoReply::Abort { index, sub, code: value }),
        c if c & 0xE0 == 0x40 && c & 0x02 != 0 => {
            // Expedited upload: n unused bytes when s is set.
            let n = if c & 0x01 != 0 { (c >> 2) & 0x03 } else { 0 };
            let mask = if n == 0 { u32::MAX } else { u32::MAX >> (8 * n) };
            Some(SdoReply::Read { index, sub, value: value & mask })
        }
        _ => None,
    }
}

/// A server's SDO answer (the emulator's side).
pub fn sdo_answer(node: u8, reply: SdoReply) -> Frame {
    let id = cob::SDO_TX + node as u16;
    match reply {
        SdoReply::Written { index, sub } => {
            let i = index.to_le_bytes();
            Frame::new(id, &[0x60, i[0], i[1], sub, 0, 0, 0, 0])
        }
        SdoReply::Read { index, sub, value } => {
            let i = index.to_le_bytes();
            let v = value.to_le_bytes();
            Frame::new(id, &[0x43, i[0], i[1], sub, v[0], v[1], v[2], v[3]])
        }
        SdoReply::Abort { index, sub, code } => {
            let i = index.to_le_bytes();
            let v = code.to_le_bytes();
            Frame::new(id, &[0x80, i[0], i[1], sub, v[0], v[1], v[2], v[3]])
        }
    }
}

/// A heartbeat of `node` in NMT `state`.
pub fn heartbeat(node: u8, state: u8) -> Frame {
    Frame::new(cob::HEARTBEAT + node as u16, &[state])
}

/// An emergency message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Emcy {
    /// Sender.
    pub node: u8,
    /// Emergency error code (CiA 301 / CiA 402); 0x0000: error reset.
    pub code: u16,
    /// Error register (0x1001).
    pub register: u8,
    /// Manufacturer-specific bytes.
    pub vendor: [u8; 5],
}

impl Emcy {
    /// The frame.
    pub fn frame(&self) -> Frame {
        let c = self.code.to_le_bytes();
        let v = self.vendor;
        Frame::new(cob::EMCY + self.node as u16, &[c[0], c[1], self.register, v[0], v[1], v[2], v[3], v[4]])
    }

    /// What the error code means (its class, per CiA 301 and CiA 402).
    pub fn meaning(&self) -> &'static str {
        match self.code {
            0x0000 => "error reset or no error",
            0x2310 => "continuous over-current",
            0x2320 => "short circuit at the motor side",
            0x3210 => "DC-link over-voltage",
            0x3220 => "DC-link under-voltage",
            0x4210 => "excess temperature of the device",
            0x5441 => "safe torque off",
            0x7305 => "incremental sensor 1 fault",
            0x8130 => "life guard or heartbeat error",
            0x8611 => "following error",
            0x8612 => "reference limit",
            c => match c >> 12 {
                0x1 => "generic error",
                0x2 => "current",
                0x3 => "voltage",
                0x4 => "temperature",
                0x5 => "device hardware",
                0x6 => "device software",
                0x7 => "additional modules",
                0x8 => "monitoring",
                0x9 => "external error",
                0xF => "additional functions",
                _ => "unknown",
            },
        }
    }
}

/// Decodes an EMCY frame (SYNC, COB-ID 0x080 with no node, is not one).
pub fn parse_emcy(f: &Frame) -> Option<Emcy> {
    if !(0x081..=0x0FF).contains(&f.id) || f.len != 8 {
        return None;
    }
    let d = f.data;
    Some(Emcy {
        node: (f.id - cob::EMCY) as u8,
        code: u16::from_le_bytes([d[0], d[1]]),
        register: d[2],
        vendor: [d[3], d[4], d[5], d[6], d[7]],
    })
}

/// CiA 402 controlwords of the device-control commands.
pub mod controlword {
    /// Shutdown: to "ready to switch on".
    pub const SHUTDOWN: u16 = 0x0006;
    /// Switch on: to "switched on".
    pub const SWITCH_ON: u16 = 0x0007;
    /// Enable operation: to "operation enabled".
    pub const ENABLE_OPERATION: u16 = 0x000F;
    /// Disable voltage: to "switch on disabled".
    pub const DISABLE_VOLTAGE: u16 = 0x0000;
    /// Quick stop.
    pub const QUICK_STOP: u16 = 0x0002;
    /// Fault reset (on the rising edge of bit 7).
    pub const FAULT_RESET: u16 = 0x0080;
}

/// CiA 402 power drive system states.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DriveState {
    /// Not ready to switch on.
    NotReadyToSwitchOn,
    /// Switch on disabled.
    SwitchOnDisabled,
    /// Ready to switch on.
    ReadyToSwitchOn,
    /// Switched on.
    SwitchedOn,
    /// Operation enabled.
    OperationEnabled,
    /// Quick stop active.
    QuickStopActive,
    /// Fault reaction active.
    FaultReactionActive,
    /// Fault.
    Fault,
}

impl DriveState {
    /// The state a statusword shows.
    pub fn from_statusword(sw: u16) -> Self {
        match (sw & 0x4F, sw & 0x6F) {
            (0x00, _) => Self::NotReadyToSwitchOn,
            (0x40, _) => Self::SwitchOnDisabled,
            (0x0F, _) => Self::FaultReactionActive,
            (0x08, _) => Self::Fault,
            (_, 0x21) => Self::ReadyToSwitchOn,
            (_, 0x23) => Self::SwitchedOn,
            (_, 0x27) => Self::OperationEnabled,
            (_, 0x07) => Self::QuickStopActive,
            _ => Self::NotReadyToSwitchOn,
        }
    }

    /// A statusword showing this state (the emulator's side; voltage-enabled bit set
    /// where the state has it).
    pub fn statusword(self) -> u16 {
        match self {
            Self::NotReadyToSwitchOn => 0x0000,
            Self::SwitchOnDisabled => 0x0040,
            Self::ReadyToSwitchOn => 0x0031,
            Self::SwitchedOn => 0x0033,
            Self::OperationEnabled => 0x0037,
            Self::QuickStopActive => 0x0017,
            Self::FaultReactionActive => 0x001F,
            Self::Fault => 0x0008,
        }
    }

    /// The controlword that moves a drive in this state one step towards "operation
    /// enabled" (a fault is reset first).
    pub fn towards_enabled(self) -> u16 {
        match self {
            Self::Fault | Self::FaultReactionActive => controlword::FAULT_RESET,
            Self::NotReadyToSwitchOn | Self::SwitchOnDisabled | Self::QuickStopActive => controlword::SHUTDOWN,
            Self::ReadyToSwitchOn => controlword::SWITCH_ON,
            Self::SwitchedOn | Self::OperationEnabled => controlword::ENABLE_OPERATION,
        }
    }
}

/// RPDO1: controlword and target position.
pub fn rpdo1(node: u8, controlword: u16, target: i32) -> Frame {
    let c = controlword.to_le_bytes();
    let t = target.to_le_bytes();
    Frame::new(cob::RPDO1 + node as u16, &[c[0], c[1], t[0], t[1], t[2], t[3]])
}

/// Decodes RPDO1 (the emulator's side).
pub fn parse_rpdo1(node: u8, f: &Frame) -> Option<(u16, i32)> {
    if f.id != cob::RPDO1 + node as u16 || f.len != 6 {
        return None;
    }
    let d = f.data;
    Some((u16::from_le_bytes([d[0], d[1]]), i32::from_le_bytes([d[2], d[3], d[4], d[5]])))
}

/// TPDO1 contents.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tpdo1 {
    /// Statusword.
    pub statusword: u16,
    /// Position actual value, counts.
    pub position: i32,
    /// Torque actual value, per mille of rated torque.
    pub torque: i16,
}

/// TPDO1 of `node`.
pub fn tpdo1(node: u8, t: Tpdo1) -> Frame {
    let s = t.statusword.to_le_bytes();
    let p = t.position.to_le_bytes();
    let q = t.torque.to_le_bytes();
    Frame::new(cob::TPDO1 + node as u16, &[s[0], s[1], p[0], p[1], p[2], p[3], q[0], q[1]])
}

/// Decodes `node`'s TPDO1.
pub fn parse_tpdo1(node: u8, f: &Frame) -> Option<Tpdo1> {
    if f.id != cob::TPDO1 + node as u16 || f.len != 8 {
        return None;
    }
    let d = f.data;
    Some(Tpdo1 {
        statusword: u16::from_le_bytes([d[0], d[1]]),
        position: i32::from_le_bytes([d[2], d[3], d[4], d[5]]),
        torque: i16::from_le_bytes([d[6], d[7]]),
    })
}

/// The SDO writes that configure a drive for CSP with the PDO layout above: each is
/// `(index, sub, value, size)`, in order.
pub fn bring_up_writes(node: u8, heartbeat_ms: u16) -> [(u16, u8, u32, u8); 14] {
    let n = node as u32;
    [
        (od::PRODUCER_HEARTBEAT, 0, heartbeat_ms as u32, 2),
        (od::MODES_OF_OPERATION, 0, od::MODE_CSP as u32, 1),
        // RPDO1: invalid while mapped, then valid, applied at the next SYNC (type 1).
        (od::RPDO1_COMM, 1, 0x8000_0000 | (cob::RPDO1 as u32 + n), 4),
        (od::RPDO1_MAP, 0, 0, 1),
        (od::RPDO1_MAP, 1, 0x6040_0010, 4),
        (od::RPDO1_MAP, 2, 0x607A_0020, 4),
        (od::RPDO1_MAP, 0, 2, 1),
        (od::RPDO1_COMM, 1, cob::RPDO1 as u32 + n, 4),
        // TPDO1: sent on every SYNC (type 1).
        (od::TPDO1_COMM, 1, 0x8000_0000 | (cob::TPDO1 as u32 + n), 4),
        (od::TPDO1_MAP, 0, 0, 1),
        (od::TPDO1_MAP, 1, 0x6041_0010, 4),
        (od::TPDO1_MAP, 2, 0x6064_0020, 4),
        (od::TPDO1_MAP, 3, 0x6077_0010, 4),
        (od::TPDO1_COMM, 2, 1, 1),
    ]
}

/// The SDO writes that make a drive watch the master: consume its heartbeat (node
/// `master`, lost after `timeout_ms`) and quick stop when it is lost.
pub fn watch_master_writes(master: u8, timeout_ms: u16) -> [(u16, u8, u32, u8); 2] {
    [
        (od::CONSUMER_HEARTBEAT, 1, (master as u32) << 16 | timeout_ms as u32, 4),
        (od::ABORT_CONNECTION, 0, od::ABORT_QUICK_STOP, 2),
    ]
}

/// IDs a CANopen master transmits (NMT, SYNC, RPDOs, SDO requests): for reading a
/// `candump` log without directions.
pub fn sent_by_master(id: u16) -> bool {
    id == cob::NMT || id == cob::SYNC || (0x200..0x580).contains(&id) || (0x600..0x680).contains(&id)
}

#[cfg(test)]
mod tests {
    use super::*;

    // Expected bytes worked out by hand from CiA 301 (frame layouts, SDO command
    // specifiers) and CiA 402 (statusword patterns, controlwords).
    #[test]
    fn frames_match_cia_301_layouts() {
        assert_eq!(format!("{:?}", nmt(nmt::START, 5)), "000#0105");
        assert_eq!(format!("{:?}", nmt(nmt::PRE_OPERATIONAL, 0)), "000#8000");
        assert_eq!(format!("{:?}", sync()), "080#");
        // Download 1 byte (ccs 1, n 3, e 1, s 1 = 0x2F) of 8 to 0x6060:00 of node 5.
        assert_eq!(format!("{:?}", sdo_write(5, od::MODES_OF_OPERATION, 0, 8, 1)), "605#2F60600008000000");
        // 2 bytes: 0x2B; 4 bytes: 0x23.
        assert_eq!(format!("{:?}", sdo_write(1, 0x1017, 0, 100, 2)), "601#2B17100064000000");
        assert_eq!(format!("{:?}", sdo_write(0x7F, 0x1400, 1, 0x8000_027F, 4)), "67F#230014017F020080");
        assert_eq!(format!("{:?}", sdo_read(3, od::STATUSWORD, 0)), "603#4041600000000000");
        assert_eq!(format!("{:?}", heartbeat(0x12, nmt_state::OPERATIONAL)), "712#05");
        // RPDO1 of node 2: controlword 0x000F, target 100 000 (0x000186A0).
        assert_eq!(format!("{:?}", rpdo1(2, 0x000F, 100_000)), "202#0F00A0860100");
    }

    #[test]
    fn replies_decode() {
        // Upload response, 2 bytes (ccs 2, n 2, e 1, s 1 = 0x4B): statusword 0x0237.
        let f = Frame::new(0x583, &[0x4B, 0x41, 0x60, 0x00, 0x37, 0x02, 0xAA, 0xBB]);
        assert_eq!(parse_sdo(3, &f), Some(SdoReply::Read { index: 0x6041, sub: 0, value: 0x0237 }));
        let f = Frame::new(0x583, &[0x80, 0x7A, 0x60, 0x00, 0x00, 0x00, 0x02, 0x06]);
        assert_eq!(parse_sdo(3, &f), Some(SdoReply::Abort { index: 0x607A, sub: 0, code: 0x0602_0000 }));
        assert_eq!(parse_sdo(4, &f), None);
        let e = parse_emcy(&Frame::new(0x085, &[0x11, 0x86, 0x81, 1, 2, 3, 4, 5])).unwrap();
        assert_eq!((e.node, e.code, e.register), (5, 0x8611, 0x81));
        assert_eq!(e.meaning(), "following error");
        assert_eq!(e.frame(), Frame::new(0x085, &[0x11, 0x86, 0x81, 1, 2, 3, 4, 5]));
        assert_eq!(parse_emcy(&sync()), None);
        let t = parse_tpdo1(1, &Frame::new(0x181, &[0x37, 0x02, 0xA0, 0x86, 0x01, 0x00, 0x18, 0xFC])).unwrap();
        assert_eq!((t.statusword, t.position, t.torque), (0x0237, 100_000, -1000));
    }

    #[test]
    fn statusword_patterns_give_the_cia_402_states() {
        use DriveState::*;
        for (sw, st) in [
            (0x0000, NotReadyToSwitchOn),
            (0x0250, SwitchOnDisabled),
            (0x0231, ReadyToSwitchOn),
            (0x0233, SwitchedOn),
            (0x0237, OperationEnabled),
            (0x0217, QuickStopActive),
            (0x021F, FaultReactionActive),
            (0x0218, Fault),
        ] {
            assert_eq!(DriveState::from_statusword(sw), st, "{sw:#06x}");
            assert_eq!(DriveState::from_statusword(st.statusword()), st);
        }
        // Bring-up from "switch on disabled": shutdown, switch on, enable operation.
        assert_eq!(SwitchOnDisabled.towards_enabled(), 0x0006);
        assert_eq!(ReadyToSwitchOn.towards_enabled(), 0x0007);
        assert_eq!(SwitchedOn.towards_enabled(), 0x000F);
        assert_eq!(Fault.towards_enabled(), 0x0080);
    }
}
