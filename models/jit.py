"""Compiled kernels: one import of numba, one on-disk cache policy, shared numeric kernels.

Hot loops of every room (the plant's 1 kHz laws, the follower's compiled EKF and intent filter,
the leader's rollouts, the bandit's Monte-Carlo counts) are written in the numba-compatible
subset of Python and compiled with :func:`njit`. ``numba`` is a core dependency for them
(pyproject: ``numba>=0.68.1``, the version tested); without it, or with the environment variable
``TELEONUDGE_NO_JIT`` set, the same functions run as plain Python (correct, much slower):
:data:`COMPILED` tells which.

**Cache.** Kernels are cached on disk (numba ``cache=True``), but numba stamps a cached kernel
with its *own* source file only, while it compiles the kernels it calls or inlines from other
files into it: after an edit of ``plant/haptic.py`` a cached ``teleop_tick`` would silently run
the old law. :func:`keyed_on_sources` extends the stamp with a digest of every kernel source of
the package (the rooms' ``*.py`` files that mention ``njit``), so an edit of any kernel makes
every cached kernel stale once (tests/plant/test_jit_cache.py shows both behaviours).

**Shared kernels.** :func:`pairwise_sum` is numpy's pairwise summation, for kernels that must
repeat numpy's sums bit for bit.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import math
import os
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

try:  # pragma: no cover - the import is environment-dependent
    if os.environ.get("TELEONUDGE_NO_JIT"):
        raise ImportError("disabled by TELEONUDGE_NO_JIT")
    import numba

    COMPILED = True
except ImportError:  # pragma: no cover
    numba = None
    COMPILED = False

__all__ = ["COMPILED", "numba", "njit", "keyed_on_sources", "kernel_sources_digest", "room_directories", "pairwise_sum"]

#: the package's rooms (teleonudge.<room>), whose kernel sources key every cached kernel
ROOMS = ("models", "follower", "leader", "bandit", "plant", "studies")


def room_directories() -> tuple[str, ...]:
    """The directories of the installed rooms (found without importing them)."""
    out = []
    for room in ROOMS:
        spec = importlib.util.find_spec(f"teleonudge.{room}")
        if spec is not None and spec.submodule_search_locations:
            out.extend(spec.submodule_search_locations)
    return tuple(sorted(set(out)))


@functools.lru_cache(maxsize=None)
def kernel_sources_digest(directories: tuple[str, ...] | None = None) -> bytes:
    """SHA-256 over the ``*.py`` files of ``directories`` (default: :func:`room_directories`)
    whose text mentions ``njit`` — the sources a cached kernel may have compiled into itself —
    in path order. One digest per process (sources do not change under a running process)."""
    h = hashlib.sha256()
    for directory in sorted(directories if directories is not None else room_directories()):
        for name in sorted(os.listdir(directory)):
            if not name.endswith(".py"):
                continue
            with open(os.path.join(directory, name), "rb") as f:
                text = f.read()
            if b"njit" in text:
                h.update(os.path.basename(directory).encode() + b"/" + name.encode() + b"\0" + text + b"\0")
    return h.digest()


def keyed_on_sources(dispatcher: Any, directories: Sequence[str] | None = None) -> Any:
    """Key ``dispatcher``'s on-disk cache on :func:`kernel_sources_digest` as well as its own
    file (module docstring). Where numba's cache internals differ from the tested ones, caching
    is switched off for the dispatcher (correct, slower to start) rather than risk a stale kernel."""
    cache = getattr(dispatcher, "_cache", None)
    cache_file = getattr(cache, "_cache_file", None)
    stamp = getattr(cache_file, "_source_stamp", None)
    if stamp is None:  # pragma: no cover - other numba versions
        from numba.core.caching import NullCache

        dispatcher._cache = NullCache()
        return dispatcher
    key = tuple(directories) if directories is not None else None
    cache_file._source_stamp = hashlib.sha256(repr(stamp).encode() + kernel_sources_digest(key)).digest()
    return dispatcher


def njit(fn: F | None = None, *, error_model: str = "python", fastmath: bool | set[str] = False,
         inline: str = "never") -> Any:
    """``numba.njit(cache=True, nogil=True, ...)`` with the cache keyed on every kernel source
    (:func:`keyed_on_sources`); the function unchanged without numba. Usable as ``@njit`` or
    ``@njit(error_model="numpy")``."""

    def wrap(f: F) -> F:
        if numba is None:  # pragma: no cover
            return f
        return keyed_on_sources(numba.njit(cache=True, nogil=True, error_model=error_model, fastmath=fastmath,
                                           inline=inline)(f))  # type: ignore[no-any-return]

    return wrap if fn is None else wrap(fn)


@njit(inline="always")
def pairwise_sum(a: Any, lo: int, n: int) -> float:  # pragma: no cover - compiled
    """numpy's pairwise summation (``loops_utils.h``: in order below 8, eight accumulators in
    blocks of 8 up to 128) of ``a[lo:lo + n]``; NaN for n > 128 (numpy recurses on halves
    there; callers keep n <= 128). ``0.0 + pairwise_sum(a, 0, n)`` is ``np.add.reduce`` of a
    contiguous float64 vector, bit for bit."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[lo + i]
        return res
    if n > 128:
        return math.nan
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    m = n - n % 8
    while i < m:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res
