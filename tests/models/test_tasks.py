"""Task models of thesis 5.1: structure, derived geometry, planner inputs and bad input."""

from __future__ import annotations

import itertools
import tomllib

import numpy as np
import pytest

from teleonudge.models import tasks as T
from teleonudge.models.config import ConfigError, ParameterError, packaged_config_path
from teleonudge.models.planner import SequencePlanner
from teleonudge.models.robot import FINGERTIP_BELOW_TCP, RobotConfig


def _gearbox_data() -> dict:
    return tomllib.loads(packaged_config_path("tasks/gearbox.toml").read_text())


def _insertion_data() -> dict:
    return tomllib.loads(packaged_config_path("tasks/insertion.toml").read_text())


def _write(tmp_path, name: str, data: dict) -> str:
    def fmt(v):
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        return repr(v)

    lines = []
    tables, arrays = {}, {}
    for k, v in data.items():
        if isinstance(v, dict):
            tables[k] = v
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            arrays[k] = v
        else:
            lines.append(f"{k} = {fmt(v)}")
    for k, v in tables.items():
        lines.append(f"[{k}]")
        lines += [f"{a} = {fmt(b)}" for a, b in v.items()]
    for k, items in arrays.items():
        for item in items:
            lines.append(f"[[{k}]]")
            lines += [f"{a} = {fmt(b)}" for a, b in item.items()]
    path = tmp_path / f"{name}.toml"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def test_gearbox_structure_and_precedence() -> None:
    task = T.GearboxTask.from_config()
    assert len(task.shafts) == 2 and len(task.gears) == 3
    assert len({s.diameter for s in task.shafts}) == 2
    assert len({g.outer_diameter for g in task.gears}) == 3
    pred = task.predecessors()
    # a shaft before the gears on it, the stacked gear after the one below, the interlock pair
    for g in task.gears:
        assert g.shaft in pred[g.name]
    assert "gear_large" in pred["gear_small"]
    assert "gear_medium" in pred["gear_large"]
    assert pred["shaft_large"] == frozenset() and pred["shaft_small"] == frozenset()


def test_gearbox_geometry_is_consistent() -> None:
    task = T.GearboxTask.from_config()
    plate = task.base_plate
    for s in task.shafts:
        # the shaft's assembled bottom sits at the bottom of its seat, on the seat axis
        P = task.place_pose(s.name)
        np.testing.assert_allclose(P[:3, 3], task.seat_position(s.name) - [0, 0, plate.seat_depth], atol=1e-12)
        assert task.seat_radius(s.name) > s.diameter / 2
    for g in task.gears:
        # gears sit on the axis of their shaft's seat; bore fits the shaft with clearance
        np.testing.assert_allclose(task.place_pose(g.name)[:2, 3], task.seat_position(g.shaft)[:2], atol=1e-12)
        assert task.bore_radius(g.name) - task.part(g.shaft).diameter / 2 == pytest.approx(g.bore_clearance)
        # finger pads stay clear of the gear disc when the TCP is at the grasp height
        assert g.grasp_height - FINGERTIP_BELOW_TCP > g.thickness
        assert g.grasp_height - FINGERTIP_BELOW_TCP < g.thickness + g.hub_height
    # meshing gears on different shafts do not overlap (centre distance > sum of radii)
    a, b = task.shafts
    d = np.linalg.norm(task.seat_position(a.name) - task.seat_position(b.name))
    large, medium = task.part("gear_large"), task.part("gear_medium")
    assert d > (large.outer_diameter + medium.outer_diameter) / 2


def test_planner_inputs_are_plain_and_feed_the_planner() -> None:
    task = T.GearboxTask.from_config()
    parts, pick, place, pred = task.planner_inputs()
    assert parts == task.parts
    for n in parts:
        assert pick[n].shape == (3,) and place[n].shape == (3,)
    planner = SequencePlanner(parts, pick, place, pred)
    plan = planner.plan(np.array([0.35, 0.4, 0.2]))
    assert set(plan.sequence) == set(parts)
    seen: set[str] = set()
    for n in plan.sequence:  # every part after all its predecessors
        assert pred[n] <= seen
        seen.add(n)
    # brute force over all orders agrees on the optimal cost (independent reference)
    x0 = np.array([0.35, 0.4, 0.2])
    best = min(
        planner.sequence_cost(x0, (), seq)
        for seq in itertools.permutations(parts)
        if all(pred[n] <= set(seq[: i]) for i, n in enumerate(seq))
    )
    assert plan.cost == pytest.approx(best, abs=1e-12)


def test_insertion_task_holes_and_start() -> None:
    task = T.InsertionTask.from_config()
    assert len(task.pegs) == 3 and len({p.diameter for p in task.pegs}) == 3
    assert task.clearance == pytest.approx(0.0005)
    for p in task.pegs:
        assert task.hole_radius(p.name) == pytest.approx(p.diameter / 2 + 0.0005)
        mouth = task.hole_axis_pose(p.name)
        assert mouth[2, 3] == pytest.approx(task.receptacle.top)
        start = task.start_tcp_pose(p.name)
        np.testing.assert_allclose(start[:2, 3], mouth[:2, 3], atol=1e-12)
        assert start[2, 2] == pytest.approx(-1.0)
    assert task.active_peg == "peg_medium"


def test_training_task_places_cubes_inside_the_target() -> None:
    task = T.TrainingTask.from_config()
    places = task.place_positions()
    for name, p in places.items():
        assert task.target_area.contains(p[:2])
    # placed cubes do not overlap
    for a, b in itertools.combinations(places, 2):
        assert np.linalg.norm(places[a][:2] - places[b][:2]) >= task.cube(a).edge


def test_every_task_fits_both_mounts_workspaces() -> None:
    for mount in ("wall", "table"):
        ws = RobotConfig.default(mount).active_mount
        for name in ("gearbox", "insertion", "training"):
            T.load_task(name, workspace=ws)


# ---------------------------------------------------------------------------- bad input


def test_cyclic_precedence_names_the_cycle(tmp_path) -> None:
    data = _gearbox_data()
    data["interlock_order"] = [["gear_medium", "gear_large"], ["gear_small", "gear_medium"]]
    with pytest.raises(ParameterError, match="interlock_order.*cyclic precedence.*gear_"):
        T.GearboxTask.from_config(_write(tmp_path, "cyclic", data))


def test_unknown_part_name_is_named(tmp_path) -> None:
    data = _gearbox_data()
    data["interlock_order"] = [["gear_medium", "gear_huge"]]
    with pytest.raises(ParameterError, match="interlock_order.*unknown part 'gear_huge'"):
        T.GearboxTask.from_config(_write(tmp_path, "unknown", data))
    data = _gearbox_data()
    data["gears"][1]["shaft"] = "shaft_medium"
    with pytest.raises(ParameterError, match="'gear_medium' field 'shaft' names unknown part 'shaft_medium'"):
        T.GearboxTask.from_config(_write(tmp_path, "unknown_shaft", data))
    with pytest.raises(ParameterError, match="unknown part name 'gear_x'"):
        T.GearboxTask.from_config().part("gear_x")
    data = _insertion_data()
    data["active_peg"] = "peg_huge"
    with pytest.raises(ParameterError, match="active_peg.*unknown part 'peg_huge'"):
        T.InsertionTask.from_config(_write(tmp_path, "unknown_peg", data))


def test_part_outside_workspace_is_named(tmp_path) -> None:
    data = _gearbox_data()
    data["gears"][2]["pick"] = [0.95, 0.56]
    with pytest.raises(ParameterError, match="part 'gear_small' field 'pick'.*outside the reachable workspace"):
        T.GearboxTask.from_config(_write(tmp_path, "far", data))
    data = _insertion_data()
    data["pegs"][0]["rack"] = [0.22, 0.95]
    with pytest.raises(ParameterError, match="part 'peg_small' field 'rack'.*outside the reachable workspace"):
        T.InsertionTask.from_config(_write(tmp_path, "far_peg", data))
    # without a workspace the same layout is accepted (e.g. for a different robot)
    T.InsertionTask.from_config(_write(tmp_path, "far_peg2", data), workspace=None)


@pytest.mark.parametrize("value", [0.0, -0.0005])
def test_nonpositive_clearance_is_refused(tmp_path, value: float) -> None:
    data = _insertion_data()
    data["clearance"] = value
    with pytest.raises(ParameterError, match="field 'clearance'.*must be > 0"):
        T.InsertionTask.from_config(_write(tmp_path, "c0", data))
    data = _insertion_data()
    data["pegs"][1]["clearance"] = value
    with pytest.raises(ParameterError, match="part 'peg_medium' field 'clearance'.*must be > 0"):
        T.InsertionTask.from_config(_write(tmp_path, "c1", data))
    data = _gearbox_data()
    data["gears"][0]["bore_clearance"] = value
    with pytest.raises(ParameterError, match="'gear_large': field 'bore_clearance'"):
        T.GearboxTask.from_config(_write(tmp_path, "c2", data))


def test_other_bad_inputs(tmp_path) -> None:
    data = _gearbox_data()
    data["gears"][0]["colour"] = "red"
    with pytest.raises(ConfigError, match="unknown key.*colour"):
        T.GearboxTask.from_config(_write(tmp_path, "key", data))
    data = _insertion_data()
    data["pegs"][1]["hole"] = [-0.045, 0.0]  # overlaps the small peg's hole
    with pytest.raises(ParameterError, match="holes of 'peg_small' and 'peg_medium' overlap"):
        T.InsertionTask.from_config(_write(tmp_path, "overlap", data))
    with pytest.raises(ParameterError, match="task"):
        T.load_task("juggling")


@pytest.mark.parametrize("value", [-0.001, 0.02, float("nan")])
def test_chamfer_outside_zero_to_half_the_hole_depth_is_refused(tmp_path, value: float) -> None:
    data = _insertion_data()
    data["receptacle"]["chamfer"] = value
    with pytest.raises(ParameterError, match=r"receptacle.chamfer.*\[0, 0.02\)"):
        T.InsertionTask.from_config(_write(tmp_path, "ch", data))
