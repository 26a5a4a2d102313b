//! Bad input stops the coordinator before it opens anything: exit 2, file, line and key.

use std::process::Command;

#[test]
fn a_malformed_scenario_exits_2_naming_file_line_and_key() {
    wavecrab_testkit::assert_scenario_refused(
        env!("CARGO_BIN_EXE_wavecrab-coordinator"),
        "coord-input-test",
        "[gait]\nspeed-mm-s = -3\n",
        "2:14: gait.speed-mm-s",
    );
}

#[test]
fn bad_flags_exit_2() {
    let scenario = concat!(env!("CARGO_MANIFEST_DIR"), "/../../scenarios/flat.toml");
    for args in [
        ["--tick-hz", "0"],
        ["--instance", "Bad Name"],
        ["--time-scale", "0"],
        // A phase of a whole period (500 Hz, the default rate: 2000 us) or more.
        ["--tick-phase-us", "2000"],
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_wavecrab-coordinator"))
            .args(["--scenario", scenario])
            .args(args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(args[0]), "{args:?}: the error names the flag: {err}");
    }
}
