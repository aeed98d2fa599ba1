"""The compiled row formatter of the sensor logs' fast path (plant/_logfmt.py) against Python's
own ``%`` formatting and ``repr``, byte for byte: random values over all magnitudes, random bit
patterns, exact and near ties at the last digit, powers of ten and two and their neighbours,
the 'g' and repr layout boundaries, integers, subnormals, NaN / inf / -0, times of 1..17
digits; that the compiled path formats ordinary rows itself (an equality with Python alone
would also hold if every row fell back to Python); blocks with constant columns (formatted once
and copied) against Python and against the full path, with random constant-column masks; and
the writer's block path against its per-row path."""

from __future__ import annotations

import numpy as np
import pytest

from teleonudge.models.config import ParameterError
from teleonudge.plant import _logfmt as F
from teleonudge.plant.logs import ARM_SCHEMA, HAPTIC_SCHEMA, LogConfig, SensorLogWriter


def _python(t: np.ndarray, v: np.ndarray, is_int: np.ndarray, fmt: str) -> str:
    return "".join(fmt % (a, *[int(x) if is_int[c] else x for c, x in enumerate(row)]) for a, row in zip(t.tolist(), v.tolist()))


@pytest.mark.parametrize("prec", [6, 9, 12, 15, 17])
def test_compiled_g_format_equals_python(prec: int) -> None:
    rng = np.random.default_rng(prec)
    n = 4000
    bits = rng.integers(0, 2**63, size=n, dtype=np.int64).view(np.float64)
    bits = bits[np.isfinite(bits)] * rng.choice([-1.0, 1.0], size=bits[np.isfinite(bits)].size)
    ties = (rng.integers(10 ** (prec - 1), 10**prec, size=n) + 0.5) * 10.0 ** rng.integers(-12, 4, size=n)
    edges = np.array([0.0, -0.0, 1.0, -1.0, 0.5, 1e-4, 9.99999e-5, 1e-5, 10.0**prec, 10.0 ** (prec - 1), 10.0**prec - 0.5,
                      9.9999999999995e5, 123456789012.5, 0.1, 0.3, 1e16, 1e17, 1e22, 1e-300, 5e-324, 1.7e308,
                      np.inf, -np.inf, np.nan, 2.0**-1074, 1e200, 1e-200])
    vals = np.concatenate([rng.normal(size=n) * 10.0 ** rng.integers(-25, 25, size=n), bits, ties,
                           np.nextafter(ties, np.inf), np.nextafter(ties, -np.inf), edges])
    t = np.arange(vals.size) * 0.001  # times with float noise (0.009000000000000001 ...): repr'd exactly
    fmt = f"%r;%.{prec}g\n"
    is_int = np.zeros(1, dtype=np.bool_)
    assert F.format_rows(t, vals.reshape(-1, 1), is_int, prec, fmt) == _python(t, vals.reshape(-1, 1), is_int, fmt)


def test_rows_with_integer_columns_equal_python() -> None:
    rng = np.random.default_rng(3)
    v = rng.normal(size=(300, 6)) * 10.0 ** rng.integers(-8, 8, size=(300, 6))
    is_int = np.array([True, False, True, False, False, True])
    v[:, is_int] = rng.integers(-20, 20, size=(300, 3))
    v[7, 1] = np.nan
    fmt = "%r;%d;%.12g;%d;%.12g;%.12g;%d\n"
    t = np.arange(300) * 0.005
    assert F.format_rows(t, v, is_int, 12, fmt) == _python(t, v, is_int, fmt)


@pytest.mark.parametrize("schema", [ARM_SCHEMA, HAPTIC_SCHEMA])
def test_block_write_equals_per_row_write(tmp_path, schema) -> None:  # noqa: ANN001
    rng = np.random.default_rng(4)
    n = 250
    v = rng.normal(size=(n, schema.width)) * 10.0 ** rng.integers(-10, 5, size=(n, schema.width))
    ints = [i for i, c in enumerate(schema.columns[1:]) if c in schema.integer_columns]
    v[:, ints] = rng.integers(0, 10, size=(n, len(ints)))
    v[3, 5] = np.inf
    t = np.arange(n) * 0.005
    _assert_block_write_equals_row_write(tmp_path, schema, t, v, 37)


def _assert_block_write_equals_row_write(tmp_path, schema, t, v, chunk) -> None:  # noqa: ANN001
    """The same rows through write_values one by one and through write_rows in blocks of
    ``chunk`` give the same file."""
    cfg = LogConfig()
    with SensorLogWriter(tmp_path / "a.csv", schema, cfg) as a:
        for i in range(len(t)):
            a.write_values(float(t[i]), v[i])
    with SensorLogWriter(tmp_path / "b.csv", schema, cfg) as b:
        for s in range(0, len(t), chunk):
            b.write_rows(t[s:s + chunk], v[s:s + chunk])
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()


def test_block_write_refuses_what_the_row_write_refuses(tmp_path) -> None:  # noqa: ANN001
    from teleonudge.plant.logs import LogError

    w = SensorLogWriter(tmp_path / "c.csv", ARM_SCHEMA, LogConfig())
    v = np.zeros((2, ARM_SCHEMA.width))
    with pytest.raises(LogError, match="integer column global_state"):
        w.write_rows([0.0, 0.005], np.where(np.arange(ARM_SCHEMA.width) == 0, 0.5, v))
    with pytest.raises(LogError, match="must not decrease"):
        w.write_rows([0.01, 0.005], v)
    with pytest.raises(LogError, match="shape"):
        w.write_rows([0.0], v)
    w.write_rows([0.02, 0.025], v)
    with pytest.raises(LogError, match="must not decrease"):
        w.write_rows([0.0], v[:1])
    w.close()


def test_formatting_from_several_threads_gives_each_its_own_text() -> None:
    """Live processes format logs from several threads: the formatter keeps no state between
    calls, so threads formatting blocks with different times and values, each a few hundred
    times, always get Python's text for their own block."""
    import threading

    fmt = "%r;%.12g;%d\n"
    is_int = np.array([False, True])
    blocks = []
    for k in range(4):
        t = (np.arange(50) + 1000 * k) * 0.005 + k * 1e-7
        v = np.column_stack([np.sin(t), np.arange(50) % 3]).astype(float)
        want = "".join(fmt % (a, b, int(c)) for a, (b, c) in zip(t.tolist(), v.tolist()))
        blocks.append((t, v, want))
    bad: list[int] = []

    def work(k: int) -> None:
        for i in range(300):
            t, v, want = blocks[(k + i) % len(blocks)]
            if F.format_rows(t, v, is_int, 12, fmt) != want:
                bad.append(k)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert bad == []


# --------------------------------------------------------------------------------------------
# large randomized comparisons (value '%.Pg' and time repr), and what the compiled path covers
# --------------------------------------------------------------------------------------------


def _mismatches(t: np.ndarray, vals: np.ndarray, prec: int) -> tuple[int, int]:
    """(rows differing from Python's ``'%r;%.{prec}g'``, rows the compiled path left to Python)
    of the rows (t[i], vals[i]), in blocks of 100 000."""
    fmt = f"%r;%.{prec}g\n"
    is_int = np.zeros(1, dtype=np.bool_)
    bad = python_rows = 0
    for s in range(0, vals.size, 100_000):
        v = np.ascontiguousarray(vals[s:s + 100_000], dtype=float).reshape(-1, 1)
        tt = np.ascontiguousarray(t[s:s + 100_000], dtype=float)
        buf = np.empty(tt.size * 64 + 32, dtype=np.uint8)
        python_rows += F._format_block(tt, v, is_int, prec, buf, np.empty(tt.size, dtype=np.bool_), F._SHARE_MIN_ROWS)[1]
        got = F.format_rows(tt, v, is_int, prec, fmt)
        want = "".join(fmt % (a, b) for a, b in zip(tt.tolist(), v[:, 0].tolist()))
        if got != want:
            g, w = got.splitlines(), want.splitlines()
            bad += sum(1 for a, b in zip(g, w) if a != b) + abs(len(g) - len(w))
    return bad, python_rows


def _value_cases(rng: np.random.Generator, m: int, prec: int) -> dict[str, np.ndarray]:
    """Values of every kind the formatter meets or must refuse, ``m`` per random family."""
    sign = lambda n: rng.choice([-1.0, 1.0], size=n)  # noqa: E731
    ties_n = rng.integers(10 ** (prec - 1), 10**prec, size=m)
    ties = (ties_n + 0.5) * 10.0 ** rng.integers(-25, 10, size=m).astype(float)  # decimal ties (as doubles)
    ulp = np.spacing(ties)
    p10 = 10.0 ** np.arange(-320, 309)
    p2 = 2.0 ** np.arange(-1074, 1024)
    pts = [np.concatenate([p10, p2])]
    for d in (1, 2, 3):
        up, down = pts[0].copy(), pts[0].copy()
        for _ in range(d):
            up, down = np.nextafter(up, np.inf), np.nextafter(down, -np.inf)
        pts += [up, down]
    powers = np.concatenate(pts)
    dyadic = rng.integers(10 ** (prec - 1), 10**prec, size=m) + 0.5  # exact ties at the last digit
    layout = []
    for X in range(-7, prec + 3):  # around 10**X, where rounding moves the exponent or the layout
        for f in (1.0, 1 - 0.5 * 10.0 ** -prec, 1 - 0.49 * 10.0 ** -prec, 1 - 0.51 * 10.0 ** -prec):
            y = 10.0**X * f
            layout += [y, np.nextafter(y, 0.0), np.nextafter(y, np.inf)]
    return {
        "normal * 10**U(-30, 30)": rng.normal(size=m) * 10.0 ** rng.uniform(-30, 30, size=m),
        "random bit patterns": rng.integers(0, 2**64, size=m, dtype=np.uint64).view(np.float64),
        "decimal ties and neighbours": np.concatenate([ties, np.nextafter(ties, np.inf), np.nextafter(ties, -np.inf)]) * sign(3 * m),
        "ties + (k + 1/2) ulp": ties + (rng.integers(-4, 5, size=m) + 0.5) * ulp,
        "exact dyadic ties": np.concatenate([dyadic, dyadic / 2.0 ** rng.integers(1, 20, size=m)]),
        "powers of 10 and 2, +-1..3 ulp": np.concatenate([powers, -powers]),
        "integers": np.concatenate([np.arange(-20000, 20000), rng.integers(-10**15, 10**15, size=m)]).astype(float),
        "layout boundaries": np.array(layout),
        "subnormals and specials": np.concatenate([
            rng.integers(1, 2**52, size=m // 10, dtype=np.uint64).view(np.float64) * sign(m // 10),
            [5e-324, -5e-324, 2.2250738585072014e-308, 0.0, -0.0, np.nan, -np.nan, np.inf, -np.inf,
             1.7976931348623157e308, -1.7976931348623157e308]]),
    }


def _time_cases(rng: np.random.Generator, m: int) -> dict[str, np.ndarray]:
    """Times: the drains' grids with float noise (16-17 digit reprs), short decimals, random
    doubles (17 digits), integers, the repr layout boundaries and the range edges."""
    short = np.concatenate([rng.integers(1, 10**d, size=m // 16) / 10.0 ** rng.integers(0, 22, size=m // 16) for d in range(1, 17)])
    edges = np.array([0.0, -0.0, 1e-5, 1e-4, 9.9999e-5, 1e-8, 9.99e-9, 1e15, 1e16, 999999999999999.9, 0.1, 0.3, 1.0, 2.0**-26,
                      2.0**49, 2.0**50, 123456789012345.6, 1e22, 1e23, 5e-324, np.nextafter(1e-4, 0.0), np.nextafter(1e15, 0.0)])
    grid = np.arange(m) * 0.005
    return {
        "k * 0.005": grid,
        "k * 0.005 + 12.345": grid + 12.345,
        "cumsum 0.001": np.cumsum(np.full(m, 0.001)),
        "cumsum 0.005": np.cumsum(np.full(m, 0.005)),
        "10**U(-9, 16)": 10.0 ** rng.uniform(-9, 16, size=m),
        "short decimals": short,
        "integers": rng.integers(0, 10**15, size=m).astype(float),
        "negative": -grid[:1000],
        "edges": np.concatenate([edges, -edges]),
    }


def _assert_all_equal_python(m: int, precisions: tuple[int, ...], seed: int) -> None:
    rng = np.random.default_rng(seed)
    found = {}
    for prec in precisions:
        for name, vals in _value_cases(rng, m, prec).items():
            found[f"%.{prec}g {name}"] = _mismatches(np.zeros(vals.size), vals, prec)[0]
    for name, t in _time_cases(rng, m).items():
        found[f"repr {name}"] = _mismatches(t, np.zeros(t.size), 12)[0]
    assert found == {k: 0 for k in found}


def test_randomized_comparison_with_python() -> None:
    """~0.6 M values and times over every family, three precisions: 0 mismatches."""
    _assert_all_equal_python(20_000, (12, 6, 15), seed=11)


@pytest.mark.slow
def test_large_randomized_comparison_with_python() -> None:
    """Several million values (and times) over every family, precisions 1..15: 0 mismatches."""
    _assert_all_equal_python(250_000, (12, 15, 1, 3, 6, 9, 14), seed=12)


def test_compiled_path_formats_ordinary_rows_itself() -> None:
    """Rows of sensor-like values and drain-grid times (whose reprs have 1..17 digits) are
    formatted in compiled code, not handed back to Python; exact ties at the last digit whose
    scaled value is exact in binary are rounded half-even in compiled code too; only
    near-ties, extreme magnitudes and out-of-range times go to Python."""
    rng = np.random.default_rng(5)
    n = 2000
    t = np.cumsum(np.full(n, 0.005)) + 3.0  # 0.005, 3.0100000000000002, ...: 2..17 digits
    assert len({len(repr(x)) for x in t.tolist()}) > 5
    v = rng.normal(size=(n, 8)) * 10.0 ** rng.uniform(-12, 8, size=(n, 8))
    v[::7, 3] = 0.0
    v[::11, 5] = -0.0
    v[5, 2], v[6, 2], v[7, 2] = np.nan, np.inf, -np.inf
    is_int = np.zeros(8, dtype=np.bool_)
    buf = np.empty(n * 300, dtype=np.uint8)
    row_ok = np.empty(n, dtype=np.bool_)
    assert F._format_block(t, v, is_int, 12, buf, row_ok, F._SHARE_MIN_ROWS)[1] == 0
    assert _mismatches(t, v[:, 0], 12) == (0, 0)

    # exact ties at the last digit, the scaled value exact in binary: rounded half-even, compiled
    for prec, x in [(12, 123456789012.5), (12, 123456789013.5), (1, 2.5), (1, 3.5), (2, 0.125), (15, 1e15 + 1.0)]:
        assert _mismatches(np.zeros(1), np.array([x]), prec) == (0, 0), (prec, x)
    # decimal near-ties within the guard (1.005 is 1.00499999999999989...; 0.45 is 0.4500...0111)
    for prec, x in [(3, 1.005), (3, 2.675), (3, 1.115), (1, 0.35), (1, 0.45), (12, 1e250), (12, 5.55e-301)]:
        assert _mismatches(np.zeros(1), np.array([x]), prec) == (0, 1), (prec, x)
    far_times = np.array([1e15, 1e16, 9e-9, 2.0**-26])  # out of range; a power of two needing 17 digits
    assert _mismatches(far_times, np.zeros(4), 12) == (0, 4)


def test_integer_columns_beyond_the_compiled_range_and_signed_zero() -> None:
    """Whole values of 1e15 and more in an integer column go to Python ('%d' prints every digit);
    -0.0 prints 0."""
    fmt = "%r;%d;%d\n"
    is_int = np.array([True, True])
    v = np.array([[1e15, -0.0], [-1e20, 999999999999999.0], [3.0, -7.0], [2.0**63, 1.0]])
    t = np.arange(4) * 0.005
    assert F.format_rows(t, v, is_int, 12, fmt) == _python(t, v, is_int, fmt)


def test_self_check_reports_no_mismatch() -> None:
    for prec in (1, 6, 12, 15):
        assert F.self_check(prec=prec, n=5000) == 0


@pytest.mark.parametrize("prec, t, values, is_int, what", [
    (0, np.zeros(2), np.zeros((2, 3)), np.zeros(3, bool), r"prec = 0 must be an integer >= 1"),
    (12, np.zeros(3), np.zeros((2, 3)), np.zeros(3, bool), r"shapes t \(3,\), values \(2, 3\), is_int \(3,\)"),
    (12, np.zeros(2), np.zeros((2, 3)), np.zeros(2, bool), r"is_int \(2,\) must be"),
    (12, np.zeros(2), np.zeros(2), np.zeros(1, bool), r"values \(2,\)"),
])
def test_format_rows_refuses_what_it_cannot_format_exactly(prec, t, values, is_int, what):
    """A precision below 1 digit printed wrong text (e.g. '0e-198' for Python's '1e-198' at
    prec 0) and a short is_int was read past its end: both are refused, naming the problem."""
    with pytest.raises(ParameterError, match=what):
        F.format_rows(t, values, is_int, prec, "%r;%.12g;%.12g;%.12g\n")


# --------------------------------------------------------------------------------------------
# constant columns: formatted in the block's first accepted row, copied into the rows after it
# --------------------------------------------------------------------------------------------

_NO_SHARING = 2**62  # a share_min_rows no block reaches: every row formatted in full


def _nan(payload: int) -> float:
    return float(np.array([payload], dtype=np.uint64).view(np.float64)[0])


def _constant_candidates(rng: np.random.Generator, prec: int, k: int) -> np.ndarray:
    """Values a constant (or varying) float column may hold: sensor-like magnitudes, signed
    zeros, NaNs with payloads (quiet, signalling, negative), infinities, exact and near decimal
    ties at the last digit with their neighbours, values around 10**X where rounding moves the
    exponent or the layout, the compiled range's edges 2**-660 .. 2**661 and beyond (handed to
    Python), subnormals and the extreme doubles."""
    ties = (rng.integers(10 ** (prec - 1), 10**prec, size=k) + 0.5) * 10.0 ** rng.integers(-20, 8, size=k).astype(float)
    dyadic = rng.integers(10 ** (prec - 1), 10**prec, size=k) + 0.5  # exact ties (compiled, half-even)
    layout = np.array([10.0**X * f for X in range(-6, prec + 2) for f in (1.0, 1 - 0.5 * 10.0**-prec, 1 - 0.49 * 10.0**-prec)])
    edges = np.array([2.0**-660, 2.0**-661, 2.0**661, 2.0**662, np.nextafter(2.0**-660, 0.0), np.nextafter(2.0**662, 0.0),
                      1e199, 1e-199, 1e250, 1e-250, 5e-324, 2.2250738585072014e-308, 1.7976931348623157e308])
    specials = np.array([0.0, -0.0, np.nan, -np.nan, _nan(0x7FF8000000000123), _nan(0x7FF0000000000001), _nan(0xFFF8DEADBEEF0000),
                         np.inf, -np.inf, 1.0, -1.0, 0.5, 5.0, 1.5, 0.38, 0.15, 0.7071067811865476, 1e-5, 1e-4, 9.99999999999995e-5,
                         123456789012.5, 1.005, 2.675, 0.45])
    return np.concatenate([rng.normal(size=k) * 10.0 ** rng.uniform(-30, 30, size=k), ties, np.nextafter(ties, np.inf),
                           np.nextafter(ties, -np.inf), dyadic, layout, edges, -edges, specials])


def _integer_candidates(rng: np.random.Generator, k: int) -> np.ndarray:
    """Whole values of an integer column: states, zeros of both signs, large values and those
    from 1e15 on ('%d' of every digit: Python's)."""
    return np.concatenate([rng.integers(-10**6, 10**6, size=k).astype(float), rng.integers(-10**15 + 1, 10**15, size=k).astype(float),
                           [0.0, -0.0, 5.0, -7.0, 1.0, 999999999999999.0, -999999999999999.0, 1e15, -1e20, 2.0**63]])


def _random_block(rng: np.random.Generator, prec: int, floats: np.ndarray, ints: np.ndarray):  # noqa: ANN202
    """A block of random shape and a random constant-column mask (its density random too):
    varying columns of random magnitudes with specials sprinkled in, constant columns of one
    candidate each (some with a twin in a few rows: 0.0 and -0.0, another NaN payload, the next
    double), integer columns anywhere; times on a drain grid with float noise, now and
    then one or two out of the compiled range (a row left to Python before or after the
    template row)."""
    n = int(rng.choice([1, 2, 3, 4, 5, 8, 20, 64, 140]))
    m = int(rng.integers(1, 61))
    is_int = rng.random(m) < 0.25
    v = rng.normal(size=(n, m)) * 10.0 ** rng.uniform(-12, 12, size=(n, m))
    sprinkle = rng.random((n, m)) < 0.03
    v[sprinkle] = rng.choice(floats, size=int(sprinkle.sum()))
    v[:, is_int] = rng.choice(ints[:-4], size=(n, int(is_int.sum())))  # varying integers below 1e15
    const = rng.random(m) < rng.uniform(0.0, 1.0)
    for c in np.flatnonzero(const):
        v[:, c] = rng.choice(ints if is_int[c] else floats)
        if n > 1 and rng.random() < 0.3:  # almost constant: a twin of the value (other bits) in some rows
            with np.errstate(all="ignore"):  # the next double of the largest is inf
                x, twin = [(0.0, -0.0), (-0.0, 0.0), (np.nan, _nan(0x7FF8000000000001 + int(rng.integers(0, 99)))),
                           (v[0, c], np.nextafter(v[0, c], np.inf))][int(rng.integers(0, 2 if is_int[c] else 4))]
            v[:, c] = x
            v[rng.random(n) < 0.3, c] = twin
    t = 3.0 + np.cumsum(np.full(n, 0.005)) + float(rng.choice([0.0, 1e-9, 12.345]))
    if rng.random() < 0.15:
        t[rng.integers(0, n, size=int(rng.integers(1, 3)))] = 1e16  # repr beyond the compiled range
    return t, v, is_int


def _row_format(is_int: np.ndarray, prec: int) -> str:
    return ";".join(["%r", *["%d" if i else f"%.{prec}g" for i in is_int]]) + "\n"


def _kernel(t: np.ndarray, v: np.ndarray, is_int: np.ndarray, prec: int, share_min_rows: int) -> tuple[bytes, list[bool], int, int]:
    """(text, row_ok, rows left out, rows copied) of the compiled block formatter."""
    buf = np.empty(t.size * (26 + v.shape[1] * 23) + 32, dtype=np.uint8)
    row_ok = np.empty(t.size, dtype=np.bool_)
    used, bad, copied = F._format_block(t, v, is_int, prec, buf, row_ok, share_min_rows)
    return buf[:used].tobytes(), row_ok.tolist(), bad, copied


def _assert_blocks_equal_python(blocks: int, precisions: tuple[int, ...], seed: int) -> None:
    rng = np.random.default_rng(seed)
    copied_rows = shared_blocks = 0
    for prec in precisions:
        floats, ints = _constant_candidates(rng, prec, 200), _integer_candidates(rng, 50)
        for _ in range(blocks):
            t, v, is_int = _random_block(rng, prec, floats, ints)
            fmt = _row_format(is_int, prec)
            assert F.format_rows(t, v, is_int, prec, fmt) == _python(t, v, is_int, fmt), (prec, t, v, is_int)
            # the short path leaves the same rows to Python and writes the full path's bytes
            text, ok, bad, copied = _kernel(t, v, is_int, prec, F._SHARE_MIN_ROWS)
            assert (text, ok, bad) == _kernel(t, v, is_int, prec, _NO_SHARING)[:3]
            assert copied == 0 or t.size >= F._SHARE_MIN_ROWS
            copied_rows += copied
            shared_blocks += copied > 0
    # the short path was taken (the equalities above would also hold if it never was)
    assert shared_blocks > blocks * len(precisions) // 4 and copied_rows > 1000


@pytest.mark.skipif(not F.COMPILED, reason="needs numba")
def test_blocks_with_constant_columns_equal_python() -> None:
    """~1000 random blocks of 1..140 rows and 1..60 columns with random constant-column masks
    (NaN payloads, +-inf, +-0, integers, exact and near ties, extremes, layout boundaries), at
    the logs' precision and two others: Python's text, byte for byte, and the full path's."""
    _assert_blocks_equal_python(350, (12, 3, 15), seed=21)


@pytest.mark.slow
@pytest.mark.skipif(not F.COMPILED, reason="needs numba")
def test_many_blocks_with_constant_columns_equal_python() -> None:
    _assert_blocks_equal_python(1500, (12, 1, 2, 6, 9, 14, 15), seed=22)


@pytest.mark.skipif(not F.COMPILED, reason="needs numba")
def test_constant_columns_are_copied_from_the_first_accepted_row() -> None:
    """An arm-like block (NaN joints, engaged states 5, the top-down quaternion, zeros and -0,
    a few varying columns): every row after the first copies the constant columns. Rows the
    compiled path declines (a time it hands to Python) come before the template or between
    copied rows; a constant value it cannot vouch for (1e250) leaves every row to Python; a
    column of 0.0 and -0.0, or of NaNs with different payloads, is not constant."""
    rng = np.random.default_rng(7)
    n = 140
    is_int = np.zeros(20, dtype=np.bool_)
    is_int[[0, 1, 19]] = True
    v = np.empty((n, 20))
    v[:, 0:2] = 5.0
    v[:, 2:9] = np.nan
    v[:, 9:12] = rng.normal(size=(n, 3)) * 0.1 + 0.4
    v[:, 12:16] = [0.0, 1.0, 0.0, 0.0]
    v[:, 16] = -0.0
    v[:, 17] = rng.normal(size=n) * 1e-3
    v[:, 18] = 0.15
    v[:, 19] = 0.0
    t = np.cumsum(np.full(n, 0.005))
    fmt = _row_format(is_int, 12)

    def check(t: np.ndarray, v: np.ndarray) -> tuple[int, int]:
        assert F.format_rows(t, v, is_int, 12, fmt) == _python(t, v, is_int, fmt)
        text, ok, bad, copied = _kernel(t, v, is_int, 12, F._SHARE_MIN_ROWS)
        assert (text, ok, bad) == _kernel(t, v, is_int, 12, _NO_SHARING)[:3]
        return bad, copied

    assert check(t, v) == (0, n - 1)
    late = t.copy()
    late[[0, 1, 50]] = 1e16, 1e16, 1e16  # rows 0, 1 and 50 go to Python: the template is row 2
    assert check(late, v) == (3, n - 4)
    v_tie = v.copy()
    v_tie[[3, 90], 17] = 1234567890125000.0  # an exact tie at 12 digits, 10**-4 inexact: Python's, in copied rows
    assert check(t, v_tie) == (2, n - 3)
    v_far = v.copy()
    v_far[:, 18] = 1e250  # constant, but beyond the compiled range: no template, every row to Python
    assert check(t, v_far) == (n, 0)
    v_mix = v.copy()
    v_mix[::2, 16] = 0.0  # 0.0 and -0.0 differ in text: not constant
    v_mix[1::3, 2] = _nan(0x7FF8000000000123)  # another NaN payload: not constant ('nan' all the same)
    assert check(t, v_mix) == (0, n - 1)
    # blocks below the threshold are formatted in full; a single row is row_format % (t, *row)
    for k in range(1, F._SHARE_MIN_ROWS):
        assert check(t[:k], v[:k]) == (0, 0)
    assert F.format_rows(t[:1], v[:1], is_int, 12, fmt) == fmt % (t.item(0), *[int(x) if is_int[c] else x for c, x in enumerate(v[0].tolist())])


@pytest.mark.parametrize("schema", [ARM_SCHEMA, HAPTIC_SCHEMA])
def test_block_write_with_constant_columns_equals_per_row_write(tmp_path, schema) -> None:  # noqa: ANN001
    """The writers' block path with most columns constant (as in the model-level logs) writes
    the bytes of the per-row path."""
    rng = np.random.default_rng(8)
    n = 200
    v = rng.normal(size=(n, schema.width)) * 10.0 ** rng.integers(-6, 3, size=(n, schema.width))
    const = rng.random(schema.width) < 0.8
    v[:, const] = rng.choice([np.nan, 0.0, -0.0, 1.0, 0.38, 1.5, 0.7071067811865476, -np.inf], size=int(const.sum()))
    ints = [i for i, c in enumerate(schema.columns[1:]) if c in schema.integer_columns]
    v[:, ints] = 5.0
    v[::40, ints[0]] = 4.0
    t = np.arange(n) * 0.005
    _assert_block_write_equals_row_write(tmp_path, schema, t, v, 70)
