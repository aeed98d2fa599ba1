"""Benchmark: the sensor logs' compiled row formatter (teleonudge.plant._logfmt) against
Python's own ``%`` formatting (the per-row path of SensorLogWriter.write_values), same rows,
same run.

Three blocks: (1) 200 rows of 30 values ``normal * 0.3`` with times ``12.345 + 0.005 k`` (reprs
of 5..17 digits) — the kernel ``_format_block`` alone (best-of loop after a warm-up call) and
``format_rows`` including its Python part; (2) a drain-sized arm-log block, 20 rows of the
ARM_SCHEMA's 58 columns (two integer columns) with grid times, as SensorLogWriter.write_rows
formats it; (3) a model-level arm-log block, 200 rows of the ARM_SCHEMA's columns with 48 of
58 constant as in the model-level study's arm.csv (NaN joints, engaged states 5, the top-down
quaternions, zeros and -0; end-effector and reference positions, velocities and the grasp
flag varying) — ``format_rows`` as it is (constant columns formatted once per block and
copied), with that copying switched off (``_SHARE_MIN_ROWS`` beyond the block: every field
formatted in every row, the formatter before the copying) and Python's ``%``. Times are CPU
times of the calling thread (``time.thread_time``), best over repeats: the machine is shared.
Each text is compared with Python's byte for byte first.

    python benchmarks/logfmt.py [--quick]

The last line printed is one JSON object with the figures kernel_ns_per_value,
format_rows_ns_per_value, python_ns_per_value, speedup (python / format_rows), arm_block_us,
python_arm_block_us, arm_speedup, constant_block_ns_per_row, constant_block_unshared_ns_per_row,
python_constant_block_ns_per_row, constant_block_speedup (python / format_rows),
constant_copy_gain (unshared / format_rows) and identical.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from importlib import metadata

import numpy as np

from teleonudge.plant import _logfmt
from teleonudge.plant.logs import ARM_SCHEMA, LogConfig


def _best_seconds(fn, calls: int, repeats: int) -> float:  # noqa: ANN001
    """Best over ``repeats`` of the mean thread CPU time of ``calls`` calls [s]."""
    fn()  # warm-up (compilation, caches)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.thread_time()
        for _ in range(calls):
            fn()
        best = min(best, (time.thread_time() - t0) / calls)
    return best


def _python_rows(row_format: str, t: np.ndarray, v: np.ndarray, is_int: np.ndarray) -> str:
    """The rows as write_values formats them: one ``%`` per row."""
    return "".join(row_format % (a, *[int(x) if is_int[c] else x for c, x in enumerate(row)])
                   for a, row in zip(t.tolist(), v.tolist()))


def _model_level_arm_block(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` rows of an arm log as the model-level study writes them: no joint model (q, dq, tau,
    tau_ext NaN), both states engaged (5), the tool held top-down (quaternion 0, 1, 0, 0), no
    angular velocity, wrench or gripper width (0, -0 for one moment, NaN); the end effector and
    its reference moving smoothly, the grasp flag changing once."""
    columns = ARM_SCHEMA.columns[1:]
    col = {c: i for i, c in enumerate(columns)}
    v = np.zeros((n, len(columns)))
    v[:, [col["global_state"], col["local_state"]]] = 5.0
    for name in columns:
        if name.startswith(("q", "dq", "tau")) or name == "gripper_width":
            v[:, col[name]] = np.nan
    v[:, [col["ee_qx"], col["ref_qx"]]] = 1.0
    v[:, col["ee_mx"]] = -0.0
    t = np.cumsum(np.full(n, 0.005)) + 12.345
    path = 0.38 + 0.05 * np.sin(np.outer(t, [0.7, 1.1, 0.3])) + rng.normal(scale=1e-4, size=(n, 3))
    v[:, [col["ee_x"], col["ee_y"], col["ee_z"]]] = path
    v[:, [col["ee_vx"], col["ee_vy"], col["ee_vz"]]] = np.gradient(path, t, axis=0)
    v[:, [col["ref_x"], col["ref_y"], col["ref_z"]]] = path + rng.normal(scale=1e-3, size=(n, 3))
    v[n // 2:, col["grasped"]] = 1.0
    return t, v


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats (a smoke run)")
    args = parser.parse_args(argv)
    repeats = 3 if args.quick else 9
    if not _logfmt.COMPILED:
        raise SystemExit("logfmt benchmark: numba is not available (the compiled formatter is off)")
    rng = np.random.default_rng(0)
    prec = LogConfig().float_digits

    n, m = 200, 30
    t = np.arange(n) * 0.005 + 12.345
    v = rng.normal(size=(n, m)) * 0.3
    is_int = np.zeros(m, dtype=np.bool_)
    row_format = "%r;" + ";".join([f"%.{prec}g"] * m) + "\n"
    identical = _logfmt.format_rows(t, v, is_int, prec, row_format) == _python_rows(row_format, t, v, is_int)
    buf = np.empty(n * (26 + m * (max(prec, 15) + 8)) + 32, dtype=np.uint8)
    row_ok = np.empty(n, dtype=np.bool_)
    kernel = _best_seconds(lambda: _logfmt._format_block(t, v, is_int, prec, buf, row_ok, _logfmt._SHARE_MIN_ROWS), 50, repeats)
    rows = _best_seconds(lambda: _logfmt.format_rows(t, v, is_int, prec, row_format), 50, repeats)
    python = _best_seconds(lambda: _python_rows(row_format, t, v, is_int), 5, repeats)

    columns = ARM_SCHEMA.columns[1:]
    arm_int = np.array([c in ARM_SCHEMA.integer_columns for c in columns], dtype=np.bool_)
    arm_format = ";".join(["%r", *["%d" if i else f"%.{prec}g" for i in arm_int]]) + "\n"
    ta = 3.0 + np.cumsum(np.full(20, 0.005))
    va = rng.normal(size=(20, len(columns))) * 10.0 ** rng.integers(-3, 3, size=(20, len(columns)))
    va[:, arm_int] = rng.integers(0, 6, size=(20, int(arm_int.sum())))
    identical = identical and (_logfmt.format_rows(ta, va, arm_int, prec, arm_format) == _python_rows(arm_format, ta, va, arm_int))
    arm = _best_seconds(lambda: _logfmt.format_rows(ta, va, arm_int, prec, arm_format), 200, repeats)
    arm_python = _best_seconds(lambda: _python_rows(arm_format, ta, va, arm_int), 20, repeats)

    tc, vc = _model_level_arm_block(rng, 200)
    identical = identical and (_logfmt.format_rows(tc, vc, arm_int, prec, arm_format) == _python_rows(arm_format, tc, vc, arm_int))
    shared = _best_seconds(lambda: _logfmt.format_rows(tc, vc, arm_int, prec, arm_format), 50, repeats)
    default_min_rows = _logfmt._SHARE_MIN_ROWS
    try:
        _logfmt._SHARE_MIN_ROWS = 2**62  # no block copies its constant columns
        identical = identical and (_logfmt.format_rows(tc, vc, arm_int, prec, arm_format) == _python_rows(arm_format, tc, vc, arm_int))
        unshared = _best_seconds(lambda: _logfmt.format_rows(tc, vc, arm_int, prec, arm_format), 50, repeats)
    finally:
        _logfmt._SHARE_MIN_ROWS = default_min_rows
    const_python = _best_seconds(lambda: _python_rows(arm_format, tc, vc, arm_int), 5, repeats)
    n_const = int((vc.view(np.uint64) == vc.view(np.uint64)[0]).all(axis=0).sum())

    per_value = 1e9 / (n * m)
    figures = {
        "kernel_ns_per_value": round(kernel * per_value, 1),
        "format_rows_ns_per_value": round(rows * per_value, 1),
        "python_ns_per_value": round(python * per_value, 1),
        "speedup": round(python / rows, 1),
        "arm_block_us": round(arm * 1e6, 1),
        "python_arm_block_us": round(arm_python * 1e6, 1),
        "arm_speedup": round(arm_python / arm, 1),
        "constant_block_ns_per_row": round(shared * 1e9 / tc.size),
        "constant_block_unshared_ns_per_row": round(unshared * 1e9 / tc.size),
        "python_constant_block_ns_per_row": round(const_python * 1e9 / tc.size),
        "constant_block_speedup": round(const_python / shared, 1),
        "constant_copy_gain": round(unshared / shared, 2),
        "identical": bool(identical),
    }
    print(f"{n} rows x {m} values (%.{prec}g, times repr): kernel {figures['kernel_ns_per_value']} ns/value, "
          f"format_rows {figures['format_rows_ns_per_value']} ns/value, Python % {figures['python_ns_per_value']} ns/value "
          f"({figures['speedup']}x); arm block 20 x {len(columns)}: {figures['arm_block_us']} us vs Python "
          f"{figures['python_arm_block_us']} us ({figures['arm_speedup']}x)")
    print(f"model-level arm block {tc.size} x {len(columns)}, {n_const} columns constant: format_rows "
          f"{figures['constant_block_ns_per_row']} ns/row, without copying the constant columns "
          f"{figures['constant_block_unshared_ns_per_row']} ns/row ({figures['constant_copy_gain']}x), Python % "
          f"{figures['python_constant_block_ns_per_row']} ns/row ({figures['constant_block_speedup']}x); byte-identical: {identical}")
    versions = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": metadata.version("numba"),
        "teleonudge": metadata.version("teleonudge"),
    }
    print(json.dumps({"benchmark": "logfmt", "figures": figures, "peer": "Python % formatting (str.__mod__, repr)",
                      "versions": versions}))
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
