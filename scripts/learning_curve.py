#!/usr/bin/env python3
r"""The perception stage's learning curve: the validation accuracies that `train_planner.py
perception` runs on nested subsets of one split reached, side by side, as one markdown
table and one PNG (docs/RESULTS.md).

Each run is `FRAMES=WORK`, the number of training frames and the run's --work folder
(its perception_report.json is read: per-frame facts beside their majority class, dense
token accuracy per level and field beside the field's majority class). Runs are ordered by
frames, then steps; a longer schedule on the same frames is its own column, and its own
line in the PNG:

  $VENV/bin/python scripts/learning_curve.py \
      --run 5000=$DATA/runs/perc-5000/work --run 10000=$DATA/runs/perc-10000/work \
      --run 30154=$DATA/runs/perc-all/work --out-md curve.md --out-png curve.png

The runs must share their validation frames and pixel budget (checked). matplotlib is
needed for the PNG only.
"""
import argparse
import json
import pathlib
import sys


def load(spec):
    frames, _, work = spec.partition("=")
    if not frames.isdigit() or not work:
        sys.exit(f"--run {spec!r}: expected FRAMES=WORK")
    path = pathlib.Path(work) / "perception_report.json"
    if not path.is_file():
        sys.exit(f"--run {spec!r}: no {path} (has the run finished an evaluation?)")
    return int(frames), json.loads(path.read_text())


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", action="append", required=True, help="FRAMES=WORK, once per run")
    ap.add_argument("--out-md", help="the markdown tables (also printed)")
    ap.add_argument("--out-png")
    args = ap.parse_args()
    runs = sorted((load(s) for s in args.run), key=lambda run: (run[0], run[1]["steps"]))
    first = runs[0][1]
    for n, r in runs[1:]:
        for key in ("val_frames", "min_pixels", "max_pixels", "grid_thw"):
            if r[key] != first[key]:
                sys.exit(f"the {n}-frame run has {key} {r[key]}, the {runs[0][0]}-frame run {first[key]}")
    # The facts every run reports (a run before a fact was added has none for it).
    facts = [k for k in first["facts"] if all(k in r["facts"] for _, r in runs)]
    levels = list(next(iter(first["dense"].values()))["accuracy"])
    head = " | ".join(f"{n:,} frames ({r['steps']} steps)" for n, r in runs)
    lines = [f"Per-frame facts, {first['val_frames']} complex validation frames (%):", "",
             f"| fact | majority | {head} |", "|---|---|" + "---|" * len(runs)]
    for k in facts:
        cells = " | ".join(f"{100 * r['facts'][k]['accuracy']:.1f}" for _, r in runs)
        lines.append(f"| {k} | {100 * first['facts'][k]['majority']:.1f} | {cells} |")
    lines += ["", "Dense token accuracy per level (%; light and motion on the tokens that show one):", "",
              f"| field | level | majority | {head} |", "|---|---|---|" + "---|" * len(runs)]
    for field, d in first["dense"].items():
        for lvl in levels:
            cells = " | ".join(f"{100 * r['dense'][field]['accuracy'][lvl]:.1f}" for _, r in runs)
            lines.append(f"| {field} ({d['tokens']:,} tokens) | {lvl} | {100 * d['majority']:.1f} | {cells} |")
    table = "\n".join(lines) + "\n"
    print(table)
    if args.out_md:
        pathlib.Path(args.out_md).write_text(table)
    if args.out_png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5))
        colours = plt.cm.tab20.colors
        # One line per schedule (steps): the nested subsets at one schedule make the curve,
        # a longer schedule is drawn beside it, dashed, in the same colours.
        schedules = sorted({r["steps"] for _, r in runs})
        for j, steps in enumerate(schedules):
            group = [(n, r) for n, r in runs if r["steps"] == steps]
            xs = [n for n, _ in group]
            style = dict(linestyle="-" if j == 0 else "--", marker="o" if j == 0 else "s")
            for i, k in enumerate(facts):
                a.plot(xs, [100 * r["facts"][k]["accuracy"] for _, r in group], color=colours[i % len(colours)],
                       label=k if j == 0 else None, **style)
            for i, field in enumerate(first["dense"]):
                lvl = levels[0]
                b.plot(xs, [100 * r["dense"][field]["accuracy"][lvl] for _, r in group],
                       color=colours[(2 * i) % len(colours)], label=f"{field} ({lvl}, {steps} steps)", **style)
        a.set_title("per-frame facts (val, complex frames; dashed: " + ", ".join(f"{s} steps" for s in schedules[1:]) + ")"
                    if len(schedules) > 1 else "per-frame facts (val, complex frames)")
        b.set_title("dense token accuracy (val)")
        for ax in (a, b):
            ax.set_xscale("log")
            ax.set_xlabel("training frames")
            ax.set_ylabel("accuracy, %")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=6, ncol=2)
        fig.tight_layout()
        fig.savefig(args.out_png, dpi=90)
        print(f"learning curve -> {args.out_png}", file=sys.stderr)


if __name__ == "__main__":
    main()
