"""Task models of thesis 5.1 as data: the gearbox assembly, the peg-in-hole insertion and the
training task. Frozen, validated records loaded from ``configs/tasks/*.toml``.

Frames and units: metres, kilograms, radians; positions in the world frame {W} (table top,
see configs/robot.toml) unless a field says "in the plate/receptacle frame". A part's frame
has its origin at the bottom centre of the part and z along its axis. *Pick* and *place*
positions are where the TCP (``panda_hand_tcp``) goes to grasp a part and to release it at
its assembled pose; the corresponding poses of the part itself are :meth:`GearboxTask.place_pose`
and :meth:`Layout.pose`.

Validation errors (:class:`~teleonudge.models.config.ParameterError`) name the part and the
field: cyclic precedence, a part outside the reachable workspace (the robot mount's box),
clearance <= 0, an unknown part name.

For the sequence planner (``models/planner.py``) the gearbox gives plain data::

    parts, pick, place, predecessors = task.planner_inputs(layout)
    planner = SequencePlanner(parts, pick, place, predecessors)
"""

from __future__ import annotations

import dataclasses
import math
import types
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from . import geometry as G
from .config import ConfigError, ParameterError, build, load_toml, require_finite, require_positive, require_range
from .robot import FINGERTIP_BELOW_TCP, MountConfig, RobotConfig

#: Gap [m] between the finger pads' lower edge and the gear disc when grasping a gear's hub.
PAD_CLEARANCE = 0.0015
#: Least pad contact height [m] on a gear hub.
MIN_HUB_CONTACT = 0.004
#: Height [m] of the Panda hand's palm (its collision hull's lowest point near the TCP axis)
#: above the TCP: a part's top must stay below it when grasped (measured in the MuJoCo model:
#: a shaft grasped 0.04 below its top touched the hull at 0.038 above the TCP).
PALM_ABOVE_TCP = 0.038

__all__ = [
    "BasePlate",
    "HolderSpec",
    "ShaftSpec",
    "GearSpec",
    "GearboxTask",
    "ReceptacleSpec",
    "PegSpec",
    "InsertionTask",
    "CubeSpec",
    "TargetArea",
    "TrainingTask",
    "Layout",
    "PlannerInputs",
    "load_task",
]


def _xy(field: str, value: Sequence[float]) -> np.ndarray:
    if len(value) != 2:
        raise ParameterError(f"{field} must be (x, y), got {list(value)}")
    return np.array([require_finite(f"{field}[{i}]", v) for i, v in enumerate(value)])


def _yaw_T(xy: np.ndarray, z: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return G.transform(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), [xy[0], xy[1], z])


def _check_workspace(task: str, part: str, field: str, p: np.ndarray, workspace: MountConfig | None) -> None:
    if workspace is None:
        return
    if not workspace.in_workspace(p):
        raise ParameterError(
            f"{task}: part {part!r} field {field!r} = {np.round(p, 4).tolist()} is outside the reachable "
            f"workspace [{list(workspace.workspace_min)}, {list(workspace.workspace_max)}]"
        )


@dataclasses.dataclass(frozen=True)
class Layout:
    """Initial placement of the movable parts: ``name -> (x, y, yaw)`` on the table in {W}
    (shafts and pegs: the position of their holder)."""

    placements: Mapping[str, tuple[float, float, float]]

    def __post_init__(self) -> None:
        clean = {}
        for name, v in self.placements.items():
            if len(v) != 3:
                raise ParameterError(f"layout: part {name!r} placement must be (x, y, yaw), got {list(v)}")
            clean[name] = tuple(require_finite(f"layout.{name}[{i}]", x) for i, x in enumerate(v))
        object.__setattr__(self, "placements", types.MappingProxyType(clean))

    def xy(self, name: str) -> np.ndarray:
        return np.array(self.placements[name][:2])

    def yaw(self, name: str) -> float:
        return self.placements[name][2]

    def pose(self, name: str, z: float = 0.0) -> np.ndarray:
        """4x4 pose in {W} of the part's frame at height ``z``."""
        x, y, yaw = self.placements[name]
        return _yaw_T(np.array([x, y]), z, yaw)


class PlannerInputs(NamedTuple):
    """Plain data for ``SequencePlanner(parts, pick, place, predecessors)``."""

    parts: tuple[str, ...]
    pick: dict[str, np.ndarray]
    place: dict[str, np.ndarray]
    predecessors: dict[str, frozenset[str]]


def _check_acyclic(task: str, field: str, predecessors: Mapping[str, frozenset[str]]) -> None:
    """Raise naming the parts of a cycle in the precedence graph."""
    state: dict[str, int] = {}

    def visit(n: str, path: list[str]) -> None:
        state[n] = 1
        for p in sorted(predecessors.get(n, ())):
            if state.get(p) == 1:
                cycle = path[path.index(p):] + [p] if p in path else [n, p]
                raise ParameterError(f"{task}: field {field!r} has a cyclic precedence: {' -> '.join(cycle)}")
            if state.get(p) is None:
                visit(p, path + [p])
        state[n] = 2

    for n in sorted(predecessors):
        if state.get(n) is None:
            visit(n, [n])


# --------------------------------------------------------------------------------------------
# gearbox
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class BasePlate:
    """The rigidly mounted fixture with the two shaft seats."""

    position: tuple[float, float, float] = (0.36, 0.40, 0.0)
    yaw: float = 0.0
    size: tuple[float, float, float] = (0.16, 0.10, 0.025)
    seat_depth: float = 0.018
    seat_clearance: float = 0.0008
    #: 45-degree lead-in chamfer at each seat's mouth [m] (printed seats are countersunk): the
    #: mouth's radius is seat radius + chamfer, narrowing to the seat radius ``chamfer`` below
    #: the plate's top. 0 = a sharp edge.
    seat_chamfer: float = 0.0

    def __post_init__(self) -> None:
        for i, v in enumerate(self.position):
            require_finite(f"base_plate.position[{i}]", v)
        require_finite("base_plate.yaw", self.yaw)
        for i, v in enumerate(self.size):
            require_positive(f"base_plate.size[{i}]", v)
        require_range("base_plate.seat_depth", self.seat_depth, 0.0, self.size[2], lo_open=True, hi_open=True)
        if not self.seat_clearance > 0.0:
            raise ParameterError(f"base_plate: field 'seat_clearance' = {self.seat_clearance} must be > 0")
        require_range("base_plate.seat_chamfer", self.seat_chamfer, 0.0, 0.5 * self.seat_depth, hi_open=True)

    @property
    def T_W_plate(self) -> np.ndarray:
        return _yaw_T(np.array(self.position[:2]), self.position[2], self.yaw)

    @property
    def top(self) -> float:
        return self.position[2] + self.size[2]


@dataclasses.dataclass(frozen=True)
class HolderSpec:
    """Printed ring holders that stand a shaft (or peg) upright."""

    height: float = 0.03
    wall: float = 0.006
    clearance: float = 0.0015

    def __post_init__(self) -> None:
        require_positive("holders.height", self.height)
        require_positive("holders.wall", self.wall)
        if not self.clearance > 0.0:
            raise ParameterError(f"holders: field 'clearance' = {self.clearance} must be > 0")

    def outer_radius(self, part_diameter: float) -> float:
        return part_diameter / 2 + self.clearance + self.wall


@dataclasses.dataclass(frozen=True)
class ShaftSpec:
    name: str
    diameter: float
    length: float
    mass: float
    seat: tuple[float, float]  # in the plate frame
    holder: tuple[float, float]  # nominal, in {W}

    def __post_init__(self) -> None:
        require_positive(f"shaft {self.name!r}: diameter", self.diameter)
        require_positive(f"shaft {self.name!r}: length", self.length)
        require_positive(f"shaft {self.name!r}: mass", self.mass)
        _xy(f"shaft {self.name!r}: seat", self.seat)
        _xy(f"shaft {self.name!r}: holder", self.holder)


@dataclasses.dataclass(frozen=True)
class GearSpec:
    name: str
    shaft: str
    outer_diameter: float
    thickness: float
    hub_diameter: float
    hub_height: float
    mass: float
    pick: tuple[float, float]  # nominal, in {W}
    height: float = 0.0  # bottom above the plate top
    bore_clearance: float = 0.001

    def __post_init__(self) -> None:
        for f in ("outer_diameter", "thickness", "hub_diameter", "hub_height", "mass"):
            require_positive(f"gear {self.name!r}: {f}", getattr(self, f))
        require_range(f"gear {self.name!r}: height", self.height, 0.0, math.inf)
        if not self.bore_clearance > 0.0:
            raise ParameterError(f"gear {self.name!r}: field 'bore_clearance' = {self.bore_clearance} must be > 0")
        need = FINGERTIP_BELOW_TCP + PAD_CLEARANCE + MIN_HUB_CONTACT
        if self.hub_height < need:
            raise ParameterError(f"gear {self.name!r}: field 'hub_height' = {self.hub_height} must be >= {need:.4f} so the finger pads grip the hub above the disc")
        if not self.hub_diameter < self.outer_diameter:
            raise ParameterError(f"gear {self.name!r}: hub_diameter {self.hub_diameter} must be < outer_diameter {self.outer_diameter}")
        _xy(f"gear {self.name!r}: pick", self.pick)

    @property
    def total_height(self) -> float:
        return self.thickness + self.hub_height

    @property
    def grasp_height(self) -> float:
        """TCP height above the gear's bottom: the finger pads' lower edge just above the disc."""
        return self.thickness + PAD_CLEARANCE + FINGERTIP_BELOW_TCP


@dataclasses.dataclass(frozen=True)
class GearboxTask:
    """The gearbox of thesis 5.1.2 (see configs/tasks/gearbox.toml)."""

    base_plate: BasePlate
    shafts: tuple[ShaftSpec, ...]
    gears: tuple[GearSpec, ...]
    holders: HolderSpec = HolderSpec()
    interlock_order: tuple[tuple[str, str], ...] = ()
    friction: float = 0.6
    grasp_from_top: float = 0.015
    name: str = "gearbox"
    workspace: MountConfig | None = dataclasses.field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        require_positive("gearbox: friction", self.friction)
        require_positive("gearbox: grasp_from_top", self.grasp_from_top)
        names = [p.name for p in (*self.shafts, *self.gears)]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ParameterError(f"gearbox: duplicate part name(s) {dup}")
        if len(self.shafts) != 2 or len(self.gears) != 3:
            raise ParameterError(f"gearbox: needs 2 shafts and 3 gears, got {len(self.shafts)} and {len(self.gears)}")
        if len({s.diameter for s in self.shafts}) != 2:
            raise ParameterError("gearbox: the two shafts must have different diameters")
        if len({g.outer_diameter for g in self.gears}) != 3:
            raise ParameterError("gearbox: the three gears must have different sizes (outer_diameter)")
        shafts = {s.name: s for s in self.shafts}
        for g in self.gears:
            if g.shaft not in shafts:
                raise ParameterError(f"gearbox: part {g.name!r} field 'shaft' names unknown part {g.shaft!r}; shafts: {sorted(shafts)}")
        for i, pair in enumerate(self.interlock_order):
            if len(pair) != 2:
                raise ParameterError(f"gearbox: interlock_order[{i}] must be [before, after], got {list(pair)}")
            for n in pair:
                if n not in names:
                    raise ParameterError(f"gearbox: field 'interlock_order[{i}]' names unknown part {n!r}; parts: {names}")
        # seats inside the plate and apart from each other
        half = np.array(self.base_plate.size[:2]) / 2
        for s in self.shafts:
            r = self.seat_radius(s.name)
            if np.any(np.abs(s.seat) + r > half):
                raise ParameterError(f"gearbox: part {s.name!r} field 'seat' = {list(s.seat)} puts the seat outside the base plate")
        a, b = self.shafts
        if np.linalg.norm(np.subtract(a.seat, b.seat)) < self.seat_radius(a.name) + self.seat_radius(b.name) + 0.003:
            raise ParameterError(f"gearbox: seats of {a.name!r} and {b.name!r} overlap (field 'seat')")
        if not self.grasp_from_top < PALM_ABOVE_TCP - PAD_CLEARANCE:
            raise ParameterError(f"gearbox: field 'grasp_from_top' = {self.grasp_from_top} must be < {PALM_ABOVE_TCP - PAD_CLEARANCE:.4f} "
                                 "(the shaft's top would hit the hand's palm)")
        for s in self.shafts:
            pad_bottom = s.length - self.grasp_from_top - FINGERTIP_BELOW_TCP  # above the shaft's bottom
            if pad_bottom < self.holders.height + PAD_CLEARANCE:
                raise ParameterError(f"gearbox: part {s.name!r}: grasping it {self.grasp_from_top} below its top puts the pads into its "
                                     f"holder (field 'grasp_from_top'; pads {pad_bottom:.4f} above the bottom, holder {self.holders.height})")
            if pad_bottom - self.base_plate.seat_depth < PAD_CLEARANCE:
                raise ParameterError(f"gearbox: part {s.name!r}: grasping it {self.grasp_from_top} below its top puts the pads into the "
                                     "base plate at the place (field 'grasp_from_top')")
        _check_acyclic("gearbox", "interlock_order", self.predecessors())
        for part in names:
            _check_workspace("gearbox", part, "pick", self.pick_position(part), self.workspace)
            _check_workspace("gearbox", part, "place", self.place_position(part), self.workspace)

    # -- construction -----------------------------------------------------------------------

    @classmethod
    def from_config(cls, source: str | Path = "tasks/gearbox.toml", workspace: MountConfig | None | str = "default") -> GearboxTask:
        """Load ``configs/tasks/gearbox.toml`` (or a path). ``workspace`` is the robot mount
        whose reachable box the parts must lie in (default: configs/robot.toml's mount;
        ``None`` skips the check)."""
        data = dict(_load(source))
        data["workspace"] = RobotConfig.default().active_mount if workspace == "default" else workspace
        return _build_with_workspace(cls, data, source)

    # -- geometry ---------------------------------------------------------------------------

    @property
    def parts(self) -> tuple[str, ...]:
        return tuple(p.name for p in (*self.shafts, *self.gears))

    def part(self, name: str) -> ShaftSpec | GearSpec:
        for p in (*self.shafts, *self.gears):
            if p.name == name:
                return p
        raise ParameterError(f"gearbox: unknown part name {name!r}; parts: {list(self.parts)}")

    def seat_radius(self, shaft: str) -> float:
        s = self.part(shaft)
        assert isinstance(s, ShaftSpec)
        return s.diameter / 2 + self.base_plate.seat_clearance

    def seat_position(self, shaft: str) -> np.ndarray:
        """Centre of the seat hole's top (on the plate top) in {W}."""
        s = self.part(shaft)
        if not isinstance(s, ShaftSpec):
            raise ParameterError(f"gearbox: part {shaft!r} is not a shaft")
        return G.transform_point(self.base_plate.T_W_plate, [s.seat[0], s.seat[1], self.base_plate.size[2]])

    def bore_radius(self, gear: str) -> float:
        g = self.part(gear)
        assert isinstance(g, GearSpec)
        return self.part(g.shaft).diameter / 2 + g.bore_clearance  # type: ignore[union-attr]

    def place_pose(self, name: str) -> np.ndarray:
        """Assembled pose (4x4 in {W}) of the part's frame."""
        p = self.part(name)
        T = self.base_plate.T_W_plate
        if isinstance(p, ShaftSpec):
            z = self.base_plate.size[2] - self.base_plate.seat_depth
            return T @ G.transform(None, [p.seat[0], p.seat[1], z])
        s = self.part(p.shaft)
        return T @ G.transform(None, [s.seat[0], s.seat[1], self.base_plate.size[2] + p.height])  # type: ignore[union-attr]

    def grasp_height(self, name: str) -> float:
        """TCP height above the part's frame origin when grasping it."""
        p = self.part(name)
        return p.length - self.grasp_from_top if isinstance(p, ShaftSpec) else p.grasp_height

    def nominal_layout(self) -> Layout:
        pl = {s.name: (s.holder[0], s.holder[1], 0.0) for s in self.shafts}
        pl.update({g.name: (g.pick[0], g.pick[1], 0.0) for g in self.gears})
        return Layout(pl)

    def footprint_radius(self, name: str) -> float:
        """Radius [m] of the circle a part (or its holder) occupies on the table."""
        p = self.part(name)
        if isinstance(p, ShaftSpec):
            return self.holders.outer_radius(p.diameter)
        return p.outer_diameter / 2

    def pick_position(self, name: str, layout: Layout | None = None) -> np.ndarray:
        """TCP grasp position in {W} at the part's initial placement."""
        layout = layout or self.nominal_layout()
        if name not in layout.placements:
            raise ParameterError(f"gearbox: layout has no placement for part {name!r}")
        return layout.pose(name)[:3, 3] + [0.0, 0.0, self.grasp_height(name)]

    def place_position(self, name: str) -> np.ndarray:
        """TCP position in {W} when the part is at its assembled pose."""
        return self.place_pose(name)[:3, 3] + [0.0, 0.0, self.grasp_height(name)]

    # -- precedence -------------------------------------------------------------------------

    def predecessors(self) -> dict[str, frozenset[str]]:
        """``part -> parts that must be placed before it``: a shaft before the gears on it, a
        lower gear before one stacked above it on the same shaft, and ``interlock_order``."""
        pred: dict[str, set[str]] = {n: set() for n in self.parts}
        for g in self.gears:
            pred[g.name].add(g.shaft)
            for h in self.gears:
                if h.shaft == g.shaft and h.height < g.height:
                    pred[g.name].add(h.name)
        for before, after in self.interlock_order:
            pred[after].add(before)
        return {k: frozenset(v) for k, v in pred.items()}

    def planner_inputs(self, layout: Layout | None = None) -> PlannerInputs:
        """``(parts, pick, place, predecessors)`` for ``SequencePlanner``: part names, TCP pick
        and place positions (3-vectors in {W}) and the predecessor mapping."""
        parts = self.parts
        return PlannerInputs(
            parts=parts,
            pick={n: self.pick_position(n, layout) for n in parts},
            place={n: self.place_position(n) for n in parts},
            predecessors=self.predecessors(),
        )


# --------------------------------------------------------------------------------------------
# insertion
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ReceptacleSpec:
    position: tuple[float, float, float] = (0.36, 0.40, 0.0)
    yaw: float = 0.0
    size: tuple[float, float, float] = (0.16, 0.07, 0.05)
    hole_depth: float = 0.04
    #: 45-degree chamfer at each hole's mouth [m]: the mouth's radius is hole radius + chamfer,
    #: narrowing to the hole radius ``chamfer`` below the top. 0 = a sharp edge.
    chamfer: float = 0.0

    def __post_init__(self) -> None:
        for i, v in enumerate(self.position):
            require_finite(f"receptacle.position[{i}]", v)
        require_finite("receptacle.yaw", self.yaw)
        for i, v in enumerate(self.size):
            require_positive(f"receptacle.size[{i}]", v)
        require_range("receptacle.hole_depth", self.hole_depth, 0.0, self.size[2], lo_open=True, hi_open=True)
        require_range("receptacle.chamfer", self.chamfer, 0.0, 0.5 * self.hole_depth, hi_open=True)

    @property
    def T_W_receptacle(self) -> np.ndarray:
        return _yaw_T(np.array(self.position[:2]), self.position[2], self.yaw)

    @property
    def top(self) -> float:
        return self.position[2] + self.size[2]


@dataclasses.dataclass(frozen=True)
class PegSpec:
    name: str
    diameter: float
    length: float
    mass: float
    hole: tuple[float, float]  # in the receptacle frame
    rack: tuple[float, float]  # in {W}
    clearance: float | None = None  # radial; None = the task's default

    def __post_init__(self) -> None:
        for f in ("diameter", "length", "mass"):
            require_positive(f"peg {self.name!r}: {f}", getattr(self, f))
        if self.clearance is not None:
            c = require_finite(f"peg {self.name!r}: clearance", self.clearance)
            if not c > 0.0:
                raise ParameterError(f"insertion: part {self.name!r} field 'clearance' = {c} must be > 0 [m]")
        _xy(f"peg {self.name!r}: hole", self.hole)
        _xy(f"peg {self.name!r}: rack", self.rack)


@dataclasses.dataclass(frozen=True)
class InsertionTask:
    """The peg-in-hole task of thesis 5.1.3 (see configs/tasks/insertion.toml)."""

    receptacle: ReceptacleSpec
    pegs: tuple[PegSpec, ...]
    clearance: float = 0.0005
    rack: HolderSpec = HolderSpec()
    friction: float = 0.5
    grasp_from_top: float = 0.015
    active_peg: str = ""
    start_height: float = 0.06
    name: str = "insertion"
    workspace: MountConfig | None = dataclasses.field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        c = require_finite("insertion: clearance", self.clearance)
        if not c > 0.0:
            raise ParameterError(f"insertion: field 'clearance' = {c} must be > 0 [m] (radial peg/hole clearance)")
        require_positive("insertion: friction", self.friction)
        require_positive("insertion: start_height", self.start_height)
        names = [p.name for p in self.pegs]
        if len(self.pegs) != 3:
            raise ParameterError(f"insertion: needs three pegs, got {len(self.pegs)}")
        if len(set(names)) != 3:
            raise ParameterError(f"insertion: duplicate peg name(s) in {names}")
        if len({p.diameter for p in self.pegs}) != 3:
            raise ParameterError("insertion: the three pegs must have different diameters")
        if not self.active_peg:
            object.__setattr__(self, "active_peg", names[0])
        if self.active_peg not in names:
            raise ParameterError(f"insertion: field 'active_peg' names unknown part {self.active_peg!r}; pegs: {names}")
        half = np.array(self.receptacle.size[:2]) / 2
        for p in self.pegs:
            r = self.hole_radius(p.name)
            if np.any(np.abs(p.hole) + r + 0.002 > half):
                raise ParameterError(f"insertion: part {p.name!r} field 'hole' = {list(p.hole)} puts the hole outside the receptacle")
            if p.length <= self.receptacle.hole_depth + self.grasp_from_top:
                raise ParameterError(f"insertion: part {p.name!r} field 'length' = {p.length} is too short to be grasped at full depth")
        for i, a in enumerate(self.pegs):
            for b in self.pegs[i + 1:]:
                if np.linalg.norm(np.subtract(a.hole, b.hole)) < self.hole_radius(a.name) + self.hole_radius(b.name) + 0.003:
                    raise ParameterError(f"insertion: holes of {a.name!r} and {b.name!r} overlap (field 'hole')")
        for p in self.pegs:
            _check_workspace("insertion", p.name, "hole", self.inserted_position(p.name), self.workspace)
            _check_workspace("insertion", p.name, "rack", self.rack_position(p.name), self.workspace)
            _check_workspace("insertion", p.name, "start", self.start_tcp_pose(p.name)[:3, 3], self.workspace)

    @classmethod
    def from_config(cls, source: str | Path = "tasks/insertion.toml", workspace: MountConfig | None | str = "default") -> InsertionTask:
        data = dict(_load(source))
        data["workspace"] = RobotConfig.default().active_mount if workspace == "default" else workspace
        return _build_with_workspace(cls, data, source)

    @property
    def parts(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.pegs)

    def peg(self, name: str) -> PegSpec:
        for p in self.pegs:
            if p.name == name:
                return p
        raise ParameterError(f"insertion: unknown part name {name!r}; pegs: {list(self.parts)}")

    def peg_clearance(self, name: str) -> float:
        p = self.peg(name)
        return self.clearance if p.clearance is None else p.clearance

    def hole_radius(self, name: str) -> float:
        """Hole radius [m] = peg radius + radial clearance."""
        return self.peg(name).diameter / 2 + self.peg_clearance(name)

    def hole_axis_pose(self, name: str) -> np.ndarray:
        """Pose (4x4 in {W}) of the hole's mouth: origin at the top centre, z up the axis."""
        p = self.peg(name)
        return self.receptacle.T_W_receptacle @ G.transform(None, [p.hole[0], p.hole[1], self.receptacle.size[2]])

    def inserted_pose(self, name: str) -> np.ndarray:
        """Peg frame (bottom centre) at full depth (4x4 in {W})."""
        return self.hole_axis_pose(name) @ G.transform(None, [0.0, 0.0, -self.receptacle.hole_depth])

    def inserted_position(self, name: str) -> np.ndarray:
        """TCP position in {W} with the peg at full depth."""
        return self.inserted_pose(name)[:3, 3] + [0.0, 0.0, self.grasp_height(name)]

    def grasp_height(self, name: str) -> float:
        return self.peg(name).length - self.grasp_from_top

    def rack_position(self, name: str) -> np.ndarray:
        p = self.peg(name)
        return np.array([p.rack[0], p.rack[1], self.grasp_height(name)])

    def start_tcp_pose(self, name: str | None = None) -> np.ndarray:
        """TCP start pose of a trial: peg bottom ``start_height`` above the hole mouth, on the
        axis, pointing down (the home configuration)."""
        from .robot import top_down_rotation

        name = name or self.active_peg
        mouth = self.hole_axis_pose(name)
        p = mouth[:3, 3] + [0.0, 0.0, self.start_height + self.grasp_height(name)]
        return G.transform(top_down_rotation(self.receptacle.yaw), p)


# --------------------------------------------------------------------------------------------
# training
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CubeSpec:
    name: str
    edge: float
    mass: float
    position: tuple[float, float]
    rgba: tuple[float, float, float, float] = (0.8, 0.1, 0.1, 1.0)

    def __post_init__(self) -> None:
        require_positive(f"cube {self.name!r}: edge", self.edge)
        require_positive(f"cube {self.name!r}: mass", self.mass)
        _xy(f"cube {self.name!r}: position", self.position)
        for i, v in enumerate(self.rgba):
            require_range(f"cube {self.name!r}: rgba[{i}]", v, 0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class TargetArea:
    centre: tuple[float, float] = (0.45, 0.40)
    size: tuple[float, float] = (0.12, 0.12)
    rgba: tuple[float, float, float, float] = (0.02, 0.02, 0.02, 1.0)

    def __post_init__(self) -> None:
        _xy("target_area.centre", self.centre)
        for i, v in enumerate(self.size):
            require_positive(f"target_area.size[{i}]", v)

    def contains(self, xy: np.ndarray) -> bool:
        d = np.abs(np.asarray(xy, dtype=float)[:2] - self.centre)
        return bool(np.all(d <= np.array(self.size) / 2))


@dataclasses.dataclass(frozen=True)
class TrainingTask:
    """Coloured cubes and a black target area (thesis 5.1.1); no order is imposed."""

    cubes: tuple[CubeSpec, ...]
    target_area: TargetArea = TargetArea()
    friction: float = 0.7
    name: str = "training"
    workspace: MountConfig | None = dataclasses.field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        require_positive("training: friction", self.friction)
        names = [c.name for c in self.cubes]
        if not names:
            raise ParameterError("training: needs at least one cube")
        if len(set(names)) != len(names):
            raise ParameterError(f"training: duplicate cube name(s) in {names}")
        for c in self.cubes:
            _check_workspace("training", c.name, "position", np.array([*c.position, c.edge / 2]), self.workspace)
        ta = self.target_area
        for corner in ((-1, -1), (-1, 1), (1, -1), (1, 1)):
            p = np.array(ta.centre) + np.array(corner) * np.array(ta.size) / 2
            _check_workspace("training", "target_area", "centre/size", np.array([*p, 0.0]), self.workspace)

    @classmethod
    def from_config(cls, source: str | Path = "tasks/training.toml", workspace: MountConfig | None | str = "default") -> TrainingTask:
        data = dict(_load(source))
        data["workspace"] = RobotConfig.default().active_mount if workspace == "default" else workspace
        return _build_with_workspace(cls, data, source)

    @property
    def parts(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cubes)

    def cube(self, name: str) -> CubeSpec:
        for c in self.cubes:
            if c.name == name:
                return c
        raise ParameterError(f"training: unknown part name {name!r}; cubes: {list(self.parts)}")

    def nominal_layout(self) -> Layout:
        return Layout({c.name: (c.position[0], c.position[1], 0.0) for c in self.cubes})

    def place_positions(self) -> dict[str, np.ndarray]:
        """TCP positions that put the cubes side by side inside the target area."""
        n = len(self.cubes)
        cols = math.ceil(math.sqrt(n))
        ta = self.target_area
        out = {}
        for i, c in enumerate(self.cubes):
            r, k = divmod(i, cols)
            fx = (k + 0.5) / cols - 0.5
            fy = (r + 0.5) / math.ceil(n / cols) - 0.5
            out[c.name] = np.array([ta.centre[0] + fx * ta.size[0], ta.centre[1] + fy * ta.size[1], c.edge / 2])
        return out


# --------------------------------------------------------------------------------------------
# loading
# --------------------------------------------------------------------------------------------


def _load(source: str | Path) -> Mapping:
    return load_toml(source)


def _build_with_workspace(cls: type, data: dict, source: str | Path):  # type: ignore[no-untyped-def]
    """Build the record from the TOML tables, then attach the workspace (an object, not TOML)
    so that ``__post_init__`` checks reachability; errors carry the config's name."""
    workspace = data.pop("workspace")
    where = str(source)
    record = build(cls, data, where)
    if workspace is None:
        return record
    try:
        return dataclasses.replace(record, workspace=workspace)
    except ParameterError as exc:
        raise ParameterError(f"{where}: {exc}") from exc


_TASKS = {"gearbox": GearboxTask, "insertion": InsertionTask, "training": TrainingTask}


def load_task(name: str, source: str | Path | None = None, workspace: MountConfig | None | str = "default"):  # type: ignore[no-untyped-def]
    """Load a task model by name ("gearbox", "insertion", "training") from its packaged config
    or from ``source``."""
    if name not in _TASKS:
        raise ParameterError(f"task = {name!r} is not one of {sorted(_TASKS)}")
    return _TASKS[name].from_config(source or f"tasks/{name}.toml", workspace=workspace)
