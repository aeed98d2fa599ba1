"""The hand-crafted deterministic policy of thesis 4.3.3 ("Initialization from a
deterministic policy"), as choosers for the two channels.

Dynamic rules, in order (the first whose action exists in the phase and is allowed wins,
else ``hold``):

1. high effort at the handle            -> ``resistance_down`` (then ``guidance_down``)
2. fast near an obstacle or the target  -> ``resistance_up``
3. handle near its limit, target far    -> ``workspace_up``
4. near the target                      -> ``guidance_up``
5. far from the target, resistance on   -> ``resistance_down``

Informational rules, in order (the first feasible cue wins, else no cue):

1. confident intent on an inadmissible part -> ``admissible_warning``
2. confident admissible intent that is not the planner's part and costs a detour
                                            -> ``target_highlight``
3. high contact force / torque              -> ``force_warning`` / ``torque_warning``
4. high speed                               -> ``speed_warning``
5. handle near its workspace limit          -> ``clutch``
6. near the target but misaligned           -> ``alignment_rotational``; near and not yet
   there                                    -> ``alignment_linear``; far -> ``distance``

With ``heuristic.exploration`` = epsilon > 0 the policy takes a uniformly random allowed
action (dynamic) or a uniformly random feasible cue or none (informational) with probability
epsilon, and logs the exact mixture propensities, so its logs support off-policy evaluation.
With epsilon = 0 it is deterministic (propensity 1), which is enough for a prior (eq. 4.32).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from teleonudge.models.vocabulary import Cue, TaskSnapshot

from .config import BanditConfig, DynamicAction
from .features import FeatureVector, target_position

__all__ = ["HeuristicDynamicChooser", "HeuristicInfoChooser", "nearest_obstacle_distance"]


def nearest_obstacle_distance(snapshot: TaskSnapshot) -> float:
    """Distance [m] from the end effector to the nearest object that is neither grasped nor
    the target (inf when there is none)."""
    ee = np.asarray(snapshot.ee_position, float)
    tgt = target_position(snapshot)
    best = math.inf
    for name, pose in snapshot.object_poses.items():
        if name == snapshot.grasped or name == snapshot.target:
            continue
        p = np.asarray(pose[:3], float)
        if tgt is not None and np.allclose(p, tgt):
            continue
        d = float(np.linalg.norm(p - ee))
        if math.isfinite(d):
            best = min(best, d)
    return best


def _get(fv: FeatureVector, name: str, default: float) -> float:
    return fv[name] if name in fv.names else default


class _Explorer:
    def __init__(self, config: BanditConfig, rng: np.random.Generator) -> None:
        self.h = config.heuristic
        self.warning_level = config.info.reward.warning_level
        self.rng = rng

    def _mix(self, rule: int | None, options: np.ndarray, with_none: bool) -> tuple[int | None, np.ndarray, float]:
        """Epsilon-mixture around the rule's choice; returns (choice, P over options, P(none))."""
        eps = self.h.exploration
        n = int(options.sum()) + (1 if with_none else 0)
        p = np.zeros(options.size)
        p_none = 0.0
        if rule is None:
            p_none = 1.0 - eps
        else:
            p[rule] = 1.0 - eps
        if eps > 0 and n > 0:
            p[options] += eps / n
            if with_none:
                p_none += eps / n
        choice = rule
        if eps > 0 and self.rng.random() < eps:
            idx = list(np.flatnonzero(options)) + ([None] if with_none else [])
            choice = idx[int(self.rng.integers(len(idx)))]
            choice = None if choice is None else int(choice)
        return choice, p, p_none


class HeuristicDynamicChooser(_Explorer):
    name = "heuristic"

    def rule(self, phase: str, fv: FeatureVector, snapshot: TaskSnapshot) -> list[str]:
        """The rule's preference list of action names for this situation."""
        h = self.h
        dist = _get(fv, "dist_n", 1.0)
        speed = max(abs(_get(fv, "prog_n", 0.0)), 0.0)
        near_obstacle = nearest_obstacle_distance(snapshot) < h.obstacle_distance
        prefs: list[str] = []
        if _get(fv, "effort_n", 0.0) > h.high_effort:
            prefs += ["resistance_down", "guidance_down"]
        if speed > h.high_speed and (near_obstacle or dist < h.near_target):
            prefs.append("resistance_up")
        if _get(fv, "room_handle", 1.0) < h.low_room and dist > h.near_target:
            prefs.append("workspace_up")
        if dist < h.near_target:
            prefs.append("guidance_up")
        elif snapshot.assist is not None and snapshot.assist.haptic_resistance_scale > 0:
            prefs.append("resistance_down")
        return prefs

    def choose(self, phase: str, features: FeatureVector, snapshot: TaskSnapshot,
               actions: tuple[DynamicAction, ...], allowed: np.ndarray) -> tuple[int, np.ndarray, dict[str, Any]]:
        names = [a.name for a in actions]
        hold = next(i for i, a in enumerate(actions) if not a.groups)
        prefs = self.rule(phase, features, snapshot)
        rule = hold
        for name in prefs:
            if name in names and allowed[names.index(name)]:
                rule = names.index(name)
                break
        choice, p, _ = self._mix(rule, allowed, with_none=False)
        assert choice is not None
        return choice, p, {"rule": names[rule], "preferences": prefs}

    def learn(self, phase: str, action: int, x: np.ndarray, reward: float) -> None:
        """The heuristic does not learn."""


class HeuristicInfoChooser(_Explorer):
    name = "heuristic"

    def rule(self, phase: str, fv: FeatureVector, snapshot: TaskSnapshot) -> list[Cue]:
        h = self.h
        level = self.warning_level
        confident = _get(fv, "intent_conf", 0.0) > h.confident and _get(fv, "intent_entropy_n", 1.0) < h.max_entropy_n
        prefs: list[Cue] = []
        if confident and not snapshot.intent_admissible:
            prefs.append(Cue.admissible_warning)
        if (confident and snapshot.intent_admissible and snapshot.planner_next is not None
                and _get(fv, "intent_is_planner", 1.0) < 0.5 and _get(fv, "suboptimality_n", 0.0) > h.suboptimal):
            prefs.append(Cue.target_highlight)
        if _get(fv, "force_n", 0.0) > level:
            prefs.append(Cue.force_warning)
        if _get(fv, "torque_n", 0.0) > level:
            prefs.append(Cue.torque_warning)
        if _get(fv, "speed_n", 0.0) > h.high_speed:
            prefs.append(Cue.speed_warning)
        if _get(fv, "handle_margin", 1.0) < h.low_room:
            prefs.append(Cue.clutch)
        dist = _get(fv, "dist_n", 1.0)
        if dist < h.near_target:
            if _get(fv, "orient_err_n", 0.0) > h.misaligned:
                prefs.append(Cue.alignment_rotational)
            prefs.append(Cue.alignment_linear)
        else:
            prefs.append(Cue.distance)
        return prefs

    def choose(self, phase, features, snapshot, cues, feasible, score):
        prefs = self.rule(phase, features, snapshot)
        rule = None
        for c in prefs:
            if c in cues and feasible[cues.index(c)]:
                rule = cues.index(c)
                break
        choice, p, p_none = self._mix(rule, feasible, with_none=True)
        return choice, p, p_none, {"rule": None if rule is None else cues[rule].value,
                                   "preferences": [c.value for c in prefs]}

    def learn(self, phase, cue, x, reward):
        """The heuristic does not learn."""
