"""Configuration of the Stackelberg leaders (``configs/leader.toml``) as frozen, validated records.

Cost units: every stage cost is a rate (per second) and the horizon sum is
J_l = sum_k gamma^k l_k dt (eq. 4.13 with the step dt made explicit), so J_l does not change
scale with the model rate. Positions in metres, forces in newtons.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path

from teleonudge.models.config import (
    ConfigError,
    ParameterError,
    build,
    load_toml,
    require_choice,
    require_finite,
    require_nonnegative,
    require_positive,
    require_range,
)
from teleonudge.models.vocabulary import ASSIST_FIELDS, Cue, Modality

__all__ = [
    "CostWeights",
    "CandidateGrid",
    "ChoiceRule",
    "ModalityBudget",
    "BudgetConfig",
    "SnapshotFrame",
    "Guards",
    "BilevelConfig",
    "LeaderConfig",
]


@dataclasses.dataclass(frozen=True)
class CostWeights:
    """Weights of the leader's stage cost l_k (eq. 4.13), each per second."""

    task_error: float = 400.0  # on |x_r - r_ref|^2 (robot position to the phase reference) [1/(m^2 s)]
    contact_force: float = 1e-3  # on |F_contact|^2 at the predicted robot pose [1/(N^2 s)]
    belief_variance: float = 1e5  # on the believed robot-position variance [1/(m^2 s)], see variance_lateral
    variance_lateral: float = 0.25  # weight of the variance across the direction to the target, relative to along it [-]
    assist_strength: float = 0.05  # on sum ((theta - theta_base)/span)^2 over ASSIST_FIELDS [1/s]
    cue_cost: float = 0.5  # on the summed cognitive cost of the cues shown (cues.toml) [1/s]
    assist_change: float = 0.02  # one-time, on sum ((theta - theta_now)/span)^2 [-] (not a rate)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            require_nonnegative(f"cost.{f.name}", require_finite(f"cost.{f.name}", getattr(self, f.name)))
        require_range("cost.variance_lateral", self.variance_lateral, 0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class CandidateGrid:
    """The discrete candidate set {(theta_i, phi_i)} (4.1.3): an AssistParams grid around the
    parameters in force (offsets per field, clamped into the safe ranges, duplicates merged)
    times the subsets of ``cues`` (not already shown) of at most ``max_new_cues`` cues."""

    guidance_scale: tuple[float, ...] = (-0.5, 0.0, 0.5)
    workspace_scale: tuple[float, ...] = (-0.5, 0.0, 0.5)
    haptic_resistance_scale: tuple[float, ...] = (0.0, 0.5)
    insertion_helper_gain: tuple[float, ...] = (0.0,)
    layout: str = "product"  # "product" (all combinations) or "star" (one field changed at a time)
    cues: tuple[str, ...] = ("distance", "alignment_linear")
    max_new_cues: int = 2

    def __post_init__(self) -> None:
        for name in ASSIST_FIELDS:
            offs = tuple(float(v) for v in getattr(self, name))
            if not offs:
                raise ParameterError(f"candidates.{name} needs at least one offset (0.0 keeps the value)")
            for i, v in enumerate(offs):
                require_finite(f"candidates.{name}[{i}]", v)
            if 0.0 not in offs:
                raise ParameterError(f"candidates.{name} must contain 0.0 (the 'no change' offset)")
            object.__setattr__(self, name, offs)
        require_choice("candidates.layout", self.layout, ("product", "star"))
        allowed = sorted(c.value for c in Cue)
        for c in self.cues:
            if c not in allowed:
                raise ParameterError(f"candidates.cues: unknown cue {c!r}; allowed: {allowed}")
        if len(set(self.cues)) != len(self.cues):
            raise ParameterError(f"candidates.cues has duplicates: {list(self.cues)}")
        object.__setattr__(self, "cues", tuple(self.cues))
        if isinstance(self.max_new_cues, bool) or not isinstance(self.max_new_cues, int):
            raise ParameterError(f"candidates.max_new_cues must be an integer, got {self.max_new_cues!r}")
        require_range("candidates.max_new_cues", self.max_new_cues, 0, 10)

    def offsets(self, name: str) -> tuple[float, ...]:
        return getattr(self, name)


@dataclasses.dataclass(frozen=True)
class ChoiceRule:
    """Issue the argmin (eq. 4.14) only if it beats the baseline (no change) by both margins."""

    min_improvement: float = 0.01  # J_baseline - J_best [cost units]
    min_relative_improvement: float = 0.0  # (J_baseline - J_best) / J_baseline [-]

    def __post_init__(self) -> None:
        require_nonnegative("choice.min_improvement", require_finite("choice.min_improvement", self.min_improvement))
        require_range("choice.min_relative_improvement", self.min_relative_improvement, 0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class ModalityBudget:
    """Leaky-bucket cognitive-cost budget of one modality and its cool-down (as in 4.3.5)."""

    capacity: float = 1.5  # [cost units]
    refill_rate: float = 0.1  # [cost units / s]
    cooldown: float = 2.0  # no new cue on this modality for this long after one [s]

    def __post_init__(self) -> None:
        require_positive("budgets.capacity", require_finite("budgets.capacity", self.capacity))
        require_nonnegative("budgets.refill_rate", require_finite("budgets.refill_rate", self.refill_rate))
        require_nonnegative("budgets.cooldown", require_finite("budgets.cooldown", self.cooldown))


@dataclasses.dataclass(frozen=True)
class BudgetConfig:
    """Budgets and cool-downs of the leader's own ledger (:mod:`teleonudge.leader.budget`)."""

    modalities: Mapping[str, ModalityBudget] = dataclasses.field(
        default_factory=lambda: {"visual": ModalityBudget(), "audio": ModalityBudget()}
    )
    repeat_cooldown: float = 6.0  # the same cue is not issued again within [s]
    cue_duration: float = 3.0  # how long an issued cue stays on display [s]
    c_max: float = 1.5  # total cost of the cues on display at once [cost units]
    assist_cooldowns: Mapping[str, float] = dataclasses.field(default_factory=dict)  # field -> [s]

    def __post_init__(self) -> None:
        mods = sorted(m.value for m in Modality)
        bad = sorted(set(self.modalities) - set(mods))
        if bad:
            raise ParameterError(f"budgets: unknown modality {bad}; allowed: {mods}")
        missing = sorted(set(mods) - set(self.modalities))
        if missing:
            raise ParameterError(f"budgets: missing modality budget(s) {missing}")
        require_nonnegative("budgets.repeat_cooldown", require_finite("budgets.repeat_cooldown", self.repeat_cooldown))
        require_positive("budgets.cue_duration", require_finite("budgets.cue_duration", self.cue_duration))
        require_positive("budgets.c_max", require_finite("budgets.c_max", self.c_max))
        bad = sorted(set(self.assist_cooldowns) - set(ASSIST_FIELDS))
        if bad:
            raise ParameterError(f"budgets.assist_cooldowns: unknown field(s) {bad}; allowed: {list(ASSIST_FIELDS)}")
        for k, v in self.assist_cooldowns.items():
            require_nonnegative(f"budgets.assist_cooldowns.{k}", require_finite(f"budgets.assist_cooldowns.{k}", v))
        object.__setattr__(self, "modalities", dict(self.modalities))
        object.__setattr__(self, "assist_cooldowns", dict(self.assist_cooldowns))


@dataclasses.dataclass(frozen=True)
class SnapshotFrame:
    """Where the robot base {B} of the model sits in the snapshot's world frame {W}."""

    base_position: tuple[float, float, float] = (0.0, 0.0, 0.0)  # p_WB [m]
    base_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # R_WB as roll-pitch-yaw [deg]
    max_tracker_gap: float = 2.0  # longest belief-covariance propagation between decisions [s]

    def __post_init__(self) -> None:
        for i, v in enumerate(self.base_position):
            require_finite(f"snapshot.base_position[{i}]", v)
        for i, v in enumerate(self.base_rpy_deg):
            require_finite(f"snapshot.base_rpy_deg[{i}]", v)
        require_positive("snapshot.max_tracker_gap", self.max_tracker_gap)


@dataclasses.dataclass(frozen=True)
class Guards:
    """Where the leader's free-space prediction is not to be trusted (4.2, first limitation:
    the model of the follower is wrong in ways it cannot see). Candidates these rules reject
    are listed with the rule in the diagnostics, like budget and cool-down rejections."""

    # a workspace-scale change moves the commanded robot pose at once by |ds_ws| |x_h| (the
    # mapping is not re-anchored); the free-space model scores the jump as free motion, and
    # into contact it jams (the insertion of the plant: +0.5 at |x_h| = 42 mm moved the peg
    # 21 mm into the hole's rim). Larger jumps are rejected [m]
    max_command_jump: float = 0.01
    # with the contact force |F_contact| of the snapshot at or above this, no assistance
    # change is issued (the prediction has no contact dynamics; cues still are) [N]
    contact_force_gate: float = 5.0
    # a snapshot whose robot pose is further than this from where the model's mapping puts it,
    # |x_r - (s_ws R_BH x_h + p_BH)|, is in another frame (a wrong [leader.snapshot] frame, a
    # mapping re-anchored far away): no decision. The robot's tracking lag alone reaches
    # ~0.15 m at 1 m/s in the model-level gearbox (impedance + delay), a few mm at rest [m]
    max_mapping_residual: float = 0.25

    def __post_init__(self) -> None:
        for name in ("max_command_jump", "contact_force_gate", "max_mapping_residual"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
                raise ParameterError(f"guards.{name} must be a number (inf disables the rule), got {v!r}")
            if not v > 0.0:
                raise ParameterError(f"guards.{name} must be > 0 (inf disables the rule), got {v!r}")
            object.__setattr__(self, name, float(v))


@dataclasses.dataclass(frozen=True)
class BilevelConfig:
    """The continuous bilevel leader (eq. 4.2): a piecewise-constant AssistParams trajectory of
    ``segments`` pieces over the horizon, solved by IPOPT."""

    segments: int = 4
    max_iter: int = 40
    tol: float = 1e-5  # IPOPT tol (central differences carry ~1e-9 relative noise)
    fd_step: float = 1e-4  # central-difference step in units of each field's safe-range span
    optimise: tuple[str, ...] = ("guidance_scale", "workspace_scale", "haptic_resistance_scale")

    def __post_init__(self) -> None:
        for name in ("segments", "max_iter"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ParameterError(f"bilevel.{name} must be an integer, got {v!r}")
        require_range("bilevel.segments", self.segments, 1, 100)
        require_range("bilevel.max_iter", self.max_iter, 1, 10000)
        require_positive("bilevel.tol", self.tol)
        require_range("bilevel.fd_step", self.fd_step, 1e-9, 1e-1)
        bad = sorted(set(self.optimise) - set(ASSIST_FIELDS))
        if bad or not self.optimise:
            raise ParameterError(f"bilevel.optimise: {list(self.optimise)}; allowed: non-empty subset of {list(ASSIST_FIELDS)}")
        object.__setattr__(self, "optimise", tuple(self.optimise))


@dataclasses.dataclass(frozen=True)
class LeaderConfig:
    """Everything the receding-horizon leader (eqs. 4.13-4.14) and the bilevel leader need."""

    horizon: int = 100  # H [model steps]
    discount: float = 0.995  # gamma per model step
    nudge_duration: float = 2.0  # Nudge.duration of an issued decision [s]
    engine: str = "auto"  # rollout engine: "numpy", "numba" or "auto" (numba if importable)
    cost: CostWeights = dataclasses.field(default_factory=CostWeights)
    candidates: CandidateGrid = dataclasses.field(default_factory=CandidateGrid)
    choice: ChoiceRule = dataclasses.field(default_factory=ChoiceRule)
    budgets: BudgetConfig = dataclasses.field(default_factory=BudgetConfig)
    snapshot: SnapshotFrame = dataclasses.field(default_factory=SnapshotFrame)
    guards: Guards = dataclasses.field(default_factory=Guards)
    bilevel: BilevelConfig = dataclasses.field(default_factory=BilevelConfig)

    def __post_init__(self) -> None:
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int):
            raise ParameterError(f"horizon must be an integer number of steps, got {self.horizon!r}")
        require_range("horizon", self.horizon, 1, 100000)
        require_range("discount", require_finite("discount", self.discount), 0.0, 1.0, lo_open=True)
        require_positive("nudge_duration", require_finite("nudge_duration", self.nudge_duration))
        require_choice("engine", self.engine, ("auto", "numpy", "numba"))

    @classmethod
    def from_config(cls, source: str | Path = "leader", section: str = "leader") -> LeaderConfig:
        data = load_toml(source)
        if section not in data:
            raise ConfigError(f"section [{section}] not found in config {str(source)!r}")
        return build(cls, data[section], f"{source} [{section}]")

    @classmethod
    def default(cls) -> LeaderConfig:
        return cls.from_config("leader")

    def discount_weights(self) -> list[float]:
        """gamma^k for k = 0..H."""
        return [self.discount**k for k in range(self.horizon + 1)]

