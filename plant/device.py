"""The virtual haptic device for simulation (thesis 4.1.2 eq. 4.3, 3.2.3).

A sigma.7-like handle with its own dynamics in the device frame {H}, pushed by the operator's
wrench ``u_h`` and the rendered wrench ``W`` (:mod:`teleonudge.plant.haptic`)::

    m_h a_h   = u_h + F_render - D_h v_h + F_wall            (eq. 4.3; the coupling spring
    I_h dw_h  = tau_h + tau_render - D_r w_h + tau_wall        K_h (x_h - x_v) is in F_render)

integrated at the control rate with semi-implicit Euler (velocity first, then position; the
orientation by the exponential map of the angular velocity, world-frame increments).

The **workspace** is the sigma.7's: translations inside a cylinder of radius
``workspace_radius`` and half-height ``workspace_half_height`` about the device origin, and
rotations within ``max_rotation`` of the centre orientation, enforced by stiff, damped
mechanical stops (``F_wall``, ``tau_wall``) — the operator feels them as hard limits.

**The operator's hand.** An operator model that applies forces only (the 3-DoF follower) holds
the handle's orientation with a passive wrist impedance ``tau_h = k_w log(R_grip R_h^T) -
d_w w_h`` (``wrist_stiffness``, ``wrist_damping``; the grip orientation is the handle's at
engagement). Scripted operators set torques directly (wrist gains 0).

**Handshake.** In the handshake the device servoes its handle to the origin with
``centering_stiffness`` / ``centering_damping`` (the real sigma.7 does this with its motors).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from teleonudge.models.config import ParameterError, load_section, packaged_config_path, require_nonnegative, require_positive

from ._jit import njit

__all__ = ["DeviceConfig", "device_step", "VirtualHapticDevice", "D_STATE"]

# state layout: position (3) | velocity (3) | quaternion (4) | angular velocity (3)
D_P, D_V, D_Q, D_W = 0, 3, 6, 10
D_STATE = 13
# packed parameter layout
(P_MASS, P_INERTIA, P_DAMP, P_ADAMP, P_RADIUS, P_HALFH, P_WALL_K, P_WALL_D, P_ROTMAX, P_RWALL_K, P_RWALL_D,
 P_WRIST_K, P_WRIST_D, P_CENTER_K, P_CENTER_D, P_CENTER_KR, P_CENTER_DR) = range(17)
N_DEVICE = 17


@dataclasses.dataclass(frozen=True)
class DeviceConfig:
    """Virtual sigma.7 (``[device]`` of ``configs/plant/haptic.toml``)."""

    mass: float = 0.5  # m_h [kg] (handle + the operator's hand as the follower model assumes)
    inertia: float = 0.01  # I_h [kg m^2]
    damping: float = 2.0  # D_h device friction [N s/m]
    angular_damping: float = 0.05  # [N m s/rad]
    workspace_radius: float = 0.095  # sigma.7: diameter 190 mm [m]
    workspace_half_height: float = 0.065  # sigma.7: height 130 mm [m]
    wall_stiffness: float = 3000.0  # mechanical stop [N/m]
    wall_damping: float = 30.0  # [N s/m]
    max_rotation: float = 1.2  # [rad] from the centre orientation
    rotation_wall_stiffness: float = 5.0  # [N m/rad]
    rotation_wall_damping: float = 0.1  # [N m s/rad]
    wrist_stiffness: float = 0.5  # operator's passive wrist [N m/rad]
    wrist_damping: float = 0.02  # [N m s/rad]
    centering_stiffness: float = 200.0  # handshake servo [N/m]
    centering_damping: float = 15.0  # [N s/m]
    centering_angular_stiffness: float = 1.0  # [N m/rad]
    centering_angular_damping: float = 0.05  # [N m s/rad]

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            require_nonnegative(f.name, getattr(self, f.name))
        for name in ("mass", "inertia", "workspace_radius", "workspace_half_height", "max_rotation"):
            require_positive(name, getattr(self, name))

    @classmethod
    def from_config(cls, source: str | Path | None = None) -> DeviceConfig:
        return load_section(cls, packaged_config_path("plant/haptic") if source is None else source, "device")

    def packed(self) -> np.ndarray:
        p = np.array([self.mass, self.inertia, self.damping, self.angular_damping, self.workspace_radius,
                      self.workspace_half_height, self.wall_stiffness, self.wall_damping, self.max_rotation,
                      self.rotation_wall_stiffness, self.rotation_wall_damping, self.wrist_stiffness, self.wrist_damping,
                      self.centering_stiffness, self.centering_damping, self.centering_angular_stiffness,
                      self.centering_angular_damping], dtype=float)
        assert p.shape == (N_DEVICE,)
        p.setflags(write=False)
        return p


@njit
def _quat_log(q, out):  # pragma: no cover - compiled
    """Rotation vector of a unit quaternion (angle in [0, pi])."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        out[0], out[1], out[2] = 2.0 * x, 2.0 * y, 2.0 * z
        return
    th = 2.0 * math.atan2(s, w)
    out[0], out[1], out[2] = th * x / s, th * y / s, th * z / s


@njit
def _quat_err(qa, qb, out):  # pragma: no cover - compiled
    """log(R(qa) R(qb)^T): rotation vector (world) taking qb to qa."""
    # qa * conj(qb)
    w1, x1, y1, z1 = qa[0], qa[1], qa[2], qa[3]
    w2, x2, y2, z2 = qb[0], -qb[1], -qb[2], -qb[3]
    r = np.empty(4)
    r[0] = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    r[1] = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    r[2] = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    r[3] = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    _quat_log(r, out)


@njit
def device_step(state, render, operator, params, mode, grip_q, dt, wall_out):  # pragma: no cover - compiled
    """Advance the handle ``state`` (13,) by ``dt`` under the rendered wrench ``render`` (6,)
    and the operator's wrench ``operator`` (6,), in {H}. ``mode`` 1 = handshake (centering
    servo replaces the rendered wrench). ``grip_q`` (4,) the grip orientation of the passive
    wrist. Writes the mechanical-stop wrench into ``wall_out`` (6,)."""
    F = np.empty(6)
    for i in range(6):
        F[i] = operator[i] + render[i]
    # passive wrist of the operator
    e = np.empty(3)
    _quat_err(grip_q, state[D_Q:D_Q + 4], e)
    for i in range(3):
        F[3 + i] += params[P_WRIST_K] * e[i] - params[P_WRIST_D] * state[D_W + i]
    if mode == 1:  # handshake: the device servoes its handle to the origin
        c0 = np.zeros(4)
        c0[0] = 1.0
        _quat_err(c0, state[D_Q:D_Q + 4], e)
        for i in range(3):
            F[i] = operator[i] - params[P_CENTER_K] * state[D_P + i] - params[P_CENTER_D] * state[D_V + i]
            F[3 + i] = operator[3 + i] + params[P_CENTER_KR] * e[i] - params[P_CENTER_DR] * state[D_W + i]
    # mechanical stops: cylinder of the translational workspace
    for i in range(6):
        wall_out[i] = 0.0
    x, y, z = state[D_P], state[D_P + 1], state[D_P + 2]
    r = math.sqrt(x * x + y * y)
    if r > params[P_RADIUS]:
        nx, ny = x / r, y / r
        vr = state[D_V] * nx + state[D_V + 1] * ny
        fr = -params[P_WALL_K] * (r - params[P_RADIUS]) - params[P_WALL_D] * vr
        if fr > 0.0:
            fr = 0.0  # a stop pushes, never pulls
        wall_out[0] += fr * nx
        wall_out[1] += fr * ny
    h = params[P_HALFH]
    if z > h or z < -h:
        sgn = 1.0 if z > 0.0 else -1.0
        fz = -params[P_WALL_K] * (abs(z) - h) - params[P_WALL_D] * sgn * state[D_V + 2]
        if fz > 0.0:
            fz = 0.0
        wall_out[2] += sgn * fz
    # rotation stop
    c = np.zeros(4)
    c[0] = 1.0
    _quat_err(state[D_Q:D_Q + 4], c, e)  # rotation of the handle from the centre
    th = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    if th > params[P_ROTMAX]:
        wdot = (state[D_W] * e[0] + state[D_W + 1] * e[1] + state[D_W + 2] * e[2]) / th
        tr = -params[P_RWALL_K] * (th - params[P_ROTMAX]) - params[P_RWALL_D] * wdot
        if tr > 0.0:
            tr = 0.0
        for i in range(3):
            wall_out[3 + i] += tr * e[i] / th
    # dynamics (eq. 4.3), semi-implicit Euler
    m, inertia = params[P_MASS], params[P_INERTIA]
    for i in range(3):
        a = (F[i] + wall_out[i] - params[P_DAMP] * state[D_V + i]) / m
        state[D_V + i] += dt * a
        state[D_P + i] += dt * state[D_V + i]
        al = (F[3 + i] + wall_out[3 + i] - params[P_ADAMP] * state[D_W + i]) / inertia
        state[D_W + i] += dt * al
    # q <- exp(w dt) * q
    wx, wy, wz = state[D_W] * dt, state[D_W + 1] * dt, state[D_W + 2] * dt
    ang = math.sqrt(wx * wx + wy * wy + wz * wz)
    if ang > 1e-15:
        s = math.sin(0.5 * ang) / ang
        dw, dx, dy, dz = math.cos(0.5 * ang), wx * s, wy * s, wz * s
        q0, q1, q2, q3 = state[D_Q], state[D_Q + 1], state[D_Q + 2], state[D_Q + 3]
        n0 = dw * q0 - dx * q1 - dy * q2 - dz * q3
        n1 = dw * q1 + dx * q0 + dy * q3 - dz * q2
        n2 = dw * q2 - dx * q3 + dy * q0 + dz * q1
        n3 = dw * q3 + dx * q2 - dy * q1 + dz * q0
        n = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2 + n3 * n3)
        state[D_Q], state[D_Q + 1], state[D_Q + 2], state[D_Q + 3] = n0 / n, n1 / n, n2 / n, n3 / n


class VirtualHapticDevice:
    """Stateful handle for Python callers (tests, a stand-alone device process): ``step``
    advances one tick; ``position``/``velocity``/``orientation``/``angular_velocity``."""

    def __init__(self, config: DeviceConfig | None = None) -> None:
        self.config = config or DeviceConfig.from_config()
        self.params = self.config.packed()
        self.state = np.zeros(D_STATE)
        self.state[D_Q] = 1.0
        self.grip = np.array([1.0, 0.0, 0.0, 0.0])
        self.wall = np.zeros(6)

    def reset(self, position: np.ndarray | None = None) -> None:
        self.state[:] = 0.0
        self.state[D_Q] = 1.0
        if position is not None:
            self.state[D_P:D_P + 3] = position

    def step(self, render: np.ndarray, operator: np.ndarray, dt: float, handshake: bool = False) -> None:
        r = np.ascontiguousarray(render, dtype=float)
        o = np.ascontiguousarray(operator, dtype=float)
        if r.shape != (6,) or o.shape != (6,) or not (np.isfinite(r).all() and np.isfinite(o).all()):
            raise ParameterError("render and operator wrenches must be 6 finite values (force N, torque N m)")
        device_step(self.state, r, o, self.params, 1 if handshake else 0, self.grip, float(dt), self.wall)

    @property
    def position(self) -> np.ndarray:
        return self.state[D_P:D_P + 3].copy()

    @property
    def velocity(self) -> np.ndarray:
        return self.state[D_V:D_V + 3].copy()

    @property
    def orientation(self) -> np.ndarray:
        return self.state[D_Q:D_Q + 4].copy()

    @property
    def angular_velocity(self) -> np.ndarray:
        return self.state[D_W:D_W + 3].copy()
