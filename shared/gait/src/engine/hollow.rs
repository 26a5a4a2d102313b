//! Hollow control in the engine (Section 5, Fig 7): a transfer that ends in the air, the
//! stroke steps of dR, the leg's contact below the base plane and the end of the control.
//! The formulas are in [`crate::hollow`].

use super::core::{Core, Hollow, Leg, Mode};
use super::event::{ContactReport, EarlyBranch, EventBuf, EventKind, StopReason};
use crate::geometry::Vec3;
use crate::{control, hollow};

impl Core {
    /// A contact report for leg `i` in its extra transfer (hollow control): the leg found
    /// ground below the base plane.
    pub(crate) fn on_extra_contact(&mut self, i: usize, c: &ContactReport, t: f64, events: &mut EventBuf) {
        let Leg::Extra { g_nc, end, .. } = self.legs[i] else {
            return;
        };
        let p = self.g.p;
        let beta = p.duty_factor;
        let Mode::Hollow(mut h) = self.mode else {
            self.ignored_contacts += 1;
            return;
        };
        let before = self.lsm_at(t);
        let z = c.pos_mm.z.clamp(p.min_foot_z_mm + self.body_z_at(t), end.z);
        let running = h.stopped.is_none();
        let t_m = if running { (h.step_end_t - t).max(0.0) } else { 0.0 };
        let ext = t_m * self.v;
        self.touch_down(i, Vec3::new(end.x, end.y, z), t, g_nc + beta, g_nc + 1.0, ext);
        let after = self.lsm_at(t);
        events.push(self.event(t, i + 1, EventKind::Contact, before, after));
        h.contact_t = Some(t);
        self.mode = Mode::Hollow(h);
        if running {
            if t_m > self.g.on_time_s {
                self.record_protrusion(t, i, t_m, EarlyBranch::HollowStep, after, events);
            }
        } else {
            self.finish_hollow(t, events);
            if self.follows() && self.gap_mm != 0.0 {
                // Altitude control: the foot found the ground off the base plane, which
                // moved; the body reaches its new height before the gait goes on, so that it
                // walks on at H0 (the body is in a four-leg stance and waits anyway).
                self.rate = 0.0;
                self.v = 0.0;
                let until_t = t + self.gap_mm.abs() / self.gap_rate_mm_s;
                self.mode = Mode::Settling { leg: i, until_t };
            } else {
                events.push(self.event(t, i + 1, EventKind::Resume, after, after));
            }
        }
    }

    /// The body has reached its height after a stopped hollow control: the gait goes on.
    pub(crate) fn on_settled(&mut self, t: f64, events: &mut EventBuf) {
        let Mode::Settling { leg, .. } = self.mode else {
            return;
        };
        self.rebase(t);
        self.rate = 1.0 / self.period();
        self.v = self.g.p.speed_mm_s / self.mu;
        self.mode = Mode::Walking;
        let l = self.lsm_at(t);
        events.push(self.event(t, leg + 1, EventKind::Resume, l, l));
    }

    pub(crate) fn on_transfer_end(&mut self, i: usize, t: f64, events: &mut EventBuf) {
        let Leg::Transfer { plan, g_end, .. } = self.legs[i] else {
            return;
        };
        if self.assume_ground {
            // Blind: placed where the transfer ends, as on flat ground.
            let before = self.lsm_at(t);
            self.touch_down(i, plan.end_mm, t, g_end + self.g.p.duty_factor, g_end + 1.0, 0.0);
            let after = self.lsm_at(t);
            let kind = EventKind::TouchDown { early: false, early_mm: f64::NAN };
            events.push(self.event(t, i + 1, kind, before, after));
            return;
        }
        // No touch-down by the end of the transfer: hollow control over leg i (Section 5).
        let lsm = self.lsm_at(t);
        let r_prev = self.g.p.stroke_mm + 2.0 * self.max_hollow_shift();
        self.legs[i] = Leg::Extra { t_nc: t, g_nc: g_end, end: plan.end_mm };
        self.rebase(t);
        self.rate = 0.0;
        events.push(self.event(t, i + 1, EventKind::NoContact, lsm, lsm));
        self.mode = Mode::Hollow(Hollow {
            leg: i,
            t_nc: t,
            r_prev,
            r_n: r_prev,
            steps: 0,
            step_end_t: t,
            s_start: self.travel_at(t),
            contact_t: None,
            stopped: None,
        });
        self.next_step_or_stop(t, events);
    }

    /// Checks whether one more step of dR is allowed (Fig 7's conditions) and starts it, or
    /// stops the vehicle.
    pub(crate) fn next_step_or_stop(&mut self, t: f64, events: &mut EventBuf) {
        let Mode::Hollow(mut h) = self.mode else {
            return;
        };
        let p = self.g.p;
        let d_r = p.stroke_step_mm;
        let r_next = h.r_n + d_r;
        // Eq (18) for one step; eq (22): the support feet move back by half the increase.
        let step_s = hollow::extra_return_time(r_next, h.r_n, self.v);
        let shift_mm = hollow::rear_limit_shift(r_next, h.r_n);
        // Eq (17): the time the leg may descend before it reaches h_e,max (eq 21).
        let limit_t = h.t_nc + hollow::extra_return_time_from_depth(self.h_e_max_mm(&h), p.vz_mm_s);
        let reason =
            if !control::stroke_allowed(r_next, self.g.stroke_bounds_mm) || self.support_leg_beyond_rmax(t, shift_mm) {
                Some(StopReason::StrokeLimit)
            } else if t + step_s > limit_t + 1e-9 / p.vz_mm_s {
                Some(StopReason::KinematicLimit)
            } else if self.lsm_shifted(t, shift_mm) <= 0.0 {
                Some(StopReason::Stability)
            } else {
                None
            };
        let lsm = self.lsm_at(t);
        match reason {
            None => {
                h.steps += 1;
                h.r_n = r_next;
                h.step_end_t = t + step_s;
                self.mode = Mode::Hollow(h);
                events.push(self.event(
                    t,
                    h.leg + 1,
                    EventKind::HollowStep { step: h.steps, stroke_mm: r_next },
                    lsm,
                    lsm,
                ));
            }
            Some(reason) => {
                h.stopped = Some(reason);
                self.mode = Mode::Hollow(h);
                self.rebase(t);
                self.v = 0.0;
                events.push(self.event(t, h.leg + 1, EventKind::Stop { reason, detail_mm: [f64::NAN; 2] }, lsm, lsm));
            }
        }
    }

    /// Whether moving the support feet `extra_mm` further back would take one of them past
    /// the rear end of the R_max stroke before its lift-off.
    pub(crate) fn support_leg_beyond_rmax(&self, t: f64, extra_mm: f64) -> bool {
        let g_now = self.gait_time_at(t);
        (0..self.g.legs).any(|i| match self.legs[i] {
            Leg::Support { liftoff_g, .. } => {
                let at_lift =
                    self.g.along(i, self.foot(i, t).xy()) - (liftoff_g - g_now) * self.g.travel_per_cycle_mm - extra_mm;
                at_lift < -self.g.r_max_mm / 2.0 - 1e-9
            }
            _ => false,
        })
    }

    pub(crate) fn on_step_end(&mut self, t: f64, events: &mut EventBuf) {
        let Mode::Hollow(h) = self.mode else {
            return;
        };
        if h.contact_t.is_some() {
            let l = self.lsm_at(t);
            events.push(self.event(t, h.leg + 1, EventKind::ExtraTransferEnd, l, l));
            self.finish_hollow(t, events);
        } else {
            self.next_step_or_stop(t, events);
        }
    }

    /// Ends hollow control: the support legs keep their new rear limits (eq 22), the gait
    /// clock and the body move on.
    pub(crate) fn finish_hollow(&mut self, t: f64, events: &mut EventBuf) {
        let Mode::Hollow(h) = self.mode else {
            return;
        };
        // Eq (22) for the whole increase R_n − R_(n−1): each step moved the body dR/2.
        let shift = hollow::rear_limit_shift(h.r_n, h.r_prev);
        debug_assert!((shift - (self.travel_at(t) - h.s_start)).abs() < 1e-6);
        for (i, leg) in self.legs[..self.g.legs].iter_mut().enumerate() {
            if i == h.leg {
                continue;
            }
            if let Leg::Support { hollow_shift, .. } = leg {
                *hollow_shift += shift;
            }
        }
        let p = self.g.p;
        self.record_hollow_control(&h, t, events);
        self.rebase(t);
        self.rate = 1.0 / self.period();
        self.v = p.speed_mm_s / self.mu;
        self.mode = Mode::Walking;
    }

    pub(crate) fn on_deadlock(&mut self, t: f64, events: &mut EventBuf) {
        let Mode::Hollow(h) = self.mode else {
            return;
        };
        self.record_hollow_control(&h, t, events);
        self.halt(StopReason::Deadlock, t, events);
    }

    /// The record of a finished (or deadlocked) hollow control: R_n, R_(n−1), the descent
    /// eq (19) allows for the increase, and the steps.
    pub(crate) fn record_hollow_control(&self, h: &Hollow, t: f64, events: &mut EventBuf) {
        let p = self.g.p;
        let h_e = hollow::descent_for_stroke(h.r_n, h.r_prev, p.vz_mm_s, p.speed_mm_s);
        let l = self.lsm_at(t);
        let kind = EventKind::HollowControl {
            stroke_mm: h.r_n,
            prev_stroke_mm: h.r_prev,
            h_e_mm: h_e,
            steps: h.steps,
            start_t_s: h.t_nc,
        };
        events.push(self.event(t, h.leg + 1, kind, l, l));
    }
}
