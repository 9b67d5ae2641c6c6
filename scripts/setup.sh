#!/usr/bin/env bash
# Create .venv and install pcbf-sb3 with its test extras. Idempotent.
# torch is pinned through constraints.txt (the CPU wheel; an open range would pull
# a multi-GB CUDA build).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.pcbf-installed
want=$(cat pyproject.toml constraints.txt | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -c constraints.txt -e ".[dev${PCBF_EXTRAS:+,$PCBF_EXTRAS}]"
  echo "$want" > "$stamp"
fi
