//! Across processes: the test binary re-executes itself as the child (selected by an
//! environment variable), so no extra binary is needed.
//!
//! * a tensor published by a child is read by the parent in place: values match and the data
//!   pointer lies inside the instance's /dev/shm segment (no copy);
//! * a SIGKILLed child's heartbeat deadline is detected, its node cleaned up (its dead
//!   subscriber no longer counted), and no file of the instance is left afterwards.

mod common;

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use dualpath_tensorbus::*;

const ROLE_ENV: &str = "DP_TENSORBUS_TEST_CHILD";
const INSTANCE_ENV: &str = "DP_TENSORBUS_TEST_INSTANCE";
const FRAMES: u64 = 3;
const N: usize = 256;
const D: usize = 1024; // 1 MiB per tensor, 4 tensors per frame
const HEARTBEAT_DEADLINE: Duration = Duration::from_millis(300);

fn spawn_child(test: &str, role: &str, instance: &InstanceId) -> Child {
    Command::new(std::env::current_exe().unwrap())
        .args([test, "--exact", "--nocapture", "--test-threads=1"])
        .env(ROLE_ENV, role)
        .env(INSTANCE_ENV, instance.as_str())
        .stdout(Stdio::null())
        .spawn()
        .expect("re-exec the test binary as the child")
}

/// `Some(instance)` when this process is the child for `role`.
fn child_instance(role: &str) -> Option<InstanceId> {
    (std::env::var(ROLE_ENV).ok()? == role)
        .then(|| InstanceId::new(&std::env::var(INSTANCE_ENV).unwrap()).unwrap())
}

/// As the child for `role`: runs `child` and returns `None`. As the test: logging on, and a
/// fresh instance named after `prefix`.
fn test_instance(role: &str, child: fn(&InstanceId), prefix: &str) -> Option<InstanceId> {
    if let Some(id) = child_instance(role) {
        child(&id);
        return None;
    }
    common::init_tracing();
    Some(common::instance(prefix))
}

fn value(frame: u64, tensor: usize, i: usize) -> f32 {
    (frame as usize * 10_000_000 + tensor * 1_000_000 + i) as f32
}

fn run_publisher_child(id: &InstanceId) {
    let bus = Bus::open(id, StageId::Encoder, BusOptions::default()).unwrap();
    let publisher = TensorPublisher::new(&bus, Topic::Features, 4 * N * D * 4).unwrap();
    let control = MessageSubscriber::<ControlMessage>::new(&bus, Topic::Control).unwrap();
    let specs: Vec<_> = ["embeds", "deepstack0", "deepstack1", "deepstack2"]
        .iter()
        .map(|n| TensorSpec::new(n, DType::F32, &[N, D]))
        .collect();
    for frame in 0..FRAMES {
        let mut s = publisher.loan(frame, &specs).unwrap();
        for t in 0..4 {
            for (i, x) in s.tensor_mut::<f32>(t).unwrap().iter_mut().enumerate() {
                *x = value(frame, t, i);
            }
        }
        assert_eq!(s.send().unwrap(), 1, "the parent's subscriber is connected");
    }
    assert_eq!(publisher.stats().bytes_copied(), 0, "written in place");
    // Stay alive (keeping the segment) until the parent has read everything.
    let ack = control.receive_timeout(Duration::from_secs(20)).unwrap();
    assert_eq!(ack.and_then(|m| m.kind()), Some(ControlKind::Shutdown));
}

#[test]
fn cross_process_round_trip_is_zero_copy() {
    const TEST: &str = "cross_process_round_trip_is_zero_copy";
    let Some(id) = test_instance("publisher", run_publisher_child, "xproc") else { return };
    {
        let bus = Bus::open(&id, StageId::Arbiter, BusOptions::default()).unwrap();
        let features = TensorSubscriber::new(&bus, Topic::Features).unwrap();
        let control = MessagePublisher::<ControlMessage>::new(&bus, Topic::Control).unwrap();
        let mut child = spawn_child(TEST, "publisher", &id);

        for frame in 0..FRAMES {
            let s = features.receive_timeout(Duration::from_secs(20)).unwrap().expect("frame from the child");
            assert_eq!(s.frame_id(), frame);
            assert_eq!(s.len(), 4);
            assert!(s.hop_ns() < 5_000_000_000, "hop {} ns", s.hop_ns());
            for t in 0..4 {
                let v: &[f32] = s.as_slice(t).unwrap();
                assert_eq!(v.len(), N * D);
                assert_eq!(v.as_ptr() as usize % TENSOR_ALIGN, 0);
                // Spot-check, then the full tensor.
                assert_eq!(v[12_345], value(frame, t, 12_345));
                assert!(v.iter().enumerate().all(|(i, &x)| x == value(frame, t, i)));
                common::assert_in_instance_shm(v.as_ptr() as usize, v.len() * 4, &id);
            }
        }
        assert_eq!(features.stats().bytes_copied(), 0, "read in place");
        assert_eq!(features.stats().snapshot().bytes_viewed, FRAMES * (4 * N * D * 4) as u64);

        control.send(ControlMessage::new(ControlKind::Shutdown, None, 0, 0)).unwrap();
        let status = child.wait().unwrap();
        assert!(status.success(), "child failed: {status}");
    }
    common::assert_no_files(&id);
}

fn run_heartbeat_child(id: &InstanceId) {
    let options = BusOptions { heartbeat_deadline: HEARTBEAT_DEADLINE, ..BusOptions::default() };
    let bus = Bus::open(id, StageId::Arbiter, options).unwrap();
    // A subscriber that will die with the process: cleanup must remove it.
    let _features = TensorSubscriber::new(&bus, Topic::Features).unwrap();
    let hb = Heartbeater::new(&bus).unwrap();
    assert_eq!(hb.deadline(), Some(HEARTBEAT_DEADLINE));
    let start = Instant::now();
    let mut frame = 0;
    // Beat until killed (the parent SIGKILLs us); give up after 20 s.
    while start.elapsed() < Duration::from_secs(20) {
        hb.beat(StageState::Busy, Some(frame)).unwrap();
        frame += 1;
        std::thread::sleep(HEARTBEAT_DEADLINE / 6);
    }
}

#[test]
fn killed_stage_is_detected_by_deadline_and_cleaned_up() {
    const TEST: &str = "killed_stage_is_detected_by_deadline_and_cleaned_up";
    let Some(id) = test_instance("heartbeat", run_heartbeat_child, "xkill") else { return };
    {
        let options = BusOptions { heartbeat_deadline: HEARTBEAT_DEADLINE, ..BusOptions::default() };
        let bus = Bus::open(&id, StageId::Supervisor, options).unwrap();
        let mut monitor = HealthMonitor::new(&bus, &[StageId::Arbiter]).unwrap();
        let features = TensorPublisher::new(&bus, Topic::Features, 4096).unwrap();
        let spec = [TensorSpec::new("embeds", DType::F32, &[1])];
        let mut child = spawn_child(TEST, "heartbeat", &id);

        // Child starting: wait for its first beats.
        let t0 = Instant::now();
        let mut beats = 0;
        while beats < 3 {
            assert!(t0.elapsed() < Duration::from_secs(20), "no heartbeat from the child");
            for e in monitor.wait(Duration::from_secs(1)).unwrap() {
                if let HealthEvent::Beat(hb) = e {
                    assert_eq!(hb.stage(), Some(StageId::Arbiter));
                    assert_eq!(hb.pid, child.id());
                    assert_eq!(hb.state(), Some(StageState::Busy));
                    beats += 1;
                }
            }
        }
        monitor.reset(StageId::Arbiter);
        assert_eq!(features.loan(0, &spec).unwrap().send().unwrap(), 1, "child subscriber connected");

        child.kill().unwrap();
        child.wait().unwrap(); // reaped: no zombie holds the node lock
        let killed = Instant::now();

        let (mut missed, mut cleaned, mut dead) = (None, 0, false);
        while killed.elapsed() < Duration::from_secs(5) && !(missed.is_some() && cleaned > 0 && dead) {
            for e in monitor.wait(Duration::from_millis(500)).unwrap() {
                match e {
                    HealthEvent::MissedDeadline { stage, silent_for } => {
                        assert_eq!(stage, StageId::Arbiter);
                        assert!(silent_for >= HEARTBEAT_DEADLINE);
                        missed = Some(killed.elapsed());
                    }
                    HealthEvent::Cleaned(r) => cleaned += r.cleaned,
                    HealthEvent::NotifierDead { stage } => {
                        assert_eq!(stage, StageId::Arbiter);
                        dead = true;
                    }
                    _ => {}
                }
            }
        }
        let missed = missed.expect("missed heartbeat deadline detected");
        assert!(missed < HEARTBEAT_DEADLINE * 3, "detected after {missed:?}");
        assert!(cleaned >= 1, "dead node cleaned");
        assert!(dead, "dead-notifier event received after cleanup");
        assert!(bus.list_nodes().unwrap().iter().all(|n| n.alive), "no dead node left");
        // The dead subscriber is no longer counted.
        assert_eq!(features.loan(1, &spec).unwrap().send().unwrap(), 0);

        // Restart: the new process reattaches to the same services (open_or_create) and is
        // watched again after a reset.
        monitor.reset(StageId::Arbiter);
        let mut restarted = spawn_child(TEST, "heartbeat", &id);
        let t1 = Instant::now();
        let mut new_pid_seen = false;
        while !new_pid_seen {
            assert!(t1.elapsed() < Duration::from_secs(20), "no heartbeat from the restarted child");
            for e in monitor.wait(Duration::from_secs(1)).unwrap() {
                match e {
                    HealthEvent::Beat(hb) if hb.pid == restarted.id() => new_pid_seen = true,
                    HealthEvent::MissedDeadline { .. } => panic!("restarted stage reported missing"),
                    _ => {}
                }
            }
        }
        assert_eq!(features.loan(2, &spec).unwrap().send().unwrap(), 1, "restarted subscriber connected");
        restarted.kill().unwrap();
        restarted.wait().unwrap();
        assert!(monitor.cleanup_dead_nodes().unwrap().cleaned >= 1);
    }
    common::assert_no_files(&id);
}
