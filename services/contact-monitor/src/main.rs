//! wavecrab-contact-monitor: turns servo feedback into touch-down, early-contact and
//! no-contact events for the coordinator (its only source of contact information).

use wavecrab_contact_monitor::{detect, Monitor};

use clap::Parser;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use wavecrab_messages::ipc::reconnect;
use wavecrab_messages::{process, reason, state, ContactBatch, Feedback, Health, Setpoints, Topic, VERSION};

/// Detects foot contacts from servo feedback.
#[derive(Parser, Debug)]
#[command(name = "wavecrab-contact-monitor", version)]
struct Args {
    #[command(flatten)]
    common: wavecrab_service::Common,
    #[command(flatten)]
    rt: wavecrab_service::RtArgs,
    /// A foot is loaded above this contact force, N.
    #[arg(long, default_value_t = 20.0)]
    force_threshold_n: f64,
    /// Consecutive samples that confirm a touch-down or a lift.
    #[arg(long, default_value_t = detect::DEFAULT_DEBOUNCE)]
    debounce: u32,
    /// Tracking error that means a foot landed, mm (0: off).
    #[arg(long, default_value_t = 2.0)]
    tracking_mm: f64,
    /// Test aid: report the publish of this contact batch (counted from 1) as failed (0: never).
    #[arg(long, default_value_t = 0, hide = true)]
    fault_ipc_after: u64,
}

// Counts the loop's heap allocations after warm-up (reported on the health topic; must be 0).
#[global_allocator]
static ALLOC: wavecrab_rt::alloc_count::Counting = wavecrab_rt::alloc_count::Counting;

/// Loop iterations before allocations are counted (first samples map shared memory).
const WARMUP_ITERATIONS: u64 = 100;

fn main() -> ExitCode {
    wavecrab_service::main("contact-monitor", run)
}

fn run(args: Args) -> anyhow::Result<ExitCode> {
    if let Err(code) = wavecrab_service::check_instance(&args.common.instance) {
        return Ok(code);
    }
    if !(args.force_threshold_n.is_finite() && args.force_threshold_n > 0.0) {
        return wavecrab_service::usage(format!(
            "--force-threshold-n must be positive, got {}",
            args.force_threshold_n
        ));
    }
    if args.debounce == 0 || args.debounce > detect::MAX_DEBOUNCE {
        return wavecrab_service::usage(format!(
            "--debounce must be from 1 to {}, got {}",
            detect::MAX_DEBOUNCE,
            args.debounce
        ));
    }
    if !(args.tracking_mm.is_finite() && args.tracking_mm >= 0.0) {
        return wavecrab_service::usage(format!("--tracking-mm must be 0 (off) or positive, got {}", args.tracking_mm));
    }
    let wavecrab_service::Started { stop, stack } = wavecrab_service::open(&args.common.instance, "contact-monitor")?;
    let feedback_sub = stack.subscriber::<Feedback>(Topic::Feedback)?;
    let setpoints_sub = stack.polled_subscriber::<Setpoints>(Topic::Setpoints)?;
    let contacts_pub = stack.publisher::<ContactBatch>(Topic::Contacts)?;
    let health_pub = stack.publisher::<Health>(Topic::Health)?;
    let mut mon = Monitor::new(detect::Settings {
        force_threshold_n: args.force_threshold_n,
        debounce: args.debounce,
        tracking_mm: args.tracking_mm,
    });
    let mut health = Health {
        version: VERSION,
        process: process::CONTACT_MONITOR,
        state: state::RUNNING,
        debounce: args.debounce,
        ..Health::default()
    };
    let mut last_health = Instant::now() - Duration::from_secs(1);
    let mut invalid = 0u64;
    let mut last_batch = ContactBatch::default();
    let mut reconnect_max_ns = 0u64;
    let source_id = wavecrab_messages::wall_ns();
    let mut batch_seq = 0u64;
    if let Err(code) = wavecrab_service::preflight(&args.rt) {
        return Ok(code);
    }
    let (heartbeat, supervisor) = wavecrab_service::supervise(&stop)?;
    // An IPC call of the loop failed: counted, and no contact batch is sent from then on (a
    // lost batch could hide a touch-down), so the coordinator's feedback watch stops the gait
    // at the next four-leg stance. The process goes on, reporting why, until restarted.
    let mut ipc_failed = false;
    macro_rules! ipc {
        ($call:expr, $otherwise:expr) => {
            match $call {
                Ok(v) => v,
                Err(e) => {
                    if !ipc_failed {
                        tracing::error!("{e}: no more contact batches; the coordinator stops the gait");
                    }
                    ipc_failed = true;
                    health.ipc_errors += 1;
                    health.state = state::FAULT;
                    health.reason = reason::IPC_FAILED;
                    heartbeat.set_reason(reason::IPC_FAILED);
                    $otherwise
                }
            }
        };
    }
    while !wavecrab_rt::terminated(&stop) {
        heartbeat.beat();
        if last_health.elapsed() >= Duration::from_millis(100) {
            health.dropped = invalid + mon.det.gaps;
            health.loop_allocations = wavecrab_rt::alloc_count::allocations();
            health.reconnect_allocations = wavecrab_rt::alloc_count::housekeeping_allocations();
            health.reconnect_max_ns = reconnect_max_ns;
            ipc!(health_pub.send(&health), ());
            last_health = Instant::now();
        }
        // A wait that fails must not leave the loop spinning at its priority.
        ipc!(feedback_sub.wait(Duration::from_millis(20)), std::thread::sleep(Duration::from_millis(20)));
        // Connect to peers that joined or restarted first (allocates, counted apart).
        let took_ns = ipc!(reconnect(&[&feedback_sub, &setpoints_sub, &contacts_pub, &health_pub]), 0);
        reconnect_max_ns = reconnect_max_ns.max(took_ns);
        while let Some(sp) = ipc!(setpoints_sub.try_recv(), None) {
            mon.setpoints(&sp);
        }
        while let Some(fb) = ipc!(feedback_sub.try_recv(), None) {
            if fb.version != VERSION {
                invalid += 1;
                continue;
            }
            if fb.tick == last_batch.tick && fb.run_id == last_batch.run_id && health.iterations > 0 {
                // The same feedback again (the bridge answered a re-sent tick): answer with
                // the same batch, without counting the sample twice.
                if !ipc_failed {
                    ipc!(contacts_pub.send(&last_batch), ());
                }
                continue;
            }
            if fb.holding != 0 {
                // The bridge reports held legs: no setpoints are being followed, nothing to
                // detect (and no batch: the coordinator counts batches as answers).
                continue;
            }
            // The setpoints of this tick normally arrived before its feedback.
            while let Some(sp) = ipc!(setpoints_sub.try_recv(), None) {
                mon.setpoints(&sp);
            }
            let mut batch = mon.feedback(&fb);
            batch.run_id = fb.run_id;
            batch.source_id = source_id;
            batch_seq += 1;
            batch.seq = batch_seq;
            let sent = if args.fault_ipc_after > 0 && batch_seq == args.fault_ipc_after {
                let what = "scripted fault (--fault-ipc-after)".to_owned();
                Err(wavecrab_messages::ipc::IpcError { service: contacts_pub.name().to_owned(), what })
            } else if ipc_failed {
                Ok(())
            } else {
                contacts_pub.send(&batch)
            };
            ipc!(sent, ());
            last_batch = batch;
            if mon.det.stuck_legs != 0 && !ipc_failed {
                health.reason = reason::SENSOR_STUCK;
                heartbeat.set_reason(reason::SENSOR_STUCK);
            }
            health.tick = fb.tick;
            health.iterations += 1;
            if health.iterations == WARMUP_ITERATIONS {
                wavecrab_rt::alloc_count::start_counting_this_thread();
            }
        }
    }
    health.state = state::STOPPING;
    let _ = health_pub.send(&health);
    let _ = supervisor.join();
    Ok(ExitCode::SUCCESS)
}
