//! Section 8 walks (stairs, a slope, then stairs down) on world-frame ground with altitude
//! control, against what the paper's gait promises: a periodic gait at constant body speed
//! that stays statically stable, the body H0 above the ground under its supports, and a
//! terrain map that matches the ground the feet found. The expected values come from the
//! scenario (commanded speed, H0) and the paper's claims, not from the code under test.

use wavecrab_sim::Report;
use wavecrab_tests::{scenario, simulate};

fn check_walk(name: &str, r: &Report) {
    let s = scenario(name);
    let p = s.params;
    assert!(r.summary.completed, "{name}: the walk ended early: {:?}", r.summary.stop);
    assert_eq!(r.summary.stop, None, "{name}");
    assert!(s.cycles >= 10, "{name}: the acceptance walk is at least 10 cycles");
    assert_eq!(r.cycles.len() as u32, s.cycles, "{name}: a minimum LSM for every cycle");
    for c in &r.cycles {
        assert!(c.min_lsm_mm > 0.0, "{name}: cycle {} min LSM {} at {}", c.index, c.min_lsm_mm, c.min_lsm_event);
    }
    assert_eq!(r.summary.setpoints_outside_volume, 0, "{name}");
    let m = r.measured.as_ref().expect("world-frame ground is measured");
    let v0 = p.speed_mm_s;
    assert!((r.summary.mean_speed_mm_s - v0).abs() <= 0.01 * v0, "{name}: mean speed {}", r.summary.mean_speed_mm_s);
    assert!(
        (m.mean_velocity_mm_s - v0).abs() <= 0.01 * v0,
        "{name}: measured mean velocity (41-point median) {}",
        m.mean_velocity_mm_s
    );
    assert!(m.velocity.len() > 1000, "{name}: the velocity is sampled over the walk");
    assert!(m.terrain_map.footholds >= 4 * 10, "{name}: {} footholds", m.terrain_map.footholds);
    assert!(m.terrain_map.rms_error_mm <= 1.0, "{name}: terrain map RMS {}", m.terrain_map.rms_error_mm);
    assert!(m.cycle_heights.len() as u32 >= s.cycles - 1, "{name}: {:?}", m.cycle_heights);
    for h in &m.cycle_heights {
        let off = h.body_above_ground_mm - p.base_height_mm;
        assert!(off.abs() <= 5.0, "{name}: body {off:+.2} mm from H0 at the end of cycle {}", h.index);
    }
}

#[test]
fn stairs_up_walks_ten_cycles_at_the_commanded_speed_with_the_body_at_h0() {
    let r = simulate("stairs-up", 1000.0);
    check_walk("stairs-up", &r);
    // The body climbed the stairs: 10 mm every 50 mm of travel, less the first 700 mm flat.
    let m = r.measured.as_ref().unwrap();
    let last = m.body_height.last().unwrap();
    let expected = (r.summary.distance_mm - 700.0) * 10.0 / 50.0;
    assert!((last[1] - expected).abs() < 15.0, "climbed {} mm, the stairs rise {expected} mm", last[1]);
}

#[test]
fn slope_then_stairs_down_walks_ten_cycles() {
    let r = simulate("slope-then-stairs-down", 1000.0);
    check_walk("slope-then-stairs-down", &r);
}

#[test]
fn the_base_plane_follows_the_slope_and_the_gait_stays_periodic_on_it() {
    // A uniform 12° ramp: once every support stands on it, the fitted plane is the ramp and
    // no foot lands off it, so no control runs.
    let mut s = scenario("slope-then-stairs-down");
    s.terrain.ground.features.truncate(1);
    let r = wavecrab_sim::run(&s, wavecrab_sim::RunOptions::new(1000.0, 4));
    assert!(r.summary.completed, "{:?}", r.summary.stop);
    let late: Vec<_> = r.controls.iter().filter(|c| c.cycle >= 4).collect();
    assert!(late.is_empty(), "controls on the uniform slope: {late:?}");
    let m = r.measured.as_ref().unwrap();
    let [_, z, under] = *m.body_height.last().unwrap();
    assert!((z - under - s.params.base_height_mm).abs() < 0.5, "body {z}, plane under it {under}");
}

#[test]
fn results_do_not_depend_on_the_tick_rate() {
    let a = simulate("stairs-up", 500.0);
    let b = simulate("stairs-up", 2000.0);
    assert_eq!(a.controls.len(), b.controls.len());
    for (x, y) in a.controls.iter().zip(&b.controls) {
        assert_eq!((x.kind, x.leg, x.cycle), (y.kind, y.leg, y.cycle));
        assert!((x.stroke_mm - y.stroke_mm).abs() < 0.5, "{x:?} / {y:?}");
    }
    for (x, y) in a.cycles.iter().zip(&b.cycles) {
        assert!((x.min_lsm_mm - y.min_lsm_mm).abs() < 0.5, "{x:?} / {y:?}");
    }
}

#[test]
fn a_step_higher_than_the_legs_reach_stops_the_robot_on_four_legs_with_the_numbers() {
    let s = scenario("step-too-high");
    let r = simulate("step-too-high", 1000.0);
    assert_eq!(r.summary.stop, Some(wavecrab_gait::StopReason::StepTooHigh), "{:?}", r.summary);
    let [met, reach] = r.summary.stop_step_mm.expect("the step's numbers");
    let p = s.params;
    // The leg reaches H_min + R_z above the body origin, H0 below which lies the base plane.
    let expected_reach = p.min_foot_z_mm + p.working_height_mm + p.base_height_mm;
    assert!((reach - expected_reach).abs() < 1e-6, "reach {reach}, expected {expected_reach}");
    assert!(met >= p.clearance_mm - 1.0 && met < 300.0, "met the 300 mm step at {met} mm");
    // Every leg ends in support: a four-leg stance.
    for leg in 1..=4u8 {
        let last = r.phases.iter().rfind(|ph| ph.leg == leg).unwrap();
        assert_eq!(last.state, wavecrab_gait::LegState::Support, "leg {leg}: {last:?}");
    }
    assert!(r.summary.distance_mm < 900.0, "it stopped before the step");
}

#[test]
fn the_section8_walks_give_the_same_results_at_500_hz_1_khz_and_2_khz() {
    // Whether a landing is on time or a hole rests on when the foot landed, not on the tick
    // it was seen at: the same cycles, controls and minima at every rate.
    for name in ["stairs-up", "slope-then-stairs-down"] {
        let base = simulate(name, 1000.0);
        assert!(!base.controls.is_empty(), "{name}: the stairs call for controls");
        for hz in [500.0, 2000.0] {
            let r = simulate(name, hz);
            assert_eq!(r.cycles.len(), base.cycles.len(), "{name} at {hz} Hz");
            for (a, b) in r.cycles.iter().zip(&base.cycles) {
                assert_eq!(a.min_lsm_event, b.min_lsm_event, "{name} at {hz} Hz, cycle {}", a.index);
                assert!((a.min_lsm_mm - b.min_lsm_mm).abs() < 0.05, "{name} at {hz} Hz: {a:?} against {b:?}");
            }
            let kinds = |r: &Report| r.controls.iter().map(|c| (c.kind, c.leg, c.cycle, c.steps)).collect::<Vec<_>>();
            assert_eq!(kinds(&r), kinds(&base), "{name} at {hz} Hz: the same controls");
            for (a, b) in r.controls.iter().zip(&base.controls) {
                assert!((a.stroke_mm - b.stroke_mm).abs() < 0.05, "{name} at {hz} Hz: {a:?} against {b:?}");
            }
        }
    }
}
