"""The look-ahead backup check against closed-form oracles, and the filter that
uses it choosing the only safe action."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pcbf_filter import (
    CBFQP,
    FilterConfig,
    SafetyFilter,
    SafetyState,
    backup_names,
    lookahead_margins,
)
from pcbf_filter.lookahead import (
    TAIL,
    backup_actions,
    choose_action,
    tangential_range,
)

KW = dict(r_safe=8.0, z=0.0, horizon=6.0, step=0.2, margin=0.0)
BRAKE, HOLD, THROTTLE = 0, 1, 2


def straight(p_o, v_o, v_e=10.0, a_o=None, dt=0.1, **extra):
    """Ego at the origin driving +x at ``v_e``; 1-D action a -> u = 4.5 a - 1.5
    (the RampMerge map: -6 .. 3 m/s^2)."""
    k = len(p_o)
    return SafetyState(
        p_ego=[0.0, 0.0],
        v_ego=[v_e, 0.0],
        p_others=np.reshape(p_o, (k, 2)),
        v_others=np.reshape(v_o, (k, 2)),
        accel_others=None if a_o is None else np.reshape(a_o, (k, 2)),
        action_matrix=[[4.5], [0.0]],
        action_offset=[-1.5, 0.0],
        action_low=[-1.0],
        action_high=[1.0],
        dt=dt,
        **extra,
    )


def test_brake_margin_is_the_stopping_distance_oracle():
    # First step at a = -1 (u = -6): 10 * 0.1 - 3 * 0.01 = 0.97 m, v = 9.4;
    # then 9.4^2 / 12 m to the stop: 0.97 + 7.363 = 8.333 m travelled.
    m = lookahead_margins(straight([[50.0, 0.0]], [[0.0, 0.0]]), [[-1.0]], **KW)[0]
    assert m[BRAKE] == pytest.approx(50.0 - (0.97 + 9.4**2 / 12.0) - 8.0)
    assert m[HOLD] == pytest.approx(-8.0)  # drives into the standing host
    assert m[THROTTLE] == pytest.approx(-8.0)
    assert m[3] == pytest.approx(m[BRAKE])  # matching a standing host = stopping


@pytest.mark.parametrize("u_n", [0.0, 5.0, -8.0])
def test_braking_on_a_bend_counts_on_the_speed_it_keeps(u_n):
    # The path follower's lateral u_n [m/s^2] is part of the action's offset
    # (RampMerge-v0 on its bend): full braking, u = (-6, u_n) held over a
    # step, changes the speed by (|v + u dt| - |v|) / dt, less than -6: the
    # backup brakes at that rate after its first step. Closed form as in the
    # stopping-distance oracle above, with that rate.
    s = SafetyState(
        p_ego=[0.0, 0.0],
        v_ego=[10.0, 0.0],
        p_others=[[50.0, 0.0]],
        v_others=[[0.0, 0.0]],
        action_matrix=[[4.5], [0.0]],
        action_offset=[-1.5, u_n],
        action_low=[-1.0],
        action_high=[1.0],
        dt=0.1,
    )
    rate = (np.hypot(10.0 - 0.6, 0.1 * u_n) - 10.0) / 0.1
    assert rate == pytest.approx(-6.0) if u_n == 0.0 else rate > -6.0
    m = lookahead_margins(s, [[-1.0]], **KW)[0, BRAKE]
    assert m == pytest.approx(50.0 - (0.97 + 9.4**2 / (2.0 * -rate)) - 8.0)


@pytest.mark.parametrize("deg", [0.0, 8.0, 25.0])
def test_a_heading_that_lags_its_path_keeps_its_speed_and_range(deg):
    # A vehicle that accelerates along its heading (v = speed * h, M = 4.5 h,
    # u0 = -1.5 h; highway-env's and SUMO's ego) whose path has turned by
    # ``deg`` before it: it carries its 10 m/s and its -6 .. 3 m/s^2 into the
    # path, so its range and its stopping oracle are those of the straight
    # ego (projected on the path they would shrink by cos(deg)).
    h = np.array([np.cos(np.radians(deg)), np.sin(np.radians(deg))])
    s = SafetyState(
        p_ego=[0.0, 0.0],
        v_ego=10.0 * h,
        p_others=[[50.0, 0.0]],
        v_others=[[0.0, 0.0]],
        action_matrix=(4.5 * h)[:, None],
        action_offset=-1.5 * h,
        action_low=[-1.0],
        action_high=[1.0],
        dt=0.1,
        path=[[-10.0, 0.0], [200.0, 0.0]],
    )
    assert tangential_range(s) == pytest.approx((-6.0, 3.0))
    m = lookahead_margins(s, [[-1.0]], **KW)[0, BRAKE]
    assert m == pytest.approx(50.0 - (0.97 + 9.4**2 / 12.0) - 8.0)
    # A point mass whose velocity is not along its map (a path follower's
    # lateral correction, the RampMerge family) moves along the path: its
    # speed and range there are the projections.
    s = dataclasses.replace(s, v_ego=[10.0, 0.0])
    lo, hi = tangential_range(s)
    c = np.cos(np.radians(deg))
    assert (lo, hi) == pytest.approx((-6.0 * c, 3.0 * c))


def test_held_candidate_is_the_constant_acceleration_oracle():
    # Coasting (a = 0: u = -1.5 m/s^2) held 1 s after the first step, then
    # each backup: 0.9925 m in the first step (v 9.85), 9.85 - 0.75 = 9.1 m in
    # the hold (v 8.35), then 8.35^2 / 12 m to a stop.
    s = straight([[50.0, 0.0]], [[0.0, 0.0]])
    m = lookahead_margins(s, [[0.0]], **KW, held_for=1.0)[0]
    assert m[BRAKE] == pytest.approx(50.0 - (0.9925 + 9.1 + 8.35**2 / 12.0) - 8.0)
    assert np.array_equal(
        lookahead_margins(s, [[0.0]], **KW, held_for=0.0),
        lookahead_margins(s, [[0.0]], **KW),
    )
    # Held braking stops the ego and keeps it standing (no reverse): the same
    # as braking at once, from 1 m/s and from 10 m/s.
    for v_e in (1.0, 10.0):
        s = straight([[50.0, 0.0]], [[0.0, 0.0]], v_e=v_e)
        held = lookahead_margins(s, [[-1.0]], **KW, held_for=2.0)[0, BRAKE]
        now = lookahead_margins(s, [[-1.0]], **KW)[0, BRAKE]
        assert held == pytest.approx(now, abs=1e-9)
    # Held full throttle stops at the speed cap (12 m/s) and holds it.
    s = straight([[500.0, 0.0]], [[0.0, 0.0]], speed_max=12.0)
    m = lookahead_margins(s, [[1.0]], **KW, held_for=1.0)[0, BRAKE]
    t_up = (12.0 - 10.3) / 3.0
    ran = 1.015 + 10.3 * t_up + 1.5 * t_up**2 + 12.0 * (1.0 - t_up) + 144.0 / 12.0
    assert m == pytest.approx(500.0 - ran - 8.0)
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="held_for"):
            lookahead_margins(s, [[1.0]], **KW, held_for=bad)


def test_faster_host_behind_needs_throttle_or_matching():
    s = straight([[-50.0, 0.0]], [[20.0, 0.0]])
    m = lookahead_margins(s, [[1.0]], **KW)[0]
    assert m[BRAKE] < 0 and m[HOLD] < 0  # rear-ended
    assert m[THROTTLE] > 0 and m[3] > 0  # full throttle / speed up to 20 m/s
    # Matching 20 m/s from 10.3 m/s at 3 m/s^2 (3.23 s): the gap shrinks by the
    # area between the speed profiles, then stays.
    v1, t_up = 10.3, (20.0 - 10.3) / 3.0
    closing = 50.0 - (20.0 - 10.0) * 0.1 - 0.5 * (20.0 - v1) * t_up + 0.005 * 0
    assert m[3] == pytest.approx(closing - 8.0, abs=0.05)


def test_stopped_ego_beside_a_lane_sees_the_next_host_in_the_tail():
    """A stopped ego 6 m beside a lane: a host passing within the horizon plus
    TAIL violates; one that passes later is not seen (by design)."""
    lane_y = 6.0
    soon = straight([[-100.0, lane_y]], [[20.0, 0.0]], v_e=0.0)  # passes at 5 s
    late = straight([[-20.0 * (6.1 + TAIL + 3.0), lane_y]], [[20.0, 0.0]], v_e=0.0)
    m_soon = lookahead_margins(soon, [[-1.0]], **KW)[0]
    m_late = lookahead_margins(late, [[-1.0]], **KW)[0]
    assert m_soon[BRAKE] == pytest.approx(lane_y - 8.0, abs=1e-6)
    assert m_late[BRAKE] > 0


def test_noise_margin_grows_with_time():
    s = straight([[50.0, 0.0]], [[0.0, 0.0]], cov_others=[np.eye(2) * 0.25])
    m0 = lookahead_margins(s, [[-1.0]], **KW)[0, BRAKE]
    m1 = lookahead_margins(s, [[-1.0]], **{**KW, "z": 2.0})[0, BRAKE]
    # The ego stops at ~1.6 s but the tail ends at 6.1 + TAIL s: the margin is
    # taken at the closest approach's (latest) segment; every margin is also
    # measured from one step's noise further off, z sqrt(lambda) dt.
    noise = np.sqrt(0.25 * 0.1 * (6.1 + TAIL))
    step = np.sqrt(0.25) * 0.1
    assert m0 - m1 == pytest.approx(2.0 * (noise + step), rel=1e-6)


@pytest.mark.parametrize("dt", [0.05, 0.1, 0.5])
def test_margin_keeps_one_steps_noise_in_hand(dt):
    # Derivation (prediction.py, "Step to step"): one step later a plan's
    # margin can be lower by z sqrt(lambda) dt; the threshold includes it.
    # Shown on a stationary pair: the margin with noise is the margin without
    # less the noise margin of the latest point less z sqrt(lambda_max) dt.
    cov = np.array([[0.3, 0.1], [0.1, 0.2]])
    s = straight([[50.0, 0.0]], [[0.0, 0.0]], cov_others=[cov], dt=dt)
    quiet = straight([[50.0, 0.0]], [[0.0, 0.0]], cov_others=[cov * 0.0], dt=dt)
    z = 2.0
    lam = np.linalg.eigvalsh(cov).max()
    m = lookahead_margins(s, [[-1.0]], **{**KW, "z": z})[0, BRAKE]
    m_quiet = lookahead_margins(quiet, [[-1.0]], **{**KW, "z": z})[0, BRAKE]
    t_last = KW["horizon"] + dt + TAIL  # the tail's end, from now
    expected = z * np.sqrt(lam * dt * t_last) + z * np.sqrt(lam) * dt
    assert m_quiet - m == pytest.approx(expected, rel=1e-9)


HOLD_U0 = 1.0 / 3.0  # u = 4.5 a - 1.5 = 0: the ego keeps its 10 m/s


def test_accel_spread_moves_a_follower_up_by_half_a_t_squared():
    """A host 30 m behind at the ego's speed: with ``accel_spread = 1`` it may
    be 0.5 * 1 * 6^2 = 18 m closer by the horizon (and in the tail, whose
    time is capped there), so holding the speed keeps 30 - 18 - 8 m."""
    plain = straight([[-30.0, 0.0]], [[10.0, 0.0]])
    spread = straight([[-30.0, 0.0]], [[10.0, 0.0]], accel_spread=1.0)
    assert lookahead_margins(plain, [[HOLD_U0]], **KW)[0, HOLD] == pytest.approx(22.0)
    m = lookahead_margins(spread, [[HOLD_U0]], **KW)[0]
    assert m[HOLD] == pytest.approx(30.0 - 18.0 - 8.0)
    # Full throttle pulls away from it, braking lets it close in.
    assert m[THROTTLE] > m[HOLD] > m[BRAKE]
    # The argument overrides the state's bound.
    np.testing.assert_array_equal(
        lookahead_margins(spread, [[HOLD_U0]], **KW, accel_spread=0.0),
        lookahead_margins(plain, [[HOLD_U0]], **KW),
    )


def test_accel_spread_stops_at_the_desired_speed():
    """The same follower with 2 m/s of headroom to its desired speed: it
    gains 2 m/s in 2 s (2 m), then 2 m/s for the other 4 s (8 m): 10 m."""
    s = straight(
        [[-30.0, 0.0]], [[10.0, 0.0]], accel_spread=1.0, others_speed_max=[12.0]
    )
    m = lookahead_margins(s, [[HOLD_U0]], **KW)[0]
    assert m[HOLD] == pytest.approx(30.0 - 10.0 - 8.0)
    at_cap = straight(
        [[-30.0, 0.0]], [[10.0, 0.0]], accel_spread=1.0, others_speed_max=[10.0]
    )
    assert lookahead_margins(at_cap, [[HOLD_U0]], **KW)[0, HOLD] == pytest.approx(22.0)


@pytest.mark.parametrize("bad", [[-1.0], [float("nan")], [1.0, 2.0], "x"])
def test_others_speed_max_is_validated(bad):
    with pytest.raises(ValueError, match="others_speed_max"):
        straight([[-30.0, 0.0]], [[10.0, 0.0]], others_speed_max=bad)


@pytest.mark.parametrize(
    ("p_o", "v_e"),
    [
        ([30.0, 0.0], 10.0),  # a leader: it may speed up, not brake harder
        ([-100.0, 6.0], 0.0),  # a pass beside a stopped ego: as close as before
    ],
)
def test_accel_spread_leaves_leaders_and_passes_beside_alone(p_o, v_e):
    v_o = [[10.0 if v_e else 20.0, 0.0]]
    act = [[HOLD_U0 if v_e else -1.0]]
    plain = lookahead_margins(straight([p_o], v_o, v_e=v_e), act, **KW)
    spread = lookahead_margins(
        straight([p_o], v_o, v_e=v_e, accel_spread=2.0), act, **KW
    )
    col = HOLD if v_e else BRAKE
    assert spread[0, col] == pytest.approx(plain[0, col], abs=1e-9)


def test_filter_reads_accel_spread_from_the_state_unless_configured():
    s = straight([[-30.0, 0.0]], [[10.0, 0.0]], accel_spread=1.0)
    qp = CBFQP(1, -1.0, 1.0)
    own = SafetyFilter(FilterConfig(), qp).filter(s, [HOLD_U0]).backup_margin
    zero = SafetyFilter(FilterConfig(lookahead_accel=0.0), qp).filter(s, [HOLD_U0])
    plain = SafetyFilter(FilterConfig(), qp).filter(
        straight([[-30.0, 0.0]], [[10.0, 0.0]]), [HOLD_U0]
    )
    assert zero.backup_margin == plain.backup_margin > own


@pytest.mark.parametrize("bad", [-1.0, float("nan"), "x"])
def test_accel_spread_is_validated(bad):
    with pytest.raises(ValueError, match="accel_spread"):
        straight([[-30.0, 0.0]], [[10.0, 0.0]], accel_spread=bad)
    with pytest.raises(ValueError, match="lookahead_accel"):
        FilterConfig(lookahead_accel=bad)
    with pytest.raises(ValueError, match="accel_spread"):
        lookahead_margins(
            straight([[-30.0, 0.0]], [[10.0, 0.0]]), [[0.0]], **KW, accel_spread=bad
        )


def test_speed_cap_limits_the_throttle_backup():
    s = straight([[-40.0, 0.0]], [[20.0, 0.0]])
    capped = straight([[-40.0, 0.0]], [[20.0, 0.0]], speed_max=12.0)
    assert lookahead_margins(s, [[1.0]], **KW)[0, THROTTLE] > 0
    assert lookahead_margins(capped, [[1.0]], **KW)[0, THROTTLE] < 0


def test_path_is_followed():
    """On a path that turns 90 degrees left after 20 m, a host standing 30 m
    straight ahead is never reached; one on the path is."""
    path = np.array([[-5.0, 0.0], [20.0, 0.0], [20.0, 200.0]])
    off = straight([[50.0, 0.0]], [[0.0, 0.0]], path=path)
    on = straight([[20.0, 40.0]], [[0.0, 0.0]], path=path)
    assert lookahead_margins(off, [[1.0]], **KW)[0, THROTTLE] > 15.0
    assert lookahead_margins(on, [[1.0]], **KW)[0, THROTTLE] == pytest.approx(-8.0)


def test_shared_paths_give_the_margins_of_fresh_copies():
    """The path geometry is cached by value: views of one frozen polyline (as
    envs hand out), with a 1-D and a 2-D action box (bend limits, cached per
    box), give the margins of fresh copies, every time."""
    base = np.array([[-5.0, 0.0], [20.0, 0.0], [40.0, 10.0], [40.0, 200.0]])
    base.setflags(write=False)
    for n_a in (1, 2, 1, 2):
        M = [[4.5], [0.0]] if n_a == 1 else [[4.5, 0.0], [0.0, 4.5]]
        state = SafetyState(
            p_ego=[0.0, 0.0], v_ego=[10.0, 0.0], p_others=[[30.0, 2.0]],
            v_others=[[0.0, 0.0]], action_matrix=M, action_offset=[-1.5, 0.0],
            action_low=[-1.0] * n_a, action_high=[1.0] * n_a, dt=0.1,
        )  # fmt: skip
        fields = {f: getattr(state, f) for f in state.__dataclass_fields__}
        acts = np.linspace(-1.0, 1.0, 5)[:, None] * np.ones(n_a)
        for i0 in (0, 1):
            shared = SafetyState.unchecked(**{**fields, "path": base[i0:]})
            fresh = SafetyState.unchecked(**{**fields, "path": np.array(base[i0:])})
            assert fresh.path.flags.writeable
            np.testing.assert_array_equal(
                lookahead_margins(shared, acts, **KW),
                lookahead_margins(fresh, acts, **KW),
            )


def test_cached_geometry_and_noise_follow_changed_values():
    """A read-only view does not freeze the memory it shows: after its base
    changes in place, the margins follow the new path and noise (the caches
    key on values, not on memory)."""
    base = np.array([[-5.0, 0.0], [20.0, 0.0], [20.0, 200.0]])
    cov = np.zeros((1, 2, 2))
    view, cov_view = base[:], cov[:]
    view.setflags(write=False)
    cov_view.setflags(write=False)
    state = straight([[50.0, 0.0]], [[0.0, 0.0]])
    fields = {f: getattr(state, f) for f in state.__dataclass_fields__}
    shared = SafetyState.unchecked(**{**fields, "path": view, "cov_others": cov_view})
    kw = {**KW, "z": 2.0}
    before = lookahead_margins(shared, [[1.0]], **kw)
    base[2] = [60.0, 0.0]  # straight on: the host 50 m ahead is now in the way
    cov[0] = np.eye(2)
    after = lookahead_margins(shared, [[1.0]], **kw)
    fresh = SafetyState.unchecked(
        **{**fields, "path": base.copy(), "cov_others": cov.copy()}
    )
    np.testing.assert_array_equal(after, lookahead_margins(fresh, [[1.0]], **kw))
    assert after[0, THROTTLE] < before[0, THROTTLE]


def test_backup_names_and_ranges():
    assert backup_names(2) == ("brake", "hold", "throttle", "match_0", "match_1")
    lo, hi = tangential_range(straight([[50.0, 0.0]], [[0.0, 0.0]]))
    assert (lo, hi) == pytest.approx((-6.0, 3.0))
    m = lookahead_margins(straight(np.zeros((0, 2)), np.zeros((0, 2))), [[0.0]], **KW)
    assert m.shape == (1, 3) and np.all(np.isinf(m))


def test_choose_keeps_a_recoverable_action_and_replaces_one_that_is_not():
    s = straight([[45.0, 0.0]], [[0.0, 0.0]])
    kept = choose_action(s, [0.0], **KW)
    assert not kept.replaced and kept.margin >= 0
    s = straight([[17.5, 0.0]], [[0.0, 0.0]])  # full throttle now: too close
    c = choose_action(s, [1.0], **KW)
    assert c.replaced and c.backup in ("brake", "match_0") and c.margin >= 0
    assert c.action[0] < 0.9
    # The nearest recoverable action to full throttle: a little more throttle
    # would not stop in time.
    m_more = lookahead_margins(s, [[c.action[0] + 0.1]], **KW)[0].max()
    assert m_more < 0


THETA = np.radians(30.0)
T_DIR = np.array([np.cos(THETA), np.sin(THETA)])


def crossing_state(s_e, v_e, x_host):
    """An ego on a straight path that meets a lane (``y = 0``) at the origin at
    30 degrees, ``s_e`` metres before it at ``v_e``; a host on the lane at
    ``x_host`` driving 15 m/s towards the meeting point."""
    v = max(v_e, 0.0)
    return SafetyState(
        p_ego=-s_e * T_DIR,
        v_ego=v * T_DIR,
        p_others=[[x_host, 0.0]],
        v_others=[[15.0, 0.0]],
        action_matrix=(4.5 * T_DIR)[:, None],
        action_offset=-1.5 * T_DIR,
        action_low=[-1.0 if v > 0.6 else (-v / 0.1 + 1.5) / 4.5],  # no reversing
        action_high=[1.0],
        dt=0.1,
        path=np.array([-80.0 * T_DIR, 80.0 * T_DIR]),
    )


def closed_loop_min_distance(f):
    """Drive the crossing 8 s with a driver who wants half throttle."""
    s_e, v_e, x_h, d_min = 30.0, 10.0, -40.0, np.inf
    for _ in range(80):
        res = f.filter(crossing_state(s_e, v_e, x_h), [0.5])
        u = max(4.5 * float(res.action[0]) - 1.5, -v_e / 0.1)
        s_e -= v_e * 0.1 + 0.5 * u * 0.01
        v_e = max(v_e + u * 0.1, 0.0)
        x_h += 1.5
        d_min = min(d_min, float(np.hypot(*(-s_e * T_DIR - [x_h, 0.0]))))
    return d_min


def test_infeasible_qp_falls_back_to_braking_not_to_the_least_violation():
    """The paper's one-step rows at dt = 0.01 are infeasible at this crossing;
    their least-violating action keeps accelerating towards the host, the
    look-ahead fallback brakes to a stop short of the lane, the only backup
    that stays clear."""
    s = crossing_state(30.0, 10.0, -40.0)
    kw = {**KW, "z": FilterConfig().z, "margin": FilterConfig().lookahead_margin}
    m = lookahead_margins(s, [[-1.0]], **kw)[0]
    assert m[BRAKE] > 0 and np.all(m[1:] < 0)  # braking is the only way out
    paper = dict(order=1, alpha=0.75, dt=0.01)
    off = SafetyFilter(FilterConfig(**paper, lookahead="off"), CBFQP(1, -1.0, 1.0))
    fb = SafetyFilter(FilterConfig(**paper, lookahead="fallback"), CBFQP(1, -1.0, 1.0))
    r_off, r_fb = off.filter(s, [0.5]), fb.filter(s, [0.5])
    assert r_off.infeasible and r_fb.infeasible
    assert r_off.fallback == "" and r_off.backup_margin is None
    assert r_off.action[0] > 0.5  # the least violation accelerates
    assert r_fb.fallback == "brake" and r_fb.backup_margin >= 0
    assert r_fb.action[0] < 0.0
    assert closed_loop_min_distance(off) < 8.0
    assert closed_loop_min_distance(fb) > 8.0
    guard = SafetyFilter(FilterConfig(), CBFQP(1, -1.0, 1.0))
    assert closed_loop_min_distance(guard) > 8.0


@pytest.mark.parametrize("mode", ["fallback", "guard"])
def test_filter_and_filter_batch_agree(mode):
    rng = np.random.default_rng(0)
    states, actions = [], []
    for i in range(60):
        k = int(rng.integers(0, 3))
        if i % 2:
            s = straight(
                rng.normal([30.0, 0.0], [25.0, 4.0], (k, 2)),
                rng.normal([8.0, 0.0], [4.0, 0.5], (k, 2)),
                v_e=float(rng.uniform(0.0, 15.0)),
                # Every other one with an unpredicted-acceleration bound.
                accel_spread=1.5 * (i % 4 == 1),
                others_speed_max=rng.uniform(5.0, 15.0, k),
            )
        else:
            s = crossing_state(
                rng.uniform(15.0, 40.0), rng.uniform(5.0, 15.0), rng.uniform(-60, -20)
            )
        states.append(s)
        actions.append(rng.uniform(-1.0, 1.0, 1))
    f = SafetyFilter(FilterConfig(lookahead=mode), CBFQP(1, -1.0, 1.0))
    batch = f.filter_batch(states, np.array(actions))
    n_replaced = 0
    for i, (s, a) in enumerate(zip(states, actions, strict=True)):
        one = f.filter(s, a)
        np.testing.assert_allclose(batch.action[i], one.action, atol=1e-9)
        assert batch[i].fallback == one.fallback
        assert batch[i].status == one.status
        np.testing.assert_allclose(batch.violation[i], one.violation, atol=1e-7)
        n_replaced += one.fallback != ""
    if mode == "guard":
        assert n_replaced > 0  # the test covers replaced actions


@pytest.mark.parametrize("n_a", [1, 2])
def test_margins_are_finite_at_the_limits(n_a):
    """No NaN from the uncapped speed or a box with no throttle left (0 * inf)."""
    M = [[4.5], [0.0]] if n_a == 1 else [[4.5, 0.0], [0.0, 3.0]]
    for high, v in [(1.0, 12.0), (1.0 / 3.0, 0.0), (1.0 / 3.0, 30.0)]:
        s = SafetyState(
            p_ego=[0.0, 0.0], v_ego=[v, 0.0], p_others=[[30.0, 1.0], [-40.0, 0.0]],
            v_others=[[5.0, 0.0], [25.0, 0.0]], action_matrix=M,
            action_offset=[-1.5, 0.0], action_low=[-1.0] * n_a,
            action_high=[high] * n_a, dt=0.1,
        )  # fmt: skip
        m = lookahead_margins(s, np.linspace(-1, 1, 5)[:, None].repeat(n_a, 1), **KW)
        assert np.all(np.isfinite(m))
        c = choose_action(s, np.zeros(n_a), **KW)
        assert np.all(np.isfinite(c.action)) and np.isfinite(c.margin)


_BRAKE_U = 4.474 * -1.0 - 0.854  # [m/s^2] the box's hardest braking


def _sandwich_min_gap(v_e: float, lead: float, behind: float) -> float:
    """Closed loop on a straight lane: a full-throttle ego at ``v_e`` [m/s],
    ``lead`` [m] behind a leader at 11.1 m/s, a non-reactive host ``behind``
    [m] behind at 11.1 m/s (RampMergeMulti-v0's map and noise). Returns the
    smallest leader gap [m] (centre to centre; the footprints touch below
    4.5 m)."""
    filt = SafetyFilter(FilterConfig(), CBFQP(1, -1.0, 1.0))
    x_e, dt = 0.0, 0.1
    x_o, v_o = np.array([-behind, lead]), np.array([11.1, 11.1])
    gaps = []
    for _ in range(100):
        state = SafetyState(
            p_ego=[x_e, 0.0],
            v_ego=[v_e, 0.0],
            p_others=np.stack([x_o, np.zeros(2)], axis=1),
            v_others=np.stack([v_o, np.zeros(2)], axis=1),
            action_matrix=[[4.474], [0.0]],
            action_offset=[-0.854, 0.0],
            # No reverse: braking stops at standstill.
            action_low=[max(-1.0, (0.854 - v_e / dt) / 4.474)],
            action_high=[1.0],
            dt=dt,
            cov_others=np.broadcast_to(0.062 * np.eye(2), (2, 2, 2)),
            cov_ego=0.003 * np.eye(2),
            others_yield=[False, False],
            footprint=(4.5, 1.8),
        )
        u = 4.474 * float(filt.filter(state, [1.0]).action[0]) - 0.854
        x_e += v_e * dt + 0.5 * u * dt * dt
        v_e = max(v_e + u * dt, 0.0)
        x_o = x_o + v_o * dt
        gaps.append(x_o[1] - x_e)
    return min(gaps)


SANDWICHES = [(19.3, 14.8, 90.0), (17.7, 12.8, 140.0), (19.0, 14.0, 135.0)]


@pytest.mark.parametrize(("v_e", "lead", "behind"), SANDWICHES)
def test_a_sandwiched_ego_brakes_as_hard_as_the_leader_needs(v_e, lead, behind):
    """Too fast behind a slower leader with a host far behind, no action keeps
    R_safe: the ego brakes at once and as hard as it can, and comes as close
    to the leader as that braking must (closed form: the gap less
    ``dv^2 / (2 |u|)``), within 0.2 m."""
    best = lead - (v_e - 11.1) ** 2 / (2.0 * -_BRAKE_U)
    assert _sandwich_min_gap(v_e, lead, behind) >= best - 0.2


def test_the_follower_does_not_trade_away_the_leader(monkeypatch):
    """Why followers are ranked apart (ranking.followers): scored by the
    same backup as the leader, braking to a stop ranks below braking less
    whenever its stop lets the follower reach the ego at the end of the
    ranking's tail, and the ego defers its braking step after step until it
    hits the leader."""
    from pcbf_filter.lookahead import ranking

    monkeypatch.setattr(ranking, "followers", lambda state, ignore=None: None)
    gaps = [_sandwich_min_gap(*case) for case in SANDWICHES]
    assert min(gaps) < 4.5


def _steering(e0, w0, lat=3.0):
    """A 2-D ego (x: -6 .. 3, y: +-lat m/s^2) at 10 m/s on the x axis, ``e0``
    [m] beside it and drifting at ``w0`` [m/s]; a standing host far ahead."""
    return SafetyState(
        p_ego=[0.0, e0],
        v_ego=[10.0, w0],
        p_others=[[300.0, 0.0]],
        v_others=[[0.0, 0.0]],
        action_matrix=[[4.5, 0.0], [0.0, lat]],
        action_offset=[-1.5, 0.0],
        action_low=[-1.0, -1.0],
        action_high=[1.0, 1.0],
        dt=0.1,
        path=[[-50.0, 0.0], [500.0, 0.0]],
    )


def _steering_at_30_degrees(e0, w0):
    """The ``_steering`` ego on a path at 30 degrees to the box's axes (as
    RampMerge2D-v0's ramp): braking along the path and returning to it from
    the side of the main road both take the box's -y."""
    t0 = np.array([np.cos(np.pi / 6), np.sin(np.pi / 6)])
    n0 = np.array([-t0[1], t0[0]])
    state = SafetyState(
        p_ego=e0 * n0,
        v_ego=10.0 * t0 + w0 * n0,
        p_others=[[300.0, 0.0]],
        v_others=[[0.0, 0.0]],
        action_matrix=[[4.5, 0.0], [0.0, 3.0]],
        action_offset=[-1.5, 0.0],
        action_low=[-1.0, -1.0],
        action_high=[1.0, 1.0],
        dt=0.1,
        path=[-100.0 * t0, 500.0 * t0],
    )
    return state, t0, n0


@pytest.mark.parametrize(("e0", "w0"), [(4.5, 4.7), (8.0, 0.0), (0.3, 0.2)])
def test_a_steering_egos_brake_backup_brakes_and_returns_as_predicted(e0, w0):
    """The brake backup's first action realises what the prediction drives:
    the capped path follower's lateral demand (closed form: braking at half
    the box's -6 m/s^2 along the path leaves sqrt(3) m/s^2 towards it) and the
    braking the box has left beside it. A stiff PD demand (-4 e - 4 w, -36.8
    m/s^2 at 4.5 m off and 4.7 m/s away) saturates the box, and its clipped
    action accelerates along the path at +1.1 m/s^2 instead of braking."""
    from pcbf_filter.lookahead.ego import _Ego

    state, t0, n0 = _steering_at_30_degrees(e0, w0)
    brake = backup_actions(state)[0]
    acc = state.action_matrix @ brake + state.action_offset
    # Half braking (3 m/s^2 along the path) takes 1.5 of the box's 3 m/s^2
    # of -y; the rest returns the ego at 1.5 / cos(30) = sqrt(3) m/s^2.
    cap = np.sqrt(3.0)
    assert acc @ n0 == pytest.approx(-cap, abs=1e-9)
    # Returning at sqrt(3) takes 1.5 of -y again, which leaves braking at
    # 1.5 / sin(30) = 3 m/s^2.
    assert acc @ t0 == pytest.approx(-3.0, abs=1e-9)
    assert np.all(np.abs(brake) <= 1.0 + 1e-12)
    ego = _Ego(state)
    assert ego.fut_lo == pytest.approx(-3.0, abs=1e-9)
    # The drivers keep the PD follower: far off the path its clipped action
    # does not brake (what the backups did before).
    pd = _Ego(state, pd_follower=True)
    if e0 > 1.0:
        acc_pd = state.action_matrix @ pd.realise(pd.step_ut(0.0)) + state.action_offset
        assert acc_pd @ t0 > 1.0


@pytest.mark.parametrize(("e0", "w0", "lat"), [(8.0, 0.0, 3.0), (2.0, 1.5, 3.0),
                                               (0.5, 0.0, 100.0)])  # fmt: skip
def test_a_steering_ego_returns_to_its_path_no_faster_than_its_box(e0, w0, lat):
    """The predicted offset of a 2-D ego is the critically damped return at
    the fastest rate whose first demand the box's lateral range meets (the
    path follower's 2 /s when it can): 8 m off at 3 m/s^2 returns at
    sqrt(3 / 8) /s, not in a second."""
    from pcbf_filter.lookahead.prediction import _Prediction
    from pcbf_filter.lookahead.sampled import lateral_offsets

    pred = _Prediction(_steering(e0, w0, lat), 8.0, 0.0, 6.0, 0.2, 0.0)
    a_y = 0.2  # the candidate's first step: +0.2 lat m/s^2 off the path
    off = lateral_offsets(pred, np.array([[0.0, a_y]]))[0]
    u = a_y * lat
    e1, w1 = e0 + w0 * 0.1 + 0.005 * u, w0 + 0.1 * u
    omega = min((-w1 + np.sqrt(w1 * w1 + lat * e1)) / e1, 2.0)
    t = pred.t
    expected = (e1 + (w1 + omega * e1) * t) * np.exp(-omega * t)
    np.testing.assert_allclose(off.imag, expected, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(off.real, 0.0, atol=1e-12)
    # The first demand of that return is within the box (equal when capped).
    demand = omega**2 * e1 + 2 * omega * w1
    assert demand <= lat * (1 + 1e-9)
    if omega < 2.0:
        assert demand == pytest.approx(lat)


def test_followers_are_the_vehicles_behind_in_the_egos_line():
    # Same lane 30 m behind: a follower. The next lane 3.6 m over, 30 m
    # behind (a host the ego merges ahead of): not one, its R_safe counts.
    # Ahead, beside (within a footprint length) or standing: not one.
    from pcbf_filter.lookahead.ranking import followers

    s = straight(
        [[-30.0, 0.3], [-30.0, 3.6], [30.0, 0.0], [-3.0, 0.0], [-30.0, 0.0]],
        [[11.0, 0.0], [11.0, 0.0], [11.0, 0.0], [11.0, 0.0], [0.0, 0.0]],
        footprint=(4.5, 1.8),
    )
    assert followers(s).tolist() == [True, False, False, False, False]
    assert followers(s, ignore=[True, False, False, False, False]) is None
    assert followers(straight([[-30.0, 0.0]], [[11.0, 0.0]])) is None  # no footprint


def test_vehicles_the_ranking_ignores_stay_ignored_without_followers():
    # ranking._keys with an ``ignore`` mask (far yielding followers) and no
    # follower in the ego's line: the ignored vehicle must not change a key
    # (the keys equal those of the state without it).
    from pcbf_filter.lookahead import ranking
    from pcbf_filter.lookahead.prediction import _Prediction

    kw = dict(r_safe=8.0, z=2.0, horizon=6.0, step=0.2, margin=1.0)
    both = straight(
        [[15.0, 0.0], [-20.0, 3.6]],
        [[5.0, 0.0], [20.0, 0.0]],
        footprint=(4.5, 1.8),
        others_yield=[False, True],
    )
    alone = straight(
        [[15.0, 0.0]], [[5.0, 0.0]], footprint=(4.5, 1.8), others_yield=[False]
    )
    acts = np.linspace(-1.0, 1.0, 7)[:, None]
    assert ranking.followers(both) is None
    keys = ranking._keys(
        _Prediction(both, **kw), both, acts, np.array([False, True]), 1.0
    )
    ref = ranking._keys(_Prediction(alone, **kw), alone, acts, None, 1.0)
    np.testing.assert_array_equal(keys[:, :4], ref[:, :4])
