//! `wavecrab log info` and `wavecrab log export`: what a recording holds, and its messages
//! of one topic as CSV or JSON lines.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use anyhow::Context;
use serde::Serialize;
use wavecrab_recording::{read, Recording};

/// Topics whose MCAP sequence is the coordinator tick.
const PER_TICK: [&str; 3] = ["setpoints", "feedback", "contacts"];

/// Per-topic figures of `log info`.
#[derive(Debug, Serialize)]
pub struct TopicInfo {
    /// Messages.
    pub messages: u64,
    /// Messages per second of log time.
    pub rate_hz: f64,
    /// First and last sequence number (tick for per-tick topics).
    pub first_sequence: u32,
    /// Last sequence number.
    pub last_sequence: u32,
    /// Sequence numbers missing between first and last (ticks or events never recorded).
    pub missing: u64,
    /// Longest time between two consecutive messages, s.
    pub longest_gap_s: f64,
}

/// What `log info` reports.
#[derive(Debug, Serialize)]
pub struct Info {
    /// The file.
    pub file: String,
    /// Its size.
    pub bytes: u64,
    /// Whether the file ended cleanly.
    pub complete: bool,
    /// How a truncated file ended.
    pub truncation: Option<String>,
    /// Scenario name from the header.
    pub scenario: Option<String>,
    /// Instance from the header.
    pub instance: Option<String>,
    /// Software version from the header.
    pub software_version: Option<String>,
    /// Messages in all.
    pub messages: u64,
    /// From the first to the last message, s.
    pub duration_s: f64,
    /// Per topic.
    pub topics: BTreeMap<String, TopicInfo>,
    /// Samples the logger counted as lost, per topic (its last report).
    pub logger_drops: BTreeMap<String, u64>,
}

/// Summarises a recording.
pub fn info(rec: &Recording) -> Info {
    let bytes = std::fs::metadata(&rec.path).map(|m| m.len()).unwrap_or(0);
    let mut topics: BTreeMap<String, TopicInfo> = BTreeMap::new();
    let mut last_log: BTreeMap<&str, (u64, u32)> = BTreeMap::new();
    for m in &rec.messages {
        let t = topics.entry(m.topic.clone()).or_insert(TopicInfo {
            messages: 0,
            rate_hz: 0.0,
            first_sequence: m.sequence,
            last_sequence: m.sequence,
            missing: 0,
            longest_gap_s: 0.0,
        });
        t.messages += 1;
        if let Some((prev_ns, prev_seq)) = last_log.get(m.topic.as_str()) {
            t.longest_gap_s = t.longest_gap_s.max(m.log_ns.saturating_sub(*prev_ns) as f64 * 1e-9);
            if m.sequence > prev_seq.wrapping_add(1)
                && (PER_TICK.contains(&m.topic.as_str()) || m.topic == "gait_events")
            {
                t.missing += (m.sequence - prev_seq - 1) as u64;
            }
        }
        t.last_sequence = m.sequence;
        last_log.insert(m.topic.as_str(), (m.log_ns, m.sequence));
    }
    let first = rec.messages.iter().map(|m| m.log_ns).min().unwrap_or(0);
    let last = rec.messages.iter().map(|m| m.log_ns).max().unwrap_or(0);
    let duration_s = last.saturating_sub(first) as f64 * 1e-9;
    for t in topics.values_mut() {
        t.rate_hz = if duration_s > 0.0 { t.messages as f64 / duration_s } else { 0.0 };
    }
    Info {
        file: rec.path.display().to_string(),
        bytes,
        complete: rec.truncated.is_none(),
        truncation: rec.truncated.as_ref().map(|t| t.reason.clone()),
        scenario: rec.header.as_ref().map(|h| h.scenario_name.clone()),
        instance: rec.header.as_ref().map(|h| h.instance.clone()),
        software_version: rec.header.as_ref().map(|h| h.software_version.clone()),
        messages: rec.messages.len() as u64,
        duration_s,
        topics,
        logger_drops: rec.drops().map(|d| d.per_topic).unwrap_or_default(),
    }
}

/// `wavecrab log info FILE [--json]`.
pub fn info_command(file: &Path, json: Option<&str>) -> anyhow::Result<()> {
    let rec = read(file)?;
    let i = info(&rec);
    if let Some(dest) = json {
        crate::write_json(dest, &i)?;
        if dest != "-" {
            eprintln!("json: {dest}");
        }
        return Ok(());
    }
    let mut s = String::new();
    use std::fmt::Write as _;
    let _ = writeln!(s, "recording {} ({} bytes)", i.file, i.bytes);
    match &rec.truncated {
        None => {
            let _ = writeln!(s, "  complete: the file ends with its summary");
        }
        Some(t) => {
            let _ = writeln!(
                s,
                "  TRUNCATED: the file was cut short ({}); recovered {} messages covering {:.3} s, every chunk written before the cut",
                t.reason, i.messages, i.duration_s
            );
        }
    }
    if let Some(h) = &rec.header {
        let _ = writeln!(
            s,
            "  scenario {}, instance {}, wavecrab {}, protocol {}, recorded on {} ({} cores, kernel {}, {})",
            h.scenario_name,
            h.instance,
            h.software_version,
            h.protocol_version,
            h.fingerprint.cpu_model.as_deref().unwrap_or("unknown CPU"),
            h.fingerprint.cores,
            h.fingerprint.kernel.as_deref().unwrap_or("?"),
            h.fingerprint.preemption
        );
    } else {
        let _ = writeln!(s, "  no header: not a wavecrab recording, or its start is damaged");
    }
    let _ = writeln!(s, "  {} messages over {:.3} s", i.messages, i.duration_s);
    let _ = writeln!(
        s,
        "  {:<14} {:>9} {:>9} {:>21} {:>9} {:>12}",
        "topic", "messages", "rate/s", "sequence", "missing", "longest gap"
    );
    for (name, t) in &i.topics {
        let _ = writeln!(
            s,
            "  {:<14} {:>9} {:>9.1} {:>10}..{:<10} {:>9} {:>10.3} s",
            name, t.messages, t.rate_hz, t.first_sequence, t.last_sequence, t.missing, t.longest_gap_s
        );
    }
    let lost: u64 = i.logger_drops.values().sum();
    if lost == 0 {
        let _ = writeln!(s, "  logger drops: none");
    } else {
        let parts: Vec<String> = i.logger_drops.iter().map(|(k, v)| format!("{k} {v}")).collect();
        let _ = writeln!(s, "  logger drops: {} ({})", lost, parts.join(", "));
    }
    print!("{s}");
    Ok(())
}

/// Export formats.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum Format {
    /// One row per message; nested fields as dotted columns (`foot_mm.0.x`).
    Csv,
    /// One JSON object per line: `log_ns`, `publish_ns`, `sequence`, `message`.
    Jsonl,
}

fn flatten(prefix: &str, v: &serde_json::Value, out: &mut Vec<(String, String)>) {
    let key = |k: &str| {
        if prefix.is_empty() {
            k.to_owned()
        } else {
            format!("{prefix}.{k}")
        }
    };
    match v {
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                flatten(&key(k), x, out);
            }
        }
        serde_json::Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                flatten(&key(&i.to_string()), x, out);
            }
        }
        serde_json::Value::Null => out.push((prefix.to_owned(), String::new())),
        serde_json::Value::String(s) => out.push((prefix.to_owned(), s.clone())),
        other => out.push((prefix.to_owned(), other.to_string())),
    }
}

/// Codes on the wire, named as the simulator's JSON names them.
fn event_name(code: u64) -> Option<&'static str> {
    Some(match code {
        1 => "lift_off",
        2 => "touch_down",
        3 => "no_contact",
        4 => "contact",
        5 => "extra_transfer_end",
        6 => "hollow_step",
        7 => "hollow_control",
        8 => "protrusion_control",
        9 => "velocity_control",
        10 => "stop",
        11 => "resume",
        _ => return None,
    })
}

fn contact_name(code: u64) -> Option<&'static str> {
    Some(match code as u8 {
        wavecrab_messages::contact_kind::TOUCH_DOWN => "touch_down",
        wavecrab_messages::contact_kind::EARLY_CONTACT => "early_contact",
        wavecrab_messages::contact_kind::NO_CONTACT => "no_contact",
        _ => return None,
    })
}

fn leg_state_name(code: u64) -> Option<&'static str> {
    Some(match code {
        0 => "support",
        1 => "transfer",
        2 => "extra_transfer",
        _ => return None,
    })
}

fn mode_name(code: u64) -> Option<&'static str> {
    Some(match code {
        0 => "walking",
        1 => "hollow_control",
        2 => "stopped",
        3 => "halted",
        4 => "repositioning",
        _ => return None,
    })
}

/// Replaces a numeric code at `v` by its name (an unknown code stays a number).
fn rename(v: &mut serde_json::Value, name: fn(u64) -> Option<&'static str>) {
    if let Some(n) = v.as_u64().and_then(name) {
        *v = serde_json::Value::String(n.to_owned());
    }
}

/// The kinds and states of a message by name, as in the simulator's JSON (the recording
/// keeps the codes).
fn name_kinds(topic: &str, v: &mut serde_json::Value) {
    match topic {
        "gait_events" => rename(&mut v["kind"], event_name),
        "contacts" => {
            if let Some(events) = v["events"].as_array_mut() {
                for e in events {
                    rename(&mut e["kind"], contact_name);
                }
            }
        }
        "setpoints" => {
            rename(&mut v["mode"], mode_name);
            if let Some(states) = v["leg_state"].as_array_mut() {
                for s in states {
                    rename(s, leg_state_name);
                }
            }
        }
        "health" => {
            let process = v["process"].as_u64();
            if let Some(p) = process {
                v["process"] = serde_json::Value::String(wavecrab_messages::process::name(p as u8).to_owned());
            }
            if let Some(r) = v["reason"].as_u64() {
                v["reason"] = serde_json::Value::String(wavecrab_messages::reason::name(r as u8).to_owned());
            }
        }
        _ => {}
    }
}

/// `wavecrab log export FILE --topic T --format F [--out PATH]`; exit 2 for an unknown topic.
pub fn export_command(file: &Path, topic: &str, format: Format, out: Option<&Path>) -> anyhow::Result<bool> {
    let rec = read(file)?;
    if !rec.channels.contains_key(topic) {
        let names: Vec<&str> = rec.channels.keys().map(|s| s.as_str()).collect();
        eprintln!("{}: no topic `{topic}`; it has: {}", file.display(), names.join(", "));
        return Ok(false);
    }
    let sink: Box<dyn Write> = match out {
        Some(p) => Box::new(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("{}: cannot create", p.display()))?,
        )),
        None => Box::new(std::io::BufWriter::new(std::io::stdout().lock())),
    };
    match format {
        Format::Jsonl => {
            let mut w = sink;
            for m in rec.of(topic) {
                let mut v: serde_json::Value = serde_json::from_slice(&m.data)
                    .with_context(|| format!("{}: {topic} message {} is not JSON", file.display(), m.sequence))?;
                name_kinds(topic, &mut v);
                let line = serde_json::json!({
                    "log_ns": m.log_ns,
                    "publish_ns": m.publish_ns,
                    "sequence": m.sequence,
                    "message": v,
                });
                writeln!(w, "{line}")?;
            }
            w.flush()?;
        }
        Format::Csv => {
            let mut w = csv::Writer::from_writer(sink);
            let mut columns: Option<Vec<String>> = None;
            for m in rec.of(topic) {
                let mut v: serde_json::Value = serde_json::from_slice(&m.data)
                    .with_context(|| format!("{}: {topic} message {} is not JSON", file.display(), m.sequence))?;
                name_kinds(topic, &mut v);
                let mut fields = Vec::new();
                flatten("", &v, &mut fields);
                if columns.is_none() {
                    let mut head = vec!["log_ns".to_owned(), "publish_ns".to_owned(), "sequence".to_owned()];
                    head.extend(fields.iter().map(|(k, _)| k.clone()));
                    w.write_record(&head)?;
                    columns = Some(fields.iter().map(|(k, _)| k.clone()).collect());
                }
                let cols = columns.as_ref().expect("set above");
                let by_key: BTreeMap<&str, &str> = fields.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
                let mut row = vec![m.log_ns.to_string(), m.publish_ns.to_string(), m.sequence.to_string()];
                row.extend(cols.iter().map(|c| by_key.get(c.as_str()).copied().unwrap_or("").to_owned()));
                w.write_record(&row)?;
            }
            w.flush()?;
        }
    }
    if let Some(t) = &rec.truncated {
        eprintln!("{}: the file is truncated ({}): exported what it holds", file.display(), t.reason);
    }
    Ok(true)
}

/// `wavecrab log export FILE --foxglove --out OUT`: the recording for Foxglove, with the same
/// scene and transforms the telemetry service serves (built from the recorded setpoints and
/// feedback, one scene per 40 ms of gait time). Never overwrites `out`.
pub fn export_foxglove(file: &Path, out: &Path) -> anyhow::Result<bool> {
    use foxglove::messages::{FrameTransforms, SceneUpdate};
    use foxglove::{ChannelBuilder, Context, McapWriter, PartialMetadata, Schema};
    use wavecrab_telemetry::scene::{self, Footholds, Geometry};

    let rec = read(file)?;
    if out.exists() {
        anyhow::bail!("--out {}: the file exists; an export never overwrites one", out.display());
    }
    let header =
        rec.header.as_ref().with_context(|| format!("{}: no header (not a wavecrab recording?)", file.display()))?;
    let scenario = wavecrab_sim::Scenario::from_toml_str(&header.scenario_toml, &header.scenario_file)
        .map_err(|e| anyhow::anyhow!("{}: the recorded scenario: {e}", file.display()))?;
    let geometry = Geometry::of(&scenario.params);
    let ctx = Context::new();
    let writer = McapWriter::new()
        .context(&ctx)
        .create_new_buffered_file(out)
        .map_err(|e| anyhow::anyhow!("{}: {e}", out.display()))?;
    let mut channels = BTreeMap::new();
    for (topic, ch) in &rec.channels {
        let c = ChannelBuilder::new(topic.as_str())
            .context(&ctx)
            .message_encoding(ch.encoding.as_str())
            .schema(Schema::new(ch.schema_name.as_str(), ch.schema_encoding.as_str(), ch.schema.clone().into_bytes()))
            .build_raw()
            .map_err(|e| anyhow::anyhow!("channel {topic}: {e}"))?;
        channels.insert(topic.as_str(), c);
    }
    let scene_ch = ChannelBuilder::new("/scene").context(&ctx).build::<SceneUpdate>();
    let tf_ch = ChannelBuilder::new("/tf").context(&ctx).build::<FrameTransforms>();
    let mut found = Footholds::default();
    let mut last_fb: Option<wavecrab_messages::Feedback> = None;
    let mut last_scene_t_s = f64::NEG_INFINITY;
    let mut scenes = 0u64;
    for m in &rec.messages {
        let meta = PartialMetadata { log_time: Some(m.log_ns) };
        if let Some(c) = channels.get(m.topic.as_str()) {
            c.log_with_meta(&m.data, meta);
        }
        match m.topic.as_str() {
            "feedback" => last_fb = m.decode().ok(),
            "setpoints" => {
                let Ok(sp) = m.decode::<wavecrab_messages::Setpoints>() else { continue };
                found.note(&geometry, &sp);
                if sp.t_s - last_scene_t_s >= 0.04 - 1e-9 {
                    last_scene_t_s = sp.t_s;
                    scene_ch.log_with_meta(&scene::scene(&geometry, &sp, last_fb.as_ref(), &found, m.log_ns), meta);
                    tf_ch.log_with_meta(&scene::transforms(&sp, m.log_ns), meta);
                    scenes += 1;
                }
            }
            _ => {}
        }
    }
    writer.close().map_err(|e| anyhow::anyhow!("{}: {e}", out.display()))?;
    println!("{}: {} messages and {scenes} scenes", out.display(), rec.messages.len());
    Ok(true)
}
