"""Pan-tilt head control (thesis 3.3.3, eq. 3.7).

References: hand computation with the literal numbers of configs/plant/head.toml; the
closed-form steady states of a joint under a constant load (e = tau_g / K) and under a ramp
reference (K(e) e = D(K(e)) v, solved with scipy's brentq); a 2-DoF inertia model integrated
in the test with numpy (semi-implicit Euler at 1 kHz).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq

from teleonudge.models.config import ConfigError, ParameterError, build
from teleonudge.plant.head import (
    HeadController,
    HeadInputError,
    HeadParams,
    damping,
    desired_angles,
    filter_velocity,
    head_torque,
    plan_step,
    stiffness,
)

P = HeadParams.from_config()
DT = 1e-3  # 1 kHz control loop [s]
INERTIA = np.array([0.012, 0.008])  # [kg m^2] the test plant; equal to the config's model


def test_config_is_the_documented_one():
    # the hand computations below use these literal numbers
    assert P.stiffness == (40.0, 30.0) and P.stiffness_far == (8.0, 6.0)
    assert P.soft_error == (0.08, 0.08) and P.inertia == (0.012, 0.008)
    assert P.damping_ratio == 1.0 and P.torque_limit == (4.0, 3.0)
    assert P.pitch_offset == -0.15 and P.max_velocity == (3.0, 3.0)


@pytest.mark.parametrize(
    ("mapping", "field"),
    [
        ({"stiffness_far": [50.0, 6.0]}, "stiffness_far"),  # must not be stiffer than K0
        ({"pan_limits": [1.0, -1.0]}, "pan_limits"),
        ({"tilt_limits": [-4.0, 0.5]}, "tilt_limits"),
        ({"inertia": [0.0, 0.01]}, "inertia"),
        ({"torque_limit": [4.0, -1.0]}, "torque_limit"),
        ({"pitch_offset": 2.0}, "pitch_offset"),
        ({"damping_ratio": 0.0}, "damping_ratio"),
        ({"max_velocity": [3.0]}, "max_velocity"),
    ],
)
def test_bad_parameters_name_the_field(mapping, field):
    with pytest.raises((ParameterError, ConfigError), match=field):
        build(HeadParams, mapping, "head")


# --------------------------------------------------------------------------------------------
# the law against hand computation
# --------------------------------------------------------------------------------------------


def test_torque_small_error_matches_hand_computation():
    q, qdot, q_ref = [0.1, -0.2], [0.5, -0.3], [0.15, -0.17]  # e = (0.05, 0.03) < e_s
    d_pan = 2.0 * 1.0 * math.sqrt(40.0 * 0.012)  # 1.3856 N m s/rad
    d_tilt = 2.0 * 1.0 * math.sqrt(30.0 * 0.008)  # 0.9798 N m s/rad
    expected = [40.0 * 0.05 - d_pan * 0.5, 30.0 * 0.03 - d_tilt * (-0.3)]  # [1.3072, 1.1939]
    np.testing.assert_allclose(head_torque(P, q, qdot, q_ref), expected, rtol=1e-12)
    np.testing.assert_allclose(expected, [1.307179677, 1.193938769], rtol=1e-9)


def test_torque_large_error_is_softer_and_clipped():
    # pan e = 0.3 > e_s: spring 40*0.08 + 8*(0.3-0.08) = 4.96 N m, K = 4.96/0.3
    k_pan = (40.0 * 0.08 + 8.0 * 0.22) / 0.3
    d_pan = 2.0 * math.sqrt(k_pan * 0.012)
    # tilt e = -0.2: spring -(30*0.08 + 6*0.12) = -3.12 N m -> clipped to -3.0
    tau = head_torque(P, [0.0, 0.0], [2.0, 0.0], [0.3, -0.2])
    np.testing.assert_allclose(tau[0], 4.96 - d_pan * 2.0, rtol=1e-12)  # 3.178, inside 4 N m
    assert tau[1] == -3.0
    np.testing.assert_allclose(stiffness(P, np.array([0.3, -0.2])), [k_pan, 3.12 / 0.2], rtol=1e-12)
    assert k_pan < 40.0  # softer than K0 for the large error
    # fully saturated: large error pushing the same way as the damping
    assert np.array_equal(head_torque(P, [0.0, 0.0], [-5.0, 5.0], [1.0, -1.0]), [4.0, -3.0])


def test_spring_torque_is_continuous_and_monotone_with_the_stated_slopes():
    e = np.linspace(-1.0, 1.0, 20001)
    spring = np.array([stiffness(P, np.array([x, x]))[0] * x for x in e])
    assert np.all(np.diff(spring) > 0)  # monotone: no false equilibria for large errors
    slope = np.gradient(spring, e)
    inner, outer = np.abs(e) < 0.079, np.abs(e) > 0.081
    np.testing.assert_allclose(slope[inner][1:-1], 40.0, rtol=1e-6)
    np.testing.assert_allclose(slope[outer][1:-1], 8.0, rtol=1e-6)
    # continuity at e_s: one side K0 e_s, the other the same
    assert stiffness(P, np.array([0.08, 0.08]))[0] * 0.08 == pytest.approx(3.2, rel=1e-12)
    assert stiffness(P, np.array([0.0800001, 0.0]))[0] * 0.0800001 == pytest.approx(3.2, rel=1e-5)


def test_damping_gives_the_configured_ratio_on_the_linear_joint():
    k = stiffness(P, np.zeros(2))
    d = damping(P, k)
    for i in range(2):
        # poles of I s^2 + D s + K: zeta = D / (2 sqrt(K I)) and a double real root at zeta = 1
        zeta = d[i] / (2.0 * math.sqrt(k[i] * INERTIA[i]))
        assert zeta == pytest.approx(1.0, rel=1e-12)
        roots = np.roots([INERTIA[i], d[i], k[i]])
        np.testing.assert_allclose(roots.real, -math.sqrt(k[i] / INERTIA[i]), rtol=1e-6)


def test_desired_angles_offset_wrap_and_bounds():
    np.testing.assert_allclose(desired_angles(P, 0.3, 0.0), [0.3, -0.15])  # look slightly down
    np.testing.assert_allclose(desired_angles(P, 0.3 + 2 * math.pi, 0.1), [0.3, -0.05], atol=1e-12)
    np.testing.assert_allclose(desired_angles(P, 3.0, 2.0), [1.5, 0.45])  # clipped to bounds
    np.testing.assert_allclose(desired_angles(P, -3.0, -2.0), [-1.5, -0.9])
    with pytest.raises(HeadInputError, match="HMD"):
        desired_angles(P, float("nan"), 0.0)


def test_velocity_filter_is_the_stated_first_order_low_pass():
    # constant true velocity 1 rad/s: the filtered value approaches it as 1 - (1-alpha)^n
    alpha = DT / (DT + 1.0 / (2 * math.pi * 50.0))
    v = np.zeros(2)
    for n in range(1, 11):
        v = filter_velocity(P, np.array([n * DT, 0.0]), np.array([(n - 1) * DT, 0.0]), v, DT)
        assert v[0] == pytest.approx(1.0 - (1.0 - alpha) ** n, rel=1e-9)


def test_controller_torque_is_the_pure_law():
    c = HeadController(P)
    c.reset([0.0, 0.0], 0.0)
    c.set_reference(0.7, 0.2)
    rng = np.random.default_rng(3)
    q = np.zeros(2)
    for k in range(1, 200):
        q = q + rng.normal(0, 1e-3, 2)
        cmd = c.update(q, k * DT)
        np.testing.assert_array_equal(cmd.torque, head_torque(P, q, cmd.qdot, cmd.q_ref))
        np.testing.assert_array_equal(cmd.stiffness, stiffness(P, np.array(cmd.q_ref) - q))


# --------------------------------------------------------------------------------------------
# planner and limits under adversarial input
# --------------------------------------------------------------------------------------------

_angle = st.one_of(
    st.floats(-10.0, 10.0),
    st.sampled_from([float("nan"), float("inf"), -float("inf"), 1e12, -1e12, math.pi, -math.pi]),
)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    hmd=st.lists(st.tuples(_angle, _angle), min_size=5, max_size=60),
    dts=st.lists(st.sampled_from([1e-4, 1e-3, 1e-3, 1e-3, 5e-3, 0.02, 0.5]), min_size=5, max_size=60),
    kick=st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50)), min_size=5, max_size=60),
)
def test_adversarial_inputs_keep_reference_velocity_bounds_and_torque_limits(hmd, dts, kick):
    c = HeadController(P)
    q, v, t = np.array([0.2, -0.1]), np.zeros(2), 0.0
    c.reset(q, t)
    lo, hi = P.lower, P.upper
    vmax, tau_max = np.array(P.max_velocity), np.array(P.torque_limit)
    prev_ref, prev_goal = np.array(c.q_ref), np.array(c.q_goal)
    n = max(len(hmd), len(dts), len(kick))
    for i in range(n * 10):  # 10 control ticks per HMD sample
        if i % 10 == 0:
            yaw, pitch = hmd[(i // 10) % len(hmd)]
            accepted = c.set_reference(yaw, pitch)
            assert accepted == (math.isfinite(yaw) and math.isfinite(pitch))
        dt = dts[i % len(dts)]
        t_prev, t = t, t + dt
        dt_seen = t - t_prev  # what the controller sees: float sums round (1e-12 of 1e-4 s)
        cmd = c.update(q, t)
        tau, ref, goal = np.array(cmd.torque), np.array(cmd.q_ref), np.array(cmd.q_goal)
        assert np.all(np.abs(tau) <= tau_max)
        assert np.all((lo <= ref) & (ref <= hi)) and np.all((lo <= goal) & (goal <= hi))
        # the interpolated reference never moves faster than max_velocity, and after a gap
        # by no more than max_velocity * max_dt (slack: a few ulp of the angles)
        assert np.all(np.abs(ref - prev_ref) <= vmax * min(dt_seen, P.max_dt) * (1 + 1e-12) + 1e-15)
        if cmd.reference_held:
            np.testing.assert_array_equal(goal, prev_goal)  # NaN/inf HMD: previous goal held
        prev_ref, prev_goal = ref, goal
        # an adversarial plant: the measured state is kicked around, even outside the bounds
        fx = np.array(kick[i % len(kick)])
        v = v + (tau + fx) / INERTIA * min(dt, 1e-3)
        q = q + v * min(dt, 1e-3)
        q = np.clip(q, -3.0, 3.0)
        v = np.clip(v, -100.0, 100.0)


def test_planner_moves_on_a_straight_line_and_reaches_the_goal():
    ref, goal = np.array([0.0, 0.0]), np.array([0.9, -0.3])
    path = [ref]
    for _ in range(400):
        ref = plan_step(P, ref, goal, DT)
        path.append(ref)
    path = np.array(path)
    np.testing.assert_array_equal(path[-1], goal)
    # pan is the limiting joint: 0.9 rad at 3 rad/s = 0.3 s; tilt moves in proportion
    arrive = np.argmax(np.all(path == goal, axis=1))
    assert arrive == pytest.approx(300, abs=1)
    np.testing.assert_allclose(path[1:arrive, 1] / path[1:arrive, 0], -1.0 / 3.0, rtol=1e-9)


def test_a_long_gap_does_not_make_the_reference_jump():
    c = HeadController(P)
    c.reset([0.0, 0.0], 0.0)
    c.set_reference(1.2, 0.0)
    cmd = c.update([0.0, 0.0], 2.0)  # 2 s without a control tick (a pause, a hiccup)
    assert abs(cmd.q_ref[0]) <= P.max_velocity[0] * P.max_dt + 1e-15
    assert cmd.qdot == (0.0, 0.0)  # velocity filter restarted


def test_bad_state_input_raises_naming_the_field():
    c = HeadController(P)
    c.reset([0.0, 0.0], 0.0)
    with pytest.raises(HeadInputError, match="q "):
        c.update([float("nan"), 0.0], 0.001)
    with pytest.raises(HeadInputError, match="shape"):
        c.update([0.0, 0.0, 0.0], 0.001)
    with pytest.raises(HeadInputError, match="does not increase"):
        c.update([0.0, 0.0], 0.0)
    with pytest.raises(HeadInputError, match="qdot"):
        head_torque(P, [0.0, 0.0], [float("inf"), 0.0], [0.0, 0.0])
    with pytest.raises(HeadInputError, match="q_ref"):
        head_torque(P, [0.0, 0.0], [0.0, 0.0], [0.0, float("nan")])
    with pytest.raises(HeadInputError, match="HMD"):
        c.set_reference("left", 0.0)
    assert c.set_reference(float("nan"), 0.0) is False and c.held_samples == 1


# --------------------------------------------------------------------------------------------
# closed loop on a 2-DoF inertia model
# --------------------------------------------------------------------------------------------


def _simulate(c, q0, seconds, load=(0.0, 0.0), hmd=None):
    """Semi-implicit Euler of I qdd = tau + load at 1 kHz; returns times, the angles the
    controller measured at those times, and its commands."""
    q, v = np.array(q0, float), np.zeros(2)
    c.reset(q, 0.0)
    if hmd is not None:
        c.set_reference(*hmd)
    ts, qs, cmds = [], [], []
    for k in range(1, int(round(seconds / DT)) + 1):
        t = k * DT
        cmd = c.update(q, t)
        ts.append(t)
        qs.append(q.copy())
        cmds.append(cmd)
        v = v + (np.array(cmd.torque) + load) / INERTIA * DT
        q = q + v * DT
    return np.array(ts), np.array(qs), cmds


def test_step_target_is_reached_within_half_a_second_without_overshoot():
    # operator turns 0.8 rad right and looks 0.35 rad down: goal pan 0.8, tilt -0.35-0.15
    c = HeadController(P)
    ts, qs, cmds = _simulate(c, [0.0, 0.0], 2.0, hmd=(0.8, -0.35))
    goal = np.array([0.8, -0.5])
    np.testing.assert_allclose(cmds[-1].q_goal, goal)
    err = np.abs(qs - goal).max(axis=1)
    # planner: pan limits, 0.8 rad / 3 rad/s = 0.267 s; then ~4/omega_n = 0.07 s to settle
    after = ts >= 0.5
    assert err[after].max() < 1e-3  # within 1 mrad from 0.5 s on, and it stays there
    assert err[-1] < 1e-9
    assert qs[:, 0].max() <= goal[0] + 1e-3 and qs[:, 1].min() >= goal[1] - 1e-3  # no overshoot
    assert max(abs(cm.torque[0]) for cm in cmds) < P.torque_limit[0]


@pytest.mark.parametrize(
    ("joint", "q0", "hmd", "seconds"),
    [
        (0, [-1.4, -0.15], (1.4, 0.0), 0.8),  # pan sweep 2.8 rad: 0.93 s at 3 rad/s
        (1, [0.0, -0.9], (0.0, 0.6), 0.42),  # tilt sweep -0.9 -> 0.45 rad: 0.45 s
    ],
)
def test_ramp_tracking_lag_matches_the_closed_form(joint, q0, hmd, seconds):
    # on a constant-velocity reference (v = 3 rad/s) the steady lag solves
    # K(e) e = D(K(e)) v (inertia only: qddot = 0 means zero torque)
    c = HeadController(P)
    ts, qs, cmds = _simulate(c, q0, seconds, hmd=hmd)
    v = P.max_velocity[joint]

    def residual(e):
        k = stiffness(P, np.array([e, e]))[joint]
        return k * e - damping(P, np.array([k, k]))[joint] * v

    e_star = brentq(residual, 1e-6, 1.0)  # ~0.12 rad: beyond e_s, on the soft branch
    lag = cmds[-1].q_ref[joint] - qs[-1, joint]
    # by the end of the sweep the lag has converged: pan to 6e-7, the shorter tilt sweep to
    # 2.5e-4 relative (measured); 1e-3 bounds both with margin
    assert lag == pytest.approx(e_star, rel=1e-3)
    assert abs(cmds[-1].torque[joint]) < 1e-2  # and the torque is ~0 on the ramp


def test_constant_load_steady_error_is_load_over_stiffness():
    # a tilt load of 0.3 N m (camera off-centre) with no gravity compensation in eq. 3.7
    c = HeadController(P)
    ts, qs, cmds = _simulate(c, [0.0, -0.15], 1.5, load=(0.0, -0.3), hmd=(0.0, 0.0))
    e_tilt = -0.15 - qs[-1, 1]
    assert e_tilt == pytest.approx(0.3 / 30.0, rel=1e-6)  # 0.01 rad < e_s: linear regime


# --------------------------------------------------------------------------------------------
# the controller fitted to the plant's head
# --------------------------------------------------------------------------------------------


def test_plant_head_inertia_is_the_mass_matrix_diagonal_and_fits_the_controller():
    """MujocoPlant.head_joint_model(): the pan inertia is the tilt assembly swung about the pan
    axis (parallel-axis: far above the config's 0.012 kg m^2), compared with an independent
    finite-difference of MuJoCo's inverse dynamics (tau = M qdd at rest, gravity removed)."""
    import copy

    import mujoco

    from teleonudge.plant.head import fit_to_joints
    from teleonudge.plant.mujoco_plant import MujocoPlant
    from teleonudge.plant.scenes import HEAD_JOINTS, build_insertion_scene

    plant = MujocoPlant(build_insertion_scene(), np.random.default_rng(0))
    inertia, ranges, limits = plant.head_joint_model()
    m = plant.model
    for k, name in enumerate(HEAD_JOINTS):
        d = copy.copy(plant.data)
        d.qvel[:] = 0.0
        dof = m.jnt_dofadr[m.joint(name).id]
        mujoco.mj_inverse(m, d)
        bias = d.qfrc_inverse[dof]
        d.qacc[:] = 0.0
        d.qacc[dof] = 1.0  # 1 rad/s^2 on this joint alone
        mujoco.mj_inverse(m, d)
        assert inertia[k] == pytest.approx(d.qfrc_inverse[dof] - bias, rel=1e-9)
    assert inertia[0] > 5 * P.inertia[0]  # why the plant's inertia, not the config's, must set the damping
    fitted = fit_to_joints(P, inertia, ranges, limits)
    assert fitted.inertia == tuple(inertia) and fitted.stiffness == P.stiffness
    k = np.array(P.stiffness)
    np.testing.assert_allclose(damping(fitted, k) / (2.0 * np.sqrt(k * inertia)), P.damping_ratio, rtol=1e-12)


def test_controller_bounds_beyond_the_plant_are_refused():
    from teleonudge.plant.head import fit_to_joints

    ranges = [[-1.57, 1.57], [-1.2, 0.5]]
    with pytest.raises(ParameterError, match=r"tilt_limits = \(-0.9, 0.45\).*exceed the plant's joint range"):
        fit_to_joints(P, [0.17, 0.014], [[-1.57, 1.57], [-0.5, 0.5]], [4.0, 4.0])
    with pytest.raises(ParameterError, match=r"torque_limit\[1\] = 3.0 .*exceeds the plant's drive limit 2.0"):
        fit_to_joints(P, [0.17, 0.014], ranges, [4.0, 2.0])
    with pytest.raises(ParameterError, match=r"plant head inertia\[1\]"):
        fit_to_joints(P, [0.17, 0.0], ranges, [4.0, 4.0])


class _ReferenceHead:
    """Eq. 3.7 with its planner and velocity filter written out in plain Python floats: the
    implementation HeadController had before the kernels became the only one (same float
    operations in the same order, Python's min/max/abs/math), kept here as the independent
    reference both the kernel (head_tick) and HeadController are checked against."""

    def __init__(self, p):
        self.p = p
        self.started, self.ref, self.goal = False, (0.0, 0.0), None
        self.prev, self.qdot, self.t_prev, self.held = (0.0, 0.0), (0.0, 0.0), 0.0, False

    def set_reference(self, yaw, pitch):
        p = self.p
        if not (math.isfinite(yaw) and math.isfinite(pitch)):
            self.held = True
            return
        pan = math.atan2(math.sin(yaw), math.cos(yaw))
        tilt = pitch + p.pitch_offset
        self.goal = (min(max(pan, p.pan_limits[0]), p.pan_limits[1]), min(max(tilt, p.tilt_limits[0]), p.tilt_limits[1]))
        self.held = False

    def update(self, q0, q1, t):
        p = self.p
        if not self.started:
            self.ref = (min(max(q0, p.pan_limits[0]), p.pan_limits[1]), min(max(q1, p.tilt_limits[0]), p.tilt_limits[1]))
            if self.goal is None:
                self.goal = self.ref
            self.qdot, self.started = (0.0, 0.0), True
        else:
            dt = t - self.t_prev
            if dt > p.max_dt:
                self.qdot = (0.0, 0.0)
            else:
                alpha = dt / (dt + 1.0 / (2.0 * math.pi * p.velocity_cutoff_hz))
                (v0, v1), (p0, p1) = self.qdot, self.prev
                self.qdot = (v0 + alpha * ((q0 - p0) / dt - v0), v1 + alpha * ((q1 - p1) / dt - v1))
            dtp = min(dt, p.max_dt)
            (r0, r1), (g0, g1) = self.ref, self.goal
            d0, d1 = g0 - r0, g1 - r1
            scale = 1.0
            reach0, reach1 = p.max_velocity[0] * dtp, p.max_velocity[1] * dtp
            if abs(d0) > reach0:
                scale = reach0 / abs(d0)
            if abs(d1) > reach1:
                scale = min(scale, reach1 / abs(d1))
            self.ref = (min(max(r0 + scale * d0, p.pan_limits[0]), p.pan_limits[1]),
                        min(max(r1 + scale * d1, p.tilt_limits[0]), p.tilt_limits[1]))
        self.prev, self.t_prev = (q0, q1), t

        def k_of(i, e):
            a = abs(e)
            if a <= p.soft_error[i]:
                return p.stiffness[i]
            return (p.stiffness[i] * p.soft_error[i] + p.stiffness_far[i] * (a - p.soft_error[i])) / a

        e = (self.ref[0] - q0, self.ref[1] - q1)
        k = [k_of(i, e[i]) for i in range(2)]
        d = [2.0 * p.damping_ratio * math.sqrt(k[i] * p.inertia[i]) for i in range(2)]
        tau = [min(max(k[i] * e[i] - d[i] * self.qdot[i], -p.torque_limit[i]), p.torque_limit[i]) for i in range(2)]
        return [*self.qdot, *self.ref, *self.goal, *tau, *k, float(self.held), *d]


def test_compiled_head_tick_and_controller_are_the_reference_law_bit_for_bit():
    """The lockstep loop's compiled kernel (head_tick, look_at_tool with CPython's hypot) and
    HeadController (the live avatar's) against the plain-Python reference of eq. 3.7 above on
    random sequences: NaN HMD samples (held), large goals (planner saturates), gaps beyond max_dt
    (velocity reset), a fitted (large) pan inertia. Exact equality: the kernels are meant to
    repeat the same float operations."""
    import dataclasses
    import math as m

    from teleonudge.plant.head import HS_FAULT, N_HOUT, head_tick, look_at_tool, new_state, pack_params, py_hypot

    rng = np.random.default_rng(7)
    for trial in range(20):
        params = P if trial % 2 == 0 else dataclasses.replace(P, inertia=(0.17, 0.014))
        ref, ctl = _ReferenceHead(params), HeadController(params)
        hp, hs, out = pack_params(params), new_state(), np.zeros(N_HOUT)
        t = 0.0
        q = rng.uniform(-0.5, 0.5, 2)
        for _ in range(300):
            t += 0.005 if rng.random() > 0.05 else 0.02  # occasional gap > max_dt
            q = q + rng.normal(0.0, 0.01, 2)
            site = rng.normal(0.0, 0.5, (1, 3))
            R = rng.normal(0.0, 1.0, (1, 9))
            cam = rng.normal(0.0, 0.5, 3)
            o = float(rng.uniform(0.0, 0.2))
            dx = site[0, 0] + o * R[0, 2] - cam[0]
            dy = site[0, 1] + o * R[0, 5] - cam[1]
            dz = site[0, 2] + o * R[0, 8] - cam[2]
            yaw, pitch = m.atan2(dy, dx), m.atan2(dz, m.hypot(dx, dy))  # the runtime's former Python HMD
            if rng.random() < 0.05:
                yaw = float("nan")
            assert look_at_tool(site, R, 0, o, cam) == (m.atan2(dy, dx), m.atan2(dz, m.hypot(dx, dy)))
            ref.set_reference(yaw, pitch)
            want = ref.update(float(q[0]), float(q[1]), t)
            ctl.set_reference(yaw, pitch)
            cmd = ctl.update(q, t)
            assert head_tick(hp, hs, float(q[0]), float(q[1]), yaw, pitch, t, out)
            got = out.tolist()
            want_tick = want[:10] + [yaw, pitch] + want[10:]
            assert all(a == b or (a != a and b != b) for a, b in zip(got, want_tick)), (trial, got, want_tick)
            got_ctl = [*cmd.qdot, *cmd.q_ref, *cmd.q_goal, *cmd.torque, *cmd.stiffness, float(cmd.reference_held),
                       *cmd.damping]
            assert got_ctl == want, (trial, got_ctl, want)
        assert hs[HS_FAULT] == 0.0
        np.testing.assert_array_equal(ctl.state, hs)  # the controller's packed state is the loop's
    # a NaN joint angle is a fault (the loop stops; the runtime raises HeadInputError)
    assert not head_tick(hp, hs, float("nan"), 0.0, 0.0, 0.0, t + 0.005, out) and hs[HS_FAULT] == 1.0
    # CPython's hypot, not libm's (they differ in the last bit for ~0.2 % of arguments)
    xy = rng.standard_normal((20000, 2)) * 10.0 ** rng.integers(-6, 6, (20000, 2))
    assert all(py_hypot(x, y) == m.hypot(x, y) for x, y in xy.tolist())
    assert py_hypot(0.0, -0.0) == 0.0 and py_hypot(float("inf"), float("nan")) == float("inf")


def test_controller_time_fault_leaves_its_state_as_it_was():
    c = HeadController(P)
    c.reset([0.1, 0.0], 0.0)
    c.set_reference(0.5, 0.0)
    c.update([0.1, 0.0], 0.001)
    before = c.state.copy()
    with pytest.raises(HeadInputError, match="does not increase"):
        c.update([0.1, 0.0], 0.001)
    np.testing.assert_array_equal(c.state, before)  # fault flag cleared, nothing applied
    c.update([0.1, 0.0], 0.002)  # and it goes on
    c.hold()
    np.testing.assert_array_equal(c.q_goal, c.q_ref)
