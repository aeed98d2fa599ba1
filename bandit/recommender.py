"""The bandit recommender and the heuristic policy, both :class:`Recommender`\\ s (thesis 4.3).

Each composes a dynamic-assistance channel and an informational channel over the same
:class:`TaskSnapshot`; they differ only in their choosers (linear Thompson sampling vs the
hand-crafted rules). ``decide(snapshot)`` returns a :class:`Nudge` whose ``assist`` is always
inside the safe ranges and whose ``diagnostics`` say what was considered and why things were
rejected (for the JSONL recommender log); ``observe(outcome)`` feeds task events and the
latest snapshot to the reward bookkeeping.

Fallback (thesis 4.4.1, 4.4.3): when the supervisor is not ``engaged``, when the phase has
neither a dynamic nor an informational configuration, or when the snapshot holds NaN/inf (or
otherwise unusable) values, the recommender returns the base parameters and no cues, scores
and closes the open episodes, and resets its filters; ``diagnostics["fallback"]`` says why.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from teleonudge.models.config import ParameterError
from teleonudge.models.vocabulary import AssistParams, AssistRanges, CueCatalogue, Nudge, Outcome, TaskSnapshot

from .config import BanditConfig
from .dynamic import DynamicChannel, ThompsonDynamicChooser
from .features import FeatureError
from .heuristic import HeuristicDynamicChooser, HeuristicInfoChooser
from .info import InfoChannel, ThompsonInfoChooser
from ._kernels import load_kernels
from .lints import PriorMismatchError, compare_metadata
from .records import BanditRecord

__all__ = ["BanditRecommender", "HeuristicPolicy", "load_prior_into"]


class _ChannelRecommender:
    source = "bandit"

    def __init__(
        self,
        config: BanditConfig,
        dynamic_chooser: Any,
        info_chooser: Any,
        catalogue: CueCatalogue | None = None,
        ranges: AssistRanges | None = None,
        base: AssistParams | None = None,
        record_sink: Callable[[BanditRecord], None] | None = None,
    ) -> None:
        self.config = config
        self.catalogue = catalogue or CueCatalogue.default()
        self.ranges = ranges or AssistRanges.default()
        self.base = base or AssistParams.base()
        self.records: list[BanditRecord] = []
        self._external_sink = record_sink
        self.dynamic = DynamicChannel(config, dynamic_chooser, self.base, self.ranges, self._sink)
        self.info = InfoChannel(config, info_chooser, self.catalogue, self._sink)
        self._last_t: float | None = None
        self._fallen_back = False
        self._finite_snapshot: TaskSnapshot | None = None

    def _sink(self, record: BanditRecord) -> None:
        self.records.append(record)
        if self._external_sink is not None:
            self._external_sink(record)

    def drain_records(self) -> list[BanditRecord]:
        """Records completed since the last call (they also went to ``record_sink``)."""
        out, self.records = self.records, []
        return out

    # ----------------------------------------------------------------------------------------
    def _fallback(self, snapshot: TaskSnapshot, reason: str) -> Nudge:
        t = float(snapshot.t) if math.isfinite(snapshot.t) else 0.0
        if not self._fallen_back:
            self.dynamic.reset(t, "fallback")
            self.info.reset(t, "fallback")
        self._fallen_back = True
        self._last_t = None  # filters are reset: a restarted clock is accepted from here on
        return Nudge(assist=self.base, cues=frozenset(), start_time=t, duration=self.config.runtime.decision_period,
                     source=self.source, diagnostics={"fallback": reason})

    def _unusable(self, snapshot: TaskSnapshot) -> str | None:
        if snapshot.global_state != "engaged":
            return f"supervisor state {snapshot.global_state!r} is not 'engaged'"
        if snapshot.phase not in self.config.dynamic.phases and snapshot.phase not in self.config.info.phases:
            return f"phase {snapshot.phase!r} is not configured"
        if snapshot is not self._finite_snapshot and snapshot.has_nonfinite():
            bad = [n for n in ("ee_position", "ee_orientation", "ee_twist", "handle_position", "handle_twist",
                               "handle_wrench", "contact_wrench", "target_pose")
                   if getattr(snapshot, n) is not None and not np.isfinite(getattr(snapshot, n)).all()]
            bad += [f"object_poses[{k}]" for k, v in snapshot.object_poses.items() if not np.isfinite(v).all()]
            bad += [n for n in ("handle_workspace_margin", "intent_entropy", "suboptimality")
                    if not np.isfinite(getattr(snapshot, n))]
            return f"non-finite snapshot field(s) {bad}"
        if self._last_t is not None and snapshot.t < self._last_t:
            return f"snapshot time {snapshot.t} went backwards (previous {self._last_t})"
        # snapshots are immutable (frozen, read-only arrays, private mappings): the observe()
        # and decide() of one tick see the same object, checked once
        self._finite_snapshot = snapshot
        return None

    def _process(self, snapshot: TaskSnapshot, trial_done: bool = False, decide: bool = True):
        # _unusable() checked the snapshot for NaN/inf just before
        dyn = self.dynamic.step(snapshot, trial_done=trial_done, decide=decide, finite=True)
        effort = dyn.diagnostics.get("features", {}).get("effort_n", 0.0)
        info = self.info.step(snapshot, effort_n=effort, trial_done=trial_done, decide=decide, finite=True)
        self._last_t = float(snapshot.t)
        self._fallen_back = False
        return dyn, info

    def decide(self, snapshot: TaskSnapshot) -> Nudge:
        """Choose the nudge for ``snapshot`` (see module docstring)."""
        reason = self._unusable(snapshot)
        if reason is not None:
            return self._fallback(snapshot, reason)
        try:
            dyn, info = self._process(snapshot)
        except FeatureError as exc:
            return self._fallback(snapshot, f"unusable snapshot: {exc}")
        assist = dyn.assist
        # defence in depth: never leave the safe ranges (parameters validated against these
        # very ranges on construction are inside them)
        if not (type(assist) is AssistParams and assist.ranges is self.ranges) and not _inside(assist, self.ranges):
            assist, _ = AssistParams.clamped({n: getattr(assist, n) for n in _FIELDS}, self.ranges)
        diag = {"dynamic": dict(dyn.diagnostics), "info": dict(info.diagnostics), "policy": self.source}
        return Nudge(assist=assist, cues=info.cues, start_time=float(snapshot.t),
                     duration=self.config.runtime.decision_period, source=self.source, diagnostics=diag)

    def observe(self, outcome: Outcome) -> None:
        """Credit ``outcome.events`` to open cue windows and fold in ``outcome.snapshot``
        (once per snapshot time; an unusable one triggers the fallback). Observing never
        issues anything: new actions are chosen only in :meth:`decide`."""
        snap = outcome.snapshot
        t = float(snap.t) if math.isfinite(snap.t) else None
        if t is not None:
            self.info.observe_events(tuple(outcome.events), t)
        reason = self._unusable(snap)
        if reason is not None:
            self._fallback(snap, reason)
            return
        if outcome.trial_done or self._last_t is None or snap.t > self._last_t:
            try:
                self._process(snap, trial_done=outcome.trial_done, decide=False)
            except FeatureError as exc:
                self._fallback(snap, f"unusable snapshot: {exc}")
                return
        if outcome.trial_done:  # the next trial may restart the clock
            self.dynamic.reset(float(snap.t), "trial")
            self.info.reset(float(snap.t), "trial")
            self._last_t = None


_FIELDS = ("guidance_scale", "workspace_scale", "haptic_resistance_scale", "insertion_helper_gain")


def _inside(p: AssistParams, ranges: AssistRanges) -> bool:
    for n in _FIELDS:
        lo, hi = getattr(ranges, n)
        if not lo <= getattr(p, n) <= hi:
            return False
    return True


class BanditRecommender(_ChannelRecommender):
    """Dynamic-assistance and informational linear Thompson-sampling bandits (thesis 4.3),
    with per-phase models; ``prior`` is a file written by ``teleonudge bandit prior``."""

    source = "bandit"

    def __init__(
        self,
        config: BanditConfig,
        rng: np.random.Generator,
        catalogue: CueCatalogue | None = None,
        ranges: AssistRanges | None = None,
        base: AssistParams | None = None,
        record_sink: Callable[[BanditRecord], None] | None = None,
        prior: str | Path | None = None,
    ) -> None:
        if not isinstance(rng, np.random.Generator):
            raise ParameterError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        self.dynamic_chooser = ThompsonDynamicChooser(config, rng)
        self.info_chooser = ThompsonInfoChooser(config, rng)
        load_kernels()  # here, not at the first decision inside a running trial
        super().__init__(config, self.dynamic_chooser, self.info_chooser, catalogue, ranges, base, record_sink)
        if prior is not None:
            load_prior_into(self, prior)

    def models(self) -> dict[str, Any]:
        """``"dynamic/<phase>"`` / ``"info/<phase>"`` -> :class:`LinearTS`."""
        out = {f"dynamic/{p}": m for p, m in self.dynamic_chooser.models.items()}
        out.update({f"info/{p}": m for p, m in self.info_chooser.models.items()})
        return out

    def save(self, path: str | Path) -> None:
        """Save all models' statistics in the prior format (loadable as a prior)."""
        from .prior import Prior

        Prior.from_models(self.models(), self.config).save(path)


class HeuristicPolicy(_ChannelRecommender):
    """The hand-crafted deterministic policy (thesis 4.3.3); logs (x, a, r, propensity)
    records through ``record_sink`` for priors (eq. 4.32) and off-policy evaluation."""

    source = "heuristic"

    def __init__(
        self,
        config: BanditConfig,
        rng: np.random.Generator,
        catalogue: CueCatalogue | None = None,
        ranges: AssistRanges | None = None,
        base: AssistParams | None = None,
        record_sink: Callable[[BanditRecord], None] | None = None,
    ) -> None:
        if not isinstance(rng, np.random.Generator):
            raise ParameterError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        super().__init__(config, HeuristicDynamicChooser(config, rng), HeuristicInfoChooser(config, rng),
                         catalogue, ranges, base, record_sink)


def load_prior_into(recommender: BanditRecommender, path: str | Path) -> None:
    """Initialise every model of ``recommender`` from a prior file; refuses a prior whose
    feature order/dimension, action set or lambda differs, naming what differs."""
    from .prior import Prior

    prior = Prior.load(path)
    problems = []
    models = recommender.models()
    for key, model in models.items():
        if key not in prior.models:
            continue  # a phase the prior has no data for keeps its uninformative start
        diffs = compare_metadata(prior.meta_for(key), model.metadata())
        if diffs:
            problems.append(f"{key}: " + "; ".join(diffs))
    extra = sorted(set(prior.models) - set(models))
    if extra:
        problems.append(f"prior has model(s) {extra} that this configuration lacks")
    if problems:
        raise PriorMismatchError(f"prior {str(path)!r} does not fit this configuration: " + " | ".join(problems))
    for key, (A, b, counts) in prior.models.items():
        models[key].set_statistics(A, b, counts)
    recommender.prior_info = {"path": str(path), "config_digest": prior.meta.get("config_digest"),
                              "records": prior.meta.get("records")}
