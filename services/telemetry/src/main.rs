//! wavecrab-telemetry: serves the walking stack to Foxglove (or Lichtblick) over the
//! Foxglove WebSocket protocol, with a 3D scene. It reads what the logger relays (an
//! observer, never a reader of a control loop's own services), at normal priority; a slow
//! client loses samples from its own bounded queue and never slows the stack.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant};

use clap::Parser;
use foxglove::websocket::service::{Service, ServiceSchema};
use foxglove::{Channel, ChannelBuilder, RawChannel, Schema, WebSocketServer};
use schemars::JsonSchema;
use serde::Serialize;
use wavecrab_messages::ipc::Sub;
use wavecrab_messages::{
    command_kind, process, Command, ContactBatch, CoordinatorConfig, Feedback, GaitEvent, Health, Setpoints, Topic,
    VERSION,
};
use wavecrab_telemetry::channels::{self, ProcessScalars, Scalars, Status, PER_TICK_HZ, SCENE_EVERY};
use wavecrab_telemetry::scene::{self, Footholds, Geometry};

/// Serves the stack to Foxglove over WebSocket.
#[derive(Parser, Debug)]
#[command(name = "wavecrab-telemetry", version)]
struct Args {
    #[command(flatten)]
    common: wavecrab_service::Common,
    /// The scenario the stack walks (the robot's geometry, for the scene).
    #[arg(long)]
    scenario: PathBuf,
    /// Where to listen, [ADDR:]PORT. The default serves this machine only; another address
    /// (an interface of the robot) only when given here.
    #[arg(long, default_value = "127.0.0.1:8765")]
    listen: String,
    /// Offer the operator commands (stop, start, speed) as Foxglove services, through the
    /// coordinator's own validation as `wavecrab ctl`. Off by default: read-only.
    #[arg(long)]
    allow_commands: bool,
    /// Messages each client's queue holds before the oldest are dropped.
    #[arg(long, default_value_t = 1024)]
    client_queue: usize,
}

fn main() -> ExitCode {
    wavecrab_service::main("telemetry", run)
}

/// `[ADDR:]PORT`, the address defaulting to loopback.
fn listen_addr(s: &str) -> Result<SocketAddr, String> {
    let full = if s.contains(':') { s.to_owned() } else { format!("127.0.0.1:{s}") };
    full.parse().map_err(|e| format!("--listen {s:?}: not [ADDR:]PORT ({e})"))
}

/// A JSON channel with the recordings' schema of `T`.
fn json_channel<T: JsonSchema>(topic: &str) -> anyhow::Result<Arc<RawChannel>> {
    let (name, schema) = channels::json_schema::<T>();
    ChannelBuilder::new(topic)
        .message_encoding("json")
        .schema(Schema::new(name, "jsonschema", schema))
        .build_raw()
        .map_err(|e| anyhow::anyhow!("channel {topic}: {e}"))
}

fn log_json<T: Serialize>(ch: &RawChannel, v: &T, sent: &mut BTreeMap<String, u64>) {
    if let Ok(bytes) = serde_json::to_vec(v) {
        ch.log(&bytes);
        *sent.entry(ch.topic().to_owned()).or_default() += 1;
    }
}

fn unix_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

/// Request and response of the command services.
#[derive(Debug, Default, serde::Deserialize, JsonSchema)]
struct SpeedRequest {
    /// Body speed to set, mm/s.
    speed_mm_s: f64,
}

#[derive(Debug, Serialize, JsonSchema)]
struct CommandResponse {
    /// The coordinator accepted the command.
    accepted: bool,
    /// What it said (why it refused, or what it will do).
    message: String,
}

fn command_service(instance: &str, name: &'static str, kind: u8) -> Service {
    let (req_name, req_schema) = channels::json_schema::<SpeedRequest>();
    let (resp_name, resp_schema) = channels::json_schema::<CommandResponse>();
    let mut schema = ServiceSchema::new(format!("wavecrab.{name}"))
        .with_response("json", Schema::new(resp_name, "jsonschema", resp_schema));
    if kind == command_kind::SET_SPEED {
        schema = schema.with_request("json", Schema::new(req_name, "jsonschema", req_schema));
    }
    let instance = instance.to_owned();
    Service::builder(name, schema).blocking_handler_fn(move |req| -> Result<Vec<u8>, String> {
        let value = if kind == command_kind::SET_SPEED {
            let r: SpeedRequest = serde_json::from_slice(req.payload()).map_err(|e| format!("{name}: request: {e}"))?;
            r.speed_mm_s
        } else {
            0.0
        };
        let reply = wavecrab_messages::ipc::command(
            &instance,
            Command { version: VERSION, kind, value },
            Duration::from_secs(3),
        )
        .map_err(|e| e.to_string())?;
        let resp = CommandResponse { accepted: reply.accepted != 0, message: reply.reason().to_owned() };
        serde_json::to_vec(&resp).map_err(|e| e.to_string())
    })
}

/// Every `n`-th-by-time sample of a per-tick topic.
struct Decimate {
    every_ns: u64,
    last_ns: u64,
    left_out: u64,
}

impl Decimate {
    fn new() -> Self {
        Self { every_ns: (1e9 / PER_TICK_HZ) as u64, last_ns: 0, left_out: 0 }
    }

    fn take(&mut self, stamp_ns: u64) -> bool {
        if self.last_ns == 0 || stamp_ns.saturating_sub(self.last_ns) >= self.every_ns {
            self.last_ns = stamp_ns;
            true
        } else {
            self.left_out += 1;
            false
        }
    }
}

/// Counts gaps in a sender's tick numbers (what the relay lost before the service saw it).
#[derive(Default)]
struct Gaps {
    last: BTreeMap<u64, u64>,
    lost: u64,
}

impl Gaps {
    fn note(&mut self, sender: u64, n: u64) {
        if let Some(prev) = self.last.insert(sender, n) {
            if n > prev + 1 {
                self.lost += n - prev - 1;
            }
        }
    }
}

fn drain<T: wavecrab_messages::Payload>(sub: &Sub<T>, mut each: impl FnMut(T)) -> anyhow::Result<()> {
    while let Some(v) = sub.try_recv()? {
        each(v);
    }
    Ok(())
}

fn run(args: Args) -> anyhow::Result<ExitCode> {
    if let Err(code) = wavecrab_service::check_instance(&args.common.instance) {
        return Ok(code);
    }
    let addr = match listen_addr(&args.listen) {
        Ok(a) => a,
        Err(e) => return wavecrab_service::usage(e),
    };
    if args.client_queue == 0 {
        return wavecrab_service::usage("--client-queue must be at least 1");
    }
    let scenario = match wavecrab_scenario::Scenario::load(&args.scenario) {
        Ok(s) => s,
        Err(e) => return wavecrab_service::usage(e),
    };
    let geometry = Geometry::of(&scenario.params);
    let wavecrab_service::Started { stop, stack } = wavecrab_service::open(&args.common.instance, "telemetry")?;
    let setpoints = stack.observer::<Setpoints>(Topic::Setpoints)?;
    let feedback = stack.observer::<Feedback>(Topic::Feedback)?;
    let contacts = stack.observer::<ContactBatch>(Topic::Contacts)?;
    let events = stack.observer::<GaitEvent>(Topic::GaitEvents)?;
    let healths = stack.observer::<Health>(Topic::Health)?;
    let configs = stack.observer::<CoordinatorConfig>(Topic::Config)?;

    let ch_setpoints = json_channel::<Setpoints>("/setpoints")?;
    let ch_feedback = json_channel::<Feedback>("/feedback")?;
    let ch_contacts = json_channel::<ContactBatch>("/contacts")?;
    let ch_events = json_channel::<GaitEvent>("/gait_events")?;
    let ch_health = json_channel::<Health>("/health")?;
    let ch_config = json_channel::<CoordinatorConfig>("/config")?;
    let ch_scalars = json_channel::<Scalars>("/scalars")?;
    let ch_status = json_channel::<Status>("/telemetry")?;
    let ch_scene: Channel<foxglove::messages::SceneUpdate> = ChannelBuilder::new("/scene").build();
    let ch_tf: Channel<foxglove::messages::FrameTransforms> = ChannelBuilder::new("/tf").build();

    let mut server = WebSocketServer::new()
        .name(format!("wavecrab {}", args.common.instance))
        .bind(addr.ip().to_string(), addr.port())
        .message_backlog_size(args.client_queue);
    if args.allow_commands {
        let i = &args.common.instance;
        server = server.services([
            command_service(i, "stop", command_kind::STOP),
            command_service(i, "start", command_kind::START),
            command_service(i, "speed", command_kind::SET_SPEED),
        ]);
    }
    let handle = server.start_blocking().map_err(|e| anyhow::anyhow!("listening on {addr}: {e}"))?;
    tracing::info!(
        "serving instance `{}` on ws://{}:{} ({}; operator commands {})",
        args.common.instance,
        addr.ip(),
        handle.port(),
        if addr.ip().is_loopback() { "this machine only" } else { "reachable on that interface" },
        if args.allow_commands { "offered" } else { "not offered: read-only" }
    );
    let (heartbeat, supervisor) = wavecrab_service::supervise(&stop)?;

    let mut status = Status { client_queue: args.client_queue, commands: args.allow_commands, ..Status::default() };
    let (mut d_sp, mut d_fb, mut d_cb) = (Decimate::new(), Decimate::new(), Decimate::new());
    let (mut g_sp, mut g_fb, mut g_cb) = (Gaps::default(), Gaps::default(), Gaps::default());
    let mut last_fb: Option<Feedback> = None;
    let mut found = Footholds::default();
    let mut sent_sp = 0u64;
    let mut procs: BTreeMap<String, ProcessScalars> = BTreeMap::new();
    let mut last_status = Instant::now();
    while !wavecrab_rt::terminated(&stop) {
        heartbeat.beat();
        std::thread::sleep(Duration::from_millis(5));
        let sent = &mut status.sent;
        drain(&healths, |h| {
            if h.version == VERSION {
                let name = process::name(h.process).replace('-', "_");
                procs.insert(
                    name,
                    ProcessScalars {
                        lateness_p99_us: if h.process == process::COORDINATOR {
                            h.lateness_p99_ns as f64 / 1e3
                        } else {
                            0.0
                        },
                        deadline_misses: h.deadline_misses,
                        dropped: h.dropped,
                    },
                );
            }
            log_json(&ch_health, &h, sent);
        })?;
        drain(&configs, |c| log_json(&ch_config, &c, sent))?;
        drain(&events, |e| log_json(&ch_events, &e, sent))?;
        drain(&feedback, |f| {
            g_fb.note(f.source_id, f.seq);
            last_fb = Some(f);
            if d_fb.take(f.publish_mono_ns) {
                log_json(&ch_feedback, &f, sent);
            }
        })?;
        drain(&contacts, |c| {
            g_cb.note(c.source_id, c.seq);
            if d_cb.take(c.publish_mono_ns) {
                log_json(&ch_contacts, &c, sent);
            }
        })?;
        drain(&setpoints, |s| {
            g_sp.note(s.run_id, s.tick);
            found.note(&geometry, &s);
            if !d_sp.take(s.publish_mono_ns) {
                return;
            }
            log_json(&ch_setpoints, &s, sent);
            let scalars = Scalars {
                tick: s.tick,
                t_s: s.t_s,
                lsm_mm: s.lsm_mm,
                stroke_mm: s.stroke_mm,
                speed_mm_s: s.speed_mm_s,
                travel_mm: s.travel_mm,
                body_z_mm: s.body_z_mm,
                mode: channels::mode_name(s.mode).to_owned(),
                processes: procs.clone(),
            };
            log_json(&ch_scalars, &scalars, sent);
            sent_sp += 1;
            if sent_sp % SCENE_EVERY == 1 || SCENE_EVERY == 1 {
                let ns = unix_ns();
                ch_scene.log(&scene::scene(&geometry, &s, last_fb.as_ref(), &found, ns));
                ch_tf.log(&scene::transforms(&s, ns));
                *sent.entry("/scene".into()).or_default() += 1;
                *sent.entry("/tf".into()).or_default() += 1;
            }
        })?;
        if last_status.elapsed() >= Duration::from_secs(1) {
            last_status = Instant::now();
            status.clients = handle.client_count();
            for (name, d) in [("/setpoints", &d_sp), ("/feedback", &d_fb), ("/contacts", &d_cb)] {
                status.decimated.insert(name.into(), d.left_out);
            }
            for (name, g) in [("/setpoints", &g_sp), ("/feedback", &g_fb), ("/contacts", &g_cb)] {
                status.lost_before.insert(name.into(), g.lost);
            }
            let s = status.clone();
            log_json(&ch_status, &s, &mut status.sent);
        }
    }
    let _ = handle.stop();
    let _ = supervisor.join();
    tracing::info!("stopped; {} messages served", status.sent.values().sum::<u64>());
    Ok(ExitCode::SUCCESS)
}
