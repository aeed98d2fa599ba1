"""The avatar device process (thesis 3.1.1, 3.3): arm + head + gripper behind one endpoint.

**Control thread (1 kHz).** One tick is :meth:`AvatarController.tick`: the backend reads the
arm (``read``), :func:`avatar_control_step` computes the command — the *arm half* of the
lockstep loop :func:`~teleonudge.plant.teleop.teleop_tick`, calling the same compiled
functions (external-wrench estimate through ``jjt_factor`` / ``cholesky_solve6``, the
handle -> robot mapping ``map_to_robot`` with its clutch re-anchoring,
``interpolate_reference``, ``impedance_law``) — and the backend writes the torques
(``write``). Backends: :class:`MujocoAvatarBackend` (the MuJoCo scene stepped in real time:
``mj_step1``, the tick, ``mj_step2``; a late tick catches up by up to
``avatar.max_catchup_ticks`` steps so simulated time keeps up with the wall clock) and the
``pylibfranka`` backend of :mod:`teleonudge.plant.hardware_franka` (the robot's packets pace
the loop).

**Setpoints.** The data thread stores the newest ``haptic_state`` (handle pose, clutch) with
its (session, seq), its sample time and its arrival time. The control thread applies it only
if it is newer than the last applied one and its sample is younger than
``avatar.setpoint_timeout_s``; while engaged, a setpoint older than that (by arrival) is the
teleoperation watchdog firing: the control thread switches to the hold *in the same tick*
(the reference freezes where it is; the impedance law holds it) and stays held until the
local state machine has left engaged and a new engagement re-anchors the mapping. Every
application is journaled (:attr:`AvatarDevice.journal`): sequence order, age and
handle-to-command latency, which the fault tests and the benchmark read.

**Modes** follow the local state: handshake / awaiting_engagement move the reference to the
origin pose (the task's start pose), home to the home pose (start + ``avatar.home_offset``;
from then on the home pose is the origin), engaged maps the handle, everything else holds.
The head (3.3.3) looks at the tool point (the simulated HMD of the lockstep runtime) unless an
``operator_input`` arrives from an operator peer; it runs in the data thread at 200 Hz, like
the sensor rows (``arm.csv``, ``head.csv`` in the lockstep format).
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from teleonudge.models import geometry as G
from teleonudge.models.config import ParameterError

from ._jit import njit
from .arm_control import (
    ImpedanceConfig,
    ImpedanceGains,
    cholesky_solve6,
    hinge_chain_terms,
    impedance_law,
    interpolate_reference,
    jjt_factor,
    matrix_from_quat,
    quat_from_matrix,
)
from .comms import DeviceType, Message
from .haptic import clamp_to_box, map_to_robot
from .live import LiveConfig, LiveDevice, LogClock
from .state_machines import Device, DeviceInputs, GlobalState, LocalState
from .teleop import MODE_ENGAGED, MODE_HANDSHAKE, MODE_HOLD, MODE_PAUSE

__all__ = [
    "ArmBuffers",
    "AvatarBackend",
    "AvatarController",
    "MujocoAvatarBackend",
    "AvatarDevice",
    "avatar_control_step",
    "mujoco_arm_state",
    "SetpointJournal",
]

# ctl layout of the avatar loop
(A_MODE, A_CLUTCH, A_CLUTCH_PREV, A_SWS, A_DT, A_FILTER, A_LIN_STEP, A_ANG_STEP, A_PAYLOAD, _A1, _A2, A_ANCHOR, A_TARE,
 A_HAVE_SP, A_WS_MIN, _A3, _A4, A_WS_MAX, _A5, _A6) = range(20)
N_ACTL = 20
# mapping layout (as teleop): p_h0 (3) | q_h0 (4) | p_r0 (3) | q_r0 (4)
M_PH0, M_QH0, M_PR0, M_QR0 = 0, 3, 7, 10
# counters
K_TICKS, K_SINGULAR, K_RATE, K_SATURATED, K_CLUTCH_EVENTS = range(5)

# flat state layout (views of one array, so the feedback copy is one memcpy)
_S = {"q": (0, 7), "qd": (7, 7), "tau": (14, 7), "tau_ext": (21, 7), "ee": (28, 13), "wext": (41, 6), "ref": (47, 7),
      "head_q": (54, 2), "head_qd": (56, 2), "gripper": (58, 1), "grasped": (59, 1), "sim_time": (60, 1)}
N_STATE = 61


@njit
def mujoco_arm_state(qpos, qvel, qfrc_constraint, site_xpos, site_xmat, xanchor, xaxis, subtree_com, subtree_mass,
                     gravity, qadr, vadr, jnt_ids, body_ids, site, q, qd, tau_ext, p, R, J, grav):  # pragma: no cover
    """Read the arm's state from MuJoCo's position-stage arrays (after ``mj_step1``): joint
    positions/velocities, the contact (constraint) torques as tau_ext, the TCP pose, the
    world-aligned Jacobian and g(q) (as :func:`~teleonudge.plant.teleop.teleop_tick` does)."""
    for i in range(7):
        q[i] = qpos[qadr[i]]
        qd[i] = qvel[vadr[i]]
        tau_ext[i] = qfrc_constraint[vadr[i]]
    for i in range(3):
        p[i] = site_xpos[site, i]
        for j in range(3):
            R[i, j] = site_xmat[site, 3 * i + j]
    hinge_chain_terms(xanchor, xaxis, jnt_ids, body_ids, p, subtree_com, subtree_mass, gravity, J, grav)


@njit
def avatar_control_step(q, qd, tau_ext, p, R, J, grav, arm_gains, q0, k_null, d_null, tau_limit, R_WH, ctl, mapping,
                        handle, target, cmd, ref, ee, wext_raw, wext, tare, tau, counters, L):  # pragma: no cover
    """One avatar control tick from the arm's state (any backend) to the torque ``tau`` (7,).

    The arm half of :func:`~teleonudge.plant.teleop.teleop_tick`: payload compensation, TCP
    state ``ee`` (p, q, twist), the filtered and tared external-wrench estimate, the command
    (engaged: the handle pose ``handle`` (p, q) in {H} mapped with ``map_to_robot``, clutch
    release re-anchors; handshake/home: ``target``), the rate-limited reference and the
    impedance law (eqs. 3.1-3.6). ``ctl[A_ANCHOR]`` anchors the mapping at the handle and the
    reference (engagement), ``ctl[A_TARE]`` tares the wrench estimate; both are one-shot."""
    dt = ctl[A_DT]
    mode = int(ctl[A_MODE])
    for c in range(7):
        grav[c] -= J[0, c] * ctl[A_PAYLOAD] + J[1, c] * ctl[A_PAYLOAD + 1] + J[2, c] * ctl[A_PAYLOAD + 2]
    qq = np.empty(4)
    quat_from_matrix(R, qq)
    for i in range(3):
        ee[i] = p[i]
    for i in range(4):
        ee[3 + i] = qq[i]
    for r in range(6):
        s = 0.0
        for c in range(7):
            s += J[r, c] * qd[c]
        ee[7 + r] = s
    if jjt_factor(J, arm_gains, L):
        counters[K_SINGULAR] += 1
    Jt = np.empty(6)
    for r in range(6):
        s = 0.0
        for c in range(7):
            s += J[r, c] * tau_ext[c]
        Jt[r] = s
    Fr = np.empty(6)
    cholesky_solve6(L, Jt, Fr)
    a = ctl[A_FILTER]
    for r in range(6):
        wext_raw[r] += a * (Fr[r] - wext_raw[r])
    if ctl[A_TARE] > 0.5:
        for r in range(6):
            tare[r] = wext_raw[r]
        ctl[A_TARE] = 0.0
    for r in range(6):
        wext[r] = wext_raw[r] - tare[r]
    R_h0 = np.empty((3, 3))
    R_r0 = np.empty((3, 3))
    if mode == 2:
        if ctl[A_ANCHOR] > 0.5:
            for i in range(3):
                mapping[M_PH0 + i] = handle[i]
                mapping[M_PR0 + i] = ref[i]
            for i in range(4):
                mapping[M_QH0 + i] = handle[3 + i]
                mapping[M_QR0 + i] = ref[3 + i]
            for i in range(7):
                cmd[i] = ref[i]
            ctl[A_ANCHOR] = 0.0
            ctl[A_CLUTCH_PREV] = ctl[A_CLUTCH]
        clutch = ctl[A_CLUTCH] > 0.5
        if not clutch and ctl[A_CLUTCH_PREV] > 0.5:  # clutch released: re-anchor at the held command
            for i in range(3):
                mapping[M_PH0 + i] = handle[i]
                mapping[M_PR0 + i] = cmd[i]
            for i in range(4):
                mapping[M_QH0 + i] = handle[3 + i]
                mapping[M_QR0 + i] = cmd[3 + i]
            counters[K_CLUTCH_EVENTS] += 1
        if not clutch and ctl[A_HAVE_SP] > 0.5:
            matrix_from_quat(mapping[M_QH0:M_QH0 + 4], R_h0)
            matrix_from_quat(mapping[M_QR0:M_QR0 + 4], R_r0)
            R_h = np.empty((3, 3))
            matrix_from_quat(handle[3:7], R_h)
            pc = np.empty(3)
            Rc = np.empty((3, 3))
            map_to_robot(handle[0:3], R_h, mapping[M_PH0:M_PH0 + 3], R_h0, mapping[M_PR0:M_PR0 + 3], R_r0, R_WH,
                         ctl[A_SWS], pc, Rc)
            qc = np.empty(4)
            quat_from_matrix(Rc, qc)
            clamp_to_box(pc, ctl[A_WS_MIN:A_WS_MIN + 3], ctl[A_WS_MAX:A_WS_MAX + 3])  # the arm's safe box
            for i in range(3):
                cmd[i] = pc[i]
            dot = qc[0] * cmd[3] + qc[1] * cmd[4] + qc[2] * cmd[5] + qc[3] * cmd[6]
            sg = -1.0 if dot < 0.0 else 1.0
            for i in range(4):
                cmd[3 + i] = sg * qc[i]
        ctl[A_CLUTCH_PREV] = 1.0 if clutch else 0.0
    elif mode == 1:
        for i in range(7):
            cmd[i] = target[i]
    if mode == 1 or mode == 2:
        interpolate_reference(ref[0:3], ref[3:7], cmd[0:3], cmd[3:7], ctl[A_LIN_STEP], ctl[A_ANG_STEP])
    R_ref = np.empty((3, 3))
    matrix_from_quat(ref[3:7], R_ref)
    tau_prev = tau.copy()
    F = np.empty(6)
    tn = np.empty(7)
    flags = impedance_law(p, R, J, grav, q, qd, ref[0:3], R_ref, arm_gains, q0, k_null, d_null, tau_limit, tau_prev, dt,
                          L, tau, F, tn)
    if flags & 1:
        counters[K_SINGULAR] += 1
    if flags & 2:
        counters[K_RATE] += 1
    if flags & 4:
        counters[K_SATURATED] += 1
    counters[K_TICKS] += 1


class ArmBuffers:
    """Preallocated arrays of one avatar loop; ``state`` is the flat feedback vector whose
    slices ``q, qd, tau, tau_ext, ee, wext, ref, head_q, head_qd`` are views."""

    def __init__(self) -> None:
        self.state = np.zeros(N_STATE)
        for k, (i, n) in _S.items():
            setattr(self, k, self.state[i:i + n])
        self.p = np.zeros(3)
        self.R = np.eye(3)
        self.J = np.zeros((6, 7))
        self.grav = np.zeros(7)
        self.L = np.zeros((6, 6))
        self.ctl = np.zeros(N_ACTL)
        self.mapping = np.zeros(14)
        self.mapping[M_QH0] = 1.0
        self.mapping[M_QR0] = 1.0
        self.handle = np.zeros(7)
        self.handle[3] = 1.0
        self.target = np.zeros(7)
        self.target[3] = 1.0
        self.cmd = np.zeros(7)
        self.wext_raw = np.zeros(6)
        self.tare = np.zeros(6)
        self.counters = np.zeros(8, dtype=np.int64)


class AvatarBackend(Protocol):
    """What the avatar's control thread drives: MuJoCo now, the Panda through pylibfranka."""

    control_dt: float
    #: True if :meth:`read` blocks until the robot's next tick (it paces the loop itself)
    self_paced: bool

    def start(self) -> None: ...

    def read(self, b: ArmBuffers) -> None:
        """Fill ``b.q, b.qd, b.tau_ext, b.p, b.R, b.J, b.grav`` (grav zero where the robot
        compensates gravity itself)."""
        ...

    def write(self, b: ArmBuffers, head_torque: np.ndarray) -> None:
        """Apply ``b.tau`` (and the head torque) and finish the tick."""
        ...

    def hold_pose(self) -> np.ndarray:
        """The measured TCP pose (4, 4) in {W} at start-up (the reference starts there)."""
        ...

    def gravity(self) -> np.ndarray:
        """g(q) (7,) at the current state for the first command (zero on self-compensating robots)."""
        ...

    def aux(self, b: ArmBuffers) -> None:
        """Slow extras into ``b`` (head angles, gripper width, grasp flag); called at ~50 Hz."""
        ...

    def close(self) -> None: ...


class AvatarController:
    """The control path shared by all backends: ``tick(backend)`` = read, compute
    (:func:`avatar_control_step`), write. The gains are the lockstep plant's."""

    def __init__(self, backend: AvatarBackend, gains: ImpedanceGains, R_WH: np.ndarray, wrench_filter_hz: float,
                 payload_weight: np.ndarray) -> None:
        self.backend = backend
        self.gains = gains
        self.R_WH = np.ascontiguousarray(R_WH, dtype=float)
        self.b = ArmBuffers()
        dt = backend.control_dt
        c = self.b.ctl
        c[A_DT] = dt
        c[A_SWS] = 1.0
        # first-order low-pass of the wrench estimate (as TeleopCore): a = dt / (dt + 1/(2 pi f_c))
        c[A_FILTER] = dt / (dt + 1.0 / (2.0 * math.pi * wrench_filter_hz))
        c[A_LIN_STEP] = gains.config.max_linear_speed * dt
        c[A_ANG_STEP] = gains.config.max_angular_speed * dt
        c[A_PAYLOAD:A_PAYLOAD + 3] = payload_weight  # weight of the held part [N]
        c[A_WS_MIN:A_WS_MIN + 3] = gains.workspace_lower  # the commanded TCP's safe box [m] in {W}
        c[A_WS_MAX:A_WS_MAX + 3] = gains.workspace_upper
        T = backend.hold_pose()
        q = np.empty(4)
        quat_from_matrix(np.ascontiguousarray(T[:3, :3]), q)
        self.b.ref[:3] = T[:3, 3]
        self.b.ref[3:] = q
        self.b.cmd[:] = self.b.ref
        self.b.target[:] = self.b.ref
        self.b.ee[:7] = self.b.ref  # the feedback is valid before the first tick
        self.b.tau[:] = backend.gravity()
        self.head_torque = np.zeros(2)

    def tick(self) -> None:
        """One control period of the backend."""
        b, g = self.b, self.gains
        self.backend.read(b)
        avatar_control_step(b.q, b.qd, b.tau_ext, b.p, b.R, b.J, b.grav, g.packed, g.q0, g.null_stiffness, g.null_damping,
                            g.torque_limits, self.R_WH, b.ctl, b.mapping, b.handle, b.target, b.cmd, b.ref, b.ee,
                            b.wext_raw, b.wext, b.tare, b.tau, b.counters, b.L)
        self.backend.write(b, self.head_torque)


class MujocoAvatarBackend:
    """The MuJoCo insertion scene as the avatar's hardware: ``read`` = ``mj_step1`` + the state
    kernel, ``write`` = torques into ``ctrl`` + ``mj_step2``."""

    self_paced = False

    def __init__(self, plant: Any, peg: str | None = None) -> None:
        self.plant = plant
        self.control_dt = plant.control_dt
        self.v = plant.loop_views()
        self._act = np.asarray(self.v.act, dtype=np.int64)
        self._head_act = np.asarray(plant._head_act, dtype=np.int64)
        self._head_qadr = np.asarray(plant.scene.head_qadr, dtype=np.int64)
        self._head_vadr = np.asarray(plant._head_vadr, dtype=np.int64)
        self.peg = peg

    def start(self) -> None:
        self.plant.forward()

    def hold_pose(self) -> np.ndarray:
        return self.plant.ee_pose()

    def gravity(self) -> np.ndarray:
        return self.plant.arm_gravity()

    def read(self, b: ArmBuffers) -> None:
        v = self.v
        self.plant.step1()
        mujoco_arm_state(v.qpos, v.qvel, v.qfrc_constraint, v.site_xpos, v.site_xmat, v.xanchor, v.xaxis, v.subtree_com,
                         v.subtree_mass, v.gravity, v.qadr, v.vadr, v.jnt_ids, v.body_ids, v.site, b.q, b.qd, b.tau_ext,
                         b.p, b.R, b.J, b.grav)

    def write(self, b: ArmBuffers, head_torque: np.ndarray) -> None:
        ctrl = self.v.ctrl
        ctrl[self._act] = b.tau
        if self._head_act.size:
            ctrl[self._head_act] = head_torque
        self.plant.step2()

    def aux(self, b: ArmBuffers) -> None:
        d = self.plant.data
        if self._head_qadr.size:
            b.head_q[:] = d.qpos[self._head_qadr]
            b.head_qd[:] = d.qvel[self._head_vadr]
        b.gripper[0] = self.plant.gripper_width()
        b.grasped[0] = 1.0 if (self.peg is not None and self.plant.fingers_on(self.peg) == 2) else 0.0
        b.sim_time[0] = self.plant.time

    def tool_point(self, offset: float) -> np.ndarray:
        return self.plant.tool_point(offset)

    def head_camera_position(self) -> np.ndarray | None:
        return self.plant.head_camera_position() if self.plant._camera_id >= 0 else None

    def close(self) -> None:
        self.plant.close()


class SetpointJournal:
    """Every setpoint the control thread applied: (session, seq), its age at application
    [s, by arrival], and the handle-to-command latency [s] (sample time -> the tick that used
    it, wall clock). Ring buffers of ``capacity``; ``violations`` counts applications whose
    (session, seq) did not increase — it must stay 0."""

    def __init__(self, capacity: int = 1 << 17) -> None:
        self.capacity = capacity
        self.seq = np.zeros(capacity, dtype=np.int64)
        self.age = np.zeros(capacity)
        self.latency = np.zeros(capacity)
        self.engaged = np.zeros(capacity, dtype=bool)
        self.n = 0
        self.violations = 0
        self.stale_rejected = 0  # newer setpoints refused because their sample was too old
        self.max_age = 0.0
        self._last = (0, 0)

    def add(self, session: int, seq: int, age: float, latency: float, engaged: bool = False) -> None:
        if (session, seq) <= self._last:
            self.violations += 1
        self._last = (session, seq)
        i = self.n % self.capacity
        self.seq[i], self.age[i], self.latency[i], self.engaged[i] = seq, age, latency, engaged
        self.n += 1
        if age > self.max_age:
            self.max_age = age

    def latencies(self, engaged_only: bool = False) -> np.ndarray:
        """Handle-to-command latencies [s] (of the setpoints applied while engaged)."""
        n = min(self.n, self.capacity)
        lat = self.latency[:n]
        return (lat[self.engaged[:n]] if engaged_only else lat).copy()

    def summary(self) -> dict[str, Any]:
        lat = self.latencies() * 1e6
        out: dict[str, Any] = {"applied": self.n, "order_violations": self.violations, "stale_rejected": self.stale_rejected,
                               "max_age_s": self.max_age}
        if lat.size:
            out.update(latency_p50_us=float(np.percentile(lat, 50)), latency_p99_us=float(np.percentile(lat, 99)),
                       latency_max_us=float(lat.max()))
        eng = self.latencies(engaged_only=True) * 1e6
        if eng.size:
            out.update(engaged_applied=int(eng.size), engaged_latency_p50_us=float(np.percentile(eng, 50)),
                       engaged_latency_p99_us=float(np.percentile(eng, 99)))
        return out


# --------------------------------------------------------------------------------------------
# the device process
# --------------------------------------------------------------------------------------------


_GS_CODE_OFFLINE = GlobalState.offline.code


class AvatarDevice(LiveDevice):
    """The avatar process (module docstring). ``backend`` defaults to the MuJoCo insertion
    scene; ``task`` is the task model (tool offset, payload)."""

    device = Device.avatar
    device_type = DeviceType.avatar
    teleop_peer = "haptic"

    def __init__(self, config: LiveConfig, *, out: str | Path | None, clock: LogClock, backend: AvatarBackend | None = None,
                 key: bytes | None = None, endpoint: Any = None, overwrite: bool = False) -> None:
        from teleonudge.models.robot import RobotConfig

        from .head import HeadController, HeadParams, fit_to_joints
        from .runtime import RuntimeConfig

        s = config.avatar
        super().__init__("avatar", config, s.rates, out=out, clock=clock, key=key, endpoint=endpoint,
                         realtime_priority=s.realtime_priority, overwrite=overwrite)
        self.settings = s
        rt = RuntimeConfig.from_config()
        self.task, scene_plant = _insertion_task_and_plant(backend is None, config.central.seed)
        self.peg = self.task.active_peg
        self.tool_offset = float(self.task.grasp_height(self.peg))
        if backend is None:
            backend = MujocoAvatarBackend(scene_plant, self.peg)
        self.backend = backend
        backend.start()
        if abs(backend.control_dt - 1.0 / s.rates.control_rate_hz) > 1e-9:
            raise ParameterError(f"avatar.rates.control_rate_hz = {s.rates.control_rate_hz} Hz does not match the backend's "
                                 f"control period {backend.control_dt} s")
        robot = RobotConfig.default()
        gains = ImpedanceGains.from_config(ImpedanceConfig.from_config(), robot)
        g = np.array([0.0, 0.0, -9.81]) if not hasattr(backend, "v") else np.asarray(backend.v.gravity, dtype=float)
        payload = self.task.peg(self.peg).mass * g
        self.R_WH = G.rpy_to_matrix(np.deg2rad(s.handle_to_world_rpy_deg))
        self.ctrl = AvatarController(backend, gains, self.R_WH, rt.wrench_filter_hz, payload)
        b = self.ctrl.b
        if not getattr(backend, "self_paced", False):
            # compile (or load from numba's cache) before any thread runs: a first call inside
            # the running loop would hold the interpreter for seconds and trip every watchdog
            b.ctl[A_MODE] = MODE_HOLD
            self.ctrl.tick()
        self.start_pose = b.ref.copy()  # (7,) the origin pose of the handshake
        self.home_pose = self.start_pose.copy()
        self.home_pose[:3] += np.asarray(s.home_offset)
        self.origin = self.start_pose.copy()
        # shared state (self.lock)
        self._sp = np.zeros(7)
        self._sp[3] = 1.0
        self._sp_clutch = False
        self._sp_id = (0, 0)  # (session, seq) of the newest stored setpoint
        self._sp_stamp = 0.0  # sample wall time [s]
        self._sp_rx = -math.inf  # arrival, monotonic [s]
        self._mode = MODE_HOLD
        self._target = self.start_pose.copy()
        from teleonudge.models.vocabulary import AssistParams

        # the base parameters until the central controller's first assist_params (the haptic
        # device starts from the same set, so both ends of the mapping agree)
        self._s_ws = float(AssistParams.base().workspace_scale)
        b.ctl[A_SWS] = self._s_ws
        self._anchor_pending = False
        self._fb = b.state.copy()
        self._fb_lock = threading.Lock()
        self._head_torque = np.zeros(2)
        self._hold_event: tuple[str, float] | None = None  # (reason, watchdog fire time, monotonic)
        # control-thread state
        self._applied = (0, 0)
        self._applied_rx = -math.inf
        self._have_sp = False
        self._watchdog_latched = False
        self._aux_div = max(1, int(round(s.rates.control_rate_hz / 50.0)))
        self._tick = 0
        self._settle: tuple[float, float] | None = None  # (fire time, hold time) awaiting settle
        self.journal = SetpointJournal()
        from .live import RateStats

        self.engaged_periods = RateStats(s.rates.control_rate_hz)  # control periods while engaged (benchmark)
        self.holds: list[dict[str, Any]] = []
        # data thread
        self._data_div_head = max(1, int(round(s.rates.data_rate_hz / s.head_rate_hz)))
        self._data_div_log = max(1, int(round(s.rates.data_rate_hz / s.log_rate_hz)))
        self._data_tick_n = 0
        head = HeadParams.from_config()
        if scene_plant is not None and scene_plant.scene.head_qadr.size:  # the simulated head: damping from its model's inertia (hardware: the config's)
            head = fit_to_joints(head, *scene_plant.head_joint_model())
        self.head = HeadController(head)
        self._head_cmd: Any = None
        self._hmd = (0.0, 0.0)
        self._clipped = 0
        self.logs_arm = self.logs_head = None
        if self.out is not None:
            from .logs import ARM_SCHEMA, HEAD_SCHEMA, SensorLogWriter

            self.logs_arm = SensorLogWriter(self.out / "arm.csv", ARM_SCHEMA, overwrite=overwrite)
            self.logs_head = SensorLogWriter(self.out / "head.csv", HEAD_SCHEMA, overwrite=overwrite)
        self._local_code = LocalState.offline.code

    # -- state thread ------------------------------------------------------------------------------
    def at_origin(self) -> bool:
        with self._fb_lock:
            ee = self._fb[28:41].copy()
        return bool(np.linalg.norm(ee[:3] - self.origin[:3]) < self.settings.origin_position_tolerance
                    and np.linalg.norm(ee[7:10]) < self.settings.origin_speed_tolerance)

    def at_home(self) -> bool:
        with self._fb_lock:
            ee = self._fb[28:41].copy()
        return bool(np.linalg.norm(ee[:3] - self.home_pose[:3]) < self.settings.origin_position_tolerance
                    and np.linalg.norm(ee[7:10]) < self.settings.origin_speed_tolerance)

    def device_inputs(self, requested: GlobalState | None, peer_connected: bool) -> DeviceInputs:
        return DeviceInputs(requested=requested, peer_connected=peer_connected, fault=self.fault, estop=self.estop,
                            at_origin=self.at_origin(), at_home=self.at_home())

    def state_tick(self, now: float, due: int) -> None:
        # the state-machine path of the watchdog: the central (or, engaged, the haptic) link
        prev = self.machine.state
        super().state_tick(now, due)
        new = self.machine.state
        if prev in (LocalState.handshake, LocalState.awaiting_engagement, LocalState.engaged, LocalState.pause,
                    LocalState.home) and new is LocalState.standby:
            fired = self._watchdog_fire_time(now)
            with self.lock:
                if fired is not None and self._hold_event is None:
                    # recorded only when a peer's link is silent past the watchdog (fired is its
                    # fire time): the same watchdog as the control path's, seen by the state
                    # machine first — which of the two threads records it first is a race
                    self._hold_event = ("link watchdog: local state " + prev.value + " -> standby", fired)
        r = self.endpoint.latest("central", "assist_params")
        if r is not None:
            with self.lock:
                self._s_ws = float(r.payload["workspace_scale"])

    def _watchdog_fire_time(self, now: float) -> float | None:
        """When the watchdog that made the machine leave its active state fired (monotonic);
        None if no peer is silent (the supervisor asked for the transition)."""
        w = self.endpoint.config.link.watchdog_s
        times = []
        for peer in ("central", "haptic"):
            st = self.endpoint.peer_status(peer, now)
            if st.last_seen is not None and now - st.last_seen > w:
                times.append(st.last_seen + w)
        return min(times) if times else None

    def teleop_lost(self) -> bool:
        return self._watchdog_latched

    def on_state(self, prev: LocalState, new: LocalState, t: float) -> None:
        self._local_code = new.code
        if new is LocalState.handshake and prev is not LocalState.handshake and prev is not LocalState.awaiting_engagement:
            self.origin = self.start_pose.copy()
        if new is LocalState.home:
            self.origin = self.home_pose.copy()
        if new in (LocalState.handshake, LocalState.awaiting_engagement, LocalState.home):
            mode, target = MODE_HANDSHAKE, self.origin
        elif new is LocalState.engaged:
            mode, target = MODE_ENGAGED, None
        elif new is LocalState.pause:
            mode, target = MODE_PAUSE, None
        else:
            mode, target = MODE_HOLD, None
        with self.lock:
            if new is LocalState.engaged and prev is not LocalState.engaged:
                self._anchor_pending = True
            self._mode = mode
            if target is not None:
                self._target[:] = target

    # -- data thread -------------------------------------------------------------------------------
    def _store_setpoint(self, r: Any, now: float) -> None:
        sid = (r.session, r.seq)
        with self.lock:
            if sid <= self._sp_id:
                return
            pl = r.payload
            self._sp[:3] = pl["handle_position"]
            self._sp[3:] = pl["handle_orientation"]
            self._sp_clutch = bool(pl["clutch"])
            self._sp_id = sid
            self._sp_stamp = r.message.timestamp
            self._sp_rx = r.received_at

    def data_tick(self, now: float, due: int) -> None:
        ep = self.endpoint
        # event-driven within the period: take a setpoint the moment it arrives
        deadline = now + 1.0 / self.rates.data_rate_hz * 0.9
        last = self._sp_id
        while True:
            remaining = deadline - time.monotonic()
            r = ep.wait_for("haptic", "haptic_state", max(0.0, remaining), after_seq=last[1])
            if r is not None and (r.session, r.seq) > last:
                self._store_setpoint(r, now)
                last = (r.session, r.seq)
            if remaining <= 0.0 or self.stop_event.is_set():
                break
        r = ep.latest("haptic", "haptic_state")  # a restarted haptic process (new session, low seq)
        if r is not None and (r.session, r.seq) > self._sp_id:
            self._store_setpoint(r, now)
        with self._fb_lock:
            fb = self._fb.copy()
        self._publish_state(fb)
        self._data_tick_n += 1
        if self._data_tick_n % self._data_div_head == 0:
            self._head_step(fb)
        if self._data_tick_n % self._data_div_log == 0:
            self._log_rows(fb)

    def _clip(self, v: list[float], bound: float) -> list[float]:
        """``v`` within +-``bound`` (the wire schema's sanity limits); clipping is counted."""
        if max(v) > bound or min(v) < -bound:
            self._clipped += 1
            return [min(max(x, -bound), bound) for x in v]
        return v

    def _publish_state(self, fb: np.ndarray) -> None:
        f = fb.tolist()  # plain floats: the schema check's fast path, no per-element numpy calls
        q = f[31:35]
        n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        payload = {
            "ee_position": self._clip(f[28:31], 3.0),
            "ee_orientation": [x / n for x in q],
            "ee_twist": self._clip(f[35:41], 20.0),
            "contact_wrench": self._clip(f[41:47], 1000.0),
            "gripper_width": min(max(f[58], 0.0), 0.2),
            "grasped": f[59] > 0.5,
            "head_pan_tilt": self._clip(f[54:56], math.pi),
        }
        self.endpoint.publish(Message("avatar_state", DeviceType.avatar, self.machine.state, time.time(), payload))

    def _head_step(self, fb: np.ndarray) -> None:
        backend = self.backend
        cam = backend.head_camera_position() if hasattr(backend, "head_camera_position") else None
        if cam is None:
            return
        t = self.clock.t()
        hmd = None
        if "operator" in self.endpoint.peers:
            r = self.endpoint.latest("operator", "operator_input")
            if r is not None and self.endpoint.peer_alive("operator"):
                hmd = tuple(r.payload["head_pan_tilt"])
        if hmd is None:  # the simulated HMD: look at the tool point (as the lockstep runtime)
            ee = fb[28:41]
            R = G.quat_to_matrix(ee[3:7] / np.linalg.norm(ee[3:7]))
            d = ee[:3] + self.tool_offset * R[:, 2] - cam
            hmd = (math.atan2(d[1], d[0]), math.atan2(d[2], math.hypot(d[0], d[1])))
        self.head.set_reference(*hmd)
        try:
            cmd = self.head.update(fb[54:56], t)
        except ParameterError:  # the same t twice (coarse clock) or a NaN angle: keep the torque
            return
        self._head_cmd = cmd
        self._hmd = hmd
        with self.lock:
            self._head_torque[:] = cmd.torque

    def _global_code(self) -> int:
        g = self.requested
        return g.code if g is not None else _GS_CODE_OFFLINE

    def _log_rows(self, fb: np.ndarray) -> None:
        if self.logs_arm is None:
            return
        t = self.clock.t()
        gs, ls = self._global_code(), self._local_code
        row = [gs, ls, *fb[0:7], *fb[7:14], *fb[14:21], *fb[21:28], *fb[28:31], *fb[31:35], *fb[35:41], *fb[41:47],
               *fb[47:50], *fb[50:54], fb[58], 1 if fb[59] > 0.5 else 0]
        self.logs_arm.write_values(t, row)
        hc = self._head_cmd
        if hc is not None and self.logs_head is not None:
            head = [gs, ls, *fb[54:56], *hc.qdot, *hc.q_ref, *hc.q_goal, *hc.torque, *hc.stiffness, *self._hmd,
                    1 if hc.reference_held else 0]
            self.logs_head.write_values(t, head)

    # -- control thread ------------------------------------------------------------------------------
    def max_due(self) -> int:
        return self.settings.max_catchup_ticks

    def make_threads(self) -> list[Any]:
        threads = super().make_threads()
        threads[2].paced = bool(getattr(self.backend, "self_paced", False))
        return threads

    def control_tick(self, now: float, due: int) -> None:
        c = self.ctrl
        b = c.b
        timeout = self.settings.setpoint_timeout_s
        with self.lock:
            mode = self._mode
            new_sp = self._sp_id > self._applied
            if new_sp:
                sp, sp_id, sp_stamp, sp_rx, clutch = self._sp.copy(), self._sp_id, self._sp_stamp, self._sp_rx, self._sp_clutch
            anchor = self._anchor_pending
            self._anchor_pending = False
            b.target[:] = self._target
            b.ctl[A_SWS] = self._s_ws
            c.head_torque[:] = self._head_torque
            hold_event = self._hold_event
        wall = time.time()
        if new_sp:
            if wall - sp_stamp > timeout:  # a setpoint sampled too long ago is stale: never applied
                self.journal.stale_rejected += 1
                self._applied = sp_id  # not newer any more; wait for the next one
            else:
                self._applied, self._applied_rx = sp_id, sp_rx
                b.handle[:] = sp
                b.ctl[A_CLUTCH] = 1.0 if clutch else 0.0
                self._have_sp = True
                self.journal.add(sp_id[0], sp_id[1], now - sp_rx, wall - sp_stamp, mode == MODE_ENGAGED)
        if anchor:
            self._watchdog_latched = False
            b.ctl[A_ANCHOR] = 1.0
            b.ctl[A_TARE] = 1.0
        if mode == MODE_ENGAGED:
            if not self._watchdog_latched and (not self._have_sp or now - self._applied_rx > timeout):
                self._watchdog_latched = True
                fired = self._applied_rx + timeout if self._have_sp else now
                with self.lock:
                    if self._hold_event is None:
                        self._hold_event = hold_event = ("teleop watchdog: no fresh haptic setpoint", fired)
            if self._watchdog_latched:
                mode = MODE_HOLD
        if mode == MODE_ENGAGED:
            self.engaged_periods.record(time.perf_counter_ns())
        else:
            self.engaged_periods.gap()
        b.ctl[A_HAVE_SP] = 1.0 if self._have_sp else 0.0
        b.ctl[A_MODE] = mode
        for _ in range(due):
            c.tick()
        self._tick += 1
        if self._tick % self._aux_div == 0:
            self.backend.aux(b)
        if hold_event is not None and mode in (MODE_HOLD, MODE_PAUSE):
            self._record_hold(hold_event, now, b)
        if self._settle is not None:
            speed = float(np.linalg.norm(b.ee[7:10]))
            if speed < self.settings.hold_speed:
                fired, held = self._settle
                self.holds[-1]["settled_after_fire_s"] = now - fired
                self._settle = None
        with self._fb_lock:
            self._fb[:] = b.state

    def _record_hold(self, event: tuple[str, float], now: float, b: ArmBuffers) -> None:
        reason, fired = event
        with self.lock:
            self._hold_event = None
        rec = {"reason": reason, "hold_latency_s": now - fired, "speed_at_hold": float(np.linalg.norm(b.ee[7:10])),
               "held_at": self.clock.of_monotonic(now), "fired_at": self.clock.of_monotonic(fired)}
        self.holds.append(rec)
        self._settle = (fired, now)
        self.note("safe hold", **rec)

    # -- shutdown ------------------------------------------------------------------------------------
    def before_stop(self) -> None:
        with self.lock:
            self._mode = MODE_HOLD
        time.sleep(0.01)

    def close_logs(self) -> None:
        for w in (self.logs_arm, self.logs_head):
            if w is not None:
                w.close()
        self.backend.close()

    def stats(self) -> dict[str, Any]:
        out = super().stats()
        b = self.ctrl.b
        out.update(journal=self.journal.summary(), holds=self.holds, clipped_publications=self._clipped,
                   engaged_control_periods=self.engaged_periods.summary(),
                   control_ticks=int(b.counters[K_TICKS]), singular_ticks=int(b.counters[K_SINGULAR]),
                   rate_limited_ticks=int(b.counters[K_RATE]), saturated_ticks=int(b.counters[K_SATURATED]))
        return out


def _insertion_task_and_plant(with_plant: bool, seed: int) -> tuple[Any, Any]:
    """The insertion task model and (optionally) its MuJoCo plant (as the lockstep runtime)."""
    from . import scenes
    from .runtime import RuntimeConfig

    if not with_plant:
        from teleonudge.models.tasks import InsertionTask

        return InsertionTask.from_config(), None
    from .mujoco_plant import MujocoPlant

    scene = scenes.build_insertion_scene()
    plant = MujocoPlant(scene, np.random.default_rng([seed, 7]), sleep=RuntimeConfig.from_config().sleep)
    plant.forward()
    return scene.task, plant
