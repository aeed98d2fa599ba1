"""The bilateral teleoperation loop at the control rate (thesis 3.1.1 control threads, 3.2.3,
3.3.2): virtual device -> mapping -> channel delay -> reference interpolation -> impedance law
-> arm, and arm -> external wrench estimate -> channel delay -> haptic rendering -> device.

:class:`TeleopCore` keeps every piece of loop state in preallocated arrays and advances it
with :func:`teleop_tick`, one compiled function per control tick that calls the laws of
:mod:`~teleonudge.plant.arm_control`, :mod:`~teleonudge.plant.haptic` and
:mod:`~teleonudge.plant.device`. Two execution paths run the *same* tick:

- **fused** (MuJoCo, the lockstep runtime): :func:`teleop_run` calls MuJoCo's ``mj_step1`` /
  ``mj_step2`` from compiled code (the entry points of the libmujoco that the ``mujoco``
  package ships, called by address: the loop is cached on disk like the other kernels) around
  each tick, so ``n`` control ticks cost one call from Python — the per-millisecond
  interpreter overhead that dominates such loops is gone;
- **stepwise**: Python calls ``mj_step1``, :func:`teleop_tick`, ``mj_step2`` per tick (any
  plant exposing the arrays; used when the fused path is unavailable, and in the tests to show
  both paths give identical trajectories).

Modes (``ctl[C_MODE]``): 0 = hold (the arm holds its reference, nothing rendered), 1 = handshake
(the device centres its handle; the arm's reference moves to the command set by the caller),
2 = engaged (teleoperation), 3 = pause (hold, handle free). The clutch (``ctl[C_CLUTCH]``,
engaged only) freezes the command and decouples the handle (nothing rendered); releasing it
re-anchors the mapping at the handle's pose and the last command, so the robot does not jump.
"""

from __future__ import annotations

import ctypes
import glob
import math
import os
from typing import Any

import numpy as np

from teleonudge.models.config import ParameterError

from ._jit import COMPILED, njit
from .arm_control import (
    ImpedanceGains,
    cholesky_solve6,
    hinge_chain_terms,
    impedance_law_factored,
    interpolate_reference,
    jjt_factor,
    matrix_from_quat,
    quat_from_matrix,
)
from .device import D_P, D_Q, D_STATE, D_V, D_W, DeviceConfig, device_step
from .head import HS_DONE_TICK, HS_FAULT, N_HOUT, head_tick, look_at_tool, new_state
from .haptic import (
    HapticGains,
    clamp_to_box,
    contact_feedback_wrench,
    coupling_wrench,
    guidance_wrench,
    insertion_nudge_wrench,
    limit_wrench,
    map_to_handle,
    map_to_robot,
)

__all__ = ["TeleopCore", "LoopRecorder", "teleop_tick", "teleop_run", "record_rows", "accumulate_tick", "fused_available",
           "MODE_HOLD", "MODE_HANDSHAKE", "MODE_ENGAGED", "MODE_PAUSE", "ARM_ROW", "HAPTIC_ROW", "HEAD_ROW"]

MODE_HOLD, MODE_HANDSHAKE, MODE_ENGAGED, MODE_PAUSE = 0, 1, 2, 3

# ctl layout (inputs written by the runtime between calls)
(C_MODE, C_CLUTCH, C_CLUTCH_PREV, C_SG, C_SWS, C_SHAP, C_GINS, C_TARGET_VALID, C_TP, _C1, _C2, C_TQ, _C3, _C4, _C5,
 C_DT, C_FILTER, C_LIN_STEP, C_ANG_STEP, C_PAYLOAD, _C6, _C7, C_WS_MIN, _C8, _C9, C_WS_MAX, _C10, _C11) = range(28)
N_CTL = 28
# map layout: p_h0 (3) | q_h0 (4) | p_r0 (3) | q_r0 (4)
M_PH0, M_QH0, M_PR0, M_QR0 = 0, 3, 7, 10
N_MAP = 14
# ee layout: p (3) | q (4) | twist (6)
E_P, E_Q, E_TW = 0, 3, 7
N_EE = 13
# hap rows: coupling, contact, guidance, insertion, raw sum, rendered total, wall
R_COUPLING, R_CONTACT, R_GUIDANCE, R_INSERTION, R_RAW, R_TOTAL, R_WALL = range(7)
# counters: ticks, singular, rate-limited, saturated, haptic rate-limited, haptic clamped
K_TICKS, K_SINGULAR, K_RATE, K_SATURATED, K_HRATE, K_HCLAMP, K_CLUTCH_EVENTS = range(7)
# feedback line entries: TCP p (3) | q (4) | external wrench (6)
N_FB = 13
# teleop_tick's scratch: vectors (<= 8 values) and 3x3 matrices
N_SV, N_SM = 18, 11
# recorder (LoopRecorder.ints): ticks per row, tick of row 0, rows held, capacity, rows lost to a
# full buffer, state codes written into the rows (global, avatar, haptic), grasped flag, head
# command valid
(RI_DIV, RI_ORIGIN, RI_ROWS, RI_CAP, RI_LOST, RI_GLOBAL, RI_AVATAR, RI_HAPTIC, RI_GRASPED, RI_HEAD_VALID) = range(10)
N_RI = 10
# values per sensor-log row after t (plant/logs.py ARM_SCHEMA, HAPTIC_SCHEMA, HEAD_SCHEMA)
ARM_ROW, HAPTIC_ROW, HEAD_ROW = 58, 51, 17
# head command (LoopRecorder.head_cmd): qdot (2) | q_ref (2) | q_goal (2) | torque (2) | stiffness (2) | hmd (2) | held
N_HEAD_CMD = 13
# accumulators (LoopRecorder.acc): int |u_op| dt [N s], int |u_op|^2 dt [N^2 s], max |F_ext| engaged [N]
A_EFFORT, A_EFFORT_SQ, A_MAX_CONTACT = range(3)


def _inlined(fn: Any) -> Any:
    """``fn`` (a compiled law of arm_control / haptic / device) compiled again for IR inlining
    into :func:`teleop_tick`: called as a function, each of its array arguments costs reference
    counting per call (~1 us of the ~7 us tick, measured); inlined, none. The same code, so the
    same numbers. Without numba: the plain function."""
    if not COMPILED:  # pragma: no cover
        return fn
    from teleonudge.models.jit import numba

    return numba.njit(inline="always", nogil=True)(fn.py_func)


_i_hinge_chain_terms = _inlined(hinge_chain_terms)
_i_quat_from_matrix = _inlined(quat_from_matrix)
_i_jjt_factor = _inlined(jjt_factor)
_i_cholesky_solve6 = _inlined(cholesky_solve6)
_i_matrix_from_quat = _inlined(matrix_from_quat)
_i_map_to_handle = _inlined(map_to_handle)
_i_coupling_wrench = _inlined(coupling_wrench)
_i_contact_feedback_wrench = _inlined(contact_feedback_wrench)
_i_guidance_wrench = _inlined(guidance_wrench)
_i_insertion_nudge_wrench = _inlined(insertion_nudge_wrench)
_i_limit_wrench = _inlined(limit_wrench)
_i_device_step = _inlined(device_step)
_i_map_to_robot = _inlined(map_to_robot)
_i_clamp_to_box = _inlined(clamp_to_box)
_i_interpolate_reference = _inlined(interpolate_reference)
_i_impedance_law_factored = _inlined(impedance_law_factored)


@njit
def teleop_tick(qpos, qvel, qfrc_constraint, ctrl, site_xpos, site_xmat, xanchor, xaxis, subtree_com,
                subtree_mass, gravity, qadr, vadr, act, jnt_ids, body_ids, site,
                arm_gains, q0, k_null, d_null, tau_limit, hap_gains, dev_params, R_WH,
                ctl, mapping, op, grip, tau, tau_ext, ee, wext_raw, wext, tare, ref, cmd, handle, hap,
                cmd_line, fb_line, fb_delayed, counters, J, grav, L, sv, sm):  # pragma: no cover - compiled
    """One control tick (module docstring). Reads MuJoCo's position-stage arrays (call after
    ``mj_step1``), writes the arm torques into ``ctrl``; everything else is loop state.
    ``sv`` (N_SV, 8) and ``sm`` (N_SM, 3, 3) are scratch for the tick's vectors and rotation
    matrices (preallocated by the caller: ~30 heap allocations per tick saved)."""
    dt = ctl[C_DT]
    mode = int(ctl[C_MODE])
    q = sv[0, :7]
    qd = sv[1, :7]
    tc = sv[2, :7]
    for i in range(7):
        q[i] = qpos[qadr[i]]
        qd[i] = qvel[vadr[i]]
        tc[i] = qfrc_constraint[vadr[i]]
        tau_ext[i] = tc[i]
    p = sv[3, :3]
    R = sm[0]
    for i in range(3):
        p[i] = site_xpos[site, i]
        for j in range(3):
            R[i, j] = site_xmat[site, 3 * i + j]
    _i_hinge_chain_terms(xanchor, xaxis, jnt_ids, body_ids, p, subtree_com, subtree_mass, gravity, J, grav)
    # the known payload (a held part) is compensated like the arm's own weight: g += J_lin^T (m g_vec)
    for c in range(7):
        grav[c] -= J[0, c] * ctl[C_PAYLOAD] + J[1, c] * ctl[C_PAYLOAD + 1] + J[2, c] * ctl[C_PAYLOAD + 2]
    # TCP state
    qq = sv[4, :4]
    _i_quat_from_matrix(R, qq)
    for i in range(3):
        ee[E_P + i] = p[i]
    for i in range(4):
        ee[E_Q + i] = qq[i]
    for r in range(6):
        s = 0.0
        for c in range(7):
            s += J[r, c] * qd[c]
        ee[E_TW + r] = s
    # external wrench estimate: F = (J J^T)^-1 J tau_ext, low-pass, tared
    jjt_damped = _i_jjt_factor(J, arm_gains, L)  # the impedance law below reuses L (same J this tick)
    if jjt_damped:
        counters[K_SINGULAR] += 1
    Jt = sv[5, :6]
    for r in range(6):
        s = 0.0
        for c in range(7):
            s += J[r, c] * tc[c]
        Jt[r] = s
    Fr = sv[6, :6]
    _i_cholesky_solve6(L, Jt, Fr)
    a = ctl[C_FILTER]
    for r in range(6):
        wext_raw[r] += a * (Fr[r] - wext_raw[r])
        wext[r] = wext_raw[r] - tare[r]
    # channel delay, robot -> handle: newest in, oldest out
    n_line = fb_line.shape[0]
    idx = counters[K_TICKS] % n_line
    for i in range(7):
        fb_line[idx, i] = ee[i]
    for i in range(6):
        fb_line[idx, 7 + i] = wext[i]
    old = (idx + 1) % n_line
    for i in range(N_FB):
        fb_delayed[i] = fb_line[old, i]
    # haptic rendering (engaged and not clutched: with the clutch pressed the handle is decoupled
    # from the robot, so the operator can re-centre it; the total falls to zero rate-limited)
    p_h = handle[D_P:D_P + 3]
    v_h = handle[D_V:D_V + 3]
    q_h = handle[D_Q:D_Q + 4]
    w_h = handle[D_W:D_W + 3]
    R_h = sm[1]
    _i_matrix_from_quat(q_h, R_h)
    R_h0 = sm[2]
    _i_matrix_from_quat(mapping[M_QH0:M_QH0 + 4], R_h0)
    R_r0 = sm[3]
    _i_matrix_from_quat(mapping[M_QR0:M_QR0 + 4], R_r0)
    s_ws = ctl[C_SWS]
    if mode == 2 and ctl[C_CLUTCH] <= 0.5:
        R_d = sm[4]
        _i_matrix_from_quat(fb_delayed[3:7], R_d)
        p_v = sv[7, :3]
        R_v = sm[5]
        _i_map_to_handle(fb_delayed[0:3], R_d, mapping[M_PH0:M_PH0 + 3], R_h0, mapping[M_PR0:M_PR0 + 3], R_r0, R_WH, s_ws, p_v, R_v)
        _i_coupling_wrench(p_h, R_h, v_h, w_h, p_v, R_v, ctl[C_SHAP], hap_gains, hap[R_COUPLING])
        prev_fb = sv[15, :6]
        for i in range(6):
            prev_fb[i] = hap[R_CONTACT, i]
        _i_contact_feedback_wrench(fb_delayed[7:13], R_WH, prev_fb, dt, hap_gains, hap[R_CONTACT])
        if ctl[C_TARGET_VALID] > 0.5:
            R_t = sm[6]
            _i_matrix_from_quat(ctl[C_TQ:C_TQ + 4], R_t)
            p_t = sv[8, :3]
            R_th = sm[7]
            _i_map_to_handle(ctl[C_TP:C_TP + 3], R_t, mapping[M_PH0:M_PH0 + 3], R_h0, mapping[M_PR0:M_PR0 + 3], R_r0, R_WH, s_ws, p_t, R_th)
            _i_guidance_wrench(p_h, R_h, p_t, R_th, ctl[C_SG], hap_gains, hap[R_GUIDANCE])
        else:
            for i in range(6):
                hap[R_GUIDANCE, i] = 0.0
        axis = sv[9, :3]
        for i in range(3):
            axis[i] = R_d[i, 2]
        _i_insertion_nudge_wrench(fb_delayed[7:13], R_WH, axis, ctl[C_GINS], hap_gains, hap[R_INSERTION])
        for i in range(6):
            hap[R_RAW, i] = hap[R_COUPLING, i] + hap[R_CONTACT, i] + hap[R_GUIDANCE, i] + hap[R_INSERTION, i]
    else:
        for rrow in range(5):
            for i in range(6):
                hap[rrow, i] = 0.0
    prev_total = sv[16, :6]
    for i in range(6):
        prev_total[i] = hap[R_TOTAL, i]
    hflags = _i_limit_wrench(hap[R_RAW], prev_total, dt, hap_gains, hap[R_TOTAL])
    if hflags & 1:
        counters[K_HRATE] += 1
    if hflags & 2:
        counters[K_HCLAMP] += 1
    # the device (eq. 4.3)
    wall = sv[10, :6]
    _i_device_step(handle, hap[R_TOTAL], op, dev_params, 1 if mode == 1 else 0, grip, dt, wall)
    for i in range(6):
        hap[R_WALL, i] = wall[i]
    # handle -> command (engaged, not clutched); clutch release re-anchors the mapping
    clutch = ctl[C_CLUTCH] > 0.5
    if mode == 2:
        if not clutch and ctl[C_CLUTCH_PREV] > 0.5:
            for i in range(3):
                mapping[M_PH0 + i] = handle[D_P + i]
                mapping[M_PR0 + i] = cmd[i]
            for i in range(4):
                mapping[M_QH0 + i] = handle[D_Q + i]
                mapping[M_QR0 + i] = cmd[3 + i]
            _i_matrix_from_quat(mapping[M_QH0:M_QH0 + 4], R_h0)
            _i_matrix_from_quat(mapping[M_QR0:M_QR0 + 4], R_r0)
            counters[K_CLUTCH_EVENTS] += 1
        if not clutch:
            R_h = sm[10]
            _i_matrix_from_quat(handle[D_Q:D_Q + 4], R_h)
            pc = sv[11, :3]
            Rc = sm[8]
            _i_map_to_robot(handle[D_P:D_P + 3], R_h, mapping[M_PH0:M_PH0 + 3], R_h0, mapping[M_PR0:M_PR0 + 3], R_r0, R_WH, s_ws, pc, Rc)
            qc = sv[12, :4]
            _i_quat_from_matrix(Rc, qc)
            # the safe workspace box: whatever the handle does, the command (and so the reference
            # that interpolates towards it, and the mapping re-anchored on it at a clutch release)
            # stays inside it; the coupling renders the clamped robot, so the operator feels a wall
            _i_clamp_to_box(pc, ctl[C_WS_MIN:C_WS_MIN + 3], ctl[C_WS_MAX:C_WS_MAX + 3])
            for i in range(3):
                cmd[i] = pc[i]
            # keep the quaternion on the reference's hemisphere (continuous commands)
            dot = qc[0] * cmd[3] + qc[1] * cmd[4] + qc[2] * cmd[5] + qc[3] * cmd[6]
            sg = -1.0 if dot < 0.0 else 1.0
            for i in range(4):
                cmd[3 + i] = sg * qc[i]
    ctl[C_CLUTCH_PREV] = 1.0 if clutch else 0.0
    # channel delay, handle -> robot
    cmd_n = cmd_line.shape[0]
    cidx = counters[K_TICKS] % cmd_n
    for i in range(7):
        cmd_line[cidx, i] = cmd[i]
    cold = (cidx + 1) % cmd_n
    if mode == 2 or mode == 1:
        dc = cmd_line[cold]
        _i_interpolate_reference(ref[0:3], ref[3:7], dc[0:3], dc[3:7], ctl[C_LIN_STEP], ctl[C_ANG_STEP])
    # impedance law (eqs. 3.1-3.6)
    R_ref = sm[9]
    _i_matrix_from_quat(ref[3:7], R_ref)
    tau_prev = sv[17, :7]
    for i in range(7):
        tau_prev[i] = tau[i]
    F = sv[13, :6]
    tn = sv[14, :7]
    flags = _i_impedance_law_factored(p, R, J, grav, q, qd, ref[0:3], R_ref, arm_gains, q0, k_null, d_null, tau_limit,
                                     tau_prev, dt, L, jjt_damped, tau, F, tn)
    if flags & 1:
        counters[K_SINGULAR] += 1
    if flags & 2:
        counters[K_RATE] += 1
    if flags & 4:
        counters[K_SATURATED] += 1
    for i in range(7):
        ctrl[act[i]] = tau[i]
    counters[K_TICKS] += 1


@njit
def record_rows(qpos, qvel, qadr, vadr, ctl, tau, tau_ext, ee, wext, ref, handle, hap, counters,
                ints, arm_rows, hap_rows, head_rows, head_cmd, head_qadr, finger_qadr):  # pragma: no cover - compiled
    """Append the arm, haptic and head sensor-log rows (plant/logs.py schemas, in column order;
    column 0 = the tick index since ``ints[RI_ORIGIN]``) if this tick is a log tick. Call
    before the tick's ``mj_step1`` (the row holds the state the tick starts from)."""
    div = ints[RI_DIV]
    if div <= 0:
        return  # accumulators only
    k = counters[K_TICKS] - ints[RI_ORIGIN]
    if k < 0 or k % div != 0:
        return
    r = ints[RI_ROWS]
    if r >= ints[RI_CAP]:
        ints[RI_LOST] += 1
        return
    gs = float(ints[RI_GLOBAL])
    a = arm_rows[r]
    a[0] = float(k)
    a[1] = gs
    a[2] = float(ints[RI_AVATAR])
    for i in range(7):
        a[3 + i] = qpos[qadr[i]]
        a[10 + i] = qvel[vadr[i]]
        a[17 + i] = tau[i]
        a[24 + i] = tau_ext[i]
    for i in range(13):
        a[31 + i] = ee[i]
    for i in range(6):
        a[44 + i] = wext[i]
    for i in range(7):
        a[50 + i] = ref[i]
    a[57] = qpos[finger_qadr[0]] + qpos[finger_qadr[1]]
    a[58] = float(ints[RI_GRASPED])
    h = hap_rows[r]
    h[0] = float(k)
    h[1] = gs
    h[2] = float(ints[RI_HAPTIC])
    for i in range(3):
        h[3 + i] = handle[D_P + i]
    for i in range(4):
        h[6 + i] = handle[D_Q + i]
    for i in range(3):
        h[10 + i] = handle[D_V + i]
        h[13 + i] = handle[D_W + i]
    j = 16
    for row in (R_TOTAL, R_COUPLING, R_CONTACT, R_GUIDANCE, R_INSERTION):
        for i in range(6):
            h[j] = hap[row, i]
            j += 1
    h[46] = 0.0  # grip: the virtual device has no gripper axis
    h[47] = 1.0 if ctl[C_CLUTCH] > 0.5 else 0.0
    h[48] = ctl[C_SG]
    h[49] = ctl[C_SWS]
    h[50] = ctl[C_SHAP]
    h[51] = ctl[C_GINS]
    if ints[RI_HEAD_VALID] != 0 and head_qadr.shape[0] == 2:
        hd = head_rows[r]
        hd[0] = float(k)
        hd[1] = gs
        hd[2] = float(ints[RI_AVATAR])
        hd[3] = qpos[head_qadr[0]]
        hd[4] = qpos[head_qadr[1]]
        for i in range(N_HEAD_CMD):
            hd[5 + i] = head_cmd[i]
    else:
        head_rows[r, 0] = -1.0  # no head row at this tick
    ints[RI_ROWS] = r + 1


@njit
def accumulate_tick(ctl, op, wext, dt, acc):  # pragma: no cover - compiled
    """After a tick: operator effort integrals and the largest engaged contact force."""
    un2 = op[0] * op[0] + op[1] * op[1] + op[2] * op[2]
    acc[A_EFFORT] += np.sqrt(un2) * dt
    acc[A_EFFORT_SQ] += un2 * dt
    if int(ctl[C_MODE]) == 2:
        f = np.sqrt(wext[0] * wext[0] + wext[1] * wext[1] + wext[2] * wext[2])
        if f > acc[A_MAX_CONTACT]:
            acc[A_MAX_CONTACT] = f


@njit
def head_loop_step(qpos, ctrl, site_xpos, site_xmat, site, counters, dt, head_i, head_qadr, head_act, cam, tool_offset,
                   hp, hs, hout, head_cmd, ints):  # pragma: no cover - compiled
    """The pan-tilt head at a head tick (``head_i = [ticks per head step, 0]``; 0 ticks: no
    head): the simulated HMD looks at the tool point, :func:`~teleonudge.plant.head.head_tick`,
    torques into ``ctrl``, the command into the recorder's ``head_cmd``. Runs once per head
    tick (``hs[HS_DONE_TICK]``); call before the tick's ``mj_step1``. False on a head fault."""
    div = head_i[0]
    if div <= 0:
        return True
    k = counters[K_TICKS]
    if k % div != 0 or hs[HS_DONE_TICK] == float(k):
        return True
    yaw, pitch = look_at_tool(site_xpos, site_xmat, site, tool_offset, cam)
    if not head_tick(hp, hs, qpos[head_qadr[0]], qpos[head_qadr[1]], yaw, pitch, k * dt, hout):
        return False
    hs[HS_DONE_TICK] = float(k)
    ctrl[head_act[0]] = hout[6]
    ctrl[head_act[1]] = hout[7]
    for i in range(N_HEAD_CMD):
        head_cmd[i] = hout[i]
    ints[RI_HEAD_VALID] = 1
    return True


# the recording driver's per-tick kernels inlined into the fused loop: called as functions, their
# array arguments cost reference counting at every tick (teleop_tick itself cannot be: numba's IR
# inliner refuses its nested inlined laws)
_i_record_rows = _inlined(record_rows)
_i_head_loop_step = _inlined(head_loop_step)
_i_accumulate_tick = _inlined(accumulate_tick)


# --------------------------------------------------------------------------------------------
# fused stepping through libmujoco
# --------------------------------------------------------------------------------------------


def _libmujoco() -> Any | None:
    try:
        import mujoco
    except ImportError:  # pragma: no cover
        return None
    here = os.path.dirname(mujoco.__file__)
    paths = sorted(glob.glob(os.path.join(here, "libmujoco.so*")) + glob.glob(os.path.join(here, "libmujoco*.dylib"))
                   + glob.glob(os.path.join(here, "mujoco.dll")))
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
            for name in ("mj_step1", "mj_step2"):
                fn = getattr(lib, name)
                fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
                fn.restype = None
            return lib
        except OSError:  # pragma: no cover
            continue
    return None  # pragma: no cover


_LIB = _libmujoco()
_mj_step1 = _LIB.mj_step1 if _LIB is not None else None
_mj_step2 = _LIB.mj_step2 if _LIB is not None else None


def fused_available() -> bool:
    """Whether :func:`teleop_run` steps MuJoCo from compiled code (numba and libmujoco found)."""
    return COMPILED and _LIB is not None


_ADDR_STEP1 = ctypes.cast(_mj_step1, ctypes.c_void_p).value if _LIB is not None else 0
_ADDR_STEP2 = ctypes.cast(_mj_step2, ctypes.c_void_p).value if _LIB is not None else 0

if _LIB is not None and COMPILED:
    from llvmlite import ir as _ir
    from numba import types as _types
    from numba.extending import intrinsic as _intrinsic

    @_intrinsic
    def _call_mj(typingctx, fptr, m, d):  # type: ignore[no-untyped-def]
        """Call ``void f(const mjModel*, mjData*)`` (mj_step1 / mj_step2) by address (all int64):
        the entry points are arguments, not constants baked into the code, so the fused loops
        are cached on disk like every other kernel (compiling them costs seconds per process)."""
        sig = _types.none(_types.int64, _types.int64, _types.int64)

        def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
            fp, a, b = args
            p8 = _ir.IntType(8).as_pointer()
            fnty = _ir.FunctionType(_ir.VoidType(), [p8, p8])
            builder.call(builder.inttoptr(fp, fnty.as_pointer()), [builder.inttoptr(a, p8), builder.inttoptr(b, p8)])
            return context.get_dummy_value()

        return sig, codegen

    @njit
    def _teleop_run(step1, step2, mp, dp, n, qpos, qvel, qfrc_constraint, ctrl, site_xpos, site_xmat, xanchor, xaxis, subtree_com,
                    subtree_mass, gravity, qadr, vadr, act, jnt_ids, body_ids, site, arm_gains, q0, k_null, d_null,
                    tau_limit, hap_gains, dev_params, R_WH, ctl, mapping, op, grip, tau, tau_ext, ee, wext_raw, wext,
                    tare, ref, cmd, handle, hap, cmd_line, fb_line, fb_delayed, counters, J, grav, L, sv, sm):  # pragma: no cover
        for _ in range(n):
            _call_mj(step1, mp, dp)
            teleop_tick(qpos, qvel, qfrc_constraint, ctrl, site_xpos, site_xmat, xanchor, xaxis, subtree_com,
                        subtree_mass, gravity, qadr, vadr, act, jnt_ids, body_ids, site, arm_gains, q0, k_null, d_null,
                        tau_limit, hap_gains, dev_params, R_WH, ctl, mapping, op, grip, tau, tau_ext, ee, wext_raw,
                        wext, tare, ref, cmd, handle, hap, cmd_line, fb_line, fb_delayed, counters, J, grav, L, sv, sm)
            _call_mj(step2, mp, dp)

    @njit
    def _teleop_run_rec(step1, step2, mp, dp, n, qpos, qvel, qfrc_constraint, ctrl, site_xpos, site_xmat, xanchor, xaxis, subtree_com,
                        subtree_mass, gravity, qadr, vadr, act, jnt_ids, body_ids, site, arm_gains, q0, k_null, d_null,
                        tau_limit, hap_gains, dev_params, R_WH, ctl, mapping, op, grip, tau, tau_ext, ee, wext_raw, wext,
                        tare, ref, cmd, handle, hap, cmd_line, fb_line, fb_delayed, counters, J, grav, L, sv, sm,
                        ints, arm_rows, hap_rows, head_rows, head_cmd, head_qadr, finger_qadr, acc,
                        head_i, head_act, cam, tool_offset, hp, hs, hout):  # pragma: no cover
        dt = ctl[C_DT]
        for _ in range(n):
            if not _i_head_loop_step(qpos, ctrl, site_xpos, site_xmat, site, counters, dt, head_i, head_qadr, head_act, cam,
                                  tool_offset, hp, hs, hout, head_cmd, ints):
                return False
            _i_record_rows(qpos, qvel, qadr, vadr, ctl, tau, tau_ext, ee, wext, ref, handle, hap, counters,
                        ints, arm_rows, hap_rows, head_rows, head_cmd, head_qadr, finger_qadr)
            _call_mj(step1, mp, dp)
            teleop_tick(qpos, qvel, qfrc_constraint, ctrl, site_xpos, site_xmat, xanchor, xaxis, subtree_com,
                        subtree_mass, gravity, qadr, vadr, act, jnt_ids, body_ids, site, arm_gains, q0, k_null, d_null,
                        tau_limit, hap_gains, dev_params, R_WH, ctl, mapping, op, grip, tau, tau_ext, ee, wext_raw,
                        wext, tare, ref, cmd, handle, hap, cmd_line, fb_line, fb_delayed, counters, J, grav, L, sv, sm)
            _call_mj(step2, mp, dp)
            _i_accumulate_tick(ctl, op, wext, dt, acc)
        return True

    from teleonudge.models.jit import numba

    def _pointer_intrinsic(dtype: Any) -> Any:
        @_intrinsic
        def as_pointer(typingctx, addr):  # type: ignore[no-untyped-def]
            """An int64 address as a typed data pointer (for numba.carray)."""
            ptr = _types.CPointer(dtype)
            sig = ptr(_types.int64)

            def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
                return builder.inttoptr(args[0], context.get_value_type(ptr))

            return sig, codegen

        return as_pointer

    _f64_at = _pointer_intrinsic(_types.float64)
    _i64_at = _pointer_intrinsic(_types.int64)

    @njit(inline="always")
    def _f1(tab, k):  # pragma: no cover - compiled
        return numba.carray(_f64_at(tab[k, 0]), (tab[k, 1],))

    @njit(inline="always")
    def _f2(tab, k):  # pragma: no cover - compiled
        return numba.carray(_f64_at(tab[k, 0]), (tab[k, 1], tab[k, 2]))

    @njit(inline="always")
    def _f3(tab, k):  # pragma: no cover - compiled
        return numba.carray(_f64_at(tab[k, 0]), (tab[k, 1], tab[k, 2], tab[k, 3]))

    @njit(inline="always")
    def _i1(tab, k):  # pragma: no cover - compiled
        return numba.carray(_i64_at(tab[k, 0]), (tab[k, 1],))

    @njit
    def _teleop_run_table(step1, step2, mp, dp, n, tab, site, tool_offset):  # pragma: no cover - compiled
        """:func:`_teleop_run_rec` with its 61 arrays given as one table (row k: address, shape)
        of :data:`_TABLE_KINDS` order: a Python call unboxes each array argument (~90 ns each,
        ~6 us per call with 61 of them); the table is one argument. The arrays are the caller's
        (TeleopCore keeps them alive and never moves them while the table is in use)."""
        return _teleop_run_rec(
            step1, step2, mp, dp, n,
            _f1(tab, 0), _f1(tab, 1), _f1(tab, 2), _f1(tab, 3), _f2(tab, 4), _f2(tab, 5), _f2(tab, 6), _f2(tab, 7),
            _f2(tab, 8), _f1(tab, 9), _f1(tab, 10),
            _i1(tab, 11), _i1(tab, 12), _i1(tab, 13), _i1(tab, 14), _i1(tab, 15), site,
            _f1(tab, 16), _f1(tab, 17), _f1(tab, 18), _f1(tab, 19), _f1(tab, 20), _f1(tab, 21), _f1(tab, 22),
            _f2(tab, 23), _f1(tab, 24), _f1(tab, 25), _f1(tab, 26), _f1(tab, 27), _f1(tab, 28), _f1(tab, 29),
            _f1(tab, 30), _f1(tab, 31), _f1(tab, 32), _f1(tab, 33), _f1(tab, 34), _f1(tab, 35), _f1(tab, 36),
            _f2(tab, 37), _f2(tab, 38), _f2(tab, 39), _f1(tab, 40), _i1(tab, 41), _f2(tab, 42), _f1(tab, 43),
            _f2(tab, 44), _f2(tab, 45), _f3(tab, 46),
            _i1(tab, 47), _f2(tab, 48), _f2(tab, 49), _f2(tab, 50), _f1(tab, 51), _i1(tab, 52), _i1(tab, 53),
            _f1(tab, 54),
            _i1(tab, 55), _i1(tab, 56), _f1(tab, 57), tool_offset, _f1(tab, 58), _f1(tab, 59), _f1(tab, 60))
else:  # pragma: no cover
    _teleop_run = None
    _teleop_run_rec = None
    _teleop_run_table = None


#: the arrays of :func:`_teleop_run_rec`'s arguments in order (its scalars ``site`` and
#: ``tool_offset`` left out): name (error messages) and kind — dtype ("f" float64, "i" int64)
#: and number of dimensions — checked when the table is built
_TABLE = (
    ("qpos", "f1"), ("qvel", "f1"), ("qfrc_constraint", "f1"), ("ctrl", "f1"), ("site_xpos", "f2"),
    ("site_xmat", "f2"), ("xanchor", "f2"), ("xaxis", "f2"), ("subtree_com", "f2"), ("subtree_mass", "f1"),
    ("gravity", "f1"), ("qadr", "i1"), ("vadr", "i1"), ("act", "i1"), ("jnt_ids", "i1"), ("body_ids", "i1"),
    ("arm_gains.packed", "f1"), ("arm_gains.q0", "f1"), ("arm_gains.null_stiffness", "f1"),
    ("arm_gains.null_damping", "f1"), ("arm_gains.torque_limits", "f1"), ("haptic.packed", "f1"),
    ("dev_params", "f1"), ("R_WH", "f2"), ("ctl", "f1"), ("mapping", "f1"), ("op", "f1"), ("grip", "f1"),
    ("tau", "f1"), ("tau_ext", "f1"), ("ee", "f1"), ("wext_raw", "f1"), ("wext", "f1"), ("tare", "f1"),
    ("ref", "f1"), ("cmd", "f1"), ("handle", "f1"), ("hap", "f2"), ("cmd_line", "f2"), ("fb_line", "f2"),
    ("fb_delayed", "f1"), ("counters", "i1"), ("J", "f2"), ("grav", "f1"), ("L", "f2"), ("_sv", "f2"), ("_sm", "f3"),
    ("recorder.ints", "i1"), ("recorder.arm", "f2"), ("recorder.haptic", "f2"), ("recorder.head", "f2"),
    ("recorder.head_cmd", "f1"), ("recorder.head_qadr", "i1"), ("recorder.finger_qadr", "i1"),
    ("recorder.acc", "f1"), ("head_i", "i1"), ("head_act", "i1"), ("head_cam", "f1"), ("head_params", "f1"),
    ("head_state", "f1"), ("head_out", "f1"),
)
_TABLE_NAMES = tuple(name for name, _ in _TABLE)
_TABLE_KINDS = tuple(kind for _, kind in _TABLE)

#: TeleopCore attributes whose (re)binding makes the fused loop's table stale (TeleopCore.__setattr__):
#: the owners of the table's arrays after the plant's sixteen (qpos ... body_ids), and what the loop's
#: arguments are built from besides them (the recorder views, the head's tool offset, the idle recorder)
_TABLE_ATTRIBUTES = frozenset(name.split(".")[0] for name in _TABLE_NAMES[16:]) | {"_views", "head_tool_offset",
                                                                                   "_idle_recorder"}


def _pack_fused_args(args: tuple) -> tuple:
    """(args, table, site, tool_offset) for :func:`_teleop_run_table` from the argument tuple of
    :func:`_teleop_run_rec` (after ``n``): ``args`` keeps every array alive as long as the table
    is used; each array must be C-contiguous with the dtype and rank :data:`_TABLE` says
    (a mismatch would be read as the wrong memory, so it is refused here)."""
    site, tool_offset = args[16], args[59]
    if not (isinstance(site, (int, np.integer)) and isinstance(tool_offset, (float, np.floating))):
        raise RuntimeError(f"fused loop table: site {site!r} / tool_offset {tool_offset!r} are not the int / float scalars expected")
    arrays = args[:16] + args[17:59] + args[60:]
    if len(arrays) != len(_TABLE):
        raise RuntimeError(f"fused loop table: {len(arrays)} arrays, expected {len(_TABLE)}")
    tab = np.zeros((len(arrays), 4), dtype=np.int64)
    for k, (a, (name, kind)) in enumerate(zip(arrays, _TABLE)):
        want = np.float64 if kind[0] == "f" else np.int64
        if not (isinstance(a, np.ndarray) and a.dtype == want and a.ndim == int(kind[1]) and a.flags.c_contiguous):
            got = (f"a {'C-contiguous' if a.flags.c_contiguous else 'strided'} {a.dtype} array of rank {a.ndim}"
                   if isinstance(a, np.ndarray) else f"a {type(a).__name__}")
            raise RuntimeError(f"fused loop table: argument {k} ({name}) must be a C-contiguous {want.__name__} array of "
                               f"rank {kind[1]}, got {got}")
        tab[k, 0] = a.ctypes.data
        tab[k, 1:1 + a.ndim] = a.shape
    return args, tab, int(site), float(tool_offset)


def teleop_run(*args: Any) -> None:
    """The fused loop (see the module docstring); raises if it is unavailable."""
    if _teleop_run is None:  # pragma: no cover
        raise RuntimeError("the fused loop needs numba and the libmujoco shared library")
    _teleop_run(_ADDR_STEP1, _ADDR_STEP2, *args)


# --------------------------------------------------------------------------------------------
# the loop state
# --------------------------------------------------------------------------------------------


class LoopRecorder:
    """Sensor-log rows captured inside the control loop (no Python per row).

    Every ``div`` ticks (counted from the tick the recorder was attached at; ``div = 0``: no
    rows, accumulators only) the loop appends
    one row per device to ``arm``/``haptic``/``head`` (float64, column 0 = tick index, then the
    values of :data:`~teleonudge.plant.logs.ARM_SCHEMA` etc. in column order, state codes and
    flags as whole numbers) and keeps the operator-effort and contact-force accumulators in
    ``acc``. The caller writes the state codes and the grasped flag into ``ints`` and the latest
    head command into ``head_cmd`` when they change, and drains the rows (:meth:`take`) before
    ``capacity`` fill up; rows that would not fit are counted in ``lost`` (never silently
    overwritten)."""

    def __init__(self, div: int, capacity: int, head_qadr: np.ndarray, finger_qadr: np.ndarray) -> None:
        if div < 0 or capacity < 1:
            raise ParameterError(f"recorder div = {div} must be >= 0 and capacity = {capacity} >= 1")
        self.ints = np.zeros(N_RI, dtype=np.int64)
        self.ints[RI_DIV] = div
        self.ints[RI_CAP] = capacity
        self.arm = np.zeros((capacity, 1 + ARM_ROW))
        self.haptic = np.zeros((capacity, 1 + HAPTIC_ROW))
        self.head = np.zeros((capacity, 1 + HEAD_ROW))
        self.head_cmd = np.zeros(N_HEAD_CMD)
        self.head_qadr = np.ascontiguousarray(head_qadr, dtype=np.int64)
        self.finger_qadr = np.ascontiguousarray(finger_qadr, dtype=np.int64)
        if self.finger_qadr.shape != (2,):
            raise ParameterError("finger_qadr must hold the two finger joints' qpos addresses")
        self.acc = np.zeros(3)

    @property
    def rows(self) -> int:
        return int(self.ints[RI_ROWS])

    @property
    def lost(self) -> int:
        return int(self.ints[RI_LOST])

    def set_codes(self, global_code: int, avatar_code: int, haptic_code: int) -> None:
        self.ints[RI_GLOBAL], self.ints[RI_AVATAR], self.ints[RI_HAPTIC] = global_code, avatar_code, haptic_code

    def set_grasped(self, grasped: bool) -> None:
        self.ints[RI_GRASPED] = 1 if grasped else 0

    def set_head(self, qdot: Any, q_ref: Any, q_goal: Any, torque: Any, stiffness: Any, hmd: Any, held: bool) -> None:
        """The head command in force (pairs ``(pan, tilt)``; ``hmd`` = (yaw, pitch))."""
        h = self.head_cmd
        h[0], h[1] = qdot
        h[2], h[3] = q_ref
        h[4], h[5] = q_goal
        h[6], h[7] = torque
        h[8], h[9] = stiffness
        h[10], h[11] = hmd
        h[12] = 1.0 if held else 0.0
        self.ints[RI_HEAD_VALID] = 1

    def take(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(arm, haptic, head) rows held so far (copies; head rows with tick -1 are absent
        head samples) and empty the buffer."""
        n = int(self.ints[RI_ROWS])
        out = (self.arm[:n].copy(), self.haptic[:n].copy(), self.head[:n].copy())
        self.ints[RI_ROWS] = 0
        return out


class TeleopCore:
    """All state of the control-rate loop for one MuJoCo scene (see :mod:`teleonudge.plant.mujoco_plant`).

    ``delay_steps`` is the one-way channel delay in control ticks. ``fused`` selects the
    execution path (default: fused when available)."""

    def __setattr__(self, name: str, value: Any) -> None:
        # the fused loop reads its arrays through a table of addresses built once
        # (_pack_fused_args): binding any of them anew must rebuild it, or the loop would keep
        # using the old array
        object.__setattr__(self, name, value)
        if name in _TABLE_ATTRIBUTES:
            object.__setattr__(self, "_fused_args", None)

    def __init__(self, plant: Any, arm_gains: ImpedanceGains, haptic: HapticGains, device: DeviceConfig,
                 R_WH: np.ndarray, delay_steps: int, filter_cutoff_hz: float, fused: bool | None = None) -> None:
        if delay_steps < 0:
            raise ParameterError(f"delay_steps = {delay_steps} must be >= 0")
        self.plant = plant
        self.arm_gains = arm_gains
        self.haptic = haptic
        self.device = device
        self.dev_params = device.packed()
        self.R_WH = np.ascontiguousarray(R_WH, dtype=float)
        self.delay_steps = int(delay_steps)
        self.fused = fused_available() if fused is None else bool(fused)
        if self.fused and not fused_available():
            raise ParameterError("fused = true needs numba and the libmujoco shared library")
        dt = plant.control_dt
        self.ctl = np.zeros(N_CTL)
        self.ctl[C_DT] = dt
        self.ctl[C_SWS] = 1.0
        self.ctl[C_TQ] = 1.0
        # first-order low-pass of the wrench estimate: a = dt / (dt + 1/(2 pi f_c))
        self.ctl[C_FILTER] = dt / (dt + 1.0 / (2.0 * np.pi * filter_cutoff_hz))
        self.ctl[C_LIN_STEP] = arm_gains.config.max_linear_speed * dt
        self.ctl[C_ANG_STEP] = arm_gains.config.max_angular_speed * dt
        self.ctl[C_WS_MIN:C_WS_MIN + 3] = arm_gains.workspace_lower  # the safe box of the command
        self.ctl[C_WS_MAX:C_WS_MAX + 3] = arm_gains.workspace_upper
        self.mapping = np.zeros(N_MAP)
        self.mapping[M_QH0] = 1.0
        self.mapping[M_QR0] = 1.0
        self.op = np.zeros(6)
        self.grip = np.array([1.0, 0.0, 0.0, 0.0])
        self.tau = np.zeros(7)
        self.tau_ext = np.zeros(7)
        self.ee = np.zeros(N_EE)
        self.wext_raw = np.zeros(6)
        self.wext = np.zeros(6)
        self.tare = np.zeros(6)
        self.ref = np.zeros(7)
        self.cmd = np.zeros(7)
        self.handle = np.zeros(D_STATE)
        self.handle[D_Q] = 1.0
        self.hap = np.zeros((7, 6))
        self.cmd_line = np.zeros((self.delay_steps + 1, 7))
        self.fb_line = np.zeros((self.delay_steps + 1, N_FB))
        self.fb_delayed = np.zeros(N_FB)
        self.counters = np.zeros(8, dtype=np.int64)
        self.J = np.zeros((6, 7))
        self.grav = np.zeros(7)
        self.L = np.zeros((6, 6))
        self._sv = np.zeros((N_SV, 8))  # teleop_tick's scratch
        self._sm = np.zeros((N_SM, 3, 3))
        self._views = plant.loop_views()
        # the pan-tilt head, run by the loop at its own rate once attached (attach_head)
        self.head_i = np.zeros(2, dtype=np.int64)
        self.head_act = np.zeros(2, dtype=np.int64)
        self.head_qadr = np.zeros(2, dtype=np.int64)
        self.head_cam = np.zeros(3)
        self.head_tool_offset = 0.0
        self.head_params = np.zeros(1)
        self.head_state = new_state()
        self.head_out = np.zeros(N_HOUT)
        self.recorder: LoopRecorder | None = None
        # without a recorder the loop still runs the recording driver (accumulators only), so a
        # process loads one fused function (compiling it costs seconds; it is cached on disk)
        self._idle_recorder: LoopRecorder | None = None
        #: the fused loop's argument table (_pack_fused_args), built at the first advance and
        #: again after any of its arrays is bound anew (__setattr__; the set_* methods and the
        #: loop change them in place)
        self._fused_args: tuple | None = None
        if self.fused:
            # load the compiled loop now (from the disk cache: ~50 ms; compiled on a cold
            # cache), not at the first advance, where it would stall a running trial (in a
            # live plant: miss the 1 kHz deadlines) — a call of zero ticks changes nothing
            self.advance_fused(0)

    # -- setup ------------------------------------------------------------------------------
    def hold_current_pose(self) -> None:
        """Reference, command and delay lines at the measured TCP pose (call at start)."""
        T = self.plant.ee_pose()
        q = np.empty(4)
        quat_from_matrix(np.ascontiguousarray(T[:3, :3]), q)
        self.ref[:3] = T[:3, 3]
        self.ref[3:] = q
        self.cmd[:] = self.ref
        self.cmd_line[:] = self.cmd
        self.fb_line[:, :3] = T[:3, 3]
        self.fb_line[:, 3:7] = q
        self.fb_line[:, 7:] = 0.0
        self.tau[:] = self.plant.arm_gravity()

    def anchor(self) -> None:
        """Anchor the mapping at the current handle pose and robot reference (engagement)."""
        self.mapping[M_PH0:M_PH0 + 3] = self.handle[D_P:D_P + 3]
        self.mapping[M_QH0:M_QH0 + 4] = self.handle[D_Q:D_Q + 4]
        self.mapping[M_PR0:M_PR0 + 3] = self.ref[:3]
        self.mapping[M_QR0:M_QR0 + 4] = self.ref[3:]
        self.cmd[:] = self.ref
        self.cmd_line[:] = self.cmd
        self.grip[:] = self.handle[D_Q:D_Q + 4]

    def tare_wrench(self) -> None:
        """Zero the external-wrench estimate at its current value (held object's weight)."""
        self.tare[:] = self.wext_raw

    def set_command(self, position: np.ndarray, quaternion: np.ndarray) -> None:
        """The pose the reference moves to in handshake / hold-with-motion (not engaged)."""
        self.cmd[:3] = position
        self.cmd[3:] = quaternion

    def set_mode(self, mode: int) -> None:
        if mode not in (MODE_HOLD, MODE_HANDSHAKE, MODE_ENGAGED, MODE_PAUSE):
            raise ParameterError(f"mode = {mode} must be 0 (hold), 1 (handshake), 2 (engaged) or 3 (pause)")
        self.ctl[C_MODE] = mode

    @property
    def mode(self) -> int:
        return int(self.ctl[C_MODE])

    def set_assist(self, s_g: float, s_ws: float, s_hap: float, g_ins: float) -> None:
        """Dynamic-nudge parameters in force (already clamped by the caller; checked here)."""
        vals = (s_g, s_ws, s_hap, g_ins)
        if not all(np.isfinite(vals)) or s_ws <= 0.0 or min(s_g, s_hap, g_ins) < 0.0:
            raise ParameterError(f"assist parameters {vals} must be finite, >= 0 and s_ws > 0")
        self.ctl[C_SG], self.ctl[C_SWS], self.ctl[C_SHAP], self.ctl[C_GINS] = vals

    def set_target(self, pose7: np.ndarray | None) -> None:
        """Guidance target: TCP pose (x, y, z, qw, qx, qy, qz) in {W}, or None."""
        if pose7 is None:
            self.ctl[C_TARGET_VALID] = 0.0
            return
        p = np.asarray(pose7, dtype=float)
        if p.shape != (7,) or not np.isfinite(p).all():
            raise ParameterError("target pose must be 7 finite values (x, y, z, qw, qx, qy, qz)")
        self.ctl[C_TP:C_TP + 3] = p[:3]
        self.ctl[C_TQ:C_TQ + 4] = p[3:] / np.linalg.norm(p[3:])
        self.ctl[C_TARGET_VALID] = 1.0

    def set_payload(self, mass: float) -> None:
        """Mass [kg] of a held object whose weight the arm compensates (like libfranka's load)."""
        if not (np.isfinite(mass) and mass >= 0.0):
            raise ParameterError(f"payload mass = {mass} must be finite and >= 0 [kg]")
        g = np.asarray(self._views.gravity, dtype=float)
        self.ctl[C_PAYLOAD:C_PAYLOAD + 3] = mass * g  # the weight (force on the robot) [N]

    def set_clutch(self, pressed: bool) -> None:
        self.ctl[C_CLUTCH] = 1.0 if pressed else 0.0

    def set_operator_wrench(self, wrench: np.ndarray) -> None:
        w = np.asarray(wrench, dtype=float)
        if w.shape != (6,) or not all(map(math.isfinite, w.tolist())):  # (np.isfinite().all() costs 3x on 6 values)
            raise ParameterError("operator wrench must be 6 finite values (force N, torque N m)")
        self.op[:] = w

    def attach_head(self, div: int, params: np.ndarray, qadr: Any, act: Any, cam_xpos: np.ndarray, tool_offset: float) -> None:
        """Run the head controller (:func:`~teleonudge.plant.head.head_tick` on the packed
        ``params`` of :func:`~teleonudge.plant.head.pack_params`) every ``div`` ticks inside the
        loop, at the start of the tick: head joints at qpos ``qadr`` (2,), drives ``act`` (2,),
        the HMD looking from ``cam_xpos`` (a (3,) view of the head camera's position) at the
        point ``tool_offset`` [m] along the TCP z axis. Times are the core's tick count x dt."""
        if div < 1:
            raise ParameterError(f"head div = {div} must be >= 1 tick")
        self.head_i[0] = int(div)
        self.head_params = np.ascontiguousarray(params, dtype=float)
        self.head_qadr = np.ascontiguousarray(qadr, dtype=np.int64).reshape(2)
        self.head_act = np.ascontiguousarray(act, dtype=np.int64).reshape(2)
        self.head_cam = cam_xpos
        self.head_tool_offset = float(tool_offset)
        self.head_state = new_state()

    def head_step(self) -> None:
        """The head step of the current tick now, if it is a head tick (once per tick: the loop
        then skips it) — for a caller that reads the head command before the tick runs."""
        v = self._views
        rec = self.recorder if self.recorder is not None else self._recorder_or_idle()
        ok = head_loop_step(v.qpos, v.ctrl, v.site_xpos, v.site_xmat, v.site, self.counters, float(self.ctl[C_DT]), self.head_i,
                            self.head_qadr, self.head_act, self.head_cam, self.head_tool_offset, self.head_params,
                            self.head_state, self.head_out, rec.head_cmd, rec.ints)
        if not ok:
            self._head_fault()

    def _head_fault(self) -> None:
        from .head import HeadInputError

        k = int(self.counters[K_TICKS])
        if int(self.head_state[HS_FAULT]) == 1:
            raise HeadInputError(f"q (the head joint angles) at tick {k} is not finite (NaN or inf): head control stopped")
        raise HeadInputError(f"head update time at tick {k} does not increase: head control stopped")

    def _recorder_or_idle(self) -> LoopRecorder:
        rec = self._idle_recorder
        if rec is None:
            rec = self._idle_recorder = LoopRecorder(0, 1, np.zeros(0, np.int64), np.zeros(2, np.int64))
        return rec

    def _head_args(self) -> tuple:
        return (self.head_i, self.head_act, self.head_cam, self.head_tool_offset, self.head_params, self.head_state, self.head_out)

    # -- stepping -----------------------------------------------------------------------------
    def _args(self) -> tuple:
        v = self._views
        g = self.arm_gains
        return (v.qpos, v.qvel, v.qfrc_constraint, v.ctrl, v.site_xpos, v.site_xmat, v.xanchor, v.xaxis, v.subtree_com,
                v.subtree_mass, v.gravity, v.qadr, v.vadr, v.act, v.jnt_ids, v.body_ids, v.site,
                g.packed, g.q0, g.null_stiffness, g.null_damping, g.torque_limits, self.haptic.packed, self.dev_params,
                self.R_WH, self.ctl, self.mapping, self.op, self.grip, self.tau, self.tau_ext, self.ee, self.wext_raw,
                self.wext, self.tare, self.ref, self.cmd, self.handle, self.hap, self.cmd_line, self.fb_line,
                self.fb_delayed, self.counters, self.J, self.grav, self.L, self._sv, self._sm)

    def attach_recorder(self, recorder: LoopRecorder | None) -> None:
        """Capture sensor-log rows inside the loop from now on (None: stop); row 0 is the
        current tick."""
        if recorder is not None:
            recorder.ints[RI_ORIGIN] = self.counters[K_TICKS]
        self.recorder = recorder

    def _rec_args(self, r: LoopRecorder) -> tuple:
        return (r.ints, r.arm, r.haptic, r.head, r.head_cmd, r.head_qadr, r.finger_qadr)

    def advance_fused(self, n: int) -> None:
        """``n`` >= 0 ticks of the fused loop (:meth:`advance` when ``fused``)."""
        packed = self._fused_args
        if packed is None:
            rec = self.recorder if self.recorder is not None else self._recorder_or_idle()
            packed = self._fused_args = _pack_fused_args((*self._args(), *self._rec_args(rec), rec.acc, *self._head_args()))
        v = self._views
        if not _teleop_run_table(_ADDR_STEP1, _ADDR_STEP2, v.model_address, v.data_address, int(n), packed[1], packed[2], packed[3]):
            self._head_fault()

    def advance(self, n: int) -> None:
        """``n`` control ticks of loop + physics (and the recorder's rows, if attached)."""
        if n <= 0:
            return
        rec = self.recorder
        if self.fused:
            self.advance_fused(n)
            return
        args = self._args()
        step1, step2 = self.plant.step1, self.plant.step2
        v = self._views
        hrec = rec if rec is not None else self._recorder_or_idle()
        hargs = (v.qpos, v.ctrl, v.site_xpos, v.site_xmat, v.site, self.counters, float(self.ctl[C_DT]), self.head_i,
                 self.head_qadr, *self._head_args()[1:], hrec.head_cmd, hrec.ints)
        if rec is None:
            for _ in range(n):
                if not head_loop_step(*hargs):
                    self._head_fault()
                step1()
                teleop_tick(*args)
                step2()
        else:
            rargs = (v.qpos, v.qvel, v.qadr, v.vadr, self.ctl, self.tau, self.tau_ext, self.ee, self.wext, self.ref,
                     self.handle, self.hap, self.counters, *self._rec_args(rec))
            dt = float(self.ctl[C_DT])
            for _ in range(n):
                if not head_loop_step(*hargs):
                    self._head_fault()
                record_rows(*rargs)
                step1()
                teleop_tick(*args)
                step2()
                accumulate_tick(self.ctl, self.op, self.wext, dt, rec.acc)
