"""Model-level task worlds: the thesis's tasks (5.1) on the symbolic teleoperation model.

The teleoperation model (:mod:`teleonudge.models.teleop`) moves one *tool point* — the peg's
tip in the insertion task, the TCP in the gearbox and training tasks — in its model frame,
where the handle origin commands the robot pose ``p_BH``. The task models
(:mod:`teleonudge.models.tasks`) live in the world frame {W}. As in the plant's follower
driver, the two frames differ by a translation fixed at engagement (handle and device axes
aligned with {W}): ``x_model = p_W - tool0_W + p_BH``, ``tool0_W`` the tool point at the start
of the trial.

==========  ========================================================================================
task        model-level world
==========  ========================================================================================
insertion   the receptacle as one :class:`~teleonudge.models.params.ContactHole` at the active peg's
            hole (mouth height, its radial clearance, the receptacle's hole depth); the tool starts
            ``start_height`` above the mouth on the axis (the plant's home pose); phases refer to
            the hole mouth.
gearbox     free space (the model has no part geometry: placing a part is reaching its place pose;
            contact forces of the real placement are not modelled at this fidelity, so gearbox
            force and torque metrics come from plant-level or real logs only); the tool starts at
            ``gearbox_start``; phases refer to the current part's pick and place TCP positions.
training    free space; cubes to the target area in any order.
==========  ========================================================================================

A change of workspace scaling ``s_ws`` *re-anchors* the mapping (as a device re-anchors its
offset): the handle coordinates (and their delayed copies) are rescaled by s_old/s_new so that
the robot command does not jump; :func:`reanchor_matrix` is that linear map of the state,
applied to the world state and to the participant's belief alike.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import numpy as np

from teleonudge.models.config import ParameterError, build, load_toml, require_positive
from teleonudge.models.params import ContactHole, EnvironmentParams, TeleopParams
from teleonudge.models.tasks import load_task
from teleonudge.models.teleop import TeleopModel

__all__ = ["ModelLevelConfig", "TaskWorld", "task_world", "reanchor_matrix"]


@dataclasses.dataclass(frozen=True)
class ModelLevelConfig:
    """``configs/studies/model_level.toml``."""

    teleop: str = "teleop"  # TeleopParams source (packaged name or path)
    gearbox_start: tuple[float, float, float] = (0.38, 0.40, 0.15)  # tool point at the start {W} [m]
    training_start: tuple[float, float, float] = (0.38, 0.30, 0.12)  # [m]
    success_hold: float = 0.5  # [s] the trial ends this long after success (as the plant runtime)
    operator_log_rate_hz: float = 5.0  # [Hz] the simulated participant's operator_input records (as the packaged toml)
    sensor_log_decimation: int = 1  # write every n-th model step to the sensor logs (1 = 100 Hz)
    guidance_grid: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0)  # s_g grid of the derived gains
    workspace_grid: tuple[float, ...] = (1.0, 1.5, 2.0)  # s_ws grid
    resistance_grid: tuple[float, ...] = (0.0, 1.0)  # s_hap grid
    handle_radius: float = 0.08  # handle travel from the centre to the device limit [m] (margin feature)
    glance_period: float = 1.0  # [s] standard indicators are (re)noticed with P = attention this often
    speed_warning_slowdown: float = 0.5  # a heeded speed warning scales the operator's gain by this
    stall_time: float = 3.0  # [s] without phase progress the participant re-checks (see trial.py)
    stall_tolerance_factor: float = 3.0  # ... and then accepts a phase within this many tolerances

    def __post_init__(self) -> None:
        require_positive("success_hold", self.success_hold)
        require_positive("operator_log_rate_hz", self.operator_log_rate_hz)
        if isinstance(self.sensor_log_decimation, bool) or self.sensor_log_decimation < 1:
            raise ParameterError(f"sensor_log_decimation must be an integer >= 1, got {self.sensor_log_decimation!r}")
        for name in ("guidance_grid", "workspace_grid", "resistance_grid"):
            if not getattr(self, name):
                raise ParameterError(f"{name} must not be empty")
        require_positive("handle_radius", self.handle_radius)
        require_positive("glance_period", self.glance_period)
        require_positive("stall_time", self.stall_time)
        if self.stall_tolerance_factor < 1.0:
            raise ParameterError(f"stall_tolerance_factor = {self.stall_tolerance_factor} must be >= 1")
        if not 0.0 < self.speed_warning_slowdown <= 1.0:
            raise ParameterError(f"speed_warning_slowdown = {self.speed_warning_slowdown} must be in (0, 1]")

    @classmethod
    def load(cls, source: str | Path = "studies/model_level") -> ModelLevelConfig:
        return build(cls, load_toml(source), str(source))

    @functools.cached_property
    def teleop_params(self) -> TeleopParams:
        return TeleopParams.from_config(self.teleop)


@dataclasses.dataclass(frozen=True)
class TaskWorld:
    """One task's model-level world: the task model (in {W}), the teleoperation parameters of
    the world (with its contact environment), and the frame offset."""

    task_name: str
    task: Any  # GearboxTask | InsertionTask (active_peg set) | TrainingTask
    params: TeleopParams  # world model (before the mode's rendering changes)
    tool0_w: np.ndarray  # (3,) tool point at the start in {W}
    p_bh: np.ndarray  # (3,) model-frame position commanded by the handle origin
    tool_offset: float  # TCP height above the tool point [m] (peg grasp height; 0 for the TCP)

    def to_model(self, p_w: np.ndarray) -> np.ndarray:
        return np.asarray(p_w, dtype=float) - self.tool0_w + self.p_bh

    def to_world(self, x_m: np.ndarray) -> np.ndarray:
        return np.asarray(x_m, dtype=float) - self.p_bh + self.tool0_w

    def tcp_world(self, x_m: np.ndarray) -> np.ndarray:
        """TCP position in {W} for a tool point in the model frame."""
        return self.to_world(x_m) + np.array([0.0, 0.0, self.tool_offset])

    # -- gearbox / training geometry --------------------------------------------------------
    @property
    def parts(self) -> tuple[str, ...]:
        return tuple(self.task.parts)

    def _geometry(self, key: tuple, compute: Any) -> np.ndarray:
        """``compute()`` once per world and key (the task's geometry is fixed; every trial's
        phase changes and coordination ask for it again), returned as a fresh copy."""
        memo = self.__dict__.get("_memo")
        if memo is None:  # outside the fields: equality, repr and replace are unchanged
            memo = {}
            object.__setattr__(self, "_memo", memo)
        hit = memo.get(key)
        if hit is None:
            hit = memo[key] = np.asarray(compute(), dtype=float)
            hit.flags.writeable = False
        return hit.copy()

    def pick_w(self, part: str) -> np.ndarray:
        """TCP position that grasps ``part`` at its nominal pose (as the plant's coordinator)."""
        return self._geometry(("pick", part), lambda: self._pick_w(part))

    def _pick_w(self, part: str) -> np.ndarray:
        if self.task_name == "training":
            c = self.task.cube(part)
            return np.array([c.position[0], c.position[1], c.edge / 2])
        return np.asarray(self.task.pick_position(part, self.task.nominal_layout()), dtype=float)

    def place_w(self, part: str) -> np.ndarray:
        return self._geometry(("place", part), lambda: self._place_w(part))

    def _place_w(self, part: str) -> np.ndarray:
        if self.task_name == "training":
            return np.asarray(self.task.place_positions()[part], dtype=float)
        return np.asarray(self.task.place_position(part), dtype=float)

    def predecessors(self) -> dict[str, frozenset[str]]:
        if self.task_name == "gearbox":
            return self.task.predecessors()
        return {p: frozenset() for p in self.parts}

    def part_frame_w(self, part: str, where: str, tcp: np.ndarray | None = None) -> np.ndarray:
        """Pose (7,) of a part's frame in {W}: at its pick pose, placed, or held at ``tcp``."""
        if self.task_name == "training":
            c = self.task.cube(part)
            if where == "held":
                p = np.asarray(tcp, dtype=float) - [0.0, 0.0, c.edge / 2]
            elif where == "placed":
                p = self.place_w(part) - [0.0, 0.0, c.edge / 2]
            else:
                p = np.array([c.position[0], c.position[1], 0.0])
            return np.concatenate([p, [1.0, 0.0, 0.0, 0.0]])
        t = self.task
        if where == "held":
            p = np.asarray(tcp, dtype=float) - [0.0, 0.0, t.grasp_height(part)]
            return np.concatenate([p, [1.0, 0.0, 0.0, 0.0]])
        if where == "placed":
            return self._geometry(("frame", part, where), lambda: np.concatenate([t.place_pose(part)[:3, 3], [1.0, 0.0, 0.0, 0.0]]))
        return self._geometry(("frame", part, "pick"),
                              lambda: np.concatenate([t.nominal_layout().pose(part)[:3, 3], [1.0, 0.0, 0.0, 0.0]]))

    def planner_inputs(self) -> dict[str, Any]:
        """Planner inputs (JSON-ready) for the trial start mark: parts, TCP pick/place in {W},
        predecessors and the start TCP position."""
        parts = self.parts
        preds = self.predecessors()
        return {
            "parts": list(parts),
            "pick": {p: self.pick_w(p).tolist() for p in parts},
            "place": {p: self.place_w(p).tolist() for p in parts},
            "predecessors": {p: sorted(preds[p]) for p in parts},
            "x0": (self.tool0_w + [0.0, 0.0, self.tool_offset]).tolist(),
        }

    # -- insertion geometry -----------------------------------------------------------------
    def mouth_w(self, peg: str | None = None) -> np.ndarray:
        peg = peg or self.task.active_peg
        return self._geometry(("mouth", peg), lambda: self.task.hole_axis_pose(peg)[:3, 3])


def task_world(task_name: str, config: ModelLevelConfig, peg: str = "") -> TaskWorld:
    """The model-level world of ``task_name`` ("insertion", "gearbox", "training"); ``peg`` is
    the insertion trial's peg (default: the task's active peg). Memoised (records are frozen)."""
    key = (task_name, config, peg)
    hit = _WORLDS.get(key)
    if hit is None:
        hit = _WORLDS[key] = _task_world(task_name, config, peg)
    return hit


_WORLDS: dict[tuple, TaskWorld] = {}


def _task_world(task_name: str, config: ModelLevelConfig, peg: str = "") -> TaskWorld:
    base = config.teleop_params
    if base.dof != 3:
        raise ParameterError(f"the model-level tasks use the 3-DoF translational model, got dof = {base.dof}")
    task = load_task(task_name)
    p_bh = np.asarray(base.axis_offset(), dtype=float)
    if task_name == "insertion":
        if peg:
            if peg not in task.parts:
                raise ParameterError(f"insertion: unknown peg {peg!r}; pegs: {list(task.parts)}")
            task = dataclasses.replace(task, active_peg=peg)
        mouth = np.asarray(task.hole_axis_pose(task.active_peg)[:3, 3], dtype=float)
        tool0 = mouth + [0.0, 0.0, task.start_height]
        hole_m = mouth - tool0 + p_bh
        env = EnvironmentParams(holes=(ContactHole(center=(float(hole_m[0]), float(hole_m[1])), top=float(hole_m[2]),
                                                   depth=float(task.receptacle.hole_depth),
                                                   clearance=float(task.peg_clearance(task.active_peg))),))
        params = dataclasses.replace(base, environment=env)
        offset = float(task.grasp_height(task.active_peg))
    elif task_name in ("gearbox", "training"):
        tool0 = np.asarray(config.gearbox_start if task_name == "gearbox" else config.training_start, dtype=float)
        params = dataclasses.replace(base, environment=EnvironmentParams())
        offset = 0.0
    else:
        raise ParameterError(f"task = {task_name!r} is not one of ['gearbox', 'insertion', 'training']")
    return TaskWorld(task_name, task, params, tool0, p_bh, offset)


def reanchor_matrix(model: TeleopModel, old_scale: float, new_scale: float) -> np.ndarray:
    """(nx, nx) linear map re-anchoring the handle mapping when s_ws changes from ``old_scale``
    to ``new_scale``: handle position and its delayed copies scale by old/new (translation axes),
    everything else is unchanged, so s_ws R x_h (the robot command) is continuous."""
    ratio = float(old_scale) / float(new_scale)
    diag = np.ones(model.nx)
    lay = model.layout
    n_lin = min(model.n, 3)
    for name in ("handle_position", "handle_history"):
        sl = lay[name]
        idx = np.arange(sl.start, sl.stop)
        lin = idx[(idx - sl.start) % model.n < n_lin]
        diag[lin] = ratio
    return np.diag(diag)
