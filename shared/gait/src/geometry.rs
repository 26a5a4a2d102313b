//! Leg working areas, their centres, the crab frame and the stroke (paper Section 2.1, eqs 1-4).
//!
//! Frames: the body frame has x forward, y to the left, z up, origin at the centre of gravity.
//! The crab frame shares the origin with x' along the direction of motion.

use core::f64::consts::{PI, TAU};

/// A 2-D vector in the body frame, millimetres.
pub type Vec2 = nalgebra::Vector2<f64>;
/// A 3-D vector in the body frame, millimetres.
pub type Vec3 = nalgebra::Vector3<f64>;

/// Rotation about z by `alpha_rad`, eq (2): maps crab-frame vectors to the body frame.
pub fn rot_z(alpha_rad: f64) -> nalgebra::Matrix2<f64> {
    let (s, c) = alpha_rad.sin_cos();
    nalgebra::Matrix2::new(c, -s, s, c)
}

/// Unit direction of motion in the body frame for crab angle `alpha_rad`.
pub fn direction(alpha_rad: f64) -> Vec2 {
    rot_z(alpha_rad) * Vec2::new(1.0, 0.0)
}

/// Centre `C_i` of the working area of leg `i` (1-based), eq (3), for `half_legs` = n
/// (2n legs in all) and pitch strokes `pitch_mm` = (P_x, P_y).
///
/// Odd legs are on the left (y > 0), even legs on the right; legs 1 and 2 are the front pair.
pub fn leg_centre(i: usize, half_legs: usize, pitch_mm: Vec2) -> Vec2 {
    let n = half_legs as f64;
    let i_f = i as f64;
    if i % 2 == 1 {
        Vec2::new((n - i_f) * pitch_mm.x / 2.0, pitch_mm.y / 2.0)
    } else {
        Vec2::new((n - i_f + 1.0) * pitch_mm.x / 2.0, -pitch_mm.y / 2.0)
    }
}

/// Normalises an angle to `[0, 2π)`.
pub fn normalise_angle(alpha_rad: f64) -> f64 {
    let a = alpha_rad.rem_euclid(TAU);
    if a >= TAU {
        0.0
    } else {
        a
    }
}

/// Which branch of eq (4) applies for a crab angle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StrokeBranch {
    /// `R = R_x / cos α` (α ≤ α_p1 or α ≥ α_p2).
    Front,
    /// `R = R_y / sin α` (α_p1 < α ≤ α_p3).
    Left,
    /// `R = -R_x / cos α` (α_p3 < α ≤ α_p4).
    Rear,
    /// `R = -R_y / sin α` (α_p4 < α < α_p2).
    Right,
}

/// The branch of eq (4) for crab angle `alpha_rad` on a working area `R_x × R_y` (`area_mm`).
/// The diagonal angles are α_p1 = atan(R_y/R_x), α_p3 = π − α_p1, α_p4 = π + α_p1, α_p2 = 2π − α_p1.
pub fn stroke_branch(alpha_rad: f64, area_mm: Vec2) -> StrokeBranch {
    let a = normalise_angle(alpha_rad);
    let p1 = area_mm.y.atan2(area_mm.x);
    let p3 = PI - p1;
    let p4 = PI + p1;
    let p2 = TAU - p1;
    if a <= p1 || a >= p2 {
        StrokeBranch::Front
    } else if a <= p3 {
        StrokeBranch::Left
    } else if a <= p4 {
        StrokeBranch::Rear
    } else {
        StrokeBranch::Right
    }
}

/// The stroke a working area `R_x × R_y` allows for crab angle `alpha_rad`, eq (4).
pub fn stroke_of_area(alpha_rad: f64, area_mm: Vec2) -> f64 {
    let a = normalise_angle(alpha_rad);
    match stroke_branch(a, area_mm) {
        StrokeBranch::Front => area_mm.x / a.cos(),
        StrokeBranch::Left => area_mm.y / a.sin(),
        StrokeBranch::Rear => -area_mm.x / a.cos(),
        StrokeBranch::Right => -area_mm.y / a.sin(),
    }
}

/// Support-phase foot position of a leg in the body frame, eq (1) rotated back with eq (2):
/// `p = C + R_z(α) [R/2 − φ_L R/β, 0]ᵀ` for local phase `phi_l` in `[0, β]`.
pub fn support_position(centre_mm: Vec2, alpha_rad: f64, stroke_mm: f64, duty_factor: f64, phi_l: f64) -> Vec2 {
    centre_mm + direction(alpha_rad) * (stroke_mm / 2.0 - phi_l * stroke_mm / duty_factor)
}

/// Front limit position for stroke `stroke_mm` (φ_L = 0 in eq 1; eq 23 for `R_0`).
pub fn flp(centre_mm: Vec2, alpha_rad: f64, stroke_mm: f64) -> Vec2 {
    centre_mm + direction(alpha_rad) * (stroke_mm / 2.0)
}

/// Rear limit position for stroke `stroke_mm` (φ_L = β in eq 1).
pub fn rlp(centre_mm: Vec2, alpha_rad: f64, stroke_mm: f64) -> Vec2 {
    centre_mm - direction(alpha_rad) * (stroke_mm / 2.0)
}

/// Whether `p` lies in the rectangle `area_mm` centred on `centre_mm` (body axes), with a
/// tolerance of `tol_mm`.
#[inline]
pub fn in_area(p: Vec2, centre_mm: Vec2, area_mm: Vec2, tol_mm: f64) -> bool {
    let d = p - centre_mm;
    d.x.abs() <= area_mm.x / 2.0 + tol_mm && d.y.abs() <= area_mm.y / 2.0 + tol_mm
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn eq3_centres_of_the_section7_quadruped() {
        let p = Vec2::new(700.0, 100.0);
        assert_eq!(leg_centre(1, 2, p), Vec2::new(350.0, 50.0));
        assert_eq!(leg_centre(2, 2, p), Vec2::new(350.0, -50.0));
        assert_eq!(leg_centre(3, 2, p), Vec2::new(-350.0, 50.0));
        assert_eq!(leg_centre(4, 2, p), Vec2::new(-350.0, -50.0));
    }

    #[test]
    fn eq3_centres_of_a_hexapod() {
        let p = Vec2::new(400.0, 300.0);
        // n = 3: front pair at +P_x, middle at 0, rear at -P_x.
        assert_eq!(leg_centre(1, 3, p), Vec2::new(400.0, 150.0));
        assert_eq!(leg_centre(2, 3, p), Vec2::new(400.0, -150.0));
        assert_eq!(leg_centre(3, 3, p), Vec2::new(0.0, 150.0));
        assert_eq!(leg_centre(4, 3, p), Vec2::new(0.0, -150.0));
        assert_eq!(leg_centre(5, 3, p), Vec2::new(-400.0, 150.0));
        assert_eq!(leg_centre(6, 3, p), Vec2::new(-400.0, -150.0));
    }

    #[test]
    fn eq4_all_four_branches() {
        let area = Vec2::new(500.0, 200.0);
        // alpha_p1 = atan(200/500) = 21.80 deg.
        assert_eq!(stroke_branch(0.0, area), StrokeBranch::Front);
        assert!(close(stroke_of_area(0.0, area), 500.0));
        let a = 10f64.to_radians();
        assert!(close(stroke_of_area(a, area), 500.0 / a.cos()));
        let a = 90f64.to_radians();
        assert_eq!(stroke_branch(a, area), StrokeBranch::Left);
        assert!(close(stroke_of_area(a, area), 200.0));
        let a = 60f64.to_radians();
        assert!(close(stroke_of_area(a, area), 200.0 / a.sin()));
        let a = 180f64.to_radians();
        assert_eq!(stroke_branch(a, area), StrokeBranch::Rear);
        assert!(close(stroke_of_area(a, area), 500.0));
        let a = 200f64.to_radians();
        assert!(close(stroke_of_area(a, area), -500.0 / a.cos()));
        let a = 270f64.to_radians();
        assert_eq!(stroke_branch(a, area), StrokeBranch::Right);
        assert!(close(stroke_of_area(a, area), 200.0));
        let a = -30f64.to_radians();
        assert_eq!(stroke_branch(a, area), StrokeBranch::Right);
        assert!(close(stroke_of_area(a, area), 200.0 / 30f64.to_radians().sin()));
        // On the diagonal both neighbouring branches give the diagonal length.
        let diag = (500f64.powi(2) + 200f64.powi(2)).sqrt();
        assert!(close(stroke_of_area(200f64.atan2(500.0), area), diag));
    }

    #[test]
    fn eq4_stroke_ends_lie_on_the_area_boundary() {
        let area = Vec2::new(500.0, 200.0);
        let c = Vec2::new(350.0, 50.0);
        for deg in (0..360).step_by(7) {
            let a = (deg as f64).to_radians();
            let r = stroke_of_area(a, area);
            let f = flp(c, a, r) - c;
            let on_x = close(f.x.abs(), 250.0);
            let on_y = close(f.y.abs(), 100.0);
            assert!(on_x || on_y, "alpha {deg}: FLP {f:?} not on the boundary");
            assert!(in_area(flp(c, a, r), c, area, 1e-9));
            assert!(in_area(rlp(c, a, r), c, area, 1e-9));
        }
    }

    #[test]
    fn eq1_support_runs_from_flp_to_rlp() {
        let c = Vec2::new(-350.0, -50.0);
        let a = 0.3;
        let p0 = support_position(c, a, 400.0, 0.8, 0.0);
        let p1 = support_position(c, a, 400.0, 0.8, 0.8);
        assert!((p0 - flp(c, a, 400.0)).norm() < 1e-9);
        assert!((p1 - rlp(c, a, 400.0)).norm() < 1e-9);
        assert!(close((p0 - p1).norm(), 400.0));
    }
}
