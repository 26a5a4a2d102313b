//! The emulators against their protocol documents.

use std::cell::RefCell;
use std::rc::Rc;

use wavecrab_servo::can::{CanDevice, Frame, Outbox};
use wavecrab_servo::canopen::{self, nmt, DriveState, SdoReply};
use wavecrab_servo::dynamixel::{addr, Packet, Parser, Received};

use super::*;

#[test]
fn the_dynamixel_bus_answers_a_sync_read_and_follows_a_sync_write() {
    let servos = vec![EmuServo::new(1, 0, 0), EmuServo::new(2, 0, 1)];
    let mut bus = DynamixelBus::new(servos, Box::new(Ideal::new(&[[0.0; 3]])), Vec::new());
    let mut p = Packet::default();
    let (mut out, mut delays) = (Vec::new(), Vec::new());
    bus.feed(
        p.write(1, addr::TORQUE_ENABLE, &[1]).unwrap().bytes(),
        &mut out,
        &mut delays,
    );
    bus.feed(
        p.write(2, addr::TORQUE_ENABLE, &[1]).unwrap().bytes(),
        &mut out,
        &mut delays,
    );
    out.clear();
    bus.feed(
        p.sync_write_i32(addr::GOAL_POSITION, &[1, 2], &[150, -170])
            .unwrap()
            .bytes(),
        &mut out,
        &mut delays,
    );
    assert!(out.is_empty(), "a sync write has no answer");
    bus.feed(
        p.sync_read(addr::PRESENT_POSITION, 4, &[1, 2]).unwrap().bytes(),
        &mut out,
        &mut delays,
    );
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
        Fault {
            device: 1,
            kind: FaultKind::CorruptCrc,
            after: 1,
            count: 1,
        },
        Fault {
            device: 2,
            kind: FaultKind::DropReply,
            after: 0,
            count: 2,
        },
    ];
    let mut bus = DynamixelBus::new(servos, Box::new(Ideal::new(&[[0.0; 3]])), faults);
    let mut p = Packet::default();
    let mut results = Vec::new();
    for _ in 0..3 {
        let (mut out, mut delays) = (Vec::new(), Vec::new());
        bus.feed(
            p.sync_read(addr::PRESENT_POSITION, 4, &[1, 2]).unwrap().bytes(),
            &mut out,
            &mut delays,
        );
        let mut parser = Parser::default();
        let mut r = Received::default();
        let round: Vec<_> = out
            .iter()
            .filter_map(|&b| parser.push(b, &mut r).map(|x| x.map(|_| r.id)))
            .collect();
        results.push(round);
    }
    use wavecrab_servo::dynamixel::PacketError::BadCrc;
    assert_eq!(results, vec![vec![Ok(1)], vec![Err(BadCrc)], vec![Ok(1), Ok(2)]]);
}

#[test]
fn a_cia_402_drive_comes_up_follows_sync_and_recovers_from_a_fault() {
    let mech: Rc<RefCell<dyn Mechanism>> = Rc::new(RefCell::new(Ideal::new(&[[5.0; 3]])));
    let faults = vec![Fault {
        device: 3,
        kind: FaultKind::DriveFault(0x8611),
        after: 5,
        count: 1,
    }];
    let mut d = Cia402Drive::new(3, 0, 2, mech.clone(), 0.002, faults);
    let mut out = Outbox::default();
    let mut frames = |d: &mut Cia402Drive, f: Frame| {
        d.on_frame(&f, &mut out);
        let mut v = Vec::new();
        while let Some(g) = out.pop() {
            v.push(g);
        }
        v
    };
    assert_eq!(
        frames(&mut d, canopen::nmt(nmt::PRE_OPERATIONAL, 0)),
        vec![canopen::heartbeat(3, 0)]
    );
    for (i, s, v, n) in canopen::bring_up_writes(3, 100) {
        let r = frames(&mut d, canopen::sdo_write(3, i, s, v, n));
        assert_eq!(
            canopen::parse_sdo(3, &r[0]),
            Some(SdoReply::Written { index: i, sub: s })
        );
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
