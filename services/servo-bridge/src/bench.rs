//! Setpoint-in to frame-on-the-wire latency of each backend, for `wavecrab bench`.

use wavecrab_emulator::{mono_ns, take_wire_probe};
use wavecrab_gait::Vec3;
use wavecrab_messages::Feedback;
use wavecrab_servo::hardware::Hardware;
use wavecrab_sim::Scenario;

use crate::backend::{Backend, Fake, FakeSensor};
use crate::hw::HardwareBackend;

const SENSOR: FakeSensor = FakeSensor::CLEAN;

/// Runs `cycles` backend cycles at `tick_hz` with the feet swaying 0.5 mm about the start
/// pose and returns one latency per cycle, ns. With `hardware` (its buses emulated): from
/// the call of the cycle to the emulated devices' receipt of its first complete frame (pty
/// or in-memory CAN bus). Without: the fake backend's whole cycle (setpoints in, feedback
/// out), the baseline.
pub fn wire_latency_ns(
    hardware: Option<Hardware>,
    scenario: &Scenario,
    tick_hz: f64,
    cycles: usize,
) -> Result<Vec<u64>, String> {
    let start = wavecrab_gait::engine::initial_pose(scenario.params);
    let legs = scenario.params.legs;
    let mut backend: Box<dyn Backend> = match hardware {
        None => Box::new(Fake::new(scenario, SENSOR)),
        Some(mut hw) => {
            for b in &mut hw.buses {
                b.emulate = true;
            }
            Box::new(HardwareBackend::open(hw, || Fake::new(scenario, SENSOR), &start[..legs])?)
        }
    };
    let baseline = backend.measured_feet().is_none();
    let mut out = Vec::with_capacity(cycles);
    let mut fb = Feedback::default();
    let mut targets = [Vec3::zeros(); wavecrab_messages::MAX_LEGS];
    let dt = 1.0 / tick_hz;
    for k in 0..cycles {
        let sway = 0.5 * (k as f64 * 0.05).sin();
        for i in 0..legs {
            targets[i] = start[i] + Vec3::new(sway, 0.0, 0.0);
        }
        take_wire_probe();
        let t0 = mono_ns();
        backend.cycle(k as f64 * dt, dt, &targets[..legs], &mut fb).map_err(|e| e.to_string())?;
        let t1 = if baseline { mono_ns() } else { take_wire_probe() };
        if t1 > t0 {
            out.push(t1 - t0);
        }
    }
    Ok(out)
}
