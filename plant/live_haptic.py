"""The haptic device process (thesis 3.1.1, 3.2.3): the handle, its force rendering and, in
simulation, the operator's hand.

**Control thread (1 kHz).** :func:`haptic_render_step` is the *device half* of the lockstep
loop :func:`~teleonudge.plant.teleop.teleop_tick`: the latest robot feedback (TCP pose and
external wrench from ``avatar_state``) is mapped into handle coordinates (``map_to_handle``)
and rendered with the same compiled components — ``coupling_wrench``,
``contact_feedback_wrench``, ``guidance_wrench`` towards the coordinator's target,
``insertion_nudge_wrench`` — summed, rate-limited and clamped by ``limit_wrench``. The backend
then applies the wrench: :class:`VirtualHapticBackend` integrates the virtual sigma.7
(``device_step``, eq. 4.3) under the rendered wrench and the simulated operator's; the Force
Dimension backend (:mod:`teleonudge.plant.hardware_sigma`) sends it to the device.

**Safety.** Robot feedback older than ``haptic.feedback_timeout_s`` while engaged latches the
*hold*: nothing more is rendered (the limiter ramps the wrench to zero within
``max_force / rate_force`` = 10 ms) until a new engagement; the local machine leaves engaged
on its own when the avatar link's watchdog fires.

**The operator.** ``haptic.operator = "follower"``: the follower (LQG on an EKF belief,
:class:`~teleonudge.plant.operators.FollowerDriver`, the same model and gains as the lockstep
runtime) acts at its model rate in a fourth thread, from what reaches it over the network:
the handle (local), the robot's tool point as the avatar reports it (delayed by the network
like video), the target from ``task_target``, the cues and parameters from the central
controller. ``"scripted"``: the PD hand of :class:`~teleonudge.plant.operators.ScriptedOperator`.
It pushes the handle only while the device is engaged (as in the lockstep runtime).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from teleonudge.models import geometry as G
from teleonudge.models.config import ParameterError
from teleonudge.models.vocabulary import ASSIST_FIELDS, AssistParams, Cue

from ._jit import njit
from .arm_control import matrix_from_quat
from .comms import DeviceType, Message
from .device import D_P, D_Q, D_STATE, D_V, D_W, DeviceConfig, device_step
from .haptic import (
    HapticConfig,
    HapticGains,
    contact_feedback_wrench,
    coupling_wrench,
    guidance_wrench,
    insertion_nudge_wrench,
    limit_wrench,
    map_to_handle,
)
from .live import LiveConfig, LiveDevice, LogClock, PeriodicLoop
from .state_machines import Device, GlobalState, LocalState
from .teleop import MODE_ENGAGED, MODE_HANDSHAKE, MODE_HOLD, MODE_PAUSE, R_CONTACT, R_COUPLING, R_GUIDANCE, R_INSERTION, R_RAW, R_TOTAL

__all__ = ["HapticBackend", "VirtualHapticBackend", "HapticController", "HapticDevice", "haptic_render_step", "make_operator"]

# ctl layout of the haptic loop
(H_MODE, H_CLUTCH, H_CLUTCH_PREV, H_SG, H_SWS, H_SHAP, H_GINS, H_TARGET_VALID, H_TP, _H1, _H2, H_TQ, _H3, _H4, _H5,
 H_ANCHOR, H_FB_VALID, H_DT) = range(18)
N_HCTL = 18
M_PH0, M_QH0, M_PR0, M_QR0 = 0, 3, 7, 10
# counters: ticks, rate-limited, clamped, clutch events
HK_TICKS, HK_RATE, HK_CLAMP, HK_CLUTCH = range(4)


@njit
def haptic_render_step(handle, fb, R_WH, ctl, mapping, hap_gains, hap, counters):  # pragma: no cover - compiled
    """The rendered wrench ``hap[R_TOTAL]`` (6,) in {H} for the handle state ``handle`` (13,)
    and the robot feedback ``fb`` (13,: TCP p (3), q (4), external wrench (6) in {W}).

    Engaged with valid feedback: coupling + contact feedback + guidance (if a target) +
    insertion nudge, exactly as :func:`~teleonudge.plant.teleop.teleop_tick` (with the
    network's delay instead of the delay line); otherwise nothing. Always rate-limited and
    clamped. ``ctl[H_ANCHOR]`` anchors the mapping at the handle and the robot pose (one-shot);
    releasing the clutch re-anchors it."""
    dt = ctl[H_DT]
    mode = int(ctl[H_MODE])
    if ctl[H_ANCHOR] > 0.5:
        for i in range(3):
            mapping[M_PH0 + i] = handle[D_P + i]
            mapping[M_PR0 + i] = fb[i]
        for i in range(4):
            mapping[M_QH0 + i] = handle[D_Q + i]
            mapping[M_QR0 + i] = fb[3 + i]
        ctl[H_ANCHOR] = 0.0
        ctl[H_CLUTCH_PREV] = ctl[H_CLUTCH]
    clutch = ctl[H_CLUTCH] > 0.5
    if mode == 2 and not clutch and ctl[H_CLUTCH_PREV] > 0.5:
        for i in range(3):
            mapping[M_PH0 + i] = handle[D_P + i]
            mapping[M_PR0 + i] = fb[i]
        for i in range(4):
            mapping[M_QH0 + i] = handle[D_Q + i]
            mapping[M_QR0 + i] = fb[3 + i]
        counters[HK_CLUTCH] += 1
    ctl[H_CLUTCH_PREV] = 1.0 if clutch else 0.0
    if mode == 2 and ctl[H_FB_VALID] > 0.5:
        p_h = handle[D_P:D_P + 3]
        v_h = handle[D_V:D_V + 3]
        w_h = handle[D_W:D_W + 3]
        R_h = np.empty((3, 3))
        matrix_from_quat(handle[D_Q:D_Q + 4], R_h)
        R_h0 = np.empty((3, 3))
        matrix_from_quat(mapping[M_QH0:M_QH0 + 4], R_h0)
        R_r0 = np.empty((3, 3))
        matrix_from_quat(mapping[M_QR0:M_QR0 + 4], R_r0)
        s_ws = ctl[H_SWS]
        R_d = np.empty((3, 3))
        matrix_from_quat(fb[3:7], R_d)
        p_v = np.empty(3)
        R_v = np.empty((3, 3))
        map_to_handle(fb[0:3], R_d, mapping[M_PH0:M_PH0 + 3], R_h0, mapping[M_PR0:M_PR0 + 3], R_r0, R_WH, s_ws, p_v, R_v)
        coupling_wrench(p_h, R_h, v_h, w_h, p_v, R_v, ctl[H_SHAP], hap_gains, hap[R_COUPLING])
        prev_fb = hap[R_CONTACT].copy()
        contact_feedback_wrench(fb[7:13], R_WH, prev_fb, dt, hap_gains, hap[R_CONTACT])
        if ctl[H_TARGET_VALID] > 0.5:
            R_t = np.empty((3, 3))
            matrix_from_quat(ctl[H_TQ:H_TQ + 4], R_t)
            p_t = np.empty(3)
            R_th = np.empty((3, 3))
            map_to_handle(ctl[H_TP:H_TP + 3], R_t, mapping[M_PH0:M_PH0 + 3], R_h0, mapping[M_PR0:M_PR0 + 3], R_r0, R_WH,
                          s_ws, p_t, R_th)
            guidance_wrench(p_h, R_h, p_t, R_th, ctl[H_SG], hap_gains, hap[R_GUIDANCE])
        else:
            for i in range(6):
                hap[R_GUIDANCE, i] = 0.0
        axis = np.empty(3)
        for i in range(3):
            axis[i] = R_d[i, 2]
        insertion_nudge_wrench(fb[7:13], R_WH, axis, ctl[H_GINS], hap_gains, hap[R_INSERTION])
        for i in range(6):
            hap[R_RAW, i] = hap[R_COUPLING, i] + hap[R_CONTACT, i] + hap[R_GUIDANCE, i] + hap[R_INSERTION, i]
    else:
        for r in range(5):
            for i in range(6):
                hap[r, i] = 0.0
    prev_total = hap[R_TOTAL].copy()
    flags = limit_wrench(hap[R_RAW], prev_total, dt, hap_gains, hap[R_TOTAL])
    if flags & 1:
        counters[HK_RATE] += 1
    if flags & 2:
        counters[HK_CLAMP] += 1
    counters[HK_TICKS] += 1


class HapticBackend(Protocol):
    """What the haptic control thread drives: the virtual device or a sigma.7."""

    control_dt: float
    self_paced: bool

    def start(self) -> None: ...

    def read(self, handle: np.ndarray) -> None:
        """Fill the handle state (13,: p, v, q, w in {H})."""
        ...

    def write(self, wrench: np.ndarray, centering: bool) -> None:
        """Apply the rendered wrench (6,) [N, N m]; ``centering``: the handshake servo."""
        ...

    def set_operator_wrench(self, wrench: np.ndarray) -> None:
        """The simulated operator's wrench (virtual device only; hardware ignores it)."""
        ...

    def gripper(self) -> float:
        """Gripper command in [0, 1]."""
        ...

    def close(self) -> None: ...


class VirtualHapticBackend:
    """The virtual sigma.7 (:func:`~teleonudge.plant.device.device_step`) stepped by the
    control thread with the rendered and the operator's wrench."""

    self_paced = False

    def __init__(self, config: DeviceConfig, control_dt: float) -> None:
        self.config = config
        self.params = config.packed()
        self.control_dt = float(control_dt)
        self.state = np.zeros(D_STATE)
        self.state[D_Q] = 1.0
        self.grip = np.array([1.0, 0.0, 0.0, 0.0])
        self.wall = np.zeros(6)
        self.op = np.zeros(6)

    def start(self) -> None:
        pass

    def read(self, handle: np.ndarray) -> None:
        handle[:] = self.state

    def write(self, wrench: np.ndarray, centering: bool) -> None:
        device_step(self.state, wrench, self.op, self.params, 1 if centering else 0, self.grip, self.control_dt, self.wall)

    def set_operator_wrench(self, wrench: np.ndarray) -> None:
        self.op[:] = wrench

    def anchor_grip(self) -> None:
        """The operator's passive wrist holds the handle's orientation at engagement."""
        self.grip[:] = self.state[D_Q:D_Q + 4]

    def gripper(self) -> float:
        return 0.0

    def close(self) -> None:
        pass


class HapticController:
    """The control path shared by the backends: ``tick(fb)`` = read the handle, render
    (:func:`haptic_render_step`), write the wrench."""

    def __init__(self, backend: HapticBackend, gains: HapticGains, R_WH: np.ndarray) -> None:
        self.backend = backend
        self.gains = gains
        self.R_WH = np.ascontiguousarray(R_WH, dtype=float)
        self.handle = np.zeros(D_STATE)
        self.handle[D_Q] = 1.0
        self.fb = np.zeros(13)
        self.fb[3] = 1.0
        self.ctl = np.zeros(N_HCTL)
        self.ctl[H_DT] = backend.control_dt
        self.ctl[H_SWS] = 1.0
        self.ctl[H_TQ] = 1.0
        self.mapping = np.zeros(14)
        self.mapping[M_QH0] = 1.0
        self.mapping[M_QR0] = 1.0
        self.hap = np.zeros((7, 6))
        self.counters = np.zeros(4, dtype=np.int64)

    def tick(self) -> None:
        self.backend.read(self.handle)
        haptic_render_step(self.handle, self.fb, self.R_WH, self.ctl, self.mapping, self.gains.packed, self.hap, self.counters)
        self.backend.write(self.hap[R_TOTAL], int(self.ctl[H_MODE]) == MODE_HANDSHAKE)


def make_operator(kind: str, task: str, base: AssistParams, rng: np.random.Generator) -> Any:
    """The simulated operator of the lockstep runtime: the follower (model matched to the
    plant's gains, gains derived for the configured grid) or the scripted PD hand."""
    from .operators import FollowerDriver, ScriptedOperator, ScriptedPath, operator_model_params
    from teleonudge.models.config import packaged_config_path

    from .runtime import FollowerSetup, RuntimeConfig

    if kind == "scripted":
        return ScriptedOperator(ScriptedPath(), period=0.01)
    if kind != "follower":
        raise ParameterError(f"operator = {kind!r} must be 'follower' or 'scripted'")
    from teleonudge.follower.lqg import TaskPhases, derive_gains
    from teleonudge.follower.operator import OperatorParams
    from teleonudge.models.observation import ObservationParams
    from teleonudge.models.params import TeleopParams

    from .arm_control import ImpedanceConfig

    setup = FollowerSetup.from_config()
    hc, dc, ac = HapticConfig.from_config(), DeviceConfig.from_config(), ImpedanceConfig.from_config()
    rt = RuntimeConfig.from_config()
    params = operator_model_params(
        TeleopParams.from_config(), handle_mass=dc.mass, handle_damping=dc.damping,
        coupling_stiffness=hc.coupling_stiffness, coupling_damping_ratio=hc.coupling_damping_ratio,
        robot_stiffness=ac.translational_stiffness, robot_damping_ratio=ac.damping_ratio, robot_mass=ac.apparent_mass,
        guidance_stiffness=hc.guidance_stiffness, guidance_saturation=hc.guidance_saturation,
        resistance_damping=hc.resistance_damping, delay=rt.channel_delay, dt=setup.dt)
    phases = TaskPhases.from_config(task)
    grid = [base.replace(guidance_scale=g, workspace_scale=w) for g in setup.guidance_grid for w in setup.workspace_grid]
    gains = derive_gains(params, phases, grid)
    try:
        op_params = OperatorParams.from_config() if packaged_config_path("follower/operator").is_file() else OperatorParams()
    except Exception:  # noqa: BLE001 - no packaged operator config: the dataclass defaults
        op_params = OperatorParams()
    return FollowerDriver(params, phases, gains, op_params, rng, ObservationParams.from_config())


class HapticDevice(LiveDevice):
    """The haptic process (module docstring)."""

    device = Device.haptic
    device_type = DeviceType.haptic
    teleop_peer = "avatar"

    def __init__(self, config: LiveConfig, *, out: str | Path | None, clock: LogClock, backend: HapticBackend | None = None,
                 operator: Any = None, key: bytes | None = None, endpoint: Any = None, overwrite: bool = False) -> None:
        s = config.haptic
        super().__init__("haptic", config, s.rates, out=out, clock=clock, key=key, endpoint=endpoint,
                         realtime_priority=s.realtime_priority, overwrite=overwrite)
        self.settings = s
        self.dev_config = DeviceConfig.from_config()
        if backend is None:
            backend = VirtualHapticBackend(self.dev_config, 1.0 / s.rates.control_rate_hz)
        self.backend = backend
        backend.start()
        self.base = AssistParams.base()
        self.R_WH = G.rpy_to_matrix(np.deg2rad(s.handle_to_world_rpy_deg))
        self.ctrl = HapticController(backend, HapticGains.from_config(HapticConfig.from_config()), self.R_WH)
        self.ctrl.ctl[[H_SG, H_SWS, H_SHAP, H_GINS]] = self.base.as_vector()
        if not getattr(backend, "self_paced", False):
            self.ctrl.tick()  # compile / load the kernels before the threads run (see AvatarDevice)
        if operator is None and s.operator != "none":
            operator = make_operator(s.operator, config.central.task, self.base, np.random.default_rng([config.central.seed, 2]))
        self.operator = operator
        # shared (self.lock)
        self._fb = np.zeros(13)
        self._fb[3] = 1.0
        self._fb_id = (0, 0)
        self._fb_rx = -math.inf
        self._mode = MODE_HOLD
        self._anchor_pending = False
        self._assist = self.base
        self._target: tuple[np.ndarray, np.ndarray, np.ndarray, float] | None = None  # (pose p, q, tool, offset)
        self._tool_offset = 0.0
        self._cues: frozenset[Cue] = frozenset()
        self._clutch = False
        self._relay_id = 0
        self._op = np.zeros(6)
        self._state = np.zeros(D_STATE)
        self._state[D_Q] = 1.0
        self._hap = np.zeros((7, 6))
        self._sample_wall = time.time()
        self._mapping = self.ctrl.mapping.copy()
        # control thread
        self._latched = False
        self._hold_event: tuple[str, float] | None = None
        self.holds: list[dict[str, Any]] = []
        self._applied_fb = (0, 0)
        self._applied_fb_rx = -math.inf
        self.fb_order_violations = 0
        self.fb_applied = 0
        # operator thread
        self._op_engaged = False
        self._op_needs_reset = False
        self._data_n = 0
        self._div_log = max(1, int(round(s.rates.data_rate_hz / s.log_rate_hz)))
        self._div_aux = max(1, int(round(s.rates.data_rate_hz / 100.0)))
        self._local_code = LocalState.offline.code
        self.logs = None
        if self.out is not None:
            from .logs import HAPTIC_SCHEMA, SensorLogWriter

            self.logs = SensorLogWriter(self.out / "haptic.csv", HAPTIC_SCHEMA, overwrite=overwrite)

    # -- state thread ----------------------------------------------------------------------------------
    def at_origin(self) -> bool:
        with self.lock:
            s = self._state.copy()
        return bool(np.linalg.norm(s[D_P:D_P + 3]) < self.settings.origin_position_tolerance
                    and np.linalg.norm(s[D_V:D_V + 3]) < self.settings.origin_speed_tolerance)

    def at_home(self) -> bool:
        return self.at_origin()  # the handle's home is its centre

    def state_tick(self, now: float, due: int) -> None:
        super().state_tick(now, due)
        ep = self.endpoint
        a = ep.latest("central", "assist_params")
        tt = ep.latest("central", "task_target")
        cu = ep.latest("central", "cues")
        cr = ep.latest("central", "console_relay")
        with self.lock:
            if a is not None:
                self._assist = AssistParams.from_vector([a.payload[k] for k in ASSIST_FIELDS])
            if tt is not None:
                pl = tt.payload
                self._tool_offset = float(pl["tool_offset"])
                self._target = (np.array(pl["target_position"]), np.array(pl["target_orientation"]),
                                np.array(pl["tool_target"]), self._tool_offset) if pl["valid"] else None
            if cu is not None:
                self._cues = frozenset(Cue(c) for c in cu.payload["active"])
            if cr is not None and cr.payload["command_id"] != self._relay_id:
                self._relay_id = int(cr.payload["command_id"])
                self._clutch = bool(cr.payload["clutch"])

    def teleop_lost(self) -> bool:
        return self._latched

    def on_state(self, prev: LocalState, new: LocalState, t: float) -> None:
        self._local_code = new.code
        if new in (LocalState.handshake, LocalState.awaiting_engagement, LocalState.home):
            mode = MODE_HANDSHAKE
        elif new is LocalState.engaged:
            mode = MODE_ENGAGED
        elif new is LocalState.pause:
            mode = MODE_PAUSE
        else:
            mode = MODE_HOLD
        with self.lock:
            if new is LocalState.engaged and prev is not LocalState.engaged:
                self._anchor_pending = True
                self._op_needs_reset = True
            if prev in (LocalState.engaged, LocalState.pause) and new is LocalState.standby and self._hold_event is None:
                st = [self.endpoint.peer_status(p) for p in ("central", "avatar")]
                w = self.endpoint.config.link.watchdog_s
                silent = [s.last_seen + w for s in st if s.last_seen is not None and time.monotonic() - s.last_seen > w]
                if silent:
                    self._hold_event = (f"link watchdog: local state {prev.value} -> standby", min(silent))  # as the avatar names it
            self._mode = mode
            self._op_engaged = new is LocalState.engaged

    # -- data thread ------------------------------------------------------------------------------------
    def data_tick(self, now: float, due: int) -> None:
        ep = self.endpoint
        r = ep.latest("avatar", "avatar_state")
        if r is not None and (r.session, r.seq) > self._fb_id:
            pl = r.payload
            with self.lock:
                self._fb[0:3] = pl["ee_position"]
                self._fb[3:7] = pl["ee_orientation"]
                self._fb[7:13] = pl["contact_wrench"]
                self._fb_id = (r.session, r.seq)
                self._fb_rx = r.received_at
        with self.lock:
            st = self._state.copy()
            hap = self._hap.copy()
            stamp = self._sample_wall
            clutch = self._clutch
            assist = self._assist
            op = self._op.copy()
        self._publish(st, hap, stamp, clutch)
        self._data_n += 1
        if self._data_n % self._div_aux == 0:
            self._publish_aux(st, op)
        if self._data_n % self._div_log == 0 and self.logs is not None:
            gs = self.requested.code if self.requested is not None else GlobalState.offline.code
            row = [gs, self._local_code, *st[D_P:D_P + 3], *st[D_Q:D_Q + 4], *st[D_V:D_V + 3], *st[D_W:D_W + 3],
                   *hap[R_TOTAL], *hap[R_COUPLING], *hap[R_CONTACT], *hap[R_GUIDANCE], *hap[R_INSERTION],
                   float(self.backend.gripper()), 1 if clutch else 0, *assist.as_vector()]
            self.logs.write_values(self.clock.t(), row)

    @staticmethod
    def _clip(v: list[float], bound: float) -> list[float]:
        if max(v) > bound or min(v) < -bound:
            return [min(max(x, -bound), bound) for x in v]
        return v

    def _publish(self, st: np.ndarray, hap: np.ndarray, stamp: float, clutch: bool) -> None:
        s = st.tolist()  # plain floats: the schema check's fast path
        q = s[D_Q:D_Q + 4]
        n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        payload = {
            "handle_position": self._clip(s[D_P:D_P + 3], 2.0),
            "handle_orientation": [x / n for x in q],
            "handle_twist": self._clip(s[D_V:D_V + 3] + s[D_W:D_W + 3], 20.0),
            "rendered_wrench": self._clip(hap[R_TOTAL].tolist(), 200.0),
            "gripper_command": min(max(float(self.backend.gripper()), 0.0), 1.0),
            "clutch": bool(clutch),
        }
        # timestamp = when the handle was sampled (the latency benchmark measures from here)
        self.endpoint.publish(Message("haptic_state", DeviceType.haptic, self.machine.state, stamp, payload))

    def _publish_aux(self, st: np.ndarray, op: np.ndarray) -> None:
        dc = self.dev_config
        p = st[D_P:D_P + 3]
        margin = min(1.0 - math.hypot(p[0], p[1]) / dc.workspace_radius, 1.0 - abs(p[2]) / dc.workspace_half_height)
        payload = {
            "operator_wrench": [float(x) for x in np.clip(op, -200.0, 200.0)],
            "operator_wrench_known": self.operator is not None,
            "workspace_margin": float(min(max(margin, -10.0), 1.0)),
        }
        self.endpoint.publish(Message("haptic_aux", DeviceType.haptic, self.machine.state, time.time(), payload),
                              to=["central"], max_rate_hz=100.0)

    # -- control thread -----------------------------------------------------------------------------------
    def control_tick(self, now: float, due: int) -> None:
        c = self.ctrl
        ctl = c.ctl
        with self.lock:
            mode = self._mode
            fb_id, fb_rx = self._fb_id, self._fb_rx
            if fb_id > self._applied_fb:
                c.fb[:] = self._fb
                new_fb = True
            else:
                new_fb = False
            anchor = self._anchor_pending
            self._anchor_pending = False
            a = self._assist
            tgt = self._target
            clutch = self._clutch
            op = self._op.copy()
            hold_event = self._hold_event
        if new_fb:
            if fb_id <= self._applied_fb:  # pragma: no cover - guarded above; kept as the invariant
                self.fb_order_violations += 1
            self._applied_fb, self._applied_fb_rx = fb_id, fb_rx
            self.fb_applied += 1
        ctl[H_SG], ctl[H_SWS], ctl[H_SHAP], ctl[H_GINS] = a.guidance_scale, a.workspace_scale, a.haptic_resistance_scale, a.insertion_helper_gain
        if tgt is None:
            ctl[H_TARGET_VALID] = 0.0
        else:
            ctl[H_TP:H_TP + 3] = tgt[0]
            ctl[H_TQ:H_TQ + 4] = tgt[1]
            ctl[H_TARGET_VALID] = 1.0
        ctl[H_CLUTCH] = 1.0 if clutch else 0.0
        fresh = now - self._applied_fb_rx <= self.settings.feedback_timeout_s
        ctl[H_FB_VALID] = 1.0 if fresh else 0.0
        if anchor:
            self._latched = False
            ctl[H_ANCHOR] = 1.0
            if isinstance(self.backend, VirtualHapticBackend):
                self.backend.anchor_grip()
        if mode == MODE_ENGAGED:
            if not self._latched and not fresh:
                self._latched = True
                with self.lock:
                    if self._hold_event is None:
                        self._hold_event = hold_event = ("feedback watchdog: no fresh avatar_state",
                                                         self._applied_fb_rx + self.settings.feedback_timeout_s)
            if self._latched:
                mode = MODE_HOLD
        ctl[H_MODE] = mode
        self.backend.set_operator_wrench(op if mode == MODE_ENGAGED else np.zeros(6))
        for _ in range(due):  # a late tick catches up, so the virtual handle's time keeps up with the wall clock
            c.tick()
        wall = time.time()
        if hold_event is not None and mode in (MODE_HOLD, MODE_PAUSE):
            with self.lock:
                self._hold_event = None
            rec = {"reason": hold_event[0], "hold_latency_s": now - hold_event[1], "held_at": self.clock.of_monotonic(now)}
            self.holds.append(rec)
            self.note("safe hold", **rec)
        with self.lock:
            self._state[:] = c.handle
            self._hap[:] = c.hap
            self._sample_wall = wall
            self._mapping[:] = c.mapping

    # -- the operator (a simulated human) ----------------------------------------------------------------
    def max_due(self) -> int:
        # the virtual handle is simulated: a late control tick integrates the missed periods
        return 5 if isinstance(self.backend, VirtualHapticBackend) else 1

    def make_threads(self) -> list[PeriodicLoop]:
        threads = super().make_threads()
        threads[2].paced = bool(getattr(self.backend, "self_paced", False))
        if self.operator is not None:
            period = float(self.operator.period)
            # the follower's model steps dt per call: a late call is repeated (up to 3) so its
            # model time keeps up with the wall clock
            threads.append(PeriodicLoop("haptic-operator", 1.0 / period, self.operator_tick, self.stop_event,
                                        on_error=self._on_error("operator"), max_due=3))
        return threads

    def observation(self) -> Any:
        from .operators import OperatorObservation

        with self.lock:
            st = self._state.copy()
            fb = self._fb.copy()
            mp = self._mapping.copy()
            tgt = self._target
            off = self._tool_offset
            assist, cues = self._assist, self._cues
        R = G.quat_to_matrix(fb[3:7])
        tool = fb[:3] + off * R[:, 2]
        R0 = G.quat_to_matrix(mp[M_QR0:M_QR0 + 4])
        tool0 = mp[M_PR0:M_PR0 + 3] + off * R0[:, 2]
        return OperatorObservation(
            t=self.clock.t(), handle_position=st[D_P:D_P + 3].copy(), handle_velocity=st[D_V:D_V + 3].copy(),
            handle_origin=mp[M_PH0:M_PH0 + 3].copy(), tool_seen=tool, tool_true=tool, tool_origin=tool0,
            target=None if tgt is None else tgt[2].copy(), contact_wrench=fb[7:13].copy(), R_WH=self.R_WH,
            assist=assist, cues=cues)

    def operator_tick(self, now: float, due: int) -> None:
        with self.lock:
            engaged = self._op_engaged
            reset = self._op_needs_reset
            self._op_needs_reset = False
        if not engaged:
            with self.lock:
                self._op[:] = 0.0
            return
        if reset:
            time.sleep(0.005)  # let the control thread anchor the mapping first
            self.operator.reset(self.observation())
        obs = self.observation()
        for _ in range(due):
            u = np.asarray(self.operator.act(obs), dtype=float)
        if u.shape != (6,) or not np.isfinite(u).all():
            raise ParameterError(f"operator returned {u!r}; expected 6 finite values [N, N m]")
        with self.lock:
            self._op[:] = u

    # -- shutdown ------------------------------------------------------------------------------------------
    def before_stop(self) -> None:
        with self.lock:
            self._mode = MODE_HOLD
            self._op[:] = 0.0
        time.sleep(0.02)  # the limiter ramps the rendered wrench to zero

    def close_logs(self) -> None:
        if self.logs is not None:
            self.logs.close()
        self.backend.close()

    def stats(self) -> dict[str, Any]:
        out = super().stats()
        k = self.ctrl.counters
        out.update(holds=self.holds, feedback_applied=self.fb_applied, feedback_order_violations=self.fb_order_violations,
                   render_ticks=int(k[HK_TICKS]), rate_limited_ticks=int(k[HK_RATE]), clamped_ticks=int(k[HK_CLAMP]),
                   operator=type(self.operator).__name__ if self.operator is not None else None)
        return out

