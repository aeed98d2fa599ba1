"""Informational channel (thesis 4.3.5): cue budgets and cool-downs, scoring, event rewards.

Constraints (all enforced at decision time by :class:`BudgetLedger`; a cue is a candidate
only if every one holds, otherwise it is listed in the diagnostics with the reasons):

* ``offered``: the cue is listed for the current phase (``[info.phases.<phase>].priority``);
* ``budget.<m>``: for every modality m of the cue, its cost on m is at most the remaining
  budget C_rem^m — a leaky bucket of ``capacity`` refilled at ``refill_rate`` per second —
  and at most the snapshot's ``budgets[m]`` when the nudge manager reports one;
* ``cooldown.<m>``: no cue used modality m within its cool-down (nor does the snapshot report
  ``cooldowns[m] > 0``);
* ``repeat``: the same cue was not issued within ``repeat_cooldown``;
* ``c_max``: the total cost of the cues still active plus this one stays within the phase's
  C_max;
* ``active``: the cue is not already on display.

Scoring. score_a = priority_{phase,a} * q_a(x) - cost_weight * cost_a, with q_a the chooser's
value (one Thompson draw for the bandit); the best candidate is issued if its score exceeds
``threshold``, else nothing is. Propensities are Monte-Carlo estimates over this whole rule
(candidate set, scores, threshold) with the decision's own draw pooled in; the probability of
issuing nothing is logged as ``propensity_none``.

Rewards (event-based, credited to the cue when its ``window`` closes; proxy measures as in the
thesis): an ``admissible_warning`` earns ``prevented`` if no inadmissible attempt followed, or
``attempted_anyway`` if one did; a ``target_highlight`` earns ``followed`` times the drop in
normalised plan sub-optimality (full credit on a ``suggestion_followed`` event); a speed,
force or torque warning earns ``corrected`` if the warned quantity fell below
``warning_level`` (or a ``warning_heeded`` event came); the other cues earn
``preceded_success`` if a grasp, place, insertion or success followed; any cue issued under
high workload (max of effort and cue load above ``workload_threshold``) that earned nothing
positive gets ``distraction``. The sum is clipped to ``clip``.
"""

from __future__ import annotations

import dataclasses
import math
import types
from collections.abc import Callable, Mapping
from typing import Any, Protocol

import numpy as np

from teleonudge.models.vocabulary import Cue, CueCatalogue, CueSpec, Modality, TaskEvent, TaskSnapshot

from .config import BanditConfig, InfoPhase
from .features import FeatureVector, InfoFeatures
from ._kernels import issue_counts
from .lints import LinearTS
from .records import BanditRecord

__all__ = ["BudgetLedger", "InfoChooser", "ThompsonInfoChooser", "InfoChannel", "InfoStep", "ActiveCue"]

_EPS = 1e-12
_NOTHING: Mapping[str, float] = types.MappingProxyType({})


@dataclasses.dataclass(frozen=True)
class ActiveCue:
    cue: Cue
    start: float
    expires: float
    cost: float


class BudgetLedger:
    """Per-modality leaky-bucket budgets, modality cool-downs, repeat cool-downs and the
    set of active cues (module docstring)."""

    def __init__(self, config: BanditConfig, catalogue: CueCatalogue) -> None:
        self.config = config
        self.catalogue = catalogue
        self.budgets = {Modality(m): b for m, b in config.info.budgets.items()}
        self._budget_items = tuple((m, m.value, b) for m, b in self.budgets.items())
        self._remaining = {m: b.capacity for m, b in self.budgets.items()}
        self._t: float | None = None
        self.last_modality: dict[Modality, float] = {}
        self.last_cue: dict[Cue, float] = {}
        self.active: list[ActiveCue] = []
        self._spec_terms: dict[Cue, tuple[Any, ...]] = {}

    def reset(self) -> None:
        """Full budgets, no cool-downs, nothing shown (a new trial or a restarted clock)."""
        self._remaining = {m: b.capacity for m, b in self.budgets.items()}
        self._t = None
        self.last_modality.clear()
        self.last_cue.clear()
        self.active = []

    def advance(self, t: float) -> None:
        """Refill the budgets up to time ``t`` and drop expired cues. A time before the last
        one means the clock restarted (a new trial): the ledger starts afresh."""
        if self._t is not None and t < self._t - _EPS:
            self.reset()
        if self._t is not None and t > self._t:
            dt = t - self._t
            for m, b in self.budgets.items():
                self._remaining[m] = min(b.capacity, self._remaining[m] + b.refill_rate * dt)
        if self._t is None or t > self._t:
            self._t = t
        self.active = [a for a in self.active if a.expires > t + _EPS]

    def remaining(self, modality: Modality | str) -> float:
        return self._remaining[Modality(modality)]

    def fraction(self) -> dict[str, float]:
        rem = self._remaining
        return {mv: rem[m] / b.capacity for m, mv, b in self._budget_items}

    def load(self) -> float:
        return float(sum(a.cost for a in self.active))

    def _terms(self, spec: CueSpec) -> tuple[Any, ...]:
        """Per cue, fixed by the catalogue and config: (spec, cue value, total cost,
        ((modality, its value, cost, modality cool-down), ...))."""
        hit = self._spec_terms.get(spec.cue)
        if hit is None or hit[0] is not spec:
            mods = tuple((m, m.value, cost, self.budgets[m].cooldown) for m, cost in spec.cost.items())
            hit = self._spec_terms[spec.cue] = (spec, spec.cue.value, spec.total_cost, mods)
        return hit

    def reasons(self, spec: CueSpec, t: float, phase: InfoPhase, snapshot: TaskSnapshot | None = None,
                load: float | None = None) -> list[str]:
        """Why ``spec`` cannot be issued at ``t`` (empty list = it can); ``load``: :meth:`load`
        if the caller has it."""
        out = []
        ext_budget = snapshot.budgets if snapshot is not None else _NOTHING
        ext_cool = snapshot.cooldowns if snapshot is not None else _NOTHING
        _, cue_value, total_cost, mods = self._terms(spec)
        cue = spec.cue
        for a in self.active:
            if a.cue == cue:
                out.append("active (already shown)")
                break
        remaining, last_modality = self._remaining, self.last_modality
        for m, mv, cost, cooldown in mods:
            rem = remaining[m]
            if cost > rem + _EPS:
                out.append(f"budget.{mv} (cost {cost:.2f} > remaining {rem:.2f})")
            if ext_budget and mv in ext_budget and cost > float(ext_budget[mv]) + _EPS:
                out.append(f"budget.{mv} (cost {cost:.2f} > snapshot budget {float(ext_budget[mv]):.2f})")
            left = cooldown - (t - last_modality.get(m, -math.inf))
            if left > _EPS:
                out.append(f"cooldown.{mv} ({left:.2f} s left)")
            if ext_cool and float(ext_cool.get(mv, 0.0)) > 0.0:
                out.append(f"cooldown.{mv} (snapshot: {float(ext_cool[mv]):.2f} s left)")
        left = self.config.info.repeat_cooldown - (t - self.last_cue.get(cue, -math.inf))
        if left > _EPS:
            out.append(f"repeat ({left:.2f} s left)")
        if ext_cool and float(ext_cool.get(cue_value, 0.0)) > 0.0:
            out.append(f"cooldown.{cue_value} (snapshot)")
        if load is None:
            load = self.load()
        if load + total_cost > phase.c_max + _EPS:
            out.append(f"c_max (active {load:.2f} + {total_cost:.2f} > {phase.c_max:.2f})")
        return out

    def commit(self, spec: CueSpec, t: float) -> ActiveCue:
        """Spend the cue's costs, start its cool-downs and put it on display."""
        for m, cost in spec.cost.items():
            self._remaining[m] -= cost
            self.last_modality[m] = t
        self.last_cue[spec.cue] = t
        dur = self.config.info.warning_duration if spec.kind == "warning" else self.config.info.indicator_duration
        active = ActiveCue(spec.cue, t, t + dur, spec.total_cost)
        self.active.append(active)
        return active


class InfoChooser(Protocol):
    name: str

    def choose(
        self, phase: str, features: FeatureVector, snapshot: TaskSnapshot, cues: tuple[Cue, ...],
        feasible: np.ndarray, score: Callable[[np.ndarray], np.ndarray],
    ) -> tuple[int | None, np.ndarray, float, dict[str, Any]]:
        """(cue index or None, propensities over ``cues``, P(no cue), diagnostics)."""
        ...

    def learn(self, phase: str, cue: int, x: np.ndarray, reward: float) -> None: ...


class _Score:
    """score_a = priority_a * q_a - cost_weight * cost_a (module docstring), for one phase;
    ``priority`` and ``cost_term`` = cost_weight * cost are (K,) arrays."""

    __slots__ = ("priority", "cost_term")

    def __init__(self, priority: np.ndarray, cost_term: np.ndarray) -> None:
        self.priority, self.cost_term = priority, cost_term

    def __call__(self, q: np.ndarray) -> np.ndarray:
        return self.priority * q - self.cost_term


def _pick(scores: np.ndarray, feasible: np.ndarray, threshold: float) -> int | None:
    s = np.where(feasible, scores, -np.inf)
    a = int(np.argmax(s))
    return a if s[a] > threshold else None


class ThompsonInfoChooser:
    """One :class:`LinearTS` per phase over that phase's offered cues."""

    name = "bandit"

    def __init__(self, config: BanditConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rng = rng
        self.models: dict[str, LinearTS] = {
            phase: LinearTS([c.value for c in spec.cues], config.info.features, config.lints, rng)
            for phase, spec in config.info.phases.items()
        }
        self._names: dict[tuple[Cue, ...], tuple[str, ...]] = {}  # cue set -> the cues' values

    def choose(self, phase, features, snapshot, cues, feasible, score):
        m = self.models[phase]
        q = m.sample_values(features.x)
        s = score(q)
        a = _pick(s, feasible, self.config.info.threshold)
        K = len(cues)
        if m.params.exploit_only:
            p = np.zeros(K)
            if a is not None:
                p[a] = 1.0
            p_none = 1.0 - p.sum()
        else:
            # Monte-Carlo over the whole selection rule, the decision's own draw pooled in
            mean, std = m.value_distribution(features.x)
            M = m.params.propensity_samples
            # best of score(mean + std z) over the feasible cues, per draw (compiled: _kernels)
            counts, none = issue_counts(mean, std, self.rng.standard_normal((M, K)), feasible, score.priority,
                                        score.cost_term, self.config.info.threshold)
            if a is None:
                none += 1.0
            else:
                counts[a] += 1.0
            p = counts / (M + 1)
            p_none = none / (M + 1)
        names = self._names.get(cues)
        if names is None:
            names = self._names[cues] = tuple(c.value for c in cues)
        diag = {"values": {c: round(v, 6) for c, v in zip(names, q.tolist())},
                "scores": {c: round(v, 6) for c, v in zip(names, s.tolist())}}
        return a, p, float(p_none), diag

    def learn(self, phase, cue, x, reward):
        self.models[phase].update(cue, x, reward)


@dataclasses.dataclass
class _Pending:
    phase: str
    cue: Cue
    index: int
    x: np.ndarray
    t0: float
    allowed: tuple[bool, ...]
    propensities: np.ndarray
    propensity_none: float
    workload: float
    start: dict[str, float]
    best: dict[str, float]
    events: set[TaskEvent] = dataclasses.field(default_factory=set)


@dataclasses.dataclass(frozen=True)
class InfoStep:
    cues: frozenset[Cue]  # all cues on display after this step
    issued: Cue | None
    diagnostics: Mapping[str, Any]
    records: tuple[BanditRecord, ...] = ()


class InfoChannel:
    """Feature extraction, feasibility under budgets/cool-downs/C_max, scoring, rewards."""

    def __init__(
        self,
        config: BanditConfig,
        chooser: InfoChooser,
        catalogue: CueCatalogue,
        record_sink: Callable[[BanditRecord], None] | None = None,
    ) -> None:
        self.config = config
        self.chooser = chooser
        self.catalogue = catalogue
        self.record_sink = record_sink
        self.ledger = BudgetLedger(config, catalogue)
        self.features = InfoFeatures(config.info, config.runtime.stale_after)
        self.pending: list[_Pending] = []
        self.digest = config.digest()
        self._effort_n = 0.0
        self._phase_cache: dict[str, tuple[InfoPhase, tuple[Cue, ...], list[CueSpec], _Score, tuple[str, ...]]] = {}

    # ----------------------------------------------------------------------------------------
    def reset(self, t: float, reason: str = "reset") -> list[BanditRecord]:
        """Fall back: score every pending cue now, clear the display, forget the filters."""
        recs = [self._score(p, t) for p in self.pending]
        self.pending = []
        if reason == "trial":
            self.ledger.reset()
        else:
            self.ledger.advance(t)
            self.ledger.active = []  # the display is cleared; budgets and cool-downs run on
        self.features.reset()
        return [r for r in recs if r is not None]

    def observe_events(self, events: tuple[TaskEvent, ...], t: float) -> None:
        """Credit task events to the cues whose reward window is open at ``t``."""
        for p in self.pending:
            if p.t0 <= t <= p.t0 + self.config.info.reward.window + _EPS:
                p.events.update(TaskEvent(e) for e in events)

    def _track(self, values: Mapping[str, float]) -> None:
        """Fold the features ``values`` (name -> value) into the pending cues' best values."""
        for p in self.pending:
            best = p.best
            for k in best:
                if k in values:
                    best[k] = min(best[k], values[k])

    def _score(self, p: _Pending, t: float) -> BanditRecord | None:
        rw = self.config.info.reward
        terms: dict[str, float] = {}
        ev = p.events
        c = p.cue
        if c is Cue.admissible_warning:
            if TaskEvent.inadmissible_attempt in ev:
                terms["attempted_anyway"] = rw.attempted_anyway
            else:
                terms["prevented"] = rw.prevented
        elif c is Cue.target_highlight:
            drop = max(0.0, p.start.get("suboptimality_n", 0.0) - p.best.get("suboptimality_n", 0.0))
            credit = 1.0 if TaskEvent.suggestion_followed in ev else min(1.0, drop)
            if credit > 0:
                terms["followed"] = rw.followed * credit
        elif c in (Cue.speed_warning, Cue.force_warning, Cue.torque_warning):
            key = {Cue.speed_warning: "speed_n", Cue.force_warning: "force_n", Cue.torque_warning: "torque_n"}[c]
            worse = {Cue.force_warning: TaskEvent.high_force, Cue.torque_warning: TaskEvent.high_torque}.get(c)
            if TaskEvent.warning_heeded in ev or (
                p.best.get(key, 1.0) < rw.warning_level and (worse is None or worse not in ev)
            ):
                terms["corrected"] = rw.corrected
        else:
            if ev & {TaskEvent.grasp, TaskEvent.place, TaskEvent.insertion_complete, TaskEvent.success}:
                terms["preceded_success"] = rw.preceded_success
        if p.workload > rw.workload_threshold and not any(v > 0 for v in terms.values()):
            terms["distraction"] = rw.distraction
        reward = min(max(sum(terms.values()), rw.clip[0]), rw.clip[1])
        self.chooser.learn(p.phase, p.index, p.x, reward)
        cue_values = self._phase_terms(p.phase, self.config.info.phases[p.phase])[3]
        rec = BanditRecord(
            policy=self.chooser.name, channel="info", phase=p.phase, t=p.t0, t_end=t,
            features=self.features.names, x=tuple(p.x.tolist()),
            actions=cue_values, action=c.value, allowed=p.allowed,
            propensity=max(float(p.propensities[p.index]), 1e-12),
            propensities=tuple(p.propensities.tolist()), propensity_none=p.propensity_none,
            reward=float(reward), reward_terms=terms, config_digest=self.digest,
        )
        if self.record_sink is not None:
            self.record_sink(rec)
        return rec

    def _close_due(self, t: float, force: bool = False) -> list[BanditRecord]:
        if not self.pending:
            return []
        window = self.config.info.reward.window
        due, keep = [], []
        for p in self.pending:  # one pass, order kept (no _Pending equality tests)
            (due if force or t >= p.t0 + window - _EPS else keep).append(p)
        self.pending = keep
        return [r for r in (self._score(p, t) for p in due) if r is not None]

    def _phase_terms(self, phase: str, spec: InfoPhase) -> tuple[tuple[Cue, ...], list[CueSpec], _Score, tuple[str, ...]]:
        """The phase's cues, their catalogue entries, the score and the cues' values (fixed by
        the config)."""
        hit = self._phase_cache.get(phase)
        if hit is None or hit[0] is not spec:
            cues = spec.cues
            specs = [self.catalogue[c] for c in cues]
            priority = np.array([spec.priority[c.value] for c in cues])
            cost = np.array([cs.total_cost for cs in specs])
            hit = self._phase_cache[phase] = (spec, cues, specs, _Score(priority, self.config.info.cost_weight * cost),
                                              tuple(c.value for c in cues))
        return hit[1], hit[2], hit[3], hit[4]

    def step(self, snapshot: TaskSnapshot, effort_n: float = 0.0, trial_done: bool = False,
             decide: bool = True, *, finite: bool = False) -> InfoStep:
        """Process one snapshot (see module docstring); issue a cue only if ``decide``.
        Raises ``FeatureError`` on unusable input (the caller falls back)."""
        t = float(snapshot.t)
        phase = snapshot.phase
        self.ledger.advance(t)
        spec = self.config.info.phases.get(phase)
        c_max = spec.c_max if spec is not None else 1.0
        fv = self.features.update(snapshot, self.ledger.fraction(), self.ledger.load(), c_max, finite=finite)
        values = fv.as_dict()
        self._track(values)
        records = self._close_due(t, force=trial_done)
        diag: dict[str, Any] = {"features": values}
        if fv.clipped:
            diag["clipped"] = list(fv.clipped)
        if records:
            diag["rewards"] = {r.action: r.reward for r in records}
        if spec is None or trial_done or not decide:
            if spec is None:
                diag["inactive"] = f"phase {phase!r} has no informational cue set"
            return InfoStep(frozenset(a.cue for a in self.ledger.active), None, diag, tuple(records))
        cues, specs, score, cue_values = self._phase_terms(phase, spec)
        rejected = {}
        allowed = []
        reasons_of = self.ledger.reasons
        load = self.ledger.load()
        for cs, value in zip(specs, cue_values):
            reasons = reasons_of(cs, t, spec, snapshot, load)
            allowed.append(not reasons)
            if reasons:
                rejected[value] = reasons
        rem = self.ledger._remaining
        diag.update({"phase": phase, "considered": list(cue_values), "rejected": rejected,
                     "budgets": {"visual": round(rem[Modality.visual], 4), "audio": round(rem[Modality.audio], 4)}})
        if not any(allowed):
            diag["issued"] = None
            diag["why_none"] = "no feasible cue"
            return InfoStep(frozenset(a.cue for a in self.ledger.active), None, diag, tuple(records))
        feasible = np.array(allowed, dtype=bool)
        a, p, p_none, cdiag = self.chooser.choose(phase, fv, snapshot, cues, feasible, score)
        diag.update(cdiag)
        issued = None
        if a is None:
            diag["issued"] = None
            diag["why_none"] = f"best score below threshold {self.config.info.threshold}"
            diag["propensity_none"] = p_none
        else:
            if not feasible[a]:  # a chooser must respect the feasible set
                raise RuntimeError(f"chooser {self.chooser.name!r} picked infeasible cue {cues[a].value}")
            issued = cues[a]
            workload = max(effort_n, min(1.0, self.ledger.load() / c_max))
            self.ledger.commit(specs[a], t)
            track = {k: fv[k] for k in ("speed_n", "force_n", "torque_n", "suboptimality_n") if k in fv.names}
            self.pending.append(_Pending(phase, issued, a, fv.x.copy(), t, tuple(bool(v) for v in feasible),
                                         np.asarray(p, float), p_none, workload, dict(track), dict(track)))
            diag["issued"] = issued.value
            diag["propensity"] = float(p[a])
        return InfoStep(frozenset(c.cue for c in self.ledger.active), issued, diag, tuple(records))
