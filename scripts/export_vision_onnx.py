#!/usr/bin/env python3
"""Export a Qwen3-VL checkpoint's vision tower to the ONNX contract of docs/onnx-encoder.md.

Run by hand with torch and transformers installed (e.g. the project's .venv):

    .venv/bin/python scripts/export_vision_onnx.py --model CKPT_DIR --out vision.onnx [--check]

Contract: inputs `pixel_values` f32 [num_patches, 3*2*16*16] (Qwen3-VL processor layout,
merge-block order) and `image_grid_thw` i64 [1, 3]; outputs `embeds`, `deepstack_0`,
`deepstack_1`, `deepstack_2` f32 [num_patches/4, out_hidden_size]; the patch axis is dynamic.

transformers' Qwen3VLVisionModel builds its position tables (interpolated learned position
embedding, 2-D rotary angles, per-frame attention blocks) with Python loops over
`grid_thw.tolist()`, which a trace would freeze to the export grid. This script reuses the
model's own modules (patch embedding, blocks' norms / qkv / MLP, mergers) and recomputes
those tables with elementwise tensor ops from `image_grid_thw` and the patch index, so
one graph serves every grid. `--check` compares the exported graph (onnxruntime) against
transformers' own forward on the export grid and on a second grid.

`--f16-weights` stores float initialisers as float16 followed by a Cast to float32 (half
the file size; used for the small test fixture, whose Rust test rounds the candle weights
the same way).
"""

import argparse
import json
import os
import sys

import torch
from torch import nn


def load_vision(model_dir):
    """Qwen3VLVisionModel with the folder's `model.visual.*` weights (the text model is not loaded)."""
    from safetensors.torch import load_file
    from transformers import Qwen3VLConfig
    from transformers.models.qwen3_vl.modeling_qwen3_vl import Qwen3VLVisionModel

    cfg = Qwen3VLConfig.from_pretrained(model_dir)
    vcfg = cfg.vision_config
    vcfg._attn_implementation = "eager"
    index = os.path.join(model_dir, "model.safetensors.index.json")
    if os.path.exists(index):
        with open(index) as f:
            files = sorted(set(json.load(f)["weight_map"].values()))
    else:
        files = ["model.safetensors"]
    state = {}
    for name in files:
        for key, value in load_file(os.path.join(model_dir, name)).items():
            for prefix in ("model.visual.", "visual."):
                if key.startswith(prefix):
                    state[key[len(prefix):]] = value.float()
    vision = Qwen3VLVisionModel._from_config(vcfg, dtype=torch.float32)
    missing, unexpected = vision.load_state_dict(state, strict=False)
    if missing or unexpected:
        sys.exit(f"{model_dir}: vision weights do not fit: missing {missing}, unexpected {unexpected}")
    return vision.eval()


class OnnxVision(nn.Module):
    """Qwen3VLVisionModel's forward with grid-generic position tables (see module doc)."""

    def __init__(self, vision):
        super().__init__()
        from transformers.models.qwen3_vl.modeling_qwen3_vl import apply_rotary_pos_emb_vision

        self.v = vision
        self.rope = apply_rotary_pos_emb_vision
        self.m = vision.spatial_merge_size
        self.side = vision.num_grid_per_side
        if len(vision.deepstack_visual_indexes) != 3:
            sys.exit(f"the contract has 3 DeepStack outputs; this model has {len(vision.deepstack_visual_indexes)}")
        self.register_buffer("inv_freq", vision.rotary_pos_emb.inv_freq.detach().clone(), persistent=False)

    def attention(self, attn, x, cos, sin, mask):
        n = x.shape[0]
        qkv = attn.qkv(x).reshape(n, 3, attn.num_heads, -1).permute(1, 0, 2, 3)
        q, k, v = qkv[0], qkv[1], qkv[2]
        q, k = self.rope(q, k, cos, sin)
        q, k, v = q.transpose(0, 1), k.transpose(0, 1), v.transpose(0, 1)  # [heads, n, d]
        scores = torch.matmul(q, k.transpose(1, 2)) * attn.scaling + mask
        probs = torch.softmax(scores, dim=-1)
        out = torch.matmul(probs, v).transpose(0, 1).reshape(n, -1)
        return attn.proj(out)

    def forward(self, pixel_values, image_grid_thw):
        v, m, side = self.v, self.m, self.side
        x = v.patch_embed(pixel_values)
        grid = image_grid_thw[0]
        h, w = grid[1], grid[2]
        # Patch index -> (frame, row, col) in the processor's merge-block order.
        i = torch.arange(pixel_values.shape[0], dtype=torch.int64, device=pixel_values.device)
        hw = h * w
        r = torch.remainder(i, hw)
        block = torch.div(r, m * m, rounding_mode="floor")
        within = torch.remainder(r, m * m)
        blocks_per_row = torch.div(w, m, rounding_mode="floor")
        row = torch.div(block, blocks_per_row, rounding_mode="floor") * m + torch.div(within, m, rounding_mode="floor")
        col = torch.remainder(block, blocks_per_row) * m + torch.remainder(within, m)
        frame = torch.div(i, hw, rounding_mode="floor")
        rowf, colf = row.float(), col.float()

        # Learned positions, bilinear over the side x side table (linspace(0, side-1, h) per axis).
        hf = rowf * float(side - 1) / torch.clamp(h - 1, min=1).float()
        wf = colf * float(side - 1) / torch.clamp(w - 1, min=1).float()
        h0, w0 = hf.floor(), wf.floor()
        dh, dw = (hf - h0)[:, None], (wf - w0)[:, None]
        h0, w0 = h0.long(), w0.long()
        h1, w1 = torch.clamp(h0 + 1, max=side - 1), torch.clamp(w0 + 1, max=side - 1)
        table = v.pos_embed.weight
        pos = (
            table[h0 * side + w0] * ((1 - dh) * (1 - dw))
            + table[h0 * side + w1] * ((1 - dh) * dw)
            + table[h1 * side + w0] * (dh * (1 - dw))
            + table[h1 * side + w1] * (dh * dw)
        )
        x = x + pos

        # 2-D rotary angles: rows use the first half of the frequencies, columns the second.
        freqs = torch.cat([rowf[:, None] * self.inv_freq[None, :], colf[:, None] * self.inv_freq[None, :]], dim=-1)
        emb = torch.cat([freqs, freqs], dim=-1)
        cos, sin = emb.cos(), emb.sin()
        # Attention stays within each temporal frame (transformers' cu_seqlens).
        same = frame[:, None] == frame[None, :]
        mask = torch.where(same, torch.zeros((), dtype=x.dtype), torch.full((), float("-inf"), dtype=x.dtype))

        deep = []
        for layer, blk in enumerate(v.blocks):
            x = x + self.attention(blk.attn, blk.norm1(x), cos, sin, mask)
            x = x + blk.mlp(blk.norm2(x))
            if layer in v.deepstack_visual_indexes:
                deep.append(v.deepstack_merger_list[v.deepstack_visual_indexes.index(layer)](x))
        return (v.merger(x), *deep)


OUTPUTS = ["embeds", "deepstack_0", "deepstack_1", "deepstack_2"]


def sample_pixels(grid, seed):
    t, h, w = grid
    gen = torch.Generator().manual_seed(seed)
    pv = torch.rand(t * h * w, 3 * 2 * 16 * 16, generator=gen) * 2 - 1
    return pv, torch.tensor([grid], dtype=torch.int64)


def to_f16_initialisers(path):
    import numpy as np
    import onnx
    from onnx import helper, numpy_helper

    model = onnx.load(path)
    g = model.graph
    new_inits, casts = [], []
    for init in g.initializer:
        if init.data_type == onnx.TensorProto.FLOAT and len(init.dims) > 0 and np.prod(init.dims) > 16:
            arr = numpy_helper.to_array(init).astype(np.float16)
            half = numpy_helper.from_array(arr, init.name + "__f16")
            new_inits.append(half)
            casts.append(helper.make_node("Cast", [half.name], [init.name], to=onnx.TensorProto.FLOAT))
        else:
            new_inits.append(init)
    del g.initializer[:]
    g.initializer.extend(new_inits)
    nodes = list(g.node)
    del g.node[:]
    g.node.extend(casts + nodes)
    onnx.checker.check_model(model)
    onnx.save(model, path)


def check(vision, path, grids):
    import numpy as np
    import onnxruntime as ort

    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    for k, grid in enumerate(grids):
        pv, thw = sample_pixels(grid, 100 + k)
        with torch.no_grad():
            emb, deep = vision(pv, grid_thw=thw)
        ref = [emb, *deep]
        got = sess.run(OUTPUTS, {"pixel_values": pv.numpy(), "image_grid_thw": thw.numpy()})
        for name, r, g in zip(OUTPUTS, ref, got):
            r = r.numpy()
            err = float(np.abs(r - g).max())
            rel = err / max(float(np.abs(r).max()), 1e-12)
            print(f"check grid {grid} {name} {list(g.shape)}: max abs diff {err:.3e} (rel {rel:.3e})")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, help="Qwen3-VL folder (config.json + safetensors)")
    ap.add_argument("--out", required=True, help="output .onnx file")
    ap.add_argument("--grid", type=int, nargs=3, default=[1, 8, 12], metavar=("T", "H", "W"),
                    help="patch grid of the example input used for tracing (any grid works afterwards)")
    ap.add_argument("--opset", type=int, default=17)
    ap.add_argument("--f16-weights", action="store_true", help="store float weights as float16 (smaller file)")
    ap.add_argument("--check", action="store_true", help="compare with transformers via onnxruntime")
    args = ap.parse_args()

    export(args.model, args.out, tuple(args.grid), args.opset, args.f16_weights, args.check)


def export(model_dir, out, grid=(1, 8, 12), opset=17, f16_weights=False, check_after=False):
    """Exports `model_dir`'s vision tower to `out`; optionally checks it (see module doc)."""
    torch.manual_seed(0)
    vision = load_vision(model_dir)
    wrapper = OnnxVision(vision).eval()
    pv, thw = sample_pixels(tuple(grid), 0)
    axes = {"pixel_values": {0: "num_patches"}}
    axes.update({name: {0: "num_tokens"} for name in OUTPUTS})
    with torch.no_grad():
        torch.onnx.export(
            wrapper,
            (pv, thw),
            out,
            input_names=["pixel_values", "image_grid_thw"],
            output_names=OUTPUTS,
            dynamic_axes=axes,
            opset_version=opset,
            do_constant_folding=True,
            dynamo=False,
        )
    t, h, w = grid
    grids = [tuple(grid), (t, h + 4, max(w - 4, 2))]
    if check_after:
        check(vision, out, grids)
    if f16_weights:
        to_f16_initialisers(out)
        if check_after:
            # Against transformers with the same f16-rounded weights.
            with torch.no_grad():
                for p in vision.parameters():
                    p.copy_(p.half().float())
            print("after storing weights as f16 (reference weights rounded the same way):")
            check(vision, out, grids)
    print(f"wrote {out} ({os.path.getsize(out)} bytes, opset {opset})")

if __name__ == "__main__":
    main()
