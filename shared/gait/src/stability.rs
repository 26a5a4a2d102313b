//! Longitudinal stability margin (LSM) of a support polygon.
//!
//! The LSM is the distance from the centre of gravity (the body origin) to the front and rear
//! edges of the support polygon measured along the direction of motion; the smaller of the two.
//! It is negative when the centre of gravity lies outside the polygon along that line.

use crate::geometry::Vec2;

/// LSM of the support feet `feet_mm` (body-frame xy) for direction of motion `dir` (unit).
///
/// The support polygon is the convex hull of the feet. Its intersection with the line through
/// the origin along `dir` is a segment whose ends lie on hull edges, and every hull edge joins
/// two feet, so the ends are the extreme crossings of all foot pairs: no hull is built and
/// nothing is allocated. When the line misses the polygon, the result is minus the distance
/// from the origin to the polygon.
pub fn lsm(feet_mm: &[Vec2], dir: Vec2) -> f64 {
    let (front, rear) = margins(feet_mm, dir);
    front.min(rear)
}

/// Front and rear stability margins along `dir`: the distances from the origin to where the
/// line along `dir` leaves the support polygon ahead and behind. When the line misses the
/// polygon both are minus the distance from the origin to it; when the origin lies ahead of
/// (behind) the polygon the front (rear) margin is negative.
pub fn margins(feet_mm: &[Vec2], dir: Vec2) -> (f64, f64) {
    let normal = Vec2::new(-dir.y, dir.x);
    let mut front = f64::NEG_INFINITY;
    let mut rear = f64::INFINITY;
    let n = feet_mm.len();
    for i in 0..n {
        let a = feet_mm[i];
        let (da, ta) = (a.dot(&normal), a.dot(&dir));
        if da.abs() < 1e-12 {
            front = front.max(ta);
            rear = rear.min(ta);
        }
        for b in &feet_mm[i + 1..] {
            let (db, tb) = (b.dot(&normal), b.dot(&dir));
            if (da < 0.0 && db > 0.0) || (da > 0.0 && db < 0.0) {
                let t = ta + (tb - ta) * (da / (da - db));
                front = front.max(t);
                rear = rear.min(t);
            }
        }
    }
    if front >= rear {
        // The line crosses the polygon over [rear, front].
        return (front, -rear);
    }
    // The line misses the polygon: minus the distance to the nearest point of it.
    let mut d = f64::INFINITY;
    for i in 0..n {
        d = d.min(feet_mm[i].norm());
        for j in i + 1..n {
            d = d.min(point_segment_distance(feet_mm[i], feet_mm[j]));
        }
    }
    (-d, -d)
}

fn point_segment_distance(a: Vec2, b: Vec2) -> f64 {
    let ab = b - a;
    let len2 = ab.norm_squared();
    let t = if len2 > 0.0 { (-a.dot(&ab) / len2).clamp(0.0, 1.0) } else { 0.0 };
    (a + ab * t).norm()
}

#[cfg(test)]
mod tests {
    use super::*;

    const X: Vec2 = Vec2::new(1.0, 0.0);

    #[test]
    fn rectangle_margin_is_the_nearer_edge() {
        let feet = [Vec2::new(300.0, 50.0), Vec2::new(300.0, -50.0), Vec2::new(-200.0, 50.0), Vec2::new(-200.0, -50.0)];
        assert!((lsm(&feet, X) - 200.0).abs() < 1e-12);
    }

    #[test]
    fn triangle_by_hand() {
        // Section 7 flat terrain just after leg 4 lifts off (gait time 0.04).
        let r = 500.0;
        let b = 0.77;
        let x1 = 350.0 + r / 2.0 - 0.04 / b * r;
        let x2 = 350.0 + r / 2.0 - 0.54 / b * r;
        let x3 = -350.0 + r / 2.0 - 0.27 / b * r;
        let feet = [Vec2::new(x1, 50.0), Vec2::new(x2, -50.0), Vec2::new(x3, 50.0)];
        // Rear edge: legs 2-3 cross y = 0 at their mean x.
        let expect = -(x2 + x3) / 2.0;
        assert!((lsm(&feet, X) - expect).abs() < 1e-9);
        assert!((expect - r * (b - 0.75) / b).abs() < 1e-9);
    }

    #[test]
    fn outside_is_negative() {
        let feet = [Vec2::new(100.0, 50.0), Vec2::new(100.0, -50.0), Vec2::new(20.0, 50.0)];
        let m = lsm(&feet, X);
        // Crossings at x = 100 and x = 60: the origin is 60 mm behind the polygon.
        assert!((m + 60.0).abs() < 1e-12, "{m}");
        let feet = [Vec2::new(100.0, 50.0), Vec2::new(-100.0, 60.0)];
        assert!(lsm(&feet, X) < 0.0);
    }

    #[test]
    fn rotated_direction() {
        let feet =
            [Vec2::new(300.0, 300.0), Vec2::new(300.0, -300.0), Vec2::new(-300.0, 300.0), Vec2::new(-300.0, -300.0)];
        let d = Vec2::new(1.0, 1.0).normalize();
        assert!((lsm(&feet, d) - 300.0 * 2f64.sqrt()).abs() < 1e-9);
    }
}
