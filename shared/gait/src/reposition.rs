//! Starting from wherever the feet are: a restarted coordinator finds the robot standing in
//! some pose (where the previous run stopped or was held), not in the gait's initial pose.
//! [`crate::Walk`] first moves the feet to the initial pose one leg at a time, each lifted by the
//! transfer clearance, carried at the speed limits and put down, with the body still and the
//! other legs on the ground. Every lift is chosen so that the body's centre stays inside the
//! support polygon of the legs left on the ground (static margin > 0); a pose from which no
//! such order exists is refused, not walked. Then the gait engine runs as usual, its ticks
//! and times shifted by the reposition's length.

use crate::engine::initial_pose;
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

/// Body shifts tried before a leg is lifted: a square grid of this pitch, mm ...
const STEP_MM: f64 = 5.0;
/// ... reaching this many steps each way (150 mm).
const STEPS: i32 = 30;
const SIDE: usize = 2 * STEPS as usize + 1;
/// Body shifts one search for a lift tries (every cell of the grid).
pub const GRID_CELLS: usize = SIDE * SIDE;

/// Cells skipped (known not to beat the best found) in the time of one evaluated.
const SKIPS_PER_CELL: usize = 4;

/// The body shift of grid cell `c`, x-major.
fn cell_shift(c: usize) -> Vec2 {
    let ix = (c / SIDE) as i32 - STEPS;
    let iy = (c % SIDE) as i32 - STEPS;
    Vec2::new(ix as f64 * STEP_MM, iy as f64 * STEP_MM)
}

/// Static margin of the support without `leg` once the body has shifted by `d` (every foot
/// on the ground moved by it), or `None` when a foot, or the leg's target (shifted too),
/// would leave its working volume.
fn shifted_margin(gait: &Gait, pose: &[Vec3; MAX_LEGS], leg: usize, target: Vec3, d: Vec2) -> Option<f64> {
    let legs = gait.legs;
    let moved = |p: Vec3| Vec3::new(p.x + d.x, p.y + d.y, p.z);
    if !(0..legs).all(|i| gait.in_working_volume(i, moved(pose[i]))) || !gait.in_working_volume(leg, moved(target)) {
        return None;
    }
    let mut s = [Vec2::zeros(); MAX_LEGS];
    let mut n = 0;
    for (k, p) in pose.iter().enumerate().take(legs) {
        if k != leg {
            s[n] = moved(*p).xy();
            n += 1;
        }
    }
    Some(static_margin(&s[..n]))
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

/// Whether no shift of length `d_mm` can be preferred to `best` (it reaches the margin goal
/// with a shift no longer): such a cell need not be evaluated.
fn cannot_beat(d_mm: f64, best: Option<(Vec2, f64)>) -> bool {
    best.is_some_and(|(bd, bm)| bm >= LIFT_MARGIN_MM && d_mm >= bd.norm() - 1e-9)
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

/// A [`RepositionPlan`] being made, a bounded number of body shifts at a time
/// ([`RepositionPlanner::step`]), so that planning inside a control loop never takes a whole
/// tick: a whole plan tries up to [`GRID_CELLS`] shifts per candidate lift. Allocation-free
/// and deterministic, so the tick at which a plan is ready replays.
#[derive(Debug, Clone, Copy)]
pub struct RepositionPlanner {
    params: GaitParams,
    gait: Gait,
    tick_hz: f64,
    target: [Vec3; MAX_LEGS],
    plan: RepositionPlan,
    /// The feet after the moves planned so far.
    pose: [Vec3; MAX_LEGS],
    /// Body shift so far: every foot on the ground sits this far from where it would be
    /// with the body unshifted.
    shift: Vec3,
    todo: [bool; MAX_LEGS],
    left: usize,
    /// The legs in the gait's lift-off order.
    order: [usize; MAX_LEGS],
    /// The search for the next lift: the candidate (index into `order`) and the grid cell
    /// it is at, the best shift of that candidate so far, and the best lift of the
    /// candidates searched (leg, shift, margin).
    cand: usize,
    cell: usize,
    leg_best: Option<(Vec2, f64)>,
    best: Option<(usize, Vec2, f64)>,
    /// Set once the plan is made (then `plan` is it) or refused.
    done: Option<Result<(), RepositionError>>,
    /// Body shifts evaluated so far.
    evaluated: u64,
}

impl RepositionPlanner {
    /// Starts planning the moves from `start_mm` (one position per leg; `on_ground` per leg)
    /// at `tick_hz`; what is quick to check is checked here. A leg in the air is put down
    /// first, at its place in the initial pose. Then each leg off its initial position by
    /// more than [`START_TOLERANCE_MM`] moves, in the order [`RepositionPlanner::step`]
    /// gives: the body first shifts over the support triangle of the other legs (to a static
    /// margin of [`LIFT_MARGIN_MM`]), the leg is lifted by the clearance, carried and put
    /// down. At the end the body shifts back, all feet on the ground. Feet move at the gait's
    /// speed limits, the body at its walking speed.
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
        let plan = RepositionPlan {
            start: pose,
            segments: [Segment { from: pose, to: pose, ticks: 0, lifted: None }; MAX_SEGMENTS],
            n: 0,
            ticks: 0,
        };
        let mut todo = [false; MAX_LEGS];
        for i in 0..legs {
            todo[i] = (pose[i] - target[i]).norm() > START_TOLERANCE_MM;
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
        let mut p = Self {
            params,
            gait,
            tick_hz,
            target,
            plan,
            pose,
            shift: Vec3::zeros(),
            todo,
            left: 0,
            order,
            cand: 0,
            cell: 0,
            leg_best: None,
            best: None,
            done: None,
            evaluated: 0,
        };
        // A foot in the air first: the others are what carries the robot now.
        for leg in 0..legs {
            if !on_ground.get(leg).copied().unwrap_or(true) {
                p.step_leg(leg)?;
                p.todo[leg] = false;
            }
        }
        p.left = p.todo.iter().filter(|t| **t).count();
        if p.left > 0 {
            let mut s = [Vec2::zeros(); MAX_LEGS];
            for (k, q) in p.pose.iter().enumerate().take(legs) {
                s[k] = q.xy();
            }
            let m = static_margin(&s[..legs]);
            if m <= 0.0 {
                return Err(RepositionError::Unstable { margin_mm: m });
            }
        }
        Ok(p)
    }

    /// Every foot to `to`, at `v_mm_s` for the foot that moves farthest.
    fn push(&mut self, to: [Vec3; MAX_LEGS], lifted: Option<usize>, v_mm_s: f64) {
        let legs = self.params.legs;
        let d = (0..legs).map(|i| (to[i] - self.pose[i]).norm()).fold(0.0, f64::max);
        let ticks = (d.abs() / v_mm_s * self.tick_hz - 1e-9).ceil().max(0.0) as u64;
        if ticks > 0 {
            let plan = &mut self.plan;
            plan.segments[plan.n] = Segment { from: self.pose, to, ticks, lifted };
            plan.n += 1;
            plan.ticks += ticks;
        }
        self.pose = to;
    }

    /// Lifts `leg` by the clearance, carries it over its place in the initial pose (with the
    /// body's present shift) and puts it down there.
    fn step_leg(&mut self, leg: usize) -> Result<(), RepositionError> {
        let params = self.params;
        let (from, to) = (self.pose[leg], self.target[leg] + self.shift);
        if !self.gait.in_working_volume(leg, to) {
            return Err(RepositionError::OutOfReach { leg: leg + 1 });
        }
        let top_z = params.min_foot_z_mm + params.working_height_mm;
        let v_z = params.vz_mm_s.min(params.vz_max_mm_s);
        let lift_z = (from.z.max(to.z) + params.clearance_mm).min(top_z).max(from.z.max(to.z));
        let mut p = self.pose;
        p[leg].z = lift_z;
        self.push(p, Some(leg), v_z);
        p[leg] = Vec3::new(to.x, to.y, lift_z);
        self.push(p, Some(leg), params.vxy_max_mm_s);
        p[leg] = to;
        self.push(p, Some(leg), v_z);
        Ok(())
    }

    /// The lift the search chose: the body shifts (all feet on the ground), the leg steps.
    fn apply_best(&mut self) -> Result<(), RepositionError> {
        let legs = self.params.legs;
        let Some((leg, d, m)) = self.best else {
            let first = self.order.iter().take(legs).find(|&&l| self.todo[l]).map_or(0, |l| l + 1);
            return Err(RepositionError::OutOfReach { leg: first });
        };
        if m <= 0.0 {
            return Err(RepositionError::Unstable { margin_mm: m });
        }
        if d.norm() > 0.0 {
            let mut p = self.pose;
            for q in p.iter_mut().take(legs) {
                q.x += d.x;
                q.y += d.y;
            }
            self.shift += Vec3::new(d.x, d.y, 0.0);
            self.push(p, None, self.params.speed_mm_s);
        }
        self.step_leg(leg)?;
        self.todo[leg] = false;
        self.left -= 1;
        (self.cand, self.cell, self.leg_best, self.best) = (0, 0, None, None);
        Ok(())
    }

    /// The whole plan, in one go.
    pub fn plan(mut self) -> Result<RepositionPlan, RepositionError> {
        loop {
            if let Some(r) = self.step(usize::MAX) {
                return r;
            }
        }
    }

    /// Body shifts evaluated so far (each skipped one counts as a quarter in
    /// [`RepositionPlanner::step`]'s budget, not here).
    pub fn evaluated(&self) -> u64 {
        self.evaluated
    }

    /// Plans on for at most `cells` body shifts evaluated. `None`: not done yet; then the plan, or why
    /// there is none (and the same answer on every later call).
    ///
    /// The next leg to lift is the one whose lift needs the shortest body shift to reach
    /// [`LIFT_MARGIN_MM`] (ties: the gait's lift-off order); failing that, the one that gets
    /// the widest margin. A leg's shift is the shortest on a 5 mm grid within 150 mm that
    /// reaches the margin while every foot, and the leg's target (shifted too), stays in its
    /// working volume; failing that, the one with the widest margin.
    pub fn step(&mut self, cells: usize) -> Option<Result<RepositionPlan, RepositionError>> {
        let legs = self.params.legs;
        let mut budget = cells.saturating_mul(SKIPS_PER_CELL);
        loop {
            if let Some(r) = self.done {
                return Some(r.map(|()| self.plan));
            }
            if self.left == 0 {
                // Shift back: every foot on the ground, where the gait starts.
                if self.shift.norm() > 0.0 {
                    self.push(self.target, None, self.params.speed_mm_s);
                }
                self.done = Some(Ok(()));
                continue;
            }
            if self.cand == legs {
                if let Err(e) = self.apply_best() {
                    self.done = Some(Err(e));
                }
                continue;
            }
            let leg = self.order[self.cand];
            if !self.todo[leg] {
                self.cand += 1;
                continue;
            }
            if self.cell == GRID_CELLS {
                if let Some((d, m)) = self.leg_best {
                    if self.best.is_none_or(|(_, bd, bm)| preferred((d, m), (bd, bm))) {
                        self.best = Some((leg, d, m));
                    }
                }
                (self.cand, self.cell, self.leg_best) = (self.cand + 1, 0, None);
                continue;
            }
            let d = cell_shift(self.cell);
            // A shift no shorter than one already reaching the goal (this leg's, or another
            // leg's) is never chosen: skipped, at a quarter of an evaluation's cost.
            let n = d.norm();
            let skip = cannot_beat(n, self.leg_best) || cannot_beat(n, self.best.map(|(_, bd, bm)| (bd, bm)));
            let cost = if skip { 1 } else { SKIPS_PER_CELL };
            if budget < cost {
                return None;
            }
            budget -= cost;
            self.cell += 1;
            if skip {
                continue;
            }
            self.evaluated += 1;
            let target = self.target[leg] + self.shift;
            if let Some(m) = shifted_margin(&self.gait, &self.pose, leg, target, d) {
                if self.leg_best.is_none_or(|b| preferred((d, m), b)) {
                    self.leg_best = Some((d, m));
                }
            }
        }
    }
}

impl RepositionPlan {
    /// The pose it starts from.
    pub fn start(&self) -> [Vec3; MAX_LEGS] {
        self.start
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::{Engine, GaitMode, LegState};
    use crate::walk::Walk;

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
    fn a_plan_made_a_slice_at_a_time_is_the_plan_made_in_one_go() {
        // Poses of the walking gait with every foot displaced, planned for the gait at 0 and
        // at 5 deg: the sliced search stops and resumes mid-grid, mid-candidate and between
        // lifts, and must choose the same moves.
        let base = GaitParams::section7();
        let tick_hz = 100.0;
        let mut e = Engine::new(base, tick_hz, 1);
        let (mut compared, mut sliced_steps) = (0, 0);
        for k in 1..=(base.period_s * tick_hz) as u64 {
            let out = *e.step(&[]);
            if k % 20 != 0 {
                continue;
            }
            let on_ground: Vec<bool> = (0..base.legs).map(|i| out.leg_state[i] == LegState::Support).collect();
            let mut pose = out.setpoints_mm;
            for (i, q) in pose.iter_mut().enumerate().take(base.legs) {
                q.x += ((k as f64 * 1.7 + i as f64 * 3.1).sin()) * 40.0;
                q.y += ((k as f64 * 0.9 + i as f64).cos()) * 40.0;
            }
            for p in [base, GaitParams { crab_angle_rad: 5f64.to_radians(), ..base }] {
                let whole = RepositionPlanner::new(p, tick_hz, &pose[..p.legs], &on_ground).and_then(|p| p.plan());
                let mut planner = RepositionPlanner::new(p, tick_hz, &pose[..p.legs], &on_ground).unwrap();
                let budget = 37;
                let sliced = loop {
                    let before = planner.evaluated();
                    let r = planner.step(budget);
                    assert!(planner.evaluated() - before <= budget as u64, "a step evaluates at most its budget");
                    sliced_steps += 1;
                    if let Some(r) = r {
                        break r;
                    }
                };
                let (whole, sliced) = (whole.unwrap(), sliced.unwrap());
                assert_eq!(whole.ticks(), sliced.ticks(), "tick {k}");
                assert!(whole.order().eq(sliced.order()), "tick {k}");
                for t in 0..=whole.ticks() {
                    assert_eq!(whole.at(t).0, sliced.at(t).0, "tick {k}, plan tick {t}");
                    assert_eq!(whole.at(t).1, sliced.at(t).1);
                }
                // Done: the same plan again, nothing more evaluated.
                let n = planner.evaluated();
                assert!(planner.step(budget).is_some_and(|r| r.unwrap().ticks() == whole.ticks()));
                assert_eq!(planner.evaluated(), n);
                compared += 1;
            }
        }
        assert!(compared >= 8);
        assert!(sliced_steps > 100 * compared, "the searches took many slices: {sliced_steps}");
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
}
