//! The gait stepped at a fixed tick, with a latency window for contact reports.
//!
//! Contact reports reach the engine late (the plant or the contact monitor sees a touch-down
//! only after it happened), so the engine keeps a *committed* [`Core`] at the horizon up to
//! which all contacts are known, and derives the present from it again whenever a contact is
//! new or pending (else the last present moves on). Decisions therefore never depend on the
//! tick rate or on reporting latency within the window. A tick with nothing due and no contact
//! pending does not search for the next event ([`Quiet`]).
//!
//! No heap allocation, no clock, no I/O.

use serde::Serialize;

use super::core::{initial_pose, Core, GaitMode, LegState, Mode, Quiet};
use super::event::{ContactReport, EventBuf, StopReason};
use crate::gait::Gait;
use crate::geometry::Vec3;
use crate::params::GaitParams;
use crate::MAX_LEGS;

/// Contact reports waiting for the committed state to reach them.
pub const MAX_PENDING_CONTACTS: usize = 64;
/// Largest reporting latency the engine absorbs exactly, in ticks.
pub const MAX_LATENCY_TICKS: u32 = 256;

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
    /// Body travel since the start along the direction of motion, mm (a path length: it
    /// goes on across a crab-angle change).
    pub travel_mm: f64,
    /// World x and y of the body origin, mm (the body frame at the start).
    pub body_xy_mm: [f64; 2],
    /// The crab angle the gait walks at, rad.
    pub crab_angle_rad: f64,
    /// Body height above where it started (world z of the body origin), mm: altitude
    /// control's doing (0 with the fixed base plane).
    pub body_z_mm: f64,
    /// The base plane, world frame (the body frame at the start).
    pub base_plane: super::plane::Plane,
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
    /// How long `committed` has nothing to do (reset by every change from outside).
    committed_quiet: Quiet,
    /// The present, derived from `committed` and the pending contacts. While no contact is
    /// pending or new it stays valid: the committed state will take the same decisions.
    present: Core,
    /// How long `present` has nothing to do.
    present_quiet: Quiet,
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
            committed_quiet: Quiet::UNKNOWN,
            present: core,
            present_quiet: Quiet::UNKNOWN,
            rebuild_present: false,
            late_events: EventBuf::default(),
            pending: [ContactReport { leg: 1, t_s: 0.0, pos_mm: Vec3::zeros() }; MAX_PENDING_CONTACTS],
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
                body_xy_mm: [0.0; 2],
                crab_angle_rad: params.crab_angle_rad,
                body_z_mm: 0.0,
                base_plane: super::plane::Plane::level(-params.base_height_mm),
                mode: GaitMode::Walking,
                events: EventBuf::default(),
            },
            scratch: EventBuf::default(),
            stats: EngineStats::default(),
        };
        let c = e.committed;
        fill(&mut e.out, e.gait.legs, &c, 0.0);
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
        self.committed_quiet = Quiet::UNKNOWN;
        self.rebuild_present = true;
    }

    /// Whether contact feedback is missing (the coordinator lost its monitor or bridge): from
    /// now on a transfer that ends without a contact report is taken as an on-time touch-down
    /// rather than a hole, so that a stop reaches its four-leg stance blind. Off again when
    /// feedback returns.
    pub fn assume_ground(&mut self, on: bool) {
        self.committed.assume_ground = on;
        self.committed_quiet = Quiet::UNKNOWN;
        self.rebuild_present = true;
    }

    /// Whether a transfer without a contact report is taken as an on-time touch-down
    /// ([`Engine::assume_ground`]).
    pub fn assumes_ground(&self) -> bool {
        self.committed.assume_ground
    }

    /// Whether the gait holds in a four-leg stance after an operator stop.
    pub fn halted_by_operator(&self) -> bool {
        matches!(self.committed.mode, Mode::Halted(StopReason::Operator))
    }

    /// Resumes after an operator stop; false (and nothing changes) when the gait is not
    /// stopped by the operator.
    pub fn request_start(&mut self) -> bool {
        let t = self.tick as f64 * self.dt_s;
        let mut sink = EventBuf::default();
        self.committed_quiet = Quiet::UNKNOWN;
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
        self.committed_quiet = Quiet::UNKNOWN;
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
        if pending.is_empty() && self.committed_quiet.holds(horizon, horizon) {
            self.committed.stay_quiet(self.committed_quiet, horizon, horizon);
        } else {
            self.committed_quiet =
                self.committed.advance(horizon, horizon, pending, &mut consumed, &mut self.out.events);
        }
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
            self.present_quiet = Quiet::UNKNOWN;
            self.rebuild_present = false;
        }
        let mut used = 0u64;
        self.scratch.clear();
        let pending = &self.pending[..self.pending_len];
        if pending.is_empty() && self.present_quiet.holds(t_now, f64::INFINITY) {
            self.present.stay_quiet(self.present_quiet, t_now, f64::INFINITY);
        } else {
            self.present_quiet = self.present.advance(t_now, f64::INFINITY, pending, &mut used, &mut self.scratch);
        }
        fill(&mut self.out, self.gait.legs, &self.present, t_now);
        // The gait's mode, stroke and period are decisions: publish the committed ones, so a
        // touch-down awaiting its report never shows as a one-tick hollow control.
        let c = &self.committed;
        self.out.mode = c.mode();
        self.out.stroke_mm = c.stroke_mm();
        self.out.period_s = c.period_and_speed().0;
        self.out.tick = self.tick;
        &self.out
    }
}

/// The output of `legs` legs at time `t` of `core` (the present), into `o`.
fn fill(o: &mut TickOutput, legs: usize, core: &Core, t: f64) {
    {
        o.t_s = t;
        o.gait_time = core.gait_time_at(t);
        for i in 0..legs {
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
        o.lsm_mm = core.lsm_of_setpoints(&o.setpoints_mm[..legs]);
        o.travel_mm = core.travel_at(t);
        let d = core.g.dir * o.travel_mm;
        o.body_xy_mm = [d.x, d.y];
        o.crab_angle_rad = core.g.p.crab_angle_rad;
        o.body_z_mm = core.body_z_at(t);
        o.base_plane = core.base_plane();
        o.mode = core.mode();
    }
}

#[cfg(test)]
mod blind_tests {
    use super::*;
    use crate::engine::EventKind;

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
        let downs = kinds.iter().filter(|k| matches!(k, EventKind::TouchDown { early: false, .. })).count();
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

#[cfg(test)]
mod late_report_tests {
    use super::*;
    use crate::engine::EventKind;

    /// Walks one cycle at 1 kHz with latency window `latency` on flat ground where every
    /// foot lands at its transfer's planned end, except leg `leg`'s first transfer, which
    /// finds the ground `late_mm` below it. Each report reaches the engine at the tick of
    /// the landing, so a longer window has it in hand before the transfer's end is decided.
    /// The events of that leg's first landing.
    fn first_landing(latency: u32, leg: usize, late_mm: f64) -> Vec<EventKind> {
        let p = GaitParams::section7();
        let tick_hz = 1000.0;
        let mut e = Engine::new(p, tick_hz, latency);
        // (delivery tick, report), and per leg whether its first transfer is done.
        let mut queue: Vec<(u64, ContactReport)> = Vec::new();
        let mut armed = [None::<(f64, f64)>; MAX_LEGS];
        let mut first_done = false;
        let mut kinds = Vec::new();
        for k in 1..=(p.period_s * tick_hz) as u64 {
            let now: Vec<ContactReport> = queue.iter().filter(|(d, _)| *d == k).map(|(_, c)| *c).collect();
            let out = *e.step(&now);
            for ev in out.events.as_slice() {
                if ev.leg as usize == leg + 1 && !first_done {
                    kinds.push(ev.kind);
                    first_done |= matches!(ev.kind, EventKind::TouchDown { .. } | EventKind::Contact);
                }
            }
            for i in 0..p.legs {
                if out.leg_state[i] != LegState::Transfer {
                    armed[i] = None;
                    continue;
                }
                let (t_end, z_end) = (out.landing_t_s[i], out.landing_z_mm[i]);
                if armed[i].is_none() && t_end.is_finite() {
                    let d_mm = if i == leg { late_mm } else { 0.0 };
                    armed[i] = Some((t_end + d_mm / p.vz_mm_s, z_end - d_mm));
                    let (t_c, z_c) = armed[i].unwrap();
                    let xy = out.setpoints_mm[i];
                    let report = ContactReport { leg: i as u8 + 1, t_s: t_c, pos_mm: Vec3::new(xy.x, xy.y, z_c) };
                    queue.push((((t_c * tick_hz).ceil() as u64).max(k + 1), report));
                }
            }
        }
        assert!(first_done, "leg {} landed: {kinds:?}", leg + 1);
        kinds
    }

    #[test]
    fn a_late_report_is_judged_by_when_the_foot_landed_not_by_when_the_report_came() {
        let leg = 1;
        for latency in [1, 4, 32] {
            // Ground 0.02 mm below the planned end (0.6 ms late at v_z): on time, in every
            // window, and no hollow control.
            let k = first_landing(latency, leg, 0.02);
            assert!(matches!(k.last(), Some(EventKind::TouchDown { early: false, .. })), "window {latency}: {k:?}");
            assert!(!k.iter().any(|k| matches!(k, EventKind::NoContact)), "window {latency}: {k:?}");
            // 0.5 mm below (14 ms late): a hole, in every window, even the one that has the
            // report in hand when the end is decided.
            let k = first_landing(latency, leg, 0.5);
            assert!(k.iter().any(|k| matches!(k, EventKind::NoContact)), "window {latency}: {k:?}");
            assert!(matches!(k.last(), Some(EventKind::Contact)), "window {latency}: {k:?}");
        }
    }
}
