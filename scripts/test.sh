#!/usr/bin/env bash
# Set up (if needed), lint, type-check the filter core, and run the default test
# suite (tests marked `slow` are skipped; run them with: scripts/test.sh -m slow).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MPLBACKEND=Agg SDL_VIDEODRIVER=dummy OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/mypy pcbf_filter
.venv/bin/python -m pytest -q "$@"
