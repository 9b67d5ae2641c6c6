"""Named host-noise models the envs accept as ``host_noise``."""

import json
from importlib import resources

import numpy as np
import pytest

from envs.noise_presets import resolve_noise
from pcbf_filter.noise import NoiseModel

DEFAULT = NoiseModel.isotropic(0.1)


def test_ngsim_preset_is_the_fitted_model_in_the_road_frame():
    raw = json.loads(
        resources.files("envs").joinpath("data/noise_ngsim_i80.json").read_text()
    )
    assert raw["axes"][0].startswith("lateral")
    m = resolve_noise("ngsim-i80", DEFAULT)
    # x along the road = the fit's longitudinal axis.
    assert m.cov[0, 0] == pytest.approx(raw["cov"][1][1])
    assert m.cov[1, 1] == pytest.approx(raw["cov"][0][0])
    assert m.mean[0] == pytest.approx(raw["mean"][1])
    assert m.n_samples == raw["n_samples"] > 1000
    cal = resolve_noise("ngsim-i80-calibrated", DEFAULT)
    np.testing.assert_allclose(
        cal.cov, m.cov * raw["calibrated"]["inflation"], rtol=1e-9
    )


def test_resolve_noise_other_specs():
    assert resolve_noise(None, DEFAULT) is DEFAULT
    given = NoiseModel.isotropic(0.3)
    assert resolve_noise(given, DEFAULT) is given
    np.testing.assert_allclose(resolve_noise(0.5, DEFAULT).cov, np.eye(2) * 0.25)
    with pytest.raises(ValueError, match="host_noise"):
        resolve_noise("ngsim-i-80", DEFAULT)
    with pytest.raises(ValueError):
        resolve_noise(-1.0, DEFAULT)
    with pytest.raises(TypeError, match="host_noise"):
        resolve_noise([0.1, 0.2], DEFAULT)
