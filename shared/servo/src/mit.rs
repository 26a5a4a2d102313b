//! The MIT mini-cheetah motor protocol (used by many brushless joint modules).
//!
//! Command (8 bytes, to the motor's ID): position 16 bits, velocity 12, kp 12, kd 12,
//! feed-forward torque 12, packed big-endian: `p[15:8] p[7:0] v[11:4] v[3:0]|kp[11:8]
//! kp[7:0] kd[11:4] kd[3:0]|t[11:8] t[7:0]`. Reply (6 bytes, to the master's ID): motor ID,
//! position 16, velocity 12, current (or torque) 12. Each quantity maps its range linearly
//! onto the unsigned integers of its width; the ranges depend on the motor model.
//! Special commands: `FF×7 FC` enter motor mode, `FF×7 FD` exit, `FF×7 FE` set zero.

use crate::can::Frame;

/// Ranges of one motor model (e.g. AK80-6: ±12.5 rad, ±50 rad/s, kp 0–500, kd 0–5, ±18 A).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ranges {
    /// Position range ±, rad.
    pub p_max_rad: f64,
    /// Velocity range ±, rad/s.
    pub v_max_rad_s: f64,
    /// Largest kp, N·m/rad.
    pub kp_max: f64,
    /// Largest kd, N·m·s/rad.
    pub kd_max: f64,
    /// Torque (command) and current (reply) range ±, in the model's unit.
    pub t_max: f64,
}

/// One command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// Position, rad.
    pub p_rad: f64,
    /// Velocity, rad/s.
    pub v_rad_s: f64,
    /// Stiffness.
    pub kp: f64,
    /// Damping.
    pub kd: f64,
    /// Feed-forward torque.
    pub t_ff: f64,
}

/// One reply.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reply {
    /// Motor ID.
    pub motor: u8,
    /// Position, rad.
    pub p_rad: f64,
    /// Velocity, rad/s.
    pub v_rad_s: f64,
    /// Current or torque, in the model's unit.
    pub current: f64,
}

fn to_uint(x: f64, min: f64, max: f64, bits: u32) -> u32 {
    let top = ((1u32 << bits) - 1) as f64;
    // As the motor firmware does: scale and truncate (clamped to the range first); the
    // nudge keeps a decoded value encoding to the same integer despite rounding.
    ((x.clamp(min, max) - min) * top / (max - min) + 1e-9) as u32
}

fn to_float(u: u32, min: f64, max: f64, bits: u32) -> f64 {
    let top = ((1u32 << bits) - 1) as f64;
    u as f64 * (max - min) / top + min
}

const SPECIAL: [u8; 7] = [0xFF; 7];

/// Enter motor mode.
pub fn enter_motor_mode(motor: u8) -> Frame {
    special(motor, 0xFC)
}

/// Exit motor mode.
pub fn exit_motor_mode(motor: u8) -> Frame {
    special(motor, 0xFD)
}

/// Set the present position as zero.
pub fn set_zero(motor: u8) -> Frame {
    special(motor, 0xFE)
}

fn special(motor: u8, last: u8) -> Frame {
    let mut d = [0u8; 8];
    d[..7].copy_from_slice(&SPECIAL);
    d[7] = last;
    Frame::new(motor as u16, &d)
}

/// Which special command a frame is, if any (0xFC, 0xFD, 0xFE).
pub fn special_of(f: &Frame) -> Option<u8> {
    (f.len == 8 && f.data[..7] == SPECIAL && (0xFC..=0xFE).contains(&f.data[7])).then_some(f.data[7])
}

/// A command frame.
pub fn command(motor: u8, c: &Command, r: &Ranges) -> Frame {
    let p = to_uint(c.p_rad, -r.p_max_rad, r.p_max_rad, 16);
    let v = to_uint(c.v_rad_s, -r.v_max_rad_s, r.v_max_rad_s, 12);
    let kp = to_uint(c.kp, 0.0, r.kp_max, 12);
    let kd = to_uint(c.kd, 0.0, r.kd_max, 12);
    let t = to_uint(c.t_ff, -r.t_max, r.t_max, 12);
    Frame::new(
        motor as u16,
        &[
            (p >> 8) as u8,
            p as u8,
            (v >> 4) as u8,
            (((v & 0xF) << 4) | (kp >> 8)) as u8,
            kp as u8,
            (kd >> 4) as u8,
            (((kd & 0xF) << 4) | (t >> 8)) as u8,
            t as u8,
        ],
    )
}

/// Decodes a command frame (the emulator's side).
pub fn parse_command(f: &Frame, r: &Ranges) -> Option<Command> {
    if f.len != 8 || special_of(f).is_some() {
        return None;
    }
    let d = f.data.map(u32::from);
    Some(Command {
        p_rad: to_float((d[0] << 8) | d[1], -r.p_max_rad, r.p_max_rad, 16),
        v_rad_s: to_float((d[2] << 4) | (d[3] >> 4), -r.v_max_rad_s, r.v_max_rad_s, 12),
        kp: to_float(((d[3] & 0xF) << 8) | d[4], 0.0, r.kp_max, 12),
        kd: to_float((d[5] << 4) | (d[6] >> 4), 0.0, r.kd_max, 12),
        t_ff: to_float(((d[6] & 0xF) << 8) | d[7], -r.t_max, r.t_max, 12),
    })
}

/// A reply frame (the emulator's side), sent to `master`.
pub fn reply(master: u16, rep: &Reply, r: &Ranges) -> Frame {
    let p = to_uint(rep.p_rad, -r.p_max_rad, r.p_max_rad, 16);
    let v = to_uint(rep.v_rad_s, -r.v_max_rad_s, r.v_max_rad_s, 12);
    let i = to_uint(rep.current, -r.t_max, r.t_max, 12);
    Frame::new(
        master,
        &[rep.motor, (p >> 8) as u8, p as u8, (v >> 4) as u8, (((v & 0xF) << 4) | (i >> 8)) as u8, i as u8],
    )
}

/// Decodes a reply frame sent to `master`.
pub fn parse_reply(master: u16, f: &Frame, r: &Ranges) -> Option<Reply> {
    if f.id != master || f.len != 6 {
        return None;
    }
    let d = f.data.map(u32::from);
    Some(Reply {
        motor: f.data[0],
        p_rad: to_float((d[1] << 8) | d[2], -r.p_max_rad, r.p_max_rad, 16),
        v_rad_s: to_float((d[3] << 4) | (d[4] >> 4), -r.v_max_rad_s, r.v_max_rad_s, 12),
        current: to_float(((d[4] & 0xF) << 8) | d[5], -r.t_max, r.t_max, 12),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const AK80: Ranges = Ranges { p_max_rad: 12.5, v_max_rad_s: 65.0, kp_max: 500.0, kd_max: 5.0, t_max: 18.0 };

    // Worked by hand from the packing rule: u = trunc((x - min) * (2^bits - 1) / (max - min)).
    #[test]
    fn a_zero_command_packs_to_the_middle_of_every_range() {
        // p: 12.5 * 65535 / 25 = 32767.5 -> 0x7FFF; v: 65 * 4095 / 130 = 2047.5 -> 0x7FF;
        // kp, kd 0 -> 0; t: 18 * 4095 / 36 = 2047.5 -> 0x7FF.
        let c = Command { p_rad: 0.0, v_rad_s: 0.0, kp: 0.0, kd: 0.0, t_ff: 0.0 };
        assert_eq!(command(1, &c, &AK80).bytes(), &[0x7F, 0xFF, 0x7F, 0xF0, 0x00, 0x00, 0x07, 0xFF]);
    }

    #[test]
    fn range_ends_pack_to_all_ones_and_zeros() {
        // p = +12.5 -> 0xFFFF; v = -65 -> 0; kp = 500 -> 0xFFF; kd = 2.5 -> 4095/2 = 2047.5
        // -> 0x7FF; t = -18 -> 0. Bytes: FF FF 00 0F FF 7F F0 00.
        let c = Command { p_rad: 12.5, v_rad_s: -65.0, kp: 500.0, kd: 2.5, t_ff: -18.0 };
        let f = command(7, &c, &AK80);
        assert_eq!(f.id, 7);
        assert_eq!(f.bytes(), &[0xFF, 0xFF, 0x00, 0x0F, 0xFF, 0x7F, 0xF0, 0x00]);
        let back = parse_command(&f, &AK80).unwrap();
        assert!((back.kd - 2.5).abs() < 5.0 / 4095.0);
    }

    #[test]
    fn special_commands_and_replies() {
        assert_eq!(enter_motor_mode(3).bytes(), &[0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFC]);
        assert_eq!(exit_motor_mode(3).bytes()[7], 0xFD);
        assert_eq!(set_zero(3).bytes()[7], 0xFE);
        assert_eq!(special_of(&set_zero(3)), Some(0xFE));
        // Reply of motor 2 to master 0: p 0x8000, v 0x800, i 0x7FF.
        let f = Frame::new(0, &[0x02, 0x80, 0x00, 0x80, 0x07, 0xFF]);
        let r = parse_reply(0, &f, &AK80).unwrap();
        assert_eq!(r.motor, 2);
        assert!((r.p_rad - (32768.0 * 25.0 / 65535.0 - 12.5)).abs() < 1e-12);
        assert!((r.v_rad_s - (2048.0 * 130.0 / 4095.0 - 65.0)).abs() < 1e-12);
        assert!((r.current - (2047.0 * 36.0 / 4095.0 - 18.0)).abs() < 1e-12);
        assert_eq!(reply(0, &r, &AK80), f);
    }
}
