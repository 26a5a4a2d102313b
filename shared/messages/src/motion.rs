//! Setpoints (coordinator to bridge) and feedback (bridge to monitor and coordinator).

use iceoryx2::prelude::*;

use crate::{leg_state_code, mode_code, PointMm, MAX_LEGS, VERSION};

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
    #[serde(deserialize_with = "crate::nan::array")]
    #[schemars(with = "[Option<f64>; MAX_LEGS]")]
    pub landing_t_s: [f64; MAX_LEGS],
    /// Foot height at that planned end, body frame, mm (NaN: not in transfer).
    #[serde(deserialize_with = "crate::nan::array")]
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
    /// Body travel since start, mm (a path length: it goes on across a crab-angle change).
    pub travel_mm: f64,
    /// World x and y of the body origin, mm (the world frame is the body frame at the
    /// start; the body keeps its heading, the crab angle turns its direction of travel).
    #[serde(default)]
    pub body_xy_mm: [f64; 2],
    /// The crab angle the gait walks at, rad (changed by `ctl crab-angle`).
    #[serde(default)]
    pub crab_angle_rad: f64,
    /// Body height: world z of the body's origin above its start pose, mm (altitude
    /// control; 0 while the base plane stays fixed). Foot targets stay in the body frame.
    #[serde(default)]
    pub body_z_mm: f64,
    /// The base plane the body keeps H0 above (altitude control): z = `base_plane_z0_mm` +
    /// `base_plane_grad` · (x, y) in the world frame (the body frame at the start), mm.
    #[serde(default)]
    pub base_plane_z0_mm: f64,
    /// Its slope along world x and y, mm per mm.
    #[serde(default)]
    pub base_plane_grad: [f64; 2],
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
    /// Values of `commands_applied` (mm/s for a speed, degrees for a crab angle).
    pub command_values: [f64; 4],
    /// The coordinator run that computed them (its start time, ns since the Unix epoch): a
    /// restarted coordinator counts ticks from 1 again under a new run.
    pub run_id: u64,
    /// When the coordinator's loop woke for this tick (its period began, or in lockstep the
    /// contact batch it waited for came in), CLOCK_MONOTONIC ns; 0 if not known. A contact
    /// batch published before it waited for this tick; `publish_mono_ns` minus it is the
    /// tick's compute and send.
    #[serde(default)]
    pub tick_start_mono_ns: u64,
    /// The deadline the loop woke for at this tick, CLOCK_MONOTONIC ns; 0 in lockstep (the
    /// ticks are paced by the contact batches, not by a clock). `tick_start_mono_ns` minus it
    /// is the tick's wake-up lateness.
    #[serde(default)]
    pub tick_deadline_mono_ns: u64,
    /// Time of publication, CLOCK_MONOTONIC ns (set by the publisher; one clock for every
    /// process of the machine, so latencies between them are differences of these stamps).
    pub publish_mono_ns: u64,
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
    #[serde(deserialize_with = "crate::nan::array")]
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
    /// Time of publication, CLOCK_MONOTONIC ns (set by the publisher; one clock for every
    /// process of the machine, so latencies between them are differences of these stamps).
    pub publish_mono_ns: u64,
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
            body_xy_mm: out.body_xy_mm,
            crab_angle_rad: out.crab_angle_rad,
            body_z_mm: out.body_z_mm,
            base_plane_z0_mm: out.base_plane.z0_mm,
            base_plane_grad: out.base_plane.grad,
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
