"""Compiled formatting of sensor-log rows, byte for byte as Python: ``repr`` of the time and
``'%.{P}g' % x`` of every value (the text of :meth:`~teleonudge.plant.logs.SensorLogWriter.write_values`).

Python spends ~0.4-0.6 us per value on ``%`` formatting and 0.1-0.6 us on a time's ``repr`` —
at 200 Hz the three sensor logs' ~126 values per tick cost ~9 ms per simulated second, more
than a tenth of the lockstep loop. Here a row block is formatted in compiled code (numba, a
core dependency) at ~27-34 ns per value (benchmarks/logfmt.py). A row with a field the compiled
path cannot vouch for is formatted by Python's ``%`` instead, so the text is always Python's.

``%.{P}g`` (P <= 15). A finite nonzero ``a`` of binary exponent ``e2`` (``2**e2 <= a <
2**(e2+1)``, read from the bit pattern) has ``k = floor(log10 a)`` equal to ``k0 = floor(e2
log10 2)`` (exactly ``e2 * 78913 >> 18``) or ``k0 + 1``; one comparison with the double
nearest to ``10**(k0+1)`` picks it. That comparison errs only for the one double equal to that
rounding when it lies below ``10**(k0+1)``; then ``a * 10**s`` is below ``10**(P-1)`` by <
2**-53 relative, rounds up to ``10**(P-1)`` and gives the digits and exponent the exact ``k``
gives (whose product rounds up to ``10**P``, a carry into the next exponent). The digits are
the integer ``N = round_half_even(a * 10**s)``, ``s = P - 1 - k``: the product is formed in
double-double arithmetic (a fused multiply-add gives the exact error of ``a * hi``; ``10**s =
hi + lo`` from exact rationals), which bounds its error by ~2**-104 relative, i.e. < 1e-19 for
``N < 10**15``; the fraction's own roundings add < 3e-16. Rounding to the nearest integer is
therefore exact unless the product lies within ``_TIE_GUARD`` (1e-12) of a half-integer. Of
those, an exact tie is recognised where ``10**s`` is a double (``lo == 0``, 0 <= s <= 22):
``a * 10**s = p + r`` exactly (``p = a * hi`` rounded, ``r`` its fma residual); the fraction of
``p`` is a multiple of its ulp (<= 2**-3 for ``p < 2**50``) and ``|r|`` at most half of it, so
the fraction of ``p + r`` is 1/2 only with ``r == 0`` and ``p - floor(p) == 1/2`` — rounded half
to even, as C does. The other near-ties, and magnitudes outside 2**-660..2**661 (~1e-199 ..
1e199), go to Python. ``N = 10**P`` (a carry) means ``10**(P-1)`` at the next exponent, C's
rule. The 'g' layout (fixed for -4 <= exponent < P, else ``d.ddde+XX``, trailing zeros and a
bare point removed, ``nan``/``inf``/``-inf``, ``-0``) is C's and Python's.

``repr`` of a time (1e-8 <= |t| < 1e15; others go to Python). Python prints the shortest digit
string that reads back as ``t`` and, of those, the one nearest ``t``. (1) 15 digits: with
``s = 14 - k`` (0..22, so ``10**s`` is exact) the candidate ``N = round(t * 10**s)`` reads back
iff ``N / 10**s == t`` — an IEEE division of exact operands is correctly rounded, as Python's
``float(str)`` is — so the test is exact. 15-digit candidates are spaced > 4 ulp apart, so at
most one lies in the read-back interval (width 1 ulp): a passing ``N`` is that one, and the
shortest string is ``N`` without its trailing zeros. If any string of <= 15 digits reads
back, the rounded plain product finds it (its error, <= 0.07, plus the candidate's distance,
<= 0.12, stay below 0.5). (2) Otherwise 16, then 17 digits: the nearest candidate ``N`` (from
the double-double product: error < 1e-14 in units of the last digit) reads back iff
``|N - t*10**s| < 2**(e2-53) * 10**s``, half the gap to the neighbouring doubles in those
units. With the gaps equal (the mantissa is not a power of two, else Python), the nearest
candidate is in the interval if any is, and is the one Python picks; 17 digits always read
back (the half gap is > 0.55 there). Fractions within ``_TIE_GUARD`` of 0.5, and distances
within it of the half gap, go to Python. The layout is ``repr``'s: fixed for -4 <= exponent <
16 with ``.0`` on integral values, else ``d.ddde-XX``.

Digits are produced eight at a time as ASCII in one 64-bit word (SWAR: /10**4, /100, /10 by
multiply-shift in parallel lanes) and stored unaligned, one place right of the field; an
integer part of <= 6 digits is then moved left of the point by one more word store (made of
the same digits and the point), a longer one byte by byte. The count of significant digits
comes from the words' leading zero bytes (the trailing zero digits). A row's values are
converted to (N, exponent) first, independently of one another, and written second: the
conversions overlap in the CPU instead of each waiting for the previous field's length (-25 %
time). The tests compare
millions of values and times with Python (tests/plant/test_logfmt.py); :func:`self_check`
does so on edge cases.

Constant columns. Many columns of a block often hold one value in every row (the model-level
logs: NaN joints, engaged states, a held quaternion, zeros — 48 of the arm log's 58 columns).
In a block of at least ``_SHARE_MIN_ROWS`` rows the columns whose values are the same bit
pattern in every row (NaN payloads and the sign of zero included) are found first; the first
row the compiled path accepts is written in full (the template), and the rows after it
convert and write only the other columns, copying the template's bytes of the constant fields
between them (each run of adjacent constant fields a word at a time). A field's text depends
only on its bits, its column's kind (integer or not) and the precision, so the copy is the
text the full path writes; a constant value the compiled path cannot vouch for leaves every
row to Python, as before (no row becomes a template). A real 140-row arm block: ~750 -> ~420
ns per row (benchmarks/logfmt.py has a block of this kind).
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np

from teleonudge.models.config import ParameterError

from ._jit import COMPILED, fma, njit
from teleonudge.models.jit import numba as _numba

# the per-value helpers take and return scalars only (inlined at the IR level): helpers taking
# the output array get reference-count updates on every call, more than the formatting itself
_inline = njit(inline="always")

__all__ = ["format_rows", "COMPILED", "MAX_PRECISION", "self_check", "block_fault", "load_kernels"]

_S_MIN, _S_MAX = -240, 240
#: digits the compiled path handles (N < 10**15 < 2**53 keeps the integer part of the scaled
#: value exact in one double); more digits (16, 17) are formatted by Python
MAX_PRECISION = 15
_TIE_GUARD = 1e-12
_EX_LO, _EX_HI = 1023 - 660, 1023 + 660  # biased exponents of the compiled magnitudes: 2**-660 .. 2**661
_NUMBER, _ZERO, _INF, _NAN, _PYTHON = 0, 1, 2, 3, 4  # what a field's decimal form is
#: blocks of at least this many rows copy their constant columns' text (module docstring)
_SHARE_MIN_ROWS = 3


def _pow10_table() -> tuple[np.ndarray, np.ndarray]:
    hi = np.empty(_S_MAX - _S_MIN + 1)
    lo = np.empty_like(hi)
    for i, s in enumerate(range(_S_MIN, _S_MAX + 1)):
        exact = Fraction(10) ** s
        h = float(exact)
        hi[i] = h
        lo[i] = float(exact - Fraction(h))
    return hi, lo


# read by the kernels as compile-time constants (numba freezes global arrays)
_P10_HI, _P10_LO = _pow10_table()
_P2_MIN = -128
_P2 = 2.0 ** np.arange(_P2_MIN, 1, dtype=float)  # 2**j, j = -128 .. 0 (exact)
_PAIRS = np.frombuffer("".join("%02d" % i for i in range(100)).encode("ascii"), dtype=np.uint8).copy()  # "00".."99"
_U = np.uint64
_U8 = np.uint8
_ASCII0 = _U(0x3030303030303030)  # b"00000000"
_E4, _E8, _E16 = _U(10**4), _U(10**8), _U(10**16)

if _numba is not None:  # pragma: no cover - compiled
    from llvmlite import ir as _ir
    from numba import types as _types
    from numba.extending import intrinsic as _intrinsic

    @_intrinsic
    def _store8(typingctx, addr, word):  # type: ignore[no-untyped-def]
        """Store the 64-bit ``word`` at byte address ``addr`` (unaligned; little-endian:
        its lowest byte first)."""
        sig = _types.void(_types.uintp, _types.uint64)

        def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
            ptr = builder.inttoptr(args[0], _ir.IntType(64).as_pointer())
            builder.store(args[1], ptr, align=1)
            return context.get_dummy_value()

        return sig, codegen

    @_intrinsic
    def _store1(typingctx, addr, byte):  # type: ignore[no-untyped-def]
        """Store the byte ``byte`` at byte address ``addr``."""
        sig = _types.void(_types.uintp, _types.uint8)

        def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
            builder.store(args[1], builder.inttoptr(args[0], _ir.IntType(8).as_pointer()))
            return context.get_dummy_value()

        return sig, codegen

    @_intrinsic
    def _load1(typingctx, addr):  # type: ignore[no-untyped-def]
        """The byte at byte address ``addr``."""
        sig = _types.uint8(_types.uintp)

        def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
            return builder.load(builder.inttoptr(args[0], _ir.IntType(8).as_pointer()))

        return sig, codegen

    @_intrinsic
    def _clz(typingctx, word):  # type: ignore[no-untyped-def]
        """Leading zero bits of a 64-bit word (64 for 0)."""
        sig = _types.uint64(_types.uint64)

        def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
            return builder.ctlz(args[0], _ir.Constant(_ir.IntType(1), 0))

        return sig, codegen
else:  # pragma: no cover - without numba format_rows formats with Python and never calls a kernel
    def _store8(addr, word):  # type: ignore[no-untyped-def]
        raise RuntimeError("the compiled row formatter needs numba")

    def _clz(word):  # type: ignore[no-untyped-def]
        raise RuntimeError("the compiled row formatter needs numba")

    def _store1(addr, byte):  # type: ignore[no-untyped-def]
        raise RuntimeError("the compiled row formatter needs numba")

    def _load1(addr):  # type: ignore[no-untyped-def]
        raise RuntimeError("the compiled row formatter needs numba")


@_inline
def _digits8(v):  # pragma: no cover - compiled
    """The 8 decimal digits of v < 10**8 (leading zeros kept) as bytes 0..9 of one word, most
    significant digit in the lowest byte."""
    h4 = v // _E4
    x = h4 | ((v - h4 * _E4) << _U(32))  # two lanes of 4 digits
    y = ((x * _U(10486)) >> _U(20)) & _U(0x0000007F0000007F)  # lane // 100 (exact below 10**4)
    z = y | ((x - y * _U(100)) << _U(16))  # four lanes of 2 digits
    tens = ((z * _U(103)) >> _U(10)) & _U(0x000F000F000F000F)  # lane // 10 (exact below 100)
    return tens | ((z - tens * _U(10)) << _U(8))


@_inline
def _put_digits(addr, n, width):  # pragma: no cover - compiled
    """The ``width`` (1..24) decimal digits of n < 10**width, leading zeros kept, at byte
    address ``addr`` (up to 8 bytes after them are overwritten); returns (the count of n's
    trailing zero digits (n >= 1), the first 8 bytes stored as one word)."""
    if width <= 8:
        w = _digits8(n) >> _U(8 * (8 - width))
        _store8(addr, w + _ASCII0)
        return np.int64(_clz(w) >> _U(3)) - (8 - width), w + _ASCII0
    if width <= 16:
        head = n // _E8
        w = _digits8(head) >> _U(8 * (16 - width))
        low = _digits8(n - head * _E8)
        _store8(addr, w + _ASCII0)
        _store8(addr + _U(width - 8), low + _ASCII0)
        first = w + _ASCII0  # width 16: w holds all first 8 digits
        if width < 16:
            first = (w | (low << _U(8 * (width - 8)))) + _ASCII0
        if low != _U(0):
            return np.int64(_clz(low) >> _U(3)), first
        return 8 + np.int64(_clz(w) >> _U(3)) - (16 - width), first
    head = n // _E16
    rest = n - head * _E16
    mid = rest // _E8
    w = _digits8(head) >> _U(8 * (24 - width))
    midw = _digits8(mid)
    low = _digits8(rest - mid * _E8)
    _store8(addr, w + _ASCII0)
    _store8(addr + _U(width - 16), midw + _ASCII0)
    _store8(addr + _U(width - 8), low + _ASCII0)
    first = w + _ASCII0
    if width < 24:
        first = (w | (midw << _U(8 * (width - 16)))) + _ASCII0
    if low != _U(0):
        return np.int64(_clz(low) >> _U(3)), first
    if midw != _U(0):
        return 8 + np.int64(_clz(midw) >> _U(3)), first
    return 16 + np.int64(_clz(w) >> _U(3)) - (24 - width), first


@_inline
def _log10_floor(a, ex):  # pragma: no cover - compiled
    """floor(log10 a) for a normal a > 0 of biased exponent ``ex``, up to the rounding of the
    table's 10**k (module docstring)."""
    k = (ex - 1023) * 78913 >> 18  # floor(e2 log10 2), 2**e2 <= a < 2**(e2+1); exact for |e2| < 1650
    if a >= _P10_HI[k + 1 - _S_MIN]:
        k += 1
    return k


@_inline
def _scaled(a, s):  # pragma: no cover - compiled
    """a * 10**s (a > 0, the product below 2**57) as (integer part, fraction): the
    double-double product's error is < 2**-104 relative, the fraction's rounding < 2e-15."""
    i = s - _S_MIN
    h = _P10_HI[i]
    p = a * h
    err = fma(a, h, -p) + a * _P10_LO[i]  # a * 10**s = p + err
    q = np.floor(p)
    f = (p - q) + err  # p - q exact; |err| <= ulp(p) / 2 + ...
    c = np.floor(f)
    return np.int64(q) + np.int64(c), f - c


@_inline
def _g_decimal(x, bits, prec, top, bottom):  # pragma: no cover - compiled
    """'%.{prec}g' % x as (kind, negative, N, X): x = N * 10**(X - prec + 1) rounded half-even,
    10**(prec-1) <= N < 10**prec; kind _PYTHON where the compiled path cannot vouch for it."""
    neg = np.int64(bits >> _U(63))
    ex = np.int64((bits >> _U(52)) & _U(0x7FF))
    if ex < _EX_LO or ex > _EX_HI:
        if x == 0.0:
            return _ZERO, neg, _U(0), 0
        if x != x:
            return _NAN, 0, _U(0), 0
        if ex == 0x7FF:
            return _INF, neg, _U(0), 0
        return _PYTHON, 0, _U(0), 0
    a = abs(x)
    k = _log10_floor(a, ex)
    i = prec - 1 - k - _S_MIN
    h = _P10_HI[i]
    p = a * h  # < 10**15 < 2**53
    err = fma(a, h, -p) + a * _P10_LO[i]  # a * 10**s = p + err
    q = np.floor(p)
    frac = (p - q) + err  # p - q exact
    if frac < 0.0:
        q -= 1.0
        frac += 1.0
    elif frac >= 1.0:
        q += 1.0
        frac -= 1.0
    if abs(frac - 0.5) <= _TIE_GUARD:
        # an exact tie, provably: 10**s exact (lo == 0), a * hi exact (no fma residual) and its
        # fraction one half — rounded half to even; other near-ties go to Python
        if _P10_LO[i] != 0.0 or fma(a, h, -p) != 0.0 or p - np.floor(p) != 0.5:
            return _PYTHON, 0, _U(0), 0
        q = np.floor(p)
        frac = 0.5 + 0.5 * (q - 2.0 * np.floor(0.5 * q))  # 1 for an odd q: up to the even neighbour
    q += np.float64(frac > 0.5)
    if q >= top or q < bottom:
        if q != top:
            return _PYTHON, 0, _U(0), 0
        return _NUMBER, neg, _U(bottom), k + 1  # rounded up to 10**prec: the next exponent
    return _NUMBER, neg, _U(q), k


@_inline
def _repr_decimal(t, bits):  # pragma: no cover - compiled
    """repr(t) as (kind, negative, N, digits, X): t reads back from N * 10**(X - digits + 1),
    10**(digits-1) <= N < 10**digits, digits 15..17 (trailing zeros not yet removed); kind
    _PYTHON where the compiled path cannot vouch for it (module docstring)."""
    neg = np.int64(bits >> _U(63))
    if t == 0.0:
        return _ZERO, neg, _U(0), 0, 0
    a = abs(t)
    if not (a >= 1e-8 and a < 1e15):  # and nan
        return _PYTHON, 0, _U(0), 0, 0
    ex = np.int64((bits >> _U(52)) & _U(0x7FF))
    k = _log10_floor(a, ex)
    s = 14 - k
    if s < 0 or s > 22:
        return _PYTHON, 0, _U(0), 0, 0
    scale = _P10_HI[s - _S_MIN]  # 10**s, exact
    q = np.floor(a * scale + 0.5)
    if q >= 1e14 and q < 1e15 and q / scale == a:  # correctly rounded division: float(repr)
        return _NUMBER, neg, _U(q), 15, k
    if bits & _U(0x000FFFFFFFFFFFFF) == _U(0):  # a power of two: unequal gaps below and above
        return _PYTHON, 0, _U(0), 0, 0
    half_gap = _P2[ex - 1023 - 53 - _P2_MIN]  # half the spacing of the doubles at a
    for digits in range(16, 18):
        s = digits - 1 - k
        n, frac = _scaled(a, s)
        if abs(frac - 0.5) <= _TIE_GUARD:
            return _PYTHON, 0, _U(0), 0, 0
        dist = frac  # |N - a * 10**s| of the nearest candidate N
        if frac > 0.5:
            n += 1
            dist = 1.0 - frac
        if n < 10 ** (digits - 1) or n >= 10**digits:
            return _PYTHON, 0, _U(0), 0, 0
        g = half_gap * _P10_HI[s - _S_MIN]  # exact product (a power of two)
        if abs(dist - g) <= _TIE_GUARD:
            return _PYTHON, 0, _U(0), 0, 0
        if dist < g:
            return _NUMBER, neg, _U(n), digits, k
    return _PYTHON, 0, _U(0), 0, 0


@_inline
def _int_decimal(x):  # pragma: no cover - compiled
    """'%d' % x of a whole x as (kind, negative, N, digits, X); _PYTHON from 1e15 on."""
    a = abs(x)
    if not (a < 1e15):
        return _PYTHON, 0, _U(0), 0, 0
    if a == 0.0:
        return _ZERO, 0, _U(0), 0, 0
    n = _U(a)
    nd = 1
    p = _U(10)
    while n >= p:
        p *= _U(10)
        nd += 1
    return _NUMBER, np.int64(x < 0.0), n, nd, nd - 1


@_inline
def _field_decimal(x, bits, is_int, prec, top, bottom):  # pragma: no cover - compiled
    """A field's decimal form (kind, negative, N, width, X): '%d' of an integer column's value
    (:func:`_int_decimal`), else '%.{prec}g' (:func:`_g_decimal`, ``prec`` digits)."""
    if is_int:
        return _int_decimal(x)
    kind, neg, n, X = _g_decimal(x, bits, prec, top, bottom)
    return kind, neg, n, prec, X


@_inline
def _put_field(base, pos, kind, neg, n, width, X, fixed_below, dot0):  # pragma: no cover - compiled
    """The text of one field (kind not _PYTHON) from its decimal form (``_g_decimal``,
    ``_int_decimal``, ``_repr_decimal``) at byte ``pos`` of the buffer at address ``base``
    (up to 24 bytes after it are overwritten); returns the position after it. Fixed notation
    for ``-4 <= X < fixed_below``, ``dot0``: an integral value gets ``.0`` (repr)."""
    _store1(base + _U(pos), _U8(45))  # '-', kept for a negative value only
    pos += neg
    if kind != _NUMBER:
        if kind == _ZERO:  # 0 or 0.0
            _store8(base + _U(pos), _U(0x302E30))  # "0.0"
            return pos + (3 if dot0 else 1)
        if kind == _INF:
            _store8(base + _U(pos), _U(0x666E69))  # "inf"
        else:
            _store8(base + _U(pos), _U(0x6E616E))  # "nan"
        return pos + 3
    # the width digits of n, nd of them significant, placed for the layout
    if X < 0 and X >= -4:  # 0.000ddd
        _store8(base + _U(pos), _U(0x303030303030_2E30))  # "0.000000"
        start = pos + 1 - X
        tz, first = _put_digits(base + _U(start), n, width)
        return start + width - tz
    tz, first = _put_digits(base + _U(pos + 1), n, width)  # one place right: the integer
    nd = width - tz
    if X >= 0 and X < fixed_below:  # digits move left of the point: ddd.ddd, ddd or ddd.0
        if X <= 5:  # the first 8 bytes at once: digits 0..X, '.', digits X+1..6
            sh = _U(8 * (X + 1))
            keep = (_U(1) << sh) - _U(1)
            _store8(base + _U(pos), (first & keep) | (_U(46) << sh) | ((first << _U(8)) & ~((keep << _U(8)) | _U(255))))
        else:
            for j in range(X + 1):
                _store1(base + _U(pos + j), _load1(base + _U(pos + 1 + j)))
            _store1(base + _U(pos + X + 1), _U8(46))
        if nd > X + 1:
            return pos + 1 + nd
        if dot0:
            _store1(base + _U(pos + X + 2), _U8(48))
            return pos + X + 3
        return pos + X + 1
    _store1(base + _U(pos), _U8(first & _U(255)))  # d.ddde+XX
    _store1(base + _U(pos + 1), _U8(46))
    pos += 1 + nd if nd > 1 else 1
    _store1(base + _U(pos), _U8(101))
    _store1(base + _U(pos + 1), _U8(43))
    if X < 0:
        _store1(base + _U(pos + 1), _U8(45))
        X = -X
    pos += 2
    if X >= 100:
        _store1(base + _U(pos), _U8(48 + X // 100))
        X = X % 100
        pos += 1
    _store1(base + _U(pos), _PAIRS[2 * X])
    _store1(base + _U(pos + 1), _PAIRS[2 * X + 1])
    return pos + 2


@njit(error_model="numpy")
def _format_block(t, values, is_int, prec, buf, row_ok, share_min_rows):  # pragma: no cover - compiled
    """Rows ``t;v1;...;vn\\n`` into buf (which has 32 bytes of slack after the longest text);
    returns (byte count, rows left out, rows written with the constant columns copied). A row
    with a field the compiled path cannot vouch for is left out and flagged False in row_ok. In
    a block of at least ``share_min_rows`` rows, the columns whose values are the same bit for
    bit in every row are formatted in the first row the compiled path accepts (the template)
    and their bytes copied into the rows after it."""
    pos = 0
    base = buf.ctypes.data
    tb = t.view(np.uint64)
    vb = values.view(np.uint64)
    top = 10.0**prec
    bottom = 10.0 ** (prec - 1)
    bad = 0
    copied = 0
    n = values.shape[0]
    m = values.shape[1]
    # one allocation for the per-column scratch (each np.empty costs ~60 ns: a block of 20 rows
    # formats in ~15 us)
    scratch = np.empty(11 * m + 3, np.int64)
    kinds = scratch[:m]  # a row's decimal forms first (independent of one another),
    negs = scratch[m:2 * m]  # then its text (each field's place depends on the last's length)
    ns = scratch[2 * m:3 * m].view(np.uint64)
    widths = scratch[3 * m:4 * m]
    exps = scratch[4 * m:5 * m]
    fixed_below = scratch[5 * m:6 * m]
    for c in range(m):
        fixed_below[c] = 16 if is_int[c] else prec
    # constant columns: found first; once the template row is written, rows format only the
    # other columns, cols[:nvar], and copy the template's bytes of the constant runs between them
    same = scratch[6 * m:7 * m]
    pending = False  # constant columns found, the template row not yet written
    if n >= share_min_rows and m > 0:
        same[:] = 1
        pending = True
        for r in range(1, n):
            for c in range(m):
                same[c] &= np.int64(vb[r, c] == vb[0, c])
            if r & (r - 1) == 0:  # after rows 1, 2, 4, 8, ...: stop when no column is left
                left = 0
                for c in range(m):
                    left |= same[c]
                if left == 0:
                    pending = False
                    break
        if pending:
            pending = False
            for c in range(m):
                if same[c]:
                    pending = True
    shared = False  # the template is written: rows take the short path
    fstart = scratch[7 * m:8 * m + 1]  # where the template row's fields start (m: its end)
    cols = scratch[8 * m + 1:9 * m + 1]
    nvar = 0
    run_len = scratch[9 * m + 1:10 * m + 2]  # bytes of the constant fields before cols[j] (j = nvar: after the last)
    run_word = scratch[10 * m + 2:11 * m + 3]  # where they start in run_words
    # a field is ';' and <= 22 bytes: a run of k fields fits in 3 k words, every run starts at a word
    run_words = np.empty(4 * m + 1, np.uint64)
    run_bytes = run_words.ctypes.data
    for r in range(n):
        row_start = pos
        good = True
        # the decimal forms of the fields this row formats: every column, or once the template
        # is written only the varying ones, cols[:nvar]
        for j in range(nvar if shared else m):
            c = cols[j] if shared else j
            kinds[j], negs[j], ns[j], widths[j], exps[j] = _field_decimal(values[r, c], vb[r, c], is_int[c], prec, top,
                                                                          bottom)
        kind, neg, nn, width, X = _repr_decimal(t[r], tb[r])  # the time: repr
        if kind == _PYTHON:
            good = False
        else:
            pos = _put_field(base, pos, kind, neg, nn, width, X, 16, True)
            if shared:
                for j in range(nvar + 1):
                    length = run_len[j]
                    if length > 0:  # the constant fields before this one, a word at a time
                        w0 = run_word[j]
                        for w in range((length + 7) >> 3):
                            _store8(base + _U(pos + 8 * w), run_words[w0 + w])
                        pos += length
                    if j == nvar:
                        break
                    if kinds[j] == _PYTHON:
                        good = False
                        break
                    _store1(base + _U(pos), _U8(59))  # ;
                    pos = _put_field(base, pos + 1, kinds[j], negs[j], ns[j], widths[j], exps[j], fixed_below[cols[j]], False)
            else:
                for c in range(m):
                    if kinds[c] == _PYTHON:
                        good = False
                        break
                    fstart[c] = pos
                    _store1(base + _U(pos), _U8(59))  # ;
                    pos = _put_field(base, pos + 1, kinds[c], negs[c], ns[c], widths[c], exps[c], fixed_below[c], False)
        if not good:
            pos = row_start
            row_ok[r] = False
            bad += 1
            continue
        fstart[m] = pos
        _store1(base + _U(pos), _U8(10))  # \n
        pos += 1
        row_ok[r] = True
        if shared:
            copied += 1
        if pending:  # this row is the template: its constant fields' bytes, run by run
            pending = False
            shared = True
            words = 0
            run_start = -1
            for c in range(m + 1):
                if c < m and same[c]:
                    if run_start < 0:
                        run_start = fstart[c]
                    continue
                length = 0
                if run_start >= 0:
                    length = fstart[c] - run_start
                    for k in range(length):
                        _store1(run_bytes + _U(8 * words + k), buf[run_start + k])
                run_len[nvar] = length
                run_word[nvar] = words
                words += (length + 7) >> 3
                run_start = -1
                if c < m:
                    cols[nvar] = c
                    nvar += 1
    return pos, bad, copied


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


def _python_row(row_format: str, t: float, row: list[float], is_int: np.ndarray) -> str:
    return row_format % (t, *[int(v) if is_int[c] else v for c, v in enumerate(row)])


def format_rows(t: np.ndarray, values: np.ndarray, is_int: np.ndarray, prec: int, row_format: str) -> str:
    """The text of ``len(t)`` sensor-log rows (``repr`` times, ``%.{prec}g`` floats, integer
    columns of whole values as integers), identical to ``row_format % (t, *row)`` per row;
    rows the compiled path flags are formatted with ``row_format``. Columns holding one value
    (bit for bit) in every row of a block of 3 rows or more are formatted once and copied into
    the other rows (module docstring): the same text, cheaper. Integer columns must hold
    finite whole numbers (:func:`block_fault` checks them; the writers call it first); the
    compiled path writes ``;`` between values and ``\n`` after a row, as the writers' formats do.

    Raises :class:`~teleonudge.models.config.ParameterError` for ``prec`` < 1 or shapes that do
    not match (``t`` (n,), ``values`` (n, m), ``is_int`` (m,))."""
    vals = np.ascontiguousarray(values, dtype=float)
    tt = np.ascontiguousarray(t, dtype=float)
    if not (isinstance(prec, (int, np.integer)) and prec >= 1):
        raise ParameterError(f"format_rows: prec = {prec!r} must be an integer >= 1 (significant digits)")
    if vals.ndim != 2 or tt.shape != (vals.shape[0],) or np.shape(is_int) != (vals.shape[1],):
        raise ParameterError(f"format_rows: shapes t {tt.shape}, values {vals.shape}, is_int {np.shape(is_int)} must be "
                             "(n,), (n, m), (m,)")
    n = tt.shape[0]
    if prec > MAX_PRECISION or not COMPILED:  # N >= 2**53: beyond the exact double-double rounding
        return "".join(_python_row(row_format, a, row, is_int) for a, row in zip(tt.tolist(), vals.tolist()))
    # per row: a time <= 24 bytes, per value ';' and <= 22 bytes ('-' 15 digits '.' 'e-100',
    # '-0.000' 15 digits; an integer < 1e15: '-' 15 digits), '\n'; 32 bytes of store slack
    buf = np.empty(n * (26 + vals.shape[1] * (max(prec, 15) + 8)) + 32, dtype=np.uint8)
    row_ok = np.empty(n, dtype=np.bool_)
    used, bad, _ = _format_block(tt, vals, is_int, prec, buf, row_ok, _SHARE_MIN_ROWS)
    text = str(buf[:used], "ascii")
    if not bad:
        return text
    # splice Python-formatted rows in where the compiled path declined (near-ties, extremes)
    lines = text.splitlines(keepends=True)
    out, j = [], 0
    for r in range(n):
        if row_ok[r]:
            out.append(lines[j])
            j += 1
        else:
            out.append(_python_row(row_format, tt.item(r), vals[r].tolist(), is_int))
    return "".join(out)


_KERNELS_LOADED = False


def load_kernels() -> None:
    """Load the compiled kernels now (from numba's disk cache, tens of ms; compiled on a cold
    cache) with the argument types the writers pass — row blocks contiguous, or strided views
    of the loop recorder's buffers for :func:`block_fault` — so the first block of a running
    trial does not pay for it. Once per process; nothing without numba."""
    global _KERNELS_LOADED
    if _KERNELS_LOADED or not COMPILED:
        return
    t = np.zeros(2)
    rows = np.zeros((2, 3))  # two rows: numpy calls a one-row column slice contiguous
    for v in (rows, rows[:, 1:]):  # C-contiguous and strided (a recorder buffer's columns)
        block_fault(t, v, np.zeros(0, dtype=np.int64))
    format_rows(t, rows, np.zeros(3, dtype=np.bool_), 12, "%r;%.12g;%.12g;%.12g\n")
    _KERNELS_LOADED = True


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
