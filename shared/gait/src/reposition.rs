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
