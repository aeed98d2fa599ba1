"""Synthetic environments for testing and benchmarking the bandits (until the simulated
world of the studies produces real logs).

* :class:`LinearPayoffProblem` — contexts x ~ N(0, I) (optionally with a constant first
  feature), rewards r = x^T theta_a + N(0, sigma^2): the textbook linear contextual bandit,
  with known expected rewards for exact (pseudo-)regret.
* :class:`ReachingWorld` — a toy, clock-free point-mass teleoperation world that turns
  :class:`AssistParams` into motion: a simulated operator moves the handle towards the
  current target with a bounded hand speed and tremor; workspace scaling maps handle to robot
  motion (faster far away, tremor amplified near the target), guidance pulls the end effector
  towards the target within a capture radius, resistance damps tremor but costs handle force;
  the handle drifts to its workspace limit and the operator clutches (re-centres, no
  progress) there. It emits :class:`TaskSnapshot`\\ s for the recommenders and reaches the
  target's "grasp" when within tolerance, then moves on to the next part.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from teleonudge.models.config import ParameterError
from teleonudge.models.vocabulary import AssistParams, Nudge, Outcome, TaskEvent, TaskSnapshot

__all__ = ["LinearPayoffProblem", "ReachingWorld", "ReachingWorldParams"]


class LinearPayoffProblem:
    """r = x^T theta_a + N(0, noise^2), theta_a ~ N(0, I / d), x ~ N(0, I) (first entry 1 when
    ``bias``)."""

    def __init__(self, d: int, K: int, noise: float, rng: np.random.Generator, bias: bool = True) -> None:
        if d < 1 or K < 2:
            raise ParameterError(f"need d >= 1 and K >= 2, got d={d}, K={K}")
        self.d, self.K, self.noise, self.bias = d, K, float(noise), bias
        self.rng = rng
        self.theta = rng.standard_normal((K, d)) / math.sqrt(d)

    def context(self) -> np.ndarray:
        x = self.rng.standard_normal(self.d)
        if self.bias:
            x[0] = 1.0
        return x

    def expected(self, x: np.ndarray) -> np.ndarray:
        """E[r | x, a] for every a, (K,)."""
        return self.theta @ x

    def reward(self, x: np.ndarray, a: int) -> float:
        return float(self.theta[a] @ x + self.noise * self.rng.standard_normal())


@dataclasses.dataclass(frozen=True)
class ReachingWorldParams:
    dt: float = 0.1  # simulation step [s]
    hand_speed: float = 0.12  # operator's maximal handle speed [m/s]
    hand_gain: float = 2.0  # operator's handle-velocity gain towards the target [1/s]
    tremor: float = 0.03  # handle velocity noise std [m/s]
    guidance_gain: float = 1.5  # guidance velocity per unit s_g and metre of error [1/s]
    guidance_radius: float = 0.12  # guidance acts within this distance [m]
    resistance_force: float = 40.0  # handle force per unit s_hap and m/s of handle speed [N s/m]
    handle_radius: float = 0.08  # handle workspace radius [m]
    tolerance: float = 0.015  # target reached within [m]
    align_distance: float = 0.06  # phase "align" below this distance [m]


class ReachingWorld:
    """A toy world for closed-loop tests (module docstring). ``step(nudge)`` advances one
    decision period and returns the :class:`Outcome` for the recommender."""

    def __init__(self, rng: np.random.Generator, params: ReachingWorldParams | None = None,
                 n_parts: int = 4, decision_period: float = 0.5) -> None:
        self.p = params or ReachingWorldParams()
        self.rng = rng
        self.decision_period = decision_period
        self.parts = {f"part{i}": rng.uniform([0.2, -0.3, 0.05], [0.7, 0.3, 0.15]) for i in range(n_parts)}
        self.order = list(self.parts)
        self.t = 0.0
        self.ee = np.array([0.45, 0.0, 0.3])
        self.v = np.zeros(3)
        self.handle = np.zeros(3)
        self.force = np.zeros(3)
        self.assist = AssistParams.base()
        self.placed: set[str] = set()
        self.k = 0
        self.clutching = 0
        self.events: list[TaskEvent] = []

    @property
    def target(self) -> str | None:
        return self.order[self.k] if self.k < len(self.order) else None

    def snapshot(self) -> TaskSnapshot:
        tgt = self.target
        tpos = self.parts[tgt] if tgt else self.ee
        dist = float(np.linalg.norm(tpos - self.ee))
        phase = "align" if dist < self.p.align_distance else "approach"
        margin = max(0.0, 1.0 - float(np.linalg.norm(self.handle)) / self.p.handle_radius)
        intent = {n: 0.1 / max(1, len(self.order) - 1) for n in self.order}
        if tgt:
            intent[tgt] = 0.9 if len(self.order) > 1 else 1.0
        s = sum(intent.values())
        intent = {k: v / s for k, v in intent.items()}
        ent = -sum(v * math.log(v) for v in intent.values() if v > 0)
        return TaskSnapshot(
            t=self.t, task="gearbox", phase=phase, ee_position=self.ee,
            ee_twist=np.concatenate([self.v, np.zeros(3)]), handle_position=self.handle,
            handle_wrench=np.concatenate([self.force, np.zeros(3)]), handle_workspace_margin=margin,
            object_poses={n: np.concatenate([p, [1.0, 0, 0, 0]]) for n, p in self.parts.items() if n not in self.placed},
            placed=frozenset(self.placed), target=tgt,
            target_pose=np.concatenate([tpos, [1.0, 0, 0, 0]]) if tgt else None,
            intent=intent, intent_entropy=ent, planner_next=tgt, intent_admissible=True,
            assist=self.assist,
            global_state="engaged" if tgt else "idle",
        )

    def _substep(self) -> None:
        p, dt = self.p, self.p.dt
        tgt = self.target
        if tgt is None:
            self.v[:] = 0.0
            return
        a = self.assist
        err = self.parts[tgt] - self.ee
        dist = float(np.linalg.norm(err))
        if self.clutching > 0:  # re-centring the handle: no robot motion
            self.clutching -= 1
            self.handle *= 0.3
            self.v[:] = 0.0
            self.force[:] = 0.0
            return
        s_ws = a.workspace_scale
        want = p.hand_gain * err / s_ws  # handle velocity that would close the error
        n = float(np.linalg.norm(want))
        if n > p.hand_speed:
            want *= p.hand_speed / n
        tremor = p.tremor * self.rng.standard_normal(3) / (1.0 + 1.5 * a.haptic_resistance_scale)
        hand_v = (want + tremor) / (1.0 + 0.3 * a.haptic_resistance_scale)
        v = s_ws * hand_v
        if dist < p.guidance_radius:
            v = v + a.guidance_scale * p.guidance_gain * err
        self.force = p.resistance_force * a.haptic_resistance_scale * hand_v + 5.0 * tremor
        self.ee = self.ee + v * dt
        self.v = v
        self.handle = self.handle + hand_v * dt
        if float(np.linalg.norm(self.handle)) > p.handle_radius:
            self.clutching = 3
        if float(np.linalg.norm(self.parts[tgt] - self.ee)) < p.tolerance:
            self.events.append(TaskEvent.grasp)
            self.placed.add(tgt)
            self.k += 1
            if self.target is None:
                self.events.append(TaskEvent.success)

    def step(self, nudge: Nudge) -> Outcome:
        if nudge.assist is not None:
            self.assist = nudge.assist
        self.events = []
        t0 = self.t
        for _ in range(max(1, round(self.decision_period / self.p.dt))):
            self._substep()
            self.t = round(self.t + self.p.dt, 9)
        done = self.target is None
        return Outcome(decision_time=t0, nudge=nudge, snapshot=self.snapshot(), events=tuple(self.events),
                       trial_done=done, success=True if done else None)
