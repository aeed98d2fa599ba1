"""The batched model-level engine: many trials stepped at once as arrays.

The exact engine (:mod:`teleonudge.studies.trial`) runs one
:class:`~teleonudge.follower.operator.FollowerOperator` per trial — a full EKF on the 24-state
delayed model every 10 ms, about 1.7 ms per step. The batched engine runs B trials of the same
world model (task, peg, feedback mode) together:

- **world**: the same :class:`~teleonudge.models.teleop.TeleopModel` step for all trials, as one
  compiled C loop over the batch (:class:`~teleonudge.studies.compiled.BatchStep`, bit-equal to
  CasADi), process noise through the Cholesky factor of Q(theta), observations through the
  observation model's batched numpy expressions (noise std scaled per participant);
- **participant belief**: the follower's EKF with its covariance replaced by the *steady state*
  of its Riccati recursion for the participant's current regime — the nearest gain-grid point
  of the perceived parameters, the cues it has noticed, and the distance to the target in four
  bands (the visual noise grows with it) — linearised at rest in free space as the LQG gains are
  (the classical infinite-horizon LQG: LQR gains with a steady-state Kalman filter). The mean is
  propagated through the participant's internal (nonlinear, compiled) model and corrected each
  step with the regime's gain for the linear rows (proprioception, vision, alignment cue); the
  distance cue is fused as a sequential scalar update along the current line of sight. Contact
  force rows are not fused (their free-space Jacobian is zero); the contact force still acts on
  the handle through the rendering. ``tests/studies`` compares this engine with the exact one.
- **control**: the follower's phase LQG law on the belief predicted over the reaction delay
  (the same Smith predictor as the exact engine, through the compiled internal model), the
  uncertainty scaling from the regime's covariance, motor noise, the reaction-delay FIFO;
- **per trial, in Python, only when something happens**: phase changes and task events (the
  exact engine's code), and — in modes with a recommender — the plant's task coordinator and
  nudge manager at f_dist and the recommender at f_nudge. In modes without a recommender the
  parameters are the trial's fixed set, so the coordinator (whose target would only steer a
  guidance field that is off) is not run and no ``target``/``sequence`` records are written.

Logs are the plant's formats, written in blocks (:meth:`SensorLogWriter.write_rows`).
"""

from __future__ import annotations

import dataclasses
import math
import time as _time
from typing import Any

import numpy as np
import scipy.linalg

from teleonudge.models.config import ParameterError
from teleonudge.models.observation import INFO_CUES, ObservationModel
from teleonudge.models.vocabulary import Cue, TaskEvent

from . import cache
from .compiled import BatchObservation, BatchOutputs, BatchStep
from .trial import StudyContext, TrialJob, _ModelTrial

__all__ = ["run_batch", "SteadyStateBelief", "DISTANCE_BANDS"]

#: Representative distances [m] of the four distance bands of the belief regimes.
DISTANCE_BANDS = (0.005, 0.02, 0.06, 0.15)
_BAND_EDGES = (0.01, 0.035, 0.1)
_LINEAR_ROWS = ("handle_position", "robot_visual", "alignment_linear")
_CUE_INDEX = {c: i for i, c in enumerate(INFO_CUES)}


class SteadyStateBelief:
    """Steady-state Kalman gains of the participant's internal model per regime
    (grid point g, alignment cue noticed, distance band) — see the module docstring."""

    def __init__(self, model: Any, observation: ObservationModel, gains: Any) -> None:
        self.model, self.obs, self.gains = model, observation, gains
        self._cache: dict[tuple[int, bool, int], tuple[np.ndarray, np.ndarray, float]] = {}
        b = observation.blocks
        rows = []
        for name in _LINEAR_ROWS:
            if name in b:
                rows += list(range(b[name].start, b[name].stop))
        self.rows_all = np.array(rows)
        self.align_rows = set(range(b["alignment_linear"].start, b["alignment_linear"].stop)) if "alignment_linear" in b else set()
        lay = model.layout
        d = model.d
        self.seen_idx = (np.arange(lay.index("robot_history", 0, d), lay.index("robot_history", 0, d) + min(model.n, 3))
                         if d > 0 else np.arange(lay["robot_position"].start, lay["robot_position"].start + min(model.n, 3)))
        self.rp = lay["robot_position"]

    def _theta(self, g: int) -> np.ndarray:
        from teleonudge.models.vocabulary import AssistParams

        return self.model.theta(AssistParams.from_vector(self.gains.grid[g]), self.model.params.axis_offset())

    def regime(self, g: int, align: bool, band: int) -> tuple[np.ndarray, np.ndarray, float, float]:
        """(K (nx, ny) with zero columns for unused rows, posterior covariance, alpha, believed
        robot-position std [m])."""
        key = (g, align, band)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        mdl, obs = self.model, self.obs
        th = self._theta(g)
        x0 = mdl.rest_state(th)
        u0 = mdl.holding_force(x0, th)
        a = mdl.state_jacobian(x0, u0, th)
        q = mdl.process_noise_cov(th)
        xb = x0.copy()
        off = np.array([0.0, 0.0, DISTANCE_BANDS[band]])
        xb[self.rp] += off
        xb[self.seen_idx] += off
        phi = obs.phi([Cue.alignment_linear] if align else [])
        c_full = obs.jacobian(xb, th)
        r_full = obs.noise_var(xb, th, phi)
        rows = [i for i in self.rows_all if align or i not in self.align_rows]
        c, r = c_full[rows], np.diag(r_full[rows])
        try:
            p = scipy.linalg.solve_discrete_are(a.T, c.T, q + 1e-14 * np.eye(mdl.nx), r)
        except (np.linalg.LinAlgError, ValueError):
            p = np.eye(mdl.nx) * 1e-4
            for _ in range(3000):
                s = c @ p @ c.T + r
                k = p @ c.T @ np.linalg.inv(s)
                p = a @ (p - k @ c @ p) @ a.T + q
        p = 0.5 * (p + p.T)
        s = c @ p @ c.T + r
        k_rows = np.linalg.solve(s, c @ p).T  # P C^T S^-1
        post = p - k_rows @ c @ p
        post = 0.5 * (post + post.T)
        k = np.zeros((mdl.nx, obs.ny))
        k[:, rows] = k_rows
        var = float(np.mean(np.diag(post)[self.rp]))
        alpha = self.gains.phases.uncertainty.factor(var)
        self._cache[key] = (k, post, alpha, math.sqrt(max(var, 0.0)))
        return self._cache[key]


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


def _splitmix64(z: np.ndarray) -> np.ndarray:
    """SplitMix64's output function (Steele, Lea & Flood 2014), vectorised over uint64."""
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


def counter_normals(keys: np.ndarray, counters: np.ndarray, m: int) -> np.ndarray:
    """(n, m) standard normal draws, row r from the counter-based stream (keys[r], counters[r]):
    SplitMix64 of key + golden * (counter * 2m + lane) gives uniform 53-bit doubles, paired by
    Box-Muller. Vectorised over rows, so each trial of a batch has its own reproducible stream."""
    n = keys.shape[0]
    half = (m + 1) // 2
    lanes = np.arange(2 * half, dtype=np.uint64)
    with np.errstate(over="ignore"):
        base = keys[:, None] + _GOLDEN * (counters[:, None] * np.uint64(2 * half) + lanes[None, :] + np.uint64(1))
        bits = _splitmix64(base)
    u = ((bits >> np.uint64(11)).astype(np.float64) + 0.5) * (1.0 / 9007199254740992.0)  # (0, 1)
    u1, u2 = u[:, :half], u[:, half:]
    r = np.sqrt(-2.0 * np.log(u1))
    z = np.concatenate([r * np.cos(2 * np.pi * u2), r * np.sin(2 * np.pi * u2)], axis=1)
    return z[:, :m] if n else np.zeros((0, m))


_BELIEFS: dict[str, SteadyStateBelief] = {}
_FUNCS: dict[tuple[str, str], Any] = {}
_FACTORS: dict[tuple[str, bytes], np.ndarray] = {}


def _belief_for(model: Any, obs: ObservationModel, gains: Any) -> SteadyStateBelief:
    key = model.params.fingerprint() + gains.params.fingerprint()
    if key not in _BELIEFS:
        _BELIEFS[key] = SteadyStateBelief(model, obs, gains)
    return _BELIEFS[key]


def _compiled(obj: Any, key: str, kind: str) -> Any:
    k = (key, kind)
    if k not in _FUNCS:
        _FUNCS[k] = {"step": BatchStep, "outputs": BatchOutputs, "observation": BatchObservation}[kind](obj)
    return _FUNCS[k]


def run_batch(jobs: list[TrialJob], context: StudyContext = StudyContext(), capacity: int = 256) -> list[dict[str, Any]]:
    """Run ``jobs`` (same task, peg and mode) through a batch of at most ``capacity`` trials at
    a time (a finished trial's slot is refilled from the queue); returns the summaries in the
    order of ``jobs``. Every trial draws its noise from its own seeded streams, so its result
    does not depend on its batch companions (nor on the capacity)."""
    if not jobs:
        return []
    key = {(j.spec.task, j.spec.peg, j.spec.mode) for j in jobs}
    if len(key) != 1:
        raise ParameterError(f"a batch needs one task, peg and mode; got {sorted(key)}")
    return _Batch(jobs, context, capacity).run()


class _Batch:
    """Batch state as arrays (one row per slot); per-trial Python objects for events."""

    def __init__(self, jobs: list[TrialJob], context: StudyContext, capacity: int) -> None:
        if capacity < 1:
            raise ParameterError(f"capacity must be >= 1, got {capacity}")
        self.jobs, self.context = list(jobs), context
        self.C = min(capacity, len(self.jobs))
        first = _ModelTrial(self.jobs[0], context, batched=True)
        self._first_trial = first
        self.model, self.dt, self.cfg, self.mode = first.model, first.dt, first.cfg, first.mode
        self.world_def = first.world_def
        self.dynamic = self.mode.uses_recommender
        self.fingerprint = cache.fingerprint(self.model.params)
        self.step = _compiled(self.model, self.fingerprint, "step")
        self.outputs = _compiled(self.model, self.fingerprint, "outputs")
        self.obs = first.obs_internal
        self.cobs = _compiled(self.obs, self.fingerprint + repr(first.obs_world_nominal), "observation")
        self.belief = _belief_for(self.model, first.obs_internal, first.gains)
        self.gains = first.gains
        mdl = self.model
        C = self.C
        self.nx, self.nu, self.nth = mdl.nx, mdl.nu, mdl.ntheta
        lay = mdl.layout
        self.rp, self.rv, self.hp, self.hv = lay["robot_position"], lay["robot_velocity"], lay["handle_position"], lay["handle_velocity"]
        from .participants import trial_condition

        self.dmax = max(trial_condition(j.traits, j.spec.index, self.dt, context.learning).operator.reaction_delay
                        for j in self.jobs)
        self.dmax = int(round(self.dmax / self.dt))
        z = lambda *shape: np.zeros((C, *shape))  # noqa: E731
        self.X, self.MU, self.U = z(self.nx), z(self.nx), z(self.nu)
        self.PEND = z(max(1, self.dmax), self.nu)
        self.scale, self.sig0, self.sig1, self.umax = z(), z(), z(), np.ones(C)
        self.delay = np.zeros(C, dtype=int)
        self.TH_INT, self.TH_OBS, self.TH_DYN = z(self.nth), z(self.nth), z(self.nth)
        self.PHI = z(len(INFO_CUES))
        self.XREF, self.UREF, self.KP = z(self.nx), z(self.nu), z(self.nu, self.nx)
        self.G = np.zeros(C, dtype=int)
        self.ALIGN, self.DCUE = np.zeros(C, dtype=bool), np.zeros(C, dtype=bool)
        self.REF, self.TOL = z(3), z()
        self.SLOW, self.PROG, self.SUCC = np.full(C, -np.inf), z(), np.full(C, np.nan)
        self.ASSIST, self.GRASP, self.BSTD = z(4), z(), np.full(C, 0.01)
        self.K0 = np.zeros(C, dtype=int)
        self.KEY = np.zeros(C, dtype=np.uint64)
        self.CTR = np.zeros(C, dtype=np.uint64)
        self.LIMIT = np.zeros(C, dtype=int)
        self.active = np.zeros(C, dtype=bool)
        self.trials: list[_ModelTrial | None] = [None] * C
        self.job_index = np.zeros(C, dtype=int)
        self.rows: list[tuple[list, list, list]] = [([], [], []) for _ in range(C)]
        self.reanchors: list[list[np.ndarray]] = [[] for _ in range(C)]
        self.results: list[dict[str, Any] | None] = [None] * len(self.jobs)
        self.next_job = 0
        self.wall_start: dict[int, float] = {}
        if self.world_def.task_name == "insertion":
            self.mouth = self.world_def.mouth_w()
            self.cc = first.coordinator.config
        tr0 = first
        self.div_decide, self.div_coord, self.div_oplog = tr0.div_decide, tr0.div_coord, tr0.div_oplog

    # -- admitting a trial into a slot ------------------------------------------------------------
    def _admit(self, slot: int, k: int) -> None:
        ji = self.next_job
        self.next_job += 1
        tr = self._first_trial if ji == 0 else _ModelTrial(self.jobs[ji], self.context, batched=True)
        self.wall_start[ji] = _time.perf_counter()
        self.trials[slot] = tr
        self.job_index[slot] = ji
        mdl = self.model
        op = tr.participant.follower.params
        self.X[slot] = tr.world.x
        self.MU[slot] = tr.world.x  # FollowerOperator starts its belief at the true rest state
        self.scale[slot] = tr.job.traits.perception_noise_scale
        self.sig0[slot], self.sig1[slot], self.umax[slot] = op.motor_noise_std, op.motor_noise_fraction, op.max_force
        self.delay[slot] = tr.participant.follower.reaction_steps
        hold = mdl.holding_force(tr.world.x, tr.world.theta)
        self.PEND[slot] = hold
        self.U[slot] = hold
        self.K0[slot] = k
        # the trial's noise key, drawn from its own world Generator (seeded by the trial's seed)
        self.KEY[slot] = np.uint64(tr.rng_world.integers(0, 2**63, dtype=np.int64))
        self.CTR[slot] = 0
        self.LIMIT[slot] = int(math.floor(tr.job.spec.time_limit / self.dt + 1e-9))
        self.rows[slot] = ([], [], [])
        self.reanchors[slot] = []
        tr.participant.reanchor = self.reanchors[slot].append  # applied to the batch arrays
        tr._belief_std = (lambda j=slot: float(self.BSTD[j]))  # the steady-state belief's std
        tr._start_mark()
        if self.world_def.task_name == "insertion":
            tr.participant.start(self.world_def.to_model(self.world_def.mouth_w()), self.world_def.task.active_peg, "task")
        else:
            tr._next_part(0.0)
        self.active[slot] = True
        self._refresh(slot)

    # -- per-trial state that changes on events -------------------------------------------------
    def _refresh(self, i: int) -> None:
        tr = self.trials[i]
        p = tr.participant
        mdl = self.model
        goal = p.goal()
        th_int = mdl.theta(p.perceived, goal)
        x_ref, u_ref, kp = p.follower._reference(p.phase, th_int)
        self.TH_INT[i], self.XREF[i], self.UREF[i], self.KP[i] = th_int, x_ref, u_ref, kp
        self.TH_OBS[i] = mdl.theta(tr.assist, goal)
        self.TH_DYN[i] = tr._theta_dynamics()
        self.G[i] = tr.gains.grid_index(th_int)
        spec = p.truth.phases.phases[p.truth.index]
        self.REF[i] = p.truth.reference(spec.name, p.targets)[:3]
        self.TOL[i] = spec.tolerance
        self._refresh_cues(i)
        self.PHI[i] = ObservationModel.phi(tuple((tr.shown | self.mode.indicator_cues) & set(INFO_CUES)))
        self.SLOW[i] = p._slow_until
        self.PROG[i] = tr._progress_at
        self.SUCC[i] = np.nan if tr.success_at is None else tr.success_at
        self.ASSIST[i] = tr.assist.as_vector()
        self.GRASP[i] = 1.0 if tr.grasped else 0.0

    def _refresh_cues(self, i: int) -> None:
        p = self.trials[i].participant
        noticed = p.noticed | p._indicators_seen
        self.ALIGN[i] = Cue.alignment_linear in noticed
        self.DCUE[i] = Cue.distance in noticed

    def _sync_out(self, i: int) -> None:
        tr = self.trials[i]
        tr.world.x = self.X[i].copy()
        tr.world.theta = self.TH_DYN[i].copy()
        tr.participant.last_u = self.U[i].copy()

    # -- logs -----------------------------------------------------------------------------------------
    def _rows(self, tl: np.ndarray, idx: np.ndarray) -> None:
        """One arm and one haptic row per trial in ``idx`` (plant column order), buffered."""
        if idx.size == 0:
            return
        x = self.X[idx]
        cmd, rendered, cf, _, _ = self.outputs(x, self.TH_DYN[idx])
        wd = self.world_def
        n = idx.size
        lever = self.model.params.contact.lever_arm
        shift = wd.tool0_w - wd.p_bh + [0.0, 0.0, wd.tool_offset]
        arm = np.full((n, 58), np.nan)
        arm[:, 0:2] = 5
        arm[:, 30:33] = x[:, self.rp] + shift
        arm[:, 33:37] = (0.0, 1.0, 0.0, 0.0)
        arm[:, 37:40] = x[:, self.rv]
        arm[:, 40:43] = 0.0
        arm[:, 43:46] = cf
        arm[:, 46] = -lever * cf[:, 1]
        arm[:, 47] = lever * cf[:, 0]
        arm[:, 48] = 0.0
        arm[:, 49:52] = cmd + shift
        arm[:, 52:56] = (0.0, 1.0, 0.0, 0.0)
        arm[:, 57] = self.GRASP[idx]
        hap = np.full((n, 51), np.nan)
        hap[:, 0:2] = 5
        hap[:, 2:5] = x[:, self.hp]
        hap[:, 5:9] = (1.0, 0.0, 0.0, 0.0)
        hap[:, 9:12] = x[:, self.hv]
        hap[:, 12:15] = 0.0
        hap[:, 15:18] = rendered
        hap[:, 18:21] = 0.0
        hap[:, 46] = 0.0
        hap[:, 47:51] = self.ASSIST[idx]
        for j, i in enumerate(idx):
            r = self.rows[i]
            r[0].append(tl[j])
            r[1].append(arm[j])
            r[2].append(hap[j])

    def _flush(self, i: int) -> None:
        ts, arm, hap = self.rows[i]
        if ts:
            tr = self.trials[i]
            tr.logs.arm.write_rows(np.array(ts), np.stack(arm))
            tr.logs.haptic.write_rows(np.array(ts), np.stack(hap))
            self.rows[i] = ([], [], [])

    # -- the loop ---------------------------------------------------------------------------------------
    def run(self) -> list[dict[str, Any]]:
        for slot in range(self.C):
            self._admit(slot, 0)
        dec = self.cfg.sensor_log_decimation
        hold = self.cfg.success_hold
        k = 0
        while self.active.any():
            idx = np.flatnonzero(self.active)
            ks = k - self.K0[idx]  # each trial's own step count
            tl = ks * self.dt
            if self.dynamic:
                for i, kk in zip(idx, ks):
                    if kk > 0 and kk % self.div_decide == 0:
                        self._sync_out(i)
                        self.trials[i]._decide(kk * self.dt)
            for i, kk in zip(idx[ks % self.div_coord == 0], ks[ks % self.div_coord == 0]):
                tr = self.trials[i]
                t = kk * self.dt
                if self.dynamic:
                    self._sync_out(i)
                    tr._coordinate(t)
                    if kk == 0:
                        tr._decide(t)
                    if self.reanchors[i]:
                        for m in self.reanchors[i]:
                            self.MU[i] = m @ self.MU[i]
                        self.X[i] = tr.world.x
                        self.reanchors[i].clear()
                    self._refresh(i)
                else:
                    p = tr.participant
                    before = p._indicators_seen
                    p.see_cues(t, frozenset(), self.mode.indicator_cues)
                    if p._indicators_seen != before:
                        self._refresh_cues(i)
            sel = ks % dec == 0
            self._rows(tl[sel], idx[sel])
            for i, kk in zip(idx[ks % self.div_oplog == 0], ks[ks % self.div_oplog == 0]):
                self.trials[i].participant.last_u = self.U[i].copy()
                self.trials[i]._log_operator(kk * self.dt)
            finished = (np.isfinite(self.SUCC[idx]) & (tl >= self.SUCC[idx] + hold - 1e-9)) | (ks >= self.LIMIT[idx])
            if finished.any():
                for i, kk in zip(idx[finished], ks[finished]):
                    self._retire(i, int(kk))
                    if self.next_job < len(self.jobs):
                        self._admit(i, k)  # its first step is this step
                idx = np.flatnonzero(self.active)
                ks = k - self.K0[idx]
                tl = ks * self.dt
                fresh = ks == 0
                if fresh.any():  # freshly admitted trials log their first row now
                    self._rows(tl[fresh], idx[fresh])
            if idx.size == 0:
                break
            self._numeric_step(idx, tl)
            k += 1
            self._events(idx, (ks + 1) * self.dt)
            if k % 500 == 0:
                for i in idx:
                    self._flush(i)
        return [r for r in self.results]

    def _noise(self, idx: np.ndarray, ny: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each trial's own standard normal draws for one step (perception, motor, process), from
        its counter-based stream: its results do not depend on its batch companions."""
        nu, nw = self.nu, 4 * self.model.n
        z = counter_normals(self.KEY[idx], self.CTR[idx], ny + nu + nw)
        self.CTR[idx] += 1
        return z[:, :ny], z[:, ny:ny + nu], z[:, ny + nu:]

    def _numeric_step(self, idx: np.ndarray, tl: np.ndarray) -> None:
        obs, mdl = self.obs, self.model
        n = idx.size
        X, MU = self.X[idx], self.MU[idx]
        th_obs, th_int = self.TH_OBS[idx], self.TH_INT[idx]
        zy, zu, zw = self._noise(idx, obs.ny)
        y = self.cobs.observe(X, th_obs)
        y += self.scale[idx, None] * np.sqrt(self.cobs.noise_var(X, th_obs, self.PHI[idx])) * zy
        h = self.cobs.observe(MU, th_int)
        inno = y - h
        vis = obs.blocks["robot_visual"]
        rel = h[:, vis.start:vis.start + 3]
        band = np.searchsorted(_BAND_EDGES, np.linalg.norm(rel, axis=1))
        code = self.G[idx] * 8 + self.ALIGN[idx] * 4 + band
        post = MU.copy()
        alpha = np.empty(n)
        si = self.belief.seen_idx
        eps = obs.params.distance_smoothing
        r_d = obs.params.distance_std ** 2
        drow = obs.blocks["distance"].start
        for c in np.unique(code):
            js = np.flatnonzero(code == c)
            k_gain, p_post, a, std = self.belief.regime(int(c // 8), bool((c // 4) % 2), int(c % 4))
            post[js] += np.einsum("bj,ij->bi", inno[js], k_gain)  # no BLAS: rows independent of the batch
            alpha[js] = a
            self.BSTD[idx[js]] = std
            dj = js[self.DCUE[idx[js]]]
            if dj.size:  # the distance cue: a scalar update along the line of sight
                r1 = rel[dj] + (post[dj][:, si] - MU[dj][:, si])
                d1 = np.sqrt(np.sum(r1 * r1, axis=1) + eps * eps)
                cvec = r1 / d1[:, None]
                pc = np.einsum("mi,ij->mj", cvec, p_post[si, :])
                s_d = np.einsum("mi,ij,mj->m", cvec, p_post[np.ix_(si, si)], cvec) + r_d
                post[dj] += pc * ((y[dj, drow] - d1) / s_d)[:, None]
        # the phase LQG on the belief predicted over the reaction delay through the internal
        # (nonlinear) model, as the exact engine's Smith predictor (a linearised prediction
        # overrates a saturated guidance field far from the target)
        xhat = post
        delays = self.delay[idx]
        if self.dmax:
            xhat = post.copy()
            for j in range(self.dmax):
                rows = np.flatnonzero(delays > j)
                if rows.size == 0:
                    break
                xhat[rows] = self.step(xhat[rows], self.PEND[idx[rows], j], th_int[rows])
        umax = self.umax[idx, None]
        uref = self.UREF[idx]
        fb = np.einsum("bij,bj->bi", self.KP[idx], xhat - self.XREF[idx])
        u = np.clip(uref - alpha[:, None] * fb, -umax, umax)
        gf = np.where(tl < self.SLOW[idx], self.cfg.speed_warning_slowdown, 1.0)
        if (gf != 1.0).any():
            u = np.clip(uref + gf[:, None] * (u - uref), -umax, umax)
        uexec = u
        if self.dmax:
            uexec = u.copy()
            has = delays > 0
            if has.any():
                rows = idx[has]
                uexec[has] = self.PEND[rows, 0]
                self.PEND[rows, :-1] = self.PEND[rows, 1:]
                self.PEND[rows, delays[has] - 1] = u[has]
        applied = uexec + (self.sig0[idx, None] + self.sig1[idx, None] * np.abs(uexec)) * zu
        self.MU[idx] = self.step(post, uexec, th_int)
        th_dyn = self.TH_DYN[idx]
        xn = self.step(X, applied, th_dyn)
        uniq, inv = np.unique(th_dyn[:, :3], axis=0, return_inverse=True)
        for g in range(uniq.shape[0]):
            js = np.flatnonzero(inv.reshape(-1) == g)
            xn[js] += np.einsum("bj,ij->bi", zw[js], self._factor(th_dyn[js[0]]))
        ok = np.all(np.isfinite(xn), axis=1)
        if not ok.all():
            bad = idx[~ok][0]
            raise ParameterError(f"trial {self.trials[bad].job.spec.trial_id}: the model state became non-finite "
                                 f"at t = {tl[np.flatnonzero(~ok)[0]]:.3f} s")
        self.X[idx] = xn
        self.U[idx] = applied

    def _factor(self, theta: np.ndarray) -> np.ndarray:
        key = (self.fingerprint, theta[:3].tobytes())
        if key not in _FACTORS:
            _FACTORS[key] = self.model.process_noise_factor(theta)
        return _FACTORS[key]

    def _events(self, idx: np.ndarray, tl: np.ndarray) -> None:
        """Phase progress, insertion success and stalls: the trial's own logic where due."""
        pos = self.X[idx][:, self.rp]
        due = np.linalg.norm(pos[:, :3] - self.REF[idx], axis=1) <= self.TOL[idx]
        if self.world_def.task_name == "insertion":
            tip = pos - self.world_def.p_bh + self.world_def.tool0_w
            inserted = (self.mouth[2] - tip[:, 2] >= self.cc.insertion_depth) & \
                (np.hypot(tip[:, 0] - self.mouth[0], tip[:, 1] - self.mouth[1]) <= self.cc.insertion_lateral) & \
                ~np.isfinite(self.SUCC[idx])
            due |= inserted
        due |= tl - self.PROG[idx] >= self.cfg.stall_time
        for i, t in zip(idx[due], tl[due]):
            tr = self.trials[i]
            tr._now = float(t)
            self._sync_out(i)
            tr._task_step(float(t))
            self._refresh(i)

    def _retire(self, i: int, k_end: int) -> None:
        import json
        from pathlib import Path

        tr = self.trials[i]
        spec = tr.job.spec
        self._flush(i)
        self.active[i] = False
        t_end = k_end * self.dt
        success = tr.success_at is not None
        reason = "success" if success else "timeout"
        try:
            if not success:
                tr._event(t_end, TaskEvent.timeout)
                tr.logs.recommender.success(t_end, False, task=spec.task, reason="timeout")
            self._sync_out(i)
            tr._decide(t_end, done=True)
            ji = int(self.job_index[i])
            summary = {
                "trial_id": spec.trial_id, "key": tr.job.key, "participant": spec.participant, "task": spec.task,
                "mode": spec.mode, "recommender": tr.job.recommender, "arm": tr.job.arm or tr.job.recommender,
                "fidelity": "model", "engine": "batched", "index": spec.index, "seed": spec.seed, "success": success,
                "completion_time": (tr.success_at if success else min(t_end, spec.time_limit)),
                "end_reason": reason, "simulated_time": t_end,
                "wall_time": _time.perf_counter() - self.wall_start[ji],  # shared with its batch companions
                "parts_placed": len(tr.placed), "fallbacks": tr.nudge.fallbacks, "clamps": tr.nudge.clamps, **tr.counts,
            }
            tr.logs.recommender.trial(t_end, "end", success=success, end_reason=reason,
                                      completion_time=summary["completion_time"])
        finally:
            tr.logs.close()
        stable = {k: v for k, v in summary.items() if k != "wall_time"}
        (Path(tr.job.out) / "summary.json").write_text(json.dumps(stable, sort_keys=True, indent=1) + "\n")
        self.results[ji] = summary
        self.trials[i] = None if self.next_job >= len(self.jobs) else self.trials[i]
