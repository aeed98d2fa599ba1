"""Linear Thompson sampling (thesis 4.3.3, eqs. 4.24–4.31).

Per action a the sufficient statistics of eq. 4.27 are kept,

    A_a = lambda I + sum x x^T,    b_a = sum r x,

with posterior mean mu_a = A_a^-1 b_a and covariance v^2 A_a^-1 (eq. 4.28; ``noise_scale`` v
is the reward-noise standard deviation, v = 1 gives the thesis's Sigma_a = A_a^-1).

The factor. Each action keeps one lower-triangular matrix of size d+1: the inverse Cholesky
factor R~_a = L~_a^-1 of the augmented matrix

    A~_a = [[A_a, b_a], [b_a^T, c_a]] = L~_a L~_a^T,   L~_a = [[L_a, 0], [l_a^T, ell_a]],

where L_a is the Cholesky factor of A_a, l_a = L_a^-1 b_a and ell_a^2 = c_a - |l_a|^2 > 0
(c_a starts at lambda and accumulates r^2; it never enters the posterior). Its blocks are

    R~_a = [[R_a, 0], [-mu_a^T / ell_a, 1 / ell_a]],   R_a = L_a^-1,   mu_a = R_a^T l_a = A_a^-1 b_a,

so A_a^-1 = R_a^T R_a (the covariance factor) and the posterior mean is read off the last row.
A Thompson draw theta_a = mu_a + v R_a^T z_a, z_a ~ N(0, I), has exactly the posterior
N(mu_a, v^2 A_a^-1) (eq. 4.29); its value x^T theta_a = x^T mu_a + v (R_a x)^T z_a (eq. 4.30)
comes from one batched mat-vec R~ [x; 0] for all actions at once.

An observation (x, r) is one rank-one update A~ <- A~ + y y^T with y = [x; r] — it updates
A_a, b_a and c_a of eq. 4.27 together — done on the factor in O(d^2) without re-factorising
or any SVD: with p = R~ y, A~ + y y^T = L~ (I + p p^T) L~^T, and I + p p^T has the unit-lower
LDL^T factor I + tril(p beta^T, -1) with beta_j = p_j / t_j, D = diag(t_j / t_{j-1}),
t_j = 1 + sum_{i<=j} p_i^2 (the rank-one structure of Gill, Golub, Murray & Saunders 1974,
"Methods for modifying matrix factorizations"); the inverse of the unit-lower factor is
I - tril((p / t_{j-1}) p^T, -1), so

    R~_new = M R~,   M = diag(s) - tril(g p^T, -1),   s_j = sqrt(t_{j-1} / t_j),  g_j = s_j p_j / t_{j-1}.

All t_j >= 1, so nothing divides by a small number; the tests hold mean and covariance to the
closed-form ridge solution to 1e-10 and the factor to a fresh Cholesky factorisation over
10^4 updates. The standard normals z are drawn from the model's Generator in blocks (one
block of several hundred decisions at a time), which is the same distribution and the same
seeded, reproducible sequence as drawing them one decision at a time, at a fraction of the
call overhead.

Propensities. Thompson sampling's action probabilities P(a | x) have no closed form; they are
estimated by Monte-Carlo re-sampling (:meth:`LinearTS.propensities`): M further posterior
draws of the K values x^T theta_a (each N(x^T mu_a, v^2 ||R_a x||^2), independent across
actions, which is the exact marginal of the draw above), restricted to the allowed actions,
and the frequency with which each is the arg-max. The draw that made the decision is one more
sample from the same distribution and is pooled in, so the logged action's estimate is
(count + 1) / (M + 1) >= 1 / (M + 1) — never zero, which keeps inverse-propensity weights
finite. In exploit-only mode the policy is the deterministic arg-max of x^T mu_a
(propensity 1 for it, 0 for the others).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from teleonudge.models.config import ConfigError, ParameterError, require_positive, require_range

from ._kernels import argmax_counts, mean_std

__all__ = [
    "LinTSParams",
    "LinearTS",
    "PriorMismatchError",
    "ridge_statistics",
    "compare_metadata",
]


class PriorMismatchError(ConfigError):
    """Saved statistics were derived for another feature order, action set or lambda."""


@dataclasses.dataclass(frozen=True)
class LinTSParams:
    """Hyperparameters of one linear Thompson-sampling model (thesis 4.3.3)."""

    regularization: float = 1.0  # lambda in A = lambda I + sum x x^T [-] (features are dimensionless)
    noise_scale: float = 0.5  # v: posterior covariance v^2 A^-1; the reward-noise std [reward units]
    exploit_only: bool = False  # act greedily on the posterior mean (as in the thesis's user study)
    propensity_samples: int = 1000  # M Monte-Carlo re-samples for the logged propensity

    def __post_init__(self) -> None:
        require_positive("regularization", self.regularization)
        require_positive("noise_scale", self.noise_scale)
        if not isinstance(self.exploit_only, bool):
            raise ParameterError(f"exploit_only must be true or false, got {self.exploit_only!r}")
        if isinstance(self.propensity_samples, bool) or not isinstance(self.propensity_samples, int):
            raise ParameterError(f"propensity_samples must be an integer, got {self.propensity_samples!r}")
        require_range("propensity_samples", self.propensity_samples, 1, 10_000_000)


def ridge_statistics(
    contexts: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    n_actions: int,
    regularization: float,
    weight: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. 4.27/4.32 from data: ``A (K, d, d)``, ``b (K, d)``, counts ``(K,)``.

    ``weight`` scales the data's contribution (1 = the thesis's plain sums; < 1 makes a prior
    from another policy's logs count for fewer pseudo-observations)."""
    X = np.asarray(contexts, dtype=float)
    a = np.asarray(actions, dtype=int).reshape(-1)
    r = np.asarray(rewards, dtype=float).reshape(-1)
    if X.ndim != 2 or X.shape[0] != a.size or a.size != r.size:
        raise ParameterError(
            f"contexts (n, d), actions (n,), rewards (n,) must agree; got {X.shape}, {a.shape}, {r.shape}"
        )
    if not (np.isfinite(X).all() and np.isfinite(r).all()):
        raise ParameterError("contexts and rewards must be finite")
    if a.size and (a.min() < 0 or a.max() >= n_actions):
        raise ParameterError(f"action indices must lie in [0, {n_actions - 1}]")
    require_positive("regularization", regularization)
    require_range("weight", weight, 0.0, math.inf)
    d = X.shape[1]
    A = np.broadcast_to(regularization * np.eye(d), (n_actions, d, d)).copy()
    b = np.zeros((n_actions, d))
    counts = np.bincount(a, minlength=n_actions)
    for k in range(n_actions):
        sel = a == k
        if sel.any():
            Xk = X[sel]
            A[k] += weight * (Xk.T @ Xk)
            b[k] += weight * (Xk.T @ r[sel])
    return A, b, counts


class LinearTS:
    """One linear Thompson-sampling model over named actions and named features.

    Parameters
    ----------
    actions, features:
        Names; ``len(features)`` is d. Saved statistics are refused if either differs.
    params:
        :class:`LinTSParams`.
    rng:
        The explicit random generator used for every draw.
    """

    #: decisions per block of pre-drawn standard normals (module docstring)
    NORMAL_BLOCK = 256

    def __init__(
        self,
        actions: Sequence[str],
        features: Sequence[str],
        params: LinTSParams,
        rng: np.random.Generator,
    ) -> None:
        if not isinstance(rng, np.random.Generator):
            raise ParameterError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        if not isinstance(params, LinTSParams):
            raise ParameterError(f"params must be a LinTSParams, got {type(params).__name__}")
        self.actions: tuple[str, ...] = tuple(str(a) for a in actions)
        self.features: tuple[str, ...] = tuple(str(f) for f in features)
        if not self.actions:
            raise ParameterError("LinearTS needs at least one action")
        if not self.features:
            raise ParameterError("LinearTS needs at least one feature")
        for label, names in (("action", self.actions), ("feature", self.features)):
            if len(set(names)) != len(names):
                raise ParameterError(f"{label} names must be unique, got {list(names)}")
        self.params = params
        self.rng = rng
        K, d = len(self.actions), len(self.features)
        D = d + 1
        self._K, self._d, self._D = K, d, D
        self._index = {a: i for i, a in enumerate(self.actions)}
        self._v = float(params.noise_scale)
        self._exploit = bool(params.exploit_only)
        # R~ (K, D, D): inverse Cholesky factors of the augmented matrices (module docstring)
        self._Rt = np.zeros((K, D, D))
        # per-action multiplier of the mat-vec output: 1 on the R_a x rows (the pre-drawn
        # normals carry v), -ell_a on the last row, which holds -mu_a^T x / ell_a
        self._zmul = np.ones(K * D)
        self._counts = [0] * K  # a list: incrementing a Python int is cheaper than a numpy scalar
        # work buffers of the rank-one update (preallocated: the update allocates nothing big)
        self._xa = np.zeros(D)  # [x; 0] for decisions
        self._y = np.zeros(D)  # [x; r] for updates
        # Q[0] = t = [1, 1 + p_0^2, ...] (D + 1), Q[1, :D] = p: so Q[:, :D] = [t_prev; p] and
        # one division by sqrt(t_prev t) gives [s; g] (module docstring)
        self._Q = np.zeros((2, D + 1))
        self._Q[0, 0] = 1.0
        self._u = np.empty(D)
        self._sg = np.empty((2, D))
        self._R_new = np.empty((D, D))
        self._M = np.empty((D, D))
        self._neg_strict_lower = -np.tril(np.ones((D, D)), -1)
        self._ones = np.ones(D)
        self._z_rows = 0  # rows of the current block of normals (0: none drawn yet)
        self._z_next = 0
        self._z_draw: np.ndarray | None = None  # (NORMAL_BLOCK, K, d) standard normals
        self._z_row = np.ones((K, D))  # one row scaled by v, 1 on the mean rows (_normals)
        self.last_values: np.ndarray = np.zeros(K)
        self._bind_views()
        self._reset_prior()

    #: the attributes that are views into the work arrays (rebuilt, not copied: a copy or a
    #: pickle of the model would otherwise hold separate arrays that no longer move together)
    _VIEWS = ("_Rt2", "_neg_ell", "_t", "_t_prev", "_t_cur", "_p", "_tp_p", "_s", "_g", "_g_col", "_M_diag",
              "_z_row_flat", "_z_row_scaled")

    def _bind_views(self) -> None:
        K, d, D = self._K, self._d, self._D
        self._Rt2 = self._Rt.reshape(K * D, D)  # one mat-vec gives every R~_a [x; 0]
        self._neg_ell = self._zmul[d::D]  # -ell_a for every a
        self._t = self._Q[0]
        self._t_prev, self._t_cur = self._Q[0, :D], self._Q[0, 1:]
        self._p = self._Q[1, :D]
        self._tp_p = self._Q[:, :D]
        self._s, self._g = self._sg[0], self._sg[1]
        self._g_col = self._g[:, None]
        self._M_diag = self._M.reshape(-1)[:: D + 1]
        self._z_row_flat = self._z_row.reshape(K * D)
        self._z_row_scaled = self._z_row[:, :d]

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k not in self._VIEWS}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._bind_views()

    def _reset_prior(self) -> None:
        lam = self.params.regularization
        self._Rt[...] = 0.0
        idx = np.arange(self._D)
        self._Rt[:, idx, idx] = 1.0 / math.sqrt(lam)  # A~ = lambda I: mu = 0, c = lambda
        self._neg_ell[...] = -math.sqrt(lam)
        self._counts[:] = [0] * self._K

    # ----------------------------------------------------------------------------------------
    @property
    def n_actions(self) -> int:
        return self._K

    @property
    def n_features(self) -> int:
        return self._d

    def index(self, action: str | int) -> int:
        if isinstance(action, (int, np.integer)) and not isinstance(action, bool):
            if not 0 <= int(action) < self._K:
                raise ParameterError(f"action index {action} outside [0, {self._K - 1}]")
            return int(action)
        try:
            return self._index[action]
        except (KeyError, TypeError):
            raise ParameterError(f"unknown action {action!r}; actions: {list(self.actions)}") from None

    def _context(self, x: Any) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.shape != (self._d,):
            raise ParameterError(
                f"context must have shape ({self._d},) for features {list(self.features)}, got {x.shape}"
            )
        return x

    def _nonfinite_error(self, x: np.ndarray) -> ParameterError:
        bad = [self.features[i] for i in np.flatnonzero(~np.isfinite(x))]
        return ParameterError(f"context has non-finite feature(s) {bad}")

    def _mask(self, allowed: Any) -> np.ndarray:
        m = np.asarray(allowed, dtype=bool)
        if m.shape != (self._K,):
            raise ParameterError(f"allowed mask must have shape ({self._K},), got {m.shape}")
        return m

    def _normals(self) -> np.ndarray:
        """The next row of pre-drawn v * N(0, 1) values, shape (K * D,), with 1 on the
        mean rows (module docstring)."""
        j = self._z_next
        if j >= self._z_rows:
            if self._z_draw is None:  # reused: a row is consumed before the next refill
                self._z_draw = np.empty((self.NORMAL_BLOCK, self._K, self._d))
            self.rng.standard_normal(out=self._z_draw)  # the same stream as standard_normal(shape)
            self._z_rows = self.NORMAL_BLOCK
            j = 0
        self._z_next = j + 1
        # scaled when consumed (a trial uses a few rows of a block): the same products v * z;
        # the returned buffer is overwritten by the next call
        np.multiply(self._v, self._z_draw[j], out=self._z_row_scaled)
        return self._z_row_flat

    # ----------------------------------------------------------------------------------------
    # eqs. 4.29–4.31
    # ----------------------------------------------------------------------------------------
    def _products(self, x: np.ndarray) -> np.ndarray:
        """R~_a [x; 0] for every a, scaled so that row d holds x^T mu_a; shape (K * D,)."""
        xa = self._xa
        xa[: self._d] = x
        w = np.dot(self._Rt2, xa)
        w *= self._zmul
        return w

    def sample_values(self, x: Any) -> np.ndarray:
        """One Thompson draw of q_a(x) = x^T theta_a for all actions, shape (K,) (eq. 4.30);
        in exploit-only mode the posterior means x^T mu_a."""
        x = self._context(x)
        w = self._products(x)
        if self._exploit:
            return w[self._d :: self._D].copy()
        w *= self._normals()
        return np.dot(w.reshape(self._K, self._D), self._ones)

    def decide(self, x: Any, allowed: Any = None) -> int:
        """Eq. 4.31: index of the action with the highest sampled value among ``allowed``
        (a (K,) bool mask; ``None`` = all). The sampled values are kept in ``last_values``.

        A non-finite context or an all-False mask raises :class:`ParameterError`."""
        x = np.asarray(x, dtype=float)
        d = self._d
        if x.shape != (d,):
            self._context(x)  # raises with the expected shape
        xa = self._xa
        xa[:d] = x
        w = np.dot(self._Rt2, xa)
        w *= self._zmul
        if self._exploit:
            q = w[d :: self._D].copy()
        else:
            w *= self._normals()
            q = np.dot(w.reshape(self._K, self._D), self._ones)
        if allowed is not None:
            q[~self._mask(allowed)] = -math.inf
        self.last_values = q
        a = int(q.argmax())
        if not math.isfinite(q[a]):  # NaN/inf in x reach every q; -inf here = nothing allowed
            if not np.isfinite(x).all():
                raise self._nonfinite_error(x)
            raise ParameterError("allowed mask excludes every action")
        return a

    def _scales(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x^T mu_a, v ||R_a x||) for every a: the mean and std of q_a(x)."""
        return mean_std(self._products(x), self._K, self._d, self._v)  # compiled, numpy's operations

    def value_distribution(self, x: Any) -> tuple[np.ndarray, np.ndarray]:
        """Mean and standard deviation of the sampled value q_a(x) of every action, (K,) each."""
        x = self._context(x)
        if not np.isfinite(x).all():
            raise self._nonfinite_error(x)
        return self._scales(x)

    def sample_theta(self) -> np.ndarray:
        """A posterior draw of every theta_a, shape (K, d) (eq. 4.29)."""
        z = self.rng.standard_normal((self._K, self._d))
        R = self._Rt[:, : self._d, : self._d]
        return self.mean() + self._v * np.einsum("kji,kj->ki", R, z)

    def propensities(
        self,
        x: Any,
        allowed: Any = None,
        chosen: int | None = None,
        n_samples: int | None = None,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """Monte-Carlo estimate of P(a | x) under this policy, shape (K,) (module docstring).

        ``chosen`` (the action the decision actually took) is pooled in as one more sample."""
        x = self._context(x)
        if not np.isfinite(x).all():
            raise self._nonfinite_error(x)
        K = self._K
        m = np.ones(K, dtype=bool) if allowed is None else self._mask(allowed)
        if not m.any():
            raise ParameterError("allowed mask excludes every action")
        return self._propensities(x, m, chosen, n_samples, rng)

    def _propensities(self, x: np.ndarray, m: np.ndarray, chosen: int | None, n_samples: int | None = None,
                      rng: np.random.Generator | None = None) -> np.ndarray:
        """:meth:`propensities` for a checked context (finite, shape (d,)) and mask (bool (K,),
        not all False) — e.g. right after :meth:`decide` succeeded on them."""
        K = self._K
        mean, scale = self._scales(x)
        if self._exploit:
            p = np.zeros(K)
            p[int(np.argmax(np.where(m, mean, -np.inf)))] = 1.0
            return p
        M = int(n_samples or self.params.propensity_samples)
        g = rng if rng is not None else self.rng
        counts = argmax_counts(mean, scale, g.standard_normal((M, K)), m)  # arg-max of mean + scale z over m
        total = float(M)
        if chosen is not None:
            counts[chosen if type(chosen) is int and 0 <= chosen < K else self.index(chosen)] += 1.0
            total += 1.0
        return counts / total

    # ----------------------------------------------------------------------------------------
    # eq. 4.27 update
    # ----------------------------------------------------------------------------------------
    def update(self, action: int | str, x: Any, reward: float) -> None:
        """Add one observation (x, r) to ``action``: A += x x^T, b += r x — as a rank-one
        update of the factor R~ (module docstring). Non-finite input raises before any state
        changes."""
        a = action if type(action) is int and 0 <= action < self._K else self.index(action)
        x = np.asarray(x, dtype=float)
        d = self._d
        if x.shape != (d,):
            self._context(x)  # raises with the expected shape
        r = float(reward)
        if not math.isfinite(r):
            raise ParameterError(f"reward must be finite, got {reward!r}")
        y = self._y
        y[:d] = x
        y[d] = r
        R = self._Rt[a]
        p = self._p
        np.dot(R, y, out=p)
        t, t_prev, t_cur = self._t, self._t_prev, self._t_cur
        np.multiply(p, p, out=t_cur)
        np.add.accumulate(t, out=t)
        if not math.isfinite(t[-1]):  # 1 + |p|^2: NaN/inf anywhere in x shows up here
            raise self._nonfinite_error(x)
        u = self._u
        np.multiply(t_prev, t_cur, out=u)
        np.sqrt(u, out=u)
        np.divide(self._tp_p, u, out=self._sg)  # s_j = sqrt(t_{j-1} / t_j), g_j = s_j p_j / t_{j-1}
        s = self._s
        M = self._M
        np.multiply(self._g_col, p, out=M)
        np.multiply(M, self._neg_strict_lower, out=M)
        self._M_diag[...] = s  # M = diag(s) - tril(g p^T, -1)
        np.dot(M, R, out=self._R_new)  # (np.dot into a separate buffer beats an aliased matmul)
        R[...] = self._R_new
        self._neg_ell[a] = -1.0 / R[d, d]
        self._counts[a] += 1

    def update_batch(self, actions: Any, contexts: Any, rewards: Any) -> None:
        """Rank-one updates for each row, in order."""
        X = np.asarray(contexts, dtype=float)
        for a, x, r in zip(np.asarray(actions).reshape(-1).tolist(), X, np.asarray(rewards, float).reshape(-1)):
            self.update(a, x, r)

    # ----------------------------------------------------------------------------------------
    # posterior accessors
    # ----------------------------------------------------------------------------------------
    def mean(self, action: int | str | None = None) -> np.ndarray:
        """Posterior mean mu_a = A_a^-1 b_a, (d,) — or all, (K, d)."""
        d = self._d
        last = self._Rt[:, d, :d]
        mu = last * (self._neg_ell[:, None])  # -ell_a * (-mu_a / ell_a)
        return mu if action is None else mu[self.index(action)].copy()

    def covariance(self, action: int | str) -> np.ndarray:
        """Posterior covariance v^2 A_a^-1 = v^2 R_a^T R_a, (d, d)."""
        R = self.inverse_factor(action)
        return self._v**2 * (R.T @ R)

    def inverse_factor(self, action: int | str) -> np.ndarray:
        """The maintained R_a = L_a^-1 (lower triangular, positive diagonal), a copy."""
        d = self._d
        return self._Rt[self.index(action), :d, :d].copy()

    def augmented_inverse_factor(self, action: int | str) -> np.ndarray:
        """The maintained R~_a of the module docstring, (d+1, d+1), a copy."""
        return self._Rt[self.index(action)].copy()

    def cholesky_factor(self, action: int | str) -> np.ndarray:
        """L_a = R_a^-1, the lower Cholesky factor of A_a (diagnostics; O(d^3))."""
        return _lower_inverse(self.inverse_factor(action))

    def statistics(self) -> tuple[np.ndarray, np.ndarray]:
        """(A (K, d, d), b (K, d)) of eq. 4.27, recovered from the factors (O(K d^3))."""
        d = self._d
        A = np.empty((self._K, d, d))
        b = np.empty((self._K, d))
        for k in range(self._K):
            Lt = _lower_inverse(self._Rt[k])
            At = Lt @ Lt.T
            A[k] = 0.5 * (At[:d, :d] + At[:d, :d].T)
            b[k] = At[:d, d]
        return A, b

    @property
    def counts(self) -> np.ndarray:
        """Observations per action since the statistics were last set, (K,)."""
        return np.array(self._counts, dtype=np.int64)

    # ----------------------------------------------------------------------------------------
    # statistics in and out
    # ----------------------------------------------------------------------------------------
    def set_statistics(self, A: Any, b: Any, counts: Any | None = None) -> None:
        """Replace the statistics (e.g. a prior, eq. 4.32); factorises each A_a once, here."""
        A = np.array(A, dtype=float)
        b = np.array(b, dtype=float)
        K, d, D = self._K, self._d, self._D
        if A.shape != (K, d, d) or b.shape != (K, d):
            raise PriorMismatchError(
                f"statistics must have shapes A {(K, d, d)} and b {(K, d)}; got {A.shape}, {b.shape}"
            )
        if not (np.isfinite(A).all() and np.isfinite(b).all()):
            raise ParameterError("statistics A and b must be finite")
        if not np.allclose(A, np.swapaxes(A, 1, 2), rtol=1e-10, atol=1e-12):
            raise ParameterError("statistics A must be symmetric")
        try:
            L = np.linalg.cholesky(A)
        except np.linalg.LinAlgError as exc:
            raise ParameterError("statistics A must be positive definite") from exc
        # L~ = [[L, 0], [l^T, ell]] with l = L^-1 b and ell = sqrt(lambda): the corner c only
        # sets ell and never enters the posterior (module docstring)
        ell = math.sqrt(self.params.regularization)
        Rt = np.zeros((K, D, D))
        for k in range(K):
            Lt = np.zeros((D, D))
            Lt[:d, :d] = L[k]
            Lt[d, :d] = np.linalg.solve(L[k], b[k])
            Lt[d, d] = ell
            Rt[k] = _lower_inverse(Lt)
        self._Rt[...] = Rt
        self._neg_ell[...] = -1.0 / Rt[:, d, d]
        if counts is None:
            self._counts[:] = [0] * K
        else:
            c = np.asarray(counts, dtype=np.int64)
            if c.shape != (K,):
                raise PriorMismatchError(f"counts must have shape ({K},), got {c.shape}")
            self._counts[:] = [int(v) for v in c]

    def metadata(self) -> dict[str, Any]:
        return {
            "actions": list(self.actions),
            "features": list(self.features),
            "regularization": self.params.regularization,
        }

    def check_compatible(self, meta: Mapping[str, Any], where: str = "statistics") -> None:
        """Raise :class:`PriorMismatchError` naming every difference to ``meta``."""
        problems = compare_metadata(meta, self.metadata())
        if problems:
            raise PriorMismatchError(f"{where} do not fit this model: " + "; ".join(problems))

    def save(self, path: str | Path) -> None:
        """Write A, b, counts and the metadata (actions, features, lambda) to ``path`` (.npz)."""
        A, b = self.statistics()
        np.savez(Path(path), A=A, b=b, counts=self.counts, meta=np.array(json.dumps(self.metadata())))

    def load(self, path: str | Path) -> None:
        """Load statistics saved by :meth:`save`; refuses other features/actions/lambda."""
        with np.load(Path(path), allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            self.check_compatible(meta, where=f"statistics in {str(path)!r}")
            self.set_statistics(z["A"], z["b"], z["counts"])


def _lower_inverse(L: np.ndarray) -> np.ndarray:
    """Inverse of a lower-triangular matrix, kept exactly lower triangular (one-off use:
    loading statistics and diagnostics, never per decision)."""
    return np.tril(np.linalg.solve(L, np.eye(L.shape[0])))


def compare_metadata(saved: Mapping[str, Any], configured: Mapping[str, Any]) -> list[str]:
    """Human-readable differences between saved and configured model metadata (features,
    actions, regularization); empty when they fit."""
    problems = []
    for key in ("features", "actions"):
        theirs = list(saved.get(key, []))
        mine = list(configured.get(key, []))
        if theirs != mine:
            if len(theirs) != len(mine):
                problems.append(
                    f"{key}: dimension {len(theirs)} saved vs {len(mine)} configured "
                    f"(saved {theirs}, configured {mine})"
                )
            else:
                diff = [f"#{i} saved {s!r} vs configured {c!r}" for i, (s, c) in enumerate(zip(theirs, mine)) if s != c]
                problems.append(f"{key} order differs at " + ", ".join(diff))
    lam_s, lam_c = saved.get("regularization"), configured.get("regularization")
    if lam_s is None or lam_c is None or not math.isclose(float(lam_s), float(lam_c), rel_tol=1e-12):
        problems.append(f"regularization: saved {lam_s} vs configured {lam_c}")
    return problems
