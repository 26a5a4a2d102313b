//! # wavecrab-sim
//!
//! The offline simulator: a simulated plant on a terrain of foothold cells, scenario files,
//! the lockstep runner that drives the gait engine with it, and plots of the result.

#![forbid(unsafe_code)]
#![warn(missing_docs)]

pub mod plant;
pub mod plot;
pub mod runner;
pub mod scenario;
pub mod terrain;

pub use plant::{Plant, PlantLimits};
pub use runner::{run, Report, RunOptions};
pub use scenario::Scenario;
pub use terrain::Terrain;
