//! The hot path allocates nothing: a counting global allocator watches a full Section 7 walk
//! (engine tick and plant step) after start-up.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

use wavecrab_gait::{Engine, GaitParams};
use wavecrab_sim::{Plant, PlantLimits, Terrain};

struct Counting;

static ALLOCS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    // Only the walking thread is counted: the test harness's own threads allocate at times
    // of their choosing (on a loaded machine, inside the walk).
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

fn counting() -> bool {
    COUNTING.try_with(Cell::get).unwrap_or(false)
}

// SAFETY: every call is forwarded unchanged to the system allocator; the counter is a
// relaxed atomic and the thread flag a const-initialised thread local: neither allocates.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if counting() {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as our caller's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as our caller's.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if counting() {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as our caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Walks `engine` with `plant` for three cycles, counting the heap allocations of this
/// thread; returns (hollow and protrusion controls seen, allocations).
fn walk_three_cycles(engine: &mut Engine, plant: &mut Plant) -> (u32, u64) {
    let dt = engine.dt_s();
    let legs = engine.gait().legs;
    let mut contacts = wavecrab_sim::plant::Contacts::default();
    let mut controls = 0u32;
    let before = ALLOCS.load(Ordering::SeqCst);
    COUNTING.with(|c| c.set(true));
    loop {
        let out = engine.step(contacts.as_slice());
        for e in out.events.as_slice() {
            if matches!(
                e.kind,
                wavecrab_gait::EventKind::HollowControl { .. } | wavecrab_gait::EventKind::ProtrusionControl { .. }
            ) {
                controls += 1;
            }
        }
        if out.gait_time > 3.0 {
            break;
        }
        let (t, sp) = (out.t_s, out.setpoints_mm);
        contacts = plant.step(t - dt, dt, &sp[..legs]);
    }
    COUNTING.with(|c| c.set(false));
    (controls, ALLOCS.load(Ordering::SeqCst) - before)
}

#[test]
fn a_three_cycle_walk_with_hollow_and_protrusion_control_allocates_nothing() {
    let params = GaitParams::section7();
    let mut engine = Engine::new(params, 1000.0, 1);
    let gait = *engine.gait();
    let mut terrain = Terrain::flat(120.0);
    terrain.set(1, None, 20.0); // protrusions under leg 2
    terrain.set(2, None, 20.0); // and leg 3
    terrain.set(3, None, -30.0); // a hole under leg 4
    let limits = PlantLimits { vxy_max_mm_s: 100.0, vz_max_mm_s: 50.0, accel_max_mm_s2: Some(2000.0) };
    let start = engine.output().setpoints_mm;
    let mut plant = Plant::new(&gait, terrain, limits, &start[..4]);
    let (controls, allocs) = walk_three_cycles(&mut engine, &mut plant);

    assert!(controls >= 12, "the walk must exercise both controls, saw {controls}");
    assert_eq!(allocs, 0, "heap allocations inside the control loop");
}

#[test]
fn a_walk_up_stairs_with_altitude_control_allocates_nothing() {
    // World-frame ground (stairs), the base plane refitted at every touch-down, the body
    // climbing: the engine tick and the world-frame plant step allocate nothing.
    let src = include_str!("../../../scenarios/stairs-up.toml");
    let s = wavecrab_sim::Scenario::from_toml_str(src, "stairs-up.toml").unwrap();
    let mut engine = Engine::new(s.params, 1000.0, 1);
    let gait = *engine.gait();
    let start = engine.output().setpoints_mm;
    let mut plant = Plant::new(&gait, s.terrain.clone(), s.limits, &start[..4]);
    assert!(plant.is_world());
    let (controls, allocs) = walk_three_cycles(&mut engine, &mut plant);

    assert!(plant.body_mm().z > 100.0, "the body climbed: {:?}", plant.body_mm());
    assert!(controls >= 4, "the stairs call for controls, saw {controls}");
    assert_eq!(allocs, 0, "heap allocations inside the control loop");
}

#[test]
fn a_crab_angle_change_on_the_simulated_robot_allocates_nothing_and_lands_on_time() {
    // The feet find real ground (the plant's contacts, not assumed): stop, reposition to
    // the 5 deg pose, walk on; from the request on, this thread allocates nothing.
    let params = GaitParams::section7();
    let mut walk = wavecrab_gait::Walk::new(params, 1000.0, 1, None).unwrap();
    let gait = *walk.engine().gait();
    // Feet that follow their setpoints within the axis speed limits (as the Section 7 runs).
    let limits = PlantLimits { vxy_max_mm_s: 100.0, vz_max_mm_s: 50.0, accel_max_mm_s2: None };
    let start = walk.output().setpoints_mm;
    let mut plant = Plant::new(&gait, Terrain::flat(120.0), limits, &start[..4]);
    let dt = walk.engine().dt_s();
    let mut contacts = wavecrab_sim::plant::Contacts::default();
    let mut step = |walk: &mut wavecrab_gait::Walk, contacts: &mut wavecrab_sim::plant::Contacts| {
        let out = *walk.step(contacts.as_slice());
        *contacts = plant.step(out.t_s - dt, dt, &out.setpoints_mm[..4]);
        out
    };
    let mut holes_before = 0;
    while walk.output().gait_time < 1.3 {
        let out = step(&mut walk, &mut contacts);
        holes_before +=
            out.events.as_slice().iter().filter(|e| matches!(e.kind, wavecrab_gait::EventKind::NoContact)).count();
    }
    assert_eq!(holes_before, 0, "flat ground");
    let before = ALLOCS.load(Ordering::SeqCst);
    COUNTING.with(|c| c.set(true));
    walk.request_crab_angle(5.0).unwrap();
    let (mut repositioned, mut walked_after, mut holes) = (false, 0u64, 0);
    for _ in 0..400_000 {
        let out = step(&mut walk, &mut contacts);
        repositioned |= out.mode == wavecrab_gait::GaitMode::Repositioning;
        if repositioned && out.mode == wavecrab_gait::GaitMode::Walking {
            walked_after += 1;
        }
        holes += out.events.as_slice().iter().filter(|e| matches!(e.kind, wavecrab_gait::EventKind::NoContact)).count();
        if walked_after > 2 * (params.period_s * 1000.0) as u64 {
            break;
        }
    }
    COUNTING.with(|c| c.set(false));
    assert_eq!(ALLOCS.load(Ordering::SeqCst) - before, 0, "heap allocations across the change");
    assert!(repositioned && walked_after > 0, "stopped, repositioned, walked on");
    assert_eq!(walk.engine().gait().p.crab_angle_rad, 5f64.to_radians());
    assert_eq!(holes, 0, "on flat ground every transfer at the new angle finds the ground on time");
}
