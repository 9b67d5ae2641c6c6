"""The demo's figures reproduce on a fresh machine: pinned set-up, seeded runs.

``scripts/setup.sh`` installs every distribution from ``requirements/*.lock``;
README's demo table is only the table a new user gets if (1) the environment
holds exactly those versions and (2) a seeded demo-shaped run gives the same
numbers as when the reference was stored. The reference is
``tests/data/demo_reference.json``; regenerate it (after a deliberate change of
behaviour, with the reason in the commit) with
``PCBF_UPDATE_REFERENCE=1 scripts/test.sh tests/sb3_ext/test_reproducible.py``.
"""

from __future__ import annotations

import json
import math
import os
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

from sb3_ext.experiments import compare as cmp
from sb3_ext.experiments.compare import CompareConfig, build_jobs
from sb3_ext.experiments.config import EvalConfig

ROOT = Path(__file__).resolve().parents[2]
LOCKS = ROOT / "requirements"
REFERENCE = ROOT / "tests" / "data" / "demo_reference.json"


def _pins(path: Path) -> dict[str, str]:
    pins = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            name, version = line.split("==")
            pins[canonicalize_name(name)] = version
    return pins


def _installed(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def test_runtime_lock_is_inside_pyproject_ranges_and_in_dev_lock() -> None:
    runtime, dev = _pins(LOCKS / "runtime.lock"), _pins(LOCKS / "dev.lock")
    assert runtime["torch"] == "2.13.0"  # the CPU wheel; see constraints.txt
    for name, version in runtime.items():
        assert dev.get(name) == version, name
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    for text in project["dependencies"]:
        req = Requirement(text)
        name = canonicalize_name(req.name)
        assert name in runtime, f"{name} missing from runtime.lock"
        assert Version(runtime[name]) in req.specifier, (name, runtime[name])


#: Outside the environment scripts/setup.sh made, other versions are expected.
locked_env = pytest.mark.skipif(
    not (Path(sys.prefix) / ".pcbf-dev").exists(),
    reason="not the environment scripts/setup.sh made from requirements/dev.lock",
)


@locked_env
def test_environment_holds_exactly_the_locked_versions() -> None:
    wrong = {}
    for name, version in _pins(LOCKS / "dev.lock").items():
        have = _installed(name)
        if have is None or Version(have).public != version:
            wrong[name] = (version, have)
    assert not wrong, f"locked vs installed: {wrong}"


def _demo_shaped_run() -> list[dict[str, Any]]:
    """The demo's code path (PPO and SAPORM, 64-64 nets, shared evaluation
    seeds, unfiltered and filtered), shortened to seconds."""
    cfg = CompareConfig(
        env_id="RampMerge-v0",
        algos=("ppo", "saporm"),
        seeds=(0,),
        timesteps=1024,
        eval_config=EvalConfig(episodes=2),
        algo_kwargs={"ppo": {"n_steps": 512, "batch_size": 64, "n_epochs": 2}},
        policy_kwargs={"net_arch": [64, 64]},
    )
    rows = []
    for job in build_jobs(cfg):
        rows.extend(cmp.run_job(job.to_dict())["rows"])
    frame = pd.DataFrame(rows).drop(columns=list(cmp.WALL_TIME_FIELDS))
    return json.loads(frame.to_json(orient="records", double_precision=15))


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        # The table prints 2-3 decimals. 1e-6 relative: same-machine reruns
        # agree to the JSON round trip, but torch's CPU kernels differ between
        # machines in their last bits (1e-8 apart on another 2-core machine).
        return (math.isnan(a) and math.isnan(b)) or math.isclose(
            a, b, rel_tol=1e-6, abs_tol=1e-12
        )
    return a == b


@locked_env
def test_demo_shaped_run_matches_the_stored_reference() -> None:
    rows = _demo_shaped_run()
    if os.environ.get("PCBF_UPDATE_REFERENCE") == "1":
        REFERENCE.parent.mkdir(parents=True, exist_ok=True)
        REFERENCE.write_text(json.dumps(rows, indent=1, sort_keys=True) + "\n")
    reference = json.loads(REFERENCE.read_text())
    assert len(rows) == len(reference)
    for got, want in zip(rows, reference, strict=True):
        assert got.keys() == want.keys()
        diff = {k: (got[k], want[k]) for k in want if not _same(got[k], want[k])}
        assert not diff, f"{want.get('algo')}/{want.get('filter')}: {diff}"
