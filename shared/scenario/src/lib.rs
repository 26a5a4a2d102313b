//! # wavecrab-scenario
//!
//! Scenario files: the gait (`[gait]`), the simulated robot's limits and sensor (`[plant]`),
//! the terrain of foothold cells (`[terrain]`) and the run (`[sim]`), checked whole with
//! every error at its file, line and key. The services read scenarios through this crate
//! without linking the simulator.

#![forbid(unsafe_code)]
#![warn(missing_docs)]

pub mod ground;
mod ground_parse;
pub mod scenario;
pub mod terrain;

pub use ground::{Feature, Ground};
pub use scenario::Scenario;
pub use terrain::Terrain;

/// Axis speed limits of the simulated legs.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PlantLimits {
    /// Per horizontal axis, mm/s.
    pub vxy_max_mm_s: f64,
    /// Vertical axis, mm/s.
    pub vz_max_mm_s: f64,
    /// Per-axis acceleration limit, mm/s² (`None`: none, the axis reaches its speed at once).
    pub accel_max_mm_s2: Option<f64>,
}
