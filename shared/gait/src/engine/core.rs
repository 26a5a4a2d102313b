//! The analytic gait state between events.
//!
//! [`Core`] is analytic between events: the gait clock `g(t)` and the body travel `s(t)` are
//! piecewise linear, every foot position is a closed-form function of them, and events
//! (lift-off, end of transfer, hollow-control steps, contacts) are processed at their exact
//! times, not at tick boundaries. The event loop and the transfer (eq 9) live here; the
//! responses to the terrain live beside their equations: hollow control in [`crate::hollow`],
//! protrusion control in [`crate::protrusion`], velocity control in [`crate::control`].

use serde::Serialize;

use super::event::{ContactReport, Event, EventBuf, EventKind, StopReason};
use super::plane::Plane;
use crate::gait::Gait;
use crate::geometry::{Vec2, Vec3};
use crate::params::BasePlane;
use crate::params::GaitParams;
use crate::timing::TransferPlan;
use crate::{hollow, stability, MAX_LEGS};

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
pub(crate) enum Leg {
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
/// A hollow control in progress over one leg (Fig 7).
pub(crate) struct Hollow {
    pub(crate) leg: usize,
    pub(crate) t_nc: f64,
    pub(crate) r_prev: f64,
    pub(crate) r_n: f64,
    pub(crate) steps: u32,
    pub(crate) step_end_t: f64,
    pub(crate) s_start: f64,
    pub(crate) contact_t: Option<f64>,
    pub(crate) stopped: Option<StopReason>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Mode {
    Walking,
    Hollow(Hollow),
    /// Altitude control after a hollow control that stopped the gait: leg `leg` found the
    /// ground and the body closes its height gap before the gait goes on at `until_t`.
    Settling {
        leg: usize,
        until_t: f64,
    },
    Halted(StopReason),
}

/// The analytic gait state at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Core {
    pub(crate) g: Gait,
    pub(crate) t: f64,
    pub(crate) t_ref: f64,
    pub(crate) g_ref: f64,
    pub(crate) s_ref: f64,
    /// dg/dt, 1/s (0 while the clock is stopped).
    pub(crate) rate: f64,
    /// Body speed, mm/s.
    pub(crate) v: f64,
    /// Velocity-control factor and the gait time until which it holds.
    pub(crate) mu: f64,
    pub(crate) mu_until_g: f64,
    pub(crate) legs: [Leg; MAX_LEGS],
    pub(crate) mode: Mode,
    /// Time after which nothing moves (halted), else infinity.
    pub(crate) freeze_t: f64,
    /// When the front stability margin reaches zero at the present motion (recomputed after
    /// every event: between events the support polygon translates rigidly).
    pub(crate) stability_t: f64,
    /// An operator stop requested at this time: halt at the first four-leg stance after it.
    pub(crate) stop_request_t: Option<f64>,
    /// No contact feedback is coming (a sensor path is down): a transfer that ends without a
    /// report is taken as an on-time touch-down instead of a hole, so that a stop can reach
    /// its four-leg stance blind.
    pub(crate) assume_ground: bool,
    /// A new body speed requested at this time, applied at the next cycle boundary.
    pub(crate) speed_request: Option<(f64, f64)>,
    pub(crate) ignored_contacts: u32,
    /// A lift-off due this little before another leg's transfer end waits for that end to
    /// be decided, s (one tick: contact times are known to within a sample).
    pub(crate) tie_s: f64,
    /// Body height at `t_ref` (world z of the body origin above its start), mm: altitude
    /// control (0 with the fixed base plane). Foot heights inside the core are world
    /// heights; setpoints subtract the body height.
    pub(crate) body_z_ref: f64,
    /// What the body still has to climb (negative: descend) at `t_ref`, mm, and how fast it
    /// closes it, mm/s (in time, so also while the gait waits).
    pub(crate) gap_mm: f64,
    pub(crate) gap_rate_mm_s: f64,
    /// The base plane's slope along the direction of motion: the body's climb per mm of
    /// travel besides the gap.
    pub(crate) slope: f64,
    /// The base plane, world frame.
    pub(crate) plane: Plane,
}

#[derive(Clone, Copy, PartialEq, PartialOrd)]
pub(crate) enum Next {
    Contact(usize),
    TransferEnd(usize),
    StabilityLimit,
    OperatorStop,
    SpeedChange,
    VelocityEnd,
    StepEnd,
    KinematicLimit,
    Settled,
    LiftOff(usize),
}

/// How long [`Core::advance`] has nothing to do, as found by its last call (given no contact
/// report and no change to the state from outside): a call up to `t_to` with contacts known
/// up to `horizon` that [`Quiet::holds`] for processes no event, so it may be skipped
/// ([`Core::stay_quiet`]). It saves the engine the search for the next event on most ticks.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Quiet {
    /// The next event's time: nothing happens for a `t_to` below it.
    t_to_below: f64,
    /// For a transfer's end waiting for its contact report: nothing happens for a horizon
    /// below this, whatever `t_to` (None: the horizon does not matter).
    horizon_below: Option<f64>,
}

impl Quiet {
    /// Nothing known: the next call must search.
    pub(crate) const UNKNOWN: Quiet = Quiet { t_to_below: f64::NEG_INFINITY, horizon_below: None };

    pub(crate) fn holds(&self, t_to: f64, horizon: f64) -> bool {
        match self.horizon_below {
            Some(h) => horizon < h,
            None => t_to < self.t_to_below,
        }
    }
}

impl Core {
    /// The state at t = 0: every leg where its phase puts it, leg 1 just placed
    /// (decision: cycles, docs/decisions.md).
    pub fn new(g: Gait) -> Self {
        let p = &g.p;
        let mut legs = [Leg::Extra { t_nc: 0.0, g_nc: 0.0, end: Vec3::zeros() }; MAX_LEGS];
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
                *leg = Leg::Transfer { plan, g_lift: g_td + p.duty_factor, g_end: g_td + 1.0 };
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
            body_z_ref: 0.0,
            gap_mm: 0.0,
            gap_rate_mm_s: 0.0,
            slope: 0.0,
            plane: Plane::level(-p.base_height_mm),
        };
        core.refresh_stability_deadline();
        core
    }

    pub(crate) fn refresh_stability_deadline(&mut self) {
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

    pub(crate) fn t_of_g(&self, g: f64) -> f64 {
        if self.rate > 0.0 {
            self.t_ref + (g - self.g_ref) / self.rate
        } else {
            f64::INFINITY
        }
    }

    pub(crate) fn rebase(&mut self, t: f64) {
        let b = self.body_z_at(t);
        self.gap_mm -= self.gap_closed_at(t);
        self.body_z_ref = b;
        self.g_ref = self.gait_time_at(t);
        self.s_ref = self.travel_at(t);
        self.t_ref = t;
    }

    /// How much of the gap the body has closed by `t` since `t_ref`, mm (signed).
    fn gap_closed_at(&self, t: f64) -> f64 {
        let closed = (self.gap_rate_mm_s * (t - self.t_ref).max(0.0)).min(self.gap_mm.abs());
        closed.copysign(self.gap_mm)
    }

    pub(crate) fn period(&self) -> f64 {
        self.mu * self.g.p.period_s
    }

    /// Whether the base plane follows the supports (altitude control).
    pub(crate) fn follows(&self) -> bool {
        self.g.p.base_plane == BasePlane::Supports
    }

    /// Body height at `t` (not before the last event): world z of the body origin above
    /// where it started, mm.
    pub fn body_z_at(&self, t: f64) -> f64 {
        if self.gap_mm == 0.0 && self.slope == 0.0 {
            return self.body_z_ref;
        }
        self.body_z_ref + (self.travel_at(t) - self.s_ref) * self.slope + self.gap_closed_at(t)
    }

    /// The base plane, world frame (the body frame at the start).
    pub fn base_plane(&self) -> Plane {
        self.plane
    }

    /// Foot position of leg `i` (0-based) at time `t` (not earlier than the last event), in
    /// the body frame: the setpoint.
    pub fn foot(&self, i: usize, t: f64) -> Vec3 {
        let w = self.foot_world_z(i, t);
        Vec3::new(w.x, w.y, w.z - self.body_z_at(t.min(self.freeze_t)))
    }

    /// Foot position of leg `i` at `t`: x and y in the body frame, z in the world.
    pub(crate) fn foot_world_z(&self, i: usize, t: f64) -> Vec3 {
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
                let floor = self.g.p.min_foot_z_mm + self.body_z_at(t);
                let z = (end.z - self.g.p.vz_mm_s * (t - t_nc)).max(floor);
                Vec3::new(end.x, end.y, z)
            }
        }
    }

    /// Front and rear margins at time `t`, with support feet moved a further `extra_mm` back.
    pub(crate) fn margins_shifted(&self, t: f64, extra_mm: f64) -> (f64, f64) {
        self.support_margins(|i| self.foot(i, t).xy() - self.g.dir * extra_mm)
    }

    /// Front and rear margins of the support polygon with support leg `i`'s foot at
    /// `foot(i)`, body frame.
    fn support_margins(&self, foot: impl Fn(usize) -> Vec2) -> (f64, f64) {
        let mut feet = [Vec2::zeros(); MAX_LEGS];
        let mut k = 0;
        for i in 0..self.g.legs {
            if matches!(self.legs[i], Leg::Support { .. }) {
                feet[k] = foot(i);
                k += 1;
            }
        }
        stability::margins(&feet[..k], self.g.dir)
    }

    /// [`Core::lsm_at`] the instant whose setpoints are `feet_mm` (leg order), without
    /// working them out again.
    pub(crate) fn lsm_of_setpoints(&self, feet_mm: &[Vec3]) -> f64 {
        let (front, rear) = self.support_margins(|i| feet_mm[i].xy());
        front.min(rear)
    }

    /// LSM at time `t`, with support feet moved a further `extra_mm` back.
    pub(crate) fn lsm_shifted(&self, t: f64, extra_mm: f64) -> f64 {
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
            Leg::Transfer { plan, g_end, .. } => {
                let t_end = self.t_of_g(g_end);
                Some((t_end, plan.end_mm.z - self.body_z_at(t_end)))
            }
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
            Mode::Settling { .. } => GaitMode::Stopped,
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

    pub(crate) fn max_hollow_shift(&self) -> f64 {
        let mut m: f64 = 0.0;
        for leg in &self.legs[..self.g.legs] {
            if let Leg::Support { hollow_shift, .. } = leg {
                m = m.max(*hollow_shift);
            }
        }
        m
    }

    pub(crate) fn event(&self, t: f64, leg: usize, kind: EventKind, before: f64, after: f64) -> Event {
        Event {
            t_s: t,
            gait_time: self.gait_time_at(t),
            leg: leg as u8,
            kind,
            lsm_before_mm: before,
            lsm_after_mm: after,
        }
    }

    /// Effective time of contact report `c` for the current leg state: a touch-down on time
    /// (within the landing tolerance before the planned end, or [`Gait::late_s`] after it)
    /// counts at the end itself.
    pub(crate) fn contact_time(&self, c: &ContactReport) -> f64 {
        let i = c.leg as usize - 1;
        match self.legs[i] {
            Leg::Transfer { g_end, .. } => {
                let t_end = self.t_of_g(g_end);
                // On time up to late_s after the end (decision: late-landing, docs/decisions.md).
                if c.t_s >= t_end - self.g.on_time_s && c.t_s <= t_end + self.g.late_s {
                    t_end
                } else {
                    c.t_s
                }
            }
            _ => c.t_s,
        }
        .max(self.t)
    }

    pub(crate) fn next_event(&self, contacts: &[ContactReport], consumed: u64) -> Option<(f64, Next)> {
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
                    let t = if first_end >= t && first_end <= t + self.tie_s { first_end } else { t };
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
            let all_support = self.legs[..self.g.legs].iter().all(|l| matches!(l, Leg::Support { .. }));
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
                // Eq (17): the descent to h_e,max takes h_e,max / v_z.
                let t_re = hollow::extra_return_time_from_depth(self.h_e_max_mm(&h), self.g.p.vz_mm_s);
                consider(h.t_nc + t_re, Next::KinematicLimit);
            }
        }
        if let Mode::Settling { until_t, .. } = self.mode {
            consider(until_t, Next::Settled);
        }
        best
    }

    /// Advances to `t_to`, processing every event up to it in time order. Contacts are known
    /// up to `horizon`: the end of a transfer is not decided (contact or none) before
    /// `horizon` covers it, so the state may stop short of `t_to`; the next call goes on.
    /// Bit `k` of `consumed` marks `contacts[k]` as used.
    /// Returns how long there is nothing more to do: [`Quiet::UNKNOWN`] while a contact is
    /// left unused.
    pub(crate) fn advance(
        &mut self,
        t_to: f64,
        horizon: f64,
        contacts: &[ContactReport],
        consumed: &mut u64,
        events: &mut EventBuf,
    ) -> Quiet {
        let quiet = |q: Quiet, consumed: u64| {
            let all_used = (0..contacts.len()).all(|k| consumed & (1 << k) != 0);
            if all_used {
                q
            } else {
                Quiet::UNKNOWN
            }
        };
        let mut next_t = f64::INFINITY;
        while let Some((t_e, next)) = self.next_event(contacts, *consumed) {
            if t_e > t_to {
                next_t = t_e;
                break;
            }
            if let Next::TransferEnd(_) = next {
                if t_e + self.g.late_s > horizon {
                    // A touch-down report may still come for this instant.
                    return quiet(Quiet { t_to_below: t_e, horizon_below: Some(t_e + self.g.late_s) }, *consumed);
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
                Next::Settled => self.on_settled(t_e, events),
            }
            self.refresh_stability_deadline();
        }
        self.t = self.t.max(t_to);
        quiet(Quiet { t_to_below: next_t, horizon_below: None }, *consumed)
    }

    /// What [`Core::advance`] up to `t_to` does when `q` (its last result) holds and no
    /// contact is pending: the clock moves on, or waits for a report.
    pub(crate) fn stay_quiet(&mut self, q: Quiet, t_to: f64, horizon: f64) {
        debug_assert!(q.holds(t_to, horizon));
        debug_assert!(
            match self.next_event(&[], 0) {
                None => true,
                Some((t_e, next)) => {
                    t_e > t_to || (matches!(next, Next::TransferEnd(_)) && t_e + self.g.late_s > horizon)
                }
            },
            "a quiet state has an event due by {t_to}"
        );
        if q.horizon_below.is_none() {
            self.t = self.t.max(t_to);
        }
    }

    pub(crate) fn on_liftoff(&mut self, i: usize, t: f64, events: &mut EventBuf) {
        let Leg::Support { next_end_g, hollow_shift, protrusion_ext, .. } = self.legs[i] else {
            return;
        };
        let p = self.g.p;
        let before = self.lsm_at(t);
        let saved = self.legs[i];
        self.legs[i] = Leg::Extra { t_nc: t, g_nc: 0.0, end: Vec3::zeros() };
        let after_lift = self.lsm_at(t);
        self.legs[i] = saved;
        if after_lift <= 0.0 {
            // Lifting this leg would leave the centre of gravity outside the support polygon.
            self.halt(StopReason::Stability, t, events);
            return;
        }
        let start = self.foot_world_z(i, t);
        let mut end = self.transfer_target(i, next_end_g);
        let top = self.transfer_top(t, start.z, &mut end, next_end_g);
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
        self.legs[i] = Leg::Transfer { plan, g_lift: g_now, g_end: next_end_g };
        let after = self.lsm_at(t);
        let stroke = p.stroke_mm + 2.0 * (hollow_shift + protrusion_ext);
        events.push(self.event(t, i + 1, EventKind::LiftOff { stroke_mm: stroke }, before, after));
    }

    /// Leg `i` is on the ground at `pos` (body x, y; world z) from `t`; with altitude
    /// control the base plane is fitted anew to the supports.
    pub(crate) fn touch_down(&mut self, i: usize, pos: Vec3, t: f64, liftoff_g: f64, next_end_g: f64, ext: f64) {
        self.legs[i] = Leg::Support {
            td_pos: pos,
            td_s: self.travel_at(t),
            liftoff_g,
            next_end_g,
            hollow_shift: 0.0,
            protrusion_ext: ext,
        };
        if self.follows() {
            self.refit_base_plane(t);
        }
    }

    pub(crate) fn on_contact(&mut self, c: &ContactReport, t: f64, events: &mut EventBuf) {
        let i = c.leg as usize - 1;
        // Reported in the body frame; the core keeps world heights.
        let c = &if self.follows() {
            ContactReport { pos_mm: c.pos_mm + Vec3::new(0.0, 0.0, self.body_z_at(t)), ..*c }
        } else {
            *c
        };
        match self.legs[i] {
            Leg::Support { .. } => self.ignored_contacts += 1,
            Leg::Transfer { .. } => self.on_transfer_contact(i, c, t, events),
            Leg::Extra { .. } => self.on_extra_contact(i, c, t, events),
        }
    }

    /// Resumes after an operator stop, at time `t`.
    pub(crate) fn resume(&mut self, t: f64, events: &mut EventBuf) -> bool {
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
    pub(crate) fn halt(&mut self, reason: StopReason, t: f64, events: &mut EventBuf) {
        self.halt_with(reason, [f64::NAN; 2], t, events);
    }

    /// [`Core::halt`] with the numbers of the reason (see [`EventKind::Stop`]).
    pub(crate) fn halt_with(&mut self, reason: StopReason, detail_mm: [f64; 2], t: f64, events: &mut EventBuf) {
        let leg = match self.mode {
            Mode::Hollow(h) => h.leg + 1,
            Mode::Settling { leg, .. } => leg + 1,
            _ => 0,
        };
        self.rebase(t);
        self.rate = 0.0;
        self.v = 0.0;
        // Nothing moves: not even the body's height (the next touch-down after a resume sets
        // it again).
        self.gap_mm = 0.0;
        self.freeze_t = t;
        self.mode = Mode::Halted(reason);
        let l = self.lsm_at(t);
        events.push(self.event(t, leg, EventKind::Stop { reason, detail_mm }, l, l));
    }
}

/// A transfer whose vertical moves alone exceed its time: move at v_z and the rest as fast
/// as the plan allows. Only reached when velocity control could not fix the timing.
pub(crate) fn unreachable_plan(start: Vec3, end: Vec3, top: f64, dur: f64, vz: f64) -> TransferPlan {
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
