//! Gait parameters: a raw TOML table (kebab-case keys, units in the names, defaults from the
//! paper's Section 7 robot) validated into [`GaitParams`], with one error per problem naming
//! the file, line and key.

use core::fmt;

use serde::Deserialize;
use toml::Spanned;
use wavecrab_diag::{ConfigError, ConfigErrors};

use crate::geometry::{self, Vec2};
use crate::{control, hollow, timing, MAX_LEGS};

/// The `[gait]` table as written. Every key is optional; the default is the Section 7 robot.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct RawGait {
    /// Number of legs, 2n (default 4; even, 4..=8).
    pub legs: Option<Spanned<i64>>,
    /// Duty factor β (default 0.77); must exceed 3/(2n) (3/4 for a quadruped).
    pub duty_factor: Option<Spanned<f64>>,
    /// Crab angle α in degrees, counter-clockwise from the body x axis (default 0).
    pub crab_angle_deg: Option<Spanned<f64>>,
    /// Body speed v0, mm/s (default 9).
    pub speed_mm_s: Option<Spanned<f64>>,
    /// Initial stroke R0, mm (default: the stroke of the working area, eq 4).
    pub stroke_mm: Option<Spanned<f64>>,
    /// Constrained working area [R_x, R_y], mm (default [500, 200]).
    pub working_area_mm: Option<Spanned<[f64; 2]>>,
    /// Largest constrained working area [R_x, R_y], mm, that bounds R_max (default [600, 300]).
    pub max_working_area_mm: Option<Spanned<[f64; 2]>>,
    /// Height of the working volume R_z, mm (default 314).
    pub working_height_mm: Option<Spanned<f64>>,
    /// Pitch strokes [P_x, P_y], mm (default [700, 100]).
    pub pitch_mm: Option<Spanned<[f64; 2]>>,
    /// Depth H0 of the base plane below the body origin, mm (default 400).
    pub base_height_mm: Option<Spanned<f64>>,
    /// Lowest reachable foot z H_min, mm, negative (default -491).
    pub min_foot_z_mm: Option<Spanned<f64>>,
    /// Foot clearance h of the transfer above the base plane, mm (default 50).
    pub clearance_mm: Option<Spanned<f64>>,
    /// Vertical foot speed v_z in transfer, mm/s (default 35).
    pub vz_mm_s: Option<Spanned<f64>>,
    /// Vertical axis speed limit v_z,max, mm/s (default 50).
    pub vz_max_mm_s: Option<Spanned<f64>>,
    /// Horizontal foot speed limit v_xy,max, mm/s (default 100).
    pub vxy_max_mm_s: Option<Spanned<f64>>,
    /// Stroke increment dR of one hollow-control step, mm (default 4).
    pub stroke_step_mm: Option<Spanned<f64>>,
    /// A touch-down within this height of the planned end of a transfer is on time, mm
    /// (default 0.001).
    pub touchdown_tolerance_mm: Option<Spanned<f64>>,
    /// Where the base plane is: `initial` (default: the plane of the starting supports, as
    /// in the paper's Section 7) or `supports` (re-estimated from the support footholds at
    /// every touch-down, with the body kept H0 above it: altitude control on real ground).
    pub base_plane: Option<Spanned<BasePlane>>,
}

/// How the base plane is placed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum BasePlane {
    /// Fixed by the starting supports (the paper's Section 7).
    #[default]
    Initial,
    /// The plane through the support footholds, re-estimated at every touch-down; the body
    /// follows it at H0 (altitude control).
    Supports,
}

impl BasePlane {
    /// Whether this is the paper's fixed plane (the default; not written in reports).
    pub fn is_initial(&self) -> bool {
        *self == BasePlane::Initial
    }
}

/// Validated gait parameters, in the units their names give (angles in radians).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct GaitParams {
    /// Number of legs, 2n.
    pub legs: usize,
    /// Duty factor β.
    pub duty_factor: f64,
    /// Crab angle α, rad.
    pub crab_angle_rad: f64,
    /// Body speed v0, mm/s.
    pub speed_mm_s: f64,
    /// Initial stroke R0, mm.
    pub stroke_mm: f64,
    /// Period T0 = R0 / (β v0), s.
    pub period_s: f64,
    /// Constrained working area [R_x, R_y], mm.
    pub working_area_mm: [f64; 2],
    /// Largest working area [R_x, R_y], mm.
    pub max_working_area_mm: [f64; 2],
    /// Working-volume height R_z, mm.
    pub working_height_mm: f64,
    /// Pitch strokes [P_x, P_y], mm.
    pub pitch_mm: [f64; 2],
    /// Base-plane depth H0, mm.
    pub base_height_mm: f64,
    /// Lowest foot z H_min, mm.
    pub min_foot_z_mm: f64,
    /// Transfer clearance h, mm.
    pub clearance_mm: f64,
    /// Vertical transfer speed v_z, mm/s.
    pub vz_mm_s: f64,
    /// Vertical speed limit, mm/s.
    pub vz_max_mm_s: f64,
    /// Horizontal speed limit, mm/s.
    pub vxy_max_mm_s: f64,
    /// Hollow-control stroke step dR, mm.
    pub stroke_step_mm: f64,
    /// Touch-down tolerance, mm.
    pub touchdown_tolerance_mm: f64,
    /// Where the base plane is.
    #[serde(skip_serializing_if = "BasePlane::is_initial")]
    pub base_plane: BasePlane,
}

impl GaitParams {
    /// The Section 7 robot and gait.
    pub fn section7() -> Self {
        match Self::from_raw(&RawGait::default(), "", "<defaults>", "gait") {
            Ok(p) => p,
            Err(e) => panic!("built-in defaults are invalid: {e}"),
        }
    }

    /// Stroke allowed by the largest working area for the crab angle, R_max (eq 4).
    pub fn max_stroke_mm(&self) -> f64 {
        geometry::stroke_of_area(self.crab_angle_rad, Vec2::from(self.max_working_area_mm))
    }

    /// Minimum return time for stroke R0 at the speed limits, eq (6).
    pub fn min_return_time_s(&self) -> f64 {
        timing::min_return_time(self.clearance_mm, self.stroke_mm, self.vz_max_mm_s, self.vxy_max_mm_s)
    }

    /// Checks a new body speed against the paper's constraints: positive, and a period
    /// T = R0 / (β v) that satisfies eq (8). Allocation-free; the error formats itself.
    pub fn check_speed(&self, speed_mm_s: f64) -> Result<(), SpeedError> {
        if !(speed_mm_s.is_finite() && speed_mm_s > 0.0) {
            return Err(SpeedError::NotPositive { speed_mm_s });
        }
        let period_s = self.stroke_mm / (self.duty_factor * speed_mm_s);
        let min_period_s = timing::min_period(self.min_return_time_s(), self.duty_factor);
        if period_s < min_period_s {
            return Err(SpeedError::BreaksEq8 {
                speed_mm_s,
                period_s,
                min_period_s,
                max_speed_mm_s: self.stroke_mm / (self.duty_factor * min_period_s),
            });
        }
        Ok(())
    }

    /// Whether the gait could walk at crab angle `deg` (degrees) with this robot and stroke:
    /// the stroke fits the working area at that angle (eq 4) and the wave gait is statically
    /// stable there (its flat-ground LSM stays above 0). Gives that LSM's minimum, mm.
    pub fn check_crab_angle(&self, deg: f64) -> Result<f64, String> {
        if !deg.is_finite() {
            return Err(format!("the crab angle must be a finite number of degrees, got {deg}"));
        }
        let alpha = geometry::normalise_angle(deg.to_radians());
        let area_stroke = geometry::stroke_of_area(alpha, Vec2::from(self.working_area_mm));
        if self.stroke_mm > area_stroke + 1e-9 {
            return Err(format!(
                "at {deg} deg the stroke {:.3} mm leaves the working area, whose stroke there is {area_stroke:.3} mm (eq 4)",
                self.stroke_mm
            ));
        }
        let (m, leg, lifting) = crate::Gait::new(Self { crab_angle_rad: alpha, ..*self }).flat_min_lsm();
        if m <= 0.0 {
            let at = if lifting { format!("fs{leg}") } else { format!("ft{leg}") };
            return Err(format!(
                "at {deg} deg the wave gait is not statically stable: its flat-ground LSM falls to {m:.1} mm (at {at}){}",
                self.stable_range_text()
            ));
        }
        Ok(m)
    }

    /// The crab angles around straight ahead (0) at which this robot walks with this stroke,
    /// degrees, found in steps of 0.1°: the stroke fits the working area (eq 4) and the flat-
    /// ground LSM of the wave gait stays above 0. `None` when 0 itself fails.
    ///
    /// The wave gait's lift-off order is fixed, so a crab angle beyond the direction of a
    /// support diagonal (atan(P_y / P_x) for a quadruped, legs 1 and 4 through the centre of
    /// gravity) puts the centre outside the three-leg support when the diagonal's third leg
    /// lifts: the margin jumps below 0 there rather than shrinking to it.
    pub fn stable_crab_range_deg(&self) -> Option<(f64, f64)> {
        let walks = |deg: f64| {
            let alpha = geometry::normalise_angle(deg.to_radians());
            self.stroke_mm <= geometry::stroke_of_area(alpha, Vec2::from(self.working_area_mm)) + 1e-9
                && crate::Gait::new(Self { crab_angle_rad: alpha, ..*self }).flat_min_lsm().0 > 0.0
        };
        if !walks(0.0) {
            return None;
        }
        let edge = |sign: f64| (1..=900).map(|k| sign * f64::from(k) / 10.0).take_while(|d| walks(*d)).last();
        Some((edge(-1.0).unwrap_or(0.0), edge(1.0).unwrap_or(0.0)))
    }

    /// "; stable from A to B deg" for a refusal, or nothing when no range is found.
    fn stable_range_text(&self) -> String {
        match self.stable_crab_range_deg() {
            Some((lo, hi)) => format!("; this robot walks from {lo:.1} to {hi:.1} deg"),
            None => String::new(),
        }
    }

    /// Half the number of legs, n.
    pub fn half_legs(&self) -> usize {
        self.legs / 2
    }

    /// Parses a standalone parameter file holding a `[gait]` table.
    pub fn from_toml_str(src: &str, file: &str) -> Result<Self, ConfigErrors> {
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct Doc {
            #[serde(default)]
            gait: RawGait,
        }
        let doc: Doc = toml::from_str(src).map_err(|e| ConfigErrors::from_toml(&e, src, file))?;
        Self::from_raw(&doc.gait, src, file, "gait")
    }

    /// Validates a raw table; `src` and `file` locate errors, `table` prefixes key names.
    pub fn from_raw(raw: &RawGait, src: &str, file: &str, table: &str) -> Result<Self, ConfigErrors> {
        let mut v = Validator { src, file, table, errors: Vec::new() };
        let legs_raw = v.get(&raw.legs, "legs", 4);
        let legs = if legs_raw < 4 || legs_raw % 2 != 0 || legs_raw as usize > MAX_LEGS {
            v.fail(&raw.legs, "legs", format!("must be an even number from 4 to {MAX_LEGS}, got {legs_raw}"));
            4
        } else {
            legs_raw as usize
        };
        let n = legs / 2;
        let beta = v.get(&raw.duty_factor, "duty-factor", 0.77);
        let beta_min = 3.0 / (2.0 * n as f64);
        if !(beta.is_finite() && beta > beta_min && beta < 1.0) {
            v.fail(
                &raw.duty_factor,
                "duty-factor",
                format!(
                    "must be above {beta_min} and below 1 for {legs} legs (static stability of the wave gait with a straight extra-transfer), got {beta}"
                ),
            );
        }
        let alpha_deg = v.get(&raw.crab_angle_deg, "crab-angle-deg", 0.0);
        v.finite(&raw.crab_angle_deg, "crab-angle-deg", alpha_deg);
        let alpha = alpha_deg.to_radians();
        let v0 = v.positive(&raw.speed_mm_s, "speed-mm-s", 9.0);
        let area = v.positive_pair(&raw.working_area_mm, "working-area-mm", [500.0, 200.0]);
        let max_area = v.positive_pair(&raw.max_working_area_mm, "max-working-area-mm", [600.0, 300.0]);
        if max_area[0] < area[0] || max_area[1] < area[1] {
            v.fail(
                &raw.max_working_area_mm,
                "max-working-area-mm",
                format!("must contain the working area {area:?}, got {max_area:?}"),
            );
        }
        let rz = v.positive(&raw.working_height_mm, "working-height-mm", 314.0);
        let pitch = v.positive_pair(&raw.pitch_mm, "pitch-mm", [700.0, 100.0]);
        let h0 = v.positive(&raw.base_height_mm, "base-height-mm", 400.0);
        let h_min = v.get(&raw.min_foot_z_mm, "min-foot-z-mm", -491.0);
        v.finite(&raw.min_foot_z_mm, "min-foot-z-mm", h_min);
        if h_min.is_finite() && h0.is_finite() && hollow::max_descent(h_min, h0) <= 0.0 {
            v.fail(
                &raw.min_foot_z_mm,
                "min-foot-z-mm",
                format!("must lie below the base plane at -{h0} mm (eq 21: h_e,max > 0), got {h_min}"),
            );
        }
        let clearance = v.positive(&raw.clearance_mm, "clearance-mm", 50.0);
        if h_min.is_finite() && rz.is_finite() && -h0 + clearance > h_min + rz {
            v.fail(
                &raw.clearance_mm,
                "clearance-mm",
                format!(
                    "lifts the foot to {} mm, above the working volume's top at {} mm",
                    -h0 + clearance,
                    h_min + rz
                ),
            );
        }
        let vz = v.positive(&raw.vz_mm_s, "vz-mm-s", 35.0);
        let vz_max = v.positive(&raw.vz_max_mm_s, "vz-max-mm-s", 50.0);
        if vz > vz_max {
            v.fail(&raw.vz_mm_s, "vz-mm-s", format!("exceeds vz-max-mm-s ({vz_max}), got {vz}"));
        }
        let vxy_max = v.positive(&raw.vxy_max_mm_s, "vxy-max-mm-s", 100.0);
        let d_r = v.positive(&raw.stroke_step_mm, "stroke-step-mm", 4.0);
        let tol = v.positive(&raw.touchdown_tolerance_mm, "touchdown-tolerance-mm", 0.001);

        let area_stroke = geometry::stroke_of_area(alpha, Vec2::from(area));
        let r_max = geometry::stroke_of_area(alpha, Vec2::from(max_area));
        let r0 = match raw.stroke_mm {
            Some(_) => v.positive(&raw.stroke_mm, "stroke-mm", area_stroke),
            None => area_stroke,
        };
        if r0.is_finite() && r_max.is_finite() && r0 > r_max + 1e-9 {
            v.fail(
                &raw.stroke_mm,
                "stroke-mm",
                format!(
                    "exceeds R_max = {r_max:.3} mm of the largest working area at this crab angle (eq 4), got {r0}"
                ),
            );
        } else if r0.is_finite() && r0 > area_stroke + 1e-9 {
            v.fail(
                &raw.stroke_mm,
                "stroke-mm",
                format!(
                    "leaves the working area: its stroke at this crab angle is {area_stroke:.3} mm (eq 4), got {r0}"
                ),
            );
        }
        let period = r0 / (beta * v0);
        let t_r_min = timing::min_return_time(clearance, r0, vz_max, vxy_max);
        let t_min = timing::min_period(t_r_min, beta);
        if v.errors.is_empty() && period < t_min {
            // Point at the key the user wrote among those that set the period.
            let (span, key) = if raw.speed_mm_s.is_some() || (raw.duty_factor.is_none() && raw.stroke_mm.is_none()) {
                (&raw.speed_mm_s, "speed-mm-s")
            } else if raw.duty_factor.is_some() {
                (&raw.duty_factor, "duty-factor")
            } else {
                (&raw.stroke_mm, "stroke-mm")
            };
            v.fail(
                span,
                key,
                format!(
                    "gives a period T0 = R0/(beta v0) = {period:.3} s, below the eq 8 bound of {t_min:.3} s (at most {:.3} mm/s)",
                    r0 / (beta * t_min)
                ),
            );
        }
        if v.errors.is_empty() {
            let bounds = control::stroke_bounds(r0, period, beta, t_r_min, r_max);
            if !control::stroke_allowed(r0, bounds) {
                v.fail(
                    &raw.stroke_mm,
                    "stroke-mm",
                    format!("breaks eq 12: must lie in [{:.3}, {:.3}] mm", bounds.0, bounds.1),
                );
            }
        }
        if !v.errors.is_empty() {
            return Err(ConfigErrors(v.errors));
        }
        let params = Self {
            legs,
            duty_factor: beta,
            crab_angle_rad: geometry::normalise_angle(alpha),
            speed_mm_s: v0,
            stroke_mm: r0,
            period_s: period,
            working_area_mm: area,
            max_working_area_mm: max_area,
            working_height_mm: rz,
            pitch_mm: pitch,
            base_height_mm: h0,
            min_foot_z_mm: h_min,
            clearance_mm: clearance,
            vz_mm_s: vz,
            vz_max_mm_s: vz_max,
            vxy_max_mm_s: vxy_max,
            stroke_step_mm: d_r,
            touchdown_tolerance_mm: tol,
            base_plane: raw.base_plane.as_ref().map_or(BasePlane::Initial, |b| *b.get_ref()),
        };
        let (m, leg, lifting) = crate::Gait::new(params).flat_min_lsm();
        if m <= 0.0 {
            let key = if raw.crab_angle_deg.is_some() { "crab-angle-deg" } else { "duty-factor" };
            let span = if raw.crab_angle_deg.is_some() { &raw.crab_angle_deg } else { &raw.duty_factor };
            let at = if lifting { format!("fs{leg}") } else { format!("ft{leg}") };
            v.fail(
                span,
                key,
                format!(
                    "the wave gait is not statically stable: on flat ground its longitudinal stability margin falls to {m:.3} mm (at {at}); raise duty-factor or reduce the crab angle{}",
                    if raw.crab_angle_deg.is_some() {
                        Self { crab_angle_rad: 0.0, ..params }.stable_range_text()
                    } else {
                        String::new()
                    }
                ),
            );
            return Err(ConfigErrors(v.errors));
        }
        Ok(params)
    }
}

/// Why a body speed was refused.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SpeedError {
    /// Not a positive finite number.
    NotPositive {
        /// The speed asked for, mm/s.
        speed_mm_s: f64,
    },
    /// The period it gives is below the bound of eq (8).
    BreaksEq8 {
        /// The speed asked for, mm/s.
        speed_mm_s: f64,
        /// The period it would give, s.
        period_s: f64,
        /// The eq (8) bound, s.
        min_period_s: f64,
        /// The fastest allowed speed, mm/s.
        max_speed_mm_s: f64,
    },
}

impl fmt::Display for SpeedError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            SpeedError::NotPositive { speed_mm_s } => {
                write!(f, "speed must be a positive finite number of mm/s, got {speed_mm_s}")
            }
            SpeedError::BreaksEq8 { speed_mm_s, period_s, min_period_s, max_speed_mm_s } => write!(
                f,
                "{speed_mm_s} mm/s gives T0 = {period_s:.3} s, below the eq 8 bound of {min_period_s:.3} s: at most {max_speed_mm_s:.3} mm/s"
            ),
        }
    }
}

pub(crate) struct Validator<'a> {
    pub(crate) src: &'a str,
    pub(crate) file: &'a str,
    pub(crate) table: &'a str,
    pub(crate) errors: Vec<ConfigError>,
}

impl Validator<'_> {
    pub(crate) fn get<T: Copy>(&mut self, v: &Option<Spanned<T>>, _key: &str, default: T) -> T {
        v.as_ref().map_or(default, |s| *s.get_ref())
    }

    pub(crate) fn fail<T>(&mut self, v: &Option<Spanned<T>>, key: &str, message: String) {
        let span = v.as_ref().map(|s| s.span());
        let full = if self.table.is_empty() { key.to_owned() } else { format!("{}.{key}", self.table) };
        let message = if span.is_none() { format!("{message} (from the default; set it explicitly)") } else { message };
        self.errors.push(wavecrab_diag::at(self.src, self.file, span, &full, message));
    }

    fn finite(&mut self, v: &Option<Spanned<f64>>, key: &str, x: f64) {
        if !x.is_finite() {
            self.fail(v, key, format!("must be a finite number, got {x}"));
        }
    }

    fn positive(&mut self, v: &Option<Spanned<f64>>, key: &str, default: f64) -> f64 {
        let x = self.get(v, key, default);
        if !(x.is_finite() && x > 0.0) {
            self.fail(v, key, format!("must be a positive finite number, got {x}"));
        }
        x
    }

    fn positive_pair(&mut self, v: &Option<Spanned<[f64; 2]>>, key: &str, default: [f64; 2]) -> [f64; 2] {
        let x = self.get(v, key, default);
        if !x.iter().all(|c| c.is_finite() && *c > 0.0) {
            self.fail(v, key, format!("must be two positive finite numbers, got {x:?}"));
        }
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_section7() {
        let p = GaitParams::section7();
        assert_eq!(p.legs, 4);
        assert_eq!(p.stroke_mm, 500.0);
        // decision: period (docs/decisions.md): T0 = R0 / (beta v0) exactly.
        assert!((p.period_s - 72.150072).abs() < 1e-6);
        assert_eq!(p.max_stroke_mm(), 600.0);
    }

    #[test]
    fn each_problem_names_line_and_key() {
        let src = "[gait]\nduty-factor = 0.7\nstroke-mm = 700.0\nclearance-mm = nan\n";
        let e = GaitParams::from_toml_str(src, "bad.toml").unwrap_err();
        let text = e.to_string();
        assert!(text.contains("bad.toml:2:15: gait.duty-factor"), "{text}");
        assert!(text.contains("bad.toml:3:13: gait.stroke-mm: exceeds R_max"), "{text}");
        assert!(text.contains("bad.toml:4:16: gait.clearance-mm"), "{text}");
        assert_eq!(e.0.len(), 3);
    }

    #[test]
    fn too_fast_for_eq8() {
        let src = "[gait]\nspeed-mm-s = 40.0\n";
        let e = GaitParams::from_toml_str(src, "f.toml").unwrap_err();
        assert!(e.to_string().contains("f.toml:2:14: gait.speed-mm-s: gives a period"), "{e}");
    }

    #[test]
    fn unknown_and_mistyped_keys() {
        let e = GaitParams::from_toml_str("[gait]\nduty = 0.8\n", "u.toml").unwrap_err();
        assert!(e.to_string().starts_with("u.toml:2:1: gait.duty"), "{e}");
        let e = GaitParams::from_toml_str("[gait]\nlegs = \"four\"\n", "t.toml").unwrap_err();
        assert!(e.to_string().starts_with("t.toml:2:8:"), "{e}");
    }

    #[test]
    fn a_crab_angle_asked_for_while_running_is_checked_as_the_file_is() {
        let p = GaitParams::section7();
        let m = p.check_crab_angle(0.0).unwrap();
        assert!((m - crate::Gait::new(p).flat_min_lsm().0).abs() < 1e-9);
        // Where the file would be refused, the command is, for the same reason.
        let file =
            GaitParams::from_toml_str("[gait]\nstroke-mm = 450.0\ncrab-angle-deg = -24.0\n", "c.toml").unwrap_err();
        let p450 = GaitParams::from_toml_str("[gait]\nstroke-mm = 450.0\n", "c.toml").unwrap();
        let e = p450.check_crab_angle(-24.0).unwrap_err();
        assert!(e.contains("not statically stable") && file.to_string().contains("not statically stable"), "{e}");
        assert!(p.check_crab_angle(f64::NAN).unwrap_err().contains("finite"));
    }

    #[test]
    fn the_paper_robot_crabs_only_up_to_its_support_diagonal() {
        // P = [700, 100]: legs 1 and 4 lie on a line through the centre at atan(100/700) =
        // 8.13 deg. Up to there the Section 7 margin holds; beyond it the gait tips.
        let p = GaitParams::section7();
        let (lo, hi) = p.stable_crab_range_deg().unwrap();
        let diagonal = (100.0f64 / 700.0).atan().to_degrees();
        assert!((hi - diagonal).abs() < 0.1 && (lo + diagonal).abs() < 0.1, "{lo} {hi} vs {diagonal}");
        assert!(p.check_crab_angle(8.0).is_ok());
        let e = p.check_crab_angle(20.0).unwrap_err();
        assert!(e.contains("walks from -8.1 to 8.1 deg"), "{e}");
        // The whole refusal fits a command reply.
        assert!(format!("crab angle refused: {e}").len() <= 192, "{e}");
        // A wider robot crabs further: its diagonal is at atan(500/700) = 35.5 deg.
        let wide =
            GaitParams::from_toml_str("[gait]\npitch-mm = [700.0, 500.0]\nstroke-mm = 300.0\n", "w.toml").unwrap();
        let (_, hi) = wide.stable_crab_range_deg().unwrap();
        assert!(hi > 30.0, "{hi}");
        assert!(wide.check_crab_angle(30.0).is_ok());
    }

    #[test]
    fn an_unstable_crab_angle_is_refused() {
        let e = GaitParams::from_toml_str("[gait]\nstroke-mm = 450.0\ncrab-angle-deg = -24.0\n", "c.toml").unwrap_err();
        assert!(
            e.to_string().contains("c.toml:3:18: gait.crab-angle-deg: the wave gait is not statically stable"),
            "{e}"
        );
        let p = GaitParams::from_toml_str(
            "[gait]\nduty-factor = 0.9\nspeed-mm-s = 7.0\npitch-mm = [700.0, 700.0]\ncrab-angle-deg = -10.0\n",
            "c.toml",
        )
        .unwrap();
        assert!(crate::Gait::new(p).flat_min_lsm().0 > 0.0);
    }

    #[test]
    fn section7_flat_margin_by_hand() {
        let (m, leg, lifting) = crate::Gait::new(GaitParams::section7()).flat_min_lsm();
        assert!((m - 500.0 * 0.02 / 0.77).abs() < 1e-9);
        assert_eq!((leg, lifting), (4, true));
    }

    #[test]
    fn speed_changes_are_checked_against_eq8() {
        let p = GaitParams::section7();
        assert!(p.check_speed(9.0).is_ok());
        let e = p.check_speed(50.0).unwrap_err();
        // t_r,min = 2*50/50 + 500/100 = 7 s; bound 7 / 0.23 = 30.435 s; at most 500/(0.77*30.435).
        assert!(e.to_string().contains("below the eq 8 bound of 30.435 s: at most 21.336 mm/s"), "{e}");
        assert!(matches!(p.check_speed(f64::NAN), Err(SpeedError::NotPositive { .. })));
    }

    #[test]
    fn hexapod_allows_lower_duty_factor() {
        let p = GaitParams::from_toml_str("[gait]\nlegs = 6\nduty-factor = 0.6\n", "h.toml").unwrap();
        assert_eq!(p.half_legs(), 3);
        assert!(GaitParams::from_toml_str("[gait]\nlegs = 6\nduty-factor = 0.5\n", "h.toml").is_err());
    }
}
