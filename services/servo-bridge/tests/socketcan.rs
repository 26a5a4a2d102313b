//! The CiA 402 backend on a real SocketCAN interface, `vcan0`, with emulated drives on its
//! far end. Where the kernel has no vcan module (or vcan0 is not up) the test cannot run: it
//! is then listed as ignored, with the reason in its name, so the summary never reads as if
//! it had passed.

use std::cell::RefCell;
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use libtest_mimic::{Arguments, Failed, Trial};
use wavecrab_emulator::{Actuator, Cia402Drive, Mechanism};
use wavecrab_gait::Vec3;
use wavecrab_messages::Feedback;
use wavecrab_servo::can::SocketCan;
use wavecrab_servo::hardware::{Hardware, Link};
use wavecrab_servo_bridge::backend::{Backend, Fake, FakeSensor};
use wavecrab_servo_bridge::hw::HardwareBackend;
use wavecrab_sim::Scenario;

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").join(p)
}

fn main() {
    let args = Arguments::from_args();
    const NAME: &str = "socketcan_on_vcan0";
    let trial = match SocketCan::open("vcan0") {
        Ok(sock) => Trial::test(NAME, move || walk_on_vcan0(sock)),
        Err(e) => Trial::test(
            format!("{NAME} -- NOT RUN: no vcan0 interface here ({e}): the kernel has no vcan module or the interface is not up"),
            || Ok(()),
        )
        .with_ignored_flag(true),
    };
    libtest_mimic::run(&args, vec![trial]).exit();
}

fn walk_on_vcan0(sock: SocketCan) -> Result<(), Failed> {
    // Emulated drives on the far end of vcan0, in a thread of their own.
    let stop = Arc::new(AtomicBool::new(false));
    let st = stop.clone();
    let server = std::thread::spawn(move || {
        let mut sock = sock;
        let mech: Rc<RefCell<dyn Mechanism>> = Rc::new(RefCell::new(wavecrab_emulator::Ideal::new(&[[0.0; 3]; 4])));
        let mut devices: Vec<Box<dyn wavecrab_servo::can::CanDevice>> = (0..3)
            .map(|axis| {
                let actuator = Actuator { leg: 0, axis, mech: mech.clone() };
                Box::new(Cia402Drive::new(axis as u8 + 1, actuator, 0.002, Vec::new())) as Box<_>
            })
            .collect();
        wavecrab_emulator::serve_can(&mut sock, &mut devices, &st).unwrap();
    });
    let src = std::fs::read_to_string(repo("deploy/hardware/revolute-canopen.toml")).unwrap();
    let mut hw = Hardware::from_toml_str(&src, "revolute-canopen.toml", Path::new(".")).unwrap();
    hw.legs.truncate(1);
    hw.buses.truncate(1);
    let Link::Canopen { can, .. } = &mut hw.buses[0].link else {
        return Err("revolute-canopen.toml: the first bus is not CANopen".into());
    };
    can.interface = "vcan0".into();
    let s = Scenario::load(&repo("scenarios/o-type.toml")).unwrap();
    let start = wavecrab_gait::engine::initial_pose(s.params);
    let mut b = HardwareBackend::open(hw, || Fake::new(&s, FakeSensor::CLEAN), &start[..1])?;
    let home = b.measured_feet().unwrap()[0];
    let target = home + Vec3::new(5.0, 0.0, 10.0);
    let mut fb = Feedback::default();
    for k in 0..20 {
        b.cycle(k as f64 * 0.002, 0.002, &[target], &mut fb).map_err(|e| e.to_string())?;
    }
    stop.store(true, Ordering::Relaxed);
    server.join().map_err(|_| "the emulated drives' thread panicked")?;
    let got: Vec3 = fb.foot_mm[0].into();
    if (got - target).norm() >= 0.01 {
        return Err(format!("the foot is at {got}, not at its target {target}").into());
    }
    Ok(())
}
