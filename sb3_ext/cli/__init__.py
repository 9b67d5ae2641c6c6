"""The ``pcbf`` command.

Sub-commands live in sibling modules, each exposing ``register(subparsers)`` that
adds its parser and sets ``func(args) -> int`` as the default. Heavy imports
(torch, SB3) happen inside the ``func``s so ``pcbf --help`` is fast.

Errors the user can fix (bad arguments, missing or unwritable files, a full
disk) are raised as :class:`CLIError` (or ValueError/TypeError/OSError
subclasses) and printed as one line naming the path or option, exit code 2;
Ctrl-C prints one line, exit code 130.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

_SUBCOMMAND_MODULES = (
    "sb3_ext.cli.experiments",  # train / evaluate
    "sb3_ext.cli.compare",  # compare / demo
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


_MESSAGE_LIMIT = 400  # characters; longer messages are cut


def error_line(exc: BaseException) -> str:
    """``exc`` as one printable line: OSErrors name their path, text from foreign
    files is escaped, a library's own ``"Error: "`` prefix is dropped."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}"
        if exc.filename2 is not None:
            text += f" (-> {exc.filename2})"
    else:
        text = str(exc) or type(exc).__name__
    text = " ".join(text.split())
    while text.lower().startswith("error:"):
        text = text[len("error:") :].lstrip()
    text = "".join(
        c if c.isprintable() and c != "\ufffd" else ascii(c)[1:-1] for c in text
    )
    if len(text) > _MESSAGE_LIMIT:
        text = text[: _MESSAGE_LIMIT - 3] + "..."
    return text


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (CLIError, ValueError, TypeError, OSError) as exc:
        print(f"pcbf {args.command}: error: {error_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"pcbf {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
