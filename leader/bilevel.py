"""The continuous bilevel leader (thesis eq. 4.2) by IPOPT (through CasADi).

The upper level optimises a piecewise-constant AssistParams trajectory theta_{0:H} of
``bilevel.segments`` pieces, each field inside its safe range (4.4.3); the lower level — the
follower's best response (4.1) — enters through its closed-loop policy: the phase LQG gains
on the EKF belief, the belief propagation under the cues shown and the dynamics, i.e. the very
prediction the discrete leader scores (:mod:`teleonudge.leader.prediction`), so the two
leaders optimise one J_l.

* Warm start: the discrete leader's choice (or "no change"), its cues kept fixed (cues are
  discrete; the bilevel refines the dynamic nudge).
* The follower's gain is the GainSet gain of the warm start's grid point on every segment
  (the GainSet is piecewise constant in theta; letting it jump under the optimiser would make
  J_l discontinuous). At the warm start the bilevel's J_l is exactly the discrete leader's.
* Gradient: central differences of J_l in units of each field's safe-range span, all 2p + 1
  rollouts in one batched prediction (p = segments x fields); IPOPT with a limited-memory
  Hessian. The result is the better of IPOPT's point and the warm start, so its cost never
  exceeds the discrete leader's.

Receding horizon: the issued Nudge carries the first segment's parameters.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import casadi as ca
import numpy as np

from teleonudge.models.config import ParameterError
from teleonudge.models.vocabulary import ASSIST_FIELDS, AssistParams, Nudge, Outcome, TaskSnapshot

from .prediction import CandidateSet, DecisionPoint
from .stackelberg import Decision, StackelbergLeader, _round

__all__ = ["BilevelResult", "BilevelLeader"]


@dataclasses.dataclass(frozen=True)
class BilevelResult:
    """One bilevel solve: ``trajectory`` (S, 4) assist per segment, its cost, the discrete
    leader's cost at the warm start, IPOPT's status and iteration count, timing."""

    trajectory: np.ndarray
    cost: float
    warm_cost: float
    discrete: Decision
    status: str
    iterations: int
    evaluations: int
    solve_ms: float
    from_warm_start: bool


class _Objective(ca.Callback):
    """J_l(z) with z in [0, 1]^p (scaled fields); gradient by batched central differences."""

    def __init__(self, name: str, fun, grad, p: int) -> None:
        ca.Callback.__init__(self)
        self._fun, self._grad, self._p = fun, grad, p
        self._jac = None
        self.construct(name, {"enable_fd": False})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self._p, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(1, 1)

    def eval(self, arg):
        return [self._fun(np.asarray(arg[0]).ravel())]

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        self._jac = _Gradient(name, self._grad, self._p, opts)
        return self._jac


class _Gradient(ca.Callback):
    def __init__(self, name: str, grad, p: int, opts: dict) -> None:
        ca.Callback.__init__(self)
        self._grad, self._p = grad, p
        self.construct(name, opts)

    def get_n_in(self):
        return 2

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self._p, 1) if i == 0 else ca.Sparsity.dense(1, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(1, self._p)

    def eval(self, arg):
        return [self._grad(np.asarray(arg[0]).ravel()).reshape(1, -1)]


class BilevelLeader:
    """eq. 4.2 over a piecewise-constant assistance trajectory; a Recommender.

    Built on a :class:`StackelbergLeader` (its prediction model, ledger, snapshot mapping and
    cue choice)."""

    source = "bilevel"

    def __init__(self, discrete: StackelbergLeader) -> None:
        self.discrete = discrete
        self.config = discrete.config.bilevel
        hor = discrete.config.horizon
        s = self.config.segments
        if s > hor:
            raise ParameterError(f"bilevel.segments = {s} exceeds the horizon of {hor} steps")
        base, extra = divmod(hor, s)
        self.segments = tuple(base + (1 if i < extra else 0) for i in range(s))
        self.fields = [ASSIST_FIELDS.index(f) for f in self.config.optimise]
        r = discrete.ranges
        self.lo, self.hi = r.lower(), r.upper()
        self.last: BilevelResult | None = None

    def _assists(self, z: np.ndarray, warm: np.ndarray) -> np.ndarray:
        """Scaled variables (B, p) -> assist trajectories (B, S, 4)."""
        b = z.shape[0]
        out = np.broadcast_to(warm, (b, len(self.segments), 4)).copy()
        zz = z.reshape(b, len(self.segments), len(self.fields))
        f = np.array(self.fields)
        out[:, :, f] = self.lo[f] + zz * (self.hi[f] - self.lo[f])
        return out

    def solve(self, point: DecisionPoint, snapshot: TaskSnapshot | None = None) -> BilevelResult:
        """Warm-start from the discrete leader at ``point`` and solve eq. 4.2 (nothing is
        committed to the ledger)."""
        t0 = time.perf_counter()
        disc = self.discrete.evaluate(point, snapshot)
        k = disc.best if disc.chosen is not None else 0
        warm = disc.candidates.assist[k, 0]
        cues = disc.candidates.cues[k]
        pm = self.discrete.prediction
        gidx = int(pm.gains.grid_indices(warm[None, :])[0])
        ns, nf = len(self.segments), len(self.fields)
        p = ns * nf
        f = np.array(self.fields)
        z0 = np.tile((warm[f] - self.lo[f]) / np.maximum(self.hi[f] - self.lo[f], 1e-12), ns)
        h = self.config.fd_step
        counter = {"n": 0}
        cache: dict[bytes, tuple[float, np.ndarray]] = {}

        def batch_cost(z: np.ndarray) -> np.ndarray:
            counter["n"] += z.shape[0]
            assists = self._assists(z, warm)
            cs = CandidateSet(assists, tuple(cues for _ in range(z.shape[0])), self.segments)
            prep = pm.prepare(point, cs, gain_index=np.full((z.shape[0], ns), gidx))
            return pm.rollout(prep, self.discrete.engine).cost

        def evaluate(z: np.ndarray) -> tuple[float, np.ndarray]:
            key = z.tobytes()
            hit = cache.get(key)
            if hit is None:
                zc = np.clip(z, 0.0, 1.0)
                pts = [zc]
                steps = np.zeros(p)
                for j in range(p):
                    up, dn = zc.copy(), zc.copy()
                    # one-sided near a bound keeps the probes inside the safe range
                    up[j] = min(zc[j] + h, 1.0)
                    dn[j] = max(zc[j] - h, 0.0)
                    steps[j] = up[j] - dn[j]
                    pts += [up, dn]
                c = batch_cost(np.array(pts))
                grad = (c[1::2] - c[2::2]) / np.maximum(steps, 1e-300)
                hit = (float(c[0]), grad)
                cache[key] = hit
            return hit

        obj = _Objective("bilevel_objective", lambda z: evaluate(z)[0], lambda z: evaluate(z)[1], p)
        zsym = ca.MX.sym("z", p)
        solver = ca.nlpsol("bilevel", "ipopt", {"x": zsym, "f": obj(zsym)}, {
            "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
            "ipopt.hessian_approximation": "limited-memory", "ipopt.max_iter": self.config.max_iter,
            "ipopt.tol": self.config.tol, "ipopt.acceptable_tol": 10 * self.config.tol,
        })
        # the first segment (the one issued) stays within what the discrete leader may issue:
        # fields in cool-down or in contact held, the workspace scale within the command-jump guard
        lo_z, hi_z = np.zeros(p), np.ones(p)
        b_lo, b_hi = self.discrete.assist_bounds(point, snapshot)
        span = np.maximum(self.hi[f] - self.lo[f], 1e-12)
        lo_z[:nf] = np.clip((b_lo[f] - self.lo[f]) / span, 0.0, 1.0)
        hi_z[:nf] = np.clip((b_hi[f] - self.lo[f]) / span, 0.0, 1.0)
        z0 = np.clip(z0, lo_z, hi_z)
        sol = solver(x0=z0, lbx=lo_z, ubx=hi_z)
        stats = solver.stats()
        z_star = np.clip(np.asarray(sol["x"]).ravel(), lo_z, hi_z)
        j_star = evaluate(z_star)[0]
        j_warm = evaluate(z0)[0]
        use_warm = not (j_star <= j_warm)
        z_best = z0 if use_warm else z_star
        traj = self._assists(z_best[None, :], warm)[0]
        traj = np.clip(traj, self.lo, self.hi)
        res = BilevelResult(
            trajectory=traj, cost=min(j_star, j_warm), warm_cost=float(disc.result.cost[k]), discrete=disc,
            status=str(stats.get("return_status", "")), iterations=int(stats.get("iter_count", 0)),
            evaluations=counter["n"], solve_ms=(time.perf_counter() - t0) * 1e3, from_warm_start=use_warm,
        )
        self.last = res
        return res

    def decide_state(self, point: DecisionPoint, snapshot: TaskSnapshot | None = None) -> Nudge:
        """Solve and issue the first segment's parameters (and the discrete leader's cues) if the
        trajectory beats "no change" by the discrete leader's margins; commits to the ledger."""
        res = self.solve(point, snapshot)
        disc = res.discrete
        j0 = float(disc.result.cost[0])
        improvement = j0 - res.cost
        rel = improvement / j0 if j0 > 0 else 0.0
        rule = self.discrete.config.choice
        first = res.trajectory[0]
        now = point.assist.as_vector()
        k = disc.best if disc.chosen is not None else 0
        cues = disc.new_cues[k]
        changed = [f for f, a, b in zip(ASSIST_FIELDS, first, now) if abs(a - b) > 1e-12]
        issued = (bool(changed) or bool(cues)) and improvement >= rule.min_improvement and rel >= rule.min_relative_improvement
        diag: dict[str, Any] = {
            "leader": self.source, "t": _round(point.t), "phase": point.phase,
            "trajectory": [[_round(v) for v in row] for row in res.trajectory],
            "segments": list(self.segments), "cost": _round(res.cost), "discrete_cost": _round(res.warm_cost),
            "baseline_cost": _round(j0), "improvement": _round(improvement), "relative_improvement": _round(rel),
            "issued": bool(issued), "ipopt_status": res.status, "iterations": res.iterations,
            "evaluations": res.evaluations, "from_warm_start": res.from_warm_start,
            "new_cues": sorted(c.value for c in cues), "solve_ms": _round(res.solve_ms, 4),
            "discrete": dict(disc.nudge.diagnostics),
        }
        t = float(point.t)
        if issued:
            assist = AssistParams.from_vector(first, self.discrete.ranges) if changed else None
            self.discrete.ledger.commit(t, cues, changed)
            if assist is not None:
                self.discrete.assist_now = assist
            return Nudge(assist=assist, cues=cues, start_time=t, duration=self.discrete.config.nudge_duration,
                         source=self.source, diagnostics=diag)
        diag["why_none"] = "no improvement over no change above the threshold"
        return Nudge(assist=None, cues=frozenset(), start_time=t, duration=0.0, source=self.source, diagnostics=diag)

    def decide(self, snapshot: TaskSnapshot) -> Nudge:
        """Recommender protocol (the snapshot mapping of the discrete leader,
        :meth:`StackelbergLeader.snapshot_point`)."""
        d = self.discrete
        point, why = d.snapshot_point(snapshot)
        if point is None:
            return Nudge.none(float(snapshot.t), source=self.source, why_none=why)
        d.assist_now = point.assist
        return self.decide_state(point, snapshot)

    def observe(self, outcome: Outcome) -> None:
        self.discrete.observe(outcome)
