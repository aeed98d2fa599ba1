"""Measurement logs (thesis 5.4): 200 Hz sensor logs and the JSONL recommender log.

**Sensor logs** (``arm.csv``, ``head.csv``, ``haptic.csv``): one header line with the column
names, then one line per sample of semicolon-separated numbers, readable with
``pandas.read_csv(path, sep=";")``. The first column ``t`` is the common time base [s]
(simulated time in the lockstep runtime, the central controller's clock live). Columns per
device are the schemas :data:`ARM_SCHEMA`, :data:`HEAD_SCHEMA`, :data:`HAPTIC_SCHEMA`
(:func:`describe_schema` lists names and units). The time is written exactly (Python's
shortest round-trip ``repr``), other floats with ``float_digits`` significant digits
(``%.12g`` by default: relative rounding <= 5e-12; 17 digits read back bit-identically with
pandas' default parser),
integer columns (state codes of :data:`~teleonudge.plant.state_machines.STATE_CODES`, 0/1
flags) as integers. A NaN sensor value is written as ``nan`` and +-infinity as ``inf`` /
``-inf``: pandas' default parser reads these as NaN and +-inf (nothing else in the file is
non-numeric). Note that pandas infers int64 for a float column whose values all happen to be
whole numbers; :func:`read_sensor_log` reads float columns as float64.

**Recommender log** (``recommender.jsonl``): one JSON object per line,
``{"kind": ..., "t": ..., <fields>}`` with ``kind`` from :data:`RECORD_KINDS` (inputs,
detections, targets and sequences, decisions, cues, parameter changes, fallbacks, supervisor
transitions, trial marks, success flags). Keys are sorted and separators fixed, so equal
input gives identical bytes. JSON has no NaN: a non-finite float is written as ``null``.

**Crash safety.** Writers keep complete lines in memory and hand them to the OS in one
``write(2)`` once the buffered rows span ``flush_interval`` of log time (or wall time, with a
clock injected), and on close. A killed process loses only the rows since the last flush
(less than ``flush_interval``, default 0.5 s). If the kill lands inside a ``write(2)``, the
file may end in a partial line; the readers here drop an unterminated last line (a line is
complete iff it ends in ``\\n``), which plain ``pandas.read_csv`` would instead pad with NaN.
``os.fsync`` (surviving OS crashes, not only process death) is separate and rate-limited by
``fsync_interval`` (see ``configs/plant/logs.toml`` for its measured cost); on close it runs
unless ``fsync_on_close`` is off (for logs that can be produced again, such as a simulated
trial's, which a resumed study re-runs from its seed).

Writers are clock-free (time comes with each row); they refuse to overwrite an existing file
unless asked to.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import io
import json
import math
import os
import types
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from teleonudge.models.config import (
    ParameterError,
    load_section,
    packaged_config_path,
    require_finite,
    require_nonnegative,
    require_positive,
)

from . import _logfmt

__all__ = [
    "LogConfig",
    "LogError",
    "SensorSchema",
    "ARM_SCHEMA",
    "HEAD_SCHEMA",
    "HAPTIC_SCHEMA",
    "SCHEMAS",
    "describe_schema",
    "SensorLogWriter",
    "RECORD_KINDS",
    "RecommenderLogWriter",
    "TrialLogs",
    "to_jsonable",
    "read_sensor_log",
    "read_recommender_log",
    "recommender_frame",
    "read_trial_logs",
]

Clock = Callable[[], float]


class LogError(ParameterError):
    """A log cannot be written or read as asked: existing file, malformed row or line."""


@dataclasses.dataclass(frozen=True)
class LogConfig:
    """Log rates and flush policy (``configs/plant/logs.toml``)."""

    sensor_rate_hz: float = 200.0  # [Hz] rate the runtime writes sensor rows at
    flush_interval: float = 0.5  # [s] longest span of buffered rows before write(2)
    fsync_interval: float = 0.0  # [s] 0 = fsync only on close
    float_digits: int = 12  # significant digits of sensor floats; 17 = exact round trip
    fsync_on_close: bool = True  # False: close flushes to the OS only (for logs that can be made again)

    def __post_init__(self) -> None:
        if isinstance(self.float_digits, bool) or not isinstance(self.float_digits, int) or not 6 <= self.float_digits <= 17:
            raise ParameterError(f"float_digits = {self.float_digits!r} must be an integer in [6, 17]")
        require_positive("sensor_rate_hz", self.sensor_rate_hz)
        require_positive("flush_interval", self.flush_interval)
        if self.flush_interval > 1.0:
            raise ParameterError(
                f"flush_interval = {self.flush_interval} s exceeds 1 s: a crash could lose more than the "
                "last second of data (thesis 5.4 requirement)"
            )
        require_nonnegative("fsync_interval", self.fsync_interval)
        if not isinstance(self.fsync_on_close, bool):
            raise ParameterError(f"fsync_on_close = {self.fsync_on_close!r} must be true or false")

    @classmethod
    def from_config(cls, source: str | Path | None = None) -> LogConfig:
        """Read a log config (default: the packaged ``plant/logs.toml``)."""
        return load_section(cls, packaged_config_path("plant/logs") if source is None else source)


@functools.cache
def _default_config() -> LogConfig:
    """The packaged log config, read once per process (a frozen record, so sharing is safe):
    every writer created without a config uses it (reading the TOML was ~0.8 ms per trial)."""
    return LogConfig.from_config()


# --------------------------------------------------------------------------------------------
# sensor-log schemas
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Group:
    name: str  # keyword used in SensorLogWriter.write(t, name=...)
    columns: tuple[str, ...]
    unit: str
    integer: bool = False


def _g(name: str, columns: Iterable[str], unit: str, integer: bool = False) -> _Group:
    return _Group(name, tuple(columns), unit, integer)


def _vec(prefix: str, n: int) -> list[str]:
    return [f"{prefix}{i}" for i in range(1, n + 1)]


def _xyz(prefix: str, parts: str = "xyz") -> list[str]:
    return [f"{prefix}{c}" for c in parts]


_QUAT = ("qw", "qx", "qy", "qz")


@dataclasses.dataclass(frozen=True)
class SensorSchema:
    """Columns of one device's sensor log, in groups (a group is one keyword of
    :meth:`SensorLogWriter.write`, e.g. ``q`` -> ``q1..q7``). Column ``t`` comes first."""

    device: str
    groups: tuple[_Group, ...]

    def __post_init__(self) -> None:
        names = [c for g in self.groups for c in g.columns]
        if len(set(names)) != len(names) or "t" in names:
            raise ParameterError(f"schema {self.device}: duplicate column names or a reserved 't'")

    # derived once per schema (a frozen record: the cached values are stored in the instance's
    # __dict__ by functools.cached_property, outside the fields that equality and hashing use)
    @functools.cached_property
    def columns(self) -> tuple[str, ...]:
        """All column names, ``t`` first."""
        return ("t", *(c for g in self.groups for c in g.columns))

    @functools.cached_property
    def width(self) -> int:
        """Number of values per row after ``t``."""
        return sum(len(g.columns) for g in self.groups)

    @functools.cached_property
    def integer_columns(self) -> frozenset[str]:
        return frozenset(c for g in self.groups if g.integer for c in g.columns)

    def _writer_layout(self, digits: int) -> _WriterLayout:
        """The immutable parts of a :class:`SensorLogWriter` of this schema with ``digits``
        significant float digits, built once per (schema, digits)."""
        cache = self.__dict__.get("_layouts")
        if cache is None:
            cache = {}
            object.__setattr__(self, "_layouts", cache)
        layout = cache.get(digits)
        if layout is None:
            layout = cache[digits] = _WriterLayout.build(self, digits)
        return layout

    @property
    def units(self) -> dict[str, str]:
        out = {"t": "s"}
        for g in self.groups:
            out.update({c: g.unit for c in g.columns})
        return out

    def group(self, name: str) -> _Group:
        for g in self.groups:
            if g.name == name:
                return g
        raise KeyError(name)


_MODE = (
    _g("global_state", ["global_state"], "code (STATE_CODES)", integer=True),
    _g("local_state", ["local_state"], "code (STATE_CODES)", integer=True),
)

#: Panda arm: joint states, torques, end-effector pose/twist/wrench in {W}, impedance
#: reference, gripper.
ARM_SCHEMA = SensorSchema(
    "arm",
    (
        *_MODE,
        _g("q", _vec("q", 7), "rad"),
        _g("dq", _vec("dq", 7), "rad/s"),
        _g("tau", _vec("tau", 7), "N m (commanded)"),
        _g("tau_ext", _vec("tau_ext", 7), "N m (external torque estimate)"),
        _g("ee_position", _xyz("ee_"), "m (world frame)"),
        _g("ee_orientation", [f"ee_{c}" for c in _QUAT], "unit quaternion w,x,y,z"),
        _g("ee_twist", [*_xyz("ee_v"), *_xyz("ee_w")], "m/s, rad/s"),
        _g("ee_wrench", [*_xyz("ee_f"), *_xyz("ee_m")], "N, N m (external, world frame)"),
        _g("ref_position", _xyz("ref_"), "m (impedance reference)"),
        _g("ref_orientation", [f"ref_{c}" for c in _QUAT], "unit quaternion w,x,y,z"),
        _g("gripper_width", ["gripper_width"], "m"),
        _g("grasped", ["grasped"], "0/1", integer=True),
    ),
)

#: Pan-tilt head: angles, filtered velocities, planner reference and HMD goal, torques,
#: stiffness in force, the raw HMD angles and the hold flag (3.3.3).
HEAD_SCHEMA = SensorSchema(
    "head",
    (
        *_MODE,
        _g("q", ["q_pan", "q_tilt"], "rad"),
        _g("dq", ["dq_pan", "dq_tilt"], "rad/s (filtered)"),
        _g("q_ref", ["qref_pan", "qref_tilt"], "rad (planner reference)"),
        _g("q_goal", ["qgoal_pan", "qgoal_tilt"], "rad (from the HMD)"),
        _g("tau", ["tau_pan", "tau_tilt"], "N m"),
        _g("stiffness", ["k_pan", "k_tilt"], "N m/rad"),
        _g("hmd", ["hmd_yaw", "hmd_pitch"], "rad (NaN when tracking is lost)"),
        _g("reference_held", ["reference_held"], "0/1", integer=True),
    ),
)

_W6 = ("fx", "fy", "fz", "mx", "my", "mz")

#: Haptic device (sigma.7 or the virtual device): handle pose and twist in the device frame,
#: rendered wrench and its four components (3.2.3), gripper, clutch, dynamic-nudge parameters.
HAPTIC_SCHEMA = SensorSchema(
    "haptic",
    (
        *_MODE,
        _g("handle_position", _xyz("h_"), "m (device frame)"),
        _g("handle_orientation", [f"h_{c}" for c in _QUAT], "unit quaternion w,x,y,z"),
        _g("handle_twist", [*_xyz("h_v"), *_xyz("h_w")], "m/s, rad/s"),
        _g("wrench", list(_W6), "N, N m (total rendered, device frame)"),
        _g("coupling_wrench", [f"coupling_{c}" for c in _W6], "N, N m"),
        _g("contact_wrench", [f"contact_{c}" for c in _W6], "N, N m"),
        _g("guidance_wrench", [f"guidance_{c}" for c in _W6], "N, N m"),
        _g("insertion_wrench", [f"insertion_{c}" for c in _W6], "N, N m"),
        _g("grip", ["grip"], "rad (gripper opening)"),
        _g("clutch", ["clutch"], "0/1", integer=True),
        _g(
            "assist",
            ["guidance_scale", "workspace_scale", "haptic_resistance_scale", "insertion_helper_gain"],
            "- (AssistParams in force)",
        ),
    ),
)

SCHEMAS: Mapping[str, SensorSchema] = {s.device: s for s in (ARM_SCHEMA, HEAD_SCHEMA, HAPTIC_SCHEMA)}


def describe_schema(schema: SensorSchema) -> list[tuple[str, str]]:
    """``[(column, unit), ...]`` for documentation and analysis scripts."""
    units = schema.units
    return [(c, units[c]) for c in schema.columns]


# --------------------------------------------------------------------------------------------
# line writer: buffering, flushing, fsync
# --------------------------------------------------------------------------------------------


class _LineWriter:
    """Complete lines buffered in memory, written with one os.write per flush."""

    def __init__(
        self, path: str | Path, config: LogConfig, clock: Clock | None, overwrite: bool, who: str
    ) -> None:
        self.path = Path(path)
        self._config = config
        self._clock = clock
        self._who = who
        flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
        try:
            self._fd: int | None = os.open(self.path, flags, 0o644)
        except FileExistsError as exc:
            raise LogError(f"{who}: {str(self.path)!r} exists; pass overwrite=True to replace it") from exc
        except OSError as exc:
            raise LogError(f"{who}: cannot create {str(self.path)!r}: {exc}") from exc
        self._pending: list[str] = []
        self._flushed_t: float | None = None  # log time of the last flush (or first row)
        self._flushed_wall = clock() if clock is not None else 0.0
        self._synced_at = self._flushed_wall if clock is not None else None
        self._last_t: float | None = None
        self.rows = 0
        self.flushes = 0
        self.fsyncs = 0

    def check_time(self, t: Any) -> float:
        if type(t) is float and t - t == 0.0:  # a finite float (the common case): float(t) is t
            x = t
        else:
            x = require_finite(f"{self._who}: t (every row needs a time)", t, LogError)
        if self._last_t is not None and x < self._last_t:
            raise LogError(f"{self._who}: t = {x} s is earlier than the previous row at {self._last_t} s")
        return x

    def add(self, t: float, line: str) -> None:
        if self._fd is None:
            raise LogError(f"{self._who}: {str(self.path)!r} is closed")
        self._pending.append(line)
        self._last_t = t
        self.rows += 1
        if self._flushed_t is None:
            self._flushed_t = t
        due = t - self._flushed_t >= self._config.flush_interval
        if not due and self._clock is not None:
            due = self._clock() - self._flushed_wall >= self._config.flush_interval
        if due:
            self.flush(t)

    def add_block(self, t_first: float, t_last: float, text: str, n: int) -> None:
        """``n`` complete lines (``text``) of log times ``t_first`` .. ``t_last``: buffered and
        flushed exactly as ``n`` calls of :meth:`add` would be at the block's last row (a
        block never spans more than the caller's drain interval)."""
        if self._fd is None:
            raise LogError(f"{self._who}: {str(self.path)!r} is closed")
        self._pending.append(text)
        self._last_t = t_last
        self.rows += n
        if self._flushed_t is None:
            self._flushed_t = t_first
        due = t_last - self._flushed_t >= self._config.flush_interval
        if not due and self._clock is not None:
            due = self._clock() - self._flushed_wall >= self._config.flush_interval
        if due:
            self.flush(t_last)

    def write_now(self, text: str) -> None:
        """Write ``text`` (the header) immediately, so even an instant crash leaves it."""
        self._pending.append(text)
        self.flush(None)

    def flush(self, t: float | None = None) -> None:
        if self._fd is None:
            return
        if self._pending:
            data = "".join(self._pending).encode("ascii")
            self._pending.clear()
            view = memoryview(data)
            while view:
                n = os.write(self._fd, view)
                view = view[n:]
            self.flushes += 1
        if t is not None:
            self._flushed_t = t
        now = self._clock() if self._clock is not None else None
        if now is not None:
            self._flushed_wall = now
        interval = self._config.fsync_interval
        if interval > 0.0:
            stamp = now if now is not None else t
            if stamp is not None:
                if self._synced_at is None:
                    self._synced_at = stamp
                elif stamp - self._synced_at >= interval:
                    os.fsync(self._fd)
                    self.fsyncs += 1
                    self._synced_at = stamp

    def close(self) -> None:
        if self._fd is None:
            return
        try:
            self.flush(self._last_t)
            if self._config.fsync_on_close:
                os.fsync(self._fd)
                self.fsyncs += 1
        finally:
            os.close(self._fd)
            self._fd = None

    @property
    def closed(self) -> bool:
        return self._fd is None


# --------------------------------------------------------------------------------------------
# sensor-log writer
# --------------------------------------------------------------------------------------------

_float_repr = float.__repr__


@dataclasses.dataclass(frozen=True, eq=False)
class _WriterLayout:
    """What a sensor-log writer derives from its schema and float precision alone: built once
    per (schema, digits) (:meth:`SensorSchema._writer_layout`) instead of at every writer's
    creation (~0.5 ms per trial of list building and column look-ups). The arrays are passed
    to the compiled formatter as they are (a read-only flag would be a new numba signature);
    nothing writes to them."""

    who: str
    header: str  # the header line, ``t;col1;col2;...\n``
    columns: tuple[str, ...]  # the columns after ``t``
    int_idx: list[int]  # positions (after ``t``) of the integer columns
    int_idx_arr: np.ndarray  # the same as int64
    format: str  # one precompiled %-format per row
    is_int: np.ndarray  # bool per column after ``t``
    compiled_format: bool  # the compiled formatter handles this precision

    @classmethod
    def build(cls, schema: SensorSchema, digits: int) -> _WriterLayout:
        columns = schema.columns[1:]
        ints = schema.integer_columns
        int_idx = [i for i, c in enumerate(columns) if c in ints]
        # one precompiled format per row: t exact (repr), floats with float_digits
        # significant digits, integer columns as integers (a single % is ~3x faster than
        # repr per value, which dominated the cost of a 200 Hz row)
        fields = ["%d" if c in ints else f"%.{digits}g" for c in columns]
        return cls(
            who=f"{schema.device} sensor log",
            header=";".join(schema.columns) + "\n",
            columns=columns,
            int_idx=int_idx,
            int_idx_arr=np.array(int_idx, dtype=np.int64),
            format=";".join(["%r", *fields]) + "\n",
            is_int=np.array([c in ints for c in columns], dtype=np.bool_),
            compiled_format=_logfmt.COMPILED and digits <= _logfmt.MAX_PRECISION,
        )


class SensorLogWriter:
    """Write one device's 200 Hz sensor log: a header line, then ``t;v1;v2;...`` rows.

    ``write(t, **groups)`` takes the schema's groups by name (arrays or scalars);
    ``write_values(t, values)`` the flat row after ``t`` in column order (the fast path).
    Use as a context manager or call :meth:`close`."""

    def __init__(
        self,
        path: str | Path,
        schema: SensorSchema,
        config: LogConfig | None = None,
        *,
        clock: Clock | None = None,
        overwrite: bool = False,
    ) -> None:
        self.schema = schema
        self.config = config if config is not None else _default_config()
        layout = schema._writer_layout(self.config.float_digits)
        self._who = layout.who
        self._out = _LineWriter(path, self.config, clock, overwrite, self._who)
        # shared by every writer of this schema and precision; none of them mutates these
        self._columns = layout.columns
        self._int_idx = layout.int_idx
        self._int_idx_arr = layout.int_idx_arr
        self._format = layout.format
        self._is_int = layout.is_int
        self._compiled_format = layout.compiled_format
        _logfmt.load_kernels()  # at the writer's creation, not at the first block of a running loop
        self._out.write_now(layout.header)

    @property
    def path(self) -> Path:
        return self._out.path

    @property
    def rows(self) -> int:
        return self._out.rows

    def write(self, t: float, **groups: Any) -> None:
        """One row at time ``t`` [s] from the schema's groups, e.g. for the head log
        ``write(t, global_state=5, local_state=5, q=q, dq=dq, ...)``. Every group is required;
        an unknown or missing group, or a group of the wrong length, raises naming it."""
        names = [g.name for g in self.schema.groups]
        unknown = sorted(set(groups) - set(names))
        if unknown:
            raise LogError(f"{self._who}: unknown group(s) {unknown}; allowed: {names}")
        missing = [n for n in names if n not in groups]
        if missing:
            raise LogError(f"{self._who}: missing group(s) {missing}")
        values: list[Any] = []
        for g in self.schema.groups:
            raw = groups[g.name]
            if isinstance(raw, (str, enum.Enum)) or np.ndim(raw) == 0:
                v = [raw]  # a scalar (or a state enum for an integer column)
            else:
                v = np.asarray(raw, dtype=float).reshape(-1).tolist()
            if len(v) != len(g.columns):
                raise LogError(
                    f"{self._who}: group {g.name!r} needs {len(g.columns)} value(s) {list(g.columns)}, got {len(v)}"
                )
            values.extend(v)
        self.write_values(t, values)

    def write_values(self, t: float, values: Sequence[float] | np.ndarray) -> None:
        """One row: time ``t`` [s] and ``schema.width`` values in column order."""
        t = self._out.check_time(t)
        if isinstance(values, np.ndarray):
            values = values.tolist()
        if len(values) != len(self._columns):
            raise LogError(f"{self._who}: row needs {len(self._columns)} values after t, got {len(values)}")
        vals = list(values)
        for i in self._int_idx:
            vals[i] = _as_int(self._who, self._columns[i], vals[i])
        try:
            line = self._format % (t, *vals)
        except TypeError:
            for name, v in zip(self._columns, vals):
                try:
                    float(v)
                except (TypeError, ValueError) as exc:
                    raise LogError(f"{self._who}: column {name} = {v!r} is not a number") from exc
            raise
        self._out.add(t, line)

    def write_rows(self, t: Sequence[float] | np.ndarray, values: np.ndarray) -> None:
        """Many rows at once (the buffered fast path): times ``t`` (n,) [s] and ``values``
        (n, ``schema.width``) in column order. The bytes are exactly those of ``n`` calls of
        :meth:`write_values`; the same checks apply (finite, non-decreasing times; integer
        columns finite whole numbers; non-numbers refused), vectorised. The block is handed to
        the flush policy as a whole, so a caller buffering rows for at most ``D`` seconds of
        log time loses at most ``D + flush_interval`` in a crash."""
        tt = np.asarray(t, dtype=float).reshape(-1)
        try:
            v = np.asarray(values, dtype=float)
        except (TypeError, ValueError) as exc:
            raise LogError(f"{self._who}: rows must be numbers ({exc})") from exc
        n = tt.shape[0]
        if v.ndim != 2 or v.shape != (n, len(self._columns)):
            raise LogError(f"{self._who}: rows need shape ({n}, {len(self._columns)}) after t, got {v.shape}")
        if n == 0:
            return
        last = self._out._last_t
        if _logfmt.COMPILED:  # the same checks in one compiled pass (numpy's cost ~70 us per block)
            fault, r, c = _logfmt.block_fault(tt, v, self._int_idx_arr)
        else:  # pragma: no cover
            fault, r, c = _block_fault_numpy(tt, v, self._int_idx)
        if fault == 1:
            raise LogError(f"{self._who}: t = {tt[r]} is not finite (every row needs a time)")
        if fault == 2 or (last is not None and tt[0] < last):
            raise LogError(f"{self._who}: row times must not decrease (previous row at {last} s)")
        if fault == 3:
            name = self._columns[self._int_idx[c]]
            raise LogError(f"{self._who}: integer column {name} = {v[r, self._int_idx[c]]!r} must be a finite whole number")
        if self._compiled_format:
            # compiled %.Ng (plant/_logfmt.py: byte for byte Python's %, near-ties handed back to it)
            text = _logfmt.format_rows(tt, v, self._is_int, self.config.float_digits, self._format)
        else:
            flat = np.empty((n, 1 + v.shape[1]))
            flat[:, 0] = tt
            flat[:, 1:] = v
            # one % over the whole block: '%d' of a whole float prints as the integer, '%r' of t
            # is repr(float(t)) and '%.Ng' is the same C formatting as per row -> identical bytes
            text = (self._format * n) % tuple(flat.ravel().tolist())
        self._out.add_block(float(tt[0]), float(tt[-1]), text, n)

    def flush(self) -> None:
        """Hand the buffered rows to the OS now."""
        self._out.flush(self._out._last_t)

    def close(self) -> None:
        """Flush, fsync (unless the config's ``fsync_on_close`` is off) and close (idempotent)."""
        self._out.close()

    def __enter__(self) -> SensorLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _block_fault_numpy(tt: np.ndarray, v: np.ndarray, int_idx: list[int]) -> tuple[int, int, int]:
    """:func:`~teleonudge.plant._logfmt.block_fault` in numpy (no numba)."""
    bad_t = ~np.isfinite(tt)
    if bad_t.any():
        return 1, int(np.argmax(bad_t)), 0
    if tt.shape[0] > 1 and bool((np.diff(tt) < 0.0).any()):
        return 2, int(np.argmax(np.diff(tt) < 0.0)) + 1, 0
    if int_idx:
        iv = v[:, int_idx]
        bad = ~(np.isfinite(iv) & (iv == np.trunc(iv)))
        if bad.any():
            r, c = np.argwhere(bad)[0]
            return 3, int(r), int(c)
    return 0, 0, 0


def _as_int(who: str, name: str, v: Any) -> int:
    if isinstance(v, enum.Enum) and hasattr(v, "code"):
        return int(v.code)  # a LocalState / GlobalState: its STATE_CODES code
    if isinstance(v, (bool, np.bool_)):
        return 1 if v else 0
    try:
        x = float(v)
    except (TypeError, ValueError) as exc:
        raise LogError(f"{who}: integer column {name} = {v!r} is not a number") from exc
    if not math.isfinite(x) or x != int(x):
        raise LogError(f"{who}: integer column {name} = {v!r} must be a finite whole number")
    return int(x)


# --------------------------------------------------------------------------------------------
# JSON encoding and the recommender log
# --------------------------------------------------------------------------------------------

#: The record kinds of the recommender log (5.4).
RECORD_KINDS: tuple[str, ...] = (
    "input",  # incoming sensor / task stream as the recommender saw it (TaskSnapshot)
    "operator_input",  # operator inputs processed by the recommender
    "detection",  # detected object poses (perception)
    "target",  # inferred target, intent belief
    "sequence",  # planned task sequence
    "decision",  # a recommender decision with its diagnostics
    "cue",  # informational cues issued
    "parameters",  # dynamic parameters (AssistParams) in force, with clamping
    "fallback",  # nudge-manager fallbacks (stale data, recommender failure)
    "transition",  # supervisor / device state-machine transitions
    "trial",  # trial marks: start, end (task, feedback mode, ...)
    "success",  # success flags
    "note",  # free annotation
)

_RESERVED = frozenset({"t", "kind"})
_KIND_SET = frozenset(RECORD_KINDS)


def to_jsonable(obj: Any, where: str = "record") -> Any:
    """``obj`` as plain JSON types: numbers, strings, lists, dicts with string keys.

    Non-finite floats -> None (JSON has no NaN); numpy arrays -> nested lists; enums -> their
    value; sets -> sorted lists; dataclasses -> dicts of their shown fields (so AssistParams
    omits its ranges); objects with ``as_dict()`` (TransitionRecord) -> that. Anything else
    raises :class:`LogError` naming where it was found."""
    try:
        return _plain(obj)
    except _NotPlain:
        pass
    # something cannot be written: walk again, keeping track of where, for the message
    return _located(obj, where)


class _NotPlain(Exception):
    """Raised by :func:`_plain` for a value :func:`_located` refuses."""


#: dataclass type -> the names of its shown (``repr``) fields, for types that reached the
#: dataclass branch of :func:`_plain` once (every type test before it depends on the type only)
_SHOWN_FIELDS: dict[type, tuple[str, ...]] = {}


def _plain(obj: Any) -> Any:
    """:func:`_located` without the location bookkeeping (the common case: every value is
    writable; a refused one raises :class:`_NotPlain`). Same branches in the same order, so
    the same result; the location strings it skips (an f-string per dict value) were most of
    the cost of a record."""
    tp = type(obj)
    if tp is float:
        return obj if obj - obj == 0.0 else None  # inf - inf and nan - nan are nan
    if tp is str or tp is int or tp is bool or obj is None:
        return obj
    if tp is list or tp is tuple:
        return [(v if v - v == 0.0 else None) if type(v) is float else _plain(v) for v in obj]
    if tp is dict or tp is types.MappingProxyType:
        out = {}
        for k, v in obj.items():  # key before value, as a comprehension evaluates them
            if type(k) is not str:
                k = str(_plain(k))
            tv = type(v)  # the exact-type cases above inline: most values of a record are these
            if tv is float:
                out[k] = v if v - v == 0.0 else None
            elif tv is str or tv is int or tv is bool or v is None:
                out[k] = v
            elif tv is list or tv is tuple:
                out[k] = [(x if x - x == 0.0 else None) if type(x) is float else _plain(x) for x in v]
            else:
                out[k] = _plain(v)
        return out
    if tp is np.ndarray:
        return _array(obj, _plain)
    names = _SHOWN_FIELDS.get(tp)
    if names is not None:  # a dataclass type seen before
        as_dict = getattr(obj, "as_dict", None)
        if callable(as_dict):
            return _plain(as_dict())
        return _shown_fields(obj, names)
    if isinstance(obj, enum.Enum):
        return _plain(obj.value)
    if isinstance(obj, bool):
        return bool(obj)
    if isinstance(obj, str):
        return str(obj)
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return _plain(float(obj))
    if isinstance(obj, np.generic):
        return _plain(obj.item())
    if isinstance(obj, np.ndarray):
        return _array(np.asarray(obj), _plain)
    if isinstance(obj, Mapping):
        return {str(_plain(k)): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (set, frozenset)):
        items = [_plain(v) for v in obj]
        return sorted(items, key=lambda x: json.dumps(x, sort_keys=True))
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    as_dict = getattr(obj, "as_dict", None)
    if callable(as_dict):
        return _plain(as_dict())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        names = _SHOWN_FIELDS[tp] = tuple(f.name for f in dataclasses.fields(obj) if f.repr)
        return _shown_fields(obj, names)
    raise _NotPlain


def _shown_fields(obj: Any, names: tuple[str, ...]) -> dict[str, Any]:
    """``{name: _plain(getattr(obj, name))}`` with the exact-type cases of :func:`_plain` inline."""
    out = {}
    for n in names:
        v = getattr(obj, n)
        tv = type(v)
        if tv is float:
            out[n] = v if v - v == 0.0 else None
        elif tv is str or tv is int or tv is bool or v is None:
            out[n] = v
        else:
            out[n] = _plain(v)
    return out


def _located(obj: Any, where: str) -> Any:
    """:func:`to_jsonable` keeping ``where`` (dotted path) for the error message."""
    tp = type(obj)
    if tp is float:
        return obj if obj - obj == 0.0 else None
    if tp is str or tp is int or tp is bool or obj is None:
        return obj
    if tp is np.ndarray:
        return _array(obj, _in_array)
    if tp is list or tp is tuple:
        return [_located(v, where) for v in obj]
    if tp is dict or tp is types.MappingProxyType:
        return {str(_located(k, where)): _located(v, f"{where}.{k}") for k, v in obj.items()}
    if isinstance(obj, enum.Enum):
        return _located(obj.value, where)
    if isinstance(obj, bool):
        return bool(obj)
    if isinstance(obj, str):
        return str(obj)
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return _located(float(obj), where)
    if isinstance(obj, np.generic):
        return _located(obj.item(), where)
    if isinstance(obj, np.ndarray):
        return _array(np.asarray(obj), _in_array)
    if isinstance(obj, Mapping):
        return {str(_located(k, where)): _located(v, f"{where}.{k}") for k, v in obj.items()}
    if isinstance(obj, (set, frozenset)):
        items = [_located(v, where) for v in obj]
        return sorted(items, key=lambda x: json.dumps(x, sort_keys=True))
    if isinstance(obj, (list, tuple)):
        return [_located(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    as_dict = getattr(obj, "as_dict", None)
    if callable(as_dict):
        return _located(as_dict(), where)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {
            f.name: _located(getattr(obj, f.name), f"{where}.{f.name}")
            for f in dataclasses.fields(obj)
            if f.repr
        }
    raise LogError(f"{where}: cannot write a {type(obj).__name__} to the JSONL log")


def _in_array(v: Any) -> Any:
    return _located(v, "array")


def _array(a: np.ndarray, convert: Callable[[Any], Any]) -> Any:
    if a.dtype.kind == "f" and a.ndim == 1 and a.size <= 64:
        # small vectors (poses, twists): a list comprehension beats numpy's reductions
        return [x if x - x == 0.0 else None for x in a.tolist()]
    if a.dtype.kind == "f":
        finite = np.isfinite(a)
        if finite.all():
            return a.tolist()
        o = a.astype(object)
        o[~finite] = None
        return o.tolist()
    if a.dtype.kind in "biu":
        return a.tolist()
    return [convert(v) for v in a.tolist()]


#: One encoder for every record: ``json.dumps`` with these arguments builds exactly this
#: JSONEncoder and calls its ``encode`` per call (the construction was ~a third of a small
#: record's encoding time); ``encode`` keeps no state between calls.
_ENCODER = json.JSONEncoder(sort_keys=True, separators=(",", ":"), allow_nan=False, ensure_ascii=True)


def _make_encode() -> Callable[[Any], str]:
    """``_ENCODER.encode`` for the dict records :func:`to_jsonable` returns. With the C
    accelerator: its encoder built once, with the JSONEncoder's own settings, and without the
    circular-reference markers (a record fresh from :func:`to_jsonable` is a tree: its dicts
    and lists are new, built by the conversion, so there is nothing to detect; the markers
    were rebuilt per call). Same C encoder as ``encode`` uses, so the same text."""
    make = getattr(json.encoder, "c_make_encoder", None)
    if make is None:  # pragma: no cover - CPython always has the accelerator
        return _ENCODER.encode
    e = _ENCODER
    iterencode = make(None, e.default, json.encoder.encode_basestring_ascii, e.indent, e.key_separator,
                      e.item_separator, e.sort_keys, e.skipkeys, e.allow_nan)
    join = "".join

    def encode(record: Any) -> str:
        return join(iterencode(record, 0))

    return encode


_encode = _make_encode()


def _dumps(record: Mapping[str, Any]) -> str:
    return _encode(record)


class RecommenderLogWriter:
    """Write the JSONL recommender log: ``record(kind, t, **fields)`` and typed helpers.

    Every record is ``{"kind", "t", ...fields}``; ``t`` [s] on the sensor logs' time base,
    non-decreasing."""

    def __init__(
        self,
        path: str | Path,
        config: LogConfig | None = None,
        *,
        clock: Clock | None = None,
        overwrite: bool = False,
    ) -> None:
        self.config = config if config is not None else _default_config()
        self._out = _LineWriter(path, self.config, clock, overwrite, "recommender log")

    @property
    def path(self) -> Path:
        return self._out.path

    @property
    def rows(self) -> int:
        return self._out.rows

    def record(self, kind: str, t: float, /, **fields: Any) -> None:
        """Append one record of ``kind`` (one of :data:`RECORD_KINDS`) at time ``t`` [s]."""
        if kind not in _KIND_SET:
            raise LogError(f"recommender log: kind {kind!r} is not one of {list(RECORD_KINDS)}")
        if "t" in fields or "kind" in fields:
            raise LogError(f"recommender log: field name(s) {sorted(_RESERVED & set(fields))} are reserved")
        t = self._out.check_time(t)
        body = to_jsonable(fields, kind)
        body["kind"] = kind
        body["t"] = t
        self._out.add(t, _encode(body) + "\n")

    # typed helpers ------------------------------------------------------------------------
    def input(self, t: float, snapshot: Any) -> None:
        """The TaskSnapshot (or mapping) the recommender saw."""
        self.record("input", t, snapshot=snapshot)

    def operator_input(self, t: float, **fields: Any) -> None:
        self.record("operator_input", t, **fields)

    def detection(self, t: float, poses: Mapping[str, Any], stamps: Mapping[str, float] | None = None) -> None:
        """Object poses ``name -> (x, y, z, qw, qx, qy, qz)`` [m] and optional detection times [s]."""
        self.record("detection", t, poses=poses, stamps=stamps or {})

    def target(self, t: float, target: str | None, **fields: Any) -> None:
        """Inferred target and context (``intent``, ``entropy``, ``admissible`` ...)."""
        self.record("target", t, target=target, **fields)

    def sequence(self, t: float, sequence: Sequence[str], **fields: Any) -> None:
        """Planned task sequence (and e.g. its ``cost``)."""
        self.record("sequence", t, sequence=list(sequence), **fields)

    def decision(self, t: float, nudge: Any, **fields: Any) -> None:
        """A recommender decision (a Nudge, diagnostics included)."""
        self.record("decision", t, nudge=nudge, **fields)

    def cues(self, t: float, cues: Iterable[Any], **fields: Any) -> None:
        """Informational cues issued (Cue values; modalities etc. as fields)."""
        self.record("cue", t, cues=frozenset(cues), **fields)

    def parameters(self, t: float, params: Any, clamped: Iterable[str] = (), **fields: Any) -> None:
        """Dynamic parameters in force (AssistParams) and the names that were clamped."""
        self.record("parameters", t, params=params, clamped=sorted(clamped), **fields)

    def fallback(self, t: float, reason: str, **fields: Any) -> None:
        self.record("fallback", t, reason=reason, **fields)

    def transition(self, record: Any) -> None:
        """A state-machine :class:`~teleonudge.plant.state_machines.TransitionRecord`."""
        self.record("transition", record.t, **record.as_dict())

    def trial(self, t: float, event: str, **fields: Any) -> None:
        """Trial mark: ``event`` "start" or "end" (with task, mode, trial index, ...)."""
        if event not in ("start", "end"):
            raise LogError(f"recommender log: trial event {event!r} must be 'start' or 'end'")
        self.record("trial", t, event=event, **fields)

    def success(self, t: float, success: bool, **fields: Any) -> None:
        self.record("success", t, success=bool(success), **fields)

    def note(self, t: float, text: str, **fields: Any) -> None:
        self.record("note", t, text=text, **fields)

    def flush(self) -> None:
        self._out.flush(self._out._last_t)

    def close(self) -> None:
        """Flush, fsync (unless the config's ``fsync_on_close`` is off) and close (idempotent)."""
        self._out.close()

    def __enter__(self) -> RecommenderLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# one trial's logs
# --------------------------------------------------------------------------------------------


class TrialLogs:
    """The four logs of one trial in one directory: ``arm.csv``, ``head.csv``,
    ``haptic.csv`` (semicolon sensor logs) and ``recommender.jsonl``."""

    FILES: Mapping[str, str] = {"arm": "arm.csv", "head": "head.csv", "haptic": "haptic.csv", "recommender": "recommender.jsonl"}

    def __init__(
        self,
        directory: str | Path,
        config: LogConfig | None = None,
        *,
        clock: Clock | None = None,
        overwrite: bool = False,
    ) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.config = config if config is not None else _default_config()
        opened: list[Any] = []
        try:
            for name in ("arm", "head", "haptic"):
                w = SensorLogWriter(self.directory / self.FILES[name], SCHEMAS[name], self.config, clock=clock, overwrite=overwrite)
                opened.append(w)
            rec = RecommenderLogWriter(self.directory / self.FILES["recommender"], self.config, clock=clock, overwrite=overwrite)
            opened.append(rec)
        except BaseException:
            for w in opened:
                w.close()
            raise
        self.arm, self.head, self.haptic, self.recommender = opened

    def flush(self) -> None:
        for w in (self.arm, self.head, self.haptic, self.recommender):
            w.flush()

    def close(self) -> None:
        for w in (self.arm, self.head, self.haptic, self.recommender):
            w.close()

    def __enter__(self) -> TrialLogs:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# readers
# --------------------------------------------------------------------------------------------


def _complete_lines(path: Path) -> tuple[bytes, bool]:
    """File bytes up to the last newline, and whether an unterminated tail was dropped."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise LogError(f"cannot read log {str(path)!r}: {exc}") from exc
    end = data.rfind(b"\n")
    torn = end + 1 != len(data)
    return data[: end + 1], torn


def read_sensor_log(path: str | Path, schema: SensorSchema | None = None) -> Any:
    """A sensor log as a pandas DataFrame (with ``schema``: float columns as float64, integer
    columns as int64). pandas >= 3 parses floats round-trip exactly by default.

    An unterminated last line (a write cut by a crash) is dropped and reported in
    ``df.attrs["torn_tail"]``. With ``schema`` the header must match its columns."""
    import pandas as pd

    path = Path(path)
    data, torn = _complete_lines(path)
    if not data:
        raise LogError(f"sensor log {str(path)!r} has no complete header line")
    header = data[: data.find(b"\n")].decode("ascii", errors="replace").split(";")
    if schema is not None and tuple(header) != schema.columns:
        missing = [c for c in schema.columns if c not in header]
        extra = [c for c in header if c not in schema.columns]
        raise LogError(
            f"sensor log {str(path)!r} does not match the {schema.device} schema: "
            f"missing columns {missing}, unexpected columns {extra}"
        )
    dtype = None
    if schema is not None:
        ints = schema.integer_columns
        dtype = {c: ("int64" if c in ints else "float64") for c in schema.columns}
    df = pd.read_csv(io.BytesIO(data), sep=";", dtype=dtype)
    df.attrs["torn_tail"] = torn
    df.attrs["path"] = str(path)
    return df


def read_recommender_log(path: str | Path) -> list[dict[str, Any]]:
    """The JSONL recommender log as a list of dicts; an unterminated last line (crash) is
    dropped; a malformed complete line raises naming its line number."""
    path = Path(path)
    data, _ = _complete_lines(path)
    out: list[dict[str, Any]] = []
    for i, line in enumerate(data.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            raise LogError(f"recommender log {str(path)!r} line {i} is not valid JSON: {exc}") from exc
        if not isinstance(rec, dict) or "kind" not in rec or "t" not in rec:
            raise LogError(f"recommender log {str(path)!r} line {i} lacks 'kind' and 't'")
        out.append(rec)
    return out


def recommender_frame(records: Sequence[Mapping[str, Any]], kind: str | None = None) -> Any:
    """Records (of one ``kind``, or all) flattened into a DataFrame (``pandas.json_normalize``,
    nested keys joined with ``.``)."""
    import pandas as pd

    rows = [r for r in records if kind is None or r.get("kind") == kind]
    return pd.json_normalize(rows, sep=".")


def read_trial_logs(directory: str | Path) -> dict[str, Any]:
    """All logs of a trial directory: ``{"arm": df, "head": df, "haptic": df,
    "recommender": [records]}`` (missing files are skipped)."""
    directory = Path(directory)
    out: dict[str, Any] = {}
    for name, fname in TrialLogs.FILES.items():
        p = directory / fname
        if not p.is_file():
            continue
        out[name] = read_recommender_log(p) if name == "recommender" else read_sensor_log(p, SCHEMAS[name])
    return out
