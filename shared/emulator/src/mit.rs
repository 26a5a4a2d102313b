//! An emulated MIT-protocol motor on a CAN bus.

use std::cell::RefCell;
use std::rc::Rc;

use wavecrab_servo::can::{CanDevice, Frame, Outbox};
use wavecrab_servo::mit;

use crate::{probe, Fault, FaultKind, Mechanism};

/// An emulated MIT-protocol motor.
pub struct MitMotor {
    id: u8,
    master: u16,
    leg: usize,
    axis: usize,
    ranges: mit::Ranges,
    mech: Rc<RefCell<dyn Mechanism>>,
    faults: Vec<Fault>,
    enabled: bool,
    answers: u64,
}

impl MitMotor {
    /// Motor `id` answering to `master`, moving actuator `(leg, axis)` of `mech`.
    pub fn new(
        id: u8,
        master: u16,
        leg: usize,
        axis: usize,
        ranges: mit::Ranges,
        mech: Rc<RefCell<dyn Mechanism>>,
        faults: Vec<Fault>,
    ) -> Self {
        Self {
            id,
            master,
            leg,
            axis,
            ranges,
            mech,
            faults,
            enabled: false,
            answers: 0,
        }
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
        self.mech.borrow_mut().advance();
        match mit::special_of(f) {
            Some(0xFC) => self.enabled = true,
            Some(0xFD) => self.enabled = false,
            Some(_) => {}
            None => {
                if let (true, Some(c)) = (self.enabled, mit::parse_command(f, &self.ranges)) {
                    self.mech.borrow_mut().command(self.leg, self.axis, c.p_rad);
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
        let m = self.mech.borrow();
        let r = mit::Reply {
            motor: self.id,
            p_rad: m.actual(self.leg, self.axis),
            v_rad_s: 0.0,
            current: m.load(self.leg, self.axis),
        };
        let frame = mit::reply(self.master, &r, &self.ranges);
        if late {
            out.send_late(1, frame);
        } else {
            out.send(frame);
        }
    }
}
