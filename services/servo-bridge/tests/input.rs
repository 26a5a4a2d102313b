//! Bad input stops the servo bridge before anything moves: exit 2, file, line and key.

use std::process::Command;

#[test]
fn a_malformed_scenario_exits_2_naming_file_line_and_key() {
    let dir = std::env::temp_dir().join(format!("wavecrab-bridge-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "[[terrain.cell]]\nleg = 7\nheight-mm = -10\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_wavecrab-servo-bridge"))
        .args(["--instance", "bridge-input-test", "--scenario"])
        .arg(&bad)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&format!("{}:2:7: key `terrain.cell.leg`", bad.display())),
        "{err}"
    );
    assert!(
        wavecrab_messages::ipc::nodes_of("bridge-input-test").is_empty(),
        "nothing was opened"
    );
}
