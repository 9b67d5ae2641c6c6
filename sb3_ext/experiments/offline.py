"""Offline SAPO-RM judged on NGSIMMerge-v0's test split (paper sec. 4.2).

Each test episode is rolled out whole, from its first recorded frame, with the
dataset host replayed, and compared with the dataset ego it should follow:

1. :func:`rollout_positions`: the policy's ego positions (the ``"dataset"``
   reference replays the recorded ego instead); a collision ends the rollout.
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

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

import envs  # noqa: F401  (registers NGSIMMerge-v0)
from envs.ngsim.episodes import MergeEpisode
from envs.ngsim.loader import FRAME_DT
from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.validation import int_at_least

from ..wrappers import PCBFWrapper

__all__ = ["episode_row", "evaluate_offline", "rollout_positions", "summarize"]

#: Lane_ID of the on-ramp and the auxiliary lane (``envs.ngsim.ExtractConfig``).
_RAMP_LANE, _AUX_LANE = 7, 6


def rollout_positions(
    env: gym.Env[Any, Any], policy: Any, episode: int, seed: int
) -> np.ndarray:
    """The ego positions of one whole-episode rollout, shape (n + 1, 2), [m].

    ``env`` is an ``NGSIMMerge-v0`` built with ``rollout_length=None`` (possibly
    wrapped); ``policy`` an SB3 model (deterministic ``predict``) or a callable
    ``obs -> action``.
    """
    obs, _ = env.reset(seed=seed, options={"episode": episode, "start": 0})
    base = env.unwrapped
    out = [base.ego_state()[0]]
    done = False
    while not done:
        if hasattr(policy, "predict"):
            action, _ = policy.predict(obs, deterministic=True)
        else:
            action = policy(obs)
        obs, _, terminated, truncated, _ = env.step(action)
        out.append(base.ego_state()[0])
        done = terminated or truncated
    return np.asarray(out)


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
    driven = sum(r["distance_driven_m"] for r in rows)
    mean_track = [r["tracking_error_mean_m"] * (r["steps"] + 1) for r in rows]
    return {
        "episodes": len(rows),
        "tracking_error_mean_m": float(track.mean()),
        "tracking_error_p95_m": float(np.percentile(track, 95)),
        "tracking_error_per_distance": float(sum(mean_track) / len(track))
        / max(driven / len(rows), 1e-9),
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
            positions = rollout_positions(env, policy, i, seed + i)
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
