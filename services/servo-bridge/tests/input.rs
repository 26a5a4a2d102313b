//! Bad input stops the servo bridge before anything moves: exit 2, file, line and key.

use std::process::Command;

#[test]
fn a_malformed_scenario_exits_2_naming_file_line_and_key() {
    let dir = wavecrab_testkit::scratch();
    let bad = wavecrab_testkit::write(dir.path(), "bad.toml", "[[terrain.cell]]\nleg = 7\nheight-mm = -10\n");
    let out = Command::new(env!("CARGO_BIN_EXE_wavecrab-servo-bridge"))
        .args(["--instance", "bridge-input-test", "--scenario"])
        .arg(&bad)
        .output()
        .unwrap();
    let at = format!("{}:2:7: terrain.cell.leg", bad.display());
    wavecrab_testkit::assert_refused(&out, &at, "bridge-input-test");
}
