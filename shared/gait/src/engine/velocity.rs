//! Velocity control in the engine (Section 4, eqs 13-16) and operator speed changes.
//! The formulas are in [`crate::control`].

use super::core::{Core, Hollow, Mode};
use super::event::{EventBuf, EventKind};
use crate::control;
use crate::gait::Gait;

impl Core {
    pub(crate) fn set_mu(&mut self, mu: f64, t: f64, events: &mut EventBuf) {
        self.rebase(t);
        self.mu = mu;
        let (period, speed) = control::slowed_gait(self.g.p.period_s, self.g.p.speed_mm_s, mu);
        if !matches!(self.mode, Mode::Hollow(_) | Mode::Settling { .. }) {
            self.rate = 1.0 / period;
        }
        let stopped = matches!(
            self.mode,
            Mode::Hollow(Hollow { stopped: Some(_), .. }) | Mode::Halted(_) | Mode::Settling { .. }
        );
        if !stopped {
            self.v = speed;
        }
        let l = self.lsm_at(t);
        events.push(self.event(t, 0, EventKind::VelocityControl { mu, period_s: period, speed_mm_s: speed }, l, l));
    }

    pub(crate) fn change_speed(&mut self, t: f64, events: &mut EventBuf) {
        let Some((_, speed)) = self.speed_request.take() else {
            return;
        };
        self.rebase(t);
        let mut p = self.g.p;
        p.speed_mm_s = speed;
        p.period_s = p.stroke_mm / (p.duty_factor * speed);
        self.g = Gait::new(p);
        self.rate = 1.0 / self.period();
        self.v = speed / self.mu;
        let l = self.lsm_at(t);
        let kind = EventKind::VelocityControl { mu: self.mu, period_s: self.period(), speed_mm_s: self.v };
        events.push(self.event(t, 0, kind, l, l));
    }
}
