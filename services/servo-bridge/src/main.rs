//! wavecrab-servo-bridge: maps leg setpoints to the motion controllers and publishes their
//! feedback. Backends: `fake` (a simulated robot on the scenario's terrain).

mod backend;

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use clap::{Parser, ValueEnum};
use wavecrab_gait::{Gait, Vec3};
use wavecrab_messages::ipc::Stack;
use wavecrab_messages::{process, state, Feedback, Health, Setpoints, Topic, MAX_LEGS, VERSION};
use wavecrab_sim::Scenario;

use backend::{Backend, Fake, SensorModel};

#[derive(Clone, Copy, Debug, ValueEnum)]
enum BackendKind {
    /// A simulated robot on the scenario's terrain.
    Fake,
}

#[derive(Parser, Debug)]
#[command(
    name = "wavecrab-servo-bridge",
    version,
    about = "Drives the legs and publishes their feedback"
)]
struct Args {
    /// Scenario file: gait geometry (working volumes) and, for the fake backend, the terrain.
    #[arg(long)]
    scenario: PathBuf,
    /// Stack instance.
    #[arg(long, default_value = "default")]
    instance: String,
    /// Backend.
    #[arg(long, value_enum, default_value = "fake")]
    backend: BackendKind,
    /// Fake contact sensor: force of a loaded foot, N.
    #[arg(long, default_value_t = 100.0)]
    contact_force_n: f64,
    /// Fake contact sensor: noise amplitude, N.
    #[arg(long, default_value_t = 0.0)]
    contact_noise_n: f64,
    /// Fake contact sensor: one-sample bounce this many samples after each touch-down (0: none).
    #[arg(long, default_value_t = 0)]
    contact_bounce_after: u32,
    /// Fake contact sensor: noise seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Spin on the setpoints topic instead of sleeping until woken (lower latency; give the
    /// bridge a core of its own with --cpu).
    #[arg(long)]
    busy_poll: bool,
    /// CPU to pin the bridge to.
    #[arg(long)]
    cpu: Option<usize>,
}

// Counts the loop's heap allocations after warm-up (reported on the health topic; must be 0).
#[global_allocator]
static ALLOC: wavecrab_rt::alloc_count::Counting = wavecrab_rt::alloc_count::Counting;

/// Loop iterations before allocations are counted (first samples map shared memory).
const WARMUP_ITERATIONS: u64 = 100;

fn main() -> ExitCode {
    let args = Args::parse();
    wavecrab_rt::init_diagnostics();
    match run(args) {
        Ok(c) => c,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: Args) -> anyhow::Result<ExitCode> {
    let scenario = match Scenario::load(&args.scenario) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("{e}");
            return Ok(ExitCode::from(2));
        }
    };
    if let Err(e) = wavecrab_messages::check_instance(&args.instance) {
        eprintln!("--instance: {e}");
        return Ok(ExitCode::from(2));
    }
    let gait = Gait::new(scenario.params);
    let sensor = SensorModel {
        force_n: args.contact_force_n,
        noise_n: args.contact_noise_n,
        bounce_after: args.contact_bounce_after,
        seed: args.seed,
    };
    let mut backend: Box<dyn Backend> = match args.backend {
        BackendKind::Fake => Box::new(Fake::new(&scenario, sensor)),
    };
    let stop = wavecrab_rt::termination_flag()?;
    let stack = Stack::open(&args.instance, "servo-bridge")?;
    let setpoints_sub = if args.busy_poll {
        stack.polled_subscriber::<Setpoints>(Topic::Setpoints)?
    } else {
        stack.subscriber::<Setpoints>(Topic::Setpoints)?
    };
    if let Some(cpu) = args.cpu {
        let rt = wavecrab_rt::preflight(&wavecrab_rt::RtRequest {
            fifo_priority: None,
            cpu: Some(cpu),
            lock_memory: false,
            prefault_stack_bytes: 0,
        });
        tracing::info!("real time: {rt}");
    }
    let feedback_pub = stack.publisher::<Feedback>(Topic::Feedback)?;
    let health_pub = stack.publisher::<Health>(Topic::Health)?;
    tracing::info!("backend {} on instance `{}`", backend.name(), args.instance);

    let legs = gait.legs;
    let mut health = Health {
        version: VERSION,
        process: process::SERVO_BRIDGE,
        state: state::RUNNING,
        ..Health::default()
    };
    let mut last_tick = 0u64;
    let mut last_t = 0.0f64;
    let mut held = HeldTargets::initial(&scenario);
    let mut rejected = 0u64;
    let mut fb = Feedback {
        version: VERSION,
        ..Feedback::default()
    };
    let mut last_health = Instant::now() - Duration::from_secs(1);
    while !wavecrab_rt::terminated(&stop) {
        if last_health.elapsed() >= Duration::from_millis(100) {
            health.tick = last_tick;
            health.dropped = rejected;
            health.loop_allocations = wavecrab_rt::alloc_count::allocations();
            health_pub.send(&health)?;
            last_health = Instant::now();
        }
        if args.busy_poll {
            std::hint::spin_loop();
        } else {
            setpoints_sub.wait(Duration::from_millis(20))?;
        }
        while let Some(sp) = setpoints_sub.try_recv()? {
            if sp.version != VERSION || sp.legs as usize != legs {
                rejected += 1;
                continue;
            }
            if sp.tick <= last_tick {
                continue; // a re-sent tick
            }
            // Targets outside the working volume, or NaN, never reach an actuator: hold the
            // last valid target of that leg.
            let mut targets = held.targets;
            for i in 0..legs {
                let p: Vec3 = sp.foot_mm[i].into();
                if gait.in_working_volume(i, p) {
                    targets[i] = p;
                } else {
                    rejected += 1;
                    health.state = state::FAULT;
                }
            }
            held.targets = targets;
            let dt = sp.t_s - last_t;
            fb.tick = sp.tick;
            if let Err(e) = backend.cycle(last_t, dt.max(0.0), &targets[..legs], &mut fb) {
                health.state = state::FAULT;
                tracing::error!("backend fault at tick {}: {e}", sp.tick);
            }
            feedback_pub.send(&fb)?;
            last_tick = sp.tick;
            last_t = sp.t_s;
            health.iterations += 1;
            if health.iterations == WARMUP_ITERATIONS {
                wavecrab_rt::alloc_count::start_counting_this_thread();
            }
        }
    }
    health.state = state::STOPPING;
    let _ = health_pub.send(&health);
    tracing::info!("stopped at tick {last_tick}, {rejected} setpoints rejected");
    Ok(ExitCode::SUCCESS)
}

/// The last valid target of each leg.
struct HeldTargets {
    targets: [Vec3; MAX_LEGS],
}

impl HeldTargets {
    fn initial(s: &Scenario) -> Self {
        Self {
            targets: wavecrab_gait::engine::initial_pose(s.params),
        }
    }
}
