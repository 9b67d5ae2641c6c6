"""Episodes of ``benchmarks/filter_safety.py`` that once ended in a collision
behind the default filter, each replayed with its seed: the mechanism named in
each case is what the look-ahead now handles (docs/results.md, filter safety)."""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import gymnasium as gym
import pytest

import envs  # noqa: F401  (registers the ids)
from envs.drivers import make_driver
from sb3_ext import PCBFWrapper

DATA = Path(__file__).resolve().parents[1] / "data"

CASES = [
    # A reactive leader's +1.8 m/s^2 counted on for a second; it braked later.
    ("HighwayRampMerge-v0", {}, "full_throttle", 5031),
    # An IDM follower 63 m behind made braking to a stop rank below braking less.
    ("HighwayRampMerge-v0", {}, "full_throttle", 5060),
    ("HighwayRampMerge-v0", {}, "full_throttle", 5075),
    ("HighwayRampMerge-v0", {"host_speed_range": (15.0, 20.0)}, "throttle_0.6", 5088),
    # Sandwiched: the stop plan looked fine until the 4 s tail's end.
    ("RampMergeMulti-v0", {"host_speed_kmh": 40.0}, "full_throttle", 5033),
    ("RampMergeMulti-v0", {"host_speed_kmh": 40.0}, "throttle_0.6", 5033),
    # Entered a bend above its speed limit with a 2-D action box: the lateral
    # demand entering a bend exceeds kappa v^2 (by 30 % here: it entered a
    # 10.1 m/s bend at 11.1 m/s, lost its braking and collided). The bends'
    # limits sit ego._BEND_SPEED_MARGIN below sqrt(u_n / kappa) for it (with
    # today's 2-D lateral model the episode stays clear without that margin
    # too).
    ("RampMerge2D-v0", {"host_speed_kmh": 20.0}, "full_throttle", 5009),
    # Overtaking a braking host, the ego eased off its throttle step after
    # step (a 5 cm tie band among unrecoverable candidates) and was still
    # beside it when the host (MOBIL) changed lanes into it.
    ("HighwayRampMerge-v0", {"host_lane_change": True}, "throttle_0.3", 5043),
    # Speeding away from a host behind into the lane change: the ego's speed
    # and throttle projected on the path's turned direction (cos of a heading
    # lag of several degrees, for the whole horizon) made every plan look
    # caught from one step to the next (ego._drive).
    ("HighwayRampMerge-v0", {"host_speed_range": (15.0, 20.0)}, "stop_and_go", 5048),
]


class Episode(NamedTuple):
    collided: bool
    steps: int
    infeasible: int  # QP-infeasible steps
    inside: int  # steps inside R_safe
    success: bool  # the env's ``is_success`` at the end


def _replay(env_id, kwargs, driver, seed):
    """One filtered episode."""
    env = PCBFWrapper(gym.make(env_id, **kwargs))
    base = env.unwrapped
    policy = make_driver(driver)
    env.reset(seed=seed)
    policy.reset(seed=seed)
    done, collided, steps, infeasible, inside = False, False, 0, 0, 0
    while not done:
        _, _, term, trunc, info = env.step(policy(base.safety_state()))
        collided |= bool(info.get("collision", False))
        infeasible += info["pcbf"]["status"] != "optimal"
        inside += info["cost"] > 0
        done = term or trunc
        steps += 1
    env.close()
    return Episode(collided, steps, infeasible, inside, bool(info["is_success"]))


@pytest.mark.parametrize(("env_id", "kwargs", "driver", "seed"), CASES)
def test_once_colliding_episode_stays_clear(env_id, kwargs, driver, seed):
    ep = _replay(env_id, kwargs, driver, seed)
    assert not ep.collided
    assert ep.steps > 20  # a real episode, not an early reset


def test_an_unrecoverable_ego_does_not_defer_its_braking(monkeypatch):
    # Why ties are checked held for ranking._TIE_HOLD. RampMerge2D-v0, hosts
    # 60 km/h: the ego brakes for a host behind. Ranking unrecoverable
    # candidates with the 5 cm tie band alone (not checked held for a second)
    # it takes a little less than the best braking step after step and ends
    # with the QP infeasible when the host passes (seed 5000 did so until the
    # threshold kept one step's noise in hand; seeds 5010, 5018 and 5025 of
    # 5000..5029 still do).
    from pcbf_filter.lookahead import ranking

    case = ("RampMerge2D-v0", {"host_speed_kmh": 60.0}, "full_throttle", 5010)
    ep = _replay(*case)
    assert (ep.infeasible, ep.inside) == (0, 0)
    monkeypatch.setattr(ranking, "_TIE_HOLD", 0.0)
    assert _replay(*case).infeasible >= 3


def test_a_drifting_2d_ego_is_steered_back_before_a_host_passes():
    # RampMerge2D-v0, hosts 40 km/h, uniform random actions: the ego drifted
    # towards the main road at 2-3 m/s while the host closed from 30 m; with
    # its offset predicted to decay in a second (lateral velocity and the
    # box's lateral range ignored) the filter acted only 8 m from the host and
    # the ego spent 12 steps inside R_safe. Predicted as the box allows while
    # it brakes (the path runs at 30 degrees to the box's axes: braking pushes
    # the ego off the path), the filter steers it back in time.
    case = ("RampMerge2D-v0", {"host_speed_kmh": 40.0}, "uniform_random", 5025)
    ep = _replay(*case)
    assert not ep.collided and ep.inside == 0


def test_a_spread_no_action_changes_does_not_hold_the_ego_back(monkeypatch):
    # Why the tie band ranking._TIE is not narrower.
    # SumoRampMerge-v0, throttle 0.6: on the ramp's last 20 m, 3.5 m beside the
    # right main lane, every candidate's margin is set by hosts passing beside,
    # a few cm apart. With a 1 cm tie band braking's slightly larger margin won
    # step after step and the ego crawled there while more hosts passed (70
    # steps inside R_safe, no merge in the time limit); the 5 cm band, checked
    # held for 1 s, keeps the policy's throttle.
    pytest.importorskip("traci", reason="needs the extra pcbf-sb3[sumo]")
    from pcbf_filter.lookahead import ranking

    case = ("SumoRampMerge-v0", {}, "throttle_0.6", 5028)
    ep = _replay(*case)
    assert not ep.collided and ep.inside <= 25 and ep.steps < 280
    monkeypatch.setattr(ranking, "_TIE", 0.01)
    narrow = _replay(*case)
    assert narrow.inside >= 2 * ep.inside and narrow.steps > ep.steps


def test_a_2d_ego_pushed_off_its_path_is_kept_from_the_main_road(monkeypatch):
    # RampMerge2D-v0, hosts 60 km/h: the nominal actions (recorded open loop)
    # of benchmarks/filter_safety.py's trained PPO, which steers off the ramp
    # towards the main road from the first step (unfiltered it leaves the
    # road after ~40 steps, before any host is near). The backups' path
    # follower was a stiff PD whose demand, 5 m off the path at 5 m/s, far
    # exceeded the box: its clipped action accelerated along the path instead
    # of braking, the ego stopped 6 m from the main lane and a host passed
    # within R_safe (7 steps, 8 QP-infeasible). Closing the error at the rate
    # the box gives (as the prediction does), the filter keeps it clear.
    import functools

    import numpy as np

    from pcbf_filter.lookahead import prediction

    actions = np.load(DATA / "ppo2d_60kmh_seed5037_actions.npy")

    def replay():
        env = PCBFWrapper(gym.make("RampMerge2D-v0", host_speed_kmh=60.0))
        env.reset(seed=5037)
        inside = infeasible = 0
        for a in actions:
            _, _, term, trunc, info = env.step(a)
            assert not info["collision"]
            inside += info["cost"] > 0
            infeasible += info["pcbf"]["status"] != "optimal"
            if term or trunc:
                break
        return inside, infeasible

    assert replay() == (0, 0)
    monkeypatch.setattr(
        prediction, "_Ego", functools.partial(prediction._Ego, pd_follower=True)
    )
    inside, infeasible = replay()
    assert inside >= 3 and infeasible >= 3


@pytest.mark.parametrize("seed", [5001, 5006])
def test_a_host_that_speeds_up_again_is_allowed_for(seed):
    # HighwayRampMerge-v0, coast, hosts 22-28 m/s: the guard kept a plan that
    # got ahead of a host coming from behind in the next lane, and that host
    # (IDM, below its desired speed) sped up (seed 5001: 1 m/s^2 against the
    # 0.1 it reported). Counting on its reported acceleration alone
    # (host_accel_spread=0) the ego ends up inside R_safe with the QP
    # infeasible; with the default bound (the prediction's "Unpredicted
    # acceleration") it never does.
    case = ("HighwayRampMerge-v0", {}, "coast", seed)
    ep = _replay(*case)
    assert (ep.infeasible, ep.inside) == (0, 0)
    ep = _replay("HighwayRampMerge-v0", {"host_accel_spread": 0.0}, "coast", seed)
    assert ep.inside >= 1 and ep.infeasible >= 1


def test_reactive_hosts_keep_the_short_tail_in_the_ranking(monkeypatch):
    # Why ranking.RANK_TAIL is for vehicles that do not yield only.
    # HighwayRampMerge-v0, hosts 22-28 m/s (IDM drivers, which react), coast:
    # with the reactive hosts' tail as long as RANK_TAIL too, the ranking
    # holds the ego back and it does not merge in the time limit; with TAIL
    # for them it merges. (When the rule came in, seeds 5036 and 5094 of the
    # coasting and speed-holding rows collided with the longer tail; with
    # today's look-ahead they stay clear either way.)
    from pcbf_filter.lookahead import sampled

    case = ("HighwayRampMerge-v0", {}, "coast", 5036)
    ep = _replay(*case)
    assert ep.success and not ep.collided
    monkeypatch.setattr(sampled, "_tails", lambda pred, tail: tail)
    held_back = _replay(*case)
    assert not held_back.success and held_back.steps > ep.steps


@pytest.mark.parametrize("seed", [54, 126])
def test_full_throttle_behind_a_slower_host_on_the_three_host_ramp(seed):
    # benchmarks/env_speed.py's conflict shares (RampMergeMulti-v0, default
    # settings, action +1, seeds 0..199): the ego reaches 22 m/s on the ramp
    # behind a host at 11 m/s. These two seeds collided behind the filter:
    # on the ramp's last bend full braking slows the ego by 0.2 m/s^2 less
    # than the action's tangential part (ego._Ego._realised_rate), which took
    # it past the point of no return between two steps (seed 54); once no
    # action kept R_safe, the ranking traded the host ahead for a host
    # respawned 140 m behind (seed 126; ranking.followers).
    ep = _replay("RampMergeMulti-v0", {}, "full_throttle", seed)
    assert ep.steps > 20
    assert not ep.collided
