"""HighwayRampMerge-v0: on-ramp merging in highway-env with reactive IDM/MOBIL hosts.

See :mod:`envs.highway_merge.env` for the scenario and ``docs/highway.md``.

Modules
-------
config
    :class:`HighwayRampMergeConfig`, the env's parameters.
keys
    highway-env's configuration keys and their translation to config fields.
road
    The road's geometry and the path the ego's lane keeping follows.
vehicles
    The lane-kept ego, its action type, the spawn of ego and hosts.
safety
    The safety state the filter sees.
env
    :class:`HighwayRampMergeEnv`.
"""

import os

# pygame prints a banner on import unless told not to ("nothing prints unless
# asked"); highway-env imports it, so this comes before every submodule.
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

from .config import HighwayRampMergeConfig
from .env import HighwayRampMergeEnv

__all__ = ["HighwayRampMergeConfig", "HighwayRampMergeEnv"]
