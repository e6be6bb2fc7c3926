#!/usr/bin/env python3
"""Soak test of the multi-process pipeline: many frames with random faults, then a report.

    scripts/soak.py --frames 10000 --fault-rate 0.004 --seed 7 --out /tmp/soak
    scripts/soak.py --frames 500 --fault-rate 0.01 --seed 1 --out /tmp/soak-ci --check

Replays examples/replay over and over (fresh ids; images linked) through `dualpath run` with
faults drawn at random frames at the given rate (crash, hang, slow past the deadline, corrupt,
nan, garbage, each on a stage that can have it), while sampling the resident memory (VmRSS)
of the supervisor and every stage process once a second. It writes `<out>/soak.json` and
`<out>/soak.md`:

- nothing lost or doubled: one decision per frame, the ids in input order;
- restarts per stage as configured: one per crash or hang injected on that stage;
- the degraded reasons, and that every faulted frame is degraded;
- resident memory of every process at the start and the end, and its slope (least squares,
  MiB per 1,000 frames) over the run.

With --check it exits 1 when an invariant fails (CI runs the 500-frame version this way;
services/tests/pipeline.rs). Standard library only. It never changes the repository.
"""

import argparse
import json
import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
STAGES = ["preprocess", "encoder", "arbiter", "fast-decoder", "slow-decoder"]
DEADLINE_MS = 1500


def fault_kinds(stage):
    kinds = ["crash", "hang", "slow", "corrupt"]
    if stage == "encoder":
        kinds.append("nan")
    if stage.endswith("decoder"):
        kinds.append("garbage")
    return kinds


def draw_faults(frames, rate, rng):
    faults = []
    for frame in range(frames):
        # Frame 0 is left alone: the stages have just started.
        if frame > 0 and rng.random() < rate:
            stage = rng.choice(STAGES)
            faults.append({"stage": stage, "kind": rng.choice(fault_kinds(stage)), "frame": frame})
    return faults


def write_scenes(out, frames):
    src = ROOT / "examples" / "replay"
    lines = [json.loads(l) for l in (src / "scenes.jsonl").read_text().splitlines() if l.strip()]
    scenes = out / "scenes"
    scenes.mkdir(parents=True, exist_ok=True)
    with open(scenes / "scenes.jsonl", "w") as f:
        for i in range(frames):
            line = dict(lines[i % len(lines)])
            line["id"] = f"soak{i:06d}"
            f.write(json.dumps(line) + "\n")
    link = scenes / "images"
    if not link.exists():
        link.symlink_to(src / "images")
    return scenes


def write_config(out, faults, bin_dir):
    # The shipped checkpoints, or the folder the pipeline tests run on (DUALPATH_TEST_MODELS).
    models = Path(os.environ.get("DUALPATH_SOAK_MODELS", ROOT / "models"))
    text = f"""[models]
planner = "{models / 'tiny-planner'}"
arbiter = "{models / 'tiny-arbiter'}"

[preprocess]
min_pixels = 16384
max_pixels = 65536

[compute]
threads = 1

[gates]
tau = 0.44
deadline_ms = {DEADLINE_MS}

[supervisor]
heartbeat_interval_ms = 50
heartbeat_timeout_ms = 700
backoff_initial_ms = 50
backoff_max_ms = 200
# Every injected crash and hang is restarted: the bound is not what a soak measures.
restart_intensity = 1000
restart_period_s = 60
bin_dir = "{bin_dir}"
"""
    for f in faults:
        text += f'\n[[faults]]\nstage = "{f["stage"]}"\nkind = "{f["kind"]}"\nframe = {f["frame"]}\n'
        if f["kind"] == "slow":
            text += f"ms = {DEADLINE_MS + 500}\n"
    path = out / "soak.toml"
    path.write_text(text)
    return path


def fired_faults(logs):
    """The faults the stages logged as injected (`injecting fault ... fault=STAGE:KIND@FRAME`)."""
    fired = []
    for log in sorted(logs.glob("*.log")) if logs.is_dir() else []:
        for line in log.read_text(errors="replace").splitlines():
            if "injecting fault" not in line or "fault=" not in line:
                continue
            spec = line.split("fault=", 1)[1].split()[0]
            stage, rest = spec.split(":", 1)
            kind, at = rest.split("@", 1)
            fired.append({"stage": stage, "kind": kind, "frame": int(at.split(":")[0])})
    return fired


def on_path(stage, decision):
    """Whether the decision needed `stage`: every stage before the decoders, and the decoder
    of the frame's route."""
    if not stage.endswith("decoder"):
        return True
    return stage == f"{decision['route']}-decoder"


def process_table(root_pid):
    """pid -> (name, rss_kib) of root_pid and its children."""
    table = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            status = Path(f"/proc/{entry}/status").read_text()
        except OSError:
            continue
        fields = dict(l.split(":", 1) for l in status.splitlines() if ":" in l)
        pid, ppid = int(entry), int(fields.get("PPid", "0").strip())
        if pid != root_pid and ppid != root_pid:
            continue
        rss = int(fields.get("VmRSS", "0 kB").split()[0])
        try:
            argv0 = Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0")[0].decode(errors="replace")
        except OSError:
            continue
        name = "supervisor" if pid == root_pid else Path(argv0).name.removeprefix("dualpath-")
        table[pid] = (name, rss)
    return table


def sample_memory(proc, decisions_path, samples, stop):
    """Appends (elapsed_s, decided_frames, {pid: (name, rss_kib)}) once a second."""
    t0 = time.monotonic()
    while not stop.is_set() and proc.poll() is None:
        try:
            decided = sum(1 for _ in open(decisions_path))
        except OSError:
            decided = 0
        samples.append((time.monotonic() - t0, decided, process_table(proc.pid)))
        stop.wait(1.0)


def slope_mib_per_kframe(points):
    """Least-squares slope of (frames, kib) points, in MiB per 1,000 frames."""
    if len(points) < 3:
        return None
    n = len(points)
    mx = sum(x for x, _ in points) / n
    my = sum(y for _, y in points) / n
    var = sum((x - mx) ** 2 for x, _ in points)
    if var == 0:
        return None
    cov = sum((x - mx) * (y - my) for x, y in points)
    return cov / var * 1000 / 1024


def memory_report(samples):
    """Per process (name#pid): rss at its first and last sample and the slope."""
    series = {}
    for _, decided, table in samples:
        for pid, (name, rss) in table.items():
            series.setdefault(f"{name}#{pid}", []).append((decided, rss))
    report = {}
    for key, points in sorted(series.items()):
        # The first samples are model loading; the slope is taken once frames flow.
        steady = [p for p in points if p[0] > 0]
        report[key] = {
            "samples": len(points),
            "rss_start_mib": round(points[0][1] / 1024, 1),
            "rss_end_mib": round(points[-1][1] / 1024, 1),
            "slope_mib_per_1000_frames": None
            if slope_mib_per_kframe(steady) is None
            else round(slope_mib_per_kframe(steady), 3),
        }
    return report


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10000)
    ap.add_argument("--fault-rate", type=float, default=0.004, help="faults per frame")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--bin-dir", type=Path, default=ROOT / "target" / "release",
                    help="folder of dualpath and the stage binaries")
    ap.add_argument("--check", action="store_true", help="exit 1 when an invariant fails")
    args = ap.parse_args()
    if args.frames < 1 or not 0 <= args.fault_rate <= 0.5:
        sys.exit("soak: --frames must be positive and --fault-rate within [0, 0.5]")
    binary = args.bin_dir / "dualpath"
    if not binary.is_file():
        sys.exit(f"soak: {binary} is missing (cargo build --release, or --bin-dir)")

    args.out.mkdir(parents=True, exist_ok=True)
    rng = random.Random(args.seed)
    faults = draw_faults(args.frames, args.fault_rate, rng)
    scenes = write_scenes(args.out, args.frames)
    config = write_config(args.out, faults, args.bin_dir.resolve())
    run_out = args.out / "run"
    decisions_path = run_out / "decisions.jsonl"
    if decisions_path.exists():
        decisions_path.unlink()

    cmd = [str(binary), "run", "--quiet", "--config", str(config), "--scenes", str(scenes), "--out", str(run_out)]
    started = time.monotonic()
    with open(args.out / "run.log", "w") as log:
        proc = subprocess.Popen(cmd, stderr=log, stdout=log)
        samples, stop = [], threading.Event()
        sampler = threading.Thread(target=sample_memory, args=(proc, decisions_path, samples, stop))
        sampler.start()
        code = proc.wait()
        stop.set()
        sampler.join()
    wall_s = time.monotonic() - started

    failures = []
    if code != 0:
        failures.append(f"dualpath run exited {code} (see {args.out / 'run.log'})")
    decisions = [json.loads(l) for l in open(decisions_path)] if decisions_path.exists() else []
    ids = [d["id"] for d in decisions]
    want = [f"soak{i:06d}" for i in range(args.frames)]
    if ids != want:
        lost = len(set(want) - set(ids))
        doubled = len(ids) - len(set(ids))
        failures.append(f"decisions do not match the frames: {len(ids)} of {args.frames}, {lost} lost, {doubled} doubled")
    summary = json.loads((run_out / "summary.json").read_text()) if (run_out / "summary.json").exists() else {}
    # A fault fires only if its stage works on its frame: not when the frame was lost upstream
    # first, nor for a decoder the frame was not routed to. The stages log each one that fires.
    fired = fired_faults(run_out / "logs")
    expected_restarts = {s: sum(1 for f in fired if f["stage"] == s and f["kind"] in ("crash", "hang")) for s in STAGES}
    restarts = summary.get("restarts", {})
    for s in STAGES:
        if restarts.get(s, 0) != expected_restarts[s]:
            failures.append(f"{s}: {restarts.get(s, 0)} restarts, {expected_restarts[s]} crashes and hangs fired")
    by_frame = dict(enumerate(decisions))
    needed = [f for f in fired if f["frame"] in by_frame and on_path(f["stage"], by_frame[f["frame"]])]
    undegraded = [f for f in needed if by_frame[f["frame"]]["degraded"] is None]
    if undegraded:
        failures.append(f"{len(undegraded)} frames whose needed stage failed were decided as if it had not: {undegraded[:3]}")
    degraded = {}
    for d in decisions:
        degraded[d["degraded"] or "none"] = degraded.get(d["degraded"] or "none", 0) + 1
    recoveries = [ms for v in summary.get("recovery_ms", {}).values() for ms in v]

    report = {
        "frames": args.frames,
        "decisions": len(decisions),
        "fault_rate": args.fault_rate,
        "seed": args.seed,
        "faults": len(faults),
        "faults_fired": len(fired),
        "faults_by_kind": {k: sum(1 for f in faults if f["kind"] == k) for k in sorted({f["kind"] for f in faults})},
        "restarts": restarts,
        "expected_restarts": expected_restarts,
        "recovery_ms_max": round(max(recoveries), 1) if recoveries else None,
        "degraded": degraded,
        "wall_s": round(wall_s, 1),
        "load_average": os.getloadavg(),
        "memory": memory_report(samples),
        "failures": failures,
    }
    (args.out / "soak.json").write_text(json.dumps(report, indent=2) + "\n")
    md = [f"# Soak: {args.frames} frames, {len(faults)} faults (rate {args.fault_rate}, seed {args.seed})", "",
          f"- wall {report['wall_s']} s, load average {', '.join(f'{x:.2f}' for x in report['load_average'])}",
          f"- decisions {len(decisions)}; degraded {degraded}",
          f"- restarts {restarts} (expected {expected_restarts}); slowest recovery {report['recovery_ms_max']} ms",
          f"- {'no invariant failed' if not failures else 'FAILED: ' + '; '.join(failures)}", "",
          "| process | samples | RSS start MiB | RSS end MiB | slope MiB / 1000 frames |", "|---|---|---|---|---|"]
    for key, m in report["memory"].items():
        md.append(f"| {key} | {m['samples']} | {m['rss_start_mib']} | {m['rss_end_mib']} | {m['slope_mib_per_1000_frames']} |")
    (args.out / "soak.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    if args.check and failures:
        sys.exit(1)


if __name__ == "__main__":
    main()
