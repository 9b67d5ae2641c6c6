"""Fixtures for the sb3_ext tests: the package's toy envs (:mod:`envs.toy`)."""

from __future__ import annotations

import os

import pytest

from envs.toy import CostToyEnv, LeaderFollowEnv, NoSafetyEnv

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")


@pytest.fixture
def leader_env_cls() -> type[LeaderFollowEnv]:
    """The 1-D leader-following env class (implements ``safety_state()``)."""
    return LeaderFollowEnv


@pytest.fixture
def no_safety_env_cls() -> type[NoSafetyEnv]:
    """An env class without ``safety_state()``."""
    return NoSafetyEnv


@pytest.fixture
def cost_env_cls() -> type[CostToyEnv]:
    """A toy env with a known per-step cost."""
    return CostToyEnv
