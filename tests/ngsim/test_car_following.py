"""The tidy car-following loader (``envs.ngsim.car_following``)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from envs.ngsim import car_following, loader
from envs.ngsim.car_following import REQUIRED_COLUMNS, load_car_following
from envs.ngsim.sample import SAMPLE_NAME
from pcbf_filter.errors import InvalidArgumentError


def _tidy(path, n_frames=60):
    rows = []
    for pair in range(2):
        for t in range(n_frames):
            y = 10.0 * t * 0.1 + 30.0 * pair
            rows.append(
                {
                    "pair_id": f"{pair}-{pair + 10}",
                    "vehicle_id": pair,
                    "frame_id": 100 + t,
                    "local_x": 1.0 + 0.01 * t,
                    "local_y": y,
                    "v_vel": 10.0,
                    "preceding_local_y": y + 15.0,
                    "preceding_vel": 10.0,
                }
            )
    pd.DataFrame(rows).to_csv(path, index=False)
    return path


def test_split_in_time_and_provenance(tmp_path):
    fit, test, info = load_car_following(_tidy(tmp_path / "t.csv"), fit_fraction=0.5)
    assert fit.frames[1] < info["cut_frame"] <= test.frames[0]
    assert fit.n_rows + test.n_rows == info["rows"] == 120
    assert info["pairs"] == 2 and len(fit.positions) == 2
    # Followers move straight along +y at the reported speed (10 m/s).
    np.testing.assert_allclose(np.linalg.norm(fit.velocities[0], axis=1), 10.0)
    np.testing.assert_array_equal(test.leader_directions[0][0], [0.0, -1.0])


def test_bad_input_raises_typed_errors_naming_it(tmp_path):
    path = _tidy(tmp_path / "t.csv")
    for kw, name in (
        ({"fit_fraction": 1.0}, "fit_fraction"),
        ({"velocity": "fast"}, "velocity"),
        ({"smooth_window": 0}, "smooth_window"),
    ):
        with pytest.raises(InvalidArgumentError) as err:
            load_car_following(path, **kw)
        assert err.value.argument == name
    bad = tmp_path / "bad.csv"
    bad.write_text("pair_id,frame_id\n1-2,1\n")
    with pytest.raises(loader.NGSIMFormatError, match="missing columns") as err:
        load_car_following(bad)
    assert err.value.column in REQUIRED_COLUMNS
    with pytest.raises(FileNotFoundError):
        load_car_following(tmp_path / "absent.csv")


def test_default_path_is_the_loaders_sample_lookup(tmp_path, monkeypatch):
    # The one lookup: $PCBF_NGSIM_SAMPLE may name the file or its directory.
    sample = _tidy(tmp_path / SAMPLE_NAME)
    monkeypatch.setenv("PCBF_NGSIM_SAMPLE", str(tmp_path))
    assert loader.find_sample() == sample
    assert car_following.find_sample is loader.find_sample
    assert load_car_following()[2]["file"] == SAMPLE_NAME
    monkeypatch.setenv("PCBF_NGSIM_SAMPLE", str(tmp_path / "none"))
    with pytest.raises(FileNotFoundError, match="PCBF_NGSIM_SAMPLE"):
        load_car_following()


def test_cli_noise_holds_no_second_loader():
    from sb3_ext.cli import noise

    for name in ("find_ngsim_sample", "CarFollowingData", "SAMPLE_NAME", "_part"):
        assert not hasattr(noise, name), name
