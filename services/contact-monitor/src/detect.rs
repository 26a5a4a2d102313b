//! Touch-down detection from feedback: a contact-force threshold with debounce, and the
//! tracking error of a foot that stopped above its descending setpoint (for legs without a
//! force sensor). Pure and allocation-free, so it is tested on its own.

use wavecrab_messages::{contact_kind, ContactBatch, ContactEvent, Feedback, PointMm, Setpoints, MAX_LEGS, VERSION};

/// Samples that confirm a change unless configured otherwise (`--debounce`).
pub const DEFAULT_DEBOUNCE: u32 = 2;

/// The largest debounce accepted, samples.
pub const MAX_DEBOUNCE: u32 = 50;

/// Detection settings.
#[derive(Debug, Clone, Copy)]
pub struct Settings {
    /// A foot is loaded above this force, N.
    pub force_threshold_n: f64,
    /// Consecutive samples that confirm a change (touch-down or lift).
    pub debounce: u32,
    /// A foot that stays this far above its descending setpoint has landed, mm (0: off).
    pub tracking_mm: f64,
}

/// A foot this far above where its transfer began, its sensor reading loaded without a
/// break since the lift-off, has a stuck sensor, mm. (A landing on a protrusion reads loaded
/// high up too, but only after the sensor read unloaded in the air.)
pub const STUCK_RISE_MM: f64 = 10.0;

#[derive(Debug, Clone, Copy, Default)]
struct LegTrack {
    /// Leg state of the previous sample's setpoints.
    prev_state: u8,
    /// Foot height when its transfer began.
    lift_z_mm: f64,
    /// The force sensor of this leg is not believed any more.
    stuck: bool,
    /// The sensor read unloaded since the transfer began.
    unloaded_in_transfer: bool,
    loaded: bool,
    run: u32,
    edge_t: f64,
    /// Time of the fresh sample before the change was first seen: it began after this.
    edge_after_t: f64,
    edge_pos: PointMm,
    /// The change being confirmed began more than the landing tolerance above the planned
    /// end of the transfer: an early contact.
    edge_early: bool,
    /// The end of this transfer has been decided (a touch-down, or no contact).
    end_decided: bool,
    /// Planned end of the current transfer, s (the last setpoints in transfer said so).
    end_t: f64,
    /// Time and place of the first sample after the end of the transfer (NaN: none yet).
    nc_t: f64,
    nc_pos: PointMm,
    /// Foot height of the previous sample (NaN: none).
    prev_z_mm: f64,
}

/// Per-leg detector state.
#[derive(Debug, Clone)]
pub struct Detector {
    s: Settings,
    legs: [LegTrack; MAX_LEGS],
    /// Feedback samples whose tick did not follow the previous one.
    pub gaps: u64,
    /// Bit per leg (bit 0: leg 1) whose contact sensor was found stuck loaded.
    pub stuck_legs: u32,
    last_tick: u64,
}

impl Detector {
    /// A detector; feet start loaded (the robot stands).
    pub fn new(s: Settings) -> Self {
        let mut legs = [LegTrack::default(); MAX_LEGS];
        for l in &mut legs {
            l.loaded = true;
            l.prev_z_mm = f64::NAN;
            l.nc_t = f64::NAN;
            l.end_t = f64::NAN;
        }
        Self { s, legs, gaps: 0, stuck_legs: 0, last_tick: 0 }
    }

    /// Notes the tick of a feedback sample, fresh or repeated: a tick that does not follow
    /// the previous one is a lost sample.
    pub fn note_tick(&mut self, tick: u64) {
        if self.last_tick != 0 && tick != 1 && tick != self.last_tick + 1 {
            self.gaps += 1;
        }
        self.last_tick = tick;
    }

    /// Updates with one fresh feedback sample and the setpoints of the tick it was measured
    /// at (if known); `dt_s` is the time since the previous fresh sample. Returns what it
    /// concluded.
    pub fn update(&mut self, fb: &Feedback, sp: Option<&Setpoints>, dt_s: f64) -> ContactBatch {
        let mut out = ContactBatch { version: VERSION, tick: fb.tick, ..ContactBatch::default() };
        // When the values were measured (older feedback carries no stamp: the tick's end).
        let t_sample = if fb.sample_tick != 0 && fb.sample_t_s.is_finite() { fb.sample_t_s } else { fb.t_s };
        let legs = (fb.legs as usize).min(MAX_LEGS);
        for i in 0..legs {
            let leg_state = sp.map(|s| s.leg_state[i]);
            let force = fb.contact_force_n[i];
            let t = &mut self.legs[i];
            let state = leg_state.unwrap_or(t.prev_state);
            if state == 1 && t.prev_state != 1 {
                t.lift_z_mm = fb.foot_mm[i].z;
                t.unloaded_in_transfer = false;
                t.end_decided = false;
                t.nc_t = f64::NAN;
            }
            if state == 1 {
                if let Some(end) = sp.map(|s| s.landing_t_s[i]).filter(|e| e.is_finite()) {
                    t.end_t = end;
                }
            }
            if state == 2 && t.nc_t.is_nan() {
                t.nc_t = t_sample;
                t.nc_pos = fb.foot_mm[i];
            }
            t.prev_state = state;
            let raw_loaded = force > self.s.force_threshold_n;
            if !raw_loaded {
                t.unloaded_in_transfer = true;
            }
            // A sensor that has read loaded all the way from the lift-off to well up in the
            // transfer is stuck: from then on that leg is read by its tracking error alone.
            if !t.stuck
                && raw_loaded
                && !t.unloaded_in_transfer
                && state == 1
                && fb.foot_mm[i].z - t.lift_z_mm > STUCK_RISE_MM
            {
                t.stuck = true;
                self.stuck_legs |= 1 << i;
            }
            let by_force = raw_loaded && !t.stuck;
            let by_tracking = self.s.tracking_mm > 0.0
                && matches!(leg_state, Some(1) | Some(2))
                && sp.is_some_and(|s| fb.foot_mm[i].z - s.foot_mm[i].z > self.s.tracking_mm);
            let contact_now = by_force || by_tracking;
            let t = &mut self.legs[i];
            if contact_now != t.loaded {
                if t.run == 0 {
                    // First sample of a possible change: remember when and where. Without a
                    // sensor timestamp, a foot that stopped on the ground on its way down to
                    // its setpoint touched it when it had covered the share of the sample's
                    // descent it did cover (a position-controlled leg moves at the setpoint's
                    // pace); otherwise the time of the sample.
                    let edge = fb.contact_edge_t_s[i];
                    let (z0, z1) = (t.prev_z_mm, fb.foot_mm[i].z);
                    let to = sp.map_or(f64::NAN, |s| s.foot_mm[i].z);
                    t.edge_t = if edge.is_finite() {
                        edge
                    } else if contact_now && z0 - to > 1e-9 && z0 >= z1 {
                        t_sample - dt_s + dt_s * ((z0 - z1) / (z0 - to)).clamp(0.0, 1.0)
                    } else {
                        t_sample
                    };
                    t.edge_pos = fb.foot_mm[i];
                    t.edge_after_t = t_sample - dt_s;
                    // Early only when it began above the planned end by more than the
                    // landing tolerance (mm of descent).
                    t.edge_early = leg_state == Some(1)
                        && sp.is_some_and(|s| {
                            let end_z = s.landing_z_mm[i];
                            end_z.is_finite() && t.edge_pos.z > end_z + s.landing_tolerance_mm
                        });
                }
                t.run += 1;
                if t.run >= self.s.debounce.max(1) {
                    t.loaded = contact_now;
                    t.run = 0;
                    if contact_now {
                        let kind = if t.edge_early { contact_kind::EARLY_CONTACT } else { contact_kind::TOUCH_DOWN };
                        t.end_decided = true;
                        push(&mut out, ContactEvent { leg: i as u8 + 1, kind, t_s: t.edge_t, pos_mm: t.edge_pos });
                    }
                }
            } else {
                t.run = 0;
            }
            t.prev_z_mm = fb.foot_mm[i].z;
            // A transfer that ended with the foot in the air: decided once the debounce can
            // no longer confirm a touch-down that began at or before the end (one still
            // being confirmed decides it as a touch-down instead).
            let confirming = t.run > 0 && !t.loaded && (t.end_t.is_nan() || t.edge_after_t <= t.end_t + 1e-9);
            if leg_state == Some(2) && !t.loaded && !t.end_decided && !confirming {
                t.end_decided = true;
                push(
                    &mut out,
                    ContactEvent { leg: i as u8 + 1, kind: contact_kind::NO_CONTACT, t_s: t.nc_t, pos_mm: t.nc_pos },
                );
            }
        }
        out
    }
}

fn push(b: &mut ContactBatch, e: ContactEvent) {
    if (b.count as usize) < MAX_LEGS {
        b.events[b.count as usize] = e;
        b.count += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fb(tick: u64, force: f64, z: f64, edge: f64) -> Feedback {
        let mut f = Feedback { version: VERSION, legs: 1, tick, t_s: tick as f64 * 0.002, ..Feedback::default() };
        f.contact_force_n[0] = force;
        f.foot_mm[0] = PointMm { x: 0.0, y: 0.0, z };
        f.contact_edge_t_s[0] = edge;
        f
    }

    fn sp(state: u8, z: f64) -> Setpoints {
        let mut s = Setpoints { version: VERSION, legs: 1, ..Setpoints::default() };
        s.leg_state[0] = state;
        s.foot_mm[0].z = z;
        // Transfers end at the base plane, 400 mm down.
        s.landing_z_mm[0] = if state == 1 { -400.0 } else { f64::NAN };
        s.landing_t_s[0] = if state == 1 { 1.0 } else { f64::NAN };
        s.landing_tolerance_mm = 0.001;
        s
    }

    const S: Settings = Settings { force_threshold_n: 20.0, debounce: 2, tracking_mm: 2.0 };

    #[test]
    fn a_debounced_touch_down_carries_the_sensor_edge_time() {
        let mut d = Detector::new(S);
        // The foot lifts (confirmed after two samples) and moves in transfer.
        assert_eq!(d.update(&fb(1, 0.0, -350.0, f64::NAN), Some(&sp(1, -350.0)), 0.002).count, 0);
        assert_eq!(d.update(&fb(2, 0.0, -350.0, f64::NAN), Some(&sp(1, -350.0)), 0.002).count, 0);
        let b = d.update(&fb(3, 100.0, -380.0, 0.00521), Some(&sp(1, -380.5)), 0.002);
        assert_eq!(b.count, 0, "one sample is not enough");
        let b = d.update(&fb(4, 100.0, -380.0, f64::NAN), Some(&sp(1, -381.0)), 0.002);
        assert_eq!(b.count, 1);
        assert_eq!(b.events[0].kind, contact_kind::EARLY_CONTACT);
        assert_eq!(b.events[0].t_s, 0.00521);
        assert_eq!(b.events[0].pos_mm.z, -380.0);
    }

    #[test]
    fn a_bounce_shorter_than_the_debounce_is_ignored() {
        let mut d = Detector::new(S);
        let mut events = 0;
        for (k, f) in [100.0, 0.0, 100.0, 100.0, 100.0].iter().enumerate() {
            events += d.update(&fb(k as u64 + 1, *f, -400.0, f64::NAN), Some(&sp(0, -400.0)), 0.002).count;
        }
        assert_eq!(events, 0, "still standing");
    }

    #[test]
    fn a_transfer_ending_in_the_air_is_reported_once() {
        let mut d = Detector::new(S);
        d.update(&fb(1, 0.0, -350.0, f64::NAN), Some(&sp(1, -350.0)), 0.002);
        d.update(&fb(2, 0.0, -350.0, f64::NAN), Some(&sp(1, -350.0)), 0.002);
        let b = d.update(&fb(3, 0.0, -400.0, f64::NAN), Some(&sp(2, -400.0)), 0.002);
        assert_eq!((b.count, b.events[0].kind), (1, contact_kind::NO_CONTACT));
        assert_eq!(d.update(&fb(4, 0.0, -401.0, f64::NAN), Some(&sp(2, -401.0)), 0.002).count, 0);
    }

    /// Feedback measured at `tick` (stamped), the leg's transfer ending at 1.0 s.
    fn stamped(tick: u64, force: f64, z: f64) -> Feedback {
        let mut f = fb(tick, force, z, f64::NAN);
        f.sample_tick = tick;
        f.sample_t_s = f.t_s;
        f
    }

    #[test]
    fn a_touch_down_still_being_confirmed_at_the_end_is_one_touch_down() {
        // A stiff foot: the load appears on the sample at which the transfer ends (tick 500,
        // 1.0 s); the debounce confirms it one sample later. No no-contact in between.
        let mut d = Detector::new(S);
        d.update(&stamped(497, 0.0, -399.86), Some(&sp(1, -399.86)), 0.002);
        d.update(&stamped(498, 0.0, -399.86), Some(&sp(1, -399.86)), 0.002);
        let b = d.update(&stamped(499, 0.0, -399.93), Some(&sp(1, -399.93)), 0.002);
        assert_eq!(b.count, 0);
        let b = d.update(&stamped(500, 100.0, -400.0), Some(&sp(2, -400.0)), 0.002);
        assert_eq!(b.count, 0, "being confirmed: {:?}", &b.events[..b.count as usize]);
        let b = d.update(&stamped(501, 100.0, -400.0), Some(&sp(2, -400.07)), 0.002);
        assert_eq!(b.count, 1);
        assert_eq!(b.events[0].kind, contact_kind::TOUCH_DOWN);
        assert!((b.events[0].t_s - 1.0).abs() < 1e-9, "{}", b.events[0].t_s);
        for k in 502..510 {
            let b = d.update(&stamped(k, 100.0, -400.0), Some(&sp(0, -400.0)), 0.002);
            assert_eq!(b.count, 0, "nothing more for this landing");
        }
    }

    #[test]
    fn a_rise_that_breaks_off_at_the_end_is_a_no_contact() {
        let mut d = Detector::new(S);
        d.update(&stamped(498, 0.0, -399.86), Some(&sp(1, -399.86)), 0.002);
        d.update(&stamped(499, 0.0, -399.93), Some(&sp(1, -399.93)), 0.002);
        // One loaded sample (a brush against something), then nothing: a hole.
        let b = d.update(&stamped(500, 100.0, -400.0), Some(&sp(2, -400.0)), 0.002);
        assert_eq!(b.count, 0);
        let b = d.update(&stamped(501, 0.0, -400.07), Some(&sp(2, -400.07)), 0.002);
        assert_eq!((b.count, b.events[0].kind), (1, contact_kind::NO_CONTACT));
        assert!((b.events[0].t_s - 1.0).abs() < 1e-9, "the end of the transfer: {}", b.events[0].t_s);
    }

    #[test]
    fn a_compliant_pad_within_the_tolerance_is_on_time_and_above_it_early() {
        let mut s = sp(1, -399.5);
        s.landing_tolerance_mm = 0.501;
        // The pad reads loaded 0.4 mm above the planned end: on time.
        let mut d = Detector::new(S);
        d.update(&stamped(10, 0.0, -399.3), Some(&s), 0.002);
        d.update(&stamped(11, 0.0, -399.3), Some(&s), 0.002);
        d.update(&stamped(12, 60.0, -399.6), Some(&s), 0.002);
        let b = d.update(&stamped(13, 100.0, -399.7), Some(&s), 0.002);
        assert_eq!((b.count, b.events[0].kind), (1, contact_kind::TOUCH_DOWN));
        // 0.6 mm above it: an early contact.
        let mut d = Detector::new(S);
        d.update(&stamped(10, 0.0, -399.3), Some(&s), 0.002);
        d.update(&stamped(11, 0.0, -399.3), Some(&s), 0.002);
        d.update(&stamped(12, 60.0, -399.4), Some(&s), 0.002);
        let b = d.update(&stamped(13, 100.0, -399.5), Some(&s), 0.002);
        assert_eq!((b.count, b.events[0].kind), (1, contact_kind::EARLY_CONTACT));
    }

    #[test]
    fn a_foot_without_a_sensor_is_found_by_its_tracking_error() {
        let mut d = Detector::new(S);
        d.update(&fb(1, 0.0, -350.0, f64::NAN), Some(&sp(1, -350.0)), 0.002);
        d.update(&fb(2, 0.0, -350.0, f64::NAN), Some(&sp(1, -350.0)), 0.002);
        d.update(&fb(3, 0.0, -380.0, f64::NAN), Some(&sp(1, -383.0)), 0.002);
        let b = d.update(&fb(4, 0.0, -380.0, f64::NAN), Some(&sp(1, -385.0)), 0.002);
        assert_eq!((b.count, b.events[0].kind), (1, contact_kind::EARLY_CONTACT));
        // The foot covered 30 of the tick's 33 mm down to its setpoint before it stopped.
        assert!(
            (b.events[0].t_s - (0.004 + 0.002 * 30.0 / 33.0)).abs() < 1e-12,
            "within the first blocked sample: {}",
            b.events[0].t_s
        );
    }

    #[test]
    fn a_sensor_stuck_loaded_is_found_in_the_air_and_tracking_takes_over() {
        let mut d = Detector::new(S);
        // Standing, then a transfer: the foot rises 30 mm while the sensor keeps reading 100 N.
        d.update(&fb(1, 100.0, -400.0, f64::NAN), Some(&sp(0, -400.0)), 0.002);
        let mut k = 2;
        for z in [-400.0, -395.0, -385.0, -370.0] {
            let b = d.update(&fb(k, 100.0, z, f64::NAN), Some(&sp(1, z)), 0.002);
            assert_eq!(b.count, 0, "no touch-down is read from a stuck sensor");
            k += 1;
        }
        assert_eq!(d.stuck_legs, 1, "leg 1 found stuck");
        // Down again: the foot stops on the ground at -380 while its setpoint goes on down;
        // the tracking error reports the touch-down (at the first blocked sample).
        let mut got = Vec::new();
        for (zf, zs) in [(-375.0, -375.0), (-380.0, -380.0), (-380.0, -383.0), (-380.0, -386.0), (-380.0, -389.0)] {
            let b = d.update(&fb(k, 100.0, zf, f64::NAN), Some(&sp(1, zs)), 0.002);
            got.extend(b.events[..b.count as usize].iter().copied());
            k += 1;
        }
        assert_eq!(got.len(), 1, "{got:?}");
        assert_eq!(got[0].kind, contact_kind::EARLY_CONTACT);
        assert_eq!(got[0].pos_mm.z, -380.0);
    }

    #[test]
    fn a_healthy_sensor_is_not_taken_for_stuck() {
        let mut d = Detector::new(S);
        d.update(&fb(1, 100.0, -400.0, f64::NAN), Some(&sp(0, -400.0)), 0.002);
        // Loaded only at the very start of the lift (the foot still pushing off), then in the
        // air, then landing early on a protrusion 50 mm above the lift-off height.
        let samples = [
            (100.0, -400.0),
            (100.0, -398.0),
            (0.0, -390.0),
            (0.0, -370.0),
            (0.0, -350.0),
            (100.0, -350.0),
            (100.0, -350.0),
        ];
        let mut events = 0;
        for (k, (f, z)) in samples.iter().enumerate() {
            events += d.update(&fb(k as u64 + 2, *f, *z, f64::NAN), Some(&sp(1, *z)), 0.002).count;
        }
        assert_eq!(d.stuck_legs, 0);
        assert_eq!(events, 1, "the early contact on the protrusion");
    }
}
