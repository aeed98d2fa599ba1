"""Task coordination (thesis 4.3.2) against hand-computed cases: the planner's next part and
sequence, the intent posterior and its confidence rule, target selection with the dwell time,
hard warnings (confident and inadmissible), soft suggestions (plan-cost difference over the
threshold, checked against a brute-force enumeration of sequences), the placed set from
perception (per task geometry) and re-planning; plus the plant's pick-and-place phases.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from teleonudge.follower.lqg import TaskPhases
from teleonudge.models.config import ParameterError
from teleonudge.models.tasks import CubeSpec, GearboxTask, InsertionTask, Layout, TargetArea, TrainingTask
from teleonudge.plant.coordinator import CoordinatorConfig, TaskCoordinator
from teleonudge.plant.operators import plant_phases

CFG = CoordinatorConfig(dwell_time=0.5, max_entropy=0.6, min_confidence=0.7, suggestion_threshold=0.05,
                        place_tolerance=0.01, place_confirm_time=0.0)  # placement geometry here; its debounce: test_gearbox_lost_parts.py
ZERO = np.zeros(3)


def _pose7(p) -> np.ndarray:  # noqa: ANN001
    return np.array([*p, 1.0, 0.0, 0.0, 0.0])


def _two_cubes() -> TrainingTask:
    cubes = (CubeSpec("a", 0.04, 0.05, (0.20, 0.20)), CubeSpec("b", 0.04, 0.05, (0.60, 0.20)))
    return TrainingTask(cubes=cubes, target_area=TargetArea(centre=(0.40, 0.50), size=(0.12, 0.12)))


def test_training_planner_next_and_sequence_by_hand() -> None:
    task = _two_cubes()
    co = TaskCoordinator(task, CFG)
    pick = {n: np.array([*task.cube(n).position, 0.02]) for n in "ab"}  # TCP at the cube centre
    place = {n: np.asarray(task.place_positions()[n]) for n in "ab"}
    x0 = np.array([0.25, 0.25, 0.30])

    def seq_cost(seq: tuple[str, ...]) -> float:  # eq. 4.23 written out
        x, total = x0, 0.0
        for k in seq:
            total += np.linalg.norm(x - pick[k]) + np.linalg.norm(pick[k] - place[k])
            x = place[k]
        return float(total)

    best = min(itertools.permutations("ab"), key=seq_cost)
    st = co.update(0.0, x0, ZERO, {}, None)
    assert st.planner_next == best[0] and st.sequence == best
    assert st.target == best[0]  # nothing confident yet -> the planner's part
    np.testing.assert_allclose(st.pick_tool, pick[best[0]], atol=1e-12)
    np.testing.assert_allclose(st.place_tool, place[best[0]], atol=1e-12)
    np.testing.assert_allclose(st.target_tool, pick[best[0]], atol=1e-12)
    # carrying it: the target becomes its place pose
    st = co.update(0.1, pick[best[0]], ZERO, {}, best[0])
    np.testing.assert_allclose(st.target_tool, place[best[0]], atol=1e-12)


def test_intent_posterior_confidence_and_dwell() -> None:
    """At rest the likelihood is exp(-d/distance_scale) (eq. 4.21 with a uniform start and a
    symmetric two-part transition): pi(b) = 1 / (1 + exp(-(d_a - d_b)/scale))."""
    task = _two_cubes()
    co = TaskCoordinator(task, CFG)
    pick_b = np.array([0.60, 0.20, 0.02])
    x = pick_b + [0.0, 0.05, 0.0]  # 5 cm from b
    d_a = float(np.linalg.norm(x - [0.20, 0.20, 0.02]))
    d_b = 0.05
    scale = co.intent.config.distance_scale
    p_b = 1.0 / (1.0 + math.exp(-(d_a - d_b) / scale))
    h = -(p_b * math.log(p_b) + (1 - p_b) * math.log(1 - p_b))
    st = co.update(0.0, x, ZERO, {}, None)
    assert st.intent["b"] == pytest.approx(p_b, rel=1e-9)
    assert st.intent_entropy == pytest.approx(h, rel=1e-9)
    assert st.intent_target == "b" and st.intent_admissible  # training: no precedence
    assert h <= CFG.max_entropy and p_b >= CFG.min_confidence  # confident by the 4.3.2 rule
    # target selection: the first update takes its candidate at once (no target yet); a new
    # candidate (intent if confident and admissible, else the planner's part) becomes the target
    # once it has been the candidate for dwell_time
    co2 = TaskCoordinator(task, CFG)
    assert co2.update(0.0, np.array([0.20, 0.20, 0.30]), ZERO, {}, None).target == "a"  # above a
    times = np.round(np.arange(0.1, 1.51, 0.1), 10)
    cands, targets = [], []
    for t in times:
        st = co2.update(float(t), x, ZERO, {}, None)
        confident = st.intent_entropy <= CFG.max_entropy and st.intent_confidence >= CFG.min_confidence
        cands.append(st.intent_target if confident and st.intent_admissible else st.planner_next)
        targets.append(st.target)
    since = next(t for t, c in zip(times, cands) if c == "b")
    assert all(c == "b" for t, c in zip(times, cands) if t >= since)
    switch = next(t for t, tg in zip(times, targets) if tg == "b")
    assert switch == pytest.approx(since + CFG.dwell_time)
    assert all(tg == "a" for t, tg in zip(times, targets) if t < switch)


def _gearbox() -> GearboxTask:
    return GearboxTask.from_config()


def _brute_force(task: GearboxTask, x0: np.ndarray, placed: frozenset[str], first: str | None = None) -> float:
    """Least eq. 4.23 cost over every admissible ordering of the remaining parts (optionally
    starting with ``first``) — an enumeration independent of the planner's DP."""
    inp = task.planner_inputs()
    pred = task.predecessors()
    rest = [p for p in task.parts if p not in placed]
    best = math.inf
    for seq in itertools.permutations(rest):
        if first is not None and seq[0] != first:
            continue
        done = set(placed)
        ok = True
        for k in seq:
            if not pred[k] <= done:
                ok = False
                break
            done.add(k)
        if not ok:
            continue
        x, cost = x0, 0.0
        for k in seq:
            cost += np.linalg.norm(x - inp.pick[k]) + np.linalg.norm(inp.pick[k] - inp.place[k])
            x = inp.place[k]
        best = min(best, float(cost))
    return best


def test_gearbox_hard_warning_for_a_confident_inadmissible_intent() -> None:
    task = _gearbox()
    co = TaskCoordinator(task, CFG)
    gear = task.pick_position("gear_medium")  # a gear before any shaft: inadmissible
    for i in range(5):
        st = co.update(0.1 * i, gear, ZERO, {}, None)
    assert st.intent_target == "gear_medium" and not st.intent_admissible
    assert st.intent_entropy <= CFG.max_entropy and st.intent[st.intent_target] >= CFG.min_confidence
    assert st.hard_warning == "gear_medium"
    assert st.soft_suggestion is None
    assert st.target == st.planner_next and st.planner_next in ("shaft_large", "shaft_small")


def test_gearbox_soft_suggestion_when_the_intent_costs_more_than_the_threshold() -> None:
    task = _gearbox()
    for threshold, expect in ((0.0, True), (10.0, False)):
        co = TaskCoordinator(task, CoordinatorConfig(**{**CFG.__dict__, "suggestion_threshold": threshold}))
        for i in range(5):
            x = task.pick_position("shaft_small") + [0.0, 0.0, 0.002]
            st = co.update(0.1 * i, x, ZERO, {}, None)
        assert st.intent_target == "shaft_small" and st.intent_admissible
        optimal = _brute_force(task, x, frozenset())
        with_small = _brute_force(task, x, frozenset(), first="shaft_small")
        if st.planner_next == "shaft_small":  # the intent is the plan: nothing to suggest
            assert st.suboptimality == 0.0 and st.soft_suggestion is None
            pytest.skip("the optimal plan starts with the intended shaft from here")
        assert st.suboptimality == pytest.approx(with_small - optimal, abs=1e-9)
        assert (st.soft_suggestion == st.planner_next) is expect


def test_gearbox_placed_set_from_perception_and_replanning() -> None:
    task = _gearbox()
    co = TaskCoordinator(task, CFG)
    x0 = np.array([0.35, 0.40, 0.30])
    st = co.update(0.0, x0, ZERO, {}, None)
    assert st.placed == frozenset()
    seat = task.place_pose("shaft_large")[:3, 3]
    # seen 6 mm from its assembled pose: placed (tolerance 10 mm); the plan goes on without it
    st = co.update(0.1, x0, ZERO, {"shaft_large": _pose7(seat + [0.006, 0.0, 0.0])}, None)
    assert st.placed == {"shaft_large"} and st.placed_changed
    assert "shaft_large" not in st.sequence
    assert st.planner_next == task_plan_next(task, x0, {"shaft_large"})
    # not seen in the next frame: keeps its status; seen 2 cm off (knocked out): not placed
    assert co.update(0.2, x0, ZERO, {}, None).placed == {"shaft_large"}
    st = co.update(0.3, x0, ZERO, {"shaft_large": _pose7(seat + [0.02, 0.0, 0.0])}, None)
    assert st.placed == frozenset()
    # held in the gripper at the seat: not placed until released
    st = co.update(0.4, x0, ZERO, {"shaft_large": _pose7(seat)}, "shaft_large")
    assert st.placed == frozenset() and st.grasped == "shaft_large"
    assert co.update(0.5, x0, ZERO, {"shaft_large": _pose7(seat)}, None).placed == {"shaft_large"}


def task_plan_next(task: GearboxTask, x0: np.ndarray, placed: set[str]) -> str:
    """The next part of the brute-force optimal completion."""
    rest = [p for p in task.parts if p not in placed]
    costs = {k: _brute_force(task, x0, frozenset(placed), first=k) for k in rest}
    return min(rest, key=lambda k: (costs[k], task.parts.index(k)))


def test_training_placement_needs_the_area_and_the_table() -> None:
    task = _two_cubes()
    co = TaskCoordinator(task, CFG)
    inside = np.array([0.40, 0.50, 0.0])
    assert co.is_placed("a", _pose7(inside))
    assert not co.is_placed("a", _pose7(inside + [0.0, 0.0, 0.05]))  # still carried above it
    assert not co.is_placed("a", _pose7([0.40, 0.60, 0.0]))  # 4 cm outside the 12 cm square
    st = co.update(0.0, np.array([0.3, 0.3, 0.3]), ZERO, {"a": _pose7(inside)}, None)
    assert st.placed == {"a"} and st.planner_next == "b" and st.target == "b"


def test_insertion_targets_and_warning_towards_the_wrong_hole() -> None:
    task = InsertionTask.from_config()
    co = TaskCoordinator(task, CFG)
    peg = task.active_peg
    other = next(p for p in task.parts if p != peg)
    mouth = task.hole_axis_pose(peg)[:3, 3]
    st = co.update(0.0, mouth + [0, 0, 0.05], ZERO, {}, peg)
    assert st.target == peg and st.planner_next == peg and st.sequence == (peg,)
    expect_tcp = mouth - [0, 0, task.receptacle.hole_depth] + [0, 0, task.grasp_height(peg)]
    np.testing.assert_allclose(st.target_pose[:3], expect_tcp, atol=1e-12)
    np.testing.assert_allclose(st.target_tool, mouth, atol=1e-12)
    depth, lateral = co.insertion_depth(mouth + [0.003, 0.004, -0.01], peg)
    assert depth == pytest.approx(0.01) and lateral == pytest.approx(0.005)
    hole = task.hole_axis_pose(other)[:3, 3]
    for i in range(1, 6):
        st = co.update(0.1 * i, hole + [0, 0, 0.005], ZERO, {}, peg)
    assert st.intent_target == other and st.hard_warning == other and st.target == peg
    with pytest.raises(ParameterError, match="no sequence planner"):
        co.planner()


def test_plant_phases_complete_the_model_phases() -> None:
    for task in ("gearbox", "training"):
        base = TaskPhases.from_config(task)
        ph = plant_phases(base, 0.05, 0.10)
        names = ph.names
        assert names[-5:] == ("grasp", "lift", "transport", "place", "retreat"), names
        assert ph["grasp"].target == "pick" and tuple(ph["grasp"].reference_offset) == (0.0, 0.0, 0.0)
        assert ph["lift"].target == "pick" and ph["lift"].reference_offset[2] == 0.05
        assert ph["transport"].target == "place" and ph["transport"].reference_offset[2] >= 0.10
        assert ph["place"].target == "place" and tuple(ph["place"].reference_offset[:3]) == (0.0, 0.0, 0.0)
        assert ph["retreat"].target == "place" and ph["retreat"].reference_offset[2] == 0.05
        # weights are copied from the task's own phases, never invented
        own = {(p.position_weight, p.velocity_weight, p.effort_weight) for p in base.phases}
        assert all((p.position_weight, p.velocity_weight, p.effort_weight) in own for p in ph.phases)
    tr = plant_phases(TaskPhases.from_config("training"), 0.05, 0.10)
    assert tr["grasp"].tolerance == TaskPhases.from_config("training")["approach"].tolerance  # copied from approach
    with pytest.raises(ParameterError, match="target 'pick' and 'place'"):
        plant_phases(TaskPhases.from_config("insertion"), 0.05, 0.10)


def test_coordinator_uses_the_trial_layout_for_picks() -> None:
    task = _gearbox()
    layout = Layout({**task.nominal_layout().placements, "gear_large": (0.50, 0.25, 0.3)})
    co = TaskCoordinator(task, CFG, layout=layout)
    np.testing.assert_allclose(co.pick_tool_position("gear_large"), [0.50, 0.25, task.grasp_height("gear_large")], atol=1e-12)
    seen = np.array([0.51, 0.26, 0.0])
    np.testing.assert_allclose(co.pick_tool_position("gear_large", _pose7(seen)), seen + [0, 0, task.grasp_height("gear_large")])
