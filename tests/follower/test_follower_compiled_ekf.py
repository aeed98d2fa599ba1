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
def test_compiled_step_equals_reference(operator, compiled_follower_world, follower_pair_step):
    params, phases, gains, model, obs, functions = compiled_follower_world
    truth = GroundTruthPhases(phases, model)
    theta = model.theta(AssistParams.base(), TARGET)
    phi = obs.phi((Cue.distance, Cue.force_warning))  # cue rows with their shown variances
    plain, fast = _pair(model, obs, gains, operator, functions, 7, phi, theta)
    world = ModelWorld(model, obs, model.rest_state(theta), theta, np.random.default_rng(1), phi, True)
    for k in range(400):  # 4 s: approach and the first phase switches
        theta, phase, goal, u_ref, u_fast = follower_pair_step(plain, fast, world, truth, obs, theta, phi, TARGET, k)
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


class _NegativeDistanceVariance(ObservationModel):
    """An observation model whose distance row has R < 0 (an invalid model, for the error)."""

    def _r_expr(self, ops, x, theta, phi):
        r = super()._r_expr(ops, x, theta, phi)
        sign = np.ones(self.ny)
        sign[self.blocks["distance"].start] = -1.0
        return r * sign


def test_compiled_perceiving_names_the_rows_of_a_bad_noise_variance(compiled_follower_world):
    """act_perceiving on the compiled path: an R that is not finite (phi far outside [0, 1]
    overflows the distance row's exp) or negative (a model built so) is refused naming the
    row and what is allowed, not reported as a non-finite observation."""
    params, phases, gains, model, obs, functions = compiled_follower_world
    theta = model.theta(AssistParams.base(), TARGET)
    phase = phases.names[0]
    phi = obs.phi(())
    phi[0] = -100.0  # distance cue: exp(log 1e12 + 100 * 42.8) = inf
    assert not np.isfinite(obs.noise_var(model.rest_state(theta), theta, phi)[obs.blocks["distance"].start])
    _, fast = _pair(model, obs, gains, OperatorParams(), functions, 0, phi, theta)
    y = obs.observe(fast.belief.mean, theta)
    with pytest.raises(ParameterError, match=r"not finite in \['distance'\], negative in \[\]"):
        fast.act_perceiving(y, theta, phi, phase, TARGET)

    from teleonudge.follower.ekf import CompiledModelFunctions

    negative = _NegativeDistanceVariance(model)
    phi = negative.phi(())
    assert negative.noise_var(model.rest_state(theta), theta, phi)[negative.blocks["distance"].start] < 0
    neg_functions = CompiledModelFunctions.create(model, negative)
    _, fast = _pair(model, negative, gains, OperatorParams(), neg_functions, 0, phi, theta)
    with pytest.raises(ParameterError, match=r"must be finite and >= 0.*not finite in \[\], negative in \['distance'\]"):
        fast.act_perceiving(y, theta, phi, phase, TARGET)
    # a non-finite clean observation is still reported as such, by row
    y_bad = y.copy()
    y_bad[obs.blocks["force_warning"].start] = np.inf
    _, fast = _pair(model, obs, gains, OperatorParams(), functions, 0, obs.phi(()), theta)
    with pytest.raises(ParameterError, match=r"observation has non-finite entries: \['force_warning'\]"):
        fast.act_perceiving(y_bad, theta, obs.phi(()), phase, TARGET)


def test_step_block_offsets_match_the_kernels_regions(compiled_follower_world, monkeypatch):
    """compiled_step_block writes its nine outputs at hand-written offsets o1..o8;
    step_block_offsets (where FollowerOperator reads them) must be the same: one compiled step's
    block, cut at step_block_offsets, equals the same step done by compiled_update_command then
    compiled_predict (the same code into separate arrays: bit for bit), and every entry of the
    block is written (filled with NaN first)."""
    from teleonudge.follower import ekf

    params, phases, gains, model, obs, functions = compiled_follower_world
    theta = model.theta(AssistParams.base(), TARGET)
    phi = obs.phi((Cue.distance,))
    _, fast = _pair(model, obs, gains, OperatorParams(), functions, 0, phi, theta)
    captured = []
    real = ekf.compiled_step_packed
    monkeypatch.setattr(ekf, "compiled_step_packed", lambda *args: captured.append(args) or real(*args))
    y = obs.observe(fast.belief.mean, theta)
    fast.act_perceiving(y, theta, phi, phases.names[0], TARGET)
    monkeypatch.undo()
    (args,) = captured
    (addr, buffers, offsets, mean, cov, y, r_in, have_r, th, ph, x_ref, u_ref, gain_k, law, forward_u, thc, gain_factor,
     y_noise, q, noise, block) = args
    nx, ny, nu = model.nx, obs.ny, model.nu
    o = ekf.step_block_offsets(nx, ny, nu)
    assert o[9] == block.size
    block = np.full(o[9], np.nan)
    status, nis, loglik, alpha = real(addr, buffers, offsets, mean, cov, y, r_in, have_r, th, ph, x_ref, u_ref, gain_k,
                                      law, forward_u, thc, gain_factor, y_noise, q, noise, block)
    assert status == 0 and not np.any(np.isnan(block))
    F = functions
    status, m_post, c_post, innov, s, gain, nis2, loglik2, u_cmd, alpha2 = ekf.compiled_update_command(
        F.addresses, F.x, F.u, F.theta, F.phi, F.out[0], F.out[1], F.out[2], F.out[3], mean, cov, y, r_in, have_r, th,
        ph, x_ref, u_ref, gain_k, int(law[0]), int(law[1]), law[2], law[3], law[4] != 0.0, law[5], forward_u, thc,
        gain_factor, y_noise)
    assert status == 0 and (nis2, loglik2, alpha2) == (nis, loglik, alpha)
    m_prior, c_prior, applied = ekf.compiled_predict(F.addresses, F.x, F.u, F.theta, F.out[3], F.out[4], m_post, c_post,
                                                     u_cmd, th, q, noise, law[6], law[7])
    for k, part in enumerate((m_post, c_post, innov, s, gain, u_cmd, m_prior, c_prior, applied)):
        assert np.array_equal(block[o[k]:o[k + 1]], np.ravel(part)), k
