//! What the feet's sensors are like, and what that means for reading a landing (not in the
//! paper, whose contact signal is exact).
//!
//! A landing is read from sampled feedback: foot positions from quantized encoders, a load
//! reading that rises while a compliant pad compresses (or at once on a stiff foot), noise on
//! that reading, samples that arrive late, or only every k-th tick. Two figures follow from a
//! [`SensorModel`]:
//! - the **landing tolerance**, mm of descent: a touch-down reported this close above the
//!   planned end of a transfer is on time; only an earlier one is an early contact (eqs 24-27);
//! - the **confirmation delay**, ticks from a touch-down to its debounced report, which the
//!   engine's latency window must cover so that the end of every transfer is decided (contact
//!   or hollow control, eqs 17-23) with the report in hand.

use serde::Deserialize;
use toml::Spanned;

use crate::params::Validator;
use wavecrab_diag::ConfigErrors;

/// The contact monitor's default debounce, samples: a touch-down is confirmed by the second
/// sample that reads it (the offline simulator models a stack with this setting).
pub const DEFAULT_DEBOUNCE: u32 = 2;

/// The largest debounce the contact monitor accepts, samples (and the offline simulator
/// models).
pub const MAX_DEBOUNCE: u32 = 50;

/// Documented bounds of a sensor model (the property tests draw from them).
pub mod bounds {
    /// Largest foot compliance, mm.
    pub const COMPLIANCE_MM: f64 = 5.0;
    /// Largest position quantum, mm.
    pub const QUANTUM_MM: f64 = 0.5;
    /// Largest load noise amplitude, N (it must also stay below the contact monitor's force
    /// threshold, or an unloaded foot reads loaded).
    pub const LOAD_NOISE_N: f64 = 1000.0;
    /// Largest feedback delay, samples.
    pub const DELAY_SAMPLES: u32 = 8;
    /// Longest feedback period, ticks.
    pub const EVERY_TICKS: u32 = 8;
}

/// The feet's sensors and the feedback path.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SensorModel {
    /// How far above the ground the load reading starts to rise, mm: 0 is a rigid foot (load
    /// appears on the sample the foot reaches the ground); a compliant foot's reading rises
    /// linearly over this distance to full load at the ground.
    pub compliance_mm: f64,
    /// Resolution of the reported foot positions, mm (0: exact). Hardware backends report
    /// whole encoder counts, so theirs follows from the kinematics instead.
    pub quantum_mm: f64,
    /// Amplitude of uniform noise on the load reading, N.
    pub load_noise_n: f64,
    /// Samples by which the feedback lags the tick it is published for.
    pub delay_samples: u32,
    /// The feedback is measured every this many ticks (1: every tick); between, the last
    /// measurement is repeated.
    pub every_ticks: u32,
    /// Whether the contact sensor timestamps its rising edge (else the contact monitor
    /// interpolates the touch-down time from the positions).
    pub edge_timestamp: bool,
}

impl Default for SensorModel {
    fn default() -> Self {
        Self::IDEAL
    }
}

impl SensorModel {
    /// A rigid foot, exact positions, no noise or delay, feedback every tick, timestamped edges.
    pub const IDEAL: Self = Self {
        compliance_mm: 0.0,
        quantum_mm: 0.0,
        load_noise_n: 0.0,
        delay_samples: 0,
        every_ticks: 1,
        edge_timestamp: true,
    };

    /// The landing tolerance, mm of descent, for positions reported with resolution
    /// `quantum_mm` (the larger of this model's and the backend's): a reading above the force
    /// threshold needs the pad to touch, so the whole compliance; twice the quantum, because
    /// an interpolated touch-down time rests on two quantized positions; and 1 um, below
    /// which the paper's exact model sits. Noise adds nothing while it stays below the
    /// threshold: a compliant pad reads loaded only within its compliance of the ground, and
    /// any foot reads fully loaded on it.
    pub fn landing_tolerance_mm(&self, quantum_mm: f64) -> f64 {
        MIN_TOLERANCE_MM + self.compliance_mm + 2.0 * self.quantum_mm.max(quantum_mm)
    }

    /// Ticks from a touch-down to its report by a contact monitor that confirms a change
    /// after `debounce` fresh samples, at most: the delay, the wait for the next fresh sample,
    /// and the further samples of the debounce.
    pub fn confirmation_ticks(&self, debounce: u32) -> u32 {
        let every = self.every_ticks.max(1);
        self.delay_samples + every * debounce.max(1)
    }

    /// The engine's contact latency window, ticks: the confirmation delay at `debounce`, 2
    /// ticks of handling (a batch concluded at one tick is applied at the next), and
    /// `delivery_ticks` of wall-clock delivery between the processes.
    pub fn contact_latency_ticks(&self, debounce: u32, delivery_ticks: u32) -> u32 {
        2 + self.confirmation_ticks(debounce) + delivery_ticks
    }

    /// Reads a `[... .sensor]` table (see the README's sensor table). `quantum_key`: whether
    /// the table may set `position-quantum-mm` (hardware descriptions derive it from the
    /// counts instead).
    pub fn from_raw(
        raw: &RawSensor,
        src: &str,
        file: &str,
        table: &str,
        quantum_key: bool,
    ) -> Result<Self, ConfigErrors> {
        let mut v = Validator { src, file, table, errors: Vec::new() };
        let compliance = v.get(&raw.compliance_mm, "compliance-mm", 0.0);
        if !(compliance.is_finite() && (0.0..=bounds::COMPLIANCE_MM).contains(&compliance)) {
            let m = format!("must be from 0 to {} mm, got {compliance}", bounds::COMPLIANCE_MM);
            v.fail(&raw.compliance_mm, "compliance-mm", m);
        }
        match raw.foot.as_ref().map(|f| f.get_ref().as_str()) {
            None => {}
            Some("rigid") if compliance > 0.0 => v.fail(
                &raw.compliance_mm,
                "compliance-mm",
                format!("a rigid foot has no compliance (got {compliance} mm): say foot = \"compliant\""),
            ),
            Some("compliant") if compliance <= 0.0 => v.fail(
                &raw.foot,
                "foot",
                "a compliant foot needs compliance-mm above 0 (how far above the ground its load reading starts to rise)"
                    .into(),
            ),
            Some("rigid") | Some("compliant") => {}
            Some(other) => v.fail(
                &raw.foot,
                "foot",
                format!("must be \"rigid\" or \"compliant\", got \"{other}\""),
            ),
        }
        let quantum = v.get(&raw.position_quantum_mm, "position-quantum-mm", 0.0);
        if raw.position_quantum_mm.is_some() && !quantum_key {
            v.fail(
                &raw.position_quantum_mm,
                "position-quantum-mm",
                "is derived from each leg's counts here, not set".into(),
            );
        } else if !(quantum.is_finite() && (0.0..=bounds::QUANTUM_MM).contains(&quantum)) {
            let m = format!("must be from 0 to {} mm, got {quantum}", bounds::QUANTUM_MM);
            v.fail(&raw.position_quantum_mm, "position-quantum-mm", m);
        }
        let noise = v.get(&raw.load_noise_n, "load-noise-n", 0.0);
        if !(noise.is_finite() && (0.0..=bounds::LOAD_NOISE_N).contains(&noise)) {
            let m = format!("must be from 0 to {} N, got {noise}", bounds::LOAD_NOISE_N);
            v.fail(&raw.load_noise_n, "load-noise-n", m);
        }
        let delay = v.get(&raw.feedback_delay_samples, "feedback-delay-samples", 0);
        if !(0..=bounds::DELAY_SAMPLES as i64).contains(&delay) {
            let m = format!("must be from 0 to {}, got {delay}", bounds::DELAY_SAMPLES);
            v.fail(&raw.feedback_delay_samples, "feedback-delay-samples", m);
        }
        let every = v.get(&raw.feedback_every_ticks, "feedback-every-ticks", 1);
        if !(1..=bounds::EVERY_TICKS as i64).contains(&every) {
            let m = format!("must be from 1 to {}, got {every}", bounds::EVERY_TICKS);
            v.fail(&raw.feedback_every_ticks, "feedback-every-ticks", m);
        }
        let edge = v.get(&raw.edge_timestamp, "edge-timestamp", true);
        if !v.errors.is_empty() {
            return Err(ConfigErrors(v.errors));
        }
        Ok(Self {
            compliance_mm: compliance,
            quantum_mm: quantum,
            load_noise_n: noise,
            delay_samples: delay as u32,
            every_ticks: every as u32,
            edge_timestamp: edge,
        })
    }
}

/// Smallest landing tolerance, mm: the paper's exact contact signal.
pub const MIN_TOLERANCE_MM: f64 = 0.001;

/// A sensor table as written (kebab-case keys, every one optional).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct RawSensor {
    /// `"rigid"` or `"compliant"` (default: rigid unless `compliance-mm` is set).
    pub foot: Option<Spanned<String>>,
    /// See [`SensorModel::compliance_mm`] (default 0).
    pub compliance_mm: Option<Spanned<f64>>,
    /// See [`SensorModel::quantum_mm`] (default 0).
    pub position_quantum_mm: Option<Spanned<f64>>,
    /// See [`SensorModel::load_noise_n`] (default 0).
    pub load_noise_n: Option<Spanned<f64>>,
    /// See [`SensorModel::delay_samples`] (default 0).
    pub feedback_delay_samples: Option<Spanned<i64>>,
    /// See [`SensorModel::every_ticks`] (default 1).
    pub feedback_every_ticks: Option<Spanned<i64>>,
    /// See [`SensorModel::edge_timestamp`] (default true).
    pub edge_timestamp: Option<Spanned<bool>>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(src: &str) -> Result<SensorModel, ConfigErrors> {
        #[derive(Deserialize)]
        struct Doc {
            sensor: RawSensor,
        }
        let d: Doc = toml::from_str(src).unwrap();
        SensorModel::from_raw(&d.sensor, src, "s.toml", "plant.sensor", true)
    }

    #[test]
    fn tolerance_grows_with_compliance_and_quantum() {
        let rigid = SensorModel::IDEAL;
        assert!((rigid.landing_tolerance_mm(0.0) - 0.001).abs() < 1e-15);
        // A rigid foot on 204.8 counts per mm: 1 um + 2 counts.
        assert!((rigid.landing_tolerance_mm(1.0 / 204.8) - (0.001 + 2.0 / 204.8)).abs() < 1e-12);
        let pad = SensorModel { compliance_mm: 0.5, ..SensorModel::IDEAL };
        assert!((pad.landing_tolerance_mm(0.0) - 0.501).abs() < 1e-12);
    }

    #[test]
    fn confirmation_covers_delay_period_and_debounce() {
        let s = SensorModel { delay_samples: 3, every_ticks: 2, ..SensorModel::IDEAL };
        // Seen 3 ticks late, up to 1 tick before the next fresh sample, 3 samples 2 ticks apart.
        assert_eq!(s.confirmation_ticks(3), 3 + 2 * 3);
        assert_eq!(SensorModel::IDEAL.confirmation_ticks(2), 2);
    }

    #[test]
    fn every_problem_is_named_with_its_key() {
        let e = parse("[sensor]\nfoot = \"rubber\"\ncompliance-mm = -1.0\nfeedback-every-ticks = 0\n").unwrap_err();
        let t = e.to_string();
        assert_eq!(e.0.len(), 3, "{t}");
        assert!(t.contains("s.toml:2:8: plant.sensor.foot"), "{t}");
        assert!(t.contains("s.toml:3:17: plant.sensor.compliance-mm"), "{t}");
        assert!(t.contains("plant.sensor.feedback-every-ticks: must be from 1 to 8"), "{t}");
        let e = parse("[sensor]\nfoot = \"compliant\"\n").unwrap_err();
        assert!(e.to_string().contains("needs compliance-mm above 0"), "{e}");
        let ok = parse(
            "[sensor]\nfoot = \"compliant\"\ncompliance-mm = 0.5\nfeedback-delay-samples = 3\nedge-timestamp = false\n",
        )
        .unwrap();
        assert_eq!((ok.compliance_mm, ok.delay_samples, ok.edge_timestamp), (0.5, 3, false));
    }
}
