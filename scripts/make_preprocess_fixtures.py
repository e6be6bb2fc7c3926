#!/usr/bin/env python3
"""Preprocessing parity fixtures for shared/qwen3vl (run by hand, not in CI).

Writes small synthetic PNGs of several sizes, modes and aspect ratios into
shared/qwen3vl/tests/fixtures/preprocess/ and, for each, what Hugging Face's slow
numpy `Qwen2VLImageProcessor` (transformers 4.57.1, Qwen3-VL settings: patch 16,
merge 2, temporal patch 2, mean = std = 0.5) makes of it: the grid, a few full rows
of pixel_values, and per-row sums / absolute sums of every row (so the whole array
is checked while the fixture stays small).

Needs: pip install transformers==4.57.1 numpy pillow safetensors (no torch).
Usage: python scripts/make_preprocess_fixtures.py
"""
import json
import pathlib

import numpy as np
from PIL import Image
from safetensors.numpy import save_file
from transformers.models.qwen2_vl.image_processing_qwen2_vl import Qwen2VLImageProcessor

OUT = pathlib.Path(__file__).resolve().parent.parent / "shared/qwen3vl/tests/fixtures/preprocess"
DEFAULT_MIN, DEFAULT_MAX = 65536, 16777216

# name, width, height, PIL mode, min_pixels, max_pixels
CASES = [
    ("rgb_64x48", 64, 48, "RGB", 1024, DEFAULT_MAX),          # vertical pass only, ties-to-even
    ("rgb_200x120_default", 200, 120, "RGB", DEFAULT_MIN, DEFAULT_MAX),  # upscale to min
    ("rgb_256x160_down", 256, 160, "RGB", 1024, 16384),      # downscale to max
    ("rgba_97x311_tall", 97, 311, "RGBA", 1024, 32768),      # alpha dropped, tall
    ("gray_150x150", 150, 150, "L", 1024, 1_000_000),        # grayscale
    ("palette_45x80", 45, 80, "P", 1024, DEFAULT_MAX),       # palette, both passes
    ("rgb_100x100_default", 100, 100, "RGB", DEFAULT_MIN, DEFAULT_MAX),
]
MAX_ROWS = 6


def make_image(w, h, mode, seed):
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    base = np.stack(
        [
            127 + 120 * np.sin(x / (3 + seed) + y / 7),
            255 * x / max(w - 1, 1),
            255 * (y / max(h - 1, 1)) ** 2,
        ],
        axis=-1,
    )
    # Sparse speckle: sharp edges stress the bicubic kernel and clipping.
    speckle = rng.random((h, w, 1)) < 0.05
    base = np.where(speckle, rng.integers(0, 256, (h, w, 3)), base)
    rgb = np.clip(np.rint(base), 0, 255).astype(np.uint8)
    img = Image.fromarray(rgb, "RGB")
    if mode == "RGBA":
        alpha = (np.clip(x * 255 / max(w - 1, 1), 0, 255)).astype(np.uint8)
        img = img.copy()
        img.putalpha(Image.fromarray(alpha, "L"))
    elif mode == "L":
        img = img.convert("L")
    elif mode == "P":
        img = img.quantize(colors=32)
    return img


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    manifest = []
    for seed, (name, w, h, mode, min_px, max_px) in enumerate(CASES):
        img = make_image(w, h, mode, seed)
        png = OUT / f"{name}.png"
        img.save(png, optimize=True)
        proc = Qwen2VLImageProcessor(
            patch_size=16,
            temporal_patch_size=2,
            merge_size=2,
            image_mean=[0.5, 0.5, 0.5],
            image_std=[0.5, 0.5, 0.5],
            min_pixels=min_px,
            max_pixels=max_px,
        )
        # Load back from disk, as the Rust side does.
        assert proc.size == {"shortest_edge": min_px, "longest_edge": max_px}, proc.size
        out = proc(images=[Image.open(png)], return_tensors="np")
        pv = out["pixel_values"].astype(np.float32)
        grid = out["image_grid_thw"].astype(np.int64)
        n = pv.shape[0]
        idx = np.unique(np.linspace(0, n - 1, min(MAX_ROWS, n)).round().astype(np.int64))
        save_file(
            {
                "pixel_values_rows": np.ascontiguousarray(pv[idx]),
                "row_index": idx,
                "row_sum": pv.astype(np.float64).sum(axis=1),
                "row_abs_sum": np.abs(pv.astype(np.float64)).sum(axis=1),
                "image_grid_thw": grid,
            },
            str(OUT / f"{name}.safetensors"),
        )
        manifest.append(
            {"name": name, "image": png.name, "min_pixels": min_px, "max_pixels": max_px,
             "shape": list(pv.shape), "grid_thw": grid[0].tolist()}
        )
        print(name, pv.shape, grid.tolist())
    (OUT / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")


if __name__ == "__main__":
    main()
