//! Contact events (monitor to coordinator).

use iceoryx2::prelude::*;
use wavecrab_gait::ContactReport;

use crate::{PointMm, MAX_LEGS};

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
    /// Time of publication, CLOCK_MONOTONIC ns (set by the publisher; one clock for every
    /// process of the machine, so latencies between them are differences of these stamps).
    pub publish_mono_ns: u64,
}

impl ContactBatch {
    /// The touch-downs as engine inputs (no-contact events are informative: the engine
    /// decides hollow control itself at the end of each transfer).
    pub fn touchdowns(&self, out: &mut [ContactReport; MAX_LEGS]) -> usize {
        let mut n = 0;
        for e in &self.events[..(self.count as usize).min(MAX_LEGS)] {
            if e.kind == contact_kind::TOUCH_DOWN || e.kind == contact_kind::EARLY_CONTACT {
                out[n] = ContactReport { leg: e.leg, t_s: e.t_s, pos_mm: e.pos_mm.into() };
                n += 1;
            }
        }
        n
    }
}
