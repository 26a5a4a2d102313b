//! The telemetry service refuses bad options with exit status 2, naming the option, before
//! it opens the stack or a socket.

use std::path::PathBuf;
use std::process::Command;

fn scenario() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../scenarios/flat.toml")
}

fn telemetry(instance: &str, extra: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_wavecrab-telemetry"))
        .args(["--instance", instance, "--scenario"])
        .arg(scenario())
        .args(extra)
        .output()
        .unwrap()
}

#[test]
fn a_bad_listen_address_or_queue_exits_2_naming_it_and_opens_nothing() {
    for (extra, names) in [
        (&["--listen", "not-a-port"][..], "--listen"),
        (&["--listen", "127.0.0.1:99999"][..], "--listen"),
        (&["--client-queue", "0"][..], "--client-queue"),
    ] {
        let instance = format!("telemetry-input-{}", std::process::id());
        let out = telemetry(&instance, extra);
        assert_eq!(out.status.code(), Some(2), "{extra:?}");
        assert!(String::from_utf8_lossy(&out.stderr).contains(names), "{extra:?}: names {names}");
        assert!(wavecrab_messages::ipc::nodes_of(&instance).is_empty(), "{extra:?}: nothing opened");
    }
}

#[test]
fn a_valid_configuration_is_accepted_by_check_config() {
    let out = telemetry("telemetry-check", &["--listen", "8765", "--check-config"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("configuration ok"));
}
