//! Encode/decode of the gait-event payload against a plain copy of the same bytes (the
//! floor: what moving the payload costs without any translation), measured in one run.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use wavecrab_gait::{Event, EventKind};
use wavecrab_messages::GaitEvent;

fn codec(c: &mut Criterion) {
    let e = Event {
        t_s: 72.8,
        gait_time: 1.0,
        leg: 1,
        kind: EventKind::HollowControl {
            stroke_mm: 528.0,
            prev_stroke_mm: 512.0,
            h_e_mm: 31.1,
            steps: 4,
            start_t_s: 72.15,
        },
        lsm_before_mm: 4.8,
        lsm_after_mm: 4.8,
    };
    let wire = GaitEvent::from_event(36_000, &e);
    let mut g = c.benchmark_group("gait_event");
    g.bench_function("encode", |b| b.iter(|| black_box(GaitEvent::from_event(black_box(36_000), black_box(&e)))));
    g.bench_function("decode", |b| b.iter(|| black_box(black_box(&wire).to_event())));
    g.bench_function("baseline-copy", |b| b.iter(|| black_box(*black_box(&wire))));
    g.finish();
}

criterion_group!(benches, codec);
criterion_main!(benches);
