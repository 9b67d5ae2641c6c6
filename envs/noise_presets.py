"""Named velocity-noise models for the environments' human drivers.

``resolve_noise(spec)`` turns what a user passes as ``host_noise`` into a
:class:`pcbf_filter.noise.NoiseModel`:

- a ``NoiseModel`` is used as is;
- ``None`` gives the env's default;
- a ``float`` is an isotropic standard deviation [m/s];
- ``"ngsim-i80"`` is the Gaussian fitted on the real NGSIM I-80 sample
  (``envs/data/noise_ngsim_i80.json``, written by ``pcbf noise fit``);
- ``"ngsim-i80-calibrated"`` is the same model with Sigma inflated so the chance
  constraint's coverage reaches eta out of sample (real drivers are heavy-tailed).

Presets are returned in the road frame the envs use: x along the road
(longitudinal), y across it (lateral).
"""

from __future__ import annotations

import json
from importlib import resources
from typing import Any

import numpy as np

from pcbf_filter.noise import NoiseModel
from pcbf_filter.validation import choice, instance, real

__all__ = ["PRESETS", "resolve_noise"]

PRESETS: dict[str, tuple[str, bool]] = {
    "ngsim-i80": ("noise_ngsim_i80.json", False),
    "ngsim-i80-calibrated": ("noise_ngsim_i80.json", True),
}


def _load_preset(name: str) -> NoiseModel:
    filename, calibrated = PRESETS[name]
    path = resources.files("envs").joinpath("data", filename)
    with resources.as_file(path) as real_path:
        model = NoiseModel.from_json(real_path, calibrated=calibrated)
        axes = json.loads(real_path.read_text()).get("axes", [])
    if axes and str(axes[0]).startswith("lateral"):
        # The fit is stored (lateral, longitudinal); the envs use (x along the
        # road, y across it).
        swap = np.array([1, 0])
        model = NoiseModel(
            mean=model.mean[swap],
            cov=model.cov[np.ix_(swap, swap)],
            n_samples=model.n_samples,
            inflation=model.inflation,
        )
    return model


def resolve_noise(spec: Any, default: NoiseModel) -> NoiseModel:
    """Resolve a ``host_noise`` specification.

    Parameters
    ----------
    spec : NoiseModel, str, float or None
        See the module docstring.
    default : NoiseModel
        Returned for ``None``.

    Raises
    ------
    pcbf_filter.errors.InvalidArgumentError
        (a ``ValueError``) for an unknown preset name or a negative sigma.
    pcbf_filter.errors.InvalidTypeError
        (a ``TypeError``) for anything else.
    """
    if spec is None:
        return default
    if isinstance(spec, NoiseModel):
        return spec
    if isinstance(spec, str):
        return _load_preset(choice("host_noise", spec, tuple(PRESETS)))
    what = "a NoiseModel, a preset name, a sigma or None"
    sigma = real(
        "host_noise", instance("host_noise", spec, (int, float), what), low=0.0
    )
    return NoiseModel.isotropic(sigma)
