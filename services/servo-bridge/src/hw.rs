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
use std::io::{Read, Write};
use std::rc::Rc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use serialport::SerialPort;
use wavecrab_gait::Vec3;
use wavecrab_messages::{Feedback, PointMm, MAX_LEGS};
use wavecrab_servo::can::{CanTransport, Frame, Logged, MemoryBus, Replay, SocketCan};
use wavecrab_servo::canopen::{self, DriveState, SdoReply};
use wavecrab_servo::dynamixel::{self, addr, Packet, PacketError, Parser, Received};
use wavecrab_servo::emulator::{Cia402Drive, DynamixelBus, EmuServo, Mechanism, MitMotor};
use wavecrab_servo::hardware::{Bus, CanLink, Hardware, LegHw, Link};
use wavecrab_servo::kinematics::AXES;
use wavecrab_servo::mit;

use crate::backend::{Backend, BackendError, Fake};

/// Counters of one device.
#[derive(Debug, Default, Clone, Copy)]
pub struct DeviceStats {
    /// Replies with a wrong CRC.
    pub bad_crc: u64,
    /// Replies that did not come in time.
    pub no_reply: u64,
    /// Replies that came a cycle late.
    pub late: u64,
    /// Frames cut short.
    pub short: u64,
    /// Status packets with an error, or drives reporting a fault.
    pub status_errors: u64,
    /// EMCY messages (CANopen).
    pub emcy: u64,
    /// Cycles failed in a row.
    pub in_a_row: u32,
    /// The last EMCY code (CANopen).
    pub last_emcy: u16,
}

impl DeviceStats {
    fn errors(&self) -> u64 {
        self.bad_crc + self.no_reply + self.late + self.short + self.status_errors
    }
}

/// Where each actuator of a bus sits.
#[derive(Debug, Clone, Copy)]
struct Slot {
    id: u8,
    leg: usize,
    axis: usize,
}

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

/// Shortest answer timeout of an emulated bus.
const EMULATED_TIMEOUT: Duration = Duration::from_millis(100);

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

/// A Dynamixel bus.
struct DxlBus {
    name: String,
    port: serialport::TTYPort,
    slots: Vec<Slot>,
    ids: Vec<u8>,
    goals: Vec<i32>,
    got: Vec<bool>,
    stats: Vec<DeviceStats>,
    pkt: Packet,
    parser: Parser,
    rx: Received,
    inbuf: [u8; 512],
    in_pos: usize,
    in_len: usize,
    /// The last cycle had failures: answers may still be on their way.
    unsettled: bool,
    /// What the serial port reported when it failed.
    link_error: Option<String>,
    timeout: Duration,
    max_failures: u32,
    emulator: Option<(Arc<AtomicBool>, std::thread::JoinHandle<()>)>,
}

/// A CAN bus (CiA 402 drives or MIT motors).
struct CanBus {
    name: String,
    t: Box<dyn CanTransport>,
    slots: Vec<Slot>,
    stats: Vec<DeviceStats>,
    kind: CanKind,
    timeout: Duration,
    max_failures: u32,
    got: Vec<bool>,
    /// What the interface reported when it failed.
    link_error: Option<String>,
}

enum CanKind {
    Canopen {
        state: Vec<DriveState>,
        /// Cycles since each drive's last heartbeat.
        since_heartbeat: Vec<u32>,
        /// Cycles each drive has not been in "operation enabled".
        not_enabled: Vec<u32>,
        timeout_cycles: u32,
        heartbeat_ms: u16,
    },
    Mit {
        master: u16,
        ranges: mit::Ranges,
        kp: f64,
        kd: f64,
    },
}

enum BusDriver {
    Dxl(Box<DxlBus>),
    Can(Box<CanBus>),
}

/// The hardware backend.
pub struct HardwareBackend {
    hw: Hardware,
    buses: Vec<BusDriver>,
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
}

fn bus_err(bus: &str, msg: impl std::fmt::Display) -> String {
    format!("bus `{bus}`: {msg}")
}

impl HardwareBackend {
    /// Opens every bus of `hw` and brings its devices up (torque on, drives enabled) at their
    /// present positions. `fake` is the simulated robot behind emulated buses.
    pub fn open(hw: Hardware, fake: impl Fn() -> Fake, start: &[Vec3]) -> Result<Self, String> {
        let clock = Arc::new(Clock::default());
        let mut me = Self {
            buses: Vec::new(),
            targets: [[0.0; AXES]; MAX_LEGS],
            present: [[0.0; AXES]; MAX_LEGS],
            load: [[0.0; AXES]; MAX_LEGS],
            fault: [0; MAX_LEGS],
            clock: clock.clone(),
            safe_hold: false,
            ticks: 0,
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
                .flat_map(|(i, l)| {
                    (0..AXES).map(move |a| Slot {
                        id: l.ids[a],
                        leg: i,
                        axis: a,
                    })
                })
                .collect();
            let driver = match &b.link {
                Link::Dynamixel { .. } => {
                    let robot = SimRobot::new(fake(), &hw.legs, start, clock.clone());
                    BusDriver::Dxl(Box::new(DxlBus::open(b, slots, robot)?))
                }
                Link::Canopen { can, .. } | Link::Mit { can, .. } => {
                    let t: Box<dyn CanTransport> = if b.emulate {
                        let robot = can_robot.get_or_insert_with(|| {
                            Rc::new(RefCell::new(SimRobot::new(fake(), &hw.legs, start, clock.clone())))
                        });
                        let mut bus = MemoryBus::new(&can.interface);
                        let period_s = 1.0 / hw.loop_hz;
                        for s in &slots {
                            let m: Rc<RefCell<dyn Mechanism>> = robot.clone();
                            match &b.link {
                                Link::Canopen { .. } => bus.attach(Box::new(Cia402Drive::new(
                                    s.id,
                                    s.leg,
                                    s.axis,
                                    m,
                                    period_s,
                                    b.faults.clone(),
                                ))),
                                Link::Mit { master_id, ranges, .. } => bus.attach(Box::new(MitMotor::new(
                                    s.id,
                                    *master_id,
                                    s.leg,
                                    s.axis,
                                    *ranges,
                                    m,
                                    b.faults.clone(),
                                ))),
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
                    } else {
                        let s = SocketCan::open(&can.interface).map_err(|e| {
                            bus_err(&b.name, format!("cannot open CAN interface {}: {e}", can.interface))
                        })?;
                        wrap_log(s, can)?
                    };
                    BusDriver::Can(Box::new(CanBus::open(b, slots, t, hw.loop_hz)?))
                }
            };
            me.buses.push(driver);
        }
        me.bring_up()?;
        Ok(me)
    }

    fn bring_up(&mut self) -> Result<(), String> {
        for b in &mut self.buses {
            match b {
                BusDriver::Dxl(d) => d.bring_up(&mut self.present)?,
                BusDriver::Can(c) => c.bring_up(&mut self.present)?,
            }
        }
        self.targets = self.present;
        Ok(())
    }

    /// Per-device counters, one line per device with errors (for the log at exit).
    pub fn report(&self) -> String {
        let mut s = String::new();
        for b in &self.buses {
            let (name, slots, stats) = match b {
                BusDriver::Dxl(d) => (&d.name, &d.slots, &d.stats),
                BusDriver::Can(c) => (&c.name, &c.slots, &c.stats),
            };
            for (sl, st) in slots.iter().zip(stats) {
                if st.errors() + st.emcy > 0 {
                    s += &format!(
                        "bus `{name}` device {}: {} wrong CRC, {} no reply, {} late, {} short, {} status errors, {} EMCY\n",
                        sl.id, st.bad_crc, st.no_reply, st.late, st.short, st.status_errors, st.emcy
                    );
                }
            }
            if let BusDriver::Can(c) = b {
                let lost = c.t.log_dropped();
                if lost > 0 {
                    s += &format!(
                        "bus `{name}`: {lost} frames are missing from its candump log (the log writer fell behind or failed)\n"
                    );
                }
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

impl DxlBus {
    fn open(b: &Bus, slots: Vec<Slot>, robot: SimRobot) -> Result<Self, String> {
        let Link::Dynamixel { port, baud, .. } = &b.link else {
            unreachable!()
        };
        // An emulator is a thread a loaded machine may not run for a while: emulated buses
        // wait at least EMULATED_TIMEOUT for an answer.
        let timeout = if b.emulate {
            Duration::from_secs_f64(b.timeout_s).max(EMULATED_TIMEOUT)
        } else {
            Duration::from_secs_f64(b.timeout_s)
        };
        let (p, emulator) = if b.emulate {
            let (master, mut slave) =
                serialport::TTYPort::pair().map_err(|e| bus_err(&b.name, format!("cannot open a pty pair: {e}")))?;
            slave.set_timeout(timeout).map_err(|e| bus_err(&b.name, e))?;
            let servos = slots.iter().map(|s| EmuServo::new(s.id, s.leg, s.axis)).collect();
            let bus = DynamixelBus::new(servos, Box::new(robot), b.faults.clone());
            let stop = Arc::new(AtomicBool::new(false));
            let st = stop.clone();
            let mut master = master;
            master
                .set_timeout(Duration::from_millis(50))
                .map_err(|e| bus_err(&b.name, e))?;
            let h = std::thread::Builder::new()
                .name("dxl-emulator".into())
                .spawn(move || bus.serve(master, st))
                .map_err(|e| bus_err(&b.name, e))?;
            (slave, Some((stop, h)))
        } else {
            let p = serialport::new(port, *baud)
                .timeout(timeout)
                .open_native()
                .map_err(|e| bus_err(&b.name, format!("cannot open {port}: {e}")))?;
            (p, None)
        };
        let n = slots.len();
        Ok(Self {
            name: b.name.clone(),
            port: p,
            ids: slots.iter().map(|s| s.id).collect(),
            goals: vec![0; n],
            got: vec![false; n],
            stats: vec![DeviceStats::default(); n],
            slots,
            pkt: Packet::default(),
            parser: Parser::default(),
            rx: Received::default(),
            inbuf: [0; 512],
            in_pos: 0,
            in_len: 0,
            unsettled: false,
            link_error: None,
            timeout,
            max_failures: b.max_failures,
            emulator,
        })
    }

    fn send(&mut self) -> std::io::Result<()> {
        self.port.write_all(self.pkt.bytes())
    }

    /// Waits until bytes can be read or `deadline` passes (a timed-out read of the serial
    /// port would build an error message: allocate).
    fn readable_before(&self, deadline: Instant) -> bool {
        use std::os::fd::AsRawFd;
        let left = deadline.saturating_duration_since(Instant::now());
        let mut fd = libc::pollfd {
            fd: self.port.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        let ms = left.as_micros().div_ceil(1000).min(i32::MAX as u128) as i32;
        // SAFETY: one valid pollfd for the port's open descriptor, for the call only.
        let n = unsafe { libc::poll(&mut fd, 1, ms) };
        n > 0 && fd.revents & libc::POLLIN != 0
    }

    /// The next byte from the port, waiting until `deadline` for one. Bytes read past a
    /// packet stay for the next reader (a late answer is counted, never dropped unseen).
    fn next_byte(&mut self, deadline: Instant) -> Option<u8> {
        if self.in_pos == self.in_len {
            if !self.readable_before(deadline) {
                return None;
            }
            match self.port.read(&mut self.inbuf) {
                Ok(n) if n > 0 => {
                    self.in_len = n;
                    self.in_pos = 0;
                }
                _ => return None,
            }
        }
        let b = self.inbuf[self.in_pos];
        self.in_pos += 1;
        Some(b)
    }

    /// Counts a status packet no one waits for (a late answer).
    fn count_late(&mut self) {
        if let Some(k) = self.ids.iter().position(|&i| i == self.rx.id) {
            self.stats[k].late += 1;
        }
    }

    /// One instruction to one servo and its status packet.
    fn transact(&mut self, id: u8) -> Result<(), String> {
        self.parser.reset();
        self.send().map_err(|e| bus_err(&self.name, e))?;
        let deadline = Instant::now() + self.timeout * 4;
        while let Some(b) = self.next_byte(deadline) {
            match self.parser.push(b, &mut self.rx) {
                Some(Ok(())) if self.rx.id == id => {
                    return match self.rx.error() & dynamixel::status_error::NUMBER {
                        0 => Ok(()),
                        e => Err(bus_err(&self.name, format!("servo {id} answers with error {e}"))),
                    }
                }
                Some(Err(e)) => return Err(bus_err(&self.name, format!("servo {id}: {e}"))),
                _ => {}
            }
        }
        Err(bus_err(&self.name, format!("servo {id} does not answer")))
    }

    fn bring_up(&mut self, present: &mut [[f64; AXES]; MAX_LEGS]) -> Result<(), String> {
        let slots = self.slots.clone();
        for s in &slots {
            self.pkt.ping(s.id);
            self.transact(s.id)?;
            self.pkt.write(s.id, addr::TORQUE_ENABLE, &[0]).expect("fits");
            self.transact(s.id)?;
            self.pkt
                .write(s.id, addr::OPERATING_MODE, &[addr::MODE_EXTENDED_POSITION])
                .expect("fits");
            self.transact(s.id)?;
            self.pkt.write(s.id, addr::RETURN_DELAY_TIME, &[0]).expect("fits");
            self.transact(s.id)?;
            self.pkt.read(s.id, addr::PRESENT_POSITION, 4);
            self.transact(s.id)?;
            let d = self.rx.data();
            if d.len() != 4 {
                return Err(bus_err(&self.name, format!("servo {}: short present position", s.id)));
            }
            let p = i32::from_le_bytes([d[0], d[1], d[2], d[3]]);
            present[s.leg][s.axis] = p as f64;
            // Hold where it is, then torque on.
            self.pkt
                .write(s.id, addr::GOAL_POSITION, &p.to_le_bytes())
                .expect("fits");
            self.transact(s.id)?;
            self.pkt.write(s.id, addr::TORQUE_ENABLE, &[1]).expect("fits");
            self.transact(s.id)?;
        }
        Ok(())
    }

    /// Reads any stale bytes (late answers of the last cycle) and counts them. After a
    /// cycle with failures, answers may still be on their way (a servo that answers late
    /// delays the ones after it): it waits until the bus has been quiet for a timeout, so
    /// that a late answer is never taken for this cycle's.
    fn drain(&mut self) {
        self.parser.reset();
        let quiet = if self.unsettled { self.timeout } else { Duration::ZERO };
        while let Some(b) = self.next_byte(Instant::now() + quiet) {
            if let Some(Ok(())) = self.parser.push(b, &mut self.rx) {
                self.count_late();
            }
        }
        self.unsettled = false;
        self.parser.reset();
    }

    fn store(&mut self, k: usize, present: &mut [[f64; AXES]; MAX_LEGS], load: &mut [[f64; AXES]; MAX_LEGS]) -> bool {
        let d = self.rx.data();
        if self.rx.error() != 0 || d.len() != wavecrab_servo::budget::DYNAMIXEL_READ_LEN {
            self.stats[k].status_errors += 1;
            return false;
        }
        let s = self.slots[k];
        load[s.leg][s.axis] = i16::from_le_bytes([d[0], d[1]]) as f64;
        present[s.leg][s.axis] = i32::from_le_bytes([d[6], d[7], d[8], d[9]]) as f64;
        true
    }

    /// One cycle: sync write of the goals, sync read of the present state.
    fn cycle(
        &mut self,
        targets: &[[f64; AXES]; MAX_LEGS],
        present: &mut [[f64; AXES]; MAX_LEGS],
        load: &mut [[f64; AXES]; MAX_LEGS],
    ) -> Result<(), Failure> {
        self.drain();
        for (k, s) in self.slots.iter().enumerate() {
            self.goals[k] = targets[s.leg][s.axis].round() as i32;
        }
        self.pkt
            .sync_write_i32(addr::GOAL_POSITION, &self.ids, &self.goals)
            .expect("fits");
        if let Err(e) = self.send() {
            self.link_error = Some(format!("the serial port refused a write: {e}"));
            return Err(Failure::Link);
        }
        self.pkt
            .sync_read(
                addr::PRESENT_CURRENT,
                wavecrab_servo::budget::DYNAMIXEL_READ_LEN as u16,
                &self.ids,
            )
            .expect("fits");
        if let Err(e) = self.send() {
            self.link_error = Some(format!("the serial port refused a write: {e}"));
            return Err(Failure::Link);
        }
        self.got.iter_mut().for_each(|g| *g = false);
        let mut next = 0;
        let deadline = Instant::now() + self.timeout;
        while next < self.ids.len() {
            let Some(b) = self.next_byte(deadline) else {
                break;
            };
            match self.parser.push(b, &mut self.rx) {
                None => {}
                Some(Ok(())) => match self.ids[next..].iter().position(|&i| i == self.rx.id) {
                    Some(off) => {
                        // Servos answer in order: the ones skipped did not answer.
                        for k in next..next + off {
                            self.stats[k].no_reply += 1;
                        }
                        let k = next + off;
                        self.got[k] = self.store(k, present, load);
                        next = k + 1;
                    }
                    None => self.count_late(),
                },
                // A reply that did not check out belongs to the servo next in order.
                Some(Err(PacketError::BadCrc)) => {
                    self.stats[next].bad_crc += 1;
                    next += 1;
                }
                Some(Err(_)) => {
                    self.stats[next].short += 1;
                    next += 1;
                }
            }
        }
        if next < self.ids.len() {
            if self.parser.in_packet() {
                self.stats[next].short += 1;
                next += 1;
            }
            for k in next..self.ids.len() {
                self.stats[k].no_reply += 1;
            }
        }
        self.parser.reset();
        // One retry, by a read of its own, for each servo that failed.
        for k in 0..self.ids.len() {
            if self.got[k] {
                self.stats[k].in_a_row = 0;
                continue;
            }
            self.unsettled = true;
            let id = self.ids[k];
            self.pkt.read(
                id,
                addr::PRESENT_CURRENT,
                wavecrab_servo::budget::DYNAMIXEL_READ_LEN as u16,
            );
            let ok = self.send().is_ok() && self.read_one(id, k, present, load);
            if ok {
                self.stats[k].in_a_row = 0;
            } else {
                self.stats[k].in_a_row += 1;
                if self.stats[k].in_a_row >= self.max_failures {
                    return Err(Failure::InARow(k));
                }
            }
        }
        Ok(())
    }

    fn read_one(
        &mut self,
        id: u8,
        k: usize,
        present: &mut [[f64; AXES]; MAX_LEGS],
        load: &mut [[f64; AXES]; MAX_LEGS],
    ) -> bool {
        let deadline = Instant::now() + self.timeout;
        self.parser.reset();
        while let Some(b) = self.next_byte(deadline) {
            match self.parser.push(b, &mut self.rx) {
                Some(Ok(())) if self.rx.id == id => {
                    self.parser.reset();
                    return self.store(k, present, load);
                }
                Some(Ok(())) => self.count_late(),
                Some(Err(PacketError::BadCrc)) => {
                    self.stats[k].bad_crc += 1;
                    self.parser.reset();
                    return false;
                }
                Some(Err(_)) => {
                    self.stats[k].short += 1;
                    self.parser.reset();
                    return false;
                }
                None => {}
            }
        }
        self.stats[k].no_reply += 1;
        self.parser.reset();
        false
    }
}

impl Drop for DxlBus {
    fn drop(&mut self) {
        if let Some((stop, h)) = self.emulator.take() {
            stop.store(true, Ordering::Relaxed);
            let _ = h.join();
        }
    }
}

impl CanBus {
    fn open(b: &Bus, slots: Vec<Slot>, t: Box<dyn CanTransport>, loop_hz: f64) -> Result<Self, String> {
        let n = slots.len();
        let kind = match &b.link {
            Link::Canopen {
                heartbeat_timeout_ms,
                heartbeat_ms,
                ..
            } => CanKind::Canopen {
                heartbeat_ms: *heartbeat_ms,
                state: vec![DriveState::NotReadyToSwitchOn; n],
                since_heartbeat: vec![0; n],
                not_enabled: vec![0; n],
                timeout_cycles: ((*heartbeat_timeout_ms as f64 * 1e-3 * loop_hz).ceil() as u32).max(2),
            },
            Link::Mit {
                master_id,
                ranges,
                kp,
                kd,
                ..
            } => CanKind::Mit {
                master: *master_id,
                ranges: *ranges,
                kp: *kp,
                kd: *kd,
            },
            Link::Dynamixel { .. } => unreachable!(),
        };
        Ok(Self {
            name: b.name.clone(),
            t,
            stats: vec![DeviceStats::default(); n],
            got: vec![false; n],
            slots,
            kind,
            timeout: Duration::from_secs_f64(b.timeout_s),
            max_failures: b.max_failures,
            link_error: None,
        })
    }

    /// Keeps the transport's error for the safe-hold message (allocates once, on the
    /// failure that ends the walk).
    fn link_failed(&mut self, e: wavecrab_servo::can::TransportError) -> Failure {
        if self.link_error.is_none() {
            self.link_error = Some(format!("the CAN interface failed: {e}"));
        }
        Failure::Link
    }

    fn sdo(&mut self, node: u8, f: Frame) -> Result<SdoReply, String> {
        self.t.send(&f).map_err(|e| bus_err(&self.name, e))?;
        let deadline = Instant::now() + self.timeout * 10;
        while Instant::now() < deadline {
            if let Some(g) = self.t.recv(self.timeout).map_err(|e| bus_err(&self.name, e))? {
                if let Some(r) = canopen::parse_sdo(node, &g) {
                    return match r {
                        SdoReply::Abort { index, sub, code } => Err(bus_err(
                            &self.name,
                            format!("drive {node} refused SDO {index:#06x}:{sub}: abort code {code:#010x}"),
                        )),
                        r => Ok(r),
                    };
                }
            }
        }
        Err(bus_err(&self.name, format!("drive {node} does not answer SDO")))
    }

    fn bring_up(&mut self, present: &mut [[f64; AXES]; MAX_LEGS]) -> Result<(), String> {
        let slots = self.slots.clone();
        match &self.kind {
            CanKind::Canopen { .. } => {
                let CanKind::Canopen { heartbeat_ms: hb, .. } = self.kind else {
                    unreachable!()
                };
                self.t
                    .send(&canopen::nmt(canopen::nmt::PRE_OPERATIONAL, 0))
                    .map_err(|e| bus_err(&self.name, e))?;
                for s in &slots {
                    for (i, sub, v, n) in canopen::bring_up_writes(s.id, hb) {
                        self.sdo(s.id, canopen::sdo_write(s.id, i, sub, v, n))?;
                    }
                    match self.sdo(s.id, canopen::sdo_read(s.id, canopen::od::POSITION_ACTUAL, 0))? {
                        SdoReply::Read { value, .. } => present[s.leg][s.axis] = value as i32 as f64,
                        _ => return Err(bus_err(&self.name, format!("drive {}: no position", s.id))),
                    }
                }
                for s in &slots {
                    self.t
                        .send(&canopen::nmt(canopen::nmt::START, s.id))
                        .map_err(|e| bus_err(&self.name, e))?;
                }
            }
            CanKind::Mit { master, ranges, .. } => {
                let (master, ranges) = (*master, *ranges);
                for s in &slots {
                    self.t
                        .send(&mit::enter_motor_mode(s.id))
                        .map_err(|e| bus_err(&self.name, e))?;
                    let deadline = Instant::now() + self.timeout * 10;
                    let mut found = false;
                    while !found && Instant::now() < deadline {
                        match self.t.recv(self.timeout).map_err(|e| bus_err(&self.name, e))? {
                            Some(f) => {
                                if let Some(r) = mit::parse_reply(master, &f, &ranges) {
                                    if r.motor == s.id {
                                        present[s.leg][s.axis] = r.p_rad;
                                        found = true;
                                    }
                                }
                            }
                            None => break,
                        }
                    }
                    if !found {
                        return Err(bus_err(&self.name, format!("motor {} does not answer", s.id)));
                    }
                }
            }
        }
        Ok(())
    }

    /// Handles one received frame outside the expected replies (heartbeat, EMCY, late).
    fn other(&mut self, f: &Frame) {
        let CanKind::Canopen { since_heartbeat, .. } = &mut self.kind else {
            return;
        };
        if (0x701..=0x77F).contains(&f.id) {
            if let Some(k) = self.slots.iter().position(|s| s.id as u16 == f.id - 0x700) {
                since_heartbeat[k] = 0;
            }
        } else if let Some(e) = canopen::parse_emcy(f) {
            if let Some(k) = self.slots.iter().position(|s| s.id == e.node) {
                self.stats[k].emcy += 1;
                self.stats[k].last_emcy = e.code;
            }
        } else if (0x181..=0x1FF).contains(&f.id) {
            if let Some(k) = self.slots.iter().position(|s| s.id as u16 == f.id - 0x180) {
                self.stats[k].late += 1;
            }
        }
    }

    /// First phase of a cycle: the targets (RPDOs, or MIT commands and their replies).
    fn command(
        &mut self,
        targets: &[[f64; AXES]; MAX_LEGS],
        present: &mut [[f64; AXES]; MAX_LEGS],
        load: &mut [[f64; AXES]; MAX_LEGS],
    ) -> Result<(), Failure> {
        // Stale frames first.
        while let Some(f) = self.t.recv(Duration::ZERO).map_err(|e| self.link_failed(e))? {
            if let CanKind::Mit { master, ranges, .. } = &self.kind {
                if let Some(r) = mit::parse_reply(*master, &f, ranges) {
                    if let Some(k) = self.slots.iter().position(|s| s.id == r.motor) {
                        self.stats[k].late += 1;
                    }
                    continue;
                }
            }
            self.other(&f);
        }
        self.got.iter_mut().for_each(|g| *g = false);
        match &self.kind {
            CanKind::Canopen { state, .. } => {
                let mut failed = None;
                for (k, s) in self.slots.iter().enumerate() {
                    let (cw, target) = if state[k] == DriveState::OperationEnabled {
                        (canopen::controlword::ENABLE_OPERATION, targets[s.leg][s.axis])
                    } else {
                        // Not enabled: step it towards "operation enabled" with the target
                        // where the drive is, so enabling does not jump.
                        (state[k].towards_enabled(), present[s.leg][s.axis])
                    };
                    if let Err(e) = self.t.send(&canopen::rpdo1(s.id, cw, target.round() as i32)) {
                        failed = Some(e);
                        break;
                    }
                }
                if let Some(e) = failed {
                    return Err(self.link_failed(e));
                }
            }
            CanKind::Mit { master, ranges, kp, kd } => {
                let (master, ranges, kp, kd) = (*master, *ranges, *kp, *kd);
                for k in 0..self.slots.len() {
                    let s = self.slots[k];
                    let c = mit::Command {
                        p_rad: targets[s.leg][s.axis],
                        v_rad_s: 0.0,
                        kp,
                        kd,
                        t_ff: 0.0,
                    };
                    self.t
                        .send(&mit::command(s.id, &c, &ranges))
                        .map_err(|e| self.link_failed(e))?;
                }
                let deadline = Instant::now() + self.timeout;
                let mut left = self.slots.len();
                while left > 0 {
                    let wait = deadline.saturating_duration_since(Instant::now());
                    let Some(f) = self.t.recv(wait).map_err(|e| self.link_failed(e))? else {
                        break;
                    };
                    if let Some(r) = mit::parse_reply(master, &f, &ranges) {
                        if let Some(k) = self.slots.iter().position(|s| s.id == r.motor) {
                            if !self.got[k] {
                                let s = self.slots[k];
                                present[s.leg][s.axis] = r.p_rad;
                                load[s.leg][s.axis] = r.current;
                                self.got[k] = true;
                                left -= 1;
                            }
                        }
                    }
                }
            }
        }
        Ok(())
    }

    /// Second phase: SYNC and the TPDOs (CANopen); then the failure accounting.
    fn collect(
        &mut self,
        present: &mut [[f64; AXES]; MAX_LEGS],
        load: &mut [[f64; AXES]; MAX_LEGS],
        fault: &mut [u32; MAX_LEGS],
    ) -> Result<(), Failure> {
        if let CanKind::Canopen { .. } = self.kind {
            self.t.send(&canopen::sync()).map_err(|e| self.link_failed(e))?;
            let deadline = Instant::now() + self.timeout;
            let mut left = self.slots.len();
            while left > 0 {
                let wait = deadline.saturating_duration_since(Instant::now());
                let f = match self.t.recv(wait) {
                    Ok(Some(f)) => f,
                    Ok(None) => break,
                    Err(e) => return Err(self.link_failed(e)),
                };
                let k = if (0x181..=0x1FF).contains(&f.id) {
                    self.slots.iter().position(|s| s.id as u16 == f.id - 0x180)
                } else {
                    None
                };
                match k.and_then(|k| canopen::parse_tpdo1(self.slots[k].id, &f).map(|t| (k, t))) {
                    Some((k, t)) if !self.got[k] => {
                        let s = self.slots[k];
                        present[s.leg][s.axis] = t.position as f64;
                        load[s.leg][s.axis] = t.torque as f64;
                        if let CanKind::Canopen { state, .. } = &mut self.kind {
                            state[k] = DriveState::from_statusword(t.statusword);
                        }
                        self.got[k] = true;
                        left -= 1;
                    }
                    _ => self.other(&f),
                }
            }
        }
        for k in 0..self.slots.len() {
            let s = self.slots[k];
            let mut failed = !self.got[k];
            if failed {
                self.stats[k].no_reply += 1;
            }
            if let CanKind::Canopen {
                state,
                since_heartbeat,
                not_enabled,
                timeout_cycles,
                ..
            } = &mut self.kind
            {
                since_heartbeat[k] = since_heartbeat[k].saturating_add(1);
                if since_heartbeat[k] > *timeout_cycles {
                    return Err(Failure::Lost(k));
                }
                if state[k] == DriveState::OperationEnabled {
                    not_enabled[k] = 0;
                    fault[s.leg] &= !(1 << s.axis);
                } else {
                    if matches!(state[k], DriveState::Fault | DriveState::FaultReactionActive) && not_enabled[k] == 0 {
                        self.stats[k].status_errors += 1;
                    }
                    not_enabled[k] += 1;
                    fault[s.leg] |= 1 << s.axis;
                    // Bring-up and a fault reset take a few cycles; longer is a failure.
                    failed |= not_enabled[k] > 8;
                }
            }
            if failed {
                self.stats[k].in_a_row += 1;
                if self.stats[k].in_a_row >= self.max_failures {
                    return Err(Failure::InARow(k));
                }
            } else {
                self.stats[k].in_a_row = 0;
            }
        }
        Ok(())
    }
}

/// Why a bus puts the bridge into safe hold.
#[derive(Debug, Clone, Copy)]
enum Failure {
    /// The device at this index failed `max-failures` cycles in a row.
    InARow(usize),
    /// The drive at this index sent no heartbeat for `heartbeat-timeout-ms`.
    Lost(usize),
    /// The serial port or CAN interface itself failed (its error is kept on the bus).
    Link,
}

impl Backend for HardwareBackend {
    fn name(&self) -> &'static str {
        "hardware"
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
        for (k, b) in self.buses.iter_mut().enumerate() {
            let r = match b {
                BusDriver::Dxl(d) => d.cycle(&self.targets, &mut self.present, &mut self.load),
                BusDriver::Can(c) => c.command(&self.targets, &mut self.present, &mut self.load),
            };
            if let (Err(f), None) = (r, &first_err) {
                first_err = Some((k, f));
            }
        }
        // CANopen: every bus's targets are out before any SYNC.
        for (k, b) in self.buses.iter_mut().enumerate() {
            if let BusDriver::Can(c) = b {
                if let (Err(f), None) = (
                    c.collect(&mut self.present, &mut self.load, &mut self.fault),
                    &first_err,
                ) {
                    first_err = Some((k, f));
                }
            }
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
                let (name, slots, stats, link_error) = match &self.buses[bus] {
                    BusDriver::Dxl(d) => (&d.name, &d.slots, &d.stats, &d.link_error),
                    BusDriver::Can(c) => (&c.name, &c.slots, &c.stats, &c.link_error),
                };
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
                            let e = canopen::Emcy {
                                node: id,
                                code: st.last_emcy,
                                register: 0,
                                vendor: [0; 5],
                            };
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
                    Failure::Link => (
                        0,
                        format!(
                            "safe hold: bus `{name}`: {}",
                            link_error.as_deref().unwrap_or("the interface failed")
                        ),
                    ),
                };
                Err(BackendError {
                    message: msg,
                    safe_hold: true,
                    bus: bus as u8 + 1,
                    device: u16::from(id),
                })
            }
            _ => Ok(()),
        }
    }

    fn bus_errors(&self) -> u64 {
        self.buses
            .iter()
            .map(|b| match b {
                BusDriver::Dxl(d) => d.stats.iter().map(DeviceStats::errors).sum::<u64>(),
                BusDriver::Can(c) => c.stats.iter().map(DeviceStats::errors).sum::<u64>(),
            })
            .sum()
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
    use wavecrab_servo::emulator::{Fault, FaultKind};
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

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("wavecrab-hw-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let p = d.join(name);
        let _ = std::fs::remove_file(&p);
        p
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
            b.cycle(k as f64 * 0.002, 0.002, &targets, &mut fb)
                .map_err(|e| (k, e))?;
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
                assert!(
                    (feet[i] - start[i]).norm() < tol,
                    "{name} leg {}: {} vs {}",
                    i + 1,
                    feet[i],
                    start[i]
                );
            }
            let fb = walk(&mut b, 200).unwrap();
            // Target x of cycle 199 is 2 sin(3.98) = -1.49 mm off the start; the MIT motors
            // answer each command with the position before it (one cycle behind).
            let want = start[0].x + 2.0 * (199.0f64 * 0.02).sin();
            let lag = if name == "revolute-mit" { 0.3 } else { 0.01 };
            assert!(
                (foot_x(&fb[199], 0) - want).abs() < lag,
                "{name}: {} vs {want}",
                foot_x(&fb[199], 0)
            );
            assert_eq!(b.bus_errors(), 0, "{name}: {}", b.report());
            assert!(
                (fb[199].contact_force_n[0] - 100.0).abs() < 1.0,
                "{name}: the stance is loaded"
            );
        }
    }

    #[test]
    fn dynamixel_reply_faults_are_counted_and_past_the_limit_end_in_safe_hold() {
        let mut hw = hardware("rimho-dynamixel");
        hw.buses[0].faults = vec![
            Fault {
                device: 5,
                kind: FaultKind::CorruptCrc,
                after: 20,
                count: 3,
            },
            Fault {
                device: 8,
                kind: FaultKind::DropReply,
                after: 40,
                count: 1,
            },
        ];
        let mut b = open(hw).unwrap();
        walk(&mut b, 100).unwrap();
        let r = b.report();
        assert!(r.contains("device 5: 3 wrong CRC, 0 no reply"), "{r}");
        assert!(r.contains("device 8: 0 wrong CRC, 1 no reply"), "{r}");
        assert_eq!(b.bus_errors(), 4);

        let mut hw = hardware("rimho-dynamixel");
        hw.buses[0].faults = vec![Fault {
            device: 5,
            kind: FaultKind::CorruptCrc,
            after: 20,
            count: 0,
        }];
        let mut b = open(hw).unwrap();
        let (k, e) = walk(&mut b, 100).unwrap_err();
        assert!(e.safe_hold && e.device == 5 && e.bus == 1, "{e}");
        assert!(
            e.message.contains("servo 5 on bus `rs485`: 5 failed cycles in a row"),
            "{e}"
        );
        // The bring-up took 7 answers, each cycle then takes one: answer 20 is cycle 13's.
        // A failed cycle fails its retry too; the fifth failed cycle is cycle 17.
        assert_eq!(k, 17, "safe hold at cycle {k}");
    }

    #[test]
    fn a_late_dynamixel_reply_is_counted_as_missed_then_late() {
        // Servo 3 answers its 21st packet 150 ms late (emulated buses wait 100 ms), and the
        // servos after it on the bus answer after it: the sync read misses servos 3 to 12, each
        // retry takes that servo's late answer, and the retries' own answers come in the next
        // cycle and are counted late there.
        let mut hw = hardware("rimho-dynamixel");
        hw.buses[0].faults = vec![Fault {
            device: 3,
            kind: FaultKind::DelayReply(150_000),
            after: 20,
            count: 1,
        }];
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
        let mut hw = hardware("revolute-canopen");
        let log = tmp("can0.log");
        let Link::Canopen { can, .. } = &mut hw.buses[0].link else {
            panic!()
        };
        can.log = Some(log.clone());
        hw.buses[0].faults = vec![Fault {
            device: 2,
            kind: FaultKind::DriveFault(0x2310),
            after: 60,
            count: 1,
        }];
        let mut b = open(hw).unwrap();
        let fb = walk(&mut b, 150).unwrap();
        // Leg 1's hip (axis 2, node 2) is flagged while it is enabled at start and while it
        // recovers from the fault at SYNC 60 (fault, reset, shutdown, switch on), then not.
        let flagged: Vec<usize> = (0..150).filter(|&k| fb[k].axis_fault[0] & 0b010 != 0).collect();
        assert_eq!(flagged, vec![0, 1, 60, 61, 62, 63]);
        assert_eq!(fb[149].axis_fault[0], 0);
        let r = b.report();
        assert!(
            r.contains("device 2: 0 wrong CRC, 0 no reply, 0 late, 0 short, 1 status errors, 1 EMCY"),
            "{r}"
        );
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
        assert!(
            text.lines().any(|l| l.contains(" can0 082#1023")),
            "the EMCY is in the log"
        );
    }

    #[test]
    fn a_drive_whose_heartbeat_stops_is_lost_and_named() {
        let mut hw = hardware("revolute-canopen");
        hw.buses[1].faults = vec![Fault {
            device: 4,
            kind: FaultKind::HeartbeatLoss,
            after: 50,
            count: 0,
        }];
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
        hw.buses[0].faults = vec![Fault {
            device: 3,
            kind: FaultKind::DropReply,
            after: 30,
            count: 0,
        }];
        let mut b = open(hw).unwrap();
        let (_, e) = walk(&mut b, 100).unwrap_err();
        assert!(
            e.message.contains("motor 3 on bus `can0`: 5 failed cycles in a row"),
            "{e}"
        );
    }

    #[test]
    fn a_candump_log_replays_to_the_same_feedback() {
        let mut hw = hardware("revolute-mit");
        let logs = [tmp("mit0.log"), tmp("mit1.log")];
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
        assert!(
            e.message
                .starts_with("safe hold: bus `can0`: the CAN interface failed: replay ended at line"),
            "{e}"
        );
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
