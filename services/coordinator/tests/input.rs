//! Bad input stops the coordinator before it opens anything: exit 2, file, line and key.

use std::process::Command;

#[test]
fn a_malformed_scenario_exits_2_naming_file_line_and_key() {
    let dir = std::env::temp_dir().join(format!("wavecrab-coord-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "[gait]\nspeed-mm-s = -3\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_wavecrab-coordinator"))
        .args(["--instance", "coord-input-test", "--scenario"])
        .arg(&bad)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&format!("{}:2:14: key `gait.speed-mm-s`", bad.display())),
        "{err}"
    );
    assert!(
        wavecrab_messages::ipc::nodes_of("coord-input-test").is_empty(),
        "nothing was opened"
    );
}

#[test]
fn bad_flags_exit_2() {
    let scenario = concat!(env!("CARGO_MANIFEST_DIR"), "/../../scenarios/flat.toml");
    for args in [["--tick-hz", "0"], ["--instance", "Bad Name"], ["--time-scale", "-1"]] {
        let out = Command::new(env!("CARGO_BIN_EXE_wavecrab-coordinator"))
            .args(["--scenario", scenario])
            .args(args)
            .output()
            .unwrap();
        assert_eq!(
            out.status.code(),
            Some(2),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}
