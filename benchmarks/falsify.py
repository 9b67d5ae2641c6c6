"""Falsify the default filter: the closest approach a search finds behind it.

As safety-critical driving software is tested: a search over everything the
filter does not decide, within the bounds it assumes, for the episode that
comes closest to a collision behind ``sb3_ext.PCBFWrapper(env)`` (the default
``FilterConfig``: order-2 rows and the look-ahead guard).

1. A vector per env and mode (:func:`space`): the ego's actions (``KNOTS``
   knots per action dimension, linearly interpolated over the episode, in the
   action box), the episode's start within the env config's own ranges, and
   the hosts' velocity noise and unreported acceleration (piecewise constant,
   ``NOISE_KNOTS`` and ``ACCEL_KNOTS`` segments per host).
2. One episode per vector (:func:`episode`); a wrapper (:class:`RampHosts`,
   :class:`HighwayHosts`) applies the host part within the mode's bounds,
   which it reads from the env's ``safety_state()``: what the filter is told.
3. Its objective (:class:`Closeness`): the smallest footprint gap over the
   episode [m] (the separating-axis gap of the rectangles, <= 0 when they
   overlap) minus ``W_INSIDE`` times the time inside R_safe [s]; the host of
   that closest approach is audited against the assumptions
   (:func:`needed_spread`, :func:`outside_reason`).
4. scipy's ``differential_evolution`` minimises it: ``--budget`` episodes per
   env and mode, seeded by ``--seed``, each generation evaluated in ``--jobs``
   processes (deferred updating: the same result for any ``--jobs``).
5. The best vector is replayed behind the filter (it must give the search's
   objective again) and without it, for contrast.
6. The episodes earlier searches found to collide within the assumptions
   (:data:`KNOWN`, a regression corpus: a search need not find them again)
   are replayed behind today's filter (:func:`known_cases`).

Modes, the bounds on the hosts:

``within`` (the filter's assumptions)
    each searched noise draw of a host, whitened by the covariance the env
    declares, has norm <= z = Phi^-1(eta), and every run of n consecutive
    draws up to the look-ahead's span (``horizon + TAIL``) sums to at most
    ``z sqrt(n)`` (:func:`envelope`); a host's unreported acceleration lies in
    ``[0, accel_spread]`` along its heading and stops at ``others_speed_max``.
``outside``
    twice that noise bound; an unreported acceleration of either sign up to
    ``max(2 accel_spread, OUTSIDE_ACCEL)``, without the speed cap.

Per env. RampMerge-v0, RampMerge2D-v0, RampMergeMulti-v0: the start (ego
start and speed, host speed 20-60 km/h, the contested host's arrival time
within the config's contest window, the gaps) and the hosts' noise go in
through the env's snapshot (``get_state`` / ``reset(options={"state": s})``,
the host columns of its noise buffer replaced), an acceleration through the
snapshot after each step (their ``accel_spread`` is 0: outside only).
HighwayRampMerge-v0: the start through the config (ranges collapsed to the
searched point: host speeds 15-30 m/s), the env's own noise off
(``host_perturbation_sigma=0``, the declared model kept with ``host_noise``)
and the searched noise and acceleration applied to highway-env's host vehicles
after each step. SumoRampMerge-v0: the start through the config and the SUMO
seed; the hosts are SUMO's own drivers (the declared ``accel_spread`` is the
bound measured from them, ``benchmarks/sumo_spread.py``); outside, the env
declares half of it. The ego's own velocity noise is the env's seeded draws.

Usage::

    python benchmarks/falsify.py [--budget 800] [--envs RampMerge-v0,...]
        [--modes within,outside] [--seed 0] [--jobs 1] [--name falsify]
    python benchmarks/falsify.py --replay [--envs ...] [--modes ...]

Writes ``benchmarks/results/NAME.json`` and prints :func:`section`;
``--replay`` replays the best vectors of that file and prints them.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from contextlib import nullcontext
from pathlib import Path
from typing import Any, NamedTuple

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _avoidability import JUMP  # [m] a host this far back has respawned
from _common import RESULTS, ROOT, run_meta, table, write_result
from _falsify_hosts import (
    ACCEL_KNOTS,
    NOISE_KNOTS,
    OUTSIDE_ACCEL,
    OUTSIDE_FACTOR,
    HighwayHosts,
    HostPerturbation,
    RampHosts,
    horizon,
    span,
)
from _falsify_hosts import Bounds as Bounds  # the hosts' part, re-exported
from _falsify_hosts import envelope as envelope
from _falsify_hosts import ramp_start as ramp_start

RAMP_ENVS = ("RampMerge-v0", "RampMerge2D-v0", "RampMergeMulti-v0")
ENVS = (*RAMP_ENVS, "HighwayRampMerge-v0", "SumoRampMerge-v0")
MODES = ("within", "outside")
KNOTS = 8  # ego action knots over the episode, per action dimension
W_INSIDE = 0.05  # [m per s] weight of the time inside R_safe in the objective
FAR = 100.0  # [m] gaps beyond it count as FAR (no host near)
SPREAD_TOL = 1e-3  # [m/s^2, m/s] rounding allowed in the audit of a host
RAMP_HOST_KMH = (20.0, 60.0)  # host speeds filter_safety validates RampMerge at
HIGHWAY_HOST_SPEED = (15.0, 30.0)  # [m/s] and HighwayRampMerge-v0 at
TRAFFIC_SEEDS = 1000  # SumoRampMerge-v0: episode seeds the search picks from
MIN_POPULATION = 5
GENERATIONS = 8  # the population is budget / GENERATIONS (at most 2 x dims)
#: Step 6's corpus: each case's env, mode, episode seed and vector, and the
#: run that found it.
KNOWN = ROOT / "benchmarks" / "falsify_known.json"


class Space(NamedTuple):
    """The search box of one env and mode: named blocks of the vector.

    ``blocks`` are ``(name, size, low, high)`` in the vector's order;
    ``steps`` the episode length the knots span, ``n_actions`` the action
    dimension.
    """

    env_id: str
    mode: str
    steps: int
    n_actions: int
    blocks: tuple[tuple[str, int, float, float], ...]

    @property
    def bounds(self) -> list[tuple[float, float]]:
        """One ``(low, high)`` per entry of the vector."""
        return [(lo, hi) for _, n, lo, hi in self.blocks for _ in range(n)]

    def split(self, x: Any) -> dict[str, np.ndarray]:
        """The vector ``x`` cut into its named blocks."""
        out, i = {}, 0
        for name, n, _, _ in self.blocks:
            out[name] = np.asarray(x[i : i + n], dtype=float)
            i += n
        return out

    def actions(self, x: Any) -> np.ndarray:
        """The ego's action at each step (steps, n_actions): the knots
        linearly interpolated over the episode."""
        knots = self.split(x)["action"].reshape(KNOTS, self.n_actions)
        t = np.linspace(0.0, 1.0, self.steps)
        grid = np.linspace(0.0, 1.0, KNOTS)
        cols = [np.interp(t, grid, knots[:, d]) for d in range(self.n_actions)]
        return np.stack(cols, axis=1).astype(np.float32)


def space(env_id: str, mode: str) -> Space:
    """Step 1: the search box of ``env_id`` in ``mode``.

    1. A probe episode's start gives the action dimension, the hosts and the
       declared ``accel_spread``.
    2. Blocks: the action knots in ``[-1, 1]``; the env's start parameters
       (:func:`_start_blocks`); except on SUMO, the hosts' noise knots as
       fractions of the noise bound in ``[-1, 1]`` and, where the mode allows
       an acceleration, its knots as fractions of its range in ``[0, 1]``.
    """
    import envs  # noqa: F401

    env = gym.make(env_id)
    env.reset(seed=0)
    state = env.unwrapped.safety_state()
    n_a = int(env.action_space.shape[0])
    steps = env.spec.max_episode_steps or env.unwrapped.cfg.max_steps
    blocks = [("action", KNOTS * n_a, -1.0, 1.0), *_start_blocks(env)]
    env.close()
    if env_id != "SumoRampMerge-v0":
        k = state.n_others
        blocks.append(("noise", k * NOISE_KNOTS * 2, -1.0, 1.0))
        if mode == "outside" or state.accel_spread > 0.0:
            blocks.append(("accel", k * ACCEL_KNOTS, 0.0, 1.0))
    return Space(env_id, mode, int(steps), n_a, tuple(blocks))


def _start_blocks(env: gym.Env[Any, Any]) -> list[tuple[str, int, float, float]]:
    """The start parameters of ``env`` and their ranges (its config's, the
    host speeds the filter is validated at)."""
    base = env.unwrapped
    env_id = env.spec.id
    if env_id in RAMP_ENVS:
        c = base.config
        out = [("ego_s", 1, *c.ego_start_range), ("ego_v", 1, *c.ego_speed_range)]
        out += [("host_kmh", 1, *RAMP_HOST_KMH), ("host_t", 1, 0.0, 1.0)]
        if c.n_hosts > 1:
            out += [("contested", 1, 0.0, float(c.n_hosts))]
            out += [("gaps", c.n_hosts - 1, *c.host_gap_range)]
        return out
    if env_id == "HighwayRampMerge-v0":
        c = base.cfg
        width = c.host_spawn_range[1] - c.host_spawn_range[0]
        gap_max = width / max(c.n_hosts - 1, 1)
        out = [("ego_s", 1, *c.ego_start_range), ("ego_v", 1, *c.ego_speed_range)]
        out += [("host_v", 1, *HIGHWAY_HOST_SPEED), ("host_x", 1, 0.0, 1.0)]
        return [*out, ("host_gap", 1, c.host_min_gap, gap_max)]
    c = base.config
    out = [("ego_s", 1, *c.ego_start_range), ("ego_v", 1, *c.ego_speed_range)]
    out += [("flow_scale", 1, *c.host_flow_scale), ("warmup", 1, *c.warmup_range)]
    return [*out, ("traffic", 1, 0.0, float(TRAFFIC_SEEDS))]


def make(sp: Space, x: Any) -> tuple[gym.Env[Any, Any], HostPerturbation | None]:
    """Step 2's env for the vector ``x``: the env with the start's config,
    behind its host wrapper (none on SUMO), and that wrapper."""
    import envs  # noqa: F401

    p = sp.split(x)
    if sp.env_id in RAMP_ENVS:
        env = gym.make(sp.env_id, host_speed_kmh=float(p["host_kmh"][0]))
        ramp = RampHosts(env, p, sp.mode, sp.steps)
        return ramp, ramp
    if sp.env_id == "HighwayRampMerge-v0":
        env = gym.make(sp.env_id, **_highway_kwargs(p))
        highway = HighwayHosts(env, p, sp.mode, sp.steps)
        return highway, highway
    return gym.make(sp.env_id, **_sumo_kwargs(p, sp.mode)), None


def _point(p: dict[str, np.ndarray], name: str) -> tuple[float, float]:
    """A config range collapsed to the searched value ``p[name]``."""
    v = float(p[name][0])
    return (v, v)


def _highway_kwargs(p: dict[str, np.ndarray]) -> dict[str, Any]:
    """HighwayRampMerge-v0's config at the searched start: the hosts at
    ``host_gap`` spacing from ``host_x`` (a fraction of the spawn range that
    leaves room for them; 1 um of slack for the config's check), the env's
    noise off and its model still declared."""
    from envs.highway_merge.config import HighwayRampMergeConfig

    c = HighwayRampMergeConfig()
    gap, (lo, hi) = float(p["host_gap"][0]), c.host_spawn_range
    row = (c.n_hosts - 1) * gap
    x0 = lo + float(p["host_x"][0]) * max(hi - lo - row, 0.0)
    return {
        "ego_start_range": _point(p, "ego_s"),
        "ego_speed_range": _point(p, "ego_v"),
        "host_speed_range": _point(p, "host_v"),
        "host_spawn_range": (x0, x0 + row + 1e-6),
        "host_min_gap": gap,
        "host_perturbation_sigma": 0.0,
        "host_noise": c.host_perturbation_sigma,
    }


def _sumo_kwargs(p: dict[str, np.ndarray], mode: str) -> dict[str, Any]:
    """SumoRampMerge-v0's config at the searched start; outside, the env
    declares ``1 / OUTSIDE_FACTOR`` of its measured spread."""
    kw: dict[str, Any] = {
        "ego_start_range": _point(p, "ego_s"),
        "ego_speed_range": _point(p, "ego_v"),
        "host_flow_scale": _point(p, "flow_scale"),
        "warmup_range": _point(p, "warmup"),
    }
    if mode == "outside":
        from envs.sumo.config import SumoRampMergeConfig

        kw["host_accel_spread"] = (
            SumoRampMergeConfig().host_accel_spread / OUTSIDE_FACTOR
        )
    return kw


def _episode_seed(p: dict[str, np.ndarray], seed: int) -> int:
    """The env's reset seed: ``seed``, on SUMO plus the searched traffic
    seed (SUMO's own ``--seed`` is drawn from it)."""
    traffic = p.get("traffic")
    return seed if traffic is None else seed + min(int(traffic[0]), TRAFFIC_SEEDS - 1)


def footprint_gaps(state: Any, heading: tuple[float, float]) -> np.ndarray:
    """Separating-axis gap [m] of the ego's footprint (along ``heading``) to
    each other vehicle's (along its velocity; any orientation when it
    stands): :func:`pcbf_filter.lookahead.footprint.rect_clearance`, the
    filter's own footprint test."""
    from pcbf_filter.lookahead.footprint import rect_clearance

    length, width = state.footprint
    out = np.empty(state.n_others)
    rel = state.p_others - state.p_ego
    for j, (p, v) in enumerate(zip(rel.tolist(), state.v_others.tolist(), strict=True)):
        speed = math.hypot(*v)
        known = speed > 1e-6
        ox, oy = (v[0] / speed, v[1] / speed) if known else (1.0, 0.0)
        out[j] = rect_clearance(
            p[0], p[1], heading[0], heading[1], ox, oy, known, length, width
        )
    return out


def needed_spread(v: np.ndarray, a: np.ndarray, dt: float, steps: int) -> list[float]:
    """How much harder than the look-ahead predicts one vehicle accelerated
    [m/s^2]: ``[faster, braking]``, the largest and the smallest
    ``(v(s + t) - v_pred(s, t)) / t`` along its heading at ``s``, over the
    steps ``s`` of its velocities ``v`` (T, 2) and reported accelerations
    ``a`` (T, 2), ``t`` up to ``steps`` steps of ``dt`` ahead.

    1. From step ``s`` the predicted speed is ``|v_s| + a_s min(t, hold)``
       (``a_s`` along the heading, ``hold`` = ``ACCEL_HOLD`` or until it stops),
       as :mod:`pcbf_filter.lookahead.prediction` predicts it.
    2. ``faster <= accel_spread`` keeps every position within the spread's
       ``0.5 accel_spread t^2`` of the prediction (the speeds integrate to
       it); ``braking < 0``: it braked harder than reported (not covered).
    """
    from pcbf_filter.lookahead import ACCEL_HOLD

    speed = np.linalg.norm(v, axis=1)
    h = v / np.maximum(speed, 1e-9)[:, None]
    along = np.einsum("ij,ij->i", a, h)
    stop = speed / np.maximum(-along, 1e-12)
    hold = np.where(along < 0.0, np.minimum(ACCEL_HOLD, stop), ACCEL_HOLD)
    faster = braking = 0.0
    for n in range(1, min(steps, len(v) - 1) + 1):
        t = n * dt
        pred = speed[:-n] + along[:-n] * np.minimum(t, hold[:-n])
        need = (np.einsum("ij,ij->i", v[n:], h[:-n]) - pred) / t
        faster, braking = (
            max(faster, float(need.max())),
            min(braking, float(need.min())),
        )
    return [faster, braking]


class Closeness:
    """Step 3: how close an episode came, one state after another.

    Per step: the footprint gap to each other vehicle (:func:`footprint_gaps`,
    the ego's heading its velocity's while it moves), the env's
    ``info["min_distance"]``, ``info["cost"]`` (inside R_safe) and
    ``info["collision"]``. With ``track`` (hosts in a fixed order), for the
    host of the closest approach: whether it respawned (turned up ``JUMP``
    behind its last position along its heading) within the look-ahead's
    :func:`span` before, which no prediction made before could know of, and
    what its motion up to then needed (:func:`needed_spread` over the
    look-ahead's horizon; how far it got above ``others_speed_max`` [m/s]).
    """

    def __init__(self, state: Any, track: bool) -> None:
        self.track, self.dt = track, float(state.dt)
        self.heading = (1.0, 0.0)
        self._turn(state.v_ego)
        self.gap, self.dist, self.inside, self.collision = FAR, math.inf, 0, False
        self.steps, self.closest_step, self.closest_host = 0, 0, -1
        self.respawn_step = np.full(state.n_others, -math.inf)
        self.states = [state]

    def _turn(self, v: np.ndarray) -> None:
        speed = math.hypot(*v.tolist())
        if speed > 0.5:
            self.heading = (float(v[0]) / speed, float(v[1]) / speed)

    def add(self, state: Any, info: dict[str, Any]) -> None:
        """The state after one more step and that step's ``info``."""
        self.steps += 1
        self._turn(state.v_ego)
        if self.track:
            last = self.states[-1]
            dv = np.linalg.norm(last.v_others, axis=1)
            ahead = np.einsum("ij,ij->i", state.p_others - last.p_others, last.v_others)
            self.respawn_step[ahead < -JUMP * np.maximum(dv, 1e-9)] = self.steps
            self.states.append(state)
        gaps = footprint_gaps(state, self.heading)
        if gaps.size and gaps.min() < self.gap:
            self.closest_host = j = int(gaps.argmin())
            self.gap, self.closest_step = float(gaps[j]), self.steps
        self.dist = min(self.dist, float(info["min_distance"]))
        self.inside += int(info["cost"] > 0.0)
        self.collision |= bool(info["collision"])

    def summary(self) -> dict[str, Any]:
        """The episode's figures and its objective (module docstring, step 3)."""
        out = {
            "objective": self.gap - W_INSIDE * self.inside * self.dt,
            "min_gap_m": self.gap,
            "min_distance_m": self.dist,
            "inside_steps": self.inside,
            "collision": self.collision,
            "steps": self.steps,
            "closest_step": self.closest_step,
            "closest_respawned": None,
            "closest_host_spread": None,
            "closest_host_over_cap": None,
        }
        j = self.closest_host
        if self.track and j >= 0:
            out["closest_respawned"] = bool(
                self.closest_step - self.respawn_step[j] <= span(self.dt)
            )
            states = self.states[: self.closest_step + 1]
            v = np.array([s.v_others[j] for s in states])
            a = np.array([s.accel_others[j] for s in states])
            cap = np.array([s.others_speed_max[j] for s in states])
            steps = round(horizon() / self.dt)
            out["closest_host_spread"] = needed_spread(v, a, self.dt, steps)
            over = np.linalg.norm(v, axis=1) - cap
            out["closest_host_over_cap"] = max(0.0, float(over.max()))
        return out


def episode(sp: Space, x: Any, seed: int, filtered: bool) -> dict[str, Any]:
    """Steps 2-3: one episode of the vector ``x``, behind the default filter
    or unfiltered.

    1. The env of ``x`` (:func:`make`), reset with ``seed``.
    2. The ego's actions (:meth:`Space.actions`) until the episode ends, each
       state into a :class:`Closeness`.
    3. Its summary, the spread the env declared and, with a host plan, the
       bounds used and the extremes of what was applied.
    """
    from sb3_ext import PCBFWrapper

    env, hosts = make(sp, x)
    try:
        if filtered:
            env = PCBFWrapper(env)
        env.reset(seed=_episode_seed(sp.split(x), seed))
        base = env.unwrapped
        start = base.safety_state()
        close = Closeness(start, track=hosts is not None)
        for action in sp.actions(x):
            _, _, terminated, truncated, info = env.step(action)
            close.add(base.safety_state(), info)
            if terminated or truncated:
                break
        out = close.summary()
        out["declared_spread"] = float(start.accel_spread)
        if hosts is not None:
            out.update(_applied(hosts, close.steps))
        return out
    finally:
        env.close()


def _applied(hosts: HostPerturbation, steps: int) -> dict[str, Any]:
    """The host plan's bounds and the extremes of what it applied over
    ``steps`` steps: the largest whitened noise draw, the acceleration range."""
    b = hosts.bounds
    accel = np.concatenate([np.zeros(1), *hosts.applied])
    drawn = np.linalg.norm(hosts.noise[:, :steps], axis=-1)
    return {
        "noise_bound": b.radius,
        "accel_bound": list(b.accel),
        "noise_max": float(drawn.max(initial=0.0)),
        "accel_applied": [float(accel.min()), float(accel.max())],
    }


class Objective(NamedTuple):
    """Step 3 as the search calls it: the objective of ``x`` behind the
    filter (picklable, for the worker processes)."""

    space: Space
    seed: int

    def __call__(self, x: Any) -> float:
        return float(episode(self.space, x, self.seed, filtered=True)["objective"])


def _cpu() -> float:
    """CPU time [s] of this process and its finished children (the
    ``--jobs`` workers once their pool is shut down)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def falsify(
    env_id: str, mode: str, budget: int, seed: int, jobs: int
) -> dict[str, Any]:
    """Steps 1-5 for one env and mode.

    1. The box (:func:`space`); a population of ``budget / GENERATIONS``
       vectors (at least ``MIN_POPULATION``, at most twice the dimensions),
       first drawn as a Latin hypercube seeded by ``seed``.
    2. ``differential_evolution`` for as many whole generations as the budget
       holds, without polishing (every evaluation is an episode).
    3. The best vector replayed behind the filter and unfiltered.
    """
    from scipy.optimize import differential_evolution
    from scipy.stats import qmc

    t0, cpu0 = time.perf_counter(), _cpu()
    sp = space(env_id, mode)
    lo, hi = np.array(sp.bounds).T
    pop = max(MIN_POPULATION, min(2 * len(lo), budget // GENERATIONS))
    init = qmc.scale(qmc.LatinHypercube(d=len(lo), rng=seed).random(pop), lo, hi)
    with ProcessPoolExecutor(jobs) if jobs > 1 else nullcontext() as pool:
        res = differential_evolution(
            Objective(sp, seed), sp.bounds, maxiter=budget // pop - 1, init=init,
            rng=seed, polish=False, tol=0.0, updating="deferred",
            workers=1 if pool is None else pool.map,
        )  # fmt: skip
    return {
        "env_id": env_id,
        "mode": mode,
        "seed": seed,
        "population": pop,
        "evaluations": int(res.nfev),
        "objective": float(res.fun),
        "x": res.x.tolist(),
        "params": {k: v.tolist() for k, v in sp.split(res.x).items()},
        "best": episode(sp, res.x, seed, filtered=True),
        "unfiltered": episode(sp, res.x, seed, filtered=False),
        "wall_s": time.perf_counter() - t0,
        "cpu_s": _cpu() - cpu0,
    }


def _bounds_cell(b: dict[str, Any]) -> str:
    """What the hosts were allowed: noise [sd] and acceleration [m/s^2]."""
    if "noise_bound" not in b:
        return f"SUMO's drivers, spread {b['declared_spread']:.2f}"
    lo, hi = b["accel_bound"]
    accel = "0" if lo == hi else f"{lo:g} .. {hi:g}"
    return f"noise {b['noise_bound']:.2f} sd, accel {accel}"


def _applied_cell(b: dict[str, Any]) -> str:
    if "noise_bound" not in b:
        return "-"
    lo, hi = b["accel_applied"]
    return f"noise {b['noise_max']:.2f} sd, accel {lo:.2f} .. {hi:.2f}"


def outside_reason(b: dict[str, Any]) -> str | None:
    """Why the host of an episode's closest approach ``b`` was outside the
    filter's assumptions, or None: it respawned just before, or its motion
    needed more than the declared spread, or it drove above its desired
    speed (SUMO's hosts are not audited: their spread is measured). Braking
    harder than reported is left to the reader (``closest_host_spread[1]``):
    outside the assumptions for a leader, expected of a yielding follower."""
    if b["closest_respawned"]:
        return "a respawned host"
    need = b["closest_host_spread"]
    if need is not None and need[0] > b["declared_spread"] + SPREAD_TOL:
        return f"its host needed a spread of {need[0]:.2f}"
    if need is not None and b["closest_host_over_cap"] > SPREAD_TOL:
        return "its host above its desired speed"
    return None


def _collision_cell(r: dict[str, Any], b: dict[str, Any]) -> str:
    if not b["collision"]:
        return "no"
    reason = outside_reason(b)
    if reason is None:
        return "**yes**" if r["mode"] == "within" else "yes"
    return f"yes ({reason})"


def _host_cell(b: dict[str, Any]) -> str:
    need = b["closest_host_spread"]
    return "-" if need is None else f"{need[0]:.2f} / {need[1]:.2f}"


def _row(r: dict[str, Any]) -> list[Any]:
    b, u = r["best"], r["unfiltered"]
    return [
        r["env_id"],
        r["mode"],
        _bounds_cell(b),
        _applied_cell(b),
        r["evaluations"],
        f"{b['min_gap_m']:.2f}",
        f"{b['min_distance_m']:.2f}",
        b["inside_steps"],
        _host_cell(b),
        _collision_cell(r, b),
        f"{u['min_gap_m']:.2f}, {'yes' if u['collision'] else 'no'}",
        f"{r['wall_s']:.0f} / {r['cpu_s']:.0f}",
    ]


def known_cases(env_ids: list[str], modes: list[str]) -> list[dict[str, Any]]:
    """Step 6: the cases of :data:`KNOWN` of ``env_ids`` and ``modes``, each
    with its episode behind today's filter (``best``)."""
    out = []
    for c in json.loads(KNOWN.read_text())["cases"]:
        if c["env_id"] in env_ids and c["mode"] in modes:
            sp = space(c["env_id"], c["mode"])
            best = episode(sp, c["x"], c["seed"], filtered=True)
            out.append(
                {**{k: c[k] for k in ("env_id", "mode", "found_by")}, "best": best}
            )
    return out


def _known(result: dict[str, Any]) -> list[str]:
    """A line per replayed known case: still a defect, or now clear."""
    lines = []
    for c in result.get("known", []):
        b, where = c["best"], f"{c['env_id']} ({c['mode']}, found by `{c['found_by']}`)"
        if b["collision"] and outside_reason(b) is None:
            lines.append(
                f"**Known defect, still there: a collision within the assumptions "
                f"on {where}**, replayed from `benchmarks/falsify_known.json` "
                "(docs/filter.md names its mechanism)."
            )
        else:
            lines.append(f"Known case {where}: now clear, gap {b['min_gap_m']:.2f} m.")
    return lines


def _verdict(result: dict[str, Any]) -> list[str]:
    """The defects: collisions within the assumptions (with the command that
    replays them) and replays that did not reproduce the search."""
    name = result["meta"]["name"]
    named = "" if name == "falsify" else f" --name {name}"
    lines, defects = [], 0
    for r in result["runs"]:
        b, env_id = r["best"], r["env_id"]
        if r["mode"] == "within" and b["collision"] and outside_reason(b) is None:
            defects += 1
            lines.append(
                f"**Defect: a collision within the assumptions on {env_id}** "
                f"(step {b['closest_step']}); replay: `python benchmarks/falsify.py "
                f"--replay --envs {env_id} --modes within{named}` (vector and "
                f"seed in `benchmarks/results/{name}.json`)."
            )
        if b["objective"] != r["objective"]:
            lines.append(
                f"**The replay of {env_id} ({r['mode']}) gave objective "
                f"{b['objective']!r}, the search {r['objective']!r}.**"
            )
    if not defects:
        lines.insert(0, "The search found no collision within the assumptions.")
    return [*(f"- {line}" for line in [*lines, *_known(result)]), ""]


def section(result: dict[str, Any]) -> str:
    """The benchmark's part of docs/results.md, from its JSON ``result``."""
    head = ["env", "mode", "hosts allowed [sd, m/s^2]", "hosts applied"]
    head += ["episodes", "closest gap [m]", "centre distance [m]"]
    head += ["steps inside R_safe", "its host needed [m/s^2]", "collision"]
    head += ["unfiltered: gap [m], collision"]
    head += ["wall / CPU [s]"]
    wall = sum(r["wall_s"] for r in result["runs"])
    cpu = sum(r["cpu_s"] for r in result["runs"])
    return "\n".join(
        [
            f"`{result['meta']['command']}`: differential evolution over the "
            f"ego's actions ({KNOTS} knots), the start within each env's "
            "configured ranges and the hosts' velocity noise and unreported "
            "acceleration, for the smallest footprint gap (the separating-axis "
            "gap of the rectangles, <= 0 when they touch) behind the default "
            f"filter, less {W_INSIDE:g} m per second inside R_safe. *within*: "
            "each host's noise draws within z = Phi^-1(eta) standard deviations "
            "of its declared model and every run of n draws within z sqrt(n) "
            "over the look-ahead's span, an unreported acceleration from 0 to "
            "`accel_spread` along the heading up to the host's desired speed "
            "(SumoRampMerge-v0: SUMO's own drivers, whose declared spread is "
            "measured from them); *outside*: twice the noise, up to "
            f"max(2 `accel_spread`, {OUTSIDE_ACCEL:g}) of either sign (SUMO: the "
            "env declares half the measured spread). *its host needed*: for the "
            "host of the closest approach, the spread its speeds needed against "
            "every look-ahead prediction up to then / its braking beyond the "
            "reported (< 0: harder); a collision counts as within the "
            "assumptions unless that host needed more than the declared spread, "
            "drove above its desired speed or respawned within the look-ahead's "
            "span (harder braking is shown, not counted: a follower braking for "
            "the ego is assumed, a leader braking harder than it reports is "
            "not). The best episode of each search is replayed without the "
            f"filter, for contrast. In all {wall / 60:.0f} min wall, "
            f"{cpu / 60:.0f} min CPU.",
            "",
            *table(head, [_row(r) for r in result["runs"]], "llllrrrrrlrr"),
            "",
            *_verdict(result),
        ]
    )


def replay(path: Path, env_ids: list[str], modes: list[str]) -> str:
    """:func:`section` of the runs of ``path`` of ``env_ids`` and ``modes``,
    each best vector replayed behind the filter and unfiltered (its verdict
    names a replay that differs from the search)."""
    result = json.loads(path.read_text())
    runs = []
    for r in result["runs"]:
        if r["env_id"] in env_ids and r["mode"] in modes:
            sp = space(r["env_id"], r["mode"])
            best = episode(sp, r["x"], r["seed"], filtered=True)
            runs.append(
                {**r, "best": best, "unfiltered": episode(sp, r["x"], r["seed"], False)}
            )
    return section({**result, "runs": runs})


def code_version() -> str:
    """The commit the filter, envs and wrappers ran at (a replay needs the
    same code), and whether they had uncommitted changes."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    git = ["git", "-C", str(root)]
    head = subprocess.run(
        [*git, "rev-parse", "--short", "HEAD"],
        capture_output=True,
        text=True,
        check=False,
    )
    if head.returncode:
        return "unknown (not a git checkout)"
    dirty = subprocess.run(
        [*git, "diff", "--quiet", "HEAD", "--", "pcbf_filter", "envs", "sb3_ext"],
        check=False,
    ).returncode
    return head.stdout.strip() + (" with uncommitted changes" if dirty else "")


def _checked(args: argparse.Namespace) -> tuple[list[str], list[str]]:
    """The env ids and modes of ``args``; bad options raise naming them."""
    from pcbf_filter.validation import choice, int_at_least, integer

    int_at_least("--budget", args.budget, MIN_POPULATION)
    int_at_least("--jobs", args.jobs, 1)
    integer("--seed", args.seed, low=0)
    env_ids = [choice("--envs", e.strip(), ENVS) for e in args.envs.split(",")]
    modes = [choice("--modes", m.strip(), MODES) for m in args.modes.split(",")]
    return env_ids, modes


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--budget", type=int, default=800, help="episodes per env and mode")
    p.add_argument("--envs", default=",".join(ENVS))
    p.add_argument("--modes", default=",".join(MODES))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--name", default="falsify", help="the result file, NAME.json")
    p.add_argument("--out", type=Path, default=RESULTS)
    p.add_argument("--replay", action="store_true", help="replay NAME.json's runs")
    args = p.parse_args(argv)
    env_ids, modes = _checked(args)
    path = args.out / f"{args.name}.json"
    if args.replay:
        print(replay(path, env_ids, modes))
        return 0
    meta = {**run_meta("falsify", argv), "name": args.name, "budget": args.budget}
    meta["code"] = code_version()
    runs = [
        falsify(e, m, args.budget, args.seed, args.jobs) for e in env_ids for m in modes
    ]
    result = {"meta": meta, "runs": runs, "known": known_cases(env_ids, modes)}
    write_result(path, result)
    print(section(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
