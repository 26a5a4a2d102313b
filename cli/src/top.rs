//! `wavecrab top`: a live view of a running stack, from its health and state topics only
//! (polled subscribers: a slow or stopped viewer never blocks a publisher).

use std::time::{Duration, Instant};

use wavecrab_messages::ipc::Stack;
use wavecrab_messages::{process, state, EventCode, GaitEvent, Health, Setpoints, Topic, VERSION};

/// Options of `wavecrab top`.
#[derive(Debug, Clone, clap::Args)]
pub struct TopArgs {
    /// Stack instance.
    #[arg(long, default_value = "default")]
    pub instance: String,
    /// Redraw every this many ms.
    #[arg(long, default_value_t = 500)]
    pub interval_ms: u64,
    /// Print this many frames, then exit (0: until interrupted).
    #[arg(long, default_value_t = 0)]
    pub frames: u64,
}

#[derive(Default, Clone, Copy)]
struct Rate {
    count: u64,
    last_at: Option<Instant>,
    window_count: u64,
    hz: f64,
}

impl Rate {
    fn seen(&mut self, n: u64) {
        if n > 0 {
            self.count += n;
            self.window_count += n;
            self.last_at = Some(Instant::now());
        }
    }
    fn roll(&mut self, dt_s: f64) {
        self.hz = self.window_count as f64 / dt_s.max(1e-3);
        self.window_count = 0;
    }
    fn age(&self) -> String {
        match self.last_at {
            Some(t) => format!("{:.2} s", t.elapsed().as_secs_f64()),
            None => "never".into(),
        }
    }
}

fn state_name(s: u8) -> &'static str {
    match s {
        state::STARTING => "starting",
        state::RUNNING => "running",
        state::HOLDING => "holding",
        state::FAULT => "FAULT",
        state::STOPPING => "stopping",
        _ => "?",
    }
}

fn mode_name(m: u8) -> &'static str {
    match m {
        0 => "walking",
        1 => "hollow control",
        2 => "stopped",
        3 => "halted",
        4 => "repositioning",
        _ => "?",
    }
}

/// Runs the view; returns when interrupted or after `--frames`.
pub fn run(args: &TopArgs) -> anyhow::Result<()> {
    let stop = wavecrab_rt::termination_flag()?;
    let stack = Stack::open_with(&args.instance, &format!("top-{}", std::process::id()), false)?;
    let health_sub = stack.observer::<Health>(Topic::Health)?;
    let setpoints_sub = stack.observer::<Setpoints>(Topic::Setpoints)?;
    let events_sub = stack.observer::<GaitEvent>(Topic::GaitEvents)?;
    let mut health: [Option<(Health, Instant)>; 5] = [None; 5];
    let mut last_sp: Option<Setpoints> = None;
    let mut last_adaptation: Option<GaitEvent> = None;
    let (mut r_health, mut r_sp, mut r_ev) = (Rate::default(), Rate::default(), Rate::default());
    let mut frames = 0u64;
    let mut window = Instant::now();
    let interval = Duration::from_millis(args.interval_ms.clamp(50, 10_000));
    let tty = std::io::IsTerminal::is_terminal(&std::io::stdout());
    while !wavecrab_rt::terminated(&stop) {
        let frame_start = Instant::now();
        while frame_start.elapsed() < interval && !wavecrab_rt::terminated(&stop) {
            std::thread::sleep(Duration::from_millis(20));
            let mut n = 0;
            while let Some(h) = health_sub.try_recv()? {
                if h.version == VERSION && (h.process as usize) < health.len() {
                    health[h.process as usize] = Some((h, Instant::now()));
                }
                n += 1;
            }
            r_health.seen(n);
            let mut n = 0;
            while let Some(s) = setpoints_sub.try_recv()? {
                last_sp = Some(s);
                n += 1;
            }
            r_sp.seen(n);
            let mut n = 0;
            while let Some(e) = events_sub.try_recv()? {
                let k = e.kind;
                if k == EventCode::HollowControl as u8
                    || k == EventCode::ProtrusionControl as u8
                    || k == EventCode::VelocityControl as u8
                    || k == EventCode::Stop as u8
                {
                    last_adaptation = Some(e);
                }
                n += 1;
            }
            r_ev.seen(n);
        }
        let dt = window.elapsed().as_secs_f64();
        window = Instant::now();
        for r in [&mut r_health, &mut r_sp, &mut r_ev] {
            r.roll(dt);
        }
        let mut s = String::new();
        use std::fmt::Write as _;
        if tty {
            s.push_str("\x1b[H\x1b[2J");
        }
        let _ = writeln!(s, "wavecrab top: instance {}  (Ctrl-C to quit)", args.instance);
        let _ = writeln!(
            s,
            "{:<16} {:<9} {:>10} {:>8} {:>9} {:>9} {:>9} {:>9} {:>8} {:>7} {:>8}",
            "process", "state", "tick", "misses", "p50 us", "p99 us", "p99.9 us", "max us", "dropped", "allocs", "age"
        );
        for code in [process::COORDINATOR, process::SERVO_BRIDGE, process::CONTACT_MONITOR, process::LOGGER] {
            match &health[code as usize] {
                Some((h, at)) => {
                    let _ = writeln!(
                        s,
                        "{:<16} {:<9} {:>10} {:>8} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>8} {:>7} {:>6.1} s{}",
                        process::name(code),
                        state_name(h.state),
                        h.tick,
                        h.deadline_misses,
                        h.lateness_p50_ns as f64 / 1e3,
                        h.lateness_p99_ns as f64 / 1e3,
                        h.lateness_p999_ns as f64 / 1e3,
                        h.lateness_max_ns as f64 / 1e3,
                        h.dropped,
                        h.loop_allocations,
                        at.elapsed().as_secs_f64(),
                        if h.reason == 0 {
                            String::new()
                        } else {
                            format!("  {}", wavecrab_messages::reason::name(h.reason))
                        }
                    );
                }
                None => {
                    let _ = writeln!(s, "{:<16} {:<9}", process::name(code), "not seen");
                }
            }
        }
        // The servo bridge's bus cycles (a hardware description's buses), beside its loop.
        if let Some((h, _)) = &health[process::SERVO_BRIDGE as usize] {
            if h.bus_cycle_max_ns > 0 {
                let _ = writeln!(
                    s,
                    "bus cycles: p50 {:.1} us  p99 {:.1} us  max {:.1} us  over the period {}  skipped setpoints {}  IPC errors {}",
                    h.bus_cycle_p50_ns as f64 / 1e3,
                    h.bus_cycle_p99_ns as f64 / 1e3,
                    h.bus_cycle_max_ns as f64 / 1e3,
                    h.bus_cycle_overruns,
                    h.skipped_setpoints,
                    h.ipc_errors
                );
            }
        }
        if health[process::LOGGER as usize].is_none() {
            // Observers read what the logger relays, never the control loops themselves.
            let _ = writeln!(
                s,
                "(top reads the stack through the logger's relay: with no logger on instance `{}`, nothing shows)",
                args.instance
            );
        }
        let _ = writeln!(s, "{:<16} {:>9} {:>12}", "topic", "rate/s", "last sample");
        for (name, r) in [("setpoints", &r_sp), ("gait_events", &r_ev), ("health", &r_health)] {
            let _ = writeln!(s, "{:<16} {:>9.1} {:>12}", name, r.hz, r.age());
        }
        match &last_sp {
            Some(sp) => {
                let _ = writeln!(
                    s,
                    "gait: {}  t {:.2} s  cycle {:.3}  stroke {:.3} mm  speed {:.3} mm/s  LSM {:.3} mm  walked {:.1} mm",
                    mode_name(sp.mode),
                    sp.t_s,
                    sp.gait_time,
                    sp.stroke_mm,
                    sp.speed_mm_s,
                    sp.lsm_mm,
                    sp.travel_mm
                );
                let legs = (sp.legs as usize).min(sp.leg_state.len());
                let mut line = String::from("legs:");
                for i in 0..legs {
                    let st = match sp.leg_state[i] {
                        0 => "support",
                        1 => "transfer",
                        _ => "extra-transfer",
                    };
                    let _ = write!(line, "  {}: {st} ({:.2})", i + 1, sp.local_phase[i]);
                }
                let _ = writeln!(s, "{line}");
            }
            None => {
                let _ = writeln!(s, "gait: no setpoints yet");
            }
        }
        if let (Some((h, _)), Some(sp)) = (&health[process::COORDINATOR as usize], &last_sp) {
            let lines = crate::landings::lines(h, sp.legs as usize);
            if !lines.is_empty() {
                let _ = writeln!(
                    s,
                    "landings (mm of descent before the planned end; on time within {:.4} mm):",
                    h.landing_tolerance_mm
                );
                for l in lines {
                    let _ = writeln!(s, "  {l}");
                }
            }
        }
        match last_adaptation.and_then(|e| e.to_event().map(|ev| (e, ev))) {
            Some((e, ev)) => {
                let _ = writeln!(s, "last adaptation: tick {} leg {}: {:?}", e.tick, e.leg, ev.kind);
            }
            None => {
                let _ = writeln!(s, "last adaptation: none");
            }
        }
        print!("{s}");
        if !tty {
            println!();
        }
        frames += 1;
        if args.frames > 0 && frames >= args.frames {
            break;
        }
    }
    Ok(())
}
