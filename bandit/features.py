"""Context features of the two bandits from a :class:`TaskSnapshot` (thesis 4.3.4, 4.3.5).

Every feature is dimensionless and lies in a declared range ([0, 1], or [-1, 1] for the
signed progress features). Inputs are validated: a NaN or infinite value in a snapshot field
that a feature needs raises :class:`FeatureError` naming that field (the recommender then
falls back to the base parameters, thesis 4.4.3). Values outside their physical range (a
workspace margin of 1.3, a negative entropy, a negative plan cost difference) are clipped into
the feature's range and reported in ``FeatureVector.clipped``.

Documented fallbacks (no error): without a target (no ``target_pose`` and no pose of the
``target`` part) ``dist_n = 1`` and ``prog_n = 0``; without a target orientation
``orient_err_n = 0``; without an intent belief ``intent_conf = intent_entropy_n = 0``.

Filters: raw features are low-pass filtered with exponential filters, y <- y + (1 -
exp(-dt / tau)) (raw - y), tau from the config (0 = unfiltered); the first sample, and the first
after a gap longer than ``stale_after``, initialises the filter. A snapshot with the same time
as the previous one returns the previous features unchanged (so calling with the same snapshot
from ``decide`` and ``observe`` counts once); a time going backwards is an error.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from teleonudge.models.config import ParameterError
from teleonudge.models.vocabulary import TaskSnapshot

from .config import DynamicConfig, InfoConfig

__all__ = [
    "FeatureError",
    "FeatureVector",
    "ExponentialFilterBank",
    "DynamicFeatures",
    "InfoFeatures",
    "target_position",
    "ema_step",
]

#: Declared range of every feature (the recommender tests check all outputs against these).
FEATURE_RANGES: dict[str, tuple[float, float]] = {
    "prog_n": (-1.0, 1.0),
    "prog_dot_n": (-1.0, 1.0),
}


def feature_range(name: str) -> tuple[float, float]:
    return FEATURE_RANGES.get(name, (0.0, 1.0))


class FeatureError(ParameterError):
    """A snapshot field needed for a feature is NaN/inf or malformed (the message names it)."""


@dataclasses.dataclass(frozen=True)
class FeatureVector:
    """A context vector ``x`` in the configured feature order, with the named values, the
    features that had to be clipped into range, and notes on fallbacks used."""

    names: tuple[str, ...]
    x: np.ndarray
    clipped: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()

    def __getitem__(self, name: str) -> float:
        return float(self.x[self.names.index(name)])

    def as_dict(self) -> dict[str, float]:
        return dict(zip(self.names, self.x.tolist()))  # tolist: the same Python floats


def ema_step(previous: float, raw: float, dt: float, tau: float) -> float:
    """One exponential-filter step (functional core of the filter bank)."""
    if tau <= 0.0:
        return raw
    alpha = 1.0 - math.exp(-dt / tau)
    return previous + alpha * (raw - previous)


class ExponentialFilterBank:
    """Named exponential filters sharing one clock."""

    def __init__(self, taus: Mapping[str, float], stale_after: float) -> None:
        self.taus = dict(taus)
        self.stale_after = float(stale_after)
        self.state: dict[str, float] = {}
        self.t_last: float | None = None

    def reset(self) -> None:
        self.state.clear()
        self.t_last = None

    def step(self, raw: Mapping[str, float], t: float) -> dict[str, float]:
        if self.t_last is not None and t - self.t_last > self.stale_after:
            self.reset()
        dt = 0.0 if self.t_last is None else t - self.t_last
        out = {}
        state, taus = self.state, self.taus
        for name, value in raw.items():
            prev = state.get(name)
            out[name] = value if prev is None else ema_step(prev, value, dt, taus.get(name, 0.0))
        state.update(out)
        self.t_last = t
        return out


def _finite(name: str, value: Any) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if not np.isfinite(a).all():
        raise FeatureError(f"TaskSnapshot.{name} has non-finite values {np.asarray(a).tolist()}")
    return a


def _as_is(name: str, value: Any) -> Any:
    """:func:`_finite` for a snapshot already checked finite (its arrays are float64)."""
    return value


def target_position(snapshot: TaskSnapshot, finite: bool = False) -> np.ndarray | None:
    """The current target position in {W} [m]: ``target_pose[:3]``, else the pose of the
    ``target`` part, else ``None``. ``finite``: the snapshot is known to hold no NaN/inf."""
    check = _as_is if finite else _finite
    if snapshot.target_pose is not None:
        return check("target_pose", snapshot.target_pose)[:3]
    if snapshot.target is not None and snapshot.target in snapshot.object_poses:
        return check(f"object_poses[{snapshot.target}]", snapshot.object_poses[snapshot.target])[:3]
    return None


def _norm(a: np.ndarray) -> float:
    """The Euclidean norm of a float 1-D array as numpy's norm computes it: sqrt(a.dot(a))."""
    return math.sqrt(a.dot(a))


def _clip(name: str, value: float, clipped: list[str]) -> float:
    lo, hi = feature_range(name)
    if value < lo or value > hi:
        clipped.append(name)
        return min(max(value, lo), hi)
    return value


class _Extractor:
    names: tuple[str, ...]

    def __init__(self, names: tuple[str, ...], taus: Mapping[str, float], stale_after: float) -> None:
        self.names = tuple(names)
        self.filters = ExponentialFilterBank(taus, stale_after)
        self._last: FeatureVector | None = None
        self._t: float | None = None

    def reset(self) -> None:
        self.filters.reset()
        self._last = None
        self._t = None

    def _check_time(self, t: float) -> bool:
        """True if ``t`` is new; False for a repeat of the last time."""
        if self._t is not None:
            if t < self._t:
                raise FeatureError(f"TaskSnapshot.t = {t} went backwards (previous {self._t})")
            if t == self._t:
                return False
        return True

    def _finish(self, raw: dict[str, float], t: float, clipped: list[str], notes: list[str],
                unfiltered: Mapping[str, float]) -> FeatureVector:
        filtered = self.filters.step(raw, t)
        filtered.update(unfiltered)
        filtered["bias"] = 1.0
        x = np.array([filtered[n] for n in self.names], dtype=float)
        fv = FeatureVector(self.names, x, tuple(dict.fromkeys(clipped)), tuple(notes))
        self._last, self._t = fv, t
        return fv


class DynamicFeatures(_Extractor):
    """dist_n, prog_n, prog_dot_n, reachability, room_handle, effort_n (thesis 4.3.4).

    * dist_n = min(1, ||x_ee - x_target|| / d_r^max)
    * prog_n: speed towards the target, v_ee . u_target / speed_scale, in [-1, 1], filtered
    * prog_dot_n: rate of change of the filtered prog_n / progress_rate_scale, in [-1, 1], filtered
    * reachability = min(1, margin * handle_radius * s_ws / max(dist, min_distance)): the robot
      travel the remaining handle travel buys at the current workspace scaling, relative to
      the distance still to go (1 = reachable without clutching)
    * room_handle = the snapshot's handle workspace margin (0 at the limit, 1 at the centre)
    * effort_n = min(1, ||f_hap|| / f^max) with f_hap the operator's force on the handle
    """

    def __init__(self, config: DynamicConfig, stale_after: float) -> None:
        super().__init__(config.features, config.filters, stale_after)
        self.config = config
        self._prog_f: float | None = None

    def reset(self) -> None:
        super().reset()
        self._prog_f = None

    def update(self, snapshot: TaskSnapshot, workspace_scale: float, *, finite: bool = False) -> FeatureVector:
        """``finite``: the caller checked the snapshot for NaN/inf (skip the per-field checks)."""
        t = float(snapshot.t)
        if not self._check_time(t):
            assert self._last is not None
            return self._last
        sc = self.config.scales
        clipped: list[str] = []
        notes: list[str] = []
        check = _as_is if finite else _finite
        ee = check("ee_position", snapshot.ee_position)
        v = check("ee_twist", snapshot.ee_twist)[:3]
        f_hap = check("handle_wrench", snapshot.handle_wrench)[:3]
        margin = float(check("handle_workspace_margin", snapshot.handle_workspace_margin))
        room = _clip("room_handle", margin, clipped)
        tgt = target_position(snapshot, finite)
        if tgt is None:
            notes.append("no target: dist_n = 1, prog_n = 0")
            dist = math.inf
            prog = 0.0
        else:
            delta = tgt - ee
            dist = _norm(delta)
            prog = 0.0 if dist < sc.min_distance else float(v.dot(delta)) / (dist * sc.speed_scale)
        dist_n = 1.0 if not math.isfinite(dist) else min(1.0, dist / sc.saturation_distance)
        prog = min(max(prog, -1.0), 1.0)
        reach = 1.0 if not math.isfinite(dist) else min(1.0, room * sc.handle_radius * workspace_scale / max(dist, sc.min_distance))
        effort = min(1.0, _norm(f_hap) / sc.effort_saturation)
        # prog_dot_n from the filtered progress (its own filter is applied in _finish)
        if self.filters.t_last is not None and t - self.filters.t_last > self.filters.stale_after:
            self._prog_f = None
        tau = self.config.filters.get("prog_n", 0.0)
        dt = 0.0 if self.filters.t_last is None else t - self.filters.t_last
        prev = self._prog_f
        prog_f = prog if prev is None else ema_step(prev, prog, dt, tau)
        rate = 0.0 if prev is None or dt <= 0 else (prog_f - prev) / dt / sc.progress_rate_scale
        self._prog_f = prog_f
        raw = {
            "dist_n": dist_n,
            "prog_n": prog,
            "prog_dot_n": min(max(rate, -1.0), 1.0),
            "reachability": reach,
            "room_handle": room,
            "effort_n": effort,
        }
        return self._finish(raw, t, clipped, notes, {})

    def reward_inputs(self) -> dict[str, float]:
        """The filtered prog_n, prog_dot_n, effort_n of the last update (eq. 4.33 inputs)."""
        st = self.filters.state
        return {k: float(st.get(k, 0.0)) for k in ("prog_n", "prog_dot_n", "effort_n")}


def _quat_angle(q1: np.ndarray, q2: np.ndarray, field: str) -> float:
    n1, n2 = _norm(q1), _norm(q2)
    if n1 < 1e-9 or n2 < 1e-9:
        raise FeatureError(f"TaskSnapshot.{field} is not a unit quaternion (norm {min(n1, n2):.3g})")
    c = abs(float(q1.dot(q2))) / (n1 * n2)
    return 2.0 * math.acos(min(1.0, c))


#: (modality, its remaining-budget feature)
_BUDGET_FEATURES: tuple[tuple[str, str], ...] = tuple((m, f"budget_{m}_n") for m in ("visual", "audio"))


class InfoFeatures(_Extractor):
    """The informational bandit's context (thesis 4.3.5); see ``INFO_FEATURES`` in config."""

    def __init__(self, config: InfoConfig, stale_after: float) -> None:
        super().__init__(config.features, config.filters, stale_after)
        self.config = config
        self.intent_map: str | None = None  # the MAP intent of the last update

    def update(
        self,
        snapshot: TaskSnapshot,
        budget_fraction: Mapping[str, float],
        cue_load: float,
        c_max: float,
        *,
        finite: bool = False,
    ) -> FeatureVector:
        """``budget_fraction``: modality -> remaining / capacity; ``cue_load``: total cost of
        the cues active now; ``c_max``: the phase's maximum."""
        t = float(snapshot.t)
        if not self._check_time(t):
            assert self._last is not None
            return self._last
        sc = self.config.scales
        clipped: list[str] = []
        notes: list[str] = []
        check = _as_is if finite else _finite
        v = check("ee_twist", snapshot.ee_twist)[:3]
        w = check("contact_wrench", snapshot.contact_wrench)
        ee = check("ee_position", snapshot.ee_position)
        margin = float(check("handle_workspace_margin", snapshot.handle_workspace_margin))
        entropy = float(check("intent_entropy", snapshot.intent_entropy))
        subopt = float(check("suboptimality", snapshot.suboptimality))
        tgt = target_position(snapshot, finite)
        if tgt is None:
            notes.append("no target: dist_n = 1")
            dist_n = 1.0
        else:
            dist_n = min(1.0, _norm(tgt - ee) / sc.distance)
        if snapshot.target_pose is not None:
            q_ee = check("ee_orientation", snapshot.ee_orientation)
            ang = _quat_angle(q_ee, np.asarray(snapshot.target_pose[3:], float), "target_pose[3:]")
            orient = ang / math.pi
        else:
            notes.append("no target orientation: orient_err_n = 0")
            orient = 0.0
        intent = dict(snapshot.intent)
        if intent:
            best = max(intent, key=lambda k: (intent[k], k))
            conf = float(intent[best])
            n = len(intent)
            ent_n = _clip("intent_entropy_n", entropy / math.log(n), clipped) if n >= 2 else 0.0
        else:
            notes.append("no intent belief: intent_conf = intent_entropy_n = 0")
            best, conf, ent_n = None, 0.0, 0.0
        unfiltered = {
            "dist_n": dist_n,
            "orient_err_n": _clip("orient_err_n", orient, clipped),
            "handle_margin": _clip("handle_margin", margin, clipped),
            "intent_conf": conf,
            "intent_entropy_n": ent_n,
            "intent_is_planner": float(best is not None and best == snapshot.planner_next),
            "intent_admissible": float(bool(snapshot.intent_admissible)),
            "has_planner_next": float(snapshot.planner_next is not None),
            "suboptimality_n": _clip("suboptimality_n", subopt / sc.suboptimality, clipped),
            "cue_load_n": min(1.0, max(0.0, cue_load) / c_max),
        }
        for m, key in _BUDGET_FEATURES:
            unfiltered[key] = _clip(key, float(budget_fraction.get(m, 1.0)), clipped)
        raw = {
            "speed_n": min(1.0, _norm(v) / sc.speed),
            "force_n": min(1.0, _norm(w[:3]) / sc.force),
            "torque_n": min(1.0, _norm(w[3:]) / sc.torque),
        }
        fv = self._finish(raw, t, clipped, notes, unfiltered)
        self.intent_map = best
        return fv
