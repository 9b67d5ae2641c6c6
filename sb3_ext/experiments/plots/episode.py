"""One evaluated episode's panels: distance, speeds, control (paper Figs. 3,
5-6) and the CBF-gain study (Fig. 7)."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..config import EvalConfig, FilterSettings
from . import _figure

__all__ = [
    "host_respawns",
    "merge_order",
    "plot_alpha_study",
    "plot_case_panels",
    "plot_episode",
    "plot_host_speed_panels",
]

KMH = 1.0 / 3.6  # m/s per km/h


def host_respawns(trace: Mapping[str, Any]) -> np.ndarray:
    """Indices of the steps where the traced host was respawned.

    A respawn is a jump of the host position that its speed cannot explain:
    ``|p_k - p_{k-1}| > 3 max(v_{k-1}, v_k) (t_k - t_{k-1}) + 5 m``.

    Parameters
    ----------
    trace : dict
        An :class:`~sb3_ext.experiments.evaluate.EpisodeTrace` dict (``t`` [s],
        ``host_xy`` [m], ``host_speed`` [m/s]); without ``host_xy`` nothing is
        detected.

    Returns
    -------
    ndarray of int, shape (r,)
        ``k`` such that the host was respawned between steps ``k - 1`` and ``k``.
    """
    xy = np.asarray(trace.get("host_xy", []), dtype=float)
    if xy.ndim != 2 or len(xy) < 2:
        return np.zeros(0, dtype=int)
    t = np.asarray(trace["t"], dtype=float)
    v = np.asarray(trace.get("host_speed", np.zeros(len(xy))), dtype=float)
    with np.errstate(invalid="ignore"):
        jump = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        reach = 3.0 * np.fmax(v[:-1], v[1:]) * np.abs(np.diff(t)) + 5.0
        hit = jump > np.nan_to_num(reach, nan=5.0)
    return np.flatnonzero(hit) + 1


def _broken(y: Any, at: np.ndarray) -> np.ndarray:
    """``y`` as floats with a NaN before each index of ``at`` (a gap in a line
    plot instead of a vertical segment)."""
    out = np.asarray(y, dtype=float)
    return np.insert(out, at, np.nan) if at.size else out


def _mark_respawns(
    axes: Sequence[Any], t: np.ndarray, at: np.ndarray, *, label: bool
) -> None:
    for i, k in enumerate(at):
        x = 0.5 * (t[k - 1] + t[k])
        for j, ax in enumerate(axes):
            ax.axvline(
                x,
                color="0.35",
                ls=":",
                lw=1.0,
                label="host respawns" if (label and i == 0 and j == 0) else None,
            )


_EPISODE_CAPTION = (
    "Control: applied (solid) and the policy's nominal action (dashed; they "
    "coincide where the filter did not intervene). Dotted vertical line: the "
    "host respawns upstream (the distance line is broken there). Speeds in m/s."
)


def _episode_axes(axes: Sequence[Any], trace: Mapping[str, Any], r_safe: float) -> None:
    t = np.asarray(trace["t"], dtype=float)
    respawn = host_respawns(trace)
    t_gap = _broken(t, respawn)
    ax_d, ax_v, ax_u = axes
    ax_d.plot(
        t_gap,
        _broken(trace["distance"], respawn),
        color="k",
        lw=1.2,
        label="ego-host distance",
    )
    ax_d.axhline(r_safe, color="r", ls="--", lw=1.0, label=f"R_safe = {r_safe:g} m")
    ax_d.set_ylim(bottom=0.0)
    ax_d.set_ylabel("distance [m]")
    ax_v.plot(
        t_gap,
        _broken(trace["host_speed"], respawn),
        color="tab:blue",
        label="host",
    )
    ax_v.plot(
        t, np.asarray(trace["ego_speed"], dtype=float), color="tab:green", label="ego"
    )
    ax_v.set_ylabel("speed [m/s]")
    nominal = np.asarray(trace["nominal"], dtype=float)
    applied = np.asarray(trace["action"], dtype=float)
    if nominal.size:
        # Applied underneath and wider, nominal dashed on top: both stay
        # visible where the filter did not change the action.
        ax_u.plot(t, applied[:, 0], color="tab:orange", lw=2.2, label="applied")
        ax_u.plot(
            t, nominal[:, 0], color="k", ls="--", lw=0.9, label="nominal (policy)"
        )
    ax_u.set_ylim(-1.1, 1.1)
    ax_u.set_ylabel("ego control a (-1 brake, +1 throttle)")
    _mark_respawns(axes, t, respawn, label=True)
    _finish_axes(axes)


def _finish_axes(axes: Sequence[Any]) -> None:
    for ax in axes:
        ax.set_xlabel("t [s]")
        ax.legend(fontsize=7, loc="best")


def plot_episode(
    trace: Mapping[str, Any],
    path: str | os.PathLike[str],
    *,
    r_safe: float = 8.0,
    title: str | None = None,
) -> Path:
    """Paper Fig. 3 for one evaluated episode.

    Parameters
    ----------
    trace : dict
        An :class:`~sb3_ext.experiments.evaluate.EpisodeTrace` dict.
    path : path
        PNG to write.
    r_safe : float, [m]
    title : str, optional

    Returns
    -------
    Path
    """
    plt = _figure.pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    _episode_axes(axes, trace, r_safe)
    if title:
        fig.suptitle(title)
    _figure.caption(fig, _EPISODE_CAPTION)
    return _figure.save(fig, path)


def _one_trace(
    model: Any,
    env_id: str,
    *,
    filtered: bool,
    filter_settings: FilterSettings,
    env_kwargs: Mapping[str, Any],
    seed: int,
) -> dict[str, Any]:
    from ..evaluate import evaluate_agent

    ev = evaluate_agent(
        model,
        env_id,
        filtered=filtered,
        filter_settings=filter_settings,
        env_kwargs=env_kwargs,
        eval_config=EvalConfig(episodes=1, seed_base=seed, record_episodes=1),
    )
    return ev.traces[0]


def plot_host_speed_panels(
    model: Any,
    env_id: str,
    path: str | os.PathLike[str],
    *,
    speeds_kmh: Sequence[float] = (20.0, 30.0, 40.0),
    filtered: bool = True,
    filter_settings: FilterSettings | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    seed: int = 10_000,
) -> Path:
    """Figs. 5-6: one episode per host speed (env keyword ``host_speed_kmh``).

    Returns
    -------
    Path
        The PNG (one row of Fig. 3 panels per speed).
    """
    fs = filter_settings or FilterSettings()
    traces = [
        _one_trace(
            model,
            env_id,
            filtered=filtered,
            filter_settings=fs,
            env_kwargs={**dict(env_kwargs or {}), "host_speed_kmh": float(v)},
            seed=seed,
        )
        for v in speeds_kmh
    ]
    labels = [
        f"host {v * KMH:.1f} m/s (host_speed_kmh={v:g}), "
        f"{'PCBF' if filtered else 'no filter'}"
        for v in speeds_kmh
    ]
    return plot_case_panels(
        dict(zip(labels, traces, strict=True)), path, r_safe=fs.r_safe
    )


def plot_case_panels(
    traces: Mapping[str, Mapping[str, Any]],
    path: str | os.PathLike[str],
    *,
    r_safe: float = 8.0,
) -> Path:
    """One row of Fig. 3 panels (distance, speeds, control) per case.

    Parameters
    ----------
    traces : dict of str -> trace
        Row title -> :class:`~sb3_ext.experiments.evaluate.EpisodeTrace` dict
        (e.g. one policy per host speed, each trained for it: Figs. 5-6).
    path : path
        PNG to write.
    r_safe : float, [m]

    Returns
    -------
    Path
    """
    plt = _figure.pyplot()
    fig, axes = plt.subplots(
        len(traces), 3, figsize=(13, 3.2 * len(traces)), squeeze=False
    )
    for row, (label, tr) in zip(axes, traces.items(), strict=True):
        _episode_axes(row, tr, r_safe)
        row[0].set_title(label, fontsize=9, loc="left")
    _figure.caption(fig, _EPISODE_CAPTION)
    return _figure.save(fig, path, dpi=100)


def merge_order(trace: Mapping[str, Any]) -> str:
    """``"behind"`` / ``"ahead"`` of the host at the first merged step (sign of
    the longitudinal gap), or ``"no merge"``."""
    for merged, gap in zip(trace["merged"], trace["gap"], strict=True):
        if merged:
            return "behind" if gap > 0 else "ahead"
    return "no merge"


def _alpha_lines(
    axes: Sequence[Any], traces: Mapping[float, Mapping[str, Any]], gain: str
) -> dict[float, str]:
    """Each gain's distance, gap and control lines (one colour per gain);
    returns each gain's :func:`merge_order`."""
    ax_d, ax_g, ax_u = axes
    order = {}
    respawned = False
    for a, tr in traces.items():
        order[a] = merge_order(tr)
        outcome = "no merge" if order[a] == "no merge" else f"merges {order[a]}"
        lab = f"{gain} = {a:g}: {outcome}"
        t = np.asarray(tr["t"], dtype=float)
        at = host_respawns(tr)
        (line,) = ax_d.plot(_broken(t, at), _broken(tr["distance"], at), label=lab)
        color = line.get_color()
        ax_g.plot(_broken(t, at), _broken(tr["gap"], at), color=color, label=lab)
        ax_u.plot(t, np.asarray(tr["action"])[:, 0], color=color, lw=2.0, label=lab)
        ax_u.plot(
            t,
            np.asarray(tr["nominal"])[:, 0],
            color=color,
            ls="--",
            lw=0.9,
            alpha=0.9,
            label=f"{gain} = {a:g}: nominal (policy)",
        )
        _mark_respawns(axes, t, at, label=not respawned)
        respawned = respawned or bool(at.size)
    return order


def _alpha_axes(axes: Sequence[Any], r_safe: float) -> None:
    ax_d, ax_g, ax_u = axes
    ax_d.axhline(r_safe, color="r", ls="--", lw=1.0, label="R_safe")
    ax_d.set_ylim(bottom=0.0)
    ax_g.axhline(0.0, color="0.5", lw=0.8)
    ax_d.set_ylabel("ego-host distance [m]")
    ax_g.set_ylabel("host x - ego x [m] (> 0: host ahead)")
    ax_u.set_ylabel("ego control a (-1 brake, +1 throttle)")
    ax_u.set_ylim(-1.1, 1.1)
    _finish_axes(axes)


def plot_alpha_study(
    model: Any,
    env_id: str,
    path: str | os.PathLike[str],
    *,
    alphas: Sequence[float] = (0.75, 15.0),
    host_speed_kmh: float | None = 20.0,
    filter_settings: FilterSettings | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    seed: int = 10_000,
) -> tuple[Path, dict[float, str]]:
    """Fig. 7: filtered deployment of one policy with different CBF gains.

    Panels: distance (with R_safe), longitudinal gap host x - ego x (> 0: the
    host is ahead, i.e. the ego merges behind it) and the control (applied and
    nominal).

    The varied gain is the rows' first gain (``FilterConfig.gain``): ``alpha``
    for the paper's order-1 rows, ``alpha1`` for order-2 rows (where ``alpha``
    is unused, so varying it would draw one deployment twice).

    Returns
    -------
    path : Path
    order : dict of gain -> {"behind", "ahead", "no merge"}
    """
    fs = filter_settings or FilterSettings()
    gain = "alpha" if fs.order == 1 else "alpha1"
    kw = dict(env_kwargs or {})
    if host_speed_kmh is not None:
        kw["host_speed_kmh"] = float(host_speed_kmh)
    traces = {
        float(a): _one_trace(
            model,
            env_id,
            filtered=True,
            filter_settings=dataclasses.replace(fs, **{gain: float(a)}),
            env_kwargs=kw,
            seed=seed,
        )
        for a in alphas
    }
    fig, axes = _figure.pyplot().subplots(1, 3, figsize=(13, 3.6))
    order = _alpha_lines(axes, traces, gain)
    _alpha_axes(axes, fs.r_safe)
    if host_speed_kmh is not None:
        fig.suptitle(
            f"{gain} study (order-{fs.order} rows), host {host_speed_kmh * KMH:.1f} "
            f"m/s (host_speed_kmh={host_speed_kmh:g}), PCBF deployment"
        )
    _figure.caption(fig, _EPISODE_CAPTION)
    return _figure.save(fig, path), order
