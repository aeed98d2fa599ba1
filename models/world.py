"""The model-level world (ARCHITECTURE.md, "two fidelities"): the symbolic teleoperation model
stepped directly, with process noise (eq. 4.5) and the operator's noisy observations (eq. 4.6).

Clock-free: :meth:`ModelWorld.step` advances one dt. Randomness comes only from the
``numpy.random.Generator`` passed in (Gaussians sampled through Cholesky factors), so the same
seed gives the same trajectory bit for bit.
"""

from __future__ import annotations

import numpy as np

from .config import ParameterError
from .observation import ObservationModel
from .teleop import TeleopModel

__all__ = ["ModelWorld"]


class ModelWorld:
    """True state x, assistance/target parameters theta and information structure phi."""

    def __init__(
        self,
        model: TeleopModel,
        observation: ObservationModel,
        x0: np.ndarray,
        theta: np.ndarray,
        rng: np.random.Generator,
        phi: np.ndarray | None = None,
        process_noise: bool = True,
    ) -> None:
        self.model = model
        self.observation = observation
        self.rng = rng
        self.x = np.asarray(x0, dtype=float).copy()
        self.theta = np.asarray(theta, dtype=float).copy()
        self.phi = observation.phi() if phi is None else np.asarray(phi, dtype=float).copy()
        self.process_noise = process_noise
        self.t = 0.0
        self.k = 0
        self._factor_theta: np.ndarray | None = None
        self._factor: np.ndarray | None = None

    def set_theta(self, theta: np.ndarray) -> None:
        theta = np.asarray(theta, dtype=float)
        if theta.shape != (self.model.ntheta,) or not np.all(np.isfinite(theta)):
            raise ParameterError(f"theta must be {self.model.ntheta} finite values, got {theta}")
        self.theta = theta.copy()

    def set_phi(self, phi: np.ndarray) -> None:
        phi = np.asarray(phi, dtype=float)
        if phi.shape != (self.observation.nphi,) or np.any((phi < 0) | (phi > 1)) or not np.all(np.isfinite(phi)):
            raise ParameterError(f"phi must be {self.observation.nphi} values in [0, 1], got {phi}")
        self.phi = phi.copy()

    def observe(self) -> np.ndarray:
        """A noisy observation of the current state (what the operator perceives)."""
        return self.observation.sample(self.rng, self.x, self.theta, self.phi)

    def _noise_factor(self) -> np.ndarray:
        if self._factor is None or not np.array_equal(self._factor_theta, self.theta):
            self._factor = self.model.process_noise_factor(self.theta)
            self._factor_theta = self.theta.copy()
        return self._factor

    def step(self, u: np.ndarray) -> np.ndarray:
        """Advance by dt with human force u (nu,); returns the new state."""
        u = np.asarray(u, dtype=float)
        if u.shape != (self.model.nu,) or not np.all(np.isfinite(u)):
            raise ParameterError(f"human force must be {self.model.nu} finite values, got {u}")
        x = self.model.step(self.x, u, self.theta)
        if self.process_noise:
            factor = self._noise_factor()
            x = x + factor @ self.rng.standard_normal(factor.shape[1])
        self.x = x
        self.k += 1
        self.t = self.k * self.model.params.dt
        return x

    @property
    def robot_position(self) -> np.ndarray:
        return self.x[self.model.layout["robot_position"]].copy()

    @property
    def robot_velocity(self) -> np.ndarray:
        return self.x[self.model.layout["robot_velocity"]].copy()
