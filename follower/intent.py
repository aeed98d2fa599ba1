"""Intent inference over candidate parts (thesis 4.3.2, eq. 4.21).

A discrete Bayesian filter over which part o_t the operator intends to pick. At every update
the likelihood of each candidate k comes from the geometry of the end-effector (position
x_ee [m], velocity v_ee [m/s]) relative to the part's position x_k [m]::

    log L(k) = - d_k / distance_scale
               + alignment_concentration * g_speed(|v|) * g_near(d_k) * cos(theta_k)

    d_k         = ||x_ee - x_k||                                          [m]
    cos theta_k = v . (x_k - x_ee) / (|v| d_k)                            [-]
    g_speed(s)  = s^2 / (s^2 + speed_threshold^2)                          [-]
    g_near(d)   = d^2 / (d^2 + near_radius^2)                              [-]

The first term makes near parts more likely (1 nat per ``distance_scale`` metres); the second is
a von Mises-Fisher log-density of the motion direction around the direction to the part (its
normaliser is the same for every k and cancels), switched off smoothly when the end-effector
hardly moves (the direction of a zero velocity means nothing) and when it is already at the
part (the direction to a part at distance ~0 is noise). Both terms are per update: the caller's
update rate sets how fast evidence accumulates.

Temporal consistency is a transition matrix T[i, j] = P(o_{t+1} = j | o_t = i):

* ``uniform``: T[i, i] = 1 - switch_probability, the rest spread evenly over the other parts;
* ``sequential``: T[i, i] = stay_probability, T[i, next(i)] = next_probability for the next
  *present* part after i in a given order (e.g. the planner's sequence), the remainder spread
  evenly over the other parts (or given to next(i) if there are none). Parts without a
  successor (the last in the order, or not in it) use stay_probability and spread the rest.

and the update is eq. 4.21, pi_{t+1}(j) proportional to L_{t+1}(j) sum_i T[i, j] pi_t(i),
evaluated in log space. The MAP target, its probability (confidence) and the Shannon entropy
H = -sum_k pi(k) log pi(k) [nats] are the outputs (thesis: exposed to the bandit context).

Parts are identified by hashable ids (part names, as in ``TaskSnapshot.intent``). Between
updates the candidate set may change: a part that disappears (placed, or no longer detected)
is dropped and the belief renormalised; a part that appears gets the uniform share 1/K of the
belief (the others are scaled by 1 - n_new/K).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
from collections.abc import Hashable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from teleonudge.models.config import (
    ParameterError,
    load_section,
    require_choice,
    require_positive,
    require_range,
)

__all__ = [
    "TRANSITION_MODELS",
    "IntentConfig",
    "IntentEstimate",
    "IntentFilter",
    "CandidatePositions",
    "intent_log_likelihood",
    "transition_matrix",
    "bayes_filter_step",
    "shannon_entropy",
]

TRANSITION_MODELS: tuple[str, ...] = ("uniform", "sequential")


@dataclasses.dataclass(frozen=True)
class IntentConfig:
    """Hyperparameters of the intent filter (see the module docstring for the formula)."""

    distance_scale: float = 0.10  # lambda_d [m]: log-likelihood falls 1 nat per lambda_d of distance
    alignment_concentration: float = 3.0  # kappa [nats]: bonus of cos(theta) = 1 over cos(theta) = 0 at full speed
    speed_threshold: float = 0.02  # s_0 [m/s]: speed at which the alignment term counts half
    near_radius: float = 0.02  # r_0 [m]: distance at which the alignment term counts half
    transition: str = "sequential"  # "uniform" or "sequential"
    switch_probability: float = 0.05  # uniform: P(o_{t+1} != o_t) per update [-]
    stay_probability: float = 0.90  # sequential: P(o_{t+1} = o_t) per update [-]
    next_probability: float = 0.07  # sequential: P(o_{t+1} = next part in the order) per update [-]

    def __post_init__(self) -> None:
        require_positive("distance_scale", self.distance_scale)
        require_range("alignment_concentration", self.alignment_concentration, 0.0, math.inf)
        require_positive("speed_threshold", self.speed_threshold)
        require_positive("near_radius", self.near_radius)
        require_choice("transition", self.transition, TRANSITION_MODELS)
        require_range("switch_probability", self.switch_probability, 0.0, 1.0)
        require_range("stay_probability", self.stay_probability, 0.0, 1.0)
        require_range("next_probability", self.next_probability, 0.0, 1.0)
        if self.stay_probability + self.next_probability > 1.0 + 1e-12:
            raise ParameterError(
                f"stay_probability + next_probability = {self.stay_probability + self.next_probability!r} "
                f"must be <= 1"
            )

    @classmethod
    def from_config(cls, source: str | Path = "follower/intent.toml", section: str | None = "intent") -> IntentConfig:
        """Load from a TOML file (default: the packaged ``configs/follower/intent.toml``)."""
        return load_section(cls, source, section)


# ============================================================================================
# functional core
# ============================================================================================


def _vector(field: str, value: Any, dim: int | None = None) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.ndim != 1 or a.size < 1 or (dim is not None and a.size != dim):
        want = f"({dim},)" if dim is not None else "(n,) with n >= 1"
        raise ParameterError(f"{field} must have shape {want}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ParameterError(f"{field} contains NaN or inf: {a.tolist()}")
    return a


def intent_log_likelihood(
    ee_position: np.ndarray,
    ee_velocity: np.ndarray,
    part_positions: np.ndarray,
    config: IntentConfig,
) -> np.ndarray:
    """log L(k) for every candidate: ee_position [m] (n,), ee_velocity [m/s] (n,),
    part_positions [m] (K, n) -> (K,) [nats] (up to a constant common to all k)."""
    x = np.asarray(ee_position, dtype=float)
    v = np.asarray(ee_velocity, dtype=float)
    p = np.asarray(part_positions, dtype=float).reshape(-1, x.size)
    rel = p - x[None, :]  # (K, n) towards each part
    dist = np.sqrt((rel * rel).sum(axis=1))
    speed = float(np.sqrt(v @ v))
    out = -dist / config.distance_scale
    if speed > 0.0 and config.alignment_concentration > 0.0:
        # a part at distance 0 has rel = 0, hence cos = 0 (and g_near = 0 anyway)
        cos = np.clip((rel @ (v / speed)) / np.maximum(dist, 1e-300), -1.0, 1.0)
        g_speed = speed**2 / (speed**2 + config.speed_threshold**2)
        d2 = dist * dist
        g_near = d2 / (d2 + config.near_radius**2)
        out = out + (config.alignment_concentration * g_speed) * g_near * cos
    return out


def transition_matrix(
    part_ids: Sequence[Hashable],
    config: IntentConfig,
    order: Sequence[Hashable] | None = None,
) -> np.ndarray:
    """(K, K) T[i, j] = P(o_{t+1} = j | o_t = i) over ``part_ids`` (rows sum to 1)."""
    ids = list(part_ids)
    k = len(ids)
    if k == 0:
        return np.zeros((0, 0))
    if k == 1:
        return np.ones((1, 1))
    t = np.empty((k, k))
    if config.transition == "uniform":
        t[:] = config.switch_probability / (k - 1)
        np.fill_diagonal(t, 1.0 - config.switch_probability)
        return t
    # sequential
    pos = {pid: i for i, pid in enumerate(ids)}
    present_order = [pid for pid in (order or ()) if pid in pos]
    successor: dict[int, int] = {}
    for a, b in zip(present_order[:-1], present_order[1:]):
        successor[pos[a]] = pos[b]
    stay, nxt = config.stay_probability, config.next_probability
    for i in range(k):
        row = np.zeros(k)
        row[i] = stay
        j = successor.get(i)
        if j is None:
            row[np.arange(k) != i] = (1.0 - stay) / (k - 1)
        else:
            others = [m for m in range(k) if m != i and m != j]
            rest = 1.0 - stay - nxt
            row[j] = nxt
            if others:
                row[others] = rest / len(others)
            else:
                row[j] += rest
        t[i] = row
    return t


def bayes_filter_step(prior: np.ndarray, transition: np.ndarray, log_likelihood: np.ndarray) -> np.ndarray:
    """Eq. 4.21: pi_{t+1}(j) = L(j) sum_i T[i, j] pi_t(i) / normaliser, in log space; (K,)."""
    predicted = np.asarray(prior, dtype=float) @ np.asarray(transition, dtype=float)
    with np.errstate(divide="ignore"):
        log_post = np.log(predicted) + np.asarray(log_likelihood, dtype=float)
    post = np.exp(log_post - log_post.max())  # the predicted prior sums to 1: the max is finite
    return post / post.sum()


def shannon_entropy(probabilities: np.ndarray) -> float:
    """H(pi) = -sum pi log pi [nats], with 0 log 0 = 0."""
    p = np.asarray(probabilities, dtype=float)
    nz = p[p > 0]
    return float(-(nz * np.log(nz)).sum()) if nz.size else 0.0


# ============================================================================================
# compiled step (the same float operations as the functional core above)
# ============================================================================================
#
# IntentFilter.update runs at the coordination rate (10 Hz per trial, every trial of a study);
# as ~40 numpy calls on (K,) arrays it cost ~140 us, nearly all per-call overhead. The kernel
# below does the element-wise part of intent_log_likelihood, the likelihood normalisation,
# bayes_filter_step and shannon_entropy in one compiled loop, with the operations of the numpy
# code in the same order: additions, products, quotients and sqrt are IEEE-exact either way,
# exp/log are the C library's (numpy's float64 exp/log on machines without AVX-512 — checked at
# first use against numpy on a probe vector, else the numpy core is used), sums replicate numpy's
# pairwise summation (0 + pairwise(a), blocks of 8; up to 128 parts, more take the numpy path), max/argmax take the first
# maximum. The two products whose result depends on the BLAS kernel (rel @ v_hat and
# belief @ T) stay numpy calls (ndarray.dot: the same BLAS routines as `@`).
# tests/follower/test_intent.py holds the kernel to the numpy core
# bit for bit.

from teleonudge.models.jit import njit as _jit
from teleonudge.models.jit import numba as _numba
from teleonudge.models.jit import pairwise_sum as _pairwise_sum

_njit = _jit(error_model="numpy")

if _numba is not None:  # pragma: no cover - compiled

    @_njit
    def _np_sum(a):  # == a.sum() for a contiguous 1-D float64 array
        return 0.0 + _pairwise_sum(a, 0, a.shape[0])

    @_jit(error_model="numpy", inline="always")
    def _normalised_exp(src, dst, k):
        """dst[:k] = exp(src - max src) / its sum (numpy's order: first maximum, pairwise sum);
        ``dst`` may be ``src``."""
        mx = src[0]
        for i in range(1, k):
            if src[i] > mx:
                mx = src[i]
        for i in range(k):
            dst[i] = math.exp(src[i] - mx)
        total = _np_sum(dst)
        for i in range(k):
            dst[i] = dst[i] / total

    @_njit
    def _intent_kernel(rel, cos_raw, align, distance_scale, gain, near2, predicted, loglik, lik, post, tmp):
        """loglik, normalised likelihood, posterior (eq. 4.21) and (MAP index, entropy);
        ``cos_raw`` = rel @ v_hat (used when ``align``); ``gain`` = kappa g_speed."""
        k, n = rel.shape
        for i in range(k):
            s = 0.0
            for j in range(n):  # (rel * rel).sum(axis=1): n < 8 in-order
                s += rel[i, j] * rel[i, j]
            if n >= 8:
                for j in range(n):
                    tmp[j] = rel[i, j] * rel[i, j]
                s = _pairwise_sum(tmp, 0, n)
            d = math.sqrt(s)
            if not math.isfinite(d):
                return -1, 0.0  # the caller takes the validating numpy path
            val = -d / distance_scale
            if align:
                c = cos_raw[i] / max(d, 1e-300)
                c = min(max(c, -1.0), 1.0)
                d2 = d * d
                val = val + (gain * (d2 / (d2 + near2))) * c  # out + (kappa g_speed) * g_near * cos
            loglik[i] = val
        _normalised_exp(loglik, lik, k)
        for i in range(k):
            post[i] = math.log(predicted[i]) + loglik[i]
        _normalised_exp(post, post, k)
        best = 0
        m = 0
        for i in range(k):
            if post[i] > post[best]:
                best = i
            if post[i] > 0.0:
                tmp[m] = post[i] * math.log(post[i])
                m += 1
        ent = -(0.0 + _pairwise_sum(tmp, 0, m)) if m > 0 else 0.0
        return best, ent

    def _kernel_reproduces_numpy() -> bool:
        """The C library's exp/log are numpy's here (numpy's AVX-512 exp/log are not)."""
        probe = np.linspace(-40.0, 3.0, 97)
        k = probe.size
        rel = np.zeros((k, 1))
        loglik, lik, post, tmp = np.empty(k), np.empty(k), np.empty(k), np.empty(k)
        predicted = np.exp(probe)
        _intent_kernel(rel, np.zeros(k), False, 1.0, 0.0, 1.0, predicted, loglik, lik, post, tmp)
        with np.errstate(divide="ignore"):
            ref = np.log(predicted) + loglik
        ref = np.exp(ref - ref.max())
        return bool(np.array_equal(post, ref / ref.sum()))


_KERNEL_OK: bool | None = None
_F64 = np.dtype(np.float64)


def _kernel_available() -> bool:
    global _KERNEL_OK
    if _KERNEL_OK is None:
        _KERNEL_OK = _numba is not None and _kernel_reproduces_numpy()
    return _KERNEL_OK


# ============================================================================================
# the filter
# ============================================================================================


@dataclasses.dataclass(frozen=True, eq=False)
class IntentEstimate:
    """The belief after an update: MAP ``target`` (None without candidates), ``confidence`` =
    pi(target), ``entropy`` [nats], ``posterior`` part id -> probability, and the same as an
    array ``probabilities`` in the order of ``part_ids``."""

    target: Hashable | None
    confidence: float
    entropy: float
    part_ids: tuple[Hashable, ...]
    probabilities: np.ndarray

    @functools.cached_property
    def posterior(self) -> Mapping[Hashable, float]:
        return types.MappingProxyType(dict(zip(self.part_ids, self.probabilities.tolist())))


def _new_estimate() -> IntentEstimate:
    return object.__new__(IntentEstimate)


class CandidatePositions(Mapping):
    """A fixed candidate set — part id -> position [m] (n,) — validated and stacked once, for
    candidates that do not move (the holes of a receptacle): :meth:`IntentFilter.update` takes
    it in place of a mapping and skips re-reading the positions at every update. Read-only."""

    __slots__ = ("ids", "positions", "_index")

    def __init__(self, part_positions: Mapping[Hashable, Any]) -> None:
        if not isinstance(part_positions, Mapping):
            raise ParameterError(
                f"part_positions must be a mapping part id -> position, got {type(part_positions).__name__}"
            )
        ids = tuple(part_positions)
        rows = [_vector(f"part_positions[{pid!r}]", part_positions[pid]) for pid in ids]
        if len({r.size for r in rows}) > 1:
            raise ParameterError(f"part_positions must all have one shape, got {[r.shape for r in rows]}")
        positions = np.array(rows, dtype=float).reshape(len(ids), -1) if ids else np.zeros((0, 0))
        positions.setflags(write=False)
        self.ids: tuple[Hashable, ...] = ids
        self.positions: np.ndarray = positions  # (K, n), in the order of ids
        self._index = {pid: i for i, pid in enumerate(ids)}

    def __getitem__(self, pid: Hashable) -> np.ndarray:
        return self.positions[self._index[pid]]

    def __iter__(self):
        return iter(self.ids)

    def __len__(self) -> int:
        return len(self.ids)


class IntentFilter:
    """The intent filter of eq. 4.21 over a changing set of candidate parts.

    ``update(ee_position, ee_velocity, part_positions)`` with positions [m] (n,), velocity
    [m/s] (n,) and ``part_positions`` a mapping part id -> position (n,) [m]; returns an
    :class:`IntentEstimate`. ``order`` (a sequence of part ids, e.g. the planner's sequence) is
    what the sequential transition model calls "next"; it can be given at construction, with
    :meth:`set_order`, or per update. The prior (prediction) and likelihood of the last update
    are kept as ``prior`` and ``likelihood``.
    """

    def __init__(self, config: IntentConfig = IntentConfig(), order: Sequence[Hashable] | None = None) -> None:
        if not isinstance(config, IntentConfig):
            raise ParameterError(f"config must be an IntentConfig, got {type(config).__name__}")
        self._config = config
        # the likelihood's squared scales (fixed by the frozen config, which the filter keeps
        # read-only: the same floats at every update)
        self._near_radius2 = config.near_radius**2
        self._speed_threshold2 = config.speed_threshold**2
        self._order: tuple[Hashable, ...] = ()
        self.set_order(order)
        self.reset()

    @property
    def config(self) -> IntentConfig:
        """The filter's configuration (read-only: make a new filter for another one)."""
        return self._config

    def reset(self) -> None:
        """Forget the belief (the next update starts uniform over the parts it sees)."""
        self._ids: tuple[Hashable, ...] = ()
        self._belief = np.zeros(0)
        self.prior = np.zeros(0)  # (K,) predicted belief of the last update
        self.likelihood = np.zeros(0)  # (K,) normalised likelihood of the last update
        self.n_updates = 0
        self._trans_key: tuple[Any, ...] | None = None
        self._trans = np.zeros((0, 0))

    def set_order(self, order: Sequence[Hashable] | None) -> None:
        """Order of parts for the sequential transition model (ids may be absent at times)."""
        if order is None:
            self._order = ()
            return
        if isinstance(order, (str, bytes)):
            raise ParameterError("order must be a sequence of part ids, not a single string")
        order = tuple(order)
        if len(set(order)) != len(order):
            raise ParameterError(f"order lists a part more than once: {order}")
        self._order = order

    @property
    def order(self) -> tuple[Hashable, ...]:
        return self._order

    @property
    def part_ids(self) -> tuple[Hashable, ...]:
        return self._ids

    @property
    def belief(self) -> np.ndarray:
        """(K,) current posterior in the order of :attr:`part_ids` (a copy)."""
        return self._belief.copy()

    # -- stepping ------------------------------------------------------------------------------
    def update(
        self,
        ee_position: Any,
        ee_velocity: Any,
        part_positions: Mapping[Hashable, Any],
        *,
        order: Sequence[Hashable] | None = None,
    ) -> IntentEstimate:
        """One Bayes step (eq. 4.21) with the current candidates; see the class docstring."""
        x, v = ee_position, ee_velocity
        if (_KERNEL_OK and type(x) is np.ndarray and type(v) is np.ndarray
                and (type(part_positions) is dict or type(part_positions) is CandidatePositions) and x.dtype == _F64 and v.dtype == _F64 and x.ndim == 1 and x.shape == v.shape
                and 0 < x.size <= 128 and 0 < len(part_positions) <= 128):
            # the common case, compiled (same float operations); non-finite or odd input takes
            # the general path below, which validates and names the field
            est = self._update_compiled(x, v, part_positions, order)
            if est is not None:
                return est
        elif _KERNEL_OK is None and _kernel_available():
            return self.update(ee_position, ee_velocity, part_positions, order=order)
        return self._update_general(ee_position, ee_velocity, part_positions, order)

    def _update_compiled(self, x: np.ndarray, v: np.ndarray, part_positions: dict,
                         order: Sequence[Hashable] | None) -> IntentEstimate | None:
        """The update of :meth:`_update_general` through the kernel; None (and no state
        changed) where the general path must decide (non-finite or malformed input)."""
        if type(part_positions) is CandidatePositions:  # stacked (and checked) once
            ids, pos = part_positions.ids, part_positions.positions
        else:
            ids = tuple(part_positions)
            try:
                pos = np.array(list(part_positions.values()), dtype=float)
            except (ValueError, TypeError):
                return None
        k = len(ids)
        n = x.size
        if pos.ndim != 2 or pos.shape[1] != n:  # odd shapes: the general path reshapes or names them
            return None
        vv = float(v.dot(v))  # ndarray.dot: the BLAS product of `@`, with less dispatch
        if not math.isfinite(vv):
            return None
        saved = self._order, self._ids, self._belief
        if order is not None:
            self.set_order(order)
        if ids != self._ids:
            self._reconcile(ids)
        if self._trans_key != (ids, self._order):  # rebuilt only when parts or order change
            self._trans = transition_matrix(ids, self.config, self._order)
            self._trans_key = (ids, self._order)
        predicted = self._belief.dot(self._trans)
        cfg = self.config
        rel = pos - x  # (K, n) towards each part
        speed = math.sqrt(vv)
        align = speed > 0.0 and cfg.alignment_concentration > 0.0
        if align:  # the terms of intent_log_likelihood, in its order
            cos_raw = rel.dot(v / speed)
            gain = cfg.alignment_concentration * (speed**2 / (speed**2 + self._speed_threshold2))
        else:
            cos_raw, gain = predicted, 0.0
        buf = np.empty((4, max(k, n)))
        loglik, lik, post = buf[0, :k], buf[1, :k], buf[2, :k]
        best, entropy = _intent_kernel(rel, cos_raw, align, cfg.distance_scale, gain, self._near_radius2,
                                       predicted, loglik, lik, post, buf[3])
        if best < 0:  # a non-finite distance: x or a part position is NaN/inf
            self._order, self._ids, self._belief = saved
            return None
        self.prior = predicted
        self.likelihood = lik
        post.setflags(write=False)  # the estimate's array; the belief is replaced, never written, by updates
        self._belief = post
        self.n_updates += 1
        est = _new_estimate()  # the dataclass's fields, without its frozen __init__'s per-field setattr
        est.__dict__.update(target=ids[best], confidence=float(post[best]), entropy=entropy, part_ids=ids,
                            probabilities=post)
        return est

    def _update_general(self, ee_position: Any, ee_velocity: Any, part_positions: Mapping[Hashable, Any],
                        order: Sequence[Hashable] | None) -> IntentEstimate:
        x = _vector("ee_position", ee_position)
        v = _vector("ee_velocity", ee_velocity, x.size)
        if not isinstance(part_positions, Mapping):
            raise ParameterError(
                f"part_positions must be a mapping part id -> position, got {type(part_positions).__name__}"
            )
        ids = tuple(part_positions)
        try:
            pos = np.array([part_positions[pid] for pid in ids], dtype=float).reshape(len(ids), -1)
            ok = pos.shape[1] == x.size and bool(np.isfinite(pos).all())
        except (ValueError, TypeError):
            ok = False
        if not ok:  # find the offending part for the message
            for pid in ids:
                _vector(f"part_positions[{pid!r}]", part_positions[pid], x.size)
        if order is not None:
            self.set_order(order)
        self._reconcile(ids)
        if not ids:
            self.prior = np.zeros(0)
            self.likelihood = np.zeros(0)
            self.n_updates += 1
            return self.estimate()
        loglik = intent_log_likelihood(x, v, pos, self.config)
        if self._trans_key != (ids, self._order):  # rebuilt only when parts or order change
            self._trans = transition_matrix(ids, self.config, self._order)
            self._trans_key = (ids, self._order)
        trans = self._trans
        self.prior = self._belief @ trans
        lik = np.exp(loglik - loglik.max())
        self.likelihood = lik / lik.sum()
        self._belief = bayes_filter_step(self._belief, trans, loglik)
        self.n_updates += 1
        return self.estimate()

    def _reconcile(self, ids: tuple[Hashable, ...]) -> None:
        """Carry the belief over to a new candidate set (drop vanished, add appeared parts)."""
        if ids == self._ids:  # checked when they were set
            return
        if len(set(ids)) != len(ids):
            raise ParameterError(f"part_positions has duplicate ids: {ids}")
        old = dict(zip(self._ids, self._belief))
        kept = np.array([old.get(pid, 0.0) for pid in ids])
        is_new = np.array([pid not in old for pid in ids], dtype=bool)
        k = len(ids)
        if k == 0:
            belief = np.zeros(0)
        elif kept.sum() <= 0:
            belief = np.full(k, 1.0 / k)  # nothing carried over (first update, or all mass left)
        else:
            n_new = int(is_new.sum())
            belief = kept / kept.sum() * (1.0 - n_new / k)
            belief[is_new] = 1.0 / k
        self._ids, self._belief = ids, belief

    # -- read-out ------------------------------------------------------------------------------
    def estimate(self) -> IntentEstimate:
        p = self._belief.copy()
        p.setflags(write=False)
        if p.size == 0:
            return IntentEstimate(None, 0.0, 0.0, (), p)
        i = int(np.argmax(p))
        return IntentEstimate(self._ids[i], float(p[i]), shannon_entropy(p), self._ids, p)
