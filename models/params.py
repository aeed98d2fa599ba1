"""Parameters of the teleoperation model (thesis 4.1.2, eqs. 4.3–4.5) as frozen, validated records.

All quantities are SI: masses kg, inertias kg m^2, stiffnesses N/m (linear) or N m/rad (angular),
damping N s/m or N m s/rad, lengths m, angles rad (config angles in degrees where named *_deg),
times s. Damping of the impedances is derived from a stiffness and a damping ratio
(d = 2 zeta sqrt(k m)); the device's own friction and the resistive nudge are explicit dampers.

Sign convention of the model's forces (see :mod:`teleonudge.models.teleop`): positions are
measured from the handle origin (handle frame {H}) and in the robot base frame {B}; the handle
origin maps to the robot pose ``offset`` through ``x_cmd = s_ws R_BH x_h + p_BH``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from .config import (
    ConfigError,
    ParameterError,
    build,
    load_toml,
    require_choice,
    require_finite,
    require_nonnegative,
    require_positive,
    require_range,
)

__all__ = [
    "HandleParams",
    "RobotImpedanceParams",
    "CouplingParams",
    "GuidanceParams",
    "ResistanceParams",
    "ContactParams",
    "ContactPlane",
    "ContactHole",
    "EnvironmentParams",
    "ProcessNoiseParams",
    "TeleopParams",
    "damping_from_ratio",
]


def damping_from_ratio(stiffness: float, mass: float, ratio: float) -> float:
    """Viscous damping [N s/m] giving damping ratio ``ratio`` for ``stiffness`` and ``mass``."""
    return 2.0 * ratio * math.sqrt(stiffness * mass)


@dataclasses.dataclass(frozen=True)
class HandleParams:
    """The haptic handle's own mechanics (eq. 4.3): M_h, the device friction D_h and a centering
    spring K_h towards the handle origin (0 for a gravity-compensated sigma.7)."""

    mass: float = 0.5  # M_h, translational [kg]
    damping: float = 2.0  # device friction [N s/m]
    stiffness: float = 0.0  # centering spring [N/m]
    inertia: float = 0.01  # rotational inertia [kg m^2] (6-DoF only)
    angular_damping: float = 0.05  # [N m s/rad]
    angular_stiffness: float = 0.0  # [N m/rad]

    def __post_init__(self) -> None:
        require_positive("handle.mass", self.mass)
        require_positive("handle.inertia", self.inertia)
        require_nonnegative("handle.damping", self.damping)
        require_nonnegative("handle.stiffness", self.stiffness)
        require_nonnegative("handle.angular_damping", self.angular_damping)
        require_nonnegative("handle.angular_stiffness", self.angular_stiffness)


@dataclasses.dataclass(frozen=True)
class RobotImpedanceParams:
    """Apparent impedance of the Cartesian impedance controller (eq. 4.4): M_r, K_r and a
    damping ratio from which D_r = 2 zeta sqrt(K_r M_r) is derived (eq. 3.2, isotropic)."""

    mass: float = 2.0  # M_r apparent translational mass [kg]
    stiffness: float = 1000.0  # K_r [N/m]
    damping_ratio: float = 1.0  # zeta_r [-]
    inertia: float = 0.05  # apparent rotational inertia [kg m^2]
    angular_stiffness: float = 50.0  # [N m/rad]
    angular_damping_ratio: float = 1.0  # [-]

    def __post_init__(self) -> None:
        require_positive("robot.mass", self.mass)
        require_positive("robot.stiffness", self.stiffness)
        require_positive("robot.inertia", self.inertia)
        require_positive("robot.angular_stiffness", self.angular_stiffness)
        require_range("robot.damping_ratio", require_finite("robot.damping_ratio", self.damping_ratio), 0.0, 10.0)
        require_range(
            "robot.angular_damping_ratio",
            require_finite("robot.angular_damping_ratio", self.angular_damping_ratio),
            0.0,
            10.0,
        )

    @property
    def damping(self) -> float:
        """D_r [N s/m]."""
        return damping_from_ratio(self.stiffness, self.mass, self.damping_ratio)

    @property
    def angular_damping(self) -> float:
        """[N m s/rad]."""
        return damping_from_ratio(self.angular_stiffness, self.inertia, self.angular_damping_ratio)


@dataclasses.dataclass(frozen=True)
class CouplingParams:
    """The rendered teleoperation coupling (3.2.3): a low-stiffness spring from the handle to the
    delayed robot pose mapped into the handle frame, with damping on the handle's *own*
    velocity (for passivity), derived from a damping ratio w.r.t. the handle mass."""

    stiffness: float = 150.0  # k_c [N/m]
    damping_ratio: float = 0.7  # zeta_c [-], w.r.t. handle mass
    angular_stiffness: float = 1.0  # [N m/rad]
    angular_damping_ratio: float = 0.7  # [-]

    def __post_init__(self) -> None:
        require_nonnegative("coupling.stiffness", self.stiffness)
        require_nonnegative("coupling.angular_stiffness", self.angular_stiffness)
        require_range("coupling.damping_ratio", require_finite("coupling.damping_ratio", self.damping_ratio), 0.0, 10.0)
        require_range(
            "coupling.angular_damping_ratio",
            require_finite("coupling.angular_damping_ratio", self.angular_damping_ratio),
            0.0,
            10.0,
        )


@dataclasses.dataclass(frozen=True)
class GuidanceParams:
    """Guidance field (3.2.3 item 3, 4.1.2): the smooth saturating potential
    V = s_g k e_sat^2 (sqrt(1 + |e|^2/e_sat^2) - 1) towards the target, whose force is
    linear (stiffness s_g k) near the target and saturates at s_g k e_sat far from it.
    ``saturation_distance = inf`` makes it a linear spring (and the model linear)."""

    stiffness: float = 100.0  # k_g at s_g = 1 [N/m]
    saturation_distance: float = 0.05  # e_sat [m]; inf = linear
    angular_stiffness: float = 0.5  # [N m/rad]
    angular_saturation: float = 0.2  # [rad]; inf = linear

    def __post_init__(self) -> None:
        require_nonnegative("guidance.stiffness", self.stiffness)
        require_nonnegative("guidance.angular_stiffness", self.angular_stiffness)
        for name in ("saturation_distance", "angular_saturation"):
            v = float(getattr(self, name))
            if math.isnan(v) or v <= 0.0:
                raise ParameterError(f"guidance.{name} = {v!r} is outside its allowed range (0, inf]")

    @property
    def is_linear(self) -> bool:
        return math.isinf(self.saturation_distance) and math.isinf(self.angular_saturation)


@dataclasses.dataclass(frozen=True)
class ResistanceParams:
    """Resistive haptic damping (4.3.4 s_hap): F = -s_hap d_res v_h on the handle."""

    damping: float = 20.0  # d_res at s_hap = 1 [N s/m]
    angular_damping: float = 0.2  # [N m s/rad]

    def __post_init__(self) -> None:
        require_nonnegative("resistance.damping", self.damping)
        require_nonnegative("resistance.angular_damping", self.angular_damping)


@dataclasses.dataclass(frozen=True)
class ContactParams:
    """Spring-damper contact of the robot's tool point with the environment, smoothed over
    ``smoothing`` so that the dynamics stay differentiable, and its rendering at the handle."""

    stiffness: float = 5000.0  # k_e [N/m]
    damping_ratio: float = 0.5  # w.r.t. the robot's apparent mass [-]
    smoothing: float = 0.0005  # softplus width w of the penetration [m]
    feedback_gain: float = 1.0  # fraction of the (delayed) contact force rendered at the handle [-]
    insertion_gain: float = 1.0  # lateral contact force rendered by the insertion helper at gain 1 [-]
    lever_arm: float = 0.05  # tool length turning lateral contact force into wrist torque [m]

    def __post_init__(self) -> None:
        require_positive("contact.stiffness", self.stiffness)
        require_range("contact.damping_ratio", require_finite("contact.damping_ratio", self.damping_ratio), 0.0, 10.0)
        require_positive("contact.smoothing", self.smoothing)
        require_nonnegative("contact.feedback_gain", self.feedback_gain)
        require_nonnegative("contact.insertion_gain", self.insertion_gain)
        require_nonnegative("contact.lever_arm", self.lever_arm)


@dataclasses.dataclass(frozen=True)
class ContactPlane:
    """Half-space {x : normal . x >= offset} in the robot frame; penetration = offset - normal.x.

    ``normal`` has 3 entries (for a 1-DoF model only its first entry is used, +-1)."""

    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    offset: float = 0.0  # [m]

    def __post_init__(self) -> None:
        n = np.array([require_finite(f"plane.normal[{i}]", v) for i, v in enumerate(self.normal)])
        norm = float(np.linalg.norm(n))
        if norm < 1e-9:
            raise ParameterError("plane.normal must be a non-zero vector")
        object.__setattr__(self, "normal", tuple(float(v) for v in n / norm))
        require_finite("plane.offset", self.offset)


@dataclasses.dataclass(frozen=True)
class ContactHole:
    """A receptacle top surface at height ``top`` (normal +z of {B}) with a vertical hole at
    ``center`` (x, y) of depth ``depth``. ``clearance`` is the radial play of the peg in the hole
    (hole radius minus peg radius): the tool point enters where its radial distance from the
    axis is below it, and is pushed back by the hole wall beyond it. 3- and 6-DoF models only."""

    center: tuple[float, float] = (0.0, 0.0)  # [m]
    top: float = 0.0  # [m]
    depth: float = 0.03  # [m]
    clearance: float = 0.0005  # [m]

    def __post_init__(self) -> None:
        for i, v in enumerate(self.center):
            require_finite(f"hole.center[{i}]", v)
        require_finite("hole.top", self.top)
        require_positive("hole.depth", self.depth)
        require_positive("hole.clearance", self.clearance)


@dataclasses.dataclass(frozen=True)
class EnvironmentParams:
    """The contact environment of the robot's tool point (empty: free space)."""

    planes: tuple[ContactPlane, ...] = ()
    holes: tuple[ContactHole, ...] = ()

    @property
    def is_free_space(self) -> bool:
        return not self.planes and not self.holes


@dataclasses.dataclass(frozen=True)
class ProcessNoiseParams:
    """Process noise w_t of eq. 4.5: white force noise on the handle and on the robot, with
    power spectral densities (N^2 s), discretised exactly over a step (Van Loan)."""

    handle_force_psd: float = 0.005  # [N^2 s]
    robot_force_psd: float = 0.005  # [N^2 s]
    handle_torque_psd: float = 1e-4  # [N^2 m^2 s]
    robot_torque_psd: float = 1e-4  # [N^2 m^2 s]

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            require_nonnegative(f"process_noise.{f.name}", getattr(self, f.name))


@dataclasses.dataclass(frozen=True)
class TeleopParams:
    """Everything that defines the teleoperation model of thesis 4.1.2."""

    dof: int = 3  # 1, 3 (translation) or 6 (translation + small-angle rotation)
    dt: float = 0.01  # step [s]
    delay: float = 0.02  # communication delay tau_c each way [s]; a whole number of steps
    handle_to_robot_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # R_BH as roll-pitch-yaw [deg]
    handle_to_robot_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # p_BH [m]: robot pose of the handle origin
    discretization: str = "auto"  # "auto" (ZOH if linear, else RK4), "zoh", "rk4"
    rk4_substeps: int = 2  # RK4 sub-steps per dt for nonlinear models
    handle: HandleParams = dataclasses.field(default_factory=HandleParams)
    robot: RobotImpedanceParams = dataclasses.field(default_factory=RobotImpedanceParams)
    coupling: CouplingParams = dataclasses.field(default_factory=CouplingParams)
    guidance: GuidanceParams = dataclasses.field(default_factory=GuidanceParams)
    resistance: ResistanceParams = dataclasses.field(default_factory=ResistanceParams)
    contact: ContactParams = dataclasses.field(default_factory=ContactParams)
    environment: EnvironmentParams = dataclasses.field(default_factory=EnvironmentParams)
    process_noise: ProcessNoiseParams = dataclasses.field(default_factory=ProcessNoiseParams)

    def __post_init__(self) -> None:
        if isinstance(self.dof, bool) or not isinstance(self.dof, int):
            raise ParameterError(f"dof must be an integer, got {self.dof!r}")
        require_choice("dof", self.dof, (1, 3, 6))
        require_positive("dt", self.dt)
        require_nonnegative("delay", self.delay)
        steps = self.delay / self.dt
        if abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
            raise ParameterError(
                f"delay = {self.delay!r} s is not a whole number of steps of dt = {self.dt!r} s "
                f"(delay/dt = {steps:.6g}); allowed: k*dt for k = 0, 1, 2, ..."
            )
        if isinstance(self.rk4_substeps, bool) or not isinstance(self.rk4_substeps, int):
            raise ParameterError(f"rk4_substeps must be an integer, got {self.rk4_substeps!r}")
        require_range("rk4_substeps", self.rk4_substeps, 1, 1000)
        require_choice("discretization", self.discretization, ("auto", "zoh", "rk4"))
        for i, v in enumerate(self.handle_to_robot_rpy_deg):
            require_finite(f"handle_to_robot_rpy_deg[{i}]", v)
        for i, v in enumerate(self.handle_to_robot_offset):
            require_finite(f"handle_to_robot_offset[{i}]", v)
        if self.dof == 1:
            r = self.rotation_matrix()
            if abs(abs(r[0, 0]) - 1.0) > 1e-9:
                raise ParameterError(
                    "handle_to_robot_rpy_deg must map the handle x axis onto +-x of the robot for "
                    f"dof = 1 (R[0,0] = {r[0, 0]:.6g}, allowed: +-1)"
                )
            if self.environment.holes:
                raise ParameterError("environment.holes needs dof = 3 or 6 (a hole is a 3-D feature)")
            for i, plane in enumerate(self.environment.planes):
                if abs(abs(plane.normal[0]) - 1.0) > 1e-9:
                    raise ParameterError(
                        f"environment.planes[{i}].normal = {plane.normal} must be +-x for dof = 1"
                    )
        if self.discretization == "zoh" and not self.is_linear:
            raise ParameterError(
                "discretization = 'zoh' needs a linear model (free-space environment and "
                "guidance.saturation_distance = inf); use 'rk4' or 'auto'"
            )

    # ---- derived quantities ---------------------------------------------------------------

    @property
    def delay_steps(self) -> int:
        """tau_c / dt."""
        return int(round(self.delay / self.dt))

    @property
    def is_linear(self) -> bool:
        return self.environment.is_free_space and self.guidance.is_linear

    @property
    def method(self) -> str:
        """The discretisation actually used: "zoh" or "rk4"."""
        if self.discretization == "auto":
            return "zoh" if self.is_linear else "rk4"
        return self.discretization

    def rotation_matrix(self) -> np.ndarray:
        """R_BH (3x3) from roll-pitch-yaw in degrees (extrinsic x-y-z, i.e. R = Rz Ry Rx)."""
        roll, pitch, yaw = np.deg2rad(np.asarray(self.handle_to_robot_rpy_deg, dtype=float))
        cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
        rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        return rz @ ry @ rx

    def axis_rotation(self) -> np.ndarray:
        """The n x n map of handle coordinates into robot coordinates (before scaling)."""
        r = self.rotation_matrix()
        if self.dof == 1:
            return np.array([[np.sign(r[0, 0])]])
        if self.dof == 3:
            return r
        out = np.zeros((6, 6))
        out[:3, :3] = r
        out[3:, 3:] = r
        return out

    def axis_offset(self) -> np.ndarray:
        """p_BH as an n-vector (rotational components zero)."""
        p = np.asarray(self.handle_to_robot_offset, dtype=float)
        if self.dof == 1:
            return p[:1].copy()
        if self.dof == 3:
            return p.copy()
        return np.concatenate([p, np.zeros(3)])

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def fingerprint(self) -> str:
        """A stable hash of every parameter (SHA-256 of the canonical JSON), for files derived
        from this model (gains, priors): loading them against a different model is refused.

        Computed once per instance (~0.2-0.6 ms of ``asdict`` and JSON each time otherwise) and
        kept in the instance's ``__dict__`` under ``_fingerprint``, outside the fields: equality,
        hashing and ``dataclasses.replace`` (a new instance, computed afresh) ignore it; a copy
        or an unpickled instance carries it along with the equal fields it was computed from.
        The record is frozen and its fields are numbers, strings, tuples and frozen records, so
        the fields it was computed from cannot change afterwards."""
        cached = self.__dict__.get("_fingerprint")
        if cached is None:
            text = json.dumps(self.to_dict(), sort_keys=True, default=_json_default)
            cached = hashlib.sha256(text.encode()).hexdigest()
            object.__setattr__(self, "_fingerprint", cached)
        return cached

    def differences(self, other: TeleopParams) -> list[str]:
        """Human-readable list of the fields where ``other`` differs from ``self``."""
        return _diff(self.to_dict(), other.to_dict(), "")

    @classmethod
    def from_config(cls, source: str | Path = "teleop", section: str = "teleop") -> TeleopParams:
        """Load from a TOML file (or packaged name) — its ``[teleop]`` table."""
        data = load_toml(source)
        if section not in data:
            raise ConfigError(f"section [{section}] not found in config {str(source)!r}")
        unknown = sorted(set(data) - {section, "observation"})
        if unknown:
            raise ConfigError(
                f"{source}: unknown top-level table(s) {unknown}; allowed: ['{section}', 'observation']"
            )
        return build(cls, data[section], f"{source} [{section}]")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TeleopParams:
        return build(cls, data, "teleop")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return repr(obj)
    raise TypeError(type(obj))


def _diff(a: Any, b: Any, where: str) -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[str] = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{where}.{k}" if where else k)
        return out
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and len(a) == len(b):
        out = []
        for i, (x, y) in enumerate(zip(a, b)):
            out += _diff(x, y, f"{where}[{i}]")
        return out
    if a != b and not (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)):
        return [f"{where}: {a!r} != {b!r}"]
    return []
