//! The Dynamixel Protocol 2.0 bus master: one instruction and one status packet at a time.

use std::io::{Read, Write};
use std::time::{Duration, Instant};

use wavecrab_gait::MAX_LEGS;

use super::{bus_err, Axes, BusMaster, BusState, Failure, SafeState, Slot};
use crate::dynamixel::{self, addr, Packet, PacketError, Parser, Received};
use crate::hardware::Bus;
use crate::kinematics::AXES;

/// Tries of an unanswered bring-up or shutdown instruction ([`DxlBus::transact`]).
const SETUP_TRIES: usize = 3;

/// A Dynamixel bus.
pub struct DxlBus {
    bus: BusState,
    port: serialport::TTYPort,
    ids: Vec<u8>,
    goals: Vec<i32>,
    got: Vec<bool>,
    pkt: Packet,
    parser: Parser,
    rx: Received,
    inbuf: [u8; 512],
    in_pos: usize,
    in_len: usize,
    /// The last cycle had failures: answers may still be on their way.
    unsettled: bool,
    timeout: Duration,
    max_failures: u32,
    /// Bus Watchdog, units of 20 ms, and whether it is set (at the first cycle).
    watchdog_units: u8,
    armed: bool,
    /// How long one cycle may take, waits, retries and the drain of late answers included
    /// (the control period less a margin); none on an emulated bus (it follows simulated
    /// time).
    cycle_budget: Option<Duration>,
}

impl DxlBus {
    /// A master for the servos in `slots` on `port`, answering within `timeout`, each
    /// cycle ending within `cycle_budget`.
    pub fn open(
        b: &Bus,
        slots: Vec<Slot>,
        port: serialport::TTYPort,
        timeout: Duration,
        cycle_budget: Option<Duration>,
    ) -> Self {
        let watchdog_ms = match b.link {
            crate::hardware::Link::Dynamixel { watchdog_ms, .. } => watchdog_ms,
            _ => 100,
        };
        let n = slots.len();
        Self {
            bus: BusState::new(&b.name, slots.clone()),
            port,
            ids: slots.iter().map(|s| s.id).collect(),
            goals: vec![0; n],
            got: vec![false; n],
            pkt: Packet::default(),
            parser: Parser::default(),
            rx: Received::default(),
            inbuf: [0; 512],
            in_pos: 0,
            in_len: 0,
            unsettled: false,
            timeout,
            max_failures: b.max_failures,
            watchdog_units: (watchdog_ms / 20).clamp(1, 127) as u8,
            // An emulated bus lives and dies with the bridge (and in lockstep its cycles
            // follow simulated time, not the wall clock): its servos are not told to watch.
            armed: b.emulate,
            cycle_budget,
        }
    }

    fn send(&mut self) -> std::io::Result<()> {
        self.port.write_all(self.pkt.bytes())
    }

    /// Waits until bytes can be read or `deadline` passes.
    fn readable_before(&self, deadline: Instant) -> bool {
        use std::os::fd::AsRawFd;
        crate::serial::readable_before(self.port.as_raw_fd(), deadline)
    }

    /// The next byte from the port, waiting until `deadline` for one. Bytes read past a
    /// packet stay for the next reader (a late answer is counted, never dropped unseen).
    fn next_byte(&mut self, deadline: Instant) -> Option<u8> {
        if self.in_pos == self.in_len {
            if !self.readable_before(deadline) {
                return None;
            }
            match self.port.read(&mut self.inbuf) {
                Ok(n) if n > 0 => {
                    self.in_len = n;
                    self.in_pos = 0;
                }
                _ => return None,
            }
        }
        let b = self.inbuf[self.in_pos];
        self.in_pos += 1;
        Some(b)
    }

    /// Counts a status packet no one waits for (a late answer).
    fn count_late(&mut self) {
        if let Some(k) = self.ids.iter().position(|&i| i == self.rx.id) {
            self.bus.stats[k].late += 1;
        }
    }

    /// One instruction to one servo and its status packet. The instructions sent this way
    /// (bring-up and shutdown) are idempotent, so one that is not answered is sent again, up
    /// to [`SETUP_TRIES`] times in all: a lost or very late status packet (line noise, a USB
    /// adapter's latency spike, a loaded host) does not fail a bring-up. The bus is drained
    /// before each repeat, so that a late answer is counted, not taken for the repeat's.
    fn transact(&mut self, id: u8) -> Result<(), String> {
        for attempt in 0..SETUP_TRIES {
            if attempt > 0 {
                self.unsettled = true;
                self.drain(None);
            }
            self.parser.reset();
            self.send().map_err(|e| bus_err(&self.bus.name, e))?;
            let deadline = Instant::now() + (self.timeout * 4).max(super::SETUP_WAIT);
            while let Some(b) = self.next_byte(deadline) {
                match self.parser.push(b, &mut self.rx) {
                    Some(Ok(())) if self.rx.id == id => {
                        return match self.rx.error() & dynamixel::status_error::NUMBER {
                            0 => Ok(()),
                            e => Err(bus_err(&self.bus.name, format!("servo {id} answers with error {e}"))),
                        }
                    }
                    Some(Err(e)) => return Err(bus_err(&self.bus.name, format!("servo {id}: {e}"))),
                    _ => {}
                }
            }
        }
        Err(bus_err(&self.bus.name, format!("servo {id} does not answer ({SETUP_TRIES} tries)")))
    }

    fn bring_up_servos(&mut self, present: &mut [[f64; AXES]; MAX_LEGS]) -> Result<(), String> {
        let slots = self.bus.slots.clone();
        for s in &slots {
            self.pkt.ping(s.id);
            self.transact(s.id)?;
            // A watchdog tripped by an earlier master (it died) makes the goals read-only:
            // clear it before anything else (buses whose servos watch the master).
            if !self.armed {
                self.pkt.write(s.id, addr::BUS_WATCHDOG, &[0]).expect("fits");
                self.transact(s.id)?;
            }
            self.pkt.write(s.id, addr::TORQUE_ENABLE, &[0]).expect("fits");
            self.transact(s.id)?;
            self.pkt.write(s.id, addr::OPERATING_MODE, &[addr::MODE_EXTENDED_POSITION]).expect("fits");
            self.transact(s.id)?;
            self.pkt.write(s.id, addr::RETURN_DELAY_TIME, &[0]).expect("fits");
            self.transact(s.id)?;
            self.pkt.read(s.id, addr::PRESENT_POSITION, 4);
            self.transact(s.id)?;
            let d = self.rx.data();
            if d.len() != 4 {
                return Err(bus_err(&self.bus.name, format!("servo {}: short present position", s.id)));
            }
            let p = i32::from_le_bytes([d[0], d[1], d[2], d[3]]);
            present[s.leg][s.axis] = p as f64;
            // Hold where it is, then torque on.
            self.pkt.write(s.id, addr::GOAL_POSITION, &p.to_le_bytes()).expect("fits");
            self.transact(s.id)?;
            self.pkt.write(s.id, addr::TORQUE_ENABLE, &[1]).expect("fits");
            self.transact(s.id)?;
        }
        Ok(())
    }

    /// Reads any stale bytes (late answers of the last cycle) and counts them. After a
    /// cycle with failures, answers may still be on their way (a servo that answers late
    /// delays the ones after it): it waits until the bus has been quiet for a timeout, so
    /// that a late answer is never taken for this cycle's.
    /// Within `until` at the latest: a bus that keeps chattering never holds the cycle.
    fn drain(&mut self, until: Option<Instant>) {
        self.parser.reset();
        let quiet = if self.unsettled { self.timeout } else { Duration::ZERO };
        let cap = |t: Instant| until.map_or(t, |u| t.min(u));
        while let Some(b) = self.next_byte(cap(Instant::now() + quiet)) {
            if let Some(Ok(())) = self.parser.push(b, &mut self.rx) {
                self.count_late();
            }
        }
        self.unsettled = false;
        self.parser.reset();
    }

    fn store(&mut self, k: usize, present: &mut [[f64; AXES]; MAX_LEGS], load: &mut [[f64; AXES]; MAX_LEGS]) -> bool {
        let d = self.rx.data();
        if self.rx.error() != 0 || d.len() != crate::budget::DYNAMIXEL_READ_LEN {
            self.bus.stats[k].status_errors += 1;
            return false;
        }
        let s = self.bus.slots[k];
        load[s.leg][s.axis] = i16::from_le_bytes([d[0], d[1]]) as f64;
        present[s.leg][s.axis] = i32::from_le_bytes([d[6], d[7], d[8], d[9]]) as f64;
        true
    }

    /// One cycle: sync write of the goals, sync read of the present state.
    fn cycle(
        &mut self,
        targets: &[[f64; AXES]; MAX_LEGS],
        present: &mut [[f64; AXES]; MAX_LEGS],
        load: &mut [[f64; AXES]; MAX_LEGS],
    ) -> Result<(), Failure> {
        // The cycle's deadline bounds every wait below: the drain gets a quarter of the
        // budget, the answers and the retries what is left.
        let start = Instant::now();
        let end = self.cycle_budget.map(|b| start + b);
        let cap = |t: Instant| end.map_or(t, |e| t.min(e));
        self.drain(self.cycle_budget.map(|b| start + b / 4));
        if !self.armed {
            // From the first cycle on, the servos watch the master: without an instruction
            // packet for the watchdog time each stops where it is (the master died, the
            // cable broke). Armed here, not at bring-up, so that the process's start-up
            // between the two never trips it. One sync write (no answers), so that arming
            // costs the cycle one packet's time.
            self.pkt.sync_write_u8(addr::BUS_WATCHDOG, &self.ids, self.watchdog_units).expect("fits");
            if let Err(e) = self.send() {
                self.bus.link_error = Some(format!("cannot set the Bus Watchdog: {e}"));
                return Err(Failure::Link);
            }
            self.armed = true;
        }
        for (k, s) in self.bus.slots.iter().enumerate() {
            self.goals[k] = targets[s.leg][s.axis].round() as i32;
        }
        self.pkt.sync_write_i32(addr::GOAL_POSITION, &self.ids, &self.goals).expect("fits");
        if let Err(e) = self.send() {
            self.bus.link_error = Some(format!("the serial port refused a write: {e}"));
            return Err(Failure::Link);
        }
        self.pkt.sync_read(addr::PRESENT_CURRENT, crate::budget::DYNAMIXEL_READ_LEN as u16, &self.ids).expect("fits");
        if let Err(e) = self.send() {
            self.bus.link_error = Some(format!("the serial port refused a write: {e}"));
            return Err(Failure::Link);
        }
        self.got.iter_mut().for_each(|g| *g = false);
        let mut next = 0;
        let deadline = cap(Instant::now() + self.timeout);
        while next < self.ids.len() {
            let Some(b) = self.next_byte(deadline) else {
                break;
            };
            match self.parser.push(b, &mut self.rx) {
                None => {}
                Some(Ok(())) => match self.ids[next..].iter().position(|&i| i == self.rx.id) {
                    Some(off) => {
                        // Servos answer in order: the ones skipped did not answer.
                        for k in next..next + off {
                            self.bus.stats[k].no_reply += 1;
                        }
                        let k = next + off;
                        self.got[k] = self.store(k, present, load);
                        next = k + 1;
                    }
                    None => self.count_late(),
                },
                // A reply that did not check out belongs to the servo next in order.
                Some(Err(PacketError::BadCrc)) => {
                    self.bus.stats[next].bad_crc += 1;
                    next += 1;
                }
                Some(Err(_)) => {
                    self.bus.stats[next].short += 1;
                    next += 1;
                }
            }
        }
        if next < self.ids.len() {
            if self.parser.in_packet() {
                self.bus.stats[next].short += 1;
                next += 1;
            }
            for k in next..self.ids.len() {
                self.bus.stats[k].no_reply += 1;
            }
        }
        self.parser.reset();
        // One retry, by a read of its own, for each servo that failed.
        for k in 0..self.ids.len() {
            if self.got[k] {
                self.bus.stats[k].in_a_row = 0;
                continue;
            }
            self.unsettled = true;
            let id = self.ids[k];
            // No time left in the cycle: no retry, the failure stands.
            let ok = end.is_none_or(|e| Instant::now() < e) && {
                self.pkt.read(id, addr::PRESENT_CURRENT, crate::budget::DYNAMIXEL_READ_LEN as u16);
                self.send().is_ok() && self.read_one(id, k, present, load, cap(Instant::now() + self.timeout))
            };
            if ok {
                self.bus.stats[k].in_a_row = 0;
            } else {
                self.bus.stats[k].in_a_row += 1;
                if self.bus.stats[k].in_a_row >= self.max_failures {
                    return Err(Failure::InARow(k));
                }
            }
        }
        Ok(())
    }

    fn read_one(
        &mut self,
        id: u8,
        k: usize,
        present: &mut [[f64; AXES]; MAX_LEGS],
        load: &mut [[f64; AXES]; MAX_LEGS],
        deadline: Instant,
    ) -> bool {
        self.parser.reset();
        while let Some(b) = self.next_byte(deadline) {
            match self.parser.push(b, &mut self.rx) {
                Some(Ok(())) if self.rx.id == id => {
                    self.parser.reset();
                    return self.store(k, present, load);
                }
                Some(Ok(())) => self.count_late(),
                Some(Err(PacketError::BadCrc)) => {
                    self.bus.stats[k].bad_crc += 1;
                    self.parser.reset();
                    return false;
                }
                Some(Err(_)) => {
                    self.bus.stats[k].short += 1;
                    self.parser.reset();
                    return false;
                }
                None => {}
            }
        }
        self.bus.stats[k].no_reply += 1;
        self.parser.reset();
        false
    }
}

impl BusMaster for DxlBus {
    fn state(&self) -> &BusState {
        &self.bus
    }
    fn bring_up(&mut self, present: &mut Axes) -> Result<(), String> {
        self.bring_up_servos(present)
    }
    fn command(&mut self, targets: &Axes, present: &mut Axes, load: &mut Axes) -> Result<(), Failure> {
        self.cycle(targets, present, load)
    }
    fn stop(&mut self, state: SafeState, hold: &Axes) -> Result<(), String> {
        self.drain(Some(Instant::now() + self.timeout * 4));
        let slots = self.bus.slots.clone();
        for s in &slots {
            match state {
                // Torque stays on at the held goal; an armed Bus Watchdog then trips and
                // the servo stops there.
                SafeState::Hold => {
                    let goal = hold[s.leg][s.axis].round() as i32;
                    self.pkt.write(s.id, addr::GOAL_POSITION, &goal.to_le_bytes()).expect("fits");
                }
                SafeState::TorqueOff | SafeState::QuickStop => {
                    self.pkt.write(s.id, addr::TORQUE_ENABLE, &[0]).expect("fits");
                }
            }
            self.transact(s.id)?;
        }
        Ok(())
    }
}
