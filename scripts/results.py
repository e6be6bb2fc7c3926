#!/usr/bin/env python3
"""Regenerates docs/RESULTS-tables.md, the tables docs/RESULTS.md discusses, from the
commands that measure them.

    python scripts/results.py --work DATA --dualpath target/release/dualpath \
        [--python VENV/bin/python] [--ceiling-python CEILING_VENV/bin/python]

--work is the training folder of docs/training.md (its DATA); VENV and CEILING_VENV are the
venvs of docs/training.md and scripts/facts_ceiling.py:

    WORK/data                   datagen output (world.jsonl, priors.jsonl)
    WORK/ann/{train,val,test}   annotate splits, WORK/ann/labels.jsonl
    WORK/previous-planner       the planner shipped before the tiny recipe (a copy)
    WORK/init-planner           the tiny random init
    WORK/sft/model              the tiny SFT planner (first SFT run)
    WORK/sft2/model             SFT continued from it (optional; models/tiny-planner)
    WORK/grpo/model             GRPO from the last tiny SFT planner
    WORK/sft-p/model            the shipped small recipe: the perception stage, then SFT
                                with the tower frozen (models/small-planner)
    WORK/grpo-p/model           GRPO from it
    WORK/grpo-{base,logic,risk} the reward ablation: GRPO from WORK/sft/model for the same
                                steps with R_base, R_base + R_logic and the full R; and
    WORK/grpo-risk960           the full R for four times the steps (optional)
    WORK/arbiter                scripts/train_arbiter.sh's WORK (w_r ablation, tau sweep)
    WORK/previous-default.toml  the configs/default.toml shipped before (optional; Table 2's
                                last row)

Each measurement is written under WORK/results/ and reused when it is already there (delete
a file to measure it again). The shipped models (configs/default.toml) give Table 2 and the
long-tail table. Nothing here trains; a row whose inputs are missing is reported as missing.
"""
import argparse
import json
import pathlib
import re
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
ACTION_LINE = re.compile(r"action: lateral=(\w+); longitudinal=(\w+)\s*$")
# Table 1's planner rows: the tiny recipe's (SFT from the random init) and the shipped small
# recipe's (the perception stage, then SFT with the tower frozen; docs/training.md).
TINY_PLANNERS = [("tiny: shipped before the tiny recipe (plain SFT, old labels)", "previous", "previous-planner"),
                 ("tiny: random init", "init", "init-planner"),
                 ("tiny: SFT (1,200 steps)", "sft", "sft/model"),
                 ("tiny: SFT (continued, 2,400 steps; the tests' planner)", "sft2", "sft2/model"),
                 ("tiny: SFT (2,400 steps) + GRPO (240 steps)", "grpo", "grpo/model")]
SMALL_PLANNERS = [("small: perception stage + SFT (frozen tower, 900 steps; shipped)", "sft-p", "sft-p/model"),
                  ("small: perception stage + SFT + GRPO (240 steps)", "grpo-p", "grpo-p/model")]
LONGTAIL = ["night", "low_visibility", "construction", "intersection", "dense_urban", "traffic_sign"]


def run(cmd, out=None, **kw):
    print("+", " ".join(str(c) for c in cmd), file=sys.stderr, flush=True)
    if out is None:
        subprocess.run([str(c) for c in cmd], check=True, **kw)
    else:
        with open(out, "w") as f:
            subprocess.run([str(c) for c in cmd], check=True, stdout=f, **kw)


def pct(x):
    return "–" if x is None else f"{100 * x:.2f}"


class Results:
    def __init__(self, args):
        self.a = args
        self.work = pathlib.Path(args.work)
        self.res = self.work / "results"
        self.res.mkdir(parents=True, exist_ok=True)
        self.labels = self.work / "ann/labels.jsonl"
        self.test = self.work / "ann/test"
        # Scored against the test split's own labels: the whole set's would count every
        # frame of the other splits as a missing prediction.
        self.test_labels = self.test / "labels.jsonl"
        self.d = str(pathlib.Path(args.dualpath).resolve())

    def eval_json(self, predictions, name, labels=None):
        out = self.res / f"{name}.eval.json"
        if not out.is_file():
            run([self.d, "eval", "--labels", labels or self.test_labels, "--predictions", predictions, "--quiet"], out)
        return json.loads(out.read_text())

    # ------------------------------------------------------------ Table 1

    def planner_outputs(self, name, planner, arbiter=None):
        """Greedy fast and slow answers of one planner on every test frame; `arbiter` (one
        that reads the planner's width; the tiny one by default) gives the P_complex column."""
        out = self.res / f"planner-{name}"
        if not (out / "predictions_all_slow.jsonl").is_file():
            if not (pathlib.Path(planner) / "model.safetensors").is_file():
                return None
            run([self.a.python, ROOT / "scripts/train_planner.py", "eval", "--frames", self.test,
                 "--labels", self.labels, "--planner", planner, "--arbiter", arbiter or ROOT / "models/tiny-arbiter",
                 "--dualpath", self.d, "--out", out])
        return {
            "slow": self.eval_json(out / "predictions_all_slow.jsonl", f"{name}-slow"),
            "fast": self.eval_json(out / "predictions_all_fast.jsonl", f"{name}-fast"),
        }

    def baselines(self):
        rows = {}
        for name, extra in (("idm-privileged", []), ("idm-perception", ["--perception", "--priors", self.work / "data"])):
            pred = self.res / f"{name}.jsonl"
            if not pred.is_file():
                run([self.d, "baseline", "idm-mobil", "--scenes", self.test, "--out", pred, *extra])
            rows[name] = self.eval_json(pred, name)
        ceil = self.res / "facts-ceiling.json"
        if not ceil.is_file() and self.a.ceiling_python:
            run([self.a.ceiling_python, ROOT / "scripts/facts_ceiling.py", self.work / "ann", "--cv", "0", "--json", ceil],
                self.res / "facts-ceiling.md", env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
        rows["facts"] = json.loads(ceil.read_text()) if ceil.is_file() else None
        return rows

    def table1(self):
        base = self.baselines()
        planners = [(label, name, self.work / folder, None) for label, name, folder in TINY_PLANNERS]
        planners += [(label, name, self.work / folder, ROOT / "models/small-arbiter") for label, name, folder in SMALL_PLANNERS]
        lines = [
            "| planner | Plan Acc | straight | left | right | keep | accel | decel | stop | F1_per | LCS | fast-path Plan Acc |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]

        def row(label, e, fast=None):
            lat, lon = e["lateral_f1"], e["longitudinal_f1"]
            cells = [pct(e["planning_accuracy"])] + [pct(lat[k]) for k in ("straight", "left", "right")]
            cells += [pct(lon[k]) for k in ("keep", "accelerate", "decelerate", "stop")]
            cells += [pct(e.get("f1_per")) if fast is not None else "–", pct(e.get("lcs")) if fast is not None else "–"]
            cells += [pct(fast["planning_accuracy"]) if fast else "–"]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")

        facts = base["facts"]
        if facts:
            acc = facts_test_accuracy(facts)
            lines.append(f"| facts ceiling (trees on the truth facts) | {pct(acc)} | | | | | | | | – | – | – |")
        row("IDM+MOBIL, privileged (exact object list)", base["idm-privileged"])
        row("IDM+MOBIL, perception-level (priors)", base["idm-perception"])
        for label, name, path, arbiter in planners:
            o = self.planner_outputs(name, path, arbiter)
            if o is None:
                lines.append(f"| {label} | missing: no {path} | | | | | | | | | | |")
            else:
                row(f"{label} (slow path, every frame)", o["slow"], o["fast"])
        return "\n".join(lines)

    def by_complexity(self, predictions):
        """Planning accuracy on the complex and on the simple test frames (the label's
        `complex`) of one prediction file: the dual-process premise compares the paths there."""
        labels = {}
        for line in self.test_labels.read_text().splitlines():
            if line.strip():
                l = json.loads(line)
                labels[l["id"]] = l
        hits = {True: [0, 0], False: [0, 0]}
        for line in pathlib.Path(predictions).read_text().splitlines():
            if not line.strip():
                continue
            p = json.loads(line)
            l = labels.get(p["id"])
            if l is None:
                continue
            m = ACTION_LINE.search(p.get("output") or "")
            a = l["action"]
            hit = bool(m) and (m.group(1), m.group(2)) == (a["lateral"], a["longitudinal"])
            hits[bool(l["complex"])][0] += hit
            hits[bool(l["complex"])][1] += 1
        return {k: (h / n if n else None, n) for k, (h, n) in (("complex", hits[True]), ("simple", hits[False]))}

    def premise(self):
        """Fast against slow path per frame kind, for every trained planner."""
        lines = ["| planner | complex: fast | complex: slow | simple: fast | simple: slow |", "|---|---|---|---|---|"]
        n = None
        # Every trained planner of Table 1 (the random init has no path worth comparing).
        for label, name, _ in [p for p in TINY_PLANNERS if p[1] != "init"] + SMALL_PLANNERS:
            out = self.res / f"planner-{name}"
            if not (out / "predictions_all_slow.jsonl").is_file():
                lines.append(f"| {label} | missing | | | |")
                continue
            f = self.by_complexity(out / "predictions_all_fast.jsonl")
            sl = self.by_complexity(out / "predictions_all_slow.jsonl")
            n = (f["complex"][1], f["simple"][1])
            lines.append(f"| {label} | {pct(f['complex'][0])} | {pct(sl['complex'][0])} | {pct(f['simple'][0])} | "
                         f"{pct(sl['simple'][0])} |")
        if n:
            lines.append(f"\n(test split: {n[0]} complex, {n[1]} simple frames)")
        return "\n".join(lines)

    def rewards(self):
        """The reward ablation: GRPO from the same SFT planner for the same steps, with R_base,
        then + R_logic, then + R_risk; each planner's slow path on every test frame."""
        lines = ["| rewards | Plan Acc (slow) | complex frames | F1_per | LCS |", "|---|---|---|---|---|"]
        rows = [("none (SFT)", "sft", self.work / "sft/model")]
        rows += [(label, f"grpo-{k}", self.work / f"grpo-{k}/model")
                 for label, k in (("R_base", "base"), ("R_base + R_logic", "logic"), ("R_base + R_logic + R_risk", "risk"),
                                  ("R_base + R_logic + R_risk, 4x the steps", "risk960"))]
        for label, name, path in rows:
            o = self.planner_outputs(name, path)
            if o is None:
                lines.append(f"| {label} | missing: no {path} | | | |")
                continue
            e = o["slow"]
            c = self.by_complexity(self.res / f"planner-{name}/predictions_all_slow.jsonl")["complex"][0]
            lines.append(f"| {label} | {pct(e['planning_accuracy'])} | {pct(c)} | {pct(e.get('f1_per'))} | {pct(e.get('lcs'))} |")
        return "\n".join(lines)

    # ------------------------------------------------------------ Table 2 and long tail

    def run_summary(self, name, scenes, tau, previous=False):
        """`dualpath run --monolithic` of the shipped config (tau replaced when given), or with
        `previous` the config shipped before (WORK/previous-default.toml, a copy of the old
        configs/default.toml; the tiny models it names still ship in models/)."""
        out = self.res / f"run-{name}"
        if not (out / "summary.json").is_file():
            src = self.work / "previous-default.toml" if previous else ROOT / "configs/default.toml"
            cfg = src.read_text().replace('"../models/', f'"{ROOT}/models/')
            lines = [f"tau = {tau}" if l.startswith("tau = ") and tau is not None else l for l in cfg.splitlines()]
            out.mkdir(parents=True, exist_ok=True)
            (out / "config.toml").write_text("\n".join(lines) + "\n")
            run([self.d, "run", "--config", out / "config.toml", "--scenes", scenes, "--out", out, "--monolithic", "--quiet"])
        return json.loads((out / "summary.json").read_text())

    def table2(self):
        rows = [("always-fast", "fast", 1.0), ("always-slow", "slow", 0.0), ("routed (shipped tau)", "routed", None)]
        s = {name: self.run_summary(name, self.test, tau) for _, name, tau in rows}
        if (self.work / "previous-default.toml").is_file():
            rows.append(("routed, the models shipped before (WORK/previous-default.toml)", "previous-routed", None))
            s["previous-routed"] = self.run_summary("previous-routed", self.test, None, previous=True)
        slow_mean = s["slow"]["eval"]["latency_ms"]["all"]["mean"]
        lines = ["| mode | mean latency (ms) | x always-slow | routing F1 | FNR | slow share | Plan Acc | LCS |",
                 "|---|---|---|---|---|---|---|---|"]
        for label, name, _ in rows:
            e = s[name]["eval"]
            m = e["latency_ms"]["all"]["mean"]
            r = e["routing"]
            lines.append(f"| {label} | {m:.1f} | {m / slow_mean:.3f} | {pct(r['f1'])} | {pct(r['fnr'])} | "
                         f"{pct(r['slow_share'])} | {pct(e['planning_accuracy'])} | {pct(e['lcs'])} |")
        tau = s["routed"]["routing"]["tau"]
        return "\n".join(lines), tau

    def longtail(self):
        lines = ["| subset | frames | Plan Acc | LCS | routing F1 | FNR | slow share |", "|---|---|---|---|---|---|---|"]
        for p in LONGTAIL:
            folder = ROOT / "examples/longtail" / p
            if not folder.is_dir():
                lines.append(f"| {p} | missing | | | | | |")
                continue
            e = self.run_summary(f"longtail-{p}", folder, None)["eval"]
            r = e["routing"]
            lines.append(f"| {p} | {e['samples']} | {pct(e['planning_accuracy'])} | {pct(e['lcs'])} | {pct(r['f1'])} | "
                         f"{pct(r['fnr'])} | {pct(r['slow_share'])} |")
        return "\n".join(lines)

    # ------------------------------------------------------------ Arbiter ablations

    def arbiter(self):
        w = self.work / "arbiter"
        out = []
        rows = []
        for wr in (1, 0):
            f = w / f"cal-test-wr{wr}/sweep.json"
            if not f.is_file():
                rows.append(f"| {wr} | missing ({f}) | | | |")
                continue
            c = json.loads(f.read_text())["chosen"]
            rows.append(f"| {wr} | {c['tau']:.2f} | {pct(c.get('f1'))} | {pct(c.get('fnr'))} | {pct(c.get('slow_share'))} |")
        out.append("| w_r | tau (chosen on val) | routing F1 (test) | FNR (test) | slow share |\n|---|---|---|---|---|\n" + "\n".join(rows))
        # The same comparison at fixed taus: the risk term moves complex frames' scores up,
        # so at one tau it lowers the FNR; each model's own val-chosen tau hides that.
        sweeps = {}
        for wr in (1, 0):
            f = w / f"cal-test-wr{wr}/sweep.json"
            if f.is_file():
                sweeps[wr] = {round(r["tau"], 2): r for r in json.loads(f.read_text())["sweep"]}
        if len(sweeps) == 2:
            taus = sorted({round(json.loads((w / f"cal-test-wr{wr}/sweep.json").read_text())["chosen"]["tau"], 2)
                           for wr in (1, 0)} | {0.5, 0.6, 0.7})
            fixed = ["| tau | FNR w_r = 1 | FNR w_r = 0 | slow share w_r = 1 | slow share w_r = 0 |", "|---|---|---|---|---|"]
            for t in taus:
                a, b = sweeps[1].get(t), sweeps[0].get(t)
                if a and b:
                    fixed.append(f"| {t:.2f} | {pct(a['fnr'])} | {pct(b['fnr'])} | {pct(a['slow_share'])} | {pct(b['slow_share'])} |")
            out.append("\n".join(fixed))
        sweep = w / "cal-val-wr1/sweep.md"
        out.append(sweep.read_text() if sweep.is_file() else f"missing: {sweep}")
        return out


def facts_test_accuracy(report):
    """The facts row's test accuracy from facts_ceiling.py's JSON report."""
    return report["rows"]["facts"]["accuracy"]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", required=True)
    ap.add_argument("--dualpath", required=True)
    ap.add_argument("--python", default=sys.executable, help="a Python with torch/transformers (train_planner.py eval)")
    ap.add_argument("--ceiling-python", default=None, help="a Python with scikit-learn (facts_ceiling.py)")
    ap.add_argument("--out", default=str(ROOT / "docs/RESULTS-tables.md"))
    ap.add_argument("--skip", nargs="*", default=[], choices=["table1", "premise", "rewards", "table2", "longtail", "arbiter"])
    args = ap.parse_args()
    r = Results(args)
    load = open("/proc/loadavg").read().split()[:3]
    parts = {}
    if "table1" not in args.skip:
        parts["table1"] = r.table1()
    if "premise" not in args.skip:
        parts["premise"] = r.premise()
    if "rewards" not in args.skip:
        parts["rewards"] = r.rewards()
    if "table2" not in args.skip:
        parts["table2"], parts["tau"] = r.table2()
    if "longtail" not in args.skip:
        parts["longtail"] = r.longtail()
    if "arbiter" not in args.skip:
        parts["arbiter"] = r.arbiter()
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    generated = pathlib.Path(args.out)
    text = [f"<!-- generated by scripts/results.py at {stamp}, load average {' '.join(load)} -->"]
    for k, v in parts.items():
        text.append(f"## {k}\n")
        text.append("\n\n".join(v) if isinstance(v, list) else str(v))
    generated.write_text("\n\n".join(text) + "\n")
    print(f"tables -> {generated}", file=sys.stderr)


if __name__ == "__main__":
    main()
