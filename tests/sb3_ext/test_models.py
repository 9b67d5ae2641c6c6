"""The shipped models in ``models/``: they load, act on raw observations, and
``pcbf evaluate`` reproduces the figures on their cards."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401  (registers the ids)

MODELS = Path(__file__).resolve().parents[2] / "models"
NAMES = (
    "saporm_rampmerge_20kmh",
    "saporm_rampmerge_30kmh",
    "saporm_rampmerge_40kmh",
    "ppo_rampmerge_40kmh",
    "saporm_distilled_rampmerge_20kmh",
    "saporm_distilled_rampmerge_30kmh",
    "saporm_distilled_rampmerge_40kmh",
)


def _card(name: str) -> dict:
    return json.loads((MODELS / f"{name}.json").read_text())


@pytest.mark.parametrize("name", NAMES)
def test_model_loads_with_its_class_and_acts_on_raw_observations(name):
    from stable_baselines3 import PPO

    from sb3_ext import SAPORM

    card = _card(name)
    cls = {"saporm": SAPORM, "ppo": PPO}[card["algo"]]
    model = cls.load(MODELS / f"{name}.zip", device="cpu")
    env = gym.make("RampMerge-v0", **card["env_kwargs"])
    assert card["env_kwargs"]["host_speed_kmh"] == float(name.split("_")[-1][:-3])
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == env.action_space.shape
    assert np.all(np.isfinite(action))
    for key in ("command", "commit", "evaluate_command", "evaluation"):
        assert key in card["card"]


@pytest.mark.parametrize("name", NAMES)
def test_pcbf_evaluate_reproduces_the_card(name, tmp_path, capsys):
    from sb3_ext.cli import main

    card = _card(name)
    ev = card["card"]["evaluation"]
    out = tmp_path / "ev.json"
    args = card["card"]["evaluate_command"].split()[2:]  # after "pcbf evaluate"
    args[0] = str(MODELS / Path(args[0]).name)
    assert main(["evaluate", *args, "--json", str(out)]) == 0
    got = json.loads(out.read_text())
    assert got["filtered"] is False
    assert got["episodes"] == ev["episodes"]
    for key, value in ev.items():
        if key in ("filtered", "episodes", "seed_base"):
            continue
        if value is None:  # NaN (e.g. no merge) is written as null
            assert got[key] is None, key
        elif key.endswith("_rate"):  # counts of episodes or steps: exact
            assert got[key] == value, key
        else:
            # Sums and means of floats to 1e-6: torch's CPU kernels differ
            # between machines in their last bits (the cards' machine and
            # another 2-core one: returns 1e-9 to 5e-9 apart).
            assert got[key] == pytest.approx(value, rel=1e-6, abs=1e-12), key


@pytest.mark.parametrize("speed", (20, 30, 40))
def test_a_distilled_model_names_its_source_and_keeps_its_settings(speed):
    card = _card(f"saporm_distilled_rampmerge_{speed}kmh")
    distilled = card["card"]["distilled"]
    source = _card(Path(distilled["source"]).stem)
    assert Path(distilled["source"]).stem == f"saporm_rampmerge_{speed}kmh"
    assert distilled["teacher_r_safe"] > card["env_kwargs"].get("r_safe", 8.0)
    for key in ("algo", "algo_kwargs", "env_kwargs", "policy_kwargs", "seed"):
        assert card[key] == source[key], key
    assert card["model_sha256"] != source["model_sha256"]


def test_offline_ngsim_model_reproduces_its_card():
    """``models/saporm_ngsim_offline.zip``: rolled out again over the test split
    (``benchmarks/ngsim_offline.py``'s evaluation), it gives its card's figures."""
    import hashlib

    from sb3_ext import SAPORM
    from sb3_ext.experiments.offline import evaluate_offline

    card = _card("saporm_ngsim_offline")
    path = MODELS / "saporm_ngsim_offline.zip"
    assert hashlib.sha256(path.read_bytes()).hexdigest() == card["model_sha256"]
    model = SAPORM.load(path, device="cpu")
    _, got = evaluate_offline(model, env_kwargs=card["env_kwargs"])
    for key, value in card["card"]["evaluation"].items():
        if isinstance(value, float):
            assert got[key] == pytest.approx(value, rel=1e-6, abs=1e-9), key
        else:  # counts and None: exact
            assert got[key] == value, key
