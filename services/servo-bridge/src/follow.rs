//! What the servo bridge follows and holds: the setpoints it accepts (from the held pose,
//! inside the working volume, within the leg's reach), the hold and why.

use wavecrab_gait::{Gait, Vec3};
use wavecrab_messages::{reason, Feedback, Health, Setpoints, MAX_LEGS};
use wavecrab_servo_bridge::backend::{self, Backend};

/// What the bridge follows and holds.
pub(crate) struct Bridge {
    pub(crate) legs: usize,
    /// The last valid target of each leg: where the legs are held.
    pub(crate) held: [Vec3; MAX_LEGS],
    /// Where the last feedback measured the feet: what a new coordinator starts from. It
    /// differs from `held` where a foot cannot reach its target (one held below the ground
    /// it stands on, as at the end of a hole search).
    pub(crate) reported: [Vec3; MAX_LEGS],
    /// Holding (at start, after the dead-man tripped, or after a start mismatch).
    pub(crate) holding: bool,
    /// A bus device failed: hold until restarted.
    pub(crate) safe_hold: bool,
    /// The coordinator runs faster than the buses are budgeted for.
    pub(crate) over_budget: bool,
    /// The coordinator run followed.
    pub(crate) run_id: u64,
    /// Whether any setpoints were ever followed.
    pub(crate) ever: bool,
    pub(crate) last_tick: u64,
    pub(crate) last_t: f64,
    pub(crate) rejected: u64,
    /// Setpoints skipped in real time for a newer one.
    pub(crate) skipped: u64,
    /// IPC failures inside the loop; the first latches the safe hold.
    pub(crate) ipc_errors: u64,
    /// The coordinator runs on the wall clock (not lockstep): only the newest setpoint
    /// counts.
    pub(crate) realtime: bool,
    pub(crate) reason: u8,
}

impl Bridge {
    /// A bridge holding `legs` legs at `held`, following no run yet.
    pub(crate) fn new(legs: usize, held: [Vec3; MAX_LEGS]) -> Self {
        Self {
            legs,
            held,
            reported: held,
            holding: true,
            safe_hold: false,
            over_budget: false,
            run_id: 0,
            ever: false,
            skipped: 0,
            ipc_errors: 0,
            realtime: false,
            last_tick: 0,
            last_t: 0.0,
            rejected: 0,
            reason: reason::NONE,
        }
    }

    /// An IPC call failed inside the loop: counted, and the legs go to the safe hold (the
    /// buses keep cycling at the held targets) instead of the process ending with the
    /// torque on. Logged once.
    pub(crate) fn ipc_failed(&mut self, e: &wavecrab_messages::ipc::IpcError) {
        if self.ipc_errors == 0 {
            tracing::error!("{e}: safe hold, the legs hold until the bridge is restarted");
        }
        self.ipc_errors += 1;
        self.safe_hold = true;
        self.holding = true;
        self.reason = reason::IPC_FAILED;
    }

    /// A backend error: a safe hold latches until the bridge is restarted.
    pub(crate) fn fault(&mut self, e: &backend::BackendError, health: &mut Health) {
        if e.safe_hold {
            self.safe_hold = true;
            self.holding = true;
            if self.reason != reason::IPC_FAILED {
                self.reason = reason::SAFE_HOLD;
            }
            health.fault_bus = e.bus;
            health.fault_device = e.device;
        } else if !self.safe_hold {
            self.reason = reason::BACKEND;
        }
    }

    /// The feet as `fb` measured them.
    pub(crate) fn report(&mut self, fb: &Feedback) {
        for i in 0..self.legs {
            self.reported[i] = fb.foot_mm[i].into();
        }
    }

    /// How far `targets` are from the held pose, mm (the largest over the legs): per leg,
    /// from its held target or from where its foot was last measured, whichever is nearer.
    pub(crate) fn off(&self, targets: &[Vec3; MAX_LEGS]) -> f64 {
        (0..self.legs)
            .map(|i| (targets[i] - self.held[i]).norm().min((targets[i] - self.reported[i]).norm()))
            .fold(0.0, f64::max)
    }

    /// How far the valid targets of `sp` are from the held pose, mm (NaN or out-of-volume
    /// targets count as the held ones: they are never driven).
    pub(crate) fn off_held(&self, sp: &Setpoints, gait: &Gait) -> f64 {
        let mut targets = self.held;
        for i in 0..self.legs {
            let p: Vec3 = sp.foot_mm[i].into();
            if gait.in_working_volume(i, p) {
                targets[i] = p;
            }
        }
        self.off(&targets)
    }

    /// The targets to drive for fresh setpoints `sp`, or `None` to ignore them (a re-sent
    /// tick, or setpoints that do not start from the held pose). Targets outside the working
    /// volume, or NaN, never reach an actuator: that leg keeps its held target.
    pub(crate) fn accept(
        &mut self,
        sp: &Setpoints,
        gait: &Gait,
        backend: &mut dyn Backend,
        tolerance_mm: f64,
    ) -> Option<[Vec3; MAX_LEGS]> {
        if sp.run_id != self.run_id {
            // A new coordinator run: its ticks count from 1 again.
            self.run_id = sp.run_id;
            self.last_tick = 0;
            self.last_t = sp.t_s - sp.t_s / sp.tick.max(1) as f64;
            self.holding = true;
        } else if sp.tick <= self.last_tick {
            return None; // a re-sent tick
        }
        let mut targets = self.held;
        let mut rejected = false;
        for i in 0..self.legs {
            let p: Vec3 = sp.foot_mm[i].into();
            // Outside the working volume, NaN, or beyond the leg's joint limits and reach:
            // never driven.
            if gait.in_working_volume(i, p) && backend.check_target(i, p).is_ok() {
                targets[i] = p;
            } else {
                self.rejected += 1;
                rejected = true;
            }
        }
        if self.holding {
            let repositioning = sp.mode == wavecrab_messages::mode_code(wavecrab_gait::GaitMode::Repositioning);
            if !self.ever && (sp.tick > 1 || repositioning) && backend.adopt(&targets[..self.legs]) {
                // A simulated robot joining a run in progress (or a replay of a run that
                // began elsewhere) stands where it is told.
                self.held = targets;
            }
            let off = self.off(&targets);
            if off.is_nan() || off > tolerance_mm {
                self.reason = reason::START_MISMATCH;
                self.last_tick = sp.tick;
                return None;
            }
            self.holding = false;
        }
        self.ever = true;
        self.held = targets;
        self.reason = if rejected { reason::REJECTED_SETPOINT } else { reason::NONE };
        Some(targets)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wavecrab_messages::PointMm;
    use wavecrab_messages::VERSION;
    use wavecrab_servo::kinematics::KinematicsError;
    use wavecrab_sim::Scenario;

    /// A backend whose leg 2 cannot reach below z = -450 mm.
    struct ShortLeg2;

    impl Backend for ShortLeg2 {
        fn name(&self) -> &'static str {
            "short"
        }
        fn check_target(&self, leg: usize, p: Vec3) -> Result<(), KinematicsError> {
            if leg == 1 && p.z < -450.0 {
                Err(KinematicsError::NotFinite)
            } else {
                Ok(())
            }
        }
        fn cycle(&mut self, _: f64, _: f64, _: &[Vec3], _: &mut Feedback) -> Result<(), backend::BackendError> {
            Ok(())
        }
    }

    #[test]
    fn a_target_the_backend_cannot_reach_is_held_and_counted() {
        let scenario =
            Scenario::load(std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../scenarios/o-type.toml")))
                .unwrap();
        let gait = Gait::new(scenario.params);
        let start = wavecrab_gait::engine::initial_pose(scenario.params);
        let mut bridge = Bridge::new(4, start);
        let mut sp = Setpoints { version: VERSION, legs: 4, tick: 1, t_s: 0.002, run_id: 7, ..Setpoints::default() };
        for i in 0..4 {
            sp.foot_mm[i] = PointMm::from(start[i]);
        }
        let t = bridge.accept(&sp, &gait, &mut ShortLeg2, 5.0).expect("starts from the held pose");
        assert_eq!(t[1], start[1]);
        // Tick 2: leg 2 goes to z = -460 (inside the working volume, out of its reach).
        sp.tick = 2;
        sp.t_s = 0.004;
        let low = start[1] + Vec3::new(0.0, 0.0, -460.0 - start[1].z);
        assert!(gait.in_working_volume(1, low));
        sp.foot_mm[1] = PointMm::from(low);
        sp.foot_mm[0] = PointMm::from(start[0] + Vec3::new(1.0, 0.0, 0.0));
        let t = bridge.accept(&sp, &gait, &mut ShortLeg2, 5.0).unwrap();
        assert_eq!(t[1], start[1], "leg 2 keeps its last valid target");
        assert_eq!(t[0], start[0] + Vec3::new(1.0, 0.0, 0.0), "the others follow");
        assert_eq!((bridge.rejected, bridge.reason), (1, reason::REJECTED_SETPOINT));
    }
}
