//! The CAN bus master: CiA 402 drives (SDO set-up, NMT, SYNC and PDOs) or MIT motors.

use std::time::{Duration, Instant};

use wavecrab_gait::MAX_LEGS;

use super::{bus_err, Axes, BusMaster, BusState, Failure, SafeState, Slot};
use crate::can::{CanTransport, Frame};
use crate::canopen::{self, DriveState, SdoReply};
use crate::hardware::{Bus, Link};
use crate::kinematics::AXES;
use crate::mit;

/// A CAN bus (CiA 402 drives or MIT motors).
pub struct CanBus {
    bus: BusState,
    t: Box<dyn CanTransport>,
    kind: CanKind,
    timeout: Duration,
    max_failures: u32,
    got: Vec<bool>,
}

enum CanKind {
    Canopen {
        state: Vec<DriveState>,
        /// Cycles since each drive's last heartbeat.
        since_heartbeat: Vec<u32>,
        /// When each drive's last heartbeat came: on a real bus a drive is lost by the clock
        /// (a holding bridge cycles every 20 ms, not at loop-hz); an emulated one follows
        /// simulated time, so there it is lost by cycles.
        heartbeat_at: Vec<Option<Instant>>,
        heartbeat_timeout: Duration,
        /// Cycles each drive has not been in "operation enabled".
        not_enabled: Vec<u32>,
        timeout_cycles: u32,
        heartbeat_ms: u16,
        /// The master's heartbeat: its node, the drives' consumer time (ms; 0 on an emulated
        /// bus, whose drives live and die with the bridge and follow simulated time), and
        /// the cycles between two of its heartbeats and since the last one.
        master_node: u8,
        watch_ms: u16,
        heartbeat_every: u32,
        since_own_heartbeat: u32,
        /// When the last one was sent: on a bus whose drives watch it, it is clocked by
        /// time, not by cycles (a holding bridge cycles every 20 ms, not at loop-hz).
        own_heartbeat_at: Option<Instant>,
    },
    Mit {
        master: u16,
        ranges: mit::Ranges,
        kp: f64,
        kd: f64,
    },
}

impl CanBus {
    /// A master for the drives or motors in `slots` on transport `t`.
    pub fn open(b: &Bus, slots: Vec<Slot>, t: Box<dyn CanTransport>, loop_hz: f64) -> Result<Self, String> {
        let n = slots.len();
        let kind = match &b.link {
            Link::Canopen { heartbeat_timeout_ms, heartbeat_ms, master_node, .. } => CanKind::Canopen {
                heartbeat_ms: *heartbeat_ms,
                master_node: *master_node,
                watch_ms: if b.emulate { 0 } else { (*heartbeat_timeout_ms).min(u16::MAX as u32) as u16 },
                heartbeat_every: ((*heartbeat_ms as f64 * 1e-3 * loop_hz).round() as u32).max(1),
                since_own_heartbeat: u32::MAX,
                own_heartbeat_at: None,
                state: vec![DriveState::NotReadyToSwitchOn; n],
                since_heartbeat: vec![0; n],
                heartbeat_at: vec![None; n],
                heartbeat_timeout: Duration::from_millis(*heartbeat_timeout_ms as u64),
                not_enabled: vec![0; n],
                timeout_cycles: ((*heartbeat_timeout_ms as f64 * 1e-3 * loop_hz).ceil() as u32).max(2),
            },
            Link::Mit { master_id, ranges, kp, kd, .. } => {
                CanKind::Mit { master: *master_id, ranges: *ranges, kp: *kp, kd: *kd }
            }
            Link::Dynamixel { .. } => unreachable!(),
        };
        Ok(Self {
            bus: BusState::new(&b.name, slots.clone()),
            t,
            got: vec![false; n],
            kind,
            timeout: Duration::from_secs_f64(b.timeout_s),
            max_failures: b.max_failures,
        })
    }

    /// Keeps the transport's error for the safe-hold message (allocates once, on the
    /// failure that ends the walk).
    fn link_failed(&mut self, e: crate::can::TransportError) -> Failure {
        if self.bus.link_error.is_none() {
            self.bus.link_error = Some(format!("the CAN interface failed: {e}"));
        }
        Failure::Link
    }

    fn sdo(&mut self, node: u8, f: Frame) -> Result<SdoReply, String> {
        self.t.send(&f).map_err(|e| bus_err(&self.bus.name, e))?;
        let deadline = Instant::now() + (self.timeout * 10).max(super::SETUP_WAIT);
        while Instant::now() < deadline {
            if let Some(g) = self.t.recv(self.timeout).map_err(|e| bus_err(&self.bus.name, e))? {
                if let Some(r) = canopen::parse_sdo(node, &g) {
                    return match r {
                        SdoReply::Abort { index, sub, code } => Err(bus_err(
                            &self.bus.name,
                            format!("drive {node} refused SDO {index:#06x}:{sub}: abort code {code:#010x}"),
                        )),
                        r => Ok(r),
                    };
                }
            }
        }
        Err(bus_err(&self.bus.name, format!("drive {node} does not answer SDO")))
    }

    fn bring_up_drives(&mut self, present: &mut [[f64; AXES]; MAX_LEGS]) -> Result<(), String> {
        let slots = self.bus.slots.clone();
        match &self.kind {
            CanKind::Canopen { .. } => {
                let CanKind::Canopen { heartbeat_ms: hb, master_node, watch_ms, .. } = self.kind else {
                    unreachable!()
                };
                self.t.send(&canopen::nmt(canopen::nmt::PRE_OPERATIONAL, 0)).map_err(|e| bus_err(&self.bus.name, e))?;
                for s in &slots {
                    for (i, sub, v, n) in canopen::bring_up_writes(s.id, hb) {
                        self.sdo(s.id, canopen::sdo_write(s.id, i, sub, v, n))?;
                    }
                    // Each drive watches the master: it consumes the master's heartbeat and
                    // quick stops when it is lost (the bridge died, the cable broke).
                    if watch_ms > 0 {
                        for (i, sub, v, n) in canopen::watch_master_writes(master_node, watch_ms) {
                            self.sdo(s.id, canopen::sdo_write(s.id, i, sub, v, n))?;
                        }
                    }
                    match self.sdo(s.id, canopen::sdo_read(s.id, canopen::od::POSITION_ACTUAL, 0))? {
                        SdoReply::Read { value, .. } => present[s.leg][s.axis] = value as i32 as f64,
                        _ => return Err(bus_err(&self.bus.name, format!("drive {}: no position", s.id))),
                    }
                }
                for s in &slots {
                    self.t.send(&canopen::nmt(canopen::nmt::START, s.id)).map_err(|e| bus_err(&self.bus.name, e))?;
                }
            }
            CanKind::Mit { master, ranges, .. } => {
                let (master, ranges) = (*master, *ranges);
                for s in &slots {
                    self.t.send(&mit::enter_motor_mode(s.id)).map_err(|e| bus_err(&self.bus.name, e))?;
                    let deadline = Instant::now() + (self.timeout * 10).max(super::SETUP_WAIT);
                    let mut found = false;
                    while !found && Instant::now() < deadline {
                        // Up to the deadline, not one bus timeout: a motor (or an emulator a
                        // loaded machine has not scheduled) may answer its first command late.
                        let wait = deadline.saturating_duration_since(Instant::now());
                        match self.t.recv(wait).map_err(|e| bus_err(&self.bus.name, e))? {
                            Some(f) => {
                                if let Some(r) = mit::parse_reply(master, &f, &ranges) {
                                    if r.motor == s.id {
                                        present[s.leg][s.axis] = r.p_rad;
                                        found = true;
                                    }
                                }
                            }
                            None => break,
                        }
                    }
                    if !found {
                        return Err(bus_err(&self.bus.name, format!("motor {} does not answer", s.id)));
                    }
                }
            }
        }
        Ok(())
    }

    /// Handles one received frame outside the expected replies (heartbeat, EMCY, late).
    fn other(&mut self, f: &Frame) {
        let CanKind::Canopen { since_heartbeat, heartbeat_at, .. } = &mut self.kind else {
            return;
        };
        if (0x701..=0x77F).contains(&f.id) {
            if let Some(k) = self.bus.slots.iter().position(|s| s.id as u16 == f.id - 0x700) {
                since_heartbeat[k] = 0;
                heartbeat_at[k] = Some(Instant::now());
            }
        } else if let Some(e) = canopen::parse_emcy(f) {
            if let Some(k) = self.bus.slots.iter().position(|s| s.id == e.node) {
                self.bus.stats[k].emcy += 1;
                self.bus.stats[k].last_emcy = e.code;
            }
        } else if (0x181..=0x1FF).contains(&f.id) {
            if let Some(k) = self.bus.slots.iter().position(|s| s.id as u16 == f.id - 0x180) {
                self.bus.stats[k].late += 1;
            }
        }
    }

    /// First phase of a cycle: the targets (RPDOs, or MIT commands and their replies).
    fn send_targets(
        &mut self,
        targets: &[[f64; AXES]; MAX_LEGS],
        present: &mut [[f64; AXES]; MAX_LEGS],
        load: &mut [[f64; AXES]; MAX_LEGS],
    ) -> Result<(), Failure> {
        // Stale frames first.
        while let Some(f) = self.t.recv(Duration::ZERO).map_err(|e| self.link_failed(e))? {
            if let CanKind::Mit { master, ranges, .. } = &self.kind {
                if let Some(r) = mit::parse_reply(*master, &f, ranges) {
                    if let Some(k) = self.bus.slots.iter().position(|s| s.id == r.motor) {
                        self.bus.stats[k].late += 1;
                    }
                    continue;
                }
            }
            self.other(&f);
        }
        self.got.iter_mut().for_each(|g| *g = false);
        // The master's own heartbeat, every heartbeat-ms (from the first cycle on).
        if let CanKind::Canopen {
            master_node,
            heartbeat_every,
            since_own_heartbeat,
            own_heartbeat_at,
            watch_ms,
            heartbeat_ms,
            ..
        } = &mut self.kind
        {
            *since_own_heartbeat = since_own_heartbeat.saturating_add(1);
            let now = Instant::now();
            let due = match (*watch_ms, *own_heartbeat_at) {
                (0, _) => *since_own_heartbeat >= *heartbeat_every,
                (_, None) => true,
                (_, Some(t)) => now.duration_since(t) >= Duration::from_millis(*heartbeat_ms as u64),
            };
            if due {
                *since_own_heartbeat = 0;
                *own_heartbeat_at = Some(now);
                let f = canopen::heartbeat(*master_node, canopen::nmt_state::OPERATIONAL);
                self.t.send(&f).map_err(|e| self.link_failed(e))?;
            }
        }
        match &self.kind {
            CanKind::Canopen { state, .. } => {
                let mut failed = None;
                for (k, s) in self.bus.slots.iter().enumerate() {
                    let (cw, target) = if state[k] == DriveState::OperationEnabled {
                        (canopen::controlword::ENABLE_OPERATION, targets[s.leg][s.axis])
                    } else {
                        // Not enabled: step it towards "operation enabled" with the target
                        // where the drive is, so enabling does not jump.
                        (state[k].towards_enabled(), present[s.leg][s.axis])
                    };
                    if let Err(e) = self.t.send(&canopen::rpdo1(s.id, cw, target.round() as i32)) {
                        failed = Some(e);
                        break;
                    }
                }
                if let Some(e) = failed {
                    return Err(self.link_failed(e));
                }
            }
            CanKind::Mit { master, ranges, kp, kd } => {
                let (master, ranges, kp, kd) = (*master, *ranges, *kp, *kd);
                for k in 0..self.bus.slots.len() {
                    let s = self.bus.slots[k];
                    let c = mit::Command { p_rad: targets[s.leg][s.axis], v_rad_s: 0.0, kp, kd, t_ff: 0.0 };
                    self.t.send(&mit::command(s.id, &c, &ranges)).map_err(|e| self.link_failed(e))?;
                }
                let deadline = Instant::now() + self.timeout;
                let mut left = self.bus.slots.len();
                while left > 0 {
                    let wait = deadline.saturating_duration_since(Instant::now());
                    let Some(f) = self.t.recv(wait).map_err(|e| self.link_failed(e))? else {
                        break;
                    };
                    if let Some(r) = mit::parse_reply(master, &f, &ranges) {
                        if let Some(k) = self.bus.slots.iter().position(|s| s.id == r.motor) {
                            if !self.got[k] {
                                let s = self.bus.slots[k];
                                present[s.leg][s.axis] = r.p_rad;
                                load[s.leg][s.axis] = r.current;
                                self.got[k] = true;
                                left -= 1;
                            }
                        }
                    }
                }
            }
        }
        Ok(())
    }

    /// Second phase: SYNC and the TPDOs (CANopen); then the failure accounting.
    fn collect_replies(
        &mut self,
        present: &mut [[f64; AXES]; MAX_LEGS],
        load: &mut [[f64; AXES]; MAX_LEGS],
        fault: &mut [u32; MAX_LEGS],
    ) -> Result<(), Failure> {
        if let CanKind::Canopen { .. } = self.kind {
            self.t.send(&canopen::sync()).map_err(|e| self.link_failed(e))?;
            let deadline = Instant::now() + self.timeout;
            let mut left = self.bus.slots.len();
            while left > 0 {
                let wait = deadline.saturating_duration_since(Instant::now());
                let f = match self.t.recv(wait) {
                    Ok(Some(f)) => f,
                    Ok(None) => break,
                    Err(e) => return Err(self.link_failed(e)),
                };
                let k = if (0x181..=0x1FF).contains(&f.id) {
                    self.bus.slots.iter().position(|s| s.id as u16 == f.id - 0x180)
                } else {
                    None
                };
                match k.and_then(|k| canopen::parse_tpdo1(self.bus.slots[k].id, &f).map(|t| (k, t))) {
                    Some((k, t)) if !self.got[k] => {
                        let s = self.bus.slots[k];
                        present[s.leg][s.axis] = t.position as f64;
                        load[s.leg][s.axis] = t.torque as f64;
                        if let CanKind::Canopen { state, .. } = &mut self.kind {
                            state[k] = DriveState::from_statusword(t.statusword);
                        }
                        self.got[k] = true;
                        left -= 1;
                    }
                    _ => self.other(&f),
                }
            }
        }
        for k in 0..self.bus.slots.len() {
            let s = self.bus.slots[k];
            let mut failed = !self.got[k];
            if failed {
                self.bus.stats[k].no_reply += 1;
            }
            if let CanKind::Canopen {
                state,
                since_heartbeat,
                heartbeat_at,
                heartbeat_timeout,
                watch_ms,
                not_enabled,
                timeout_cycles,
                ..
            } = &mut self.kind
            {
                since_heartbeat[k] = since_heartbeat[k].saturating_add(1);
                let lost = if *watch_ms == 0 {
                    since_heartbeat[k] > *timeout_cycles
                } else {
                    // Counted from the first cycle when no heartbeat has come yet.
                    let now = Instant::now();
                    now.duration_since(*heartbeat_at[k].get_or_insert(now)) > *heartbeat_timeout
                };
                if lost {
                    return Err(Failure::Lost(k));
                }
                if state[k] == DriveState::OperationEnabled {
                    not_enabled[k] = 0;
                    fault[s.leg] &= !(1 << s.axis);
                } else {
                    if matches!(state[k], DriveState::Fault | DriveState::FaultReactionActive) && not_enabled[k] == 0 {
                        self.bus.stats[k].status_errors += 1;
                    }
                    not_enabled[k] += 1;
                    fault[s.leg] |= 1 << s.axis;
                    // Bring-up and a fault reset take a few cycles; longer is a failure.
                    failed |= not_enabled[k] > 8;
                }
            }
            if failed {
                self.bus.stats[k].in_a_row += 1;
                if self.bus.stats[k].in_a_row >= self.max_failures {
                    return Err(Failure::InARow(k));
                }
            } else {
                self.bus.stats[k].in_a_row = 0;
            }
        }
        Ok(())
    }
}

impl BusMaster for CanBus {
    fn state(&self) -> &BusState {
        &self.bus
    }
    fn bring_up(&mut self, present: &mut Axes) -> Result<(), String> {
        self.bring_up_drives(present)
    }
    fn command(&mut self, targets: &Axes, present: &mut Axes, load: &mut Axes) -> Result<(), Failure> {
        self.send_targets(targets, present, load)
    }
    fn collect(&mut self, present: &mut Axes, load: &mut Axes, fault: &mut [u32; MAX_LEGS]) -> Result<(), Failure> {
        self.collect_replies(present, load, fault)
    }
    fn log_dropped(&self) -> u64 {
        self.t.log_dropped()
    }
    fn refused(&self) -> u64 {
        self.t.refused()
    }
    fn stop(&mut self, state: SafeState, hold: &Axes) -> Result<(), String> {
        let name = self.bus.name.clone();
        let slots = self.bus.slots.clone();
        match self.kind {
            CanKind::Canopen { .. } => {
                // The controlword with the held target, taken at the SYNC.
                let cw = match state {
                    SafeState::Hold => canopen::controlword::ENABLE_OPERATION,
                    SafeState::TorqueOff => canopen::controlword::SHUTDOWN,
                    SafeState::QuickStop => canopen::controlword::QUICK_STOP,
                };
                for s in &slots {
                    let target = hold[s.leg][s.axis].round() as i32;
                    self.t.send(&canopen::rpdo1(s.id, cw, target)).map_err(|e| bus_err(&name, e))?;
                }
                self.t.send(&canopen::sync()).map_err(|e| bus_err(&name, e))?;
                // The drives' answers to that SYNC show the state they are in.
                let want = |d: DriveState| match state {
                    SafeState::Hold => d == DriveState::OperationEnabled,
                    SafeState::TorqueOff => matches!(d, DriveState::ReadyToSwitchOn | DriveState::SwitchOnDisabled),
                    SafeState::QuickStop => matches!(d, DriveState::QuickStopActive | DriveState::SwitchOnDisabled),
                };
                let mut reached = vec![false; slots.len()];
                let deadline = Instant::now() + (self.timeout * 10).max(super::SETUP_WAIT);
                while reached.iter().any(|r| !r) {
                    let wait = deadline.saturating_duration_since(Instant::now());
                    let Some(f) = self.t.recv(wait).map_err(|e| bus_err(&name, e))? else { break };
                    for (k, s) in slots.iter().enumerate() {
                        if let Some(t) = canopen::parse_tpdo1(s.id, &f) {
                            reached[k] |= want(DriveState::from_statusword(t.statusword));
                        }
                    }
                }
                if let Some(k) = reached.iter().position(|r| !r) {
                    return Err(bus_err(&name, format!("drive {} did not confirm {}", slots[k].id, state.name())));
                }
            }
            CanKind::Mit { ranges, kp, kd, .. } => {
                for s in &slots {
                    let f = match state {
                        SafeState::TorqueOff | SafeState::QuickStop => mit::exit_motor_mode(s.id),
                        SafeState::Hold => {
                            let c = mit::Command { p_rad: hold[s.leg][s.axis], v_rad_s: 0.0, kp, kd, t_ff: 0.0 };
                            mit::command(s.id, &c, &ranges)
                        }
                    };
                    self.t.send(&f).map_err(|e| bus_err(&name, e))?;
                }
            }
        }
        Ok(())
    }
}
