"""The teleoperation model of thesis 4.1.2 (eqs. 4.3–4.5): a haptic handle and a Cartesian
impedance-controlled robot, coupled through a delayed communication channel.

Continuous dynamics, per Cartesian axis group (translation; rotation with small angles for
6-DoF), in the handle frame {H} and the robot base frame {B}::

    M_h a_h = u_h - D_h v_h - K_h x_h                       device friction, centering spring
              - k_c (x_h - x_v) - d_c v_h                   rendered coupling (eq. 4.3, 3.2.3)
              + F_g(x_t - x_h; s_g)                          guidance (smooth saturating potential)
              - s_hap d_res v_h                              resistive damping
              + c_fb R^T F_e(x_r')                           contact force rendered at the handle
              + g_ins k_ins R^T lateral(F_e(x_r'))           insertion helper
    M_r a_r = -K_r (x_r - x_cmd) - D_r v_r + F_env(x_r, v_r)  robot impedance (eq. 4.4) + contact

    x_cmd = s_ws R x_h' + p         command from the delayed handle pose x_h' = x_h(t - tau_c)
    x_v   = R^T (x_r' - p) / s_ws   delayed robot pose x_r' = x_r(t - tau_c) in handle coordinates

with R = R_BH and p = p_BH the fixed handle->robot transform, and x_t the target mapped into
handle coordinates. The coupling damping acts on the handle's *own* velocity (3.2.3).

Discretisation (eq. 4.5, x_{k+1} = f_d(x_k, u_k, theta) + w_k):

- The channel is sampled at dt and each direction delays by d = tau_c/dt whole steps, as an
  exact shift register in the state: over step k the robot tracks x_h[k-d] and the handle feels
  x_r[k-d] (held). With d = 0 the coupling is continuous.
- Exact zero-order hold where the model is linear (free space, linear guidance): the per-axis
  exponential is written symbolically (scaling and squaring of a Taylor polynomial,
  :func:`~teleonudge.models.symbolic.expm_taylor`), so Jacobians w.r.t. the assistance
  parameters are exact too; RK4 with sub-steps where it is not.

State layout (:class:`StateLayout`, addressable by name)::

    handle_position (n) | handle_velocity (n) | robot_position (n) | robot_velocity (n)
    | handle_history (d*n: x_h[k-1], ..., x_h[k-d]) | robot_history (d*n: x_r[k-1], ..., x_r[k-d])

Input u = u_h, the human wrench on the handle (n). Parameters theta (:data:`THETA_FIELDS`) =
(s_g, s_ws, s_hap, insertion_helper_gain, target (n) in {B}).

Process noise w_k (eq. 4.5): white force noise of PSD q_h on the handle and q_r on the robot,
discretised exactly over a step (Van Loan) for the free-space linear part at the current
theta; the shift registers are noise-free (see :meth:`TeleopModel.process_noise_cov`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg

from .params import TeleopParams, damping_from_ratio
from .symbolic import CasadiOps, CompiledFunction, NumpyOps, Ops, expm_squarings, expm_taylor
from .vocabulary import ASSIST_FIELDS, AssistParams, AssistRanges

__all__ = ["AXIS_NAMES", "THETA_FIELDS", "StateLayout", "TeleopModel"]

AXIS_NAMES: dict[int, tuple[str, ...]] = {
    1: ("x",),
    3: ("x", "y", "z"),
    6: ("x", "y", "z", "rx", "ry", "rz"),
}

#: Parameter vector layout: the assistance parameters, then the target (n) in the robot frame.
THETA_FIELDS: tuple[str, ...] = ASSIST_FIELDS + ("target",)


@dataclasses.dataclass(frozen=True)
class StateLayout:
    """Where each named block of the teleoperation state lives (see the module docstring)."""

    dof: int
    delay_steps: int

    @functools.cached_property
    def blocks(self) -> dict[str, slice]:
        n, d = self.dof, self.delay_steps
        sizes = [
            ("handle_position", n),
            ("handle_velocity", n),
            ("robot_position", n),
            ("robot_velocity", n),
            ("handle_history", d * n),
            ("robot_history", d * n),
        ]
        out, i = {}, 0
        for name, s in sizes:
            out[name] = slice(i, i + s)
            i += s
        return out

    @property
    def size(self) -> int:
        return 4 * self.dof + 2 * self.delay_steps * self.dof

    def __getitem__(self, name: str) -> slice:
        try:
            return self.blocks[name]
        except KeyError:
            raise KeyError(f"unknown state block {name!r}; blocks: {list(self.blocks)}") from None

    def index(self, name: str, axis: str | int = 0, lag: int = 1) -> int:
        """Index of one component, e.g. ``index("robot_position", "z")`` or
        ``index("handle_history", "x", lag=2)`` for x_h[k-2]."""
        axes = AXIS_NAMES[self.dof]
        a = axes.index(axis) if isinstance(axis, str) else int(axis)
        if not 0 <= a < self.dof:
            raise KeyError(f"axis {axis!r} not in {axes}")
        block = self[name]
        if name.endswith("history"):
            if not 1 <= lag <= self.delay_steps:
                raise KeyError(f"lag {lag} outside 1..{self.delay_steps}")
            return block.start + (lag - 1) * self.dof + a
        return block.start + a

    def names(self) -> tuple[str, ...]:
        """One label per state component, e.g. ``robot_position.z``, ``handle_history[2].x``."""
        axes = AXIS_NAMES[self.dof]
        out: list[str] = []
        for name in ("handle_position", "handle_velocity", "robot_position", "robot_velocity"):
            out += [f"{name}.{a}" for a in axes]
        for name in ("handle_history", "robot_history"):
            for lag in range(1, self.delay_steps + 1):
                out += [f"{name}[{lag}].{a}" for a in axes]
        return tuple(out)


@dataclasses.dataclass(frozen=True)
class _AxisConstants:
    """Per-axis numeric constants (length-n arrays; translational then rotational values)."""

    handle_mass: np.ndarray
    handle_damping: np.ndarray
    handle_stiffness: np.ndarray
    coupling_stiffness: np.ndarray
    coupling_damping: np.ndarray
    guidance_stiffness: np.ndarray
    resist_damping: np.ndarray
    robot_mass: np.ndarray
    robot_stiffness: np.ndarray
    robot_damping: np.ndarray
    handle_noise_psd: np.ndarray
    robot_noise_psd: np.ndarray


def _axis_constants(p: TeleopParams) -> _AxisConstants:
    n = p.dof
    lin = min(n, 3)
    ang = n - lin

    def per_axis(linear: float, angular: float) -> np.ndarray:
        return np.array([linear] * lin + [angular] * ang, dtype=float)

    h, r, c = p.handle, p.robot, p.coupling
    return _AxisConstants(
        handle_mass=per_axis(h.mass, h.inertia),
        handle_damping=per_axis(h.damping, h.angular_damping),
        handle_stiffness=per_axis(h.stiffness, h.angular_stiffness),
        coupling_stiffness=per_axis(c.stiffness, c.angular_stiffness),
        coupling_damping=per_axis(
            damping_from_ratio(c.stiffness, h.mass, c.damping_ratio),
            damping_from_ratio(c.angular_stiffness, h.inertia, c.angular_damping_ratio),
        ),
        guidance_stiffness=per_axis(p.guidance.stiffness, p.guidance.angular_stiffness),
        resist_damping=per_axis(p.resistance.damping, p.resistance.angular_damping),
        robot_mass=per_axis(r.mass, r.inertia),
        robot_stiffness=per_axis(r.stiffness, r.angular_stiffness),
        robot_damping=per_axis(r.damping, r.angular_damping),
        handle_noise_psd=per_axis(p.process_noise.handle_force_psd, p.process_noise.handle_torque_psd),
        robot_noise_psd=per_axis(p.process_noise.robot_force_psd, p.process_noise.robot_torque_psd),
    )


class TeleopModel:
    """The discrete teleoperation model f_d(x, u, theta) with CasADi Functions, exact Jacobians
    and a batched numpy path. Build one per :class:`TeleopParams`."""

    def __init__(self, params: TeleopParams) -> None:
        self.params = params
        self.layout = StateLayout(params.dof, params.delay_steps)
        self.n = params.dof
        self.d = params.delay_steps
        self.nx = self.layout.size
        self.nu = self.n
        self.ntheta = len(ASSIST_FIELDS) + self.n
        self.method = params.method
        self._k = _axis_constants(params)
        self._rot = params.axis_rotation()
        self._offset = params.axis_offset()
        self._groups = self._axis_groups()
        self._squarings = self._choose_squarings()
        self._cas = CasadiOps()
        self._np = NumpyOps()
        self._build_casadi()

    # ------------------------------------------------------------------------------------
    # parameter vectors
    # ------------------------------------------------------------------------------------

    def theta(self, assist: AssistParams | None = None, target: Sequence[float] | None = None) -> np.ndarray:
        """theta = (s_g, s_ws, s_hap, insertion gain, target) from an AssistParams and a target."""
        assist = assist if assist is not None else AssistParams()
        tgt = np.zeros(self.n) if target is None else np.asarray(target, dtype=float).reshape(-1)
        if tgt.shape != (self.n,):
            raise ValueError(f"target must have {self.n} entries, got {tgt.size}")
        return np.concatenate([assist.as_vector(), tgt])

    def theta_slices(self) -> dict[str, slice]:
        out = {name: slice(i, i + 1) for i, name in enumerate(ASSIST_FIELDS)}
        out["target"] = slice(len(ASSIST_FIELDS), self.ntheta)
        return out

    # ------------------------------------------------------------------------------------
    # the model expressions (written once, evaluated by CasadiOps and NumpyOps)
    # ------------------------------------------------------------------------------------

    def _axis_groups(self) -> list[tuple[int, int]]:
        n = self.n
        return [(0, min(n, 3))] + ([(3, 6)] if n == 6 else [])

    def _split_theta(self, ops: Ops, theta: Any) -> tuple[Any, Any, Any, Any, Any]:
        s_g, s_ws, s_hap, g_ins, target = ops.split(theta, [1, 1, 1, 1, self.n])
        return s_g, s_ws, s_hap, g_ins, target

    def _guidance_force(self, ops: Ops, s_g: Any, err: Any) -> Any:
        """F_g = s_g k_g e / sqrt(1 + |e|^2/e_sat^2) per axis group: minus the gradient of
        V = s_g k_g e_sat^2 (sqrt(1 + |e|^2/e_sat^2) - 1)."""
        g = self.params.guidance
        sats = [g.saturation_distance, g.angular_saturation]
        parts = []
        for gi, (lo, hi) in enumerate(self._groups):
            e = ops.split(err, [lo, hi - lo, self.n - hi])[1]
            k = ops.const(self._k.guidance_stiffness[lo:hi], e)
            if math.isinf(sats[gi]):
                parts.append(s_g * k * e)
            else:
                parts.append(s_g * k * e / ops.sqrt(1.0 + ops.sumsq(e) / sats[gi] ** 2))
        return ops.concat(parts)

    def _guidance_potentials(self, ops: Ops, s_g: Any, err: Any) -> list[Any]:
        """Per axis group: V_g = s_g k_g e_sat^2 (sqrt(1 + |e|^2/e_sat^2) - 1) (or 0.5 s_g k_g |e|^2)."""
        g = self.params.guidance
        sats = [g.saturation_distance, g.angular_saturation]
        out = []
        for gi, (lo, hi) in enumerate(self._groups):
            e = ops.split(err, [lo, hi - lo, self.n - hi])[1]
            k = float(self._k.guidance_stiffness[lo])  # isotropic within a group
            if math.isinf(sats[gi]):
                out.append(0.5 * s_g * k * ops.sumsq(e))
            else:
                es = sats[gi]
                out.append(s_g * k * es**2 * (ops.sqrt(1.0 + ops.sumsq(e) / es**2) - 1.0))
        return out

    def _scale(self, ops: Ops, s_ws: Any, like: Any) -> Any:
        """Workspace scaling per axis: s_ws on translation, 1 on rotation (6-DoF)."""
        if self.n == 6:
            return ops.concat([s_ws, s_ws, s_ws, 1.0 + 0.0 * s_ws, 1.0 + 0.0 * s_ws, 1.0 + 0.0 * s_ws])
        return s_ws

    def _group_scale(self, s_ws: Any, lo: int) -> Any:
        return s_ws if lo < 3 else 1.0 + 0.0 * s_ws

    def _translation(self, ops: Ops, v: Any) -> Any:
        return ops.split(v, [min(self.n, 3), self.n - min(self.n, 3)])[0]

    def _pad_translation(self, ops: Ops, f: Any, like: Any) -> Any:
        if self.n == 6:
            return ops.concat([f, ops.zeros(3, like)])
        return f

    def _contact(self, ops: Ops, pos: Any, vel: Any | None) -> tuple[Any, Any]:
        """Contact of the tool point with the environment, as (spring force, potential):
        the spring force is minus the gradient of the potential, so contact is passive; the
        damping force (if ``vel`` is given) is added to the first output.

        Each primitive's potential is 0.5 k softplus(penetration, w)^2 with k the contact
        stiffness and w the smoothing width; see :class:`~teleonudge.models.params`.
        """
        env = self.params.environment
        c = self.params.contact
        k = c.stiffness
        w = c.smoothing
        d_e = damping_from_ratio(c.stiffness, self.params.robot.mass, c.damping_ratio)
        p = self._translation(ops, pos)
        v = self._translation(ops, vel) if vel is not None else None
        m = min(self.n, 3)
        force = ops.zeros(m, p)
        potential = 0.0 * ops.component(p, 0)

        def unit(i: int) -> np.ndarray:
            e = np.zeros(m)
            e[i] = 1.0
            return e

        for plane in env.planes:
            normal = np.asarray(plane.normal[:m], dtype=float)
            pen = plane.offset - self._dot_const(ops, p, normal)
            sp = ops.softplus(pen, w)
            gate = ops.sigmoid(pen / w)
            nvec = ops.const(normal, p)
            force = force + k * sp * gate * nvec
            potential = potential + 0.5 * k * sp * sp
            if v is not None:
                force = force - d_e * gate * self._dot_const(ops, v, normal) * nvec
        for hole in env.holes:
            px, py, pz = (ops.component(p, i) for i in range(3))
            dx, dy = px - hole.center[0], py - hole.center[1]
            rho = ops.sqrt(dx * dx + dy * dy + w * w)  # smooth radial distance from the axis
            ez = ops.const(unit(2), p)
            radial = ops.concat([dx / rho, dy / rho, 0.0 * pz])
            # The solid around the hole is {z < top and rho > clearance}; a point inside it
            # penetrates by the distance to its nearest exit, up (top - z) or radially inwards
            # (rho - clearance), taken as a smooth minimum so that the rim is rounded over w.
            up, inward = hole.top - pz, rho - hole.clearance
            pen = ops.softmin(up, inward, w)
            lam = ops.sigmoid((inward - up) / w)  # d pen / d up; 1 - lam = d pen / d inward
            normal = lam * ez - (1.0 - lam) * radial  # -grad pen: the way out of the solid
            sp = ops.softplus(pen, w)
            gate = ops.sigmoid(pen / w)
            force = force + k * sp * gate * normal
            potential = potential + 0.5 * k * sp * sp
            # the bottom of the hole
            bottom = hole.top - hole.depth
            sp_b = ops.softplus(bottom - pz, w)
            sg_b = ops.sigmoid((bottom - pz) / w)
            force = force + k * sp_b * sg_b * ez
            potential = potential + 0.5 * k * sp_b * sp_b
            if v is not None:
                vn = self._dot_vec(ops, v, normal)
                force = force - d_e * gate * vn * normal - d_e * sg_b * ops.component(v, 2) * ez
        return self._pad_translation(ops, force, pos), potential

    @staticmethod
    def _dot_const(ops: Ops, v: Any, c: np.ndarray) -> Any:
        total = 0.0
        for i, ci in enumerate(c):
            if ci != 0.0:
                total = total + float(ci) * ops.component(v, i)
        return total

    @staticmethod
    def _dot_vec(ops: Ops, a: Any, b: Any) -> Any:
        return sum(ops.component(a, i) * ops.component(b, i) for i in range(3))

    def _lateral(self, ops: Ops, f: Any) -> Any:
        """The part of a contact force perpendicular to the robot z axis (hole axis)."""
        if self.n == 1:
            return 0.0 * f
        fx, fy = ops.component(f, 0), ops.component(f, 1)
        lat = ops.concat([fx, fy, 0.0 * fx])
        return self._pad_translation(ops, lat, f)

    def _sources(self, ops: Ops, z: Any, hist_h: Any, hist_r: Any) -> tuple[Any, Any]:
        """The handle and robot poses the channel delivers over this step: x_h[k-d], x_r[k-d]."""
        x_h, _, x_r, _ = ops.split(z, [self.n] * 4)
        if self.d == 0:
            return x_h, x_r
        last = (self.d - 1) * self.n
        return ops.split(hist_h, [last, self.n])[1], ops.split(hist_r, [last, self.n])[1]

    def _forces(self, ops: Ops, z: Any, u: Any, xh_src: Any, xr_src: Any, theta: Any) -> dict[str, Any]:
        """All forces of the continuous dynamics at plant state z (module docstring)."""
        k = self._k
        x_h, v_h, x_r, v_r = ops.split(z, [self.n] * 4)
        s_g, s_ws, s_hap, g_ins, target = self._split_theta(ops, theta)
        rot, rot_t, off = self._rot, self._rot.T, self._offset
        c = lambda a: ops.const(a, x_h)  # noqa: E731
        scale = self._scale(ops, s_ws, x_h)
        x_cmd = scale * ops.rotate(rot, xh_src) + c(off)
        x_v = ops.rotate(rot_t, xr_src - c(off)) / scale
        x_t_h = ops.rotate(rot_t, target - c(off)) / scale
        f_env, _ = self._contact(ops, x_r, v_r)
        f_env_seen, _ = self._contact(ops, xr_src, None)  # spring part at the delayed pose
        cp = self.params.contact
        forces = {
            "human": u,
            "device": -c(k.handle_damping) * v_h - c(k.handle_stiffness) * x_h,
            "coupling": -c(k.coupling_stiffness) * (x_h - x_v) - c(k.coupling_damping) * v_h,
            "guidance": self._guidance_force(ops, s_g, x_t_h - x_h),
            "resistance": -s_hap * c(k.resist_damping) * v_h,
            "contact_feedback": cp.feedback_gain * ops.rotate(rot_t, f_env_seen),
            "insertion_helper": g_ins * cp.insertion_gain * ops.rotate(rot_t, self._lateral(ops, f_env_seen)),
            "robot_impedance": -c(k.robot_stiffness) * (x_r - x_cmd) - c(k.robot_damping) * v_r,
            "environment": f_env,
            "robot_command": x_cmd,
        }
        return forces

    def _rhs(self, ops: Ops, z: Any, u: Any, hist_h: Any, hist_r: Any, theta: Any) -> Any:
        """dz/dt of the plant part (handle and robot) with the channel samples held."""
        xh_src, xr_src = self._sources(ops, z, hist_h, hist_r)
        return self._rhs_from_sources(ops, z, u, xh_src, xr_src, theta)

    def _rhs_from_sources(self, ops: Ops, z: Any, u: Any, xh_src: Any, xr_src: Any, theta: Any) -> Any:
        k = self._k
        if self.d == 0:  # continuous coupling: the "delivered" poses are the current ones
            x_h, _, x_r, _ = ops.split(z, [self.n] * 4)
            xh_src, xr_src = x_h, x_r
        f = self._forces(ops, z, u, xh_src, xr_src, theta)
        _, v_h, _, v_r = ops.split(z, [self.n] * 4)
        handle_total = (
            f["human"] + f["device"] + f["coupling"] + f["guidance"] + f["resistance"]
            + f["contact_feedback"] + f["insertion_helper"]
        )
        a_h = handle_total / ops.const(k.handle_mass, z)
        a_r = (f["robot_impedance"] + f["environment"]) / ops.const(k.robot_mass, z)
        return ops.concat([v_h, a_h, v_r, a_r])

    def _rk4(self, ops: Ops, z: Any, u: Any, hist_h: Any, hist_r: Any, theta: Any) -> Any:
        xh_src, xr_src = self._sources(ops, z, hist_h, hist_r)
        m = self.params.rk4_substeps
        h = self.params.dt / m
        for _ in range(m):
            k1 = self._rhs_from_sources(ops, z, u, xh_src, xr_src, theta)
            k2 = self._rhs_from_sources(ops, z + 0.5 * h * k1, u, xh_src, xr_src, theta)
            k3 = self._rhs_from_sources(ops, z + 0.5 * h * k2, u, xh_src, xr_src, theta)
            k4 = self._rhs_from_sources(ops, z + h * k3, u, xh_src, xr_src, theta)
            z = z + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return z

    # ---- exact zero-order hold for the linear model -------------------------------------

    def _zoh_blocks(self, ops: Ops, theta: Any, group: tuple[int, int]) -> Any:
        """Per-axis exact discretisation matrices of one axis group.

        d >= 1: the handle and robot are decoupled within a step; the handle's 2x2 system
        [x_h, v_h] with force input depends on (s_g, s_hap): returns exp([[A, b], [0, 0]] dt)
        (3x3). The robot's block is numeric (:meth:`_robot_zoh`).
        d = 0: the coupled 4x4 system in handle-aligned coordinates (x_h, v_h, y, w) with
        y = R^T (x_r - p), w = R^T v_r and one handle force input: 5x5 exponential.
        """
        k = self._k
        lo = group[0]
        s_g, s_ws, s_hap, _, _ = self._split_theta(ops, theta)
        s_ws = self._group_scale(s_ws, lo)
        m_h, m_r = k.handle_mass[lo], k.robot_mass[lo]
        k_eff = k.handle_stiffness[lo] + k.coupling_stiffness[lo] + s_g * k.guidance_stiffness[lo]
        d_eff = k.handle_damping[lo] + k.coupling_damping[lo] + s_hap * k.resist_damping[lo]
        dt = self.params.dt
        zero = 0.0 * s_g
        if self.d >= 1:
            rows = [
                [zero, zero + dt, zero],
                [-k_eff / m_h * dt, -d_eff / m_h * dt, zero + dt / m_h],
                [zero, zero, zero],
            ]
        else:
            k_r, d_r, k_c = k.robot_stiffness[lo], k.robot_damping[lo], k.coupling_stiffness[lo]
            rows = [
                [zero, zero + dt, zero, zero, zero],
                [-k_eff / m_h * dt, -d_eff / m_h * dt, k_c / (s_ws * m_h) * dt, zero, zero + dt / m_h],
                [zero, zero, zero, zero + dt, zero],
                [k_r * s_ws / m_r * dt, zero, zero - k_r / m_r * dt, zero - d_r / m_r * dt, zero],
                [zero, zero, zero, zero, zero],
            ]
        mat = ops.matrix(rows, s_g)
        return expm_taylor(ops, mat, self._squarings, like=s_g)

    def _zoh_blocks_cached(self, ops: Ops, theta: Any, group: tuple[int, int]) -> Any:
        """:meth:`_zoh_blocks`, memoised for numpy batches: rollouts keep theta fixed, and the
        exponential is most of a batched ZOH step's cost. The symbolic path is built once."""
        if not isinstance(ops, NumpyOps):
            return self._zoh_blocks(ops, theta, group)
        cache = self.__dict__.setdefault("_zoh_cache", {})
        hit = cache.get(group)
        if hit is not None and hit[0].shape == theta.shape and np.array_equal(hit[0], theta):
            return hit[1]
        blocks = self._zoh_blocks(ops, theta, group)
        cache[group] = (np.array(theta, copy=True), blocks)
        return blocks

    @functools.cached_property
    def _robot_zoh(self) -> list[np.ndarray]:
        """Robot per-axis exp([[A_r, b], [0, 0]] dt) (3x3, numeric) for each axis group, d >= 1."""
        out = []
        for lo, _ in self._groups:
            k = self._k
            m_r = k.robot_mass[lo]
            a = np.array(
                [[0.0, 1.0, 0.0], [-k.robot_stiffness[lo] / m_r, -k.robot_damping[lo] / m_r, 1.0 / m_r], [0, 0, 0]]
            )
            out.append(scipy.linalg.expm(a * self.params.dt))
        return out

    def _zoh(self, ops: Ops, z: Any, u: Any, hist_h: Any, hist_r: Any, theta: Any) -> Any:
        k = self._k
        x_h, v_h, x_r, v_r = ops.split(z, [self.n] * 4)
        xh_src, xr_src = self._sources(ops, z, hist_h, hist_r)
        s_g, s_ws, _, _, target = self._split_theta(ops, theta)
        rot, rot_t, off = self._rot, self._rot.T, self._offset
        c = lambda a: ops.const(a, x_h)  # noqa: E731
        scale = self._scale(ops, s_ws, x_h)
        x_t_h = ops.rotate(rot_t, target - c(off)) / scale
        out_xh, out_vh, out_xr, out_vr = [], [], [], []
        for gi, (lo, hi) in enumerate(self._groups):
            sel = lambda v: ops.split(v, [lo, hi - lo, self.n - hi])[1]  # noqa: E731
            e = self._zoh_blocks_cached(ops, theta, (lo, hi))
            kg = float(k.guidance_stiffness[lo])
            if self.d >= 1:
                x_v = ops.rotate(rot_t, xr_src - c(off)) / scale
                f_h = sel(u) + float(k.coupling_stiffness[lo]) * sel(x_v) + s_g * kg * sel(x_t_h)
                xh, vh = sel(x_h), sel(v_h)
                out_xh.append(ops.entry(e, 0, 0) * xh + ops.entry(e, 0, 1) * vh + ops.entry(e, 0, 2) * f_h)
                out_vh.append(ops.entry(e, 1, 0) * xh + ops.entry(e, 1, 1) * vh + ops.entry(e, 1, 2) * f_h)
                er = self._robot_zoh[gi]
                x_cmd = scale * ops.rotate(rot, xh_src) + c(off)
                f_r = float(k.robot_stiffness[lo]) * sel(x_cmd)
                xr, vr = sel(x_r), sel(v_r)
                out_xr.append(er[0, 0] * xr + er[0, 1] * vr + er[0, 2] * f_r)
                out_vr.append(er[1, 0] * xr + er[1, 1] * vr + er[1, 2] * f_r)
            else:
                # handle-aligned robot coordinates of this group
                y = sel(ops.rotate(rot_t, x_r - c(off)))
                w = sel(ops.rotate(rot_t, v_r))
                f_h = sel(u) + s_g * kg * sel(x_t_h)
                xh, vh = sel(x_h), sel(v_h)
                cols = [xh, vh, y, w, f_h]
                nxt = []
                for r in range(4):
                    acc = 0.0
                    for cc, col in enumerate(cols):
                        acc = acc + ops.entry(e, r, cc) * col
                    nxt.append(acc)
                out_xh.append(nxt[0])
                out_vh.append(nxt[1])
                out_xr.append(nxt[2])  # still handle-aligned; rotated back below
                out_vr.append(nxt[3])
        xh_n, vh_n, xr_n, vr_n = (ops.concat(p) for p in (out_xh, out_vh, out_xr, out_vr))
        if self.d == 0:
            xr_n = ops.rotate(rot, xr_n) + c(off)
            vr_n = ops.rotate(rot, vr_n)
        return ops.concat([xh_n, vh_n, xr_n, vr_n])

    def _step_expr(self, ops: Ops, x: Any, u: Any, theta: Any) -> Any:
        n, d = self.n, self.d
        z, hist_h, hist_r = ops.split(x, [4 * n, d * n, d * n])
        if self.method == "zoh":
            z_next = self._zoh(ops, z, u, hist_h, hist_r, theta)
        else:
            z_next = self._rk4(ops, z, u, hist_h, hist_r, theta)
        if d == 0:
            return z_next
        x_h, _, x_r, _ = ops.split(z, [n] * 4)
        keep = (d - 1) * n
        parts = [z_next, x_h]
        if keep:
            parts.append(ops.split(hist_h, [keep, n])[0])
        parts.append(x_r)
        if keep:
            parts.append(ops.split(hist_r, [keep, n])[0])
        return ops.concat(parts)

    def _choose_squarings(self) -> int:
        """Squarings for the per-axis exponentials: from the largest 1-norm of (A dt) over the
        corners of the safe parameter box (with a 2x margin for values slightly outside)."""
        ranges = AssistRanges.default()
        k, dt = self._k, self.params.dt
        worst = 0.0
        for lo, _ in self._groups:
            for s_g in ranges.guidance_scale:
                for s_hap in ranges.haptic_resistance_scale:
                    for s_ws in ranges.workspace_scale:
                        k_eff = k.handle_stiffness[lo] + k.coupling_stiffness[lo] + s_g * k.guidance_stiffness[lo]
                        d_eff = k.handle_damping[lo] + k.coupling_damping[lo] + s_hap * k.resist_damping[lo]
                        m_h, m_r = k.handle_mass[lo], k.robot_mass[lo]
                        cols = [
                            k_eff / m_h + k.robot_stiffness[lo] * s_ws / m_r,
                            1.0 + d_eff / m_h,
                            k.coupling_stiffness[lo] / (s_ws * m_h) + k.robot_stiffness[lo] / m_r,
                            1.0 + k.robot_damping[lo] / m_r,
                            1.0 / m_h,
                        ]
                        worst = max(worst, max(cols) * dt)
        return expm_squarings(2.0 * worst)

    # ------------------------------------------------------------------------------------
    # CasADi functions
    # ------------------------------------------------------------------------------------

    def _build_casadi(self) -> None:
        ops = self._cas
        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", self.nu)
        th = ca.SX.sym("theta", self.ntheta)
        x_next = self._step_expr(ops, x, u, th)
        self.f_discrete = ca.Function("f_discrete", [x, u, th], [x_next], ["x", "u", "theta"], ["x_next"])
        self.f_jacobians = ca.Function(
            "f_jacobians",
            [x, u, th],
            [ca.jacobian(x_next, x), ca.jacobian(x_next, u), ca.jacobian(x_next, th)],
            ["x", "u", "theta"],
            ["A", "B", "G"],
        )
        z, hist_h, hist_r = ops.split(x, [4 * self.n, self.d * self.n, self.d * self.n])
        zdot = self._rhs(ops, z, u, hist_h, hist_r, th)
        self.f_continuous = ca.Function("f_continuous", [x, u, th], [zdot], ["x", "u", "theta"], ["plant_rate"])
        xh_src, xr_src = self._sources(ops, z, hist_h, hist_r)
        forces = self._forces(ops, z, u, xh_src, xr_src, th)
        rendered = (
            forces["coupling"] + forces["guidance"] + forces["resistance"]
            + forces["contact_feedback"] + forces["insertion_helper"]
        )
        env_force, env_potential = self._contact(ops, z[2 * self.n : 3 * self.n], z[3 * self.n : 4 * self.n])
        holding = -(rendered + forces["device"])  # the human force that keeps the handle still
        self.f_outputs = ca.Function(
            "f_outputs",
            [x, th],
            [forces["robot_command"], rendered, env_force, env_potential, holding],
            ["x", "theta"],
            ["robot_command", "rendered_force", "contact_force", "contact_potential", "holding_force"],
        )
        self.f_energy = ca.Function("f_energy", [x, th], [self._energy_expr(ops, x, th)], ["x", "theta"], ["energy"])
        # low-overhead evaluators of the same Functions (see CompiledFunction)
        self._step_fast = CompiledFunction(self.f_discrete)
        self._jac_fast = CompiledFunction(self.f_jacobians, as_matrix=True)
        self.f_state_jacobian = ca.Function("f_state_jacobian", [x, u, th], [ca.jacobian(x_next, x)], ["x", "u", "theta"], ["A"])
        self._jac_x_fast = CompiledFunction(self.f_state_jacobian, as_matrix=True)
        self._out_fast = CompiledFunction(self.f_outputs)

    def _energy_expr(self, ops: Ops, x: Any, theta: Any) -> Any:
        """Power-scaled storage function of the undelayed loop (d = 0, no contact feedback and no
        insertion helper), summed over axis groups:

            E = a (E_kin,h + E_center + V_g) + E_kin,r + V_env + 0.5 K_r |x_r - x_cmd|^2,
            a = K_r s^2 / k_c      (s = s_ws for translation, 1 for rotation)

        With u_h = 0 its rate is -a (D_h + d_c + s_hap d_res)|v_h|^2 - D_r |v_r|^2 - (contact
        damping) <= 0 for s_hap >= 0, because the weight a cancels the power the asymmetric
        coupling exchanges (handle spring k_c vs robot spring K_r). For a symmetric coupling
        (K_r s^2 = k_c) a = 1 and E is the plain total mechanical energy: kinetic + every spring.
        """
        k = self._k
        z = ops.split(x, [4 * self.n, self.nx - 4 * self.n])[0] if self.nx > 4 * self.n else x
        x_h, v_h, x_r, v_r = ops.split(z, [self.n] * 4)
        s_g, s_ws, _, _, target = self._split_theta(ops, theta)
        rot, rot_t, off = self._rot, self._rot.T, self._offset
        c = lambda a: ops.const(a, x_h)  # noqa: E731
        scale = self._scale(ops, s_ws, x_h)
        x_cmd = scale * ops.rotate(rot, x_h) + c(off)
        x_t_h = ops.rotate(rot_t, target - c(off)) / scale
        _, total = self._contact(ops, x_r, None)
        guidance = self._guidance_potentials(ops, s_g, x_t_h - x_h)
        for gi, (lo, hi) in enumerate(self._groups):
            sel = lambda v: ops.split(v, [lo, hi - lo, self.n - hi])[1]  # noqa: E731
            kc = float(k.coupling_stiffness[lo])
            kr = float(k.robot_stiffness[lo])
            s = self._group_scale(s_ws, lo)
            weight = kr * s * s / kc if kc > 0 else 0.0 * s
            e_handle = (
                0.5 * float(k.handle_mass[lo]) * ops.sumsq(sel(v_h))
                + 0.5 * float(k.handle_stiffness[lo]) * ops.sumsq(sel(x_h))
                + guidance[gi]
            )
            e_robot = 0.5 * float(k.robot_mass[lo]) * ops.sumsq(sel(v_r))
            total = total + weight * e_handle + e_robot + 0.5 * kr * ops.sumsq(sel(x_r - x_cmd))
        return total

    # ------------------------------------------------------------------------------------
    # numeric API (single state: CasADi; batches: numpy)
    # ------------------------------------------------------------------------------------

    def step(self, x: np.ndarray, u: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """x_{k+1} = f_d(x_k, u_k, theta) without noise. Shapes (nx,), (nu,), (ntheta,)."""
        return self._step_fast(x, u, theta)[0]

    def jacobians(self, x: np.ndarray, u: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(df_d/dx (nx, nx), df_d/du (nx, nu), df_d/dtheta (nx, ntheta)) from CasADi."""
        a, b, g = self._jac_fast(x, u, theta)
        return a, b, g

    def state_jacobian(self, x: np.ndarray, u: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """df_d/dx (nx, nx) alone (cheaper than :meth:`jacobians`)."""
        return self._jac_x_fast(x, u, theta)[0]

    def step_batch(self, x: np.ndarray, u: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """The same f_d for a batch with numpy: x (B, nx), u (B, nu), theta (B, ntheta) (or
        (ntheta,) shared) -> (B, nx). The same expressions as the CasADi functions."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        u = np.atleast_2d(np.asarray(u, dtype=float))
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        batch = max(x.shape[0], u.shape[0], theta.shape[0])
        x = np.broadcast_to(x, (batch, self.nx))
        u = np.broadcast_to(u, (batch, self.nu))
        theta = np.broadcast_to(theta, (batch, self.ntheta))
        return self._step_expr(self._np, x, u, theta)

    def rest_state(self, theta: np.ndarray, handle_position: Sequence[float] | None = None) -> np.ndarray:
        """The consistent state at rest for a handle position (default: the handle origin): the
        robot at the command s_ws R x_h + p, zero velocities, the channel histories filled."""
        x_h = np.zeros(self.n) if handle_position is None else np.asarray(handle_position, dtype=float)
        s_ws = float(theta[1])
        scale = np.array([s_ws] * min(self.n, 3) + [1.0] * (self.n - min(self.n, 3)))
        x_r = scale * (self._rot @ x_h) + self._offset
        x = np.zeros(self.nx)
        hp, rp, hh, rh = self._pose_slices
        x[hp] = x_h
        x[rp] = x_r
        if self.d:  # each history slot holds the pose (a broadcast copy: no tiled temporary)
            x[hh].reshape(self.d, self.n)[:] = x_h
            x[rh].reshape(self.d, self.n)[:] = x_r
        return x

    @functools.cached_property
    def _pose_slices(self) -> tuple[slice, slice, slice, slice]:
        """The layout's handle / robot position and history slices (rest_state, per phase reference)."""
        lay = self.layout
        return lay["handle_position"], lay["robot_position"], lay["handle_history"], lay["robot_history"]

    def rollout(self, x0: np.ndarray, inputs: np.ndarray, theta: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """States x_0..x_T for inputs (T, nu); optional additive process noise (T, nx)."""
        traj = np.empty((inputs.shape[0] + 1, self.nx))
        traj[0] = x0
        for k in range(inputs.shape[0]):
            traj[k + 1] = self.step(traj[k], inputs[k], theta)
            if noise is not None:
                traj[k + 1] += noise[k]
        return traj

    def robot_command(self, x: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """x_cmd over the step from state x: s_ws R x_h[k-d] + p (n,)."""
        return self._out_fast(x, theta)[0]

    def rendered_force(self, x: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """Force the device renders at the handle (coupling + assistance + contact feedback)."""
        return self._out_fast(x, theta)[1]

    def contact_force(self, x: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """Environment force on the robot's tool point at the current state (n,)."""
        return self._out_fast(x, theta)[2]

    def holding_force(self, x: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """The human force u_h that balances every other force on the handle at state x
        (rendered + device), i.e. holds it still if it is at rest (n,)."""
        return self._out_fast(x, theta)[4]

    def energy(self, x: np.ndarray, theta: np.ndarray) -> float:
        """The passivity storage function (see :meth:`_energy_expr`)."""
        return float(self.f_energy(x, theta))

    def linear_matrices(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For a linear model: (A, B, c) with f_d(x, u, theta) = A x + B u + c exactly."""
        if self.method != "zoh":
            raise ValueError("linear_matrices needs a linear model (free space, linear guidance)")
        zero_x, zero_u = np.zeros(self.nx), np.zeros(self.nu)
        a, b, _ = self.jacobians(zero_x, zero_u, theta)
        return a, b, self.step(zero_x, zero_u, theta)

    # ---- structure accessors for batched users (the leader's rollout) ---------------------

    @property
    def axis_constants(self) -> _AxisConstants:
        """Per-axis numeric constants (masses, stiffnesses, dampers, noise PSDs; length-n arrays)."""
        return self._k

    @property
    def axis_groups(self) -> list[tuple[int, int]]:
        """Axis groups ``[(lo, hi), ...]``: translation, and rotation for 6-DoF."""
        return list(self._groups)

    def handle_exponentials(self, theta: np.ndarray) -> list[np.ndarray]:
        """Per axis group, the exact per-axis ZOH exponential of the linear handle part at each
        theta row (guidance as the linear spring s_g k_g): (B, 3, 3) for d >= 1 (columns x_h,
        v_h, handle force), (B, 5, 5) for d = 0 (x_h, v_h, y, w, handle force; see
        :meth:`_zoh_blocks`). ``theta`` (B, ntheta). Not memoised."""
        th = np.atleast_2d(np.asarray(theta, dtype=float))
        return [self._zoh_blocks(self._np, th, g) for g in self._groups]  # (_zoh_blocks returns the exponential alone since b022752)

    def robot_exponentials(self) -> list[np.ndarray]:
        """Per axis group, the robot's per-axis exp([[A_r, b], [0, 0]] dt) (3, 3) (d >= 1)."""
        return [e.copy() for e in self._robot_zoh]

    def guidance_force_batch(self, guidance_scale: np.ndarray, error: np.ndarray) -> np.ndarray:
        """The guidance force F_g(e; s_g) of the model for a batch: ``guidance_scale`` (B, 1),
        ``error`` = target - handle in handle coordinates (B, n) -> (B, n) [N]."""
        return self._guidance_force(self._np, np.asarray(guidance_scale, dtype=float), np.asarray(error, dtype=float))

    def contact_force_batch(self, robot_position: np.ndarray) -> np.ndarray:
        """Spring part of the environment force on the tool point for a batch of robot poses
        (B, n) -> (B, n) [N] (zero in free space)."""
        pos = np.atleast_2d(np.asarray(robot_position, dtype=float))
        return self._contact(self._np, pos, None)[0]

    # ---- process noise ------------------------------------------------------------------

    def _continuous_free_space(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Continuous (A_c, W_c) of the free-space plant [x_h, v_h, x_r, v_r] at theta, with the
        channel closed (d = 0) or open (d >= 1, registers held), and W_c = G diag(psd) G^T."""
        n = self.n
        k = self._k
        s_g, s_ws, s_hap = float(theta[0]), float(theta[1]), float(theta[2])
        scale = np.array([s_ws] * min(n, 3) + [1.0] * (n - min(n, 3)))
        a = np.zeros((4 * n, 4 * n))
        eye = np.eye(n)
        a[0:n, n : 2 * n] = eye
        a[2 * n : 3 * n, 3 * n : 4 * n] = eye
        m_h, m_r = k.handle_mass, k.robot_mass
        k_eff = k.handle_stiffness + k.coupling_stiffness + s_g * k.guidance_stiffness
        d_eff = k.handle_damping + k.coupling_damping + s_hap * k.resist_damping
        a[n : 2 * n, 0:n] = np.diag(-k_eff / m_h)
        a[n : 2 * n, n : 2 * n] = np.diag(-d_eff / m_h)
        a[3 * n :, 2 * n : 3 * n] = np.diag(-k.robot_stiffness / m_r)
        a[3 * n :, 3 * n :] = np.diag(-k.robot_damping / m_r)
        if self.d == 0:
            a[n : 2 * n, 2 * n : 3 * n] = np.diag(k.coupling_stiffness / (scale * m_h)) @ self._rot.T
            a[3 * n :, 0:n] = np.diag(k.robot_stiffness * scale / m_r) @ self._rot
        w = np.zeros((4 * n, 4 * n))
        w[n : 2 * n, n : 2 * n] = np.diag(k.handle_noise_psd / m_h**2)
        w[3 * n :, 3 * n :] = np.diag(k.robot_noise_psd / m_r**2)
        return a, w

    def process_noise_cov(self, theta: np.ndarray) -> np.ndarray:
        """Q = cov(w_k) (nx, nx): Van Loan discretisation of the white force noise over dt for
        the free-space linear plant at theta; zero on the (exact) shift registers."""
        a, w = self._continuous_free_space(np.asarray(theta, dtype=float))
        m = a.shape[0]
        vl = np.zeros((2 * m, 2 * m))
        vl[:m, :m] = -a
        vl[:m, m:] = w
        vl[m:, m:] = a.T
        e = scipy.linalg.expm(vl * self.params.dt)
        q_plant = e[m:, m:].T @ e[:m, m:]
        q = np.zeros((self.nx, self.nx))
        q[:m, :m] = 0.5 * (q_plant + q_plant.T)
        return q

    def process_noise_factor(self, theta: np.ndarray) -> np.ndarray:
        """L (nx, 4n) with Q = L L^T: the Cholesky factor of the plant block, zero rows for the
        registers — for sampling w_k = L z, z ~ N(0, I)."""
        q = self.process_noise_cov(theta)
        m = 4 * self.n
        block = q[:m, :m]
        scale = max(float(np.max(np.abs(np.diag(block)))), 1e-300)
        if float(np.min(np.diag(block))) <= 1e-14 * scale:
            # a zero-PSD channel leaves a semidefinite block: factor only its positive part
            vals, vecs = np.linalg.eigh(block)
            factor = vecs * np.sqrt(np.clip(vals, 0.0, None))
        else:
            factor = np.linalg.cholesky(block)
        out = np.zeros((self.nx, m))
        out[:m] = factor
        return out

    def sample_process_noise(self, rng: np.random.Generator, theta: np.ndarray, size: int) -> np.ndarray:
        """``size`` draws of w_k (size, nx) via the Cholesky factor of Q."""
        factor = self.process_noise_factor(theta)
        return rng.standard_normal((size, factor.shape[1])) @ factor.T

    # ---- descriptive ----------------------------------------------------------------------

    def free_loop_eigenvalues(self, theta: np.ndarray, delay_steps: int | None = None) -> np.ndarray:
        """Eigenvalues of the discrete coupled loop with no human force (u_h = 0) at theta,
        linearised at the rest state of the handle origin (:meth:`rest_state`; pass a theta whose
        target is that rest pose to linearise guidance at its centre); ``delay_steps``
        overrides the configured delay."""
        if delay_steps is not None and delay_steps != self.d:
            other = dataclasses.replace(self.params, delay=delay_steps * self.params.dt)
            return TeleopModel(other).free_loop_eigenvalues(theta)
        a, _, _ = self.jacobians(self.rest_state(theta), np.zeros(self.nu), theta)
        return np.linalg.eigvals(a)

    def max_stable_delay(self, theta: np.ndarray, max_steps: int = 60, tol: float = 1e-9) -> tuple[int | None, list[float]]:
        """Largest delay (in steps, each way) for which the free coupled loop has spectral
        radius <= 1 + tol, scanning 0..max_steps; returns (steps or None, radii per step).
        The scan stops at the first unstable delay (delays beyond it are reported as unstable)."""
        radii: list[float] = []
        last_stable: int | None = None
        for steps in range(max_steps + 1):
            rho = float(np.max(np.abs(self.free_loop_eigenvalues(theta, steps))))
            radii.append(rho)
            if rho <= 1.0 + tol:
                last_stable = steps
            else:
                break
        return last_stable, radii
