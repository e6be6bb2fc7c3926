//! # dualpath-client: a client of `dualpath serve`
//!
//! A serving pipeline instance reads camera frames from `dualpath/<instance>/frames` and
//! answers each on `dualpath/<instance>/decisions` (docs/serve.md). This crate is the Rust
//! side of that contract: [`Client::send`] loans shared memory for one frame, writes the
//! header and the pixels there once and sends it (the pipeline reads the pixels in place);
//! [`Client::decision_timeout`] returns this client's decisions, parsed.
//!
//! ```no_run
//! use std::time::Duration;
//! use dualpath_client::{Client, Command, Ego, FrameMeta, PixelFormat};
//!
//! # fn main() -> Result<(), dualpath_client::ClientError> {
//! let client = Client::from_connection_file("out/serve/serve.json".as_ref())?;
//! let pixels = vec![128u8; 640 * 320 * 3];
//! let meta = FrameMeta::packed(7, PixelFormat::Rgb8, 640, 320)
//!     .with_ego(Ego { speed_mps: 8.0, accel_mps2: 0.0, yaw_rate_rps: 0.0 }, Command::Straight);
//! client.send(&meta, &pixels)?;
//! if let Some(d) = client.decision_timeout(Duration::from_secs(5))? {
//!     println!("frame {}: {:?} in {:.1} ms", d.frame_id, d.action(), d.latency_ms());
//! }
//! # Ok(())
//! # }
//! ```

use std::path::Path;
use std::time::Duration;

/// The navigation command of a frame.
pub use dualpath_tensorbus::DriveCommand as Command;
use dualpath_tensorbus::{config_at, BusError, BusOptions, CameraFrameHeader, InstanceId, LiveClient};
pub use dualpath_tensorbus::{monotonic_ns, PixelFormat};

/// What can go wrong for a client.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The transport failed (no server on the instance, a refused header, ...).
    #[error("{0}")]
    Bus(#[from] BusError),
    /// The connection file cannot be used.
    #[error("connection file {path}: {reason}")]
    Connection {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// A decision's record is not what the server writes.
    #[error("decision record of frame {frame_id}: {reason}")]
    Record {
        /// The frame.
        frame_id: u64,
        /// What is wrong.
        reason: String,
    },
    /// The pixels do not fit the frame's layout.
    #[error("frame {frame_id}: {reason}")]
    Pixels {
        /// The frame.
        frame_id: u64,
        /// What is wrong.
        reason: String,
    },
    /// The server is not running any more (stopped, or killed): a frame sent now would get
    /// no decision, and none is queued for this client.
    #[error("instance {instance}: the server is gone (no live dualpath-supervisor node)")]
    ServerGone {
        /// The instance.
        instance: String,
    },
}

/// How often a client looks for its server: it notices a gone server within this much of
/// its next `send` or while it waits for a decision.
pub const LIVENESS_CHECK: Duration = Duration::from_millis(500);

/// The ego state at capture.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Ego {
    /// Speed, m/s (0 to 70).
    pub speed_mps: f64,
    /// Longitudinal acceleration, m/s² (-20 to 20).
    pub accel_mps2: f64,
    /// Yaw rate, rad/s (-3 to 3).
    pub yaw_rate_rps: f64,
}

/// Everything about a frame but its pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameMeta {
    /// This client's id of the frame (each once while it is in the pipeline).
    pub frame_id: u64,
    /// Capture time, CLOCK_MONOTONIC ns ([`monotonic_ns`]); the deadline counts from it.
    pub capture_ns: u64,
    /// Ego state.
    pub ego: Ego,
    /// Navigation command.
    pub command: Command,
    /// Pixel layout.
    pub format: PixelFormat,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Bytes from one row to the next.
    pub stride: u32,
}

impl FrameMeta {
    /// A frame of packed rows (stride = width x bytes per pixel), captured now, ego at rest,
    /// command `straight`.
    pub fn packed(frame_id: u64, format: PixelFormat, width: u32, height: u32) -> FrameMeta {
        FrameMeta {
            frame_id,
            capture_ns: monotonic_ns(),
            ego: Ego::default(),
            command: Command::Straight,
            format,
            width,
            height,
            stride: width * format.bytes_per_pixel() as u32,
        }
    }

    /// The same frame with this ego state and command.
    pub fn with_ego(self, ego: Ego, command: Command) -> FrameMeta {
        FrameMeta { ego, command, ..self }
    }

    /// The same frame captured at `capture_ns`.
    pub fn captured_at(self, capture_ns: u64) -> FrameMeta {
        FrameMeta { capture_ns, ..self }
    }

    fn header(&self, source_id: u64) -> CameraFrameHeader {
        CameraFrameHeader {
            source_id,
            frame_id: self.frame_id,
            capture_ns: self.capture_ns,
            speed_mps: self.ego.speed_mps,
            accel_mps2: self.ego.accel_mps2,
            yaw_rate_rps: self.ego.yaw_rate_rps,
            command: self.command.code(),
            pixel_format: self.format.code(),
            width: self.width,
            height: self.height,
            stride: self.stride,
            ..CameraFrameHeader::new()
        }
    }
}

/// One decision for this client's frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// The frame id the client sent.
    pub frame_id: u64,
    /// Its capture time, CLOCK_MONOTONIC ns.
    pub capture_ns: u64,
    /// When the pipeline decided it, CLOCK_MONOTONIC ns.
    pub decided_ns: u64,
    /// The decision record (`decisions.jsonl`'s line for the frame).
    pub record: serde_json::Value,
}

impl Decision {
    /// Capture to decision, milliseconds.
    pub fn latency_ms(&self) -> f64 {
        self.decided_ns.saturating_sub(self.capture_ns) as f64 / 1e6
    }

    /// `(lateral, longitudinal)` of the decided meta-action.
    pub fn action(&self) -> Option<(&str, &str)> {
        let a = self.record.get("action")?;
        Some((a.get("lateral")?.as_str()?, a.get("longitudinal")?.as_str()?))
    }

    /// Why the action is not a validated model answer (`dropped_stale`, `deadline`, ...), or
    /// `None`.
    pub fn degraded(&self) -> Option<&str> {
        self.record.get("degraded").and_then(|d| d.as_str())
    }

    /// Whether this answers a repeated send of a frame id still in the pipeline (a
    /// `bad_input`), not the frame that holds the id: that frame's answer comes separately.
    pub fn repeated(&self) -> bool {
        self.record.get("repeated").and_then(|r| r.as_bool()).unwrap_or(false)
    }

    /// The decision's sequence number among all the instance published (every client's).
    pub fn sequence(&self) -> Option<u64> {
        self.record.get("sequence").and_then(|s| s.as_u64())
    }

    /// The decision's sequence number among those the instance published for this client's
    /// source, from 0.
    pub fn source_sequence(&self) -> Option<u64> {
        self.record.get("source_sequence").and_then(|s| s.as_u64())
    }
}

/// Gaps in a stream of numbered decisions a client has read: each number skipped is a
/// decision the server published that this client's queue lost (it holds 64; a slow reader
/// loses the oldest). A number at or below the last means a new server run, which numbers
/// from 0 again.
#[derive(Debug)]
struct Gaps {
    last: std::cell::Cell<Option<u64>>,
    missed: std::cell::Cell<u64>,
    /// Whether the numbers before the first one read count as missed: this client's own
    /// stream (`source_sequence`) starts at 0 with its first frame, while the instance's
    /// (`sequence`) may have begun before the client joined.
    from_zero: bool,
}

impl Gaps {
    /// The instance's stream: the first number read is where this client joined it.
    fn instance() -> Gaps {
        Gaps { last: Default::default(), missed: Default::default(), from_zero: false }
    }

    /// This client's own stream: every number from 0 was for it.
    fn own() -> Gaps {
        Gaps { from_zero: true, ..Gaps::instance() }
    }

    fn saw(&self, n: u64) {
        let expected = match self.last.get() {
            Some(last) if n > last => last + 1,
            _ if self.from_zero => 0,
            _ => n,
        };
        self.missed.set(self.missed.get() + (n - expected));
        self.last.set(Some(n));
    }
}

/// The instance-wide sequence number of a record, read without keeping the rest of it.
fn sequence_of(m: &dualpath_tensorbus::DecisionMessage) -> Option<u64> {
    #[derive(serde::Deserialize)]
    struct Numbered {
        sequence: u64,
    }
    serde_json::from_str::<Numbered>(m.record().ok()?).ok().map(|n| n.sequence)
}

/// A connection to a serving instance (its own iceoryx2 node).
#[derive(Debug)]
pub struct Client {
    live: LiveClient,
    source_id: u64,
    /// Gaps in the instance's decisions (every client's).
    gaps: Gaps,
    /// Gaps in this client's own decisions, from its first.
    own_gaps: Gaps,
    /// When the server was last seen alive.
    seen_alive: std::cell::Cell<std::time::Instant>,
    /// Frames sent: the next one's header carries this plus 1.
    sent: std::cell::Cell<u32>,
}

/// The largest frame a client loans shared memory for before the first frame grows it.
const FIRST_FRAME_BYTES: usize = 1920 * 1080 * 4;

impl Client {
    /// Joins `instance` with this process's iceoryx2 settings (the server's, when both run as
    /// the same user with the same environment). The source id is derived from the pid and
    /// the time, so two clients of one server tell their decisions apart.
    pub fn connect(instance: &str) -> Result<Client, ClientError> {
        let instance = InstanceId::new(instance)?;
        let live = LiveClient::connect(&instance, &BusOptions::default(), FIRST_FRAME_BYTES)?;
        Ok(Client::over(live))
    }

    /// Joins the instance a server's connection file (`<out>/serve.json`) names, with its
    /// iceoryx2 root folder and file prefix.
    pub fn from_connection_file(path: &Path) -> Result<Client, ClientError> {
        let bad = |reason: String| ClientError::Connection { path: path.display().to_string(), reason };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        let field = |keys: &[&str]| -> Result<String, ClientError> {
            let mut at = &v;
            for k in keys {
                at = at.get(k).ok_or_else(|| bad(format!("no `{}`", keys.join("."))))?;
            }
            at.as_str()
                .map(str::to_string)
                .ok_or_else(|| bad(format!("`{}` is not a string", keys.join("."))))
        };
        let instance = InstanceId::new(&field(&["instance"])?)?;
        let root = field(&["iceoryx2", "root_path"])?;
        let prefix = field(&["iceoryx2", "prefix"])?;
        let config = config_at(&BusOptions::default(), &root, &prefix)?;
        // The server says how large its frames may be; an older file does not.
        let first =
            v.get("max_frame_bytes").and_then(|b| b.as_u64()).map_or(FIRST_FRAME_BYTES, |b| b as usize);
        let live = LiveClient::connect_with(&instance, &config, first)?;
        Ok(Client::over(live))
    }

    fn over(live: LiveClient) -> Client {
        let seen_alive = std::cell::Cell::new(std::time::Instant::now());
        let sent = std::cell::Cell::new(0);
        Client {
            live,
            source_id: fresh_source_id(),
            gaps: Gaps::instance(),
            own_gaps: Gaps::own(),
            seen_alive,
            sent,
        }
    }

    /// A decision read off the queue: its sequence number noted (every client's count), and
    /// this client's own parsed (once) and returned.
    fn read(&self, m: &dualpath_tensorbus::DecisionMessage) -> Result<Option<Decision>, ClientError> {
        if m.source_id != self.source_id {
            if let Some(n) = sequence_of(m) {
                self.gaps.saw(n);
            }
            return Ok(None);
        }
        let d = parse(m)?;
        if let Some(n) = d.sequence() {
            self.gaps.saw(n);
        }
        if let Some(n) = d.source_sequence() {
            self.own_gaps.saw(n);
        }
        Ok(Some(d))
    }

    /// `header` with this client's next send count (from 1, wrapping past 0).
    fn numbered(&self, mut header: CameraFrameHeader) -> CameraFrameHeader {
        let n = self.sent.get() % u32::MAX + 1;
        self.sent.set(n);
        header.sequence = n;
        header
    }

    /// `Err(ServerGone)` when the server is not there, looked up at most every
    /// [`LIVENESS_CHECK`].
    fn check_server(&self) -> Result<(), ClientError> {
        if self.seen_alive.get().elapsed() < LIVENESS_CHECK {
            return Ok(());
        }
        if self.live.server_alive()? {
            self.seen_alive.set(std::time::Instant::now());
            Ok(())
        } else {
            Err(ClientError::ServerGone { instance: self.live.instance().to_string() })
        }
    }

    /// The same client sending as `source_id`.
    pub fn with_source_id(self, source_id: u64) -> Client {
        Client { source_id, ..self }
    }

    /// The id this client's frames carry.
    pub fn source_id(&self) -> u64 {
        self.source_id
    }

    /// Decisions the server published that this client never read (gaps in their sequence
    /// numbers, every client's decisions counted): some may have been its own, so a client
    /// with frames unanswered and decisions missed knows they were lost, not pending.
    pub fn missed_decisions(&self) -> u64 {
        self.gaps.missed.get()
    }

    /// Decisions for this client's own frames that the server published and this client
    /// never read, counted from its first frame's (`source_sequence`): a loss at the head of
    /// the stream, before the first decision read, is counted too, which
    /// [`Client::missed_decisions`] cannot tell from having joined late. So the client's
    /// frames sent = decisions read + these + the frames the server never read.
    pub fn missed_own_decisions(&self) -> u64 {
        self.own_gaps.missed.get()
    }

    /// Sends a frame whose pixels the caller holds: they are copied once, into the loaned
    /// shared memory. `pixels` must hold the rows `meta` describes.
    pub fn send(&self, meta: &FrameMeta, pixels: &[u8]) -> Result<(), ClientError> {
        self.check_server()?;
        let header = self.numbered(meta.header(self.source_id));
        let need = header.pixel_bytes().unwrap_or(usize::MAX);
        if pixels.len() < need {
            return Err(ClientError::Pixels {
                frame_id: meta.frame_id,
                reason: format!("{} bytes given, the layout needs {need}", pixels.len()),
            });
        }
        Ok(self.live.send_frame(header, |buf| buf.copy_from_slice(&pixels[..need]))?)
    }

    /// Sends a frame whose pixels `fill` writes straight into shared memory (a camera driver
    /// that can capture or convert into a given buffer avoids even the one copy).
    pub fn send_with(&self, meta: &FrameMeta, fill: impl FnOnce(&mut [u8])) -> Result<(), ClientError> {
        self.check_server()?;
        Ok(self.live.send_frame(self.numbered(meta.header(self.source_id)), fill)?)
    }

    /// The transport client (raw headers, for tests of the server's checks).
    pub fn transport(&self) -> &LiveClient {
        &self.live
    }

    /// This client's next decision, without waiting (other clients' are skipped).
    pub fn try_decision(&self) -> Result<Option<Decision>, ClientError> {
        while let Some(m) = self.live.try_decision()? {
            if let Some(d) = self.read(&m)? {
                return Ok(Some(d));
            }
        }
        // Nothing queued: say so only while the server is there to answer.
        self.check_server()?;
        Ok(None)
    }

    /// Waits up to `timeout` for this client's next decision.
    pub fn decision_timeout(&self, timeout: Duration) -> Result<Option<Decision>, ClientError> {
        let until = std::time::Instant::now() + timeout;
        loop {
            let left = until.saturating_duration_since(std::time::Instant::now());
            // Waits in slices, so a server that goes meanwhile is noticed.
            let Some(m) = self.live.decision_timeout(left.min(LIVENESS_CHECK))? else {
                self.check_server()?;
                if left <= LIVENESS_CHECK {
                    return Ok(None);
                }
                continue;
            };
            if let Some(d) = self.read(&m)? {
                return Ok(Some(d));
            }
        }
    }
}

fn parse(m: &dualpath_tensorbus::DecisionMessage) -> Result<Decision, ClientError> {
    let bad = |reason: String| ClientError::Record { frame_id: m.frame_id, reason };
    let text = m.record().map_err(bad)?;
    let record = serde_json::from_str(text).map_err(|e| bad(e.to_string()))?;
    Ok(Decision { frame_id: m.frame_id, capture_ns: m.capture_ns, decided_ns: m.decided_ns, record })
}

/// A source id unlikely to repeat between clients: pid and clock mixed (splitmix64).
fn fresh_source_id() -> u64 {
    let mut z = (u64::from(std::process::id()) << 32) ^ monotonic_ns();
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::Gaps;

    fn missed(g: &Gaps, numbers: &[u64]) -> u64 {
        for &n in numbers {
            g.saw(n);
        }
        g.missed.get()
    }

    #[test]
    fn the_instance_stream_counts_gaps_after_the_first_number_read() {
        // Joined at 5: what came before was never this client's to read.
        assert_eq!(missed(&Gaps::instance(), &[5, 6, 9]), 2);
        // A new server run starts at 0 again: nothing is counted across it.
        assert_eq!(missed(&Gaps::instance(), &[7, 8, 0, 1]), 0);
    }

    #[test]
    fn the_own_stream_counts_a_loss_at_its_head() {
        // The first two decisions of this client's frames never reached it.
        assert_eq!(missed(&Gaps::own(), &[2, 3, 4]), 2);
        assert_eq!(missed(&Gaps::own(), &[0, 1, 3]), 1);
        // A new server run: its own numbers from 0 count again.
        assert_eq!(missed(&Gaps::own(), &[0, 1, 2, 1, 2]), 1);
    }
}
