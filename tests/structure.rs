//! The shape of the code base: production files small enough to read, and no import circle
//! between the modules of a crate (a module that imports another must not be imported by
//! it, directly or through others). Re-exports (`pub use`) are a crate's facade, not a
//! dependency, and do not count.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

const MAX_LINES: usize = 800;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The `src` folders of the production crates.
fn crate_sources() -> Vec<PathBuf> {
    let mut out = vec![root().join("cli/src")];
    for group in ["shared", "services"] {
        for e in std::fs::read_dir(root().join(group)).unwrap() {
            let src = e.unwrap().path().join("src");
            if src.is_dir() {
                out.push(src);
            }
        }
    }
    out.sort();
    out
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// A source file's module path inside its crate: `src/a/b.rs` and `src/a/b/mod.rs` are
/// `a::b`; `lib.rs` and `main.rs` are the root (empty).
fn module_of(src: &Path, file: &Path) -> Vec<String> {
    let rel = file.strip_prefix(src).unwrap();
    let mut parts: Vec<String> = rel.iter().map(|p| p.to_string_lossy().into_owned()).collect();
    let last = parts.pop().unwrap();
    let stem = last.trim_end_matches(".rs");
    if !matches!(stem, "mod" | "lib" | "main") {
        parts.push(stem.to_owned());
    }
    parts
}

/// The module paths a file's `use` declarations name (`crate::…`, `super::…`, `self::…`).
fn imports(module: &[String], text: &str) -> Vec<Vec<String>> {
    let mut out = Vec::new();
    let mut stmt = String::new();
    let mut in_use = false;
    for line in text.lines() {
        let t = line.trim();
        if t.starts_with("#[cfg(test)]") {
            // Test modules may use anything.
            break;
        }
        if !in_use && (t.starts_with("use ") || t.starts_with("pub(crate) use ") || t.starts_with("pub(super) use ")) {
            in_use = true;
            stmt.clear();
        }
        if in_use {
            stmt.push_str(t);
            if t.ends_with(';') {
                in_use = false;
                let path = stmt.split_once("use ").unwrap().1.trim_end_matches(';');
                let segs: Vec<&str> = path.split("::").map(str::trim).collect();
                let mut base: Vec<String> = match segs[0] {
                    "crate" => Vec::new(),
                    "super" => module[..module.len().saturating_sub(1)].to_vec(),
                    "self" => module.to_vec(),
                    _ => continue,
                };
                for s in &segs[1..] {
                    if s.starts_with('{') || s.contains(' ') || s.starts_with(char::is_uppercase) {
                        break;
                    }
                    if *s == "super" {
                        base.pop();
                    } else {
                        base.push((*s).to_owned());
                    }
                }
                out.push(base);
            }
        }
    }
    out
}

#[test]
fn no_production_source_file_is_above_800_lines() {
    let mut long = Vec::new();
    let mut files = Vec::new();
    for src in crate_sources() {
        rust_files(&src, &mut files);
    }
    assert!(files.len() > 50, "only {} files found", files.len());
    for f in &files {
        let n = std::fs::read_to_string(f).unwrap().lines().count();
        if n > MAX_LINES {
            long.push(format!("{} ({n} lines)", f.strip_prefix(root()).unwrap().display()));
        }
    }
    assert!(long.is_empty(), "above {MAX_LINES} lines: {long:?}");
}

#[test]
fn no_module_imports_one_that_imports_it_back() {
    let mut circles = Vec::new();
    for src in crate_sources() {
        let mut files = Vec::new();
        rust_files(&src, &mut files);
        let modules: BTreeSet<Vec<String>> = files.iter().map(|f| module_of(&src, f)).collect();
        let mut edges: BTreeMap<Vec<String>, BTreeSet<Vec<String>>> = BTreeMap::new();
        for f in &files {
            let m = module_of(&src, f);
            let text = std::fs::read_to_string(f).unwrap();
            for mut target in imports(&m, &text) {
                // The longest module prefix of the path is the module depended on.
                while !target.is_empty() && !modules.contains(&target) {
                    target.pop();
                }
                // A module's own items, or its ancestors' (the crate root holds the facade
                // and constants every module may name), are no edge.
                if target.is_empty() || m.starts_with(&target) {
                    continue;
                }
                edges.entry(m.clone()).or_default().insert(target);
            }
        }
        // Depth-first search for a path back to the start.
        for start in edges.keys() {
            let mut stack = vec![(start.clone(), vec![start.clone()])];
            let mut seen = BTreeSet::new();
            while let Some((m, path)) = stack.pop() {
                for next in edges.get(&m).into_iter().flatten() {
                    if next == start {
                        let names: Vec<String> = path.iter().map(|p| p.join("::")).collect();
                        circles.push(format!(
                            "{}: {} -> {}",
                            src.strip_prefix(root()).unwrap().display(),
                            names.join(" -> "),
                            start.join("::")
                        ));
                    } else if seen.insert(next.clone()) {
                        let mut p = path.clone();
                        p.push(next.clone());
                        stack.push((next.clone(), p));
                    }
                }
            }
        }
    }
    circles.sort();
    circles.dedup();
    assert!(circles.is_empty(), "import circles:\n{}", circles.join("\n"));
}

#[test]
fn the_circle_check_sees_a_circle() {
    // `a` imports `b` and `b` imports `a`: both edges are found.
    let a = imports(&["a".into()], "use crate::b::Thing;\n");
    let b = imports(&["b".into()], "use super::a::{X, Y};\n");
    assert_eq!(a, vec![vec!["b".to_owned()]]);
    assert_eq!(b, vec![vec!["a".to_owned()]]);
}
