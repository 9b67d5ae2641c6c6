"""The look-ahead's broad phase (``broad_phase.brake_bound``): a lower bound of
the brake backup's margin, checked against the sampled margin it stands for,
and the filter keeping the same actions with it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcbf_filter import SafetyState, lookahead_margins
from pcbf_filter.lookahead import choose_action
from pcbf_filter.lookahead.broad_phase import brake_bound
from pcbf_filter.lookahead.prediction import _Prediction

KW = dict(r_safe=8.0, z=2.33, horizon=6.0, step=0.2, margin=1.0)
BRAKE = 0
# A ramp-like path: 60 m at 30 degrees, then along the x axis.
PATH = np.array([[-52.0, -30.0], [0.0, 0.0], [200.0, 0.0]])


def ramp_state(rng: np.random.Generator, k: int, **extra) -> SafetyState:
    """An ego near the bend of ``PATH`` (off it by up to 1 m, rolling either
    way), with the RampMerge action map along its segment, and ``k`` others
    anywhere within 80 m at any speed, acceleration and noise."""
    s_e = rng.uniform(-50.0, 30.0)
    if s_e < 0.0:
        t = np.array([math.cos(math.pi / 6), math.sin(math.pi / 6)])
        p = s_e * t
    else:
        t = np.array([1.0, 0.0])
        p = s_e * t
    p = p + rng.uniform(-1.0, 1.0, 2)
    speed = rng.choice([rng.uniform(0.0, 18.0), 0.0, -rng.uniform(0.0, 2.0)])
    # Full braking, any box, and weak braking that does not stop the ego
    # within the horizon (it rolls on into the tail).
    low = rng.choice([-1.0, rng.uniform(-1.0, 0.5), rng.uniform(0.25, 1 / 3)])
    cov_o = np.array([np.diag(rng.uniform(0.0, 0.3, 2)) for _ in range(k)])
    cov_o = cov_o.reshape(k, 2, 2)
    return SafetyState(
        p_ego=p,
        v_ego=speed * t + rng.normal(0.0, 0.3, 2),
        p_others=rng.uniform(-80.0, 80.0, (k, 2)).reshape(k, 2),
        v_others=rng.uniform(-4.0, 22.0, (k, 2)) * [1.0, 0.2],
        accel_others=rng.uniform(-3.0, 3.0, (k, 2)) if rng.random() < 0.8 else None,
        action_matrix=(4.5 * t)[:, None],
        action_offset=-1.5 * t,
        action_low=[low],
        action_high=[1.0],
        dt=0.1,
        cov_ego=np.diag(rng.uniform(0.0, 0.2, 2)),
        cov_others=cov_o,
        path=PATH,
        others_yield=rng.random(k) < 0.5,
        accel_spread=float(rng.choice([0.0, 1.5])),
        others_speed_max=rng.uniform(15.0, 30.0, k),
        **extra,
    )


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), k=st.integers(1, 4), a=st.floats(-1.5, 1.5))
def test_brake_bound_never_exceeds_the_sampled_brake_margin(seed, k, a):
    s = ramp_state(np.random.default_rng(seed), k)
    pred = _Prediction(s, **KW)
    bound = brake_bound(pred, np.array([a]))
    exact = lookahead_margins(s, [[a]], **KW)[0, BRAKE]
    assert bound <= exact + 1e-9


# (action low = action, host distance, metres driven): braking at a = -1
# (u = -6): 0.97 m in the first step, then 9.4^2 / 12 m to the stop; at
# a = 0.3 (u = -0.15) 0.99925 m, then 6 s from 9.985 m/s to 9.085 m/s
# (57.21 m), then the 4 s tail at 9.085 m/s.
STANDING = [
    (-1.0, 50.0, 0.97 + 9.4**2 / 12.0),
    (0.3, 200.0, 0.99925 + (9.985 * 6.0 - 0.075 * 36.0) + 9.085 * 4.0),
]


@pytest.mark.parametrize(("low", "x_host", "driven"), STANDING)
def test_brake_bound_is_the_margin_for_a_standing_host_ahead(low, x_host, driven):
    # Straight path, host standing ahead, no noise: the bound's disc reaches
    # exactly as far towards the host as the ego drives, so it equals the
    # sampled margin's oracle.
    s = SafetyState(
        p_ego=[0.0, 0.0],
        v_ego=[10.0, 0.0],
        p_others=[[x_host, 0.0]],
        v_others=[[0.0, 0.0]],
        action_matrix=[[4.5], [0.0]],
        action_offset=[-1.5, 0.0],
        action_low=[low],
        action_high=[1.0],
        dt=0.1,
    )
    kw = dict(KW, z=0.0, margin=0.0)
    want = x_host - driven - 8.0
    assert brake_bound(_Prediction(s, **kw), np.array([low])) == pytest.approx(want)
    assert lookahead_margins(s, [[low]], **kw)[0, BRAKE] == pytest.approx(want)


def test_broad_phase_certifies_far_states_and_reports_its_bound():
    rng = np.random.default_rng(3)
    far = ramp_state(rng, 2)
    far = SafetyState(
        **{
            **far.__dict__,
            "p_ego": np.array([-45.0, -26.0]),
            "v_ego": np.array([4.0, 2.3]),
            "p_others": np.array([[-150.0, 0.0], [120.0, 0.0]]),
            "v_others": np.array([[11.0, 0.0], [11.0, 0.0]]),
            "accel_others": None,
            "others_speed_max": np.full(2, 25.0),
        }
    )
    pred = _Prediction(far, **KW)
    bound = brake_bound(pred, np.array([0.5]))
    assert bound >= 0.0
    choice = choose_action(far, [0.5], **KW)
    assert not choice.replaced and choice.backup == "brake"
    assert choice.margin == bound
    # The sampled margins were never computed, and the bound is below them.
    assert "zo" not in pred.__dict__
    assert bound <= lookahead_margins(far, [[0.5]], **KW).max()


def test_broad_phase_stands_aside_where_it_cannot_bound():
    steering = SafetyState(
        p_ego=[-45.0, -26.0],
        v_ego=[4.0, 2.3],
        p_others=[[-150.0, 0.0]],
        v_others=[[11.0, 0.0]],
        action_matrix=np.eye(2),
        action_offset=[0.0, 0.0],
        action_low=[-3.0, -3.0],
        action_high=[3.0, 3.0],
        dt=0.1,
        path=PATH,
    )
    assert brake_bound(_Prediction(steering, **KW), np.zeros(2)) == -math.inf
    alone = ramp_state(np.random.default_rng(0), 0)
    assert brake_bound(_Prediction(alone, **KW), np.array([0.0])) == math.inf
