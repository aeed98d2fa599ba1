"""Task coordination (thesis 4.3.2): intent + planner -> target, warnings, placed set, and the
:class:`~teleonudge.models.vocabulary.TaskSnapshot` a recommender sees.

At every :meth:`TaskCoordinator.update` (10 Hz, the distribution rate) the coordinator

1. updates the intent filter (:class:`~teleonudge.follower.intent.IntentFilter`, eq. 4.21)
   with the end-effector (tool point) position and velocity and the candidate positions;
2. **selects the target** from the inferred intent o_hat and the planner's recommendation k*:
   the intent when it is confident (entropy <= ``max_entropy`` and pi(o_hat) >=
   ``min_confidence``) and admissible, else k*; the *active* target only changes once a new
   candidate has stayed the candidate for ``dwell_time`` seconds;
3. flags a **hard warning** when the intent is confident and inadmissible, and a **soft
   suggestion** when it is admissible but differs from k* by more than ``suggestion_threshold``
   metres of plan cost (planner suboptimality);
4. **updates the placed set** from task events (a completed insertion, a part released at its
   place pose seen by perception) and re-plans;
5. (pick and place) **sets lost parts aside**: a part perceived off the table (below its top by
   more than ``lost_below_table``), with its pick pose outside the robot's reachable workspace
   box, or tipped over (its axis more than ``lost_tilt_deg`` from vertical: a top-down pick
   cannot grasp it) is *lost* — never a candidate, never the target, logged once as "part X lost
   (...): experimenter must restore it" (thesis 5.1.2/5.1.3: the experimenter repositions
   dropped parts); once perceived graspable again it is restored. When parts remain but none is
   admissible and not lost, :attr:`CoordinatorState.end_reason` says why (the runtime may end
   the trial on it).

Tasks: ``insertion`` — candidates are the holes of the receptacle (the operator "intends" the
hole it moves towards); the admissible one is the hole of the peg in the gripper; the target
pose is the TCP pose with the peg at full depth in that hole; one part at a time, so the
planner is trivial. ``gearbox``/``training`` — candidates are the unplaced parts at their
perceived poses (else where the layout put them), the planner of
:mod:`teleonudge.models.planner` (over the trial's layout) gives k*, admissibility and
suboptimality; the target is the pick pose of the active part (at its perceived pose), or its
place pose once grasped; :attr:`CoordinatorState.pick_tool` / ``place_tool`` are both TCP
positions of the target part (what a simulated operator's pick-and-place phases refer to).
Geometry per task: gearbox pick = part pose + grasp height, place =
:meth:`~teleonudge.models.tasks.GearboxTask.place_position`, placed = perceived within
``place_tolerance`` of the assembled pose; training pick = cube centre (TCP at half the edge
above the cube's bottom), place = its slot of
:meth:`~teleonudge.models.tasks.TrainingTask.place_positions`, placed = resting (bottom within
``place_tolerance`` of the table) inside the target area.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from teleonudge.models import geometry as G
from teleonudge.models.config import ParameterError, load_section, packaged_config_path, require_nonnegative, require_positive, require_range
from teleonudge.models.robot import top_down_rotation
from teleonudge.models.vocabulary import AssistParams, Nudge, TaskSnapshot

__all__ = ["CoordinatorConfig", "CoordinatorState", "TaskCoordinator"]


@dataclasses.dataclass(frozen=True)
class CoordinatorConfig:
    """``[coordinator]`` of ``configs/plant/runtime.toml``."""

    dwell_time: float = 0.5  # [s] a new target must stay dominant this long
    max_entropy: float = 0.6  # [nats] intent counts as confident below this ...
    min_confidence: float = 0.7  # ... and with pi(o_hat) at least this
    suggestion_threshold: float = 0.05  # [m] plan-cost difference for a soft suggestion
    place_tolerance: float = 0.01  # [m] a part this close to its place pose counts as placed
    insertion_depth: float = 0.015  # [m] peg tip this far below the hole mouth = inserted
    insertion_lateral: float = 0.003  # [m] ... and this close to the hole axis
    lost_below_table: float = 0.02  # [m] a part's frame this far below the table top fell off it
    lost_tilt_deg: float = 45.0  # [deg] a part tipped further than this cannot be picked top-down
    workspace_margin: float = 0.0  # [m] pick poses must lie this far inside the reachable box
    #: [s] a part must be seen at its place pose, not held, this long to count as placed: a finger
    #: that loses contact for a tick while the shaft slides down the seat's chamfer must not
    #: make it "placed" (the runtime then stops treating it as held, the target moves on and the
    #: closed gripper drags it out of its seat)
    place_confirm_time: float = 0.3

    def __post_init__(self) -> None:
        require_nonnegative("dwell_time", self.dwell_time)
        require_positive("lost_below_table", self.lost_below_table)
        require_range("lost_tilt_deg", self.lost_tilt_deg, 0.0, 180.0, lo_open=True)
        require_nonnegative("workspace_margin", self.workspace_margin)
        require_nonnegative("place_confirm_time", self.place_confirm_time)
        require_positive("max_entropy", self.max_entropy)
        require_range("min_confidence", self.min_confidence, 0.0, 1.0)
        require_nonnegative("suggestion_threshold", self.suggestion_threshold)
        for name in ("place_tolerance", "insertion_depth", "insertion_lateral"):
            require_positive(name, getattr(self, name))

    @classmethod
    def from_config(cls, source: str | Path | None = None) -> CoordinatorConfig:
        return load_section(cls, packaged_config_path("plant/runtime") if source is None else source, "coordinator")


@dataclasses.dataclass
class CoordinatorState:
    """The coordinator's outputs after an update (4.3.2: target, admissibility, warnings,
    sub-optimality)."""

    t: float = 0.0
    target: str | None = None
    target_pose: np.ndarray | None = None  # (7,) TCP pose in {W}
    target_tool: np.ndarray | None = None  # (3,) where the tool point should go
    intent: dict[str, float] = dataclasses.field(default_factory=dict)
    intent_target: str | None = None
    intent_confidence: float = 0.0
    intent_entropy: float = 0.0
    intent_admissible: bool = True
    planner_next: str | None = None
    sequence: tuple[str, ...] = ()
    suboptimality: float = 0.0
    hard_warning: str | None = None
    soft_suggestion: str | None = None
    placed: frozenset[str] = frozenset()
    grasped: str | None = None
    target_changed: bool = False
    placed_changed: bool = False
    pick_tool: np.ndarray | None = None  # (3,) TCP at the target part's pick pose (pick and place)
    place_tool: np.ndarray | None = None  # (3,) TCP at the target part's place pose
    lost: dict[str, str] = dataclasses.field(default_factory=dict)  # part -> why (fell, out of reach, tipped)
    lost_changed: bool = False
    end_reason: str | None = None  # parts remain but none can be worked on (all lost or blocked by lost ones)
    held_at_place: bool = False  # the held part is perceived at its place pose (seated: release it)


class TaskCoordinator:
    """See the module docstring. ``task`` is a task model of :mod:`teleonudge.models.tasks`."""

    def __init__(self, task: Any, config: CoordinatorConfig | None = None, intent_config: Any = None, layout: Any = None,
                 workspace: Any = None, log: Any = None) -> None:
        """``workspace``: the robot mount whose reachable box (``in_workspace``) pick poses must
        lie in (default: the task's, else configs/robot.toml's active mount); ``log``: an
        object with ``note(t, text, **fields)`` (the recommender log) for lost / restored parts."""
        from teleonudge.follower.intent import IntentConfig, IntentFilter

        self.task = task
        self.kind = getattr(task, "name", "")
        #: the task's part names (a property of the frozen task model that builds a new tuple
        #: per call: read once; membership tests go through the set)
        self._parts: tuple[str, ...] = tuple(task.parts)
        self._part_set = frozenset(self._parts)
        if self.kind not in ("insertion", "gearbox", "training"):
            raise ParameterError(f"task {self.kind!r} is not one of ['insertion', 'gearbox', 'training']")
        self.config = config or CoordinatorConfig.from_config()
        self.intent = IntentFilter(intent_config or IntentConfig.from_config())
        self.state = CoordinatorState()
        self._poses: Mapping[str, Any] = {}
        self._candidate: str | None = None
        self._candidate_since = 0.0
        self._planner: Any = None
        self._grasp_offset = 0.0
        #: where the parts started (the planner's pick positions; picks before a detection)
        self.layout = layout if layout is not None else getattr(task, "nominal_layout", lambda: None)()
        self._holes: dict[str, np.ndarray] | None = None
        self._hole_candidates: Any = None  # the holes as the intent filter's fixed candidate set
        self._target_cache: dict[tuple[str, str | None], tuple[np.ndarray, np.ndarray]] = {}
        self._place_cache: dict[str, np.ndarray] = {}
        self._down = G.matrix_to_quat(top_down_rotation(0.0))  # pick-and-place TCP orientation
        if self.kind == "insertion":
            self._grasp_offset = task.grasp_height(task.active_peg)
        elif self.kind == "training":
            self._slots = task.place_positions()
        if workspace is None:
            workspace = getattr(task, "workspace", None)
        if workspace is None:
            from teleonudge.models.robot import RobotConfig

            workspace = RobotConfig.default().active_mount
        self.workspace = workspace
        self.log = log
        self._cos_lost_tilt = math.cos(math.radians(self.config.lost_tilt_deg))
        self._orientation: tuple[bytes, np.ndarray] | None = None  # snapshot(): last rotation -> quaternion
        self._at_place_since: dict[str, float] = {}  # part -> since when it is seen at its place, not held

    # -- task geometry -------------------------------------------------------------------------
    def _insertion_targets(self) -> dict[str, np.ndarray]:
        if self._holes is None:  # static fixture: computed once
            t = self.task
            self._holes = {p: t.hole_axis_pose(p)[:3, 3] for p in t.parts}
        return self._holes

    def pick_tool_position(self, part: str, pose: Any = None) -> np.ndarray:
        """TCP position [m] in {W} that grasps ``part``: at its pose ``pose`` ((7,) or 4x4;
        None: where the layout put it)."""
        t = self.task
        if pose is None:
            base = self.layout.pose(part)[:3, 3]
        else:
            a = np.asarray(pose, dtype=float)
            base = a[:3, 3] if a.shape == (4, 4) else a[:3]
        if self.kind == "training":
            return base + [0.0, 0.0, t.cube(part).edge / 2]
        return base + [0.0, 0.0, t.grasp_height(part)]

    def place_tool_position(self, part: str) -> np.ndarray:
        """TCP position [m] in {W} with ``part`` at its place pose."""
        hit = self._place_cache.get(part)
        if hit is None:  # the assembled pose is fixed
            hit = self._place_cache[part] = (np.array(self._slots[part], dtype=float) if self.kind == "training"
                                             else np.asarray(self.task.place_position(part), dtype=float))
        return hit.copy()

    def target_pose_of(self, part: str, grasped: str | None) -> tuple[np.ndarray, np.ndarray]:
        """(TCP pose (7,), tool point (3,)) of a part as the current target."""
        t = self.task
        if self.kind == "insertion":
            key = (part, grasped)
            hit = self._target_cache.get(key)
            if hit is None:  # static fixture: one computation per (hole, peg)
                peg = grasped or t.active_peg
                mouth = self._insertion_targets()[part]
                tip = mouth - [0.0, 0.0, t.receptacle.hole_depth]
                tcp = tip + [0.0, 0.0, t.grasp_height(peg)]
                R = top_down_rotation(t.receptacle.yaw)
                hit = self._target_cache[key] = (G.matrix_to_pose7(G.transform(R, tcp)), mouth)
            return hit[0].copy(), hit[1].copy()
        if grasped == part:
            p = self.place_tool_position(part)
        else:
            p = self.pick_tool_position(part, self._poses.get(part))
        q = self._down
        return np.concatenate([p, q]), p

    def insertion_depth(self, tool_point: np.ndarray, part: str) -> tuple[float, float]:
        """(depth below the hole mouth [m], distance from the hole axis [m]) of the tool point."""
        mouth = self._insertion_targets()[part]
        return float(mouth[2] - tool_point[2]), math.hypot(float(tool_point[0] - mouth[0]), float(tool_point[1] - mouth[1]))

    # -- the update ----------------------------------------------------------------------------
    def update(self, t: float, tool_position: np.ndarray, tool_velocity: np.ndarray,
               object_poses: Mapping[str, np.ndarray], grasped: str | None, placed_events: tuple[str, ...] = ()) -> CoordinatorState:
        """One coordination step at time ``t`` [s]; positions in {W} [m]."""
        st = self.state
        self._poses = object_poses
        prev_target, prev_placed = st.target, st.placed
        placed = set(st.placed)
        placed.update(placed_events)
        if self.kind != "insertion":
            # perception is the truth for what it sees: a part seen at its place is placed, one
            # seen elsewhere (knocked out, carried away) is not; unseen parts keep their status
            at_place = self._placed_from_perception(object_poses, grasped)
            seen = {n for n in object_poses if n in self._part_set}
            for n in list(self._at_place_since):
                if n not in at_place and n in seen | ({grasped} if grasped else set()):
                    del self._at_place_since[n]  # seen elsewhere or held again: start over
            for n in at_place:
                self._at_place_since.setdefault(n, t)
            hold = self.config.place_confirm_time
            seen_placed = {n for n in at_place if n in st.placed or t - self._at_place_since[n] >= hold - 1e-9}
            placed = (placed - (seen - seen_placed) - ({grasped} if grasped else set())) | seen_placed
        st.placed = frozenset(placed)
        st.grasped = grasped
        st.held_at_place = bool(self.kind != "insertion" and grasped is not None and grasped in object_poses
                                and self.is_placed(grasped, object_poses[grasped]))
        remaining = [p for p in self._parts if p not in placed]
        st.lost_changed = self._update_lost(t, object_poses, grasped, placed) if self.kind != "insertion" else False
        lost = st.lost
        st.end_reason = None
        if self.kind == "insertion":
            if self._hole_candidates is None:  # static fixture: stacked once for the intent filter
                from teleonudge.follower.intent import CandidatePositions

                self._hole_candidates = CandidatePositions(self._insertion_targets())
            candidates = self._hole_candidates
            admissible = {grasped or self.task.active_peg} - placed
            planner_next = next(iter(admissible), None)
            sequence = (planner_next,) if planner_next else ()
        else:
            candidates = {k: self.pick_tool_position(k, object_poses.get(k)) for k in remaining if k not in lost}
            planner = self._get_planner()
            admissible = set(planner.admissible(placed)) - set(lost)
            plan = planner.plan(tool_position, placed) if remaining else None
            sequence = tuple(p for p in plan.sequence if p not in lost) if plan else ()
            planner_next = plan.next_part if plan else None
            if planner_next in lost:  # the plan's next part is lost: the next admissible one it lists
                planner_next = next((p for p in sequence if p in admissible), None)
            if remaining and not admissible and grasped is None:
                st.end_reason = (f"no admissible part left: {', '.join(f'{k} ({v})' for k, v in sorted(lost.items()))} "
                                 "lost, experimenter must restore")
        est = self.intent.update(tool_position, tool_velocity, candidates) if candidates else None
        st.intent = {str(k): float(v) for k, v in zip(est.part_ids, est.probabilities.tolist())} if est else {}
        st.intent_target = str(est.target) if est and est.target is not None else None
        st.intent_confidence = float(est.confidence) if est else 0.0
        st.intent_entropy = float(est.entropy) if est else 0.0
        confident = est is not None and st.intent_entropy <= self.config.max_entropy and st.intent_confidence >= self.config.min_confidence
        st.intent_admissible = st.intent_target is None or st.intent_target in admissible
        st.planner_next = planner_next
        st.sequence = tuple(sequence)
        st.hard_warning = st.intent_target if confident and not st.intent_admissible else None
        st.soft_suggestion = None
        st.suboptimality = 0.0
        if self.kind != "insertion" and confident and st.intent_admissible and st.intent_target != planner_next and planner_next:
            st.suboptimality = float(self._get_planner().suboptimality(tool_position, placed, st.intent_target))
            if st.suboptimality > self.config.suggestion_threshold:
                st.soft_suggestion = planner_next
        # target selection with dwell
        candidate = st.intent_target if confident and st.intent_admissible else planner_next
        if grasped and self.kind != "insertion":
            candidate = grasped  # carrying a part: its place pose is the target
        if candidate != self._candidate:
            self._candidate, self._candidate_since = candidate, t
        if st.target is None or (candidate != st.target and t - self._candidate_since >= self.config.dwell_time):
            st.target = candidate
        if st.target is not None and (st.target in placed or st.target in lost):
            # placed or lost: move on at once (a lost part is never chased)
            st.target = candidate if candidate not in placed and candidate not in lost else None
        if st.target is not None:
            st.target_pose, st.target_tool = self.target_pose_of(st.target, grasped)
        else:
            st.target_pose, st.target_tool = None, None
        if self.kind != "insertion" and st.target is not None:
            st.pick_tool = self.pick_tool_position(st.target, object_poses.get(st.target)) if grasped != st.target else st.pick_tool
            st.place_tool = self.place_tool_position(st.target)
            if st.pick_tool is None:
                st.pick_tool = self.pick_tool_position(st.target)
        else:
            st.pick_tool = st.place_tool = None
        st.target_changed = st.target != prev_target
        st.placed_changed = st.placed != prev_placed
        st.t = t
        return st

    def planner(self) -> Any:
        """The sequence planner of a pick-and-place task (over the trial's layout)."""
        if self.kind == "insertion":
            raise ParameterError("the insertion task has no sequence planner (one peg at a time)")
        return self._get_planner()

    def _get_planner(self) -> Any:
        if self._planner is None:
            from teleonudge.models.planner import SequencePlanner

            if self.kind == "gearbox":
                self._planner = SequencePlanner(*self.task.planner_inputs(self.layout))
            else:
                parts = self.task.parts
                pick = {p: self.pick_tool_position(p) for p in parts}
                place = {p: self.place_tool_position(p) for p in parts}
                self._planner = SequencePlanner(parts, pick, place, {})
        return self._planner

    def lost_reason(self, part: str, pose: Any) -> str | None:
        """Why ``part`` at the perceived ``pose`` ((7,) x, y, z, qw, qx, qy, qz or 4x4) cannot be
        worked on — ``"fell off the table"``, ``"out of reach"`` (pick pose outside the reachable
        box) or ``"tipped over"`` — or None (pick-and-place tasks; module docstring, step 5)."""
        a = np.asarray(pose, dtype=float)
        if a.shape == (4, 4):
            p, cz = a[:3, 3], float(a[2, 2])
        else:
            p = a[:3]
            w, x, y, z = (float(v) for v in a[3:7])
            n = w * w + x * x + y * y + z * z
            cz = 1.0 - 2.0 * (x * x + y * y) / n if n > 0.0 else 1.0  # R[2, 2] of the quaternion
        if not np.all(np.isfinite(p)):
            return "pose not finite"
        if p[2] < -self.config.lost_below_table:
            return "fell off the table"
        if not self.workspace.in_workspace(self.pick_tool_position(part, a), self.config.workspace_margin):
            return "out of reach"
        if cz < self._cos_lost_tilt:
            return "tipped over"
        return None

    def _update_lost(self, t: float, object_poses: Mapping[str, np.ndarray], grasped: str | None, placed: set[str]) -> bool:
        """Mark / restore lost parts from the perceived poses (unseen parts keep their status);
        returns whether the lost set changed."""
        lost = self.state.lost
        changed = False
        for name, pose in object_poses.items():
            if name not in self._part_set:
                continue
            why = None if name == grasped or name in placed else self.lost_reason(name, pose)
            if why is not None and lost.get(name) != why:
                changed = True
                if name not in lost and self.log is not None:
                    a = np.asarray(pose, dtype=float)
                    where = (a[:3, 3] if a.shape == (4, 4) else a[:3]).round(3).tolist()
                    self.log.note(t, f"part {name} lost ({why}): experimenter must restore it", part=name, reason=why, position=where)
                lost[name] = why
            elif why is None and name in lost:
                changed = True
                del lost[name]
                if self.log is not None:
                    self.log.note(t, f"part {name} restored", part=name)
        return changed

    def is_placed(self, part: str, pose: Any) -> bool:
        """Whether ``part`` at the perceived ``pose`` ((7,) or 4x4, its bottom-centre frame)
        counts as placed (module docstring: per task)."""
        a = np.asarray(pose, dtype=float)
        p = a[:3, 3] if a.shape == (4, 4) else a[:3]
        tol = self.config.place_tolerance
        if self.kind == "training":
            return bool(self.task.target_area.contains(p[:2]) and abs(p[2]) <= tol)
        goal = self.task.place_pose(part)[:3, 3]
        return float(np.linalg.norm(p - goal)) <= tol

    def _placed_from_perception(self, object_poses: Mapping[str, np.ndarray], grasped: str | None) -> set[str]:
        out = set()
        for name, pose in object_poses.items():
            if name == grasped or name not in self._part_set:
                continue
            if self.is_placed(name, pose):
                out.add(name)
        return out

    # -- the snapshot --------------------------------------------------------------------------
    def snapshot(self, t: float, *, phase: str, ee_pose: np.ndarray, ee_twist: np.ndarray, handle_position: np.ndarray,
                 handle_twist: np.ndarray, handle_wrench: np.ndarray, handle_margin: float, contact_wrench: np.ndarray,
                 object_poses: Mapping[str, np.ndarray], active: tuple[Nudge, ...], assist: AssistParams | None,
                 global_state: str, budgets: Mapping[str, float] | None = None) -> TaskSnapshot:
        """The :class:`TaskSnapshot` of thesis 3.5.2 from the latest coordinator state."""
        st = self.state
        intent = st.intent
        if intent:
            total = sum(intent.values())
            intent = {k: v / total for k, v in intent.items()}
        rotation = np.asarray(ee_pose, dtype=float)[:3, :3]
        key = rotation.tobytes()
        if self._orientation is None or self._orientation[0] != key:
            # a pure function of the rotation, which rarely changes between snapshots (the
            # model-level trials hold the tool top-down): computed when it does
            self._orientation = (key, G.matrix_to_quat(rotation))
        return TaskSnapshot(
            t=t,
            task=self.kind,
            phase=phase,
            ee_position=ee_pose[:3, 3],
            ee_orientation=self._orientation[1],
            ee_twist=ee_twist,
            handle_position=handle_position,
            handle_twist=handle_twist,
            handle_wrench=handle_wrench,
            handle_workspace_margin=float(min(max(handle_margin, 0.0), 1.0)) if math.isfinite(handle_margin) else handle_margin,
            contact_wrench=contact_wrench,
            object_poses=object_poses,  # the snapshot copies (and freezes) every pose
            grasped=st.grasped,
            placed=st.placed,
            target=st.target,
            target_pose=st.target_pose,
            intent=intent,
            intent_entropy=st.intent_entropy,
            planner_next=st.planner_next,
            intent_admissible=st.intent_admissible,
            suboptimality=st.suboptimality,
            active_nudges=active,
            assist=assist,
            budgets=budgets or {},
            global_state=global_state,
        )
