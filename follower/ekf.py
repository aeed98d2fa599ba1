"""EKF belief of the operator (thesis eqs. 4.7–4.10).

A functional core — :func:`ekf_predict`, :func:`ekf_update` and their batched forms — with the
models passed in as callables or matrices, and a thin class :class:`BeliefEKF` that binds them to
the teleoperation and observation models and keeps priors and posteriors for diagnostics (in the
manner of filterpy's ``kalman/EKF.py``). The covariance update is the Joseph form
(I - K C) P (I - K C)^T + K R K^T, which stays symmetric positive semi-definite in floating point.

The information structure phi (which cues are shown) enters only through R(x, theta, phi):
this is how informational nudges shape the belief (4.1.3).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from teleonudge.models.config import ParameterError
from teleonudge.models.observation import ObservationModel
from teleonudge.models.teleop import TeleopModel

__all__ = [
    "UpdateResult",
    "ekf_predict",
    "ekf_update",
    "ekf_predict_batch",
    "ekf_update_batch",
    "BeliefEKF",
]

_LOG_2PI = math.log(2.0 * math.pi)


@dataclasses.dataclass(frozen=True)
class UpdateResult:
    """A measurement update: posterior and its diagnostics."""

    mean: np.ndarray  # (nx,)
    cov: np.ndarray  # (nx, nx)
    innovation: np.ndarray  # y - h(x_prior) (ny,)
    innovation_cov: np.ndarray  # S (ny, ny)
    gain: np.ndarray  # K (nx, ny)
    nis: float  # normalised innovation squared, innovation^T S^-1 innovation
    log_likelihood: float  # log N(y; h(x_prior), S)


def ekf_predict(
    mean: np.ndarray,
    cov: np.ndarray,
    u: np.ndarray,
    f: Callable[[np.ndarray, np.ndarray], np.ndarray],
    jac_f: Callable[[np.ndarray, np.ndarray], np.ndarray],
    q: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eqs. 4.7–4.8: mu- = f(mu, u), P- = A P A^T + Q with A = df/dx at (mu, u).

    Returns (mean_prior (nx,), cov_prior (nx, nx), A (nx, nx))."""
    a = jac_f(mean, u)
    prior = f(mean, u)
    p = a @ cov @ a.T + q
    return prior, 0.5 * (p + p.T), a


def ekf_update(
    mean: np.ndarray,
    cov: np.ndarray,
    y: np.ndarray,
    h: Callable[[np.ndarray], np.ndarray],
    jac_h: Callable[[np.ndarray], np.ndarray],
    r: np.ndarray,
) -> UpdateResult:
    """Eqs. 4.9–4.10 with the Joseph-form covariance: C = dh/dx at the prior mean,
    S = C P C^T + R, K = P C^T S^-1 (by Cholesky solves), mu+ = mu- + K (y - h(mu-))."""
    c = jac_h(mean)
    innovation = y - h(mean)
    cp = c @ cov
    s = cp @ c.T + r
    try:
        chol = np.linalg.cholesky(s)  # also the positive-definiteness check and log det S
    except np.linalg.LinAlgError as exc:
        raise ParameterError("innovation covariance S = C P C^T + R is not positive definite (check R)") from exc
    # one solve for both S^-1 C P (-> K = P C^T S^-1, S symmetric) and S^-1 innovation; numpy's
    # LAPACK wrappers, not scipy's, whose array-API layer costs more than the arithmetic here
    w = np.linalg.solve(s, np.column_stack([cp, innovation]))
    gain = w[:, :-1].T
    i_kc = np.eye(cov.shape[0]) - gain @ c
    post = i_kc @ cov @ i_kc.T + gain @ r @ gain.T
    nis = float(innovation @ w[:, -1])
    logdet = 2.0 * float(np.sum(np.log(np.diag(chol))))
    loglik = -0.5 * (nis + logdet + innovation.size * _LOG_2PI)
    return UpdateResult(mean + gain @ innovation, 0.5 * (post + post.T), innovation, s, gain, nis, loglik)


def ekf_predict_batch(
    means: np.ndarray, covs: np.ndarray, means_next: np.ndarray, a: np.ndarray, q: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Batched eq. 4.8 for N beliefs at once: covs (N, nx, nx), a (N, nx, nx) or (nx, nx),
    q (N, nx, nx) or (nx, nx); ``means_next`` (N, nx) = f(means, u) computed by the caller
    (e.g. :meth:`TeleopModel.step_batch`). Returns (means_next, covs_next)."""
    p = np.matmul(np.matmul(a, covs), np.swapaxes(a, -1, -2)) + q
    return means_next, 0.5 * (p + np.swapaxes(p, -1, -2))


def ekf_update_batch(
    means: np.ndarray,
    covs: np.ndarray,
    innovations: np.ndarray,
    c: np.ndarray,
    r_diag: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched eqs. 4.9–4.10 (Joseph form) for N beliefs with diagonal R:
    means (N, nx), covs (N, nx, nx), innovations (N, ny), c (N, ny, nx) or (ny, nx),
    r_diag (N, ny). Returns (means, covs, nis (N,))."""
    c = np.broadcast_to(c, (means.shape[0],) + np.shape(c)[-2:])
    pct = np.matmul(covs, np.swapaxes(c, -1, -2))  # P C^T (N, nx, ny)
    s = np.matmul(c, pct)
    idx = np.arange(s.shape[-1])
    s[:, idx, idx] += r_diag
    chol = np.linalg.cholesky(s)
    # K^T = S^-1 C P, via two triangular solves (batched)
    z = np.linalg.solve(chol, np.swapaxes(pct, -1, -2))
    gain = np.swapaxes(np.linalg.solve(np.swapaxes(chol, -1, -2), z), -1, -2)  # (N, nx, ny)
    nx = means.shape[1]
    i_kc = np.eye(nx) - np.matmul(gain, c)
    post = np.matmul(np.matmul(i_kc, covs), np.swapaxes(i_kc, -1, -2))
    post += np.matmul(gain * r_diag[:, None, :], np.swapaxes(gain, -1, -2))
    white = np.linalg.solve(chol, innovations[..., None])[..., 0]
    nis = np.sum(white * white, axis=-1)
    return means + np.einsum("nij,nj->ni", gain, innovations), 0.5 * (post + np.swapaxes(post, -1, -2)), nis


class BeliefEKF:
    """The operator's belief b = (mu, Sigma) over the teleoperation state, bound to a
    :class:`TeleopModel` and an :class:`ObservationModel` at parameters theta and information
    structure phi (both may change between steps). Keeps ``mean_prior``/``cov_prior`` and
    ``mean_post``/``cov_post`` and the last :class:`UpdateResult` for diagnostics."""

    def __init__(
        self,
        model: TeleopModel,
        observation: ObservationModel,
        mean: np.ndarray,
        cov: np.ndarray,
        theta: np.ndarray,
        phi: np.ndarray | None = None,
    ) -> None:
        self.model = model
        self.observation = observation
        self.theta = np.asarray(theta, dtype=float).copy()
        self.phi = observation.phi() if phi is None else np.asarray(phi, dtype=float).copy()
        mean = np.asarray(mean, dtype=float).copy()
        cov = np.asarray(cov, dtype=float).copy()
        if mean.shape != (model.nx,) or cov.shape != (model.nx, model.nx):
            raise ParameterError(f"belief needs mean ({model.nx},) and cov ({model.nx}, {model.nx})")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
            raise ParameterError("belief mean and covariance must be finite")
        self.mean, self.cov = mean, cov
        self.mean_prior, self.cov_prior = mean.copy(), cov.copy()
        self.mean_post, self.cov_post = mean.copy(), cov.copy()
        self.last_update: UpdateResult | None = None
        self._q_theta: np.ndarray | None = None
        self._q: np.ndarray | None = None

    def process_noise(self) -> np.ndarray:
        """Q at the current theta (cached while theta is unchanged)."""
        if self._q is None or not np.array_equal(self._q_theta, self.theta):
            self._q = self.model.process_noise_cov(self.theta)
            self._q_theta = self.theta.copy()
        return self._q

    def predict(self, u: np.ndarray) -> None:
        """Propagate through the dynamics with the operator's own (intended) input u."""
        th = self.theta
        self.mean, self.cov, _ = ekf_predict(
            self.mean,
            self.cov,
            np.asarray(u, dtype=float),
            lambda x, v: self.model.step(x, v, th),
            lambda x, v: self.model.state_jacobian(x, v, th),
            self.process_noise(),
        )
        self.mean_prior, self.cov_prior = self.mean, self.cov  # arrays are replaced, never mutated

    def update(self, y: np.ndarray) -> UpdateResult:
        """Fuse an observation y (ny,), with R evaluated at the prior mean."""
        y = np.asarray(y, dtype=float)
        if y.shape != (self.observation.ny,):
            raise ParameterError(f"observation must have {self.observation.ny} entries, got {y.shape}")
        if not np.all(np.isfinite(y)):
            bad = [self.observation.row_names()[i] for i in np.nonzero(~np.isfinite(y))[0]]
            raise ParameterError(f"observation has non-finite entries: {bad}")
        th, phi = self.theta, self.phi
        r = self.observation.noise_cov(self.mean, th, phi)
        res = ekf_update(
            self.mean,
            self.cov,
            y,
            lambda x: self.observation.observe(x, th),
            lambda x: self.observation.jacobian(x, th),
            r,
        )
        self.mean, self.cov = res.mean, res.cov
        self.mean_post, self.cov_post = res.mean, res.cov
        self.last_update = res
        return res

    def variance_of(self, block: str) -> np.ndarray:
        """Marginal variances of a named state block, e.g. ``"robot_position"``."""
        sl = self.model.layout[block]
        return np.diag(self.cov)[sl].copy()

    def snapshot(self) -> dict[str, Any]:
        """Current belief as plain arrays (for logs)."""
        return {"mean": self.mean.copy(), "cov": self.cov.copy()}
