"""The participant's follower (studies/trial.py ``_Follower``: a Smith predictor over its reaction
delay and a feedback gain factor) on the compiled EKF step equals its numpy reference path.

For random initial states and targets, reaction delays of 0..8 model steps and gain factors
that change between steps, two ``_Follower`` with the same seed — one with the compiled model
functions (follower/ekf.py: the update, the mean predicted through the pending commands with the
compiled f_d, the LQG law on it, the predict with the executed command), one without — are fed
the same observations (from a model-level world closed by the reference follower). Commands,
applied forces, belief means (posterior and prior) and covariances agree to round-off.

Tolerance 1e-12 relative: on means absolutely (entries ~0.01-0.5 m and m/s), on covariances
relative to their largest entry, on forces and pending commands relative to the force range
(1e-12 x max_force = 1.5e-11 N). Why round-off only: the kernel uses other summation orders
(loops instead of BLAS) and a Cholesky instead of an LU solve, and its f_d is the same CasADi
expression compiled without fast-math. Measured worst over delays 0..8 and 150 steps: means
5.5e-15, covariances 2.6e-15 relative, forces 1.5e-14 N without delay and 4.8e-13 N at 8
steps (the LQG gains, up to ~1.9e3 N/m, multiply the predicted means' ~1e-16 relative
differences, and each command feeds back through the pending queue into the next predictions).
"""

from __future__ import annotations

import numpy as np
import pytest

from teleonudge.follower.operator import FollowerOperator, GroundTruthPhases, OperatorParams
from teleonudge.models.vocabulary import AssistParams, Cue
from teleonudge.models.world import ModelWorld
from teleonudge.studies.trial import _Follower

TOL = 1e-12  # relative; see the module docstring


@pytest.fixture
def setup(compiled_follower_world):
    return compiled_follower_world


def _random_state(model, theta, rng):
    """The rest state at theta with the handle and robot displaced by a few cm and moving."""
    x = model.rest_state(theta).copy()
    lay = model.layout
    for name in ("handle_position", "robot_position"):
        x[lay[name]] += rng.normal(0.0, 0.03, size=lay[name].stop - lay[name].start)
    for name in ("handle_velocity", "robot_velocity"):
        x[lay[name]] += rng.normal(0.0, 0.05, size=lay[name].stop - lay[name].start)
    return x


@pytest.mark.parametrize("delay_steps", range(9))
def test_compiled_delayed_follower_equals_numpy(setup, delay_steps, follower_pair_step):
    params, phases, gains, model, obs, functions = setup
    rng = np.random.default_rng(100 + delay_steps)
    target = np.array([0.55, 0.05, 0.20]) + rng.normal(0.0, 0.05, 3)
    operator = OperatorParams(reaction_delay=delay_steps * params.dt, uncertainty_scaling=bool(delay_steps % 2 == 0))
    theta = model.theta(AssistParams.base(), target)
    phi = obs.phi((Cue.distance, Cue.force_warning))
    x0 = _random_state(model, theta, rng)
    plain = _Follower(model, obs, gains, operator, np.random.default_rng(7), x0, theta, phi)
    fast = _Follower(model, obs, gains, operator, np.random.default_rng(7), x0, theta, phi, compiled=functions)
    assert fast.reaction_steps == delay_steps
    world = ModelWorld(model, obs, _random_state(model, theta, rng), theta, np.random.default_rng(1), phi, True)
    truth = GroundTruthPhases(phases, model)
    for k in range(150):
        gain = 1.0 if k % 3 == 0 else float(rng.uniform(0.3, 1.6))  # both branches of the gain factor
        plain.gain_factor = fast.gain_factor = gain
        theta, phase, goal, u_ref, u_fast = follower_pair_step(plain, fast, world, truth, obs, theta, phi, target, k)
        force_tol = TOL * operator.max_force  # [N]
        np.testing.assert_allclose(u_fast, u_ref, rtol=0, atol=force_tol)
        np.testing.assert_allclose(fast.last_command, plain.last_command, rtol=0, atol=force_tol)
        np.testing.assert_allclose(list(fast._pending), list(plain._pending), rtol=0, atol=force_tol)
        np.testing.assert_allclose(fast.belief.mean_post, plain.belief.mean_post, rtol=0, atol=TOL)
        np.testing.assert_allclose(fast.belief.mean, plain.belief.mean, rtol=0, atol=TOL)
        scale = np.max(np.abs(plain.belief.cov))
        np.testing.assert_allclose(fast.belief.cov, plain.belief.cov, rtol=0, atol=TOL * scale)
        np.testing.assert_allclose(fast.belief.cov_post, plain.belief.cov_post, rtol=0, atol=TOL * scale)
        assert fast.last_alpha == pytest.approx(plain.last_alpha, rel=TOL)
        world.step(u_ref)
    assert fast.rng.standard_normal() == plain.rng.standard_normal()  # the same random stream consumed


def test_forward_model_changes_the_command(setup):
    """The compiled path really predicts through the pending commands: with pending commands
    that differ from the hold force, the delayed _Follower's compiled command differs from a
    plain FollowerOperator's (no forward model) on the same belief, and equals the numpy
    _Follower.command on it."""
    params, phases, gains, model, obs, functions = setup
    target = np.array([0.55, 0.05, 0.20])
    operator = OperatorParams(reaction_delay=5 * params.dt, motor_noise_std=0.0, motor_noise_fraction=0.0)
    theta = model.theta(AssistParams.base(), target)
    phi = obs.phi(())
    x0 = model.rest_state(theta)
    args = (model, obs, gains, operator)
    smith = _Follower(*args, np.random.default_rng(0), x0, theta, phi, compiled=functions)
    plain = FollowerOperator(*args, np.random.default_rng(0), x0, theta, phi, compiled=functions)
    push = [np.array([4.0, -3.0, 2.0]) * (i + 1) for i in range(5)]
    for fo in (smith, plain):
        fo._pending.clear()
        fo._pending.extend(push)
    y = obs.observe(x0, theta)
    phase = phases.names[0]
    reference = _Follower(*args, np.random.default_rng(0), x0, theta, phi)  # numpy path
    reference._pending.clear()
    reference._pending.extend(push)
    reference.belief.update(y)
    expected = reference.command(theta, phase, target)
    smith.act(y, theta, phi, phase, target)
    plain.act(y, theta, phi, phase, target)
    np.testing.assert_allclose(smith._pending[-1], expected, rtol=0, atol=TOL * operator.max_force)
    assert np.max(np.abs(smith._pending[-1] - plain._pending[-1])) > 0.1  # [N]: the prediction matters


def test_subclass_overriding_command_runs_numpy_path(setup):
    """A FollowerOperator subclass with its own command() and no compiled equivalent declared
    is not run through the compiled kernels."""
    params, phases, gains, model, obs, functions = setup

    class Constant(FollowerOperator):
        def command(self, theta, phase, target):
            return np.full(model.nu, 1.5)

    theta = model.theta(AssistParams.base(), np.array([0.55, 0.05, 0.20]))
    phi = obs.phi(())
    x0 = model.rest_state(theta)
    fo = Constant(model, obs, gains, OperatorParams(), np.random.default_rng(0), x0, theta, phi, compiled=functions)
    fo.act(obs.observe(x0, theta), theta, phi, phases.names[0], theta[4:])
    np.testing.assert_array_equal(fo.last_command, np.full(model.nu, 1.5))
