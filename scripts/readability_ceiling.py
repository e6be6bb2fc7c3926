#!/usr/bin/env python3
r"""The readability ceiling of the perception facts: how much of each fact can be read at all
from the pixels the planner sees, at a given pixel budget. A small CNN is trained from scratch
on the same resized pixels and the same frames as the perception stage
(`train_planner.py perception`), one linear head per fact, and its best validation accuracy
per fact is the ceiling the planner's vision tower is reported against. Run by hand, never
in CI.

  facts   --facts perception (the default): zone, signal, the three lane states, whether any
          critical object is there, the nearest critical object's distance per region and
          the ego path's one's class, motion and certainty, the list's count and classes:
          `train_planner.PERCEPTION_FACTS`, from each frame's truth by
          `train_planner.perception_facts`. --facts object-list: the whole critical-object
          list as eight slots, nearest first, of class, region, distance, motion and
          certainty (`none` past the list's end; `train_planner.OBJECT_LIST_FACTS`), and
          beside them the derived fact "whole_list": every slot right, which is the list
          right as the S-CoT states it. The list is read consistently from the heads: slot
          i is there where its class head says so and slot i-1 is there; a slot that is
          there takes each key's best value but `none`, one that is not `none` for all.
          Nothing is redefined here.
  frames  `train_planner.perception_frames`: the labelled frames of --split (all of them,
          the complex ones, or the first N), validated on the complex frames of --val, as
          the perception stage does.
  pixels  the processor's (`train_planner.processor`, --min-pixels/--max-pixels): each
          training image is kept at the processor's size (uint8), augmented afresh at every
          draw by `train_planner.augment` with the `[perception]` settings of the training
          config, then preprocessed by the processor. The CNN reads the processor's pixel
          values, patches put back into an image (`unpatchify`): rescaled and normalised,
          exactly what the tower's patch embedding reads, at the same resize. Validation
          images are the stage's preprocessed pixels (half precision), unaugmented.
  model   five stride-2 3x3 conv blocks (BatchNorm, ReLU), widths 24-48-96-128-192, with a
          stride-1 block after each of the last two (receptive field 159 pixels); every
          block also reads two coordinate channels (CoordConv), so the sides of the lanes
          and the ego path stay readable after the pooling. Global mean and max pooling,
          then one linear head per fact. About 0.9M parameters.
  loss    the sum of the facts' cross-entropies; AdamW, one-cycle learning rate over
          --epochs (warm-up, weight decay and gradient clipping from `[perception]`).
  ceiling per fact, the best validation accuracy over the epochs and the first epoch that
          reached it, beside the majority class's share of the validation frames (as the
          perception stage reports it). The best epoch is chosen on the validation frames
          themselves: an upper estimate, the more so the fewer they are.

Outputs, in --work: readability_state.pt (the whole state, written after every epoch; a rerun
of the same command continues from it), readability_curves.png (each fact's validation
accuracy per epoch beside its majority class, and the losses), readability.log; --out: the
JSON report (written after every epoch, "complete" once the last one is done); a markdown
table on stdout at the end. --compare adds the tower's accuracies from a perception stage's
perception_report.json (in its --work). --score SPLIT=LABELS (repeatable) scores the CNN as
trained to the end on the complex frames of another split, against that split's own truth
(a test split, or a fresh seed annotated apart): the report's "scored", and a table. A value
the heads never saw in training counts as wrong there. Rerun a finished command with it to
score a run already done.

  $P scripts/readability_ceiling.py --split ann/train --val ann/val --labels ann/labels.jsonl \
      --work rc/work --out rc/readability.json --epochs 30 [--compare perception/work/perception_report.json]
"""
import argparse
import collections
import hashlib
import json
import os
import pathlib
import random
import sys
import time

# As train_planner.py: sleep, do not spin, while waiting for work (a small shared CPU).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import train_planner as tp  # noqa: E402  the facts, frames, processor and augmentation

WIDTHS = (24, 48, 96, 128, 192)
EXTRA = 2  # stride-1 blocks after the last EXTRA stride-2 ones
STATE_VERSION = 2


# ---------------------------------------------------------------- pixels


def unpatchify(pv, grid, n, proc):
    """The processor's pixel values of `n` images of one grid ([n * t*h*w, C*T*P*P], as
    Qwen2VLImageProcessor flattens them) back into images [n, C, H, W]: the inverse of its
    reshape and transpose, taking the first of the temporal copies of a still image."""
    t, gh, gw = (int(v) for v in grid)
    m, p, T = proc.merge_size, proc.patch_size, proc.temporal_patch_size
    c = pv.shape[-1] // (T * p * p)
    # Stored: (t, h/m, w/m, m, m, C, T, p, p); the image: (t, T, C, h/m, m, p, w/m, m, p).
    x = pv.reshape(n, t, gh // m, gw // m, m, m, c, T, p, p).permute(0, 1, 7, 6, 2, 4, 8, 3, 5, 9)
    return x.reshape(n, t * T, c, gh * p, gw * p)[:, 0]


def check_unpatchify(proc, frame):
    """On one training frame: the unpatched pixel values are the kept image rescaled and
    normalised as the processor does (its own constants), and every temporal copy agrees."""
    pv, grid = tp.pixels(proc, [tp.Image.fromarray(frame["image"])])
    t, gh, gw = (int(v) for v in grid[0])
    m, p, T = proc.merge_size, proc.patch_size, proc.temporal_patch_size
    full = pv.reshape(1, t, gh // m, gw // m, m, m, 3, T, p, p).permute(0, 1, 7, 6, 2, 4, 8, 3, 5, 9)
    full = full.reshape(t * T, 3, gh * p, gw * p)
    mean = torch.tensor(proc.image_mean).view(3, 1, 1)
    std = torch.tensor(proc.image_std).view(3, 1, 1)
    want = (torch.from_numpy(np.array(frame["image"])).permute(2, 0, 1).float() * proc.rescale_factor - mean) / std
    err = (full - want).abs().max().item()
    if err > 1e-5 or not torch.equal(full[0], unpatchify(pv, grid[0], 1, proc)[0]):
        sys.exit(f"readability: the processor's pixels of {frame['id']} put back into an image differ from "
                 f"the image by {err:.2e}; the patch layout is not the one unpatchify inverts")


def train_batch(proc, frames, cfg, aug_rng):
    """A training batch [n, 3, H, W]: the kept images augmented (train_planner.augment, drawn
    afresh), preprocessed by the processor and put back into images."""
    pv, grid = tp.pixels(proc, [tp.augment(f["image"], cfg, aug_rng) for f in frames])
    return unpatchify(pv, grid[0], len(frames), proc)


# ---------------------------------------------------------------- model


class Block(nn.Module):
    """3x3 conv (BatchNorm, ReLU) on the input and two coordinate channels (y, x in -1..1)."""

    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv = nn.Conv2d(cin + 2, cout, 3, stride, 1, bias=False)
        self.bn = nn.BatchNorm2d(cout)

    def forward(self, x):
        n, _, h, w = x.shape
        ys = torch.linspace(-1, 1, h, dtype=x.dtype).view(1, 1, h, 1).expand(n, 1, h, w)
        xs = torch.linspace(-1, 1, w, dtype=x.dtype).view(1, 1, 1, w).expand(n, 1, h, w)
        return F.relu(self.bn(self.conv(torch.cat([x, ys, xs], 1))))


class ReadabilityCNN(nn.Module):
    def __init__(self, classes, widths=WIDTHS, extra=EXTRA):
        super().__init__()
        layers, c = [], 3
        for i, w in enumerate(widths):
            layers.append(Block(c, w, 2))
            c = w
            if i >= len(widths) - extra:
                layers.append(Block(c, c, 1))
        self.body = nn.Sequential(*layers)
        self.heads = nn.ModuleDict({k: nn.Linear(2 * c, len(v)) for k, v in classes.items()})

    def forward(self, x):
        z = self.body(x)
        pooled = torch.cat([z.mean((2, 3)), z.amax((2, 3))], -1)
        return {k: h(pooled) for k, h in self.heads.items()}


# ---------------------------------------------------------------- report


def pct(v):
    return "-" if v is None else f"{100 * v:.1f}"


def best_per_fact(history):
    """Per fact: the best validation accuracy over the epochs and the first epoch reaching it."""
    out = {}
    for k in history[0]["val"]:
        accs = [(h["val"][k], h["epoch"]) for h in history]
        top = max(a for a, _ in accs)
        out[k] = (top, min(e for a, e in accs if a == top))
    return out


def read_compare(path, n_val, majority):
    """The tower's per-fact validation accuracies from a perception_report.json, with a
    warning where its validation frames or pixel budget are not this run's."""
    rep = json.loads(pathlib.Path(path).read_text())
    facts = rep.get("facts", {})
    if not isinstance(facts, dict) or not any(k in facts for k in tp.PERCEPTION_FACTS):
        sys.exit(f"{path}: no per-fact accuracies (not a perception_report.json?)")
    missing = [k for k in tp.PERCEPTION_FACTS if k not in facts]
    if missing:
        # A report written before a fact was added: compared on the facts it has.
        tp.log(f"warning: {path} has no accuracy for {', '.join(missing)}; those are not compared")
    if (rep.get("min_pixels"), rep.get("max_pixels")) != (tp.MIN_PIXELS, tp.MAX_PIXELS):
        tp.log(f"warning: {path} is of pixels {rep.get('min_pixels')}..{rep.get('max_pixels')}, "
               f"this run's are {tp.MIN_PIXELS}..{tp.MAX_PIXELS}")
    if rep.get("val_frames") != n_val:
        tp.log(f"warning: {path} validated on {rep.get('val_frames')} frames, this run on {n_val}")
    off = [k for k in tp.PERCEPTION_FACTS if k in facts and abs(facts[k]["majority"] - majority[k]) > 1e-9]
    if off:
        tp.log(f"warning: {path}'s majority shares differ from this run's for {', '.join(off)}: "
               "not the same validation frames")
    return {k: facts[k]["accuracy"] for k in tp.PERCEPTION_FACTS if k in facts}, rep


def plot(history, png, majority, tower, facts):
    """readability_curves.png: the losses, then one panel per fact of `facts` with its
    validation accuracy per epoch, the best epoch marked, the majority class and (with
    --compare) the tower."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    cols = 3
    rows = 1 + (len(facts) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 2.3 * rows), squeeze=False)
    ep = [h["epoch"] for h in history]
    ax = axes[0, 0]
    ax.plot(ep, [h["loss"] for h in history], marker=".", label="train (augmented)")
    ax.plot(ep, [h["val_loss"] for h in history], marker=".", label="val")
    ax.set_title("loss (sum of the facts' CE)", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    ax = axes[0, 1]
    ax.plot(ep, [h["train_mean_accuracy"] for h in history], marker=".", label="train (augmented)")
    ax.plot(ep, [sum(h["val"][k] for k in facts) / len(facts) for h in history], marker=".", label="val")
    ax.axhline(sum(majority[k] for k in facts) / len(facts), color="grey", linestyle="--", linewidth=1, label="majority")
    if tower:
        ax.axhline(sum(tower.values()) / len(tower), color="tab:red", linestyle=":", linewidth=1.5, label="tower")
    ax.set_title("mean accuracy over the facts shown", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    axes[0, 2].axis("off")
    best = best_per_fact(history)
    for i, k in enumerate(facts):
        ax = axes[1 + i // cols, i % cols]
        ax.plot(ep, [h["val"][k] for h in history], marker=".", label="CNN val")
        top, e = best[k]
        ax.plot([e], [top], marker="*", color="tab:orange", markersize=10, linestyle="none",
                label=f"ceiling {100 * top:.1f} (ep {e})")
        ax.axhline(majority[k], color="grey", linestyle="--", linewidth=1, label=f"majority {100 * majority[k]:.1f}")
        if k in tower:
            ax.axhline(tower[k], color="tab:red", linestyle=":", linewidth=1.5, label=f"tower {100 * tower[k]:.1f}")
        ax.set_title(k, fontsize=9)
        low = min([majority[k]] + [h["val"][k] for h in history] + ([tower[k]] if k in tower else []))
        ax.set_ylim(min(0.9 * low, 0.95), 1.01)
        ax.legend(fontsize=6, loc="best", framealpha=0.6)
        ax.grid(alpha=0.3)
    for j in range(len(facts), (rows - 1) * cols):
        axes[1 + j // cols, j % cols].axis("off")
    for ax in axes.flat:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    for ax in axes[-1]:
        ax.set_xlabel("epoch", fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)


# ---------------------------------------------------------------- run


def ids_digest(frames):
    return hashlib.sha256("\n".join(f["id"] for f in frames).encode()).hexdigest()[:16]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", required=True, help="the training split folder of `dualpath annotate` (e.g. ann/train)")
    ap.add_argument("--val", required=True, help="the validation split folder (e.g. ann/val); its complex frames")
    ap.add_argument("--labels", required=True, help="the labels.jsonl of that annotate run")
    ap.add_argument("--train-frames", type=tp.train_frames_arg, default="all",
                    help="all (default: every labelled frame, as the perception stage), complex, "
                         "or N: the first N labelled frames of --split")
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--batch-size", type=int, default=None, help="default: [perception] batch_size")
    ap.add_argument("--learning-rate", type=float, default=None,
                    help="the one-cycle peak (default: [perception] learning_rate)")
    ap.add_argument("--patience", type=int, default=0,
                    help="stop once no fact's best validation accuracy improved for this many epochs (0: never)")
    ap.add_argument("--work", required=True, help="state (resumed by a rerun), curves, log")
    ap.add_argument("--out", required=True, help="the JSON report")
    ap.add_argument("--compare", default=None,
                    help="a perception stage's perception_report.json: the tower's accuracies as a column")
    ap.add_argument("--config", default=str(tp.ROOT / "configs/train.toml"), help="its [perception] section")
    ap.add_argument("--max-minutes", type=float, default=0,
                    help="stop after the epoch that passes this wall clock (0: never); rerun to resume")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--facts", choices=["perception", "object-list"], default="perception",
                    help="the perception stage's per-frame facts, or the whole critical-object list as slots")
    ap.add_argument("--score", action="append", default=[], metavar="SPLIT=LABELS",
                    help="after training, score the final CNN on SPLIT's complex frames (LABELS: its "
                         "annotate run's labels.jsonl); repeatable")
    tp.add_pixel_args(ap)
    args = ap.parse_args()
    tp.set_pixel_budget(args.min_pixels, args.max_pixels)
    if args.compare and args.facts != "perception":
        sys.exit("--compare: the perception stage reports the perception facts only (--facts perception)")
    names, facts_of = ((tp.PERCEPTION_FACTS, tp.perception_facts) if args.facts == "perception"
                       else (tp.OBJECT_LIST_FACTS, tp.object_list_facts))
    scored_splits = []
    for spec in args.score:
        split, _, labels = spec.partition("=")
        if not split or not labels:
            sys.exit(f"--score {spec!r}: expected SPLIT=LABELS")
        scored_splits.append((split, labels))

    work = pathlib.Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    tp.LOG = work / "readability.log"
    torch.set_num_threads(args.threads)
    cfg = dict(tp.read_config(args.config).get("perception", {}))
    missing = [k for k in tp.AUGMENT_KEYS + ["learning_rate", "warmup_fraction", "batch_size", "weight_decay",
                                             "max_grad_norm"] if k not in cfg]
    if missing:
        sys.exit(f"{args.config}: [perception] lacks {', '.join(missing)}")
    if args.batch_size is not None:
        cfg["batch_size"] = args.batch_size
    if args.learning_rate is not None:
        cfg["learning_rate"] = args.learning_rate
    if cfg["batch_size"] < 2:
        sys.exit("--batch-size: at least 2 (BatchNorm)")

    t_load = time.time()
    limit = int(args.train_frames) if args.train_frames.isdigit() else None
    train = tp.perception_frames(args.split, args.labels, args.train_frames == "complex", None,
                                 keep_images=True, limit=limit, facts=facts_of)
    val = tp.perception_frames(args.val, args.labels, True, None, keep_images=False, facts=facts_of)
    if not train or not val:
        sys.exit(f"readability: no frames to train on ({len(train)} in {args.split}) or to validate "
                 f"on ({len(val)} complex in {args.val})")
    tp.refuse_shared_frames(train, val, args.split, args.val)
    if limit is not None and len(train) < limit:
        tp.log(f"readability: --train-frames {limit}, but {args.split} has {len(train)} labelled frames: all of them")
    grids = {tuple(f["grid"][0].tolist()) for f in train + val}
    if len(grids) != 1:
        sys.exit(f"readability: the frames have several grids {sorted(grids)}; the CNN batches one size")
    grid = train[0]["grid"][0]
    proc = tp.processor()
    check_unpatchify(proc, train[0])

    def images(frames):
        """Unaugmented frames' images, once: the stage's preprocessed pixels (half precision)
        put back as images; the pixels are dropped from the frames."""
        return torch.cat([unpatchify(f.pop("pixels").float(), grid, 1, proc) for f in frames]).half()

    val_x = images(val)
    classes = {k: sorted({f["facts"][k] for f in train + val}) for k in names}

    def targets(frames):
        # -1 for a value no training or validation frame has: no head can predict it.
        return torch.tensor([[classes[k].index(f["facts"][k]) if f["facts"][k] in classes[k] else -1
                              for k in names] for f in frames])

    def majority_of(frames):
        """Each reported fact's commonest value's share of `frames`; for the list's derived
        fact, the commonest whole list's."""
        share = tp.majority_shares(frames, names)
        if args.facts == "object-list":
            lists = collections.Counter(tuple(f["facts"][k] for k in names) for f in frames)
            share[tp.WHOLE_LIST] = lists.most_common(1)[0][1] / len(frames)
        return share

    train_y, val_y = targets(train), targets(val)
    majority = majority_of(val)
    # The facts reported: the trained ones and, for the list, the derived one.
    reported = ([tp.WHOLE_LIST] if args.facts == "object-list" else []) + list(names)
    # The panels: every perception fact; of the list, the whole list and the first two slots.
    shown = reported if args.facts == "perception" else reported[: 1 + 2 * len(tp.OBJECT_KEYS)]
    tower, tower_report = read_compare(args.compare, len(val), majority) if args.compare else ({}, None)
    h_img, w_img = val_x.shape[-2:]
    tp.log(f"readability: {len(train)} train frames ({args.train_frames}), {len(val)} complex val frames, "
           f"{w_img}x{h_img} pixels, grid {grid.tolist()} (pixels {tp.MIN_PIXELS}..{tp.MAX_PIXELS}), "
           f"loaded in {time.time() - t_load:.0f} s; config {cfg}")

    torch.manual_seed(args.seed)
    rng = random.Random(args.seed)
    aug_rng = np.random.default_rng(args.seed)
    model = ReadabilityCNN(classes)  # one head per trained fact (the derived one has none)
    n_params = sum(p.numel() for p in model.parameters())
    bs = cfg["batch_size"]
    # The last batch of an epoch is dropped only where it would hold a single frame (BatchNorm).
    steps_per_epoch = len(train) // bs + (1 if len(train) % bs > 1 else 0)
    total = steps_per_epoch * args.epochs
    opt = torch.optim.AdamW(model.parameters(), lr=cfg["learning_rate"], weight_decay=cfg["weight_decay"])
    sched = tp.one_cycle(opt, cfg["learning_rate"], total, cfg["warmup_fraction"],
                         f"--epochs {args.epochs} of {steps_per_epoch} steps")

    state_path = work / "readability_state.pt"
    identity = {"version": STATE_VERSION, "classes": classes, "pixels": [tp.MIN_PIXELS, tp.MAX_PIXELS],
                "train": ids_digest(train), "val": ids_digest(val), "epochs": args.epochs, "batch_size": bs,
                "learning_rate": cfg["learning_rate"], "seed": args.seed, "widths": list(WIDTHS), "extra": EXTRA,
                "facts": args.facts}
    epoch, history = 0, []
    if state_path.is_file():
        st = torch.load(state_path, weights_only=False)
        for k, v in identity.items():
            if st.get(k) != v:
                sys.exit(f"{state_path}: a run with {k} {st.get(k)}, this one has {v}; use another --work "
                         "(or delete it to start over)")
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["opt"])
        sched.load_state_dict(st["sched"])
        rng.setstate(st["rng"])
        aug_rng.bit_generator.state = st["aug_rng"]
        torch.set_rng_state(st["torch_rng"])
        epoch, history = st["epoch"], st["history"]
        tp.log(f"readability: resuming {state_path} after epoch {epoch} of {args.epochs}")
    tp.log(f"readability: CNN widths {list(WIDTHS)} (+{EXTRA} stride-1), {n_params} parameters, "
           f"{steps_per_epoch} steps of {bs} per epoch, {args.epochs} epochs, lr {cfg['learning_rate']}")

    if args.facts == "object-list":
        # Every slot key has `none` among its values unless every frame lists eight objects.
        lacking = [k for k in names if "none" not in classes[k]]
        if lacking:
            sys.exit(f"readability: no frame leaves {lacking[0]} empty; the list cannot be read as shorter")
        none = {k: classes[k].index("none") for k in names}

    def list_prediction(logits):
        """The slots' values [n, len(names)] read as one list (the docstring's rule)."""
        cols, present = [], True
        for i in range(tp.OBJECT_SLOTS):
            cls = f"object_{i}_class"
            present = present & (logits[cls].argmax(-1) != none[cls])
            for k in tp.OBJECT_KEYS:
                name = f"object_{i}_{k}"
                scores = logits[name].clone()
                scores[:, none[name]] = float("-inf")
                cols.append(torch.where(present, scores.argmax(-1), none[name]))
        return torch.stack(cols, 1)

    def evaluate(xs=None, ys=None):
        """Accuracy per reported fact and mean loss on the validation frames, or on `xs`, `ys`
        (a --score split's; the loss skips the values the heads cannot predict)."""
        xs, ys = (val_x, val_y) if xs is None else (xs, ys)
        model.eval()
        hits = torch.zeros(len(names), dtype=torch.long)
        whole = 0
        loss = 0.0
        with torch.no_grad():
            for i in range(0, len(xs), 64):
                logits = model(xs[i : i + 64].float())
                y = ys[i : i + 64]
                right = torch.stack([logits[k].argmax(-1) == y[:, j] for j, k in enumerate(names)], 1)
                hits += right.sum(0)
                if args.facts == "object-list":
                    whole += int((list_prediction(logits) == y).all(1).sum())
                for j, k in enumerate(names):
                    loss += F.cross_entropy(logits[k], y[:, j], reduction="sum", ignore_index=-1).item()
        model.train()
        acc = {k: int(hits[j]) / len(xs) for j, k in enumerate(names)}
        if args.facts == "object-list":
            acc = {tp.WHOLE_LIST: whole / len(xs), **acc}
        return acc, loss / len(xs)

    def score(split, labels):
        """The final CNN on one --score split's complex frames, beside their majority classes."""
        frames = tp.perception_frames(split, labels, True, None, keep_images=False, facts=facts_of)
        if not frames:
            sys.exit(f"--score {split}: no complex frames")
        tp.refuse_shared_frames(train, frames, args.split, split)
        other = {tuple(f["grid"][0].tolist()) for f in frames} - {tuple(grid.tolist())}
        if other:
            sys.exit(f"--score {split}: grid {sorted(other)[0]}, the CNN was trained on {grid.tolist()}")
        ys = targets(frames)
        acc, loss = evaluate(images(frames), ys)
        maj = majority_of(frames)
        unseen = (ys == -1).sum(0).tolist()
        return {"labels": labels, "frames": len(frames), "after_epoch": history[-1]["epoch"], "loss": loss,
                "facts": {k: {"accuracy": acc[k], "majority": maj[k]} for k in acc},
                "unseen_values": {k: n for k, n in zip(names, unseen) if n}}

    def save_state():
        tmp = state_path.with_suffix(".tmp")
        torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                    "rng": rng.getstate(), "aug_rng": aug_rng.bit_generator.state,
                    "torch_rng": torch.get_rng_state(), "epoch": epoch, "history": history, **identity}, tmp)
        tmp.replace(state_path)

    def stalled():
        """No fact's best improved over the last `patience` epochs."""
        if not args.patience or len(history) <= args.patience:
            return False
        before = history[: -args.patience]
        return all(max(h["val"][k] for h in history[-args.patience:]) <= max(h["val"][k] for h in before)
                   for k in reported)

    def report(complete, stop, scored=None):
        best = best_per_fact(history)
        last = history[-1]["val"]
        facts = {}
        for k in reported:
            facts[k] = {"ceiling": best[k][0], "epoch": best[k][1], "majority": majority[k], "n_val": len(val),
                        "final": last[k], "classes": classes.get(k)}
            if k in tower:
                facts[k]["tower"] = tower[k]
        train_s = [h["s_train"] for h in history if h.get("s_train")]
        out = {"complete": complete, "stopped": stop, "epochs_done": history[-1]["epoch"], "epochs": args.epochs,
               "train_frames": len(train), "train_selection": args.train_frames, "val_frames": len(val),
               "split": str(args.split), "val": str(args.val), "facts_read": args.facts,
               "min_pixels": tp.MIN_PIXELS,
               "max_pixels": tp.MAX_PIXELS, "grid_thw": grid.tolist(), "image": [int(w_img), int(h_img)],
               "model": {"widths": list(WIDTHS), "extra_stride1": EXTRA, "parameters": n_params, "coord_conv": True},
               "batch_size": bs, "learning_rate": cfg["learning_rate"], "seed": args.seed,
               "s_per_epoch_per_1000_train_frames": round(1000 * sum(train_s) / len(train_s) / len(train), 2),
               "compare": str(args.compare) if args.compare else None,
               "mean": {"ceiling": sum(f["ceiling"] for f in facts.values()) / len(facts),
                        "majority": sum(majority.values()) / len(facts),
                        # The tower's mean against the ceiling's on the same facts: a report
                        # from before a fact was added has fewer.
                        **({"tower": sum(tower.values()) / len(tower),
                            "ceiling_on_tower_facts": sum(facts[k]["ceiling"] for k in tower) / len(tower)}
                           if tower else {})},
               "facts": facts, **({"scored": scored} if scored else {})}
        pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
        return out

    from tqdm import tqdm

    t0 = time.time()
    stop = None
    while epoch < args.epochs:
        if history and stalled():
            stop = f"patience: no fact improved in {args.patience} epochs"
            break
        t_ep = time.time()
        order = list(range(len(train)))
        rng.shuffle(order)
        batches = [order[i : i + bs] for i in range(0, len(order), bs)]
        if len(batches[-1]) < 2:
            batches.pop()
        loss_sum, hits, seen = 0.0, torch.zeros(len(names)), 0
        bar = tqdm(batches, desc=f"epoch {epoch + 1}/{args.epochs}", mininterval=10, leave=False)
        for idx in bar:
            x = train_batch(proc, [train[i] for i in idx], cfg, aug_rng)
            y = train_y[idx]
            logits = model(x)
            loss = sum(F.cross_entropy(logits[k], y[:, j]) for j, k in enumerate(names))
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg["max_grad_norm"])
            opt.step()
            sched.step()
            loss_sum += loss.item() * len(idx)
            seen += len(idx)
            with torch.no_grad():
                hits += torch.stack([(logits[k].argmax(-1) == y[:, j]).sum()
                                     for j, k in enumerate(names)]).float()
            bar.set_postfix(loss=f"{loss_sum / seen:.3f}", refresh=False)
        bar.close()
        s_train = time.time() - t_ep
        t_ev = time.time()
        acc, val_loss = evaluate()
        epoch += 1
        history.append({"epoch": epoch, "loss": loss_sum / seen, "val_loss": val_loss,
                        "train_mean_accuracy": float(hits.sum()) / seen / len(names),
                        "val": acc, "lr": sched.get_last_lr()[0], "s_train": round(s_train, 2),
                        "s_eval": round(time.time() - t_ev, 2)})
        save_state()
        report(epoch == args.epochs, None)
        plot(history, work / "readability_curves.png", majority, tower, shown)
        tp.log(f"readability: epoch {epoch}/{args.epochs} loss {loss_sum / seen:.3f} val_loss {val_loss:.3f} "
               f"train {s_train:.0f} s ({1000 * s_train / len(train):.1f} s/1000 frames), eval "
               f"{history[-1]['s_eval']:.0f} s; val " + " ".join(f"{k} {100 * v:.1f}" for k, v in acc.items()))
        if args.max_minutes and time.time() - t0 > args.max_minutes * 60 and epoch < args.epochs:
            tp.log(f"wall clock: {args.max_minutes} min reached after epoch {epoch}; saved, rerun to resume")
            return
    if not history:
        sys.exit("readability: no epoch trained")
    if stop:
        tp.log(f"readability: stopped after epoch {epoch}: {stop}")
    out = report(True, stop, {split: score(split, labels) for split, labels in scored_splits})
    plot(history, work / "readability_curves.png", majority, tower, shown)

    head = "| fact | CNN ceiling | epoch | majority | n_val |" + (" tower | tower - ceiling |" if tower else "")
    print(f"\nreadability ceiling: {len(train)} train frames, {len(val)} complex val frames, "
          f"{w_img}x{h_img} pixels ({tp.MIN_PIXELS}..{tp.MAX_PIXELS}), {out['epochs_done']} epochs\n")
    print(head + "\n|---|---|---|---|---|" + ("---|---|" if tower else ""))
    for k, f in out["facts"].items():
        row = f"| {k} | {pct(f['ceiling'])} | {f['epoch']} | {pct(f['majority'])} | {f['n_val']} |"
        if tower:
            row += (f" {pct(f['tower'])} | {100 * (f['tower'] - f['ceiling']):+.1f} |" if "tower" in f else " – | – |")
        print(row)
    m = out["mean"]
    row = f"| mean | {pct(m['ceiling'])} | | {pct(m['majority'])} | |"
    if tower:
        row += f" {pct(m['tower'])} | {100 * (m['tower'] - m['ceiling_on_tower_facts']):+.1f} |"
    print(row)
    for split, sc in out.get("scored", {}).items():
        print(f"\nthe CNN after epoch {sc['after_epoch']} on {split}: {sc['frames']} complex frames, against "
              "their truth\n\n| fact | CNN | majority |\n|---|---|---|")
        for k in shown:
            print(f"| {k} | {pct(sc['facts'][k]['accuracy'])} | {pct(sc['facts'][k]['majority'])} |")
        if sc["unseen_values"]:
            print(f"(values no training frame has, counted wrong: {sc['unseen_values']})")
    tp.log(f"readability: report -> {args.out}, curves -> {work / 'readability_curves.png'}")


if __name__ == "__main__":
    main()
