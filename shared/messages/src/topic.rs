//! Service names, built from the stack's instance name.

/// The stack's services.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Topic {
    /// [`Setpoints`], coordinator → servo bridge, logger.
    Setpoints,
    /// [`Feedback`], servo bridge → contact monitor, coordinator, logger.
    Feedback,
    /// [`ContactBatch`], contact monitor → coordinator, logger.
    Contacts,
    /// [`GaitEvent`], coordinator → logger, front door.
    GaitEvents,
    /// [`Health`], every process → logger, front door; in lockstep also the front door's
    /// progress → coordinator.
    Health,
    /// [`Command`] / [`CommandReply`], operator → coordinator.
    Commands,
    /// [`CoordinatorConfig`], coordinator → logger.
    Config,
}

impl Topic {
    /// Every publish-subscribe topic (what the logger records).
    pub const RECORDED: [Topic; 6] =
        [Topic::Setpoints, Topic::Feedback, Topic::Contacts, Topic::GaitEvents, Topic::Health, Topic::Config];

    /// Short name, as in recordings.
    pub fn name(self) -> &'static str {
        match self {
            Topic::Setpoints => "setpoints",
            Topic::Feedback => "feedback",
            Topic::Contacts => "contacts",
            Topic::GaitEvents => "gait_events",
            Topic::Health => "health",
            Topic::Commands => "commands",
            Topic::Config => "config",
        }
    }

    /// The iceoryx2 service name of this topic for stack `instance`.
    pub fn service(self, instance: &str) -> String {
        format!("wavecrab/{instance}/{}", self.name())
    }

    /// The logger's relay of this topic to observers (`top`, `run`, bench, telemetry).
    pub fn observed(self, instance: &str) -> String {
        format!("wavecrab/{instance}/observe/{}", self.name())
    }

    /// The processes that read this topic directly, one place each (the coordinator reads
    /// feedback twice while it starts: its pose measurement and its loop). Nothing else may
    /// join: a reader that joins is connected inside the publisher's next tick. Observers
    /// read [`Topic::observed`].
    pub fn readers(self) -> &'static [&'static str] {
        match self {
            Topic::Setpoints => &["servo-bridge", "contact-monitor", "logger"],
            Topic::Feedback => &["coordinator (start)", "coordinator", "contact-monitor", "logger"],
            Topic::Contacts => &["coordinator", "logger"],
            Topic::GaitEvents => &["logger"],
            Topic::Health => &[
                "coordinator (its start; in lockstep, the logger's and the front door's progress; in real time, its command thread: whether the bridge refuses its run)",
                "servo-bridge",
                "logger",
            ],
            Topic::Commands => &["coordinator"],
            Topic::Config => &["servo-bridge", "logger"],
        }
    }

    /// How many processes may publish on this topic's service at once: health has the four
    /// services and, in lockstep, the front door (its progress); the others fewer.
    pub fn publishers(self) -> usize {
        match self {
            Topic::Health => 5,
            _ => 4,
        }
    }

    /// Samples a reader of this topic may fall behind before the oldest are overwritten (and
    /// counted as lost). The per-tick topics hold 4096 ticks (8 s at 500 Hz, 2 s at 2 kHz:
    /// what a logger stalled on its disk may need); health (10 Hz) 64, 6 s; gait events,
    /// a few a second, 512; config, once a run, 16. Every publisher's shared memory is
    /// readers x buffer x payload, and a memory-locked process keeps all it maps resident.
    pub fn buffer(self) -> usize {
        match self {
            Topic::Setpoints | Topic::Feedback | Topic::Contacts => 4096,
            Topic::GaitEvents => 512,
            Topic::Health => 64,
            Topic::Commands | Topic::Config => 16,
        }
    }

    /// How many readers may subscribe to this topic's service at once.
    pub fn reader_slots(self) -> usize {
        self.readers().len()
    }

    /// The event service that wakes the receivers of this topic.
    pub fn wakeup(self, instance: &str) -> String {
        format!("wavecrab/{instance}/{}/wakeup", self.name())
    }
}

/// A valid instance name: 1-32 characters of `[a-z0-9_-]`.
pub fn check_instance(name: &str) -> Result<(), String> {
    if name.is_empty()
        || name.len() > 32
        || !name.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'_')
    {
        return Err(format!("instance name must be 1-32 characters of a-z, 0-9, '-' or '_', got {name:?}"));
    }
    Ok(())
}
