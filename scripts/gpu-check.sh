#!/usr/bin/env bash
# The prepared GPU check: what a GPU machine lent for minutes runs from a copy of the working
# tree, reaching no registry (docs/cuda.md). It needs the CUDA binaries of
# scripts/build-cuda.sh, carried in target/cuda/release or unpacked from
# target/cuda/bundle.tar.xz, and prints in one table per part:
#
#   1. CPU against the device: the vision maps and logits of the shipped tiny and small
#      planners in f32 and bf16, with tolerances (`dualpath model parity`);
#   2. the fast and slow per-frame latency of a random $PRESET checkpoint (default 4b) in
#      $DTYPE (default bf16), p50/p95 over $FRAMES frames (default 50) each, stage by stage,
#      the Arbiter's share of the fast path, and the bytes a frame moves between host and
#      device (`dualpath model latency`);
#   3. the routed pipeline on examples/replay with the shipped pair on the device: its
#      per-stage profile and accuracy (`dualpath run`).
#
#   scripts/gpu-check.sh                      # on the GPU machine
#   DEVICE=cpu PRESET=mid FRAMES=10 scripts/gpu-check.sh   # the rehearsal on a CPU machine
#
# Exits non-zero when a parity row fails or a step errors; each step prints its own time.
set -uo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

device="${DEVICE:-cuda}"
dtype="${DTYPE:-bf16}"
preset="${PRESET:-4b}"
frames="${FRAMES:-50}"
bin="${BIN_DIR:-$root/target/cuda/release}"
work="${WORK:-$(mktemp -d /tmp/gpu-check.XXXXXX)}"
mkdir -p "$work"
status=0

step() { echo; echo "== $1 ($(date +%T), load average $(cut -d' ' -f1-3 /proc/loadavg))"; }

step "binaries and device"
if [ ! -x "$bin/dualpath" ] && [ -f "$root/target/cuda/bundle.tar.xz" ]; then
    mkdir -p "$bin"
    xz -dc "$root/target/cuda/bundle.tar.xz" | tar -C "$bin" -xf - || { echo "gpu-check: cannot unpack target/cuda/bundle.tar.xz" >&2; exit 1; }
fi
if [ ! -x "$bin/dualpath" ]; then
    echo "gpu-check: no $bin/dualpath: build it with scripts/build-cuda.sh (or set BIN_DIR)" >&2
    exit 1
fi
# The CUDA libraries the binaries load at run time: the system's, else those of any Python
# environment's NVIDIA wheels, else a CUDA toolkit's.
if [ "$device" != cpu ]; then
    command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total,compute_cap --format=csv,noheader
    if ! ldconfig -p 2>/dev/null | grep -q 'libcublas\.so\.13'; then
        for dir in "$root"/.venv-cuda/lib/python3*/site-packages/nvidia/cu13/lib \
            /usr/local/lib/python3*/dist-packages/nvidia/cu13/lib /usr/lib/python3*/site-packages/nvidia/cu13/lib \
            /opt/conda/lib/python3*/site-packages/nvidia/cu13/lib /usr/local/cuda-13*/lib64 /usr/local/cuda/lib64; do
            if [ -e "$dir/libcublas.so.13" ]; then
                export LD_LIBRARY_PATH="$dir${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
                echo "gpu-check: CUDA libraries from $dir"
                break
            fi
        done
    fi
fi
echo "binaries: $bin ($(du -sh "$bin/dualpath" | cut -f1) each); device $device; latency preset $preset in $dtype; work $work"

step "1. parity against cpu f32"
for model in models/tiny-planner models/small-planner; do
    "$bin/dualpath" model parity --model "$model" --device "$device" --dtype f32,bf16 || status=1
done

step "2. fast and slow latency, preset $preset in $dtype"
case "$preset" in
    4b) arbiter_preset=qwen3vl-4b ;;
    2b) arbiter_preset=qwen3vl-2b ;;
    *) arbiter_preset="$preset" ;;
esac
start=$(date +%s)
if "$bin/dualpath" model init --preset "$preset" --out "$work/planner-$preset" &&
    "$bin/dualpath" arbiter init --preset "$arbiter_preset" --out "$work/arbiter-$preset" >/dev/null; then
    echo "checkpoint made in $(($(date +%s) - start)) s"
    "$bin/dualpath" model latency --model "$work/planner-$preset" --arbiter "$work/arbiter-$preset" \
        --device "$device" --dtype "$dtype" --frames "$frames" || status=1
else
    status=1
fi
echo "the shipped small planner, f32, for the same table:"
"$bin/dualpath" model latency --model models/small-planner --arbiter models/small-arbiter \
    --device "$device" --dtype f32 --frames "$frames" || status=1

step "3. the routed pipeline on examples/replay, shipped pair on $device"
sed -e "s|^planner = .*|planner = \"$root/models/small-planner\"|" \
    -e "s|^arbiter = .*|arbiter = \"$root/models/small-arbiter\"|" \
    -e "s|^\[compute\]|[compute]\ndevice = \"$device\"|" configs/default.toml > "$work/device.toml"
"$bin/dualpath" run --config "$work/device.toml" --scenes examples/replay --out "$work/run" || status=1

step "done (status $status)"
exit $status
