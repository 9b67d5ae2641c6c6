"""Footprints in the look-ahead: the separating-axis clearance against an exact
polygon-overlap oracle, the state's validation, and the fallback that keeps
the footprints apart when no action can keep ``R_safe``."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcbf_filter import CBFQP, FilterConfig, SafetyFilter, SafetyState
from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.lookahead import choose_action
from pcbf_filter.lookahead.footprint import pair_reach, rect_clearance

FOOT = (5.0, 2.0)


def corners(c, heading, length, width):
    """Corners (4, 2) of a ``length x width`` rectangle centred at ``c``."""
    u = np.array([np.cos(heading), np.sin(heading)])
    n = np.array([-u[1], u[0]])
    return np.array(
        [c + sx * 0.5 * length * u + sy * 0.5 * width * n for sx, sy in
         ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    )  # fmt: skip


def _cross(o, a, b):
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _inside(p, poly):
    s = [_cross(poly[i], poly[(i + 1) % 4], p) for i in range(4)]
    return all(v >= 0 for v in s) or all(v <= 0 for v in s)


def _segments_cross(p1, p2, q1, q2):
    d1, d2 = _cross(q1, q2, p1), _cross(q1, q2, p2)
    d3, d4 = _cross(p1, p2, q1), _cross(p1, p2, q2)
    return d1 * d2 < 0 and d3 * d4 < 0


def overlap(a, b):
    """Exact overlap of two convex quadrilaterals: a corner inside the other
    or two edges crossing (independent of the separating-axis test)."""
    if any(_inside(p, b) for p in a) or any(_inside(p, a) for p in b):
        return True
    return any(
        _segments_cross(a[i], a[(i + 1) % 4], b[j], b[(j + 1) % 4])
        for i in range(4)
        for j in range(4)
    )


def clearance(p_rel, ego_heading, other_heading, foot=FOOT):
    u = np.array([np.cos(ego_heading), np.sin(ego_heading)])
    o = np.array([np.cos(other_heading), np.sin(other_heading)])
    return rect_clearance(p_rel[0], p_rel[1], u[0], u[1], o[0], o[1], True, *foot)


@settings(max_examples=400, deadline=None)
@given(
    x=st.floats(-9.0, 9.0),
    y=st.floats(-6.0, 6.0),
    he=st.floats(-np.pi, np.pi),
    ho=st.floats(-np.pi, np.pi),
)
def test_clearance_sign_is_exact_overlap(x, y, he, ho):
    c = clearance((x, y), he, ho)
    a = corners(np.array([x, y]), he, *FOOT)
    b = corners(np.zeros(2), ho, *FOOT)
    if abs(c) > 1e-6:  # the boundary itself is a touch either way
        assert (c <= 0) == overlap(a, b)


def test_clearance_values():
    # Side by side, 4 m apart, same heading: 4 - 2 = 2 m of lateral gap.
    assert clearance((0.0, 4.0), 0.0, 0.0) == pytest.approx(2.0)
    # Nose to tail, 7 m apart: 7 - 5 = 2 m.
    assert clearance((7.0, 0.0), 0.0, 0.0) == pytest.approx(2.0)
    # A turned ego reaches further across: at 90 degrees its length is lateral.
    assert clearance((0.0, 4.0), np.pi / 2, 0.0) == pytest.approx(4.0 - 3.5)
    # A stopped other (no heading) is taken in every orientation.
    out = rect_clearance(0.0, 6.0, 1.0, 0.0, 1.0, 0.0, False, *FOOT)
    assert out == pytest.approx(6.0 - 1.0 - np.hypot(2.5, 1.0))


def state(**extra):
    return SafetyState(
        p_ego=[0.0, 0.0],
        v_ego=[10.0, 0.0],
        p_others=[[30.0, 0.0]],
        v_others=[[10.0, 0.0]],
        action_matrix=[[4.0], [0.0]],
        action_offset=[-1.0, 0.0],
        action_low=[-1.0],
        action_high=[1.0],
        dt=0.2,
        **extra,
    )


def test_footprint_is_validated():
    assert state().footprint is None
    assert state(footprint=[4.5, 1.8]).footprint == (4.5, 1.8)
    for bad in ([4.5], (4.5, 0.0), (np.nan, 1.8), (4.5, -1.0), "wide"):
        with pytest.raises(InvalidArgumentError, match="footprint"):
            state(footprint=bad)


# The highway's lane change: the ego drives lane 2 (y = 4) and its own lane
# keeping turns it into lane 1 (y = 0) at x = 15, whatever the filter does; a
# faster host passes in lane 1. Lanes 4 m apart are inside R_safe = 8 m, so no
# action keeps R_safe: only braking (the host passes before the ego turns in)
# keeps the two cars apart.
LANE_CHANGE = np.array([[-100.0, 4.0], [15.0, 4.0], [19.0, 0.0], [400.0, 0.0]])
_SEG = np.diff(LANE_CHANGE, axis=0)
_LEN = np.hypot(*_SEG.T)
_CUM = np.concatenate([[0.0], np.cumsum(_LEN)])


def on_path(s):
    i = min(int(np.searchsorted(_CUM, s, side="right")) - 1, len(_SEG) - 1)
    u = _SEG[i] / _LEN[i]
    return LANE_CHANGE[i] + (s - _CUM[i]) * u, u


def lane_change_state(s_e, v_e, x_h, v_h, foot):
    p, u = on_path(s_e)
    return SafetyState(
        p_ego=p,
        v_ego=v_e * u,
        p_others=[[x_h, 0.0]],
        v_others=[[v_h, 0.0]],
        action_matrix=(4.0 * u)[:, None],  # u = 4 a - 1: -5 .. 3 m/s^2
        action_offset=-1.0 * u,
        action_low=[max((-v_e / 0.2 + 1.0) / 4.0, -1.0)],  # no reversing
        action_high=[1.0],
        dt=0.2,
        path=LANE_CHANGE,
        footprint=foot,
    )


def closed_loop_overlaps(foot, x_h, v_e, v_h):
    """Steps (of 40) on which the footprints overlap, a coasting driver
    behind the default filter."""
    f = SafetyFilter(FilterConfig(), CBFQP(1, -1.0, 1.0))
    s_e, hits = 100.0, 0
    for _ in range(40):
        res = f.filter(lane_change_state(s_e, v_e, x_h, v_h, foot), [0.25])
        u = max(4.0 * float(res.action[0]) - 1.0, -v_e / 0.2)
        s_e += v_e * 0.2 + 0.02 * u
        v_e = max(v_e + 0.2 * u, 0.0)
        x_h += 0.2 * v_h
        p, t = on_path(s_e)
        ego = corners(p, np.arctan2(t[1], t[0]), *FOOT)
        hits += overlap(ego, corners(np.array([x_h, 0.0]), 0.0, *FOOT))
    return hits


@pytest.mark.parametrize(
    ("x_h", "v_e", "v_h"), [(-12.0, 10.0, 16.0), (-8.0, 10.0, 14.0)]
)
def test_without_r_safe_the_fallback_keeps_the_footprints_apart(x_h, v_e, v_h):
    kw = dict(r_safe=8.0, z=FilterConfig().z, horizon=6.0, step=0.2, margin=1.0)
    plain = choose_action(lane_change_state(100.0, v_e, x_h, v_h, None), [0.25], **kw)
    apart = choose_action(lane_change_state(100.0, v_e, x_h, v_h, FOOT), [0.25], **kw)
    assert plain.margin < 0 and apart.margin < 0  # R_safe cannot be kept
    assert apart.action[0] <= plain.action[0]  # never brakes less; in closed loop:
    assert closed_loop_overlaps(None, x_h, v_e, v_h) > 0
    assert closed_loop_overlaps(FOOT, x_h, v_e, v_h) == 0


def _min_gap_oracle(gap, v_e, b_e, v_f, a_f, t_end=60.0, n=600_001):
    """Smallest gap [m] over time between an ego braking at ``b_e`` and a
    follower braking at ``a_f`` behind it, on a fine time grid."""
    t = np.linspace(0.0, t_end, n)
    te, tf = np.minimum(t, v_e / b_e), np.minimum(t, v_f / a_f)
    x_e = v_e * te - 0.5 * b_e * te**2
    x_f = v_f * tf - 0.5 * a_f * tf**2
    return float(np.min(gap + x_e - x_f))


def _follow_state(gaps, v_f, v_e, yields, foot=FOOT, lateral=4.0):
    # Full brake: 4 * (-1) - 1 = -5 m/s^2.
    return SafetyState(
        p_ego=[0.0, 0.0],
        v_ego=[v_e, 0.0],
        p_others=[[-g, lateral] for g in gaps],
        v_others=[[v, 0.0] for v in v_f],
        action_matrix=[[4.0], [0.0]],
        action_offset=[-1.0, 0.0],
        action_low=[-1.0],
        action_high=[1.0],
        dt=0.2,
        others_yield=yields,
        footprint=foot,
    )


@settings(max_examples=60, deadline=None)
@given(
    gap=st.floats(1.0, 150.0),
    v_e=st.floats(0.5, 35.0),
    v_f=st.floats(0.5, 35.0),
)
def test_far_followers_can_stop_behind_the_ego_braking_hardest(gap, v_e, v_f):
    """A yielding car behind the ego is left out of the ranking exactly when,
    braking at YIELD_DECEL, it stays a footprint length behind the ego braking
    as hard as its box allows (5 m/s^2 here): against a time-grid oracle."""
    from pcbf_filter.lookahead.prediction import _Prediction
    from pcbf_filter.lookahead.ranking import YIELD_DECEL, far_followers

    s = _follow_state([gap], [v_f], v_e, [True])
    got = far_followers(_Prediction(s, 8.0, 2.33, 6.0, 0.2, 1.0), s)
    want = _min_gap_oracle(gap, v_e, 5.0, v_f, YIELD_DECEL) - FOOT[0]
    if abs(want) > 1e-3:  # the grid resolves the minimum to ~1e-4 m
        assert (got is not None and bool(got[0])) == (want > 0.0)


def test_far_followers_are_behind_yielding_and_moving():
    """One ahead, one that does not yield, one standing and a state without a
    footprint are never far followers; the ego's own braking distance counts
    (a car 50 m behind at 18 m/s could not stop for a standing ego, 52 m at
    YIELD_DECEL plus a length, but can for one braking from 10 m/s)."""
    from pcbf_filter.lookahead.prediction import _Prediction
    from pcbf_filter.lookahead.ranking import YIELD_DECEL, far_followers

    v = 18.0
    assert v**2 / (2 * YIELD_DECEL) + FOOT[0] > 50.0
    gaps = [50.0, -80.0, 80.0, 80.0]
    s = _follow_state(gaps, [v, v, v, 0.0], 10.0, [True, True, False, True])
    pred = _Prediction(s, 8.0, 2.33, 6.0, 0.2, 1.0)
    assert far_followers(pred, s).tolist() == [True, False, False, False]
    standing = _follow_state(gaps, [v, v, v, 0.0], 0.0, [True, True, False, True])
    assert (
        far_followers(_Prediction(standing, 8.0, 2.33, 6.0, 0.2, 1.0), standing) is None
    )
    no_foot = _follow_state(gaps, [v] * 4, 10.0, [True] * 4, foot=None)
    assert (
        far_followers(_Prediction(no_foot, 8.0, 2.33, 6.0, 0.2, 1.0), no_foot) is None
    )


def test_a_reactive_leader_is_not_counted_on_to_speed_up():
    """The prediction drops the along-track acceleration of a yielding vehicle
    ahead of the ego that speeds up (it may brake for traffic the ego does not
    see), keeps its lateral part, and keeps the acceleration of one that
    brakes, of one behind the ego and of one that does not yield."""
    from pcbf_filter.lookahead import ACCEL_HOLD
    from pcbf_filter.lookahead.prediction import _Prediction

    def pred(x_o, a_along, a_lat, yields):
        s = SafetyState(
            p_ego=[0.0, 0.0],
            v_ego=[10.0, 0.0],
            p_others=[[x_o, 4.0]],
            v_others=[[20.0, 0.0]],
            accel_others=[[a_along, a_lat]],
            action_matrix=[[4.0], [0.0]],
            action_offset=[-1.0, 0.0],
            action_low=[-1.0],
            action_high=[1.0],
            dt=0.2,
            others_yield=[yields],
        )
        return _Prediction(s, 8.0, 2.33, 6.0, 0.2, 1.0)

    def end_velocity(p):
        return complex(p.wo[0])

    t_hold = ACCEL_HOLD
    assert end_velocity(pred(30.0, 2.0, 0.5, True)) == pytest.approx(
        complex(20.0, 0.5 * t_hold)
    )
    for x_o, a, yields in ((30.0, -2.0, True), (-30.0, 2.0, True), (30.0, 2.0, False)):
        v = end_velocity(pred(x_o, a, 0.5, yields))
        assert v.real == pytest.approx(20.0 + a * t_hold)
    # Positions follow: the reactive leader at constant speed along the lane.
    p = pred(30.0, 2.0, 0.0, True)
    np.testing.assert_allclose(p.zo[0].real, 30.0 + 20.0 * p.t_abs, atol=1e-12)


@pytest.mark.parametrize("speed", [12.0, 0.05])
def test_a_segments_clearance_is_the_three_from_scratch(speed):
    """The sampled check's clearance of a segment shares the pair's reach
    (shifted by one sample for the segment's later end) and the other's
    projections between three separating-axis tests; it equals the smallest
    of the three computed from scratch (for a stopped other vehicle too)."""
    from pcbf_filter.lookahead.sampled import _clear

    rng = np.random.default_rng(7)
    hl, hw = 0.5 * FOOT[0], 0.5 * FOOT[1]
    foot = np.array([hl, hw, np.hypot(hl, hw)])
    for _ in range(200):
        h = rng.uniform(-np.pi, np.pi, 4)
        ux, uy = np.cos(h), np.sin(h)
        g = rng.uniform(-np.pi, np.pi)
        w = speed * complex(np.cos(g), np.sin(g))
        known = abs(w) > 0.1
        ox, oy = (w.real / abs(w), w.imag / abs(w)) if known else (1.0, 0.0)
        cp, rj = complex(*rng.normal(0, 6, 2)), complex(*rng.normal(0, 6, 2))
        for j in range(4):
            j1 = min(j + 1, 3)
            want = min(
                rect_clearance(cp.real, cp.imag, ux[j], uy[j], ox, oy, known, *FOOT),
                rect_clearance(cp.real, cp.imag, ux[j1], uy[j1], ox, oy, known, *FOOT),
                rect_clearance(rj.real, rj.imag, ux[j], uy[j], ox, oy, known, *FOOT),
            )
            got = _clear(cp, rj, ux, uy, j, ox, oy, known, foot)
            assert got == pytest.approx(want, abs=1e-12)
    assert pair_reach(1.0, 0.0, 1.0, 0.0, hl, hw) == (2 * hl, 2 * hw)
