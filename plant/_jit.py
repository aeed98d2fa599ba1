"""Compilation helper for the per-millisecond kernels of the plant.

The arm, haptic and device laws run 1000 times per simulated second; written as numpy they
cost ~65 us per tick in interpreter overhead alone (thesis-scale loops are Python-bound, not
physics-bound). They are therefore written in the numba-compatible subset of Python (scalar
loops over small fixed-size arrays, no Python objects) and compiled with ``numba.njit``.
``numba`` is a core dependency for this reason (pyproject: ``numba>=0.68.1``, the version
tested). Without it the very same functions run as plain Python (correct, ~100x slower);
:data:`COMPILED` tells which.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

try:  # pragma: no cover - the import is environment-dependent
    if os.environ.get("TELEONUDGE_NO_JIT"):
        raise ImportError("disabled by TELEONUDGE_NO_JIT")
    import numba as _numba

    COMPILED = True
except ImportError:  # pragma: no cover
    _numba = None
    COMPILED = False

if _numba is not None:  # pragma: no cover - compiled
    from numba import types as _types
    from numba.extending import intrinsic as _intrinsic

    @_intrinsic
    def fma(typingctx, a, b, c):  # type: ignore[no-untyped-def]
        """Fused multiply-add ``a * b + c`` with one rounding (LLVM's llvm.fma.f64) — what
        numpy's small float64 matrix products (OpenBLAS gemm kernels) compute, so compiled
        code can repeat them bit for bit (see plant/perception.py)."""
        sig = _types.float64(_types.float64, _types.float64, _types.float64)

        def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
            return builder.fma(args[0], args[1], args[2])

        return sig, codegen
else:  # pragma: no cover
    from fractions import Fraction as _Fraction

    def fma(a: float, b: float, c: float) -> float:
        """``a * b + c`` rounded once (exact rationals: the plain-Python stand-in)."""
        return float(_Fraction(a) * _Fraction(b) + _Fraction(c))


def njit(fn: F) -> F:
    """``numba.njit(cache=True)`` when numba is available, else the function unchanged."""
    if _numba is None:  # pragma: no cover
        return fn
    return _numba.njit(cache=True, nogil=True)(fn)  # type: ignore[return-value]
