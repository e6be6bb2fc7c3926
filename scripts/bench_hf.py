#!/usr/bin/env python3
"""Hugging Face side of `cargo bench --bench qwen3vl` (also runnable by hand).

Loads a Qwen3-VL folder with `Qwen3VLForConditionalGeneration` (f32, CPU, eager
attention as the Rust side computes it; `--attn sdpa` to compare), reads the inputs
the Rust bench wrote (pixel_values, image_grid_thw, input_ids), and prints JSON:
encoder ms per image, prefill ms and tokens/s, greedy decode tokens/s with the KV
cache. Median of --iters runs after --warmup untimed ones (the Rust side uses the same
counts), with torch.set_num_threads(--threads).
"""
import argparse
import json
import statistics
import time

import torch
from safetensors.torch import load_file
from transformers import Qwen3VLForConditionalGeneration


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--inputs", required=True)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--decode-tokens", type=int, default=16)
    ap.add_argument("--attn", default="eager")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    model = Qwen3VLForConditionalGeneration.from_pretrained(
        a.model, dtype=torch.float32, attn_implementation=a.attn
    ).eval()
    inp = load_file(a.inputs)
    pv, grid = inp["pixel_values"], inp["image_grid_thw"]
    ids = inp["input_ids"].long()[None]
    n = ids.shape[1]

    lm = model.model.language_model
    image_mask = ids == model.config.image_token_id

    def run():
        # Encoder: the vision tower alone (the pipeline's encoder stage).
        t0 = time.perf_counter()
        embeds, deepstack = model.model.visual(pv, grid_thw=grid)
        t1 = time.perf_counter()
        # Prefill from the encoder's output (the decoder stage): embed, scatter the
        # visual rows, rope index, layers with DeepStack, last-position logits.
        x = lm.embed_tokens(ids)
        x = x.masked_scatter(image_mask[..., None].expand_as(x), embeds)
        pos, delta = model.model.get_rope_index(ids, grid, None)
        out = lm(inputs_embeds=x, position_ids=pos, use_cache=True,
                 visual_pos_masks=image_mask, deepstack_visual_embeds=deepstack)
        logits = model.lm_head(out.last_hidden_state[:, -1:])
        t2 = time.perf_counter()
        model.model.rope_deltas = delta
        past, tok = out.past_key_values, logits[:, -1].argmax(-1, keepdim=True)
        for i in range(a.decode_tokens):
            out = model(input_ids=tok, past_key_values=past, use_cache=True,
                        cache_position=torch.tensor([n + i]))
            past, tok = out.past_key_values, out.logits[:, -1].argmax(-1, keepdim=True)
        t3 = time.perf_counter()
        return t1 - t0, t2 - t1, t3 - t2

    with torch.inference_mode():
        for _ in range(max(a.warmup, 1)):
            run()
        runs = [run() for _ in range(a.iters)]
    enc, pre, dec = (statistics.median(r[k] for r in runs) for k in range(3))
    print(json.dumps({
        "encoder_ms": enc * 1e3, "prefill_ms": pre * 1e3, "prefill_tps": n / pre,
        "decode_tps": a.decode_tokens / dec, "threads": a.threads, "attn": a.attn,
        "encoder_min_ms": min(r[0] for r in runs) * 1e3,
        "prefill_min_ms": min(r[1] for r in runs) * 1e3,
        "torch": torch.__version__,
    }))


if __name__ == "__main__":
    main()
