//! An emulated Dynamixel Protocol 2.0 bus: servos with their control tables, served on a
//! serial port (one end of a pty pair).

use std::io::{Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use wavecrab_servo::dynamixel::{self, addr, inst, Packet, Parser, Received};

use crate::{probe, Fault, FaultKind, Mechanism};

/// One emulated Dynamixel servo.
#[derive(Clone)]
pub struct EmuServo {
    /// Its ID.
    pub id: u8,
    /// The actuator it is.
    pub leg: usize,
    /// Axis of the leg.
    pub axis: usize,
    table: [u8; 256],
    answers: u64,
    /// When the servo last received an instruction packet (for its Bus Watchdog).
    last_instruction: Option<Instant>,
    /// When its Bus Watchdog tripped.
    tripped_at: Option<Instant>,
}

impl EmuServo {
    /// A servo with a zeroed control table (X series: model 1020 at address 0).
    pub fn new(id: u8, leg: usize, axis: usize) -> Self {
        let mut table = [0u8; 256];
        table[0..2].copy_from_slice(&1020u16.to_le_bytes());
        table[7] = id;
        table[9] = 250; // return delay 500 us, the factory setting
        Self { id, leg, axis, table, answers: 0, last_instruction: None, tripped_at: None }
    }

    /// The Bus Watchdog register (address 98): 0 off, 1-127 on (units of 20 ms), -1 tripped.
    pub fn bus_watchdog(&self) -> i8 {
        self.table[addr::BUS_WATCHDOG as usize] as i8
    }

    /// When the Bus Watchdog tripped (the servo stopped because the master went silent).
    pub fn watchdog_tripped_at(&self) -> Option<Instant> {
        self.tripped_at
    }

    /// Whether a write of `len` bytes at `a` touches a goal value, read-only while the Bus
    /// Watchdog is tripped.
    fn goal_locked(&self, a: u16, len: usize) -> bool {
        let goals = addr::GOAL_PWM..addr::GOAL_POSITION + 4;
        self.bus_watchdog() == -1 && (a < goals.end && a as usize + len > goals.start as usize)
    }

    fn read(&self, a: u16, len: u16) -> Option<&[u8]> {
        let (a, len) = (a as usize, len as usize);
        (a + len <= self.table.len()).then(|| &self.table[a..a + len])
    }

    fn write(&mut self, a: u16, data: &[u8]) -> bool {
        let a = a as usize;
        if a + data.len() > self.table.len() {
            return false;
        }
        self.table[a..a + data.len()].copy_from_slice(data);
        true
    }

    fn i32_at(&self, a: u16) -> i32 {
        let a = a as usize;
        i32::from_le_bytes(self.table[a..a + 4].try_into().expect("4 bytes"))
    }

    /// Torque is on.
    pub fn torque_on(&self) -> bool {
        self.table[addr::TORQUE_ENABLE as usize] != 0
    }

    /// Goal position, counts.
    pub fn goal(&self) -> i32 {
        self.i32_at(addr::GOAL_POSITION)
    }
}

/// An emulated Dynamixel bus: servos answering instruction packets on a byte stream.
pub struct DynamixelBus {
    servos: Vec<EmuServo>,
    faults: Vec<Fault>,
    mech: Box<dyn Mechanism + Send>,
    parser: Parser,
    rx: Received,
    pkt: Packet,
}

impl DynamixelBus {
    /// A bus with `servos` moving `mech`.
    pub fn new(servos: Vec<EmuServo>, mech: Box<dyn Mechanism + Send>, faults: Vec<Fault>) -> Self {
        let mut bus =
            Self { servos, faults, mech, parser: Parser::default(), rx: Received::default(), pkt: Packet::default() };
        bus.sense();
        bus
    }

    fn sense(&mut self) {
        for s in &mut self.servos {
            let p = self.mech.actual(s.leg, s.axis).round() as i32;
            let l = self.mech.load(s.leg, s.axis).round().clamp(-32768.0, 32767.0) as i16;
            s.table[addr::PRESENT_POSITION as usize..addr::PRESENT_POSITION as usize + 4]
                .copy_from_slice(&p.to_le_bytes());
            s.table[addr::PRESENT_CURRENT as usize..addr::PRESENT_CURRENT as usize + 2]
                .copy_from_slice(&l.to_le_bytes());
        }
    }

    /// Feeds bytes from the host; writes the answers to `out`, each after the delay it is to
    /// have (`delays` gets one entry per answer: its byte range end and its delay, us).
    pub fn feed(&mut self, bytes: &[u8], out: &mut Vec<u8>, delays: &mut Vec<(usize, u32)>) {
        for &b in bytes {
            if let Some(Ok(())) = self.parser.push(b, &mut self.rx) {
                probe();
                let rx = self.rx.clone();
                self.handle(&rx, out, delays);
            }
        }
    }

    fn answer(
        &mut self,
        k: usize,
        error: u8,
        data_at: Option<(u16, u16)>,
        out: &mut Vec<u8>,
        delays: &mut Vec<(usize, u32)>,
    ) {
        let n = self.servos[k].answers;
        self.servos[k].answers += 1;
        let id = self.servos[k].id;
        let mut corrupt = false;
        let mut delay = 0;
        for f in &self.faults {
            if f.device == id && f.active(n) {
                match f.kind {
                    FaultKind::DropReply => return,
                    FaultKind::CorruptCrc => corrupt = true,
                    FaultKind::DelayReply(us) => delay = us,
                    FaultKind::DriveFault(_) | FaultKind::HeartbeatLoss => {}
                }
            }
        }
        let mut data = [0u8; 256];
        let mut len = 0;
        if let Some((a, l)) = data_at {
            match self.servos[k].read(a, l) {
                Some(d) => {
                    data[..d.len()].copy_from_slice(d);
                    len = d.len();
                }
                None => {
                    // Data range error.
                    self.pkt.status(id, 4, &[]).expect("fits");
                    out.extend_from_slice(self.pkt.bytes());
                    delays.push((out.len(), delay));
                    return;
                }
            }
        }
        self.pkt.status(id, error, &data[..len]).expect("fits");
        out.extend_from_slice(self.pkt.bytes());
        if corrupt {
            let last = out.len() - 1;
            out[last] ^= 0x5A;
        }
        delays.push((out.len(), delay));
    }

    fn index(&self, id: u8) -> Option<usize> {
        self.servos.iter().position(|s| s.id == id)
    }

    fn handle(&mut self, rx: &Received, out: &mut Vec<u8>, delays: &mut Vec<(usize, u32)>) {
        // Every instruction packet a servo receives feeds its Bus Watchdog.
        let now = Instant::now();
        for s in &mut self.servos {
            if rx.id == dynamixel::BROADCAST_ID || rx.id == s.id {
                s.last_instruction = Some(now);
            }
        }
        let p = rx.params();
        let u16_at = |i: usize| u16::from_le_bytes([p[i], p[i + 1]]);
        match rx.inst {
            inst::PING => {
                if let Some(k) = self.index(rx.id) {
                    let model = self.servos[k].table;
                    self.answer_raw(k, &[model[0], model[1], 45], out, delays);
                }
            }
            inst::READ if p.len() == 4 => {
                if let Some(k) = self.index(rx.id) {
                    self.answer(k, 0, Some((u16_at(0), u16_at(2))), out, delays);
                }
            }
            inst::WRITE if p.len() >= 2 => {
                if let Some(k) = self.index(rx.id) {
                    let ok =
                        !self.servos[k].goal_locked(u16_at(0), p.len() - 2) && self.servos[k].write(u16_at(0), &p[2..]);
                    if ok && u16_at(0) == addr::BUS_WATCHDOG && p[2] == 0 {
                        self.servos[k].tripped_at = None;
                    }
                    self.after_write(&[k], false);
                    self.answer(k, if ok { 0 } else { 4 }, None, out, delays);
                }
            }
            inst::SYNC_WRITE if p.len() >= 4 => {
                let (a, l) = (u16_at(0), u16_at(2) as usize);
                let mut touched = [0usize; dynamixel::MAX_SERVOS];
                let mut n = 0;
                for chunk in p[4..].chunks_exact(1 + l) {
                    if let Some(k) = self.index(chunk[0]) {
                        if self.servos[k].goal_locked(a, l) {
                            continue;
                        }
                        self.servos[k].write(a, &chunk[1..]);
                        if n < touched.len() {
                            touched[n] = k;
                            n += 1;
                        }
                    }
                }
                self.after_write(&touched[..n], a == addr::GOAL_POSITION);
            }
            inst::SYNC_READ if p.len() >= 4 => {
                let (a, l) = (u16_at(0), u16_at(2));
                for &id in &p[4..] {
                    if let Some(k) = self.index(id) {
                        self.answer(k, 0, Some((a, l)), out, delays);
                    }
                }
            }
            inst::BULK_READ => {
                for item in p.chunks_exact(5) {
                    if let Some(k) = self.index(item[0]) {
                        let a = u16::from_le_bytes([item[1], item[2]]);
                        let l = u16::from_le_bytes([item[3], item[4]]);
                        self.answer(k, 0, Some((a, l)), out, delays);
                    }
                }
            }
            _ => {}
        }
    }

    fn answer_raw(&mut self, k: usize, data: &[u8], out: &mut Vec<u8>, delays: &mut Vec<(usize, u32)>) {
        self.servos[k].answers += 1;
        self.pkt.status(self.servos[k].id, 0, data).expect("fits");
        out.extend_from_slice(self.pkt.bytes());
        delays.push((out.len(), 0));
    }

    fn after_write(&mut self, touched: &[usize], cycle: bool) {
        for &k in touched {
            let s = &self.servos[k];
            if s.torque_on() {
                self.mech.command(s.leg, s.axis, s.goal() as f64);
            }
        }
        if cycle {
            // A sync write of the goals is one control cycle.
            self.mech.advance();
        }
        self.sense();
    }

    /// Trips the Bus Watchdog of every servo with torque on whose master has been silent
    /// for longer than its watchdog time: the servo stops where it is (its goal becomes its
    /// present position) and the register reads -1 until the master writes 0.
    pub fn check_watchdogs(&mut self, now: Instant) {
        for k in 0..self.servos.len() {
            let s = &self.servos[k];
            let units = s.bus_watchdog();
            let Some(last) = s.last_instruction else { continue };
            if units <= 0 || !s.torque_on() || now.duration_since(last) <= Duration::from_millis(20 * units as u64) {
                continue;
            }
            let (leg, axis) = (s.leg, s.axis);
            let here = self.mech.actual(leg, axis).round() as i32;
            let s = &mut self.servos[k];
            s.table[addr::BUS_WATCHDOG as usize] = 0xFF;
            s.tripped_at = Some(now);
            s.write(addr::GOAL_POSITION, &here.to_le_bytes());
            self.mech.command(leg, axis, here as f64);
        }
    }

    /// The servos, with their control tables.
    pub fn servos(&self) -> &[EmuServo] {
        &self.servos
    }

    /// Serves the bus on `port` (the far end of the host's serial port) until `stop`, and
    /// gives the bus back (its servos' state as it ended). The Bus Watchdog is checked at
    /// every read of the port (the port's read timeout is its resolution).
    pub fn serve<P: Read + Write>(mut self, mut port: P, stop: Arc<AtomicBool>) -> Self {
        let mut buf = [0u8; 4096];
        let mut out = Vec::with_capacity(8192);
        let mut delays = Vec::with_capacity(64);
        while !stop.load(Ordering::Relaxed) {
            self.check_watchdogs(Instant::now());
            match port.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => {
                    out.clear();
                    delays.clear();
                    self.feed(&buf[..n], &mut out, &mut delays);
                    let mut from = 0;
                    for &(end, delay_us) in &delays {
                        if delay_us > 0 {
                            std::thread::sleep(Duration::from_micros(delay_us as u64));
                        }
                        if port.write_all(&out[from..end]).is_err() {
                            return self;
                        }
                        from = end;
                    }
                    let _ = port.flush();
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut || e.kind() == std::io::ErrorKind::Interrupted => {}
                // A non-blocking port with nothing to read.
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(1)),
                // A pty with no master at its other end (it has not opened the port yet, or
                // it died): the servos stay powered and wait, as on a real bus.
                Err(e) if e.raw_os_error() == Some(libc::EIO) => std::thread::sleep(Duration::from_millis(5)),
                Err(_) => break,
            }
        }
        self
    }
}
