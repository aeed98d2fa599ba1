"""The receding-horizon Stackelberg leader (thesis 4.1.1, 4.1.3, eqs. 4.13-4.14).

At each decision: take the state and follower belief as initial condition
(:class:`~teleonudge.leader.prediction.DecisionPoint`); build the candidates — an AssistParams
grid around the parameters in force times the subsets of the informational cues allowed by the
budgets and cool-downs (:mod:`teleonudge.leader.budget`); predict the follower and the dynamics
for all of them at once (:mod:`teleonudge.leader.prediction`); score each with the discounted
leader cost J_l; issue the argmin if it beats the baseline ("no change": the parameters in force,
no new cue) by the configured margins. Every decision's reasons go into ``Nudge.diagnostics``
(JSON-serialisable; the recommender log carries them).

Bayesian-persuasion view (4.1.3): informational candidates differ only in the observation model
and so only in the follower's belief; each candidate's predicted posterior variance of the robot
position (per axis of {B} at the horizon, along the direction to the target, and its discounted
mean) is in the diagnostics, so a user sees *why* a cue was chosen.

Guards (``[leader.guards]``, :class:`~teleonudge.leader.config.Guards`): the prediction is the
follower's free-space design model, so a workspace-scale change that would jump the commanded
robot pose by more than ``max_command_jump``, any assistance change in contact
(``contact_force_gate``) and snapshots the model's mapping does not explain
(``max_mapping_residual``) are refused, with the rule named in the diagnostics — the thesis's
first limitation (4.2) made visible rather than acted on.

Public API: ``decide(snapshot)`` / ``observe(outcome)`` (the Recommender protocol),
``decide_state(point, snapshot=None)``, ``evaluate(point, snapshot=None)`` (nothing committed),
``snapshot_point(snapshot)``, ``point(...)``, ``assist_grid(current)``, ``cue_subsets(active)``,
``assist_bounds(point, snapshot=None)``; attributes ``prediction``, ``ledger``, ``tracker``,
``mapper``, ``last`` (the last :class:`Decision`).

A property of this model, not a bug (thesis 4.2, second limitation): the cost rewards a
tighter belief wherever the variance is large — the uncertainty-scaled follower then acts more
decisively and the variance term itself falls — so with the default weights the leader shows the
distance cue when the belief is uncertain far from the target, where a human does not yet need
precise numbers; near the target the visual estimate is already good (its noise grows with the
distance), the marginal benefit is small and the cue is not chosen. ``tests/leader`` shows both.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from teleonudge.follower.lqg import GainSet, design_model
from teleonudge.follower.operator import OperatorParams
from teleonudge.models.config import ParameterError
from teleonudge.models.observation import ObservationModel, ObservationParams
from teleonudge.models.params import TeleopParams
from teleonudge.models.teleop import TeleopModel
from teleonudge.models.vocabulary import (
    ASSIST_FIELDS,
    AssistParams,
    AssistRanges,
    Cue,
    CueCatalogue,
    Modality,
    Nudge,
    Outcome,
    TaskSnapshot,
)

from . import kernels
from .budget import NudgeLedger
from .config import LeaderConfig
from .prediction import COST_TERMS, CandidateSet, DecisionPoint, PredictionModel, RolloutResult
from .tracker import BeliefTracker, SnapshotMapper

__all__ = ["Decision", "StackelbergLeader"]


@dataclasses.dataclass(frozen=True)
class Decision:
    """What one decision computed (for programmatic inspection; ``nudge`` is what is issued)."""

    nudge: Nudge
    point: DecisionPoint
    candidates: CandidateSet
    new_cues: tuple[frozenset[Cue], ...]
    result: RolloutResult | None
    chosen: int | None  # index into candidates (0 = baseline)
    best: int | None  # argmin, issued or not
    improvement: float


def _round(x: float, digits: int = 9) -> float:
    x = float(x)
    if not math.isfinite(x):
        return x
    return float(f"{x:.{digits}g}")


class StackelbergLeader:
    """Receding-horizon leader; satisfies :class:`~teleonudge.models.vocabulary.Recommender`.

    ``params`` is the follower's internal teleoperation model (with the task environment, for
    the contact term of the cost; predictions use its free-space design model); ``gains`` were
    derived for it (:func:`teleonudge.follower.lqg.derive_gains`)."""

    source = "stackelberg"

    def __init__(
        self,
        params: TeleopParams,
        gains: GainSet,
        config: LeaderConfig | None = None,
        operator: OperatorParams | None = None,
        observation: ObservationParams | None = None,
        catalogue: CueCatalogue | None = None,
        ranges: AssistRanges | None = None,
        base: AssistParams | None = None,
    ) -> None:
        self.config = config or LeaderConfig.default()
        self.params = params
        self.gains = gains
        self.operator = operator or OperatorParams()
        self.catalogue = catalogue or CueCatalogue.default()
        self.ranges = ranges or AssistRanges.default()
        self.base = base or AssistParams.base()
        self.design = design_model(params)
        self.observation = ObservationModel(self.design, observation)
        world = TeleopModel(params) if not params.environment.is_free_space else None
        self.prediction = PredictionModel(
            self.design, self.observation, gains, self.operator, self.config.cost, self.config.horizon,
            self.config.discount, world=world, ranges=self.ranges, base=self.base,
            cue_costs={c.cue: c.total_cost for c in self.catalogue},
        )
        self.ledger = NudgeLedger(self.config.budgets, self.catalogue)
        self.mapper = SnapshotMapper(self.design, self.config.snapshot)
        self.tracker = BeliefTracker(self.design, self.observation, self.operator, self.config.snapshot.max_tracker_gap)
        self.engine = self._engine(self.config.engine)
        self.assist_now: AssistParams | None = None
        self._cand_cache: collections.OrderedDict[tuple, tuple] = collections.OrderedDict()
        self._grid_cache: dict[bytes, np.ndarray] = {}
        self.last: Decision | None = None
        self.outcomes = 0

    @staticmethod
    def _engine(name: str) -> str:
        if name == "auto":
            return "numba" if kernels.available() else "numpy"
        if name == "numba" and not kernels.available():
            raise ParameterError("engine = 'numba' but numba is not installed (it is a core dependency of teleonudge: pip install numba)")
        return name

    # ---- candidates ---------------------------------------------------------------------

    def assist_grid(self, current: AssistParams) -> np.ndarray:
        """(G, 4) distinct assistance vectors around ``current`` (row 0 = ``current``)."""
        grid = self.config.candidates
        now = current.as_vector()
        hit = self._grid_cache.get(now.tobytes()) if hasattr(self, "_grid_cache") else None
        if hit is not None:
            return hit.copy()
        lo, hi = self.ranges.lower(), self.ranges.upper()
        offs = [grid.offsets(f) for f in ASSIST_FIELDS]
        if grid.layout == "product":
            combos = itertools.product(*offs)
        else:
            combos = [tuple(0.0 for _ in ASSIST_FIELDS)]
            for j, o in enumerate(offs):
                for v in o:
                    if v != 0.0:
                        c = [0.0] * len(ASSIST_FIELDS)
                        c[j] = v
                        combos.append(tuple(c))
        rows = [now.copy()]
        seen = {now.tobytes()}
        for c in combos:
            v = np.clip(now + np.asarray(c, dtype=float), lo, hi)
            key = v.tobytes()
            if key not in seen:
                seen.add(key)
                rows.append(v)
        out = np.array(rows)
        if hasattr(self, "_grid_cache"):
            if len(self._grid_cache) > 64:
                self._grid_cache.clear()
            self._grid_cache[now.tobytes()] = out.copy()
        return out

    # ---- what the snapshot allows ----------------------------------------------------------

    def _snapshot_limits(self, snapshot: TaskSnapshot | None) -> tuple[dict[str, float], dict[str, float], list[str]]:
        """The nudge manager's remaining budgets and cool-downs from the snapshot, made safe:
        a non-finite or negative budget counts as none left, a non-finite cool-down as still
        cooling down; keys that name no modality, cue or assistance field are ignored. The
        notes say what was changed or ignored (diagnostics ``inputs.notes``)."""
        if snapshot is None:
            return {}, {}, []
        notes: list[str] = []
        mods = {m.value for m in Modality}
        names = mods | {c.value for c in Cue} | set(ASSIST_FIELDS)
        budgets: dict[str, float] = {}
        for k, v in snapshot.budgets.items():
            if k not in mods:
                notes.append(f"budgets[{k!r}] ignored (not a modality: {sorted(mods)})")
                continue
            try:
                x = float(v)
            except (TypeError, ValueError):
                x = math.nan
            if not math.isfinite(x) or x < 0.0:
                notes.append(f"budgets[{k!r}] = {v!r} taken as 0 (none left)")
                x = 0.0
            budgets[k] = x
        cooldowns: dict[str, float] = {}
        for k, v in snapshot.cooldowns.items():
            if k not in names:
                notes.append(f"cooldowns[{k!r}] ignored (not a modality, cue or assistance field)")
                continue
            try:
                x = float(v)
            except (TypeError, ValueError):
                x = math.nan
            if math.isnan(x):
                notes.append(f"cooldowns[{k!r}] = {v!r} taken as still cooling down")
                x = math.inf
            cooldowns[k] = x
        return budgets, cooldowns, notes

    def _contact_and_handle(self, point: DecisionPoint, snapshot: TaskSnapshot | None) -> tuple[float, float]:
        """|F_contact| of the snapshot [N] (0 without one) and |x_h|, the translational handle
        deflection from the mapping origin [m]."""
        contact = float(np.linalg.norm(snapshot.contact_wrench[:3])) if snapshot is not None else 0.0
        x_h = point.state[self.design.layout["handle_position"]][: min(self.design.n, 3)]
        return contact, float(np.linalg.norm(x_h))

    def _guard_reasons(self, v: np.ndarray, now: np.ndarray, changed: list[str], contact: float, handle: float) -> list[str]:
        """Why the guards (``[leader.guards]``) reject changing the assistance to ``v``."""
        if not changed:
            return []
        g = self.config.guards
        out = []
        if contact >= g.contact_force_gate:
            out.append(f"contact (|F| {contact:.1f} N >= contact_force_gate {g.contact_force_gate:g} N: "
                       "the free-space prediction cannot score an assistance change in contact)")
        if "workspace_scale" in changed:
            i = ASSIST_FIELDS.index("workspace_scale")
            jump = abs(float(v[i]) - float(now[i])) * handle
            if jump > g.max_command_jump:
                out.append(f"command jump ({jump * 1e3:.1f} mm > max_command_jump {g.max_command_jump * 1e3:.1f} mm: "
                           f"workspace change with the handle {handle * 1e3:.0f} mm from its origin)")
        return out

    def assist_bounds(self, point: DecisionPoint, snapshot: TaskSnapshot | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) (4,) for the assistance issued at ``point``: the safe ranges, narrowed
        to the value in force for a field in cool-down (ledger or snapshot) or for every field in
        contact, and for the workspace scale to the command-jump guard. (For the bilevel
        leader's first segment; call after :meth:`evaluate`, which advances the ledger.)"""
        lo, hi = self.ranges.lower().copy(), self.ranges.upper().copy()
        now = point.assist.as_vector()
        _, cooldowns, _ = self._snapshot_limits(snapshot)
        contact, handle = self._contact_and_handle(point, snapshot)
        g = self.config.guards
        t = float(point.t)
        for i, f in enumerate(ASSIST_FIELDS):
            if contact >= g.contact_force_gate or self.ledger.assist_reasons([f], t, cooldowns):
                lo[i] = hi[i] = now[i]
        i = ASSIST_FIELDS.index("workspace_scale")
        if handle > 0.0 and math.isfinite(g.max_command_jump):
            step = g.max_command_jump / handle
            lo[i], hi[i] = max(lo[i], now[i] - step), min(hi[i], now[i] + step)
        return np.minimum(lo, now), np.maximum(hi, now)

    def _candidate_set(self, assist_ok: list[np.ndarray], cue_ok: list[frozenset[Cue]], active: frozenset[Cue]):
        """The CandidateSet of every allowed assistance row times every allowed new-cue subset
        (row 0 = the baseline), the new cues per candidate and their sorted names. Memoised: the
        set repeats while the parameters in force and the allowed cues do, and the prediction
        model memoises its state-independent part per set (PredictionModel.constants)."""
        rows = np.array(assist_ok, dtype=float).reshape(len(assist_ok), len(ASSIST_FIELDS))
        key = (rows.tobytes(), tuple(tuple(sorted(c.value for c in cs)) for cs in cue_ok), tuple(sorted(c.value for c in active)))
        hit = self._cand_cache.get(key)
        if hit is not None:
            self._cand_cache.move_to_end(key)
            return hit
        new_cues = tuple(cs for _ in range(rows.shape[0]) for cs in cue_ok)
        assist = np.repeat(rows, len(cue_ok), axis=0)[:, None, :]
        cands = CandidateSet(assist, tuple(frozenset(active | cs) for cs in new_cues), (self.config.horizon,))
        names = tuple(sorted(c.value for c in cs) for cs in new_cues)
        out = (cands, new_cues, names)
        self._cand_cache[key] = out
        while len(self._cand_cache) > 8:
            self._cand_cache.popitem(last=False)
        return out

    def cue_subsets(self, active: frozenset[Cue]) -> list[frozenset[Cue]]:
        """New-cue subsets (row 0 = none) of the configured cues not already on display."""
        pool = [Cue(c) for c in self.config.candidates.cues if Cue(c) not in active]
        out = [frozenset()]
        for k in range(1, min(self.config.candidates.max_new_cues, len(pool)) + 1):
            out += [frozenset(c) for c in itertools.combinations(pool, k)]
        return out

    # ---- the decision -----------------------------------------------------------------------

    def decide_state(self, point: DecisionPoint, snapshot: TaskSnapshot | None = None) -> Nudge:
        """Decide from a model-level decision point (the model-level world's entry point) and
        commit the issued nudge to the ledger (budgets spent, cool-downs started)."""
        decision = self.evaluate(point, snapshot)
        if decision.chosen is not None:
            nudge = decision.nudge
            changed = [f for f, a, b in zip(ASSIST_FIELDS, decision.candidates.assist[decision.chosen, 0],
                                            point.assist.as_vector()) if a != b]
            self.ledger.commit(float(point.t), decision.new_cues[decision.chosen], changed)
            if nudge.assist is not None:
                self.assist_now = nudge.assist
        self.last = decision
        return decision.nudge

    def evaluate(self, point: DecisionPoint, snapshot: TaskSnapshot | None = None) -> Decision:
        """The decision at ``point`` without committing it (nothing is spent)."""
        t0 = time.perf_counter()
        t = float(point.t)
        self.ledger.advance(t)
        budgets, cooldowns, notes = self._snapshot_limits(snapshot)
        active = frozenset(point.active_cues) | self.ledger.active_cues()
        grid = self.assist_grid(point.assist)
        now = point.assist.as_vector()
        contact, handle = self._contact_and_handle(point, snapshot)
        guards = self.config.guards
        assist_ok, assist_rej = [], []
        for v in grid:
            changed = [f for f, a, b in zip(ASSIST_FIELDS, v, now) if a != b]
            reasons = self.ledger.assist_reasons(changed, t, cooldowns) + self._guard_reasons(v, now, changed, contact, handle)
            if reasons:
                assist_rej.append({"assist": [_round(a) for a in v], "reasons": reasons})
            else:
                assist_ok.append(v)
        cue_ok, cue_rej = [], []
        for cs in self.cue_subsets(active):
            reasons = self.ledger.cue_set_reasons(cs, t, budgets, cooldowns)
            if reasons:
                cue_rej.append({"cues": sorted(c.value for c in cs), "reasons": reasons})
            else:
                cue_ok.append(cs)
        cands, new_cues, new_names = self._candidate_set(assist_ok, cue_ok, active)
        t1 = time.perf_counter()
        prep = self.prediction.prepare(point, cands)
        t2 = time.perf_counter()
        res = self.prediction.rollout(prep, self.engine)
        t3 = time.perf_counter()
        cost = res.cost
        j0 = float(cost[0])
        best = int(np.argmin(cost))
        improvement = j0 - float(cost[best])
        rel = improvement / j0 if j0 > 0 else 0.0
        rule = self.config.choice
        issued = best != 0 and improvement >= rule.min_improvement and rel >= rule.min_relative_improvement
        why = None
        if best == 0:
            why = "no candidate predicts a lower cost than no change"
        elif not issued:
            why = (f"predicted improvement {improvement:.4g} (relative {rel:.3g}) below the threshold "
                   f"(min_improvement {rule.min_improvement:g}, min_relative_improvement {rule.min_relative_improvement:g})")
        diag = self._diagnostics(point, cands, new_names, res, prep, best, issued, improvement, rel, why,
                                 assist_rej, cue_rej, {"candidates": (t1 - t0) * 1e3, "prepare": (t2 - t1) * 1e3,
                                                       "rollout": (t3 - t2) * 1e3})
        diag["inputs"] = {"contact_force": _round(contact, 6), "handle_distance": _round(handle, 6), "notes": notes}
        diag["timing_ms"]["total"] = _round((time.perf_counter() - t0) * 1e3, 4)
        if issued:
            v = cands.assist[best, 0]
            changed = [f for f, a, b in zip(ASSIST_FIELDS, v, now) if a != b]
            assist = AssistParams.from_vector(v, self.ranges) if changed else None
            nudge = Nudge(assist=assist, cues=new_cues[best], start_time=t, duration=self.config.nudge_duration,
                          source=self.source, diagnostics=diag)
        else:
            nudge = Nudge(assist=None, cues=frozenset(), start_time=t, duration=0.0, source=self.source, diagnostics=diag)
        return Decision(nudge, point, cands, tuple(new_cues), res, best if issued else None, best, improvement)

    def decide(self, snapshot: TaskSnapshot) -> Nudge:
        """Recommender protocol: map the snapshot (:meth:`snapshot_point`, mapping in
        :mod:`teleonudge.leader.tracker`), then :meth:`decide_state`. A snapshot that cannot be
        used gives "no nudge" with the reason in ``diagnostics.why_none``."""
        point, why = self.snapshot_point(snapshot)
        if point is None:
            return Nudge.none(float(snapshot.t), source=self.source, why_none=why)
        self.assist_now = point.assist
        return self.decide_state(point, snapshot)

    def snapshot_point(self, snapshot: TaskSnapshot) -> tuple[DecisionPoint | None, str | None]:
        """The decision point of a plant snapshot (state and target mapped from {W} to the
        model's {B}, belief covariance from the tracker, cues on display from the active
        nudges and the ledger) — or (None, why) if the snapshot cannot be used: not engaged,
        non-finite values, another task or phase, no target, a degenerate quaternion, or a
        robot pose the model's mapping does not explain (``guards.max_mapping_residual``)."""
        t = float(snapshot.t)
        if snapshot.global_state != "engaged":
            return None, f"not engaged (global_state {snapshot.global_state!r})"
        if snapshot.has_nonfinite():
            return None, "snapshot has non-finite values"
        if snapshot.task != self.gains.task:
            return None, f"task {snapshot.task!r}: gains are for {self.gains.task!r}"
        if snapshot.phase not in self.gains.phases.names:
            return None, f"phase {snapshot.phase!r} is not a phase of {self.gains.task!r}"
        if snapshot.target_pose is None:
            return None, "no target pose in the snapshot"
        if self.design.n == 6:
            for name, q in (("ee_orientation", snapshot.ee_orientation), ("target_pose[3:]", snapshot.target_pose[3:])):
                if not abs(float(np.linalg.norm(q)) - 1.0) < 1e-3:
                    return None, f"{name} is not a unit quaternion (|q| = {float(np.linalg.norm(q)):.4g})"
        assist = snapshot.assist or self.assist_now or self.base
        state = self.mapper.state(snapshot)
        target = self.mapper.target(snapshot)
        residual = self.mapper.residual(state, assist)
        if residual > self.config.guards.max_mapping_residual:
            return None, (f"robot pose {residual * 1e3:.0f} mm from where the model's mapping puts it "
                          f"(> guards.max_mapping_residual {self.config.guards.max_mapping_residual * 1e3:.0f} mm): "
                          "the snapshot frame does not fit (re-anchored mapping, or wrong [leader.snapshot] frame)")
        theta = self.design.theta(assist, target)
        active = frozenset(c for nd in snapshot.active_nudges for c in nd.cues
                           if nd.start_time <= t < nd.expires_at()) | self.ledger.active_cues()
        cov = self.tracker.advance(t, state, theta, self.observation.phi(active))
        return DecisionPoint(t, state, state, cov, snapshot.phase, target, assist, active), None

    def observe(self, outcome: Outcome) -> None:
        """The leader is model-based and does not learn; it counts outcomes (and forgets its
        belief estimate when a trial ends)."""
        self.outcomes += 1
        if outcome.trial_done:
            self.tracker.reset()

    # ---- diagnostics ----------------------------------------------------------------------

    def _diagnostics(self, point, cands, new_cues, res, prep, best, issued, improvement, rel, why,
                     assist_rej, cue_rej, timing) -> dict[str, Any]:
        # plain floats via tolist() (fast); JSON-serialisable
        term_cols = {k: res.terms[k].tolist() for k in COST_TERMS}
        costs = res.cost.tolist()
        assists = cands.assist[:, 0].tolist()
        final = res.final_variance.tolist()
        along = res.variance_along_target.tolist()
        disc = prep.step_weights / float(np.sum(prep.step_weights))
        mean_var = (res.position_variance @ disc).tolist()
        n_c = cands.size
        term_rows = [dict(zip(COST_TERMS, vals)) for vals in zip(*(term_cols[k] for k in COST_TERMS))]
        status = ["higher cost"] * n_c
        status[0] = "baseline"
        if best != 0:
            status[best] = "chosen" if issued else "best, below threshold"
        rows = [{"assist": a, "new_cues": list(nm), "cost": c, "terms": tr,
                 "posterior_variance": {"final_diag": fd, "along_target": al, "discounted_mean_trace": mv},
                 "status": st}
                for a, nm, c, tr, fd, al, mv, st in zip(assists, new_cues, costs, term_rows, final, along, mean_var, status)]
        chosen = None
        if issued:
            chosen = {"index": best, "assist": rows[best]["assist"], "new_cues": rows[best]["new_cues"],
                      "cost": rows[best]["cost"], "terms": rows[best]["terms"]}
        return {
            "leader": self.source,
            "t": _round(point.t),
            "phase": point.phase,
            "engine": res.engine,
            "horizon": self.config.horizon,
            "n_candidates": int(cands.size),
            "baseline": {"cost": rows[0]["cost"], "terms": rows[0]["terms"]},
            "best": best,
            "chosen": chosen,
            "issued": bool(issued),
            "improvement": _round(improvement),
            "relative_improvement": _round(rel),
            "threshold": {"min_improvement": self.config.choice.min_improvement,
                          "min_relative_improvement": self.config.choice.min_relative_improvement},
            "why_none": why,
            "candidates": rows,
            "rejected": {"assist": assist_rej, "cues": cue_rej},
            "approximation": {"max_dropped_coupling": _round(float(np.max(prep.dropped_coupling)), 4),
                              "max_dropped_initial_covariance": _round(float(np.max(prep.dropped_cov)), 4)},
            "belief": {"position_std": _round(math.sqrt(float(np.mean(np.diag(point.belief_cov)[self.design.layout["robot_position"]])))),
                       "unbiased": bool(prep.unbiased)},
            "ledger": self.ledger.state(),
            "timing_ms": {k: _round(v, 4) for k, v in timing.items()},
        }

    # ---- helpers for the model-level world ------------------------------------------------

    def point(self, t: float, state: np.ndarray, phase: str, target: Sequence[float], assist: AssistParams,
              belief_mean: np.ndarray | None = None, belief_cov: np.ndarray | None = None,
              active_cues: frozenset[Cue] = frozenset(), pending: np.ndarray | None = None) -> DecisionPoint:
        """A DecisionPoint from model quantities; without a belief, the leader's tracker
        supplies the covariance and the mean is the state."""
        state = np.asarray(state, dtype=float)
        target = np.asarray(target, dtype=float)
        if belief_cov is None:
            theta = self.design.theta(assist, target)
            belief_cov = self.tracker.advance(t, state, theta, self.observation.phi(active_cues))
        mean = state if belief_mean is None else np.asarray(belief_mean, dtype=float)
        return DecisionPoint(t, state, mean, belief_cov, phase, target, assist, frozenset(active_cues), pending)
