//! The emulators against their protocol documents.

use std::cell::RefCell;
use std::rc::Rc;

use wavecrab_servo::can::{CanDevice, Frame, Outbox};
use wavecrab_servo::canopen::{self, nmt, nmt_state, DriveState, SdoReply};
use wavecrab_servo::dynamixel::{addr, Packet, Parser, Received};

use std::time::{Duration, Instant};

use super::*;

#[test]
fn the_dynamixel_bus_answers_a_sync_read_and_follows_a_sync_write() {
    let servos = vec![EmuServo::new(1, 0, 0), EmuServo::new(2, 0, 1)];
    let mut bus = DynamixelBus::new(servos, Box::new(Ideal::new(&[[0.0; 3]])), Vec::new());
    let mut p = Packet::default();
    let (mut out, mut delays) = (Vec::new(), Vec::new());
    bus.feed(p.write(1, addr::TORQUE_ENABLE, &[1]).unwrap().bytes(), &mut out, &mut delays);
    bus.feed(p.write(2, addr::TORQUE_ENABLE, &[1]).unwrap().bytes(), &mut out, &mut delays);
    out.clear();
    bus.feed(p.sync_write_i32(addr::GOAL_POSITION, &[1, 2], &[150, -170]).unwrap().bytes(), &mut out, &mut delays);
    assert!(out.is_empty(), "a sync write has no answer");
    bus.feed(p.sync_read(addr::PRESENT_POSITION, 4, &[1, 2]).unwrap().bytes(), &mut out, &mut delays);
    let mut parser = Parser::default();
    let mut r = Received::default();
    let mut got = Vec::new();
    for &b in &out {
        if let Some(Ok(())) = parser.push(b, &mut r) {
            got.push((r.id, i32::from_le_bytes(r.data().try_into().unwrap())));
        }
    }
    assert_eq!(got, vec![(1, 150), (2, -170)]);
}

#[test]
fn injected_faults_corrupt_and_drop_answers_for_their_count() {
    let servos = vec![EmuServo::new(1, 0, 0), EmuServo::new(2, 0, 1)];
    let faults = vec![
        Fault { device: 1, kind: FaultKind::CorruptCrc, after: 1, count: 1 },
        Fault { device: 2, kind: FaultKind::DropReply, after: 0, count: 2 },
    ];
    let mut bus = DynamixelBus::new(servos, Box::new(Ideal::new(&[[0.0; 3]])), faults);
    let mut p = Packet::default();
    let mut results = Vec::new();
    for _ in 0..3 {
        let (mut out, mut delays) = (Vec::new(), Vec::new());
        bus.feed(p.sync_read(addr::PRESENT_POSITION, 4, &[1, 2]).unwrap().bytes(), &mut out, &mut delays);
        let mut parser = Parser::default();
        let mut r = Received::default();
        let round: Vec<_> = out.iter().filter_map(|&b| parser.push(b, &mut r).map(|x| x.map(|_| r.id))).collect();
        results.push(round);
    }
    use wavecrab_servo::dynamixel::PacketError::BadCrc;
    assert_eq!(results, vec![vec![Ok(1)], vec![Err(BadCrc)], vec![Ok(1), Ok(2)]]);
}

#[test]
fn a_cia_402_drive_comes_up_follows_sync_and_recovers_from_a_fault() {
    let mech: Rc<RefCell<dyn Mechanism>> = Rc::new(RefCell::new(Ideal::new(&[[5.0; 3]])));
    let faults = vec![Fault { device: 3, kind: FaultKind::DriveFault(0x8611), after: 5, count: 1 }];
    let actuator = Actuator { leg: 0, axis: 2, mech: mech.clone() };
    let mut d = Cia402Drive::new(3, actuator, 0.002, faults);
    let mut out = Outbox::default();
    let mut frames = |d: &mut Cia402Drive, f: Frame| {
        d.on_frame(&f, &mut out);
        let mut v = Vec::new();
        while let Some(g) = out.pop() {
            v.push(g);
        }
        v
    };
    assert_eq!(frames(&mut d, canopen::nmt(nmt::PRE_OPERATIONAL, 0)), vec![canopen::heartbeat(3, 0)]);
    for (i, s, v, n) in canopen::bring_up_writes(3, 100) {
        let r = frames(&mut d, canopen::sdo_write(3, i, s, v, n));
        assert_eq!(canopen::parse_sdo(3, &r[0]), Some(SdoReply::Written { index: i, sub: s }));
    }
    frames(&mut d, canopen::nmt(nmt::START, 3));
    let tpdo = |v: &[Frame]| v.iter().find_map(|f| canopen::parse_tpdo1(3, f)).unwrap();
    let mut state = DriveState::from_statusword(tpdo(&frames(&mut d, canopen::sync())).statusword);
    assert_eq!(state, DriveState::SwitchOnDisabled);
    let mut seen = vec![state];
    let mut emcy = None;
    for _ in 0..12 {
        frames(&mut d, canopen::rpdo1(3, state.towards_enabled(), 1234));
        let reply = frames(&mut d, canopen::sync());
        emcy = emcy.or(reply.iter().find_map(canopen::parse_emcy));
        state = DriveState::from_statusword(tpdo(&reply).statusword);
        if seen.last() != Some(&state) {
            seen.push(state);
        }
    }
    {
        use DriveState::*;
        assert_eq!(
            seen,
            vec![
                SwitchOnDisabled,
                ReadyToSwitchOn,
                SwitchedOn,
                OperationEnabled,
                Fault,
                SwitchOnDisabled,
                ReadyToSwitchOn,
                SwitchedOn,
                OperationEnabled
            ]
        );
    }
    assert_eq!(emcy.map(|e| e.code), Some(0x8611));
    assert_eq!(mech.borrow().actual(0, 2), 1234.0);
}

/// The status packets in `out`, as (id, error).
fn statuses(out: &[u8]) -> Vec<(u8, u8)> {
    let (mut parser, mut rx, mut v) = (Parser::default(), Received::default(), Vec::new());
    for &b in out {
        if let Some(Ok(())) = parser.push(b, &mut rx) {
            v.push((rx.id, rx.error()));
        }
    }
    v
}

#[test]
fn the_bus_watchdog_stops_a_servo_whose_master_went_silent_as_the_x_series_manual_says() {
    let start = [[100.0, 0.0, 0.0]];
    let mut bus = DynamixelBus::new(vec![EmuServo::new(1, 0, 0)], Box::new(Ideal::new(&start)), Vec::new());
    let mut p = Packet::default();
    let (mut out, mut delays) = (Vec::new(), Vec::new());
    for (a, v) in [(addr::TORQUE_ENABLE, 1u8), (addr::BUS_WATCHDOG, 5)] {
        bus.feed(p.write(1, a, &[v]).unwrap().bytes(), &mut out, &mut delays);
    }
    bus.feed(p.sync_write_i32(addr::GOAL_POSITION, &[1], &[4000]).unwrap().bytes(), &mut out, &mut delays);
    let fed = Instant::now();
    // Within 5 x 20 ms of the last instruction nothing happens.
    bus.check_watchdogs(fed + Duration::from_millis(90));
    assert_eq!(bus.servos()[0].bus_watchdog(), 5);
    // Silent for longer: stopped where it is, the register reads -1.
    bus.check_watchdogs(fed + Duration::from_millis(120));
    let s = &bus.servos()[0];
    assert_eq!(s.bus_watchdog(), -1);
    assert!(s.watchdog_tripped_at().is_some());
    assert_eq!(s.goal(), 4000, "the Ideal mechanism was at its goal: it stays there");
    // Goal values are read-only now: a write gets the data range error, a sync write is
    // ignored.
    out.clear();
    bus.feed(p.write(1, addr::GOAL_POSITION, &10i32.to_le_bytes()).unwrap().bytes(), &mut out, &mut delays);
    assert_eq!(statuses(&out), vec![(1, 4)]);
    bus.feed(p.sync_write_i32(addr::GOAL_POSITION, &[1], &[20]).unwrap().bytes(), &mut out, &mut delays);
    assert_eq!(bus.servos()[0].goal(), 4000);
    // Writing 0 clears the error; goals are accepted again.
    out.clear();
    bus.feed(p.write(1, addr::BUS_WATCHDOG, &[0]).unwrap().bytes(), &mut out, &mut delays);
    bus.feed(p.write(1, addr::GOAL_POSITION, &30i32.to_le_bytes()).unwrap().bytes(), &mut out, &mut delays);
    assert_eq!(statuses(&out), vec![(1, 0), (1, 0)]);
    assert_eq!(bus.servos()[0].goal(), 30);
    assert_eq!(bus.servos()[0].bus_watchdog(), 0);
}

#[test]
fn a_cia_402_drive_that_loses_the_masters_heartbeat_quick_stops_and_sends_an_emcy() {
    let mech: Rc<RefCell<dyn Mechanism>> = Rc::new(RefCell::new(Ideal::new(&[[5.0; 3]])));
    let actuator = Actuator { leg: 0, axis: 0, mech: mech.clone() };
    let mut d = Cia402Drive::new(4, actuator, 0.002, Vec::new());
    let mut out = Outbox::default();
    let drain = |out: &mut Outbox| {
        let mut v = Vec::new();
        while let Some(g) = out.pop() {
            v.push(g);
        }
        v
    };
    d.on_frame(&canopen::nmt(nmt::PRE_OPERATIONAL, 0), &mut out);
    // The master's bring-up: the usual writes, then consume node 127's heartbeat (300 ms)
    // and quick stop on its loss.
    for (i, s, v, n) in canopen::bring_up_writes(4, 100).into_iter().chain(canopen::watch_master_writes(127, 300)) {
        d.on_frame(&canopen::sdo_write(4, i, s, v, n), &mut out);
        let r = drain(&mut out);
        assert_eq!(canopen::parse_sdo(4, r.last().unwrap()), Some(SdoReply::Written { index: i, sub: s }), "{i:#x}");
    }
    d.on_frame(&canopen::nmt(nmt::START, 4), &mut out);
    let state = |d: &mut Cia402Drive, out: &mut Outbox| {
        d.on_frame(&canopen::sync(), out);
        let v = drain(out);
        DriveState::from_statusword(v.iter().find_map(|f| canopen::parse_tpdo1(4, f)).unwrap().statusword)
    };
    let mut s = state(&mut d, &mut out);
    for _ in 0..4 {
        d.on_frame(&canopen::rpdo1(4, s.towards_enabled(), 5), &mut out);
        s = state(&mut d, &mut out);
    }
    assert_eq!(s, DriveState::OperationEnabled);
    // No heartbeat heard yet: not monitored.
    let t0 = Instant::now();
    d.poll(t0 + Duration::from_secs(5), &mut out);
    assert!(drain(&mut out).is_empty());
    // The master's heartbeat, then silence: within 300 ms nothing; after it, an EMCY
    // (0x8130, heartbeat error) and "quick stop active", once.
    d.on_frame(&canopen::heartbeat(127, nmt_state::OPERATIONAL), &mut out);
    let heard = Instant::now();
    d.poll(heard + Duration::from_millis(250), &mut out);
    assert!(drain(&mut out).is_empty());
    d.poll(heard + Duration::from_millis(350), &mut out);
    let emcy: Vec<_> = drain(&mut out).iter().filter_map(canopen::parse_emcy).collect();
    assert_eq!(emcy.iter().map(|e| (e.node, e.code)).collect::<Vec<_>>(), vec![(4, 0x8130)]);
    d.poll(heard + Duration::from_millis(400), &mut out);
    assert!(drain(&mut out).is_empty(), "the loss is signalled once");
    assert_eq!(state(&mut d, &mut out), DriveState::QuickStopActive);
    // A drive that was not asked to watch the master never stops for it.
    let actuator = Actuator { leg: 0, axis: 1, mech };
    let mut free = Cia402Drive::new(5, actuator, 0.002, Vec::new());
    free.on_frame(&canopen::heartbeat(127, nmt_state::OPERATIONAL), &mut out);
    free.poll(Instant::now() + Duration::from_secs(5), &mut out);
    assert!(drain(&mut out).iter().all(|f| canopen::parse_emcy(f).is_none()));
}

#[test]
fn a_real_canopen_bus_has_its_drives_watch_the_master_and_an_emulated_one_does_not() {
    use wavecrab_servo::can::MemoryBus;
    use wavecrab_servo::hardware::Hardware;
    use wavecrab_servo::master::{Axes, BusMaster, CanBus, Slot};
    let src = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/hardware/revolute-canopen.toml"),
    )
    .unwrap();
    let hw = Hardware::from_toml_str(&src, "revolute-canopen.toml", std::path::Path::new(".")).unwrap();
    for emulate in [false, true] {
        let mut bus = hw.buses[0].clone();
        bus.emulate = emulate;
        let mech: Rc<RefCell<dyn Mechanism>> = Rc::new(RefCell::new(Ideal::new(&[[0.0; 3]; 4])));
        let mut t = MemoryBus::new("can0");
        let slots: Vec<Slot> = (0..3).map(|axis| Slot { id: axis as u8 + 1, leg: 0, axis }).collect();
        for s in &slots {
            let actuator = Actuator { leg: s.leg, axis: s.axis, mech: mech.clone() };
            t.attach(Box::new(Cia402Drive::new(s.id, actuator, 0.002, Vec::new())));
        }
        let mut master = CanBus::open(&bus, slots, Box::new(t), hw.loop_hz).unwrap();
        let (mut present, mut load): (Axes, Axes) = Default::default();
        let mut fault = [0u32; 8];
        master.bring_up(&mut present).unwrap();
        for _ in 0..60 {
            master.command(&present.clone(), &mut present, &mut load).unwrap();
            master.collect(&mut present, &mut load, &mut fault).unwrap();
        }
        assert_eq!(fault[0], 0, "enabled");
        // The master goes silent for longer than heartbeat-timeout-ms (300 ms); its next
        // cycle reads what the drives sent meanwhile.
        std::thread::sleep(Duration::from_millis(400));
        let _ = master.command(&present.clone(), &mut present, &mut load);
        let _ = master.collect(&mut present, &mut load, &mut fault);
        let emcy: Vec<u16> = master.stats().iter().map(|s| s.last_emcy).collect();
        if emulate {
            assert_eq!(emcy, [0, 0, 0], "emulated drives follow simulated time: not watching");
        } else {
            // (The quick stop itself: the drive test above. This master came back, and its
            // next RPDO enables the drives again, as option code 6 allows.)
            assert_eq!(emcy, [0x8130; 3], "each drive signalled the lost master");
        }
    }
}
