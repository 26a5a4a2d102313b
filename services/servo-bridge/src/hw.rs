//! The hardware backend: the buses and legs of a hardware description (Dynamixel on a
//! serial port, CiA 402 drives or MIT motors on CAN), or emulated buses driving the
//! simulated robot for bench runs without hardware.
//!
//! Each cycle maps the foot targets to actuator targets (the leg kinematics), writes them
//! (Dynamixel sync write; CiA 402 RPDOs then SYNC; MIT commands), reads the present state
//! back and maps it to feet. A failed exchange is counted per device; a device failing
//! `max-failures` cycles in a row, or a drive whose heartbeat stops, puts the bridge into
//! safe hold naming it. Nothing here allocates after bring-up.

use std::cell::RefCell;
use std::rc::Rc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use serialport::SerialPort;
use wavecrab_emulator::{Actuator, Cia402Drive, DynamixelBus, EmuServo, Mechanism, MitMotor};
use wavecrab_gait::Vec3;
use wavecrab_messages::{Feedback, PointMm, MAX_LEGS};
use wavecrab_servo::can::{CanTransport, Logged, MemoryBus, Replay, SocketCan};
use wavecrab_servo::canopen;
use wavecrab_servo::hardware::{Bus, CanLink, Hardware, LegHw, Link, SafeState};
use wavecrab_servo::kinematics::AXES;
use wavecrab_servo::master::{bus_err, BusMaster, CanBus, DeviceStats, DxlBus, Failure, Slot};
use wavecrab_servo::slcan::Slcan;

use crate::backend::{Backend, BackendError, Fake};

/// The simulation clock an emulated bus's mechanism moves by: the start and end of the
/// cycle about to run, s (f64 bits).
#[derive(Default)]
struct Clock {
    t0: AtomicU64,
    t1: AtomicU64,
}

impl Clock {
    fn set(&self, t0: f64, t1: f64) {
        self.t0.store(t0.to_bits(), Ordering::Relaxed);
        self.t1.store(t1.to_bits(), Ordering::Release);
    }
    fn get(&self) -> (f64, f64) {
        let t1 = f64::from_bits(self.t1.load(Ordering::Acquire));
        (f64::from_bits(self.t0.load(Ordering::Relaxed)), t1)
    }
}

/// Shortest answer timeout of an emulated bus: its servos are a thread of this process,
/// which a loaded machine (a CI runner running several stacks at once) can leave unscheduled
/// for more than 100 ms; an emulated bus is for simulation, where a stall is not a fault.
const EMULATED_TIMEOUT: Duration = Duration::from_millis(500);

/// How far an emulated robot's loaded foot is commanded up before it leaves the ground, mm.
const LIFT_THRESHOLD_MM: f64 = 0.05;

/// The simulated robot as a mechanism: actuator commands become foot targets of the fake
/// backend's plant (through the legs' kinematics); its feet and contact forces become
/// actuator positions and load readings.
pub struct SimRobot {
    fake: Fake,
    legs: Vec<LegHw>,
    commanded: [[f64; AXES]; MAX_LEGS],
    actual: [[f64; AXES]; MAX_LEGS],
    load: [[f64; AXES]; MAX_LEGS],
    clock: Arc<Clock>,
    stepped_to: f64,
    fb: Feedback,
}

impl SimRobot {
    fn new(mut fake: Fake, legs: &[LegHw], start: &[Vec3], clock: Arc<Clock>) -> Self {
        // Actuator targets are whole counts: through revolute kinematics a support foot's
        // target wanders by micrometres, which a rigid simulated foot would take for lift-offs.
        fake.set_lift_threshold_mm(LIFT_THRESHOLD_MM);
        let mut r = Self {
            fake,
            legs: legs.to_vec(),
            commanded: [[0.0; AXES]; MAX_LEGS],
            actual: [[0.0; AXES]; MAX_LEGS],
            load: [[0.0; AXES]; MAX_LEGS],
            clock,
            stepped_to: f64::NAN,
            fb: Feedback::default(),
        };
        // The robot stands on the ground at the start pose.
        let _ = r.fake.cycle(0.0, 0.0, start, &mut r.fb);
        r.sense();
        r.commanded = r.actual;
        r
    }

    fn sense(&mut self) {
        for (i, l) in self.legs.iter().enumerate() {
            if let Ok(u) = l.kinematics.to_actuators(self.fb.foot_mm[i].into()) {
                self.actual[i] = u;
            }
            if let Some(a) = l.load_axis {
                self.load[i] = [0.0; AXES];
                self.load[i][a] = self.fb.contact_force_n[i] / l.newtons_per_unit;
            }
        }
    }
}

impl Mechanism for SimRobot {
    fn command(&mut self, leg: usize, axis: usize, units: f64) {
        self.commanded[leg][axis] = units;
    }

    fn advance(&mut self) {
        let (t0, t1) = self.clock.get();
        let from = if self.stepped_to.is_nan() { t0 } else { self.stepped_to };
        if t1.partial_cmp(&from) != Some(std::cmp::Ordering::Greater) {
            return;
        }
        let mut targets = [Vec3::zeros(); MAX_LEGS];
        for (i, l) in self.legs.iter().enumerate() {
            targets[i] = l.kinematics.to_foot(self.commanded[i]);
        }
        let n = self.legs.len();
        let _ = self.fake.cycle(from, t1 - from, &targets[..n], &mut self.fb);
        self.stepped_to = t1;
        self.sense();
    }

    fn actual(&self, leg: usize, axis: usize) -> f64 {
        self.actual[leg][axis]
    }

    fn load(&self, leg: usize, axis: usize) -> f64 {
        self.load[leg][axis]
    }
}

/// The hardware backend.
pub struct HardwareBackend {
    hw: Hardware,
    buses: Vec<Box<dyn BusMaster>>,
    /// Emulator threads of emulated serial buses: stopped and joined before the ports close.
    emulators: Vec<(Arc<AtomicBool>, std::thread::JoinHandle<()>)>,
    /// Last actuator targets written, per leg (held when a target is refused).
    targets: [[f64; AXES]; MAX_LEGS],
    /// Last actuator values read, per leg.
    present: [[f64; AXES]; MAX_LEGS],
    load: [[f64; AXES]; MAX_LEGS],
    fault: [u32; MAX_LEGS],
    clock: Arc<Clock>,
    safe_hold: bool,
    /// Ticks carried out (cycles with time passing): places each reading on the declared
    /// sensor's sample grid.
    ticks: u64,
    /// Duration of each cycle of all buses, ns; `deadline_misses` counts the cycles longer
    /// than the loop period.
    cycle_time: wavecrab_rt::Lateness,
    period_ns: u64,
}

impl HardwareBackend {
    /// Opens every bus of `hw` and brings its devices up (torque on, drives enabled) at their
    /// present positions. `fake` is the simulated robot behind emulated buses.
    pub fn open(hw: Hardware, fake: impl Fn() -> Fake, start: &[Vec3]) -> Result<Self, String> {
        let clock = Arc::new(Clock::default());
        let mut me = Self {
            buses: Vec::new(),
            emulators: Vec::new(),
            targets: [[0.0; AXES]; MAX_LEGS],
            present: [[0.0; AXES]; MAX_LEGS],
            load: [[0.0; AXES]; MAX_LEGS],
            fault: [0; MAX_LEGS],
            clock: clock.clone(),
            safe_hold: false,
            ticks: 0,
            cycle_time: wavecrab_rt::Lateness::new(),
            period_ns: (1e9 / hw.loop_hz).round() as u64,
            hw: hw.clone(),
        };
        // One simulated robot behind every emulated CAN bus (they share it, in this thread).
        let mut can_robot: Option<Rc<RefCell<SimRobot>>> = None;
        for (k, b) in hw.buses.iter().enumerate() {
            let slots: Vec<Slot> = hw
                .legs
                .iter()
                .enumerate()
                .filter(|(_, l)| l.bus == k)
                .flat_map(|(i, l)| (0..AXES).map(move |a| Slot { id: l.ids[a], leg: i, axis: a }))
                .collect();
            let driver: Box<dyn BusMaster> = match &b.link {
                Link::Dynamixel { port, baud, .. } => {
                    // An emulator is a thread a loaded machine may not run for a while: emulated
                    // buses wait at least EMULATED_TIMEOUT for an answer.
                    let timeout = if b.emulate {
                        Duration::from_secs_f64(b.timeout_s).max(EMULATED_TIMEOUT)
                    } else {
                        Duration::from_secs_f64(b.timeout_s)
                    };
                    let p = if b.emulate {
                        let robot = SimRobot::new(fake(), &hw.legs, start, clock.clone());
                        let (p, emulator) = spawn_dxl_emulator(b, &slots, robot, timeout)?;
                        me.emulators.push(emulator);
                        p
                    } else {
                        serialport::new(port, *baud)
                            .timeout(timeout)
                            .open_native()
                            .map_err(|e| bus_err(&b.name, format!("cannot open {port}: {e}")))?
                    };
                    // A real bus's cycle ends within the period less the margin max-bus-load
                    // leaves; an emulated one follows simulated time.
                    let budget = (!b.emulate).then(|| Duration::from_secs_f64(hw.max_bus_load / hw.loop_hz));
                    Box::new(DxlBus::open(b, slots, p, timeout, budget))
                }
                Link::Canopen { can, .. } | Link::Mit { can, .. } => {
                    let t: Box<dyn CanTransport> = if b.emulate {
                        let robot = can_robot.get_or_insert_with(|| {
                            Rc::new(RefCell::new(SimRobot::new(fake(), &hw.legs, start, clock.clone())))
                        });
                        let mut bus = MemoryBus::new(&can.interface);
                        let period_s = 1.0 / hw.loop_hz;
                        for s in &slots {
                            let actuator = Actuator { leg: s.leg, axis: s.axis, mech: robot.clone() };
                            let faults = b.faults.clone();
                            match &b.link {
                                Link::Canopen { .. } => {
                                    bus.attach(Box::new(Cia402Drive::new(s.id, actuator, period_s, faults)))
                                }
                                Link::Mit { master_id, ranges, .. } => {
                                    bus.attach(Box::new(MitMotor::new(s.id, *master_id, actuator, *ranges, faults)))
                                }
                                Link::Dynamixel { .. } => unreachable!(),
                            }
                        }
                        wrap_log(bus, can)?
                    } else if let Some(r) = &can.replay {
                        // Lines without a direction: the master's frames are NMT, SYNC, RPDOs
                        // and SDO requests (CANopen), or everything but the motors' replies to
                        // the master ID (MIT).
                        let master = match &b.link {
                            Link::Mit { master_id, .. } => Some(*master_id),
                            _ => None,
                        };
                        let sent = move |id: u16| match master {
                            Some(m) => id != m,
                            None => canopen::sent_by_master(id),
                        };
                        let rp = Replay::open(r, &can.interface, sent).map_err(|e| bus_err(&b.name, e))?;
                        Box::new(rp)
                    } else if let Some(tty) = &can.slcan {
                        let s = Slcan::open(tty, can.bitrate, &can.interface).map_err(|e| {
                            bus_err(&b.name, format!("cannot open the serial-line CAN adapter on {tty}: {e}"))
                        })?;
                        wrap_log(s, can)?
                    } else {
                        let s = SocketCan::open(&can.interface).map_err(|e| {
                            bus_err(&b.name, format!("cannot open CAN interface {}: {e}", can.interface))
                        })?;
                        wrap_log(s, can)?
                    };
                    if let Link::Mit { can_timeout_ms: 0, .. } = &b.link {
                        if !b.emulate {
                            tracing::warn!(
                                "bus `{}`: its motors have no CAN timeout (can-timeout-ms = 0 in their model): should \
                                 the bridge die, they keep their last command; set one in their firmware and here",
                                b.name
                            );
                        }
                    }
                    Box::new(CanBus::open(b, slots, t, hw.loop_hz)?)
                }
            };
            me.buses.push(driver);
        }
        me.bring_up()?;
        Ok(me)
    }

    fn bring_up(&mut self) -> Result<(), String> {
        for b in &mut self.buses {
            b.bring_up(&mut self.present)?;
        }
        self.targets = self.present;
        Ok(())
    }

    /// Per-device counters, one line per device with errors (for the log at exit).
    pub fn report(&self) -> String {
        let mut s = String::new();
        for b in &self.buses {
            let name = b.name();
            for (sl, st) in b.slots().iter().zip(b.stats()) {
                if st.errors() + st.emcy > 0 {
                    s += &format!(
                        "bus `{name}` device {}: {} wrong CRC, {} no reply, {} late, {} short, {} status errors, {} EMCY\n",
                        sl.id, st.bad_crc, st.no_reply, st.late, st.short, st.status_errors, st.emcy
                    );
                }
            }
            let refused = b.refused();
            if refused > 0 {
                s += &format!("bus `{name}`: its adapter refused to send {refused} frames\n");
            }
            let lost = b.log_dropped();
            if lost > 0 {
                s += &format!(
                    "bus `{name}`: {lost} frames are missing from its candump log (the log writer fell behind or failed)\n"
                );
            }
        }
        s
    }
}

fn wrap_log<T: CanTransport + 'static>(t: T, can: &CanLink) -> Result<Box<dyn CanTransport>, String> {
    Ok(match &can.log {
        Some(p) => Box::new(
            Logged::new(t, p).map_err(|e| format!("candump log {}: {e} (logs are never overwritten)", p.display()))?,
        ),
        None => Box::new(t),
    })
}

/// Serves emulated Dynamixel servos on one end of a pty pair, in a thread; the other end is
/// the master's port.
#[allow(clippy::type_complexity)]
fn spawn_dxl_emulator(
    b: &Bus,
    slots: &[Slot],
    robot: SimRobot,
    timeout: Duration,
) -> Result<(serialport::TTYPort, (Arc<AtomicBool>, std::thread::JoinHandle<()>)), String> {
    let (mut master, mut slave) =
        serialport::TTYPort::pair().map_err(|e| bus_err(&b.name, format!("cannot open a pty pair: {e}")))?;
    slave.set_timeout(timeout).map_err(|e| bus_err(&b.name, e))?;
    let servos = slots.iter().map(|s| EmuServo::new(s.id, s.leg, s.axis)).collect();
    let bus = DynamixelBus::new(servos, Box::new(robot), b.faults.clone());
    let stop = Arc::new(AtomicBool::new(false));
    let st = stop.clone();
    master.set_timeout(Duration::from_millis(50)).map_err(|e| bus_err(&b.name, e))?;
    // The housekeeping stack size (a locked process keeps every stack resident), but the
    // policy and CPUs of the thread that opens the bus: the wire probe stamps the bytes when
    // the emulator reads them, and a wake-up on another core would add tens of us to the
    // bench's setpoint-to-wire figure that a real device on a UART does not.
    let h = std::thread::Builder::new()
        .name("dxl-emulator".into())
        .stack_size(wavecrab_rt::HOUSEKEEPING_STACK_BYTES)
        .spawn(move || {
            bus.serve(master, st);
        })
        .map_err(|e| bus_err(&b.name, e))?;
    Ok((slave, (stop, h)))
}

impl Drop for HardwareBackend {
    fn drop(&mut self) {
        for (stop, _) in &self.emulators {
            stop.store(true, Ordering::Relaxed);
        }
        for (_, h) in self.emulators.drain(..) {
            let _ = h.join();
        }
    }
}

impl Backend for HardwareBackend {
    fn name(&self) -> &'static str {
        "hardware"
    }

    fn cycle_time(&self) -> Option<&wavecrab_rt::Lateness> {
        Some(&self.cycle_time)
    }

    fn stop(&mut self) -> Vec<Result<String, String>> {
        let mut out = Vec::new();
        for b in self.buses.iter_mut() {
            let state = self.hw.buses.iter().find(|x| x.name == b.name()).map_or(SafeState::Hold, |x| x.safe_state);
            out.push(b.stop(state, &self.targets).map(|()| {
                format!("bus `{}`: {} devices left in safe state {}", b.name(), b.slots().len(), state.name())
            }));
        }
        out
    }

    fn sensor(&self) -> (wavecrab_gait::SensorModel, f64) {
        (self.hw.sensor, self.hw.foot_resolution_mm())
    }

    fn sample_lag(&self) -> u64 {
        // The declared feedback path: `delay` samples late, measured every k-th tick.
        let s = self.hw.sensor;
        let every = s.every_ticks.max(1) as u64;
        let sampled = self.ticks.saturating_sub(s.delay_samples as u64) / every * every;
        self.ticks - sampled
    }

    fn check_target(&self, leg: usize, p: Vec3) -> Result<(), wavecrab_servo::kinematics::KinematicsError> {
        self.hw.legs[leg].kinematics.to_actuators(p).map(|_| ())
    }

    fn measured_feet(&self) -> Option<[Vec3; MAX_LEGS]> {
        let mut feet = [Vec3::zeros(); MAX_LEGS];
        for (i, l) in self.hw.legs.iter().enumerate() {
            feet[i] = l.kinematics.to_foot(self.present[i]);
        }
        Some(feet)
    }

    fn cycle(&mut self, t0_s: f64, dt_s: f64, targets: &[Vec3], out: &mut Feedback) -> Result<(), BackendError> {
        self.clock.set(t0_s, t0_s + dt_s);
        if dt_s > 0.0 {
            self.ticks += 1;
        }
        for (i, l) in self.hw.legs.iter().enumerate() {
            // The bridge checked every target; one that still fails keeps the last valid.
            if let Ok(u) = l.kinematics.to_actuators(targets[i]) {
                self.targets[i] = u;
            }
        }
        let mut first_err: Option<(usize, Failure)> = None;
        let t0_ns = wavecrab_rt::now_ns();
        for (k, b) in self.buses.iter_mut().enumerate() {
            let r = b.command(&self.targets, &mut self.present, &mut self.load);
            if let (Err(f), None) = (r, &first_err) {
                first_err = Some((k, f));
            }
        }
        // CANopen: every bus's targets are out before any SYNC.
        for (k, b) in self.buses.iter_mut().enumerate() {
            if let (Err(f), None) = (b.collect(&mut self.present, &mut self.load, &mut self.fault), &first_err) {
                first_err = Some((k, f));
            }
        }
        let took_ns = wavecrab_rt::now_ns() - t0_ns;
        self.cycle_time.record(took_ns);
        if took_ns > self.period_ns {
            self.cycle_time.deadline_misses += 1;
        }
        let legs = self.hw.legs.len();
        out.legs = legs as u32;
        out.t_s = t0_s + dt_s;
        out.sample_t_s = out.t_s - self.sample_lag() as f64 * dt_s;
        for (i, l) in self.hw.legs.iter().enumerate() {
            out.foot_mm[i] = PointMm::from(l.kinematics.to_foot(self.present[i]));
            out.contact_force_n[i] = match l.load_axis {
                Some(a) => (self.load[i][a] * l.newtons_per_unit).abs(),
                None => f64::NAN,
            };
            out.contact_edge_t_s[i] = f64::NAN;
            out.axis_fault[i] = self.fault[i];
        }
        match first_err {
            Some((bus, failure)) if !self.safe_hold => {
                self.safe_hold = true;
                let m = &self.buses[bus];
                let (name, slots, stats, link_error) = (m.name(), m.slots(), m.stats(), m.link_error());
                let kind = match &self.hw.buses[bus].link {
                    Link::Dynamixel { .. } => "servo",
                    Link::Canopen { .. } => "drive",
                    Link::Mit { .. } => "motor",
                };
                let (id, msg) = match failure {
                    Failure::InARow(k) => {
                        let (id, st) = (slots[k].id, stats[k]);
                        let mut msg = format!(
                            "safe hold: {kind} {id} on bus `{name}`: {} failed cycles in a row ({} wrong CRC, {} no reply, {} late, {} short, {} status errors",
                            st.in_a_row, st.bad_crc, st.no_reply, st.late, st.short, st.status_errors
                        );
                        if st.emcy > 0 {
                            let e = canopen::Emcy { node: id, code: st.last_emcy, register: 0, vendor: [0; 5] };
                            msg += &format!(", last EMCY {:#06x}: {}", e.code, e.meaning());
                        }
                        (id, msg + ")")
                    }
                    Failure::Lost(k) => (
                        slots[k].id,
                        format!(
                            "safe hold: {kind} {} on bus `{name}` lost: no heartbeat within heartbeat-timeout-ms",
                            slots[k].id
                        ),
                    ),
                    Failure::Link => {
                        (0, format!("safe hold: bus `{name}`: {}", link_error.unwrap_or("the interface failed")))
                    }
                };
                Err(BackendError { message: msg, safe_hold: true, bus: bus as u8 + 1, device: u16::from(id) })
            }
            _ => Ok(()),
        }
    }

    fn bus_errors(&self) -> u64 {
        self.buses.iter().map(|b| b.stats().iter().map(DeviceStats::errors).sum::<u64>()).sum()
    }

    fn report(&self) -> String {
        HardwareBackend::report(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::FakeSensor;
    use std::path::{Path, PathBuf};
    use wavecrab_emulator::{Fault, FaultKind};
    use wavecrab_sim::Scenario;

    const SENSOR: FakeSensor = FakeSensor::CLEAN;

    fn repo(p: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").join(p)
    }

    fn scenario() -> Scenario {
        Scenario::load(&repo("scenarios/o-type.toml")).unwrap()
    }

    fn hardware(name: &str) -> Hardware {
        let mut hw = Hardware::load(&repo(&format!("deploy/hardware/{name}.toml"))).unwrap();
        for b in &mut hw.buses {
            b.emulate = true;
        }
        hw
    }

    fn tmp(dir: &wavecrab_testkit::TempDir, name: &str) -> PathBuf {
        dir.path().join(name)
    }

    fn open(hw: Hardware) -> Result<HardwareBackend, String> {
        let s = scenario();
        let start = wavecrab_gait::engine::initial_pose(s.params);
        HardwareBackend::open(hw, || Fake::new(&s, SENSOR), &start[..4])
    }

    /// Runs `n` cycles swaying the feet 2 mm about the start pose; the feedback of each, or
    /// the first error and its cycle.
    fn walk(b: &mut HardwareBackend, n: usize) -> Result<Vec<Feedback>, (usize, BackendError)> {
        let start = wavecrab_gait::engine::initial_pose(scenario().params);
        let mut out = Vec::new();
        for k in 0..n {
            let mut targets = [Vec3::zeros(); 4];
            for i in 0..4 {
                targets[i] = start[i] + Vec3::new(2.0 * (k as f64 * 0.02).sin(), 0.0, 0.0);
            }
            let mut fb = Feedback::default();
            b.cycle(k as f64 * 0.002, 0.002, &targets, &mut fb).map_err(|e| (k, e))?;
            out.push(fb);
        }
        Ok(out)
    }

    fn foot_x(fb: &Feedback, leg: usize) -> f64 {
        fb.foot_mm[leg].x
    }

    #[test]
    fn each_emulated_backend_comes_up_where_the_robot_stands_and_follows() {
        let start = wavecrab_gait::engine::initial_pose(scenario().params);
        for name in ["rimho-dynamixel", "revolute-canopen", "revolute-mit"] {
            let mut b = open(hardware(name)).unwrap();
            let feet = b.measured_feet().unwrap();
            // Resolution: 1/204.8 mm (Dynamixel counts), 5.3 urad (CiA 402 counts) and
            // 25/65535 motor rad over a 3:1 belt (MIT, about 0.09 mm at the foot).
            let tol = if name == "revolute-mit" { 0.2 } else { 0.01 };
            for i in 0..4 {
                assert!((feet[i] - start[i]).norm() < tol, "{name} leg {}: {} vs {}", i + 1, feet[i], start[i]);
            }
            let fb = walk(&mut b, 200).unwrap();
            // Target x of cycle 199 is 2 sin(3.98) = -1.49 mm off the start; the MIT motors
            // answer each command with the position before it (one cycle behind).
            let want = start[0].x + 2.0 * (199.0f64 * 0.02).sin();
            let lag = if name == "revolute-mit" { 0.3 } else { 0.01 };
            assert!((foot_x(&fb[199], 0) - want).abs() < lag, "{name}: {} vs {want}", foot_x(&fb[199], 0));
            assert_eq!(b.bus_errors(), 0, "{name}: {}", b.report());
            assert!((fb[199].contact_force_n[0] - 100.0).abs() < 1.0, "{name}: the stance is loaded");
        }
    }

    #[test]
    fn a_dynamixel_bring_up_sends_an_unanswered_instruction_again_and_names_a_silent_servo() {
        // Servo 9's first answers are lost: the bring-up sends its unanswered ping again and
        // brings it up (with one try it fails), and the bus walks with no error in a cycle.
        let mut hw = hardware("rimho-dynamixel");
        hw.buses[0].faults = vec![Fault { device: 9, kind: FaultKind::DropReply, after: 0, count: 2 }];
        let mut b = open(hw).unwrap();
        walk(&mut b, 20).unwrap();
        assert_eq!(b.bus_errors(), 0, "{}", b.report());
        // A servo that never answers fails the bring-up, named, after three tries.
        let mut hw = hardware("rimho-dynamixel");
        hw.buses[0].faults = vec![Fault { device: 9, kind: FaultKind::DropReply, after: 0, count: 0 }];
        let e = open(hw).err().expect("a silent servo fails the bring-up");
        assert!(e.contains("servo 9 does not answer (3 tries)"), "{e}");
    }

    #[test]
    fn dynamixel_reply_faults_are_counted_and_past_the_limit_end_in_safe_hold() {
        let mut hw = hardware("rimho-dynamixel");
        hw.buses[0].faults = vec![
            Fault { device: 5, kind: FaultKind::CorruptCrc, after: 20, count: 3 },
            Fault { device: 8, kind: FaultKind::DropReply, after: 40, count: 1 },
        ];
        let mut b = open(hw).unwrap();
        walk(&mut b, 100).unwrap();
        let r = b.report();
        assert!(r.contains("device 5: 3 wrong CRC, 0 no reply"), "{r}");
        assert!(r.contains("device 8: 0 wrong CRC, 1 no reply"), "{r}");
        assert_eq!(b.bus_errors(), 4);

        let mut hw = hardware("rimho-dynamixel");
        hw.buses[0].faults = vec![Fault { device: 5, kind: FaultKind::CorruptCrc, after: 20, count: 0 }];
        let mut b = open(hw).unwrap();
        let (k, e) = walk(&mut b, 100).unwrap_err();
        assert!(e.safe_hold && e.device == 5 && e.bus == 1, "{e}");
        assert!(e.message.contains("servo 5 on bus `rs485`: 5 failed cycles in a row"), "{e}");
        // The bring-up took 7 answers, each cycle then takes one: answer 20 is cycle 13's.
        // A failed cycle fails its retry too; the fifth failed cycle is cycle 17.
        assert_eq!(k, 17, "safe hold at cycle {k}");
    }

    #[test]
    fn a_late_dynamixel_reply_is_counted_as_missed_then_late() {
        // Servo 3 answers its 21st packet 750 ms late (emulated buses wait 500 ms), and the
        // servos after it on the bus answer after it: the sync read misses servos 3 to 12, each
        // retry takes that servo's late answer, and the retries' own answers come in the next
        // cycle and are counted late there.
        let mut hw = hardware("rimho-dynamixel");
        hw.buses[0].faults = vec![Fault { device: 3, kind: FaultKind::DelayReply(750_000), after: 20, count: 1 }];
        let mut b = open(hw).unwrap();
        walk(&mut b, 30).unwrap();
        let r = b.report();
        assert!(r.contains("device 3: 0 wrong CRC, 1 no reply, 1 late, 0 short"), "{r}");
        assert!(r.contains("device 12: 0 wrong CRC, 1 no reply, 1 late, 0 short"), "{r}");
        assert!(!r.contains("device 2:"), "{r}");
        assert_eq!(b.bus_errors(), 20);
    }

    #[test]
    fn a_drive_fault_is_reset_and_the_drive_enabled_again_from_switch_on_disabled() {
        let dir = wavecrab_testkit::scratch();
        let mut hw = hardware("revolute-canopen");
        let log = tmp(&dir, "can0.log");
        let Link::Canopen { can, .. } = &mut hw.buses[0].link else { panic!() };
        can.log = Some(log.clone());
        hw.buses[0].faults = vec![Fault { device: 2, kind: FaultKind::DriveFault(0x2310), after: 60, count: 1 }];
        let mut b = open(hw).unwrap();
        let fb = walk(&mut b, 150).unwrap();
        // Leg 1's hip (axis 2, node 2) is flagged while it is enabled at start and while it
        // recovers from the fault at SYNC 60 (fault, reset, shutdown, switch on), then not.
        let flagged: Vec<usize> = (0..150).filter(|&k| fb[k].axis_fault[0] & 0b010 != 0).collect();
        assert_eq!(flagged, vec![0, 1, 60, 61, 62, 63]);
        assert_eq!(fb[149].axis_fault[0], 0);
        let r = b.report();
        assert!(r.contains("device 2: 0 wrong CRC, 0 no reply, 0 late, 0 short, 1 status errors, 1 EMCY"), "{r}");
        drop(b);
        // The log: node 2's controlwords walk the CiA 402 states from "switch on disabled"
        // twice (bring-up, then after the fault reset).
        let text = std::fs::read_to_string(&log).unwrap();
        let mut cws = Vec::new();
        for l in text.lines().filter(|l| l.contains(" can0 202#") && l.ends_with(" T")) {
            let data = l.split('#').nth(1).unwrap().split(' ').next().unwrap();
            let cw = u16::from_str_radix(&format!("{}{}", &data[2..4], &data[0..2]), 16).unwrap();
            if cws.last() != Some(&cw) {
                cws.push(cw);
            }
        }
        assert_eq!(cws, vec![0x06, 0x07, 0x0F, 0x80, 0x06, 0x07, 0x0F], "{cws:04x?}");
        assert!(text.lines().any(|l| l.contains(" can0 082#1023")), "the EMCY is in the log");
    }

    #[test]
    fn a_drive_whose_heartbeat_stops_is_lost_and_named() {
        let mut hw = hardware("revolute-canopen");
        hw.buses[1].faults = vec![Fault { device: 4, kind: FaultKind::HeartbeatLoss, after: 50, count: 0 }];
        let mut b = open(hw).unwrap();
        let (k, e) = walk(&mut b, 400).unwrap_err();
        assert!(e.safe_hold && e.device == 4 && e.bus == 2, "{e}");
        assert!(e.message.contains("drive 4 on bus `can1` lost: no heartbeat"), "{e}");
        // Heartbeats every 100 ms (50 cycles), lost after 300 ms (150 cycles) without one.
        assert!((150..=260).contains(&k), "lost at cycle {k}");
    }

    #[test]
    fn a_silent_mit_motor_ends_in_safe_hold() {
        let mut hw = hardware("revolute-mit");
        hw.buses[0].faults = vec![Fault { device: 3, kind: FaultKind::DropReply, after: 30, count: 0 }];
        let mut b = open(hw).unwrap();
        let (_, e) = walk(&mut b, 100).unwrap_err();
        assert!(e.message.contains("motor 3 on bus `can0`: 5 failed cycles in a row"), "{e}");
    }

    #[test]
    fn a_candump_log_replays_to_the_same_feedback() {
        let dir = wavecrab_testkit::scratch();
        let mut hw = hardware("revolute-mit");
        let logs = [tmp(&dir, "mit0.log"), tmp(&dir, "mit1.log")];
        for (b, l) in hw.buses.iter_mut().zip(&logs) {
            let Link::Mit { can, .. } = &mut b.link else { panic!() };
            can.log = Some(l.clone());
        }
        let mut b = open(hw).unwrap();
        let first = walk(&mut b, 120).unwrap();
        drop(b);
        let mut hw = hardware("revolute-mit");
        for (b, l) in hw.buses.iter_mut().zip(&logs) {
            b.emulate = false;
            let Link::Mit { can, .. } = &mut b.link else { panic!() };
            can.replay = Some(l.clone());
        }
        let mut b = open(hw).unwrap();
        let again = walk(&mut b, 120).unwrap();
        for (x, y) in first.iter().zip(&again) {
            assert_eq!(x.foot_mm, y.foot_mm);
            assert_eq!(x.contact_force_n, y.contact_force_n);
        }
        // A backend that sends past the end of the log: the bus fails, naming the line.
        let e = walk(&mut b, 1).unwrap_err().1;
        assert!(e.safe_hold && e.device == 0, "{e}");
        assert!(e.message.starts_with("safe hold: bus `can0`: the CAN interface failed: replay ended at line"), "{e}");
    }

    #[test]
    fn targets_beyond_a_joint_limit_are_refused_before_any_frame() {
        let b = open(hardware("revolute-canopen")).unwrap();
        let start = wavecrab_gait::engine::initial_pose(scenario().params);
        assert!(b.check_target(0, start[0]).is_ok());
        let e = b.check_target(0, start[0] + Vec3::new(0.0, 0.0, -400.0)).unwrap_err();
        assert!(e.to_string().contains("the leg reaches 0.0 to 680.0 mm"), "{e}");
        assert!(b.check_target(0, Vec3::new(f64::NAN, 0.0, -400.0)).is_err());
    }
}
