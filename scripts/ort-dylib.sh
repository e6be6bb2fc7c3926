#!/usr/bin/env bash
# Prints the path of libonnxruntime.so.* from a venv's `onnxruntime` wheel, for
#   export ORT_DYLIB_PATH=$(scripts/ort-dylib.sh [VENV])
# VENV defaults to $ORT_VENV, else .venv-ort at the repository root. Set up with:
#   python3 -m venv .venv-ort && .venv-ort/bin/pip install 'onnxruntime>=1.31' onnx numpy
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${1:-${ORT_VENV:-$root/.venv-ort}}"
lib="$(ls "$venv"/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.* 2>/dev/null | sort -V | tail -n 1 || true)"
if [ -z "$lib" ]; then
    echo "ort-dylib.sh: no onnxruntime/capi/libonnxruntime.so.* under $venv;" \
        "install it with: python3 -m venv $venv && $venv/bin/pip install onnxruntime" >&2
    exit 1
fi
echo "$lib"
