"""A comparison's figures (:func:`compare_plots`) and the NGSIM figures."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ..config import FilterSettings
from .episode import plot_alpha_study, plot_episode, plot_host_speed_panels
from .summary import plot_learning_curves, plot_metric_bars

__all__ = ["compare_plots", "ngsim_plots"]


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
    from ..train import make_env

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
    """``host_speed.png`` and ``alpha_study.png`` of the featured run (see
    :func:`compare_plots`; none for envs without a ``host_speed_kmh``)."""
    from ..train import load_model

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
    # Both figures deploy the featured model on the comparison's first
    # evaluation episode, with its filter and env keywords.
    shared = {
        "filter_settings": config.filter_settings,
        "env_kwargs": config.env_kwargs,
        "seed": config.eval_config.seed_base,
    }
    paths = {
        "host_speed.png": plot_host_speed_panels(
            model, config.env_id, out / "host_speed.png", **shared
        )
    }
    path, _ = plot_alpha_study(model, config.env_id, out / "alpha_study.png", **shared)
    paths["alpha_study.png"] = path
    return paths
