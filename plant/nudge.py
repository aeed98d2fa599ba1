"""The nudge manager of the central controller (thesis 3.5.2, 4.4): hosts any
:class:`~teleonudge.models.vocabulary.Recommender`, decides at f_nudge, distributes at f_dist.

- :meth:`NudgeManager.decide` (f_nudge, 1-5 Hz): gated by the global state (only ``engaged``
  and only in the configured task modes; off in idle, standby, home, ...) and by data
  freshness (a snapshot with NaN/inf, or perception older than ``max_data_age``, is stale).
  The recommender is called inside a guard: an exception, a result that is not a
  :class:`~teleonudge.models.vocabulary.Nudge`, or dynamic parameters that are NaN/inf all
  lead to the **fallback** (base parameters, no cues), which is logged; finite parameters
  outside their safe ranges are **clamped** (4.4.3) and the clamp is logged. The trial always
  goes on.
- :meth:`NudgeManager.distribute` (f_dist, 10 Hz): drops expired nudges (start + duration),
  returns the parameters in force (the most recent live dynamic nudge, else the base set) and
  the union of the live cues. Outside the gated states it returns the base set and no cues.

Every number handed to the controllers passes :meth:`AssistParams.clamped` against the
manager's ranges, so no recommender can move a parameter outside its safe range.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

from teleonudge.models.config import ParameterError, load_section, packaged_config_path, require_positive, require_range
from teleonudge.models.vocabulary import ASSIST_FIELDS, AssistParams, AssistRanges, Cue, Nudge, Outcome, Recommender, TaskSnapshot

__all__ = ["NudgeConfig", "NudgeManager", "Distribution"]


@dataclasses.dataclass(frozen=True)
class NudgeConfig:
    """``[nudge]`` of ``configs/plant/runtime.toml``."""

    decision_rate_hz: float = 2.0  # f_nudge [Hz] (thesis 4.4.2: 1-5 Hz)
    distribution_rate_hz: float = 10.0  # f_dist [Hz]
    active_states: tuple[str, ...] = ("engaged",)
    task_modes: tuple[str, ...] = ("insertion", "gearbox", "training")
    max_data_age: float = 1.0  # [s] perception older than this is stale
    max_duration: float = 30.0  # [s] longer nudge durations are cut to this

    def __post_init__(self) -> None:
        require_range("decision_rate_hz", self.decision_rate_hz, 1.0, 5.0)
        require_positive("distribution_rate_hz", self.distribution_rate_hz)
        require_positive("max_data_age", self.max_data_age)
        require_positive("max_duration", self.max_duration)
        bad = sorted(set(self.active_states) & {"idle", "standby", "home", "offline", "stop"})
        if bad:
            raise ParameterError(f"active_states must not include {bad} (thesis 3.5.2: nudging is off there)")
        object.__setattr__(self, "active_states", tuple(self.active_states))
        object.__setattr__(self, "task_modes", tuple(self.task_modes))

    @classmethod
    def from_config(cls, source: str | Path | None = None) -> NudgeConfig:
        return load_section(cls, packaged_config_path("plant/runtime") if source is None else source, "nudge")


@dataclasses.dataclass(frozen=True)
class Distribution:
    """What the distribution step hands to the devices."""

    assist: AssistParams
    cues: frozenset[Cue]
    active: tuple[Nudge, ...]
    gated: bool  # True when nudging is off (state/task mode) and the base set is in force


class NudgeManager:
    """Hosts ``recommender`` (None: no nudging). ``log`` is an optional
    :class:`~teleonudge.plant.logs.RecommenderLogWriter` for decisions, parameter changes and
    fallbacks."""

    def __init__(self, recommender: Recommender | None, config: NudgeConfig | None = None,
                 ranges: AssistRanges | None = None, base: AssistParams | None = None, log: Any = None) -> None:
        if recommender is not None and not isinstance(recommender, Recommender):
            raise ParameterError(f"recommender {type(recommender).__name__} does not satisfy the Recommender protocol (decide, observe)")
        self.recommender = recommender
        self.config = config or NudgeConfig.from_config()
        self.ranges = ranges or AssistRanges.default()
        self.base = base or AssistParams.base()
        self.log = log
        self.active: list[Nudge] = []
        self.fallbacks = 0
        self.clamps = 0
        self.decisions = 0
        self.last_decision: Nudge | None = None
        self._in_force: AssistParams = self.base
        self._clamp_in: AssistParams | None = None  # distribute(): the last parameters clamped ...
        self._clamp_out: AssistParams = self.base  # ... and the result
        self._clamp_names: Any = ()
        self._cues: frozenset[Cue] = frozenset()
        self._last: Distribution | None = None  # the last distribution (returned again while nothing changed)

    # -- gating ----------------------------------------------------------------------------------
    def gated(self, snapshot: TaskSnapshot) -> bool:
        return snapshot.global_state not in self.config.active_states or snapshot.task not in self.config.task_modes

    def _fallback(self, t: float, reason: str, **fields: Any) -> Nudge:
        self.fallbacks += 1
        if self.log is not None:
            self.log.fallback(t, reason, **fields)
        self.active.clear()
        return Nudge(assist=self.base, cues=frozenset(), start_time=t, duration=1.0 / self.config.decision_rate_hz,
                     source="fallback", diagnostics={"fallback": reason})

    # -- decide (f_nudge) --------------------------------------------------------------------------
    def decide(self, snapshot: TaskSnapshot, data_age: float = 0.0) -> Nudge | None:
        """One decision step at ``snapshot.t``; returns the nudge now active (None if gated)."""
        t = float(snapshot.t)
        if self.gated(snapshot):
            self.active.clear()
            return None
        if self.recommender is None:
            return None
        if snapshot.has_nonfinite():
            return self._push(self._fallback(t, "stale data: snapshot holds NaN/inf"), t)
        if not (data_age <= self.config.max_data_age):
            return self._push(self._fallback(t, f"stale data: perception is {data_age:.3g} s old (max {self.config.max_data_age} s)"), t)
        try:
            nudge = self.recommender.decide(snapshot)
        except Exception as exc:  # noqa: BLE001 - any recommender failure falls back, the trial goes on
            return self._push(self._fallback(t, f"recommender raised {type(exc).__name__}: {exc}"), t)
        if not isinstance(nudge, Nudge):
            return self._push(self._fallback(t, f"recommender returned {type(nudge).__name__}, not a Nudge"), t)
        self.decisions += 1
        nudge = self._sanitise(nudge, t)
        if nudge is None:
            return self.active[-1] if self.active else None
        return self._push(nudge, t)

    def _sanitise(self, nudge: Nudge, t: float) -> Nudge | None:
        """Clamp the dynamic part into the safe ranges; NaN/inf -> fallback."""
        duration = min(float(nudge.duration), self.config.max_duration)
        start = float(nudge.start_time)
        if not math.isfinite(start) or start > t + 1e-9:
            start = t
        assist = nudge.assist
        if assist is None:
            if nudge.is_empty:
                return None
            return dataclasses.replace(nudge, start_time=start, duration=duration)
        if type(assist) is AssistParams and assist.ranges is self.ranges:
            # validated against these very ranges on construction: finite, inside, floats —
            # clamping would return the same values and clamp nothing
            params = assist
        else:
            try:
                values = {name: float(getattr(assist, name)) for name in ASSIST_FIELDS}
            except (TypeError, ValueError, AttributeError) as exc:
                return self._fallback(t, f"unreadable assist parameters: {exc}")
            bad = sorted(n for n, v in values.items() if not math.isfinite(v))
            if bad:
                return self._fallback(t, f"non-finite assist parameter(s) {bad}", values={n: repr(v) for n, v in values.items()})
            params, clamped = AssistParams.clamped(values, self.ranges)
            if clamped:
                self.clamps += 1
                if self.log is not None:
                    self.log.parameters(t, params, clamped=clamped, requested=values, source=nudge.source)
        if params is assist and start is nudge.start_time and duration is nudge.duration:
            return nudge  # float start and duration, kept: nothing to replace (nudges are frozen)
        return dataclasses.replace(nudge, assist=params, start_time=start, duration=duration)

    def _push(self, nudge: Nudge, t: float) -> Nudge:
        self.active.append(nudge)
        self.last_decision = nudge
        if self.log is not None:
            self.log.decision(t, nudge)
        return nudge

    # -- distribute (f_dist) --------------------------------------------------------------------------
    def distribute(self, t: float, global_state: str, task: str) -> Distribution:
        """Expire, then return the parameters and cues in force at ``t`` [s]."""
        gated = global_state not in self.config.active_states or task not in self.config.task_modes
        if gated:
            self.active.clear()
        if self.active:
            self.active = [n for n in self.active if n.expires_at() > t]
        last = self._last
        if last is not None and last.gated == gated and len(last.active) == len(self.active) and (
                not self.active or all(a is b for a, b in zip(last.active, self.active))):
            # the same (frozen) nudges in force as at the last distribution: the same parameters
            # and cues, nothing to log (the parameters in force are these already)
            if self._clamp_names:  # pragma: no cover - _sanitise clamps already
                self.clamps += 1
            return last
        params = self.base
        cues: set[Cue] = set()
        for n in self.active:
            if n.assist is not None:
                params = n.assist  # the most recent live dynamic nudge wins
            cues |= set(n.cues)
        # belt and braces: whatever is in force is inside the safe ranges (clamping is a pure
        # function of the frozen parameters: done once per parameter set, not per distribution)
        if params is not self._clamp_in:
            self._clamp_in = params
            if type(params) is AssistParams and params.ranges is self.ranges:
                self._clamp_out, self._clamp_names = params, ()  # validated against these ranges: inside
            else:
                self._clamp_out, self._clamp_names = AssistParams.clamped({k: getattr(params, k) for k in ASSIST_FIELDS},
                                                                          self.ranges)
        params, clamped = self._clamp_out, self._clamp_names
        if clamped:  # pragma: no cover - _sanitise clamps already
            self.clamps += 1
        changed = params is not self._in_force and params != self._in_force
        self._in_force, self._cues = params, frozenset(cues)
        if changed and self.log is not None:
            self.log.parameters(t, params, clamped=(), reason="distributed")
        self._last = Distribution(params, self._cues, tuple(self.active), gated)
        return self._last

    @property
    def in_force(self) -> AssistParams:
        return self._in_force

    def observe(self, outcome: Outcome) -> None:
        """Pass an outcome on; a failing ``observe`` is logged and ignored."""
        if self.recommender is None:
            return
        try:
            self.recommender.observe(outcome)
        except Exception as exc:  # noqa: BLE001
            self.fallbacks += 1
            if self.log is not None:
                self.log.fallback(float(outcome.snapshot.t), f"recommender.observe raised {type(exc).__name__}: {exc}")
