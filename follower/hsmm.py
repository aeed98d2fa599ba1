"""Phase inference with an explicit-duration hidden semi-Markov model (thesis 4.1.2, refs [40, 46]).

The operator's task phase p_t (approach, align, insert, ...) is a semi-Markov chain: a phase is
entered, dwells for a duration D ~ p_k(d), then jumps to a *different* phase j with probability
A[k, j] (no self-transitions: the durations carry the dwell). Each step emits a task/contact
feature vector y_t ~ N(mu_k, Sigma_k) (full or diagonal covariance).

Representation (used by the filter, the smoother and EM alike): the hidden state is the pair
(phase k, elapsed steps tau in 1..d_max) and the duration enters through its *hazard*
h_k(tau) = P(D = tau | D >= tau)::

    (k, tau) -> (j, 1)           with probability h_k(tau) A[k, j]       (segment ends)
    (k, tau) -> (k, tau + 1)     with probability 1 - h_k(tau)          (tau < d_max)
    (k, d_max) -> (k, d_max)     with probability 1 - h_k(d_max)

Truncated families (nonparametric, Poisson, negative binomial, discretised Gaussian) are
renormalised on 1..d_max, so h_k(d_max) = 1 and the last line has weight 0: durations never
exceed d_max (maximum-duration truncation). The geometric family has a constant hazard q, and
the saturating counter makes it exact for every d_max (even d_max = 1): with geometric
durations the model *is* the HMM with transition matrix diag(1 - q) + diag(q) A.

Cost of one online filter step (:class:`HSMMFilter.update`): O(K^2 + K d_max) for the duration
and transition bookkeeping plus O(K d^2) (full) or O(K d) (diagonal) for the emission
densities, for K phases and d features; memory O(K d_max). Forward-backward (:func:`smooth`,
EM) is that cost times T with O(T K d_max) memory.

Numerics: emissions are evaluated in log space; the forward recursion is scaled (each step is
normalised, after shifting the log emissions by their maximum over phases with predicted mass),
the log-likelihood is the sum of the logs of the scale factors, and the backward pass reuses
the same scale factors, so no quantity under- or overflows for any sequence length.

Training:

* :func:`fit_supervised` — closed-form maximum likelihood from labelled segments (initial
  distribution, transitions, Gaussian means/covariances, nonparametric and geometric
  durations); parametric duration families (Poisson, negative binomial, discretised Gaussian)
  are fitted by numerical maximisation of their exact truncated likelihood. The last segment of
  every demonstration is right-censored (the recording stopped during it), which the duration
  likelihood accounts for.
* :func:`fit_em` — unsupervised EM (Baum-Welch on the (phase, elapsed) chain): expected segment
  ends and survivals per (phase, age) are the sufficient statistics of the durations, so
  censoring at the end of a sequence is handled exactly. The parametric M-step is a generalised
  EM step (a numerical maximisation started at the current parameters, kept only if it does not
  decrease the expected log-likelihood), so the log-likelihood never decreases.
* :func:`initial_model` — a k-means++ start for EM from unlabelled features.

All durations and d_max are in *filter steps* at whatever rate the caller updates the filter.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, NamedTuple

import numpy as np
from scipy import optimize, special

from teleonudge.models.config import (
    ConfigError,
    ParameterError,
    build,
    load_toml,
    require_choice,
    require_finite,
    require_nonnegative,
    require_positive,
    require_range,
)

__all__ = [
    "COVARIANCE_TYPES",
    "DURATION_FAMILIES",
    "DurationModel",
    "NonparametricDuration",
    "GeometricDuration",
    "PoissonDuration",
    "NegativeBinomialDuration",
    "GaussianDuration",
    "duration_from_mapping",
    "HSMM",
    "Demonstration",
    "PhaseEstimate",
    "HSMMFilter",
    "HSMMSpec",
    "HSMMTrainingConfig",
    "EMResult",
    "predict_joint",
    "correct_joint",
    "forward",
    "smooth",
    "fit_supervised",
    "fit_em",
    "initial_model",
    "load_hsmm_config",
]

COVARIANCE_TYPES: tuple[str, ...] = ("full", "diagonal")
_LOG_2PI = math.log(2.0 * math.pi)


# ============================================================================================
# duration distributions
# ============================================================================================


def _hazard_from_log_pmf(log_pmf: np.ndarray) -> np.ndarray:
    """Hazard h(d) = p(d) / P(D >= d) of a pmf on 1..d_max given in log space; h(d_max) = 1."""
    log_surv = np.logaddexp.accumulate(log_pmf[::-1])[::-1]  # log P(D >= d)
    with np.errstate(invalid="ignore"):
        h = np.exp(log_pmf - log_surv)
    h[~np.isfinite(log_surv)] = 1.0  # no mass at or beyond d: the segment must already end
    h = np.clip(h, 0.0, 1.0)
    h[-1] = 1.0
    return h


def _pmf_from_hazard(h: np.ndarray) -> np.ndarray:
    """P(D = d) for d = 1..len(h) from hazards (mass beyond len(h) is what remains)."""
    survive = np.concatenate(([1.0], np.cumprod(1.0 - h[:-1])))
    return h * survive


def _duration_loglik_from_hazard(h: np.ndarray, ends: np.ndarray, survivals: np.ndarray) -> float:
    """Sum_d ends(d) log h(d) + survivals(d) log(1 - h(d)), with 0 log 0 = 0."""
    with np.errstate(divide="ignore"):
        a = np.where(ends > 0, ends * np.log(np.where(ends > 0, h, 1.0)), 0.0)
        b = np.where(survivals > 0, survivals * np.log(np.where(survivals > 0, 1.0 - h, 1.0)), 0.0)
    return float(a.sum() + b.sum())


class DurationModel:
    """Base of the per-phase duration distributions (durations in filter steps, d >= 1).

    Subclasses are frozen dataclasses; ``family`` names them in configs and saved models.
    ``exact_tail`` is True when the distribution's hazard at ``d_max`` describes every age
    >= d_max (geometric), False when the pmf is truncated to 1..d_max and renormalised.
    """

    family: ClassVar[str] = ""
    exact_tail: ClassVar[bool] = False

    # -- to be provided by subclasses ----------------------------------------------------------
    def log_pmf(self, d_max: int) -> np.ndarray:  # pragma: no cover - abstract
        """log P(D = d), d = 1..d_max, *before* truncation (unnormalised on 1..d_max)."""
        raise NotImplementedError

    def params(self) -> dict[str, Any]:  # pragma: no cover - abstract
        raise NotImplementedError

    @classmethod
    def fit(
        cls,
        ends: np.ndarray,
        survivals: np.ndarray,
        d_max: int,
        pseudocount: float = 0.0,
        start: DurationModel | None = None,
    ) -> DurationModel:  # pragma: no cover - abstract
        """Maximise sum_d ends(d) log h(d) + survivals(d) log(1 - h(d)) over the family.

        ``ends[d-1]``: (expected) number of segments that ended at age d; ``survivals[d-1]``:
        number of steps at age d followed by age d+1 (or d_max -> d_max). Censored segments
        contribute survivals only, which makes this the exact censored likelihood.
        """
        raise NotImplementedError

    @classmethod
    def from_moments(cls, mean: float, std: float, d_max: int) -> DurationModel:  # pragma: no cover
        """A member of the family with (approximately) the given mean and std [steps]."""
        raise NotImplementedError

    # -- shared --------------------------------------------------------------------------------
    def hazard(self, d_max: int) -> np.ndarray:
        """(d_max,) hazards h(d) = P(D = d | D >= d), d = 1..d_max (truncated families: the
        pmf renormalised on 1..d_max, so h(d_max) = 1; exact-tail families override this)."""
        return _hazard_from_log_pmf(self.log_pmf(d_max))

    def pmf(self, d_max: int) -> np.ndarray:
        """(d_max,) P(D = d) under the model used with this d_max (truncated and renormalised,
        or for an exact tail the untruncated probabilities, which then sum to < 1)."""
        return _pmf_from_hazard(self.hazard(d_max))

    def mass_beyond(self, d_max: int) -> float:
        """P(D > d_max) of the untruncated family: what truncation at d_max removes (and
        renormalises away) — choose d_max so this is small. Computed as 1 - sum, so accurate
        to ~1e-15 absolute. For the geometric family the tail is kept exactly; the value is
        still reported."""
        lp = self.log_pmf(d_max)
        return float(max(0.0, -math.expm1(np.logaddexp.reduce(lp))))

    def mean(self, d_max: int) -> float:
        """Mean duration [steps] under the model used with this d_max."""
        p = self.pmf(d_max)
        d = np.arange(1, d_max + 1)
        return float(p @ d)

    def std(self, d_max: int) -> float:
        """Standard deviation of the duration [steps] under the model used with this d_max."""
        p = self.pmf(d_max)
        d = np.arange(1, d_max + 1)
        m = p @ d
        return float(math.sqrt(max(p @ (d - m) ** 2, 0.0)))

    def sample(self, rng: np.random.Generator, d_max: int) -> int:
        """One duration [steps] drawn from the model used with this d_max."""
        cdf = np.cumsum(self.pmf(d_max))
        cdf /= cdf[-1]
        return int(np.searchsorted(cdf, rng.random(), side="right")) + 1

    def to_mapping(self) -> dict[str, Any]:
        """``{"family": ..., <params>}`` — the inverse of :func:`duration_from_mapping`."""
        return {"family": self.family, **self.params()}

    def expected_loglik(self, ends: np.ndarray, survivals: np.ndarray, d_max: int) -> float:
        """The objective that :meth:`fit` maximises, at this member's parameters."""
        return _duration_loglik_from_hazard(self.hazard(d_max), ends, survivals)


def _ages_check(ends: np.ndarray, survivals: np.ndarray, d_max: int) -> tuple[np.ndarray, np.ndarray]:
    ends = np.asarray(ends, dtype=float)
    survivals = np.asarray(survivals, dtype=float)
    if ends.shape != (d_max,) or survivals.shape != (d_max,):
        raise ParameterError(
            f"duration statistics must have shape ({d_max},), got ends {ends.shape}, "
            f"survivals {survivals.shape}"
        )
    if (ends < -1e-9).any() or (survivals < -1e-9).any():
        raise ParameterError("duration statistics (ends, survivals) must be non-negative")
    return np.maximum(ends, 0.0), np.maximum(survivals, 0.0)


@dataclasses.dataclass(frozen=True)
class NonparametricDuration(DurationModel):
    """A free pmf over 1..d_max (``pmf[d-1] = P(D = d)``), d_max = len(pmf)."""

    family: ClassVar[str] = "nonparametric"
    probabilities: tuple[float, ...] = (1.0,)

    def __post_init__(self) -> None:
        p = np.asarray(self.probabilities, dtype=float)
        if p.ndim != 1 or p.size < 1:
            raise ParameterError("duration probabilities must be a non-empty 1-D list (pmf over 1..d_max)")
        if not np.isfinite(p).all():
            raise ParameterError("duration probabilities contain NaN or inf")
        if (p < 0).any():
            bad = int(np.flatnonzero(p < 0)[0])
            raise ParameterError(
                f"duration probabilities must be non-negative; probabilities[{bad}] = {p[bad]!r} "
                f"(duration {bad + 1})"
            )
        total = float(p.sum())
        if not math.isclose(total, 1.0, rel_tol=0.0, abs_tol=1e-6):
            raise ParameterError(f"duration probabilities must sum to 1, sum to {total!r}")
        object.__setattr__(self, "probabilities", tuple(float(x) for x in p / total))

    def log_pmf(self, d_max: int) -> np.ndarray:
        p = np.asarray(self.probabilities)
        if p.size != d_max:
            raise ParameterError(
                f"nonparametric duration pmf has {p.size} entries but d_max = {d_max}; "
                f"it must have exactly d_max entries"
            )
        with np.errstate(divide="ignore"):
            return np.log(p)

    def params(self) -> dict[str, Any]:
        return {"probabilities": list(self.probabilities)}

    @classmethod
    def fit(cls, ends, survivals, d_max, pseudocount=0.0, start=None):
        # Closed form: each hazard is a Bernoulli rate, h(d) = ends / (ends + survivals)
        # (Kaplan-Meier; with pseudocount a the Beta(a, a) posterior mean). Ages with no data
        # and no pseudocount get h = 1 (an MLE: no mass beyond the longest observed duration).
        ends, survivals = _ages_check(ends, survivals, d_max)
        num = ends + pseudocount
        den = ends + survivals + 2.0 * pseudocount
        h = np.where(den > 0, num / np.where(den > 0, den, 1.0), 1.0)
        h[-1] = 1.0
        return cls(tuple(_pmf_from_hazard(h)))

    @classmethod
    def from_moments(cls, mean, std, d_max):
        return cls(tuple(GaussianDuration(mean, std).pmf(d_max)))


@dataclasses.dataclass(frozen=True)
class GeometricDuration(DurationModel):
    """P(D = d) = q (1 - q)^(d - 1): constant hazard q, mean 1/q steps. Exact for every d_max
    (the elapsed-time counter saturates); the HSMM with these durations is an HMM."""

    family: ClassVar[str] = "geometric"
    exact_tail: ClassVar[bool] = True
    end_probability: float = 0.1  # q, probability per step that the phase ends [-]

    def __post_init__(self) -> None:
        require_range("end_probability", self.end_probability, 0.0, 1.0, lo_open=True)

    def log_pmf(self, d_max):
        d = np.arange(1, d_max + 1)
        q = self.end_probability
        if q == 1.0:
            return np.where(d == 1, 0.0, -np.inf)
        return math.log(q) + (d - 1) * math.log1p(-q)

    def hazard(self, d_max):
        return np.full(d_max, float(self.end_probability))

    def mean(self, d_max):
        return 1.0 / self.end_probability

    def std(self, d_max):
        q = self.end_probability
        return math.sqrt(1.0 - q) / q

    def sample(self, rng, d_max):
        return int(rng.geometric(self.end_probability))

    def params(self):
        return {"end_probability": self.end_probability}

    @classmethod
    def fit(cls, ends, survivals, d_max, pseudocount=0.0, start=None):
        ends, survivals = _ages_check(ends, survivals, d_max)
        e, s = ends.sum() + pseudocount, survivals.sum() + pseudocount
        if e + s <= 0:
            return start if start is not None else cls()
        return cls(float(min(max(e / (e + s), 1e-12), 1.0)))

    @classmethod
    def from_moments(cls, mean, std, d_max):
        return cls(float(min(1.0, 1.0 / max(mean, 1.0))))


class _NumericalDuration(DurationModel):
    """Parametric families fitted by numerical maximisation in unconstrained coordinates."""

    def _to_free(self) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    @classmethod
    def _from_free(cls, z: np.ndarray) -> DurationModel:  # pragma: no cover - abstract
        raise NotImplementedError

    @classmethod
    def fit(cls, ends, survivals, d_max, pseudocount=0.0, start=None):
        ends, survivals = _ages_check(ends, survivals, d_max)
        if pseudocount > 0:
            # the same Beta(a, a) smoothing of every hazard as the nonparametric family
            ends = ends + pseudocount
            survivals = survivals + pseudocount
            survivals[-1] = 0.0
        if ends.sum() <= 0:
            return start if start is not None else cls.from_moments(d_max / 2, d_max / 4, d_max)
        starts = []
        if start is not None and isinstance(start, cls):
            starts.append(start)  # EM: warm start at the current parameters
        else:
            # moment start from the completed segments
            d = np.arange(1, d_max + 1)
            w = ends / ends.sum()
            m = float(w @ d)
            sd = float(math.sqrt(max(w @ (d - m) ** 2, 0.25)))
            starts.append(cls.from_moments(m, sd, d_max))

        def negll(z: np.ndarray) -> float:
            try:
                model = cls._from_free(z)
                val = _duration_loglik_from_hazard(model.hazard(d_max), ends, survivals)
            except (ParameterError, FloatingPointError, ValueError, OverflowError):
                return 1e300
            return -val if math.isfinite(val) else 1e300

        best = None
        best_val = math.inf
        for s0 in starts:
            z0 = s0._to_free()
            v0 = negll(z0)
            if v0 < best_val:
                best, best_val = s0, v0
            # smooth objective in <= 2 unconstrained coordinates: quasi-Newton with
            # finite-difference gradients converges in a few dozen evaluations
            res = optimize.minimize(negll, z0, method="BFGS", options={"gtol": 1e-6, "maxiter": 200})
            if res.fun < best_val:
                cand = cls._from_free(res.x)
                best, best_val = cand, float(res.fun)
        assert best is not None  # starts is never empty
        return best


@dataclasses.dataclass(frozen=True)
class PoissonDuration(_NumericalDuration):
    """Shifted Poisson: D = 1 + N, N ~ Poisson(rate); mean 1 + rate steps (before truncation
    to 1..d_max)."""

    family: ClassVar[str] = "poisson"
    rate: float = 10.0  # lambda [steps]

    def __post_init__(self) -> None:
        require_positive("rate", self.rate)

    def log_pmf(self, d_max):
        n = np.arange(d_max)
        return n * math.log(self.rate) - self.rate - special.gammaln(n + 1)

    def params(self):
        return {"rate": self.rate}

    def _to_free(self):
        return np.array([math.log(self.rate)])

    @classmethod
    def _from_free(cls, z):
        return cls(float(math.exp(min(z[0], 700.0))))

    @classmethod
    def from_moments(cls, mean, std, d_max):
        return cls(float(max(mean - 1.0, 1e-3)))


@dataclasses.dataclass(frozen=True)
class NegativeBinomialDuration(_NumericalDuration):
    """Shifted negative binomial: D = 1 + N, P(N = n) = C(n + r - 1, n) p^r (1 - p)^n (scipy's
    ``nbinom``); mean 1 + r (1 - p) / p, variance r (1 - p) / p^2 (before truncation)."""

    family: ClassVar[str] = "negative_binomial"
    shape: float = 5.0  # r > 0 [-]
    success_probability: float = 0.3  # p in (0, 1] [-]

    def __post_init__(self) -> None:
        require_positive("shape", self.shape)
        require_range("success_probability", self.success_probability, 0.0, 1.0, lo_open=True)

    def log_pmf(self, d_max):
        n = np.arange(d_max)
        r, p = self.shape, self.success_probability
        log1mp = math.log1p(-p) if p < 1 else -np.inf
        with np.errstate(invalid="ignore"):
            tail = np.where(n > 0, n * log1mp, 0.0)
        return special.gammaln(n + r) - special.gammaln(r) - special.gammaln(n + 1) + r * math.log(p) + tail

    def params(self):
        return {"shape": self.shape, "success_probability": self.success_probability}

    def _to_free(self):
        p = min(self.success_probability, 1 - 1e-12)
        return np.array([math.log(self.shape), math.log(p / (1 - p))])

    @classmethod
    def _from_free(cls, z):
        return cls(float(math.exp(min(z[0], 700.0))), float(special.expit(z[1])))

    @classmethod
    def from_moments(cls, mean, std, d_max):
        m = max(mean - 1.0, 1e-3)
        var = max(std**2, m * 1.05)  # NB needs var > mean
        p = m / var
        return cls(float(m * p / (1 - p)), float(p))


@dataclasses.dataclass(frozen=True)
class GaussianDuration(_NumericalDuration):
    """Discretised Gaussian: P(D = d) proportional to Phi((d + 1/2 - mean)/std) -
    Phi((d - 1/2 - mean)/std) on d = 1..d_max."""

    family: ClassVar[str] = "gaussian"
    mean_steps: float = 20.0  # location mu [steps]
    std_steps: float = 5.0  # scale sigma [steps]

    def __post_init__(self) -> None:
        require_finite("mean_steps", self.mean_steps)
        require_positive("std_steps", self.std_steps)
        object.__setattr__(self, "mean_steps", float(self.mean_steps))
        object.__setattr__(self, "std_steps", float(self.std_steps))

    def log_pmf(self, d_max):
        d = np.arange(1, d_max + 1, dtype=float)
        a = (d - 0.5 - self.mean_steps) / self.std_steps
        b = (d + 0.5 - self.mean_steps) / self.std_steps
        # log(Phi(b) - Phi(a)) evaluated on the side of the mean where it does not cancel
        upper = a > 0
        hi = np.where(upper, -a, b)
        lo = np.where(upper, -b, a)
        lhi, llo = special.log_ndtr(hi), special.log_ndtr(lo)
        with np.errstate(divide="ignore"):
            return lhi + np.log(-np.expm1(llo - lhi))

    def params(self):
        return {"mean_steps": self.mean_steps, "std_steps": self.std_steps}

    def _to_free(self):
        return np.array([self.mean_steps, math.log(self.std_steps)])

    @classmethod
    def _from_free(cls, z):
        return cls(float(z[0]), float(math.exp(min(z[1], 700.0))))

    @classmethod
    def from_moments(cls, mean, std, d_max):
        return cls(float(mean), float(max(std, 0.3)))


DURATION_FAMILIES: Mapping[str, type[DurationModel]] = {
    c.family: c
    for c in (NonparametricDuration, GeometricDuration, PoissonDuration, NegativeBinomialDuration, GaussianDuration)
}


def duration_from_mapping(data: Mapping[str, Any], where: str = "duration") -> DurationModel:
    """Build a duration model from ``{"family": name, <params>}`` (TOML table or saved model)."""
    if not isinstance(data, Mapping) or "family" not in data:
        raise ConfigError(f"{where}: a duration needs a 'family' key, one of {sorted(DURATION_FAMILIES)}")
    family = data["family"]
    if family not in DURATION_FAMILIES:
        raise ConfigError(f"{where}.family = {family!r} is not one of {sorted(DURATION_FAMILIES)}")
    rest = {k: v for k, v in data.items() if k != "family"}
    return build(DURATION_FAMILIES[family], rest, where)


# ============================================================================================
# the model
# ============================================================================================


def _readonly(a: Any, dtype: Any = float) -> np.ndarray:
    out = np.array(a, dtype=dtype)
    out.setflags(write=False)
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class HSMM:
    """An explicit-duration HSMM over named phases with Gaussian emissions.

    Shapes: ``initial`` (K,), ``transition`` (K, K) with zero diagonal and rows summing to 1,
    ``means`` (K, d), ``covariances`` (K, d, d) for ``covariance_type="full"`` or (K, d)
    variances for ``"diagonal"`` (feature units squared), ``durations`` one per phase, ``d_max``
    the maximum duration [steps] (the truncation that bounds the filter's cost).
    """

    phases: tuple[str, ...]
    initial: np.ndarray
    transition: np.ndarray
    means: np.ndarray
    covariances: np.ndarray
    durations: tuple[DurationModel, ...]
    d_max: int
    covariance_type: str = "full"

    def __post_init__(self) -> None:
        phases = tuple(self.phases)
        object.__setattr__(self, "phases", phases)
        k = len(phases)
        if k < 2:
            raise ParameterError(f"phases: an HSMM without self-transitions needs at least 2 phases, got {phases}")
        if len(set(phases)) != k or not all(isinstance(p, str) and p for p in phases):
            raise ParameterError(f"phases must be distinct non-empty names, got {phases}")
        if isinstance(self.d_max, bool) or not isinstance(self.d_max, (int, np.integer)) or self.d_max < 1:
            raise ParameterError(f"d_max must be an integer >= 1 [steps], got {self.d_max!r}")
        object.__setattr__(self, "d_max", int(self.d_max))
        require_choice("covariance_type", self.covariance_type, COVARIANCE_TYPES)

        init = np.asarray(self.initial, dtype=float)
        if init.shape != (k,):
            raise ParameterError(f"initial must have shape ({k},) (one probability per phase), got {init.shape}")
        _check_distribution("initial", init)
        object.__setattr__(self, "initial", _readonly(init / init.sum()))

        a = np.asarray(self.transition, dtype=float)
        if a.shape != (k, k):
            raise ParameterError(f"transition must have shape ({k}, {k}), got {a.shape}")
        for i in range(k):
            _check_distribution(f"transition[{i}] (from phase {phases[i]!r})", a[i])
        diag = np.diag(a)
        if (diag != 0).any():
            i = int(np.flatnonzero(diag != 0)[0])
            raise ParameterError(
                f"transition[{i}][{i}] = {diag[i]!r}: self-transitions must be 0 in an HSMM "
                f"(the duration of phase {phases[i]!r} carries its dwell)"
            )
        object.__setattr__(self, "transition", _readonly(a / a.sum(axis=1, keepdims=True)))

        mu = np.asarray(self.means, dtype=float)
        if mu.ndim != 2 or mu.shape[0] != k or mu.shape[1] < 1:
            raise ParameterError(f"means must have shape ({k}, n_features), got {mu.shape}")
        if not np.isfinite(mu).all():
            raise ParameterError("means contain NaN or inf")
        object.__setattr__(self, "means", _readonly(mu))
        dim = mu.shape[1]
        cov = np.asarray(self.covariances, dtype=float)
        if not np.isfinite(cov).all():
            raise ParameterError("covariances contain NaN or inf")
        if self.covariance_type == "full":
            if cov.shape != (k, dim, dim):
                raise ParameterError(f"covariances must have shape ({k}, {dim}, {dim}) for full covariance, got {cov.shape}")
            for i in range(k):
                if not np.allclose(cov[i], cov[i].T, rtol=1e-10, atol=1e-12):
                    raise ParameterError(f"covariances[{i}] (phase {phases[i]!r}) is not symmetric")
                try:
                    np.linalg.cholesky(cov[i])
                except np.linalg.LinAlgError:
                    raise ParameterError(
                        f"covariances[{i}] (phase {phases[i]!r}) is not positive definite"
                    ) from None
            cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
        else:
            if cov.shape != (k, dim):
                raise ParameterError(f"covariances must have shape ({k}, {dim}) (variances) for diagonal covariance, got {cov.shape}")
            if (cov <= 0).any():
                i, j = (int(x[0]) for x in np.nonzero(cov <= 0))
                raise ParameterError(f"covariances[{i}][{j}] (phase {phases[i]!r}) = {cov[i, j]!r}: variances must be > 0")
        object.__setattr__(self, "covariances", _readonly(cov))

        durs = tuple(self.durations)
        if len(durs) != k:
            raise ParameterError(f"durations: expected one per phase ({k}), got {len(durs)}")
        for i, dm in enumerate(durs):
            if not isinstance(dm, DurationModel):
                raise ParameterError(f"durations[{i}] (phase {phases[i]!r}) is not a DurationModel: {dm!r}")
            try:
                h = dm.hazard(self.d_max)
            except ParameterError as exc:
                raise ParameterError(f"durations[{i}] (phase {phases[i]!r}): {exc}") from None
            if not np.isfinite(h).all():
                raise ParameterError(f"durations[{i}] (phase {phases[i]!r}) gives non-finite hazards at d_max={self.d_max}")
        object.__setattr__(self, "durations", durs)

        # derived quantities used by every step (computed once; the record is immutable)
        hz = np.stack([dm.hazard(self.d_max) for dm in durs])
        object.__setattr__(self, "_hazards", _readonly(hz))
        if self.covariance_type == "full":
            chol = np.linalg.cholesky(cov)
            inv_chol = np.linalg.inv(chol)  # (K, d, d), lower-triangular inverse factors
            logdet = 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1)
            object.__setattr__(self, "_inv_chol", _readonly(inv_chol))
        else:
            logdet = np.log(cov).sum(axis=1)
            object.__setattr__(self, "_inv_std", _readonly(1.0 / np.sqrt(cov)))
        object.__setattr__(self, "_log_norm", _readonly(-0.5 * (dim * _LOG_2PI + logdet)))

    # -- properties ----------------------------------------------------------------------------
    @property
    def n_phases(self) -> int:
        return len(self.phases)

    @property
    def n_features(self) -> int:
        return int(self.means.shape[1])

    @property
    def hazards(self) -> np.ndarray:
        """(K, d_max) duration hazards h_k(tau)."""
        return self._hazards  # type: ignore[attr-defined]

    def duration_pmfs(self) -> np.ndarray:
        """(K, d_max) P(D_k = d) as used by the model (see :meth:`DurationModel.pmf`)."""
        return np.stack([dm.pmf(self.d_max) for dm in self.durations])

    def phase_index(self, phase: str) -> int:
        try:
            return self.phases.index(phase)
        except ValueError:
            raise ParameterError(f"phase {phase!r} is not one of {self.phases}") from None

    def hmm_transition(self) -> np.ndarray:
        """For all-geometric durations: the equivalent HMM's (K, K) transition matrix
        diag(1 - q) + diag(q) A. Raises if some duration is not geometric."""
        q = []
        for name, dm in zip(self.phases, self.durations):
            if not isinstance(dm, GeometricDuration):
                raise ParameterError(f"phase {name!r} has {dm.family} durations; the HMM equivalence needs geometric")
            q.append(dm.end_probability)
        qv = np.asarray(q)
        return np.diag(1.0 - qv) + qv[:, None] * self.transition

    # -- emissions -----------------------------------------------------------------------------
    def log_emission(self, features: np.ndarray) -> np.ndarray:
        """log N(y_t; mu_k, Sigma_k) for features (T, d) -> (T, K) (or (d,) -> (K,))."""
        y = np.asarray(features, dtype=float)
        if y.ndim == 1:
            diff = y[None, :] - self.means  # (K, d)
            if self.covariance_type == "full":
                z = np.matmul(self._inv_chol, diff[:, :, None])[:, :, 0]  # type: ignore[attr-defined]
            else:
                z = diff * self._inv_std  # type: ignore[attr-defined]
            return self._log_norm - 0.5 * (z * z).sum(axis=1)  # type: ignore[attr-defined]
        diff = y[:, None, :] - self.means[None, :, :]  # (T, K, d)
        if self.covariance_type == "full":
            z = np.einsum("kij,tkj->tki", self._inv_chol, diff)  # type: ignore[attr-defined]
        else:
            z = diff * self._inv_std[None]  # type: ignore[attr-defined]
        return self._log_norm[None, :] - 0.5 * np.einsum("tki,tki->tk", z, z)  # type: ignore[attr-defined]

    # -- sampling ------------------------------------------------------------------------------
    def sample(self, n_steps: int, rng: np.random.Generator) -> Demonstration:
        """Draw ``n_steps`` of features and phase labels from this HSMM.

        The first segment starts at step 0 (age 1), as the filter assumes. Gaussian features are
        drawn as mu + L z with L the Cholesky factor and z ~ N(0, I).
        """
        if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
            raise ParameterError(f"n_steps must be an integer >= 1, got {n_steps!r}")
        if not isinstance(rng, np.random.Generator):
            raise ParameterError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        labels = np.empty(n_steps, dtype=np.int64)
        t = 0
        k = int(rng.choice(self.n_phases, p=self.initial))
        while t < n_steps:
            d = self.durations[k].sample(rng, self.d_max)
            labels[t : t + d] = k
            t += d
            k = int(rng.choice(self.n_phases, p=self.transition[k]))
        z = rng.standard_normal((n_steps, self.n_features))
        if self.covariance_type == "full":
            chol = np.linalg.cholesky(self.covariances)
            noise = np.einsum("tij,tj->ti", chol[labels], z)
        else:
            noise = z * np.sqrt(self.covariances[labels])
        return Demonstration(self.means[labels] + noise, labels)

    # -- persistence ---------------------------------------------------------------------------
    def to_mapping(self) -> dict[str, Any]:
        """A JSON/TOML-compatible mapping of the model (inverse: :meth:`from_mapping`)."""
        return {
            "phases": list(self.phases),
            "d_max": self.d_max,
            "covariance_type": self.covariance_type,
            "initial": self.initial.tolist(),
            "transition": self.transition.tolist(),
            "means": self.means.tolist(),
            "covariances": self.covariances.tolist(),
            "durations": [dm.to_mapping() for dm in self.durations],
        }

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], where: str = "hsmm") -> HSMM:
        allowed = {"phases", "d_max", "covariance_type", "initial", "transition", "means", "covariances", "durations"}
        unknown = sorted(set(data) - allowed)
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {unknown}; allowed keys: {sorted(allowed)}")
        missing = sorted(allowed - set(data) - {"covariance_type"})
        if missing:
            raise ConfigError(f"{where}: missing key(s) {missing}")
        durs = data["durations"]
        if isinstance(durs, Mapping):  # TOML style: [durations.<phase>] tables
            durs = [durs[p] if p in durs else _missing_phase(where, p) for p in data["phases"]]
        try:
            return cls(
                phases=tuple(data["phases"]),
                initial=np.asarray(data["initial"], dtype=float),
                transition=np.asarray(data["transition"], dtype=float),
                means=np.asarray(data["means"], dtype=float),
                covariances=np.asarray(data["covariances"], dtype=float),
                durations=tuple(duration_from_mapping(d, f"{where}.durations[{i}]") for i, d in enumerate(durs)),
                d_max=data["d_max"],
                covariance_type=data.get("covariance_type", "full"),
            )
        except ParameterError as exc:
            raise ParameterError(f"{where}: {exc}") from exc

    def save(self, path: str | Path) -> Path:
        """Write the model as JSON (format tag ``teleonudge.hsmm/1``)."""
        path = Path(path)
        path.write_text(json.dumps({"format": "teleonudge.hsmm/1", "model": self.to_mapping()}, indent=1))
        return path

    @classmethod
    def load(cls, path: str | Path) -> HSMM:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"HSMM file not found: {str(path)!r}")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ConfigError(f"HSMM file {str(path)!r} is not valid JSON: {exc}") from exc
        if not isinstance(data, Mapping) or data.get("format") != "teleonudge.hsmm/1":
            raise ConfigError(f"HSMM file {str(path)!r} has format {data.get('format') if isinstance(data, Mapping) else None!r}, expected 'teleonudge.hsmm/1'")
        return cls.from_mapping(data["model"], where=str(path))


def _missing_phase(where: str, phase: str) -> Any:
    raise ConfigError(f"{where}.durations: no duration given for phase {phase!r}")


def _check_distribution(field: str, p: np.ndarray) -> None:
    if not np.isfinite(p).all():
        raise ParameterError(f"{field} contains NaN or inf: {p.tolist()}")
    if (p < 0).any():
        raise ParameterError(f"{field} has negative entries: {p.tolist()}")
    s = float(p.sum())
    if not math.isclose(s, 1.0, rel_tol=0.0, abs_tol=1e-8):
        raise ParameterError(f"{field} must sum to 1, sums to {s!r}")


# ============================================================================================
# demonstrations
# ============================================================================================


@dataclasses.dataclass(frozen=True, eq=False)
class Demonstration:
    """One recorded or simulated run: features (T, d) and optionally phase labels (T,) as
    indices into the model's phases (or phase names, converted by :meth:`label_indices`)."""

    features: np.ndarray
    labels: np.ndarray | None = None

    def __post_init__(self) -> None:
        y = np.asarray(self.features, dtype=float)
        if y.ndim != 2 or y.shape[0] < 1 or y.shape[1] < 1:
            raise ParameterError(f"features must have shape (T, n_features) with T >= 1, got {y.shape}")
        _check_finite_features("features", y)
        object.__setattr__(self, "features", _readonly(y))
        if self.labels is not None:
            lab = np.asarray(self.labels)
            if lab.shape != (y.shape[0],):
                raise ParameterError(f"labels must have shape ({y.shape[0]},) like features' rows, got {lab.shape}")
            object.__setattr__(self, "labels", _readonly(lab, dtype=lab.dtype))

    def label_indices(self, phases: Sequence[str]) -> np.ndarray:
        """Labels as integer phase indices (names are looked up in ``phases``)."""
        if self.labels is None:
            raise ParameterError("labels: this demonstration has no phase labels")
        lab = self.labels
        k = len(phases)
        if lab.dtype.kind in "iu":
            if lab.size and (lab.min() < 0 or lab.max() >= k):
                raise ParameterError(f"labels must be phase indices in 0..{k - 1}, got values in {lab.min()}..{lab.max()}")
            return lab.astype(np.int64)
        index = {p: i for i, p in enumerate(phases)}
        try:
            return np.array([index[str(x)] for x in lab], dtype=np.int64)
        except KeyError as exc:
            raise ParameterError(f"labels: {exc.args[0]!r} is not one of the phases {tuple(phases)}") from None


def _check_finite_features(field: str, y: np.ndarray) -> None:
    bad = ~np.isfinite(y)
    if bad.any():
        where = np.argwhere(bad)[0]
        raise ParameterError(
            f"{field}[{', '.join(str(int(i)) for i in where)}] is {y[tuple(where)]!r}: features must be finite "
            f"(NaN/inf from a sensor must be handled before phase inference)"
        )


def _as_demos(demos: Demonstration | np.ndarray | Sequence[Any]) -> list[Demonstration]:
    if isinstance(demos, Demonstration):
        return [demos]
    if isinstance(demos, np.ndarray):
        return [Demonstration(demos)]
    out = []
    for i, d in enumerate(demos):
        if isinstance(d, Demonstration):
            out.append(d)
        elif isinstance(d, tuple) and len(d) == 2:
            out.append(Demonstration(d[0], d[1]))
        else:
            try:
                out.append(Demonstration(np.asarray(d, dtype=float)))
            except ParameterError as exc:
                raise ParameterError(f"demonstrations[{i}]: {exc}") from None
    if not out:
        raise ParameterError("demonstrations: need at least one demonstration")
    return out


# ============================================================================================
# functional core: forward filtering, smoothing
# ============================================================================================


def predict_joint(joint: np.ndarray, hazards: np.ndarray, transition: np.ndarray) -> np.ndarray:
    """One step of the (phase, elapsed) chain: P(k, tau at t+1 | y_0..t) from P(k, tau at t | y_0..t).

    ``joint``, ``hazards``: (K, d_max); ``transition``: (K, K). Cost O(K^2 + K d_max).
    """
    ending = joint * hazards
    stay = joint - ending  # joint * (1 - h)
    pred = np.empty_like(joint)
    pred[:, 0] = ending.sum(axis=1) @ transition  # mass of segments ending now enters phase j at age 1
    pred[:, 1:] = stay[:, :-1]
    pred[:, -1] += stay[:, -1]  # saturating counter (weight 0 for truncated families)
    return pred


def correct_joint(pred: np.ndarray, log_b: np.ndarray) -> tuple[np.ndarray, float, np.ndarray, float]:
    """Bayes correction with log emissions ``log_b`` (K,): returns (posterior joint, log p(y_t |
    y_0..t-1), scaled emissions w = exp(log_b - m), scale s with posterior = pred * w / s)."""
    m = log_b.max()
    w = np.exp(log_b - m)
    post = pred * w[:, None]
    s = post.sum()
    if not s > 1e-280:
        # the most likely phase under the emissions has (almost) no predicted mass: shift by
        # the maximum over the phases that can be occupied, so the scale stays representable
        # (phases without predicted mass get w = 0: every transition into them has weight 0)
        live = pred.sum(axis=1) > 0
        m = log_b[live].max()
        w = np.where(live, np.exp(np.where(live, log_b - m, 0.0)), 0.0)
        post = pred * w[:, None]
        s = post.sum()
        if not (s > 0 and math.isfinite(s)):
            raise FloatingPointError("HSMM forward step lost all probability mass (non-finite emissions?)")
    post /= s
    return post, float(m) + math.log(s), w, float(s)


def _initial_joint(model: HSMM) -> np.ndarray:
    j = np.zeros((model.n_phases, model.d_max))
    j[:, 0] = model.initial
    return j


class _ForwardPass(NamedTuple):
    """A batch of N sequences padded to length T (padding has log emissions 0 = no
    observation, which leaves the likelihood unchanged and the backward messages at 1)."""

    alpha: np.ndarray  # (N, T, K, D) filtered joints
    w: np.ndarray  # (N, T, K) scaled emissions
    s: np.ndarray  # (N, T) scale factors
    log_likelihood: np.ndarray  # (N,)
    lengths: np.ndarray  # (N,)


def _forward_pass(model: HSMM, log_b: np.ndarray, lengths: np.ndarray) -> _ForwardPass:
    """Scaled forward recursion over a padded batch ``log_b`` (N, T, K)."""
    n, steps, k = log_b.shape
    dm = model.d_max
    hz, a = model.hazards, model.transition
    alpha = np.empty((n, steps, k, dm))
    s = np.empty((n, steps))
    m = log_b.max(axis=2)  # (N, T) shift of the log emissions
    w = np.exp(log_b - m[:, :, None])  # (N, T, K) scaled emissions, max 1 per step
    pred = np.broadcast_to(_initial_joint(model), (n, k, dm)).copy()
    for t in range(steps):
        post = alpha[:, t]
        np.multiply(pred, w[:, t, :, None], out=post)
        st = post.sum(axis=(1, 2))
        if not st.min() > 1e-280:  # rare: see correct_joint
            for i in np.flatnonzero(~(st > 1e-280)):
                post[i], inc, w[i, t], st[i] = correct_joint(pred[i], log_b[i, t])
                post[i] *= st[i]
                m[i, t] = inc - math.log(st[i])
        post /= st[:, None, None]
        s[:, t] = st
        if t + 1 < steps:
            ending = post * hz
            stay = post - ending
            pred = np.empty_like(post)
            pred[:, :, 0] = ending.sum(axis=2) @ a
            pred[:, :, 1:] = stay[:, :, :-1]
            pred[:, :, -1] += stay[:, :, -1]
    ll = (m + np.log(s)).sum(axis=1)  # padded steps add exactly 0 (m = 0, s = 1)
    return _ForwardPass(alpha, w, s, ll, lengths)


def _backward_pass(model: HSMM, fp: _ForwardPass) -> np.ndarray:
    """Scaled backward messages beta (N, T, K, D) with gamma_t = alpha_t * beta_t summing to 1."""
    steps = fp.alpha.shape[1]
    hz, a = model.hazards, model.transition
    one_minus_h = 1.0 - hz
    beta = np.empty_like(fp.alpha)
    beta[:, -1] = 1.0
    for t in range(steps - 2, -1, -1):
        wb = fp.w[:, t + 1, :, None] * beta[:, t + 1]  # (N, K, D)
        enter = wb[:, :, 0] @ a.T  # (N, K): sum_j A_kj w_j beta(j, 1)
        nxt = np.empty_like(wb)
        nxt[:, :, :-1] = wb[:, :, 1:]
        nxt[:, :, -1] = wb[:, :, -1]
        beta[:, t] = (hz * enter[:, :, None] + one_minus_h * nxt) / fp.s[:, t + 1, None, None]
    return beta


#: largest (N T K d_max) of one forward-backward batch (two float64 arrays of that size)
_BATCH_ELEMENTS = 4_000_000


def _batches(model: HSMM, features: Sequence[np.ndarray]) -> list[tuple[list[int], np.ndarray, np.ndarray]]:
    """Group sequences of similar length into padded batches of log emissions."""
    order = sorted(range(len(features)), key=lambda i: features[i].shape[0])
    per = model.n_phases * model.d_max
    out = []
    cur: list[int] = []
    for i in order:
        longest = features[i].shape[0]
        if cur and (len(cur) + 1) * longest * per > _BATCH_ELEMENTS:
            out.append(cur)
            cur = []
        cur.append(i)
    if cur:
        out.append(cur)
    result = []
    for idx in out:
        lengths = np.array([features[i].shape[0] for i in idx])
        lb = np.zeros((len(idx), int(lengths.max()), model.n_phases))
        for r, i in enumerate(idx):
            lb[r, : lengths[r]] = model.log_emission(features[i])
        result.append((idx, lb, lengths))
    return result


def forward(model: HSMM, features: np.ndarray) -> tuple[np.ndarray, float]:
    """Filtered phase posteriors P(p_t | y_0..t), shape (T, K), and log p(y_0..T-1)."""
    y = _features_2d(model, features, "features")
    fp = _forward_pass(model, model.log_emission(y)[None], np.array([y.shape[0]]))
    return fp.alpha[0].sum(axis=2), float(fp.log_likelihood[0])


def smooth(model: HSMM, features: np.ndarray) -> tuple[np.ndarray, float]:
    """Smoothed phase posteriors P(p_t | y_0..T-1), shape (T, K), and log p(y_0..T-1) — for
    labelling recorded logs offline."""
    y = _features_2d(model, features, "features")
    fp = _forward_pass(model, model.log_emission(y)[None], np.array([y.shape[0]]))
    beta = _backward_pass(model, fp)
    g = (fp.alpha[0] * beta[0]).sum(axis=2)
    return g / g.sum(axis=1, keepdims=True), float(fp.log_likelihood[0])


def _features_2d(model: HSMM, features: Any, field: str) -> np.ndarray:
    y = np.asarray(features, dtype=float)
    if y.ndim != 2 or y.shape[1] != model.n_features or y.shape[0] < 1:
        raise ParameterError(f"{field} must have shape (T, {model.n_features}), got {y.shape}")
    _check_finite_features(field, y)
    return y


# ============================================================================================
# online filter
# ============================================================================================


class PhaseEstimate(NamedTuple):
    """Result of one filter step: the most likely phase, its probability, the (K,) posterior."""

    phase: str
    confidence: float
    posterior: np.ndarray


class HSMMFilter:
    """Online forward filter over (phase, elapsed steps) of an :class:`HSMM`.

    ``update(y)`` incorporates one feature vector (predicting one step first, except on the
    first call, whose prior is the model's initial distribution at age 1); ``predict()``
    advances one step without an observation (a dropped sample). Cost per call is
    O(K^2 + K d_max + K d^2) (full) or O(K^2 + K d_max + K d) (diagonal), independent of time.
    """

    def __init__(self, model: HSMM) -> None:
        if not isinstance(model, HSMM):
            raise ParameterError(f"model must be an HSMM, got {type(model).__name__}")
        self.model = model
        self.reset()

    def reset(self) -> None:
        """Back to the initial distribution (a segment starting at the next update)."""
        self._joint = _initial_joint(self.model)
        self._prior = self._joint.copy()
        self._started = False
        self.log_likelihood = 0.0  # log p(y_0..t), summed over updates [nats]
        self.n_updates = 0

    # -- stepping ------------------------------------------------------------------------------
    def update(self, features: Any) -> PhaseEstimate:
        """Incorporate one feature vector (n_features,) -> (phase, confidence, posterior)."""
        y = np.asarray(features, dtype=float)
        if y.shape != (self.model.n_features,):
            raise ParameterError(f"features must have shape ({self.model.n_features},), got {y.shape}")
        _check_finite_features("features", y)
        pred = predict_joint(self._joint, self.model.hazards, self.model.transition) if self._started else self._joint
        post, inc, _, _ = correct_joint(pred, self.model.log_emission(y))
        self._prior, self._joint = pred, post
        self._started = True
        self.log_likelihood += inc
        self.n_updates += 1
        return self.estimate()

    def predict(self) -> PhaseEstimate:
        """Advance one step with no observation (time passes; the phase belief spreads)."""
        if self._started:
            self._joint = predict_joint(self._joint, self.model.hazards, self.model.transition)
        self._prior = self._joint.copy()
        self._started = True
        return self.estimate()

    # -- read-out ------------------------------------------------------------------------------
    def estimate(self) -> PhaseEstimate:
        p = self.posterior
        i = int(np.argmax(p))
        return PhaseEstimate(self.model.phases[i], float(p[i]), p)

    @property
    def posterior(self) -> np.ndarray:
        """(K,) P(p_t = k | y_0..t)."""
        return self._joint.sum(axis=1)

    @property
    def prior(self) -> np.ndarray:
        """(K,) the one-step prediction used by the last update."""
        return self._prior.sum(axis=1)

    @property
    def joint(self) -> np.ndarray:
        """(K, d_max) P(p_t = k, elapsed = tau | y_0..t) (a copy)."""
        return self._joint.copy()

    def elapsed_mean(self) -> np.ndarray:
        """(K,) expected elapsed steps in each phase, given that phase (NaN if it has no mass)."""
        tau = np.arange(1, self.model.d_max + 1)
        m = self._joint.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(m > 0, (self._joint @ tau) / m, np.nan)

    def phase_end_probability(self) -> float:
        """Probability that the current segment ends before the next step."""
        return float((self._joint * self.model.hazards).sum())


# ============================================================================================
# training
# ============================================================================================


@dataclasses.dataclass(frozen=True)
class HSMMSpec:
    """Structure of a phase model: phase names, d_max [steps], covariance and duration family."""

    phases: tuple[str, ...] = ("approach", "align", "insert", "place", "retract")
    d_max: int = 200
    covariance_type: str = "full"
    duration_family: str = "negative_binomial"

    def __post_init__(self) -> None:
        if len(self.phases) < 2 or len(set(self.phases)) != len(self.phases):
            raise ParameterError(f"phases must be at least 2 distinct names, got {self.phases}")
        if isinstance(self.d_max, bool) or not isinstance(self.d_max, int) or self.d_max < 1:
            raise ParameterError(f"d_max must be an integer >= 1 [steps], got {self.d_max!r}")
        require_choice("covariance_type", self.covariance_type, COVARIANCE_TYPES)
        require_choice("duration_family", self.duration_family, tuple(DURATION_FAMILIES))


@dataclasses.dataclass(frozen=True)
class HSMMTrainingConfig:
    """Hyperparameters of :func:`fit_supervised` and :func:`fit_em`.

    Pseudocounts of 0 give maximum likelihood; positive values are Dirichlet/Beta priors (on the
    allowed, off-diagonal transitions only, so EM keeps a structural zero pattern).
    """

    max_iterations: int = 100  # EM iterations [-]
    tolerance: float = 1e-7  # EM stops when the log-likelihood gain per step is below this [nats/step]
    covariance_floor: float = 1e-6  # added to the diagonal of every covariance [feature units^2]
    initial_pseudocount: float = 0.0  # [-]
    transition_pseudocount: float = 0.0  # [-]
    duration_pseudocount: float = 0.0  # Beta(a, a) prior on every hazard [-]
    kmeans_iterations: int = 50  # Lloyd iterations of the k-means start [-]

    def __post_init__(self) -> None:
        if isinstance(self.max_iterations, bool) or not isinstance(self.max_iterations, int) or self.max_iterations < 1:
            raise ParameterError(f"max_iterations must be an integer >= 1, got {self.max_iterations!r}")
        if isinstance(self.kmeans_iterations, bool) or not isinstance(self.kmeans_iterations, int) or self.kmeans_iterations < 1:
            raise ParameterError(f"kmeans_iterations must be an integer >= 1, got {self.kmeans_iterations!r}")
        require_nonnegative("tolerance", self.tolerance)
        require_positive("covariance_floor", self.covariance_floor)
        require_nonnegative("initial_pseudocount", self.initial_pseudocount)
        require_nonnegative("transition_pseudocount", self.transition_pseudocount)
        require_nonnegative("duration_pseudocount", self.duration_pseudocount)


def load_hsmm_config(source: str | Path = "follower/hsmm.toml") -> tuple[HSMMSpec, HSMMTrainingConfig]:
    """Read ``[structure]`` and ``[training]`` of an HSMM config (default: the packaged one)."""
    data = load_toml(source)
    unknown = sorted(set(data) - {"structure", "training"})
    if unknown:
        raise ConfigError(f"{source}: unknown section(s) {unknown}; allowed: ['structure', 'training']")
    spec = build(HSMMSpec, data.get("structure", {}), f"{source} [structure]")
    training = build(HSMMTrainingConfig, data.get("training", {}), f"{source} [training]")
    return spec, training


def _segments(labels: np.ndarray) -> list[tuple[int, int]]:
    """Runs of equal labels as (phase, length)."""
    change = np.flatnonzero(np.diff(labels)) + 1
    starts = np.concatenate(([0], change))
    ends = np.concatenate((change, [labels.size]))
    return [(int(labels[s]), int(e - s)) for s, e in zip(starts, ends)]


def _gaussian_mstep(
    features: np.ndarray, weights: np.ndarray, covariance_type: str, floor: float, phases: Sequence[str]
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted means/covariances per phase; ``weights`` (T, K)."""
    wsum = weights.sum(axis=0)
    for i, wk in enumerate(wsum):
        if wk <= 0:
            raise ParameterError(f"phase {phases[i]!r} has no (expected) samples; cannot estimate its emission")
    means = (weights.T @ features) / wsum[:, None]
    dim = features.shape[1]
    if covariance_type == "full":
        cov = np.empty((len(wsum), dim, dim))
        for i in range(len(wsum)):
            diff = features - means[i]
            cov[i] = (weights[:, i, None] * diff).T @ diff / wsum[i] + floor * np.eye(dim)
            cov[i] = 0.5 * (cov[i] + cov[i].T)
    else:
        cov = np.stack(
            [(weights[:, i, None] * (features - means[i]) ** 2).sum(axis=0) / wsum[i] + floor for i in range(len(wsum))]
        )
    return means, cov


def _normalise_rows(counts: np.ndarray, allowed: np.ndarray, pseudocount: float) -> np.ndarray:
    """Rows of counts (+ pseudocount on allowed entries) normalised; empty rows become uniform
    over the allowed entries (any row is an MLE when a phase is never left)."""
    c = np.where(allowed, counts + pseudocount, 0.0)
    out = np.empty_like(c)
    for i in range(c.shape[0]):
        s = c[i].sum()
        out[i] = c[i] / s if s > 0 else allowed[i] / allowed[i].sum()
    return out


def fit_supervised(
    demonstrations: Sequence[Demonstration] | Demonstration,
    spec: HSMMSpec,
    config: HSMMTrainingConfig = HSMMTrainingConfig(),
    *,
    durations: Mapping[str, str] | None = None,
    last_segment_censored: bool = True,
) -> HSMM:
    """Maximum-likelihood HSMM from labelled demonstrations.

    Initial distribution: first label of each demonstration; transitions: counts of consecutive
    distinct segments; emissions: per-phase sample mean and covariance (+ ``covariance_floor``);
    durations: the segment lengths (the last segment of each demonstration right-censored unless
    ``last_segment_censored=False``) fitted by the family in ``spec.duration_family`` or the
    per-phase override in ``durations`` (phase -> family). Segments longer than ``d_max`` are an
    error for truncated families.
    """
    demos = _as_demos(demonstrations)
    phases = spec.phases
    k, dm = len(phases), spec.d_max
    fam = _families(spec, durations)
    init_c = np.zeros(k)
    trans_c = np.zeros((k, k))
    ends = np.zeros((k, dm))
    surv = np.zeros((k, dm))
    feats, onehots = [], []
    for n, demo in enumerate(demos):
        if demo.features.shape[1] != demos[0].features.shape[1]:
            raise ParameterError(f"demonstrations[{n}].features has {demo.features.shape[1]} columns, expected {demos[0].features.shape[1]}")
        lab = demo.label_indices(phases) if demo.labels is not None else None
        if lab is None:
            raise ParameterError(f"demonstrations[{n}].labels: supervised fitting needs phase labels")
        segs = _segments(lab)
        init_c[segs[0][0]] += 1
        for (i, _), (j, _) in zip(segs[:-1], segs[1:]):
            trans_c[i, j] += 1
        for si, (ph, length) in enumerate(segs):
            censored = last_segment_censored and si == len(segs) - 1
            if length > dm and not fam[ph].exact_tail and not censored:
                raise ParameterError(
                    f"demonstrations[{n}].labels: a segment of phase {phases[ph]!r} lasts {length} steps "
                    f"> d_max = {dm}; raise d_max or use geometric durations"
                )
            ages = np.minimum(np.arange(1, length), dm)  # ages survived (saturating)
            np.add.at(surv[ph], ages - 1, 1.0)
            if not censored:
                ends[ph, min(length, dm) - 1] += 1.0
        feats.append(demo.features)
        onehots.append(np.eye(k)[lab])
    for ph in range(k):
        if not fam[ph].exact_tail:
            surv[ph, -1] = 0.0  # a censored segment reaching d_max: truncation says it ends there
    y = np.concatenate(feats)
    means, cov = _gaussian_mstep(y, np.concatenate(onehots), spec.covariance_type, config.covariance_floor, phases)
    allowed = ~np.eye(k, dtype=bool)
    init = _normalise_rows((init_c + config.initial_pseudocount)[None], np.ones((1, k), bool), 0.0)[0]
    trans = _normalise_rows(trans_c, allowed, config.transition_pseudocount)
    durs = tuple(fam[i].fit(ends[i], surv[i], dm, config.duration_pseudocount) for i in range(k))
    return HSMM(phases, init, trans, means, cov, durs, dm, spec.covariance_type)


def _families(spec: HSMMSpec, durations: Mapping[str, str] | None) -> list[type[DurationModel]]:
    fam = [DURATION_FAMILIES[spec.duration_family]] * len(spec.phases)
    for name, family in (durations or {}).items():
        if family not in DURATION_FAMILIES:
            raise ParameterError(f"durations[{name!r}] = {family!r} is not one of {sorted(DURATION_FAMILIES)}")
        idx = spec.phases.index(name) if name in spec.phases else None
        if idx is None:
            raise ParameterError(f"durations: {name!r} is not one of the phases {spec.phases}")
        fam[idx] = DURATION_FAMILIES[family]
    return fam


def initial_model(
    demonstrations: Sequence[Demonstration] | Demonstration,
    spec: HSMMSpec,
    rng: np.random.Generator,
    config: HSMMTrainingConfig = HSMMTrainingConfig(),
    *,
    mean_duration: float | None = None,
) -> HSMM:
    """A starting point for :func:`fit_em` from unlabelled features: k-means++ clusters give the
    emissions, uniform off-diagonal transitions, and durations of the spec's family with mean
    ``mean_duration`` (default: the length-weighted mean run length of the cluster labels) and
    half that as standard deviation. Phase order is arbitrary (unsupervised)."""
    if not isinstance(rng, np.random.Generator):
        raise ParameterError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    demos = _as_demos(demonstrations)
    k, dm = len(spec.phases), spec.d_max
    y = np.concatenate([d.features for d in demos])
    if y.shape[0] < k:
        raise ParameterError(f"demonstrations: {y.shape[0]} samples are fewer than the {k} phases")
    # standardise so k-means distances are unit-free
    scale = y.std(axis=0)
    scale[scale == 0] = 1.0
    z = (y - y.mean(axis=0)) / scale
    centres = [z[rng.integers(z.shape[0])]]
    for _ in range(1, k):
        d2 = np.min(((z[:, None, :] - np.asarray(centres)[None]) ** 2).sum(-1), axis=1)
        p = d2 / d2.sum() if d2.sum() > 0 else np.full(z.shape[0], 1.0 / z.shape[0])
        centres.append(z[rng.choice(z.shape[0], p=p)])
    c = np.asarray(centres)
    for _ in range(config.kmeans_iterations):
        lab = np.argmin(((z[:, None, :] - c[None]) ** 2).sum(-1), axis=1)
        new = np.array([z[lab == i].mean(axis=0) if (lab == i).any() else c[i] for i in range(k)])
        if np.allclose(new, c):
            break
        c = new
    lab = np.argmin(((z[:, None, :] - c[None]) ** 2).sum(-1), axis=1)
    onehot = np.eye(k)[lab]
    for i in range(k):
        if onehot[:, i].sum() == 0:  # an empty cluster: give it the sample farthest from its centre
            far = int(np.argmax(((z - c[lab]) ** 2).sum(-1)))
            onehot[far] = 0.0
            onehot[far, i] = 1.0
    means, cov = _gaussian_mstep(y, onehot, spec.covariance_type, config.covariance_floor, spec.phases)
    if mean_duration is None:
        runs = []
        off = 0
        for d in demos:
            runs += [length for _, length in _segments(lab[off : off + d.features.shape[0]])]
            off += d.features.shape[0]
        r = np.asarray(runs, dtype=float)
        mean_duration = float((r**2).sum() / r.sum())
    mean_duration = float(min(max(mean_duration, 1.0), 0.6 * dm))
    fam = DURATION_FAMILIES[spec.duration_family]
    durs = tuple(fam.from_moments(mean_duration, 0.5 * mean_duration, dm) for _ in range(k))
    trans = (1.0 - np.eye(k)) / (k - 1)
    return HSMM(spec.phases, np.full(k, 1.0 / k), trans, means, cov, durs, dm, spec.covariance_type)


@dataclasses.dataclass(frozen=True, eq=False)
class EMResult:
    """Result of :func:`fit_em`: the model, the log-likelihood after each E-step (the first is
    that of the initial model), whether the tolerance was met, and the iterations run."""

    model: HSMM
    log_likelihoods: tuple[float, ...]
    converged: bool
    n_iterations: int


def _pair_statistics(model: HSMM, fp: _ForwardPass, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Expected (K, K) phase switches, (K, D) segment ends and (K, D) survivals per age, summed
    over the consecutive step pairs (t, t+1) inside each sequence of a batch."""
    hz, a = model.hazards, model.transition
    steps = fp.alpha.shape[1]
    valid = np.arange(steps - 1)[None, :] + 1 < fp.lengths[:, None]  # (N, T-1) pairs inside
    alpha = fp.alpha[:, :-1] * (valid / fp.s[:, 1:])[:, :, None, None]  # alpha_t / s_{t+1}
    wb = fp.w[:, 1:, :, None] * beta[:, 1:]  # (N, T-1, K, D)
    enter = wb[..., 0] @ a.T  # (N, T-1, K): sum_j A_kj w_j beta(j, 1)
    ending = (alpha * hz).sum(axis=3)  # (N, T-1, K)
    switches = a * np.einsum("ntk,ntj->kj", ending, wb[..., 0])
    ends = np.einsum("ntkd,ntk->kd", alpha, enter) * hz
    nxt = np.empty_like(wb)
    nxt[..., :-1] = wb[..., 1:]
    nxt[..., -1] = wb[..., -1]
    surv = np.einsum("ntkd,ntkd->kd", alpha, nxt) * (1.0 - hz)
    return switches, ends, surv


def fit_em(
    demonstrations: Sequence[Demonstration] | Demonstration | np.ndarray,
    init: HSMM,
    config: HSMMTrainingConfig = HSMMTrainingConfig(),
) -> EMResult:
    """Unsupervised EM (Baum-Welch on the (phase, elapsed) chain) from ``init``.

    Labels in the demonstrations are ignored. Zero transitions of ``init`` stay zero (use them to
    impose a phase order). Each iteration is one forward-backward pass per demonstration,
    O(T (K^2 + K d_max + K d^2)).
    """
    if not isinstance(init, HSMM):
        raise ParameterError(f"init must be an HSMM, got {type(init).__name__}")
    demos = _as_demos(demonstrations)
    for n, d in enumerate(demos):
        _features_2d(init, d.features, f"demonstrations[{n}].features")
    model = init
    k, dm = model.n_phases, model.d_max
    allowed = model.transition > 0
    n_total = sum(d.features.shape[0] for d in demos)
    lls: list[float] = []
    converged = False
    it = 0
    for it in range(1, config.max_iterations + 1):
        init_c = np.zeros(k)
        trans_c = np.zeros((k, k))
        ends = np.zeros((k, dm))
        surv = np.zeros((k, dm))
        gammas: list[np.ndarray] = [np.empty(0)] * len(demos)
        ll = 0.0
        for idx, log_b, lengths in _batches(model, [d.features for d in demos]):
            fp = _forward_pass(model, log_b, lengths)
            beta = _backward_pass(model, fp)
            ll += float(fp.log_likelihood.sum())
            g = (fp.alpha * beta).sum(axis=3)  # (N, T, K)
            for r, i in enumerate(idx):
                gammas[i] = g[r, : lengths[r]]
            init_c += (fp.alpha[:, 0, :, 0] * beta[:, 0, :, 0]).sum(axis=0)
            if log_b.shape[1] > 1:
                stats = _pair_statistics(model, fp, beta)
                trans_c += stats[0]
                ends += stats[1]
                surv += stats[2]
        lls.append(ll)
        if len(lls) >= 2 and (lls[-1] - lls[-2]) < config.tolerance * n_total:
            converged = True
            break
        # M-step
        gamma = np.concatenate(gammas)
        y = np.concatenate([d.features for d in demos])
        means, cov = _gaussian_mstep(y, gamma, model.covariance_type, config.covariance_floor, model.phases)
        init_p = init_c + config.initial_pseudocount
        init_p = init_p / init_p.sum()
        trans = _normalise_rows(trans_c, allowed, config.transition_pseudocount)
        durs = []
        for i, old in enumerate(model.durations):
            new = type(old).fit(ends[i], surv[i], dm, config.duration_pseudocount, start=old)
            # generalised EM: keep the old parameters if the numerical step did not improve
            if new.expected_loglik(ends[i], surv[i], dm) < old.expected_loglik(ends[i], surv[i], dm):
                new = old
            durs.append(new)
        model = HSMM(model.phases, init_p, trans, means, cov, tuple(durs), dm, model.covariance_type)
    return EMResult(model, tuple(lls), converged, it)
