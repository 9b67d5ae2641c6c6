"""Figures of NGSIM merge episodes (paper Figs. 4, 7, 8), written as PNG.

Matplotlib runs on the Agg backend; nothing is shown on screen. Axes: ``x`` is
Local_Y (longitudinal) and ``y`` is Local_X (lateral) in metres; the lateral axis
is inverted so the on-ramp (largest Local_X) is drawn at the bottom.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.validation import (
    as_finite_array,
    check_shape,
    integer,
    positive_scalar,
)

from .._io import atomic_write
from .extract import MergeEpisode

__all__ = ["plot_dataset", "plot_policy", "rollout_policy"]

EGO_COLOR = "black"
HOST_COLOR = "tab:blue"
DATA_EGO_COLOR = "tab:green"


def _figure(figsize: tuple[float, float] = (8.0, 4.0)) -> tuple[Any, Any]:
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=110)
    return fig, fig.add_subplot(1, 1, 1)


def _save(fig: Any, path: str | os.PathLike[str]) -> Path:
    out = Path(path)
    if out.suffix.lower() != ".png":
        raise InvalidArgumentError("path", f"must end in .png, got {str(out)!r}")
    out.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(
        out, lambda p: fig.savefig(p, format="png", bbox_inches="tight")
    )


def _save_road_plot(
    fig: Any, ax: Any, title: str, path: str | os.PathLike[str]
) -> Path:
    """Road-frame axes (Local_Y along, Local_X across, lanes top to bottom as
    in the NGSIM drawings), title and legend, then :func:`_save`."""
    ax.invert_yaxis()
    ax.set_xlabel("Local_Y, longitudinal [m]")
    ax.set_ylabel("Local_X, lateral [m]")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path)


def plot_dataset(
    episodes: Sequence[MergeEpisode],
    path: str | os.PathLike[str],
    *,
    max_episodes: int | None = None,
    title: str | None = None,
) -> Path:
    """All ego (black) and host (blue) trajectories of ``episodes`` (Fig. 7).

    Parameters
    ----------
    episodes : sequence of MergeEpisode
    path : path-like
        Output ``.png``.
    max_episodes : int, optional
        Draw only the first ``max_episodes``.
    title : str, optional

    Returns
    -------
    Path
        The written file.
    """
    eps = list(episodes)
    if not eps:
        raise InvalidArgumentError("episodes", "nothing to plot")
    if max_episodes is not None:
        eps = eps[: integer("max_episodes", max_episodes, low=1)]
    fig, ax = _figure()
    for i, e in enumerate(eps):
        for p, color, alpha, label in (
            (e.host_p, HOST_COLOR, 0.7, "host (data)"),
            (e.ego_p, EGO_COLOR, 0.8, "ego (data)"),
        ):
            ax.plot(
                p[:, 0],
                p[:, 1],
                color=color,
                lw=0.8,
                alpha=alpha,
                label=label if i == 0 else None,
            )
        m = e.merge_index
        ax.plot(
            e.ego_p[m, 0],
            e.ego_p[m, 1],
            "o",
            color="tab:red",
            ms=2.5,
            label="merge frame" if i == 0 else None,
        )
    title = title or f"NGSIM I-80 one-on-one merges ({len(eps)} episodes)"
    return _save_road_plot(fig, ax, title, path)


def plot_policy(
    episode: MergeEpisode,
    policy_p: np.ndarray,
    path: str | os.PathLike[str],
    *,
    start: int = 0,
    title: str | None = None,
    r_safe: float | None = None,
) -> Path:
    """A policy's ego trajectory (black) against the dataset's (green, Fig. 4/8).

    Parameters
    ----------
    episode : MergeEpisode
    policy_p : ndarray, shape (n, 2), [m]
        Ego positions of the policy rollout, ``policy_p[0]`` at index ``start``.
    path : path-like
        Output ``.png``.
    start : int
        Dataset index where the rollout began.
    r_safe : float, optional, [m]
        If given, a second panel: the distance to the host over time of the
        policy's ego and of the dataset ego, with ``r_safe`` dashed.
    """
    p = as_finite_array("policy_p", policy_p)
    check_shape("policy_p", p, (None, 2))
    if len(p) < 1:
        raise InvalidArgumentError("policy_p", "needs at least one position")
    integer("start", start, low=0, high=episode.n_steps - 1)
    end = min(start + len(p), episode.n_steps)
    p = p[: end - start]
    fig, ax = _figure((8.0, 6.0) if r_safe is not None else (8.0, 4.0))
    if r_safe is not None:
        ax.remove()
        ax, ax_d = fig.add_subplot(2, 1, 1), fig.add_subplot(2, 1, 2)
        _distance_panel(ax_d, episode, p, start, positive_scalar("r_safe", r_safe))
    for q, color, label, ls in (
        (episode.host_p[start:end], HOST_COLOR, "host (data)", "-"),
        (episode.ego_p[start:end], DATA_EGO_COLOR, "ego (data)", "-"),
        (p, EGO_COLOR, "ego (policy)", "--"),
    ):
        ax.plot(q[:, 0], q[:, 1], color=color, ls=ls, label=label)
    d = np.linalg.norm(episode.host_p[start:end] - p, axis=1)
    title = title or f"{episode.episode_id}: min distance {d.min():.1f} m"
    return _save_road_plot(fig, ax, title, path)


def _distance_panel(
    ax: Any, episode: MergeEpisode, p: np.ndarray, start: int, r_safe: float
) -> None:
    """Distance to the host over the dataset's time [s]: policy, dataset ego,
    ``r_safe``."""
    end = start + len(p)
    t = episode.t[start:end]
    host = episode.host_p[start:end]
    ax.plot(
        t,
        np.linalg.norm(host - episode.ego_p[start:end], axis=1),
        color=DATA_EGO_COLOR,
        label="ego (data)",
    )
    ax.plot(
        t,
        np.linalg.norm(host - p, axis=1),
        color=EGO_COLOR,
        ls="--",
        label="ego (policy)",
    )
    ax.axhline(r_safe, color="tab:red", ls=":", label=f"R_safe = {r_safe:g} m")
    ax.set_xlabel("time from the merge frame [s]")
    ax.set_ylabel("distance to host [m]")
    ax.legend(loc="best", fontsize=8)


def rollout_policy(
    env: Any,
    policy: Callable[[np.ndarray], Any] | Any,
    *,
    episode: int | str = 0,
    start: int = 0,
    n_steps: int | None = None,
    seed: int | None = None,
) -> np.ndarray:
    """Ego positions of one rollout of ``policy`` on an NGSIMMerge env.

    Parameters
    ----------
    env : gymnasium.Env
        ``NGSIMMerge-v0`` (possibly wrapped, e.g. by PCBFWrapper); build it with
        ``rollout_length=None`` to follow a whole episode.
    policy : callable or SB3 model
        ``policy(obs) -> action``, or an object with ``predict(obs,
        deterministic=True)``.
    episode, start
        Passed as ``reset(options=...)``.
    n_steps : int, optional
        Stop after this many steps (default: when the env ends the rollout).
    seed : int, optional
        Passed to ``reset`` (the ego's noise of the rollout).

    Returns
    -------
    ndarray, shape (n + 1, 2), [m]
    """
    obs, _ = env.reset(seed=seed, options={"episode": episode, "start": start})
    base = env.unwrapped
    out = [base.ego_state()[0]]
    steps = 0
    while n_steps is None or steps < n_steps:
        if hasattr(policy, "predict"):
            action, _ = policy.predict(obs, deterministic=True)
        else:
            action = policy(obs)
        obs, _, terminated, truncated, _ = env.step(action)
        out.append(base.ego_state()[0])
        steps += 1
        if terminated or truncated:
            break
    return np.asarray(out)
