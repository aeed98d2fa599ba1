"""Phase-dependent LQG gains of the follower (thesis 4.1.2, eqs. 4.11–4.12), derived offline.

For each phase p of a task (``configs/follower/phases.toml``): a reference pose (an offset from
the current task target), weights Q_p on the robot's position error and velocity and the handle
velocity, R_p on the human force. The design model is the delay-augmented teleoperation model
(the channel's shift registers are part of the state, so the gain knows the delay) linearised
at the phase's equilibrium, in free space (contact is left to the feedback loop), at given
assistance parameters theta — so guidance and resistance shape the gains through the dynamics,
and a grid over AssistParams gives one gain per grid point.

Gains come from the discrete algebraic Riccati equation (scipy; python-control and Drake as
cross-checks), are refined by one Newton–Kleinman step when the residual is not at round-off,
and every closed loop is checked (spectral radius < 1). :class:`GainSet` saves them with the
parameters they were derived for and refuses to load against a different model.

Uncertainty-aware scaling (documented formula): the applied gain is alpha(Sigma) K_p with
alpha = 1 / (1 + kappa * sigma_task^2 / sigma_ref^2), sigma_task^2 the mean believed variance
of the robot position: a very uncertain operator acts less aggressively.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import weakref
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg

from teleonudge.models.config import ConfigError, ParameterError, build, load_toml, require_nonnegative, require_positive
from teleonudge.models.params import EnvironmentParams, TeleopParams
from teleonudge.models.teleop import TeleopModel
from teleonudge.models.vocabulary import ASSIST_FIELDS, AssistParams

__all__ = [
    "LqgError",
    "GainMismatchError",
    "PhaseSpec",
    "UncertaintyScaling",
    "TaskPhases",
    "LqrSolution",
    "PhaseDesign",
    "solve_dlqr",
    "design_model",
    "design_phase",
    "derive_gains",
    "GainSet",
]


class LqgError(ParameterError):
    """A phase's LQG problem is ill-posed (the message names the phase)."""


class GainMismatchError(ConfigError):
    """A gain file was derived for a different model (the message lists what differs)."""


@dataclasses.dataclass(frozen=True)
class PhaseSpec:
    """One phase of a task: reference, ground-truth tolerance and quadratic weights (eq. 4.11)."""

    name: str
    target: str = "place"  # which pose of the current part the reference is relative to
    reference_offset: tuple[float, ...] = (0.0, 0.0, 0.0)  # [m] in {B}
    tolerance: float = 0.005  # [m]
    position_weight: tuple[float, ...] = (1e4, 1e4, 1e4)  # [1/m^2]
    velocity_weight: float = 100.0  # robot velocity [s^2/m^2]
    handle_velocity_weight: float = 10.0  # [s^2/m^2]
    effort_weight: float = 0.04  # R [1/N^2]
    max_duration: float = 30.0  # [s]

    def __post_init__(self) -> None:
        where = f"phase {self.name!r}"
        if self.target not in ("pick", "place"):
            raise ParameterError(f"{where}: target = {self.target!r} must be 'pick' or 'place'")
        require_positive(f"{where}: tolerance", self.tolerance)
        require_positive(f"{where}: max_duration", self.max_duration)
        for i, v in enumerate(self.reference_offset):
            if not math.isfinite(v):
                raise ParameterError(f"{where}: reference_offset[{i}] must be finite")
        for i, w in enumerate(self.position_weight):
            if not math.isfinite(w):
                raise ParameterError(f"{where}: position_weight[{i}] must be finite")
        for name in ("velocity_weight", "handle_velocity_weight", "effort_weight"):
            if not math.isfinite(getattr(self, name)):
                raise ParameterError(f"{where}: {name} must be finite")


@dataclasses.dataclass(frozen=True)
class UncertaintyScaling:
    """alpha(Sigma) = 1 / (1 + kappa sigma_task^2 / sigma_ref^2)."""

    kappa: float = 1.0  # [-]; 0 disables the scaling
    sigma_ref: float = 0.01  # [m]

    def __post_init__(self) -> None:
        require_nonnegative("uncertainty.kappa", self.kappa)
        require_positive("uncertainty.sigma_ref", self.sigma_ref)

    def factor(self, position_variance: float) -> float:
        """alpha for a mean believed robot-position variance [m^2]."""
        return 1.0 / (1.0 + self.kappa * max(position_variance, 0.0) / self.sigma_ref**2)


@dataclasses.dataclass(frozen=True)
class TaskPhases:
    """The ordered phases of a task."""

    task: str
    phases: tuple[PhaseSpec, ...]
    uncertainty: UncertaintyScaling = dataclasses.field(default_factory=UncertaintyScaling)

    def __post_init__(self) -> None:
        if not self.phases:
            raise ParameterError(f"task {self.task!r} has no phases")
        names = [p.name for p in self.phases]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ParameterError(f"task {self.task!r}: duplicate phase name(s) {dup}")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.phases)

    def __getitem__(self, name: str) -> PhaseSpec:
        for p in self.phases:
            if p.name == name:
                return p
        raise KeyError(f"task {self.task!r} has no phase {name!r}; phases: {list(self.names)}")

    def index(self, name: str) -> int:
        return self.names.index(self[name].name)

    @classmethod
    def from_config(cls, task: str, source: str | Path = "follower/phases") -> TaskPhases:
        data = load_toml(source)
        tasks = sorted(k for k in data if k != "uncertainty")
        if task not in data:
            raise ConfigError(f"{source}: no phases for task {task!r}; tasks: {tasks}")
        table = data[task]
        extra = sorted(set(table) - {"phases"})
        if extra:
            raise ConfigError(f"{source} [{task}]: unknown key(s) {extra}; allowed: ['phases']")
        phases = tuple(build(PhaseSpec, p, f"{source} [{task}].phases[{i}]") for i, p in enumerate(table.get("phases", [])))
        unc = build(UncertaintyScaling, data.get("uncertainty", {}), f"{source} [uncertainty]")
        return cls(task=task, phases=phases, uncertainty=unc)


# ---------------------------------------------------------------------------------------------
# the Riccati solve
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LqrSolution:
    gain: np.ndarray  # K (nu, nx): u = -K x
    cost: np.ndarray  # P (nx, nx)
    residual: float  # ||A'PA - P - A'PB (R + B'PB)^-1 B'PA + Q||_F / max(1, ||P||_F)
    closed_loop_radius: float  # max |eig(A - B K)|


def riccati_residual(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, p: np.ndarray) -> float:
    """Relative residual of the DARE at P."""
    bp = b.T @ p
    res = a.T @ p @ a - p - a.T @ bp.T @ np.linalg.solve(r + bp @ b, bp @ a) + q
    return float(np.linalg.norm(res) / max(1.0, np.linalg.norm(p)))


def _check_problem(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, where: str) -> None:
    n = a.shape[0]
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and np.all(np.isfinite(q)) and np.all(np.isfinite(r))):
        raise LqgError(f"{where}: A, B, Q and R must be finite")
    qs = 0.5 * (q + q.T)
    if np.max(np.abs(q - q.T)) > 1e-9 * max(1.0, np.max(np.abs(q))):
        raise LqgError(f"{where}: Q is not symmetric")
    ev_q = np.linalg.eigvalsh(qs)
    if ev_q[0] < -1e-10 * max(1.0, ev_q[-1]):
        raise LqgError(f"{where}: Q is not positive semi-definite (smallest eigenvalue {ev_q[0]:.3g})")
    rs = 0.5 * (r + r.T)
    ev_r = np.linalg.eigvalsh(rs)
    if ev_r[0] <= 1e-12 * max(1.0, ev_r[-1]):
        raise LqgError(f"{where}: R is singular or not positive definite (smallest eigenvalue {ev_r[0]:.3g})")
    # PBH tests on the modes that are not asymptotically stable
    ev, vec = np.linalg.eigh(qs)
    q_half = (vec * np.sqrt(np.clip(ev, 0.0, None))) @ vec.T  # symmetric square root of the PSD Q
    for lam in np.linalg.eigvals(a):
        if abs(lam) < 1.0 - 1e-9:
            continue
        m = a - lam * np.eye(n)
        if np.linalg.matrix_rank(np.hstack([m, b]), tol=1e-9 * max(1.0, np.max(np.abs(a)))) < n:
            raise LqgError(f"{where}: (A, B) is not stabilisable (mode {lam:.6g} cannot be moved by the input)")
        if np.linalg.matrix_rank(np.vstack([m, q_half]), tol=1e-9 * max(1.0, np.max(np.abs(a)))) < n:
            raise LqgError(f"{where}: (A, Q) is not detectable (mode {lam:.6g} is not penalised by Q)")


def solve_dlqr(
    a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, where: str = "phase", backend: str = "scipy"
) -> LqrSolution:
    """Infinite-horizon discrete LQR: P from the DARE, K = (R + B'PB)^-1 B'PA.

    ``backend`` "scipy" (solve_discrete_are + one Newton–Kleinman refinement if needed),
    "control" (python-control dlqr) or "drake" (DiscreteTimeLinearQuadraticRegulator).
    Raises :class:`LqgError` naming ``where`` for a non-PSD Q, singular R, an
    unstabilisable/undetectable pair, or a closed loop that is not stable."""
    a, b, q, r = (np.atleast_2d(np.asarray(m, dtype=float)) for m in (a, b, q, r))
    _check_problem(a, b, q, r, where)
    if backend == "scipy":
        p = scipy.linalg.solve_discrete_are(a, b, q, r)
        p = 0.5 * (p + p.T)
        if riccati_residual(a, b, q, r, p) > 1e-12:
            p = _newton_kleinman(a, b, q, r, p)
        k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
    elif backend == "control":
        import control

        k, p, _ = control.dlqr(a, b, q, r)
        k, p = np.asarray(k), np.asarray(p)
    elif backend == "drake":
        from pydrake.all import DiscreteTimeLinearQuadraticRegulator

        k, p = DiscreteTimeLinearQuadraticRegulator(a, b, q, r)
        k, p = np.asarray(k), np.asarray(p)
    else:
        raise ParameterError(f"backend = {backend!r} must be 'scipy', 'control' or 'drake'")
    radius = float(np.max(np.abs(np.linalg.eigvals(a - b @ k))))
    if not radius < 1.0:
        raise LqgError(f"{where}: the closed loop is not stable (spectral radius {radius:.6g})")
    return LqrSolution(k, p, riccati_residual(a, b, q, r, p), radius)


def _newton_kleinman(a, b, q, r, p, steps: int = 2):
    """Refine a DARE solution by Hewer's iteration: K from P, then P from the closed-loop
    Lyapunov equation P = (A-BK)' P (A-BK) + Q + K'RK (quadratically convergent)."""
    for _ in range(steps):
        k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        acl = a - b @ k
        p_new = scipy.linalg.solve_discrete_lyapunov(acl.T, q + k.T @ r @ k)
        p_new = 0.5 * (p_new + p_new.T)
        if riccati_residual(a, b, q, r, p_new) >= riccati_residual(a, b, q, r, p):
            break
        p = p_new
    return p


# ---------------------------------------------------------------------------------------------
# designing the phases of a task
# ---------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=16)
def design_model(params: TeleopParams) -> TeleopModel:
    """The LQG design model: the same teleoperation parameters in free space. Cached per
    (frozen, hashable) parameter set — TeleopModel is built once per TeleopParams and not
    mutated — so a new FollowerOperator (every engagement of a live trial) costs no CasADi
    rebuild (~0.2 s)."""
    return TeleopModel(dataclasses.replace(params, environment=EnvironmentParams()))


@dataclasses.dataclass(frozen=True)
class PhaseDesign:
    """The linearised problem of one phase and its solution."""

    phase: str
    a: np.ndarray
    b: np.ndarray
    q: np.ndarray
    r: np.ndarray
    x_ref: np.ndarray
    u_ref: np.ndarray
    solution: LqrSolution


class _ReferenceConstants:
    """What :func:`phase_reference` reads of a model that never changes: the axis map (R, p)
    as ``TeleopParams.axis_rotation()/axis_offset()`` give it (the arrays TeleopModel.rest_state
    uses hold the same values) and each phase offset as an n-vector. Recomputing them cost
    ~60 us of every reference (a new perception frame moves the target)."""

    def __init__(self, model: TeleopModel) -> None:
        self.n = model.n
        self.n_scaled = min(model.n, 3)
        self.rot = model.params.axis_rotation()
        self.off = model.params.axis_offset()
        self.rot.setflags(write=False)
        self.off.setflags(write=False)
        self._offsets: dict[tuple[float, ...], np.ndarray] = {}

    def offset(self, phase: PhaseSpec) -> np.ndarray:
        """The phase's reference offset as an n-vector (read-only; zeros past its entries)."""
        key = tuple(phase.reference_offset)
        out = self._offsets.get(key)
        if out is None:
            out = np.zeros(self.n)
            k = min(len(key), self.n)
            out[:k] = key[:k]
            out.setflags(write=False)
            self._offsets[key] = out
        return out


_REFERENCE_CONSTANTS: weakref.WeakKeyDictionary[TeleopModel, _ReferenceConstants] = weakref.WeakKeyDictionary()


def _reference_constants(model: TeleopModel) -> _ReferenceConstants:
    c = _REFERENCE_CONSTANTS.get(model)
    if c is None:
        c = _REFERENCE_CONSTANTS[model] = _ReferenceConstants(model)
    return c


def phase_reference(model: TeleopModel, theta: np.ndarray, phase: PhaseSpec, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The phase's equilibrium (x_ref, u_ref): the robot at target + offset at rest, the handle at
    the pose that commands it, and the human force u_ref that holds the handle there against the
    rendered forces (guidance towards the target, coupling, centering)."""
    c = _reference_constants(model)
    n, k = c.n, c.n_scaled
    robot_ref = np.asarray(target, dtype=float) + c.offset(phase)
    s_ws = float(theta[1])
    scale = np.array([s_ws] * k + [1.0] * (n - k))
    handle_ref = c.rot.T @ (robot_ref - c.off) / scale
    x_ref = model.rest_state(theta, handle_ref)
    u_ref = model.holding_force(x_ref, theta)
    return x_ref, u_ref


def phase_weights(model: TeleopModel, phase: PhaseSpec) -> tuple[np.ndarray, np.ndarray]:
    """Q (nx, nx) and R (nu, nu) of a phase in the model's state layout."""
    n, lay = model.n, model.layout
    w = np.asarray(phase.position_weight, dtype=float)
    pos = np.full(n, w[0]) if w.size == 1 else np.resize(w, n)
    if n == 6 and w.size == 3:  # rotations weighted like the mean translation, per rad^2
        pos[3:] = np.mean(w)
    q = np.zeros((model.nx, model.nx))
    idx = np.arange(lay["robot_position"].start, lay["robot_position"].stop)
    q[idx, idx] = pos
    idx = np.arange(lay["robot_velocity"].start, lay["robot_velocity"].stop)
    q[idx, idx] = phase.velocity_weight
    idx = np.arange(lay["handle_velocity"].start, lay["handle_velocity"].stop)
    q[idx, idx] = phase.handle_velocity_weight
    r = np.eye(model.nu) * phase.effort_weight
    return q, r


def design_phase(model: TeleopModel, theta: np.ndarray, phase: PhaseSpec, target: np.ndarray | None = None,
                 backend: str = "scipy") -> PhaseDesign:
    """Linearise at the phase equilibrium and solve its LQR (the model should be free space,
    see :func:`design_model`). The gain does not depend on where the target is (the free-space
    model is translation invariant), only on the offset and on theta."""
    target = model.params.axis_offset() if target is None else np.asarray(target, dtype=float)
    th = np.array(theta, dtype=float)
    th[4:] = target
    x_ref, u_ref = phase_reference(model, th, phase, target)
    a, b, _ = model.jacobians(x_ref, u_ref, th)
    drift = np.max(np.abs(model.step(x_ref, u_ref, th) - x_ref))
    if drift > 1e-9:
        raise LqgError(f"phase {phase.name!r}: the reference is not an equilibrium (drift {drift:.3g})")
    q, r = phase_weights(model, phase)
    sol = solve_dlqr(a, b, q, r, where=f"phase {phase.name!r}", backend=backend)
    return PhaseDesign(phase.name, a, b, q, r, x_ref, u_ref, sol)


def derive_gains(params: TeleopParams, phases: TaskPhases, grid: Sequence[AssistParams] | None = None,
                 backend: str = "scipy") -> GainSet:
    """K_p for every phase and every AssistParams of ``grid`` (default: the base parameters).

    A pure function of frozen inputs, so a process derives each set once (~1 s of Riccati
    solves for the plant's 6 x 9 grid; every lockstep trial of a study asks for the same set):
    the result is memoised and its arrays are read-only, so no caller can alter the shared copy."""
    grid = tuple(grid) if grid else (AssistParams.base(),)
    try:
        return _derive_gains_memo(params, phases, grid, backend)
    except TypeError:  # an unhashable input (e.g. a hand-built phase with array fields)
        return _derive_gains(params, phases, grid, backend)


@functools.lru_cache(maxsize=16)
def _derive_gains_memo(params: TeleopParams, phases: TaskPhases, grid: tuple[AssistParams, ...], backend: str) -> GainSet:
    gs = _derive_gains(params, phases, grid, backend)
    for a in (gs.grid, gs.gains, gs.costs, gs.residuals, gs.closed_loop_radii):
        a.setflags(write=False)
    return gs


def _derive_gains(params: TeleopParams, phases: TaskPhases, grid: tuple[AssistParams, ...], backend: str) -> GainSet:
    model = design_model(params)
    n_p, n_g = len(phases.phases), len(grid)
    gains = np.zeros((n_p, n_g, model.nu, model.nx))
    costs = np.zeros((n_p, n_g, model.nx, model.nx))
    residuals = np.zeros((n_p, n_g))
    radii = np.zeros((n_p, n_g))
    for i, phase in enumerate(phases.phases):
        for j, assist in enumerate(grid):
            d = design_phase(model, model.theta(assist), phase, backend=backend)
            gains[i, j], costs[i, j] = d.solution.gain, d.solution.cost
            residuals[i, j], radii[i, j] = d.solution.residual, d.solution.closed_loop_radius
    return GainSet(
        task=phases.task,
        phases=phases,
        grid=np.stack([a.as_vector() for a in grid]),
        gains=gains,
        costs=costs,
        residuals=residuals,
        closed_loop_radii=radii,
        params=params,
    )


@dataclasses.dataclass(frozen=True)
class GainSet:
    """Gains of every phase over a grid of AssistParams, with what they were derived from."""

    task: str
    phases: TaskPhases
    grid: np.ndarray  # (G, 4) assist vectors (ASSIST_FIELDS order)
    gains: np.ndarray  # (P, G, nu, nx)
    costs: np.ndarray  # (P, G, nx, nx)
    residuals: np.ndarray  # (P, G)
    closed_loop_radii: np.ndarray  # (P, G)
    params: TeleopParams

    FORMAT = "teleonudge.gains/1"

    def gain(self, phase: str, assist: AssistParams | np.ndarray | None = None) -> np.ndarray:
        """K of ``phase`` at the grid point nearest to ``assist`` (in units of each parameter's
        safe range), or the only grid point."""
        i = self.phases.index(phase)
        return self.gains[i, self.grid_index(assist)]

    def grid_index(self, assist: AssistParams | np.ndarray | None) -> int:
        if assist is None or self.grid.shape[0] == 1:
            return 0
        v = assist.as_vector() if isinstance(assist, AssistParams) else np.asarray(assist, dtype=float)[:4]
        return int(self.grid_indices(v[None, :])[0])

    def grid_indices(self, assists: np.ndarray) -> np.ndarray:
        """:meth:`grid_index` for a batch of assist vectors (B, >=4) -> (B,) ints."""
        from teleonudge.models.vocabulary import AssistRanges

        v = np.atleast_2d(np.asarray(assists, dtype=float))[:, :4]
        if self.grid.shape[0] == 1:
            return np.zeros(v.shape[0], dtype=int)
        r = AssistRanges.default()
        span = np.maximum(r.upper() - r.lower(), 1e-12)
        d2 = np.sum(((self.grid[None, :, :] - v[:, None, :]) / span) ** 2, axis=2)
        return np.argmin(d2, axis=1)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        meta = {
            "format": self.FORMAT,
            "task": self.task,
            "phases": [dataclasses.asdict(p) for p in self.phases.phases],
            "uncertainty": dataclasses.asdict(self.phases.uncertainty),
            "assist_fields": list(ASSIST_FIELDS),
            "params": self.params.to_dict(),
            "fingerprint": self.params.fingerprint(),
        }
        with path.open("wb") as fh:
            np.savez(
                fh,
                meta=np.array(json.dumps(meta)),
                grid=self.grid,
                gains=self.gains,
                costs=self.costs,
                residuals=self.residuals,
                closed_loop_radii=self.closed_loop_radii,
            )
        return path

    @classmethod
    def load(cls, path: str | Path, expected: TeleopParams | None = None) -> GainSet:
        """Load a gain file; with ``expected``, refuse one derived for different parameters."""
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"gain file not found: {str(path)!r}")
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                arrays = {k: z[k] for k in ("grid", "gains", "costs", "residuals", "closed_loop_radii")}
        except (OSError, ValueError, KeyError) as exc:
            raise ConfigError(f"{str(path)!r} is not a teleonudge gain file: {exc}") from exc
        if meta.get("format") != cls.FORMAT:
            raise ConfigError(f"{str(path)!r}: format {meta.get('format')!r}, expected {cls.FORMAT!r}")
        params = TeleopParams.from_dict(meta["params"])
        if expected is not None and expected.fingerprint() != meta["fingerprint"]:
            diffs = params.differences(expected)
            raise GainMismatchError(
                f"{str(path)!r} was derived for a different teleoperation model: " + "; ".join(diffs or ["fingerprint differs"])
            )
        phases = TaskPhases(
            task=meta["task"],
            phases=tuple(build(PhaseSpec, p, f"{path} phases") for p in meta["phases"]),
            uncertainty=build(UncertaintyScaling, meta["uncertainty"], f"{path} uncertainty"),
        )
        return cls(task=meta["task"], phases=phases, params=params, **arrays)

    def describe(self) -> str:
        lines = [f"gains for task {self.task!r}: {len(self.phases.phases)} phases x {self.grid.shape[0]} assist grid points",
                 f"model fingerprint {self.params.fingerprint()[:16]}, dof {self.params.dof}, dt {self.params.dt} s, "
                 f"delay {self.params.delay} s; state {self.gains.shape[-1]}, input {self.gains.shape[-2]}"]
        for i, ph in enumerate(self.phases.phases):
            for j in range(self.grid.shape[0]):
                k = self.gains[i, j]
                lines.append(
                    f"  {ph.name:10s} assist={np.array2string(self.grid[j], precision=2)} |K|={np.linalg.norm(k):10.4g} "
                    f"max|K|={np.max(np.abs(k)):10.4g} radius={self.closed_loop_radii[i, j]:.6f} "
                    f"residual={self.residuals[i, j]:.2e}"
                )
        return "\n".join(lines)
