//! Serial-line CAN: the ASCII protocol of Lawicel-compatible USB-CAN adapters (SLCAN:
//! CANable, CANtact, USBtin, Lawicel CANUSB), so that a bus can be reached through such an
//! adapter's tty without `slcand` and a SocketCAN interface.
//!
//! Every command ends in CR and is answered by CR (done) or BELL (0x07, refused); a
//! transmitted frame is answered by `z` CR. `Sn` sets one of nine standard bit rates, `O`
//! opens the channel, `C` closes it. An 11-bit data frame is `t` + 3 hex digits of ID + 1
//! digit of length + 2 hex digits per data byte, in both directions; an adapter with its
//! timestamps on (`Z1`) adds 4 hex digits of milliseconds to the frames it receives.
//! Extended and remote frames are not ours (CANopen and the MIT protocol use neither).

use std::io::{Read, Write};
use std::os::fd::AsRawFd;
use std::time::{Duration, Instant};

use crate::can::{CanTransport, Frame, TransportError};

/// The bit rates of the `Sn` command, bit/s, by `n`.
pub const BITRATES: [u32; 9] = [10_000, 20_000, 50_000, 100_000, 125_000, 250_000, 500_000, 800_000, 1_000_000];

/// Longest line of a data frame: `t`, ID, length, 8 bytes, timestamp, CR.
pub const MAX_LINE: usize = 1 + 3 + 1 + 16 + 4 + 1;

/// The BELL an adapter answers a command it refuses with.
pub const BELL: u8 = 0x07;

/// The `n` of the `Sn` command for `bitrate`, if it is a standard one.
pub fn bitrate_code(bitrate: u32) -> Option<u8> {
    BITRATES.iter().position(|&b| b == bitrate).map(|n| n as u8)
}

const HEX: &[u8; 16] = b"0123456789ABCDEF";

/// Writes the `t` line of `f` (CR included) into `out`; its length.
pub fn encode(f: &Frame, out: &mut [u8; MAX_LINE]) -> usize {
    out[0] = b't';
    out[1] = HEX[(f.id >> 8) as usize & 0x7];
    out[2] = HEX[(f.id >> 4) as usize & 0xF];
    out[3] = HEX[f.id as usize & 0xF];
    out[4] = b'0' + f.len;
    let mut n = 5;
    for &b in f.bytes() {
        out[n] = HEX[(b >> 4) as usize];
        out[n + 1] = HEX[(b & 0xF) as usize];
        n += 2;
    }
    out[n] = b'\r';
    n + 1
}

fn nibble(c: u8) -> Option<u8> {
    match c {
        b'0'..=b'9' => Some(c - b'0'),
        b'A'..=b'F' => Some(c - b'A' + 10),
        b'a'..=b'f' => Some(c - b'a' + 10),
        _ => None,
    }
}

fn hex(digits: &[u8]) -> Option<u32> {
    digits.iter().try_fold(0u32, |v, &c| Some(v << 4 | nibble(c)? as u32))
}

/// The frame of a `t` line (without its CR), with or without a timestamp; `None` for any
/// other line or a malformed one.
pub fn decode(line: &[u8]) -> Option<Frame> {
    if line.len() < 5 || line[0] != b't' {
        return None;
    }
    let id = hex(&line[1..4])? as u16;
    let len = nibble(line[4]).filter(|&l| l <= 8)? as usize;
    let end = 5 + 2 * len;
    if line.len() != end && line.len() != end + 4 {
        return None;
    }
    let mut data = [0u8; 8];
    for (k, d) in data.iter_mut().take(len).enumerate() {
        *d = hex(&line[5 + 2 * k..7 + 2 * k])? as u8;
    }
    if line.len() == end + 4 {
        hex(&line[end..])?;
    }
    Some(Frame::new(id, &data[..len]))
}

/// What one line from the other end is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Line {
    /// A data frame.
    Frame(Frame),
    /// An empty line or `z`/`Z`: a command done, a frame queued.
    Done,
    /// A BELL: a command refused.
    Refused,
    /// Anything else (a command, a version, a status, an extended or remote frame): its
    /// first two characters (0 past its end).
    Other([u8; 2]),
}

/// Bytes from the other end, cut into lines (no allocation).
#[derive(Debug, Clone)]
pub struct Lines {
    buf: [u8; 512],
    len: usize,
}

impl Default for Lines {
    fn default() -> Self {
        Self { buf: [0; 512], len: 0 }
    }
}

impl Lines {
    /// Room for more bytes; call [`Lines::filled`] with how many were written there.
    pub fn space(&mut self) -> &mut [u8] {
        if self.len == self.buf.len() {
            // A line longer than any of the protocol's: garbage, dropped.
            self.len = 0;
        }
        &mut self.buf[self.len..]
    }

    /// `n` bytes were written into [`Lines::space`].
    pub fn filled(&mut self, n: usize) {
        self.len = (self.len + n).min(self.buf.len());
    }

    /// Reads what has come on `port`, waiting until `deadline` for something: true when bytes
    /// came, false when none did by then.
    pub fn read_from<P: Read + AsRawFd>(&mut self, port: &mut P, deadline: Instant) -> std::io::Result<bool> {
        if !crate::serial::readable_before(port.as_raw_fd(), deadline) {
            return Ok(false);
        }
        let n = port.read(self.space())?;
        self.filled(n);
        Ok(n > 0)
    }

    /// The next complete line, if one has come.
    pub fn next_line(&mut self) -> Option<Line> {
        let end = self.buf[..self.len].iter().position(|&c| c == b'\r' || c == BELL)?;
        let line = match (self.buf[end], &self.buf[..end]) {
            (BELL, _) => Line::Refused,
            (_, b"" | b"z" | b"Z") => Line::Done,
            (_, l) => decode(l).map_or(Line::Other([l[0], l.get(1).copied().unwrap_or(0)]), Line::Frame),
        };
        self.buf.copy_within(end + 1..self.len, 0);
        self.len -= end + 1;
        Some(line)
    }
}

/// A CAN bus reached through a serial-line adapter.
pub struct Slcan {
    name: String,
    port: serialport::TTYPort,
    lines: Lines,
    refused: u64,
}

impl Slcan {
    /// Opens the adapter on tty `device` at `bitrate` (a standard one, [`BITRATES`]); `name`
    /// names the bus in logs.
    pub fn open(device: &str, bitrate: u32, name: &str) -> std::io::Result<Self> {
        let code = bitrate_code(bitrate).ok_or_else(|| {
            std::io::Error::other(format!("{bitrate} bit/s is not a bit rate of the serial-line CAN protocol"))
        })?;
        // The tty's own baud rate does not matter to a USB adapter; 115200 is the protocol's
        // usual one for a serial-wired adapter.
        let port = serialport::new(device, 115_200).timeout(Duration::from_millis(100)).open_native()?;
        let mut me = Self { name: name.to_owned(), port, lines: Lines::default(), refused: 0 };
        // End any half-written command, close the channel if it was open (an adapter that
        // was not open refuses: that is fine), then set the bit rate and open.
        me.port.write_all(b"\r\r\rC\r")?;
        me.settle(Duration::from_millis(50));
        me.command(&[b'S', b'0' + code], "set the bit rate")?;
        me.command(b"O", "open the channel")?;
        Ok(me)
    }

    /// Reads and drops what comes for `quiet`.
    fn settle(&mut self, quiet: Duration) {
        let end = Instant::now() + quiet;
        while self.fill(end) {}
        self.lines = Lines::default();
    }

    /// Sends a command and waits for its answer.
    fn command(&mut self, cmd: &[u8], what: &str) -> std::io::Result<()> {
        self.port.write_all(cmd)?;
        self.port.write_all(b"\r")?;
        let end = Instant::now() + Duration::from_millis(500);
        loop {
            while let Some(l) = self.lines.next_line() {
                match l {
                    Line::Done => return Ok(()),
                    Line::Refused => return Err(std::io::Error::other(format!("the adapter refused to {what}"))),
                    Line::Frame(_) | Line::Other(_) => {}
                }
            }
            if !self.fill(end) {
                return Err(std::io::Error::other(format!("the adapter did not answer (asked to {what})")));
            }
        }
    }

    /// Reads what has come, waiting until `deadline` for something; false when nothing came.
    fn fill(&mut self, deadline: Instant) -> bool {
        self.lines.read_from(&mut self.port, deadline).unwrap_or(false)
    }
}

impl CanTransport for Slcan {
    fn name(&self) -> &str {
        &self.name
    }

    fn send(&mut self, f: &Frame) -> Result<(), TransportError> {
        let mut line = [0u8; MAX_LINE];
        let n = encode(f, &mut line);
        self.port.write_all(&line[..n]).map_err(TransportError::Io)
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Frame>, TransportError> {
        let deadline = Instant::now() + timeout;
        loop {
            while let Some(l) = self.lines.next_line() {
                match l {
                    Line::Frame(f) => return Ok(Some(f)),
                    // A frame the adapter could not queue: the device it was for misses it,
                    // which its own failure count shows; the refusals are counted here.
                    Line::Refused => self.refused += 1,
                    Line::Done | Line::Other(_) => {}
                }
            }
            if !self.fill(deadline) {
                return Ok(None);
            }
        }
    }

    fn refused(&self) -> u64 {
        self.refused
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    // The protocol document's worked examples.
    #[test]
    fn frames_read_as_the_protocol_document_writes_them() {
        assert_eq!(decode(b"t0A70"), Some(Frame::new(0x0A7, &[])));
        assert_eq!(
            decode(b"t7FF81122334455667788"),
            Some(Frame::new(0x7FF, &[0x11, 0x22, 0x33, 0x44, 0x55, 0x66, 0x77, 0x88]))
        );
        // With the adapter's timestamp (0xA902 ms) after the data.
        assert_eq!(decode(b"t10021133A902"), Some(Frame::new(0x100, &[0x11, 0x33])));
        assert_eq!(decode(b"t4563112233"), Some(Frame::new(0x456, &[0x11, 0x22, 0x33])));
    }

    #[test]
    fn frames_are_written_as_the_protocol_document_writes_them() {
        let mut out = [0u8; MAX_LINE];
        let n = encode(&Frame::new(0x7FF, &[0x11, 0x22, 0x33, 0x44, 0x55, 0x66, 0x77, 0x88]), &mut out);
        assert_eq!(&out[..n], b"t7FF81122334455667788\r");
        let n = encode(&Frame::new(0x0A7, &[]), &mut out);
        assert_eq!(&out[..n], b"t0A70\r");
    }

    #[test]
    fn malformed_extended_and_remote_lines_are_not_frames() {
        for l in [&b"t12"[..], b"t1239", b"t12321", b"t123211G", b"T0C34567F20102", b"r1000", b"V1013", b"t1231112"] {
            assert_eq!(decode(l), None, "{}", String::from_utf8_lossy(l));
        }
    }

    #[test]
    fn lines_split_answers_refusals_and_frames_across_reads() {
        let mut l = Lines::default();
        for chunk in [&b"\rz\r\x07t12"[..], b"3111\rV1013\r"] {
            let s = l.space();
            s[..chunk.len()].copy_from_slice(chunk);
            l.filled(chunk.len());
        }
        let got: Vec<Line> = std::iter::from_fn(|| l.next_line()).collect();
        assert_eq!(
            got,
            [Line::Done, Line::Done, Line::Refused, Line::Frame(Frame::new(0x123, &[0x11])), Line::Other(*b"V1")]
        );
    }

    #[test]
    fn the_nine_standard_bit_rates() {
        assert_eq!(bitrate_code(1_000_000), Some(8));
        assert_eq!(bitrate_code(10_000), Some(0));
        assert_eq!(bitrate_code(500_000), Some(6));
        assert_eq!(bitrate_code(83_333), None);
    }
}
