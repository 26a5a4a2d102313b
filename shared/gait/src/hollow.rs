//! Hollow control: the straight extra-transfer phase (Section 5, eqs 17-23).

/// Extra-return time of a leg descending `h_e` at `v_z`, eq (17).
pub fn extra_return_time_from_depth(h_e_mm: f64, vz_mm_s: f64) -> f64 {
    h_e_mm / vz_mm_s
}

/// Extra-return time for a stroke increase `R_n − R_(n−1)` at body speed `v_0`, eq (18).
pub fn extra_return_time(r_n_mm: f64, r_prev_mm: f64, v0_mm_s: f64) -> f64 {
    (r_n_mm - r_prev_mm) / 2.0 / v0_mm_s
}

/// Depth a leg can descend while the stroke grows from `R_(n−1)` to `R_n`, eq (19)
/// (eq 20 with `v_z,max` in place of `v_z` gives the upper bound).
pub fn descent_for_stroke(r_n_mm: f64, r_prev_mm: f64, vz_mm_s: f64, v0_mm_s: f64) -> f64 {
    (r_n_mm - r_prev_mm) * vz_mm_s / (2.0 * v0_mm_s)
}

/// Kinematic limit of the descent below the base plane, eq (21) in z coordinates:
/// `h_e,max = |H_min| − H_0` with `H_min` the lowest reachable foot z (negative) and `H_0`
/// the depth of the base plane below the body.
pub fn max_descent(min_foot_z_mm: f64, base_height_mm: f64) -> f64 {
    -min_foot_z_mm - base_height_mm
}

/// How far a support leg's rear limit moves back after a stroke increase, eq (22):
/// `NRLP = ORLP − [(R_n − R_(n−1))/2, 0]` in crab coordinates, that is along the direction
/// of motion.
pub fn rear_limit_shift(r_n_mm: f64, r_prev_mm: f64) -> f64 {
    (r_n_mm - r_prev_mm) / 2.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eqs17_to_19_agree() {
        // Section 7: dR = 4 mm, v0 = 9 mm/s, vz = 35 mm/s.
        let t = extra_return_time(504.0, 500.0, 9.0);
        assert!((t - 2.0 / 9.0).abs() < 1e-12);
        let h = descent_for_stroke(504.0, 500.0, 35.0, 9.0);
        assert!((h - 4.0 * 35.0 / 18.0).abs() < 1e-12);
        assert!((extra_return_time_from_depth(h, 35.0) - t).abs() < 1e-12);
    }

    #[test]
    fn eq21_section7_limit() {
        assert!((max_descent(-491.0, 400.0) - 91.0).abs() < 1e-12);
    }

    #[test]
    fn eq22_moves_the_rear_limit_back_by_half_the_increase() {
        assert_eq!(rear_limit_shift(512.0, 500.0), 6.0);
    }
}
