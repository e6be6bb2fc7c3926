#!/usr/bin/env python3
"""What the slow path states, field by field, and whether its action follows it.

For every complex frame of LABELS that a slow-path run decided (a `decisions.jsonl` of
`dualpath run` at tau 0), the share whose S-CoT states each field exactly as the label does,
beside the field's majority class among those labels; then the slow action's accuracy on
the frames whose fact lines (environment, critical_objects, lanes) are all right and on the
rest, and with --fast (the same frames' fast-path run, tau 1) the fast action's on the same
two groups. Parsing is the runtime's own (`dualpath_rewards.parse_output`), so no second
S-CoT parser exists here.

With --reanchored (`dualpath reanchor --labels LABELS --decisions SLOW/decisions.jsonl --out
FILE`), the same frames split once more: those whose stated facts forbid the logged action
(reanchor dropped the frame: the logged action breaks a rule under them, so a consistent slow
action cannot be right) and those whose facts allow it; a slow answer that is not a valid
S-CoT is in neither. The rules are the validator's own, through reanchor, so no second copy
of them exists here either.

With --world (the split's world.jsonl), the stated object list against the world's truth
rather than the label, slot by slot: the slots of `scripts/readability_ceiling.py --facts
object-list` (`train_planner.object_list_facts`), so the slow path and that CNN are scored by
one definition on the same frames.

    python scripts/stated_facts.py LABELS SLOW/decisions.jsonl [--fast FAST/decisions.jsonl]
        [--reanchored FILE] [--world WORLD.jsonl] [--json OUT.json]

Markdown on stdout; --json writes the same figures. Not run in CI (docs/training.md's
Python environment).
"""
import argparse
import collections
import json
import pathlib
import sys

try:
    from dualpath_rewards import ParseError, parse_output, vocabularies
except ImportError:
    sys.exit("stated_facts.py: the dualpath_rewards module is not installed (docs/training.md, Environment)")

# The S-CoT's fact lines: the runtime's first three line keys (environment, critical_objects, lanes).
FACT_LINES = vocabularies()["slow_keys"][:3]


def fields(scot):
    """The compared fields of a parsed S-CoT: each environment and lane value, the object
    list whole, whether it is empty, whether an object is in the ego path, the intention."""
    env, lanes, objs = scot["environment"], scot["lanes"], scot["critical_objects"]
    out = {f"environment.{k}": v for k, v in env.items()}
    out.update({f"lanes.{k}": v for k, v in lanes.items()})
    out["critical_objects (whole list)"] = json.dumps(objs, sort_keys=True)
    out["critical_objects: none or some"] = "some" if objs else "none"
    out["object in the ego path"] = "yes" if any(o["region"] == "ego_path" for o in objs) else "no"
    out["intention"] = ",".join(scot["intention"])
    return out


def parsed(text):
    try:
        r = parse_output(text)
    except ParseError:
        return None
    return r["scot"] if r["form"] == "slow" else None


def tally(group, slow_right, fast_right):
    """Counts one frame into a group of `split_table`: its slow and (where run) fast action."""
    group["frames"] += 1
    group["slow"] += slow_right
    if fast_right is not None:
        group["fast"] += fast_right


def split_table(title, groups, names, fast):
    """Prints the slow and fast action's accuracy per group (`groups[True]`, `groups[False]`,
    named by `names`) as markdown, and returns the same figures; empty groups are left out."""
    print(f"\n| {title} | frames | slow action right (%) | fast action right (%) |")
    print("|---|---|---|---|")
    out = {}
    for ok in (True, False):
        g = groups[ok]
        if not g["frames"]:
            continue
        s = 100 * g["slow"] / g["frames"]
        f = 100 * g["fast"] / g["frames"] if fast else None
        out[names[ok]] = {"frames": g["frames"], "slow": s, "fast": f}
        print(f"| {names[ok]} | {g['frames']} | {s:.2f} | {'' if f is None else f'{f:.2f}'} |")
    return out


def object_list_table(labels, slow, world):
    """The stated object list against the world's truth on the complex frames decided: the
    whole list and each slot's keys (right, and the majority value's share), printed for the
    whole list and the first two slots, all of them returned."""
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
    import train_planner as tp  # the slots' one definition (needs the training environment)

    right, values, n = collections.Counter(), collections.defaultdict(collections.Counter), 0
    for i in labels:
        if i not in slow:
            continue
        if i not in world:
            sys.exit(f"stated_facts.py: --world has no truth for frame {i}")
        n += 1
        want = tp.object_list_facts(world[i]["truth"])
        stated = parsed(slow[i]["output"])
        got = tp.object_list_facts({"critical_objects": stated["critical_objects"]}) if stated else {}
        want[tp.WHOLE_LIST] = tuple(want[k] for k in tp.OBJECT_LIST_FACTS)
        got[tp.WHOLE_LIST] = tuple(got[k] for k in tp.OBJECT_LIST_FACTS) if got else None
        for k, v in want.items():
            values[k][v] += 1
            right[k] += got.get(k) == v
    names = [tp.WHOLE_LIST] + tp.OBJECT_LIST_FACTS
    out = {k: {"accuracy": 100 * right[k] / n, "majority": 100 * values[k].most_common(1)[0][1] / n}
           for k in names}
    print(f"\n| object list against the truth ({n} frames) | stated (%) | majority (%) |")
    print("|---|---|---|")
    for k in names[: 1 + 2 * len(tp.OBJECT_KEYS)]:
        print(f"| {k} | {out[k]['accuracy']:.2f} | {out[k]['majority']:.1f} |")
    return out


def read(path):
    with open(path) as f:
        return {d["id"]: d for d in map(json.loads, filter(str.strip, f))}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("labels")
    ap.add_argument("slow", help="decisions.jsonl of the slow path (tau 0)")
    ap.add_argument("--fast", help="decisions.jsonl of the fast path (tau 1) on the same frames")
    ap.add_argument("--reanchored", help="`dualpath reanchor` of the slow run's answers on LABELS")
    ap.add_argument("--world", help="world.jsonl of the frames: the stated object list against the truth, by slot")
    ap.add_argument("--json", help="write the figures here too")
    args = ap.parse_args()
    labels = {i: l for i, l in read(args.labels).items() if l["complex"]}
    slow = read(args.slow)
    fast = read(args.fast) if args.fast else {}
    right = collections.Counter()
    truth_values = collections.defaultdict(collections.Counter)
    groups = {True: collections.Counter(), False: collections.Counter()}
    allowed = set(read(args.reanchored)) if args.reanchored else None
    by_logged = {True: collections.Counter(), False: collections.Counter()}
    n = unparsed = 0
    for i, lab in labels.items():
        if i not in slow:
            continue
        n += 1
        truth = parse_output(lab["scot"])["scot"]
        stated = parsed(slow[i]["output"])
        want = fields(truth)
        got = fields(stated) if stated else {}
        unparsed += stated is None
        for k, v in want.items():
            truth_values[k][v] += 1
            right[k] += got.get(k) == v
        facts_ok = stated is not None and all(stated[k] == truth[k] for k in FACT_LINES)
        slow_right = slow[i]["action"] == lab["action"]
        fast_right = fast[i]["action"] == lab["action"] if i in fast else None
        tally(groups[facts_ok], slow_right, fast_right)
        if allowed is not None and stated is not None:
            tally(by_logged[i in allowed], slow_right, fast_right)
    if n == 0:
        sys.exit(f"stated_facts.py: no complex frame of {args.labels} is in {args.slow}")
    report = {"complex_frames": n, "unparsed": unparsed, "fields": {}}
    print(f"{n} complex frames ({unparsed} slow answers not a valid S-CoT)\n")
    print("| field | stated as the label (%) | majority class (%) |")
    print("|---|---|---|")
    for k in truth_values:
        value, count = truth_values[k].most_common(1)[0]
        shown = value if len(value) < 24 else "…"
        acc, maj = 100 * right[k] / n, 100 * count / n
        report["fields"][k] = {"accuracy": acc, "majority": maj, "majority_value": value}
        print(f"| {k} | {acc:.2f} | {maj:.1f} ({shown}) |")
    report["by_facts"] = split_table("fact lines", groups, {True: "all right", False: "some wrong"}, fast)
    if allowed is not None:
        report["by_logged_action"] = split_table(
            "the stated facts", by_logged,
            {True: "allow the logged action", False: "forbid the logged action"}, fast)
    if args.world:
        report["object_list_vs_truth"] = object_list_table(labels, slow, read(args.world))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
