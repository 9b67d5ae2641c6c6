"""Saved-state starts: rollouts that begin where the merge is contested.

The paper trains on short rollouts (100 trajectories x 20 steps per epoch)
"sampled from various initial states, similar to MBPO". From the env's ordinary
reset a 20-step (2 s) rollout never reaches the merge: the ego starts 80-90 m
up the ramp. :class:`StartStateSampler` therefore draws each training episode's
start from a mixture of

* **saved states** -- snapshots of states visited in earlier rollouts
  (MBPO's pool of real states), kept in a ring buffer of ``capacity``;
* the **approach-and-merge distribution** (:meth:`StartStateSampler.region_state`):
  the ego on the last part of the ramp or just past the merge point, and the
  hosts placed so that one of them reaches the ego's (constant-speed) position
  within the rollout, so every such rollout is a merge conflict;
* the env's **ordinary reset** (so the early approach seen in evaluation is
  trained on too).

:class:`SavedStateStarts` is the ``gym.Wrapper`` that resets from these starts
and records visited states into the sampler. Only the training env is wrapped;
evaluation always uses the env's ordinary reset. It works with the RampMerge
family (``get_state()`` / ``reset(options={"state": s})``).
"""

from __future__ import annotations

from typing import Any, NamedTuple, SupportsFloat

import gymnasium as gym
import numpy as np

from envs.ramp_merge import RampMergeEnv, RampMergeState
from pcbf_filter.errors import InvalidArgumentError, InvalidTypeError
from pcbf_filter.validation import (
    instance,
    int_at_least,
    integer,
    positive_scalar,
    real,
    real_pair,
)

__all__ = ["SavedStateStarts", "StartStateSampler", "with_start_states"]


class _RegionDraw(NamedTuple):
    """One draw of :meth:`StartStateSampler.region_state`."""

    clearance: float  # [m] the ego's distance to the nearest host
    ego: np.ndarray  # (4,) x, y, vx, vy
    hosts: np.ndarray  # (k, 4)
    merged: bool  # the ego starts past the merge point


class StartStateSampler:
    """Where training episodes start: saved states, the merge region, or reset.

    Parameters
    ----------
    capacity : int, default 10_000
        Saved states kept (oldest dropped first). States are stored without
        their noise stream (~0.5 kB each); a start draws a fresh one.
    p_saved : float, default 0.5
        Probability of starting from a uniformly drawn saved state (once any is
        saved; before that the remaining sources share its mass).
    p_reset : float, default 0.2
        Probability of the env's ordinary reset. The rest,
        ``1 - p_saved - p_reset``, is :meth:`region_state`.
    ego_s_range : (float, float), default (-30.0, 5.0), [m]
        Ego arc position relative to the merge point. The ramp's last ~31 m run
        within 8 m of the host lane, so this is the region where a host can be
        inside R_safe.
    ego_speed_range : (float, float), default (5.0, 12.0), [m/s]
        Ego speed along its path.
    conflict_time_range : (float, float), default (0.0, 2.0), [s]
        When the contested host passes the ego's constant-speed position; 2 s is
        a 20-step rollout at the env's dt = 0.1 s.
    host_offset : float, default 8.0, [m]
        Uniform longitudinal offset in ``[-host_offset, host_offset]`` of that
        passing point (a host exactly on the ego's path would be a collision
        course, one R_safe off a near miss).

    Notes
    -----
    The sampler holds no random generator: :meth:`sample` takes one, so one
    sampler (one pool of saved states) can serve several envs of a
    ``DummyVecEnv``, each with its own seeded generator (with ``SubprocVecEnv``
    every process has its own copy of the pool).
    """

    def __init__(
        self,
        capacity: int = 10_000,
        p_saved: float = 0.5,
        p_reset: float = 0.2,
        ego_s_range: tuple[float, float] = (-30.0, 5.0),
        ego_speed_range: tuple[float, float] = (5.0, 12.0),
        conflict_time_range: tuple[float, float] = (0.0, 2.0),
        host_offset: float = 8.0,
        start_margin: float = 4.0,
    ) -> None:
        self.capacity = int_at_least("capacity", capacity, 1)
        self.p_saved = real("p_saved", p_saved, low=0, high=1)
        self.p_reset = real("p_reset", p_reset, low=0, high=1)
        if self.p_saved + self.p_reset > 1.0:
            raise InvalidArgumentError(
                "p_reset", f"p_saved + p_reset must be <= 1, got {p_saved} + {p_reset}"
            )
        self.ego_s_range = real_pair("ego_s_range", ego_s_range)
        self.ego_speed_range = real_pair("ego_speed_range", ego_speed_range, low=0.0)
        self.conflict_time_range = real_pair(
            "conflict_time_range", conflict_time_range, low=0.0
        )
        self.host_offset = positive_scalar("host_offset", host_offset, allow_zero=True)
        self.start_margin = positive_scalar(
            "start_margin", start_margin, allow_zero=True
        )
        self._states: list[RampMergeState] = []
        self._next = 0  # ring position once the buffer is full

    def __len__(self) -> int:
        return len(self._states)

    def add(self, state: RampMergeState) -> None:
        """Save one visited state (its noise stream is dropped)."""
        instance("state", state, RampMergeState, "a RampMergeState")
        if state.has_stream:
            state = state.without_stream()
        if len(self._states) < self.capacity:
            self._states.append(state)
        else:
            self._states[self._next] = state
            self._next = (self._next + 1) % self.capacity

    def clear(self) -> None:
        """Forget all saved states."""
        self._states.clear()
        self._next = 0

    def sample(
        self, env: gym.Env[Any, Any], rng: np.random.Generator
    ) -> tuple[str, RampMergeState | None]:
        """Draw the next start.

        Parameters
        ----------
        env : gym.Env
            A RampMerge env (``env.unwrapped`` is used).
        rng : numpy.random.Generator

        Returns
        -------
        source : {"saved", "region", "reset"}
        state : RampMergeState or None
            None for ``"reset"`` (the env's ordinary reset).
        """
        base = _ramp_merge(env, "env")
        p_saved = self.p_saved if self._states else 0.0
        p_reset = self.p_reset
        if p_saved == 0.0 and self.p_saved > 0.0:
            # Nothing saved yet: the other two sources keep their proportions.
            rest = 1.0 - self.p_saved
            p_reset = self.p_reset / rest if rest > 0.0 else 0.0
        u = float(rng.uniform())
        if u < p_saved:
            return "saved", self._states[int(rng.integers(len(self._states)))]
        if u < p_saved + p_reset:
            return "reset", None
        return "region", self.region_state(base, rng)

    def region_state(
        self, env: RampMergeEnv, rng: np.random.Generator, max_tries: int = 1000
    ) -> RampMergeState:
        """A start from the approach-and-merge distribution (see the class doc).

        The ego is placed on its path at ``s_merge + U(ego_s_range)`` with speed
        ``U(ego_speed_range)`` along the tangent. With ``tau =
        U(conflict_time_range)`` and ``x_c`` the x of the ego's path position
        after driving ``tau`` at constant speed, a random host ("contested",
        as in the env's reset) is put at ``x_c + U(-host_offset, host_offset) -
        v_host tau`` on the lane centre at the hosts' target speed; the others
        follow at the env's ``host_gap_range``, and a host beyond the
        destination goes behind the last one (as a respawn would). Draws whose
        ego starts within ``r_safe + start_margin`` of a host are redrawn (up to
        ``max_tries``, then the draw with the largest clearance is kept). The
        distribution is therefore the one above conditioned on that clearance
        (most draws are rejected: a host starts near the merge, so ``max_tries``
        must be generous).
        """
        tries = max(int(max_tries), 1)
        enough = env.config.r_safe + self.start_margin
        best = self._region_draw(env, rng)
        for _ in range(tries - 1):
            if best.clearance > enough:
                break
            best = max(best, self._region_draw(env, rng), key=lambda d: d.clearance)
        k = env.config.n_hosts
        return RampMergeState(
            n_hosts=k,
            action_mode=env.config.action_mode,
            ego=best.ego,
            hosts=best.hosts,
            host_integrators=np.zeros(k),
            steps=0,
            merged=bool(best.merged),
            collided=False,
            rng_state=None,
            noise=None,
            noise_index=0,
        )

    def _region_draw(self, env: RampMergeEnv, rng: np.random.Generator) -> _RegionDraw:
        """One draw of :meth:`region_state`'s distribution, before the
        clearance condition."""
        c, g, k = env.config, env.geometry, env.config.n_hosts
        v_host = c.host_speed_kmh / 3.6
        s0 = g.s_merge + float(rng.uniform(*self.ego_s_range))
        v0 = float(rng.uniform(*self.ego_speed_range))
        x, y, tx, ty = g.point(s0)
        ego = np.array([x, y, v0 * tx, v0 * ty])
        tau = float(rng.uniform(*self.conflict_time_range))
        x_c = g.point(s0 + v0 * tau)[0]
        hosts = np.zeros((k, 4))
        hosts[:, 0] = self._host_xs(env, rng, x_c, v_host * tau)
        hosts[:, 2] = v_host
        d = float(np.min(np.hypot(hosts[:, 0] - ego[0], hosts[:, 1] - ego[1])))
        return _RegionDraw(d, ego, hosts, s0 >= g.s_merge)

    def _host_xs(
        self, env: RampMergeEnv, rng: np.random.Generator, x_c: float, travel: float
    ) -> np.ndarray:
        """The hosts' x [m]: a random (contested) one ``travel`` before
        ``x_c + U(-host_offset, host_offset)``, the others at the env's
        ``host_gap_range`` around it, one beyond the destination behind the
        last (as a respawn would put it)."""
        c, g, k = env.config, env.geometry, env.config.n_hosts
        contested = int(rng.integers(k))
        gaps = rng.uniform(*c.host_gap_range, size=max(k - 1, 1))
        xs = np.zeros(k)
        xs[contested] = (
            x_c + float(rng.uniform(-self.host_offset, self.host_offset)) - travel
        )
        for j in range(contested + 1, k):  # behind the contested host
            xs[j] = xs[j - 1] - gaps[j - 1]
        for j in range(contested - 1, -1, -1):  # ahead of it
            xs[j] = xs[j + 1] + gaps[j]
        for j in range(k):
            if xs[j] >= g.x_dest:
                xs[j] = xs.min() - float(rng.uniform(*c.host_gap_range))
        return xs


def _ramp_merge(env: gym.Env[Any, Any], argument: str) -> RampMergeEnv:
    return instance(
        argument,
        env.unwrapped,
        RampMergeEnv,
        "a RampMerge env (saved-state starts need get_state / "
        "reset(options={'state': s}))",
    )


class SavedStateStarts(
    gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs
):
    """Reset from :class:`StartStateSampler` starts; save visited states into it.

    Wrap the *training* env outside its ``TimeLimit`` (so the limit counts from
    each start)::

        sampler = StartStateSampler()
        env = SavedStateStarts(gym.make("RampMerge-v0", max_episode_steps=20), sampler)
        model = PPO("MlpPolicy", env, seed=0)   # or SAPORM(..., start_states=sampler)

    Parameters
    ----------
    env : gym.Env
        A RampMerge env (possibly wrapped).
    sampler : StartStateSampler
        Shared pool and distribution; several wrappers may share one.
    save_every : int, default 1
        Save every ``save_every``-th non-terminal state visited (0: never).

    Notes
    -----
    ``reset(seed=s)`` seeds the wrapper's generator, which then draws each
    start and the seed of the env's noise stream for that episode, so a seeded
    run is reproducible (SB3 passes the algorithm's seed to the first reset).
    ``reset(options={"state": ...})`` restores that state and bypasses the
    sampler. The reset info carries ``"start_state"``: ``"saved"``,
    ``"region"``, ``"reset"`` or ``"given"``.
    """

    def __init__(
        self, env: gym.Env[Any, Any], sampler: StartStateSampler, save_every: int = 1
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, sampler=sampler, save_every=save_every
        )
        gym.Wrapper.__init__(self, env)
        _ramp_merge(env, "env")
        self.sampler = instance(
            "sampler", sampler, StartStateSampler, "a StartStateSampler"
        )
        self.save_every = integer("save_every", save_every, low=0)
        self._rng = np.random.default_rng()
        self._steps = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._steps = 0
        if options is not None and "state" in options:
            obs, info = self.env.reset(seed=seed, options=options)
            return obs, {**info, "start_state": "given"}
        source, state = self.sampler.sample(self.env, self._rng)
        env_seed = int(self._rng.integers(2**32))
        if state is not None:
            options = {**(options or {}), "state": state}
        obs, info = self.env.reset(seed=env_seed, options=options)
        return obs, {**info, "start_state": source}

    def step(
        self, action: Any
    ) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        if self.save_every and not terminated and self._steps % self.save_every == 0:
            self.sampler.add(self.env.unwrapped.get_state(with_stream=False))  # type: ignore[attr-defined]
        return obs, reward, terminated, truncated, info


def with_start_states(env: Any, sampler: StartStateSampler | None) -> Any:
    """``env`` whose episodes start from ``sampler`` (an algorithm's env argument).

    Parameters
    ----------
    env : str, gym.Env or VecEnv
        A str is made with :func:`gymnasium.make`; a gym env is wrapped in
        :class:`SavedStateStarts` (unless it already is); a VecEnv must already
        have every sub-env wrapped (e.g. ``make_vec_env(id,
        wrapper_class=SavedStateStarts, wrapper_kwargs={"sampler": s})``).
    sampler : StartStateSampler or None
        None returns ``env`` unchanged.

    Raises
    ------
    TypeError
        For a VecEnv whose sub-envs are not wrapped, or a non-RampMerge env.
    """
    if sampler is None:
        return env
    instance("start_states", sampler, StartStateSampler, "a StartStateSampler or None")
    from stable_baselines3.common.vec_env import VecEnv

    if isinstance(env, VecEnv):
        if not all(env.env_is_wrapped(SavedStateStarts)):
            raise InvalidTypeError(
                "start_states",
                "wrap each sub-env of the VecEnv in SavedStateStarts "
                "(make_vec_env(..., wrapper_class=SavedStateStarts, "
                "wrapper_kwargs={'sampler': sampler})) or pass a gym env / id",
            )
        return env
    if isinstance(env, str):
        env = gym.make(env)
    wrapper: Any = env
    while isinstance(wrapper, gym.Wrapper):
        if isinstance(wrapper, SavedStateStarts):
            if wrapper.sampler is not sampler:
                raise InvalidArgumentError(
                    "start_states", "env already resets from another sampler"
                )
            return env
        wrapper = wrapper.env
    return SavedStateStarts(env, sampler)
