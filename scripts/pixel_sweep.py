#!/usr/bin/env python3
r"""The pixel budget's cost: the encoder's and the whole fast and slow path's latency of a
planner at several `max_pixels`, measured with `dualpath run` on one replay folder, in one
table (docs/dense-targets.md lists the token grids; docs/RESULTS.md discusses the sweep).

For each budget it runs the pipeline twice, always-fast (tau 1) and always-slow (tau 0), on
a copy of the base config with `[preprocess] min_pixels/max_pixels` and `[gates] tau`
replaced and the model paths made absolute; the figures are those of each run's
summary.json (per-stage profile, end-to-end latency of the evaluated frames), beside the
one-minute load average before and after the run. Run by hand on a quiet machine:

  python3 scripts/pixel_sweep.py --dualpath target/release/dualpath \
      --config configs/default.toml --scenes examples/replay \
      --budgets 65536,147456,262144 --work /tmp/sweep --out /tmp/sweep/latency.md

Standard library only.
"""
import argparse
import json
import os
import pathlib
import re
import subprocess
import sys


def configured(base_text, base_dir, min_pixels, max_pixels, tau):
    """The base config with the budget and tau set and the [models] paths absolute."""
    out, section, seen = [], None, set()
    for line in base_text.splitlines():
        m = re.match(r"\s*\[([^\]]+)\]\s*$", line)
        if m:
            section = m.group(1).strip()
        key = re.match(r"\s*([a-z_]+)\s*=", line)
        key = key.group(1) if key else None
        if section == "models" and key in ("planner", "arbiter"):
            path = re.search(r'"([^"]+)"', line).group(1)
            line = f'{key} = "{(base_dir / path).resolve()}"'
        elif section == "preprocess" and key in ("min_pixels", "max_pixels"):
            line = f"{key} = {min_pixels if key == 'min_pixels' else max_pixels}"
        elif section == "gates" and key == "tau":
            line = f"tau = {tau}"
        else:
            out.append(line)
            continue
        seen.add((section, key))
        out.append(line)
    want = {("models", "planner"), ("models", "arbiter"), ("preprocess", "min_pixels"),
            ("preprocess", "max_pixels"), ("gates", "tau")}
    if seen != want:
        sys.exit(f"pixel_sweep: the base config lacks {sorted(want - seen)}; set them there first")
    return "\n".join(out) + "\n"


def run(dualpath, config, scenes, out):
    load0 = os.getloadavg()[0]
    proc = subprocess.run([dualpath, "run", "--config", str(config), "--scenes", str(scenes),
                           "--out", str(out), "--quiet"], capture_output=True, text=True)
    load1 = os.getloadavg()[0]
    if proc.returncode != 0:
        sys.exit(f"pixel_sweep: {config}: dualpath run failed:\n{proc.stderr[-2000:]}")
    summary = json.loads((out / "summary.json").read_text())
    return summary, (load0, load1)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dualpath", default="target/release/dualpath")
    ap.add_argument("--config", default="configs/default.toml")
    ap.add_argument("--scenes", default="examples/replay")
    ap.add_argument("--budgets", default="65536,147456,262144", help="max_pixels values, comma-separated")
    ap.add_argument("--min-pixels", type=int, default=16384)
    ap.add_argument("--work", required=True, help="folder for the configs and the runs")
    ap.add_argument("--out", help="the markdown table (also printed)")
    args = ap.parse_args()

    base = pathlib.Path(args.config)
    base_text = base.read_text()
    work = pathlib.Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    for budget in [int(b) for b in args.budgets.split(",")]:
        row = {"max_pixels": budget}
        for mode, tau in (("fast", 1.0), ("slow", 0.0)):
            config = work / f"px{budget}-{mode}.toml"
            config.write_text(configured(base_text, base.parent, args.min_pixels, budget, tau))
            summary, load = run(args.dualpath, config, args.scenes, work / f"px{budget}-{mode}")
            stages = summary["profile"]["stages"]
            lat = summary["eval"]["latency_ms"]
            row[mode] = {
                "encoder_mean_ms": stages["encoder"]["mean_ms"],
                "encoder_p50_ms": stages["encoder"]["p50_ms"],
                "latency_mean_ms": lat["all"]["mean"],
                "latency_p95_ms": lat["all"]["p95"],
                "plan_acc": summary["eval"]["planning_accuracy"],
                "load": load,
            }
        rows.append(row)
        print(f"pixel_sweep: max_pixels {budget} done", file=sys.stderr)
    (work / "latency.json").write_text(json.dumps(rows, indent=1) + "\n")
    lines = [
        "| max_pixels | encoder ms (mean / p50) | always-fast ms (mean / p95) | always-slow ms (mean / p95) "
        "| slow / fast | load avg (fast run, slow run) |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        f, s = r["fast"], r["slow"]
        lines.append(
            f"| {r['max_pixels']:,} | {f['encoder_mean_ms']:.1f} / {f['encoder_p50_ms']:.1f} "
            f"| {f['latency_mean_ms']:.1f} / {f['latency_p95_ms']:.1f} "
            f"| {s['latency_mean_ms']:.1f} / {s['latency_p95_ms']:.1f} "
            f"| {s['latency_mean_ms'] / f['latency_mean_ms']:.2f} "
            f"| {f['load'][0]:.1f}-{f['load'][1]:.1f}, {s['load'][0]:.1f}-{s['load'][1]:.1f} |"
        )
    table = "\n".join(lines) + "\n"
    print(table)
    if args.out:
        pathlib.Path(args.out).write_text(table)


if __name__ == "__main__":
    main()
