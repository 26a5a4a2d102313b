//! # wavecrab-recording
//!
//! The stack's recording format, written by the logger and read by `wavecrab log`, `replay`
//! and `plot`:
//!
//! - an [MCAP](https://mcap.dev) file, zstd-compressed chunks (older recordings: LZ4; both
//!   read back);
//! - one channel per topic, message encoding `json`, schema encoding `jsonschema` (the schema
//!   is derived from the payload type, with its documentation, so viewers such as Foxglove
//!   show every field by name and unit);
//! - message log time: the logger's wall clock on receipt; publish time: the publisher's
//!   wall clock (both ns since the Unix epoch); sequence: the coordinator tick for per-tick
//!   topics (modulo 2^32), the event number for gait events, a per-channel count otherwise;
//! - channel [`HEADER_TOPIC`]: one [`Header`] message first (software version, machine
//!   fingerprint, scenario text, the processes' settings);
//! - channel [`DROPS_TOPIC`]: the logger's running count of lost samples per topic
//!   ([`Drops`]), about once a second and at the end.
//!
//! A file is flushed at the end of every chunk; the logger ends a chunk on a timer, so after
//! a crash everything older than that timer is in the file. [`read`] takes what is there and
//! says whether (and where) the file was cut short.

#![forbid(unsafe_code)]
#![warn(missing_docs)]

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

mod mcap_out;
use mcap_out::McapOut;

/// Topic of the recording's header.
pub const HEADER_TOPIC: &str = "header";
/// Topic of the logger's drop counts.
pub const DROPS_TOPIC: &str = "logger_drops";
/// Value of [`Header::format`].
pub const FORMAT: &str = "wavecrab-mcap";
/// Version of the layout described here.
pub const FORMAT_VERSION: u32 = 1;

/// First message of every recording (and of every part of a rotated one).
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema, PartialEq)]
pub struct Header {
    /// [`FORMAT`].
    pub format: String,
    /// [`FORMAT_VERSION`].
    pub format_version: u32,
    /// Version of the wavecrab software that recorded it.
    pub software_version: String,
    /// Message protocol version (wavecrab-messages `VERSION`).
    pub protocol_version: u32,
    /// Stack instance.
    pub instance: String,
    /// Scenario name.
    pub scenario_name: String,
    /// Scenario file as given to the processes.
    pub scenario_file: String,
    /// The scenario file's text (gait parameters, plant, terrain).
    pub scenario_toml: String,
    /// Command-line settings of each process, by process name (without `--instance`).
    pub processes: BTreeMap<String, Vec<String>>,
    /// The machine it was recorded on.
    #[schemars(with = "serde_json::Value")]
    pub fingerprint: wavecrab_rt::Fingerprint,
    /// Wall-clock start of the recording, ns since the Unix epoch.
    pub started_ns: u64,
    /// Part number of a rotated recording, from 0.
    pub part: u32,
}

/// Samples the logger lost, per topic, since it started (topic [`DROPS_TOPIC`]).
#[derive(Debug, Clone, Default, Serialize, Deserialize, JsonSchema, PartialEq)]
pub struct Drops {
    /// Lost samples by topic (found from gaps in tick or event numbers).
    pub per_topic: BTreeMap<String, u64>,
    /// Sum over topics.
    pub total: u64,
}

/// An error reading or writing a recording, naming the file.
#[derive(Debug)]
pub struct Error {
    /// The file.
    pub path: PathBuf,
    /// What went wrong.
    pub what: String,
}

impl std::fmt::Display for Error {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.path.display(), self.what)
    }
}

impl std::error::Error for Error {}

fn error(path: &Path, what: impl std::fmt::Display) -> Error {
    Error { path: path.to_owned(), what: what.to_string() }
}

/// When the writer starts a new part.
#[derive(Debug, Clone, Copy)]
pub struct Rotation {
    /// Start a new part once a part holds this many bytes (0: never).
    pub max_bytes: u64,
    /// Start a new part after this long (`None`: never).
    pub max_duration: Option<Duration>,
}

impl Default for Rotation {
    fn default() -> Self {
        Self { max_bytes: 1 << 30, max_duration: None }
    }
}

/// The file of part `n` of recording `path`: `path` itself for part 0, else
/// `<stem>.<n>.<extension>` beside it.
pub fn part_path(path: &Path, n: u32) -> PathBuf {
    if n == 0 {
        return path.to_owned();
    }
    let (stem, ext) = stem_and_extension(path);
    path.with_file_name(format!("{stem}.{n}.{ext}"))
}

/// `path` when neither it nor its rotation parts exist, else the first free
/// `<stem>-N.<extension>` beside it (N from 2): a recording is never overwritten.
pub fn free_path(path: &Path) -> PathBuf {
    let taken = |p: &Path| p.exists() || part_path(p, 1).exists();
    if !taken(path) {
        return path.to_owned();
    }
    let (stem, ext) = stem_and_extension(path);
    (2u32..).map(|n| path.with_file_name(format!("{stem}-{n}.{ext}"))).find(|p| !taken(p)).expect("a free file name")
}

fn stem_and_extension(path: &Path) -> (String, String) {
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let ext = path.extension().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "mcap".into());
    (stem, ext)
}

struct Channel {
    id: u16,
    count: u32,
    /// Schema name and text, to declare the channel again in the next part.
    schema_name: String,
    schema: Vec<u8>,
}

/// Writes a recording; see the crate documentation for the layout.
pub struct Writer {
    path: PathBuf,
    header: Header,
    rotation: Rotation,
    part: u32,
    mcap: Option<McapOut<BufWriter<File>>>,
    part_started: Instant,
    channels: BTreeMap<String, Channel>,
    buf: Vec<u8>,
    files: Vec<PathBuf>,
    /// A second handle of the current part's file, to fsync it.
    sync_file: Option<File>,
    /// fsync after every flush (off: a flush hands the data to the kernel only).
    fsync: bool,
}

impl Writer {
    /// Creates the recording at `path` (and its folder) and writes the header.
    pub fn create(path: &Path, header: Header, rotation: Rotation) -> Result<Self, Error> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| error(dir, format!("cannot create the folder: {e}")))?;
        }
        let mut w = Writer {
            path: path.to_owned(),
            header,
            rotation,
            part: 0,
            mcap: None,
            part_started: Instant::now(),
            channels: BTreeMap::new(),
            buf: Vec::with_capacity(4096),
            files: Vec::new(),
            sync_file: None,
            fsync: false,
        };
        w.open_part()?;
        Ok(w)
    }

    fn current(&self) -> PathBuf {
        part_path(&self.path, self.part)
    }

    fn open_part(&mut self) -> Result<(), Error> {
        let path = self.current();
        let file = File::create(&path).map_err(|e| error(&path, format!("cannot create: {e}")))?;
        self.sync_file = Some(file.try_clone().map_err(|e| error(&path, e))?);
        let library = format!("wavecrab {}", env!("CARGO_PKG_VERSION"));
        let mcap = McapOut::new(BufWriter::with_capacity(1 << 20, file), "", &library).map_err(|e| error(&path, e))?;
        self.mcap = Some(mcap);
        self.part_started = Instant::now();
        // Every part is readable on its own: it holds each channel seen so far, even one that
        // has no message in it.
        let seen = std::mem::take(&mut self.channels);
        self.files.push(path);
        let mut header = self.header.clone();
        header.part = self.part;
        let started = header.started_ns;
        self.write(HEADER_TOPIC, None, started, started, &header)?;
        for (topic, ch) in seen.into_iter().filter(|(t, _)| t != HEADER_TOPIC) {
            self.add_channel(topic, ch.schema_name, ch.schema)?;
        }
        // A part is never rotated before its first message, however small the limit.
        self.end_chunk()
    }

    /// Adds the channel of `topic` and its schema, if not there yet. [`Writer::write`] does it
    /// on first use; declaring every channel up front makes the part hold each channel even
    /// before its first message, and keeps the schema's building out of the steady state.
    pub fn declare<T: JsonSchema>(&mut self, topic: &str) -> Result<(), Error> {
        if self.channels.contains_key(topic) {
            return Ok(());
        }
        let schema = schemars::schema_for!(T);
        let schema_text = serde_json::to_vec(&schema).map_err(|e| error(&self.current(), e))?;
        self.add_channel(topic.to_owned(), T::schema_name().into_owned(), schema_text)
    }

    fn add_channel(&mut self, topic: String, schema_name: String, schema: Vec<u8>) -> Result<(), Error> {
        let path = self.current();
        let mcap = self.mcap.as_mut().ok_or_else(|| error(&path, "the recording is closed"))?;
        let schema_id = mcap.add_schema(&schema_name, "jsonschema", &schema).map_err(|e| error(&path, e))?;
        let id = mcap.add_channel(schema_id, &topic, "json").map_err(|e| error(&path, e))?;
        self.channels.insert(topic, Channel { id, count: 0, schema_name, schema });
        Ok(())
    }

    /// Writes one message on `topic` (its channel and schema are added on first use).
    /// `sequence`: the tick or event number, or `None` for a per-channel count.
    pub fn write<T: Serialize + JsonSchema>(
        &mut self,
        topic: &str,
        sequence: Option<u64>,
        log_ns: u64,
        publish_ns: u64,
        msg: &T,
    ) -> Result<(), Error> {
        self.declare::<T>(topic)?;
        // No allocation per message: the file name is only built for an error.
        let (part, base) = (self.part, &self.path);
        let path = || part_path(base, part);
        let mcap = self.mcap.as_mut().ok_or_else(|| error(&path(), "the recording is closed"))?;
        let ch = self.channels.get_mut(topic).expect("declared above");
        ch.count = ch.count.wrapping_add(1);
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, msg).map_err(|e| error(&path(), format!("{topic}: {e}")))?;
        let header = mcap::records::MessageHeader {
            channel_id: ch.id,
            sequence: sequence.map(|s| s as u32).unwrap_or(ch.count),
            log_time: log_ns,
            publish_time: publish_ns,
        };
        mcap.write_message(&header, &self.buf).map_err(|e| error(&path(), e))?;
        Ok(())
    }

    /// Ends the current chunk and hands everything to the operating system (and to the disk,
    /// with [`Writer::fsync_every_flush`]): after this, a crash of the writer loses nothing
    /// written so far. Starts a new part when the rotation limits say so.
    pub fn flush(&mut self) -> Result<(), Error> {
        self.end_chunk()?;
        let full = self.rotation.max_bytes > 0 && self.bytes() >= self.rotation.max_bytes;
        let old = self.rotation.max_duration.is_some_and(|d| self.part_started.elapsed() >= d);
        if full || old {
            self.close_part()?;
            self.part += 1;
            self.open_part()?;
        }
        Ok(())
    }

    fn end_chunk(&mut self) -> Result<(), Error> {
        // The file name is only built for an error (no allocation per flush).
        let (part, base) = (self.part, &self.path);
        let Some(mcap) = self.mcap.as_mut() else {
            return Ok(());
        };
        mcap.end_chunk().map_err(|e| error(&part_path(base, part), e))?;
        self.sync()
    }

    /// Bytes handed to the current part's file so far (complete chunks).
    pub fn bytes(&self) -> u64 {
        self.mcap.as_ref().map_or(0, McapOut::position)
    }

    fn close_part(&mut self) -> Result<(), Error> {
        let path = self.current();
        if let Some(m) = self.mcap.take() {
            m.finish().map_err(|e| error(&path, e))?;
            self.sync()?;
        }
        Ok(())
    }

    /// With `on`, every flush also waits until the file's data is on the disk (fsync): a
    /// power loss then loses at most what came after the last flush. Off (the default), a
    /// flush hands the data to the kernel: a crash of the logger loses nothing flushed, a
    /// power loss may lose what the kernel had not written yet.
    pub fn fsync_every_flush(&mut self, on: bool) -> Result<(), Error> {
        self.fsync = on;
        self.sync()
    }

    fn sync(&self) -> Result<(), Error> {
        match &self.sync_file {
            Some(f) if self.fsync => f.sync_data().map_err(|e| error(&self.current(), format!("fsync: {e}"))),
            _ => Ok(()),
        }
    }

    /// Writes the summary and closes the file; returns every part written.
    pub fn finish(mut self) -> Result<Vec<PathBuf>, Error> {
        self.close_part()?;
        Ok(std::mem::take(&mut self.files))
    }
}

/// A writer dropped without [`Writer::finish`] (a process leaving on an error) still writes
/// its open chunk and the summary: the file is complete, not cut.
impl Drop for Writer {
    fn drop(&mut self) {
        let _ = self.close_part();
    }
}

/// One message read back.
#[derive(Debug, Clone)]
pub struct Message {
    /// Its topic.
    pub topic: String,
    /// MCAP sequence (tick, event number or count).
    pub sequence: u32,
    /// Logger's receive time, ns since the Unix epoch.
    pub log_ns: u64,
    /// Publisher's send time, ns since the Unix epoch.
    pub publish_ns: u64,
    /// The JSON text.
    pub data: Vec<u8>,
}

impl Message {
    /// Decodes the JSON payload.
    pub fn decode<T: for<'de> Deserialize<'de>>(&self) -> Result<T, String> {
        serde_json::from_slice(&self.data).map_err(|e| format!("{} message {}: {e}", self.topic, self.sequence))
    }
}

/// A channel as recorded.
#[derive(Debug, Clone)]
pub struct ChannelInfo {
    /// Topic.
    pub topic: String,
    /// Message encoding (`json`).
    pub encoding: String,
    /// Schema name.
    pub schema_name: String,
    /// Schema encoding (`jsonschema`).
    pub schema_encoding: String,
    /// Schema text.
    pub schema: String,
}

/// Where and why a file was cut short.
#[derive(Debug, Clone)]
pub struct Truncation {
    /// Bytes in the file.
    pub file_bytes: u64,
    /// What the reader found at the end.
    pub reason: String,
}

/// A recording read back (one part).
#[derive(Debug, Clone)]
pub struct Recording {
    /// The file.
    pub path: PathBuf,
    /// Its header, if the first message was one.
    pub header: Option<Header>,
    /// Channels by topic.
    pub channels: BTreeMap<String, ChannelInfo>,
    /// Every message, in file order.
    pub messages: Vec<Message>,
    /// `Some` when the file ends before its data-end record (the logger was killed, the disk
    /// filled): the messages are those of every complete chunk.
    pub truncated: Option<Truncation>,
}

impl Recording {
    /// The messages of `topic`, decoded, in file order.
    pub fn decode<T: for<'de> Deserialize<'de>>(&self, topic: &str) -> Result<Vec<T>, Error> {
        self.messages
            .iter()
            .filter(|m| m.topic == topic)
            .map(|m| m.decode().map_err(|e| error(&self.path, e)))
            .collect()
    }

    /// The messages of `topic`.
    pub fn of<'a>(&'a self, topic: &'a str) -> impl Iterator<Item = &'a Message> + 'a {
        self.messages.iter().filter(move |m| m.topic == topic)
    }

    /// The last drop counts the logger wrote.
    pub fn drops(&self) -> Option<Drops> {
        self.of(DROPS_TOPIC).last().and_then(|m| m.decode().ok())
    }
}

/// A record inside a chunk may hold at most this much (or the file's size, if larger): the
/// largest the writer makes is the header with its scenario text, well under it.
const RECORD_LIMIT_BYTES: usize = 64 << 20;

/// Reads a recording part, taking every complete record of a truncated file. A damaged
/// chunk (its CRC does not match) ends the reading there, reported as a truncation.
pub fn read(path: &Path) -> Result<Recording, Error> {
    let buf = std::fs::read(path).map_err(|e| error(path, format!("cannot read: {e}")))?;
    if buf.len() < mcap::MAGIC.len() || buf[..mcap::MAGIC.len()] != *mcap::MAGIC {
        return Err(error(path, "not an MCAP file (no MCAP magic at the start)"));
    }
    // Every chunk's CRC is checked before any of its records is taken (a damaged chunk gives
    // nothing, not altered samples), and no record may claim more than the file holds (a
    // damaged length is an error, not an allocation of that size).
    let mut reader = mcap::sans_io::LinearReader::new_with_options(
        mcap::sans_io::LinearReaderOptions::default()
            .with_skip_end_magic(true)
            .with_validate_chunk_crcs(true)
            .with_prevalidate_chunk_crcs(true)
            .with_record_length_limit(buf.len().max(RECORD_LIMIT_BYTES)),
    );
    let mut rest = &buf[..];
    let mut next = move || -> Option<Result<mcap::records::Record<'static>, mcap::McapError>> {
        while let Some(event) = reader.next_event() {
            match event {
                Ok(mcap::sans_io::LinearReadEvent::ReadRequest(need)) => {
                    let n = need.min(rest.len());
                    reader.insert(n).copy_from_slice(&rest[..n]);
                    reader.notify_read(n);
                    rest = &rest[n..];
                }
                Ok(mcap::sans_io::LinearReadEvent::Record { data, opcode }) => {
                    return Some(mcap::parse_record(opcode, data).map(|r| r.into_owned()));
                }
                Err(e) => return Some(Err(e)),
            }
        }
        None
    };
    let mut schemas: BTreeMap<u16, (String, String, String)> = BTreeMap::new();
    let mut by_id: BTreeMap<u16, String> = BTreeMap::new();
    let mut rec = Recording {
        path: path.to_owned(),
        header: None,
        channels: BTreeMap::new(),
        messages: Vec::new(),
        truncated: None,
    };
    let mut data_end = false;
    let mut failure = None;
    while let Some(r) = next() {
        match r {
            Err(e) => {
                failure = Some(e.to_string());
                break;
            }
            Ok(mcap::records::Record::Schema { header, data }) => {
                schemas.insert(header.id, (header.name, header.encoding, String::from_utf8_lossy(&data).into_owned()));
            }
            Ok(mcap::records::Record::Channel(c)) => {
                let (schema_name, schema_encoding, schema) = schemas.get(&c.schema_id).cloned().unwrap_or_default();
                by_id.insert(c.id, c.topic.clone());
                rec.channels.insert(
                    c.topic.clone(),
                    ChannelInfo { topic: c.topic, encoding: c.message_encoding, schema_name, schema_encoding, schema },
                );
            }
            Ok(mcap::records::Record::Message { header, data }) => {
                let Some(topic) = by_id.get(&header.channel_id) else {
                    failure = Some(format!("message on unknown channel {}", header.channel_id));
                    break;
                };
                rec.messages.push(Message {
                    topic: topic.clone(),
                    sequence: header.sequence,
                    log_ns: header.log_time,
                    publish_ns: header.publish_time,
                    data: data.into_owned(),
                });
            }
            Ok(mcap::records::Record::DataEnd(_)) => {
                data_end = true;
                break;
            }
            Ok(_) => {}
        }
    }
    if !data_end {
        rec.truncated = Some(Truncation {
            file_bytes: buf.len() as u64,
            reason: failure.unwrap_or_else(|| "the file ends before its data-end record".into()),
        });
    }
    if let Some(first) = rec.messages.first().filter(|m| m.topic == HEADER_TOPIC) {
        rec.header = first.decode().ok();
    }
    Ok(rec)
}
