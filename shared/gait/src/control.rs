//! Methods of controlling gait parameters (Section 4): the bounds of stroke control (eq 12) and
//! velocity control (eqs 13-16).

/// Bounds on a new stroke under the stroke-control method, eq (12):
/// `R_0 t_r,min / (T_0 (1 − β)) ≤ R_1 ≤ R_max`.
pub fn stroke_bounds(r0_mm: f64, t0_s: f64, beta: f64, t_r_min_s: f64, r_max_mm: f64) -> (f64, f64) {
    (r0_mm * t_r_min_s / (t0_s * (1.0 - beta)), r_max_mm)
}

/// Whether stroke `r1_mm` satisfies eq (12).
pub fn stroke_allowed(r1_mm: f64, bounds: (f64, f64)) -> bool {
    r1_mm >= bounds.0 - 1e-9 && r1_mm <= bounds.1 + 1e-9
}

/// Velocity control, eqs (14)-(16): the period and speed for factor `mu` (eq 15, μ = v_xy / v_xy,max).
pub fn slowed_gait(t0_s: f64, v0_mm_s: f64, mu: f64) -> (f64, f64) {
    (mu * t0_s, v0_mm_s / mu)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eq12_bounds_by_hand() {
        // t_r,min = 2*50/50 + 500/100 = 7 s; lower bound 500 * 7 / (72.150072 * 0.23).
        let b = stroke_bounds(500.0, 72.150072, 0.77, 7.0, 600.0);
        assert!((b.0 - 500.0 * 7.0 / (72.150072 * 0.23)).abs() < 1e-9);
        assert!(stroke_allowed(600.0, b));
        assert!(!stroke_allowed(604.0, b));
        assert!(!stroke_allowed(100.0, b));
    }

    #[test]
    fn eqs14_16_slow_the_gait_by_mu() {
        let (t1, v1) = slowed_gait(72.0, 9.0, 1.5);
        assert!((t1 - 108.0).abs() < 1e-12);
        assert!((v1 - 6.0).abs() < 1e-12);
        // The distance per cycle is unchanged: the gait is the same, only slower.
        assert!((t1 * v1 - 72.0 * 9.0).abs() < 1e-9);
    }
}
