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
    env: Any, reset: dict[str, Any], prefix: list[np.ndarray], plan: Plan | None
) -> tuple[int, bool]:
    """Replay ``prefix`` from ``env.reset(**reset)``, then drive ``plan``
    (a held command) until the episode ends: (its steps, whether it ended
    in contact or off the road)."""
    from envs.drivers import Driver

    env.reset(**reset)
    steps, done, info = 0, False, {}
    for a in prefix:
        _, _, term, trunc, info = env.step(a)
        steps, done = steps + 1, bool(term or trunc)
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

    Returns
    -------
    dict
        ``verdict``, ``contact_s`` (time of the contact [s]), ``plans`` (how
        many were driven) and, if avoidable, ``from_step`` (the back-off
        point, steps from the start) and ``plan`` (its label).
    """
    steps, contact = _rollout(env, reset, actions, None)
    dt = float(env.unwrapped.safety_state().dt)
    out: dict[str, Any] = {"contact_s": round(len(actions) * dt, 3), "plans": 0}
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
