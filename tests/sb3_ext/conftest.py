"""Fixtures for the sb3_ext tests: the package's toy envs (:mod:`envs.toy`)."""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import pytest

from envs.toy import CostToyEnv, LeaderFollowEnv, NoSafetyEnv

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


@pytest.fixture(scope="session")
def load_benchmark() -> Callable[[str], ModuleType]:
    """``load(name)``: the script ``benchmarks/<name>.py`` as a module (the
    folder is not a package)."""

    def load(name: str) -> ModuleType:
        spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load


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
