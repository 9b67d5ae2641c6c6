"""rl-baselines3-zoo (``rl_zoo3``) integration.

The zoo picks an algorithm from its ``rl_zoo3.utils.ALGOS`` dict (``--algo``
choices); :func:`register` adds SAPORM to it as ``"saporm"``. The entry point

``python -m sb3_ext.zoo train --algo saporm --env RampMerge-v0 [rl_zoo3 options]``

registers SAPORM and the project's envs, fills in ``-conf`` with the shipped
``sb3_ext/hyperparams/<algo>.yml`` when it is not given, and runs
``rl_zoo3.train`` (``enjoy`` runs ``rl_zoo3.enjoy`` the same way). PPO, SAC and
TRPO need no registration: ``python -m rl_zoo3.train --algo ppo --env
RampMerge-v0 --gym-packages envs -conf sb3_ext/hyperparams/ppo.yml``. See
docs/zoo.md. Needs the ``zoo`` extra (``pip install pcbf-sb3[zoo]``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from importlib import resources
from pathlib import Path

__all__ = ["COMMANDS", "ZOO_NAME", "hyperparams_path", "main", "register"]

#: SAPORM's key in ``rl_zoo3.utils.ALGOS``.
ZOO_NAME = "saporm"
#: Sub-commands of ``python -m sb3_ext.zoo`` -> the rl_zoo3 module they run.
COMMANDS = {"train": "rl_zoo3.train", "enjoy": "rl_zoo3.enjoy"}
_USAGE = (
    "usage: python -m sb3_ext.zoo {train,enjoy} [rl_zoo3 options]\n"
    "  e.g. python -m sb3_ext.zoo train --algo saporm --env RampMerge-v0"
)


def _import_zoo() -> None:
    try:
        import rl_zoo3  # noqa: F401
    except ImportError as exc:
        raise ImportError(
            "sb3_ext.zoo needs rl_zoo3: pip install 'pcbf-sb3[zoo]'"
        ) from exc


def register() -> dict[str, type]:
    """Add SAPORM to ``rl_zoo3.utils.ALGOS`` (idempotent) and register the envs.

    Returns
    -------
    dict
        The zoo's ``ALGOS`` (name -> algorithm class), now with ``"saporm"``.
    """
    _import_zoo()
    from rl_zoo3.utils import ALGOS

    import envs  # noqa: F401  (registers the project's env ids)
    from sb3_ext.saporm import SAPORM

    ALGOS.setdefault(ZOO_NAME, SAPORM)
    return ALGOS


def hyperparams_path(algo: str, *, filtered: bool = False) -> Path:
    """The shipped hyperparameter file of ``algo``.

    Parameters
    ----------
    algo : {"ppo", "sac", "trpo", "saporm"}
    filtered : bool, default False
        The ``*_pcbf.yml`` variant (``env_wrapper: sb3_ext.PCBFWrapper`` and
        ``callback: sb3_ext.SafetyLoggingCallback``); SAPORM has none.

    Raises
    ------
    FileNotFoundError
        If no such file ships, naming the available ones.
    """
    base = Path(str(resources.files("sb3_ext").joinpath("hyperparams")))
    path = base / f"{algo.lower()}{'_pcbf' if filtered else ''}.yml"
    if not path.is_file():
        have = ", ".join(sorted(p.name for p in base.glob("*.yml")))
        raise FileNotFoundError(
            f"algo: no hyperparameter file {path.name}; have {have}"
        )
    return path


def _with_default_conf(args: list[str]) -> list[str]:
    """``args`` plus ``-conf <shipped file>`` for ``--algo`` unless given."""
    if any(a in ("-conf", "--conf-file") or a.startswith("--conf-file=") for a in args):
        return args
    algo = "ppo"  # rl_zoo3's default --algo
    for i, a in enumerate(args):
        if a == "--algo" and i + 1 < len(args):
            algo = args[i + 1]
        elif a.startswith("--algo="):
            algo = a.split("=", 1)[1]
    try:
        conf = hyperparams_path(algo)
    except FileNotFoundError:
        return args  # rl_zoo3 reports the algorithm or uses its own files
    return [*args, "-conf", str(conf)]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m sb3_ext.zoo {train,enjoy} [rl_zoo3 options]``.

    Returns the exit status (2 for a usage error); rl_zoo3's own argument errors
    exit through ``SystemExit`` as usual.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(_USAGE)
        return 0 if args else 2
    command, rest = args[0], args[1:]
    if command not in COMMANDS:
        print(f"sb3_ext.zoo: unknown command {command!r}\n{_USAGE}", file=sys.stderr)
        return 2
    register()
    import importlib

    module = importlib.import_module(COMMANDS[command])
    if command == "train":
        rest = _with_default_conf(rest)
    # rl_zoo3's commands parse sys.argv themselves.
    saved = sys.argv
    sys.argv = [COMMANDS[command], *rest]
    try:
        getattr(module, command)()
    finally:
        sys.argv = saved
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
