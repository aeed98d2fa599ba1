"""Closed-loop runs of the follower operator in the model-level world, with ground-truth phase
labels — for checking the follower and as labelled demonstrations for the HSMM."""

from __future__ import annotations

import dataclasses

import numpy as np

from teleonudge.models.observation import ObservationModel, ObservationParams
from teleonudge.models.params import TeleopParams
from teleonudge.models.teleop import TeleopModel
from teleonudge.models.vocabulary import AssistParams
from teleonudge.models.world import ModelWorld

from .lqg import GainSet, TaskPhases
from .operator import FollowerOperator, GroundTruthPhases, OperatorParams

__all__ = ["FollowerTrial", "simulate_follower"]


@dataclasses.dataclass(frozen=True)
class FollowerTrial:
    """One simulated trial: time (T,), true states (T+1, nx), applied forces (T, nu), ground-truth
    phase index per step (T,), belief means (T, nx) and believed robot-position variance (T,)."""

    t: np.ndarray
    states: np.ndarray
    forces: np.ndarray
    phase_index: np.ndarray
    belief_means: np.ndarray
    position_variance: np.ndarray
    phase_names: tuple[str, ...]
    phase_entered_at: tuple[float | None, ...]
    completed_at: float | None
    observer_phase: tuple[str, ...] = ()


def simulate_follower(
    world_params: TeleopParams,
    phases: TaskPhases,
    gains: GainSet,
    operator: OperatorParams,
    target: np.ndarray | dict[str, np.ndarray],
    rng: np.random.Generator,
    duration: float,
    assist: AssistParams | None = None,
    cues: tuple = (),
    start_handle: np.ndarray | None = None,
    operator_params: TeleopParams | None = None,
    observation: ObservationParams | None = None,
    process_noise: bool = True,
    stop_when_done: bool = True,
    follower_phases: str = "truth",
    observer=None,
) -> FollowerTrial:
    """Run the follower from rest (handle at ``start_handle``, default its origin) through the
    task's phases (ground truth) for at most ``duration`` seconds. ``target`` is the task
    target in {B}, or ``{"pick": ..., "place": ...}`` for pick-and-place phases; guidance
    (theta's target) points at the current phase's target. ``operator_params`` is the
    operator's internal model (default: the world's, model-matched).

    ``follower_phases``: "truth" — the operator switches phase when the true robot reaches the
    phase reference; "belief" — when its *belief* says so (the operator's own judgement, which
    can be early or late). ``observer``: an object with ``update(belief_mean, targets) ->
    phase`` (e.g. :class:`~teleonudge.follower.phase_inference.HsmmPhaseSource`) run alongside,
    as a recommender would, whose estimates are recorded in ``observer_phase``. The ground
    truth is tracked in every case for labels and completion."""
    world_model = TeleopModel(world_params)
    op_model = world_model if operator_params is None else TeleopModel(operator_params)
    observed: list[str] = []
    obs_world = ObservationModel(world_model, observation)
    obs_op = obs_world if op_model is world_model else ObservationModel(op_model, observation)
    assist = assist or AssistParams.base()
    if follower_phases not in ("truth", "belief"):
        raise ValueError(f"follower_phases = {follower_phases!r} must be 'truth' or 'belief'")
    truth = GroundTruthPhases(phases, world_model)
    believed = GroundTruthPhases(phases, op_model if operator_params is not None else world_model)
    first = truth.target_for(truth.current, target)
    theta = world_model.theta(assist, first)
    x0 = world_model.rest_state(theta, start_handle)
    phi = obs_world.phi(cues)
    world = ModelWorld(world_model, obs_world, x0, theta, rng, phi, process_noise)
    op_theta = op_model.theta(assist, first)
    follower = FollowerOperator(op_model, obs_op, gains, operator, rng, op_model.rest_state(op_theta, start_handle), op_theta, phi)
    steps = int(round(duration / world_params.dt))
    nx, nu = world_model.nx, world_model.nu
    states = np.empty((steps + 1, nx))
    states[0] = world.x
    forces = np.empty((steps, nu))
    phase_idx = np.empty(steps, dtype=int)
    means = np.empty((steps, nx))
    pvar = np.empty(steps)
    k = 0
    for k in range(steps):
        phase = truth.update(world.robot_position, target, world.t)
        phase_idx[k] = truth.index
        if follower_phases == "belief":
            phase = believed.update(follower.belief.mean[op_model.layout["robot_position"]], target, world.t)
        if observer is not None:
            observed.append(observer.update(follower.belief.mean, target))
        goal = truth.target_for(phase, target)
        theta[4:] = goal
        op_theta[4:] = goal
        world.set_theta(theta)
        y = world.observe()
        u = follower.act(y, op_theta, phi, phase, goal)
        forces[k] = u
        means[k] = follower.belief.mean_post
        pvar[k] = float(np.mean(np.diag(follower.belief.cov_post)[op_model.layout["robot_position"]]))
        states[k + 1] = world.step(u)
        if stop_when_done and truth.done:
            k += 1
            break
    else:
        k = steps
    return FollowerTrial(
        t=np.arange(k) * world_params.dt,
        states=states[: k + 1],
        forces=forces[:k],
        phase_index=phase_idx[:k],
        belief_means=means[:k],
        position_variance=pvar[:k],
        phase_names=phases.names,
        phase_entered_at=tuple(truth.entered_at),
        completed_at=truth.completed_at,
        observer_phase=tuple(observed),
    )
