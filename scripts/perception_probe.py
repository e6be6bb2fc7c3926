#!/usr/bin/env python3
"""Perception probe: can a planner's vision tower learn the scene facts when it is trained on
them directly, with no language model in between?

The planner's S-CoT states the facts (zone, signal, lanes, critical objects) before it acts,
so a slow path can only beat the fast path when its vision tower sees them. This trains the
vision tower of a checkpoint (`model.visual` of transformers' Qwen3-VL) together with one
linear head per fact, on the mean- and max-pooled visual tokens, with the sum of the
heads' cross-entropies, and reports validation accuracy next to the majority class. The
targets are the world's truth (`truth` of the split's world.jsonl), on the frames the engine
labels complex (those with an S-CoT). The heads exist only here and are never saved. With
`--out`, the checkpoint is written there with its trained vision tower (the init's layout,
every other tensor unchanged): a perception pre-training from which SFT can start
(`train_planner.py sft --init OUT`).

    python scripts/perception_probe.py --ann WORK/ann --init WORK/init-planner --steps 600 \
        [--max-pixels 65536] [--json out.json] [--out WORK/perception/model]

Preprocessing is the training script's (Qwen2VLImageProcessor, min_pixels 16384) with
`--max-pixels` as the budget: 65536 is the shipped 55 visual tokens, 204800 a 640 x 320
frame at its own size (200 tokens). Run by hand, never in CI (docs/RESULTS.md).
"""
import argparse
import json
import pathlib
import random
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import train_planner as tp  # noqa: E402  (processor, preprocess and load_model are the training's)

FACTS = ["zone", "signal", "lane_left", "lane_current", "lane_right", "any_critical_object", "ego_path_object"]


def facts(truth):
    """The probe's targets from one frame's truth: categorical, one class each."""
    env, lanes, objs = truth["environment"], truth["lanes"], truth["critical_objects"]
    on_path = [o for o in objs if o["region"] == "ego_path"]
    return {
        "zone": env["zone"],
        "signal": env["signal"],
        "lane_left": lanes["left"],
        "lane_current": lanes["current"],
        "lane_right": lanes["right"],
        "any_critical_object": str(bool(objs)),
        # The nearest critical object in the ego path (the list is ordered nearest first).
        "ego_path_object": on_path[0]["distance"] if on_path else "none",
    }


def load(split_dir, labels):
    """(pixels, grid, facts) of the split's complex frames."""
    world = {w["id"]: w for w in tp.read_jsonl(split_dir / "world.jsonl")}
    proc = tp.processor()
    out = []
    for s in tp.read_jsonl(split_dir / "scenes.jsonl"):
        lab = labels.get(s["id"])
        if not lab or not lab.get("scot"):
            continue
        pv, grid = tp.preprocess(proc, tp.image_path(split_dir, s))
        out.append((pv.half(), grid, facts(world[s["id"]]["truth"])))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ann", required=True, help="an annotate folder: ann/{train,val}, ann/labels.jsonl")
    ap.add_argument("--init", required=True, help="the checkpoint whose vision tower is trained (HF folder)")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--max-pixels", type=int, default=tp.MAX_PIXELS)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="write the report here")
    ap.add_argument("--out", default=None, help="write the checkpoint with the trained vision tower here")
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    rng = random.Random(args.seed)
    torch.set_num_threads(args.threads)
    tp.MAX_PIXELS = args.max_pixels

    t0 = time.time()
    ann = pathlib.Path(args.ann)
    labels = {l["id"]: l for l in tp.read_jsonl(ann / "labels.jsonl")}
    train, val = load(ann / "train", labels), load(ann / "val", labels)
    tokens = int(train[0][1].prod()) // 4
    tp.log(f"probe: {len(train)} train, {len(val)} val complex frames, {tokens} visual tokens, "
           f"loaded in {time.time() - t0:.0f} s")
    classes = {k: sorted({f[k] for _, _, f in train + val}) for k in FACTS}
    model = tp.load_model(args.init)
    visual = model.model.visual.train()
    width = visual.merger.linear_fc2.out_features
    heads = nn.ModuleDict({k: nn.Linear(2 * width, len(v)) for k, v in classes.items()})
    params = list(visual.parameters()) + list(heads.parameters())
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=args.steps, pct_start=0.05)

    def logits(batch):
        pv = torch.cat([b[0].float() for b in batch])
        emb, _ = visual(pv, grid_thw=torch.cat([b[1] for b in batch]))
        e = emb.view(len(batch), -1, emb.shape[-1])
        pooled = torch.cat([e.mean(1), e.max(1).values], -1)
        return {k: h(pooled) for k, h in heads.items()}

    def target(batch, k):
        return torch.tensor([classes[k].index(b[2][k]) for b in batch])

    for step in range(args.steps):
        batch = rng.sample(train, args.batch)
        out = logits(batch)
        loss = sum(F.cross_entropy(out[k], target(batch, k)) for k in FACTS)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
        if step % 50 == 0 or step == args.steps - 1:
            tp.log(f"probe: step {step} loss {loss.item():.3f} ({time.time() - t0:.0f} s)")

    visual.eval()
    hits = {k: 0 for k in FACTS}
    with torch.no_grad():
        for i in range(0, len(val), args.batch):
            b = val[i : i + args.batch]
            out = logits(b)
            for k in FACTS:
                hits[k] += int((out[k].argmax(-1) == target(b, k)).sum())
    report = {"init": args.init, "steps": args.steps, "visual_tokens": tokens, "val_frames": len(val),
              "seconds": round(time.time() - t0), "facts": {}}
    print("| fact | val accuracy | majority class |\n|---|---|---|")
    for k in FACTS:
        majority = max(sum(1 for _, _, f in val if f[k] == c) for c in classes[k]) / len(val)
        report["facts"][k] = {"accuracy": hits[k] / len(val), "majority": majority}
        print(f"| {k} | {100 * hits[k] / len(val):.1f} | {100 * majority:.1f} |")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    if args.out:
        tp.save_planner(model, args.init, args.out)
        tp.log(f"probe: the checkpoint with the trained vision tower -> {args.out}")


if __name__ == "__main__":
    main()
