"""RampMerge: a fast pure-numpy ramp-merging environment (paper sec. 3.1, 4.1).

``RampMerge-v0``, ``RampMerge2D-v0`` and ``RampMergeMulti-v0``; see
:mod:`envs.ramp_merge.env` for the dynamics and ``docs/envs.md`` for the
geometry and the observation layout.

Modules
-------
config
    :class:`RampMergeConfig`, the env's parameters.
state
    :class:`RampMergeState`, snapshots and their restore.
safety
    The action map and the safety state the filter sees.
spawn
    The initial-state distribution and the respawn of hosts.
env
    :class:`RampMergeEnv`: dynamics, reward, observation, rendering.
policies
    :func:`hold_speed_action` and :func:`conflict_shares` of fixed policies.
"""

from .config import RampMergeConfig
from .env import RampMergeEnv
from .policies import conflict_shares, hold_speed_action
from .state import RampMergeState

__all__ = [
    "RampMergeConfig",
    "RampMergeEnv",
    "RampMergeState",
    "conflict_shares",
    "hold_speed_action",
]
