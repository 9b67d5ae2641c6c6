"""stable-baselines3 glue: PCBFWrapper, the batched VecEnv filter, the safety
callback, the SAPORM and PPO-Lagrangian algorithms, saved-state starts, and
the filter's distillation into a policy.

Names are imported lazily so ``import sb3_ext`` stays cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "PCBFWrapper": "sb3_ext.wrappers",
    "InterventionCost": "sb3_ext.wrappers",
    "PCBFVecEnvFilter": "sb3_ext.wrappers",
    "SafetyLoggingCallback": "sb3_ext.callbacks",
    "SAPORM": "sb3_ext.saporm",
    "PPOLagrangian": "sb3_ext.ppo_lagrangian",
    "StartStateSampler": "sb3_ext.start_states",
    "SavedStateStarts": "sb3_ext.start_states",
    "distill_filter": "sb3_ext.distill",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'sb3_ext' has no attribute {name!r}")
