"""NGSIM merge episodes: one ego/host pair around a merge, and a dataset of them."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.validation import check_shape, choice

__all__ = ["SPLITS", "MergeDataset", "MergeEpisode"]

SPLITS: tuple[str, ...] = ("train", "val", "test")


def _ro(a: np.ndarray, dtype: Any = np.float64) -> np.ndarray:
    out = np.array(a, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class MergeEpisode:
    """One ego/host pair around a merge, on a common 0.1 s grid of ``T`` steps.

    Attributes
    ----------
    episode_id : str
        ``"<period>:<ego_id>"``.
    period : str
    ego_id, host_id : int
        Vehicle_IDs (unique within the period).
    merge_frame : int
        Frame_ID where the merge condition first holds.
    split : str
        ``"train"``, ``"val"``, ``"test"`` or ``""`` (not split yet).
    t : ndarray, shape (T,), [s]
        Time relative to the merge frame.
    frame : ndarray of int, shape (T,)
    ego_p, host_p : ndarray, shape (T, 2), [m]
        ``(Local_Y, Local_X)`` positions.
    ego_v, host_v : ndarray, shape (T, 2), [m/s]
        Path-derived velocities.
    ego_psi, host_psi : ndarray, shape (T,), [rad]
        Headings ``atan2`` of the smoothed displacement.
    ego_lane, host_lane : ndarray of int, shape (T,)
    """

    episode_id: str
    period: str
    ego_id: int
    host_id: int
    merge_frame: int
    t: np.ndarray
    frame: np.ndarray
    ego_p: np.ndarray
    ego_v: np.ndarray
    ego_psi: np.ndarray
    ego_lane: np.ndarray
    host_p: np.ndarray
    host_v: np.ndarray
    host_psi: np.ndarray
    host_lane: np.ndarray
    split: str = ""

    def __post_init__(self) -> None:
        n = len(self.t)
        if n < 2:
            raise InvalidArgumentError(
                "t", f"an episode needs at least 2 steps, got {n}"
            )
        for name in ("t", "ego_psi", "host_psi"):
            object.__setattr__(self, name, _ro(getattr(self, name)))
        for name in ("frame", "ego_lane", "host_lane"):
            object.__setattr__(self, name, _ro(getattr(self, name), np.int64))
        for name in ("ego_p", "ego_v", "host_p", "host_v"):
            arr = _ro(getattr(self, name))
            check_shape(name, arr, (n, 2))
            object.__setattr__(self, name, arr)
        for name in ("ego_psi", "host_psi", "frame", "ego_lane", "host_lane"):
            check_shape(name, getattr(self, name), (n,))
        choice("split", self.split, ("", *SPLITS))

    @property
    def n_steps(self) -> int:
        return len(self.t)

    @property
    def merge_index(self) -> int:
        """Index of ``t == 0`` (the merge frame) in the grid."""
        return int(np.argmin(np.abs(self.t)))

    def distance(self) -> np.ndarray:
        """Ego-host centre distance per step, shape (T,), [m]."""
        return np.linalg.norm(self.host_p - self.ego_p, axis=1)


@dataclass(frozen=True)
class MergeDataset:
    """Episodes plus the manifest describing how they were made."""

    episodes: tuple[MergeEpisode, ...]
    manifest: dict[str, Any] = field(default_factory=dict)

    def split(self, name: str) -> tuple[MergeEpisode, ...]:
        """Episodes of split ``name`` (``"train"``, ``"val"``, ``"test"``)."""
        choice("split", name, SPLITS)
        return tuple(e for e in self.episodes if e.split == name)

    def __len__(self) -> int:
        return len(self.episodes)
