"""The compiled EKF step (follower/ekf.py kernels) equals the numpy reference path.

Two followers with the same seed are fed the same observation sequence (recorded from the
reference follower closing the loop in the model-level world): every force, belief mean,
covariance and update diagnostic must agree to round-off. Tolerance 1e-12 (absolute on forces
of ~1-15 N and on means of ~0.1 m; relative on covariances): the kernels use other summation
orders and a Cholesky instead of an LU solve, nothing else; measured differences are ~1e-14.
"""

from __future__ import annotations

import numpy as np
import pytest

from teleonudge.follower.ekf import CompiledModelFunctions
from teleonudge.follower.lqg import TaskPhases, derive_gains
from teleonudge.follower.operator import FollowerOperator, GroundTruthPhases, OperatorParams
from teleonudge.models.config import ParameterError
from teleonudge.models.observation import ObservationModel
from teleonudge.models.params import TeleopParams
from teleonudge.models.teleop import TeleopModel
from teleonudge.models.vocabulary import AssistParams, Cue
from teleonudge.models.world import ModelWorld

TARGET = np.array([0.55, 0.05, 0.20])


def _setup(operator: OperatorParams):
    params = TeleopParams.from_config()
    phases = TaskPhases.from_config("insertion")
    gains = derive_gains(params, phases)
    model = TeleopModel(params)
    obs = ObservationModel(model)
    functions = CompiledModelFunctions.create(model, obs)
    if functions is None:
        pytest.skip("numba or a C compiler is unavailable: no compiled path to compare")
    return params, phases, gains, model, obs, functions


def _pair(model, obs, gains, operator, functions, seed, phi, theta):
    x0 = model.rest_state(theta)
    plain = FollowerOperator(model, obs, gains, operator, np.random.default_rng(seed), x0, theta, phi)
    fast = FollowerOperator(model, obs, gains, operator, np.random.default_rng(seed), x0, theta, phi, compiled=functions)
    return plain, fast


@pytest.mark.parametrize("operator", [OperatorParams(), OperatorParams(reaction_delay=0.02, uncertainty_scaling=False)],
                         ids=["no-delay", "delay-unscaled"])
def test_compiled_step_equals_reference(operator):
    params, phases, gains, model, obs, functions = _setup(operator)
    truth = GroundTruthPhases(phases, model)
    theta = model.theta(AssistParams.base(), TARGET)
    phi = obs.phi((Cue.distance, Cue.force_warning))  # cue rows with their shown variances
    plain, fast = _pair(model, obs, gains, operator, functions, 7, phi, theta)
    world = ModelWorld(model, obs, model.rest_state(theta), theta, np.random.default_rng(1), phi, True)
    for k in range(400):  # 4 s: approach and the first phase switches
        phase = truth.update(world.robot_position, TARGET, world.t)
        goal = truth.target_for(phase, TARGET)
        theta = theta.copy()
        theta[4:] = goal
        world.set_theta(theta)
        y = world.observe()
        r = obs.noise_var(fast.belief.mean, theta, phi) if k % 2 else None  # both entry points
        u_ref = plain.act(y, theta, phi, phase, goal)
        u_fast = fast.act(y, theta, phi, phase, goal, noise_var=r)
        np.testing.assert_allclose(u_fast, u_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(fast.belief.mean, plain.belief.mean, rtol=0, atol=1e-12)
        scale = np.max(np.abs(plain.belief.cov))
        np.testing.assert_allclose(fast.belief.cov, plain.belief.cov, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(fast.belief.cov_post, plain.belief.cov_post, rtol=0, atol=1e-12 * scale)
        a, b = fast.belief.last_update, plain.belief.last_update
        np.testing.assert_allclose(a.innovation, b.innovation, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.gain, b.gain, rtol=1e-10, atol=1e-12)
        # NIS and log-likelihood are diagnostics: hidden cue rows carry R = 1e12, so cond(S) reaches
        # ~1e17 and the two solves' forward errors differ at ~1e-10 relative (the state quantities
        # above are unaffected: those rows' gains are ~1e-12)
        assert a.nis == pytest.approx(b.nis, rel=1e-8) and a.log_likelihood == pytest.approx(b.log_likelihood, rel=1e-8)
        assert fast.last_alpha == pytest.approx(plain.last_alpha, rel=1e-12)
        np.testing.assert_array_equal(fast.last_command.shape, plain.last_command.shape)
        world.step(u_ref)
    # the same random stream was consumed
    assert fast.rng.standard_normal() == plain.rng.standard_normal()


def test_compiled_step_refuses_bad_observations():
    params, phases, gains, model, obs, functions = _setup(OperatorParams())
    theta = model.theta(AssistParams.base(), TARGET)
    phi = obs.phi(())
    _, fast = _pair(model, obs, gains, OperatorParams(), functions, 0, phi, theta)
    y = obs.observe(fast.belief.mean, theta)
    y[obs.blocks["distance"].start] = np.nan
    with pytest.raises(ParameterError, match="distance"):
        fast.act(y, theta, phi, phases.names[0], TARGET)
    with pytest.raises(ParameterError, match="entries"):
        fast.act(y[:-1], theta, phi, phases.names[0], TARGET)
