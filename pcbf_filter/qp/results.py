"""What the QP returns: :class:`FilterStatus`, :class:`FilterResult` (one
problem) and :class:`BatchFilterResult` (``N`` problems)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..validation import FloatArray
from ._common import BoolArray

__all__ = ["BatchFilterResult", "FilterResult", "FilterStatus"]


class FilterStatus(str, Enum):
    """Outcome of one filter call."""

    OPTIMAL = "optimal"
    """The QP was feasible and solved to tolerance."""
    INFEASIBLE_RELAXED = "infeasible_relaxed"
    """No action satisfies every row within bounds; the least-violating one is
    returned."""
    INACCURATE = "inaccurate"
    """OSQP stopped before full accuracy; the action is within bounds but may
    miss rows."""

    def __str__(self) -> str:
        return self.value


_STATUS_BY_VALUE = {s.value: s for s in FilterStatus}


@dataclass(frozen=True)
class FilterResult:
    """Result of filtering one action (compare qpsolvers' ``Solution``).

    Attributes
    ----------
    action : ndarray, shape (n,)
        The safe action, always within ``[a_min, a_max]`` and finite.
    nominal : ndarray, shape (n,)
        The action that was asked for.
    intervened : bool
        Whether ``action`` differs from ``nominal``.
    status : FilterStatus
        ``optimal``, ``infeasible_relaxed`` or ``inaccurate``.
    violation : float
        ``max_i (A_i action - b_i)^+`` in row units (0 when every row holds).
    slack : ndarray, shape (m,)
        ``(A action - b)^+`` per row, in row units.
    active : ndarray of bool, shape (m,)
        Rows that bind (hold with equality) or are violated at ``action``.
    backend : str
        ``"osqp"`` or ``"exact"``.
    fallback : str
        ``""`` when ``action`` is the QP's; otherwise the backup manoeuvre of
        the look-ahead (:mod:`pcbf_filter.lookahead`) that certifies the action
        that replaced it (``"brake"``, ``"hold"``, ``"throttle"`` or
        ``"match_j"``, matching other vehicle ``j``'s speed).
    backup_margin : float or None, [m]
        The look-ahead margin of ``action`` (``>= 0``: some backup keeps
        ``R_safe`` over the horizon; a lower bound of it where the look-ahead's
        broad phase kept the action); ``None`` when the look-ahead did not run.
    """

    action: FloatArray
    nominal: FloatArray
    intervened: bool
    status: FilterStatus
    violation: float
    slack: FloatArray
    active: BoolArray
    backend: str
    fallback: str = ""
    backup_margin: float | None = None

    @property
    def infeasible(self) -> bool:
        """True when the rows and bounds could not all hold."""
        return self.status is FilterStatus.INFEASIBLE_RELAXED

    @classmethod
    def _unchecked(cls, **fields: Any) -> FilterResult:
        """Internal constructor for the solver's own results: a frozen
        dataclass's ``__init__`` costs a few microseconds per call, which is
        a sizeable part of one filtered env step."""
        out = object.__new__(cls)
        out.__dict__.update(fields)
        return out


@dataclass(frozen=True)
class BatchFilterResult:
    """Results of filtering ``N`` actions at once; fields as in :class:`FilterResult`.

    Attributes
    ----------
    action, nominal : ndarray, shape (N, n)
    intervened : ndarray of bool, shape (N,)
    status : ndarray of str, shape (N,)
        :class:`FilterStatus` values.
    violation : ndarray, shape (N,)
    slack : ndarray, shape (N, m)
    active : ndarray of bool, shape (N, m)
    backend : str
    fallback : ndarray of str, shape (N,), optional
        Per problem as :attr:`FilterResult.fallback`; ``None`` means all ``""``.
    backup_margin : ndarray, shape (N,), optional, [m]
        Per problem as :attr:`FilterResult.backup_margin`, NaN where the
        look-ahead did not run; ``None`` means it ran for none.
    """

    action: FloatArray
    nominal: FloatArray
    intervened: BoolArray
    status: NDArray[np.str_]
    violation: FloatArray
    slack: FloatArray
    active: BoolArray
    backend: str
    fallback: NDArray[np.str_] | None = None
    backup_margin: FloatArray | None = None

    def __len__(self) -> int:
        return int(self.action.shape[0])

    @property
    def infeasible(self) -> BoolArray:
        """Per problem, whether the rows and bounds could not all hold."""
        return np.asarray(self.status == FilterStatus.INFEASIBLE_RELAXED.value)

    def __getitem__(self, i: int) -> FilterResult:
        margin = None
        if self.backup_margin is not None:
            m = float(self.backup_margin[i])
            margin = None if math.isnan(m) else m
        return FilterResult._unchecked(
            action=self.action[i],
            nominal=self.nominal[i],
            intervened=bool(self.intervened[i]),
            status=_STATUS_BY_VALUE[str(self.status[i])],
            violation=float(self.violation[i]),
            slack=self.slack[i],
            active=self.active[i],
            backend=self.backend,
            fallback="" if self.fallback is None else str(self.fallback[i]),
            backup_margin=margin,
        )
