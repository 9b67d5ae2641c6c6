"""Rows of the probabilistic CBF (paper Eq. 3) against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import ndtri

from pcbf_filter import (
    InvalidArgumentError,
    InvalidShapeError,
    NonFiniteError,
    noise_quantile,
    pairwise_constraints,
)

BASE = dict(r_safe=8.0, alpha=0.75, eta=0.99, dt=0.01)
Z99 = float(ndtri(0.99))


def rows(**kw):
    args = dict(
        p_ego=[0.0, 0.0],
        v_ego=[10.0, 0.0],
        p_others=[[20.0, 0.0]],
        v_others=[[5.0, 0.0]],
    )
    args.update({k: kw.pop(k) for k in list(kw) if k in args})
    return pairwise_constraints(**args, **{**BASE, **kw})


def test_hand_computed_noise_free_row():
    # dp = (-20, 0), dv = (5, 0): h = 400 - 64 = 336,
    # A = -2 dt dp = (0.4, 0), b = 2 dp.dv + alpha h = -200 + 252 = 52.
    A, b = rows()
    np.testing.assert_allclose(A, [[0.4, 0.0]])
    np.testing.assert_allclose(b, [52.0])


@pytest.mark.parametrize(("form", "factor"), [("exact", 2.0), ("paper", 1.0)])
def test_noise_margin_exact_and_paper_forms(form, factor):
    # dp^T dSigma dp = 400 * 0.25 = 100: margin = factor * z * 10.
    _, b = rows(cov_others=[[[0.25, 0.0], [0.0, 0.04]]], noise_form=form)
    np.testing.assert_allclose(b, [52.0 - factor * Z99 * 10.0])
    assert noise_quantile(0.99, form) == pytest.approx(factor * Z99)


def test_noise_mean_shifts_b_and_covariances_add():
    _, b = rows(mean_ego=[0.5, 0.0])  # 2 dp.d_mean = 2 * (-20) * 0.5
    np.testing.assert_allclose(b, [52.0 - 20.0])
    _, b1 = rows(cov_ego=np.diag([0.1, 0.0]), cov_others=[np.diag([0.15, 0.0])])
    _, b2 = rows(cov_others=[np.diag([0.25, 0.0])])
    np.testing.assert_allclose(b1, b2)


def test_decoupled_rows_per_axis_and_order():
    A, b = pairwise_constraints(
        [0.0, 0.0],
        [10.0, 1.0],
        [[20.0, 3.0], [-15.0, 0.0]],
        [[5.0, 0.0], [12.0, 0.0]],
        mode="decoupled",
        **BASE,
    )
    assert A.shape == (4, 2)
    # x rows first (vehicles 0, 1), then y rows.
    np.testing.assert_allclose(A[:, 0], [0.4, -0.3, 0.0, 0.0])
    np.testing.assert_allclose(A[:, 1], [0.0, 0.0, 0.06, 0.0])
    hx0, hy0 = 400 - 64, 9 - 64
    np.testing.assert_allclose(b[0], 2 * -20 * 5 + 0.75 * hx0)
    np.testing.assert_allclose(b[2], 2 * -3 * 1 + 0.75 * hy0)
    np.testing.assert_allclose(b[3], 0.75 * -64.0)  # dy = 0: constant row


def test_action_map_projects_rows():
    M = np.array([[4.5], [0.0]])
    u0 = np.array([-1.5, 0.0])
    A, b = rows(action_map=(M, u0))
    np.testing.assert_allclose(A, [[0.4 * 4.5]])
    np.testing.assert_allclose(b, [52.0 - 0.4 * -1.5])
    # Row on a equals row on u = M a + u0 for any a.
    Au, bu = rows()
    for a in (-1.0, 0.3, 1.0):
        u = M @ [a] + u0
        assert (A @ [a] - b)[0] == pytest.approx((Au @ u - bu)[0])


def test_coincident_vehicles_give_finite_infeasible_row():
    A, b = rows(p_others=[[0.0, 0.0]], cov_others=[np.eye(2)])
    assert np.all(np.isfinite(A)) and np.all(np.isfinite(b))
    np.testing.assert_allclose(A, 0.0)
    np.testing.assert_allclose(b, [-0.75 * 64.0])


def test_no_other_vehicles_gives_empty_rows():
    A, b = rows(p_others=np.zeros((0, 2)), v_others=np.zeros((0, 2)))
    assert A.shape == (0, 2) and b.shape == (0,)


finite = st.floats(-50, 50, allow_nan=False)


@settings(max_examples=40, deadline=None)
@given(
    st.integers(1, 4),
    st.integers(0, 3),
    st.sampled_from(["coupled", "decoupled"]),
    st.integers(0, 2**31 - 1),
)
def test_batched_equals_per_env(n, k, mode, seed):
    rng = np.random.default_rng(seed)
    pe, ve = rng.normal(0, 20, (n, 2)), rng.normal(0, 5, (n, 2))
    po, vo = rng.normal(0, 20, (n, k, 2)), rng.normal(0, 5, (n, k, 2))
    L = rng.normal(size=(n, k, 2, 2))
    co = L @ np.swapaxes(L, -1, -2)
    M, u0 = rng.normal(size=(n, 2, 1)), rng.normal(size=(n, 2))
    A, b = pairwise_constraints(
        pe, ve, po, vo, cov_others=co, mode=mode, action_map=(M, u0), **BASE
    )
    for i in range(n):
        Ai, bi = pairwise_constraints(
            pe[i],
            ve[i],
            po[i],
            vo[i],
            cov_others=co[i],
            mode=mode,
            action_map=(M[i], u0[i]),
            **BASE,
        )
        np.testing.assert_allclose(A[i], Ai, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(b[i], bi, rtol=1e-12, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    st.integers(0, 9),
    st.sampled_from(["coupled", "decoupled"]),
    st.sampled_from([None, 1, 2]),
    st.integers(0, 2**31 - 1),
)
def test_one_state_float_path_equals_vectorised_path(k, mode, n_a, seed):
    """One state with up to 8 others is built in plain floats; a batch of one
    goes through numpy. Every noise term and action map must agree."""
    rng = np.random.default_rng(seed)
    pe, ve = rng.normal(0, 20, 2), rng.normal(0, 5, 2)
    po, vo = rng.normal(0, 20, (k, 2)), rng.normal(0, 5, (k, 2))
    Lo, Le = rng.normal(size=(k, 2, 2)), rng.normal(size=(2, 2))
    noise = dict(
        mean_ego=rng.normal(0, 0.3, 2),
        cov_ego=Le @ Le.T,
        mean_others=rng.normal(0, 0.3, (k, 2)),
        cov_others=Lo @ np.swapaxes(Lo, -1, -2),
    )
    amap = None if n_a is None else (rng.normal(size=(2, n_a)), rng.normal(size=2))
    A1, b1 = pairwise_constraints(
        pe, ve, po, vo, mode=mode, action_map=amap, **noise, **BASE
    )
    batch_map = None if amap is None else (amap[0][None], amap[1][None])
    AN, bN = pairwise_constraints(
        pe[None], ve[None], po[None], vo[None], mode=mode, action_map=batch_map,
        **{key: val[None] for key, val in noise.items()}, **BASE,
    )  # fmt: skip
    assert A1.shape == AN.shape[1:] and b1.shape == bN.shape[1:]
    np.testing.assert_allclose(A1, AN[0], rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(b1, bN[0], rtol=1e-12, atol=1e-10)


@pytest.mark.parametrize("form", ["exact", "paper"])
def test_monte_carlo_chance_constraint_at_boundary(form):
    """At an action on the row's boundary, Pr(h_dot + alpha h >= 0) is eta for the
    exact margin; the paper's printed margin (no factor 2) falls short."""
    rng = np.random.default_rng(0)
    pe, ve = np.array([0.0, 0.0]), np.array([10.0, 0.5])
    pm, vm = np.array([18.0, 2.0]), np.array([6.0, 0.0])
    ce, cm = np.diag([0.3, 0.1]), np.array([[0.5, 0.1], [0.1, 0.2]])
    me, mm = np.array([0.1, 0.0]), np.array([-0.2, 0.05])
    eta, alpha, dt = 0.95, 0.75, 0.5
    kw = dict(r_safe=8.0, alpha=alpha, eta=eta, dt=dt, noise_form=form)
    A, b = pairwise_constraints(
        pe,
        ve,
        [pm],
        [vm],
        mean_ego=me,
        cov_ego=ce,
        mean_others=[mm],
        cov_others=[cm],
        **kw,
    )
    # An acceleration on the boundary A u = b (along A's direction).
    u = A[0] * b[0] / (A[0] @ A[0])
    n = 200_000
    eps_e = rng.multivariate_normal(me, ce, n)
    eps_m = rng.multivariate_normal(mm, cm, n)
    dp = pe - pm
    h = dp @ dp - 64.0
    h_dot = 2.0 * ((ve + u * dt + eps_e) - (vm + eps_m)) @ dp
    freq = np.mean(h_dot + alpha * h >= 0.0)
    se = np.sqrt(eta * (1 - eta) / n)
    if form == "exact":
        assert abs(freq - eta) <= 3 * se
    else:
        assert freq < eta - 10 * se


@pytest.mark.parametrize(
    ("kw", "argument", "err"),
    [
        ({"p_ego": [np.nan, 0.0]}, "p_ego", NonFiniteError),
        ({"v_others": [[np.inf, 0.0]]}, "v_others", NonFiniteError),
        ({"p_ego": [0.0, 0.0, 0.0]}, "p_ego", InvalidShapeError),
        ({"p_others": [1.0, 2.0]}, "p_others", InvalidShapeError),
        ({"v_others": [[1.0, 2.0], [3.0, 4.0]]}, "v_others", InvalidShapeError),
        ({"eta": 0.5}, "eta", InvalidArgumentError),
        ({"eta": 1.0}, "eta", InvalidArgumentError),
        ({"alpha": 0.0}, "alpha", InvalidArgumentError),
        ({"dt": -0.1}, "dt", InvalidArgumentError),
        ({"r_safe": -1.0}, "r_safe", InvalidArgumentError),
        (
            {"cov_others": [[[1.0, 0.5], [0.0, 1.0]]]},
            "cov_others",
            InvalidArgumentError,
        ),
        ({"cov_ego": [[1.0, 0.0], [0.0, -1.0]]}, "cov_ego", InvalidArgumentError),
        ({"mean_others": [0.0, 0.0, 0.0]}, "mean_others", InvalidShapeError),
        ({"mode": "Coupled"}, "mode", InvalidArgumentError),
        ({"noise_form": "printed"}, "noise_form", InvalidArgumentError),
        (
            {"action_map": (np.ones((3, 1)), np.zeros(2))},
            "action_map[0] (M)",
            InvalidShapeError,
        ),
        ({"action_map": np.ones(2)}, "action_map", InvalidArgumentError),
    ],
)
def test_bad_input_raises_typed_error_naming_argument(kw, argument, err):
    with pytest.raises(err) as info:
        rows(**kw)
    assert isinstance(info.value, ValueError)
    assert info.value.argument == argument
    assert argument in str(info.value)


@pytest.mark.parametrize("k", [2, 12])  # both the per-block and the vectorised check
def test_non_psd_covariance_detected_among_many(k):
    cov = np.broadcast_to(np.eye(2) * 0.1, (k, 2, 2)).copy()
    pe, ve = [0.0, 0.0], [1.0, 0.0]
    po = np.column_stack([np.arange(k) * 10.0 + 20.0, np.zeros(k)])
    pairwise_constraints(pe, ve, po, np.zeros((k, 2)), cov_others=cov, **BASE)
    cov[-1] = [[1.0, 2.0], [2.0, 1.0]]  # eigenvalues 3 and -1
    with pytest.raises(InvalidArgumentError, match="semidefinite"):
        pairwise_constraints(pe, ve, po, np.zeros((k, 2)), cov_others=cov, **BASE)
    cov[-1] = [[1.0, 0.5], [0.4, 1.0]]
    with pytest.raises(InvalidArgumentError, match="symmetric"):
        pairwise_constraints(pe, ve, po, np.zeros((k, 2)), cov_others=cov, **BASE)


# ---------------------------------------------------------------- order 2
ORDER2 = dict(r_safe=8.0, eta=0.99, order=2, alpha1=2.0, alpha2=3.0)


def test_order2_hand_computed_noise_free_row():
    # dp = (-20, 0), w = dv = (5, 0), host accel (1, 0): h = 336,
    # b = 2 |w|^2 - 2 dp.a_m + 2 (a1 + a2) dp.w + a1 a2 h
    #   = 50 + 40 - 1000 + 2016 = 1106;  A = -2 dp = (40, 0).
    A, b = pairwise_constraints(
        [0.0, 0.0], [10.0, 0.0], [[20.0, 0.0]], [[5.0, 0.0]],
        accel_others=[[1.0, 0.0]], **ORDER2,
    )  # fmt: skip
    np.testing.assert_allclose(A, [[40.0, 0.0]])
    np.testing.assert_allclose(b, [1106.0])


def test_order2_gives_the_action_full_authority():
    """The acceleration enters order-2 rows with weight 2 |dp| (order 1:
    2 dt |dp|): at the paper's dt = 0.01 the same braking moves the row 100x
    more."""
    kw = dict(p_ego=[0.0, 0.0], v_ego=[10.0, 0.0], p_others=[[20.0, 0.0]],
              v_others=[[5.0, 0.0]])  # fmt: skip
    A1, _ = pairwise_constraints(**kw, r_safe=8.0, eta=0.99, alpha=0.75, dt=0.01)
    A2, _ = pairwise_constraints(**kw, **ORDER2)
    assert np.linalg.norm(A2) == pytest.approx(100.0 * np.linalg.norm(A1))


def test_order2_decoupled_rows_are_the_per_axis_barrier():
    pe, ve = np.array([0.0, 0.0]), np.array([10.0, 1.0])
    po, vo = np.array([[20.0, 3.0]]), np.array([[5.0, 0.0]])
    A, b = pairwise_constraints(pe, ve, po, vo, mode="decoupled", **ORDER2)
    dp, w, g, aa = pe - po[0], ve - vo[0], 5.0, 6.0
    expect = [
        2 * w[i] ** 2 + 2 * g * dp[i] * w[i] + aa * (dp[i] ** 2 - 64) for i in (0, 1)
    ]
    np.testing.assert_allclose(b, expect)
    np.testing.assert_allclose(A, [[-2 * dp[0], 0.0], [0.0, -2 * dp[1]]])


@pytest.mark.parametrize("mode", ["coupled", "decoupled"])
def test_order2_monte_carlo_coverage_at_boundary(mode):
    """At an acceleration on the row's boundary, the linearised condition
    L(xi) = L_bar + c^T xi >= 0 holds with frequency eta (exact), and the true
    condition psi_dot + alpha2 psi >= 0, quadratic in the noise, at least as
    often (the linearisation drops |xi|^2 >= 0)."""
    rng = np.random.default_rng(1)
    pe, ve = np.array([0.0, 0.0]), np.array([10.0, 0.5])
    pm, vm, am = np.array([18.0, 2.0]), np.array([6.0, 0.0]), np.array([0.3, -0.1])
    ce, cm = np.diag([0.3, 0.1]), np.array([[0.5, 0.1], [0.1, 0.2]])
    me, mm = np.array([0.1, 0.0]), np.array([-0.2, 0.05])
    eta, a1, a2 = 0.95, 1.5, 2.5
    A, b = pairwise_constraints(
        pe, ve, [pm], [vm], accel_others=[am], mean_ego=me, cov_ego=ce,
        mean_others=[mm], cov_others=[cm], r_safe=8.0, eta=eta, order=2,
        alpha1=a1, alpha2=a2, mode=mode,
    )  # fmt: skip
    row = 0  # the x row in decoupled mode
    u = A[row] * b[row] / (A[row] @ A[row])  # on the boundary A u = b
    n = 400_000
    xi = rng.multivariate_normal(me, ce, n) - rng.multivariate_normal(mm, cm, n)
    dp = pe - pm
    w = (ve - vm) + xi  # noisy relative velocity
    du = u - am
    if mode == "coupled":
        h = dp @ dp - 64.0
        wbar = ve - vm + me - mm
        exact = (
            2 * np.sum(w * w, 1) + 2 * dp @ du + 2 * (a1 + a2) * (w @ dp) + a1 * a2 * h
        )
        lin = (
            2 * wbar @ wbar + 4 * (w - wbar) @ wbar + 2 * dp @ du
            + 2 * (a1 + a2) * (w @ dp) + a1 * a2 * h
        )  # fmt: skip
    else:
        h = dp[0] ** 2 - 64.0
        wbar = (ve - vm + me - mm)[0]
        wx = w[:, 0]
        exact = 2 * wx**2 + 2 * dp[0] * du[0] + 2 * (a1 + a2) * dp[0] * wx + a1 * a2 * h
        lin = (
            2 * wbar**2 + 4 * wbar * (wx - wbar) + 2 * dp[0] * du[0]
            + 2 * (a1 + a2) * dp[0] * wx + a1 * a2 * h
        )  # fmt: skip
    se = np.sqrt(eta * (1 - eta) / n)
    assert abs(np.mean(lin >= 0) - eta) <= 4 * se
    assert np.mean(exact >= 0) >= eta - 4 * se
    assert np.all(exact >= lin - 1e-9)  # the linearisation is a lower bound


def test_order2_float_path_equals_vectorised_path():
    rng = np.random.default_rng(3)
    for k, mode in [(1, "coupled"), (3, "decoupled"), (5, "coupled"), (0, "coupled")]:
        pe, ve = rng.normal(0, 20, 2), rng.normal(0, 5, 2)
        po, vo, ao = (
            rng.normal(0, 20, (k, 2)),
            rng.normal(0, 5, (k, 2)),
            rng.normal(0, 2, (k, 2)),
        )
        Lo = rng.normal(size=(k, 2, 2))
        noise = dict(
            mean_others=rng.normal(0, 0.3, (k, 2)),
            cov_others=Lo @ np.swapaxes(Lo, -1, -2),
        )
        amap = (rng.normal(size=(2, 1)), rng.normal(size=2))
        A1, b1 = pairwise_constraints(
            pe,
            ve,
            po,
            vo,
            accel_others=ao,
            mode=mode,
            action_map=amap,
            **noise,
            **ORDER2,
        )
        AN, bN = pairwise_constraints(
            pe[None], ve[None], po[None], vo[None], accel_others=ao[None], mode=mode,
            action_map=(amap[0][None], amap[1][None]),
            **{key: v[None] for key, v in noise.items()}, **ORDER2,
        )  # fmt: skip
        np.testing.assert_allclose(A1, AN[0], rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(b1, bN[0], rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize(
    ("kw", "argument"),
    [
        ({"order": 3}, "order"),
        ({"order": True}, "order"),
        ({"alpha1": None}, "alpha1"),
        ({"alpha2": -1.0}, "alpha2"),
        ({"noise_form": "paper"}, "noise_form"),
        ({"accel_others": [[np.nan, 0.0]]}, "accel_others"),
        ({"accel_others": [0.0, 0.0, 0.0]}, "accel_others"),
    ],
)
def test_order2_bad_input_names_argument(kw, argument):
    args = {**ORDER2, **kw}
    with pytest.raises(ValueError) as info:
        pairwise_constraints(
            [0.0, 0.0], [1.0, 0.0], [[20.0, 0.0]], [[0.0, 0.0]], **args
        )
    assert info.value.argument == argument


def test_order1_needs_alpha_and_dt():
    for missing in ("alpha", "dt"):
        kw = dict(r_safe=8.0, eta=0.99, alpha=0.75, dt=0.01)
        del kw[missing]
        with pytest.raises(InvalidArgumentError) as info:
            pairwise_constraints(
                [0.0, 0.0], [1.0, 0.0], [[20.0, 0.0]], [[0.0, 0.0]], **kw
            )
        assert info.value.argument == missing
