//! # wavecrab-telemetry
//!
//! What the telemetry service serves to Foxglove, as a library: the 3D scene of a tick
//! ([`scene`]), the channels and their documented rates ([`channels`]). The service
//! (`wavecrab-telemetry`) serves them live over the Foxglove WebSocket protocol;
//! `wavecrab log export --foxglove` writes the same into an MCAP file.

pub mod channels;
pub mod scene;
