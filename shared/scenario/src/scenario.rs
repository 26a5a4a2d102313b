//! Scenario files: gait parameters, terrain, plant limits and run length in one TOML file.
//!
//! ```toml
//! name = "o-type"
//! [gait]            # wavecrab_gait::RawGait; every key optional
//! duty-factor = 0.77
//! [sim]
//! cycles = 3        # default 3
//! tick-hz = 1000    # default 1000
//! [plant]
//! vxy-max-mm-s = 100   # per horizontal axis; default: the gait's vxy-max-mm-s
//! vz-max-mm-s = 50     # default: the gait's vz-max-mm-s
//! accel-max-mm-s2 = 500  # per-axis acceleration limit; default: none
//! [plant.sensor]       # the fake backend's sensors (wavecrab_gait::sensor); default: ideal
//! foot = "compliant"   # or "rigid" (default)
//! compliance-mm = 0.5  # the load reading rises over the last 0.5 mm above the ground
//! position-quantum-mm = 0.005
//! load-noise-n = 5
//! feedback-delay-samples = 1
//! feedback-every-ticks = 2
//! edge-timestamp = false
//! [terrain]
//! cell-mm = 120        # side of a foothold cell
//! [[terrain.cell]]
//! leg = 4
//! height-mm = -30      # a hole 30 mm deep; positive heights are protrusions
//! cycles = [1, 2]      # footholds reached in these cycles; every cycle when absent
//! [terrain.random]     # optional seeded random O-type terrain on top
//! seed = 7
//! probability = 0.3
//! hole-max-mm = 40
//! protrusion-max-mm = 30
//! ```

use serde::Deserialize;
use toml::Spanned;
use wavecrab_diag::ConfigErrors;
use wavecrab_gait::sensor::RawSensor;
use wavecrab_gait::{GaitParams, RawGait, SensorModel};

use crate::terrain::{Terrain, MAX_FOOTHOLDS};
use crate::PlantLimits;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct RawScenario {
    name: Option<String>,
    description: Option<String>,
    #[serde(default)]
    gait: RawGait,
    #[serde(default)]
    sim: RawSim,
    #[serde(default)]
    plant: RawPlant,
    #[serde(default)]
    terrain: RawTerrain,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct RawSim {
    cycles: Option<Spanned<i64>>,
    tick_hz: Option<Spanned<f64>>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct RawPlant {
    vxy_max_mm_s: Option<Spanned<f64>>,
    vz_max_mm_s: Option<Spanned<f64>>,
    accel_max_mm_s2: Option<Spanned<f64>>,
    #[serde(default)]
    sensor: RawSensor,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub(crate) struct RawTerrain {
    pub(crate) cell_mm: Option<Spanned<f64>>,
    #[serde(default)]
    pub(crate) cell: Vec<RawCell>,
    pub(crate) random: Option<RawRandom>,
    #[serde(default)]
    pub(crate) stairs: Vec<crate::ground_parse::RawStairs>,
    #[serde(default)]
    pub(crate) ramp: Vec<crate::ground_parse::RawRamp>,
    #[serde(default, rename = "box")]
    pub(crate) boxes: Vec<crate::ground_parse::RawBox>,
    #[serde(default)]
    pub(crate) hole: Vec<crate::ground_parse::RawHole>,
    #[serde(default)]
    pub(crate) height_map: Vec<crate::ground_parse::RawHeightMap>,
    #[serde(default)]
    pub(crate) random_field: Vec<crate::ground_parse::RawRandomField>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub(crate) struct RawCell {
    leg: Spanned<i64>,
    height_mm: Spanned<f64>,
    cycles: Option<Spanned<Vec<i64>>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub(crate) struct RawRandom {
    seed: Spanned<i64>,
    probability: Spanned<f64>,
    hole_max_mm: Spanned<f64>,
    protrusion_max_mm: Spanned<f64>,
}

/// A validated scenario.
#[derive(Debug, Clone)]
pub struct Scenario {
    /// Name (the file stem when the file gives none).
    pub name: String,
    /// Free text.
    pub description: String,
    /// Gait parameters.
    pub params: GaitParams,
    /// Cycles to run.
    pub cycles: u32,
    /// Default tick rate, Hz.
    pub tick_hz: f64,
    /// Simulated leg limits.
    pub limits: PlantLimits,
    /// The simulated robot's sensors (the stack's fake backend; the offline simulator's
    /// contacts are exact).
    pub sensor: SensorModel,
    /// Terrain.
    pub terrain: Terrain,
}

/// Default foothold cell side, mm: larger than the forward drift of a foot in its placement
/// and extra-transfer, so a foot that aims at a cell stays in it.
pub const DEFAULT_CELL_MM: f64 = 120.0;

impl Scenario {
    /// Reads, parses and validates a scenario file; the error text names the file (and line
    /// and key) and is meant for the user as is.
    pub fn load(path: &std::path::Path) -> Result<Self, String> {
        let src =
            std::fs::read_to_string(path).map_err(|e| format!("{}: cannot read the scenario: {e}", path.display()))?;
        Self::from_toml_str(&src, &path.display().to_string()).map_err(|e| e.to_string())
    }

    /// Parses and validates a scenario; `file` names it in errors and gives the default name.
    pub fn from_toml_str(src: &str, file: &str) -> Result<Self, ConfigErrors> {
        // Every misspelt key at once, each with its table (serde would stop at the first).
        use wavecrab_diag::keys::{check_keys, fields_of};
        check_keys(
            src,
            file,
            &[
                ("", fields_of::<RawScenario>()),
                ("gait", fields_of::<RawGait>()),
                ("sim", fields_of::<RawSim>()),
                ("plant", fields_of::<RawPlant>()),
                ("plant.sensor", fields_of::<RawSensor>()),
                ("terrain", fields_of::<RawTerrain>()),
                ("terrain.cell", fields_of::<RawCell>()),
                ("terrain.random", fields_of::<RawRandom>()),
                ("terrain.stairs", fields_of::<crate::ground_parse::RawStairs>()),
                ("terrain.ramp", fields_of::<crate::ground_parse::RawRamp>()),
                ("terrain.box", fields_of::<crate::ground_parse::RawBox>()),
                ("terrain.hole", fields_of::<crate::ground_parse::RawHole>()),
                ("terrain.height-map", fields_of::<crate::ground_parse::RawHeightMap>()),
                ("terrain.random-field", fields_of::<crate::ground_parse::RawRandomField>()),
            ],
        )?;
        let raw: RawScenario = toml::from_str(src).map_err(|e| ConfigErrors::from_toml(&e, src, file))?;
        let params = GaitParams::from_raw(&raw.gait, src, file, "gait");
        let mut e = Errs { src, file, list: Vec::new() };
        let cycles = match &raw.sim.cycles {
            Some(c) if !(1..=(MAX_FOOTHOLDS as i64 - 2)).contains(c.get_ref()) => {
                e.push(c.span(), "sim.cycles", format!("must be from 1 to {}, got {}", MAX_FOOTHOLDS - 2, c.get_ref()));
                3
            }
            Some(c) => *c.get_ref() as u32,
            None => 3,
        };
        let tick_hz = match &raw.sim.tick_hz {
            Some(t) if !(t.get_ref().is_finite() && (10.0..=100_000.0).contains(t.get_ref())) => {
                e.push(t.span(), "sim.tick-hz", format!("must be from 10 to 100000 Hz, got {}", t.get_ref()));
                1000.0
            }
            Some(t) => *t.get_ref(),
            None => 1000.0,
        };
        let defaults = params.as_ref().map(|p| (p.vxy_max_mm_s, p.vz_max_mm_s)).unwrap_or((100.0, 50.0));
        let limits = PlantLimits {
            vxy_max_mm_s: e.positive(&raw.plant.vxy_max_mm_s, "plant.vxy-max-mm-s", defaults.0),
            vz_max_mm_s: e.positive(&raw.plant.vz_max_mm_s, "plant.vz-max-mm-s", defaults.1),
            accel_max_mm_s2: raw
                .plant
                .accel_max_mm_s2
                .as_ref()
                .map(|_| e.positive(&raw.plant.accel_max_mm_s2, "plant.accel-max-mm-s2", 1.0)),
        };
        let sensor = match SensorModel::from_raw(&raw.plant.sensor, src, file, "plant.sensor", true) {
            Ok(s) => s,
            Err(se) => {
                e.list.extend(se.0);
                SensorModel::IDEAL
            }
        };
        let cell_mm = e.positive(&raw.terrain.cell_mm, "terrain.cell-mm", DEFAULT_CELL_MM);
        let legs = params.as_ref().map(|p| p.legs).unwrap_or(4);
        let mut terrain = Terrain::flat(cell_mm);
        if let Some(r) = &raw.terrain.random {
            let p = *r.probability.get_ref();
            if !(0.0..=1.0).contains(&p) {
                e.push(r.probability.span(), "terrain.random.probability", format!("must be from 0 to 1, got {p}"));
            }
            let hole = e.non_negative(&r.hole_max_mm, "terrain.random.hole-max-mm");
            let prot = e.non_negative(&r.protrusion_max_mm, "terrain.random.protrusion-max-mm");
            let seed = *r.seed.get_ref();
            if seed < 0 {
                e.push(r.seed.span(), "terrain.random.seed", format!("must be zero or positive, got {seed}"));
            }
            if e.list.is_empty() {
                terrain.add_random(legs, seed as u64, p, hole, prot);
            }
        }
        for cell in &raw.terrain.cell {
            let leg = *cell.leg.get_ref();
            if leg < 1 || leg as usize > legs {
                e.push(cell.leg.span(), "terrain.cell.leg", format!("must be a leg from 1 to {legs}, got {leg}"));
                continue;
            }
            let h = *cell.height_mm.get_ref();
            if !h.is_finite() {
                e.push(cell.height_mm.span(), "terrain.cell.height-mm", format!("must be a finite number, got {h}"));
                continue;
            }
            let ks: Option<Vec<usize>> = match &cell.cycles {
                Some(c) => {
                    let bad: Vec<i64> =
                        c.get_ref().iter().copied().filter(|k| *k < 1 || *k as usize >= MAX_FOOTHOLDS).collect();
                    if !bad.is_empty() {
                        e.push(
                            c.span(),
                            "terrain.cell.cycles",
                            format!("cycles must be from 1 to {}, got {bad:?}", MAX_FOOTHOLDS - 1),
                        );
                        continue;
                    }
                    Some(c.get_ref().iter().map(|k| *k as usize).collect())
                }
                None => None,
            };
            terrain.set(leg as usize - 1, ks.as_deref(), h);
        }
        let cells_declared = raw
            .terrain
            .cell
            .first()
            .map(|c| c.leg.span())
            .or_else(|| raw.terrain.random.as_ref().map(|r| r.seed.span()));
        let mut spans = Vec::new();
        terrain.ground = crate::ground_parse::ground(&raw.terrain, &mut e, cells_declared, &mut spans);
        if let Ok(p) = &params {
            // The robot starts standing on z = 0: no primitive may lift or lower a starting
            // foothold.
            let pose = wavecrab_gait::engine::initial_pose(*p);
            for (i, foot) in pose.iter().enumerate().take(p.legs) {
                if (foot.z + p.base_height_mm).abs() > 1e-9 {
                    continue; // in the air at the start
                }
                for (f, (span, table)) in terrain.ground.features.iter().zip(&spans) {
                    let h = f.height_mm(foot.x, foot.y);
                    if h.abs() > 1e-9 {
                        e.push(
                            span.clone(),
                            table,
                            format!(
                                "puts the ground under leg {}'s starting foothold ({:.1}, {:.1}) mm at {h:.3} mm; \
                                 the robot starts standing on z = 0, so the terrain must be flat there",
                                i + 1,
                                foot.x,
                                foot.y
                            ),
                        );
                    }
                }
            }
        }
        let params = match params {
            Ok(p) if e.list.is_empty() => p,
            Ok(_) => return Err(ConfigErrors(e.list)),
            Err(mut pe) => {
                pe.0.extend(e.list);
                return Err(pe);
            }
        };
        let stem = std::path::Path::new(file).file_stem().and_then(|s| s.to_str()).unwrap_or("scenario");
        Ok(Self {
            name: raw.name.unwrap_or_else(|| stem.to_owned()),
            description: raw.description.unwrap_or_default(),
            params,
            cycles,
            tick_hz,
            limits,
            sensor,
            terrain,
        })
    }
}

pub(crate) struct Errs<'a> {
    pub(crate) src: &'a str,
    pub(crate) file: &'a str,
    pub(crate) list: Vec<wavecrab_diag::ConfigError>,
}

impl Errs<'_> {
    pub(crate) fn push(&mut self, span: core::ops::Range<usize>, key: &str, message: String) {
        self.list.push(wavecrab_diag::at(self.src, self.file, Some(span), key, message));
    }

    pub(crate) fn positive(&mut self, v: &Option<Spanned<f64>>, key: &str, default: f64) -> f64 {
        match v {
            Some(x) if !(x.get_ref().is_finite() && *x.get_ref() > 0.0) => {
                self.push(x.span(), key, format!("must be a positive finite number, got {}", x.get_ref()));
                default
            }
            Some(x) => *x.get_ref(),
            None => default,
        }
    }

    pub(crate) fn non_negative(&mut self, v: &Spanned<f64>, key: &str) -> f64 {
        let x = *v.get_ref();
        if !(x.is_finite() && x >= 0.0) {
            self.push(v.span(), key, format!("must be zero or a positive finite number, got {x}"));
        }
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cells_and_defaults() {
        let s =
            Scenario::from_toml_str("[[terrain.cell]]\nleg = 2\nheight-mm = -20\ncycles = [2]\n", "x.toml").unwrap();
        assert_eq!(s.name, "x");
        assert_eq!(s.cycles, 3);
        assert_eq!(s.terrain.height(1, 2), -20.0);
        assert_eq!(s.terrain.height(1, 1), 0.0);
        assert_eq!(s.limits.vz_max_mm_s, 50.0);
    }

    #[test]
    fn bad_leg_and_gait_errors_together() {
        let src = "[gait]\nduty-factor = 0.5\n[[terrain.cell]]\nleg = 9\nheight-mm = 3\n";
        let e = Scenario::from_toml_str(src, "s.toml").unwrap_err();
        let t = e.to_string();
        assert!(t.contains("s.toml:2:15: gait.duty-factor"), "{t}");
        assert!(t.contains("s.toml:4:7: terrain.cell.leg: must be a leg from 1 to 4, got 9"), "{t}");
    }

    #[test]
    fn world_primitives_and_their_errors() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("h.csv"), "# heights\n0, 1, 2\n3, 4, 5\n").unwrap();
        let file = dir.path().join("s.toml").display().to_string();
        let src = "[[terrain.stairs]]\nstart-mm = 700\nrise-mm = 10\ndepth-mm = 50\nsteps = 3\n\
                   [[terrain.ramp]]\nstart-mm = 2000\nslope-deg = -12\nlength-mm = 100\ndirection-deg = 90\n\
                   [[terrain.hole]]\ncentre-mm = [5000, 0]\nsize-mm = [100, 100]\ndepth-mm = 30\n\
                   [[terrain.height-map]]\nfile = \"h.csv\"\ncell-mm = 10\norigin-mm = [8000, 0]\n";
        let s = Scenario::from_toml_str(src, &file).unwrap();
        let g = &s.terrain.ground;
        assert_eq!(g.features.len(), 4);
        assert_eq!(g.height_mm(760.0, 0.0), 20.0);
        assert_eq!(g.height_mm(5000.0, 0.0), 30.0 - 30.0);
        assert!((g.height_mm(8005.0, 5.0) - (30.0 + 2.0)).abs() < 1e-9, "{}", g.height_mm(8005.0, 5.0));
        // Every mistake at once, each at its line and key; a file that is not a height map
        // names its own line and column.
        std::fs::write(dir.path().join("bad.csv"), "0,1\n2,oops\n").unwrap();
        let bad = "[[terrain.stairs]]\nrise-mm = 10\ndepth-mm = 0\nsteps = 3\nstart-mm = 700\n\
                   [[terrain.box]]\ncentre-mm = [600, 50]\nsize-mm = [100, 100]\nheight-mm = 20\n\
                   [[terrain.height-map]]\nfile = \"bad.csv\"\ncell-mm = 10\n\
                   [[terrain.cell]]\nleg = 1\nheight-mm = 5\n";
        let t = Scenario::from_toml_str(bad, &file).unwrap_err().to_string();
        assert!(t.contains("s.toml:3:12: terrain.stairs.depth-mm: must be a positive finite number"), "{t}");
        assert!(
            t.contains("s.toml:11:8: terrain.height-map.file:") && t.contains("bad.csv:2: column 2: `oops`"),
            "{t}"
        );
        assert!(t.contains("s.toml:7:13: terrain.box: puts the ground under leg 1's starting foothold"), "{t}");
        assert!(t.contains("s.toml:14:7: terrain: foothold cells"), "{t}");
        let typo = Scenario::from_toml_str("[[terrain.stairs]]\nrise = 1\n", &file).unwrap_err().to_string();
        assert!(typo.contains("s.toml:2:1: terrain.stairs.rise"), "{typo}");
    }

    #[test]
    fn unknown_table() {
        let e = Scenario::from_toml_str("[terain]\n", "s.toml").unwrap_err();
        assert!(e.to_string().starts_with("s.toml:1:"), "{e}");
    }
}
