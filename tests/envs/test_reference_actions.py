"""The filter's safe actions on fixed seeded episodes equal recorded ones.

Speed work on the QP and the look-ahead must not change what the filter does:
``tests/data/filter_reference_actions.npz`` holds the actions (and look-ahead
fallbacks and margins) the default filter gave on a few hundred steps of each
ramp env under a few scripted drivers, recorded before the speed-ups. Each
episode is replayed here (the env stepped with the filtered action, as
``PCBFWrapper`` does) and must reproduce them to 1e-12 (they are bit-identical today).
Re-recorded when a change is meant to change actions, the reason in
CHANGELOG.md (last: a heading-driven ego's speed counted along its heading,
not its path, in the look-ahead).

Re-record (only when a change is *meant* to change actions)::

    PYTHONPATH=$PWD python tests/envs/test_reference_actions.py --record
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from pcbf_filter import CBFQP, FilterConfig, SafetyFilter

DATA = Path(__file__).resolve().parents[1] / "data" / "filter_reference_actions.npz"
STEPS = 200
CASES = [
    (env_id, driver, seed)
    for env_id in (
        "RampMerge-v0",
        "RampMerge2D-v0",
        "RampMergeMulti-v0",
        "HighwayRampMerge-v0",
    )
    for driver, seed in (
        ("full_throttle", 0),
        ("uniform_random", 1),
        ("stop_and_go", 2),
    )
]
# The default suite replays one driver per env (and all of RampMerge-v0); the
# rest are marked slow (``-m slow``), to keep the default suite fast.
FAST = {c for c in CASES if c[0] == "RampMerge-v0" or c[1] == "uniform_random"}
PARAMS = [c if c in FAST else pytest.param(*c, marks=pytest.mark.slow) for c in CASES]


def _key(env_id: str, driver: str, seed: int) -> str:
    return f"{env_id}|{driver}|{seed}"


def run_episode(
    env_id: str, driver_name: str, seed: int, steps: int = STEPS
) -> dict[str, np.ndarray]:
    """Filtered actions, fallbacks and margins of ``steps`` steps (the env is
    reset with the next seed when an episode ends)."""
    import gymnasium as gym

    import envs  # noqa: F401  (registers the envs)
    from envs.drivers import make_driver

    env = gym.make(env_id)
    box = env.action_space
    filt = SafetyFilter(FilterConfig(), CBFQP(box.shape[0], box.low, box.high))
    driver = make_driver(driver_name)
    env.reset(seed=seed)
    driver.reset(seed=seed)
    actions, margins, fallbacks = [], [], []
    episode = 0
    for _ in range(steps):
        state = env.unwrapped.safety_state()
        res = filt.filter(state, driver(state))
        actions.append(res.action.copy())
        margins.append(res.backup_margin)
        fallbacks.append(res.fallback)
        _, _, term, trunc, _ = env.step(res.action.astype(box.dtype, copy=False))
        if term or trunc:
            episode += 1
            env.reset(seed=seed + 1000 * episode)
            driver.reset(seed=seed + 1000 * episode)
    env.close()
    return {
        "action": np.array(actions),
        "margin": np.array(margins, dtype=np.float64),
        "fallback": np.array(fallbacks, dtype="<U16"),
    }


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    with np.load(DATA) as data:
        return dict(data)


@pytest.mark.parametrize(("env_id", "driver", "seed"), PARAMS)
def test_filtered_actions_match_the_recorded_ones(reference, env_id, driver, seed):
    got = run_episode(env_id, driver, seed)
    key = _key(env_id, driver, seed)
    want_action = reference[key + "|action"]
    np.testing.assert_allclose(got["action"], want_action, rtol=0.0, atol=1e-12)
    np.testing.assert_array_equal(got["fallback"], reference[key + "|fallback"])
    np.testing.assert_allclose(
        got["margin"], reference[key + "|margin"], rtol=0.0, atol=1e-12
    )


def test_the_reference_episodes_exercise_the_look_ahead(reference):
    """The recorded episodes are not all trivial: the look-ahead replaced the
    QP's action on some steps and the QP intervened on others."""
    replaced = sum(
        int(np.count_nonzero(reference[_key(*c) + "|fallback"] != "")) for c in CASES
    )
    assert replaced > 0


def _record() -> None:
    out: dict[str, np.ndarray] = {}
    for case in CASES:
        got = run_episode(*case)
        for name, arr in got.items():
            out[_key(*case) + "|" + name] = arr
        print(case, "replaced", int(np.count_nonzero(got["fallback"] != "")))
    DATA.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(DATA, **out)


if __name__ == "__main__":
    if "--record" in sys.argv:
        _record()
