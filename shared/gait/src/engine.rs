//! The terrain-adaptive gait as a deterministic state machine.
//!
//! [`Core`] is analytic between events: the gait clock `g(t)` and the body travel `s(t)` are
//! piecewise linear, every foot position is a closed-form function of them, and events
//! (lift-off, end of transfer, hollow-control steps, contacts) are processed at their exact
//! times, not at tick boundaries. [`Engine`] steps a `Core` at a fixed tick. Contact reports
//! reach it late (the plant or the contact monitor sees a touch-down only after it happened),
//! so the engine keeps a *committed* state at the horizon up to which all contacts are known
//! and re-derives the current state from it every tick. Decisions therefore never depend on
//! the tick rate or on reporting latency within the window.
//!
//! No heap allocation, no clock, no I/O.

use serde::Serialize;

use crate::gait::Gait;
use crate::geometry::{Vec2, Vec3};
use crate::params::GaitParams;
use crate::timing::{Subphase, TransferPlan};
use crate::{control, hollow, protrusion, stability, MAX_LEGS};

/// Events one tick can hold.
pub const MAX_EVENTS_PER_TICK: usize = 16;
/// Contact reports waiting for the committed state to reach them.
pub const MAX_PENDING_CONTACTS: usize = 64;
/// Largest reporting latency the engine absorbs exactly, in ticks.
pub const MAX_LATENCY_TICKS: u32 = 256;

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
    fn push(&mut self, e: Event) {
        if self.len < MAX_EVENTS_PER_TICK {
            self.items[self.len] = e;
            self.len += 1;
        } else {
            self.dropped += 1;
        }
    }

    fn clear(&mut self) {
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

/// What a leg is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum LegState {
    /// On the ground.
    #[default]
    Support,
    /// In the air, on its transfer trajectory.
    Transfer,
    /// In the air after its transfer ended without contact (hollow control).
    ExtraTransfer,
}

/// What the gait as a whole is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum GaitMode {
    /// Periodic walking.
    #[default]
    Walking,
    /// Hollow control in progress: gait clock stopped, body moving.
    HollowControl,
    /// The vehicle is stopped while a leg looks for ground.
    Stopped,
    /// Deadlock: nothing moves until an operator intervenes.
    Halted,
    /// Before the gait: the feet are being moved, one at a time, from where the robot stood
    /// to the gait's initial pose ([`crate::reposition`]).
    Repositioning,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Leg {
    Support {
        /// Where the foot touched down.
        td_pos: Vec3,
        /// Body travel at touch-down.
        td_s: f64,
        /// Gait time of lift-off.
        liftoff_g: f64,
        /// Gait time at which the next transfer ends.
        next_end_g: f64,
        /// Backward shift from hollow controls on other legs (eq 22), mm.
        hollow_shift: f64,
        /// Extra support travel from protrusion control, t_m v0 (eq 27), mm.
        protrusion_ext: f64,
    },
    Transfer {
        plan: TransferPlan,
        g_lift: f64,
        g_end: f64,
    },
    Extra {
        t_nc: f64,
        g_nc: f64,
        end: Vec3,
    },
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Hollow {
    leg: usize,
    t_nc: f64,
    r_prev: f64,
    r_n: f64,
    steps: u32,
    step_end_t: f64,
    s_start: f64,
    contact_t: Option<f64>,
    stopped: Option<StopReason>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Mode {
    Walking,
    Hollow(Hollow),
    Halted(StopReason),
}

/// The analytic gait state at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Core {
    g: Gait,
    t: f64,
    t_ref: f64,
    g_ref: f64,
    s_ref: f64,
    /// dg/dt, 1/s (0 while the clock is stopped).
    rate: f64,
    /// Body speed, mm/s.
    v: f64,
    /// Velocity-control factor and the gait time until which it holds.
    mu: f64,
    mu_until_g: f64,
    legs: [Leg; MAX_LEGS],
    mode: Mode,
    /// Time after which nothing moves (halted), else infinity.
    freeze_t: f64,
    /// When the front stability margin reaches zero at the present motion (recomputed after
    /// every event: between events the support polygon translates rigidly).
    stability_t: f64,
    /// An operator stop requested at this time: halt at the first four-leg stance after it.
    stop_request_t: Option<f64>,
    /// No contact feedback is coming (a sensor path is down): a transfer that ends without a
    /// report is taken as an on-time touch-down instead of a hole, so that a stop can reach
    /// its four-leg stance blind.
    assume_ground: bool,
    /// A new body speed requested at this time, applied at the next cycle boundary.
    speed_request: Option<(f64, f64)>,
    ignored_contacts: u32,
    /// A lift-off due this little before another leg's transfer end waits for that end to
    /// be decided, s (one tick: contact times are known to within a sample).
    tie_s: f64,
}

#[derive(Clone, Copy, PartialEq, PartialOrd)]
enum Next {
    Contact(usize),
    TransferEnd(usize),
    StabilityLimit,
    OperatorStop,
    SpeedChange,
    VelocityEnd,
    StepEnd,
    KinematicLimit,
    LiftOff(usize),
}

impl Core {
    /// The state at t = 0: every leg where its phase puts it, leg 1 just placed
    /// (decision: cycles, docs/decisions.md).
    pub fn new(g: Gait) -> Self {
        let p = &g.p;
        let mut legs = [Leg::Extra {
            t_nc: 0.0,
            g_nc: 0.0,
            end: Vec3::zeros(),
        }; MAX_LEGS];
        for (i, leg) in legs.iter_mut().enumerate().take(g.legs) {
            let phi_l = (-g.phase[i]).rem_euclid(1.0);
            let g_td = -phi_l;
            let end = g.flp_r0_mm[i];
            if phi_l <= p.duty_factor {
                *leg = Leg::Support {
                    td_pos: end,
                    td_s: g_td * g.travel_per_cycle_mm,
                    liftoff_g: g_td + p.duty_factor,
                    next_end_g: g_td + 1.0,
                    hollow_shift: 0.0,
                    protrusion_ext: 0.0,
                };
            } else {
                let rear = g.centre_mm[i] - g.dir * (p.stroke_mm / 2.0);
                let start = Vec3::new(rear.x, rear.y, -p.base_height_mm);
                let dur = (1.0 - p.duty_factor) * p.period_s;
                let top = -p.base_height_mm + p.clearance_mm;
                let plan = TransferPlan::new(start, end, top, dur, p.vz_mm_s, f64::INFINITY)
                    .unwrap_or_else(|_| unreachable_plan(start, end, top, dur, p.vz_mm_s));
                *leg = Leg::Transfer {
                    plan,
                    g_lift: g_td + p.duty_factor,
                    g_end: g_td + 1.0,
                };
            }
        }
        let mut core = Self {
            g,
            t: 0.0,
            t_ref: 0.0,
            g_ref: 0.0,
            s_ref: 0.0,
            rate: 1.0 / p.period_s,
            v: p.speed_mm_s,
            mu: 1.0,
            mu_until_g: 0.0,
            legs,
            mode: Mode::Walking,
            freeze_t: f64::INFINITY,
            stability_t: f64::INFINITY,
            stop_request_t: None,
            assume_ground: false,
            speed_request: None,
            ignored_contacts: 0,
            tie_s: 0.0,
        };
        core.refresh_stability_deadline();
        core
    }

    fn refresh_stability_deadline(&mut self) {
        self.stability_t = f64::INFINITY;
        if self.v > 0.0 && !matches!(self.mode, Mode::Halted(_)) {
            // Support feet all move at one speed, so the support polygon translates rigidly
            // and the front margin falls linearly: it reaches zero at a known instant.
            let (front, _) = self.margins_shifted(self.t, 0.0);
            if front > 0.0 {
                self.stability_t = self.t + front / self.v;
            }
        }
    }

    /// Current time, s.
    pub fn time(&self) -> f64 {
        self.t
    }

    /// Gait time at `t`.
    pub fn gait_time_at(&self, t: f64) -> f64 {
        self.g_ref + (t - self.t_ref) * self.rate
    }

    /// Body travel along the direction of motion at `t`, mm.
    pub fn travel_at(&self, t: f64) -> f64 {
        self.s_ref + (t - self.t_ref) * self.v
    }

    fn t_of_g(&self, g: f64) -> f64 {
        if self.rate > 0.0 {
            self.t_ref + (g - self.g_ref) / self.rate
        } else {
            f64::INFINITY
        }
    }

    fn rebase(&mut self, t: f64) {
        self.g_ref = self.gait_time_at(t);
        self.s_ref = self.travel_at(t);
        self.t_ref = t;
    }

    fn period(&self) -> f64 {
        self.mu * self.g.p.period_s
    }

    /// Foot position of leg `i` (0-based) at time `t` (not earlier than the last event).
    pub fn foot(&self, i: usize, t: f64) -> Vec3 {
        match self.legs[i] {
            Leg::Support { td_pos, td_s, .. } => {
                let xy = td_pos.xy() - self.g.dir * (self.travel_at(t) - td_s);
                Vec3::new(xy.x, xy.y, td_pos.z)
            }
            Leg::Transfer { plan, g_lift, g_end } => {
                let u = (self.gait_time_at(t) - g_lift) / (g_end - g_lift);
                plan.position(u * plan.duration_s)
            }
            Leg::Extra { t_nc, end, .. } => {
                let t = t.min(self.freeze_t);
                let z = (end.z - self.g.p.vz_mm_s * (t - t_nc)).max(self.g.p.min_foot_z_mm);
                Vec3::new(end.x, end.y, z)
            }
        }
    }

    /// Front and rear margins at time `t`, with support feet moved a further `extra_mm` back.
    fn margins_shifted(&self, t: f64, extra_mm: f64) -> (f64, f64) {
        let mut feet = [Vec2::zeros(); MAX_LEGS];
        let mut k = 0;
        for i in 0..self.g.legs {
            if matches!(self.legs[i], Leg::Support { .. }) {
                feet[k] = self.foot(i, t).xy() - self.g.dir * extra_mm;
                k += 1;
            }
        }
        stability::margins(&feet[..k], self.g.dir)
    }

    /// LSM at time `t`, with support feet moved a further `extra_mm` back.
    fn lsm_shifted(&self, t: f64, extra_mm: f64) -> f64 {
        let (front, rear) = self.margins_shifted(t, extra_mm);
        front.min(rear)
    }

    /// LSM at time `t`.
    pub fn lsm_at(&self, t: f64) -> f64 {
        self.lsm_shifted(t, 0.0)
    }

    /// What leg `i` is doing.
    pub fn leg_state(&self, i: usize) -> LegState {
        match self.legs[i] {
            Leg::Support { .. } => LegState::Support,
            Leg::Transfer { .. } => LegState::Transfer,
            Leg::Extra { .. } => LegState::ExtraTransfer,
        }
    }

    /// Where and when leg `i`'s transfer is planned to end: (t_end s, foot z mm), or None
    /// when it is not in transfer (the end moves with the gait clock: this is the present
    /// estimate).
    pub fn planned_landing(&self, i: usize) -> Option<(f64, f64)> {
        match self.legs[i] {
            Leg::Transfer { plan, g_end, .. } => Some((self.t_of_g(g_end), plan.end_mm.z)),
            _ => None,
        }
    }

    /// Local phase φ_L of leg `i` at `t`: [0, β] in support, (β, 1) in transfer, 1 beyond.
    pub fn local_phase(&self, i: usize, t: f64) -> f64 {
        let beta = self.g.p.duty_factor;
        let g = self.gait_time_at(t);
        match self.legs[i] {
            Leg::Support { next_end_g, .. } => (g - (next_end_g - 1.0)).clamp(0.0, beta),
            Leg::Transfer { g_lift, g_end, .. } => {
                beta + (1.0 - beta) * ((g - g_lift) / (g_end - g_lift)).clamp(0.0, 1.0)
            }
            Leg::Extra { .. } => 1.0,
        }
    }

    /// What the gait is doing.
    pub fn mode(&self) -> GaitMode {
        match self.mode {
            Mode::Walking => GaitMode::Walking,
            Mode::Hollow(h) if h.stopped.is_some() => GaitMode::Stopped,
            Mode::Hollow(_) => GaitMode::HollowControl,
            Mode::Halted(_) => GaitMode::Halted,
        }
    }

    /// The gait's stroke: R_n during hollow control, else R0 plus twice the largest hollow
    /// shift among the support legs (decision: stroke-bookkeeping, docs/decisions.md).
    pub fn stroke_mm(&self) -> f64 {
        match self.mode {
            Mode::Hollow(h) => h.r_n,
            _ => self.g.p.stroke_mm + 2.0 * self.max_hollow_shift(),
        }
    }

    /// Current period, s, and body speed, mm/s.
    pub fn period_and_speed(&self) -> (f64, f64) {
        (self.period(), self.v)
    }

    /// Contact reports that did not apply (a leg already in support, or in its liftoff
    /// subphase).
    pub fn ignored_contacts(&self) -> u32 {
        self.ignored_contacts
    }

    fn max_hollow_shift(&self) -> f64 {
        let mut m: f64 = 0.0;
        for leg in &self.legs[..self.g.legs] {
            if let Leg::Support { hollow_shift, .. } = leg {
                m = m.max(*hollow_shift);
            }
        }
        m
    }

    fn event(&self, t: f64, leg: usize, kind: EventKind, before: f64, after: f64) -> Event {
        Event {
            t_s: t,
            gait_time: self.gait_time_at(t),
            leg: leg as u8,
            kind,
            lsm_before_mm: before,
            lsm_after_mm: after,
        }
    }

    /// Effective time of contact report `c` for the current leg state.
    fn contact_time(&self, c: &ContactReport) -> f64 {
        let i = c.leg as usize - 1;
        match self.legs[i] {
            Leg::Transfer { g_end, .. } => {
                let t_end = self.t_of_g(g_end);
                if c.t_s >= t_end - self.g.on_time_s {
                    t_end
                } else {
                    c.t_s
                }
            }
            _ => c.t_s,
        }
        .max(self.t)
    }

    fn next_event(&self, contacts: &[ContactReport], consumed: u64) -> Option<(f64, Next)> {
        let mut best: Option<(f64, Next)> = None;
        let mut consider = |t: f64, n: Next| {
            if !t.is_finite() {
                return;
            }
            match best {
                Some((bt, bn)) if t > bt + 1e-12 || (t >= bt - 1e-12 && n >= bn) => {}
                _ => best = Some((t, n)),
            }
        };
        for (k, c) in contacts.iter().enumerate() {
            if consumed & (1 << k) == 0 {
                consider(self.contact_time(c), Next::Contact(k));
            }
        }
        if matches!(self.mode, Mode::Halted(_)) {
            return best;
        }
        // A lift-off due within a tick before a transfer's end waits for that end to be
        // decided: the two are simultaneous to within what sampled contact reports can tell,
        // and lifting first would briefly leave two legs in the air. (Hollow and protrusion
        // control can schedule a touch-down at another leg's lift-off; which comes first is
        // otherwise decided by the rounding of the contact times.)
        let first_end = (0..self.g.legs)
            .filter_map(|i| match self.legs[i] {
                Leg::Transfer { g_end, .. } => Some(self.t_of_g(g_end)),
                _ => None,
            })
            .fold(f64::INFINITY, f64::min);
        for i in 0..self.g.legs {
            match self.legs[i] {
                Leg::Transfer { g_end, .. } => consider(self.t_of_g(g_end), Next::TransferEnd(i)),
                Leg::Support { liftoff_g, .. } => {
                    let t = self.t_of_g(liftoff_g);
                    let t = if first_end >= t && first_end <= t + self.tie_s {
                        first_end
                    } else {
                        t
                    };
                    consider(t, Next::LiftOff(i))
                }
                Leg::Extra { .. } => {}
            }
        }
        if self.mu != 1.0 {
            consider(self.t_of_g(self.mu_until_g), Next::VelocityEnd);
        }
        consider(self.stability_t, Next::StabilityLimit);
        if let Some(t_req) = self.stop_request_t {
            let all_support = self.legs[..self.g.legs]
                .iter()
                .all(|l| matches!(l, Leg::Support { .. }));
            if all_support && matches!(self.mode, Mode::Walking) {
                consider(t_req.max(self.t), Next::OperatorStop);
            }
        }
        if let Some((t_req, _)) = self.speed_request {
            if matches!(self.mode, Mode::Walking) {
                // The next cycle boundary after the request.
                let g_req = self.gait_time_at(t_req.max(self.t));
                consider(self.t_of_g((g_req - 1e-9).ceil()).max(t_req), Next::SpeedChange);
            }
        }
        if let Mode::Hollow(h) = self.mode {
            if h.stopped.is_none() {
                consider(h.step_end_t, Next::StepEnd);
            } else {
                consider(h.t_nc + self.g.h_e_max_mm / self.g.p.vz_mm_s, Next::KinematicLimit);
            }
        }
        best
    }

    /// Advances to `t_to`, processing every event up to it in time order. Contacts are known
    /// up to `horizon`: the end of a transfer is not decided (contact or none) before
    /// `horizon` covers it, so the state may stop short of `t_to`; the next call goes on.
    /// Bit `k` of `consumed` marks `contacts[k]` as used.
    pub fn advance(
        &mut self,
        t_to: f64,
        horizon: f64,
        contacts: &[ContactReport],
        consumed: &mut u64,
        events: &mut EventBuf,
    ) {
        while let Some((t_e, next)) = self.next_event(contacts, *consumed) {
            if t_e > t_to {
                break;
            }
            if let Next::TransferEnd(_) = next {
                if t_e + self.g.on_time_s > horizon {
                    // A touch-down report may still come for this instant.
                    return;
                }
            }
            let t_e = t_e.max(self.t);
            self.t = t_e;
            match next {
                Next::Contact(k) => {
                    *consumed |= 1 << k;
                    self.on_contact(&contacts[k], t_e, events);
                }
                Next::TransferEnd(i) => self.on_transfer_end(i, t_e, events),
                Next::LiftOff(i) => self.on_liftoff(i, t_e, events),
                Next::VelocityEnd => self.set_mu(1.0, t_e, events),
                Next::StepEnd => self.on_step_end(t_e, events),
                Next::StabilityLimit => self.halt(StopReason::Stability, t_e, events),
                Next::OperatorStop => {
                    self.stop_request_t = None;
                    self.halt(StopReason::Operator, t_e, events);
                }
                Next::SpeedChange => self.change_speed(t_e, events),
                Next::KinematicLimit => self.on_deadlock(t_e, events),
            }
            self.refresh_stability_deadline();
        }
        self.t = self.t.max(t_to);
    }

    fn set_mu(&mut self, mu: f64, t: f64, events: &mut EventBuf) {
        self.rebase(t);
        self.mu = mu;
        let (period, speed) = control::slowed_gait(self.g.p.period_s, self.g.p.speed_mm_s, mu);
        if !matches!(self.mode, Mode::Hollow(_)) {
            self.rate = 1.0 / period;
        }
        let stopped = matches!(
            self.mode,
            Mode::Hollow(Hollow { stopped: Some(_), .. }) | Mode::Halted(_)
        );
        if !stopped {
            self.v = speed;
        }
        let l = self.lsm_at(t);
        events.push(self.event(
            t,
            0,
            EventKind::VelocityControl {
                mu,
                period_s: period,
                speed_mm_s: speed,
            },
            l,
            l,
        ));
    }

    fn on_liftoff(&mut self, i: usize, t: f64, events: &mut EventBuf) {
        let Leg::Support {
            next_end_g,
            hollow_shift,
            protrusion_ext,
            ..
        } = self.legs[i]
        else {
            return;
        };
        let p = self.g.p;
        let before = self.lsm_at(t);
        let saved = self.legs[i];
        self.legs[i] = Leg::Extra {
            t_nc: t,
            g_nc: 0.0,
            end: Vec3::zeros(),
        };
        let after_lift = self.lsm_at(t);
        self.legs[i] = saved;
        if after_lift <= 0.0 {
            // Lifting this leg would leave the centre of gravity outside the support polygon.
            self.halt(StopReason::Stability, t, events);
            return;
        }
        let start = self.foot(i, t);
        let end = self.g.flp_r0_mm[i];
        let top = start.z.max(-p.base_height_mm) + p.clearance_mm;
        let g_now = self.gait_time_at(t);
        let span = next_end_g - g_now;
        // Eq (9) solved for v_xy; velocity control (eqs 13-16) when it exceeds v_xy,max.
        let mut plan = TransferPlan::new(start, end, top, span * self.period(), p.vz_mm_s, p.vxy_max_mm_s);
        if let Err(need) = plan {
            let mu = self.mu * need.mu;
            self.set_mu(mu, t, events);
            self.mu_until_g = self.mu_until_g.max(next_end_g);
            plan = TransferPlan::new(start, end, top, span * self.period(), p.vz_mm_s, p.vxy_max_mm_s);
        }
        let plan = plan.unwrap_or_else(|_| unreachable_plan(start, end, top, span * self.period(), p.vz_mm_s));
        if self.mu != 1.0 {
            self.mu_until_g = self.mu_until_g.max(next_end_g);
        }
        self.legs[i] = Leg::Transfer {
            plan,
            g_lift: g_now,
            g_end: next_end_g,
        };
        let after = self.lsm_at(t);
        let stroke = p.stroke_mm + 2.0 * (hollow_shift + protrusion_ext);
        events.push(self.event(t, i + 1, EventKind::LiftOff { stroke_mm: stroke }, before, after));
    }

    fn touch_down(&mut self, i: usize, pos: Vec3, t: f64, liftoff_g: f64, next_end_g: f64, ext: f64) {
        self.legs[i] = Leg::Support {
            td_pos: pos,
            td_s: self.travel_at(t),
            liftoff_g,
            next_end_g,
            hollow_shift: 0.0,
            protrusion_ext: ext,
        };
    }

    fn on_contact(&mut self, c: &ContactReport, t: f64, events: &mut EventBuf) {
        let i = c.leg as usize - 1;
        let p = self.g.p;
        let beta = p.duty_factor;
        match self.legs[i] {
            Leg::Support { .. } => self.ignored_contacts += 1,
            Leg::Transfer { plan, g_lift, g_end } => {
                let t_end = self.t_of_g(g_end);
                let before = self.lsm_at(t);
                let early_mm = (t_end - c.t_s) * p.vz_mm_s;
                if t >= t_end - 1e-12 {
                    // On time: placed exactly where the transfer ends.
                    self.touch_down(i, plan.end_mm, t, g_end + beta, g_end + 1.0, 0.0);
                    let after = self.lsm_at(t);
                    let kind = EventKind::TouchDown { early: false, early_mm };
                    events.push(self.event(t, i + 1, kind, before, after));
                    return;
                }
                let g_c = self.gait_time_at(t);
                let tau = (g_c - g_lift) / (g_end - g_lift) * plan.duration_s;
                let (t_m, branch) = match plan.subphase(tau) {
                    Subphase::Liftoff => {
                        self.ignored_contacts += 1;
                        return;
                    }
                    Subphase::TransferForward => (
                        protrusion::early_time_forward(plan.end_mm, c.pos_mm, p.vz_mm_s, plan.vxy_mm_s),
                        EarlyBranch::TransferForward,
                    ),
                    Subphase::Placement => (
                        protrusion::early_time_placement(plan.end_mm, c.pos_mm, p.vz_mm_s),
                        EarlyBranch::Placement,
                    ),
                };
                let pos = c.pos_mm;
                let ext = t_m * p.speed_mm_s;
                // Rear limit: eq (27), never beyond the stroke R_max allows.
                let limit = protrusion::rear_limit_along(p.stroke_mm, t_m, p.speed_mm_s).max(-self.g.r_max_mm / 2.0);
                let allowed = self.g.along(i, pos.xy()) - limit;
                let scheduled = (g_end - g_c + beta) * self.g.travel_per_cycle_mm;
                let liftoff_g = if allowed < scheduled - 1e-6 {
                    g_c + allowed / self.g.travel_per_cycle_mm
                } else {
                    g_end + beta
                };
                self.touch_down(i, pos, t, liftoff_g, g_end + 1.0, ext);
                let after = self.lsm_at(t);
                let kind = EventKind::TouchDown { early: true, early_mm };
                events.push(self.event(t, i + 1, kind, before, after));
                let stroke = protrusion::protrusion_stroke(p.stroke_mm, t_m, p.speed_mm_s);
                events.push(self.event(
                    t,
                    i + 1,
                    EventKind::ProtrusionControl {
                        stroke_mm: stroke,
                        t_m_s: t_m,
                        branch,
                    },
                    after,
                    after,
                ));
            }
            Leg::Extra { g_nc, end, .. } => {
                let Mode::Hollow(mut h) = self.mode else {
                    self.ignored_contacts += 1;
                    return;
                };
                let before = self.lsm_at(t);
                let z = c.pos_mm.z.clamp(p.min_foot_z_mm, end.z);
                let running = h.stopped.is_none();
                let t_m = if running { (h.step_end_t - t).max(0.0) } else { 0.0 };
                let ext = t_m * self.v;
                self.touch_down(i, Vec3::new(end.x, end.y, z), t, g_nc + beta, g_nc + 1.0, ext);
                let after = self.lsm_at(t);
                events.push(self.event(t, i + 1, EventKind::Contact, before, after));
                h.contact_t = Some(t);
                self.mode = Mode::Hollow(h);
                if running {
                    if t_m > self.g.on_time_s {
                        let stroke = protrusion::protrusion_stroke(p.stroke_mm, t_m, p.speed_mm_s);
                        events.push(self.event(
                            t,
                            i + 1,
                            EventKind::ProtrusionControl {
                                stroke_mm: stroke,
                                t_m_s: t_m,
                                branch: EarlyBranch::HollowStep,
                            },
                            after,
                            after,
                        ));
                    }
                } else {
                    self.finish_hollow(t, events);
                    events.push(self.event(t, i + 1, EventKind::Resume, after, after));
                }
            }
        }
    }

    fn on_transfer_end(&mut self, i: usize, t: f64, events: &mut EventBuf) {
        let Leg::Transfer { plan, g_end, .. } = self.legs[i] else {
            return;
        };
        if self.assume_ground {
            // Blind: placed where the transfer ends, as on flat ground.
            let before = self.lsm_at(t);
            self.touch_down(i, plan.end_mm, t, g_end + self.g.p.duty_factor, g_end + 1.0, 0.0);
            let after = self.lsm_at(t);
            let kind = EventKind::TouchDown {
                early: false,
                early_mm: f64::NAN,
            };
            events.push(self.event(t, i + 1, kind, before, after));
            return;
        }
        // No touch-down by the end of the transfer: hollow control over leg i (Section 5).
        let lsm = self.lsm_at(t);
        let r_prev = self.g.p.stroke_mm + 2.0 * self.max_hollow_shift();
        self.legs[i] = Leg::Extra {
            t_nc: t,
            g_nc: g_end,
            end: plan.end_mm,
        };
        self.rebase(t);
        self.rate = 0.0;
        events.push(self.event(t, i + 1, EventKind::NoContact, lsm, lsm));
        self.mode = Mode::Hollow(Hollow {
            leg: i,
            t_nc: t,
            r_prev,
            r_n: r_prev,
            steps: 0,
            step_end_t: t,
            s_start: self.travel_at(t),
            contact_t: None,
            stopped: None,
        });
        self.next_step_or_stop(t, events);
    }

    /// Checks whether one more step of dR is allowed (Fig 7's conditions) and starts it, or
    /// stops the vehicle.
    fn next_step_or_stop(&mut self, t: f64, events: &mut EventBuf) {
        let Mode::Hollow(mut h) = self.mode else {
            return;
        };
        let p = self.g.p;
        let d_r = p.stroke_step_mm;
        let r_next = h.r_n + d_r;
        let step_s = hollow::extra_return_time(r_next, h.r_n, self.v); // eq (18) for one step
        let descent = p.vz_mm_s * (t + step_s - h.t_nc);
        let reason = if !control::stroke_allowed(r_next, self.g.stroke_bounds_mm)
            || self.support_leg_beyond_rmax(t, d_r / 2.0)
        {
            Some(StopReason::StrokeLimit)
        } else if descent > self.g.h_e_max_mm + 1e-9 {
            Some(StopReason::KinematicLimit)
        } else if self.lsm_shifted(t, d_r / 2.0) <= 0.0 {
            Some(StopReason::Stability)
        } else {
            None
        };
        let lsm = self.lsm_at(t);
        match reason {
            None => {
                h.steps += 1;
                h.r_n = r_next;
                h.step_end_t = t + step_s;
                self.mode = Mode::Hollow(h);
                events.push(self.event(
                    t,
                    h.leg + 1,
                    EventKind::HollowStep {
                        step: h.steps,
                        stroke_mm: r_next,
                    },
                    lsm,
                    lsm,
                ));
            }
            Some(reason) => {
                h.stopped = Some(reason);
                self.mode = Mode::Hollow(h);
                self.rebase(t);
                self.v = 0.0;
                events.push(self.event(t, h.leg + 1, EventKind::Stop { reason }, lsm, lsm));
            }
        }
    }

    /// Whether moving the support feet `extra_mm` further back would take one of them past
    /// the rear end of the R_max stroke before its lift-off.
    fn support_leg_beyond_rmax(&self, t: f64, extra_mm: f64) -> bool {
        let g_now = self.gait_time_at(t);
        (0..self.g.legs).any(|i| match self.legs[i] {
            Leg::Support { liftoff_g, .. } => {
                let at_lift =
                    self.g.along(i, self.foot(i, t).xy()) - (liftoff_g - g_now) * self.g.travel_per_cycle_mm - extra_mm;
                at_lift < -self.g.r_max_mm / 2.0 - 1e-9
            }
            _ => false,
        })
    }

    fn on_step_end(&mut self, t: f64, events: &mut EventBuf) {
        let Mode::Hollow(h) = self.mode else {
            return;
        };
        if h.contact_t.is_some() {
            let l = self.lsm_at(t);
            events.push(self.event(t, h.leg + 1, EventKind::ExtraTransferEnd, l, l));
            self.finish_hollow(t, events);
        } else {
            self.next_step_or_stop(t, events);
        }
    }

    /// Ends hollow control: the support legs keep the shift they travelled (eq 22), the gait
    /// clock and the body move on.
    fn finish_hollow(&mut self, t: f64, events: &mut EventBuf) {
        let Mode::Hollow(h) = self.mode else {
            return;
        };
        let shift = self.travel_at(t) - h.s_start;
        for (i, leg) in self.legs[..self.g.legs].iter_mut().enumerate() {
            if i == h.leg {
                continue;
            }
            if let Leg::Support { hollow_shift, .. } = leg {
                *hollow_shift += shift;
            }
        }
        let p = self.g.p;
        self.record_hollow_control(&h, t, events);
        self.rebase(t);
        self.rate = 1.0 / self.period();
        self.v = p.speed_mm_s / self.mu;
        self.mode = Mode::Walking;
    }

    fn on_deadlock(&mut self, t: f64, events: &mut EventBuf) {
        let Mode::Hollow(h) = self.mode else {
            return;
        };
        self.record_hollow_control(&h, t, events);
        self.halt(StopReason::Deadlock, t, events);
    }

    /// The record of a finished (or deadlocked) hollow control: R_n, R_(n−1), the descent
    /// eq (19) allows for the increase, and the steps.
    fn record_hollow_control(&self, h: &Hollow, t: f64, events: &mut EventBuf) {
        let p = self.g.p;
        let h_e = hollow::descent_for_stroke(h.r_n, h.r_prev, p.vz_mm_s, p.speed_mm_s);
        let l = self.lsm_at(t);
        let kind = EventKind::HollowControl {
            stroke_mm: h.r_n,
            prev_stroke_mm: h.r_prev,
            h_e_mm: h_e,
            steps: h.steps,
            start_t_s: h.t_nc,
        };
        events.push(self.event(t, h.leg + 1, kind, l, l));
    }

    fn change_speed(&mut self, t: f64, events: &mut EventBuf) {
        let Some((_, speed)) = self.speed_request.take() else {
            return;
        };
        self.rebase(t);
        let mut p = self.g.p;
        p.speed_mm_s = speed;
        p.period_s = p.stroke_mm / (p.duty_factor * speed);
        self.g = Gait::new(p);
        self.rate = 1.0 / self.period();
        self.v = speed / self.mu;
        let l = self.lsm_at(t);
        let kind = EventKind::VelocityControl {
            mu: self.mu,
            period_s: self.period(),
            speed_mm_s: self.v,
        };
        events.push(self.event(t, 0, kind, l, l));
    }

    /// Resumes after an operator stop, at time `t`.
    fn resume(&mut self, t: f64, events: &mut EventBuf) -> bool {
        if !matches!(self.mode, Mode::Halted(StopReason::Operator)) {
            return false;
        }
        self.t = self.t.max(t);
        self.rebase(self.t);
        self.freeze_t = f64::INFINITY;
        self.mode = Mode::Walking;
        self.rate = 1.0 / self.period();
        self.v = self.g.p.speed_mm_s / self.mu;
        let l = self.lsm_at(self.t);
        events.push(self.event(self.t, 0, EventKind::Resume, l, l));
        self.refresh_stability_deadline();
        true
    }

    /// Stops everything where it is: the body, the gait clock and every foot.
    fn halt(&mut self, reason: StopReason, t: f64, events: &mut EventBuf) {
        let leg = match self.mode {
            Mode::Hollow(h) => h.leg + 1,
            _ => 0,
        };
        self.rebase(t);
        self.rate = 0.0;
        self.v = 0.0;
        self.freeze_t = t;
        self.mode = Mode::Halted(reason);
        let l = self.lsm_at(t);
        events.push(self.event(t, leg, EventKind::Stop { reason }, l, l));
    }
}

/// A transfer whose vertical moves alone exceed its time: move at v_z and the rest as fast
/// as the plan allows. Only reached when velocity control could not fix the timing.
fn unreachable_plan(start: Vec3, end: Vec3, top: f64, dur: f64, vz: f64) -> TransferPlan {
    let d_z1 = (top - start.z).max(0.0);
    let d_z3 = (top - end.z).max(0.0);
    let scale = dur / ((d_z1 + d_z3) / vz + 1e-9).max(dur);
    TransferPlan {
        start_mm: start,
        end_mm: end,
        top_z_mm: top,
        duration_s: dur,
        liftoff_s: d_z1 / vz * scale,
        forward_s: 0.0,
        vxy_mm_s: f64::INFINITY,
        vz_mm_s: vz,
    }
}

/// Where every foot stands when a gait starts (t = 0, leg 1 just placed): the pose a robot
/// must be in before the engine drives it.
pub fn initial_pose(params: GaitParams) -> [Vec3; MAX_LEGS] {
    let core = Core::new(Gait::new(params));
    let mut pose = [Vec3::zeros(); MAX_LEGS];
    for (i, p) in pose.iter_mut().enumerate().take(params.legs) {
        *p = core.foot(i, 0.0);
    }
    pose
}

/// Per-tick output of the engine.
#[derive(Debug, Clone, Copy)]
pub struct TickOutput {
    /// Tick number (1 for the first step).
    pub tick: u64,
    /// Time of the setpoints, s.
    pub t_s: f64,
    /// Gait time at `t_s`.
    pub gait_time: f64,
    /// Number of legs in use.
    pub legs: usize,
    /// Foot setpoints, body frame, mm (legs beyond `legs` are zero).
    pub setpoints_mm: [Vec3; MAX_LEGS],
    /// What each leg is doing.
    pub leg_state: [LegState; MAX_LEGS],
    /// Local phase of each leg.
    pub local_phase: [f64; MAX_LEGS],
    /// Planned end of each leg's transfer, s (NaN when not in transfer).
    pub landing_t_s: [f64; MAX_LEGS],
    /// Foot height at the planned end of each leg's transfer, mm (NaN when not in transfer).
    pub landing_z_mm: [f64; MAX_LEGS],
    /// A touch-down reported within this descent of a transfer's planned end is on time, mm.
    pub landing_tolerance_mm: f64,
    /// The gait's stroke, mm (as committed: lags `t_s` by the latency window).
    pub stroke_mm: f64,
    /// Current period, s (as committed).
    pub period_s: f64,
    /// Current body speed, mm/s.
    pub speed_mm_s: f64,
    /// LSM at `t_s`, mm.
    pub lsm_mm: f64,
    /// Body travel since the start along the direction of motion, mm.
    pub travel_mm: f64,
    /// What the gait is doing (as committed).
    pub mode: GaitMode,
    /// Events that became final this tick (they lag by the latency window).
    pub events: EventBuf,
}

/// Counters that make silent loss visible.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct EngineStats {
    /// Contact reports dropped because the pending queue was full.
    pub contacts_dropped: u32,
    /// Contact reports older than the committed state (applied late).
    pub contacts_late: u32,
    /// Contact reports that did not apply to the leg's state.
    pub contacts_ignored: u32,
    /// Events that did not fit in one tick's buffer.
    pub events_dropped: u32,
}

/// The engine stepped at a fixed tick.
#[derive(Debug, Clone)]
pub struct Engine {
    gait: Gait,
    dt_s: f64,
    latency_ticks: u32,
    tick: u64,
    committed: Core,
    /// The present, derived from `committed` and the pending contacts. While no contact is
    /// pending or new it stays valid: the committed state will take the same decisions.
    present: Core,
    rebuild_present: bool,
    late_events: EventBuf,
    pending: [ContactReport; MAX_PENDING_CONTACTS],
    pending_len: usize,
    out: TickOutput,
    scratch: EventBuf,
    stats: EngineStats,
}

impl Engine {
    /// An engine at `tick_hz`, absorbing contact reports that arrive up to `latency_ticks`
    /// ticks after the instant they describe (1 for a plant stepped after the engine).
    pub fn new(params: GaitParams, tick_hz: f64, latency_ticks: u32) -> Self {
        let gait = Gait::new(params);
        let mut core = Core::new(gait);
        core.tie_s = 1.0 / tick_hz;
        let mut e = Self {
            gait,
            dt_s: 1.0 / tick_hz,
            latency_ticks: latency_ticks.min(MAX_LATENCY_TICKS),
            tick: 0,
            committed: core,
            present: core,
            rebuild_present: false,
            late_events: EventBuf::default(),
            pending: [ContactReport {
                leg: 1,
                t_s: 0.0,
                pos_mm: Vec3::zeros(),
            }; MAX_PENDING_CONTACTS],
            pending_len: 0,
            out: TickOutput {
                tick: 0,
                t_s: 0.0,
                gait_time: 0.0,
                legs: gait.legs,
                setpoints_mm: [Vec3::zeros(); MAX_LEGS],
                leg_state: [LegState::Support; MAX_LEGS],
                local_phase: [0.0; MAX_LEGS],
                landing_t_s: [f64::NAN; MAX_LEGS],
                landing_z_mm: [f64::NAN; MAX_LEGS],
                landing_tolerance_mm: params.touchdown_tolerance_mm,
                stroke_mm: 0.0,
                period_s: 0.0,
                speed_mm_s: 0.0,
                lsm_mm: 0.0,
                travel_mm: 0.0,
                mode: GaitMode::Walking,
                events: EventBuf::default(),
            },
            scratch: EventBuf::default(),
            stats: EngineStats::default(),
        };
        let c = e.committed;
        e.fill(&c, 0.0);
        debug_assert_eq!(e.out.setpoints_mm, initial_pose(params));
        e
    }

    /// The derived gait constants.
    pub fn gait(&self) -> &Gait {
        &self.gait
    }

    /// Tick period, s.
    pub fn dt_s(&self) -> f64 {
        self.dt_s
    }

    /// The output of the last step (or the initial pose before the first).
    pub fn output(&self) -> &TickOutput {
        &self.out
    }

    /// Loss and misuse counters.
    pub fn stats(&self) -> EngineStats {
        let mut s = self.stats;
        s.contacts_ignored = self.committed.ignored_contacts();
        s
    }

    /// Asks the gait to stop at the first four-leg stance from now on and hold there.
    pub fn request_stop(&mut self) {
        let t = self.tick as f64 * self.dt_s;
        self.committed.stop_request_t = Some(t);
        self.rebuild_present = true;
    }

    /// Whether contact feedback is missing (the coordinator lost its monitor or bridge): from
    /// now on a transfer that ends without a contact report is taken as an on-time touch-down
    /// rather than a hole, so that a stop reaches its four-leg stance blind. Off again when
    /// feedback returns.
    pub fn assume_ground(&mut self, on: bool) {
        self.committed.assume_ground = on;
        self.rebuild_present = true;
    }

    /// Resumes after an operator stop; false (and nothing changes) when the gait is not
    /// stopped by the operator.
    pub fn request_start(&mut self) -> bool {
        let t = self.tick as f64 * self.dt_s;
        let mut sink = EventBuf::default();
        if !matches!(self.committed.mode, Mode::Halted(StopReason::Operator)) {
            // A stop that was asked for but not reached yet is simply cancelled.
            let had = self.committed.stop_request_t.take().is_some();
            self.rebuild_present = true;
            return had;
        }
        let ok = self.committed.resume(t.max(self.committed.time()), &mut sink);
        for e in sink.as_slice() {
            self.late_events.push(*e);
        }
        self.rebuild_present = true;
        ok
    }

    /// Asks for body speed `speed_mm_s` from the next cycle boundary on. Checked against the
    /// paper's constraints first (eq 8 for the new period); the error says why it was refused.
    pub fn request_speed(&mut self, speed_mm_s: f64) -> Result<(), crate::SpeedError> {
        self.committed.g.p.check_speed(speed_mm_s)?;
        let t = self.tick as f64 * self.dt_s;
        self.committed.speed_request = Some((t, speed_mm_s));
        self.rebuild_present = true;
        Ok(())
    }

    /// Advances one tick with the contact reports that arrived since the last step.
    pub fn step(&mut self, contacts: &[ContactReport]) -> &TickOutput {
        let arrived = !contacts.is_empty();
        for c in contacts {
            if c.leg == 0
                || c.leg as usize > self.gait.legs
                || !c.t_s.is_finite()
                || !c.pos_mm.iter().all(|v| v.is_finite())
            {
                self.stats.contacts_dropped += 1;
                continue;
            }
            if self.pending_len == MAX_PENDING_CONTACTS {
                self.stats.contacts_dropped += 1;
                continue;
            }
            if c.t_s < self.committed.time() {
                self.stats.contacts_late += 1;
            }
            // Keep the queue sorted by time.
            let mut k = self.pending_len;
            while k > 0 && self.pending[k - 1].t_s > c.t_s {
                self.pending[k] = self.pending[k - 1];
                k -= 1;
            }
            self.pending[k] = *c;
            self.pending_len += 1;
        }
        self.tick += 1;
        let t_now = self.tick as f64 * self.dt_s;
        let horizon = self.tick.saturating_sub(self.latency_ticks as u64) as f64 * self.dt_s;

        // Commit up to the horizon: these events are final.
        self.out.events.clear();
        for e in self.late_events.as_slice() {
            self.out.events.push(*e);
        }
        self.late_events.clear();
        let mut consumed = 0u64;
        let pending = &self.pending[..self.pending_len];
        self.committed
            .advance(horizon, horizon, pending, &mut consumed, &mut self.out.events);
        self.stats.events_dropped += self.out.events.dropped;
        self.out.events.dropped = 0;
        if consumed != 0 {
            let mut w = 0;
            for r in 0..self.pending_len {
                if consumed & (1 << r) == 0 {
                    self.pending[w] = self.pending[r];
                    w += 1;
                }
            }
            self.pending_len = w;
        }

        // The present: re-derived from the committed state while contacts are new or
        // pending (they may change a provisional decision), else the last present moved on.
        if arrived || self.pending_len > 0 || self.rebuild_present {
            self.present = self.committed;
            self.rebuild_present = false;
        }
        let mut used = 0u64;
        self.scratch.clear();
        let pending = &self.pending[..self.pending_len];
        self.present
            .advance(t_now, f64::INFINITY, pending, &mut used, &mut self.scratch);
        let now = self.present;
        self.fill(&now, t_now);
        // The gait's mode, stroke and period are decisions: publish the committed ones, so a
        // touch-down awaiting its report never shows as a one-tick hollow control.
        let c = &self.committed;
        self.out.mode = c.mode();
        self.out.stroke_mm = c.stroke_mm();
        self.out.period_s = c.period_and_speed().0;
        self.out.tick = self.tick;
        &self.out
    }

    fn fill(&mut self, core: &Core, t: f64) {
        let o = &mut self.out;
        o.t_s = t;
        o.gait_time = core.gait_time_at(t);
        for i in 0..self.gait.legs {
            o.setpoints_mm[i] = core.foot(i, t);
            o.leg_state[i] = core.leg_state(i);
            o.local_phase[i] = core.local_phase(i, t);
            let (lt, lz) = core.planned_landing(i).unwrap_or((f64::NAN, f64::NAN));
            o.landing_t_s[i] = lt;
            o.landing_z_mm[i] = lz;
        }
        o.stroke_mm = core.stroke_mm();
        let (period, speed) = core.period_and_speed();
        o.period_s = period;
        o.speed_mm_s = speed;
        o.lsm_mm = core.lsm_at(t);
        o.travel_mm = core.travel_at(t);
        o.mode = core.mode();
    }
}

#[cfg(test)]
mod blind_tests {
    use super::*;

    /// Steps `e` for `ticks` without contact reports; the kinds of the events it produced.
    fn run_blind(e: &mut Engine, ticks: u64) -> Vec<EventKind> {
        let mut kinds = Vec::new();
        for _ in 0..ticks {
            kinds.extend(e.step(&[]).events.as_slice().iter().map(|ev| ev.kind));
        }
        kinds
    }

    #[test]
    fn without_feedback_a_stop_reaches_its_four_leg_stance_blind() {
        let p = GaitParams::section7();
        let tick_hz = 100.0;
        let cycle = (p.period_s * tick_hz) as u64;
        // Without contact reports a transfer ends in a hole: hollow control.
        let mut e = Engine::new(p, tick_hz, 1);
        let kinds = run_blind(&mut e, cycle);
        assert!(kinds.iter().any(|k| matches!(k, EventKind::NoContact)));
        // Assuming ground, every transfer ends in an on-time touch-down, and a stop halts
        // with all four legs down.
        let mut e = Engine::new(p, tick_hz, 1);
        e.assume_ground(true);
        let kinds = run_blind(&mut e, cycle / 2);
        assert!(!kinds.iter().any(|k| matches!(k, EventKind::NoContact)), "{kinds:?}");
        let lifts = kinds.iter().filter(|k| matches!(k, EventKind::LiftOff { .. })).count();
        let downs = kinds
            .iter()
            .filter(|k| matches!(k, EventKind::TouchDown { early: false, .. }))
            .count();
        assert!(lifts >= 1 && downs >= lifts - 1, "{kinds:?}");
        e.request_stop();
        run_blind(&mut e, cycle);
        let out = e.output();
        assert_eq!(out.mode, GaitMode::Halted);
        assert!(out.leg_state[..p.legs].iter().all(|s| *s == LegState::Support));
        // Feedback back: walking resumes.
        e.assume_ground(false);
        assert!(e.request_start());
        run_blind(&mut e, 10);
        assert_eq!(e.output().mode, GaitMode::Walking);
    }
}
