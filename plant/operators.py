"""Simulated operators that push the virtual haptic handle (thesis 4.1.2, 4.3).

An operator is called at its own rate (``period`` [s], a multiple of the control tick) with an
:class:`OperatorObservation` — what reaches the operator's senses from the plant — and returns
the wrench (6,) it applies to the handle in the device frame {H}, held until the next call.

- :class:`ScriptedOperator`: a hand that drives the handle with a PD towards a moving goal
  along a tool-point path (waypoints relative to the target), at bounded speed.
- :class:`FollowerDriver`: the LQG-on-EKF-belief follower of :mod:`teleonudge.follower` on
  the plant. The follower's internal model is the 3-DoF translational teleoperation model
  (models/teleop.py), so the driver builds its observation vector ``y`` from the plant's
  state with the rows of :class:`~teleonudge.models.observation.ObservationModel`:

  ====================  ===========================================================================
  handle_position (3)   handle deflection from the mapping origin, {H} (proprioception, no delay)
  robot_visual (3)      delayed tool point minus the target, in the model frame (video is delayed)
  contact_force (3)     delayed external force estimate at the TCP rotated into {H}
  distance (1)          sqrt(|robot_visual|^2 + eps^2) (cue row)
  alignment_linear (2)  robot_visual[:2] (cue row)
  force_warning (1)     sqrt(|contact_force|^2 + 1e-6)
  torque_warning (1)    lever_arm sqrt(|lateral contact force|^2 + 1e-6)
  ====================  ===========================================================================

  The model frame: ``x_model(p) = R_BH R_WH^T (p - p_tool0) + p_BH`` for a point p in {W}, with
  ``p_tool0`` the tool point at engagement; then the model's ``x_cmd = s_ws R_BH x_h + p_BH``
  is exactly the plant's mapping of the tool point (orientation held). Perception noise is
  added as ``v ~ N(0, R(mu, theta, phi))`` — the observation covariance evaluated at the
  follower's own belief mean (an approximation: the plant has no model state to evaluate it
  at). Phases advance on the true tool point (:class:`~teleonudge.follower.operator.GroundTruthPhases`).
  Approximations: the follower applies forces only (its wrist is the device's passive wrist
  impedance); the model's contact and the peg's real contact differ (the follower's internal
  model is free space, as its gains are).

  **Pick and place** (gearbox, training): the observation carries the active part's pick and
  place tool points (``targets``); the phases are those of :func:`plant_phases` (approach,
  grasp, lift, transport, place). The driver closes the gripper (:attr:`FollowerDriver.grip_closed`)
  once the grasp reference is reached and stays in the grasp phase until the part is held; it
  opens the gripper once the place reference is reached and waits there for the next part
  (a new ``part`` restarts the phases; the belief carries over: it is the same person).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, NamedTuple, Protocol

import numpy as np

from teleonudge.models.config import ParameterError, require_positive
from teleonudge.models.vocabulary import AssistParams, Cue

from ._jit import njit

__all__ = ["OperatorObservation", "Operator", "ScriptedOperator", "FollowerDriver", "ClutchHabit", "operator_model_params",
           "plant_phases"]


class OperatorObservation(NamedTuple):
    """What the operator perceives at time ``t`` (SI units; {H} = device frame)."""

    t: float
    handle_position: np.ndarray  # (3,) {H}
    handle_velocity: np.ndarray  # (3,) {H}
    handle_origin: np.ndarray  # (3,) {H} mapping origin
    tool_seen: np.ndarray  # (3,) {W} delayed tool point (what the video shows)
    tool_true: np.ndarray  # (3,) {W} (for ground-truth phases)
    tool_origin: np.ndarray  # (3,) {W} tool point at engagement
    target: np.ndarray | None  # (3,) {W} task target of the tool point
    contact_wrench: np.ndarray  # (6,) {W} delayed external wrench estimate at the TCP
    R_WH: np.ndarray  # (3, 3)
    assist: AssistParams
    cues: frozenset[Cue]
    targets: dict[str, np.ndarray] | None = None  # pick-and-place: {"pick": (3,), "place": (3,)} tool points in {W}
    part: str | None = None  # the part the targets belong to (the coordinator's active target)
    grasped: bool = False  # a part is held in the gripper (both fingers on it)
    handle_margin: float = 1.0  # [-] 1 at the device centre, 0 at its workspace limit
    part_at_place: bool = False  # the held part is seen at its place pose (the coordinator's held_at_place)


class Operator(Protocol):
    period: float

    def reset(self, obs: OperatorObservation) -> None: ...

    def act(self, obs: OperatorObservation) -> np.ndarray: ...

    @property
    def done(self) -> bool: ...


@dataclasses.dataclass(frozen=True)
class ScriptedPath:
    """Tool-point waypoints relative to the target [m] in {W}, and the path speed [m/s]."""

    waypoints: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 0.01), (0.0, 0.0, -0.03))
    speed: float = 0.02  # [m/s]
    tolerance: float = 0.002  # [m] a waypoint counts as reached
    stiffness: float = 200.0  # hand PD [N/m]
    damping: float = 12.0  # [N s/m]
    max_force: float = 15.0  # [N]

    def __post_init__(self) -> None:
        if not self.waypoints:
            raise ParameterError("scripted operator needs at least one waypoint")
        for name in ("speed", "tolerance", "stiffness", "max_force"):
            require_positive(f"scripted.{name}", getattr(self, name))


class ScriptedOperator:
    """A PD hand on the handle following ``path`` (handle goal = the mapping inverse of the
    tool waypoint, moved at ``path.speed``); ``done`` once the last waypoint is reached."""

    def __init__(self, path: ScriptedPath | None = None, period: float = 0.01) -> None:
        self.path = path or ScriptedPath()
        require_positive("operator period", period)
        self.period = period
        self._index = 0
        self._goal: np.ndarray | None = None
        self.done = False

    def reset(self, obs: OperatorObservation) -> None:
        self._index = 0
        self._goal = obs.handle_position.copy()
        self.done = False

    def _handle_of(self, obs: OperatorObservation, tool_w: np.ndarray) -> np.ndarray:
        s = obs.assist.workspace_scale
        return obs.handle_origin + obs.R_WH.T @ (tool_w - obs.tool_origin) / s

    def act(self, obs: OperatorObservation) -> np.ndarray:
        if self._goal is None:
            self.reset(obs)
        out = np.zeros(6)
        if obs.target is None:
            return out
        wp = obs.target + np.asarray(self.path.waypoints[self._index], dtype=float)
        if np.linalg.norm(obs.tool_true - wp) < self.path.tolerance:
            if self._index + 1 < len(self.path.waypoints):
                self._index += 1
            else:
                self.done = True
        goal = self._handle_of(obs, wp)
        step = self.path.speed / obs.assist.workspace_scale * self.period
        d = goal - self._goal
        n = float(np.linalg.norm(d))
        self._goal = goal.copy() if n <= step else self._goal + d * (step / n)
        f = self.path.stiffness * (self._goal - obs.handle_position) - self.path.damping * obs.handle_velocity
        n = float(np.linalg.norm(f))
        if n > self.path.max_force:
            f *= self.path.max_force / n
        out[:3] = f
        return out


def operator_model_params(base: Any, *, handle_mass: float, handle_damping: float, coupling_stiffness: float,
                          coupling_damping_ratio: float, robot_stiffness: float, robot_damping_ratio: float,
                          robot_mass: float, guidance_stiffness: float, guidance_saturation: float,
                          resistance_damping: float, delay: float, dt: float) -> Any:
    """The follower's internal model matched to the plant's gains (a ``TeleopParams``)."""
    r = dataclasses.replace
    return r(
        base,
        dt=dt,
        delay=delay,
        handle=r(base.handle, mass=handle_mass, damping=handle_damping),
        coupling=r(base.coupling, stiffness=coupling_stiffness, damping_ratio=coupling_damping_ratio),
        robot=r(base.robot, stiffness=robot_stiffness, damping_ratio=robot_damping_ratio, mass=robot_mass),
        guidance=r(base.guidance, stiffness=guidance_stiffness, saturation_distance=guidance_saturation),
        resistance=r(base.resistance, damping=resistance_damping),
    )


def plant_phases(phases: Any, lift_height: float, transport_height: float) -> Any:
    """The follower's pick-and-place phases completed for the physical plant.

    The model-level phases (configs/follower/phases.toml) may omit motions the simulated hand
    needs: reaching the part itself (training: the approach ends 3 cm above the cube), lifting
    it straight up before moving sideways (shafts stand in holders), and arriving above the
    place high enough to clear what is already assembled (a gear goes over its shaft's top).
    Returns a :class:`~teleonudge.follower.lqg.TaskPhases` ``approach.. -> grasp -> lift ->
    transport -> place -> retreat``: ``grasp`` is the last phase at the pick pose (zero offset;
    else a copy of the last pick phase with zero offset), ``lift`` a copy of the first phase at
    ``lift_height`` [m] above the pick, ``transport`` the phase above the place with its height
    raised to at least ``transport_height`` [m] (else a copy of ``lift`` above the place),
    ``place`` the phase at the place pose and ``retreat`` ``lift_height`` straight up from it
    (after the release: the open fingers must not drag the part along). Weights and tolerances
    are copied, never invented."""
    from teleonudge.follower.lqg import TaskPhases

    specs = list(phases.phases)
    rep = dataclasses.replace

    def zero(p: Any) -> bool:
        return all(abs(v) < 1e-12 for v in p.reference_offset)

    picks = [p for p in specs if p.target == "pick"]
    places = [p for p in specs if p.target == "place"]
    if not picks or not places:
        raise ParameterError(f"task {phases.task!r}: pick-and-place needs phases with target 'pick' and 'place'")
    grasp = next((p for p in reversed(picks) if zero(p)), None)
    approach = [p for p in picks if p is not grasp and not zero(p)]
    if grasp is None:
        grasp = rep(picks[-1], name="grasp", reference_offset=(0.0, 0.0, 0.0))
    place = next((p for p in reversed(places) if zero(p)), None)
    if place is None:
        place = rep(places[-1], name="place", reference_offset=(0.0, 0.0, 0.0))
    first = approach[0] if approach else grasp
    lift = rep(first, name="lift", target="pick", reference_offset=(0.0, 0.0, float(lift_height)))
    above = next((p for p in places if p is not place and not zero(p)), None)
    if above is None:
        transport = rep(lift, name="transport", target="place", reference_offset=(0.0, 0.0, float(transport_height)))
    else:
        off = list(above.reference_offset) + [0.0] * (3 - len(above.reference_offset))
        off[2] = max(off[2], float(transport_height))
        transport = rep(above, reference_offset=tuple(off))
    retreat = rep(lift, name="retreat", target="place")
    out = [*approach, grasp, lift, transport, place, retreat]
    seen: set[str] = set()
    for i, p in enumerate(out):  # unique names (a config phase may already be called "lift")
        name = p.name
        while name in seen:
            name = name + "_"
        seen.add(name)
        out[i] = p if name == p.name else rep(p, name=name)
    return TaskPhases(task=phases.task, phases=tuple(out), uncertainty=phases.uncertainty)


@dataclasses.dataclass(frozen=True)
class ClutchHabit:
    """How the simulated operator uses the clutch (the follower model has none): press it when
    the handle is within ``press_margin`` of the device's workspace limit while the phase's
    reference is still farther than ``min_error`` [m] away; with the clutch held, pull the
    handle back to the device centre (a PD hand: ``stiffness`` [N/m], damping from
    ``damping_ratio`` and the handle mass); release within ``release_radius`` [m] of the
    centre and below ``release_speed`` [m/s]. ``enabled = false``: never clutch."""

    enabled: bool = True
    press_margin: float = 0.15  # [-] (1 - r/R, 1 - |z|/H)
    min_error: float = 0.02  # [m]
    stiffness: float = 150.0  # [N/m]
    damping_ratio: float = 1.0  # [-]
    release_radius: float = 0.01  # [m]
    release_speed: float = 0.02  # [m/s]

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ParameterError(f"clutch.enabled must be true or false, got {self.enabled!r}")
        if not 0.0 < self.press_margin < 1.0:
            raise ParameterError(f"clutch.press_margin = {self.press_margin} must be in (0, 1)")
        for name in ("min_error", "stiffness", "damping_ratio", "release_radius", "release_speed"):
            require_positive(f"clutch.{name}", getattr(self, name))


class FollowerDriver:
    """The follower operator (module docstring) behind the :class:`Operator` protocol.

    **Clutch** (:class:`ClutchHabit`): long pick-and-place moves exceed the sigma.7's workspace
    at the configured scaling, so the driver clutches — holds the clutch
    (:attr:`clutch_pressed`), re-centres the handle, releases — and, once the mapping is
    re-anchored, starts a fresh belief at the resting state (the phase progress is kept): the
    follower model itself knows no clutch."""

    #: the gripper is closed once the grasp phase's reference is reached, opened at the place's
    GRASP_PHASE, PLACE_PHASE, RETREAT_PHASE = "grasp", "place", "retreat"
    #: [s] a released part that is still the coordinator's target is picked again after this
    RETRY_AFTER = 1.0

    def __init__(self, params: Any, phases: Any, gains: Any, operator_params: Any, rng: np.random.Generator,
                 observation_params: Any = None, clutch: ClutchHabit | None = None, handle_mass: float = 0.5,
                 compiled: bool = True) -> None:
        from teleonudge.follower.operator import GroundTruthPhases
        from teleonudge.models.observation import ObservationModel
        from teleonudge.models.teleop import TeleopModel

        if params.dof != 3:
            raise ParameterError(f"the plant's follower driver uses the 3-DoF model, got dof = {params.dof}")
        self.params = params
        self.model = TeleopModel(params)
        self.obs_model = ObservationModel(self.model, observation_params)
        self.phases = phases
        self.gains = gains
        self.operator_params = operator_params
        self.rng = rng
        self.period = params.dt
        self.R_BH = params.axis_rotation()
        self.p_BH = params.axis_offset()
        self._truth_cls = GroundTruthPhases
        self._phi_of = ObservationModel.phi
        self.truth: Any = None
        self.follower: Any = None
        self.blocks = self.obs_model.blocks
        self.lever = params.contact.lever_arm
        self.eps = self.obs_model.params.distance_smoothing
        self.last_force = np.zeros(3)
        #: the follower's EKF step as compiled kernels (follower/ekf.py; same numbers to round-off);
        #: False, or no numba / C compiler: the numpy reference path
        self.compiled = bool(compiled)
        self._functions: Any = None
        #: pick-and-place: the gripper command (True = squeeze)
        self.grip_closed = False
        #: the clutch button (ClutchHabit)
        self.clutch_pressed = False
        self.clutch = clutch or ClutchHabit(enabled=False)
        require_positive("handle_mass", handle_mass)
        self._clutch_damping = 2.0 * self.clutch.damping_ratio * math.sqrt(self.clutch.stiffness * handle_mass)  # [N s/m]
        self._rebelieve = False
        self.clutch_cycles = 0
        self._released_at: float | None = None
        self.retries = 0
        self.part: str | None = None
        self.part_done = False
        names = phases.names
        self._grasp = self.GRASP_PHASE if self.GRASP_PHASE in names else None
        self._retreat = names[-1] if names[-1] == self.RETREAT_PHASE else None
        self._place = names[-2] if self._retreat else names[-1]
        self._retreat_targets: dict[str, np.ndarray] | None = None
        self._tol = {p.name: p.tolerance for p in phases.phases}
        k = min(self.model.n, 3)
        self._offset = {p.name: [float(v) for v in (*p.reference_offset, 0.0, 0.0, 0.0)[:k]] for p in phases.phases}
        self._map_key: Any = None
        self._map_R: Any = None
        self._M = np.eye(3)
        self._assist_key: Any = None
        self._target_key: Any = None
        self._target_m = np.zeros(3)
        self._assist_vec = np.zeros(4)
        self._phi_cache: dict[frozenset[Cue], np.ndarray] = {}
        b = self.blocks
        self._P = self.R_BH.T @ self.R_BH  # contact_force row: R_BH^T R_BH f_h (the model's axes)
        self._rows = tuple(b[n].start for n in ("handle_position", "robot_visual", "contact_force", "distance",
                                                  "alignment_linear", "force_warning", "torque_warning"))
        self._rows_arr = np.array(self._rows, dtype=np.int64)
        self.p_BH = np.ascontiguousarray(self.p_BH, dtype=float)
        self._y_clean = np.zeros(self.obs_model.ny)  # the compiled observation's buffer
        self._theta_buf = np.zeros(4 + self.model.n)  # act's theta (the follower copies it)
        self._zero_torque = np.zeros(3)  # the follower applies forces only
        self._theta_buf_key: Any = None  # the AssistParams its first four entries are
        widths = {n: b[n].stop - b[n].start for n in b}
        if sum(widths.values()) != self.obs_model.ny or [widths[n] for n in ("handle_position", "robot_visual", "contact_force",
                                                                              "distance", "alignment_linear", "force_warning",
                                                                              "torque_warning")] != [3, 3, 3, 1, 2, 1, 1]:
            raise ParameterError(f"observation rows {widths} are not the 3-DoF layout this driver builds")
        self._warm_up()

    def _frame(self, obs: OperatorObservation) -> np.ndarray:
        """R_BH R_WH^T (cached per R_WH)."""
        R = obs.R_WH
        if R is not self._map_R:
            key = R.tobytes()
            if key != self._map_key:
                self._M = self.R_BH @ R.T
                self._map_key = key
            self._map_R = R
        return self._M

    def to_model(self, obs: OperatorObservation, p: np.ndarray) -> np.ndarray:
        # ndarray.dot: the same BLAS gemv as ``@`` (the same bits) at half its call overhead
        return self._frame(obs).dot(p - obs.tool_origin) + self.p_BH

    def theta(self, obs: OperatorObservation, target_m: np.ndarray) -> np.ndarray:
        """theta = (assist parameters, target) as :meth:`TeleopModel.theta` builds it."""
        a = obs.assist
        if a is not self._assist_key:
            self._assist_vec = self.model.theta(a, np.zeros(self.model.n))[:4].copy()
            self._assist_key = a
        return np.concatenate((self._assist_vec, target_m))

    def _phi(self, cues: frozenset[Cue]) -> np.ndarray:
        phi = self._phi_cache.get(cues)
        if phi is None:
            phi = self._phi_cache[cues] = self._phi_of(tuple(cues))
        return phi

    def _targets_m(self, obs: OperatorObservation) -> np.ndarray | dict[str, np.ndarray]:
        if obs.targets is not None:
            return {k: self.to_model(obs, np.asarray(v, dtype=float)) for k, v in obs.targets.items()}
        if obs.target is None:
            return self.to_model(obs, obs.tool_true)
        # the task target moves only when perception publishes a new pose: mapped once per
        # (target, tool origin, frame: R_WH's bytes, _frame's key) — the same numbers. The array
        # itself is returned: the driver and the follower only read targets (theta and the
        # follower's references are copies)
        self._frame(obs)
        key = (obs.target.tobytes(), obs.tool_origin.tobytes(), self._map_key)
        if key != self._target_key:
            self._target_m = self.to_model(obs, obs.target)
            self._target_key = key
        return self._target_m

    def _warm_up(self) -> None:
        """Build the compiled functions and load the kernels now (tens of ms), not at the first
        engagement inside a running loop: one throwaway step at rest with its own generator."""
        from teleonudge.follower.operator import FollowerOperator

        F = self._compiled_functions()
        if F is None:
            return
        th = self.model.theta(AssistParams.base(), np.zeros(self.model.n))
        phi = self._phi(frozenset())
        x0 = self.model.rest_state(th)
        fo = FollowerOperator(self.model, self.obs_model, self.gains, self.operator_params, np.random.default_rng(0), x0, th, phi,
                              compiled=F)
        z3, eye = np.zeros(3), np.eye(3)
        _observation_into(z3, z3, z3, z3, eye, self.p_BH, z3, np.zeros(6), eye, self._P, self._rows_arr, self.lever, self.eps,
                          np.empty(self.obs_model.ny))
        fo.act_perceiving(self.obs_model.observe(x0, th), th, phi, self.phases.names[0], th[4:])

    def _compiled_functions(self) -> Any:
        """The compiled model functions of the follower's EKF (built once), or None."""
        if self.compiled and self._functions is None:
            from teleonudge.follower.ekf import CompiledModelFunctions

            self._functions = CompiledModelFunctions.create(self.model, self.obs_model) or False
        return self._functions or None

    def reset(self, obs: OperatorObservation) -> None:
        from teleonudge.follower.operator import FollowerOperator

        targets = self._targets_m(obs)
        self.truth = self._truth_cls(self.phases, self.model)
        goal = self.truth.target_for(self.truth.current, targets)
        th = self.theta(obs, goal)
        x0 = self.model.rest_state(th, obs.handle_position - obs.handle_origin)
        self.follower = FollowerOperator(self.model, self.obs_model, self.gains, self.operator_params, self.rng, x0, th,
                                         self._phi(frozenset(obs.cues)), compiled=self._compiled_functions())
        self.part = obs.part
        self.part_done = False
        self._released_at = None
        self._retreat_targets = None
        self.grip_closed = bool(obs.grasped)
        self.clutch_pressed = False
        self._rebelieve = False

    @property
    def done(self) -> bool:
        return self.truth is not None and self.truth.done

    @property
    def phase(self) -> str | None:
        return None if self.truth is None else self.truth.current

    def observation_vector(self, obs: OperatorObservation, target_m: np.ndarray) -> np.ndarray:
        """y (ny,) without noise, rows as in the module docstring."""
        rel = (self.to_model(obs, obs.tool_seen) - target_m).tolist()
        f_h = obs.R_WH.T @ obs.contact_wrench[:3]
        f_m = (self._P @ f_h).tolist()
        f0, f1, f2 = f_h.tolist()
        hp = (obs.handle_position - obs.handle_origin).tolist()
        r0, r1, r2 = rel
        y = [0.0] * self.obs_model.ny
        b = self._rows
        for i in range(3):
            y[b[0] + i] = hp[i]
            y[b[1] + i] = rel[i]
            y[b[2] + i] = f_m[i]
        y[b[3]] = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2 + self.eps**2)
        y[b[4]], y[b[4] + 1] = r0, r1
        y[b[5]] = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2 + 1e-6)
        y[b[6]] = self.lever * math.sqrt(f0 * f0 + f1 * f1 + 1e-6)
        return np.array(y)

    def _reached(self, phase: str, robot_m: np.ndarray, targets: Any, margin: float = 1.0) -> bool:
        """Whether the robot is within ``margin`` times the phase's tolerance of its reference
        (the ground truth's rule, in plain floats)."""
        tgt = targets[self.phases[phase].target] if isinstance(targets, dict) else targets
        off = self._offset[phase]
        # Python floats, the values float(a[i]) gives, without indexing numpy scalars one by one
        rm = robot_m.tolist() if isinstance(robot_m, np.ndarray) else [float(v) for v in robot_m]
        tg = tgt.tolist() if isinstance(tgt, np.ndarray) else [float(v) for v in tgt]
        e2 = 0.0
        for i in range(len(off)):
            e = rm[i] - tg[i] - off[i]
            e2 += e * e
        tol = self._tol[phase] * margin
        return e2 <= tol * tol

    def _truth_update(self, robot_m: np.ndarray, targets: Any, t: float) -> str:
        """:meth:`GroundTruthPhases.update`, called only near the phase's reference (it decides)."""
        truth = self.truth
        current = truth.current
        if truth.done or not self._reached(current, robot_m, targets, 1.0 + 1e-6):
            return current
        return truth.update(robot_m, targets, t)

    def _advance_phase(self, obs: OperatorObservation, robot_m: np.ndarray, targets: Any) -> tuple[str, Any]:
        """Ground-truth phase progress with the gripper in the loop (pick and place); returns
        the phase in force and the targets its reference refers to."""
        truth = self.truth
        if obs.targets is None:
            return self._truth_update(robot_m, targets, obs.t), targets
        cur = truth.current
        if cur == self._retreat and self._retreat_targets is not None:
            # after the release: straight up from where the part was put down, whatever comes next
            held = self._retreat_targets
            if not self._reached(cur, robot_m, held):
                return cur, held
            self._retreat_targets = None
            self.part_done = True
        if obs.part != self.part:  # the coordinator moved on to the next part: start over
            self.truth = truth = self._truth_cls(self.phases, self.model)
            self.part, self.part_done, self._released_at = obs.part, False, None
        elif self.part_done and not obs.grasped:
            if self._released_at is None:
                self._released_at = obs.t
            elif obs.t - self._released_at >= self.RETRY_AFTER:
                # released, yet still the target (not placed: fell, missed the seat): pick it again
                self.truth = truth = self._truth_cls(self.phases, self.model)
                self.part_done, self._released_at = False, None
                self.retries += 1
        cur = truth.current
        if cur == self._grasp and not obs.grasped:
            if self._reached(cur, robot_m, targets):
                self.grip_closed = True  # squeeze; stay until both fingers hold the part
            return cur, targets
        if cur == self._place:
            # release when the part is seen seated, or at the place reference (what the operator
            # sees in the video: a shaft bottomed out in its seat stops the hand short of the
            # reference when it sat higher in the pads than planned)
            if obs.grasped and (obs.part_at_place or self._reached(cur, robot_m, targets)):
                self.grip_closed = False  # release, then retreat
                self._retreat_targets = dict(targets)
                truth.update(robot_m, targets, obs.t)
                return truth.current, self._retreat_targets
            return cur, targets
        if cur == self._retreat:  # retreat reached (or nothing held): wait for the next part
            self.part_done = True
            return cur, self._retreat_targets or targets
        return self._truth_update(robot_m, targets, obs.t), targets

    def _restart_belief(self, obs: OperatorObservation, targets: Any) -> None:
        """A fresh belief at the resting state after a clutch re-anchoring (phases kept)."""
        from teleonudge.follower.operator import FollowerOperator

        goal = self.truth.target_for(self.truth.current, targets)
        th = self.theta(obs, goal)
        x0 = self.model.rest_state(th, obs.handle_position - obs.handle_origin)
        self.follower = FollowerOperator(self.model, self.obs_model, self.gains, self.operator_params, self.rng, x0, th,
                                         self._phi(frozenset(obs.cues)), compiled=self._compiled_functions())

    def _clutch_step(self, obs: OperatorObservation, robot_m: np.ndarray, targets: Any, phase: str) -> np.ndarray | None:
        """The clutch habit: the hand's force while clutching, else None (the follower acts)."""
        c = self.clutch
        if not c.enabled:
            return None
        if self.clutch_pressed:
            h = obs.handle_position
            v = obs.handle_velocity
            if float(h @ h) <= c.release_radius**2 and float(v @ v) <= c.release_speed**2:
                self.clutch_pressed = False  # released: the runtime re-anchors the mapping
                self._rebelieve = True
                return np.zeros(6)
            out = np.zeros(6)
            out[:3] = -c.stiffness * h - self._clutch_damping * v
            return out
        if obs.handle_margin < c.press_margin and not self._reached(phase, robot_m, targets, c.min_error / self._tol[phase]):
            self.clutch_pressed = True
            self.clutch_cycles += 1
            return np.zeros(6)
        return None

    def act(self, obs: OperatorObservation) -> np.ndarray:
        if self.follower is None:
            self.reset(obs)
        targets = self._targets_m(obs)
        robot_m = self.to_model(obs, obs.tool_true)
        if self._rebelieve:
            self._rebelieve = False
            self._restart_belief(obs, targets)
        phase, targets = self._advance_phase(obs, robot_m, targets)
        hand = self._clutch_step(obs, robot_m, targets, phase)
        if hand is not None:
            self.last_force = hand[:3].copy()
            return hand
        goal = self.truth.target_for(phase, targets)
        # theta (as self.theta builds it) in a buffer: the follower copies what it keeps
        if obs.assist is not self._theta_buf_key:
            self.theta(obs, goal)
            self._theta_buf[:4] = self._assist_vec
            self._theta_buf_key = obs.assist
        th = self._theta_buf
        th[4:] = goal
        phi = self._phi(frozenset(obs.cues))
        fo = self.follower
        if fo.compiled is not None:
            y = self._y_clean  # read by the follower's kernel within this call
            _observation_into(obs.handle_position, obs.handle_origin, obs.tool_seen, obs.tool_origin, self._frame(obs), self.p_BH,
                              goal, obs.contact_wrench, obs.R_WH, self._P, self._rows_arr, self.lever, self.eps, y)
        else:
            y = self.observation_vector(obs, goal)
        # perception noise ~ N(0, R) at the follower's own belief mean, then its motor noise
        u = fo.act_perceiving(y, th, phi, phase, goal)
        self.last_force = u
        return np.concatenate((u, self._zero_torque))


@njit
def _observation_into(hp, ho, tool_seen, tool_origin, M, p_BH, target_m, wrench, R_WH, P, rows, lever, eps, y):  # pragma: no cover
    """:meth:`FollowerDriver.observation_vector` into ``y`` (ny,), in one compiled call (the
    same rows and formulas; matrix-vector products as plain loops)."""
    rel = np.empty(3)
    f_h = np.empty(3)
    for i in range(3):
        acc = 0.0
        for j in range(3):
            acc += M[i, j] * (tool_seen[j] - tool_origin[j])
        rel[i] = acc + p_BH[i] - target_m[i]
        acc = 0.0
        for j in range(3):
            acc += R_WH[j, i] * wrench[j]
        f_h[i] = acc
    for i in range(3):
        acc = 0.0
        for j in range(3):
            acc += P[i, j] * f_h[j]
        y[rows[0] + i] = hp[i] - ho[i]
        y[rows[1] + i] = rel[i]
        y[rows[2] + i] = acc
    r0, r1, r2 = rel[0], rel[1], rel[2]
    f0, f1, f2 = f_h[0], f_h[1], f_h[2]
    y[rows[3]] = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2 + eps**2)
    y[rows[4]] = r0
    y[rows[4] + 1] = r1
    y[rows[5]] = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2 + 1e-6)
    y[rows[6]] = lever * math.sqrt(f0 * f0 + f1 * f1 + 1e-6)


def waypoint_path(points: Sequence[Sequence[float]], **options: Any) -> ScriptedPath:
    return ScriptedPath(waypoints=tuple(tuple(float(v) for v in p) for p in points), **options)
