//! The hardware description file: the robot's buses, which actuators are on them, and each
//! leg's kinematics. Checked whole at load (values, references, bus budgets); every error
//! names the file, line and key.
//!
//! ```toml
//! name = "rimho"
//! loop-hz = 500            # the control rate the buses must carry
//! max-bus-load = 0.8       # share of a period a bus may be busy (default 0.8)
//!
//! [[bus]]
//! name = "rs485"
//! protocol = "dynamixel"   # dynamixel | canopen | mit
//! port = "/dev/ttyUSB0"    # dynamixel: serial device
//! baud = 4000000
//! # canopen, mit: interface = "can0", bitrate = 1000000
//! # emulate = true: an emulated bus (a pty pair, or an in-memory CAN bus) driving the
//! #                 simulated robot of the scenario
//!
//! [[leg]]                  # legs 1, 2, ... in order
//! bus = "rs485"
//! ids = [1, 2, 3]          # actuators of axes x, y, z (or abduction, hip, knee)
//! kinematics = "pantograph"   # or "revolute"
//! ```
//! The full key list is in `Raw*` below and in the README.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use toml::Spanned;
use wavecrab_gait::sensor::RawSensor;
use wavecrab_gait::{ConfigError, ConfigErrors, SensorModel, Vec3};

use crate::budget::{self, Load};
use crate::fault::{Fault, FaultKind};
use crate::kinematics::{Knee, Leg, Limits, Linear, Pantograph, Revolute, AXES};
use crate::mit::Ranges;

/// Most legs a description may have.
pub const MAX_LEGS: usize = 8;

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
    heartbeat_ms: Option<Spanned<i64>>,
    heartbeat_timeout_ms: Option<Spanned<i64>>,
    master_id: Option<Spanned<i64>>,
    model: Option<Spanned<String>>,
    kp: Option<Spanned<f64>>,
    kd: Option<Spanned<f64>>,
    // Both.
    timeout_us: Option<Spanned<i64>>,
    max_failures: Option<Spanned<i64>>,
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

/// A validated hardware description.
#[derive(Debug, Clone)]
pub struct Hardware {
    /// Name (the file stem when the file gives none).
    pub name: String,
    /// The file it came from.
    pub file: String,
    /// Control rate the buses are budgeted for, Hz.
    pub loop_hz: f64,
    /// Share of a period a bus may be busy.
    pub max_bus_load: f64,
    /// Buses.
    pub buses: Vec<Bus>,
    /// Legs, in order.
    pub legs: Vec<LegHw>,
    /// The feet's sensors and the feedback path (`[sensor]`): the bridge derives the landing
    /// tolerance and its feedback's sample ticks from it, and `--emulate` reproduces it.
    /// Positions are whole units of each bus, so the quantum follows from the kinematics.
    pub sensor: SensorModel,
}

/// One bus.
#[derive(Debug, Clone)]
pub struct Bus {
    /// Its name in the file.
    pub name: String,
    /// An emulated bus driving the simulated robot.
    pub emulate: bool,
    /// Protocol and link settings.
    pub link: Link,
    /// A device failing this many cycles in a row puts the bridge into safe hold.
    pub max_failures: u32,
    /// How long to wait for an answer, s.
    pub timeout_s: f64,
    /// Faults the emulator injects on this bus.
    pub faults: Vec<Fault>,
}

/// Protocol and link of a bus.
#[derive(Debug, Clone)]
pub enum Link {
    /// Dynamixel Protocol 2.0 on a serial port.
    Dynamixel {
        /// Serial device.
        port: String,
        /// Baud rate.
        baud: u32,
        /// A parity bit per byte.
        parity: bool,
        /// Stop bits per byte.
        stop_bits: u32,
        /// The servos' return delay time, us (written at bring-up).
        return_delay_us: u32,
    },
    /// CANopen CiA 402 drives in cyclic synchronous position.
    Canopen {
        /// The CAN link.
        can: CanLink,
        /// Heartbeat period asked of each drive, ms.
        heartbeat_ms: u16,
        /// A drive with no heartbeat for this long is lost, ms.
        heartbeat_timeout_ms: u32,
    },
    /// MIT-protocol motors.
    Mit {
        /// The CAN link.
        can: CanLink,
        /// ID the motors answer to.
        master_id: u16,
        /// The motor model's ranges.
        ranges: Ranges,
        /// Position gain sent with each command.
        kp: f64,
        /// Damping sent with each command.
        kd: f64,
    },
}

/// A CAN link.
#[derive(Debug, Clone)]
pub struct CanLink {
    /// SocketCAN interface name (also the name in logs).
    pub interface: String,
    /// Bit rate, bit/s.
    pub bitrate: u32,
    /// Write every frame to this `candump -l` log.
    pub log: Option<PathBuf>,
    /// Read the bus from this `candump -l` log instead of an interface.
    pub replay: Option<PathBuf>,
}

/// One leg's hardware.
#[derive(Debug, Clone, Copy)]
pub struct LegHw {
    /// Index of its bus.
    pub bus: usize,
    /// Device IDs of its three actuators.
    pub ids: [u8; AXES],
    /// Kinematics.
    pub kinematics: Leg,
    /// Actuator whose load reading gives the contact force (None: no force reading).
    pub load_axis: Option<usize>,
    /// Contact force per unit of that reading, N.
    pub newtons_per_unit: f64,
}

impl Hardware {
    /// Resolution of the feet the legs report, mm: the largest foot travel of one step of
    /// an actuator reading (an encoder count; a 16-bit packed MIT position).
    pub fn foot_resolution_mm(&self) -> f64 {
        self.legs
            .iter()
            .map(|l| {
                let q = match &self.buses[l.bus].link {
                    Link::Mit { ranges, .. } => 2.0 * ranges.p_max_rad / 65535.0,
                    _ => 1.0,
                };
                l.kinematics.foot_resolution_mm([q; AXES])
            })
            .fold(0.0, f64::max)
    }

    /// Reads and checks a description file.
    pub fn load(path: &Path) -> Result<Self, String> {
        let src = std::fs::read_to_string(path)
            .map_err(|e| format!("{}: cannot read the hardware description: {e}", path.display()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        Self::from_toml_str(&src, &path.display().to_string(), base).map_err(|e| e.to_string())
    }

    /// Parses and checks a description; relative paths (logs) are taken from `base`.
    pub fn from_toml_str(src: &str, file: &str, base: &Path) -> Result<Self, ConfigErrors> {
        // Every misspelt key at once, each with its table (serde would stop at the first).
        use wavecrab_gait::keys::{check_keys, fields_of};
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
        let mut v = V {
            src,
            file,
            errors: Vec::new(),
        };
        let loop_hz = *raw.loop_hz.get_ref();
        if !(loop_hz.is_finite() && (10.0..=20_000.0).contains(&loop_hz)) {
            v.err(
                raw.loop_hz.span(),
                "loop-hz",
                format!("must be from 10 to 20000 Hz, got {loop_hz}"),
            );
        }
        let max_bus_load = match &raw.max_bus_load {
            Some(m) if !(m.get_ref().is_finite() && *m.get_ref() > 0.0 && *m.get_ref() <= 1.0) => {
                v.err(
                    m.span(),
                    "max-bus-load",
                    format!("must be above 0 and at most 1, got {}", m.get_ref()),
                );
                0.8
            }
            Some(m) => *m.get_ref(),
            None => 0.8,
        };
        let mut models: Vec<(String, Ranges)> = Vec::new();
        for (k, m) in raw.motor_model.iter().enumerate() {
            let m = m.get_ref();
            let key = |f: &str| format!("motor-model[{}].{f}", k + 1);
            let pos = |x: &Spanned<f64>, f: &str, v: &mut V| -> f64 {
                if !(x.get_ref().is_finite() && *x.get_ref() > 0.0) {
                    v.err(x.span(), &key(f), format!("must be positive, got {}", x.get_ref()));
                }
                *x.get_ref()
            };
            let r = Ranges {
                p_max_rad: pos(&m.p_max_rad, "p-max-rad", &mut v),
                v_max_rad_s: pos(&m.v_max_rad_s, "v-max-rad-s", &mut v),
                kp_max: pos(&m.kp_max, "kp-max", &mut v),
                kd_max: pos(&m.kd_max, "kd-max", &mut v),
                t_max: pos(&m.t_max, "t-max", &mut v),
            };
            models.push((m.name.get_ref().clone(), r));
        }
        let mut buses = Vec::new();
        for (k, b) in raw.bus.iter().enumerate() {
            let span = b.span();
            let b = b.get_ref();
            let key = |f: &str| format!("bus[{}].{f}", k + 1);
            if buses.iter().any(|x: &Bus| &x.name == b.name.get_ref()) {
                v.err(
                    b.name.span(),
                    &key("name"),
                    format!("`{}` names two buses", b.name.get_ref()),
                );
            }
            let timeout_us = v.int(&b.timeout_us, &key("timeout-us"), 10, 1_000_000).unwrap_or(2000);
            let max_failures = v.int(&b.max_failures, &key("max-failures"), 1, 1000).unwrap_or(5) as u32;
            let can = |v: &mut V| -> CanLink {
                let interface = match &b.interface {
                    Some(i) if i.get_ref().is_empty() || i.get_ref().len() > 15 => {
                        v.err(
                            i.span(),
                            &key("interface"),
                            "must be an interface name of 1 to 15 characters".into(),
                        );
                        String::new()
                    }
                    Some(i) => i.get_ref().clone(),
                    None => {
                        if !b.emulate && b.replay.is_none() {
                            v.err(
                                Some(span.clone()),
                                &key("interface"),
                                "a CAN bus needs its interface (e.g. \"can0\")".into(),
                            );
                        }
                        b.name.get_ref().clone()
                    }
                };
                let bitrate = v
                    .int(&b.bitrate, &key("bitrate"), 10_000, 1_000_000)
                    .unwrap_or(1_000_000) as u32;
                CanLink {
                    interface,
                    bitrate,
                    log: b.log.as_ref().map(|p| base.join(p.get_ref())),
                    replay: b.replay.as_ref().map(|p| base.join(p.get_ref())),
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
                    let return_delay_us =
                        v.int(&b.return_delay_us, &key("return-delay-us"), 0, 508).unwrap_or(0) as u32;
                    Link::Dynamixel {
                        port,
                        baud,
                        parity: b.parity,
                        stop_bits,
                        return_delay_us,
                    }
                }
                "canopen" => {
                    let can = can(&mut v);
                    let heartbeat_ms = v.int(&b.heartbeat_ms, &key("heartbeat-ms"), 1, 10_000).unwrap_or(100) as u16;
                    let heartbeat_timeout_ms = v
                        .int(
                            &b.heartbeat_timeout_ms,
                            &key("heartbeat-timeout-ms"),
                            heartbeat_ms as i64 + 1,
                            60_000,
                        )
                        .unwrap_or(3 * heartbeat_ms as i64) as u32;
                    Link::Canopen {
                        can,
                        heartbeat_ms,
                        heartbeat_timeout_ms,
                    }
                }
                "mit" => {
                    let can = can(&mut v);
                    let master_id = v.int(&b.master_id, &key("master-id"), 0, 0x7FF).unwrap_or(0) as u16;
                    let ranges = match &b.model {
                        Some(m) => match models.iter().find(|x| &x.0 == m.get_ref()) {
                            Some(x) => x.1,
                            None => {
                                v.err(
                                    m.span(),
                                    &key("model"),
                                    format!("no [[motor-model]] is named `{}`", m.get_ref()),
                                );
                                AK80_6
                            }
                        },
                        None => {
                            v.err(
                                Some(span.clone()),
                                &key("model"),
                                "an MIT bus needs its motor model".into(),
                            );
                            AK80_6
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
                                v.err(
                                    Some(span.clone()),
                                    &key(f),
                                    "an MIT bus needs its gains kp and kd".into(),
                                );
                                0.0
                            }
                        }
                    };
                    let kp = gain(&b.kp, "kp", ranges.kp_max, &mut v);
                    let kd = gain(&b.kd, "kd", ranges.kd_max, &mut v);
                    Link::Mit {
                        can,
                        master_id,
                        ranges,
                        kp,
                        kd,
                    }
                }
                other => {
                    v.err(
                        b.protocol.span(),
                        &key("protocol"),
                        format!("`{other}` is not a protocol: dynamixel, canopen or mit"),
                    );
                    continue;
                }
            };
            buses.push(Bus {
                name: b.name.get_ref().clone(),
                emulate: b.emulate,
                link,
                max_failures,
                timeout_s: timeout_us as f64 * 1e-6,
                faults: Vec::new(),
            });
        }
        if raw.leg.is_empty() || raw.leg.len() > MAX_LEGS {
            v.err(
                None,
                "leg",
                format!("needs 1 to {MAX_LEGS} [[leg]] tables, got {}", raw.leg.len()),
            );
        }
        let mut legs = Vec::new();
        for (k, l) in raw.leg.iter().enumerate() {
            let span = l.span();
            let l = l.get_ref();
            let key = |f: &str| format!("leg[{}].{f}", k + 1);
            let Some(bus) = buses.iter().position(|b| &b.name == l.bus.get_ref()) else {
                v.err(
                    l.bus.span(),
                    &key("bus"),
                    format!("no [[bus]] is named `{}`", l.bus.get_ref()),
                );
                continue;
            };
            let (lo, hi) = match buses[bus].link {
                Link::Dynamixel { .. } => (0, 252),
                Link::Canopen { .. } => (1, 127),
                Link::Mit { .. } => (1, 127),
            };
            let mut ids = [0u8; AXES];
            for (a, &id) in l.ids.get_ref().iter().enumerate() {
                if !(lo..=hi).contains(&id) {
                    v.err(
                        l.ids.span(),
                        &key("ids"),
                        format!("ID {id} is outside {lo} to {hi} for this protocol"),
                    );
                }
                if let Link::Mit { master_id, .. } = buses[bus].link {
                    if id == master_id as i64 {
                        v.err(l.ids.span(), &key("ids"), format!("ID {id} is the bus's master-id"));
                    }
                }
                ids[a] = id.clamp(0, 255) as u8;
                let clash =
                    legs.iter().any(|o: &LegHw| o.bus == bus && o.ids.contains(&ids[a])) || ids[..a].contains(&ids[a]);
                if clash {
                    v.err(
                        l.ids.span(),
                        &key("ids"),
                        format!("ID {id} is used twice on bus `{}`", buses[bus].name),
                    );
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
                        v.err(
                            Some(span.clone()),
                            &key(f),
                            format!("a {} leg needs `{f}`", l.kinematics.get_ref()),
                        );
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
                        v.err(
                            Some(span.clone()),
                            &key(f),
                            format!("axis {}: min {} is not below max {}", a + 1, lo[a], hi[a]),
                        );
                    }
                    out[a] = Limits { min: lo[a], max: hi[a] };
                }
                out
            };
            let kinematics = match l.kinematics.get_ref().as_str() {
                "pantograph" => {
                    let ratio = arr(&l.ratio, "ratio", &mut v);
                    let cpm = arr(&l.counts_per_mm, "counts-per-mm", &mut v);
                    let off = arr(&l.offset_counts, "offset-counts", &mut v);
                    if ratio.iter().chain(&cpm).any(|x| *x <= 0.0) {
                        v.err(
                            Some(span.clone()),
                            &key("ratio"),
                            "ratio and counts-per-mm must be positive".into(),
                        );
                    }
                    let lim = limits(
                        arr(&l.min_mm, "min-mm", &mut v),
                        arr(&l.max_mm, "max-mm", &mut v),
                        "min-mm",
                        &mut v,
                    );
                    let map = std::array::from_fn(|a| Pantograph::axis(ratio[a], cpm[a], direction[a], off[a]));
                    Leg::Pantograph(Pantograph { map, limits: lim })
                }
                "revolute" => {
                    let hip = arr(&l.hip_mm, "hip-mm", &mut v);
                    let upr = arr(&l.units_per_rad, "units-per-rad", &mut v);
                    let off = arr(&l.offset_units, "offset-units", &mut v);
                    if upr.iter().any(|x| *x <= 0.0) {
                        v.err(Some(span.clone()), &key("units-per-rad"), "must be positive".into());
                    }
                    let len = |x: &Option<Spanned<f64>>, f: &str, min: f64, v: &mut V| -> f64 {
                        match x {
                            Some(a) if a.get_ref().is_finite() && *a.get_ref() >= min => *a.get_ref(),
                            Some(a) => {
                                v.err(
                                    a.span(),
                                    &key(f),
                                    format!("must be at least {min} mm, got {}", a.get_ref()),
                                );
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
                            v.err(
                                sp,
                                &key("knee"),
                                format!("`{other}` is not a knee configuration: forward or backward"),
                            );
                            Knee::Backward
                        }
                    };
                    let lim = limits(
                        arr(&l.min_rad, "min-rad", &mut v),
                        arr(&l.max_rad, "max-rad", &mut v),
                        "min-rad",
                        &mut v,
                    );
                    Leg::Revolute(Revolute {
                        hip_mm: Vec3::from(hip),
                        abduction_offset_mm: abd,
                        thigh_mm: len(&l.thigh_mm, "thigh-mm", 1.0, &mut v),
                        shank_mm: len(&l.shank_mm, "shank-mm", 1.0, &mut v),
                        knee,
                        map: std::array::from_fn(|a| Linear {
                            gain: direction[a] * upr[a],
                            offset: off[a],
                        }),
                        limits: lim,
                    })
                }
                other => {
                    v.err(
                        l.kinematics.span(),
                        &key("kinematics"),
                        format!("`{other}` is not a leg type: pantograph or revolute"),
                    );
                    continue;
                }
            };
            let load_axis = match &l.load_axis {
                Some(a) if !(1..=3).contains(a.get_ref()) => {
                    v.err(
                        a.span(),
                        &key("load-axis"),
                        format!("must be 1, 2 or 3, got {}", a.get_ref()),
                    );
                    None
                }
                Some(a) => Some(*a.get_ref() as usize - 1),
                None => None,
            };
            let newtons_per_unit = match &l.newtons_per_unit {
                Some(n) if !(n.get_ref().is_finite() && *n.get_ref() > 0.0) => {
                    v.err(
                        n.span(),
                        &key("newtons-per-unit"),
                        format!("must be positive, got {}", n.get_ref()),
                    );
                    1.0
                }
                Some(n) => *n.get_ref(),
                None if load_axis.is_some() => {
                    v.err(
                        Some(span.clone()),
                        &key("newtons-per-unit"),
                        "load-axis needs newtons-per-unit".into(),
                    );
                    1.0
                }
                None => 1.0,
            };
            legs.push(LegHw {
                bus,
                ids,
                kinematics,
                load_axis,
                newtons_per_unit,
            });
        }
        for (k, f) in raw.emulator.fault.iter().enumerate() {
            let f = f.get_ref();
            let key = |x: &str| format!("emulator.fault[{}].{x}", k + 1);
            let Some(b) = buses.iter().position(|b| &b.name == f.bus.get_ref()) else {
                v.err(
                    f.bus.span(),
                    &key("bus"),
                    format!("no [[bus]] is named `{}`", f.bus.get_ref()),
                );
                continue;
            };
            let dev = *f.device.get_ref();
            if !legs
                .iter()
                .any(|l| l.bus == b && l.ids.iter().any(|&i| i as i64 == dev))
            {
                v.err(
                    f.device.span(),
                    &key("device"),
                    format!("no actuator of bus `{}` has ID {dev}", buses[b].name),
                );
                continue;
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
                        format!("`{other}` is not a fault: corrupt-crc, drop-reply, delay-reply, drive-fault or heartbeat-loss"),
                    );
                    continue;
                }
            };
            buses[b].faults.push(Fault {
                device: dev as u8,
                kind,
                after: f.after,
                count: f.count,
            });
        }
        if let Some(e) = raw.sensor.edge_timestamp.as_ref().filter(|e| *e.get_ref()) {
            v.err(
                Some(e.span()),
                "sensor.edge-timestamp",
                "the buses carry no contact timestamps (Dynamixel, CiA 402 and MIT replies have none): leave it out"
                    .into(),
            );
        }
        let sensor = match SensorModel::from_raw(&raw.sensor, src, file, "sensor", false) {
            Ok(s) => SensorModel {
                edge_timestamp: false,
                ..s
            },
            Err(e) => {
                v.errors.extend(e.0);
                SensorModel::IDEAL
            }
        };
        let hw = Hardware {
            sensor,
            name: raw.name.unwrap_or_else(|| {
                Path::new(file)
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_default()
            }),
            file: file.to_owned(),
            loop_hz,
            max_bus_load,
            buses,
            legs,
        };
        let _ = raw.description;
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

    /// Actuators on bus `k`.
    pub fn devices_on(&self, k: usize) -> usize {
        self.legs.iter().filter(|l| l.bus == k).count() * AXES
    }

    /// The load of bus `k` per cycle at the description's loop rate.
    pub fn load_of(&self, k: usize) -> Load {
        let n = self.devices_on(k);
        let period_s = 1.0 / self.loop_hz;
        match &self.buses[k].link {
            Link::Dynamixel {
                baud,
                parity,
                stop_bits,
                return_delay_us,
                ..
            } => budget::dynamixel(n, *baud, *parity, *stop_bits, *return_delay_us as f64 * 1e-6),
            Link::Canopen { can, heartbeat_ms, .. } => {
                budget::canopen(n, can.bitrate, period_s, *heartbeat_ms as f64 * 1e-3)
            }
            Link::Mit { can, .. } => budget::mit(n, can.bitrate),
        }
    }

    /// Why bus `k` cannot carry the loop rate, with the numbers; `None` when it can.
    pub fn over_budget(&self, k: usize) -> Option<String> {
        let l = self.load_of(k);
        let period_s = 1.0 / self.loop_hz;
        let allowed = period_s * self.max_bus_load;
        if l.busy_s <= allowed {
            return None;
        }
        let b = &self.buses[k];
        let (what, rate) = match &b.link {
            Link::Dynamixel { baud, .. } => ("servos", budget::rate_text(*baud, "baud")),
            Link::Canopen { can, .. } => ("drives", budget::rate_text(can.bitrate, "bit/s")),
            Link::Mit { can, .. } => ("motors", budget::rate_text(can.bitrate, "bit/s")),
        };
        let on = match &b.link {
            Link::Dynamixel { port, .. } if !port.is_empty() => port.clone(),
            Link::Canopen { can, .. } | Link::Mit { can, .. } => can.interface.clone(),
            _ => b.name.clone(),
        };
        Some(format!(
            "{} {what} on {on} need {:.2} ms per cycle at {rate} ({} frames, {:.0} bits); the {} Hz loop allows {:.2} ms ({:.0} % of its {:.2} ms period)",
            self.devices_on(k),
            l.busy_s * 1e3,
            l.frames,
            l.bits,
            self.loop_hz,
            allowed * 1e3,
            self.max_bus_load * 100.0,
            period_s * 1e3
        ))
    }
}

/// An AK80-6's ranges (placeholder for a description whose model is missing: the
/// description is refused anyway).
const AK80_6: Ranges = Ranges {
    p_max_rad: 12.5,
    v_max_rad_s: 50.0,
    kp_max: 500.0,
    kd_max: 5.0,
    t_max: 18.0,
};

struct V<'a> {
    src: &'a str,
    file: &'a str,
    errors: Vec<ConfigError>,
}

impl V<'_> {
    fn err(&mut self, span: impl Into<Option<std::ops::Range<usize>>>, key: &str, message: String) {
        self.errors
            .push(ConfigErrors::at(self.src, self.file, span.into(), key, message));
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

#[cfg(test)]
mod unknown_key_tests {
    use super::*;

    #[test]
    fn every_misspelt_key_is_named_with_its_table() {
        let src = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/hardware/rimho-dynamixel.toml"),
        )
        .unwrap()
        .replacen("timeout-us", "timeout-usec", 1)
        .replacen("load-axis", "load-axle", 1);
        let e = Hardware::from_toml_str(&src, "h.toml", Path::new(".")).unwrap_err();
        let t = e.to_string();
        assert_eq!(e.0.len(), 2, "{t}");
        assert!(t.contains("key `bus.timeout-usec`: unknown key"), "{t}");
        assert!(t.contains("key `leg.load-axle`: unknown key"), "{t}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load(src: &str) -> Result<Hardware, String> {
        Hardware::from_toml_str(src, "hw.toml", Path::new("/")).map_err(|e| e.to_string())
    }

    const CAN12: &str = r#"
loop-hz = 500
max-bus-load = 1.0
[[bus]]
name = "can0"
protocol = "canopen"
interface = "can0"
bitrate = 1000000
"#;

    fn legs(n: usize, bus: &str) -> String {
        let mut s = String::new();
        for k in 0..n {
            s += &format!(
                r#"
[[leg]]
bus = "{bus}"
ids = [{}, {}, {}]
kinematics = "revolute"
hip-mm = [0, 0, 0]
thigh-mm = 300
shank-mm = 300
units-per-rad = [1000, 1000, 1000]
offset-units = [0, 0, 0]
min-rad = [-1, -1, -1]
max-rad = [1, 1, 1]
"#,
                3 * k + 1,
                3 * k + 2,
                3 * k + 3
            );
        }
        s
    }

    #[test]
    fn an_over_full_bus_is_refused_with_its_numbers() {
        let e = load(&format!("{CAN12}{}", legs(4, "can0"))).unwrap_err();
        // 12 drives: SYNC 55 + 12 * (115 + 135) + heartbeats 12 * 65 / 50 = 3070.6 bits.
        assert!(
            e.contains("hw.toml:4:1: key `bus[1]`: 12 drives on can0 need 3.07 ms per cycle at 1 Mbit/s")
                && e.contains("the 500 Hz loop allows 2.00 ms (100 % of its 2.00 ms period)"),
            "{e}"
        );
        assert!(load(&format!("{CAN12}{}", legs(2, "can0"))).is_ok());
    }

    #[test]
    fn mistakes_name_their_line_and_key() {
        let src = format!("{CAN12}{}", legs(1, "can9"));
        let e = load(&src).unwrap_err();
        assert!(
            e.starts_with("hw.toml:11:7: key `leg[1].bus`: no [[bus]] is named `can9`"),
            "{e}"
        );
        let src = format!("{CAN12}{}", legs(1, "can0")).replace("ids = [1, 2, 3]", "ids = [1, 2, 200]");
        let e = load(&src).unwrap_err();
        assert!(
            e.contains("hw.toml:12:7: key `leg[1].ids`: ID 200 is outside 1 to 127"),
            "{e}"
        );
        let src = format!("{CAN12}{}", legs(1, "can0")).replace("bitrate = 1000000", "bitrate = 5");
        let e = load(&src).unwrap_err();
        assert!(
            e.contains("hw.toml:8:11: key `bus[1].bitrate`: must be from 10000 to 1000000, got 5"),
            "{e}"
        );
        let e = load("loop-hz = 500\nspeed = 3\n").unwrap_err();
        assert!(e.contains("hw.toml:2") && e.contains("speed"), "{e}");
    }
}
