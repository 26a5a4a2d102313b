//! Publication stamps are on the monotonic clock, the clock latencies are measured on.

use std::time::Duration;
use wavecrab_messages::ipc::Stack;
use wavecrab_messages::{mono_ns, wall_ns, Setpoints, Topic};

#[test]
fn a_sample_carries_its_monotonic_publication_time() {
    let instance = format!("stamp-{}", std::process::id());
    let stack = Stack::open(&instance, "stamp-test").unwrap();
    let publisher = stack.publisher::<Setpoints>(Topic::Setpoints).unwrap();
    let subscriber = stack.subscriber::<Setpoints>(Topic::Setpoints).unwrap();
    publisher.update_connections().unwrap();
    let before = mono_ns();
    publisher.send(&Setpoints::default()).unwrap();
    let after = mono_ns();
    subscriber.wait(Duration::from_secs(5)).unwrap();
    let got = subscriber.try_recv().unwrap().expect("the sample arrives");
    assert!(
        (before..=after).contains(&got.publish_mono_ns),
        "stamp {} outside the send, {before}..={after}",
        got.publish_mono_ns
    );
    // Not the wall clock: the time since boot is far from the time since the epoch.
    assert!(wall_ns() - got.publish_mono_ns > 1_000_000_000_000_000);
}
