#!/usr/bin/env python3
"""Streams camera frames to a dualpath serving instance and reports its decisions.

    python live_client.py --connection out/serve.json --scenes examples/replay --hz 10
    python live_client.py --connection /tmp/echo.json --synthetic 8 --frames 50

Frames are published at a fixed rate (``--hz``) through :class:`dualpath_live.LiveClient`;
every decision received is printed as one line (frame id, action and degraded reason when
the record has them, capture-to-decision latency), and a JSON summary ends the run: frames
sent, decisions received, missing and duplicated frame ids, capture-to-decision p50/p99/max
in ms, and the degraded counts. The exit code is 1 when a frame got no decision or more
than one, 2 when the instance cannot be joined or the input cannot be read.

Sources: ``--scenes DIR`` replays a folder with ``scenes.jsonl`` (one JSON object a line:
``id``, ``image`` (a PNG, relative to DIR), ``ego`` {``speed_mps``, ``accel_mps2``,
``yaw_rate_rps``}, ``command``; needs Pillow), ``--synthetic N`` cycles N random 640x320
frames.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
from collections import Counter
from typing import Any, Dict, Iterator, List, Optional, Tuple

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import dualpath_live as live  # noqa: E402

Frame = Tuple[str, np.ndarray, Dict[str, float], int]  # label, pixels, ego, command
SYNTHETIC_WIDTH, SYNTHETIC_HEIGHT = 640, 320


def parse_args(argv: Optional[List[str]] = None) -> argparse.Namespace:
    """The command line."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--connection", required=True, help="the connection file (dualpath serve: <out>/serve.json)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--scenes", metavar="DIR", help="replay folder with scenes.jsonl and its images (needs Pillow)")
    src.add_argument("--synthetic", metavar="N", type=int, help="cycle N random 640x320 frames")
    p.add_argument("--hz", type=float, default=10.0, help="frames a second (default 10)")
    p.add_argument("--frames", type=int, default=None, help="frames to send, cycling the scenes or the synthetic frames (default: each once)")
    p.add_argument("--format", choices=sorted(live.PIXEL_FORMATS), default="rgb8", help="pixel format (default rgb8)")
    p.add_argument("--timeout-s", type=float, default=5.0, help="wait for decisions after the last frame (default 5)")
    p.add_argument("--linger-s", type=float, default=0.2, help="keep listening for duplicates once all are in")
    p.add_argument("--source-id", type=int, default=None, help="this client's source id (default: random)")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic frames")
    p.add_argument("--quiet", action="store_true", help="print only the summary")
    a = p.parse_args(argv)
    if a.hz <= 0:
        p.error("--hz must be > 0")
    if a.synthetic is not None and a.synthetic < 1:
        p.error("--synthetic must be >= 1")
    if a.frames is not None and a.frames < 0:
        p.error("--frames must be >= 0")
    return a


def _to_format(rgb_or_rgba: np.ndarray, fmt: str) -> np.ndarray:
    """An HxWx3 RGB (or HxWx4 RGBA) uint8 array in the pixel format ``fmt``, C-contiguous."""
    rgb = rgb_or_rgba[..., :3]
    if fmt == "rgb8":
        return np.ascontiguousarray(rgb)
    if fmt == "bgr8":
        return np.ascontiguousarray(rgb[..., ::-1])
    if rgb_or_rgba.shape[2] == 4:
        return np.ascontiguousarray(rgb_or_rgba)
    alpha = np.full(rgb.shape[:2] + (1,), 255, dtype=np.uint8)
    return np.ascontiguousarray(np.concatenate([rgb, alpha], axis=2))


def synthetic_frames(n: int, fmt: str, seed: int) -> List[Frame]:
    """N random 640x320 frames with a plausible ego state, in format ``fmt``."""
    rng = np.random.default_rng(seed)
    out: List[Frame] = []
    for i in range(n):
        rgb = rng.integers(0, 256, size=(SYNTHETIC_HEIGHT, SYNTHETIC_WIDTH, 3), dtype=np.uint8)
        ego = {"speed_mps": float(rng.uniform(0, 20)), "accel_mps2": float(rng.uniform(-2, 2)), "yaw_rate_rps": 0.0}
        out.append((f"synthetic-{i}", _to_format(rgb, fmt), ego, int(rng.integers(0, 4))))
    return out


def _command(v: Any) -> int:
    if isinstance(v, int) and not isinstance(v, bool):
        return v
    if isinstance(v, str) and v.lower() in live.COMMANDS:
        return live.COMMANDS[v.lower()]
    return live.COMMAND_UNKNOWN


def scene_frames(folder: str, fmt: str) -> Iterator[Frame]:
    """The scenes of ``folder/scenes.jsonl``, images loaded (lazily) with Pillow.

    A missing ego value is sent as NaN: the pipeline judges it (``bad_input``).
    """
    try:
        from PIL import Image
    except ImportError:
        raise SystemExit("live_client: --scenes needs Pillow to read the PNGs (pip install pillow)") from None
    index = os.path.join(folder, "scenes.jsonl")
    try:
        with open(index, encoding="utf-8") as f:
            lines = [ln for ln in f if ln.strip()]
    except OSError as e:
        raise SystemExit(f"live_client: {index}: {e}") from None
    for n, line in enumerate(lines, 1):
        try:
            scene = json.loads(line)
            image = os.path.join(folder, scene["image"])
        except (ValueError, KeyError, TypeError) as e:
            raise SystemExit(f"live_client: {index}:{n}: {e!r}") from None
        try:
            with Image.open(image) as im:
                px = np.asarray(im.convert("RGBA" if fmt == "rgba8" else "RGB"), dtype=np.uint8)
        except OSError as e:
            raise SystemExit(f"live_client: {index}:{n}: image {image}: {e}") from None
        ego_in = scene.get("ego") or {}
        ego = {k: float(ego_in.get(k, float("nan"))) for k in ("speed_mps", "accel_mps2", "yaw_rate_rps")}
        yield (str(scene.get("id", n)), _to_format(px, fmt), ego, _command(scene.get("command")))


def _describe(record: Any) -> Tuple[str, Optional[str]]:
    """(action text, degraded reason or None) of a decision record."""
    if not isinstance(record, dict):
        return ("-", None)
    action = record.get("action")
    if isinstance(action, (dict, list)):
        action_text = json.dumps(action, separators=(",", ":"))
    else:
        action_text = "-" if action is None else str(action)
    degraded = record.get("degraded")
    if degraded is None and "bad_input" in record:  # live_echo's answer to a bad frame
        degraded = "bad_input"
    return (action_text, None if degraded is None else str(degraded))


def _percentile(values: List[float], q: float) -> Optional[float]:
    return None if not values else round(float(np.percentile(np.asarray(values), q)), 3)


def run(args: argparse.Namespace) -> int:
    """Sends the frames, collects the decisions, prints them and the summary; the exit code."""
    fmt_code = live.PIXEL_FORMATS[args.format]
    # Every image is decoded before the clock starts (decoding is not the camera's job); the
    # pool is cycled for as many frames as asked.
    if args.scenes is not None:
        pool = list(scene_frames(args.scenes, args.format))
    else:
        pool = synthetic_frames(args.synthetic, args.format, args.seed)
    if not pool:
        raise SystemExit("live_client: no frames to send")
    total = len(pool) if args.frames is None else args.frames
    frames: Iterator[Frame] = (pool[i % len(pool)] for i in range(total))

    try:
        client = live.LiveClient(args.connection, source_id=args.source_id)
    except live.LiveError as e:
        print(f"live_client: {e}", file=sys.stderr)
        return 2

    sent: Dict[int, str] = {}  # frame id -> label
    got: Dict[int, List[Dict[str, Any]]] = {}
    latencies: List[float] = []
    degraded: Counter = Counter()
    unexpected: List[int] = []

    def take(ds: List[Dict[str, Any]]) -> None:
        for d in ds:
            fid = d["frame_id"]
            if fid not in sent:
                unexpected.append(fid)
            got.setdefault(fid, []).append(d)
            ms = (d["decided_ns"] - d["capture_ns"]) / 1e6
            latencies.append(ms)
            action, why = _describe(d["record"])
            if why is not None:
                degraded[why] += 1
            if not args.quiet:
                dup = "  DUPLICATE" if len(got[fid]) > 1 else ""
                print(
                    f"frame {fid} ({sent.get(fid, '?')}): action={action} degraded={why or '-'} "
                    f"capture->decision {ms:.2f} ms{dup}",
                    flush=True,
                )

    period = 1.0 / args.hz
    start = time.monotonic()
    with client:
        for i, (label, pixels, ego, command) in enumerate(itertools.islice(frames, total)):
            tick = start + i * period
            while True:  # collect decisions until this frame's slot
                left = tick - time.monotonic()
                if left <= 0:
                    break
                take(client.decisions(left))
            client.send_frame(
                i, pixels, fmt_code, ego["speed_mps"], ego["accel_mps2"], ego["yaw_rate_rps"], command
            )
            sent[i] = label
        sent_done = time.monotonic()
        until = sent_done + args.timeout_s
        while any(fid not in got for fid in sent):
            left = until - time.monotonic()
            if left <= 0:
                break
            take(client.decisions(left))
        linger_until = time.monotonic() + max(0.0, args.linger_s)
        while True:
            left = linger_until - time.monotonic()
            if left <= 0:
                break
            take(client.decisions(left))

    missing = sorted(fid for fid in sent if fid not in got)
    duplicates = sorted(fid for fid, ds in got.items() if len(ds) > 1)
    span = sent_done - start
    summary = {
        "source_id": client.source_id,
        "frames_sent": len(sent),
        "decisions_received": sum(len(ds) for ds in got.values()),
        "missing_ids": missing,
        "duplicate_ids": duplicates,
        "unexpected_ids": sorted(set(unexpected)),
        "capture_to_decision_ms": {
            "p50": _percentile(latencies, 50),
            "p99": _percentile(latencies, 99),
            "max": None if not latencies else round(max(latencies), 3),
        },
        "degraded": dict(sorted(degraded.items())),
        "send_rate_hz": None if len(sent) < 2 or span <= 0 else round((len(sent) - 1) / span, 3),
    }
    print(json.dumps(summary, indent=2))
    return 1 if missing or duplicates else 0


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point."""
    return run(parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
