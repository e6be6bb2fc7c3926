#!/usr/bin/env python3
"""The facts ceiling and its observability audit (docs/ceilings.md).

How well can the expert's reference meta-action be predicted from what the
S-CoT facts carry? A gradient-boosted tree classifier is trained on the train
split of an annotated folder and scored on its test split, with these inputs:

  blind          ego state (speed, acceleration, yaw rate) + navigation command
  facts          blind + the ground-truth S-CoT facts (environment, lanes,
                 critical objects: one-hot / ordinal / count features)
  facts+<h>      facts + one hidden variable of the generator at a time (the
                 speed limit, the lead vehicle's desired speed, its scheduled
                 braking, the light's time to change, scheduled crossings and
                 cut-ins) and all of them together: how much of the ceiling
                 each hidden variable holds
  facts+<o>      facts + one quantity the planner could observe but the facts
                 discretise away (the exact gap to the nearest on-path object,
                 its speed, the stop-line distance, the visibility range)

then, for the facts row, accuracy per reference action class and per risk
dimension (from OUT/annotations.jsonl, the engine's labels), the main
confusions, and a sweep of alternative thresholds for the distance bins and
the signal range (section 2a of docs/scot.md fixes the meanings, the
project the thresholds): which placement lets the facts carry more of the
decision.

The target is the reference meta-action `rollout.action` of world.jsonl
(12 joint classes, lateral x longitudinal); lateral-only and
longitudinal-only accuracy are read off the joint prediction.

Input: a folder as `dualpath annotate --out OUT` writes it:
OUT/{train,val,test}/{scenes,world}.jsonl and OUT/annotations.jsonl.

Usage (CEILING_VENV is a venv folder of your choice):
    python3 -m venv $CEILING_VENV
    $CEILING_VENV/bin/pip install scikit-learn numpy
    $CEILING_VENV/bin/python scripts/facts_ceiling.py OUT [--json F] [--cv 5]

Writes a JSON report (to --json, or after the markdown on stdout with
--json -) and markdown tables to stdout. Not run in CI (it needs sklearn and
an annotated data set).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections import Counter, defaultdict

import numpy as np

try:
    from sklearn.ensemble import HistGradientBoostingClassifier
except ImportError:  # pragma: no cover - a usage error, not a code path
    sys.exit("facts_ceiling.py needs scikit-learn: pip install scikit-learn numpy")

# S-CoT vocabularies (docs/scot.md section 2).
WEATHER = ["clear", "rain", "snow", "fog", "uncertain"]
LIGHTING = ["day", "dusk", "night", "uncertain"]
VISIBILITY = ["good", "reduced", "poor", "uncertain"]
SIGNAL = ["none", "green", "yellow", "red", "stop_sign", "uncertain"]
ZONE = ["none", "intersection", "construction", "crosswalk", "merge", "uncertain"]
SIDE = ["available", "conditional", "blocked", "none", "uncertain"]
CURRENT = ["free", "occupied", "blocked", "uncertain"]
ROUTE = ["keep", "left", "right"]
CLASSES = ["vehicle", "truck", "bus", "motorcycle", "cyclist", "pedestrian", "animal", "obstacle", "cone", "barrier"]
MOTOR = {"vehicle", "truck", "bus", "motorcycle"}
VRU = {"pedestrian", "cyclist"}
REGIONS = ["ego_path", "left_lane", "right_lane", "periphery"]
DISTANCES = ["immediate", "near", "far"]
MOTIONS = ["static", "leading", "oncoming", "crossing", "cut_in"]
COMMANDS = ["straight", "left", "right", "unknown"]
LATERAL = ["straight", "left", "right"]
LONGITUDINAL = ["keep", "accelerate", "decelerate", "stop"]

# The world's current thresholds (shared/world/src/facts.rs, FactThresholds::default()):
# keep them in step. The sweeps check that they reproduce the truth and are
# left out, saying so, where they do not.
IMMEDIATE_M, IMMEDIATE_HEADWAY_S, NEAR_M, NEAR_HEADWAY_S = 8.0, 1.5, 30.0, 4.0
MAX_RANGE_M, SIDE_RANGE_M, PERIPHERY_RANGE_M = 80.0, 30.0, 20.0
SIGNAL_MIN_M, SIGNAL_HEADWAY_S = 20.0, 4.0
FIDELITY_MIN = 0.98
EGO_WIDTH = 1.9
NONE = float("nan")  # a missing value; the trees route it on their own


def read_jsonl(path):
    """Records of a JSON-lines file; a bad line is reported with its number and skipped."""
    out = []
    with open(path, encoding="utf-8") as f:
        for i, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as e:
                print(f"{path}:{i}: skipped: {e}", file=sys.stderr)
    return out


def one_hot(prefix, value, vocab):
    return {f"{prefix}={v}": float(value == v) for v in vocab}


def action_of(a):
    return f"{a['lateral']}/{a['longitudinal']}"


# ---------------------------------------------------------------- the world's state

def light_state_and_change(control, t):
    """(state at time t, seconds to its next change or None) of a scheduled light."""
    if not control or control.get("kind") != "light":
        return None, None
    state, at = control.get("state"), control.get("changes_at")
    if at is None:
        return state, None
    if t < at:
        return state, at - t
    if state == "green":
        return ("yellow", at + 3.0 - t) if t < at + 3.0 else ("red", None)
    return ({"yellow": "red", "red": "green"}.get(state, state), None)


def lead_agent(scene):
    """The nearest agent ahead whose box overlaps the ego's lane corridor, driving along."""
    ego = scene["ego"]
    best = None
    for a in scene.get("agents", []):
        gap = a["s"] - a["length"] / 2 - (ego["s"] + 2.3)
        if gap < -2.3 or math.cos(a.get("heading", 0.0)) < 0.5:
            continue
        if abs(a["y"] - ego["y"]) >= a["width"] / 2 + EGO_WIDTH / 2 + 0.3:
            continue
        if best is None or gap < best[0]:
            best = (gap, a)
    return best


def hidden_features(w):
    """The generator's hidden variables of one frame, by group."""
    scene = w["scene"]
    t = scene.get("time", 0.0)
    road = scene["road"]
    lead = lead_agent(scene)
    desired = brake_in = NONE
    if lead is not None:
        b = lead[1].get("behaviour", {})
        if b.get("desired_speed") is not None:
            desired = b["desired_speed"] - lead[1]["speed"]
        if b.get("brake_at") is not None:
            brake_in = b["brake_at"] - t
    # Scheduled braking of any agent driving along ahead within 60 m (the lead is the usual one).
    any_brake = NONE
    scheduled_start = NONE
    for a in scene.get("agents", []):
        b = a.get("behaviour", {})
        ahead = a["s"] - scene["ego"]["s"]
        if not 0 < ahead < 60:
            continue
        if b.get("brake_at") is not None:
            dt = b["brake_at"] - t
            any_brake = dt if math.isnan(any_brake) else min(any_brake, dt)
        if b.get("kind") in ("crossing", "cut_in") and b.get("start_at") is not None and b["start_at"] > t:
            dt = b["start_at"] - t
            scheduled_start = dt if math.isnan(scheduled_start) else min(scheduled_start, dt)
    state, change = light_state_and_change(scene.get("control"), t)
    return {
        "speed_limit": {"h:speed_limit": road["speed_limit"]},
        "lead_desired_speed": {"h:lead_desired_minus_speed": desired},
        "braking_scheduled": {"h:lead_brake_in_s": brake_in, "h:any_brake_in_s": any_brake},
        "light_time_to_change": {
            "h:light_change_in_s": NONE if state is None else (99.0 if change is None else change)
        },
        "crossing_cut_in_scheduled": {"h:start_in_s": scheduled_start},
    }


def observable_features(w):
    """Quantities the planner's inputs hold but the facts discretise away."""
    truth, scene = w["truth"], w["scene"]
    on_path = [o for o in truth.get("objects", []) if o["region"] == "ego_path" and o["distance_m"] <= MAX_RANGE_M]
    nearest = min(on_path, key=lambda o: o["distance_m"]) if on_path else None
    speed = NONE
    if nearest is not None:
        a = next((a for a in scene.get("agents", []) if a["id"] == nearest["instance"]), None)
        if a is not None:
            speed = a["speed"] * math.cos(a.get("heading", 0.0))
    line = scene.get("stop_line_s")
    ego_s = scene["ego"]["s"]
    return {
        "gap_on_path": {"o:gap_m": NONE if nearest is None else nearest["distance_m"]},
        "speed_on_path": {"o:along_speed_mps": speed},
        "stop_line_distance": {
            "o:stop_line_m": NONE if line is None or line - ego_s < -1 else line - ego_s,
        },
        "visibility_range": {"o:visibility_m": min(scene["conditions"]["visibility_m"], 1e4)},
    }


# ---------------------------------------------------------------- the facts

def blind_features(s):
    ego = s["ego"]
    f = {"ego:speed": ego["speed_mps"], "ego:accel": ego["accel_mps2"], "ego:yaw_rate": ego["yaw_rate_rps"]}
    f.update(one_hot("command", s["command"], COMMANDS))
    return f


def object_features(objs):
    """One-hot / ordinal / count features of a critical-object list."""
    f = {"obj:count": float(len(objs))}
    for r in REGIONS:
        for d in DISTANCES:
            f[f"obj:{r}@{d}"] = float(sum(o["region"] == r and o["distance"] == d for o in objs))
        for m in MOTIONS:
            f[f"obj:{r}~{m}"] = float(sum(o["region"] == r and o["motion"] == m for o in objs))
        for c in CLASSES:
            f[f"obj:{c}@{r}"] = float(sum(o["region"] == r and o["class"] == c for o in objs))
        f[f"obj:{r}:uncertain"] = float(sum(o["region"] == r and o["certainty"] == "uncertain" for o in objs))
    # The first object of each region (the list is ordered nearest first within a region).
    for r in REGIONS:
        first = next((o for o in objs if o["region"] == r), None)
        f[f"first:{r}:distance"] = 3.0 if first is None else float(DISTANCES.index(first["distance"]))
        f.update(one_hot(f"first:{r}:motion", first and first["motion"], MOTIONS))
        group = None
        if first is not None:
            c = first["class"]
            group = "motor" if c in MOTOR else "vru" if c in VRU else "animal" if c == "animal" else "works"
        f.update(one_hot(f"first:{r}:group", group, ["motor", "vru", "animal", "works"]))
        f[f"first:{r}:uncertain"] = float(first is not None and first["certainty"] == "uncertain")
    return f


def facts_features(w, objs=None, signal=None):
    t = w["truth"]
    env, lanes = t["environment"], t["lanes"]
    f = {}
    f.update(one_hot("weather", env["weather"], WEATHER))
    f.update(one_hot("lighting", env["lighting"], LIGHTING))
    f.update(one_hot("visibility", env["visibility"], VISIBILITY))
    f.update(one_hot("signal", env["signal"] if signal is None else signal, SIGNAL))
    f.update(one_hot("zone", env["zone"], ZONE))
    f.update(one_hot("left", lanes["left"], SIDE))
    f.update(one_hot("current", lanes["current"], CURRENT))
    f.update(one_hot("right", lanes["right"], SIDE))
    f.update(one_hot("route", lanes["route"], ROUTE))
    f.update(object_features(t["critical_objects"] if objs is None else objs))
    return f


def rebinned_objects(w, immediate_m, immediate_headway_s, near_m, near_headway_s):
    """The critical objects with distance bins under other thresholds.

    The selection follows the world's rule (shared/world/src/facts.rs
    `select_critical`: on-path objects within 60 m, side-lane ones within 30 m
    but not cones, peripheral VRUs / animals / crossing agents within 20 m, one
    cone, ordered by region then distance, at most 8); only the bins change.
    """
    speed = w["scene"]["ego"]["speed"]
    kept = []
    for o in w["truth"].get("objects", []):
        d, r = o["distance_m"], o["region"]
        if d > MAX_RANGE_M:
            continue
        if r in ("left_lane", "right_lane") and (d > SIDE_RANGE_M or o["class"] == "cone"):
            continue
        if r == "periphery" and not (
            (o["class"] in VRU or o["class"] == "animal" or o["motion"] == "crossing") and d <= PERIPHERY_RANGE_M
        ):
            continue
        kept.append(o)
    kept.sort(key=lambda o: (REGIONS.index(o["region"]) if o["region"] != "right_lane" else 1, o["distance_m"]))
    out, cone = [], False
    for o in kept:
        if o["class"] == "cone":
            if cone:
                continue
            cone = True
        d = o["distance_m"]
        if d < max(immediate_m, immediate_headway_s * speed):
            b = "immediate"
        elif d < max(near_m, near_headway_s * speed):
            b = "near"
        else:
            b = "far"
        out.append(dict(o, distance=b))
        if len(out) == 8:
            break
    return out


def signal_under(w, min_m, headway_s):
    """The truth's signal rule (facts.rs `signal_fact`) with another range:
    max(min_m, headway_s x speed); `red` and `stop_sign` only while the plan halts."""
    scene = w["scene"]
    control, line = scene.get("control"), scene.get("stop_line_s")
    if not control or line is None:
        return "none"
    ahead = line - scene["ego"]["s"]
    if not (-1.0 < ahead < max(min_m, headway_s * scene["ego"]["speed"])):
        return "none"
    halts = w["rollout"]["action"]["longitudinal"] == "stop"
    if control.get("kind") == "stop_sign":
        return "stop_sign" if halts else "none"
    state, _ = light_state_and_change(control, scene.get("time", 0.0))
    state = state or "green"
    return "none" if state == "red" and not halts else state


# ---------------------------------------------------------------- data and models

class Split:
    def __init__(self, out, name, risks, target):
        d = os.path.join(out, name)
        scenes = {s["id"]: s for s in read_jsonl(os.path.join(d, "scenes.jsonl"))}
        labels = {}
        if target == "label":
            labels = {l["id"]: action_of(l["action"]) for l in read_jsonl(os.path.join(d, "labels.jsonl"))}
        self.world = [w for w in read_jsonl(os.path.join(d, "world.jsonl"))
                      if w["id"] in scenes and (target != "label" or w["id"] in labels)]
        self.scenes = [scenes[w["id"]] for w in self.world]
        self.y = np.array([labels[w["id"]] if target == "label" else action_of(w["rollout"]["action"])
                           for w in self.world])
        self.groups = np.array([w["seed"] for w in self.world], dtype=np.uint64)
        self.risk = [risks.get(w["id"]) for w in self.world]

    def __len__(self):
        return len(self.world)


def matrix(rows, columns=None):
    columns = columns or sorted({k for r in rows for k in r})
    return np.array([[r.get(c, 0.0) for c in columns] for r in rows], dtype=float), columns


def fit_predict(x_train, y_train, x_test, seed):
    model = HistGradientBoostingClassifier(
        max_iter=100, learning_rate=0.1, max_leaf_nodes=15, l2_regularization=1.0, early_stopping=False,
        random_state=seed,
    )
    model.fit(x_train, y_train)
    return model.predict(x_test)


def scores(y, p):
    lat = np.array([a.split("/")[0] for a in y]) == np.array([a.split("/")[0] for a in p])
    lon = np.array([a.split("/")[1] for a in y]) == np.array([a.split("/")[1] for a in p])
    joint = y == p
    n = len(y)
    ci = 1.96 * math.sqrt(max(joint.mean() * (1 - joint.mean()), 1e-12) / max(n, 1))
    return {"n": n, "accuracy": float(joint.mean()), "ci95": ci, "lateral": float(lat.mean()),
            "longitudinal": float(lon.mean())}


def grouped_cv(rows, y, groups, folds, seed):
    """Accuracy of a k-fold cross-validation over all splits, folds by scene seed."""
    x, _ = matrix(rows)
    keys = np.unique(groups)
    rng = np.random.default_rng(seed)
    rng.shuffle(keys)
    fold_of = {k: i % folds for i, k in enumerate(keys)}
    f = np.array([fold_of[g] for g in groups])
    pred = np.empty_like(y)
    for k in range(folds):
        te = f == k
        pred[te] = fit_predict(x[~te], y[~te], x[te], seed)
    return float((pred == y).mean())


def breakdown(y, p, risks):
    per_class = {}
    for c in sorted(set(y)):
        m = y == c
        per_class[c] = {"n": int(m.sum()), "accuracy": float((p[m] == c).mean()),
                        "predicted_as": dict(Counter(p[m]).most_common(3))}
    per_risk = {}
    have = [r is not None for r in risks]
    if any(have):
        for dim in ("environment", "density", "strategic"):
            m = np.array([bool(r and r.get(dim)) for r in risks])
            if m.any():
                per_risk[dim] = {"n": int(m.sum()), "accuracy": float((p[m] == y[m]).mean())}
        m = np.array([r is not None and not any(r.get(d) for d in ("environment", "density", "strategic"))
                      for r in risks])
        if m.any():
            per_risk["simple"] = {"n": int(m.sum()), "accuracy": float((p[m] == y[m]).mean())}
    for part, idx, vocab in (("lateral", 0, LATERAL), ("longitudinal", 1, LONGITUDINAL)):
        yt = np.array([a.split("/")[idx] for a in y])
        pt = np.array([a.split("/")[idx] for a in p])
        for v in vocab:
            m = yt == v
            if m.any():
                per_class[f"{part}={v}"] = {"n": int(m.sum()), "accuracy": float((pt[m] == v).mean())}
    confusions = Counter((a, b) for a, b in zip(y, p) if a != b).most_common(8)
    return per_class, per_risk, [{"reference": a, "predicted": b, "n": n} for (a, b), n in confusions]


def ambiguity(rows, y):
    """How often frames with the same coarse facts (environment, lanes, the first
    on-path object, command, ego speed in 4 m/s bins) have different reference
    actions: the majority action per key, in sample, bounds any classifier of those facts."""
    kept = ("weather", "lighting", "visibility", "signal", "zone", "left", "current", "right", "route",
            "first:ego_path", "command")
    by = defaultdict(Counter)
    for r, a in zip(rows, y):
        key = tuple(sorted((k, v) for k, v in r.items() if k.startswith(kept))) + (int(r["ego:speed"] // 4.0),)
        by[key][a] += 1
    best = sum(c.most_common(1)[0][1] for c in by.values())
    return {"distinct_keys": len(by), "majority_accuracy_in_sample": best / len(y)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", help="folder written by `dualpath annotate --out`")
    ap.add_argument("--json", help="write the JSON report here (`-` = stdout after the tables)")
    ap.add_argument("--cv", type=int, default=5, help="folds of the grouped cross-validation (0 = none)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--target", choices=["reference", "label"], default="reference",
                    help="reference: the expert's rollout.action (world.jsonl); label: the label's action "
                         "(labels.jsonl; differs where the annotator revised it)")
    args = ap.parse_args()

    journal = os.path.join(args.out, "annotations.jsonl")
    risks = {}
    if os.path.exists(journal):
        risks = {r["id"]: r.get("risk") for r in read_jsonl(journal)}
    else:
        print(f"{journal} not found: no per-risk breakdown", file=sys.stderr)
    train, test = Split(args.out, "train", risks, args.target), Split(args.out, "test", risks, args.target)
    val = Split(args.out, "val", risks, args.target) if os.path.exists(os.path.join(args.out, "val", "world.jsonl")) else None
    if len(train) == 0 or len(test) == 0:
        sys.exit(f"{args.out}: train has {len(train)} frames, test {len(test)}: nothing to measure")
    splits = [train, test] + ([val] if val else [])

    def rows_of(split, extra=None):
        rows = []
        for s, w in zip(split.scenes, split.world):
            r = blind_features(s)
            if extra is not None:
                r.update(extra(w))
            rows.append(r)
        return rows

    # The sweeps re-implement two rules of shared/world/src/facts.rs; say how
    # faithfully, so a changed rule shows up here instead of skewing the sweep.
    def same(a, b):
        key = lambda o: (o["class"], o["region"], o["distance"], o["motion"], o["certainty"])
        return sorted(map(key, a)) == sorted(map(key, b))
    every = [w for s in splits for w in s.world]
    fidelity = {
        "critical_objects": sum(same(rebinned_objects(w, IMMEDIATE_M, IMMEDIATE_HEADWAY_S, NEAR_M, NEAR_HEADWAY_S),
                                     w["truth"]["critical_objects"]) for w in every) / len(every),
        "signal": sum(signal_under(w, SIGNAL_MIN_M, SIGNAL_HEADWAY_S) == w["truth"]["environment"]["signal"]
                      for w in every) / len(every),
    }
    print(f"sweep fidelity (share of frames the re-implemented rule reproduces): {fidelity}", file=sys.stderr)

    hidden_groups = list(hidden_features(train.world[0]).keys())
    observable_groups = list(observable_features(train.world[0]).keys())
    variants = [("blind", None), ("facts", facts_features)]
    for g in hidden_groups:
        variants.append((f"facts+{g}", lambda w, g=g: {**facts_features(w), **hidden_features(w)[g]}))
    variants.append(("facts+all_hidden",
                     lambda w: {**facts_features(w), **{k: v for d in hidden_features(w).values() for k, v in d.items()}}))
    for g in observable_groups:
        variants.append((f"facts+{g}", lambda w, g=g: {**facts_features(w), **observable_features(w)[g]}))
    # Threshold sweeps: distance bins (immediate_m, immediate_headway_s, near_m, near_headway_s).
    current = (IMMEDIATE_M, IMMEDIATE_HEADWAY_S, NEAR_M, NEAR_HEADWAY_S)
    bins = {
        f"current (max({IMMEDIATE_M:g} m, {IMMEDIATE_HEADWAY_S:g} s), max({NEAR_M:g} m, {NEAR_HEADWAY_S:g} s))": current,
        "before v1.1 (max(10 m, 1.0 s), 30 m)": (10.0, 1.0, 30.0, 0.0),
        "immediate max(10 m, 1.5 s)": (10.0, 1.5, NEAR_M, NEAR_HEADWAY_S),
        "immediate max(8 m, 2.0 s)": (8.0, 2.0, NEAR_M, NEAR_HEADWAY_S),
        "immediate max(8 m, 1.0 s)": (8.0, 1.0, NEAR_M, NEAR_HEADWAY_S),
        "near max(20 m, 4 s)": (IMMEDIATE_M, IMMEDIATE_HEADWAY_S, 20.0, 4.0),
        "near max(40 m, 4 s)": (IMMEDIATE_M, IMMEDIATE_HEADWAY_S, 40.0, 4.0),
        "near max(30 m, 3 s)": (IMMEDIATE_M, IMMEDIATE_HEADWAY_S, 30.0, 3.0),
        "near 30 m": (IMMEDIATE_M, IMMEDIATE_HEADWAY_S, 30.0, 0.0),
    }
    if fidelity["critical_objects"] < FIDELITY_MIN:
        print("the distance-bin sweep is left out: its selection rule no longer matches the truth's "
              "(update the thresholds at the top of this script)", file=sys.stderr)
        bins = {}
    for name, th in bins.items():
        variants.append((f"bins: {name}", lambda w, th=th: facts_features(w, objs=rebinned_objects(w, *th))))
    signals = {f"current max({SIGNAL_MIN_M:g} m, {SIGNAL_HEADWAY_S:g} s)": (SIGNAL_MIN_M, SIGNAL_HEADWAY_S),
               "max(20 m, 2 s)": (20.0, 2.0), "max(20 m, 3 s)": (20.0, 3.0), "max(30 m, 4 s)": (30.0, 4.0)}
    if fidelity["signal"] < FIDELITY_MIN:
        print("the signal-range sweep is left out: its rule no longer matches the truth's", file=sys.stderr)
        signals = {}
    for name, (m, h) in signals.items():
        variants.append((f"signal: {name}", lambda w, m=m, h=h: facts_features(w, signal=signal_under(w, m, h))))

    report = {"folder": args.out, "target": args.target, "frames": {"train": len(train), "test": len(test), "val": len(val) if val else 0},
              "test_action_shares": {k: v / len(test) for k, v in Counter(test.y).most_common()},
              "sweep_fidelity": fidelity, "rows": {}}
    all_y = np.concatenate([s.y for s in splits])
    all_groups = np.concatenate([s.groups for s in splits])
    facts_pred = None
    for name, extra in variants:
        tr, te = rows_of(train, extra), rows_of(test, extra)
        x_tr, cols = matrix(tr)
        x_te, _ = matrix(te, cols)
        p = fit_predict(x_tr, train.y, x_te, args.seed)
        row = scores(test.y, p)
        row["features"] = len(cols)
        if args.cv:
            all_rows = [r for s in splits for r in rows_of(s, extra)]
            row["cv_accuracy"] = grouped_cv(all_rows, all_y, all_groups, args.cv, args.seed)
        report["rows"][name] = row
        if name == "facts":
            facts_pred = p
            per_class, per_risk, confusions = breakdown(test.y, p, test.risk)
            report["facts_per_class"] = per_class
            report["facts_per_risk"] = per_risk
            report["facts_confusions"] = confusions
            report["facts_ambiguity_all_splits"] = ambiguity([r for s in splits for r in rows_of(s, extra)], all_y)
        print(f"{name}: {row['accuracy']:.3f}" + (f" (cv {row['cv_accuracy']:.3f})" if "cv_accuracy" in row else ""),
              file=sys.stderr)
    assert facts_pred is not None

    # Markdown.
    base = report["rows"]["facts"]
    print(f"# Facts ceiling on `{args.out}` (train {len(train)}, test {len(test)} frames; target: {args.target})\n")
    print("| row | test accuracy | ±95 % | lateral | longitudinal | Δ vs facts | grouped CV |")
    print("|---|---|---|---|---|---|---|")
    for name, r in report["rows"].items():
        cv = f"{r['cv_accuracy']:.3f}" if "cv_accuracy" in r else ""
        delta = r["accuracy"] - base["accuracy"]
        cvd = f" ({r['cv_accuracy'] - base['cv_accuracy']:+.3f})" if "cv_accuracy" in r and "cv_accuracy" in base else ""
        print(f"| {name} | {r['accuracy']:.3f} | {r['ci95']:.3f} | {r['lateral']:.3f} | {r['longitudinal']:.3f} "
              f"| {delta:+.3f} | {cv}{cvd} |")
    print(f"\nSweep rows re-implement the world's selection / signal rule; they reproduce the truth in "
          f"{fidelity['critical_objects']:.1%} / {fidelity['signal']:.1%} of frames at the current thresholds "
          f"(a sweep below {FIDELITY_MIN:.0%} is left out).")
    print("\n## Facts row per reference action\n")
    print("| reference | n | accuracy | predicted as (top 3) |")
    print("|---|---|---|---|")
    for c, r in sorted(report["facts_per_class"].items(), key=lambda kv: (("=" in kv[0]), -kv[1]["n"])):
        top = ", ".join(f"{k} {v}" for k, v in r.get("predicted_as", {}).items())
        print(f"| {c} | {r['n']} | {r['accuracy']:.3f} | {top} |")
    if report["facts_per_risk"]:
        print("\n## Facts row per risk dimension (engine labels)\n")
        print("| risk | n | accuracy |")
        print("|---|---|---|")
        for d, r in report["facts_per_risk"].items():
            print(f"| {d} | {r['n']} | {r['accuracy']:.3f} |")
    print("\n## Main confusions of the facts row\n")
    print("| reference | predicted | n |")
    print("|---|---|---|")
    for c in report["facts_confusions"]:
        print(f"| {c['reference']} | {c['predicted']} | {c['n']} |")
    a = report["facts_ambiguity_all_splits"]
    print(f"\nCoarse fact keys (environment, lanes, first on-path object, command, ego speed in 4 m/s bins) "
          f"over all splits: {a['distinct_keys']} distinct; the majority action within each key reaches "
          f"{a['majority_accuracy_in_sample']:.3f} in sample.")
    if args.json == "-":
        print(json.dumps(report, indent=2))
    elif args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
