"""Plumbing shared by the merge envs: construction, render guard, action check.

:class:`MergeEnv` is the base of the envs written on :class:`gymnasium.Env`
(RampMerge, NGSIMMerge, SumoRampMerge): ``Env(config=None, render_mode=None,
**overrides)`` builds the config with :func:`envs._config.make_config`, checks
the render mode and then calls the subclass's :meth:`MergeEnv._build`.
HighwayRampMerge (a highway-env subclass) shares :func:`check_render_mode`
and :func:`checked_action`.
"""

from __future__ import annotations

import abc
import math
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from pcbf_filter.errors import InvalidArgumentError, InvalidShapeError, NonFiniteError
from pcbf_filter.validation import choice

from ._config import make_config

__all__ = [
    "MergeEnv",
    "check_render_mode",
    "checked_action",
    "host_block_names",
    "no_reverse_action",
]


def check_render_mode(render_mode: Any, metadata: dict[str, Any]) -> str | None:
    """``render_mode`` if it is None or one of ``metadata["render_modes"]``, else
    :class:`pcbf_filter.errors.InvalidArgumentError` naming ``render_mode``."""
    modes = (None, *metadata["render_modes"])
    return choice("render_mode", render_mode, modes)


def checked_action(action: Any, n: int) -> NDArray[np.float64]:
    """``action`` as a float64 vector of ``n`` finite entries (any shape of ``n``
    elements), else :class:`pcbf_filter.errors.InvalidArgumentError` naming
    ``action``.

    Runs every env step, so it checks the few entries as plain floats instead of
    through :func:`pcbf_filter.validation.as_finite_array` (half the time of a
    bare RampMerge-v0 step went to that generic check).
    """
    try:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise InvalidArgumentError("action", f"not a numeric array ({exc})") from None
    if a.shape[0] != n:
        raise InvalidShapeError("action", f"expected {n} entries, got {a.shape[0]}")
    for x in a.tolist():
        if not math.isfinite(x):
            raise NonFiniteError("action", "contains NaN or infinity")
    return a


def no_reverse_action(v_t: float, dt: float, mid: float, half: float) -> float:
    """The smallest action of a step: braking may bring the speed along the
    path ``v_t`` [m/s] to zero within the step ``dt`` [s], not below (no
    reversing); ``u = mid + half * a`` [m/s^2], clipped to ``[-1, 1]``."""
    low = (-v_t / dt - mid) / half
    return min(max(low, -1.0), 1.0)


def host_block_names(j: int) -> list[str]:
    """Name and unit of each entry of host ``j``'s observation block: its
    position and velocity relative to the ego, and the centre distance."""
    return [
        f"host{j} dx [m] host x - ego x",
        f"host{j} dy [m] host y - ego y",
        f"host{j} dvx [m/s] host vx - ego vx",
        f"host{j} dvy [m/s] host vy - ego vy",
        f"host{j} d [m] centre distance",
    ]


class MergeEnv(gym.Env, metaclass=abc.ABCMeta):  # type: ignore[type-arg]
    """Base of the ``gym.Env`` merge envs: ``config`` and ``render_mode``.

    Parameters
    ----------
    config : config_class instance, optional
        Full configuration; keywords override its fields.
    render_mode : {"rgb_array"} or None
    **overrides
        Any field of :attr:`config_class`; a misspelt name raises
        :class:`pcbf_filter.UnknownKeyError` (a ``TypeError``).

    Subclasses set :attr:`config_class`, build their spaces and state in
    :meth:`_build` and draw in :meth:`_frame`.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": ["rgb_array"],
        "render_fps": 10,
    }
    config_class: ClassVar[type]

    def __init__(
        self, config: Any = None, render_mode: str | None = None, **overrides: Any
    ) -> None:
        super().__init__()
        config = make_config(self.config_class, config, overrides)
        self.render_mode = check_render_mode(render_mode, self.metadata)
        self.config = config
        self._build()

    @abc.abstractmethod
    def _build(self) -> None:
        """Spaces and initial state from ``self.config``."""

    def _safety_info(self, distance: float, collided: bool) -> dict[str, Any]:
        """The info keys every env reports first: ``cost`` (1.0 inside
        ``config.r_safe``), ``min_distance`` [m] and ``collision``."""
        return {
            "cost": 1.0 if distance < self.config.r_safe else 0.0,
            "min_distance": distance,
            "collision": collided,
        }

    def render(self) -> np.ndarray | None:
        """An ``rgb_array`` frame (H, W, 3) uint8; ``None`` with a warning
        without a render mode."""
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without render_mode; pass render_mode='rgb_array'"
            )
            return None
        return self._frame()

    @abc.abstractmethod
    def _frame(self) -> np.ndarray:
        """The current frame (``render_mode="rgb_array"``)."""
