//! Property tests over random valid gaits and terrains.

use proptest::prelude::*;
use wavecrab_gait::{Engine, GaitMode, GaitParams, LegState};
use wavecrab_sim::{run, Plant, PlantLimits, RunOptions, Scenario, Terrain};

fn params(legs: usize, beta: f64, speed: f64, stroke: f64, alpha_deg: f64) -> Option<GaitParams> {
    let src = format!(
        "[gait]\nlegs = {legs}\nduty-factor = {beta}\nspeed-mm-s = {speed}\nstroke-mm = {stroke}\ncrab-angle-deg = {alpha_deg}\n"
    );
    GaitParams::from_toml_str(&src, "prop.toml").ok()
}

fn scenario(p: GaitParams, terrain: Terrain, cycles: u32) -> Scenario {
    Scenario {
        name: "prop".into(),
        description: String::new(),
        params: p,
        cycles,
        tick_hz: 200.0,
        limits: PlantLimits { vxy_max_mm_s: p.vxy_max_mm_s, vz_max_mm_s: p.vz_max_mm_s, accel_max_mm_s2: None },
        sensor: wavecrab_gait::SensorModel::IDEAL,
        terrain,
    }
}

/// Walks the engine with the plant, calling `check` on every tick's output.
fn walk(s: &Scenario, tick_hz: f64, mut check: impl FnMut(&wavecrab_gait::TickOutput, &wavecrab_gait::TickOutput)) {
    let mut engine = Engine::new(s.params, tick_hz, 1);
    let gait = *engine.gait();
    let legs = gait.legs;
    let start = *engine.output();
    let mut plant = Plant::new(&gait, s.terrain.clone(), s.limits, &start.setpoints_mm[..legs]);
    let dt = engine.dt_s();
    let mut contacts = wavecrab_sim::plant::Contacts::default();
    let mut prev = start;
    loop {
        let out = *engine.step(contacts.as_slice());
        check(&prev, &out);
        if out.gait_time > s.cycles as f64 || out.mode == GaitMode::Halted {
            break;
        }
        contacts = plant.step(out.t_s - dt, dt, &out.setpoints_mm[..legs]);
        prev = out;
    }
}

fn terrain_strategy(legs: usize) -> impl Strategy<Value = Terrain> {
    (any::<u64>(), 0.0..0.6f64, 0.0..60.0f64, 0.0..45.0f64).prop_map(move |(seed, p, hole, prot)| {
        let mut t = Terrain::flat(120.0);
        t.add_random(legs, seed, p, hole, prot);
        t
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, .. ProptestConfig::default() })]

    #[test]
    fn flat_terrain_keeps_a_positive_margin_and_one_support_speed(
        legs in prop_oneof![Just(4usize), Just(6usize)],
        beta in 0.76..0.95f64,
        speed in 3.0..15.0f64,
        stroke in 300.0..500.0f64,
    ) {
        // The paper's claim is for straight walking (alpha = 0); with a crab angle a duty factor
        // just above 3/4 is not enough (see the next property).
        let Some(p) = params(legs, beta, speed, stroke, 0.0) else { return Ok(()); };
        let s = scenario(p, Terrain::flat(120.0), 2);
        let mut min_lsm = f64::INFINITY;
        walk(&s, 200.0, |prev, out| {
            min_lsm = min_lsm.min(out.lsm_mm);
            // Every leg in support over the whole tick moved by the same vector.
            let mut delta = None;
            for i in 0..legs {
                if prev.leg_state[i] == LegState::Support && out.leg_state[i] == LegState::Support {
                    let d = out.setpoints_mm[i] - prev.setpoints_mm[i];
                    if let Some(d0) = delta {
                        let d0: wavecrab_gait::Vec3 = d0;
                        assert!((d - d0).norm() < 1e-6, "support legs move apart: {d:?} vs {d0:?}");
                    }
                    delta = Some(d);
                }
            }
        });
        prop_assert!(min_lsm > 0.0, "flat LSM fell to {min_lsm}");
        let r = run(&s, RunOptions::new(200.0, 2));
        prop_assert!(r.controls.is_empty());
        prop_assert_eq!(r.summary.setpoints_outside_volume, 0);
        prop_assert!(r.summary.completed);
    }

    #[test]
    fn rough_terrain_keeps_lsm_positive_or_stops_and_feet_in_their_volume(
        beta in 0.77..0.9f64,
        alpha in -30.0..30.0f64,
        terrain in terrain_strategy(4),
    ) {
        let Some(p) = params(4, beta, 9.0, 450.0, alpha) else { return Ok(()); };
        let s = scenario(p, terrain, 3);
        let r = run(&s, RunOptions::new(200.0, 3));
        prop_assert_eq!(r.summary.setpoints_outside_volume, 0);
        let stopped = r.events.iter().any(|e| e.kind == "stop");
        if !stopped {
            prop_assert!(r.summary.completed);
            for e in &r.events {
                prop_assert!(e.lsm_before_mm > 0.0 && e.lsm_after_mm > 0.0, "{e:?}");
            }
        }
        let mut below_zero_while_moving = false;
        walk(&s, 200.0, |_, out| {
            if out.lsm_mm <= 0.0 && out.speed_mm_s > 0.0 && out.mode != GaitMode::Halted {
                below_zero_while_moving = true;
            }
        });
        prop_assert!(!below_zero_while_moving, "the body moved with LSM <= 0");
    }

    #[test]
    fn the_stroke_returns_to_r0_after_the_adaptations(
        leg in 0usize..4,
        depth in 1.0..60.0f64,
        prot_leg in 0usize..4,
        height in 1.0..45.0f64,
    ) {
        let p = GaitParams::section7();
        let mut t = Terrain::flat(120.0);
        t.set(leg, Some(&[1]), -depth);
        if prot_leg != leg {
            t.set(prot_leg, Some(&[1]), height);
        }
        let s = scenario(p, t, 3);
        let r = run(&s, RunOptions::new(200.0, 3));
        prop_assert!(!r.controls.is_empty());
        // A hole and a protrusion together can leave no stable way on: the robot stops and
        // says so (a deadlock is reported, not walked through); the stroke then has no cycle
        // to return in.
        let stopped = r.events.iter().any(|e| e.kind == "stop");
        prop_assume!(!stopped, "stopped for stability");
        // After cycle 1's footholds every leg has lifted off once more by the end of cycle 2.
        let last_lifts: Vec<_> = r.events.iter().filter(|e| e.kind == "lift_off" && e.cycle == 3).collect();
        prop_assert_eq!(last_lifts.len(), 4);
        for e in last_lifts {
            prop_assert!((e.stroke_mm.unwrap() - p.stroke_mm).abs() < 1e-6, "{e:?}");
        }
        let mut final_stroke = 0.0;
        walk(&s, 200.0, |_, out| final_stroke = out.stroke_mm);
        prop_assert!((final_stroke - p.stroke_mm).abs() < 1e-6);
    }
}
