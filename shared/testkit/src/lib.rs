//! # wavecrab-testkit
//!
//! What the project's tests share: temporary folders that are removed when the test ends
//! (never a file in the source tree), paths of the repository's scenarios and examples, and
//! the check that a process refused bad input the way an operator relies on.

use std::path::{Path, PathBuf};
use std::process::Output;

pub use tempfile::TempDir;

/// A fresh temporary folder, removed with everything in it when the value is dropped.
pub fn scratch() -> TempDir {
    tempfile::Builder::new().prefix("wavecrab-test-").tempdir().expect("a temporary folder")
}

/// Writes `text` to `name` in `dir` and returns its path.
pub fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    p
}

/// A path inside the repository.
pub fn repo(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").join(rel)
}

/// One of the repository's scenarios (`scenarios/NAME.toml`).
pub fn scenario(name: &str) -> PathBuf {
    repo(&format!("scenarios/{name}.toml"))
}

/// Asserts that a start was refused as bad input: exit status 2, an error naming `at`
/// (`FILE:LINE:COL: table.key: what`), and no IPC node of `instance` opened: nothing started.
pub fn assert_refused(out: &Output, at: &str, instance: &str) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains(at), "the error should name `{at}`: {err}");
    assert!(wavecrab_messages::ipc::nodes_of(instance).is_empty(), "a refused start opened IPC nodes of `{instance}`");
}

/// Starts `bin --instance INSTANCE --scenario FILE` on a scenario file holding `text` and
/// asserts it was refused ([`assert_refused`]) with an error naming `FILE:` then `at`
/// (`LINE:COL: table.key`).
pub fn assert_scenario_refused(bin: &str, instance: &str, text: &str, at: &str) {
    let dir = scratch();
    let bad = write(dir.path(), "bad.toml", text);
    let out = std::process::Command::new(bin)
        .args(["--instance", instance, "--scenario"])
        .arg(&bad)
        .output()
        .unwrap_or_else(|e| panic!("{bin}: {e}"));
    assert_refused(&out, &format!("{}:{at}", bad.display()), instance);
}

/// What is wrong with an SVG plot's text, one line per problem: two text boxes that overlap,
/// and a box that leaves the canvas. A box is estimated from the element's position, anchor,
/// `dy`, font size and rotation, at 0.55 em a character and 0.9 em high (a sans-serif font's
/// average), independently of how the plots place their labels.
pub fn svg_text_problems(svg: &str) -> Vec<String> {
    let doc = match roxmltree::Document::parse(svg) {
        Ok(d) => d,
        Err(e) => return vec![format!("not an SVG document: {e}")],
    };
    let root = doc.root_element();
    let num = |n: roxmltree::Node, k: &str| n.attribute(k).and_then(|v| v.trim_end_matches("px").parse::<f64>().ok());
    let (w, h) = (num(root, "width").unwrap_or(f64::INFINITY), num(root, "height").unwrap_or(f64::INFINITY));
    let mut boxes: Vec<(String, [f64; 4])> = Vec::new();
    for t in doc.descendants().filter(|n| n.has_tag_name("text")) {
        let text = t.text().unwrap_or("").trim();
        if text.is_empty() {
            continue;
        }
        let (x, y) = (num(t, "x").unwrap_or(0.0), num(t, "y").unwrap_or(0.0));
        let fs = num(t, "font-size").unwrap_or(16.0);
        let width = text.chars().count() as f64 * 0.55 * fs;
        let baseline = y + match t.attribute("dy").unwrap_or("") {
            "0.76em" => 0.76 * fs,
            "0.5ex" => 0.25 * fs,
            "-0.5ex" => -0.25 * fs,
            _ => 0.0,
        };
        let x0 = match t.attribute("text-anchor").unwrap_or("start") {
            "middle" => x - width / 2.0,
            "end" => x - width,
            _ => x,
        };
        let mut b = [x0, baseline - 0.72 * fs, x0 + width, baseline + 0.18 * fs];
        // rotate(A, cx, cy): turn the box's corners about the centre.
        if let Some(r) = t.attribute("transform").and_then(|v| v.strip_prefix("rotate(")) {
            let v: Vec<f64> = r.trim_end_matches(')').split(',').filter_map(|s| s.trim().parse().ok()).collect();
            if let [a, cx, cy] = v[..] {
                let (s, c) = a.to_radians().sin_cos();
                let turn = |px: f64, py: f64| (cx + (px - cx) * c - (py - cy) * s, cy + (px - cx) * s + (py - cy) * c);
                let corners = [turn(b[0], b[1]), turn(b[2], b[1]), turn(b[0], b[3]), turn(b[2], b[3])];
                b = [
                    corners.iter().map(|p| p.0).fold(f64::INFINITY, f64::min),
                    corners.iter().map(|p| p.1).fold(f64::INFINITY, f64::min),
                    corners.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max),
                    corners.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max),
                ];
            }
        }
        boxes.push((text.to_owned(), b));
    }
    let mut out = Vec::new();
    for (i, (ta, a)) in boxes.iter().enumerate() {
        if a[0] < -0.5 || a[1] < -0.5 || a[2] > w + 0.5 || a[3] > h + 0.5 {
            out.push(format!("`{ta}` leaves the {w}x{h} canvas: {a:.0?}"));
        }
        for (tb, b) in &boxes[i + 1..] {
            // Overlap by more than a pixel in both directions.
            if a[0] + 1.0 < b[2] && b[0] + 1.0 < a[2] && a[1] + 1.0 < b[3] && b[1] + 1.0 < a[3] {
                out.push(format!("`{ta}` {a:.0?} overprints `{tb}` {b:.0?}"));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overlapping_and_clipped_labels_are_found() {
        let svg = r#"<svg width="200" height="100" xmlns="http://www.w3.org/2000/svg">
<text x="10" y="20" font-size="10">hollow leg 4</text>
<text x="30" y="22" font-size="10">protrusion leg 4</text>
<text x="20" y="60" font-size="10">apart</text>
<text x="190" y="90" font-size="10">clipped at the right</text>
<text x="10" y="50" font-size="10" text-anchor="middle" transform="rotate(270, 10, 50)">LSM (mm)</text>
</svg>"#;
        let p = svg_text_problems(svg);
        assert!(p.iter().any(|l| l.contains("`hollow leg 4`") && l.contains("overprints `protrusion leg 4`")), "{p:?}");
        assert!(p.iter().any(|l| l.starts_with("`clipped at the right` leaves")), "{p:?}");
        assert!(!p.iter().any(|l| l.contains("`apart`")), "{p:?}");
        // Rotated: 9 px wide and 44 px high about (10, 50), inside the canvas.
        assert!(!p.iter().any(|l| l.starts_with("`LSM (mm)` leaves")), "{p:?}");
        assert_eq!(p.len(), 2, "{p:?}");
    }
}
