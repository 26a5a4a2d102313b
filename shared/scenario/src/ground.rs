//! World-frame ground: real terrain as composable primitives (stairs, ramps, boxes, holes,
//! height maps), as opposed to the Section 7 model of heights under numbered footholds
//! ([`crate::Terrain`]'s cells).
//!
//! The world frame is the body frame at the start of the run: x, y horizontal, z up, the
//! origin at the body's starting position; z = 0 is the ground the robot starts on (its
//! initial base plane). The height of the ground at a point is the sum of what every
//! primitive adds there. Evaluating it allocates nothing.

use serde::Serialize;

/// One terrain primitive. Directions are unit vectors in the world's xy plane; "along" is
/// the distance from the origin measured along the primitive's direction.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Feature {
    /// `steps` steps of `rise_mm` (negative: down) every `depth_mm`, the first riser at
    /// `start_mm` along `dir`; the last tread goes on for ever.
    Stairs {
        /// Unit direction the stairs climb (or descend) in.
        dir: [f64; 2],
        /// Distance of the first riser from the origin along `dir`, mm.
        start_mm: f64,
        /// Height of each step, mm (negative: stairs down).
        rise_mm: f64,
        /// Depth of each tread, mm.
        depth_mm: f64,
        /// Number of steps.
        steps: u32,
    },
    /// A ramp of `slope_rad` (negative: down) from `start_mm` along `dir`, `length_mm` long;
    /// the ground keeps the ramp's top height beyond it.
    Ramp {
        /// Unit direction the ramp rises (or falls) in.
        dir: [f64; 2],
        /// Where the ramp starts, along `dir`, mm.
        start_mm: f64,
        /// Slope angle, rad.
        slope_rad: f64,
        /// Horizontal length, mm.
        length_mm: f64,
    },
    /// A rectangle (sides along x and y) raised by `height_mm` (a box) or lowered (a hole,
    /// negative), with vertical walls.
    Block {
        /// Centre, mm.
        centre_mm: [f64; 2],
        /// Half the side lengths, mm.
        half_mm: [f64; 2],
        /// Height added inside, mm (negative: a hole).
        height_mm: f64,
    },
    /// Heights on a regular grid, interpolated bilinearly between its nodes; nothing is
    /// added outside it.
    Grid {
        /// World position of node (0, 0), mm.
        origin_mm: [f64; 2],
        /// Distance between nodes, mm.
        cell_mm: f64,
        /// Nodes along x (columns).
        nx: usize,
        /// Nodes along y (rows).
        ny: usize,
        /// Heights, row by row (row j is y = origin + j cell), mm.
        #[serde(skip)]
        z_mm: Vec<f64>,
    },
}

fn along(dir: [f64; 2], x: f64, y: f64) -> f64 {
    dir[0] * x + dir[1] * y
}

impl Feature {
    /// Height this primitive adds at world (x, y), mm.
    #[inline]
    pub fn height_mm(&self, x: f64, y: f64) -> f64 {
        match *self {
            Feature::Stairs { dir, start_mm, rise_mm, depth_mm, steps } => {
                let d = along(dir, x, y) - start_mm;
                if d < 0.0 {
                    0.0
                } else {
                    // d >= 0: truncation is the floor (and a single instruction, where
                    // `floor` is a library call on the baseline x86-64 target).
                    let n = (((d / depth_mm) as u64) as f64 + 1.0).min(steps as f64);
                    n * rise_mm
                }
            }
            Feature::Ramp { dir, start_mm, slope_rad, length_mm } => {
                let d = (along(dir, x, y) - start_mm).clamp(0.0, length_mm);
                d * slope_rad.tan()
            }
            Feature::Block { centre_mm, half_mm, height_mm } => {
                let inside = (x - centre_mm[0]).abs() <= half_mm[0] && (y - centre_mm[1]).abs() <= half_mm[1];
                if inside {
                    height_mm
                } else {
                    0.0
                }
            }
            Feature::Grid { origin_mm, cell_mm, nx, ny, ref z_mm } => {
                let u = (x - origin_mm[0]) / cell_mm;
                let v = (y - origin_mm[1]) / cell_mm;
                let (umax, vmax) = ((nx - 1) as f64, (ny - 1) as f64);
                if !(0.0..=umax).contains(&u) || !(0.0..=vmax).contains(&v) {
                    return 0.0;
                }
                // u, v >= 0: the casts truncate, which is the floor.
                let i = (u as usize).min(nx.saturating_sub(2));
                let j = (v as usize).min(ny.saturating_sub(2));
                let (fu, fv) = (u - i as f64, v - j as f64);
                let at = |i: usize, j: usize| z_mm[(j.min(ny - 1)) * nx + i.min(nx - 1)];
                let a = at(i, j) * (1.0 - fu) + at(i + 1, j) * fu;
                let b = at(i, j + 1) * (1.0 - fu) + at(i + 1, j + 1) * fu;
                a * (1.0 - fv) + b * fv
            }
        }
    }
}

/// The ground: the sum of its features (none: flat at z = 0).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Ground {
    /// The primitives, in file order.
    pub features: Vec<Feature>,
}

impl Ground {
    /// Height of the ground at world (x, y), mm above the starting ground.
    #[inline]
    pub fn height_mm(&self, x: f64, y: f64) -> f64 {
        self.features.iter().map(|f| f.height_mm(x, y)).sum()
    }

    /// Whether any primitive is declared.
    pub fn is_declared(&self) -> bool {
        !self.features.is_empty()
    }
}

/// Unit direction of a heading in degrees (0 = +x, 90 = +y).
pub fn heading(deg: f64) -> [f64; 2] {
    let r = deg.to_radians();
    [r.cos(), r.sin()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stairs_ramps_blocks_and_grids_add_up() {
        let stairs = Feature::Stairs { dir: heading(0.0), start_mm: 100.0, rise_mm: 10.0, depth_mm: 50.0, steps: 3 };
        assert_eq!(stairs.height_mm(99.9, 0.0), 0.0);
        assert_eq!(stairs.height_mm(100.0, 5.0), 10.0);
        assert_eq!(stairs.height_mm(149.0, 0.0), 10.0);
        assert_eq!(stairs.height_mm(150.0, 0.0), 20.0);
        assert_eq!(stairs.height_mm(1000.0, 0.0), 30.0, "the last tread goes on");
        let ramp = Feature::Ramp { dir: heading(90.0), start_mm: 0.0, slope_rad: 12f64.to_radians(), length_mm: 100.0 };
        assert!((ramp.height_mm(0.0, 50.0) - 50.0 * 12f64.to_radians().tan()).abs() < 1e-9);
        assert!((ramp.height_mm(0.0, 500.0) - 100.0 * 12f64.to_radians().tan()).abs() < 1e-9);
        assert_eq!(ramp.height_mm(0.0, -5.0), 0.0);
        let hole = Feature::Block { centre_mm: [0.0, 0.0], half_mm: [10.0, 20.0], height_mm: -30.0 };
        assert_eq!(hole.height_mm(10.0, -20.0), -30.0);
        assert_eq!(hole.height_mm(10.1, 0.0), 0.0);
        let grid =
            Feature::Grid { origin_mm: [0.0, 0.0], cell_mm: 10.0, nx: 2, ny: 2, z_mm: vec![0.0, 10.0, 20.0, 30.0] };
        assert!((grid.height_mm(5.0, 5.0) - 15.0).abs() < 1e-12);
        assert!((grid.height_mm(10.0, 10.0) - 30.0).abs() < 1e-12);
        assert_eq!(grid.height_mm(10.1, 0.0), 0.0);
        let g = Ground { features: vec![stairs, hole] };
        assert_eq!(g.height_mm(120.0, 0.0), 10.0);
        assert_eq!(g.height_mm(0.0, 0.0), -30.0);
    }
}
