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


# ---------------------------------------------------------------- hardening

PPO_ARGS = ["--algo", "ppo", "--timesteps", "128", "--algo-kwargs", PPO_TINY,
            "--no-tensorboard", *TINY_NET]  # fmt: skip


@pytest.fixture(scope="module")
def filtered_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny PPO trained through the filter (model.json: filter = true)."""
    out = tmp_path_factory.mktemp("ppo_filtered")
    assert main(["train", *PPO_ARGS, "--filter", "--out", str(out)]) == 0
    return out


def _strict_json(path: Path) -> Any:
    def reject(token: str) -> None:
        raise ValueError(f"not JSON: {token}")

    return json.loads(path.read_text(), parse_constant=reject)


def test_evaluate_deploys_the_filter_it_was_trained_with(
    filtered_model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    capsys.readouterr()
    as_trained = tmp_path / "missing" / "folder" / "m.json"  # folder created
    argv = ["evaluate", str(filtered_model / "model.zip"), "--episodes", "1"]
    assert main([*argv, "--json", str(as_trained)]) == 0
    assert "PCBF" in capsys.readouterr().out
    m = _strict_json(as_trained)
    assert m["filtered"] is True and 0.0 <= m["intervention_rate"] <= 1.0
    off = tmp_path / "off.json"
    assert main([*argv, "--no-filter", "--json", str(off)]) == 0
    assert ", no filter," in capsys.readouterr().out
    m = _strict_json(off)  # NaN rates are written as null
    assert m["filtered"] is False and m["intervention_rate"] is None
    assert off.stat().st_mode & 0o777 == 0o666 & ~_umask()


def test_evaluate_stochastic_samples_reproducibly(
    filtered_model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--stochastic`` samples the policy's actions, seeded per episode: the
    same figures twice (whatever the torch RNG was before), others than the
    deterministic action's; ``evaluate_agent`` leaves the caller's RNG as it
    was."""
    import torch

    from sb3_ext.experiments.config import EvalConfig
    from sb3_ext.experiments.evaluate import evaluate_agent
    from sb3_ext.experiments.train import load_model

    argv = ["evaluate", str(filtered_model / "model.zip"), "--episodes", "2"]
    argv += ["--no-filter"]
    runs = []
    for name, extra in (("a", ["--stochastic"]), ("b", ["--stochastic"]), ("d", [])):
        torch.manual_seed(len(runs))
        out = tmp_path / f"{name}.json"
        assert main([*argv, *extra, "--json", str(out)]) == 0
        runs.append(_strict_json(out))
    model, _ = load_model(filtered_model / "model.zip", None)
    torch.manual_seed(123)
    expected = torch.rand(1).item()
    torch.manual_seed(123)
    cfg = EvalConfig(episodes=1, deterministic=False)
    evaluate_agent(model, "RampMerge-v0", env_kwargs={"max_episode_steps": 40},
                   eval_config=cfg)  # fmt: skip
    assert torch.rand(1).item() == expected
    printed = capsys.readouterr().out
    assert printed.count("sampled actions") == 2
    drop = "eval_wall_time_s"
    same = {k: v for k, v in runs[0].items() if k != drop}
    assert same == {k: v for k, v in runs[1].items() if k != drop}
    assert runs[0]["mean_return"] != runs[2]["mean_return"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_mismatched_or_truncated_model_is_refused(
    filtered_model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    from stable_baselines3 import A2C

    from sb3_ext.experiments.train import make_env

    d = tmp_path / "m"
    shutil.copytree(filtered_model, d)
    # a write that stopped after model.zip: an A2C zip beside the PPO card
    A2C("MlpPolicy", make_env("RampMerge-v0"), device="cpu").save(d / "model.zip")
    capsys.readouterr()
    assert main(["evaluate", str(d / "model.zip"), "--episodes", "1"]) == 2
    err = _one_error_line(capsys)
    assert "does not match" in err and "model.json" in err
    # truncated zip without a card: one line instead of an AssertionError
    blob = (filtered_model / "model.zip").read_bytes()
    (d / "model.json").unlink()
    (d / "model.zip").write_bytes(blob[: len(blob) // 2])
    assert main(["evaluate", str(d / "model.zip"), "--algo", "ppo"]) == 2
    err = _one_error_line(capsys)
    assert str(d / "model.zip") in err and "error: Error" not in err


def test_wrong_algo_for_a_model_is_one_line(
    filtered_model: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    capsys.readouterr()
    assert main(["evaluate", str(filtered_model / "model.zip"), "--algo", "sac"]) == 2
    err = _one_error_line(capsys)
    assert "--algo" in err and "ppo" in err


def test_sb3_error_prefix_is_not_doubled(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"\x1b[31m\x00not a zip\xff")
    assert main(["evaluate", str(junk), "--algo", "ppo"]) == 2
    err = _one_error_line(capsys)
    assert "error: Error" not in err and str(junk) in err and err.isprintable()


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["train", "--algo", "ppo", "--timesteps", "-5"], "--timesteps"),
        (["train", "--algo", "ppo", "--eta", "1.5"], "--eta"),
        (["train", "--algo", "ppo", "--checkpoint-every", "0"], "--checkpoint-every"),
        (["compare", "--seeds", "0"], "--seeds"),
        (["compare", "--algos", "ppo", "--timesteps", "0"], "--timesteps"),
        (["compare", "--algos", "ppo", "--episodes", "-1"], "--episodes"),
        (["compare", "--algos", "ppo", "--eta", "2"], "--eta"),
        (["compare", "--algos", "ppo,nope"], "--algos"),
        (["demo", "--jobs", "0"], "--jobs"),
    ],
)
def test_rejected_arguments_leave_no_output_folder(
    argv: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "o"
    assert main([*argv, "--out", str(out)]) == 2
    err = _one_error_line(capsys)
    assert f"error: {needle}:" in err, err
    assert not out.exists()


def test_ngsim_garbage_is_escaped_in_the_cli(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    junk = tmp_path / "junk.txt"
    junk.write_bytes(b"\x1b[2J\xff\xfe\x07 a,b,c\n")
    argv = ["ngsim", "extract", str(junk), "--out", str(tmp_path / "d"), "--no-cache"]
    assert main(argv) == 2
    err = _one_error_line(capsys)
    assert err.isprintable() and "\x1b" not in err and "\ufffd" not in err


class _Interrupted(Exception):
    """Stands in for Ctrl-C (pytest reserves KeyboardInterrupt for itself)."""


def test_train_checkpoints_and_resumes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from sb3_ext.experiments import train as train_mod

    out = tmp_path / "run"
    argv = ["train", "--algo", "ppo", "--timesteps", "192", "--algo-kwargs",
            PPO_TINY, "--no-tensorboard", *TINY_NET, "--out", str(out),
            "--checkpoint-every", "64"]  # fmt: skip
    real = train_mod.EpisodeRecorderCallback._on_step

    def crash_at_150(self: Any) -> bool:
        if self.num_timesteps >= 150:
            raise _Interrupted
        return real(self)

    monkeypatch.setattr(train_mod.EpisodeRecorderCallback, "_on_step", crash_at_150)
    with pytest.raises(_Interrupted):
        main(argv)
    monkeypatch.undo()
    assert not (out / "model.zip").exists()
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == [
        "step_0000000128.json", "step_0000000128.zip"
    ]  # fmt: skip
    before = json.loads((out / "checkpoints" / "step_0000000128.json").read_text())
    capsys.readouterr()
    # another config cannot resume from it
    changed = [*argv[:4], "193", *argv[5:], "--resume"]
    assert main(changed) == 2
    assert "--resume" in _one_error_line(capsys)
    assert main([*argv, "--resume"]) == 0
    assert "resumed at 128" in capsys.readouterr().out
    from stable_baselines3 import PPO

    assert PPO.load(out / "model.zip").num_timesteps == 192
    log = pd.read_csv(out / "episodes.csv")
    n = len(before["episodes"])
    assert log["timesteps"].tolist()[:n] == [r["timesteps"] for r in before["episodes"]]
    assert log["timesteps"].is_monotonic_increasing


@pytest.mark.slow
def test_parallel_compare_ctrl_c_prints_one_line_exit_130(tmp_path: Path) -> None:
    """A real Ctrl-C (SIGINT to the process group) during a --jobs 2 compare."""
    import queue
    import signal
    import subprocess
    import sys
    import threading
    import time

    cmd = [sys.executable, "-m", "sb3_ext.cli", "compare", "--algos", "ppo",
           "--seeds", "1", "--timesteps", "200000", "--episodes", "1",
           "--jobs", "2", "--out", str(tmp_path / "cmp"), *TINY_NET]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        cmd, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True
    )
    lines: queue.Queue[str] = queue.Queue()

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.put(line)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    seen: list[str] = []
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and not any("training" in x for x in seen):
            try:
                seen.append(lines.get(timeout=1.0))
            except queue.Empty:
                pass
        time.sleep(1.0)  # the jobs are now inside model.learn
        os.killpg(proc.pid, signal.SIGINT)
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    reader.join(timeout=10)
    while not lines.empty():
        seen.append(lines.get())
    err = "".join(seen)
    assert any("training" in x for x in seen), err  # progress while jobs run
    assert rc == 130, err
    assert "Traceback" not in err and "AttributeError" not in err
    assert err.strip().splitlines()[-1] == "pcbf compare: interrupted"


def test_compare_progress_lines(capsys: pytest.CaptureFixture[str]) -> None:
    from sb3_ext.cli.compare import _Progress

    with _Progress(total=2, quiet=False, every=0.0) as p:
        p.step("a", 1, 100)
        p.step("a", 50, 100)
        p.done("a", False)
        p.step("a", 100, 100)  # a late report of a finished job is ignored
        p.done("b", True)
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "a: training 1/100 steps" and err[1] == "a: at 50/100 steps"
    assert err[2].startswith("[1/2] a done at") and err[3] == "[2/2] b resumed"
    assert len(err) == 4


def test_model_card_without_hash_still_loads(
    filtered_model: Path, tmp_path: Path
) -> None:
    import shutil

    from sb3_ext.experiments.train import load_model

    d = tmp_path / "old"
    shutil.copytree(filtered_model, d)
    card = json.loads((d / "model.json").read_text())
    assert len(card.pop("model_sha256")) == 64  # written by pcbf train
    (d / "model.json").write_text(json.dumps(card))  # a card from before hashes
    model, cfg = load_model(d / "model.zip")
    assert cfg is not None and cfg.algo == "ppo" and cfg.filter is True
    assert model.num_timesteps == 128


def test_disk_full_while_saving_is_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    real = os.fsync

    def full(fd: int) -> None:
        real(fd)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    out = tmp_path / "run"
    assert main(["train", *PPO_ARGS, "--out", str(out)]) == 2
    err = _one_error_line(capsys)
    assert "No space left on device" in err and str(out / "model.zip") in err
    assert not (out / "model.zip").exists()


def test_train_with_the_paper_preset(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--preset paper: 20-step training episodes from saved-state starts, the
    paper's rollout size and filter; explicit options override it."""
    out = tmp_path / "paper"
    rc = main(
        ["train", "--algo", "ppo", "--preset", "paper", "--filter", "--timesteps",
         "2000", "--out", str(out), "--no-tensorboard", "--net-arch", "16",
         "--algo-kwargs", '{"n_epochs": 1}', "--env-kwargs", '{"host_speed_kmh": 30}']
    )  # fmt: skip
    assert rc == 0
    card = json.loads((out / "model.json").read_text())
    cfg = card.get("config", card)
    assert cfg["preset"] == "paper"
    assert cfg["algo_kwargs"]["n_steps"] == 2000 and cfg["algo_kwargs"]["n_epochs"] == 1
    assert cfg["algo_kwargs"]["batch_size"] == 100
    assert cfg["policy_kwargs"] == {"net_arch": [16]}
    assert cfg["env_kwargs"] == {"desired_speed_kmh": 35.0, "host_speed_kmh": 30}
    fs = cfg["filter_settings"]
    paper = (1, 0.75, 0.01, "off")
    assert (fs["order"], fs["alpha"], fs["dt"], fs["lookahead"]) == paper
    episodes = pd.read_csv(out / "episodes.csv")
    # Training episodes are the preset's: at most 20 steps each (the ordinary
    # reset's episodes last hundreds).
    assert len(episodes) >= 2000 // 20 - 1
    capsys.readouterr()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--preset", "nope"], "--preset: must be one of 'paper'"),
        (["--preset", "paper", "--timesteps", "1000"], "--timesteps: the 'paper'"),
        (["--preset", "paper", "--algo", "sac"], "--algo: the 'paper' preset covers"),
    ],
)
def test_train_preset_rejects_bad_options(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    out = str(tmp_path / "x")
    args = ["train", "--algo", "ppo", "--timesteps", "2000", "--out", out]
    if "--algo" in extra:
        args[2] = extra[-1]
        extra = extra[:-2]
    assert main([*args, *extra]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_train_with_start_states(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--start-states: whole training episodes from the sampler's starts. All of
    them from the merge region here, so a random policy's episodes end within
    a few seconds (at the destination or in a collision) where the ordinary
    reset's last hundreds of steps; the card keeps the keywords."""
    common = ["train", "--algo", "ppo", "--timesteps", "1024", "--net-arch", "16",
              "--algo-kwargs", '{"n_steps": 512, "n_epochs": 1}',
              "--no-tensorboard"]  # fmt: skip
    region, ordinary = tmp_path / "region", tmp_path / "ordinary"
    starts = '{"p_reset": 0.0, "p_saved": 0.0, "conflict_time_range": [0.0, 1.0]}'
    assert main([*common, "--out", str(region), "--start-states", starts]) == 0
    assert main([*common, "--out", str(ordinary)]) == 0
    card = json.loads((region / "model.json").read_text())
    cfg = card.get("config", card)
    assert cfg["start_states"]["conflict_time_range"] == [0.0, 1.0]
    assert "start_states" not in json.loads((ordinary / "model.json").read_text())
    n_region = len(pd.read_csv(region / "episodes.csv"))
    n_ordinary = len(pd.read_csv(ordinary / "episodes.csv"))
    assert n_region >= 5 * max(n_ordinary, 1)
    capsys.readouterr()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--start-states", '{"p_rest": 0.5}'], "p_rest: unknown start_states key"),
        (["--start-states", '{"p_reset": 1.5}'], "p_reset: must lie in [0, 1]"),
        (["--start-states", "[1]"], "--start-states"),
        (["--start-states", "{}", "--preset", "paper"], "--start-states: a --preset"),
    ],
)
def test_train_rejects_bad_start_states(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    out = str(tmp_path / "x")
    args = ["train", "--algo", "ppo", "--timesteps", "2000", "--out", out, *extra]
    assert main(args) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
