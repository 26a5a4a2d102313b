//! # wavecrab-sim
//!
//! The offline simulator: a simulated plant on a terrain (foothold cells or world-frame
//! ground), scenario files,
//! the lockstep runner that drives the gait engine with it, and plots of the result.

#![forbid(unsafe_code)]
#![warn(missing_docs)]

pub mod measure;
pub mod plant;
#[cfg(feature = "plot")]
pub mod plot;
pub mod runner;

pub use plant::Plant;
pub use runner::{run, Report, RunOptions};
pub use wavecrab_scenario::{scenario, terrain, PlantLimits, Scenario, Terrain};
