"""Drake vs CasADi: the same teleoperation model built twice from one TeleopParams.

Drake realises the linear model as a block diagram of Integrator/MatrixGain/Adder systems,
linearises and discretises it itself (FirstOrderTaylorApproximation, DiscreteTimeApproximation)
and delays with DiscreteTimeDelay; CasADi builds it from the symbolic expressions. Tolerance
1e-9 (issue 2): both are exact ZOH discretisations, so they agree to round-off (~1e-13 seen).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from teleonudge.models.drake_teleop import DrakeTeleopModel
from teleonudge.models.params import TeleopParams
from teleonudge.models.teleop import TeleopModel
from teleonudge.models.vocabulary import AssistParams

BASE = TeleopParams.from_config()
INF = float("inf")

CASES = [
    # dof, delay [s], rpy [deg], handle centering [N/m]
    (3, 0.0, (0.0, 0.0, 30.0), 5.0),
    (3, 0.02, (10.0, 0.0, 90.0), 0.0),
    (1, 0.01, (0.0, 0.0, 0.0), 5.0),
    (1, 0.0, (0.0, 0.0, 180.0), 0.0),
    (6, 0.03, (0.0, 20.0, 45.0), 5.0),
]


def build(dof, delay, rpy, centering):
    g = dataclasses.replace(BASE.guidance, saturation_distance=INF, angular_saturation=INF)
    h = dataclasses.replace(BASE.handle, stiffness=centering)
    p = dataclasses.replace(BASE, dof=dof, delay=delay, handle_to_robot_rpy_deg=rpy, guidance=g, handle=h)
    model = TeleopModel(p)
    assist = AssistParams(guidance_scale=0.7, workspace_scale=1.3, haptic_resistance_scale=0.4)
    theta = model.theta(assist, target=np.linspace(0.1, 0.3, dof))
    return p, model, theta, DrakeTeleopModel(p, theta)


@pytest.mark.drake
@pytest.mark.parametrize("case", CASES)
def test_drake_and_casadi_discrete_matrices_agree(case):
    p, model, theta, drake = build(*case)
    a, b, c = model.linear_matrices(theta)
    _, _, g = model.jacobians(np.zeros(model.nx), np.zeros(model.nu), theta)
    scale = max(1.0, np.max(np.abs(a)))
    assert np.max(np.abs(a - drake.A)) <= 1e-9 * scale
    assert np.max(np.abs(b - drake.B)) <= 1e-9
    assert np.max(np.abs(g[:, 4:] - drake.B_target)) <= 1e-9
    # Drake has the target as an input; CasADi folds it into the affine term
    assert np.max(np.abs(c - (drake.c + drake.B_target @ theta[4:]))) <= 1e-9


@pytest.mark.drake
@pytest.mark.parametrize("case", CASES)
def test_drake_and_casadi_trajectories_agree_over_1000_steps(case):
    """Drake steps its own discrete update; CasADi steps f_d; 1000 steps of random human force
    from a random state agree to 1e-9 (relative to the state's magnitude, O(1))."""
    p, model, theta, drake = build(*case)
    rng = np.random.default_rng(42)
    x0 = model.rest_state(theta) + rng.normal(scale=0.01, size=model.nx)
    u = rng.normal(scale=2.0, size=(1000, model.nu))
    ours = model.rollout(x0, u, theta)
    theirs = drake.rollout(x0, u)
    assert np.max(np.abs(ours - theirs)) <= 1e-9 * max(1.0, np.max(np.abs(ours)))
    assert np.max(np.abs(ours[-1] - ours[0])) > 1e-3  # the trajectory actually moves


def test_drake_refuses_the_nonlinear_model():
    with pytest.raises(ValueError, match="linear model only"):
        DrakeTeleopModel(BASE, TeleopModel(BASE).theta())
