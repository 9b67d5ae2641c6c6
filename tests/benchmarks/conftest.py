"""Fixtures for the benchmarks' smoke tests: a benchmark script as a module."""

from __future__ import annotations

import importlib.util
import os
import sys
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"
# The scripts import their shared helpers (benchmarks/_common.py) as a
# sibling module, as when run as ``python benchmarks/<name>.py``.
sys.path.insert(0, str(BENCHMARKS))


@pytest.fixture(scope="session")
def load_benchmark() -> Callable[[str], ModuleType]:
    """``load(name)``: the script ``benchmarks/<name>.py`` as a module (the
    folder is not a package)."""

    def load(name: str) -> ModuleType:
        spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
        if spec is None or spec.loader is None:
            raise FileNotFoundError(BENCHMARKS / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        # Registered, so its functions pickle for a benchmark's process pool.
        sys.modules[name] = module
        spec.loader.exec_module(module)
        return module

    return load
