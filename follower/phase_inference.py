"""Phase inference with an HSMM (thesis 4.1.2): the phase of an operator, inferred from what
can be observed of its motion — what a recommender uses to pick the follower model's phase.

The operator's phase is inferred from task/contact features of what the operator believes:
height of the robot above the current target, lateral distance from the target axis, robot
speed, and the felt contact-force magnitude (:func:`phase_features`). An HSMM
(:mod:`teleonudge.follower.hsmm`) is trained on labelled demonstrations — here produced by the
follower model itself with ground-truth phases (:func:`demonstrations_from_trials`), or read
from logs — and run online by :class:`HsmmPhaseSource` at a decimated rate (durations in the
HSMM are in filter steps; 10 Hz keeps d_max small).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from teleonudge.models.config import ParameterError, require_positive

# Why an HSMM observer and not an HSMM-*driven* simulated operator: a simulated operator that
# takes its phase from an HSMM over its own motion waits for the HSMM to see the next phase's
# motion, which it only makes once in the next phase — it stalls until the duration model
# forces the switch. Simulated operators switch on their own judgement (truth or belief, see
# simulate_follower); the HSMM labels phases from the outside, as the thesis's leader does.
from teleonudge.models.teleop import TeleopModel

from .hsmm import HSMM, Demonstration, HSMMFilter, HSMMSpec, HSMMTrainingConfig, fit_supervised
from .lqg import TaskPhases
from .simulate import FollowerTrial

__all__ = [
    "FEATURE_NAMES",
    "PhaseInferenceParams",
    "phase_features",
    "demonstrations_from_trials",
    "train_phase_model",
    "HsmmPhaseSource",
]

#: Feature order of :func:`phase_features` (units: m, m, m/s, N).
FEATURE_NAMES = ("height_above_target", "lateral_distance", "speed", "contact_force")


@dataclasses.dataclass(frozen=True)
class PhaseInferenceParams:
    """How the follower infers its phase."""

    rate_hz: float = 10.0  # HSMM update rate [Hz]; durations are in these steps
    d_max: int = 150  # longest phase [filter steps] (15 s at 10 Hz)
    duration_family: str = "gaussian"
    covariance_type: str = "full"

    def __post_init__(self) -> None:
        require_positive("phase_inference.rate_hz", self.rate_hz)
        if isinstance(self.d_max, bool) or not isinstance(self.d_max, int) or self.d_max < 1:
            raise ParameterError(f"phase_inference.d_max must be an integer >= 1, got {self.d_max!r}")

    def decimation(self, dt: float) -> int:
        """Model steps per filter step (the rate must divide the model rate)."""
        ratio = 1.0 / (self.rate_hz * dt)
        if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
            raise ParameterError(
                f"phase_inference.rate_hz = {self.rate_hz} must divide the model rate {1.0 / dt:g} Hz"
            )
        return int(round(ratio))


def phase_features(model: TeleopModel, x: np.ndarray, target: np.ndarray, contact_force: np.ndarray | None = None) -> np.ndarray:
    """(4,) features of a state (or belief mean) x relative to the current target: height of the
    robot above the target [m], its lateral distance from the target's vertical axis [m], its
    speed [m/s] and the contact-force magnitude [N] (default: the model's contact force at x)."""
    lay = model.layout
    rel = (x[lay["robot_position"]] - np.asarray(target, dtype=float))[: min(model.n, 3)]
    vel = x[lay["robot_velocity"]][: min(model.n, 3)]
    height = float(rel[-1])
    lateral = float(np.linalg.norm(rel[:-1])) if rel.size > 1 else 0.0
    force = model.contact_force(x, model.theta(target=target)) if contact_force is None else contact_force
    return np.array([height, lateral, float(np.linalg.norm(vel)), float(np.linalg.norm(force[: min(model.n, 3)]))])


def _target_of(phases: TaskPhases, name: str, targets) -> np.ndarray:
    if isinstance(targets, dict):
        return np.asarray(targets[phases[name].target], dtype=float)
    return np.asarray(targets, dtype=float)


def demonstrations_from_trials(
    trials: Sequence[FollowerTrial],
    model: TeleopModel,
    phases: TaskPhases,
    targets: Sequence,
    params: PhaseInferenceParams,
    use_belief: bool = True,
) -> list[Demonstration]:
    """Labelled demonstrations (features at the HSMM rate, ground-truth phase labels) from
    simulated follower trials; ``use_belief`` takes features of the operator's belief mean (what
    the operator knows) rather than of the true state."""
    step = params.decimation(model.params.dt)
    demos = []
    for trial, target in zip(trials, targets):
        rows, labels = [], []
        for k in range(0, len(trial.t), step):
            name = phases.names[trial.phase_index[k]]
            x = trial.belief_means[k] if use_belief else trial.states[k]
            rows.append(phase_features(model, x, _target_of(phases, name, target)))
            labels.append(name)
        demos.append(Demonstration(features=np.array(rows), labels=np.array(labels)))
    return demos


def train_phase_model(demos: Sequence[Demonstration], phases: TaskPhases, params: PhaseInferenceParams,
                      config: HSMMTrainingConfig = HSMMTrainingConfig(covariance_floor=1e-8)) -> HSMM:
    """Supervised HSMM over the task's phases from labelled demonstrations."""
    spec = HSMMSpec(phases=phases.names, d_max=params.d_max, covariance_type=params.covariance_type,
                    duration_family=params.duration_family)
    return fit_supervised(list(demos), spec, config)


class HsmmPhaseSource:
    """Online phase of the follower from an HSMM over belief features, updated every
    ``decimation`` model steps and held in between (clock-free: call :meth:`update` each step).
    Features are taken relative to the target of the phase currently believed."""

    def __init__(self, hsmm: HSMM, model: TeleopModel, phases: TaskPhases, params: PhaseInferenceParams) -> None:
        if tuple(hsmm.phases) != phases.names:
            raise ParameterError(f"HSMM phases {tuple(hsmm.phases)} differ from the task's {phases.names}")
        self.filter = HSMMFilter(hsmm)
        self.model = model
        self.phases = phases
        self.decimation = params.decimation(model.params.dt)
        self._k = 0
        self.phase = hsmm.phases[0]
        self.confidence = 1.0

    def update(self, belief_mean: np.ndarray, targets) -> str:
        """The believed phase after this model step; ``targets`` as in simulate_follower."""
        if self._k % self.decimation == 0:
            target = _target_of(self.phases, self.phase, targets)
            est = self.filter.update(phase_features(self.model, belief_mean, target))
            self.phase, self.confidence = est.phase, est.confidence
        self._k += 1
        return self.phase
