"""Offline SAPO-RM on NGSIMMerge-v0: the paper's protocol (sec. 4.2) and its
figures on the test split.

Training (:func:`train_offline`, :data:`OFFLINE_PRESETS`): SAPORM on rollouts
of ``rollout_length`` steps started at random dataset states,
``n_trajectories`` rollouts per update, ``epochs`` updates; the ``"paper"``
preset is the paper's protocol whole (4 steps, 5,000 trajectories, 100 epochs,
actor 256-256, critic 256, ``alpha = 0.75``, ``eta = 0.99``, ``dt = 0.01``,
``R_safe = 8`` m).

Evaluation: each test episode is rolled out whole, from its first recorded
frame, with the dataset host replayed, and compared with the dataset ego it
should follow:

1. :func:`envs.ngsim.plot.rollout_policy`: the policy's ego positions (the
   ``"dataset"`` reference replays the recorded ego instead); a collision ends
   the rollout.
2. :func:`episode_row`: per episode, the tracking error to the dataset ego,
   the closest approach to the host, whether the episode *starts* inside
   ``r_safe`` (no action undoes that: counted apart), and the time to merge
   (the ego crossing the ramp / auxiliary-lane boundary, taken from where the
   dataset ego changes lane).
3. :func:`summarize`: pooled over the episodes: mean and 95th-percentile
   tracking error over all steps, collisions, the share of episodes whose
   minimum distance stays >= ``r_safe`` (of those that start outside it), mean
   time to merge, and the tracking error as a fraction of the distance driven.

:func:`evaluate_offline` does all three for a policy, optionally behind
:class:`sb3_ext.PCBFWrapper`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import gymnasium as gym
import numpy as np

import envs  # noqa: F401  (registers NGSIMMerge-v0)
from envs.ngsim.episodes import MergeEpisode
from envs.ngsim.loader import FRAME_DT
from envs.ngsim.plot import rollout_policy
from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.validation import choice, int_at_least

from ..saporm.settings import PAPER_DEFAULTS
from ..wrappers import PCBFWrapper

__all__ = [
    "OFFLINE_PRESETS",
    "OfflinePreset",
    "episode_row",
    "evaluate_offline",
    "summarize",
    "train_offline",
]

_PAPER_NET = PAPER_DEFAULTS["policy_kwargs"]
_PAPER_ROWS = {k: PAPER_DEFAULTS[k] for k in ("alpha", "eta", "cbf_dt", "r_safe")}
#: The order-2 rows of the shipped RampMerge SAPORM models (scripts/train_models.py).
_ORDER2_ROWS = {"order": 2, "mode": "coupled", "alpha1": 2.0, "alpha2": 2.0}


@dataclass(frozen=True)
class OfflinePreset:
    """An offline training protocol on ``NGSIMMerge-v0``.

    Parameters
    ----------
    name : str
    env_kwargs : dict
        ``NGSIMMerge-v0`` keywords of training *and* evaluation (the ego's
        dynamics), besides ``rollout_length``.
    train_env_kwargs : dict
        Keywords of the training env only (e.g. ``start_spread``).
    saporm_kwargs : dict
        SAPORM keywords besides ``n_steps`` and ``policy_kwargs``.
    n_trajectories, rollout_length, epochs : int
        ``n_trajectories * rollout_length`` transitions per update, ``epochs``
        updates.
    """

    name: str
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    train_env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    saporm_kwargs: Mapping[str, Any] = field(default_factory=lambda: _PAPER_ROWS)
    n_trajectories: int = 5000
    rollout_length: int = 4
    epochs: int = 100

    def __post_init__(self) -> None:
        for name in ("n_trajectories", "rollout_length", "epochs"):
            object.__setattr__(self, name, int_at_least(name, getattr(self, name), 1))
        for name in ("env_kwargs", "train_env_kwargs", "saporm_kwargs"):
            object.__setattr__(self, name, MappingProxyType(dict(getattr(self, name))))

    @property
    def timesteps(self) -> int:
        return self.n_trajectories * self.rollout_length * self.epochs


#: ``"paper"``: the paper's protocol (sec. 4.2.2) on the paper's ego model (the
#: action only accelerates along the dataset heading). ``"tracking"``: the same
#: protocol and rows with two changes to what the ego and its rollouts are: the
#: ego's velocity turns onto the dataset heading (``heading_alignment`` 5 /s,
#: the lane keeping a real car has), and training rollouts start up to a few
#: metres and m/s off the recorded ego (``start_spread``), so the policy sees
#: the tracking errors a whole episode accumulates (docs/ngsim.md).
#: ``"tracking-order2"``: ``"tracking"`` with the project's order-2 rows (the
#: RampMerge models' recipe) in place of the paper's one-step rows.
OFFLINE_PRESETS: dict[str, OfflinePreset] = {
    "paper": OfflinePreset("paper"),
    "tracking": OfflinePreset(
        "tracking",
        env_kwargs={"heading_alignment": 5.0},
        train_env_kwargs={"start_spread": (2.0, 1.0)},
    ),
    "tracking-order2": OfflinePreset(
        "tracking-order2",
        env_kwargs={"heading_alignment": 5.0},
        train_env_kwargs={"start_spread": (2.0, 1.0)},
        saporm_kwargs={"filter_kwargs": _ORDER2_ROWS},
    ),
}


def train_offline(
    preset: str | OfflinePreset,
    *,
    epochs: int | None = None,
    seed: int = 0,
    data_dir: str | None = None,
) -> Any:
    """SAPORM trained by ``preset`` (a name of :data:`OFFLINE_PRESETS`).

    ``epochs`` overrides the preset's; ``data_dir`` the env's dataset (default:
    the shipped one). Returns the trained :class:`sb3_ext.SAPORM`.
    """
    from sb3_ext import SAPORM

    if isinstance(preset, str):
        preset = OFFLINE_PRESETS[choice("preset", preset, tuple(OFFLINE_PRESETS))]
    n = preset.epochs if epochs is None else int_at_least("epochs", epochs, 1)
    kw = {**preset.env_kwargs, **preset.train_env_kwargs}
    if data_dir is not None:
        kw["data_dir"] = data_dir
    env = gym.make("NGSIMMerge-v0", rollout_length=preset.rollout_length, **kw)
    model = SAPORM(
        "MlpPolicy",
        env,
        seed=seed,
        n_steps=preset.n_trajectories * preset.rollout_length,
        policy_kwargs=_PAPER_NET,
        **preset.saporm_kwargs,
    )
    return model.learn(preset.n_trajectories * preset.rollout_length * n)


#: Lane_ID of the on-ramp and the auxiliary lane (``envs.ngsim.ExtractConfig``).
_RAMP_LANE, _AUX_LANE = 7, 6


def _merge_step(ep: MergeEpisode, y: np.ndarray) -> int | None:
    """First step at which lateral positions ``y`` cross the ramp / auxiliary
    lane boundary (halfway between the dataset ego's last ramp frame and its
    first auxiliary-lane frame); None if the dataset ego starts past it or
    ``y`` never crosses."""
    lane = ep.ego_lane
    if lane[0] != _RAMP_LANE:
        return None
    change = np.flatnonzero((lane[:-1] == _RAMP_LANE) & (lane[1:] == _AUX_LANE))
    if change.size == 0:
        return None
    k = int(change[0])
    boundary = 0.5 * (ep.ego_p[k, 1] + ep.ego_p[k + 1, 1])
    side = np.sign(y - boundary)
    crossed = np.flatnonzero(side != side[0])
    return int(crossed[0]) if crossed.size else None


def episode_row(
    ep: MergeEpisode,
    positions: np.ndarray,
    *,
    r_safe: float,
    collision_distance: float,
    dt: float,
) -> dict[str, Any]:
    """The figures of one rollout of ``ep`` (positions (n, 2), n <= steps)."""
    n = len(positions)
    track = np.linalg.norm(positions - ep.ego_p[:n], axis=1)
    dist = np.linalg.norm(positions - ep.host_p[:n], axis=1)
    driven = float(np.linalg.norm(np.diff(ep.ego_p[:n], axis=0), axis=1).sum())
    k_merge = _merge_step(ep, positions[:, 1])
    return {
        "episode": str(ep.episode_id),
        "steps": int(n - 1),
        "tracking_error_mean_m": float(track.mean()),
        "tracking_error_max_m": float(track.max()),
        "distance_driven_m": driven,
        "min_distance_m": float(dist.min()),
        "starts_inside_r_safe": bool(dist[0] < r_safe),
        "kept_r_safe": bool(dist.min() >= r_safe),
        "steps_inside_r_safe": int((dist < r_safe).sum()),
        "collision": bool(dist.min() < collision_distance),
        "time_to_merge_s": None if k_merge is None else k_merge * dt,
        "_track": track,
    }


def summarize(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Pooled figures of :func:`episode_row` rows (module docstring, step 3)."""
    if not rows:
        raise InvalidArgumentError("rows", "no episodes to summarize")
    track = np.concatenate([r["_track"] for r in rows])
    outside = [r for r in rows if not r["starts_inside_r_safe"]]
    merges = [r["time_to_merge_s"] for r in rows if r["time_to_merge_s"] is not None]
    driven = sum(r["distance_driven_m"] for r in rows) / len(rows)
    return {
        "episodes": len(rows),
        "tracking_error_mean_m": float(track.mean()),
        "tracking_error_p95_m": float(np.percentile(track, 95)),
        "tracking_error_per_distance": float(track.mean()) / max(driven, 1e-9),
        "collisions": int(sum(r["collision"] for r in rows)),
        "starts_inside_r_safe": len(rows) - len(outside),
        "kept_r_safe_share": (
            float(np.mean([r["kept_r_safe"] for r in outside])) if outside else None
        ),
        "steps_inside_r_safe_share": float(
            sum(r["steps_inside_r_safe"] for r in rows) / len(track)
        ),
        "merged": len(merges),
        "time_to_merge_mean_s": float(np.mean(merges)) if merges else None,
        "min_distance_mean_m": float(np.mean([r["min_distance_m"] for r in rows])),
    }


def evaluate_offline(
    policy: Any | Callable[[np.ndarray], Any] | str,
    *,
    env_kwargs: dict[str, Any] | None = None,
    split: str = "test",
    filter_kwargs: dict[str, Any] | None = None,
    seed: int = 0,
    n_episodes: int | None = None,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Roll ``policy`` out over every episode of ``split`` and summarize.

    Parameters
    ----------
    policy : SB3 model, callable ``obs -> action``, or ``"dataset"``
        ``"dataset"`` replays the recorded ego (the reference a policy follows).
    env_kwargs : dict, optional
        ``NGSIMMerge-v0`` keywords (``data_dir``, ``ego_noise``, ...);
        ``split`` and ``rollout_length=None`` are set here.
    filter_kwargs : dict, optional
        If given, the policy acts through ``PCBFWrapper(env, **filter_kwargs)``
        (``{}``: the default filter).
    seed : int
        Episode ``i`` is reset with ``seed + i`` (the ego's noise).
    n_episodes : int, optional
        Only the split's first ``n_episodes`` (default: all).

    Returns
    -------
    rows : list of dict
        One per episode (:func:`episode_row`, without its private ``_track``).
    summary : dict
        :func:`summarize`.
    """
    kw = {**(env_kwargs or {}), "split": split, "rollout_length": None}
    env: gym.Env[Any, Any] = gym.make("NGSIMMerge-v0", **kw)
    if filter_kwargs is not None:
        if isinstance(policy, str):
            raise InvalidArgumentError(
                "filter_kwargs", "the dataset ego is not filtered"
            )
        env = PCBFWrapper(env, **filter_kwargs)
    base = env.unwrapped
    c = base.config
    seed = int_at_least("seed", seed, 0)
    n = len(base.episodes) if n_episodes is None else n_episodes
    rows = []
    for i, ep in enumerate(base.episodes[: int_at_least("n_episodes", n, 1)]):
        if isinstance(policy, str):
            if policy != "dataset":
                raise InvalidArgumentError("policy", f"unknown reference {policy!r}")
            positions = ep.ego_p
        else:
            positions = rollout_policy(env, policy, episode=i, seed=seed + i)
        rows.append(
            episode_row(
                ep,
                positions,
                r_safe=c.r_safe,
                collision_distance=c.collision_distance,
                dt=FRAME_DT,
            )
        )
    env.close()
    summary = summarize(rows)
    return [{k: v for k, v in r.items() if k != "_track"} for r in rows], summary
