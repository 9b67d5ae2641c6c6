"""A comparison's summary figures: learning curves and metric bars."""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from pcbf_filter.errors import InvalidArgumentError

from ..stats import wilson_interval
from . import _figure

__all__ = ["plot_learning_curves", "plot_metric_bars"]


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


@contextmanager
def _ignore_nan_warnings() -> Iterator[None]:
    """Silence numpy's RuntimeWarnings (all-NaN columns where no seed has a
    finished episode yet)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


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
    plt = _figure.pyplot()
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
    _figure.caption(
        fig,
        f"Lines: mean over seeds of a {window}-episode moving average; "
        "bands: +/- one std over seeds (the cost band is cut at 0).",
    )
    return _figure.save(fig, path)


#: (column, panel title, y label, denominator column) of :func:`plot_metric_bars`;
#: rates get Wilson intervals over the pooled denominator.
_BAR_METRICS = (
    ("mean_return", "mean return", "episode return", None),
    ("collision_rate", "collision rate", "fraction of episodes", "episodes"),
    ("cost_rate", "R_safe-violation step rate", "fraction of steps", "steps"),
    ("success_rate", "merge success rate", "fraction of episodes", "episodes"),
)


def _bar_values(groups: list[Any], key: str, denom: str | None) -> tuple[Any, Any]:
    """Bar heights and error bars of one metric over the (algo, filter)
    ``groups``: the mean over seeds +/- one std, or (``denom``: a rate) the
    pooled rate with its 95 % Wilson interval."""
    import pandas as pd

    if denom is None:
        vals = [pd.to_numeric(g[key], errors="coerce").dropna() for _, g in groups]
        height = np.array([v.mean() if len(v) else np.nan for v in vals])
        std = np.array([v.std(ddof=1) if len(v) > 1 else 0.0 for v in vals])
        return height, np.nan_to_num(std)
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
    return height, np.maximum(
        np.nan_to_num(np.vstack([height - low, high - height])), 0.0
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

    df = pd.DataFrame(rows)
    need = ["algo", "filter", "episodes", "steps", *(m[0] for m in _BAR_METRICS)]
    missing = [c for c in need if c not in df.columns]
    if missing:
        raise InvalidArgumentError(
            "rows", f"missing column(s) {missing}; pass results.csv rows"
        )
    groups = list(df.groupby(["algo", "filter"], sort=False))
    labels = [f"{a}\n{'PCBF' if f else 'none'}" for (a, f), _ in groups]
    colors = ["tab:orange" if f else "tab:blue" for (_, f), _ in groups]
    x = np.arange(len(labels))
    fig, axes = _figure.pyplot().subplots(
        1, len(_BAR_METRICS), figsize=(3.3 * len(_BAR_METRICS), 3.9)
    )
    for ax, (key, name, ylabel, denom) in zip(axes, _BAR_METRICS, strict=True):
        height, err = _bar_values(groups, key, denom)
        if denom is not None:
            ax.set_ylim(0.0, 1.05)
        ax.bar(x, np.nan_to_num(height), yerr=err, color=colors, capsize=3)
        ax.set_xticks(x, labels, fontsize=7)
        ax.set_title(name, fontsize=9)
        ax.set_ylabel(ylabel)
    seeds = sorted({len(g) for _, g in groups})
    episodes = sorted({int(v) for v in df["episodes"]})
    _figure.caption(
        fig,
        f"Rates pooled over the seeds ({'/'.join(map(str, seeds))} per bar, "
        f"{'/'.join(map(str, episodes))} evaluation episodes each) with 95 % Wilson "
        "score intervals (the step rate's treats steps as independent); "
        "return: mean over seeds +/- one std.",
    )
    return _figure.save(fig, path)
