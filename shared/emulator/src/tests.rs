//! The emulators against their protocol documents.

use std::cell::RefCell;
use std::rc::Rc;

use wavecrab_servo::can::{CanDevice, Frame, Outbox};
use wavecrab_servo::canopen::{self, nmt, DriveState, SdoReply};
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
