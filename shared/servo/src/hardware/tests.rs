//! The hardware description reader against good and bad files.

mod unknown_key_tests {
    use super::super::*;

    #[test]
    fn every_misspelt_key_is_named_with_its_table() {
        let src = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/hardware/rimho-dynamixel.toml"),
        )
        .unwrap()
        .replacen("timeout-us", "timeout-usec", 1)
        .replacen("load-axis", "load-axle", 1);
        let e = Hardware::from_toml_str(&src, "h.toml", Path::new(".")).unwrap_err();
        let t = e.to_string();
        assert_eq!(e.0.len(), 2, "{t}");
        assert!(t.contains("bus.timeout-usec: unknown key"), "{t}");
        assert!(t.contains("leg.load-axle: unknown key"), "{t}");
    }
}

mod checks {
    use super::super::*;

    fn load(src: &str) -> Result<Hardware, String> {
        Hardware::from_toml_str(src, "hw.toml", Path::new("/")).map_err(|e| e.to_string())
    }

    const CAN12: &str = r#"
loop-hz = 500
max-bus-load = 1.0
[[bus]]
name = "can0"
protocol = "canopen"
interface = "can0"
bitrate = 1000000
"#;

    fn legs(n: usize, bus: &str) -> String {
        let mut s = String::new();
        for k in 0..n {
            s += &format!(
                r#"
[[leg]]
bus = "{bus}"
ids = [{}, {}, {}]
kinematics = "revolute"
hip-mm = [0, 0, 0]
thigh-mm = 300
shank-mm = 300
units-per-rad = [1000, 1000, 1000]
offset-units = [0, 0, 0]
min-rad = [-1, -1, -1]
max-rad = [1, 1, 1]
"#,
                3 * k + 1,
                3 * k + 2,
                3 * k + 3
            );
        }
        s
    }

    #[test]
    fn an_over_full_bus_is_refused_with_its_numbers() {
        let e = load(&format!("{CAN12}{}", legs(4, "can0"))).unwrap_err();
        // 12 drives: SYNC 55 + 12 * (115 + 135) + heartbeats (12 + 1) * 65 / 50 = 3071.9 bits.
        assert!(
            e.contains("hw.toml:4:1: bus[1]: 12 drives on can0 need 3.07 ms per cycle at 1 Mbit/s")
                && e.contains("the 500 Hz loop allows 2.00 ms (100 % of its 2.00 ms period)"),
            "{e}"
        );
        assert!(load(&format!("{CAN12}{}", legs(2, "can0"))).is_ok());
    }

    #[test]
    fn mistakes_name_their_line_and_key() {
        let src = format!("{CAN12}{}", legs(1, "can9"));
        let e = load(&src).unwrap_err();
        assert!(e.starts_with("hw.toml:11:7: leg[1].bus: no [[bus]] is named `can9`"), "{e}");
        let src = format!("{CAN12}{}", legs(1, "can0")).replace("ids = [1, 2, 3]", "ids = [1, 2, 200]");
        let e = load(&src).unwrap_err();
        assert!(e.contains("hw.toml:12:7: leg[1].ids: ID 200 is outside 1 to 127"), "{e}");
        let src = format!("{CAN12}{}", legs(1, "can0")).replace("bitrate = 1000000", "bitrate = 5");
        let e = load(&src).unwrap_err();
        assert!(e.contains("hw.toml:8:11: bus[1].bitrate: must be from 10000 to 1000000, got 5"), "{e}");
        let e = load("loop-hz = 500\nspeed = 3\n").unwrap_err();
        assert!(e.contains("hw.toml:2") && e.contains("speed"), "{e}");
    }

    #[test]
    fn each_bus_has_a_safe_state_that_its_protocol_has() {
        let hw = load(&format!("{CAN12}{}", legs(1, "can0"))).unwrap();
        assert_eq!(hw.buses[0].safe_state, SafeState::Hold, "the default");
        let src = format!("{CAN12}safe-state = \"quick-stop\"\n{}", legs(1, "can0"));
        assert_eq!(load(&src).unwrap().buses[0].safe_state, SafeState::QuickStop);
        let src = format!("{CAN12}safe-state = \"limp\"\n{}", legs(1, "can0"));
        let e = load(&src).unwrap_err();
        assert!(e.contains("hw.toml:9:14: bus[1].safe-state: `limp` is not a safe state"), "{e}");
        let mit = CAN12.replace("protocol = \"canopen\"", "protocol = \"mit\"\nmodel = \"AK80-6\"\nkp = 1.0\nkd = 0.1");
        let src = format!("{mit}safe-state = \"quick-stop\"\n{}", legs(1, "can0"));
        let e = load(&src).unwrap_err();
        assert!(e.contains("bus[1].safe-state: quick-stop is a CiA 402 state"), "{e}");
    }

    #[test]
    fn a_can_bus_behind_a_serial_line_adapter_needs_a_standard_bit_rate() {
        let src = format!("{CAN12}slcan = \"/dev/ttyACM0\"\n{}", legs(1, "can0"));
        let hw = load(&src).unwrap();
        let Link::Canopen { can, .. } = &hw.buses[0].link else { panic!("canopen") };
        assert_eq!(can.slcan.as_deref(), Some("/dev/ttyACM0"));
        let src = format!("{}slcan = \"/dev/ttyACM0\"\n{}", CAN12.replace("1000000", "83333"), legs(1, "can0"));
        let e = load(&src).unwrap_err();
        assert!(e.contains("hw.toml:8:11: bus[1].bitrate: a serial-line adapter runs at a standard bit rate"), "{e}");
        let src = format!("{CAN12}slcan = \"/dev/ttyACM0\"\nreplay = \"can0.log\"\n{}", legs(1, "can0"));
        let e = load(&src).unwrap_err();
        assert!(e.contains("hw.toml:9:9: bus[1].slcan: a replayed bus reads its log"), "{e}");
    }

    #[test]
    fn an_mit_motor_models_can_timeout_must_outlast_the_bridges_hold_cycle() {
        let model =
            "[[motor-model]]\nname = \"M\"\np-max-rad = 12.5\nv-max-rad-s = 50\nkp-max = 500\nkd-max = 5\nt-max = 18\n";
        let mit = CAN12.replace("protocol = \"canopen\"", "protocol = \"mit\"\nmodel = \"M\"\nkp = 1.0\nkd = 0.1");
        let with = |t: &str| format!("{mit}{}{model}{t}", legs(1, "can0"));
        let timeout = |hw: &Hardware| match hw.buses[0].link {
            Link::Mit { can_timeout_ms, .. } => can_timeout_ms,
            _ => panic!("mit"),
        };
        assert_eq!(timeout(&load(&with("")).unwrap()), 0, "none unless declared");
        assert_eq!(timeout(&load(&with("can-timeout-ms = 100\n")).unwrap()), 100);
        assert_eq!(timeout(&load(&with("can-timeout-ms = 0\n")).unwrap()), 0);
        let src = with("can-timeout-ms = 20\n");
        let line = src.lines().position(|l| l.starts_with("can-timeout-ms")).unwrap() + 1;
        let e = load(&src).unwrap_err();
        let want = format!("hw.toml:{line}:18: motor-model[1].can-timeout-ms: must be from 40 to 60000, got 20");
        assert!(e.contains(&want), "{e}");
    }

    #[test]
    fn a_can_answer_window_must_hold_the_answers_and_fit_the_period_with_them() {
        // One leg: three drives at 1 Mbit/s, the whole 2 ms period allowed. The three TPDOs take
        // 405 us on the wire at worst-case stuffing; the SYNC, RPDOs and heartbeats 405.2 us.
        let hw = load(&format!("{CAN12}{}", legs(1, "can0"))).unwrap();
        let (lo, hi) = hw.timeout_range_s(0);
        assert!((lo - 405e-6).abs() < 1e-9 && (hi - (2e-3 - 405.2e-6)).abs() < 1e-9, "{lo} {hi}");
        assert_eq!(hw.buses[0].timeout_s, hi, "without timeout-us: the longest that fits");
        let with = |us: u32| format!("{CAN12}timeout-us = {us}\n{}", legs(1, "can0"));
        assert_eq!(load(&with(1500)).unwrap().buses[0].timeout_s, 1.5e-3);
        let e = load(&with(1700)).unwrap_err();
        assert!(
            e.contains("hw.toml:4:1: bus[1]: 3 drives on can0: a cycle in which one of them fails needs 2.11 ms")
                && e.contains("timeout-us can be from 405 (the answers' wire time) to 1594 us here"),
            "{e}"
        );
        let e = load(&with(300)).unwrap_err();
        assert!(
            e.contains("timeout-us 300 us is shorter than their answers take on the wire at 1 Mbit/s (405 us)"),
            "{e}"
        );
    }
}
