"""The lockstep runtime (ARCHITECTURE.md "runtimes own time"): one thread, simulated time, a
fixed multi-rate schedule, seeded randomness — bit-for-bit reproducible.

Schedule (integer tick counters at the control rate, no float accumulation):

=====================  =============  ========================================================
what                   rate           where
=====================  =============  ========================================================
arm + haptic + device  1 kHz          :class:`~teleonudge.plant.teleop.TeleopCore` (compiled,
+ physics                             fused with ``mj_step``)
sensor logs            200 Hz         rows captured inside the compiled loop
                                      (:class:`~teleonudge.plant.teleop.LoopRecorder`), written
                                      in blocks every ``log_drain_interval``
head control, HMD      200 Hz         inside the compiled loop (:func:`~teleonudge.plant.head.head_tick`,
                                      the kernels HeadController runs too; torque held for 5 ms:
                                      the pan-tilt loop is ~9 Hz)
state machines         100 Hz         supervisor + operator/avatar/haptic device machines,
                                      scripted protocol events (:attr:`TrialSpec.events`)
operator               1/period       follower: its model dt (``[follower] dt``); scripted: 100 Hz
coordination +         10 Hz          task coordinator, perception freshness, nudge
distribution                          distribution (parameters, cues, target to the devices)
decisions              f_nudge        TaskSnapshot -> nudge manager -> recommender
=====================  =============  ========================================================

Python runs only at the ticks where one of the Python tasks (state machines, operator,
coordination, decisions, log drain) is due (the greatest common divisor of their periods); the
compiled loop runs the ticks in between in one call, the head at its own ticks among them.

The trial protocol: start -> standby -> handshake (avatar holds its start pose, the device
centres its handle) -> awaiting_engagement -> engage -> engaged; the task ends ``success_hold``
seconds after it succeeded (insertion: the peg's tip ``insertion_depth`` below the mouth within
``insertion_lateral`` of the axis; gearbox / training: every part placed), then — with
``home_after_trial`` — the experimenter presses *home* (thesis 5.1.3): the arm returns to its
start configuration (the home pose of every scene), the handle to the device centre, and the
trial ends once the supervisor is back in awaiting_engagement (or at ``duration``).
:attr:`TrialSpec.events` adds scripted operator / experimenter actions: supervisor commands
(``pause``, ``resume``, ``home``, ``stop``, ``reset``, ...) and the clutch (``clutch_on`` /
``clutch_off``).

Pick-and-place tasks (gearbox, training): the operator's gripper command
(:attr:`~teleonudge.plant.operators.FollowerDriver.grip_closed`) drives the Franka hand (force-
limited squeeze or fully open); a part is grasped when both fingers touch it; its weight is
then compensated as the arm's payload.

Log directory (``out``): ``arm.csv``, ``head.csv``, ``haptic.csv`` (200 Hz, semicolon CSV,
header line; :mod:`teleonudge.plant.logs`), ``recommender.jsonl`` (inputs, detections,
targets/sequences, decisions, cues, parameters, fallbacks, transitions, trial marks,
success), ``summary.json`` (what :func:`run_trial` returns) and, with video, ``head_camera.*``.
Crash safety: rows wait in the loop's buffer for at most ``log_drain_interval`` of simulated
time and in the writers for less than ``flush_interval`` (``configs/plant/logs.toml``), so a
killed trial loses less than their sum (checked < 1 s, thesis 5.4).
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
from ._runtime_kernels import observation_vectors
from .nudge import NudgeConfig, NudgeManager
from .head import HS_DONE_TICK
from .operators import ClutchHabit, FollowerDriver, OperatorObservation, ScriptedOperator, ScriptedPath, operator_model_params, plant_phases
from .teleop import (
    A_EFFORT,
    A_EFFORT_SQ,
    A_MAX_CONTACT,
    C_MODE,
    MODE_ENGAGED,
    MODE_HANDSHAKE,
    MODE_HOLD,
    MODE_PAUSE,
    R_CONTACT,
    R_COUPLING,
    R_GUIDANCE,
    R_INSERTION,
    R_TOTAL,
    LoopRecorder,
    TeleopCore,
)

__all__ = ["RuntimeConfig", "FollowerSetup", "TrialSpec", "LockstepRuntime", "run_trial", "TASKS", "EVENTS"]

#: Tasks the runtime runs.
TASKS: tuple[str, ...] = ("insertion", "gearbox", "training")
#: Scripted events of :attr:`TrialSpec.events`: supervisor commands and the clutch.
EVENTS: tuple[str, ...] = ("start", "shutdown", "standby", "handshake", "engage", "pause", "resume", "home", "stop",
                           "reset", "clutch_on", "clutch_off")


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
    success_hold: float = 0.5  # [s] the task ends this long after success
    home_after_trial: bool = True  # then the experimenter presses home (5.1.3)
    log_drain_interval: float = 0.1  # [s] longest time sensor rows wait in the loop's buffer
    fast_logs: bool = True  # rows captured in the compiled loop (False: per-row Python path)
    video_fps: float = 15.0
    video_width: int = 320
    video_height: int = 240

    def __post_init__(self) -> None:
        for name in ("log_rate_hz", "state_rate_hz", "coordination_rate_hz", "head_rate_hz", "wrench_filter_hz",
                     "origin_position_tolerance", "origin_speed_tolerance", "video_fps", "log_drain_interval"):
            require_positive(name, getattr(self, name))
        require_nonnegative("channel_delay", self.channel_delay)
        require_nonnegative("success_hold", self.success_hold)
        if self.log_drain_interval > 0.5:
            raise ParameterError(f"log_drain_interval = {self.log_drain_interval} s must be <= 0.5 s: with the writers' "
                                 "flush interval (<= 0.5 s) a crash must lose less than the last second (thesis 5.4)")
        for name in ("sleep", "fused", "home_after_trial", "fast_logs"):
            if not isinstance(getattr(self, name), bool):
                raise ParameterError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.video_width < 16 or self.video_height < 16:
            raise ParameterError("video_width and video_height must be at least 16 px")

    @classmethod
    def from_config(cls, source: str | Path | None = None) -> RuntimeConfig:
        return load_section(cls, packaged_config_path("plant/runtime") if source is None else source, "runtime")


@dataclasses.dataclass(frozen=True)
class FollowerSetup:
    """``[follower]``: the follower operator's internal model and gain grid, and the heights of
    the plant's pick-and-place motions (:func:`~teleonudge.plant.operators.plant_phases`)."""

    dt: float = 0.01  # [s] the operator's model step = its call period
    guidance_grid: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0)
    workspace_grid: tuple[float, ...] = (1.0, 1.5, 2.0)
    lift_height: float = 0.05  # [m] straight up from the pick pose after the grasp
    transport_height: float = 0.10  # [m] above the place pose before placing (clears the shafts)
    clutch: ClutchHabit = ClutchHabit()  # how the simulated operator clutches ...
    clutch_tasks: tuple[str, ...] = ("gearbox", "training")  # ... in these tasks (long moves)

    def __post_init__(self) -> None:
        require_positive("follower.dt", self.dt)
        require_positive("follower.lift_height", self.lift_height)
        require_positive("follower.transport_height", self.transport_height)
        if not self.guidance_grid or not self.workspace_grid:
            raise ParameterError("follower.guidance_grid and follower.workspace_grid must not be empty")

    @classmethod
    def from_config(cls, source: str | Path | None = None) -> FollowerSetup:
        return load_section(cls, packaged_config_path("plant/runtime") if source is None else source, "follower")


@dataclasses.dataclass
class TrialSpec:
    """One trial: task, recommender (any :class:`Recommender` or None), operator
    (``"follower"``, ``"scripted"`` or an object with ``period``/``reset``/``act``/``done``),
    duration [s], seed, log directory (None: no logs) and video.

    ``events``: scripted actions ``(t [s], name)`` with ``name`` in :data:`EVENTS`, applied at
    the first state-machine tick at or after ``t`` (one supervisor command per tick, in order).
    ``layout_seed``: gearbox / training layouts are drawn from the trial's seed when True
    (:func:`~teleonudge.plant.scenes.sample_gearbox_layout`), else the task's nominal layout."""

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
    events: tuple[tuple[float, str], ...] = ()
    layout_seed: bool = False


def _scene_for(task: str, rng: np.random.Generator | None = None) -> Any:
    """The MuJoCo scene of ``task`` (gearbox / training: random layout from ``rng`` if given)."""
    from . import scenes

    if task == "insertion":
        return scenes.build_insertion_scene()
    if task == "gearbox":
        return scenes.build_gearbox_scene(rng=rng)
    if task == "training":
        return scenes.build_training_scene(rng=rng)
    raise ParameterError(f"task = {task!r} is not one of {list(TASKS)}")


def _check_events(events: Any) -> tuple[tuple[float, str], ...]:
    out = []
    for i, ev in enumerate(events):
        try:
            t, name = ev
            t = float(t)
        except (TypeError, ValueError) as exc:
            raise ParameterError(f"events[{i}] = {ev!r} must be a (time [s], name) pair") from exc
        if not (math.isfinite(t) and t >= 0.0):
            raise ParameterError(f"events[{i}]: time {t} must be finite and >= 0 [s]")
        if name not in EVENTS:
            raise ParameterError(f"events[{i}]: {name!r} is not one of {list(EVENTS)}")
        out.append((t, str(name)))
    return tuple(sorted(out, key=lambda e: e[0]))


class LockstepRuntime:
    """Wires the plant, the loop, the state machines, head, coordinator, nudge manager,
    operator and logs for one trial (module docstring)."""

    def __init__(self, spec: TrialSpec) -> None:
        from teleonudge.models.params import TeleopParams
        from teleonudge.models.robot import RobotConfig

        from .head import HeadParams, fit_to_joints
        from .mujoco_plant import MujocoPlant
        from .state_machines import DEVICES, Device, DeviceInputs, DeviceStateMachine, GlobalState, LocalState, Supervisor, SupervisorConfig

        if not (math.isfinite(spec.duration) and spec.duration > 0):
            raise ParameterError(f"duration = {spec.duration} must be a positive number of seconds")
        if spec.task not in TASKS:
            raise ParameterError(f"task = {spec.task!r} is not one of {list(TASKS)}")
        self.spec = spec
        self.scripted = _check_events(spec.events)
        src = spec.config_path
        self.config = RuntimeConfig.from_config(src if src and _has(src, "runtime") else None)
        self.rng = np.random.default_rng(spec.seed)
        rngs = self.rng.spawn(4)  # perception, operator, recommender (caller's), layout
        self.scene = _scene_for(spec.task, rngs[3] if spec.layout_seed else None)
        self.task = self.scene.task
        self.pick_and_place = spec.task != "insertion"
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
        self.div_drain = _rate_divider("log_drain_interval", 1.0 / c.log_drain_interval, control_rate)
        if self.div_drain % self.div_log:
            raise ParameterError(f"log_drain_interval = {c.log_drain_interval} s must be a whole number of log periods")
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
        self.home_pose = self.start_pose  # every scene starts at its home configuration (module docstring)
        self._home_p = self.home_pose[:3, 3].copy()
        self._home_q = G.matrix_to_quat(self.home_pose[:3, :3])
        self.base = spec.initial_assist or AssistParams.base()
        self.core.set_assist(*self.base.as_vector())
        if self.pick_and_place:
            self.peg = None
            self.core.set_payload(0.0)
            self.tool_offset = 0.0  # pick / place poses are TCP poses
        else:
            self.peg = self.task.active_peg
            self.core.set_payload(self.task.peg(self.peg).mass)
            self.tool_offset = self.task.grasp_height(self.peg)  # TCP -> peg tip along the TCP z axis
        # state machines
        self.supervisor = Supervisor(SupervisorConfig.from_config())
        self.devices = {d: DeviceStateMachine(d) for d in DEVICES}
        self._device_list = [self.devices[d] for d in DEVICES]
        self._Device, self._GlobalState, self._DeviceInputs, self._LocalState = Device, GlobalState, DeviceInputs, LocalState
        self._steady = False  # the last state step found steady teleoperation (_state_step)
        self._inputs_cache: dict[tuple[Any, bool], Any] = {}
        self._mode_of = {GlobalState.handshake: MODE_HANDSHAKE, GlobalState.awaiting_engagement: MODE_HANDSHAKE,
                         GlobalState.home: MODE_HANDSHAKE, GlobalState.engaged: MODE_ENGAGED, GlobalState.pause: MODE_PAUSE}
        self._connected = (True, True, True)
        # head: its parameters only; the controller's state lives in the compiled loop
        # (core.head_state, its last command core.head_out) and advances there alone.
        # Damping from the simulated head's own joint-side inertia; bounds checked against its joints
        head = HeadParams.from_config()
        self.head_params = fit_to_joints(head, *self.plant.head_joint_model()) if self.scene.head_qadr.size else head
        # coordination and nudging
        self.logs: Any = None
        if spec.out is not None:
            from .logs import TrialLogs

            self.logs = TrialLogs(spec.out, overwrite=spec.overwrite)
        # lost parts (fell, out of reach, tipped over) are logged by name: the experimenter restores them
        self.coordinator = TaskCoordinator(self.task, CoordinatorConfig.from_config(src if src and _has(src, "coordinator") else None),
                                           layout=getattr(self.scene, "layout", None),
                                           log=self.logs.recommender if self.logs else None)
        # the loop's recorder: sensor-log rows (with fast logs) and the effort / contact accumulators
        self.fast_logs = self.logs is not None and c.fast_logs
        cap = self.div_drain // self.div_log + 2
        self.recorder = LoopRecorder(self.div_log if self.fast_logs else 0, cap, self.scene.head_qadr, self.scene.finger_qadr)
        self.core.attach_recorder(self.recorder)
        self.nudge = NudgeManager(spec.recommender, self.nudge_config, base=self.base, log=self.logs.recommender if self.logs else None)
        # operator
        self.operator = self._make_operator(spec.operator, rngs[1], TeleopParams)
        self.div_operator = _rate_divider("operator rate", 1.0 / self.operator.period, control_rate)
        # raw views for the per-tick-rate tasks (head, state, observations)
        d, m = self.plant.data, self.plant.model
        self._site_xpos = d.site_xpos[self.scene.ee_site]
        self._site_xmat = d.site_xmat[self.scene.ee_site]
        self._qpos = d.qpos
        hq = self.scene.head_qadr
        self._head_qadr = (int(hq[0]), int(hq[1])) if len(hq) == 2 else None
        self._cam_xpos = d.cam_xpos[self.plant._camera_id] if self.plant._camera_id >= 0 else None
        self._gripper_act = self.scene.gripper_act
        # head torque straight into the actuator controls (the head kernel clips them to the drive
        # limits and stops on NaN input, so MujocoPlant.set_head_torque's checks would be redundant)
        self._ctrl = d.ctrl
        ha = self.plant._head_act
        self._head_act = (int(ha[0]), int(ha[1])) if len(ha) == 2 else None
        self._grip_open = float(self.robot.gripper.max_width)
        self._m = m
        # the head controller runs inside the compiled loop (plant/head.py head_tick: the kernels
        # HeadController runs as well), at the start of every head tick
        self._head_on = self._head_qadr is not None and self._cam_xpos is not None and self._head_act is not None
        if self._head_on:
            from .head import pack_params

            self.core.attach_head(self.div_head, pack_params(self.head_params), self._head_qadr, self._head_act, self._cam_xpos,
                                  self.tool_offset)
        # bookkeeping
        self.tick = 0
        self.engaged_at: float | None = None
        self.success_at: float | None = None
        self.homed_at: float | None = None
        self.events_done = 0
        self.events: list[TaskEvent] = []  # task events since the last decision (-> Outcome)
        self.cues: frozenset[Cue] = frozenset()
        self.assist = self.base
        self.effort = 0.0  # integral of |u_op| dt [N s]
        self.effort_sq = 0.0  # integral of |u_op|^2 dt [N^2 s]
        self.max_contact = 0.0  # largest |external force| at the TCP [N]
        self.max_peg_contact = 0.0  # largest contact force on the peg (no fingers) [N]
        self.grasped: str | None = self.peg  # insertion: the peg starts in the gripper
        self.grip_closed = not self.pick_and_place
        self.placed: frozenset[str] = frozenset()
        self._last_decision: Nudge | None = None
        self._last_decision_t = 0.0
        self._last_snapshot: Any = None
        self._frames: list[np.ndarray] = []
        self._next_frame = 0.0
        self._last_target: str | None = None
        self._last_cues: frozenset[Cue] = frozenset()
        self._pending_commands: list[str] = []
        self._home_requested = False
        self._was_home = False
        self._resuming = False
        self._clutch_seen = 0
        self._event_clutch = False
        self._tool0: np.ndarray | None = None
        self._ws_radius = float(self.device_config.workspace_radius)  # [m] (_handle_margin)
        self._ws_half_height = float(self.device_config.workspace_half_height)  # [m]
        self._target_key: bytes | None = None  # the guidance target last handed to the loop (_set_target)
        self._target_set = False
        self._peg_xpos = d.xpos[self.scene.part_body[self.peg]] if self.peg is not None else None  # a view
        self.wall_time = 0.0
        self._started = False

    # -- hosting a recommender built on this trial ---------------------------------------------------
    def host(self, recommender: Recommender | None, name: str | None = None) -> None:
        """Host ``recommender`` instead of the spec's (before :meth:`run`): for a model-based
        leader that is built from this trial's follower model (:meth:`follower_model`)."""
        if self._started:
            raise ParameterError("host() must be called before the trial starts")
        self.nudge = NudgeManager(recommender, self.nudge_config, base=self.base, log=self.logs.recommender if self.logs else None)
        self.spec.recommender = recommender
        if name is not None:
            self.spec.recommender_name = name

    def follower_model(self) -> dict[str, Any]:
        """What a leader reasoning through the follower needs of this trial: the follower
        operator's internal model (``params``, ``gains``, ``observation_params``,
        ``operator_params``), the model frame (``base_position`` = p_WB: a point p in {W} is
        ``p - base_position`` in the model; the frame is translation-only here), the TCP height
        above the model's tool point (``tool_offset``), the model target above the coordinator's
        target TCP pose (``target_offset``: the insertion's phases refer to the hole mouth, the
        target pose is at full depth) and the decision period [s]."""
        op = self.operator
        if not isinstance(op, FollowerDriver):
            raise ParameterError("follower_model() needs the follower operator (operator = 'follower')")
        M = op.R_BH @ self.R_WH.T
        if not np.allclose(M, np.eye(3), atol=1e-12):
            raise ParameterError("the model frame is rotated against {W} (R_BH R_WH^T != I): a translation-only snapshot frame does not fit")
        tool0 = self.tool_point()  # the arm engages at its start pose: the mapping's tool origin
        target_offset = float(self.task.receptacle.hole_depth) - self.tool_offset if self.peg is not None else 0.0
        return {"params": op.params, "gains": op.gains, "observation_params": op.obs_model.params,
                "operator_params": op.operator_params, "base_position": tuple(float(v) for v in tool0 - op.p_BH),
                "tool_offset": float(self.tool_offset), "target_offset": target_offset,
                "decision_period": 1.0 / self.nudge_config.decision_rate_hz}

    # -- operators -------------------------------------------------------------------------------
    def _make_operator(self, which: Any, rng: np.random.Generator, TeleopParams: Any) -> Any:
        if not isinstance(which, str):
            for attr in ("period", "reset", "act"):
                if not hasattr(which, attr):
                    raise ParameterError(f"operator object needs a {attr!r} attribute")
            return which
        if which == "scripted":
            if self.pick_and_place:
                raise ParameterError(f"operator = 'scripted' drives the insertion only; task {self.spec.task!r} needs 'follower'")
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
        if self.pick_and_place:
            phases = plant_phases(phases, setup.lift_height, setup.transport_height)
        grid = [self.base.replace(guidance_scale=g, workspace_scale=w) for g in setup.guidance_grid for w in setup.workspace_grid]
        gains = derive_gains(params, phases, grid)
        return FollowerDriver(params, phases, gains, OperatorParams.from_config() if _packaged("follower/operator") else OperatorParams(),
                              rng, ObservationParams.from_config(),
                              clutch=setup.clutch if self.spec.task in setup.clutch_tasks else None, handle_mass=dc.mass)

    # -- observations ------------------------------------------------------------------------------
    def tool_point(self) -> np.ndarray:
        """The tool point in {W}: the held peg's tip (insertion) or the TCP."""
        p0, p1, p2 = self._site_xpos.tolist()  # plain floats: the same double arithmetic, less overhead
        R = self._site_xmat.tolist()
        o = self.tool_offset
        return np.array([p0 + o * R[2], p1 + o * R[5], p2 + o * R[8]])

    def _tool_origin(self) -> np.ndarray:
        """Tool point at the mapping's robot origin (recomputed after a clutch re-anchoring)."""
        n = int(self.core.counters[6])
        if self._tool0 is None or n != self._clutch_seen:
            mp = self.core.mapping
            T0 = G.transform(G.quat_to_matrix(mp[10:14]), mp[7:10])
            self._tool0 = T0[:3, 3] + self.tool_offset * T0[:3, 2]
            self._clutch_seen = n
        return self._tool0

    def operator_observation(self) -> OperatorObservation:
        st = self.coordinator.state
        target = self.spec.target_override
        if target is None:
            target = st.target_tool
        targets = None
        if self.pick_and_place and st.pick_tool is not None:
            targets = {"pick": st.pick_tool, "place": st.place_tool}
        # the vectors in one compiled call (~10 us less than six numpy copies per 100 Hz
        # observation): one new array per observation, the views below are its own
        c = self.core
        vec = observation_vectors(c.handle, c.mapping, c.fb_delayed, self._site_xpos, self._site_xmat, self.tool_offset)
        return OperatorObservation._make((
            self.tick * self.dt, vec[0:3], vec[3:6], vec[6:9], vec[9:12], vec[12:15], self._tool_origin(),
            None if target is None else np.asarray(target, dtype=float), vec[15:21], self.R_WH, self.assist, self.cues,
            targets, st.target if self.pick_and_place else self.peg, self.grasped is not None, self._handle_margin(),
            bool(self.pick_and_place and st.held_at_place)))

    def _handle_margin(self) -> float:
        """1 at the device centre, 0 at its workspace limit (radius or height)."""
        h0, h1, h2 = self.core.handle[0:3].tolist()
        return min(1.0 - math.hypot(h0, h1) / self._ws_radius, 1.0 - abs(h2) / self._ws_half_height)

    @property
    def time(self) -> float:
        return self.tick * self.dt

    # -- state machines ------------------------------------------------------------------------------
    def _at_origin_avatar(self) -> bool:
        """TCP within the tolerances of the start (= home) pose and at rest."""
        p, v, h = self._site_xpos, self.core.ee, self._home_p
        tol, vtol = self.config.origin_position_tolerance, self.config.origin_speed_tolerance
        dx, dy, dz = p[0] - h[0], p[1] - h[1], p[2] - h[2]
        return dx * dx + dy * dy + dz * dz < tol * tol and v[7] * v[7] + v[8] * v[8] + v[9] * v[9] < vtol * vtol

    def _at_origin_haptic(self) -> bool:
        h = self.core.handle
        tol, vtol = self.config.origin_position_tolerance, self.config.origin_speed_tolerance
        return (h[0] * h[0] + h[1] * h[1] + h[2] * h[2] < tol * tol
                and h[D_V] * h[D_V] + h[D_V + 1] * h[D_V + 1] + h[D_V + 2] * h[D_V + 2] < vtol * vtol)

    def _inputs(self, requested: Any, at_pose: bool) -> Any:
        """DeviceInputs (frozen) for a requested state and "at origin/home" flag, reused."""
        key = (requested, at_pose)
        inp = self._inputs_cache.get(key)
        if inp is None:
            inp = self._inputs_cache[key] = self._DeviceInputs(requested=requested, at_origin=at_pose, at_home=at_pose)
        return inp

    def _due_events(self) -> None:
        t = self.time + 1e-12
        while self.events_done < len(self.scripted) and self.scripted[self.events_done][0] <= t:
            name = self.scripted[self.events_done][1]
            self.events_done += 1
            if name in ("clutch_on", "clutch_off"):
                self._event_clutch = name == "clutch_on"
                self.core.set_clutch(self._event_clutch)
                if self.logs:
                    self.logs.recommender.note(self.time, f"clutch {'pressed' if name == 'clutch_on' else 'released'}")
            else:
                self._pending_commands.append(name)

    def _steady_now(self) -> bool:
        """Steady teleoperation: supervisor and every device engaged, all connected, no command,
        no scripted event, task not finished. Then device_transition is NO_CHANGE (engaged
        requested while engaged; the pose flags are not consulted) and supervisor_transition
        stays (engaged, all engaged, no command): a state step would change and record nothing."""
        return (self._steady and not self._pending_commands and self.events_done >= len(self.scripted)
                and not self._finished())

    def _state_step(self) -> None:
        GS = self._GlobalState
        if self._steady_now():
            return
        t = self.time
        if self.events_done < len(self.scripted):
            self._due_events()
        g = self.supervisor.state
        op, av, ha = self._device_list
        op.update(self._inputs(g, True), t)
        av.update(self._inputs(g, self._at_origin_avatar()), t)
        ha.update(self._inputs(g, self._at_origin_haptic()), t)
        finished = self._finished()
        cmd = None
        if self._pending_commands:
            cmd = self._pending_commands.pop(0)
        elif g is GS.offline:
            cmd = "start"
        elif g is GS.idle:
            cmd = "standby"
        elif g is GS.standby and not finished:
            cmd = "handshake"
        elif g is GS.awaiting_engagement and not finished:
            cmd = "engage"
        elif finished and g is GS.engaged:
            cmd = "home" if self.config.home_after_trial else "standby"
            self._home_requested = cmd == "home"
        new = self.supervisor.update((op.state, av.state, ha.state), self._connected, cmd, t)
        if self._was_home and new is GS.awaiting_engagement and self.homed_at is None and self._home_requested:
            self.homed_at = t
        self._was_home = new is GS.home
        if self.logs:
            rec = self.logs.recommender
            for r in self.supervisor.pop_records():
                rec.transition(r)
            for m in self._device_list:
                for r in m.pop_records():
                    rec.transition(r)
        self.recorder.set_codes(new.code, av.state.code, ha.state.code)
        if new is GS.engaged and g is GS.pause:
            self._resuming = True
        mode = self._mode_of.get(new, MODE_HOLD)
        if mode == MODE_ENGAGED and not (av.state.value == "engaged" and ha.state.value == "engaged"):
            # operator authority only once the avatar and the haptic device have engaged locally;
            # until then everything holds where it is
            mode = MODE_HOLD
        prev_mode = self.core.mode
        if mode == MODE_ENGAGED and prev_mode != MODE_ENGAGED:
            self._engage(resume=self._resuming)
            self._resuming = False
        if mode == MODE_HANDSHAKE:
            self.core.set_command(self._home_p, self._home_q)
        if mode != prev_mode:
            self.core.set_mode(mode)
        if mode != MODE_ENGAGED:
            self.core.op[:] = 0.0
        LS = self._LocalState
        self._steady = (cmd is None and g is GS.engaged and new is GS.engaged and mode == MODE_ENGAGED and self._connected == (True, True, True)
                        and op.state is LS.engaged and av.state is LS.engaged and ha.state is LS.engaged)

    def _engage(self, resume: bool = False) -> None:
        """Operator authority: anchor the mapping at the current handle pose and reference;
        at the first engagement also tare the wrench estimate (the held object's weight)."""
        self.core.anchor()
        self._tool0 = None
        if not resume:
            self.core.tare_wrench()
            if self.engaged_at is None:
                self.engaged_at = self.time
        self.operator.reset(self.operator_observation())
        if self.logs:
            self.logs.recommender.note(self.time, "resumed: mapping re-anchored" if resume else "engaged: mapping anchored, wrench estimate tared")

    def _finished(self, t: float | None = None) -> bool:
        """The task succeeded ``success_hold`` before ``t`` [s] (default: now)."""
        return self.success_at is not None and (self.time if t is None else t) >= self.success_at + self.config.success_hold

    def _may_end(self) -> bool:
        """Whether :meth:`_end_reason` can give a reason at any tick with the Python-side state
        as it is now (else it is None for every tick until that state changes, which happens
        only in the loop's Python tasks): a necessary condition of each of its cases."""
        return (self.success_at is not None or self.spec.target_override is not None
                or bool(self.pick_and_place and self.coordinator.state.end_reason))

    def _end_reason(self, tick: int) -> str | None:
        """Why the trial ends at ``tick`` (the Python-side state as it is now), or None."""
        if self._finished(tick * self.dt) and (not self.config.home_after_trial or self.homed_at is not None
                                               or (self._home_requested and self.supervisor.state is self._GlobalState.standby)):
            return "success"
        if getattr(self.operator, "done", False) and self.spec.target_override is not None:
            return "operator done"
        if self.pick_and_place and self.coordinator.state.end_reason and self.success_at is None:
            return self.coordinator.state.end_reason  # every remaining part lost (or blocked by a lost one)
        return None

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

    def _grasp_update(self) -> None:
        """Pick-and-place: the gripper command and the grasp state (both fingers on a part)."""
        want = bool(getattr(self.operator, "grip_closed", self.grip_closed))
        if want != self.grip_closed:
            self.grip_closed = want
            self.plant.set_gripper(0.0 if want else self._grip_open)
            if self.logs:
                self.logs.recommender.note(self.time, "gripper closed" if want else "gripper opened")
        held = None
        if self.grip_closed:
            for name in self.scene.parts:
                if name not in self.placed and self.plant.fingers_on(name) == 2:
                    held = name
                    break
        if held != self.grasped:
            self.grasped = held
            self.core.set_payload(0.0 if held is None else self._part_mass(held))
            self.events.append(TaskEvent.grasp if held else TaskEvent.release)

    def _part_mass(self, name: str) -> float:
        return float(self._m.body_subtreemass[self.scene.part_body[name]])

    def _coordinate(self) -> None:
        t = self.time
        self.plant.update_perception()
        tip = self.tool_point()
        v = self.core.ee[7:10]
        placed: tuple[str, ...] = ()
        poses = self.plant.object_poses()
        peg_force = 0.0
        if self.pick_and_place:
            self._grasp_update()
        else:  # both contact queries in one pass (nothing steps the physics before the force is used below)
            fingers, peg_force = self.plant.part_contacts(self.peg)
            self.grasped = self.peg if fingers == 2 else None
            depth, lateral = self.coordinator.insertion_depth(self._peg_xpos, self.peg)  # the peg's frame (Scene.part_pose)
            if self.success_at is None and depth >= self.coordinator.config.insertion_depth and lateral <= self.coordinator.config.insertion_lateral:
                self.success_at = t
                self.events += [TaskEvent.insertion_complete, TaskEvent.success]
                placed = (self.peg,)
                if self.logs:
                    self.logs.recommender.success(t, True, task=self.spec.task, part=self.peg, depth=depth, lateral=lateral)
        st = self.coordinator.update(t, tip, v, poses, self.grasped, placed)
        if self.pick_and_place:
            if st.placed != self.placed:
                for name in sorted(st.placed - self.placed):
                    self.events.append(TaskEvent.place)
                    if self.logs:
                        self.logs.recommender.note(t, f"placed {name}", part=name)
                self.placed = st.placed
            if self.success_at is None and self.placed >= frozenset(self.scene.parts):
                self.success_at = t
                self.events.append(TaskEvent.success)
                if self.logs:
                    self.logs.recommender.success(t, True, task=self.spec.task, placed=sorted(self.placed))
        self.recorder.set_grasped(st.grasped is not None)
        if self.spec.target_override is None:
            self._set_target(st.target_pose)
        else:  # a fixed tool-point target: the TCP goes there with the start orientation
            R0 = self.start_pose[:3, :3]
            tcp = np.asarray(self.spec.target_override, dtype=float) - self.tool_offset * R0[:, 2]
            self._set_target(np.concatenate([tcp, G.matrix_to_quat(R0)]))
        dist = self.nudge.distribute(t, self.supervisor.state.value, self.spec.task)
        if dist.assist is not self.assist and dist.assist != self.assist:
            self.assist = dist.assist
            self.core.set_assist(*self.assist.as_vector())
        self.cues = dist.cues
        w0, w1, w2 = self.core.wext[0:3].tolist()
        f = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        if self.peg is not None:
            self.max_peg_contact = max(self.max_peg_contact, peg_force)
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
                rec.detection(t, poses)

    def _set_target(self, pose7: np.ndarray | None) -> None:
        """The guidance target to the loop, when it differs (bit for bit) from the one it has:
        the loop's target is written by TeleopCore.set_target only."""
        key = None if pose7 is None else np.asarray(pose7, dtype=float).tobytes()
        if key != self._target_key or (key is None and not self._target_set):
            self.core.set_target(pose7)
            self._target_key, self._target_set = key, True

    def _snapshot(self) -> Any:
        h = self.core.handle
        tw = np.concatenate([h[D_V:D_V + 3], h[D_W:D_W + 3]])
        margin = self._handle_margin()
        return self.coordinator.snapshot(
            self.time, phase=self._phase(), ee_pose=self.plant.ee_pose(), ee_twist=self.core.ee[7:13].copy(),
            handle_position=h[D_P:D_P + 3].copy(), handle_twist=tw, handle_wrench=self.core.op.copy(),
            handle_margin=margin, contact_wrench=self.core.wext.copy(), object_poses=self.plant.object_poses(),
            active=tuple(self.nudge.active), assist=self.assist, global_state=self.supervisor.state.value)

    def _data_age(self) -> float:
        tr, t = self.plant.tracker, self.time
        ages = [tr.age(k, t) for k in tr.known]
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

    def _operator_step(self) -> None:
        op = self.operator
        u = op.act(self.operator_observation())
        self.core.set_operator_wrench(u)
        pressed = self._event_clutch or bool(getattr(op, "clutch_pressed", False))
        if pressed != (self.core.ctl[1] > 0.5):
            self.core.set_clutch(pressed)

    # -- head and logs ---------------------------------------------------------------------------------
    def _log_rows(self) -> None:
        """The sensor-log rows of this tick from Python (the reference path; the compiled loop
        captures the same rows when ``fast_logs`` is on)."""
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
        if self._head_on and self.core.head_state[HS_DONE_TICK] >= 0.0:  # the loop's head command in force
            hc = self.core.head_out
            head = [gs, self.devices[D.avatar].state.code, *self.plant.head_joint_positions(), *hc[0:10].tolist(),
                    *hc[10:12].tolist(), int(hc[12])]
            self.logs.head.write_values(t, head)
        h = c.handle
        hap = [gs, self.devices[D.haptic].state.code, *h[D_P:D_P + 3], *h[D_Q:D_Q + 4], *h[D_V:D_V + 3], *h[D_W:D_W + 3],
               *c.hap[R_TOTAL], *c.hap[R_COUPLING], *c.hap[R_CONTACT], *c.hap[R_GUIDANCE], *c.hap[R_INSERTION], 0.0,
               1 if c.ctl[1] > 0.5 else 0, *self.assist.as_vector()]
        self.logs.haptic.write_values(t, hap)

    def _drain_logs(self) -> None:
        """Hand the rows the loop captured to the writers (one formatted block per log)."""
        rec = self.recorder
        if not self.fast_logs or rec.rows == 0:
            return
        if rec.lost:
            raise RuntimeError(f"sensor-log buffer overflow: {rec.lost} rows lost (drain interval vs capacity)")
        arm, hap, head = rec.take()
        dt = self.dt
        t = arm[:, 0] * dt  # the same float products as tick * dt
        self.logs.arm.write_rows(t, arm[:, 1:])
        self.logs.haptic.write_rows(t, hap[:, 1:])
        ok = head[:, 0] >= 0.0
        if ok.any():
            self.logs.head.write_rows(head[ok, 0] * dt, head[ok, 1:])

    def _video_frame(self) -> None:
        if self.time + 1e-12 >= self._next_frame:
            self._frames.append(self.plant.render_head_camera(self.config.video_width, self.config.video_height))
            self._next_frame += 1.0 / self.config.video_fps

    # -- the loop ------------------------------------------------------------------------------------------
    def begin(self) -> None:
        """Write the trial's start mark (called by :meth:`run`)."""
        spec = self.spec
        if self.logs:
            self.logs.recommender.trial(0.0, "start", task=spec.task, recommender=spec.recommender_name,
                                        operator=spec.operator if isinstance(spec.operator, str) else type(spec.operator).__name__,
                                        seed=spec.seed, duration=spec.duration)
        self._started = True

    def advance(self, until_tick: int) -> str | None:
        """Run the schedule up to tick ``until_tick`` (or the end of the trial); returns the
        end reason if the trial ended, else None."""
        spec = self.spec
        fast = self.fast_logs
        slow_logs = self.logs is not None and not fast
        divs = [self.div_state, self.div_coord, self.div_decide, self.div_operator]  # the head runs in the loop
        if slow_logs or spec.video:
            divs.append(self.div_log)
        if fast:
            divs.append(self.div_drain)
        step = 0
        for dv in divs:
            step = math.gcd(step, dv)
        # the end of the trial is checked every `check` ticks (also at the head's ticks, which
        # run inside the loop): nothing the end condition reads changes inside the loop, so the
        # boundaries within a chunk are checked before it runs and the chunk stops at the first
        # that ends the trial
        check = math.gcd(step, self.div_head) if self._head_on else step
        div_state, div_coord, div_decide, div_op = self.div_state, self.div_coord, self.div_decide, self.div_operator
        div_log, div_drain = self.div_log, self.div_drain
        core = self.core
        stop_when_done = spec.stop_when_done
        ctl = core.ctl  # the loop's mode, ctl[C_MODE], is written by TeleopCore.set_mode only (whole numbers)
        while self.tick < until_tick:
            k = self.tick
            if k % div_state == 0 and not self._steady_now():  # (the state step's own first test)
                self._state_step()
            if k % div_coord == 0:
                self._coordinate()
            if k % div_decide == 0:
                self._decide()
            if k % div_op == 0 and ctl[C_MODE] == MODE_ENGAGED:
                self._operator_step()
            if fast and k % div_drain == 0:
                self._drain_logs()
            if (slow_logs or spec.video) and k % div_log == 0:
                if slow_logs:
                    core.head_step()  # this tick's head command first, as the loop would (once per tick)
                    self._log_rows()
                if spec.video:
                    self._video_frame()
            end = min(k + step - (k % step), until_tick)
            may_end = stop_when_done and self._may_end()
            if may_end and check < step:
                b = k + check - (k % check)
                while b < end:
                    if self._end_reason(b) is not None:
                        end = b
                        break
                    b += check
            core.advance(end - k)
            self.tick = end
            if may_end:
                reason = self._end_reason(end)
                if reason is not None:
                    return reason
        return None

    def run(self) -> dict[str, Any]:
        n_total = int(round(self.spec.duration / self.dt))
        self.begin()
        wall0 = _time.perf_counter()
        reason = self.advance(n_total) or "duration"
        self.wall_time = _time.perf_counter() - wall0
        return self._finish(reason)

    def _finish(self, reason: str) -> dict[str, Any]:
        t = self.time
        self._drain_logs()
        acc = self.recorder.acc
        self.effort, self.effort_sq, self.max_contact = float(acc[A_EFFORT]), float(acc[A_EFFORT_SQ]), float(acc[A_MAX_CONTACT])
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
            "homed_at": self.homed_at,
            "placed": sorted(self.placed) if self.pick_and_place else ([self.peg] if success else []),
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
            "clutch_events": int(cnt[6]),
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
