//! Round trip, truncation and rotation of the recording format.

use std::path::PathBuf;
use std::time::Duration;

use wavecrab_messages::Setpoints;
use wavecrab_recording::{part_path, read, Rotation, Writer, HEADER_TOPIC};

mod common;
use common::header;

fn tmp(dir: &wavecrab_testkit::TempDir, name: &str) -> PathBuf {
    dir.path().join(name)
}

fn setpoints(tick: u64) -> Setpoints {
    Setpoints { tick, t_s: tick as f64 * 0.002, lsm_mm: 12.5 + tick as f64 * 1e-3, ..Setpoints::default() }
}

/// Writes the setpoints of `ticks` (each stamped with its tick) as one chunk and flushes it:
/// the file's length after the flush.
fn chunk(w: &mut Writer, ticks: std::ops::RangeInclusive<u64>, p: &std::path::Path) -> u64 {
    for t in ticks {
        w.write("setpoints", Some(t), t, t, &setpoints(t)).unwrap();
    }
    w.flush().unwrap();
    std::fs::metadata(p).unwrap().len()
}

#[test]
fn messages_round_trip_exactly_with_header_and_schema() {
    let dir = wavecrab_testkit::scratch();
    let p = tmp(&dir, "round.mcap");
    let mut w = Writer::create(&p, header(), Rotation::default()).unwrap();
    for t in 1..=100 {
        w.write("setpoints", Some(t), 1000 + t, 900 + t, &setpoints(t)).unwrap();
    }
    w.finish().unwrap();
    let r = read(&p).unwrap();
    assert!(r.truncated.is_none());
    assert_eq!(r.header.as_ref().unwrap().scenario_name, "flat");
    assert_eq!(r.messages[0].topic, HEADER_TOPIC);
    let sp: Vec<Setpoints> = r.decode("setpoints").unwrap();
    assert_eq!(sp.len(), 100);
    for (i, s) in sp.iter().enumerate() {
        assert_eq!(*s, setpoints(i as u64 + 1), "f64 fields survive JSON exactly");
    }
    let m: Vec<_> = r.of("setpoints").collect();
    assert_eq!((m[4].sequence, m[4].log_ns, m[4].publish_ns), (5, 1005, 905));
    let ch = &r.channels["setpoints"];
    assert_eq!((ch.encoding.as_str(), ch.schema_encoding.as_str()), ("json", "jsonschema"));
    let schema: serde_json::Value = serde_json::from_str(&ch.schema).unwrap();
    assert!(
        schema["properties"]["lsm_mm"]["description"].as_str().unwrap().contains("LSM"),
        "field documentation is in the schema: {schema}"
    );
}

#[test]
fn a_truncated_file_gives_back_every_flushed_chunk() {
    let dir = wavecrab_testkit::scratch();
    let p = tmp(&dir, "cut.mcap");
    let mut w = Writer::create(&p, header(), Rotation::default()).unwrap();
    let flushed = chunk(&mut w, 1..=50, &p);
    chunk(&mut w, 51..=80, &p);
    // A crash part-way through the second chunk: the file ends inside it.
    std::mem::forget(w);
    let full = std::fs::read(&p).unwrap();
    let cut = tmp(&dir, "cut2.mcap");
    std::fs::write(&cut, &full[..(flushed as usize + 40)]).unwrap();
    let r = read(&cut).unwrap();
    let t = r.truncated.as_ref().expect("reported as truncated");
    assert_eq!(t.file_bytes, flushed + 40);
    let ticks: Vec<u32> = r.of("setpoints").map(|m| m.sequence).collect();
    assert_eq!(ticks, (1..=50).collect::<Vec<_>>());
    // Not ended at all, but every chunk complete: all there, still truncated.
    let r = read(&p).unwrap();
    assert!(r.truncated.is_some());
    assert_eq!(r.of("setpoints").count(), 80);
}

#[test]
fn a_corrupted_chunk_is_found_by_its_checksum_and_nothing_after_it_is_read() {
    let dir = wavecrab_testkit::scratch();
    let p = tmp(&dir, "bad.mcap");
    let mut w = Writer::create(&p, header(), Rotation::default()).unwrap();
    let first = chunk(&mut w, 1..=50, &p) as usize;
    let second = chunk(&mut w, 51..=100, &p) as usize;
    w.finish().unwrap();
    let good = read(&p).unwrap();
    let (mut detected, mut same, mut altered) = (0, 0, 0);
    for at in first + 60..second - 8 {
        let mut bytes = std::fs::read(&p).unwrap();
        bytes[at] ^= 0x10;
        let bad = tmp(&dir, "bad2.mcap");
        std::fs::write(&bad, &bytes).unwrap();
        match read(&bad) {
            Err(_) => detected += 1,
            Ok(r) if r.truncated.is_some() => detected += 1,
            Ok(r) => {
                let a: Vec<_> = r.messages.iter().map(|m| (m.log_ns, m.publish_ns, m.data.clone())).collect();
                let b: Vec<_> = good.messages.iter().map(|m| (m.log_ns, m.publish_ns, m.data.clone())).collect();
                if a == b {
                    same += 1
                } else {
                    altered += 1
                }
            }
        }
    }
    // A flip the reader cannot see changes nothing it gives back (the chunk header's times).
    assert_eq!(altered, 0, "{altered} of the flips gave altered samples ({detected} found, {same} harmless)");
    assert!(detected > (second - first) / 2, "{detected} of {} flips found", second - first - 68);
}

#[test]
fn with_fsync_every_flushed_message_is_in_the_file_while_the_writer_lives() {
    let dir = wavecrab_testkit::scratch();
    let p = tmp(&dir, "synced.mcap");
    let mut w = Writer::create(&p, header(), Rotation::default()).unwrap();
    w.fsync_every_flush(true).unwrap();
    chunk(&mut w, 1..=30, &p);
    // Read while the writer is still open (as after a power loss, nothing was finished).
    let r = read(&p).unwrap();
    assert!(r.truncated.is_some());
    assert_eq!(r.of("setpoints").count(), 30);
    w.finish().unwrap();
    assert!(read(&p).unwrap().truncated.is_none());
}

#[test]
fn rotation_starts_self_contained_parts() {
    let dir = wavecrab_testkit::scratch();
    let p = tmp(&dir, "rot.mcap");
    let mut w =
        Writer::create(&p, header(), Rotation { max_bytes: 2000, max_duration: Some(Duration::from_secs(3600)) })
            .unwrap();
    // A channel declared up front and never written is in every part too.
    w.declare::<Setpoints>("quiet").unwrap();
    for c in 0..6 {
        chunk(&mut w, c * 10 + 1..=c * 10 + 10, &p);
    }
    let files = w.finish().unwrap();
    assert!(files.len() > 1, "{files:?}");
    assert_eq!(files[1], part_path(&p, 1));
    let mut all = Vec::new();
    for (i, f) in files.iter().enumerate() {
        let r = read(f).unwrap();
        assert!(r.truncated.is_none());
        assert_eq!(r.header.as_ref().unwrap().part, i as u32);
        assert!(r.channels.contains_key("quiet"), "part {i}: {:?}", r.channels.keys());
        assert!(r.channels.contains_key("setpoints"), "part {i}: {:?}", r.channels.keys());
        all.extend(r.of("setpoints").map(|m| m.sequence));
    }
    assert_eq!(all, (1..=60).collect::<Vec<_>>());
}

#[test]
fn not_an_mcap_file_is_named() {
    let dir = wavecrab_testkit::scratch();
    let p = tmp(&dir, "bad.mcap");
    std::fs::write(&p, b"{\"format\": \"wavecrab-jsonl\"}\n").unwrap();
    let e = read(&p).unwrap_err().to_string();
    assert!(e.contains("bad.mcap") && e.contains("not an MCAP file"), "{e}");
}

/// Every record the mcap crate's reader can check: each chunk's CRC, the data section's and
/// the summary's, the closing magic, and a summary (statistics, chunk indexes) that finds
/// every message again without the linear pass.
#[test]
fn a_finished_file_passes_every_check_of_the_mcap_reader() {
    let dir = wavecrab_testkit::scratch();
    let p = tmp(&dir, "checked.mcap");
    let mut w = Writer::create(&p, header(), Rotation::default()).unwrap();
    for t in 1..=600 {
        w.write("setpoints", Some(t), 1000 + t, 900 + t, &setpoints(t)).unwrap();
        if t % 100 == 0 {
            w.flush().unwrap();
        }
    }
    w.write("late", None, 5000, 5000, &setpoints(0)).unwrap();
    w.finish().unwrap();
    let buf = std::fs::read(&p).unwrap();

    let mut reader = mcap::sans_io::LinearReader::new_with_options(
        mcap::sans_io::LinearReaderOptions::default()
            .with_validate_chunk_crcs(true)
            .with_validate_data_section_crc(true)
            .with_validate_summary_section_crc(true)
            .with_check_finishes_after_end_magic(true),
    );
    let (mut rest, mut messages, mut footer) = (&buf[..], 0, false);
    while let Some(event) = reader.next_event() {
        match event.expect("the mcap reader finds nothing wrong") {
            mcap::sans_io::LinearReadEvent::ReadRequest(need) => {
                let n = need.min(rest.len());
                reader.insert(n).copy_from_slice(&rest[..n]);
                reader.notify_read(n);
                rest = &rest[n..];
            }
            mcap::sans_io::LinearReadEvent::Record { opcode, .. } => {
                messages += usize::from(opcode == mcap::records::op::MESSAGE);
                footer |= opcode == mcap::records::op::FOOTER;
            }
        }
    }
    // The header message, 600 setpoints and the late one.
    assert_eq!((messages, footer), (602, true));

    let summary = mcap::Summary::read(&buf).unwrap().expect("a summary section");
    let stats = summary.stats.as_ref().expect("statistics");
    assert_eq!(stats.message_count, 602);
    // The header message is stamped with the recording's start.
    assert_eq!((stats.message_start_time, stats.message_end_time), (header().started_ns, 5000));
    assert_eq!(stats.chunk_count as usize, summary.chunk_indexes.len());
    assert!(summary.chunk_indexes.len() >= 7, "{} chunks", summary.chunk_indexes.len());
    assert_eq!(summary.channels.len(), 3, "header, setpoints, late");
    let mut through_index = Vec::new();
    for index in &summary.chunk_indexes {
        assert_eq!(index.compression, "zstd");
        for m in summary.stream_chunk(&buf, index).unwrap() {
            let m = m.unwrap();
            assert!((index.message_start_time..=index.message_end_time).contains(&m.log_time));
            through_index.push((m.channel.topic.clone(), m.sequence));
        }
    }
    assert_eq!(through_index.len(), 602);
    let sequences: Vec<u32> = through_index.iter().filter(|(t, _)| t == "setpoints").map(|(_, s)| *s).collect();
    assert_eq!(sequences, (1..=600).collect::<Vec<u32>>());
}

#[test]
fn a_writer_dropped_without_finish_still_completes_its_file() {
    let dir = wavecrab_testkit::scratch();
    let p = tmp(&dir, "dropped.mcap");
    {
        let mut w = Writer::create(&p, header(), Rotation::default()).unwrap();
        for t in 1..=30 {
            w.write("setpoints", Some(t), t, t, &setpoints(t)).unwrap();
        }
        // No flush, no finish: the owner left on an error.
    }
    let r = read(&p).unwrap();
    assert!(r.truncated.is_none(), "{:?}", r.truncated);
    assert_eq!(r.of("setpoints").count(), 30, "the open chunk is written too");
}
