# rl-baselines3-zoo hyperparameters of sb3-contrib's TRPO on the pcbf-sb3 envs
# (unfiltered).
# python -m rl_zoo3.train --algo trpo --env RampMerge-v0 --gym-packages envs \
#     -conf sb3_ext/hyperparams/trpo.yml
# Filtered variant: trpo_pcbf.yml; see docs/zoo.md.
RampMerge-v0: &ramp
  n_timesteps: 60000
  policy: MlpPolicy
  n_steps: 512
  batch_size: 128
  policy_kwargs: "dict(net_arch=[64, 64])"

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
