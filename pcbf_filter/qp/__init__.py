"""The CBF-QP of paper App. A Eq. 5 and its least-violation fallback.

Problem, in the agent's action space ``a`` (n_a = n)::

    min_a |a - a_nom|^2   s.t.   a_min <= a <= a_max,   A a <= b.

When the rows and the bounds cannot all hold, the filter returns the
least-violating action within bounds, the solution of the slack-relaxed QP::

    min_{a, s} |a - a_nom|^2 + rho |s|^2   s.t.   A_n a - s <= b_n,  s >= 0,  bounds,

on rows normalised to unit length (``A_n = A_i / |A_i|``), so ``s`` is the
distance in action space by which each half-space is missed. Its status is
``infeasible_relaxed`` and the violation is reported; ``strict=True`` raises
instead. Rows whose ``A_i`` is numerically zero cannot be influenced by the
action: they are dropped from the optimisation, and if they are violated
(``b_i < 0``) the result is flagged infeasible with that violation.

Two backends solve it:

``"osqp"``
    One OSQP workspace per row count, set up once with a fixed (dense, explicit
    zeros kept) sparsity pattern; each call only ``update``\\ s the vectors and
    matrix values and solves from the set-up's start (zero iterates, the
    set-up's ``rho``: the answer depends on the call's problem alone; OSQP's
    public calls only). OSQP does not report a rejected update, after which
    ``solve`` answers the previous problem, so every answer is checked
    against the call's own problem (KKT conditions, or an infeasibility
    certificate) and one that fails is replaced by the exact backend's where
    it applies, else by a fresh set-up's.
``"exact"``
    Closed forms for ``n <= 2`` and a few rows. In 1-D the feasible set is an
    interval. In 2-D the optimum is the projection onto the most violated
    constraint when that is feasible, and otherwise lies on the line of a
    constraint the nominal action violates, where it is a 1-D interval clip;
    the best of those clips is the optimum. One problem is solved in plain
    floats, a batch vectorised with numpy over all its (problem, line) pairs.
    The infeasible (relaxed) problem is solved by enumerating which rows are
    penalised and which bounds bind.
``"auto"``
    ``"exact"`` when it applies (``n <= 2``, at most :data:`EXACT_MAX_ROWS` rows),
    else ``"osqp"``.

Tolerances are relative to the problem's scale: a row holds when
``A_n a <= b_n + 1e-9 s`` with the box scale ``s = max(1, |a_min|, |a_max|)``
(the answer lies in the box). The exact 2-D geometry places each line from
its point nearest the origin rather than from the nominal action, and ranks
candidates by ``|a - a_nom|^2 - |a_nom|^2``, so a nominal far outside the box
(up to ``1e20``; beyond, and for bounds beyond it,
:class:`~pcbf_filter.errors.InvalidArgumentError`) is filtered as accurately
as floats allow (to ``~1e-16 |a_nom|``), by one problem and in a batch alike.

Modules
-------
:mod:`~pcbf_filter.qp.cbfqp`
    :class:`CBFQP`: validation, the backend choice, result bookkeeping.
:mod:`~pcbf_filter.qp.results`
    :class:`FilterStatus`, :class:`FilterResult`, :class:`BatchFilterResult`.
:mod:`~pcbf_filter.qp.exact_float`
    Exact backend, one problem in plain floats (1-D pass, 2-D closed form).
:mod:`~pcbf_filter.qp.planes`
    The batch layout (row planes) and the batch path's backend-independent
    steps: unit rows, which problems need a solve, slack and active rows.
:mod:`~pcbf_filter.qp.exact_batch`
    Exact backend, ``N`` problems vectorised over row planes.
:mod:`~pcbf_filter.qp.relaxed`
    The least-violation problem by exact enumeration.
:mod:`~pcbf_filter.qp.osqp_`
    OSQP workspaces on OSQP's public ``setup`` / ``update`` / ``solve``, with
    every answer checked.
"""

from ._common import EXACT_MAX_ROWS
from .cbfqp import CBFQP
from .results import BatchFilterResult, FilterResult, FilterStatus

__all__ = [
    "CBFQP",
    "EXACT_MAX_ROWS",
    "BatchFilterResult",
    "FilterResult",
    "FilterStatus",
]
