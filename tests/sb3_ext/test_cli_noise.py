"""``pcbf noise fit`` / ``pcbf noise coverage`` (:mod:`sb3_ext.cli.noise`):
the noise model fitted and checked from car-following data."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import pytest

from pcbf_filter import NoiseModel
from sb3_ext.cli import main

DT = 0.1  # the tidy sample's frame interval [s]


def write_tidy_csv(path: Path, rng, n_pairs=4, frames=300, first=100):
    """A small file with the tidy sample's columns (car following along +y)."""
    import pandas as pd

    rows = []
    for i in range(n_pairs):
        f_id, l_id = 10 + 2 * i, 11 + 2 * i
        speed = 8 + np.cumsum(rng.normal(scale=0.05, size=frames))
        y = 20 * i + np.cumsum(speed * DT + rng.normal(scale=0.005, size=frames))
        x = 1.8 + 3.6 * (i % 3) + np.cumsum(rng.normal(scale=0.01, size=frames))
        l_speed = speed + 0.2
        l_y = y + 15 + np.cumsum(rng.normal(scale=0.005, size=frames))
        for t in range(frames):
            rows.append(
                {
                    "pair_id": f"{f_id}-{l_id}",
                    "time": t * DT,
                    "duration": frames * DT,
                    "vehicle_id": f_id,
                    "frame_id": first + t,
                    "local_x": x[t],
                    "local_y": y[t],
                    "v_length": 4.5,
                    "v_width": 1.8,
                    "v_class": 2,
                    "v_vel": speed[t],
                    "v_acc": 0.0,
                    "lane_id": 1 + i % 3,
                    "preceding": l_id,
                    "space_headway": l_y[t] - y[t],
                    "time_headway": (l_y[t] - y[t]) / speed[t],
                    "preceding_local_y": l_y[t],
                    "preceding_length": 4.5,
                    "preceding_width": 1.8,
                    "preceding_class": 2,
                    "preceding_vel": l_speed[t],
                    "preceding_acc": 0.0,
                }
            )
    pd.DataFrame(rows).to_csv(path, index=False)


def test_cli_fit_and_coverage_write_json_and_png(tmp_path, capsys):
    rng = np.random.default_rng(13)
    csv = tmp_path / "tidy.csv"
    write_tidy_csv(csv, rng)
    out, png = tmp_path / "model.json", tmp_path / "fit.png"
    argv = ["noise", "fit", "--data", str(csv), "--out", str(out), "--plot", str(png)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "calibrated" in printed and "out-of-sample" in printed
    data = json.loads(out.read_text())
    assert np.asarray(data["mean"]).shape == (2,)
    assert np.asarray(data["cov"]).shape == (2, 2)
    # 4 followers, frames 100..399 cut at the 70 % frame quantile: every follower
    # segment of T rows gives T - 1 residuals.
    fit_rows = data["source"]["fit_rows"]
    assert data["n_samples"] == fit_rows - 4
    assert data["calibrated"]["inflation"] >= 1.0
    assert set(data["coverage"]) == {"test", "fit"}
    model = NoiseModel.from_json(out)
    assert model.n_samples == data["n_samples"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    cov_json, cov_png = tmp_path / "cov.json", tmp_path / "cov.png"
    argv = ["noise", "coverage", "--model", str(out), "--data", str(csv),
            "--json", str(cov_json), "--plot", str(cov_png)]  # fmt: skip
    assert main(argv) == 0
    assert "car-following" in capsys.readouterr().out
    table = json.loads(cov_json.read_text())
    assert table["car_following"]["gaussian"]["eta"] == [0.9, 0.95, 0.99]
    # Same model, same test part: equals the table stored by `fit`.
    assert table["car_following"] == data["coverage"]["test"]["car_following"]
    assert cov_png.is_file()


def test_cli_reports_missing_columns(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("pair_id,frame_id\n1-2,1\n")
    code = main(["noise", "fit", "--data", str(bad), "--out", str(tmp_path / "x")])
    assert code == 2
    captured = capsys.readouterr()
    assert "missing columns" in captured.err + captured.out


# --------------------------------------------------------------------------- real data


def _sample():
    from envs.ngsim.loader import find_sample

    return find_sample()


SHIPPED = Path(__file__).resolve().parents[2] / "envs" / "data" / "noise_ngsim_i80.json"


@pytest.mark.skipif(_sample() is None, reason="NGSIM I-80 sample not available")
def test_shipped_ngsim_model_is_reproduced_from_the_real_sample(tmp_path):
    shipped = json.loads(SHIPPED.read_text())
    out = tmp_path / "again.json"
    argv = shipped["command"].split()[1:]  # drop "pcbf"
    argv[argv.index("--data") + 1] = str(_sample())
    argv[argv.index("--out") + 1] = str(out)
    assert main([*argv, "--quiet"]) == 0
    again = json.loads(out.read_text())
    assert again["source"]["sha256"] == shipped["source"]["sha256"]
    np.testing.assert_allclose(again["mean"], shipped["mean"], rtol=1e-12)
    np.testing.assert_allclose(again["cov"], shipped["cov"], rtol=1e-12)
    assert again["n_samples"] == shipped["n_samples"]
    assert again["coverage"] == shipped["coverage"]
    # Real drivers are heavy tailed: calibration had to inflate Sigma.
    assert shipped["calibrated"]["inflation"] > 1.0
    with gzip.open(_sample()) as fh:
        assert fh.readline().startswith(b"pair_id")
