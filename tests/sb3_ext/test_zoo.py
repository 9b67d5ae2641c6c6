"""rl-baselines3-zoo integration: shipped hyperparameters, SAPORM in ALGOS, and
one tiny zoo training per path (rl_zoo3's own command, the sb3_ext.zoo entry)."""

from __future__ import annotations

import pytest
import yaml

import envs
from sb3_ext import zoo

rl_zoo3 = pytest.importorskip("rl_zoo3")

ALGOS = ("ppo", "sac", "trpo", "saporm")


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("filtered", [False, True])
def test_shipped_hyperparams_cover_every_env(algo, filtered):
    if algo == "saporm" and filtered:
        with pytest.raises(FileNotFoundError, match="saporm_pcbf"):
            zoo.hyperparams_path(algo, filtered=True)
        return
    params = yaml.safe_load(zoo.hyperparams_path(algo, filtered=filtered).read_text())
    ids = {*envs.ENV_IDS, *(f"pcbf/{e}" for e in envs.HIGHWAY_ENV_IDS)}
    assert set(params) == ids
    for env_id, hp in params.items():
        assert hp["policy"] == "MlpPolicy" and int(hp["n_timesteps"]) > 0, env_id
        assert eval(hp["policy_kwargs"])["net_arch"] == [64, 64]
        assert hp.get("env_wrapper") == ("sb3_ext.PCBFWrapper" if filtered else None)
        # The unfiltered PPO/SAC/TRPO files are vanilla; SAPORM logs safety.
        logs = filtered or algo == "saporm"
        assert hp.get("callback") == ("sb3_ext.SafetyLoggingCallback" if logs else None)


def test_register_adds_saporm_to_the_zoo():
    from rl_zoo3.utils import ALGOS as ZOO_ALGOS

    from sb3_ext.saporm import SAPORM

    algos = zoo.register()
    assert algos is ZOO_ALGOS and ZOO_ALGOS["saporm"] is SAPORM
    assert zoo.register()["saporm"] is SAPORM  # idempotent
    assert {"ppo", "sac", "trpo"} <= set(ZOO_ALGOS)


def test_usage_errors():
    assert zoo.main(["fly"]) == 2
    assert zoo.main([]) == 2
    assert zoo._with_default_conf(["--algo", "trpo"])[-1].endswith("trpo.yml")
    assert zoo._with_default_conf(["-conf", "x.yml"]) == ["-conf", "x.yml"]


def _saved_hyperparams(run) -> dict:
    """The zoo's ``config.yml`` of a run (an OrderedDict it dumps with tags;
    the zoo reads it back with yaml's UnsafeLoader too, and we just wrote it)."""
    text = (run / "RampMerge-v0" / "config.yml").read_text()
    return dict(yaml.load(text, Loader=yaml.UnsafeLoader))


_TINY = ["-n", "128", "--eval-freq", "-1", "--seed", "0", "--device", "cpu"]
_TINY += ["--num-threads", "1", "--hyperparams", "n_steps:64", "batch_size:32"]
_TINY += ["policy_kwargs:dict(net_arch=[8])"]


def test_tiny_zoo_training_saporm_through_the_entry_point(tmp_path, monkeypatch):
    from sb3_ext.saporm import SAPORM

    monkeypatch.chdir(tmp_path)
    # No -conf: the entry point uses the shipped saporm.yml.
    code = zoo.main(
        ["train", "--algo", "saporm", "--env", "RampMerge-v0", "-f", "logs", *_TINY]
    )
    assert code == 0
    run = tmp_path / "logs" / "saporm" / "RampMerge-v0_1"
    model = SAPORM.load(run / "RampMerge-v0.zip", device="cpu")
    assert model.num_timesteps >= 128 and model.n_steps == 64
    saved = _saved_hyperparams(run)
    assert saved["callback"] == "sb3_ext.SafetyLoggingCallback"


def test_tiny_zoo_training_ppo_filtered_with_rl_zoo3_train(tmp_path, monkeypatch):
    """`python -m rl_zoo3.train --algo ppo --gym-packages envs -conf ..._pcbf.yml`
    trains through the PCBFWrapper and logs the safety metrics."""
    import rl_zoo3.train
    from stable_baselines3 import PPO

    conf = str(zoo.hyperparams_path("ppo", filtered=True))
    argv = ["rl_zoo3.train", "--algo", "ppo", "--env", "RampMerge-v0"]
    argv += ["--gym-packages", "envs", "-conf", conf, "-f", str(tmp_path), *_TINY]
    monkeypatch.setattr("sys.argv", argv)
    rl_zoo3.train.train()
    run = tmp_path / "ppo" / "RampMerge-v0_1"
    model = PPO.load(run / "RampMerge-v0.zip", device="cpu")
    assert model.num_timesteps >= 128
    saved = _saved_hyperparams(run)
    assert saved["env_wrapper"] == "sb3_ext.PCBFWrapper"
