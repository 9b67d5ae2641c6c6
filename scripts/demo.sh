#!/usr/bin/env bash
# Set up (if needed) and run the main job: a small but real comparison of
# filtered vs unfiltered SB3 agents on RampMerge-v0 (a few minutes on 2 cores).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh runtime
export MPLBACKEND=Agg OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
exec .venv/bin/pcbf demo "$@"
