//! Protrusion control in the engine (Section 6, Fig 13): a contact during a transfer, on
//! time or early. The formulas are in [`crate::protrusion`].

use super::core::{Core, Leg};
use super::event::{ContactReport, EarlyBranch, EventBuf, EventKind, StopReason};
use crate::protrusion;
use crate::timing::Subphase;

impl Core {
    /// A contact report for leg `i` in transfer: on time (placed where the transfer ends) or
    /// early, a protrusion: the leg keeps its support longer (eqs 24-27).
    pub(crate) fn on_transfer_contact(&mut self, i: usize, c: &ContactReport, t: f64, events: &mut EventBuf) {
        let Leg::Transfer { plan, g_lift, g_end } = self.legs[i] else {
            return;
        };
        let p = self.g.p;
        let beta = p.duty_factor;
        let t_end = self.t_of_g(g_end);
        let before = self.lsm_at(t);
        let early_mm = (t_end - c.t_s) * p.vz_mm_s;
        if t >= t_end - 1e-12 {
            // On time: placed where the transfer ends, or, reported after its end, where the
            // foot found the ground below it (never below the working volume, whatever the
            // reading says).
            let mut end = plan.end_mm;
            if c.t_s > t_end {
                end.z = c.pos_mm.z.max(p.min_foot_z_mm + self.body_z_at(t)).min(end.z);
            }
            self.touch_down(i, end, t, g_end + beta, g_end + 1.0, 0.0);
            let after = self.lsm_at(t);
            let kind = EventKind::TouchDown { early: false, early_mm };
            events.push(self.event(t, i + 1, kind, before, after));
            return;
        }
        let g_c = self.gait_time_at(t);
        let tau = (g_c - g_lift) / (g_end - g_lift) * plan.duration_s;
        let (t_m, branch) = match plan.subphase(tau) {
            Subphase::Liftoff => {
                self.ignored_contacts += 1;
                return;
            }
            Subphase::TransferForward => (
                protrusion::early_time_forward(plan.end_mm, c.pos_mm, p.vz_mm_s, plan.vxy_mm_s),
                EarlyBranch::TransferForward,
            ),
            Subphase::Placement => {
                (protrusion::early_time_placement(plan.end_mm, c.pos_mm, p.vz_mm_s), EarlyBranch::Placement)
            }
        };
        let pos = c.pos_mm;
        if branch == EarlyBranch::TransferForward {
            if let Some(detail) = self.step_too_high(&plan, pos, t) {
                // The foot rests against the step; nothing moves from here.
                self.touch_down(i, pos, t, g_end + beta, g_end + 1.0, 0.0);
                let after = self.lsm_at(t);
                events.push(self.event(t, i + 1, EventKind::TouchDown { early: true, early_mm }, before, after));
                self.halt_with(StopReason::StepTooHigh, detail, t, events);
                return;
            }
        }
        let ext = t_m * p.speed_mm_s;
        // Rear limit: eq (27), never beyond the stroke R_max allows.
        let limit = protrusion::rear_limit_along(p.stroke_mm, t_m, p.speed_mm_s).max(-self.g.r_max_mm / 2.0);
        let allowed = self.g.along(i, pos.xy()) - limit;
        let scheduled = (g_end - g_c + beta) * self.g.travel_per_cycle_mm;
        let liftoff_g =
            if allowed < scheduled - 1e-6 { g_c + allowed / self.g.travel_per_cycle_mm } else { g_end + beta };
        self.touch_down(i, pos, t, liftoff_g, g_end + 1.0, ext);
        let after = self.lsm_at(t);
        let kind = EventKind::TouchDown { early: true, early_mm };
        events.push(self.event(t, i + 1, kind, before, after));
        self.record_protrusion(t, i, t_m, branch, after, events);
    }

    /// The record of a protrusion control on leg `i` (0-based): its new stroke, eq (24),
    /// for early-contact time `t_m`.
    pub(crate) fn record_protrusion(
        &self,
        t: f64,
        i: usize,
        t_m: f64,
        branch: EarlyBranch,
        lsm: f64,
        events: &mut EventBuf,
    ) {
        let p = self.g.p;
        let kind = EventKind::ProtrusionControl {
            stroke_mm: protrusion::protrusion_stroke(p.stroke_mm, t_m, p.speed_mm_s),
            t_m_s: t_m,
            branch,
        };
        events.push(self.event(t, i + 1, kind, lsm, lsm));
    }
}
