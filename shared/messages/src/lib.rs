//! # wavecrab-messages
//!
//! Every payload the wavecrab processes exchange over iceoryx2, and every service name. A
//! payload is `#[repr(C)]`, fixed-size and `ZeroCopySend`; each starts with the protocol
//! [`VERSION`], checked by the receiver. Service names are built here only, from the stack's
//! instance name, so several stacks can run side by side.

#![warn(missing_docs)]

pub mod ipc;

mod command;
mod contact;
mod event;
mod health;
mod motion;
mod nan;
mod point;
mod topic;

pub use command::*;
pub use contact::*;
pub use event::*;
pub use health::*;
pub use motion::*;
pub use point::*;
pub use topic::*;

use iceoryx2::prelude::*;

pub use wavecrab_gait::MAX_LEGS;

/// Protocol version carried by every payload; a process refuses samples of another version.
pub const VERSION: u32 = 10;
/// A payload that can be published: the publisher stamps its publication time on the
/// monotonic clock ([`mono_ns`]).
pub trait Payload: core::fmt::Debug + Copy + Default + ZeroCopySend + 'static {
    /// Sets the publication time, CLOCK_MONOTONIC ns.
    fn set_publish_mono_ns(&mut self, ns: u64);
}

macro_rules! stamped {
    ($($t:ty),*) => {$(
        impl Payload for $t {
            fn set_publish_mono_ns(&mut self, ns: u64) {
                self.publish_mono_ns = ns;
            }
        }
    )*};
}
stamped!(Setpoints, Feedback, ContactBatch, GaitEvent, Health, CoordinatorConfig);

/// Monotonic time, CLOCK_MONOTONIC ns: the clock of latency stamps. It does not step when
/// the wall clock is set (NTP, an operator), and every process of the machine reads the same
/// one, so a difference of two stamps is a latency.
pub use wavecrab_rt::now_ns as mono_ns;

/// Wall-clock time, ns since the Unix epoch (a vDSO clock read: no system call, no allocation):
/// for recordings and run ids, never for latencies.
pub fn wall_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use wavecrab_gait::engine::EarlyBranch;
    use wavecrab_gait::{Event, EventKind, StopReason};

    #[test]
    fn gait_events_round_trip() {
        let kinds = [
            EventKind::LiftOff { stroke_mm: 512.0 },
            EventKind::TouchDown { early: true, early_mm: 12.5 },
            EventKind::NoContact,
            EventKind::Contact,
            EventKind::ExtraTransferEnd,
            EventKind::HollowStep { step: 3, stroke_mm: 512.0 },
            EventKind::HollowControl {
                stroke_mm: 528.0,
                prev_stroke_mm: 512.0,
                h_e_mm: 31.1,
                steps: 4,
                start_t_s: 72.1,
            },
            EventKind::ProtrusionControl { stroke_mm: 510.3, t_m_s: 0.57, branch: EarlyBranch::TransferForward },
            EventKind::VelocityControl { mu: 1.2, period_s: 90.0, speed_mm_s: 7.5 },
            EventKind::Stop { reason: StopReason::StepTooHigh, detail_mm: [210.5, 177.0] },
            EventKind::Resume,
        ];
        for kind in kinds {
            let e = Event { t_s: 1.5, gait_time: 0.25, leg: 3, kind, lsm_before_mm: 10.0, lsm_after_mm: 5.0 };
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
        let mut fb = Feedback { contact_edge_t_s: [f64::NAN; MAX_LEGS], ..Feedback::default() };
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
            kind: EventKind::TouchDown { early: false, early_mm: f64::NAN },
            lsm_before_mm: 1.0,
            lsm_after_mm: 2.0,
        };
        let text = serde_json::to_string(&GaitEvent::from_event(3, &blind)).unwrap();
        let back: GaitEvent = serde_json::from_str(&text).unwrap();
        let Some(Event { kind: EventKind::TouchDown { early_mm, .. }, .. }) = back.to_event() else { panic!("{text}") };
        assert!(early_mm.is_nan(), "{text}");
        // The setpoints' planned landings are NaN for legs not in transfer.
        let sp =
            Setpoints { landing_t_s: [f64::NAN; MAX_LEGS], landing_z_mm: [f64::NAN; MAX_LEGS], ..Setpoints::default() };
        let back: Setpoints = serde_json::from_str(&serde_json::to_string(&sp).unwrap()).unwrap();
        assert!(back.landing_t_s[0].is_nan() && back.landing_z_mm[7].is_nan());
    }

    #[test]
    fn publishers_stamp_every_payload() {
        fn stamp<T: Payload>(mut v: T) -> T {
            v.set_publish_mono_ns(42);
            v
        }
        assert_eq!(stamp(Setpoints::default()).publish_mono_ns, 42);
        assert_eq!(stamp(Feedback::default()).publish_mono_ns, 42);
        assert_eq!(stamp(ContactBatch::default()).publish_mono_ns, 42);
        assert_eq!(stamp(GaitEvent::default()).publish_mono_ns, 42);
        assert_eq!(stamp(Health::default()).publish_mono_ns, 42);
        assert_eq!(stamp(CoordinatorConfig::default()).publish_mono_ns, 42);
    }

    #[test]
    fn a_leg_state_code_reads_back_as_its_state() {
        use wavecrab_gait::LegState;
        for s in [LegState::Support, LegState::Transfer, LegState::ExtraTransfer] {
            assert_eq!(leg_state_of(leg_state_code(s)), Some(s));
        }
        assert_eq!(leg_state_of(3), None, "a code no version writes");
    }

    #[test]
    fn service_names_carry_the_instance() {
        assert_eq!(Topic::Setpoints.service("sim-1"), "wavecrab/sim-1/setpoints");
        assert!(check_instance("robot_a").is_ok());
        assert!(check_instance("Robot A").is_err());
        assert!(check_instance("").is_err());
    }
}
