"""The Force Dimension sigma.7 as the haptic device through the SDK's Python bindings
(``forcedimension-core``, the ``hardware`` extra).

:class:`SigmaHapticBackend` implements :class:`~teleonudge.plant.live_haptic.HapticBackend`:
the haptic control thread runs :meth:`~teleonudge.plant.live_haptic.HapticController.tick` —
the *same* :func:`~teleonudge.plant.live_haptic.haptic_render_step` as the virtual device —
with ``read`` = ``dhd.getPosition`` / ``getLinearVelocity`` / ``getOrientationFrame`` /
``getAngularVelocityRad`` and ``write`` = ``dhd.setForceAndTorqueAndGripperForce``. The
handshake's centering is the virtual device's law (``device_step`` with the handshake flag:
``-k_c p - d_c v`` and the rotational pair, gains ``centering_*`` of configs/plant/haptic.toml)
applied through the motors, as the real sigma.7 does it.

Importing this module does not import the SDK; :meth:`SigmaHapticBackend.connect` does and
names the extra when it is missing. Every SDK call's return code is checked (negative: the
SDK's ``errorGetLastStr()`` becomes a :class:`~teleonudge.plant.hardware_franka.HardwareError`).
"""

from __future__ import annotations

import ctypes
import math
from typing import Any

import numpy as np

from teleonudge.models import geometry as G

from .device import D_P, D_Q, D_STATE, D_V, D_W, DeviceConfig
from .hardware_franka import HardwareError, import_hardware_module

__all__ = ["SigmaHapticBackend", "centering_wrench"]


def centering_wrench(state: np.ndarray, config: DeviceConfig) -> np.ndarray:
    """The handshake servo of :func:`~teleonudge.plant.device.device_step` (mode 1) as a wrench
    (6,) [N, N m]: spring-damper to the device centre and the identity orientation."""
    out = np.zeros(6)
    out[:3] = -config.centering_stiffness * state[D_P:D_P + 3] - config.centering_damping * state[D_V:D_V + 3]
    q = state[D_Q:D_Q + 4]
    e = G.log_so3(G.quat_to_matrix(q).T)  # log(R_c R^T) with R_c = I
    out[3:] = config.centering_angular_stiffness * e - config.centering_angular_damping * state[D_W:D_W + 3]
    return out


class SigmaHapticBackend:
    """The sigma.7 behind the haptic backend interface (module docstring). ``dhd`` is the
    ``forcedimension_core.dhd`` module (injected in tests), ``device_id`` the SDK's id."""

    self_paced = False

    def __init__(self, dhd: Any, device_id: int, control_dt: float, config: DeviceConfig | None = None) -> None:
        self.dhd = dhd
        self.id = int(device_id)
        self.control_dt = float(control_dt)
        self.config = config if config is not None else DeviceConfig.from_config()
        self._p = [0.0, 0.0, 0.0]
        self._v = [0.0, 0.0, 0.0]
        self._w = [0.0, 0.0, 0.0]
        self._R = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
        self._gap = ctypes.c_double(0.0)
        self._state = np.zeros(D_STATE)
        self._state[D_Q] = 1.0
        self.max_gap = 0.03  # [m] sigma.7 gripper opening at "fully open" (normalisation of the command)

    @classmethod
    def connect(cls, control_dt: float, *, dhd: Any = None) -> SigmaHapticBackend:
        """Open the first Force Dimension device and enable its forces."""
        mod = dhd if dhd is not None else import_hardware_module("forcedimension_core.dhd", "the sigma.7 haptic backend")
        device_id = mod.open()
        if device_id < 0:
            raise HardwareError(f"no Force Dimension device could be opened: {mod.errorGetLastStr()}")
        backend = cls(mod, device_id, control_dt)
        backend._check(mod.enableForce(True, device_id), "enableForce")
        return backend

    def _check(self, code: int, call: str) -> None:
        if code is not None and code < 0:
            raise HardwareError(f"dhd.{call} failed: {self.dhd.errorGetLastStr()}")

    # -- HapticBackend ---------------------------------------------------------------------------------
    def start(self) -> None:
        pass

    def read(self, handle: np.ndarray) -> None:
        d, i = self.dhd, self.id
        self._check(d.getPosition(self._p, i), "getPosition")
        self._check(d.getLinearVelocity(self._v, i), "getLinearVelocity")
        self._check(d.getOrientationFrame(self._R, i), "getOrientationFrame")
        self._check(d.getAngularVelocityRad(self._w, i), "getAngularVelocityRad")
        handle[D_P:D_P + 3] = self._p
        handle[D_V:D_V + 3] = self._v
        handle[D_Q:D_Q + 4] = G.matrix_to_quat(np.asarray(self._R, dtype=float))
        handle[D_W:D_W + 3] = self._w
        self._state[:] = handle

    def write(self, wrench: np.ndarray, centering: bool) -> None:
        w = centering_wrench(self._state, self.config) if centering else np.asarray(wrench, dtype=float)
        if not np.isfinite(w).all():
            w = np.zeros(6)
        self._check(self.dhd.setForceAndTorqueAndGripperForce([float(x) for x in w[:3]], [float(x) for x in w[3:]], 0.0, self.id),
                    "setForceAndTorqueAndGripperForce")

    def set_operator_wrench(self, wrench: np.ndarray) -> None:
        return None  # a person's hand, not a model

    def gripper(self) -> float:
        self._check(self.dhd.getGripperGap(self._gap, self.id), "getGripperGap")
        gap = float(getattr(self._gap, "value", self._gap))
        return min(max(1.0 - gap / self.max_gap, 0.0), 1.0) if math.isfinite(gap) else 0.0

    def close(self) -> None:
        try:
            self.dhd.setForceAndTorqueAndGripperForce([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.0, self.id)
        finally:
            self.dhd.close(self.id)
