"""MuJoCo scenes of thesis 5.1 built from the task models with ``mujoco.MjSpec``.

Each builder starts from the avatar platform of :func:`teleonudge.models.robot.build_platform_spec`
(table = {W}, wall, Panda at T_WB, pan-tilt head with camera and microphone, overhead
perception camera) and adds the task: fixtures, parts with masses and friction, holes.

**Holes** (shaft seats, peg holes, gear bores, holders) are rings of boxes (``SceneOptions``:
``ring_segments`` per ring for the gearbox's seats, bores, holders and the peg racks;
``receptacle_segments`` per straight wall and ``receptacle_rim_segments`` per mouth and bevel ring
for the receptacle's peg holes, below) whose inner faces are tangent to the hole's circle: the
free opening is a regular polygon whose *apothem* is the hole radius, so the stated clearance is
the smallest gap anywhere around the peg. A peg within the clearance enters; one that is tilted or
offset beyond it lands on the ring or wedges between the walls (nothing passes through geometry;
see tests/plant/test_scenes.py for the forces). The receptacle's holes may have a 45-degree bevel
at the mouth (``[receptacle] chamfer`` in configs/tasks/insertion.toml, :func:`add_chamfer`), as
machined receptacles do: an offset within clearance + chamfer slides down the cone into the hole,
a larger one lands on the flat top. Fixtures are static (welded to the world).

**Receptacle holes: octagons** (``SceneOptions``: ``receptacle_segments = 8`` boxes per
straight-wall ring and ``receptacle_rim_segments = 8`` per mouth and bevel ring; the gearbox's
seats, bores, holders and the peg racks keep ``ring_segments = 16``). Why: MuJoCo tests every box
of the hole whose bounding box overlaps the peg's square one (~0.5-2 us a pair, touching or not);
with 16-sided rings 12 boxes per ring pass, with the octagon 4 (its segment k faces 45 k degrees in
the receptacle frame, i.e. the corners of the peg's box, whose frame has the receptacle's yaw).
What the octagon changes: the smallest gap is still the clearance c (every face's apothem is the
hole radius, 0.5 mm); the peg's axis can move c towards a face and c / cos(22.5 deg) = 0.54 mm
towards a corner (16-gon: 0.51 mm); the largest gap of the opening around a centred peg, at a
corner, is (r + c) / cos(22.5 deg) - r: 0.95, 1.20, 1.45 mm for the small, medium and large peg
(16-gon: 0.61, 0.67, 0.73 mm); wall and bevel contact normals are one of 8 directions.
The funnel is an octagon too, on purpose: a 16-sided funnel over octagonal walls (tried) overhangs
the octagon's corners by (r + c)(1 / cos(22.5 deg) - 1) = 0.45-0.95 mm, and a peg pressed into a
corner (0.541 mm off-axis, 0.041 mm under that edge) caught on it when pulled out: peak pull 96 N
against the plain 16-gon cylinder's 27 N with the peg pressed ~29 N sideways, 275 against 55 N
with ~69 N. With the octagonal funnel the lower edge is the wall and withdrawal is as with the
16-gon cylinder (25 vs 27 N, 65 vs 55 N; tests/plant/test_scenes.py). Cost: the follower (16 seeds,
no recommender) inserts in 11.1 s mean against 9.4 s with 16-gon holes and cylinder pegs (the
hybrid: 10.3 s); per contact step on the benchmark's trajectory (benchmarks/plant.py,
physics_us_per_step_contact, with the pegs below) 63 us against 16-gon 94, 12-gon 84, hybrid 77,
and 108 us before any of these changes. The peg-physics tests (funnel, rim, wedging depth against
the closed form) hold for all three pegs; tests/plant/test_scenes.py.

**Insertion pegs** collide as a capsule shaft plus a cylinder foot (``SceneOptions.peg_collision
= "capsule_foot"``, :func:`_add_peg_geoms`; a visual-only cylinder shows them). The foot (radius
r, height r) holds the capsule's lower hemisphere, so the flat bottom face, the sharp bottom
edge (rim landing, the wedging contact at the bottom) and the whole side are the cylinder's;
only the top r of the peg (5, 8, 11 mm for the small, medium, large peg) is a hemisphere.
Nothing in the insertion task touches the top end (the palm is ~30 mm above it); the pads,
18.5 mm tall, their lower edge 9.5 mm below the TCP, which is 15 mm below the top
(models/robot.py ``FINGERTIP_BELOW_TCP``, ``grasp_from_top``): they span 6.0-24.5 mm below
the top and meet the straight side over 18.5, 16.5 and 13.5 mm (the cylinder: 18.5 mm each).
Why: capsule-box pairs (the shaft against the hole boxes and the finger pads) have MuJoCo's analytic collider (~0.5 us a pair against ~1.1-2.3 us for the general convex
one a cylinder needs); only the short foot still takes the convex path. Benchmark trajectory
(with octagonal holes throughout): 80 -> 72 us per contact step. ``"cylinder"`` restores the single
cylinder. The gearbox's shafts stay cylinders (a gear's bore slides over the shaft's top end).
With pegs so built, the receptacle's mouth and bevel boxes (the top ``chamfer`` of each hole)
collide with the pegs' feet and the robot but not with the shafts (collision bits ``RIM_*`` /
``FOOT_*``). Exact for a peg within 45 degrees of upright: the shaft starts r above the
bottom face, so its lowest point is r cos(tilt) (> ``chamfer``) above the peg's, and a peg
not yet in the hole reaches at most ``chamfer`` below the top; a peg in the hole has its side
stopped by the straight wall's top edge (a wall box, which the shaft meets) before the 45-degree
cone. Beyond 45 degrees the shaft's side may pass the far bevel and rest on the wall top
instead: at most the bevel's 1.5 mm lower (test: driven at 60 degrees the peg stops 0.7 mm
lower than the plain cylinder; at 20 and 40 degrees within 0.3 mm), as may a peg lying across
a mouth. Saves the shaft-rim box pairs a deep peg's bounding box overlaps (octagon
throughout: 72 -> 63 us per contact step). What is left per contact step: ~20 us dynamics,
~7-9 broadphase, ~8 peg-wall box pairs (4 shaft, 4 foot: the bottom edge needs the convex
collider), the funnel's pairs with the foot at the mouth, the pads and their 24
solver rows (condim 6: with condim 4 the gearbox follower no longer seats its shaft), ~19 us
in the constraint solver.

**Grasping** is by friction only: the fingers' pads (condim 6, friction from configs/robot.toml
``[gripper]``) squeeze with up to ``force_limit``; no weld is used for any part.

**Randomised layouts** are drawn with an explicit ``numpy.random.Generator``: rejection sampling
inside the mount's reachable workspace and on the table, clear of fixtures and of each other
(footprint circles plus a margin). Same seed -> same layout -> same model, bit for bit.

The returned :class:`Scene` holds ``spec``, ``model``, ``data`` and name lookups; physics
accessors (arm state, part poses, contact forces) are separate from any task logic.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import mujoco
import numpy as np

from teleonudge.models import geometry as G
from teleonudge.models.config import ParameterError, require_positive, require_range
from teleonudge.models.robot import (
    ARM_JOINTS,
    EE_FRAME,
    ENV_CONAFFINITY,
    ENV_CONTYPE,
    FINGER_JOINTS,
    GRIPPER_ACTUATOR,
    HEAD_JOINTS,
    RobotConfig,
    build_platform_spec,
    make_arm,
    solve_top_down_ik,
)
from teleonudge.models.tasks import GearboxTask, InsertionTask, Layout, TrainingTask

__all__ = [
    "SceneOptions",
    "Scene",
    "add_ring",
    "add_block_with_holes",
    "add_chamfer",
    "build_arm_scene",
    "build_gearbox_scene",
    "build_insertion_scene",
    "build_training_scene",
    "sample_gearbox_layout",
    "sample_training_layout",
    "home_configuration",
    "joint_pd_torque",
    "PEG_DRIVER",
    "SpecDecoration",
]

#: Collision bits of the receptacle's mouth and bevel boxes (``rim``) and of the insertion pegs'
#: feet (``foot``), on top of models.robot's ENV (contype 1, conaffinity 3) and ROBOT (2, 1): a
#: geom pair collides when (contype1 & conaffinity2) or (contype2 & conaffinity1). The rim meets
#: the robot (2 & 6) and the feet (5 & 6), not the pegs' shafts (ENV 1, 3); a foot meets all that
#: ENV meets. Why and when this is exact: "Insertion pegs" in the module docstring.
RIM_CONTYPE, RIM_CONAFFINITY = 4, 2 | 4
FOOT_CONTYPE, FOOT_CONAFFINITY = ENV_CONTYPE | 4, ENV_CONAFFINITY

#: Name of the mocap body that drives the active peg through a stiff weld (insertion scene with
#: ``peg_driver=True``).
PEG_DRIVER = "peg_driver"


class SpecDecoration(Protocol):
    """Optional visual additions to a scene (e.g. :class:`teleonudge.plant.apriltag.TagDecals`:
    AprilTag cards on parts and reference tags on the table). ``add_to_spec`` is called after
    the task's bodies exist and before the initial keyframe is recorded; it must not add
    anything that collides or has mass."""

    def add_to_spec(self, spec: Any) -> None: ...


_PART_RGBA = {
    "shaft": [0.75, 0.75, 0.8, 1.0],
    "gear": [0.95, 0.55, 0.1, 1.0],
    "fixture": [0.25, 0.35, 0.6, 1.0],
    "holder": [0.4, 0.4, 0.45, 1.0],
    "peg": [0.7, 0.72, 0.75, 1.0],
}


@dataclasses.dataclass(frozen=True)
class SceneOptions:
    """Scene-building options (not task data)."""

    ring_segments: int = 16  # boxes per hole ring (gearbox seats, bores, holders, racks)
    # Boxes per ring of the insertion receptacle's holes (wall, mouth and bevel rings): an
    # octagon by default, see "Receptacle holes" in the module docstring (cost and max gap).
    receptacle_segments: int = 8
    # Boxes of the receptacle holes' mouth and bevel rings (the funnel): see the docstring.
    receptacle_rim_segments: int = 8
    gear_disc_segments: int = 8  # boxes of a gear's disc (its bore is also the hub's 16-gon)
    fixture_wall: float = 0.012  # [m] largest ring wall of a fixture hole
    layout_margin: float = 0.012  # [m] least gap between part footprints when randomising
    max_layout_tries: int = 2000
    part_condim: int = 4  # torsional friction on parts (resists spinning in the grasp)
    contact_solref: tuple[float, float] = (0.002, 1.0)  # [s, -] stiff PLA/aluminium contacts
    contact_solimp: tuple[float, float, float] = (0.99, 0.999, 0.001)  # MuJoCo solimp of parts/fixtures
    # Collision shape of the insertion pegs (the visual is always the cylinder): "capsule_foot"
    # (capsule shaft + cylinder foot, the same solid but for a rounded top end, see
    # _add_peg_geoms and "Insertion pegs" in the module docstring) or "cylinder" (one cylinder).
    peg_collision: str = "capsule_foot"
    driver_stiffness: float = 20000.0  # [N/m] translational springs of the peg driver
    driver_mass: float = 2.0  # [kg] driver carriage (~ the Panda hand's effective mass)

    def __post_init__(self) -> None:
        for name in ("ring_segments", "gear_disc_segments", "receptacle_segments", "receptacle_rim_segments"):
            if not 8 <= getattr(self, name) <= 64:
                raise ParameterError(f"{name} = {getattr(self, name)} must be in [8, 64]")
        require_positive("fixture_wall", self.fixture_wall)
        require_range("layout_margin", self.layout_margin, 0.0, 0.1)
        if self.max_layout_tries < 1:
            raise ParameterError(f"max_layout_tries = {self.max_layout_tries} must be >= 1")
        if self.peg_collision not in ("cylinder", "capsule_foot"):
            raise ParameterError(f"peg_collision = {self.peg_collision!r} must be 'cylinder' or 'capsule_foot'")
        if self.part_condim not in (1, 3, 4, 6):
            raise ParameterError(f"part_condim = {self.part_condim} must be one of (1, 3, 4, 6)")
        require_range("contact_solref[0]", self.contact_solref[0], 0.0, 1.0, lo_open=True)
        require_positive("driver_stiffness", self.driver_stiffness)
        require_positive("driver_mass", self.driver_mass)


# --------------------------------------------------------------------------------------------
# geometry builders
# --------------------------------------------------------------------------------------------


def _env_geom(geom: Any, friction: float, rgba: Sequence[float], options: SceneOptions, condim: int = 3) -> Any:
    geom.contype, geom.conaffinity = ENV_CONTYPE, ENV_CONAFFINITY
    geom.friction = [friction, 0.005, 0.0001]
    geom.rgba = list(rgba)
    geom.condim = condim
    geom.solref = list(options.contact_solref)
    geom.solimp = [*options.contact_solimp, 0.5, 2.0]
    return geom


def add_ring(
    body: Any,
    name: str,
    inner_radius: float,
    outer_radius: float,
    z_bottom: float,
    height: float,
    *,
    segments: int,
    friction: float,
    rgba: Sequence[float],
    options: SceneOptions,
    centre: Sequence[float] = (0.0, 0.0),
    condim: int = 3,
) -> list[Any]:
    """Add a ring of ``segments`` boxes to ``body``: the inner faces are tangent to the circle
    of ``inner_radius`` (the free opening's apothem), the boxes reach ``outer_radius``
    radially; z from ``z_bottom`` to ``z_bottom + height`` in the body frame."""
    if not 0.0 < inner_radius < outer_radius:
        raise ParameterError(f"ring {name!r}: need 0 < inner_radius ({inner_radius}) < outer_radius ({outer_radius})")
    half_r = 0.5 * (outer_radius - inner_radius)
    half_t = outer_radius * math.tan(math.pi / segments)
    geoms = []
    for k in range(segments):
        a = 2.0 * math.pi * k / segments
        c, s = math.cos(a), math.sin(a)
        rc = inner_radius + half_r
        g = body.add_geom(
            name=f"{name}_seg{k}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[half_r, half_t, 0.5 * height],
            pos=[centre[0] + rc * c, centre[1] + rc * s, z_bottom + 0.5 * height],
            quat=[math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)],
        )
        geoms.append(_env_geom(g, friction, rgba, options, condim))
    return geoms


def add_chamfer(
    body: Any,
    name: str,
    radius: float,
    chamfer: float,
    z_top: float,
    *,
    segments: int,
    friction: float,
    rgba: Sequence[float],
    options: SceneOptions,
    centre: Sequence[float] = (0.0, 0.0),
) -> list[Any]:
    """A 45-degree bevel of ``segments`` tilted boxes at a hole's mouth: each box's inner face
    is the cone from (``radius``, ``z_top - chamfer``) to (``radius + chamfer``, ``z_top``)
    (radius from the axis, z in the body frame), its thickness ``chamfer / sqrt 2`` fills the
    triangle between the cone and the ring below / the mouth ring outside it; it never reaches
    above ``z_top``. Segment k faces the same direction as ring segment k of :func:`add_ring`."""
    if not (radius > 0.0 and chamfer > 0.0):
        raise ParameterError(f"chamfer {name!r}: need radius ({radius}) > 0 and chamfer ({chamfer}) > 0")
    thick = chamfer / math.sqrt(2.0)  # cone face -> the triangle's right-angle corner
    slope = chamfer * math.sqrt(2.0)  # length of the cone face in a radial section
    half_t = (radius + chamfer) * math.tan(math.pi / segments)  # polygon side at the mouth
    rc, zc = radius + 0.75 * chamfer, z_top - 0.75 * chamfer  # face midpoint + thick/2 along the normal
    geoms = []
    for k in range(segments):
        a = 2.0 * math.pi * k / segments
        e_r = np.array([math.cos(a), math.sin(a), 0.0])
        e_t = np.array([-math.sin(a), math.cos(a), 0.0])
        ez = np.array([0.0, 0.0, 1.0])
        # box axes: x = outward-down face normal, y = tangent, z = up the cone (right-handed)
        Rk = np.column_stack([(e_r - ez) / math.sqrt(2.0), e_t, (e_r + ez) / math.sqrt(2.0)])
        g = body.add_geom(
            name=f"{name}_seg{k}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.5 * thick, half_t, 0.5 * slope],
            pos=[centre[0] + rc * e_r[0], centre[1] + rc * e_r[1], zc],
            quat=G.matrix_to_quat(Rk).tolist(),
        )
        geoms.append(_env_geom(g, friction, rgba, options))
    return geoms


def add_block_with_holes(
    body: Any,
    name: str,
    size: Sequence[float],
    holes: Sequence[tuple[float, float, float]],
    depth: float,
    *,
    friction: float,
    rgba: Sequence[float],
    options: SceneOptions,
    chamfer: float = 0.0,
    segments: int | None = None,
    rim_bits: bool = False,
    rim_segments: int | None = None,
) -> None:
    """A block (``size`` x, y, z; bottom centre at the body origin) with blind vertical holes
    ``(x, y, radius)`` of ``depth`` from its top: a bottom slab, a ring of ``segments`` boxes
    (default ``options.ring_segments``) per hole inside a square of half-side ``s`` (limited by
    neighbours and the block's edges), and boxes filling the rest of the top layer. ``chamfer``
    > 0 [m] bevels each mouth at 45 degrees (:func:`add_chamfer`): the ring's top ``chamfer``
    of height opens to ``radius + chamfer``. ``rim_bits``: the mouth and bevel boxes get the
    collision bits ``RIM_CONTYPE/RIM_CONAFFINITY`` (they meet the robot and the pegs' feet,
    not the pegs' capsule shafts; see "Insertion pegs" in the module docstring)."""
    segments = options.ring_segments if segments is None else int(segments)
    rim_segments = segments if rim_segments is None else int(rim_segments)
    for label, n in (("segments", segments), ("rim_segments", rim_segments)):
        if not 8 <= n <= 64:
            raise ParameterError(f"{name}: {label} = {n} must be in [8, 64]")
    sx, sy, sz = (float(v) for v in size)
    require_range(f"{name}: chamfer", chamfer, 0.0, 0.5 * depth, hi_open=True)
    hx, hy = sx / 2, sy / 2
    slab = sz - depth
    g = body.add_geom(name=f"{name}_slab", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, slab / 2], pos=[0, 0, slab / 2])
    _env_geom(g, friction, rgba, options)
    squares = []
    for i, (x, y, r) in enumerate(holes):
        s = r + options.fixture_wall
        s = min(s, hx - abs(x), hy - abs(y))
        for j, (x2, y2, _r2) in enumerate(holes):
            if j != i:
                s = min(s, 0.5 * max(abs(x - x2), abs(y - y2)))
        if s <= r + chamfer + 1e-4:
            raise ParameterError(f"{name}: hole {i} at ({x}, {y}) radius {r} (chamfer {chamfer}) leaves no wall (half-square {s:.4f})")
        squares.append((x - s, x + s, y - s, y + s))
        add_ring(
            body, f"{name}_hole{i}", r, s, slab, depth - chamfer,
            segments=segments, friction=friction, rgba=rgba, options=options, centre=(x, y),
        )
        if chamfer > 0.0:
            mouth = add_ring(
                body, f"{name}_hole{i}_mouth", r + chamfer, s, slab + depth - chamfer, chamfer,
                segments=rim_segments, friction=friction, rgba=rgba, options=options, centre=(x, y),
            )
            bevel = add_chamfer(body, f"{name}_hole{i}_chamfer", r, chamfer, slab + depth, segments=rim_segments,
                                friction=friction, rgba=rgba, options=options, centre=(x, y))
            if rim_bits:
                for g in (*mouth, *bevel):
                    g.contype, g.conaffinity = RIM_CONTYPE, RIM_CONAFFINITY
    # fill the top layer outside the squares with a grid of boxes (merged along x per row)
    xs = sorted({-hx, hx, *(q[0] for q in squares), *(q[1] for q in squares)})
    ys = sorted({-hy, hy, *(q[2] for q in squares), *(q[3] for q in squares)})
    k = 0
    for y0, y1 in zip(ys[:-1], ys[1:]):
        if y1 - y0 < 1e-6:
            continue
        run: list[float] | None = None
        cells = []
        for x0, x1 in zip(xs[:-1], xs[1:]):
            if x1 - x0 < 1e-6:
                continue
            cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
            inside = any(q[0] <= cx <= q[1] and q[2] <= cy <= q[3] for q in squares)
            if inside:
                if run:
                    cells.append(run)
                run = None
            else:
                run = [run[0], x1] if run else [x0, x1]
        if run:
            cells.append(run)
        for x0, x1 in cells:
            g = body.add_geom(
                name=f"{name}_fill{k}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[0.5 * (x1 - x0), 0.5 * (y1 - y0), depth / 2],
                pos=[0.5 * (x0 + x1), 0.5 * (y0 + y1), slab + depth / 2],
            )
            _env_geom(g, friction, rgba, options)
            k += 1


def _cylinder_inertia(mass: float, r_out: float, r_in: float, h: float) -> list[float]:
    ixx = mass * (3 * (r_out**2 + r_in**2) + h * h) / 12.0
    izz = mass * (r_out**2 + r_in**2) / 2.0
    return [ixx, ixx, izz]


def _add_free_part(spec: Any, name: str, T: np.ndarray, mass: float, inertia: Sequence[float], com_z: float) -> Any:
    pos, quat = T[:3, 3].tolist(), G.matrix_to_quat(T[:3, :3]).tolist()
    body = spec.worldbody.add_body(name=name, pos=pos, quat=quat)
    body.add_freejoint(name=f"{name}_free")
    body.mass = mass
    body.ipos = [0.0, 0.0, com_z]
    body.inertia = list(inertia)
    body.explicitinertial = True
    return body


def _add_shaft(spec: Any, name: str, T: np.ndarray, diameter: float, length: float, mass: float, friction: float, options: SceneOptions, rgba: Sequence[float]) -> Any:
    r = diameter / 2
    body = _add_free_part(spec, name, T, mass, _cylinder_inertia(mass, r, 0.0, length), length / 2)
    g = body.add_geom(name=f"{name}_geom", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[r, length / 2, 0], pos=[0, 0, length / 2])
    _env_geom(g, friction, rgba, options, options.part_condim)
    return body


def _add_peg_geoms(body: Any, name: str, radius: float, length: float, friction: float, options: SceneOptions, rgba: Sequence[float]) -> list[Any]:
    """Collision geometry of an insertion peg (bottom centre at the body origin, axis +z).

    ``options.peg_collision == "cylinder"``: one cylinder ``{name}_geom``. ``"capsule_foot"``: a
    capsule ``{name}_geom`` of the peg's radius spanning z 0..``length`` (segment ``radius`` to
    ``length - radius``) and a cylinder ``{name}_foot`` of the same radius spanning z
    0..``radius``, which contains the capsule's lower hemisphere. The union is the cylinder z
    0..``length - radius`` capped by a hemisphere: flat bottom face, sharp bottom edge and side
    are the cylinder's exactly; only the top ``radius`` of the peg is rounded. The collision
    geoms are in group 3 (hidden); a visual-only cylinder ``{name}_visual`` shows the peg."""
    if options.peg_collision == "cylinder":
        g = body.add_geom(name=f"{name}_geom", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[radius, length / 2, 0], pos=[0, 0, length / 2])
        return [_env_geom(g, friction, rgba, options, options.part_condim)]
    if length < 2.0 * radius:
        raise ParameterError(f"peg {name!r}: length {length} < diameter {2 * radius}: no room for the capsule shaft")
    shaft = body.add_geom(name=f"{name}_geom", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[radius, length / 2 - radius, 0], pos=[0, 0, length / 2])
    foot = body.add_geom(name=f"{name}_foot", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[radius, radius / 2, 0], pos=[0, 0, radius / 2])
    geoms = [_env_geom(g, friction, rgba, options, options.part_condim) for g in (shaft, foot)]
    for g in geoms:
        g.group = 3
    foot.contype, foot.conaffinity = FOOT_CONTYPE, FOOT_CONAFFINITY
    vis = body.add_geom(name=f"{name}_visual", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[radius, length / 2, 0], pos=[0, 0, length / 2])
    vis.contype, vis.conaffinity, vis.rgba = 0, 0, list(rgba)
    return geoms


def _add_peg(spec: Any, name: str, T: np.ndarray, diameter: float, length: float, mass: float, friction: float, options: SceneOptions) -> Any:
    """A free insertion peg (a cylinder of ``diameter`` x ``length``; collision: :func:`_add_peg_geoms`)."""
    r = diameter / 2
    body = _add_free_part(spec, name, T, mass, _cylinder_inertia(mass, r, 0.0, length), length / 2)
    _add_peg_geoms(body, name, r, length, friction, options, _PART_RGBA["peg"])
    return body


def _add_holder(spec: Any, name: str, xy: Sequence[float], part_diameter: float, holder: Any, friction: float, options: SceneOptions) -> None:
    body = spec.worldbody.add_body(name=name, pos=[xy[0], xy[1], 0.0])
    r_in = part_diameter / 2 + holder.clearance
    add_ring(body, name, r_in, r_in + holder.wall, 0.0, holder.height, segments=options.ring_segments,
             friction=friction, rgba=_PART_RGBA["holder"], options=options)


# --------------------------------------------------------------------------------------------
# scene container and physics accessors
# --------------------------------------------------------------------------------------------


class Scene:
    """A compiled scene: ``spec``, ``model``, ``data`` plus the task, layout and name lookups.

    ``reset()`` restores the initial state (keyframe ``"initial"``). Accessors read physics;
    they hold no task logic.
    """

    def __init__(self, spec: Any, task: Any, layout: Layout | None, robot: RobotConfig, parts: Sequence[str], with_robot: bool) -> None:
        self.spec = spec
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.task = task
        self.layout = layout
        self.robot = robot
        self.parts = tuple(parts)
        self.with_robot = with_robot
        m = self.model
        self.part_body = {n: m.body(n).id for n in self.parts}
        self._part_geoms = {n: {i for i in range(m.ngeom) if m.geom_bodyid[i] == self.part_body[n]} for n in self.parts}
        if with_robot:
            self.arm_qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in ARM_JOINTS])
            self.arm_vadr = np.array([m.jnt_dofadr[m.joint(n).id] for n in ARM_JOINTS])
            self.finger_qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in FINGER_JOINTS])
            self.arm_act = np.array([m.actuator(f"{n}_motor").id for n in ARM_JOINTS])
            self.gripper_act = m.actuator(GRIPPER_ACTUATOR).id
            self.ee_site = m.site(EE_FRAME).id
            self.finger_bodies = {m.body("panda_leftfinger").id, m.body("panda_rightfinger").id}
            self.head_qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in HEAD_JOINTS]) if robot.active_mount.head else np.zeros(0, int)
        if m.nkey:
            mujoco.mj_resetDataKeyframe(m, self.data, m.key("initial").id)
        mujoco.mj_forward(m, self.data)

    # -- state ------------------------------------------------------------------------------

    def reset(self) -> None:
        """Back to the initial state (keyframe "initial")."""
        mujoco.mj_resetDataKeyframe(self.model, self.data, self.model.key("initial").id)
        mujoco.mj_forward(self.model, self.data)

    def step(self, n: int = 1) -> None:
        mujoco.mj_step(self.model, self.data, n)

    @property
    def time(self) -> float:
        return float(self.data.time)

    def arm_q(self) -> np.ndarray:
        return self.data.qpos[self.arm_qadr].copy()

    def arm_qd(self) -> np.ndarray:
        return self.data.qvel[self.arm_vadr].copy()

    def arm_bias(self) -> np.ndarray:
        """MuJoCo's c(q, qd) + g(q) on the arm joints [N m] (valid after a step/forward)."""
        return self.data.qfrc_bias[self.arm_vadr].copy()

    def arm_mass_diag(self) -> np.ndarray:
        """Diagonal of the joint-space inertia (incl. armature) on the arm joints [kg m^2]:
        the last entry of each row of MuJoCo's lower-triangular CSR ``data.M``."""
        m = self.model
        return self.data.M[m.M_rowadr[self.arm_vadr] + m.M_rownnz[self.arm_vadr] - 1].copy()

    def gripper_width(self) -> float:
        return float(self.data.qpos[self.finger_qadr].sum())

    def set_arm_torque(self, tau: np.ndarray) -> None:
        self.data.ctrl[self.arm_act] = tau

    def set_gripper(self, width: float) -> None:
        """Commanded opening width [m]; the servo squeezes with at most the force limit."""
        self.data.ctrl[self.gripper_act] = width

    def ee_pose(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.data.site_xmat[self.ee_site].reshape(3, 3)
        T[:3, 3] = self.data.site_xpos[self.ee_site]
        return T

    def part_pose(self, name: str) -> np.ndarray:
        """4x4 pose in {W} of a part's frame (bottom centre, z along its axis)."""
        if name not in self.part_body:
            raise ParameterError(f"unknown part name {name!r}; parts in this scene: {list(self.parts)}")
        b = self.part_body[name]
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[b].reshape(3, 3)
        T[:3, 3] = self.data.xpos[b]
        return T

    def part_poses(self) -> dict[str, np.ndarray]:
        return {n: self.part_pose(n) for n in self.parts}

    def contact_force(self, name: str, exclude_fingers: bool = False) -> float:
        """Sum of contact normal force magnitudes [N] on a part's geoms."""
        if name not in self._part_geoms:
            raise ParameterError(f"unknown part name {name!r}; parts in this scene: {list(self.parts)}")
        geoms = self._part_geoms[name]
        m, d = self.model, self.data
        f6 = np.zeros(6)
        total = 0.0
        for i in range(d.ncon):
            c = d.contact[i]
            if c.geom1 in geoms or c.geom2 in geoms:
                other = c.geom2 if c.geom1 in geoms else c.geom1
                if exclude_fingers and self.with_robot and m.geom_bodyid[other] in self.finger_bodies:
                    continue
                mujoco.mj_contactForce(m, d, i, f6)
                total += abs(f6[0])
        return total

    def finger_contacts(self, name: str) -> int:
        """Number of fingers (0-2) touching the part."""
        geoms = self._part_geoms[name]
        m, d = self.model, self.data
        touching = set()
        for i in range(d.ncon):
            c = d.contact[i]
            for a, b in ((c.geom1, c.geom2), (c.geom2, c.geom1)):
                if a in geoms and m.geom_bodyid[b] in self.finger_bodies:
                    touching.add(int(m.geom_bodyid[b]))
        return len(touching)


def joint_pd_torque(
    q: np.ndarray, qd: np.ndarray, q_ref: np.ndarray, bias: np.ndarray, stiffness: np.ndarray, damping_ratio: float, inertia_diag: np.ndarray, limits: np.ndarray
) -> np.ndarray:
    """Joint-space PD with bias compensation for scripted arm motions (homing, tests):
    ``tau = bias + K (q_ref - q) - D qd``, ``D = 2 zeta sqrt(K m_ii)``, clipped to ``limits``.
    ``stiffness`` [N m/rad], ``inertia_diag`` [kg m^2] (diagonal of M), ``limits`` [N m]."""
    D = 2.0 * damping_ratio * np.sqrt(stiffness * inertia_diag)  # [N m s/rad]
    tau = bias + stiffness * (q_ref - q) - D * qd
    return np.clip(tau, -limits, limits)


_HOME_CACHE: dict[str, np.ndarray] = {}


def home_configuration(robot: RobotConfig) -> np.ndarray:
    """Arm joints with the TCP pointing down above the workspace centre at the workspace's top
    (clear of every part), found by IK from the nominal posture."""
    m = robot.active_mount
    key = repr(m)  # the result depends on the mount only (cached: IK takes ~50 ms)
    if key in _HOME_CACHE:
        return _HOME_CACHE[key]
    lo, hi = np.array(m.workspace_min), np.array(m.workspace_max)
    p = np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), hi[2]])
    arm = make_arm("pinocchio", robot)
    r = solve_top_down_ik(arm, p, np.array(m.nominal_posture), q_posture=np.array(m.nominal_posture), max_iterations=500)
    if not r.converged:  # pragma: no cover - the workspace box is checked by IK in tests
        raise ParameterError(f"home position {p.tolist()} is not reachable for mount {robot.mount!r}")
    r.q.setflags(write=False)
    _HOME_CACHE[key] = r.q
    return r.q


def _platform(robot: RobotConfig, with_robot: bool) -> Any:
    spec = build_platform_spec(robot)
    if not with_robot:
        # drop the arm (keep table, wall, head and cameras): for fixture-only physics tests
        spec.delete(spec.body("panda_link0"))
        for a in list(spec.actuators):
            if a.target.startswith("panda_") or a.name == GRIPPER_ACTUATOR:
                spec.delete(a)
        for t in list(spec.tendons):
            spec.delete(t)
        for e in list(spec.equalities):
            spec.delete(e)
    return spec


def _finish(spec: Any, robot: RobotConfig, with_robot: bool, arm_q: np.ndarray | None, finger: float, gripper_ctrl: float) -> None:
    """Record the initial state as keyframe "initial" (arm, fingers, part poses, controls)."""
    model = spec.compile()
    data = mujoco.MjData(model)
    if with_robot:
        q = home_configuration(robot) if arm_q is None else arm_q
        for i, n in enumerate(ARM_JOINTS):
            data.qpos[model.jnt_qposadr[model.joint(n).id]] = q[i]
        for n in FINGER_JOINTS:
            data.qpos[model.jnt_qposadr[model.joint(n).id]] = finger
        data.ctrl[model.actuator(GRIPPER_ACTUATOR).id] = gripper_ctrl
    key = spec.add_key(name="initial")
    key.qpos = data.qpos.tolist()
    key.qvel = [0.0] * model.nv
    key.ctrl = data.ctrl.tolist()
    if model.nmocap:
        key.mpos = data.mocap_pos.reshape(-1).tolist()
        key.mquat = data.mocap_quat.reshape(-1).tolist()


# --------------------------------------------------------------------------------------------
# layouts
# --------------------------------------------------------------------------------------------


def _sample_positions(
    names: Sequence[str],
    radius: Mapping[str, float],
    rng: np.random.Generator,
    robot: RobotConfig,
    keepouts: Sequence[tuple[float, float, float, float]],
    options: SceneOptions,
    reachable: Any,
    yaw_range: float,
) -> dict[str, tuple[float, float, float]]:
    """Rejection sampling of (x, y, yaw) for ``names`` in the workspace and on the table,
    outside the rectangles ``keepouts`` (x0, x1, y0, y1) and apart from each other."""
    m = robot.active_mount
    t = robot.table
    placed: dict[str, tuple[float, float, float]] = {}
    for n in names:
        r = radius[n] + options.layout_margin
        lo = np.maximum(np.array(m.workspace_min[:2]), [0.0, 0.0]) + radius[n]
        hi = np.minimum(np.array(m.workspace_max[:2]), t.size) - radius[n]
        if np.any(lo >= hi):
            raise ParameterError(f"part {n!r} (footprint radius {radius[n]:.3f} m) does not fit in the workspace")
        for _ in range(options.max_layout_tries):
            xy = rng.uniform(lo, hi)
            yaw = float(rng.uniform(-yaw_range, yaw_range))
            if any(x0 - r < xy[0] < x1 + r and y0 - r < xy[1] < y1 + r for x0, x1, y0, y1 in keepouts):
                continue
            if any(np.hypot(xy[0] - p[0], xy[1] - p[1]) < r + radius[o] for o, p in placed.items()):
                continue
            if not reachable(n, xy):
                continue
            placed[n] = (float(xy[0]), float(xy[1]), yaw)
            break
        else:
            raise ParameterError(f"could not place part {n!r} without overlap in {options.max_layout_tries} tries")
    return placed


def _plate_keepout(T: np.ndarray, size: Sequence[float]) -> tuple[float, float, float, float]:
    corners = G.transform_point(T, [[sx * size[0] / 2, sy * size[1] / 2, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
    return (corners[:, 0].min(), corners[:, 0].max(), corners[:, 1].min(), corners[:, 1].max())


def _home_keepout(robot: RobotConfig, radius: float = 0.06) -> tuple[float, float, float, float]:
    m = robot.active_mount
    c = 0.5 * (np.array(m.workspace_min[:2]) + np.array(m.workspace_max[:2]))
    return (c[0] - radius, c[0] + radius, c[1] - radius, c[1] + radius)


def sample_gearbox_layout(task: GearboxTask, rng: np.random.Generator, robot: RobotConfig | None = None, options: SceneOptions | None = None) -> Layout:
    """A random initial layout of the five parts (shafts: their holders), reachable and
    non-overlapping; drawn only from ``rng``."""
    if not isinstance(rng, np.random.Generator):
        raise ParameterError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    robot = robot or RobotConfig.default()
    options = options or SceneOptions()
    mount = robot.active_mount
    radius = {n: task.footprint_radius(n) for n in task.parts}

    def reachable(n: str, xy: np.ndarray) -> bool:
        layout = Layout({n: (xy[0], xy[1], 0.0)})
        return mount.in_workspace(task.pick_position(n, layout))

    keep = [_plate_keepout(task.base_plate.T_W_plate, task.base_plate.size), _home_keepout(robot)]
    # biggest first: fewer rejections
    order = sorted(task.parts, key=lambda n: -radius[n])
    placed = _sample_positions(order, radius, rng, robot, keep, options, reachable, math.pi)
    return Layout({n: placed[n] for n in task.parts})


def sample_training_layout(task: TrainingTask, rng: np.random.Generator, robot: RobotConfig | None = None, options: SceneOptions | None = None) -> Layout:
    """Random cube positions outside the target area, reachable and non-overlapping."""
    if not isinstance(rng, np.random.Generator):
        raise ParameterError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    robot = robot or RobotConfig.default()
    options = options or SceneOptions()
    ta = task.target_area
    keep = [(ta.centre[0] - ta.size[0] / 2, ta.centre[0] + ta.size[0] / 2, ta.centre[1] - ta.size[1] / 2, ta.centre[1] + ta.size[1] / 2), _home_keepout(robot)]
    radius = {c.name: c.edge / math.sqrt(2) for c in task.cubes}
    placed = _sample_positions(task.parts, radius, rng, robot, keep, options, lambda n, xy: True, math.pi / 4)
    return Layout(placed)


# --------------------------------------------------------------------------------------------
# scenes
# --------------------------------------------------------------------------------------------


def build_arm_scene(robot: RobotConfig | None = None, *, tags: SpecDecoration | None = None) -> Scene:
    """The bare platform: table, wall, arm at home, head, cameras (``tags``: see
    :class:`SpecDecoration`; None adds nothing)."""
    robot = robot or RobotConfig.default()
    spec = _platform(robot, True)
    if tags is not None:
        tags.add_to_spec(spec)
    _finish(spec, robot, True, None, robot.gripper.max_width / 2, robot.gripper.max_width)
    return Scene(spec, None, None, robot, (), True)


def build_gearbox_scene(
    task: GearboxTask | None = None,
    *,
    robot: RobotConfig | None = None,
    rng: np.random.Generator | None = None,
    layout: Layout | None = None,
    options: SceneOptions | None = None,
    with_robot: bool = True,
    tags: SpecDecoration | None = None,
) -> Scene:
    """Gearbox scene: base plate with two seats (static), shaft holders with the shafts standing
    in them, gears lying flat. Layout: ``layout``, else drawn from ``rng``, else the nominal
    one from the task config."""
    task = task or GearboxTask.from_config()
    robot = robot or RobotConfig.default()
    options = options or SceneOptions()
    if layout is None:
        layout = sample_gearbox_layout(task, rng, robot, options) if rng is not None else task.nominal_layout()
    missing = sorted(set(task.parts) - set(layout.placements))
    if missing:
        raise ParameterError(f"layout has no placement for part(s) {missing}")
    spec = _platform(robot, with_robot)
    bp = task.base_plate
    plate = spec.worldbody.add_body(name="base_plate", pos=list(bp.position), quat=G.matrix_to_quat(bp.T_W_plate[:3, :3]).tolist())
    holes = [(s.seat[0], s.seat[1], task.seat_radius(s.name)) for s in task.shafts]
    add_block_with_holes(plate, "base_plate", bp.size, holes, bp.seat_depth, friction=task.friction, rgba=_PART_RGBA["fixture"], options=options,
                         chamfer=bp.seat_chamfer)
    for s in task.shafts:
        _add_holder(spec, f"{s.name}_holder", layout.xy(s.name), s.diameter, task.holders, task.friction, options)
        _add_shaft(spec, s.name, layout.pose(s.name, 0.0), s.diameter, s.length, s.mass, task.friction, options, _PART_RGBA["shaft"])
    for g in task.gears:
        r_out, r_hub, r_bore = g.outer_diameter / 2, g.hub_diameter / 2, task.bore_radius(g.name)
        h = g.total_height
        # inertia of disc + hub as one annulus of the mean radius (a 3D-printed part)
        body = _add_free_part(spec, g.name, layout.pose(g.name, 0.0), g.mass, _cylinder_inertia(g.mass, r_out, r_bore, h), h / 2)
        # the disc lies on the table: fewer, wider boxes (a box-box pair makes up to 4 contacts)
        add_ring(body, f"{g.name}_disc", r_bore, r_out, 0.0, g.thickness, segments=options.gear_disc_segments,
                 friction=task.friction, rgba=_PART_RGBA["gear"], options=options, condim=options.part_condim)
        add_ring(body, f"{g.name}_hub", r_bore, r_hub, g.thickness, g.hub_height, segments=options.ring_segments,
                 friction=task.friction, rgba=_PART_RGBA["gear"], options=options, condim=options.part_condim)
    if tags is not None:  # optional visual cards (SpecDecoration); off by default
        tags.add_to_spec(spec)
    _finish(spec, robot, with_robot, None, robot.gripper.max_width / 2, robot.gripper.max_width)
    return Scene(spec, task, layout, robot, task.parts, with_robot)


def build_insertion_scene(
    task: InsertionTask | None = None,
    *,
    robot: RobotConfig | None = None,
    peg: str | None = None,
    options: SceneOptions | None = None,
    with_robot: bool = True,
    peg_driver: bool = False,
    driver_tilt: float = 0.0,
    tags: SpecDecoration | None = None,
) -> Scene:
    """Insertion scene: the receptacle (static) with three blind holes, the active peg grasped
    in the gripper at the task's start pose (thesis 5.1.3), the other pegs in their rack.

    ``peg_driver=True`` (needs ``with_robot=False``) instead carries the active peg on the
    carriage of three stiff position servos (rigid orientation, tilted by ``driver_tilt`` [rad]
    about {W} x; see :func:`_attach_peg_driver`) — the kinematic driver of the peg-physics
    tests. Command it with ``data.ctrl`` of actuators ``peg_driver_x/y/z`` (displacement [m]);
    ``data.mocap_pos`` places the whole driver (only while the peg is free).
    """
    task = task or InsertionTask.from_config()
    robot = robot or RobotConfig.default()
    options = options or SceneOptions()
    active = peg or task.active_peg
    task.peg(active)  # raises for an unknown name
    if peg_driver and with_robot:
        raise ParameterError("peg_driver=True drives the peg instead of the gripper: use with_robot=False")
    spec = _platform(robot, with_robot)
    rc = task.receptacle
    body = spec.worldbody.add_body(name="receptacle", pos=list(rc.position), quat=G.matrix_to_quat(rc.T_W_receptacle[:3, :3]).tolist())
    holes = [(p.hole[0], p.hole[1], task.hole_radius(p.name)) for p in task.pegs]
    add_block_with_holes(body, "receptacle", rc.size, holes, rc.hole_depth, friction=task.friction, rgba=_PART_RGBA["fixture"], options=options,
                         chamfer=rc.chamfer, segments=options.receptacle_segments, rim_bits=options.peg_collision == "capsule_foot",
                         rim_segments=options.receptacle_rim_segments)
    arm_q = None
    finger = robot.gripper.max_width / 2
    ctrl = robot.gripper.max_width
    for p in task.pegs:
        if p.name == active and peg_driver:
            continue
        if p.name == active:
            T_tcp = task.start_tcp_pose(p.name)
            T_peg = G.transform(G.rpy_to_matrix([0, 0, rc.yaw]), T_tcp[:3, 3] - [0.0, 0.0, task.grasp_height(p.name)])
            _add_peg(spec, p.name, T_peg, p.diameter, p.length, p.mass, task.friction, options)
            if with_robot:
                arm = make_arm("pinocchio", robot)
                seed = home_configuration(robot)
                r = solve_top_down_ik(arm, T_tcp[:3, 3], seed, yaw=rc.yaw, q_posture=seed, max_iterations=500)
                if not r.converged:
                    raise ParameterError(f"insertion start pose of {p.name!r} is not reachable")
                arm_q = r.q
                finger = p.diameter / 2  # pads touching the peg
                ctrl = 0.0  # squeeze (force-limited)
        else:
            _add_holder(spec, f"{p.name}_rack", p.rack, p.diameter, task.rack, task.friction, options)
            _add_peg(spec, p.name, G.transform(None, [p.rack[0], p.rack[1], 0.0]), p.diameter, p.length, p.mass, task.friction, options)
    if peg_driver:
        _attach_peg_driver(spec, task, active, options, driver_tilt)
    if tags is not None:  # optional visual cards (SpecDecoration); off by default
        tags.add_to_spec(spec)
    _finish(spec, robot, with_robot, arm_q, finger, ctrl)
    return Scene(spec, task, None, robot, task.parts, with_robot)


def _attach_peg_driver(spec: Any, task: InsertionTask, name: str, options: SceneOptions, tilt: float) -> None:
    """The stiff kinematic driver: a carriage of ``driver_mass`` (the hand's effective mass) on
    three world-aligned slide joints, each a position servo of stiffness ``driver_stiffness``
    [N/m], critically damped (actuators ``peg_driver_x/y/z``; ctrl = displacement [m] from the
    start). The peg is fixed rigidly in the carriage, tilted by ``tilt`` [rad] about {W} x, so
    its orientation cannot yield. Gravity on carriage and peg is compensated (``gravcomp``).
    Contacts that stop the peg stretch the servo springs: a jam shows as a rising force."""
    rc = task.receptacle
    p = task.peg(name)
    T_peg = G.transform(G.rpy_to_matrix([0, 0, rc.yaw]), task.start_tcp_pose(name)[:3, 3] - [0.0, 0.0, task.grasp_height(name)])
    base = spec.worldbody.add_body(name=PEG_DRIVER, mocap=True, pos=T_peg[:3, 3].tolist())
    carriage = base.add_body(name=f"{PEG_DRIVER}_carriage")
    carriage.mass = options.driver_mass
    carriage.inertia = [1e-2, 1e-2, 1e-2]
    carriage.explicitinertial = True
    carriage.gravcomp = 1.0
    K = options.driver_stiffness
    D = 2.0 * math.sqrt(K * (options.driver_mass + p.mass))  # critical damping [N s/m]
    for axis, label in zip(np.eye(3), "xyz"):
        carriage.add_joint(name=f"{PEG_DRIVER}_{label}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=axis.tolist())
        a = spec.add_actuator(name=f"{PEG_DRIVER}_{label}", target=f"{PEG_DRIVER}_{label}")
        a.trntype = mujoco.mjtTrn.mjTRN_JOINT
        a.set_to_position(kp=K, kv=D)
    r = p.diameter / 2
    R = G.rpy_to_matrix([tilt, 0.0, 0.0]) @ T_peg[:3, :3]
    body = carriage.add_body(name=name, quat=G.matrix_to_quat(R).tolist())
    body.mass = p.mass
    body.ipos = [0.0, 0.0, p.length / 2]
    body.inertia = _cylinder_inertia(p.mass, r, 0.0, p.length)
    body.explicitinertial = True
    body.gravcomp = 1.0
    _add_peg_geoms(body, name, r, p.length, task.friction, options, _PART_RGBA["peg"])


def build_training_scene(
    task: TrainingTask | None = None,
    *,
    robot: RobotConfig | None = None,
    rng: np.random.Generator | None = None,
    layout: Layout | None = None,
    options: SceneOptions | None = None,
    with_robot: bool = True,
    tags: SpecDecoration | None = None,
) -> Scene:
    """Training scene: coloured cubes and the black target area (a thin visual patch)."""
    task = task or TrainingTask.from_config()
    robot = robot or RobotConfig.default()
    options = options or SceneOptions()
    if layout is None:
        layout = sample_training_layout(task, rng, robot, options) if rng is not None else task.nominal_layout()
    spec = _platform(robot, with_robot)
    ta = task.target_area
    g = spec.worldbody.add_geom(name="target_area", type=mujoco.mjtGeom.mjGEOM_BOX, size=[ta.size[0] / 2, ta.size[1] / 2, 0.0005], pos=[ta.centre[0], ta.centre[1], 0.0005])
    g.contype, g.conaffinity, g.rgba = 0, 0, list(ta.rgba)
    for c in task.cubes:
        e = c.edge
        body = _add_free_part(spec, c.name, layout.pose(c.name, 0.0), c.mass, [c.mass * e * e / 6] * 3, e / 2)
        g = body.add_geom(name=f"{c.name}_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[e / 2] * 3, pos=[0, 0, e / 2])
        _env_geom(g, task.friction, c.rgba, options, options.part_condim)
    if tags is not None:  # optional visual cards (SpecDecoration); off by default
        tags.add_to_spec(spec)
    _finish(spec, robot, with_robot, None, robot.gripper.max_width / 2, robot.gripper.max_width)
    return Scene(spec, task, layout, robot, task.parts, with_robot)
