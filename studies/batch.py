"""The batched model-level engine: many trials stepped at once as arrays.

The exact engine (:mod:`teleonudge.studies.trial`) runs one
:class:`~teleonudge.follower.operator.FollowerOperator` per trial — a full EKF on the 24-state
delayed model every 10 ms, about 1.7 ms per step. The batched engine runs B trials of the same
world model (task, peg, feedback mode) together, their state as arrays (one row per trial), and
steps every trial with one compiled C loop (:class:`~teleonudge.studies.compiled.FusedTrials`:
CasADi's generated C of the model and the observation, plus the loop below) until the trial
next needs Python — a decision, coordination or operator-log step, a task event, or its end.
Each trial keeps its own step count, so none waits for its companions. Per step:

- **world**: the :class:`~teleonudge.models.teleop.TeleopModel` step (CasADi's code), process
  noise through the Cholesky factor of Q(theta), observations through the observation model
  (noise std scaled per participant); the noise from the trial's own counter-based stream
  (:func:`counter_normals`);
- **participant belief**: the follower's EKF with its covariance replaced by the *steady state*
  of its Riccati recursion for the participant's current regime — the nearest gain-grid point
  of the perceived parameters, the cues it has noticed, and the distance to the target in four
  bands (the visual noise grows with it) — linearised at rest in free space as the LQG gains are
  (the classical infinite-horizon LQG: LQR gains with a steady-state Kalman filter; the regimes
  are derived offline with the gains — :func:`prepare_beliefs`, run by ``prepare_trial`` — and
  kept in the disk cache, and computed on first use where that has not run). The mean is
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
  guidance field that is off) is not run and no ``target``/``sequence`` records are written;
  without standard indicators either (manual, base) the trial does not stop at f_dist at all.

Logs are the plant's formats: the loop fills each trial's row buffer, written in blocks
(:meth:`SensorLogWriter.write_rows`). Without a C compiler the same steps run in numpy, one step
of all trials per call (``tests/studies`` checks that both give the same logs to round-off).
"""

from __future__ import annotations

import functools
import math
import sys
import time as _time
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg

from teleonudge.models.config import ParameterError
from teleonudge.models.observation import INFO_CUES, ObservationModel
from teleonudge.models.vocabulary import Cue, TaskEvent

from . import cache
from .compiled import (FUSED_ARRAYS, FUSED_PARAMS, STATUS_BOUNDARY, STATUS_EVENT, STATUS_FINISHED, STATUS_NONFINITE,
                       STATUS_ROWS_FULL,
                       BatchObservation, BatchOutputs, BatchStep, FusedTrials)
from .trial import StudyContext, TrialJob, _ModelTrial

__all__ = ["run_batch", "prepare_beliefs", "SteadyStateBelief", "DISTANCE_BANDS"]

#: Representative distances [m] of the four distance bands of the belief regimes.
DISTANCE_BANDS = (0.005, 0.02, 0.06, 0.15)
_BAND_EDGES = (0.01, 0.035, 0.1)
_LINEAR_ROWS = ("handle_position", "robot_visual", "alignment_linear")
_CUE_INDEX = {c: i for i, c in enumerate(INFO_CUES)}
_INFO_SET = frozenset(INFO_CUES)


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

    #: version of the regime file format (:meth:`save`)
    FORMAT = "teleonudge.belief-regimes/1"

    def cache_key(self) -> str:
        """What the regimes are computed from, hashed: the internal model, the observation model,
        the gain grid and phases (alpha), the bands and the linear rows, and the numeric
        libraries (a regime file is reused only where it would be derived again bit for bit)."""
        import hashlib
        import json

        blob = json.dumps({
            "format": self.FORMAT, "model": self.model.params.fingerprint(), "observation": repr(self.obs.params),
            "gains": self.gains.params.fingerprint(), "grid": hashlib.sha256(np.ascontiguousarray(self.gains.grid).tobytes()).hexdigest(),
            "phases": repr(self.gains.phases), "bands": DISTANCE_BANDS, "rows": _LINEAR_ROWS,
            "numpy": np.__version__, "scipy": scipy.__version__, "code": _regime_code_digest(),
        }, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:20]

    def derive_all(self) -> int:
        """Compute every regime (grid point x alignment cue x distance band); returns how many."""
        keys = [(g, align, band) for g in range(self.gains.grid.shape[0]) for align in (False, True)
                for band in range(len(DISTANCE_BANDS))]
        for key in keys:
            self.regime(*key)
        return len(keys)

    def save(self, path: str | Path) -> Path:
        """Write the computed regimes to ``path`` (.npz; :func:`prepare_beliefs` writes the cache
        file through :func:`~teleonudge.studies.cache.store_atomically`)."""
        path = Path(path)
        keys = sorted(self._cache)
        arrays = {
            "format": np.array(self.FORMAT), "key": np.array(self.cache_key()),
            "regimes": np.array(keys, dtype=np.int64).reshape(-1, 3),
            "gain": np.array([self._cache[k][0] for k in keys]), "posterior": np.array([self._cache[k][1] for k in keys]),
            "alpha": np.array([self._cache[k][2] for k in keys]), "std": np.array([self._cache[k][3] for k in keys]),
        }
        with open(path, "wb") as fh:
            np.savez(fh, **arrays)
        return path

    def load(self, path: str | Path) -> bool:
        """Take the regimes of a file :meth:`save` wrote for the same :meth:`cache_key`; False
        (nothing taken) for a missing, stale or unreadable file — the regimes are then computed."""
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["format"]) != self.FORMAT or str(z["key"]) != self.cache_key():
                    return False
                regimes, gain, post, alpha, std = z["regimes"], z["gain"], z["posterior"], z["alpha"], z["std"]
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):  # missing or torn
            return False
        n, nx = regimes.shape[0], self.model.nx
        if (regimes.shape != (n, 3) or gain.shape != (n, nx, self.obs.ny) or post.shape != (n, nx, nx)
                or alpha.shape != (n,) or std.shape != (n,)):
            return False  # written for other dimensions (or altered): nothing taken
        for j, (g, align, band) in enumerate(regimes.tolist()):
            self._cache[(int(g), bool(align), int(band))] = (gain[j], post[j], float(alpha[j]), float(std[j]))
        return True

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


_BELIEFS: dict[tuple[str, str, str, int], SteadyStateBelief] = {}


@functools.cache
def _regime_code_digest() -> str:
    """SHA-256 of the source of the code a regime's numbers come from (this module, the
    teleoperation and observation models, the phases' uncertainty factor) and of CasADi's
    version: a regime file derived by other code is not taken for this code's."""
    import hashlib
    import inspect

    import casadi

    from teleonudge.follower import lqg
    from teleonudge.models import observation, teleop

    h = hashlib.sha256(casadi.__version__.encode())
    for module in (sys.modules[__name__], teleop, observation, lqg):
        h.update(Path(inspect.getsourcefile(module)).read_bytes())
    return h.hexdigest()[:20]


_FUNCS: dict[tuple, Any] = {}
_FACTORS: dict[tuple[str, bytes], np.ndarray] = {}


def _regime_file(task: str, belief: SteadyStateBelief) -> Path:
    return cache.cache_dir() / f"beliefs-{task}-{belief.cache_key()}.npz"


def _belief_for(model: Any, obs: ObservationModel, gains: Any, task: str) -> SteadyStateBelief:
    """The steady-state belief of (internal model, observation model, gains), once per process,
    with the regimes :func:`prepare_beliefs` derived (if it has run on this machine)."""
    key = (model.params.fingerprint(), repr(obs.params), gains.params.fingerprint(), id(gains))
    if key not in _BELIEFS:
        belief = _BELIEFS[key] = SteadyStateBelief(model, obs, gains)
        belief.load(_regime_file(task, belief))
    return _BELIEFS[key]


def prepare_beliefs(model: Any, obs: ObservationModel, gains: Any, task: str) -> Path:
    """Derive every belief regime of the batched engine for this internal model, observation
    model and gain grid, offline (as the gains are), into the disk cache — once per machine; the
    batched engine's trials then only look them up. Returns the file."""
    belief = _belief_for(model, obs, gains, task)
    path = _regime_file(task, belief)
    if not path.is_file() or not belief.load(path):
        belief.derive_all()
        cache.store_atomically(path, belief.save)
    return path


def _compiled(obj: Any, key: str, kind: str) -> Any:
    k = (key, kind)
    if k not in _FUNCS:
        _FUNCS[k] = {"step": BatchStep, "outputs": BatchOutputs, "observation": BatchObservation}[kind](obj)
    return _FUNCS[k]


_ROW_CAPACITY = 200  # buffered sensor rows per trial (written in blocks when fewer than _MAX_CHUNK + 1 are left;
#                     the loop itself stops at a full buffer, STATUS_ROWS_FULL, so any capacity >= 1 is safe)
_MAX_CHUNK = 64  # at most this many steps per trial per call of the fused loop
_ARM_WIDTH, _HAP_WIDTH = 58, 51  # plant arm / haptic sensor columns after t
_TOP_DOWN = (0.0, 1.0, 0.0, 0.0)


def _prefill_rows(arm: np.ndarray, hap: np.ndarray) -> None:
    """The constant columns of the sensor-row buffers (plant column order): joints NaN, states
    5 (engaged), the top-down tool orientation, zero angular velocities and torques; the loop
    writes the rest of each row."""
    arm[...] = np.nan
    arm[..., 0:2] = 5
    arm[..., 33:37] = _TOP_DOWN
    arm[..., 40:43] = 0.0
    arm[..., 48] = 0.0
    arm[..., 52:56] = _TOP_DOWN
    hap[...] = np.nan
    hap[..., 0:2] = 5
    hap[..., 5:9] = (1.0, 0.0, 0.0, 0.0)
    hap[..., 12:15] = 0.0
    hap[..., 18:21] = 0.0
    hap[..., 46] = 0.0


def _fused(model: Any, obs: ObservationModel, dims: dict[str, int], key: str) -> FusedTrials | None:
    k = (key, "fused", tuple(sorted(dims.items())))
    if k not in _FUNCS:
        _FUNCS[k] = FusedTrials(model, obs, dims)
    return _FUNCS[k] if _FUNCS[k].compiled else None


def run_batch(jobs: list[TrialJob], context: StudyContext = StudyContext(), capacity: int = 256,
              compiled: bool = True) -> list[dict[str, Any]]:
    """Run ``jobs`` (same task, peg and mode) through a batch of at most ``capacity`` trials at
    a time (a finished trial's slot is refilled from the queue); returns the summaries in the
    order of ``jobs``. Every trial draws its noise from its own seeded streams, so its result
    does not depend on its batch companions (nor on the capacity). ``compiled = False`` steps the
    trials with the numpy fallback (the same operations; used without a C compiler). Every
    summary's ``kernel`` says which ran ("compiled" or "numpy")."""
    if not jobs:
        return []
    key = {(j.spec.task, j.spec.peg, j.spec.mode) for j in jobs}
    if len(key) != 1:
        raise ParameterError(f"a batch needs one task, peg and mode; got {sorted(key)}")
    return _Batch(jobs, context, capacity, compiled).run()


class _Batch:
    """Batch state as arrays (one row per slot); per-trial Python objects for events.

    Every slot keeps its own step count ``KS``: the fused loop (:class:`~teleonudge.studies.
    compiled.FusedTrials`) steps each trial until its next *boundary* (a step at which the
    per-trial Python runs: decisions, coordination, operator log), a task event or its end; the
    Python below handles those and calls the loop again. Trials never wait for each other."""

    def __init__(self, jobs: list[TrialJob], context: StudyContext, capacity: int, compiled: bool = True) -> None:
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
        self.obs = first.obs_internal
        self.obs_key = self.fingerprint + repr(first.obs_world_nominal)
        self.belief = _belief_for(self.model, first.obs_internal, first.gains, first.job.spec.task)
        self.gains = first.gains
        mdl, obs = self.model, self.obs
        C = self.C
        self.nx, self.nu, self.nth = mdl.nx, mdl.nu, mdl.ntheta
        self.nw = 4 * mdl.n
        lay = mdl.layout
        self.rp, self.rv, self.hp, self.hv = lay["robot_position"], lay["robot_velocity"], lay["handle_position"], lay["handle_velocity"]
        from .participants import trial_condition

        self.dmax = max(trial_condition(j.traits, j.spec.index, self.dt, context.learning).operator.reaction_delay
                        for j in self.jobs)
        self.dmax = int(round(self.dmax / self.dt))
        nx, nu, nth, ny, nw = self.nx, self.nu, self.nth, obs.ny, self.nw
        cap = self.row_capacity = _ROW_CAPACITY
        shapes: dict[str, tuple[tuple[int, ...], Any]] = {
            "X": ((nx,), float), "MU": ((nx,), float), "U": ((nu,), float), "PEND": ((max(1, self.dmax), nu), float),
            "DELAY": ((), np.int64), "TH_INT": ((nth,), float), "TH_OBS": ((nth,), float), "TH_DYN": ((nth,), float),
            "PHI": ((len(INFO_CUES),), float), "XREF": ((nx,), float), "UREF": ((nu,), float), "KP": ((nu, nx), float),
            "KB": ((4, nx, ny), float), "PS": ((4, 3, nx), float), "ALPHA": ((4,), float), "STD": ((4,), float),
            "BSTD": ((), float), "DCUE": ((), np.int64), "SLOW": ((), float), "SCALE": ((), float), "SIG0": ((), float),
            "SIG1": ((), float), "UMAX": ((), float), "KEY": ((), np.uint64), "CTR": ((), np.uint64),
            "FAC": ((nx, nw), float), "REF": ((3,), float), "TOL": ((), float), "PROG": ((), float), "SUCC": ((), float),
            "LIMIT": ((), np.int64), "GRASP": ((), float), "ASSIST": ((4,), float), "KS": ((), np.int64),
            "NEXT": ((), np.int64), "STATUS": ((), np.int64), "NROW": ((), np.int64), "ROWT": ((cap,), float),
            "ARM": ((cap, _ARM_WIDTH), float), "HAP": ((cap, _HAP_WIDTH), float),
        }
        self.A = {name: np.zeros((C, *shape), dtype=dt) for name, (shape, dt) in shapes.items()}
        for name, arr in self.A.items():
            setattr(self, name, arr)  # the same arrays: every write below is in place
        self.SLOW[:] = -np.inf
        self.SUCC[:] = np.nan
        self.BSTD[:] = 0.01
        self.UMAX[:] = 1.0
        _prefill_rows(self.ARM, self.HAP)
        self.G = np.zeros(C, dtype=int)
        self.ALIGN = np.zeros(C, dtype=bool)
        self.active = np.zeros(C, dtype=bool)
        self.trials: list[_ModelTrial | None] = [None] * C
        self.job_index = np.zeros(C, dtype=int)
        self.reanchors: list[list[np.ndarray]] = [[] for _ in range(C)]
        self._keys: list[dict[str, Any]] = [{} for _ in range(C)]  # what each slot's arrays were last computed from
        self._grid: dict[bytes, int] = {}
        self._laws: dict[tuple[str, bytes], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # (x_ref, u_ref, K) per (phase, theta)
        self.results: list[dict[str, Any] | None] = [None] * len(self.jobs)
        self.next_job = 0
        self.wall_start: dict[int, float] = {}
        wd = self.world_def
        self.insertion = wd.task_name == "insertion"
        if self.insertion:
            self.mouth = wd.mouth_w()
            self.cc = first.coordinator.config
        tr0 = first
        self.div_decide, self.div_coord, self.div_oplog = tr0.div_decide, tr0.div_coord, tr0.div_oplog
        # coordination steps run Python only with a recommender (coordinator, nudge manager) or
        # standard indicators to glance at; otherwise (manual, base) they change nothing: the
        # participant is shown no cue and has no indicator to notice, which draws no random number
        self.coordinating = self.dynamic or bool(self.mode.indicator_cues)
        self.shift = wd.tool0_w - wd.p_bh + [0.0, 0.0, wd.tool_offset]
        self.lever = self.model.params.contact.lever_arm
        par = {"dt": self.dt, "decimation": self.cfg.sensor_log_decimation, "success_hold": self.cfg.success_hold,
               "slowdown": self.cfg.speed_warning_slowdown, "distance_smoothing": obs.params.distance_smoothing,
               "distance_var": obs.params.distance_std ** 2, "edge0": _BAND_EDGES[0], "edge1": _BAND_EDGES[1],
               "edge2": _BAND_EDGES[2], "stall_time": self.cfg.stall_time, "insertion": float(self.insertion),
               "insertion_depth": self.cc.insertion_depth if self.insertion else 0.0,
               "insertion_lateral": self.cc.insertion_lateral if self.insertion else 0.0,
               "lever_arm": self.lever, "row_capacity": cap, "pend_depth": max(1, self.dmax)}
        for k in range(3):
            par[f"mouth{k}"] = self.mouth[k] if self.insertion else 0.0
            par[f"p_bh{k}"], par[f"tool{k}"], par[f"shift{k}"] = wd.p_bh[k], wd.tool0_w[k], self.shift[k]
        self.A["PAR"] = self.PAR = np.array([float(par[k]) for k in FUSED_PARAMS])
        b = obs.blocks
        si = self.belief.seen_idx
        dims = {"NX": nx, "NU": nu, "NTH": nth, "NY": ny, "NW": nw, "NZ": ny + nu + nw, "NPHI": len(INFO_CUES),
                "VIS": b["robot_visual"].start, "DROW": b["distance"].start, "SI0": si[0], "SI1": si[1], "SI2": si[2],
                "RP": self.rp.start, "RV": self.rv.start, "HP": self.hp.start, "HV": self.hv.start,
                "ARM_W": _ARM_WIDTH, "HAP_W": _HAP_WIDTH}
        if len(si) != 3 or any(self.A[n].shape[1:] != (3,) for n in ("REF",)) or self.nu != 3:
            raise ParameterError("the batched engine needs a 3-D robot (n = 3)")
        self.fused = _fused(self.model, obs, dims, self.obs_key) if compiled else None
        #: which implementation steps the trials (in every summary): "compiled" (the fused C loop) or
        #: "numpy" (asked for with ``compiled = False``, or no compiler / a failed build, which warns)
        self.kernel = "compiled" if self.fused is not None else "numpy"
        self.table = np.array([self.A[n].ctypes.data for n in FUSED_ARRAYS], dtype=np.uint64)

    # -- admitting a trial into a slot ------------------------------------------------------------
    def _admit(self, slot: int) -> None:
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
        self.SCALE[slot] = tr.job.traits.perception_noise_scale
        self.SIG0[slot], self.SIG1[slot], self.UMAX[slot] = op.motor_noise_std, op.motor_noise_fraction, op.max_force
        self.DELAY[slot] = tr.participant.follower.reaction_steps
        hold = mdl.holding_force(tr.world.x, tr.world.theta)
        self.PEND[slot] = hold
        self.U[slot] = hold
        self.KS[slot] = 0
        self.NROW[slot] = 0
        # the trial's noise key, drawn from its own world Generator (seeded by the trial's seed)
        self.KEY[slot] = np.uint64(tr.rng_world.integers(0, 2**63, dtype=np.int64))
        self.CTR[slot] = 0
        self.LIMIT[slot] = int(math.floor(tr.job.spec.time_limit / self.dt + 1e-9))
        self.reanchors[slot] = []
        self._keys[slot] = {}
        tr.participant.reanchor = self.reanchors[slot].append  # applied to the batch arrays
        tr._belief_std = (lambda j=slot: float(self.BSTD[j]))  # the steady-state belief's std
        tr._start_mark()
        if self.insertion:
            tr.participant.start(self.world_def.to_model(self.world_def.mouth_w()), self.world_def.task.active_peg, "task")
        else:
            tr._next_part(0.0)
        self.active[slot] = True
        self._refresh(slot)

    # -- per-trial state that changes on events -------------------------------------------------
    def _refresh(self, i: int) -> None:
        """The slot's arrays from its trial's Python state (after an event or coordination).
        Each group of arrays is recomputed only when what it is computed from changed: the
        inputs are compared by identity (ground-truth phases, targets and AssistParams are
        replaced, never mutated; the memo holds them, so no id is reused) and the coordinator's
        target by value, so an unchanged trial costs a few comparisons."""
        tr = self.trials[i]
        p = tr.participant
        keys = self._keys[i]
        truth = p.truth
        phase = p.phase
        targets = p.targets
        goal = p.goal()
        perceived, assist = p.perceived, tr.assist
        if not (keys.get("phase") == phase and keys.get("goal") is goal and keys.get("perceived") is perceived):
            th_int = np.concatenate([perceived.as_vector(), goal])  # TeleopModel.theta(perceived, goal)
            key_int = (phase, th_int.tobytes())
            if keys.get("int") != key_int:  # the participant's law and gain-grid point
                law = self._laws.get(key_int)  # every trial of the batch has the same internal model and gains
                if law is None:
                    if len(self._laws) > 4096:
                        self._laws.clear()
                    law = self._laws[key_int] = p.follower._reference(phase, th_int)
                x_ref, u_ref, kp = law
                self.TH_INT[i], self.XREF[i], self.UREF[i], self.KP[i] = th_int, x_ref, u_ref, kp
                g = self._grid.get(key_int[1][:32])  # the grid point depends on the assist entries only
                if g is None:
                    g = self._grid[key_int[1][:32]] = tr.gains.grid_index(th_int)
                self.G[i] = g
                keys["int"], keys["g"] = key_int, int(g)
            keys["phase"], keys["perceived"] = phase, perceived
        if not (keys.get("assist") is assist and keys.get("goal") is goal):
            vec = assist.as_vector()
            self.TH_OBS[i] = np.concatenate([vec, goal])
            self.ASSIST[i] = vec
            keys["assist"] = assist
        st = tr._state
        # the coordinator hands out a new target array at every update: compared by value
        target_tool = st.target_tool.tobytes() if st is not None and st.target_tool is not None else None
        if not ("dyn" in keys and keys["dyn"] is assist and keys["dyn_target"] == target_tool
                and (target_tool is not None or keys.get("goal") is goal)):
            th_dyn = tr._theta_dynamics()
            if not np.array_equal(th_dyn, self.TH_DYN[i]) or "dyn" not in keys:
                self.TH_DYN[i] = th_dyn
                self.FAC[i] = self._factor(th_dyn)
            keys["dyn"], keys["dyn_target"] = assist, target_tool
        keys["goal"] = goal
        ref = keys.get("ref")  # (truth, index, targets): the objects themselves, so no id is reused
        if ref is None or ref[0] is not truth or ref[1] != truth.index or ref[2] is not targets:
            spec = truth.phases.phases[truth.index]
            self.REF[i] = truth.reference(spec.name, targets)[:3]
            self.TOL[i] = spec.tolerance
            keys["ref"] = (truth, truth.index, targets)
        self._refresh_cues(i)
        shown = (tr.shown | self.mode.indicator_cues) & _INFO_SET
        if keys.get("phi") != shown:
            self.PHI[i] = ObservationModel.phi(tuple(shown))
            keys["phi"] = shown
        self.SLOW[i] = p._slow_until
        self.PROG[i] = tr._progress_at
        self.SUCC[i] = np.nan if tr.success_at is None else tr.success_at
        self.GRASP[i] = 1.0 if tr.grasped else 0.0

    def _refresh_cues(self, i: int) -> None:
        p = self.trials[i].participant
        keys = self._keys[i]
        align = Cue.alignment_linear in p.noticed or Cue.alignment_linear in p._indicators_seen
        distance = Cue.distance in p.noticed or Cue.distance in p._indicators_seen
        if keys.get("cues") != (align, distance):
            self.ALIGN[i], self.DCUE[i] = align, distance
            keys["cues"] = (align, distance)
        key = (keys["g"], align)
        if keys.get("regime") == key:
            return
        si = self.belief.seen_idx
        for band in range(len(DISTANCE_BANDS)):  # the regime's gains for each distance band
            k_gain, p_post, alpha, std = self.belief.regime(key[0], key[1], band)
            self.KB[i, band], self.PS[i, band] = k_gain, p_post[si, :]
            self.ALPHA[i, band], self.STD[i, band] = alpha, std
        keys["regime"] = key

    def _sync_out(self, i: int) -> None:
        tr = self.trials[i]
        tr.world.x = self.X[i].copy()
        tr.world.theta = self.TH_DYN[i].copy()
        tr.participant.last_u = self.U[i].copy()

    def _factor(self, theta: np.ndarray) -> np.ndarray:
        key = (self.fingerprint, theta[:3].tobytes())
        if key not in _FACTORS:
            _FACTORS[key] = self.model.process_noise_factor(theta)
        return _FACTORS[key]

    # -- logs -----------------------------------------------------------------------------------------
    def _flush(self, i: int) -> None:
        n = int(self.NROW[i])
        if n:
            tr = self.trials[i]
            tr.logs.arm.write_rows(self.ROWT[i, :n], self.ARM[i, :n])
            tr.logs.haptic.write_rows(self.ROWT[i, :n], self.HAP[i, :n])
            self.NROW[i] = 0

    # -- the loop ---------------------------------------------------------------------------------------
    def run(self) -> list[dict[str, Any]]:
        for slot in range(self.C):
            self._admit(slot)
        divs = ([self.div_coord] if self.coordinating else []) + [self.div_oplog] + ([self.div_decide] if self.dynamic else [])
        while self.active.any():
            idx = np.flatnonzero(self.active)
            ks = self.KS[idx]
            at = np.zeros(idx.size, dtype=bool)
            for d in divs:
                at |= ks % d == 0
            if self.dynamic:
                at &= (ks % self.div_coord == 0) | (ks % self.div_oplog == 0) | ((ks > 0) & (ks % self.div_decide == 0))
            for i, kk in zip(idx[at], ks[at]):
                self._boundary(int(i), int(kk))
            nxt = ks + _MAX_CHUNK
            for d in divs:
                np.minimum(nxt, (ks // d + 1) * d, out=nxt)
            self.NEXT[idx] = nxt
            for i in idx[self.NROW[idx] + _MAX_CHUNK + 1 > self.row_capacity]:
                self._flush(int(i))  # usually enough room for a whole chunk: one block per flush
            self._advance(idx)
            full = idx[self.STATUS[idx] == STATUS_ROWS_FULL]
            while full.size:  # a buffer filled mid-chunk: write it out, go on from the same step
                for i in full:
                    self._flush(int(i))
                self._advance(full)
                full = full[self.STATUS[full] == STATUS_ROWS_FULL]
            st = self.STATUS[idx]
            for i in idx[st == STATUS_NONFINITE]:
                raise ParameterError(f"trial {self.trials[i].job.spec.trial_id}: the model state became non-finite "
                                     f"at t = {self.KS[i] * self.dt:.3f} s")
            for i in idx[st == STATUS_EVENT]:
                self._event_at(int(i))
            for i in idx[st == STATUS_FINISHED]:
                self._retire(int(i), int(self.KS[i]))
                if self.next_job < len(self.jobs):
                    self._admit(int(i))  # its first step is in the next round
        return [r for r in self.results]

    def _advance(self, idx: np.ndarray) -> None:
        if self.fused is not None:
            self.fused.advance(idx, self.table)
        else:
            self._advance_numpy(idx)

    def _boundary(self, i: int, kk: int) -> None:
        """The per-trial Python at step ``kk``: decisions, coordination (or the indicators a mode
        without a recommender shows), the operator log."""
        tr = self.trials[i]
        t = kk * self.dt
        if self.dynamic and kk > 0 and kk % self.div_decide == 0:
            self._sync_out(i)
            tr._decide(t)
        if self.coordinating and kk % self.div_coord == 0:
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
        if kk % self.div_oplog == 0:
            tr.participant.last_u = self.U[i].copy()
            tr._log_operator(t)

    def _event_at(self, i: int) -> None:
        """Phase progress, insertion success or a stall: the trial's own logic."""
        tr = self.trials[i]
        t = float(self.KS[i] * self.dt)
        tr._now = t
        self._sync_out(i)
        tr._task_step(t)
        self._refresh(i)

    # -- without a C compiler: the same steps in numpy, one step per call ---------------------------------
    def _advance_numpy(self, idx: np.ndarray) -> None:
        """:meth:`FusedTrials.advance` for one step of every row of ``idx`` (the loop's fallback
        without a C compiler; the same operations, vectorised over the rows)."""
        step = _compiled(self.model, self.fingerprint, "step")
        outputs = _compiled(self.model, self.fingerprint, "outputs")
        cobs = _compiled(self.obs, self.obs_key, "observation")
        obs, dt = self.obs, self.dt
        ks = self.KS[idx]
        tl = ks * dt
        self.STATUS[idx] = STATUS_BOUNDARY
        logs = ks % self.cfg.sensor_log_decimation == 0
        full = logs & (self.NROW[idx] >= self.row_capacity)
        if full.any():  # as the fused loop: nothing of this step runs before the rows are written out
            self.STATUS[idx[full]] = STATUS_ROWS_FULL
            idx, ks, tl, logs = idx[~full], ks[~full], tl[~full], logs[~full]
        sel = idx[logs]
        if sel.size:
            x = self.X[sel]
            cmd, rendered, cf, _, _ = outputs(x, self.TH_DYN[sel])
            nr = self.NROW[sel]
            self.ROWT[sel, nr] = tl[logs]
            self.ARM[sel, nr, 30:33] = x[:, self.rp] + self.shift
            self.ARM[sel, nr, 37:40] = x[:, self.rv]
            self.ARM[sel, nr, 43:46] = cf
            self.ARM[sel, nr, 46] = -self.lever * cf[:, 1]
            self.ARM[sel, nr, 47] = self.lever * cf[:, 0]
            self.ARM[sel, nr, 49:52] = cmd + self.shift
            self.ARM[sel, nr, 57] = self.GRASP[sel]
            self.HAP[sel, nr, 2:5] = x[:, self.hp]
            self.HAP[sel, nr, 9:12] = x[:, self.hv]
            self.HAP[sel, nr, 15:18] = rendered
            self.HAP[sel, nr, 47:51] = self.ASSIST[sel]
            self.NROW[sel] += 1
        succ = self.SUCC[idx]
        done = (np.isfinite(succ) & (tl >= succ + self.cfg.success_hold - 1e-9)) | (ks >= self.LIMIT[idx])
        self.STATUS[idx[done]] = STATUS_FINISHED
        idx, tl = idx[~done], tl[~done]
        if idx.size == 0:
            return
        n = idx.size
        X, MU = self.X[idx], self.MU[idx]
        th_obs, th_int = self.TH_OBS[idx], self.TH_INT[idx]
        z = counter_normals(self.KEY[idx], self.CTR[idx], obs.ny + self.nu + self.nw)
        self.CTR[idx] += 1
        zy, zu, zw = z[:, :obs.ny], z[:, obs.ny:obs.ny + self.nu], z[:, obs.ny + self.nu:]
        y = cobs.observe(X, th_obs)
        y += self.SCALE[idx, None] * np.sqrt(cobs.noise_var(X, th_obs, self.PHI[idx])) * zy
        h = cobs.observe(MU, th_int)
        inno = y - h
        vis = obs.blocks["robot_visual"]
        rel = h[:, vis.start:vis.start + 3]
        band = np.searchsorted(_BAND_EDGES, np.linalg.norm(rel, axis=1))
        rows = np.arange(n)
        post = MU + np.einsum("bj,bij->bi", inno, self.KB[idx, band])
        alpha = self.ALPHA[idx, band]
        self.BSTD[idx] = self.STD[idx, band]
        dj = np.flatnonzero(self.DCUE[idx] != 0)
        if dj.size:  # the distance cue: a scalar update along the line of sight
            si = self.belief.seen_idx
            ps = self.PS[idx[dj], band[dj]]  # (m, 3, nx)
            eps = obs.params.distance_smoothing
            r1 = rel[dj] + (post[dj][:, si] - MU[dj][:, si])
            d1 = np.sqrt(np.sum(r1 * r1, axis=1) + eps * eps)
            cvec = r1 / d1[:, None]
            pc = np.einsum("mi,mij->mj", cvec, ps)
            s_d = np.einsum("mi,mij,mj->m", cvec, ps[:, :, si], cvec) + obs.params.distance_std ** 2
            drow = obs.blocks["distance"].start
            post[dj] += pc * ((y[dj, drow] - d1) / s_d)[:, None]
        delays = self.DELAY[idx]
        xhat = post.copy()
        for j in range(self.dmax):  # the Smith predictor over each row's reaction delay
            on = np.flatnonzero(delays > j)
            if on.size == 0:
                break
            xhat[on] = step(xhat[on], self.PEND[idx[on], j], th_int[on])
        umax = self.UMAX[idx, None]
        uref = self.UREF[idx]
        fb = np.einsum("bij,bj->bi", self.KP[idx], xhat - self.XREF[idx])
        u = np.clip(uref - alpha[:, None] * fb, -umax, umax)
        slow = tl < self.SLOW[idx]
        if slow.any():
            u[slow] = np.clip(uref[slow] + self.cfg.speed_warning_slowdown * (u[slow] - uref[slow]), -umax[slow], umax[slow])
        uexec = u.copy()
        has = delays > 0
        if has.any():
            r_d = idx[has]
            uexec[has] = self.PEND[r_d, 0]
            self.PEND[r_d, :-1] = self.PEND[r_d, 1:]
            self.PEND[r_d, delays[has] - 1] = u[has]
        applied = uexec + (self.SIG0[idx, None] + self.SIG1[idx, None] * np.abs(uexec)) * zu
        self.MU[idx] = step(post, uexec, th_int)
        xn = step(X, applied, self.TH_DYN[idx]) + np.einsum("bj,bij->bi", zw, self.FAC[idx])
        ok = np.all(np.isfinite(xn), axis=1)
        self.STATUS[idx[~ok]] = STATUS_NONFINITE
        idx, xn, applied, rows = idx[ok], xn[ok], applied[ok], rows[ok]
        self.X[idx] = xn
        self.U[idx] = applied
        self.KS[idx] += 1
        t1 = self.KS[idx] * dt
        pos = xn[:, self.rp]
        due = np.linalg.norm(pos[:, :3] - self.REF[idx], axis=1) <= self.TOL[idx]
        if self.insertion:
            tip = pos - self.world_def.p_bh + self.world_def.tool0_w
            due |= (self.mouth[2] - tip[:, 2] >= self.cc.insertion_depth) & \
                (np.hypot(tip[:, 0] - self.mouth[0], tip[:, 1] - self.mouth[1]) <= self.cc.insertion_lateral) & \
                ~np.isfinite(self.SUCC[idx])
        due |= t1 - self.PROG[idx] >= self.cfg.stall_time
        self.STATUS[idx[due]] = STATUS_EVENT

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
                "fidelity": "model", "engine": "batched", "kernel": self.kernel, "index": spec.index, "seed": spec.seed, "success": success,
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
