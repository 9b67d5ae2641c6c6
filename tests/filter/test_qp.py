"""The CBF-QP: closed-form oracles, backend agreement, infeasibility handling."""

from __future__ import annotations

import itertools
from fractions import Fraction

import numpy as np
import osqp
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from pcbf_filter import (
    CBFQP,
    FilterStatus,
    InfeasibleSafetyError,
    InvalidArgumentError,
    InvalidShapeError,
    NonFiniteError,
)
from pcbf_filter.qp import EXACT_MAX_ROWS

BACKENDS = ["osqp", "exact"]


@pytest.mark.parametrize("backend", BACKENDS)
def test_one_dimensional_interval_oracle(backend):
    qp = CBFQP(1, -1.0, 1.0, backend=backend)
    # 2a <= 1 -> a <= 0.5 ; -4a <= 1 -> a >= -0.25
    A, b = [[2.0], [-4.0]], [1.0, 1.0]
    for a_nom, expected in [(0.9, 0.5), (-0.9, -0.25), (0.1, 0.1), (5.0, 0.5)]:
        res = qp.solve([a_nom], A, b)
        assert res.action[0] == pytest.approx(expected, abs=1e-9)
        assert res.status is FilterStatus.OPTIMAL
        assert res.violation <= 1e-9
    assert not qp.solve([0.1], A, b).intervened
    assert qp.solve([0.9], A, b).intervened


@pytest.mark.parametrize("backend", BACKENDS)
def test_half_space_projection_oracle(backend):
    qp = CBFQP(2, -10.0, 10.0, backend=backend)
    rng = np.random.default_rng(3)
    for _ in range(20):
        g = rng.normal(size=2)
        c = rng.normal()
        a_nom = rng.normal(size=2) * 2
        expected = a_nom - max(0.0, g @ a_nom - c) / (g @ g) * g
        assume_inside = np.all(np.abs(expected) < 10)
        if not assume_inside:
            continue
        res = qp.solve(a_nom, [g], [c])
        np.testing.assert_allclose(res.action, expected, atol=1e-7)


@pytest.mark.parametrize("backend", BACKENDS)
def test_half_space_then_box_separable_oracle(backend):
    # Axis-aligned row: the projection separates per axis (half-space, then box).
    qp = CBFQP(2, [-1.0, -0.5], [1.0, 0.5], backend=backend)
    res = qp.solve([0.8, 0.9], [[1.0, 0.0]], [0.3])
    np.testing.assert_allclose(res.action, [0.3, 0.5], atol=1e-8)
    assert res.active.tolist() == [True]


def _feasible_problem(rng, n, m):
    x0 = rng.uniform(-0.9, 0.9, n)
    A = rng.normal(size=(m, n))
    b = A @ x0 + rng.exponential(0.3, m)
    a_nom = rng.uniform(-2.0, 2.0, n)
    return a_nom, A, b


@settings(max_examples=150, deadline=None)
@given(st.integers(1, 2), st.integers(1, 5), st.integers(0, 2**31 - 1))
def test_backends_agree_on_feasible_problems(n, m, seed):
    a_nom, A, b = _feasible_problem(np.random.default_rng(seed), n, m)
    r_ex = CBFQP(n, -1, 1, backend="exact").solve(a_nom, A, b)
    r_os = CBFQP(n, -1, 1, backend="osqp").solve(a_nom, A, b)
    for r in (r_ex, r_os):
        assert r.status is FilterStatus.OPTIMAL
        assert np.all(A @ r.action <= b + 1e-6)
        assert np.all(np.abs(r.action) <= 1 + 1e-12)
    np.testing.assert_allclose(r_ex.action, r_os.action, atol=1e-6)
    obj = lambda x: np.sum((x - a_nom) ** 2)  # noqa: E731
    assert obj(r_ex.action) == pytest.approx(obj(r_os.action), abs=1e-6)


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 2), st.integers(1, 5), st.integers(0, 2**31 - 1))
def test_infeasible_is_flagged_finite_within_bounds(n, m, seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(m, n))
    b = rng.normal(size=m) - 3.0 * np.linalg.norm(A, axis=1)  # mostly infeasible
    a_nom = rng.uniform(-2.0, 2.0, n)
    r_ex = CBFQP(n, -1, 1, backend="exact").solve(a_nom, A, b)
    r_os = CBFQP(n, -1, 1, backend="osqp").solve(a_nom, A, b)
    assume(r_ex.infeasible)
    for r in (r_ex, r_os):
        assert r.status is FilterStatus.INFEASIBLE_RELAXED
        assert np.all(np.isfinite(r.action))
        assert np.all(np.abs(r.action) <= 1 + 1e-12)
        assert r.violation > 0
        assert r.violation == pytest.approx(np.max(np.maximum(A @ r.action - b, 0)))
    np.testing.assert_allclose(r_ex.action, r_os.action, atol=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_infeasible_returns_least_violation_not_nominal(backend):
    # a >= 2 cannot hold with a <= 1: the least-violating action is a = 1.
    qp = CBFQP(1, -1.0, 1.0, backend=backend)
    res = qp.solve([-0.5], [[-1.0]], [-2.0])
    assert res.status is FilterStatus.INFEASIBLE_RELAXED
    assert res.action[0] == pytest.approx(1.0)
    assert res.violation == pytest.approx(1.0)
    assert res.intervened
    with pytest.raises(InfeasibleSafetyError) as info:
        CBFQP(1, -1.0, 1.0, backend=backend, strict=True).solve(
            [-0.5], [[-1.0]], [-2.0]
        )
    assert info.value.violation == pytest.approx(1.0)


def test_action_independent_violated_row_is_flagged():
    qp = CBFQP(1, -1.0, 1.0)
    res = qp.solve([0.3], [[0.0], [1.0]], [-5.0, 0.0])
    assert res.status is FilterStatus.INFEASIBLE_RELAXED
    assert res.action[0] == pytest.approx(0.0)  # the controllable row still holds
    assert res.violation == pytest.approx(5.0)


def test_osqp_workspace_is_set_up_once_per_row_count():
    qp = CBFQP(2, -1, 1, backend="osqp")
    rng = np.random.default_rng(0)
    for _ in range(30):
        qp.solve(*_feasible_problem(rng, 2, 3))
    assert qp.n_setups == 1  # the hard QP's workspace, then only updated
    qp.solve(*_feasible_problem(rng, 2, 4))
    assert qp.n_setups == 2
    # The relaxed QP is set up for each infeasible problem (Ruiz scaling
    # would carry rounding from one problem to the next).
    for _ in range(3):
        res = qp.solve([0.0, 0.0], [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]], [-1, -1, 0])
        assert res.status is FilterStatus.INFEASIBLE_RELAXED
    assert qp.n_setups == 2 + 3  # (3 rows: the first workspace's)


@pytest.mark.parametrize("n", [2, 3])
def test_osqp_answer_does_not_depend_on_the_problems_solved_before(n):
    # Warm-started (and with rho left where the previous solve adapted it),
    # the same problem got another answer after other problems: up to 2e-4
    # apart in 5 of 300 problems here. Solved from the set-up's start, the
    # answers in any order are bit for bit those of one workspace per problem.
    rng = np.random.default_rng(3)
    probs = []
    for _ in range(120):
        A = rng.normal(size=(6, n))
        probs.append((rng.uniform(-1, 1, n), A, 0.5 * rng.normal(size=6)))
    probs += [(rng.uniform(-2, 2, n), rng.normal(size=(6, n)), rng.normal(size=6) - 4)]
    qp = CBFQP(n, -1, 1, backend="osqp")
    forward = [qp.solve(*p).action for p in probs]
    backward = [qp.solve(*p).action for p in probs[::-1]][::-1]
    fresh = [CBFQP(n, -1, 1, backend="osqp").solve(*p).action for p in probs]
    for f, b, s in zip(forward, backward, fresh, strict=True):
        np.testing.assert_array_equal(f, b)
        np.testing.assert_array_equal(f, s)


def test_auto_picks_exact_for_small_and_osqp_for_large():
    assert CBFQP(1, -1, 1).backend_for(3) == "exact"
    assert CBFQP(2, -1, 1).backend_for(20) == "osqp"
    assert CBFQP(3, -1, 1).backend_for(1) == "osqp"
    rng = np.random.default_rng(1)
    a_nom, A, b = _feasible_problem(rng, 3, 4)
    res = CBFQP(3, -1, 1).solve(a_nom, A, b)
    assert res.backend == "osqp" and np.all(A @ res.action <= b + 1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_batch_equals_single(backend):
    rng = np.random.default_rng(7)
    probs = [_feasible_problem(rng, 2, 3) for _ in range(16)]
    probs += [(rng.uniform(-2, 2, 2), rng.normal(size=(3, 2)), rng.normal(size=3) - 4)]
    qp = CBFQP(2, -1, 1, backend=backend)
    batch = qp.solve_batch(
        np.stack([p[0] for p in probs]),
        np.stack([p[1] for p in probs]),
        np.stack([p[2] for p in probs]),
    )
    assert len(batch) == len(probs)
    for i, p in enumerate(probs):
        single = qp.solve(*p)
        np.testing.assert_allclose(batch.action[i], single.action, atol=1e-9)
        assert batch[i].status == single.status
    assert batch.infeasible[-1]


def test_no_rows_clips_to_bounds():
    res = CBFQP(2, -1, 1).solve([2.0, 0.5], np.zeros((0, 2)), np.zeros(0))
    np.testing.assert_allclose(res.action, [1.0, 0.5])
    assert res.intervened and res.status is FilterStatus.OPTIMAL


@pytest.mark.parametrize("n", [1, 2])
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("outside", [False, True])
def test_batch_without_rows_clips_to_bounds(n, backend, outside):
    a_nom = np.array([[0.5, -0.2], [0.1, 0.3]])[:, :n]
    if outside:
        a_nom[1] = 3.0
    res = CBFQP(n, -1, 1, backend=backend).solve_batch(
        a_nom, np.zeros((2, 0, n)), np.zeros((2, 0))
    )
    np.testing.assert_allclose(res.action, np.clip(a_nom, -1, 1))
    assert list(res.intervened) == [False, outside]
    assert set(res.status) == {"optimal"} and res.slack.shape == (2, 0)


@pytest.mark.parametrize(
    ("make", "err", "argument"),
    [
        (lambda: CBFQP(1, 1.0, -1.0), InvalidArgumentError, "a_min"),
        (lambda: CBFQP(0, -1, 1), InvalidArgumentError, "n_actions"),
        (lambda: CBFQP(1, -1, 1, backend="gurobi"), InvalidArgumentError, "backend"),
        (lambda: CBFQP(3, -1, 1, backend="exact"), InvalidArgumentError, "backend"),
        (lambda: CBFQP(2, [-1, -1, -1], 1), InvalidShapeError, "a_min"),
        (lambda: CBFQP(1, -1, np.nan), NonFiniteError, "a_max"),
        (
            lambda: CBFQP(1, -1, 1).solve([np.nan], [[1.0]], [1.0]),
            NonFiniteError,
            "a_nom",
        ),
        (lambda: CBFQP(1, -1, 1).solve([0.0], [[np.inf]], [1.0]), NonFiniteError, "A"),
        (
            lambda: CBFQP(1, -1, 1).solve([0.0], [[1.0]], [1.0, 2.0]),
            InvalidShapeError,
            "b",
        ),
        (
            lambda: CBFQP(2, -1, 1).solve([0.0], [[1.0, 0]], [1.0]),
            InvalidShapeError,
            "a_nom",
        ),
        (
            lambda: CBFQP(1, -1, 1, backend="exact").solve(
                [0.0], np.ones((9, 1)), np.ones(9)
            ),
            InvalidArgumentError,
            "A",
        ),
    ],
)
def test_bad_input_raises(make, err, argument):
    with pytest.raises(err) as info:
        make()
    assert info.value.argument == argument


def test_osqp_backend_matches_exact_on_many_active_problems():
    # Fixed seed: this set contains problems on which ADMM stalls (thin feasible
    # slivers); the workspace must still return the exact optimum there.
    rng = np.random.default_rng(0)
    qo, qe = CBFQP(2, -1, 1, backend="osqp"), CBFQP(2, -1, 1, backend="exact")
    worst = 0.0
    n_active = 0
    for _ in range(600):
        x0 = rng.uniform(-0.8, 0.8, 2)
        A = rng.normal(size=(3, 2))
        b = A @ x0 + rng.exponential(0.2, 3)
        a_nom = rng.uniform(-1.0, 1.0, 2)
        ro, re = qo.solve(a_nom, A, b), qe.solve(a_nom, A, b)
        assert ro.status is re.status is FilterStatus.OPTIMAL
        worst = max(worst, float(np.max(np.abs(ro.action - re.action))))
        n_active += re.intervened
    assert worst < 1e-6
    assert n_active > 200  # most problems really constrain the action


@pytest.mark.parametrize(
    "count", [10, 200]
)  # few: closed form per problem; many: vectorised
def test_one_dimensional_batch_with_infeasible_problems_equals_single(count):
    rng = np.random.default_rng(count)
    a_nom = rng.uniform(-2.0, 2.0, (count, 1))
    A = rng.normal(size=(count, 3, 1))
    b = rng.normal(size=(count, 3)) - 1.5 * np.abs(A[..., 0])  # many infeasible
    qp = CBFQP(1, -1.0, 1.0, backend="exact")
    batch = qp.solve_batch(a_nom, A, b)
    assert batch.infeasible.sum() > count // 4
    osqp_qp = CBFQP(1, -1.0, 1.0, backend="osqp")
    for i in range(count):
        single = qp.solve(a_nom[i], A[i], b[i])
        np.testing.assert_allclose(batch.action[i], single.action, atol=1e-9)
        assert batch[i].status == single.status
        assert batch.violation[i] == pytest.approx(single.violation, abs=1e-9)
        if i < 20:
            ref = osqp_qp.solve(a_nom[i], A[i], b[i])
            np.testing.assert_allclose(batch.action[i], ref.action, atol=1e-6)


@pytest.mark.parametrize("m", [1, 3, 6])
def test_two_dimensional_single_equals_batch_on_hard_cases(m):
    """One problem runs in plain floats, a batch on numpy planes: they must
    agree on nominal actions outside the box, asymmetric bounds, parallel and
    action-independent rows, and infeasible problems."""
    rng = np.random.default_rng(m)
    N = 400
    A = rng.normal(size=(N, m, 2))
    b = rng.normal(size=(N, m))
    a_nom = rng.uniform(-3, 3, (N, 2))
    A[:40, 1 % m] = 2.0 * A[:40, 0]  # parallel rows
    A[40:60, 0] = 0.0  # a row the action cannot change
    qp = CBFQP(2, [-1.0, -0.5], [1.0, 2.0], backend="exact")
    batch = qp.solve_batch(a_nom, A, b)
    assert 0 < batch.infeasible.sum() < N
    for i in range(N):
        single = qp.solve(a_nom[i], A[i], b[i])
        np.testing.assert_allclose(single.action, batch.action[i], atol=1e-9)
        assert single.status == batch[i].status
        np.testing.assert_array_equal(single.active, batch.active[i])


# ------------------------------------------------------------- hardening (#14)
def _oracle(a_nom, A, b, lo, hi):
    """Exact solution in rational arithmetic, ``None`` when infeasible.

    The projection onto a polygon (interval) is the nominal itself, the foot
    of the nominal on a constraint's line, or a vertex; the best feasible
    candidate is the optimum.
    """
    n = len(a_nom)
    a = [Fraction(float(v)) for v in a_nom]
    cons = [
        ([Fraction(float(g)) for g in row], Fraction(float(c)))
        for row, c in zip(A, b, strict=True)
    ]
    for i in range(n):
        e = [Fraction(int(i == j)) for j in range(n)]
        cons += [
            (e, Fraction(float(hi[i]))),
            ([-v for v in e], Fraction(float(-lo[i]))),
        ]

    def dot(g, x):
        return sum((gi * xi for gi, xi in zip(g, x, strict=True)), Fraction(0))

    cands = [a]
    for g, c in cons:
        gg = dot(g, g)
        cands.append(
            [ai - (dot(g, a) - c) / gg * gi for ai, gi in zip(a, g, strict=True)]
        )
    if n == 2:
        for (g, c), (k, d) in itertools.combinations(cons, 2):
            det = g[0] * k[1] - g[1] * k[0]
            if det != 0:
                cands.append([(c * k[1] - d * g[1]) / det, (g[0] * d - k[0] * c) / det])
    feasible = [x for x in cands if all(dot(g, x) <= c for g, c in cons)]
    if not feasible:
        return None
    best = min(
        feasible, key=lambda x: sum((xi - ai) ** 2 for xi, ai in zip(x, a, strict=True))
    )
    return np.array([float(v) for v in best])


def _scaled_problem(rng, n, m, box, nominal, row, feasible):
    S = 10.0**box
    lo = -S * rng.uniform(0.5, 1.5, n)
    hi = S * rng.uniform(0.5, 1.5, n)
    A = rng.normal(size=(m, n)) * 10.0**row
    norms = np.linalg.norm(A, axis=1)
    x0 = lo + (hi - lo) * rng.uniform(0.1, 0.9, n)
    b = A @ x0 + (1e-3 + rng.exponential(0.2, m)) * S * norms
    if not feasible:  # row 0 misses the whole box by at least 0.05 S
        lowest = np.sum(np.minimum(A[0] * lo, A[0] * hi))
        b[0] = lowest - rng.uniform(0.05, 1.0) * S * norms[0]
    a_nom = rng.normal(size=n) * 10.0 ** np.asarray(nominal)[:n]
    return a_nom, A, b, lo, hi


@settings(max_examples=200, deadline=None)
@given(
    st.integers(1, 2),
    st.integers(1, 5),
    st.integers(-3, 8),
    st.tuples(st.integers(-3, 12), st.integers(-3, 12)),
    st.integers(-6, 6),
    st.booleans(),
    st.integers(0, 2**32 - 1),
)
# Cases the absolute tolerance got wrong (single vs batch, OSQP, exact).
@example(2, 1, 1, (3, 11), -4, True, 1126627218)
@example(2, 5, -2, (8, 1), 1, True, 1189238665)
@example(2, 5, 7, (9, 11), -3, True, 1265217524)
def test_solve_and_solve_batch_and_backends_agree_across_scales(
    n, m, box, nominal, row, feasible, seed
):
    """Boxes from 1e-3 to 1e8, nominals from 1e-3 to 1e12 (per axis), rows
    from 1e-6 to 1e6: single and batch calls of both backends give the exact (rational)
    optimum within a tolerance relative to the problem's scale, or all flag the
    problem infeasible."""
    rng = np.random.default_rng(seed)
    a_nom, A, b, lo, hi = _scaled_problem(rng, n, m, box, nominal, row, feasible)
    results = []
    for backend in BACKENDS:
        qp = CBFQP(n, lo, hi, backend=backend)
        results.append(qp.solve(a_nom, A, b))
        results.append(qp.solve_batch(a_nom[None], A[None], b[None])[0])
    scale = max(1.0, np.max(np.abs(lo)), np.max(np.abs(hi)))
    tol = 1e-6 * scale + 1e-13 * np.max(np.abs(a_nom))
    expected = _oracle(a_nom, A, b, lo, hi)
    assert (expected is not None) == feasible
    for r in results:
        assert r.infeasible == (not feasible), (r.backend, r.status)
        assert np.all(np.isfinite(r.action))
        assert np.all((r.action >= lo) & (r.action <= hi))
        if feasible:
            np.testing.assert_allclose(r.action, expected, rtol=0, atol=tol)
            assert np.all(A @ r.action - b <= tol * np.linalg.norm(A, axis=1))


def test_large_box_feasible_problem_is_not_flagged_infeasible():
    # Bounds of 1e6: the absolute 1e-9 tolerance flagged this feasible problem
    # infeasible and returned an action missing its row by 1e4 action units.
    a_nom = np.array([5276626.275092158, 6728435.123467344])
    A = np.array([[100821.28102419004, 215319.9096516256]])
    b = np.array([-121736289203.11224])
    qp = CBFQP(2, -1e6, 1e6, backend="exact")
    expected = _oracle(a_nom, A, b, qp.a_min, qp.a_max)
    for res in (
        qp.solve(a_nom, A, b),
        qp.solve_batch(a_nom[None], A[None], b[None])[0],
    ):
        assert res.status is FilterStatus.OPTIMAL
        assert res.violation <= 1e-9 * 1e6
        np.testing.assert_allclose(res.action, expected, atol=1e-3)


def test_far_nominal_single_and_batch_agree():
    # A nominal of -1e12 in a unit box: one path flagged the feasible problem
    # infeasible, the other missed its answer.
    a_nom = np.array([-1e12, 0.0])
    A = np.array([[0.39899263, -0.97974463], [-0.57340202, 0.03658151]])
    b = np.array([1.05919746, -0.05687359])
    qp = CBFQP(2, -1.0, 1.0, backend="exact")
    expected = _oracle(a_nom, A, b, qp.a_min, qp.a_max)
    single, batch = qp.solve(a_nom, A, b), qp.solve_batch(a_nom[None], A[None], b[None])
    for res in (single, batch[0]):
        assert res.status is FilterStatus.OPTIMAL
        assert res.violation <= 1e-9
        np.testing.assert_allclose(res.action, expected, atol=1e-3)


@pytest.mark.parametrize("backend", BACKENDS)
def test_nominal_beyond_the_float_range_of_the_objective_is_rejected(backend):
    qp = CBFQP(2, -1.0, 1.0, backend=backend)
    for call in (
        lambda: qp.solve([1e200, 0.0], [[1.0, 0.0]], [0.0]),
        lambda: qp.solve_batch([[1e200, 0.0]], [[[1.0, 0.0]]], [[0.0]]),
    ):
        with pytest.raises(InvalidArgumentError) as info:
            call()
        assert info.value.argument == "a_nom"
    with pytest.raises(InvalidArgumentError) as info:
        CBFQP(1, -1e200, 1.0)
    assert info.value.argument == "a_min"


@pytest.mark.parametrize(("n", "m"), [(1, 2), (2, 2), (2, 3), (2, 8), (3, 3)])
def test_osqp_with_an_equality_bound_matches_exact_and_prints_nothing(n, m, capfd):
    """a_min == a_max on one axis: OSQP rejected the workspace update (printing
    a line) and solve() returned the previous problem's answer."""
    lo, hi = np.full(n, -1.0), np.full(n, 1.0)
    lo[-1] = hi[-1] = 0.2  # the last axis is fixed
    qp = CBFQP(n, lo, hi, backend="osqp")
    # Reference: the problem on the free axes, rows shifted by the fixed one.
    ref = CBFQP(n - 1, lo[:-1], hi[:-1], backend="osqp") if n > 1 else None
    rng = np.random.default_rng(0)
    for _ in range(150):
        a_nom = rng.uniform(-1, 1, n)
        A, b = rng.normal(size=(m, n)), rng.normal(size=m) + 1.0
        res = qp.solve(a_nom, A, b)
        assert res.action[-1] == 0.2
        if ref is None:
            expected_status = (
                FilterStatus.OPTIMAL if np.all(A[:, 0] * 0.2 <= b) else None
            )
            if expected_status is not None:
                assert res.status is expected_status
            continue
        r = ref.solve(a_nom[:-1], A[:, :-1], b - A[:, -1] * 0.2)
        assert res.status is r.status
        if not r.infeasible:  # (the relaxed problems weigh rows differently)
            np.testing.assert_allclose(res.action[:-1], r.action, atol=1e-5)
        if n <= 2 and m <= EXACT_MAX_ROWS:
            ex = CBFQP(n, lo, hi, backend="exact").solve(a_nom, A, b)
            assert res.status is ex.status
            np.testing.assert_allclose(res.action, ex.action, atol=1e-5)
    out, err = capfd.readouterr()
    assert out == "" and err == ""


@pytest.mark.parametrize(("n", "m"), [(2, 3), (2, 8), (3, 3)])
def test_osqp_answer_of_an_ignored_update_is_never_returned(n, m, monkeypatch):
    """Whatever makes OSQP keep its old data, the filter does not return the
    old problem's answer: every answer is checked against the call's problem."""
    rng = np.random.default_rng(1)
    probs = [_feasible_problem(rng, n, m) for _ in range(20)]
    probs += [
        (rng.uniform(-2, 2, n), rng.normal(size=(m, n)), rng.normal(size=m) - 3.0)
        for _ in range(5)
    ]
    expected = [CBFQP(n, -1, 1, backend="osqp").solve(*p) for p in probs]
    monkeypatch.setattr(osqp.OSQP, "update", lambda self, **kwargs: None)
    qp = CBFQP(n, -1, 1, backend="osqp")
    for p, want in zip(probs, expected, strict=True):
        got = qp.solve(*p)
        assert got.status is want.status
        np.testing.assert_allclose(got.action, want.action, atol=1e-5)


@pytest.mark.parametrize("n", [1, 2])
@pytest.mark.parametrize("b0", [-1e300, -1e200, 1e200])
def test_rows_of_huge_magnitude_agree_everywhere(n, b0, capfd):
    """A row no box point can (or every one does) satisfy by orders of
    magnitude: it overflowed the relaxed objective (OverflowError, inf),
    OSQP rejected it (printing a line), and the paths disagreed."""
    A = np.ones((2, n))
    A[1] *= -1.0
    b = np.array([b0, 0.5])  # a_x + a_y <= b0 and a_x + a_y >= -0.5
    expected = np.full(n, -1.0) if b0 < 0 else np.zeros(n)
    for backend in BACKENDS:
        qp = CBFQP(n, -1.0, 1.0, backend=backend)
        single = qp.solve(np.zeros(n), A, b)
        batch = qp.solve_batch(np.zeros((1, n)), A[None], b[None])[0]
        for res in (single, batch):
            assert res.infeasible == (b0 < 0)
            np.testing.assert_allclose(res.action, expected, atol=1e-9)
            assert res.violation == pytest.approx(max(0.0, n * -1.0 - b0))
    out, err = capfd.readouterr()
    assert out == "" and err == ""
