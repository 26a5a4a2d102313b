//! The recording's MCAP writer.
//!
//! The mcap crate's writer builds its buffers, CRC writers and compressor anew for every chunk
//! (about two dozen heap allocations per chunk, besides the compressor's own in C). The logger
//! ends a chunk ten times a second, so this writer keeps them instead: the open chunk's
//! records, the compressed chunk, the record heads and the zstd context are reused from chunk
//! to chunk. In a steady state neither a message nor a chunk allocates; only the chunk index
//! grows, by doubling (one allocation per 2^n chunks).
//!
//! The record layouts are the mcap crate's (`mcap::records`, serialized by binrw); this module
//! only assembles them: the framing of each record, the chunks, the offsets, the CRCs and the
//! summary section. The files are read back by the mcap crate's reader, and the tests also
//! read them with an independent MCAP reader.

use std::collections::BTreeMap;
use std::io::{self, Cursor, Write};

use binrw::BinWrite;
use mcap::records::{self, op};

/// The compression of every chunk.
const COMPRESSION: &str = "zstd";
/// zstd level: the fastest standard level (the logger compresses beside the control
/// processes, and JSON compresses well at any level).
const ZSTD_LEVEL: i32 = 1;
/// A chunk is ended once its records reach this size, even between two flushes.
const CHUNK_LIMIT_BYTES: usize = 8 << 20;
/// Bytes of a record's opcode and length.
const RECORD_HEAD_BYTES: u64 = 1 + 8;

/// Where a chunk is, for the summary's chunk index.
#[derive(Debug, Clone, Copy)]
struct ChunkEntry {
    start_ns: u64,
    end_ns: u64,
    offset: u64,
    length: u64,
    compressed: u64,
    uncompressed: u64,
}

/// The output with its position and the CRC of what went through it.
struct Sink<W> {
    out: W,
    pos: u64,
    crc: crc32fast::Hasher,
}

impl<W: Write> Sink<W> {
    fn emit(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.out.write_all(bytes)?;
        self.crc.update(bytes);
        self.pos += bytes.len() as u64;
        Ok(())
    }
}

fn binrw_error(e: binrw::Error) -> io::Error {
    match e {
        binrw::Error::Io(e) => e,
        e => io::Error::other(e.to_string()),
    }
}

fn clear(buf: &mut Cursor<Vec<u8>>) {
    buf.get_mut().clear();
    buf.set_position(0);
}

/// Appends one record to `buf`: its opcode, its length, and the fields `body` writes, followed
/// by `tail_bytes` more that the caller writes itself after the call.
fn record(
    buf: &mut Cursor<Vec<u8>>,
    opcode: u8,
    tail_bytes: u64,
    body: impl FnOnce(&mut Cursor<Vec<u8>>) -> binrw::BinResult<()>,
) -> io::Result<()> {
    let start = buf.position();
    buf.write_all(&[opcode])?;
    buf.write_all(&0u64.to_le_bytes())?;
    body(buf).map_err(binrw_error)?;
    let length = buf.position() - start - RECORD_HEAD_BYTES + tail_bytes;
    let at = start as usize + 1;
    buf.get_mut()[at..at + 8].copy_from_slice(&length.to_le_bytes());
    Ok(())
}

/// Writes an MCAP file: header, zstd chunks of schema, channel and message records, data end,
/// and a summary (schemas, channels, statistics, chunk indexes, summary offsets).
pub(crate) struct McapOut<W: Write> {
    sink: Sink<W>,
    /// The open chunk's records, uncompressed.
    chunk: Cursor<Vec<u8>>,
    /// Earliest and latest log time in the open chunk.
    chunk_times: Option<(u64, u64)>,
    packed: Vec<u8>,
    /// A record head (or a summary group) on its way to the file.
    head: Cursor<Vec<u8>>,
    zstd: zstd::bulk::Compressor<'static>,
    /// The chunk record's fields, kept so that its compression name is not built per chunk.
    chunk_header: records::ChunkHeader,
    chunks: Vec<ChunkEntry>,
    schemas: Vec<(records::SchemaHeader, Vec<u8>)>,
    channels: Vec<records::Channel>,
    /// Messages per channel, by channel id.
    channel_messages: Vec<u64>,
    messages: u64,
    times: Option<(u64, u64)>,
    /// A write failed: the file ends there, and nothing more is written to it.
    failed: bool,
}

fn widen(times: &mut Option<(u64, u64)>, t: u64) {
    *times = Some(times.map_or((t, t), |(a, b)| (a.min(t), b.max(t))));
}

impl<W: Write> McapOut<W> {
    /// Writes the magic and the header record.
    pub fn new(out: W, profile: &str, library: &str) -> io::Result<Self> {
        let mut w = Self {
            sink: Sink { out, pos: 0, crc: crc32fast::Hasher::new() },
            chunk: Cursor::new(Vec::with_capacity(1 << 20)),
            chunk_times: None,
            packed: Vec::new(),
            head: Cursor::new(Vec::with_capacity(256)),
            zstd: zstd::bulk::Compressor::new(ZSTD_LEVEL)?,
            chunk_header: records::ChunkHeader {
                message_start_time: 0,
                message_end_time: 0,
                uncompressed_size: 0,
                uncompressed_crc: 0,
                compression: COMPRESSION.to_owned(),
                compressed_size: 0,
            },
            chunks: Vec::with_capacity(1024),
            schemas: Vec::new(),
            channels: Vec::new(),
            channel_messages: Vec::new(),
            messages: 0,
            times: None,
            failed: false,
        };
        w.sink.emit(mcap::MAGIC)?;
        let header = records::Header { profile: profile.to_owned(), library: library.to_owned() };
        record(&mut w.head, op::HEADER, 0, |b| header.write_le(b))?;
        w.sink.emit(w.head.get_ref())?;
        Ok(w)
    }

    /// Bytes handed to the output so far.
    pub fn position(&self) -> u64 {
        self.sink.pos
    }

    fn check(&self) -> io::Result<()> {
        if self.failed {
            return Err(io::Error::other("an earlier write to this file failed"));
        }
        Ok(())
    }

    /// Marks the file failed when `r` is an error.
    fn guard<T>(&mut self, r: io::Result<T>) -> io::Result<T> {
        self.failed |= r.is_err();
        r
    }

    /// Adds a schema (in the open chunk, and in the summary) and returns its id, from 1.
    pub fn add_schema(&mut self, name: &str, encoding: &str, data: &[u8]) -> io::Result<u16> {
        self.check()?;
        let id = u16::try_from(self.schemas.len() + 1).map_err(|_| io::Error::other("more than 65535 schemas"))?;
        let header = records::SchemaHeader { id, name: name.to_owned(), encoding: encoding.to_owned() };
        let r = schema_record(&mut self.chunk, &header, data);
        self.guard(r)?;
        self.schemas.push((header, data.to_owned()));
        Ok(id)
    }

    /// Adds a channel of schema `schema_id` (in the open chunk, and in the summary) and
    /// returns its id, from 0.
    pub fn add_channel(&mut self, schema_id: u16, topic: &str, encoding: &str) -> io::Result<u16> {
        self.check()?;
        let id = u16::try_from(self.channels.len()).map_err(|_| io::Error::other("more than 65536 channels"))?;
        let channel = records::Channel {
            id,
            schema_id,
            topic: topic.to_owned(),
            message_encoding: encoding.to_owned(),
            metadata: BTreeMap::new(),
        };
        let r = record(&mut self.chunk, op::CHANNEL, 0, |b| channel.write_le(b));
        self.guard(r)?;
        self.channels.push(channel);
        self.channel_messages.push(0);
        Ok(id)
    }

    /// Adds a message on a channel [`McapOut::add_channel`] returned. No allocation once the
    /// chunk buffer has reached the size of a chunk.
    pub fn write_message(&mut self, header: &records::MessageHeader, data: &[u8]) -> io::Result<()> {
        self.check()?;
        let Some(count) = self.channel_messages.get_mut(usize::from(header.channel_id)) else {
            return Err(io::Error::other(format!("message on unknown channel {}", header.channel_id)));
        };
        *count += 1;
        let r = record(&mut self.chunk, op::MESSAGE, data.len() as u64, |b| header.write_le(b))
            .and_then(|()| self.chunk.write_all(data));
        self.guard(r)?;
        self.messages += 1;
        widen(&mut self.chunk_times, header.log_time);
        widen(&mut self.times, header.log_time);
        if self.chunk.get_ref().len() >= CHUNK_LIMIT_BYTES {
            self.end_chunk()?;
        }
        Ok(())
    }

    /// Compresses the open chunk (if it holds anything), writes it, and flushes the output.
    pub fn end_chunk(&mut self) -> io::Result<()> {
        self.check()?;
        let r = self.write_chunk().and_then(|()| self.sink.out.flush());
        self.guard(r)
    }

    fn write_chunk(&mut self) -> io::Result<()> {
        let records = self.chunk.get_ref();
        if records.is_empty() {
            return Ok(());
        }
        self.packed.clear();
        self.packed.reserve(zstd::compress_bound(records.len()));
        self.zstd.compress_to_buffer(records, &mut self.packed)?;
        let (start_ns, end_ns) = self.chunk_times.take().unwrap_or((0, 0));
        let h = &mut self.chunk_header;
        h.message_start_time = start_ns;
        h.message_end_time = end_ns;
        h.uncompressed_size = records.len() as u64;
        h.uncompressed_crc = crc32fast::hash(records);
        h.compressed_size = self.packed.len() as u64;
        clear(&mut self.head);
        record(&mut self.head, op::CHUNK, self.packed.len() as u64, |b| self.chunk_header.write_le(b))?;
        let offset = self.sink.pos;
        self.sink.emit(self.head.get_ref())?;
        self.sink.emit(&self.packed)?;
        self.chunks.push(ChunkEntry {
            start_ns,
            end_ns,
            offset,
            length: self.sink.pos - offset,
            compressed: self.chunk_header.compressed_size,
            uncompressed: self.chunk_header.uncompressed_size,
        });
        clear(&mut self.chunk);
        Ok(())
    }

    /// Ends the open chunk, writes the data end, the summary, the footer and the closing magic,
    /// and returns the output (flushed).
    pub fn finish(mut self) -> io::Result<W> {
        self.end_chunk()?;
        self.write_summary()?;
        self.sink.out.flush()?;
        Ok(self.sink.out)
    }

    fn write_summary(&mut self) -> io::Result<()> {
        // The data section's CRC covers every byte before the data end record, magic included.
        let data_crc = self.sink.crc.clone().finalize();
        clear(&mut self.head);
        record(&mut self.head, op::DATA_END, 0, |b| records::DataEnd { data_section_crc: data_crc }.write_le(b))?;
        self.sink.emit(self.head.get_ref())?;

        let summary_start = self.sink.pos;
        self.sink.crc = crc32fast::Hasher::new();
        let mut offsets = Vec::new();
        let mut group = |sink: &mut Sink<W>,
                         opcode: u8,
                         fill: &mut dyn FnMut(&mut Cursor<Vec<u8>>) -> io::Result<()>|
         -> io::Result<()> {
            let mut buf = Cursor::new(Vec::new());
            fill(&mut buf)?;
            if !buf.get_ref().is_empty() {
                offsets.push(records::SummaryOffset {
                    group_opcode: opcode,
                    group_start: sink.pos,
                    group_length: buf.get_ref().len() as u64,
                });
                sink.emit(buf.get_ref())?;
            }
            Ok(())
        };
        let sink = &mut self.sink;
        group(sink, op::SCHEMA, &mut |b| self.schemas.iter().try_for_each(|(h, data)| schema_record(b, h, data)))?;
        group(sink, op::CHANNEL, &mut |b| {
            self.channels.iter().try_for_each(|c| record(b, op::CHANNEL, 0, |b| c.write_le(b)))
        })?;
        let (start_ns, end_ns) = self.times.unwrap_or((0, 0));
        let statistics = records::Statistics {
            message_count: self.messages,
            schema_count: self.schemas.len() as u16,
            channel_count: self.channels.len() as u32,
            attachment_count: 0,
            metadata_count: 0,
            chunk_count: u32::try_from(self.chunks.len()).unwrap_or(u32::MAX),
            message_start_time: start_ns,
            message_end_time: end_ns,
            channel_message_counts: self
                .channel_messages
                .iter()
                .enumerate()
                .filter(|(_, n)| **n > 0)
                .map(|(id, n)| (id as u16, *n))
                .collect(),
        };
        group(sink, op::STATISTICS, &mut |b| record(b, op::STATISTICS, 0, |b| statistics.write_le(b)))?;
        group(sink, op::CHUNK_INDEX, &mut |b| {
            self.chunks.iter().try_for_each(|c| {
                let index = records::ChunkIndex {
                    message_start_time: c.start_ns,
                    message_end_time: c.end_ns,
                    chunk_start_offset: c.offset,
                    chunk_length: c.length,
                    message_index_offsets: BTreeMap::new(),
                    message_index_length: 0,
                    compression: COMPRESSION.to_owned(),
                    compressed_size: c.compressed,
                    uncompressed_size: c.uncompressed,
                };
                record(b, op::CHUNK_INDEX, 0, |b| index.write_le(b))
            })
        })?;

        let summary_offset_start = sink.pos;
        let mut buf = Cursor::new(Vec::new());
        for o in &offsets {
            record(&mut buf, op::SUMMARY_OFFSET, 0, |b| o.write_le(b))?;
        }
        // The footer: its CRC covers the summary section up to and including the footer's
        // summary offset field.
        buf.write_all(&[op::FOOTER])?;
        buf.write_all(&20u64.to_le_bytes())?;
        buf.write_all(&summary_start.to_le_bytes())?;
        buf.write_all(&summary_offset_start.to_le_bytes())?;
        sink.emit(buf.get_ref())?;
        let summary_crc = sink.crc.clone().finalize();
        sink.emit(&summary_crc.to_le_bytes())?;
        sink.emit(mcap::MAGIC)
    }
}

fn schema_record(buf: &mut Cursor<Vec<u8>>, header: &records::SchemaHeader, data: &[u8]) -> io::Result<()> {
    record(buf, op::SCHEMA, 4 + data.len() as u64, |b| header.write_le(b))?;
    buf.write_all(&(data.len() as u32).to_le_bytes())?;
    buf.write_all(data)
}
