"""Plot helpers and the ``pcbf ngsim`` sub-commands."""

from __future__ import annotations

import json

import numpy as np
import pytest

from envs.ngsim.env import NGSIMMergeEnv
from envs.ngsim.extract import load_dataset
from envs.ngsim.plot import plot_dataset, plot_policy, rollout_policy
from sb3_ext.cli import main

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_plot_dataset_and_policy(dataset_dir, tmp_path):
    ds = load_dataset(dataset_dir)
    out = plot_dataset(ds.episodes, tmp_path / "fig7.png", max_episodes=5)
    assert out.read_bytes()[:8] == PNG_MAGIC
    env = NGSIMMergeEnv(data_dir=str(dataset_dir), rollout_length=None, ego_noise=0.0)
    traj = rollout_policy(
        env, lambda obs: np.zeros(1, dtype=np.float32), episode=0, start=5, n_steps=20
    )
    assert traj.shape == (21, 2)
    np.testing.assert_array_equal(traj[0], env.episodes[0].ego_p[5])
    out = plot_policy(env.episodes[0], traj, tmp_path / "sub" / "fig8.png", start=5)
    assert out.read_bytes()[:8] == PNG_MAGIC
    # With r_safe a distance panel goes below the road: a taller image.
    both = plot_policy(env.episodes[0], traj, tmp_path / "f8d.png", start=5, r_safe=8)
    height = [int.from_bytes(f.read_bytes()[20:24], "big") for f in (out, both)]
    assert height[1] > 1.3 * height[0]
    assert not list(tmp_path.rglob("*.tmp.png"))
    assert not list(tmp_path.rglob("*.tmp"))


def test_plot_errors(dataset_dir, tmp_path):
    ds = load_dataset(dataset_dir)
    with pytest.raises(ValueError, match="episodes"):
        plot_dataset([], tmp_path / "x.png")
    with pytest.raises(ValueError, match="path"):
        plot_dataset(ds.episodes, tmp_path / "x.jpg")
    with pytest.raises(ValueError, match="policy_p"):
        plot_policy(ds.episodes[0], np.zeros((3, 3)), tmp_path / "x.png")
    with pytest.raises(ValueError, match="policy_p"):
        plot_policy(ds.episodes[0], np.full((3, 2), np.nan), tmp_path / "x.png")
    with pytest.raises(ValueError, match="r_safe"):
        plot_policy(ds.episodes[0], np.zeros((3, 2)), tmp_path / "x.png", r_safe=-1.0)
    with pytest.raises(ValueError, match="max_episodes"):
        plot_dataset(ds.episodes, tmp_path / "x.png", max_episodes=0)


def test_cli_extract_synth_plot(tmp_path, capsys):
    raw = tmp_path / "raw"
    data = tmp_path / "data"
    assert (
        main(
            [
                "ngsim",
                "synth",
                "--out",
                str(raw),
                "--seed",
                "5",
                "--format",
                "txt",
                "--n-background",
                "5",
            ]
        )
        == 0
    )
    files = sorted(str(p) for p in raw.glob("*.txt"))
    assert len(files) == 2
    assert (
        main(
            [
                "ngsim",
                "extract",
                *files,
                "--out",
                str(data),
                "--host-distance",
                "12",
                "--before",
                "3",
                "--after",
                "2",
                "--seed",
                "1",
                "--no-cache",
            ]
        )
        == 0
    )
    man = json.loads((data / "manifest.json").read_text())
    assert man["parameters"]["before"] == 3.0 and man["parameters"]["seed"] == 1
    assert man["counts"]["episodes"] == 20
    ds = load_dataset(data)
    assert {e.n_steps for e in ds.episodes} <= {51, 41}  # short_host: window cut
    assert (
        main(
            [
                "ngsim",
                "plot",
                str(data),
                "--out",
                str(tmp_path / "f.png"),
                "--split",
                "train",
            ]
        )
        == 0
    )
    assert (tmp_path / "f.png").read_bytes()[:8] == PNG_MAGIC
    out = capsys.readouterr().out
    assert "20 episodes" in out


def test_cli_errors(tmp_path, capsys):
    assert (
        main(
            [
                "ngsim",
                "extract",
                str(tmp_path / "missing.txt"),
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 2
    )
    assert "missing.txt" in capsys.readouterr().err
    bad = tmp_path / "bad.txt"
    bad.write_text("not ngsim\n")
    assert (
        main(["ngsim", "extract", str(bad), "--out", str(tmp_path / "o"), "--no-cache"])
        == 2
    )
    err = capsys.readouterr().err
    assert "bad.txt" in err and "Vehicle_ID" in err
    assert not (tmp_path / "o" / "manifest.json").exists()
    assert (
        main(
            [
                "ngsim",
                "plot",
                str(tmp_path / "nodata"),
                "--out",
                str(tmp_path / "f.png"),
            ]
        )
        == 2
    )


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    return err


def test_cli_extract_path_errors_are_one_line(txt_files, tmp_path, capsys):
    import gzip

    out = str(tmp_path / "o")
    assert main(["ngsim", "extract", str(tmp_path), "--out", out]) == 2
    assert "is a directory" in _one_line(capsys)
    blocker = tmp_path / "file"
    blocker.write_text("")
    argv = ["ngsim", "extract", txt_files[0], "--no-cache"]
    assert main([*argv, "--out", str(blocker / "sub")]) == 2
    assert str(blocker) in _one_line(capsys)
    assert main([*argv, "--out", str(blocker)]) == 2
    assert "--out" in _one_line(capsys)
    gz = tmp_path / "trajectories-0400-0415.txt.gz"
    blob = gzip.compress(open(txt_files[0], "rb").read())
    gz.write_bytes(blob[: len(blob) // 2])
    assert main(["ngsim", "extract", str(gz), "--out", out, "--no-cache"]) == 2
    assert str(gz) in _one_line(capsys)


def test_cli_no_ramp_lanes_exit_2_and_keep_dataset(
    txt_files, dataset_dir, tmp_path, capsys
):
    import shutil

    import pandas as pd

    from envs.ngsim.loader import RAW_COLUMNS
    from envs.ngsim.synthetic import write_txt

    raw = pd.read_csv(txt_files[0], sep=r"\s+", header=None, names=list(RAW_COLUMNS))
    no_ramp = tmp_path / "trajectories-0400-0415.txt"
    write_txt(raw[raw["Lane_ID"] != 7], no_ramp)
    out = tmp_path / "ds"
    shutil.copytree(dataset_dir, out)
    n = len(load_dataset(out))
    argv = ["ngsim", "extract", str(no_ramp), "--out", str(out), "--no-cache"]
    assert main(argv) == 2
    err = _one_line(capsys)
    assert "RAW" in err and "--force" in err
    assert len(load_dataset(out)) == n
    assert main([*argv, "--force"]) == 0
    assert len(load_dataset(out)) == 0
