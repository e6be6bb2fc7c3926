#!/usr/bin/env python3
"""Numerical reference for shared/qwen3vl's model code (run by hand, not in CI).

Loads the tiny random checkpoint that the Rust side wrote
(`dualpath model init --preset tiny --out DIR`, seed 0) into Hugging Face
transformers' `Qwen3VLForConditionalGeneration` (so tensor naming and config format
are proven by transformers itself), runs the vision tower, a causal prefill and a few
greedy decode steps, and writes inputs and outputs to
shared/qwen3vl/tests/fixtures/model/tiny.safetensors.

Needs: pip install transformers==4.57.1 numpy safetensors torch
Usage:
  cargo run -p dualpath-qwen3vl --example init_checkpoint -- tiny /tmp/tiny 0
  #   (or: dualpath model init --preset tiny --out /tmp/tiny --seed 0)
  python scripts/make_model_fixtures.py --model /tmp/tiny
The Rust test regenerates the same checkpoint (seed 0) and checks it against the
per-tensor sums stored here before comparing outputs.
"""
import argparse
import json
import pathlib

import numpy as np
import torch
from safetensors.numpy import save_file
from safetensors.torch import load_file
from transformers import Qwen3VLForConditionalGeneration

OUT = pathlib.Path(__file__).resolve().parent.parent / "shared/qwen3vl/tests/fixtures/model"
GRID = (1, 4, 6)  # t, h, w in patches: 6 visual tokens, non-square so H and W differ
DECODE_STEPS = 4


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True, help="folder written by `dualpath model init --preset tiny`")
    args = ap.parse_args()
    torch.manual_seed(0)
    model_dir = pathlib.Path(args.model)
    model = Qwen3VLForConditionalGeneration.from_pretrained(
        model_dir, dtype=torch.float32, attn_implementation="eager"
    ).eval()
    cfg = json.loads((model_dir / "config.json").read_text())
    vis = cfg["vision_config"]
    n_patches = GRID[0] * GRID[1] * GRID[2]
    patch_dim = vis["in_channels"] * vis["temporal_patch_size"] * vis["patch_size"] ** 2
    # Values exactly representable in f16, so the fixture stores them at half size.
    rng = np.random.default_rng(0)
    pixels16 = rng.uniform(-1, 1, (n_patches, patch_dim)).astype(np.float16)
    pixel_values = torch.from_numpy(pixels16.astype(np.float32))
    grid = torch.tensor([GRID], dtype=torch.long)

    n_img = n_patches // vis["spatial_merge_size"] ** 2
    t = cfg["text_config"]
    vocab = t["vocab_size"]
    # A prompt: some text ids, <vision_start>, image pads, <vision_end>, more text.
    text_ids = rng.integers(260, 580, 12).tolist()  # ordinary tokens, below the special ids
    ids = text_ids[:5] + [cfg["vision_start_token_id"]] + [cfg["image_token_id"]] * n_img
    ids += [cfg["vision_end_token_id"]] + text_ids[5:]
    input_ids = torch.tensor([ids], dtype=torch.long)

    with torch.no_grad():
        embeds, deepstack = model.model.visual(pixel_values, grid_thw=grid)
        out = model(input_ids=input_ids, pixel_values=pixel_values, image_grid_thw=grid)
        prefill_logits = out.logits[0]
        model.generation_config.eos_token_id = None
        model.generation_config.pad_token_id = 0
        gen = model.generate(
            input_ids=input_ids,
            pixel_values=pixel_values,
            image_grid_thw=grid,
            max_new_tokens=DECODE_STEPS,
            do_sample=False,
            output_logits=True,
            return_dict_in_generate=True,
        )
    new_tokens = gen.sequences[0, len(ids):]
    step_logits = torch.stack([l[0] for l in gen.logits])  # step 0 = prefill's last position
    assert torch.allclose(step_logits[0], prefill_logits[-1], atol=1e-5)
    position_ids, delta = model.model.get_rope_index(input_ids, grid, None)

    # Checksums of the weights, so the Rust test knows it regenerated the same checkpoint.
    st = load_file(str(model_dir / "model.safetensors"))
    names = sorted(st)
    checksum = np.array([float(st[n].double().sum()) for n in names], dtype=np.float64)

    OUT.mkdir(parents=True, exist_ok=True)
    save_file(
        {
            "pixel_values_f16": pixels16,
            "image_grid_thw": grid.numpy(),
            "input_ids": input_ids[0].numpy(),
            "embeds": embeds.numpy(),
            **{f"deepstack_{i}": d.numpy() for i, d in enumerate(deepstack)},
            "prefill_logits": prefill_logits.numpy(),
            "decode_tokens": new_tokens.numpy(),
            "decode_logits": step_logits.numpy(),
            "position_ids": position_ids[:, 0].numpy(),
            "rope_delta": delta.reshape(-1).numpy(),
            "weight_sums": checksum,
        },
        str(OUT / "tiny.safetensors"),
    )
    (OUT / "tiny_weight_names.json").write_text(json.dumps(names) + "\n")
    print("prefill", tuple(prefill_logits.shape), "tokens", new_tokens.tolist(), "vocab", vocab)


if __name__ == "__main__":
    main()
