"""The Python example against a real ``dualpath serve`` (the shipped tiny checkpoints, the
five stage binaries): ``live_client.py`` sends frames and every frame id is answered once.

    DUALPATH_BIN=target/debug/dualpath python -m pytest -q examples/python/test_serve.py

Skipped, with a message, when ``DUALPATH_BIN`` is not set (``scripts/test_live_python.sh``,
which ``.ci/run`` runs, sets it).
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BIN = os.environ.get("DUALPATH_BIN")
HERE = Path(__file__).resolve().parent


def _config(tmp: Path, instance: str) -> Path:
    bins = Path(BIN).resolve().parent
    models = REPO / "models"
    text = f"""[models]
planner = "{models / 'tiny-planner'}"
arbiter = "{models / 'tiny-arbiter'}"

[preprocess]
min_pixels = 16384
max_pixels = 65536

[gates]
deadline_ms = 4000

[supervisor]
bin_dir = "{bins}"

[serve]
instance = "{instance}"
"""
    path = tmp / "serve.toml"
    path.write_text(text)
    return path


@pytest.mark.skipif(not BIN, reason="DUALPATH_BIN (the dualpath binary) is not set")
def test_live_client_against_dualpath_serve(tmp_path: Path) -> None:
    instance = f"py-serve-{os.getpid()}-{secrets.token_hex(3)}"
    out = tmp_path / "out"
    server = subprocess.Popen(
        [BIN, "serve", "--config", str(_config(tmp_path, instance)), "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        ready: list = []
        reader = threading.Thread(target=lambda: ready.append(server.stdout.readline()), daemon=True)
        reader.start()
        reader.join(timeout=180)
        assert ready and ready[0].startswith("dualpath serve: ready"), f"no ready line: {ready}"
        done = subprocess.run(
            [sys.executable, str(HERE / "live_client.py"), "--connection", str(out / "serve.json"),
             "--synthetic", "4", "--frames", "8", "--hz", "5", "--format", "bgr8", "--timeout-s", "60",
             "--quiet"],
            capture_output=True, text=True, timeout=300,
        )
        assert done.returncode == 0, done.stdout + done.stderr
        summary = json.loads(done.stdout[done.stdout.index("{"):])
        assert summary["frames_sent"] == 8 and summary["decisions_received"] == 8, summary
        assert not summary["missing_ids"] and not summary["duplicate_ids"], summary
    finally:
        server.send_signal(signal.SIGTERM)
        code = server.wait(timeout=60)
    assert code == 0
    lines = [json.loads(l) for l in (out / "decisions.jsonl").read_text().splitlines()]
    assert len(lines) == 8
    assert len({d["source_id"] for d in lines}) == 1
    assert {d["frame_id"] for d in lines} == set(range(8))
