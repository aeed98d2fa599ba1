"""Cartesian impedance law (thesis 3.3.2): against an independent computation, null-space
consistency, static tracking, compliance F/k, torque and torque-rate limits."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from teleonudge.models import geometry as G
from teleonudge.models.config import ParameterError
from teleonudge.models.robot import PandaLimits, RobotConfig, make_arm
from teleonudge.plant.arm_control import (
    ArmState,
    ImpedanceConfig,
    ImpedanceController,
    ImpedanceGains,
    hinge_chain_terms,
    interpolate_reference,
)
from teleonudge.plant.device import DeviceConfig
from teleonudge.plant.haptic import HapticConfig, HapticGains
from teleonudge.plant.mujoco_plant import MujocoPlant
from teleonudge.plant.scenes import build_arm_scene
from teleonudge.plant.teleop import MODE_HANDSHAKE, MODE_HOLD, TeleopCore

ROBOT = RobotConfig.default()
LIM = PandaLimits.from_urdf()
ARM = make_arm("pinocchio", ROBOT)


def _unlimited(config: ImpedanceConfig) -> ImpedanceGains:
    g = ImpedanceGains.from_config(dataclasses.replace(config, torque_rate_limit=1e12), ROBOT)
    return dataclasses.replace(g, torque_limits=np.full(7, 1e12))


def _random_state(rng):
    q = rng.uniform(LIM.lower + 0.1, LIM.upper - 0.1)
    qd = rng.normal(0.0, 0.5, 7)
    t = ARM.terms(q)
    ref = t.ee_pose @ G.exp_se3(np.concatenate([rng.normal(0, 0.03, 3), rng.normal(0, 0.3, 3)]))
    return q, qd, t, ref


@pytest.mark.parametrize("mode", ["se3", "decoupled"])
def test_law_matches_an_independent_computation(mode):
    """tau = J^T (K e - D J qd) + N (K_n (q0 - q) - D_n qd) + g with J, g from pinocchio, the
    error from pinocchio's log6 (se3) or geometry.pose_error (decoupled), N = I - J^T (J J^T)^-1 J
    via numpy's pinv. 50 random configurations and references; round-off tolerance 1e-9
    relative (the two sides share no code)."""
    rng = np.random.default_rng(1)
    gains = _unlimited(ImpedanceConfig(pose_error=mode))
    ctrl = ImpedanceController(gains)
    c = gains.config
    K = np.diag([c.translational_stiffness] * 3 + [c.rotational_stiffness] * 3)
    D = np.diag([2 * c.damping_ratio * np.sqrt(c.translational_stiffness * c.apparent_mass)] * 3
                + [2 * c.damping_ratio * np.sqrt(c.rotational_stiffness * c.apparent_inertia)] * 3)
    kn = np.array(c.null_stiffness)
    dn = 2 * c.null_damping_ratio * np.sqrt(kn * np.array(c.null_inertia))
    q0 = np.array(ROBOT.active_mount.nominal_posture)
    for _ in range(50):
        q, qd, t, ref = _random_state(rng)
        J, g, T = t.jacobian, t.gravity, t.ee_pose
        if mode == "se3":
            xi = pin.log6(pin.SE3(T).inverse() * pin.SE3(ref)).vector  # body frame, (v, w)
            R = T[:3, :3]
            e = np.concatenate([R @ xi[:3], R @ xi[3:]])
        else:
            e = G.pose_error(ref, T)
        F = K @ e - D @ (J @ qd)
        N = np.eye(7) - np.linalg.pinv(J) @ J
        expected = J.T @ F + N @ (kn * (q0 - q) - dn * qd) + g
        out = ctrl.torque(ArmState(q, qd, T, J, g), ref, np.zeros(7))
        assert np.allclose(out.wrench, F, rtol=1e-9, atol=1e-9)
        assert np.allclose(out.tau, expected, rtol=1e-9, atol=1e-8 * max(1.0, np.abs(expected).max()))
        assert not out.singular


def test_null_space_torque_produces_no_task_space_force():
    """(J J^T)^-1 J (N tau_0) = 0 and J^+T-consistency: the null-space torque moves nothing at the
    TCP, to 1e-10 (relative to |tau_0|)."""
    rng = np.random.default_rng(2)
    ctrl = ImpedanceController(_unlimited(ImpedanceConfig()))
    for _ in range(50):
        q, qd, t, ref = _random_state(rng)
        out = ctrl.torque(ArmState(q, qd, t.ee_pose, t.jacobian, t.gravity), ref, np.zeros(7))
        J = t.jacobian
        f_null = np.linalg.solve(J @ J.T, J @ out.tau_null)
        assert np.abs(f_null).max() <= 1e-10 * max(1.0, np.abs(out.tau_null).max())
        assert np.abs(out.tau_null).max() > 1e-3  # it is not trivially zero


def test_mujoco_terms_match_pinocchio():
    """The loop's Jacobian and gravity, computed from MuJoCo's joint axes/anchors and subtree
    COMs, equal pinocchio's at random configurations (1e-8: the engines agree to that)."""
    scene = build_arm_scene()
    plant = MujocoPlant(scene, np.random.default_rng(0))
    m, d = scene.model, scene.data
    v = plant.loop_views()
    rng = np.random.default_rng(3)
    J = np.zeros((6, 7))
    g = np.zeros(7)
    for _ in range(20):
        q = rng.uniform(LIM.lower, LIM.upper)
        d.qpos[scene.arm_qadr] = q
        d.qpos[scene.finger_qadr] = ROBOT.gripper.max_width / 2
        mujoco.mj_forward(m, d)
        hinge_chain_terms(v.xanchor, v.xaxis, v.jnt_ids, v.body_ids, d.site_xpos[v.site].copy(), v.subtree_com,
                          v.subtree_mass, v.gravity, J, g)
        ref = make_arm("pinocchio", ROBOT, finger=ROBOT.gripper.max_width / 2).terms(q)
        assert np.allclose(J, ref.jacobian, atol=1e-8)
        assert np.allclose(g, ref.gravity, atol=1e-8)


def test_reference_interpolation_is_twist_limited():
    ref_p, ref_q = np.zeros(3), np.array([1.0, 0, 0, 0])
    cmd_p, cmd_q = np.array([0.3, 0.4, 0.0]), G.matrix_to_quat(G.exp_so3([0, 0, 1.0]))
    steps = 0
    while not (np.allclose(ref_p, cmd_p) and np.allclose(ref_q, cmd_q)):
        prev_p, prev_q = ref_p.copy(), ref_q.copy()
        interpolate_reference(ref_p, ref_q, cmd_p, cmd_q, 0.001, 0.002)
        assert np.linalg.norm(ref_p - prev_p) <= 0.001 + 1e-12
        assert G.quat_angle(ref_q, prev_q) <= 0.002 + 1e-9
        steps += 1
        assert steps < 1000
    assert steps == 500  # 0.5 m at 1 mm per tick; the 1 rad turn takes 500 ticks too


def _arm_core(delay: int = 0):
    scene = build_arm_scene()
    plant = MujocoPlant(scene, np.random.default_rng(0))
    plant.forward()
    gains = ImpedanceGains.from_config(ImpedanceConfig(), ROBOT)
    core = TeleopCore(plant, gains, HapticGains.from_config(HapticConfig()), DeviceConfig(), np.eye(3), delay, 30.0)
    core.hold_current_pose()
    return scene, plant, core


def test_static_reference_reached_within_tolerance_and_time():
    """A 5 cm / 0.2 rad step of the command is tracked (interpolated at <= 0.25 m/s, 1 rad/s):
    within 1.5 s the TCP is within 1 mm and 0.01 rad of it (compliant impedance, no integral)."""
    scene, plant, core = _arm_core()
    T0 = plant.ee_pose()
    goal = T0 @ G.transform(G.exp_so3([0.0, 0.0, 0.2]), [0.0, 0.0, 0.0])
    goal[:3, 3] += [0.03, -0.04, 0.0]
    core.set_command(goal[:3, 3], G.matrix_to_quat(goal[:3, :3]))
    core.set_mode(MODE_HANDSHAKE)
    core.advance(1500)
    T = plant.ee_pose()
    assert np.linalg.norm(T[:3, 3] - goal[:3, 3]) < 1e-3
    assert G.rotation_angle(goal[:3, :3] @ T[:3, :3].T) < 0.01
    assert core.counters[3] == 0  # never saturated


def test_steady_state_deflection_is_force_over_stiffness():
    """A 10 N force at the TCP (MuJoCo xfrc_applied) deflects the TCP by F/k = 10 mm within 5%."""
    scene, plant, core = _arm_core()
    core.set_mode(MODE_HANDSHAKE)
    T0 = plant.ee_pose()
    core.set_command(T0[:3, 3], G.matrix_to_quat(T0[:3, :3]))
    core.advance(500)
    p_before = plant.ee_pose()[:3, 3]
    m, d = scene.model, scene.data
    hand = m.body("panda_hand").id
    F = np.array([0.0, 10.0, 0.0])
    for _ in range(3000):
        r = plant.ee_pose()[:3, 3] - d.xipos[hand]
        d.xfrc_applied[hand, :3] = F
        d.xfrc_applied[hand, 3:] = np.cross(r, F)
        core.advance(1)
    dp = plant.ee_pose()[:3, 3] - p_before
    k = core.arm_gains.config.translational_stiffness
    assert abs(dp[1] - F[1] / k) < 0.05 * F[1] / k
    assert np.linalg.norm(dp[[0, 2]]) < 0.05 * F[1] / k


def _adversarial(seconds: float):
    scene, plant, core = _arm_core()
    core.set_mode(MODE_HOLD)  # the reference is written directly: no interpolation shields the law
    rng = np.random.default_rng(4)
    lim = np.array(ROBOT.torque_limits)
    rate = core.arm_gains.config.torque_rate_limit * plant.control_dt
    prev = core.tau.copy()
    T0 = plant.ee_pose()
    for k in range(int(seconds * 1000)):
        if k % 50 == 0:  # a new wild command every 50 ms: up to 0.5 m and pi rad away
            goal = T0 @ G.exp_se3(np.concatenate([rng.uniform(-0.5, 0.5, 3), rng.uniform(-np.pi, np.pi, 3)]))
            core.ref[:3] = goal[:3, 3]
            core.ref[3:] = G.matrix_to_quat(goal[:3, :3])
        core.advance(1)
        tau = plant.arm_joint_torques()
        assert np.all(np.abs(tau) <= lim + 1e-9)
        assert np.all(np.abs(tau - prev) <= rate + 1e-9)
        prev = tau
    return core


def test_adversarial_references_respect_torque_and_rate_limits():
    """2 s of wild reference jumps written straight into the impedance reference (the 10 s
    version is slow): no torque beyond its limit, no torque rate beyond 1000 N m/s, checked at
    every tick; both limits were actually active."""
    core = _adversarial(2.0)
    assert core.counters[2] > 0 and core.counters[3] > 0  # rate-limited and saturated ticks


@pytest.mark.slow
def test_adversarial_references_10s():
    core = _adversarial(10.0)
    assert core.counters[2] > 0


def test_pure_law_limits_under_adversarial_inputs():
    """The law alone, fed random states and references metres away, never exceeds the limits."""
    rng = np.random.default_rng(5)
    gains = ImpedanceGains.from_config(ImpedanceConfig(translational_stiffness=5000.0), ROBOT)
    ctrl = ImpedanceController(gains)
    prev = np.zeros(7)
    saturated = False
    for _ in range(2000):
        q, qd, t, _ = _random_state(rng)
        ref = G.transform(G.exp_so3(rng.uniform(-3, 3, 3)), rng.uniform(-2, 2, 3))
        out = ctrl.torque(ArmState(q, qd * 10, t.ee_pose, t.jacobian, t.gravity), ref, prev)
        assert np.all(np.abs(out.tau) <= gains.torque_limits + 1e-12)
        assert np.all(np.abs(out.tau - prev) <= 1.0 + 1e-12)
        saturated |= out.saturated
        prev = out.tau
    assert saturated


def test_bad_inputs_and_config_are_named():
    ctrl = ImpedanceController(ImpedanceGains.from_config(ImpedanceConfig(), ROBOT))
    t = ARM.terms(np.array(ROBOT.active_mount.nominal_posture))
    q = np.array(ROBOT.active_mount.nominal_posture)
    with pytest.raises(ParameterError, match="qd"):
        ctrl.torque(ArmState(q, np.full(7, np.nan), t.ee_pose, t.jacobian, t.gravity), t.ee_pose, np.zeros(7))
    with pytest.raises(ParameterError, match="jacobian"):
        ctrl.torque(ArmState(q, q, t.ee_pose, t.jacobian[:3], t.gravity), t.ee_pose, np.zeros(7))
    with pytest.raises(ParameterError, match="translational_stiffness"):
        ImpedanceConfig(translational_stiffness=-1.0)
    with pytest.raises(ParameterError, match="pose_error"):
        ImpedanceConfig(pose_error="euler")
    with pytest.raises(ParameterError, match="null_stiffness"):
        ImpedanceConfig(null_stiffness=(1.0, 2.0))
