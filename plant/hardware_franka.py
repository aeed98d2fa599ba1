"""The Franka Emika Panda as the avatar's arm through ``pylibfranka`` (the ``hardware`` extra).

:class:`FrankaAvatarBackend` implements :class:`~teleonudge.plant.live_avatar.AvatarBackend`:
the avatar's control thread runs :meth:`~teleonudge.plant.live_avatar.AvatarController.tick`
— the *same* :func:`~teleonudge.plant.live_avatar.avatar_control_step` (impedance law, wrench
estimate, mapping) as the MuJoCo avatar — with ``read`` = ``ActiveControl.readOnce()`` (it
blocks until the robot's next 1 kHz packet, so the robot paces the loop) and ``write`` =
``writeOnce(Torques)``.

Conventions (checked by ``tests/plant/test_live_hardware.py`` with a fake driver):

- libfranka's ``O_T_EE`` and ``zero_jacobian`` are column-major and in the robot base frame
  {O}; they are turned into {W} with the mount's ``T_WB`` (configs/robot.toml), the Jacobian
  rotated block-wise. The EE frame configured in Desk must be the model's TCP
  (``panda_hand_tcp``).
- libfranka compensates gravity itself: ``g(q)`` is passed as zero, so the law's torque is
  the command on top of the robot's own compensation (the held part's weight is still added
  through the payload term, as the MuJoCo avatar does; alternatively set it with
  ``Robot.set_load`` and a zero payload).
- ``tau_ext`` is ``tau_ext_hat_filtered`` times ``external_torque_sign`` (+1: libfranka's
  estimate of the torque the environment exerts, the convention of MuJoCo's
  ``qfrc_constraint``; verify the sign on the robot before trusting the haptic contact
  feedback).

Importing this module does not import ``pylibfranka``; :meth:`FrankaAvatarBackend.connect`
does, and says which extra to install when it is missing.
"""

from __future__ import annotations

import importlib
import threading
from typing import Any

import numpy as np

from teleonudge.models.config import ConfigError

__all__ = ["HARDWARE_EXTRA_HINT", "HardwareUnavailable", "HardwareError", "import_hardware_module", "FrankaAvatarBackend"]

HARDWARE_EXTRA_HINT = ("install the 'hardware' extra: pip install 'teleonudge[hardware]' "
                       "(it provides pylibfranka, forcedimension-core and pupil-apriltags)")


class HardwareUnavailable(ConfigError):
    """A hardware backend was asked for but its driver package is not installed."""


class HardwareError(RuntimeError):
    """A hardware driver reported an error (connection, control exception)."""


def import_hardware_module(name: str, what: str) -> Any:
    """Import the driver package ``name`` or raise :class:`HardwareUnavailable` naming the extra."""
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        raise HardwareUnavailable(f"{what} needs the {name.split('.')[0]!r} package, which is not installed: "
                                  f"{HARDWARE_EXTRA_HINT} ({exc})") from exc


class FrankaAvatarBackend:
    """The Panda behind the avatar backend interface (module docstring). ``robot``, ``model``
    and ``module`` are a connected ``pylibfranka.Robot``, its ``Model`` and the module itself
    (injected in tests); ``T_WB`` the robot base in {W}."""

    self_paced = True
    control_dt = 0.001  # the robot's control period [s]

    def __init__(self, robot: Any, model: Any, module: Any, *, T_WB: np.ndarray | None = None, gripper: Any = None,
                 external_torque_sign: float = 1.0) -> None:
        if T_WB is None:
            from teleonudge.models.robot import RobotConfig

            T_WB = RobotConfig.default().active_mount.T_WB
        self.robot = robot
        self.model = model
        self.module = module
        self.T_WB = np.asarray(T_WB, dtype=float)
        self.R_WB = self.T_WB[:3, :3].copy()
        self.gripper_driver = gripper
        self.sign = float(external_torque_sign)
        self._ctrl: Any = None
        self._state: Any = None
        self._gripper_width = float("nan")
        self._gripper_thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.reads = 0
        self.writes = 0

    @classmethod
    def connect(cls, host: str, *, module: Any = None, realtime: bool = True, gripper: bool = True,
                collision_thresholds: tuple[float, float] = (20.0, 20.0)) -> FrankaAvatarBackend:
        """Connect to the robot at ``host`` (pylibfranka imported here; a clear error names the
        extra if it is missing). ``collision_thresholds``: (joint torque [N m], Cartesian force
        [N]) for libfranka's reflexes."""
        if not host:
            raise ConfigError("avatar.franka_host is empty: give the robot's address")
        fr = module if module is not None else import_hardware_module("pylibfranka", "the Franka arm backend")
        rt = fr.RealtimeConfig.kEnforce if realtime else fr.RealtimeConfig.kIgnore
        try:
            robot = fr.Robot(host, rt)
            tj, tf = collision_thresholds
            robot.set_collision_behavior([tj] * 7, [tj] * 7, [tf] * 6, [tf] * 6)
            model = robot.load_model()
            grip = fr.Gripper(host) if gripper else None
        except Exception as exc:  # noqa: BLE001 - driver exceptions are not a stable hierarchy
            raise HardwareError(f"cannot connect to the Franka robot at {host!r}: {type(exc).__name__}: {exc}") from exc
        return cls(robot, model, fr, gripper=grip)

    # -- AvatarBackend -------------------------------------------------------------------------------
    def start(self) -> None:
        # the state for the first reference; torque control starts on the control thread's
        # first read (libfranka wants a command within one period of every readOnce)
        self._state = self.robot.read_once()
        if self.gripper_driver is not None:
            self._gripper_thread = threading.Thread(target=self._gripper_loop, name="franka-gripper", daemon=True)
            self._gripper_thread.start()

    def _pose(self, state: Any) -> np.ndarray:
        T_OE = np.asarray(state.O_T_EE, dtype=float).reshape(4, 4, order="F")
        return self.T_WB @ T_OE

    def hold_pose(self) -> np.ndarray:
        if self._state is None:
            raise HardwareError("FrankaAvatarBackend.hold_pose before start()")
        return self._pose(self._state)

    def gravity(self) -> np.ndarray:
        return np.zeros(7)  # libfranka compensates gravity

    def read(self, b: Any) -> None:
        if self._ctrl is None:
            self._ctrl = self.robot.start_torque_control()
        state, _ = self._ctrl.readOnce()
        self._state = state
        self.reads += 1
        b.q[:] = state.q
        b.qd[:] = state.dq
        b.tau_ext[:] = np.asarray(state.tau_ext_hat_filtered, dtype=float) * self.sign
        T = self._pose(state)
        b.p[:] = T[:3, 3]
        b.R[:] = T[:3, :3]
        J_O = np.asarray(self.model.zero_jacobian(state), dtype=float).reshape(6, 7, order="F")
        b.J[:3] = self.R_WB @ J_O[:3]
        b.J[3:] = self.R_WB @ J_O[3:]
        b.grav[:] = 0.0

    def write(self, b: Any, head_torque: np.ndarray) -> None:
        cmd = self.module.Torques([float(x) for x in b.tau])
        cmd.motion_finished = False
        self._ctrl.writeOnce(cmd)
        self.writes += 1

    def aux(self, b: Any) -> None:
        b.gripper[0] = self._gripper_width if np.isfinite(self._gripper_width) else 0.0
        b.grasped[0] = 1.0 if getattr(self, "_grasped", False) else 0.0

    def _gripper_loop(self) -> None:
        while not self._stop.wait(0.1):
            try:
                gs = self.gripper_driver.read_once()
            except Exception:  # noqa: BLE001 - the gripper is optional; the arm goes on
                continue
            self._gripper_width = float(gs.width)
            self._grasped = bool(gs.is_grasped)

    def close(self) -> None:
        self._stop.set()
        if self._ctrl is not None:
            try:
                final = self.module.Torques([0.0] * 7)
                final.motion_finished = True
                self._ctrl.writeOnce(final)
            except Exception:  # noqa: BLE001 - the robot may already have stopped on its own
                pass
        try:
            self.robot.stop()
        except Exception:  # noqa: BLE001
            pass
