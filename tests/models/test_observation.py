"""The observation / information model (eq. 4.6, 4.1.3)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from teleonudge.models.observation import INFO_CUES, ObservationModel, ObservationParams
from teleonudge.models.params import ContactHole, EnvironmentParams, TeleopParams
from teleonudge.models.teleop import TeleopModel
from teleonudge.models.vocabulary import AssistParams, Cue

BASE = TeleopParams.from_config()
ENV = EnvironmentParams(holes=(ContactHole(center=(0.45, 0.0), top=0.25, depth=0.03, clearance=0.0005),))


def setup(params=BASE):
    model = TeleopModel(params)
    return model, ObservationModel(model)


def kalman_posterior(prior: np.ndarray, c: np.ndarray, r: np.ndarray) -> np.ndarray:
    """One Kalman measurement update written out here (Joseph form), independent of follower/."""
    s = c @ prior @ c.T + r
    k = prior @ c.T @ np.linalg.inv(s)
    i_kc = np.eye(prior.shape[0]) - k @ c
    return i_kc @ prior @ i_kc.T + k @ r @ k.T


def test_distance_cue_sharpens_the_distance_row_and_the_posterior():
    """With the distance cue on, the distance row of R has the cue's variance (1e12 without:
    no information), and after one Kalman update the posterior variance of the distance to the
    target (d = g^T x with g the gradient of |x_r' - x_t|) is lower than with it off."""
    model, obs = setup()
    theta = model.theta(AssistParams(workspace_scale=1.5), target=[0.55, 0.05, 0.20])
    x = model.rest_state(theta)
    row = obs.blocks["distance"].start
    r_on = obs.noise_cov(x, theta, obs.phi([Cue.distance]))
    r_off = obs.noise_cov(x, theta, obs.phi([]))
    assert r_on[row, row] == pytest.approx(obs.params.distance_std**2, rel=1e-12)
    assert r_off[row, row] == pytest.approx(obs.params.inactive_std**2, rel=1e-12)
    # every other row is unchanged by the cue
    others = np.delete(np.arange(obs.ny), row)
    assert np.array_equal(np.diag(r_on)[others], np.diag(r_off)[others])
    prior = np.diag(np.full(model.nx, 0.03**2))  # 3 cm uncertainty on every component
    c = obs.jacobian(x, theta)
    grad = c[row]  # the distance's gradient w.r.t. the state (its direction in the history)
    var_on = grad @ kalman_posterior(prior, c, r_on) @ grad
    var_off = grad @ kalman_posterior(prior, c, r_off) @ grad
    prior_var = grad @ prior @ grad
    assert var_on < 0.1 * var_off < prior_var
    assert var_on < 4.0 * obs.params.distance_std**2


def test_visual_noise_grows_with_distance_to_the_target():
    model, obs = setup()
    theta_near = model.theta(AssistParams(workspace_scale=1.5), target=[0.45, 0.0, 0.25])
    theta_far = model.theta(AssistParams(workspace_scale=1.5), target=[0.75, 0.0, 0.25])
    x = model.rest_state(theta_near)
    sl = obs.blocks["robot_visual"]
    near = np.diag(obs.noise_cov(x, theta_near, obs.phi()))[sl]
    far = np.diag(obs.noise_cov(x, theta_far, obs.phi()))[sl]
    p = obs.params
    assert np.allclose(np.sqrt(far), p.visual_std_at_target + p.visual_std_per_metre * np.hypot(0.3, p.distance_smoothing), rtol=1e-9)
    assert np.all(far > 10 * near)


def test_force_channel_is_informative_in_contact_only():
    """The contact-force rows have the free-space variance away from contact and approach the
    contact variance when pressing on the receptacle (delayed pose is what is felt)."""
    model, obs = setup(dataclasses.replace(BASE, environment=ENV))
    theta = model.theta(AssistParams(workspace_scale=1.5), target=[0.45, 0.0, 0.25])
    sl = obs.blocks["contact_force"]
    free = model.rest_state(theta, [0.0, 0.0, 0.05])
    pressed = model.rest_state(theta, [0.01, 0.0, -0.002])  # 1.5 cm off the hole, 3 mm into the top
    v_free = np.diag(obs.noise_cov(free, theta, obs.phi()))[sl]
    v_contact = np.diag(obs.noise_cov(pressed, theta, obs.phi()))[sl]
    assert np.allclose(v_free, obs.params.force_std_free**2, rtol=1e-6)
    assert np.all(v_contact < 1.01 * obs.params.force_std_contact**2)
    assert np.linalg.norm(obs.observe(pressed, theta)[sl]) > 20.0  # ~k_e * 3 mm


def test_without_contact_rendering_the_force_channel_carries_nothing():
    p = dataclasses.replace(BASE, environment=ENV, contact=dataclasses.replace(BASE.contact, feedback_gain=0.0))
    model, obs = setup(p)
    theta = model.theta()
    x = model.rest_state(theta, [0.01, 0.0, -0.002])
    v = np.diag(obs.noise_cov(x, theta, obs.phi()))[obs.blocks["contact_force"]]
    assert np.all(v == obs.params.inactive_std**2)


@pytest.mark.parametrize("dof", [1, 3, 6])
def test_jacobian_matches_finite_differences_and_numpy_batch(dof):
    p = dataclasses.replace(BASE, dof=dof, environment=ENV if dof > 1 else EnvironmentParams())
    model, obs = setup(p)
    rng = np.random.default_rng(dof)
    theta = model.theta(AssistParams(workspace_scale=1.2), target=model.params.axis_offset() + 0.01)
    x = model.rest_state(theta, rng.normal(scale=0.01, size=dof)) + rng.normal(scale=1e-3, size=model.nx)
    c = obs.jacobian(x, theta)
    h = 1e-7
    fd = np.column_stack([(obs.observe(x + h * e, theta) - obs.observe(x - h * e, theta)) / (2 * h) for e in np.eye(model.nx)])
    assert np.max(np.abs(c - fd)) <= 1e-5 * max(1.0, np.max(np.abs(c)))
    phi = rng.uniform(size=len(INFO_CUES))
    assert np.allclose(obs.observe_batch(x, theta)[0], obs.observe(x, theta), rtol=1e-13, atol=1e-15)
    assert np.allclose(obs.noise_var_batch(x, theta, phi)[0], np.diag(obs.noise_cov(x, theta, phi)), rtol=1e-12)


def test_observation_params_validation():
    with pytest.raises(ValueError, match="observation.distance_std"):
        ObservationParams(distance_std=0.0)
    with pytest.raises(ValueError, match="observation.visual_std_per_metre"):
        ObservationParams(visual_std_per_metre=float("nan"))
