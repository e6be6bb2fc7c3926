"""Tests of dualpath_live.LiveClient against the Rust echo server (no pipeline needed).

    cargo build -p dualpath-tensorbus --example live_echo
    DUALPATH_LIVE_ECHO=target/debug/examples/live_echo python -m pytest -q examples/python

``DUALPATH_LIVE_ECHO`` defaults to ``<repo>/target/debug/examples/live_echo``; the echo tests
are skipped when it does not exist.
"""

from __future__ import annotations

import ctypes
import json
import os
import secrets
import subprocess
import sys
import time
import types
from pathlib import Path
from typing import Any, Dict, List

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import dualpath_live as live  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
ECHO = os.environ.get("DUALPATH_LIVE_ECHO") or str(REPO / "target/debug/examples/live_echo")
SHM = Path("/dev/shm")


def _instance(tag: str) -> str:
    # 1 to 40 ASCII letters, digits and '-'.
    return f"py-{tag}-{os.getpid()}-{secrets.token_hex(3)}"


def _shm_files(prefix: str) -> List[str]:
    return sorted(p.name for p in SHM.iterdir() if p.name.startswith(prefix)) if SHM.is_dir() else []


def _wait_for_connection_file(path: Path, proc: subprocess.Popen, timeout_s: float = 30.0) -> Dict[str, Any]:
    until = time.monotonic() + timeout_s
    while time.monotonic() < until:
        if proc.poll() is not None:
            out = proc.stdout.read() if proc.stdout else ""
            pytest.fail(f"live_echo exited with {proc.returncode} before writing {path}: {out}")
        try:
            return json.loads(path.read_text())
        except (FileNotFoundError, ValueError):  # not there yet, or half written
            time.sleep(0.05)
    pytest.fail(f"live_echo wrote no connection file {path} within {timeout_s} s")


def _span_sum(arr: np.ndarray, nbytes: int) -> int:
    """Sum of the ``nbytes`` bytes from ``arr``'s first element (the header's payload)."""
    span = np.lib.stride_tricks.as_strided(arr, shape=(nbytes,), strides=(1,))
    return int(span.sum(dtype=np.uint64))


class Echo:
    """A running live_echo: its connection file, the file's JSON and the process."""

    def __init__(self, conn: Path, info: Dict[str, Any], proc: subprocess.Popen) -> None:
        self.conn, self.info, self.proc = conn, info, proc

    def stop(self) -> int:
        """Terminates the server (SIGTERM; it has no handler, so it dies where it is) and
        returns its exit status. Its iceoryx2 files stay until the next node of the instance
        is dropped: iceoryx2 removes dead nodes' resources then (cleanup on destruction)."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


def _cleanup_dead_instance(info: Dict[str, Any]) -> None:
    """Best effort after a failed test: a throwaway node of the instance removes the
    resources of its dead nodes, then the instance's management segment."""
    import iceoryx2 as iox2

    prefix, root = info["iceoryx2"]["prefix"], info["iceoryx2"]["root_path"]
    config = iox2.config.default()
    config.global_cfg.prefix = iox2.FileName.new(prefix)
    config.global_cfg.root_path = iox2.Path.new(root)
    node = iox2.NodeBuilder.new().config(config).create(iox2.ServiceType.Ipc)
    del node
    if not iox2.Node.list(iox2.ServiceType.Ipc, config):
        for name in _shm_files(prefix):
            if name.endswith(".global_mgmt"):
                (SHM / name).unlink(missing_ok=True)


@pytest.fixture
def echo(tmp_path: Path):
    """A running live_echo of a fresh instance (no frame limit: a server that exits right
    after its last answer can take the answers with it, see the README)."""
    if not os.path.isfile(ECHO) or not os.access(ECHO, os.X_OK):
        pytest.skip(
            f"live_echo not found at {ECHO}: build it with `cargo build -p dualpath-tensorbus "
            "--example live_echo` or set DUALPATH_LIVE_ECHO"
        )
    instance = _instance("echo")
    conn = tmp_path / "serve.json"
    proc = subprocess.Popen([ECHO, instance, str(conn)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    info: Dict[str, Any] = {}
    try:
        info = _wait_for_connection_file(conn, proc)
        yield Echo(conn, info, proc)
    finally:
        Echo(conn, info, proc).stop()
        if proc.stdout:
            proc.stdout.close()
        if info and (_shm_files(info["iceoryx2"]["prefix"])):
            _cleanup_dead_instance(info)


def _collect(client: live.LiveClient, n: int, timeout_s: float = 20.0) -> Dict[int, List[Dict[str, Any]]]:
    """This client's decisions until ``n`` frame ids have one (then 0.3 s more, for any
    duplicate) or ``timeout_s`` passed, by frame id."""
    got: Dict[int, List[Dict[str, Any]]] = {}
    until = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < until:
        for d in client.decisions(until - time.monotonic()):
            got.setdefault(d["frame_id"], []).append(d)
    for d in client.decisions(0.3):
        got.setdefault(d["frame_id"], []).append(d)
    return got


def test_layout_matches_the_c_header():
    assert ctypes.sizeof(live.CameraFrameHeader) == 80
    assert ctypes.alignment(live.CameraFrameHeader) == 8
    assert ctypes.sizeof(live.DecisionMessage) == 8240
    assert ctypes.alignment(live.DecisionMessage) == 8
    assert live.DecisionMessage.record_len.offset == 40
    assert live.DecisionMessage.record.offset == 44
    assert live.CAMERA_MAGIC == 0x46435044 and live.DECISION_MAGIC == 0x43445044
    assert live.CameraFrameHeader.type_name() == "dualpath.CameraFrame.v1"
    assert live.DecisionMessage.type_name() == "dualpath.Decision.v1"


def test_frames_round_trip_through_live_echo(echo):
    conn, info = echo.conn, echo.info
    rng = np.random.default_rng(7)
    wide = rng.integers(0, 256, size=(24, 64, 3), dtype=np.uint8)
    packed = rng.integers(0, 256, size=(17, 33, 3), dtype=np.uint8)
    cases = [
        # (frame id, pixels, pixel format)
        (10, rng.integers(0, 256, size=(24, 40, 3), dtype=np.uint8), live.PIXEL_FORMAT_RGB8),
        (11, rng.integers(0, 256, size=(31, 17, 3), dtype=np.uint8), live.PIXEL_FORMAT_BGR8),
        (12, rng.integers(0, 256, size=(20, 30, 4), dtype=np.uint8), live.PIXEL_FORMAT_RGBA8),
        # A column slice: rows of 30 x 3 = 90 bytes at the parent's stride of 192.
        (13, wide[:, 7:37], live.PIXEL_FORMAT_RGB8),
        # Flipped rows and channels (negative strides): gathered into packed rows.
        (14, packed[::-1, :, ::-1], live.PIXEL_FORMAT_BGR8),
    ]
    with live.LiveClient(conn, source_id=0xD0A1) as client, live.LiveClient(conn, source_id=0xB0B) as other:
        expected: Dict[int, Dict[str, int]] = {}
        for fid, px, fmt in cases:
            h = client.send_frame(fid, px, fmt, 8.0, 0.1, 0.0, live.COMMAND_STRAIGHT)
            height, width, bpp = px.shape
            assert (h.magic, h.version, h.source_id, h.frame_id) == (live.CAMERA_MAGIC, 1, 0xD0A1, fid)
            assert (h.width, h.height, h.pixel_format) == (width, height, fmt)
            if fid == 13:
                assert h.stride == 64 * 3 > width * bpp
                pixel_sum = _span_sum(px, h.pixel_bytes())
            elif fid == 14:
                assert h.stride == width * bpp
                pixel_sum = int(px.sum(dtype=np.uint64))
            else:
                assert h.stride == width * bpp
                pixel_sum = int(px.sum(dtype=np.uint64))
            assert h.pixel_bytes() == h.stride * (height - 1) + width * bpp
            expected[fid] = {"width": width, "height": height, "pixel_sum": pixel_sum}

        got = _collect(client, len(cases))

        assert sorted(got) == sorted(expected), f"decisions for {sorted(got)}, sent {sorted(expected)}"
        for fid, ds in got.items():
            assert len(ds) == 1, f"frame {fid}: {len(ds)} decisions"
            d = ds[0]
            assert d["source_id"] == 0xD0A1
            assert d["decided_ns"] >= d["capture_ns"] > 0
            assert "bad_input" not in d["record"], d["record"]
            assert d["record"] == {"frame_id": fid, **expected[fid]}, f"frame {fid}"
        # The other client saw the same decisions on the bus but gets none of them.
        assert other.try_decisions() == []
        echo.stop()

    # Server terminated, then both clients closed (the last node removes the dead server's
    # resources and the management segment): nothing of the instance is left, neither in
    # /dev/shm nor under the iceoryx2 root folder.
    prefix = info["iceoryx2"]["prefix"]
    assert _shm_files(prefix) == []
    root = Path(info["iceoryx2"]["root_path"])
    assert sorted(str(p) for p in root.rglob(f"{prefix}*")) == []


def _fake_connection(tmp_path: Path, root: Path, instance: str) -> Path:
    conn = tmp_path / f"{instance}.json"
    conn.write_text(
        json.dumps(
            {
                "instance": instance,
                "iceoryx2": {"root_path": f"{root}/", "prefix": f"dp_{instance}_"},
                "services": {"frames": f"dualpath/{instance}/frames", "decisions": f"dualpath/{instance}/decisions"},
                "types": {
                    "frame_header": "dualpath.CameraFrame.v1",
                    "frame_header_size": 80,
                    "decision": "dualpath.Decision.v1",
                    "decision_size": 8240,
                    "decision_record_cap": 8192,
                },
                "pid": 0,
            }
        )
    )
    return conn


def test_unserved_instance_gets_a_clear_error(tmp_path: Path):
    instance = _instance("none")
    root = tmp_path / "iox2"
    root.mkdir(mode=0o700)
    conn = _fake_connection(tmp_path, root, instance)
    with pytest.raises(live.NotServedError, match="is dualpath serve running") as e:
        live.LiveClient(conn)
    assert f"dualpath/{instance}/frames" in str(e.value)
    assert _shm_files(f"dp_{instance}_") == []  # the failed join left no segment


def test_missing_root_or_connection_file_gets_a_clear_error(tmp_path: Path):
    instance = _instance("noroot")
    conn = _fake_connection(tmp_path, tmp_path / "never-created", instance)
    with pytest.raises(live.NotServedError, match="is dualpath serve running"):
        live.LiveClient(conn)
    assert not (tmp_path / "never-created").exists()  # not created by the client
    with pytest.raises(live.NotServedError, match="is dualpath serve running"):
        live.LiveClient(tmp_path / "absent.json")


def test_layout_mismatch_names_the_field(tmp_path: Path):
    conn = _fake_connection(tmp_path, tmp_path, _instance("size"))
    info = json.loads(conn.read_text())
    info["types"]["decision_size"] = 8236
    conn.write_text(json.dumps(info))
    with pytest.raises(live.LiveError, match=r"types\.decision_size is 8236.*8240"):
        live.LiveClient(conn)


def test_send_frame_refuses_bad_arrays(echo):
    with live.LiveClient(echo.conn) as client:
        with pytest.raises(ValueError, match="needs"):
            client.send_frame(1, np.zeros((4, 4, 3), np.uint8), live.PIXEL_FORMAT_RGBA8, 0, 0, 0, 0)
        with pytest.raises(TypeError):
            client.send_frame(1, np.zeros((4, 4, 3), np.float32), live.PIXEL_FORMAT_RGB8, 0, 0, 0, 0)
        with pytest.raises(ValueError, match="pixel_format"):
            client.send_frame(1, np.zeros((4, 4, 3), np.uint8), 9, 0, 0, 0, 0)
        with pytest.raises(ValueError, match="outside"):
            client.send_frame(1, np.zeros((0, 4, 3), np.uint8), live.PIXEL_FORMAT_RGB8, 0, 0, 0, 0)
        # None of those was sent: the next frame's decision is the first one.
        client.send_frame(7, np.full((2, 3, 3), 2, np.uint8), live.PIXEL_FORMAT_RGB8, 0, 0, 0, 0)
        got = _collect(client, 1)
        assert list(got) == [7] and len(got[7]) == 1
        assert got[7][0]["record"]["pixel_sum"] == 2 * 2 * 3 * 3


def test_a_killed_server_is_noticed_within_a_second(echo):
    with live.LiveClient(echo.conn) as client:
        px = np.zeros((8, 8, 3), dtype=np.uint8)
        client.send_frame(1, px, live.PIXEL_FORMAT_RGB8, 0.0, 0.0, 0.0, live.COMMAND_STRAIGHT)
        assert list(_collect(client, 1)) == [1]
        assert client.server_alive()
        echo.stop()  # SIGTERM without a handler: the server dies where it is
        t0 = time.monotonic()
        with pytest.raises(live.ServerGoneError, match="the server is gone"):
            client.decisions(30.0)
        assert time.monotonic() - t0 < 2.0
        time.sleep(live.LIVENESS_CHECK_S)
        with pytest.raises(live.ServerGoneError):
            client.send_frame(2, px, live.PIXEL_FORMAT_RGB8, 0.0, 0.0, 0.0, live.COMMAND_STRAIGHT)


def test_own_decisions_lost_at_the_head_of_the_stream_are_counted():
    # The counting alone (no server): this client's decisions are numbered from 0 for it.
    def missed(numbers: List[int]) -> int:
        c: Any = types.SimpleNamespace(missed_own_decisions=0, _last_own_sequence=None)
        for n in numbers:
            live.LiveClient._saw_own_sequence(c, {"source_sequence": n})
        return c.missed_own_decisions

    assert missed([2, 3, 4]) == 2  # its first two never reached it
    assert missed([0, 1, 3]) == 1
    assert missed([0, 1, 2, 1, 2]) == 1  # a new server run numbers from 0 again
