//! The contact monitor's logic, as a library for its binary and for in-process tests:
//! [`detect::Detector`] concludes touch-downs and transfers ending in the air from fresh
//! feedback samples; [`Monitor`] feeds it, pairing each sample with the setpoints of the tick
//! it was measured at and passing over repeated measurements. Allocation-free.

pub mod detect;

use wavecrab_messages::{ContactBatch, Feedback, Setpoints, VERSION};

/// Recent setpoints kept to pair late feedback with (more than any feedback delay).
pub const RING: usize = 64;

/// The monitor's state between samples.
#[derive(Debug, Clone)]
pub struct Monitor {
    /// The detector (its counters are read for health).
    pub det: detect::Detector,
    ring: [Setpoints; RING],
    /// The last fresh measurement: run, tick and time.
    last_sample: (u64, u64, f64),
}

impl Monitor {
    /// A monitor with these detection settings.
    pub fn new(s: detect::Settings) -> Self {
        Self { det: detect::Detector::new(s), ring: [Setpoints::default(); RING], last_sample: (0, 0, 0.0) }
    }

    /// Keeps setpoints to read later feedback against (other versions are passed over).
    pub fn setpoints(&mut self, sp: &Setpoints) {
        if sp.version == VERSION {
            self.ring[(sp.tick as usize) % RING] = *sp;
        }
    }

    /// Concludes what one feedback sample shows. The sample is read against the setpoints of
    /// the tick it was measured at (a late one is paired with the targets it shows the legs
    /// following); the same measurement again (a bus that measures every k-th tick) gives an
    /// empty batch: it is no new sample for the debounce.
    pub fn feedback(&mut self, fb: &Feedback) -> ContactBatch {
        self.det.note_tick(fb.tick);
        let sample_tick = if fb.sample_tick != 0 { fb.sample_tick } else { fb.tick };
        let sample_t = if fb.sample_tick != 0 { fb.sample_t_s } else { fb.t_s };
        let mut batch = if (fb.run_id, sample_tick) == (self.last_sample.0, self.last_sample.1) {
            ContactBatch { version: VERSION, tick: fb.tick, ..ContactBatch::default() }
        } else {
            let sp = &self.ring[(sample_tick as usize) % RING];
            let sp = (sp.tick == sample_tick && sp.run_id == fb.run_id).then_some(sp);
            let dt = (sample_t - self.last_sample.2).max(0.0);
            self.last_sample = (fb.run_id, sample_tick, sample_t);
            self.det.update(fb, sp, dt)
        };
        batch.run_id = fb.run_id;
        batch
    }
}
