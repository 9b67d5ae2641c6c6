# rl-baselines3-zoo hyperparameters of SAPORM on the pcbf-sb3 envs.
# SAPORM is not one of the zoo's algorithms: run it through the entry point that
# adds it to rl_zoo3's ALGOS (docs/zoo.md):
# python -m sb3_ext.zoo train --algo saporm --env RampMerge-v0 \
#     -conf sb3_ext/hyperparams/saporm.yml
# SAPORM trains unfiltered (its update holds the CBF constraints itself; the
# filter is for deployment), so there is no *_pcbf variant: the
# SafetyLoggingCallback logs the same safety/* metrics as the filtered runs.
# Its CBF settings are the filter's defaults (r_safe 8 m, alpha 0.75, eta 0.99),
# as in `pcbf train --algo saporm`.
RampMerge-v0: &ramp
  n_timesteps: 60000
  policy: MlpPolicy
  n_steps: 512
  batch_size: 128
  policy_kwargs: "dict(net_arch=[64, 64])"
  callback: sb3_ext.SafetyLoggingCallback

RampMerge2D-v0:
  <<: *ramp

RampMergeMulti-v0:
  <<: *ramp
  n_timesteps: 100000

HighwayRampMerge-v0:
  <<: *ramp
  n_timesteps: 50000

NGSIMMerge-v0:
  <<: *ramp
  n_timesteps: 50000

# Needs the sumo extra (pip install "pcbf-sb3[sumo]"; docs/sumo.md).
SumoRampMerge-v0:
  <<: *ramp
  n_timesteps: 30000

# highway-env's own envs behind the adapter (envs.highway_adapter; the
# throttle-only action, highway-env's lane keeping; docs/highway.md).
pcbf/highway-v0: &highway_env
  <<: *ramp
  n_timesteps: 50000

pcbf/highway-fast-v0:
  <<: *highway_env

pcbf/merge-v0:
  <<: *highway_env

pcbf/roundabout-v0:
  <<: *highway_env

pcbf/intersection-v0:
  <<: *highway_env

pcbf/racetrack-v0:
  <<: *highway_env

pcbf/exit-v0:
  <<: *highway_env
