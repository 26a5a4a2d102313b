//! An emulated CiA 402 drive on a CAN bus: SDO server, NMT, SYNC-driven PDOs, heartbeat and
//! EMCY.

use wavecrab_servo::can::{CanDevice, Frame, Outbox};
use wavecrab_servo::canopen::{self, cob, nmt, nmt_state, od, DriveState, SdoReply};

use crate::{probe, Actuator, Fault, FaultKind};

/// An emulated CiA 402 drive in cyclic synchronous position.
pub struct Cia402Drive {
    node: u8,
    actuator: Actuator,
    faults: Vec<Fault>,
    nmt: u8,
    state: DriveState,
    last_cw: u16,
    mode: u8,
    heartbeat_ms: u16,
    period_ms: f64,
    since_heartbeat_ms: f64,
    syncs: u64,
    od: Vec<(u16, u8, u32)>,
    booted: bool,
    /// Heartbeat consumer (0x1016 sub 1): the producer's node and its time, ms (0: off).
    consumer: (u8, u16),
    /// Abort connection option code (0x6007); 1 (fault) until written, as CiA 402 defaults.
    abort_option: u32,
    /// When the watched producer's last heartbeat came (monitoring starts at the first).
    producer_seen: Option<std::time::Instant>,
    /// Heartbeats by its own clock (when the last went), not by SYNCs.
    own_clock: Option<Option<std::time::Instant>>,
    /// When the producer's loss was acted on (until its heartbeat comes back).
    producer_lost: Option<std::time::Instant>,
}

impl Cia402Drive {
    /// Drive `node` moving `actuator`; SYNCs come every `period_s`.
    pub fn new(node: u8, actuator: Actuator, period_s: f64, faults: Vec<Fault>) -> Self {
        Self {
            node,
            actuator,
            faults,
            nmt: nmt_state::PRE_OPERATIONAL,
            state: DriveState::SwitchOnDisabled,
            last_cw: 0,
            mode: 0,
            heartbeat_ms: 0,
            period_ms: period_s * 1e3,
            since_heartbeat_ms: 0.0,
            syncs: 0,
            od: Vec::new(),
            booted: false,
            consumer: (0, 0),
            abort_option: 1,
            producer_seen: None,
            producer_lost: None,
            own_clock: None,
        }
    }

    /// The drive with its heartbeat produced by its own clock, every `heartbeat_ms` of wall
    /// time, as a real drive does (by default it counts SYNC periods: a drive of an emulated
    /// bus follows simulated time). For drives outside the bridge.
    pub fn with_own_clock(mut self) -> Self {
        self.own_clock = Some(None);
        self
    }

    /// The drive's node ID.
    pub fn node(&self) -> u8 {
        self.node
    }

    /// Its CiA 402 state.
    pub fn state(&self) -> DriveState {
        self.state
    }

    /// When it last saw the heartbeat of the producer it consumes (0x1016), if it watches one.
    pub fn producer_seen(&self) -> Option<std::time::Instant> {
        self.producer_seen
    }

    /// When it acted on the loss of the producer it consumes (its abort-connection option,
    /// 0x6007), if it has.
    pub fn producer_lost(&self) -> Option<std::time::Instant> {
        self.producer_lost
    }

    fn silent(&self) -> bool {
        self.faults.iter().any(|f| f.device == self.node && f.kind == FaultKind::HeartbeatLoss && f.active(self.syncs))
    }

    fn position(&self) -> i32 {
        self.actuator.actual().round() as i32
    }

    fn on_controlword(&mut self, cw: u16) {
        use canopen::controlword as c;
        let rising_reset = cw & 0x80 != 0 && self.last_cw & 0x80 == 0;
        self.last_cw = cw;
        self.state = match self.state {
            DriveState::Fault if rising_reset => DriveState::SwitchOnDisabled,
            DriveState::Fault | DriveState::FaultReactionActive => self.state,
            s => match cw & 0x8F {
                x if x & 0x02 == 0 => DriveState::SwitchOnDisabled, // disable voltage
                // Quick stop: from "operation enabled" the drive stops and stays in "quick
                // stop active" (quick-stop option code 6, 0x605A), holding with power on;
                // from the other states it goes to "switch on disabled".
                x if x & 0x07 == 0x02 && matches!(s, DriveState::OperationEnabled | DriveState::QuickStopActive) => {
                    DriveState::QuickStopActive
                }
                x if x & 0x07 == 0x02 => DriveState::SwitchOnDisabled,
                x if x & 0x0F == c::SHUTDOWN => DriveState::ReadyToSwitchOn,
                x if x & 0x0F == c::SWITCH_ON && s != DriveState::SwitchOnDisabled => DriveState::SwitchedOn,
                x if x & 0x0F == c::ENABLE_OPERATION
                    && matches!(
                        s,
                        DriveState::SwitchedOn | DriveState::OperationEnabled | DriveState::QuickStopActive
                    ) =>
                {
                    DriveState::OperationEnabled
                }
                _ => s,
            },
        };
    }

    fn sdo(&mut self, f: &Frame, out: &mut Outbox) {
        let d = f.data;
        let index = u16::from_le_bytes([d[1], d[2]]);
        let sub = d[3];
        let value = u32::from_le_bytes([d[4], d[5], d[6], d[7]]);
        let reply = match d[0] & 0xE0 {
            0x20 => {
                match index {
                    od::PRODUCER_HEARTBEAT => self.heartbeat_ms = value as u16,
                    od::CONSUMER_HEARTBEAT if sub == 1 => self.consumer = ((value >> 16) as u8 & 0x7F, value as u16),
                    od::ABORT_CONNECTION => self.abort_option = value & 0xFFFF,
                    od::MODES_OF_OPERATION => self.mode = value as u8,
                    od::CONTROLWORD => self.on_controlword(value as u16),
                    _ => {}
                }
                match self.od.iter_mut().find(|e| e.0 == index && e.1 == sub) {
                    Some(e) => e.2 = value,
                    None => self.od.push((index, sub, value)),
                }
                SdoReply::Written { index, sub }
            }
            0x40 => {
                let value = match index {
                    od::STATUSWORD => Some(self.state.statusword() as u32),
                    od::POSITION_ACTUAL => Some(self.position() as u32),
                    od::MODES_DISPLAY => Some(self.mode as u32),
                    _ => self.od.iter().find(|e| e.0 == index && e.1 == sub).map(|e| e.2),
                };
                match value {
                    Some(value) => SdoReply::Read { index, sub, value },
                    None => SdoReply::Abort { index, sub, code: 0x0602_0000 },
                }
            }
            _ => SdoReply::Abort { index, sub, code: 0x0504_0001 },
        };
        out.send(canopen::sdo_answer(self.node, reply));
    }

    fn on_sync(&mut self, out: &mut Outbox) {
        let n = self.syncs;
        self.syncs += 1;
        let mut late = false;
        let mut drop = false;
        for f in &self.faults {
            if f.device != self.node || !f.active(n) {
                continue;
            }
            match f.kind {
                FaultKind::DriveFault(code) if n == f.after && self.state != DriveState::Fault => {
                    self.state = DriveState::Fault;
                    out.send(canopen::Emcy { node: self.node, code, register: 0x81, vendor: [0; 5] }.frame());
                }
                FaultKind::DelayReply(_) => late = true,
                FaultKind::DropReply => drop = true,
                _ => {}
            }
        }
        // The targets of this cycle were taken with their RPDOs; the mechanism moves once
        // per cycle, at the first SYNC of every bus.
        self.actuator.advance();
        if self.nmt == nmt_state::OPERATIONAL && !drop {
            let t = canopen::Tpdo1 {
                statusword: self.state.statusword(),
                position: self.actuator.actual().round() as i32,
                torque: self.actuator.load().round().clamp(-32768.0, 32767.0) as i16,
            };
            let f = canopen::tpdo1(self.node, t);
            if late {
                out.send_late(1, f);
            } else {
                out.send(f);
            }
        }
        if self.heartbeat_ms > 0 && !self.silent() && self.own_clock.is_none() {
            self.since_heartbeat_ms += self.period_ms;
            if self.since_heartbeat_ms >= self.heartbeat_ms as f64 {
                self.since_heartbeat_ms = 0.0;
                out.send(canopen::heartbeat(self.node, self.nmt));
            }
        }
    }
}

impl CanDevice for Cia402Drive {
    /// The heartbeat consumer (CiA 301): once the producer has been heard, no heartbeat for
    /// the consumer time is a heartbeat event: an EMCY (0x8130, heartbeat error) and the
    /// abort connection option's reaction (CiA 402, 0x6007).
    fn poll(&mut self, now: std::time::Instant, out: &mut Outbox) {
        let silent = self.silent();
        if let (Some(last), true) = (&mut self.own_clock, self.heartbeat_ms > 0 && !silent) {
            if last.is_none_or(|t| now.duration_since(t).as_millis() >= self.heartbeat_ms as u128) {
                *last = Some(now);
                out.send(canopen::heartbeat(self.node, self.nmt));
            }
        }
        let (_, time_ms) = self.consumer;
        let Some(seen) = self.producer_seen else { return };
        if time_ms == 0 || self.producer_lost.is_some() || now.duration_since(seen).as_millis() <= time_ms as u128 {
            return;
        }
        self.producer_lost = Some(now);
        out.send(canopen::Emcy { node: self.node, code: 0x8130, register: 0x11, vendor: [0; 5] }.frame());
        self.state = match (self.abort_option, self.state) {
            (1, _) => DriveState::Fault,
            (2, _) => DriveState::SwitchOnDisabled,
            (3, DriveState::OperationEnabled) => DriveState::QuickStopActive,
            (3, s) if s != DriveState::Fault => DriveState::SwitchOnDisabled,
            (_, s) => s,
        };
        // The mechanism stays where it is: the drive holds (quick stop) or lets go.
    }

    fn on_frame(&mut self, f: &Frame, out: &mut Outbox) {
        probe();
        let (producer, time_ms) = self.consumer;
        if time_ms > 0 && f.id == cob::HEARTBEAT + producer as u16 {
            self.producer_seen = Some(std::time::Instant::now());
            self.producer_lost = None;
        }
        if !self.booted {
            self.booted = true;
            out.send(canopen::heartbeat(self.node, nmt_state::BOOT_UP));
        }
        if f.id == cob::NMT && f.len == 2 && (f.data[1] == 0 || f.data[1] == self.node) {
            self.nmt = match f.data[0] {
                nmt::START => nmt_state::OPERATIONAL,
                nmt::STOP => nmt_state::STOPPED,
                nmt::PRE_OPERATIONAL => nmt_state::PRE_OPERATIONAL,
                _ => self.nmt,
            };
        } else if f.id == cob::SYNC && f.len == 0 {
            self.on_sync(out);
        } else if f.id == cob::SDO_RX + self.node as u16 && f.len == 8 {
            self.sdo(f, out);
        } else if let Some((cw, target)) = canopen::parse_rpdo1(self.node, f) {
            if self.nmt == nmt_state::OPERATIONAL {
                self.on_controlword(cw);
                // Cyclic synchronous position: the target is followed from the next SYNC.
                if self.state == DriveState::OperationEnabled && self.mode == od::MODE_CSP {
                    self.actuator.command(target as f64);
                }
            }
        }
    }
}
