//! Helpers shared by the workspace tests.

use std::path::PathBuf;

use wavecrab_sim::{run, Report, RunOptions, Scenario};

/// Path of a file under the repository's `scenarios/` folder.
pub fn scenario_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..").join("scenarios").join(format!("{name}.toml"))
}

/// Loads a scenario shipped in `scenarios/`.
pub fn scenario(name: &str) -> Scenario {
    let path = scenario_path(name);
    let src = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    Scenario::from_toml_str(&src, &path.display().to_string()).unwrap_or_else(|e| panic!("{e}"))
}

/// Runs a shipped scenario for its own number of cycles at `tick_hz`.
pub fn simulate(name: &str, tick_hz: f64) -> Report {
    let s = scenario(name);
    let cycles = s.cycles;
    run(&s, RunOptions::new(tick_hz, cycles))
}
