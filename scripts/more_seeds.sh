#!/usr/bin/env bash
# More seeds for issue 13 item 3 with the 200k comparison's 64-64 settings:
# train SAPORM (recipe) and unfiltered PPO for each seed given, then evaluate
# each policy unfiltered on the 200-episode protocol (env seeds 10000+).
#   bash scripts/more_seeds.sh 3 4 5      (out/more_seeds/, JSON per run in
#   benchmarks/results/more_seeds/)
# Variants: COST_LIMIT (default 0.2, the recipe's), ALGOS (default "saporm ppo"),
# TAG (default more_seeds: the output folders' name), TIMESTEPS (default
# 200000: training steps per run), TRAIN_R_SAFE (default none: R_safe [m] of
# the training env's cost and of SAPORM's rows; evaluation keeps the env's 8 m),
# LOG_STD_INIT (default none: SAPORM's initial log std of the Gaussian policy,
# SB3's log_std_init; none keeps SB3's 0, i.e. std 1 on the [-1, 1] action),
# DETERMINISTIC_EPISODES (default none: SAPORM's deterministic_episodes, the
# share of training episodes driven by the policy's mean action),
# AGGREGATION (default none: SAPORM's constraint_aggregation, e.g. worst_state),
# LOG_STD_FINAL (default none: SAPORM's log_std_final, the log std the
# exploration is annealed to over the run), SQUASH (default none: 1 = a
# tanh-squashed Gaussian with state-dependent exploration, SB3's use_sde=True,
# sde_sample_freq=4, policy_kwargs squash_output=True),
# START_STATES (default
# none: a JSON object of StartStateSampler keywords for `pcbf train
# --start-states`), e.g.
#   COST_LIMIT=0.05 ALGOS=saporm TAG=cost0.05_64 bash scripts/more_seeds.sh 0 1 2
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
COST_LIMIT=${COST_LIMIT:-0.2}
ALGOS=${ALGOS:-saporm ppo}
TAG=${TAG:-more_seeds}
START_STATES=${START_STATES:-}
TIMESTEPS=${TIMESTEPS:-200000}
TRAIN_R_SAFE=${TRAIN_R_SAFE:-}
LOG_STD_INIT=${LOG_STD_INIT:-}
DETERMINISTIC_EPISODES=${DETERMINISTIC_EPISODES:-}
AGGREGATION=${AGGREGATION:-}
LOG_STD_FINAL=${LOG_STD_FINAL:-}
SQUASH=${SQUASH:-}
export OMP_NUM_THREADS=1
ROWS='"order": 2, "mode": "coupled", "alpha1": 2.0, "alpha2": 2.0'
ENV_KWARGS='{}'
if [ -n "$TRAIN_R_SAFE" ]; then
    ROWS="$ROWS"', "r_safe": '"$TRAIN_R_SAFE"
    ENV_KWARGS='{"r_safe": '"$TRAIN_R_SAFE"'}'
fi
EXTRA=''
POLICY=''
if [ -n "$LOG_STD_INIT" ]; then
    POLICY='"log_std_init": '"$LOG_STD_INIT"
fi
if [ -n "$SQUASH" ]; then
    POLICY="${POLICY:+$POLICY, }"'"squash_output": true'
    EXTRA=', "use_sde": true, "sde_sample_freq": 4'
fi
if [ -n "$POLICY" ]; then
    EXTRA="$EXTRA"', "policy_kwargs": {'"$POLICY"'}'
fi
if [ -n "$DETERMINISTIC_EPISODES" ]; then
    EXTRA="$EXTRA"', "deterministic_episodes": '"$DETERMINISTIC_EPISODES"
fi
if [ -n "$AGGREGATION" ]; then
    EXTRA="$EXTRA"', "constraint_aggregation": "'"$AGGREGATION"'"'
fi
if [ -n "$LOG_STD_FINAL" ]; then
    EXTRA="$EXTRA"', "log_std_final": '"$LOG_STD_FINAL"
fi
RECIPE='{"n_steps": 2000, "filter_kwargs": {'"$ROWS"'}, "cost_limit": '"$COST_LIMIT"$EXTRA'}'
mkdir -p "benchmarks/results/$TAG" "out/$TAG"
run() {  # algo seed kwargs
    local out="out/$TAG/$1_s$2"
    local starts=()
    if [ -n "$START_STATES" ]; then starts=(--start-states "$START_STATES"); fi
    "$PY" -m sb3_ext.cli train --algo "$1" --seed "$2" --timesteps "$TIMESTEPS" \
        --net-arch 64,64 --algo-kwargs "$3" --env-kwargs "$ENV_KWARGS" \
        --out "$out" --no-tensorboard \
        "${starts[@]}" >/dev/null
    "$PY" -m sb3_ext.cli evaluate "$out/model.zip" --no-filter --episodes 200 \
        --env-kwargs '{}' --seed-base 10000 --json "benchmarks/results/$TAG/$1_s$2.json" >/dev/null
}
for s in "$@"; do
    for algo in $ALGOS; do
        if [ "$algo" = saporm ]; then kwargs=$RECIPE; else kwargs='{}'; fi
        run "$algo" "$s" "$kwargs" &
    done
    wait
done
