//! Protrusion control (Section 6, eqs 24-27): a leg that lands early keeps its support longer.

use crate::geometry::Vec3;

/// New stroke of the leg that landed `t_m` early, symmetric about its centre, eq (24):
/// `R_1 = R_0 + 2 t_m v_0`.
pub fn protrusion_stroke(r0_mm: f64, t_m_s: f64, v0_mm_s: f64) -> f64 {
    r0_mm + 2.0 * t_m_s * v0_mm_s
}

/// Early-contact time for a contact during the placement subphase, eq (25):
/// `t_m = |z_t − z_r| / v_z`.
pub fn early_time_placement(target_mm: Vec3, contact_mm: Vec3, vz_mm_s: f64) -> f64 {
    (target_mm.z - contact_mm.z).abs() / vz_mm_s
}

/// Early-contact time for a contact during the transfer-forward subphase, eq (26):
/// `t_m = |z_t − z_r| / v_z + √((x_t − x_r)² + (y_t − y_r)²) / v_xy`.
pub fn early_time_forward(target_mm: Vec3, contact_mm: Vec3, vz_mm_s: f64, vxy_mm_s: f64) -> f64 {
    let xy = (target_mm.xy() - contact_mm.xy()).norm();
    let t_xy = if vxy_mm_s > 0.0 { xy / vxy_mm_s } else { 0.0 };
    (target_mm.z - contact_mm.z).abs() / vz_mm_s + t_xy
}

/// New rear limit of the leg, eq (27): `NRLP = RLP-R_0 − [t_m v_0, 0]` in crab coordinates,
/// that is along the direction of motion, relative to the leg's centre: the rear limit of
/// stroke `R_0` (at `−R_0/2`) moved back by `t_m v_0`.
pub fn rear_limit_along(r0_mm: f64, t_m_s: f64, v0_mm_s: f64) -> f64 {
    -r0_mm / 2.0 - t_m_s * v0_mm_s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eq24_25_section7_protrusion_of_20mm() {
        let t = Vec3::new(600.0, -50.0, -400.0);
        let r = Vec3::new(600.0, -50.0, -380.0);
        let t_m = early_time_placement(t, r, 35.0);
        assert!((t_m - 20.0 / 35.0).abs() < 1e-12);
        assert!((protrusion_stroke(500.0, t_m, 9.0) - (500.0 + 360.0 / 35.0)).abs() < 1e-12);
    }

    #[test]
    fn eq26_adds_the_horizontal_shortfall() {
        let t = Vec3::new(600.0, -50.0, -400.0);
        let r = Vec3::new(540.0, -50.0, -350.0);
        let t_m = early_time_forward(t, r, 35.0, 40.0);
        assert!((t_m - (50.0 / 35.0 + 60.0 / 40.0)).abs() < 1e-12);
    }

    #[test]
    fn eq27_rear_limit() {
        assert_eq!(rear_limit_along(500.0, 0.5, 9.0), -254.5);
    }
}
