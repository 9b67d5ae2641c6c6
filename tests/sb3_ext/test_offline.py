"""sb3_ext.experiments.offline: the test-split figures of offline SAPO-RM."""

from __future__ import annotations

import numpy as np
import pytest

from envs.ngsim.env import NGSIMMergeEnv
from envs.ngsim.loader import FRAME_DT
from pcbf_filter.errors import InvalidArgumentError
from sb3_ext.experiments.offline import episode_row, evaluate_offline, summarize


def _tracker(obs: np.ndarray) -> np.ndarray:
    """A PD tracker of the dataset ego (u_min = -6, u_max = 3 m/s^2)."""
    e, v, vd, t = obs[0:2], obs[2:4], obs[4:6], obs[6:8]
    u = -2.0 * float(e @ t) - 3.0 * float((v - vd) @ t)
    return np.array([np.clip((u + 1.5) / 4.5, -1.0, 1.0)])


@pytest.fixture(scope="module")
def episodes():
    return NGSIMMergeEnv(split="val").episodes


def test_dataset_reference_is_the_closed_form(episodes):
    rows, s = evaluate_offline("dataset", split="val")
    assert len(rows) == s["episodes"] == len(episodes)
    d_min = np.array([e.distance().min() for e in episodes])
    d0 = np.array([e.distance()[0] for e in episodes])
    assert s["tracking_error_mean_m"] == 0.0 and s["tracking_error_p95_m"] == 0.0
    assert s["collisions"] == int((d_min < 4.5).sum())
    assert s["starts_inside_r_safe"] == int((d0 < 8.0).sum())
    outside = d0 >= 8.0
    assert s["kept_r_safe_share"] == pytest.approx(np.mean(d_min[outside] >= 8.0))
    for r, e in zip(rows, episodes, strict=True):
        assert r["min_distance_m"] == pytest.approx(e.distance().min())
        # The dataset ego merges where its lane id changes from 7 to 6.
        k = int(np.flatnonzero((e.ego_lane[:-1] == 7) & (e.ego_lane[1:] == 6))[0])
        if e.ego_lane[0] == 7:
            assert r["time_to_merge_s"] == pytest.approx((k + 1) * FRAME_DT)


def test_a_tracker_follows_and_the_filter_keeps_clear():
    kw = {"env_kwargs": {"heading_alignment": 5.0}, "split": "val", "n_episodes": 40}
    rows, tracked = evaluate_offline(_tracker, **kw)
    _, floored = evaluate_offline(lambda obs: np.array([1.0]), **kw)
    assert len(rows) == 40
    assert tracked["tracking_error_mean_m"] < 0.5
    assert floored["tracking_error_mean_m"] > 10 * tracked["tracking_error_mean_m"]
    assert tracked["merged"] >= 0.8 * tracked["episodes"]
    _, filtered = evaluate_offline(_tracker, filter_kwargs={}, **kw)
    assert tracked["collisions"] > 0 and filtered["collisions"] == 0
    assert filtered["steps_inside_r_safe_share"] < tracked["steps_inside_r_safe_share"]
    again = evaluate_offline(_tracker, **kw)[1]
    assert again == tracked  # seeded


def test_row_and_summary_figures(episodes):
    ep = episodes[0]
    shifted = ep.ego_p + np.array([3.0, 0.0])
    row = episode_row(ep, shifted, r_safe=8.0, collision_distance=4.5, dt=0.1)
    assert row["tracking_error_mean_m"] == pytest.approx(3.0)
    assert row["steps"] == ep.n_steps - 1
    d = np.linalg.norm(shifted - ep.host_p, axis=1)
    assert row["steps_inside_r_safe"] == int((d < 8.0).sum())
    s = summarize([row])
    assert s["tracking_error_p95_m"] == pytest.approx(3.0)
    driven = np.linalg.norm(np.diff(ep.ego_p, axis=0), axis=1).sum()
    assert s["tracking_error_per_distance"] == pytest.approx(3.0 / driven)
    with pytest.raises(InvalidArgumentError, match="rows"):
        summarize([])
    with pytest.raises(InvalidArgumentError, match="policy"):
        evaluate_offline("human", split="val")
    with pytest.raises(InvalidArgumentError, match="filter_kwargs"):
        evaluate_offline("dataset", split="val", filter_kwargs={})
    with pytest.raises(InvalidArgumentError, match="n_episodes"):
        evaluate_offline("dataset", split="val", n_episodes=0)


def test_presets_and_their_checks():
    from sb3_ext.experiments.offline import (
        OFFLINE_PRESETS,
        OfflinePreset,
        train_offline,
    )

    paper = OFFLINE_PRESETS["paper"]
    assert paper.timesteps == 5000 * 4 * 100  # the paper's protocol, whole
    assert dict(paper.env_kwargs) == {} and dict(paper.train_env_kwargs) == {}
    tracking = OFFLINE_PRESETS["tracking"]
    # The start spread is the training env's only: evaluation starts on the data.
    assert "start_spread" not in tracking.env_kwargs
    assert "start_spread" in tracking.train_env_kwargs
    order2 = OFFLINE_PRESETS["tracking-order2"]
    assert order2.saporm_kwargs["filter_kwargs"]["order"] == 2
    assert order2.env_kwargs == tracking.env_kwargs
    with pytest.raises(ValueError, match="n_trajectories"):
        OfflinePreset("x", n_trajectories=0)
    with pytest.raises(ValueError, match="preset"):
        train_offline("papper")
    with pytest.raises(ValueError, match="epochs"):
        train_offline("paper", epochs=0)
    tiny = OfflinePreset("tiny", n_trajectories=8, rollout_length=4, epochs=1)
    model = train_offline(tiny)
    assert model.num_timesteps == 32 and model.n_steps == 32
    assert model.env.envs[0].unwrapped.config.rollout_length == 4
