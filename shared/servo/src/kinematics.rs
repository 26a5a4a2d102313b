//! Leg kinematics: body-frame foot positions (mm) to actuator targets and back.
//!
//! Two leg types:
//! - [`Pantograph`]: a Cartesian leg (the paper's robot). Each foot axis is driven by one
//!   actuator through a linear map (pantograph ratio, counts per mm, direction, offset).
//! - [`Revolute`]: hip abduction, hip and knee joints with closed-form inverse kinematics and
//!   a knee configuration chosen in the hardware file.
//!
//! An actuator value is in the unit of its bus (Dynamixel position counts, CiA 402 position
//! counts, MIT motor radians); the map from a joint angle or axis coordinate to it is linear
//! ([`Linear`]). Everything here is allocation-free and pure.

use wavecrab_gait::Vec3;

/// Actuators per leg.
pub const AXES: usize = 3;

/// `units = offset + gain * coordinate` (coordinate in mm for a pantograph axis, in rad for
/// a joint).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Linear {
    /// Actuator units per mm or per rad (its sign is the direction).
    pub gain: f64,
    /// Actuator units at coordinate 0.
    pub offset: f64,
}

impl Linear {
    /// Actuator units of `coordinate`.
    pub fn to_units(&self, coordinate: f64) -> f64 {
        self.offset + self.gain * coordinate
    }

    /// Coordinate of actuator `units`.
    pub fn to_coordinate(&self, units: f64) -> f64 {
        (units - self.offset) / self.gain
    }
}

/// A closed interval of one coordinate (mm or rad).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Lowest value.
    pub min: f64,
    /// Highest value.
    pub max: f64,
}

impl Limits {
    fn contains(&self, v: f64) -> bool {
        v >= self.min && v <= self.max
    }
}

/// Why a foot target cannot be driven.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum KinematicsError {
    /// A coordinate of the target is NaN or infinite.
    NotFinite,
    /// An axis (pantograph) or joint (revolute) would leave its limits.
    OutOfLimits {
        /// Axis or joint index, 0-based (x, y, z or abduction, hip, knee).
        axis: usize,
        /// The value it would take (mm or rad).
        value: f64,
        /// Its limits.
        limits: Limits,
    },
    /// The foot is beyond the leg's reach (or inside its innermost reach).
    Unreachable {
        /// Distance from the hip to the target in the leg plane, mm.
        distance_mm: f64,
        /// Shortest and longest reach, mm.
        reach_mm: Limits,
    },
}

impl std::fmt::Display for KinematicsError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::NotFinite => write!(f, "target is not finite"),
            Self::OutOfLimits { axis, value, limits } => {
                write!(f, "axis {axis} would be at {value:.4}, outside [{:.4}, {:.4}]", limits.min, limits.max)
            }
            Self::Unreachable { distance_mm, reach_mm } => write!(
                f,
                "target is {distance_mm:.1} mm from the hip; the leg reaches {:.1} to {:.1} mm",
                reach_mm.min, reach_mm.max
            ),
        }
    }
}

/// A Cartesian (pantograph) leg: foot axis k is driven by actuator k.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pantograph {
    /// Per foot axis (x, y, z): foot coordinate (body frame, mm) to actuator units.
    pub map: [Linear; AXES],
    /// Per foot axis: limits of the foot coordinate, mm.
    pub limits: [Limits; AXES],
}

impl Pantograph {
    /// The map of one axis from its mechanics: foot travel is `ratio` times the actuator's
    /// travel (the pantograph ratio); the actuator has `counts_per_mm` of its own travel;
    /// `direction` is +1 or -1; `offset_counts` is its reading with the foot at coordinate 0.
    pub fn axis(ratio: f64, counts_per_mm: f64, direction: f64, offset_counts: f64) -> Linear {
        Linear { gain: direction * counts_per_mm / ratio, offset: offset_counts }
    }
}

/// Which way a revolute knee bends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Knee {
    /// The knee points forward (+x): negative knee angle.
    Forward,
    /// The knee points backward (-x): positive knee angle.
    Backward,
}

/// A 3-DOF revolute leg: hip abduction about the body x axis, then hip and knee about the
/// leg's lateral axis. Zero angles: the leg hangs straight down from the hip (offset
/// sideways by `abduction_offset_mm`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Revolute {
    /// The abduction axis' origin in the body frame, mm.
    pub hip_mm: Vec3,
    /// Lateral offset of the hip joint from the abduction axis, mm (positive: +y).
    pub abduction_offset_mm: f64,
    /// Hip-to-knee length, mm.
    pub thigh_mm: f64,
    /// Knee-to-foot length, mm.
    pub shank_mm: f64,
    /// Knee configuration.
    pub knee: Knee,
    /// Per joint: angle (rad) to actuator units.
    pub map: [Linear; AXES],
    /// Per joint: angle limits, rad.
    pub limits: [Limits; AXES],
}

impl Revolute {
    /// Joint angles (rad) for a body-frame foot position.
    pub fn inverse(&self, p: Vec3) -> Result<[f64; AXES], KinematicsError> {
        let d = p - self.hip_mm;
        let (l1, l2, l3) = (self.abduction_offset_mm, self.thigh_mm, self.shank_mm);
        let yz2 = d.y * d.y + d.z * d.z;
        let reach = Limits { min: (l2 - l3).abs(), max: l2 + l3 };
        if yz2 < l1 * l1 {
            return Err(KinematicsError::Unreachable { distance_mm: yz2.sqrt(), reach_mm: reach });
        }
        // Leg-plane height of the foot below the hip joint (negative: below).
        let zp = -(yz2 - l1 * l1).sqrt();
        let q1 = d.z.atan2(d.y) - zp.atan2(l1);
        let q1 = (q1 + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI;
        let r2 = d.x * d.x + zp * zp;
        let c3 = (r2 - l2 * l2 - l3 * l3) / (2.0 * l2 * l3);
        if !(-1.0..=1.0).contains(&c3) {
            return Err(KinematicsError::Unreachable { distance_mm: r2.sqrt(), reach_mm: reach });
        }
        let s3 = match self.knee {
            Knee::Backward => (1.0 - c3 * c3).sqrt(),
            Knee::Forward => -(1.0 - c3 * c3).sqrt(),
        };
        let q3 = s3.atan2(c3);
        let q2 = (-d.x).atan2(-zp) - (l3 * s3).atan2(l2 + l3 * c3);
        Ok([q1, q2, q3])
    }

    /// Body-frame foot position of joint angles (rad).
    pub fn forward(&self, q: [f64; AXES]) -> Vec3 {
        let (l1, l2, l3) = (self.abduction_offset_mm, self.thigh_mm, self.shank_mm);
        let x = -l2 * q[1].sin() - l3 * (q[1] + q[2]).sin();
        let zp = -l2 * q[1].cos() - l3 * (q[1] + q[2]).cos();
        let (s1, c1) = q[0].sin_cos();
        self.hip_mm + Vec3::new(x, l1 * c1 - zp * s1, l1 * s1 + zp * c1)
    }
}

/// One leg's kinematics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Leg {
    /// Cartesian pantograph leg.
    Pantograph(Pantograph),
    /// 3-DOF revolute leg.
    Revolute(Revolute),
}

impl Leg {
    /// Actuator targets for a body-frame foot target, or why it cannot be driven (checked
    /// before anything is written to a bus).
    pub fn to_actuators(&self, p: Vec3) -> Result<[f64; AXES], KinematicsError> {
        if !p.iter().all(|c| c.is_finite()) {
            return Err(KinematicsError::NotFinite);
        }
        let (coords, map, limits) = match self {
            Leg::Pantograph(l) => ([p.x, p.y, p.z], &l.map, &l.limits),
            Leg::Revolute(l) => (l.inverse(p)?, &l.map, &l.limits),
        };
        let mut out = [0.0; AXES];
        for k in 0..AXES {
            if !limits[k].contains(coords[k]) {
                return Err(KinematicsError::OutOfLimits { axis: k, value: coords[k], limits: limits[k] });
            }
            out[k] = map[k].to_units(coords[k]);
        }
        Ok(out)
    }

    /// Largest foot travel, mm, that one step of `unit_quantum[k]` actuator units (a count
    /// of the encoder, the step of a packed reply) can move the foot by: the resolution of
    /// the feet this leg reports. A revolute joint's step is taken at the leg's full reach.
    pub fn foot_resolution_mm(&self, unit_quantum: [f64; AXES]) -> f64 {
        let (map, lever_mm) = match self {
            Leg::Pantograph(l) => (&l.map, 1.0),
            Leg::Revolute(l) => (&l.map, l.thigh_mm + l.shank_mm + l.abduction_offset_mm.abs()),
        };
        (0..AXES).map(|k| unit_quantum[k] / map[k].gain.abs() * lever_mm).fold(0.0, f64::max)
    }

    /// Body-frame foot position of actuator values.
    pub fn to_foot(&self, units: [f64; AXES]) -> Vec3 {
        match self {
            Leg::Pantograph(l) => Vec3::new(
                l.map[0].to_coordinate(units[0]),
                l.map[1].to_coordinate(units[1]),
                l.map[2].to_coordinate(units[2]),
            ),
            Leg::Revolute(l) => l.forward([
                l.map[0].to_coordinate(units[0]),
                l.map[1].to_coordinate(units[1]),
                l.map[2].to_coordinate(units[2]),
            ]),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn revolute(knee: Knee) -> Revolute {
        let lim = Limits { min: -3.0, max: 3.0 };
        Revolute {
            hip_mm: Vec3::new(350.0, 100.0, 0.0),
            abduction_offset_mm: 60.0,
            thigh_mm: 300.0,
            shank_mm: 320.0,
            knee,
            map: [
                Linear { gain: 4096.0 / std::f64::consts::TAU, offset: 100.0 },
                Linear { gain: -1.0, offset: 0.3 },
                Linear { gain: 8.0, offset: 0.0 },
            ],
            limits: [lim; 3],
        }
    }

    #[test]
    fn zero_angles_hang_the_foot_below_the_hip() {
        let r = revolute(Knee::Backward);
        let p = r.forward([0.0; 3]);
        assert!((p - Vec3::new(350.0, 160.0, -620.0)).norm() < 1e-12, "{p}");
        // A right-angle knee (backward): the foot is ahead of the knee's line by the shank.
        let p = r.forward([0.0, 0.0, std::f64::consts::FRAC_PI_2]);
        assert!((p - Vec3::new(350.0 - 320.0, 160.0, -300.0)).norm() < 1e-9, "{p}");
    }

    #[test]
    fn the_knee_configuration_chooses_the_sign_of_the_knee_angle() {
        let p = Vec3::new(380.0, 150.0, -450.0);
        let b = revolute(Knee::Backward).inverse(p).unwrap();
        let f = revolute(Knee::Forward).inverse(p).unwrap();
        assert!(b[2] > 0.0 && f[2] < 0.0, "{b:?} {f:?}");
        assert!((revolute(Knee::Forward).forward(f) - p).norm() < 1e-9);
    }

    #[test]
    fn limits_and_reach_are_enforced() {
        let mut r = revolute(Knee::Backward);
        let leg = Leg::Revolute(r);
        assert!(matches!(leg.to_actuators(Vec3::new(350.0, 100.0, -700.0)), Err(KinematicsError::Unreachable { .. })));
        assert_eq!(leg.to_actuators(Vec3::new(f64::NAN, 0.0, 0.0)), Err(KinematicsError::NotFinite));
        r.limits[2] = Limits { min: 0.0, max: 0.5 };
        let e = Leg::Revolute(r).to_actuators(Vec3::new(350.0, 160.0, -300.0)).unwrap_err();
        assert!(matches!(e, KinematicsError::OutOfLimits { axis: 2, .. }), "{e}");
        let p = Leg::Pantograph(Pantograph {
            map: [Pantograph::axis(4.0, 1000.0, -1.0, 2048.0); 3],
            limits: [Limits { min: -10.0, max: 10.0 }; 3],
        });
        assert!(p.to_actuators(Vec3::new(0.0, 0.0, 10.0)).is_ok());
        assert!(matches!(p.to_actuators(Vec3::new(0.0, 10.5, 0.0)), Err(KinematicsError::OutOfLimits { axis: 1, .. })));
    }

    #[test]
    fn a_pantograph_axis_scales_by_ratio_and_counts() {
        // Ratio 4: 40 mm of foot travel is 10 mm of actuator travel, 10 000 counts.
        let a = Pantograph::axis(4.0, 1000.0, -1.0, 2048.0);
        assert_eq!(a.to_units(40.0), 2048.0 - 10_000.0);
        assert_eq!(a.to_coordinate(2048.0 - 10_000.0), 40.0);
    }

    proptest! {
        #[test]
        fn revolute_fk_of_ik_is_the_target(
            x in 150.0f64..550.0, y in 50.0f64..250.0, z in -520.0f64..-250.0, back in any::<bool>()
        ) {
            // This box is inside the leg's reach everywhere: every target has a solution.
            let knee = if back { Knee::Backward } else { Knee::Forward };
            let leg = Leg::Revolute(revolute(knee));
            let p = Vec3::new(x, y, z);
            let u = leg.to_actuators(p).unwrap();
            prop_assert!((leg.to_foot(u) - p).norm() < 1e-9, "{p} -> {u:?} -> {}", leg.to_foot(u));
        }

        #[test]
        fn pantograph_fk_of_ik_is_the_target(x in -300.0f64..300.0, y in -150.0f64..150.0, z in -491.0f64..-177.0) {
            let leg = Leg::Pantograph(Pantograph {
                map: [
                    Pantograph::axis(4.0, 4096.0 / 8.0, 1.0, 2048.0),
                    Pantograph::axis(3.0, 4096.0 / 8.0, -1.0, 1000.0),
                    Pantograph::axis(2.5, 4096.0 / 5.0, 1.0, -20_000.0),
                ],
                limits: [Limits { min: -1e4, max: 1e4 }; 3],
            });
            let p = Vec3::new(x, y, z);
            let u = leg.to_actuators(p).unwrap();
            prop_assert!((leg.to_foot(u) - p).norm() < 1e-9);
        }
    }
}
