//! Gait events (coordinator to logger and operators) and their wire codes.

use iceoryx2::prelude::*;
use wavecrab_gait::engine::EarlyBranch;
use wavecrab_gait::{Event, EventKind, StopReason};

use crate::VERSION;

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
    #[serde(deserialize_with = "crate::nan::array4")]
    #[schemars(with = "[Option<f64>; 4]")]
    pub values: [f64; 4],
    /// Number of this event in the run, from 1 (a gap means a lost event).
    pub seq: u64,
    /// The coordinator run ([`Setpoints::run_id`]).
    pub run_id: u64,
    /// Time of publication, CLOCK_MONOTONIC ns (set by the publisher; one clock for every
    /// process of the machine, so latencies between them are differences of these stamps).
    pub publish_mono_ns: u64,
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

impl EventCode {
    /// The kind of wire code `c`; `None` for an unknown one (a newer peer).
    pub fn from_code(c: u8) -> Option<Self> {
        Some(match c {
            1 => Self::LiftOff,
            2 => Self::TouchDown,
            3 => Self::NoContact,
            4 => Self::Contact,
            5 => Self::ExtraTransferEnd,
            6 => Self::HollowStep,
            7 => Self::HollowControl,
            8 => Self::ProtrusionControl,
            9 => Self::VelocityControl,
            10 => Self::Stop,
            11 => Self::Resume,
            _ => return None,
        })
    }
}

fn stop_code(r: StopReason) -> u8 {
    match r {
        StopReason::StrokeLimit => 1,
        StopReason::KinematicLimit => 2,
        StopReason::Stability => 3,
        StopReason::Deadlock => 4,
        StopReason::Operator => 5,
        StopReason::StepTooHigh => 6,
    }
}

fn stop_reason(c: u8) -> Option<StopReason> {
    Some(match c {
        1 => StopReason::StrokeLimit,
        2 => StopReason::KinematicLimit,
        3 => StopReason::Stability,
        4 => StopReason::Deadlock,
        5 => StopReason::Operator,
        6 => StopReason::StepTooHigh,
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
            publish_mono_ns: 0,
        };
        let (kind, code, values) = match e.kind {
            EventKind::LiftOff { stroke_mm } => (EventCode::LiftOff, 0, [stroke_mm, 0.0, 0.0, 0.0]),
            EventKind::TouchDown { early, early_mm } => (EventCode::TouchDown, early as u8, [early_mm, 0.0, 0.0, 0.0]),
            EventKind::NoContact => (EventCode::NoContact, 0, [0.0; 4]),
            EventKind::Contact => (EventCode::Contact, 0, [0.0; 4]),
            EventKind::ExtraTransferEnd => (EventCode::ExtraTransferEnd, 0, [0.0; 4]),
            EventKind::HollowStep { step, stroke_mm } => (EventCode::HollowStep, 0, [step as f64, stroke_mm, 0.0, 0.0]),
            EventKind::HollowControl { stroke_mm, prev_stroke_mm, h_e_mm, steps, start_t_s } => {
                (EventCode::HollowControl, steps.min(255) as u8, [stroke_mm, prev_stroke_mm, h_e_mm, start_t_s])
            }
            EventKind::ProtrusionControl { stroke_mm, t_m_s, branch } => {
                (EventCode::ProtrusionControl, branch.code(), [stroke_mm, t_m_s, 0.0, 0.0])
            }
            EventKind::VelocityControl { mu, period_s, speed_mm_s } => {
                (EventCode::VelocityControl, 0, [mu, period_s, speed_mm_s, 0.0])
            }
            EventKind::Stop { reason, detail_mm } => {
                (EventCode::Stop, stop_code(reason), [detail_mm[0], detail_mm[1], 0.0, 0.0])
            }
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
        let kind = match EventCode::from_code(self.kind)? {
            EventCode::LiftOff => EventKind::LiftOff { stroke_mm: v[0] },
            EventCode::TouchDown => EventKind::TouchDown { early: self.code != 0, early_mm: v[0] },
            EventCode::NoContact => EventKind::NoContact,
            EventCode::Contact => EventKind::Contact,
            EventCode::ExtraTransferEnd => EventKind::ExtraTransferEnd,
            EventCode::HollowStep => EventKind::HollowStep { step: v[0] as u32, stroke_mm: v[1] },
            EventCode::HollowControl => EventKind::HollowControl {
                stroke_mm: v[0],
                prev_stroke_mm: v[1],
                h_e_mm: v[2],
                steps: self.code as u32,
                start_t_s: v[3],
            },
            EventCode::ProtrusionControl => EventKind::ProtrusionControl {
                stroke_mm: v[0],
                t_m_s: v[1],
                branch: EarlyBranch::from_code(self.code)?,
            },
            EventCode::VelocityControl => EventKind::VelocityControl { mu: v[0], period_s: v[1], speed_mm_s: v[2] },
            EventCode::Stop => EventKind::Stop { reason: stop_reason(self.code)?, detail_mm: [v[0], v[1]] },
            EventCode::Resume => EventKind::Resume,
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
