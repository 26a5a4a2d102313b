//! The offline simulator: the gait engine in lockstep with the simulated plant at a fixed
//! tick, and the report it produces (the `wavecrab sim --json` format).

use serde::Serialize;
use wavecrab_gait::engine::EngineStats;
use wavecrab_gait::{Engine, Event, EventKind, GaitMode, GaitParams, LegState, StopReason, MAX_LEGS};

use crate::plant::{Contacts, Plant};
use crate::scenario::Scenario;
use wavecrab_gait::sensor::{SensorModel, DEFAULT_DEBOUNCE, MAX_DEBOUNCE};

/// Steps of touch-downs kept for their confirmation (more than the longest confirmation
/// delay, [`MAX_DEBOUNCE`] samples).
const CONFIRM_RING: usize = MAX_DEBOUNCE as usize + 1;

/// How to run a scenario.
#[derive(Debug, Clone, Copy)]
pub struct RunOptions {
    /// Tick rate, Hz.
    pub tick_hz: f64,
    /// Locomotion cycles to run.
    pub cycles: u32,
    /// Fresh samples the modelled contact monitor needs to confirm a touch-down, 1 to
    /// [`MAX_DEBOUNCE`] (the stack's `--debounce`).
    pub debounce: u32,
}

impl RunOptions {
    /// `cycles` at `tick_hz`, touch-downs confirmed as by the contact monitor's default
    /// debounce.
    pub fn new(tick_hz: f64, cycles: u32) -> Self {
        RunOptions { tick_hz, cycles, debounce: DEFAULT_DEBOUNCE }
    }
}

/// Minimum LSM of one cycle.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct CycleReport {
    /// Cycle number, from 1.
    pub index: u32,
    /// Smallest LSM at the cycle's event points, mm.
    pub min_lsm_mm: f64,
    /// Where it occurred, in Section 7's notation (`fs4`, `ft2`, `nc2`, `c1`, `e1` for the end
    /// of the step after a contact).
    pub min_lsm_event: String,
}

/// A hollow or protrusion control.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ControlReport {
    /// `hollow` or `protrusion`.
    pub kind: &'static str,
    /// Leg, 1-based.
    pub leg: u8,
    /// Start: the no-contact instant (hollow) or the contact (protrusion), s.
    pub t_s: f64,
    /// Cycle.
    pub cycle: u32,
    /// Hollow: stroke when the leg reached the ground; protrusion: the leg's new stroke, mm.
    pub stroke_mm: f64,
    /// Hollow: descent eq (19) allows for the whole increase, mm.
    pub h_e_mm: Option<f64>,
    /// Hollow: number of dR increments.
    pub steps: Option<u32>,
    /// Protrusion: early-contact time t_m, s.
    pub t_m_s: Option<f64>,
}

/// One event point.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct EventReport {
    /// Time, s.
    pub t_s: f64,
    /// Cycle.
    pub cycle: u32,
    /// `lift_off`, `touch_down`, `no_contact`, `contact`, `extra_transfer_end`, `stop`,
    /// `resume` or `velocity_control`.
    pub kind: &'static str,
    /// Leg, 1-based (0: the whole gait).
    pub leg: u8,
    /// LSM just before, mm.
    pub lsm_before_mm: f64,
    /// LSM just after, mm.
    pub lsm_after_mm: f64,
    /// For `stop`: why.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<StopReason>,
    /// For `lift_off`: the leg's stroke over the support phase that ended, mm
    /// (R0 + 2 × its hollow shift + 2 t_m v0 after a protrusion).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stroke_mm: Option<f64>,
    /// For `velocity_control`: the factor mu (eq 15).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mu: Option<f64>,
    /// For `velocity_control`: the new period (eq 14), s.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub period_s: Option<f64>,
    /// For `velocity_control`: the new body speed (eq 16), mm/s.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub speed_mm_s: Option<f64>,
}

/// Totals of a run.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Summary {
    /// Simulated time, s.
    pub duration_s: f64,
    /// Body travel, mm.
    pub distance_mm: f64,
    /// Mean body speed, mm/s.
    pub mean_speed_mm_s: f64,
    /// Commanded speed v0, mm/s.
    pub commanded_speed_mm_s: f64,
    /// Ticks stepped.
    pub ticks: u64,
    /// Whether all the requested cycles were walked.
    pub completed: bool,
    /// Why the vehicle stopped, if it did and did not resume.
    pub stop: Option<StopReason>,
    /// For a stop at a step too high: how high above the base plane the foot met it and the
    /// highest the leg reaches above the base plane there, mm.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stop_step_mm: Option<[f64; 2]>,
    /// Setpoints that left their leg's working volume or were not finite (must be 0).
    pub setpoints_outside_volume: u64,
    /// Engine counters.
    pub engine: EngineStats,
}

/// Leg state intervals for a gait diagram.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct PhaseSpan {
    /// Leg, 1-based.
    pub leg: u8,
    /// State.
    pub state: LegState,
    /// Start, s.
    pub from_s: f64,
    /// End, s.
    pub to_s: f64,
}

/// The result of a simulation (the `--json` document).
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// Scenario name.
    pub scenario: String,
    /// Tick rate, Hz.
    pub tick_hz: f64,
    /// Gait parameters.
    pub params: GaitParams,
    /// Minimum LSM per cycle.
    pub cycles: Vec<CycleReport>,
    /// Adaptations.
    pub controls: Vec<ControlReport>,
    /// Event points.
    pub events: Vec<EventReport>,
    /// LSM at the event points (before and after each), `[t_s, lsm_mm]`; linear in between.
    pub lsm: Vec<[f64; 2]>,
    /// Totals.
    pub summary: Summary,
    /// Support/transfer intervals per leg (for the gait diagram; not in the JSON).
    #[serde(skip)]
    pub phases: Vec<PhaseSpan>,
    /// What the paper measured on its robot, measured on the simulated one (world-frame
    /// ground only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub measured: Option<crate::measure::Measured>,
}

fn kind_name(k: &EventKind) -> Option<&'static str> {
    Some(match k {
        EventKind::LiftOff { .. } => "lift_off",
        EventKind::TouchDown { .. } => "touch_down",
        EventKind::NoContact => "no_contact",
        EventKind::Contact => "contact",
        EventKind::ExtraTransferEnd => "extra_transfer_end",
        EventKind::Stop { .. } => "stop",
        EventKind::Resume => "resume",
        EventKind::VelocityControl { .. } => "velocity_control",
        EventKind::HollowStep { .. } | EventKind::HollowControl { .. } | EventKind::ProtrusionControl { .. } => {
            return None
        }
    })
}

fn sample_label(k: &EventKind) -> Option<&'static str> {
    Some(match k {
        EventKind::LiftOff { .. } => "fs",
        EventKind::TouchDown { .. } => "ft",
        EventKind::NoContact => "nc",
        EventKind::Contact => "c",
        EventKind::ExtraTransferEnd => "e",
        _ => return None,
    })
}

/// Runs a scenario and reports what happened.
pub fn run(scenario: &Scenario, opts: RunOptions) -> Report {
    let params = scenario.params;
    // The plant's touch-downs reach the engine as the live stack's contact monitor reports
    // them from an ideal sensor: the edge's time, the foot's position in the sample that
    // shows it, and confirmed by the debounce's further samples (`opts.debounce`). The stack's physics then
    // match: a foot goes on pushing on the ground until its report is in (decision:
    // sim-confirmation).
    let model = SensorModel::IDEAL;
    assert!((1..=MAX_DEBOUNCE).contains(&opts.debounce), "debounce {} samples", opts.debounce);
    let confirm = model.confirmation_ticks(opts.debounce) as usize;
    let mut reports = [Contacts::default(); CONFIRM_RING];
    assert!(confirm < CONFIRM_RING);
    // Reports come in `confirm` ticks after the step that made them: the window covers that.
    let window = confirm as u32;
    let mut engine = Engine::new(params, opts.tick_hz, window);
    let gait = *engine.gait();
    let legs = gait.legs;
    let dt = engine.dt_s();
    let first = *engine.output();
    let mut plant = Plant::new(&gait, scenario.terrain.clone(), scenario.limits, &first.setpoints_mm[..legs]);
    let mut events: Vec<Event> = Vec::new();
    let mut phases: Vec<PhaseSpan> = Vec::new();
    let mut span_start = [0.0f64; MAX_LEGS];
    let mut span_state = first.leg_state;
    let mut outside = 0u64;
    let limit_s = (opts.cycles as f64 + 1.0) * params.period_s * 4.0 + 120.0;
    let mut contacts = Contacts::default();
    let mut finish_tick: Option<u64> = None;
    let mut meter = plant.is_world().then(crate::measure::Meter::default);
    let dir = [gait.dir.x, gait.dir.y];
    let mut end;
    let mut steps = 0usize;
    loop {
        // Borrow the output: it is large (its event buffer), copying it per tick is waste.
        let out = engine.step(reports[(steps + CONFIRM_RING + 1 - confirm) % CONFIRM_RING].as_slice());
        if let Some(m) = meter.as_mut() {
            m.tick(out, &plant, contacts.as_slice(), dir);
        }
        events.extend_from_slice(out.events.as_slice());
        for i in 0..legs {
            if !gait.in_working_volume(i, out.setpoints_mm[i]) {
                outside += 1;
            }
            if out.leg_state[i] != span_state[i] {
                phases.push(PhaseSpan { leg: i as u8 + 1, state: span_state[i], from_s: span_start[i], to_s: out.t_s });
                span_state[i] = out.leg_state[i];
                span_start[i] = out.t_s;
            }
        }
        end = End { t_s: out.t_s, gait_time: out.gait_time, travel_mm: out.travel_mm, tick: out.tick };
        let past_end = out.gait_time > opts.cycles as f64 + 1e-6 || out.mode == GaitMode::Halted;
        if past_end && finish_tick.is_none() {
            finish_tick = Some(out.tick + window as u64);
        }
        if finish_tick.is_some_and(|f| out.tick >= f) || out.t_s > limit_s {
            break;
        }
        let t0 = out.t_s - dt;
        contacts = plant.step(t0, dt, &out.setpoints_mm[..legs]);
        steps += 1;
        reports[steps % CONFIRM_RING].set_sampled(&contacts, &plant);
    }
    for i in 0..legs {
        phases.push(PhaseSpan { leg: i as u8 + 1, state: span_state[i], from_s: span_start[i], to_s: end.t_s });
    }
    let stats = engine.stats();
    let mut report = build_report(scenario, opts, events, phases, end, outside, stats);
    report.measured = meter.map(crate::measure::Meter::finish);
    report
}

/// Where a run ended.
#[derive(Debug, Clone, Copy, Default)]
pub struct End {
    /// Time of the last tick, s.
    pub t_s: f64,
    /// Gait time of the last tick.
    pub gait_time: f64,
    /// Body travel, mm.
    pub travel_mm: f64,
    /// Last tick.
    pub tick: u64,
}

/// Builds the report of a run from its committed events, wherever they came from (the
/// offline runner, or the multi-process stack's gait-event topic).
pub fn build_report(
    scenario: &Scenario,
    opts: RunOptions,
    events: Vec<Event>,
    phases: Vec<PhaseSpan>,
    last: End,
    outside: u64,
    stats: EngineStats,
) -> Report {
    let mut events = events;
    // Events from several sources may interleave; the report is in time order.
    events.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
    let n = opts.cycles;
    let in_run = |e: &Event| e.cycle() <= n;
    let mut controls = Vec::new();
    let mut out_events = Vec::new();
    let mut lsm = Vec::new();
    let mut cycles: Vec<Option<(f64, String)>> = vec![None; n as usize];
    let mut stop = None;
    let mut stop_step_mm = None;
    for e in events.iter().filter(|e| in_run(e)) {
        match e.kind {
            EventKind::HollowControl { stroke_mm, h_e_mm, steps, start_t_s, .. } => controls.push(ControlReport {
                kind: "hollow",
                leg: e.leg,
                t_s: start_t_s,
                cycle: e.cycle(),
                stroke_mm,
                h_e_mm: Some(h_e_mm),
                steps: Some(steps),
                t_m_s: None,
            }),
            EventKind::ProtrusionControl { stroke_mm, t_m_s, .. } => controls.push(ControlReport {
                kind: "protrusion",
                leg: e.leg,
                t_s: e.t_s,
                cycle: e.cycle(),
                stroke_mm,
                h_e_mm: None,
                steps: None,
                t_m_s: Some(t_m_s),
            }),
            EventKind::Stop { reason, detail_mm } => {
                stop = Some(reason);
                stop_step_mm = (reason == StopReason::StepTooHigh).then_some(detail_mm);
            }
            EventKind::Resume => {
                stop = None;
                stop_step_mm = None;
            }
            _ => {}
        }
        if let Some(kind) = kind_name(&e.kind) {
            out_events.push(EventReport {
                t_s: e.t_s,
                cycle: e.cycle(),
                kind,
                leg: e.leg,
                lsm_before_mm: e.lsm_before_mm,
                lsm_after_mm: e.lsm_after_mm,
                reason: match e.kind {
                    EventKind::Stop { reason, .. } => Some(reason),
                    _ => None,
                },
                stroke_mm: match e.kind {
                    EventKind::LiftOff { stroke_mm } => Some(stroke_mm),
                    _ => None,
                },
                mu: match e.kind {
                    EventKind::VelocityControl { mu, .. } => Some(mu),
                    _ => None,
                },
                period_s: match e.kind {
                    EventKind::VelocityControl { period_s, .. } => Some(period_s),
                    _ => None,
                },
                speed_mm_s: match e.kind {
                    EventKind::VelocityControl { speed_mm_s, .. } => Some(speed_mm_s),
                    _ => None,
                },
            });
        }
        if let Some(label) = sample_label(&e.kind) {
            lsm.push([e.t_s, e.lsm_before_mm]);
            lsm.push([e.t_s, e.lsm_after_mm]);
            let c = e.cycle();
            if c >= 1 {
                let v = e.lsm_before_mm.min(e.lsm_after_mm);
                let slot = &mut cycles[c as usize - 1];
                // Ties go to the earliest event point.
                if slot.as_ref().is_none_or(|(m, _)| v < *m - 1e-9) {
                    *slot = Some((v, format!("{label}{}", e.leg)));
                }
            }
        }
    }
    controls.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
    let completed = last.gait_time > n as f64 + 1e-6;
    Report {
        scenario: scenario.name.clone(),
        tick_hz: opts.tick_hz,
        params: scenario.params,
        cycles: cycles
            .into_iter()
            .enumerate()
            .filter_map(|(k, c)| c.map(|(m, ev)| CycleReport { index: k as u32 + 1, min_lsm_mm: m, min_lsm_event: ev }))
            .collect(),
        controls,
        events: out_events,
        lsm,
        summary: Summary {
            duration_s: last.t_s,
            distance_mm: last.travel_mm,
            mean_speed_mm_s: if last.t_s > 0.0 { last.travel_mm / last.t_s } else { 0.0 },
            commanded_speed_mm_s: scenario.params.speed_mm_s,
            ticks: last.tick,
            completed,
            stop,
            stop_step_mm,
            setpoints_outside_volume: outside,
            engine: stats,
        },
        phases,
        measured: None,
    }
}
