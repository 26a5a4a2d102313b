//! Starting from wherever the feet are: a restarted coordinator finds the robot standing in
//! some pose (where the previous run stopped or was held), not in the gait's initial pose.
//! [`Walk`] first moves the feet to the initial pose one leg at a time, each lifted by the
//! transfer clearance, carried at the speed limits and put down, with the body still and the
//! other legs on the ground. Every lift is chosen so that the body's centre stays inside the
//! support polygon of the legs left on the ground (static margin > 0); a pose from which no
//! such order exists is refused, not walked. Then the gait engine runs as usual, its ticks
//! and times shifted by the reposition's length.

use crate::engine::{initial_pose, ContactReport, Engine, GaitMode, LegState, TickOutput};
use crate::gait::Gait;
use crate::geometry::{Vec2, Vec3};
use crate::params::GaitParams;
use crate::MAX_LEGS;

/// Feet closer than this to their initial position are not moved, mm.
pub const START_TOLERANCE_MM: f64 = 2.0;

/// Static stability margin of a support pattern: the smallest distance from the origin (the
/// body's centre projection) to an edge of the support polygon of `feet_mm`, negative when
/// the origin lies outside. Fewer than three feet have no area: minus infinity.
/// Allocation-free: an edge is a pair of feet with every other foot on its left.
pub fn static_margin(feet_mm: &[Vec2]) -> f64 {
    let n = feet_mm.len();
    if n < 3 {
        return f64::NEG_INFINITY;
    }
    let cross = |a: Vec2, b: Vec2, p: Vec2| (b.x - a.x) * (p.y - a.y) - (b.y - a.y) * (p.x - a.x);
    let mut margin = f64::INFINITY;
    let mut edges = 0;
    for i in 0..n {
        for j in 0..n {
            let (a, b) = (feet_mm[i], feet_mm[j]);
            let len = (b - a).norm();
            if i == j || len < 1e-9 {
                continue;
            }
            let hull_edge = (0..n).filter(|&k| k != i && k != j).all(|k| cross(a, b, feet_mm[k]) / len > 1e-9);
            if hull_edge {
                edges += 1;
                margin = margin.min(cross(a, b, Vec2::zeros()) / len);
            }
        }
    }
    if edges < 3 {
        f64::NEG_INFINITY // collinear feet
    } else {
        margin
    }
}

/// A pose from which the initial pose cannot be reached one leg at a time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RepositionError {
    /// A foot position is NaN or infinite.
    NotFinite {
        /// Leg, 1-based.
        leg: usize,
    },
    /// The body's centre lies outside the support polygon of the feet on the ground.
    Unstable {
        /// The static margin, mm (≤ 0).
        margin_mm: f64,
    },
    /// A foot would leave its working volume while the body is shifted over the support.
    OutOfReach {
        /// Leg, 1-based.
        leg: usize,
    },
}

impl core::fmt::Display for RepositionError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match *self {
            RepositionError::NotFinite { leg } => write!(f, "the measured position of leg {leg} is not finite"),
            RepositionError::Unstable { margin_mm } => write!(
                f,
                "the robot does not stand statically stable (static margin {margin_mm:.1} mm): it cannot be walked to the gait's initial pose"
            ),
            RepositionError::OutOfReach { leg } => write!(
                f,
                "bringing the robot to the gait's initial pose would take leg {leg} out of its working volume"
            ),
        }
    }
}

impl std::error::Error for RepositionError {}

/// Body shift (every foot on the ground moved by it) that lets `leg` be lifted: the
/// shortest on a 5 mm grid within 150 mm that gives the remaining support a static margin of
/// [`LIFT_MARGIN_MM`] while every foot, and the leg's target (shifted too), stays in its
/// working volume; failing that, the one with the widest margin. `None`: no shift keeps the
/// feet in their working volumes.
fn best_shift(gait: &Gait, pose: &[Vec3; MAX_LEGS], leg: usize, target: Vec3) -> Option<(Vec2, f64)> {
    let legs = gait.legs;
    const STEP_MM: f64 = 5.0;
    const STEPS: i32 = 30;
    let mut best: Option<(Vec2, f64)> = None;
    for ix in -STEPS..=STEPS {
        for iy in -STEPS..=STEPS {
            let d = Vec2::new(ix as f64 * STEP_MM, iy as f64 * STEP_MM);
            let moved = |p: Vec3| Vec3::new(p.x + d.x, p.y + d.y, p.z);
            if !(0..legs).all(|i| gait.in_working_volume(i, moved(pose[i])))
                || !gait.in_working_volume(leg, moved(target))
            {
                continue;
            }
            let mut s = [Vec2::zeros(); MAX_LEGS];
            let mut n = 0;
            for (k, p) in pose.iter().enumerate().take(legs) {
                if k != leg {
                    s[n] = moved(*p).xy();
                    n += 1;
                }
            }
            let m = static_margin(&s[..n]);
            let better = match best {
                None => true,
                Some((bd, bm)) => preferred((d, m), (bd, bm)),
            };
            if better {
                best = Some((d, m));
            }
        }
    }
    best
}

/// Whether body shift `a` (shift, margin) is better than `b`: reaching [`LIFT_MARGIN_MM`]
/// first, then the shorter shift; below it, the wider margin.
fn preferred(a: (Vec2, f64), b: (Vec2, f64)) -> bool {
    match (a.1 >= LIFT_MARGIN_MM, b.1 >= LIFT_MARGIN_MM) {
        (true, false) => true,
        (true, true) => a.0.norm() < b.0.norm() - 1e-9,
        (false, false) => a.1 > b.1,
        (false, true) => false,
    }
}

/// Most segments of a plan: per leg a body shift, a lift, a carry and a descent, then the
/// shift back.
const MAX_SEGMENTS: usize = 4 * MAX_LEGS + 1;

/// Static margin the body is shifted to, where it can be, before a leg is lifted, mm.
pub const LIFT_MARGIN_MM: f64 = 20.0;

/// Every foot moving in a straight line from `from` to `to` over `ticks`.
#[derive(Debug, Clone, Copy)]
struct Segment {
    from: [Vec3; MAX_LEGS],
    to: [Vec3; MAX_LEGS],
    ticks: u64,
    lifted: Option<usize>,
}

impl Segment {
    fn at(&self, k: u64) -> [Vec3; MAX_LEGS] {
        if k >= self.ticks {
            return self.to;
        }
        let f = k as f64 / self.ticks as f64;
        let mut p = self.from;
        for (i, q) in p.iter_mut().enumerate() {
            *q = self.from[i] + (self.to[i] - self.from[i]) * f;
        }
        p
    }
}

/// The moves from a measured pose to the gait's initial pose.
#[derive(Debug, Clone, Copy)]
pub struct RepositionPlan {
    start: [Vec3; MAX_LEGS],
    segments: [Segment; MAX_SEGMENTS],
    n: usize,
    ticks: u64,
}

impl RepositionPlan {
    /// Plans the moves from `start_mm` (one position per leg; `on_ground` per leg) at
    /// `tick_hz`. A leg in the air is put down first, at its place in the initial pose.
    /// Then each leg off its initial position by more than [`START_TOLERANCE_MM`] moves in
    /// the gait's lift-off order: the body first shifts over the support triangle of the
    /// other legs (to a static margin of [`LIFT_MARGIN_MM`]), the leg is lifted by the
    /// clearance, carried and put down. At the end the body shifts back, all feet on the
    /// ground. Feet move at the gait's speed limits, the body at its walking speed.
    pub fn new(
        params: GaitParams,
        tick_hz: f64,
        start_mm: &[Vec3],
        on_ground: &[bool],
    ) -> Result<Self, RepositionError> {
        let legs = params.legs;
        let gait = Gait::new(params);
        let target = initial_pose(params);
        let mut pose = [Vec3::zeros(); MAX_LEGS];
        for (i, p) in start_mm.iter().take(legs).enumerate() {
            if !p.iter().all(|c| c.is_finite()) {
                return Err(RepositionError::NotFinite { leg: i + 1 });
            }
            pose[i] = *p;
        }
        let mut plan = Self {
            start: pose,
            segments: [Segment { from: pose, to: pose, ticks: 0, lifted: None }; MAX_SEGMENTS],
            n: 0,
            ticks: 0,
        };
        let top_z = params.min_foot_z_mm + params.working_height_mm;
        let v_z = params.vz_mm_s.min(params.vz_max_mm_s);
        let ticks_for = |d_mm: f64, v_mm_s: f64| (d_mm.abs() / v_mm_s * tick_hz - 1e-9).ceil().max(0.0) as u64;
        let push =
            |plan: &mut Self, to: [Vec3; MAX_LEGS], lifted: Option<usize>, v_mm_s: f64, from: &mut [Vec3; MAX_LEGS]| {
                let d = (0..legs).map(|i| (to[i] - from[i]).norm()).fold(0.0, f64::max);
                let ticks = ticks_for(d, v_mm_s);
                if ticks > 0 {
                    plan.segments[plan.n] = Segment { from: *from, to, ticks, lifted };
                    plan.n += 1;
                    plan.ticks += ticks;
                }
                *from = to;
            };
        // Body shift so far: every foot on the ground sits `shift` away from where it would
        // be with the body unshifted.
        let mut shift = Vec3::zeros();
        let step_leg = |plan: &mut Self, pose: &mut [Vec3; MAX_LEGS], leg: usize, shift: Vec3| {
            let (from, to) = (pose[leg], target[leg] + shift);
            if !gait.in_working_volume(leg, to) {
                return Err(RepositionError::OutOfReach { leg: leg + 1 });
            }
            let lift_z = (from.z.max(to.z) + params.clearance_mm).min(top_z).max(from.z.max(to.z));
            let mut p = *pose;
            p[leg].z = lift_z;
            push(plan, p, Some(leg), v_z, pose);
            p[leg] = Vec3::new(to.x, to.y, lift_z);
            push(plan, p, Some(leg), params.vxy_max_mm_s, pose);
            p[leg] = to;
            push(plan, p, Some(leg), v_z, pose);
            Ok(())
        };
        let mut todo = [false; MAX_LEGS];
        for i in 0..legs {
            todo[i] = (pose[i] - target[i]).norm() > START_TOLERANCE_MM;
        }
        // A foot in the air first: the others are what carries the robot now.
        for leg in 0..legs {
            if !on_ground.get(leg).copied().unwrap_or(true) {
                step_leg(&mut plan, &mut pose, leg, shift)?;
                todo[leg] = false;
            }
        }
        let support = |pose: &[Vec3; MAX_LEGS], without: Option<usize>| {
            let mut s = [Vec2::zeros(); MAX_LEGS];
            let mut n = 0;
            for (k, p) in pose.iter().enumerate().take(legs) {
                if Some(k) != without {
                    s[n] = p.xy();
                    n += 1;
                }
            }
            (s, n)
        };
        if todo.iter().any(|t| *t) {
            let (s, n) = support(&pose, None);
            let m = static_margin(&s[..n]);
            if m <= 0.0 {
                return Err(RepositionError::Unstable { margin_mm: m });
            }
        }
        // In the gait's lift-off order, starting after leg 1 (just placed in the initial pose).
        let mut order = [0usize; MAX_LEGS];
        for (k, o) in order.iter_mut().enumerate().take(legs) {
            *o = k;
        }
        let beta = params.duty_factor;
        order[..legs].sort_by(|a, b| {
            let la = (gait.phase[*a] + beta).rem_euclid(1.0);
            let lb = (gait.phase[*b] + beta).rem_euclid(1.0);
            la.total_cmp(&lb)
        });
        let mut left = todo.iter().filter(|t| **t).count();
        while left > 0 {
            // The leg to lift next: the one whose lift needs the shortest body shift to reach
            // the margin goal (ties: the gait's lift-off order); failing that, the one that
            // gets the widest margin.
            let mut best: Option<(usize, Vec2, f64, bool)> = None;
            for &leg in order.iter().take(legs).filter(|&&l| todo[l]) {
                let Some((d, m)) = best_shift(&gait, &pose, leg, target[leg] + shift) else {
                    continue;
                };
                let reaches = m >= LIFT_MARGIN_MM;
                let better = match best {
                    None => true,
                    Some((_, bd, bm, _)) => preferred((d, m), (bd, bm)),
                };
                if better {
                    best = Some((leg, d, m, reaches));
                }
            }
            let Some((leg, d, m, _)) = best else {
                return Err(RepositionError::OutOfReach {
                    leg: order.iter().take(legs).find(|&&l| todo[l]).map_or(0, |l| l + 1),
                });
            };
            if m <= 0.0 {
                return Err(RepositionError::Unstable { margin_mm: m });
            }
            if d.norm() > 0.0 {
                let mut p = pose;
                for q in p.iter_mut().take(legs) {
                    q.x += d.x;
                    q.y += d.y;
                }
                shift += Vec3::new(d.x, d.y, 0.0);
                push(&mut plan, p, None, params.speed_mm_s, &mut pose);
            }
            step_leg(&mut plan, &mut pose, leg, shift)?;
            todo[leg] = false;
            left -= 1;
        }
        // Shift back: every foot on the ground, where the gait starts.
        if shift.norm() > 0.0 {
            push(&mut plan, target, None, params.speed_mm_s, &mut pose);
        }
        Ok(plan)
    }

    /// Ticks the reposition takes (0: the robot already stands in the initial pose).
    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    /// The legs in the order they are lifted, 0-based.
    pub fn order(&self) -> impl Iterator<Item = usize> + '_ {
        let mut last = None;
        self.segments[..self.n].iter().filter_map(move |s| {
            let l = s.lifted.filter(|l| Some(*l) != last);
            if s.lifted.is_some() {
                last = s.lifted;
            }
            l
        })
    }

    /// Feet at tick `k` (1 ..= [`ticks`](Self::ticks)), and the leg in the air.
    pub fn at(&self, k: u64) -> ([Vec3; MAX_LEGS], Option<usize>) {
        let mut rest = k;
        for s in &self.segments[..self.n] {
            if rest <= s.ticks {
                return (s.at(rest), s.lifted);
            }
            rest -= s.ticks;
        }
        (self.segments[..self.n].last().map(|s| s.to).unwrap_or(self.start), None)
    }
}

/// Feet of a four-leg stance farther than this from the base plane (z = -H0 in the body
/// frame) make a crab-angle change wait for ground sensing, mm.
pub const FLAT_STANCE_MM: f64 = 1.0;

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
    tick_hz: f64,
    latency_ticks: u32,
    /// Body speed of the last walking tick (an operator's speed carries over a change).
    walking_speed_mm_s: f64,
    crab: CrabChange,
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
            Some((pose, on_ground)) => RepositionPlan::new(params, tick_hz, pose, on_ground)?,
            None => RepositionPlan::new(params, tick_hz, &target[..params.legs], &[])?,
        };
        let engine = Engine::new(params, tick_hz, latency_ticks);
        let mut out = *engine.output();
        let offset_s = plan.ticks() as f64 / tick_hz;
        if plan.ticks() > 0 {
            out.setpoints_mm = plan.start;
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
            tick_hz,
            latency_ticks,
            walking_speed_mm_s: params.speed_mm_s,
            crab: CrabChange::None,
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
        if !self.engine.halted_by_operator() {
            self.engine.request_stop();
        }
        Ok(())
    }

    /// Where the last crab-angle change stands.
    pub fn crab_change(&self) -> CrabChange {
        self.crab
    }

    /// At a four-leg stance: a new segment at crab angle `alpha` (radians), from the feet
    /// where they stand. Allocation-free.
    fn change_crab_angle(&mut self, alpha: f64) -> Result<(), CrabChangeError> {
        let old = self.engine.gait().p;
        let p = GaitParams { crab_angle_rad: alpha, ..old };
        let legs = p.legs;
        let feet = self.out.setpoints_mm;
        for (i, f) in feet.iter().enumerate().take(legs) {
            let off_mm = f.z + p.base_height_mm;
            if off_mm.abs() > FLAT_STANCE_MM {
                return Err(CrabChangeError::Uneven { leg: i + 1, off_mm });
            }
        }
        let plan = RepositionPlan::new(p, self.tick_hz, &feet[..legs], &[true; MAX_LEGS][..legs])
            .map_err(CrabChangeError::Reposition)?;
        let mut engine = Engine::new(p, self.tick_hz, self.latency_ticks);
        engine.assume_ground(self.engine.assumes_ground());
        if (self.walking_speed_mm_s - p.speed_mm_s).abs() > 1e-9 {
            // The operator's speed: valid at the old angle, so at the new one (eq 8 does not
            // depend on the angle).
            let _ = engine.request_speed(self.walking_speed_mm_s);
        }
        self.travel_offset_mm = self.out.travel_mm;
        self.engine = engine;
        self.plan = plan;
        self.segment_tick = self.tick;
        self.offset_s = (self.tick + plan.ticks()) as f64 / self.tick_hz;
        if plan.ticks() > 0 {
            self.out.mode = GaitMode::Repositioning;
            self.out.speed_mm_s = 0.0;
        }
        Ok(())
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
        // A crab-angle change starts at the tick after the one that reached the stance.
        if let CrabChange::Pending(alpha) = self.crab {
            if self.tick - self.segment_tick > self.plan.ticks() && self.engine.halted_by_operator() {
                self.crab = match self.change_crab_angle(alpha) {
                    Ok(()) => CrabChange::None,
                    Err(e) => CrabChange::Failed(alpha, e),
                };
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

    fn v2(x: f64, y: f64) -> Vec2 {
        Vec2::new(x, y)
    }

    #[test]
    fn static_margin_of_a_square_and_a_triangle() {
        let square = [v2(-10.0, -10.0), v2(10.0, -10.0), v2(10.0, 10.0), v2(-10.0, 10.0)];
        assert!((static_margin(&square) - 10.0).abs() < 1e-12);
        // The origin outside a triangle: negative, the distance to the nearest edge line.
        let tri = [v2(1.0, -5.0), v2(6.0, 0.0), v2(1.0, 5.0)];
        assert!((static_margin(&tri) + 1.0).abs() < 1e-12);
        assert_eq!(static_margin(&square[..2]), f64::NEG_INFINITY);
        assert_eq!(static_margin(&[v2(0.0, 0.0), v2(1.0, 0.0), v2(2.0, 0.0)]), f64::NEG_INFINITY);
    }

    #[test]
    fn the_initial_pose_needs_no_reposition() {
        let p = GaitParams::section7();
        let w = Walk::new(p, 100.0, 1, None).unwrap();
        assert_eq!(w.reposition_ticks(), 0);
        let mut plain = Engine::new(p, 100.0, 1);
        let mut w = w;
        for _ in 0..500 {
            let a = *plain.step(&[]);
            let b = *w.step(&[]);
            assert_eq!(a.setpoints_mm, b.setpoints_mm);
            assert_eq!(a.tick, b.tick);
        }
    }

    /// Walks `w` through its reposition, checking every tick: one leg in the air at most,
    /// statically stable, within the speed limits, feet on the ground fixed to the ground
    /// (all moving together while the body shifts), ending in the initial pose.
    fn check_reposition(p: GaitParams, tick_hz: f64, w: &mut Walk, start: &[Vec3; MAX_LEGS]) {
        let target = initial_pose(p);
        let r = w.reposition_ticks();
        let mut prev = *start;
        let dt = 1.0 / tick_hz;
        for k in 1..=r {
            let out = *w.step(&[]);
            assert_eq!(out.tick, k);
            assert_eq!(out.mode, GaitMode::Repositioning);
            let in_air: Vec<usize> = (0..p.legs).filter(|&i| out.leg_state[i] == LegState::Transfer).collect();
            assert!(in_air.len() <= 1, "one leg at a time");
            let support: Vec<Vec2> =
                (0..p.legs).filter(|i| !in_air.contains(i)).map(|i| out.setpoints_mm[i].xy()).collect();
            assert!(static_margin(&support) > 0.0, "statically stable at tick {k}");
            let body = out.setpoints_mm[0] - prev[0];
            for i in 0..p.legs {
                let d = out.setpoints_mm[i] - prev[i];
                assert!(d.z.abs() <= p.vz_max_mm_s * dt + 1e-9, "tick {k} leg {i}: dz {}", d.z);
                assert!(d.xy().norm() <= p.vxy_max_mm_s * dt + 1e-9, "tick {k} leg {i}");
                if in_air.is_empty() {
                    assert!((d - body).norm() < 1e-9, "tick {k}: the body shifts, every foot with it");
                    assert!(d.z.abs() < 1e-12);
                } else if !in_air.contains(&i) {
                    assert_eq!(d.norm(), 0.0, "tick {k}: leg {i} stays on the ground");
                }
            }
            prev = out.setpoints_mm;
        }
        for i in 0..p.legs {
            assert!((prev[i] - target[i]).norm() < 1e-9, "ends in the initial pose: leg {i}");
        }
        // Then the gait, as a plain engine runs it, shifted by r ticks.
        let mut plain = Engine::new(p, tick_hz, 1);
        for _ in 0..300 {
            let a = *plain.step(&[]);
            let b = *w.step(&[]);
            assert_eq!(b.tick, a.tick + r);
            assert!((b.t_s - a.t_s - r as f64 * dt).abs() < 1e-9);
            assert_eq!(a.setpoints_mm, b.setpoints_mm);
            assert_eq!(a.mode, b.mode);
        }
    }

    #[test]
    fn a_displaced_pose_is_walked_back_one_stable_leg_at_a_time() {
        let p = GaitParams::section7();
        let mut start = initial_pose(p);
        for (i, s) in start.iter_mut().enumerate().take(p.legs) {
            s.x += if i % 2 == 0 { 15.0 } else { -15.0 };
            s.y += 10.0;
        }
        start[2].z += 20.0;
        let mut w = Walk::new(p, 100.0, 1, Some((&start[..p.legs], &[true; 4]))).unwrap();
        assert!(w.reposition_ticks() > 0);
        assert_eq!(w.plan().order().count(), p.legs);
        check_reposition(p, 100.0, &mut w, &start);
    }

    #[test]
    fn any_pose_of_the_walking_gait_is_walked_back_to_the_start() {
        // Where a stopped or killed coordinator leaves the robot: every 0.25 s of two cycles,
        // with a leg in the air where the gait has one there.
        let p = GaitParams::section7();
        let tick_hz = 100.0;
        let mut e = Engine::new(p, tick_hz, 1);
        let mut tried = 0;
        for k in 1..=(2.0 * p.period_s * tick_hz) as u64 {
            let out = *e.step(&[]);
            if k % 25 != 0 {
                continue;
            }
            let on_ground: Vec<bool> = (0..p.legs).map(|i| out.leg_state[i] == LegState::Support).collect();
            let mut w = Walk::new(p, tick_hz, 1, Some((&out.setpoints_mm[..p.legs], &on_ground)))
                .unwrap_or_else(|e| panic!("tick {k}: {e}"));
            check_reposition(p, tick_hz, &mut w, &out.setpoints_mm);
            tried += 1;
        }
        assert!(tried > 10);
    }

    #[test]
    fn an_unstable_pose_is_refused() {
        let p = GaitParams::section7();
        let mut start = initial_pose(p);
        // All feet far to one side: the centre is outside the support.
        for s in start.iter_mut().take(p.legs) {
            s.y += 2000.0;
        }
        match Walk::new(p, 100.0, 1, Some((&start[..p.legs], &[true; 4]))) {
            Err(RepositionError::Unstable { margin_mm }) => assert!(margin_mm <= 0.0),
            other => panic!("expected Unstable, got {:?}", other.map(|w| w.reposition_ticks())),
        }
        start[1].x = f64::NAN;
        assert!(matches!(
            Walk::new(p, 100.0, 1, Some((&start[..p.legs], &[true; 4]))),
            Err(RepositionError::NotFinite { leg: 2 })
        ));
    }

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
