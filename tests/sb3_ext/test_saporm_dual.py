"""The SAPO-RM dual solvers against KKT conditions and scipy on small QPs."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.optimize import minimize

from pcbf_filter.errors import InvalidArgumentError, InvalidShapeError
from sb3_ext.saporm.dual import (
    dual_objective,
    solve_feasibility_dual,
    solve_trust_region_dual,
)

finite = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False)


def _problem(g, C, L, z):
    """Terms (q, r, S) in the metric H = L L^T + I/2 (positive definite)."""
    H = L @ L.T + 0.5 * np.eye(L.shape[0])
    Hinv = np.linalg.inv(H)
    return H, Hinv, float(g @ Hinv @ g), C.T @ Hinv @ g, C.T @ Hinv @ C


def _slsqp(fun, x0, cons):
    """Best constraint-satisfying SLSQP point from two starts (``None`` if none)."""
    best = None
    for start in (x0, np.zeros_like(x0)):
        res = minimize(
            fun,
            start,
            constraints=cons,
            method="SLSQP",
            options={"ftol": 1e-13, "maxiter": 300},
        )
        ok = all(np.all(c["fun"](res.x) >= -1e-8) for c in cons)
        if ok and (best is None or res.fun < best.fun):
            best = res
    return best


@settings(max_examples=40, deadline=None)
@given(
    C=arrays(np.float64, (3, 2), elements=finite),
    L=arrays(np.float64, (3, 3), elements=finite),
    z=arrays(np.float64, (2,), elements=finite),
)
def test_feasibility_dual_matches_primal_qp(C, L, z):
    H, Hinv, _, _, S = _problem(np.zeros(3), C, L, z)
    assume(np.linalg.svd(C, compute_uv=False)[-1] > 1e-2)
    sol = solve_feasibility_dual(S, z)
    assert sol.bounded
    assert np.all(sol.nu >= 0.0)
    # KKT of the dual QP: complementary slackness and sign of the gradient.
    grad = z - S @ sol.nu
    assert np.all(grad <= 1e-7 * (1 + np.abs(z).max()))
    # Complementary slackness, to the precision of the products' scale.
    assert np.allclose(sol.nu * grad, 0.0, atol=1e-7 * (1 + sol.nu.max()))
    # The primal: min 1/2 D^T H D s.t. z + C^T D <= 0, solved by scipy.
    res = _slsqp(
        lambda d: 0.5 * d @ H @ d,
        -Hinv @ C @ np.maximum(z, 0.0),
        [{"type": "ineq", "fun": lambda d: -(z + C.T @ d)}],
    )
    assert res is not None
    assert sol.delta_min == pytest.approx(res.fun, rel=1e-4, abs=1e-7)
    # The recovery direction -H^-1 C nu attains delta_min and meets the constraints.
    d = -Hinv @ C @ sol.nu
    assert 0.5 * d @ H @ d == pytest.approx(sol.delta_min, rel=1e-6, abs=1e-9)
    assert np.all(z + C.T @ d <= 1e-6 * (1 + np.abs(z).max()))


@settings(max_examples=40, deadline=None)
@given(
    S_factor=arrays(np.float64, (2, 2), elements=finite),
    z=arrays(np.float64, (2,), elements=finite),
)
def test_feasibility_dual_matches_bounded_minimizer(S_factor, z):
    S = S_factor @ S_factor.T + 1e-2 * np.eye(2)
    sol = solve_feasibility_dual(S, z)
    res = minimize(
        lambda nu: 0.5 * nu @ S @ nu - nu @ z,
        np.ones(2),
        jac=lambda nu: S @ nu - z,
        bounds=[(0.0, None)] * 2,
        method="L-BFGS-B",
        options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 10_000},
    )
    assert sol.delta_min == pytest.approx(-res.fun, rel=1e-5, abs=1e-8)


def test_feasibility_dual_detects_contradicting_constraints():
    # c_2 = -c_1 with both violated: no step can meet both.
    S = np.array([[1.0, -1.0], [-1.0, 1.0]])
    sol = solve_feasibility_dual(S, np.array([0.5, 0.5]))
    assert not sol.bounded
    assert sol.delta_min == float("inf")
    assert not sol.feasible(1e6)


def test_feasibility_dual_satisfied_constraints_need_no_step():
    sol = solve_feasibility_dual(np.eye(2), np.array([-1.0, 0.0]))
    assert sol.delta_min == 0.0 and np.all(sol.nu == 0.0)


@settings(max_examples=40, deadline=None)
@given(
    g=arrays(np.float64, (3,), elements=finite),
    C=arrays(np.float64, (3, 2), elements=finite),
    L=arrays(np.float64, (3, 3), elements=finite),
    z=arrays(np.float64, (2,), elements=st.floats(-1.0, 0.3)),
    delta=st.floats(0.05, 1.0),
)
def test_trust_region_dual_kkt_and_scipy(g, C, L, z, delta):
    H, Hinv, q, r, S = _problem(g, C, L, z)
    assume(np.linalg.svd(C, compute_uv=False)[-1] > 1e-2)
    assume(q > 1e-3)
    # g not in the span of C: otherwise lam* = 0 and D* is not given by the
    # formula H^-1 (g - C nu) / lam (a degenerate case gradients never hit).
    assume(q - r @ np.linalg.solve(S, r) > 1e-3 * q)
    feas = solve_feasibility_dual(S, z)
    # Strictly inside the trust region so the primal has an interior point.
    assume(feas.delta_min < 0.9 * delta)
    sol = solve_trust_region_dual(q, r, S, z, delta)
    assert sol.kkt_exact
    lam, nu = sol.lam, sol.nu
    assert lam > 0.0 and np.all(nu >= 0.0)
    d = Hinv @ (g - C @ nu) / lam
    lin = z + C.T @ d
    # Stationarity holds by construction; the other KKT conditions:
    kl = 0.5 * d @ H @ d
    assert kl <= delta * (1 + 1e-6)
    if lam > 1e-4 * np.sqrt(q):  # lam > 0: the trust region is tight
        assert kl == pytest.approx(delta, rel=1e-6)
    assert np.all(lin <= 1e-6)
    assert np.allclose(nu * lin, 0.0, atol=1e-6 * (1 + nu.max()))
    # Strong duality: the dual value is minus the primal optimum.
    assert -sol.value == pytest.approx(g @ d, rel=1e-6, abs=1e-9)
    res = _slsqp(
        lambda x: -(g @ x),
        d,
        [
            {"type": "ineq", "fun": lambda x: -(z + C.T @ x)},
            {"type": "ineq", "fun": lambda x: delta - 0.5 * x @ H @ x},
        ],
    )
    assert res is not None
    assert g @ d == pytest.approx(-res.fun, rel=1e-4, abs=1e-6)
    # No admissible dual point does better (the dual is maximised).
    rng = np.random.default_rng(0)
    for _ in range(20):
        nu_t = np.abs(nu + rng.normal(scale=0.3, size=2))
        lam_t = abs(lam * (1 + rng.normal(scale=0.3))) + 1e-6
        assert dual_objective(lam_t, nu_t, q, r, S, z, delta) <= sol.value + 1e-9


def test_single_constraint_matches_cpo_closed_form():
    rng = np.random.default_rng(3)
    g, c = rng.normal(size=4), rng.normal(size=4)
    q, r, s = g @ g, c @ g, c @ c
    z, delta = 0.1 * np.sqrt(s), 0.5
    sol = solve_trust_region_dual(
        q, np.array([r]), np.array([[s]]), np.array([z]), delta
    )
    lam = np.sqrt((q - r**2 / s) / (2 * delta - z**2 / s))
    nu = (lam * z + r) / s
    if nu > 0:
        assert sol.lam == pytest.approx(lam)
        assert sol.nu[0] == pytest.approx(nu)
    else:
        assert sol.lam == pytest.approx(np.sqrt(q / (2 * delta)))


def test_no_constraints_is_trpo():
    sol = solve_trust_region_dual(4.0, np.zeros(0), np.zeros((0, 0)), np.zeros(0), 0.5)
    assert sol.lam == pytest.approx(2.0)  # sqrt(q / (2 delta))


def test_infeasible_trust_region_raises():
    with pytest.raises(InvalidArgumentError, match="z"):
        solve_trust_region_dual(
            1.0, np.array([0.0]), np.array([[1.0]]), np.array([2.0]), 0.1
        )


@pytest.mark.parametrize(
    ("S", "z", "error", "arg"),
    [
        (np.eye(3), np.zeros(2), InvalidShapeError, "S"),
        (np.eye(2), np.zeros((2, 1)), InvalidShapeError, "z"),
        (-np.eye(2), np.zeros(2), InvalidArgumentError, "S"),
        (np.full((2, 2), np.nan), np.zeros(2), ValueError, "S"),
    ],
)
def test_bad_input_names_argument(S, z, error, arg):
    with pytest.raises(error, match=arg):
        solve_feasibility_dual(S, z)


def test_bad_delta_raises():
    with pytest.raises(InvalidArgumentError, match="delta"):
        solve_trust_region_dual(1.0, np.zeros(1), np.eye(1), np.zeros(1), 0.0)


# ----------------------------------------------------------------- select_step
def test_select_step_without_constraints_is_the_trpo_step():
    from sb3_ext.saporm.dual import OptimCase, select_step

    g = np.array([3.0, -1.0, 0.5])
    step = select_step(
        np.eye(3), g, np.zeros((3, 0)), np.zeros(2), np.zeros(2, bool), 0.01
    )
    assert step.case is OptimCase.UNCONSTRAINED
    # TRPO: sqrt(2 delta / g^T H^-1 g) H^-1 g, so 1/2 w^T w = delta.
    np.testing.assert_allclose(step.basis @ step.w, np.sqrt(0.02 / (g @ g)) * g)
    assert not step.used.any() and not step.nu.any()


def test_select_step_feasible_active_meets_the_linearized_constraint():
    from sb3_ext.saporm.dual import OptimCase, select_step

    # Metric H = I; the constraint's gradient points along the objective's.
    g, c = np.array([1.0, 0.0]), np.array([1.0, 0.2])
    used = np.array([True, False])
    step = select_step(np.eye(2), g, c[:, None], np.array([0.0, 5.0]), used, 0.5)
    D = step.basis @ step.w
    assert step.case is OptimCase.FEASIBLE_ACTIVE and step.nu[0] > 0
    assert step.nu[1] == 0.0
    assert c @ D == pytest.approx(0.0, abs=1e-9)  # z + c^T D with z = 0: active
    assert 0.5 * D @ D == pytest.approx(0.5)
    assert step.expected_improvement == pytest.approx(g @ D)
    assert used.tolist() == [True, False]  # the caller's array is not modified


def test_select_step_infeasible_is_the_recovery_step():
    from sb3_ext.saporm.dual import OptimCase, select_step

    c = np.array([0.0, 1.0])
    step = select_step(
        np.eye(2),
        np.array([1.0, 0.0]),
        c[:, None],
        np.array([10.0, 0.0]),
        np.array([True, False]),
        0.5,
    )
    D = step.basis @ step.w
    assert step.case is OptimCase.RECOVERY and step.lam == 0.0
    # Minimum-norm descent on the constraint, on the trust region's boundary.
    np.testing.assert_allclose(D, [0.0, -1.0])
    assert step.delta_min == pytest.approx(50.0)


def test_select_step_drops_collinear_directions_and_flat_constraints():
    from sb3_ext.saporm.dual import OptimCase, select_step

    # Basis X = [e1, e1] (CG returned the same direction twice): rank 1.
    gram = np.ones((2, 2))
    step = select_step(
        gram,
        np.array([1.0, 1.0]),
        np.zeros((2, 1)),
        np.array([1.0, 0.0]),
        np.array([True, False]),
        0.01,
    )
    assert step.basis.shape == (2, 1)
    # The constraint has no gradient in the subspace: dropped, TRPO step.
    assert step.case is OptimCase.UNCONSTRAINED and not step.used.any()


def test_optim_case_is_an_int_enum():
    from enum import IntEnum

    from sb3_ext.saporm.dual import OptimCase

    assert issubclass(OptimCase, IntEnum)
    assert [int(c) for c in OptimCase] == [0, 1, 2, 3]
