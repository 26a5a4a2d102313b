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
    /// [`Health`], every process → logger, front door.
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
