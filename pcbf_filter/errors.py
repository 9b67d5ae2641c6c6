"""Typed errors raised by :mod:`pcbf_filter`.

Every error names the offending argument so a caller several layers up (an env,
a wrapper, an SB3 callback) can tell what was wrong without reading a traceback.
"""

from __future__ import annotations

__all__ = [
    "InfeasibleSafetyError",
    "InvalidArgumentError",
    "InvalidShapeError",
    "InvalidTypeError",
    "NonFiniteError",
    "PCBFError",
    "UnknownKeyError",
]


class PCBFError(Exception):
    """Base class of every error raised by ``pcbf_filter``."""


class InvalidArgumentError(PCBFError, ValueError):
    """An argument has a value outside its valid domain.

    Parameters
    ----------
    argument : str
        Name of the offending argument, as the caller spelled it.
    message : str
        What is wrong with it.
    """

    def __init__(self, argument: str, message: str) -> None:
        self.argument = argument
        super().__init__(f"{argument}: {message}")


class InvalidTypeError(InvalidArgumentError, TypeError):
    """An argument has the wrong type (a ``str`` where a number goes, ``bool``
    for an int, ...).

    A ``TypeError``, as Python raises for a wrong type, and an
    :class:`InvalidArgumentError` (``ValueError``), so one ``except`` clause
    catches every bad argument. Accepts ``InvalidTypeError("arg: message")``
    as :class:`UnknownKeyError` does (gymnasium's ``make`` and unpickling
    re-create it from its text).
    """

    def __init__(self, argument: str, message: str | None = None) -> None:
        if message is None:
            argument, _, message = argument.partition(": ")
        super().__init__(argument, message)


class UnknownKeyError(InvalidArgumentError, TypeError):
    """A keyword or mapping key names no field of a config dataclass.

    The one error of every config's key check in the project
    (:func:`pcbf_filter.validation.check_config_keys`). ``argument`` is the
    misspelt key. It is a ``TypeError`` as Python raises for an unexpected
    keyword, and an :class:`InvalidArgumentError` (``ValueError``) as the
    other bad-value errors.

    ``UnknownKeyError("key: message")`` (one argument) is accepted too:
    gymnasium's ``make`` re-raises an env's ``TypeError`` as
    ``type(e)(f"{e} ...")``, and unpickling calls the class with ``str(e)``.
    """

    def __init__(self, argument: str, message: str | None = None) -> None:
        if message is None:
            argument, _, message = argument.partition(": ")
        super().__init__(argument, message)


class InvalidShapeError(InvalidArgumentError):
    """An array argument has the wrong shape."""


class NonFiniteError(InvalidArgumentError):
    """An array argument contains NaN or infinity."""


class InfeasibleSafetyError(PCBFError, RuntimeError):
    """The safety QP has no feasible point and the filter was asked to be strict.

    Attributes
    ----------
    violation : float
        Largest constraint violation of the least-violating action [row units].
    """

    def __init__(self, message: str, violation: float) -> None:
        self.violation = violation
        super().__init__(message)
