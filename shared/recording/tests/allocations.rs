//! The writer's heap allocations in steady state: none per message, a bounded number per
//! chunk (the logger flushes a chunk every 100 ms, so a soak does not grow it).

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
fn a_message_allocates_nothing_and_a_chunk_a_bounded_few() {
    let dir = wavecrab_testkit::scratch();
    // A 100 ms chunk of the default walk holds about 300 samples; these are larger, so that
    // the crate's CRC batching buffers reach their full size in both.
    let small = allocations(&dir.path().join("small.mcap"), 10, 1000);
    let large = allocations(&dir.path().join("large.mcap"), 10, 4000);
    eprintln!("allocations over 10 chunks: {small} with 2000 messages each, {large} with 8000");
    assert_eq!(small, large, "allocations grow with the messages, not only with the chunks");
    // What stays is the mcap crate's own, per chunk: the CRC writers' batching buffers (built
    // anew for each chunk), the LZ4 encoder's buffer and frame header, the chunk header's
    // strings, the chunk index's growth.
    assert!(large <= 10 * 25, "{} allocations per chunk", large as f64 / 10.0);
}
