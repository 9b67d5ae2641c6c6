"""The ``pcbf train / evaluate / compare / demo`` commands, in-process."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pandas as pd
import pytest

from sb3_ext.cli import main
from sb3_ext.experiments.compare import ROW_FIELDS

os.environ.setdefault("OMP_NUM_THREADS", "1")

# Short episodes keep evaluation (and the extra plots' episodes) cheap.
TINY_NET = ["--net-arch", "16", "--env-kwargs", '{"max_episode_steps": 40}']
PPO_TINY = '{"n_steps": 64, "batch_size": 32, "n_epochs": 1}'
SAP_TINY = {"n_steps": 64, "batch_size": 32, "n_critic_updates": 2}


def test_help_lists_experiment_commands(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("train", "evaluate", "compare", "demo"):
        assert cmd in out


def test_train_evaluate_compare_end_to_end(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model_dir = tmp_path / "ppo"
    rc = main(
        ["train", "--algo", "ppo", "--filter", "--seed", "1", "--timesteps", "128",
         "--out", str(model_dir), "--algo-kwargs", PPO_TINY, *TINY_NET]
    )  # fmt: skip
    assert rc == 0
    assert (model_dir / "model.zip").is_file()
    saved = json.loads((model_dir / "model.json").read_text())
    assert saved["algo"] == "ppo" and saved["filter"] is True and saved["seed"] == 1
    assert any((model_dir / "tb").rglob("events.out.tfevents.*"))
    episodes = pd.read_csv(model_dir / "episodes.csv")
    assert list(episodes.columns)[:4] == ["timesteps", "episode", "return", "cost"]
    capsys.readouterr()

    metrics_json = tmp_path / "metrics.json"
    rc = main(
        ["evaluate", str(model_dir / "model.zip"), "--filter", "--episodes", "1",
         "--json", str(metrics_json)]
    )  # fmt: skip
    assert rc == 0
    out = capsys.readouterr().out
    assert "| intervention_rate |" in out and "PCBF" in out
    metrics = json.loads(metrics_json.read_text())
    assert 0.0 <= metrics["intervention_rate"] <= 1.0

    out_dir = tmp_path / "cmp"
    rc = main(
        ["compare", "--env", "RampMerge-v0", "--algos", "ppo,saporm", "--seeds", "1",
         "--timesteps", "128", "--episodes", "1", "--jobs", "1", "--out", str(out_dir),
         "--quiet", *TINY_NET,
         "--algo-kwargs", json.dumps({"ppo": json.loads(PPO_TINY), "saporm": SAP_TINY})]
    )  # fmt: skip
    assert rc == 0
    table = capsys.readouterr().out
    assert table.startswith("| algo | filter |")
    df = pd.read_csv(out_dir / "results.csv")
    assert list(df.columns) == list(ROW_FIELDS)
    assert sorted(zip(df["algo"], df["filter"], strict=True)) == [
        ("ppo", False), ("ppo", True), ("saporm", False), ("saporm", True)
    ]  # fmt: skip
    # SAPORM: one training, deployed twice; baselines train as they deploy.
    sap = df[df["algo"] == "saporm"]
    assert not sap["train_filter"].any()
    assert sap["train_wall_time_s"].nunique() == 1
    ppo = df[df["algo"] == "ppo"]
    assert (ppo["train_filter"] == ppo["filter"]).all()
    assert df.loc[~df["filter"], "intervention_rate"].isna().all()
    assert df.loc[df["filter"], "intervention_rate"].between(0, 1).all()
    md = (out_dir / "results.md").read_text()
    assert table.strip() in md
    pngs = sorted(p.name for p in out_dir.glob("*.png"))
    assert {"learning_curves.png", "metrics.png", "episode_saporm_filtered.png"} <= set(
        pngs
    )
    assert {"host_speed.png", "alpha_study.png"} <= set(pngs)


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["train", "--algo", "dqn"], "dqn"),
        (["train", "--algo", "ppo", "--env", "NoSuchEnv-v0"], "NoSuchEnv-v0"),
        (["compare", "--algos", "ppo,nope"], "nope"),
        (["compare", "--seeds", "x"], "--seeds"),
        (["compare", "--algo-kwargs", "{bad json"], "--algo-kwargs"),
        (["compare", "--ray-address", "1.2.3.4:6379"], "--ray-address"),
        (["train", "--algo", "ppo", "--net-arch", "a,b"], "--net-arch"),
        (["train", "--algo", "ppo", "--eta", "1.5"], "eta"),
        (["compare", "--jobs", "0"], "--jobs"),
        (["evaluate", "/no/such/model.zip"], "/no/such/model.zip"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(
    argv: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    if argv[0] in ("train", "compare"):
        argv = [*argv, "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    err = _one_error_line(capsys)
    assert err.startswith(f"pcbf {argv[0]}: error:") and needle in err


@pytest.mark.parametrize("command", ["train", "compare", "demo"])
def test_unwritable_out_dir_exit_2(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    argv: list[Any] = [command, "--out", str(blocker / "sub")]
    if command == "train":
        argv += ["--algo", "ppo"]
    assert main(argv) == 2
    err = _one_error_line(capsys)
    assert "--out" in err and "cannot write" in err
