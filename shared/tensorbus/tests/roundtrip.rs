//! In-process round trips: tensors (in place, aligned, multi-tensor, growing), fixed
//! messages, copy accounting, instance isolation and cleanup of the instance's files.

mod common;

use std::time::Duration;

use dualpath_scot::DecodePath;
use dualpath_tensorbus::*;

const WAIT: Duration = Duration::from_secs(2);

fn feature_specs(n: usize, d: usize) -> Vec<TensorSpec> {
    vec![
        TensorSpec::new("embeds", DType::F32, &[n, d]),
        TensorSpec::new("deepstack0", DType::F32, &[n, d]),
        TensorSpec::new("deepstack1", DType::F32, &[n, d]),
        TensorSpec::new("deepstack2", DType::F32, &[n, d]),
    ]
}

#[test]
fn four_feature_maps_travel_in_one_sample_and_are_read_in_place() {
    common::init_tracing();
    let id = common::instance("rt-features");
    {
        let enc = Bus::open(&id, StageId::Encoder, BusOptions::default()).unwrap();
        let arb = Bus::open(&id, StageId::Arbiter, BusOptions::default()).unwrap();
        let fast = Bus::open(&id, StageId::FastDecoder, BusOptions::default()).unwrap();
        let publisher = TensorPublisher::new(&enc, Topic::Features, 1 << 16).unwrap();
        let sub_a = TensorSubscriber::new(&arb, Topic::Features).unwrap();
        let sub_f = TensorSubscriber::new(&fast, Topic::Features).unwrap();

        let (n, d) = (13, 37); // odd sizes: every tensor but the first needs padding
        let mut sample = publisher.loan(5, &feature_specs(n, d)).unwrap();
        for t in 0..4 {
            let view = sample.tensor_mut::<f32>(t).unwrap();
            assert_eq!(view.len(), n * d);
            assert_eq!(view.as_ptr() as usize % TENSOR_ALIGN, 0);
            for (i, x) in view.iter_mut().enumerate() {
                *x = (t * 100_000 + i) as f32;
            }
        }
        assert_eq!(sample.send().unwrap(), 2, "delivered to both subscribers");

        let a = sub_a.receive_timeout(WAIT).unwrap().expect("arbiter got the frame");
        let f = sub_f.receive_timeout(WAIT).unwrap().expect("fast decoder got the frame");
        for s in [&a, &f] {
            assert_eq!(s.frame_id(), 5);
            assert_eq!(s.len(), 4);
            assert_eq!(s.header().stage, StageId::Encoder.code());
            assert!(s.header().end_ns >= s.header().start_ns);
            for t in 0..4 {
                let view = s.tensor(t).unwrap();
                assert_eq!(view.shape(), vec![n, d]);
                assert_eq!(view.dtype(), DType::F32);
                let v: &[f32] = view.as_slice().unwrap();
                assert_eq!(v.as_ptr() as usize % TENSOR_ALIGN, 0);
                assert!(v.iter().enumerate().all(|(i, &x)| x == (t * 100_000 + i) as f32));
                common::assert_in_instance_shm(v.as_ptr() as usize, n * d * 4, &id);
            }
            assert_eq!(s.tensor(0).unwrap().name(), "embeds");
            assert_eq!(s.tensor(3).unwrap().name(), "deepstack2");
        }
        // Both consumers read the very same bytes: same offset inside the segment.
        let off_a = a.as_slice::<f32>(2).unwrap().as_ptr() as usize - a.payload().as_ptr() as usize;
        let off_f = f.as_slice::<f32>(2).unwrap().as_ptr() as usize - f.payload().as_ptr() as usize;
        assert_eq!(off_a, off_f);

        // In-place reads copy nothing; an explicit copy is counted.
        assert_eq!(sub_a.stats().bytes_copied(), 0);
        assert_eq!(publisher.stats().bytes_copied(), 0);
        let owned = a.tensor(1).unwrap().to_vec::<f32>().unwrap();
        assert_eq!(owned.len(), n * d);
        assert_eq!(sub_a.stats().bytes_copied(), (n * d * 4) as u64);
        let snap = sub_a.stats().snapshot();
        assert_eq!(snap.samples_received, 1);
        assert_eq!(snap.bytes_viewed, a.payload().len() as u64);
        assert_eq!(publisher.stats().snapshot().samples_sent, 1);

        // Typed access with the wrong dtype is an error, not a reinterpretation.
        assert!(matches!(a.as_slice::<i64>(0), Err(BusError::DTypeMismatch { .. })));
        assert!(matches!(a.tensor(4), Err(BusError::NoSuchTensor { index: 4, count: 4 })));
    }
    common::assert_no_files(&id);
}

#[test]
fn mixed_dtypes_write_from_and_growth_beyond_the_initial_size() {
    let id = common::instance("rt-grow");
    {
        let pre = Bus::open(&id, StageId::Preprocess, BusOptions::default()).unwrap();
        let enc = Bus::open(&id, StageId::Encoder, BusOptions::default()).unwrap();
        // Initial guess 4 KiB; the third frame needs ~4 MiB: the segment must grow.
        let publisher = TensorPublisher::new(&pre, Topic::Pixels, 4096).unwrap();
        let sub = TensorSubscriber::new(&enc, Topic::Pixels).unwrap();
        for (frame, patches) in [(0u64, 4usize), (1, 64), (2, 700)] {
            let specs = [
                TensorSpec::new("pixel_values", DType::F32, &[patches, 1536]),
                TensorSpec::new("grid_thw", DType::I64, &[1, 3]),
            ];
            let mut s = publisher.loan(frame, &specs).unwrap();
            let src: Vec<f32> = (0..patches * 1536).map(|i| i as f32 * 0.5).collect();
            s.write_from(0, &src).unwrap();
            s.tensor_mut::<i64>(1).unwrap().copy_from_slice(&[1, patches as i64, 1536]);
            assert!(matches!(s.write_from(0, &src[1..]), Err(BusError::Layout(_))));
            s.send().unwrap();

            let r = sub.receive_timeout(WAIT).unwrap().expect("frame arrives");
            assert_eq!(r.frame_id(), frame);
            assert_eq!(r.as_slice::<f32>(0).unwrap(), &src[..]);
            assert_eq!(r.as_slice::<i64>(1).unwrap(), &[1, patches as i64, 1536]);
            assert_eq!(r.header().sequence, frame);
        }
        let copied: usize = [4usize, 64, 700].iter().map(|p| p * 1536 * 4).sum();
        assert_eq!(publisher.stats().bytes_copied(), copied as u64);
    }
    common::assert_no_files(&id);
}

#[test]
fn split_borrows_write_all_tensors_at_once() {
    let id = common::instance("rt-split");
    let bus = Bus::open(&id, StageId::Encoder, BusOptions::default()).unwrap();
    let publisher = TensorPublisher::new(&bus, Topic::Features, 1 << 12).unwrap();
    let sub = TensorSubscriber::new(&bus, Topic::Features).unwrap();
    let mut s = publisher.loan(0, &feature_specs(3, 5)).unwrap();
    for (i, (desc, bytes)) in s.tensors_bytes_mut().into_iter().enumerate() {
        assert_eq!(desc.byte_len as usize, bytes.len());
        cast_slice_mut::<f32>(bytes).fill(i as f32);
    }
    s.send().unwrap();
    let r = sub.receive_timeout(WAIT).unwrap().unwrap();
    for i in 0..4 {
        assert!(r.as_slice::<f32>(i).unwrap().iter().all(|&x| x == i as f32));
    }
}

#[test]
fn fixed_messages_round_trip() {
    let id = common::instance("rt-fixed");
    {
        let sup = Bus::open(&id, StageId::Supervisor, BusOptions::default()).unwrap();
        let arb = Bus::open(&id, StageId::Arbiter, BusOptions::default()).unwrap();
        let slow = Bus::open(&id, StageId::SlowDecoder, BusOptions::default()).unwrap();

        let p_sub = MessageSubscriber::<PComplex>::new(&sup, Topic::PComplex).unwrap();
        let p_pub = MessagePublisher::<PComplex>::new(&arb, Topic::PComplex).unwrap();
        p_pub.send(PComplex::new(9, 0.91, 10, 20)).unwrap();
        let got = p_sub.receive_timeout(WAIT).unwrap().unwrap();
        assert_eq!(got.frame_id, 9);
        assert_eq!(got.p_complex, 0.91);

        let a_sub = MessageSubscriber::<DecoderAnswer>::new(&sup, Topic::SlowAnswer).unwrap();
        let a_pub = MessagePublisher::<DecoderAnswer>::new(&slow, Topic::SlowAnswer).unwrap();
        let text =
            "scene: rain\nagents: none\nrule: yield\nplan: slow\nrisk: low\naction: straight, decelerate";
        a_pub.send(DecoderAnswer::new(9, DecodePath::Slow, ReportStatus::Ok, text, 42, 1, 2)).unwrap();
        let ans = a_sub.receive_timeout(WAIT).unwrap().unwrap();
        assert_eq!(ans.text.as_str().unwrap(), text);
        assert_eq!(ans.route(), Some(DecodePath::Slow));
        assert_eq!(ans.tokens, 42);

        let f_sub = MessageSubscriber::<FrameTask>::new(&slow, Topic::Tasks).unwrap();
        let f_pub = MessagePublisher::<FrameTask>::new(&sup, Topic::Tasks).unwrap();
        let line = r#"{"id": "f000123", "image": "images/f000123.png", "command": "left"}"#;
        f_pub.send(FrameTask::new(0, 1, 0, line).unwrap()).unwrap();
        assert_eq!(f_sub.receive_timeout(WAIT).unwrap().unwrap().line.as_str().unwrap(), line);

        let c_sub = MessageSubscriber::<ControlMessage>::new(&slow, Topic::Control).unwrap();
        let c_pub = MessagePublisher::<ControlMessage>::new(&sup, Topic::Control).unwrap();
        c_pub.send(ControlMessage::new(ControlKind::Shutdown, None, 0, 0)).unwrap();
        let c = c_sub.receive_timeout(WAIT).unwrap().unwrap();
        assert_eq!(c.kind(), Some(ControlKind::Shutdown));
        assert!(c.is_for(StageId::SlowDecoder));

        // Nothing more queued: a bounded wait returns None (after waiting, not spinning).
        let t = std::time::Instant::now();
        assert!(p_sub.receive_timeout(Duration::from_millis(50)).unwrap().is_none());
        assert!(t.elapsed() >= Duration::from_millis(50));
    }
    common::assert_no_files(&id);
}

#[test]
fn two_instances_are_isolated() {
    let a = common::instance("iso-a");
    let b = common::instance("iso-b");
    let bus_a = Bus::open(&a, StageId::Encoder, BusOptions::default()).unwrap();
    let bus_b = Bus::open(&b, StageId::Encoder, BusOptions::default()).unwrap();
    let pub_a = TensorPublisher::new(&bus_a, Topic::Features, 4096).unwrap();
    let sub_a = TensorSubscriber::new(&bus_a, Topic::Features).unwrap();
    let pub_b = TensorPublisher::new(&bus_b, Topic::Features, 4096).unwrap();
    let sub_b = TensorSubscriber::new(&bus_b, Topic::Features).unwrap();
    assert_ne!(bus_a.service_name(Topic::Features), bus_b.service_name(Topic::Features));

    let spec = [TensorSpec::new("embeds", DType::F32, &[4])];
    let mut s = pub_a.loan(1, &spec).unwrap();
    s.tensor_mut::<f32>(0).unwrap().fill(1.0);
    assert_eq!(s.send().unwrap(), 1, "only instance a's subscriber is connected");
    let mut s = pub_b.loan(1, &spec).unwrap();
    s.tensor_mut::<f32>(0).unwrap().fill(2.0);
    s.send().unwrap();

    let ra = sub_a.receive_timeout(WAIT).unwrap().unwrap();
    let rb = sub_b.receive_timeout(WAIT).unwrap().unwrap();
    assert_eq!(ra.as_slice::<f32>(0).unwrap(), &[1.0; 4]);
    assert_eq!(rb.as_slice::<f32>(0).unwrap(), &[2.0; 4]);
    assert!(sub_a.try_receive().unwrap().is_none());
    assert!(sub_b.try_receive().unwrap().is_none());

    // Each instance's files carry its own prefix and none of the other's.
    let fa = instance_files(&a, &BusOptions::default()).unwrap();
    let fb = instance_files(&b, &BusOptions::default()).unwrap();
    assert!(!fa.is_empty() && !fb.is_empty());
    assert!(fa.iter().all(|f| !fb.contains(f)));
    // Instance a sees only its own nodes (3 would mean it saw b's too: each bus has 1).
    assert_eq!(bus_a.list_nodes().unwrap().len(), 1);
    drop((ra, rb, sub_a, pub_a, sub_b, pub_b, bus_a, bus_b));
    common::assert_no_files(&a);
    common::assert_no_files(&b);
}

#[test]
fn tensor_topics_and_fixed_topics_are_not_interchangeable() {
    let id = common::instance("rt-kind");
    let bus = Bus::open(&id, StageId::Arbiter, BusOptions::default()).unwrap();
    assert!(matches!(TensorPublisher::new(&bus, Topic::PComplex, 64), Err(BusError::Layout(_))));
    assert!(matches!(MessagePublisher::<PComplex>::new(&bus, Topic::Features), Err(BusError::Layout(_))));
    // Every topic has exactly one producer and at least one consumer, and names are unique.
    let names: std::collections::HashSet<_> = Topic::ALL.iter().map(|t| bus.service_name(*t)).collect();
    assert_eq!(names.len(), Topic::ALL.len());
    for t in Topic::ALL {
        assert!(!t.consumers().is_empty(), "{t} has no consumer");
        assert!(!t.consumers().contains(&t.producer()), "{t} consumes itself");
    }
    assert_eq!(
        Topic::consumed_by(StageId::Arbiter),
        vec![Topic::Features, Topic::Control, Topic::Session, Topic::Heartbeat(StageId::Supervisor)]
    );
}

#[test]
fn health_monitor_reports_beats_silence_and_recovery_in_process() {
    let id = common::instance("rt-health");
    {
        let deadline = Duration::from_millis(150);
        let options = BusOptions { heartbeat_deadline: deadline, ..BusOptions::default() };
        let sup = Bus::open(&id, StageId::Supervisor, options.clone()).unwrap();
        let enc = Bus::open(&id, StageId::Encoder, options).unwrap();
        let mut monitor = HealthMonitor::new(&sup, &[StageId::Encoder, StageId::Arbiter]).unwrap();
        let hb = Heartbeater::new(&enc).unwrap();

        hb.beat(StageState::Ready, None).unwrap();
        let events = monitor.wait(Duration::from_millis(100)).unwrap();
        let beat = events
            .iter()
            .find_map(|e| if let HealthEvent::Beat(b) = e { Some(*b) } else { None })
            .expect("a beat");
        assert_eq!(beat.stage(), Some(StageId::Encoder));
        assert_eq!(beat.state(), Some(StageState::Ready));
        assert_eq!(beat.pid, std::process::id());
        assert_eq!(beat.frame_id, u64::MAX);
        assert_eq!(monitor.last_beat(StageId::Encoder), Some(beat));

        // The arbiter never beats: reported once, after its deadline, and only once.
        let t = std::time::Instant::now();
        let mut missed = Vec::new();
        while t.elapsed() < Duration::from_millis(600) {
            hb.beat(StageState::Busy, Some(1)).unwrap();
            for e in monitor.wait(Duration::from_millis(40)).unwrap() {
                if let HealthEvent::MissedDeadline { stage, .. } = e {
                    missed.push((stage, t.elapsed()));
                }
            }
        }
        assert_eq!(missed.len(), 1, "{missed:?}");
        assert_eq!(missed[0].0, StageId::Arbiter);
        assert!(monitor.time_to_next_deadline().is_some(), "the encoder is still watched");

        // The encoder falls silent too, then recovers; a zero timeout just polls.
        std::thread::sleep(deadline + Duration::from_millis(20));
        let events = monitor.wait(Duration::ZERO).unwrap();
        assert!(
            events.iter().any(|e| matches!(e, HealthEvent::MissedDeadline { stage: StageId::Encoder, .. })),
            "encoder silence not reported: {events:?}"
        );
        assert_eq!(monitor.time_to_next_deadline(), None, "everyone reported missing");
        hb.beat(StageState::Ready, None).unwrap();
        let events = monitor.wait(Duration::from_millis(100)).unwrap();
        assert!(events.iter().any(|e| matches!(e, HealthEvent::Beat(_))));
        assert!(monitor.time_to_next_deadline().is_some(), "encoder re-armed");
        drop((hb, monitor));
    }
    common::assert_no_files(&id);
}

#[test]
fn purge_refuses_while_alive_and_cleans_after() {
    let id = common::instance("rt-purge");
    let options = BusOptions::default();
    let bus = Bus::open(&id, StageId::Encoder, options.clone()).unwrap();
    let publisher = TensorPublisher::new(&bus, Topic::Features, 4096).unwrap();
    assert!(!instance_files(&id, &options).unwrap().is_empty());
    assert!(matches!(purge_instance(&id, &options), Err(BusError::Cleanup { .. })));
    assert!(!instance_files(&id, &options).unwrap().is_empty(), "nothing removed while alive");
    assert_eq!(cleanup_dead_nodes(&id, &options).unwrap(), CleanupReport::default());
    drop((publisher, bus));
    assert_eq!(purge_instance(&id, &options).unwrap(), 0, "an orderly shutdown leaves nothing");
    common::assert_no_files(&id);
}
