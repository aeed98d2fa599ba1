"""Compiled Monte-Carlo counting for the logged propensities (thesis 4.3.3, 4.3.5).

Both bandits estimate P(a | x) by re-sampling M posterior values per action and counting the
arg-max (lints.LinearTS.propensities; info.ThompsonInfoChooser.choose). As numpy that is
five to eight passes over an (M, K) array (M = 1000) plus a slow row-wise argmax for small K;
the kernels below make one pass with the same float operations in the same order — q = mean +
scale * z, score = priority * q - cost_term, masked entries -inf, first maximum of a row, NaN
counting as the maximum like numpy's argmax — so the counts are exactly numpy's (tested in
tests/bandit/test_bandit_kernels.py). The normals z are still drawn by the caller's numpy
Generator, so the random stream is unchanged. Without numba the numpy formulas run instead.
"""

from __future__ import annotations

import numpy as np

from teleonudge.models.jit import COMPILED, njit, pairwise_sum
from teleonudge.models.jit import numba as _numba

__all__ = ["COMPILED", "argmax_counts", "issue_counts", "mean_std", "load_kernels"]

_KERNELS_LOADED = False


def _argmax_counts_numpy(mean: np.ndarray, scale: np.ndarray, z: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    q = mean + scale * z
    q[:, ~allowed] = -np.inf
    return np.bincount(np.argmax(q, axis=1), minlength=mean.shape[0]).astype(float)


def _issue_counts_numpy(mean, scale, z, allowed, priority, cost_term, threshold):
    Q = mean + scale * z
    S = np.where(allowed, priority * Q - cost_term, -np.inf)
    best = np.argmax(S, axis=1)
    issued = S[np.arange(z.shape[0]), best] > threshold
    counts = np.bincount(best[issued], minlength=mean.shape[0]).astype(float)
    return counts, float(z.shape[0] - issued.sum())


if _numba is not None:  # pragma: no cover - compiled

    @njit
    def _argmax_counts_kernel(mean, scale, z, allowed, counts):
        m, k = z.shape
        for i in range(m):
            best = 0
            bv = mean[0] + scale[0] * z[i, 0] if allowed[0] else -np.inf
            if bv != bv:
                counts[0] += 1.0
                continue
            for j in range(1, k):
                v = mean[j] + scale[j] * z[i, j] if allowed[j] else -np.inf
                if v != v:  # numpy's argmax: the first NaN
                    best = j
                    break
                if v > bv:
                    best, bv = j, v
            counts[best] += 1.0

    @njit
    def _issue_counts_kernel(mean, scale, z, allowed, priority, cost_term, threshold, counts):
        m, k = z.shape
        none = 0.0
        for i in range(m):
            best = 0
            bv = priority[0] * (mean[0] + scale[0] * z[i, 0]) - cost_term[0] if allowed[0] else -np.inf
            if bv == bv:
                for j in range(1, k):
                    v = priority[j] * (mean[j] + scale[j] * z[i, j]) - cost_term[j] if allowed[j] else -np.inf
                    if v != v:
                        best, bv = j, v
                        break
                    if v > bv:
                        best, bv = j, v
            if bv > threshold:
                counts[best] += 1.0
            else:
                none += 1.0
        return none


def _mean_std_numpy(w: np.ndarray, k: int, d: int, v: float) -> tuple[np.ndarray, np.ndarray]:
    w = w.reshape(k, d + 1)
    r = w[:, :d]
    # np.linalg.norm(r, axis=1) is sqrt(add.reduce(r * r, axis=1)) for real r
    return w[:, d].copy(), v * np.sqrt(np.add.reduce(r * r, axis=1))


if _numba is not None:  # pragma: no cover - compiled

    @njit
    def _mean_std_kernel(w, k, d, v, mean, std, tmp):
        dd = d + 1
        for a in range(k):
            base = a * dd
            for j in range(d):
                tmp[j] = w[base + j] * w[base + j]
            mean[a] = w[base + d]
            std[a] = v * np.sqrt(0.0 + pairwise_sum(tmp, 0, d))  # add.reduce starts from its identity 0


def mean_std(w: np.ndarray, k: int, d: int, v: float) -> tuple[np.ndarray, np.ndarray]:
    """From the scaled mat-vec ``w`` = [R_a x ; x^T mu_a] per action ((k * (d + 1),)), the mean
    x^T mu_a and the standard deviation v ||R_a x|| of every action's sampled value, (k,) each
    (lints.LinearTS._scales: the numpy expression's operations, sums in numpy's pairwise order)."""
    if _numba is None or d > 128:  # pragma: no cover
        return _mean_std_numpy(w, k, d, v)
    mean, std = np.empty(k), np.empty(k)
    _mean_std_kernel(w, k, d, float(v), mean, std, np.empty(d))
    return mean, std


def argmax_counts(mean: np.ndarray, scale: np.ndarray, z: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """(K,) float counts of the row-wise arg-max of ``mean + scale * z`` over the ``allowed``
    actions; mean, scale (K,), z (M, K), allowed (K,) bool."""
    if _numba is None:  # pragma: no cover
        return _argmax_counts_numpy(mean, scale, z, allowed)
    counts = np.zeros(mean.shape[0])
    _argmax_counts_kernel(mean, scale, z, allowed, counts)
    return counts


def issue_counts(mean: np.ndarray, scale: np.ndarray, z: np.ndarray, allowed: np.ndarray, priority: np.ndarray,
                 cost_term: np.ndarray, threshold: float) -> tuple[np.ndarray, float]:
    """Row-wise best score ``priority * (mean + scale * z) - cost_term`` over ``allowed``;
    returns ((K,) counts of rows whose best beats ``threshold``, number of rows that did not)."""
    if _numba is None:  # pragma: no cover
        return _issue_counts_numpy(mean, scale, z, allowed, priority, cost_term, threshold)
    counts = np.zeros(mean.shape[0])
    none = _issue_counts_kernel(mean, scale, z, allowed, priority, cost_term, float(threshold), counts)
    return counts, none


def load_kernels() -> None:
    """Load the compiled kernels now (from numba's disk cache, tens of ms; compiled on a cold
    cache) by calling each once on tiny inputs of the argument types the decisions pass —
    float64 C arrays, a bool mask, Python int sizes, a float threshold / noise scale — so the
    first decision inside a running trial does not pay for it. Once per process; nothing
    without numba."""
    global _KERNELS_LOADED
    if _KERNELS_LOADED or _numba is None:
        return
    k, d = 2, 1
    mean, scale = mean_std(np.zeros(k * (d + 1)), k, d, 0.5)
    z = np.zeros((2, k))
    allowed = np.ones(k, dtype=bool)
    argmax_counts(mean, scale, z, allowed)
    issue_counts(mean, scale, z, allowed, np.ones(k), np.zeros(k), 0.0)
    _KERNELS_LOADED = True
