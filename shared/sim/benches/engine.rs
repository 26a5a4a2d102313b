//! Engine benchmarks with a baseline measured in the same run.
//!
//! - `tick/engine`: one engine tick (4 legs, LSM, commit + present) in the middle of a walk,
//!   against `tick/baseline-copy`, which only copies the engine state the tick copies
//!   (the unavoidable floor of the commit-and-replay design).
//! - `scenario/o-type-3-cycles`: a whole Section 7 scenario at 1 kHz with the plant; its
//!   simulated duration (219 s) is the real-time baseline: the report prints the ratio.
//! - `scenario/stairs-up-10-cycles`: Section 8's stairs (world-frame ground, altitude
//!   control, the measurements), 1093 s simulated, at 1 kHz.
//! - `lsm/quadruped`: the LSM of a four-foot polygon.
//!
//! Targets (issues): tick p50 <= 1 us; the 3-cycle scenario in <= 50 ms (>= 5000x real time);
//! stairs-up >= 5000x real time.

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use wavecrab_gait::{stability, Engine, GaitParams, Vec2};
use wavecrab_sim::{run, RunOptions, Scenario};

fn o_type() -> Scenario {
    let src = include_str!("../../../scenarios/o-type.toml");
    Scenario::from_toml_str(src, "o-type.toml").expect("scenario")
}

fn stairs_up() -> Scenario {
    let src = include_str!("../../../scenarios/stairs-up.toml");
    Scenario::from_toml_str(src, "stairs-up.toml").expect("scenario")
}

fn benches(c: &mut Criterion) {
    let mut engine = Engine::new(GaitParams::section7(), 1000.0, 1);
    for _ in 0..10_000 {
        engine.step(&[]);
    }
    let mut g = c.benchmark_group("tick");
    g.bench_function("engine", |b| {
        b.iter_batched_ref(|| engine.clone(), |e| black_box(e.step(&[]).lsm_mm), criterion::BatchSize::SmallInput)
    });
    g.bench_function("baseline-copy", |b| {
        b.iter_batched_ref(|| engine.clone(), |e| black_box(e.clone()), criterion::BatchSize::SmallInput)
    });
    g.finish();

    let feet = [Vec2::new(574.0, 50.0), Vec2::new(249.0, -50.0), Vec2::new(-275.0, 50.0), Vec2::new(-449.0, -50.0)];
    c.bench_function("lsm/quadruped", |b| b.iter(|| stability::lsm(black_box(&feet), Vec2::new(1.0, 0.0))));

    let s = o_type();
    let mut g = c.benchmark_group("scenario");
    g.sample_size(10).measurement_time(Duration::from_secs(5));
    g.bench_function("o-type-3-cycles", |b| b.iter(|| black_box(run(&s, RunOptions::new(1000.0, 3)))));
    let stairs = stairs_up();
    g.bench_function("stairs-up-10-cycles", |b| {
        b.iter(|| black_box(run(&stairs, RunOptions::new(1000.0, stairs.cycles))))
    });
    g.finish();

    // Ratios against the baselines, measured here and now.
    let median = |f: &mut dyn FnMut() -> f64, n: usize| {
        let mut v: Vec<f64> = (0..n).map(|_| f()).collect();
        v.sort_by(f64::total_cmp);
        v[n / 2]
    };
    let mut e = engine.clone();
    let tick_ns = median(
        &mut || {
            let t = Instant::now();
            for _ in 0..1000 {
                black_box(e.step(&[]));
            }
            t.elapsed().as_nanos() as f64 / 1000.0
        },
        51,
    );
    let copy_ns = median(
        &mut || {
            let t = Instant::now();
            for _ in 0..1000 {
                black_box(engine.clone());
            }
            t.elapsed().as_nanos() as f64 / 1000.0
        },
        51,
    );
    let report = run(&s, RunOptions::new(1000.0, 3));
    let run_s = median(
        &mut || {
            let t = Instant::now();
            black_box(run(&s, RunOptions::new(1000.0, 3)));
            t.elapsed().as_secs_f64()
        },
        5,
    );
    let sim_s = report.summary.duration_s;
    let stairs_opts = RunOptions::new(1000.0, stairs.cycles);
    let stairs_sim_s = run(&stairs, stairs_opts).summary.duration_s;
    let stairs_run_s = median(
        &mut || {
            let t = Instant::now();
            black_box(run(&stairs, stairs_opts));
            t.elapsed().as_secs_f64()
        },
        5,
    );
    println!("\nwavecrab engine benchmark (medians of this run)");
    println!("  engine tick           {tick_ns:8.1} ns  = {:.2}x the state-copy baseline ({copy_ns:.1} ns); target <= 1000 ns: {}",
        tick_ns / copy_ns, if tick_ns <= 1000.0 { "met" } else { "MISSED" });
    println!(
        "  o-type, 3 cycles      {:8.1} ms  = {:.0}x real time ({sim_s:.1} s simulated); target <= 50 ms: {}; >= 5000x real time: {}",
        run_s * 1e3,
        sim_s / run_s,
        if run_s <= 0.05 { "met" } else { "MISSED" },
        if sim_s / run_s >= 5000.0 { "met" } else { "MISSED" }
    );
    println!(
        "  stairs-up, 10 cycles  {:8.1} ms  = {:.0}x real time ({stairs_sim_s:.1} s simulated); >= 5000x real time: {}",
        stairs_run_s * 1e3,
        stairs_sim_s / stairs_run_s,
        if stairs_sim_s / stairs_run_s >= 5000.0 { "met" } else { "MISSED" }
    );
}

criterion_group!(engine_benches, benches);
criterion_main!(engine_benches);
