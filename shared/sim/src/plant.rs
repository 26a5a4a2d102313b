//! A simulated robot for the offline simulator: each foot follows its setpoint under per-axis
//! speed limits, stops on the terrain, and reports the exact (interpolated) time and place of
//! every touch-down.

use wavecrab_gait::{ContactReport, Gait, Vec2, Vec3, MAX_LEGS};

use wavecrab_scenario::{PlantLimits, Terrain};

/// Contacts found in one plant step.
#[derive(Debug, Clone, Copy)]
pub struct Contacts {
    items: [ContactReport; MAX_LEGS],
    len: usize,
}

impl Default for Contacts {
    /// No contacts.
    fn default() -> Self {
        Self { items: [ContactReport { leg: 0, t_s: 0.0, pos_mm: Vec3::zeros() }; MAX_LEGS], len: 0 }
    }
}

impl Contacts {
    /// The contacts, in leg order.
    pub fn as_slice(&self) -> &[ContactReport] {
        &self.items[..self.len]
    }

    /// Sets these to `exact`'s touch-downs as a contact monitor reads them from the feedback
    /// after the step: at the contact's time (a timestamped edge), but where the foot is at
    /// the step's end (the body moved on after the contact). Copies only the touch-downs
    /// there are (this runs every tick).
    pub fn set_sampled(&mut self, exact: &Contacts, plant: &Plant) {
        self.len = exact.len;
        for (c, e) in self.items[..exact.len].iter_mut().zip(&exact.items[..exact.len]) {
            *c = ContactReport { pos_mm: plant.feet()[e.leg as usize - 1], ..*e };
        }
    }
}

/// The simulated legs.
#[derive(Debug, Clone)]
pub struct Plant {
    legs: usize,
    /// Height of the base plane in the body frame, mm.
    base_z_mm: f64,
    /// Centre of each leg's foothold cells (under FLP-R0), body frame, mm.
    cell_centre_mm: [Vec2; MAX_LEGS],
    /// Half the side of a foothold cell, mm.
    half_cell_mm: f64,
    terrain: Terrain,
    limits: PlantLimits,
    /// Where each foot is, body frame, mm.
    foot_mm: [Vec3; MAX_LEGS],
    /// Each foot's velocity over the last step, mm/s.
    vel_mm_s: [Vec3; MAX_LEGS],
    on_ground: [bool; MAX_LEGS],
    /// Height of the ground a loaded foot stands on, mm (body frame).
    stand_z_mm: [f64; MAX_LEGS],
    /// Each leg's foothold number k, from 0 (the terrain cell its landing is judged in).
    foothold: [usize; MAX_LEGS],
    /// A loaded foot leaves the ground once its target is this far above where it stands, mm.
    lift_mm: f64,
    /// The terrain is world-frame ground (stairs, ramps, ...), not foothold cells: the body's
    /// pose is then tracked in the world and the feet meet the ground where they are.
    world: bool,
    /// Where the body is, in the world frame (the body frame at the start), mm.
    body_mm: Vec3,
    /// Where each loaded foot stands, world frame, mm.
    anchor_mm: [Vec3; MAX_LEGS],
    /// For a foot in the air on world-frame ground: its height above the ground at the end
    /// of the last step, where its next step starts (a look-up of the ground saved per tick).
    air_gap_mm: [Option<f64>; MAX_LEGS],
}

const EPS_MM: f64 = 1e-9;

impl Plant {
    /// A plant whose feet start at `start` (the engine's initial setpoints); feet that start
    /// on the base plane stand on it.
    pub fn new(gait: &Gait, terrain: Terrain, limits: PlantLimits, start: &[Vec3]) -> Self {
        let base_z_mm = -gait.p.base_height_mm;
        let mut p = Self {
            legs: gait.legs,
            base_z_mm,
            cell_centre_mm: [Vec2::zeros(); MAX_LEGS],
            half_cell_mm: terrain.cell_mm / 2.0,
            terrain,
            limits,
            foot_mm: [Vec3::zeros(); MAX_LEGS],
            vel_mm_s: [Vec3::zeros(); MAX_LEGS],
            on_ground: [false; MAX_LEGS],
            stand_z_mm: [base_z_mm; MAX_LEGS],
            lift_mm: 1e-6,
            foothold: [0; MAX_LEGS],
            world: false,
            body_mm: Vec3::zeros(),
            anchor_mm: [Vec3::zeros(); MAX_LEGS],
            air_gap_mm: [None; MAX_LEGS],
        };
        p.world = p.terrain.ground.is_declared();
        for i in 0..gait.legs {
            p.cell_centre_mm[i] = gait.flp_r0_mm[i].xy();
            p.foot_mm[i] = start[i];
            p.anchor_mm[i] = start[i];
            let ground = if p.world { p.world_ground_z_mm(start[i].x, start[i].y) } else { base_z_mm };
            let on = (start[i].z - ground).abs() < 1e-6;
            p.on_ground[i] = on;
            p.foothold[i] = if on { 0 } else { 1 };
        }
        p
    }

    /// Foot positions, body frame, mm.
    pub fn feet(&self) -> &[Vec3] {
        &self.foot_mm[..self.legs]
    }

    /// Whether each foot is on the ground.
    pub fn on_ground(&self) -> &[bool] {
        &self.on_ground[..self.legs]
    }

    /// Where the body is in the world frame (the body frame at the start), mm: what a
    /// localization system on the robot would measure.
    pub fn body_mm(&self) -> Vec3 {
        self.body_mm
    }

    /// Whether the ground is world-frame (stairs, ramps, ...) rather than foothold cells.
    pub fn is_world(&self) -> bool {
        self.world
    }

    /// Height of the world-frame ground at world (x, y), mm (world z; the starting ground
    /// is the initial base plane, z = -H0).
    pub fn world_ground_z_mm(&self, x: f64, y: f64) -> f64 {
        self.base_z_mm + self.terrain.ground.height_mm(x, y)
    }

    /// Height of the ground under foot `i` where it is now, mm in the body frame (on foothold
    /// cells: its foothold's cell inside the cell, the base plane elsewhere).
    pub fn ground_z_mm(&self, i: usize) -> f64 {
        if self.world {
            let w = self.body_mm + self.foot_mm[i];
            return self.world_ground_z_mm(w.x, w.y) - self.body_mm.z;
        }
        let d = self.foot_mm[i].xy() - self.cell_centre_mm[i];
        if d.x.abs() <= self.half_cell_mm && d.y.abs() <= self.half_cell_mm {
            self.cell_z(i)
        } else {
            self.base_z_mm
        }
    }

    /// Ground of the cell under leg `i`'s current foothold target.
    fn cell_z(&self, i: usize) -> f64 {
        self.base_z_mm + self.terrain.height(i, self.foothold[i])
    }

    /// A loaded foot stays on the ground until its target rises this far above it, mm (the
    /// default, 1e-6 mm, is a rigid foot; a compliant foot absorbs an actuator's position
    /// quantization).
    pub fn set_lift_threshold_mm(&mut self, mm: f64) {
        self.lift_mm = mm;
    }

    /// See [`Plant::set_lift_threshold_mm`].
    pub fn lift_threshold_mm(&self) -> f64 {
        self.lift_mm
    }

    /// Moves every foot toward its setpoint over `(t0_s, t0_s + dt_s]` and returns the
    /// touch-downs in that interval.
    pub fn step(&mut self, t0_s: f64, dt_s: f64, setpoints: &[Vec3]) -> Contacts {
        if self.world {
            return self.step_world(t0_s, dt_s, setpoints);
        }
        let mut out = Contacts::default();
        for i in 0..self.legs {
            let sp = setpoints[i];
            let old = self.foot_mm[i];
            let new = self.limited_move(i, sp, dt_s);
            if self.on_ground[i] {
                // It lifts once its target is above the threshold (not the tick's step: the
                // step is bounded by the speed limit and may be shorter than the threshold).
                if sp.z > self.stand_z_mm[i] + self.lift_mm && new.z > self.stand_z_mm[i] {
                    self.on_ground[i] = false;
                    self.foothold[i] += 1;
                    self.foot_mm[i] = new;
                } else {
                    self.foot_mm[i] = Vec3::new(new.x, new.y, self.stand_z_mm[i]);
                }
                continue;
            }
            match self.first_contact(i, old, new) {
                Some((u, z)) => {
                    let at = old + (new - old) * u;
                    let pos = Vec3::new(at.x, at.y, z);
                    self.on_ground[i] = true;
                    self.stand_z_mm[i] = z;
                    self.foot_mm[i] = pos;
                    out.items[out.len] = ContactReport { leg: (i + 1) as u8, t_s: t0_s + u * dt_s, pos_mm: pos };
                    out.len += 1;
                }
                None => self.foot_mm[i] = new,
            }
        }
        out
    }

    /// Where foot `i` moves toward `sp` in `dt_s`, under the axis speed and acceleration
    /// limits (body frame); records its velocity.
    fn limited_move(&mut self, i: usize, sp: Vec3, dt_s: f64) -> Vec3 {
        let dxy = self.limits.vxy_max_mm_s * dt_s;
        let dz = self.limits.vz_max_mm_s * dt_s;
        let old = self.foot_mm[i];
        let d = sp - old;
        let mut step = Vec3::new(d.x.clamp(-dxy, dxy), d.y.clamp(-dxy, dxy), d.z.clamp(-dz, dz));
        if let (Some(a), true) = (self.limits.accel_max_mm_s2, dt_s > 0.0) {
            // The axis velocity may change by at most a dt per tick; near the target it
            // brakes so as to stop there: the largest speed v from which braking by a dt
            // per tick covers at most the distance d left (v²/2a + v dt/2 = d).
            for k in 0..3 {
                let v_prev = self.vel_mm_s[i][k];
                let dist = d[k].abs();
                let brake = a * (-dt_s / 2.0 + (dt_s * dt_s / 4.0 + 2.0 * dist / a).sqrt());
                let v_want = (step[k] / dt_s).clamp(-brake, brake);
                let v = v_want.clamp(v_prev - a * dt_s, v_prev + a * dt_s);
                // Never past the target.
                step[k] = if (v * dt_s).abs() > dist && v * d[k] > 0.0 { d[k] } else { v * dt_s };
            }
        }
        if dt_s > 0.0 {
            self.vel_mm_s[i] = step / dt_s;
        }
        old + step
    }

    /// [`Plant::step`] on world-frame ground. The loaded feet stay where they stand in the
    /// world and carry the body: it is as high as the foot that pushes it highest puts it (a
    /// foot whose target is above the ground there, by more than the lift threshold, leaves
    /// it), and horizontally where the loaded feet put it on average. A foot in the air meets
    /// the ground where its path first goes below it (a riser's face included).
    fn step_world(&mut self, t0_s: f64, dt_s: f64, setpoints: &[Vec3]) -> Contacts {
        let mut out = Contacts::default();
        let mut new = [Vec3::zeros(); MAX_LEGS];
        let old_body = self.body_mm;
        let old_feet = self.foot_mm;
        for i in 0..self.legs {
            new[i] = self.limited_move(i, setpoints[i], dt_s);
        }
        let mut body_z = f64::NEG_INFINITY;
        for i in 0..self.legs {
            if self.on_ground[i] {
                body_z = body_z.max(self.anchor_mm[i].z - new[i].z);
            }
        }
        let (mut sum_xy, mut n) = (Vec2::zeros(), 0.0);
        for i in 0..self.legs {
            if !self.on_ground[i] {
                continue;
            }
            // Height above its ground the foot would have at this body height, and that its
            // target asks for.
            let above = body_z + new[i].z - self.anchor_mm[i].z;
            let wants = body_z + setpoints[i].z - self.anchor_mm[i].z;
            if self.leaves_ground(above, wants) {
                self.on_ground[i] = false;
                self.foothold[i] += 1;
                self.air_gap_mm[i] = None;
            } else {
                sum_xy += self.anchor_mm[i].xy() - new[i].xy();
                n += 1.0;
            }
        }
        if n > 0.0 {
            let xy = sum_xy / n;
            self.body_mm = Vec3::new(xy.x, xy.y, body_z);
        }
        let body = self.body_mm;
        for i in 0..self.legs {
            if self.on_ground[i] {
                self.foot_mm[i] = self.anchor_mm[i] - body;
                continue;
            }
            let (a, b) = (old_body + old_feet[i], body + new[i]);
            let (contact, gap_b) = self.first_world_contact(a, b, self.air_gap_mm[i]);
            self.air_gap_mm[i] = gap_b;
            match contact {
                Some((u, w)) => {
                    let body_at = old_body + (body - old_body) * u;
                    let pos = w - body_at;
                    self.on_ground[i] = true;
                    self.anchor_mm[i] = w;
                    self.foot_mm[i] = w - body;
                    out.items[out.len] = ContactReport { leg: (i + 1) as u8, t_s: t0_s + u * dt_s, pos_mm: pos };
                    out.len += 1;
                }
                None => self.foot_mm[i] = new[i],
            }
        }
        out
    }

    /// Whether a loaded foot `above_mm` over its ground at the new body height, its target
    /// `wants_mm` over it, leaves the ground. The foot that sets the body's height is 0 over
    /// its ground only up to rounding (world and body-frame heights of opposite signs): it
    /// stays, or a robot standing on one foot would float off it.
    fn leaves_ground(&self, above_mm: f64, wants_mm: f64) -> bool {
        wants_mm > self.lift_mm && above_mm > EPS_MM
    }

    /// First fraction `u` of the world segment `a → b` at which the foot meets the ground,
    /// with the world point it meets it at: on a tread at the ground's height, on a riser's
    /// face (the ground jumps above the foot) at the foot's height. A foot that starts at or
    /// below the ground meets it at once only when it is going down (rising out of a hole or
    /// off a riser is not a contact).
    ///
    /// `gap_a_mm` is the foot's height above the ground at `a` when the last call found it
    /// (at its `b`). With no contact, the second value is the height above the ground at
    /// `b` when it was looked up (`None` with a contact: the foot is not in the air).
    fn first_world_contact(&self, a: Vec3, b: Vec3, gap_a_mm: Option<f64>) -> (Option<(f64, Vec3)>, Option<f64>) {
        // The segment's end is `b` itself, so that its gap is the next segment's start's.
        let at = |u: f64| if u == 1.0 { b } else { a + (b - a) * u };
        let gap = |u: f64| {
            let p = at(u);
            p.z - self.world_ground_z_mm(p.x, p.y)
        };
        if gap_a_mm.unwrap_or_else(|| gap(0.0)) <= EPS_MM {
            return ((b.z < a.z - 1e-12).then_some((0.0, a)), None);
        }
        let gap_b = gap(1.0);
        if gap_b > EPS_MM {
            return (None, Some(gap_b));
        }
        // Bisection: gap(lo) > 0, gap(hi) <= 0.
        let (mut lo, mut hi) = (0.0f64, 1.0f64);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if gap(mid) > EPS_MM {
                lo = mid;
            } else {
                hi = mid;
            }
            if hi - lo < 1e-15 {
                break;
            }
        }
        let p = at(hi);
        let ground = self.world_ground_z_mm(p.x, p.y);
        // On a tread the foot meets the ground's height; against a riser it stops where it is.
        let z = if ground - p.z < 1e-6 { ground } else { p.z };
        (Some((hi, Vec3::new(p.x, p.y, z))), None)
    }

    /// First fraction `u` of the segment `a → b` at which the foot meets the ground, with
    /// the height it meets it at. The ground is the cell's inside the cell of the leg's
    /// foothold and the base plane elsewhere; entering ground higher than the foot (the side
    /// of a protrusion, the wall of a hole) is a contact at the entry point.
    fn first_contact(&self, i: usize, a: Vec3, b: Vec3) -> Option<(f64, f64)> {
        let cell = self.cell_z(i);
        let pieces = match self.cell_interval(i, a.xy(), b.xy()) {
            Some((u_in, u_out)) => [(0.0, u_in, self.base_z_mm), (u_in, u_out, cell), (u_out, 1.0, self.base_z_mm)],
            None => [(0.0, 1.0, self.base_z_mm), (1.0, 0.0, 0.0), (1.0, 0.0, 0.0)],
        };
        let descending = b.z < a.z - 1e-12;
        for (u0, u1, ground) in pieces {
            if u1 <= u0 {
                // Empty, or the segment only touches the cell's edge.
                continue;
            }
            let z0 = a.z + (b.z - a.z) * u0;
            let z1 = a.z + (b.z - a.z) * u1;
            if z0 <= ground + EPS_MM {
                if u0 > 0.0 || descending {
                    return Some((u0, z0.min(ground)));
                }
                // Starting below this ground and not going down: rising out of a hole.
                continue;
            }
            if z1 <= ground + EPS_MM {
                let u = u0 + (u1 - u0) * ((z0 - ground) / (z0 - z1));
                return Some((u.clamp(u0, u1), ground));
            }
        }
        None
    }

    /// Fractions of segment `a → b` (xy) inside leg `i`'s cell, if it enters it.
    fn cell_interval(&self, i: usize, a: Vec2, b: Vec2) -> Option<(f64, f64)> {
        let c = self.cell_centre_mm[i];
        let h = self.half_cell_mm;
        let mut lo: f64 = 0.0;
        let mut hi: f64 = 1.0;
        for axis in 0..2 {
            let (p0, p1) = (a[axis] - c[axis], b[axis] - c[axis]);
            let d = p1 - p0;
            if d.abs() < 1e-15 {
                if p0.abs() > h {
                    return None;
                }
            } else {
                let mut t0 = (-h - p0) / d;
                let mut t1 = (h - p0) / d;
                if t0 > t1 {
                    core::mem::swap(&mut t0, &mut t1);
                }
                lo = lo.max(t0);
                hi = hi.min(t1);
            }
        }
        (lo <= hi).then_some((lo, hi))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wavecrab_gait::{Engine, GaitParams};

    fn plant(accel: Option<f64>) -> (Plant, [Vec3; MAX_LEGS]) {
        let e = Engine::new(GaitParams::section7(), 1000.0, 1);
        let g = *e.gait();
        let start = e.output().setpoints_mm;
        let limits = PlantLimits { vxy_max_mm_s: 100.0, vz_max_mm_s: 50.0, accel_max_mm_s2: accel };
        (Plant::new(&g, Terrain::flat(120.0), limits, &start[..4]), start)
    }

    #[test]
    fn speed_limit_and_acceleration_limit() {
        // Lift leg 1 by 20 mm in one setpoint step.
        let (mut p, start) = plant(Some(500.0));
        let mut sp = start;
        sp[0].z += 20.0;
        let dt = 0.001;
        let mut prev_v = 0.0;
        let mut z_prev = start[0].z;
        for k in 0..2000 {
            p.step(k as f64 * dt, dt, &sp[..4]);
            let z = p.feet()[0].z;
            let v = (z - z_prev) / dt;
            assert!(v <= 50.0 + 1e-9, "speed limit");
            assert!((v - prev_v).abs() <= 500.0 * dt + 1e-9, "acceleration limit at tick {k}: {prev_v} -> {v}");
            assert!(z <= sp[0].z + 1e-9, "no overshoot");
            prev_v = v;
            z_prev = z;
        }
        assert!((p.feet()[0].z - sp[0].z).abs() < 0.05, "reaches the target: {}", p.feet()[0].z);
        assert!(!p.on_ground()[0]);
        // Without an acceleration limit the same move is done at the speed limit.
        let (mut p, _) = plant(None);
        p.step(0.0, dt, &sp[..4]);
        assert!((p.feet()[0].z - (start[0].z + 50.0 * dt)).abs() < 1e-9);
    }

    #[test]
    fn a_descending_foot_reports_the_interpolated_touch_down() {
        let (mut p, start) = plant(None);
        let mut sp = start;
        sp[0].z += 0.03; // lift off
        p.step(0.0, 0.001, &sp[..4]);
        sp[0].z = start[0].z - 0.02; // and go below the ground within one tick
        let c = p.step(0.001, 0.001, &sp[..4]);
        let c = c.as_slice();
        assert_eq!(c.len(), 1);
        assert_eq!(c[0].leg, 1);
        // 0.03 mm of the 0.05 mm move lie above the ground: 60% into the tick.
        assert!((c[0].t_s - 0.0016).abs() < 1e-12, "{}", c[0].t_s);
        assert!((c[0].pos_mm.z - start[0].z).abs() < 1e-9);
        assert!(p.on_ground()[0]);
    }

    #[test]
    fn the_foot_that_carries_the_body_is_not_taken_for_lifted_by_rounding() {
        // On a staircase a foot's ground (world frame) and its target (body frame) can have
        // opposite signs; the body height is set by the foot pushing most, as in a step.
        let (p, _) = plant(None);
        let mut rng = 0x9e37_79b9_7f4a_7c15u64;
        let mut draw = || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            (rng >> 11) as f64 / (1u64 << 53) as f64
        };
        for _ in 0..10_000 {
            let anchor_z = 500.0 * draw();
            let new_z = -150.0 - 300.0 * draw();
            let body_z = anchor_z - new_z;
            let above = body_z + new_z - anchor_z;
            // Its target jumped up faster than the leg follows: it wants up, but carries the body.
            assert!(!p.leaves_ground(above, 0.25), "anchor {anchor_z}, foot {new_z}: above by {above}");
        }
        assert!(p.leaves_ground(1e-6, 0.25), "a foot really above its ground leaves it");
    }
}
