"""Python client of a dualpath serving instance (``dualpath serve``).

A serving instance exposes two public iceoryx2 services (see
``shared/tensorbus/src/live.rs`` and ``include/dualpath_live.h``, the layout contract):

* ``dualpath/<instance>/frames``: publish-subscribe, payload a slice of ``u8`` (the raw
  pixels), user header :class:`CameraFrameHeader`; plus an event service of the same name
  that a client notifies after each frame it sends.
* ``dualpath/<instance>/decisions``: publish-subscribe of :class:`DecisionMessage` (no user
  header); plus an event service of the same name, notified after each decision.

The server writes a connection file (``<out>/serve.json``) with the instance, the iceoryx2
root path and prefix, the service names and the type names and sizes; :class:`LiveClient`
reads it, joins the instance and sends frames / receives decisions::

    from dualpath_live import LiveClient, PIXEL_FORMAT_RGB8, COMMAND_STRAIGHT

    with LiveClient("out/serve.json") as client:
        client.send_frame(1, pixels, PIXEL_FORMAT_RGB8, 8.0, 0.0, 0.0, COMMAND_STRAIGHT)
        for d in client.decisions(timeout_s=1.0):
            print(d["frame_id"], d["record"])

Dependencies: ``iceoryx2`` (the PyPI binding, 0.10) and ``numpy``.
"""

from __future__ import annotations

import ctypes
import json
import os
import re
import secrets
import time
from typing import Any, Dict, List, Optional

import numpy as np

import iceoryx2 as iox2

__all__ = [
    "CAMERA_MAGIC",
    "CAMERA_VERSION",
    "DECISION_MAGIC",
    "DECISION_VERSION",
    "DECISION_RECORD_CAP",
    "MAX_CAMERA_SIDE",
    "PIXEL_FORMAT_RGB8",
    "PIXEL_FORMAT_BGR8",
    "PIXEL_FORMAT_RGBA8",
    "PIXEL_FORMATS",
    "BYTES_PER_PIXEL",
    "COMMAND_STRAIGHT",
    "COMMAND_LEFT",
    "COMMAND_RIGHT",
    "COMMAND_UNKNOWN",
    "COMMANDS",
    "CameraFrameHeader",
    "DecisionMessage",
    "LiveError",
    "NotServedError",
    "LiveClient",
    "monotonic_ns",
]

# ---- Constants (mirror shared/tensorbus/src/live.rs and include/dualpath_live.h) ----------

#: Magic of a camera frame header: ``b"DPCF"`` read as a little-endian u32 (0x46435044).
CAMERA_MAGIC: int = int.from_bytes(b"DPCF", "little")
#: Layout revision of :class:`CameraFrameHeader`.
CAMERA_VERSION: int = 1
#: Magic of a decision message: ``b"DPDC"`` read as a little-endian u32 (0x43445044).
DECISION_MAGIC: int = int.from_bytes(b"DPDC", "little")
#: Layout revision of :class:`DecisionMessage`.
DECISION_VERSION: int = 1
#: How often a client looks for its server (it notices a gone server within this much of its
#: next send or while it waits for decisions), seconds.
LIVENESS_CHECK_S = 0.5

#: A record's sequence number; a key (quotes inside string values are escaped).
_SEQUENCE = re.compile(r'"sequence":(\d+)')

#: Capacity of :attr:`DecisionMessage.record`, bytes.
DECISION_RECORD_CAP: int = 8192
#: Largest width or height a camera frame may declare, pixels.
MAX_CAMERA_SIDE: int = 16384

#: 3 bytes a pixel: red, green, blue.
PIXEL_FORMAT_RGB8: int = 1
#: 3 bytes a pixel: blue, green, red (OpenCV's order).
PIXEL_FORMAT_BGR8: int = 2
#: 4 bytes a pixel: red, green, blue, alpha (alpha is ignored).
PIXEL_FORMAT_RGBA8: int = 3
#: Pixel format codes by their command-line spelling.
PIXEL_FORMATS: Dict[str, int] = {"rgb8": PIXEL_FORMAT_RGB8, "bgr8": PIXEL_FORMAT_BGR8, "rgba8": PIXEL_FORMAT_RGBA8}
#: Bytes a pixel, by pixel format code.
BYTES_PER_PIXEL: Dict[int, int] = {PIXEL_FORMAT_RGB8: 3, PIXEL_FORMAT_BGR8: 3, PIXEL_FORMAT_RGBA8: 4}

#: Navigation command: go straight.
COMMAND_STRAIGHT: int = 0
#: Navigation command: turn left.
COMMAND_LEFT: int = 1
#: Navigation command: turn right.
COMMAND_RIGHT: int = 2
#: Navigation command: unknown / none given.
COMMAND_UNKNOWN: int = 3
#: Command codes by name (the spelling of ``scenes.jsonl``).
COMMANDS: Dict[str, int] = {
    "straight": COMMAND_STRAIGHT,
    "left": COMMAND_LEFT,
    "right": COMMAND_RIGHT,
    "unknown": COMMAND_UNKNOWN,
}

#: Queue depth of this client's decision subscriber (Rust: ``DECISION_BUFFER``).
DECISION_BUFFER: int = 64
#: Event id of "a sample was sent" (Rust: ``EVENT_SAMPLE``).
EVENT_SAMPLE: int = 0


def monotonic_ns() -> int:
    """CLOCK_MONOTONIC in nanoseconds: the clock of ``capture_ns`` and ``decided_ns``."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


# ---- Wire types ---------------------------------------------------------------------------


class CameraFrameHeader(ctypes.Structure):
    """The iceoryx2 user header of one camera frame (80 bytes, 8-byte aligned).

    Mirrors Rust's ``#[repr(C)] CameraFrameHeader`` (``dualpath.CameraFrame.v1``). The
    payload holds ``height`` rows of ``stride`` bytes; the last row needs only
    ``width * bytes_per_pixel`` bytes.
    """

    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("version", ctypes.c_uint32),
        ("source_id", ctypes.c_uint64),
        ("frame_id", ctypes.c_uint64),
        ("capture_ns", ctypes.c_uint64),
        ("speed_mps", ctypes.c_double),
        ("accel_mps2", ctypes.c_double),
        ("yaw_rate_rps", ctypes.c_double),
        ("command", ctypes.c_uint32),
        ("pixel_format", ctypes.c_uint32),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("stride", ctypes.c_uint32),
        ("sequence", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        """The iceoryx2 type name the Rust side registers for this header."""
        return "dualpath.CameraFrame.v1"

    def pixel_bytes(self) -> int:
        """Payload bytes this header describes: ``stride * (height - 1) + width * bpp``."""
        bpp = BYTES_PER_PIXEL[self.pixel_format]
        return self.stride * (self.height - 1) + self.width * bpp


class DecisionMessage(ctypes.Structure):
    """One decision, the payload of ``decisions`` (8240 bytes, 8-byte aligned).

    Mirrors Rust's ``#[repr(C)] DecisionMessage`` (``dualpath.Decision.v1``); Rust's
    ``BoundedText<8192>`` is ``record_len`` + ``record`` here, and ctypes adds the same 4
    trailing padding bytes.
    """

    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("version", ctypes.c_uint32),
        ("source_id", ctypes.c_uint64),
        ("frame_id", ctypes.c_uint64),
        ("capture_ns", ctypes.c_uint64),
        ("decided_ns", ctypes.c_uint64),
        ("record_len", ctypes.c_uint32),
        ("record", ctypes.c_uint8 * DECISION_RECORD_CAP),
    ]

    @staticmethod
    def type_name() -> str:
        """The iceoryx2 type name the Rust side registers for this message."""
        return "dualpath.Decision.v1"

    def record_text(self) -> str:
        """The JSON record as text, after the magic, version and length checks."""
        if self.magic != DECISION_MAGIC or self.version != DECISION_VERSION:
            raise LiveError(f"decision message: magic {self.magic:#010x} version {self.version}")
        if self.record_len > DECISION_RECORD_CAP:
            raise LiveError(f"decision message: record_len {self.record_len} > {DECISION_RECORD_CAP}")
        raw = ctypes.string_at(ctypes.addressof(self.record), self.record_len)
        return raw.decode("utf-8")


# ---- Errors -------------------------------------------------------------------------------


class LiveError(RuntimeError):
    """A connection file, layout or transport problem of a :class:`LiveClient`."""


class ServerGoneError(LiveError):
    """The server stopped or was killed: a frame sent now gets no decision, and none is
    queued for this client."""


class NotServedError(LiveError):
    """The instance of the connection file is not served (no ``dualpath serve`` running)."""


# ---- Client -------------------------------------------------------------------------------


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def _is_does_not_exist(e: BaseException) -> bool:
    return any("DoesNotExist" in str(a) for a in (e.args or (e,)))


def _skipped(last: Optional[int], n: int, from_zero: bool) -> int:
    """Numbers skipped before ``n`` in a stream whose last number read was ``last`` (the Rust
    client's ``Gaps::saw``). A number at or below the last is a new server run, numbered from
    0 again; ``from_zero``: the numbers before the first one read count too (the client's own
    stream), else the first number read is where the client joined."""
    if last is not None and n > last:
        return n - last - 1
    return n if from_zero else 0


class LiveClient:
    """A client of one serving instance: publishes camera frames, receives decisions.

    ``LiveClient(connection_file, source_id=None, max_frame_bytes=None)`` reads the
    connection file ``dualpath serve`` (or ``live_echo``) wrote, checks the type names and
    sizes it lists against this module's ctypes layouts, creates an iceoryx2 node on the
    instance's root path and prefix and *opens* (never creates) the two services and their
    event services. It raises :class:`NotServedError` ("is dualpath serve running?") when
    the instance is not served, :class:`LiveError` on any other mismatch.

    ``source_id`` tags every frame; the pipeline echoes it in the decisions, and
    :meth:`decisions` returns only this client's. Default: a random 63-bit id.
    ``max_frame_bytes`` sizes the shared memory of the first frames (it grows, power of
    two, when a larger frame comes); by default the server's ``max_frame_bytes`` from the
    connection file (1920*1080*4 when the file has none).

    Use it as a context manager or call :meth:`close`.
    """

    def __init__(
        self,
        connection_file: "str | os.PathLike[str]",
        source_id: Optional[int] = None,
        max_frame_bytes: Optional[int] = None,
    ) -> None:
        self.connection_file = os.fspath(connection_file)
        try:
            with open(self.connection_file, encoding="utf-8") as f:
                info = json.load(f)
        except FileNotFoundError:
            raise NotServedError(
                f"connection file {self.connection_file} does not exist: is dualpath serve running?"
            ) from None
        except (OSError, ValueError) as e:
            raise LiveError(f"connection file {self.connection_file}: {e}") from e
        self.info: Dict[str, Any] = info
        self.instance: str = self._field(info, "instance")
        root_path = self._field(info, "iceoryx2", "root_path")
        prefix = self._field(info, "iceoryx2", "prefix")
        self.frames_service: str = self._field(info, "services", "frames")
        self.decisions_service: str = self._field(info, "services", "decisions")
        self._check_types(info)
        served_max = info.get("max_frame_bytes")
        if max_frame_bytes is not None:
            first_frame_bytes = int(max_frame_bytes)
        elif isinstance(served_max, int) and served_max > 0:
            first_frame_bytes = served_max
        else:
            first_frame_bytes = 1920 * 1080 * 4

        if source_id is None:
            source_id = secrets.randbits(63)
        if not 0 <= int(source_id) < 2**64:
            raise LiveError(f"source_id {source_id} is not a u64")
        self.source_id: int = int(source_id)

        # A missing root folder means nothing serves it; creating it here (0750, iceoryx2's
        # default) would also make a later `dualpath serve` refuse it (it wants 0700).
        if not os.path.isdir(root_path):
            raise NotServedError(
                f"instance {self.instance!r}: iceoryx2 root folder {root_path} does not exist: "
                "is dualpath serve running?"
            )

        self._closed = True
        config = iox2.config.default()
        try:
            config.global_cfg.root_path = iox2.Path.new(root_path)
            config.global_cfg.prefix = iox2.FileName.new(prefix)
        except Exception as e:  # SemanticStringError
            raise LiveError(
                f"connection file {self.connection_file}: root_path {root_path!r} / prefix {prefix!r}: {e!r}"
            ) from e
        self._config = config
        node_name = f"dualpath-client-py-{os.getpid()}"
        try:
            self._node = (
                iox2.NodeBuilder.new().name(iox2.NodeName.new(node_name)).config(config).create(iox2.ServiceType.Ipc)
            )
        except Exception as e:
            raise LiveError(f"iceoryx2 node {node_name} on {root_path} prefix {prefix}: {e!r}") from e

        self._closed = False
        #: Decisions the server published that this client never read (its queue of 64
        #: overflowed): gaps in their sequence numbers, all clients' decisions counted.
        self.missed_decisions = 0
        #: Decisions for this client's own frames that it never read, counted from its first
        #: frame's (``source_sequence`` from 0), so a loss before the first decision read is
        #: counted too: frames sent = decisions read + these + frames the server never read.
        self.missed_own_decisions = 0
        self._last_own_sequence: Optional[int] = None
        self._sent = 0
        self._seen_alive = time.monotonic()
        self._last_sequence: Optional[int] = None
        try:
            frames_name = self._service_name(self.frames_service)
            decisions_name = self._service_name(self.decisions_service)
            self._frames = self._open(
                self.frames_service,
                lambda: self._node.service_builder(frames_name)
                .publish_subscribe(iox2.Slice[ctypes.c_uint8])
                .user_header(CameraFrameHeader)
                .open(),
            )
            self._frames_event = self._open(
                self.frames_service + " (event)", lambda: self._node.service_builder(frames_name).event().open()
            )
            self._decisions = self._open(
                self.decisions_service,
                lambda: self._node.service_builder(decisions_name).publish_subscribe(DecisionMessage).open(),
            )
            self._decisions_event = self._open(
                self.decisions_service + " (event)", lambda: self._node.service_builder(decisions_name).event().open()
            )
            try:
                self._publisher = (
                    self._frames.publisher_builder()
                    .initial_max_slice_len(max(1, int(first_frame_bytes)))
                    .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
                    .max_loaned_samples(1)
                    .create()
                )
                self._notifier = (
                    self._frames_event.notifier_builder().default_event_id(iox2.EventId.new(EVENT_SAMPLE)).create()
                )
                self._subscriber = self._decisions.subscriber_builder().buffer_size(DECISION_BUFFER).create()
                # Connected now (has_samples connects), not at the first read: what the server
                # answers before it stops is read after it is gone.
                self._subscriber.has_samples()
                self._listener = self._decisions_event.listener_builder().create()
            except Exception as e:
                raise LiveError(f"instance {self.instance!r}: creating the client's ports: {e!r}") from e
        except BaseException:
            self.close()  # no node or segment left behind by a failed join
            raise

    # -- construction helpers --

    def _field(self, info: Dict[str, Any], *path: str) -> Any:
        v: Any = info
        for k in path:
            if not isinstance(v, dict) or k not in v:
                raise LiveError(f"connection file {self.connection_file}: no field {'.'.join(path)}")
            v = v[k]
        return v

    def _check_types(self, info: Dict[str, Any]) -> None:
        expected = {
            "frame_header": CameraFrameHeader.type_name(),
            "frame_header_size": ctypes.sizeof(CameraFrameHeader),
            "decision": DecisionMessage.type_name(),
            "decision_size": ctypes.sizeof(DecisionMessage),
            "decision_record_cap": DECISION_RECORD_CAP,
        }
        for key, want in expected.items():
            got = self._field(info, "types", key)
            if got != want:
                raise LiveError(
                    f"connection file {self.connection_file}: types.{key} is {got!r}, this client "
                    f"(dualpath_live.py) has {want!r}: the server's layout differs, update the client"
                )

    def _service_name(self, name: str) -> Any:
        try:
            return iox2.ServiceName.new(name)
        except Exception as e:
            raise LiveError(f"connection file {self.connection_file}: service name {name!r}: {e!r}") from e

    def _open(self, what: str, open_fn: Any) -> Any:
        try:
            return open_fn()
        except Exception as e:
            if _is_does_not_exist(e):
                pid = self.info.get("pid")
                gone = ""
                if isinstance(pid, int) and pid > 0 and not _pid_alive(pid):
                    gone = f" (the server of {self.connection_file}, pid {pid}, is gone)"
                raise NotServedError(
                    f"instance {self.instance!r}: service {what} does not exist{gone}: is dualpath serve running?"
                ) from e
            raise LiveError(f"instance {self.instance!r}: opening service {what} failed: {e!r}") from e

    # -- frames --

    def send_frame(
        self,
        frame_id: int,
        pixels: np.ndarray,
        pixel_format: int,
        speed_mps: float,
        accel_mps2: float,
        yaw_rate_rps: float,
        command: int,
        capture_ns: Optional[int] = None,
    ) -> CameraFrameHeader:
        """Sends one camera frame and wakes the pipeline; returns the header sent.

        ``pixels`` is a ``numpy.uint8`` array of shape ``(height, width, 3)`` (rgb8, bgr8)
        or ``(height, width, 4)`` (rgba8). The pixels are copied once, straight into the
        loaned shared memory (the only write; nothing is staged on the heap).

        Row stride: when each row's pixels are contiguous (``strides[1:] == (bpp, 1)``) and
        ``strides[0] >= width * bpp``, e.g. a C-contiguous array or a column slice
        ``image[:, x0:x1]`` of one, the header's ``stride`` is ``pixels.strides[0]`` and the
        bytes ``[first pixel, last pixel]`` are copied as one block, so the bytes between
        rows are those of the parent array. Any other layout (negative strides, channel
        views like ``image[..., ::-1]``, Fortran order) is gathered into packed rows
        (``stride = width * bpp``), still in one pass.

        ``capture_ns`` defaults to now (CLOCK_MONOTONIC); the frame's deadline counts from
        it. ``command`` is one of ``COMMAND_*``.
        """
        if self._closed:
            raise LiveError("LiveClient is closed")
        bpp = BYTES_PER_PIXEL.get(int(pixel_format))
        if bpp is None:
            raise ValueError(f"pixel_format {pixel_format} is not 1 (rgb8), 2 (bgr8) or 3 (rgba8)")
        if not isinstance(pixels, np.ndarray) or pixels.dtype != np.uint8:
            raise TypeError("pixels must be a numpy uint8 array")
        if pixels.ndim != 3 or pixels.shape[2] != bpp:
            raise ValueError(
                f"pixels of shape {pixels.shape}: pixel format {pixel_format} needs (height, width, {bpp})"
            )
        height, width = int(pixels.shape[0]), int(pixels.shape[1])
        for name, v in (("width", width), ("height", height)):
            if not 1 <= v <= MAX_CAMERA_SIDE:
                raise ValueError(f"{name} {v} is outside [1, {MAX_CAMERA_SIDE}]")
        row = width * bpp
        s0, s1, s2 = pixels.strides
        # One block copy when each row is packed pixels and rows follow at a forward stride
        # (numpy may report any stride for a dimension of length 1, hence the exceptions).
        block = s2 == 1 and (s1 == bpp or width == 1) and (height == 1 or row <= s0 < 2**32)
        stride = s0 if block and height > 1 else row
        length = stride * (height - 1) + row

        capture = monotonic_ns() if capture_ns is None else int(capture_ns)
        self._check_server()
        # The answer must find this client connected to the server's publisher of now (a
        # restarted server's is new), or it is lost if that server stops before the next read.
        self._subscriber.has_samples()
        sample = self._publisher.loan_slice_uninit(length)
        h = sample.user_header().contents
        h.magic = CAMERA_MAGIC
        h.version = CAMERA_VERSION
        h.source_id = self.source_id
        h.frame_id = int(frame_id)
        h.capture_ns = capture
        h.speed_mps = float(speed_mps)
        h.accel_mps2 = float(accel_mps2)
        h.yaw_rate_rps = float(yaw_rate_rps)
        h.command = int(command)
        h.pixel_format = int(pixel_format)
        h.width = width
        h.height = height
        h.stride = stride
        # This client's count of frames sent, from 1 (u32, wrapping past 0): the server
        # counts the numbers it never read as frames lost before it read them.
        self._sent = self._sent % 0xFFFFFFFF + 1
        h.sequence = self._sent
        dst = sample.payload().as_ptr()
        if block:
            ctypes.memmove(dst, pixels.ctypes.data, length)
        else:
            buf = (ctypes.c_uint8 * length).from_address(dst)
            np.ndarray((height, width, bpp), dtype=np.uint8, buffer=buf)[...] = pixels
        sent = CameraFrameHeader.from_buffer_copy(h)
        sample.assume_init().send()
        self._notifier.notify()
        return sent

    # -- decisions --

    def try_decisions(self) -> List[Dict[str, Any]]:
        """Every decision queued for this client now, without waiting (see :meth:`decisions`)."""
        if self._closed:
            raise LiveError("LiveClient is closed")
        self._listener.try_wait()  # drain pending wake-ups first, as the Rust client does
        out: List[Dict[str, Any]] = []
        while True:
            sample = self._subscriber.receive()
            if sample is None:
                return out
            m = sample.payload().contents
            source_id, frame_id, capture_ns, decided_ns = m.source_id, m.frame_id, m.capture_ns, m.decided_ns
            text = m.record_text()
            del m, sample  # hand the sample back before parsing
            self._saw_sequence(text)
            if source_id != self.source_id:
                continue
            try:
                record: Any = json.loads(text)
            except ValueError:
                record = {"unparsed": text}
            self._saw_own_sequence(record)
            out.append(
                {
                    "source_id": source_id,
                    "frame_id": frame_id,
                    "capture_ns": capture_ns,
                    "decided_ns": decided_ns,
                    "record": record,
                }
            )

    def server_alive(self) -> bool:
        """Whether the instance's server is there: its ``dualpath-supervisor`` node is listed
        and alive (a stopped server removed it; a killed one leaves it dead)."""
        for state in iox2.Node.list(iox2.ServiceType.Ipc, self._config):
            if isinstance(state, iox2.NodeState.Alive):
                details = state[0].details
                if details is not None and details.name.as_str() == "dualpath-supervisor":
                    return True
        return False

    def _check_server(self) -> None:
        """Raises :class:`ServerGoneError` when the server is not there, looked up at most every
        :data:`LIVENESS_CHECK_S`."""
        if time.monotonic() - self._seen_alive < LIVENESS_CHECK_S:
            return
        if not self.server_alive():
            raise ServerGoneError(f"instance {self.instance!r}: the server is gone (no live dualpath-supervisor node)")
        self._seen_alive = time.monotonic()

    def _saw_sequence(self, text: str) -> None:
        """Counts the gaps in the decisions' sequence numbers (every client's decisions are
        numbered together); a lower number than the last is a new server run, from 0."""
        m = _SEQUENCE.search(text)
        if m is None:
            return
        n = int(m.group(1))
        self.missed_decisions += _skipped(self._last_sequence, n, from_zero=False)
        self._last_sequence = n

    def _saw_own_sequence(self, record: Any) -> None:
        """Counts the gaps in this client's own decisions (``source_sequence``), from 0: a
        number at or below the last is a new server run, which numbers from 0 again."""
        n = record.get("source_sequence") if isinstance(record, dict) else None
        if not isinstance(n, int):
            return
        self.missed_own_decisions += _skipped(self._last_own_sequence, n, from_zero=True)
        self._last_own_sequence = n

    def decisions(self, timeout_s: float) -> List[Dict[str, Any]]:
        """Waits up to ``timeout_s`` for decisions of this client and returns them.

        Returns as soon as at least one of this client's decisions is in (then all that are
        queued), or an empty list after ``timeout_s``. Each is a dict: ``source_id``,
        ``frame_id``, ``capture_ns``, ``decided_ns`` (CLOCK_MONOTONIC ns) and ``record``
        (the JSON decision record, parsed; ``{"unparsed": text}`` if it is not JSON).
        Decisions for other clients' ``source_id`` are skipped. Raises
        :class:`ServerGoneError` when none is queued and the server is gone.
        """
        until = time.monotonic() + max(0.0, float(timeout_s))
        while True:
            got = self.try_decisions()
            if got:
                return got
            # Nothing queued: waiting on makes sense only while the server is there.
            self._check_server()
            left = until - time.monotonic()
            if left <= 0:
                return []
            # In slices, so a server that goes meanwhile is noticed.
            self._listener.timed_wait(iox2.Duration.from_secs_f64(min(left, LIVENESS_CHECK_S)))

    # -- lifetime --

    def close(self) -> None:
        """Drops the ports, then the services, then the node (idempotent)."""
        if getattr(self, "_closed", True):
            return
        self._closed = True
        for port in ("_publisher", "_notifier", "_subscriber", "_listener"):
            p = getattr(self, port, None)
            if p is not None:
                try:
                    p.delete()
                except Exception:
                    pass
                setattr(self, port, None)
        for attr in ("_frames", "_frames_event", "_decisions", "_decisions_event", "_node"):
            setattr(self, attr, None)
        self._remove_global_mgmt()

    def _remove_global_mgmt(self) -> None:
        # iceoryx2 keeps a small persistent segment per file prefix (its node counter,
        # /dev/shm/<prefix>..._node.<version>.global_mgmt); like the Rust Bus, the last node
        # of the instance removes it, so a client that outlives the server leaves no file.
        config = getattr(self, "_config", None)
        prefix = self.info.get("iceoryx2", {}).get("prefix", "") if hasattr(self, "info") else ""
        if config is None or not prefix:
            return
        try:
            if iox2.Node.list(iox2.ServiceType.Ipc, config):
                return
            names = os.listdir("/dev/shm")
        except Exception:
            return
        for name in names:
            if name.startswith(prefix) and name.endswith(".global_mgmt"):
                try:
                    os.remove(os.path.join("/dev/shm", name))
                except OSError:
                    pass

    def __enter__(self) -> "LiveClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass
