"""The hosts' side of ``benchmarks/falsify.py``: the bounds a mode gives them
(:func:`bounds`, from the state the filter is told), their searched noise
(:func:`host_noise`, :func:`envelope`) and the wrappers that apply it with an
unreported acceleration after each env step (:class:`RampHosts` through the
RampMerge envs' snapshots, :class:`HighwayHosts` on highway-env's vehicles).
See ``falsify.py``'s docstring, "Modes" and "Per env"."""

from __future__ import annotations

import abc
import dataclasses
import math
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

NOISE_KNOTS = 4  # noise segments per host and axis
ACCEL_KNOTS = 4  # acceleration segments per host
OUTSIDE_FACTOR = 2.0
OUTSIDE_ACCEL = 1.0  # [m/s^2] outside's acceleration bound where accel_spread is 0


class Bounds(NamedTuple):
    """What a mode lets the hosts do, from the state the filter is given.

    ``radius``: bound on a whitened noise draw; ``window``: the longest run
    of draws bounded by ``radius sqrt(n)``; ``accel``: range of the
    unreported acceleration [m/s^2]; ``capped``: it stops at
    ``others_speed_max``; ``root``, ``mean``: per host, a square root of the
    declared noise covariance (k, 2, 2) and its mean (k, 2) [m/s]; ``dt`` [s].
    """

    radius: float
    window: int
    accel: tuple[float, float]
    capped: bool
    root: np.ndarray
    mean: np.ndarray
    dt: float


def horizon() -> float:
    """The default look-ahead's horizon [s]."""
    from pcbf_filter import FilterConfig

    return float(FilterConfig().horizon)


def span(dt: float) -> int:
    """Steps [of ``dt`` s] the default look-ahead sees ahead: ``horizon +
    TAIL``."""
    from pcbf_filter.lookahead import TAIL

    return math.ceil((horizon() + TAIL) / dt)


def bounds(state: Any, mode: str) -> Bounds:
    """The bounds of ``mode`` at ``state`` (module docstring, "Modes")."""
    from pcbf_filter import FilterConfig

    config = FilterConfig()
    within = mode == "within"
    spread = float(state.accel_spread)
    top = max(OUTSIDE_FACTOR * spread, OUTSIDE_ACCEL)
    lam, vec = np.linalg.eigh(state.cov_others)
    root = vec * np.sqrt(np.maximum(lam, 0.0))[:, None, :]
    return Bounds(
        radius=config.z * (1.0 if within else OUTSIDE_FACTOR),
        window=span(state.dt),
        accel=(0.0, spread) if within else (-top, top),
        capped=within,
        root=root,
        mean=np.asarray(state.mean_others, dtype=float),
        dt=float(state.dt),
    )


def envelope(u: np.ndarray, radius: float, window: int) -> np.ndarray:
    """The whitened draws ``u`` (T, 2), each shrunk in turn so that every run
    of ``n <= window`` consecutive draws sums to norm ``<= radius sqrt(n)``.

    1. Draw ``i`` is scaled by the largest ``lambda`` in ``[0, 1]`` that keeps
       every run ending with it within its bound: with ``c`` the sum of the
       ``n - 1`` draws before it, ``|c + lambda u_i| <= radius sqrt(n)``, the
       larger root of a quadratic in ``lambda``.
    2. ``lambda = 0`` always qualifies: the runs before it kept theirs
       (``|c| <= radius sqrt(n - 1)``), so the roots are real and positive.
    """
    out = np.zeros_like(u)
    prefix = np.zeros((len(u) + 1, 2))
    caps = (radius * radius) * np.arange(1, window + 1)
    for i, ui in enumerate(u):
        uu = float(ui @ ui)
        if uu > 0.0:
            n = min(i + 1, window)
            c = prefix[i] - prefix[i - n + 1 : i + 1][::-1]
            b = c @ ui
            disc = b * b - uu * (np.einsum("ij,ij->i", c, c) - caps[:n])
            lam = (np.sqrt(np.maximum(disc, 0.0)) - b) / uu
            out[i] = ui * min(1.0, float(lam.min()))
        prefix[i + 1] = prefix[i] + out[i]
    return out


def _segments(knots: np.ndarray, steps: int) -> np.ndarray:
    """Piecewise constant: knot ``j`` of ``K`` (axis 1) holds for steps
    ``[j steps / K, (j + 1) steps / K)``."""
    k = knots.shape[1]
    return knots[:, np.arange(steps) * k // steps]


def host_noise(frac: np.ndarray, steps: int, b: Bounds) -> np.ndarray:
    """The hosts' whitened noise draws (k, steps, 2) from their knots.

    1. Knots: ``frac`` (fractions in ``[-1, 1]``) times ``b.radius``, each
       shrunk to norm ``<= b.radius``.
    2. Held piecewise constant over the steps, then :func:`envelope`.
    """
    k = len(b.mean)
    knots = frac.reshape(k, NOISE_KNOTS, 2) * b.radius
    norm = np.linalg.norm(knots, axis=-1, keepdims=True)
    knots = knots * np.minimum(1.0, b.radius / np.maximum(norm, 1e-300))
    per_step = _segments(knots, steps)
    return np.stack([envelope(u, b.radius, b.window) for u in per_step])


class HostPerturbation(gym.Wrapper[Any, Any, Any, Any], metaclass=abc.ABCMeta):
    """The searched host plan, applied within the bounds of ``mode``.

    After each reset the bounds are read from the env's ``safety_state()``
    and the plan drawn: ``noise`` (k, steps, 2) whitened draws
    (:func:`host_noise`), ``accel_plan`` (k, steps) [m/s^2]. Subclasses apply
    them, :meth:`_begin` after the reset and :meth:`_apply` after each step
    that does not end the episode; ``applied`` keeps, per such step, the
    accelerations (k,) applied.

    Parameters
    ----------
    env : gym.Env
    parts : dict
        The vector's blocks (:meth:`Space.split`).
    mode : {"within", "outside"}
    steps : int
        The episode's length the plan spans.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        parts: dict[str, np.ndarray],
        mode: str,
        steps: int,
    ) -> None:
        super().__init__(env)
        self.parts, self.mode, self.steps = parts, mode, steps
        self.applied: list[np.ndarray] = []

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        state = self.env.unwrapped.safety_state()
        self.bounds = b = bounds(state, self.mode)
        self.noise = host_noise(self.parts["noise"], self.steps, b)
        k = state.n_others
        frac = self.parts.get("accel", np.zeros(k * ACCEL_KNOTS))
        accel = b.accel[0] + frac.reshape(k, ACCEL_KNOTS) * (b.accel[1] - b.accel[0])
        self.accel_plan = _segments(accel, self.steps)
        self.applied, self._i = [], 0
        return self._begin(obs, info)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if not (terminated or truncated):
            obs = self._apply(self._i, obs)
        self._i += 1
        return obs, reward, terminated, truncated, info

    def _accel(self, i: int) -> np.ndarray:
        """Step ``i``'s accelerations (k,), a new array: the plan's, within:
        at most what takes each host to its ``others_speed_max`` in one step."""
        a = self.accel_plan[:, i].copy()
        if self.bounds.capped and a.any():
            state = self.env.unwrapped.safety_state()
            room = state.others_speed_max - np.linalg.norm(state.v_others, axis=1)
            a = np.minimum(a, np.maximum(room, 0.0) / state.dt)
        return a

    def _begin(self, obs: Any, info: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
        """After the reset: the start is the env's own (its config's)."""
        return obs, info

    @abc.abstractmethod
    def _apply(self, i: int, obs: Any) -> Any:
        """After step ``i``: apply its part of the plan, return the observation."""


class RampHosts(HostPerturbation):
    """RampMerge family: start and noise through the env's snapshot, the
    acceleration through it after each step."""

    def _begin(self, obs: Any, info: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
        """The searched start (:func:`ramp_start`) and, in the snapshot's noise
        buffer (a row per step), the hosts' columns ``mean + root u``."""
        base = self.env.unwrapped
        snap = base.get_state()
        ego, hosts = ramp_start(base, self.parts)
        b, steps = self.bounds, min(self.steps, len(snap.noise))
        eps = b.mean[:, None] + np.einsum("kab,ktb->kta", b.root, self.noise[:, :steps])
        noise = snap.noise.copy()
        noise[:steps, 2:] = eps.transpose(1, 0, 2).reshape(steps, -1)
        snap = dataclasses.replace(
            snap, ego=ego, hosts=hosts, host_integrators=np.zeros(len(hosts)),
            noise=noise, noise_index=0,
        )  # fmt: skip
        return base.reset(options={"state": snap})

    def _apply(self, i: int, obs: Any) -> Any:
        """Add step ``i``'s acceleration along each host's heading: its
        speed gains ``a dt``, its position ``a dt^2 / 2``."""
        a = self._accel(i)
        self.applied.append(a)
        if not a.any():
            return obs
        base, dt = self.env.unwrapped, self.bounds.dt
        snap = base.get_state()
        hosts = snap.hosts.copy()
        speed = np.linalg.norm(hosts[:, 2:], axis=1, keepdims=True)
        heading = np.where(
            speed > 1e-6, hosts[:, 2:] / np.maximum(speed, 1e-6), [1.0, 0.0]
        )
        hosts[:, :2] += (0.5 * a * dt * dt)[:, None] * heading
        hosts[:, 2:] += (a * dt)[:, None] * heading
        obs, _ = base.reset(options={"state": dataclasses.replace(snap, hosts=hosts)})
        return obs


def ramp_start(base: Any, p: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Ego ``(x, y, vx, vy)`` and hosts (k, 4) of a RampMerge start, as the
    config defines its distribution.

    1. The ego at arc length ``ego_s`` with speed ``ego_v`` along its path.
    2. The contested host reaches the merge point at ``T_ft - w + host_t (T_cs
       - T_ft + 2 w)``: ``T_ft``, ``T_cs`` the ego's arrival times at full
       throttle and at constant speed, ``w`` the contest window.
    3. The hosts behind and ahead of it at the gaps ``gaps``, all at the
       config's host speed.

    Over the searched ranges every host starts more than ``r_safe + 4`` m
    from the ego, as the env's own starts do (the ego starts on the ramp,
    over 30 m beside the main lane); one beyond the destination respawns at
    the first step, as the env's own starts respawn it.
    """
    from envs.ramp_merge.config import KMH

    c, g = base.config, base.geometry
    s0, v0 = float(p["ego_s"][0]), float(p["ego_v"][0])
    x, y, tx, ty = g.point(s0)
    dist = g.s_merge - s0
    t_ft = (math.sqrt(v0 * v0 + 2.0 * c.u_max * dist) - v0) / c.u_max
    t_cs, w = dist / v0, c.contest_window
    t_host = t_ft - w + float(p["host_t"][0]) * (t_cs - t_ft + 2.0 * w)
    k = c.n_hosts
    j0 = min(int(p["contested"][0]), k - 1) if k > 1 else 0
    gaps = p.get("gaps", np.zeros(0))
    xs = np.empty(k)
    xs[j0] = g.x_merge - c.host_speed_kmh * KMH * t_host
    for j in range(j0 + 1, k):
        xs[j] = xs[j - 1] - gaps[j - 1]
    for j in range(j0 - 1, -1, -1):
        xs[j] = xs[j + 1] + gaps[j]
    hosts = np.zeros((k, 4))
    hosts[:, 0], hosts[:, 2] = xs, c.host_speed_kmh * KMH
    return np.array([x, y, v0 * tx, v0 * ty]), hosts


class HighwayHosts(HostPerturbation):
    """HighwayRampMerge-v0: noise and acceleration applied to highway-env's
    host vehicles after each step (the env's own noise is off)."""

    def _apply(self, i: int, obs: Any) -> Any:
        """Move each host that has not crashed by ``eps dt + a dt^2 / 2``
        (``eps = mean + root u``, ``a`` along its heading), its speed by
        ``a dt``; the observation again."""
        base, b = self.env.unwrapped, self.bounds
        a = self._accel(i)
        eps = b.mean + np.einsum("kab,kb->ka", b.root, self.noise[:, i])
        for j, host in enumerate(base.hosts):
            if host.crashed:
                a[j] = 0.0
                continue
            h = np.array([math.cos(host.heading), math.sin(host.heading)])
            host.position = host.position + eps[j] * b.dt + 0.5 * a[j] * b.dt**2 * h
            host.speed = host.speed + a[j] * b.dt
        self.applied.append(a)
        return base.observation_type.observe()
