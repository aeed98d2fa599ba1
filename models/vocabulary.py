"""The shared vocabulary of nudging (ARCHITECTURE.md): AssistParams, Cue, Nudge, TaskSnapshot,
Outcome and the Recommender protocol.

Every room speaks these types: the Stackelberg leaders, the bandit recommender, the heuristic
policy and "no nudging" all satisfy :class:`Recommender`, so the plant and the studies treat
them alike.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
import types
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .config import ConfigError, ParameterError, load_toml, require_finite, require_range

__all__ = [
    "ASSIST_FIELDS",
    "AssistRanges",
    "AssistParams",
    "Modality",
    "Cue",
    "CueSpec",
    "CueCatalogue",
    "Nudge",
    "TaskEvent",
    "TaskSnapshot",
    "Outcome",
    "Recommender",
]

#: Order of the dynamic-nudge parameters wherever they form a vector (theta[:4] of the model).
ASSIST_FIELDS: tuple[str, ...] = (
    "guidance_scale",
    "workspace_scale",
    "haptic_resistance_scale",
    "insertion_helper_gain",
)


# --------------------------------------------------------------------------------------------
# dynamic nudges
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class AssistRanges:
    """Safe interval ``(lo, hi)`` of every dynamic-nudge parameter (thesis 4.4.3)."""

    guidance_scale: tuple[float, float] = (0.0, 2.0)
    workspace_scale: tuple[float, float] = (0.5, 3.0)
    haptic_resistance_scale: tuple[float, float] = (0.0, 2.0)
    insertion_helper_gain: tuple[float, float] = (0.0, 1.0)

    def __post_init__(self) -> None:
        for name in ASSIST_FIELDS:
            lo, hi = getattr(self, name)
            require_finite(f"safe_ranges.{name}[0]", lo)
            require_finite(f"safe_ranges.{name}[1]", hi)
            if not lo <= hi:
                raise ParameterError(f"safe_ranges.{name} = ({lo}, {hi}) must have lo <= hi")
            if lo < 0.0:
                raise ParameterError(f"safe_ranges.{name} lower bound {lo} must be >= 0")
        if self.workspace_scale[0] <= 0.0:
            raise ParameterError(
                f"safe_ranges.workspace_scale lower bound {self.workspace_scale[0]} must be > 0"
            )

    @classmethod
    def from_config(cls, source: str | Path = "assist") -> AssistRanges:
        from .config import build

        data = load_toml(source)
        if "safe_ranges" not in data:
            raise ConfigError(f"section [safe_ranges] not found in {str(source)!r}")
        return build(cls, data["safe_ranges"], f"{source} [safe_ranges]")

    @classmethod
    @functools.cache
    def default(cls) -> AssistRanges:
        """The packaged safe ranges (``configs/assist.toml``); an immutable, shared record."""
        return cls.from_config("assist")

    def lower(self) -> np.ndarray:
        return np.array([getattr(self, n)[0] for n in ASSIST_FIELDS])

    def upper(self) -> np.ndarray:
        return np.array([getattr(self, n)[1] for n in ASSIST_FIELDS])


@dataclasses.dataclass(frozen=True)
class AssistParams:
    """A dynamic nudge (thesis 4.3.4): guidance s_g, workspace scaling s_ws, haptic resistance
    s_hap, insertion-helper gain — each inside its safe range.

    Constructing one outside ``ranges`` raises :class:`ParameterError`; clamping is explicit
    (:meth:`clamped`) and reports which fields it changed.
    """

    guidance_scale: float = 0.0  # s_g [-]
    workspace_scale: float = 1.0  # s_ws [m robot / m handle]
    haptic_resistance_scale: float = 0.0  # s_hap [-]
    insertion_helper_gain: float = 0.0  # [-], 0 = helper off
    ranges: AssistRanges = dataclasses.field(
        default_factory=AssistRanges.default, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        for name in ASSIST_FIELDS:
            lo, hi = getattr(self.ranges, name)
            value = require_finite(name, getattr(self, name))
            require_range(name, value, lo, hi)
            object.__setattr__(self, name, value)

    @classmethod
    def _checked(cls, values: Mapping[str, float], ranges: AssistRanges) -> AssistParams:
        """An instance from ``values`` (every field, floats) already known to lie inside
        ``ranges`` — what ``__init__`` would build, without validating them a second time."""
        out = object.__new__(cls)
        d = out.__dict__
        for name in ASSIST_FIELDS:  # the fields in __init__'s order
            d[name] = values[name]
        d["ranges"] = ranges
        return out

    @classmethod
    def base(cls, source: str | Path = "assist") -> AssistParams:
        """The fixed base parameter set of ``[base]`` in the assist config (no nudging)."""
        data = load_toml(source)
        ranges = AssistRanges.default() if source == "assist" else AssistRanges.from_config(source)
        values = data.get("base", {})
        unknown = sorted(set(values) - set(ASSIST_FIELDS))
        if unknown:
            raise ConfigError(f"{source} [base]: unknown key(s) {unknown}; allowed keys: {list(ASSIST_FIELDS)}")
        try:
            return cls(**{k: float(v) for k, v in values.items()}, ranges=ranges)
        except ParameterError as exc:
            raise ParameterError(f"{source} [base]: {exc}") from exc

    @classmethod
    def from_vector(cls, vector: Any, ranges: AssistRanges | None = None) -> AssistParams:
        """From ``[s_g, s_ws, s_hap, insertion_gain]`` (the order of :data:`ASSIST_FIELDS`)."""
        v = np.asarray(vector, dtype=float).reshape(-1)
        if v.shape != (len(ASSIST_FIELDS),):
            raise ParameterError(f"assist vector must have {len(ASSIST_FIELDS)} entries, got {v.size}")
        return cls(**dict(zip(ASSIST_FIELDS, map(float, v))), ranges=ranges or AssistRanges.default())

    def as_vector(self) -> np.ndarray:
        """``[s_g, s_ws, s_hap, insertion_gain]`` (the order of :data:`ASSIST_FIELDS`), a new array."""
        vec = self.__dict__.get("_vector")
        if vec is None:  # frozen: built once per instance (the teleoperation model asks per step)
            vec = np.array([getattr(self, n) for n in ASSIST_FIELDS], dtype=float)
            object.__setattr__(self, "_vector", vec)
        return vec.copy()

    @classmethod
    def clamped(
        cls, values: Mapping[str, float], ranges: AssistRanges | None = None
    ) -> tuple[AssistParams, tuple[str, ...]]:
        """Clamp raw ``values`` into ``ranges``; return the params and the names that were
        clamped. A NaN is replaced by the lower bound and reported (never passed through)."""
        ranges = ranges or AssistRanges.default()
        if not _FIELD_SET.issuperset(values):
            unknown = sorted(set(values) - _FIELD_SET)
            raise ParameterError(f"unknown assist parameter(s) {unknown}; allowed: {ASSIST_FIELDS}")
        out: dict[str, float] = {}
        changed: list[str] = []
        for name in ASSIST_FIELDS:
            lo, hi = getattr(ranges, name)
            x = float(values[name] if name in values else _FIELD_DEFAULTS[name])
            if math.isnan(x):
                out[name] = float(lo)
                changed.append(name)
                continue
            c = min(max(x, lo), hi)
            if c != x:
                changed.append(name)
            out[name] = float(c)  # a bound may be an int (a TOML integer)
        if cls is AssistParams and type(ranges) is AssistRanges:
            # every value is a float inside its (validated) range now: nothing to check again
            return cls._checked(out, ranges), tuple(changed)
        return cls(**out, ranges=ranges), tuple(changed)

    def replace(self, **changes: float) -> AssistParams:
        """A copy with ``changes``; only the changed fields are validated (the others were on
        construction)."""
        if not _FIELD_SET.issuperset(changes):
            return dataclasses.replace(self, **changes)  # e.g. new ranges: everything is checked
        values = {name: getattr(self, name) for name in ASSIST_FIELDS}
        for name in ASSIST_FIELDS:  # __post_init__'s order: the same first error
            if name in changes:
                lo, hi = getattr(self.ranges, name)
                values[name] = require_range(name, require_finite(name, changes[name]), lo, hi)
        return AssistParams._checked(values, self.ranges)


_FIELD_SET = frozenset(ASSIST_FIELDS)
#: the fields' defaults (what :meth:`AssistParams.clamped` uses for a missing name)
_FIELD_DEFAULTS: dict[str, float] = {f.name: f.default for f in dataclasses.fields(AssistParams)  # type: ignore[misc]
                                     if f.name in _FIELD_SET}


# --------------------------------------------------------------------------------------------
# informational nudges
# --------------------------------------------------------------------------------------------


class Modality(str, enum.Enum):
    visual = "visual"
    audio = "audio"


class Cue(str, enum.Enum):
    """The informational cues of thesis 4.3.5."""

    target_highlight = "target_highlight"
    distance = "distance"
    alignment_linear = "alignment_linear"
    alignment_rotational = "alignment_rotational"
    speed_warning = "speed_warning"
    force_warning = "force_warning"
    torque_warning = "torque_warning"
    admissible_warning = "admissible_warning"
    twin_target_locked = "twin_target_locked"
    clutch = "clutch"


@dataclasses.dataclass(frozen=True)
class CueSpec:
    """One cue: its modalities, cognitive cost per modality and kind (indicator or warning)."""

    cue: Cue
    kind: str
    cost: Mapping[Modality, float]

    def __post_init__(self) -> None:
        if self.kind not in ("indicator", "warning"):
            raise ParameterError(f"cue {self.cue.value}: kind = {self.kind!r} must be 'indicator' or 'warning'")
        if not self.cost:
            raise ParameterError(f"cue {self.cue.value}: needs at least one modality with a cost")
        for m, c in self.cost.items():
            require_range(f"cue {self.cue.value}: cost.{m.value}", require_finite("cost", c), 0.0, math.inf)
        object.__setattr__(self, "cost", types.MappingProxyType(dict(self.cost)))

    @property
    def modalities(self) -> frozenset[Modality]:
        return frozenset(self.cost)

    @property
    def total_cost(self) -> float:
        return float(sum(self.cost.values()))


@dataclasses.dataclass(frozen=True)
class CueCatalogue:
    """All cues with their specs, loaded from ``configs/cues.toml``."""

    specs: Mapping[Cue, CueSpec]

    def __post_init__(self) -> None:
        missing = sorted(c.value for c in Cue if c not in self.specs)
        if missing:
            raise ConfigError(f"cue catalogue is missing cue(s) {missing}")
        object.__setattr__(self, "specs", types.MappingProxyType(dict(self.specs)))

    def __getitem__(self, cue: Cue | str) -> CueSpec:
        return self.specs[Cue(cue)]

    def __iter__(self):
        return iter(self.specs.values())

    @classmethod
    def from_config(cls, source: str | Path = "cues") -> CueCatalogue:
        data = load_toml(source)
        allowed = sorted(c.value for c in Cue)
        specs: dict[Cue, CueSpec] = {}
        for name, entry in data.items():
            if name not in allowed:
                raise ConfigError(f"{source}: unknown cue {name!r}; allowed cues: {allowed}")
            if not isinstance(entry, Mapping):
                raise ConfigError(f"{source} [{name}]: expected a table")
            extra = sorted(set(entry) - {"kind", "cost"})
            if extra:
                raise ConfigError(f"{source} [{name}]: unknown key(s) {extra}; allowed: ['cost', 'kind']")
            cost = entry.get("cost", {})
            bad = sorted(set(cost) - {m.value for m in Modality})
            if bad:
                raise ConfigError(
                    f"{source} [{name}].cost: unknown modality {bad}; allowed: {[m.value for m in Modality]}"
                )
            specs[Cue(name)] = CueSpec(
                cue=Cue(name),
                kind=str(entry.get("kind", "indicator")),
                cost={Modality(m): float(c) for m, c in cost.items()},
            )
        return cls(specs)

    @classmethod
    @functools.cache
    def default(cls) -> CueCatalogue:
        return cls.from_config("cues")


# --------------------------------------------------------------------------------------------
# nudges, snapshots, outcomes
# --------------------------------------------------------------------------------------------



_F64 = np.dtype(np.float64)


def _empty() -> Mapping[str, Any]:
    return types.MappingProxyType({})



@dataclasses.dataclass(frozen=True)
class Nudge:
    """A decision: a dynamic part (``assist``; ``None`` keeps the current parameters), a set of
    cues, when it starts [s] and how long it lasts [s]; ``diagnostics`` carries the
    recommender's reasons (candidate costs, rejections) into the JSONL recommender log."""

    assist: AssistParams | None = None
    cues: frozenset[Cue] = frozenset()
    start_time: float = 0.0
    duration: float = 1.0
    source: str = ""
    diagnostics: Mapping[str, Any] = dataclasses.field(default_factory=_empty)

    def __post_init__(self) -> None:
        object.__setattr__(self, "cues", frozenset(Cue(c) for c in self.cues))
        require_finite("nudge.start_time", self.start_time)
        require_range("nudge.duration", require_finite("nudge.duration", self.duration), 0.0, math.inf)
        if not isinstance(self.diagnostics, types.MappingProxyType):
            object.__setattr__(self, "diagnostics", types.MappingProxyType(dict(self.diagnostics)))

    @property
    def is_empty(self) -> bool:
        return self.assist is None and not self.cues

    def expires_at(self) -> float:
        return self.start_time + self.duration

    @classmethod
    def none(cls, t: float = 0.0, source: str = "none", **diag: Any) -> Nudge:
        """The "no nudge" decision at time ``t``."""
        return cls(assist=None, cues=frozenset(), start_time=t, duration=0.0, source=source, diagnostics=diag)


class TaskEvent(str, enum.Enum):
    """Discrete task events a recommender may be told about in an :class:`Outcome`."""

    grasp = "grasp"
    release = "release"
    place = "place"
    inadmissible_attempt = "inadmissible_attempt"
    high_force = "high_force"
    high_torque = "high_torque"
    insertion_complete = "insertion_complete"
    success = "success"
    timeout = "timeout"
    suggestion_followed = "suggestion_followed"
    warning_heeded = "warning_heeded"


def _array(value: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    # a float64 array is copied as it is (what np.array(value, dtype=float) does, more directly)
    a = value.copy() if type(value) is np.ndarray and value.dtype == _F64 else np.array(value, dtype=float)
    if a.shape != shape:
        raise ParameterError(f"TaskSnapshot.{name} must have shape {shape}, got {a.shape}")
    a.setflags(write=False)
    return a


@dataclasses.dataclass(frozen=True)
class TaskSnapshot:
    """What a recommender sees at a decision time (thesis 3.5.2, 4.3.1).

    Positions in metres in the world frame {W}; orientations as unit quaternions (w, x, y, z);
    twists as (linear m/s, angular rad/s); wrenches as (force N, torque N m).
    """

    t: float
    task: str
    phase: str
    ee_position: np.ndarray  # (3,)
    ee_orientation: np.ndarray = dataclasses.field(default_factory=lambda: np.array([1.0, 0, 0, 0]))
    ee_twist: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(6))
    handle_position: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))  # device frame
    handle_twist: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(6))
    handle_wrench: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(6))  # operator's applied wrench
    handle_workspace_margin: float = 1.0  # 0 = at the device limit, 1 = at the centre
    contact_wrench: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(6))
    object_poses: Mapping[str, np.ndarray] = dataclasses.field(default_factory=_empty)  # name -> (7,) position + quaternion
    grasped: str | None = None
    placed: frozenset[str] = frozenset()
    target: str | None = None
    target_pose: np.ndarray | None = None  # (7,)
    intent: Mapping[str, float] = dataclasses.field(default_factory=_empty)  # part -> probability
    intent_entropy: float = 0.0  # nats
    planner_next: str | None = None
    intent_admissible: bool = True
    suboptimality: float = 0.0  # plan cost difference [m]
    active_nudges: tuple[Nudge, ...] = ()
    assist: AssistParams | None = None  # the parameters in force
    budgets: Mapping[str, float] = dataclasses.field(default_factory=_empty)  # modality -> remaining cost budget
    cooldowns: Mapping[str, float] = dataclasses.field(default_factory=_empty)  # group/modality -> remaining cool-down [s]
    global_state: str = "engaged"

    def __post_init__(self) -> None:
        require_finite("TaskSnapshot.t", self.t)
        object.__setattr__(self, "ee_position", _array(self.ee_position, (3,), "ee_position"))
        object.__setattr__(self, "ee_orientation", _array(self.ee_orientation, (4,), "ee_orientation"))
        for name in ("ee_twist", "handle_twist", "handle_wrench", "contact_wrench"):
            object.__setattr__(self, name, _array(getattr(self, name), (6,), name))
        object.__setattr__(self, "handle_position", _array(self.handle_position, (3,), "handle_position"))
        if self.target_pose is not None:
            object.__setattr__(self, "target_pose", _array(self.target_pose, (7,), "target_pose"))
        poses = {k: _array(v, (7,), f"object_poses[{k}]") for k, v in self.object_poses.items()}
        object.__setattr__(self, "object_poses", types.MappingProxyType(poses))
        for name in ("intent", "budgets", "cooldowns"):
            object.__setattr__(self, name, types.MappingProxyType(dict(getattr(self, name))))
        object.__setattr__(self, "placed", frozenset(self.placed))
        object.__setattr__(self, "active_nudges", tuple(self.active_nudges))
        if self.intent:
            total = sum(self.intent.values())
            if not math.isclose(total, 1.0, rel_tol=0, abs_tol=1e-6):
                raise ParameterError(f"TaskSnapshot.intent must sum to 1, sums to {total}")

    def has_nonfinite(self) -> bool:
        """True if any numeric field holds NaN or inf (stale or broken sensor data)."""
        known = self.__dict__.get("_nonfinite")
        if known is not None:  # the snapshot is immutable (frozen, read-only arrays): asked once
            return known
        if not (math.isfinite(self.handle_workspace_margin) and math.isfinite(self.intent_entropy)
                and math.isfinite(self.suboptimality)):
            known = True
        else:
            arrays = [self.ee_position, self.ee_orientation, self.ee_twist, self.handle_position,
                      self.handle_twist, self.handle_wrench, self.contact_wrench, *self.object_poses.values()]
            if self.target_pose is not None:
                arrays.append(self.target_pose)
            # one check over one concatenated array (all are 1-D: __post_init__ checked their shapes)
            known = not np.isfinite(np.concatenate(arrays)).all()
        object.__setattr__(self, "_nonfinite", known)
        return known


@dataclasses.dataclass(frozen=True)
class Outcome:
    """What happened after a decision: the latest snapshot and the events since the decision."""

    decision_time: float
    nudge: Nudge
    snapshot: TaskSnapshot
    events: tuple[TaskEvent, ...] = ()
    trial_done: bool = False
    success: bool | None = None


@runtime_checkable
class Recommender(Protocol):
    """Anything the nudge manager can host: the Stackelberg leaders, the bandit recommender,
    the heuristic policy and "no nudging"."""

    def decide(self, snapshot: TaskSnapshot) -> Nudge:
        """Choose a nudge for the situation in ``snapshot`` (called at f_nudge, 1–5 Hz)."""
        ...

    def observe(self, outcome: Outcome) -> None:
        """Learn from (or just record) what followed an earlier decision."""
        ...
