"""Cartesian impedance control of the avatar arm (thesis 3.3.2, eqs. 3.1-3.6).

The law, for TCP pose ``x = (p, R)`` in {W}, reference ``x_d = (p_d, R_d)``, joint state
``(q, qd)``, the world-aligned 6x7 Jacobian ``J`` (linear rows first) and the model gravity
torques ``g(q)``::

    e       = log-map pose error of x_d relative to x, world-aligned (linear, angular)
    F_task  = K e - D J qd                    (eq. 3.1, desired twist = 0)       [N, N m]
    K       = diag(k_lin I3, k_rot I3)        (eq. 3.2)                           [N/m, N m/rad]
    D       = diag(2 zeta sqrt(k_lin m_app) I3, 2 zeta sqrt(k_rot I_app) I3)      [N s/m, N m s/rad]
    N(q)    = I - J^T (J J^T)^-1 J            (null-space projector)
    tau_0   = K_null (q_0 - q) - D_null qd    (eq. 3.4-3.5, anisotropic, D_null = 2 zeta_n sqrt(K_null I_n))
    tau     = J^T F_task + N tau_0 + g(q)     (eqs. 3.3, 3.6)
    tau     <- clip(tau, tau_prev - r dt, tau_prev + r dt), then clip(tau, -tau_max, tau_max)

**Pose error.** ``pose_error="se3"`` (default, the thesis's "logarithm map on SE(3)"): the
twist ``log(T^-1 T_d)`` of the reference in the TCP frame, rotated into {W} — angular part
``log(R_d R^T)``, linear part ``V^-1(w) (p_d - p)`` with ``V`` the left Jacobian of SO(3), so
it is independent of where {W} is. ``"decoupled"``: ``(p_d - p, log(R_d R^T))`` as in mjctrl's
opspace.py. Both agree for a zero rotation error; the tests check both against pinocchio.

**Singularities.** ``(J J^T)^-1`` is computed from a Cholesky factor; if a pivot falls below
``singular_threshold`` (the squared smallest singular value, roughly), ``lambda^2 I`` is added
(damped least squares) and the tick reports it.

**Reference interpolation.** :func:`interpolate_reference` moves the reference towards the
commanded pose by at most ``max_linear_speed dt`` and ``max_angular_speed dt`` per tick
(straight line / slerp), so reference steps never become torque transients.

Functions here are compiled (see :mod:`teleonudge.plant._jit`) and allocation-free; the
:class:`ImpedanceController` wraps them for Python callers (tests, the hardware plant).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from teleonudge.models.config import (
    ParameterError,
    load_section,
    packaged_config_path,
    require_choice,
    require_positive,
    require_range,
)
from teleonudge.models.robot import RobotConfig

from ._jit import njit

__all__ = [
    "ImpedanceConfig",
    "ImpedanceGains",
    "ArmState",
    "ImpedanceOutput",
    "ImpedanceController",
    "impedance_law",
    "impedance_law_factored",
    "pose_error_into",
    "interpolate_reference",
    "hinge_chain_terms",
    "quat_from_matrix",
    "matrix_from_quat",
]

# Layout of the packed gain vector handed to the compiled law (see ImpedanceGains.packed).
G_K_LIN, G_K_ROT, G_D_LIN, G_D_ROT, G_RATE, G_SING, G_LAMBDA, G_SE3 = range(8)
N_GAINS = 8


# --------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------


def _seven(name: str, value: tuple[float, ...]) -> tuple[float, ...]:
    if len(value) != 7:
        raise ParameterError(f"{name} must have 7 entries (panda_joint1..7), got {len(value)}")
    out = tuple(float(v) for v in value)
    for i, v in enumerate(out):
        if not math.isfinite(v) or v < 0.0:
            raise ParameterError(f"{name}[{i}] = {v} must be finite and >= 0")
    return out


@dataclasses.dataclass(frozen=True)
class ImpedanceConfig:
    """Gains and limits of the arm controller (``configs/plant/arm.toml``)."""

    translational_stiffness: float = 1000.0  # k_lin [N/m]
    rotational_stiffness: float = 50.0  # k_rot [N m/rad]
    damping_ratio: float = 1.0  # zeta [-]
    apparent_mass: float = 2.0  # m_app [kg] for D = 2 zeta sqrt(k m)
    apparent_inertia: float = 0.05  # I_app [kg m^2]
    null_stiffness: tuple[float, ...] = (20.0, 20.0, 10.0, 10.0, 1.0, 1.0, 0.5)  # K_null [N m/rad]
    null_damping_ratio: float = 1.0  # zeta_n [-]
    null_inertia: tuple[float, ...] = (0.5, 0.5, 0.3, 0.3, 0.1, 0.1, 0.1)  # I_n [kg m^2]
    max_linear_speed: float = 0.25  # reference interpolation [m/s]
    max_angular_speed: float = 1.0  # [rad/s]
    torque_rate_limit: float = 1000.0  # [N m/s] per joint
    singular_threshold: float = 1e-4  # Cholesky pivot of J J^T below which damping is added [m^2]
    singular_damping: float = 1e-2  # lambda [m] of the damped pseudo-inverse
    pose_error: str = "se3"  # "se3" or "decoupled"
    nominal_posture: tuple[float, ...] | None = None  # q_0 [rad]; None: the robot mount's
    # the commanded TCP position is clamped to the mount's workspace box (configs/robot.toml)
    # grown by this margin sideways and upwards [m]; never below the box's floor (the table)
    workspace_margin: float = 0.05

    def __post_init__(self) -> None:
        for name in ("translational_stiffness", "rotational_stiffness", "apparent_mass", "apparent_inertia",
                     "max_linear_speed", "max_angular_speed", "torque_rate_limit", "singular_threshold",
                     "singular_damping"):
            require_positive(name, getattr(self, name))
        require_range("damping_ratio", self.damping_ratio, 0.0, 10.0)
        require_range("null_damping_ratio", self.null_damping_ratio, 0.0, 10.0)
        object.__setattr__(self, "null_stiffness", _seven("null_stiffness", tuple(self.null_stiffness)))
        object.__setattr__(self, "null_inertia", _seven("null_inertia", tuple(self.null_inertia)))
        require_choice("pose_error", self.pose_error, ("se3", "decoupled"))
        require_range("workspace_margin", self.workspace_margin, 0.0, 0.5)
        if self.nominal_posture is not None:
            object.__setattr__(self, "nominal_posture", tuple(float(v) for v in self.nominal_posture))
            if len(self.nominal_posture) != 7:
                raise ParameterError(f"nominal_posture must have 7 entries, got {len(self.nominal_posture)}")

    @classmethod
    def from_config(cls, source: str | Path | None = None) -> ImpedanceConfig:
        """Read ``[impedance]`` of a TOML file (default: the packaged ``plant/arm.toml``)."""
        return load_section(cls, packaged_config_path("plant/arm") if source is None else source, "impedance")


@dataclasses.dataclass(frozen=True)
class ImpedanceGains:
    """Numeric gains derived from an :class:`ImpedanceConfig` and the robot: damping from the
    damping ratios, the nominal posture, torque limits. ``packed`` feeds the compiled law."""

    config: ImpedanceConfig
    q0: np.ndarray  # (7,) [rad]
    null_stiffness: np.ndarray  # (7,) [N m/rad]
    null_damping: np.ndarray  # (7,) [N m s/rad]
    torque_limits: np.ndarray  # (7,) [N m]
    packed: np.ndarray  # (N_GAINS,)
    workspace_lower: np.ndarray  # (3,) [m] in {W}: the safe box of the commanded TCP position
    workspace_upper: np.ndarray  # (3,) [m]

    @classmethod
    def from_config(cls, config: ImpedanceConfig | None = None, robot: RobotConfig | None = None) -> ImpedanceGains:
        config = config or ImpedanceConfig.from_config()
        robot = robot or RobotConfig.default()
        q0 = np.array(config.nominal_posture if config.nominal_posture is not None else robot.active_mount.nominal_posture)
        kn = np.array(config.null_stiffness)
        dn = 2.0 * config.null_damping_ratio * np.sqrt(kn * np.array(config.null_inertia))  # [N m s/rad]
        d_lin = 2.0 * config.damping_ratio * math.sqrt(config.translational_stiffness * config.apparent_mass)  # [N s/m]
        d_rot = 2.0 * config.damping_ratio * math.sqrt(config.rotational_stiffness * config.apparent_inertia)  # [N m s/rad]
        packed = np.zeros(N_GAINS)
        packed[G_K_LIN] = config.translational_stiffness
        packed[G_K_ROT] = config.rotational_stiffness
        packed[G_D_LIN] = d_lin
        packed[G_D_ROT] = d_rot
        packed[G_RATE] = config.torque_rate_limit
        packed[G_SING] = config.singular_threshold
        packed[G_LAMBDA] = config.singular_damping
        packed[G_SE3] = 1.0 if config.pose_error == "se3" else 0.0
        for a in (q0, kn, dn, packed):
            a.setflags(write=False)
        limits = np.array(robot.torque_limits, dtype=float)
        mount = robot.active_mount
        grow = np.array([1.0, 1.0, 0.0]) * config.workspace_margin
        lower = np.asarray(mount.workspace_min, dtype=float) - grow
        upper = np.asarray(mount.workspace_max, dtype=float) + config.workspace_margin
        for a in (limits, lower, upper):
            a.setflags(write=False)
        return cls(config, q0, kn, dn, limits, packed, lower, upper)

    @property
    def stiffness(self) -> np.ndarray:
        """K (6, 6) of eq. 3.2."""
        c = self.config
        return np.diag([c.translational_stiffness] * 3 + [c.rotational_stiffness] * 3)

    @property
    def damping(self) -> np.ndarray:
        """D (6, 6) of eq. 3.2."""
        return np.diag([self.packed[G_D_LIN]] * 3 + [self.packed[G_D_ROT]] * 3)


# --------------------------------------------------------------------------------------------
# small rotation kernels (allocation-free, compiled)
# --------------------------------------------------------------------------------------------


@njit
def quat_from_matrix(R, out):  # pragma: no cover - compiled
    """(w, x, y, z) with w >= 0 of a 3x3 rotation (Shepperd), written into ``out`` (4,)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w = 0.25 * s
        x = (R[2, 1] - R[1, 2]) / s
        y = (R[0, 2] - R[2, 0]) / s
        z = (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        w = (R[2, 1] - R[1, 2]) / s
        x = 0.25 * s
        y = (R[0, 1] + R[1, 0]) / s
        z = (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        w = (R[0, 2] - R[2, 0]) / s
        x = (R[0, 1] + R[1, 0]) / s
        y = 0.25 * s
        z = (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        w = (R[1, 0] - R[0, 1]) / s
        x = (R[0, 2] + R[2, 0]) / s
        y = (R[1, 2] + R[2, 1]) / s
        z = 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    out[0] = w / n
    out[1] = x / n
    out[2] = y / n
    out[3] = z / n


@njit
def matrix_from_quat(q, R):  # pragma: no cover - compiled
    """3x3 rotation of a unit quaternion (w, x, y, z), written into ``R``."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    R[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[0, 1] = 2.0 * (x * y - w * z)
    R[0, 2] = 2.0 * (x * z + w * y)
    R[1, 0] = 2.0 * (x * y + w * z)
    R[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[1, 2] = 2.0 * (y * z - w * x)
    R[2, 0] = 2.0 * (x * z - w * y)
    R[2, 1] = 2.0 * (y * z + w * x)
    R[2, 2] = 1.0 - 2.0 * (x * x + y * y)


@njit
def rotation_log(R, out):  # pragma: no cover - compiled
    """Rotation vector [rad] of R (angle in [0, pi]) into ``out`` (3,), via the quaternion."""
    q = np.empty(4)
    quat_from_matrix(R, q)
    s = math.sqrt(q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if s < 1e-12:
        out[0] = 2.0 * q[1]
        out[1] = 2.0 * q[2]
        out[2] = 2.0 * q[3]
        return
    th = 2.0 * math.atan2(s, q[0])
    out[0] = th * q[1] / s
    out[1] = th * q[2] / s
    out[2] = th * q[3] / s


@njit
def relative_rotation_log(Ra, Rb, out):  # pragma: no cover - compiled
    """log(Ra Rb^T) into ``out`` (3,): the world-frame rotation vector turning Rb into Ra."""
    M = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            M[i, j] = Ra[i, 0] * Rb[j, 0] + Ra[i, 1] * Rb[j, 1] + Ra[i, 2] * Rb[j, 2]
    rotation_log(M, out)


@njit
def pose_error_into(p, R, p_ref, R_ref, se3, out):  # pragma: no cover - compiled
    """World-aligned 6D error of the reference (p_ref, R_ref) relative to (p, R) into ``out``:
    angular part log(R_ref R^T); linear part p_ref - p ("decoupled", se3 = False) or
    V^-1(w) (p_ref - p) (the SE(3) log map, se3 = True). See the module docstring."""
    w = np.empty(3)
    relative_rotation_log(R_ref, R, w)
    dx = p_ref[0] - p[0]
    dy = p_ref[1] - p[1]
    dz = p_ref[2] - p[2]
    if se3:
        th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
        th = math.sqrt(th2)
        if th < 1e-4:
            coef = 1.0 / 12.0 + th2 / 720.0
        else:
            half = 0.5 * th
            coef = (1.0 - half * math.cos(half) / math.sin(half)) / th2
        # V^-1 d = d - 0.5 w x d + coef w x (w x d)
        cx = w[1] * dz - w[2] * dy
        cy = w[2] * dx - w[0] * dz
        cz = w[0] * dy - w[1] * dx
        ccx = w[1] * cz - w[2] * cy
        ccy = w[2] * cx - w[0] * cz
        ccz = w[0] * cy - w[1] * cx
        out[0] = dx - 0.5 * cx + coef * ccx
        out[1] = dy - 0.5 * cy + coef * ccy
        out[2] = dz - 0.5 * cz + coef * ccz
    else:
        out[0] = dx
        out[1] = dy
        out[2] = dz
    out[3] = w[0]
    out[4] = w[1]
    out[5] = w[2]


# --------------------------------------------------------------------------------------------
# model terms of a serial hinge chain straight from MuJoCo's kinematics
# --------------------------------------------------------------------------------------------


@njit
def hinge_chain_terms(xanchor, xaxis, jnt_ids, body_ids, site_pos, subtree_com, subtree_mass, gravity, J, g):  # pragma: no cover
    """World-aligned TCP Jacobian ``J`` (6, n) (linear rows first) and gravity torques ``g``
    (n,) [N m] of a serial chain of hinge joints, from MuJoCo's position-stage data:

        J_lin[:, i] = a_i x (p_site - o_i),  J_ang[:, i] = a_i
        g_i = a_i . ((c_i - o_i) x (-M_i gravity))

    with a_i, o_i joint axis and anchor in {W}, c_i and M_i the COM and mass of the subtree
    carried by joint i (everything distal: links, hand, fingers; not a held object)."""
    n = jnt_ids.shape[0]
    for i in range(n):
        j = jnt_ids[i]
        ax, ay, az = xaxis[j, 0], xaxis[j, 1], xaxis[j, 2]
        rx = site_pos[0] - xanchor[j, 0]
        ry = site_pos[1] - xanchor[j, 1]
        rz = site_pos[2] - xanchor[j, 2]
        J[0, i] = ay * rz - az * ry
        J[1, i] = az * rx - ax * rz
        J[2, i] = ax * ry - ay * rx
        J[3, i] = ax
        J[4, i] = ay
        J[5, i] = az
        b = body_ids[i]
        m = subtree_mass[b]
        fx, fy, fz = -m * gravity[0], -m * gravity[1], -m * gravity[2]
        cx = subtree_com[b, 0] - xanchor[j, 0]
        cy = subtree_com[b, 1] - xanchor[j, 1]
        cz = subtree_com[b, 2] - xanchor[j, 2]
        tx = cy * fz - cz * fy
        ty = cz * fx - cx * fz
        tz = cx * fy - cy * fx
        g[i] = ax * tx + ay * ty + az * tz


# --------------------------------------------------------------------------------------------
# the law
# --------------------------------------------------------------------------------------------


@njit
def cholesky_jjt(J, lam2, L):  # pragma: no cover - compiled
    """Lower Cholesky factor of J J^T + lam2 I (6x6) into ``L``; returns the smallest pivot
    squared (<= 0 if the matrix is not positive definite)."""
    A = np.empty((6, 6))
    n = J.shape[1]
    for i in range(6):
        for k in range(i + 1):
            s = 0.0
            for c in range(n):
                s += J[i, c] * J[k, c]
            A[i, k] = s
        A[i, i] += lam2
    smallest = 1e300
    for i in range(6):
        for k in range(i + 1):
            s = A[i, k]
            for c in range(k):
                s -= L[i, c] * L[k, c]
            if i == k:
                if s < smallest:
                    smallest = s
                if s <= 0.0:
                    return s
                L[i, i] = math.sqrt(s)
            else:
                L[i, k] = s / L[k, k]
        for k in range(i + 1, 6):
            L[i, k] = 0.0
    return smallest


@njit
def cholesky_solve6(L, b, x):  # pragma: no cover - compiled
    """Solve (L L^T) x = b (6,)."""
    y = np.empty(6)
    for i in range(6):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    for i in range(5, -1, -1):
        s = y[i]
        for k in range(i + 1, 6):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


@njit
def jjt_factor(J, gains, L):  # pragma: no cover - compiled
    """Cholesky of J J^T, damped by lambda^2 I near singularities; returns 1 if damped."""
    pivot = cholesky_jjt(J, 0.0, L)
    if pivot < gains[G_SING]:
        lam = gains[G_LAMBDA]
        cholesky_jjt(J, lam * lam, L)
        return 1
    return 0


@njit
def null_space_project(J, tau0, out):  # pragma: no cover - compiled
    """out = N tau0 = (I - J^T (J J^T)^-1 J) tau0, computed as tau0 minus its projection on an
    orthonormal basis of range(J^T) (modified Gram-Schmidt, twice) — orthogonal to the rows of
    J to round-off, where the normal equations would lose cond(J J^T) digits. Directions that
    vanish (a singular J) are dropped: the projector of the rank that remains."""
    n = J.shape[1]
    Q = np.zeros((6, n))
    rank = 0
    for r in range(6):
        v = np.empty(n)
        norm0 = 0.0
        for c in range(n):
            v[c] = J[r, c]
            norm0 += v[c] * v[c]
        norm0 = math.sqrt(norm0)
        for _ in range(2):
            for k in range(rank):
                d = 0.0
                for c in range(n):
                    d += Q[k, c] * v[c]
                for c in range(n):
                    v[c] -= d * Q[k, c]
        nv = 0.0
        for c in range(n):
            nv += v[c] * v[c]
        nv = math.sqrt(nv)
        if nv > 1e-9 * max(norm0, 1e-300):
            for c in range(n):
                Q[rank, c] = v[c] / nv
            rank += 1
    for c in range(n):
        out[c] = tau0[c]
    for _ in range(2):
        for k in range(rank):
            d = 0.0
            for c in range(n):
                d += Q[k, c] * out[c]
            for c in range(n):
                out[c] -= d * Q[k, c]
    return rank


@njit
def impedance_law(p, R, J, grav, q, qd, p_ref, R_ref, gains, q0, k_null, d_null, tau_limit, tau_prev, dt, L,
                  tau_out, F_out, tau_null_out):  # pragma: no cover - compiled
    """Eqs. 3.1-3.6 with saturation and rate limiting (see the module docstring).

    Inputs: TCP position ``p`` (3,) and rotation ``R`` (3, 3) in {W}; ``J`` (6, 7); ``grav``
    g(q) (7,); ``q``, ``qd`` (7,); reference ``p_ref``, ``R_ref``; packed ``gains``; ``q0``,
    ``k_null``, ``d_null``, ``tau_limit`` (7,); ``tau_prev`` (7,) the previous command; ``dt``
    [s]. ``L`` (6, 6) receives the Cholesky factor of J J^T (reused by the caller).
    Outputs: ``tau_out`` (7,) the command [N m], ``F_out`` (6,) F_task, ``tau_null_out`` (7,)
    N tau_0. Returns a bit mask: 1 = singularity damping, 2 = rate limited, 4 = saturated."""
    return impedance_law_factored(p, R, J, grav, q, qd, p_ref, R_ref, gains, q0, k_null, d_null, tau_limit, tau_prev, dt, L,
                                  jjt_factor(J, gains, L), tau_out, F_out, tau_null_out)


@njit
def impedance_law_factored(p, R, J, grav, q, qd, p_ref, R_ref, gains, q0, k_null, d_null, tau_limit, tau_prev, dt, L,
                           jjt_damped, tau_out, F_out, tau_null_out):  # pragma: no cover - compiled
    """:func:`impedance_law` with ``L`` already the factor of this ``J`` (:func:`jjt_factor`,
    ``jjt_damped`` its return value): a caller that factored J J^T for its own use (the wrench
    estimate of the teleoperation tick) does not factor it twice."""
    flags = jjt_damped
    e = np.empty(6)
    pose_error_into(p, R, p_ref, R_ref, gains[G_SE3] > 0.5, e)
    # twist J qd
    for r in range(6):
        v = 0.0
        for c in range(7):
            v += J[r, c] * qd[c]
        k = gains[G_K_LIN] if r < 3 else gains[G_K_ROT]
        d = gains[G_D_LIN] if r < 3 else gains[G_D_ROT]
        F_out[r] = k * e[r] - d * v  # eq. 3.1 with zero desired twist
    # null space: N tau0 = tau0 - J^T (J J^T)^-1 J tau0
    tau0 = np.empty(7)
    for c in range(7):
        tau0[c] = k_null[c] * (q0[c] - q[c]) - d_null[c] * qd[c]
    null_space_project(J, tau0, tau_null_out)
    rate = gains[G_RATE] * dt
    for c in range(7):
        s_task = 0.0
        for r in range(6):
            s_task += J[r, c] * F_out[r]
        tn = tau_null_out[c]
        t = s_task + tn + grav[c]  # eq. 3.6
        lo = tau_prev[c] - rate
        hi = tau_prev[c] + rate
        if t < lo:
            t = lo
            flags |= 2
        elif t > hi:
            t = hi
            flags |= 2
        lim = tau_limit[c]
        if t > lim:
            t = lim
            flags |= 4
        elif t < -lim:
            t = -lim
            flags |= 4
        tau_out[c] = t
    return flags


@njit
def interpolate_reference(ref_p, ref_q, cmd_p, cmd_q, max_lin_step, max_ang_step):  # pragma: no cover
    """Move the reference (position ``ref_p`` (3,), quaternion ``ref_q`` (4,), in place)
    towards the command by at most ``max_lin_step`` [m] along the straight line and
    ``max_ang_step`` [rad] along the slerp arc. Returns 1 if either step was limited."""
    limited = 0
    dx = cmd_p[0] - ref_p[0]
    dy = cmd_p[1] - ref_p[1]
    dz = cmd_p[2] - ref_p[2]
    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
    f = 1.0
    if dist > max_lin_step:
        f = max_lin_step / dist
        limited = 1
    ref_p[0] += f * dx
    ref_p[1] += f * dy
    ref_p[2] += f * dz
    dot = ref_q[0] * cmd_q[0] + ref_q[1] * cmd_q[1] + ref_q[2] * cmd_q[2] + ref_q[3] * cmd_q[3]
    sign = 1.0
    if dot < 0.0:
        dot = -dot
        sign = -1.0
    if dot > 1.0:
        dot = 1.0
    angle = 2.0 * math.acos(dot)  # rotation angle between the two orientations
    if angle < 1e-12:
        for i in range(4):
            ref_q[i] = sign * cmd_q[i]
        return limited
    frac = 1.0
    if angle > max_ang_step:
        frac = max_ang_step / angle
        limited = 1
    half = 0.5 * angle
    s = math.sin(half)
    wa = math.sin((1.0 - frac) * half) / s
    wb = math.sin(frac * half) / s
    n = 0.0
    for i in range(4):
        v = wa * ref_q[i] + wb * sign * cmd_q[i]
        ref_q[i] = v
        n += v * v
    n = math.sqrt(n)
    for i in range(4):
        ref_q[i] /= n
    return limited


# --------------------------------------------------------------------------------------------
# Python-level API
# --------------------------------------------------------------------------------------------


class ArmState(NamedTuple):
    """What the law needs from the robot at one tick (SI units, {W})."""

    q: np.ndarray  # (7,) [rad]
    qd: np.ndarray  # (7,) [rad/s]
    ee_pose: np.ndarray  # (4, 4) T_W_tcp
    jacobian: np.ndarray  # (6, 7) world-aligned, linear rows first
    gravity: np.ndarray  # (7,) g(q) [N m]


class ImpedanceOutput(NamedTuple):
    tau: np.ndarray  # (7,) commanded torque after rate limiting and saturation [N m]
    wrench: np.ndarray  # (6,) F_task [N, N m]
    tau_null: np.ndarray  # (7,) N(q) tau_0 [N m]
    singular: bool  # damping of (J J^T)^-1 was applied
    rate_limited: bool
    saturated: bool


def _finite(name: str, a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=float)
    if a.shape != shape:
        raise ParameterError(f"{name} must have shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ParameterError(f"{name} contains NaN or inf")
    return a


class ImpedanceController:
    """The law of eqs. 3.1-3.6 as a pure call: :meth:`torque` maps (state, reference,
    previous torque) to a command; no state is kept except preallocated buffers."""

    def __init__(self, gains: ImpedanceGains | None = None) -> None:
        self.gains = gains or ImpedanceGains.from_config()
        self._L = np.zeros((6, 6))

    def torque(self, state: ArmState, reference: np.ndarray, tau_prev: np.ndarray, dt: float = 0.001) -> ImpedanceOutput:
        """Torque for ``state`` and the reference pose ``reference`` (4, 4) in {W};
        ``tau_prev`` (7,) is the previous command (rate limit), ``dt`` the tick [s]."""
        T = _finite("ee_pose", state.ee_pose, (4, 4))
        Tr = _finite("reference", reference, (4, 4))
        J = _finite("jacobian", state.jacobian, (6, 7))
        g = self.gains
        tau = np.zeros(7)
        F = np.zeros(6)
        tn = np.zeros(7)
        flags = impedance_law(
            np.ascontiguousarray(T[:3, 3]), np.ascontiguousarray(T[:3, :3]), J,
            _finite("gravity", state.gravity, (7,)), _finite("q", state.q, (7,)), _finite("qd", state.qd, (7,)),
            np.ascontiguousarray(Tr[:3, 3]), np.ascontiguousarray(Tr[:3, :3]), g.packed, g.q0, g.null_stiffness,
            g.null_damping, g.torque_limits, _finite("tau_prev", tau_prev, (7,)), float(dt), self._L, tau, F, tn,
        )
        return ImpedanceOutput(tau, F, tn, bool(flags & 1), bool(flags & 2), bool(flags & 4))
