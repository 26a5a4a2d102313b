//! Bus budgets: the time one control cycle keeps a bus busy, against the loop period.

use crate::can::frame_bits_worst;
use crate::dynamixel;

/// Bytes of the present state read from each Dynamixel servo per cycle: present current (2),
/// present velocity (4) and present position (4), one range from address 126.
pub const DYNAMIXEL_READ_LEN: usize = 10;

/// One bus's load per cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Load {
    /// Frames (CAN) or packets (serial) per cycle, both directions.
    pub frames: u32,
    /// Bits on the wire per cycle (serial: with start, parity and stop bits; CAN: worst-case
    /// stuffing), both directions.
    pub bits: f64,
    /// Time the bus is busy per cycle, s (bits at the bit rate, plus the servos' return
    /// delays on a serial bus).
    pub busy_s: f64,
}

/// A Dynamixel bus: one sync write of goal positions, one sync read of the present state
/// and a status packet from each of `servos`.
pub fn dynamixel(servos: usize, baud: u32, parity: bool, stop_bits: u32, return_delay_s: f64) -> Load {
    let bytes = dynamixel::sync_write_bytes(servos, 4)
        + dynamixel::sync_read_bytes(servos)
        + servos * dynamixel::status_bytes(DYNAMIXEL_READ_LEN);
    let bits_per_byte = 1 + 8 + u32::from(parity) + stop_bits;
    let bits = (bytes as u32 * bits_per_byte) as f64;
    Load { frames: 2 + servos as u32, bits, busy_s: bits / baud as f64 + servos as f64 * return_delay_s }
}

/// The wire time of one Dynamixel servo read again alone after it failed in a cycle: a read
/// instruction and its status packet, s.
pub fn dynamixel_retry_s(baud: u32, parity: bool, stop_bits: u32, return_delay_s: f64) -> f64 {
    let bytes = dynamixel::read_bytes() + dynamixel::status_bytes(DYNAMIXEL_READ_LEN);
    (bytes as u32 * (1 + 8 + u32::from(parity) + stop_bits)) as f64 / baud as f64 + return_delay_s
}

/// A CANopen bus in cyclic synchronous position: one SYNC, an RPDO1 (6 bytes) and a TPDO1
/// (8 bytes) per drive, and each drive's heartbeat and the master's (1 byte) once per
/// `heartbeat_s`.
pub fn canopen(drives: usize, bitrate: u32, period_s: f64, heartbeat_s: f64) -> Load {
    let per_drive = frame_bits_worst(6) + frame_bits_worst(8);
    let heartbeats = (drives + 1) as f64 * frame_bits_worst(1) as f64 * (period_s / heartbeat_s).min(1.0);
    let bits = (frame_bits_worst(0) + drives as u32 * per_drive) as f64 + heartbeats;
    Load { frames: 1 + 2 * drives as u32, bits, busy_s: bits / bitrate as f64 }
}

/// The wire time of the answers a CAN cycle waits for in one window, s: a TPDO1 (8 bytes)
/// per CANopen drive after the SYNC, or a reply (6 bytes) per MIT motor after the commands.
pub fn can_answers_s(devices: usize, answer_len: usize, bitrate: u32) -> f64 {
    (devices as u32 * frame_bits_worst(answer_len)) as f64 / bitrate as f64
}

/// A bus of MIT-protocol motors: a command (8 bytes) and a reply (6 bytes) per motor.
pub fn mit(motors: usize, bitrate: u32) -> Load {
    let bits = (motors as u32 * (frame_bits_worst(8) + frame_bits_worst(6))) as f64;
    Load { frames: 2 * motors as u32, bits, busy_s: bits / bitrate as f64 }
}

/// A bit rate for people: "1 Mbit/s", "500 kbit/s", "4 Mbaud".
pub fn rate_text(rate: u32, unit: &str) -> String {
    if rate >= 1_000_000 && rate.is_multiple_of(100_000) {
        format!("{} M{unit}", rate as f64 / 1e6)
    } else if rate >= 1000 && rate.is_multiple_of(100) {
        format!("{} k{unit}", rate as f64 / 1e3)
    } else {
        format!("{rate} {unit}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dynamixel_cycle_counts_every_byte_with_its_framing_bits() {
        // 12 servos: sync write 14 + 12*5 = 74 bytes, sync read 14 + 12 = 26, status 12*21 =
        // 252: 352 bytes of 10 bits at 4 Mbaud = 0.88 ms, plus 12 return delays of 20 us.
        let l = dynamixel(12, 4_000_000, false, 1, 20e-6);
        assert_eq!(l.bits, 3520.0);
        assert!((l.busy_s - (0.00088 + 0.00024)).abs() < 1e-12);
        assert_eq!(l.frames, 14);
    }

    #[test]
    fn a_canopen_cycle_counts_worst_case_frames() {
        // SYNC 55 bits; per drive 115 + 135 = 250 bits; heartbeats of 65 bits every 100 ms
        // at 500 Hz add 65/50 bits per drive, and as much for the master's own.
        let l = canopen(6, 1_000_000, 0.002, 0.1);
        assert!((l.bits - (55.0 + 6.0 * 250.0 + 7.0 * 65.0 / 50.0)).abs() < 1e-9);
        assert_eq!(l.frames, 13);
    }

    #[test]
    fn rates_read_plainly() {
        assert_eq!(rate_text(1_000_000, "bit/s"), "1 Mbit/s");
        assert_eq!(rate_text(500_000, "bit/s"), "500 kbit/s");
        assert_eq!(rate_text(57_600, "baud"), "57.6 kbaud");
        assert_eq!(rate_text(4_000_000, "baud"), "4 Mbaud");
    }
}
