#!/usr/bin/env bash
# Trains the shipped Arbiter (models/small-arbiter) with the project's own Rust tools
# (candle; no torch, no second implementation of the network), calibrates tau on the
# validation split, writes it into configs/default.toml and reports the test split:
#
#   1. data      dualpath datagen (6000 frames, seed 11) + dualpath annotate (template expert):
#                train / val / test splits by scene seed (docs/dataengine.md)
#   2. features  dualpath features dump on each split with the frozen planner: the M = 4 maps
#                and the fast decoder's answer per frame (C_r's input), resumable
#   3. train     dualpath arbiter train from `arbiter init --preset $ARBITER_PRESET --seed 0`:
#                L = BCE + w_r * mean(y * C_r * -log P), C_r = alpha [fast != ref] + gamma V,
#                AdamW, early stopping on the val loss; once with w_r = 1 (shipped), once with
#                w_r = 0 (plain BCE, for comparison)
#   4. latency   dualpath run --monolithic on the val split: mean fast / slow latency per frame
#   5. calibrate dualpath arbiter calibrate on val (rule: highest routing F1 with FNR <= 5 %,
#                ties to the larger tau), tau written into $CONFIG; then the test split at the
#                tau each model chose on val
#
# Every step skips work already done in $WORK (datagen/annotate when their outputs exist,
# the dumps shard by shard); training and calibration always rerun. To retrain on new labels
# use a fresh WORK (or delete $WORK/ann and $WORK/feat). Run by hand, never in CI: about
# 20 minutes on 2 cores for the small planner (dumps ~7 min, each training ~5 min).
#
#   scripts/train_arbiter.sh                  # WORK=/tmp/arbiter-train
#   WORK=/data/arb DUALPATH=target/release/dualpath scripts/train_arbiter.sh
#
# Variables: WORK, DUALPATH (the CLI; built with `cargo build --release --bin dualpath` when
# missing), PLANNER (models/small-planner), OUT (models/small-arbiter), CONFIG
# (configs/default.toml), FRAMES (6000), SEED (11), MAX_FNR (0.05), ARBITER_PRESET (by default the
# Arbiter preset whose feature_dim is the planner's out_hidden_size: tiny for 64, small for 128).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

WORK="${WORK:-/tmp/arbiter-train}"
D="${DUALPATH:-target/release/dualpath}"
PLANNER="${PLANNER:-models/small-planner}"
OUT="${OUT:-models/small-arbiter}"
CONFIG="${CONFIG:-configs/default.toml}"
FRAMES="${FRAMES:-6000}"
SEED="${SEED:-11}"
MAX_FNR="${MAX_FNR:-0.05}"
log() { echo "train_arbiter: $(date -u +%H:%M:%S) $*" >&2; }

# The Arbiter reads the planner's feature maps, so its preset follows the planner's width.
if [ -z "${ARBITER_PRESET:-}" ]; then
    width="$(python3 -c 'import json, sys; print(json.load(open(sys.argv[1]))["vision_config"]["out_hidden_size"])' \
        "$PLANNER/config.json")"
    case "$width" in
        64) ARBITER_PRESET=tiny ;;
        128) ARBITER_PRESET=small ;;
        *) echo "train_arbiter: no Arbiter preset reads $width-wide maps ($PLANNER/config.json); set ARBITER_PRESET" >&2
           exit 2 ;;
    esac
fi

if [ ! -x "$D" ]; then
    log "building $D"
    cargo build --release --bin dualpath
fi
mkdir -p "$WORK"
log "uptime: $(uptime)"

# 1. data
if [ ! -f "$WORK/data/scenes.jsonl" ]; then
    log "datagen: $FRAMES frames, seed $SEED"
    "$D" datagen --frames "$FRAMES" --seed "$SEED" --out "$WORK/data"
fi
if [ ! -f "$WORK/ann/labels.jsonl" ]; then
    log "annotate (template expert)"
    "$D" annotate --in "$WORK/data" --out "$WORK/ann"
fi

# 2. features (+ the fast decoder's answers), resumable
for split in train val test; do
    log "features dump: $split"
    "$D" features dump --model "$PLANNER" --scenes "$WORK/ann/$split" --out "$WORK/feat/$split" --quiet
done

# 3. train
"$D" arbiter init --preset "$ARBITER_PRESET" --seed 0 --out "$WORK/init"
for wr in 1 0; do
    log "arbiter train: w_r = $wr"
    "$D" arbiter train --train "$WORK/feat/train" --val "$WORK/feat/val" --labels "$WORK/ann/labels.jsonl" \
        --init "$WORK/init" --out "$WORK/arbiter-wr$wr" --w-r "$wr" --alpha 1 --gamma 1 \
        --lr 1e-3 --batch 32 --epochs 30 --patience 5 --seed 0 --risk-out "$WORK/risk-costs.jsonl"
done
mkdir -p "$OUT"
cp "$WORK/arbiter-wr1/config.json" "$WORK/arbiter-wr1/model.safetensors" "$WORK/arbiter-wr1/train_report.json" "$OUT/"
log "shipped: $OUT (w_r = 1)"

# 4. mean latency per path on the val split, with the run config's models
log "dualpath run --monolithic on val (latency per path)"
"$D" run --config "$CONFIG" --scenes "$WORK/ann/val" --out "$WORK/run-val" --monolithic --quiet

# 5. calibrate on val (tau into $CONFIG for the shipped model), then the test split
chosen_tau() { python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["chosen"]["tau"])' "$1/sweep.json"; }
log "calibrate: val, w_r = 1 -> $CONFIG"
"$D" arbiter calibrate --model "$OUT" --features "$WORK/feat/val" --labels "$WORK/ann/labels.jsonl" \
    --summary "$WORK/run-val/summary.json" --max-fnr "$MAX_FNR" --config "$CONFIG" --out "$WORK/cal-val-wr1" >/dev/null
log "calibrate: val, w_r = 0"
"$D" arbiter calibrate --model "$WORK/arbiter-wr0" --features "$WORK/feat/val" --labels "$WORK/ann/labels.jsonl" \
    --summary "$WORK/run-val/summary.json" --max-fnr "$MAX_FNR" --out "$WORK/cal-val-wr0" >/dev/null
for wr in 1 0; do
    model="$WORK/arbiter-wr$wr"
    tau="$(chosen_tau "$WORK/cal-val-wr$wr")"
    log "test split, w_r = $wr, at its val tau $tau"
    "$D" arbiter calibrate --model "$model" --features "$WORK/feat/test" --labels "$WORK/ann/labels.jsonl" \
        --summary "$WORK/run-val/summary.json" --tau "$tau" --out "$WORK/cal-test-wr$wr" >/dev/null
done
log "done: tables in $WORK/cal-{val,test}-wr{1,0}/sweep.md, plots beside them; uptime: $(uptime)"
