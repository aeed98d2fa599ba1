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

The pure functions (:func:`desired_angles`, :func:`plan_step`, :func:`filter_velocity`,
:func:`stiffness`, :func:`damping`, :func:`head_torque`) hold the law; :class:`HeadController`
is the thin stateful wrapper for the 1 kHz loop (planner reference, previous angle,
filtered velocity) with the 200 Hz HMD input in :meth:`HeadController.set_reference`.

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
# the law: pure functions
# --------------------------------------------------------------------------------------------


def desired_angles(params: HeadParams, hmd_yaw: float, hmd_pitch: float) -> np.ndarray:
    """Goal ``[pan, tilt]`` [rad] from the HMD yaw and pitch [rad]: pan = yaw wrapped to
    (-pi, pi], tilt = pitch + pitch_offset, both clipped to the joint bounds.
    Raises :class:`HeadInputError` for a non-finite angle (the wrapper holds instead)."""
    if not (math.isfinite(hmd_yaw) and math.isfinite(hmd_pitch)):
        raise HeadInputError(f"HMD yaw/pitch = ({hmd_yaw}, {hmd_pitch}) is not finite")
    pan = math.atan2(math.sin(hmd_yaw), math.cos(hmd_yaw))
    tilt = hmd_pitch + params.pitch_offset
    return np.array(
        [
            min(max(pan, params.pan_limits[0]), params.pan_limits[1]),
            min(max(tilt, params.tilt_limits[0]), params.tilt_limits[1]),
        ]
    )


def plan_step(params: HeadParams, q_ref: np.ndarray, q_goal: np.ndarray, dt: float) -> np.ndarray:
    """Advance the reference ``q_ref`` towards ``q_goal`` by one period ``dt`` [s].

    The step is a straight line in joint space, scaled so that no joint moves faster than
    ``max_velocity`` (both joints arrive together); ``dt`` is capped at ``max_dt`` so a gap
    never makes the reference jump. The result is clipped to the joint bounds."""
    return np.array(_plan(params, float(q_ref[0]), float(q_ref[1]), float(q_goal[0]), float(q_goal[1]), dt))


def _plan(params: HeadParams, r0: float, r1: float, g0: float, g1: float, dt: float) -> tuple[float, float]:
    dt = min(dt, params.max_dt)
    d0, d1 = g0 - r0, g1 - r1
    scale = 1.0
    reach0, reach1 = params.max_velocity[0] * dt, params.max_velocity[1] * dt
    if abs(d0) > reach0:
        scale = reach0 / abs(d0)
    if abs(d1) > reach1:
        scale = min(scale, reach1 / abs(d1))
    lo0, hi0 = params.pan_limits
    lo1, hi1 = params.tilt_limits
    return (min(max(r0 + scale * d0, lo0), hi0), min(max(r1 + scale * d1, lo1), hi1))


def filter_velocity(
    params: HeadParams, q: np.ndarray, q_prev: np.ndarray, qdot_prev: np.ndarray, dt: float
) -> np.ndarray:
    """Joint velocity [rad/s]: finite difference (q - q_prev)/dt (forward Euler) through a
    first-order low-pass with cut-off ``velocity_cutoff_hz``: alpha = dt / (dt + 1/(2 pi f_c))."""
    tau_f = 1.0 / (2.0 * math.pi * params.velocity_cutoff_hz)  # [s] filter time constant
    alpha = dt / (dt + tau_f)
    return np.asarray(qdot_prev, dtype=float) + alpha * (
        (np.asarray(q, dtype=float) - np.asarray(q_prev, dtype=float)) / dt - np.asarray(qdot_prev, dtype=float)
    )


def _stiffness1(k0: float, kf: float, es: float, e: float) -> float:
    a = abs(e)
    if a <= es:
        return k0
    return (k0 * es + kf * (a - es)) / a


def stiffness(params: HeadParams, error: np.ndarray) -> np.ndarray:
    """Error-dependent (secant) stiffness diag K(e) [N m/rad].

    K0 for |e| <= e_s; beyond, the spring torque grows with slope K_far only:
    K(e) |e| = K0 e_s + K_far (|e| - e_s). Continuous, monotone torque, softer for large e."""
    k0, kf, es = params.stiffness, params.stiffness_far, params.soft_error
    return np.array([_stiffness1(k0[i], kf[i], es[i], float(error[i])) for i in range(2)])


def damping(params: HeadParams, k: np.ndarray) -> np.ndarray:
    """Damping diag D = 2 zeta sqrt(K I) [N m s/rad] for stiffness ``k`` [N m/rad] and the
    joint inertias I [kg m^2]: damping ratio zeta on each decoupled joint."""
    z, inertia = params.damping_ratio, params.inertia
    return np.array([2.0 * z * math.sqrt(float(k[i]) * inertia[i]) for i in range(2)])


def head_torque(params: HeadParams, q: np.ndarray, qdot: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Eq. 3.7: tau = K(e) (q_ref - q) - D(e) qdot, clipped to +-torque_limit [N m].

    ``q`` [rad] and ``qdot`` [rad/s] are the head state (measured angle, filtered velocity),
    ``q_ref`` [rad] the planner's reference; all shape (2,). Raises :class:`HeadInputError`
    on NaN/inf input."""
    q0, q1 = _pair_in("q", q)
    v0, v1 = _pair_in("qdot", qdot)
    r0, r1 = _pair_in("q_ref", q_ref)
    (t0, t1), _, _ = _law(params, q0, q1, v0, v1, r0, r1)
    return np.array([t0, t1])


def _law(
    params: HeadParams, q0: float, q1: float, v0: float, v1: float, r0: float, r1: float
) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
    """Eq. 3.7 per joint on validated floats: ((tau), (K), (D)). Plain floats: numpy costs
    ~100 us per tick on 2-vectors (np.clip, np.where), this ~3 us."""
    k0, kf, es = params.stiffness, params.stiffness_far, params.soft_error
    inertia, z, limit = params.inertia, params.damping_ratio, params.torque_limit
    e0, e1 = r0 - q0, r1 - q1
    ka = _stiffness1(k0[0], kf[0], es[0], e0)  # [N m/rad]
    kb = _stiffness1(k0[1], kf[1], es[1], e1)
    da = 2.0 * z * math.sqrt(ka * inertia[0])  # [N m s/rad]
    db = 2.0 * z * math.sqrt(kb * inertia[1])
    ta = min(max(ka * e0 - da * v0, -limit[0]), limit[0])  # [N m]
    tb = min(max(kb * e1 - db * v1, -limit[1]), limit[1])
    return (ta, tb), (ka, kb), (da, db)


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
    """Planner + velocity filter state around the law of :func:`head_torque`.

    ``set_reference(yaw, pitch)`` at the data rate (200 Hz), ``update(q, t)`` at the control
    rate (1 kHz); ``hold()`` freezes the goal at the current reference (pause, standby);
    ``reset(q, t)`` starts the reference at the measured angles so engagement is smooth."""

    def __init__(self, params: HeadParams | None = None) -> None:
        self.params = params if params is not None else HeadParams.from_config()
        self._alpha_tau = 1.0 / (2.0 * math.pi * self.params.velocity_cutoff_hz)  # [s]
        self._started = False
        self._ref = (0.0, 0.0)  # interpolated reference [rad]
        self._goal: tuple[float, float] | None = None  # goal from the HMD [rad]
        self._prev = (0.0, 0.0)  # previous measured angle [rad]
        self._qdot = (0.0, 0.0)  # filtered velocity [rad/s]
        self._t_prev = 0.0
        self._held = False
        #: number of HMD samples rejected (NaN/inf) and held over
        self.held_samples = 0

    @property
    def q_ref(self) -> np.ndarray | None:
        """Current interpolated reference [rad] (None before the first update)."""
        return np.array(self._ref) if self._started else None

    @property
    def q_goal(self) -> np.ndarray | None:
        """Current goal [rad] (None before the first valid HMD sample or update)."""
        return None if self._goal is None else np.array(self._goal)

    def reset(self, q: np.ndarray, t: float) -> None:
        """Start at the measured angles ``q`` [rad] at time ``t`` [s] (velocity filter zeroed)."""
        q0, q1 = _pair_in("q", q)
        t = _finite_time(t)
        p = self.params
        self._ref = (min(max(q0, p.pan_limits[0]), p.pan_limits[1]), min(max(q1, p.tilt_limits[0]), p.tilt_limits[1]))
        if self._goal is None:
            self._goal = self._ref
        self._prev = (q0, q1)
        self._qdot = (0.0, 0.0)
        self._t_prev = t
        self._started = True

    def set_reference(self, hmd_yaw: float, hmd_pitch: float) -> bool:
        """New HMD orientation [rad]; returns False (and holds the previous goal) if it is
        NaN/inf. Before any valid sample the goal is the reference itself (no motion)."""
        try:
            yaw, pitch = float(hmd_yaw), float(hmd_pitch)
        except (TypeError, ValueError) as exc:
            raise HeadInputError(f"HMD yaw/pitch must be numbers, got ({hmd_yaw!r}, {hmd_pitch!r})") from exc
        if not (math.isfinite(yaw) and math.isfinite(pitch)):
            self._held = True
            self.held_samples += 1
            return False
        g = desired_angles(self.params, yaw, pitch)
        self._goal = (float(g[0]), float(g[1]))
        self._held = False
        return True

    def hold(self) -> None:
        """Freeze the goal at the current reference (no further motion)."""
        if self._started:
            self._goal = self._ref

    def update(self, q: np.ndarray, t: float) -> HeadCommand:
        """One control tick: measured angles ``q`` [rad] at time ``t`` [s] -> torque.

        The first call (without :meth:`reset`) starts at ``q``. Raises :class:`HeadInputError`
        for NaN/inf angles or a time that does not increase."""
        q0, q1 = _pair_in("q", q)
        t = _finite_time(t)
        p = self.params
        if not self._started:
            self.reset((q0, q1), t)
        else:
            dt = t - self._t_prev
            if dt <= 0.0:
                raise HeadInputError(f"update time t = {t} s does not increase (previous {self._t_prev} s)")
            if dt > p.max_dt:
                self._qdot = (0.0, 0.0)  # a finite difference over a gap means nothing
            else:
                alpha = dt / (dt + self._alpha_tau)  # first-order low-pass, as filter_velocity()
                v0, v1 = self._qdot
                p0, p1 = self._prev
                self._qdot = (v0 + alpha * ((q0 - p0) / dt - v0), v1 + alpha * ((q1 - p1) / dt - v1))
            g = self._goal if self._goal is not None else self._ref
            self._ref = _plan(p, self._ref[0], self._ref[1], g[0], g[1], dt)
        self._prev = (q0, q1)
        self._t_prev = t
        r0, r1 = self._ref
        tau, k, d = _law(p, q0, q1, self._qdot[0], self._qdot[1], r0, r1)
        goal = self._goal if self._goal is not None else self._ref
        return HeadCommand(tau, self._ref, goal, self._qdot, k, d, self._held)


def _finite_time(t: Any) -> float:
    try:
        x = float(t)
    except (TypeError, ValueError) as exc:
        raise HeadInputError(f"time t must be a number, got {t!r}") from exc
    if not math.isfinite(x):
        raise HeadInputError(f"time t = {x} is not finite")
    return x


# --------------------------------------------------------------------------------------------
# the same controller as a compiled kernel (the lockstep runtime's fused loop)
# --------------------------------------------------------------------------------------------

from ._jit import njit  # noqa: E402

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
    out[HP_TAU_F] = 1.0 / (2.0 * math.pi * p.velocity_cutoff_hz)  # [s], as HeadController._alpha_tau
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


@njit
def _stiffness1c(k0, kf, es, e):  # pragma: no cover - compiled
    a = abs(e)
    if a <= es:
        return k0
    return (k0 * es + kf * (a - es)) / a


@njit
def head_tick(hp, hs, q0, q1, hmd_yaw, hmd_pitch, t, out):  # pragma: no cover - compiled
    """:meth:`HeadController.set_reference` (``hmd_yaw``, ``hmd_pitch`` [rad]) then
    :meth:`HeadController.update` (angles ``q0``, ``q1`` [rad] at ``t`` [s]) on the packed
    parameters ``hp`` and state ``hs`` — the same operations in the same order, bit for bit.
    Writes ``out`` (N_HOUT: qdot, q_ref, q_goal, torque, stiffness, hmd, held, damping) and
    returns True; a NaN/inf angle sets ``hs[HS_FAULT]`` and returns False (nothing applied)."""
    # set_reference
    if math.isfinite(hmd_yaw) and math.isfinite(hmd_pitch):
        pan = math.atan2(math.sin(hmd_yaw), math.cos(hmd_yaw))
        tilt = hmd_pitch + hp[HP_PITCH_OFFSET]
        hs[HS_GOAL0] = _pymin(_pymax(pan, hp[HP_PAN_LO]), hp[HP_PAN_HI])
        hs[HS_GOAL1] = _pymin(_pymax(tilt, hp[HP_TILT_LO]), hp[HP_TILT_HI])
        hs[HS_GOAL_SET] = 1.0
        hs[HS_HELD] = 0.0
    else:
        hs[HS_HELD] = 1.0
        hs[HS_HELD_SAMPLES] += 1.0
    # update
    if not (math.isfinite(q0) and math.isfinite(q1)):
        hs[HS_FAULT] = 1.0
        return False
    if hs[HS_STARTED] == 0.0:  # reset(q, t)
        hs[HS_REF0] = _pymin(_pymax(q0, hp[HP_PAN_LO]), hp[HP_PAN_HI])
        hs[HS_REF1] = _pymin(_pymax(q1, hp[HP_TILT_LO]), hp[HP_TILT_HI])
        if hs[HS_GOAL_SET] == 0.0:
            hs[HS_GOAL0], hs[HS_GOAL1] = hs[HS_REF0], hs[HS_REF1]
            hs[HS_GOAL_SET] = 1.0
        hs[HS_QD0] = 0.0
        hs[HS_QD1] = 0.0
        hs[HS_STARTED] = 1.0
    else:
        dt = t - hs[HS_T_PREV]
        if dt <= 0.0:
            hs[HS_FAULT] = 2.0
            return False
        if dt > hp[HP_MAX_DT]:
            hs[HS_QD0] = 0.0
            hs[HS_QD1] = 0.0
        else:
            alpha = dt / (dt + hp[HP_TAU_F])
            v0, v1 = hs[HS_QD0], hs[HS_QD1]
            hs[HS_QD0] = v0 + alpha * ((q0 - hs[HS_PREV0]) / dt - v0)
            hs[HS_QD1] = v1 + alpha * ((q1 - hs[HS_PREV1]) / dt - v1)
        # _plan
        r0, r1 = hs[HS_REF0], hs[HS_REF1]
        g0, g1 = hs[HS_GOAL0], hs[HS_GOAL1]  # the goal is set: by the HMD or at reset
        dtp = _pymin(dt, hp[HP_MAX_DT])
        d0, d1 = g0 - r0, g1 - r1
        scale = 1.0
        reach0, reach1 = hp[HP_VMAX0] * dtp, hp[HP_VMAX1] * dtp
        if abs(d0) > reach0:
            scale = reach0 / abs(d0)
        if abs(d1) > reach1:
            scale = _pymin(scale, reach1 / abs(d1))
        hs[HS_REF0] = _pymin(_pymax(r0 + scale * d0, hp[HP_PAN_LO]), hp[HP_PAN_HI])
        hs[HS_REF1] = _pymin(_pymax(r1 + scale * d1, hp[HP_TILT_LO]), hp[HP_TILT_HI])
    hs[HS_PREV0] = q0
    hs[HS_PREV1] = q1
    hs[HS_T_PREV] = t
    # _law
    r0, r1 = hs[HS_REF0], hs[HS_REF1]
    v0, v1 = hs[HS_QD0], hs[HS_QD1]
    e0, e1 = r0 - q0, r1 - q1
    ka = _stiffness1c(hp[HP_K0], hp[HP_KF0], hp[HP_ES0], e0)
    kb = _stiffness1c(hp[HP_K1], hp[HP_KF1], hp[HP_ES1], e1)
    z = hp[HP_ZETA]
    da = 2.0 * z * math.sqrt(ka * hp[HP_I0])
    db = 2.0 * z * math.sqrt(kb * hp[HP_I1])
    lim0, lim1 = hp[HP_LIM0], hp[HP_LIM1]
    ta = _pymin(_pymax(ka * e0 - da * v0, -lim0), lim0)
    tb = _pymin(_pymax(kb * e1 - db * v1, -lim1), lim1)
    out[0], out[1] = v0, v1
    out[2], out[3] = r0, r1
    out[4], out[5] = hs[HS_GOAL0], hs[HS_GOAL1]
    out[6], out[7] = ta, tb
    out[8], out[9] = ka, kb
    out[10], out[11] = hmd_yaw, hmd_pitch
    out[12] = hs[HS_HELD]
    out[13], out[14] = da, db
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
