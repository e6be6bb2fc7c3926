//! Another user cannot reach a running instance: every file of the instance is owner-only,
//! the root folder is this user's and 0700, and (where the test runs as root and can become
//! `nobody`) a second uid can neither read, write, truncate nor list any of it.

mod common;

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::os::unix::process::CommandExt as _;
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

use dualpath_tensorbus::*;

/// The uid and gid of `nobody` on Debian-like systems.
const NOBODY: u32 = 65534;

#[test]
fn a_running_instance_is_closed_to_other_users() {
    let (id, bus) = common::joined("isolation", StageId::Encoder);
    let publisher = TensorPublisher::new(&bus, Topic::Features, 1 << 12).unwrap();
    let subscriber = TensorSubscriber::new(&bus, Topic::Features).unwrap();
    let beats = MessagePublisher::<Heartbeat>::new(&bus, Topic::Heartbeat(StageId::Encoder)).unwrap();
    let mut sample = publisher.loan(1, &[TensorSpec::new("embeds", DType::F32, &[4, 8])]).unwrap();
    sample.tensor_mut::<f32>(0).unwrap().fill(1.0);
    sample.send().unwrap();
    beats.send(Heartbeat::new(StageId::Encoder, StageState::Ready, None, 0)).unwrap();

    let files = instance_files(&id, &BusOptions::default()).unwrap();
    assert!(files.iter().any(|f| f.to_string_lossy().ends_with(".global_mgmt")), "{files:?}");
    for f in &files {
        let mode = std::fs::symlink_metadata(f).unwrap().mode() & 0o777;
        assert_eq!(mode & 0o077, 0, "{} has mode {mode:o}", f.display());
    }
    let root = private_root();
    let meta = std::fs::metadata(&root).unwrap();
    assert_eq!(meta.permissions().mode() & 0o777, 0o700, "{}", root.display());
    // SAFETY: geteuid has no preconditions.
    let me = unsafe { libc::geteuid() };
    assert_eq!(meta.uid(), me);

    if me != 0 {
        eprintln!("not root: the second-uid half of this test is skipped (the modes above were checked)");
    } else {
        let mut script = format!("ls {} >/dev/null 2>&1 && echo LISTED root\n", root.display());
        for f in &files {
            let f = f.display();
            script.push_str(&format!(
                "cat {f} >/dev/null 2>&1 && echo READ {f}\nprintf x 2>/dev/null >>{f} && echo WROTE {f}\n: 2>/dev/null >{f} && echo TRUNCATED {f}\n"
            ));
        }
        let mut sh = Command::new("/bin/sh");
        sh.arg("-c").arg(&script);
        // SAFETY: setgroups, setgid and setuid are async-signal-safe. In this order (std's
        // `uid`/`gid` would run before a pre_exec hook, and then setgroups is refused) the
        // shell keeps no uid, gid or supplementary group of this user.
        unsafe {
            sh.pre_exec(|| {
                if libc::setgroups(0, std::ptr::null()) != 0
                    || libc::setgid(NOBODY) != 0
                    || libc::setuid(NOBODY) != 0
                {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let out = sh.output().unwrap();
        let breaches = String::from_utf8_lossy(&out.stdout);
        assert!(breaches.trim().is_empty(), "uid {NOBODY} got in:\n{breaches}");
    }

    // The instance still works: nothing above disturbed it.
    let mut sample = publisher.loan(2, &[TensorSpec::new("embeds", DType::F32, &[4, 8])]).unwrap();
    sample.tensor_mut::<f32>(0).unwrap().fill(2.0);
    sample.send().unwrap();
    let mut frames = Vec::new();
    while let Some(s) = subscriber.receive_timeout(Duration::from_millis(500)).unwrap() {
        frames.push(s.header().frame_id);
    }
    assert_eq!(frames, [1, 2]);
    drop((subscriber, publisher, beats));
    drop(bus);
    let left: Vec<PathBuf> = instance_files(&id, &BusOptions::default()).unwrap();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn a_second_publisher_on_a_topic_is_refused() {
    let (id, bus) = common::joined("onepub", StageId::SlowDecoder);
    let answers = MessagePublisher::<DecoderAnswer>::new(&bus, Topic::SlowAnswer).unwrap();
    let forger = Bus::open(&id, StageId::SlowDecoder, BusOptions::named("forger")).unwrap();
    let e = MessagePublisher::<DecoderAnswer>::new(&forger, Topic::SlowAnswer).unwrap_err();
    assert!(e.to_string().contains("publisher port"), "{e}");
    let features = TensorPublisher::new(&bus, Topic::Features, 1 << 12).unwrap();
    assert!(TensorPublisher::new(&forger, Topic::Features, 1 << 12).is_err());
    // Once the producer is gone, the place is free again (a restarted stage).
    drop((answers, features));
    assert!(MessagePublisher::<DecoderAnswer>::new(&forger, Topic::SlowAnswer).is_ok());
}

#[test]
fn on_a_keyed_bus_only_holders_of_the_run_key_are_heard() {
    common::init_tracing();
    let id = common::instance("mac");
    let key = RunKey::generate().unwrap();
    let keyed = |name: &str, key: Option<RunKey>| BusOptions {
        node_name: Some(name.into()),
        key,
        ..BusOptions::default()
    };
    let supervisor = Bus::open(&id, StageId::Supervisor, keyed("supervisor", Some(key.clone()))).unwrap();
    let answers = MessageSubscriber::<DecoderAnswer>::new(&supervisor, Topic::SlowAnswer).unwrap();
    let features = TensorSubscriber::new(&supervisor, Topic::Features).unwrap();
    let answer = |frame: u64, text: &str| {
        DecoderAnswer::new(frame, dualpath_scot::DecodePath::Slow, ReportStatus::Ok, text, 1, 1, 2)
    };
    let spec = [TensorSpec::new("embeds", DType::F32, &[2, 2])];
    let mut frame = 0;
    for (name, sender_key, heard) in [
        ("decoder", Some(key.clone()), true),
        ("forger-without-key", None, false),
        ("forger-other-key", Some(RunKey::generate().unwrap()), false),
    ] {
        frame += 1;
        let bus = Bus::open(&id, StageId::SlowDecoder, keyed(name, sender_key)).unwrap();
        let sender = MessagePublisher::<DecoderAnswer>::new(&bus, Topic::SlowAnswer).unwrap();
        sender.send(answer(frame, name)).unwrap();
        let publisher = TensorPublisher::new(&bus, Topic::Features, 1 << 12).unwrap();
        publisher.loan(frame, &spec).unwrap().send().unwrap();
        let got = answers.receive_timeout(Duration::from_secs(2));
        let tensor = features.receive_timeout(Duration::from_secs(2));
        if heard {
            assert_eq!(got.unwrap().unwrap().text.as_str().unwrap(), name);
            assert_eq!(tensor.unwrap().unwrap().header().frame_id, frame);
        } else {
            assert!(matches!(got, Err(RecvError::Rejected(RejectedMessage::BadMac))), "{name}: {got:?}");
            assert!(matches!(tensor, Err(RecvError::Rejected(RejectedMessage::BadMac))), "{name}");
        }
        drop((sender, publisher, bus));
    }
    assert_eq!((answers.rejected(), features.rejected()), (2, 2));
}
