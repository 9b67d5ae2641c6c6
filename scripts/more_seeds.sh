#!/usr/bin/env bash
# More seeds for issue 13 item 3 with the 200k comparison's 64-64 settings:
# train SAPORM (recipe) and unfiltered PPO for each seed given, then evaluate
# each policy unfiltered on the 200-episode protocol (env seeds 10000+).
#   bash scripts/more_seeds.sh 3 4 5      (out/more_seeds/, JSON per run in
#   benchmarks/results/more_seeds/)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
export OMP_NUM_THREADS=1
RECIPE='{"n_steps": 2000, "filter_kwargs": {"order": 2, "mode": "coupled", "alpha1": 2.0, "alpha2": 2.0}, "cost_limit": 0.2}'
mkdir -p benchmarks/results/more_seeds out/more_seeds
run() {  # algo seed kwargs
    local out="out/more_seeds/$1_s$2"
    "$PY" -m sb3_ext.cli train --algo "$1" --seed "$2" --timesteps 200000 \
        --net-arch 64,64 --algo-kwargs "$3" --out "$out" --no-tensorboard >/dev/null
    "$PY" -m sb3_ext.cli evaluate "$out/model.zip" --no-filter --episodes 200 \
        --seed-base 10000 --json "benchmarks/results/more_seeds/$1_s$2.json" >/dev/null
}
for s in "$@"; do
    run saporm "$s" "$RECIPE" &
    run ppo "$s" '{}'
    wait
done
