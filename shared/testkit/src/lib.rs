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
