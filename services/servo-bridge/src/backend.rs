//! The interface every servo backend implements (the fake robot here; the buses of a
//! hardware description in `hw.rs`), and the fake backend: the simulated plant on the
//! scenario's terrain with a contact-force sensor.

use wavecrab_gait::{Gait, SensorModel, Vec3};
use wavecrab_messages::{Feedback, PointMm, MAX_LEGS};
use wavecrab_sim::{Plant, Scenario};

/// Why a backend could not carry out a tick.
#[derive(Debug)]
pub struct BackendError {
    /// What happened, for the log.
    pub message: String,
    /// The legs must be held until the bridge is restarted (a device failed too often).
    pub safe_hold: bool,
    /// Bus of the failed device, 1-based (0: none).
    pub bus: u8,
    /// The failed device's ID.
    pub device: u16,
}

impl std::fmt::Display for BackendError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

/// Drives the legs. The bridge has already checked every target (finite, inside the leg's
/// working volume, accepted by [`Backend::check_target`]); a backend maps body-frame foot
/// targets to its actuators.
pub trait Backend {
    /// A short name for logs.
    fn name(&self) -> &'static str;
    /// Whether leg `leg` (0-based) can be driven to `p` (its kinematics: joint limits,
    /// reach). Checked before anything is written.
    fn check_target(&self, _leg: usize, _p: Vec3) -> Result<(), wavecrab_servo::kinematics::KinematicsError> {
        Ok(())
    }
    /// Where the feet are now, when the backend measures them (real hardware at start-up).
    fn measured_feet(&self) -> Option<[Vec3; MAX_LEGS]> {
        None
    }
    /// Failed bus exchanges so far.
    fn bus_errors(&self) -> u64 {
        0
    }
    /// Per-device error counts, for the log at exit.
    fn report(&self) -> String {
        String::new()
    }
    /// Moves towards `targets` over the tick `(t0_s, t0_s + dt_s]`, then fills `out` with
    /// the measured state at its end. Must not allocate.
    fn cycle(&mut self, t0_s: f64, dt_s: f64, targets: &[Vec3], out: &mut Feedback) -> Result<(), BackendError>;
    /// Places the robot with its feet at `feet` and returns true, when the backend can (a
    /// simulated robot joining a run in progress); real hardware is where it is: false.
    fn adopt(&mut self, _feet: &[Vec3]) -> bool {
        false
    }
    /// Ticks between the measurement the last [`Backend::cycle`] reported and that cycle's
    /// tick (its feedback delay, and the wait for the bus's next measurement).
    fn sample_lag(&self) -> u64 {
        0
    }
    /// The sensors' model, and the resolution of the reported foot positions, mm (whole
    /// encoder counts through the kinematics; 0: as in the model): what the landing
    /// tolerance and the contact latency window are derived from.
    fn sensor(&self) -> (SensorModel, f64) {
        (SensorModel::IDEAL, 0.0)
    }
    /// How long its bus cycles take (real buses: each cycle, all buses; the overruns, cycles
    /// longer than the loop period, in `deadline_misses`); none without buses.
    fn cycle_time(&self) -> Option<&wavecrab_rt::Lateness> {
        None
    }
    /// Leaves the actuators in their configured safe state as the bridge stops: one line per
    /// bus, what it was left in or why it could not be.
    fn stop(&mut self) -> Vec<Result<String, String>> {
        Vec::new()
    }
}

/// The fake backend's contact sensor: a load cell per foot, read through the feedback path
/// of a [`SensorModel`] (compliance, quantization, noise, delay, feedback period, edge
/// timestamps), with scripted faults.
#[derive(Debug, Clone, Copy)]
pub struct FakeSensor {
    /// Compliance, quantization, noise and timing of the readings.
    pub model: SensorModel,
    /// Force on a loaded foot, N.
    pub force_n: f64,
    /// After a touch-down the reading drops to zero this many samples later, for one sample
    /// (a bounce); 0: no bounce.
    pub bounce_after: u32,
    /// Seed of the noise.
    pub seed: u64,
    /// This leg's sensor (1-based) always reads `force_n` (0: none).
    pub stuck_leg: u32,
}

impl FakeSensor {
    /// A clean sensor: 100 N on a loaded rigid foot, exact and immediate, no bounce.
    pub const CLEAN: Self = Self { model: SensorModel::IDEAL, force_n: 100.0, bounce_after: 0, seed: 1, stuck_leg: 0 };
}

/// Measurements kept for the feedback delay (more than the largest delay plus period).
const HISTORY: usize = 32;

/// What the sensors read at the end of one tick.
#[derive(Debug, Clone, Copy)]
struct Measurement {
    t_s: f64,
    feet: [Vec3; MAX_LEGS],
    force_n: [f64; MAX_LEGS],
    edge_t_s: [f64; MAX_LEGS],
}

/// The simulated robot.
pub struct Fake {
    plant: Plant,
    gait: Gait,
    scenario: Scenario,
    legs: usize,
    sensor: FakeSensor,
    rng: u64,
    noise: [f64; MAX_LEGS],
    since_touch: [u32; MAX_LEGS],
    /// Gap between each foot and the ground at the last measurement, mm.
    gap_mm: [f64; MAX_LEGS],
    /// Measurements by sample number (ticks of dt > 0 carried out), the last `HISTORY`.
    history: [Measurement; HISTORY],
    /// Ticks carried out (cycles with dt > 0): the sample number of the newest measurement.
    samples: u64,
    /// Sample number of the measurement last reported.
    reported: u64,
    started: bool,
}

impl Fake {
    /// A fake robot on `scenario`'s terrain, feet where the gait starts.
    pub fn new(scenario: &Scenario, sensor: FakeSensor) -> Self {
        let gait = Gait::new(scenario.params);
        let start = wavecrab_gait::engine::initial_pose(scenario.params);
        let mut plant = Plant::new(&gait, scenario.terrain.clone(), scenario.limits, &start[..gait.legs]);
        if sensor.model.compliance_mm > 0.0 {
            plant.set_lift_threshold_mm(sensor.model.compliance_mm);
        }
        Self {
            plant,
            gait,
            scenario: scenario.clone(),
            legs: gait.legs,
            sensor,
            rng: sensor.seed | 1,
            noise: [0.0; MAX_LEGS],
            since_touch: [u32::MAX; MAX_LEGS],
            gap_mm: [f64::INFINITY; MAX_LEGS],
            history: [Measurement {
                t_s: 0.0,
                feet: [Vec3::zeros(); MAX_LEGS],
                force_n: [0.0; MAX_LEGS],
                edge_t_s: [f64::NAN; MAX_LEGS],
            }; HISTORY],
            samples: 0,
            reported: 0,
            started: false,
        }
    }

    /// See [`Plant::set_lift_threshold_mm`]; never below the foot's compliance (a compliant
    /// foot stays loaded until its target rises above its pad).
    pub fn set_lift_threshold_mm(&mut self, mm: f64) {
        self.plant.set_lift_threshold_mm(mm.max(self.sensor.model.compliance_mm));
    }

    fn draw_noise(&mut self) -> f64 {
        // xorshift64*: deterministic, allocation-free.
        self.rng ^= self.rng >> 12;
        self.rng ^= self.rng << 25;
        self.rng ^= self.rng >> 27;
        let u = (self.rng.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64;
        (u * 2.0 - 1.0) * self.sensor.model.load_noise_n
    }

    /// What the sensors read now: the load ramps up over the last `compliance_mm` above the
    /// ground (at once on a rigid foot); positions are rounded to the quantum; a timestamped
    /// edge is the instant the pad met the ground (the foot itself, when rigid).
    fn measure(&mut self, t0_s: f64, dt_s: f64, contacts: &[wavecrab_gait::ContactReport], fresh: bool) -> Measurement {
        let m = self.sensor.model;
        let mut out = Measurement {
            t_s: t0_s + dt_s,
            feet: [Vec3::zeros(); MAX_LEGS],
            force_n: [0.0; MAX_LEGS],
            edge_t_s: [f64::NAN; MAX_LEGS],
        };
        if m.compliance_mm <= 0.0 && m.edge_timestamp {
            for c in contacts {
                out.edge_t_s[c.leg as usize - 1] = c.t_s;
            }
        }
        for c in contacts {
            self.since_touch[c.leg as usize - 1] = 0;
        }
        for i in 0..self.legs {
            let foot = self.plant.feet()[i];
            let on = self.plant.on_ground()[i];
            // A foot in the air below the ground's level where it is (rising out of a hole,
            // beside its wall) touches nothing.
            let gap = if on { 0.0 } else { foot.z - self.plant.ground_z_mm(i) };
            let share = if on {
                1.0
            } else if m.compliance_mm > 0.0 && gap >= 0.0 {
                (1.0 - gap / m.compliance_mm).clamp(0.0, 1.0)
            } else {
                0.0
            };
            if m.compliance_mm > 0.0 && m.edge_timestamp && gap < m.compliance_mm && self.gap_mm[i] >= m.compliance_mm {
                // The pad met the ground within this tick (the gap closes at the foot's pace).
                let g0 = self.gap_mm[i];
                let u = if g0.is_finite() && g0 > gap {
                    ((g0 - m.compliance_mm) / (g0 - gap)).clamp(0.0, 1.0)
                } else {
                    1.0
                };
                out.edge_t_s[i] = t0_s + u * dt_s;
            }
            self.gap_mm[i] = gap;
            let mut f = share * self.sensor.force_n;
            if on {
                self.since_touch[i] = self.since_touch[i].saturating_add(1);
                if self.sensor.bounce_after > 0 && self.since_touch[i] == self.sensor.bounce_after + 1 {
                    f = 0.0;
                }
            }
            if self.sensor.stuck_leg as usize == i + 1 {
                f = self.sensor.force_n;
            }
            if fresh {
                self.noise[i] = self.draw_noise();
            }
            out.force_n[i] = (f + self.noise[i]).max(0.0);
            let q = m.quantum_mm;
            out.feet[i] = if q > 0.0 { foot.map(|v| (v / q).round() * q) } else { foot };
        }
        out
    }
}

impl Backend for Fake {
    fn name(&self) -> &'static str {
        "fake"
    }

    fn adopt(&mut self, feet: &[Vec3]) -> bool {
        let lift = self.plant.lift_threshold_mm();
        self.plant = Plant::new(&self.gait, self.scenario.terrain.clone(), self.scenario.limits, feet);
        self.plant.set_lift_threshold_mm(lift);
        self.started = false;
        true
    }

    fn sample_lag(&self) -> u64 {
        self.samples - self.reported
    }

    fn sensor(&self) -> (SensorModel, f64) {
        (self.sensor.model, 0.0)
    }

    fn cycle(&mut self, t0_s: f64, dt_s: f64, targets: &[Vec3], out: &mut Feedback) -> Result<(), BackendError> {
        let contacts = self.plant.step(t0_s, dt_s, targets);
        let fresh = dt_s > 0.0;
        let now = self.measure(t0_s, dt_s, contacts.as_slice(), fresh || !self.started);
        let m = self.sensor.model;
        if !self.started {
            // Standing still before the first tick: every earlier sample read the same.
            self.history = [now; HISTORY];
            self.started = true;
        }
        if fresh {
            // A tick carried out: a new sample. Reported: the one `delay` samples back, on
            // the bus's measurement grid (every k-th sample).
            self.samples += 1;
            self.history[(self.samples % HISTORY as u64) as usize] = now;
            let every = m.every_ticks.max(1) as u64;
            self.reported = self.samples.saturating_sub(m.delay_samples as u64) / every * every;
        } else {
            // A hold (no time passes): the newest sample stands for every delayed one.
            self.history[(self.samples % HISTORY as u64) as usize] = now;
        }
        let r = self.history[(self.reported % HISTORY as u64) as usize];
        out.legs = self.legs as u32;
        out.t_s = t0_s + dt_s;
        out.sample_t_s = r.t_s;
        for i in 0..self.legs {
            out.foot_mm[i] = PointMm::from(r.feet[i]);
            out.contact_force_n[i] = r.force_n[i];
            // The sensor latches its last rising edge since the previous measurement.
            let every = m.every_ticks.max(1) as u64;
            let mut edge = f64::NAN;
            for k in 0..every.min(self.reported + 1) {
                let e = self.history[((self.reported - k) % HISTORY as u64) as usize].edge_t_s[i];
                if e.is_finite() {
                    edge = e;
                    break;
                }
            }
            out.contact_edge_t_s[i] = edge;
            out.axis_fault[i] = 0;
        }
        Ok(())
    }
}
