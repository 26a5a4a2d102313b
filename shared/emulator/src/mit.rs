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
}

impl MitMotor {
    /// Motor `id` answering to `master`, moving `actuator`, with the value ranges of its
    /// model.
    pub fn new(id: u8, master: u16, actuator: Actuator, ranges: mit::Ranges, faults: Vec<Fault>) -> Self {
        Self { id, master, actuator, ranges, faults, enabled: false, answers: 0 }
    }
}

impl CanDevice for MitMotor {
    fn on_frame(&mut self, f: &Frame, out: &mut Outbox) {
        probe();
        if f.id != self.id as u16 || f.len != 8 {
            return;
        }
        // A motor answers each command with its state when the command arrives: the
        // mechanism first moves by the cycle just ended (once per cycle, by its clock, on
        // the commands of that cycle), then takes the new command.
        self.actuator.advance();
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
