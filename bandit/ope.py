"""Off-policy evaluation: the value of a new policy from logged (x, a, r, propensity).

With n logged rows (x_i, a_i, r_i, p_i = pi_0(a_i | x_i)) and the target policy's action
probabilities pi(a | x_i), importance weights w_i = pi(a_i | x_i) / p_i give

* IPS:    V = 1/n sum_i w_i r_i                                       (unbiased)
* SNIPS:  V = sum_i w_i r_i / sum_i w_i                               (self-normalised; consistent)
* DR:     V = 1/n sum_i [ sum_a pi(a|x_i) q(x_i, a) + w_i (r_i - q(x_i, a_i)) ]

with q a per-action ridge reward model fitted by cross-fitting (each row's q comes from a
model fitted on the other folds, so its errors are independent of that row's reward and DR
stays unbiased whenever the propensities are right). Confidence intervals are percentile
bootstrap intervals over rows (``n_bootstrap`` resamples; the DR reward model is held fixed).

Overlap. The estimators need pi_0(a | x) > 0 wherever pi(a | x) > 0. It is checked on every
row: with the full logging distribution (``logging_probabilities``) exactly; otherwise a row
whose logged propensity is 1 (a deterministic choice) supports only its own action, so target
mass on any other action there is a violation. Violations raise :class:`NoOverlapError`
naming how many rows and how much target mass lie outside the logging support.

Propensities of Thompson-sampling logs are Monte-Carlo estimates (``LinearTS.propensities``);
:func:`policy_probabilities` computes the target probabilities of a LinearTS policy the same
way.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from teleonudge.models.config import ParameterError

from .config import OPEParams
from .lints import LinearTS, ridge_statistics
from .records import BanditRecord

__all__ = ["NoOverlapError", "Estimate", "LoggedData", "evaluate", "ips", "snips", "doubly_robust",
           "policy_probabilities", "logged_from_records"]


class NoOverlapError(ParameterError):
    """The target policy takes actions the logging policy could not have taken."""


@dataclasses.dataclass(frozen=True)
class Estimate:
    """A policy-value estimate with its bootstrap confidence interval."""

    value: float
    lower: float
    upper: float
    confidence: float
    n: int
    effective_sample_size: float

    def contains(self, v: float) -> bool:
        return self.lower <= v <= self.upper


@dataclasses.dataclass(frozen=True)
class LoggedData:
    """Logged bandit feedback: contexts (n, d), actions (n,), rewards (n,), propensities (n,),
    optionally the full logging distributions (n, K)."""

    contexts: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    propensities: np.ndarray
    n_actions: int
    logging_probabilities: np.ndarray | None = None

    def __post_init__(self) -> None:
        X = np.asarray(self.contexts, float)
        a = np.asarray(self.actions).astype(int).reshape(-1)
        r = np.asarray(self.rewards, float).reshape(-1)
        p = np.asarray(self.propensities, float).reshape(-1)
        n = a.size
        if n == 0:
            raise ParameterError("logged data is empty")
        if X.ndim != 2 or X.shape[0] != n or r.size != n or p.size != n:
            raise ParameterError(f"contexts (n, d), actions, rewards, propensities must agree; got {X.shape}, {a.shape}, {r.shape}, {p.shape}")
        if a.min() < 0 or a.max() >= self.n_actions:
            raise ParameterError(f"actions must lie in [0, {self.n_actions - 1}]")
        if not (np.isfinite(X).all() and np.isfinite(r).all() and np.isfinite(p).all()):
            raise ParameterError("logged contexts, rewards and propensities must be finite")
        if (p <= 0).any() or (p > 1 + 1e-12).any():
            bad = int(np.flatnonzero((p <= 0) | (p > 1 + 1e-12))[0])
            raise ParameterError(f"logged propensities must lie in (0, 1]; row {bad} has {p[bad]}")
        object.__setattr__(self, "contexts", X)
        object.__setattr__(self, "actions", a)
        object.__setattr__(self, "rewards", r)
        object.__setattr__(self, "propensities", np.minimum(p, 1.0))
        if self.logging_probabilities is not None:
            L = np.asarray(self.logging_probabilities, float)
            if L.shape != (n, self.n_actions):
                raise ParameterError(f"logging_probabilities must have shape {(n, self.n_actions)}, got {L.shape}")
            object.__setattr__(self, "logging_probabilities", L)

    @property
    def n(self) -> int:
        return int(self.actions.size)


def logged_from_records(records: Iterable[BanditRecord]) -> LoggedData:
    """LoggedData from records of one channel and phase (one action set, one feature order)."""
    recs = list(records)
    if not recs:
        raise ParameterError("no records")
    layouts = {(r.channel, r.phase, r.features, r.actions) for r in recs}
    if len(layouts) != 1:
        raise ParameterError(f"records mix {len(layouts)} channel/phase/feature/action layouts; evaluate one at a time")
    full = all(r.propensities is not None for r in recs)
    return LoggedData(
        contexts=np.array([r.x for r in recs]),
        actions=np.array([r.action_index for r in recs]),
        rewards=np.array([r.reward for r in recs]),
        propensities=np.array([r.propensity for r in recs]),
        n_actions=len(recs[0].actions),
        logging_probabilities=np.array([r.propensities for r in recs]) if full else None,
    )


def check_overlap(data: LoggedData, target: np.ndarray, tolerance: float) -> None:
    """Raise :class:`NoOverlapError` if ``target`` (n, K) puts mass where logging could not act."""
    n, K = target.shape
    if data.logging_probabilities is not None:
        outside = np.where(data.logging_probabilities <= 0.0, target, 0.0).sum(axis=1)
        how = "zero logging probability"
    else:
        own = np.zeros_like(target)
        own[np.arange(n), data.actions] = 1.0
        deterministic = data.propensities >= 1.0 - 1e-12
        outside = np.where(deterministic[:, None] & (own == 0), target, 0.0).sum(axis=1)
        how = "a deterministic logged choice (propensity 1)"
    bad = outside > tolerance
    if bad.any():
        raise NoOverlapError(
            f"no overlap: at {int(bad.sum())} of {n} logged rows the target policy puts mass "
            f"(total {float(outside.sum()):.3g}, at most {float(outside.max()):.3g} per row) on actions with {how}; "
            "importance weights are undefined there. Log with a stochastic policy (e.g. heuristic.exploration > 0)."
        )


def _target(data: LoggedData, target_probabilities: Any) -> np.ndarray:
    T = np.asarray(target_probabilities, float)
    if T.shape != (data.n, data.n_actions):
        raise ParameterError(f"target_probabilities must have shape {(data.n, data.n_actions)}, got {T.shape}")
    if not np.isfinite(T).all() or (T < -1e-12).any():
        raise ParameterError("target_probabilities must be finite and non-negative")
    s = T.sum(axis=1)
    if not np.allclose(s, 1.0, atol=1e-6):
        i = int(np.argmax(np.abs(s - 1.0)))
        raise ParameterError(f"target_probabilities rows must sum to 1; row {i} sums to {s[i]}")
    return np.clip(T, 0.0, None)


def _interval(values: np.ndarray, rng: np.random.Generator, params: OPEParams, stat) -> tuple[float, float]:
    n = values.shape[0]
    idx = rng.integers(0, n, size=(params.n_bootstrap, n))
    boots = stat(idx)
    alpha = 1.0 - params.confidence
    lo, hi = np.quantile(boots, [alpha / 2, 1 - alpha / 2])
    return float(lo), float(hi)


def _weights(data: LoggedData, T: np.ndarray) -> np.ndarray:
    return T[np.arange(data.n), data.actions] / data.propensities


def _ess(w: np.ndarray) -> float:
    s2 = float((w**2).sum())
    return float(w.sum() ** 2 / s2) if s2 > 0 else 0.0


def ips(data: LoggedData, target_probabilities: Any, params: OPEParams, rng: np.random.Generator) -> Estimate:
    T = _target(data, target_probabilities)
    check_overlap(data, T, params.support_tolerance)
    w = _weights(data, T)
    wr = w * data.rewards
    lo, hi = _interval(wr, rng, params, lambda idx: wr[idx].mean(axis=1))
    return Estimate(float(wr.mean()), lo, hi, params.confidence, data.n, _ess(w))


def snips(data: LoggedData, target_probabilities: Any, params: OPEParams, rng: np.random.Generator) -> Estimate:
    T = _target(data, target_probabilities)
    check_overlap(data, T, params.support_tolerance)
    w = _weights(data, T)
    if w.sum() <= 0:
        raise NoOverlapError("no overlap: every importance weight is zero (the target never takes a logged action)")
    wr = w * data.rewards

    def stat(idx):
        sw = w[idx].sum(axis=1)
        return np.where(sw > 0, wr[idx].sum(axis=1) / np.where(sw > 0, sw, 1.0), 0.0)

    lo, hi = _interval(wr, rng, params, stat)
    return Estimate(float(wr.sum() / w.sum()), lo, hi, params.confidence, data.n, _ess(w))


def reward_model(data: LoggedData, params: OPEParams, rng: np.random.Generator) -> np.ndarray:
    """Cross-fitted per-action ridge predictions q(x_i, a) for every row and action, (n, K)."""
    n, K = data.n, data.n_actions
    folds = rng.permutation(n) % params.folds
    Q = np.zeros((n, K))
    for f in range(params.folds):
        train, test = folds != f, folds == f
        if not test.any():
            continue
        A, b, _ = ridge_statistics(data.contexts[train], data.actions[train], data.rewards[train], K,
                                   params.regularization)
        theta = np.linalg.solve(A, b[:, :, None])[:, :, 0]  # (K, d)
        Q[test] = data.contexts[test] @ theta.T
    return Q


def doubly_robust(data: LoggedData, target_probabilities: Any, params: OPEParams, rng: np.random.Generator,
                  q: np.ndarray | None = None) -> Estimate:
    T = _target(data, target_probabilities)
    check_overlap(data, T, params.support_tolerance)
    Q = reward_model(data, params, rng) if q is None else np.asarray(q, float)
    w = _weights(data, T)
    rows = np.arange(data.n)
    terms = (T * Q).sum(axis=1) + w * (data.rewards - Q[rows, data.actions])
    lo, hi = _interval(terms, rng, params, lambda idx: terms[idx].mean(axis=1))
    return Estimate(float(terms.mean()), lo, hi, params.confidence, data.n, _ess(w))


def evaluate(data: LoggedData, target_probabilities: Any, params: OPEParams, rng: np.random.Generator) -> dict[str, Estimate]:
    """IPS, SNIPS and DR estimates of the target policy's value, with bootstrap intervals."""
    if not isinstance(rng, np.random.Generator):
        raise ParameterError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    return {
        "ips": ips(data, target_probabilities, params, rng),
        "snips": snips(data, target_probabilities, params, rng),
        "dr": doubly_robust(data, target_probabilities, params, rng),
    }


def policy_probabilities(model: LinearTS, contexts: Any, allowed: Sequence[Sequence[bool]] | None = None,
                         n_samples: int | None = None, rng: np.random.Generator | None = None) -> np.ndarray:
    """Action probabilities (n, K) of a LinearTS policy on ``contexts`` (Monte-Carlo for
    Thompson sampling; one-hot for exploit-only)."""
    X = np.asarray(contexts, float)
    out = np.empty((X.shape[0], model.n_actions))
    for i, x in enumerate(X):
        out[i] = model.propensities(x, None if allowed is None else allowed[i], n_samples=n_samples, rng=rng)
    return out


def summary(estimates: Mapping[str, Estimate]) -> dict[str, dict[str, float]]:
    return {k: dataclasses.asdict(v) for k, v in estimates.items()}
