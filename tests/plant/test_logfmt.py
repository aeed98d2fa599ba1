"""The compiled row formatter of the sensor logs' fast path (plant/_logfmt.py) against Python's
own ``%`` formatting, byte for byte: random values over all magnitudes, random bit patterns,
exact and near ties at the last digit, the 'g' layout boundaries, integers, NaN / inf / -0; and
the writer's block path against its per-row path."""

from __future__ import annotations

import numpy as np
import pytest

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


def test_block_times_cache_is_one_immutable_entry_safe_across_threads() -> None:
    """The block-times cache is one tuple read once (live processes format logs from several
    threads): threads formatting blocks with different times, each a few hundred times,
    always get Python's text for their own times (a cache read in steps could pair one block's
    key with another block's times), and the cached arrays cannot be altered."""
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
    c = F._T_CACHE
    assert isinstance(c, tuple) and len(c) == 3
    assert not c[1].flags.writeable and not c[2].flags.writeable
