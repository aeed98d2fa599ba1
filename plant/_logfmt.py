"""Compiled formatting of sensor-log rows: ``%.{P}g`` of every value, byte for byte as Python's
``'%.{P}g' % x`` (the same text as :meth:`~teleonudge.plant.logs.SensorLogWriter.write_values`).

Python spends ~0.36 us per value on ``%`` formatting — at 200 Hz the three sensor logs' ~126
values per tick cost ~9 ms per simulated second, more than a tenth of the lockstep loop. Here a
row block is formatted in compiled code (numba, a core dependency) at a fraction of that.

Exactness. A finite nonzero value ``a`` is printed with P significant digits: the integer
``N = round_half_even(a * 10**s)``, ``s = P - 1 - floor(log10 a)``. The product is formed in
double-double arithmetic (Dekker's exact product against a table of 10**s as hi + lo pairs,
computed with exact rationals), which bounds its error by ~2**-104 relative, i.e. < 1e-19 for
``N < 10**15`` (``float_digits`` <= 15; more digits fall back to Python). Rounding to the nearest integer is then exact unless the product lies within
``_TIE_GUARD`` (1e-12, seven orders above that bound) of a half-integer; such values, and
magnitudes outside 1e-200..1e200, are flagged and the caller formats their rows with Python's
``%`` instead. Exponent correction (a value that rounds up to 10**P) follows C's rule: the
exponent is that of the rounded value. The 'g' layout (fixed for -4 <= exponent < P, else
``d.ddde+XX``, trailing zeros and a bare point removed, ``nan``/``inf``/``-inf``, ``-0``) is
C's and Python's. :func:`self_check` compares against Python on edge cases.
"""

from __future__ import annotations

import itertools
from fractions import Fraction

import numpy as np

from ._jit import COMPILED, njit

# the per-value helpers inlined into the block loop at the IR level: as calls, each passed its
# array arguments with reference-count updates — 20 % of the block's time
_inline = njit(inline="always")

__all__ = ["format_rows", "COMPILED", "MAX_PRECISION", "self_check"]

_S_MIN, _S_MAX = -240, 240
#: digits the compiled path handles (N < 10**15 < 2**53 keeps the integer part of the scaled
#: value exact in one double); more digits (16, 17) are formatted by Python
MAX_PRECISION = 15
_TIE_GUARD = 1e-12
_MIN_MAG, _MAX_MAG = 1e-200, 1e200


def _pow10_table() -> tuple[np.ndarray, np.ndarray]:
    hi = np.empty(_S_MAX - _S_MIN + 1)
    lo = np.empty_like(hi)
    for i, s in enumerate(range(_S_MIN, _S_MAX + 1)):
        exact = Fraction(10) ** s
        h = float(exact)
        hi[i] = h
        lo[i] = float(exact - Fraction(h))
    return hi, lo


_P10_HI, _P10_LO = _pow10_table()
_SPLIT = 134217729.0  # 2**27 + 1 (Dekker)
_PAIRS = np.frombuffer("".join("%02d" % i for i in range(100)).encode("ascii"), dtype=np.uint8).copy()  # "00".."99"


@_inline
def _two_prod(a, b):  # pragma: no cover - compiled
    p = a * b
    t = _SPLIT * a
    ah = t - (t - a)
    al = a - ah
    t = _SPLIT * b
    bh = t - (t - b)
    bl = b - bh
    e = ((ah * bh - p) + ah * bl + al * bh) + al * bl
    return p, e


@_inline
def _scaled(a, s, hi, lo):  # pragma: no cover - compiled
    """a * 10**s as a double-double (yh, yl)."""
    i = s - _S_MIN
    p, e = _two_prod(a, hi[i])
    e += a * lo[i]
    yh = p + e
    yl = e - (yh - p)
    return yh, yl


@_inline
def _digits(a, prec, top, bottom, hi, lo):  # pragma: no cover - compiled
    """(N, X, ok): a = N * 10**(X - prec + 1) to prec significant digits, 10**(prec-1) <= N < 10**prec
    (``top`` = 10**prec, ``bottom`` = 10**(prec-1))."""
    k = int(np.floor(np.log10(a)))
    for _ in range(3):
        s = prec - 1 - k
        if s < _S_MIN or s > _S_MAX:
            return 0, 0, False
        yh, yl = _scaled(a, s, hi, lo)
        q = np.floor(yh)
        frac = (yh - q) + yl  # yh - q is exact (yh < 2**53)
        if frac < 0.0:
            q -= 1.0
            frac += 1.0
        elif frac >= 1.0:
            q += 1.0
            frac -= 1.0
        if abs(frac - 0.5) <= _TIE_GUARD:
            return 0, 0, False
        n = q + 1.0 if frac > 0.5 else q
        if n >= top:
            if n == top and q + 1.0 == top:  # rounded up to 10**prec: the next exponent's 10**(prec-1)
                return int(bottom), k + 1, True
            k += 1
            continue
        if n < bottom:
            k -= 1
            continue
        return int(n), k, True
    return 0, 0, False


@_inline
def _put_int(buf, pos, v, tmp):  # pragma: no cover - compiled
    """Decimal digits of v >= 0 at buf[pos:] (``tmp``: 20 bytes of scratch); returns the new position."""
    if v == 0:
        buf[pos] = 48
        return pos + 1
    n = 0
    while v > 0:
        tmp[n] = 48 + v % 10
        v //= 10
        n += 1
    for i in range(n):
        buf[pos + i] = tmp[n - 1 - i]
    return pos + n


@_inline
def _put_g(buf, pos, x, prec, top, bottom, hi, lo, d, tmp):  # pragma: no cover - compiled
    """'%.{prec}g' % x into buf at pos (``d``, ``tmp``: scratch); returns (new pos, ok)."""
    if x != x:
        buf[pos] = 110  # nan
        buf[pos + 1] = 97
        buf[pos + 2] = 110
        return pos + 3, True
    a = x
    if x < 0.0:
        buf[pos] = 45
        pos += 1
        a = -x
    elif x == 0.0:
        if np.signbit(x):
            buf[pos] = 45
            pos += 1
        buf[pos] = 48
        return pos + 1, True
    if a == np.inf:
        buf[pos] = 105  # inf
        buf[pos + 1] = 110
        buf[pos + 2] = 102
        return pos + 3, True
    if a < _MIN_MAG or a > _MAX_MAG:
        return pos, False
    n, X, ok = _digits(a, prec, top, bottom, hi, lo)
    if not ok:
        return pos, False
    v = np.uint64(n)  # its prec digits into d, two at a time (unsigned: division by a constant stays cheap)
    hundred = np.uint64(100)
    i = prec - 1
    while i > 0:
        q = v // hundred
        r = v - q * hundred
        d[i] = _PAIRS[2 * r + 1]
        d[i - 1] = _PAIRS[2 * r]
        v = q
        i -= 2
    if i == 0:
        d[0] = np.uint8(48 + v)
    last = prec - 1  # drop trailing zeros
    while last > 0 and d[last] == 48:
        last -= 1
    if X >= 0 and X < prec:
        for i in range(X + 1):  # the integer part
            buf[pos + i] = d[i]
        pos += X + 1
        if last > X:
            buf[pos] = 46
            pos += 1
            for i in range(X + 1, last + 1):
                buf[pos] = d[i]
                pos += 1
        return pos, True
    if X < 0 and X >= -4:
        buf[pos] = 48
        buf[pos + 1] = 46
        pos += 2
        for _ in range(-X - 1):
            buf[pos] = 48
            pos += 1
        for i in range(last + 1):
            buf[pos] = d[i]
            pos += 1
        return pos, True
    buf[pos] = d[0]
    pos += 1
    if last > 0:
        buf[pos] = 46
        pos += 1
        for i in range(1, last + 1):
            buf[pos] = d[i]
            pos += 1
    buf[pos] = 101  # e
    if X < 0:
        buf[pos + 1] = 45
        X = -X
    else:
        buf[pos + 1] = 43
    pos += 2
    if X < 10:
        buf[pos] = 48
        pos += 1
    return _put_int(buf, pos, X, tmp), True


@njit
def _format_block(t_bytes, t_ends, values, is_int, prec, hi, lo, buf, row_ok):  # pragma: no cover - compiled
    """Rows ``t;v1;...;vn\\n`` into buf (t given as text); returns the byte count. Rows with a
    value the compiled path cannot vouch for are left out and flagged in row_ok."""
    pos = 0
    start = 0
    d = np.empty(prec, np.uint8)
    tmp = np.empty(20, np.uint8)
    top = 10.0 ** prec
    bottom = 10.0 ** (prec - 1)
    for r in range(values.shape[0]):
        row_start = pos
        end = t_ends[r]
        for i in range(start, end):
            buf[pos] = t_bytes[i]
            pos += 1
        start = end
        good = True
        for c in range(values.shape[1]):
            buf[pos] = 59  # ;
            pos += 1
            x = values[r, c]
            if is_int[c]:
                if x < 0:
                    buf[pos] = 45
                    pos += 1
                    x = -x
                pos = _put_int(buf, pos, np.int64(x), tmp)
            else:
                pos, ok = _put_g(buf, pos, x, prec, top, bottom, hi, lo, d, tmp)
                if not ok:
                    good = False
                    break
        if good:
            buf[pos] = 10
            pos += 1
            row_ok[r] = True
        else:
            pos = row_start
            row_ok[r] = False
    return pos


#: the last block's times as text: one immutable tuple (t.tobytes(), bytes (uint8, read-only),
#: row ends (int64, read-only)), replaced whole and read once — live processes format logs from
#: several threads, and a cache read in steps could pair one block's key with another's text
_T_CACHE: tuple[bytes, np.ndarray, np.ndarray] | None = None


@njit
def block_fault(t, values, int_idx):  # pragma: no cover - compiled
    """The first fault of a row block, as SensorLogWriter.write_rows checks it: (1, row, 0) a
    non-finite time, (2, row, 0) a time below the previous row's, (3, row, k) integer column
    ``int_idx[k]`` not a finite whole number (first in row-major order); (0, 0, 0) none."""
    n = t.shape[0]
    for r in range(n):
        if not np.isfinite(t[r]):
            return 1, r, 0
    for r in range(1, n):
        if t[r] - t[r - 1] < 0.0:  # np.diff(t) < 0
            return 2, r, 0
    for r in range(n):
        for k in range(int_idx.shape[0]):
            x = values[r, int_idx[k]]
            if not (np.isfinite(x) and x == np.trunc(x)):
                return 3, r, k
    return 0, 0, 0


def format_rows(t: np.ndarray, values: np.ndarray, is_int: np.ndarray, prec: int, row_format: str) -> str:
    """The text of ``len(t)`` sensor-log rows (``repr`` times, ``%.{prec}g`` floats, integer
    columns of whole values as integers), identical to ``row_format % (t, *row)`` per row;
    rows the compiled path flags are formatted with ``row_format``."""
    n = t.shape[0]
    vals = np.ascontiguousarray(values, dtype=float)
    if prec > MAX_PRECISION or not COMPILED:  # N >= 2**53: beyond the exact double-double rounding
        return "".join(row_format % (t.item(r), *[int(v) if is_int[c] else v for c, v in enumerate(vals[r].tolist())])
                       for r in range(n))
    global _T_CACHE
    key = t.tobytes()
    c = _T_CACHE  # one read: key, text and row ends of the same block
    if c is not None and c[0] == key:  # the sensor logs of one drain share their times: repr'd once
        t_bytes, t_ends = c[1], c[2]
    else:
        reprs = [repr(x) for x in t.tolist()]
        t_bytes = np.frombuffer("".join(reprs).encode("ascii"), dtype=np.uint8)  # read-only (bytes)
        t_ends = np.array(list(itertools.accumulate(map(len, reprs))), dtype=np.int64)
        t_ends.flags.writeable = False
        _T_CACHE = (key, t_bytes, t_ends)
    buf = np.empty(t_bytes.shape[0] + n * (values.shape[1] * (prec + 8) + 2), dtype=np.uint8)
    row_ok = np.zeros(n, dtype=np.bool_)
    used = _format_block(t_bytes, t_ends, vals, is_int, prec, _P10_HI, _P10_LO, buf, row_ok)
    text = buf[:used].tobytes().decode("ascii")
    if row_ok.all():
        return text
    # splice Python-formatted rows in where the compiled path declined (near-ties, extremes)
    lines = text.splitlines(keepends=True)
    out, j = [], 0
    for r in range(n):
        if row_ok[r]:
            out.append(lines[j])
            j += 1
        else:
            row = vals[r].tolist()
            out.append(row_format % (t.item(r), *[int(v) if is_int[c] else v for c, v in enumerate(row)]))
    return "".join(out)


def self_check(prec: int = 12, n: int = 20000, seed: int = 0) -> int:
    """Compare the compiled formatting with Python's on ``n`` random values and edge cases;
    returns the number of mismatches (0)."""
    rng = np.random.default_rng(seed)
    vals = np.concatenate([
        rng.normal(size=n) * 10.0 ** rng.integers(-30, 30, size=n),
        np.array([0.0, -0.0, 1.0, -1.0, 0.5, 1e-5, 1e-4, 9.9999999999995e5, 123456789012.5, 0.1, 1e16, 1e17,
                  9.999999999995e-5, 1e-300, 5e-324, 1e300, np.inf, -np.inf, np.nan]),
    ])
    t = np.arange(vals.size, dtype=float) * 0.005
    v = vals.reshape(-1, 1)
    fmt = f"%r;%.{prec}g\n"
    got = format_rows(t, v, np.zeros(1, dtype=np.bool_), prec, fmt)
    want = "".join(fmt % (a, b) for a, b in zip(t.tolist(), vals.tolist()))
    if got == want:
        return 0
    g, w = got.splitlines(), want.splitlines()
    return sum(1 for a, b in zip(g, w) if a != b) + abs(len(g) - len(w))
