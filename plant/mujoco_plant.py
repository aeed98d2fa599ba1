"""The MuJoCo plant: a :class:`~teleonudge.plant.scenes.Scene` behind the
:class:`~teleonudge.plant.interface.Plant` accessors (thesis 3.3.1: "the simulated robot is
indistinguishable from the real one" for everything above the device loops).

Besides the Plant accessors it offers what the lockstep runtime needs from a simulator:
``step1``/``step2`` (MuJoCo's split step, so controllers see the kinematics of the state they
act on), :meth:`MujocoPlant.loop_views` (the arrays and addresses the fused control loop of
:mod:`teleonudge.plant.teleop` reads), perception through the AprilTag stand-in of
:mod:`teleonudge.plant.perception` at the camera's frame rate, and offscreen rendering.

**Sleeping.** With ``sleep = true`` (``configs/plant/runtime.toml``) MuJoCo's island sleeping
is enabled: bodies at rest (the pegs waiting in their rack) stop being integrated and collided
until something touches them. It halves the cost of the insertion scene (measured in
benchmarks/plant.py) without changing what the arm and the active peg do.
"""

from __future__ import annotations

import copy
import math
from typing import Any, NamedTuple

import mujoco
import numpy as np

from teleonudge.models import geometry as G
from teleonudge.models.config import ParameterError
from teleonudge.models.robot import EE_FRAME, HEAD_CAMERA, HEAD_JOINTS, RobotConfig

from ._jit import COMPILED, njit
from .perception import PerceptionConfig, default_perception
from .scenes import Scene

__all__ = ["LoopViews", "MujocoPlant"]


@njit
def _part_contacts(geom, ncon, part_geom, finger_of_geom, others):  # pragma: no cover - compiled
    """Contacts of one part among the first ``ncon`` rows of ``geom`` (d.contact.geom, (n, 2)):
    the indices of those whose other geom is not a finger, in contact order, into ``others``;
    returns (their count, bit mask of the finger slots touching the part). ``part_geom``
    (ngeom,) marks the part's geoms, ``finger_of_geom`` (ngeom,) is a geom's finger slot or -1."""
    n = 0
    fingers = 0
    for i in range(ncon):
        g1, g2 = geom[i, 0], geom[i, 1]
        if part_geom[g1]:
            other = g2
        elif part_geom[g2]:
            other = g1
        else:
            continue
        f = finger_of_geom[other]
        if f >= 0:
            fingers |= 1 << f
        else:
            others[n] = i
            n += 1
    return n, fingers


@njit
def _gather_poses(xpos, xmat, bodies, out):  # pragma: no cover - compiled
    """out[i] = the 4x4 pose of body ``bodies[i]`` from d.xpos / d.xmat (Scene.part_pose)."""
    for i in range(bodies.shape[0]):
        b = bodies[i]
        for r in range(3):
            for c in range(3):
                out[i, r, c] = xmat[b, 3 * r + c]
            out[i, r, 3] = xpos[b, r]
            out[i, 3, r] = 0.0
        out[i, 3, 3] = 1.0


class LoopViews(NamedTuple):
    """Arrays (views into MjModel/MjData) and indices read by the fused control loop."""

    qpos: np.ndarray
    qvel: np.ndarray
    qfrc_constraint: np.ndarray
    ctrl: np.ndarray
    site_xpos: np.ndarray
    site_xmat: np.ndarray
    xanchor: np.ndarray
    xaxis: np.ndarray
    subtree_com: np.ndarray
    subtree_mass: np.ndarray
    gravity: np.ndarray
    qadr: np.ndarray
    vadr: np.ndarray
    act: np.ndarray
    jnt_ids: np.ndarray
    body_ids: np.ndarray
    site: int
    model_address: int
    data_address: int


class MujocoPlant:
    """A MuJoCo scene as a Plant. ``rng`` drives perception noise only."""

    def __init__(self, scene: Scene, rng: np.random.Generator, *, sleep: bool = True,
                 perception: PerceptionConfig | None = None) -> None:
        if not scene.with_robot:
            raise ParameterError("MujocoPlant needs a scene with the robot (with_robot=True)")
        if not isinstance(rng, np.random.Generator):
            raise ParameterError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        self.scene = scene
        self.model = scene.model
        self.data = scene.data
        self.robot: RobotConfig = scene.robot
        m = self.model
        if sleep:
            m.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_SLEEP)
        self.control_dt = float(m.opt.timestep)
        names = [f"panda_joint{i}" for i in range(1, 8)]
        self._jnt_ids = np.array([m.joint(n).id for n in names], dtype=np.int64)
        self._body_ids = np.array([m.jnt_bodyid[j] for j in self._jnt_ids], dtype=np.int64)
        self._site = int(m.site(EE_FRAME).id)
        self._head_vadr = np.array([m.jnt_dofadr[m.joint(n).id] for n in HEAD_JOINTS]) if scene.head_qadr.size else np.zeros(0, int)
        self._head_act = np.array([m.actuator(f"{n}_motor").id for n in HEAD_JOINTS]) if scene.head_qadr.size else np.zeros(0, int)
        self._jac = np.zeros((6, m.nv))
        self._camera_id = m.camera(HEAD_CAMERA).id if scene.head_qadr.size else -1
        self.detector, self.tracker = default_perception(self.robot, rng, perception)
        self._renderer: Any = None
        # contact queries (fingers_on, part_contact_force): per part a geom mask, per geom its
        # finger slot (index among the finger bodies, -1 for any other geom), a scratch index list
        self._part_geom = {n: np.ascontiguousarray(m.geom_bodyid == b) for n, b in scene.part_body.items()}
        fingers = sorted(int(b) for b in scene.finger_bodies)
        self._finger_of_geom = np.array([fingers.index(int(b)) if int(b) in fingers else -1 for b in m.geom_bodyid], dtype=np.int64)
        self._contact_idx = np.zeros(64, dtype=np.int64)  # grown to the contact count when needed
        self._f6 = np.zeros(6)
        # perception: the parts in name order, their bodies, a scratch pose stack
        self._perceived_names = tuple(sorted(scene.parts))
        self._perceived_bodies = np.array([scene.part_body[n] for n in self._perceived_names], dtype=np.int64)
        self._perceived_poses = np.zeros((len(self._perceived_names), 4, 4))
        self._load_kernels(perception)

    def _load_kernels(self, perception: PerceptionConfig | None) -> None:
        """Load the compiled perception and contact kernels now (numba's disk cache: tens of ms),
        not at the first camera frame or contact query inside a running loop: one frame of a
        throwaway detector and tracker (their own generator; the plant's perception state and
        random stream are untouched) and one contact query (read-only)."""
        if not COMPILED:
            return
        det, trk = default_perception(self.robot, np.random.default_rng(0), perception)
        poses = np.zeros_like(self._perceived_poses)
        _gather_poses(self.data.xpos, self.data.xmat, self._perceived_bodies, poses)
        seen, T_cam = det.detect_stack_arrays(self._perceived_names, poses, 0.0)  # the first frame is always due
        trk.update_stack(seen, T_cam, 0.0)
        trk.fresh_poses(0.0)
        first_part = next(iter(self._part_geom), None)
        if first_part is not None:
            self._part_contacts(first_part)

    # -- stepping -----------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return float(self.data.time)

    def reset(self) -> None:
        self.scene.reset()
        self.tracker.reset()

    def forward(self) -> None:
        mujoco.mj_forward(self.model, self.data)

    def step1(self) -> None:
        mujoco.mj_step1(self.model, self.data)

    def step2(self) -> None:
        mujoco.mj_step2(self.model, self.data)

    def step(self, n: int = 1) -> None:
        mujoco.mj_step(self.model, self.data, n)

    def loop_views(self) -> LoopViews:
        m, d = self.model, self.data
        return LoopViews(
            d.qpos, d.qvel, d.qfrc_constraint, d.ctrl, d.site_xpos, d.site_xmat, d.xanchor, d.xaxis, d.subtree_com,
            m.body_subtreemass, m.opt.gravity, self.scene.arm_qadr.astype(np.int64), self.scene.arm_vadr.astype(np.int64),
            self.scene.arm_act.astype(np.int64), self._jnt_ids, self._body_ids, self._site, m._address, d._address,
        )

    # -- arm --------------------------------------------------------------------------------
    def arm_joint_positions(self) -> np.ndarray:
        return self.data.qpos[self.scene.arm_qadr].copy()

    def arm_joint_velocities(self) -> np.ndarray:
        return self.data.qvel[self.scene.arm_vadr].copy()

    def arm_joint_torques(self) -> np.ndarray:
        return self.data.ctrl[self.scene.arm_act].copy()

    def external_joint_torques(self) -> np.ndarray:
        return self.data.qfrc_constraint[self.scene.arm_vadr].copy()

    def ee_pose(self) -> np.ndarray:
        return self.scene.ee_pose()

    def ee_jacobian(self) -> np.ndarray:
        """World-aligned TCP Jacobian (6, 7), linear rows first (valid after forward/step1)."""
        mujoco.mj_jacSite(self.model, self.data, self._jac[:3], self._jac[3:], self._site)
        return self._jac[:, self.scene.arm_vadr].copy()

    def ee_twist(self) -> np.ndarray:
        return self.ee_jacobian() @ self.arm_joint_velocities()

    def ee_external_wrench(self) -> np.ndarray:
        """Unfiltered, untared estimate (J J^T)^-1 J tau_ext (the loop keeps the filtered one)."""
        J = self.ee_jacobian()
        return np.linalg.solve(J @ J.T, J @ self.external_joint_torques())

    def arm_gravity(self) -> np.ndarray:
        """Model gravity torques g(q) (7,) of the arm (incl. hand and fingers) [N m]."""
        m, d = self.model, self.data
        tau = np.zeros(7)
        g = np.asarray(m.opt.gravity)
        for i, (j, b) in enumerate(zip(self._jnt_ids, self._body_ids)):
            r = d.subtree_com[b] - d.xanchor[j]
            tau[i] = float(d.xaxis[j] @ np.cross(r, -m.body_subtreemass[b] * g))
        return tau

    def gripper_width(self) -> float:
        return self.scene.gripper_width()

    def set_arm_torque(self, tau: np.ndarray) -> None:
        tau = np.asarray(tau, dtype=float)
        if tau.shape != (7,) or not np.isfinite(tau).all():
            raise ParameterError("arm torque must be 7 finite values [N m]")
        self.scene.set_arm_torque(tau)

    def set_gripper(self, width: float) -> None:
        if not math.isfinite(width):
            raise ParameterError(f"gripper width = {width} must be finite [m]")
        self.scene.set_gripper(float(width))

    # -- head -------------------------------------------------------------------------------
    def head_joint_positions(self) -> np.ndarray:
        return self.data.qpos[self.scene.head_qadr].copy()

    def head_joint_velocities(self) -> np.ndarray:
        return self.data.qvel[self._head_vadr].copy()

    def set_head_torque(self, tau: np.ndarray) -> None:
        tau = np.asarray(tau, dtype=float)
        if tau.shape != (2,) or not np.isfinite(tau).all():
            raise ParameterError("head torque must be 2 finite values (pan, tilt) [N m]")
        self.data.ctrl[self._head_act] = tau

    def head_joint_model(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The head's joint-side inertia (2,) [kg m^2] at the current configuration (diagonal of
        the joint-space mass matrix, armature included: what each drive accelerates), joint
        ranges (2, 2) [rad] and drive torque limits (2,) [N m], from the MuJoCo model."""
        if not self._head_vadr.size:
            raise ParameterError("this mount has no pan-tilt head")
        m = self.model
        d = copy.copy(self.data)  # a scratch copy: the plant's own data (and its warm start) stay untouched
        mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        inertia = np.array([M[i, i] for i in self._head_vadr])
        ranges = np.array([m.jnt_range[m.joint(n).id] for n in HEAD_JOINTS], dtype=float)
        limits = np.array([m.actuator_forcerange[a][1] if m.actuator_forcelimited[a] else m.actuator_ctrlrange[a][1]
                           for a in self._head_act], dtype=float)
        return inertia, ranges, limits

    def head_camera_position(self) -> np.ndarray:
        return self.data.cam_xpos[self._camera_id].copy()

    # -- scene ------------------------------------------------------------------------------
    def true_part_poses(self) -> dict[str, np.ndarray]:
        """Ground-truth 4x4 poses of the scene's parts (simulation only)."""
        return self.scene.part_poses()

    def update_perception(self) -> int:
        """Run the simulated detector if a camera frame is due; returns the detections."""
        t = self.time
        if not self.detector.frame_due(t):
            return 0
        # the parts' true poses straight from d.xpos / d.xmat (Scene.part_poses, sorted by name)
        _gather_poses(self.data.xpos, self.data.xmat, self._perceived_bodies, self._perceived_poses)
        seen, T_cam = self.detector.detect_stack_arrays(self._perceived_names, self._perceived_poses, t)
        self.tracker.update_stack(seen, T_cam, t)
        return len(seen)

    def object_poses(self) -> dict[str, np.ndarray]:
        return self.tracker.fresh_poses(self.time)

    def _part_contacts(self, name: str) -> tuple[int, int]:
        """(count of the part's non-finger contacts, now the first entries of
        ``self._contact_idx``; bit mask of the fingers touching it) — compiled over the
        contact arrays (the Scene's Python loops over d.contact cost ~30 us a query)."""
        mask = self._part_geom.get(name)
        if mask is None:
            raise ParameterError(f"unknown part name {name!r}; parts in this scene: {list(self.scene.parts)}")
        d = self.data
        ncon = int(d.ncon)
        if ncon == 0:
            return 0, 0
        if self._contact_idx.size < ncon:
            self._contact_idx = np.zeros(2 * ncon, dtype=np.int64)
        n, fingers = _part_contacts(d.contact.geom, ncon, mask, self._finger_of_geom, self._contact_idx)
        return int(n), int(fingers)

    def part_contacts(self, name: str) -> tuple[int, float]:
        """(:meth:`fingers_on`, :meth:`part_contact_force`) of a part from one pass over the contacts."""
        n, fingers = self._part_contacts(name)
        m, d, f6, idx = self.model, self.data, self._f6, self._contact_idx
        total = 0.0
        for k in range(n):
            mujoco.mj_contactForce(m, d, int(idx[k]), f6)
            total += abs(f6[0])
        return bin(fingers).count("1"), total

    def part_contact_force(self, name: str) -> float:
        """Contact normal force [N] on a part from everything but the fingers: the sum of
        ``|mj_contactForce[0]|`` over its contacts in contact order (as
        :meth:`Scene.contact_force` with ``exclude_fingers``)."""
        return self.part_contacts(name)[1]

    def fingers_on(self, name: str) -> int:
        """Number of fingers (0-2) touching the part (as :meth:`Scene.finger_contacts`)."""
        _, fingers = self._part_contacts(name)
        return bin(fingers).count("1")

    # -- rendering ----------------------------------------------------------------------------
    def render_head_camera(self, width: int = 320, height: int = 240) -> np.ndarray:
        """RGB image (height, width, 3) uint8 of the head camera (offscreen; MUJOCO_GL=egl)."""
        if self._camera_id < 0:
            raise ParameterError("this mount has no head camera")
        if self._renderer is None or self._renderer.width != width or self._renderer.height != height:
            self._renderer = mujoco.Renderer(self.model, height, width)
        self._renderer.update_scene(self.data, camera=self._camera_id)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def tool_point(self, offset: float) -> np.ndarray:
        """A point ``offset`` [m] along the TCP z axis (e.g. a held peg's tip) in {W}."""
        T = self.ee_pose()
        return T[:3, 3] + offset * T[:3, 2]


def pose7(T: np.ndarray) -> np.ndarray:
    return G.matrix_to_pose7(T)
