"""The leader's prediction of the follower (thesis 4.1.3, eq. 4.13): for every candidate
(theta_i, phi_i) at once, the follower's EKF belief and phase LQG policy and the teleoperation
dynamics over the horizon, and the discounted leader cost J_l.

The prediction model (what is exact, what is approximated)
-----------------------------------------------------------
At a decision the leader has the model state x0 (its estimate of the world), the follower's
belief prior (mu0, Sigma0), the phase and its target. For each candidate it predicts the
*expected* course: no process or motor noise, the follower receiving the noise-free
observation y_k = h(x_k) of the predicted state, and

* dynamics: the free-space design model of the follower (contact is left to the cost, as the
  LQG design leaves it to the loop), discretised as the model's exact per-axis zero-order hold
  of its linear part — device, coupling, resistance, the channel's shift registers and the
  guidance as the linear spring s_g k_g e — plus the saturation remainder of the guidance,
  -s_g k_g e (1 - 1/sqrt(1 + |e|^2/e_sat^2)), held over each step as a handle force. For a
  linear-guidance model this *is* the model's f_d; with saturation it differs from the model's
  RK4 step by the hold of that remainder (tests bound it);
* belief: the follower's EKF (eqs. 4.7-4.10) with Jacobians frozen at the decision point (A at
  mu0, C at mu0: the distance-cue direction), R re-evaluated at each prior mean (the visual
  noise grows with the distance, 4.1.2), Q = the model's process noise at theta_i;
* policy: u = clip(u_ref - alpha(Sigma) K_p (mu - x_ref)) with the GainSet's K_p at theta_i
  (nearest grid point), the phase reference at theta_i, alpha the uncertainty scaling of
  teleonudge.follower.lqg, the reaction delay as a queue (teleonudge.follower.operator).

Structure exploited (all exact for the model just described, except one approximation)
---------------------------------------------------------------------------------------
1. Isotropy. Handle, coupling, robot and noise parameters are the same on every axis of a
   group (translation; rotation for 6-DoF), so the linear dynamics are the same in any
   rotated frame of a group (handle rotated by R_f, robot by R_BH R_f about p_BH). Per
   candidate a *task frame* R_f is chosen in which the cue information on the delayed robot
   pose (distance direction, alignment plane) is diagonal: the eigenvectors of
   N = sum_cue C^T R^-1 C, degenerate eigenspaces turned towards the guidance direction.
   The visual and proprioceptive noise are isotropic, so every observation row becomes an
   equivalent per-axis measurement (information form; exact).
2. Per-axis blocks. In the task frame the belief covariance is block-diagonal: one
   (4 + 2d)-square block per axis instead of one (4 + 2d) n-square matrix. The only coupling
   left is the off-diagonal part of the guidance saturation's Jacobian in the task frame
   (non-zero when the guidance direction is not a frame axis, i.e. only with cues that pick
   another direction); the covariance prediction DROPS it (the means use the exact force).
   ``dropped_coupling`` in the result reports its size relative to the coupling stiffness.
   Inactive cue rows (variance 1e12 in the observation model) are taken as carrying no
   information (their Kalman gain is below 1e-12).
3. Measurement independence. The covariance recursion does not depend on the measurements;
   it runs batched for all candidates and axes, (m, m, U) arrays with the batch last, as
   sequential scalar updates (two per axis and step) and a predict that uses the sparsity of
   A (each dynamic row has three sources, shift rows are copies).
4. An unbiased belief (mu0 = x0) stays unbiased: the expected innovation is zero, so the belief
   mean is not propagated separately (it is when the leader is handed a biased belief).
5. What does not depend on the state — per-candidate exponentials, process noise, GainSet
   gains, phase references, assistance and cue costs — is memoised per candidate set
   (:meth:`PredictionModel.constants`; a leader's candidate set repeats while the parameters in
   force and the allowed cues do). Candidates with the same cue set and first-segment guidance
   target share one task frame, so frames, rotations of the initial condition and covariance
   blocks are computed once per frame class.

:mod:`teleonudge.leader.reference` steps the same model one candidate at a time with the
follower's own functions (ekf_predict/ekf_update, phase_reference, GainSet.gain) in the model's
coordinates; tests require agreement to 1e-10.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from teleonudge.follower.lqg import GainSet, TaskPhases, UncertaintyScaling
from teleonudge.follower.operator import OperatorParams
from teleonudge.models.config import ParameterError
from teleonudge.models.observation import INFO_CUES, ObservationModel
from teleonudge.models.symbolic import NumpyOps, expm_squarings, expm_taylor
from teleonudge.models.teleop import TeleopModel
from teleonudge.models.vocabulary import ASSIST_FIELDS, AssistParams, AssistRanges, Cue

from .config import CostWeights

__all__ = ["DecisionPoint", "CandidateSet", "Prepared", "RolloutResult", "PredictionModel", "COST_TERMS"]

#: The stage-cost terms of J_l, in the order of :attr:`RolloutResult.terms`.
COST_TERMS: tuple[str, ...] = ("task_error", "contact_force", "belief_variance", "assist_strength", "cue_cost", "assist_change")


@dataclasses.dataclass(frozen=True)
class DecisionPoint:
    """The initial condition of one decision, in the model's coordinates.

    ``state`` (nx,) is the leader's estimate of the model state; ``belief_mean`` (nx,) and
    ``belief_cov`` (nx, nx) the follower's belief *prior* at ``t`` (before it fuses y_t);
    ``target`` (n,) the phase's task target in {B}; ``pending`` (r, nu) the follower's commands
    still in its reaction delay (default: the holding force at ``state``)."""

    t: float
    state: np.ndarray
    belief_mean: np.ndarray
    belief_cov: np.ndarray
    phase: str
    target: np.ndarray
    assist: AssistParams
    active_cues: frozenset[Cue] = frozenset()
    pending: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name in ("state", "belief_mean", "belief_cov", "target"):
            a = np.array(getattr(self, name), dtype=float)
            if not np.all(np.isfinite(a)):
                raise ParameterError(f"DecisionPoint.{name} must be finite")
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        object.__setattr__(self, "active_cues", frozenset(Cue(c) for c in self.active_cues))
        if self.pending is not None:
            p = np.array(self.pending, dtype=float)
            if not np.all(np.isfinite(p)):
                raise ParameterError("DecisionPoint.pending must be finite")
            p.setflags(write=False)
            object.__setattr__(self, "pending", p)


@dataclasses.dataclass(frozen=True)
class CandidateSet:
    """N candidates: a piecewise-constant assistance trajectory ``assist`` (N, S, 4) over
    ``segments`` (S step counts summing to the horizon) and the cues shown ``cues`` (N tuples;
    their phi rows in :attr:`phi`)."""

    assist: np.ndarray
    cues: tuple[frozenset[Cue], ...]
    segments: tuple[int, ...]

    def __post_init__(self) -> None:
        a = np.array(self.assist, dtype=float)
        if a.ndim == 2:
            a = a[:, None, :]
        if a.ndim != 3 or a.shape[2] != len(ASSIST_FIELDS) or a.shape[1] != len(self.segments):
            raise ParameterError(f"CandidateSet.assist must be (N, S={len(self.segments)}, 4), got {np.shape(self.assist)}")
        if a.shape[0] != len(self.cues):
            raise ParameterError(f"CandidateSet: {a.shape[0]} assist rows but {len(self.cues)} cue sets")
        if any(s <= 0 for s in self.segments):
            raise ParameterError(f"CandidateSet.segments must be positive step counts, got {self.segments}")
        if not np.all(np.isfinite(a)):
            raise ParameterError("CandidateSet.assist must be finite")
        a.setflags(write=False)
        object.__setattr__(self, "assist", a)
        object.__setattr__(self, "cues", tuple(frozenset(Cue(c) for c in cs) for cs in self.cues))
        object.__setattr__(self, "segments", tuple(int(s) for s in self.segments))

    @property
    def size(self) -> int:
        return self.assist.shape[0]

    @property
    def key(self) -> tuple:
        """A hashable identity of the set's content (the memo key of the prediction model)."""
        k = self.__dict__.get("_key")
        if k is None:
            k = (self.assist.shape, self.assist.tobytes(), self.segments,
                 tuple(tuple(sorted(c.value for c in cs)) for cs in self.cues))
            object.__setattr__(self, "_key", k)
        return k

    @property
    def phi(self) -> np.ndarray:
        """(N, len(INFO_CUES)) information structure of each candidate (read-only)."""
        p = self.__dict__.get("_phi")
        if p is None:
            p = np.array([[1.0 if c in cs else 0.0 for c in INFO_CUES] for cs in self.cues]).reshape(len(self.cues), len(INFO_CUES))
            p.setflags(write=False)
            object.__setattr__(self, "_phi", p)
        return p

    def segment_of_step(self) -> np.ndarray:
        """Segment index of every step 0..H (the last step keeps the last segment)."""
        idx = np.repeat(np.arange(len(self.segments)), self.segments)
        return np.concatenate([idx, idx[-1:]])


@dataclasses.dataclass
class Prepared:
    """Everything the rollout kernels need, as arrays (see :meth:`PredictionModel.prepare`).

    Shapes: N candidates, S segments, m = 4 + 2d per-axis states, n axes, nu = n inputs."""

    n_candidates: int
    m: int
    n: int
    steps: int  # H
    seg_of_step: np.ndarray  # (H+1,) int
    frames: np.ndarray  # (N, n, n) R_f, handle coordinates of the task-frame axes (columns)
    robot_frames: np.ndarray  # (N, n, n) T_r = R_BH R_f
    dyn_rows: tuple[tuple[tuple[int, ...], tuple[int, ...]], ...]  # ((rows, sources), ...)
    shift_dst: np.ndarray  # (ns,) int
    shift_src: np.ndarray  # (ns,) int
    w_lin: list[np.ndarray]  # per dyn group: (S, R, T, N, n) mean-dynamics coefficients
    w_cov: list[np.ndarray]  # per dyn group: (S, R, T, N, n) covariance-dynamics coefficients
    b_in: np.ndarray  # (S, 4, N, n) input column on the plant rows 0..3
    c0: np.ndarray  # (S, 4, N, n) constant on the plant rows
    q: np.ndarray  # (S, 4, 4, N, n) process noise per axis
    target_frame: np.ndarray  # (S, N, n) guidance target x~_t in the handle task frame
    guidance_gain: np.ndarray  # (S, N, n) s_g k_g per axis [N/m]
    guidance_sat: np.ndarray  # (n,) e_sat per axis (inf = linear guidance)
    group_of_axis: np.ndarray  # (n,) group index
    obs_handle_var: np.ndarray  # (n,) proprioception variance per axis
    obs_r_index: int  # per-axis state observed by the visual rows (x_r[k-d])
    cue_info: np.ndarray  # (N, n) diagonal cue information in the frame [1/m^2]
    cue_dist_weight: np.ndarray  # (N,) 1/var of the distance cue (0 if off)
    cue_dist_dir: np.ndarray  # (N, n) frozen distance-row Jacobian in frame coordinates
    cue_align: np.ndarray  # (N, n, n) alignment information matrix in frame coordinates (weighted)
    vis_trans: np.ndarray  # (n,) bool: translational axes (visual std grows with distance)
    vis_const_var: np.ndarray  # (n,) visual variance of rotational axes (unused on translation)
    vis_std0: float
    vis_std1: float
    dist_eps: float
    target_robot: np.ndarray  # (N, n) target in robot task-frame coordinates y~_t
    gain: np.ndarray  # (S, nu, m, N, n) K~ acting on frame-coordinate deviations
    x_ref: np.ndarray  # (S, m, N, n) phase reference in frame coordinates
    u_ref: np.ndarray  # (S, N, nu) [N] in handle coordinates
    max_force: float
    alpha_kappa: float  # 0 disables the uncertainty scaling
    alpha_sigma_ref: float
    reaction_steps: int
    pending: np.ndarray  # (r, N, nu)
    state0: np.ndarray  # (m, N, n) world state in frame coordinates
    belief0: np.ndarray  # (m, N, n) belief mean in frame coordinates
    cov0: np.ndarray  # (m, m, N, n) per-axis blocks of the belief covariance in the frame
    unbiased: bool
    ref_robot: np.ndarray  # (S, N, n) phase reference of the robot position, frame coordinates
    trans_mask: np.ndarray  # (n,) bool
    var_weights: np.ndarray  # (N, n) weight of each frame axis's robot-position variance in the cost
    weights: CostWeights
    step_weights: np.ndarray  # (H+1,) gamma^k dt
    assist_cost: np.ndarray  # (S, N) per-second assistance-strength cost of each segment
    change_cost: np.ndarray  # (N,) one-time change cost (from theta_now and between segments)
    cue_cost: np.ndarray  # (N,) per-second cognitive cost of the cues shown
    dropped_coupling: np.ndarray  # (N,) dropped guidance cross-stiffness / coupling stiffness
    dropped_cov: np.ndarray  # (N,) relative size of the dropped cross-axis part of Sigma0
    direction_robot: np.ndarray  # (n,) unit direction from the believed robot pose to the target, {B}


@dataclasses.dataclass(frozen=True)
class RolloutResult:
    """Costs and predictions of N candidates.

    ``cost`` (N,) is J_l; ``terms`` maps each of :data:`COST_TERMS` to (N,) parts (summing to
    ``cost``); ``robot_position`` (N, H+1, n) the predicted robot pose in {B};
    ``position_variance`` (N, H+1) the believed robot-position variance (trace over the
    translational axes, posterior at each step; the cost weighs it by direction, see
    CostWeights.variance_lateral); ``final_variance`` (N, n) its per-axis values
    in {B} at the horizon (diagonal of T diag(v) T^T); ``variance_along_target`` (N,) at the
    horizon, along the direction to the target; ``alpha`` (N, H+1) the gain scaling;
    ``commands`` (N, H, nu) the follower's forces [N]."""

    cost: np.ndarray
    terms: Mapping[str, np.ndarray]
    robot_position: np.ndarray
    position_variance: np.ndarray
    final_variance: np.ndarray
    variance_along_target: np.ndarray
    alpha: np.ndarray
    commands: np.ndarray
    engine: str


@dataclasses.dataclass(frozen=True)
class _SetConstants:
    """The state-independent part of a :class:`Prepared` (:meth:`PredictionModel.constants`):
    it depends on the candidate set, the phase, the target and the model only. Layouts as in
    :class:`Prepared`; N candidates, S segments, F frame classes."""

    n_candidates: int
    n_segments: int
    seg_of_step: np.ndarray  # (H+1,)
    phi: np.ndarray  # (N, len(INFO_CUES))
    x_t: np.ndarray  # (N*S, n) guidance target in handle coordinates, candidate-major
    x_t0: np.ndarray  # (N, n) ... of the first segment
    frame_class: np.ndarray  # (N,) frame class of each candidate (same cue set and x_t0)
    class_rep: np.ndarray  # (F,) one candidate of each class
    w_lin: list[np.ndarray]  # per dyn group (S, R, T, N, n)
    b_in: np.ndarray  # (S, 4, N, n)
    gk: np.ndarray  # (S, N, n) s_g k_g [N/m]
    q: np.ndarray  # (S, 4, 4, N, n)
    strongest: np.ndarray  # (N*S,) largest s_g k_g of each candidate segment [N/m]
    gains_handle: np.ndarray  # (N, S*nu*|handle blocks|, n) GainSet gains on the handle-type blocks
    gains_robot: np.ndarray  # (N, S*nu*|robot blocks|, n) ... robot-type blocks
    x_ref_blocks: np.ndarray  # (N*S, m, n) phase reference per block (offset p_BH removed)
    u_ref: np.ndarray  # (S, N, nu)
    strength: np.ndarray  # (S, N)
    change_between: np.ndarray  # (N,) change cost between segments
    cue_cost: np.ndarray  # (N,)
    w_d: np.ndarray  # (N,) 1/var of the distance cue (0 if off)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            for a in (v if isinstance(v, list) else [v]):
                if isinstance(a, np.ndarray):
                    a.setflags(write=False)  # shared by every Prepared built from this set


class PredictionModel:
    """Builds and runs the batched prediction of the follower for a set of candidates.

    ``model`` is the follower's design model (free space, see
    :func:`teleonudge.follower.lqg.design_model`), ``observation`` its observation model,
    ``gains`` the GainSet derived for it, ``operator`` the follower's characteristics.
    ``world`` (optional) is the model with the task environment, used only for the contact
    force term of the cost.
    """

    #: Candidate sets whose state-independent part is memoised (:meth:`constants`).
    SET_CACHE = 8

    def __init__(
        self,
        model: TeleopModel,
        observation: ObservationModel,
        gains: GainSet,
        operator: OperatorParams,
        weights: CostWeights,
        horizon: int,
        discount: float,
        world: TeleopModel | None = None,
        ranges: AssistRanges | None = None,
        base: AssistParams | None = None,
        cue_costs: Mapping[Cue, float] | None = None,
    ) -> None:
        if not model.params.environment.is_free_space:
            raise ParameterError("the prediction model must be the free-space design model (see follower.lqg.design_model)")
        from teleonudge.follower.lqg import design_model

        designed_for = design_model(gains.params).params
        if designed_for.fingerprint() != model.params.fingerprint():
            raise ParameterError("gains were derived for a different model: " + "; ".join(designed_for.differences(model.params)))
        if observation.model is not model:
            raise ParameterError("observation model must be built on the prediction model")
        self.model = model
        self.observation = observation
        self.gains = gains
        self.phases: TaskPhases = gains.phases
        self.operator = operator
        self.weights = weights
        self.horizon = int(horizon)
        self.discount = float(discount)
        self.world = world
        self.ranges = ranges or AssistRanges.default()
        self.base = base or AssistParams.base()
        from teleonudge.models.vocabulary import CueCatalogue

        cat = CueCatalogue.default()
        self.cue_costs = dict(cue_costs) if cue_costs is not None else {c.cue: c.total_cost for c in cat}
        dt = model.params.dt
        steps = operator.reaction_delay / dt
        if abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
            raise ParameterError(f"operator.reaction_delay = {operator.reaction_delay} s is not a whole number of steps of dt = {dt} s")
        self.reaction_steps = int(round(steps))
        self.n, self.d = model.n, model.d
        self.m = 4 + 2 * self.d
        self._rot = model.params.axis_rotation()
        self._offset = model.params.axis_offset()
        self._groups = model.axis_groups
        k = model.axis_constants
        self._k = k
        g = model.params.guidance
        self._sat = np.array([g.saturation_distance if lo < 3 else g.angular_saturation
                              for lo, hi in self._groups for _ in range(lo, hi)], dtype=float)
        self._group_of_axis = np.array([gi for gi, (lo, hi) in enumerate(self._groups) for _ in range(lo, hi)])
        self._trans = np.arange(self.n) < min(self.n, 3)
        self._robot_exp = model.robot_exponentials() if self.d >= 1 else None
        self._span = np.maximum(self.ranges.upper() - self.ranges.lower(), 1e-12)
        self._dyn_rows, self._shift_dst, self._shift_src = self._patterns()
        self._robot_blocks = self._block_types()[1]
        self._q_cache: dict[bytes, np.ndarray] = {}
        self._set_cache: collections.OrderedDict[tuple, _SetConstants] = collections.OrderedDict()
        self._step_weights = dt * self.discount ** np.arange(self.horizon + 1)  # gamma^k dt
        op = observation.params
        self._vis_const = np.where(self._trans, 0.0, op.visual_orientation_std**2)
        for a in (self._sat, self._group_of_axis, self._trans, self._step_weights, self._vis_const, self._shift_dst, self._shift_src):
            a.setflags(write=False)  # shared by every Prepared

    # ------------------------------------------------------------------------------------
    # layout helpers
    # ------------------------------------------------------------------------------------

    @property
    def r_index(self) -> int:
        """Per-axis index of the pose the visual rows see: x_r[k-d] (x_r itself when d = 0)."""
        return 4 + 2 * self.d - 1 if self.d >= 1 else 2

    def _patterns(self):
        d = self.d
        if d == 0:
            return (((0, 1, 2, 3), (0, 1, 2, 3)),), np.zeros(0, dtype=int), np.zeros(0, dtype=int)
        hd, rd = 4 + d - 1, 4 + 2 * d - 1
        dyn = (((0, 1), (0, 1, rd)), ((2, 3), (2, 3, hd)))
        dst = list(range(4, 4 + 2 * d))
        src = [0] + list(range(4, 4 + d - 1)) + [2] + list(range(4 + d, 4 + 2 * d - 1))
        return dyn, np.array(dst), np.array(src)

    def _block_types(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-axis state indices of handle-type blocks, robot-type blocks, and the robot
        *position* blocks (which carry the offset p_BH)."""
        d = self.d
        handle = [0, 1] + list(range(4, 4 + d))
        robot = [2, 3] + list(range(4 + d, 4 + 2 * d))
        pos = [2] + list(range(4 + d, 4 + 2 * d))
        return np.array(handle), np.array(robot), np.array(pos)

    def block_transforms(self, frames: np.ndarray) -> list[np.ndarray]:
        """Per per-axis state j, the (N, n, n) rotation from frame to model coordinates."""
        robot = np.einsum("ij,njk->nik", self._rot, frames)
        _, rob, _ = self._block_types()
        return [robot if j in set(rob.tolist()) else frames for j in range(self.m)]

    def to_frame(self, x: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """Model-coordinate states (N, nx) (or (nx,)) -> per-axis frame coordinates (m, N, n)."""
        nc = frames.shape[0]
        x = np.broadcast_to(np.asarray(x, dtype=float), (nc, self.model.nx))
        blocks = x.reshape(nc, self.m, self.n).copy()
        hnd, rob, pos = self._block_types()
        blocks[:, pos, :] -= self._offset
        robot = np.einsum("ij,njk->nik", self._rot, frames)
        out = np.empty((self.m, nc, self.n))
        out[hnd] = np.einsum("nba,njb->jna", frames, blocks[:, hnd, :])
        out[rob] = np.einsum("nba,njb->jna", robot, blocks[:, rob, :])
        return out

    def from_frame(self, s: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`to_frame`: (m, N, n) -> (N, nx)."""
        nc = frames.shape[0]
        hnd, rob, pos = self._block_types()
        robot = np.einsum("ij,njk->nik", self._rot, frames)
        out = np.empty((nc, self.m, self.n))
        out[:, hnd, :] = np.einsum("nab,jnb->nja", frames, s[hnd])
        out[:, rob, :] = np.einsum("nab,jnb->nja", robot, s[rob])
        out[:, pos, :] += self._offset
        return out.reshape(nc, self.model.nx)

    # ------------------------------------------------------------------------------------
    # candidate-dependent pieces
    # ------------------------------------------------------------------------------------

    def _theta(self, assist: np.ndarray, target: np.ndarray) -> np.ndarray:
        """(B, 4) assist rows -> (B, ntheta)."""
        return np.concatenate([assist, np.broadcast_to(target, (assist.shape[0], self.n))], axis=1)

    def _scale(self, assist: np.ndarray) -> np.ndarray:
        """Per-axis workspace scale (B, n): s_ws on translation, 1 on rotation."""
        return np.where(self._trans[None, :], assist[:, 1:2], 1.0)

    def handle_target(self, assist: np.ndarray, target: np.ndarray) -> np.ndarray:
        """The target in handle coordinates x_t = R^T (target - p) / s  (B, n)."""
        return ((target - self._offset) @ self._rot) / self._scale(assist)

    def info_matrices(self, point: DecisionPoint, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Cue information on the delayed robot pose, in *handle* coordinates:
        (N (N, n, n) total, w_d (N,), c_d (n,) frozen distance row in {B}, A (N, n, n) weighted
        alignment part in handle coordinates)."""
        op = self.observation.params
        n, nc = self.n, phi.shape[0]
        lay = self.model.layout
        if self.d >= 1:
            seen = point.belief_mean[lay.index("robot_history", 0, self.d) : lay.index("robot_history", 0, self.d) + n]
        else:
            seen = point.belief_mean[lay["robot_position"]]
        rel = np.zeros(n)
        lin = min(n, 3)
        rel[:lin] = (seen - point.target)[:lin]
        dist = math.sqrt(float(rel @ rel) + op.distance_smoothing**2)
        c_d = rel / dist  # d dist / d x_r' (translational; zeros on rotation)
        idx = {c: i for i, c in enumerate(INFO_CUES)}
        w_d = phi[:, idx[Cue.distance]] / op.distance_std**2
        w_a = phi[:, idx[Cue.alignment_linear]] / op.alignment_linear_std**2 if n >= 3 else np.zeros(nc)
        w_r = phi[:, idx[Cue.alignment_rotational]] / op.alignment_rotational_std**2 if n == 6 else np.zeros(nc)
        align = np.zeros((n, n))
        if n >= 3:
            align[0, 0] = align[1, 1] = 1.0
        rot_id = np.zeros((n, n))
        if n == 6:
            rot_id[3:, 3:] = np.eye(3)
        # robot -> handle coordinates: R^T M R
        rt = self._rot.T
        cc = rt @ np.outer(c_d, c_d) @ self._rot
        al = rt @ align @ self._rot
        rr = rt @ rot_id @ self._rot
        a_part = w_a[:, None, None] * al + w_r[:, None, None] * rr
        total = w_d[:, None, None] * cc + a_part
        return total, w_d, c_d, a_part

    def frames(self, info: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """Task frames (N, n, n) (columns = frame axes in handle coordinates): per axis group,
        eigenvectors of the cue information, each degenerate eigenspace turned so that its
        first axis is the projection of ``direction`` (N, n) (the guidance direction).
        The eigen-decomposition is done once per distinct information matrix (one per cue
        set); the turn towards the direction is vectorised over the candidates."""
        nc, n = info.shape[0], self.n
        out = np.zeros((nc, n, n))
        keys: dict[bytes, list[int]] = {}
        for c in range(nc):
            keys.setdefault(info[c].tobytes(), []).append(c)
        for rows in keys.values():
            idx = np.array(rows)
            for lo, hi in self._groups:
                out[np.ix_(idx, np.arange(lo, hi), np.arange(lo, hi))] = _group_frames(
                    info[rows[0], lo:hi, lo:hi], direction[idx, lo:hi])
        return out

    def _process_noise(self, assist: np.ndarray) -> np.ndarray:
        """Per-axis process noise of the plant states [x_h, v_h, x_r, v_r]: (B, n, 4, 4), the
        model's Van Loan discretisation (TeleopModel.process_noise_cov), one axis group at a
        time (the axes of a group are identical); memoised per assist vector."""
        b = assist.shape[0]
        out = np.empty((b, self.n, 4, 4))
        todo: list[int] = []
        for i in range(b):
            hit = self._q_cache.get(assist[i].tobytes())
            if hit is None:
                todo.append(i)
            else:
                out[i] = hit
        if todo:
            a = assist[todo]
            k = self._k
            dt = self.model.params.dt
            bb, ng = len(todo), len(self._groups)
            lo = np.array([g[0] for g in self._groups])
            scale = self._scale(a)[:, lo]  # (B', G)
            m_h, m_r = k.handle_mass[lo], k.robot_mass[lo]
            k_eff = k.handle_stiffness[lo] + k.coupling_stiffness[lo] + a[:, 0:1] * k.guidance_stiffness[lo]
            d_eff = k.handle_damping[lo] + k.coupling_damping[lo] + a[:, 2:3] * k.resist_damping[lo]
            ac = np.zeros((bb, ng, 4, 4))
            ac[..., 0, 1] = 1.0
            ac[..., 2, 3] = 1.0
            ac[..., 1, 0] = -k_eff / m_h
            ac[..., 1, 1] = -d_eff / m_h
            ac[..., 3, 2] = -k.robot_stiffness[lo] / m_r
            ac[..., 3, 3] = -k.robot_damping[lo] / m_r
            if self.d == 0:
                ac[..., 1, 2] = k.coupling_stiffness[lo] / (scale * m_h)
                ac[..., 3, 0] = k.robot_stiffness[lo] * scale / m_r
            w = np.zeros((bb, ng, 4, 4))
            w[..., 1, 1] = k.handle_noise_psd[lo] / m_h**2
            w[..., 3, 3] = k.robot_noise_psd[lo] / m_r**2
            vl = np.zeros((bb * ng, 8, 8))
            vl[:, :4, :4] = -ac.reshape(-1, 4, 4)
            vl[:, :4, 4:] = w.reshape(-1, 4, 4)
            vl[:, 4:, 4:] = np.swapaxes(ac.reshape(-1, 4, 4), 1, 2)
            vl *= dt
            norm = float(np.max(np.sum(np.abs(vl), axis=1)))
            e = expm_taylor(NumpyOps(), vl, expm_squarings(norm), order=14, like=vl)
            q = np.swapaxes(e[:, 4:, 4:], 1, 2) @ e[:, :4, 4:]
            q = 0.5 * (q + np.swapaxes(q, 1, 2))
            q = q.reshape(bb, ng, 4, 4)[:, self._group_of_axis]
            for j, i in enumerate(todo):
                out[i] = q[j]
                if len(self._q_cache) < 4096:
                    self._q_cache[assist[i].tobytes()] = q[j].copy()
        return out

    def _dynamics(self, assist: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
        """Per-axis dynamic rows of the linear part for assist rows (B, 4): w_lin per pattern
        group (R, T, B, n) and the input column b (4, B, n). (The covariance Jacobian adds the
        guidance remainder's Jacobian on source column 0 per decision, see :meth:`prepare`.)"""
        b = assist.shape[0]
        n, d = self.n, self.d
        theta = self._theta(assist, np.zeros(n))
        exps = self.model.handle_exponentials(theta)  # per group (B, 3, 3) or (B, 5, 5)
        k = self._k
        scale = self._scale(assist)
        b_in = np.zeros((4, b, n))
        if d >= 1:
            wh = np.zeros((2, 3, b, n))
            wr = np.zeros((2, 3, b, n))
            for gi, (lo, hi) in enumerate(self._groups):
                e = exps[gi]
                er = self._robot_exp[gi]
                sl = slice(lo, hi)
                for r in range(2):
                    wh[r, 0, :, sl] = e[:, r, 0:1]
                    wh[r, 1, :, sl] = e[:, r, 1:2]
                    wh[r, 2, :, sl] = e[:, r, 2:3] * k.coupling_stiffness[sl] / scale[:, sl]
                    b_in[r, :, sl] = e[:, r, 2:3]
                    wr[r, 0, :, sl] = er[r, 0]
                    wr[r, 1, :, sl] = er[r, 1]
                    wr[r, 2, :, sl] = er[r, 2] * k.robot_stiffness[sl] * scale[:, sl]
            return [wh, wr], b_in
        w4 = np.zeros((4, 4, b, n))
        for gi, (lo, hi) in enumerate(self._groups):
            e = exps[gi]
            sl = slice(lo, hi)
            for r in range(4):
                for c in range(4):
                    w4[r, c, :, sl] = e[:, r, c : c + 1]
                b_in[r, :, sl] = e[:, r, 4:5]
        return [w4], b_in

    def _remainder_jacobian(self, err: np.ndarray, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Diagonal (B, n) of R_f^T J_rho R_f and the largest off-diagonal |.| per row (B,),
        J_rho = d rho / d e = (1 - s) I + s^3/e_sat^2 e e^T per group, s = 1/sqrt(1+|e|^2/e_sat^2)."""
        b, n = err.shape
        diag = np.zeros((b, n))
        off = np.zeros(b)
        for lo, hi in self._groups:
            sat = self._sat[lo]
            if math.isinf(sat):
                continue
            e = err[:, lo:hi]
            s = 1.0 / np.sqrt(1.0 + np.sum(e * e, axis=1) / sat**2)
            jac = (1.0 - s)[:, None, None] * np.eye(hi - lo) + (s**3 / sat**2)[:, None, None] * e[:, :, None] * e[:, None, :]
            f = frames[:, lo:hi, lo:hi]
            jf = f.transpose(0, 2, 1) @ jac @ f
            dg = np.diagonal(jf, axis1=1, axis2=2)
            diag[:, lo:hi] = dg
            jo = jf - dg[:, :, None] * np.eye(hi - lo)
            off = np.maximum(off, np.max(np.abs(jo), axis=(1, 2)))
        return diag, off

    # ------------------------------------------------------------------------------------
    # prepare
    # ------------------------------------------------------------------------------------

    def prepare(self, point: DecisionPoint, candidates: CandidateSet, gain_index: np.ndarray | None = None) -> Prepared:
        """All per-decision, per-candidate arrays of the prediction model. ``gain_index``
        (N, S) overrides the GainSet grid point per candidate segment (the bilevel leader holds
        the warm start's).

        What depends only on the candidate set, the phase, the target and the model (the
        per-candidate exponentials, process noise, gains, phase references, assistance and cue
        costs) is memoised per candidate set (:meth:`constants`); per decision only the
        state-dependent part is computed: the task frames (one per *frame class*: candidates
        with the same cue set and the same first-segment guidance target share one), the
        rotations into them, the guidance-remainder Jacobian and the initial condition."""
        mdl, n, m, d = self.model, self.n, self.m, self.d
        if point.state.shape != (mdl.nx,) or point.belief_mean.shape != (mdl.nx,) or point.belief_cov.shape != (mdl.nx, mdl.nx):
            raise ParameterError(f"DecisionPoint needs state/belief_mean ({mdl.nx},) and belief_cov ({mdl.nx}, {mdl.nx})")
        if point.target.shape != (n,):
            raise ParameterError(f"DecisionPoint.target must have {n} entries")
        if point.phase not in self.phases.names:
            raise ParameterError(f"phase {point.phase!r} is not a phase of task {self.phases.task!r}: {list(self.phases.names)}")
        horizon = sum(candidates.segments)
        if horizon != self.horizon:
            raise ParameterError(f"candidate segments sum to {horizon} steps, the horizon is {self.horizon}")
        sc = self.constants(point.phase, point.target, candidates, gain_index)
        nc, ns = sc.n_candidates, sc.n_segments
        target = point.target
        lay = mdl.layout
        cls = sc.frame_class
        # ---- task frames, one per frame class --------------------------------------------
        info_c, _, c_d, align_c = self.info_matrices(point, sc.phi[sc.class_rep])
        mu_h = point.belief_mean[lay["handle_position"]]
        frames_c = self.frames(info_c, sc.x_t0[sc.class_rep] - mu_h)
        robot_c = self._rot @ frames_c  # (F, n, n) T_r = R_BH R_f
        frames_ct = frames_c.transpose(0, 2, 1)
        robot_ct = robot_c.transpose(0, 2, 1)
        cue_info_c = np.diagonal(frames_ct @ info_c @ frames_c, axis1=1, axis2=2)
        seen_rel = -c_d
        norm = float(np.linalg.norm(seen_rel))
        direction_robot = seen_rel / norm if norm > 0 else np.zeros(n)
        # task-relevant variance: along the direction to the target with weight 1, across it
        # with weight variance_lateral (translational axes only)
        along = robot_ct @ direction_robot  # (F, n)
        lam = self.weights.variance_lateral
        var_w_c = np.where(self._trans[None, :], lam + (1.0 - lam) * along * along, 0.0)
        state0_c = self.to_frame(point.state, frames_c)
        belief0_c = self.to_frame(point.belief_mean, frames_c)
        cov0_c, dropped_cov_c = self._cov_blocks(point.belief_cov, frames_c, unique=False)
        frames = frames_c[cls]
        robot_frames = robot_c[cls]
        # ---- per candidate segment -------------------------------------------------------
        frames_s = frames if ns == 1 else np.repeat(frames, ns, axis=0)
        jdiag, joff = self._remainder_jacobian(sc.x_t - mu_h, frames_s)
        # the guidance remainder force -s_g k_g rho(e) enters like the human force; its
        # Jacobian w.r.t. x_h is +s_g k_g J_rho (e = x_t - x_h), on source column 0 (x_h)
        jac = sc.gk * jdiag.reshape(nc, ns, n).transpose(1, 0, 2)  # (S, N, n) [N/m]
        w_cov = [w.copy() for w in sc.w_lin]
        first = w_cov[0]
        first[:, :, 0] += sc.b_in[:, : first.shape[1]] * jac[:, None]
        target_frame = (sc.x_t[:, None, :] @ frames_s)[:, 0, :].reshape(nc, ns, n).transpose(1, 0, 2)  # (S, N, n)
        c0 = sc.b_in * (sc.gk * target_frame)[:, None, :, :]
        if d >= 1:
            c0[:, 2:] = 0.0
        kc = max(float(np.max(self._k.coupling_stiffness)), 1e-12)
        dropped_coupling = (sc.strongest * joff / kc).reshape(nc, ns).max(axis=1)
        # ---- follower policy per segment: gains and references rotated into the frames -----
        hnd, rob, _ = self._block_types()
        gain = np.empty((ns, n, m, nc, n))
        gain[:, :, hnd] = (sc.gains_handle @ frames).reshape(nc, ns, n, hnd.size, n).transpose(1, 2, 3, 0, 4)
        gain[:, :, rob] = (sc.gains_robot @ robot_frames).reshape(nc, ns, n, rob.size, n).transpose(1, 2, 3, 0, 4)
        robot_s = robot_frames if ns == 1 else np.repeat(robot_frames, ns, axis=0)
        x_ref_f = np.empty((ns, m, nc, n))
        x_ref_f[:, hnd] = (sc.x_ref_blocks[:, hnd, :] @ frames_s).reshape(nc, ns, hnd.size, n).transpose(1, 2, 0, 3)
        x_ref_f[:, rob] = (sc.x_ref_blocks[:, rob, :] @ robot_s).reshape(nc, ns, rob.size, n).transpose(1, 2, 0, 3)
        ref_robot = x_ref_f[:, 2]  # (S, N, n)
        # ---- initial condition ---------------------------------------------------------
        unbiased = bool(np.array_equal(point.state, point.belief_mean))
        r = self.reaction_steps
        if r:
            if point.pending is not None:
                pend = np.asarray(point.pending, dtype=float)
                if pend.shape != (r, n):
                    raise ParameterError(f"DecisionPoint.pending must be ({r}, {n}) for a reaction delay of {r} steps")
            else:
                th0 = mdl.theta(point.assist, target)
                pend = np.tile(mdl.holding_force(point.state, th0), (r, 1))
            pending = np.broadcast_to(pend[:, None, :], (r, nc, n)).copy()
        else:
            pending = np.zeros((0, nc, n))
        # ---- cost pieces ---------------------------------------------------------------
        now = point.assist.as_vector()
        assist = candidates.assist
        change = np.sum(((assist[:, 0, :] - now) / self._span) ** 2, axis=1) + sc.change_between
        op = self.observation.params
        unc = self.phases.uncertainty if self.operator.uncertainty_scaling else UncertaintyScaling(kappa=0.0)
        return Prepared(
            n_candidates=nc, m=m, n=n, steps=self.horizon, seg_of_step=sc.seg_of_step,
            frames=frames, robot_frames=robot_frames,
            dyn_rows=self._dyn_rows, shift_dst=self._shift_dst, shift_src=self._shift_src,
            w_lin=sc.w_lin, w_cov=w_cov, b_in=sc.b_in, c0=c0, q=sc.q,
            target_frame=target_frame, guidance_gain=sc.gk, guidance_sat=self._sat,
            group_of_axis=self._group_of_axis,
            obs_handle_var=np.full(n, op.proprioception_std**2), obs_r_index=self.r_index,
            cue_info=cue_info_c[cls], cue_dist_weight=sc.w_d,
            cue_dist_dir=(robot_ct @ c_d)[cls],
            cue_align=(frames_ct @ align_c @ frames_c)[cls],
            vis_trans=self._trans, vis_const_var=self._vis_const,
            vis_std0=op.visual_std_at_target, vis_std1=op.visual_std_per_metre, dist_eps=op.distance_smoothing,
            target_robot=(robot_ct @ (target - self._offset))[cls],
            gain=gain, x_ref=x_ref_f, u_ref=sc.u_ref, max_force=self.operator.max_force,
            alpha_kappa=unc.kappa, alpha_sigma_ref=unc.sigma_ref,
            reaction_steps=r, pending=pending,
            state0=state0_c[:, cls], belief0=belief0_c[:, cls], cov0=cov0_c[:, :, cls], unbiased=unbiased,
            ref_robot=ref_robot, trans_mask=self._trans, var_weights=var_w_c[cls], weights=self.weights,
            step_weights=self._step_weights,
            assist_cost=sc.strength, change_cost=change, cue_cost=sc.cue_cost,
            dropped_coupling=dropped_coupling, dropped_cov=dropped_cov_c[cls], direction_robot=direction_robot,
        )

    def constants(self, phase: str, target: np.ndarray, candidates: CandidateSet,
                  gain_index: np.ndarray | None = None) -> _SetConstants:
        """The state-independent part of :meth:`prepare` for ``candidates`` in ``phase`` towards
        ``target``, memoised (the last few candidate sets; a leader's candidate set repeats
        from decision to decision while the parameters in force and the cues allowed do)."""
        gkey = None if gain_index is None else np.asarray(gain_index, dtype=np.int64).tobytes()
        key = (candidates.key, phase, np.asarray(target, dtype=float).tobytes(), gkey)
        hit = self._set_cache.get(key)
        if hit is not None:
            self._set_cache.move_to_end(key)
            return hit
        sc = self._build_constants(phase, np.asarray(target, dtype=float), candidates, gain_index)
        self._set_cache[key] = sc
        while len(self._set_cache) > self.SET_CACHE:
            self._set_cache.popitem(last=False)
        return sc

    def _build_constants(self, phase: str, target: np.ndarray, candidates: CandidateSet,
                         gain_index: np.ndarray | None) -> _SetConstants:
        n, m = self.n, self.m
        nc, ns = candidates.size, len(candidates.segments)
        assist = candidates.assist  # (N, S, 4)
        flat = assist.reshape(nc * ns, 4)
        phi = candidates.phi
        x_t = self.handle_target(flat, target)  # (N*S, n) handle coords
        x_t0 = x_t.reshape(nc, ns, n)[:, 0]
        # candidates with the same cue set and first-segment guidance target share a task frame
        _, class_rep, frame_class = np.unique(np.concatenate([phi, x_t0], axis=1), axis=0,
                                              return_index=True, return_inverse=True)
        w_lin, b_in = self._dynamics(flat)
        w_lin = [np.ascontiguousarray(w.reshape(w.shape[:2] + (nc, ns, n)).transpose(3, 0, 1, 2, 4)) for w in w_lin]
        b_in = np.ascontiguousarray(b_in.reshape(4, nc, ns, n).transpose(2, 0, 1, 3))
        gk = np.ascontiguousarray((flat[:, 0:1] * self._k.guidance_stiffness[None, :]).reshape(nc, ns, n).transpose(1, 0, 2))
        q = np.ascontiguousarray(self._process_noise(flat).reshape(nc, ns, n, 4, 4).transpose(1, 3, 4, 0, 2))
        strongest = np.max(flat[:, 0:1] * self._k.guidance_stiffness[None, :], axis=1)
        spec = self.phases[phase]
        gidx = self.gains.grid_indices(flat).reshape(nc, ns) if gain_index is None else np.asarray(gain_index, dtype=int)
        if gidx.shape != (nc, ns):
            raise ParameterError(f"gain_index must be (N, S) = ({nc}, {ns})")
        k_full = self.gains.gains[self.phases.index(phase)][gidx]  # (N, S, nu, nx)
        kb = k_full.reshape(nc, ns, n, m, n)  # (N, S, nu, j, b)
        hnd, rob, pos = self._block_types()
        gains_handle = np.ascontiguousarray(kb[:, :, :, hnd, :]).reshape(nc, ns * n * hnd.size, n)
        gains_robot = np.ascontiguousarray(kb[:, :, :, rob, :]).reshape(nc, ns * n * rob.size, n)
        x_ref, u_ref, _ = self._references(flat, spec, target)
        blocks = x_ref.reshape(nc * ns, m, n).copy()
        blocks[:, pos, :] -= self._offset
        u_ref = np.ascontiguousarray(u_ref.reshape(nc, ns, n).transpose(1, 0, 2))
        base = self.base.as_vector()
        strength = np.ascontiguousarray(np.sum(((assist - base) / self._span) ** 2, axis=2).T)  # (S, N)
        between = np.zeros(nc)
        if ns > 1:
            between = np.sum(((np.diff(assist, axis=1)) / self._span) ** 2, axis=(1, 2))
        cue_cost = np.array([sum(self.cue_costs[c] for c in cs) for cs in candidates.cues], dtype=float)
        op = self.observation.params
        idx = {c: i for i, c in enumerate(INFO_CUES)}
        w_d = phi[:, idx[Cue.distance]] / op.distance_std**2
        return _SetConstants(
            n_candidates=nc, n_segments=ns, seg_of_step=candidates.segment_of_step(), phi=phi, x_t=x_t,
            x_t0=np.ascontiguousarray(x_t0), frame_class=frame_class.reshape(-1), class_rep=class_rep,
            w_lin=w_lin, b_in=b_in, gk=gk, q=q, strongest=strongest, gains_handle=gains_handle,
            gains_robot=gains_robot, x_ref_blocks=blocks, u_ref=u_ref, strength=strength, change_between=between,
            cue_cost=cue_cost, w_d=w_d,
        )

    def _references(self, assist: np.ndarray, spec, target: np.ndarray):
        """Batched teleonudge.follower.lqg.phase_reference on the design model: x_ref (B, nx),
        u_ref (B, nu) (the holding force at the rest pose: K_h x_h - F_g(x_t - x_h)), robot
        reference (B, n)."""
        n = self.n
        offset = np.zeros(n)
        kk = min(len(spec.reference_offset), n)
        offset[:kk] = spec.reference_offset[:kk]
        robot_ref = target + offset
        scale = self._scale(assist)
        handle_ref = ((robot_ref - self._offset) @ self._rot) / scale
        b = assist.shape[0]
        lay = self.model.layout
        x = np.zeros((b, self.model.nx))
        x_r = scale * (handle_ref @ self._rot.T) + self._offset
        x[:, lay["handle_position"]] = handle_ref
        x[:, lay["robot_position"]] = x_r
        if self.d:
            x[:, lay["handle_history"]] = np.tile(handle_ref, (1, self.d))
            x[:, lay["robot_history"]] = np.tile(x_r, (1, self.d))
        err = self.handle_target(assist, target) - handle_ref
        fg = self.model.guidance_force_batch(assist[:, 0:1], err)
        # coupling at the rest pose: -k_c (x_h - x_v), x_v = R^T (x_r - p)/s (zero up to round-off)
        x_v = ((x_r - self._offset) @ self._rot) / scale
        coupling = -self._k.coupling_stiffness * (handle_ref - x_v)
        device = -self._k.handle_stiffness * handle_ref
        u_ref = -(coupling + fg + device)
        return x, u_ref, robot_ref

    def _cov_blocks(self, cov: np.ndarray, frames: np.ndarray, unique: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Per-axis blocks (m, m, N, n) of Sigma0 in each frame and the relative Frobenius size of
        the cross-axis part that is dropped (N,). Computed once per distinct frame (``unique``;
        pass False when the frames are distinct already)."""
        nc = frames.shape[0]
        if unique:
            uniq, inverse = np.unique(frames.reshape(nc, -1), axis=0, return_inverse=True)
            fu = uniq.reshape(-1, self.n, self.n)
        else:
            fu, inverse = frames, np.arange(nc)
        m, n = self.m, self.n
        c = np.asarray(cov, dtype=float).reshape(m, n, m, n)
        f = fu.shape[0]
        # the rotation of every per-axis state block: T[j] = R_f (handle type) or R_BH R_f (robot type)
        t = np.empty((m, f, n, n))
        t[:] = fu
        t[self._robot_blocks] = self._rot @ fu
        # Y[I, f, a, (J, c)] = sum_b T[I, f, b, a] C[I, b, J, c]; out[I, J, f, a] = sum_c Y[I, f, a, J, c] T[J, f, c, a]
        y = t.transpose(0, 1, 3, 2) @ c.reshape(m, 1, n, m * n)  # (m, F, n, m*n)
        y = y.reshape(m, f, n, m, n)
        out = np.sum(y * t.transpose(1, 3, 0, 2)[None], axis=4).transpose(0, 3, 1, 2)  # (m, m, F, n)
        total = float(np.sum(c * c))  # rotation invariant
        kept = np.sum(out * out, axis=(0, 1, 3))
        dropped = np.sqrt(np.maximum(total - kept, 0.0)) / math.sqrt(max(total, 1e-300))
        if not unique:
            return out, dropped
        inverse = inverse.reshape(-1)
        return out[:, :, inverse, :], dropped[inverse]

    # ------------------------------------------------------------------------------------
    # rollout
    # ------------------------------------------------------------------------------------

    def rollout(self, prep: Prepared, engine: str = "numpy", keep: bool = True) -> RolloutResult:
        """Run the prepared prediction: ``engine`` "numpy" (batched arrays) or "numba"."""
        if engine == "numba":
            from .kernels import rollout_numba

            raw = rollout_numba(prep)
        elif engine == "numpy":
            raw = _rollout_numpy(prep)
        else:
            raise ParameterError(f"engine = {engine!r} must be 'numpy' or 'numba'")
        return self._finish(prep, raw, engine)

    def _finish(self, prep: Prepared, raw: dict[str, np.ndarray], engine: str) -> RolloutResult:
        nc, n = prep.n_candidates, prep.n
        w = prep.weights
        sw = prep.step_weights
        seg = prep.seg_of_step
        robot_f = raw["robot"]  # (H+1, N, n) frame coords
        t_r = prep.robot_frames
        robot = robot_f.transpose(1, 0, 2) @ t_r.transpose(0, 2, 1) + self._offset  # (N, H+1, n) in {B}
        task = w.task_error * (raw["task"] @ sw)
        var = w.belief_variance * (raw["var"] @ sw)
        if self.world is not None and not self.world.params.environment.is_free_space and w.contact_force > 0:
            f = self.world.contact_force_batch(robot.reshape(-1, n)).reshape(nc, -1, n)
            contact = w.contact_force * (np.sum(f * f, axis=2) @ sw)
        else:
            contact = np.zeros(nc)
        seg_w = np.bincount(seg, weights=sw, minlength=prep.assist_cost.shape[0])  # sum of gamma^k dt per segment
        assist = w.assist_strength * (seg_w @ prep.assist_cost)
        cue = w.cue_cost * prep.cue_cost * float(np.sum(sw))
        change = w.assist_change * prep.change_cost
        terms = {"task_error": task, "contact_force": contact, "belief_variance": var,
                 "assist_strength": assist, "cue_cost": cue, "assist_change": change}
        cost = task + contact + var + assist + cue + change  # the order of COST_TERMS
        fin = raw["final_var"]  # (N, n) frame axes
        final_b = ((t_r * t_r) @ fin[:, :, None])[:, :, 0]  # diag(T diag(v) T^T)
        along_f = t_r.transpose(0, 2, 1) @ prep.direction_robot
        along = np.sum(along_f * along_f * fin, axis=1)
        return RolloutResult(
            cost=cost, terms=terms, robot_position=robot, position_variance=raw["trace"],
            final_variance=final_b, variance_along_target=along, alpha=raw["alpha"],
            commands=raw["commands"], engine=engine,
        )


def _group_frames(info: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Orthonormal bases (B, k, k) (columns) diagonalising the symmetric ``info`` (k, k), each
    degenerate eigenspace starting with the projection of the row of ``direction`` (B, k)."""
    b, k = direction.shape
    if k == 1:
        return np.ones((b, 1, 1))
    vals, vecs = np.linalg.eigh(info)
    scale = max(1.0, float(np.max(np.abs(vals))))
    out = np.zeros((b, k, k))
    i = 0
    while i < k:
        j = i + 1
        while j < k and abs(vals[j] - vals[i]) <= 1e-9 * scale:
            j += 1
        sub = vecs[:, i:j]  # (k, c)
        c = j - i
        if c == 1:
            out[:, :, i] = sub[:, 0]
        else:
            q = direction @ sub  # (B, c) subspace coordinates of the direction
            nq = np.linalg.norm(q, axis=1, keepdims=True)
            ok = nq[:, 0] > 1e-12
            q = np.where(ok[:, None], q / np.where(ok[:, None], nq, 1.0), np.eye(c)[0])
            basis = _complete(q)  # (B, c, c) orthonormal, first column q
            out[:, :, i:j] = np.einsum("kc,bcd->bkd", sub, basis)
        i = j
    return out


def _complete(q: np.ndarray) -> np.ndarray:
    """Orthonormal bases (B, c, c) whose first column is the unit vector q (B, c), c = 2 or 3."""
    b, c = q.shape
    out = np.zeros((b, c, c))
    out[:, :, 0] = q
    if c == 2:
        out[:, 0, 1] = -q[:, 1]
        out[:, 1, 1] = q[:, 0]
        return out
    # c == 3: the coordinate axis least aligned with q, orthogonalised, then the cross product
    pick = np.argmin(np.abs(q), axis=1)
    e = np.eye(3)[pick]
    v = e - np.sum(e * q, axis=1, keepdims=True) * q
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    out[:, :, 1] = v
    out[:, :, 2] = np.cross(q, v)
    return out


def _rollout_numpy(p: Prepared) -> dict[str, np.ndarray]:
    """The batched rollout (see the module docstring). Arrays keep the batch (N, n) last."""
    m, nc, n, hor = p.m, p.n_candidates, p.n, p.steps
    u_shape = (nc, n)
    cov = p.cov0.copy()  # (m, m, N, n)
    world = p.state0.copy()  # (m, N, n)
    belief = world if p.unbiased else p.belief0.copy()
    ri = p.obs_r_index
    rh = p.obs_handle_var[None, :]  # (1, n)
    trans = p.vis_trans
    pend = [p.pending[i].copy() for i in range(p.reaction_steps)]
    out_task = np.empty((nc, hor + 1))
    out_var = np.empty((nc, hor + 1))
    out_trace = np.empty((nc, hor + 1))
    out_alpha = np.empty((nc, hor + 1))
    out_robot = np.empty((hor + 1, nc, n))
    out_u = np.empty((nc, hor, n))
    group_masks = [p.group_of_axis == g for g in range(int(p.group_of_axis.max()) + 1)]
    for k in range(hor + 1):
        s = p.seg_of_step[k]
        # ---- measurement update at k (R at the prior mean) -------------------------------
        rv = _visual_var(p, belief[ri])  # (N, n)
        info_r = 1.0 / rv + p.cue_info
        if not p.unbiased:
            nu_h = world[0] - belief[0]
            dy = world[ri] - belief[ri]
            g = dy / rv + np.einsum("nab,nb->na", p.cue_align, dy)
            dist_w = _distance(p, world[ri])
            dist_b = _distance(p, belief[ri])
            g = g + (p.cue_dist_weight * (dist_w - dist_b))[:, None] * p.cue_dist_dir
            z = g / info_r
        s1 = cov[0, 0] + rh
        k1 = cov[:, 0] / s1
        if not p.unbiased:
            belief = belief + k1 * nu_h
            z = z - k1[ri] * nu_h
        cov = cov - k1[:, None] * cov[0][None, :]
        s2 = cov[ri, ri] + 1.0 / info_r
        k2 = cov[:, ri] / s2
        if not p.unbiased:
            belief = belief + k2 * z
        cov = cov - k2[:, None] * cov[ri][None, :]
        # ---- stage quantities ------------------------------------------------------------
        dr = (world[2] - p.ref_robot[s])[:, trans]
        out_task[:, k] = np.sum(dr * dr, axis=1)
        pv = cov[2, 2]  # (N, n)
        out_var[:, k] = np.sum(pv * p.var_weights, axis=1)
        out_trace[:, k] = np.sum(pv[:, trans], axis=1)
        alpha = 1.0 / (1.0 + p.alpha_kappa * np.mean(pv, axis=1) / p.alpha_sigma_ref**2)
        out_alpha[:, k] = alpha
        out_robot[k] = world[2]
        if k == hor:
            break
        # ---- follower command (handle coordinates) ---------------------------------------
        dev = belief - p.x_ref[s]  # (m, N, n)
        fb = np.einsum("ujna,jna->nu", p.gain[s], dev)
        u = np.clip(p.u_ref[s] - alpha[:, None] * fb, -p.max_force, p.max_force)
        if p.reaction_steps:
            pend.append(u)
            u = pend.pop(0)
        out_u[:, k] = u
        u_f = np.einsum("nba,nb->na", p.frames, u)
        # ---- predict (world and belief share the model) ----------------------------------
        world = _step(p, s, world, u_f, group_masks)
        belief = world if p.unbiased else _step(p, s, belief, u_f, group_masks)
        cov = _predict_cov(p, s, cov)
    return {"task": out_task, "var": out_var, "trace": out_trace, "alpha": out_alpha, "robot": out_robot,
            "commands": out_u, "final_var": cov[2, 2].copy()}


def _visual_var(p: Prepared, seen: np.ndarray) -> np.ndarray:
    """Visual variance per axis at the delayed robot pose ``seen`` (N, n) (frame coordinates)."""
    dist = _distance(p, seen)
    lin = (p.vis_std0 + p.vis_std1 * dist) ** 2
    return np.where(p.vis_trans[None, :], lin[:, None], p.vis_const_var[None, :])


def _distance(p: Prepared, seen: np.ndarray) -> np.ndarray:
    rel = (seen - p.target_robot)[:, p.trans_mask]
    return np.sqrt(np.sum(rel * rel, axis=1) + p.dist_eps**2)


def _step(p: Prepared, s: int, x: np.ndarray, u_f: np.ndarray, group_masks) -> np.ndarray:
    """One step of the per-axis semi-linear dynamics in frame coordinates."""
    err = p.target_frame[s] - x[0]  # (N, n)
    force = u_f.copy()
    for gi, mask in enumerate(group_masks):
        sat = p.guidance_sat[mask][0]
        if math.isinf(sat):
            continue
        e = err[:, mask]
        sig = 1.0 / np.sqrt(1.0 + np.sum(e * e, axis=1, keepdims=True) / sat**2)
        force[:, mask] -= p.guidance_gain[s][:, mask] * e * (1.0 - sig)
    out = np.empty_like(x)
    for (rows, srcs), w in zip(p.dyn_rows, p.w_lin):
        ws = w[s]
        for ri, r in enumerate(rows):
            acc = ws[ri, 0] * x[srcs[0]]
            for t in range(1, len(srcs)):
                acc = acc + ws[ri, t] * x[srcs[t]]
            if r < 4:
                acc = acc + p.b_in[s, r] * force + p.c0[s, r]
            out[r] = acc
    if len(p.shift_dst):
        out[p.shift_dst] = x[p.shift_src]
    return out


def _predict_cov(p: Prepared, s: int, cov: np.ndarray) -> np.ndarray:
    """A P A^T + Q with the per-axis sparse rows (batch last)."""
    left = np.empty_like(cov)
    for (rows, srcs), w in zip(p.dyn_rows, p.w_cov):
        ws = w[s]  # (R, T, N, n)
        r0 = np.asarray(rows)
        acc = ws[:, 0, None] * cov[srcs[0]][None]
        for t in range(1, len(srcs)):
            acc = acc + ws[:, t, None] * cov[srcs[t]][None]
        left[r0] = acc
    if len(p.shift_dst):
        left[p.shift_dst] = cov[p.shift_src]
    out = np.empty_like(cov)
    for (rows, srcs), w in zip(p.dyn_rows, p.w_cov):
        ws = w[s]
        r0 = np.asarray(rows)
        acc = ws[None, :, 0] * left[:, srcs[0]][:, None]
        for t in range(1, len(srcs)):
            acc = acc + ws[None, :, t] * left[:, srcs[t]][:, None]
        out[:, r0] = acc
    if len(p.shift_dst):
        out[:, p.shift_dst] = left[:, p.shift_src]
    out[:4, :4] += p.q[s]
    return out
