"""The Panda in MuJoCo, Pinocchio and Drake: the same kinematics and dynamics to 1e-8.

The three engines are independent implementations (MuJoCo's own CRB/RNE on a model we build
with MjSpec from our URDF reader; Pinocchio's and Drake's own URDF parsers and algorithms),
so agreement at round-off level is a check of the MjSpec construction, the mounting transform
and the interface conventions (world-aligned Jacobian, linear rows first; Drake's (w, v)
reordered).
"""

from __future__ import annotations

import itertools

import mujoco
import numpy as np
import pytest

from teleonudge.models import geometry as G
from teleonudge.models import robot as R
from teleonudge.models.config import ConfigError, ParameterError

# The bar: <= 1e-8 relative. Observed values are ~1e-15 (double round-off), so the
# bar leaves seven orders of magnitude for platform differences.
REL_TOL = 1e-8
FIELDS = ("ee_pose", "jacobian", "mass_matrix", "gravity", "coriolis")


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-12))


def _configurations(n: int = 20, seed: int = 20) -> list[np.ndarray]:
    lim = R.PandaLimits.from_urdf()
    rng = np.random.default_rng(seed)
    qs = [rng.uniform(lim.lower, lim.upper) for _ in range(n)]
    return [np.array(R.RobotConfig.default().active_mount.nominal_posture)] + qs


@pytest.fixture(scope="module")
def engines_zero_armature() -> dict[str, R.ArmModel]:
    cfg = R.RobotConfig.default()
    return {e: R.make_arm(e, cfg, armature=np.zeros(7), **({"damping": np.zeros(7)} if e == "mujoco" else {})) for e in ("pinocchio", "mujoco", "drake")}


def _compare(engines: dict[str, R.ArmModel], qs: list[np.ndarray], seed: int) -> float:
    rng = np.random.default_rng(seed)
    worst = 0.0
    for q in qs:
        qd = rng.uniform(-2.0, 2.0, 7)
        finger = float(rng.uniform(0.0, 0.04))
        terms = {e: a.terms(q, qd, finger=finger) for e, a in engines.items()}
        ref = terms["pinocchio"]
        for e in ("mujoco", "drake"):
            for f in FIELDS:
                r = _rel(getattr(terms[e], f), getattr(ref, f))
                worst = max(worst, r)
                assert r <= REL_TOL, f"{e} vs pinocchio: {f} differs by {r:.2e} (relative) at q={q.tolist()}"
    return worst


def test_three_engines_agree_at_random_and_nominal_configurations(engines_zero_armature) -> None:
    qs = _configurations(20)
    worst = _compare(engines_zero_armature, qs, seed=1)
    print(f"\nworst relative difference over {len(qs)} configurations (armature 0): {worst:.2e}")


def test_engines_agree_with_the_simulated_armature_too() -> None:
    """With the configured rotor inertia all three engines carry it (MuJoCo armature, pinocchio
    model.armature, Drake rotor inertia) and still agree."""
    cfg = R.RobotConfig.default()
    engines = {e: R.make_arm(e, cfg) for e in ("pinocchio", "mujoco", "drake")}
    _compare(engines, _configurations(5, seed=3), seed=4)
    q = np.array(cfg.active_mount.nominal_posture)
    M_arm = engines["mujoco"].terms(q).mass_matrix
    M0 = R.make_arm("mujoco", cfg, armature=np.zeros(7)).terms(q).mass_matrix
    np.testing.assert_allclose(M_arm - M0, np.diag(cfg.mujoco.armature), atol=1e-12)


def test_table_mount_variant_agrees_and_differs_from_the_wall_mount() -> None:
    cfg = R.RobotConfig.default("table")
    engines = {e: R.make_arm(e, cfg, armature=np.zeros(7)) for e in ("pinocchio", "mujoco", "drake")}
    _compare(engines, _configurations(3, seed=5), seed=6)
    q = np.array(cfg.active_mount.nominal_posture)
    wall = R.make_arm("pinocchio", R.RobotConfig.default("wall"), armature=np.zeros(7))
    # gravity acts along a different base axis on the wall: the torques must differ
    assert np.linalg.norm(wall.gravity(q) - engines["pinocchio"].gravity(q)) > 1.0
    # the table-mounted "ready" posture puts the TCP 0.4865 m above the base pointing down
    # (Franka's published ready pose: flange at z = 0.5896 - 0.1034 TCP offset)
    T = engines["pinocchio"].ee_pose(q)
    T_B = G.compose(G.transform_inverse(cfg.active_mount.T_WB), T)
    np.testing.assert_allclose(T_B[:3, 2], [0, 0, -1], atol=1e-5)
    assert T_B[2, 3] == pytest.approx(0.4865, abs=2e-3)


def test_jacobian_matches_finite_differences_of_the_pose(engines_zero_armature) -> None:
    """An independent check of the convention: J qd = (v, w) world-aligned, linear first."""
    arm = engines_zero_armature["mujoco"]
    q = _configurations(1, seed=7)[1]
    J = arm.jacobian(q)
    h = 1e-6
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = h
        Tp, Tm = arm.ee_pose(q + dq), arm.ee_pose(q - dq)
        v = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        w = G.log_so3(Tp[:3, :3] @ Tm[:3, :3].T) / (2 * h)
        np.testing.assert_allclose(np.r_[v, w], J[:, i], atol=1e-7)  # O(h^2) central difference


def test_gravity_is_the_gradient_of_potential_energy(engines_zero_armature) -> None:
    """g(q) = dV/dq with V = -sum m_i g . c_i; checked by finite differences of MuJoCo's COMs."""
    arm = engines_zero_armature["mujoco"]
    m, d = arm.model, arm.data
    q = _configurations(2, seed=8)[2]

    def potential(qq: np.ndarray) -> float:
        d.qpos[:7] = qq
        d.qpos[7:9] = arm.default_finger
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        return float(-m.body_subtreemass[0] * (m.opt.gravity @ d.subtree_com[0]))

    h = 1e-6
    num = np.array([(potential(q + h * e) - potential(q - h * e)) / (2 * h) for e in np.eye(7)])
    np.testing.assert_allclose(num, arm.gravity(q), atol=1e-6)


def test_results_are_fresh_arrays_that_survive_the_next_call(engines_zero_armature) -> None:
    for arm in engines_zero_armature.values():
        first = arm.terms(np.zeros(7))
        kept = [np.array(x, copy=True) for x in first]
        arm.terms(np.full(7, 0.3), np.ones(7))
        for a, b in zip(kept, first):
            assert np.array_equal(a, b), arm.engine


def test_end_effector_frame_has_the_same_name_in_all_three(engines_zero_armature) -> None:
    e = engines_zero_armature
    assert e["pinocchio"].model.existFrame(R.EE_FRAME)
    assert e["drake"].plant.HasFrameNamed(R.EE_FRAME)
    assert e["mujoco"].model.site(R.EE_FRAME).name == R.EE_FRAME
    for arm in e.values():
        assert arm.ee_frame == R.EE_FRAME


def test_mujoco_platform_has_limits_actuators_head_and_cameras() -> None:
    cfg = R.RobotConfig.default()
    model = R.build_platform_spec(cfg).compile()
    lim = R.PandaLimits.from_urdf()
    for i, name in enumerate(R.ARM_JOINTS):
        j = model.joint(name)
        np.testing.assert_allclose(j.range, [lim.lower[i], lim.upper[i]])
        assert j.limited[0] == 1
        a = model.actuator(f"{name}_motor")
        np.testing.assert_allclose(a.ctrlrange, [-cfg.torque_limits[i], cfg.torque_limits[i]])
        np.testing.assert_allclose(a.forcerange, [-cfg.torque_limits[i], cfg.torque_limits[i]])
    np.testing.assert_allclose(cfg.torque_limits, [87, 87, 87, 87, 12, 12, 12])
    np.testing.assert_allclose(lim.effort, cfg.torque_limits)
    np.testing.assert_allclose(model.numeric("panda_velocity_limits").data, lim.velocity)
    g = model.actuator(R.GRIPPER_ACTUATOR)
    np.testing.assert_allclose(g.forcerange, [-cfg.gripper.force_limit, cfg.gripper.force_limit])
    # head: two joints, camera and microphone on the tilt link
    tilt = model.body("head_tilt_link").id
    assert model.cam_bodyid[model.camera(R.HEAD_CAMERA).id] == tilt
    assert model.site_bodyid[model.site(R.HEAD_MICROPHONE).id] == tilt
    for name in R.HEAD_JOINTS:
        assert model.joint(name).limited[0] == 1
    # perception camera at the configured T_WC (MuJoCo camera = OpenCV frame turned about x)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    cam = model.camera(R.PERCEPTION_CAMERA).id
    T_WC = cfg.perception_camera.T_WC
    np.testing.assert_allclose(data.cam_xpos[cam], T_WC[:3, 3], atol=1e-12)
    R_cv = data.cam_xmat[cam].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
    np.testing.assert_allclose(R_cv, T_WC[:3, :3], atol=1e-12)
    # the robot base frame {B} sits at T_WB
    b = model.body("panda_link0").id
    np.testing.assert_allclose(data.xpos[b], cfg.active_mount.T_WB[:3, 3], atol=1e-12)
    np.testing.assert_allclose(data.xmat[b].reshape(3, 3), cfg.active_mount.T_WB[:3, :3], atol=1e-12)


def test_platform_scene_arm_dynamics_equal_the_bare_arm() -> None:
    """Table, wall and head do not change the arm's M and bias in the full platform model."""
    cfg = R.RobotConfig.default()
    model = R.build_platform_spec(cfg).compile()
    data = mujoco.MjData(model)
    arm = R.make_arm("mujoco", cfg)
    q = _configurations(1, seed=9)[1]
    idx = [model.jnt_dofadr[model.joint(n).id] for n in R.ARM_JOINTS]
    data.qpos[[model.jnt_qposadr[model.joint(n).id] for n in R.ARM_JOINTS]] = q
    for n in R.FINGER_JOINTS:
        data.qpos[model.jnt_qposadr[model.joint(n).id]] = arm.default_finger
    mujoco.mj_forward(model, data)
    M = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, M)
    t = arm.terms(q)
    np.testing.assert_allclose(M[np.ix_(idx, idx)], t.mass_matrix, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(data.qfrc_bias[idx], t.gravity, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("mount", ["wall", "table"])
def test_workspace_box_is_reachable_pointing_down(mount: str) -> None:
    """Every corner, edge midpoint and the centre of the configured workspace box is reached by
    the TCP pointing straight down (what task validation relies on)."""
    cfg = R.RobotConfig.default(mount)
    arm = R.make_arm("pinocchio", cfg)
    m = cfg.active_mount
    q0 = np.array(m.nominal_posture)
    lo, hi = np.array(m.workspace_min), np.array(m.workspace_max)
    for frac in itertools.product((0.0, 0.5, 1.0), repeat=3):
        p = lo + np.array(frac) * (hi - lo)
        r = R.solve_top_down_ik(arm, p, q0, q_posture=q0, max_iterations=500)
        assert r.converged, f"{mount}: {p} not reached ({r.position_error:.2e} m, {r.rotation_error:.2e} rad)"
        assert np.all(r.q >= arm.limits.lower) and np.all(r.q <= arm.limits.upper)


def test_nominal_posture_puts_the_hand_above_the_workspace_pointing_down() -> None:
    cfg = R.RobotConfig.default()
    arm = R.make_arm("pinocchio", cfg)
    T = arm.ee_pose(np.array(cfg.active_mount.nominal_posture))
    assert cfg.active_mount.in_workspace(T[:3, 3])
    assert T[2, 2] < -0.99  # TCP z axis points down


def test_bad_inputs_are_refused_with_the_field_named() -> None:
    arm = R.make_arm("pinocchio")
    with pytest.raises(ParameterError, match="q must have 7"):
        arm.terms(np.zeros(6))
    with pytest.raises(ParameterError, match="finger"):
        arm.terms(np.zeros(7), finger=0.1)
    with pytest.raises(ParameterError, match="engine"):
        R.make_arm("bullet")
    with pytest.raises(ParameterError, match="mount"):
        R.RobotConfig.load("robot", mount="ceiling")
    with pytest.raises(ConfigError, match="unknown key"):
        from teleonudge.models.config import build

        build(R.GripperConfig, {"force_limt": 10.0}, "robot [gripper]")
    with pytest.raises(ParameterError, match="nominal_posture\\[3\\]"):
        R.MountConfig(
            base_xyz=(0, 0, 0), base_rpy=(0, 0, 0), nominal_posture=(0, 0, 0, 0.5, 0, 1, 0),
            workspace_min=(0, 0, 0), workspace_max=(1, 1, 1),
        )
