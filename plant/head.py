"""Pan-tilt head control (thesis 3.3.3, eq. 3.7).

The avatar's two-DoF head follows the operator's HMD: yaw -> pan, pitch + a constant offset
-> tilt (so the camera looks slightly down), both clipped to the joint bounds. A path planner
moves the reference towards that goal with bounded angular velocity, and a joint-space
impedance law produces the torque

    tau = K(e) (q_ref - q) - D(e) qdot,          e = q_ref - q                  (eq. 3.7)

with diagonal K, D; qdot from a finite difference (forward Euler) of the measured angles
through a first-order low-pass; K(e) softer for large errors; D(e) = 2 zeta sqrt(K(e) I) from
a damping ratio and the joint inertias; torques clipped to the drive limits.

Conventions: joint vectors are ``[pan, tilt]`` in rad (rad/s, N m); positive tilt looks up;
HMD yaw/pitch in rad, yaw wrapped to (-pi, pi].

One implementation (functional core + thin class): the law is a set of compiled kernels on
packed parameters and state (:func:`pack_params`, :func:`new_state`; :func:`head_set_reference`,
:func:`head_update`, :func:`head_tick` = both, as the lockstep runtime's fused loop runs it).
The pure functions (:func:`desired_angles`, :func:`plan_step`, :func:`filter_velocity`,
:func:`stiffness`, :func:`damping`, :func:`head_torque`) are validated wrappers around the same
kernels; :class:`HeadController` is the thin stateful class for the 1 kHz loop (the live avatar)
holding a packed state, with the 200 Hz HMD input in :meth:`HeadController.set_reference`.

Bad input: a NaN/inf joint angle or velocity raises :class:`HeadInputError` naming the
field (the device should go to its error state; there is no safe torque to compute from an
unknown state). A NaN/inf HMD angle (tracking lost) is *held*: the last valid goal stays in
force and :attr:`HeadCommand.reference_held` reports it.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from teleonudge.models.config import (
    ParameterError,
    load_section,
    packaged_config_path,
    require_finite,
    require_positive,
    require_range,
)

from ._jit import njit

__all__ = [
    "HeadParams",
    "HeadInputError",
    "HeadCommand",
    "desired_angles",
    "plan_step",
    "filter_velocity",
    "stiffness",
    "damping",
    "head_torque",
    "HeadController",
    "fit_to_joints",
    "pack_params",
    "new_state",
    "head_set_reference",
    "head_reset",
    "head_hold",
    "head_update",
    "head_tick",
    "look_at_tool",
]


class HeadInputError(ParameterError):
    """A head-control input (joint angle, velocity, reference, time) is NaN, infinite or
    has the wrong shape; the message names the field."""


def _pair(name: str, value: Any) -> tuple[float, float]:
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise ParameterError(f"{name} must be a [pan, tilt] pair, got {value!r}")
    return (require_finite(f"{name}[0]", value[0]), require_finite(f"{name}[1]", value[1]))


@dataclasses.dataclass(frozen=True)
class HeadParams:
    """Head controller parameters (``configs/plant/head.toml``); pairs are ``(pan, tilt)``."""

    pitch_offset: float = -0.15  # [rad] added to HMD pitch (negative: look down)
    pan_limits: tuple[float, float] = (-1.5, 1.5)  # [rad]
    tilt_limits: tuple[float, float] = (-0.9, 0.45)  # [rad]
    max_velocity: tuple[float, float] = (3.0, 3.0)  # [rad/s] planner bound
    inertia: tuple[float, float] = (0.012, 0.008)  # [kg m^2] joint-side inertia
    stiffness: tuple[float, float] = (40.0, 30.0)  # [N m/rad] K0 for |e| <= soft_error
    stiffness_far: tuple[float, float] = (8.0, 6.0)  # [N m/rad] slope beyond soft_error
    soft_error: tuple[float, float] = (0.08, 0.08)  # [rad]
    damping_ratio: float = 1.0  # zeta [-]
    torque_limit: tuple[float, float] = (4.0, 3.0)  # [N m]
    velocity_cutoff_hz: float = 50.0  # [Hz] low-pass on the finite-difference velocity
    max_dt: float = 0.01  # [s] longest period the planner / filter integrate over

    def __post_init__(self) -> None:
        require_range("pitch_offset", require_finite("pitch_offset", self.pitch_offset), -math.pi / 2, math.pi / 2)
        for name in ("pan_limits", "tilt_limits"):
            lo, hi = _pair(name, getattr(self, name))
            if not lo < hi:
                raise ParameterError(f"{name} = ({lo}, {hi}) must have lower < upper")
            if lo < -math.pi or hi > math.pi:
                raise ParameterError(f"{name} = ({lo}, {hi}) must lie within [-pi, pi]")
            object.__setattr__(self, name, (lo, hi))
        for name in ("max_velocity", "inertia", "stiffness", "soft_error", "torque_limit"):
            pair = _pair(name, getattr(self, name))
            for i, v in enumerate(pair):
                require_positive(f"{name}[{i}]", v)
            object.__setattr__(self, name, pair)
        far = _pair("stiffness_far", self.stiffness_far)
        for i in range(2):
            require_range(f"stiffness_far[{i}]", far[i], 0.0, self.stiffness[i])
        object.__setattr__(self, "stiffness_far", far)
        object.__setattr__(self, "damping_ratio", require_positive("damping_ratio", self.damping_ratio))
        require_positive("velocity_cutoff_hz", self.velocity_cutoff_hz)
        require_positive("max_dt", self.max_dt)

    @classmethod
    def from_config(cls, source: str | Path | None = None) -> HeadParams:
        """Read a head config (default: the packaged ``plant/head.toml``)."""
        return load_section(cls, packaged_config_path("plant/head") if source is None else source)

    @property
    def lower(self) -> np.ndarray:
        """Lower joint bounds ``[pan, tilt]`` [rad]."""
        return np.array([self.pan_limits[0], self.tilt_limits[0]])

    @property
    def upper(self) -> np.ndarray:
        """Upper joint bounds ``[pan, tilt]`` [rad]."""
        return np.array([self.pan_limits[1], self.tilt_limits[1]])


def fit_to_joints(params: HeadParams, inertia: Any, joint_ranges: Any, torque_limits: Any) -> HeadParams:
    """``params`` with the joint-side ``inertia`` (2,) [kg m^2] of the plant's head (so the
    derived damping D = 2 zeta sqrt(K I) has the configured ratio on the real joints), after
    checking that the controller's angle bounds lie inside the joints' ``joint_ranges``
    ((2, 2) [rad], rows pan, tilt) and its torque bounds within the drives' ``torque_limits``
    (2,) [N m]: a controller that commands past the hardware is refused, naming the field."""
    inertia = _pair("plant head inertia", [float(v) for v in np.ravel(inertia)])
    for i, v in enumerate(inertia):
        require_positive(f"plant head inertia[{i}]", v)
    ranges = np.asarray(joint_ranges, dtype=float)
    limits = np.asarray(torque_limits, dtype=float)
    if ranges.shape != (2, 2) or limits.shape != (2,) or not (np.isfinite(ranges).all() and np.isfinite(limits).all()):
        raise ParameterError(f"plant head joint ranges {ranges.tolist()} / torque limits {limits.tolist()} must be finite, shapes (2, 2) / (2,)")
    for i, name in enumerate(("pan_limits", "tilt_limits")):
        lo, hi = getattr(params, name)
        if lo < ranges[i, 0] or hi > ranges[i, 1]:
            raise ParameterError(f"head {name} = ({lo}, {hi}) [rad] exceed the plant's joint range "
                                 f"({ranges[i, 0]}, {ranges[i, 1]}) [rad]")
        if params.torque_limit[i] > limits[i]:
            raise ParameterError(f"head torque_limit[{i}] = {params.torque_limit[i]} [N m] exceeds the plant's drive "
                                 f"limit {limits[i]} [N m]")
    return dataclasses.replace(params, inertia=inertia)


# --------------------------------------------------------------------------------------------
# packed parameters and state of the kernels
# --------------------------------------------------------------------------------------------

#: packed parameters (:func:`pack_params`)
(HP_PITCH_OFFSET, HP_PAN_LO, HP_PAN_HI, HP_TILT_LO, HP_TILT_HI, HP_MAX_DT, HP_VMAX0, HP_VMAX1, HP_TAU_F, HP_K0, HP_K1,
 HP_KF0, HP_KF1, HP_ES0, HP_ES1, HP_I0, HP_I1, HP_ZETA, HP_LIM0, HP_LIM1) = range(20)
N_HP = 20
#: kernel state (:func:`new_state`): started, reference, goal (valid flag, pan, tilt), previous
#: angle, filtered velocity, previous time, held flag, held samples, fault (0 ok, 1 NaN angle,
#: 2 time not increasing), the loop tick of the last step (-1: none; the runtime's bookkeeping)
(HS_STARTED, HS_REF0, HS_REF1, HS_GOAL_SET, HS_GOAL0, HS_GOAL1, HS_PREV0, HS_PREV1, HS_QD0, HS_QD1, HS_T_PREV, HS_HELD,
 HS_HELD_SAMPLES, HS_FAULT, HS_DONE_TICK) = range(15)
N_HS = 15
#: kernel output (= LoopRecorder.head_cmd): qdot (2) | q_ref (2) | q_goal (2) | torque (2) |
#: stiffness (2) | hmd yaw, pitch (2) | held; then damping (2)
N_HOUT = 15


def pack_params(params: HeadParams) -> np.ndarray:
    """The parameters :func:`head_tick` reads, as one float array (N_HP,)."""
    p = params
    out = np.empty(N_HP)
    out[HP_PITCH_OFFSET] = p.pitch_offset
    out[HP_PAN_LO], out[HP_PAN_HI] = p.pan_limits
    out[HP_TILT_LO], out[HP_TILT_HI] = p.tilt_limits
    out[HP_MAX_DT] = p.max_dt
    out[HP_VMAX0], out[HP_VMAX1] = p.max_velocity
    out[HP_TAU_F] = 1.0 / (2.0 * math.pi * p.velocity_cutoff_hz)  # [s] velocity filter time constant, as filter_velocity()
    out[HP_K0], out[HP_K1] = p.stiffness
    out[HP_KF0], out[HP_KF1] = p.stiffness_far
    out[HP_ES0], out[HP_ES1] = p.soft_error
    out[HP_I0], out[HP_I1] = p.inertia
    out[HP_ZETA] = p.damping_ratio
    out[HP_LIM0], out[HP_LIM1] = p.torque_limit
    return out


def new_state() -> np.ndarray:
    """A fresh kernel state (not started, no goal)."""
    hs = np.zeros(N_HS)
    hs[HS_DONE_TICK] = -1.0
    return hs


@njit
def _pymax(a, b):  # pragma: no cover - compiled
    """Python's ``max(a, b)`` (the first unless the second is larger: signed zeros as Python)."""
    return b if b > a else a


@njit
def _pymin(a, b):  # pragma: no cover - compiled
    return b if b < a else a


@njit
def _split(a):  # pragma: no cover - compiled
    t = 134217729.0 * a  # 2**27 + 1 (Dekker)
    hi = t - (t - a)
    return hi, a - hi


@njit
def py_hypot(x, y):  # pragma: no cover - compiled
    """CPython's ``math.hypot(x, y)`` bit for bit (its vector_norm: lossless scaling and
    squaring, compensated sums, one differential correction) — libm's hypot differs from it in
    the last bit for ~0.2 % of arguments."""
    x = abs(x)
    y = abs(y)
    if x != x or y != y:
        if x == np.inf or y == np.inf:
            return np.inf
        return np.nan
    mx = _pymax(x, y)
    if mx == np.inf:
        return mx
    if mx == 0.0:
        return mx
    _, e = math.frexp(mx)
    if e < -1023:  # pragma: no cover - subnormal maxima (CPython rescales by DBL_MIN first)
        dmin = 2.2250738585072014e-308
        return dmin * py_hypot(x / dmin, y / dmin)
    scale = math.ldexp(1.0, -e)
    csum, frac1, frac2 = 1.0, 0.0, 0.0
    for v in (x, y):
        v = v * scale
        p = v * v  # dl_mul: exact product p + lo
        vh, vl = _split(v)
        lo = ((vh * vh - p) + 2.0 * vh * vl) + vl * vl
        s = csum + p  # dl_fast_sum
        slo = (csum - s) + p
        csum = s
        frac1 += lo
        frac2 += slo
    h = math.sqrt(csum - 1.0 + (frac1 + frac2))
    p = -h * h
    hh, hl = _split(-h)
    h2, h2l = _split(h)
    lo = ((hh * h2 - p) + hh * h2l + hl * h2) + hl * h2l
    s = csum + p
    slo = (csum - s) + p
    csum = s
    frac1 += lo
    frac2 += slo
    x = csum - 1.0 + (frac1 + frac2)
    h += x / (2.0 * h)
    return h / scale


# --------------------------------------------------------------------------------------------
# the law: compiled kernels on packed parameters and state (the one implementation: the
# lockstep runtime's fused loop calls head_tick, HeadController calls the same kernels)
# --------------------------------------------------------------------------------------------


@njit
def _stiffness1(k0, kf, es, e):  # pragma: no cover - compiled
    """Secant stiffness K(e) [N m/rad] of one joint: K0 within e_s, slope K_far beyond."""
    a = abs(e)
    if a <= es:
        return k0
    return (k0 * es + kf * (a - es)) / a


@njit
def _damping1(zeta, k, inertia):  # pragma: no cover - compiled
    """D = 2 zeta sqrt(K I) [N m s/rad] of one joint."""
    return 2.0 * zeta * math.sqrt(k * inertia)


@njit
def _lowpass1(v, q, q_prev, dt, tau_f):  # pragma: no cover - compiled
    """One joint's filtered velocity [rad/s]: finite difference through a first-order low-pass."""
    alpha = dt / (dt + tau_f)
    return v + alpha * ((q - q_prev) / dt - v)


@njit
def _goal(hp, hmd_yaw, hmd_pitch):  # pragma: no cover - compiled
    """Goal (pan, tilt) [rad] from finite HMD yaw/pitch [rad] (wrapped, offset, clipped)."""
    pan = math.atan2(math.sin(hmd_yaw), math.cos(hmd_yaw))
    tilt = hmd_pitch + hp[HP_PITCH_OFFSET]
    return (_pymin(_pymax(pan, hp[HP_PAN_LO]), hp[HP_PAN_HI]), _pymin(_pymax(tilt, hp[HP_TILT_LO]), hp[HP_TILT_HI]))


@njit
def _plan(hp, r0, r1, g0, g1, dt):  # pragma: no cover - compiled
    """The reference (pan, tilt) [rad] one period ``dt`` [s] on from (r0, r1) towards (g0, g1)."""
    dtp = _pymin(dt, hp[HP_MAX_DT])
    d0, d1 = g0 - r0, g1 - r1
    scale = 1.0
    reach0, reach1 = hp[HP_VMAX0] * dtp, hp[HP_VMAX1] * dtp
    if abs(d0) > reach0:
        scale = reach0 / abs(d0)
    if abs(d1) > reach1:
        scale = _pymin(scale, reach1 / abs(d1))
    return (_pymin(_pymax(r0 + scale * d0, hp[HP_PAN_LO]), hp[HP_PAN_HI]),
            _pymin(_pymax(r1 + scale * d1, hp[HP_TILT_LO]), hp[HP_TILT_HI]))


@njit
def _law(hp, q0, q1, v0, v1, r0, r1):  # pragma: no cover - compiled
    """Eq. 3.7 per joint: (tau0, tau1 [N m], K0, K1 [N m/rad], D0, D1 [N m s/rad])."""
    e0, e1 = r0 - q0, r1 - q1
    ka = _stiffness1(hp[HP_K0], hp[HP_KF0], hp[HP_ES0], e0)
    kb = _stiffness1(hp[HP_K1], hp[HP_KF1], hp[HP_ES1], e1)
    da = _damping1(hp[HP_ZETA], ka, hp[HP_I0])
    db = _damping1(hp[HP_ZETA], kb, hp[HP_I1])
    lim0, lim1 = hp[HP_LIM0], hp[HP_LIM1]
    ta = _pymin(_pymax(ka * e0 - da * v0, -lim0), lim0)
    tb = _pymin(_pymax(kb * e1 - db * v1, -lim1), lim1)
    return ta, tb, ka, kb, da, db


@njit
def head_set_reference(hp, hs, hmd_yaw, hmd_pitch):  # pragma: no cover - compiled
    """A new HMD sample (yaw, pitch [rad]) into state ``hs``: the goal, or (NaN/inf: tracking
    lost) the previous goal held and counted. Returns whether the sample was accepted."""
    if math.isfinite(hmd_yaw) and math.isfinite(hmd_pitch):
        hs[HS_GOAL0], hs[HS_GOAL1] = _goal(hp, hmd_yaw, hmd_pitch)
        hs[HS_GOAL_SET] = 1.0
        hs[HS_HELD] = 0.0
        return True
    hs[HS_HELD] = 1.0
    hs[HS_HELD_SAMPLES] += 1.0
    return False


@njit
def head_reset(hp, hs, q0, q1, t):  # pragma: no cover - compiled
    """Start at the measured angles (q0, q1) [rad] at ``t`` [s]: reference there (clipped),
    goal too unless one is set, velocity filter zeroed."""
    hs[HS_REF0] = _pymin(_pymax(q0, hp[HP_PAN_LO]), hp[HP_PAN_HI])
    hs[HS_REF1] = _pymin(_pymax(q1, hp[HP_TILT_LO]), hp[HP_TILT_HI])
    if hs[HS_GOAL_SET] == 0.0:
        hs[HS_GOAL0], hs[HS_GOAL1] = hs[HS_REF0], hs[HS_REF1]
        hs[HS_GOAL_SET] = 1.0
    hs[HS_QD0] = 0.0
    hs[HS_QD1] = 0.0
    hs[HS_PREV0] = q0
    hs[HS_PREV1] = q1
    hs[HS_T_PREV] = t
    hs[HS_STARTED] = 1.0


@njit
def head_hold(hs):  # pragma: no cover - compiled
    """Freeze the goal at the current reference (once started)."""
    if hs[HS_STARTED] != 0.0:
        hs[HS_GOAL0], hs[HS_GOAL1] = hs[HS_REF0], hs[HS_REF1]
        hs[HS_GOAL_SET] = 1.0


@njit
def head_update(hp, hs, q0, q1, t, out):  # pragma: no cover - compiled
    """One control tick on state ``hs``: measured angles (q0, q1) [rad] at ``t`` [s] -> the
    velocity filter, the planner step and eq. 3.7. Writes ``out`` (N_HOUT; its HMD slots 10-11
    untouched) and returns True; a NaN/inf angle (``hs[HS_FAULT]`` = 1) or a time that does
    not increase (2) returns False with nothing else changed. The first call starts at (q0, q1)."""
    if not (math.isfinite(q0) and math.isfinite(q1)):
        hs[HS_FAULT] = 1.0
        return False
    if hs[HS_STARTED] == 0.0:
        head_reset(hp, hs, q0, q1, t)
    else:
        dt = t - hs[HS_T_PREV]
        if dt <= 0.0:
            hs[HS_FAULT] = 2.0
            return False
        if dt > hp[HP_MAX_DT]:  # a finite difference over a gap means nothing
            hs[HS_QD0] = 0.0
            hs[HS_QD1] = 0.0
        else:
            hs[HS_QD0] = _lowpass1(hs[HS_QD0], q0, hs[HS_PREV0], dt, hp[HP_TAU_F])
            hs[HS_QD1] = _lowpass1(hs[HS_QD1], q1, hs[HS_PREV1], dt, hp[HP_TAU_F])
        # the goal is set: by the HMD or at reset
        hs[HS_REF0], hs[HS_REF1] = _plan(hp, hs[HS_REF0], hs[HS_REF1], hs[HS_GOAL0], hs[HS_GOAL1], dt)
    hs[HS_PREV0] = q0
    hs[HS_PREV1] = q1
    hs[HS_T_PREV] = t
    r0, r1 = hs[HS_REF0], hs[HS_REF1]
    v0, v1 = hs[HS_QD0], hs[HS_QD1]
    ta, tb, ka, kb, da, db = _law(hp, q0, q1, v0, v1, r0, r1)
    out[0], out[1] = v0, v1
    out[2], out[3] = r0, r1
    out[4], out[5] = hs[HS_GOAL0], hs[HS_GOAL1]
    out[6], out[7] = ta, tb
    out[8], out[9] = ka, kb
    out[12] = hs[HS_HELD]
    out[13], out[14] = da, db
    return True


@njit
def head_tick(hp, hs, q0, q1, hmd_yaw, hmd_pitch, t, out):  # pragma: no cover - compiled
    """:func:`head_set_reference` (``hmd_yaw``, ``hmd_pitch`` [rad]) then :func:`head_update`
    (angles ``q0``, ``q1`` [rad] at ``t`` [s]) on the packed parameters ``hp`` and state
    ``hs``: what :class:`HeadController` does with the same calls. Writes ``out`` (N_HOUT:
    qdot, q_ref, q_goal, torque, stiffness, hmd, held, damping) and returns True; a NaN/inf
    angle sets ``hs[HS_FAULT]`` and returns False (nothing applied)."""
    head_set_reference(hp, hs, hmd_yaw, hmd_pitch)
    if not head_update(hp, hs, q0, q1, t, out):
        return False
    out[10], out[11] = hmd_yaw, hmd_pitch
    return True



@njit
def look_at_tool(site_xpos, site_xmat, site, tool_offset, cam):  # pragma: no cover - compiled
    """The simulated HMD of the lockstep runtime: (yaw, pitch) [rad] from the head camera
    ``cam`` (3,) to the tool point ``tool_offset`` [m] along the TCP z axis (pitch > 0 looks
    up), as the runtime computed it in Python (same operations; CPython's hypot)."""
    dx = site_xpos[site, 0] + tool_offset * site_xmat[site, 2] - cam[0]
    dy = site_xpos[site, 1] + tool_offset * site_xmat[site, 5] - cam[1]
    dz = site_xpos[site, 2] + tool_offset * site_xmat[site, 8] - cam[2]
    return math.atan2(dy, dx), math.atan2(dz, py_hypot(dx, dy))


# --------------------------------------------------------------------------------------------
# the law as pure functions (validated wrappers around the kernels above)
# --------------------------------------------------------------------------------------------


def desired_angles(params: HeadParams, hmd_yaw: float, hmd_pitch: float) -> np.ndarray:
    """Goal ``[pan, tilt]`` [rad] from the HMD yaw and pitch [rad]: pan = yaw wrapped to
    (-pi, pi], tilt = pitch + pitch_offset, both clipped to the joint bounds.
    Raises :class:`HeadInputError` for a non-finite angle (the wrapper holds instead)."""
    if not (math.isfinite(hmd_yaw) and math.isfinite(hmd_pitch)):
        raise HeadInputError(f"HMD yaw/pitch = ({hmd_yaw}, {hmd_pitch}) is not finite")
    return np.array(_goal(pack_params(params), float(hmd_yaw), float(hmd_pitch)))


def plan_step(params: HeadParams, q_ref: np.ndarray, q_goal: np.ndarray, dt: float) -> np.ndarray:
    """Advance the reference ``q_ref`` towards ``q_goal`` by one period ``dt`` [s].

    The step is a straight line in joint space, scaled so that no joint moves faster than
    ``max_velocity`` (both joints arrive together); ``dt`` is capped at ``max_dt`` so a gap
    never makes the reference jump. The result is clipped to the joint bounds."""
    r0, r1 = _pair_in("q_ref", q_ref)
    g0, g1 = _pair_in("q_goal", q_goal)
    return np.array(_plan(pack_params(params), r0, r1, g0, g1, float(dt)))


def filter_velocity(
    params: HeadParams, q: np.ndarray, q_prev: np.ndarray, qdot_prev: np.ndarray, dt: float
) -> np.ndarray:
    """Joint velocity [rad/s]: finite difference (q - q_prev)/dt (forward Euler) through a
    first-order low-pass with cut-off ``velocity_cutoff_hz``: alpha = dt / (dt + 1/(2 pi f_c))."""
    tau_f = 1.0 / (2.0 * math.pi * params.velocity_cutoff_hz)  # [s] filter time constant
    q0, q1 = _pair_in("q", q)
    p0, p1 = _pair_in("q_prev", q_prev)
    v0, v1 = _pair_in("qdot_prev", qdot_prev)
    dt = float(dt)
    return np.array([_lowpass1(v0, q0, p0, dt, tau_f), _lowpass1(v1, q1, p1, dt, tau_f)])


def stiffness(params: HeadParams, error: np.ndarray) -> np.ndarray:
    """Error-dependent (secant) stiffness diag K(e) [N m/rad].

    K0 for |e| <= e_s; beyond, the spring torque grows with slope K_far only:
    K(e) |e| = K0 e_s + K_far (|e| - e_s). Continuous, monotone torque, softer for large e."""
    e = _pair_in("error", error)
    k0, kf, es = params.stiffness, params.stiffness_far, params.soft_error
    return np.array([_stiffness1(float(k0[i]), float(kf[i]), float(es[i]), e[i]) for i in range(2)])


def damping(params: HeadParams, k: np.ndarray) -> np.ndarray:
    """Damping diag D = 2 zeta sqrt(K I) [N m s/rad] for stiffness ``k`` [N m/rad] and the
    joint inertias I [kg m^2]: damping ratio zeta on each decoupled joint."""
    kk = _pair_in("stiffness", k)
    z, inertia = float(params.damping_ratio), params.inertia
    return np.array([_damping1(z, kk[i], float(inertia[i])) for i in range(2)])


def head_torque(params: HeadParams, q: np.ndarray, qdot: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Eq. 3.7: tau = K(e) (q_ref - q) - D(e) qdot, clipped to +-torque_limit [N m].

    ``q`` [rad] and ``qdot`` [rad/s] are the head state (measured angle, filtered velocity),
    ``q_ref`` [rad] the planner's reference; all shape (2,). Raises :class:`HeadInputError`
    on NaN/inf input."""
    q0, q1 = _pair_in("q", q)
    v0, v1 = _pair_in("qdot", qdot)
    r0, r1 = _pair_in("q_ref", q_ref)
    t0, t1, _, _, _, _ = _law(pack_params(params), q0, q1, v0, v1, r0, r1)
    return np.array([t0, t1])


def _pair_in(name: str, value: Any) -> tuple[float, float]:
    """Two finite floats from a shape-(2,) input, or :class:`HeadInputError` naming it."""
    try:
        n = len(value)
    except TypeError:
        n = -1
    if n != 2 or (isinstance(value, np.ndarray) and value.ndim != 1):
        raise HeadInputError(f"{name} must be a [pan, tilt] vector of shape (2,), got {value!r}")
    try:
        a, b = float(value[0]), float(value[1])
    except (TypeError, ValueError) as exc:
        raise HeadInputError(f"{name} must hold two numbers, got {value!r}") from exc
    if not (math.isfinite(a) and math.isfinite(b)):
        raise HeadInputError(f"{name} = [{a}, {b}] is not finite (NaN or inf)")
    return a, b


# --------------------------------------------------------------------------------------------
# stateful wrapper for the 1 kHz loop
# --------------------------------------------------------------------------------------------


class HeadCommand(NamedTuple):
    """One control tick's output; pairs ``(pan, tilt)`` of floats (tuples, not arrays: at
    1 kHz six small ndarrays would cost more than the law itself)."""

    torque: tuple[float, float]  # [N m], within +-torque_limit
    q_ref: tuple[float, float]  # [rad] interpolated reference used by the law
    q_goal: tuple[float, float]  # [rad] goal from the HMD (held on a bad HMD sample)
    qdot: tuple[float, float]  # [rad/s] filtered joint velocity
    stiffness: tuple[float, float]  # [N m/rad] K(e) in force
    damping: tuple[float, float]  # [N m s/rad] D(e) in force
    reference_held: bool  # the latest HMD sample was NaN/inf and the previous goal is held


class HeadController:
    """Thin class around the kernels: packed parameters :attr:`packed` (:func:`pack_params`)
    and state :attr:`state` (:func:`new_state`: planner reference, goal, previous angle,
    filtered velocity), validated input, :class:`HeadCommand` output.

    ``set_reference(yaw, pitch)`` at the data rate (200 Hz), ``update(q, t)`` at the control
    rate (1 kHz); ``hold()`` freezes the goal at the current reference (pause, standby);
    ``reset(q, t)`` starts the reference at the measured angles so engagement is smooth.
    The same calls on the same inputs give what :func:`head_tick` gives (the lockstep loop)."""

    def __init__(self, params: HeadParams | None = None) -> None:
        self.params = params if params is not None else HeadParams.from_config()
        #: the kernels' packed parameters (N_HP,) and state (N_HS,)
        self.packed = pack_params(self.params)
        self.state = new_state()
        self._out = np.zeros(N_HOUT)

    @property
    def held_samples(self) -> int:
        """Number of HMD samples rejected (NaN/inf) and held over."""
        return int(self.state[HS_HELD_SAMPLES])

    @property
    def q_ref(self) -> np.ndarray | None:
        """Current interpolated reference [rad] (None before the first update)."""
        hs = self.state
        return np.array([hs[HS_REF0], hs[HS_REF1]]) if hs[HS_STARTED] != 0.0 else None

    @property
    def q_goal(self) -> np.ndarray | None:
        """Current goal [rad] (None before the first valid HMD sample or update)."""
        hs = self.state
        return np.array([hs[HS_GOAL0], hs[HS_GOAL1]]) if hs[HS_GOAL_SET] != 0.0 else None

    def reset(self, q: np.ndarray, t: float) -> None:
        """Start at the measured angles ``q`` [rad] at time ``t`` [s] (velocity filter zeroed)."""
        q0, q1 = _pair_in("q", q)
        head_reset(self.packed, self.state, q0, q1, _finite_time(t))

    def set_reference(self, hmd_yaw: float, hmd_pitch: float) -> bool:
        """New HMD orientation [rad]; returns False (and holds the previous goal) if it is
        NaN/inf. Before any valid sample the goal is the reference itself (no motion)."""
        try:
            yaw, pitch = float(hmd_yaw), float(hmd_pitch)
        except (TypeError, ValueError) as exc:
            raise HeadInputError(f"HMD yaw/pitch must be numbers, got ({hmd_yaw!r}, {hmd_pitch!r})") from exc
        return bool(head_set_reference(self.packed, self.state, yaw, pitch))

    def hold(self) -> None:
        """Freeze the goal at the current reference (no further motion)."""
        head_hold(self.state)

    def update(self, q: np.ndarray, t: float) -> HeadCommand:
        """One control tick: measured angles ``q`` [rad] at time ``t`` [s] -> torque.

        The first call (without :meth:`reset`) starts at ``q``. Raises :class:`HeadInputError`
        for NaN/inf angles or a time that does not increase (the state is left as it was)."""
        q0, q1 = _pair_in("q", q)
        t = _finite_time(t)
        hs = self.state
        if not head_update(self.packed, hs, q0, q1, t, self._out):
            hs[HS_FAULT] = 0.0  # nothing was applied: the controller goes on from its last state
            raise HeadInputError(f"update time t = {t} s does not increase (previous {hs[HS_T_PREV]} s)")
        o = self._out.tolist()
        return HeadCommand((o[6], o[7]), (o[2], o[3]), (o[4], o[5]), (o[0], o[1]), (o[8], o[9]), (o[13], o[14]),
                           o[12] != 0.0)


def _finite_time(t: Any) -> float:
    return require_finite("time t", t, HeadInputError)
