//! Leg phases of the wave gait, the transfer trajectory and its timing (Section 2.2, eqs 5-9).

use crate::geometry::{Vec2, Vec3};

/// Relative phase φ_i of leg `i` (1-based) in the standard wave gait of `2n` legs with duty
/// factor `beta`: along each side a leg leads the one behind it by β, and the right leg of a
/// pair is half a cycle after the left one. For a quadruped this is φ = (0, 1/2, β, β − 1/2)
/// mod 1, so legs lift off in the order 4, 2, 3, 1.
pub fn wave_phase(i: usize, beta: f64) -> f64 {
    let pair = ((i - 1) / 2) as f64;
    let side = if i % 2 == 1 { 0.0 } else { 0.5 };
    (pair * beta + side).rem_euclid(1.0)
}

/// Return time of the rectangular transfer on flat ground, eq (5): `t_r = 2h/v_z + R/v_xy`.
pub fn return_time(clearance_mm: f64, stroke_mm: f64, vz_mm_s: f64, vxy_mm_s: f64) -> f64 {
    2.0 * clearance_mm / vz_mm_s + stroke_mm / vxy_mm_s
}

/// Minimum return time at the axis speed limits, eq (6).
pub fn min_return_time(clearance_mm: f64, stroke_mm: f64, vz_max_mm_s: f64, vxy_max_mm_s: f64) -> f64 {
    return_time(clearance_mm, stroke_mm, vz_max_mm_s, vxy_max_mm_s)
}

/// Return time of a regular periodic gait, eq (7): `t_r = (1 − β) T`.
pub fn periodic_return_time(beta: f64, period_s: f64) -> f64 {
    (1.0 - beta) * period_s
}

/// Smallest period that leaves time for the transfer, eq (8): `T ≥ t_r,min / (1 − β)`.
pub fn min_period(t_r_min_s: f64, beta: f64) -> f64 {
    t_r_min_s / (1.0 - beta)
}

/// Which part of the rectangular transfer trajectory (body frame) a foot is in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Subphase {
    /// Vertical rise to the transfer height.
    Liftoff,
    /// Horizontal move to above the foothold.
    TransferForward,
    /// Vertical descent to the base plane.
    Placement,
}

/// A planned rectangular transfer in the body frame: rise `d_z1`, move `d_x`, descend `d_z3`,
/// timed by eq (9): `(1 − β) T = (d_z1 + d_z3)/v_z + d_x/v_xy` with `v_z` fixed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TransferPlan {
    /// Where the foot leaves the ground.
    pub start_mm: Vec3,
    /// Where the transfer ends: above FLP-R0 on the base plane.
    pub end_mm: Vec3,
    /// Height of the transfer-forward subphase.
    pub top_z_mm: f64,
    /// Duration of the whole transfer, s.
    pub duration_s: f64,
    /// Duration of the liftoff subphase, s.
    pub liftoff_s: f64,
    /// Duration of the transfer-forward subphase, s.
    pub forward_s: f64,
    /// Transfer-forward speed solved from eq (9), mm/s.
    pub vxy_mm_s: f64,
    /// Vertical speed, mm/s.
    pub vz_mm_s: f64,
}

/// Why a transfer cannot be timed at the current period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeedsSlowerGait {
    /// The velocity-control factor μ that makes it feasible (eq 15, or the smallest feasible
    /// factor when the vertical moves alone exceed the return time).
    pub mu: f64,
}

impl TransferPlan {
    /// Plans a transfer from `start_mm` to `end_mm` rising to `top_z_mm`, lasting
    /// `duration_s`. Fails with the velocity-control factor when eq (9) gives
    /// `v_xy > v_xy,max` (eq 13).
    pub fn new(
        start_mm: Vec3,
        end_mm: Vec3,
        top_z_mm: f64,
        duration_s: f64,
        vz_mm_s: f64,
        vxy_max_mm_s: f64,
    ) -> Result<Self, NeedsSlowerGait> {
        let d_z1 = (top_z_mm - start_mm.z).max(0.0);
        let d_z3 = (top_z_mm - end_mm.z).max(0.0);
        let d_x = (end_mm.xy() - start_mm.xy()).norm();
        let t_z = (d_z1 + d_z3) / vz_mm_s;
        let forward_s = duration_s - t_z;
        let vxy = if d_x <= 0.0 {
            0.0
        } else if forward_s > 0.0 {
            d_x / forward_s
        } else {
            f64::INFINITY
        };
        if vxy > vxy_max_mm_s * (1.0 + 1e-12) {
            let mu = if forward_s > 0.0 {
                vxy / vxy_max_mm_s // eq (15)
            } else {
                (t_z + d_x / vxy_max_mm_s) / duration_s
            };
            return Err(NeedsSlowerGait { mu });
        }
        Ok(Self {
            start_mm,
            end_mm,
            top_z_mm,
            duration_s,
            liftoff_s: d_z1 / vz_mm_s,
            forward_s: forward_s.max(0.0),
            vxy_mm_s: vxy,
            vz_mm_s,
        })
    }

    /// Subphase at `tau_s` seconds into the transfer.
    pub fn subphase(&self, tau_s: f64) -> Subphase {
        if tau_s < self.liftoff_s {
            Subphase::Liftoff
        } else if tau_s < self.liftoff_s + self.forward_s {
            Subphase::TransferForward
        } else {
            Subphase::Placement
        }
    }

    /// Foot position `tau_s` seconds into the transfer (clamped to its ends).
    pub fn position(&self, tau_s: f64) -> Vec3 {
        let tau = tau_s.clamp(0.0, self.duration_s);
        let up = Vec3::new(self.start_mm.x, self.start_mm.y, self.top_z_mm);
        if tau < self.liftoff_s {
            let f = tau / self.liftoff_s;
            self.start_mm + (up - self.start_mm) * f
        } else if tau < self.liftoff_s + self.forward_s {
            let f = (tau - self.liftoff_s) / self.forward_s;
            let xy: Vec2 = self.start_mm.xy() + (self.end_mm.xy() - self.start_mm.xy()) * f;
            Vec3::new(xy.x, xy.y, self.top_z_mm)
        } else {
            let rest = self.duration_s - self.liftoff_s - self.forward_s;
            let f = if rest > 0.0 { (tau - self.liftoff_s - self.forward_s) / rest } else { 1.0 };
            let z = self.top_z_mm + (self.end_mm.z - self.top_z_mm) * f;
            Vec3::new(self.end_mm.x, self.end_mm.y, z)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quadruped_wave_phases_and_liftoff_order() {
        let b = 0.77;
        let phi: Vec<f64> = (1..=4).map(|i| wave_phase(i, b)).collect();
        let expect = [0.0, 0.5, 0.77, 0.27];
        for (p, e) in phi.iter().zip(expect) {
            assert!((p - e).abs() < 1e-12, "{phi:?}");
        }
        // Lift-off at phi + beta (mod 1): 4, 2, 3, 1.
        let mut order: Vec<(f64, usize)> =
            phi.iter().enumerate().map(|(i, p)| ((p + b).rem_euclid(1.0), i + 1)).collect();
        order.sort_by(|a, b| a.0.partial_cmp(&b.0).unwrap());
        let legs: Vec<usize> = order.iter().map(|o| o.1).collect();
        assert_eq!(legs, vec![4, 2, 3, 1]);
    }

    #[test]
    fn eqs5_to_8_by_hand() {
        // h = 50, R = 500, vz = 35, vxy = 100: 2*50/35 + 5 = 7.857142857 s.
        assert!((return_time(50.0, 500.0, 35.0, 100.0) - 7.857142857142857).abs() < 1e-12);
        assert!((periodic_return_time(0.77, 72.150072) - 16.59451656).abs() < 1e-8);
        assert!((min_period(7.857142857142857, 0.75) - 31.428571428571427).abs() < 1e-12);
    }

    #[test]
    fn eq9_solves_the_transfer_speed() {
        let start = Vec3::new(100.0, -50.0, -400.0);
        let end = Vec3::new(600.0, -50.0, -400.0);
        let plan = TransferPlan::new(start, end, -350.0, 16.0, 35.0, 100.0).unwrap();
        // 100 mm of vertical travel at 35 mm/s leaves 16 - 2.857 s for 500 mm.
        let t_z = 100.0 / 35.0;
        assert!((plan.vxy_mm_s - 500.0 / (16.0 - t_z)).abs() < 1e-9);
        assert!((plan.position(0.0) - start).norm() < 1e-12);
        assert!((plan.position(16.0) - end).norm() < 1e-9);
        assert_eq!(plan.subphase(1.0), Subphase::Liftoff);
        assert_eq!(plan.subphase(8.0), Subphase::TransferForward);
        assert_eq!(plan.subphase(15.0), Subphase::Placement);
        let mid = plan.position(plan.liftoff_s + plan.forward_s / 2.0);
        assert!((mid - Vec3::new(350.0, -50.0, -350.0)).norm() < 1e-9);
    }

    #[test]
    fn eq13_too_fast_a_transfer_asks_for_velocity_control() {
        let start = Vec3::new(0.0, 0.0, -400.0);
        let end = Vec3::new(500.0, 0.0, -400.0);
        let err = TransferPlan::new(start, end, -350.0, 6.0, 35.0, 100.0).unwrap_err();
        let vxy = 500.0 / (6.0 - 100.0 / 35.0);
        assert!((err.mu - vxy / 100.0).abs() < 1e-12);
        // With the period stretched by mu the same transfer fits (eq 14).
        assert!(TransferPlan::new(start, end, -350.0, 6.0 * err.mu, 35.0, 100.0).is_ok());
    }
}
