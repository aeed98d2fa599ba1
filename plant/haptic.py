"""Haptic rendering at the handle and the handle -> robot mapping (thesis 3.2.3).

Frames: the device frame {H} (sigma.7 base; the handle pose ``(p_h, R_h)`` is measured in it)
and {W}. ``R_WH`` is the fixed rotation mapping device axes into {W}; the *origins* are a handle
pose ``(p_h0, R_h0)`` and a robot TCP pose ``(p_r0, R_r0)`` taken when the mapping is anchored
(engagement, clutch release). With workspace scaling ``s_ws`` (translation only):

    command:   p_cmd = p_r0 + s_ws R_WH (p_h - p_h0)
               R_cmd = R_WH (R_h R_h0^T) R_WH^T R_r0
    inverse:   a robot pose (p, R) seen in handle coordinates
               p_v = p_h0 + R_WH^T (p - p_r0) / s_ws,   R_v = R_WH^T (R R_r0^T) R_WH R_h0

The rendered wrench ``W = (F, tau)`` in {H} is the sum of four components (each a compiled
function of its own, tested alone):

1. **coupling** to the (delayed) robot pose: ``F = -k_c (p_h - p_v) - (d_c + s_hap d_res) v_h``,
   ``tau = k_cr log(R_v R_h^T) - (d_cr + s_hap d_res_rot) w_h``; damping on the handle's own
   velocity (passivity, 3.2.3), ``d_c = 2 zeta_c sqrt(k_c m_h)``; the resistive nudge s_hap
   (4.3.4) scales extra damping.
2. **contact feedback**: the EE external wrench estimate rotated into {H},
   ``(k_fb R_WH^T f, k_fb_rot R_WH^T m)``, bounded in norm (force and torque separately) and
   rate-limited per component against the previous rendered feedback.
3. **guidance** towards the target pose mapped into handle coordinates: per part,
   ``s_g k e / sqrt(1 + |e|^2 / e_sat^2)`` — minus the gradient of the smooth potential
   ``s_g k e_sat^2 (sqrt(1 + |e|^2/e_sat^2) - 1)`` (linear near the target, saturating far
   away: the operator can always override it); ``e = p_t - p_h`` and ``log(R_t R_h^T)``.
4. **insertion nudging** (contact wrench only, no target): when the contact force exceeds
   ``contact_threshold``, ``g_ins (k_ins f_lat, k_ins_rot m_dom)`` with ``f_lat`` the contact
   force perpendicular to the tool (insertion) axis and ``m_dom`` the dominant components of
   the contact moment perpendicular to it (those within ``dominance`` of the largest,
   above ``torque_deadband``): rendering them moves the handle — and the robot — the way the
   contact pushes it, which reduces the contact moments (compliance towards alignment).

The sum is rate-limited (``rate_force``, ``rate_torque`` per component per second) and clamped
to the device bounds (norms ``max_force``, ``max_torque``).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from teleonudge.models.config import ParameterError, load_section, packaged_config_path, require_nonnegative, require_positive, require_range

from ._jit import njit
from .arm_control import matrix_from_quat, quat_from_matrix, relative_rotation_log

__all__ = [
    "HapticConfig",
    "HapticGains",
    "coupling_wrench",
    "contact_feedback_wrench",
    "guidance_wrench",
    "insertion_nudge_wrench",
    "limit_wrench",
    "map_to_robot",
    "clamp_to_box",
    "map_to_handle",
    "HapticRenderer",
]

# packed parameter layout (HapticGains.packed)
(H_KC, H_DC, H_KCR, H_DCR, H_DRES, H_DRES_ROT, H_KFB, H_KFB_ROT, H_FB_FMAX, H_FB_TMAX, H_FB_RATE_F, H_FB_RATE_T,
 H_KG, H_ESAT, H_KGR, H_THSAT, H_KINS, H_KINS_ROT, H_CONTACT, H_DOMINANCE, H_DEADBAND, H_RATE_F, H_RATE_T,
 H_FMAX, H_TMAX) = range(25)
N_HAPTIC = 25


@dataclasses.dataclass(frozen=True)
class HapticConfig:
    """Rendering gains and bounds (``[haptic]`` of ``configs/plant/haptic.toml``)."""

    handle_mass: float = 0.5  # m_h [kg], for the coupling damping
    handle_inertia: float = 0.01  # [kg m^2]
    coupling_stiffness: float = 150.0  # k_c [N/m]
    coupling_damping_ratio: float = 0.7  # zeta_c [-] w.r.t. handle_mass
    coupling_angular_stiffness: float = 1.0  # k_cr [N m/rad]
    coupling_angular_damping_ratio: float = 0.7  # [-] w.r.t. handle_inertia
    resistance_damping: float = 20.0  # d_res at s_hap = 1 [N s/m]
    resistance_angular_damping: float = 0.2  # [N m s/rad]
    feedback_gain: float = 1.0  # k_fb [-]
    feedback_torque_gain: float = 1.0  # k_fb_rot [-]
    feedback_max_force: float = 10.0  # [N]
    feedback_max_torque: float = 0.3  # [N m]
    feedback_rate_force: float = 500.0  # [N/s] per component
    feedback_rate_torque: float = 20.0  # [N m/s]
    guidance_stiffness: float = 100.0  # k_g at s_g = 1 [N/m]
    guidance_saturation: float = 0.05  # e_sat [m]
    guidance_angular_stiffness: float = 0.5  # [N m/rad]
    guidance_angular_saturation: float = 0.2  # [rad]
    insertion_force_gain: float = 1.0  # k_ins [-] on the lateral contact force
    insertion_torque_gain: float = 1.0  # k_ins_rot [-] on the dominant contact moments
    contact_threshold: float = 0.5  # [N] contact force above which the insertion nudge acts
    dominance: float = 0.5  # [-] components >= dominance * max count as dominant
    torque_deadband: float = 0.005  # [N m]
    rate_force: float = 2000.0  # [N/s] per component of the total
    rate_torque: float = 40.0  # [N m/s]
    max_force: float = 20.0  # sigma.7 continuous force [N]
    max_torque: float = 0.4  # sigma.7 continuous torque [N m]

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            require_nonnegative(f.name, v)
        for name in ("handle_mass", "handle_inertia", "guidance_saturation", "guidance_angular_saturation",
                     "feedback_rate_force", "feedback_rate_torque", "rate_force", "rate_torque", "max_force", "max_torque"):
            require_positive(name, getattr(self, name))
        require_range("dominance", self.dominance, 0.0, 1.0)

    @classmethod
    def from_config(cls, source: str | Path | None = None) -> HapticConfig:
        return load_section(cls, packaged_config_path("plant/haptic") if source is None else source, "haptic")


@dataclasses.dataclass(frozen=True)
class HapticGains:
    config: HapticConfig
    packed: np.ndarray

    @classmethod
    def from_config(cls, config: HapticConfig | None = None) -> HapticGains:
        c = config or HapticConfig.from_config()
        p = np.zeros(N_HAPTIC)
        p[H_KC] = c.coupling_stiffness
        p[H_DC] = 2.0 * c.coupling_damping_ratio * math.sqrt(c.coupling_stiffness * c.handle_mass)  # [N s/m]
        p[H_KCR] = c.coupling_angular_stiffness
        p[H_DCR] = 2.0 * c.coupling_angular_damping_ratio * math.sqrt(c.coupling_angular_stiffness * c.handle_inertia)
        p[H_DRES] = c.resistance_damping
        p[H_DRES_ROT] = c.resistance_angular_damping
        p[H_KFB] = c.feedback_gain
        p[H_KFB_ROT] = c.feedback_torque_gain
        p[H_FB_FMAX] = c.feedback_max_force
        p[H_FB_TMAX] = c.feedback_max_torque
        p[H_FB_RATE_F] = c.feedback_rate_force
        p[H_FB_RATE_T] = c.feedback_rate_torque
        p[H_KG] = c.guidance_stiffness
        p[H_ESAT] = c.guidance_saturation
        p[H_KGR] = c.guidance_angular_stiffness
        p[H_THSAT] = c.guidance_angular_saturation
        p[H_KINS] = c.insertion_force_gain
        p[H_KINS_ROT] = c.insertion_torque_gain
        p[H_CONTACT] = c.contact_threshold
        p[H_DOMINANCE] = c.dominance
        p[H_DEADBAND] = c.torque_deadband
        p[H_RATE_F] = c.rate_force
        p[H_RATE_T] = c.rate_torque
        p[H_FMAX] = c.max_force
        p[H_TMAX] = c.max_torque
        p.setflags(write=False)
        return cls(c, p)


# --------------------------------------------------------------------------------------------
# mapping
# --------------------------------------------------------------------------------------------


@njit
def mat3_chain(A, ta, B, tb, C, tc, out):  # pragma: no cover - compiled
    """out = op(A) op(B) op(C) for 3x3 matrices, op = transpose where the flag is set."""
    T = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            s = 0.0
            for k in range(3):
                a = A[k, i] if ta else A[i, k]
                b = B[j, k] if tb else B[k, j]
                s += a * b
            T[i, j] = s
    for i in range(3):
        for j in range(3):
            s = 0.0
            for k in range(3):
                c = C[j, k] if tc else C[k, j]
                s += T[i, k] * c
            out[i, j] = s


@njit
def clamp_to_box(p, lower, upper):  # pragma: no cover - compiled
    """Clamp the position ``p`` (3,) [m] into the box [``lower``, ``upper``] in place (the
    arm's safe workspace: whatever the handle does, the command stays inside)."""
    for i in range(3):
        if p[i] < lower[i]:
            p[i] = lower[i]
        elif p[i] > upper[i]:
            p[i] = upper[i]


@njit
def map_to_robot(p_h, R_h, p_h0, R_h0, p_r0, R_r0, R_WH, s_ws, p_out, R_out):  # pragma: no cover - compiled
    """Handle pose -> commanded TCP pose in {W} (module docstring)."""
    d = np.empty(3)
    for i in range(3):
        d[i] = p_h[i] - p_h0[i]
    for i in range(3):
        p_out[i] = p_r0[i] + s_ws * (R_WH[i, 0] * d[0] + R_WH[i, 1] * d[1] + R_WH[i, 2] * d[2])
    # R_WH (R_h R_h0^T) R_WH^T R_r0
    A = np.empty((3, 3))
    mat3_chain(R_WH, False, R_h, False, R_h0, True, A)
    mat3_chain(A, False, R_WH, True, R_r0, False, R_out)


@njit
def map_to_handle(p, R, p_h0, R_h0, p_r0, R_r0, R_WH, s_ws, p_out, R_out):  # pragma: no cover - compiled
    """A TCP pose in {W} -> handle coordinates (the inverse of :func:`map_to_robot`)."""
    d = np.empty(3)
    for i in range(3):
        d[i] = p[i] - p_r0[i]
    for i in range(3):
        p_out[i] = p_h0[i] + (R_WH[0, i] * d[0] + R_WH[1, i] * d[1] + R_WH[2, i] * d[2]) / s_ws
    # R_WH^T (R R_r0^T) R_WH R_h0
    A = np.empty((3, 3))
    mat3_chain(R_WH, True, R, False, R_r0, True, A)
    mat3_chain(A, False, R_WH, False, R_h0, False, R_out)


# --------------------------------------------------------------------------------------------
# the four components
# --------------------------------------------------------------------------------------------


@njit
def coupling_wrench(p_h, R_h, v_h, w_h, p_v, R_v, s_hap, gains, out):  # pragma: no cover - compiled
    """Component 1: spring to the robot pose in handle coordinates, damping on the handle's
    own velocity (plus the resistive nudge s_hap d_res)."""
    e = np.empty(3)
    relative_rotation_log(R_v, R_h, e)
    d_lin = gains[H_DC] + s_hap * gains[H_DRES]
    d_rot = gains[H_DCR] + s_hap * gains[H_DRES_ROT]
    for i in range(3):
        out[i] = -gains[H_KC] * (p_h[i] - p_v[i]) - d_lin * v_h[i]
        out[3 + i] = gains[H_KCR] * e[i] - d_rot * w_h[i]


@njit
def _clip_norm3(v, start, bound):  # pragma: no cover - compiled
    n = math.sqrt(v[start] ** 2 + v[start + 1] ** 2 + v[start + 2] ** 2)
    if n > bound:
        f = bound / n
        for i in range(start, start + 3):
            v[i] *= f
        return 1
    return 0


@njit
def contact_feedback_wrench(ext_wrench, R_WH, prev, dt, gains, out):  # pragma: no cover - compiled
    """Component 2: the EE external wrench (6,) in {W} rotated into {H}, scaled, bounded in
    norm, and rate-limited against ``prev`` (the previous rendered feedback). Returns a bit
    mask: 1 = bounded, 2 = rate limited."""
    flags = 0
    for i in range(3):
        f = R_WH[0, i] * ext_wrench[0] + R_WH[1, i] * ext_wrench[1] + R_WH[2, i] * ext_wrench[2]
        m = R_WH[0, i] * ext_wrench[3] + R_WH[1, i] * ext_wrench[4] + R_WH[2, i] * ext_wrench[5]
        out[i] = gains[H_KFB] * f
        out[3 + i] = gains[H_KFB_ROT] * m
    flags |= _clip_norm3(out, 0, gains[H_FB_FMAX])
    flags |= _clip_norm3(out, 3, gains[H_FB_TMAX])
    for i in range(6):
        r = (gains[H_FB_RATE_F] if i < 3 else gains[H_FB_RATE_T]) * dt
        lo = prev[i] - r
        hi = prev[i] + r
        if out[i] < lo:
            out[i] = lo
            flags |= 2
        elif out[i] > hi:
            out[i] = hi
            flags |= 2
    return flags


@njit
def guidance_wrench(p_h, R_h, p_t, R_t, s_g, gains, out):  # pragma: no cover - compiled
    """Component 3: s_g k e / sqrt(1 + |e|^2/e_sat^2) towards the target in handle
    coordinates, position and orientation."""
    e2 = 0.0
    for i in range(3):
        d = p_t[i] - p_h[i]
        out[i] = d
        e2 += d * d
    f = s_g * gains[H_KG] / math.sqrt(1.0 + e2 / (gains[H_ESAT] * gains[H_ESAT]))
    for i in range(3):
        out[i] *= f
    w = np.empty(3)
    relative_rotation_log(R_t, R_h, w)
    th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    g = s_g * gains[H_KGR] / math.sqrt(1.0 + th2 / (gains[H_THSAT] * gains[H_THSAT]))
    for i in range(3):
        out[3 + i] = g * w[i]


@njit
def insertion_nudge_wrench(ext_wrench, R_WH, axis_w, g_ins, gains, out):  # pragma: no cover - compiled
    """Component 4: from the contact wrench (6,) in {W} and the tool (insertion) axis
    ``axis_w`` (3,) in {W} only; zero below the contact threshold or at g_ins = 0."""
    for i in range(6):
        out[i] = 0.0
    fn = math.sqrt(ext_wrench[0] ** 2 + ext_wrench[1] ** 2 + ext_wrench[2] ** 2)
    if g_ins <= 0.0 or fn < gains[H_CONTACT]:
        return 0
    f = np.empty(3)
    m = np.empty(3)
    a = np.empty(3)
    for i in range(3):
        f[i] = R_WH[0, i] * ext_wrench[0] + R_WH[1, i] * ext_wrench[1] + R_WH[2, i] * ext_wrench[2]
        m[i] = R_WH[0, i] * ext_wrench[3] + R_WH[1, i] * ext_wrench[4] + R_WH[2, i] * ext_wrench[5]
        a[i] = R_WH[0, i] * axis_w[0] + R_WH[1, i] * axis_w[1] + R_WH[2, i] * axis_w[2]
    an = math.sqrt(a[0] ** 2 + a[1] ** 2 + a[2] ** 2)
    for i in range(3):
        a[i] /= an
    fa = f[0] * a[0] + f[1] * a[1] + f[2] * a[2]
    ma = m[0] * a[0] + m[1] * a[1] + m[2] * a[2]
    biggest = 0.0
    for i in range(3):
        f[i] -= fa * a[i]  # lateral contact force
        m[i] -= ma * a[i]  # contact moment perpendicular to the axis
        if abs(m[i]) > biggest:
            biggest = abs(m[i])
    for i in range(3):
        out[i] = g_ins * gains[H_KINS] * f[i]
        mi = m[i]
        if abs(mi) >= gains[H_DOMINANCE] * biggest and abs(mi) > gains[H_DEADBAND]:
            out[3 + i] = g_ins * gains[H_KINS_ROT] * mi
    return 1


@njit
def limit_wrench(raw, prev, dt, gains, out):  # pragma: no cover - compiled
    """Rate-limit ``raw`` (6,) against ``prev`` per component, then clamp force and torque
    norms to the device bounds. Returns a bit mask: 1 = rate limited, 2 = clamped."""
    flags = 0
    for i in range(6):
        r = (gains[H_RATE_F] if i < 3 else gains[H_RATE_T]) * dt
        v = raw[i]
        if v < prev[i] - r:
            v = prev[i] - r
            flags |= 1
        elif v > prev[i] + r:
            v = prev[i] + r
            flags |= 1
        out[i] = v
    clamped_f = _clip_norm3(out, 0, gains[H_FMAX])
    clamped_t = _clip_norm3(out, 3, gains[H_TMAX])  # both, always (no short-circuit)
    if clamped_f or clamped_t:
        flags |= 2
    return flags


# --------------------------------------------------------------------------------------------
# Python wrapper (tests, the hardware haptic node)
# --------------------------------------------------------------------------------------------


def _vec(name: str, v: np.ndarray, n: int) -> np.ndarray:
    a = np.ascontiguousarray(v, dtype=float).reshape(-1)
    if a.shape != (n,) or not np.isfinite(a).all():
        raise ParameterError(f"{name} must be {n} finite values, got {np.asarray(v).tolist()}")
    return a


def _rot(name: str, R: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(R, dtype=float)
    if a.shape == (4,):
        out = np.empty((3, 3))
        matrix_from_quat(a, out)
        return out
    if a.shape != (3, 3) or not np.isfinite(a).all():
        raise ParameterError(f"{name} must be a 3x3 rotation or a (w, x, y, z) quaternion")
    return a


class HapticRenderer:
    """Stateful wrapper: keeps the previous feedback and total wrench for the rate limits."""

    def __init__(self, gains: HapticGains | None = None) -> None:
        self.gains = gains or HapticGains.from_config()
        self.prev_feedback = np.zeros(6)
        self.prev_total = np.zeros(6)

    def render(self, handle_pose: tuple, handle_twist: np.ndarray, robot_in_handle: tuple, ext_wrench: np.ndarray,
               R_WH: np.ndarray, tool_axis: np.ndarray, target_in_handle: tuple | None, s_g: float, s_hap: float,
               g_ins: float, dt: float) -> dict[str, np.ndarray]:
        """All components and the limited total, in {H}; poses are ``(p (3,), R (3,3) or quat)``."""
        g = self.gains.packed
        p_h, R_h = _vec("handle position", handle_pose[0], 3), _rot("handle orientation", handle_pose[1])
        tw = _vec("handle twist", handle_twist, 6)
        p_v, R_v = _vec("robot position", robot_in_handle[0], 3), _rot("robot orientation", robot_in_handle[1])
        ext = _vec("external wrench", ext_wrench, 6)
        R_WH = _rot("R_WH", R_WH)
        out = {k: np.zeros(6) for k in ("coupling", "contact", "guidance", "insertion", "raw", "total")}
        coupling_wrench(p_h, R_h, tw[:3].copy(), tw[3:].copy(), p_v, R_v, float(s_hap), g, out["coupling"])
        contact_feedback_wrench(ext, R_WH, self.prev_feedback, float(dt), g, out["contact"])
        if target_in_handle is not None:
            guidance_wrench(p_h, R_h, _vec("target position", target_in_handle[0], 3), _rot("target orientation", target_in_handle[1]),
                            float(s_g), g, out["guidance"])
        insertion_nudge_wrench(ext, R_WH, _vec("tool axis", tool_axis, 3), float(g_ins), g, out["insertion"])
        out["raw"] = out["coupling"] + out["contact"] + out["guidance"] + out["insertion"]
        limit_wrench(out["raw"], self.prev_total, float(dt), g, out["total"])
        self.prev_feedback = out["contact"].copy()
        self.prev_total = out["total"].copy()
        return out


def quaternion_of(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of a 3x3 rotation (compiled Shepperd, w >= 0)."""
    q = np.empty(4)
    quat_from_matrix(np.ascontiguousarray(R, dtype=float), q)
    return q
