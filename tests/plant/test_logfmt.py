"""The compiled row formatter of the sensor logs' fast path (plant/_logfmt.py) against Python's
own ``%`` formatting and ``repr``, byte for byte: random values over all magnitudes, random bit
patterns, exact and near ties at the last digit, powers of ten and two and their neighbours,
the 'g' and repr layout boundaries, integers, subnormals, NaN / inf / -0, times of 1..17
digits; that the compiled path formats ordinary rows itself (an equality with Python alone
would also hold if every row fell back to Python); and the writer's block path against its
per-row path."""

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
    cfg = LogConfig()
    with SensorLogWriter(tmp_path / "a.csv", schema, cfg) as a:
        for i in range(n):
            a.write_values(float(t[i]), v[i])
    with SensorLogWriter(tmp_path / "b.csv", schema, cfg) as b:
        for s in range(0, n, 37):
            b.write_rows(t[s:s + 37], v[s:s + 37])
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
        python_rows += F._format_block(tt, v, is_int, prec, buf, np.empty(tt.size, dtype=np.bool_))[1]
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
    assert F._format_block(t, v, is_int, 12, buf, row_ok)[1] == 0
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


@pytest.mark.skipif(not F.COMPILED, reason="needs numba")
def test_writer_creation_loads_every_kernel_signature_a_trial_uses(tmp_path):
    """A sensor-log writer loads the formatter's kernels when it is created (load_kernels), with
    the argument types the loop's drains pass: a trial afterwards adds no signature (it would
    otherwise load or compile one at its first drain, inside the running loop)."""
    from teleonudge.plant.runtime import LockstepRuntime, TrialSpec

    SensorLogWriter(tmp_path / "arm.csv", ARM_SCHEMA).close()

    def signatures():
        return {str(s) for f in (F.block_fault, F._format_block) for s in f.nopython_signatures}

    loaded = signatures()
    assert len(loaded) >= 3  # block_fault: contiguous and strided rows; _format_block
    LockstepRuntime(TrialSpec(operator="scripted", duration=0.5, seed=0, out=tmp_path / "trial")).run()
    assert signatures() == loaded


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
