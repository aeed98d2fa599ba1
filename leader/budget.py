"""Budgets and cool-downs of the leader's nudges (thesis 4.1.3: "provided ... that budget
constraints on assistance and information are respected").

The same rules as the informational bandit's ledger (teleonudge.bandit.info.BudgetLedger),
which is bound to the bandit's config and cannot be imported from here (rooms do not import
each other): per modality a leaky bucket of ``capacity`` refilled at ``refill_rate`` per
second and a cool-down after every cue on it; a repeat cool-down per cue; a cap ``c_max`` on
the total cost of the cues on display; and per assistance field a cool-down after a change.
The snapshot's ``budgets[modality]`` (a remaining budget reported by the nudge manager) and
``cooldowns[name]`` (> 0 means "still cooling down") are honoured on top.

Clock-free: :meth:`NudgeLedger.advance` moves the ledger to ``t``; :meth:`commit` spends.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping

from teleonudge.models.vocabulary import ASSIST_FIELDS, Cue, CueCatalogue, Modality

from .config import BudgetConfig

__all__ = ["DisplayedCue", "NudgeLedger"]

_EPS = 1e-12


@dataclasses.dataclass(frozen=True)
class DisplayedCue:
    cue: Cue
    start: float  # [s]
    expires: float  # [s]
    cost: float  # total cognitive cost


class NudgeLedger:
    """Remaining budgets, cool-down clocks and cues on display (module docstring)."""

    def __init__(self, config: BudgetConfig, catalogue: CueCatalogue) -> None:
        self.config = config
        self.catalogue = catalogue
        self._remaining = {Modality(m): b.capacity for m, b in config.modalities.items()}
        self._t: float | None = None
        self.last_modality: dict[Modality, float] = {}
        self.last_cue: dict[Cue, float] = {}
        self.last_change: dict[str, float] = {}
        self.displayed: list[DisplayedCue] = []

    # ---- time ---------------------------------------------------------------------------

    def advance(self, t: float) -> None:
        """Refill the buckets up to ``t`` and drop expired cues (time never runs backwards)."""
        if self._t is not None and t > self._t:
            dt = t - self._t
            for m, b in self.config.modalities.items():
                mod = Modality(m)
                self._remaining[mod] = min(b.capacity, self._remaining[mod] + b.refill_rate * dt)
        if self._t is None or t > self._t:
            self._t = t
        self.displayed = [c for c in self.displayed if c.expires > t + _EPS]

    def remaining(self, modality: Modality | str) -> float:
        return self._remaining[Modality(modality)]

    def active_cues(self) -> frozenset[Cue]:
        return frozenset(c.cue for c in self.displayed)

    def load(self) -> float:
        """Total cost of the cues on display."""
        return float(sum(c.cost for c in self.displayed))

    # ---- feasibility ----------------------------------------------------------------------

    def cue_set_reasons(
        self, cues: Iterable[Cue], t: float, budgets: Mapping[str, float] | None = None,
        cooldowns: Mapping[str, float] | None = None,
    ) -> list[str]:
        """Why the new cues ``cues`` cannot all be issued together at ``t`` (empty = they can).
        Costs of the set are summed per modality against each bucket."""
        cues = [Cue(c) for c in cues]
        if not cues:
            return []
        ext_b = dict(budgets or {})
        ext_c = dict(cooldowns or {})
        out: list[str] = []
        shown = self.active_cues()
        spend: dict[Modality, float] = {}
        for c in cues:
            spec = self.catalogue[c]
            if c in shown:
                out.append(f"{c.value}: active (already shown)")
            left = self.config.repeat_cooldown - (t - self.last_cue.get(c, -math.inf))
            if left > _EPS:
                out.append(f"{c.value}: repeat ({left:.2f} s left)")
            if float(ext_c.get(c.value, 0.0)) > 0.0:
                out.append(f"{c.value}: cooldown (snapshot: {float(ext_c[c.value]):.2f} s left)")
            for m, cost in spec.cost.items():
                spend[m] = spend.get(m, 0.0) + cost
        for m, cost in sorted(spend.items(), key=lambda kv: kv[0].value):
            rem = self._remaining[m]
            if cost > rem + _EPS:
                out.append(f"budget.{m.value} (cost {cost:.2f} > remaining {rem:.2f})")
            if m.value in ext_b and cost > float(ext_b[m.value]) + _EPS:
                out.append(f"budget.{m.value} (cost {cost:.2f} > snapshot budget {float(ext_b[m.value]):.2f})")
            left = self.config.modalities[m.value].cooldown - (t - self.last_modality.get(m, -math.inf))
            if left > _EPS:
                out.append(f"cooldown.{m.value} ({left:.2f} s left)")
            if float(ext_c.get(m.value, 0.0)) > 0.0:
                out.append(f"cooldown.{m.value} (snapshot: {float(ext_c[m.value]):.2f} s left)")
        total = sum(self.catalogue[c].total_cost for c in cues)
        if self.load() + total > self.config.c_max + _EPS:
            out.append(f"c_max (shown {self.load():.2f} + new {total:.2f} > {self.config.c_max:.2f})")
        return out

    def assist_reasons(self, changed: Iterable[str], t: float, cooldowns: Mapping[str, float] | None = None) -> list[str]:
        """Why the assistance fields ``changed`` cannot change at ``t`` (empty = they can)."""
        ext_c = dict(cooldowns or {})
        out = []
        for name in changed:
            if name not in ASSIST_FIELDS:
                raise KeyError(f"unknown assistance field {name!r}; allowed: {list(ASSIST_FIELDS)}")
            left = float(self.config.assist_cooldowns.get(name, 0.0)) - (t - self.last_change.get(name, -math.inf))
            if left > _EPS:
                out.append(f"cooldown.{name} ({left:.2f} s left)")
            if float(ext_c.get(name, 0.0)) > 0.0:
                out.append(f"cooldown.{name} (snapshot: {float(ext_c[name]):.2f} s left)")
        return out

    # ---- spending -------------------------------------------------------------------------

    def commit(self, t: float, cues: Iterable[Cue] = (), changed: Iterable[str] = ()) -> None:
        """Spend the new cues' costs, start their cool-downs, put them on display and start the
        cool-downs of the changed assistance fields."""
        for c in (Cue(c) for c in cues):
            spec = self.catalogue[c]
            for m, cost in spec.cost.items():
                self._remaining[m] -= cost
                self.last_modality[m] = t
            self.last_cue[c] = t
            self.displayed.append(DisplayedCue(c, t, t + self.config.cue_duration, spec.total_cost))
        for name in changed:
            self.last_change[name] = t

    def state(self) -> dict[str, object]:
        """JSON-serialisable summary for diagnostics."""
        return {
            "remaining": {m.value: round(v, 6) for m, v in sorted(self._remaining.items(), key=lambda kv: kv[0].value)},
            "displayed": sorted(c.cue.value for c in self.displayed),
            "load": round(self.load(), 6),
        }
