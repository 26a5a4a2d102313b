//! Constants of one gait derived once from validated parameters: leg centres, phases, limits.

use crate::geometry::{self, Vec2, Vec3};
use crate::params::GaitParams;
use crate::{control, hollow, timing, MAX_LEGS};

/// Everything the engine derives from [`GaitParams`] before it runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gait {
    /// The parameters.
    pub p: GaitParams,
    /// Number of legs.
    pub legs: usize,
    /// Direction of motion in the body frame.
    pub dir: Vec2,
    /// Working-area centres C_i (eq 3), index 0 = leg 1.
    pub centre_mm: [Vec2; MAX_LEGS],
    /// Relative phases φ_i of the wave gait.
    pub phase: [f64; MAX_LEGS],
    /// FLP-R0 of each leg on the base plane: where every transfer ends (eq 23).
    pub flp_r0_mm: [Vec3; MAX_LEGS],
    /// R_max from the largest working area (eq 4).
    pub r_max_mm: f64,
    /// Kinematic limit of the extra descent, eq (21).
    pub h_e_max_mm: f64,
    /// Bounds of eq (12).
    pub stroke_bounds_mm: (f64, f64),
    /// Body travel per unit of gait time, v0 T0 = R0 / β, mm.
    pub travel_per_cycle_mm: f64,
    /// A touch-down this much before the planned end of a transfer is on time, s (the
    /// landing tolerance at v_z).
    pub on_time_s: f64,
    /// A touch-down up to this much after the planned end is on time too, s: the landing
    /// tolerance, at least [`LATE_LANDING_MM`], at v_z. Later, the transfer ended in a hole.
    /// Bounded, so that the verdict depends on when the foot landed, never on how late its
    /// report came within the latency window (so not on the tick rate either).
    pub late_s: f64,
}

/// Least descent below a transfer's planned end within which a touch-down is still on time,
/// mm: far above how precisely sampled feedback times a landing (tens of microseconds, a
/// micrometre of descent), far below any hole worth hollow control.
pub const LATE_LANDING_MM: f64 = 0.05;

impl Gait {
    /// Derives the gait constants.
    pub fn new(p: GaitParams) -> Self {
        let legs = p.legs;
        let n = p.half_legs();
        let dir = geometry::direction(p.crab_angle_rad);
        let mut centre = [Vec2::zeros(); MAX_LEGS];
        let mut phase = [0.0; MAX_LEGS];
        let mut flp = [Vec3::zeros(); MAX_LEGS];
        for i in 0..legs {
            centre[i] = geometry::leg_centre(i + 1, n, Vec2::from(p.pitch_mm));
            phase[i] = timing::wave_phase(i + 1, p.duty_factor);
            let f = geometry::flp(centre[i], p.crab_angle_rad, p.stroke_mm);
            flp[i] = Vec3::new(f.x, f.y, -p.base_height_mm);
        }
        let r_max = p.max_stroke_mm();
        Self {
            p,
            legs,
            dir,
            centre_mm: centre,
            phase,
            flp_r0_mm: flp,
            r_max_mm: r_max,
            h_e_max_mm: hollow::max_descent(p.min_foot_z_mm, p.base_height_mm),
            stroke_bounds_mm: control::stroke_bounds(
                p.stroke_mm,
                p.period_s,
                p.duty_factor,
                p.min_return_time_s(),
                r_max,
            ),
            travel_per_cycle_mm: p.speed_mm_s * p.period_s,
            on_time_s: p.touchdown_tolerance_mm / p.vz_mm_s,
            late_s: p.touchdown_tolerance_mm.max(LATE_LANDING_MM) / p.vz_mm_s,
        }
    }

    /// Whether a foot setpoint of leg `leg` (0-based) lies in its largest working volume:
    /// the largest working area around C_i and z within [H_min, H_min + R_z]. NaN is outside.
    #[inline]
    pub fn in_working_volume(&self, leg: usize, p: Vec3) -> bool {
        let tol = 1e-6;
        p.x.is_finite()
            && p.y.is_finite()
            && p.z.is_finite()
            && geometry::in_area(p.xy(), self.centre_mm[leg], Vec2::from(self.p.max_working_area_mm), tol)
            && p.z >= self.p.min_foot_z_mm - tol
            && p.z <= self.p.min_foot_z_mm + self.p.working_height_mm + tol
    }

    /// Smallest LSM of the periodic gait on flat ground, with the event at which it occurs
    /// (`(leg, true)` just after leg's lift-off, `(leg, false)` just before its touch-down).
    /// The LSM varies linearly between these events, so this is the gait's margin.
    pub fn flat_min_lsm(&self) -> (f64, usize, bool) {
        let beta = self.p.duty_factor;
        let mut best = (f64::INFINITY, 0, true);
        // Events in the order of the cycle for the quadruped's lift-off sequence.
        let mut order = [0usize; MAX_LEGS];
        for (k, o) in order.iter_mut().enumerate().take(self.legs) {
            *o = k;
        }
        order[..self.legs].sort_by(|a, b| {
            let ga = (self.phase[*a] + beta).rem_euclid(1.0);
            let gb = (self.phase[*b] + beta).rem_euclid(1.0);
            ga.total_cmp(&gb)
        });
        for &j in &order[..self.legs] {
            for lifting in [true, false] {
                // Gait time of leg j's lift-off (phi + beta) or touch-down (phi + 1).
                let g = self.phase[j] + if lifting { beta } else { 1.0 };
                let mut feet = [Vec2::zeros(); MAX_LEGS];
                let mut k = 0;
                for i in 0..self.legs {
                    if i == j {
                        continue;
                    }
                    let phi_l = (g - self.phase[i]).rem_euclid(1.0);
                    let phi_l = if phi_l > 1.0 - 1e-12 { 0.0 } else { phi_l };
                    if phi_l <= beta + 1e-12 {
                        feet[k] = geometry::support_position(
                            self.centre_mm[i],
                            self.p.crab_angle_rad,
                            self.p.stroke_mm,
                            beta,
                            phi_l.min(beta),
                        );
                        k += 1;
                    }
                }
                let m = crate::stability::lsm(&feet[..k], self.dir);
                // Ties (the minimum recurs at several events) go to the first event found.
                if m < best.0 - 1e-9 {
                    best = (m, j + 1, lifting);
                }
            }
        }
        best
    }

    /// Position of `p` along the direction of motion relative to the leg's centre, mm.
    pub fn along(&self, leg: usize, p: Vec2) -> f64 {
        (p - self.centre_mm[leg]).dot(&self.dir)
    }
}
