#!/bin/bash
# docs/PERFORMANCE.md "Memory per stage": resident memory of every dualpath process of one
# `dualpath run`, sampled every 0.2 s from /proc/<pid>/status: peak VmRSS
# (file pages of the mapped checkpoint included), peak RssAnon (the process's own memory),
# and RssAnon when the first decision is written (serving, after load).
# usage: scripts/stage_memory.sh CONFIG SCENES OUT (after `cargo build --release`)
# Every process whose command line says `dualpath` is counted: run it with no other run.
if [ $# -ne 3 ]; then
    echo "usage: $0 CONFIG SCENES OUT" >&2
    exit 2
fi
cfg=$1; scenes=$2; out=$3
"$(dirname "$0")/../target/release/dualpath" run --config "$cfg" --scenes "$scenes" --out "$out" --quiet > "$out.log" 2>&1 &
run=$!
declare -A peak anon last
while kill -0 $run 2>/dev/null; do
  for p in $(pgrep -f 'dualpath'); do
    name=$(tr '\0' ' ' < /proc/$p/cmdline 2>/dev/null | awk '{print $1}' | sed 's#.*/##')
    [ -n "$name" ] || continue
    read rss an < <(awk '/^VmRSS/{r=$2} /^RssAnon/{a=$2} END{print r, a}' /proc/$p/status 2>/dev/null)
    [ -n "$rss" ] || continue
    [ -z "${peak[$name]}" ] || [ "$rss" -gt "${peak[$name]}" ] && peak[$name]=$rss
    [ -z "${anon[$name]}" ] || [ "$an" -gt "${anon[$name]}" ] && anon[$name]=$an
    # Serving: once the first decision is written, before any stage stops.
    if [ -z "${last[$name]}" ] && [ -s "$out/decisions.jsonl" ]; then last[$name]=$an; fi
  done
  sleep 0.2
done
wait $run; echo "dualpath run exited $?"
printf "%-28s %14s %14s %16s\n" process "peak RSS MiB" "peak anon MiB" "serving anon MiB"
for k in "${!peak[@]}"; do printf "%-28s %14.0f %14.0f %16.0f\n" "$k" "$(echo "${peak[$k]}/1024" | bc -l)" "$(echo "${anon[$k]}/1024" | bc -l)" "$(echo "${last[$k]}/1024" | bc -l)"; done | sort
