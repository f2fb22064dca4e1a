use super::*;
use shared_types::{services, HeartbeatV3, KeypointSetV2, MsgHeader, RgbdFrameV2, Text64};
use std::time::Instant;

/// Domain first: locals drop in reverse order, so the bus goes before its domain is removed.
fn bus(tag: &str) -> (testing::TestDomain, Bus) {
    let d = testing::TestDomain::new(tag);
    let b = Bus::open(&d.cfg, "test-node", ProcessId::Tool).unwrap();
    (d, b)
}

#[test]
fn publish_stamps_header_and_subscriber_sees_it() {
    let (_domain, bus) = bus("ps");
    let sub = bus.subscriber::<HeartbeatV3>(services::HEARTBEAT).unwrap();
    let mut publ = bus.publisher::<HeartbeatV3>(services::HEARTBEAT).unwrap();
    for i in 0..3u64 {
        let before = monotonic_ns();
        let seq = publ
            .publish(|m| {
                m.header.t_capture_ns = 1000 + i;
                m.pid = 42;
                m.detail = Text64::new("hello");
            })
            .unwrap();
        assert_eq!(seq, i + 1);
        let s = sub.receive().unwrap().expect("sample");
        let h: &MsgHeader = &s.header;
        assert_eq!(h.seq, i + 1);
        assert_eq!(h.t_capture_ns, 1000 + i);
        assert!(h.t_publish_ns >= before);
        assert_eq!(h.source_id(), ProcessId::Tool);
        assert_eq!(h.schema_version, shared_types::SCHEMA_VERSION);
        assert_eq!(h.incarnation, crate::incarnation(), "every header carries this process's incarnation");
        assert_ne!(h.incarnation, 0);
        assert_eq!(s.pid, 42);
        assert_eq!(s.detail.as_str(), "hello");
    }
    assert!(sub.receive().unwrap().is_none());
}

#[test]
fn slow_subscriber_keeps_newest_and_publisher_never_blocks() {
    let (_domain, bus) = bus("ov");
    let sub = bus.subscriber::<KeypointSetV2>(services::KEYPOINTS).unwrap();
    let mut publ = bus.publisher::<KeypointSetV2>(services::KEYPOINTS).unwrap();
    let n = KeypointSetV2::SUBSCRIBER_BUFFER as u64 * 3;
    for _ in 0..n {
        publ.publish(|m| m.count = 1).unwrap();
    }
    let mut seqs = vec![];
    while let Some(s) = sub.receive().unwrap() {
        seqs.push(s.header.seq);
    }
    let want: Vec<u64> = (n - KeypointSetV2::SUBSCRIBER_BUFFER as u64 + 1..=n).collect();
    assert_eq!(seqs, want);
}

#[test]
fn big_frame_round_trips_in_place() {
    let (_domain, bus) = bus("fr");
    let sub = bus.subscriber::<RgbdFrameV2>(services::CAMERA_RGBD).unwrap();
    let mut publ = bus.publisher::<RgbdFrameV2>(services::CAMERA_RGBD).unwrap();
    publ.publish(|f| {
        f.width_px = 640;
        f.rgb[921_599] = 7;
        f.depth[307_199] = 4000;
    })
    .unwrap();
    let s = sub.receive().unwrap().unwrap();
    assert_eq!(s.width_px, 640);
    assert_eq!(s.rgb[921_599], 7);
    assert_eq!(s.depth[307_199], 4000);
    assert_eq!(s.rgb[0], 0, "publish() zero-initialises");
}

#[test]
fn wait_wakes_on_publish_from_another_thread() {
    let (domain, bus) = bus("wk");
    let cfg = domain.cfg.clone();
    let sub = bus.subscriber::<HeartbeatV3>(services::HEARTBEAT).unwrap();
    let t = std::thread::spawn(move || {
        let bus2 = Bus::open(&cfg, "test-pub", ProcessId::Tool).unwrap();
        let mut p = bus2.publisher::<HeartbeatV3>(services::HEARTBEAT).unwrap();
        std::thread::sleep(Duration::from_millis(100));
        p.publish(|m| m.pid = 9).unwrap();
        std::thread::sleep(Duration::from_millis(200));
    });
    let start = Instant::now();
    let mut got = None;
    while start.elapsed() < Duration::from_secs(5) && got.is_none() {
        sub.wait(Duration::from_secs(5)).unwrap();
        got = sub.receive().unwrap().map(|s| s.pid);
    }
    assert_eq!(got, Some(9));
    // Woken by the notification, not by the 5 s timeout.
    assert!(start.elapsed() < Duration::from_secs(4));
    t.join().unwrap();
}

/// A future version of the frame type, as another build of the project would publish it.
#[repr(C)]
#[derive(Debug, ZeroCopySend)]
#[type_name("robohitch.RgbdFrameV3")]
struct RgbdFrameV3 {
    header: MsgHeader,
    extra: u64,
}
unsafe impl Message for RgbdFrameV3 {
    const TYPE_NAME: &'static str = "robohitch.RgbdFrameV3";
    const SUBSCRIBER_BUFFER: usize = 4;
    const MAX_PUBLISHERS: usize = 2;
    fn header(&self) -> &MsgHeader {
        &self.header
    }
    fn header_mut(&mut self) -> &mut MsgHeader {
        &mut self.header
    }
}

#[test]
fn opening_a_topic_with_another_version_names_both() {
    let (_domain, bus) = bus("vm");
    let _v3 = bus.publisher::<RgbdFrameV3>(services::CAMERA_RGBD).unwrap();
    let err = bus.subscriber::<RgbdFrameV2>(services::CAMERA_RGBD).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, TopicOpenError::TypeMismatch { .. }), "{msg}");
    assert!(msg.contains("robohitch.RgbdFrameV2") && msg.contains("robohitch.RgbdFrameV3"), "{msg}");
    assert!(msg.contains(services::CAMERA_RGBD), "{msg}");
}

#[test]
fn isolated_configs_do_not_see_each_other() {
    let (_domain, a) = bus("ia");
    let (_domain_b, b) = bus("ib");
    let sub_b = b.subscriber::<HeartbeatV3>(services::HEARTBEAT).unwrap();
    let mut pub_a = a.publisher::<HeartbeatV3>(services::HEARTBEAT).unwrap();
    pub_a.publish(|m| m.pid = 1).unwrap();
    assert!(sub_b.receive().unwrap().is_none());
}

#[test]
fn bad_settings_are_clear_errors() {
    let mut cfg = testing::isolated_bus_config("bs");
    cfg.prefix = "a/b".into();
    let e = Bus::open(&cfg, "x", ProcessId::Tool).unwrap_err().to_string();
    assert!(e.contains("bus.prefix"), "{e}");
    let (_domain, bus) = bus("bn");
    let e = bus.subscriber::<HeartbeatV3>("").unwrap_err().to_string();
    assert!(e.contains("invalid topic name"), "{e}");
}

#[test]
fn a_finished_domain_leaves_no_files() {
    let domain = testing::TestDomain::new("dm");
    let cfg = domain.cfg.clone();
    {
        let bus = Bus::open(&cfg, "domain-node", ProcessId::Tool).unwrap();
        let _sub = bus.subscriber::<HeartbeatV3>(services::HEARTBEAT).unwrap();
        let mut p = bus.publisher::<HeartbeatV3>(services::HEARTBEAT).unwrap();
        p.publish(|m| m.pid = 1).unwrap();
        assert_eq!(domain_nodes(&cfg).unwrap(), (1, 0));
        assert!(!domain_files(&cfg).is_empty());
        // Refused while a node is alive.
        assert!(!remove_idle_domain(&cfg).unwrap());
    }
    assert_eq!(domain_nodes(&cfg).unwrap(), (0, 0));
    assert!(remove_idle_domain(&cfg).unwrap());
    assert_eq!(domain_files(&cfg), Vec::<String>::new());
}

#[test]
fn slices_round_trip_with_header_and_grow() {
    use shared_types::{RopeCloudHeaderV2, RopePointV2};
    let (_domain, bus) = bus("sl");
    let sub = bus.slice_subscriber::<RopePointV2, RopeCloudHeaderV2>(services::ROPE_CLOUD).unwrap();
    let mut p = bus.slice_publisher::<RopePointV2, RopeCloudHeaderV2>(services::ROPE_CLOUD, 4).unwrap();
    for len in [3usize, 100, 5000] {
        let pts: Vec<RopePointV2> = (0..len).map(|i| RopePointV2 { p_m: [i as f32, 0.5, 1.0] }).collect();
        let seq = p
            .publish(&pts, |h| {
                h.header.t_capture_ns = 77;
                h.frame_seq = len as u64;
                h.point_count = len as u32;
                h.frame_id = 1;
            })
            .unwrap();
        let s = sub.receive().unwrap().expect("slice sample");
        assert_eq!(s.payload().len(), len);
        assert_eq!(s.payload()[len - 1].p_m[0], (len - 1) as f32);
        let h = s.user_header();
        assert_eq!((h.header.seq, h.header.t_capture_ns, h.frame_seq, h.point_count), (seq, 77, len as u64, len as u32));
        assert_eq!(h.header.source_id(), ProcessId::Tool);
    }
}
