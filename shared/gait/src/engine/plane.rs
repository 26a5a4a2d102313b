//! A plane in the world frame and its least-squares fit through footholds (altitude control's
//! base plane).

use serde::Serialize;

use crate::geometry::{Vec2, Vec3};

/// A plane z = `z0_mm` + `grad` · (x, y), world frame, mm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Plane {
    /// Height at the world origin, mm.
    pub z0_mm: f64,
    /// Slope along x and y (mm per mm).
    pub grad: [f64; 2],
}

impl Plane {
    /// A level plane at height `z_mm`.
    pub fn level(z_mm: f64) -> Self {
        Self { z0_mm: z_mm, grad: [0.0, 0.0] }
    }

    /// Height at world (x, y), mm.
    pub fn z_at(&self, xy: Vec2) -> f64 {
        self.z0_mm + self.grad[0] * xy.x + self.grad[1] * xy.y
    }

    /// The least-squares plane through `pts` (world x, y, z); with three or more points not
    /// on a line. Points on a line give the plane level across it; fewer than two give
    /// `None`.
    pub fn fit(pts: &[Vec3]) -> Option<Self> {
        if pts.len() < 2 {
            return None;
        }
        let n = pts.len() as f64;
        let mean = pts.iter().fold(Vec3::zeros(), |a, p| a + p) / n;
        let (mut sxx, mut sxy, mut syy, mut sxz, mut syz) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for p in pts {
            let d = p - mean;
            sxx += d.x * d.x;
            sxy += d.x * d.y;
            syy += d.y * d.y;
            sxz += d.x * d.z;
            syz += d.y * d.z;
        }
        let det = sxx * syy - sxy * sxy;
        let spread = sxx + syy;
        if spread <= 1e-12 {
            return None;
        }
        let grad = if det > 1e-9 * spread * spread {
            [(syy * sxz - sxy * syz) / det, (sxx * syz - sxy * sxz) / det]
        } else {
            // Collinear: the slope along the line (its principal direction), level across it.
            let th = 0.5 * (2.0 * sxy).atan2(sxx - syy);
            let (ux, uy) = (th.cos(), th.sin());
            let k = (ux * sxz + uy * syz) / (ux * ux * sxx + 2.0 * ux * uy * sxy + uy * uy * syy);
            [k * ux, k * uy]
        };
        Some(Self { z0_mm: mean.z - grad[0] * mean.x - grad[1] * mean.y, grad })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plane_through_four_points_of_a_slope_is_that_slope() {
        let slope = |x: f64, y: f64| -400.0 + 0.2 * x - 0.05 * y;
        let pts =
            [(600.0, 50.0), (600.0, -50.0), (-100.0, 50.0), (-350.0, -50.0)].map(|(x, y)| Vec3::new(x, y, slope(x, y)));
        let p = Plane::fit(&pts).unwrap();
        assert!((p.grad[0] - 0.2).abs() < 1e-12 && (p.grad[1] + 0.05).abs() < 1e-12, "{p:?}");
        assert!((p.z_at(Vec2::new(10.0, 20.0)) - slope(10.0, 20.0)).abs() < 1e-9);
        assert!(Plane::fit(&pts[..1]).is_none());
    }
}
