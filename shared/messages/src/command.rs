//! Operator commands and their replies (request-response).

use iceoryx2::prelude::*;

use crate::VERSION;

/// Operator requests (service [`Topic::Commands`], request-response).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct Command {
    /// [`VERSION`].
    pub version: u32,
    /// [`command_kind`].
    pub kind: u8,
    /// Value for set commands (mm/s, degrees).
    pub value: f64,
}

/// Kinds of [`Command`].
pub mod command_kind {
    /// Start (or resume after a stop).
    pub const START: u8 = 1;
    /// Stop at the next four-leg stance and hold.
    pub const STOP: u8 = 2;
    /// Set the body speed, mm/s, at the next cycle boundary.
    pub const SET_SPEED: u8 = 3;
    /// Set the crab angle, degrees: stop at the next four-leg stance, reposition, walk on.
    pub const SET_CRAB_ANGLE: u8 = 4;
    /// Not an operator command, recorded as an engine input: contact feedback lost (value 1)
    /// or back (value 0); see `Engine::assume_ground`.
    pub const ASSUME_GROUND: u8 = 5;
}

/// Reply to a [`Command`].
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct CommandReply {
    /// [`VERSION`].
    pub version: u32,
    /// 1 accepted, 0 rejected.
    pub accepted: u8,
    /// Bytes used in `reason`.
    pub reason_len: u32,
    /// Why it was rejected (UTF-8).
    pub reason: [u8; 192],
}

impl Default for CommandReply {
    fn default() -> Self {
        Self { version: VERSION, accepted: 0, reason_len: 0, reason: [0; 192] }
    }
}

impl CommandReply {
    /// A reply with a reason (cut to fit).
    pub fn new(accepted: bool, reason: &str) -> Self {
        let mut r = Self { accepted: accepted as u8, ..Self::default() };
        let mut n = reason.len().min(r.reason.len());
        while !reason.is_char_boundary(n) {
            n -= 1;
        }
        r.reason[..n].copy_from_slice(&reason.as_bytes()[..n]);
        r.reason_len = n as u32;
        r
    }

    /// The reason text.
    pub fn reason(&self) -> &str {
        let n = (self.reason_len as usize).min(self.reason.len());
        core::str::from_utf8(&self.reason[..n]).unwrap_or("")
    }
}
