"""Numerical verification of the teleoperation model (thesis 4.1.2, eqs. 4.3–4.5)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from teleonudge.models.params import (
    ContactHole,
    ContactPlane,
    EnvironmentParams,
    TeleopParams,
    damping_from_ratio,
)
from teleonudge.models.teleop import TeleopModel
from teleonudge.models.vocabulary import AssistParams, AssistRanges

BASE = TeleopParams.from_config()
INF = float("inf")


def linear_params(**changes) -> TeleopParams:
    """The packaged parameters made linear (free space, linear guidance)."""
    g = dataclasses.replace(BASE.guidance, saturation_distance=INF, angular_saturation=INF)
    return dataclasses.replace(BASE, guidance=g, **changes)


def contact_params(**changes) -> TeleopParams:
    """A nonlinear model: saturating guidance, a receptacle with a hole and a side wall."""
    env = EnvironmentParams(
        planes=(ContactPlane(normal=(-1.0, 0.0, 0.0), offset=-0.6),),
        holes=(ContactHole(center=(0.45, 0.0), top=0.25, depth=0.03, clearance=0.0005),),
    )
    return dataclasses.replace(BASE, environment=env, **changes)


def random_theta(model: TeleopModel, rng: np.random.Generator) -> np.ndarray:
    r = AssistRanges.default()
    assist = AssistParams(
        guidance_scale=rng.uniform(*r.guidance_scale),
        workspace_scale=rng.uniform(*r.workspace_scale),
        haptic_resistance_scale=rng.uniform(*r.haptic_resistance_scale),
        insertion_helper_gain=rng.uniform(*r.insertion_helper_gain),
    )
    target = model.params.axis_offset() + rng.normal(scale=0.02, size=model.n)
    return model.theta(assist, target)


def random_state(model: TeleopModel, theta: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """States near the contact region: positions within a few mm (of the hole), velocities
    of a few cm/s, histories perturbed independently."""
    x = model.rest_state(theta, rng.normal(scale=0.01, size=model.n))
    x += rng.normal(scale=0.002, size=model.nx)
    lay = model.layout
    for name in ("handle_velocity", "robot_velocity"):
        x[lay[name]] = rng.normal(scale=0.05, size=model.n)
    return x


def central_difference(fun, x0: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Fourth-order central differences (the five-point stencil), column by column."""
    cols = []
    for i in range(x0.size):
        e = np.zeros_like(x0)
        e[i] = h[i]
        cols.append((8.0 * (fun(x0 + e) - fun(x0 - e)) - (fun(x0 + 2 * e) - fun(x0 - 2 * e))) / (12.0 * h[i]))
    return np.column_stack(cols)


def relative_error(exact: np.ndarray, approx: np.ndarray) -> float:
    """max |J - J_fd| / max(|J_ij|, 1e-3 max|J|): elementwise relative error, with a floor of
    1e-3 of the matrix's largest entry so that entries that are zero up to round-off do not
    divide by zero (central differences cannot resolve them any better)."""
    floor = 1e-3 * max(np.max(np.abs(exact)), 1e-12)
    return float(np.max(np.abs(exact - approx) / np.maximum(np.abs(exact), floor)))


# ---------------------------------------------------------------------------------------------
# Jacobians vs central finite differences
# ---------------------------------------------------------------------------------------------


@pytest.mark.casadi
def test_jacobians_match_central_differences_at_100_random_points():
    """Exact CasADi Jacobians df/dx, df/du, df/dtheta of the nonlinear (contact, saturating
    guidance, RK4) model vs central differences: max elementwise relative error <= 1e-6.
    The contact is smoothed over w = 0.1 mm, so its force varies on that length scale: with
    h = 1e-6 * max(1, |v|) (h/w ~ 1e-2) a second-order stencil is limited to ~(h/w)^2 = 1e-4
    relative; the five-point stencil's truncation is ~(h/w)^4 = 1e-8, its round-off
    ~eps |f| / h ~ 1e-10."""
    model = TeleopModel(contact_params())
    rng = np.random.default_rng(20261213)
    worst = {"A": 0.0, "B": 0.0, "G": 0.0}
    for _ in range(100):
        theta = random_theta(model, rng)
        x = random_state(model, theta, rng)
        u = rng.normal(scale=2.0, size=model.nu)
        a, b, g = model.jacobians(x, u, theta)
        hx = 1e-6 * np.maximum(1.0, np.abs(x))
        # f_d is affine in u up to the guidance saturation (scale 5 cm of handle motion, which
        # a force step moves by ~dt^2/M_h * h): a large step keeps round-off (~eps/h) small
        hu = 1e-3 * np.maximum(1.0, np.abs(u))
        ht = 1e-5 * np.maximum(1.0, np.abs(theta))
        worst["A"] = max(worst["A"], relative_error(a, central_difference(lambda v: model.step(v, u, theta), x, hx)))
        worst["B"] = max(worst["B"], relative_error(b, central_difference(lambda v: model.step(x, v, theta), u, hu)))
        worst["G"] = max(worst["G"], relative_error(g, central_difference(lambda v: model.step(x, u, v), theta, ht)))
    assert max(worst.values()) <= 1e-6, worst


# ---------------------------------------------------------------------------------------------
# the linear part vs scipy
# ---------------------------------------------------------------------------------------------


def hand_built_1dof(p: TeleopParams, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Continuous A_c, B_c of the undelayed 1-DoF loop written out by hand from eqs. 4.3–4.4
    (state x_h, v_h, x_r, v_r; input u_h; R = 1, offset 0)."""
    s_g, s_ws, s_hap = theta[:3]
    m_h, m_r = p.handle.mass, p.robot.mass
    k_c = p.coupling.stiffness
    d_c = damping_from_ratio(k_c, m_h, p.coupling.damping_ratio)
    k_h = p.handle.stiffness + k_c + s_g * p.guidance.stiffness
    d_h = p.handle.damping + d_c + s_hap * p.resistance.damping
    k_r, d_r = p.robot.stiffness, p.robot.damping
    a = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [-k_h / m_h, -d_h / m_h, k_c / (s_ws * m_h), 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [k_r * s_ws / m_r, 0.0, -k_r / m_r, -d_r / m_r],
        ]
    )
    b = np.array([[0.0], [1.0 / m_h], [0.0], [0.0]])
    return a, b


def test_zoh_equals_scipy_for_hand_built_1dof_loop():
    """The exact ZOH of the 1-DoF undelayed loop equals scipy's cont2discrete of the
    hand-written continuous matrices to 1e-10 (absolute, entries are O(1))."""
    p = linear_params(dof=1, delay=0.0, handle_to_robot_offset=(0.0, 0.0, 0.0),
                      handle=dataclasses.replace(BASE.handle, stiffness=3.0))
    model = TeleopModel(p)
    assert model.method == "zoh"
    for s_g, s_ws, s_hap in [(0.0, 1.0, 0.0), (1.3, 0.7, 0.4), (2.0, 3.0, 2.0)]:
        theta = model.theta(AssistParams(guidance_scale=s_g, workspace_scale=s_ws, haptic_resistance_scale=s_hap), [0.0])
        a_c, b_c = hand_built_1dof(p, theta)
        ad, bd, *_ = scipy.signal.cont2discrete((a_c, b_c, np.eye(4), np.zeros((4, 1))), p.dt, method="zoh")
        a, b, _ = model.linear_matrices(theta)
        assert np.max(np.abs(a - ad)) <= 1e-10
        assert np.max(np.abs(b - bd)) <= 1e-10


@pytest.mark.parametrize("dof,delay,rpy", [(3, 0.0, (0.0, 0.0, 35.0)), (3, 0.03, (20.0, -10.0, 90.0)), (6, 0.0, (0.0, 15.0, 0.0)), (6, 0.02, (5.0, 5.0, 5.0))])
def test_zoh_plant_block_equals_scipy_expm_of_continuous_jacobian(dof, delay, rpy):
    """For the multi-axis model (rotated handle frame, with and without delay), the plant block
    of the discrete map equals expm of the augmented continuous Jacobian (from CasADi's
    continuous dynamics) to 1e-10: checks the per-axis symbolic exponential, the coordinate
    changes and the held channel inputs at once."""
    p = linear_params(dof=dof, delay=delay, handle_to_robot_rpy_deg=rpy)
    model = TeleopModel(p)
    rng = np.random.default_rng(dof * 100 + int(delay * 1000))
    theta = random_theta(model, rng)
    x0 = np.zeros(model.nx)
    u0 = np.zeros(model.nu)
    m = 4 * model.n
    import casadi as ca

    xs, us = ca.SX.sym("x", model.nx), ca.SX.sym("u", model.nu)
    rate = model.f_continuous(xs, us, theta)
    ac = np.asarray(ca.Function("ja", [xs, us], [ca.jacobian(rate, xs)])(x0, u0))
    bc = np.asarray(ca.Function("jb", [xs, us], [ca.jacobian(rate, us)])(x0, u0))
    c0 = np.asarray(model.f_continuous(x0, u0, theta)).reshape(-1)
    # augmented: plant states, held inputs (registers are constant over the step), u, constant
    n_aug = model.nx + model.nu + 1
    big = np.zeros((n_aug, n_aug))
    big[:m, : model.nx] = ac
    big[:m, model.nx : model.nx + model.nu] = bc
    big[:m, -1] = c0
    e = scipy.linalg.expm(big * p.dt)
    a, b, c = model.linear_matrices(theta)
    assert np.max(np.abs(a[:m] - e[:m, : model.nx])) <= 1e-10
    assert np.max(np.abs(b[:m] - e[:m, model.nx : model.nx + model.nu])) <= 1e-10
    assert np.max(np.abs(c[:m] - e[:m, -1])) <= 1e-10


def test_rk4_converges_to_exact_zoh_at_fourth_order():
    """On a linear model RK4 must converge to the exact ZOH map with order 4: halving the
    sub-step divides the error by ~16 (accept 12..20)."""
    p = linear_params()
    exact = TeleopModel(p)
    rng = np.random.default_rng(3)
    theta = random_theta(exact, rng)
    x = random_state(exact, theta, rng)
    u = rng.normal(size=3)
    ref = exact.step(x, u, theta)
    errors = []
    for sub in (2, 4, 8):
        approx = TeleopModel(dataclasses.replace(p, discretization="rk4", rk4_substeps=sub))
        errors.append(np.max(np.abs(approx.step(x, u, theta) - ref)))
    ratios = [errors[i] / errors[i + 1] for i in range(2)]
    assert all(12.0 <= r <= 20.0 for r in ratios), (errors, ratios)


# ---------------------------------------------------------------------------------------------
# the numpy batch path is the same model
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("factory", [linear_params, contact_params])
def test_numpy_batch_equals_casadi(factory):
    """128 parameter vectors at once with numpy equal 128 CasADi evaluations to 1e-12 relative
    (same expressions, different evaluation order of floating point operations)."""
    model = TeleopModel(factory())
    rng = np.random.default_rng(11)
    thetas = np.stack([random_theta(model, rng) for _ in range(128)])
    xs = np.stack([random_state(model, t, rng) for t in thetas])
    us = rng.normal(size=(128, model.nu))
    batch = model.step_batch(xs, us, thetas)
    single = np.stack([model.step(x, u, t) for x, u, t in zip(xs, us, thetas)])
    scale = np.maximum(1.0, np.abs(single))
    assert np.max(np.abs(batch - single) / scale) <= 1e-12


# ---------------------------------------------------------------------------------------------
# delay
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("delay_steps", [1, 2, 5])
@pytest.mark.parametrize("factory", [linear_params, contact_params])
def test_delay_is_an_exact_shift(delay_steps, factory):
    """An impulse of human force at step 0 moves the handle at step 1; the robot command
    changes first at step 1 + d; the robot first moves at step 2 + d; the rendered force sees
    that motion first at step 2 + 2d (the robot's response, d steps late)."""
    p = factory(delay=delay_steps * BASE.dt)
    model = TeleopModel(p)
    d = model.d
    assert d == delay_steps
    theta = model.theta(AssistParams(workspace_scale=1.5))
    x = model.rest_state(theta, [0.0, 0.0, 0.04])  # 6 cm above the receptacle of contact_params
    theta = model.theta(AssistParams(workspace_scale=1.5), target=x[model.layout["robot_position"]])
    lay = model.layout
    cmd0 = model.robot_command(x, theta)
    traj = [x]
    for k in range(3 * d + 6):
        u = np.array([5.0, 0.0, 0.0]) if k == 0 else np.zeros(3)
        traj.append(model.step(traj[-1], u, theta))
    traj = np.array(traj)
    handle = traj[:, lay["handle_position"]]
    robot = traj[:, lay["robot_position"]]
    cmd = np.array([model.robot_command(s, theta) for s in traj])
    # what the coupling spring sees of the robot: the rendered force minus its handle-only part
    # (recomputed with the robot history frozen at rest) isolates the delayed robot pose.
    frozen = traj.copy()
    frozen[:, lay["robot_history"]] = traj[0, lay["robot_history"]]
    seen = np.array([model.rendered_force(s, theta) - model.rendered_force(f, theta) for s, f in zip(traj, frozen)])

    def first_change(series, ref):
        # 1e-12: the impulse moves things by ~1e-5; at rest the exact ZOH reproduces the
        # equilibrium only to round-off (Phi + Gamma K = 1 in exact arithmetic)
        moved = np.nonzero(np.any(np.abs(series - ref) > 1e-12, axis=1))[0]
        return int(moved[0])

    assert first_change(handle, handle[0]) == 1
    assert first_change(cmd, cmd0) == 1 + d
    assert first_change(robot, robot[0]) == 2 + d
    assert first_change(seen, np.zeros(3)) == 2 + 2 * d


# ---------------------------------------------------------------------------------------------
# energy
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("symmetric", [True, False])
@pytest.mark.parametrize("factory", [linear_params, contact_params])
def test_energy_is_non_increasing_without_human_force_or_delay(symmetric, factory):
    """With u_h = 0, no delay and s_hap >= 0 the storage function (kinetic + springs, power-
    scaled for an asymmetric coupling; the plain total mechanical energy when symmetric) never
    increases along a 2000-step trajectory. Contact feedback and the insertion helper are off
    (they render forces that are not passive by construction). Tolerance: an increase of at
    most 1e-12 of the initial energy per step for the exact ZOH (round-off) and 1e-7 for RK4
    (its local truncation error on the stiff contact)."""
    contact = dataclasses.replace(BASE.contact, feedback_gain=0.0)
    p = factory(delay=0.0, contact=contact)
    if symmetric:  # k_c = K_r s_ws^2: the storage function is the plain mechanical energy
        p = dataclasses.replace(p, coupling=dataclasses.replace(p.coupling, stiffness=p.robot.stiffness))
    model = TeleopModel(p)
    rng = np.random.default_rng(5)
    for s_hap in (0.0, 1.0):
        theta = model.theta(AssistParams(guidance_scale=1.0, workspace_scale=1.0, haptic_resistance_scale=s_hap),
                            target=model.params.axis_offset() + np.array([0.01, -0.02, -0.005]))
        x = random_state(model, theta, rng)
        x[model.layout["robot_position"]] += np.array([0.0, 0.0, 0.004])  # start above the hole surface
        energies = [model.energy(x, theta)]
        for _ in range(2000):
            x = model.step(x, np.zeros(3), theta)
            energies.append(model.energy(x, theta))
        energies = np.array(energies)
        tol = (1e-12 if model.method == "zoh" else 1e-7) * energies[0]
        assert np.max(np.diff(energies)) <= tol, (s_hap, np.max(np.diff(energies)), energies[0])
        assert energies[-1] < 0.5 * energies[0]  # and it does dissipate


def test_symmetric_energy_is_plain_mechanical_energy():
    """With k_c = K_r s_ws^2 the storage function equals kinetic + all spring energies computed
    independently here."""
    p = linear_params(delay=0.0, coupling=dataclasses.replace(BASE.coupling, stiffness=1000.0 * 1.2**2),
                      handle=dataclasses.replace(BASE.handle, stiffness=7.0))
    model = TeleopModel(p)
    rng = np.random.default_rng(8)
    theta = model.theta(AssistParams(guidance_scale=0.5, workspace_scale=1.2), target=[0.5, 0.1, 0.2])
    x = rng.normal(scale=0.05, size=model.nx)
    lay = model.layout
    xh, vh, xr, vr = (x[lay[n]] for n in ("handle_position", "handle_velocity", "robot_position", "robot_velocity"))
    rot, off = p.axis_rotation(), p.axis_offset()
    xt_h = rot.T @ (theta[4:] - off) / 1.2
    plain = (
        0.5 * p.handle.mass * vh @ vh + 0.5 * p.robot.mass * vr @ vr
        + 0.5 * 7.0 * xh @ xh
        + 0.5 * 0.5 * p.guidance.stiffness * (xt_h - xh) @ (xt_h - xh)
        + 0.5 * p.robot.stiffness * np.sum((xr - (1.2 * rot @ xh + off)) ** 2)
    )
    assert model.energy(x, theta) == pytest.approx(plain, rel=1e-12)


# ---------------------------------------------------------------------------------------------
# contact and guidance are conservative fields
# ---------------------------------------------------------------------------------------------


def test_contact_force_is_minus_gradient_of_its_potential():
    """The explicit contact spring force equals -dV/dx of the contact potential (CasADi
    gradient) at random points around the hole rim, to 1e-9 relative."""
    import casadi as ca

    model = TeleopModel(contact_params())
    n = model.n
    pos = ca.SX.sym("p", n)
    from teleonudge.models.symbolic import CasadiOps

    force, pot = model._contact(CasadiOps(), pos, None)
    fun = ca.Function("f", [pos], [force, -ca.gradient(pot, pos)])
    rng = np.random.default_rng(2)
    for _ in range(200):
        p = np.array([0.45, 0.0, 0.25]) + rng.normal(scale=[0.001, 0.001, 0.0005])
        f, g = (np.asarray(v).reshape(-1) for v in fun(p))
        assert np.allclose(f, g, rtol=1e-9, atol=1e-9 * max(1.0, np.max(np.abs(g))))


def test_peg_enters_hole_only_within_clearance():
    """Quasi-static check of the hole geometry: pressing the tool point down with 10 N over the
    hole axis meets no resistance above the bottom; 1.5 mm off-axis (3x the clearance) the top
    surface carries the load."""
    model = TeleopModel(contact_params())
    theta = model.theta()
    x = np.zeros(model.nx)
    lay = model.layout
    x[lay["robot_position"]] = [0.45, 0.0, 0.24]  # 1 cm inside the hole, on the axis
    assert np.linalg.norm(model.contact_force(x, theta)) < 1e-6
    x[lay["robot_position"]] = [0.4515, 0.0, 0.2495]  # 0.5 mm below the top, off-axis
    f = model.contact_force(x, theta)
    assert f[2] > 5.0  # ~k_e * 0.5 mm = 10 N upward


# ---------------------------------------------------------------------------------------------
# process noise
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("delay", [0.0, 0.02])
def test_process_noise_is_van_loan_of_white_force_noise(delay):
    """Q equals the integral of e^{As} G W G^T e^{A^T s} over a step, computed here by
    adaptive quadrature (scipy.integrate.quad_vec), to 1e-12 absolute (entries ~1e-8..1e-4)."""
    from scipy.integrate import quad_vec

    p = linear_params(delay=delay)
    model = TeleopModel(p)
    theta = model.theta(AssistParams(guidance_scale=0.5, workspace_scale=1.4, haptic_resistance_scale=0.3))
    a, w = model._continuous_free_space(theta)
    q_ref, _ = quad_vec(lambda s: scipy.linalg.expm(a * s) @ w @ scipy.linalg.expm(a.T * s), 0.0, p.dt, epsabs=1e-16)
    q = model.process_noise_cov(theta)
    m = 4 * model.n
    assert np.max(np.abs(q[:m, :m] - q_ref)) <= 1e-12
    assert np.all(q[m:] == 0.0) and np.all(q[:, m:] == 0.0)
    factor = model.process_noise_factor(theta)
    assert np.max(np.abs(factor @ factor.T - q)) <= 1e-15


def test_seeded_noisy_rollout_is_bit_for_bit_deterministic():
    model = TeleopModel(contact_params())
    theta = model.theta(AssistParams(guidance_scale=1.0), target=[0.45, 0.0, 0.23])

    def run(seed: int) -> np.ndarray:
        rng = np.random.default_rng(seed)
        noise = model.sample_process_noise(rng, theta, 300)
        u = rng.normal(size=(300, 3))
        return model.rollout(model.rest_state(theta), u, theta, noise)

    a, b, c = run(7), run(7), run(8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


# ---------------------------------------------------------------------------------------------
# stability sweep
# ---------------------------------------------------------------------------------------------


def test_max_stable_delay_brackets_the_onset_of_growth():
    """With a weakly damped, stiff coupling the loop destabilises at some delay: the sweep's
    answer d* is stable (spectral radius <= 1) and d* + 1 is not, and a simulation at d* + 1
    from a small perturbation grows while one at d* does not."""
    p = linear_params(coupling=dataclasses.replace(BASE.coupling, stiffness=400.0, damping_ratio=0.05),
                      handle=dataclasses.replace(BASE.handle, damping=0.0, stiffness=20.0))
    model = TeleopModel(p)
    theta = model.theta(AssistParams(workspace_scale=1.0))
    steps, radii = model.max_stable_delay(theta, max_steps=30)
    assert steps is not None and steps < 30
    assert radii[steps] <= 1.0 + 1e-9 < radii[steps + 1]
    for d, grows in ((steps, False), (steps + 1, True)):
        m = TeleopModel(dataclasses.replace(p, delay=d * p.dt))
        x = m.rest_state(theta)
        x[m.layout["handle_velocity"]] = 0.01
        for _ in range(3000):
            x = m.step(x, np.zeros(3), theta)
        assert (np.linalg.norm(x[m.layout["handle_velocity"]]) > 0.01) == grows


def test_compiled_code_equals_the_virtual_machine_bit_for_bit(tmp_path, monkeypatch):
    """The generated-C path of CompiledFunction performs the VM's operations in the same order:
    the step, the Jacobians and the outputs agree to the last bit (so a run that compiles part
    way through stays deterministic). Skipped where no C compiler exists."""
    from teleonudge.models import symbolic

    monkeypatch.setenv("TELEONUDGE_CACHE", str(tmp_path))
    if symbolic.find_compiler() is None:
        pytest.skip("no C compiler on this machine")
    model = TeleopModel(BASE)  # RK4 with saturating guidance; smaller than the contact model
    rng = np.random.default_rng(12)
    theta = random_theta(model, rng)
    points = [(random_state(model, theta, rng), rng.normal(size=3)) for _ in range(5)]
    for fast in (model._step_fast, model._jac_x_fast, model._out_fast):
        vm = [fast(x, u, theta) if fast is not model._out_fast else fast(x, theta) for x, u in points]
        assert fast.compile() and fast.compiled
        jit = [fast(x, u, theta) if fast is not model._out_fast else fast(x, theta) for x, u in points]
        for a, b in zip(vm, jit):
            for va, vb in zip(a, b):
                assert np.array_equal(va, vb)
    assert any(p.suffix == ".so" for p in (tmp_path / "casadi").iterdir())
