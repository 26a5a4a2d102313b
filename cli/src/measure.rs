//! What the paper measured on RIMHO (Section 8), measured on a running stack from its topics,
//! as `wavecrab sim` measures it on the simulated robot (`wavecrab_sim::measure`):
//! - the body's motion by leg odometry: a foot in support stands still in the world, so
//!   between two feedback samples the body moved by minus the mean motion of the feet that
//!   were in support at both (measured positions, body frame);
//! - its velocity along the travel from positions sampled every 0.1 s, filtered by a
//!   41-point median, and the mean;
//! - the body's height and the base-plane estimate under it (the setpoints' plane);
//! - the body's height above the plane through the measured support feet at each cycle's end;
//! - the a-posteriori terrain map (Section 3: the footholds where the engine believes its
//!   feet landed) against the scenario's ground.
//!
//! It reads only what a real robot's stack publishes, so it works on hardware too; the
//! terrain map's error needs the true ground, which only a scenario has.

use std::collections::VecDeque;

use wavecrab_gait::{geometry, GaitParams, Plane, Vec2, Vec3, MAX_LEGS};
use wavecrab_messages::{Feedback, Setpoints};
use wavecrab_sim::measure::{error_to_surface, Measured, Series};
use wavecrab_sim::Terrain;

/// Setpoints kept to pair feedback with the legs' states of its measurement tick.
const STATES_KEPT: usize = 4096;

/// Leg state code of a foot in support (the setpoints' `leg_state`).
const SUPPORT: u8 = 0;
/// Leg state code of a foot in transfer.
const TRANSFER: u8 = 1;
/// Gait mode code of walking (the setpoints' `mode`).
const WALKING: u8 = 0;
/// Lost samples are bridged over at most this fraction of a transfer's duration ((1 - β) T):
/// no foot lifts off and lands again within it, so a foot in support at both ends of the
/// gap stood still in between.
const BRIDGED_TRANSFER_FRACTION: f64 = 0.25;

/// What the meter keeps of one setpoints sample.
#[derive(Debug, Clone, Copy)]
struct State {
    tick: u64,
    t_s: f64,
    legs: [u8; MAX_LEGS],
    mode: u8,
    gait_time: f64,
    plane: Plane,
    /// The longest gap bridged from here, s.
    bridge_s: f64,
}

/// The measurements of a live run, fed from the setpoints and feedback topics.
#[derive(Debug)]
pub struct LiveMeter {
    legs: usize,
    dir: Vec2,
    /// Height of the scenario's ground at the start, world z (mm below the body's start).
    ground_z0_mm: f64,
    terrain: Terrain,
    /// Recent setpoints, oldest first.
    states: VecDeque<State>,
    duty_factor: f64,
    last_state: [u8; MAX_LEGS],
    waiting: VecDeque<Feedback>,
    prev: Option<(u64, f64, [Vec3; MAX_LEGS], [u8; MAX_LEGS])>,
    body_mm: Vec3,
    /// The body's path along its direction of travel (each stretch along the crab angle
    /// then in force), mm.
    along_mm: f64,
    gaps: u64,
    /// Setpoints and feedback samples that never came (by their ticks and sequence).
    lost: u64,
    /// The feedback's sender and sequence number last seen.
    last_feedback: Option<(u64, u64)>,
    series: Series,
}

impl LiveMeter {
    /// A meter for a robot walking with `params` on `terrain` (a scenario's, with
    /// world-frame ground).
    pub fn new(params: &GaitParams, terrain: Terrain) -> Self {
        Self {
            legs: params.legs,
            dir: geometry::direction(params.crab_angle_rad),
            ground_z0_mm: -params.base_height_mm,
            terrain,
            states: VecDeque::with_capacity(STATES_KEPT),
            duty_factor: params.duty_factor,
            last_state: [SUPPORT; MAX_LEGS],
            waiting: VecDeque::new(),
            prev: None,
            body_mm: Vec3::zeros(),
            along_mm: 0.0,
            gaps: 0,
            lost: 0,
            last_feedback: None,
            series: Series::default(),
        }
    }

    /// Feedback samples the odometry could not use: longer after the previous one than a
    /// bridged gap ([`BRIDGED_TRANSFER_FRACTION`] of a transfer), or with no foot known to
    /// have stood still since (samples lost on the way); their steps are missing from the
    /// measured travel.
    pub fn gaps(&self) -> u64 {
        self.gaps
    }

    /// Setpoints and feedback samples that did not reach the meter (the logger's relay to
    /// observers thins a backlog in real time); short losses are bridged
    /// ([`LiveMeter::gaps`]).
    pub fn lost(&self) -> u64 {
        self.lost
    }

    /// One setpoints sample, in tick order.
    pub fn setpoints(&mut self, sp: &Setpoints) {
        if let Some(prev) = self.states.back().filter(|s| sp.tick > s.tick + 1) {
            self.lost += sp.tick - prev.tick - 1;
        }
        let legs = self.legs.min(sp.legs as usize);
        // A touch-down: the foot's world position as the engine has it (the terrain map).
        for i in 0..legs {
            if sp.leg_state[i] == SUPPORT && self.last_state[i] != SUPPORT {
                let f = sp.foot_mm[i];
                let (x, y) = (f.x + sp.body_xy_mm[0], f.y + sp.body_xy_mm[1]);
                let ground = |x: f64, y: f64| self.ground_z0_mm + self.terrain.ground.height_mm(x, y);
                self.series.foothold(error_to_surface(ground, x, y, f.z + sp.body_z_mm));
            }
        }
        self.last_state = sp.leg_state;
        self.dir = geometry::direction(sp.crab_angle_rad);
        if self.states.len() == STATES_KEPT {
            self.states.pop_front();
        }
        let plane = Plane { z0_mm: sp.base_plane_z0_mm, grad: sp.base_plane_grad };
        self.states.push_back(State {
            tick: sp.tick,
            t_s: sp.t_s,
            legs: sp.leg_state,
            mode: sp.mode,
            gait_time: sp.gait_time,
            plane,
            bridge_s: BRIDGED_TRANSFER_FRACTION * (1.0 - self.duty_factor) * sp.period_s,
        });
        while let Some(fb) = self.waiting.front().copied() {
            if self.measurement_tick(&fb) > sp.tick {
                break;
            }
            self.waiting.pop_front();
            self.apply(&fb);
        }
    }

    /// One feedback sample (it waits for the setpoints of its measurement tick).
    pub fn feedback(&mut self, fb: &Feedback) {
        match self.last_feedback {
            Some((source, seq)) if source == fb.source_id => {
                self.lost += fb.seq.saturating_sub(seq + 1);
                // A sample sent again is no step back.
                if fb.seq > seq {
                    self.last_feedback = Some((source, fb.seq));
                }
            }
            _ => self.last_feedback = Some((fb.source_id, fb.seq)),
        }
        if fb.holding != 0 {
            return;
        }
        let newest = self.states.back().map_or(0, |s| s.tick);
        if self.measurement_tick(fb) > newest {
            // Bounded: feedback whose setpoints never come is given up, oldest first.
            if self.waiting.len() == STATES_KEPT {
                self.waiting.pop_front();
                self.gaps += 1;
            }
            self.waiting.push_back(*fb);
        } else {
            self.apply(fb);
        }
    }

    fn measurement_tick(&self, fb: &Feedback) -> u64 {
        if fb.sample_tick == 0 {
            fb.tick
        } else {
            fb.sample_tick
        }
    }

    /// The setpoints' view of tick `k`: its own sample or, where that was lost on the way,
    /// the one before it with a leg counted in support only where the sample after agrees.
    fn state_at(&self, k: u64) -> Option<State> {
        let after = self.states.iter().rev().take_while(|s| s.tick >= k).last()?;
        if after.tick == k {
            return Some(*after);
        }
        let before = self.states.iter().rev().find(|s| s.tick < k)?;
        if after.t_s - before.t_s > before.bridge_s {
            return None;
        }
        let mut state = *before;
        for (i, st) in state.legs.iter_mut().enumerate() {
            if after.legs[i] != *st {
                *st = TRANSFER;
            }
        }
        Some(state)
    }

    /// Whether leg `i` was in support in every setpoints sample from tick `from` to `to`.
    fn support_throughout(&self, i: usize, from: u64, to: u64) -> bool {
        self.states
            .iter()
            .rev()
            .skip_while(|s| s.tick > to)
            .take_while(|s| s.tick >= from)
            .all(|s| s.legs[i] == SUPPORT)
    }

    fn apply(&mut self, fb: &Feedback) {
        let k = self.measurement_tick(fb);
        let Some(State { legs: state, mode, gait_time, plane, bridge_s, .. }) = self.state_at(k) else {
            self.gaps += 1;
            return;
        };
        let t = fb.sample_t_s;
        let legs = self.legs.min(fb.legs as usize);
        let mut feet = [Vec3::zeros(); MAX_LEGS];
        for (i, f) in feet.iter_mut().enumerate().take(legs) {
            *f = Vec3::new(fb.foot_mm[i].x, fb.foot_mm[i].y, fb.foot_mm[i].z);
        }
        match self.prev {
            Some((pk, _, _, _)) if pk >= k => return, // a repeated measurement
            Some((pk, pt, pfeet, pstate)) if t - pt <= bridge_s => {
                // Samples lost in between are bridged by the feet that stood throughout.
                let mut moved = Vec3::zeros();
                let mut n = 0;
                for i in 0..legs {
                    if state[i] == SUPPORT && pstate[i] == SUPPORT && (k - pk == 1 || self.support_throughout(i, pk, k))
                    {
                        moved += feet[i] - pfeet[i];
                        n += 1;
                    }
                }
                if n > 0 {
                    let step = moved / n as f64;
                    self.body_mm -= step;
                    self.along_mm -= step.x * self.dir.x + step.y * self.dir.y;
                } else {
                    self.gaps += 1;
                }
            }
            Some(_) => self.gaps += 1,
            None => {}
        }
        self.prev = Some((k, t, feet, state));
        let b = self.body_mm;
        self.series.body(t, self.along_mm, b.z, plane.z_at(b.xy()));
        let stance_walking = mode == WALKING && (0..legs).all(|i| state[i] == SUPPORT);
        if let Some(index) = self.series.cycle_end(gait_time, stance_walking) {
            if let Some(p) = Plane::fit(&feet[..legs]) {
                self.series.cycle_height(index, -p.z_at(Vec2::zeros()));
            }
        }
    }

    /// The measurements of the run.
    pub fn finish(self) -> Measured {
        self.series.finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wavecrab_messages::PointMm;

    /// Four feet in support while the body walks at `v_mm_s` along x, sampled at 500 Hz:
    /// the setpoints and feedback of ticks `1..=n` except those `lost` says.
    fn walk(v_mm_s: f64, n: u64, lost: impl Fn(u64) -> bool) -> LiveMeter {
        let params = GaitParams::section7();
        let mut m = LiveMeter::new(&params, Terrain::flat(100.0));
        let start = wavecrab_gait::engine::initial_pose(params);
        for k in 1..=n {
            let t = k as f64 / 500.0;
            let mut sp =
                Setpoints { tick: k, t_s: t, legs: 4, period_s: 20.0, travel_mm: v_mm_s * t, ..Setpoints::default() };
            let mut fb = Feedback {
                tick: k,
                sample_tick: k,
                t_s: t,
                sample_t_s: t,
                legs: 4,
                source_id: 7,
                seq: k,
                ..Feedback::default()
            };
            for i in 0..4 {
                let p = PointMm { x: start[i].x - v_mm_s * t, y: start[i].y, z: start[i].z };
                sp.foot_mm[i] = p;
                fb.foot_mm[i] = p;
            }
            if !lost(k) {
                m.setpoints(&sp);
                m.feedback(&fb);
            }
        }
        m
    }

    #[test]
    fn leg_odometry_measures_the_body_speed_and_bridges_short_losses() {
        let m = walk(6.0, 10_000, |k| (3000..3400).contains(&k));
        assert_eq!(m.gaps(), 0, "0.8 s lost, within a quarter of a 5 s transfer");
        assert_eq!(m.lost(), 2 * 400, "bridged, but the lost setpoints and feedback are counted");
        assert_eq!(walk(6.0, 10_000, |_| false).lost(), 0);
        let me = m.finish();
        assert!((me.mean_velocity_mm_s - 6.0).abs() < 1e-9, "{}", me.mean_velocity_mm_s);
        // A loss longer than a quarter transfer is not bridged: counted, and the travel
        // in it is missing (the median filter keeps the mean).
        let m = walk(6.0, 10_000, |k| (3000..6000).contains(&k));
        assert_eq!(m.gaps(), 1);
        let me = m.finish();
        let last = me.velocity.last().unwrap()[1];
        assert!((last - 6.0).abs() < 1e-9, "after the gap the speed is measured again: {last}");
    }

    #[test]
    fn feedback_waits_for_the_setpoints_of_its_measurement_tick() {
        let params = GaitParams::section7();
        let mut m = LiveMeter::new(&params, Terrain::flat(100.0));
        let fb = Feedback { tick: 1, sample_tick: 1, legs: 4, ..Feedback::default() };
        m.feedback(&fb);
        assert_eq!(m.waiting.len(), 1);
        m.setpoints(&Setpoints { tick: 1, legs: 4, period_s: 20.0, ..Setpoints::default() });
        assert!(m.waiting.is_empty());
        assert_eq!(m.gaps(), 0);
    }
}
