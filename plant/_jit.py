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

import functools
import hashlib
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


_PLANT_DIR = os.path.dirname(os.path.abspath(__file__))


@functools.lru_cache(maxsize=None)
def kernel_sources_digest(directory: str = _PLANT_DIR) -> bytes:
    """SHA-256 over the ``*.py`` files of ``directory`` that define or use compiled kernels
    (their text mentions ``njit``), in name order: the sources a cached kernel may have compiled
    into itself. One digest per process (sources do not change under a running process)."""
    h = hashlib.sha256()
    for name in sorted(os.listdir(directory)):
        if not name.endswith(".py"):
            continue
        with open(os.path.join(directory, name), "rb") as f:
            text = f.read()
        if b"njit" in text:
            h.update(name.encode() + b"\0" + text + b"\0")
    return h.digest()


def keyed_on_sources(dispatcher: Any, directory: str = _PLANT_DIR) -> Any:
    """Key ``dispatcher``'s on-disk cache on :func:`kernel_sources_digest` as well as its own file.

    numba stamps a cached kernel with its *own* source file only, yet compiles the kernels it
    calls (or inlines) from other files into it: after an edit of ``haptic.py`` the cached
    ``teleop_tick`` would silently run the old law. With the stamp extended, any edit of a kernel
    source in ``directory`` makes every cached kernel of it stale, so it recompiles once.
    Where numba's cache internals differ from the tested ones, caching is switched off for the
    dispatcher (correct, slower to start) rather than risk a stale kernel."""
    cache = getattr(dispatcher, "_cache", None)
    cache_file = getattr(cache, "_cache_file", None)
    stamp = getattr(cache_file, "_source_stamp", None)
    if stamp is None:  # pragma: no cover - other numba versions
        from numba.core.caching import NullCache

        dispatcher._cache = NullCache()
        return dispatcher
    cache_file._source_stamp = hashlib.sha256(repr(stamp).encode() + kernel_sources_digest(directory)).digest()
    return dispatcher


def njit(fn: F) -> F:
    """``numba.njit(cache=True)`` when numba is available (cache keyed on every kernel source
    of the plant: :func:`keyed_on_sources`), else the function unchanged."""
    if _numba is None:  # pragma: no cover
        return fn
    return keyed_on_sources(_numba.njit(cache=True, nogil=True)(fn))  # type: ignore[no-any-return]
