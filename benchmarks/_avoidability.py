"""Could any action have avoided a filtered collision? (:func:`classify`, for
``benchmarks/filter_safety.py --conditions wide``, :mod:`_conditions`.)

The collision's applied actions are replayed on the bare env from its seed,
then, from points shortly before the contact, each plan of :func:`_plans`
(held along-path commands, brake/throttle switches) is driven to the end of
the episode."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

#: Seconds before contact from which :func:`classify` tries its plans (and
#: the episode's start).
BACKOFFS_S = (0.5, 1.0, 2.0, 3.0, 5.0)
#: The along-path commands a plan holds: -1 the hardest brake, +1 full
#: throttle (``envs.drivers``' levels), in steps of 0.1.
COMMANDS = tuple(round(c, 1) for c in np.linspace(-1.0, 1.0, 21))
#: Switch plans: (first command, then, after [s]).
SWITCHES = ((-1.0, 1.0, 1.0), (-1.0, 1.0, 2.0), (1.0, -1.0, 1.0), (1.0, -1.0, 2.0))
#: [m] a vehicle this far behind its last position along its heading has
#: (re)appeared (the RampMerge family respawns hosts upstream); also
#: ``benchmarks/falsify.py``'s respawn audit.
JUMP = 10.0


Plan = tuple[str, Callable[[Any, Any], float]]


def _plans() -> list[Plan]:
    """(label, ``envs.drivers.Driver`` command) of every plan :func:`classify`
    tries: full brake and full throttle first (the likeliest escapes), then
    the other held commands, then the brake/throttle switches."""
    from envs.drivers import _level  # a held along-path command, as a driver

    order = (-1.0, 1.0, *(c for c in COMMANDS if abs(c) < 1.0))
    plans: list[Plan] = [(f"hold {c:+.1f}", _level(c)) for c in order]
    for first, then, after in SWITCHES:
        a, b = _level(first), _level(then)

        def command(d: Any, s: Any, a: Any = a, b: Any = b, t: float = after) -> float:
            return float(a(d, s) if d.t < t - 1e-9 else b(d, s))

        plans.append((f"{first:+.0f} for {after:g} s, then {then:+.0f}", command))
    return plans


def _rollout(
    env: Any,
    reset: dict[str, Any],
    prefix: list[np.ndarray],
    plan: Plan | None,
    states: list[Any] | None = None,
) -> tuple[int, bool]:
    """Replay ``prefix`` from ``env.reset(**reset)``, then drive ``plan``
    (a held command) until the episode ends: (its steps, whether it ended
    in contact or off the road). ``states`` collects the prefix's safety
    states, the reset's first."""
    from envs.drivers import Driver

    env.reset(**reset)
    steps, done, info = 0, False, {}
    if states is not None:
        states.append(env.unwrapped.safety_state())
    for a in prefix:
        _, _, term, trunc, info = env.step(a)
        steps, done = steps + 1, bool(term or trunc)
        if states is not None:
            states.append(env.unwrapped.safety_state())
        if done:
            break
    if plan is not None:
        driver = Driver(*plan)
        driver.reset(seed=0)
        while not done:
            action = driver(env.unwrapped.safety_state())
            _, _, term, trunc, info = env.step(action)
            steps, done = steps + 1, bool(term or trunc)
    return steps, bool(info.get("collision") or info.get("off_road"))


def span_s() -> float:
    """The default look-ahead's span [s]: ``horizon + TAIL``, the time ahead
    each of its plans is checked over."""
    from pcbf_filter import FilterConfig
    from pcbf_filter.lookahead import TAIL

    return float(FilterConfig().horizon) + float(TAIL)


def appeared_s(states: list[Any]) -> float | None:
    """Seconds [s] from the appearance of the vehicle nearest the ego in the
    last of ``states`` to that state: the last step it moved more than
    :data:`JUMP` metres backwards along its heading (a respawn). ``None``
    when it was there from the first state, or when the number of others
    changes between states (they have no identity then)."""
    if not states or states[-1].n_others == 0:
        return None
    if len({s.n_others for s in states}) > 1:
        return None
    last = states[-1]
    j = int(np.argmin(np.linalg.norm(last.p_others - last.p_ego, axis=1)))
    for k in range(len(states) - 1, 0, -1):
        before, after = states[k - 1], states[k]
        v = before.v_others[j]
        speed = float(np.hypot(*v))
        moved = float((after.p_others[j] - before.p_others[j]) @ v)
        if speed > 0.0 and moved < -JUMP * speed:
            return round((len(states) - 1 - k) * float(last.dt), 3)
    return None


def classify(
    env: Any, reset: dict[str, Any], actions: list[np.ndarray]
) -> dict[str, Any]:
    """Could any action have avoided the contact that ends ``actions``?

    1. Replay ``actions`` (the ones applied to the env, filter included) on
       the bare ``env`` from ``env.reset(**reset)``: the contact must come at
       the last one, else the verdict is ``"not reproduced"`` (counted as
       avoidable).
    2. From each back-off point, latest first (:data:`BACKOFFS_S` before the
       contact, then the episode's start), replay the actions up to it and
       drive each plan of :func:`_plans` to the episode's end (its time
       limit, the destination or a contact); the first that ends without
       contact (and on the road) makes the collision ``"avoidable"``.
    3. If none does, ``"unavoidable"``.

    The replays know the hosts' realised future (their noise, their
    reactions to the plan's ego), so "avoidable" is in hindsight: a stricter
    test of the filter than a causal policy faces. "Unavoidable" means that
    no plan of the search avoids it (held along-path commands and
    brake/throttle switches, no steering).

    Step 1 also finds when the vehicle in contact appeared, if it did
    during the episode (:func:`appeared_s`): one that appeared within the
    look-ahead's span before the contact was not in any state the filter
    planned from.

    Returns
    -------
    dict
        ``verdict``, ``contact_s`` (time of the contact [s]), ``appeared_s``
        (seconds from the appearance of the vehicle in contact to the
        contact, or ``None``), ``plans`` (how many were driven) and, if
        avoidable, ``from_step`` (the back-off point, steps from the start)
        and ``plan`` (its label).
    """
    states: list[Any] = []
    steps, contact = _rollout(env, reset, actions, None, states)
    dt = float(states[0].dt)
    out: dict[str, Any] = {
        "contact_s": round(len(actions) * dt, 3),
        "appeared_s": appeared_s(states),
        "plans": 0,
    }
    if not contact or steps != len(actions):
        return {**out, "verdict": "not reproduced"}
    points = sorted(
        {max(len(actions) - round(b / dt), 0) for b in BACKOFFS_S} | {0}, reverse=True
    )
    plans = _plans()
    for k in points:
        for plan in plans:
            out["plans"] += 1
            if not _rollout(env, reset, actions[:k], plan)[1]:
                return {**out, "verdict": "avoidable", "from_step": k, "plan": plan[0]}
    return {**out, "verdict": "unavoidable"}
