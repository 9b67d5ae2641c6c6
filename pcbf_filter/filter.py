"""The whole safety filter: rows from a state, the CBF-QP, the look-ahead check.

:class:`SafetyFilter` is what the gym wrapper, the VecEnv filter and the
examples call; it is the only place the three steps are put together::

    A, b   = constraints_from_state(state, config)        # pcbf_filter.state
    result = CBFQP.solve(a_nom, A, b)                      # pcbf_filter.qp
    result = look-ahead check of result.action             # pcbf_filter.lookahead

``config.lookahead`` decides the last step: ``"off"`` keeps the QP's answer
(the least-violating action when the QP is infeasible); ``"fallback"`` replaces
the answer of an infeasible QP by the action whose best backup keeps the
largest margin over the horizon; ``"guard"`` does that too and also checks
every feasible answer, replacing one that leaves no backup able to keep
``R_safe`` by the nearest action that does.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import InvalidArgumentError
from .lookahead import choose_action
from .qp import CBFQP, BatchFilterResult, FilterResult
from .qp._common import _INTERVENTION_TOL
from .state import (
    FilterConfig,
    SafetyState,
    constraints_from_state,
    constraints_from_states,
)
from .validation import FloatArray, as_finite_array, check_shape, instance

__all__ = ["SafetyFilter"]


class SafetyFilter:
    """Filter actions of one action space at :class:`SafetyState`\\ s.

    Parameters
    ----------
    config : FilterConfig
        Rows, QP fallback and look-ahead parameters.
    qp : CBFQP
        The QP over the action box (its bounds are the action space's).

    Examples
    --------
    >>> import numpy as np
    >>> from pcbf_filter import CBFQP, FilterConfig, SafetyFilter, SafetyState
    >>> state = SafetyState(
    ...     p_ego=[0.0, 0.0], v_ego=[10.0, 0.0], p_others=[[14.0, 0.0]],
    ...     v_others=[[2.0, 0.0]], action_matrix=[[4.5], [0.0]],
    ...     action_offset=[-1.5, 0.0], action_low=[-1.0], action_high=[1.0], dt=0.1)
    >>> f = SafetyFilter(FilterConfig(), CBFQP(1, -1.0, 1.0))
    >>> res = f.filter(state, [1.0])   # full throttle at a slow car 14 m ahead
    >>> bool(res.action[0] < 0.0), res.fallback in ("", "brake")
    (True, True)
    """

    def __init__(self, config: FilterConfig, qp: CBFQP) -> None:
        self.config: FilterConfig = instance(
            "config", config, FilterConfig, "a FilterConfig"
        )
        self.qp: CBFQP = instance("qp", qp, CBFQP, "a CBFQP")
        c = config
        self._look: dict[str, Any] = dict(
            r_safe=c.r_safe,
            z=c.z,
            horizon=c.horizon,
            step=c.lookahead_step,
            margin=c.lookahead_margin,
            accel_spread=c.lookahead_accel,
        )

    def filter(self, state: SafetyState, action: Any) -> FilterResult:
        """Filter one action at ``state``.

        Parameters
        ----------
        state : SafetyState
        action : array_like, shape (n_a,)
            The nominal action (a number for ``n_a = 1``): real numbers, else
            :class:`~pcbf_filter.errors.InvalidTypeError`; another shape
            raises :class:`~pcbf_filter.errors.InvalidShapeError`.

        Returns
        -------
        FilterResult
            ``fallback`` and ``backup_margin`` report the look-ahead.
        """
        nominal = as_finite_array("action", action)
        if nominal.ndim == 0:  # a number for a 1-D action
            nominal = nominal.reshape(1)
        check_shape("action", nominal, (self.qp.n,))
        A, b = constraints_from_state(state, self.config)
        try:
            # The rows come from a validated state, the action was checked.
            res = self.qp._solve_checked(nominal, A, b)
        except InvalidArgumentError as exc:
            raise _renamed(exc, "a_nom", "action") from None
        return self._check(state, res, A, b)

    def filter_batch(
        self, states: Sequence[SafetyState], actions: Any
    ) -> BatchFilterResult:
        """Filter ``N`` actions at ``N`` states: one batched QP, then the
        look-ahead per state where the configuration asks for it.

        1. The rows of all states (:func:`constraints_from_states`), the
           nominal actions checked.
        2. One batched QP.
        3. The look-ahead for every state (``"guard"``) or the infeasible
           ones (``"fallback"``): :meth:`_lookahead_batch`.
        4. Where it replaced an action, the rows' slack, activity and
           violation at the new one: :func:`_replaced`.

        Parameters
        ----------
        states : sequence of SafetyState, length N
        actions : array_like, shape (N, n_a)

        Returns
        -------
        BatchFilterResult
            Per problem equal to :meth:`filter` (padding rows of states that see
            fewer vehicles are inactive and reported as such).
        """
        A, b, _ = constraints_from_states(states, self.config)
        nominal = as_finite_array("actions", actions)
        check_shape("actions", nominal, (len(states), self.qp.n))
        try:
            batch = self.qp.solve_batch(nominal, A, b)
        except InvalidArgumentError as exc:
            raise _renamed(exc, "a_nom", "actions") from None
        mode = self.config.lookahead
        if mode == "off":
            return batch
        todo: list[int] = (
            list(range(len(states)))
            if mode == "guard"
            else np.flatnonzero(batch.infeasible).tolist()
        )
        fallback, margin, action, replaced = self._lookahead_batch(states, batch, todo)
        if not replaced:
            return _with_lookahead(batch, fallback, margin)
        idx = np.array(replaced)
        return _replaced(batch, A[idx], b[idx], nominal, action, idx, fallback, margin)

    def _lookahead_batch(
        self, states: Sequence[SafetyState], batch: BatchFilterResult, todo: list[int]
    ) -> tuple[Any, FloatArray, FloatArray, list[int]]:
        """The look-ahead of the problems ``todo`` of ``batch``: per problem
        the backup that replaced its action (``""``: kept) and the margin (NaN
        where it did not run), the actions, and which were replaced."""
        fallback = np.full(len(states), "", dtype="<U16")
        margin = np.full(len(states), np.nan)
        action = batch.action.copy()
        replaced = []
        infeasible = batch.infeasible
        for i in todo:
            choice = choose_action(
                states[i], batch.action[i], safest=bool(infeasible[i]), **self._look
            )
            margin[i] = choice.margin
            if choice.replaced:
                fallback[i] = choice.backup
                action[i] = choice.action
                replaced.append(i)
        return fallback, margin, action, replaced

    def _check(
        self, state: SafetyState, res: FilterResult, A: FloatArray, b: FloatArray
    ) -> FilterResult:
        mode = self.config.lookahead
        if mode == "off" or (mode == "fallback" and not res.infeasible):
            return res
        choice = choose_action(state, res.action, safest=res.infeasible, **self._look)
        if not choice.replaced:
            return FilterResult._unchecked(
                **{**res.__dict__, "backup_margin": choice.margin, "fallback": ""}
            )
        x = choice.action
        slack, active, violation = _rows_at(A[None], b[None], x[None])
        return FilterResult._unchecked(
            action=x,
            nominal=res.nominal,
            intervened=bool(np.any(np.abs(x - res.nominal) > _INTERVENTION_TOL)),
            status=res.status,
            violation=float(violation[0]),
            slack=slack[0],
            active=active[0],
            backend=res.backend,
            fallback=choice.backup,
            backup_margin=choice.margin,
        )


def _renamed(exc: InvalidArgumentError, inner: str, outer: str) -> Exception:
    """``exc`` about the QP's argument ``inner`` under the caller's name
    ``outer`` (same type and message); other errors unchanged."""
    if exc.argument != inner:
        return exc
    return type(exc)(outer, str(exc).removeprefix(f"{inner}: "))


def _rows_at(
    A: FloatArray, b: FloatArray, x: FloatArray
) -> tuple[FloatArray, NDArray[np.bool_], FloatArray]:
    """Slack ``(A x - b)^+``, active rows and violation of problems (N, m, n)
    at actions (N, n), as the QP reports them for its own solutions."""
    resid = np.einsum("nij,nj->ni", A, x) - b
    norms = np.linalg.norm(A, axis=-1)
    slack = np.maximum(resid, 0.0)
    active = (resid > 0.0) | ((norms > 1e-12) & (resid >= -1e-7 * norms))
    violation = slack.max(axis=1) if A.shape[1] else np.zeros(len(x))
    return slack, active, violation


def _replaced(
    batch: BatchFilterResult,
    A: FloatArray,
    b: FloatArray,
    nominal: FloatArray,
    action: FloatArray,
    idx: NDArray[np.intp],
    fallback: Any,
    margin: FloatArray,
) -> BatchFilterResult:
    """``batch`` with the look-ahead's ``action`` (N, n): the problems ``idx``
    (rows ``A``, ``b`` of theirs) replaced, their slack, activity, violation
    and intervention taken at the new action."""
    slack = batch.slack.copy()
    active = batch.active.copy()
    violation = batch.violation.copy()
    intervened = batch.intervened.copy()
    slack[idx], active[idx], violation[idx] = _rows_at(A, b, action[idx])
    intervened[idx] = np.any(
        np.abs(action[idx] - nominal[idx]) > _INTERVENTION_TOL, axis=1
    )
    return BatchFilterResult(
        action=action,
        nominal=batch.nominal,
        intervened=intervened,
        status=batch.status,
        violation=violation,
        slack=slack,
        active=active,
        backend=batch.backend,
        fallback=fallback,
        backup_margin=margin,
    )


def _with_lookahead(
    batch: BatchFilterResult, fallback: Any, margin: FloatArray
) -> BatchFilterResult:
    out = object.__new__(BatchFilterResult)
    out.__dict__.update(batch.__dict__, fallback=fallback, backup_margin=margin)
    return out
