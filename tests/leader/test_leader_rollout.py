"""The leader's batched prediction of the follower (teleonudge.leader.prediction) against
plain references: the per-candidate loop built on the follower's own EKF/LQG functions, the
model's process noise and phase references, finite-difference Jacobians, the model's own step,
and the exact nonlinear follower."""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest

from teleonudge.follower.ekf import ekf_predict, ekf_update
from teleonudge.follower.lqg import TaskPhases, derive_gains, design_model, phase_reference
from teleonudge.follower.operator import OperatorParams
from teleonudge.leader import kernels
from teleonudge.leader.config import CostWeights
from teleonudge.leader.prediction import CandidateSet, DecisionPoint, PredictionModel
from teleonudge.leader.reference import _remainder, linear_twin, reference_rollout
from teleonudge.leader.tracker import prior_covariance
from teleonudge.models.config import ParameterError
from teleonudge.models.observation import ObservationModel
from teleonudge.models.params import TeleopParams
from teleonudge.models.vocabulary import AssistParams, Cue

PARAMS = TeleopParams.from_config("teleop")
TARGET = np.array([0.60, 0.08, 0.12])
CUE_SETS = [frozenset(), frozenset({Cue.distance}), frozenset({Cue.alignment_linear}),
            frozenset({Cue.distance, Cue.alignment_linear}), frozenset({Cue.force_warning})]


@functools.lru_cache(maxsize=None)
def setup(delay: float = PARAMS.delay, reaction: float = 0.0):
    params = dataclasses.replace(PARAMS, delay=delay)
    phases = TaskPhases.from_config("insertion")
    grid = [AssistParams(g, w, h, 0.0) for g in (0.0, 1.0, 2.0) for w in (1.0, 2.0) for h in (0.0, 1.0)]
    gains = derive_gains(params, phases, grid)
    model = design_model(params)
    obs = ObservationModel(model)
    op = OperatorParams(reaction_delay=reaction)
    pm = PredictionModel(model, obs, gains, op, CostWeights(), 100, 0.995)
    return params, model, obs, gains, pm


def random_point(model, rng, biased: bool, phase: str = "approach", std: float = 0.01) -> DecisionPoint:
    assist = AssistParams(rng.uniform(0, 2), rng.uniform(0.5, 3), rng.uniform(0, 2), rng.uniform(0, 1))
    th = model.theta(assist, TARGET)
    x0 = model.rest_state(th, rng.uniform(-0.03, 0.03, model.n))
    lay = model.layout
    x0[lay["handle_velocity"]] = rng.uniform(-0.1, 0.1, model.n)
    x0[lay["robot_velocity"]] = rng.uniform(-0.1, 0.1, model.n)
    cov = prior_covariance(model, OperatorParams(prior_position_std=std, prior_velocity_std=2 * std))
    mean = x0 + (rng.normal(0, 0.002, model.nx) if biased else 0.0)
    return DecisionPoint(0.0, x0, mean, cov, phase, TARGET, assist)


def random_candidates(rng, size: int, segments=(100,)) -> CandidateSet:
    s = len(segments)
    a = np.stack([rng.uniform(0, 2, (size, s)), rng.uniform(0.5, 3, (size, s)),
                  rng.uniform(0, 2, (size, s)), rng.uniform(0, 1, (size, s))], axis=2)
    cues = tuple(CUE_SETS[i % len(CUE_SETS)] for i in rng.permutation(size))
    return CandidateSet(a, cues, segments)


def compare(pm, point, cands, engine="numpy"):
    prep = pm.prepare(point, cands)
    res = pm.rollout(prep, engine)
    for i in range(cands.size):
        ref = reference_rollout(pm, point, cands, i, prep)
        # 1e-10 relative on J_l, 1e-10 m on the predicted robot path, 1e-10 relative on the
        # believed variance; measured agreement is ~1e-14 (round-off of two summation orders)
        assert abs(res.cost[i] - ref["cost"]) <= 1e-10 * abs(ref["cost"])
        for k in ref["terms"]:
            assert abs(res.terms[k][i] - ref["terms"][k]) <= 1e-10 * max(1.0, abs(ref["terms"][k]))
        np.testing.assert_allclose(res.robot_position[i], ref["robot_position"], rtol=0, atol=1e-10)
        np.testing.assert_allclose(res.position_variance[i], ref["position_variance"], rtol=1e-10, atol=0)
        np.testing.assert_allclose(res.commands[i], ref["commands"], rtol=0, atol=1e-9)  # [N]
    return res


@pytest.mark.parametrize("biased", [False, True])
def test_batched_rollout_equals_plain_loop_for_10_random_candidates(biased):
    """Must-show: 10 random candidates (assistance anywhere in the safe box, every cue set),
    unbiased and biased follower beliefs, the batched rollout equals the plain per-candidate
    EKF + LQG loop (follower.ekf, follower.lqg) to 1e-10."""
    _, model, _, _, pm = setup()
    rng = np.random.default_rng(7 + biased)
    compare(pm, random_point(model, rng, biased), random_candidates(rng, 10))


def test_piecewise_constant_trajectories_and_reaction_delay_match_the_loop():
    """Two assistance segments per candidate and a 30 ms reaction delay (the follower's
    command queue) also match the loop."""
    _, model, _, _, pm = setup(reaction=0.03)
    rng = np.random.default_rng(3)
    compare(pm, random_point(model, rng, True), random_candidates(rng, 4, segments=(40, 60)))


def test_undelayed_channel_matches_the_loop():
    """d = 0 (continuous coupling: one coupled 4-state block per axis) matches too."""
    _, model, _, _, pm = setup(delay=0.0)
    rng = np.random.default_rng(5)
    compare(pm, random_point(model, rng, True), random_candidates(rng, 4))


@pytest.mark.skipif(not kernels.available(), reason="numba not installed")
@pytest.mark.parametrize("biased", [False, True])
def test_numba_engine_equals_numpy_engine(biased):
    """The compiled kernel performs the numpy engine's arithmetic (agreement ~1e-16)."""
    _, model, _, _, pm = setup()
    rng = np.random.default_rng(11 + biased)
    point, cands = random_point(model, rng, biased), random_candidates(rng, 40, segments=(30, 70))
    prep = pm.prepare(point, cands)
    a, b = pm.rollout(prep, "numpy"), pm.rollout(prep, "numba")
    np.testing.assert_allclose(b.cost, a.cost, rtol=1e-12, atol=0)
    np.testing.assert_allclose(b.robot_position, a.robot_position, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.position_variance, a.position_variance, rtol=1e-12, atol=0)


def test_prediction_step_is_the_models_zoh_for_linear_guidance_and_close_to_rk4():
    """With linear guidance the prediction's step *is* the model's f_d (exact ZOH); with the
    saturating guidance of the default config it differs from the model's RK4 step by holding
    the saturation remainder over a step (the handle moves ~1 mm in a step at 0.1 m/s):
    measured <= 2.3e-6 m and 5.8e-4 m/s on the handle, 5e-9 m on the robot, per step; bounded
    here at 5e-6 m and 1e-3 m/s (the 1 s fidelity test below shows what it adds up to)."""
    _, model, _, _, pm = setup()
    twin = linear_twin(model)
    rng = np.random.default_rng(2)
    for _ in range(5):
        point = random_point(model, rng, False)
        th = model.theta(point.assist, TARGET)
        u = rng.uniform(-5, 5, model.n)
        x = point.state
        semi = twin.step(x, u + _remainder(model, th, x[model.layout["handle_position"]]), th)
        # the twin with zero remainder is exact ZOH of the linear-guidance model
        lin = TeleopModel_linear(model)
        np.testing.assert_allclose(twin.step(x, u, th), lin.step(x, u, th), rtol=0, atol=1e-15)
        diff = semi - model.step(x, u, th)
        lay = model.layout
        assert np.max(np.abs(diff[lay["handle_position"]])) < 5e-6
        assert np.max(np.abs(diff[lay["handle_velocity"]])) < 1e-3
        assert np.max(np.abs(diff[lay["robot_position"]])) < 1e-7


def TeleopModel_linear(model):
    from teleonudge.models.teleop import TeleopModel

    g = dataclasses.replace(model.params.guidance, saturation_distance=math.inf, angular_saturation=math.inf)
    return TeleopModel(dataclasses.replace(model.params, guidance=g, discretization="zoh"))


def test_frozen_jacobian_is_exact_when_the_axes_decouple():
    """Target straight along x from a handle at rest, no cue or the distance cue: the task
    frame diagonalises both the guidance Jacobian and the cue information, nothing is dropped
    (``dropped_coupling`` 0), and the leader's covariance Jacobian equals the finite-difference
    Jacobian of its step at the decision point (to 1e-7, central differences)."""
    _, model, obs, _, pm = setup()
    assist = AssistParams(1.5, 1.5, 0.5, 0.0)
    target = model.params.axis_offset() + np.array([0.12, 0.0, 0.0])
    th = model.theta(assist, target)
    x0 = model.rest_state(th, np.zeros(model.n))
    cov = prior_covariance(model, OperatorParams())
    point = DecisionPoint(0.0, x0, x0, cov, "approach", target, assist)
    cands = CandidateSet(np.tile(assist.as_vector(), (2, 1))[:, None, :], (frozenset(), frozenset({Cue.distance})), (100,))
    prep = pm.prepare(point, cands)
    assert np.max(prep.dropped_coupling) < 1e-12 and np.max(prep.dropped_cov) < 1e-6
    twin = linear_twin(model)
    lay = model.layout

    def f(x):
        return twin.step(x, np.zeros(model.n) + _remainder(model, th, x[lay["handle_position"]]), th)

    jac = np.zeros((model.nx, model.nx))
    h = 1e-6
    for j in range(model.nx):
        e = np.zeros(model.nx)
        e[j] = h
        jac[:, j] = (f(x0 + e) - f(x0 - e)) / (2 * h)
    # the leader's per-axis covariance Jacobian, assembled in model coordinates
    m, n = pm.m, pm.n
    a_axis = np.zeros((n, m, m))
    for (rows, srcs), w in zip(prep.dyn_rows, prep.w_cov):
        for ri, r in enumerate(rows):
            for t, src in enumerate(srcs):
                a_axis[:, r, src] = w[0, ri, t, 0, :]
    for dst, src in zip(prep.shift_dst, prep.shift_src):
        a_axis[:, dst, src] = 1.0
    tr = pm.block_transforms(prep.frames[:1])
    a_model = np.zeros((m, n, m, n))
    for i in range(m):
        for j in range(m):
            a_model[i, :, j, :] = tr[i][0] @ np.diag(a_axis[:, i, j]) @ tr[j][0].T
    np.testing.assert_allclose(a_model.reshape(model.nx, model.nx), jac, rtol=0, atol=1e-7)


def test_process_noise_and_references_are_the_models():
    """Per-axis process noise equals TeleopModel.process_noise_cov; batched phase references
    equal follower.lqg.phase_reference (the holding force to 1e-12 N)."""
    _, model, _, gains, pm = setup()
    rng = np.random.default_rng(4)
    assists = np.column_stack([rng.uniform(0, 2, 6), rng.uniform(0.5, 3, 6), rng.uniform(0, 2, 6), rng.uniform(0, 1, 6)])
    q = pm._process_noise(assists)
    spec = pm.phases["align"]
    x_ref, u_ref, _ = pm._references(assists, spec, TARGET)
    for i, a in enumerate(assists):
        th = model.theta(AssistParams.from_vector(a), TARGET)
        full = model.process_noise_cov(th).reshape(pm.m, pm.n, pm.m, pm.n)
        for ax in range(pm.n):
            np.testing.assert_allclose(q[i, ax], full[:4, ax, :4, ax], rtol=1e-12, atol=1e-20)
        xr, ur = phase_reference(model, th, spec, TARGET)
        np.testing.assert_allclose(x_ref[i], xr, rtol=0, atol=1e-14)
        np.testing.assert_allclose(u_ref[i], ur, rtol=0, atol=1e-12)


def exact_follower(model, obs, gains, point, assist, cues, horizon, op):
    """The follower without the leader's approximations: EKF with the model's own step and
    Jacobians at every step (RK4, saturating guidance), noise-free, same policy."""
    th = model.theta(assist, point.target)
    phi = obs.phi(cues)
    spec = gains.phases[point.phase]
    x_ref, u_ref = phase_reference(model, th, spec, point.target)
    k = gains.gain(point.phase, assist)
    lay = model.layout
    mean, cov, x = point.belief_mean.copy(), point.belief_cov.copy(), point.state.copy()
    q = model.process_noise_cov(th)
    robot = []
    for step in range(horizon + 1):
        r = obs.noise_cov(mean, th, phi)
        upd = ekf_update(mean, cov, obs.observe(x, th), lambda z: obs.observe(z, th), lambda z: obs.jacobian(z, th), r)
        mean, cov = upd.mean, upd.cov
        robot.append(x[lay["robot_position"]].copy())
        if step == horizon:
            break
        alpha = gains.phases.uncertainty.factor(float(np.mean(np.diag(cov)[lay["robot_position"]])))
        u = np.clip(u_ref - alpha * (k @ (mean - x_ref)), -op.max_force, op.max_force)
        mean, cov, _ = ekf_predict(mean, cov, u, lambda z, v: model.step(z, v, th), lambda z, v: model.jacobians(z, v, th)[0], q)
        x = model.step(x, u, th)
    return np.array(robot), cov


@pytest.mark.parametrize("guidance, path_tol, var_tol", [(0.0, 1e-6, 1e-4), (1.0, 2e-3, 0.15)])
def test_fidelity_against_the_exact_nonlinear_follower(guidance, path_tol, var_tol):
    """What the approximations cost, on a 1 s approach that travels 26 cm: against the exact
    nonlinear follower (RK4 step, EKF re-linearised every step). Without guidance the model is
    linear and the only approximation left is none: measured 3e-7 m, 3e-6 relative variance.
    With guidance (s_g = 1) and the distance cue the held saturation remainder and the Jacobian
    frozen far from the target cost 1.4 mm on the path (0.5 % of the travel; 8 um at the end)
    and 8 % on the final believed variance; bounds 2 mm and 15 %."""
    _, model, obs, gains, pm = setup()
    assist = AssistParams(guidance, 1.5, 0.5, 0.0)
    th = model.theta(assist, TARGET)
    x0 = model.rest_state(th, np.array([-0.02, -0.02, 0.04]))
    cov = prior_covariance(model, OperatorParams())
    point = DecisionPoint(0.0, x0, x0, cov, "approach", TARGET, assist)
    cues = frozenset({Cue.distance}) if guidance else frozenset()
    cands = CandidateSet(assist.as_vector()[None, None, :], (cues,), (100,))
    res = pm.rollout(pm.prepare(point, cands))
    robot, cov_end = exact_follower(model, obs, gains, point, assist, cues, 100, pm.operator)
    dev = np.max(np.linalg.norm(res.robot_position[0] - robot, axis=1))
    assert np.linalg.norm(robot[-1] - robot[0]) > 0.2  # it really moves
    assert dev < path_tol
    rp = model.layout["robot_position"]
    tr_exact = float(np.trace(cov_end[rp, rp]))
    assert abs(res.position_variance[0, -1] - tr_exact) < var_tol * tr_exact


def test_bad_input_is_refused_with_the_field_named():
    _, model, _, _, pm = setup()
    rng = np.random.default_rng(0)
    point = random_point(model, rng, False)
    with pytest.raises(ParameterError, match="horizon"):
        pm.prepare(point, random_candidates(rng, 2, segments=(50,)))
    with pytest.raises(ParameterError, match="phase"):
        pm.prepare(dataclasses.replace(point, phase="juggle"), random_candidates(rng, 2))
    with pytest.raises(ParameterError, match="CandidateSet.assist"):
        CandidateSet(np.zeros((2, 3)), (frozenset(), frozenset()), (100,))
    with pytest.raises(ParameterError, match="belief_mean"):
        DecisionPoint(0.0, point.state, np.full(model.nx, np.nan), point.belief_cov, "approach", TARGET, point.assist)
    with pytest.raises(ParameterError, match="engine"):
        pm.rollout(pm.prepare(point, random_candidates(rng, 1)), "fortran")
