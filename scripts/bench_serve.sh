#!/usr/bin/env bash
# Live serving measured (docs/PERFORMANCE.md, "Live serving"): starts `dualpath serve` on a
# config (default: the shipped configs/default.toml), feeds it examples/replay at a fixed
# rate from the Rust client (the dualpath-client `replay` example) or the Python client
# (examples/python/live_client.py), and records the client's capture-to-decision summary,
# the resident memory of every process at start and end, and the server's summary.json.
#   scripts/bench_serve.sh OUT HZ SECONDS rust|python [CONFIG]
# Needs `cargo build --release --bins` and `cargo build --release -p dualpath-client
# --example replay`; the Python client needs a venv with iceoryx2 0.10, numpy and Pillow
# ($DUALPATH_LIVE_PYTHON, default .venv-live/bin/python).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
out="$1"; hz="$2"; seconds="$3"; client="$4"; config="${5:-$root/configs/default.toml}"
mkdir -p "$out"
instance="bench-$$"
"$root/target/release/dualpath" serve --config "$config" --out "$out/serve" --instance "$instance" \
    > "$out/serve.stdout" 2> "$out/serve.stderr" &
server=$!
trap 'kill -TERM $server 2>/dev/null || true' EXIT
for _ in $(seq 1 600); do
    grep -q "ready" "$out/serve.stdout" 2>/dev/null && break
    kill -0 $server 2>/dev/null || { echo "bench_serve: serve exited: $(tail -3 "$out/serve.stderr")" >&2; exit 1; }
    sleep 0.2
done
rss() {  # label: the VmRSS (kB) of the supervisor and each of its children
    { echo "$server supervisor"; for c in $(pgrep -P $server); do echo "$c $(cat /proc/$c/comm)"; done; } |
    while read -r pid name; do
        echo "{\"when\": \"$1\", \"process\": \"$name\", \"rss_kb\": $(awk '/VmRSS/ {print $2}' /proc/$pid/status)}"
    done
}
rss start > "$out/rss.jsonl"
uptime > "$out/load-start.txt"
case "$client" in
    rust) "$root/target/release/examples/replay" --connection "$out/serve/serve.json" --scenes "$root/examples/replay" \
              --hz "$hz" --seconds "$seconds" --out "$out/client.json" > "$out/client.stdout" ;;
    python) "${DUALPATH_LIVE_PYTHON:-$root/.venv-live/bin/python}" "$root/examples/python/live_client.py" \
              --connection "$out/serve/serve.json" --scenes "$root/examples/replay" --hz "$hz" \
              --frames "$(python3 -c "print(round($hz * $seconds))")" --timeout-s 30 --quiet > "$out/client.json" ;;
    *) echo "bench_serve: client is rust or python" >&2; exit 2 ;;
esac || echo "bench_serve: the client reported missing or repeated answers" >&2
uptime > "$out/load-end.txt"
rss end >> "$out/rss.jsonl"
kill -TERM $server
wait $server || true
trap - EXIT
echo "bench_serve: $client at $hz Hz for $seconds s -> $out" >&2
