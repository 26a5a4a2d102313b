//! The writer's heap allocations in steady state: none per message and none per chunk (the
//! logger ends a chunk every 100 ms, ten times a second).

use std::path::Path;

use wavecrab_messages::{Feedback, Setpoints};
use wavecrab_recording::{Rotation, Writer};
use wavecrab_rt::alloc_count;

mod common;
use common::header;

#[global_allocator]
static ALLOC: alloc_count::Counting = alloc_count::Counting;

/// Writes `chunks` chunks of `per_chunk` setpoints and feedback each (after three chunks of
/// warm-up) and returns the allocations counted over them.
fn allocations(path: &Path, chunks: u64, per_chunk: u64) -> u64 {
    let mut w = Writer::create(path, header(), Rotation::default()).unwrap();
    let mut tick = 0u64;
    let mut chunk = |w: &mut Writer| {
        for _ in 0..per_chunk {
            tick += 1;
            let sp =
                Setpoints { tick, t_s: tick as f64 * 0.002, lsm_mm: 12.5 + tick as f64 * 1e-3, ..Setpoints::default() };
            w.write("setpoints", Some(tick), tick, tick, &sp).unwrap();
            let fb = Feedback { tick, seq: tick, ..Feedback::default() };
            w.write("feedback", Some(tick), tick, tick, &fb).unwrap();
        }
        w.flush().unwrap();
    };
    for _ in 0..3 {
        chunk(&mut w);
    }
    let before = alloc_count::allocations();
    alloc_count::start_counting_this_thread();
    for _ in 0..chunks {
        chunk(&mut w);
    }
    alloc_count::stop_counting();
    let n = alloc_count::allocations() - before;
    w.finish().unwrap();
    n
}

#[test]
fn neither_a_message_nor_a_chunk_allocates_in_a_steady_state() {
    let dir = wavecrab_testkit::scratch();
    // A 100 ms chunk of the default walk holds about 300 samples; these are larger.
    const CHUNKS: u64 = 40;
    let small = allocations(&dir.path().join("small.mcap"), CHUNKS, 1000);
    let large = allocations(&dir.path().join("large.mcap"), CHUNKS, 4000);
    eprintln!("allocations over {CHUNKS} chunks: {small} with 2000 messages each, {large} with 8000");
    // The writer keeps its chunk buffers and compressor from chunk to chunk: what is left is
    // their growth by doubling when a chunk is larger than any before it (the tick numbers
    // gain a digit), and the chunk index's: well under one allocation per ten chunks.
    for (n, what) in [(small, "2000"), (large, "8000")] {
        assert!(n * 10 <= CHUNKS, "{n} allocations over {CHUNKS} chunks of {what} messages");
    }
}
