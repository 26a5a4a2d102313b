//! CAN frames and the transports that carry them: SocketCAN, an in-memory bus with emulated
//! devices, a logging wrapper writing can-utils `candump -l` lines, and a replay transport
//! reading such a log.

use std::collections::VecDeque;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// A classic CAN data frame with an 11-bit identifier (CANopen and the MIT protocol use
/// only these).
#[derive(Clone, Copy, PartialEq, Eq, Default)]
pub struct Frame {
    /// 11-bit identifier.
    pub id: u16,
    /// Data length, 0 to 8.
    pub len: u8,
    /// Data (bytes past `len` are zero).
    pub data: [u8; 8],
}

impl std::fmt::Debug for Frame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:03X}#", self.id)?;
        for b in self.bytes() {
            write!(f, "{b:02X}")?;
        }
        Ok(())
    }
}

impl Frame {
    /// A frame; `data` longer than 8 bytes is cut.
    pub fn new(id: u16, data: &[u8]) -> Self {
        let n = data.len().min(8);
        let mut d = [0; 8];
        d[..n].copy_from_slice(&data[..n]);
        Self { id: id & 0x7FF, len: n as u8, data: d }
    }

    /// The data bytes.
    pub fn bytes(&self) -> &[u8] {
        &self.data[..self.len as usize]
    }
}

/// Worst-case bits on the wire of a classic data frame with an 11-bit identifier and `len`
/// data bytes, bit stuffing included: 8n + 47 + floor((34 + 8n - 1) / 4) (34 stuffable bits
/// of header and CRC, 13 that are not: delimiters, ACK, end of frame and intermission).
pub fn frame_bits_worst(len: usize) -> u32 {
    let n = len as u32 * 8;
    n + 47 + (34 + n - 1) / 4
}

/// Why a transport failed.
#[derive(Debug)]
pub enum TransportError {
    /// The operating system refused (the interface is down, the socket closed).
    Io(std::io::Error),
    /// A replayed log does not match what the backend sends: the 1-based line, what the log
    /// has there and what was sent.
    Diverged {
        /// Line of the log.
        line: usize,
        /// The log's frame (None: the log ended).
        expected: Option<Frame>,
        /// The frame sent.
        sent: Frame,
    },
}

impl std::fmt::Display for TransportError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Io(e) => write!(f, "{e}"),
            Self::Diverged { line, expected: Some(x), sent } => {
                write!(f, "replay diverged at line {line}: the log sends {x:?}, the backend sent {sent:?}")
            }
            Self::Diverged { line, expected: None, sent } => {
                write!(f, "replay ended at line {line}: the backend sent {sent:?} past the end of the log")
            }
        }
    }
}

impl std::error::Error for TransportError {}

/// A CAN bus as the backend sees it.
pub trait CanTransport {
    /// Interface name (for logs).
    fn name(&self) -> &str;
    /// Queues one frame for transmission.
    fn send(&mut self, f: &Frame) -> Result<(), TransportError>;
    /// The next received frame, waiting up to `timeout`; `None` when none came.
    fn recv(&mut self, timeout: Duration) -> Result<Option<Frame>, TransportError>;
    /// Frames a logging transport could not write to its log (0 for the others).
    fn log_dropped(&self) -> u64 {
        0
    }
    /// Frames the adapter refused to send (a serial-line adapter's BELL; 0 for the others).
    fn refused(&self) -> u64 {
        0
    }
}

/// A device on an in-memory bus: sees every frame the host sends and answers into `out`.
pub trait CanDevice {
    /// Handles one frame from the host.
    fn on_frame(&mut self, f: &Frame, out: &mut Outbox);
    /// Called between frames, with the time, for what a device does by its own clock (a
    /// heartbeat consumer's timeout).
    fn poll(&mut self, _now: std::time::Instant, _out: &mut Outbox) {}
}

impl<T: CanDevice + ?Sized> CanDevice for Box<T> {
    fn on_frame(&mut self, f: &Frame, out: &mut Outbox) {
        (**self).on_frame(f, out)
    }
    fn poll(&mut self, now: std::time::Instant, out: &mut Outbox) {
        (**self).poll(now, out)
    }
}

/// Where an emulated device puts the frames it sends.
#[derive(Default)]
pub struct Outbox {
    now: VecDeque<Frame>,
    /// Frames held back until the host has sent this many more frames.
    later: VecDeque<(u32, Frame)>,
}

impl Outbox {
    /// Sends a frame at once.
    pub fn send(&mut self, f: Frame) {
        self.now.push_back(f);
    }

    /// Takes the oldest frame sent at once.
    pub fn pop(&mut self) -> Option<Frame> {
        self.now.pop_front()
    }

    /// The host sent a frame: late frames move one frame closer.
    pub fn host_frame(&mut self) {
        for _ in 0..self.later.len() {
            let (n, g) = self.later.pop_front().expect("counted");
            if n <= 1 {
                self.now.push_back(g);
            } else {
                self.later.push_back((n - 1, g));
            }
        }
    }

    /// Sends a frame after the host has sent `host_frames` more frames (a late reply).
    pub fn send_late(&mut self, host_frames: u32, f: Frame) {
        self.later.push_back((host_frames, f));
    }
}

/// An in-memory CAN bus: the host's frames go to every device synchronously; their replies
/// queue for the host. Deterministic and allocation-free once its queues have grown.
pub struct MemoryBus {
    name: String,
    devices: Vec<Box<dyn CanDevice>>,
    out: Outbox,
}

impl MemoryBus {
    /// An empty bus called `name`.
    pub fn new(name: &str) -> Self {
        Self {
            name: name.to_owned(),
            devices: Vec::new(),
            out: Outbox { now: VecDeque::with_capacity(1024), later: VecDeque::with_capacity(1024) },
        }
    }

    /// Attaches a device.
    pub fn attach(&mut self, d: Box<dyn CanDevice>) {
        self.devices.push(d);
    }
}

impl CanTransport for MemoryBus {
    fn name(&self) -> &str {
        &self.name
    }

    fn send(&mut self, f: &Frame) -> Result<(), TransportError> {
        self.out.host_frame();
        for d in &mut self.devices {
            d.on_frame(f, &mut self.out);
        }
        Ok(())
    }

    fn recv(&mut self, _timeout: Duration) -> Result<Option<Frame>, TransportError> {
        // The devices' own clocks run between frames (a heartbeat consumer's timeout).
        let now = std::time::Instant::now();
        for d in &mut self.devices {
            d.poll(now, &mut self.out);
        }
        Ok(self.out.now.pop_front())
    }
}

/// A SocketCAN interface (`can0`, `vcan0`).
pub struct SocketCan {
    name: String,
    sock: socketcan::CanSocket,
}

impl SocketCan {
    /// Opens interface `name`.
    pub fn open(name: &str) -> std::io::Result<Self> {
        use socketcan::Socket;
        let sock = socketcan::CanSocket::open(name)?;
        Ok(Self { name: name.to_owned(), sock })
    }
}

fn to_socketcan(f: &Frame) -> socketcan::CanFrame {
    use socketcan::EmbeddedFrame;
    let id = socketcan::StandardId::new(f.id).expect("11-bit");
    socketcan::CanFrame::new(id, f.bytes()).expect("at most 8 bytes")
}

fn from_socketcan(f: &socketcan::CanFrame) -> Option<Frame> {
    use socketcan::{EmbeddedFrame, Frame as _};
    match f {
        socketcan::CanFrame::Data(d) if !d.is_extended() => Some(Frame::new(d.raw_id() as u16, d.data())),
        _ => None,
    }
}

impl CanTransport for SocketCan {
    fn name(&self) -> &str {
        &self.name
    }

    fn send(&mut self, f: &Frame) -> Result<(), TransportError> {
        use socketcan::Socket;
        self.sock.write_frame(&to_socketcan(f)).map_err(TransportError::Io)
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Frame>, TransportError> {
        use socketcan::Socket;
        loop {
            match self.sock.read_frame_timeout(timeout) {
                Ok(f) => {
                    if let Some(g) = from_socketcan(&f) {
                        return Ok(Some(g));
                    }
                    // Remote, error and extended frames are not ours: keep reading.
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut || e.kind() == std::io::ErrorKind::WouldBlock => {
                    return Ok(None)
                }
                Err(e) => return Err(TransportError::Io(e)),
            }
        }
    }
}

/// Which way a logged frame went.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// Sent by this host.
    Sent,
    /// Received from the bus.
    Received,
}

/// One `candump -l` line: `(seconds.micros) iface ID#DATA`, with the direction (` T` sent,
/// ` R` received) after it as `candump -x` adds it.
pub fn candump_line(t_us: u64, iface: &str, f: &Frame, dir: Direction) -> String {
    let rec = socketcan::dump::CanDumpRecord {
        t_us,
        device: iface.to_owned(),
        frame: to_socketcan(f).into(),
        direction: Some(match dir {
            Direction::Sent => socketcan::dump::Direction::Transmitted,
            Direction::Received => socketcan::dump::Direction::Received,
        }),
    };
    rec.to_string()
}

/// Wraps a transport and logs every frame sent and received in `candump -l` format. The
/// frames go through a bounded queue to a writer thread, so the cycle never formats or
/// writes; frames that do not fit the queue are counted ([`Logged::dropped`]).
pub struct Logged<T> {
    inner: T,
    tx: Option<crossbeam_channel::Sender<(u64, Direction, Frame)>>,
    writer: Option<std::thread::JoinHandle<std::io::Result<()>>>,
    dropped: u64,
}

impl<T: CanTransport> Logged<T> {
    /// Logs `inner`'s traffic into a new file at `path` (an existing file is an error: logs
    /// are never overwritten).
    pub fn new(inner: T, path: &Path) -> std::io::Result<Self> {
        let file = std::fs::OpenOptions::new().write(true).create_new(true).open(path)?;
        let (tx, rx) = crossbeam_channel::bounded::<(u64, Direction, Frame)>(65_536);
        let iface = inner.name().to_owned();
        let writer = wavecrab_rt::spawn_housekeeping("candump-log", move || -> std::io::Result<()> {
            let mut w = std::io::BufWriter::new(file);
            while let Ok((t, d, f)) = rx.recv() {
                writeln!(w, "{}", candump_line(t, &iface, &f, d))?;
                if rx.is_empty() {
                    w.flush()?;
                }
            }
            w.flush()
        })?;
        Ok(Self { inner, tx: Some(tx), writer: Some(writer), dropped: 0 })
    }

    fn log(&mut self, d: Direction, f: &Frame) {
        let t_us = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_micros() as u64)
            .unwrap_or(0);
        if let Some(tx) = &self.tx {
            if tx.try_send((t_us, d, *f)).is_err() {
                self.dropped += 1;
            }
        }
    }
}

impl<T> Drop for Logged<T> {
    fn drop(&mut self) {
        self.tx = None;
        if let Some(w) = self.writer.take() {
            let _ = w.join();
        }
    }
}

impl<T: CanTransport> CanTransport for Logged<T> {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn send(&mut self, f: &Frame) -> Result<(), TransportError> {
        self.log(Direction::Sent, f);
        self.inner.send(f)
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Frame>, TransportError> {
        let r = self.inner.recv(timeout)?;
        if let Some(f) = &r {
            self.log(Direction::Received, f);
        }
        Ok(r)
    }

    /// Frames that could not be logged (the writer fell behind).
    fn log_dropped(&self) -> u64 {
        self.dropped
    }

    fn refused(&self) -> u64 {
        self.inner.refused()
    }
}

/// Plays a `candump -l` log back: the backend's frames must match the log's sent frames in
/// order, and the frames the log received are handed to it in order. A line without a
/// direction counts as sent when `sent_by_host` says its ID is one the host transmits.
pub struct Replay {
    name: String,
    frames: Vec<(usize, Direction, Frame)>,
    next: usize,
}

/// Why a log could not be read.
#[derive(Debug)]
pub struct LogError {
    /// The file.
    pub path: PathBuf,
    /// 1-based line (0: the file as a whole).
    pub line: usize,
    /// What is wrong.
    pub message: String,
}

impl std::fmt::Display for LogError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}: {}", self.path.display(), self.line, self.message)
    }
}

impl std::error::Error for LogError {}

impl Replay {
    /// Reads the lines of `iface` from the log at `path`.
    pub fn open(path: &Path, iface: &str, sent_by_host: impl Fn(u16) -> bool) -> Result<Self, LogError> {
        let err = |line, message: String| LogError { path: path.to_owned(), line, message };
        let text = std::fs::read_to_string(path).map_err(|e| err(0, e.to_string()))?;
        let mut frames = Vec::new();
        for (i, l) in text.lines().enumerate() {
            if l.trim().is_empty() {
                continue;
            }
            let mut reader = socketcan::dump::Reader::from_reader(l.as_bytes());
            let rec = reader
                .next_record()
                .map_err(|e| err(i + 1, format!("not a candump log line ({e:?}): {l}")))?
                .ok_or_else(|| err(i + 1, "empty".into()))?;
            if rec.device != iface {
                continue;
            }
            let f = match rec.frame {
                socketcan::CanAnyFrame::Normal(d) => {
                    from_socketcan(&socketcan::CanFrame::Data(d)).ok_or_else(|| err(i + 1, "extended ID".into()))?
                }
                _ => continue,
            };
            let dir = match rec.direction {
                Some(socketcan::dump::Direction::Transmitted) => Direction::Sent,
                Some(socketcan::dump::Direction::Received) => Direction::Received,
                None if sent_by_host(f.id) => Direction::Sent,
                None => Direction::Received,
            };
            frames.push((i + 1, dir, f));
        }
        Ok(Self { name: iface.to_owned(), frames, next: 0 })
    }

    /// Whether every frame of the log was played.
    pub fn finished(&self) -> bool {
        self.next == self.frames.len()
    }
}

impl CanTransport for Replay {
    fn name(&self) -> &str {
        &self.name
    }

    fn send(&mut self, f: &Frame) -> Result<(), TransportError> {
        // Frames the log received that the backend did not wait for are skipped.
        while let Some((_, Direction::Received, _)) = self.frames.get(self.next) {
            self.next += 1;
        }
        match self.frames.get(self.next) {
            Some((_, _, g)) if g == f => {
                self.next += 1;
                Ok(())
            }
            Some((line, _, g)) => Err(TransportError::Diverged { line: *line, expected: Some(*g), sent: *f }),
            None => Err(TransportError::Diverged {
                line: self.frames.last().map(|x| x.0 + 1).unwrap_or(1),
                expected: None,
                sent: *f,
            }),
        }
    }

    fn recv(&mut self, _timeout: Duration) -> Result<Option<Frame>, TransportError> {
        match self.frames.get(self.next) {
            Some((_, Direction::Received, f)) => {
                self.next += 1;
                Ok(Some(*f))
            }
            _ => Ok(None),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn worst_case_frame_lengths_follow_the_stuffing_bound() {
        // 0 bytes: 47 + 8 = 55 bits; 8 bytes: 64 + 47 + 24 = 135 bits.
        assert_eq!(frame_bits_worst(0), 55);
        assert_eq!(frame_bits_worst(6), 115);
        assert_eq!(frame_bits_worst(8), 135);
    }

    #[test]
    fn candump_lines_have_the_log_format() {
        let f = Frame::new(0x123, &[0xDE, 0xAD, 0xBE, 0xEF]);
        assert_eq!(
            candump_line(1_436_509_052_249_713, "can0", &f, Direction::Sent),
            "(1436509052.249713) can0 123#DEADBEEF T"
        );
        assert_eq!(candump_line(5, "vcan0", &Frame::new(0x80, &[]), Direction::Received), "(0.000005) vcan0 080# R");
    }

    struct Echo;
    impl CanDevice for Echo {
        fn on_frame(&mut self, f: &Frame, out: &mut Outbox) {
            out.send(Frame::new(f.id + 1, f.bytes()));
            out.send_late(2, Frame::new(0x700, &[f.data[0]]));
        }
    }

    #[test]
    fn a_log_replays_and_a_divergence_names_its_line() {
        let dir = wavecrab_testkit::scratch();
        let path = dir.path().join("bus.log");
        let mut got = Vec::new();
        {
            let mut bus = MemoryBus::new("can0");
            bus.attach(Box::new(Echo));
            let mut t = Logged::new(bus, &path).unwrap();
            for k in 0..3u8 {
                t.send(&Frame::new(0x10, &[k])).unwrap();
                while let Some(f) = t.recv(Duration::ZERO).unwrap() {
                    got.push(f);
                }
            }
            assert_eq!(t.log_dropped(), 0);
            assert!(Logged::new(MemoryBus::new("can0"), &path).is_err(), "a log is never overwritten");
        }
        // Late replies come after two more host frames.
        assert_eq!(got.iter().filter(|f| f.id == 0x700).count(), 1);
        let mut r = Replay::open(&path, "can0", |_| false).unwrap();
        let mut again = Vec::new();
        for k in 0..3u8 {
            r.send(&Frame::new(0x10, &[k])).unwrap();
            while let Some(f) = r.recv(Duration::ZERO).unwrap() {
                again.push(f);
            }
        }
        assert_eq!(got, again);
        assert!(r.finished());
        let mut r = Replay::open(&path, "can0", |_| false).unwrap();
        r.send(&Frame::new(0x10, &[0])).unwrap();
        let e = r.send(&Frame::new(0x10, &[9])).unwrap_err().to_string();
        assert!(e.contains("line 3") && e.contains("010#01") && e.contains("010#09"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
