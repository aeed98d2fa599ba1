"""The follower operator (thesis 4.1.2): an LQG controller acting on the operator's EKF belief,
u_h = u_ref - alpha(Sigma) K_p (mu - x_ref) (eq. 4.12 about the phase equilibrium), with phase
switching from ground truth or an HSMM, a reaction delay and motor noise.

The same object steps the model-level world (:class:`~teleonudge.models.world.ModelWorld`) and
will push the plant's virtual haptic handle: each control step it receives what the operator
perceives (an observation vector y) and returns the force it applies to the handle.
"""

from __future__ import annotations

import collections
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from teleonudge.models.config import ParameterError, build, load_toml, require_nonnegative, require_positive
from teleonudge.models.observation import ObservationModel
from teleonudge.models.teleop import TeleopModel

from . import ekf as _ekf
from .ekf import BeliefEKF, CompiledModelFunctions, UpdateResult
from .lqg import GainSet, TaskPhases, design_model, phase_reference

__all__ = ["OperatorParams", "GroundTruthPhases", "FollowerOperator"]


@dataclasses.dataclass(frozen=True)
class OperatorParams:
    """Individual characteristics of a simulated operator."""

    reaction_delay: float = 0.0  # [s] between belief and applied force; whole model steps
    motor_noise_std: float = 0.2  # constant motor noise std per axis [N]
    motor_noise_fraction: float = 0.05  # signal-dependent motor noise std per |u| [-] (Harris & Wolpert 1998)
    max_force: float = 15.0  # largest force applied per axis [N]
    prior_position_std: float = 0.01  # initial belief std of positions [m]
    prior_velocity_std: float = 0.02  # initial belief std of velocities [m/s]
    uncertainty_scaling: bool = True  # scale the gain by alpha(Sigma) (lqg.UncertaintyScaling)

    def __post_init__(self) -> None:
        require_nonnegative("operator.reaction_delay", self.reaction_delay)
        require_nonnegative("operator.motor_noise_std", self.motor_noise_std)
        require_nonnegative("operator.motor_noise_fraction", self.motor_noise_fraction)
        require_positive("operator.max_force", self.max_force)
        require_positive("operator.prior_position_std", self.prior_position_std)
        require_positive("operator.prior_velocity_std", self.prior_velocity_std)

    @classmethod
    def from_config(cls, source: str | Path = "follower/operator", section: str = "operator") -> OperatorParams:
        data = load_toml(source)
        return build(cls, data.get(section, {}), f"{source} [{section}]")


class GroundTruthPhases:
    """The task's phases advanced from the true state: the next phase starts once the robot is
    within the current phase's tolerance of its reference (clock-free)."""

    def __init__(self, phases: TaskPhases, model: TeleopModel) -> None:
        self.phases = phases
        self.model = model
        self.index = 0
        self.entered_at: list[float | None] = [0.0] + [None] * (len(phases.phases) - 1)
        self.completed_at: float | None = None

    @property
    def current(self) -> str:
        return self.phases.phases[self.index].name

    @property
    def done(self) -> bool:
        """True once the last phase's reference has been reached."""
        return self.completed_at is not None

    def target_for(self, phase: str, targets: dict[str, np.ndarray] | np.ndarray) -> np.ndarray:
        """The task target a phase refers to: ``targets["pick"]`` or ``targets["place"]`` (an
        array stands for both)."""
        if isinstance(targets, dict):
            return np.asarray(targets[self.phases[phase].target], dtype=float)
        return np.asarray(targets, dtype=float)

    def reference(self, phase: str, targets: dict[str, np.ndarray] | np.ndarray) -> np.ndarray:
        """The robot position the phase aims at: its target plus the phase offset."""
        spec = self.phases[phase]
        offset = np.zeros(self.model.n)
        k = min(len(spec.reference_offset), self.model.n)
        offset[:k] = spec.reference_offset[:k]
        return self.target_for(phase, targets) + offset

    def update(self, robot_position: np.ndarray, targets: dict[str, np.ndarray] | np.ndarray, t: float) -> str:
        """Advance if the current phase's reference is reached (within its tolerance); returns
        the phase in force."""
        spec = self.phases.phases[self.index]
        err = np.linalg.norm((robot_position - self.reference(spec.name, targets))[: min(self.model.n, 3)])
        if err <= spec.tolerance:
            if self.index + 1 < len(self.phases.phases):
                self.index += 1
                self.entered_at[self.index] = t
            elif self.completed_at is None:
                self.completed_at = t
        return self.current


class FollowerOperator:
    """LQG on the EKF belief, with reaction delay and motor noise.

    ``model`` is the operator's *internal* model (it may differ from the world's: that is the
    model mismatch the studies sweep); ``gains`` were derived for it (checked)."""

    def __init__(
        self,
        model: TeleopModel,
        observation: ObservationModel,
        gains: GainSet,
        params: OperatorParams,
        rng: np.random.Generator,
        x0: np.ndarray,
        theta: np.ndarray,
        phi: np.ndarray | None = None,
        compiled: CompiledModelFunctions | None = None,
    ) -> None:
        if gains.params.fingerprint() != model.params.fingerprint():
            diffs = gains.params.differences(model.params)
            raise ParameterError("gains were derived for a different operator model: " + "; ".join(diffs))
        self.model = model
        self.observation = observation
        self.gains = gains
        self.params = params
        self.rng = rng
        self._design = design_model(model.params)
        dt = model.params.dt
        steps = params.reaction_delay / dt
        if abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
            raise ParameterError(
                f"operator.reaction_delay = {params.reaction_delay} s is not a whole number of steps of dt = {dt} s"
            )
        self.reaction_steps = int(round(steps))
        cov = self._prior_cov()
        self.belief = BeliefEKF(model, observation, np.asarray(x0, dtype=float), cov, theta, phi)
        hold = model.holding_force(np.asarray(x0, dtype=float), theta)
        self._pending: collections.deque[np.ndarray] = collections.deque([hold] * self.reaction_steps)
        self.last_command = hold
        self.last_alpha = 1.0
        #: the compiled EKF step (:class:`~teleonudge.follower.ekf.CompiledModelFunctions` of
        #: this model and observation model; None: the numpy reference path). Same numbers to round-off.
        self.compiled = compiled
        self._rp = model.layout["robot_position"]
        self._no_forward = np.zeros((0, model.nu))
        self._no_noise = np.zeros(0)  # no perception noise to add (act: y as given)
        # the compiled law's scalars (frozen parameters and gains: converted once)
        unc = gains.phases.uncertainty
        self._law_scalars = (self._rp.start, self._rp.stop, float(unc.kappa), float(unc.sigma_ref),
                             bool(params.uncertainty_scaling), float(params.max_force))
        self._sizes = (model.nx, observation.ny, model.nu)
        self._block_offsets = _ekf.step_block_offsets(model.nx, observation.ny, model.nu)
        self._draws = np.empty(observation.ny + model.nu)  # act_perceiving's normals: perception, then motor noise
        self._draw_views = (self._draws[:observation.ny], self._draws[observation.ny:])
        self._kernel_args_of: CompiledModelFunctions | None = None
        self._step_inputs: tuple[Any, ...] | None = None  # the last compiled step's (key, theta, phi, theta_c, reference, Q)
        self._kernel_args: tuple[Any, ...] = ()
        self._noise_std, self._noise_fraction = float(params.motor_noise_std), float(params.motor_noise_fraction)
        #: the same constants packed for ekf.compiled_step_packed
        self._law = np.array([*self._law_scalars[:4], 1.0 if self._law_scalars[4] else 0.0, self._law_scalars[5],
                              self._noise_std, self._noise_fraction])

    def _prior_cov(self) -> np.ndarray:
        lay, p = self.model.layout, self.params
        var = np.zeros(self.model.nx)
        for name in ("handle_position", "robot_position", "handle_history", "robot_history"):
            var[lay[name]] = p.prior_position_std**2
        for name in ("handle_velocity", "robot_velocity"):
            var[lay[name]] = p.prior_velocity_std**2
        return np.diag(var)

    def command(self, theta: np.ndarray, phase: str, target: np.ndarray) -> np.ndarray:
        """The intended force for the current belief: u_ref - alpha K (mu - x_ref), clamped."""
        th = np.array(theta, dtype=float)
        th[4:] = target
        x_ref, u_ref, k = self._reference(phase, th)
        alpha = 1.0
        if self.params.uncertainty_scaling:
            var = float(np.mean(self.belief.variance_of("robot_position")))
            alpha = self.gains.phases.uncertainty.factor(var)
        self.last_alpha = alpha
        u = u_ref - alpha * (k @ (self.belief.mean - x_ref))
        return np.clip(u, -self.params.max_force, self.params.max_force)

    #: the :meth:`command` the compiled kernel reproduces (with :meth:`compiled_command_inputs`).
    #: A subclass that overrides ``command`` runs the numpy path unless it sets this to its own
    #: ``command`` (and overrides :meth:`compiled_command_inputs` to match it).
    compiled_command = command

    def compiled_command_inputs(self, theta: np.ndarray) -> tuple[np.ndarray, float]:
        """What the compiled kernel needs to reproduce :meth:`command` at ``theta`` (its target
        entries set): the inputs (m, nu) [N], oldest first, to predict the posterior mean
        through with the model's f_d before the LQG law (0 rows: the posterior itself), and the
        feedback gain factor g [-] (u = clip(u_ref + g (u_lqg - u_ref)); 1: none)."""
        return self._no_forward, 1.0

    def _reference(self, phase: str, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x_ref, u_ref, K) of a phase at theta (whose target entries are set), recomputed only
        when the phase or theta changes."""
        key = (phase, theta.tobytes())
        if getattr(self, "_ref_key", None) != key:
            spec = self.gains.phases[phase]
            x_ref, u_ref = phase_reference(self._design, theta, spec, theta[4:])
            # K is the grid point nearest to the assist entries theta[:4] (GainSet.gain): looked
            # up again only when they or the phase change, not at every new target
            gain_key = (phase, theta[:4].tobytes())
            if getattr(self, "_gain_key", None) != gain_key:
                self._gain = self.gains.gain(phase, theta)
                self._gain_key = gain_key
            self._ref = (x_ref, u_ref, self._gain)
            self._ref_key = key
        return self._ref

    def act(self, y: np.ndarray, theta: np.ndarray, phi: np.ndarray, phase: str, target: np.ndarray,
            noise_var: np.ndarray | None = None) -> np.ndarray:
        """One control step: fuse y, choose the force, apply it after the reaction delay with
        motor noise, and predict the belief with the executed (intended) force.

        ``noise_var``: diag R (ny,) at the current belief mean, theta and phi if the caller has
        it already (the plant's driver samples its observation noise from it); else computed."""
        if self.compiled is not None and type(self).command is type(self).compiled_command:  # else a subclass's own command: numpy
            return self._act_compiled(y, theta, phi, phase, target, noise_var, False)
        self.belief.theta = np.asarray(theta, dtype=float).copy()
        self.belief.phi = np.asarray(phi, dtype=float).copy()
        self.belief.update(y)
        u_cmd = self.command(theta, phase, target)
        if self.reaction_steps:
            self._pending.append(u_cmd)
            u_exec = self._pending.popleft()
        else:
            u_exec = u_cmd
        std = self.params.motor_noise_std + self.params.motor_noise_fraction * np.abs(u_exec)
        u_applied = u_exec + std * self.rng.standard_normal(u_exec.shape)
        self.belief.predict(u_exec)  # efference copy: the operator knows what it meant to do
        self.last_command = u_exec
        return u_applied

    def act_perceiving(self, y_clean: np.ndarray, theta: np.ndarray, phi: np.ndarray, phase: str,
                       target: np.ndarray) -> np.ndarray:
        """:meth:`act` on ``y_clean`` (ny,) plus perception noise v ~ N(0, R(mu, theta, phi)), the
        observation covariance at the operator's own belief mean, drawn from its generator (ny
        standard normals, before the motor noise's). The plant's driver perceives this way: the
        plant has no model state to evaluate R at. The compiled path draws, adds and fuses in
        one kernel call (the same numbers as the steps one by one)."""
        if self.compiled is not None and type(self).command is type(self).compiled_command:
            return self._act_compiled(y_clean, theta, phi, phase, target, None, True)
        r = self.observation.noise_var(self.belief.mean, theta, phi)
        y = np.asarray(y_clean, dtype=float) + np.sqrt(r) * self.rng.standard_normal(r.shape)
        return self.act(y, theta, phi, phase, target, noise_var=r)

    def _compiled_arguments(self, F: CompiledModelFunctions) -> tuple[Any, ...]:
        """The kernels' leading arguments that change only with the compiled functions: their
        addresses and buffers (looked up once per ``self.compiled``, not per step)."""
        if self._kernel_args_of is not F:
            self._kernel_args = (F.addresses, F.x, F.u, F.theta, F.phi, F.out[0], F.out[1], F.out[2], F.out[3], F.out[4])
            self._kernel_args_of = F
        return self._kernel_args

    def _raise_bad_observation(self, y: np.ndarray, theta: np.ndarray, phi: np.ndarray, perceive: bool) -> None:
        """The error of a compiled step's status 1 (a non-finite observation, or with
        ``perceive`` a perceived y + sqrt(R) z that is not finite), naming the observation rows:
        evaluated here, on the error path only, so the normal step pays nothing for it."""
        names = self.observation.row_names()
        bad = [names[i] for i in np.nonzero(~np.isfinite(y))[0]]
        if bad:
            raise ParameterError(f"observation has non-finite entries: {bad}")
        if perceive:
            r = np.asarray(self.observation.noise_var(self.belief.mean, theta, phi), dtype=float)
            nonfinite = [names[i] for i in np.nonzero(~np.isfinite(r))[0]]
            negative = [names[i] for i in np.nonzero(r < 0.0)[0]]
            if nonfinite or negative:
                raise ParameterError(
                    f"perception noise variance R(mu, theta, phi) must be finite and >= 0 in every row; "
                    f"not finite in {nonfinite}, negative in {negative} (check phi: entries in [0, 1], "
                    f"and the observation parameters)")
        raise ParameterError("perceived observation y + sqrt(R) z is not finite (R and y are finite)")

    def _act_compiled(self, y: np.ndarray, theta: np.ndarray, phi: np.ndarray, phase: str, target: np.ndarray,
                      noise_var: np.ndarray | None, perceive: bool) -> np.ndarray:
        """:meth:`act` (``perceive``: :meth:`act_perceiving`) through the compiled kernels of
        :mod:`~teleonudge.follower.ekf` (the same steps, in the same order, with the same random
        draws)."""
        ekf = _ekf
        b = self.belief
        theta = np.asarray(theta, dtype=float)
        phi = np.asarray(phi, dtype=float)
        target = np.asarray(target, dtype=float)
        # theta, phi, the target and the phase are mostly those of the previous step: then its
        # copies and reference are reused (the belief never mutates b.theta, b.phi)
        key = (phase, theta.tobytes(), phi.tobytes(), target.tobytes())
        inputs = self._step_inputs
        if inputs is None or inputs[0] != key:
            th, ph = theta.copy(), phi.copy()
            thc = th.copy()
            thc[4:] = target
            b.theta = th
            inputs = self._step_inputs = (key, th, ph, thc, *self._reference(phase, thc), b.process_noise())
        _, th, ph, thc, x_ref, u_ref, k, q = inputs
        b.theta, b.phi = th, ph
        y = np.asarray(y, dtype=float)
        nx, ny, nu = self._sizes
        if y.shape != (ny,):
            raise ParameterError(f"observation must have {ny} entries, got {y.shape}")
        have_r = noise_var is not None
        r_arg = np.asarray(noise_var, dtype=float) if have_r else y
        forward_u, gain_factor = self.compiled_command_inputs(thc)
        if forward_u is not self._no_forward:
            forward_u = np.ascontiguousarray(forward_u, dtype=float).reshape(-1, nu)
        if perceive:
            # the perception noise then the motor noise: one draw, the same numbers as two, into
            # a buffer the kernel reads within this call
            self.rng.standard_normal(out=self._draws)
            y_noise, noise = self._draw_views
        else:
            y_noise = self._no_noise
            noise = None
        if not self.reaction_steps:
            # one call: the motor noise is the next draw after the caller's, as in the numpy path;
            # the kernel fills one fresh block allocated here (cheaper than returning its own arrays)
            if noise is None:
                noise = self.rng.standard_normal(nu)
            o = self._block_offsets
            block = np.empty(o[9])
            F = self.compiled
            status, nis, loglik, alpha = ekf.compiled_step_packed(
                F.addresses, F.buffers, F.buffer_offsets, b.mean, b.cov, y, r_arg, have_r, th, ph, x_ref, u_ref, k, self._law,
                forward_u, thc, float(gain_factor), y_noise, q, noise, block)
        else:
            fargs = self._compiled_arguments(self.compiled)
            status, mean, cov, innov, s, gain, nis, loglik, u_cmd, alpha = ekf.compiled_update_command(
                *fargs[:9], b.mean, b.cov, y, r_arg, have_r, th, ph, x_ref, u_ref, k, *self._law_scalars, forward_u, thc,
                float(gain_factor), y_noise)
        if status == 1:
            self._raise_bad_observation(y, th, ph, perceive)
        if status == 2:
            raise ParameterError("innovation covariance S = C P C^T + R is not positive definite (check R)")
        self.last_alpha = alpha
        if not self.reaction_steps:
            b._set_compiled_update(block, nis, loglik)  # posterior and diagnostics: views made when read
            u_exec = block[o[5]:o[6]]
            b.mean, b.cov = block[o[6]:o[7]], block[o[7]:o[8]].reshape(nx, nx)
            u_applied = block[o[8]:o[9]]
        else:
            b.mean_post, b.cov_post = mean, cov
            b.last_update = UpdateResult._of(mean, cov, innov, s, gain, nis, loglik)
            self._pending.append(u_cmd)
            u_exec = self._pending.popleft()
            if noise is None:
                noise = self.rng.standard_normal(nu)
            b.mean, b.cov, u_applied = ekf.compiled_predict(fargs[0], fargs[1], fargs[2], fargs[3], fargs[8], fargs[9], mean,
                                                            cov, np.asarray(u_exec, dtype=float), th, q, noise,
                                                            self._noise_std, self._noise_fraction)
        b.mean_prior, b.cov_prior = b.mean, b.cov
        self.last_command = u_exec
        return u_applied
