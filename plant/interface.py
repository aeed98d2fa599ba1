"""The Plant interface (ARCHITECTURE.md): what every plant — :class:`~teleonudge.plant.mujoco_plant.MujocoPlant`
now, a hardware plant later — exposes to the runtimes, the coordinator and the logs.

Named accessors in the style of dm_control's ``Physics`` (suite/cartpole.py): each returns a
fresh array in SI units, positions and orientations in the world frame {W} (table corner,
3.4.2), quaternions ``(w, x, y, z)``, twists and wrenches linear first. Task logic lives
elsewhere (coordinator, runtime); a plant only reads sensors and writes actuators.

**External wrench estimate** (:meth:`Plant.ee_external_wrench`): the wrench the environment
exerts on the robot at the TCP, world-aligned, from the joint-torque residual
``F = (J J^T)^-1 J tau_ext`` — on hardware ``tau_ext`` is the Panda's measured torque minus its
model; in MuJoCo it is the constraint (contact) generalised force on the arm joints. It is
low-pass filtered and tared at engagement (the held object's weight is removed).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["Plant"]


@runtime_checkable
class Plant(Protocol):
    """Sensors and actuators of the avatar (arm + gripper + pan-tilt head) and the scene."""

    #: control period [s] (1 kHz)
    control_dt: float

    @property
    def time(self) -> float:
        """Plant time [s] (simulated time for MuJoCo, the robot clock on hardware)."""
        ...

    # -- arm --------------------------------------------------------------------------------
    def arm_joint_positions(self) -> np.ndarray:
        """q (7,) [rad]."""
        ...

    def arm_joint_velocities(self) -> np.ndarray:
        """qd (7,) [rad/s]."""
        ...

    def arm_joint_torques(self) -> np.ndarray:
        """Last commanded torque (7,) [N m]."""
        ...

    def external_joint_torques(self) -> np.ndarray:
        """tau_ext (7,) [N m]: torques the environment exerts on the arm joints."""
        ...

    def ee_pose(self) -> np.ndarray:
        """T_W_tcp (4, 4)."""
        ...

    def ee_twist(self) -> np.ndarray:
        """(v, w) (6,) of the TCP [m/s, rad/s], world-aligned."""
        ...

    def ee_external_wrench(self) -> np.ndarray:
        """(f, m) (6,) [N, N m] at the TCP, world-aligned (module docstring)."""
        ...

    def gripper_width(self) -> float:
        """Finger opening [m]."""
        ...

    # -- head -------------------------------------------------------------------------------
    def head_joint_positions(self) -> np.ndarray:
        """(pan, tilt) [rad]."""
        ...

    def head_joint_velocities(self) -> np.ndarray:
        """(pan, tilt) [rad/s]."""
        ...

    # -- scene ------------------------------------------------------------------------------
    def object_poses(self) -> dict[str, np.ndarray]:
        """name -> (7,) pose (x, y, z, qw, qx, qy, qz) of the fresh objects from perception."""
        ...

    # -- actuators --------------------------------------------------------------------------
    def set_arm_torque(self, tau: np.ndarray) -> None: ...

    def set_head_torque(self, tau: np.ndarray) -> None: ...

    def set_gripper(self, width: float) -> None: ...
