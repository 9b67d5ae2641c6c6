"""The parameters of the NGSIM package: of the merge extraction
(:class:`ExtractConfig`) and of NGSIMMerge-v0 (:class:`NGSIMMergeConfig`, and
where its dataset comes from)."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.noise import NoiseModel
from pcbf_filter.validation import (
    check_config_keys,
    choice,
    instance,
    integer,
    positive_scalar,
    real,
)

from .._config import ConfigMixin, real_sequence, vehicle_noises
from .episodes import SPLITS

__all__ = ["DATA_ENV_VAR", "ExtractConfig", "NGSIMMergeConfig", "default_data_dir"]

DATA_ENV_VAR = "PCBF_NGSIM_DATA"


def default_data_dir() -> Path:
    """The shipped (synthetic) dataset directory ``envs/ngsim/data``."""
    return Path(str(resources.files("envs.ngsim").joinpath("data")))


@dataclass(frozen=True)
class ExtractConfig(ConfigMixin):
    """Parameters of the merge extraction.

    Parameters
    ----------
    host_distance : float, default 12.0
        Merge-condition distance [m] (paper app. D).
    before, after : float, default 5.0
        Window around the merge frame [s].
    seed : int, default 0
        Seed of the train/val/test split.
    ramp_lane, aux_lane : int, default 7, 6
        Lane_ID of the on-ramp and of the auxiliary lane.
    distance_metric : {"longitudinal", "euclidean"}, default "longitudinal"
        ``|dLocal_Y|`` or the centre distance.
    smooth_window : int, default 5
        Odd moving-average length [frames] applied to positions before deriving
        heading and velocity; 1 disables smoothing.
    min_duration : float, default 1.0
        Shortest accepted window [s].
    split_fractions : tuple of 3 floats, default (0.8, 0.1, 0.1)
    """

    host_distance: float = 12.0
    before: float = 5.0
    after: float = 5.0
    seed: int = 0
    ramp_lane: int = 7
    aux_lane: int = 6
    distance_metric: str = "longitudinal"
    smooth_window: int = 5
    min_duration: float = 1.0
    split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)

    def __post_init__(self) -> None:
        self._put("host_distance", positive_scalar("host_distance", self.host_distance))
        self._each(
            positive_scalar, ("before", "after", "min_duration"), allow_zero=True
        )
        for name in ("seed", "ramp_lane", "aux_lane", "smooth_window"):
            integer(name, getattr(self, name))
        if self.ramp_lane == self.aux_lane:
            raise InvalidArgumentError("aux_lane", "must differ from ramp_lane")
        if self.smooth_window < 1 or self.smooth_window % 2 == 0:
            raise InvalidArgumentError(
                "smooth_window", f"must be an odd int >= 1, got {self.smooth_window}"
            )
        choice("distance_metric", self.distance_metric, ("longitudinal", "euclidean"))
        fr = real_sequence("split_fractions", self.split_fractions, 3, low=0.0)
        if abs(sum(fr) - 1.0) > 1e-9:
            raise InvalidArgumentError(
                "split_fractions", f"three non-negative numbers summing to 1, got {fr}"
            )
        self._put("split_fractions", fr)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ExtractConfig:
        """Build from a mapping; unknown (misspelt) keys raise
        :class:`pcbf_filter.UnknownKeyError` (a ``ValueError``)."""
        check_config_keys(cls, values)
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["split_fractions"] = list(self.split_fractions)
        return d


@dataclass(frozen=True, eq=False)
class NGSIMMergeConfig(ConfigMixin):
    """Parameters of :class:`NGSIMMergeEnv` (SI units).

    Parameters
    ----------
    data_dir : str or None, default None
        Dataset directory (``pcbf ngsim extract --out``); ``None`` uses
        ``$PCBF_NGSIM_DATA`` or else the shipped synthetic dataset.
    split : {"train", "val", "test"}, default "train"
    rollout_length : int or None, default 4
        Steps before ``truncated=True`` (paper: 4); ``None`` runs to the end of
        the dataset episode. A rollout also truncates when the data ends.
    u_min, u_max : float, default -6.0, 3.0, [m/s^2]
        Acceleration along the dataset heading for actions -1 and +1.
    host_noise : NoiseModel, str, float or None, default None
        Host velocity-noise model reported to the filter (the host itself is
        replayed), see :func:`envs.noise_presets.resolve_noise`; ``None`` is
        isotropic with sigma 0.25 m/s; ``"ngsim-i80"`` is the fitted preset.
    ego_noise : NoiseModel, float or None, default None
        The ego's ``eps`` in ``p' = v + eps``; ``None`` is isotropic 0.05 m/s,
        ``0.0`` makes the ego deterministic.
    w_position, w_velocity : float, default 1.0, 0.1
        Reward ``-(w_position |p - p_data| + w_velocity |v - v_data|)``.
    collision_penalty : float, default 100.0
        Subtracted once on a collision; it must outweigh the tracking error a
        rollout would still accumulate, or crashing early would pay off.
    r_safe : float, default 8.0, [m]
        Safety radius of ``info["cost"]``.
    collision_distance : float, default 4.5, [m]
        Centre distance below which ego and host collide (terminates).
    heading_alignment : float, default 0.0, [1/s]
        Gain ``g`` of an optional lateral term ``-g (v . n) n`` in ``u0`` (``n``
        the normal of the dataset heading) that turns the ego velocity onto the
        dataset heading. ``0`` is the paper's model (the action only accelerates
        along the heading, so the velocity direction is kept); ``1 / dt = 10``
        aligns it within one step, letting long rollouts follow the lane change.
    start_spread : (float, float), default (0.0, 0.0), [m, m/s]
        Standard deviations of the ego's start offset from the recorded state,
        along the dataset heading: position, speed. ``(0, 0)`` starts on the
        recorded ego (the paper); a spread lets short training rollouts see the
        tracking errors a whole-episode rollout accumulates, so the policy
        learns to correct them (docs/ngsim.md, "Offline SAPO-RM").
    """

    data_dir: str | None = None
    split: str = "train"
    rollout_length: int | None = 4
    u_min: float = -6.0
    u_max: float = 3.0
    host_noise: Any = None
    ego_noise: Any = None
    w_position: float = 1.0
    w_velocity: float = 0.1
    collision_penalty: float = 100.0
    r_safe: float = 8.0
    collision_distance: float = 4.5
    heading_alignment: float = 0.0
    start_spread: tuple[float, float] = (0.0, 0.0)
    host_noise_model: NoiseModel = field(init=False, repr=False)
    ego_noise_model: NoiseModel = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.data_dir is not None:
            path = instance("data_dir", self.data_dir, (str, os.PathLike), "a path")
            self._put("data_dir", str(path))
        choice("split", self.split, SPLITS)
        if self.rollout_length is not None:
            self._put(
                "rollout_length", integer("rollout_length", self.rollout_length, low=1)
            )
        self._each(real, ("u_min", "u_max"))
        if not self.u_min < self.u_max:
            raise InvalidArgumentError(
                "u_min", f"must be < u_max ({self.u_max}), got {self.u_min}"
            )
        self._each(
            positive_scalar,
            (
                "w_position",
                "w_velocity",
                "collision_penalty",
                "r_safe",
                "heading_alignment",
            ),
            allow_zero=True,
        )
        self._put(
            "start_spread",
            real_sequence("start_spread", self.start_spread, 2, low=0.0),
        )
        self._put(
            "collision_distance",
            positive_scalar("collision_distance", self.collision_distance),
        )
        host_model, ego_model = vehicle_noises(self.host_noise, self.ego_noise)
        self._put("host_noise_model", host_model)
        self._put("ego_noise_model", ego_model)

    def resolved_data_dir(self) -> Path:
        """``data_dir``, else ``$PCBF_NGSIM_DATA``, else the shipped dataset."""
        if self.data_dir is not None:
            return Path(self.data_dir)
        env = os.environ.get(DATA_ENV_VAR)
        if env:
            return Path(env)
        return default_data_dir()
