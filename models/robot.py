"""The Franka Emika Panda of the avatar platform (thesis 3.3–3.4) in three engines.

One URDF — example-robot-data's ``panda.urdf``, read from the installed package, meshes
resolved locally — becomes

- a Pinocchio model (:class:`PinocchioArm`),
- a Drake ``MultibodyPlant`` with the base welded (:class:`DrakeArm`, for checks),
- a MuJoCo model built programmatically with ``mujoco.MjSpec`` (:func:`add_panda`,
  :func:`build_platform_spec`, :class:`MujocoArm`): torque motors limited to
  87/87/87/87/12/12/12 N m, joint position limits, hand and two fingers coupled like the URDF
  ``mimic`` and driven by one width servo with a squeeze-force limit, the pan-tilt head with
  its camera and microphone site, the wall, the table and the perception camera.

The end-effector frame is called :data:`EE_FRAME` (``"panda_hand_tcp"``) in all three: a
Pinocchio frame, a Drake body frame and a MuJoCo site.

**The engine-agnostic interface** (:class:`ArmModel`): for arm joint positions ``q`` (7,) [rad]
and velocities ``qd`` (7,) [rad/s], :meth:`ArmModel.terms` returns the TCP pose ``T_W_ee``
(4x4 in {W}), the 6x7 Jacobian — **world-aligned, linear rows first**: ``[v; w] = J qd`` with
``v`` the velocity of the TCP origin and ``w`` the angular velocity, both in {W} axes — the
7x7 mass matrix, the gravity torques ``g(q)`` and the Coriolis/centrifugal torques
``c(q, qd) = C(q, qd) qd`` (equation of motion ``M qdd + c + g = tau``). Finger positions
(each finger's slide [m]) enter the arm terms through the finger masses; they are an argument
with a configured default, the same in every engine.

Deliberate differences between the engines (everything else agrees to 1e-8, see
``tests/models/test_robot_engines.py``):

- MuJoCo simulates rotor inertia (``armature``) and viscous joint damping from
  ``[mujoco]`` in configs/robot.toml. Armature changes ``M``; the Pinocchio and Drake engines
  are given the same armature (``model.armature``; Drake rotor inertia), so all three still
  agree. Damping is a passive force outside ``M, c, g``. The comparison is run with both zeroed
  and with the configured armature.
- The second finger follows the first through a MuJoCo joint equality (the URDF ``mimic``);
  Pinocchio and Drake treat it as an independent joint and the interface sets both equal.
- Joint velocity limits are model data (:attr:`PandaLimits.velocity`, also stored in the
  MuJoCo model as numeric ``panda_velocity_limits``); MuJoCo has no velocity limit, so
  controllers clip.
- MuJoCo cannot read the URDF's ``.dae`` visuals: the collision ``.stl`` meshes serve as
  visuals. Robot geoms collide with the environment but not with each other (contype 2,
  conaffinity 1; environment geoms use contype 1, conaffinity 3).

Which engine is faster: ``benchmarks/scene_step.py`` (figures ``dyn_mujoco_us``,
``dyn_pinocchio_us``, ``dyn_drake_us``). On the 2-core development machine one full
``terms(q, qd)`` call takes ~22 us with Pinocchio, ~29 us with MuJoCo and ~75-140 us with Drake,
so Pinocchio is the default engine for the 1 kHz controller; both fit the 1 ms budget.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.metadata
import math
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np

from . import geometry as G
from .config import ConfigError, ParameterError, build, load_toml, require_finite, require_positive, require_range

__all__ = [
    "EE_FRAME",
    "ARM_JOINTS",
    "FINGERTIP_BELOW_TCP",
    "FINGER_JOINTS",
    "panda_urdf_path",
    "HeadConfig",
    "MountConfig",
    "TableConfig",
    "GripperConfig",
    "MujocoSimConfig",
    "CameraConfig",
    "RobotConfig",
    "PandaLimits",
    "ArmTerms",
    "ArmModel",
    "PinocchioArm",
    "MujocoArm",
    "DrakeArm",
    "make_arm",
    "add_panda",
    "add_head",
    "add_table_and_mount",
    "add_perception_camera",
    "build_platform_spec",
    "solve_ik",
    "solve_top_down_ik",
    "IkResult",
    "top_down_rotation",
    "ROBOT_CONTYPE",
    "ROBOT_CONAFFINITY",
    "ENV_CONTYPE",
    "ENV_CONAFFINITY",
]

#: The end-effector (tool centre point) frame, same name in Pinocchio, Drake and MuJoCo.
EE_FRAME = "panda_hand_tcp"
ARM_JOINTS: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS: tuple[str, ...] = ("panda_finger_joint1", "panda_finger_joint2")
#: Name of the MuJoCo tendon (sum of both finger slides = opening width) and its actuator.
GRIPPER_TENDON = "gripper_width"
GRIPPER_ACTUATOR = "gripper"
#: How far the finger pads reach below the TCP [m]: pad box centre 0.0584 + 0.04525 and half
#: height 0.00925 below the hand, TCP at 0.1034 (panda.urdf). Grasp heights keep pads clear
#: of what lies under the grasped feature.
FINGERTIP_BELOW_TCP = 0.0584 + 0.04525 + 0.00925 - 0.1034
HEAD_JOINTS: tuple[str, ...] = ("head_pan", "head_tilt")
HEAD_CAMERA = "head_camera"
HEAD_MICROPHONE = "head_microphone"
PERCEPTION_CAMERA = "perception_camera"

# Collision bit masks: robot geoms never collide with each other (the real arm's firmware
# guards self-collision), but with everything in the environment.
ROBOT_CONTYPE, ROBOT_CONAFFINITY = 2, 1
ENV_CONTYPE, ENV_CONAFFINITY = 1, 3

_PACKAGE = "example-robot-data"


@functools.cache
def _erd_share() -> Path:
    """``.../share/example-robot-data`` of the installed example-robot-data package."""
    try:
        dist = importlib.metadata.distribution(_PACKAGE)
    except importlib.metadata.PackageNotFoundError as exc:  # pragma: no cover - core dependency
        raise ConfigError("the example-robot-data package is not installed (pip install example-robot-data)") from exc
    root = Path(str(dist.locate_file("cmeel.prefix/share/example-robot-data")))
    if not (root / "robots/panda_description/urdf/panda.urdf").is_file():  # pragma: no cover
        raise ConfigError(f"panda.urdf not found under {root}")
    return root


def panda_urdf_path() -> Path:
    """Path of example-robot-data's ``panda.urdf`` on disk."""
    return _erd_share() / "robots/panda_description/urdf/panda.urdf"


def _resolve_package_uri(uri: str) -> Path:
    """``package://example-robot-data/...`` -> local file (never the network)."""
    prefix = f"package://{_PACKAGE}/"
    if not uri.startswith(prefix):
        raise ConfigError(f"unsupported mesh URI {uri!r}: only {prefix}... is resolved")
    path = _erd_share() / uri[len(prefix):]
    if not path.is_file():
        raise ConfigError(f"mesh {uri!r} not found at {path}")
    return path


# --------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------


def _vec(field: str, value: Sequence[float], n: int) -> np.ndarray:
    a = np.array([require_finite(f"{field}[{i}]", v) for i, v in enumerate(value)], dtype=float)
    if a.shape != (n,):
        raise ParameterError(f"{field} must have {n} entries, got {a.size}")
    return a


@dataclasses.dataclass(frozen=True)
class HeadConfig:
    """Pan-tilt head (3.3.3): pan about {W} z (positive = left), tilt about the pan link's -y
    (positive = look up, the sign plant/head.py uses for the HMD pitch)."""

    pan_xyz: tuple[float, float, float] = (-0.30, 0.56, 0.82)  # [m] in {W}
    tilt_offset: tuple[float, float, float] = (0.0, 0.0, 0.06)  # [m] in the pan link
    pan_range: tuple[float, float] = (-1.57, 1.57)  # [rad]
    tilt_range: tuple[float, float] = (-1.2, 0.5)  # [rad]
    torque_limits: tuple[float, float] = (4.0, 4.0)  # [N m]
    link_masses: tuple[float, float] = (0.4, 0.6)  # [kg]
    camera_xyz: tuple[float, float, float] = (0.06, 0.0, 0.03)  # [m] in the tilt link
    microphone_xyz: tuple[float, float, float] = (0.04, 0.0, 0.06)  # [m] in the tilt link
    camera_fovy_deg: float = 70.0
    armature: float = 0.01  # [kg m^2]
    damping: float = 0.05  # [N m s/rad]

    def __post_init__(self) -> None:
        for name in ("pan_xyz", "tilt_offset", "camera_xyz", "microphone_xyz"):
            _vec(f"head.{name}", getattr(self, name), 3)
        for name in ("pan_range", "tilt_range"):
            lo, hi = _vec(f"head.{name}", getattr(self, name), 2)
            if not lo < hi:
                raise ParameterError(f"head.{name} = {getattr(self, name)} must have lower < upper")
        for i, v in enumerate(self.torque_limits):
            require_positive(f"head.torque_limits[{i}]", v)
        for i, v in enumerate(self.link_masses):
            require_positive(f"head.link_masses[{i}]", v)
        require_range("head.camera_fovy_deg", self.camera_fovy_deg, 1.0, 179.0)
        require_range("head.armature", self.armature, 0.0, math.inf)
        require_range("head.damping", self.damping, 0.0, math.inf)


@dataclasses.dataclass(frozen=True)
class MountConfig:
    """Where the arm is: T_WB, the wall, the head, the nominal posture and the workspace."""

    base_xyz: tuple[float, float, float]
    base_rpy: tuple[float, float, float]
    nominal_posture: tuple[float, ...]
    workspace_min: tuple[float, float, float]
    workspace_max: tuple[float, float, float]
    wall: bool = False
    wall_x: float = -0.40
    head: HeadConfig | None = None

    def __post_init__(self) -> None:
        _vec("base_xyz", self.base_xyz, 3)
        _vec("base_rpy", self.base_rpy, 3)
        q0 = _vec("nominal_posture", self.nominal_posture, 7)
        lo, hi = PandaLimits.from_urdf().position
        for i in range(7):
            if not lo[i] <= q0[i] <= hi[i]:
                raise ParameterError(
                    f"nominal_posture[{i}] = {q0[i]} is outside the joint range [{lo[i]}, {hi[i]}]"
                )
        a = _vec("workspace_min", self.workspace_min, 3)
        b = _vec("workspace_max", self.workspace_max, 3)
        for i, axis in enumerate("xyz"):
            if not a[i] < b[i]:
                raise ParameterError(f"workspace_min.{axis} = {a[i]} must be < workspace_max.{axis} = {b[i]}")
        require_finite("wall_x", self.wall_x)

    @property
    def T_WB(self) -> np.ndarray:
        """Robot base {B} in the world {W} (4x4)."""
        return G.transform(G.rpy_to_matrix(self.base_rpy), self.base_xyz)

    def in_workspace(self, p: np.ndarray, margin: float = 0.0) -> bool:
        """Whether a point in {W} lies in the reachable workspace box (shrunk by ``margin``)."""
        p = np.asarray(p, dtype=float)
        return bool(np.all(p >= np.asarray(self.workspace_min) + margin) and np.all(p <= np.asarray(self.workspace_max) - margin))


@dataclasses.dataclass(frozen=True)
class TableConfig:
    """The table whose top corner defines {W} (3.4.2)."""

    size: tuple[float, float] = (0.80, 1.10)  # [m] along +x, +y of {W}
    thickness: float = 0.04  # [m]
    friction: float = 0.8  # [-]

    def __post_init__(self) -> None:
        for i, v in enumerate(self.size):
            require_positive(f"table.size[{i}]", v)
        require_positive("table.thickness", self.thickness)
        require_positive("table.friction", self.friction)


@dataclasses.dataclass(frozen=True)
class GripperConfig:
    """Franka Hand: one width servo on both fingers with a force limit."""

    force_limit: float = 70.0  # [N] squeeze force of each finger
    position_gain: float = 4000.0  # [N/m]
    max_width: float = 0.08  # [m]
    finger_friction: tuple[float, float, float] = (1.5, 0.02, 0.0002)
    finger_condim: int = 6
    finger_damping: float = 600.0  # [N s/m]: closing speed <= force_limit / damping
    finger_armature: float = 0.1  # [kg] reflected inertia of the hand's finger drive
    finger_solimp: tuple[float, float, float] = (0.95, 0.99, 0.001)  # stiff pads (MuJoCo solimp)
    # MuJoCo solref of the pads (time constant [s], damping ratio [-]). The pads have contact
    # priority, so their solref -- not the part's -- sets the grasp contacts; MuJoCo's default
    # (0.02 s) lets a squeezed peg sink ~0.8 mm into each pad and creep (rotate, slide) with every
    # impact. 2 ms = twice the 1 ms step, MuJoCo's stiffest stable value (and the parts' own).
    finger_solref: tuple[float, float] = (0.002, 1.0)

    def __post_init__(self) -> None:
        require_positive("gripper.force_limit", self.force_limit)
        require_positive("gripper.position_gain", self.position_gain)
        require_range("gripper.max_width", self.max_width, 0.0, 0.08, lo_open=True)
        for i, v in enumerate(self.finger_friction):
            require_range(f"gripper.finger_friction[{i}]", v, 0.0, math.inf)
        if self.finger_condim not in (1, 3, 4, 6):
            raise ParameterError(f"gripper.finger_condim = {self.finger_condim} must be one of (1, 3, 4, 6)")
        require_range("gripper.finger_damping", self.finger_damping, 0.0, math.inf)
        require_range("gripper.finger_armature", self.finger_armature, 0.0, math.inf)
        d0, d1, w = self.finger_solimp
        if not (0.0 < d0 <= d1 < 1.0 and w > 0.0):
            raise ParameterError(f"gripper.finger_solimp = {self.finger_solimp} needs 0 < dmin <= dmax < 1 and width > 0")
        if len(self.finger_solref) != 2:
            raise ParameterError(f"gripper.finger_solref = {self.finger_solref} needs (time constant [s], damping ratio)")
        require_range("gripper.finger_solref[0]", self.finger_solref[0], 0.0, 1.0, lo_open=True)
        require_positive("gripper.finger_solref[1]", self.finger_solref[1])


@dataclasses.dataclass(frozen=True)
class MujocoSimConfig:
    """Simulation-only terms of the MuJoCo model."""

    timestep: float = 0.001  # [s]
    armature: tuple[float, ...] = (0.1,) * 7  # [kg m^2]
    damping: tuple[float, ...] = (1.0,) * 7  # [N m s/rad]
    impratio: float = 10.0

    def __post_init__(self) -> None:
        require_range("mujoco.timestep", self.timestep, 1e-5, 0.01)
        for name in ("armature", "damping"):
            v = _vec(f"mujoco.{name}", getattr(self, name), 7)
            if (v < 0).any():
                raise ParameterError(f"mujoco.{name} must be >= 0, got {list(v)}")
        require_range("mujoco.impratio", self.impratio, 1.0, 1e3)


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """A pinhole camera: pose of the optical frame (OpenCV: z forward, y down) in {W}."""

    xyz: tuple[float, float, float] = (0.40, 0.45, 1.10)
    rpy: tuple[float, float, float] = (math.pi, 0.0, -math.pi / 2)
    width: int = 1280
    height: int = 720
    fovy_deg: float = 42.0
    frame_rate: float = 15.0  # [Hz]

    def __post_init__(self) -> None:
        _vec("perception_camera.xyz", self.xyz, 3)
        _vec("perception_camera.rpy", self.rpy, 3)
        if self.width <= 0 or self.height <= 0:
            raise ParameterError(f"perception_camera.width/height must be > 0, got {self.width}x{self.height}")
        require_range("perception_camera.fovy_deg", self.fovy_deg, 1.0, 179.0)
        require_positive("perception_camera.frame_rate", self.frame_rate)

    @property
    def T_WC(self) -> np.ndarray:
        """Optical frame in {W} (OpenCV convention), 4x4."""
        return G.transform(G.rpy_to_matrix(self.rpy), self.xyz)

    @property
    def intrinsics(self) -> np.ndarray:
        """3x3 pinhole matrix K [px] (square pixels, principal point at the centre)."""
        f = 0.5 * self.height / math.tan(math.radians(self.fovy_deg) / 2)
        return np.array([[f, 0.0, self.width / 2], [0.0, f, self.height / 2], [0.0, 0.0, 1.0]])


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    """Everything in configs/robot.toml."""

    mounts: Mapping[str, MountConfig]
    mount: str = "wall"
    torque_limits: tuple[float, ...] = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
    table: TableConfig = TableConfig()
    gripper: GripperConfig = GripperConfig()
    mujoco: MujocoSimConfig = MujocoSimConfig()
    perception_camera: CameraConfig = CameraConfig()

    def __post_init__(self) -> None:
        if self.mount not in self.mounts:
            raise ParameterError(f"mount = {self.mount!r} is not one of the configured mounts {sorted(self.mounts)}")
        t = _vec("torque_limits", self.torque_limits, 7)
        if (t <= 0).any():
            raise ParameterError(f"torque_limits must be > 0, got {list(t)}")

    @classmethod
    def load(cls, source: str | Path = "robot", mount: str | None = None) -> RobotConfig:
        """Read configs/robot.toml (or a path); ``mount`` overrides the selected mount."""
        data = dict(load_toml(source))
        data.pop("perception", None)  # read by teleonudge.plant.perception.PerceptionConfig
        if mount is not None:
            data["mount"] = mount
        return build(cls, data, str(source))

    @classmethod
    @functools.cache
    def default(cls, mount: str | None = None) -> RobotConfig:
        return cls.load("robot", mount)

    @property
    def active_mount(self) -> MountConfig:
        return self.mounts[self.mount]

    def with_mount(self, mount: str) -> RobotConfig:
        return dataclasses.replace(self, mount=mount)


@dataclasses.dataclass(frozen=True)
class PandaLimits:
    """Joint limits of the arm from the URDF: position [rad], velocity [rad/s], effort [N m]."""

    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray
    finger_upper: float  # [m] each finger slide
    finger_velocity: float  # [m/s]

    @property
    def position(self) -> tuple[np.ndarray, np.ndarray]:
        return self.lower, self.upper

    @classmethod
    @functools.cache
    def from_urdf(cls) -> PandaLimits:
        urdf = _parse_urdf(panda_urdf_path())
        js = {j.name: j for j in urdf.joints}
        arm = [js[n] for n in ARM_JOINTS]
        f = js[FINGER_JOINTS[0]]
        out = cls(
            lower=np.array([j.lower for j in arm]),
            upper=np.array([j.upper for j in arm]),
            velocity=np.array([j.velocity for j in arm]),
            effort=np.array([j.effort for j in arm]),
            finger_upper=f.upper,
            finger_velocity=f.velocity,
        )
        for a in (out.lower, out.upper, out.velocity, out.effort):
            a.setflags(write=False)
        return out


# --------------------------------------------------------------------------------------------
# a small URDF reader (for the MjSpec build; Pinocchio and Drake parse the file themselves)
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Geom:
    kind: str  # "mesh" | "box"
    T: np.ndarray  # in the link frame
    mesh: Path | None = None
    size: tuple[float, ...] = ()


@dataclasses.dataclass(frozen=True)
class _Link:
    name: str
    mass: float
    com: np.ndarray
    inertia: np.ndarray  # 3x3 about the COM in the inertial frame
    inertial_R: np.ndarray
    collisions: tuple[_Geom, ...]


@dataclasses.dataclass(frozen=True)
class _Joint:
    name: str
    kind: str
    parent: str
    child: str
    T: np.ndarray
    axis: np.ndarray
    lower: float = 0.0
    upper: float = 0.0
    effort: float = 0.0
    velocity: float = 0.0
    damping: float = 0.0
    mimic: str | None = None


@dataclasses.dataclass(frozen=True)
class _Urdf:
    links: Mapping[str, _Link]
    joints: tuple[_Joint, ...]


def _floats(text: str | None, default: Sequence[float]) -> np.ndarray:
    return np.array([float(x) for x in text.split()]) if text else np.array(default, dtype=float)


def _origin(el: ET.Element | None) -> np.ndarray:
    if el is None:
        return np.eye(4)
    return G.transform(G.rpy_to_matrix(_floats(el.get("rpy"), (0, 0, 0))), _floats(el.get("xyz"), (0, 0, 0)))


@functools.cache
def _parse_urdf(path: Path) -> _Urdf:
    root = ET.parse(path).getroot()
    links: dict[str, _Link] = {}
    for el in root.findall("link"):
        inertial = el.find("inertial")
        mass, com, I, R = 0.0, np.zeros(3), np.zeros((3, 3)), np.eye(3)
        if inertial is not None:
            mass = float(inertial.find("mass").get("value"))  # type: ignore[union-attr]
            T = _origin(inertial.find("origin"))
            com, R = T[:3, 3], T[:3, :3]
            i = inertial.find("inertia").attrib  # type: ignore[union-attr]
            ixx, iyy, izz = float(i["ixx"]), float(i["iyy"]), float(i["izz"])
            ixy, ixz, iyz = float(i["ixy"]), float(i["ixz"]), float(i["iyz"])
            I = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
        geoms = []
        for c in el.findall("collision"):
            T = _origin(c.find("origin"))
            g = c.find("geometry")
            mesh, box = g.find("mesh"), g.find("box")  # type: ignore[union-attr]
            if mesh is not None:
                geoms.append(_Geom("mesh", T, mesh=_resolve_package_uri(mesh.get("filename", ""))))
            elif box is not None:
                geoms.append(_Geom("box", T, size=tuple(_floats(box.get("size"), (0, 0, 0)))))
        links[el.get("name", "")] = _Link(el.get("name", ""), mass, com, I, R, tuple(geoms))
    joints = []
    for el in root.findall("joint"):
        lim = el.find("limit")
        dyn = el.find("dynamics")
        mim = el.find("mimic")
        joints.append(
            _Joint(
                name=el.get("name", ""),
                kind=el.get("type", "fixed"),
                parent=el.find("parent").get("link"),  # type: ignore[union-attr]
                child=el.find("child").get("link"),  # type: ignore[union-attr]
                T=_origin(el.find("origin")),
                axis=_floats(el.find("axis").get("xyz") if el.find("axis") is not None else None, (1, 0, 0)),
                lower=float(lim.get("lower", 0)) if lim is not None else 0.0,
                upper=float(lim.get("upper", 0)) if lim is not None else 0.0,
                effort=float(lim.get("effort", 0)) if lim is not None else 0.0,
                velocity=float(lim.get("velocity", 0)) if lim is not None else 0.0,
                damping=float(dyn.get("damping", 0)) if dyn is not None else 0.0,
                mimic=mim.get("joint") if mim is not None else None,
            )
        )
    return _Urdf(links, tuple(joints))


# --------------------------------------------------------------------------------------------
# MuJoCo model with MjSpec
# --------------------------------------------------------------------------------------------


def _pos_quat(T: np.ndarray) -> tuple[list[float], list[float]]:
    return T[:3, 3].tolist(), G.matrix_to_quat(T[:3, :3]).tolist()


def add_panda(
    spec: Any,
    config: RobotConfig,
    *,
    parent: Any | None = None,
    T_parent_base: np.ndarray | None = None,
    armature: Sequence[float] | None = None,
    damping: Sequence[float] | None = None,
    actuators: bool = True,
    geoms: bool = True,
) -> Any:
    """Add the Panda (arm, hand, fingers) from the URDF to an ``mujoco.MjSpec``.

    The base ``panda_link0`` is a joint-less body (welded) under ``parent`` (default the world
    body) at ``T_parent_base`` (default the mount's T_WB). ``armature`` / ``damping`` override
    the ``[mujoco]`` values (the cross-engine tests pass zeros). ``geoms=False`` leaves out the
    collision/visual geometry (dynamics-only model; inertias are explicit). Returns the base.
    """
    import mujoco

    urdf = _parse_urdf(panda_urdf_path())
    limits = PandaLimits.from_urdf()
    arm_armature = _vec("armature", config.mujoco.armature if armature is None else armature, 7)
    arm_damping = _vec("damping", config.mujoco.damping if damping is None else damping, 7)
    parent = spec.worldbody if parent is None else parent
    T0 = config.active_mount.T_WB if T_parent_base is None else np.asarray(T_parent_base, dtype=float)
    children: dict[str, list[_Joint]] = {}
    for j in urdf.joints:
        children.setdefault(j.parent, []).append(j)

    spec.compiler.degree = False  # joint ranges in radians (MjSpec's default is degrees)
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    spec.compiler.balanceinertia = False
    spec.compiler.boundmass = 0.0
    spec.compiler.boundinertia = 0.0

    def add_geoms(body: Any, link: _Link) -> None:
        if not geoms:
            return
        finger = "finger" in link.name
        for k, g in enumerate(link.collisions):
            pos, quat = _pos_quat(g.T)
            geom = body.add_geom(name=f"{link.name}_collision{k}", pos=pos, quat=quat)
            geom.contype, geom.conaffinity = ROBOT_CONTYPE, ROBOT_CONAFFINITY
            geom.rgba = [0.95, 0.95, 0.95, 1.0] if not finger else [0.2, 0.2, 0.2, 1.0]
            if g.kind == "mesh":
                mesh_name = f"{link.name}_mesh"
                if spec.mesh(mesh_name) is None:
                    spec.add_mesh(name=mesh_name, file=str(g.mesh))
                geom.type = mujoco.mjtGeom.mjGEOM_MESH
                geom.meshname = mesh_name
            else:
                geom.type = mujoco.mjtGeom.mjGEOM_BOX
                geom.size = [0.5 * s for s in g.size]
            if finger:
                geom.friction = list(config.gripper.finger_friction)
                geom.condim = config.gripper.finger_condim
                geom.priority = 1  # finger friction wins over the part's
                geom.solimp = [*config.gripper.finger_solimp, 0.5, 2.0]
                geom.solref = list(config.gripper.finger_solref)

    def set_inertia(body: Any, link: _Link, T_body_link: np.ndarray) -> None:
        # inertia in the body frame at the COM: R I R^T with R = R_body_link R_link_inertial
        R = T_body_link[:3, :3] @ link.inertial_R
        I = R @ link.inertia @ R.T
        body.mass = link.mass
        body.ipos = (T_body_link[:3, :3] @ link.com + T_body_link[:3, 3]).tolist()
        body.iquat = [1.0, 0.0, 0.0, 0.0]
        body.fullinertia = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
        body.explicitinertial = True

    def build(link_name: str, body: Any, T_body_link: np.ndarray) -> None:
        """Add the subtree of ``link_name``; the link's frame is ``T_body_link`` in ``body``."""
        for j in children.get(link_name, []):
            child = urdf.links[j.child]
            T = T_body_link @ j.T
            if j.kind == "fixed":
                if child.mass <= 0.0:
                    # massless link: a site (the TCP, link8), its children fold into this body
                    pos, quat = _pos_quat(T)
                    body.add_site(name=child.name, pos=pos, quat=quat, size=[0.005, 0.005, 0.005])
                    build(child.name, body, T)
                    continue
                pos, quat = _pos_quat(T)
                b = body.add_body(name=child.name, pos=pos, quat=quat)
                set_inertia(b, child, np.eye(4))
                add_geoms(b, child)
                build(child.name, b, np.eye(4))
                continue
            pos, quat = _pos_quat(T)
            b = body.add_body(name=child.name, pos=pos, quat=quat)
            set_inertia(b, child, np.eye(4))
            add_geoms(b, child)
            jt = b.add_joint(name=j.name, axis=j.axis.tolist(), range=[j.lower, j.upper])
            jt.limited = mujoco.mjtLimited.mjLIMITED_TRUE
            if j.kind == "revolute":
                jt.type = mujoco.mjtJoint.mjJNT_HINGE
                i = ARM_JOINTS.index(j.name)
                jt.armature = float(arm_armature[i])
                jt.damping = [float(arm_damping[i]), 0.0, 0.0]
            elif j.kind == "prismatic":
                jt.type = mujoco.mjtJoint.mjJNT_SLIDE
                jt.damping = [config.gripper.finger_damping, 0.0, 0.0]
                jt.armature = config.gripper.finger_armature
            else:  # pragma: no cover - the Panda has none
                raise ConfigError(f"unsupported URDF joint type {j.kind!r} for {j.name}")
            build(child.name, b, np.eye(4))

    root = urdf.links["panda_link0"]
    pos, quat = _pos_quat(T0)
    base = parent.add_body(name="panda_link0", pos=pos, quat=quat)
    set_inertia(base, root, np.eye(4))
    add_geoms(base, root)
    build("panda_link0", base, np.eye(4))

    # fingers: the URDF mimic as a joint equality, one width servo on their sum
    for j in urdf.joints:
        if j.mimic:
            spec.add_equality(
                name=f"{j.name}_mimic",
                type=mujoco.mjtEq.mjEQ_JOINT,
                name1=j.name,
                name2=j.mimic,
                data=[0.0, 1.0, 0.0, 0.0, 0.0] + [0.0] * 7,
                solref=[0.005, 1.0],
            )
    tendon = spec.add_tendon(name=GRIPPER_TENDON)
    for name in FINGER_JOINTS:
        tendon.wrap_joint(name, 1.0)
    if actuators:
        for i, name in enumerate(ARM_JOINTS):
            a = spec.add_actuator(name=f"{name}_motor", target=name)
            a.trntype = mujoco.mjtTrn.mjTRN_JOINT
            a.set_to_motor()
            lim = float(config.torque_limits[i])
            a.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
            a.ctrlrange = [-lim, lim]
            a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
            a.forcerange = [-lim, lim]
        g = spec.add_actuator(name=GRIPPER_ACTUATOR, target=GRIPPER_TENDON)
        g.trntype = mujoco.mjtTrn.mjTRN_TENDON
        g.set_to_position(kp=config.gripper.position_gain, kv=0.0)
        g.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        g.ctrlrange = [0.0, config.gripper.max_width]
        g.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        g.forcerange = [-config.gripper.force_limit, config.gripper.force_limit]
    lim = PandaLimits.from_urdf()
    spec.add_numeric(name="panda_velocity_limits", data=lim.velocity.tolist())
    spec.add_numeric(name="panda_torque_limits", data=list(config.torque_limits))
    return base


def add_head(spec: Any, head: HeadConfig) -> Any:
    """Add the 2-DoF pan-tilt head (3.3.3) with its camera and microphone on the tilt link.

    The head camera follows MuJoCo's convention (looks along its -z, y up) and is aimed along
    the tilt link's +x; the microphone is a site. Returns the tilt body.
    """
    import mujoco

    pan = spec.worldbody.add_body(name="head_pan_link", pos=list(head.pan_xyz))
    pan.mass = head.link_masses[0]
    pan.fullinertia = [2e-3, 2e-3, 1e-3, 0, 0, 0]
    pan.explicitinertial = True
    jp = pan.add_joint(name=HEAD_JOINTS[0], type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1], range=list(head.pan_range))
    jp.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    jp.armature, jp.damping = head.armature, [head.damping, 0.0, 0.0]
    g = pan.add_geom(name="head_pan_housing", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.03, 0.025, 0], pos=[0, 0, 0.025])
    g.contype, g.conaffinity, g.rgba = ROBOT_CONTYPE, ROBOT_CONAFFINITY, [0.3, 0.3, 0.35, 1]
    tilt = pan.add_body(name="head_tilt_link", pos=list(head.tilt_offset))
    tilt.mass = head.link_masses[1]
    tilt.fullinertia = [2e-3, 2e-3, 2e-3, 0, 0, 0]
    tilt.explicitinertial = True
    jt = tilt.add_joint(name=HEAD_JOINTS[1], type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, -1, 0], range=list(head.tilt_range))
    jt.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    jt.armature, jt.damping = head.armature, [head.damping, 0.0, 0.0]
    g = tilt.add_geom(name="head_shell", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.05, 0.07, 0.05], pos=[0.02, 0, 0.03])
    g.contype, g.conaffinity, g.rgba = ROBOT_CONTYPE, ROBOT_CONAFFINITY, [0.25, 0.25, 0.3, 1]
    # MuJoCo cameras look along -z with +y up: rotate so that -z = link +x and +y = link +z
    R = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # columns: cam x, y, z in link
    tilt.add_camera(name=HEAD_CAMERA, pos=list(head.camera_xyz), quat=G.matrix_to_quat(R).tolist(), fovy=head.camera_fovy_deg)
    tilt.add_site(name=HEAD_MICROPHONE, pos=list(head.microphone_xyz), size=[0.008, 0, 0])
    for i, name in enumerate(HEAD_JOINTS):
        a = spec.add_actuator(name=f"{name}_motor", target=name)
        a.trntype = mujoco.mjtTrn.mjTRN_JOINT
        a.set_to_motor()
        a.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.ctrlrange = [-head.torque_limits[i], head.torque_limits[i]]
        a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.forcerange = [-head.torque_limits[i], head.torque_limits[i]]
    return tilt


def add_table_and_mount(spec: Any, config: RobotConfig) -> None:
    """Table (top at z = 0 of {W}, spanning +x, +y from its corner), floor, and the wall."""
    import mujoco

    t = config.table
    floor_z = -0.75
    g = spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1], pos=[0.4, 0.5, floor_z])
    g.contype, g.conaffinity, g.rgba = ENV_CONTYPE, ENV_CONAFFINITY, [0.5, 0.5, 0.5, 1]
    g = spec.worldbody.add_geom(
        name="table_top",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[t.size[0] / 2, t.size[1] / 2, t.thickness / 2],
        pos=[t.size[0] / 2, t.size[1] / 2, -t.thickness / 2],
    )
    g.contype, g.conaffinity, g.rgba = ENV_CONTYPE, ENV_CONAFFINITY, [0.75, 0.65, 0.5, 1]
    g.friction = [t.friction, 0.005, 0.0001]
    spec.worldbody.add_site(name="world_frame", pos=[0, 0, 0], size=[0.01, 0, 0])
    m = config.active_mount
    if m.wall:
        g = spec.worldbody.add_geom(
            name="wall",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.01, 0.8, 0.9],
            pos=[m.wall_x - 0.01, t.size[1] / 2, floor_z + 0.9],
        )
        g.contype, g.conaffinity, g.rgba = ENV_CONTYPE, ENV_CONAFFINITY, [0.85, 0.85, 0.88, 1]
    spec.worldbody.add_site(name="robot_base_frame", pos=m.T_WB[:3, 3].tolist(), quat=G.matrix_to_quat(m.T_WB[:3, :3]).tolist(), size=[0.01, 0, 0])


def add_perception_camera(spec: Any, camera: CameraConfig) -> None:
    """The overhead perception camera at T_WC; the OpenCV optical frame of the config is turned
    into MuJoCo's camera frame (looks along -z, y up) by a half turn about x."""
    T = camera.T_WC @ G.transform(G.rpy_to_matrix([math.pi, 0.0, 0.0]))
    pos, quat = _pos_quat(T)
    spec.worldbody.add_camera(name=PERCEPTION_CAMERA, pos=pos, quat=quat, fovy=camera.fovy_deg)
    spec.worldbody.add_site(name="perception_camera_frame", pos=camera.T_WC[:3, 3].tolist(), quat=G.matrix_to_quat(camera.T_WC[:3, :3]).tolist(), size=[0.01, 0, 0])


def build_platform_spec(
    config: RobotConfig | None = None,
    *,
    armature: Sequence[float] | None = None,
    damping: Sequence[float] | None = None,
    environment: bool = True,
) -> Any:
    """An ``MjSpec`` of the whole avatar platform: table ({W}), wall, arm at T_WB, pan-tilt head
    (if the mount has one) and the perception camera. ``environment=False`` gives the bare arm
    without geometry (the dynamics model of :class:`MujocoArm`). Options: ``[mujoco]`` timestep, implicitfast integrator,
    elliptic friction cones."""
    import mujoco

    config = config or RobotConfig.default()
    spec = mujoco.MjSpec()
    spec.modelname = "teleonudge_platform" if environment else "panda"
    spec.option.timestep = config.mujoco.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = config.mujoco.impratio
    spec.visual.global_.offwidth = max(config.perception_camera.width, 640)
    spec.visual.global_.offheight = max(config.perception_camera.height, 480)
    add_panda(spec, config, armature=armature, damping=damping, geoms=environment)
    if environment:
        add_table_and_mount(spec, config)
        if config.active_mount.head is not None:
            add_head(spec, config.active_mount.head)
        add_perception_camera(spec, config.perception_camera)
        spec.worldbody.add_light(name="top_light", pos=[0.4, 0.5, 2.0], dir=[0, 0, -1])
    return spec


# --------------------------------------------------------------------------------------------
# the engine-agnostic interface
# --------------------------------------------------------------------------------------------


class ArmTerms(NamedTuple):
    """Kinematic and dynamic terms at one state (world frame {W}, SI units).

    ``ee_pose`` (4, 4) T_W_ee; ``jacobian`` (6, 7) world-aligned, linear rows first;
    ``mass_matrix`` (7, 7) [kg m^2]; ``gravity`` (7,) g(q) [N m]; ``coriolis`` (7,)
    C(q, qd) qd [N m]. ``M qdd + coriolis + gravity = tau``. Fresh arrays on every call.
    """

    ee_pose: np.ndarray
    jacobian: np.ndarray
    mass_matrix: np.ndarray
    gravity: np.ndarray
    coriolis: np.ndarray


class ArmModel(Protocol):
    """What a controller needs from the robot model, whichever engine computes it."""

    engine: str
    ee_frame: str
    limits: PandaLimits
    T_WB: np.ndarray

    def terms(self, q: np.ndarray, qd: np.ndarray | None = None, finger: float | None = None) -> ArmTerms: ...

    def ee_pose(self, q: np.ndarray, finger: float | None = None) -> np.ndarray: ...

    def jacobian(self, q: np.ndarray, finger: float | None = None) -> np.ndarray: ...


def _arm_vector(x: Any, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != (7,):
        a = a.reshape(-1)
        if a.shape != (7,):
            raise ParameterError(f"{name} must have 7 entries (panda_joint1..7), got shape {np.shape(x)}")
    return a


class _ArmBase:
    engine = "base"
    ee_frame = EE_FRAME

    def __init__(self, config: RobotConfig | None, finger: float | None, armature: Sequence[float] | None) -> None:
        self.config = config or RobotConfig.default()
        self.limits = PandaLimits.from_urdf()
        self.T_WB = self.config.active_mount.T_WB
        self.default_finger = self.limits.finger_upper if finger is None else float(finger)
        self._check_finger(self.default_finger)
        self.armature = np.array(self.config.mujoco.armature if armature is None else armature, dtype=float).reshape(7)

    def _check_finger(self, f: float) -> float:
        if not 0.0 <= f <= self.limits.finger_upper:
            raise ParameterError(f"finger = {f} [m] is outside the finger slide range [0, {self.limits.finger_upper}]")
        return f

    def terms(self, q: np.ndarray, qd: np.ndarray | None = None, finger: float | None = None) -> ArmTerms:
        raise NotImplementedError

    def ee_pose(self, q: np.ndarray, finger: float | None = None) -> np.ndarray:
        return self.terms(q, None, finger).ee_pose

    def jacobian(self, q: np.ndarray, finger: float | None = None) -> np.ndarray:
        return self.terms(q, None, finger).jacobian

    def mass_matrix(self, q: np.ndarray, finger: float | None = None) -> np.ndarray:
        return self.terms(q, None, finger).mass_matrix

    def gravity(self, q: np.ndarray, finger: float | None = None) -> np.ndarray:
        return self.terms(q, None, finger).gravity

    def coriolis(self, q: np.ndarray, qd: np.ndarray, finger: float | None = None) -> np.ndarray:
        return self.terms(q, qd, finger).coriolis


class PinocchioArm(_ArmBase):
    """Pinocchio model of the URDF (9 joints: arm + both fingers), base placed at T_WB."""

    engine = "pinocchio"

    def __init__(self, config: RobotConfig | None = None, *, finger: float | None = None, armature: Sequence[float] | None = None) -> None:
        import pinocchio as pin

        super().__init__(config, finger, armature)
        self._pin = pin
        model = pin.buildModelFromUrdf(str(panda_urdf_path()))
        # mount: move everything attached to the universe by T_WB, so outputs are in {W}
        X = pin.SE3(self.T_WB)
        for jid in range(1, model.njoints):
            if model.parents[jid] == 0:
                model.jointPlacements[jid] = X * model.jointPlacements[jid]
        for f in model.frames:
            if f.parentJoint == 0 and f.name != "universe":
                f.placement = X * f.placement
        arm_v = [model.joints[model.getJointId(n)].idx_v for n in ARM_JOINTS]
        if arm_v != list(range(7)):  # pragma: no cover - URDF order
            raise ConfigError(f"unexpected pinocchio joint order {arm_v}")
        if [model.joints[model.getJointId(n)].idx_q for n in FINGER_JOINTS] != [7, 8]:  # pragma: no cover
            raise ConfigError("unexpected pinocchio finger order")
        arm = model.armature.copy()
        arm[:7] = self.armature
        model.armature = arm
        self.model = model
        self.data = model.createData()
        self._fid = model.getFrameId(EE_FRAME)
        self._q = pin.neutral(model)
        self._v = np.zeros(model.nv)
        self._LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

    def terms(self, q: np.ndarray, qd: np.ndarray | None = None, finger: float | None = None) -> ArmTerms:
        pin, model, data = self._pin, self.model, self.data
        if np.shape(q) != (7,) or (qd is not None and np.shape(qd) != (7,)):
            _arm_vector(q, "q"), _arm_vector(q if qd is None else qd, "qd")  # raises, naming it
        qf, v = self._q, self._v
        qf[:7] = q
        qf[7:9] = self.default_finger if finger is None else self._check_finger(finger)
        if qd is None:
            v[:7] = 0.0
        else:
            v[:7] = qd
        # computeAllTerms: FK, joint Jacobians, M (CRBA, with armature), nle = C v + g
        pin.computeAllTerms(model, data, qf, v)
        g = pin.computeGeneralizedGravity(model, data, qf)[:7]
        X = pin.updateFramePlacement(model, data, self._fid)
        J = pin.getFrameJacobian(model, data, self._fid, self._LWA)
        # data.M is a view into pinocchio's Data: copy, so results survive the next call
        return ArmTerms(X.homogeneous, J[:, :7], data.M[:7, :7].copy(), g, data.nle[:7] - g)


class MujocoArm(_ArmBase):
    """The MuJoCo model (MjSpec from the URDF, bare arm at T_WB) behind the interface.

    Uses only MuJoCo's position/velocity stages (kinematics, COM, CRB, RNE) on a private
    ``MjData`` — no collision detection, no constraint solve.
    """

    engine = "mujoco"

    def __init__(
        self,
        config: RobotConfig | None = None,
        *,
        finger: float | None = None,
        armature: Sequence[float] | None = None,
        damping: Sequence[float] | None = None,
    ) -> None:
        import mujoco

        super().__init__(config, finger, armature)
        self._mj = mujoco
        spec = build_platform_spec(self.config, armature=self.armature, damping=damping, environment=False)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in ARM_JOINTS])
        self._vadr = np.array([m.jnt_dofadr[m.joint(n).id] for n in ARM_JOINTS])
        if list(self._qadr) != list(range(7)) or list(self._vadr) != list(range(7)):  # pragma: no cover
            raise ConfigError("unexpected MuJoCo joint order")
        fq = [m.jnt_qposadr[m.joint(n).id] for n in FINGER_JOINTS]
        if fq != [7, 8]:  # pragma: no cover
            raise ConfigError("unexpected MuJoCo finger order")
        self._site = m.site(EE_FRAME).id
        self._M = np.zeros((m.nv, m.nv))
        self._jac = np.zeros((6, m.nv))
        self._jcom = np.zeros((3, m.nv))
        self._bias = np.zeros(m.nv)
        # -(total mass) * gravity vector: g(q) = J_com^T (-m g_vec), see terms()
        self._mg = -float(m.body_subtreemass[0]) * np.array(m.opt.gravity)
        # views into MjData, taken once (each attribute access costs a view construction)
        self._qpos, self._qvel = self.data.qpos, self.data.qvel
        self._xpos, self._xmat = self.data.site_xpos[self._site], self.data.site_xmat[self._site]
        mj = mujoco
        self._stages = (mj.mj_kinematics, mj.mj_comPos, mj.mj_crb, mj.mj_comVel)

    def terms(self, q: np.ndarray, qd: np.ndarray | None = None, finger: float | None = None) -> ArmTerms:
        mj, m, d = self._mj, self.model, self.data
        if np.shape(q) != (7,) or (qd is not None and np.shape(qd) != (7,)):
            _arm_vector(q, "q"), _arm_vector(q if qd is None else qd, "qd")  # raises, naming it
        self._qpos[:7] = q
        self._qpos[7:9] = self.default_finger if finger is None else self._check_finger(finger)
        if qd is None:
            self._qvel[:] = 0.0
        else:
            self._qvel[:7] = qd
        for stage in self._stages:
            stage(m, d)
        mj.mj_rne(m, d, 0, self._bias)  # c(q, qd) + g(q)
        mj.mj_fullM(m, d, self._M)
        jac = self._jac
        mj.mj_jacSite(m, d, jac[:3], jac[3:], self._site)
        # g(q) = -sum_b m_b J_com_b^T g_vec = -(total mass) J_subtree_com(world)^T g_vec
        mj.mj_jacSubtreeCom(m, d, self._jcom, 0)
        grav = self._mg @ self._jcom[:, :7]
        T = np.empty((4, 4))
        T[:3, :3] = self._xmat.reshape(3, 3)
        T[:3, 3] = self._xpos
        T[3] = (0.0, 0.0, 0.0, 1.0)
        return ArmTerms(T, jac[:, :7].copy(), self._M[:7, :7].copy(), grav, self._bias[:7] - grav)


class DrakeArm(_ArmBase):
    """Drake ``MultibodyPlant`` (continuous) of the URDF with ``panda_link0`` welded at T_WB;
    armature enters as actuator rotor inertia. For cross-checks and the benchmark."""

    engine = "drake"

    def __init__(self, config: RobotConfig | None = None, *, finger: float | None = None, armature: Sequence[float] | None = None) -> None:
        from pydrake.math import RigidTransform
        from pydrake.multibody.parsing import Parser
        from pydrake.multibody.plant import MultibodyPlant
        from pydrake.multibody.tree import JacobianWrtVariable

        super().__init__(config, finger, armature)
        plant = MultibodyPlant(time_step=0.0)
        parser = Parser(plant)
        parser.package_map().Add(_PACKAGE, str(_erd_share()))
        # Drake warns about the URDF's <safety_controller> tags; they carry nothing we use.
        text = panda_urdf_path().read_text()
        text = "\n".join(line for line in text.splitlines() if "<safety_controller" not in line)
        (instance,) = parser.AddModelsFromString(text, "urdf")
        plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("panda_link0", instance), RigidTransform(self.T_WB))
        for i, name in enumerate(ARM_JOINTS):
            act = plant.AddJointActuator(f"{name}_actuator", plant.GetJointByName(name, instance))
            act.set_default_rotor_inertia(float(self.armature[i]))
            act.set_default_gear_ratio(1.0)
        plant.Finalize()
        self.plant = plant
        self.context = plant.CreateDefaultContext()
        starts = [plant.GetJointByName(n, instance).position_start() for n in ARM_JOINTS]
        if starts != list(range(7)):  # pragma: no cover
            raise ConfigError(f"unexpected Drake joint order {starts}")
        self._fq = [plant.GetJointByName(n, instance).position_start() for n in FINGER_JOINTS]
        self._frame = plant.GetFrameByName(EE_FRAME, instance)
        self._world = plant.world_frame()
        self._kV = JacobianWrtVariable.kV
        self._q = np.zeros(plant.num_positions())
        self._v = np.zeros(plant.num_velocities())
        self._zero3 = np.zeros(3)

    def terms(self, q: np.ndarray, qd: np.ndarray | None = None, finger: float | None = None) -> ArmTerms:
        plant, ctx = self.plant, self.context
        self._q[:7] = _arm_vector(q, "q")
        self._q[self._fq] = self.default_finger if finger is None else self._check_finger(finger)
        self._v[:] = 0.0
        if qd is not None:
            self._v[:7] = _arm_vector(qd, "qd")
        plant.SetPositions(ctx, self._q)
        plant.SetVelocities(ctx, self._v)
        M = plant.CalcMassMatrix(ctx)
        Jw = plant.CalcJacobianSpatialVelocity(ctx, self._kV, self._frame, self._zero3, self._world, self._world)
        X = plant.CalcRelativeTransform(ctx, self._world, self._frame)
        g = -plant.CalcGravityGeneralizedForces(ctx)  # Drake returns tau_g = -g(q)
        c = plant.CalcBiasTerm(ctx)  # C(q, v) v
        J = np.vstack([Jw[3:, :7], Jw[:3, :7]])  # Drake's spatial velocity is (w, v)
        return ArmTerms(ee_pose=X.GetAsMatrix4(), jacobian=J, mass_matrix=M[:7, :7], gravity=g[:7], coriolis=c[:7])


_ENGINES = {"pinocchio": PinocchioArm, "mujoco": MujocoArm, "drake": DrakeArm}


def make_arm(engine: str = "pinocchio", config: RobotConfig | None = None, **options: Any) -> ArmModel:
    """The arm model of ``engine`` ("pinocchio", "mujoco" or "drake"); ``options`` are the
    engine class's keyword arguments (``finger``, ``armature``; MuJoCo also ``damping``)."""
    if engine not in _ENGINES:
        raise ParameterError(f"engine = {engine!r} is not one of {sorted(_ENGINES)}")
    return _ENGINES[engine](config, **options)


# --------------------------------------------------------------------------------------------
# inverse kinematics (scripted motions, reachability checks)
# --------------------------------------------------------------------------------------------


def top_down_rotation(yaw: float = 0.0) -> np.ndarray:
    """TCP orientation pointing straight down (-z of {W}), fingers closing along the
    direction ``yaw`` [rad] about z (the TCP's y axis; at yaw 0 fingers close along {W} y)."""
    c, s = math.cos(yaw), math.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Rz @ np.diag([1.0, -1.0, -1.0])


@dataclasses.dataclass(frozen=True)
class IkResult:
    q: np.ndarray
    converged: bool
    position_error: float  # [m]
    rotation_error: float  # [rad]
    iterations: int


def solve_ik(
    arm: ArmModel,
    T_target: np.ndarray,
    q_seed: np.ndarray,
    *,
    q_posture: np.ndarray | None = None,
    posture_gain: float = 0.05,
    damping: float = 1e-3,
    max_iterations: int = 300,
    tolerance: tuple[float, float] = (1e-5, 1e-4),
    step_limit: float = 0.3,
) -> IkResult:
    """Damped least-squares IK for the TCP pose ``T_target`` (4x4 in {W}), joint limits enforced
    by clipping, a weak null-space pull towards ``q_posture``; ``tolerance`` = (m, rad)."""
    q = np.clip(_arm_vector(q_seed, "q_seed"), arm.limits.lower, arm.limits.upper)
    q_post = q.copy() if q_posture is None else _arm_vector(q_posture, "q_posture")
    lam2 = damping**2
    e = np.zeros(6)
    for it in range(1, max_iterations + 1):
        t = arm.terms(q)
        e = G.pose_error(T_target, t.ee_pose)
        if np.linalg.norm(e[:3]) < tolerance[0] and np.linalg.norm(e[3:]) < tolerance[1]:
            return IkResult(q, True, float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:])), it)
        J = t.jacobian
        JJt = J @ J.T + lam2 * np.eye(6)
        Jpinv = J.T @ np.linalg.solve(JJt, np.eye(6))
        dq = Jpinv @ e + posture_gain * (np.eye(7) - Jpinv @ J) @ (q_post - q)
        n = float(np.linalg.norm(dq))
        if n > step_limit:
            dq *= step_limit / n
        q = np.clip(q + dq, arm.limits.lower, arm.limits.upper)
    return IkResult(q, False, float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:])), max_iterations)


def solve_top_down_ik(
    arm: ArmModel,
    position: np.ndarray,
    q_seed: np.ndarray,
    *,
    yaw: float = 0.0,
    q_posture: np.ndarray | None = None,
    max_iterations: int = 300,
) -> IkResult:
    """IK for the TCP at ``position`` [m, {W}] pointing straight down. A parallel gripper is the
    same at ``yaw`` and ``yaw + pi``: both are tried and the converged solution with the wider
    joint-limit margin is returned (the better unconverged one otherwise)."""
    lo, hi = arm.limits.lower, arm.limits.upper
    best: IkResult | None = None
    best_key = (-1.0, -math.inf)
    for y in (yaw, yaw + math.pi):
        T = G.transform(top_down_rotation(y), position)
        r = solve_ik(arm, T, q_seed, q_posture=q_posture, max_iterations=max_iterations)
        margin = float(np.min(np.minimum(r.q - lo, hi - r.q) / (hi - lo)))
        key = (1.0 if r.converged else 0.0, margin if r.converged else -r.position_error)
        if key > best_key:
            best, best_key = r, key
    assert best is not None
    return best
