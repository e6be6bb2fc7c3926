#!/usr/bin/env bash
# Tries the data engine's OpenAI-compatible client against a real server:
# makes a venv with `transformers[serving]` (torch from PyPI) once, serves the
# shipped tiny planner (models/tiny-planner) with `transformers serve` on
# 127.0.0.1 only, and runs shared/dataengine/tests/real_server.rs against it.
#   scripts/openai-real-server-test.sh [extra cargo test args]
# Env: DUALPATH_SERVE_VENV (venv folder, default target/venv-serve),
#      DUALPATH_SERVE_PORT (default: a free port).
# Cost of the first install (measured on the 2-core machine): about 3.1 GB
# downloaded (torch pulls the CUDA wheels), 5.7 GB on disk, about 4 minutes.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
venv="${DUALPATH_SERVE_VENV:-$root/target/venv-serve}"
if [ ! -x "$venv/bin/transformers" ]; then
    echo "openai-real-server-test: installing transformers[serving] into $venv (once)" >&2
    # A failed install fails the test, so a full disk or an outage cannot pass CI unseen. A
    # machine without PyPI leaves the test out on purpose (DUALPATH_SKIP_REAL_SERVER=1).
    if ! { python3 -m venv "$venv" && "$venv/bin/pip" install --quiet --disable-pip-version-check \
        'transformers[serving]>=5.27,<6' torch torchvision pillow; }; then
        echo "openai-real-server-test: could not install transformers[serving] into $venv (pip's error above);" \
            "free disk space or reach PyPI, or set DUALPATH_SKIP_REAL_SERVER=1 to leave this test out" >&2
        rm -rf "$venv"
        exit 1
    fi
fi
port="${DUALPATH_SERVE_PORT:-$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}"
model="$root/models/tiny-planner"
log="$(mktemp -t dualpath-serve.XXXXXX.log)"
# No model hub: the model is a local folder.
HF_HUB_OFFLINE=1 "$venv/bin/transformers" serve "$model" --host 127.0.0.1 --port "$port" \
    --device cpu --log-level warning >"$log" 2>&1 &
server=$!
trap 'kill "$server" 2>/dev/null; wait "$server" 2>/dev/null || true' EXIT
for _ in $(seq 1 180); do
    if python3 -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:$port/health', timeout=2)" 2>/dev/null; then
        break
    fi
    if ! kill -0 "$server" 2>/dev/null; then
        echo "openai-real-server-test: transformers serve exited; its log:" >&2
        cat "$log" >&2
        exit 1
    fi
    sleep 1
done
python3 -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:$port/health', timeout=2)" || {
    echo "openai-real-server-test: the server did not come up in 180 s; its log:" >&2
    cat "$log" >&2
    exit 1
}
# --workspace: the same feature set as `cargo test --workspace`, so nothing is rebuilt.
DUALPATH_TEST_OPENAI_ENDPOINT="http://127.0.0.1:$port/v1" DUALPATH_TEST_OPENAI_MODEL="$model" \
    cargo test --workspace --test real_server "$@" -- --ignored --nocapture
