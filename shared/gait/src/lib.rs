//! # wavecrab-gait
//!
//! The terrain-adaptive wave-crab gait of Jiménez and González de Santos (IJRR 16(3), 1997) as a
//! pure, deterministic state machine. One module per concept of the paper:
//!
//! | module | paper |
//! |---|---|
//! | [`geometry`] | working areas and centres, crab frame, stroke (eqs 1-4) |
//! | [`timing`] | wave-gait phases, transfer trajectory and return time (eqs 5-9) |
//! | [`control`] | bounds of stroke control and velocity control (eqs 12-16) |
//! | [`hollow`] | hollow control, straight extra-transfer (eqs 17-23) |
//! | [`protrusion`] | protrusion control (eqs 24-27) |
//! | [`stability`] | longitudinal stability margin |
//! | [`engine`] | the state machine that combines them |
//! | [`reposition`] | starting from a measured pose (not in the paper) |
//! | [`sensor`] | reading landings from real sensors: tolerance and confirmation delay (not in the paper) |
//!
//! The crate reads no clock, does no I/O and allocates nothing per tick.

#![forbid(unsafe_code)]
#![warn(missing_docs)]

pub mod control;
pub mod engine;
pub mod gait;
pub mod geometry;
pub mod hollow;
pub mod params;
pub mod protrusion;
pub mod reposition;
pub mod sensor;
pub mod stability;
pub mod timing;
pub mod walk;

/// Most legs a gait may have (2n ≤ 8).
pub const MAX_LEGS: usize = 8;

pub use engine::{
    ContactReport, Core, Engine, EngineStats, Event, EventKind, GaitMode, LegState, Plane, StopReason, TickOutput,
};
pub use gait::Gait;
pub use geometry::{Vec2, Vec3};
pub use params::{BasePlane, GaitParams, RawGait, SpeedError};
pub use reposition::{RepositionError, RepositionPlan, RepositionPlanner};
pub use sensor::SensorModel;
pub use walk::{CrabChange, CrabChangeError, Walk};
