"""The coordinator never targets a part it cannot work on (thesis 5.1.2/5.1.3: dropped or
unreachable parts are restored by the experimenter): a part perceived off the table, with its
pick pose outside the reachable box, or tipped over is *lost* — not a candidate, not the
target, logged once by name — and comes back once perceived graspable again; with nothing
admissible left the coordinator says why. Plus the gearbox seat's lead-in chamfer in the scene.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from teleonudge.models.config import ParameterError
from teleonudge.models.tasks import BasePlate, GearboxTask
from teleonudge.plant.coordinator import CoordinatorConfig, TaskCoordinator

CFG = CoordinatorConfig(dwell_time=0.5, max_entropy=0.6, min_confidence=0.7, suggestion_threshold=0.05, place_tolerance=0.01)
ZERO = np.zeros(3)
X0 = np.array([0.35, 0.375, 0.20])  # the TCP's home position


class _Log:
    def __init__(self) -> None:
        self.notes: list[tuple[float, str, dict]] = []

    def note(self, t: float, text: str, **fields) -> None:  # noqa: ANN003
        self.notes.append((t, text, fields))


def _pose7(p, tilt_deg: float = 0.0) -> np.ndarray:  # noqa: ANN001
    """Pose (7,) at p, tilted about x by tilt_deg (quaternion w, x, y, z)."""
    h = math.radians(tilt_deg) / 2
    return np.array([*p, math.cos(h), math.sin(h), 0.0, 0.0])


def _upright(task: GearboxTask) -> dict[str, np.ndarray]:
    lay = task.nominal_layout()
    return {n: _pose7([*lay.xy(n), 0.0]) for n in task.parts}


@pytest.fixture(scope="module")
def task() -> GearboxTask:
    return GearboxTask.from_config()


def test_a_part_that_fell_off_the_table_is_not_targeted_and_is_logged(task: GearboxTask) -> None:
    log = _Log()
    co = TaskCoordinator(task, CFG, log=log)
    poses = _upright(task)
    st = co.update(0.0, X0, ZERO, poses, None)
    first = st.target
    assert first in ("shaft_large", "shaft_small") and not st.lost
    poses[first] = _pose7([0.25, 1.20, -0.744], 90.0)  # rolled off the table (the trial of the report)
    st = co.update(0.1, X0, ZERO, poses, None)
    assert st.lost == {first: "fell off the table"} and st.lost_changed
    assert st.target is not None and st.target != first  # moved on at once, no dwell
    assert first not in st.intent and first not in st.sequence and st.planner_next != first
    assert [n[1] for n in log.notes] == [f"part {first} lost (fell off the table): experimenter must restore it"]
    assert log.notes[0][2]["part"] == first
    # still lost on later updates: logged once, never targeted
    for k in range(2, 30):
        st = co.update(0.1 * k, X0, ZERO, poses, None)
        assert st.target != first and not st.lost_changed
    assert len(log.notes) == 1


def test_out_of_reach_and_tipped_parts_are_lost_and_restored_when_seen_graspable(task: GearboxTask) -> None:
    log = _Log()
    co = TaskCoordinator(task, CFG, log=log)
    ws = co.workspace
    poses = _upright(task)
    # on the table beyond the reachable box in y (its pick pose is outside [min, max])
    far = [0.25, ws.workspace_max[1] + 0.05, 0.0]
    assert not ws.in_workspace(co.pick_tool_position("gear_large", _pose7(far)))
    poses["gear_large"] = _pose7(far)
    poses["shaft_small"] = _pose7([0.20, 0.28, 0.006], 90.0)  # fell over beside its holder
    st = co.update(0.0, X0, ZERO, poses, None)
    assert st.lost == {"gear_large": "out of reach", "shaft_small": "tipped over"}
    assert st.target == "shaft_large" and st.planner_next == "shaft_large"
    # a part tilted less than lost_tilt_deg (leaning in its holder) is still a candidate
    assert co.lost_reason("shaft_large", _pose7([0.20, 0.18, 0.0], CFG.lost_tilt_deg - 5.0)) is None
    # the experimenter puts the small shaft back into its holder: restored, logged
    poses["shaft_small"] = _pose7([0.20, 0.28, 0.0])
    st = co.update(0.1, X0, ZERO, poses, None)
    assert st.lost == {"gear_large": "out of reach"} and st.lost_changed
    assert log.notes[-1][1] == "part shaft_small restored"
    # 4x4 poses are read the same way
    T = np.eye(4)
    T[:3, 3] = far
    assert co.lost_reason("gear_large", T) == "out of reach"


def test_nothing_admissible_left_gives_an_end_reason(task: GearboxTask) -> None:
    co = TaskCoordinator(task, CFG)
    poses = _upright(task)
    for s in ("shaft_large", "shaft_small"):  # both shafts fell: every gear waits for a shaft
        poses[s] = _pose7([0.3, 0.9, -0.7], 90.0)
    st = co.update(0.0, X0, ZERO, poses, None)
    assert st.target is None and st.planner_next is None and st.target_pose is None
    assert st.end_reason is not None and "shaft_large (fell off the table)" in st.end_reason
    assert "shaft_small" in st.end_reason and "experimenter must restore" in st.end_reason


def test_a_held_or_placed_part_is_never_lost(task: GearboxTask) -> None:
    co = TaskCoordinator(task, CFG)
    poses = _upright(task)
    poses["shaft_large"] = _pose7([0.30, 0.30, 0.10], 60.0)  # swinging in the gripper
    st = co.update(0.0, X0, ZERO, poses, "shaft_large")
    assert "shaft_large" not in st.lost and st.target == "shaft_large"


def test_lost_thresholds_are_validated() -> None:
    with pytest.raises(ParameterError, match="lost_below_table"):
        CoordinatorConfig(lost_below_table=0.0)
    with pytest.raises(ParameterError, match="lost_tilt_deg"):
        CoordinatorConfig(lost_tilt_deg=0.0)
    with pytest.raises(ParameterError, match="seat_chamfer"):
        BasePlate(seat_depth=0.018, seat_chamfer=0.01)  # more than half the seat depth


def test_gearbox_seats_have_the_configured_chamfer(task: GearboxTask) -> None:
    import mujoco

    from teleonudge.plant.scenes import build_gearbox_scene

    assert task.base_plate.seat_chamfer > 0.0
    sc = build_gearbox_scene()
    names = [mujoco.mj_id2name(sc.model, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(sc.model.ngeom)]
    for i in range(len(task.shafts)):
        assert any(n.startswith(f"base_plate_hole{i}_chamfer") for n in names)
        assert any(n.startswith(f"base_plate_hole{i}_mouth") for n in names)


def test_shaft_grasp_height_is_checked_against_the_palm_and_the_holders(task: GearboxTask) -> None:
    import dataclasses

    with pytest.raises(ParameterError, match="palm"):
        dataclasses.replace(task, grasp_from_top=0.04)  # the top of the shaft hits the hand (seen in MuJoCo)
    with pytest.raises(ParameterError, match="holder"):
        dataclasses.replace(task, grasp_from_top=0.03, holders=dataclasses.replace(task.holders, height=0.05))


def test_a_placement_needs_the_part_seen_there_unheld_for_the_confirm_time(task: GearboxTask) -> None:
    """A finger that drops contact for one update while the shaft slides into its seat must not
    make it placed (seed 1: the target moved on and the closed gripper pulled the shaft out)."""
    co = TaskCoordinator(task, CFG)  # place_confirm_time 0.3 s (the default)
    assert CFG.place_confirm_time == pytest.approx(0.3)
    poses = _upright(task)
    seat = task.place_pose("shaft_small")[:3, 3]
    poses["shaft_small"] = _pose7(seat + [0.0, 0.0, 0.004])  # within place_tolerance, still sliding down
    st = co.update(0.0, X0, ZERO, poses, "shaft_small")
    st = co.update(0.1, X0, ZERO, poses, None)  # one finger off for an update
    assert "shaft_small" not in st.placed
    st = co.update(0.2, X0, ZERO, poses, "shaft_small")  # held again: the clock starts over
    st = co.update(0.3, X0, ZERO, poses, None)
    st = co.update(0.5, X0, ZERO, poses, None)
    assert "shaft_small" not in st.placed  # 0.2 s unheld < 0.3 s
    st = co.update(0.6, X0, ZERO, poses, None)
    assert "shaft_small" in st.placed and st.placed_changed


def test_held_at_place_says_when_the_held_shaft_is_seated(task: GearboxTask) -> None:
    co = TaskCoordinator(task, CFG)
    poses = _upright(task)
    seat = task.place_pose("shaft_small")[:3, 3]
    poses["shaft_small"] = _pose7(seat + [0.0, 0.0, 0.03])  # still above the seat
    assert not co.update(0.0, X0, ZERO, poses, "shaft_small").held_at_place
    poses["shaft_small"] = _pose7(seat + [0.0, 0.0, 0.001])  # seated, still held
    st = co.update(0.1, X0, ZERO, poses, "shaft_small")
    assert st.held_at_place and "shaft_small" not in st.placed  # placed only once released
