"""The central controller process (thesis 3.1.3, 3.5, 4.4): supervisor, task coordinator,
nudge manager, perception and the global state broadcast.

Threads (all share one lock; each takes the log time inside it, so the JSONL log is ordered):

- **supervisor** (``f_exec`` = 100 Hz, 3.5.1): local states from the devices'
  ``device_status`` envelopes, connectivity from the endpoint's watchdogs (the c_t of
  eq. 3.8), the operator command of the tick (de-duplicated by ``command_id``) ->
  :class:`~teleonudge.plant.state_machines.Supervisor` -> ``central_state`` to every device.
  Console commands that are not the supervisor's: ``clutch`` (relayed to the haptic device)
  and ``nudge`` (manual cues for ``central.manual_nudge_duration``, logged as a decision of
  source ``operator``).
- **distribution** (``f_dist`` = 10 Hz, 3.5.2): perception (a local module, called
  directly), the :class:`~teleonudge.plant.coordinator.TaskCoordinator`, success detection,
  :meth:`~teleonudge.plant.nudge.NudgeManager.distribute`, and the outgoing ``assist_params``,
  ``cues``, ``task_target``, ``task_status``.
- **decision** (``f_nudge``, 1-5 Hz): the :class:`~teleonudge.models.vocabulary.TaskSnapshot`
  and :meth:`~teleonudge.plant.nudge.NudgeManager.decide` for the hosted recommender (any
  object of the protocol; the CLI builds it with ``teleonudge.studies.recommenders``).

**Trials.** A trial starts when the system first becomes ``engaged`` after the previous one
ended; its clock runs while engaged (a dropout pauses it, a new engagement resumes it). It is
done after ``central.trial_duration`` seconds, or ``central.success_hold`` after success
(``central.end_on_success``); ``task_status.trial_done`` tells the console, which homes the
avatar. Logs: ``recommender.jsonl`` (the lockstep runtime's records: trial marks, inputs,
decisions, parameters, cues, targets, fallbacks, transitions of the supervisor and — as the
devices report them — of the devices, success) and ``summary.json``.

**Perception** (3.4): :class:`SimulatedLivePerception` — the stand-in detector and tracker of
:mod:`~teleonudge.plant.perception` on the poses the central controller can know: the fixed
receptacle, and the held peg carried by the reported TCP pose while the avatar reports it
grasped; :class:`AprilTagLivePerception` — camera images through
:class:`~teleonudge.plant.apriltag.AprilTagPerception` (hardware).
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from teleonudge.models import geometry as G
from teleonudge.models.vocabulary import AssistParams, Cue, Nudge, Outcome, TaskEvent

from .comms import DeviceType, Message
from .live import LiveConfig, LogClock, PeriodicLoop, freeze_startup_heap, make_endpoint, pin_numeric_threads
from .state_machines import DEVICES, Command, Device, GlobalState, LocalState, Supervisor, SupervisorConfig, TransitionRecord

__all__ = ["LivePerception", "SimulatedLivePerception", "AprilTagLivePerception", "CameraSource", "CentralController"]


class LivePerception(Protocol):
    """The central controller's perception module (called directly, 3.5)."""

    def update(self, t: float, ee_pose: np.ndarray | None, grasped: bool) -> None: ...

    def object_poses(self, t: float) -> dict[str, np.ndarray]: ...

    def data_age(self, t: float) -> float: ...


def held_peg_transform(task: Any) -> np.ndarray:
    """T_tcp_peg of the insertion task's active peg in the gripper (as the scene builds it)."""
    peg = task.active_peg
    T_tcp = task.start_tcp_pose(peg)
    T_peg = G.transform(G.rpy_to_matrix([0.0, 0.0, task.receptacle.yaw]), T_tcp[:3, 3] - [0.0, 0.0, task.grasp_height(peg)])
    return G.transform_inverse(T_tcp) @ T_peg


class SimulatedLivePerception:
    """The simulated detector + tracker (noise, drop-outs, field of view, low-pass, freshness)
    on the receptacle (fixed, from the task model) and the active peg (carried by the reported
    TCP pose with its grasp transform while grasped; not seen otherwise). Thread-safe."""

    def __init__(self, task: Any, rng: np.random.Generator) -> None:
        from teleonudge.models.robot import RobotConfig

        from .perception import default_perception

        self.task = task
        self.detector, self.tracker = default_perception(RobotConfig.default(), rng)
        self.peg = task.active_peg
        self.T_tcp_peg = held_peg_transform(task)
        self._fixed = {"receptacle": task.receptacle.T_W_receptacle}
        self.rate_hz = float(RobotConfig.default().perception_camera.frame_rate)
        self._lock = threading.Lock()

    def update(self, t: float, ee_pose: np.ndarray | None, grasped: bool) -> None:
        with self._lock:
            if not self.detector.frame_due(t):
                return
            poses = dict(self._fixed)
            if ee_pose is not None and grasped:
                poses[self.peg] = ee_pose @ self.T_tcp_peg
            self.tracker.update(self.detector.detect(poses, t), t)

    def object_poses(self, t: float) -> dict[str, np.ndarray]:
        with self._lock:
            return self.tracker.fresh_poses(t)

    def data_age(self, t: float) -> float:
        with self._lock:
            ages = [self.tracker.get(k).age(t) for k in self.tracker.known]
        return min(ages) if ages else math.inf


class CameraSource(Protocol):
    """A camera for the AprilTag pipeline: ``grab()`` -> (RGB or grey image, capture time [s]
    on the log clock) or None when no new frame is ready."""

    def grab(self) -> tuple[np.ndarray, float] | None: ...


class AprilTagLivePerception:
    """Camera images -> :class:`~teleonudge.plant.apriltag.AprilTagPerception` (tags, camera
    calibration from the reference tags, the same tracker) — the hardware perception. A camera
    with ``place_held(T_W_peg)`` (:class:`RenderedTagCamera`) is told where the held peg is
    before each frame. Thread-safe: images are processed outside the lock."""

    def __init__(self, camera: CameraSource, perception: Any, task: Any = None, rate_hz: float = 15.0) -> None:
        self.camera = camera
        self.perception = perception
        self.frames = 0
        self.rate_hz = float(rate_hz)
        self.T_tcp_peg = held_peg_transform(task) if task is not None else None
        self._lock = threading.Lock()
        self.results: list[Any] = []

    def update(self, t: float, ee_pose: np.ndarray | None, grasped: bool) -> None:
        place = getattr(self.camera, "place_held", None)
        if place is not None and ee_pose is not None and grasped and self.T_tcp_peg is not None:
            place(ee_pose @ self.T_tcp_peg)
        got = self.camera.grab()
        if got is None:
            return
        image, stamp = got
        with self._lock:  # readers (distribution, decision) take their poses outside the central lock
            self.results.append(self.perception.update(image, stamp))
            del self.results[:-5]
            self.frames += 1

    def object_poses(self, t: float) -> dict[str, np.ndarray]:
        with self._lock:
            return self.perception.tracker.fresh_poses(t)

    def data_age(self, t: float) -> float:
        with self._lock:
            tr = self.perception.tracker
            ages = [tr.get(k).age(t) for k in tr.known]
        return min(ages) if ages else math.inf


class RenderedTagCamera:
    """A simulated camera for the AprilTag pipeline: a kinematic (never stepped) replica of the
    insertion scene with tag cards (:meth:`~teleonudge.plant.apriltag.AprilTagConfig.decals`),
    the held peg placed where the avatar reports it, rendered offscreen from the perception
    camera at ``frame_rate`` (log clock). For the live plant without a real camera; a camera
    driver implements :class:`CameraSource` the same way."""

    def __init__(self, task: Any, config: Any, clock: LogClock, width: int = 640, height: int = 360,
                 frame_rate: float | None = None) -> None:
        import mujoco

        from . import scenes
        from .apriltag import PerceptionRenderer

        from .apriltag import CameraIntrinsics

        self._mj = mujoco
        self.scene = scenes.build_insertion_scene(task, with_robot=False, tags=config.decals())
        # the OpenGL context belongs to the thread that makes it: the renderer is created by the
        # first grab(), in the thread that renders (the central's perception thread)
        self._size = (width, height)
        self._renderer_cls = PerceptionRenderer
        self.renderer: Any = None
        self.intrinsics = CameraIntrinsics.from_camera(self.scene.robot.perception_camera, width, height)
        m = self.scene.model
        j = int(m.body(task.active_peg).jntadr[0])
        self._qadr = int(m.jnt_qposadr[j])
        rate = frame_rate if frame_rate is not None else self.scene.robot.perception_camera.frame_rate
        self.period = 1.0 / float(rate)
        self.clock = clock
        self._next = -math.inf
        self._lock = threading.Lock()
        mujoco.mj_forward(m, self.scene.data)

    def place_held(self, T_W_peg: np.ndarray) -> None:
        with self._lock:
            q = self.scene.data.qpos
            q[self._qadr:self._qadr + 3] = T_W_peg[:3, 3]
            q[self._qadr + 3:self._qadr + 7] = G.matrix_to_quat(T_W_peg[:3, :3])

    def grab(self) -> tuple[np.ndarray, float] | None:
        t = self.clock.t()
        if t < self._next:
            return None
        self._next = t + self.period
        with self._lock:
            if self.renderer is None:
                self.renderer = self._renderer_cls(self.scene, *self._size)
                self._owner = threading.get_ident()
            self._mj.mj_kinematics(self.scene.model, self.scene.data)
            image = self.renderer.render()
        return image, t

    def close(self) -> None:
        """Release the renderer; its GL context can only be released by the thread that made
        it (from any other thread it is left to the process exit)."""
        if self.renderer is not None and getattr(self, "_owner", None) == threading.get_ident():
            self.renderer.close()
        self.renderer = None


def make_perception(kind: str, task: Any, clock: LogClock, seed: int) -> Any:
    """The central controller's perception module: ``simulated`` (stand-in detector) or
    ``apriltag`` (the AprilTag pipeline on a :class:`RenderedTagCamera`; needs the hardware
    extra and an offscreen GL, MUJOCO_GL=egl or osmesa)."""
    if kind == "simulated":
        return SimulatedLivePerception(task, np.random.default_rng([seed, 11]))
    from .apriltag import AprilTagConfig, AprilTagDetector, AprilTagPerception

    config = AprilTagConfig.load()
    camera = RenderedTagCamera(task, config, clock)
    perception = AprilTagPerception(config, camera.intrinsics, detector=AprilTagDetector(config, camera.intrinsics))
    return AprilTagLivePerception(camera, perception, task, rate_hz=1.0 / camera.period)


_DEVICE_ENDPOINT = {Device.operator: "operator", Device.avatar: "avatar", Device.haptic: "haptic"}


def _ordered_log(path: Path, overwrite: bool) -> Any:
    """The recommender log shared by the central threads: every record under one lock, its
    time raised to the previous record's if a thread computed it earlier but wrote it later
    (``clamped`` counts them; the difference is below one tick of the writing thread)."""
    from .logs import RecommenderLogWriter

    class OrderedRecommenderLog(RecommenderLogWriter):
        def __init__(self) -> None:
            super().__init__(path, overwrite=overwrite)
            self._lock = threading.Lock()
            self._last_t = -math.inf
            self.clamped = 0

        def record(self, kind: str, t: float, /, **fields: Any) -> None:
            with self._lock:
                t = float(t)
                if t < self._last_t:
                    self.clamped += 1
                    t = self._last_t
                self._last_t = t
                super().record(kind, t, **fields)

        def close(self) -> None:
            with self._lock:
                super().close()

    return OrderedRecommenderLog()


class CentralController:
    """The central process (module docstring). ``recommender``: any Recommender or None."""

    def __init__(self, config: LiveConfig, *, out: str | Path | None, clock: LogClock, recommender: Any = None,
                 recommender_name: str = "none", key: bytes | None = None, endpoint: Any = None,
                 perception: LivePerception | None = None, overwrite: bool = False) -> None:
        from teleonudge.models.tasks import InsertionTask

        from .coordinator import CoordinatorConfig, TaskCoordinator
        from .nudge import NudgeConfig, NudgeManager
        from .runtime import RuntimeConfig

        self.config = config
        self.settings = config.central
        self.clock = clock
        self.out = None if out is None else Path(out)
        self.endpoint = endpoint if endpoint is not None else make_endpoint(config, "central", key=key)
        # self.lock: coordinator, nudge manager, task state (distribution, decision threads);
        # the supervisor thread never waits for it (a recommender holding it must not be able
        # to delay the global state broadcast): it has _sup_lock for commands and the relay
        self.lock = threading.RLock()
        self._sup_lock = threading.Lock()
        self._final_observe: tuple[float, bool] | None = None
        self.stop_event = threading.Event()
        self._shutdown = threading.Event()
        import dataclasses

        # device reports cross two 100 Hz state threads and the network: the lockstep settle
        # time (one tick) is too short live (central.settle_time)
        self.sup_config = dataclasses.replace(SupervisorConfig.from_config(), settle_time=self.settings.settle_time)
        self.supervisor = Supervisor(self.sup_config)
        self.task = InsertionTask.from_config()
        self.rt = RuntimeConfig.from_config()
        self.coordinator = TaskCoordinator(self.task, CoordinatorConfig.from_config())
        self.nudge_config = NudgeConfig.from_config()
        self.base = AssistParams.base()
        self.log: Any = None
        if self.out is not None:
            self.out.mkdir(parents=True, exist_ok=True)
            self.log = _ordered_log(self.out / "recommender.jsonl", overwrite)
        self.nudge = NudgeManager(recommender, self.nudge_config, base=self.base, log=self.log)
        self.recommender_name = recommender_name
        self.perception = perception if perception is not None else make_perception(
            self.settings.perception, self.task, clock, self.settings.seed)
        self.peg = self.task.active_peg
        self.tool_offset = float(self.task.grasp_height(self.peg))
        # supervisor inputs
        self._last_command_id: int | None = None
        self._reported: dict[Device, LocalState] = {d: LocalState.offline for d in DEVICES}
        self._relay_clutch = False
        self._relay_id = 0
        self._manual: list[Nudge] = []
        # task state
        self.trial_index = 0
        self.trial_active = False
        self.trial_done = False
        self.trial_time = 0.0
        self._engaged_since: float | None = None
        self.success_at: float | None = None
        self.success_trial_time: float | None = None
        self.events: list[TaskEvent] = []
        self.assist = self.base
        self.cues: frozenset[Cue] = frozenset()
        self.max_contact = 0.0
        self._last_decision: Nudge | None = None
        self._last_decision_t = 0.0
        self._last_target: str | None = None
        self._last_cues: frozenset[Cue] = frozenset()
        self._status: dict[str, Any] = {}
        self._coord_ticks = 0
        self.trials: list[dict[str, Any]] = []
        self.threads: list[PeriodicLoop] = []

    # -- helpers -----------------------------------------------------------------------------------
    def _t(self) -> float:
        return self.clock.t()

    def _latest(self, peer: str, msg_type: str) -> Any:
        return self.endpoint.latest(peer, msg_type)

    def _avatar(self) -> tuple[np.ndarray | None, np.ndarray, np.ndarray, bool]:
        r = self._latest("avatar", "avatar_state")
        if r is None or not self.endpoint.peer_alive("avatar"):
            return None, np.zeros(6), np.zeros(6), False
        pl = r.payload
        T = G.transform(G.quat_to_matrix(np.array(pl["ee_orientation"])), np.array(pl["ee_position"]))
        return T, np.array(pl["ee_twist"]), np.array(pl["contact_wrench"]), bool(pl["grasped"])

    def tool_point(self, T: np.ndarray) -> np.ndarray:
        return T[:3, 3] + self.tool_offset * T[:3, 2]

    # -- supervisor thread --------------------------------------------------------------------------------
    def supervisor_tick(self, now: float, due: int) -> None:
        ep = self.endpoint
        connected = ep.connected()
        local = []
        for d in DEVICES:
            r = ep.latest(_DEVICE_ENDPOINT[d], "device_status")
            local.append(r.device_state if r is not None else LocalState.offline)
        cmd = self._take_command()
        with self._sup_lock:
            t = self._t()
            for d, s in zip(DEVICES, local):
                if s is not self._reported[d] and connected[_DEVICE_ENDPOINT[d]]:
                    self._log_transition(TransitionRecord(t, d.value, self._reported[d].value, s.value, "reported by the device"))
                    self._reported[d] = s
            prev = self.supervisor.state
            state = self.supervisor.update(tuple(local), tuple(connected[_DEVICE_ENDPOINT[d]] for d in DEVICES), cmd, t)
            for rec in self.supervisor.pop_records():
                self._log_transition(rec)
            self._trial_clock(prev, state, t)
        self._broadcast(state)

    def _take_command(self) -> Command | None:
        r = self._latest("operator", "operator_command")
        if r is None or not self.endpoint.peer_alive("operator"):
            return None
        cid = int(r.payload["command_id"])
        if cid == self._last_command_id:
            return None
        first = self._last_command_id is None
        self._last_command_id = cid
        name = r.payload["command"]
        if first and r.seq > 50 and name != "stop":
            # joining a console that has been running: its current command is old news (stop excepted)
            return None
        if name == "none":
            return None
        if name == "clutch":
            with self._sup_lock:
                self._relay_clutch = not self._relay_clutch
                self._relay_id = cid
                self._note("console clutch", clutch=self._relay_clutch)
            return None
        if name == "nudge":
            cues = frozenset(Cue(c) for c in r.payload["cues"])
            with self._sup_lock:
                t = self._t()
                n = Nudge(assist=None, cues=cues, start_time=t, duration=self.settings.manual_nudge_duration, source="operator")
                self._manual.append(n)
                if self.log is not None:
                    self.log.decision(t, n, manual=True)
            return None
        return Command(name)

    def _broadcast(self, state: GlobalState) -> None:
        tgt = self.coordinator.state.target
        part = self.task.parts.index(tgt) if tgt in self.task.parts else -1
        payload = {"trial_index": int(self.trial_index), "task": self.settings.task, "target_part": int(part),
                   "recording": self.log is not None}
        self.endpoint.publish(Message("central_state", DeviceType.central, LocalState(state.value), time.time(), payload))

    def _trial_clock(self, prev: GlobalState, state: GlobalState, t: float) -> None:
        engaged = state is GlobalState.engaged
        if engaged and self._engaged_since is None:
            if not self.trial_active:
                self._start_trial(t)
            self._engaged_since = t
        elif not engaged and self._engaged_since is not None:
            self.trial_time += t - self._engaged_since
            self._engaged_since = None
            if self.trial_active and not self.trial_done:
                self._note("trial clock paused", state=state.value, trial_time=self.trial_time)
        if self.trial_active and not self.trial_done:
            tt = self.current_trial_time(t)
            s = self.settings
            if tt >= s.trial_duration:
                self._end_trial(t, "duration")
            elif s.end_on_success and self.success_at is not None and t >= self.success_at + s.success_hold:
                self._end_trial(t, "success")

    def current_trial_time(self, t: float) -> float:
        return self.trial_time + (t - self._engaged_since if self._engaged_since is not None else 0.0)

    def _start_trial(self, t: float) -> None:
        self.trial_index += 1
        self.trial_active, self.trial_done = True, False
        self.trial_time = 0.0
        self.success_at = self.success_trial_time = None
        self.max_contact = 0.0
        self.events = []
        if self.log is not None:
            self.log.trial(t, "start", task=self.settings.task, recommender=self.recommender_name, trial_index=self.trial_index,
                           duration=self.settings.trial_duration, runtime="live", epoch=self.clock.epoch)

    def _end_trial(self, t: float, reason: str) -> None:
        self.trial_done = True
        self.trial_active = False
        summary = {"trial_index": self.trial_index, "end_reason": reason, "success": self.success_at is not None,
                   "completion_time": self.success_trial_time, "trial_time": self.current_trial_time(t),
                   "max_contact_force": self.max_contact, "decisions": self.nudge.decisions, "fallbacks": self.nudge.fallbacks,
                   "clamps": self.nudge.clamps}
        self.trials.append(summary)
        if self.log is not None:
            self.log.trial(t, "end", task=self.settings.task, recommender=self.recommender_name, **summary)
        # the recommender's final outcome is the decision thread's job (it may be slow)
        self._final_observe = (t, self.success_at is not None)

    def _observe_final(self) -> None:
        """The trial-done outcome for the last decision (decision thread, under self.lock)."""
        if self._final_observe is None:
            return
        t, success = self._final_observe
        self._final_observe = None
        if self._last_decision is not None:
            snap = self._snapshot(t)
            if snap is not None:
                self.nudge.observe(Outcome(self._last_decision_t, self._last_decision, snap, tuple(self.events), trial_done=True,
                                           success=success))
            self._last_decision = None

    def _log_transition(self, rec: TransitionRecord) -> None:
        if self.log is not None:
            self.log.transition(rec)

    def _note(self, text: str, **fields: Any) -> None:
        if self.log is not None:
            self.log.note(self._t(), text, **fields)

    # -- distribution thread (f_dist) ------------------------------------------------------------------------
    def perception_tick(self, now: float, due: int) -> None:
        """The perception thread (camera rate): images or simulated detections -> tracker."""
        T, _, _, grasped = self._avatar()
        self.perception.update(self._t(), T, grasped)

    def distribution_tick(self, now: float, due: int) -> None:
        T, twist, wext, grasped = self._avatar()
        poses = self.perception.object_poses(self._t())  # outside the lock: a camera frame may be in progress
        data_age = self.perception.data_age(self._t())
        with self.lock:
            t = self._t()
            state = self.supervisor.state
            placed: tuple[str, ...] = ()
            depth = -10.0
            dist = 100.0
            if T is not None:
                tip = self.tool_point(T)
                depth, lateral = self.coordinator.insertion_depth(tip, self.peg)
                cc = self.coordinator.config
                if self.trial_active and self.success_at is None and depth >= cc.insertion_depth and lateral <= cc.insertion_lateral:
                    self.success_at = t
                    self.success_trial_time = self.current_trial_time(t)
                    self.events += [TaskEvent.insertion_complete, TaskEvent.success]
                    placed = (self.peg,)
                    if self.log is not None:
                        self.log.success(t, True, task=self.settings.task, part=self.peg, depth=depth, lateral=lateral,
                                         trial_index=self.trial_index, trial_time=self.success_trial_time)
                st = self.coordinator.update(t, tip, twist[:3], poses, self.peg if grasped else None, placed)
                if st.target_tool is not None:
                    dist = float(np.linalg.norm(tip - st.target_tool))
                f = float(np.linalg.norm(wext[:3]))
                if state is GlobalState.engaged:
                    self.max_contact = max(self.max_contact, f)
                    if f > 10.0:
                        self.events.append(TaskEvent.high_force)
            st = self.coordinator.state
            d = self.nudge.distribute(t, state.value, self.settings.task)
            with self._sup_lock:
                self._manual = [n for n in self._manual if n.expires_at() > t]
                manual = frozenset().union(*(n.cues for n in self._manual)) if self._manual else frozenset()
                relay = (self._relay_clutch, self._relay_id)
            self.assist = d.assist
            self.cues = d.cues | manual
            self._log_changes(t, st, poses)
            status = {
                "trial_index": int(self.trial_index),
                "trial_time": float(min(max(self.current_trial_time(t), 0.0), 1e7)),
                "trial_duration": float(self.settings.trial_duration),
                "distance": float(min(max(dist, 0.0), 100.0)),
                "contact_force": float(min(np.linalg.norm(wext[:3]), 1e4)),
                "tcp_speed": float(min(np.linalg.norm(twist[:3]), 100.0)),
                "insertion_depth": float(min(max(depth, -10.0), 10.0)),
                "success": self.success_at is not None,
                "trial_done": bool(self.trial_done),
                "decisions": int(self.nudge.decisions),
                "fallbacks": int(self.nudge.fallbacks),
                "data_age": float(min(data_age, 1e7)),
            }
            self._status = status
            assist, cues = self.assist, self.cues
            nid = len(self.nudge.active)
        ep = self.endpoint
        a = {k: float(v) for k, v in zip(("guidance_scale", "workspace_scale", "haptic_resistance_scale", "insertion_helper_gain"),
                                         assist.as_vector())}
        a["nudge_id"] = int(nid)
        ls = LocalState(state.value)
        wall = time.time()
        # published at f_dist (10 Hz); sent at twice that (not at the link's 100 Hz): every frame
        # costs the receivers a MAC check and a schema validation
        r = 2.0 * self.nudge_config.distribution_rate_hz
        ep.publish(Message("assist_params", DeviceType.central, ls, wall, a), max_rate_hz=r)
        ep.publish(Message("cues", DeviceType.central, ls, wall, {"active": sorted(c.value for c in cues), "nudge_id": int(nid)}),
                   max_rate_hz=r)
        ep.publish(Message("task_status", DeviceType.central, ls, wall, status), to=["operator"], max_rate_hz=r)
        ep.publish(Message("console_relay", DeviceType.central, ls, wall, {"clutch": relay[0], "command_id": int(relay[1])}),
                   to=["haptic"], max_rate_hz=r)
        ep.publish(Message("task_target", DeviceType.central, ls, wall, self._target_payload(st)), to=["haptic", "operator"],
                   max_rate_hz=r)

    def _target_payload(self, st: Any) -> dict[str, Any]:
        part = self.task.parts.index(st.target) if st.target in self.task.parts else -1
        if st.target_pose is None or st.target_tool is None:
            return {"target_position": [0.0, 0.0, 0.0], "target_orientation": [1.0, 0.0, 0.0, 0.0],
                    "tool_target": [0.0, 0.0, 0.0], "tool_offset": self.tool_offset, "valid": False, "target_part": part}
        q = np.asarray(st.target_pose[3:], dtype=float)
        return {"target_position": [float(x) for x in st.target_pose[:3]], "target_orientation": [float(x) for x in q / np.linalg.norm(q)],
                "tool_target": [float(x) for x in st.target_tool], "tool_offset": self.tool_offset, "valid": True, "target_part": part}

    def _log_changes(self, t: float, st: Any, poses: dict[str, np.ndarray]) -> None:
        if self.log is None:
            return
        rec = self.log
        if st.target != self._last_target:
            rec.target(t, st.target, intent=st.intent, entropy=st.intent_entropy, admissible=st.intent_admissible,
                       hard_warning=st.hard_warning, soft_suggestion=st.soft_suggestion, target_pose=st.target_pose)
            rec.sequence(t, st.sequence, planner_next=st.planner_next)
            self._last_target = st.target
        if self.cues != self._last_cues:
            rec.cues(t, self.cues)
            self._last_cues = self.cues
        self._coord_ticks += 1
        if self._coord_ticks % 10 == 1:
            rec.detection(t, poses)

    # -- decision thread (f_nudge) -------------------------------------------------------------------------------
    def _phase(self, tip: np.ndarray) -> str:
        st = self.coordinator.state
        if st.target_tool is None:
            return "approach"
        above = tip[2] - st.target_tool[2]
        lateral = float(np.hypot(*(tip[:2] - st.target_tool[:2])))
        if above > 0.01 or lateral > 0.01:
            return "approach"
        return "align" if above > 0.0 else "insert"

    def _snapshot(self, t: float, poses: dict[str, np.ndarray] | None = None) -> Any:
        T, twist, wext, _ = self._avatar()
        if T is None:
            return None
        h = self._latest("haptic", "haptic_state")
        aux = self._latest("haptic", "haptic_aux")
        hp = np.array(h.payload["handle_position"]) if h is not None else np.zeros(3)
        ht = np.array(h.payload["handle_twist"]) if h is not None else np.zeros(6)
        if aux is not None and aux.payload["operator_wrench_known"]:
            hw = np.array(aux.payload["operator_wrench"])
        else:
            hw = np.array(h.payload["rendered_wrench"]) if h is not None else np.zeros(6)
        margin = float(aux.payload["workspace_margin"]) if aux is not None else 1.0
        return self.coordinator.snapshot(
            t, phase=self._phase(self.tool_point(T)), ee_pose=T, ee_twist=twist, handle_position=hp, handle_twist=ht,
            handle_wrench=hw, handle_margin=margin, contact_wrench=wext,
            object_poses=self.perception.object_poses(t) if poses is None else poses,
            active=tuple(self.nudge.active), assist=self.assist, global_state=self.supervisor.state.value)

    def decision_tick(self, now: float, due: int) -> None:
        poses = self.perception.object_poses(self._t())
        data_age = self.perception.data_age(self._t())
        with self.lock:
            self._observe_final()
            t = self._t()
            snap = self._snapshot(t, poses)
            if snap is None:
                return
            if self._last_decision is not None and self.trial_active:
                self.nudge.observe(Outcome(self._last_decision_t, self._last_decision, snap, tuple(self.events)))
                self.events = []
            if self.log is not None and self.nudge.recommender is not None and not self.nudge.gated(snap):
                self.log.input(t, snap)
            n = self.nudge.decide(snap, data_age)
            if n is not None:
                self._last_decision, self._last_decision_t = n, t

    # -- lifecycle ------------------------------------------------------------------------------------------------
    def start(self) -> None:
        if self.log is not None:
            self.log.note(self._t(), "central controller started", recommender=self.recommender_name, epoch=self.clock.epoch,
                          session=self.endpoint.session)
        sc = self.sup_config
        self.threads = [
            PeriodicLoop("central-supervisor", sc.update_rate_hz, self.supervisor_tick, self.stop_event),
            PeriodicLoop("central-distribution", self.nudge_config.distribution_rate_hz, self.distribution_tick, self.stop_event),
            PeriodicLoop("central-decision", self.nudge_config.decision_rate_hz, self.decision_tick, self.stop_event),
            PeriodicLoop("central-perception", float(getattr(self.perception, "rate_hz", 15.0)), self.perception_tick,
                         self.stop_event),
        ]
        self.pinned_blas = pin_numeric_threads()
        self.frozen_objects = freeze_startup_heap()
        for th in self.threads:
            th.start()

    def request_shutdown(self) -> None:
        self._shutdown.set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._shutdown.wait(timeout)

    def stop(self) -> dict[str, Any]:
        """Broadcast a global stop for ``live.stop_broadcast_s``, stop the threads, end an open
        trial, write ``summary.json`` and close the log."""
        self.stop_event.set()
        for th in self.threads:
            th.join(2.0)
        with self._sup_lock:
            t = self._t()
            self.supervisor.update(tuple(self._reported[d] for d in DEVICES),
                                   tuple(self.endpoint.peer_alive(_DEVICE_ENDPOINT[d]) for d in DEVICES), Command.stop, t)
            for rec in self.supervisor.pop_records():
                self._log_transition(rec)
        end = time.monotonic() + self.config.live.stop_broadcast_s
        while time.monotonic() < end:
            self._broadcast(self.supervisor.state)
            time.sleep(0.01)
        with self.lock, self._sup_lock:
            t = self._t()
            if self.trial_active and not self.trial_done:
                self._end_trial(t, "shutdown")
            self._observe_final()
            summary = self.summary()
            if self.log is not None:
                self.log.note(t, "central controller stopped", comms=self.endpoint.counters(),
                              threads={th.name: th.stats.summary() for th in self.threads})
                self.log.close()
        cam = getattr(self.perception, "camera", None)
        if cam is not None and hasattr(cam, "close"):
            cam.close()
        if self.out is not None:
            (self.out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True, default=str) + "\n")
        self.endpoint.close()
        return summary

    def summary(self) -> dict[str, Any]:
        last = self.trials[-1] if self.trials else {}
        return {
            "runtime": "live",
            "task": self.settings.task,
            "recommender": self.recommender_name,
            "trials": self.trials,
            "success": bool(last.get("success", False)),
            "completion_time": last.get("completion_time"),
            "end_reason": last.get("end_reason"),
            "max_contact_force": last.get("max_contact_force", 0.0),
            "decisions": self.nudge.decisions,
            "fallbacks": self.nudge.fallbacks,
            "clamps": self.nudge.clamps,
            "final_global_state": self.supervisor.state.value,
            "transitions": [r.as_dict() | {"t": r.t} for r in self.supervisor.records if r.next != r.prev],
            "comms": self.endpoint.counters(),
            "threads": {th.name: th.stats.summary() for th in self.threads},
            "epoch": self.clock.epoch,
            "cpu_s": time.process_time(),
            "thread_cpu_s": {th.name: th.cpu_s for th in self.threads},
            "log_times_raised": getattr(self.log, "clamped", 0),
        }

