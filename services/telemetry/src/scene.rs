//! The 3D scene of one tick, as Foxglove draws it: `foxglove.SceneUpdate` entities in the
//! body frame (the frame the setpoints are in) and the world frame, and the
//! `foxglove.FrameTransforms` between them. Pure: the same tick gives the same scene, so the
//! live server and `wavecrab log export --foxglove` show the same robot.
//!
//! Frames: `world` is the body's start pose, level (x forward, y left, z up, metres);
//! `body` moves from it by the distance walked along the crab direction and by the body's
//! height change (altitude control, the setpoints' `body_z_mm`). The body is kept level,
//! so the transform has no rotation. The feet are drawn where the engine commands them,
//! relative to the body.

use foxglove::messages::{
    line_primitive, Color, CubePrimitive, FrameTransform, FrameTransforms, KeyValuePair, LinePrimitive, Point3, Pose,
    Quaternion, SceneEntity, SceneUpdate, SpherePrimitive, TextPrimitive, Timestamp, Vector3,
};
use wavecrab_gait::{geometry, GaitParams, Vec2, MAX_LEGS};
use wavecrab_messages::{Feedback, PointMm, Setpoints};

/// What the scene needs of the robot: where the legs are mounted and how it walks.
#[derive(Debug, Clone, Copy)]
pub struct Geometry {
    /// Number of legs.
    pub legs: usize,
    /// Each leg's hip (its working area's centre), body frame, mm.
    pub hips_mm: [Vec2; MAX_LEGS],
    /// Body size (length, width, height), mm.
    pub body_mm: [f64; 3],
}

impl Geometry {
    /// The geometry of the robot that walks with `params`.
    pub fn of(params: &GaitParams) -> Self {
        let n = params.half_legs();
        let pitch = Vec2::new(params.pitch_mm[0], params.pitch_mm[1]);
        let mut hips_mm = [Vec2::zeros(); MAX_LEGS];
        for (i, h) in hips_mm.iter_mut().enumerate().take(params.legs) {
            *h = geometry::leg_centre(i, n, pitch);
        }
        let length = params.pitch_mm[0] * (n.max(2) - 1) as f64;
        Self { legs: params.legs, hips_mm, body_mm: [length.max(100.0), (params.pitch_mm[1] * 0.6).max(60.0), 60.0] }
    }
}

/// The footholds found so far (touch-downs), world frame, mm: at most [`Footholds::CAP`],
/// the oldest forgotten first.
#[derive(Debug, Clone, Default)]
pub struct Footholds {
    points: std::collections::VecDeque<PointMm>,
    last_state: [u8; MAX_LEGS],
}

impl Footholds {
    /// Footholds kept.
    pub const CAP: usize = 512;

    /// Notes the feet that touched down in `sp` (a leg whose state turned to support).
    pub fn note(&mut self, g: &Geometry, sp: &Setpoints) {
        let offset = body_offset_mm(sp);
        for i in 0..g.legs.min(sp.legs as usize) {
            if sp.leg_state[i] == 0 && self.last_state[i] != 0 {
                let f = sp.foot_mm[i];
                if self.points.len() == Self::CAP {
                    self.points.pop_front();
                }
                self.points.push_back(PointMm { x: f.x + offset[0], y: f.y + offset[1], z: f.z + offset[2] });
            }
            self.last_state[i] = sp.leg_state[i];
        }
    }

    /// The footholds, oldest first.
    pub fn points(&self) -> impl Iterator<Item = &PointMm> {
        self.points.iter()
    }
}

/// Where the body is in the world frame, mm (the setpoints' world position of the body
/// origin: along each crab direction walked, and its height above its start).
pub fn body_offset_mm(sp: &Setpoints) -> [f64; 3] {
    [sp.body_xy_mm[0], sp.body_xy_mm[1], sp.body_z_mm]
}

const SUPPORT: Color = Color { r: 0.20, g: 0.70, b: 0.30, a: 1.0 };
const TRANSFER: Color = Color { r: 0.20, g: 0.45, b: 0.95, a: 1.0 };
const EXTRA_TRANSFER: Color = Color { r: 0.95, g: 0.55, b: 0.10, a: 1.0 };
const MEASURED: Color = Color { r: 0.85, g: 0.15, b: 0.15, a: 0.8 };
const BODY: Color = Color { r: 0.55, g: 0.55, b: 0.60, a: 0.6 };
const GROUND: Color = Color { r: 0.45, g: 0.35, b: 0.25, a: 0.9 };

/// The colour of a leg in state `code` (support, transfer, extra transfer).
pub fn leg_colour(code: u8) -> Color {
    match code {
        0 => SUPPORT,
        1 => TRANSFER,
        _ => EXTRA_TRANSFER,
    }
}

fn m(mm: f64) -> f64 {
    mm / 1000.0
}

fn point(p: PointMm) -> Point3 {
    Point3 { x: m(p.x), y: m(p.y), z: m(p.z) }
}

fn at(p: PointMm) -> Option<Pose> {
    Some(Pose {
        position: Some(Vector3 { x: m(p.x), y: m(p.y), z: m(p.z) }),
        orientation: Some(Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }),
    })
}

fn sphere(p: PointMm, d_mm: f64, color: Color) -> SpherePrimitive {
    SpherePrimitive { pose: at(p), size: Some(Vector3 { x: m(d_mm), y: m(d_mm), z: m(d_mm) }), color: Some(color) }
}

fn stamp(ns: u64) -> Option<Timestamp> {
    Some(Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32))
}

fn entity(id: &str, frame: &str, ns: u64, tick: u64) -> SceneEntity {
    SceneEntity {
        timestamp: stamp(ns),
        frame_id: frame.into(),
        id: id.into(),
        metadata: vec![KeyValuePair { key: "tick".into(), value: tick.to_string() }],
        ..SceneEntity::default()
    }
}

fn line(kind: line_primitive::Type, points: Vec<Point3>, color: Color, thickness_px: f64) -> LinePrimitive {
    LinePrimitive {
        r#type: kind as i32,
        pose: at(PointMm::default()),
        thickness: thickness_px,
        scale_invariant: true,
        points,
        color: Some(color),
        ..LinePrimitive::default()
    }
}

/// The scene of the tick of `sp` (with the newest feedback, if any), stamped `ns` (Unix
/// time). Entities: `body`, `legs` (hip to commanded foot, coloured by state),
/// `feet_commanded` (one sphere per leg, in leg order, at the setpoints), `feet_measured`
/// (the feedback's feet), `support_polygon` with the centre of gravity's projection, `lsm`
/// (text), and `terrain` (the footholds found so far, world frame). Each carries the tick
/// in its metadata (`tick`).
pub fn scene(g: &Geometry, sp: &Setpoints, fb: Option<&Feedback>, found: &Footholds, ns: u64) -> SceneUpdate {
    let legs = g.legs.min(sp.legs as usize);
    let tick = sp.tick;
    let mut body = entity("body", "body", ns, tick);
    body.cubes.push(CubePrimitive {
        pose: at(PointMm::default()),
        size: Some(Vector3 { x: m(g.body_mm[0]), y: m(g.body_mm[1]), z: m(g.body_mm[2]) }),
        color: Some(BODY),
    });
    let mut leg_lines = entity("legs", "body", ns, tick);
    let mut commanded = entity("feet_commanded", "body", ns, tick);
    for i in 0..legs {
        let hip = PointMm { x: g.hips_mm[i].x, y: g.hips_mm[i].y, z: 0.0 };
        let colour = leg_colour(sp.leg_state[i]);
        leg_lines.lines.push(line(
            line_primitive::Type::LineStrip,
            vec![point(hip), point(sp.foot_mm[i])],
            colour,
            4.0,
        ));
        commanded.spheres.push(sphere(sp.foot_mm[i], 20.0, colour));
    }
    let mut measured = entity("feet_measured", "body", ns, tick);
    if let Some(fb) = fb {
        for i in 0..legs.min(fb.legs as usize) {
            measured.spheres.push(sphere(fb.foot_mm[i], 12.0, MEASURED));
        }
    }
    // The support polygon: the supporting feet in leg order around the body (left side
    // front to back, then right side back to front), and the centre of gravity (the body's
    // origin) projected onto their mean height.
    let mut polygon = entity("support_polygon", "body", ns, tick);
    let n = legs / 2;
    let order: Vec<usize> = (0..n).map(|k| 2 * k).chain((0..n).rev().map(|k| 2 * k + 1)).collect();
    let support: Vec<PointMm> =
        order.iter().filter(|i| **i < legs && sp.leg_state[**i] == 0).map(|i| sp.foot_mm[*i]).collect();
    if support.len() >= 2 {
        polygon.lines.push(line(
            line_primitive::Type::LineLoop,
            support.iter().map(|p| point(*p)).collect(),
            SUPPORT,
            2.0,
        ));
    }
    let z_mm = if support.is_empty() { 0.0 } else { support.iter().map(|p| p.z).sum::<f64>() / support.len() as f64 };
    polygon.spheres.push(sphere(PointMm { x: 0.0, y: 0.0, z: z_mm }, 15.0, Color { r: 0.1, g: 0.1, b: 0.1, a: 1.0 }));
    let mut lsm = entity("lsm", "body", ns, tick);
    lsm.texts.push(TextPrimitive {
        pose: at(PointMm { x: 0.0, y: 0.0, z: g.body_mm[2] }),
        billboard: true,
        font_size: 14.0,
        scale_invariant: true,
        color: Some(Color { r: 1.0, g: 1.0, b: 1.0, a: 1.0 }),
        text: format!("LSM {:.1} mm  stroke {:.1} mm  {:.2} mm/s", sp.lsm_mm, sp.stroke_mm, sp.speed_mm_s),
    });
    let mut terrain = entity("terrain", "world", ns, tick);
    terrain.spheres.extend(found.points().map(|p| sphere(*p, 10.0, GROUND)));
    SceneUpdate { deletions: Vec::new(), entities: vec![body, leg_lines, commanded, measured, polygon, lsm, terrain] }
}

/// `world` to `body` at the tick of `sp`, stamped `ns`.
pub fn transforms(sp: &Setpoints, ns: u64) -> FrameTransforms {
    let o = body_offset_mm(sp);
    FrameTransforms {
        transforms: vec![FrameTransform {
            timestamp: stamp(ns),
            parent_frame_id: "world".into(),
            child_frame_id: "body".into(),
            translation: Some(Vector3 { x: m(o[0]), y: m(o[1]), z: m(o[2]) }),
            rotation: Some(Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }),
        }],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn walking() -> (Geometry, Setpoints) {
        let params = GaitParams::section7();
        let g = Geometry::of(&params);
        let pose = wavecrab_gait::engine::initial_pose(params);
        let mut sp = Setpoints {
            legs: 4,
            tick: 42,
            travel_mm: 100.0,
            body_xy_mm: [100.0, 0.0],
            lsm_mm: 12.5,
            ..Setpoints::default()
        };
        for i in 0..4 {
            sp.foot_mm[i] = pose[i].into();
        }
        sp.leg_state[1] = 1;
        (g, sp)
    }

    #[test]
    fn the_commanded_feet_are_the_setpoints_in_metres_in_leg_order() {
        let (g, sp) = walking();
        let s = scene(&g, &sp, None, &Footholds::default(), 0);
        let feet = s.entities.iter().find(|e| e.id == "feet_commanded").unwrap();
        assert_eq!(feet.spheres.len(), 4);
        for (i, f) in feet.spheres.iter().enumerate() {
            let p = f.pose.unwrap().position.unwrap();
            assert_eq!((p.x, p.y, p.z), (sp.foot_mm[i].x / 1e3, sp.foot_mm[i].y / 1e3, sp.foot_mm[i].z / 1e3));
        }
        assert_eq!(feet.metadata[0].value, "42");
        // Leg 2 is in transfer: its line and sphere say so; the polygon joins the three others.
        assert_eq!(feet.spheres[1].color, Some(TRANSFER));
        let polygon = s.entities.iter().find(|e| e.id == "support_polygon").unwrap();
        assert_eq!(polygon.lines[0].points.len(), 3);
    }

    #[test]
    fn a_touch_down_adds_a_foothold_in_the_world_frame() {
        let (g, mut sp) = walking();
        let mut found = Footholds::default();
        found.note(&g, &sp);
        let before = found.points().count();
        sp.leg_state[1] = 0;
        found.note(&g, &sp);
        let p = *found.points().last().unwrap();
        assert_eq!(found.points().count(), before + 1);
        assert!((p.x - (sp.foot_mm[1].x + 100.0)).abs() < 1e-9, "walked 100 mm along x: {p:?}");
        let t = transforms(&sp, 0);
        assert!((t.transforms[0].translation.unwrap().x - 0.1).abs() < 1e-12);
    }

    #[test]
    fn the_body_frame_and_the_footholds_follow_the_body_height() {
        // Up a stair: the body has climbed 10 mm, the feet stay in the body frame.
        let (g, mut sp) = walking();
        sp.body_z_mm = 10.0;
        let t = transforms(&sp, 0);
        let up = t.transforms[0].translation.unwrap();
        assert!((up.z - 0.010).abs() < 1e-12, "body frame at {up:?}");
        let mut found = Footholds::default();
        found.note(&g, &sp);
        sp.leg_state[1] = 0;
        found.note(&g, &sp);
        let p = *found.points().last().unwrap();
        assert!((p.z - (sp.foot_mm[1].z + 10.0)).abs() < 1e-9, "foothold in the world frame: {p:?}");
    }
}
