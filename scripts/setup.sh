#!/usr/bin/env bash
# Create .venv and install pcbf-sb3 from the pinned locks. Idempotent.
#   scripts/setup.sh            the dev set-up (tests, lint, ray, rl-zoo3, SUMO):
#                               requirements/dev.lock
#   scripts/setup.sh runtime    what the demo needs, nothing more:
#                               requirements/runtime.lock
# Every distribution is pinned (scripts/lock.py writes the locks), so a fresh
# machine gets the versions README's figures were measured with; torch is the CPU
# wheel (an open range would pull a multi-GB CUDA build). `pip install pcbf-sb3`
# keeps pyproject's open ranges.
set -euo pipefail
cd "$(dirname "$0")/.."
mode=${1:-dev}
case "$mode" in
  dev | runtime) ;;
  *) echo "setup.sh: mode must be 'dev' or 'runtime', got '$mode'" >&2; exit 2 ;;
esac
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
digest() { cat pyproject.toml "requirements/$1.lock" | sha256sum | cut -d' ' -f1; }
current() { [ -f ".venv/.pcbf-$1" ] && [ "$(cat ".venv/.pcbf-$1")" = "$(digest "$1")" ]; }
# The dev lock holds every runtime pin, so a current dev set-up serves the demo.
if current "$mode" || { [ "$mode" = runtime ] && current dev; }; then
  exit 0
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q --no-deps -r "requirements/$mode.lock"
.venv/bin/python -m pip install -q --no-deps -e .
.venv/bin/python -m pip check >/dev/null
digest "$mode" > ".venv/.pcbf-$mode"
