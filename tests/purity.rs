//! The gait engine stays a pure core: no clock, no file system, no OS access, no unsafe code,
//! and only the dependencies it was given (geometry, serde, TOML parsing, and the file
//! diagnostics crate, itself as pure).

use std::path::Path;

fn dependencies(root: &Path) -> Vec<String> {
    let manifest = std::fs::read_to_string(root.join("Cargo.toml")).unwrap();
    let deps = manifest.split("[dependencies]").nth(1).unwrap().split("\n[").next().unwrap();
    deps.lines().filter_map(|l| l.split(['.', ' ', '=']).next()).filter(|n| !n.is_empty()).map(str::to_owned).collect()
}

#[test]
fn the_diagnostics_crate_is_as_pure() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/diag");
    assert_eq!(dependencies(&root), ["serde", "toml"], "new dependency of wavecrab-diag");
    for f in ["lib.rs", "keys.rs"] {
        let text = std::fs::read_to_string(root.join("src").join(f)).unwrap();
        for banned in ["std::time", "std::fs", "std::net", "std::process", "std::thread", "unsafe "] {
            assert!(!text.contains(banned), "diag/src/{f} uses {banned}");
        }
    }
}

#[test]
fn the_gait_crate_reads_no_clock_and_touches_no_os() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/gait");
    assert_eq!(dependencies(&root), ["nalgebra", "serde", "toml", "wavecrab-diag"], "new dependency of the pure core");
    let mut checked = 0;
    let mut dirs = vec![root.join("src")];
    let mut files = Vec::new();
    while let Some(dir) = dirs.pop() {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                dirs.push(path);
            } else {
                files.push(path);
            }
        }
    }
    for path in files {
        let text = std::fs::read_to_string(&path).unwrap();
        for banned in [
            "std::time",
            "Instant",
            "SystemTime",
            "std::fs",
            "std::net",
            "std::process",
            "std::thread",
            "std::io",
            "unsafe ",
        ] {
            assert!(!text.contains(banned), "{} uses {banned}", path.display());
        }
        checked += 1;
    }
    assert!(checked >= 15, "only {checked} source files found");
    let lib = std::fs::read_to_string(root.join("src/lib.rs")).unwrap();
    assert!(lib.contains("#![forbid(unsafe_code)]"));
}
