//! An emulated MIT-protocol motor on a CAN bus.

use wavecrab_servo::can::{CanDevice, Frame, Outbox};
use wavecrab_servo::mit;

use crate::{probe, Actuator, Fault, FaultKind};

/// An emulated MIT-protocol motor.
pub struct MitMotor {
    /// CAN ID of the motor.
    id: u8,
    /// CAN ID its replies go to.
    master: u16,
    actuator: Actuator,
    ranges: mit::Ranges,
    faults: Vec<Fault>,
    /// In motor mode (after 0xFC, until 0xFD).
    enabled: bool,
    /// Commands answered: the clock of the fault script.
    answers: u64,
    /// The firmware's CAN timeout (None: 0, none).
    can_timeout: Option<std::time::Duration>,
    /// When the last command addressed to it came.
    last_command: Option<std::time::Instant>,
    /// Since when its gains and torque are zero for want of commands.
    limp_since: Option<std::time::Instant>,
}

impl MitMotor {
    /// Motor `id` answering to `master`, moving `actuator`, with the value ranges of its
    /// model.
    pub fn new(id: u8, master: u16, actuator: Actuator, ranges: mit::Ranges, faults: Vec<Fault>) -> Self {
        Self {
            id,
            master,
            actuator,
            ranges,
            faults,
            enabled: false,
            answers: 0,
            can_timeout: None,
            last_command: None,
            limp_since: None,
        }
    }

    /// The motor with its firmware's CAN timeout set (the mini-cheetah firmware's "CAN
    /// timeout", counted in its control cycles; 0 is none): in motor mode, once no command
    /// has come for `timeout`, kp, kd and the feed-forward torque are zeroed, so the motor
    /// goes limp; the next command gives them back. Not for a bus that lives and dies with
    /// the bridge (and whose cycles follow simulated time).
    pub fn with_can_timeout(mut self, timeout: std::time::Duration) -> Self {
        self.can_timeout = Some(timeout);
        self
    }

    /// The motor's CAN ID.
    pub fn id(&self) -> u8 {
        self.id
    }

    /// In motor mode.
    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// Since when it is limp for want of commands (its CAN timeout ran out), if it is.
    pub fn limp_since(&self) -> Option<std::time::Instant> {
        self.limp_since
    }
}

impl CanDevice for MitMotor {
    fn poll(&mut self, now: std::time::Instant, _out: &mut Outbox) {
        let (Some(timeout), Some(last)) = (self.can_timeout, self.last_command) else { return };
        if self.enabled && self.limp_since.is_none() && now.duration_since(last) > timeout {
            // Zero gains and torque: the mechanism is no longer driven and stays where it is.
            self.limp_since = Some(now);
        }
    }

    fn on_frame(&mut self, f: &Frame, out: &mut Outbox) {
        probe();
        if f.id != self.id as u16 || f.len != 8 {
            return;
        }
        // A motor answers each command with its state when the command arrives: the
        // mechanism first moves by the cycle just ended (once per cycle, by its clock, on
        // the commands of that cycle), then takes the new command.
        self.actuator.advance();
        self.last_command = Some(std::time::Instant::now());
        self.limp_since = None;
        match mit::special_of(f) {
            Some(0xFC) => self.enabled = true,
            Some(0xFD) => self.enabled = false,
            Some(_) => {}
            None => {
                if let (true, Some(c)) = (self.enabled, mit::parse_command(f, &self.ranges)) {
                    self.actuator.command(c.p_rad);
                }
            }
        }
        let n = self.answers;
        self.answers += 1;
        let mut late = false;
        for fa in &self.faults {
            if fa.device == self.id && fa.active(n) {
                match fa.kind {
                    FaultKind::DropReply => return,
                    FaultKind::DelayReply(_) => late = true,
                    _ => {}
                }
            }
        }
        let r =
            mit::Reply { motor: self.id, p_rad: self.actuator.actual(), v_rad_s: 0.0, current: self.actuator.load() };
        let frame = mit::reply(self.master, &r, &self.ranges);
        if late {
            out.send_late(1, frame);
        } else {
            out.send(frame);
        }
    }
}
