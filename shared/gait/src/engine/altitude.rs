//! Altitude control (`base-plane = "supports"`; not in the paper's equations, see
//! ARCHITECTURE.md "Altitude control"): the base plane is fitted to the support footholds
//! at every touch-down, transfers end on it, and the body climbs or descends to H0 above it
//! at the legs' vertical speed (never taking a support foot out of its working volume),
//! moving parallel to it meanwhile and after. The body stays level. With the fixed base plane (the
//! default, Section 7) none of this runs and the core is the paper's.

use super::core::{Core, Hollow, Leg};
use super::plane::Plane;
use crate::geometry::{Vec2, Vec3};
use crate::MAX_LEGS;

impl Core {
    /// World (x, y) of a point at body (x, y) when the body has travelled `s_mm`.
    fn world_xy(&self, body_xy: Vec2, s_mm: f64) -> Vec2 {
        body_xy + self.g.dir * s_mm
    }

    /// Fits the base plane to the support footholds and sets the body's climb from `t`.
    pub(crate) fn refit_base_plane(&mut self, t: f64) {
        let mut pts = [Vec3::zeros(); MAX_LEGS];
        let mut k = 0;
        for leg in &self.legs[..self.g.legs] {
            if let Leg::Support { td_pos, td_s, .. } = *leg {
                let xy = self.world_xy(td_pos.xy(), td_s);
                pts[k] = Vec3::new(xy.x, xy.y, td_pos.z);
                k += 1;
            }
        }
        if k < 3 {
            return;
        }
        if let Some(plane) = Plane::fit(&pts[..k]) {
            self.plane = plane;
        }
        self.rebase(t);
        let p = self.g.p;
        let b = self.body_z_ref;
        // The body closes its gap to H0 above the plane at the legs' vertical speed v_z (the
        // transfer's, eq 9), in time, so also while the gait waits; meanwhile and after it
        // moves parallel to the plane with the travel. No support foot may leave its
        // working volume's height for it.
        let here = self.world_xy(Vec2::zeros(), self.travel_at(t));
        let mut gap = self.plane.z_at(here) + p.base_height_mm - b;
        let (z_lo, z_hi) = (p.min_foot_z_mm, p.min_foot_z_mm + p.working_height_mm);
        for pt in &pts[..k] {
            let z_body = pt.z - b;
            gap = gap.min(z_body - z_lo).max(z_body - z_hi);
        }
        self.gap_mm = gap;
        self.gap_rate_mm_s = p.vz_mm_s;
        self.slope = self.plane.grad[0] * self.g.dir.x + self.plane.grad[1] * self.g.dir.y;
    }

    /// Where leg `i`'s transfer that ends at gait time `g_end` aims: above its FLP-R0 (body
    /// x, y), on the base plane where that point will be in the world (z world), within the
    /// working volume's height at that time.
    pub(crate) fn transfer_target(&self, i: usize, g_end: f64) -> Vec3 {
        let flp = self.g.flp_r0_mm[i];
        if !self.follows() {
            return flp;
        }
        let p = self.g.p;
        let t_end = self.t_of_g(g_end);
        let s_end = self.travel_at(t_end);
        let b_end = self.body_z_at(t_end);
        let z = self.plane.z_at(self.world_xy(flp.xy(), s_end));
        let lo = p.min_foot_z_mm + b_end;
        let hi = p.min_foot_z_mm + p.working_height_mm + b_end;
        Vec3::new(flp.x, flp.y, z.clamp(lo, hi))
    }

    /// The top of a transfer lifted at `t` from height `start_z` towards `end` (ending at
    /// gait time `g_end`), world z: `clearance-mm` above the higher end, but never above the
    /// working volume in the body frame while the foot is up there (the body climbs or
    /// descends meanwhile). When even the end is out of reach, the end is lowered to the top
    /// (the ground stops the foot early: a protrusion).
    pub(crate) fn transfer_top(&self, t: f64, start_z: f64, end: &mut Vec3, g_end: f64) -> f64 {
        let p = self.g.p;
        let desired = start_z.max(end.z) + p.clearance_mm;
        if !self.follows() {
            return desired;
        }
        let z_hi = p.min_foot_z_mm + p.working_height_mm;
        let t_end = self.t_of_g(g_end);
        let mut top = desired;
        for _ in 0..8 {
            // The foot is at the top from when it gets there until it starts its descent.
            let t_top = t + (top - start_z).max(0.0) / p.vz_mm_s;
            let t_desc = (t_end - (top - end.z).max(0.0) / p.vz_mm_s).max(t_top);
            let b_min = self.body_z_at(t_top).min(self.body_z_at(t_desc));
            top = desired.min(z_hi + b_min - 1e-6);
        }
        let top = top.max(start_z);
        if end.z > top {
            end.z = top;
        }
        top
    }

    /// With altitude control: whether a foot moving forward on its transfer `plan` met
    /// ground at `pos` (body x, y; world z) at the transfer's top: a step (a wall) higher than
    /// the transfer clears, which a blind leg cannot place itself on (the Section 7 model has
    /// no walls: there eq 26 applies). Returns how high above the base plane it met the step
    /// and the highest the leg reaches above the base plane there, mm.
    pub(crate) fn step_too_high(&self, plan: &crate::timing::TransferPlan, pos: Vec3, t: f64) -> Option<[f64; 2]> {
        if !self.follows() || pos.z < plan.top_z_mm - 1.0 {
            return None;
        }
        let p = self.g.p;
        let plane = self.plane.z_at(self.world_xy(pos.xy(), self.travel_at(t)));
        let reach = p.min_foot_z_mm + p.working_height_mm + self.body_z_at(t);
        Some([pos.z - plane, reach - plane])
    }

    /// Eq (21)'s h_e,max for the hollow control `h`: how far below the end of its transfer
    /// the leg can reach. With the fixed base plane it is |H_min| - H0; with altitude control
    /// it is measured from where that transfer ended in the body frame.
    pub(crate) fn h_e_max_mm(&self, h: &Hollow) -> f64 {
        match self.legs[h.leg] {
            Leg::Extra { end, t_nc, .. } if self.follows() => {
                (end.z - self.body_z_at(t_nc) - self.g.p.min_foot_z_mm).max(0.0)
            }
            _ => self.g.h_e_max_mm,
        }
    }
}
