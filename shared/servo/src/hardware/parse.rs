//! Reading a hardware description: the file's tables as written (`Raw*`), and one validator
//! per table. Every error names the file, line and key; all of them are reported at once.

use std::path::Path;

use serde::Deserialize;
use toml::Spanned;
use wavecrab_diag::{ConfigError, ConfigErrors};
use wavecrab_gait::sensor::RawSensor;
use wavecrab_gait::{SensorModel, Vec3};

use super::{Bus, CanLink, Hardware, LegHw, Link, SafeState, MAX_LEGS};
use crate::fault::{Fault, FaultKind};
use crate::kinematics::{Knee, Leg, Limits, Linear, Pantograph, Revolute, AXES};
use crate::mit::Ranges;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct RawHardware {
    name: Option<String>,
    description: Option<String>,
    loop_hz: Spanned<f64>,
    max_bus_load: Option<Spanned<f64>>,
    #[serde(default)]
    bus: Vec<Spanned<RawBus>>,
    #[serde(default)]
    leg: Vec<Spanned<RawLeg>>,
    #[serde(default)]
    motor_model: Vec<Spanned<RawModel>>,
    #[serde(default)]
    emulator: RawEmulator,
    #[serde(default)]
    sensor: RawSensor,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct RawBus {
    name: Spanned<String>,
    protocol: Spanned<String>,
    #[serde(default)]
    emulate: bool,
    // Serial.
    port: Option<Spanned<String>>,
    baud: Option<Spanned<i64>>,
    stop_bits: Option<Spanned<i64>>,
    #[serde(default)]
    parity: bool,
    return_delay_us: Option<Spanned<i64>>,
    // CAN.
    interface: Option<Spanned<String>>,
    bitrate: Option<Spanned<i64>>,
    log: Option<Spanned<String>>,
    replay: Option<Spanned<String>>,
    slcan: Option<Spanned<String>>,
    heartbeat_ms: Option<Spanned<i64>>,
    heartbeat_timeout_ms: Option<Spanned<i64>>,
    master_id: Option<Spanned<i64>>,
    model: Option<Spanned<String>>,
    kp: Option<Spanned<f64>>,
    kd: Option<Spanned<f64>>,
    // Both.
    timeout_us: Option<Spanned<i64>>,
    max_failures: Option<Spanned<i64>>,
    watchdog_ms: Option<Spanned<i64>>,
    safe_state: Option<Spanned<String>>,
    master_node: Option<Spanned<i64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct RawLeg {
    bus: Spanned<String>,
    ids: Spanned<[i64; 3]>,
    kinematics: Spanned<String>,
    direction: Option<Spanned<[f64; 3]>>,
    // Pantograph.
    ratio: Option<Spanned<[f64; 3]>>,
    counts_per_mm: Option<Spanned<[f64; 3]>>,
    offset_counts: Option<Spanned<[f64; 3]>>,
    min_mm: Option<Spanned<[f64; 3]>>,
    max_mm: Option<Spanned<[f64; 3]>>,
    // Revolute.
    hip_mm: Option<Spanned<[f64; 3]>>,
    abduction_offset_mm: Option<Spanned<f64>>,
    thigh_mm: Option<Spanned<f64>>,
    shank_mm: Option<Spanned<f64>>,
    knee: Option<Spanned<String>>,
    units_per_rad: Option<Spanned<[f64; 3]>>,
    offset_units: Option<Spanned<[f64; 3]>>,
    min_rad: Option<Spanned<[f64; 3]>>,
    max_rad: Option<Spanned<[f64; 3]>>,
    // Contact force from an actuator's load reading.
    load_axis: Option<Spanned<i64>>,
    newtons_per_unit: Option<Spanned<f64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct RawModel {
    name: Spanned<String>,
    p_max_rad: Spanned<f64>,
    v_max_rad_s: Spanned<f64>,
    kp_max: Spanned<f64>,
    kd_max: Spanned<f64>,
    t_max: Spanned<f64>,
    can_timeout_ms: Option<Spanned<i64>>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct RawEmulator {
    #[serde(default)]
    fault: Vec<Spanned<RawFault>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct RawFault {
    bus: Spanned<String>,
    device: Spanned<i64>,
    kind: Spanned<String>,
    #[serde(default)]
    after: u64,
    #[serde(default)]
    count: u64,
    delay_us: Option<Spanned<i64>>,
    emcy_code: Option<Spanned<i64>>,
}

impl Hardware {
    /// Parses and checks a description; relative paths (logs) are taken from `base`.
    pub fn from_toml_str(src: &str, file: &str, base: &Path) -> Result<Self, ConfigErrors> {
        // Every misspelt key at once, each with its table (serde would stop at the first).
        use wavecrab_diag::keys::{check_keys, fields_of};
        check_keys(
            src,
            file,
            &[
                ("", fields_of::<RawHardware>()),
                ("bus", fields_of::<RawBus>()),
                ("leg", fields_of::<RawLeg>()),
                ("motor-model", fields_of::<RawModel>()),
                ("emulator", fields_of::<RawEmulator>()),
                ("emulator.fault", fields_of::<RawFault>()),
                ("sensor", fields_of::<RawSensor>()),
            ],
        )?;
        let raw: RawHardware = toml::from_str(src).map_err(|e| ConfigErrors::from_toml(&e, src, file))?;
        let mut v = V { src, file, errors: Vec::new() };
        let loop_hz = *raw.loop_hz.get_ref();
        if !(loop_hz.is_finite() && (10.0..=20_000.0).contains(&loop_hz)) {
            v.err(raw.loop_hz.span(), "loop-hz", format!("must be from 10 to 20000 Hz, got {loop_hz}"));
        }
        let max_bus_load = match &raw.max_bus_load {
            Some(m) if !(m.get_ref().is_finite() && *m.get_ref() > 0.0 && *m.get_ref() <= 1.0) => {
                v.err(m.span(), "max-bus-load", format!("must be above 0 and at most 1, got {}", m.get_ref()));
                0.8
            }
            Some(m) => *m.get_ref(),
            None => 0.8,
        };
        let models = validate_models(&raw.motor_model, &mut v);
        let mut buses = Vec::new();
        for (k, b) in raw.bus.iter().enumerate() {
            if let Some(bus) = validate_bus(k, b, &buses, &models, base, &mut v) {
                buses.push(bus);
            }
        }
        if raw.leg.is_empty() || raw.leg.len() > MAX_LEGS {
            v.err(None, "leg", format!("needs 1 to {MAX_LEGS} [[leg]] tables, got {}", raw.leg.len()));
        }
        let mut legs = Vec::new();
        for (k, l) in raw.leg.iter().enumerate() {
            if let Some(leg) = validate_leg(k, l, &buses, &legs, &mut v) {
                legs.push(leg);
            }
        }
        for (k, f) in raw.emulator.fault.iter().enumerate() {
            if let Some((b, fault)) = validate_fault(k, f, &buses, &legs, &mut v) {
                buses[b].faults.push(fault);
            }
        }
        let sensor = validate_sensor(&raw.sensor, src, file, &mut v);
        let mut hw = Hardware {
            sensor,
            name: raw.name.unwrap_or_else(|| {
                Path::new(file).file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()
            }),
            file: file.to_owned(),
            loop_hz,
            max_bus_load,
            buses,
            legs,
        };
        let _ = raw.description;
        if v.errors.is_empty() {
            // No timeout-us: the longest that fits (a cycle with one failing device still in
            // budget), 2 ms at most.
            for (k, b) in raw.bus.iter().enumerate() {
                if b.get_ref().timeout_us.is_none() {
                    let (lo, hi) = hw.timeout_range_s(k);
                    if hi >= lo {
                        hw.buses[k].timeout_s = hi.min(2e-3);
                    }
                }
            }
        }
        if v.errors.is_empty() {
            for (k, b) in raw.bus.iter().enumerate() {
                if let Some(e) = hw.over_budget(k) {
                    v.err(b.span(), &format!("bus[{}]", k + 1), e);
                }
            }
        }
        if v.errors.is_empty() {
            Ok(hw)
        } else {
            Err(ConfigErrors(v.errors))
        }
    }
}

/// The `[[motor-model]]` tables (MIT motors): name and ranges.
fn validate_models(raw: &[Spanned<RawModel>], v: &mut V) -> Vec<(String, Ranges, u32)> {
    let mut models: Vec<(String, Ranges, u32)> = Vec::new();
    for (k, m) in raw.iter().enumerate() {
        let m = m.get_ref();
        let key = |f: &str| format!("motor-model[{}].{f}", k + 1);
        let pos = |x: &Spanned<f64>, f: &str, v: &mut V| -> f64 {
            if !(x.get_ref().is_finite() && *x.get_ref() > 0.0) {
                v.err(x.span(), &key(f), format!("must be positive, got {}", x.get_ref()));
            }
            *x.get_ref()
        };
        let r = Ranges {
            p_max_rad: pos(&m.p_max_rad, "p-max-rad", v),
            v_max_rad_s: pos(&m.v_max_rad_s, "v-max-rad-s", v),
            kp_max: pos(&m.kp_max, "kp-max", v),
            kd_max: pos(&m.kd_max, "kd-max", v),
            t_max: pos(&m.t_max, "t-max", v),
        };
        // The firmware's CAN timeout (set in its own setup menu, not over CAN): 0 is none.
        // The bridge commands a holding motor every 20 ms, so a shorter one would let a
        // holding motor go limp.
        let can_timeout_ms = match &m.can_timeout_ms {
            Some(t) if *t.get_ref() == 0 => 0,
            _ => v.int(&m.can_timeout_ms, &key("can-timeout-ms"), 40, 60_000).unwrap_or(0) as u32,
        };
        models.push((m.name.get_ref().clone(), r, can_timeout_ms));
    }
    models
}

/// One `[[bus]]` table; `None` when it cannot be used at all (its errors are in `v`).
fn validate_bus(
    k: usize,
    b: &Spanned<RawBus>,
    buses: &[Bus],
    models: &[(String, Ranges, u32)],
    base: &Path,
    v: &mut V,
) -> Option<Bus> {
    let span = b.span();
    let b = b.get_ref();
    let key = |f: &str| format!("bus[{}].{f}", k + 1);
    if buses.iter().any(|x: &Bus| &x.name == b.name.get_ref()) {
        v.err(b.name.span(), &key("name"), format!("`{}` names two buses", b.name.get_ref()));
    }
    // Without it, the longest that fits the bus budget, once the whole description is read.
    let timeout_us = v.int(&b.timeout_us, &key("timeout-us"), 10, 1_000_000).unwrap_or(2000);
    let max_failures = v.int(&b.max_failures, &key("max-failures"), 1, 1000).unwrap_or(5) as u32;
    let can = |v: &mut V| -> CanLink {
        let interface = match &b.interface {
            Some(i) if i.get_ref().is_empty() || i.get_ref().len() > 15 => {
                v.err(i.span(), &key("interface"), "must be an interface name of 1 to 15 characters".into());
                String::new()
            }
            Some(i) => i.get_ref().clone(),
            None => {
                if !b.emulate && b.replay.is_none() && b.slcan.is_none() {
                    v.err(
                        Some(span.clone()),
                        &key("interface"),
                        "a CAN bus needs its interface (e.g. \"can0\")".into(),
                    );
                }
                b.name.get_ref().clone()
            }
        };
        let bitrate = v.int(&b.bitrate, &key("bitrate"), 10_000, 1_000_000).unwrap_or(1_000_000) as u32;
        let slcan = match &b.slcan {
            Some(d) if d.get_ref().is_empty() => {
                v.err(d.span(), &key("slcan"), "must be the adapter's tty (e.g. \"/dev/ttyACM0\")".into());
                None
            }
            Some(d) if b.replay.is_some() => {
                v.err(
                    d.span(),
                    &key("slcan"),
                    "a replayed bus reads its log, not an adapter: set one of the two".into(),
                );
                None
            }
            Some(d) => {
                if crate::slcan::bitrate_code(bitrate).is_none() {
                    v.err(
                        b.bitrate.as_ref().map(|x| x.span()).unwrap_or(d.span()),
                        &key("bitrate"),
                        format!(
                            "a serial-line adapter runs at a standard bit rate ({}), got {bitrate}",
                            crate::slcan::BITRATES.map(|r| r.to_string()).join(", ")
                        ),
                    );
                }
                Some(d.get_ref().clone())
            }
            None => None,
        };
        CanLink {
            interface,
            bitrate,
            log: b.log.as_ref().map(|p| base.join(p.get_ref())),
            replay: b.replay.as_ref().map(|p| base.join(p.get_ref())),
            slcan,
        }
    };
    let link = match b.protocol.get_ref().as_str() {
        "dynamixel" => {
            let port = match &b.port {
                Some(p) => p.get_ref().clone(),
                None if b.emulate => String::new(),
                None => {
                    v.err(
                        Some(span.clone()),
                        &key("port"),
                        "a Dynamixel bus needs its serial port (e.g. \"/dev/ttyUSB0\")".into(),
                    );
                    String::new()
                }
            };
            let baud = v.int(&b.baud, &key("baud"), 9600, 10_500_000).unwrap_or(1_000_000) as u32;
            let stop_bits = v.int(&b.stop_bits, &key("stop-bits"), 1, 2).unwrap_or(1) as u32;
            let return_delay_us = v.int(&b.return_delay_us, &key("return-delay-us"), 0, 508).unwrap_or(0) as u32;
            // The Bus Watchdog counts in 20 ms from 1 to 127.
            let watchdog_ms = match &b.watchdog_ms {
                Some(w) if *w.get_ref() % 20 != 0 => {
                    v.err(
                        w.span(),
                        &key("watchdog-ms"),
                        format!("must be a multiple of 20 ms (the Bus Watchdog's unit), got {}", w.get_ref()),
                    );
                    100
                }
                _ => v.int(&b.watchdog_ms, &key("watchdog-ms"), 20, 2540).unwrap_or(100) as u32,
            };
            Link::Dynamixel { port, baud, parity: b.parity, stop_bits, return_delay_us, watchdog_ms }
        }
        "canopen" => {
            let can = can(v);
            let heartbeat_ms = v.int(&b.heartbeat_ms, &key("heartbeat-ms"), 1, 10_000).unwrap_or(100) as u16;
            let heartbeat_timeout_ms = v
                .int(&b.heartbeat_timeout_ms, &key("heartbeat-timeout-ms"), heartbeat_ms as i64 + 1, 60_000)
                .unwrap_or(3 * heartbeat_ms as i64) as u32;
            let master_node = v.int(&b.master_node, &key("master-node"), 1, 127).unwrap_or(127) as u8;
            Link::Canopen { can, heartbeat_ms, heartbeat_timeout_ms, master_node }
        }
        "mit" => {
            let can = can(v);
            let master_id = v.int(&b.master_id, &key("master-id"), 0, 0x7FF).unwrap_or(0) as u16;
            let (ranges, can_timeout_ms) = match &b.model {
                Some(m) => match models.iter().find(|x| &x.0 == m.get_ref()) {
                    Some(x) => (x.1, x.2),
                    None => {
                        v.err(m.span(), &key("model"), format!("no [[motor-model]] is named `{}`", m.get_ref()));
                        (AK80_6, 0)
                    }
                },
                None => {
                    v.err(Some(span.clone()), &key("model"), "an MIT bus needs its motor model".into());
                    (AK80_6, 0)
                }
            };
            let gain = |x: &Option<Spanned<f64>>, f: &str, max: f64, v: &mut V| -> f64 {
                match x {
                    Some(g) if !(g.get_ref().is_finite() && *g.get_ref() >= 0.0 && *g.get_ref() <= max) => {
                        v.err(
                            g.span(),
                            &key(f),
                            format!("must be from 0 to {max} (the model's range), got {}", g.get_ref()),
                        );
                        0.0
                    }
                    Some(g) => *g.get_ref(),
                    None => {
                        v.err(Some(span.clone()), &key(f), "an MIT bus needs its gains kp and kd".into());
                        0.0
                    }
                }
            };
            let kp = gain(&b.kp, "kp", ranges.kp_max, v);
            let kd = gain(&b.kd, "kd", ranges.kd_max, v);
            Link::Mit { can, master_id, ranges, kp, kd, can_timeout_ms }
        }
        other => {
            v.err(
                b.protocol.span(),
                &key("protocol"),
                format!("`{other}` is not a protocol: dynamixel, canopen or mit"),
            );
            return None;
        }
    };
    let safe_state = match b.safe_state.as_ref().map(|s| (s.span(), s.get_ref().as_str())) {
        None | Some((_, "hold")) => SafeState::Hold,
        Some((_, "torque-off")) => SafeState::TorqueOff,
        Some((_, "quick-stop")) if matches!(link, Link::Canopen { .. }) => SafeState::QuickStop,
        Some((at, "quick-stop")) => {
            v.err(Some(at), &key("safe-state"), "quick-stop is a CiA 402 state: only a canopen bus has it".into());
            SafeState::Hold
        }
        Some((at, other)) => {
            v.err(
                Some(at),
                &key("safe-state"),
                format!("`{other}` is not a safe state: hold, torque-off or quick-stop"),
            );
            SafeState::Hold
        }
    };
    Some(Bus {
        name: b.name.get_ref().clone(),
        emulate: b.emulate,
        link,
        max_failures,
        timeout_s: timeout_us as f64 * 1e-6,
        faults: Vec::new(),
        safe_state,
    })
}

/// One `[[leg]]` table: its bus, actuator IDs, kinematics and load reading.
fn validate_leg(k: usize, l: &Spanned<RawLeg>, buses: &[Bus], legs: &[LegHw], v: &mut V) -> Option<LegHw> {
    let span = l.span();
    let l = l.get_ref();
    let key = |f: &str| format!("leg[{}].{f}", k + 1);
    let Some(bus) = buses.iter().position(|b| &b.name == l.bus.get_ref()) else {
        v.err(l.bus.span(), &key("bus"), format!("no [[bus]] is named `{}`", l.bus.get_ref()));
        return None;
    };
    let (lo, hi) = match buses[bus].link {
        Link::Dynamixel { .. } => (0, 252),
        Link::Canopen { .. } => (1, 127),
        Link::Mit { .. } => (1, 127),
    };
    let mut ids = [0u8; AXES];
    for (a, &id) in l.ids.get_ref().iter().enumerate() {
        if !(lo..=hi).contains(&id) {
            v.err(l.ids.span(), &key("ids"), format!("ID {id} is outside {lo} to {hi} for this protocol"));
        }
        if let Link::Mit { master_id, .. } = buses[bus].link {
            if id == master_id as i64 {
                v.err(l.ids.span(), &key("ids"), format!("ID {id} is the bus's master-id"));
            }
        }
        if let Link::Canopen { master_node, .. } = buses[bus].link {
            if id == master_node as i64 {
                v.err(l.ids.span(), &key("ids"), format!("node {id} is the bus's master-node"));
            }
        }
        ids[a] = id.clamp(0, 255) as u8;
        let clash = legs.iter().any(|o: &LegHw| o.bus == bus && o.ids.contains(&ids[a])) || ids[..a].contains(&ids[a]);
        if clash {
            v.err(l.ids.span(), &key("ids"), format!("ID {id} is used twice on bus `{}`", buses[bus].name));
        }
    }
    let arr = |x: &Option<Spanned<[f64; 3]>>, f: &str, v: &mut V| -> [f64; 3] {
        match x {
            Some(a) if a.get_ref().iter().all(|c| c.is_finite()) => *a.get_ref(),
            Some(a) => {
                v.err(a.span(), &key(f), "must be finite numbers".into());
                [1.0; 3]
            }
            None => {
                v.err(Some(span.clone()), &key(f), format!("a {} leg needs `{f}`", l.kinematics.get_ref()));
                [1.0; 3]
            }
        }
    };
    let direction = match &l.direction {
        Some(d) if d.get_ref().iter().all(|x| *x == 1.0 || *x == -1.0) => *d.get_ref(),
        Some(d) => {
            v.err(d.span(), &key("direction"), "each must be 1 or -1".into());
            [1.0; 3]
        }
        None => [1.0; 3],
    };
    let limits = |lo: [f64; 3], hi: [f64; 3], f: &str, v: &mut V| -> [Limits; 3] {
        let mut out = [Limits { min: 0.0, max: 0.0 }; 3];
        for a in 0..3 {
            if lo[a] >= hi[a] {
                v.err(Some(span.clone()), &key(f), format!("axis {}: min {} is not below max {}", a + 1, lo[a], hi[a]));
            }
            out[a] = Limits { min: lo[a], max: hi[a] };
        }
        out
    };
    let kinematics = match l.kinematics.get_ref().as_str() {
        "pantograph" => {
            let ratio = arr(&l.ratio, "ratio", v);
            let cpm = arr(&l.counts_per_mm, "counts-per-mm", v);
            let off = arr(&l.offset_counts, "offset-counts", v);
            if ratio.iter().chain(&cpm).any(|x| *x <= 0.0) {
                v.err(Some(span.clone()), &key("ratio"), "ratio and counts-per-mm must be positive".into());
            }
            let lim = limits(arr(&l.min_mm, "min-mm", v), arr(&l.max_mm, "max-mm", v), "min-mm", v);
            let map = std::array::from_fn(|a| Pantograph::axis(ratio[a], cpm[a], direction[a], off[a]));
            Leg::Pantograph(Pantograph { map, limits: lim })
        }
        "revolute" => {
            let hip = arr(&l.hip_mm, "hip-mm", v);
            let upr = arr(&l.units_per_rad, "units-per-rad", v);
            let off = arr(&l.offset_units, "offset-units", v);
            if upr.iter().any(|x| *x <= 0.0) {
                v.err(Some(span.clone()), &key("units-per-rad"), "must be positive".into());
            }
            let len = |x: &Option<Spanned<f64>>, f: &str, min: f64, v: &mut V| -> f64 {
                match x {
                    Some(a) if a.get_ref().is_finite() && *a.get_ref() >= min => *a.get_ref(),
                    Some(a) => {
                        v.err(a.span(), &key(f), format!("must be at least {min} mm, got {}", a.get_ref()));
                        100.0
                    }
                    None => {
                        v.err(Some(span.clone()), &key(f), format!("a revolute leg needs `{f}`"));
                        100.0
                    }
                }
            };
            let abd = match &l.abduction_offset_mm {
                Some(a) if a.get_ref().is_finite() => *a.get_ref(),
                Some(a) => {
                    v.err(a.span(), &key("abduction-offset-mm"), "must be finite".into());
                    0.0
                }
                None => 0.0,
            };
            let knee = match l.knee.as_ref().map(|k| (k.get_ref().as_str(), k.span())) {
                None | Some(("backward", _)) => Knee::Backward,
                Some(("forward", _)) => Knee::Forward,
                Some((other, sp)) => {
                    v.err(sp, &key("knee"), format!("`{other}` is not a knee configuration: forward or backward"));
                    Knee::Backward
                }
            };
            let lim = limits(arr(&l.min_rad, "min-rad", v), arr(&l.max_rad, "max-rad", v), "min-rad", v);
            Leg::Revolute(Revolute {
                hip_mm: Vec3::from(hip),
                abduction_offset_mm: abd,
                thigh_mm: len(&l.thigh_mm, "thigh-mm", 1.0, v),
                shank_mm: len(&l.shank_mm, "shank-mm", 1.0, v),
                knee,
                map: std::array::from_fn(|a| Linear { gain: direction[a] * upr[a], offset: off[a] }),
                limits: lim,
            })
        }
        other => {
            v.err(
                l.kinematics.span(),
                &key("kinematics"),
                format!("`{other}` is not a leg type: pantograph or revolute"),
            );
            return None;
        }
    };
    let load_axis = match &l.load_axis {
        Some(a) if !(1..=3).contains(a.get_ref()) => {
            v.err(a.span(), &key("load-axis"), format!("must be 1, 2 or 3, got {}", a.get_ref()));
            None
        }
        Some(a) => Some(*a.get_ref() as usize - 1),
        None => None,
    };
    let newtons_per_unit = match &l.newtons_per_unit {
        Some(n) if !(n.get_ref().is_finite() && *n.get_ref() > 0.0) => {
            v.err(n.span(), &key("newtons-per-unit"), format!("must be positive, got {}", n.get_ref()));
            1.0
        }
        Some(n) => *n.get_ref(),
        None if load_axis.is_some() => {
            v.err(Some(span.clone()), &key("newtons-per-unit"), "load-axis needs newtons-per-unit".into());
            1.0
        }
        None => 1.0,
    };
    Some(LegHw { bus, ids, kinematics, load_axis, newtons_per_unit })
}

/// One `[[emulator.fault]]` table: the bus it acts on and the fault.
fn validate_fault(k: usize, f: &Spanned<RawFault>, buses: &[Bus], legs: &[LegHw], v: &mut V) -> Option<(usize, Fault)> {
    let f = f.get_ref();
    let key = |x: &str| format!("emulator.fault[{}].{x}", k + 1);
    let Some(b) = buses.iter().position(|b| &b.name == f.bus.get_ref()) else {
        v.err(f.bus.span(), &key("bus"), format!("no [[bus]] is named `{}`", f.bus.get_ref()));
        return None;
    };
    let dev = *f.device.get_ref();
    if !legs.iter().any(|l| l.bus == b && l.ids.iter().any(|&i| i as i64 == dev)) {
        v.err(f.device.span(), &key("device"), format!("no actuator of bus `{}` has ID {dev}", buses[b].name));
        return None;
    }
    let kind = match f.kind.get_ref().as_str() {
        "corrupt-crc" => FaultKind::CorruptCrc,
        "drop-reply" => FaultKind::DropReply,
        "delay-reply" => {
            FaultKind::DelayReply(v.int(&f.delay_us, &key("delay-us"), 1, 10_000_000).unwrap_or(10_000) as u32)
        }
        "drive-fault" => {
            FaultKind::DriveFault(v.int(&f.emcy_code, &key("emcy-code"), 1, 0xFFFF).unwrap_or(0x8611) as u16)
        }
        "heartbeat-loss" => FaultKind::HeartbeatLoss,
        other => {
            v.err(
                f.kind.span(),
                &key("kind"),
                format!(
                    "`{other}` is not a fault: corrupt-crc, drop-reply, delay-reply, drive-fault or heartbeat-loss"
                ),
            );
            return None;
        }
    };
    Some((b, Fault { device: dev as u8, kind, after: f.after, count: f.count }))
}

/// The `[sensor]` table: what the feedback path declares.
fn validate_sensor(raw: &RawSensor, src: &str, file: &str, v: &mut V) -> SensorModel {
    if let Some(e) = raw.edge_timestamp.as_ref().filter(|e| *e.get_ref()) {
        v.err(
            Some(e.span()),
            "sensor.edge-timestamp",
            "the buses carry no contact timestamps (Dynamixel, CiA 402 and MIT replies have none): leave it out".into(),
        );
    }
    match SensorModel::from_raw(raw, src, file, "sensor", false) {
        Ok(s) => SensorModel { edge_timestamp: false, ..s },
        Err(e) => {
            v.errors.extend(e.0);
            SensorModel::IDEAL
        }
    }
}

/// An AK80-6's ranges (placeholder for a description whose model is missing: the
/// description is refused anyway).
const AK80_6: Ranges = Ranges { p_max_rad: 12.5, v_max_rad_s: 50.0, kp_max: 500.0, kd_max: 5.0, t_max: 18.0 };

struct V<'a> {
    src: &'a str,
    file: &'a str,
    errors: Vec<ConfigError>,
}

impl V<'_> {
    fn err(&mut self, span: impl Into<Option<std::ops::Range<usize>>>, key: &str, message: String) {
        self.errors.push(wavecrab_diag::at(self.src, self.file, span.into(), key, message));
    }

    fn int(&mut self, x: &Option<Spanned<i64>>, key: &str, min: i64, max: i64) -> Option<i64> {
        let x = x.as_ref()?;
        let n = *x.get_ref();
        if !(min..=max).contains(&n) {
            self.err(x.span(), key, format!("must be from {min} to {max}, got {n}"));
            return None;
        }
        Some(n)
    }
}
