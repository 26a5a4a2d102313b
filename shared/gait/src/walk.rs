//! A walk: the gait engine preceded by a reposition from a measured pose, and crab-angle
//! changes while walking (stop at a four-leg stance, reposition to the new angle's initial
//! pose, walk on).

use crate::engine::{initial_pose, ContactReport, Engine, GaitMode, LegState, TickOutput};
use crate::geometry::Vec3;
use crate::params::GaitParams;
use crate::reposition::{RepositionError, RepositionPlan, RepositionPlanner};
use crate::MAX_LEGS;

/// Feet of a four-leg stance farther than this from the base plane (z = -H0 in the body
/// frame) make a crab-angle change wait for ground sensing, mm.
pub const FLAT_STANCE_MM: f64 = 1.0;

/// Body shifts a crab-angle change's reposition search evaluates per tick
/// ([`RepositionPlanner::step`]): the planning is spread over the ticks of the stance (some
/// 0.2 s at 1 kHz), so that no tick of the control loop takes more than tens of
/// microseconds for it. In one tick, a whole plan took up to 1.7 ms, more than a 1 kHz
/// period.
pub const PLAN_CELLS_PER_TICK: usize = 128;

/// Where a crab-angle change asked of a [`Walk`] stands.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CrabChange {
    /// None asked for, or the last one is carried out.
    None,
    /// Asked for (radians): the gait stops at its next four-leg stance, then the feet move
    /// to the new angle's initial pose and the gait walks on at it.
    Pending(f64),
    /// The stance reached could not be repositioned for the angle (radians); the gait holds
    /// there, stopped by the operator.
    Failed(f64, CrabChangeError),
}

/// Why a crab-angle change was not carried out at the stance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CrabChangeError {
    /// A foot of the stance stands off the base plane: the reposition puts each foot down at
    /// a height it has not measured there, which needs touch-down sensing (not built).
    Uneven {
        /// Leg, 1-based.
        leg: usize,
        /// Its height off the plane, mm.
        off_mm: f64,
    },
    /// No stable one-leg-at-a-time order to the new pose.
    Reposition(RepositionError),
}

impl core::fmt::Display for CrabChangeError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Uneven { leg, off_mm } => write!(
                f,
                "foot {leg} stands {off_mm:.1} mm off the base plane: repositioning on uneven ground needs touch-down sensing, not built"
            ),
            Self::Reposition(e) => write!(f, "{e}"),
        }
    }
}

/// The gait engine preceded by a reposition from a measured pose. Ticks and times of the
/// output count from the start of the reposition; the engine's own start at tick
/// `reposition_ticks() + 1`. Contact reports are in the same time base.
///
/// A crab-angle change ([`Walk::request_crab_angle`]) starts a new segment: at the next
/// four-leg stance the engine is replaced by one at the new angle, preceded by a reposition
/// from that stance; ticks, times and the travel go on counting from the walk's start.
#[derive(Debug, Clone)]
pub struct Walk {
    plan: RepositionPlan,
    engine: Engine,
    tick: u64,
    /// Tick at which the current segment (reposition, then engine) started.
    segment_tick: u64,
    offset_s: f64,
    /// Travel of the segments before this one, mm.
    travel_offset_mm: f64,
    /// Where the body was in the world (the walk's start frame) when this segment began:
    /// the segment's engine counts its world frame from there, mm.
    origin_mm: Vec3,
    tick_hz: f64,
    latency_ticks: u32,
    /// Body speed of the last walking tick (an operator's speed carries over a change).
    walking_speed_mm_s: f64,
    crab: CrabChange,
    /// The reposition of a pending crab-angle change, being planned in the stance.
    planner: Option<RepositionPlanner>,
    out: TickOutput,
}

impl Walk {
    /// A walk that starts from `start` (the measured feet and whether each is on the
    /// ground; `None`: the initial pose).
    pub fn new(
        params: GaitParams,
        tick_hz: f64,
        latency_ticks: u32,
        start: Option<(&[Vec3], &[bool])>,
    ) -> Result<Self, RepositionError> {
        let target = initial_pose(params);
        let plan = match start {
            Some((pose, on_ground)) => RepositionPlanner::new(params, tick_hz, pose, on_ground)?.plan()?,
            None => RepositionPlanner::new(params, tick_hz, &target[..params.legs], &[])?.plan()?,
        };
        let engine = Engine::new(params, tick_hz, latency_ticks);
        let mut out = *engine.output();
        let offset_s = plan.ticks() as f64 / tick_hz;
        if plan.ticks() > 0 {
            out.setpoints_mm = plan.start();
            out.mode = GaitMode::Repositioning;
            out.speed_mm_s = 0.0;
            out.leg_state = [LegState::Support; MAX_LEGS];
        }
        Ok(Self {
            plan,
            engine,
            tick: 0,
            segment_tick: 0,
            offset_s,
            travel_offset_mm: 0.0,
            origin_mm: Vec3::zeros(),
            tick_hz,
            latency_ticks,
            walking_speed_mm_s: params.speed_mm_s,
            crab: CrabChange::None,
            planner: None,
            out,
        })
    }

    /// Asks for crab angle `deg` (degrees): checked as a scenario file's is (eq 4, static
    /// stability; the error says why and at which angles the robot walks), then the gait
    /// stops at its next four-leg stance, the feet move to the new angle's initial pose one
    /// leg at a time, and the gait walks on at the new angle.
    pub fn request_crab_angle(&mut self, deg: f64) -> Result<(), String> {
        self.engine.gait().p.check_crab_angle(deg)?;
        self.crab = CrabChange::Pending(crate::geometry::normalise_angle(deg.to_radians()));
        self.planner = None;
        if !self.engine.halted_by_operator() {
            self.engine.request_stop();
        }
        Ok(())
    }

    /// [`Engine::assume_ground`]; going blind (on) also drops a crab-angle change that is
    /// still pending: the feet are never repositioned without feedback.
    pub fn assume_ground(&mut self, on: bool) {
        self.engine.assume_ground(on);
        if on && matches!(self.crab, CrabChange::Pending(_)) {
            self.crab = CrabChange::None;
            self.planner = None;
        }
    }

    /// Where the last crab-angle change stands.
    pub fn crab_change(&self) -> CrabChange {
        self.crab
    }

    /// At a four-leg stance: plans, [`PLAN_CELLS_PER_TICK`] body shifts a tick, the
    /// reposition from the feet where they stand to crab angle `alpha`'s (radians) initial
    /// pose. `None`: not done yet. Allocation-free.
    fn plan_crab_angle(&mut self, alpha: f64) -> Option<Result<RepositionPlan, CrabChangeError>> {
        let p = GaitParams { crab_angle_rad: alpha, ..self.engine.gait().p };
        let legs = p.legs;
        if self.planner.is_none() {
            let feet = self.out.setpoints_mm;
            for (i, f) in feet.iter().enumerate().take(legs) {
                let off_mm = f.z + p.base_height_mm;
                if off_mm.abs() > FLAT_STANCE_MM {
                    return Some(Err(CrabChangeError::Uneven { leg: i + 1, off_mm }));
                }
            }
            match RepositionPlanner::new(p, self.tick_hz, &feet[..legs], &[true; MAX_LEGS][..legs]) {
                Ok(planner) => self.planner = Some(planner),
                Err(e) => return Some(Err(CrabChangeError::Reposition(e))),
            }
        }
        let done = self.planner.as_mut()?.step(PLAN_CELLS_PER_TICK)?;
        self.planner = None;
        Some(done.map_err(CrabChangeError::Reposition))
    }

    /// A new segment at crab angle `alpha` (radians) from the stance, with `plan` to the
    /// new angle's initial pose. Allocation-free.
    fn change_crab_angle(&mut self, alpha: f64, plan: RepositionPlan) {
        let p = GaitParams { crab_angle_rad: alpha, ..self.engine.gait().p };
        let mut engine = Engine::new(p, self.tick_hz, self.latency_ticks);
        engine.assume_ground(self.engine.assumes_ground());
        if (self.walking_speed_mm_s - p.speed_mm_s).abs() > 1e-9 {
            // The operator's speed: valid at the old angle, so at the new one (eq 8 does not
            // depend on the angle).
            let _ = engine.request_speed(self.walking_speed_mm_s);
        }
        self.travel_offset_mm = self.out.travel_mm;
        self.origin_mm = Vec3::new(self.out.body_xy_mm[0], self.out.body_xy_mm[1], self.out.body_z_mm);
        self.engine = engine;
        self.plan = plan;
        self.segment_tick = self.tick;
        self.offset_s = (self.tick + plan.ticks()) as f64 / self.tick_hz;
        if plan.ticks() > 0 {
            self.out.mode = GaitMode::Repositioning;
            self.out.speed_mm_s = 0.0;
        }
    }

    /// The reposition plan.
    pub fn plan(&self) -> &RepositionPlan {
        &self.plan
    }

    /// Ticks before the gait starts.
    pub fn reposition_ticks(&self) -> u64 {
        self.plan.ticks()
    }

    /// The engine, for operator requests (they apply from the gait's first tick).
    pub fn engine_mut(&mut self) -> &mut Engine {
        &mut self.engine
    }

    /// The engine.
    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    /// The output of the last step (the start pose before the first).
    pub fn output(&self) -> &TickOutput {
        &self.out
    }

    /// One tick. While repositioning, contact reports are not the gait's and are ignored;
    /// after it, their times are shifted into the engine's time base. Allocation-free.
    pub fn step(&mut self, contacts: &[ContactReport]) -> &TickOutput {
        // A crab-angle change is planned from the tick after the one that reached the stance
        // (the robot holds it meanwhile) and starts at the tick its plan is ready.
        if let CrabChange::Pending(alpha) = self.crab {
            if self.tick - self.segment_tick > self.plan.ticks() && self.engine.halted_by_operator() {
                match self.plan_crab_angle(alpha) {
                    None => {}
                    Some(Ok(plan)) => {
                        self.change_crab_angle(alpha, plan);
                        self.crab = CrabChange::None;
                    }
                    Some(Err(e)) => self.crab = CrabChange::Failed(alpha, e),
                }
            } else {
                // Walking again (an operator's start): planned afresh at the next stance.
                self.planner = None;
            }
        }
        self.tick += 1;
        let r = self.plan.ticks();
        let k = self.tick - self.segment_tick;
        if k <= r {
            let (pose, moving) = self.plan.at(k);
            self.out.tick = self.tick;
            self.out.t_s = self.tick as f64 * self.engine.dt_s();
            self.out.setpoints_mm = pose;
            self.out.leg_state = [LegState::Support; MAX_LEGS];
            if let Some(l) = moving {
                self.out.leg_state[l] = LegState::Transfer;
            }
            self.out.events = Default::default();
            return &self.out;
        }
        let mut shifted = [ContactReport { leg: 1, t_s: 0.0, pos_mm: Vec3::zeros() }; 64];
        let mut n = 0;
        for c in contacts {
            if c.t_s > self.offset_s && n < shifted.len() {
                shifted[n] = ContactReport { t_s: c.t_s - self.offset_s, ..*c };
                n += 1;
            }
        }
        let mut out = *self.engine.step(&shifted[..n]);
        out.tick += self.segment_tick + r;
        out.t_s += self.offset_s;
        out.travel_mm += self.travel_offset_mm;
        // The segment's world frame is the walk's, moved to where the body stood when it
        // began (the body does not turn: only its direction of travel does).
        let o = self.origin_mm;
        out.body_xy_mm = [out.body_xy_mm[0] + o.x, out.body_xy_mm[1] + o.y];
        out.body_z_mm += o.z;
        let g = out.base_plane.grad;
        out.base_plane.z0_mm += o.z - g[0] * o.x - g[1] * o.y;
        for e in out.events.as_mut_slice() {
            e.t_s += self.offset_s;
        }
        self.out = out;
        if out.mode == GaitMode::Walking {
            self.walking_speed_mm_s = out.speed_mm_s;
        }
        &self.out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Vec2;
    use crate::reposition::static_margin;

    #[test]
    fn a_crab_angle_change_stops_repositions_and_walks_on_at_the_new_angle() {
        let p = GaitParams::section7();
        let tick_hz = 100.0;
        let cycle = (p.period_s * tick_hz) as u64;
        let mut w = Walk::new(p, tick_hz, 1, None).unwrap();
        w.engine_mut().assume_ground(true);
        for _ in 0..cycle + cycle / 3 {
            w.step(&[]);
        }
        // Refused as the file would be, with the angles this robot walks at.
        let e = w.request_crab_angle(20.0).unwrap_err();
        assert!(e.contains("walks from -8.1 to 8.1 deg"), "{e}");
        assert_eq!(w.crab_change(), CrabChange::None);
        w.request_crab_angle(5.0).unwrap();
        let alpha = 5f64.to_radians();
        assert_eq!(w.crab_change(), CrabChange::Pending(alpha));
        let (mut last, mut modes) = (*w.output(), vec![w.output().mode]);
        let mut walked_ticks = 0;
        let mut directions = Vec::new();
        for _ in 0..12 * cycle {
            let out = *w.step(&[]);
            assert_eq!(out.tick, last.tick + 1, "ticks go on counting");
            assert!((out.t_s - last.t_s - 1.0 / tick_hz).abs() < 1e-9, "so does time");
            assert!(out.travel_mm >= last.travel_mm - 1e-9, "and the travel");
            let support: Vec<Vec2> = (0..p.legs)
                .filter(|&i| out.leg_state[i] == LegState::Support)
                .map(|i| out.setpoints_mm[i].xy())
                .collect();
            if support.len() >= 3 {
                assert!(static_margin(&support) > 0.0, "statically stable at tick {}: {support:?}", out.tick);
            }
            assert!(support.len() >= 3, "never fewer than three feet down at tick {}", out.tick);
            if modes.last() != Some(&out.mode) {
                modes.push(out.mode);
            }
            if out.mode == GaitMode::Walking && modes.contains(&GaitMode::Repositioning) {
                walked_ticks += 1;
                // A foot in support on both ticks moves back along the new direction.
                for i in 0..p.legs {
                    if out.leg_state[i] == LegState::Support && last.leg_state[i] == LegState::Support {
                        let d = last.setpoints_mm[i].xy() - out.setpoints_mm[i].xy();
                        if d.norm() > 1e-6 {
                            directions.push(d.y.atan2(d.x));
                        }
                    }
                }
            }
            last = out;
            if walked_ticks > 2 * cycle {
                break;
            }
        }
        assert_eq!(w.crab_change(), CrabChange::None);
        assert!(
            modes.ends_with(&[GaitMode::Halted, GaitMode::Repositioning, GaitMode::Walking]),
            "stop, reposition, walk on: {modes:?}"
        );
        assert!(walked_ticks > 2 * cycle, "walked two cycles at the new angle");
        assert!(!directions.is_empty());
        for a in &directions {
            assert!((a - alpha).abs() < 1e-6, "support feet move along 5 deg, not {}", a.to_degrees());
        }
        assert_eq!(w.engine().gait().p.crab_angle_rad, alpha);
    }

    #[test]
    fn a_change_is_planned_over_several_ticks_of_the_stance_and_afresh_after_a_start() {
        let p = GaitParams::section7();
        let tick_hz = 1000.0;
        let mut w = Walk::new(p, tick_hz, 1, None).unwrap();
        w.engine_mut().assume_ground(true);
        for _ in 0..(p.period_s * tick_hz / 3.0) as u64 {
            w.step(&[]);
        }
        w.request_crab_angle(5.0).unwrap();
        let halted = |w: &mut Walk| {
            for _ in 0..(2.0 * p.period_s * tick_hz) as u64 {
                if w.step(&[]).mode == GaitMode::Halted {
                    return *w.output();
                }
            }
            panic!("no stance reached");
        };
        let first = halted(&mut w);
        for _ in 0..5 {
            assert_eq!(w.step(&[]).mode, GaitMode::Halted, "planning, holding the stance");
            assert_eq!(w.output().setpoints_mm, first.setpoints_mm);
        }
        assert!(matches!(w.crab_change(), CrabChange::Pending(_)));
        // An operator's start before the plan is ready: the gait walks on at the old angle,
        // and the change waits for the next stance, planned from there.
        w.engine_mut().request_start();
        for _ in 0..(p.period_s * tick_hz / 4.0) as u64 {
            assert_ne!(w.step(&[]).mode, GaitMode::Repositioning);
        }
        assert_eq!(w.engine().gait().p.crab_angle_rad, 0.0);
        w.engine_mut().request_stop();
        let second = halted(&mut w);
        assert_ne!(second.setpoints_mm, first.setpoints_mm, "a different stance");
        let mut planning_ticks = 0;
        while w.step(&[]).mode == GaitMode::Halted {
            planning_ticks += 1;
            assert!(planning_ticks < 10_000, "the plan is made");
        }
        assert_eq!(w.output().mode, GaitMode::Repositioning);
        assert!(planning_ticks > 10, "spread over the stance's ticks: {planning_ticks}");
        assert_eq!(w.plan().start(), second.setpoints_mm, "planned from where the robot stands now");
        assert_eq!(w.crab_change(), CrabChange::None);
        assert_eq!(w.engine().gait().p.crab_angle_rad, 5f64.to_radians());
    }

    #[test]
    fn a_crab_angle_change_waits_for_ground_sensing_on_uneven_ground() {
        let p = GaitParams::section7();
        let mut w = Walk::new(p, 100.0, 1, None).unwrap();
        w.engine_mut().assume_ground(true);
        w.engine_mut().request_stop();
        for _ in 0..(p.period_s * 100.0) as u64 {
            w.step(&[]);
        }
        assert!(w.engine().halted_by_operator());
        // A stance with a foot 5 mm above the plane (a step): not repositioned blind.
        w.out.setpoints_mm[2].z += 5.0;
        w.request_crab_angle(5.0).unwrap();
        w.step(&[]);
        match w.crab_change() {
            CrabChange::Failed(_, e @ CrabChangeError::Uneven { leg: 3, .. }) => {
                assert!(e.to_string().contains("touch-down sensing"), "{e}")
            }
            c => panic!("{c:?}"),
        }
        assert!(w.engine().halted_by_operator(), "it holds where it stopped");
    }
}
