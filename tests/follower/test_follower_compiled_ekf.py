"""The compiled EKF step (follower/ekf.py kernels) equals the numpy reference path.

Two followers with the same seed are fed the same observation sequence (recorded from the
reference follower closing the loop in the model-level world): every force, belief mean,
covariance and update diagnostic must agree to round-off. Tolerance 1e-12 (absolute on forces
of ~1-15 N and on means of ~0.1 m; relative on covariances): the kernels use other summation
orders and a Cholesky instead of an LU solve, nothing else; measured differences are ~1e-14.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from teleonudge.follower.lqg import TaskPhases, derive_gains
from teleonudge.follower.operator import FollowerOperator, GroundTruthPhases, OperatorParams
from teleonudge.models.config import ParameterError
from teleonudge.models.observation import ObservationModel
from teleonudge.models.params import TeleopParams
from teleonudge.models.teleop import TeleopModel
from teleonudge.models.vocabulary import AssistParams, Cue
from teleonudge.models.world import ModelWorld

TARGET = np.array([0.55, 0.05, 0.20])


def _pair(model, obs, gains, operator, functions, seed, phi, theta):
    x0 = model.rest_state(theta)
    plain = FollowerOperator(model, obs, gains, operator, np.random.default_rng(seed), x0, theta, phi)
    fast = FollowerOperator(model, obs, gains, operator, np.random.default_rng(seed), x0, theta, phi, compiled=functions)
    return plain, fast


@pytest.mark.parametrize("operator", [OperatorParams(), OperatorParams(reaction_delay=0.02, uncertainty_scaling=False)],
                         ids=["no-delay", "delay-unscaled"])
def test_compiled_step_equals_reference(operator, compiled_follower_world):
    params, phases, gains, model, obs, functions = compiled_follower_world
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


def test_compiled_step_refuses_bad_observations(compiled_follower_world):
    params, phases, gains, model, obs, functions = compiled_follower_world
    theta = model.theta(AssistParams.base(), TARGET)
    phi = obs.phi(())
    _, fast = _pair(model, obs, gains, OperatorParams(), functions, 0, phi, theta)
    y = obs.observe(fast.belief.mean, theta)
    y[obs.blocks["distance"].start] = np.nan
    with pytest.raises(ParameterError, match="distance"):
        fast.act(y, theta, phi, phases.names[0], TARGET)
    with pytest.raises(ParameterError, match="entries"):
        fast.act(y[:-1], theta, phi, phases.names[0], TARGET)


def test_process_noise_and_gain_caches_ignore_only_the_target():
    """Q and K are cached per assist entries theta[:4] (a moving target does not recompute
    them): that is exact only while neither reads the target. Q at two targets is the same
    array bit for bit, and the cached Q / K after a target move equal fresh ones; a changed
    assist parameter does recompute both."""
    params = TeleopParams.from_config()
    phases = TaskPhases.from_config("insertion")
    gains = derive_gains(params, phases)
    model = TeleopModel(params)
    obs = ObservationModel(model)
    theta = model.theta(AssistParams.base(), TARGET)
    moved = theta.copy()
    moved[4:] += np.array([0.07, -0.03, 0.11])
    assert np.array_equal(model.process_noise_cov(theta), model.process_noise_cov(moved))
    fo = FollowerOperator(model, obs, gains, OperatorParams(), np.random.default_rng(0), model.rest_state(theta), theta)
    phase = phases.phases[0].name
    fo.belief.theta = theta
    q0 = fo.belief.process_noise()
    _, _, k0 = fo._reference(phase, theta)
    fo.belief.theta = moved
    assert fo.belief.process_noise() is q0  # cached across the target move ...
    assert np.array_equal(q0, model.process_noise_cov(moved))  # ... and right there
    x_ref, u_ref, k1 = fo._reference(phase, moved)
    assert k1 is k0 and np.array_equal(k1, gains.gain(phase, moved))
    assert not np.array_equal(x_ref, fo._reference(phase, theta)[0])  # the reference itself follows the target
    stiffer = model.theta(dataclasses.replace(AssistParams.base(), guidance_scale=1.7), TARGET)
    assert not np.array_equal(stiffer[:4], theta[:4])
    fo.belief.theta = stiffer
    assert np.array_equal(fo.belief.process_noise(), model.process_noise_cov(stiffer))
    assert not np.array_equal(fo.belief.process_noise(), q0)
    assert np.array_equal(fo._reference(phase, stiffer)[2], gains.gain(phase, stiffer))


@pytest.mark.parametrize("operator", [OperatorParams(), OperatorParams(reaction_delay=0.02)], ids=["no-delay", "delay"])
def test_act_perceiving_is_noise_at_the_belief_then_act(operator, compiled_follower_world):
    """act_perceiving(y_clean) = act(y_clean + sqrt(R(mu)) z, noise_var=R) with z the next ny
    normals of the operator's generator (then the motor noise's): bit for bit on the compiled
    path (one kernel draws nothing itself: the same generator calls in the same order), and to
    round-off against the numpy path. The posterior and the update diagnostics, kept as the
    compiled step's block until read, are the same numbers once read, and setting one of them
    keeps the others."""
    params, phases, gains, model, obs, functions = compiled_follower_world
    theta = model.theta(AssistParams.base(), TARGET)
    phi = obs.phi((Cue.distance,))
    x0 = model.rest_state(theta)
    make = lambda compiled: FollowerOperator(model, obs, gains, operator, np.random.default_rng(3), x0, theta, phi,  # noqa: E731
                                             compiled=compiled)
    perceiving, explicit, plain = make(functions), make(functions), make(None)
    world = ModelWorld(model, obs, x0, theta, np.random.default_rng(2), phi, True)
    phase = phases.names[0]
    for _ in range(60):
        y_clean = obs.observe(world.x, theta)
        u = perceiving.act_perceiving(y_clean, theta, phi, phase, TARGET)
        r = obs.noise_var(explicit.belief.mean, theta, phi)
        y = y_clean + np.sqrt(r) * explicit.rng.standard_normal(obs.ny)
        u_explicit = explicit.act(y, theta, phi, phase, TARGET, noise_var=r)
        u_plain = plain.act_perceiving(y_clean, theta, phi, phase, TARGET)
        assert np.array_equal(u, u_explicit)
        for a, b in ((perceiving.belief.mean, explicit.belief.mean), (perceiving.belief.cov, explicit.belief.cov),
                     (perceiving.belief.mean_post, explicit.belief.mean_post),
                     (perceiving.belief.last_update.gain, explicit.belief.last_update.gain),
                     (perceiving.belief.last_update.innovation_cov, explicit.belief.last_update.innovation_cov)):
            assert np.array_equal(a, b)
        np.testing.assert_allclose(u, u_plain, rtol=0, atol=1e-12)
        np.testing.assert_allclose(perceiving.belief.mean, plain.belief.mean, rtol=0, atol=1e-12)
        world.step(u)
    assert perceiving.rng.standard_normal() == explicit.rng.standard_normal() == plain.rng.standard_normal()
    # a pending compiled update: setting the posterior mean keeps its covariance and UpdateResult
    b = perceiving.belief
    perceiving.act_perceiving(obs.observe(world.x, theta), theta, phi, phase, TARGET)
    b.mean_post = np.zeros(model.nx)
    assert b.cov_post is b.last_update.cov and not np.array_equal(b.last_update.mean, b.mean_post)
