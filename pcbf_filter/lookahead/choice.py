"""The look-ahead's entry points: :func:`choose_action` (the procedure of the
package docstring), :func:`lookahead_margins` and :func:`backup_actions`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..state import SafetyState
from ..validation import FloatArray, positive_scalar
from . import sampled
from .broad_phase import brake_bound
from .prediction import _Prediction
from .ranking import rank
from .scan import candidates, refine


@dataclass(frozen=True)
class LookaheadChoice:
    """Outcome of :func:`choose_action`.

    Attributes
    ----------
    action : ndarray, shape (n,)
        The action to apply.
    backup : str
        The backup whose prediction certifies ``action`` (or, when none does,
        keeps the largest margin).
    margin : float, [m]
        ``max_b m(action, b)``; ``>= 0`` means recoverable. Where the broad
        phase kept the action, its lower bound of the brake backup's margin
        (``backup`` is then ``"brake"``).
    replaced : bool
        Whether ``action`` differs from the candidate that was checked first.
    """

    action: FloatArray
    backup: str
    margin: float
    replaced: bool


def backup_actions(state: SafetyState) -> FloatArray:
    """First-step actions of the backups at ``state``, shape (3 + k, n_a), in
    :func:`~pcbf_filter.lookahead.backup_names` order."""
    return _Prediction(state, 0.0, 0.0, 1.0, 1.0, 0.0).backup_actions()


def lookahead_margins(
    state: SafetyState,
    actions: Any,
    *,
    r_safe: float,
    z: float,
    horizon: float,
    step: float,
    margin: float,
    held_for: float = 0.0,
    accel_spread: float | None = None,
) -> FloatArray:
    """Margins ``m(c, b)`` [m] of candidate actions (the sampled check, see
    :mod:`~pcbf_filter.lookahead.sampled`).

    Parameters
    ----------
    state : SafetyState
        The current state (its ``path``, ``accel_others`` and ``speed_max`` are
        used).
    actions : array_like, shape (C, n_a)
        Candidate actions (clipped to the state's action bounds).
    r_safe : float, [m]
    z : float
        ``Phi^-1(eta)``: the one-sided quantile of the noise margin.
    horizon, step : float, [s]
        Prediction horizon and sampling step after the first control step.
    margin : float, [m]
        Extra distance required beyond ``r_safe`` and the noise margin.
    held_for : float, default 0.0, [s]
        How much longer than the first control step each candidate's
        acceleration along the path is kept before the backups start (the
        ego never reverses and never exceeds ``state.speed_max`` meanwhile).
    accel_spread : float or None, default None, [m/s^2]
        Overrides ``state.accel_spread`` (:mod:`~pcbf_filter.lookahead.prediction`,
        "Unpredicted acceleration").

    Returns
    -------
    ndarray, shape (C, 3 + k)
        Columns in :func:`~pcbf_filter.lookahead.backup_names` order; ``+inf``
        when there are no others.
    """
    held = positive_scalar("held_for", held_for, allow_zero=True)
    if accel_spread is not None:
        accel_spread = positive_scalar("accel_spread", accel_spread, allow_zero=True)
    pred = _Prediction(state, r_safe, z, horizon, step, margin, accel_spread)
    acts = np.atleast_2d(np.asarray(actions, dtype=np.float64))
    return sampled.evaluate(pred, acts, held_for=held)[0]


def choose_action(
    state: SafetyState,
    first: Any,
    *,
    r_safe: float,
    z: float,
    horizon: float,
    step: float,
    margin: float,
    safest: bool = False,
    accel_spread: float | None = None,
) -> LookaheadChoice:
    """Keep ``first`` if it is recoverable, else the recoverable action
    nearest to it, else (or with ``safest``) the action the ranking chooses.

    1. Broad phase: keep ``first`` where the lower bound of its brake margin
       is ``>= 0`` (:func:`~pcbf_filter.lookahead.broad_phase.brake_bound`).
    2. Sampled check: keep ``first`` where some backup's margin is ``>= 0``.
    3. Replacement scan: the margins of the candidates
       (:func:`~pcbf_filter.lookahead.scan.candidates`).
    4. Refine: the recoverable candidate nearest ``first``, moved towards it
       while it stays recoverable (:func:`~pcbf_filter.lookahead.scan.refine`).
    5. Ranking, when no candidate is recoverable: footprints ``margin`` apart
       first, then the largest margin (:func:`~pcbf_filter.lookahead.ranking.rank`).

    Parameters
    ----------
    state : SafetyState
    first : array_like, shape (n_a,)
        The action to check first (the CBF-QP's).
    r_safe, z, horizon, step, margin
        As in :func:`lookahead_margins`.
    safest : bool
        Skip steps 1, 2 and 4: the ranking's choice outright (what an
        infeasible QP asks for: its least-violating action says nothing about
        the next seconds).
    accel_spread : float or None, default None, [m/s^2]
        Overrides ``state.accel_spread``.

    Returns
    -------
    LookaheadChoice
    """
    pred = _Prediction(state, r_safe, z, horizon, step, margin, accel_spread)
    first = np.asarray(first, dtype=np.float64).reshape(-1)
    if not safest:
        # 1. (~78 % of a PCBFWrapper step on RampMerge-v0, uniform_random.)
        bound = brake_bound(pred, first)
        if bound >= 0.0:
            return LookaheadChoice(first, "brake", bound, False)
        m0 = sampled.margins(pred, first[None])[0]  # 2.
        best0 = int(m0.argmax())
        if m0[best0] >= 0.0:
            return LookaheadChoice(first, pred.names[best0], float(m0[best0]), False)
    cands = candidates(pred, first)  # 3.
    m = sampled.margins(pred, cands)
    dist = np.linalg.norm(cands - first, axis=1)
    ok = m.max(axis=1) >= 0.0
    if ok.any() and not safest:  # 4.
        i = int(np.argmin(np.where(ok, dist, np.inf)))
        a_best, m_best = refine(pred, first, cands[i], m[i])
        b = int(np.argmax(m_best))
        return LookaheadChoice(np.array(a_best), pred.names[b], float(m_best[b]), True)
    i, b = rank(pred, state, cands, dist, margin)  # 5.
    replaced = bool(np.any(cands[i] != first))
    return LookaheadChoice(np.array(cands[i]), pred.names[b], float(m[i, b]), replaced)
