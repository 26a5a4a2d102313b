//! The channels the telemetry service serves, their schemas and their rates.
//!
//! | channel | what | rate |
//! |---|---|---|
//! | `/setpoints`, `/feedback`, `/contacts` | the topics, JSON, the recordings' JSON schemas | at most [`PER_TICK_HZ`] (every n-th sample) |
//! | `/gait_events`, `/health`, `/config` | the topics, JSON, the recordings' schemas | every sample |
//! | `/scene` | `foxglove.SceneUpdate` (protobuf) built from a sent setpoints sample | every [`SCENE_EVERY`]-th sent setpoints sample |
//! | `/tf` | `foxglove.FrameTransforms` (protobuf), `world` → `body` | with `/scene` |
//! | `/scalars` | [`Scalars`], JSON: what engineers plot | with `/setpoints` |
//! | `/telemetry` | [`Status`], JSON: the service's own counts | 1 Hz |

use std::collections::BTreeMap;

use schemars::JsonSchema;
use serde::Serialize;

/// The per-tick topics are sent at most this often, Hz (by their publication stamps).
pub const PER_TICK_HZ: f64 = 50.0;

/// One scene (and transform) per this many sent setpoints samples: 25 Hz.
pub const SCENE_EVERY: u64 = 2;

/// The JSON schema of `T` as the recordings carry it: `(name, schema text)`.
pub fn json_schema<T: JsonSchema>() -> (String, Vec<u8>) {
    let schema = schemars::schema_for!(T);
    (T::schema_name().into_owned(), serde_json::to_vec(&schema).expect("a schema serialises"))
}

/// One process's figures on `/scalars`.
#[derive(Debug, Clone, Copy, Default, Serialize, JsonSchema)]
pub struct ProcessScalars {
    /// Loop wake-up lateness p99, µs (the coordinator's; 0 for a process that is not paced).
    pub lateness_p99_us: f64,
    /// Deadline misses so far.
    pub deadline_misses: u64,
    /// Samples dropped so far.
    pub dropped: u64,
}

/// The scalars engineers watch, on `/scalars`.
#[derive(Debug, Clone, Default, Serialize, JsonSchema)]
pub struct Scalars {
    /// Coordinator tick.
    pub tick: u64,
    /// Engine time, s.
    pub t_s: f64,
    /// Longitudinal stability margin, mm.
    pub lsm_mm: f64,
    /// Stroke, mm.
    pub stroke_mm: f64,
    /// Body speed, mm/s.
    pub speed_mm_s: f64,
    /// Distance walked, mm.
    pub travel_mm: f64,
    /// Body height above its start (altitude control), mm.
    pub body_z_mm: f64,
    /// Gait mode: walking, hollow control, stopped, halted, repositioning.
    pub mode: String,
    /// Per process (coordinator, servo_bridge, contact_monitor, logger).
    pub processes: BTreeMap<String, ProcessScalars>,
}

/// The telemetry service's own counts, on `/telemetry`: what it sent, what its rates left
/// out and what it lost before it. A slow client's own queue drops its oldest messages
/// inside the `foxglove` SDK (0.30), which does not report how many: those are not counted.
#[derive(Debug, Clone, Default, Serialize, JsonSchema)]
pub struct Status {
    /// Connected clients.
    pub clients: usize,
    /// Messages handed to the server per channel.
    pub sent: BTreeMap<String, u64>,
    /// Per-tick samples left out by the documented rates (by design), per channel.
    pub decimated: BTreeMap<String, u64>,
    /// Samples the relay lost before they reached the service (gaps in tick numbers).
    pub lost_before: BTreeMap<String, u64>,
    /// Messages each client's bounded queue holds before the oldest are dropped.
    pub client_queue: usize,
    /// Operator commands offered as services.
    pub commands: bool,
}

/// A gait mode code's name.
pub fn mode_name(code: u8) -> &'static str {
    match code {
        0 => "walking",
        1 => "hollow control",
        2 => "stopped",
        3 => "halted",
        4 => "repositioning",
        _ => "unknown",
    }
}
