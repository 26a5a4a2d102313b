//! The paper's Section 7 simulations, with every expected value derived by hand from the
//! paper's equations and parameters (R0 = 500 mm, beta = 0.77, v0 = 9 mm/s, vz = 35 mm/s,
//! dR = 4 mm, Px = 700 mm, Py = 100 mm), not from the engine's output.

use wavecrab_sim::runner::{ControlReport, Report};
use wavecrab_tests::simulate;

const R0: f64 = 500.0;
const BETA: f64 = 0.77;
const V0: f64 = 9.0;
const VZ: f64 = 35.0;
const DR: f64 = 4.0;
const TOL: f64 = 0.05;

/// Descent of one hollow-control step, eq (19) with R_n − R_(n−1) = dR.
fn step_descent() -> f64 {
    DR * VZ / (2.0 * V0)
}

/// Duration of one step, eq (18).
fn step_s() -> f64 {
    DR / (2.0 * V0)
}

/// Flat-terrain minimum LSM: just after a rear leg lifts (fs4) the rear edge joins legs 2
/// and 3, whose mean x is −R0 (β − 3/4) / β behind the centre of gravity.
fn flat_min_lsm() -> f64 {
    R0 * (BETA - 0.75) / BETA
}

fn near(a: f64, b: f64, what: &str) {
    assert!((a - b).abs() <= TOL, "{what}: got {a}, expected {b}");
}

fn controls<'a>(r: &'a Report, kind: &str, leg: u8) -> Vec<&'a ControlReport> {
    r.controls.iter().filter(|c| c.kind == kind && c.leg == leg).collect()
}

#[test]
fn fig16_flat_terrain_min_lsm() {
    let r = simulate("flat", 1000.0);
    assert_eq!(r.cycles.len(), 3);
    for c in &r.cycles {
        near(c.min_lsm_mm, flat_min_lsm(), "flat min LSM");
        // The minimum is shared by fs4, ft2, fs3 and ft1; the first is reported.
        assert_eq!(c.min_lsm_event, "fs4");
    }
    assert!(r.controls.is_empty());
    near(r.summary.mean_speed_mm_s, V0, "mean speed");
    // The other minima the paper lists occur at the same value.
    for label in [("lift_off", 3), ("touch_down", 2), ("touch_down", 1)] {
        let e = r.events.iter().find(|e| e.kind == label.0 && e.leg == label.1).unwrap();
        near(e.lsm_before_mm.min(e.lsm_after_mm), flat_min_lsm(), "flat minimum event");
    }
}

#[test]
fn fig17_hollow_control_over_the_front_legs() {
    let r = simulate("hollows", 1000.0);
    // Leg 2, 20 mm hole: 3 steps of 7.78 mm are needed (2 reach only 15.56 mm): R1 = 512.
    let h2 = controls(&r, "hollow", 2);
    assert_eq!(h2.len(), 3);
    let steps2 = (20.0 / step_descent()).ceil();
    assert_eq!(h2[0].steps, Some(steps2 as u32));
    near(h2[0].stroke_mm, R0 + steps2 * DR, "R1");
    near(h2[0].stroke_mm, 512.0, "R1");
    near(h2[0].h_e_mm.unwrap(), steps2 * step_descent(), "h_e of leg 2");
    // The foot lands inside step 3; the rest of the step is a protrusion control (eq 24).
    let t_m2 = steps2 * step_s() - 20.0 / VZ;
    let p2 = controls(&r, "protrusion", 2);
    near(p2[0].t_m_s.unwrap(), t_m2, "t_m of leg 2");
    near(p2[0].stroke_mm, R0 + 2.0 * t_m2 * V0, "protrusion stroke of leg 2");
    // Leg 1, 30 mm hole, before the stroke recovered: from R1 by 4 more steps to R2 = 528.
    let h1 = controls(&r, "hollow", 1);
    assert_eq!(h1.len(), 3);
    let steps1 = (30.0 / step_descent()).ceil();
    assert_eq!(h1[0].steps, Some(steps1 as u32));
    near(h1[0].stroke_mm, 512.0 + steps1 * DR, "R2");
    near(h1[0].stroke_mm, 528.0, "R2");
    // In later cycles leg 3 still carries leg 1's 8 mm shift when leg 2 finds its hole:
    // R_(n-1) = 516, and leg 2's control again ends at 528.
    near(h2[1].stroke_mm, 528.0, "leg 2 in cycle 2");
    near(h2[2].stroke_mm, 528.0, "leg 2 in cycle 3");
    // Leg 4's stroke at fs4: R0 in cycle 1; in cycle 2 it carries both shifts,
    // 6 mm (leg 2's control) + 8 mm (leg 1's): R0 + 28 mm.
    let fs4: Vec<f64> =
        r.events.iter().filter(|e| e.kind == "lift_off" && e.leg == 4).map(|e| e.stroke_mm.unwrap()).collect();
    near(fs4[0], R0, "stroke at fs4, cycle 1");
    near(fs4[1] - fs4[0], 28.0, "stroke difference at fs4");
    // The LSM at fs4 rises by leg 2's and 3's 8 mm shift plus half leg 2's protrusion extension.
    let lsm_fs4: Vec<f64> =
        r.events.iter().filter(|e| e.kind == "lift_off" && e.leg == 4).map(|e| e.lsm_after_mm).collect();
    near(lsm_fs4[0], flat_min_lsm(), "LSM at fs4, cycle 1");
    near(lsm_fs4[1], flat_min_lsm() + 8.0 + t_m2 * V0 / 2.0, "LSM at fs4, cycle 2");
    // Minimum LSM: just before c1, the front edge (legs 2-3) has lost half of leg 2's
    // protrusion extension and the body travel of 3 steps plus the part of step 4 before
    // the foot reaches 30 mm.
    let t_c1 = 30.0 / VZ;
    let expect = flat_min_lsm() - t_m2 * V0 / 2.0 - t_c1 * V0;
    for c in &r.cycles {
        near(c.min_lsm_mm, expect, "hollows min LSM");
        assert_eq!(c.min_lsm_event, "c1");
    }
    // The LSM between nc1 and c1 is below the one at c2 (paper's text).
    let c2 = r.events.iter().find(|e| e.kind == "contact" && e.leg == 2).unwrap();
    assert!(c2.lsm_before_mm > expect + 1.0);
    near(r.summary.mean_speed_mm_s, V0, "speed is kept");
}

#[test]
fn fig18_o_type_terrain() {
    let r = simulate("o-type", 1000.0);
    // Leg 4, 30 mm hole: 4 steps, R4 = 516 mm; eq 19 allows h_e = 16 * 35 / 18 = 31.1 mm,
    // more than the hole, so the leg lands inside step 4: a protrusion control follows.
    let h4 = controls(&r, "hollow", 4);
    assert_eq!(h4.len(), 3);
    for h in &h4 {
        assert_eq!(h.steps, Some(4));
        near(h.stroke_mm, 516.0, "R4");
        near(h.h_e_mm.unwrap(), (516.0 - R0) * VZ / (2.0 * V0), "h_e (eq 19)");
        near(h.h_e_mm.unwrap(), 31.111, "h_e");
    }
    let p4 = controls(&r, "protrusion", 4);
    near(p4[0].t_m_s.unwrap(), 4.0 * step_s() - 30.0 / VZ, "t_m of leg 4");
    // Legs 2 and 3 land 20 mm early in placement: eq 25 gives t_m = 20/35 s, eq 24 the stroke.
    for leg in [2, 3] {
        let p = controls(&r, "protrusion", leg);
        assert_eq!(p.len(), 3);
        for c in p {
            near(c.t_m_s.unwrap(), 20.0 / VZ, "t_m (eq 25)");
            near(c.stroke_mm, R0 + 2.0 * 20.0 / VZ * V0, "protrusion stroke (eq 24)");
            near(c.stroke_mm - R0, 10.286, "stroke increase");
        }
    }
    // Controls come in the paper's order: hollow over 4 (then its protrusion), 2, 3.
    let order: Vec<(&str, u8)> = r.controls.iter().take(4).map(|c| (c.kind, c.leg)).collect();
    assert_eq!(order, vec![("hollow", 4), ("protrusion", 4), ("protrusion", 2), ("protrusion", 3)]);
    // The gait margin falls below the flat one: just before leg 1 lands, legs 2 and 3 both
    // stand t_m v0 further back, moving the front edge back by that much.
    for c in &r.cycles {
        near(c.min_lsm_mm, flat_min_lsm() - 20.0 / VZ * V0, "o-type min LSM");
        assert!(c.min_lsm_mm < flat_min_lsm());
    }
}

#[test]
fn results_do_not_depend_on_the_tick_rate() {
    for name in ["flat", "hollows", "o-type"] {
        let a = simulate(name, 500.0);
        let b = simulate(name, 2000.0);
        assert_eq!(a.cycles.len(), b.cycles.len(), "{name}");
        for (x, y) in a.cycles.iter().zip(&b.cycles) {
            assert_eq!(x.min_lsm_event, y.min_lsm_event, "{name}");
            assert!((x.min_lsm_mm - y.min_lsm_mm).abs() < TOL, "{name}: {x:?} vs {y:?}");
        }
        assert_eq!(a.controls.len(), b.controls.len(), "{name}");
        for (x, y) in a.controls.iter().zip(&b.controls) {
            assert_eq!((x.kind, x.leg, x.steps), (y.kind, y.leg, y.steps), "{name}");
            assert!((x.stroke_mm - y.stroke_mm).abs() < TOL, "{name}: {x:?} vs {y:?}");
            assert!((x.t_s - y.t_s).abs() < 1e-3, "{name}: {x:?} vs {y:?}");
        }
    }
}

#[test]
fn a_hole_beyond_the_kinematic_limit_stops_the_robot_and_says_why() {
    let r = simulate("deep-hole", 1000.0);
    // Eq 21: 91 mm; 11 steps reach 85.6 mm, a 12th would pass the limit.
    let h = controls(&r, "hollow", 4);
    assert_eq!(h.len(), 1);
    assert_eq!(h[0].steps, Some((91.0 / step_descent()).floor() as u32));
    let stops: Vec<_> = r.events.iter().filter(|e| e.kind == "stop").collect();
    let reasons: Vec<_> = stops.iter().map(|e| e.reason.unwrap()).collect();
    use wavecrab_gait::StopReason::*;
    assert_eq!(reasons, vec![KinematicLimit, Deadlock]);
    assert_eq!(r.summary.stop, Some(Deadlock));
    assert!(!r.summary.completed);
}

#[test]
fn random_terrain_is_deterministic_and_safe() {
    let a = serde_json::to_string(&simulate("random-o-type", 1000.0)).unwrap();
    let b = serde_json::to_string(&simulate("random-o-type", 1000.0)).unwrap();
    assert_eq!(a, b);
    let r = simulate("random-o-type", 1000.0);
    assert!(r.controls.iter().any(|c| c.kind == "hollow"));
    assert!(r.controls.iter().any(|c| c.kind == "protrusion"));
    assert_eq!(r.summary.setpoints_outside_volume, 0);
    assert!(r.summary.completed || r.summary.stop.is_some());
    if r.summary.stop.is_none() {
        assert!(r.cycles.iter().all(|c| c.min_lsm_mm > 0.0));
    }
}
