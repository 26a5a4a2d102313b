//! The terrain-adaptive gait as a deterministic state machine, by concept:
//!
//! | module | what |
//! |---|---|
//! | `event` | contact reports in, events out |
//! | `core` | the analytic state between events, the event loop, the transfer (eq 9) |
//! | `hollow` | hollow control (Section 5) |
//! | `protrusion` | protrusion control (Section 6) |
//! | `velocity` | velocity control (eqs 13-16) and speed changes |
//! | `altitude` | altitude control: the base plane fitted to the supports, the body kept H0 above it |
//! | `window` | [`Engine`]: the fixed tick and the latency window for contact reports |
//!
//! The equations themselves are stated once, in [`crate::timing`], [`crate::control`],
//! [`crate::hollow`] and [`crate::protrusion`]; this module only calls them.
//!
//! No heap allocation, no clock, no I/O.

mod altitude;
mod core;
mod event;
mod hollow;
mod plane;
mod protrusion;
mod velocity;
mod window;

pub use self::core::{initial_pose, Core, GaitMode, LegState};
pub use event::{cycle_of, ContactReport, EarlyBranch, Event, EventBuf, EventKind, StopReason, MAX_EVENTS_PER_TICK};
pub use plane::Plane;
pub use window::{Engine, EngineStats, TickOutput, MAX_LATENCY_TICKS, MAX_PENDING_CONTACTS};
