"""The filter's compiled kernels: numba's settings and arithmetic, in one place.

Every hot loop of the filter is a plain function on arrays and floats
decorated with :func:`kernel`: numba compiles it on first use and caches the
machine code next to the module (``cache=True``), so a new process (a
``SubprocVecEnv`` worker, the next run) loads it instead of compiling again.
With ``NUMBA_DISABLE_JIT=1`` the same functions run as plain Python (one
implementation: debugging and coverage see the code that runs).

Settings: ``error_model="numpy"`` (a float division by zero gives ``inf`` or
NaN as in numpy, instead of raising), no fast-math (IEEE arithmetic, each
operation rounded as written), ``nogil``.

The kernels replaced vectorised numpy code and compute what it computed,
operation for operation: :func:`cmul` multiplies complex numbers as numpy's
array loops do (with fused multiply-adds, :func:`fma`), :func:`cabs` takes
the modulus as numpy's complex ``abs`` loop does (``big sqrt(1 + r^2)`` with
one rounding inside), :func:`cdiv_real` divides a complex by a real as numpy
does (Smith's algorithm on ``x + 0j``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from fractions import Fraction
from typing import Any, TypeVar, cast

import numba
from llvmlite import ir
from numba.core import cgutils, types
from numba.extending import intrinsic

F = TypeVar("F", bound=Callable[..., Any])

__all__ = ["cabs", "cdiv_real", "cmul", "fma", "kernel"]


def kernel(fn: F) -> F:
    """``fn`` compiled by numba with the project's settings (module docstring)."""
    return cast(F, numba.njit(cache=True, error_model="numpy", nogil=True)(fn))


def _fma_python(x: float, y: float, z: float) -> float:
    """``x * y + z`` rounded once (exact in rationals), for plain Python runs."""
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        return x * y + z
    return float(Fraction(x) * Fraction(y) + Fraction(z))


@intrinsic
def _fma_llvm(typingctx: Any, x: Any, y: Any, z: Any) -> Any:
    """LLVM's ``fma`` (one rounding), for compiled kernels."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        d = ir.DoubleType()
        fnty = ir.FunctionType(d, [d, d, d])
        fn = cgutils.get_or_insert_function(  # type: ignore[no-untyped-call]
            builder.module, fnty, "llvm.fma.f64"
        )
        return builder.call(fn, args)

    return sig, codegen


#: ``fma(x, y, z) = x * y + z`` with one rounding.
fma = cast(
    Callable[[float, float, float], float],
    _fma_python if numba.config.DISABLE_JIT else _fma_llvm,  # type: ignore[attr-defined]
)


@kernel
def cmul(a: complex, b: complex) -> complex:
    """``a * b`` as numpy's complex array multiply computes it."""
    re = fma(a.real, b.real, -(a.imag * b.imag))
    return complex(re, fma(a.real, b.imag, a.imag * b.real))


@kernel
def cdiv_real(a: complex, x: float) -> complex:
    """``a / x`` for a real ``x != 0`` as numpy divides a complex array by a
    real one (``x + 0j``, Smith's algorithm)."""
    rat = 0.0 / x
    scl = 1.0 / (x + 0.0 * rat)
    return complex((a.real + a.imag * rat) * scl, (a.imag - a.real * rat) * scl)


@kernel
def cabs(z: complex) -> float:
    """``|z|`` as numpy's complex array ``abs`` computes it: the larger part
    times ``sqrt(1 + r^2)``, ``r`` the smaller part over the larger (``r^2 + 1``
    rounded once)."""
    re, im = abs(z.real), abs(z.imag)
    big, small = max(re, im), min(re, im)
    if big == 0.0 or math.isinf(big) or math.isnan(big) or math.isnan(small):
        return math.hypot(re, im)
    r = small / big
    return big * math.sqrt(fma(r, r, 1.0))
