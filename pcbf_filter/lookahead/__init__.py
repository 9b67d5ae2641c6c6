"""Look-ahead backup check: does an action leave the ego a way to stay clear?

A CBF row only looks at the present instant. On a ramp the ego can get into a
state from which no admissible acceleration keeps ``R_safe``: beside a host,
with the path curving into its lane, or stopped where the next host passes
within ``R_safe``. This package predicts, for a candidate action held over one
control step ``state.dt``, what each *backup manoeuvre* does afterwards. A
backup drives the ego along its path at the hardest acceleration or braking the
action box allows until it reaches a *goal speed*, then holds that speed:

``"brake"``
    goal speed 0: brake to a stop and stand (brakes never reverse the ego);
``"hold"``
    goal the current speed (constant speed);
``"throttle"``
    goal ``state.speed_max``: full throttle;
``"match_j"``
    goal the predicted speed of other vehicle ``j``: slot in behind (or stay
    ahead of) it.

An action is *recoverable* when some backup keeps the margin ``m >= 0``
(:mod:`.sampled`, "Margin"). :func:`choose_action`, called by the filter for
the CBF-QP's action ``first``, runs the stages, one module each:

1. broad phase (:mod:`.broad_phase`): keep ``first`` where a lower bound of
   its brake margin from bounding volumes is ``>= 0``;
2. sampled check of ``first`` (:mod:`.sampled`): keep it where some backup's
   sampled margin is ``>= 0``;
3. replacement scan (:mod:`.scan`): the margins of candidates along the box's
   tangential range and the backups' own first actions;
4. refine (:mod:`.scan`): the recoverable candidate nearest ``first``, moved
   towards it while it stays recoverable;
5. ranking (:mod:`.ranking`) when nothing is recoverable (or the safest
   action is asked for): footprints apart first (:mod:`.footprint`), far
   followers left out, a longer tail, ties held for a second.

What the stages share: the ego's path, heading and limits (:mod:`.ego`), the
path and box geometry (:mod:`.geometry`) and the prediction of everything that
does not depend on the action (:mod:`.prediction`: the others' motion, noise
margins, unpredicted acceleration). Positions and velocities are complex
numbers ``x + iy`` throughout: every vector operation is one array operation
instead of two.
"""

from .choice import LookaheadChoice, backup_actions, choose_action, lookahead_margins
from .ego import tangential_action, tangential_range
from .prediction import ACCEL_HOLD, LATERAL_TAU, TAIL, backup_names
from .ranking import RANK_TAIL, YIELD_DECEL

__all__ = [
    "ACCEL_HOLD",
    "LATERAL_TAU",
    "RANK_TAIL",
    "TAIL",
    "YIELD_DECEL",
    "LookaheadChoice",
    "backup_actions",
    "backup_names",
    "choose_action",
    "lookahead_margins",
    "tangential_action",
    "tangential_range",
]
