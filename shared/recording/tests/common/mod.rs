//! What the recording tests share.

use wavecrab_recording::Header;

/// A recording header for a test: the flat scenario on instance `t`.
pub fn header() -> Header {
    Header {
        format: wavecrab_recording::FORMAT.into(),
        format_version: wavecrab_recording::FORMAT_VERSION,
        software_version: "test".into(),
        protocol_version: wavecrab_messages::VERSION,
        instance: "t".into(),
        scenario_name: "flat".into(),
        scenario_file: "flat.toml".into(),
        scenario_toml: "[gait]\n".into(),
        processes: Default::default(),
        fingerprint: wavecrab_rt::fingerprint(),
        started_ns: 1,
        part: 0,
    }
}
