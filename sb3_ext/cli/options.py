"""What the ``pcbf`` sub-commands share: option parsing and checks.

A library's :class:`~pcbf_filter.errors.InvalidArgumentError` names its
argument; inside :func:`options` it becomes a :class:`~sb3_ext.cli.CLIError`
naming the option instead (``timesteps`` -> ``--timesteps``).

:mod:`pcbf_filter` (scipy, osqp) is imported inside the functions, so that
``pcbf --help`` stays fast.
"""

from __future__ import annotations

import argparse
import contextlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from . import CLIError

__all__ = [
    "FLAGS",
    "add_filter_args",
    "add_model_args",
    "check_algo",
    "check_env",
    "check_json_path",
    "check_out",
    "describe_filter",
    "filter_settings",
    "json_option",
    "net_arch",
    "options",
    "seeds",
]

#: Library argument names -> the option that sets them.
FLAGS = {
    "algo": "--algo",
    "algos": "--algos",
    "env": "--env",
    "seed": "--seed",
    "seeds": "--seeds",
    "timesteps": "--timesteps",
    "episodes": "--episodes",
    "seed_base": "--seed-base",
    "jobs": "--jobs",
    "algo_kwargs": "--algo-kwargs",
    "start_states": "--start-states",
    "env_kwargs": "--env-kwargs",
    "policy_kwargs": "--net-arch",
    "net_arch": "--net-arch",
    "checkpoint_every": "--checkpoint-every",
    "resume": "--resume",
    "model": "MODEL",
    "alpha": "--alpha",
    "alpha1": "--alpha1",
    "alpha2": "--alpha2",
    "eta": "--eta",
    "dt": "--filter-dt",
    "r_safe": "--r-safe",
    "order": "--filter-order",
    "lookahead": "--lookahead",
}


@contextlib.contextmanager
def options(**rename: str) -> Iterator[None]:
    """Turn a library's InvalidArgumentError into a CLIError naming the option
    (``rename`` overrides :data:`FLAGS`, e.g. ``algo="--algos"``)."""
    from pcbf_filter.errors import InvalidArgumentError

    try:
        yield
    except InvalidArgumentError as exc:
        flag = rename.get(exc.argument) or FLAGS.get(exc.argument, exc.argument)
        text = str(exc)
        prefix = f"{exc.argument}: "
        text = text[len(prefix) :] if text.startswith(prefix) else text
        raise CLIError(f"{flag}: {text}") from exc


def json_option(name: str, text: str | None) -> dict[str, Any]:
    """The JSON object ``text`` of option ``name`` (``{}`` if not given)."""
    if text is None:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CLIError(f"{name}: not valid JSON ({exc.msg} at char {exc.pos})") from exc
    if not isinstance(value, dict):
        raise CLIError(f"{name}: expected a JSON object, got {type(value).__name__}")
    return value


def net_arch(text: str | None) -> dict[str, Any]:
    """``--net-arch 64,64`` as ``policy_kwargs`` (``{}`` if not given)."""
    if not text:
        return {}
    try:
        sizes = [int(s) for s in text.split(",") if s.strip()]
    except ValueError as exc:
        raise CLIError(
            f"--net-arch: expected comma-separated ints, got {text!r}"
        ) from exc
    if not sizes:
        raise CLIError(f"--net-arch: expected positive layer sizes, got {text!r}")
    from pcbf_filter.validation import int_at_least

    with options():
        return {"net_arch": [int_at_least("net_arch", s, 1) for s in sizes]}


def seeds(text: str) -> tuple[int, ...]:
    """``--seeds``: a count ``N`` (seeds ``0..N-1``) or a list ``a,b,c``."""
    try:
        if "," in text:
            return tuple(int(s) for s in text.split(",") if s.strip())
        n = int(text)
    except ValueError as exc:
        raise CLIError(
            f"--seeds: expected a count N or a list a,b,c; got {text!r}"
        ) from exc
    from pcbf_filter.validation import int_at_least

    with options():
        return tuple(range(int_at_least("seeds", n, 1)))


def filter_settings(args: argparse.Namespace, base: Any = None) -> Any:
    """Filter settings from the options; unset options keep ``base``'s values
    (the defaults, or what a saved model was trained with)."""
    import dataclasses

    from sb3_ext.experiments.config import FilterSettings

    chosen = {
        key: value
        for key, value in (
            ("alpha", args.alpha),
            ("eta", args.eta),
            ("dt", args.filter_dt),
            ("r_safe", args.r_safe),
            ("order", args.filter_order),
            ("alpha1", args.alpha1),
            ("alpha2", args.alpha2),
            ("lookahead", args.lookahead),
        )
        if value is not None
    }
    return dataclasses.replace(base or FilterSettings(), **chosen)


def describe_filter(settings: Any) -> str:
    """One line naming the filter's form and parameters."""
    s = settings
    rows = (
        f"order-1 rows (alpha={s.alpha:g}, dt={s.dt:g})"
        if s.order == 1
        else f"order-2 rows (alpha1={s.alpha1:g}, alpha2={s.alpha2:g})"
    )
    return f"PCBF ({rows}, eta={s.eta:g}, look-ahead {s.lookahead})"


def add_filter_args(p: argparse.ArgumentParser) -> None:
    """The PCBF filter's options (unset: ``FilterConfig``'s defaults)."""
    g = p.add_argument_group(
        "PCBF filter (pcbf_filter.FilterConfig; the paper's: --filter-order 1 "
        "--lookahead off)"
    )
    g.add_argument(
        "--filter-order", type=int, choices=(1, 2), help="barrier order (default 2)"
    )
    g.add_argument(
        "--lookahead",
        choices=("off", "fallback", "guard"),
        help="look-ahead backup check (default guard)",
    )
    g.add_argument("--alpha", type=float, help="order-1 CBF gain [1/s] (default 0.75)")
    g.add_argument("--alpha1", type=float, help="order-2 gain [1/s] (default 6)")
    g.add_argument("--alpha2", type=float, help="order-2 gain [1/s] (default 6)")
    g.add_argument("--eta", type=float, help="confidence level (default 0.99)")
    g.add_argument(
        "--filter-dt", type=float, help="order-1 time unit dt [s] (default 0.01)"
    )
    g.add_argument("--r-safe", type=float, help="R_safe [m] (default 8)")


def add_model_args(p: argparse.ArgumentParser) -> None:
    """``--net-arch`` and ``--env-kwargs``."""
    p.add_argument("--net-arch", help="hidden layer sizes, e.g. 64,64")
    p.add_argument("--env-kwargs", help="JSON object of gym.make keywords")


def check_json_path(text: str | None) -> Path | None:
    """``--json FILE``: create its folder now, so a bad path fails before the
    evaluation rather than after it."""
    if text is None:
        return None
    path = Path(text)
    if path.is_dir():
        raise CLIError(f"--json: {text!r} is a directory")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CLIError(f"--json: cannot write to {text!r} ({exc.strerror})") from exc
    return path


def check_out(path: Path) -> Path:
    """``--out DIR`` created and writable."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".pcbf_write_probe"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise CLIError(
            f"--out: cannot write to {str(path)!r} ({exc.strerror})"
        ) from exc
    return path


def check_env(env_id: str) -> str:
    """``--env``: a registered Gymnasium id (highway-env's ids too: it
    registers them when imported, so an id not yet known imports it first)."""
    import gymnasium as gym

    from sb3_ext.experiments.config import check_env_id

    if isinstance(env_id, str) and env_id not in gym.registry:
        with contextlib.suppress(ImportError):
            import highway_env  # noqa: F401
    try:
        return check_env_id(env_id)
    except ValueError as exc:
        raise CLIError(f"--env: {exc}".replace("--env: env: ", "--env: ")) from exc


def check_algo(name: str, flag: str = "--algo") -> str:
    """``--algo`` (or ``flag``): the registry key of an algorithm."""
    from sb3_ext.experiments.config import algo_spec

    with options(algo=flag):
        return algo_spec(name).name
