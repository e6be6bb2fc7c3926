#!/usr/bin/env bash
# The Python client of `dualpath serve` (examples/python): makes a venv (.venv-live, once)
# with the PyPI `iceoryx2` 0.10 (the crate's release), numpy and pytest, builds the echo
# server and the binaries, and runs the example's tests: against the echo server, and
# against a real `dualpath serve` on the tiny checkpoints. Called by scripts/test.sh.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
venv="$root/.venv-live"
if [ ! -x "$venv/bin/pytest" ]; then
    echo "test_live_python.sh: installing iceoryx2, numpy and pytest into .venv-live (once)" >&2
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet --disable-pip-version-check 'iceoryx2==0.10.0' numpy 'pytest>=8'
fi
cargo build --quiet --bins
cargo build --quiet -p dualpath-tensorbus --example live_echo
DUALPATH_BIN="$root/target/debug/dualpath" DUALPATH_LIVE_ECHO="$root/target/debug/examples/live_echo" \
    "$venv/bin/pytest" -q examples/python
