"""Compilation helper for the per-millisecond kernels of the plant.

The arm, haptic and device laws run 1000 times per simulated second; written as numpy they
cost ~65 us per tick in interpreter overhead alone (thesis-scale loops are Python-bound, not
physics-bound). They are therefore written in the numba-compatible subset of Python (scalar
loops over small fixed-size arrays, no Python objects) and compiled with ``numba.njit``.
``numba`` is a core dependency for this reason (pyproject: ``numba>=0.68.1``, the version
tested). Without it the very same functions run as plain Python (correct, ~100x slower);
:data:`COMPILED` tells which. The numba import, :func:`njit` and the on-disk cache policy
are the package's one (:mod:`teleonudge.models.jit`); :func:`fma` is the plant's own.
"""

from __future__ import annotations

from teleonudge.models.jit import COMPILED, keyed_on_sources, kernel_sources_digest, njit
from teleonudge.models.jit import numba as _numba

__all__ = ["COMPILED", "njit", "keyed_on_sources", "kernel_sources_digest", "fma"]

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
