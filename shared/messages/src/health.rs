//! Health of every process, and the coordinator's configuration as it runs.

use iceoryx2::prelude::*;
use wavecrab_gait::{GaitMode, LegState};

use crate::{PointMm, MAX_LEGS};

/// Which process a [`Health`] sample comes from.
pub mod process {
    /// The coordinator.
    pub const COORDINATOR: u8 = 1;
    /// The servo bridge.
    pub const SERVO_BRIDGE: u8 = 2;
    /// The contact monitor.
    pub const CONTACT_MONITOR: u8 = 3;
    /// The logger.
    pub const LOGGER: u8 = 4;
    /// The front door (`wavecrab run`): in lockstep, how far it has measured the walk.
    pub const FRONT_DOOR: u8 = 5;
    /// Name of a process code.
    pub fn name(code: u8) -> &'static str {
        match code {
            COORDINATOR => "coordinator",
            SERVO_BRIDGE => "servo-bridge",
            CONTACT_MONITOR => "contact-monitor",
            LOGGER => "logger",
            FRONT_DOOR => "run",
            _ => "unknown",
        }
    }
}

/// States in [`Health`].
pub mod state {
    /// Starting up.
    pub const STARTING: u8 = 0;
    /// Running its loop.
    pub const RUNNING: u8 = 1;
    /// Holding (stopped gait, safe hold).
    pub const HOLDING: u8 = 2;
    /// Faulted.
    pub const FAULT: u8 = 3;
    /// Shutting down.
    pub const STOPPING: u8 = 4;
}

/// Why a process holds or faults ([`Health::reason`]).
pub mod reason {
    /// Nothing to report.
    pub const NONE: u8 = 0;
    /// Servo bridge: no fresh setpoints for the dead-man time; the legs hold.
    pub const NO_SETPOINTS: u8 = 1;
    /// Coordinator: no feedback (contact batches) for its timeout; the gait stops at the next
    /// four-leg stance.
    pub const NO_FEEDBACK: u8 = 2;
    /// Servo bridge: fresh setpoints do not start from the held pose; the legs keep holding.
    pub const START_MISMATCH: u8 = 3;
    /// Servo bridge: a target was NaN or outside the leg's working volume; that leg holds.
    pub const REJECTED_SETPOINT: u8 = 4;
    /// Servo bridge: the backend reported a fault.
    pub const BACKEND: u8 = 5;
    /// Contact monitor: a contact sensor read loaded on a foot in the air; that leg's
    /// touch-downs are detected from its tracking error from then on.
    pub const SENSOR_STUCK: u8 = 6;
    /// Servo bridge: a bus device failed too often (or a drive was lost); the bridge holds
    /// the legs until it is restarted ([`super::Health::fault_device`] names the device).
    pub const SAFE_HOLD: u8 = 7;
    /// Servo bridge: the coordinator runs faster than the hardware's buses are budgeted for;
    /// the legs hold.
    pub const OVER_BUDGET: u8 = 8;
    /// Servo bridge: the coordinator it followed ended its run (a normal stop); the legs
    /// hold where it left them.
    pub const COORDINATOR_STOPPED: u8 = 9;
    /// Servo bridge: a publish, receive or connection update failed inside its loop; the
    /// bridge holds the legs (its buses keep cycling) until it is restarted.
    pub const IPC_FAILED: u8 = 10;

    /// Whether a reason code is a fault (logged as a warning) rather than a normal state.
    pub fn is_fault(code: u8) -> bool {
        !matches!(code, NONE | COORDINATOR_STOPPED)
    }

    /// A short name of a reason code.
    pub fn name(code: u8) -> &'static str {
        match code {
            NONE => "none",
            NO_SETPOINTS => "no setpoints",
            NO_FEEDBACK => "no feedback",
            START_MISMATCH => "setpoints do not start from the held pose",
            REJECTED_SETPOINT => "setpoint rejected",
            BACKEND => "backend fault",
            SENSOR_STUCK => "a contact sensor is stuck (reads loaded in the air)",
            SAFE_HOLD => "safe hold: a bus device failed",
            OVER_BUDGET => "the loop rate is over the bus budget",
            COORDINATOR_STOPPED => "holding: the coordinator ended its run",
            IPC_FAILED => "safe hold: inter-process communication failed",
            _ => "unknown",
        }
    }
}

/// Health of one process (topic [`Topic::Health`]), published about ten times a second.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
#[repr(C)]
pub struct Health {
    /// [`VERSION`].
    pub version: u32,
    /// [`process`] code.
    pub process: u8,
    /// [`state`] code.
    pub state: u8,
    /// Whether SCHED_FIFO, affinity and mlockall were all granted.
    pub rt_granted: u8,
    /// Last tick handled.
    pub tick: u64,
    /// Loop iterations so far.
    pub iterations: u64,
    /// Wake-ups later than one period.
    pub deadline_misses: u64,
    /// Wake-up lateness percentiles over the run, ns.
    pub lateness_p50_ns: u64,
    /// 99th percentile, ns.
    pub lateness_p99_ns: u64,
    /// 99.9th percentile, ns.
    pub lateness_p999_ns: u64,
    /// Largest, ns.
    pub lateness_max_ns: u64,
    /// Samples lost by this process (logger: dropped per run; others: invalid inputs).
    pub dropped: u64,
    /// Heap allocations inside the control loop after warm-up (must stay 0).
    pub loop_allocations: u64,
    /// Why the process holds or faults ([`reason`] code, 0 for none).
    pub reason: u8,
    /// Heap allocations of the loop's housekeeping (connecting to a peer that joined or
    /// restarted), counted apart from `loop_allocations`.
    pub reconnect_allocations: u64,
    /// Longest housekeeping step of the loop, ns (it runs before the tick's work).
    pub reconnect_max_ns: u64,
    /// Servo bridge: failed bus exchanges so far (wrong CRC, no or late reply, short frame,
    /// status error, missed heartbeat), all devices.
    pub bus_errors: u64,
    /// Servo bridge: the bus (1-based, in the hardware description) of the device that
    /// caused a safe hold; 0: none.
    pub fault_bus: u8,
    /// Servo bridge: that device's ID (servo ID, CANopen node, motor ID).
    pub fault_device: u16,
    /// Servo bridge: duration of its bus cycles (all buses of a hardware description), ns:
    /// median, 99th percentile and largest; 0 without buses.
    pub bus_cycle_p50_ns: u64,
    /// 99th percentile, ns.
    pub bus_cycle_p99_ns: u64,
    /// Largest, ns.
    pub bus_cycle_max_ns: u64,
    /// Bus cycles longer than the hardware's loop period.
    pub bus_cycle_overruns: u64,
    /// Servo bridge: publishes, receives and connection updates that failed inside its loop.
    pub ipc_errors: u64,
    /// Servo bridge: setpoints skipped in real time for a newer one that was already there
    /// (after a stall the newest is driven, never the backlog back to back).
    pub skipped_setpoints: u64,
    /// Servo bridge: samples by which its feedback lags the tick it answers.
    pub feedback_delay_samples: u32,
    /// Servo bridge: its feedback is measured every this many ticks (0: not a bridge).
    pub feedback_every_ticks: u32,
    /// Contact monitor: fresh samples that confirm a touch-down or a lift.
    pub debounce: u32,
    /// Servo bridge: the landing tolerance its sensors call for, mm of descent; coordinator:
    /// the one in force.
    pub landing_tolerance_mm: f64,
    /// Coordinator: per leg, how early each touch-down was reported against its transfer's
    /// planned end, binned at [`LANDING_EDGES_MM`].
    pub landings: [LandingHistogram; MAX_LEGS],
    /// Coordinator: the transfers' vertical speed v_z, mm/s (mm of descent per second, to
    /// read the landing figures as times); 0: not the coordinator.
    pub vz_mm_s: f64,
    /// Time of publication, CLOCK_MONOTONIC ns (set by the publisher; one clock for every
    /// process of the machine, so latencies between them are differences of these stamps).
    pub publish_mono_ns: u64,
}

impl Health {
    /// Sets the loop's lateness figures from `lateness`: deadline misses and the wake-up
    /// lateness percentiles. Allocation-free.
    pub fn set_lateness(&mut self, lateness: &wavecrab_rt::Lateness) {
        let p = lateness.percentiles();
        self.deadline_misses = lateness.deadline_misses;
        self.lateness_p50_ns = p.p50_ns;
        self.lateness_p99_ns = p.p99_ns;
        self.lateness_p999_ns = p.p999_ns;
        self.lateness_max_ns = p.max_ns;
    }
}

/// Upper edges of the landing histogram's bins, mm of descent: how early a touch-down was
/// reported against its transfer's planned end (negative: late). Bin k holds values below
/// edge k and at or above edge k-1; the last bin the rest.
pub const LANDING_EDGES_MM: [f64; 8] = [-0.5, -0.1, -0.02, 0.0, 0.02, 0.1, 0.5, 2.0];
/// Bins of a [`LandingHistogram`].
pub const LANDING_BINS: usize = LANDING_EDGES_MM.len() + 1;

/// One leg's touch-downs against their planned ends (allocation-free).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[repr(C)]
pub struct LandingHistogram {
    /// Touch-downs per bin of [`LANDING_EDGES_MM`].
    pub counts: [u32; LANDING_BINS],
    /// Touch-downs taken as on time.
    pub on_time: u32,
    /// Touch-downs taken as early contacts (protrusion control).
    pub early: u32,
    /// Earliest on-time touch-down, mm of descent (its margin to a spurious early contact
    /// is the tolerance minus this); NaN: none yet.
    #[serde(deserialize_with = "crate::nan::f64")]
    #[schemars(with = "Option<f64>")]
    pub on_time_early_max_mm: f64,
    /// Latest touch-down, mm of descent after the planned end (positive); NaN: none late.
    #[serde(deserialize_with = "crate::nan::f64")]
    #[schemars(with = "Option<f64>")]
    pub late_max_mm: f64,
}

impl Default for LandingHistogram {
    fn default() -> Self {
        Self { counts: [0; LANDING_BINS], on_time: 0, early: 0, on_time_early_max_mm: f64::NAN, late_max_mm: f64::NAN }
    }
}

impl LandingHistogram {
    /// Counts a touch-down reported `early_mm` before its planned end (NaN: a blind one,
    /// not counted), taken as early or on time.
    pub fn add(&mut self, early_mm: f64, early: bool) {
        if early_mm.is_nan() {
            return;
        }
        let bin = LANDING_EDGES_MM.iter().position(|e| early_mm < *e).unwrap_or(LANDING_BINS - 1);
        self.counts[bin] += 1;
        if early {
            self.early += 1;
        } else {
            self.on_time += 1;
            if self.on_time_early_max_mm.is_nan() || early_mm > self.on_time_early_max_mm {
                self.on_time_early_max_mm = early_mm;
            }
        }
        if early_mm < 0.0 && (self.late_max_mm.is_nan() || -early_mm > self.late_max_mm) {
            self.late_max_mm = -early_mm;
        }
    }

    /// Touch-downs counted.
    pub fn total(&self) -> u32 {
        self.on_time + self.early
    }
}

/// The coordinator's settings (topic [`Topic::Config`]): what a replay needs besides the
/// scenario. Published at start and then every second, so a late or restarted logger has it.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
#[repr(C)]
pub struct CoordinatorConfig {
    /// [`VERSION`].
    pub version: u32,
    /// Legs in use.
    pub legs: u32,
    /// Loop rate in gait time, Hz.
    pub tick_hz: f64,
    /// Gait time per wall-clock time (1: real time).
    pub time_scale: f64,
    /// Ticks by which contact reports may arrive late and still be applied exactly.
    pub contact_latency_ticks: u32,
    /// 1 lockstep, 0 wall clock.
    pub lockstep: u8,
    /// This run ([`Setpoints::run_id`]).
    pub run_id: u64,
    /// Feet at start (the measured pose the run began from), body frame.
    pub start_pose_mm: [PointMm; MAX_LEGS],
    /// Per leg, 1 when that foot bore load at start.
    pub start_loaded: [u8; MAX_LEGS],
    /// Ticks spent moving the feet from `start_pose_mm` to the gait's initial pose, one leg
    /// at a time, before the gait's first tick (0: the robot stood in the initial pose).
    pub reposition_ticks: u64,
    /// The landing tolerance in force, mm of descent (the engine's on-time window).
    pub landing_tolerance_mm: f64,
    /// The servo bridge's feedback delay, samples, that widened `contact_latency_ticks`.
    pub feedback_delay_samples: u32,
    /// The servo bridge's feedback period, ticks, that widened it.
    pub feedback_every_ticks: u32,
    /// The contact monitor's debounce, samples, that widened it.
    pub debounce: u32,
    /// Time of publication, CLOCK_MONOTONIC ns (set by the publisher; one clock for every
    /// process of the machine, so latencies between them are differences of these stamps).
    pub publish_mono_ns: u64,
}

/// Leg state code.
pub fn leg_state_code(s: LegState) -> u8 {
    match s {
        LegState::Support => 0,
        LegState::Transfer => 1,
        LegState::ExtraTransfer => 2,
    }
}

/// The leg state of a wire code ([`leg_state_code`]'s inverse); `None` for a code no
/// version writes.
pub fn leg_state_of(code: u8) -> Option<LegState> {
    match code {
        0 => Some(LegState::Support),
        1 => Some(LegState::Transfer),
        2 => Some(LegState::ExtraTransfer),
        _ => None,
    }
}

/// Gait mode code.
pub fn mode_code(m: GaitMode) -> u8 {
    match m {
        GaitMode::Walking => 0,
        GaitMode::HollowControl => 1,
        GaitMode::Stopped => 2,
        GaitMode::Halted => 3,
        GaitMode::Repositioning => 4,
    }
}
