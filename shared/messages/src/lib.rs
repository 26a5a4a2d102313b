//! # wavecrab-messages
//!
//! Every payload the wavecrab processes exchange over iceoryx2, and every service name. A
//! payload is `#[repr(C)]`, fixed-size and `ZeroCopySend`; each starts with the protocol
//! [`VERSION`], checked by the receiver. Service names are built here only, from the stack's
//! instance name, so several stacks can run side by side.

#![warn(missing_docs)]

pub mod ipc;

use iceoryx2::prelude::*;
use wavecrab_gait::engine::EarlyBranch;
use wavecrab_gait::{ContactReport, Event, EventKind, GaitMode, LegState, StopReason, Vec3};

pub use wavecrab_gait::MAX_LEGS;

/// Protocol version carried by every payload; a process refuses samples of another version.
pub const VERSION: u32 = 5;

/// A point in the body frame, mm.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
#[repr(C)]
pub struct PointMm {
    /// x, forward.
    #[serde(deserialize_with = "nan::f64")]
    #[schemars(with = "Option<f64>")]
    pub x: f64,
    /// y, left.
    #[serde(deserialize_with = "nan::f64")]
    #[schemars(with = "Option<f64>")]
    pub y: f64,
    /// z, up.
    #[serde(deserialize_with = "nan::f64")]
    #[schemars(with = "Option<f64>")]
    pub z: f64,
}

/// JSON has no NaN: serde_json writes it as `null`; these read `null` back as NaN.
mod nan {
    use serde::{Deserialize, Deserializer};

    pub fn f64<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }

    pub fn array<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; super::MAX_LEGS], D::Error> {
        let v = <[Option<f64>; super::MAX_LEGS]>::deserialize(d)?;
        Ok(v.map(|x| x.unwrap_or(f64::NAN)))
    }

    pub fn array4<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; 4], D::Error> {
        let v = <[Option<f64>; 4]>::deserialize(d)?;
        Ok(v.map(|x| x.unwrap_or(f64::NAN)))
    }
}

impl From<Vec3> for PointMm {
    fn from(v: Vec3) -> Self {
        Self { x: v.x, y: v.y, z: v.z }
    }
}

impl From<PointMm> for Vec3 {
    fn from(p: PointMm) -> Self {
        Vec3::new(p.x, p.y, p.z)
    }
}

impl PointMm {
    /// Whether every coordinate is finite.
    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite()
    }
}

/// Leg setpoints of one coordinator tick (topic [`Topic::Setpoints`]).
#[derive(
    Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
#[repr(C)]
pub struct Setpoints {
    /// [`VERSION`].
    pub version: u32,
    /// Legs in use.
    pub legs: u32,
    /// Coordinator tick.
    pub tick: u64,
    /// Gait time of the setpoints, s.
    pub t_s: f64,
    /// Foot targets, body frame.
    pub foot_mm: [PointMm; MAX_LEGS],
    /// Per leg: 0 support, 1 transfer, 2 extra-transfer.
    pub leg_state: [u8; MAX_LEGS],
    /// Local phase of each leg.
    pub local_phase: [f64; MAX_LEGS],
    /// Planned end of each leg's transfer, s (NaN: not in transfer; `null` when recorded).
    #[serde(deserialize_with = "nan::array")]
    #[schemars(with = "[Option<f64>; MAX_LEGS]")]
    pub landing_t_s: [f64; MAX_LEGS],
    /// Foot height at that planned end, body frame, mm (NaN: not in transfer).
    #[serde(deserialize_with = "nan::array")]
    #[schemars(with = "[Option<f64>; MAX_LEGS]")]
    pub landing_z_mm: [f64; MAX_LEGS],
    /// A touch-down this close above the planned end (mm of descent) is on time; only an
    /// earlier one is an early contact.
    pub landing_tolerance_mm: f64,
    /// Gait stroke, mm.
    pub stroke_mm: f64,
    /// Period, s.
    pub period_s: f64,
    /// Body speed, mm/s.
    pub speed_mm_s: f64,
    /// LSM, mm.
    pub lsm_mm: f64,
    /// Body travel since start, mm.
    pub travel_mm: f64,
    /// Gait time (cycles).
    pub gait_time: f64,
    /// 0 walking, 1 hollow control, 2 stopped, 3 halted, 4 repositioning (before the gait).
    pub mode: u8,
    /// Engine inputs of this tick, for replay: the contact batches of every feedback tick up
    /// to this one were applied before the tick was computed.
    pub contacts_through_tick: u64,
    /// Engine inputs of this tick, for replay: operator commands applied before it was
    /// computed ([`command_kind`], 0 for none), in order.
    pub commands_applied: [u8; 4],
    /// Values of `commands_applied` (mm/s for a speed).
    pub command_values: [f64; 4],
    /// The coordinator run that computed them (its start time, ns since the Unix epoch): a
    /// restarted coordinator counts ticks from 1 again under a new run.
    pub run_id: u64,
    /// Wall-clock time of publication, ns since the Unix epoch (set by the publisher).
    pub publish_ns: u64,
}

/// Servo feedback of one tick (topic [`Topic::Feedback`]).
#[derive(
    Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
#[repr(C)]
pub struct Feedback {
    /// [`VERSION`].
    pub version: u32,
    /// Legs in use.
    pub legs: u32,
    /// Tick of the setpoints this answers.
    pub tick: u64,
    /// Time at the end of the tick, s.
    pub t_s: f64,
    /// The tick at whose end the values below were measured: `tick` minus the feedback
    /// delay, or earlier where the bus measures only every k-th tick (a repeated value is
    /// not a new measurement). 0: unknown, taken as `tick`.
    pub sample_tick: u64,
    /// Time of that measurement, s.
    pub sample_t_s: f64,
    /// Measured foot positions, body frame.
    pub foot_mm: [PointMm; MAX_LEGS],
    /// Foot contact force, N (a switch reports 0 or its nominal force).
    pub contact_force_n: [f64; MAX_LEGS],
    /// Time of the last rising edge of the contact sensor, s (NaN: none this tick). Sensors
    /// with hardware timestamps fill it; others leave NaN and the tick time is used.
    /// Recorded as `null` when NaN.
    #[serde(deserialize_with = "nan::array")]
    #[schemars(with = "[Option<f64>; MAX_LEGS]")]
    pub contact_edge_t_s: [f64; MAX_LEGS],
    /// Per-axis status bits per leg (0: healthy).
    pub axis_fault: [u32; MAX_LEGS],
    /// 1: the bridge holds the legs (no setpoints are being followed) and reports their
    /// state; `tick` is then the last tick it carried out. Not a contact-detection sample.
    pub holding: u8,
    /// The coordinator run of the setpoints of `tick` ([`Setpoints::run_id`]).
    pub run_id: u64,
    /// The servo bridge process that sent it (its start time, ns since the Unix epoch).
    pub source_id: u64,
    /// Feedback samples this bridge process sent, this one included (a gap is a lost one).
    pub seq: u64,
    /// Wall-clock time of publication, ns since the Unix epoch (set by the publisher).
    pub publish_ns: u64,
}

/// Kinds of [`ContactEvent`].
pub mod contact_kind {
    /// A foot touched down (on time or early: the engine tells which).
    pub const TOUCH_DOWN: u8 = 1;
    /// A foot touched down before its transfer should have ended.
    pub const EARLY_CONTACT: u8 = 2;
    /// A transfer ended with the foot in the air.
    pub const NO_CONTACT: u8 = 3;
}

/// One contact event.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
#[repr(C)]
pub struct ContactEvent {
    /// Leg, 1-based.
    pub leg: u8,
    /// [`contact_kind`].
    pub kind: u8,
    /// When it happened, s.
    pub t_s: f64,
    /// Where, body frame.
    pub pos_mm: PointMm,
}

/// Everything the contact monitor concluded from one feedback sample (topic
/// [`Topic::Contacts`]). Sent for every feedback tick, with or without events, so that a
/// lockstep coordinator knows when a tick is complete.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
#[repr(C)]
pub struct ContactBatch {
    /// [`VERSION`].
    pub version: u32,
    /// Events in `events`.
    pub count: u32,
    /// Tick of the feedback.
    pub tick: u64,
    /// The events.
    pub events: [ContactEvent; MAX_LEGS],
    /// The coordinator run of the feedback it was concluded from ([`Setpoints::run_id`]).
    pub run_id: u64,
    /// The contact monitor process that sent it (its start time, ns since the Unix epoch).
    pub source_id: u64,
    /// Batches this monitor process sent, this one included (a gap is a lost one).
    pub seq: u64,
    /// Wall-clock time of publication, ns since the Unix epoch (set by the publisher).
    pub publish_ns: u64,
}

impl ContactBatch {
    /// The touch-downs as engine inputs (no-contact events are informative: the engine
    /// decides hollow control itself at the end of each transfer).
    pub fn touchdowns(&self, out: &mut [ContactReport; MAX_LEGS]) -> usize {
        let mut n = 0;
        for e in &self.events[..(self.count as usize).min(MAX_LEGS)] {
            if e.kind == contact_kind::TOUCH_DOWN || e.kind == contact_kind::EARLY_CONTACT {
                out[n] = ContactReport {
                    leg: e.leg,
                    t_s: e.t_s,
                    pos_mm: e.pos_mm.into(),
                };
                n += 1;
            }
        }
        n
    }
}

/// A committed gait event (topic [`Topic::GaitEvents`]): [`wavecrab_gait::Event`] in a fixed
/// layout.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
#[repr(C)]
pub struct GaitEvent {
    /// [`VERSION`].
    pub version: u32,
    /// [`EventCode`] as u8.
    pub kind: u8,
    /// Leg, 1-based, 0 for the gait.
    pub leg: u8,
    /// Kind-specific code (stop reason, early-contact branch, touch-down early flag).
    pub code: u8,
    /// Coordinator tick at which the event became final.
    pub tick: u64,
    /// Time, s.
    pub t_s: f64,
    /// Gait time.
    pub gait_time: f64,
    /// LSM before, mm.
    pub lsm_before_mm: f64,
    /// LSM after, mm.
    pub lsm_after_mm: f64,
    /// Kind-specific values (see [`GaitEvent::from_event`]; NaN, recorded as `null`, where a
    /// value is unknown: a blind touch-down's `early_mm`).
    #[serde(deserialize_with = "nan::array4")]
    #[schemars(with = "[Option<f64>; 4]")]
    pub values: [f64; 4],
    /// Number of this event in the run, from 1 (a gap means a lost event).
    pub seq: u64,
    /// The coordinator run ([`Setpoints::run_id`]).
    pub run_id: u64,
    /// Wall-clock time of publication, ns since the Unix epoch (set by the publisher).
    pub publish_ns: u64,
}

/// Event kinds on the wire.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EventCode {
    /// [`EventKind::LiftOff`].
    LiftOff = 1,
    /// [`EventKind::TouchDown`].
    TouchDown,
    /// [`EventKind::NoContact`].
    NoContact,
    /// [`EventKind::Contact`].
    Contact,
    /// [`EventKind::ExtraTransferEnd`].
    ExtraTransferEnd,
    /// [`EventKind::HollowStep`].
    HollowStep,
    /// [`EventKind::HollowControl`].
    HollowControl,
    /// [`EventKind::ProtrusionControl`].
    ProtrusionControl,
    /// [`EventKind::VelocityControl`].
    VelocityControl,
    /// [`EventKind::Stop`].
    Stop,
    /// [`EventKind::Resume`].
    Resume,
}

fn stop_code(r: StopReason) -> u8 {
    match r {
        StopReason::StrokeLimit => 1,
        StopReason::KinematicLimit => 2,
        StopReason::Stability => 3,
        StopReason::Deadlock => 4,
        StopReason::Operator => 5,
    }
}

fn stop_reason(c: u8) -> Option<StopReason> {
    Some(match c {
        1 => StopReason::StrokeLimit,
        2 => StopReason::KinematicLimit,
        3 => StopReason::Stability,
        4 => StopReason::Deadlock,
        5 => StopReason::Operator,
        _ => return None,
    })
}

impl GaitEvent {
    /// Encodes an engine event.
    pub fn from_event(tick: u64, e: &Event) -> Self {
        let mut m = GaitEvent {
            version: VERSION,
            kind: 0,
            leg: e.leg,
            code: 0,
            tick,
            t_s: e.t_s,
            gait_time: e.gait_time,
            lsm_before_mm: e.lsm_before_mm,
            lsm_after_mm: e.lsm_after_mm,
            values: [0.0; 4],
            seq: 0,
            run_id: 0,
            publish_ns: 0,
        };
        let (kind, code, values) = match e.kind {
            EventKind::LiftOff { stroke_mm } => (EventCode::LiftOff, 0, [stroke_mm, 0.0, 0.0, 0.0]),
            EventKind::TouchDown { early, early_mm } => (EventCode::TouchDown, early as u8, [early_mm, 0.0, 0.0, 0.0]),
            EventKind::NoContact => (EventCode::NoContact, 0, [0.0; 4]),
            EventKind::Contact => (EventCode::Contact, 0, [0.0; 4]),
            EventKind::ExtraTransferEnd => (EventCode::ExtraTransferEnd, 0, [0.0; 4]),
            EventKind::HollowStep { step, stroke_mm } => (EventCode::HollowStep, 0, [step as f64, stroke_mm, 0.0, 0.0]),
            EventKind::HollowControl {
                stroke_mm,
                prev_stroke_mm,
                h_e_mm,
                steps,
                start_t_s,
            } => (
                EventCode::HollowControl,
                steps.min(255) as u8,
                [stroke_mm, prev_stroke_mm, h_e_mm, start_t_s],
            ),
            EventKind::ProtrusionControl {
                stroke_mm,
                t_m_s,
                branch,
            } => (
                EventCode::ProtrusionControl,
                branch.code(),
                [stroke_mm, t_m_s, 0.0, 0.0],
            ),
            EventKind::VelocityControl {
                mu,
                period_s,
                speed_mm_s,
            } => (EventCode::VelocityControl, 0, [mu, period_s, speed_mm_s, 0.0]),
            EventKind::Stop { reason } => (EventCode::Stop, stop_code(reason), [0.0; 4]),
            EventKind::Resume => (EventCode::Resume, 0, [0.0; 4]),
        };
        m.kind = kind as u8;
        m.code = code;
        m.values = values;
        m
    }

    /// Decodes into an engine event; `None` for an unknown kind (a newer peer).
    pub fn to_event(&self) -> Option<Event> {
        let v = self.values;
        let kind = match self.kind {
            1 => EventKind::LiftOff { stroke_mm: v[0] },
            2 => EventKind::TouchDown {
                early: self.code != 0,
                early_mm: v[0],
            },
            3 => EventKind::NoContact,
            4 => EventKind::Contact,
            5 => EventKind::ExtraTransferEnd,
            6 => EventKind::HollowStep {
                step: v[0] as u32,
                stroke_mm: v[1],
            },
            7 => EventKind::HollowControl {
                stroke_mm: v[0],
                prev_stroke_mm: v[1],
                h_e_mm: v[2],
                steps: self.code as u32,
                start_t_s: v[3],
            },
            8 => EventKind::ProtrusionControl {
                stroke_mm: v[0],
                t_m_s: v[1],
                branch: EarlyBranch::from_code(self.code)?,
            },
            9 => EventKind::VelocityControl {
                mu: v[0],
                period_s: v[1],
                speed_mm_s: v[2],
            },
            10 => EventKind::Stop {
                reason: stop_reason(self.code)?,
            },
            11 => EventKind::Resume,
            _ => return None,
        };
        Some(Event {
            t_s: self.t_s,
            gait_time: self.gait_time,
            leg: self.leg,
            kind,
            lsm_before_mm: self.lsm_before_mm,
            lsm_after_mm: self.lsm_after_mm,
        })
    }
}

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
    /// Name of a process code.
    pub fn name(code: u8) -> &'static str {
        match code {
            COORDINATOR => "coordinator",
            SERVO_BRIDGE => "servo-bridge",
            CONTACT_MONITOR => "contact-monitor",
            LOGGER => "logger",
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
    /// Wall-clock time of publication, ns since the Unix epoch (set by the publisher).
    pub publish_ns: u64,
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
    #[serde(deserialize_with = "nan::f64")]
    #[schemars(with = "Option<f64>")]
    pub on_time_early_max_mm: f64,
    /// Latest touch-down, mm of descent after the planned end (positive); NaN: none late.
    #[serde(deserialize_with = "nan::f64")]
    #[schemars(with = "Option<f64>")]
    pub late_max_mm: f64,
}

impl Default for LandingHistogram {
    fn default() -> Self {
        Self {
            counts: [0; LANDING_BINS],
            on_time: 0,
            early: 0,
            on_time_early_max_mm: f64::NAN,
            late_max_mm: f64::NAN,
        }
    }
}

impl LandingHistogram {
    /// Counts a touch-down reported `early_mm` before its planned end (NaN: a blind one,
    /// not counted), taken as early or on time.
    pub fn add(&mut self, early_mm: f64, early: bool) {
        if early_mm.is_nan() {
            return;
        }
        let bin = LANDING_EDGES_MM
            .iter()
            .position(|e| early_mm < *e)
            .unwrap_or(LANDING_BINS - 1);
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
    /// Wall-clock time of publication, ns since the Unix epoch (set by the publisher).
    pub publish_ns: u64,
}

/// A payload that can be published: the publisher stamps its wall-clock publication time.
pub trait Payload: core::fmt::Debug + Copy + Default + ZeroCopySend + 'static {
    /// Sets the publication time, ns since the Unix epoch.
    fn set_publish_ns(&mut self, ns: u64);
}

macro_rules! stamped {
    ($($t:ty),*) => {$(
        impl Payload for $t {
            fn set_publish_ns(&mut self, ns: u64) {
                self.publish_ns = ns;
            }
        }
    )*};
}
stamped!(Setpoints, Feedback, ContactBatch, GaitEvent, Health, CoordinatorConfig);

/// Wall-clock time, ns since the Unix epoch (a vDSO clock read: no system call, no allocation).
pub fn wall_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

impl Setpoints {
    /// The setpoints of an engine tick (engine-input fields left empty).
    pub fn from_output(out: &wavecrab_gait::TickOutput) -> Self {
        let mut s = Setpoints {
            version: VERSION,
            legs: out.legs as u32,
            tick: out.tick,
            t_s: out.t_s,
            stroke_mm: out.stroke_mm,
            period_s: out.period_s,
            speed_mm_s: out.speed_mm_s,
            lsm_mm: out.lsm_mm,
            travel_mm: out.travel_mm,
            gait_time: out.gait_time,
            mode: mode_code(out.mode),
            landing_t_s: out.landing_t_s,
            landing_z_mm: out.landing_z_mm,
            landing_tolerance_mm: out.landing_tolerance_mm,
            ..Setpoints::default()
        };
        for i in 0..out.legs {
            s.foot_mm[i] = PointMm::from(out.setpoints_mm[i]);
            s.leg_state[i] = leg_state_code(out.leg_state[i]);
            s.local_phase[i] = out.local_phase[i];
        }
        s
    }
}

/// Operator requests (service [`Topic::Commands`], request-response).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct Command {
    /// [`VERSION`].
    pub version: u32,
    /// [`command_kind`].
    pub kind: u8,
    /// Value for set commands (mm/s, degrees).
    pub value: f64,
}

/// Kinds of [`Command`].
pub mod command_kind {
    /// Start (or resume after a stop).
    pub const START: u8 = 1;
    /// Stop at the next four-leg stance and hold.
    pub const STOP: u8 = 2;
    /// Set the body speed, mm/s, at the next cycle boundary.
    pub const SET_SPEED: u8 = 3;
    /// Set the crab angle, degrees (while stopped).
    pub const SET_CRAB_ANGLE: u8 = 4;
    /// Not an operator command, recorded as an engine input: contact feedback lost (value 1)
    /// or back (value 0); see `Engine::assume_ground`.
    pub const ASSUME_GROUND: u8 = 5;
}

/// Reply to a [`Command`].
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct CommandReply {
    /// [`VERSION`].
    pub version: u32,
    /// 1 accepted, 0 rejected.
    pub accepted: u8,
    /// Bytes used in `reason`.
    pub reason_len: u32,
    /// Why it was rejected (UTF-8).
    pub reason: [u8; 192],
}

impl Default for CommandReply {
    fn default() -> Self {
        Self {
            version: VERSION,
            accepted: 0,
            reason_len: 0,
            reason: [0; 192],
        }
    }
}

impl CommandReply {
    /// A reply with a reason (cut to fit).
    pub fn new(accepted: bool, reason: &str) -> Self {
        let mut r = Self {
            accepted: accepted as u8,
            ..Self::default()
        };
        let mut n = reason.len().min(r.reason.len());
        while !reason.is_char_boundary(n) {
            n -= 1;
        }
        r.reason[..n].copy_from_slice(&reason.as_bytes()[..n]);
        r.reason_len = n as u32;
        r
    }

    /// The reason text.
    pub fn reason(&self) -> &str {
        let n = (self.reason_len as usize).min(self.reason.len());
        core::str::from_utf8(&self.reason[..n]).unwrap_or("")
    }
}

/// The stack's services.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Topic {
    /// [`Setpoints`], coordinator → servo bridge, logger.
    Setpoints,
    /// [`Feedback`], servo bridge → contact monitor, coordinator, logger.
    Feedback,
    /// [`ContactBatch`], contact monitor → coordinator, logger.
    Contacts,
    /// [`GaitEvent`], coordinator → logger, front door.
    GaitEvents,
    /// [`Health`], every process → logger, front door.
    Health,
    /// [`Command`] / [`CommandReply`], operator → coordinator.
    Commands,
    /// [`CoordinatorConfig`], coordinator → logger.
    Config,
}

impl Topic {
    /// Every publish-subscribe topic (what the logger records).
    pub const RECORDED: [Topic; 6] = [
        Topic::Setpoints,
        Topic::Feedback,
        Topic::Contacts,
        Topic::GaitEvents,
        Topic::Health,
        Topic::Config,
    ];

    /// Short name, as in recordings.
    pub fn name(self) -> &'static str {
        match self {
            Topic::Setpoints => "setpoints",
            Topic::Feedback => "feedback",
            Topic::Contacts => "contacts",
            Topic::GaitEvents => "gait_events",
            Topic::Health => "health",
            Topic::Commands => "commands",
            Topic::Config => "config",
        }
    }

    /// The iceoryx2 service name of this topic for stack `instance`.
    pub fn service(self, instance: &str) -> String {
        format!("wavecrab/{instance}/{}", self.name())
    }

    /// The event service that wakes the receivers of this topic.
    pub fn wakeup(self, instance: &str) -> String {
        format!("wavecrab/{instance}/{}/wakeup", self.name())
    }
}

/// A valid instance name: 1-32 characters of `[a-z0-9_-]`.
pub fn check_instance(name: &str) -> Result<(), String> {
    if name.is_empty()
        || name.len() > 32
        || !name
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'_')
    {
        return Err(format!(
            "instance name must be 1-32 characters of a-z, 0-9, '-' or '_', got {name:?}"
        ));
    }
    Ok(())
}

/// Leg state code.
pub fn leg_state_code(s: LegState) -> u8 {
    match s {
        LegState::Support => 0,
        LegState::Transfer => 1,
        LegState::ExtraTransfer => 2,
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gait_events_round_trip() {
        let kinds = [
            EventKind::LiftOff { stroke_mm: 512.0 },
            EventKind::TouchDown {
                early: true,
                early_mm: 12.5,
            },
            EventKind::NoContact,
            EventKind::Contact,
            EventKind::ExtraTransferEnd,
            EventKind::HollowStep {
                step: 3,
                stroke_mm: 512.0,
            },
            EventKind::HollowControl {
                stroke_mm: 528.0,
                prev_stroke_mm: 512.0,
                h_e_mm: 31.1,
                steps: 4,
                start_t_s: 72.1,
            },
            EventKind::ProtrusionControl {
                stroke_mm: 510.3,
                t_m_s: 0.57,
                branch: EarlyBranch::TransferForward,
            },
            EventKind::VelocityControl {
                mu: 1.2,
                period_s: 90.0,
                speed_mm_s: 7.5,
            },
            EventKind::Stop {
                reason: StopReason::Deadlock,
            },
            EventKind::Resume,
        ];
        for kind in kinds {
            let e = Event {
                t_s: 1.5,
                gait_time: 0.25,
                leg: 3,
                kind,
                lsm_before_mm: 10.0,
                lsm_after_mm: 5.0,
            };
            assert_eq!(GaitEvent::from_event(7, &e).to_event(), Some(e));
        }
    }

    #[test]
    fn landings_are_binned_with_their_extremes() {
        let mut h = LandingHistogram::default();
        h.add(0.004, false); // on time, just early: bin [0, 0.02)
        h.add(-0.03, false); // on time, late: bin [-0.1, -0.02)
        h.add(20.0, true); // a protrusion: the last bin
        h.add(f64::NAN, false); // blind: not counted
        assert_eq!((h.total(), h.on_time, h.early), (3, 2, 1));
        assert_eq!(h.counts[4], 1);
        assert_eq!(h.counts[2], 1);
        assert_eq!(h.counts[LANDING_BINS - 1], 1);
        assert_eq!(h.on_time_early_max_mm, 0.004);
        assert_eq!(h.late_max_mm, 0.03);
    }

    #[test]
    fn replies_cut_reasons_on_char_boundaries() {
        let long = "é".repeat(200);
        let r = CommandReply::new(false, &long);
        assert!(r.reason().len() <= 192 && r.reason().chars().all(|c| c == 'é'));
        assert_eq!(CommandReply::new(true, "ok").reason(), "ok");
    }

    #[test]
    fn nan_is_recorded_as_null_and_read_back_as_nan() {
        let mut fb = Feedback {
            contact_edge_t_s: [f64::NAN; MAX_LEGS],
            ..Feedback::default()
        };
        fb.foot_mm[0].z = f64::NAN;
        let text = serde_json::to_string(&fb).unwrap();
        assert!(text.contains("\"contact_edge_t_s\":[null,"), "{text}");
        let back: Feedback = serde_json::from_str(&text).unwrap();
        assert!(back.contact_edge_t_s.iter().all(|t| t.is_nan()) && back.foot_mm[0].z.is_nan());
        // The schema allows the null.
        let schema = serde_json::to_value(schemars::schema_for!(Feedback)).unwrap();
        let items = &schema["properties"]["contact_edge_t_s"]["items"];
        assert!(items.to_string().contains("null"), "{items}");
        // A blind touch-down has no early_mm: recorded as null, read back as NaN.
        let blind = Event {
            t_s: 1.0,
            gait_time: 0.1,
            leg: 2,
            kind: EventKind::TouchDown {
                early: false,
                early_mm: f64::NAN,
            },
            lsm_before_mm: 1.0,
            lsm_after_mm: 2.0,
        };
        let text = serde_json::to_string(&GaitEvent::from_event(3, &blind)).unwrap();
        let back: GaitEvent = serde_json::from_str(&text).unwrap();
        let Some(Event {
            kind: EventKind::TouchDown { early_mm, .. },
            ..
        }) = back.to_event()
        else {
            panic!("{text}")
        };
        assert!(early_mm.is_nan(), "{text}");
        // The setpoints' planned landings are NaN for legs not in transfer.
        let sp = Setpoints {
            landing_t_s: [f64::NAN; MAX_LEGS],
            landing_z_mm: [f64::NAN; MAX_LEGS],
            ..Setpoints::default()
        };
        let back: Setpoints = serde_json::from_str(&serde_json::to_string(&sp).unwrap()).unwrap();
        assert!(back.landing_t_s[0].is_nan() && back.landing_z_mm[7].is_nan());
    }

    #[test]
    fn publishers_stamp_every_payload() {
        fn stamp<T: Payload>(mut v: T) -> T {
            v.set_publish_ns(42);
            v
        }
        assert_eq!(stamp(Setpoints::default()).publish_ns, 42);
        assert_eq!(stamp(Feedback::default()).publish_ns, 42);
        assert_eq!(stamp(ContactBatch::default()).publish_ns, 42);
        assert_eq!(stamp(GaitEvent::default()).publish_ns, 42);
        assert_eq!(stamp(Health::default()).publish_ns, 42);
        assert_eq!(stamp(CoordinatorConfig::default()).publish_ns, 42);
    }

    #[test]
    fn service_names_carry_the_instance() {
        assert_eq!(Topic::Setpoints.service("sim-1"), "wavecrab/sim-1/setpoints");
        assert!(check_instance("robot_a").is_ok());
        assert!(check_instance("Robot A").is_err());
        assert!(check_instance("").is_err());
    }
}
