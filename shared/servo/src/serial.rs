//! Waiting on a serial port (a tty) with microsecond resolution.

use std::os::fd::RawFd;
use std::time::Instant;

/// Waits until bytes can be read from `fd` or `deadline` passes, to the microsecond. A
/// timed-out read of a serial port would build an error message (allocate), so the ports'
/// readers wait here first.
pub fn readable_before(fd: RawFd, deadline: Instant) -> bool {
    let left = deadline.saturating_duration_since(Instant::now());
    let mut pfd = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
    // ppoll, not poll: a timeout of microseconds (poll rounds up to whole milliseconds, which
    // at 500 Hz is half a period).
    let ts = libc::timespec {
        tv_sec: left.as_secs().min(i32::MAX as u64) as libc::time_t,
        tv_nsec: left.subsec_nanos() as libc::c_long,
    };
    // SAFETY: one valid pollfd for a descriptor the caller holds open and a valid timespec,
    // both for the call only; no signal mask is passed.
    let n = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
    n > 0 && pfd.revents & libc::POLLIN != 0
}
