"""The demo's figures reproduce on a fresh machine: pinned set-up, seeded runs.

``scripts/setup.sh`` installs every distribution from ``requirements/*.lock``;
README's demo table is only the table a new user gets if (1) the environment
holds exactly those versions and (2) a seeded demo-shaped run gives the same
numbers as when the reference was stored. The reference is
``tests/data/demo_reference.json``; regenerate it (after a deliberate change of
behaviour, with the reason in the commit) with
``PCBF_UPDATE_REFERENCE=1 scripts/test.sh tests/sb3_ext/test_reproducible.py``.

Training amplifies last-bit differences of torch's CPU kernels (AVX2 vs
AVX-512, MKL's code paths on Intel vs AMD): the same seeded run on two machine
types gives two policies (measured: 551 vs 558 steps in one SAPORM row). The
reference therefore holds one entry per *torch arithmetic fingerprint*, a hash
of a small float32 training computation using the demo's kernels. A machine
whose fingerprint has an entry must reproduce it; one without an entry must at
least reproduce its own run (two runs, equal), and recording adds its entry.
"""

from __future__ import annotations

import hashlib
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


def torch_arithmetic_fingerprint() -> str:
    """Hash of a tiny seeded float32 training run (linear layers, tanh, a
    Gaussian log-likelihood, Adam; one thread, as training uses): equal on two
    machines only if torch's CPU kernels give them bit-equal results."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        gen = torch.Generator().manual_seed(0)
        net = torch.nn.Sequential(
            torch.nn.Linear(11, 64),
            torch.nn.Tanh(),
            torch.nn.Linear(64, 64),
            torch.nn.Tanh(),
            torch.nn.Linear(64, 1),
        )
        with torch.no_grad():
            for param in net.parameters():
                param.copy_(torch.randn(param.shape, generator=gen) * 0.3)
        log_std = torch.nn.Parameter(torch.zeros(1))
        opt = torch.optim.Adam([*net.parameters(), log_std], lr=3e-4)
        x, y = torch.randn(256, 11, generator=gen), torch.randn(256, 1, generator=gen)
        for _ in range(20):
            dist = torch.distributions.Normal(net(x), log_std.exp())
            loss = -dist.log_prob(y).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        blob = b"".join(p.detach().numpy().tobytes() for p in net.parameters())
    finally:
        torch.set_num_threads(threads)
    return hashlib.sha256(blob).hexdigest()[:16]


def _diff(rows: list[dict[str, Any]], reference: list[dict[str, Any]]) -> list[str]:
    if len(rows) != len(reference):
        return [f"{len(rows)} rows vs {len(reference)}"]
    out = []
    for got, want in zip(rows, reference, strict=True):
        if got.keys() != want.keys():
            out.append(f"keys {sorted(got.keys() ^ want.keys())}")
            continue
        diff = {k: (got[k], want[k]) for k in want if not _same(got[k], want[k])}
        if diff:
            out.append(f"{want.get('algo')}/{want.get('filter')}: {diff}")
    return out


def test_the_fingerprint_is_stable_and_sees_a_changed_bit() -> None:
    import torch

    first = torch_arithmetic_fingerprint()
    assert first == torch_arithmetic_fingerprint()
    # A learning rate 8 float32 ulps larger changes the hash: it sees last-bit changes.
    adam = torch.optim.Adam
    try:
        torch.optim.Adam = lambda params, lr: adam(params, lr=lr * (1 + 2**-20))  # type: ignore[assignment,misc]
        assert torch_arithmetic_fingerprint() != first
    finally:
        torch.optim.Adam = adam  # type: ignore[misc]


@locked_env
def test_demo_shaped_run_matches_the_stored_reference() -> None:
    rows = _demo_shaped_run()
    fingerprint = torch_arithmetic_fingerprint()
    entries = json.loads(REFERENCE.read_text())["references"]
    mine = [e for e in entries if e["torch_arithmetic"] == fingerprint]
    if os.environ.get("PCBF_UPDATE_REFERENCE") == "1":
        import torch

        entry = {
            "torch_arithmetic": fingerprint,
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "rows": rows,
        }
        others = [e for e in entries if e["torch_arithmetic"] != fingerprint]
        text = json.dumps({"references": [*others, entry]}, indent=1, sort_keys=True)
        REFERENCE.write_text(text + "\n")
        mine = [entry]
    if mine:
        problems = _diff(rows, mine[0]["rows"])
        assert not problems, problems
    else:
        # No entry for this machine's arithmetic: its own rerun must agree.
        problems = _diff(rows, _demo_shaped_run())
        assert not problems, f"two seeded runs differ on one machine: {problems}"
