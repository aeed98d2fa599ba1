"""Simulated participants: the follower operator with individual, bounded-rational traits.

Thesis 2.3.2 (bounded rationality: satisficing, habits, limited attention) and 4.2 (what the
Stackelberg follower model gets wrong about people: they ignore subtle parameter changes,
overreact to others, adapt over time, overlook cues) become knobs of a frozen
:class:`ParticipantTraits` record, drawn per participant from a seeded
``numpy.random.Generator`` (:func:`draw_participants`):

=========================== ================================================================
trait                        effect in a trial
=========================== ================================================================
reaction_delay [s]           delay between belief and applied force (follower OperatorParams)
motor_noise_std [N],         constant and signal-dependent motor noise
motor_noise_fraction [-]
max_force [N]                largest force per axis
perception_noise_scale [-]   the world's observation noise std is this times what the
                             participant's internal model assumes (miscalibrated perception)
attention [-]                P(a shown cue is noticed); an unnoticed cue carries no
                             information and prompts no reaction
compliance [-]               P(a noticed suggestion or warning is followed)
habitual_order               the participant's own gearbox assembly order (admissible)
planner_adherence [-]        P(choosing the planner's next part rather than the habit)
slip_probability [-]         P(choosing a random unplaced part, possibly inadmissible)
parameter_change_threshold   a parameter change smaller than this fraction of its safe range
                             goes unnoticed (the internal model keeps the old value)
parameter_reaction_gain [-]  a noticed change is perceived this many times as large
                             (> 1 over-reacts, < 1 under-reacts)
preferred_workspace_scale    s_ws chosen in modes with manual adjustment
learning [-]                 fraction of extra delay, extra motor noise and slips shed over
                             the session (saturating in the trial index)
fatigue [-/trial]            fractional growth of motor noise per trial
=========================== ================================================================

Every trait has a *model-matched* value — the participant identical to the leader's follower
model: the follower's :class:`~teleonudge.follower.operator.OperatorParams` defaults, perfect
perception calibration, attention and compliance, the planner's order without slips, every
parameter change perceived exactly, no learning and no fatigue (:func:`model_matched`). A
population's mismatch level scales every deviation from it (0 = model-matched).

**Workload proxy.** :class:`WorkloadConfig` documents the model workload proxy, a model
quantity in [0, 1] computed from a simulated participant's logged state
(:func:`teleonudge.studies.metrics.workload_proxy`); it is labelled
:data:`WORKLOAD_PROXY_LABEL` everywhere and is never a NASA-TLX score.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from teleonudge.follower.operator import OperatorParams
from teleonudge.models.config import ConfigError, ParameterError, build, load_toml, require_positive, require_range
from teleonudge.models.vocabulary import ASSIST_FIELDS, AssistParams, AssistRanges

__all__ = [
    "WORKLOAD_PROXY_LABEL",
    "ParticipantTraits",
    "GammaDeviation",
    "LogNormalDeviation",
    "BetaDeviation",
    "PopulationConfig",
    "LearningConfig",
    "WorkloadConfig",
    "StudyPopulation",
    "load_population",
    "model_matched",
    "draw_participants",
    "random_admissible_order",
    "perceive_assist",
    "choose_part",
    "TrialCondition",
    "trial_condition",
]

#: How the workload proxy is labelled in every table, figure and report.
WORKLOAD_PROXY_LABEL = "model workload proxy (model quantity, not NASA-TLX)"

_PROBABILITY_TRAITS = ("attention", "compliance", "planner_adherence", "slip_probability",
                       "parameter_change_threshold", "learning", "fatigue")


@dataclasses.dataclass(frozen=True)
class ParticipantTraits:
    """One simulated participant (see the module docstring for every field's meaning)."""

    participant_id: str
    reaction_delay: float = 0.0  # [s]
    motor_noise_std: float = 0.2  # [N]
    motor_noise_fraction: float = 0.05  # [-]
    max_force: float = 15.0  # [N]
    perception_noise_scale: float = 1.0  # [-]
    attention: float = 1.0  # [-]
    compliance: float = 1.0  # [-]
    habitual_order: tuple[str, ...] = ()  # gearbox parts; () = the planner's order
    planner_adherence: float = 1.0  # [-]
    slip_probability: float = 0.0  # [-]
    parameter_change_threshold: float = 0.0  # [fraction of the safe range]
    parameter_reaction_gain: float = 1.0  # [-]
    preferred_workspace_scale: float | None = None  # [m/m]; None = the base s_ws
    learning: float = 0.0  # [-]
    fatigue: float = 0.0  # [-/trial]
    mismatch: float = 0.0  # the population mismatch level this participant was drawn at

    def __post_init__(self) -> None:
        if not self.participant_id or not isinstance(self.participant_id, str):
            raise ParameterError(f"participant_id must be a non-empty string, got {self.participant_id!r}")
        require_range("reaction_delay", self.reaction_delay, 0.0, 2.0)
        require_range("motor_noise_std", self.motor_noise_std, 0.0, 20.0)
        require_range("motor_noise_fraction", self.motor_noise_fraction, 0.0, 2.0)
        require_positive("max_force", self.max_force)
        require_positive("perception_noise_scale", self.perception_noise_scale)
        for name in _PROBABILITY_TRAITS:
            require_range(name, getattr(self, name), 0.0, 1.0)
        require_positive("parameter_reaction_gain", self.parameter_reaction_gain)
        if self.preferred_workspace_scale is not None:
            require_positive("preferred_workspace_scale", self.preferred_workspace_scale)
        require_range("mismatch", self.mismatch, 0.0, math.inf)
        if len(set(self.habitual_order)) != len(self.habitual_order):
            raise ParameterError(f"habitual_order has repeated parts: {list(self.habitual_order)}")
        object.__setattr__(self, "habitual_order", tuple(self.habitual_order))

    @property
    def is_model_matched(self) -> bool:
        ref = model_matched(self.participant_id, self.habitual_order)
        return dataclasses.replace(self, mismatch=0.0) == ref

    def as_dict(self) -> dict:
        # the fields are scalars, None and a tuple of strings: dataclasses.asdict's recursive deep
        # copy would return the same values, slower (it runs once per trial's start record)
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


# --------------------------------------------------------------------------------------------
# population
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class GammaDeviation:
    """Additive deviation d ~ Gamma(shape, scale) >= 0."""

    shape: float = 2.0
    scale: float = 0.1

    def __post_init__(self) -> None:
        require_positive("shape", self.shape)
        require_positive("scale", self.scale)

    def draw(self, rng: np.random.Generator) -> float:
        return float(rng.gamma(self.shape, self.scale))


@dataclasses.dataclass(frozen=True)
class LogNormalDeviation:
    """Multiplicative deviation exp(sigma z), z ~ N(0, 1); returns z (scaled by the caller)."""

    sigma: float = 0.3

    def __post_init__(self) -> None:
        require_range("sigma", self.sigma, 0.0, 5.0)

    def draw(self, rng: np.random.Generator) -> float:
        return float(self.sigma * rng.standard_normal())


@dataclasses.dataclass(frozen=True)
class BetaDeviation:
    """Probability deviation d ~ Beta(a, b) in [0, 1]."""

    a: float = 2.0
    b: float = 5.0

    def __post_init__(self) -> None:
        require_positive("a", self.a)
        require_positive("b", self.b)

    def draw(self, rng: np.random.Generator) -> float:
        return float(rng.beta(self.a, self.b))


@dataclasses.dataclass(frozen=True)
class PopulationConfig:
    """Distributions of the deviations from the model-matched participant."""

    mismatch: float = 1.0
    reaction_delay: GammaDeviation = GammaDeviation(4.0, 0.02)
    motor_noise_std: GammaDeviation = GammaDeviation(2.0, 0.15)
    motor_noise_fraction: GammaDeviation = GammaDeviation(2.0, 0.03)
    perception_noise_scale: LogNormalDeviation = LogNormalDeviation(0.5)
    max_force: LogNormalDeviation = LogNormalDeviation(0.2)
    parameter_reaction_gain: LogNormalDeviation = LogNormalDeviation(0.6)
    preferred_workspace_scale: LogNormalDeviation = LogNormalDeviation(0.25)
    attention: BetaDeviation = BetaDeviation(2.0, 6.0)
    compliance: BetaDeviation = BetaDeviation(2.0, 4.0)
    slip_probability: BetaDeviation = BetaDeviation(1.5, 10.0)
    planner_adherence: BetaDeviation = BetaDeviation(2.0, 3.0)
    parameter_change_threshold: BetaDeviation = BetaDeviation(2.0, 8.0)
    learning: BetaDeviation = BetaDeviation(2.0, 5.0)
    fatigue: BetaDeviation = BetaDeviation(1.5, 60.0)

    def __post_init__(self) -> None:
        require_range("population.mismatch", self.mismatch, 0.0, 10.0)


@dataclasses.dataclass(frozen=True)
class LearningConfig:
    time_constant_trials: float = 8.0  # learning saturates as 1 - exp(-trial / this)

    def __post_init__(self) -> None:
        require_positive("learning.time_constant_trials", self.time_constant_trials)


@dataclasses.dataclass(frozen=True)
class WorkloadConfig:
    """Weights and scales of the model workload proxy (a model quantity, not NASA-TLX):

    W = w_effort mean(|u_h| / max_force) + w_cues min(1, cue_cost_rate / cue_cost_rate_ref)
        + w_uncertainty mean(sigma / (sigma + sigma_ref)) + w_time completion_time / time_limit
    """

    w_effort: float = 0.35
    w_cues: float = 0.2
    w_uncertainty: float = 0.25
    w_time: float = 0.2
    cue_cost_rate_ref: float = 0.3  # [cost units / s]
    sigma_ref: float = 0.005  # [m]

    def __post_init__(self) -> None:
        weights = [self.w_effort, self.w_cues, self.w_uncertainty, self.w_time]
        for name, w in zip(("w_effort", "w_cues", "w_uncertainty", "w_time"), weights):
            require_range(f"workload.{name}", w, 0.0, 1.0)
        if not math.isclose(sum(weights), 1.0, abs_tol=1e-9):
            raise ParameterError(f"workload weights must sum to 1 (the proxy lies in [0, 1]), sum to {sum(weights)}")
        require_positive("workload.cue_cost_rate_ref", self.cue_cost_rate_ref)
        require_positive("workload.sigma_ref", self.sigma_ref)


@dataclasses.dataclass(frozen=True)
class StudyPopulation:
    population: PopulationConfig = PopulationConfig()
    learning: LearningConfig = LearningConfig()
    workload: WorkloadConfig = WorkloadConfig()


def load_population(source: str | Path = "studies/participants") -> StudyPopulation:
    """``configs/studies/participants.toml`` (or a path) as a validated record."""
    data = load_toml(source)
    extra = sorted(set(data) - {"population", "learning", "workload"})
    if extra:
        raise ConfigError(f"{source}: unknown section(s) {extra}; allowed: ['learning', 'population', 'workload']")
    return build(StudyPopulation, data, str(source))


def model_matched(participant_id: str = "matched", habitual_order: Sequence[str] = ()) -> ParticipantTraits:
    """The participant identical to the leader's follower model (OperatorParams defaults,
    no bounded-rationality effects)."""
    op = OperatorParams()
    return ParticipantTraits(
        participant_id=participant_id,
        reaction_delay=op.reaction_delay,
        motor_noise_std=op.motor_noise_std,
        motor_noise_fraction=op.motor_noise_fraction,
        max_force=op.max_force,
        habitual_order=tuple(habitual_order),
    )


def random_admissible_order(parts: Sequence[str], predecessors: Mapping[str, frozenset[str]],
                            rng: np.random.Generator) -> tuple[str, ...]:
    """A uniformly chosen next admissible part at every step: a random linear extension of
    the precedence constraints (every prefix is admissible)."""
    placed: list[str] = []
    left = list(parts)
    while left:
        options = [p for p in left if set(predecessors.get(p, ())) <= set(placed)]
        if not options:
            raise ParameterError(f"precedence constraints leave no admissible part among {left}")
        pick = options[int(rng.integers(len(options)))]
        placed.append(pick)
        left.remove(pick)
    return tuple(placed)


def draw_participants(
    n: int,
    rng: np.random.Generator,
    population: PopulationConfig | None = None,
    mismatch: float | None = None,
    gearbox_parts: Sequence[str] = (),
    predecessors: Mapping[str, frozenset[str]] | None = None,
    planner_order: Sequence[str] = (),
    dt: float = 0.01,
    prefix: str = "P",
) -> tuple[ParticipantTraits, ...]:
    """Draw ``n`` participants (ids ``P01``, ``P02``, ...). Every deviation is drawn for every
    participant in a fixed order, whatever the mismatch level, so the same seed gives the same
    people at every level (scaled). ``reaction_delay`` is rounded to whole steps of ``dt``."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ParameterError(f"number of participants must be an integer >= 1, got {n!r}")
    if not isinstance(rng, np.random.Generator):
        raise ParameterError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    pop = population or PopulationConfig()
    m = pop.mismatch if mismatch is None else require_range("mismatch", mismatch, 0.0, 10.0)
    matched = model_matched()
    out = []
    width = max(2, len(str(n)))
    for i in range(n):
        d = {name: getattr(pop, name).draw(rng) for name in (
            "reaction_delay", "motor_noise_std", "motor_noise_fraction", "perception_noise_scale", "max_force",
            "parameter_reaction_gain", "preferred_workspace_scale", "attention", "compliance", "slip_probability",
            "planner_adherence", "parameter_change_threshold", "learning", "fatigue")}
        habit = random_admissible_order(gearbox_parts, predecessors or {}, rng) if gearbox_parts else ()
        if m == 0.0:
            habit = tuple(planner_order) if planner_order else habit
        delay = matched.reaction_delay + m * d["reaction_delay"]
        delay = round(delay / dt) * dt
        prob = lambda x: float(min(1.0, max(0.0, x)))  # noqa: E731
        out.append(ParticipantTraits(
            participant_id=f"{prefix}{i + 1:0{width}d}",
            reaction_delay=min(delay, 2.0),
            motor_noise_std=matched.motor_noise_std + m * d["motor_noise_std"],
            motor_noise_fraction=min(2.0, matched.motor_noise_fraction + m * d["motor_noise_fraction"]),
            max_force=matched.max_force * math.exp(m * d["max_force"]),
            perception_noise_scale=math.exp(m * d["perception_noise_scale"]),
            attention=prob(1.0 - m * d["attention"]),
            compliance=prob(1.0 - m * d["compliance"]),
            habitual_order=habit,
            planner_adherence=prob(1.0 - m * d["planner_adherence"]),
            slip_probability=prob(m * d["slip_probability"]),
            parameter_change_threshold=prob(m * d["parameter_change_threshold"]),
            parameter_reaction_gain=math.exp(m * d["parameter_reaction_gain"]),
            preferred_workspace_scale=None if m == 0.0 else _preferred_scale(m * d["preferred_workspace_scale"]),
            learning=prob(m * d["learning"]),
            fatigue=prob(m * d["fatigue"]),
            mismatch=m,
        ))
    return tuple(out)


def _preferred_scale(log_factor: float) -> float:
    """The base s_ws times exp(log_factor), clamped into its safe range."""
    base = AssistParams.base()
    lo, hi = base.ranges.workspace_scale
    return float(min(hi, max(lo, base.workspace_scale * math.exp(log_factor))))


# --------------------------------------------------------------------------------------------
# behaviour within a trial (pure functions of the traits and a Generator)
# --------------------------------------------------------------------------------------------


def perceive_assist(perceived: AssistParams, previous: AssistParams, actual: AssistParams,
                    traits: ParticipantTraits, ranges: AssistRanges | None = None) -> AssistParams:
    """The participant's internal value of the dynamic parameters after the actual ones changed
    from ``previous`` to ``actual`` (4.2), per field: a change smaller than
    ``parameter_change_threshold`` of the safe range, that also leaves the perceived value
    within that threshold of the actual one, goes unnoticed (the internal value stays); a
    noticed change delta is perceived as ``parameter_reaction_gain`` times its size, i.e. the
    internal value becomes ``actual + (gain - 1) delta`` (clamped into the safe range). The
    model-matched participant (threshold 0, gain 1) always perceives ``actual`` exactly."""
    ranges = ranges or AssistRanges.default()
    values = {}
    for name in ASSIST_FIELDS:
        lo, hi = getattr(ranges, name)
        p, old, new = getattr(perceived, name), getattr(previous, name), getattr(actual, name)
        if new == old:
            values[name] = p
            continue
        delta = new - old
        limit = traits.parameter_change_threshold * (hi - lo)
        if abs(delta) <= limit and abs(new - p) <= limit:
            values[name] = p
        else:
            values[name] = new + (traits.parameter_reaction_gain - 1.0) * delta
    params, _ = AssistParams.clamped(values, ranges)
    return params


def choose_part(
    unplaced: Sequence[str],
    admissible: frozenset[str],
    planner_next: str | None,
    traits: ParticipantTraits,
    slip_probability: float,
    rng: np.random.Generator,
) -> tuple[str, str]:
    """The part the participant goes for next and why: ``"slip"`` (a uniformly random
    unplaced part, possibly inadmissible), ``"planner"`` (the planner's next part, with
    probability ``planner_adherence``) or ``"habit"`` (the first unplaced part of the habitual
    order that is admissible; the planner's part if there is no habit)."""
    if not unplaced:
        raise ParameterError("choose_part: nothing left to place")
    u = rng.random(2)
    if u[0] < slip_probability:
        return unplaced[int(rng.integers(len(unplaced)))], "slip"
    if planner_next is not None and u[1] < traits.planner_adherence:
        return planner_next, "planner"
    for p in traits.habitual_order:
        if p in unplaced and p in admissible:
            return p, "habit"
    if planner_next is not None:
        return planner_next, "planner"
    options = [p for p in unplaced if p in admissible] or list(unplaced)
    return options[0], "habit"


@dataclasses.dataclass(frozen=True)
class TrialCondition:
    """A participant's effective state in one trial (learning and fatigue applied)."""

    operator: OperatorParams
    slip_probability: float
    trial_number: int


def trial_condition(traits: ParticipantTraits, trial_number: int, dt: float,
                    learning: LearningConfig = LearningConfig()) -> TrialCondition:
    """Traits after ``trial_number`` earlier trials: a ``learning`` fraction of the extra
    reaction delay, extra motor noise and slip probability (above the model-matched values)
    is shed as 1 - exp(-trial / time_constant); motor noise grows by ``fatigue`` per trial."""
    if trial_number < 0:
        raise ParameterError(f"trial_number must be >= 0, got {trial_number}")
    matched = OperatorParams()
    keep = 1.0 - traits.learning * (1.0 - math.exp(-trial_number / learning.time_constant_trials))
    tired = 1.0 + traits.fatigue * trial_number
    delay = matched.reaction_delay + keep * (traits.reaction_delay - matched.reaction_delay)
    delay = round(delay / dt) * dt
    noise = (matched.motor_noise_std + keep * (traits.motor_noise_std - matched.motor_noise_std)) * tired
    frac = (matched.motor_noise_fraction + keep * (traits.motor_noise_fraction - matched.motor_noise_fraction)) * tired
    op = OperatorParams(
        reaction_delay=delay,
        motor_noise_std=noise,
        motor_noise_fraction=frac,
        max_force=traits.max_force,
        prior_position_std=matched.prior_position_std,
        prior_velocity_std=matched.prior_velocity_std,
        uncertainty_scaling=matched.uncertainty_scaling,
    )
    return TrialCondition(operator=op, slip_probability=keep * traits.slip_probability, trial_number=trial_number)
