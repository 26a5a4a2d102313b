//! Bad input stops the servo bridge before anything moves: exit 2, file, line and key.

#[test]
fn a_malformed_scenario_exits_2_naming_file_line_and_key() {
    wavecrab_testkit::assert_scenario_refused(
        env!("CARGO_BIN_EXE_wavecrab-servo-bridge"),
        "bridge-input-test",
        "[[terrain.cell]]\nleg = 7\nheight-mm = -10\n",
        "2:7: terrain.cell.leg",
    );
}
