//! Landing classification on flat ground across sensor models: the simulated robot read
//! through a random sensor model (compliance, quantization, load noise, feedback delay and
//! period, edge timestamps, debounce) within the documented bounds, its feedback through the
//! contact monitor's own logic, the engine sized from the same model as the coordinator
//! sizes it. Flat ground must never give an adaptation: every transfer ends on time.

use proptest::prelude::*;
use wavecrab_contact_monitor::{detect, Monitor};
use wavecrab_gait::sensor::bounds;
use wavecrab_gait::{Engine, EventKind, SensorModel, Vec3, MAX_LEGS};
use wavecrab_messages::{contact_kind, Feedback, Setpoints, VERSION};
use wavecrab_servo_bridge::backend::{Backend, Fake, FakeSensor};
use wavecrab_sim::Scenario;

const TICK_HZ: f64 = 500.0;
const THRESHOLD_N: f64 = 20.0;

/// Walks `cycles` cycles of `scenario` in lockstep (each tick's contact batch is applied at
/// the next) and returns the engine's events and the monitor's contact events.
fn walk(
    scenario: &Scenario,
    model: SensorModel,
    debounce: u32,
    cycles: f64,
) -> (Vec<wavecrab_gait::Event>, Vec<(u64, wavecrab_messages::ContactEvent)>) {
    let mut params = scenario.params;
    params.touchdown_tolerance_mm = params.touchdown_tolerance_mm.max(model.landing_tolerance_mm(0.0));
    let mut engine = Engine::new(params, TICK_HZ, model.contact_latency_ticks(debounce, 0));
    let mut fake = Fake::new(scenario, FakeSensor { model, seed: 7, ..FakeSensor::CLEAN });
    let mut mon = Monitor::new(detect::Settings { force_threshold_n: THRESHOLD_N, debounce, tracking_mm: 2.0 });
    let start = wavecrab_gait::engine::initial_pose(params);
    let mut fb = Feedback { version: VERSION, ..Feedback::default() };
    // The bridge holds before the first setpoints.
    fake.cycle(0.0, 0.0, &start[..params.legs], &mut fb).unwrap();
    let mut inputs = Vec::new();
    let mut events = Vec::new();
    let mut contacts = Vec::new();
    let mut last_t = 0.0;
    loop {
        let out = engine.step(&inputs);
        events.extend_from_slice(out.events.as_slice());
        if out.gait_time > cycles {
            break;
        }
        let mut sp = Setpoints::from_output(out);
        sp.run_id = 1;
        mon.setpoints(&sp);
        let mut targets = [Vec3::zeros(); MAX_LEGS];
        for i in 0..params.legs {
            targets[i] = sp.foot_mm[i].into();
        }
        fake.cycle(last_t, sp.t_s - last_t, &targets[..params.legs], &mut fb).unwrap();
        last_t = sp.t_s;
        fb.tick = sp.tick;
        fb.run_id = 1;
        fb.sample_tick = sp.tick.saturating_sub(fake.sample_lag());
        let batch = mon.feedback(&fb);
        contacts.extend(batch.events[..batch.count as usize].iter().map(|e| (sp.tick, *e)));
        let mut buf = [wavecrab_gait::ContactReport { leg: 1, t_s: 0.0, pos_mm: Vec3::zeros() }; MAX_LEGS];
        let n = batch.touchdowns(&mut buf);
        inputs.clear();
        inputs.extend_from_slice(&buf[..n]);
    }
    (events, contacts)
}

fn flat() -> Scenario {
    Scenario::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios/flat.toml")).unwrap()
}

fn assert_no_adaptation(events: &[wavecrab_gait::Event], contacts: &[(u64, wavecrab_messages::ContactEvent)]) {
    for e in events {
        assert!(
            matches!(e.kind, EventKind::LiftOff { .. } | EventKind::TouchDown { early: false, .. }),
            "flat ground gave {:?} on leg {} at {:.4} s",
            e.kind,
            e.leg,
            e.t_s
        );
    }
    let touch_downs = events.iter().filter(|e| matches!(e.kind, EventKind::TouchDown { .. })).count();
    assert!(touch_downs >= 4, "a whole cycle of landings: {touch_downs}");
    for (tick, c) in contacts {
        assert_eq!(
            c.kind,
            contact_kind::TOUCH_DOWN,
            "the monitor reported kind {} for leg {} at tick {tick}",
            c.kind,
            c.leg
        );
    }
}

/// A foot as the issue describes it: stiff, whole encoder counts of 204.8 per mm, no edge
/// timestamps, read with the default debounce.
#[test]
fn a_rigid_quantized_foot_walks_flat_ground_without_adaptations() {
    let model = SensorModel { quantum_mm: 1.0 / 204.8, edge_timestamp: false, ..SensorModel::IDEAL };
    let (events, contacts) = walk(&flat(), model, 2, 1.3);
    assert_no_adaptation(&events, &contacts);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, ..ProptestConfig::default() })]

    #[test]
    fn no_sensor_model_within_the_bounds_adapts_on_flat_ground(
        compliance in prop_oneof![Just(0.0), 0.0..bounds::COMPLIANCE_MM],
        quantum in prop_oneof![Just(0.0), 0.0..bounds::QUANTUM_MM],
        noise in 0.0..(0.95 * THRESHOLD_N),
        delay in 0..=bounds::DELAY_SAMPLES,
        every in 1..=bounds::EVERY_TICKS,
        edge in any::<bool>(),
        debounce in 1u32..=5,
    ) {
        let model = SensorModel {
            compliance_mm: compliance,
            quantum_mm: quantum,
            load_noise_n: noise,
            delay_samples: delay,
            every_ticks: every,
            edge_timestamp: edge,
        };
        let (events, contacts) = walk(&flat(), model, debounce, 1.3);
        assert_no_adaptation(&events, &contacts);
    }
}

#[test]
fn the_offline_simulator_models_the_monitors_default_debounce() {
    // `wavecrab sim` delays each touch-down by the confirmation of this debounce, so that its
    // walks are the live stack's in lockstep; `--debounce` takes the same range in both.
    assert_eq!(detect::DEFAULT_DEBOUNCE, wavecrab_gait::sensor::DEFAULT_DEBOUNCE);
    assert_eq!(detect::MAX_DEBOUNCE, wavecrab_gait::sensor::MAX_DEBOUNCE);
}
