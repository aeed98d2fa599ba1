"""The lockstep runtime (ARCHITECTURE.md "runtimes own time"): one thread, simulated time, a
fixed multi-rate schedule, seeded randomness — bit-for-bit reproducible.

Schedule (integer tick counters at the control rate, no float accumulation):

=====================  =============  ========================================================
what                   rate           where
=====================  =============  ========================================================
arm + haptic + device  1 kHz          :class:`~teleonudge.plant.teleop.TeleopCore` (compiled,
+ physics                             fused with ``mj_step``)
sensor logs, head      200 Hz         arm/head/haptic rows; head control (pure Python, held
control, HMD                          for 5 ms: the pan-tilt loop is ~9 Hz, see the report)
state machines         100 Hz         supervisor + operator/avatar/haptic device machines
operator               1/period       follower: its model dt (0.01 s); scripted: 100 Hz
coordination +         10 Hz          task coordinator, perception freshness, nudge
distribution                          distribution (parameters, cues, target to the devices)
decisions              f_nudge        TaskSnapshot -> nudge manager -> recommender
=====================  =============  ========================================================

The trial protocol: start -> standby -> handshake (avatar holds its start pose, the device
centres its handle) -> awaiting_engagement -> engage -> engaged; the trial ends at
``duration``, or ``success_hold`` seconds after the task succeeded (insertion: the peg's tip
``insertion_depth`` below the mouth within ``insertion_lateral`` of the axis).

Log directory (``out``): ``arm.csv``, ``head.csv``, ``haptic.csv`` (200 Hz, semicolon CSV,
header line; :mod:`teleonudge.plant.logs`), ``recommender.jsonl`` (inputs, detections,
targets/sequences, decisions, cues, parameters, fallbacks, transitions, trial marks,
success), ``summary.json`` (what :func:`run_trial` returns) and, with video, ``head_camera.*``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time as _time
from pathlib import Path
from typing import Any

import numpy as np

from teleonudge.models import geometry as G
from teleonudge.models.config import ParameterError, load_section, packaged_config_path, require_nonnegative, require_positive
from teleonudge.models.vocabulary import AssistParams, Cue, Nudge, Outcome, Recommender, TaskEvent

from .arm_control import ImpedanceConfig, ImpedanceGains
from .coordinator import CoordinatorConfig, TaskCoordinator
from .device import D_P, D_Q, D_V, D_W, DeviceConfig
from .haptic import HapticConfig, HapticGains
from .nudge import NudgeConfig, NudgeManager
from .operators import FollowerDriver, OperatorObservation, ScriptedOperator, ScriptedPath, operator_model_params
from .teleop import (
    MODE_ENGAGED,
    MODE_HANDSHAKE,
    MODE_HOLD,
    MODE_PAUSE,
    R_CONTACT,
    R_COUPLING,
    R_GUIDANCE,
    R_INSERTION,
    R_TOTAL,
    TeleopCore,
)

__all__ = ["RuntimeConfig", "FollowerSetup", "TrialSpec", "LockstepRuntime", "run_trial"]


def _rate_divider(name: str, rate: float, control_rate: float) -> int:
    n = control_rate / rate
    if abs(n - round(n)) > 1e-9 or round(n) < 1:
        raise ParameterError(f"{name} = {rate} Hz must divide the control rate {control_rate} Hz into whole ticks")
    return int(round(n))


@dataclasses.dataclass(frozen=True)
class RuntimeConfig:
    """``[runtime]`` of ``configs/plant/runtime.toml``."""

    log_rate_hz: float = 200.0
    state_rate_hz: float = 100.0
    coordination_rate_hz: float = 10.0
    head_rate_hz: float = 200.0
    channel_delay: float = 0.02  # [s] one way, handle <-> robot (as the follower model's)
    wrench_filter_hz: float = 30.0  # [Hz] low-pass of the external-wrench estimate
    handle_to_world_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # R_WH
    sleep: bool = True  # MuJoCo island sleeping (idle pegs)
    fused: bool = True  # compiled loop with mj_step inside (falls back if unavailable)
    origin_position_tolerance: float = 0.005  # [m] "at the origin pose"
    origin_speed_tolerance: float = 0.01  # [m/s]
    success_hold: float = 0.5  # [s] the trial ends this long after success
    video_fps: float = 15.0
    video_width: int = 320
    video_height: int = 240

    def __post_init__(self) -> None:
        for name in ("log_rate_hz", "state_rate_hz", "coordination_rate_hz", "head_rate_hz", "wrench_filter_hz",
                     "origin_position_tolerance", "origin_speed_tolerance", "video_fps"):
            require_positive(name, getattr(self, name))
        require_nonnegative("channel_delay", self.channel_delay)
        require_nonnegative("success_hold", self.success_hold)
        if self.video_width < 16 or self.video_height < 16:
            raise ParameterError("video_width and video_height must be at least 16 px")

    @classmethod
    def from_config(cls, source: str | Path | None = None) -> RuntimeConfig:
        return load_section(cls, packaged_config_path("plant/runtime") if source is None else source, "runtime")


@dataclasses.dataclass(frozen=True)
class FollowerSetup:
    """``[follower]``: the follower operator's internal model and gain grid."""

    dt: float = 0.01  # [s] the operator's model step = its call period
    guidance_grid: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0)
    workspace_grid: tuple[float, ...] = (1.0, 1.5, 2.0)

    def __post_init__(self) -> None:
        require_positive("follower.dt", self.dt)
        if not self.guidance_grid or not self.workspace_grid:
            raise ParameterError("follower.guidance_grid and follower.workspace_grid must not be empty")

    @classmethod
    def from_config(cls, source: str | Path | None = None) -> FollowerSetup:
        return load_section(cls, packaged_config_path("plant/runtime") if source is None else source, "follower")


@dataclasses.dataclass
class TrialSpec:
    """One trial: task, recommender (any :class:`Recommender` or None), operator
    (``"follower"``, ``"scripted"`` or an object with ``period``/``reset``/``act``/``done``),
    duration [s], seed, log directory (None: no logs) and video."""

    task: str = "insertion"
    recommender: Recommender | None = None
    recommender_name: str = "none"
    operator: Any = "follower"
    duration: float = 60.0
    seed: int = 0
    out: str | Path | None = None
    video: bool = False
    overwrite: bool = False
    config_path: str | Path | None = None
    initial_assist: AssistParams | None = None  # base parameters (default: configs/assist.toml [base])
    target_override: np.ndarray | None = None  # a fixed tool-point target in {W} (reach tests)
    stop_when_done: bool = True  # end at success / operator done


def _scene_for(task: str) -> Any:
    from . import scenes

    if task == "insertion":
        return scenes.build_insertion_scene()
    raise ParameterError(f"task = {task!r}: the plant runtime runs 'insertion' (gearbox and training scenes exist, "
                         "but their simulated operator needs grasp logic that is not built yet)")


class LockstepRuntime:
    """Wires the plant, the loop, the state machines, head, coordinator, nudge manager,
    operator and logs for one trial (module docstring)."""

    def __init__(self, spec: TrialSpec) -> None:
        from teleonudge.models.params import TeleopParams
        from teleonudge.models.robot import RobotConfig

        from .head import HeadController, HeadParams
        from .mujoco_plant import MujocoPlant
        from .state_machines import Device, DeviceStateMachine, GlobalState, Supervisor, SupervisorConfig

        if not (math.isfinite(spec.duration) and spec.duration > 0):
            raise ParameterError(f"duration = {spec.duration} must be a positive number of seconds")
        self.spec = spec
        src = spec.config_path
        self.config = RuntimeConfig.from_config(src)
        self.rng = np.random.default_rng(spec.seed)
        rngs = self.rng.spawn(4)  # perception, operator, recommender (caller's), spare
        self.scene = _scene_for(spec.task)
        self.task = self.scene.task
        self.plant = MujocoPlant(self.scene, rngs[0], sleep=self.config.sleep)
        self.plant.forward()
        self.robot = RobotConfig.default()
        self.arm_config = ImpedanceConfig.from_config(src if src and _has(src, "impedance") else None)
        self.arm_gains = ImpedanceGains.from_config(self.arm_config, self.robot)
        self.haptic_config = HapticConfig.from_config(src if src and _has(src, "haptic") else None)
        self.device_config = DeviceConfig.from_config(src if src and _has(src, "device") else None)
        dt = self.plant.control_dt
        self.dt = dt
        control_rate = 1.0 / dt
        c = self.config
        self.div_log = _rate_divider("log_rate_hz", c.log_rate_hz, control_rate)
        self.div_state = _rate_divider("state_rate_hz", c.state_rate_hz, control_rate)
        self.div_coord = _rate_divider("coordination_rate_hz", c.coordination_rate_hz, control_rate)
        self.div_head = _rate_divider("head_rate_hz", c.head_rate_hz, control_rate)
        self.nudge_config = NudgeConfig.from_config(src if src and _has(src, "nudge") else None)
        self.div_decide = _rate_divider("decision_rate_hz", self.nudge_config.decision_rate_hz, control_rate)
        delay_steps = c.channel_delay / dt
        if abs(delay_steps - round(delay_steps)) > 1e-9:
            raise ParameterError(f"channel_delay = {c.channel_delay} s is not a whole number of control ticks")
        self.R_WH = G.rpy_to_matrix(np.deg2rad(c.handle_to_world_rpy_deg))
        self.core = TeleopCore(self.plant, self.arm_gains, HapticGains.from_config(self.haptic_config), self.device_config,
                               self.R_WH, int(round(delay_steps)), c.wrench_filter_hz, fused=None if c.fused else False)
        self.core.hold_current_pose()
        self.start_pose = self.plant.ee_pose()
        self.base = spec.initial_assist or AssistParams.base()
        self.core.set_assist(*self.base.as_vector())
        self.peg = self.task.active_peg
        self.core.set_payload(self.task.peg(self.peg).mass)
        self.tool_offset = self.task.grasp_height(self.peg)  # TCP -> peg tip along the TCP z axis
        # state machines
        self.supervisor = Supervisor(SupervisorConfig.from_config())
        self.devices = {d: DeviceStateMachine(d) for d in (Device.operator, Device.avatar, Device.haptic)}
        self._Device, self._GlobalState = Device, GlobalState
        # head
        self.head = HeadController(HeadParams.from_config())
        self._head_cmd: Any = None
        # coordination and nudging
        self.coordinator = TaskCoordinator(self.task, CoordinatorConfig.from_config(src if src and _has(src, "coordinator") else None))
        self.logs: Any = None
        if spec.out is not None:
            from .logs import TrialLogs

            self.logs = TrialLogs(spec.out, overwrite=spec.overwrite)
        self.nudge = NudgeManager(spec.recommender, self.nudge_config, base=self.base, log=self.logs.recommender if self.logs else None)
        # operator
        self.operator = self._make_operator(spec.operator, rngs[1], TeleopParams)
        self.div_operator = _rate_divider("operator rate", 1.0 / self.operator.period, control_rate)
        # bookkeeping
        self.tick = 0
        self.engaged_at: float | None = None
        self.success_at: float | None = None
        self.events: list[TaskEvent] = []
        self.cues: frozenset[Cue] = frozenset()
        self.assist = self.base
        self.effort = 0.0  # integral of |u_op| dt [N s]
        self.effort_sq = 0.0  # integral of |u_op|^2 dt [N^2 s]
        self.max_contact = 0.0  # largest |external force| at the TCP [N]
        self.max_peg_contact = 0.0  # largest contact force on the peg (no fingers) [N]
        self._last_decision: Nudge | None = None
        self._last_decision_t = 0.0
        self._last_snapshot: Any = None
        self._frames: list[np.ndarray] = []
        self._next_frame = 0.0
        self._last_target: str | None = None
        self._last_cues: frozenset[Cue] = frozenset()
        self._command_queue: list[str] = ["start"]
        self.wall_time = 0.0

    # -- operators -------------------------------------------------------------------------------
    def _make_operator(self, which: Any, rng: np.random.Generator, TeleopParams: Any) -> Any:
        if not isinstance(which, str):
            for attr in ("period", "reset", "act"):
                if not hasattr(which, attr):
                    raise ParameterError(f"operator object needs a {attr!r} attribute")
            return which
        if which == "scripted":
            return ScriptedOperator(ScriptedPath(), period=0.01)
        if which != "follower":
            raise ParameterError(f"operator = {which!r} must be 'follower', 'scripted' or an operator object")
        from teleonudge.follower.lqg import TaskPhases, derive_gains
        from teleonudge.follower.operator import OperatorParams
        from teleonudge.models.observation import ObservationParams

        setup = FollowerSetup.from_config(self.spec.config_path if self.spec.config_path and _has(self.spec.config_path, "follower") else None)
        hc, dc, ac = self.haptic_config, self.device_config, self.arm_config
        params = operator_model_params(
            TeleopParams.from_config(), handle_mass=dc.mass, handle_damping=dc.damping,
            coupling_stiffness=hc.coupling_stiffness, coupling_damping_ratio=hc.coupling_damping_ratio,
            robot_stiffness=ac.translational_stiffness, robot_damping_ratio=ac.damping_ratio, robot_mass=ac.apparent_mass,
            guidance_stiffness=hc.guidance_stiffness, guidance_saturation=hc.guidance_saturation,
            resistance_damping=hc.resistance_damping, delay=self.config.channel_delay, dt=setup.dt)
        phases = TaskPhases.from_config(self.spec.task)
        grid = [self.base.replace(guidance_scale=g, workspace_scale=w) for g in setup.guidance_grid for w in setup.workspace_grid]
        gains = derive_gains(params, phases, grid)
        return FollowerDriver(params, phases, gains, OperatorParams.from_config() if _packaged("follower/operator") else OperatorParams(),
                              rng, ObservationParams.from_config())

    # -- observations ------------------------------------------------------------------------------
    def tool_point(self) -> np.ndarray:
        T = self.plant.ee_pose()
        return T[:3, 3] + self.tool_offset * T[:3, 2]

    def _tool_seen(self) -> np.ndarray:
        fb = self.core.fb_delayed
        R = G.quat_to_matrix(fb[3:7])
        return fb[:3] + self.tool_offset * R[:, 2]

    def operator_observation(self) -> OperatorObservation:
        h = self.core.handle
        target = self.spec.target_override
        if target is None and self.coordinator.state.target_tool is not None:
            target = self.coordinator.state.target_tool
        mp = self.core.mapping
        T0 = G.transform(G.quat_to_matrix(mp[10:14]), mp[7:10])
        tool0 = T0[:3, 3] + self.tool_offset * T0[:3, 2]
        return OperatorObservation(
            t=self.time, handle_position=h[D_P:D_P + 3].copy(), handle_velocity=h[D_V:D_V + 3].copy(),
            handle_origin=mp[0:3].copy(), tool_seen=self._tool_seen(), tool_true=self.tool_point(), tool_origin=tool0,
            target=None if target is None else np.asarray(target, dtype=float), contact_wrench=self.core.fb_delayed[7:13].copy(),
            R_WH=self.R_WH, assist=self.assist, cues=self.cues)

    @property
    def time(self) -> float:
        return self.tick * self.dt

    # -- state machines ------------------------------------------------------------------------------
    def _at_origin_avatar(self) -> bool:
        T = self.plant.ee_pose()
        v = self.core.ee[7:10]
        return bool(np.linalg.norm(T[:3, 3] - self.start_pose[:3, 3]) < self.config.origin_position_tolerance
                    and np.linalg.norm(v) < self.config.origin_speed_tolerance)

    def _at_origin_haptic(self) -> bool:
        h = self.core.handle
        return bool(np.linalg.norm(h[D_P:D_P + 3]) < self.config.origin_position_tolerance
                    and np.linalg.norm(h[D_V:D_V + 3]) < self.config.origin_speed_tolerance)

    def _state_step(self) -> None:
        from .state_machines import DeviceInputs

        D, GS = self._Device, self._GlobalState
        t = self.time
        g = self.supervisor.state
        origin = {D.operator: True, D.avatar: self._at_origin_avatar(), D.haptic: self._at_origin_haptic()}
        for d, m in self.devices.items():
            m.update(DeviceInputs(requested=g, at_origin=origin[d]), t)
        cmd = None
        if g is GS.offline:
            cmd = "start"
        elif g is GS.idle:
            cmd = "standby"
        elif g is GS.standby and not self._finished():
            cmd = "handshake"
        elif g is GS.awaiting_engagement and not self._finished():
            cmd = "engage"
        elif self._finished() and g is GS.engaged:
            cmd = "standby"
        new = self.supervisor.update({d: m.state for d, m in self.devices.items()}, {d: True for d in self.devices}, cmd, t)
        if self.logs:
            for rec in self.supervisor.pop_records():
                self.logs.recommender.transition(rec)
            for m in self.devices.values():
                for rec in m.pop_records():
                    self.logs.recommender.transition(rec)
        mode = {GS.handshake: MODE_HANDSHAKE, GS.awaiting_engagement: MODE_HANDSHAKE, GS.engaged: MODE_ENGAGED,
                GS.pause: MODE_PAUSE}.get(new, MODE_HOLD)
        if mode == MODE_ENGAGED and not all(self.devices[d].state.value == "engaged" for d in (D.avatar, D.haptic)):
            # operator authority only once the avatar and the haptic device have engaged locally
            mode = MODE_HANDSHAKE
        if mode == MODE_ENGAGED and self.core.mode != MODE_ENGAGED:
            self._engage()
        if mode == MODE_HANDSHAKE:
            self.core.set_command(self.start_pose[:3, 3], G.matrix_to_quat(self.start_pose[:3, :3]))
        self.core.set_mode(mode)

    def _engage(self) -> None:
        self.core.anchor()
        self.core.tare_wrench()
        self.engaged_at = self.time
        self.operator.reset(self.operator_observation())
        if self.logs:
            self.logs.recommender.note(self.time, "engaged: mapping anchored, wrench estimate tared")

    def _finished(self) -> bool:
        return self.success_at is not None and self.time >= self.success_at + self.config.success_hold

    # -- coordination, nudging ---------------------------------------------------------------------------
    def _phase(self) -> str:
        op_phase = getattr(self.operator, "phase", None)
        if op_phase:
            return str(op_phase)
        st = self.coordinator.state
        if st.target_tool is None:
            return "approach"
        tip = self.tool_point()
        above = tip[2] - st.target_tool[2]
        lateral = float(np.hypot(*(tip[:2] - st.target_tool[:2])))
        if above > 0.01 or lateral > 0.01:
            return "approach"
        return "align" if above > 0.0 else "insert"

    def _coordinate(self) -> None:
        t = self.time
        self.plant.update_perception()
        tip = self.tool_point()
        v = self.core.ee[7:10]
        placed: tuple[str, ...] = ()
        peg_T = self.scene.part_pose(self.peg)
        depth, lateral = self.coordinator.insertion_depth(peg_T[:3, 3], self.peg)
        if self.success_at is None and depth >= self.coordinator.config.insertion_depth and lateral <= self.coordinator.config.insertion_lateral:
            self.success_at = t
            self.events += [TaskEvent.insertion_complete, TaskEvent.success]
            placed = (self.peg,)
            if self.logs:
                self.logs.recommender.success(t, True, task=self.spec.task, part=self.peg, depth=depth, lateral=lateral)
        grasped = self.peg if self.plant.fingers_on(self.peg) == 2 else None
        st = self.coordinator.update(t, tip, v, self.plant.object_poses(), grasped, placed)
        if self.spec.target_override is None:
            self.core.set_target(st.target_pose)
        else:  # a fixed tool-point target: the TCP goes there with the start orientation
            R0 = self.start_pose[:3, :3]
            tcp = np.asarray(self.spec.target_override, dtype=float) - self.tool_offset * R0[:, 2]
            self.core.set_target(np.concatenate([tcp, G.matrix_to_quat(R0)]))
        dist = self.nudge.distribute(t, self.supervisor.state.value, self.spec.task)
        if dist.assist != self.assist:
            self.assist = dist.assist
            self.core.set_assist(*self.assist.as_vector())
        self.cues = dist.cues
        f = float(np.linalg.norm(self.core.wext[:3]))
        self.max_peg_contact = max(self.max_peg_contact, self.plant.part_contact_force(self.peg))
        if f > 10.0:
            self.events.append(TaskEvent.high_force)
        if self.logs:
            rec = self.logs.recommender
            if st.target != self._last_target:
                rec.target(t, st.target, intent=st.intent, entropy=st.intent_entropy, admissible=st.intent_admissible,
                           hard_warning=st.hard_warning, soft_suggestion=st.soft_suggestion, target_pose=st.target_pose)
                rec.sequence(t, st.sequence, planner_next=st.planner_next)
                self._last_target = st.target
            if self.cues != self._last_cues:
                rec.cues(t, self.cues)
                self._last_cues = self.cues
            if self.tick % 1000 == 0:
                rec.detection(t, self.plant.object_poses())

    def _snapshot(self) -> Any:
        h = self.core.handle
        tw = np.concatenate([h[D_V:D_V + 3], h[D_W:D_W + 3]])
        r = float(np.hypot(h[0], h[1]))
        margin = min(1.0 - r / self.device_config.workspace_radius, 1.0 - abs(h[2]) / self.device_config.workspace_half_height)
        return self.coordinator.snapshot(
            self.time, phase=self._phase(), ee_pose=self.plant.ee_pose(), ee_twist=self.core.ee[7:13].copy(),
            handle_position=h[D_P:D_P + 3].copy(), handle_twist=tw, handle_wrench=self.core.op.copy(),
            handle_margin=margin, contact_wrench=self.core.wext.copy(), object_poses=self.plant.object_poses(),
            active=tuple(self.nudge.active), assist=self.assist, global_state=self.supervisor.state.value)

    def _data_age(self) -> float:
        tr = self.plant.tracker
        ages = [tr.get(k).age(self.time) for k in tr.known]
        return min(ages) if ages else math.inf

    def _decide(self) -> None:
        snap = self._snapshot()
        t = self.time
        if self._last_decision is not None:
            self.nudge.observe(Outcome(self._last_decision_t, self._last_decision, snap, tuple(self.events)))
            self.events = []
        if self.logs and self.spec.recommender is not None and not self.nudge.gated(snap):
            self.logs.recommender.input(t, snap)
        nudge = self.nudge.decide(snap, self._data_age())
        self._last_snapshot = snap
        if nudge is not None:
            self._last_decision, self._last_decision_t = nudge, t

    # -- head and logs ---------------------------------------------------------------------------------
    def _head_step(self) -> None:
        if self.plant._camera_id < 0:
            return
        q = self.plant.head_joint_positions()
        t = self.time
        cam = self.plant.head_camera_position()
        d = self.tool_point() - cam
        yaw = math.atan2(d[1], d[0])
        pitch = math.atan2(d[2], math.hypot(d[0], d[1]))  # positive looks up
        self.head.set_reference(yaw, pitch)
        cmd = self.head.update(q, t)
        self._head_cmd = cmd
        self.plant.set_head_torque(np.array(cmd.torque))
        self._hmd = (yaw, pitch)

    def _log_rows(self) -> None:
        t = self.time
        c = self.core
        gs = self.supervisor.state.code
        D = self._Device
        q = self.plant.arm_joint_positions()
        dq = self.plant.arm_joint_velocities()
        grasped = 1 if self.coordinator.state.grasped else 0  # from the 10 Hz coordination step
        arm = [gs, self.devices[D.avatar].state.code, *q, *dq, *c.tau, *c.tau_ext, *c.ee[0:3], *c.ee[3:7], *c.ee[7:13],
               *c.wext, *c.ref[0:3], *c.ref[3:7], self.plant.gripper_width(), grasped]
        self.logs.arm.write_values(t, arm)
        hc = self._head_cmd
        if hc is not None:
            head = [gs, self.devices[D.avatar].state.code, *self.plant.head_joint_positions(), *hc.qdot, *hc.q_ref, *hc.q_goal,
                    *hc.torque, *hc.stiffness, *self._hmd, 1 if hc.reference_held else 0]
            self.logs.head.write_values(t, head)
        h = c.handle
        hap = [gs, self.devices[D.haptic].state.code, *h[D_P:D_P + 3], *h[D_Q:D_Q + 4], *h[D_V:D_V + 3], *h[D_W:D_W + 3],
               *c.hap[R_TOTAL], *c.hap[R_COUPLING], *c.hap[R_CONTACT], *c.hap[R_GUIDANCE], *c.hap[R_INSERTION], 0.0,
               1 if c.ctl[1] > 0.5 else 0, *self.assist.as_vector()]
        self.logs.haptic.write_values(t, hap)

    def _video_frame(self) -> None:
        if self.time + 1e-12 >= self._next_frame:
            self._frames.append(self.plant.render_head_camera(self.config.video_width, self.config.video_height))
            self._next_frame += 1.0 / self.config.video_fps

    # -- the loop ------------------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        spec = self.spec
        n_total = int(round(spec.duration / self.dt))
        chunk = min(self.div_log, self.div_state, self.div_operator, self.div_head)
        if self.logs:
            self.logs.recommender.trial(0.0, "start", task=spec.task, recommender=spec.recommender_name,
                                        operator=spec.operator if isinstance(spec.operator, str) else type(spec.operator).__name__,
                                        seed=spec.seed, duration=spec.duration)
        wall0 = _time.perf_counter()
        done_reason = "duration"
        while self.tick < n_total:
            k = self.tick
            if k % self.div_state == 0:
                self._state_step()
            if k % self.div_head == 0:
                self._head_step()
            if k % self.div_coord == 0:
                self._coordinate()
            if k % self.div_decide == 0:
                self._decide()
            if k % self.div_operator == 0 and self.core.mode == MODE_ENGAGED:
                u = self.operator.act(self.operator_observation())
                self.core.set_operator_wrench(u)
            elif self.core.mode != MODE_ENGAGED:
                self.core.set_operator_wrench(np.zeros(6))
            if k % self.div_log == 0:
                if self.logs:
                    self._log_rows()
                if spec.video:
                    self._video_frame()
            steps = min(chunk - (k % chunk), n_total - k)
            self.core.advance(steps)
            self.tick += steps
            u = self.core.op[:3]
            un = float(np.linalg.norm(u))
            self.effort += un * steps * self.dt
            self.effort_sq += un * un * steps * self.dt
            f = float(np.linalg.norm(self.core.wext[:3]))
            if self.core.mode == MODE_ENGAGED and f > self.max_contact:
                self.max_contact = f
            if spec.stop_when_done and self._finished():
                done_reason = "success"
                break
            if spec.stop_when_done and getattr(self.operator, "done", False) and spec.target_override is not None:
                done_reason = "operator done"
                break
        self.wall_time = _time.perf_counter() - wall0
        return self._finish(done_reason)

    def _finish(self, reason: str) -> dict[str, Any]:
        t = self.time
        snap = self._snapshot()
        success = self.success_at is not None
        if self._last_decision is not None:
            self.nudge.observe(Outcome(self._last_decision_t, self._last_decision, snap, tuple(self.events), trial_done=True, success=success))
        cnt = self.core.counters
        summary = {
            "task": self.spec.task,
            "recommender": self.spec.recommender_name,
            "operator": self.spec.operator if isinstance(self.spec.operator, str) else type(self.spec.operator).__name__,
            "seed": self.spec.seed,
            "simulated_time": t,
            "wall_time": self.wall_time,
            "realtime_factor": t / self.wall_time if self.wall_time > 0 else math.inf,
            "end_reason": reason,
            "success": success,
            "completion_time": None if not success or self.engaged_at is None else self.success_at - self.engaged_at,
            "engaged_at": self.engaged_at,
            "max_contact_force": self.max_contact,
            "max_peg_contact_force": self.max_peg_contact,
            "operator_effort": self.effort,
            "operator_effort_sq": self.effort_sq,
            "decisions": self.nudge.decisions,
            "fallbacks": self.nudge.fallbacks,
            "clamps": self.nudge.clamps,
            "ticks": int(cnt[0]),
            "torque_rate_limited_ticks": int(cnt[2]),
            "torque_saturated_ticks": int(cnt[3]),
            "singular_ticks": int(cnt[1]),
            "haptic_clamped_ticks": int(cnt[5]),
            "fused_loop": self.core.fused,
            "final_global_state": self.supervisor.state.value,
        }
        if self.logs:
            self.logs.recommender.trial(t, "end", **{k: v for k, v in summary.items() if k not in ("wall_time", "realtime_factor")})
            self.logs.close()
            if self._frames:
                summary["video"] = str(write_video(Path(self.spec.out) / "head_camera", self._frames, self.config.video_fps))
            (Path(self.spec.out) / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
        self.plant.close()
        return summary


def _has(source: str | Path, section: str) -> bool:
    from teleonudge.models.config import load_toml

    return section in load_toml(source)


def _packaged(name: str) -> bool:
    try:
        return packaged_config_path(name).is_file()
    except Exception:  # noqa: BLE001
        return False


def write_video(stem: Path, frames: list[np.ndarray], fps: float) -> Path:
    """Write RGB frames as an animated WebP (Pillow; GIF if WebP is unavailable)."""
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    duration = int(round(1000.0 / fps))
    path = stem.with_suffix(".webp")
    try:
        images[0].save(path, save_all=True, append_images=images[1:], duration=duration, loop=0, quality=80)
    except (OSError, ValueError, KeyError):  # pragma: no cover - Pillow without WebP
        path = stem.with_suffix(".gif")
        images[0].save(path, save_all=True, append_images=images[1:], duration=duration, loop=0)
    return path


def run_trial(spec: TrialSpec) -> dict[str, Any]:
    """Run one lockstep trial and return its summary (also ``summary.json`` in ``spec.out``)."""
    return LockstepRuntime(spec).run()
