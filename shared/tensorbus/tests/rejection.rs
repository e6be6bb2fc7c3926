//! Every header corruption class is rejected with its reason (crafted through the raw,
//! unvalidated publisher path that fault injection uses), never a panic or an out-of-bounds
//! read; valid messages after a rejected one still arrive.

mod common;

use std::time::Duration;

use dualpath_scot::DecodePath;
use dualpath_tensorbus::*;

const WAIT: Duration = Duration::from_secs(2);

// Field order is drop order: ports before the bus, so the bus sees it was the last node.
struct Rig {
    publisher: TensorPublisher,
    subscriber: TensorSubscriber,
    _bus: Bus,
    id: InstanceId,
}

fn rig(tag: &str) -> Rig {
    common::init_tracing();
    let id = common::instance(tag);
    let bus = Bus::open(&id, StageId::Encoder, BusOptions::default()).unwrap();
    let publisher = TensorPublisher::new(&bus, Topic::Features, 1 << 12).unwrap();
    let subscriber = TensorSubscriber::new(&bus, Topic::Features).unwrap();
    Rig { id, _bus: bus, publisher, subscriber }
}

fn specs() -> Vec<TensorSpec> {
    vec![TensorSpec::new("embeds", DType::F32, &[4, 8]), TensorSpec::new("deepstack0", DType::F32, &[4, 8])]
}

/// A correct header + payload for `specs()` at `frame`, written through the raw path.
fn good_header(rig: &Rig, frame: u64) -> (TensorHeader, usize) {
    let (table, len, count) = layout(&specs()).unwrap();
    let h = TensorHeader {
        frame_id: frame,
        producer_id: rig.publisher.producer_id(),
        stage: StageId::Encoder.code(),
        tensor_count: count,
        payload_len: len as u64,
        start_ns: 1,
        end_ns: 2,
        tensors: table,
        ..TensorHeader::default()
    };
    (h, len)
}

fn send_raw(rig: &Rig, frame: u64, payload_len: Option<usize>, corrupt: impl FnOnce(&mut TensorHeader)) {
    let (mut h, len) = good_header(rig, frame);
    corrupt(&mut h);
    let mut s = rig.publisher.loan_raw(payload_len.unwrap_or(len)).unwrap();
    *s.header_mut() = h;
    s.payload_mut().fill(0);
    s.send().unwrap();
}

fn expect_rejected(rig: &Rig) -> RejectedMessage {
    match rig.subscriber.receive_timeout(WAIT) {
        Err(RecvError::Rejected(r)) => r,
        Ok(Some(s)) => panic!("accepted a corrupt message: {:?}", s.header()),
        Ok(None) => panic!("nothing arrived"),
        Err(e) => panic!("transport error: {e}"),
    }
}

#[test]
fn each_corruption_class_is_rejected_with_its_reason() {
    let rig = rig("rej-classes");
    type Case = (&'static str, Option<usize>, Box<dyn Fn(&mut TensorHeader)>, fn(&RejectedMessage) -> bool);
    let cases: Vec<Case> = vec![
        ("magic", None, Box::new(|h| h.magic = 0xdead_beef), |r| {
            matches!(r, RejectedMessage::BadMagic { found: 0xdead_beef, .. })
        }),
        ("version", None, Box::new(|h| h.version = FORMAT_VERSION + 1), |r| {
            matches!(r, RejectedMessage::UnsupportedVersion { found, supported }
                if *found == FORMAT_VERSION + 1 && *supported == FORMAT_VERSION)
        }),
        ("header size", None, Box::new(|h| h.header_size = 64), |r| {
            matches!(r, RejectedMessage::HeaderSizeMismatch { found: 64, .. })
        }),
        ("zero tensors", None, Box::new(|h| h.tensor_count = 0), |r| {
            matches!(r, RejectedMessage::BadTensorCount { found: 0, .. })
        }),
        ("too many tensors", None, Box::new(|h| h.tensor_count = 9), |r| {
            matches!(r, RejectedMessage::BadTensorCount { found: 9, .. })
        }),
        ("dtype", None, Box::new(|h| h.tensors[1].dtype = 77), |r| {
            matches!(r, RejectedMessage::UnknownDType { index: 1, code: 77 })
        }),
        ("rank zero", None, Box::new(|h| h.tensors[0].rank = 0), |r| {
            matches!(r, RejectedMessage::BadRank { index: 0, rank: 0, .. })
        }),
        ("rank too big", None, Box::new(|h| h.tensors[0].rank = 7), |r| {
            matches!(r, RejectedMessage::BadRank { index: 0, rank: 7, .. })
        }),
        ("shape beyond rank", None, Box::new(|h| h.tensors[0].shape[3] = 2), |r| {
            matches!(r, RejectedMessage::ShapeBeyondRank { index: 0, axis: 3, .. })
        }),
        ("shape product", None, Box::new(|h| h.tensors[1].shape[0] = 5), |r| {
            matches!(r, RejectedMessage::ShapeLengthMismatch { index: 1, expected: 160, byte_len: 128, .. })
        }),
        (
            "shape overflow",
            None,
            Box::new(|h| {
                h.tensors[0].shape[0] = u64::MAX;
            }),
            |r| matches!(r, RejectedMessage::ShapeOverflow { index: 0 }),
        ),
        ("byte length", None, Box::new(|h| h.tensors[0].byte_len = 132), |r| {
            matches!(r, RejectedMessage::ShapeLengthMismatch { index: 0, .. })
        }),
        ("dtype vs length", None, Box::new(|h| h.tensors[0].dtype = DType::F64.code()), |r| {
            matches!(r, RejectedMessage::ShapeLengthMismatch { index: 0, dtype_size: 8, .. })
        }),
        ("misaligned offset", None, Box::new(|h| h.tensors[1].offset = 132), |r| {
            matches!(r, RejectedMessage::MisalignedOffset { index: 1, offset: 132, .. })
        }),
        ("overlap", None, Box::new(|h| h.tensors[1].offset = 64), |r| {
            matches!(r, RejectedMessage::Overlap { index: 1, offset: 64, prev_end: 128 })
        }),
        (
            "out of bounds",
            None,
            Box::new(|h| {
                h.tensors[1].offset = 1 << 40;
            }),
            |r| matches!(r, RejectedMessage::OutOfBounds { index: 1, .. }),
        ),
        (
            "offset + len overflow",
            None,
            Box::new(|h| {
                h.tensors[1].offset = u64::MAX - 63;
            }),
            |r| {
                matches!(
                    r,
                    RejectedMessage::ShapeOverflow { index: 1 }
                        | RejectedMessage::OutOfBounds { index: 1, .. }
                )
            },
        ),
        ("header payload length", None, Box::new(|h| h.payload_len = 4096), |r| {
            matches!(r, RejectedMessage::PayloadLengthMismatch { header: 4096, actual: 256, .. })
        }),
        ("short payload", Some(200), Box::new(|_| {}), |r| {
            matches!(r, RejectedMessage::OutOfBounds { index: 1, payload_len: 200, .. })
        }),
        ("trailing bytes", Some(300), Box::new(|h| h.payload_len = 300), |r| {
            matches!(r, RejectedMessage::PayloadLengthMismatch { actual: 300, tensors_end: 256, .. })
        }),
        ("stale table entry", None, Box::new(|h| h.tensors[5].rank = 1), |r| {
            matches!(r, RejectedMessage::StaleTableEntry { index: 5 })
        }),
        (
            "timestamps",
            None,
            Box::new(|h| {
                h.start_ns = 10;
                h.end_ns = 5;
            }),
            |r| matches!(r, RejectedMessage::BadTimestamps { start_ns: 10, end_ns: 5 }),
        ),
        ("producer id", None, Box::new(|h| h.producer_id ^= 1), |r| {
            matches!(r, RejectedMessage::ProducerMismatch { .. })
        }),
    ];
    for (frame, (what, payload_len, corrupt, check)) in cases.into_iter().enumerate() {
        send_raw(&rig, frame as u64, payload_len, corrupt);
        let reason = expect_rejected(&rig);
        assert!(check(&reason), "{what}: unexpected reason {reason:?}");
        // The reason renders as a readable message (it is what gets logged).
        assert!(!reason.to_string().is_empty());
    }
    assert_eq!(rig.subscriber.stats().snapshot().rejected, 23);
    assert_eq!(rig.subscriber.stats().snapshot().samples_received, 0);

    // A valid message after all that still arrives.
    send_raw(&rig, 1000, None, |_| {});
    let ok = rig.subscriber.receive_timeout(WAIT).unwrap().expect("valid message");
    assert_eq!(ok.frame_id(), 1000);
    assert_eq!(ok.as_slice::<f32>(1).unwrap(), &[0.0; 32]);
    drop(ok);
    let id = rig.id.clone();
    drop(rig);
    common::assert_no_files(&id);
}

#[test]
fn non_monotonic_frame_ids_are_rejected_per_producer() {
    let rig = rig("rej-mono");
    let spec = [TensorSpec::new("embeds", DType::F32, &[2])];
    let send = |frame| rig.publisher.loan(frame, &spec).unwrap().send().unwrap();

    send(3);
    assert_eq!(rig.subscriber.receive_timeout(WAIT).unwrap().unwrap().frame_id(), 3);
    send(3); // replayed
    assert!(matches!(expect_rejected(&rig), RejectedMessage::NonMonotonicFrame { frame_id: 3, last: 3, .. }));
    send(2); // went back
    assert!(matches!(expect_rejected(&rig), RejectedMessage::NonMonotonicFrame { frame_id: 2, last: 3, .. }));
    send(4);
    assert_eq!(rig.subscriber.receive_timeout(WAIT).unwrap().unwrap().frame_id(), 4);

    // A second producer (a restarted stage, after its predecessor is gone: one publisher per
    // topic) starts its own sequence: frame 4 is fine there.
    let first = rig.publisher.producer_id();
    drop(rig.publisher);
    let bus2 = Bus::open(&rig.id, StageId::Encoder, BusOptions::default()).unwrap();
    let restarted = TensorPublisher::new(&bus2, Topic::Features, 4096).unwrap();
    assert_ne!(restarted.producer_id(), first);
    restarted.loan(4, &spec).unwrap().send().unwrap();
    assert_eq!(rig.subscriber.receive_timeout(WAIT).unwrap().unwrap().frame_id(), 4);
    drop((restarted, bus2));
    let Rig { subscriber, _bus, id, .. } = rig;
    drop((subscriber, _bus));
    common::assert_no_files(&id);
}

#[test]
fn corrupt_fixed_messages_are_rejected() {
    let (id, bus) = common::joined("rej-fixed", StageId::Supervisor);
    let sub = MessageSubscriber::<DecoderAnswer>::new(&bus, Topic::FastAnswer).unwrap();
    let publ = MessagePublisher::<DecoderAnswer>::new(&bus, Topic::FastAnswer).unwrap();
    let good = |f| DecoderAnswer::new(f, DecodePath::Fast, ReportStatus::Ok, "straight, keep", 3, 1, 2);

    let mut m = good(0);
    m.magic = 1;
    publ.send(m).unwrap();
    assert!(matches!(sub.receive_timeout(WAIT), Err(RecvError::Rejected(RejectedMessage::BadMagic { .. }))));

    let mut m = good(1);
    *m.text.raw_parts_mut().0 = 100_000;
    publ.send(m).unwrap();
    assert!(matches!(
        sub.receive_timeout(WAIT),
        Err(RecvError::Rejected(RejectedMessage::TextTooLong { .. }))
    ));

    let mut m = good(2);
    m.text.raw_parts_mut().1[0] = 0xc3; // truncated 2-byte sequence
    publ.send(m).unwrap();
    assert!(matches!(
        sub.receive_timeout(WAIT),
        Err(RecvError::Rejected(RejectedMessage::TextNotUtf8 { .. }))
    ));

    publ.send(good(5)).unwrap();
    assert_eq!(sub.receive_timeout(WAIT).unwrap().unwrap().frame_id, 5);
    publ.send(good(5)).unwrap();
    assert!(matches!(
        sub.receive_timeout(WAIT),
        Err(RecvError::Rejected(RejectedMessage::NonMonotonicFrame { frame_id: 5, last: 5, .. }))
    ));
    assert_eq!(sub.rejected(), 4);
    drop((sub, publ, bus));
    common::assert_no_files(&id);
}
