//! The `[terrain]` primitives of a scenario file, read into a [`Ground`] with every error at
//! its file, line and key (and, for a height map, the CSV file's line and column).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;
use toml::Spanned;

use crate::ground::{heading, Feature, Ground};
use crate::scenario::{Errs, RawTerrain};

/// Most nodes a height map or random field may have (a 1 km square at 1 m).
const MAX_NODES: usize = 1_000_000;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub(crate) struct RawStairs {
    rise_mm: Spanned<f64>,
    depth_mm: Spanned<f64>,
    steps: Spanned<i64>,
    start_mm: Option<Spanned<f64>>,
    direction_deg: Option<Spanned<f64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub(crate) struct RawRamp {
    slope_deg: Spanned<f64>,
    length_mm: Spanned<f64>,
    start_mm: Option<Spanned<f64>>,
    direction_deg: Option<Spanned<f64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub(crate) struct RawBox {
    centre_mm: Spanned<[f64; 2]>,
    size_mm: Spanned<[f64; 2]>,
    height_mm: Spanned<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub(crate) struct RawHole {
    centre_mm: Spanned<[f64; 2]>,
    size_mm: Spanned<[f64; 2]>,
    depth_mm: Spanned<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub(crate) struct RawHeightMap {
    file: Spanned<String>,
    cell_mm: Spanned<f64>,
    origin_mm: Option<Spanned<[f64; 2]>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub(crate) struct RawRandomField {
    seed: Spanned<i64>,
    cell_mm: Spanned<f64>,
    amplitude_mm: Spanned<f64>,
    origin_mm: Spanned<[f64; 2]>,
    size_mm: Spanned<[f64; 2]>,
}

impl Errs<'_> {
    fn finite(&mut self, v: &Spanned<f64>, key: &str) -> f64 {
        let x = *v.get_ref();
        if !x.is_finite() {
            self.push(v.span(), key, format!("must be a finite number, got {x}"));
        }
        x
    }

    fn pos(&mut self, v: &Spanned<f64>, key: &str) -> f64 {
        self.positive(&Some(v.clone()), key, 1.0)
    }

    fn pair(&mut self, v: &Spanned<[f64; 2]>, key: &str, positive: bool) -> [f64; 2] {
        let p = *v.get_ref();
        if !p.iter().all(|c| c.is_finite() && (!positive || *c > 0.0)) {
            let what = if positive { "two positive finite numbers" } else { "two finite numbers" };
            self.push(v.span(), key, format!("must be {what} [x, y], got {p:?}"));
        }
        p
    }

    fn direction(&mut self, v: &Option<Spanned<f64>>, key: &str) -> [f64; 2] {
        match v {
            Some(d) => heading(self.finite(d, key)),
            None => heading(0.0),
        }
    }
}

/// The world-frame ground the `[terrain]` table declares. `cells` says whether the Section 7
/// foothold model (`[[terrain.cell]]`, `[terrain.random]`) is also declared: the two models
/// do not combine, so that is an error at the first primitive.
pub(crate) fn ground(
    raw: &RawTerrain,
    e: &mut Errs<'_>,
    cells: Option<core::ops::Range<usize>>,
    spans: &mut Vec<(core::ops::Range<usize>, &'static str)>,
) -> Ground {
    let mut g = Ground::default();
    for s in &raw.stairs {
        let rise = e.finite(&s.rise_mm, "terrain.stairs.rise-mm");
        let depth = e.pos(&s.depth_mm, "terrain.stairs.depth-mm");
        let steps = *s.steps.get_ref();
        if !(1..=100_000).contains(&steps) {
            e.push(s.steps.span(), "terrain.stairs.steps", format!("must be from 1 to 100000, got {steps}"));
        }
        let start = s.start_mm.as_ref().map_or(0.0, |v| e.finite(v, "terrain.stairs.start-mm"));
        let dir = e.direction(&s.direction_deg, "terrain.stairs.direction-deg");
        spans.push((s.rise_mm.span(), "terrain.stairs"));
        g.features.push(Feature::Stairs {
            dir,
            start_mm: start,
            rise_mm: rise,
            depth_mm: depth,
            steps: steps.clamp(1, 100_000) as u32,
        });
    }
    for r in &raw.ramp {
        let slope = e.finite(&r.slope_deg, "terrain.ramp.slope-deg");
        if slope.abs() >= 60.0 {
            e.push(r.slope_deg.span(), "terrain.ramp.slope-deg", format!("must be within ±60°, got {slope}"));
        }
        let length = e.pos(&r.length_mm, "terrain.ramp.length-mm");
        let start = r.start_mm.as_ref().map_or(0.0, |v| e.finite(v, "terrain.ramp.start-mm"));
        let dir = e.direction(&r.direction_deg, "terrain.ramp.direction-deg");
        spans.push((r.slope_deg.span(), "terrain.ramp"));
        g.features.push(Feature::Ramp { dir, start_mm: start, slope_rad: slope.to_radians(), length_mm: length });
    }
    for b in &raw.boxes {
        let centre = e.pair(&b.centre_mm, "terrain.box.centre-mm", false);
        let size = e.pair(&b.size_mm, "terrain.box.size-mm", true);
        let h = e.pos(&b.height_mm, "terrain.box.height-mm");
        spans.push((b.centre_mm.span(), "terrain.box"));
        g.features.push(Feature::Block { centre_mm: centre, half_mm: [size[0] / 2.0, size[1] / 2.0], height_mm: h });
    }
    for b in &raw.hole {
        let centre = e.pair(&b.centre_mm, "terrain.hole.centre-mm", false);
        let size = e.pair(&b.size_mm, "terrain.hole.size-mm", true);
        let d = e.pos(&b.depth_mm, "terrain.hole.depth-mm");
        spans.push((b.centre_mm.span(), "terrain.hole"));
        g.features.push(Feature::Block { centre_mm: centre, half_mm: [size[0] / 2.0, size[1] / 2.0], height_mm: -d });
    }
    for m in &raw.height_map {
        let cell = e.pos(&m.cell_mm, "terrain.height-map.cell-mm");
        let origin = m.origin_mm.as_ref().map_or([0.0; 2], |o| e.pair(o, "terrain.height-map.origin-mm", false));
        match read_csv(e.file, m.file.get_ref()) {
            Ok((nx, ny, z_mm)) => {
                spans.push((m.file.span(), "terrain.height-map"));
                g.features.push(Feature::Grid { origin_mm: origin, cell_mm: cell, nx, ny, z_mm })
            }
            Err(why) => e.push(m.file.span(), "terrain.height-map.file", why),
        }
    }
    for f in &raw.random_field {
        let cell = e.pos(&f.cell_mm, "terrain.random-field.cell-mm");
        let amp = e.non_negative(&f.amplitude_mm, "terrain.random-field.amplitude-mm");
        let origin = e.pair(&f.origin_mm, "terrain.random-field.origin-mm", false);
        let size = e.pair(&f.size_mm, "terrain.random-field.size-mm", true);
        let seed = *f.seed.get_ref();
        if seed < 0 {
            e.push(f.seed.span(), "terrain.random-field.seed", format!("must be zero or positive, got {seed}"));
        }
        let nx = (size[0] / cell).ceil() as usize + 1;
        let ny = (size[1] / cell).ceil() as usize + 1;
        if nx.saturating_mul(ny) > MAX_NODES {
            e.push(f.size_mm.span(), "terrain.random-field.size-mm", format!("makes more than {MAX_NODES} nodes"));
            continue;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed.max(0) as u64);
        let z_mm = (0..nx * ny).map(|_| if amp > 0.0 { rng.gen_range(-amp..=amp) } else { 0.0 }).collect();
        spans.push((f.origin_mm.span(), "terrain.random-field"));
        g.features.push(Feature::Grid { origin_mm: origin, cell_mm: cell, nx, ny, z_mm });
    }
    if let (Some(span), true) = (cells, g.is_declared()) {
        e.push(
            span,
            "terrain",
            "foothold cells (terrain.cell, terrain.random: the Section 7 model) cannot be combined with \
             world-frame primitives (stairs, ramp, box, hole, height-map, random-field)"
                .into(),
        );
    }
    g
}

/// Reads a height map: one row of comma-separated heights (mm) per line, row j at
/// y = origin + j cell, column i at x = origin + i cell; `#` starts a comment line. The path
/// is relative to the scenario file.
fn read_csv(scenario: &str, path: &str) -> Result<(usize, usize, Vec<f64>), String> {
    let full = std::path::Path::new(scenario).parent().unwrap_or(std::path::Path::new(".")).join(path);
    let shown = full.display();
    let mut rd = csv::ReaderBuilder::new()
        .has_headers(false)
        .comment(Some(b'#'))
        .trim(csv::Trim::All)
        .from_path(&full)
        .map_err(|e| format!("cannot read the height map {shown}: {e}"))?;
    let (mut nx, mut ny, mut z) = (0usize, 0usize, Vec::new());
    for rec in rd.records() {
        let rec = rec.map_err(|e| format!("{shown}: {e}"))?;
        let line = rec.position().map_or(0, |p| p.line());
        if ny == 0 {
            nx = rec.len();
        }
        for (col, field) in rec.iter().enumerate() {
            let v: f64 =
                field.parse().ok().filter(|v: &f64| v.is_finite()).ok_or_else(|| {
                    format!("{shown}:{line}: column {}: `{field}` is not a finite height in mm", col + 1)
                })?;
            z.push(v);
        }
        ny += 1;
        if z.len() > MAX_NODES {
            return Err(format!("{shown}: more than {MAX_NODES} heights"));
        }
    }
    if nx < 2 || ny < 2 {
        return Err(format!("{shown}: a height map needs at least 2 rows of 2 heights, got {ny} of {nx}"));
    }
    Ok((nx, ny, z))
}
