//! Setpoint-in to frame-on-the-wire latency, and the whole cycle, of each backend, for
//! `wavecrab bench`.

use wavecrab_emulator::{mono_ns, take_wire_probe};
use wavecrab_gait::Vec3;
use wavecrab_messages::Feedback;
use wavecrab_servo::hardware::Hardware;
use wavecrab_sim::Scenario;

use crate::backend::{Backend, Fake, FakeSensor};
use crate::hw::HardwareBackend;

const SENSOR: FakeSensor = FakeSensor::CLEAN;

/// What [`backend_cycles`] measured, one value per cycle, ns.
#[derive(Debug, Clone, Default)]
pub struct Cycles {
    /// With hardware (its buses emulated): from the call of the cycle to the emulated
    /// devices' receipt of its first complete frame (pty or in-memory CAN bus). Without: the
    /// fake backend's whole cycle (setpoints in, feedback out), the baseline.
    pub wire_ns: Vec<u64>,
    /// The whole cycle, setpoints in to feedback out (with hardware: every bus's exchange).
    pub cycle_ns: Vec<u64>,
}

/// Runs `cycles` backend cycles at `tick_hz` with the feet swaying 0.5 mm about the start
/// pose, with `hardware` (its buses emulated) or the fake backend.
pub fn backend_cycles(
    hardware: Option<Hardware>,
    scenario: &Scenario,
    tick_hz: f64,
    cycles: usize,
) -> Result<Cycles, String> {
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
    let mut out = Cycles { wire_ns: Vec::with_capacity(cycles), cycle_ns: Vec::with_capacity(cycles) };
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
        let end = mono_ns();
        let t1 = if baseline { end } else { take_wire_probe() };
        if t1 > t0 {
            out.wire_ns.push(t1 - t0);
        }
        out.cycle_ns.push(end - t0);
    }
    Ok(out)
}
