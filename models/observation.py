"""Observation and information model (thesis eq. 4.6, 4.1.3): y = h(x, theta) + v,
v ~ N(0, R(x, theta, phi)).

What the operator perceives. Everything that comes from the remote side (video, rendered
forces, displayed indicators) arrives through the channel, so it is a function of the delayed
robot pose x_r' = x_r[k-d]; only the operator's own hand (proprioception of the handle) is
immediate. Rows (:meth:`ObservationModel.row_names`)::

    handle_position (n)        proprioception of the handle                 std sigma_p
    robot_visual (n)           the robot pose relative to the target, seen   std sigma_v0 + sigma_v1 * dist
                               in the video: noisier the farther away (4.1.2)
    contact_force (m<=3)       contact force felt at the handle              log var = c log s_c^2 + (1-c) log s_f^2,
                               (informative in contact, ~useless in free     c = |F|^2/(|F|^2 + F0^2)
                               space; absent if the model renders no contact force)
    distance (1)               cue: the displayed distance to the target     cue-dependent
    alignment_linear (2)       cue: lateral offset to the target axis (3/6-DoF)
    alignment_rotational (3)   cue: orientation error (6-DoF only)
    force_warning (1)          cue: contact force magnitude
    torque_warning (1)         cue: wrist torque from lateral contact (3/6-DoF)

The information structure phi (:data:`INFO_CUES`, entries in [0, 1]) switches the cue rows: a
row's log-variance is interpolated between ``inactive_std`` (phi = 0: variance 1e12, the row
carries no information — a Kalman gain below 1e-12 of the prior) and its cue std (phi = 1), so
that a cue "adds or sharpens" a row while all shapes stay fixed for batching.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from .config import ConfigError, build, load_toml, require_positive
from .symbolic import CasadiOps, CompiledFunction, NumpyOps, Ops
from .teleop import TeleopModel
from .vocabulary import Cue

__all__ = ["INFO_CUES", "ObservationParams", "ObservationModel"]

#: The information-carrying cues, in the order of the phi vector.
INFO_CUES: tuple[Cue, ...] = (
    Cue.distance,
    Cue.alignment_linear,
    Cue.alignment_rotational,
    Cue.force_warning,
    Cue.torque_warning,
)


@dataclasses.dataclass(frozen=True)
class ObservationParams:
    """Noise levels of the operator's perception (all standard deviations)."""

    proprioception_std: float = 0.002  # own handle position [m] / [rad]
    visual_std_at_target: float = 0.002  # robot position seen at the target [m]
    visual_std_per_metre: float = 0.05  # growth of the visual std with distance [m/m]
    visual_orientation_std: float = 0.05  # robot orientation seen in the video [rad] (6-DoF)
    force_std_contact: float = 0.5  # felt contact force in contact [N]
    force_std_free: float = 50.0  # felt "contact force" in free space [N] (nearly no information)
    contact_force_scale: float = 1.0  # F0 of the contact indicator [N]
    distance_std: float = 0.0005  # distance cue [m]
    alignment_linear_std: float = 0.0005  # lateral alignment cue [m]
    alignment_rotational_std: float = 0.005  # rotational alignment cue [rad]
    force_warning_std: float = 0.2  # force warning: force magnitude [N]
    torque_warning_std: float = 0.01  # torque warning: torque magnitude [N m]
    inactive_std: float = 1e6  # std of a cue row that is switched off
    distance_smoothing: float = 0.001  # eps in sqrt(|e|^2 + eps^2) for |e| [m]

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            require_positive(f"observation.{f.name}", getattr(self, f.name))

    @classmethod
    def from_config(cls, source: str | Path = "teleop", section: str = "observation") -> ObservationParams:
        data = load_toml(source)
        if section not in data:
            return cls()
        if not isinstance(data[section], dict):
            raise ConfigError(f"{source} [{section}] must be a table")
        return build(cls, data[section], f"{source} [{section}]")


class ObservationModel:
    """h(x, theta), its Jacobian and R(x, theta, phi) as CasADi Functions, with a batched numpy
    path for the same expressions."""

    def __init__(self, model: TeleopModel, params: ObservationParams | None = None) -> None:
        self.model = model
        self.params = params or ObservationParams()
        self.n = model.n
        self.m_lin = min(self.n, 3)
        self._renders_contact = model.params.contact.feedback_gain > 0.0
        self._rows = self._row_layout()
        self.ny = sum(size for _, size in self._rows)
        self.nphi = len(INFO_CUES)
        self._build_casadi()

    # ---- layout ---------------------------------------------------------------------------

    def _row_layout(self) -> list[tuple[str, int]]:
        rows = [
            ("handle_position", self.n),
            ("robot_visual", self.n),
            ("contact_force", self.m_lin),
            ("distance", 1),
        ]
        if self.n >= 3:
            rows.append(("alignment_linear", 2))
        if self.n == 6:
            rows.append(("alignment_rotational", 3))
        rows.append(("force_warning", 1))
        if self.n >= 3:
            rows.append(("torque_warning", 1))
        return rows

    @property
    def blocks(self) -> dict[str, slice]:
        out, i = {}, 0
        for name, size in self._rows:
            out[name] = slice(i, i + size)
            i += size
        return out

    def row_names(self) -> tuple[str, ...]:
        names: list[str] = []
        for name, size in self._rows:
            names += [f"{name}[{i}]" for i in range(size)] if size > 1 else [name]
        return tuple(names)

    @staticmethod
    def phi(cues: Any = ()) -> np.ndarray:
        """The phi vector (len(INFO_CUES),) with 1 for each information cue in ``cues``."""
        active = {Cue(c) for c in cues}
        return np.array([1.0 if c in active else 0.0 for c in INFO_CUES])

    # ---- expressions ------------------------------------------------------------------------

    def _quantities(self, ops: Ops, x: Any, theta: Any) -> dict[str, Any]:
        mdl = self.model
        n, d = mdl.n, mdl.d
        z, hist_h, hist_r = ops.split(x, [4 * n, d * n, d * n])
        x_h = ops.split(z, [n, 3 * n])[0]
        _, xr_seen = mdl._sources(ops, z, hist_h, hist_r)
        _, _, _, _, target = mdl._split_theta(ops, theta)
        rel = xr_seen - target
        rel_lin = mdl._translation(ops, rel)
        eps = self.params.distance_smoothing
        dist = ops.sqrt(ops.sumsq(rel_lin) + eps * eps)
        f_seen, _ = mdl._contact(ops, xr_seen, None)
        f_lin = mdl._translation(ops, ops.rotate(mdl._rot.T, f_seen))
        f_sq = ops.sumsq(f_lin)
        f_mag = ops.sqrt(f_sq + 1e-6)  # smooth |F| [N]
        lat = mdl._translation(ops, mdl._lateral(ops, f_seen))
        torque = mdl.params.contact.lever_arm * ops.sqrt(ops.sumsq(lat) + 1e-6)
        return {
            "x_h": x_h,
            "rel": rel,
            "rel_lin": rel_lin,
            "dist": dist,
            "force": f_lin,
            "force_sq": f_sq,
            "force_mag": f_mag,
            "torque": torque,
        }

    def _h_expr(self, ops: Ops, x: Any, theta: Any) -> Any:
        q = self._quantities(ops, x, theta)
        parts = [q["x_h"], q["rel"], q["force"], q["dist"]]
        if self.n >= 3:
            parts.append(ops.split(q["rel_lin"], [2, 1])[0])
        if self.n == 6:
            parts.append(ops.split(q["rel"], [3, 3])[1])
        parts.append(q["force_mag"])
        if self.n >= 3:
            parts.append(q["torque"])
        return ops.concat(parts)

    def _cue_variance(self, ops: Ops, phi_i: Any, active_std: float) -> Any:
        off = math.log(self.params.inactive_std**2)
        on = math.log(active_std**2)
        return ops.exp(off + phi_i * (on - off))

    def _r_expr(self, ops: Ops, x: Any, theta: Any, phi: Any) -> Any:
        """Diagonal of R(x, theta, phi) (ny,)."""
        p = self.params
        q = self._quantities(ops, x, theta)
        one = 1.0 + 0.0 * q["dist"]
        rep = lambda scalar, k: ops.concat([scalar] * k)  # noqa: E731
        vis_lin = (p.visual_std_at_target + p.visual_std_per_metre * q["dist"]) ** 2
        visual = [rep(vis_lin, self.m_lin)]
        if self.n == 6:
            visual.append(rep(one * p.visual_orientation_std**2, 3))
        if self._renders_contact:
            c = q["force_sq"] / (q["force_sq"] + p.contact_force_scale**2)
            log_free, log_contact = math.log(p.force_std_free**2), math.log(p.force_std_contact**2)
            force_var = ops.exp(log_free + c * (log_contact - log_free))
        else:
            force_var = one * p.inactive_std**2
        phis = [ops.component(phi, i) for i in range(len(INFO_CUES))]
        parts = [rep(one * p.proprioception_std**2, self.n), *visual, rep(force_var, self.m_lin)]
        parts.append(self._cue_variance(ops, phis[0], p.distance_std))
        if self.n >= 3:
            parts.append(rep(self._cue_variance(ops, phis[1], p.alignment_linear_std), 2))
        if self.n == 6:
            parts.append(rep(self._cue_variance(ops, phis[2], p.alignment_rotational_std), 3))
        parts.append(self._cue_variance(ops, phis[3], p.force_warning_std))
        if self.n >= 3:
            parts.append(self._cue_variance(ops, phis[4], p.torque_warning_std))
        return ops.concat(parts)

    def _build_casadi(self) -> None:
        ops = CasadiOps()
        mdl = self.model
        x = ca.SX.sym("x", mdl.nx)
        th = ca.SX.sym("theta", mdl.ntheta)
        phi = ca.SX.sym("phi", self.nphi)
        y = self._h_expr(ops, x, th)
        r = self._r_expr(ops, x, th, phi)
        self.h = ca.Function("h", [x, th], [y], ["x", "theta"], ["y"])
        self.h_jacobian = ca.Function("h_jacobian", [x, th], [ca.jacobian(y, x)], ["x", "theta"], ["C"])
        self.r_diag = ca.Function("r_diag", [x, th, phi], [r], ["x", "theta", "phi"], ["r"])
        self._h_fast = CompiledFunction(self.h)
        self._c_fast = CompiledFunction(self.h_jacobian, as_matrix=True)
        self._r_fast = CompiledFunction(self.r_diag)

    # ---- numeric API --------------------------------------------------------------------

    def observe(self, x: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """h(x, theta) (ny,)."""
        return self._h_fast(x, theta)[0]

    def jacobian(self, x: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """C = dh/dx (ny, nx)."""
        return self._c_fast(x, theta)[0]

    def noise_cov(self, x: np.ndarray, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """R(x, theta, phi) (ny, ny), diagonal."""
        return np.diag(self._r_fast(x, theta, phi)[0])

    def noise_var(self, x: np.ndarray, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """diag R(x, theta, phi) (ny,)."""
        return self._r_fast(x, theta, phi)[0]

    def observe_batch(self, x: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """h for a batch: x (B, nx), theta (B, ntheta) or (ntheta,) -> (B, ny)."""
        x, theta = self._batch(x, theta)
        return self._h_expr(NumpyOps(), x, theta)

    def noise_var_batch(self, x: np.ndarray, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """diag R for a batch -> (B, ny)."""
        x, theta = self._batch(x, theta)
        phi = np.broadcast_to(np.atleast_2d(np.asarray(phi, dtype=float)), (x.shape[0], self.nphi))
        return self._r_expr(NumpyOps(), x, theta, phi)

    def sample(self, rng: np.random.Generator, x: np.ndarray, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """One observation y = h(x) + v with v ~ N(0, R) (R is diagonal: its Cholesky factor is
        the elementwise square root)."""
        std = np.sqrt(self.noise_var(x, theta, phi))
        return self.observe(x, theta) + std * rng.standard_normal(self.ny)

    def _batch(self, x: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = np.atleast_2d(np.asarray(x, dtype=float))
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        b = max(x.shape[0], theta.shape[0])
        return np.broadcast_to(x, (b, self.model.nx)), np.broadcast_to(theta, (b, self.model.ntheta))
