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
