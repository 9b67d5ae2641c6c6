"""Each kept benchmark runs end to end at a tiny size and writes its JSON,
which its ``section`` renders (the benchmarks with a dedicated test file are
exercised there: filter_safety, filter_speed, training_overhead)."""

from __future__ import annotations

import json

import numpy as np
import pytest


def _result(path):
    data = json.loads(path.read_text())
    assert data["meta"]["command"].startswith("python benchmarks/")
    return data


def test_env_speed(load_benchmark, tmp_path, capsys):
    bench = load_benchmark("env_speed")
    args = ["--steps", "32", "--highway-steps", "2", "--sumo-steps", "0"]
    assert bench.main([*args, "--out", str(tmp_path)]) == 0
    data = _result(tmp_path / "env_speed.json")
    assert data["results"]["RampMerge-v0 PCBFWrapper"]["steps"] >= 16
    ratio = data["ratios"]["PCBFWrapper / gym.make (RampMerge-v0)"]
    assert ratio > 0
    text = bench.section(data)
    assert "| RampMerge-v0 PCBFWrapper |" in text and f"{ratio:.2f}x" in text
    assert text in capsys.readouterr().out


def test_saporm_update(load_benchmark, tmp_path):
    bench = load_benchmark("saporm_update")
    args = ["--rollout", "64", "--repeats", "1", "--skip-curves"]
    assert bench.main([*args, "--out", str(tmp_path)]) == 0
    data = _result(tmp_path / "saporm_update.json")
    timing = data["update_timing"]
    assert timing["rollout_size"] == 64
    assert timing["ratio"] == pytest.approx(timing["saporm_s"] / timing["trpo_s"])
    assert f"| SAPORM | {timing['saporm_s']:.3f} |" in bench.section(data)


def test_saporm_alone(load_benchmark, tmp_path):
    bench = load_benchmark("saporm_alone")
    args = ["--steps", "64", "--seeds", "0", "--episodes", "1", "--jobs", "1"]
    bench.main([*args, "--variants", "ppo", "--out", str(tmp_path)])
    data = _result(tmp_path / "saporm_alone.json")
    (row,) = data["summary"]
    assert row["variant"] == "ppo" and row["episodes"] == 1
    assert "| ppo | 1 |" in bench.section(data)
    assert len((tmp_path / "saporm_alone_runs.jsonl").read_text().splitlines()) == 1


def test_ngsim_load(load_benchmark, tmp_path):
    bench = load_benchmark("ngsim_load")
    assert bench.main(["--rows", "3000", "--out", str(tmp_path)]) == 0
    data = _result(tmp_path / "ngsim_load.json")
    assert data["rows"] >= 3000 and data["within_limit"]
    assert "load_raw from cache" in bench.section(data)


@pytest.mark.parametrize(
    "name",
    ["env_speed", "filter_safety", "filter_speed", "ngsim_load", "report",
     "saporm_alone", "saporm_update", "training_overhead"],
)  # fmt: skip
def test_each_benchmark_runs_as_a_script(name):
    """``python benchmarks/<name>.py --help`` reaches the script's argument
    parser (a script whose main is never called would print nothing)."""
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[2] / "benchmarks" / f"{name}.py"
    out = subprocess.run(
        [sys.executable, str(script), "--help"], capture_output=True, text=True,
        check=False,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.startswith("usage:")


def test_ngsim_offline(load_benchmark, tmp_path, monkeypatch):
    bench = load_benchmark("ngsim_offline")
    monkeypatch.setattr(bench, "SHIPPED", tmp_path / "models" / "m")
    monkeypatch.setattr(bench, "FIGURES", tmp_path / "figures")
    args = ["--presets", "tracking", "--epochs", "1", "--n-trajectories", "25"]
    args += [
        "--episodes",
        "2",
        "--diag-rollouts",
        "3",
        "--ship",
        "tracking",
        "--figures",
    ]
    args += ["--models-dir", str(tmp_path / "runs"), "--out", str(tmp_path / "r.json")]
    assert bench.main(args) == 0
    data = _result(tmp_path / "r.json")
    assert [(r["variant"], r["filter"]) for r in data["rows"]] == [
        ("dataset ego", False),
        ("PD tracker", False),
        ("PD tracker", True),
        ("tracking", False),
        ("tracking", True),
    ]
    assert data["rows"][0]["tracking_error_mean_m"] == 0.0
    assert data["meta"]["presets"]["tracking"]["epochs"] == 1
    diag = data["meta"]["presets"]["tracking"]["diagnostics"]
    assert diag["rollouts"] == 3 and 0.0 <= diag["row_active_share"] <= 1.0
    card = json.loads((tmp_path / "models" / "m.json").read_text())
    assert card["card"]["evaluation"]["episodes"] == 2
    assert (tmp_path / "models" / "m.zip").is_file()
    assert sorted(p.name for p in (tmp_path / "figures").iterdir()) == [
        "ngsim_dataset.png",
        "ngsim_offline_0.png",
        "ngsim_offline_1.png",
    ]
    assert "| tracking | PCBF |" in bench.section(data)
    with pytest.raises(ValueError, match="--presets"):
        bench.main(["--presets", "papper", "--out", str(tmp_path / "x.json")])


def test_sumo_spread(load_benchmark, tmp_path):
    pytest.importorskip("sumo", reason="needs the extra pcbf-sb3[sumo]")
    bench = load_benchmark("sumo_spread")
    args = ["--episodes", "1", "--flows", "1", "--models", "IDM"]
    assert bench.main([*args, "--out", str(tmp_path)]) == 0
    data = _result(tmp_path / "sumo_spread.json")
    (row,) = data["rows"]
    assert row["samples"] > 0 and row["q50"] <= row["q99"] <= row["max"]
    assert data["bound"] == {"IDM": row["q99"]}
    assert "| IDM | x1 |" in bench.section(data)


def test_required_spread_is_the_closed_form(load_benchmark):
    bench = load_benchmark("sumo_spread")
    h = np.array([1.0, 0.0])
    # Reported: 10 m/s, no acceleration; realised: 1 m/s^2 from the start.
    track = {
        s: (np.array([10.0 * s * 0.1 + 0.5 * (s * 0.1) ** 2, 0.0]), 10.0, 0.0, h)
        for s in range(80)
    }
    req = bench.required_spread(track, 0.1)
    assert req[0] == pytest.approx(1.0)  # 2 (0.5 t^2) / t^2 at every t
    # Reported braking to a stop within the horizon, realised standing still:
    # the prediction stops too, so nothing is required beyond it.
    still = {s: (np.zeros(2), 2.0 if s == 0 else 0.0, -4.0, h) for s in range(80)}
    assert bench.required_spread(still, 0.1)[0] == pytest.approx(-2.0 * 0.5 / 36.0)


def test_a_table_has_one_alignment_per_column(load_benchmark):
    common = load_benchmark("_common")
    lines = common.table(["a", "b"], [[1, 2]], "lr")
    assert lines[1] == "|---|---:|"
    with pytest.raises(ValueError, match="align: 3 letters for 2 columns"):
        common.table(["a", "b"], [[1, 2]], "lrr")
