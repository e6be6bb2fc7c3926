#!/usr/bin/env python3
"""Test fixtures of shared/encoder-onnx (run by hand; the outputs are committed).

- tiny_vision_f16.onnx: the tiny preset's vision tower (`dualpath model init --preset tiny
  --seed 0 --out DIR`) exported by export_vision_onnx.py with float16 weights, checked
  against transformers.
- wrong_contract.onnx: right inputs, only an `embeds` output (load must reject it).
- bad_shapes.onnx: right names, but every output is `pixel_values` itself ([N, 1536]
  instead of [N/4, out_hidden]; running must reject it).

Needs torch, transformers 4.57, onnx and onnxruntime:
    .venv/bin/python scripts/make_onnx_fixtures.py --model DIR
"""

import argparse
import pathlib
import sys

import onnx
from onnx import TensorProto, helper

HERE = pathlib.Path(__file__).resolve().parent
OUT = HERE.parent / "shared/encoder-onnx/tests/fixtures"
NAMES = ["embeds", "deepstack_0", "deepstack_1", "deepstack_2"]


def contract_inputs():
    return [
        helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, ["num_patches", 1536]),
        helper.make_tensor_value_info("image_grid_thw", TensorProto.INT64, [1, 3]),
    ]


def save(graph, name):
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model)
    onnx.save(model, OUT / name)
    print(f"wrote {OUT / name}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, help="folder of `dualpath model init --preset tiny --seed 0`")
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(HERE))
    from export_vision_onnx import export

    export(args.model, str(OUT / "tiny_vision_f16.onnx"), (1, 8, 12), 17, f16_weights=True, check_after=True)
    # Only `embeds`: the load-time contract check must name the missing `deepstack_0`.
    save(helper.make_graph(
        [helper.make_node("Identity", ["pixel_values"], ["embeds"])],
        "wrong_contract", contract_inputs(),
        [helper.make_tensor_value_info("embeds", TensorProto.FLOAT, ["num_patches", 1536])],
    ), "wrong_contract.onnx")
    # All four names but [N, 1536] outputs with dynamic width: only the run-time check sees it.
    save(helper.make_graph(
        [helper.make_node("Identity", ["pixel_values"], [n]) for n in NAMES],
        "bad_shapes", contract_inputs(),
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["num_patches", "width"]) for n in NAMES],
    ), "bad_shapes.onnx")


if __name__ == "__main__":
    main()
