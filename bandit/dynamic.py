"""Dynamic-assistance channel (thesis 4.3.4): features, phase-dependent action sets of
(s_g, s_ws, s_hap) changes, parameter-group cool-downs, episodes and the reward of eq. 4.33.

The channel is policy-agnostic: a *chooser* picks the action (the linear-Thompson-sampling
models of :class:`ThompsonDynamicChooser`, or the heuristic policy), the channel does the rest.

Episodes. A decision starts an episode; at every later snapshot the instantaneous reward of
eq. 4.33, r = clip(w_p prog_n - w_o |prog_dot_n| - w_e effort_n), is accumulated; the episode
ends after ``episode_duration``, on a phase change, at the end of a trial or when the
recommender falls back. Its mean reward is attributed to the action that started it (the
chooser learns from it and a :class:`BanditRecord` is emitted). An episode that ends before
any later snapshot arrived carries no information and is discarded.

Safety. The parameters are the ones in force (``snapshot.assist``, else the channel's last
output, starting from the base set) plus the action's change, clamped into the safe ranges by
:meth:`AssistParams.clamped`; an action that clamping would reduce to no change at all is
rejected as ``saturated``. Actions whose parameter groups changed within their cool-down (or
that the snapshot reports in cool-down) are rejected as ``cooldown``; ``hold`` is always
allowed.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any, Protocol

import numpy as np

from teleonudge.models.vocabulary import AssistParams, AssistRanges, TaskSnapshot

from .config import BanditConfig, DynamicAction, DynamicPhase
from .features import DynamicFeatures, FeatureVector
from .lints import LinearTS
from .records import BanditRecord

#: (spec, ranges, config, current) -> per-action outcomes (DynamicChannel._outcomes)
_OUTCOMES: dict[tuple[Any, ...], tuple[Any, ...]] = {}

_ASSIST = ("guidance_scale", "workspace_scale", "haptic_resistance_scale", "insertion_helper_gain")

__all__ = ["DynamicChooser", "ThompsonDynamicChooser", "DynamicChannel", "DynamicStep", "dynamic_reward"]


def _mean(values: list[float]) -> float:
    """``float(np.mean(values))`` for a non-empty list of floats: numpy's (pairwise) sum of the
    values over their count, without np.mean's dispatch."""
    return float(np.add.reduce(np.array(values, dtype=float))) / len(values)


def dynamic_reward(prog_n: float, prog_dot_n: float, effort_n: float, config: BanditConfig) -> float:
    """Eq. 4.33: w_p prog_n - w_o |prog_dot_n| - w_e effort_n, clipped to the configured range."""
    rw = config.dynamic.reward
    r = rw.progress_weight * prog_n - rw.oscillation_weight * abs(prog_dot_n) - rw.effort_weight * effort_n
    return min(max(r, rw.clip[0]), rw.clip[1])


class DynamicChooser(Protocol):
    name: str

    def choose(
        self, phase: str, features: FeatureVector, snapshot: TaskSnapshot, actions: tuple[DynamicAction, ...],
        allowed: np.ndarray,
    ) -> tuple[int, np.ndarray, dict[str, Any]]:
        """(action index, propensities over the phase's actions, diagnostics)."""
        ...

    def learn(self, phase: str, action: int, x: np.ndarray, reward: float) -> None: ...


class ThompsonDynamicChooser:
    """One :class:`LinearTS` per phase over that phase's actions (thesis 4.3.3)."""

    name = "bandit"

    def __init__(self, config: BanditConfig, rng: np.random.Generator) -> None:
        self.models: dict[str, LinearTS] = {
            phase: LinearTS(spec.names, config.dynamic.features, config.lints, rng)
            for phase, spec in config.dynamic.phases.items()
        }

    def choose(self, phase, features, snapshot, actions, allowed):
        m = self.models[phase]
        a = m.decide(features.x, allowed)  # raises on a non-finite context or an empty mask
        values = m.last_values
        p = m._propensities(features.x, allowed, a)  # so both are checked here
        diag = {"values": {n: (round(v, 6) if math.isfinite(v) else None) for n, v in zip(m.actions, values.tolist())}}
        return a, p, diag

    def learn(self, phase, action, x, reward):
        self.models[phase].update(action, x, reward)


@dataclasses.dataclass
class _Episode:
    phase: str
    action: int
    x: np.ndarray
    t0: float
    allowed: tuple[bool, ...]
    propensities: np.ndarray
    rewards: list[float] = dataclasses.field(default_factory=list)


@dataclasses.dataclass(frozen=True)
class DynamicStep:
    """What the channel did at one snapshot."""

    assist: AssistParams
    decided: bool
    diagnostics: Mapping[str, Any]
    record: BanditRecord | None = None


class DynamicChannel:
    """Feature extraction, action selection under cool-downs, episodes and rewards."""

    def __init__(
        self,
        config: BanditConfig,
        chooser: DynamicChooser,
        base: AssistParams,
        ranges: AssistRanges,
        record_sink: Callable[[BanditRecord], None] | None = None,
    ) -> None:
        self.config = config
        self.chooser = chooser
        self.base = base
        self.ranges = ranges
        self.record_sink = record_sink
        self.features = DynamicFeatures(config.dynamic, config.runtime.stale_after)
        self.current = base
        self.episode: _Episode | None = None
        self.last_change: dict[str, float] = {}  # parameter group -> time of its last change [s]
        self._last_t: float | None = None
        self.digest = config.digest()

    # ----------------------------------------------------------------------------------------
    def reset(self, t: float | None = None, reason: str = "reset") -> BanditRecord | None:
        """Fall back: end (and score) the open episode, forget the filters, return to base."""
        rec = self._close(t if t is not None else (self._last_t or 0.0), reason) if self.episode else None
        self.features.reset()
        self.current = self.base
        self._last_t = None
        if reason == "trial":
            self.last_change.clear()  # a new trial starts without cool-downs
        return rec

    def _close(self, t: float, reason: str) -> BanditRecord | None:
        ep, self.episode = self.episode, None
        if ep is None or not ep.rewards:
            return None
        reward = _mean(ep.rewards)
        self.chooser.learn(ep.phase, ep.action, ep.x, reward)
        names = self.config.dynamic.phases[ep.phase].names
        rec = BanditRecord(
            policy=self.chooser.name, channel="dynamic", phase=ep.phase, t=ep.t0, t_end=t,
            features=self.features.names, x=tuple(ep.x.tolist()), actions=names,
            action=names[ep.action], allowed=ep.allowed,
            propensity=float(ep.propensities[ep.action]),
            propensities=tuple(ep.propensities.tolist()), reward=reward,
            reward_terms={"ticks": float(len(ep.rewards)), "min_instantaneous": float(min(ep.rewards)),
                          "max_instantaneous": float(max(ep.rewards))},
            config_digest=self.digest,
        )
        if self.record_sink is not None:
            self.record_sink(rec)
        return rec

    def _in_force(self, snapshot: TaskSnapshot) -> AssistParams:
        return snapshot.assist if snapshot.assist is not None else self.current

    def _outcomes(self, spec: DynamicPhase, current: AssistParams) -> list[tuple[Any, ...]]:
        """Per action: (params, clamped names, groups with their cool-downs, saturated) — a
        pure function of the action set and the parameters in force, memoised."""
        fields = tuple(getattr(current, n) for n in _ASSIST)
        # shared by all channels (a study runs many recommenders on one config); an entry keeps
        # its spec and ranges alive, so their ids stay theirs; hex keeps -0.0 and 0.0 apart
        key = (id(spec), id(self.ranges), id(self.config), tuple(float(v).hex() for v in fields))
        hit = _OUTCOMES.get(key)
        if hit is not None and hit[0] is spec and hit[1] is self.ranges and hit[2] is self.config:
            return hit[3]
        out = []
        for act in spec.actions:
            values = dict(zip(_ASSIST, fields))
            for k, dv in act.delta.items():
                values[k] = values[k] + dv
            params, clamped = AssistParams.clamped(values, self.ranges)
            groups = tuple((g, self.config.dynamic.cooldown(g)) for g in act.groups)
            saturated = bool(groups) and all(getattr(params, g) == getattr(current, g) for g, _ in groups)
            out.append((params, clamped, groups, saturated))
        if len(_OUTCOMES) >= 4096:
            _OUTCOMES.clear()
        _OUTCOMES[key] = (spec, self.ranges, self.config, out)
        return out

    def _candidates(self, spec: DynamicPhase, current: AssistParams, snapshot: TaskSnapshot, t: float):
        allowed, rejected, outcomes = [], {}, []
        ext_cool = snapshot.cooldowns
        last_change = self.last_change
        for act, (params, clamped, groups, saturated) in zip(spec.actions, self._outcomes(spec, current)):
            outcomes.append((params, clamped))
            reasons = []
            for g, cooldown in groups:
                left = cooldown - (t - last_change.get(g, -math.inf))
                if left > 1e-12:
                    reasons.append(f"cooldown.{g} ({left:.2f} s left)")
                ext = float(ext_cool.get(g, 0.0))
                if ext > 0.0:
                    reasons.append(f"cooldown.{g} (snapshot: {ext:.2f} s left)")
            if saturated:
                reasons.append("saturated (at the safe-range limit)")
            allowed.append(not reasons)
            if reasons:
                rejected[act.name] = reasons
        return np.array(allowed, dtype=bool), rejected, outcomes

    def step(self, snapshot: TaskSnapshot, trial_done: bool = False, decide: bool = True, *,
             finite: bool = False) -> DynamicStep:
        """Process one snapshot: update features, score/close the episode and, if ``decide``
        and no episode is running, start a new one (``finite``: the caller checked the snapshot
        for NaN/inf).
        Raises :class:`~teleonudge.bandit.features.FeatureError` on unusable input (the
        caller falls back)."""
        t = float(snapshot.t)
        phase = snapshot.phase
        if any(tc > t for tc in self.last_change.values()):
            self.last_change.clear()  # the clock restarted (a new trial after a fallback)
        current = self._in_force(snapshot)
        fv = self.features.update(snapshot, current.workspace_scale, finite=finite)
        new_tick = self._last_t is None or t > self._last_t
        self._last_t = t
        diag: dict[str, Any] = {"features": fv.as_dict()}
        if fv.clipped:
            diag["clipped"] = list(fv.clipped)
        if fv.notes:
            diag["notes"] = list(fv.notes)
        record = None
        ep = self.episode
        if ep is not None and new_tick and t > ep.t0:
            ri = self.features.reward_inputs()
            ep.rewards.append(dynamic_reward(ri["prog_n"], ri["prog_dot_n"], ri["effort_n"], self.config))
        if ep is not None:
            reason = None
            if trial_done:
                reason = "trial"
            elif ep.phase != phase:
                reason = "phase"
            elif t - ep.t0 >= self.config.dynamic.episode_duration - 1e-9:
                reason = "duration"
            if reason:
                record = self._close(t, reason)
                diag["episode_end"] = reason
                if record is not None:
                    diag["episode_reward"] = record.reward
        if not decide or trial_done or self.episode is not None or phase not in self.config.dynamic.phases:
            if phase not in self.config.dynamic.phases:
                diag["inactive"] = f"phase {phase!r} has no dynamic action set"
            self.current = current
            return DynamicStep(current, False, diag, record)
        spec = self.config.dynamic.phases[phase]
        allowed, rejected, outcomes = self._candidates(spec, current, snapshot, t)
        a, p, cdiag = self.chooser.choose(phase, fv, snapshot, spec.actions, allowed)
        params, clamped = outcomes[a]
        act = spec.actions[a]
        for g in act.groups:
            if getattr(params, g) != getattr(current, g):
                self.last_change[g] = t
        self.episode = _Episode(phase, a, fv.x.copy(), t, tuple(bool(v) for v in allowed), np.asarray(p, float))
        self.current = params
        diag.update(cdiag)
        diag.update({
            "phase": phase,
            "action": act.name,
            "propensity": float(p[a]),
            "considered": list(spec.names),
            "rejected": rejected,
        })
        if clamped:
            diag["clamped"] = list(clamped)
        return DynamicStep(params, True, diag, record)
