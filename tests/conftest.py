"""Suite-wide test settings."""

import os
import sys

import pytest
from hypothesis import HealthCheck, settings

# Reproducible property tests in CI: the same examples every run.
settings.register_profile(
    "ci",
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile("dev", deadline=None)
settings.load_profile("ci" if os.environ.get("CI") else "dev")

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


@pytest.fixture(autouse=True)
def _idm_defaults():
    """highway-env's intersection-v0 changes IDMVehicle's class parameters for
    the whole process (its own side effect): after each test that loaded
    highway-env, put highway-env's values back, so no test sees another's."""
    yield
    if "highway_env" in sys.modules:
        from envs.highway_adapter.state import restore_idm_defaults

        restore_idm_defaults()
