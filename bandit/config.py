"""Configuration of the bandit recommender (``configs/bandit.toml``) as frozen, validated records.

The cue catalogue (modalities, cognitive costs) is *not* here: it is ``configs/cues.toml``
(:class:`teleonudge.models.vocabulary.CueCatalogue`); the safe ranges of the dynamic
parameters are ``configs/assist.toml``. This file holds what only the bandit needs: feature
orders and scales, filter time constants, phase-dependent action sets, cool-downs, budgets,
C_max per phase, priority weights, the issue threshold and the reward weights.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from teleonudge.models.config import (
    ConfigError,
    ParameterError,
    build,
    load_toml,
    require_finite,
    require_nonnegative,
    require_positive,
    require_range,
)
from teleonudge.models.vocabulary import ASSIST_FIELDS, Cue, Modality

from .lints import LinTSParams

__all__ = [
    "DYNAMIC_FEATURES",
    "INFO_FEATURES",
    "DYNAMIC_PARAMETERS",
    "DynamicScales",
    "DynamicReward",
    "DynamicAction",
    "DynamicPhase",
    "DynamicConfig",
    "InfoScales",
    "InfoReward",
    "ModalityBudget",
    "InfoPhase",
    "InfoConfig",
    "HeuristicConfig",
    "RuntimeConfig",
    "OPEParams",
    "BanditConfig",
]

#: Features the dynamic-assistance bandit can use (thesis 4.3.4); ``bias`` is the constant 1.
DYNAMIC_FEATURES: tuple[str, ...] = (
    "bias",
    "dist_n",
    "prog_n",
    "prog_dot_n",
    "reachability",
    "room_handle",
    "effort_n",
)

#: Features the informational bandit can use (thesis 4.3.5).
INFO_FEATURES: tuple[str, ...] = (
    "bias",
    "speed_n",
    "force_n",
    "torque_n",
    "dist_n",
    "orient_err_n",
    "handle_margin",
    "intent_conf",
    "intent_entropy_n",
    "intent_is_planner",
    "intent_admissible",
    "has_planner_next",
    "suboptimality_n",
    "budget_visual_n",
    "budget_audio_n",
    "cue_load_n",
)

#: The dynamic parameters the bandit moves (s_g, s_ws, s_hap); each is its own cool-down group.
DYNAMIC_PARAMETERS: tuple[str, ...] = ASSIST_FIELDS[:3]


def _check_features(field: str, names: tuple[str, ...], allowed: tuple[str, ...]) -> None:
    if not names:
        raise ParameterError(f"{field} must list at least one feature; allowed: {list(allowed)}")
    bad = [n for n in names if n not in allowed]
    if bad:
        raise ParameterError(f"{field}: unknown feature(s) {bad}; allowed: {list(allowed)}")
    if len(set(names)) != len(names):
        raise ParameterError(f"{field}: features must be unique, got {list(names)}")


def _check_taus(field: str, taus: Mapping[str, float], known: tuple[str, ...]) -> None:
    # filters may be set for any known feature, used in x or not: the dynamic reward
    # (eq. 4.33) uses the filtered prog_n, prog_dot_n and effort_n either way
    bad = sorted(set(taus) - set(known) | ({"bias"} & set(taus)))
    if bad:
        raise ParameterError(f"{field}: no such filtered feature(s) {bad}; allowed: {[k for k in known if k != 'bias']}")
    for k, v in taus.items():
        require_nonnegative(f"{field}.{k}", v)


# --------------------------------------------------------------------------------------------
# dynamic assistance (4.3.4)
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DynamicScales:
    """Normalisation scales of the dynamic features."""

    saturation_distance: float = 0.30  # d_r^max: dist_n = min(1, ||x_ee - x_target|| / d_r^max) [m]
    speed_scale: float = 0.25  # end-effector speed towards the target giving prog_n = 1 [m/s]
    progress_rate_scale: float = 2.0  # rate of change of prog_n giving prog_dot_n = 1 [1/s]
    effort_saturation: float = 15.0  # f^max: effort_n = min(1, ||f_hap|| / f^max) [N]
    handle_radius: float = 0.08  # handle travel from centre to device limit [m]
    min_distance: float = 0.005  # distance below which the target counts as reached [m]

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            require_positive(f"dynamic.scales.{f.name}", getattr(self, f.name))


@dataclasses.dataclass(frozen=True)
class DynamicReward:
    """Eq. 4.33: r = w_p prog_n - w_o |prog_dot_n| - w_e effort_n, clipped."""

    progress_weight: float = 1.0  # w_p [-]
    oscillation_weight: float = 0.5  # w_o [-]
    effort_weight: float = 0.3  # w_e [-]
    clip: tuple[float, float] = (-1.0, 1.0)

    def __post_init__(self) -> None:
        for name in ("progress_weight", "oscillation_weight", "effort_weight"):
            require_positive(f"dynamic.reward.{name}", getattr(self, name))
        lo, hi = (require_finite("dynamic.reward.clip", c) for c in self.clip)
        if not lo < hi:
            raise ParameterError(f"dynamic.reward.clip = {self.clip} must have lo < hi")


@dataclasses.dataclass(frozen=True)
class DynamicAction:
    """One discrete dynamic action: additive changes to s_g / s_ws / s_hap around the
    parameters in force (an empty change is the 'hold' action)."""

    name: str
    delta: Mapping[str, float]

    def __post_init__(self) -> None:
        bad = sorted(set(self.delta) - set(DYNAMIC_PARAMETERS))
        if bad:
            raise ParameterError(f"dynamic action {self.name!r}: unknown parameter(s) {bad}; allowed: {list(DYNAMIC_PARAMETERS)}")
        for k, v in self.delta.items():
            require_finite(f"dynamic action {self.name!r}.{k}", v)

    @property
    def groups(self) -> frozenset[str]:
        """The parameter groups this action changes (cool-down bookkeeping)."""
        return frozenset(k for k, v in self.delta.items() if v != 0.0)


@dataclasses.dataclass(frozen=True)
class DynamicPhase:
    """The action set of one task phase."""

    actions: tuple[DynamicAction, ...]

    def __post_init__(self) -> None:
        names = [a.name for a in self.actions]
        if not names:
            raise ParameterError("a dynamic phase needs at least one action")
        if len(set(names)) != len(names):
            raise ParameterError(f"dynamic action names must be unique, got {names}")
        if not any(not a.groups for a in self.actions):
            raise ParameterError(f"dynamic phase actions {names} need a 'hold' action (no change) to fall back on")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.actions)


@dataclasses.dataclass(frozen=True)
class DynamicConfig:
    features: tuple[str, ...] = DYNAMIC_FEATURES
    filters: Mapping[str, float] = dataclasses.field(default_factory=dict)  # feature -> tau [s]
    scales: DynamicScales = dataclasses.field(default_factory=DynamicScales)
    reward: DynamicReward = dataclasses.field(default_factory=DynamicReward)
    episode_duration: float = 2.0  # Delta t_episode [s]
    cooldowns: Mapping[str, float] = dataclasses.field(default_factory=dict)  # parameter -> [s]
    phases: Mapping[str, DynamicPhase] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        _check_features("dynamic.features", self.features, DYNAMIC_FEATURES)
        _check_taus("dynamic.filters", self.filters, DYNAMIC_FEATURES)
        require_positive("dynamic.episode_duration", self.episode_duration)
        bad = sorted(set(self.cooldowns) - set(DYNAMIC_PARAMETERS))
        if bad:
            raise ParameterError(f"dynamic.cooldowns: unknown parameter(s) {bad}; allowed: {list(DYNAMIC_PARAMETERS)}")
        for k, v in self.cooldowns.items():
            require_nonnegative(f"dynamic.cooldowns.{k}", v)
        if not self.phases:
            raise ParameterError("dynamic.phases must configure at least one phase")

    def cooldown(self, group: str) -> float:
        return float(self.cooldowns.get(group, 0.0))


# --------------------------------------------------------------------------------------------
# informational (4.3.5)
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class InfoScales:
    speed: float = 0.30  # end-effector speed giving speed_n = 1 [m/s]
    force: float = 20.0  # contact force giving force_n = 1 [N]
    torque: float = 2.0  # contact torque giving torque_n = 1 [N m]
    distance: float = 0.30  # distance to target giving dist_n = 1 [m]
    suboptimality: float = 0.30  # plan cost difference giving suboptimality_n = 1 [m]

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            require_positive(f"info.scales.{f.name}", getattr(self, f.name))


@dataclasses.dataclass(frozen=True)
class InfoReward:
    """Event-based rewards of 4.3.5 (each in reward units; the total is clipped to ``clip``)."""

    window: float = 3.0  # how long after a cue its effects are credited to it [s]
    prevented: float = 1.0  # an admissible_warning was followed by no inadmissible attempt
    attempted_anyway: float = -0.5  # an inadmissible attempt happened despite the warning
    followed: float = 0.8  # a target_highlight reduced the detour cost (scaled by the reduction)
    corrected: float = 0.6  # a speed/force/torque warning was followed by the value falling below its threshold
    preceded_success: float = 0.3  # an indicator cue preceded a grasp/place/insertion/success
    distraction: float = -0.4  # a cue under high workload with no improvement
    workload_threshold: float = 0.7  # workload proxy above which a cue counts as issued under high workload [-]
    warning_level: float = 0.6  # normalised speed/force/torque above which a warning is warranted [-]
    clip: tuple[float, float] = (-1.0, 1.0)

    def __post_init__(self) -> None:
        require_positive("info.reward.window", self.window)
        for name in ("prevented", "followed", "corrected", "preceded_success"):
            require_nonnegative(f"info.reward.{name}", getattr(self, name))
        for name in ("attempted_anyway", "distraction"):
            require_range(f"info.reward.{name}", require_finite(name, getattr(self, name)), -math.inf, 0.0)
        require_range("info.reward.workload_threshold", self.workload_threshold, 0.0, 1.0)
        require_range("info.reward.warning_level", self.warning_level, 0.0, 1.0)
        lo, hi = (require_finite("info.reward.clip", c) for c in self.clip)
        if not lo < hi:
            raise ParameterError(f"info.reward.clip = {self.clip} must have lo < hi")


@dataclasses.dataclass(frozen=True)
class ModalityBudget:
    """A leaky-bucket cognitive-cost budget of one modality, and its cool-down."""

    capacity: float = 1.5  # C_rem when full [cost units of cues.toml]
    refill_rate: float = 0.1  # cost units regained per second [1/s]
    cooldown: float = 2.0  # no new cue on this modality for this long after one [s]

    def __post_init__(self) -> None:
        require_positive("info.budgets.capacity", self.capacity)
        require_nonnegative("info.budgets.refill_rate", self.refill_rate)
        require_nonnegative("info.budgets.cooldown", self.cooldown)


@dataclasses.dataclass(frozen=True)
class InfoPhase:
    """One phase: the cues offered (with their priority weights) and C_max."""

    c_max: float  # maximum total cost of the cues active at once [cost units]
    priority: Mapping[str, float]  # cue -> weight in the score; cues not listed are not offered

    def __post_init__(self) -> None:
        require_positive("info.phases.c_max", self.c_max)
        allowed = [c.value for c in Cue]
        bad = sorted(set(self.priority) - set(allowed))
        if bad:
            raise ParameterError(f"info.phases.priority: unknown cue(s) {bad}; allowed: {allowed}")
        if not self.priority:
            raise ParameterError("info.phases.priority must offer at least one cue")
        for k, v in self.priority.items():
            require_positive(f"info.phases.priority.{k}", v)

    @property
    def cues(self) -> tuple[Cue, ...]:
        return tuple(Cue(c) for c in self.priority)


@dataclasses.dataclass(frozen=True)
class InfoConfig:
    features: tuple[str, ...] = INFO_FEATURES
    filters: Mapping[str, float] = dataclasses.field(default_factory=dict)
    scales: InfoScales = dataclasses.field(default_factory=InfoScales)
    reward: InfoReward = dataclasses.field(default_factory=InfoReward)
    threshold: float = 0.05  # issue the best cue only if its score exceeds this [reward units]
    cost_weight: float = 0.1  # score = priority * q - cost_weight * total cost [reward / cost unit]
    repeat_cooldown: float = 6.0  # the same cue is not issued again for this long [s]
    indicator_duration: float = 3.0  # how long an indicator cue stays up [s]
    warning_duration: float = 1.5  # how long a warning stays up [s]
    budgets: Mapping[str, ModalityBudget] = dataclasses.field(default_factory=dict)  # modality -> budget
    phases: Mapping[str, InfoPhase] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        _check_features("info.features", self.features, INFO_FEATURES)
        _check_taus("info.filters", self.filters, INFO_FEATURES)
        require_nonnegative("info.threshold", self.threshold)
        require_nonnegative("info.cost_weight", self.cost_weight)
        require_nonnegative("info.repeat_cooldown", self.repeat_cooldown)
        require_positive("info.indicator_duration", self.indicator_duration)
        require_positive("info.warning_duration", self.warning_duration)
        mods = [m.value for m in Modality]
        missing = [m for m in mods if m not in self.budgets]
        if missing:
            raise ParameterError(f"info.budgets: missing modality budget(s) {missing}")
        bad = sorted(set(self.budgets) - set(mods))
        if bad:
            raise ParameterError(f"info.budgets: unknown modality {bad}; allowed: {mods}")
        if not self.phases:
            raise ParameterError("info.phases must configure at least one phase")


# --------------------------------------------------------------------------------------------
# heuristic policy (4.3.3 initialisation), runtime, OPE
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class HeuristicConfig:
    """Thresholds of the hand-crafted deterministic policy (all on normalised features)."""

    near_target: float = 0.35  # dist_n below this counts as near the target
    high_speed: float = 0.6  # speed_n / prog_n above this counts as fast
    obstacle_distance: float = 0.08  # another object closer than this [m] counts as an obstacle nearby
    low_room: float = 0.25  # room_handle below this: the handle is near its limit
    high_effort: float = 0.6  # effort_n above this: the operator pushes hard
    confident: float = 0.7  # intent_conf above this (and entropy below max_entropy_n) is confident
    max_entropy_n: float = 0.5
    suboptimal: float = 0.15  # suboptimality_n above this warrants a suggestion
    misaligned: float = 0.15  # orient_err_n above this near the target warrants an alignment cue
    exploration: float = 0.0  # probability of a uniformly random allowed action (0 = deterministic)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name == "obstacle_distance":
                require_positive("heuristic.obstacle_distance", self.obstacle_distance)
            else:
                require_range(f"heuristic.{f.name}", getattr(self, f.name), 0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class RuntimeConfig:
    decision_period: float = 0.5  # 1 / f_nudge [s] (thesis 4.4.2: 1-5 Hz)
    stale_after: float = 2.0  # a gap between snapshots longer than this resets the filters [s]

    def __post_init__(self) -> None:
        require_range("runtime.decision_period", self.decision_period, 0.2, 1.0)
        require_positive("runtime.stale_after", self.stale_after)


@dataclasses.dataclass(frozen=True)
class OPEParams:
    """Off-policy evaluation settings."""

    n_bootstrap: int = 1000
    confidence: float = 0.95
    folds: int = 2  # cross-fitting folds of the doubly-robust reward model
    regularization: float = 1.0  # ridge lambda of the DR reward model
    support_tolerance: float = 1e-9  # target mass on zero-propensity actions above this = no overlap

    def __post_init__(self) -> None:
        require_range("ope.n_bootstrap", self.n_bootstrap, 10, 10**7)
        require_range("ope.confidence", self.confidence, 0.0, 1.0, lo_open=True, hi_open=True)
        require_range("ope.folds", self.folds, 2, 100)
        require_positive("ope.regularization", self.regularization)
        require_nonnegative("ope.support_tolerance", self.support_tolerance)


@dataclasses.dataclass(frozen=True)
class BanditConfig:
    """Everything the bandit recommender and the heuristic policy need (``bandit.toml``);
    :meth:`load` reads the packaged default or a user file."""

    dynamic: DynamicConfig
    info: InfoConfig
    lints: LinTSParams = dataclasses.field(default_factory=LinTSParams)
    runtime: RuntimeConfig = dataclasses.field(default_factory=RuntimeConfig)
    heuristic: HeuristicConfig = dataclasses.field(default_factory=HeuristicConfig)
    ope: OPEParams = dataclasses.field(default_factory=OPEParams)
    source: str = ""

    @classmethod
    def load(cls, source: str | Path = "bandit") -> BanditConfig:
        """Read ``configs/bandit.toml`` (or a path) into a validated record."""
        return from_mapping(load_toml(source), str(source))

    def digest(self) -> str:
        """A short fingerprint of everything that shapes the models (features, scales,
        action sets, rewards, lambda) — stored with priors and logs. Computed once per
        record (it is frozen; every recommender of a study shares one)."""
        cached = self.__dict__.get("_digest")
        if cached is None:
            d = _plain(self)
            d.pop("source", None)
            blob = json.dumps(d, sort_keys=True, default=str).encode()
            cached = hashlib.sha256(blob).hexdigest()[:16]
            object.__setattr__(self, "_digest", cached)
        return cached

    def as_dict(self) -> dict[str, Any]:
        d = _plain(self)
        d.pop("source", None)
        return d


def _plain(obj: Any) -> Any:
    """Dataclasses, mappings (incl. read-only proxies), tuples -> JSON-able dicts/lists."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def from_mapping(data: Mapping[str, Any], where: str = "bandit") -> BanditConfig:
    """Build a :class:`BanditConfig` from the nested mapping of ``bandit.toml``."""
    allowed = {"lints", "runtime", "dynamic", "info", "heuristic", "ope"}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown section(s) {unknown}; allowed: {sorted(allowed)}")
    for req in ("dynamic", "info"):
        if req not in data:
            raise ConfigError(f"{where}: missing section [{req}]")
    lints = build(LinTSParams, data.get("lints", {}), f"{where} [lints]")
    runtime = build(RuntimeConfig, data.get("runtime", {}), f"{where} [runtime]")
    heuristic = build(HeuristicConfig, data.get("heuristic", {}), f"{where} [heuristic]")
    ope = build(OPEParams, data.get("ope", {}), f"{where} [ope]")
    dynamic = _dynamic(data["dynamic"], f"{where} [dynamic]")
    info = _info(data["info"], f"{where} [info]")
    return BanditConfig(lints=lints, runtime=runtime, dynamic=dynamic, info=info, heuristic=heuristic,
                        ope=ope, source=where)


def _table(value: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: expected a table, got {value!r}")
    return value


def _dynamic(data: Mapping[str, Any], where: str) -> DynamicConfig:
    data = dict(_table(data, where))
    phases_raw = _table(data.pop("phases", {}), f"{where}.phases")
    phases: dict[str, DynamicPhase] = {}
    for phase, body in phases_raw.items():
        body = _table(body, f"{where}.phases.{phase}")
        extra = sorted(set(body) - {"actions"})
        if extra:
            raise ConfigError(f"{where}.phases.{phase}: unknown key(s) {extra}; allowed: ['actions']")
        acts = _table(body.get("actions", {}), f"{where}.phases.{phase}.actions")
        try:
            actions = []
            for name, delta in acts.items():
                delta = _table(delta, f"{where}.phases.{phase}.actions.{name}")
                for k, v in delta.items():
                    if isinstance(v, bool) or not isinstance(v, (int, float)):
                        raise ConfigError(f"{where}.phases.{phase}.actions.{name}.{k}: expected a number, got {v!r}")
                actions.append(DynamicAction(str(name), {str(k): float(v) for k, v in delta.items()}))
            phases[str(phase)] = DynamicPhase(tuple(actions))
        except ParameterError as exc:
            raise ParameterError(f"{where}.phases.{phase}: {exc}") from exc
    try:
        base = build(_DynamicNoPhases, data, where)
        return DynamicConfig(**{f.name: getattr(base, f.name) for f in dataclasses.fields(base)}, phases=phases)
    except ParameterError as exc:
        raise ParameterError(f"{where}: {exc}") from exc


def _info(data: Mapping[str, Any], where: str) -> InfoConfig:
    data = dict(_table(data, where))
    phases_raw = _table(data.pop("phases", {}), f"{where}.phases")
    budgets_raw = _table(data.pop("budgets", {}), f"{where}.budgets")
    budgets = {str(m): build(ModalityBudget, _table(b, f"{where}.budgets.{m}"), f"{where}.budgets.{m}")
               for m, b in budgets_raw.items()}
    phases = {str(p): build(InfoPhase, _table(b, f"{where}.phases.{p}"), f"{where}.phases.{p}")
              for p, b in phases_raw.items()}
    try:
        base = build(_InfoNoTables, data, where)
        return InfoConfig(**{f.name: getattr(base, f.name) for f in dataclasses.fields(base)},
                          budgets=budgets, phases=phases)
    except ParameterError as exc:
        raise ParameterError(f"{where}: {exc}") from exc


@dataclasses.dataclass(frozen=True)
class _DynamicNoPhases:
    """The scalar part of [dynamic], built by :func:`build` (phases are parsed by hand)."""

    features: tuple[str, ...] = DYNAMIC_FEATURES
    filters: Mapping[str, float] = dataclasses.field(default_factory=dict)
    scales: DynamicScales = dataclasses.field(default_factory=DynamicScales)
    reward: DynamicReward = dataclasses.field(default_factory=DynamicReward)
    episode_duration: float = 2.0
    cooldowns: Mapping[str, float] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class _InfoNoTables:
    features: tuple[str, ...] = INFO_FEATURES
    filters: Mapping[str, float] = dataclasses.field(default_factory=dict)
    scales: InfoScales = dataclasses.field(default_factory=InfoScales)
    reward: InfoReward = dataclasses.field(default_factory=InfoReward)
    threshold: float = 0.05
    cost_weight: float = 0.1
    repeat_cooldown: float = 6.0
    indicator_duration: float = 3.0
    warning_duration: float = 1.5
