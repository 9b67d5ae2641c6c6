"""SumoRampMerge-v0: the ramp merge in Eclipse SUMO (optional extra ``pcbf-sb3[sumo]``).

Importing this package does not import SUMO; creating the env without the
extra raises :class:`SumoNotInstalledError` (an ``ImportError``) naming it.
"""

from .env import SumoRampMergeConfig, SumoRampMergeEnv
from .runtime import SumoNotInstalledError, build_network

__all__ = [
    "SumoNotInstalledError",
    "SumoRampMergeConfig",
    "SumoRampMergeEnv",
    "build_network",
]
