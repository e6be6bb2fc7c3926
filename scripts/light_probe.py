#!/usr/bin/env python3
r"""Is the lit lamp readable from the pixels of the tokens that hold the traffic light?

For every token whose dense `light` target is not `none` (`dualpath targets`,
docs/dense-targets.md), the frame is resized as the planner's processor resizes it
(bicubic, to the index's `resized` size) and nine colour features are taken from the
token's cell: the share of red, green and amber pixels, the largest red-green and
green-red differences, the brightest warm pixel against the darkest blue, and each
channel's maximum. A softmax regression on half of the tokens is scored on the other half,
beside the majority state. It is a floor on readability, not a ceiling: what a vision tower
should reach on the same tokens at least.

  $VENV/bin/python scripts/light_probe.py --data $DATA/d38k \
      --targets $DATA/d38k/targets/px65536 --shards 6

numpy, pillow and safetensors only.
"""
import argparse
import json
import pathlib

import numpy as np
from PIL import Image
from safetensors import safe_open


def features(cell):
    r, g, b = cell[:, 0], cell[:, 1], cell[:, 2]
    return [((r > 0.6) & (g < 0.45)).mean(), ((g > 0.6) & (r < 0.5)).mean(),
            ((r > 0.6) & (g > 0.5) & (b < 0.4)).mean(), (r - g).max(), (g - r).max(),
            np.minimum(r, g).max() - b.min(), r.max(), g.max(), b.max()]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="the dataset folder (images/)")
    ap.add_argument("--targets", required=True, help="its targets folder (index.json, shards)")
    ap.add_argument("--shards", type=int, default=6, help="how many shards to read")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    folder = pathlib.Path(args.targets)
    index = json.loads((folder / "index.json").read_text())
    cols = index["tokens"]["cols"]
    cell_px = index["patch_size"] * index["merge_size"]
    size = (index["resized"]["width"], index["resized"]["height"])
    names = index["fields"]["light"]
    xs, ys = [], []
    for shard in index["shards"][: args.shards]:
        with safe_open(str(folder / shard["file"]), "np") as f:
            ids, light = json.loads(f.metadata()["ids"]), f.get_tensor("light")
        for i, frame in enumerate(ids):
            tokens = np.nonzero(light[i])[0]
            if len(tokens) == 0:
                continue
            image = Image.open(pathlib.Path(args.data) / "images" / f"{frame}.png").convert("RGB")
            pixels = np.asarray(image.resize(size, Image.BICUBIC), dtype=np.float32) / 255
            for t in tokens:
                row, col = divmod(int(t), cols)
                cell = pixels[row * cell_px:(row + 1) * cell_px, col * cell_px:(col + 1) * cell_px]
                xs.append(features(cell.reshape(-1, 3)))
                ys.append(int(light[i, t]) - 1)
    x, y = np.array(xs, np.float32), np.array(ys)
    states = len(names) - 1
    counts = np.bincount(y, minlength=states)
    order = np.random.default_rng(args.seed).permutation(len(y))
    train, test = order[: len(y) // 2], order[len(y) // 2:]
    mean, std = x[train].mean(0), x[train].std(0) + 1e-6
    xn = (x - mean) / std
    w, b = np.zeros((x.shape[1], states)), np.zeros(states)
    for _ in range(3000):
        z = xn[train] @ w + b
        p = np.exp(z - z.max(1, keepdims=True))
        p /= p.sum(1, keepdims=True)
        p[np.arange(len(train)), y[train]] -= 1
        w -= 0.1 * xn[train].T @ p / len(train)
        b -= 0.1 * p.mean(0)
    accuracy = ((xn[test] @ w + b).argmax(1) == y[test]).mean()
    print(f"{len(y)} light tokens of {folder} ({', '.join(f'{n} {c}' for n, c in zip(names[1:], counts))}); "
          f"majority {counts.max() / len(y):.3f}; colour regression held out {accuracy:.3f}")


if __name__ == "__main__":
    main()
