#!/usr/bin/env python3
r"""Trains the project's planner (Qwen3-VL, Hugging Face layout) as the paper does, with the
ecosystem's tools (torch, transformers 4.57.1, TRL 1.20), and evaluates it. Run by hand,
never in CI. docs/training.md is the guide: the recipe, every setting, the 4B variant.

  perception
          pre-trains the vision tower on the world's perception facts: per frame (zone,
          signal, lanes, the nearest critical object per region and the ego path's one's
          class, motion and certainty, the list's count and classes, and with
          --object-slots its first slots' keys) one linear head per fact on the pooled
          visual tokens; per visual token (`dualpath targets`: class, light, depth bin, ego path,
          motion) one linear head per field on every level the Arbiter and the decoder read,
          the merger's output and each DeepStack merger's. Training images are
          photometrically augmented. The planner learnt from scratch does not learn to see
          from SFT's text loss alone (docs/training.md). SFT then starts from it.
  sft     supervised fine-tuning of both modes with TRL's SFTTrainer: fast prompt ->
          action line (plain cross-entropy), slow prompt -> the S-CoT with the paper's
          segment-wise weighted cross-entropy (one weight per S-CoT line, a global lambda;
          configs/train.toml). SFTTrainer has no per-token weights, so a collator emits
          them and `SegmentWeightedSFTTrainer.compute_loss` applies them. `--own-labels`
          (`dualpath reanchor`) adds slow examples on the planner's own decoded facts,
          which weigh 0, with the logged action's rationale.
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

Preprocessing: transformers' slow Qwen2VLImageProcessor, bit-exact with the Rust preprocessor
(scripts/make_preprocess_fixtures.py), with min_pixels=16384 and max_pixels=65536 unless
--min-pixels/--max-pixels say otherwise: 640x320 -> 352x160, grid (1, 10, 22), 55 visual
tokens. Prompts (configs/prompts/*.txt, three decimals), the action line, the output parser
and the S-CoT vocabularies are the Rust runtime's own, through the `dualpath_rewards` module
(shared/scot; docs/training.md installs it), so the script keeps no copy that could drift.
Prompts are never truncated, so the image tokens stay intact. The SFT target is the answer
text then <|im_end|>, tokenized on its own as it is generated; the loss is on the answer
tokens only.
"""
import argparse
import collections
import hashlib
import io
import json
import math
import os
import pathlib
import random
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
from PIL import Image, ImageFilter
from safetensors.torch import load_file, save_file
from tokenizers import Tokenizer

try:
    from dualpath_rewards import (
        ParseError, action_line, chat_messages, make_reward_funcs, parse_output, render_prompt, vocabularies,
    )
except ImportError:
    sys.exit("train_planner.py: the dualpath_rewards module is not installed in this Python: "
             "maturin build --release --manifest-path python/Cargo.toml, then pip install the wheel "
             "(docs/training.md, Environment)")

ROOT = pathlib.Path(__file__).resolve().parent.parent
# The pixel budget of the image processor: the Rust runtime's defaults (640x320 -> 352x160).
# `--min-pixels`/`--max-pixels` of every command that preprocesses replace them (main).
DEFAULT_MIN_PIXELS, DEFAULT_MAX_PIXELS = 16384, 65536
MIN_PIXELS, MAX_PIXELS = DEFAULT_MIN_PIXELS, DEFAULT_MAX_PIXELS
FEATURE_NAMES = ["embeds", "deepstack_0", "deepstack_1", "deepstack_2"]
# The six S-CoT line keys in order, the runtime's (`dualpath_scot::parse::SLOW_KEYS`).
SLOW_KEYS = vocabularies()["slow_keys"]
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
    if "pixel_cache_gb" not in cfg["sft"]:
        sys.exit(f"{path}: [sft] lacks pixel_cache_gb (the collator's pixel cache, GiB; configs/train.toml)")
    missing = [k for k in SLOW_KEYS if k not in cfg["sft"].get("segment_weights", {})]
    if missing:
        sys.exit(f"{path}: [sft.segment_weights] lacks {', '.join(missing)}")
    return cfg


# ---------------------------------------------------------------- data


def set_pixel_budget(min_pixels, max_pixels):
    """The processor's pixel budget for this run (every preprocessing step and the saved
    preprocessor_config.json use it)."""
    global MIN_PIXELS, MAX_PIXELS
    if not 0 < min_pixels <= max_pixels:
        sys.exit(f"--min-pixels {min_pixels} and --max-pixels {max_pixels}: need 0 < min <= max")
    MIN_PIXELS, MAX_PIXELS = min_pixels, max_pixels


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


def ego_values(ego):
    """A scenes line's `ego` as the arguments `render_prompt` and `chat_messages` take."""
    return ego["speed_mps"], ego["accel_mps2"], ego["yaw_rate_rps"]


def prompt_ids(tok, kind, frame, image_tokens):
    """The token ids of a frame's `kind` prompt, rendered by the runtime's template."""
    return tok.encode(render_prompt(kind, *ego_values(frame["ego"]), frame["command"], image_tokens)).ids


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


def graft_language_model(model, init, donor):
    """Replaces `model`'s language model (embeddings, layers, norm; the head is tied) with
    `donor`'s, keeping `init`'s vision tower: a new tower under a language model already taught
    the S-CoT, so SFT teaches it only to read the new tower. The two text configs and the
    image token ids must be the same, or the weights would not mean the same tokens."""

    def read(folder, name):
        path = pathlib.Path(folder) / name
        if not path.is_file():
            sys.exit(f"sft: {path}: no such file (--init and --text-from name Hugging Face folders)")
        return json.loads(path.read_text())

    mine, theirs = read(init, "config.json"), read(donor, "config.json")
    for key in ("text_config", "image_token_id", "vision_start_token_id", "vision_end_token_id",
                "tie_word_embeddings"):
        if mine.get(key) != theirs.get(key):
            sys.exit(f"sft: --text-from {donor}: its config.json `{key}` differs from --init {init}'s; "
                     "the language model moves only between planners of the same text shape and tokens")
    if read(init, "tokenizer.json") != read(donor, "tokenizer.json"):
        sys.exit(f"sft: --text-from {donor}: its tokenizer.json differs from --init {init}'s")
    text = language_model_weights(donor)
    missing, unexpected = model.load_state_dict(text, strict=False)
    # The head is tied to the embeddings, so it may be absent from the file.
    left = [k for k in missing if not k.startswith("model.visual.") and k != "lm_head.weight"]
    if left or unexpected:
        sys.exit(f"sft: --text-from {donor}: its language model does not fit --init {init}'s "
                 f"(missing {left[:3]}, unexpected {unexpected[:3]})")
    log(f"sft: language model from {donor} ({sum(v.numel() for v in text.values())} parameters), "
        f"vision tower from {init}")


def language_model_weights(folder):
    """Every tensor of a Hugging Face folder but the vision tower's, from its one
    model.safetensors or from the shards its model.safetensors.index.json names (a released
    Qwen3-VL is sharded)."""
    folder = pathlib.Path(folder)
    single, index = folder / "model.safetensors", folder / "model.safetensors.index.json"
    if single.is_file():
        files = [single]
    elif index.is_file():
        try:
            files = sorted({folder / f for f in json.loads(index.read_text())["weight_map"].values()})
        except (ValueError, KeyError, AttributeError) as e:
            sys.exit(f"sft: {index}: not a safetensors index with a weight_map ({e})")
    else:
        sys.exit(f"sft: {folder}: neither model.safetensors nor model.safetensors.index.json")
    out = {}
    for f in files:
        if not f.is_file():
            sys.exit(f"sft: {index} names the shard {f.name}, which {folder} does not hold")
        out.update((k, v) for k, v in load_file(str(f)).items() if not k.startswith("model.visual."))
    return out


def one_cycle(opt, lr, total, warmup_fraction, what):
    """A one-cycle schedule of `total` steps warming up over `warmup_fraction` of them. Its
    warm-up and its decay each need two steps (OneCycleLR divides by a phase's steps - 1), so
    a run of fewer than four steps is refused, naming `what` sets the length."""
    if total < 4:
        sys.exit(f"{what}: {total} optimiser steps; the one-cycle schedule needs at least 4")
    warmup = min(0.5, max(warmup_fraction, 2 / total))
    return torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=total, pct_start=warmup)


def freeze_vision(model, frozen):
    """Keeps the vision tower as loaded (no gradient, so no backward through it either);
    the trainers' optimisers take only parameters that require a gradient."""
    if frozen:
        for p in model.model.visual.parameters():
            p.requires_grad_(False)
        n = sum(p.numel() for p in model.model.visual.parameters())
        log(f"vision tower frozen: {n} parameters kept as loaded")


def vision_lr_optimizer(trainer, vision_lr):
    """The trainer's own optimiser (class, betas, eps, weight-decay split), with the vision
    tower's parameters in groups of their own at `vision_lr`: the tower already reads the
    scene after the perception stage, so the text loss may only nudge it. The schedule scales
    every group by the same factor, so the ratio holds through warm-up and decay."""
    from transformers import Trainer

    model = trainer.model
    decay = set(trainer.get_decay_parameter_names(model))
    vision = {id(p) for p in model.model.visual.parameters()}
    groups = {}
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        key = (id(p) in vision, name in decay)
        groups.setdefault(key, []).append(p)
    cls, kwargs = Trainer.get_optimizer_cls_and_kwargs(trainer.args, model)
    lr = kwargs.pop("lr")
    param_groups = [
        {"params": ps, "lr": vision_lr if is_vision else lr,
         "weight_decay": trainer.args.weight_decay if decays else 0.0}
        for (is_vision, decays), ps in sorted(groups.items())
    ]
    n_vision = sum(p.numel() for (v, _), ps in groups.items() if v for p in ps)
    log(f"vision tower trainable: {n_vision} parameters at lr {vision_lr}, the rest at {lr}")
    return cls(param_groups, lr=lr, **kwargs)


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


# The S-CoT's fact lines (environment, critical_objects, lanes: the runtime's first three
# keys), which a re-anchored label keeps from the planner's own answer: never a target.
OWN_FACT_LINES = SLOW_KEYS[:3]


def planner_examples(split_dir, frames, tok, cfg_sft, n_img, own=None):
    """The SFT set as a `datasets.Dataset`: a fast example for every labelled frame and a
    slow one for every frame with an S-CoT, tokenized once, with per-token weights; the
    collator preprocesses the images when a batch is drawn. `own` (id -> label of `dualpath
    reanchor`) adds a second slow example for those frames: the planner's own fact lines,
    weighted 0 (its mistakes are not taught), then the logged action's intention, reasoning
    and action, so the action learns to follow the logged action from what the planner
    states, as it will at run time."""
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

    def add_slow(kind, scot, segment_w, frame):
        ids, ws = segment_weights(tok, scot, segment_w)
        add(kind, prompt_ids(tok, "slow", frame, n_img), ids + [im_end],
            [lam * x for x in ws] + [lam * w["action"]], frame)

    for f in frames:
        lab = f["label"]
        a = tok.encode(action_line(lab["action"]["lateral"], lab["action"]["longitudinal"])).ids + [im_end]
        add("fast", prompt_ids(tok, "fast", f, n_img), a, [1.0] * len(a), f)
        if lab.get("scot"):
            add_slow("slow", lab["scot"], w, f)
        if own and f["id"] in own:
            add_slow("own", own[f["id"]]["scot"], dict(w, **{k: 0.0 for k in OWN_FACT_LINES}), f)
    return Dataset.from_dict(rows)


class WeightedCollator:
    """Right-padded batch with `labels` (-100 outside the answer), `token_weights` and the
    preprocessed pixels of each example's image."""

    def __init__(self, pad_id, cache_gb):
        self.pad_id, self.proc = pad_id, processor()
        # Every image is drawn once per epoch per mode: keep its pixels after the first
        # time, in half precision (about 0.7 MB a frame at 55 tokens; far below the pixels'
        # own noise), up to cache_gb; images past it are preprocessed whenever drawn (30,000
        # frames would need 20 GB).
        self.pixels, self.free_bytes = {}, int(cache_gb * 2**30)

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
            pv, grid = self.pixels.get(x["image_path"]) or self.preprocess(x["image_path"])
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

    def preprocess(self, path):
        """An image's pixels, rounded to half precision as the cache holds them (so an
        image gives the same pixels cached or not), kept while the cache has room."""
        pv, grid = preprocess(self.proc, path)
        pv = pv.half()
        if pv.numel() * pv.element_size() <= self.free_bytes:
            self.pixels[path] = (pv, grid)
            self.free_bytes -= pv.numel() * pv.element_size()
        return pv, grid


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
                    "ego_path_object", "ego_path_object_class", "ego_path_object_motion",
                    "ego_path_object_certainty", "left_lane_object", "right_lane_object",
                    "critical_object_count", "critical_object_classes"]
# Counts of critical objects at or above this one share a class: few frames have more.
MANY_OBJECTS = 4
# The dense per-token fields `dualpath targets` writes; their vocabularies come from its index.json.
DENSE_FIELDS = ["class", "light", "depth", "ego_path", "motion"]
# Fields scored only on the tokens whose target is not class 0 (`none`): a light's state on the
# tokens that show a light (the class field learns where lights are), an object's motion on the
# tokens that show an object.
MASKED_FIELDS = ["light", "motion"]
# The photometric augmentation of training images: a strength and a probability each.
AUGMENT_KEYS = ["brightness", "brightness_p", "contrast", "contrast_p", "blur", "blur_p", "noise", "noise_p"]
PERCEPTION_KEYS = ["learning_rate", "warmup_fraction", "batch_size", "weight_decay", "max_grad_norm",
                   "dense_weight"] + AUGMENT_KEYS


def perception_facts(truth):
    """The perception stage's per-frame targets from one frame's truth (world.jsonl): one
    class each."""
    env, lanes, objs = truth["environment"], truth["lanes"], truth["critical_objects"]

    def nearest(region):
        # The critical-object list is ordered nearest first.
        return next((o for o in objs if o["region"] == region), None)

    ego, left, right = nearest("ego_path"), nearest("left_lane"), nearest("right_lane")
    return {
        "zone": env["zone"],
        "signal": env["signal"],
        "lane_left": lanes["left"],
        "lane_current": lanes["current"],
        "lane_right": lanes["right"],
        "any_critical_object": str(bool(objs)),
        # How far the nearest critical object is in the ego path and in each side lane:
        # what lane keeping, car following and a lane change are decided on. Of the one in
        # the ego path also what it is, how it moves and how sure its sighting is.
        "ego_path_object": ego["distance"] if ego else "none",
        "ego_path_object_class": ego["class"] if ego else "none",
        "ego_path_object_motion": ego["motion"] if ego else "none",
        "ego_path_object_certainty": ego["certainty"] if ego else "none",
        "left_lane_object": left["distance"] if left else "none",
        "right_lane_object": right["distance"] if right else "none",
        # The whole list, which the S-CoT states and the nearest-per-region facts above do
        # not cover: how many critical objects there are, and which classes (a multiset, so
        # "pedestrian+pedestrian+vehicle"; "none" for an empty list).
        "critical_object_count": str(len(objs)) if len(objs) < MANY_OBJECTS else f"{MANY_OBJECTS}+",
        "critical_object_classes": "+".join(sorted(o["class"] for o in objs)) or "none",
    }


# The whole critical-object list as fixed slots, nearest first as the list is ordered: slot
# i's five keys, each `none` past the list's end. Every slot right is the whole list right, as
# the S-CoT states it (scot.md: at most eight objects). Read by scripts/readability_ceiling.py
# --facts object-list; the perception stage trains heads on the first --object-slots of them.
OBJECT_KEYS = ["class", "region", "distance", "motion", "certainty"]
OBJECT_SLOTS = 8
OBJECT_LIST_FACTS = [f"object_{i}_{k}" for i in range(OBJECT_SLOTS) for k in OBJECT_KEYS]
# The derived fact of the slots: every one right, the list right.
WHOLE_LIST = "whole_list"


def object_list_facts(truth):
    """The slot facts of one frame's critical-object list (OBJECT_LIST_FACTS)."""
    objs = truth["critical_objects"]
    if len(objs) > OBJECT_SLOTS:
        sys.exit(f"{len(objs)} critical objects in one frame; the S-CoT states at most {OBJECT_SLOTS}")
    return {f"object_{i}_{k}": objs[i][k] if i < len(objs) else "none"
            for i in range(OBJECT_SLOTS) for k in OBJECT_KEYS}


def perception_facts_of(object_slots):
    """The perception stage's per-frame facts with --object-slots: their names
    (PERCEPTION_FACTS, then the keys of the list's first `object_slots` slots in
    OBJECT_LIST_FACTS' order) and the function that gives a frame's from its truth."""
    if not 0 <= object_slots <= OBJECT_SLOTS:
        sys.exit(f"--object-slots {object_slots}: 0 to {OBJECT_SLOTS} (the S-CoT states at most {OBJECT_SLOTS} objects)")
    names = PERCEPTION_FACTS + OBJECT_LIST_FACTS[: object_slots * len(OBJECT_KEYS)]

    def facts(truth):
        f = perception_facts(truth)
        if object_slots:
            f.update(object_list_facts(truth))
        return {k: f[k] for k in names}
    return names, facts


def majority_shares(frames, names):
    """Each named fact's commonest value's share of `frames` (each with its "facts"): the
    accuracy of always answering that value, which every reported accuracy stands beside."""
    return {k: collections.Counter(f["facts"][k] for f in frames).most_common(1)[0][1] / len(frames)
            for k in names}


def dense_targets(folder):
    """The dense per-token targets `dualpath targets` wrote to `folder` (<data>/targets/
    px<max_pixels>/): its index.json and, per frame id, a u8 [tokens, DENSE_FIELDS] tensor
    in the merged grid's row-major token order (the order of the vision tower's outputs)."""
    from safetensors import safe_open

    folder = pathlib.Path(folder)
    if not (folder / "index.json").is_file():
        sys.exit(f"{folder}: no index.json (`dualpath targets` writes <data>/targets/px<max_pixels>/)")
    index = json.loads((folder / "index.json").read_text())
    if index.get("format") != "dualpath-dense-targets" or index.get("version") != 1:
        sys.exit(f"{folder}/index.json: format {index.get('format')!r} version {index.get('version')!r}, "
                 "not dualpath-dense-targets version 1")
    fields = index["fields"]
    missing = [f for f in DENSE_FIELDS if f not in fields]
    if missing:
        sys.exit(f"{folder}/index.json: no vocabulary for {', '.join(missing)}")
    for f in MASKED_FIELDS:
        if fields[f][0] != "none":
            sys.exit(f"{folder}/index.json: class 0 of {f} is {fields[f][0]!r}, not 'none' "
                     "(its loss is on the tokens whose target is not 0)")
    n = index["tokens"]["count"]
    rows = {}
    for shard in index["shards"]:
        path = folder / shard["file"]
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            if "ids" not in meta:
                sys.exit(f"{path}: no `ids` in the safetensors metadata")
            ids = json.loads(meta["ids"])
            t = torch.stack([f.get_tensor(k) for k in DENSE_FIELDS], -1)
        shape = (shard["frames"], n, len(DENSE_FIELDS))
        if t.dtype != torch.uint8 or tuple(t.shape) != shape or len(ids) != shard["frames"]:
            sys.exit(f"{path}: {len(ids)} ids and fields of shape {list(t.shape[:2])} ({t.dtype}); "
                     f"index.json says [{shard['frames']}, {n}] u8")
        for j, k in enumerate(DENSE_FIELDS):
            top = int(t[..., j].max()) if t.numel() else 0
            if top >= len(fields[k]):
                sys.exit(f"{path}: {k} holds class {top}; its vocabulary has {len(fields[k])}")
        rows.update(zip(ids, t))
    if len(rows) != index["frames"]:
        sys.exit(f"{folder}/index.json: {index['frames']} frames, but its shards hold {len(rows)} distinct ids")
    log(f"{folder}: dense targets of {len(rows)} frames, {n} tokens; classes "
        + ", ".join(f"{k} {len(fields[k])}" for k in DENSE_FIELDS))
    return {"folder": folder, "index": index, "rows": rows}


def check_targets(targets, proc, grid, resized):
    """Refuses targets made for another pixel budget or grid than this run's processor `proc`
    gives the frames (`grid` its [t, h, w], `resized` its (width, height)), naming both values."""
    t, h, w = grid
    m = proc.merge_size
    want = {"min_pixels": MIN_PIXELS, "max_pixels": MAX_PIXELS, "patch_size": proc.patch_size, "merge_size": m,
            "grid_thw": [t, h, w], "resized": {"width": resized[0], "height": resized[1]},
            "tokens": {"rows": h // m, "cols": w // m, "count": t * h * w // (m * m)}}
    index = targets["index"]
    wrong = [f"{k} {index.get(k)} (the processor's: {v})" for k, v in want.items() if index.get(k) != v]
    if wrong:
        sys.exit(f"{targets['folder']}/index.json: {'; '.join(wrong)}, with --min-pixels {MIN_PIXELS} "
                 f"--max-pixels {MAX_PIXELS}: use the targets of this pixel budget, or this budget for those targets")


def same_data(targets, split_dir, frame):
    """Frame ids repeat across data folders, so a frame's targets are taken only where the
    targets folder's data folder (<data>/targets/px<max_pixels>) has the split's image for it:
    the same file, or one of the same size (`annotate` links or copies the images)."""
    data_image = targets["folder"].parent.parent / frame["image"]
    split_image = image_path(split_dir, frame)
    if not data_image.is_file():
        if not targets.setdefault("unplaced", False):
            targets["unplaced"] = True
            log(f"{targets['folder']}: not inside a data folder with the frames' images; "
                "the frames are matched by id alone")
        return
    if data_image.stat().st_size != split_image.stat().st_size:
        sys.exit(f"{targets['folder']}: frame {frame['id']} of {split_dir} is not the one these targets were made "
                 f"for ({split_image} and {data_image} differ): the targets of another data folder?")


def train_frames_arg(value):
    """`--train-frames`: all, complex, or a positive count (the first N labelled frames)."""
    if value in ("all", "complex") or (value.isdigit() and int(value) > 0):
        return value
    raise argparse.ArgumentTypeError(f"{value!r}: all, complex or a positive count")


def perception_frames(split_dir, labels_path, complex_only, targets, keep_images, limit=None,
                      facts=perception_facts):
    """A split's labelled frames (or its complex ones only) as dicts: id, facts (`facts` of
    the frame's truth: perception_facts, or object_list_facts for the readability ceiling),
    dense (the frame's row of `targets`), grid and either `image`, the image at the
    processor's size (uint8; `keep_images`, the training frames: augmented and preprocessed
    at every draw), or `pixels`, its preprocessed pixels (half precision, the validation
    frames). `targets` None: no dense row (scripts/readability_ceiling.py); `limit`: the
    first `limit` such frames only."""
    from transformers.models.qwen2_vl.image_processing_qwen2_vl import smart_resize

    split_dir = pathlib.Path(split_dir)
    world = {w["id"]: w for w in read_jsonl(split_dir / "world.jsonl")}
    proc = processor()
    out, checked = [], set()
    for frame in split_frames(split_dir, labels_path):
        if limit is not None and len(out) >= limit:
            break
        if complex_only and not frame["label"].get("scot"):
            continue
        if frame["id"] not in world:
            sys.exit(f"{split_dir / 'world.jsonl'}: no truth for frame {frame['id']}")
        if targets is not None and frame["id"] not in targets["rows"]:
            sys.exit(f"{targets['folder']}: no dense targets for frame {frame['id']} of {split_dir} "
                     "(the targets of another data folder? --targets and --val-targets name each split's)")
        if targets is not None:
            same_data(targets, split_dir, frame)
        encoded = image_path(split_dir, frame).read_bytes()
        img = Image.open(io.BytesIO(encoded)).convert("RGB")
        # A frame is its image and its world record (scene, rollout, truth) whatever its id:
        # two scenes may render the same image (an empty road), two annotate runs of one data
        # folder give one frame two split folders.
        record = world[frame["id"]]
        record_json = json.dumps({k: v for k, v in record.items() if k != "id"}, sort_keys=True)
        d = {"id": frame["id"], "facts": facts(record["truth"]),
             "frame_digest": hashlib.sha256(encoded + record_json.encode()).hexdigest()}
        if targets is not None:
            d["dense"] = targets["rows"][frame["id"]]
        h, w = smart_resize(img.height, img.width, factor=proc.patch_size * proc.merge_size,
                            min_pixels=MIN_PIXELS, max_pixels=MAX_PIXELS)
        if keep_images:
            # The processor's own resize (bicubic) done once: augmenting and preprocessing the
            # resized image later is the processor's output on the full one, as checked here.
            small = img.resize((w, h), resample=Image.BICUBIC)
            pv, d["grid"] = pixels(proc, [small])
            if not out and not torch.equal(pv, pixels(proc, [img])[0]):
                sys.exit(f"perception: the processor's output on {frame['id']} resized beforehand differs "
                         "from its output on the full image; the training images cannot be kept resized")
            d["image"] = np.asarray(small)
        else:
            pv, d["grid"] = pixels(proc, [img])
            d["pixels"] = pv.half()
        if targets is not None and tuple(d["grid"][0].tolist()) not in checked:
            check_targets(targets, proc, d["grid"][0].tolist(), (w, h))
            checked.add(tuple(d["grid"][0].tolist()))
        out.append(d)
    return out


def refuse_shared_frames(train, val, train_dir, val_dir):
    """Exit when a validation frame is also a training frame: the same image and world record
    (the frames of `perception_frames`). The splits of one annotate run never share a frame,
    but --split and --val may come from two runs over one data folder."""
    trained = {f["frame_digest"]: f["id"] for f in train}
    shared = [(f["id"], trained[f["frame_digest"]]) for f in val if f["frame_digest"] in trained]
    if shared:
        sys.exit(f"{val_dir}: {len(shared)} validation frames are also training frames of {train_dir} "
                 f"(the same image and world record; first {shared[0][0]}, trained as {shared[0][1]}); "
                 "validate on frames the run does not train on")


def pixels(proc, images):
    """The processor's pixel values (f32) and grids of PIL images."""
    r = proc(images=images, return_tensors="np")
    return (torch.from_numpy(r["pixel_values"].astype(np.float32)),
            torch.from_numpy(r["image_grid_thw"].astype(np.int64)))


def augment(image, cfg, rng):
    """Photometric augmentation of one training image (uint8 HxWx3 at the processor's size),
    each step drawn with its probability: brightness (a factor in 1 +- brightness), contrast
    (the deviation from the image's mean scaled by a factor in 1 +- contrast), Gaussian blur
    (radius up to `blur` pixels) and Gaussian noise (standard deviation up to `noise` of 255).
    No geometric change: the dense targets and the lanes' sides stay where they are."""
    x = image.astype(np.float32)
    if rng.random() < cfg["brightness_p"]:
        x *= rng.uniform(1 - cfg["brightness"], 1 + cfg["brightness"])
    if rng.random() < cfg["contrast_p"]:
        m = x.mean()
        x = (x - m) * rng.uniform(1 - cfg["contrast"], 1 + cfg["contrast"]) + m
    if rng.random() < cfg["blur_p"]:
        blurred = Image.fromarray(np.rint(np.clip(x, 0, 255)).astype(np.uint8))
        x = np.asarray(blurred.filter(ImageFilter.GaussianBlur(rng.uniform(0, cfg["blur"]))), dtype=np.float32)
    if rng.random() < cfg["noise_p"]:
        x += rng.standard_normal(x.shape, dtype=np.float32) * np.float32(rng.uniform(0, cfg["noise"]))
    return Image.fromarray(np.rint(np.clip(x, 0, 255)).astype(np.uint8))


def plot_perception(history, png, levels, majority):
    """perception_curves.png: the losses, the facts' mean validation accuracy and, one panel
    per dense field, each level's validation token accuracy beside the majority class."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("loss", ["loss", "frame_loss", "dense_loss"], None),
              ("val facts\nmean accuracy", ["val_mean_accuracy"], None)]
    panels += [(f"val {f}\ntoken accuracy", [f"val_dense/{lvl}/{f}" for lvl in levels], majority[f])
               for f in DENSE_FIELDS]
    fig, axes = plt.subplots(len(panels), 1, figsize=(7, 1.9 * len(panels)), squeeze=False, sharex=True)
    for ax, (name, keys, major) in zip(axes[:, 0], panels):
        for k in keys:
            pts = [(h["step"], h[k]) for h in history if k in h]
            if pts:
                ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="." if len(pts) < 30 else None,
                        label=k.split("/")[1] if k.startswith("val_dense/") else k)
        if major is not None:
            ax.axhline(major, color="grey", linestyle="--", linewidth=1, label="majority")
        ax.set_ylabel(name, fontsize=8)
        ax.grid(alpha=0.3)
        if len(keys) > 1 or major is not None:
            ax.legend(fontsize=6, ncol=5, loc="best")
    axes[-1, 0].set_xlabel("step")
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)
    log(f"curves: losses, val fact and dense accuracies -> {png}")


def loss_weights(config, cfg, table, names, what):
    """[perception.<table>]: one weight >= 0 per name of `names` (a `what`), 1 where left out;
    an unknown name or a bad weight is refused with the config's path."""
    given = cfg.get(table, {})
    unknown = [k for k in given if k not in names]
    bad = [k for k, v in given.items() if not isinstance(v, (int, float)) or isinstance(v, bool) or v < 0]
    if unknown or bad:
        sys.exit(f"{config}: [perception.{table}] " + "; ".join(
            [f"{k} is not a {what} ({', '.join(names)})" for k in unknown]
            + [f"{k} = {given[k]!r} is not a weight >= 0" for k in bad]))
    return {k: float(given.get(k, 1.0)) for k in names}


def other_run_key(state, identity, keys):
    """The first of `keys` on which a saved perception state differs from this run's
    `identity` (vocabularies, levels, pixel budget, loss weights), or None."""
    return next((k for k in keys if state.get(k) != identity[k]), None)


def cmd_perception(args):
    """Pre-trains the vision tower on the world's perception facts: per frame, one linear
    head per fact on the mean- and max-pooled merged tokens; per token, one linear head per
    dense field on each level the Arbiter and the decoder read (the merger's output and each
    DeepStack merger's). The loss is the facts' cross-entropies, each times its
    [perception.fact_weights] weight, plus dense_weight times the dense ones. The heads are
    dropped afterwards; --out is the init with its trained tower. --object-slots N adds a
    head per key of the critical-object list's first N slots (class, region, distance,
    motion, certainty, nearest first: the list as the S-CoT states it); --heads-only-steps
    trains the heads alone first, the tower frozen, so heads that start at random do not
    push a trained tower towards noise while they learn."""
    from tqdm import tqdm

    work, cfg = open_run(args, "perception")
    if args.heads_from and not pathlib.Path(args.heads_from).is_file():
        sys.exit(f"--heads-from {args.heads_from}: no such perception state")
    missing = [k for k in PERCEPTION_KEYS if k not in cfg]
    if missing:
        sys.exit(f"{args.config}: [perception] lacks {', '.join(missing)}")
    field_weights = loss_weights(args.config, cfg, "field_weights", DENSE_FIELDS, "dense field")
    fact_names, facts_of = perception_facts_of(args.object_slots)
    fact_weights = loss_weights(args.config, cfg, "fact_weights", fact_names, "perception fact")
    if not 0 <= args.heads_only_steps < args.max_steps:
        sys.exit(f"--heads-only-steps {args.heads_only_steps}: at least 0 and below --max-steps ({args.max_steps})")
    torch.manual_seed(args.seed)
    rng = random.Random(args.seed)
    aug_rng = np.random.default_rng(args.seed)
    targets = dense_targets(args.targets)
    val_targets = targets
    if args.val_targets and pathlib.Path(args.val_targets).resolve() != pathlib.Path(args.targets).resolve():
        val_targets = dense_targets(args.val_targets)
    fields = targets["index"]["fields"]
    if val_targets["index"]["fields"] != fields:
        sys.exit(f"perception: the vocabularies of {args.targets} ({fields}) and {args.val_targets} "
                 f"({val_targets['index']['fields']}) differ")
    train = perception_frames(args.split, args.labels, args.train_frames == "complex", targets, keep_images=True,
                              limit=int(args.train_frames) if args.train_frames.isdigit() else None, facts=facts_of)
    val = perception_frames(args.val, args.labels, True, val_targets, keep_images=False, facts=facts_of)
    if not train or not val:
        sys.exit(f"perception: no frames to train on ({len(train)} in {args.split}) or to validate "
                 f"on ({len(val)} complex in {args.val})")
    refuse_shared_frames(train, val, args.split, args.val)
    n_tok = int(train[0]["grid"].prod()) // 4
    log(f"perception: {len(train)} train frames ({args.train_frames}), {len(val)} complex val frames, "
        f"{n_tok} visual tokens (pixels {MIN_PIXELS}..{MAX_PIXELS}), config {cfg}")
    classes = {k: sorted({f["facts"][k] for f in train + val}) for k in fact_names}
    model = load_model(args.init)
    visual = model.model.visual.train()
    width = model.config.vision_config.out_hidden_size
    levels = ["embeds"] + [f"deepstack_{i}" for i in range(len(visual.deepstack_merger_list))]
    heads = torch.nn.ModuleDict({k: torch.nn.Linear(2 * width, len(v)) for k, v in classes.items()})
    dense_heads = torch.nn.ModuleDict({
        lvl: torch.nn.ModuleDict({f: torch.nn.Linear(width, len(fields[f])) for f in DENSE_FIELDS})
        for lvl in levels})
    params = list(visual.parameters()) + list(heads.parameters()) + list(dense_heads.parameters())
    opt = torch.optim.AdamW(params, lr=cfg["learning_rate"], weight_decay=cfg["weight_decay"])
    sched = one_cycle(opt, cfg["learning_rate"], args.max_steps, cfg["warmup_fraction"], "--max-steps")
    proc = processor()

    def forward(pv, grid, n, tower_learns=True):
        """Fact logits per fact, dense logits per level and field ([n * tokens, classes])."""
        with torch.set_grad_enabled(tower_learns and torch.is_grad_enabled()):
            emb, deepstack = visual(pv, grid_thw=grid)
        e = emb.view(n, -1, emb.shape[-1])
        pooled = torch.cat([e.mean(1), e.max(1).values], -1)
        facts = {k: h(pooled) for k, h in heads.items()}
        dense = {lvl: {f: dense_heads[lvl][f](x) for f in DENSE_FIELDS} for lvl, x in zip(levels, [emb, *deepstack])}
        return facts, dense

    def fact_target(batch, k):
        return torch.tensor([classes[k].index(b["facts"][k]) for b in batch])

    def dense_target(batch):
        """[frames * tokens, fields], in the order of the tower's outputs."""
        return torch.stack([b["dense"] for b in batch]).flatten(0, 1).long()

    def scored(field, t):
        """The tokens a field is scored on: every token, or those with a target for the masked ones."""
        return t != 0 if field in MASKED_FIELDS else torch.ones_like(t, dtype=torch.bool)

    def losses(batch, pv, grid, tower_learns):
        facts, dense = forward(pv, grid, len(batch), tower_learns)
        frame = sum(fact_weights[k] * F.cross_entropy(facts[k], fact_target(batch, k))
                    for k in fact_names if fact_weights[k])
        tgt = dense_target(batch)
        terms = []
        for j, f in enumerate(DENSE_FIELDS):
            m = scored(f, tgt[:, j])
            if m.any() and field_weights[f]:
                terms += [field_weights[f] * F.cross_entropy(dense[lvl][f][m], tgt[m, j]) for lvl in levels]
        return frame, sum(terms) / len(levels)

    def evaluate():
        visual.eval()
        hits = {k: 0 for k in fact_names}
        dense_hits = {(lvl, f): 0 for lvl in levels for f in DENSE_FIELDS}
        with torch.no_grad():
            for i in range(0, len(val), cfg["batch_size"]):
                b = val[i : i + cfg["batch_size"]]
                pv, grid = torch.cat([x["pixels"].float() for x in b]), torch.cat([x["grid"] for x in b])
                facts, dense = forward(pv, grid, len(b))
                for k in fact_names:
                    hits[k] += int((facts[k].argmax(-1) == fact_target(b, k)).sum())
                tgt = dense_target(b)
                for j, f in enumerate(DENSE_FIELDS):
                    m = scored(f, tgt[:, j])
                    for lvl in levels:
                        dense_hits[lvl, f] += int((dense[lvl][f].argmax(-1)[m] == tgt[m, j]).sum())
        visual.train()
        acc = {k: hits[k] / len(val) for k in fact_names}
        dense_acc = {lvl: {f: dense_hits[lvl, f] / dense_tokens[f] if dense_tokens[f] else None
                           for f in DENSE_FIELDS} for lvl in levels}
        return acc, dense_acc

    # The validation tokens each dense field is scored on, and its majority class's share.
    vt = dense_target(val)
    dense_tokens, dense_majority = {}, {}
    for j, f in enumerate(DENSE_FIELDS):
        t = vt[scored(f, vt[:, j]), j]
        dense_tokens[f] = len(t)
        dense_majority[f] = int(torch.bincount(t).max()) / len(t) if len(t) else None

    def record_eval(acc, dense_acc):
        h = {"step": step, "val_mean_accuracy": sum(acc.values()) / len(acc)}
        h.update({f"val_dense/{lvl}/{f}": v for lvl in levels for f, v in dense_acc[lvl].items() if v is not None})
        # A rerun of a finished run evaluates its last step again: replace, do not repeat it.
        history[:] = [x for x in history if not (x["step"] == step and "val_mean_accuracy" in x)] + [h]
        log(f"perception: step {step} val " + " ".join(f"{k} {100 * v:.1f}" for k, v in acc.items()))
        log(f"perception: step {step} val dense (token accuracy) " + "; ".join(
            f"{lvl} " + " ".join(f"{f} {'-' if v is None else f'{100 * v:.1f}'}" for f, v in dense_acc[lvl].items())
            for lvl in levels))

    # Resumable: the whole training state (tower, both kinds of heads, optimiser, schedule,
    # sampler, augmentation) in one file, replaced atomically, so an interrupted run continues
    # where it stopped.
    state_path = work / "perception_state.pt"
    step, history = 0, []
    recent = []  # the losses since the last logged step, whose mean is logged
    identity = {"classes": classes, "fields": fields, "levels": levels, "pixels": [MIN_PIXELS, MAX_PIXELS],
                "field_weights": field_weights, "fact_weights": fact_weights,
                "heads_only_steps": args.heads_only_steps}
    if state_path.is_file():
        st = torch.load(state_path, weights_only=False)
        if "dense_heads" not in st:
            sys.exit(f"{state_path}: a perception state without per-token heads (written before the dense "
                     "targets); it cannot be resumed with them: use another --work, or delete it to start over")
        if st["max_steps"] != args.max_steps:
            sys.exit(f"{state_path}: a run to step {st['max_steps']}, not {args.max_steps}; use another --work")
        # A state written before the per-field weights weighted every field 1.
        st.setdefault("field_weights", dict.fromkeys(DENSE_FIELDS, 1.0))
        st.setdefault("fact_weights", dict.fromkeys(PERCEPTION_FACTS, 1.0))
        st.setdefault("heads_only_steps", 0)
        k = other_run_key(st, identity, identity)
        if k:
            sys.exit(f"{state_path}: a run with {k} {st.get(k)}, this one has {identity[k]}; use another --work")
        visual.load_state_dict(st["visual"])
        heads.load_state_dict(st["heads"])
        dense_heads.load_state_dict(st["dense_heads"])
        opt.load_state_dict(st["opt"])
        sched.load_state_dict(st["sched"])
        rng.setstate(st["rng"])
        aug_rng.bit_generator.state = st["aug_rng"]
        torch.set_rng_state(st["torch_rng"])
        step, history, recent = st["step"], st["history"], st["recent"]
        log(f"perception: resuming {state_path} at step {step}")
    elif args.heads_from:
        # A continued run starts its heads where an earlier run left them: random heads
        # would push an already trained tower towards noise while they learn.
        st = torch.load(args.heads_from, weights_only=False)
        if "dense_heads" not in st:
            sys.exit(f"{args.heads_from}: a perception state without per-token heads; nothing to start from")
        # The heads' shapes follow these; the weights are this run's to choose. A fact the
        # state has no head for (one added since it was written) starts at random.
        k = other_run_key(st, identity, ("fields", "levels", "pixels"))
        if k:
            sys.exit(f"{args.heads_from}: heads for {k} {st.get(k)}, this run has {identity[k]}")
        shared = [f for f in fact_names if f in st["classes"]]
        other = [f for f in shared if st["classes"][f] != classes[f]]
        if other:
            sys.exit(f"{args.heads_from}: heads for the classes " + "; ".join(
                f"{f} {st['classes'][f]}, this run has {classes[f]}" for f in other))
        heads.load_state_dict({n: v for n, v in st["heads"].items() if n.split(".")[0] in shared}, strict=False)
        dense_heads.load_state_dict(st["dense_heads"])
        fresh = [f for f in fact_names if f not in shared]
        log(f"perception: heads from {args.heads_from} (its step {st['step']}), the tower from {args.init}"
            + (f"; new heads, at random, for {', '.join(fresh)}" if fresh else ""))

    def save_state():
        tmp = state_path.with_suffix(".tmp")
        torch.save({"max_steps": args.max_steps, "step": step, "visual": visual.state_dict(),
                    "heads": heads.state_dict(), "dense_heads": dense_heads.state_dict(), "opt": opt.state_dict(),
                    "sched": sched.state_dict(), "rng": rng.getstate(), "aug_rng": aug_rng.bit_generator.state,
                    "torch_rng": torch.get_rng_state(), "history": history, "recent": recent, **identity}, tmp)
        tmp.replace(state_path)
        (work / "trainer_state.json").write_text(json.dumps({"log_history": history}) + "\n")

    t0 = t_win = time.time()
    n_win = 0  # the steps this process timed since t_win
    bar = tqdm(total=args.max_steps, initial=step, desc="perception")
    while step < args.max_steps:
        batch = rng.sample(train, min(cfg["batch_size"], len(train)))
        # Augmented afresh at every draw: only the resized image is kept between steps.
        tower_learns = step >= args.heads_only_steps
        frame_loss, dense_loss = losses(batch, *pixels(proc, [augment(b["image"], cfg, aug_rng) for b in batch]),
                                        tower_learns)
        loss = frame_loss + cfg["dense_weight"] * dense_loss
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg["max_grad_norm"])
        opt.step()
        sched.step()
        step += 1
        bar.update(1)
        recent.append((loss.item(), frame_loss.item(), dense_loss.item()))
        n_win += 1
        if step % 10 == 0 or step == 1:
            mean = [sum(r[i] for r in recent) / len(recent) for i in range(3)]
            history.append({"step": step, "loss": round(mean[0], 4), "frame_loss": round(mean[1], 4),
                            "dense_loss": round(mean[2], 4), "s_per_step": round((time.time() - t_win) / n_win, 3)})
            bar.set_postfix(loss=f"{mean[0]:.3f}", frame=f"{mean[1]:.3f}", dense=f"{mean[2]:.3f}")
            recent, t_win, n_win = [], time.time(), 0
        if args.eval_every and step % args.eval_every == 0 and step < args.max_steps:
            record_eval(*evaluate())
            t_win, n_win = time.time(), 0  # s_per_step counts training steps only
        if step % args.save_steps == 0 or step == args.max_steps:
            save_state()
        if args.max_minutes and time.time() - t0 > args.max_minutes * 60 and step < args.max_steps:
            save_state()
            log(f"wall clock: {args.max_minutes} min reached at step {step}; saved, rerun to resume")
            return
    bar.close()

    acc, dense_acc = evaluate()
    record_eval(acc, dense_acc)
    save_state()
    report = {"init": args.init, "steps": step, "train_frames": len(train), "val_frames": len(val),
              "targets": str(args.targets), "val_targets": str(val_targets["folder"]),
              "min_pixels": MIN_PIXELS, "max_pixels": MAX_PIXELS, "grid_thw": train[0]["grid"][0].tolist(),
              "dense_weight": cfg["dense_weight"], "facts": {}, "dense": {}}
    print("| fact | val accuracy | majority class |\n|---|---|---|")
    majority = majority_shares(val, fact_names)
    for k in fact_names:
        report["facts"][k] = {"accuracy": acc[k], "majority": majority[k]}
        print(f"| {k} | {100 * acc[k]:.1f} | {100 * majority[k]:.1f} |")
    pct = lambda v: "-" if v is None else f"{100 * v:.1f}"
    print("\n| val token accuracy | " + " | ".join(DENSE_FIELDS) + " |\n|---|" + "---|" * len(DENSE_FIELDS))
    for lvl in levels:
        print(f"| {lvl} | " + " | ".join(pct(dense_acc[lvl][f]) for f in DENSE_FIELDS) + " |")
    print("| majority class | " + " | ".join(pct(dense_majority[f]) for f in DENSE_FIELDS) + " |")
    print("| scored tokens | " + " | ".join(str(dense_tokens[f]) for f in DENSE_FIELDS) + " |")
    for f in DENSE_FIELDS:
        report["dense"][f] = {"tokens": dense_tokens[f], "majority": dense_majority[f],
                              "accuracy": {lvl: dense_acc[lvl][f] for lvl in levels}}
    (work / "perception_report.json").write_text(json.dumps(report, indent=2) + "\n")
    save_planner(model, args.init, args.out)
    log(f"perception: step {step} of {args.max_steps} -> {args.out} (report: {work / 'perception_report.json'})")
    plot_perception(history, work / "perception_curves.png", levels, dense_majority)


# ---------------------------------------------------------------- sft


def cmd_sft(args):
    from transformers import PreTrainedTokenizerFast
    from trl import SFTConfig, SFTTrainer

    if args.vision_learning_rate is not None and args.freeze_vision:
        sys.exit("sft: --vision-learning-rate trains the vision tower, --freeze-vision keeps it; give one")
    work, cfg = open_run(args, "sft")
    tok = Tokenizer.from_file(str(pathlib.Path(args.init) / "tokenizer.json"))
    frames = split_frames(args.split, args.labels)
    n_img = int(preprocess(processor(), image_path(args.split, frames[0]))[1].prod()) // 4
    own = None
    if args.own_labels:
        own = {l["id"]: l for l in read_jsonl(args.own_labels)}
        logged = {f["id"]: f["label"]["action"] for f in frames}
        for i, l in own.items():
            if i in logged and l["action"] != logged[i]:
                sys.exit(f"sft: {args.own_labels}: {i} states another action than {args.labels}; "
                         "re-anchored labels keep the logged action")
        log(f"sft: {args.own_labels}: {len(own)} re-anchored labels, {sum(i in logged for i in own)} "
            f"of them on frames of {args.split}")
    data = planner_examples(args.split, frames, tok, cfg, n_img, own)
    n_slow = sum(1 for k in data["kind"] if k == "slow")
    n_own = sum(1 for k in data["kind"] if k == "own")
    log(f"sft: {len(data)} examples ({len(frames)} fast, {n_slow} slow, {n_own} re-anchored on the "
        f"planner's own facts), {n_img} image tokens, config {cfg}")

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

        def create_optimizer(self):
            if args.vision_learning_rate is None or self.optimizer is not None:
                return super().create_optimizer()
            self.optimizer = vision_lr_optimizer(self, args.vision_learning_rate)
            return self.optimizer

    model = load_model(args.init, device_args(cfg)["bf16"]).train()
    if args.text_from:
        graft_language_model(model, args.init, args.text_from)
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
        data_collator=WeightedCollator(tok.token_to_id("<|endoftext|>"), cfg["pixel_cache_gb"]),
        processing_class=hf_tok,
        callbacks=[WallClock(args.max_minutes)],
    )
    train_resumable(trainer, "sft", args, work, ["loss"])


# ---------------------------------------------------------------- grpo


def conversation(kind, frame, image):
    """A frame's prompt as chat messages for TRL, rendered by the runtime's template
    (`chat_messages`); `check_prompt` proves the checkpoint's chat template renders them
    token for token as the runtime's prompt."""
    return chat_messages(kind, *ego_values(frame["ego"]), frame["command"], image=image)


def check_prompt(proc, tok, frame, split_dir, n_img):
    img = Image.open(image_path(split_dir, frame))
    ids = proc.apply_chat_template(
        conversation=[conversation("slow", frame, img)],
        add_generation_prompt=True, tokenize=True, return_dict=True, return_tensors=None,
    )["input_ids"][0]
    want = prompt_ids(tok, "slow", frame, n_img)
    if list(ids) != want:
        sys.exit("grpo: the chat template does not render configs/prompts/slow.txt as the runtime does "
                 f"({len(ids)} vs {len(want)} tokens); fix chat_template.jinja or the prompt")


def cmd_grpo(args):
    from datasets import Dataset, Image as HFImage
    from transformers import AutoProcessor
    from trl import GRPOConfig, GRPOTrainer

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
        rows["prompt"].append(conversation("slow", f, str(image_path(args.split, f))))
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
        prompts = [prompt_ids(tok, kind, f, f["n_img"]) for f in chunk]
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


def parsed(text):
    """An answer as the runtime reads it (`parse_output`), or None when it is neither form."""
    try:
        return parse_output(text)
    except ParseError:
        return None


def predicted_action(output):
    """The (lateral, longitudinal) of a parsed answer of either form, as `dualpath eval`
    scores it: an answer that does not parse whole has none."""
    return (output["action"]["lateral"], output["action"]["longitudinal"]) if output else None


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
    # Parse rates: answers that parse whole as the form their decoder is asked for.
    fo, so = [parsed(t) for t in fast], [parsed(t) for t in slow]
    res["fast_parse_rate"] = sum(1 for o in fo if o and o["form"] == "fast") / len(frames)
    res["slow_parse_rate"] = sum(1 for o in so if o and o["form"] == "slow") / len(frames)
    fa, sa = [predicted_action(o) for o in fo], [predicted_action(o) for o in so]
    lab = [f["label"] for f in frames]
    ref = [(l["action"]["lateral"], l["action"]["longitudinal"]) for l in lab]
    res["fast_action_acc"] = sum(1 for a, r in zip(fa, ref) if a == r) / len(frames)
    res["slow_action_acc"] = sum(1 for a, r in zip(sa, ref) if a == r) / len(frames)
    cx = [i for i, l in enumerate(lab) if l["complex"]]
    res["slow_action_acc_complex"] = sum(1 for i in cx if sa[i] == ref[i]) / max(1, len(cx))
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
            prompt = prompt_ids(tok, kind, fr, fr["n_img"])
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


def add_pixel_args(p):
    p.add_argument("--min-pixels", type=int, default=DEFAULT_MIN_PIXELS,
                   help=f"the image processor's min_pixels (default {DEFAULT_MIN_PIXELS})")
    p.add_argument("--max-pixels", type=int, default=DEFAULT_MAX_PIXELS,
                   help=f"the image processor's max_pixels (default {DEFAULT_MAX_PIXELS}: 640x320 -> 352x160)")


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
        add_pixel_args(p)
        if name == "perception":
            p.add_argument("--val", required=True, help="the validation split folder (e.g. ann/val)")
            p.add_argument("--targets", required=True,
                           help="the dense per-token targets of the data folder --split was annotated from "
                                "(`dualpath targets`: <data>/targets/px<max_pixels>), found by frame id")
            p.add_argument("--val-targets", default=None,
                           help="those of --val's data folder, where it is another one (default: --targets)")
            p.add_argument("--train-frames", type=train_frames_arg, default="all",
                           help="train on every labelled frame (default), on the complex ones only, or on "
                                "the first N labelled frames (a learning curve's subsets); validation is "
                                "always the complex frames")
            p.add_argument("--eval-every", type=int, default=500, help="report validation every N steps (0: at the end)")
            p.add_argument("--object-slots", type=int, default=0,
                           help=f"per-frame heads on the critical-object list's first N slots too "
                                f"(0 to {OBJECT_SLOTS}; five keys a slot; default 0)")
            p.add_argument("--heads-only-steps", type=int, default=0,
                           help="train the heads alone for the first N steps, the tower frozen (default 0)")
            p.add_argument("--heads-from", default=None,
                           help="an earlier run's perception_state.pt: its fact and dense heads start this "
                                "run (continuing a tower that --init already holds)")
            continue
        if name == "sft":
            p.add_argument("--own-labels", default=None,
                           help="`dualpath reanchor` labels: a second slow example per frame on the "
                                "planner's own facts (weighted 0) with the logged action's rationale")
        p.add_argument("--freeze-vision", action="store_true",
                       help="train the language model only, the vision tower (and so the Arbiter's "
                            "features) kept as --init has it: after the perception stage")
        if name == "sft":
            p.add_argument("--vision-learning-rate", type=float, default=None,
                           help="train the vision tower too, at this learning rate (the rest at "
                                "--learning-rate): after the perception stage, a small one")
            p.add_argument("--text-from", default=None,
                           help="start the language model from this planner (same text config and "
                                "tokens) and the vision tower from --init: a new tower under a "
                                "language model that already writes the S-CoT")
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
    add_pixel_args(e)
    add_pixel_args(q)
    args = ap.parse_args()
    if hasattr(args, "min_pixels"):
        set_pixel_budget(args.min_pixels, args.max_pixels)
    {"perception": cmd_perception, "sft": cmd_sft, "grpo": cmd_grpo, "curves": cmd_curves, "eval": cmd_eval, "parity": cmd_parity}[args.cmd](args)


if __name__ == "__main__":
    main()
