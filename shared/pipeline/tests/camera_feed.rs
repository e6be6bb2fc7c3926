//! The live side of a serving supervisor, alone: `CameraFeed` over real iceoryx2 services of
//! a private instance, fed by a `LiveClient`, driving a `FrameLedger`, with no stage process.
//! The stale-frame policies, the checks of a frame header, a repeated frame id, the deadline
//! of a waiting frame, and the stop that answers everything.

use dualpath_pipeline::camera::CameraFeed;
use dualpath_pipeline::config::{GateConfig, ServeConfig, StalePolicy};
use dualpath_pipeline::gate::Degraded;
use dualpath_pipeline::ledger::FrameLedger;
use dualpath_pipeline::Decision;
use dualpath_tensorbus::{
    monotonic_ns, Bus, BusOptions, CameraFrameHeader, InstanceId, LiveClient, PixelFormat, StageId,
};

/// A private instance: the server's bus and live input, and a client.
struct Rig {
    instance: InstanceId,
    live: CameraFeed,
    ledger: FrameLedger,
    client: LiveClient,
    // Declared last: dropped after the ports.
    _bus: Bus,
}

fn rig(stale: StalePolicy, queue_depth: usize, deadline_ms: u64) -> Rig {
    let instance = InstanceId::unique("live");
    let bus = Bus::open(&instance, StageId::Supervisor, BusOptions::default()).unwrap();
    let serve = ServeConfig { stale, queue_depth, ..ServeConfig::default() };
    let live = CameraFeed::open(bus.node(), &instance, &serve, deadline_ms).unwrap();
    let client = LiveClient::connect(&instance, &BusOptions::default(), 4096).unwrap();
    let gates = GateConfig { deadline_ms, ..GateConfig::default() };
    Rig { instance, live, ledger: FrameLedger::from_config(&gates), client, _bus: bus }
}

/// A valid 8 x 4 RGB frame header.
fn header(source_id: u64, frame_id: u64) -> CameraFrameHeader {
    CameraFrameHeader {
        source_id,
        frame_id,
        capture_ns: monotonic_ns(),
        speed_mps: 5.0,
        pixel_format: PixelFormat::Rgb8.code(),
        width: 8,
        height: 4,
        stride: 24,
        ..CameraFrameHeader::new()
    }
}

impl Rig {
    /// Closes everything; the instance leaves no file.
    fn finish(self) {
        let instance = self.instance.clone();
        drop(self);
        let files = dualpath_tensorbus::instance_files(&instance, &BusOptions::default()).unwrap();
        assert!(files.is_empty(), "{files:?}");
    }

    fn send(&self, h: CameraFrameHeader) {
        self.client.send_frame(h, |px| px.fill(1)).unwrap();
    }

    fn receive(&mut self) {
        // The frames are in the subscriber's queue as soon as `send` returned.
        self.live.receive(&mut self.ledger, monotonic_ns()).unwrap();
    }

    /// Decides what can be decided at `now` and emits it, stamped, in order.
    fn emit(&mut self, now_ns: u64) -> Vec<Decision> {
        self.ledger.poll(now_ns);
        let mut out = self.ledger.drain_ready();
        for d in &mut out {
            self.live.publish(d);
        }
        out
    }
}

#[test]
fn a_frame_captured_after_the_turn_began_is_not_from_the_future() {
    let mut r = rig(StalePolicy::Queue, 4, 5000);
    // The supervisor's turn began a second ago; the frame was captured just now, while it
    // drained the queue (a flood).
    let turn_ns = monotonic_ns() - 1_000_000_000;
    r.send(header(7, 0));
    r.live.receive(&mut r.ledger, turn_ns).unwrap();
    assert_eq!(r.live.waiting(), 1, "the frame waits: it is not bad_input");
    assert!(r.emit(monotonic_ns()).is_empty());
    r.finish();
}

#[test]
fn latest_keeps_one_waiting_frame_and_answers_each_replaced_one_dropped_stale() {
    let mut r = rig(StalePolicy::Latest, 4, 5000);
    for id in 0..4 {
        r.send(header(7, id));
    }
    r.receive();
    // One slot: frame 0 is dispatched, 3 wait, the policy keeps the newest.
    let first = r.live.next(&mut r.ledger).unwrap();
    assert_eq!(first.input.id, "0");
    r.live.enforce(&mut r.ledger, monotonic_ns());
    assert_eq!(r.live.waiting(), 1);
    // Frame 0 is still open, so nothing is emitted yet: answers keep their order.
    assert!(r.emit(monotonic_ns()).is_empty());
    r.ledger.bad_input(first.frame_id, "stands in for a decided frame");
    let d = r.emit(monotonic_ns());
    let ids: Vec<u64> = d.iter().map(|d| d.live.unwrap().frame_id).collect();
    assert_eq!(ids, [0, 1, 2]);
    assert!(d[1..].iter().all(|d| d.degraded == Some(Degraded::DroppedStale)));
    assert!(d.iter().all(|d| d.live.unwrap().source_id == 7 && d.live.unwrap().decided_ns > 0));
    // The survivor is the newest.
    assert_eq!(r.live.next(&mut r.ledger).unwrap().input.id, "3");
    assert_eq!(r.live.dropped, 2);
    r.finish();
}

#[test]
fn queue_keeps_its_depth_in_order_and_drops_the_oldest() {
    let mut r = rig(StalePolicy::Queue, 2, 5000);
    for id in 0..5 {
        r.send(header(1, id));
    }
    r.receive();
    r.live.enforce(&mut r.ledger, monotonic_ns());
    assert_eq!(r.live.waiting(), 2);
    let d = r.emit(monotonic_ns());
    assert_eq!(d.iter().map(|d| d.live.unwrap().frame_id).collect::<Vec<_>>(), [0, 1, 2]);
    assert!(d.iter().all(|d| d.detail.as_deref() == Some("the queue of 2 waiting frames was full")));
    assert_eq!(r.live.next(&mut r.ledger).unwrap().input.id, "3");
    assert_eq!(r.live.next(&mut r.ledger).unwrap().input.id, "4");
    r.finish();
}

#[test]
fn a_bad_header_or_a_repeated_id_is_bad_input_and_the_held_id_stays_held() {
    let mut r = rig(StalePolicy::Queue, 4, 5000);
    r.send(header(2, 10));
    let mut bad = header(2, 11);
    bad.command = 9;
    r.send(bad);
    let mut future = header(2, 12);
    future.capture_ns += 60_000_000_000;
    r.send(future);
    r.send(header(2, 10));
    r.receive();
    let d = r.emit(monotonic_ns());
    let why: Vec<(u64, String)> =
        d.iter().map(|d| (d.live.unwrap().frame_id, d.detail.clone().unwrap())).collect();
    assert_eq!(why.len(), 3, "{why:?}");
    assert!(why[0].0 == 11 && why[0].1.contains("command 9"), "{why:?}");
    assert!(why[1].0 == 12 && why[1].1.contains("capture_ns"), "{why:?}");
    assert!(why[2].0 == 10 && why[2].1.contains("already in the pipeline"), "{why:?}");
    assert!(d.iter().all(|d| d.degraded == Some(Degraded::BadInput)));
    // The client's own capture time is in the record, even when it did not set the deadline.
    assert_eq!(d[1].live.unwrap().capture_ns, future.capture_ns);
    // The first frame 10 still holds its id: a third copy is refused too.
    r.send(header(2, 10));
    r.receive();
    let d = r.emit(monotonic_ns());
    assert!(d[0].detail.as_deref().unwrap().contains("already in the pipeline"));
    // Once frame 10 is answered its id may come again.
    let ten = r.live.next(&mut r.ledger).unwrap();
    r.ledger.bad_input(ten.frame_id, "answered");
    assert_eq!(r.emit(monotonic_ns()).len(), 1);
    r.send(header(2, 10));
    r.receive();
    assert_eq!(r.live.waiting(), 1);
    r.finish();
}

#[test]
fn a_repeated_id_is_answered_as_the_repeat_and_the_frame_as_itself() {
    let mut r = rig(StalePolicy::Queue, 4, 5000);
    r.send(header(4, 10));
    r.send(header(4, 10));
    r.receive();
    let repeat = r.emit(monotonic_ns());
    assert_eq!(repeat.len(), 1);
    let stamp = repeat[0].live.unwrap();
    assert!(stamp.repeated && stamp.frame_id == 10, "{stamp:?}");
    let line = serde_json::to_value(&repeat[0]).unwrap();
    assert_eq!(line["repeated"], true);
    let ten = r.live.next(&mut r.ledger).unwrap();
    r.ledger.bad_input(ten.frame_id, "stands in for the frame's answer");
    let own = r.emit(monotonic_ns());
    assert!(!own[0].live.unwrap().repeated);
    assert!(serde_json::to_value(&own[0]).unwrap().get("repeated").is_none(), "written only when true");
    r.finish();
}

#[test]
fn frames_a_source_numbered_but_never_read_are_counted() {
    let mut r = rig(StalePolicy::Queue, 4, 5000);
    let numbered = |id: u64, n: u32| CameraFrameHeader { sequence: n, ..header(9, id) };
    // Sent 1 to 5; 3 and 4 never reached the queue (as a flood pushes them out).
    for (id, n) in [(0, 1), (1, 2), (4, 5)] {
        r.send(numbered(id, n));
    }
    r.receive();
    assert_eq!(r.live.lost_before_read, 2);
    // A client that starts counting again, and one that does not count, add nothing.
    r.send(numbered(10, 1));
    r.send(header(5, 0));
    r.receive();
    assert_eq!(r.live.lost_before_read, 2);
    // The number is echoed in the frame's decision.
    let first = r.live.next(&mut r.ledger).unwrap();
    r.ledger.bad_input(first.frame_id, "stands in for the frame's answer");
    let d = r.emit(monotonic_ns());
    assert_eq!(d[0].live.unwrap().send_sequence, 1);
    assert_eq!(serde_json::to_value(&d[0]).unwrap()["send_sequence"], 1);
    r.finish();
}

#[test]
fn decisions_are_numbered_for_the_instance_and_for_each_source() {
    let mut r = rig(StalePolicy::Queue, 4, 5000);
    for (source, id) in [(1, 0), (2, 0), (1, 1)] {
        r.send(header(source, id));
    }
    r.receive();
    while let Some(a) = r.live.next(&mut r.ledger) {
        r.ledger.bad_input(a.frame_id, "stands in for the frame's answer");
    }
    let d = r.emit(monotonic_ns());
    let numbers: Vec<(u64, u64, u64)> =
        d.iter().map(|d| d.live.unwrap()).map(|l| (l.source_id, l.sequence, l.source_sequence)).collect();
    // Source 1's second decision is its number 1, whatever came between: a client that
    // reads 1 first knows it lost its 0, which the instance-wide 2 cannot say.
    assert_eq!(numbers, [(1, 0, 0), (2, 1, 0), (1, 2, 1)]);
    assert_eq!(serde_json::to_value(&d[2]).unwrap()["source_sequence"], 1);
    r.finish();
}

#[test]
fn a_frame_that_waits_past_its_deadline_is_answered_deadline_and_a_stop_answers_the_rest() {
    let mut r = rig(StalePolicy::Queue, 4, 2000);
    let mut old = header(3, 0);
    old.capture_ns = monotonic_ns().saturating_sub(10_000_000_000);
    r.send(old);
    r.send(header(3, 1));
    r.receive();
    r.live.enforce(&mut r.ledger, monotonic_ns());
    let d = r.emit(monotonic_ns());
    assert_eq!(d.len(), 1);
    assert_eq!(d[0].degraded, Some(Degraded::Deadline));
    assert_eq!(d[0].live.unwrap().frame_id, 0);
    // The server stops: what waits is dropped, and every admitted frame is decided.
    r.live.drop_all(&mut r.ledger, "the server is stopping");
    r.ledger.expire_all();
    let d = r.emit(monotonic_ns());
    assert_eq!(d.len(), 1);
    assert_eq!(d[0].detail.as_deref(), Some("the server is stopping"));
    assert_eq!(r.live.received, 2);
    r.finish();
}
