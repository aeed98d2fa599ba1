"""The operator's EKF belief (eqs. 4.7–4.10)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy import stats

from teleonudge.follower.ekf import BeliefEKF, ekf_predict_batch, ekf_update, ekf_update_batch
from teleonudge.models.config import ParameterError
from teleonudge.models.observation import ObservationModel
from teleonudge.models.params import TeleopParams
from teleonudge.models.teleop import TeleopModel
from teleonudge.models.vocabulary import AssistParams, Cue

BASE = TeleopParams.from_config()


def belief_setup(params=BASE, assist=None, target=(0.52, 0.03, 0.22), cues=()):
    model = TeleopModel(params)
    obs = ObservationModel(model)
    theta = model.theta(assist or AssistParams(guidance_scale=1.0, workspace_scale=1.5), target)
    x0 = model.rest_state(theta)
    return model, obs, theta, x0, obs.phi(cues)


def test_matches_filterpy_over_500_steps():
    """Same nonlinear model (saturating guidance, RK4), same measurement sequence (with the
    nonlinear distance cue on): filterpy's ExtendedKalmanFilter — with predict_x overridden for
    the nonlinear f as its docs prescribe and F set to our Jacobian each step — gives the same
    mean and covariance to 1e-10 (relative to their magnitude) at every one of 500 steps.
    All information cues are on: a cue that is off has variance 1e12, and filterpy inverts S
    explicitly (linalg.inv), which loses ~1e-9 at condition numbers of 1e17 where our Cholesky
    solve does not — that would measure filterpy's conditioning, not the filter."""
    from filterpy.kalman import ExtendedKalmanFilter

    model, obs, theta, x0, phi = belief_setup(cues=(Cue.distance, Cue.alignment_linear, Cue.force_warning, Cue.torque_warning))
    rng = np.random.default_rng(1)
    cov0 = np.diag(np.full(model.nx, 1e-4))
    ours = BeliefEKF(model, obs, x0, cov0, theta, phi)
    q = model.process_noise_cov(theta)

    class NonlinearEKF(ExtendedKalmanFilter):
        def predict_x(self, u=0):
            self.x = model.step(self.x, u, theta)

    fp = NonlinearEKF(dim_x=model.nx, dim_z=obs.ny, dim_u=model.nu)
    fp.x, fp.P, fp.Q = x0.copy(), cov0.copy(), q
    world = x0.copy()
    for k in range(500):
        u = rng.normal(scale=2.0, size=3)
        world = model.step(world, u, theta)
        y = obs.sample(rng, world, theta, phi)
        fp.F = model.jacobians(fp.x, u, theta)[0]
        fp.predict(u)
        ours.predict(u)
        fp.update(y, lambda x: obs.jacobian(x, theta), lambda x: obs.observe(x, theta), R=obs.noise_cov(fp.x, theta, phi))
        ours.update(y)
        assert np.max(np.abs(ours.mean - fp.x)) <= 1e-10 * max(1.0, np.max(np.abs(fp.x))), k
        assert np.max(np.abs(ours.cov - fp.P)) <= 1e-10 * np.max(np.abs(fp.P)), k


def test_nees_is_consistent_over_200_monte_carlo_runs():
    """With the model's own noise (process and observation noise drawn from Q and R), the
    average normalised estimation error squared over 200 runs lies inside its two-sided 95%
    chi-square interval, at the end of a 100-step run and on average over the run. Runs are
    propagated together with the batched functional core (the model is linear at s_g = 0)."""
    model, obs, theta, x0, phi = belief_setup(assist=AssistParams(workspace_scale=1.5))
    rng = np.random.default_rng(2026)
    runs, steps, nx = 200, 100, model.nx
    cov0 = np.diag(np.full(nx, 1e-4))
    chol0 = np.linalg.cholesky(cov0)
    truth = x0 + rng.standard_normal((runs, nx)) @ chol0.T
    means = np.tile(x0, (runs, 1))
    covs = np.tile(cov0, (runs, 1, 1))
    q = model.process_noise_cov(theta)
    lq = model.process_noise_factor(theta)
    nees_avg = []
    for _ in range(steps):
        u = rng.normal(scale=2.0, size=(runs, 3))
        truth = model.step_batch(truth, u, theta) + rng.standard_normal((runs, lq.shape[1])) @ lq.T
        a = np.stack([model.jacobians(m, uu, theta)[0] for m, uu in zip(means[:1], u[:1])])[0]  # linear: same A
        means, covs = ekf_predict_batch(means, covs, model.step_batch(means, u, theta), a, q)
        r = obs.noise_var_batch(truth, theta, phi)
        y = obs.observe_batch(truth, theta) + np.sqrt(r) * rng.standard_normal(r.shape)
        c = obs.jacobian(means[0], theta)
        innov = y - obs.observe_batch(means, theta)
        means, covs, _ = ekf_update_batch(means, covs, innov, c, obs.noise_var_batch(means, theta, phi))
        err = truth - means
        nees = np.einsum("ni,ni->n", err, np.linalg.solve(covs, err[..., None])[..., 0])
        nees_avg.append(np.mean(nees))
    lo, hi = stats.chi2.ppf([0.025, 0.975], runs * nx) / runs
    assert lo <= nees_avg[-1] <= hi, (lo, nees_avg[-1], hi)
    lo_all, hi_all = stats.chi2.ppf([0.025, 0.975], runs * nx * steps) / (runs * steps)
    # per-step averages are correlated in time, so the pooled interval is only a guide: allow
    # twice its half-width
    mid = 0.5 * (lo_all + hi_all)
    assert abs(np.mean(nees_avg) - nx) <= 2 * (hi_all - mid) + 0.05 * nx, (np.mean(nees_avg), nx)


def test_batched_update_equals_single_update():
    model, obs, theta, x0, phi = belief_setup(cues=(Cue.distance, Cue.alignment_linear))
    rng = np.random.default_rng(4)
    n = 16
    means = x0 + rng.normal(scale=0.005, size=(n, model.nx))
    a = rng.normal(size=(n, model.nx, model.nx))
    covs = np.einsum("nij,nkj->nik", a, a) * 1e-5 + np.eye(model.nx) * 1e-6
    ys = obs.observe_batch(x0, theta) + rng.normal(scale=1e-3, size=(n, obs.ny))
    cs = np.stack([obs.jacobian(m, theta) for m in means])
    rs = obs.noise_var_batch(means, theta, phi)
    bm, bc, bnis = ekf_update_batch(means, covs, ys - obs.observe_batch(means, theta), cs, rs)
    for i in range(n):
        res = ekf_update(means[i], covs[i], ys[i], lambda x: obs.observe(x, theta), lambda x: obs.jacobian(x, theta), np.diag(rs[i]))
        assert np.allclose(bm[i], res.mean, rtol=1e-10, atol=1e-13)
        assert np.allclose(bc[i], res.cov, rtol=1e-8, atol=1e-14)
        assert bnis[i] == pytest.approx(res.nis, rel=1e-8)


def test_distance_cue_shapes_the_belief_and_its_removal_lets_it_grow_again():
    """Thesis 4.1.2: a displayed distance is a precise observation of the distance component:
    its posterior variance drops while the cue is on and grows again (through the prediction
    step) once the cue is removed."""
    model, obs, theta, x0, _ = belief_setup(target=(0.65, 0.1, 0.20))
    rng = np.random.default_rng(5)
    cov0 = np.diag(np.full(model.nx, 0.02**2))
    row = obs.blocks["distance"].start

    def distance_var(b: BeliefEKF) -> float:
        g = obs.jacobian(b.mean, theta)[row]
        return float(g @ b.cov @ g)

    runs = {}
    for label, schedule in {"off": [False] * 120, "on_then_off": [True] * 40 + [False] * 80}.items():
        b = BeliefEKF(model, obs, x0, cov0, theta)
        world = x0.copy()
        rng = np.random.default_rng(5)
        trace = []
        for cue_on in schedule:
            b.phi = obs.phi([Cue.distance] if cue_on else [])
            u = np.zeros(3)
            world = model.step(world, u, theta)
            b.predict(u)
            b.update(obs.sample(rng, world, theta, b.phi))
            trace.append(distance_var(b))
        runs[label] = np.array(trace)
    on, off = runs["on_then_off"], runs["off"]
    assert np.all(on[5:40] < 0.5 * off[5:40])  # lower while shown
    assert on[39] < obs.params.distance_std**2 * 4
    assert on[-1] > 3 * on[39]  # grows again once removed
    assert np.all(np.diff(on[40:60]) > -1e-12 * on[40])  # (monotonically at first)


def test_bad_observations_are_refused_with_the_row_named():
    model, obs, theta, x0, phi = belief_setup()
    b = BeliefEKF(model, obs, x0, np.eye(model.nx) * 1e-4, theta, phi)
    y = obs.observe(x0, theta)
    y[obs.blocks["robot_visual"].start] = np.nan
    with pytest.raises(ParameterError, match=r"non-finite entries: \['robot_visual\[0\]'\]"):
        b.update(y)
    with pytest.raises(ParameterError, match="observation must have 14 entries"):
        b.update(y[:3])
