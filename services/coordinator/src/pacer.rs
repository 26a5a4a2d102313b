//! Lockstep pacing: nothing paces a lockstep walk but the stack, so the coordinator keeps
//! within reach of the processes that must see every sample (the logger's recording, the
//! front door's measurements), by the progress their health reports.

use std::time::{Duration, Instant};

use wavecrab_messages::{Health, VERSION};

/// Lockstep: the most ticks the coordinator runs ahead of the logger's recording (half the
/// per-tick topics' buffer; the logger reports its progress every 512 ticks).
pub(crate) const LOGGER_LEAD: u64 = 2048;

/// Lockstep: the most ticks the coordinator runs ahead of what the front door has measured
/// (half the observers' buffer of the logger's relay, which it reads; it reports its
/// progress after each read).
pub(crate) const FRONT_DOOR_LEAD: u64 = wavecrab_messages::ipc::OBSERVER_BUFFER as u64 / 2;

/// Lockstep: a process the walk waits for, by the progress (tick) its health reports.
pub(crate) struct Pacer {
    process: u8,
    lead: u64,
    tick: u64,
    seen: Instant,
    waiting: bool,
}

impl Pacer {
    pub(crate) fn new(process: u8, lead: u64) -> Self {
        Pacer { process, lead, tick: 0, seen: Instant::now(), waiting: false }
    }

    pub(crate) fn heard(&mut self, h: &Health) {
        if h.version == VERSION && h.process == self.process {
            self.tick = h.tick;
            self.seen = Instant::now();
        }
    }

    /// Whether tick `tick` waits for this process: once more than `lead` ahead of it, until
    /// back within half of that. One never heard from is not waited for, nor one silent for
    /// a second (killed, restarting): the walk goes on, as in real time.
    pub(crate) fn holds(&mut self, tick: u64) -> bool {
        self.waiting = self.tick > 0
            && tick > self.tick + self.lead / 2
            && (tick > self.tick + self.lead || self.waiting)
            && self.seen.elapsed() < Duration::from_secs(1);
        self.waiting
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wavecrab_messages::process;

    fn progress(process: u8, tick: u64) -> Health {
        Health { version: VERSION, process, tick, ..Health::default() }
    }

    #[test]
    fn a_lockstep_walk_waits_for_a_process_that_fell_a_lead_behind_until_half_of_it_is_made_up() {
        let mut p = Pacer::new(process::FRONT_DOOR, 512);
        assert!(!p.holds(100_000), "one never heard from is not waited for");
        p.heard(&progress(process::LOGGER, 90_000));
        p.heard(&Health { version: VERSION + 1, ..progress(process::FRONT_DOOR, 90_000) });
        assert!(!p.holds(100_000), "only its own health, of this protocol, counts");
        p.heard(&progress(process::FRONT_DOOR, 1000));
        assert!(!p.holds(1512), "within its lead");
        assert!(p.holds(1513), "more than its lead ahead");
        p.heard(&progress(process::FRONT_DOOR, 1200));
        assert!(p.holds(1513), "still more than half the lead ahead");
        p.heard(&progress(process::FRONT_DOOR, 1257));
        assert!(!p.holds(1513), "back within half of it");
        assert!(!p.holds(1700), "and it waits again only past the whole lead");
    }
}
