"""Typed errors raised by :mod:`pcbf_filter`.

Every error names the offending argument so a caller several layers up (an env,
a wrapper, an SB3 callback) can tell what was wrong without reading a traceback.
"""

from __future__ import annotations

__all__ = [
    "InfeasibleSafetyError",
    "InvalidArgumentError",
    "InvalidShapeError",
    "NonFiniteError",
    "PCBFError",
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
