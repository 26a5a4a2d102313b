//! The logger refuses a recording it cannot create, before it subscribes to anything.

use std::process::Command;

#[test]
fn an_unwritable_recording_is_an_error_naming_it() {
    let out = Command::new(env!("CARGO_BIN_EXE_wavecrab-logger"))
        .args(["--instance", "logger-input-test", "--record", "/proc/wavecrab/none.jsonl"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/proc/wavecrab"), "names the path");
    assert!(wavecrab_messages::ipc::nodes_of("logger-input-test").is_empty());
}
