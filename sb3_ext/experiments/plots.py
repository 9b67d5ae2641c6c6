"""Figures of the comparison (matplotlib, Agg backend, PNG).

- :func:`plot_episode`: paper Fig. 3 -- ego-host distance with the R_safe line,
  host speed, and the ego control (nominal vs filtered).
- :func:`plot_host_speed_panels`: Figs. 5-6 -- the same three panels for host
  speeds 20 / 30 / 40 km/h.
- :func:`plot_alpha_study`: Fig. 7 -- filtered deployment with two CBF gains
  (0.75 vs 15): distance and longitudinal gap (merge behind vs ahead).
- :func:`plot_learning_curves`: episode return and cost during training.
- :func:`plot_metric_bars`: the main metrics of the table; rates with 95 %
  Wilson score intervals (:func:`wilson_interval`), stated in the figure.
- :func:`ngsim_plots`: Figs. 4, 7, 8 via ``envs.ngsim.plot`` when present.

Speeds are drawn in m/s, as in the tables and the envs (the env keyword
``host_speed_kmh`` only names the paper's host-speed conditions). A host
respawn (RampMerge: a host that reached the destination is put back upstream)
is marked with a dotted vertical line, and the distance line is broken there.

Featured-run figures (host speeds, alpha study, NGSIM) use the first seed's
SAPORM model if SAPORM is compared, else the first algorithm trained through
the filter, deployed with the filter.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from envs._io import atomic_write

from .config import EvalConfig, FilterSettings

__all__ = [
    "compare_plots",
    "host_respawns",
    "merge_order",
    "ngsim_plots",
    "plot_alpha_study",
    "plot_case_panels",
    "plot_episode",
    "plot_host_speed_panels",
    "plot_learning_curves",
    "plot_metric_bars",
    "wilson_interval",
]

KMH = 1.0 / 3.6  # m/s per km/h


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: str | os.PathLike[str], dpi: int = 110) -> Path:
    """Lay out, write and close ``fig``; returns the path written."""
    captioned = any(t.get_gid() == "caption" for t in fig.texts)
    # Keep the axes above a caption (see _caption).
    fig.tight_layout(rect=(0.0, 0.09 if captioned else 0.0, 1.0, 1.0))
    out = Path(path)
    fmt = out.suffix.lstrip(".") or "png"  # the temporary name has no suffix
    atomic_write(out, lambda tmp: fig.savefig(tmp, dpi=dpi, format=fmt))
    _pyplot().close(fig)
    return out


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
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    _episode_axes(axes, trace, r_safe)
    if title:
        fig.suptitle(title)
    _caption(fig, _EPISODE_CAPTION)
    return _save(fig, path)


def _one_trace(
    model: Any,
    env_id: str,
    *,
    filtered: bool,
    filter_settings: FilterSettings,
    env_kwargs: Mapping[str, Any],
    seed: int,
) -> dict[str, Any]:
    from .evaluate import evaluate_agent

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
    plt = _pyplot()
    fig, axes = plt.subplots(
        len(traces), 3, figsize=(13, 3.2 * len(traces)), squeeze=False
    )
    for row, (label, tr) in zip(axes, traces.items(), strict=True):
        _episode_axes(row, tr, r_safe)
        row[0].set_title(label, fontsize=9, loc="left")
    _caption(fig, _EPISODE_CAPTION)
    return _save(fig, path, dpi=100)


def merge_order(trace: Mapping[str, Any]) -> str:
    """``"behind"`` / ``"ahead"`` of the host at the first merged step (sign of
    the longitudinal gap), or ``"no merge"``."""
    for merged, gap in zip(trace["merged"], trace["gap"], strict=True):
        if merged:
            return "behind" if gap > 0 else "ahead"
    return "no merge"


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
    import dataclasses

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
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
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
    ax_d.axhline(fs.r_safe, color="r", ls="--", lw=1.0, label="R_safe")
    ax_d.set_ylim(bottom=0.0)
    ax_g.axhline(0.0, color="0.5", lw=0.8)
    ax_d.set_ylabel("ego-host distance [m]")
    ax_g.set_ylabel("host x - ego x [m] (> 0: host ahead)")
    ax_u.set_ylabel("ego control a (-1 brake, +1 throttle)")
    ax_u.set_ylim(-1.1, 1.1)
    for ax in axes:
        ax.set_xlabel("t [s]")
        ax.legend(fontsize=7, loc="best")
    if host_speed_kmh is not None:
        fig.suptitle(
            f"{gain} study (order-{fs.order} rows), host {host_speed_kmh * KMH:.1f} "
            f"m/s (host_speed_kmh={host_speed_kmh:g}), PCBF deployment"
        )
    _caption(fig, _EPISODE_CAPTION)
    return _save(fig, path), order


def _curve_on_grid(
    episodes: Sequence[Mapping[str, Any]], key: str, grid: np.ndarray, window: int
) -> np.ndarray:
    if not episodes:
        return np.full_like(grid, np.nan)
    ts = np.array([float(e["timesteps"]) for e in episodes])
    vals = np.array([float(e[key]) for e in episodes])
    kernel = np.ones(min(window, len(vals)))
    smooth = np.convolve(vals, kernel, "full")[: len(vals)] / np.minimum(
        np.arange(1, len(vals) + 1), len(kernel)
    )
    out = np.interp(grid, ts, smooth)
    out[(grid < ts[0]) | (grid > ts[-1])] = np.nan
    return out


def plot_learning_curves(
    curves: Mapping[str, Sequence[Sequence[Mapping[str, Any]]]],
    path: str | os.PathLike[str],
    *,
    total_timesteps: int,
    window: int = 10,
) -> Path:
    """Episode return and cost (steps inside R_safe) vs training steps.

    Parameters
    ----------
    curves : dict of label -> list (one per seed) of training-episode rows
        Rows as recorded by :class:`~sb3_ext.experiments.train.EpisodeRecorderCallback`.
    path : path
    total_timesteps : int
    window : int
        Moving-average window over episodes before averaging seeds.
    """
    plt = _pyplot()
    grid = np.linspace(0.0, float(total_timesteps), 100)
    fig, (ax_r, ax_c) = plt.subplots(1, 2, figsize=(11, 3.8))
    for label, runs in curves.items():
        for ax, key in ((ax_r, "return"), (ax_c, "cost")):
            ys = np.array([_curve_on_grid(r, key, grid, window) for r in runs])
            if ys.size == 0 or np.all(np.isnan(ys)):
                continue
            with np.errstate(all="ignore"), _ignore_nan_warnings():
                mean = np.nanmean(ys, axis=0)
                std = np.nanstd(ys, axis=0)
            (line,) = ax.plot(grid, mean, label=label)
            low = mean - std
            if key == "cost":
                low = np.maximum(low, 0.0)  # a count of steps
            ax.fill_between(grid, low, mean + std, color=line.get_color(), alpha=0.2)
    ax_r.set_ylabel("episode return")
    ax_c.set_ylabel("episode cost (steps inside R_safe)")
    for ax in (ax_r, ax_c):
        ax.set_xlabel("training steps")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="best")
        else:
            ax.text(
                0.5,
                0.5,
                "no finished training episode",
                ha="center",
                transform=ax.transAxes,
            )
    _caption(
        fig,
        f"Lines: mean over seeds of a {window}-episode moving average; "
        "bands: +/- one std over seeds (the cost band is cut at 0).",
    )
    return _save(fig, path)


class _ignore_nan_warnings:
    def __enter__(self) -> None:
        import warnings

        self._ctx = warnings.catch_warnings()
        self._ctx.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc: object) -> None:
        self._ctx.__exit__(*exc)


def _caption(fig: Any, text: str) -> None:
    """A caption under the axes (``_save`` leaves room for figure texts)."""
    fig.text(
        0.01, 0.01, text, fontsize=7, ha="left", va="bottom", wrap=True, gid="caption"
    )


def wilson_interval(
    successes: Any, trials: Any, confidence: float = 0.95
) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval of a binomial proportion, inside [0, 1].

    Parameters
    ----------
    successes, trials : array_like
        Counts ``k`` and ``n`` (broadcast); ``n = 0`` gives ``(nan, nan)``.
    confidence : float, default 0.95
        Two-sided level, in (0, 1).

    Returns
    -------
    low, high : ndarray
        ``(p + z^2/2n -/+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)``,
        ``p = k / n``, ``z`` the normal quantile of ``(1 + confidence) / 2``.

    Raises
    ------
    InvalidArgumentError
        If a count is negative or non-finite, ``k > n``, or ``confidence`` is
        outside (0, 1).
    """
    from scipy.stats import norm

    from pcbf_filter.errors import InvalidArgumentError

    if not 0.0 < float(confidence) < 1.0:
        raise InvalidArgumentError(
            "confidence", f"must be in (0, 1), got {confidence!r}"
        )
    k, n = np.broadcast_arrays(
        np.asarray(successes, dtype=float), np.asarray(trials, dtype=float)
    )
    if not (np.all(np.isfinite(k)) and np.all(np.isfinite(n))):
        raise InvalidArgumentError("successes", "counts must be finite")
    if np.any(k < 0) or np.any(n < 0):
        raise InvalidArgumentError("successes", "counts must be >= 0")
    if np.any(k > n):
        raise InvalidArgumentError("successes", "must be <= trials")
    z = float(norm.ppf(0.5 + 0.5 * float(confidence)))
    with np.errstate(invalid="ignore", divide="ignore"):
        p = k / n
        denom = 1.0 + z * z / n
        centre = (p + z * z / (2.0 * n)) / denom
        half = z * np.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / denom
    # The bounds are exactly 0 at k = 0 and 1 at k = n; say so, not 1 - 1e-16.
    low = np.where(k == 0, 0.0, np.clip(centre - half, 0.0, 1.0))
    high = np.where(k == n, 1.0, np.clip(centre + half, 0.0, 1.0))
    low = np.where(n > 0, low, np.nan)
    high = np.where(n > 0, high, np.nan)
    return low, high


#: (column, panel title, y label, denominator column) of :func:`plot_metric_bars`;
#: rates get Wilson intervals over the pooled denominator.
_BAR_METRICS = (
    ("mean_return", "mean return", "episode return", None),
    ("collision_rate", "collision rate", "fraction of episodes", "episodes"),
    ("cost_rate", "R_safe-violation step rate", "fraction of steps", "steps"),
    ("success_rate", "merge success rate", "fraction of episodes", "episodes"),
)


def plot_metric_bars(rows: Any, path: str | os.PathLike[str]) -> Path:
    """Bars of the main metrics per (algo, filter).

    Parameters
    ----------
    rows : pandas.DataFrame
        One row per evaluated (run, deployment), as ``results.csv``: ``algo``,
        ``filter``, ``episodes``, ``steps`` and the metric columns.
    path : path

    Notes
    -----
    Rates are pooled over seeds (``k / n`` with ``k = rate * n`` summed over the
    rows, ``n`` the episodes or steps) with 95 % Wilson score intervals, which
    stay inside [0, 1]; the step rate's interval treats steps as independent,
    so it is narrower than an interval over episodes would be. The return is
    the mean over seeds +/- one std. The figure's caption says so.

    Raises
    ------
    InvalidArgumentError
        If a needed column is missing.
    """
    import pandas as pd

    from pcbf_filter.errors import InvalidArgumentError

    df = pd.DataFrame(rows)
    need = ["algo", "filter", "episodes", "steps", *(m[0] for m in _BAR_METRICS)]
    missing = [c for c in need if c not in df.columns]
    if missing:
        raise InvalidArgumentError(
            "rows", f"missing column(s) {missing}; pass results.csv rows"
        )
    groups = list(df.groupby(["algo", "filter"], sort=False))
    plt = _pyplot()
    labels = [f"{a}\n{'PCBF' if f else 'none'}" for (a, f), _ in groups]
    colors = ["tab:orange" if f else "tab:blue" for (_, f), _ in groups]
    x = np.arange(len(labels))
    fig, axes = plt.subplots(
        1, len(_BAR_METRICS), figsize=(3.3 * len(_BAR_METRICS), 3.9)
    )
    for ax, (key, name, ylabel, denom) in zip(axes, _BAR_METRICS, strict=True):
        if denom is None:
            vals = [pd.to_numeric(g[key], errors="coerce").dropna() for _, g in groups]
            height = np.array([v.mean() if len(v) else np.nan for v in vals])
            std = np.array([v.std(ddof=1) if len(v) > 1 else 0.0 for v in vals])
            err: Any = np.nan_to_num(std)
        else:
            n = np.array([g[denom].to_numpy(float).sum() for _, g in groups])
            k = np.array(
                [
                    np.round(g[key].to_numpy(float) * g[denom].to_numpy(float)).sum()
                    for _, g in groups
                ]
            )
            with np.errstate(invalid="ignore", divide="ignore"):
                height = k / n
            low, high = wilson_interval(k, n)
            err = np.maximum(
                np.nan_to_num(np.vstack([height - low, high - height])), 0.0
            )
            ax.set_ylim(0.0, 1.05)
        ax.bar(x, np.nan_to_num(height), yerr=err, color=colors, capsize=3)
        ax.set_xticks(x, labels, fontsize=7)
        ax.set_title(name, fontsize=9)
        ax.set_ylabel(ylabel)
    seeds = sorted({len(g) for _, g in groups})
    episodes = sorted({int(v) for v in df["episodes"]})
    _caption(
        fig,
        f"Rates pooled over the seeds ({'/'.join(map(str, seeds))} per bar, "
        f"{'/'.join(map(str, episodes))} evaluation episodes each) with 95 % Wilson "
        "score intervals (the step rate's treats steps as independent); "
        "return: mean over seeds +/- one std.",
    )
    return _save(fig, path)


def ngsim_plots(
    out_dir: str | os.PathLike[str],
    model: Any,
    *,
    env_id: str = "NGSIMMerge-v0",
    env_kwargs: Mapping[str, Any] | None = None,
    filtered: bool = True,
    filter_settings: FilterSettings | None = None,
    episodes: Sequence[int] = (0, 1),
) -> dict[str, Path]:
    """NGSIM figures (paper Figs. 4, 7, 8) through :mod:`envs.ngsim.plot`.

    Writes ``ngsim_dataset.png`` (every extracted ego/host trajectory) and one
    ``ngsim_policy_<i>.png`` per dataset episode ``i``: the policy's whole-episode
    rollout (``rollout_length=None``) against the recorded ego.

    Returns
    -------
    dict of str -> Path
        ``{}`` if the NGSIM code is not installed.
    """
    try:
        from envs.ngsim.plot import plot_dataset, plot_policy, rollout_policy
    except ImportError:
        return {}
    from .train import make_env

    out = Path(out_dir)
    env = make_env(
        env_id,
        env_kwargs={**dict(env_kwargs or {}), "rollout_length": None},
        filtered=filtered,
        filter_settings=filter_settings,
    )
    base = env.unwrapped
    written = {
        "ngsim_dataset.png": plot_dataset(base.episodes, out / "ngsim_dataset.png")
    }
    for i in episodes:
        if not 0 <= i < len(base.episodes):
            continue
        p = rollout_policy(env, model, episode=i, start=0)
        name = f"ngsim_policy_{i}.png"
        written[name] = plot_policy(
            base.episodes[i],
            p,
            out / name,
            title=f"episode {base.episodes[i].episode_id}: "
            f"{'PCBF' if filtered else 'no filter'} policy (black) vs data (green)",
        )
    env.close()
    return written


def compare_plots(
    out: Path,
    config: Any,
    jobs: Sequence[Any],
    results: Mapping[str, Mapping[str, Any]],
) -> dict[str, Path]:
    """All figures of a comparison into ``out`` (called by ``run_compare``).

    Writes ``learning_curves.png``, ``metrics.png``, one ``episode_<algo>_<
    filter>.png`` (Fig. 3) per deployment from the first seed's first
    evaluation episode and, for envs with a ``host_speed_kmh`` keyword,
    ``host_speed.png`` and ``alpha_study.png`` for a featured run (SAPORM if
    compared, else the first algorithm trained through the filter).
    """
    import pandas as pd

    paths: dict[str, Path] = {}
    fs = config.filter_settings
    curves: dict[str, list[list[dict[str, Any]]]] = {}
    first_seed = config.seeds[0]
    for job in jobs:
        res = results[job.name]
        label = (
            f"{job.train.algo} ({'PCBF' if job.train.train_filtered else 'no filter'})"
        )
        curves.setdefault(label, []).append(list(res.get("episodes", [])))
        if job.train.seed != first_seed:
            continue
        for tag, traces in res.get("traces", {}).items():
            if not traces:
                continue
            name = f"episode_{job.train.algo}_{tag}.png"
            paths[name] = plot_episode(
                traces[0],
                out / name,
                r_safe=fs.r_safe,
                title=(
                    f"{job.train.algo}, deployment {tag}, eval seed {traces[0]['seed']}"
                ),
            )
    paths["learning_curves.png"] = plot_learning_curves(
        curves, out / "learning_curves.png", total_timesteps=config.timesteps
    )
    rows = [r for job in jobs for r in results[job.name]["rows"]]
    paths["metrics.png"] = plot_metric_bars(pd.DataFrame(rows), out / "metrics.png")
    paths.update(_featured_plots(out, config, jobs))
    return paths


def _accepts_host_speed(env_id: str, env_kwargs: Mapping[str, Any]) -> bool:
    import gymnasium as gym

    try:
        env = gym.make(env_id, **{**dict(env_kwargs), "host_speed_kmh": 20.0})
    except (TypeError, ValueError):
        return False
    env.close()
    return True


def _featured_plots(out: Path, config: Any, jobs: Sequence[Any]) -> dict[str, Path]:
    from .train import load_model

    ngsim = config.env_id.split(":")[-1].startswith("NGSIMMerge")
    host_speed = not ngsim and _accepts_host_speed(config.env_id, config.env_kwargs)
    if not (ngsim or host_speed):
        return {}
    seed = config.seeds[0]
    candidates = [j for j in jobs if j.train.seed == seed and True in j.eval_filters]
    featured = next((j for j in candidates if j.train.algo == "saporm"), None)
    featured = featured or (candidates[0] if candidates else None)
    if featured is None:
        return {}
    model, _ = load_model(
        out / "runs" / featured.name / "model.zip", featured.train.algo
    )
    ev_seed = config.eval_config.seed_base
    paths = {
        "host_speed.png": plot_host_speed_panels(
            model,
            config.env_id,
            out / "host_speed.png",
            filter_settings=config.filter_settings,
            env_kwargs=config.env_kwargs,
            seed=ev_seed,
        )
    }
    path, _ = plot_alpha_study(
        model,
        config.env_id,
        out / "alpha_study.png",
        filter_settings=config.filter_settings,
        env_kwargs=config.env_kwargs,
        seed=ev_seed,
    )
    paths["alpha_study.png"] = path
    return paths
