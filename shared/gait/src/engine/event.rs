//! What the gait engine reports: contact reports in, events out (no allocation).

use serde::Serialize;

use crate::geometry::Vec3;

/// Events one tick can hold.
pub const MAX_EVENTS_PER_TICK: usize = 16;

/// A foot touched the ground: reported by the plant or the contact monitor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ContactReport {
    /// Leg, 1-based.
    pub leg: u8,
    /// When the foot touched down, s (interpolated, not rounded to a tick).
    pub t_s: f64,
    /// Where, body frame, mm.
    pub pos_mm: Vec3,
}

/// Why the vehicle stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// Another hollow-control step would break eq (12) or R_max.
    StrokeLimit,
    /// Another step would take the foot below the kinematic limit of eq (21).
    KinematicLimit,
    /// Another hollow-control step, a lift-off or further body motion would make the LSM zero
    /// or negative.
    Stability,
    /// The foot reached its kinematic limit without finding ground: the hole is too deep.
    Deadlock,
    /// An operator asked for a stop: the gait halted at a four-leg stance.
    Operator,
    /// With altitude control, a leg moving forward met a step (a wall) at the top of its
    /// transfer: higher than the transfer clears. The robot stands on four legs, the leg
    /// against the step.
    StepTooHigh,
}

impl StopReason {
    /// A sentence for operators.
    pub fn describe(self) -> &'static str {
        match self {
            StopReason::StrokeLimit => "another hollow-control step would exceed R_max (eq 12)",
            StopReason::KinematicLimit => {
                "another hollow-control step would pass the kinematic limit h_e,max (eq 21)"
            }
            StopReason::Stability => {
                "the longitudinal stability margin would reach zero (a hollow-control step, a lift-off or the body's motion would leave the centre of gravity outside the support polygon)"
            }
            StopReason::Deadlock => {
                "deadlock: the foot reached its kinematic limit (eq 21) without finding ground"
            }
            StopReason::Operator => "stopped by the operator at a four-leg stance",
            StopReason::StepTooHigh => {
                "a step higher than the transfer clears: a foot met it moving forward at the top of its transfer; the robot stands on four legs"
            }
        }
    }
}

/// Which equation gave an early-contact time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EarlyBranch {
    /// Contact during placement, eq (25).
    Placement,
    /// Contact during transfer-forward, eq (26).
    TransferForward,
    /// Touch-down inside a hollow-control step: the rest of the step (decision: hollow-start, docs/decisions.md).
    HollowStep,
}

impl EarlyBranch {
    /// Wire code.
    pub fn code(self) -> u8 {
        match self {
            EarlyBranch::Placement => 1,
            EarlyBranch::TransferForward => 2,
            EarlyBranch::HollowStep => 3,
        }
    }

    /// From a wire code.
    pub fn from_code(c: u8) -> Option<Self> {
        Some(match c {
            1 => EarlyBranch::Placement,
            2 => EarlyBranch::TransferForward,
            3 => EarlyBranch::HollowStep,
            _ => return None,
        })
    }
}

/// What happened.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum EventKind {
    /// A support phase ended (Section 7's `fs`).
    LiftOff {
        /// The leg's stroke over the support phase that ended, mm.
        stroke_mm: f64,
    },
    /// A transfer ended on the ground (`ft`), on time or early.
    TouchDown {
        /// Whether it was early (a protrusion).
        early: bool,
        /// How early the report put it against the planned end of the transfer, in mm of
        /// descent at v_z ((t_end − t_report)·v_z; negative: late; NaN: not reported, a
        /// blind touch-down). Within the landing tolerance it counts as on time.
        early_mm: f64,
    },
    /// A transfer ended in the air (`nc`): hollow control starts.
    NoContact,
    /// A leg in its extra-transfer phase touched the ground (`c`).
    Contact,
    /// The hollow-control step in which the contact happened ended; the gait clock runs again.
    ExtraTransferEnd,
    /// One hollow-control step started.
    HollowStep {
        /// Steps so far.
        step: u32,
        /// Stroke the step leads to, R_n, mm.
        stroke_mm: f64,
    },
    /// A hollow control finished (or ended in a deadlock).
    HollowControl {
        /// Stroke when the leg reached the ground, R_n, mm.
        stroke_mm: f64,
        /// Stroke before it, R_(n-1), mm.
        prev_stroke_mm: f64,
        /// Descent eq (19) allows for R_n − R_(n−1), mm.
        h_e_mm: f64,
        /// Number of dR increments.
        steps: u32,
        /// When the leg ended its transfer in the air, s.
        start_t_s: f64,
    },
    /// Protrusion control on a leg that landed early (eqs 24-27).
    ProtrusionControl {
        /// New stroke of the leg, eq (24), mm.
        stroke_mm: f64,
        /// Early-contact time t_m, s.
        t_m_s: f64,
        /// Which equation gave t_m.
        branch: EarlyBranch,
    },
    /// Velocity control (eqs 13-16) changed the period and speed; μ = 1 restores them.
    VelocityControl {
        /// Factor μ relative to T0.
        mu: f64,
        /// New period, s.
        period_s: f64,
        /// New body speed, mm/s.
        speed_mm_s: f64,
    },
    /// The vehicle stopped.
    Stop {
        /// Why.
        reason: StopReason,
        /// For [`StopReason::StepTooHigh`]: how high above the base plane the foot met the
        /// step, and the highest its leg reaches above the base plane there, mm (NaN for the
        /// other reasons).
        detail_mm: [f64; 2],
    },
    /// The vehicle moves again after a stop: the leg found ground.
    Resume,
}

/// An event with its time and the LSM just before and just after it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Event {
    /// Time, s.
    pub t_s: f64,
    /// Gait time (cycles since the start; frozen during hollow control).
    pub gait_time: f64,
    /// Leg, 1-based (0 when no leg is concerned).
    pub leg: u8,
    /// What happened.
    #[serde(flatten)]
    pub kind: EventKind,
    /// LSM just before, mm.
    pub lsm_before_mm: f64,
    /// LSM just after, mm.
    pub lsm_after_mm: f64,
}

impl Event {
    /// The locomotion cycle the event belongs to: cycle k covers gait time (k−1, k]
    /// (decision: cycles, docs/decisions.md).
    pub fn cycle(&self) -> u32 {
        cycle_of(self.gait_time)
    }
}

/// Cycle k covers gait time (k−1, k].
pub fn cycle_of(gait_time: f64) -> u32 {
    (gait_time - 1e-9).ceil().max(0.0) as u32
}

/// A fixed-capacity list of events (no allocation).
#[derive(Debug, Clone, Copy)]
pub struct EventBuf {
    items: [Event; MAX_EVENTS_PER_TICK],
    len: usize,
    /// Events that did not fit (never expected; reported, not hidden).
    pub dropped: u32,
}

impl Default for EventBuf {
    fn default() -> Self {
        Self {
            items: [Event {
                t_s: 0.0,
                gait_time: 0.0,
                leg: 0,
                kind: EventKind::Resume,
                lsm_before_mm: 0.0,
                lsm_after_mm: 0.0,
            }; MAX_EVENTS_PER_TICK],
            len: 0,
            dropped: 0,
        }
    }
}

impl EventBuf {
    pub(crate) fn push(&mut self, e: Event) {
        if self.len < MAX_EVENTS_PER_TICK {
            self.items[self.len] = e;
            self.len += 1;
        } else {
            self.dropped += 1;
        }
    }

    pub(crate) fn clear(&mut self) {
        self.len = 0;
    }

    /// The events, oldest first.
    pub fn as_slice(&self) -> &[Event] {
        &self.items[..self.len]
    }

    /// The events, oldest first, to adjust in place.
    pub fn as_mut_slice(&mut self) -> &mut [Event] {
        &mut self.items[..self.len]
    }
}
