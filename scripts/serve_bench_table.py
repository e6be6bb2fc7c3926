#!/usr/bin/env python3
"""The live-serving tables of docs/PERFORMANCE.md from scripts/bench_serve.sh runs.

    scripts/serve_bench_table.py WORK/serve-bench rust-10 rust-20 python-10 python-20

Each run folder has client.json (the client's summary), rss.jsonl (resident memory of every
process at start and end), load-start.txt / load-end.txt (uptime) and serve/summary.json.
"""
import json
import sys
from pathlib import Path


def load(run: Path):
    client = json.loads((run / "client.json").read_text())
    summary = json.loads((run / "serve" / "summary.json").read_text())
    rss = [json.loads(line) for line in (run / "rss.jsonl").read_text().splitlines()]
    loads = [(run / f).read_text().split("load average:")[1].strip() for f in ("load-start.txt", "load-end.txt")]
    return client, summary, rss, loads


def latency(client):
    c = client["capture_to_decision_ms"]
    return c["p50"], c["p99"], c["max"]


def main() -> None:
    root = Path(sys.argv[1])
    runs = sys.argv[2:]
    print("| client | rate | frames sent | answered | missing / twice | dropped_stale | capture-to-decision p50 / p99 / max, ms | load average at start, end |")
    print("|---|---|---|---|---|---|---|---|")
    for name in runs:
        client, summary, _, loads = load(root / name)
        kind, hz = name.split("-")
        sent = client["frames_sent"]
        answered = client.get("decisions", client.get("decisions_received"))
        missing = client.get("missing", len(client.get("missing_ids", [])))
        twice = client.get("answered_twice", len(client.get("duplicate_ids", [])))
        dropped = client["degraded"].get("dropped_stale", 0)
        p50, p99, mx = latency(client)
        print(f"| {kind} | {hz} Hz | {sent} | {answered} | {missing} / {twice} | {dropped} ({100 * dropped / sent:.1f} %) "
              f"| {p50:.1f} / {p99:.1f} / {mx:.1f} | {loads[0]}; {loads[1]} |")
    print()
    print("| run | " + " | ".join(f"{p} start / end, MB" for p in
          ["supervisor", "preprocess", "encoder", "arbiter", "fast decoder", "slow decoder"]) + " |")
    print("|---|" + "---|" * 6)
    for name in runs:
        _, _, rss, _ = load(root / name)
        by = {}
        for r in rss:
            by.setdefault(r["process"], {})[r["when"]] = r["rss_kb"] / 1024
        cells = [f"{v['start']:.1f} / {v['end']:.1f}" for v in by.values()]
        print(f"| {name} | " + " | ".join(cells) + " |")
    print()
    print("| run | bytes copied per frame, by stage (server's summary.json) |")
    print("|---|---|")
    for name in runs:
        _, summary, _, _ = load(root / name)
        copied = summary["transport"]["bytes_copied_per_frame"]
        print(f"| {name} | " + ", ".join(f"{k} {v:,.0f}" for k, v in sorted(copied.items())) + " |")


if __name__ == "__main__":
    main()
