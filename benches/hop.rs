//! One-hop benchmark of the transport: a tensor message of 4 KiB, 4 MiB, 40 MiB and
//! 64 MiB from one process to another, p50/p99, through iceoryx2 (`dualpath-tensorbus`) as
//! the pipeline waits (event-driven) and busy-polling, against the same payload over a Unix
//! domain socket, in the same run.
//!
//! Run: `cargo bench --bench hop` (root crate) or `cargo bench -p dualpath-tensorbus --bench
//! hop` (same file, builds only the transport). `DP_HOP_ITERS=<n>` overrides the iteration
//! count of every size; `DP_HOP_SIZES=4096,4194304` picks sizes (bytes); `DP_HOP_FILL=1` makes
//! the iceoryx2 producer write every element of every message (outside the timed window, as
//! a model writing its output; by default it writes the first and last element only);
//! `DP_HOP_SETTLE_US=<us>` makes that producer pause between writing and sending (diagnoses
//! whether a slow hop after a bulk write is the transport or the machine).
//!
//! What one hop is: from the producer's timestamp taken just before it hands the finished
//! payload to the transport (iceoryx2: `end_ns` stamped by `TensorSampleMut::send`; socket:
//! before the first `write`) to the consumer's timestamp once it can use the payload
//! (iceoryx2: `try_receive` returned a validated sample; socket: the last byte is in the
//! consumer's preallocated buffer). Both stamps are CLOCK_MONOTONIC, shared by the two
//! processes. The consumer then checks the first and last element (delivery is verified
//! every iteration) and acknowledges (iceoryx2: a `PComplex` message back, as the arbiter
//! answers the supervisor; socket: one byte back); the producer sends the next message only
//! after the ack, so hops never queue. The parent process is the consumer; the producer is
//! this binary re-executed with `DP_HOP_CHILD` set.
//!
//! The keyed row is the event-driven hop of a run with a run key (every header signed by the
//! producer and verified by the consumer, as in `dualpath run`): its p50 against the unkeyed
//! row's is the MAC's cost per hop. (Both processes of the bench use a fixed key compiled
//! in; a run draws a fresh one and hands it over a pipe.)
//!
//! Without `--bench` (as `cargo test --all-targets` runs it) it does a quick smoke run:
//! 4 KiB and 4 MiB, 5 messages each.

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Command, Stdio};
use std::time::Duration;

use dualpath_tensorbus::{
    monotonic_ns, Bus, BusOptions, DType, InstanceId, MessagePublisher, MessageSubscriber, PComplex, RunKey,
    StageId, TensorPublisher, TensorSpec, TensorSubscriber, Topic,
};

const CHILD_ENV: &str = "DP_HOP_CHILD";
const KIB: usize = 1024;
const MIB: usize = 1024 * 1024;
const SIZES: [usize; 4] = [4 * KIB, 4 * MIB, 40 * MIB, 64 * MIB];
const WARMUP: usize = 20;
const ACK_TIMEOUT: Duration = Duration::from_secs(30);

fn iterations(size: usize, quick: bool) -> usize {
    if quick {
        return 5;
    }
    if let Some(n) = std::env::var("DP_HOP_ITERS").ok().and_then(|v| v.parse().ok()) {
        return n;
    }
    match size {
        s if s <= 64 * KIB => 2000,
        s if s <= 8 * MIB => 400,
        _ => 150,
    }
}

fn spec(size: usize) -> [TensorSpec; 1] {
    // f32 [rows, 1024] (4 KiB: [1, 1024]).
    [TensorSpec::new("embeds", DType::F32, &[size / 4096, 1024])]
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Mode {
    IoxEvent,
    IoxPoll,
    IoxEventKeyed,
    Socket,
}

impl Mode {
    fn name(self) -> &'static str {
        match self {
            Mode::IoxEvent => "iceoryx2, event-driven wait",
            Mode::IoxPoll => "iceoryx2, busy polling",
            Mode::IoxEventKeyed => "iceoryx2, event-driven, MAC signed and verified",
            Mode::Socket => "Unix domain socket (stream)",
        }
    }
}

struct Stats {
    n: usize,
    p50: f64,
    p99: f64,
    min: f64,
    max: f64,
}

fn stats(mut hops_ns: Vec<u64>) -> Stats {
    hops_ns.sort_unstable();
    let n = hops_ns.len();
    let at = |q: f64| hops_ns[((q * n as f64).ceil() as usize).clamp(1, n) - 1] as f64 / 1e3;
    Stats { n, p50: at(0.50), p99: at(0.99), min: hops_ns[0] as f64 / 1e3, max: hops_ns[n - 1] as f64 / 1e3 }
}

fn main() {
    if let Ok(role) = std::env::var(CHILD_ENV) {
        return child(&role);
    }
    // `cargo bench` passes `--bench`; without it (cargo test) this is a smoke run.
    let quick = !std::env::args().any(|a| a == "--bench");
    let sizes: Vec<usize> = if quick {
        vec![4 * KIB, 4 * MIB]
    } else {
        std::env::var("DP_HOP_SIZES")
            .ok()
            .map(|v| v.split(',').filter_map(|s| s.trim().parse().ok()).collect())
            .unwrap_or_else(|| SIZES.to_vec())
    };
    println!("one-hop latency, producer process -> consumer process (microseconds)");
    println!("| payload | transport | n | p50 us | p99 us | min us | max us |");
    println!("|---|---|---|---|---|---|---|");
    let mut summary = Vec::new();
    for &size in &sizes {
        let mut row = Vec::new();
        for mode in [Mode::IoxEvent, Mode::IoxPoll, Mode::IoxEventKeyed, Mode::Socket] {
            let total = WARMUP + iterations(size, quick);
            let hops = match mode {
                Mode::Socket => run_socket(size, total),
                _ => run_iox(size, total, mode),
            };
            let s = stats(hops);
            println!(
                "| {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.1} |",
                human(size),
                mode.name(),
                s.n,
                s.p50,
                s.p99,
                s.min,
                s.max
            );
            row.push(s);
        }
        summary.push((size, row));
    }
    println!();
    println!("| payload | socket p50 / iceoryx2 event p50 | socket p50 / iceoryx2 poll p50 | keyed p50 / event p50 |");
    println!("|---|---|---|---|");
    for (size, row) in &summary {
        println!(
            "| {} | {:.1}x | {:.1}x | {:.2}x |",
            human(*size),
            row[3].p50 / row[0].p50,
            row[3].p50 / row[1].p50,
            row[2].p50 / row[0].p50
        );
    }
    let polls: Vec<f64> = summary.iter().map(|(_, r)| r[1].p50).collect();
    if let (Some(lo), Some(hi)) =
        (polls.iter().cloned().reduce(f64::min), polls.iter().cloned().reduce(f64::max))
    {
        println!("\npolling p50 spread over sizes: max/min = {:.2}", hi / lo);
    }
}

fn human(size: usize) -> String {
    if size >= MIB {
        format!("{} MiB", size / MIB)
    } else {
        format!("{} KiB", size / KIB)
    }
}

fn spawn(role: &str, size: usize, total: usize, instance_or_path: &str) -> std::process::Child {
    Command::new(std::env::current_exe().expect("own executable"))
        .env(CHILD_ENV, role)
        .env("DP_HOP_SIZE", size.to_string())
        .env("DP_HOP_TOTAL", total.to_string())
        .env("DP_HOP_TARGET", instance_or_path)
        .stdin(Stdio::null())
        .spawn()
        .expect("spawn the producer process")
}

/// The key of the keyed rows (the bench's own; a run draws a fresh one).
const BENCH_KEY: [u8; 32] = [0x5a; 32];

fn options(keyed: bool) -> BusOptions {
    BusOptions { key: keyed.then(|| RunKey::from_bytes(BENCH_KEY)), ..BusOptions::default() }
}

fn run_iox(size: usize, total: usize, mode: Mode) -> Vec<u64> {
    let id = InstanceId::unique("hop");
    let mut hops = Vec::with_capacity(total);
    let keyed = mode == Mode::IoxEventKeyed;
    {
        let bus = Bus::open(&id, StageId::Arbiter, options(keyed)).expect("bus");
        let features = TensorSubscriber::new(&bus, Topic::Features).expect("subscriber");
        let acks = MessagePublisher::<PComplex>::new(&bus, Topic::PComplex).expect("ack publisher");
        let mut child = spawn(if keyed { "iox-keyed" } else { "iox" }, size, total, id.as_str());
        for i in 0..total {
            let sample = match mode {
                Mode::IoxEvent | Mode::IoxEventKeyed => features
                    .receive_timeout(ACK_TIMEOUT)
                    .expect("receive")
                    .expect("message within the timeout"),
                _ => loop {
                    if let Some(s) = features.try_receive().expect("receive") {
                        break s;
                    }
                    std::hint::spin_loop();
                },
            };
            let t_recv = monotonic_ns();
            let v = sample.as_slice::<f32>(0).expect("f32 view");
            assert_eq!(v.len() * 4, size);
            assert_eq!((v[0], v[v.len() - 1]), (i as f32, i as f32), "payload of message {i}");
            assert_eq!(sample.frame_id(), i as u64);
            if i >= WARMUP {
                hops.push(t_recv.saturating_sub(sample.header().end_ns));
            }
            drop(sample);
            acks.send(PComplex::new(i as u64, 0.5, t_recv, monotonic_ns())).expect("ack");
        }
        assert!(child.wait().expect("producer exit").success(), "producer failed");
        assert_eq!(features.stats().bytes_copied(), 0);
    }
    hops
}

fn run_socket(size: usize, total: usize) -> Vec<u64> {
    let path = std::env::temp_dir().join(format!("dp-hop-{}-{size}.sock", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let listener = UnixListener::bind(&path).expect("bind socket");
    let mut child = spawn("socket", size, total, path.to_str().unwrap());
    let (mut stream, _) = listener.accept().expect("producer connects");
    let mut buf = vec![0u8; size];
    let mut hops = Vec::with_capacity(total);
    for i in 0..total {
        let mut head = [0u8; 8];
        stream.read_exact(&mut head).expect("read stamp");
        stream.read_exact(&mut buf).expect("read payload");
        let t_recv = monotonic_ns();
        let first = f32::from_ne_bytes(buf[..4].try_into().unwrap());
        let last = f32::from_ne_bytes(buf[size - 4..].try_into().unwrap());
        assert_eq!((first, last), (i as f32, i as f32), "payload of message {i}");
        if i >= WARMUP {
            hops.push(t_recv.saturating_sub(u64::from_ne_bytes(head)));
        }
        stream.write_all(&[1]).expect("ack");
    }
    assert!(child.wait().expect("producer exit").success(), "producer failed");
    let _ = std::fs::remove_file(&path);
    hops
}

fn child(role: &str) {
    let size: usize = std::env::var("DP_HOP_SIZE").unwrap().parse().unwrap();
    let target = std::env::var("DP_HOP_TARGET").unwrap();
    let total: usize = std::env::var("DP_HOP_TOTAL").unwrap().parse().unwrap();
    match role {
        "iox" | "iox-keyed" => {
            let id = InstanceId::new(&target).unwrap();
            let bus = Bus::open(&id, StageId::Encoder, options(role == "iox-keyed")).unwrap();
            let publisher = TensorPublisher::new(&bus, Topic::Features, size).unwrap();
            let acks = MessageSubscriber::<PComplex>::new(&bus, Topic::PComplex).unwrap();
            let spec = spec(size);
            let fill = std::env::var("DP_HOP_FILL").is_ok_and(|v| v == "1");
            let settle = Duration::from_micros(
                std::env::var("DP_HOP_SETTLE_US").ok().and_then(|v| v.parse().ok()).unwrap_or(0),
            );
            for i in 0..total {
                let mut s = publisher.loan(i as u64, &spec).unwrap();
                let v = s.tensor_mut::<f32>(0).unwrap();
                let n = v.len();
                if fill {
                    v.fill(i as f32);
                }
                v[0] = i as f32;
                v[n - 1] = i as f32;
                if settle > Duration::ZERO {
                    std::thread::sleep(settle);
                }
                s.send().unwrap();
                let ack = acks.receive_timeout(ACK_TIMEOUT).unwrap().expect("ack");
                assert_eq!(ack.frame_id, i as u64);
            }
        }
        "socket" => {
            let mut stream = UnixStream::connect(&target).unwrap();
            let mut payload = vec![0u8; size];
            payload.fill(0);
            for i in 0..total {
                payload[..4].copy_from_slice(&(i as f32).to_ne_bytes());
                payload[size - 4..].copy_from_slice(&(i as f32).to_ne_bytes());
                let t_send = monotonic_ns();
                stream.write_all(&t_send.to_ne_bytes()).unwrap();
                stream.write_all(&payload).unwrap();
                let mut ack = [0u8; 1];
                stream.read_exact(&mut ack).unwrap();
            }
        }
        other => panic!("unknown producer role {other}"),
    }
}
