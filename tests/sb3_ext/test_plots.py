"""sb3_ext.experiments.plots: intervals, units, labels and legends of the
figures, checked on the matplotlib objects (no image comparison)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
import pytest

from pcbf_filter.errors import InvalidArgumentError
from sb3_ext.experiments import plots
from sb3_ext.experiments.config import FilterSettings
from sb3_ext.experiments.plots import _figure
from sb3_ext.experiments.plots import episode as episode_plots


@pytest.fixture
def figures(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """The figures the plot functions save (laid out, not closed)."""
    saved: list[Any] = []

    def keep(fig: Any, path: Any, dpi: int = 110) -> Any:
        fig.tight_layout()
        saved.append(fig)
        return path

    monkeypatch.setattr(_figure, "save", keep)
    return saved


def _texts(fig: Any) -> list[str]:
    """Every string drawn in ``fig``: titles, labels, legends, captions."""
    out = [t.get_text() for t in fig.texts]
    for ax in fig.axes:
        out += [ax.get_title(), ax.get_xlabel(), ax.get_ylabel()]
        legend = ax.get_legend()
        if legend is not None:
            out += [t.get_text() for t in legend.get_texts()]
    return out


def _trace(n: int = 40, *, respawn_at: int | None = None, merge: bool = True) -> dict:
    """A synthetic EpisodeTrace dict at 10 Hz, host 10 m/s, ego 12 m/s."""
    t = 0.1 * np.arange(1, n + 1)
    host_x = 30.0 + 10.0 * t
    if respawn_at is not None:
        host_x[respawn_at:] -= 150.0
    ego_x = 12.0 * t
    nominal = np.full((n, 1), 0.8)
    action = nominal.copy()
    action[10:20] = -0.5  # the filter intervened
    return {
        "t": list(t),
        "distance": list(np.abs(host_x - ego_x)),
        "ego_speed": [12.0] * n,
        "host_speed": [10.0] * n,
        "gap": list(host_x - ego_x),
        "nominal": nominal.tolist(),
        "action": action.tolist(),
        "merged": [merge and k >= n // 2 for k in range(n)],
        "host_xy": [[x, 0.0] for x in host_x],
    }


# ------------------------------------------------------------------ Wilson
def test_wilson_interval_known_values_and_bounds() -> None:
    low, high = plots.wilson_interval([0, 5, 10], [10, 10, 10])
    # Hand values (z = 1.959964): 0/10 -> [0, 0.2775], 5/10 -> [0.2366, 0.7634].
    np.testing.assert_allclose(low, [0.0, 0.2366, 0.7225], atol=1e-4)
    np.testing.assert_allclose(high, [0.2775, 0.7634, 1.0], atol=1e-4)
    rng = np.random.default_rng(0)
    n = rng.integers(1, 50, size=200)
    k = rng.integers(0, n + 1)
    low, high = plots.wilson_interval(k, n)
    assert np.all((low >= 0) & (low <= k / n) & (k / n <= high) & (high <= 1))
    assert np.all(np.isnan(plots.wilson_interval(0, 0)))


@pytest.mark.parametrize(
    ("k", "n", "kw", "match"),
    [
        (3, 2, {}, "trials"),
        (-1, 2, {}, "successes"),
        (np.nan, 2, {}, "successes: contains NaN"),
        (1, np.inf, {}, "trials: contains NaN or infinity"),
        (1, 2, {"confidence": 1.0}, "confidence"),
    ],
)
def test_wilson_interval_rejects_bad_counts(k, n, kw, match) -> None:
    with pytest.raises(InvalidArgumentError, match=match):
        plots.wilson_interval(k, n, **kw)


# ------------------------------------------------------------- metric bars
def _rows() -> pd.DataFrame:
    rows = []
    for filt in (False, True):
        for seed in (0, 1):
            rows.append(
                {
                    "algo": "ppo",
                    "filter": filt,
                    "seed": seed,
                    "episodes": 5,
                    "steps": 600,
                    "mean_return": 50.0 + 30.0 * seed,
                    # One seed collides in every episode, the other never: a
                    # mean +/- std bar would run from -0.21 to 1.21.
                    "collision_rate": float(seed == 0 and not filt),
                    "cost_rate": 0.05,
                    "success_rate": 1.0 if filt else 0.2 * seed,
                }
            )
    return pd.DataFrame(rows)


def test_metric_bars_rate_intervals_stay_in_unit_interval(figures) -> None:
    plots.plot_metric_bars(_rows(), "metrics.png")
    (fig,) = figures
    titles = [ax.get_title() for ax in fig.axes]
    for ax in fig.axes:
        assert ax.get_ylabel(), ax.get_title()
        if "rate" not in ax.get_title():
            continue
        (bars,) = [c for c in ax.containers if hasattr(c, "lines")]
        segs = np.concatenate([s for lc in bars.lines[2] for s in lc.get_segments()])
        assert segs[:, 1].min() >= 0.0 and segs[:, 1].max() <= 1.0, ax.get_title()
    # Pooled collisions of the unfiltered runs: 5 of 10 episodes, Wilson 95 %.
    ax = fig.axes[titles.index("collision rate")]
    (bars,) = [c for c in ax.containers if hasattr(c, "lines")]
    ys = bars.lines[2][0].get_segments()[0][:, 1]
    np.testing.assert_allclose(sorted(ys), [0.2366, 0.7634], atol=1e-4)
    assert any("Wilson" in t for t in _texts(fig))


def test_metric_bars_need_the_counts() -> None:
    with pytest.raises(InvalidArgumentError, match="rows"):
        plots.plot_metric_bars(_rows().drop(columns="episodes"), "x.png")


# ------------------------------------------------------------- episode
def test_episode_figure_units_labels_nominal_and_respawn(figures) -> None:
    plots.plot_episode(_trace(respawn_at=25), "ep.png", title="t")
    (fig,) = figures
    texts = _texts(fig)
    assert not any("km/h" in t for t in texts)
    assert "speed [m/s]" in texts
    assert all(ax.get_ylabel() for ax in fig.axes)
    ax_d, _, ax_u = fig.axes
    legend_u = [t.get_text() for t in ax_u.get_legend().get_texts()]
    assert {"applied", "nominal (policy)"} <= set(legend_u)
    # The nominal line is drawn on top of the applied one, dashed.
    lines = {ln.get_label(): ln for ln in ax_u.get_lines()}
    assert lines["nominal (policy)"].get_zorder() >= lines["applied"].get_zorder()
    assert ax_u.get_lines().index(lines["nominal (policy)"]) > ax_u.get_lines().index(
        lines["applied"]
    )
    assert lines["nominal (policy)"].get_linestyle() == "--"
    # The respawn is marked and the distance line broken there.
    assert "host respawns" in [t.get_text() for t in ax_d.get_legend().get_texts()]
    dist = next(ln for ln in ax_d.get_lines() if ln.get_label() == "ego-host distance")
    assert np.isnan(dist.get_ydata()).sum() == 1
    assert any("respawn" in t.get_text() for t in fig.texts)


def test_host_respawns_detects_only_jumps() -> None:
    np.testing.assert_array_equal(plots.host_respawns(_trace()), [])
    np.testing.assert_array_equal(plots.host_respawns(_trace(respawn_at=25)), [25])
    assert plots.host_respawns({"t": [0.1], "distance": [1.0]}).size == 0


def test_alpha_study_labels_gain_and_nominal(figures, monkeypatch) -> None:
    used: list[FilterSettings] = []

    def fake_trace(model, env_id, *, filtered, filter_settings, env_kwargs, seed):
        used.append(filter_settings)
        return _trace(merge=len(used) == 1)

    monkeypatch.setattr(episode_plots, "_one_trace", fake_trace)
    _, order = plots.plot_alpha_study(None, "RampMerge-v0", "a.png")
    (fig,) = figures
    texts = _texts(fig)
    assert order == {0.75: "behind", 15.0: "no merge"}
    assert "alpha1 = 0.75: merges behind" in texts
    assert "alpha1 = 15: no merge" in texts
    assert not any("merges no merge" in t for t in texts)
    assert "alpha1 = 15: nominal (policy)" in texts
    assert not any("km/h" in t for t in texts if "host_speed_kmh" not in t)
    assert all(ax.get_ylabel() for ax in fig.axes)
    # Order-2 rows (the default) have no `alpha`: the study varies alpha1.
    assert [fs.alpha1 for fs in used] == [0.75, 15.0]
    used.clear()
    plots.plot_alpha_study(
        None, "RampMerge-v0", "a.png", filter_settings=FilterSettings(order=1)
    )
    assert [fs.alpha for fs in used] == [0.75, 15.0]


def test_learning_curves_cost_band_not_negative(figures) -> None:
    runs = [
        [{"timesteps": 100 * i, "return": float(i), "cost": float(c)} for i, c in e]
        for e in ([(i, 0) for i in range(1, 30)], [(i, 9) for i in range(1, 30)])
    ]
    plots.plot_learning_curves({"ppo": runs}, "lc.png", total_timesteps=3000)
    (fig,) = figures
    ax_c = fig.axes[1]
    (band,) = ax_c.collections
    ys = np.concatenate([p.vertices[:, 1] for p in band.get_paths()])
    assert np.nanmin(ys) >= 0.0
    assert any("std over seeds" in t for t in _texts(fig))
