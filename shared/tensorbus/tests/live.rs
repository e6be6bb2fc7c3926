//! The public services of a serving instance, in one process: what a client is owed when the
//! server goes away.

mod common;

use std::time::Duration;

use dualpath_tensorbus::{monotonic_ns, BusOptions, CameraSubscriber, DecisionMessage, DecisionPublisher};
use dualpath_tensorbus::{LiveClient, StageId};

fn decision(frame_id: u64) -> DecisionMessage {
    DecisionMessage::new(7, frame_id, 0, monotonic_ns(), &format!("{{\"frame_id\": {frame_id}}}")).unwrap()
}

#[test]
fn decisions_sent_before_the_server_exits_are_read_after_it_is_gone() {
    let (id, bus) = common::joined("live-gone", StageId::Supervisor);
    let frames = CameraSubscriber::new(bus.node(), &id).unwrap();
    let decisions = DecisionPublisher::new(bus.node(), &id).unwrap();
    // The client has never read when the server answers and stops.
    let client = LiveClient::connect(&id, &BusOptions::default(), 1 << 12).unwrap();
    for i in 0..3 {
        decisions.send(decision(i)).unwrap();
    }
    drop((decisions, frames, bus));
    for i in 0..3 {
        let d = client.decision_timeout(Duration::from_secs(2)).unwrap();
        assert_eq!(d.map(|d| d.frame_id), Some(i), "decision {i} after the server is gone");
    }
    assert!(client.try_decision().unwrap().is_none());
}
