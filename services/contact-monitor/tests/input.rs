//! Bad settings stop the contact monitor before it opens anything.

use std::process::Command;

#[test]
fn bad_settings_exit_2() {
    for args in [["--debounce", "0"], ["--force-threshold-n", "-1"], ["--instance", "x/y"]] {
        let out = Command::new(env!("CARGO_BIN_EXE_wavecrab-contact-monitor")).args(args).output().unwrap();
        assert_eq!(out.status.code(), Some(2), "{args:?}");
    }
}
