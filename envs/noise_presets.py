"""Named velocity-noise models for the environments' human drivers.

``resolve_noise(spec)`` turns what a user passes as ``host_noise`` into a
:class:`pcbf_filter.noise.NoiseModel`:

- a ``NoiseModel`` is used as is;
- ``None`` gives the env's default;
- a ``float`` is an isotropic standard deviation [m/s];
- ``"ngsim-i80"`` is the model fitted on the real NGSIM I-80 sample
  (``envs/data/noise_ngsim_i80.json``, written by ``pcbf noise fit``).
"""

from __future__ import annotations

import json
from importlib import resources
from typing import Any

import numpy as np

from pcbf_filter.noise import NoiseModel

__all__ = ["PRESETS", "resolve_noise"]

PRESETS: dict[str, str] = {"ngsim-i80": "noise_ngsim_i80.json"}


def _load_preset(name: str) -> NoiseModel:
    path = resources.files("envs").joinpath("data", PRESETS[name])
    data = json.loads(path.read_text())
    return NoiseModel(
        mean=np.asarray(data["mean"], dtype=float),
        cov=np.asarray(data["cov"], dtype=float),
        n_samples=int(data.get("n_samples", 0)),
    )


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
    ValueError
        For an unknown preset name or a negative sigma.
    TypeError
        For anything else.
    """
    if spec is None:
        return default
    if isinstance(spec, NoiseModel):
        return spec
    if isinstance(spec, str):
        if spec not in PRESETS:
            raise ValueError(f"host_noise: unknown preset {spec!r}; known: {sorted(PRESETS)}")
        return _load_preset(spec)
    if isinstance(spec, (int, float)) and not isinstance(spec, bool):
        return NoiseModel.isotropic(float(spec))
    raise TypeError(
        f"host_noise: expected a NoiseModel, a preset name, a sigma or None, got {type(spec).__name__}"
    )
