//! # wavecrab-emulator
//!
//! Device emulators for tests, bench runs and `--emulate`, built to the protocol documents: a
//! Dynamixel Protocol 2.0 bus (servos with their control tables) behind a serial port,
//! CiA 402 drives and MIT motors on a CAN bus. Each drives a [`Mechanism`] (what the
//! actuators move: an ideal one here, the simulated robot in the servo bridge) and can
//! inject the faults of [`wavecrab_servo::fault`].

mod cia402;
mod dynamixel;
mod mit;
mod slcan;
#[cfg(test)]
mod tests;

pub use cia402::Cia402Drive;
pub use dynamixel::{DynamixelBus, EmuServo};
pub use mit::MitMotor;
pub use slcan::SlcanAdapter;
pub use wavecrab_servo::fault::{Fault, FaultKind};

use std::cell::RefCell;
use std::rc::Rc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use wavecrab_servo::can::{CanDevice, CanTransport, Outbox, TransportError};

static WIRE_NS: AtomicU64 = AtomicU64::new(0);

/// Monotonic clock, ns (CLOCK_MONOTONIC, the clock of [`take_wire_probe`]).
pub use wavecrab_rt::now_ns as mono_ns;

/// When an emulated device last received its first complete frame since the previous call
/// ([`mono_ns`] time; 0: none): for measuring setpoint-to-wire latency.
pub fn take_wire_probe() -> u64 {
    WIRE_NS.swap(0, Ordering::AcqRel)
}

fn probe() {
    let _ = WIRE_NS.compare_exchange(0, mono_ns(), Ordering::AcqRel, Ordering::Relaxed);
}

/// Serves emulated devices on a real transport (the far end of a SocketCAN interface or of
/// a serial-line adapter's tty) until `stop`.
pub fn serve_can<D: CanDevice>(
    t: &mut dyn CanTransport,
    devices: &mut [D],
    stop: &AtomicBool,
) -> Result<(), TransportError> {
    let mut out = Outbox::default();
    while !stop.load(Ordering::Relaxed) {
        let got = t.recv(Duration::from_millis(2))?;
        if let Some(f) = got {
            out.host_frame();
            for d in devices.iter_mut() {
                d.on_frame(&f, &mut out);
            }
        }
        let now = std::time::Instant::now();
        for d in devices.iter_mut() {
            d.poll(now, &mut out);
        }
        while let Some(g) = out.pop() {
            t.send(&g)?;
        }
    }
    Ok(())
}

/// What the emulated actuators move.
pub trait Mechanism {
    /// Actuator `(leg, axis)` is commanded to `units`.
    fn command(&mut self, leg: usize, axis: usize, units: f64);
    /// One control cycle has been commanded: move (a mechanism with a clock moves only
    /// once per cycle, however many buses call this).
    fn advance(&mut self);
    /// Present value of actuator `(leg, axis)`, units.
    fn actual(&self, leg: usize, axis: usize) -> f64;
    /// Load reading of actuator `(leg, axis)`, in its bus's unit.
    fn load(&self, leg: usize, axis: usize) -> f64;
}

/// The actuator an emulated CAN device moves: axis `axis` of leg `leg` of a mechanism the
/// devices of a robot share.
#[derive(Clone)]
pub struct Actuator {
    /// Leg, from 0.
    pub leg: usize,
    /// Axis of the leg, from 0.
    pub axis: usize,
    /// The mechanism.
    pub mech: Rc<RefCell<dyn Mechanism>>,
}

impl Actuator {
    /// Commands the actuator to `units`.
    fn command(&self, units: f64) {
        self.mech.borrow_mut().command(self.leg, self.axis, units);
    }

    /// One control cycle has been commanded.
    fn advance(&self) {
        self.mech.borrow_mut().advance();
    }

    /// Present value, units.
    fn actual(&self) -> f64 {
        self.mech.borrow().actual(self.leg, self.axis)
    }

    /// Load reading, in the bus's unit.
    fn load(&self) -> f64 {
        self.mech.borrow().load(self.leg, self.axis)
    }
}

/// Actuators that are where they were commanded, with no load.
#[derive(Debug, Default, Clone)]
pub struct Ideal {
    units: Vec<[f64; 3]>,
}

impl Ideal {
    /// `legs` legs starting at `start` units.
    pub fn new(start: &[[f64; 3]]) -> Self {
        Self { units: start.to_vec() }
    }
}

impl Mechanism for Ideal {
    fn command(&mut self, leg: usize, axis: usize, units: f64) {
        self.units[leg][axis] = units;
    }
    fn advance(&mut self) {}
    fn actual(&self, leg: usize, axis: usize) -> f64 {
        self.units[leg][axis]
    }
    fn load(&self, _leg: usize, _axis: usize) -> f64 {
        0.0
    }
}
