//! An emulated serial-line CAN adapter (the Lawicel/SLCAN protocol of `wavecrab_servo::slcan`)
//! on the master end of a pty: the host's side is the adapter's tty, the emulated devices
//! are on its CAN bus.

use std::io::Write;
use std::time::{Duration, Instant};

use wavecrab_servo::can::{CanTransport, Frame, TransportError};
use wavecrab_servo::slcan::{self, Line, Lines, BELL};

/// An adapter on `port` (the pty's master end), its channel closed until the host opens it.
pub struct SlcanAdapter {
    name: String,
    port: std::fs::File,
    lines: Lines,
    open: bool,
    bitrate: Option<u32>,
}

impl SlcanAdapter {
    /// An adapter whose tty is the other end of `port`, on bus `name` (for logs).
    pub fn new(port: std::fs::File, name: &str) -> Self {
        Self { name: name.to_owned(), port, lines: Lines::default(), open: false, bitrate: None }
    }

    /// The bit rate the host set (`Sn`), bit/s.
    pub fn bitrate(&self) -> Option<u32> {
        self.bitrate
    }

    fn answer(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        match self.port.write_all(bytes) {
            // Nobody at the tty (the host has not opened it, or died): nothing to answer to.
            Err(e) if e.raw_os_error() == Some(libc::EIO) => Ok(()),
            r => r,
        }
    }

    /// One command of the host's; the frame it transmits, if it is one.
    fn command(&mut self, l: Line) -> std::io::Result<Option<Frame>> {
        let ok: &[u8] = b"\r";
        match l {
            Line::Frame(f) if self.open => {
                self.answer(b"z\r")?;
                return Ok(Some(f));
            }
            Line::Other([b'O', 0]) if self.bitrate.is_some() && !self.open => {
                self.open = true;
                self.answer(ok)?;
            }
            Line::Other([b'C', 0]) if self.open => {
                self.open = false;
                self.answer(ok)?;
            }
            Line::Other([b'S', c @ b'0'..=b'8']) if !self.open => {
                self.bitrate = Some(slcan::BITRATES[(c - b'0') as usize]);
                self.answer(ok)?;
            }
            Line::Other([b'V', 0]) => self.answer(b"V1013\r")?,
            // An empty command, a frame while closed, setup while open, anything unknown.
            _ => self.answer(&[BELL])?,
        }
        Ok(None)
    }

    /// Reads what the host wrote, waiting until `deadline`; false when nothing came.
    fn fill(&mut self, deadline: Instant) -> bool {
        match self.lines.read_from(&mut self.port, deadline) {
            Ok(true) => true,
            // Nothing by the deadline; or the tty is closed (the host died, or has not opened
            // it yet: a hang-up that ends the wait at once, or EIO): the bus stays quiet until
            // the deadline and its devices keep running, as on the robot.
            _ => {
                std::thread::sleep(deadline.saturating_duration_since(Instant::now()));
                false
            }
        }
    }
}

impl CanTransport for SlcanAdapter {
    fn name(&self) -> &str {
        &self.name
    }

    fn send(&mut self, f: &Frame) -> Result<(), TransportError> {
        if !self.open {
            return Ok(());
        }
        let mut line = [0u8; slcan::MAX_LINE];
        let n = slcan::encode(f, &mut line);
        self.answer(&line[..n]).map_err(TransportError::Io)
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Frame>, TransportError> {
        let deadline = Instant::now() + timeout;
        loop {
            while let Some(l) = self.lines.next_line() {
                if let Some(f) = self.command(l).map_err(TransportError::Io)? {
                    return Ok(Some(f));
                }
            }
            if !self.fill(deadline) {
                return Ok(None);
            }
        }
    }
}
