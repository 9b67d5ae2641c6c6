"""The ``pcbf`` command.

Sub-commands live in sibling modules, each exposing ``register(subparsers)`` that
adds its parser and sets ``func(args) -> int`` as the default. Heavy imports
(torch, SB3) happen inside the ``func``s so ``pcbf --help`` is fast.

Errors the user can fix (bad arguments, missing files) are raised as
:class:`CLIError` (or ValueError/TypeError/FileNotFoundError subclasses) and
printed as one line with exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

_SUBCOMMAND_MODULES = (
    "sb3_ext.cli.experiments",  # train / evaluate / compare / demo
    "sb3_ext.cli.ngsim",  # ngsim extract ...
    "sb3_ext.cli.noise",  # noise fit / coverage
)


class CLIError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pcbf",
        description="Probabilistic CBF safety filters and SAPO-RM for SB3 merging.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in _SUBCOMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (CLIError, ValueError, TypeError, FileNotFoundError, PermissionError) as exc:
        print(f"pcbf {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"pcbf {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
