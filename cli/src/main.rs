//! `wavecrab`: the command-line front door.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use wavecrab_sim::{run, Report, RunOptions, Scenario};

mod bench;
mod children;
mod landings;
mod log;
mod measure;
mod plot;
mod replay;
mod run;
mod top;

#[derive(Parser)]
#[command(name = "wavecrab", version, about = "Terrain-adaptive wave-crab gait for walking robots")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a scenario offline: the gait engine in lockstep with a simulated robot.
    #[command(allow_negative_numbers = true)]
    Sim {
        /// Scenario file (TOML).
        #[arg(value_name = "FILE", required_unless_present = "scenario")]
        file: Option<PathBuf>,
        /// The old spelling of FILE (deprecated).
        #[arg(long, value_name = "FILE", conflicts_with = "file")]
        scenario: Option<PathBuf>,
        /// Tick rate, Hz (default: the scenario's, else 1000).
        #[arg(long)]
        tick_hz: Option<f64>,
        /// Locomotion cycles (default: the scenario's, else 3).
        #[arg(long)]
        cycles: Option<u32>,
        /// Fresh feedback samples the modelled contact monitor needs to confirm a touch-down,
        /// N from 1 to 50: a touch-down reaches the gait engine N - 1 ticks after the step
        /// that made it, as in a stack run with the same `--debounce` (default: the
        /// monitor's, 2).
        #[arg(long)]
        debounce: Option<u32>,
        /// Write the JSON report to PATH, or to standard output with `-`.
        #[arg(long, value_name = "PATH|-")]
        json: Option<String>,
        /// Write an SVG of LSM versus time and the gait diagram.
        #[arg(long, value_name = "PATH.svg")]
        plot: Option<PathBuf>,
    },
    /// Run the multi-process stack: coordinator, servo bridge (fake backend), contact monitor
    /// and logger. With no arguments it walks the built-in O-type terrain for three cycles.
    #[command(allow_negative_numbers = true)]
    Run(run::RunArgs),
    /// Inspect a recording: `info` or `export`.
    #[command(allow_negative_numbers = true)]
    Log {
        #[command(subcommand)]
        what: Log,
    },
    /// Re-run a recording: the gait engine on its inputs (`--check`), or its setpoints into
    /// the fake servo bridge and the contact monitor (`--against fake`). Exit 0 identical,
    /// 1 different.
    #[command(allow_negative_numbers = true)]
    Replay {
        /// Recording (MCAP).
        file: PathBuf,
        /// Run the gait engine on the recorded contact events and commands and compare every
        /// setpoint and gait event.
        #[arg(long)]
        check: bool,
        /// Play the recorded setpoints into these processes and compare their contact events.
        #[arg(long, value_enum)]
        against: Option<replay::Against>,
    },
    /// SVG plots of a recording: LSM, gait diagram, foot trajectories, stroke and speed,
    /// terrain map.
    #[command(allow_negative_numbers = true)]
    Plot {
        /// Recording (MCAP).
        file: PathBuf,
        /// Folder for the SVGs (default: <recording stem>-plots beside it; `--out`, the old
        /// spelling, still works).
        #[arg(long = "out-dir", alias = "out", value_name = "DIR")]
        out: Option<PathBuf>,
    },
    /// Latency benchmarks of this machine, each with its baseline measured in the same run:
    /// engine tick, loop lateness against a bare clock_nanosleep loop, setpoint delivery
    /// against raw iceoryx2 and a Unix socket, reaction, allocations and memory per process.
    #[command(allow_negative_numbers = true)]
    Bench(bench::BenchArgs),
    /// A live view of a running stack: per process state, health and loop lateness, topic
    /// rates and ages, leg phases, stroke, LSM, the last adaptation.
    #[command(allow_negative_numbers = true)]
    Top(top::TopArgs),
    /// The receiving process of `wavecrab bench`'s delivery measurement.
    #[command(hide = true)]
    #[command(allow_negative_numbers = true)]
    BenchPeer {
        #[arg(long)]
        transport: String,
        #[arg(long)]
        mode: String,
        #[arg(long)]
        instance: String,
        #[arg(long)]
        cpu: usize,
        #[arg(long, default_value_t = 0)]
        priority: i32,
    },
    /// One sending process of `wavecrab bench`'s delivery measurement.
    #[command(hide = true)]
    #[command(allow_negative_numbers = true)]
    BenchSender(bench::peer::Delivery),
    /// Send an operator command to a running stack's coordinator.
    #[command(allow_negative_numbers = true)]
    Ctl {
        /// Stack instance.
        #[arg(long, default_value = "default")]
        instance: String,
        #[command(subcommand)]
        what: Ctl,
    },
}

#[derive(Subcommand)]
enum Log {
    /// Topics, message counts, rates, duration, drops and gaps; says whether the file was
    /// truncated.
    #[command(allow_negative_numbers = true)]
    Info {
        /// Recording (MCAP).
        #[arg(required_unless_present = "json")]
        file: Option<PathBuf>,
        /// Write JSON instead of text, to PATH or `-` (standard output). The old spelling, a
        /// bare `--json` before the recording, still means `-`.
        #[arg(long, value_name = "PATH|-")]
        json: Option<String>,
    },
    /// The messages of one topic as CSV or JSON lines.
    #[command(allow_negative_numbers = true)]
    Export {
        /// Recording (MCAP).
        file: PathBuf,
        /// Topic (`wavecrab log info` lists them).
        #[arg(long, required_unless_present = "foxglove")]
        topic: Option<String>,
        /// Write an MCAP file for Foxglove instead: every recorded channel, plus the 3D scene
        /// (`/scene`, `foxglove.SceneUpdate`) and transforms (`/tf`) the telemetry service
        /// serves live, one per 40 ms of gait time. Needs --out.
        #[arg(long, conflicts_with_all = ["topic", "format"], requires = "out")]
        foxglove: bool,
        /// Output format.
        #[arg(long, value_enum, default_value = "csv")]
        format: log::Format,
        /// Output file (default: standard output).
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum Ctl {
    /// Start, or resume after a stop.
    #[command(allow_negative_numbers = true)]
    Start,
    /// Stop at the next four-leg stance and hold.
    #[command(allow_negative_numbers = true)]
    Stop,
    /// Set the body speed (mm/s) from the next cycle boundary.
    #[command(allow_negative_numbers = true)]
    Speed {
        /// mm/s.
        mm_s: f64,
    },
    /// Set the crab angle (degrees).
    #[command(allow_negative_numbers = true)]
    CrabAngle {
        /// Degrees.
        deg: f64,
    },
}

/// Spellings of earlier releases that still work, each `(subcommand, old, new)`: a note says
/// what to write instead. They go in the next release.
const DEPRECATED: [(&str, &str, &str); 4] = [
    ("sim", "--scenario", "the file as the first argument: wavecrab sim FILE"),
    ("run", "--duration", "--duration-s"),
    ("bench", "--soak", "--soak-min"),
    ("plot", "--out", "--out-dir"),
];

/// The deprecation notes for a command line (`argv` without the program name).
fn deprecation_notes(argv: &[String]) -> Vec<String> {
    let Some(sub) = argv.first() else { return Vec::new() };
    DEPRECATED
        .iter()
        .filter(|(s, old, _)| {
            s == sub
                && argv[1..].iter().take_while(|a| *a != "--").any(|a| a == old || a.starts_with(&format!("{old}=")))
        })
        .map(|(s, old, new)| format!("wavecrab {s}: {old} is deprecated and goes in the next release: write {new}"))
        .collect()
}

fn main() -> ExitCode {
    let argv: Vec<String> = std::env::args().skip(1).collect();
    for note in deprecation_notes(&argv) {
        eprintln!("{note}");
    }
    let cli = Cli::parse();
    match cli.command {
        Command::Run(args) => match run::run(args) {
            Ok(code) => code,
            Err(e) => {
                eprintln!("wavecrab run: {e:#}");
                ExitCode::FAILURE
            }
        },
        Command::Bench(args) => done("bench", bench::command(&args)),
        Command::BenchPeer { transport, mode, instance, cpu, priority } => {
            done("bench-peer", bench::peer::run(&transport, &mode, &instance, cpu, priority))
        }
        Command::BenchSender(d) => done("bench-sender", bench::peer::run_sender(&d)),
        Command::Top(args) => done("top", top::run(&args)),
        Command::Log { what } => {
            let r = match what {
                Log::Info { file: Some(file), json } => log::info_command(&file, json.as_deref()).map(|_| true),
                Log::Info { file: None, json } => {
                    // `log info --json FILE`: the switch of earlier releases.
                    let file = PathBuf::from(json.unwrap_or_default());
                    eprintln!("wavecrab log info: a bare --json is deprecated: write `--json - {}`", file.display());
                    log::info_command(&file, Some("-")).map(|_| true)
                }
                Log::Export { file, foxglove: true, out: Some(out), .. } => log::export_foxglove(&file, &out),
                Log::Export { file, topic, format, out, .. } => {
                    log::export_command(&file, topic.as_deref().unwrap_or_default(), format, out.as_deref())
                }
            };
            match r {
                Ok(true) => ExitCode::SUCCESS,
                Ok(false) => ExitCode::from(2),
                // The reader stopped reading (`| head`): not an error.
                Err(e) if broken_pipe(&e) => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("wavecrab log: {e:#}");
                    ExitCode::from(2)
                }
            }
        }
        Command::Replay { file, check, against } => {
            if !check && against.is_none() {
                eprintln!("wavecrab replay: say what to do: --check, --against fake, or both");
                return ExitCode::from(2);
            }
            match replay::command(&file, check, against) {
                Ok(true) => ExitCode::SUCCESS,
                Ok(false) => ExitCode::FAILURE,
                Err(e) => {
                    eprintln!("wavecrab replay: {e:#}");
                    ExitCode::from(2)
                }
            }
        }
        Command::Plot { file, out } => match plot::command(&file, out.as_deref()) {
            Ok(files) => {
                for f in files {
                    println!("{}", f.display());
                }
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("wavecrab plot: {e:#}");
                ExitCode::from(2)
            }
        },
        Command::Ctl { instance, what } => {
            use wavecrab_messages::{command_kind, Command as Cmd, VERSION};
            let (kind, value) = match what {
                Ctl::Start => (command_kind::START, 0.0),
                Ctl::Stop => (command_kind::STOP, 0.0),
                Ctl::Speed { mm_s } => (command_kind::SET_SPEED, mm_s),
                Ctl::CrabAngle { deg } => (command_kind::SET_CRAB_ANGLE, deg),
            };
            match wavecrab_messages::ipc::command(
                &instance,
                Cmd { version: VERSION, kind, value },
                std::time::Duration::from_secs(3),
            ) {
                Ok(r) if r.accepted != 0 => {
                    println!("accepted: {}", r.reason());
                    ExitCode::SUCCESS
                }
                Ok(r) => {
                    eprintln!("rejected: {}", r.reason());
                    ExitCode::FAILURE
                }
                Err(e) => {
                    eprintln!("wavecrab ctl: {e}");
                    ExitCode::from(2)
                }
            }
        }
        Command::Sim { file, scenario, tick_hz, cycles, debounce, json, plot } => {
            match sim(&file.or(scenario).unwrap_or_default(), tick_hz, cycles, debounce, json, plot) {
                Ok(()) => ExitCode::SUCCESS,
                Err(SimError::Input(msg)) => {
                    eprintln!("{msg}");
                    ExitCode::from(2)
                }
                Err(SimError::Other(e)) => {
                    eprintln!("error: {e:#}");
                    ExitCode::FAILURE
                }
            }
        }
    }
}

/// A command's exit: success, or its error under the command's name and failure.
fn done(command: &str, r: anyhow::Result<()>) -> ExitCode {
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("wavecrab {command}: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Prints a command's human-readable text: on standard output, or on standard error when
/// `json` is `-` (standard output then holds the JSON).
pub(crate) fn print_human(json: Option<&str>, text: &str) {
    if json == Some("-") {
        eprint!("{text}");
    } else {
        print!("{text}");
    }
}

/// Writes `value` as pretty JSON to the file `dest`, or to standard output for `-`.
pub(crate) fn write_json(dest: &str, value: &impl serde::Serialize) -> anyhow::Result<()> {
    let json = serde_json::to_string_pretty(value).context("encoding JSON")?;
    if dest == "-" {
        let mut out = std::io::stdout().lock();
        writeln!(out, "{json}").context("writing JSON to standard output")?;
    } else {
        std::fs::write(dest, json + "\n").with_context(|| format!("writing {dest}"))?;
    }
    Ok(())
}

fn broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>().is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
            || c.downcast_ref::<csv::Error>().is_some_and(
                |x| matches!(x.kind(), csv::ErrorKind::Io(io) if io.kind() == std::io::ErrorKind::BrokenPipe),
            )
    })
}

enum SimError {
    /// Bad input: nothing ran (exit 2).
    Input(String),
    Other(anyhow::Error),
}

impl From<anyhow::Error> for SimError {
    fn from(e: anyhow::Error) -> Self {
        SimError::Other(e)
    }
}

fn load_scenario(path: &Path) -> Result<Scenario, SimError> {
    let src = std::fs::read_to_string(path)
        .map_err(|e| SimError::Input(format!("{}: cannot read the scenario: {e}", path.display())))?;
    Scenario::from_toml_str(&src, &path.display().to_string()).map_err(|e| SimError::Input(e.to_string()))
}

fn sim(
    path: &Path,
    tick_hz: Option<f64>,
    cycles: Option<u32>,
    debounce: Option<u32>,
    json: Option<String>,
    plot: Option<PathBuf>,
) -> Result<(), SimError> {
    let scenario = load_scenario(path)?;
    let tick_hz = tick_hz.unwrap_or(scenario.tick_hz);
    if !(tick_hz.is_finite() && (10.0..=100_000.0).contains(&tick_hz)) {
        return Err(SimError::Input(format!("--tick-hz must be from 10 to 100000, got {tick_hz}")));
    }
    let cycles = cycles.unwrap_or(scenario.cycles);
    if cycles == 0 || cycles > 250 {
        return Err(SimError::Input(format!("--cycles must be from 1 to 250, got {cycles}")));
    }
    let debounce = run::checked_debounce(debounce).map_err(SimError::Input)?;
    let report = run(&scenario, RunOptions { tick_hz, cycles, debounce });
    let to_stdout = json.as_deref() == Some("-");
    print_human(json.as_deref(), &human_summary(&report));
    // Every file written is named (on standard error when standard output holds the JSON).
    let say = |what: &str, path: &std::path::Path| {
        if to_stdout {
            eprintln!("  {what}: {}", path.display());
        } else {
            println!("  {what}: {}", path.display());
        }
    };
    if let Some(dest) = json {
        write_json(&dest, &report)?;
        if dest != "-" {
            say("json", std::path::Path::new(&dest));
        }
    }
    if let Some(svg) = plot {
        let text = wavecrab_sim::plot::svg(&report);
        std::fs::write(&svg, text).with_context(|| format!("writing {}", svg.display()))?;
        say("plot", &svg);
        if let Some(text) = wavecrab_sim::plot::measured_svg(&report) {
            // Beside the plot: NAME-velocity.svg (as the paper's Figs 20 and 21).
            let stem = svg.file_stem().and_then(|s| s.to_str()).unwrap_or("plot");
            let path = svg.with_file_name(format!("{stem}-velocity.svg"));
            std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
            say("velocity plot", &path);
        }
    }
    Ok(())
}

pub(crate) fn human_summary(r: &Report) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let p = &r.params;
    let _ = writeln!(
        s,
        "scenario {}: {} legs, beta {}, v0 {} mm/s, R0 {} mm, T0 {:.6} s, {} Hz",
        r.scenario, p.legs, p.duty_factor, p.speed_mm_s, p.stroke_mm, p.period_s, r.tick_hz
    );
    for c in &r.cycles {
        let _ = writeln!(s, "  cycle {}: min LSM {:.3} mm at {}", c.index, c.min_lsm_mm, c.min_lsm_event);
    }
    for c in &r.controls {
        match c.kind {
            "hollow" => {
                let _ = writeln!(
                    s,
                    "  hollow control, leg {} at {:.3} s (cycle {}): {} steps to stroke {:.3} mm, h_e {:.3} mm",
                    c.leg,
                    c.t_s,
                    c.cycle,
                    c.steps.unwrap_or(0),
                    c.stroke_mm,
                    c.h_e_mm.unwrap_or(0.0)
                );
            }
            _ => {
                let _ = writeln!(
                    s,
                    "  protrusion control, leg {} at {:.3} s (cycle {}): stroke {:.3} mm, t_m {:.4} s",
                    c.leg,
                    c.t_s,
                    c.cycle,
                    c.stroke_mm,
                    c.t_m_s.unwrap_or(0.0)
                );
            }
        }
    }
    let m = &r.summary;
    let _ = writeln!(
        s,
        "  walked {:.1} mm in {:.3} s: mean speed {:.4} mm/s (commanded {} mm/s)",
        m.distance_mm, m.duration_s, m.mean_speed_mm_s, m.commanded_speed_mm_s
    );
    if let Some(stop) = m.stop {
        let _ = writeln!(s, "  STOPPED: {}", stop.describe());
        if let Some([met, reach]) = m.stop_step_mm {
            let _ = writeln!(
                s,
                "  the foot met the step {met:.1} mm above the base plane; the leg reaches {reach:.1} mm above it \
                 (a higher clearance-mm lifts the transfers higher, up to that)"
            );
        }
    } else if !m.completed {
        let _ = writeln!(s, "  did not complete the requested cycles");
    }
    if let Some(me) = &r.measured {
        let _ = writeln!(
            s,
            "  measured: mean body velocity {:.4} mm/s ({}-point median of positions every {} s)",
            me.mean_velocity_mm_s,
            wavecrab_sim::measure::MEDIAN_POINTS,
            me.sample_period_s
        );
        let heights = me.cycle_heights.iter().map(|c| c.body_above_ground_mm);
        let (lo, hi) = heights.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), h| (lo.min(h), hi.max(h)));
        if lo <= hi {
            let _ = writeln!(
                s,
                "  body above the ground under its supports at the cycles' ends: {lo:.2} to {hi:.2} mm (H0 {} mm)",
                p.base_height_mm
            );
        }
        let map = &me.terrain_map;
        let _ = writeln!(
            s,
            "  terrain map against the true ground: RMS error {:.4} mm, max {:.4} mm, over {} footholds",
            map.rms_error_mm, map.max_error_mm, map.footholds
        );
    }
    s
}
