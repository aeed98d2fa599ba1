"""The live devices' control kernels against independent references: the avatar step vs the
Python impedance controller and the mapping's closed form; the haptic step vs the Python
renderer (HapticRenderer) with the mapping inverse written out in numpy."""

from __future__ import annotations

import numpy as np
import pytest

from teleonudge.models import geometry as G
from teleonudge.plant.arm_control import ArmState, ImpedanceConfig, ImpedanceController, ImpedanceGains
from teleonudge.plant.haptic import HapticConfig, HapticGains, HapticRenderer
from teleonudge.plant.live_avatar import (
    A_ANCHOR,
    A_HAVE_SP,
    A_MODE,
    A_SWS,
    AvatarController,
    MujocoAvatarBackend,
)
from teleonudge.plant.live_haptic import (
    H_ANCHOR,
    H_FB_VALID,
    H_GINS,
    H_MODE,
    H_SG,
    H_SHAP,
    H_SWS,
    H_TARGET_VALID,
    H_TP,
    H_TQ,
    HapticController,
    VirtualHapticBackend,
)
from teleonudge.plant.device import D_P, D_Q, D_V, D_W, DeviceConfig
from teleonudge.plant.teleop import MODE_ENGAGED, MODE_HANDSHAKE, MODE_HOLD, R_TOTAL


@pytest.fixture(scope="module")
def avatar():
    from teleonudge.plant.live_avatar import _insertion_task_and_plant

    task, plant = _insertion_task_and_plant(True, 0)
    gains = ImpedanceGains.from_config(ImpedanceConfig.from_config())
    backend = MujocoAvatarBackend(plant, task.active_peg)
    backend.start()
    ctrl = AvatarController(backend, gains, np.eye(3), 30.0, np.zeros(3))
    return ctrl, plant, gains


def test_avatar_hold_torque_is_the_impedance_law(avatar):
    ctrl, plant, gains = avatar
    b = ctrl.b
    b.ctl[A_MODE] = MODE_HOLD
    ref = b.ref.copy()
    for _ in range(5):
        ctrl.tick()
    # reproduce the last tick with the Python controller on the state the kernel read
    state = ArmState(q=b.q.copy(), qd=b.qd.copy(), ee_pose=G.transform(b.R.copy(), b.p.copy()), jacobian=b.J.copy(),
                     gravity=b.grav.copy())
    tau_prev = b.tau.copy()
    ctrl.tick()
    out = ImpedanceController(gains).torque(ArmState(b.q.copy(), b.qd.copy(), G.transform(b.R.copy(), b.p.copy()), b.J.copy(),
                                                     b.grav.copy()),
                                            G.transform(G.quat_to_matrix(b.ref[3:]), b.ref[:3]), tau_prev)
    # same compiled law on the same inputs: equal to round-off (1e-9 N m)
    np.testing.assert_allclose(b.tau, out.tau, atol=1e-9)
    np.testing.assert_array_equal(b.ref, ref)  # hold: the reference does not move
    assert state.q.shape == (7,)


def test_avatar_engaged_command_is_the_mapping_closed_form(avatar):
    ctrl, plant, gains = avatar
    b = ctrl.b
    s_ws = 1.5
    rng = np.random.default_rng(3)
    R_WH = G.rpy_to_matrix(rng.uniform(-0.3, 0.3, 3))
    ctrl.R_WH[:] = R_WH
    b.handle[:3] = [0.01, -0.02, 0.005]
    b.handle[3:] = [1.0, 0.0, 0.0, 0.0]
    b.ctl[A_SWS] = s_ws
    b.ctl[A_MODE] = MODE_ENGAGED
    b.ctl[A_HAVE_SP] = 1.0
    b.ctl[A_ANCHOR] = 1.0
    ctrl.tick()
    p_h0, p_r0 = b.mapping[0:3].copy(), b.mapping[7:10].copy()
    np.testing.assert_allclose(p_h0, b.handle[:3])
    # move the handle: the command follows p_cmd = p_r0 + s_ws R_WH (p_h - p_h0)
    d = np.array([0.02, 0.01, -0.015])
    b.handle[:3] = p_h0 + d
    ref_before = b.ref.copy()
    ctrl.tick()
    np.testing.assert_allclose(b.cmd[:3], p_r0 + s_ws * R_WH @ d, atol=1e-12)
    # the reference moves towards it by at most max_linear_speed * dt per tick (5e-4 m)
    step = np.linalg.norm(b.ref[:3] - ref_before[:3])
    assert step <= gains.config.max_linear_speed * plant.control_dt + 1e-12
    ctrl.R_WH[:] = np.eye(3)


def test_avatar_wrench_estimate_converges_to_the_applied_wrench(avatar):
    from teleonudge.plant.live_avatar import A_FILTER, ArmBuffers, avatar_control_step

    ctrl, plant, gains = avatar
    b = ArmBuffers()
    b.ctl[:] = ctrl.b.ctl
    b.ctl[A_MODE] = MODE_HOLD
    src = ctrl.b
    F = np.array([3.0, -2.0, 5.0, 0.1, 0.2, -0.05])
    b.ref[:] = src.ref
    for _ in range(400):
        b.q[:], b.qd[:] = src.q, 0.0
        b.p[:], b.R[:], b.J[:], b.grav[:] = src.p, src.R, src.J, 0.0
        b.tau_ext[:] = src.J.T @ F  # a wrench F at the TCP, as joint torques
        avatar_control_step(b.q, b.qd, b.tau_ext, b.p, b.R, b.J, b.grav, gains.packed, gains.q0, gains.null_stiffness,
                            gains.null_damping, gains.torque_limits, np.eye(3), b.ctl, b.mapping, b.handle, b.target,
                            b.cmd, b.ref, b.ee, b.wext_raw, b.wext, b.tare, b.tau, b.counters, b.L)
    # first-order filter after 400 ticks: (1 - a)^400 < 1e-20 of the step remains
    assert b.ctl[A_FILTER] > 0.1
    np.testing.assert_allclose(b.wext, F, atol=1e-9)


def test_avatar_handshake_tracks_the_target_at_bounded_speed(avatar):
    ctrl, plant, gains = avatar
    b = ctrl.b
    b.ctl[A_MODE] = MODE_HANDSHAKE
    b.target[:] = b.ref
    b.target[2] += 0.01
    start = b.ref.copy()
    for _ in range(10):
        ctrl.tick()
    moved = b.ref[2] - start[2]
    np.testing.assert_allclose(moved, 10 * gains.config.max_linear_speed * plant.control_dt, rtol=1e-9)


def _robot_in_handle(p, R, p_h0, R_h0, p_r0, R_r0, R_WH, s_ws):
    """The mapping inverse of haptic.py's docstring, in numpy."""
    p_v = p_h0 + R_WH.T @ (p - p_r0) / s_ws
    R_v = R_WH.T @ (R @ R_r0.T) @ R_WH @ R_h0
    return p_v, R_v


def test_haptic_render_matches_the_python_renderer():
    dc = DeviceConfig.from_config()
    hg = HapticGains.from_config(HapticConfig.from_config())
    backend = VirtualHapticBackend(dc, 0.001)
    rng = np.random.default_rng(7)
    R_WH = G.rpy_to_matrix(rng.uniform(-0.2, 0.2, 3))
    c = HapticController(backend, hg, R_WH)
    ctl = c.ctl
    ctl[H_MODE] = MODE_ENGAGED
    ctl[H_FB_VALID] = 1.0
    ctl[H_SG], ctl[H_SWS], ctl[H_SHAP], ctl[H_GINS] = 1.0, 1.5, 0.5, 1.0
    # anchor at a robot pose, then move the handle and the robot apart
    T_r0 = G.transform(G.rpy_to_matrix([np.pi, 0.0, 0.1]), [0.4, 0.3, 0.2])
    c.fb[:3], c.fb[3:7] = T_r0[:3, 3], G.matrix_to_quat(T_r0[:3, :3])
    ctl[H_ANCHOR] = 1.0
    c.tick()
    ref = HapticRenderer(hg)
    ref.prev_total[:] = c.hap[R_TOTAL]
    ref.prev_feedback[:] = c.hap[1]
    p_h0, q_h0 = c.mapping[0:3].copy(), c.mapping[3:7].copy()
    T = G.transform(G.rpy_to_matrix([np.pi, 0.05, 0.12]), [0.41, 0.295, 0.19])
    c.fb[:3], c.fb[3:7] = T[:3, 3], G.matrix_to_quat(T[:3, :3])
    c.fb[7:13] = [2.0, -1.0, 4.0, 0.02, -0.01, 0.0]
    tgt = G.transform(G.rpy_to_matrix([np.pi, 0.0, 0.0]), [0.45, 0.32, 0.15])
    ctl[H_TP:H_TP + 3], ctl[H_TQ:H_TQ + 4] = tgt[:3, 3], G.matrix_to_quat(tgt[:3, :3])
    ctl[H_TARGET_VALID] = 1.0
    h = backend.state.copy()  # the handle state the next tick reads
    c.tick()
    R_h0, R_r0 = G.quat_to_matrix(q_h0), T_r0[:3, :3]
    robot_h = _robot_in_handle(T[:3, 3], T[:3, :3], p_h0, R_h0, T_r0[:3, 3], R_r0, R_WH, 1.5)
    target_h = _robot_in_handle(tgt[:3, 3], tgt[:3, :3], p_h0, R_h0, T_r0[:3, 3], R_r0, R_WH, 1.5)
    out = ref.render((h[D_P:D_P + 3], h[D_Q:D_Q + 4]), np.concatenate([h[D_V:D_V + 3], h[D_W:D_W + 3]]), robot_h,
                     c.fb[7:13], R_WH, T[:3, 2], target_h, 1.0, 0.5, 1.0, 0.001)
    # same component functions, mapping computed independently: agreement to round-off
    np.testing.assert_allclose(c.hap[R_TOTAL], out["total"], atol=1e-9)
    assert np.linalg.norm(out["coupling"][:3]) > 0.1  # the pieces were not all zero


def test_haptic_renders_nothing_without_fresh_feedback():
    hg = HapticGains.from_config(HapticConfig.from_config())
    backend = VirtualHapticBackend(DeviceConfig.from_config(), 0.001)
    c = HapticController(backend, hg, np.eye(3))
    c.ctl[H_MODE] = MODE_ENGAGED
    c.ctl[H_FB_VALID] = 1.0
    c.fb[:3] = [0.05, 0.0, 0.0]  # robot 5 cm away from the anchor-free mapping: a large coupling pull
    c.tick()
    assert np.linalg.norm(c.hap[R_TOTAL][:3]) > 0.0
    c.ctl[H_FB_VALID] = 0.0  # stale feedback: the total ramps to zero at rate_force
    cfg = hg.config
    n = int(np.ceil(cfg.max_force / cfg.rate_force / 0.001)) + 1
    for _ in range(n):
        c.tick()
    np.testing.assert_array_equal(c.hap[R_TOTAL], np.zeros(6))


def test_avatar_command_stays_in_the_safe_workspace_box(avatar):
    """A handle pushed far out (10 m at s_ws = 1.5) commands the box's face, not the point: the
    box is the mount's workspace (configs/robot.toml) grown by workspace_margin sideways and up."""
    from teleonudge.models.robot import RobotConfig

    ctrl, plant, gains = avatar
    mount = RobotConfig.default().active_mount
    m = gains.config.workspace_margin
    np.testing.assert_allclose(gains.workspace_lower, np.subtract(mount.workspace_min, [m, m, 0.0]), atol=0)
    np.testing.assert_allclose(gains.workspace_upper, np.add(mount.workspace_max, m), atol=0)
    b = ctrl.b
    b.ctl[A_SWS] = 1.5
    b.ctl[A_MODE] = MODE_ENGAGED
    b.ctl[A_HAVE_SP] = 1.0
    b.ctl[A_ANCHOR] = 1.0
    b.handle[:3] = 0.0
    b.handle[3:] = [1.0, 0.0, 0.0, 0.0]
    ctrl.tick()
    for far, face in (([10.0, 0.0, 0.0], (0, gains.workspace_upper[0])), ([0.0, -10.0, 0.0], (1, gains.workspace_lower[1])),
                      ([0.0, 0.0, -10.0], (2, gains.workspace_lower[2]))):
        b.handle[:3] = far
        ctrl.tick()
        axis, bound = face
        assert b.cmd[axis] == bound  # exactly on the face
        assert np.all(b.cmd[:3] >= gains.workspace_lower) and np.all(b.cmd[:3] <= gains.workspace_upper)
    b.handle[:3] = 0.0
    b.ctl[A_MODE] = MODE_HOLD
    ctrl.tick()
