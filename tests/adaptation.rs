//! Branches of the method that Section 7 does not exercise: protrusions taller than the foot
//! clearance (eq 26), velocity control (eqs 13-16), the stroke limit of hollow control
//! (eq 12), and gaits of more than four legs.

use wavecrab_sim::{run, RunOptions, Scenario};

fn sim(src: &str) -> wavecrab_sim::Report {
    let s = Scenario::from_toml_str(src, "inline.toml").unwrap_or_else(|e| panic!("{e}"));
    let cycles = s.cycles;
    run(&s, RunOptions::new(1000.0, cycles))
}

#[test]
fn a_protrusion_above_the_clearance_is_met_in_transfer_forward_eq26() {
    // 60 mm > h = 50 mm: the foot, moving forward 50 mm above the base plane, meets the side
    // of the cell, half a cell (60 mm) short of FLP.
    let r = sim("[sim]\ncycles = 2\n[[terrain.cell]]\nleg = 4\nheight-mm = 60.0\ncycles = [1]\n");
    let p = r.controls.iter().find(|c| c.kind == "protrusion" && c.leg == 4).expect("protrusion control on leg 4");
    // Eq 26: the rest of the vertical move (50 mm at 35 mm/s) plus the 60 mm still to go at
    // the transfer-forward speed of eq 9 (500 mm in (1 - beta) T0 - 100/35 s).
    let t0 = 500.0 / (0.77 * 9.0);
    let vxy = 500.0 / ((1.0 - 0.77) * t0 - 100.0 / 35.0);
    let t_m = 50.0 / 35.0 + 60.0 / vxy;
    assert!((p.t_m_s.unwrap() - t_m).abs() < 1e-3, "{p:?} vs {t_m}");
    assert!((p.stroke_mm - (500.0 + 2.0 * t_m * 9.0)).abs() < 0.05);
    assert_eq!(r.summary.setpoints_outside_volume, 0);
    // The rear foot now stands 60 + t_m v0 mm further back than planned; with beta = 0.77
    // the front margin of the next three-leg phase runs out and the robot must stop rather
    // than walk on with its centre of gravity outside the support polygon.
    let stop = r.events.iter().find(|e| e.kind == "stop").expect("the robot stops");
    assert_eq!(stop.reason, Some(wavecrab_gait::StopReason::Stability));
    assert!(stop.lsm_before_mm >= -1e-9);
    assert!(r.events.iter().filter(|e| e.t_s < stop.t_s).all(|e| e.lsm_before_mm > 0.0 && e.lsm_after_mm > 0.0));
}

#[test]
fn a_wider_margin_carries_the_same_protrusion() {
    // At beta = 0.9 the gait has margin to spare, and the same 60 mm block is walked over.
    let r = sim("[gait]\nduty-factor = 0.9\nspeed-mm-s = 7.5\n[sim]\ncycles = 2\n[[terrain.cell]]\nleg = 4\nheight-mm = 60.0\ncycles = [1]\n");
    let p = r.controls.iter().find(|c| c.kind == "protrusion" && c.leg == 4).expect("protrusion control on leg 4");
    assert!(p.t_m_s.unwrap() > 50.0 / 35.0, "contact in transfer-forward: {p:?}");
    assert!(r.summary.completed, "{:?}", r.summary);
    assert!(r.cycles.iter().all(|c| c.min_lsm_mm > 0.0));
    assert_eq!(r.summary.setpoints_outside_volume, 0);
}

#[test]
fn velocity_control_slows_the_gait_when_a_transfer_is_too_fast() {
    // With v_xy,max = 37 mm/s a flat transfer needs 36.4 mm/s, but after hollow control a leg
    // must cover up to 528 mm: eq 15 gives mu > 1, eqs 14 and 16 stretch T and cut v.
    let r = sim("[gait]\nvxy-max-mm-s = 37.0\n[[terrain.cell]]\nleg = 1\nheight-mm = -30.0\n[[terrain.cell]]\nleg = 2\nheight-mm = -20.0\n");
    let vc: Vec<_> = r.events.iter().filter(|e| e.kind == "velocity_control").collect();
    assert!(vc.len() >= 2, "velocity control applied and lifted: {vc:?}");
    assert!(r.summary.mean_speed_mm_s < 9.0 - 1e-3, "the body slowed: {}", r.summary.mean_speed_mm_s);
    // Eqs 14 and 16: T = mu T0 and v = v0 / mu, so one cycle still covers beta T0 v0.
    for e in &vc {
        let (mu, period, speed) = (e.mu.unwrap(), e.period_s.unwrap(), e.speed_mm_s.unwrap());
        assert!((period - mu * 500.0 / (0.77 * 9.0)).abs() < 1e-6, "{e:?}");
        assert!((speed - 9.0 / mu).abs() < 1e-9, "{e:?}");
    }
    assert!(r.summary.completed);
    assert!(r.cycles.iter().all(|c| c.min_lsm_mm > 0.0));
    assert_eq!(r.summary.setpoints_outside_volume, 0);
}

#[test]
fn hollow_control_stops_at_the_stroke_limit_of_eq12() {
    // A largest working area 520 mm long gives R_max = 520 mm: five steps of dR = 4 mm from
    // R0 = 500 mm. A 40 mm hole needs six (eq 19: 24 mm * 35 / 18 = 46.7 mm >= 40 mm), so the
    // robot stops after the fifth, with the stroke at R_max, before the kinematic limit; the
    // foot goes on down, finds the ground and the robot walks on.
    let r = sim("[gait]\nmax-working-area-mm = [520.0, 300.0]\n[sim]\ncycles = 2\n[[terrain.cell]]\nleg = 4\nheight-mm = -40.0\ncycles = [1]\n");
    let stop = r.events.iter().find(|e| e.kind == "stop").expect("the robot stops");
    assert_eq!(stop.reason, Some(wavecrab_gait::StopReason::StrokeLimit), "{stop:?}");
    assert_eq!(stop.leg, 4);
    let h = r.controls.iter().find(|c| c.kind == "hollow" && c.leg == 4).expect("hollow control on leg 4");
    assert_eq!(h.steps, Some(5), "{h:?}");
    assert!((h.stroke_mm - 520.0).abs() < 1e-9, "{h:?}");
    assert!(r.summary.completed, "{:?}", r.summary);
    assert_eq!(r.summary.setpoints_outside_volume, 0);
}

#[test]
fn a_hexapod_walks_and_adapts() {
    let src = "[gait]\nlegs = 6\nduty-factor = 0.6\nspeed-mm-s = 15.0\npitch-mm = [500.0, 300.0]\n[[terrain.cell]]\nleg = 5\nheight-mm = -25.0\n[[terrain.cell]]\nleg = 2\nheight-mm = 15.0\n";
    let r = sim(src);
    assert!(r.summary.completed, "{:?}", r.summary);
    assert!(r.controls.iter().any(|c| c.kind == "hollow" && c.leg == 5));
    assert!(r.controls.iter().any(|c| c.kind == "protrusion" && c.leg == 2));
    assert!(r.cycles.iter().all(|c| c.min_lsm_mm > 0.0));
    let lifts = r.events.iter().filter(|e| e.kind == "lift_off" && e.cycle == 2).count();
    assert_eq!(lifts, 6);
}
