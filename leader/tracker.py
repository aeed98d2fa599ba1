"""From a TaskSnapshot to the leader's decision point (model state and follower belief).

The model-level world hands the leader the model state (and, if it has one, the follower's
actual belief) through :meth:`StackelbergLeader.decide_state`; the plant hands it a
:class:`~teleonudge.models.vocabulary.TaskSnapshot` through ``decide`` (both leaders use
:meth:`StackelbergLeader.snapshot_point`). The mapping, field by field:

==========================  ========================================================================
snapshot (frames of 3.5.2)  model (per-axis state of the follower's design model, {B} = robot base)
==========================  ========================================================================
``handle_position``,        x_h, v_h: the device frame *is* the model's handle frame {H}, and the
``handle_twist[:3]``        position is the deflection from the mapping origin (the plant engages
                            with the handle there: x_r_cmd = s_ws R_BH x_h + p_BH, 4.1.2)
``ee_position``,            x_r = R_WB^T (p - p_WB), v_r = R_WB^T v with ``[leader.snapshot]``
``ee_twist[:3]``            ``base_position`` p_WB and ``base_rpy_deg`` R_WB. ``ee_position`` must be
                            the model's tool point (the plant's TCP is shifted onto it by the studies'
                            adapter, ``teleonudge.studies.recommenders.ModelFrameLeader``)
``ee_orientation``,         6-DoF models only: rotation vectors R_WB^T log(q) (unit quaternions
``handle_twist[3:]``        required; 3-DoF models ignore orientations)
``target_pose[:3]``         the phase target in {B} (the model's target convention, e.g. the hole
                            mouth for the insertion; the adapter shifts the coordinator's pose)
shift registers             not in a snapshot: constant-velocity back-extrapolation
                            x[k-l] = x[k] - l dt v[k]
``assist``                  the parameters in force (else the leader's last issued, else ``base``)
``active_nudges``           the cues of the nudges active at ``t`` (``start_time <= t < expires``)
                            plus those of the leader's own ledger: on display in every candidate's
                            observation model (phi), never offered again
``budgets``, ``cooldowns``  honoured on top of the leader's ledger (:mod:`teleonudge.leader.budget`);
                            keys: modality names (budgets); modality, cue or assistance-field names
                            (cool-downs, > 0 = cooling). Non-finite or negative budgets count as none
                            left, NaN cool-downs as cooling; unknown keys are ignored; both noted in
                            ``diagnostics.inputs.notes``
``contact_wrench[:3]``      |F| >= ``guards.contact_force_gate``: no assistance change (the prediction
                            is free space); reported in ``diagnostics.inputs.contact_force``
``global_state``, ``task``, not engaged, another task, a phase the gains do not know, no target,
``phase``, NaN anywhere     non-finite values, a degenerate quaternion: "no nudge", reason in
                            ``diagnostics.why_none``
==========================  ========================================================================

Consistency check: the mapped robot pose must lie within ``guards.max_mapping_residual`` of
where the mapping puts it, |x_r - (s_ws R_BH x_h + p_BH)| (:meth:`SnapshotMapper.residual`) — a
few millimetres at rest, up to ~0.15 m of tracking lag at 1 m/s; a wrong ``[leader.snapshot]``
frame or a mapping re-anchored far away (a clutch) is refused instead of predicted from.

The follower's belief is the leader's own estimate (:class:`BeliefTracker`): its mean is the
model state (an unbiased follower: the leader has no better guess of the operator's error), its
covariance the follower's EKF covariance propagated from the previous decision with the cues
that were actually on display in between (Jacobians at the current state, at most
``max_tracker_gap`` seconds, :func:`propagate_covariance`: compiled, ~1 ms for a 0.5 s gap); it
starts at the follower's prior (OperatorParams) and is reset when a trial ends.
"""

from __future__ import annotations

import math

import numpy as np

from teleonudge.follower.operator import OperatorParams
from teleonudge.models.config import ParameterError
from teleonudge.models.observation import ObservationModel
from teleonudge.models.teleop import TeleopModel
from teleonudge.models.vocabulary import TaskSnapshot

from .config import SnapshotFrame

__all__ = ["prior_covariance", "propagate_covariance", "SnapshotMapper", "BeliefTracker"]


def prior_covariance(model: TeleopModel, operator: OperatorParams) -> np.ndarray:
    """The follower's initial belief covariance (as teleonudge.follower.operator builds it)."""
    lay = model.layout
    var = np.zeros(model.nx)
    for name in ("handle_position", "robot_position", "handle_history", "robot_history"):
        var[lay[name]] = operator.prior_position_std**2
    for name in ("handle_velocity", "robot_velocity"):
        var[lay[name]] = operator.prior_velocity_std**2
    return np.diag(var)


def _rpy(rpy_deg) -> np.ndarray:
    roll, pitch, yaw = np.deg2rad(np.asarray(rpy_deg, dtype=float))
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _rotvec(quat_wxyz: np.ndarray) -> np.ndarray:
    """Rotation vector of a unit quaternion (w, x, y, z) [rad]."""
    q = np.asarray(quat_wxyz, dtype=float)
    q = q / np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    s = float(np.linalg.norm(q[1:]))
    if s < 1e-12:
        return 2.0 * q[1:]
    return 2.0 * math.atan2(s, q[0]) * q[1:] / s


class SnapshotMapper:
    """TaskSnapshot -> (model state (nx,), target (n,) in {B})."""

    def __init__(self, model: TeleopModel, frame: SnapshotFrame) -> None:
        self.model = model
        self.rot_wb = _rpy(frame.base_rpy_deg)
        self.p_wb = np.asarray(frame.base_position, dtype=float)

    def to_base(self, p_world: np.ndarray) -> np.ndarray:
        return self.rot_wb.T @ (np.asarray(p_world, dtype=float) - self.p_wb)

    def state(self, snapshot: TaskSnapshot) -> np.ndarray:
        mdl = self.model
        n, lay, dt = mdl.n, mdl.layout, mdl.params.dt
        lin = min(n, 3)
        x = np.zeros(mdl.nx)
        x_h = np.zeros(n)
        v_h = np.zeros(n)
        x_r = np.zeros(n)
        v_r = np.zeros(n)
        x_h[:lin] = snapshot.handle_position[:lin]
        v_h[:lin] = snapshot.handle_twist[:lin]
        x_r[:lin] = self.to_base(snapshot.ee_position)[:lin]
        v_r[:lin] = (self.rot_wb.T @ snapshot.ee_twist[:3])[:lin]
        if n == 6:
            v_h[3:] = snapshot.handle_twist[3:]
            v_r[3:] = self.rot_wb.T @ snapshot.ee_twist[3:]
            x_r[3:] = self.rot_wb.T @ _rotvec(snapshot.ee_orientation)
        x[lay["handle_position"]] = x_h
        x[lay["handle_velocity"]] = v_h
        x[lay["robot_position"]] = x_r
        x[lay["robot_velocity"]] = v_r
        for lag in range(1, mdl.d + 1):
            i = lay.index("handle_history", 0, lag)
            x[i : i + n] = x_h - lag * dt * v_h
            j = lay.index("robot_history", 0, lag)
            x[j : j + n] = x_r - lag * dt * v_r
        return x

    def residual(self, state: np.ndarray, assist) -> float:
        """|x_r - (s_ws R_BH x_h + p_BH)| [m] (translation): how far the mapped robot pose is from
        where the model's handle-to-robot mapping puts it. Millimetres while the robot tracks
        (delay, compliance, contact); centimetres when the snapshot is in another frame."""
        mdl = self.model
        lay, lin = mdl.layout, min(mdl.n, 3)
        x_h = state[lay["handle_position"]]
        x_r = state[lay["robot_position"]]
        scale = np.ones(mdl.n)
        scale[:lin] = assist.workspace_scale
        cmd = mdl.params.axis_rotation() @ (scale * x_h) + mdl.params.axis_offset()
        return float(np.linalg.norm((x_r - cmd)[:lin]))

    def target(self, snapshot: TaskSnapshot) -> np.ndarray:
        if snapshot.target_pose is None:
            raise ParameterError("TaskSnapshot.target_pose is needed by the Stackelberg leader (it predicts towards the target)")
        n = self.model.n
        out = np.zeros(n)
        out[: min(n, 3)] = self.to_base(snapshot.target_pose[:3])[: min(n, 3)]
        if n == 6:
            out[3:] = self.rot_wb.T @ _rotvec(snapshot.target_pose[3:])
        return out


class BeliefTracker:
    """The leader's estimate of the follower's belief covariance between decisions."""

    def __init__(self, model: TeleopModel, observation: ObservationModel, operator: OperatorParams, max_gap: float) -> None:
        self.model = model
        self.observation = observation
        self.operator = operator
        self.max_gap = max_gap
        self.reset()

    def reset(self) -> None:
        self.cov = prior_covariance(self.model, self.operator)
        self.t: float | None = None
        self.theta: np.ndarray | None = None
        self.phi: np.ndarray | None = None

    def advance(self, t: float, state: np.ndarray, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """Propagate the covariance to ``t`` with the information structure in force since the
        last call (``phi`` of the previous call) and return it (nx, nx)."""
        if self.t is not None and t > self.t and self.theta is not None:
            dt = self.model.params.dt
            steps = int(min(round((t - self.t) / dt), round(self.max_gap / dt)))
            th, ph = self.theta, self.phi
            u = np.zeros(self.model.nu)
            a = self.model.jacobians(state, u, th)[0]
            q = self.model.process_noise_cov(th)
            c = self.observation.jacobian(state, th)
            r = self.observation.noise_cov(state, th, ph)
            self.cov = propagate_covariance(self.cov, a, q, c, r, steps)
        if self.t is None or t >= self.t:
            self.t = t
        self.theta = np.asarray(theta, dtype=float).copy()
        self.phi = np.asarray(phi, dtype=float).copy()
        return self.cov.copy()


def propagate_covariance(cov: np.ndarray, a: np.ndarray, q: np.ndarray, c: np.ndarray, r: np.ndarray, steps: int,
                         rtol: float = 1e-13) -> np.ndarray:
    """``steps`` EKF steps of the covariance alone with frozen matrices (nx, nx) -> (nx, nx):
    predict P = A P A^T + Q (as :func:`~teleonudge.follower.ekf.ekf_predict`), update
    P = P - K C P with the optimal gain K = P C^T (C P C^T + R)^-1 (algebraically the Joseph
    form of :func:`~teleonudge.follower.ekf.ekf_update`; a third of its products; symmetrised
    every step; tests: equal to the follower's functions to round-off). The recursion is
    time-invariant (a Riccati difference equation), so it stops early once a step changes P by
    less than ``rtol`` relative (Frobenius): the remaining steps would change it by round-off."""
    from . import kernels

    if kernels.available():
        p, ok = kernels.riccati_steps_numba(cov, a, q, c, r, steps, rtol)
        if not ok:
            raise ParameterError("innovation covariance S = C P C^T + R is not positive definite (check R)")
        return p
    p = np.array(cov, dtype=float)
    at, ct = a.T, c.T
    for _ in range(int(steps)):
        prior = a @ p @ at + q
        cp = c @ prior
        gain_t = np.linalg.solve(cp @ ct + r, cp)  # K^T = S^-1 C P (S symmetric)
        post = prior - gain_t.T @ cp
        post = 0.5 * (post + post.T)
        done = np.linalg.norm(post - p) <= rtol * np.linalg.norm(post)
        p = post
        if done:
            break
    return p
