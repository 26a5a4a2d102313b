//! What the paper measured on RIMHO (Section 8), measured on the simulated robot: the body's
//! velocity from sampled positions filtered by a 41-point median, its mean, the body's height
//! above the ground under its supports, and the a-posteriori terrain map (Section 3) against
//! the true ground. Only for world-frame ground (stairs, ramps, ...): the Section 7 reports
//! stay as they are.

use serde::Serialize;
use wavecrab_gait::{ContactReport, GaitMode, LegState, Plane, TickOutput, Vec3, MAX_LEGS};

use crate::plant::Plant;

/// Body positions are sampled this often, s (a localization system's rate).
pub const SAMPLE_PERIOD_S: f64 = 0.1;
/// Points of the median filter (the paper's 41).
pub const MEDIAN_POINTS: usize = 41;

/// The body's height at the end of one cycle.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct CycleHeight {
    /// Cycle, from 1.
    pub index: u32,
    /// Body height above the true ground under its supports (the plane through the
    /// support feet, at the body's x, y), mm; H0 is the target.
    pub body_above_ground_mm: f64,
}

/// The a-posteriori terrain map against the true ground.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TerrainMapError {
    /// Footholds in the map.
    pub footholds: u64,
    /// RMS of (mapped height - true ground height) over them, mm.
    pub rms_error_mm: f64,
    /// Largest absolute error, mm.
    pub max_error_mm: f64,
}

/// The measurements of a run on world-frame ground.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Measured {
    /// Sampling period of the body's position, s.
    pub sample_period_s: f64,
    /// Body speed along its direction of travel, `[t_s, mm/s]`: finite differences of the
    /// sampled positions, each the median of the 41 around it.
    pub velocity: Vec<[f64; 2]>,
    /// Mean of the filtered velocity over the walk, mm/s.
    pub mean_velocity_mm_s: f64,
    /// `[t_s, body z, base-plane estimate under the body]`, world frame, mm, at each sample.
    pub body_height: Vec<[f64; 3]>,
    /// Body height above the ground under its supports at each cycle's end: the first
    /// instant after the cycle's gait time with every foot loaded and the gait walking.
    pub cycle_heights: Vec<CycleHeight>,
    /// The terrain map the feet found, against the true ground.
    pub terrain_map: TerrainMapError,
}

/// A value at a time: `(t_s, mm)`.
type TimedMm = (f64, f64);

/// What a meter collects, tick by tick, whatever it measures from (the simulator's plant,
/// or `wavecrab run`'s topics); allocation happens only at samples (every
/// [`SAMPLE_PERIOD_S`]) and cycle ends, never per tick.
#[derive(Debug, Default)]
pub struct Series {
    next_sample_s: f64,
    positions: Vec<(f64, f64)>,
    body_height: Vec<[f64; 3]>,
    cycle_heights: Vec<CycleHeight>,
    cycle: u32,
    /// Cycles of the segments before this one (a crab-angle change starts the gait time
    /// again from 0), and the last gait time seen.
    cycles_before: u32,
    last_gait_time: f64,
    pending_cycle: Option<u32>,
    map_sq_mm2: f64,
    map_max_mm: f64,
    map_n: u64,
}

impl Series {
    /// A foothold of the terrain map, `err_mm` from the true ground.
    pub fn foothold(&mut self, err_mm: f64) {
        self.map_sq_mm2 += err_mm * err_mm;
        self.map_max_mm = self.map_max_mm.max(err_mm.abs());
        self.map_n += 1;
    }

    /// The body at `t_s`: `along_mm` travelled along its direction, at world height `z_mm`,
    /// the base plane `plane_z_mm` under it. Kept every [`SAMPLE_PERIOD_S`].
    pub fn body(&mut self, t_s: f64, along_mm: f64, z_mm: f64, plane_z_mm: f64) {
        if t_s + 1e-9 >= self.next_sample_s {
            self.next_sample_s += SAMPLE_PERIOD_S;
            self.positions.push((t_s, along_mm));
            self.body_height.push([t_s, z_mm, plane_z_mm]);
        }
    }

    /// The cycle that ends at this instant, if one does. A cycle ends when its gait time is
    /// up and its last foot has landed: at the first instant after that with every foot in
    /// support and the gait walking (`stance_walking`; not waiting over a hole, nor letting
    /// the body settle after one). Cycles are numbered on across a new segment of the walk
    /// (the gait time starting again from 0 after a crab-angle change).
    pub fn cycle_end(&mut self, gait_time: f64, stance_walking: bool) -> Option<u32> {
        // A drop of half a cycle or more: a correction of a speculated present is a few
        // ticks' worth; a segment that began with less than that has no cycle to count on.
        if gait_time < self.last_gait_time - 0.5 {
            self.cycles_before = self.cycle;
        }
        self.last_gait_time = gait_time;
        let cycle = self.cycles_before + gait_time.floor().max(0.0) as u32;
        if cycle > self.cycle {
            self.cycle = cycle;
            self.pending_cycle = Some(cycle);
        }
        let index = self.pending_cycle.filter(|_| stance_walking)?;
        self.pending_cycle = None;
        Some(index)
    }

    /// The body's height above the ground under its supports at the end of cycle `index`.
    pub fn cycle_height(&mut self, index: u32, body_above_ground_mm: f64) {
        self.cycle_heights.push(CycleHeight { index, body_above_ground_mm });
    }

    /// The measurements.
    pub fn finish(self) -> Measured {
        let (velocity, mean) = filtered_velocity(&self.positions);
        Measured {
            sample_period_s: SAMPLE_PERIOD_S,
            velocity,
            mean_velocity_mm_s: mean,
            body_height: self.body_height,
            cycle_heights: self.cycle_heights,
            terrain_map: TerrainMapError::of(self.map_n, self.map_sq_mm2, self.map_max_mm),
        }
    }
}

/// Measures the simulated robot tick by tick, from its plant (the truth).
#[derive(Debug, Default)]
pub struct Meter {
    series: Series,
    /// The engine's body height at the end of the last two ticks: `(t_s, mm)`, newest first.
    last_body: (Option<TimedMm>, Option<TimedMm>),
}

impl Meter {
    /// Records one tick: the engine's output after it and the plant's contacts in it.
    pub fn tick(&mut self, out: &TickOutput, plant: &Plant, contacts: &[ContactReport], dir: [f64; 2]) {
        // Landings only: a support foot that hovered a few micrometres (its body carried by
        // another foot) and came down again found no new foothold.
        for c in contacts.iter().filter(|c| out.leg_state[c.leg as usize - 1] != LegState::Support) {
            // The map: where the engine believes the foot stands (its body height and
            // travel), against the true ground at that point.
            let travel = out.travel_mm - out.speed_mm_s * (out.t_s - c.t_s).max(0.0);
            let x = c.pos_mm.x + dir[0] * travel;
            let y = c.pos_mm.y + dir[1] * travel;
            // The body's height at the contact: the contact changes the body's motion only
            // from then on, so it is the last tick's height carried on at the last tick's
            // rate (the engine's body height is piecewise linear).
            let mapped = c.pos_mm.z
                + match self.last_body {
                    (Some((t1, z1)), Some((t0, z0))) if t1 > t0 => z1 + (z1 - z0) / (t1 - t0) * (c.t_s - t1),
                    (Some((_, z1)), _) => z1,
                    _ => out.body_z_mm,
                };
            self.series.foothold(error_to_ground(plant, x, y, mapped));
        }
        self.last_body = (Some((out.t_s, out.body_z_mm)), self.last_body.0);
        let body = plant.body_mm();
        let plane: Plane = out.base_plane;
        self.series.body(out.t_s, body.x * dir[0] + body.y * dir[1], body.z, plane.z_at(body.xy()));
        // A four-leg stance as the engine has it (as `wavecrab run` reads it): a foot that
        // pushed on for the tick before its touch-down was confirmed carries the body alone,
        // the others micrometres above their ground.
        let stance = out.leg_state[..plant.feet().len()].iter().all(|s| *s == LegState::Support);
        if let Some(index) = self.series.cycle_end(out.gait_time, stance && out.mode == GaitMode::Walking) {
            if let Some(h) = above_supports(plant) {
                self.series.cycle_height(index, h);
            }
        }
    }

    /// The measurements of the run.
    pub fn finish(self) -> Measured {
        self.series.finish()
    }
}

impl TerrainMapError {
    /// From `footholds` errors, the sum of their squares and the largest absolute one.
    pub fn of(footholds: u64, sum_sq_mm2: f64, max_mm: f64) -> Self {
        Self { footholds, rms_error_mm: (sum_sq_mm2 / footholds.max(1) as f64).sqrt(), max_error_mm: max_mm }
    }
}

/// The body's velocity from positions along its travel sampled every [`SAMPLE_PERIOD_S`]
/// (`(t_s, mm)`): finite differences, each the median of the [`MEDIAN_POINTS`] around it,
/// as `[t_s, mm/s]`, and their mean over the walk (mm/s; 0 for a walk too short to filter).
pub fn filtered_velocity(positions: &[(f64, f64)]) -> (Vec<[f64; 2]>, f64) {
    let raw: Vec<(f64, f64)> =
        positions.windows(2).map(|w| (0.5 * (w[0].0 + w[1].0), (w[1].1 - w[0].1) / (w[1].0 - w[0].0))).collect();
    let half = MEDIAN_POINTS / 2;
    let mut window = Vec::with_capacity(MEDIAN_POINTS);
    let mut velocity = Vec::with_capacity(raw.len());
    for k in half..raw.len().saturating_sub(half) {
        window.clear();
        window.extend(raw[k - half..=k + half].iter().map(|p| p.1));
        window.sort_by(f64::total_cmp);
        velocity.push([raw[k].0, window[half]]);
    }
    let mean =
        if velocity.is_empty() { 0.0 } else { velocity.iter().map(|v| v[1]).sum::<f64>() / velocity.len() as f64 };
    (velocity, mean)
}

fn error_to_ground(plant: &Plant, x: f64, y: f64, z: f64) -> f64 {
    error_to_surface(|x, y| plant.world_ground_z_mm(x, y), x, y, z)
}

/// How far height `z` at world (x, y) is from the surface of the ground `ground_z_mm(x, y)`
/// (world z, mm): its height above (or below) the ground there, unless a riser or a wall
/// that spans height `z` stands nearer, horizontally: then the distance to that face (to the
/// next of 0.01, 0.02, 0.05, ... 2 mm). A foot that met a riser's face is mapped on it within
/// the odometry's error along the travel, which puts it a few micrometres on either side.
pub fn error_to_surface(ground_z_mm: impl Fn(f64, f64) -> f64, x: f64, y: f64, z: f64) -> f64 {
    const RADII_MM: [f64; 8] = [0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0];
    let g = ground_z_mm(x, y);
    let vertical = z - g;
    for r in RADII_MM.into_iter().take_while(|r| *r < vertical.abs()) {
        for (dx, dy) in [(r, 0.0), (-r, 0.0), (0.0, r), (0.0, -r)] {
            // The ground jumps across height z within r: a face that high is that near.
            if (z - ground_z_mm(x + dx, y + dy)) * vertical <= 0.0 {
                return r.copysign(vertical);
            }
        }
    }
    vertical
}

/// Body height above the plane through the support feet (where they truly are, on their
/// ground or micrometres above it), at the body's x, y.
fn above_supports(plant: &Plant) -> Option<f64> {
    let mut pts = [Vec3::zeros(); MAX_LEGS];
    let body = plant.body_mm();
    let k = plant.feet().len();
    for (p, f) in pts.iter_mut().zip(plant.feet()) {
        *p = body + f;
    }
    (k >= 3).then(|| Plane::fit(&pts[..k])).flatten().map(|p| body.z - p.z_at(body.xy()))
}

#[cfg(test)]
mod tests {
    use super::{error_to_surface, Series};

    /// The cycle ends `cycle_end` reports over a walk sampled every 0.05 of a cycle, with a
    /// four-leg stance in the last tenth of each.
    fn ends(s: &mut Series, from: f64, cycles: u32) -> Vec<u32> {
        let mut out = Vec::new();
        for k in 0..=(cycles * 20) {
            let g = from + k as f64 * 0.05;
            if let Some(i) = s.cycle_end(g, g.fract() < 0.1 + 1e-9) {
                out.push(i);
            }
        }
        out
    }

    #[test]
    fn cycles_are_numbered_on_after_the_gait_time_starts_again() {
        let mut s = Series::default();
        assert_eq!(ends(&mut s, 0.0, 3), [1, 2, 3]);
        // A crab-angle change: halted at gait time 3, then a new segment from 0.
        assert_eq!(s.cycle_end(3.0, false), None);
        assert_eq!(ends(&mut s, 0.0, 2), [4, 5]);
        // A pause within a segment (the same gait time), or a gait time corrected a little
        // backwards, changes nothing.
        assert_eq!(ends(&mut s, 2.0, 1), [6]);
        assert_eq!(ends(&mut s, 2.9, 1), []);
        assert_eq!(ends(&mut s, 3.85, 1), [7]);
    }

    #[test]
    fn a_point_beside_a_riser_is_as_far_from_the_ground_as_from_its_face() {
        // A 10 mm riser at x = 100.
        let ground = |x: f64, _y: f64| if x < 100.0 { 0.0 } else { 10.0 };
        assert_eq!(error_to_surface(ground, 99.995, 0.0, 5.0), 0.01);
        assert_eq!(error_to_surface(ground, 100.004, 0.0, 5.0), -0.01);
        assert_eq!(error_to_surface(ground, 99.9, 0.0, 5.0), 0.1);
        assert_eq!(error_to_surface(ground, 90.0, 0.0, 5.0), 5.0);
        // Nearer to the tread than to the face: the height above the tread.
        assert_eq!(error_to_surface(ground, 99.5, 0.0, 0.3), 0.3);
        assert!((error_to_surface(ground, 101.0, 0.0, 9.8) + 0.2).abs() < 1e-12);
        // Flat ground: the height difference.
        assert!((error_to_surface(|_, _| 3.0, 0.0, 0.0, 3.25) - 0.25).abs() < 1e-12);
    }
}
