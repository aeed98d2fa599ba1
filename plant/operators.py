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
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, NamedTuple, Protocol

import numpy as np

from teleonudge.models.config import ParameterError, require_positive
from teleonudge.models.vocabulary import AssistParams, Cue

__all__ = ["OperatorObservation", "Operator", "ScriptedOperator", "FollowerDriver", "operator_model_params"]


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


class FollowerDriver:
    """The follower operator (module docstring) behind the :class:`Operator` protocol."""

    def __init__(self, params: Any, phases: Any, gains: Any, operator_params: Any, rng: np.random.Generator,
                 observation_params: Any = None) -> None:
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
        self.truth: Any = None
        self.follower: Any = None
        self.blocks = self.obs_model.blocks
        self.lever = params.contact.lever_arm
        self.eps = self.obs_model.params.distance_smoothing
        self.last_force = np.zeros(3)

    def to_model(self, obs: OperatorObservation, p: np.ndarray) -> np.ndarray:
        return self.R_BH @ (obs.R_WH.T @ (p - obs.tool_origin)) + self.p_BH

    def theta(self, obs: OperatorObservation, target_m: np.ndarray) -> np.ndarray:
        return self.model.theta(obs.assist, target_m)

    def reset(self, obs: OperatorObservation) -> None:
        from teleonudge.follower.operator import FollowerOperator
        from teleonudge.models.observation import ObservationModel

        target_m = self.to_model(obs, obs.target if obs.target is not None else obs.tool_true)
        th = self.theta(obs, target_m)
        x0 = self.model.rest_state(th, obs.handle_position - obs.handle_origin)
        phi = ObservationModel.phi(tuple(obs.cues))
        self.follower = FollowerOperator(self.model, self.obs_model, self.gains, self.operator_params, self.rng, x0, th, phi)
        self.truth = self._truth_cls(self.phases, self.model)

    @property
    def done(self) -> bool:
        return self.truth is not None and self.truth.done

    @property
    def phase(self) -> str | None:
        return None if self.truth is None else self.truth.current

    def observation_vector(self, obs: OperatorObservation, target_m: np.ndarray) -> np.ndarray:
        """y (ny,) without noise, rows as in the module docstring."""
        b = self.blocks
        y = np.zeros(self.obs_model.ny)
        y[b["handle_position"]] = obs.handle_position - obs.handle_origin
        rel = self.to_model(obs, obs.tool_seen) - target_m
        y[b["robot_visual"]] = rel
        f_h = obs.R_WH.T @ obs.contact_wrench[:3]
        y[b["contact_force"]] = self.R_BH.T @ (self.R_BH @ f_h)
        y[b["distance"]] = math.sqrt(float(rel @ rel) + self.eps**2)
        y[b["alignment_linear"]] = rel[:2]
        y[b["force_warning"]] = math.sqrt(float(f_h @ f_h) + 1e-6)
        lat = f_h[:2]
        y[b["torque_warning"]] = self.lever * math.sqrt(float(lat @ lat) + 1e-6)
        return y

    def act(self, obs: OperatorObservation) -> np.ndarray:
        from teleonudge.models.observation import ObservationModel

        if self.follower is None:
            self.reset(obs)
        target_w = obs.target if obs.target is not None else obs.tool_true
        target_m = self.to_model(obs, target_w)
        th = self.theta(obs, target_m)
        phi = ObservationModel.phi(tuple(obs.cues))
        phase = self.truth.update(self.to_model(obs, obs.tool_true), target_m, obs.t)
        goal = self.truth.target_for(phase, target_m)
        th[4:] = goal
        y = self.observation_vector(obs, goal)
        std = np.sqrt(self.obs_model.noise_var(self.follower.belief.mean, th, phi))
        y = y + std * self.rng.standard_normal(y.shape)
        u = self.follower.act(y, th, phi, phase, goal)
        self.last_force = np.asarray(u, dtype=float)
        out = np.zeros(6)
        out[:3] = self.last_force
        return out


def waypoint_path(points: Sequence[Sequence[float]], **options: Any) -> ScriptedPath:
    return ScriptedPath(waypoints=tuple(tuple(float(v) for v in p) for p in points), **options)
