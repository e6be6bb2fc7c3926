#!/usr/bin/env python3
r"""Trains the project's planner (Qwen3-VL, Hugging Face layout) as the paper does, with the
ecosystem's tools (torch, transformers 4.57.1, TRL 1.20), and evaluates it. Run by hand,
never in CI. docs/training.md is the guide: the recipe, every setting, the 4B variant.

  perception
          pre-trains the vision tower on the world's perception facts (zone, signal,
          lanes, the nearest critical object per region), one linear head per fact on the
          pooled visual tokens; the planner learnt from scratch does not learn to see
          from SFT's text loss alone (docs/training.md). SFT then starts from it.
  sft     supervised fine-tuning of both modes with TRL's SFTTrainer: fast prompt ->
          action line (plain cross-entropy), slow prompt -> the S-CoT with the paper's
          segment-wise weighted cross-entropy (one weight per S-CoT line, a global lambda;
          configs/train.toml). SFTTrainer has no per-token weights, so a collator emits
          them and `SegmentWeightedSFTTrainer.compute_loss` applies them.
  grpo    RLVR with TRL's GRPOTrainer on slow-path (complex) frames: G samples per prompt,
          the clipped ratio and a KL term to the frozen SFT model, rewards from
          `dualpath_rewards` (R_base, R_logic, R_risk: the Rust validator and reward code).
  eval    greedy fast and slow answers on a split, P_complex from the Rust Arbiter, the
          prediction files `dualpath eval` scores.
  parity  the Rust runtime against transformers on the trained checkpoint.
  curves  loss and reward curves (PNG) from a run's trainer_state.json.

Both trainers resume from the last checkpoint in --work (rerun the same command), show
progress bars and write trainer_state.json; `--max-minutes` bounds a step's wall clock.
The Arbiter is trained in Rust (scripts/train_arbiter.sh), never here.

Preprocessing: transformers' slow Qwen2VLImageProcessor with min_pixels=16384 and
max_pixels=65536, bit-exact with the Rust preprocessor (scripts/make_preprocess_fixtures.py):
640x320 -> 352x160, grid (1, 10, 22), 55 visual tokens. Prompts are configs/prompts/*.txt
as shared/qwen3vl/src/prompts.rs renders them (three decimals), never truncated, so the
image tokens stay intact. The SFT target is the answer text then <|im_end|>, tokenized on
its own as it is generated; the loss is on the answer tokens only.
"""
import argparse
import json
import math
import os
import pathlib
import random
import re
import subprocess
import sys
import time
import tomllib

# Sleep, do not spin, while waiting for work: on a small shared CPU, spinning OpenMP threads
# take the cores the other thread and the data loading need.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from safetensors.torch import load_file, save_file
from tokenizers import Tokenizer

ROOT = pathlib.Path(__file__).resolve().parent.parent
MIN_PIXELS, MAX_PIXELS = 16384, 65536
FEATURE_NAMES = ["embeds", "deepstack_0", "deepstack_1", "deepstack_2"]
SCOT_LINES = ["environment", "critical_objects", "lanes", "intention", "reasoning", "action"]
LOG = None


def log(msg):
    line = f"- {time.strftime('%H:%M:%S', time.gmtime())} {msg}"
    print(line, flush=True)
    if LOG is not None:
        with LOG.open("a") as f:
            f.write(line + "\n")


def read_config(path):
    cfg = tomllib.loads(pathlib.Path(path).read_text())
    for section in ("sft", "grpo"):
        if section not in cfg:
            sys.exit(f"{path}: no [{section}] section")
    missing = [k for k in SCOT_LINES if k not in cfg["sft"].get("segment_weights", {})]
    if missing:
        sys.exit(f"{path}: [sft.segment_weights] lacks {', '.join(missing)}")
    return cfg


# ---------------------------------------------------------------- data


def processor():
    from transformers.models.qwen2_vl.image_processing_qwen2_vl import Qwen2VLImageProcessor

    return Qwen2VLImageProcessor(
        patch_size=16,
        temporal_patch_size=2,
        merge_size=2,
        image_mean=[0.5, 0.5, 0.5],
        image_std=[0.5, 0.5, 0.5],
        min_pixels=MIN_PIXELS,
        max_pixels=MAX_PIXELS,
    )


def read_jsonl(path):
    return [json.loads(l) for l in pathlib.Path(path).read_text().splitlines() if l.strip()]


def render(kind, ego, command, image_tokens):
    text = (ROOT / "configs/prompts" / f"{kind}.txt").read_text()
    image = "<|vision_start|>" + "<|image_pad|>" * image_tokens + "<|vision_end|>"
    return (
        text.replace("{speed_mps}", f"{ego['speed_mps']:.3f}")
        .replace("{accel_mps2}", f"{ego['accel_mps2']:.3f}")
        .replace("{yaw_rate_rps}", f"{ego['yaw_rate_rps']:.3f}")
        .replace("{command}", command)
        .replace("{image}", image)
    )


def action_line(a):
    return f"action: lateral={a['lateral']}; longitudinal={a['longitudinal']}"


def load_frames(frames_dir, labels_path=None):
    """Scenes (+ labels) with preprocessed pixels: list of dicts."""
    frames_dir = pathlib.Path(frames_dir)
    scenes = read_jsonl(frames_dir / "scenes.jsonl")
    labels = {l["id"]: l for l in read_jsonl(labels_path)} if labels_path else {}
    proc = processor()
    out = []
    for s in scenes:
        img = Image.open(frames_dir / s["image"])
        r = proc(images=[img], return_tensors="np")
        pv = torch.from_numpy(r["pixel_values"].astype(np.float32))
        grid = torch.from_numpy(r["image_grid_thw"].astype(np.int64))
        d = dict(s, pixel_values=pv, grid=grid, n_img=int(grid.prod()) // 4)
        if labels:
            d["label"] = labels[s["id"]]
        out.append(d)
    return out


def load_model(path, bf16=False):
    from transformers import Qwen3VLForConditionalGeneration

    dtype = torch.bfloat16 if bf16 else torch.float32
    return Qwen3VLForConditionalGeneration.from_pretrained(path, dtype=dtype, attn_implementation="sdpa")


def freeze_vision(model, frozen):
    """Keeps the vision tower as loaded (no gradient, so no backward through it either);
    the trainers' optimisers take only parameters that require a gradient."""
    if frozen:
        for p in model.model.visual.parameters():
            p.requires_grad_(False)
        n = sum(p.numel() for p in model.model.visual.parameters())
        log(f"vision tower frozen: {n} parameters kept as loaded")


def device_args(cfg):
    """CPU when no GPU is visible (the shipped model); bf16 where the config asks and a GPU runs."""
    gpu = torch.cuda.is_available()
    return {"use_cpu": not gpu, "bf16": bool(cfg.get("bf16", False)) and gpu}


def save_planner(model, init_dir, out_dir):
    """A single-file init (the project's checkpoints): the same tensor names, shapes and
    f32 dtype; a sharded one (a real Qwen3-VL): `save_pretrained`. The init's other files
    are copied, preprocessor_config.json with the run-time pixel limits."""
    init_dir, out_dir = pathlib.Path(init_dir), pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if not (init_dir / "model.safetensors").is_file():
        model.save_pretrained(str(out_dir))
        for f in ["tokenizer.json", "tokenizer_config.json", "chat_template.jinja", "preprocessor_config.json",
                  "video_preprocessor_config.json"]:
            if (init_dir / f).is_file():
                (out_dir / f).write_text((init_dir / f).read_text())
        return
    ref = load_file(str(init_dir / "model.safetensors"))
    sd = model.state_dict()
    tensors = {}
    for name, t in ref.items():
        v = sd[name].detach().to(torch.float32).contiguous().clone()
        assert tuple(v.shape) == tuple(t.shape), name
        tensors[name] = v
    save_file(tensors, str(out_dir / "model.safetensors"), metadata={"format": "pt"})
    (out_dir / "model.safetensors").chmod(0o644)
    for f in ["config.json", "generation_config.json", "tokenizer.json", "tokenizer_config.json", "chat_template.jinja"]:
        if (init_dir / f).is_file():
            (out_dir / f).write_text((init_dir / f).read_text())
    pp = json.loads((init_dir / "preprocessor_config.json").read_text())
    pp["size"] = {"shortest_edge": MIN_PIXELS, "longest_edge": MAX_PIXELS}
    pp["min_pixels"], pp["max_pixels"] = MIN_PIXELS, MAX_PIXELS
    (out_dir / "preprocessor_config.json").write_text(json.dumps(pp, indent=2) + "\n")


def preprocess(proc, path):
    r = proc(images=[Image.open(path)], return_tensors="np")
    pv = torch.from_numpy(r["pixel_values"].astype(np.float32))
    grid = torch.from_numpy(r["image_grid_thw"].astype(np.int64))
    return pv, grid


def split_frames(split_dir, labels_path):
    """Scenes of one split folder (`dualpath annotate` writes train/val/test) with their
    labels; frames without a label (dropped by the engine) are left out, and counted."""
    split_dir = pathlib.Path(split_dir)
    scenes = read_jsonl(split_dir / "scenes.jsonl")
    labels = {l["id"]: l for l in read_jsonl(labels_path)}
    kept = [dict(s, label=labels[s["id"]]) for s in scenes if s["id"] in labels]
    log(f"{split_dir}: {len(scenes)} scenes, {len(kept)} labelled ({len(scenes) - len(kept)} without a label)")
    return kept


def image_path(split_dir, scene):
    """A scene's image; split folders of `annotate` refer to the frames' folder."""
    p = pathlib.Path(split_dir) / scene["image"]
    if not p.is_file():
        sys.exit(f"{split_dir}: image {scene['image']} of {scene['id']} not found")
    return p


def segment_weights(tok, answer, weights):
    """Token ids and per-token w_t of one slow answer: each token takes the weight of
    the S-CoT line its first character is on (a line's newline closes that line)."""
    enc = tok.encode(answer, add_special_tokens=False)
    starts = [0] + [i + 1 for i, ch in enumerate(answer) if ch == "\n"]
    keys = [line.split(":", 1)[0].strip() for line in answer.split("\n")]
    out = []
    for lo, _ in enc.offsets:
        line = max(i for i, s in enumerate(starts) if s <= lo)
        key = keys[line] if line < len(keys) else "action"
        out.append(weights.get(key, weights["action"]))
    return enc.ids, out


def planner_examples(split_dir, frames, tok, cfg_sft, n_img):
    """The SFT set as a `datasets.Dataset`: a fast example for every labelled frame and a
    slow one for every frame with an S-CoT, tokenized once, with per-token weights; the
    collator preprocesses the images when a batch is drawn."""
    from datasets import Dataset

    im_end = tok.token_to_id("<|im_end|>")
    lam, w = cfg_sft["lambda"], cfg_sft["segment_weights"]
    rows = {"prompt_ids": [], "answer_ids": [], "answer_weights": [], "kind": [], "image_path": []}

    def add(kind, prompt, answer, weights, frame):
        rows["prompt_ids"].append(prompt)
        rows["answer_ids"].append(answer)
        rows["answer_weights"].append(weights)
        rows["kind"].append(kind)
        rows["image_path"].append(str(image_path(split_dir, frame)))

    for f in frames:
        lab = f["label"]
        a = tok.encode(action_line(lab["action"])).ids + [im_end]
        add("fast", tok.encode(render("fast", f["ego"], f["command"], n_img)).ids, a, [1.0] * len(a), f)
        if lab.get("scot"):
            ids, ws = segment_weights(tok, lab["scot"], w)
            add("slow", tok.encode(render("slow", f["ego"], f["command"], n_img)).ids, ids + [im_end],
                [lam * x for x in ws] + [lam * w["action"]], f)
    return Dataset.from_dict(rows)


class WeightedCollator:
    """Right-padded batch with `labels` (-100 outside the answer), `token_weights` and the
    preprocessed pixels of each example's image."""

    def __init__(self, pad_id):
        self.pad_id, self.proc = pad_id, processor()
        # Every image is drawn once per epoch per mode: keep its pixels after the first
        # time (half precision, about 0.7 MB a frame; far below the pixels' own noise).
        self.pixels = {}

    def __call__(self, items):
        L = max(len(x["prompt_ids"]) + len(x["answer_ids"]) for x in items)
        ids = torch.full((len(items), L), self.pad_id, dtype=torch.long)
        att = torch.zeros((len(items), L), dtype=torch.long)
        labels = torch.full((len(items), L), -100, dtype=torch.long)
        weights = torch.zeros((len(items), L), dtype=torch.float32)
        pvs, grids = [], []
        for b, x in enumerate(items):
            p, a = x["prompt_ids"], x["answer_ids"]
            ids[b, : len(p) + len(a)] = torch.tensor(p + a)
            att[b, : len(p) + len(a)] = 1
            labels[b, len(p) : len(p) + len(a)] = torch.tensor(a)
            weights[b, len(p) : len(p) + len(a)] = torch.tensor(x["answer_weights"])
            if x["image_path"] not in self.pixels:
                pv, grid = preprocess(self.proc, x["image_path"])
                self.pixels[x["image_path"]] = (pv.half(), grid)
            pv, grid = self.pixels[x["image_path"]]
            pvs.append(pv.float())
            grids.append(grid)
        return {
            "input_ids": ids,
            "attention_mask": att,
            "labels": labels,
            "token_weights": weights,
            "pixel_values": torch.cat(pvs),
            "image_grid_thw": torch.cat(grids),
        }


def last_checkpoint(work):
    cks = sorted(pathlib.Path(work).glob("checkpoint-*"), key=lambda p: int(p.name.split("-")[1]))
    return str(cks[-1]) if cks else None


def open_run(args, stage):
    """The run's work folder (created; train.log is written there), its `[stage]` settings
    from the training config, and the torch thread count: the start of both trainers."""
    global LOG
    work = pathlib.Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    LOG = work / "train.log"
    torch.set_num_threads(args.threads)
    config = read_config(args.config)
    if stage not in config:
        sys.exit(f"{args.config}: no [{stage}] section")
    cfg = config[stage]
    if args.learning_rate is not None:
        cfg["learning_rate"] = args.learning_rate
    return work, cfg


def train_resumable(trainer, stage, args, work, curve_keys):
    """Trains from the newest checkpoint in `work` (if any), then saves the state, the planner
    in the init's layout and the curves: the same tail for both trainers."""
    resume = last_checkpoint(work)
    log(f"{stage}: training to step {args.max_steps}" + (f", resuming {resume}" if resume else ""))
    trainer.train(resume_from_checkpoint=resume)
    trainer.state.save_to_json(str(work / "trainer_state.json"))
    save_planner(trainer.model, args.init, args.out)
    log(f"{stage}: step {trainer.state.global_step} of {args.max_steps} -> {args.out}")
    plot_curves(work, work / f"{stage}_curves.png", curve_keys)


class WallClock:
    """A TrainerCallback that stops training after `minutes` of this process's time and
    saves, so a long run is cut into resumable steps."""

    def __new__(cls, minutes):
        from transformers import TrainerCallback

        class _WallClock(TrainerCallback):
            def __init__(self):
                self.t0 = time.time()

            def on_step_end(self, args, state, control, **kw):
                if minutes and time.time() - self.t0 > minutes * 60:
                    log(f"wall clock: {minutes} min reached at step {state.global_step}; saving, rerun to resume")
                    control.should_training_stop = True
                    control.should_save = True
                return control

        return _WallClock()


# ---------------------------------------------------------------- perception


PERCEPTION_FACTS = ["zone", "signal", "lane_left", "lane_current", "lane_right", "any_critical_object",
                    "ego_path_object", "left_lane_object", "right_lane_object"]


def perception_facts(truth):
    """The perception stage's targets from one frame's truth (world.jsonl): one class each."""
    env, lanes, objs = truth["environment"], truth["lanes"], truth["critical_objects"]

    def nearest(region):
        # The critical-object list is ordered nearest first.
        hits = [o["distance"] for o in objs if o["region"] == region]
        return hits[0] if hits else "none"

    return {
        "zone": env["zone"],
        "signal": env["signal"],
        "lane_left": lanes["left"],
        "lane_current": lanes["current"],
        "lane_right": lanes["right"],
        "any_critical_object": str(bool(objs)),
        # How far the nearest critical object is in the ego path and in each side lane:
        # what lane keeping, car following and a lane change are decided on.
        "ego_path_object": nearest("ego_path"),
        "left_lane_object": nearest("left_lane"),
        "right_lane_object": nearest("right_lane"),
    }


def perception_frames(split_dir, labels_path, complex_only):
    """(pixels, grid, facts) of a split's labelled frames, or of its complex ones only."""
    split_dir = pathlib.Path(split_dir)
    world = {w["id"]: w for w in read_jsonl(split_dir / "world.jsonl")}
    proc = processor()
    out = []
    for frame in split_frames(split_dir, labels_path):
        if complex_only and not frame["label"].get("scot"):
            continue
        if frame["id"] not in world:
            sys.exit(f"{split_dir / 'world.jsonl'}: no truth for frame {frame['id']}")
        pv, grid = preprocess(proc, image_path(split_dir, frame))
        out.append((pv.half(), grid, perception_facts(world[frame["id"]]["truth"])))
    return out


def cmd_perception(args):
    """Pre-trains the vision tower on the world's perception facts: one linear head per fact
    on the mean- and max-pooled visual tokens, the sum of the heads' cross-entropies. The
    heads are dropped afterwards; --out is the init with its trained vision tower."""
    from tqdm import tqdm

    work, cfg = open_run(args, "perception")
    torch.manual_seed(args.seed)
    rng = random.Random(args.seed)
    train = perception_frames(args.split, args.labels, complex_only=args.train_frames == "complex")
    val = perception_frames(args.val, args.labels, complex_only=True)
    if not train or not val:
        sys.exit(f"perception: no frames to train on ({len(train)} in {args.split}) or to validate "
                 f"on ({len(val)} complex in {args.val})")
    log(f"perception: {len(train)} train frames ({args.train_frames}), {len(val)} complex val frames, "
        f"{int(train[0][1].prod()) // 4} visual tokens, config {cfg}")
    classes = {k: sorted({f[k] for _, _, f in train + val}) for k in PERCEPTION_FACTS}
    model = load_model(args.init)
    visual = model.model.visual.train()
    width = visual.merger.linear_fc2.out_features
    heads = torch.nn.ModuleDict({k: torch.nn.Linear(2 * width, len(v)) for k, v in classes.items()})
    params = list(visual.parameters()) + list(heads.parameters())
    opt = torch.optim.AdamW(params, lr=cfg["learning_rate"], weight_decay=cfg["weight_decay"])
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg["learning_rate"], total_steps=args.max_steps,
                                                pct_start=cfg["warmup_fraction"])

    def logits(batch):
        pv = torch.cat([b[0].float() for b in batch])
        emb, _ = visual(pv, grid_thw=torch.cat([b[1] for b in batch]))
        e = emb.view(len(batch), -1, emb.shape[-1])
        pooled = torch.cat([e.mean(1), e.max(1).values], -1)
        return {k: h(pooled) for k, h in heads.items()}

    def target(batch, k):
        return torch.tensor([classes[k].index(b[2][k]) for b in batch])

    def evaluate():
        visual.eval()
        hits = {k: 0 for k in PERCEPTION_FACTS}
        with torch.no_grad():
            for i in range(0, len(val), cfg["batch_size"]):
                b = val[i : i + cfg["batch_size"]]
                out = logits(b)
                for k in PERCEPTION_FACTS:
                    hits[k] += int((out[k].argmax(-1) == target(b, k)).sum())
        visual.train()
        return {k: hits[k] / len(val) for k in PERCEPTION_FACTS}

    # Resumable: the whole training state (tower, heads, optimiser, schedule, sampler) in one
    # file, replaced atomically, so an interrupted run continues where it stopped.
    state_path = work / "perception_state.pt"
    step, history = 0, []
    if state_path.is_file():
        st = torch.load(state_path, weights_only=False)
        if st["max_steps"] != args.max_steps:
            sys.exit(f"{state_path}: a run to step {st['max_steps']}, not {args.max_steps}; use another --work")
        visual.load_state_dict(st["visual"])
        heads.load_state_dict(st["heads"])
        opt.load_state_dict(st["opt"])
        sched.load_state_dict(st["sched"])
        rng.setstate(st["rng"])
        torch.set_rng_state(st["torch_rng"])
        step, history = st["step"], st["history"]
        log(f"perception: resuming {state_path} at step {step}")

    def save_state():
        tmp = state_path.with_suffix(".tmp")
        torch.save({"max_steps": args.max_steps, "step": step, "visual": visual.state_dict(),
                    "heads": heads.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                    "rng": rng.getstate(), "torch_rng": torch.get_rng_state(), "history": history}, tmp)
        tmp.replace(state_path)
        (work / "trainer_state.json").write_text(json.dumps({"log_history": history}) + "\n")

    t0 = time.time()
    bar = tqdm(total=args.max_steps, initial=step, desc="perception")
    while step < args.max_steps:
        batch = rng.sample(train, min(cfg["batch_size"], len(train)))
        out = logits(batch)
        loss = sum(F.cross_entropy(out[k], target(batch, k)) for k in PERCEPTION_FACTS)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg["max_grad_norm"])
        opt.step()
        sched.step()
        step += 1
        bar.update(1)
        if step % 10 == 0:
            history.append({"step": step, "loss": round(loss.item(), 4)})
            bar.set_postfix(loss=f"{loss.item():.3f}")
        if args.eval_every and step % args.eval_every == 0 and step < args.max_steps:
            acc = evaluate()
            history.append({"step": step, "val_mean_accuracy": sum(acc.values()) / len(acc)})
            log(f"perception: step {step} val " + " ".join(f"{k} {100 * v:.1f}" for k, v in acc.items()))
        if step % args.save_steps == 0 or step == args.max_steps:
            save_state()
        if args.max_minutes and time.time() - t0 > args.max_minutes * 60 and step < args.max_steps:
            save_state()
            log(f"wall clock: {args.max_minutes} min reached at step {step}; saved, rerun to resume")
            return
    bar.close()

    acc = evaluate()
    history.append({"step": step, "val_mean_accuracy": sum(acc.values()) / len(acc)})
    save_state()
    report = {"init": args.init, "steps": step, "train_frames": len(train), "val_frames": len(val), "facts": {}}
    print("| fact | val accuracy | majority class |\n|---|---|---|")
    for k in PERCEPTION_FACTS:
        majority = max(sum(1 for _, _, f in val if f[k] == c) for c in classes[k]) / len(val)
        report["facts"][k] = {"accuracy": acc[k], "majority": majority}
        print(f"| {k} | {100 * acc[k]:.1f} | {100 * majority:.1f} |")
    (work / "perception_report.json").write_text(json.dumps(report, indent=2) + "\n")
    save_planner(model, args.init, args.out)
    log(f"perception: step {step} of {args.max_steps} -> {args.out} (report: {work / 'perception_report.json'})")
    plot_curves(work, work / "perception_curves.png", ["loss", "val_mean_accuracy"])


# ---------------------------------------------------------------- sft


def cmd_sft(args):
    from transformers import PreTrainedTokenizerFast
    from trl import SFTConfig, SFTTrainer

    work, cfg = open_run(args, "sft")
    tok = Tokenizer.from_file(str(pathlib.Path(args.init) / "tokenizer.json"))
    frames = split_frames(args.split, args.labels)
    n_img = int(preprocess(processor(), image_path(args.split, frames[0]))[1].prod()) // 4
    data = planner_examples(args.split, frames, tok, cfg, n_img)
    n_slow = sum(1 for k in data["kind"] if k == "slow")
    log(f"sft: {len(data)} examples ({len(frames)} fast, {n_slow} slow), {n_img} image tokens, config {cfg}")

    class SegmentWeightedSFTTrainer(SFTTrainer):
        """SFTTrainer whose loss is sum(w_t * CE_t) / (answer tokens): the paper's L_fast
        and L_slow in one batch (fast tokens weigh 1, slow tokens lambda * w(segment))."""

        def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
            labels = inputs.pop("labels")
            weights = inputs.pop("token_weights")
            out = model(**inputs, use_cache=False)
            logits = out.logits[:, :-1].float()
            tgt, w = labels[:, 1:], weights[:, 1:]
            nll = F.cross_entropy(logits.transpose(1, 2), tgt, ignore_index=-100, reduction="none")
            mask = (tgt != -100).float()
            loss = (nll * w * mask).sum() / mask.sum().clamp(min=1)
            return (loss, out) if return_outputs else loss

    model = load_model(args.init, device_args(cfg)["bf16"]).train()
    freeze_vision(model, args.freeze_vision)
    hf_tok = PreTrainedTokenizerFast.from_pretrained(args.init)
    targs = SFTConfig(
        output_dir=str(work),
        per_device_train_batch_size=cfg["batch_size"],
        learning_rate=cfg["learning_rate"],
        lr_scheduler_type="cosine",
        warmup_steps=cfg["warmup_steps"],
        weight_decay=cfg["weight_decay"],
        max_grad_norm=cfg["max_grad_norm"],
        adam_beta2=0.98,
        max_steps=args.max_steps,
        logging_steps=10,
        save_steps=args.save_steps,
        save_total_limit=2,
        report_to="none",
        remove_unused_columns=False,
        dataset_kwargs={"skip_prepare_dataset": True},
        **device_args(cfg),
        dataloader_num_workers=0,
        seed=args.seed,
        max_length=None,
        pad_to_multiple_of=None,
    )
    trainer = SegmentWeightedSFTTrainer(
        model=model,
        args=targs,
        train_dataset=data,
        data_collator=WeightedCollator(tok.token_to_id("<|endoftext|>")),
        processing_class=hf_tok,
        callbacks=[WallClock(args.max_minutes)],
    )
    train_resumable(trainer, "sft", args, work, ["loss"])


# ---------------------------------------------------------------- grpo


def conversation(kind, ego, command, image):
    """The prompt file as chat messages for TRL (configs/prompts/{kind}.txt is the one
    source; `check_prompt` proves the chat template renders it token for token)."""
    text = (ROOT / "configs/prompts" / f"{kind}.txt").read_text()
    text = (
        text.replace("{speed_mps}", f"{ego['speed_mps']:.3f}")
        .replace("{accel_mps2}", f"{ego['accel_mps2']:.3f}")
        .replace("{yaw_rate_rps}", f"{ego['yaw_rate_rps']:.3f}")
        .replace("{command}", command)
    )
    msgs = []
    for role, body in re.findall(r"<\|im_start\|>(\w+)\n(.*?)<\|im_end\|>", text, flags=re.S):
        if "{image}" in body:
            before, after = body.split("{image}", 1)
            parts = ([{"type": "text", "text": before}] if before else []) + [{"type": "image", "image": image}]
            parts += [{"type": "text", "text": after}] if after else []
        else:
            parts = [{"type": "text", "text": body}]
        msgs.append({"role": role, "content": parts})
    return msgs


def check_prompt(proc, tok, frame, split_dir, n_img):
    img = Image.open(image_path(split_dir, frame))
    ids = proc.apply_chat_template(
        conversation=[conversation("slow", frame["ego"], frame["command"], img)],
        add_generation_prompt=True, tokenize=True, return_dict=True, return_tensors=None,
    )["input_ids"][0]
    want = tok.encode(render("slow", frame["ego"], frame["command"], n_img)).ids
    if list(ids) != want:
        sys.exit("grpo: the chat template does not render configs/prompts/slow.txt as the runtime does "
                 f"({len(ids)} vs {len(want)} tokens); fix chat_template.jinja or the prompt")


def cmd_grpo(args):
    from datasets import Dataset, Image as HFImage
    from transformers import AutoProcessor
    from trl import GRPOConfig, GRPOTrainer

    try:
        from dualpath_rewards import make_reward_funcs
    except ImportError:
        sys.exit("grpo: the dualpath_rewards module is not installed in this Python: "
                 "maturin build --release --manifest-path python/Cargo.toml, then pip install the wheel "
                 "(docs/training.md)")

    work, cfg = open_run(args, "grpo")
    frames = [f for f in split_frames(args.split, args.labels) if f["label"].get("scot")]
    random.Random(args.seed).shuffle(frames)
    tok = Tokenizer.from_file(str(pathlib.Path(args.init) / "tokenizer.json"))
    proc = AutoProcessor.from_pretrained(args.init)
    # The slow image processor: bit-exact with the Rust preprocessor (the fast one is not).
    proc.image_processor = processor()
    n_img = int(preprocess(processor(), image_path(args.split, frames[0]))[1].prod()) // 4
    check_prompt(proc, tok, frames[0], args.split, n_img)
    rows = {"prompt": [], "id": [], "mode": []}
    for f in frames:
        rows["prompt"].append(conversation("slow", f["ego"], f["command"], str(image_path(args.split, f))))
        rows["id"].append(f["id"])
        rows["mode"].append("slow")
    ds = Dataset.from_dict(rows)

    def load_images(batch):
        for msgs in batch["prompt"]:
            for m in msgs:
                for part in m["content"]:
                    if part.get("type") == "image" and isinstance(part.get("image"), str):
                        part["image"] = Image.open(part["image"]).convert("RGB")
        return batch

    ds.set_transform(load_images)
    funcs = make_reward_funcs(labels_path=args.labels, config_path=args.rewards)
    keep = {"base": 1, "logic": 2, "risk": 3}[args.rewards_upto]
    funcs = funcs[:keep]
    log(f"grpo: {len(ds)} complex prompts, rewards {[f.__name__ for f in funcs]}, config {cfg}")
    targs = GRPOConfig(
        output_dir=str(work),
        per_device_train_batch_size=cfg["batch_size"],
        num_generations=cfg["num_generations"],
        num_iterations=cfg["num_iterations"],
        epsilon=cfg["epsilon"],
        beta=cfg["beta"],
        loss_type="grpo",
        learning_rate=cfg["learning_rate"],
        lr_scheduler_type="constant",
        max_grad_norm=cfg["max_grad_norm"],
        temperature=cfg["temperature"],
        max_completion_length=cfg["max_completion_length"],
        max_steps=args.max_steps,
        logging_steps=5,
        save_steps=args.save_steps,
        save_total_limit=2,
        report_to="none",
        **device_args(cfg),
        seed=args.seed,
        remove_unused_columns=False,
        pad_to_multiple_of=None,
        log_completions=False,
    )
    model = load_model(args.init, device_args(cfg)["bf16"])
    freeze_vision(model, args.freeze_vision)
    model.generation_config.eos_token_id = tok.token_to_id("<|im_end|>")
    model.generation_config.pad_token_id = tok.token_to_id("<|endoftext|>")
    trainer = GRPOTrainer(
        model=model,
        reward_funcs=funcs,
        args=targs,
        train_dataset=ds,
        processing_class=proc,
        callbacks=[WallClock(args.max_minutes)],
    )
    train_resumable(trainer, "grpo", args, work, ["loss", "reward", "kl"])


# ---------------------------------------------------------------- curves


def plot_curves(work, png, keys):
    """Curves of `keys` (and every `rewards/...` mean) over steps, from the newest
    checkpoint's trainer_state.json or the run's own."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    state = pathlib.Path(work) / "trainer_state.json"
    if not state.is_file() and last_checkpoint(work):
        state = pathlib.Path(last_checkpoint(work)) / "trainer_state.json"
    if not state.is_file():
        log(f"curves: no trainer_state.json in {work}")
        return
    hist = json.loads(state.read_text())["log_history"]
    names = [k for k in keys if any(k in h for h in hist)]
    names += sorted({k for h in hist for k in h if k.startswith("rewards/") and k.endswith("/mean")})
    if not names:
        log(f"curves: nothing logged yet in {state}")
        return
    fig, axes = plt.subplots(len(names), 1, figsize=(7, 2.2 * len(names)), squeeze=False)
    for ax, k in zip(axes[:, 0], names):
        pts = [(h["step"], h[k]) for h in hist if k in h]
        ax.plot([p[0] for p in pts], [p[1] for p in pts])
        ax.set_ylabel(k.replace("rewards/", "").replace("/mean", ""), fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("step")
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    log(f"curves: {', '.join(names)} -> {png}")


def cmd_curves(args):
    plot_curves(args.work, args.out, ["loss", "reward", "kl"])


# ---------------------------------------------------------------- vision features (P_complex comes from Rust)


@torch.no_grad()
def vision_features(model, frames, bs=16):
    """Per frame: [embeds, deepstack_0..2], each [N, out_hidden]."""
    model.eval()
    feats = []
    for i in range(0, len(frames), bs):
        chunk = frames[i : i + bs]
        pv = torch.cat([f["pixel_values"] for f in chunk])
        grid = torch.cat([f["grid"] for f in chunk])
        emb, ds = model.model.visual(pv, grid_thw=grid)
        sizes = [f["n_img"] for f in chunk]
        parts = [emb.split(sizes)] + [d.split(sizes) for d in ds]
        for j in range(len(chunk)):
            feats.append([p[j].clone() for p in parts])
    return feats


def rust_p_complex(dualpath, arbiter, frames, feats, tmp):
    """P_complex of every frame from the Rust Arbiter (`dualpath arbiter score`) on these
    features, written one safetensors file per frame."""
    tmp = pathlib.Path(tmp)
    tmp.mkdir(parents=True, exist_ok=True)
    paths = []
    for fr, ft in zip(frames, feats):
        p = tmp / f"{fr['id']}_features.safetensors"
        save_file({n: ft[i].contiguous() for i, n in enumerate(FEATURE_NAMES)}, str(p))
        paths.append(p)
    out = []
    for i in range(0, len(paths), 64):
        cmd = [dualpath, "arbiter", "score", "--model", str(arbiter)]
        for p in paths[i : i + 64]:
            cmd += ["--features", str(p)]
        o = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        out += [json.loads(l)["p_complex"] for l in o.strip().splitlines()]
    return out


# ---------------------------------------------------------------- eval


@torch.no_grad()
def generate(model, tok, frames, kind, max_new, bs):
    """Greedy, stop on <|im_end|>; returns answer texts (tokens before <|im_end|>) and lengths."""
    im_end = tok.token_to_id("<|im_end|>")
    pad = tok.token_to_id("<|endoftext|>")
    outs, lens = [None] * len(frames), [0] * len(frames)
    for s in range(0, len(frames), bs):
        chunk = frames[s : s + bs]
        prompts = [tok.encode(render(kind, f["ego"], f["command"], f["n_img"])).ids for f in chunk]
        L = max(map(len, prompts))
        ids = torch.full((len(chunk), L), pad, dtype=torch.long)
        att = torch.zeros((len(chunk), L), dtype=torch.long)
        for b, p in enumerate(prompts):  # left padding
            ids[b, L - len(p) :] = torch.tensor(p)
            att[b, L - len(p) :] = 1
        pv = torch.cat([f["pixel_values"] for f in chunk])
        grid = torch.cat([f["grid"] for f in chunk])
        g = model.generate(
            input_ids=ids, attention_mask=att, pixel_values=pv, image_grid_thw=grid,
            max_new_tokens=max_new, do_sample=False, eos_token_id=im_end, pad_token_id=pad,
        )
        for b in range(len(chunk)):
            new = g[b, L:].tolist()
            n = new.index(im_end) if im_end in new else None
            toks = new[:n] if n is not None else [t for t in new if t != pad]
            outs[s + b] = tok.decode(toks, skip_special_tokens=False)
            lens[s + b] = len(toks) + (1 if n is not None else 0) if n is not None else -1
    return outs, lens


def parse_action(text):
    import re

    lines = [l.strip() for l in text.replace("\r\n", "\n").split("\n") if l.strip()]
    if not lines:
        return None
    m = re.fullmatch(r"action\s*:\s*lateral\s*=\s*(\w+)\s*;\s*longitudinal\s*=\s*(\w+)", lines[-1])
    if not m or m.group(1) not in ("straight", "left", "right") or m.group(2) not in ("keep", "accelerate", "decelerate", "stop"):
        return None
    return m.group(1), m.group(2), len(lines)


def cmd_eval(args):
    torch.set_num_threads(args.threads)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    frames = load_frames(args.frames, args.labels)
    if args.limit:
        frames = frames[: args.limit]
    model = load_model(args.planner).eval()
    tok = Tokenizer.from_file(str(pathlib.Path(args.planner) / "tokenizer.json"))
    fast, flen = generate(model, tok, frames, "fast", args.max_fast, args.bs)
    log(f"eval: fast generated in {time.time()-t0:.0f}s")
    slow, slen = generate(model, tok, frames, "slow", args.max_slow, args.bs)
    log(f"eval: slow generated in {time.time()-t0:.0f}s; max slow tokens used {max(slen)}, unfinished {sum(1 for l in slen if l < 0)}")
    # Arbiter: the Rust network on the HF vision features (equal to the Rust ones, see parity)
    feats = vision_features(model, frames)
    p = rust_p_complex(args.dualpath, args.arbiter, frames, feats, out / "features")
    res = {"frames": len(frames), "max_new_fast": args.max_fast, "max_new_slow": args.max_slow}
    fa = [parse_action(t) for t in fast]
    sa = [parse_action(t) for t in slow]
    res["fast_parse_rate"] = sum(1 for a in fa if a and a[2] == 1) / len(frames)
    res["slow_action_line_rate"] = sum(1 for a in sa if a and a[2] == 6) / len(frames)
    lab = [f["label"] for f in frames]
    ref = [(l["action"]["lateral"], l["action"]["longitudinal"]) for l in lab]
    res["fast_action_acc"] = sum(1 for a, r in zip(fa, ref) if a and a[:2] == r) / len(frames)
    res["slow_action_acc"] = sum(1 for a, r in zip(sa, ref) if a and a[:2] == r) / len(frames)
    cx = [i for i, l in enumerate(lab) if l["complex"]]
    res["slow_action_acc_complex"] = sum(1 for i in cx if sa[i] and sa[i][:2] == ref[i]) / max(1, len(cx))
    res["slow_exact_scot_complex"] = sum(1 for i in cx if slow[i].strip() == (lab[i].get("scot") or "").strip()) / max(1, len(cx))
    res["slow_tokens_max"], res["slow_tokens_mean"] = max(slen), float(np.mean([l for l in slen if l > 0] or [0]))
    tau = args.tau
    route = ["slow" if pc >= tau else "fast" for pc in p]
    with (out / "fast_outputs.jsonl").open("w") as f:
        for fr, t in zip(frames, fast):
            f.write(json.dumps({"id": fr["id"], "output": t}) + "\n")
    with (out / "slow_outputs.jsonl").open("w") as f:
        for fr, t in zip(frames, slow):
            f.write(json.dumps({"id": fr["id"], "output": t}) + "\n")
    with (out / "predictions.jsonl").open("w") as f:
        for fr, r, pc, tf, ts in zip(frames, route, p, fast, slow):
            f.write(json.dumps({"id": fr["id"], "route": r, "p_complex": pc, "output": ts if r == "slow" else tf}) + "\n")
    # all-slow and all-fast predictions too (routing-independent figures)
    for name, texts, r in (("predictions_all_slow.jsonl", slow, "slow"), ("predictions_all_fast.jsonl", fast, "fast")):
        with (out / name).open("w") as f:
            for fr, t in zip(frames, texts):
                f.write(json.dumps({"id": fr["id"], "route": r, "output": t}) + "\n")
    yt = [l["complex"] for l in lab]
    tp = sum(1 for r, y in zip(route, yt) if r == "slow" and y)
    fp = sum(1 for r, y in zip(route, yt) if r == "slow" and not y)
    fn = sum(1 for r, y in zip(route, yt) if r == "fast" and y)
    res["routing_f1"] = 2 * tp / max(1, 2 * tp + fp + fn)
    res["routing_fnr"] = fn / max(1, tp + fn)
    res["slow_share"] = route.count("slow") / len(route)
    (out / "summary.json").write_text(json.dumps(res, indent=2) + "\n")
    log("eval: " + json.dumps(res))


# ---------------------------------------------------------------- parity


def cmd_parity(args):
    """`arbiter score` on Rust `encode` features (preprocess + vision tower) vs on HF features."""
    torch.set_num_threads(args.threads)
    frames = load_frames(args.frames)[: args.n]
    model = load_model(args.planner).eval()
    feats = vision_features(model, frames)
    tmp = pathlib.Path("/tmp/tiny-parity")
    tmp.mkdir(exist_ok=True)
    worst_p, worst_f = 0.0, 0.0
    for fr, ft in zip(frames, feats):
        rust_feat = tmp / f"{fr['id']}_rust.safetensors"
        subprocess.run([args.dualpath, "encode", "--model", args.planner, "--image",
                        str(pathlib.Path(args.frames) / fr["image"]), "--out", str(rust_feat)], check=True,
                       stdout=subprocess.DEVNULL)
        rf = load_file(str(rust_feat))
        dfeat = max(float((rf[n].float() - ft[i]).abs().max()) for i, n in enumerate(FEATURE_NAMES))
        py_feat = tmp / f"{fr['id']}_py.safetensors"
        save_file({n: ft[i].contiguous() for i, n in enumerate(FEATURE_NAMES)}, str(py_feat))
        res = {}
        for tag, fpath in (("rust_features", rust_feat), ("py_features", py_feat)):
            o = subprocess.run([args.dualpath, "arbiter", "score", "--model", args.arbiter, "--features", str(fpath)],
                               check=True, capture_output=True, text=True).stdout
            res[tag] = json.loads(o.strip().splitlines()[-1])["p_complex"]
        d = abs(res["rust_features"] - res["py_features"])
        worst_p, worst_f = max(worst_p, d), max(worst_f, dfeat)
        log(f"parity {fr['id']}: rust Arbiter on HF features P={res['py_features']:.6f}, "
            f"on rust features P={res['rust_features']:.6f}; max|feat diff| {dfeat:.2e}")
    log(f"parity: max |dP| {worst_p:.2e}, max |feature diff| {worst_f:.2e} ({'PASS' if worst_p < 1e-4 else 'FAIL'} at 1e-4)")
    # Decoding parity: the Rust text model (dualpath forward, teacher-forced on the HF greedy
    # answer) must pick the same token at every answer position, so Rust greedy decoding
    # reproduces the HF answer.
    tok = Tokenizer.from_file(str(pathlib.Path(args.planner) / "tokenizer.json"))
    agree = total = 0
    for kind, max_new in (("fast", 24), ("slow", 400)):
        texts, _ = generate(model, tok, frames, kind, max_new, len(frames))
        for fr, t in zip(frames, texts):
            prompt = tok.encode(render(kind, fr["ego"], fr["command"], fr["n_img"])).ids
            ans = tok.encode(t).ids + [tok.token_to_id("<|im_end|>")]
            px = tmp / f"{fr['id']}_px.safetensors"
            subprocess.run([args.dualpath, "preprocess", "--image", str(pathlib.Path(args.frames) / fr["image"]),
                            "--min-pixels", str(MIN_PIXELS), "--max-pixels", str(MAX_PIXELS), "--out", str(px)],
                           check=True, capture_output=True)
            lo = tmp / f"{fr['id']}_{kind}_logits.safetensors"
            ids = prompt + ans
            subprocess.run([args.dualpath, "forward", "--model", args.planner, "--pixels", str(px),
                            "--input-ids", ",".join(map(str, ids)), "--out", str(lo)], check=True, capture_output=True)
            lg = load_file(str(lo))["logits"]
            if lg.dim() == 3:
                lg = lg[0]
            pred = lg[len(prompt) - 1 : len(ids) - 1].argmax(-1).tolist()
            ok = pred == ans
            agree += ok
            total += 1
            log(f"decode parity {fr['id']} {kind}: rust argmax == HF greedy over {len(ans)} tokens: {ok}")
    log(f"decode parity: {agree}/{total} answers reproduced token for token by the Rust text model")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("perception", "sft", "grpo"):
        p = sub.add_parser(name)
        p.add_argument("--split", required=True, help="a split folder of `dualpath annotate` (e.g. ann/train)")
        p.add_argument("--labels", required=True, help="the labels.jsonl of that annotate run")
        p.add_argument("--init", required=True, help="the model to start from (HF folder)")
        p.add_argument("--out", required=True, help="where the trained model is written (HF folder)")
        p.add_argument("--work", required=True, help="checkpoints, trainer_state.json, train.log, curves")
        p.add_argument("--config", default=str(ROOT / "configs/train.toml"))
        p.add_argument("--max-steps", type=int, required=True)
        p.add_argument("--save-steps", type=int, default=100)
        p.add_argument("--max-minutes", type=float, default=110, help="stop and save after this long (rerun resumes)")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--threads", type=int, default=2)
        p.add_argument("--learning-rate", type=float, default=None,
                       help="replaces the config's learning_rate (a wider preset takes a smaller step)")
        if name == "perception":
            p.add_argument("--val", required=True, help="the validation split folder (e.g. ann/val)")
            p.add_argument("--train-frames", choices=["complex", "all"], default="all",
                           help="train on every labelled frame (default) or on the complex ones only; "
                                "validation is always the complex frames")
            p.add_argument("--eval-every", type=int, default=500, help="report validation every N steps (0: at the end)")
            continue
        p.add_argument("--freeze-vision", action="store_true",
                       help="train the language model only, the vision tower (and so the Arbiter's "
                            "features) kept as --init has it: after the perception stage")
        if name == "grpo":
            p.add_argument("--rewards", default=None, help="a rewards config (default: the shipped configs/rewards.toml)")
            p.add_argument("--rewards-upto", choices=["base", "logic", "risk"], default="risk",
                           help="the reward ablation: R_base, + R_logic, + R_risk (default: all three)")
    c = sub.add_parser("curves")
    c.add_argument("--work", required=True)
    c.add_argument("--out", required=True)
    e = sub.add_parser("eval")
    e.add_argument("--frames", required=True)
    e.add_argument("--labels", required=True)
    e.add_argument("--planner", required=True)
    e.add_argument("--arbiter", required=True)
    e.add_argument("--dualpath", required=True, help="the dualpath CLI (scores P_complex with the Rust Arbiter)")
    e.add_argument("--out", required=True)
    e.add_argument("--max-fast", type=int, default=24)
    e.add_argument("--max-slow", type=int, default=400)
    e.add_argument("--bs", type=int, default=50)
    e.add_argument("--limit", type=int, default=0)
    e.add_argument("--tau", type=float, default=0.70)
    e.add_argument("--threads", type=int, default=2)
    q = sub.add_parser("parity")
    q.add_argument("--frames", required=True)
    q.add_argument("--planner", required=True)
    q.add_argument("--arbiter", required=True)
    q.add_argument("--dualpath", required=True)
    q.add_argument("--n", type=int, default=5)
    q.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    {"perception": cmd_perception, "sft": cmd_sft, "grpo": cmd_grpo, "curves": cmd_curves, "eval": cmd_eval, "parity": cmd_parity}[args.cmd](args)


if __name__ == "__main__":
    main()
