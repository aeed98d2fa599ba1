"""The hardware backends (the ``hardware`` extra): imported only when installed, a clear error
naming the extra otherwise; with fake drivers that record every call, their control paths run
the same compiled steps as the simulated devices and give the same commands."""

from __future__ import annotations

import ctypes
import subprocess
import sys
import types

import numpy as np
import pytest

from teleonudge.models import geometry as G
from teleonudge.models.config import ParameterError
from teleonudge.plant import live_avatar, live_haptic
from teleonudge.plant.arm_control import ImpedanceConfig, ImpedanceGains
from teleonudge.plant.device import D_P, D_Q, D_STATE, D_V, D_W, DeviceConfig, device_step
from teleonudge.plant.haptic import HapticConfig, HapticGains
from teleonudge.plant.hardware_franka import FrankaAvatarBackend, HardwareError, HardwareUnavailable
from teleonudge.plant.hardware_sigma import SigmaHapticBackend, centering_wrench
from teleonudge.plant.live import LiveConfig
from teleonudge.plant.teleop import MODE_ENGAGED, MODE_HOLD, R_TOTAL


def test_importing_the_backends_does_not_import_the_drivers():
    code = ("import sys, teleonudge.plant.hardware_franka, teleonudge.plant.hardware_sigma, teleonudge.plant.live_cli; "
            "print(sorted(m for m in ('pylibfranka', 'forcedimension_core') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_missing_drivers_name_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pylibfranka", None)  # as if not installed
    with pytest.raises(HardwareUnavailable, match=r"teleonudge\[hardware\]"):
        FrankaAvatarBackend.connect("172.16.0.2")
    monkeypatch.setitem(sys.modules, "forcedimension_core", None)
    monkeypatch.setitem(sys.modules, "forcedimension_core.dhd", None)
    with pytest.raises(HardwareUnavailable, match=r"pip install 'teleonudge\[hardware\]'"):
        SigmaHapticBackend.connect(0.001)


def test_config_refuses_a_franka_without_host_and_lab_example_loads(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[avatar]\nbackend = "franka"\n')
    with pytest.raises(ParameterError, match="franka_host"):
        LiveConfig.load(p)
    p.write_text('[avatar]\nbackend = "kuka"\n')
    with pytest.raises(ParameterError, match="avatar.backend"):
        LiveConfig.load(p)
    from teleonudge.models.config import packaged_config_path

    lab = LiveConfig.load(packaged_config_path("plant/lab"))
    assert lab.avatar.backend == "franka" and lab.haptic.backend == "sigma7" and lab.central.recommender == "bandit"


# --------------------------------------------------------------------------------------------
# a fake pylibfranka: a MuJoCo arm behind libfranka's API (base frame, column-major, gravity
# compensated by the "robot"), recording every call
# --------------------------------------------------------------------------------------------


class FakeFranka:
    def __init__(self, plant, T_WB):
        self.plant, self.T_WB = plant, T_WB
        self.calls: list[str] = []
        fake = self

        class RealtimeConfig:
            kEnforce, kIgnore = "enforce", "ignore"

        class Torques:
            def __init__(self, tau):
                fake.calls.append("Torques")
                self.tau_J = list(tau)
                self.motion_finished = False

        class Control:
            def readOnce(self):
                fake.calls.append("readOnce")
                fake.plant.step1()
                return fake.state(), 0.001

            def writeOnce(self, t):
                fake.calls.append("writeOnce")
                if not t.motion_finished:
                    # the robot adds its own gravity compensation to the commanded torque
                    fake.plant.scene.set_arm_torque(np.asarray(t.tau_J) + fake.gravity())
                    fake.plant.step2()

        class Model:
            def zero_jacobian(self, state):
                fake.calls.append("zero_jacobian")
                return list(fake.J_O.reshape(-1, order="F"))

        class Robot:
            def __init__(self, host, rt):
                fake.calls.append(f"Robot({host},{rt})")

            def set_collision_behavior(self, *a):
                fake.calls.append("set_collision_behavior")

            def load_model(self):
                fake.calls.append("load_model")
                return Model()

            def read_once(self):
                fake.calls.append("read_once")
                return fake.state()

            def start_torque_control(self):
                fake.calls.append("start_torque_control")
                return Control()

            def stop(self):
                fake.calls.append("stop")

        self.module = types.SimpleNamespace(RealtimeConfig=RealtimeConfig, Torques=Torques, Robot=Robot,
                                            Gripper=lambda host: None)

    def gravity(self):
        from teleonudge.plant.live_avatar import ArmBuffers, mujoco_arm_state

        b = ArmBuffers()
        v = self.plant.loop_views()
        mujoco_arm_state(v.qpos, v.qvel, v.qfrc_constraint, v.site_xpos, v.site_xmat, v.xanchor, v.xaxis, v.subtree_com,
                         v.subtree_mass, v.gravity, v.qadr, v.vadr, v.jnt_ids, v.body_ids, v.site, b.q, b.qd, b.tau_ext,
                         b.p, b.R, b.J, b.grav)
        self._J_W = b.J.copy()
        return b.grav.copy()

    def state(self):
        p = self.plant
        self.gravity()
        R_BW = self.T_WB[:3, :3].T
        self.J_O = np.vstack([R_BW @ self._J_W[:3], R_BW @ self._J_W[3:]])
        T_BE = G.transform_inverse(self.T_WB) @ p.ee_pose()
        return types.SimpleNamespace(q=p.arm_joint_positions().tolist(), dq=p.arm_joint_velocities().tolist(),
                                     tau_ext_hat_filtered=p.external_joint_torques().tolist(),
                                     O_T_EE=list(T_BE.reshape(-1, order="F")))


def _plant():
    from teleonudge.plant.live_avatar import _insertion_task_and_plant

    return _insertion_task_and_plant(True, 0)


def test_franka_backend_runs_the_avatar_step_of_the_mujoco_avatar(monkeypatch):
    from teleonudge.models.robot import RobotConfig

    gains = ImpedanceGains.from_config(ImpedanceConfig.from_config())
    T_WB = RobotConfig.default().active_mount.T_WB
    assert not np.allclose(T_WB, np.eye(4))  # the frame change is exercised
    task, plant_a = _plant()
    _, plant_b = _plant()
    calls = {"n": 0}
    real = live_avatar.avatar_control_step

    def recording(*args):
        calls["n"] += 1
        return real(*args)

    monkeypatch.setattr(live_avatar, "avatar_control_step", recording)
    mj = live_avatar.MujocoAvatarBackend(plant_a, task.active_peg)
    mj.start()
    a = live_avatar.AvatarController(mj, gains, np.eye(3), 30.0, np.zeros(3))
    fake = FakeFranka(plant_b, T_WB)
    plant_b.forward()
    fr = FrankaAvatarBackend.connect("172.16.0.2", module=fake.module, gripper=False)
    fr.start()
    b_ctrl = live_avatar.AvatarController(fr, gains, np.eye(3), 30.0, np.zeros(3))
    np.testing.assert_allclose(b_ctrl.b.ref, a.b.ref, atol=1e-12)  # the same start pose through the frames
    for c in (a, b_ctrl):
        c.b.ctl[live_avatar.A_MODE] = live_avatar.MODE_HANDSHAKE if hasattr(live_avatar, "MODE_HANDSHAKE") else 1
        c.b.target[:] = c.b.ref
        c.b.target[2] -= 0.01  # move 1 cm down: a real command, not a hold
    n = 300
    for k in range(n):
        a.tick()
        b_ctrl.tick()
        # Franka's command excludes g(q) (the robot adds it): the applied torques agree
        np.testing.assert_allclose(b_ctrl.b.tau + fake.gravity(), plant_a.arm_joint_torques(), atol=1e-6)
    assert calls["n"] == 2 * n  # both control paths call the same compiled step, once per tick
    np.testing.assert_allclose(plant_b.ee_pose(), plant_a.ee_pose(), atol=1e-9)
    assert plant_a.ee_pose()[2, 3] < a.b.target[2] + 0.01 - 0.005  # it moved
    expected = ["Robot(172.16.0.2,enforce)", "set_collision_behavior", "load_model", "read_once", "start_torque_control"]
    assert fake.calls[:5] == expected
    assert fake.calls.count("readOnce") == n and fake.calls.count("writeOnce") == n
    fr.close()
    assert fake.calls[-1] == "stop"


class FakeDhd:
    """forcedimension_core.dhd's calls on a simulated handle (device_step, no operator)."""

    def __init__(self, config: DeviceConfig, dt: float, fail: str | None = None):
        self.state = np.zeros(D_STATE)
        self.state[D_Q] = 1.0
        self.params, self.dt = config.packed(), dt
        self.grip = np.array([1.0, 0.0, 0.0, 0.0])
        self.calls: list[str] = []
        self.forces: list[np.ndarray] = []
        self.fail = fail

    def _rc(self, name):
        self.calls.append(name)
        return -1 if name == self.fail else 0

    def open(self):
        self.calls.append("open")
        return 0

    def enableForce(self, on, ID=-1):
        return self._rc("enableForce")

    def getPosition(self, out, ID=-1):
        out[:] = self.state[D_P:D_P + 3]
        return self._rc("getPosition")

    def getLinearVelocity(self, out, ID=-1):
        out[:] = self.state[D_V:D_V + 3]
        return self._rc("getLinearVelocity")

    def getOrientationFrame(self, out, ID=-1):
        R = G.quat_to_matrix(self.state[D_Q:D_Q + 4])
        for i in range(3):
            out[i][:] = R[i].tolist()
        return self._rc("getOrientationFrame")

    def getAngularVelocityRad(self, out, ID=-1):
        out[:] = self.state[D_W:D_W + 3]
        return self._rc("getAngularVelocityRad")

    def getGripperGap(self, out, ID=-1):
        out.value = 0.03
        return self._rc("getGripperGap")

    def setForceAndTorqueAndGripperForce(self, f, t, fg, ID=-1):
        w = np.array(list(f) + list(t), dtype=float)
        self.forces.append(w)
        wall = np.zeros(6)
        device_step(self.state, w, np.zeros(6), self.params, 0, self.grip, self.dt, wall)
        return self._rc("setForceAndTorqueAndGripperForce")

    def errorGetLastStr(self):
        return "fake: device unplugged"

    def close(self, ID=-1):
        self.calls.append("close")
        return 0


def test_sigma_backend_runs_the_render_step_of_the_virtual_device(monkeypatch):
    dc = DeviceConfig.from_config()
    hg = HapticGains.from_config(HapticConfig.from_config())
    calls = {"n": 0}
    real = live_haptic.haptic_render_step

    def recording(*args):
        calls["n"] += 1
        return real(*args)

    monkeypatch.setattr(live_haptic, "haptic_render_step", recording)
    virt = live_haptic.VirtualHapticBackend(dc, 0.001)
    dhd = FakeDhd(dc, 0.001)
    sig = SigmaHapticBackend.connect(0.001, dhd=dhd)
    ctrls = [live_haptic.HapticController(b, hg, np.eye(3)) for b in (virt, sig)]
    for c in ctrls:
        c.ctl[live_haptic.H_MODE] = MODE_ENGAGED
        c.ctl[live_haptic.H_FB_VALID] = 1.0
        c.ctl[live_haptic.H_SWS] = 1.0
        c.fb[:3] = [0.0, 0.0, 0.0]
        c.fb[3] = 1.0
    n = 200
    for k in range(n):
        for c in ctrls:
            c.fb[:3] = [0.01 * np.sin(0.01 * k), 0.0, 0.005]  # the robot moves; the handle is pulled along
            c.tick()
        np.testing.assert_allclose(ctrls[1].hap[R_TOTAL], ctrls[0].hap[R_TOTAL], atol=1e-9)
    assert calls["n"] == 2 * n
    np.testing.assert_allclose(dhd.forces[-1], ctrls[1].hap[R_TOTAL], atol=1e-12)  # what was rendered went to the device
    np.testing.assert_allclose(dhd.state[D_P:D_P + 3], virt.state[D_P:D_P + 3], atol=1e-9)
    assert np.linalg.norm(virt.state[D_P:D_P + 3]) > 1e-3
    assert dhd.calls[:2] == ["open", "enableForce"]
    assert sig.gripper() == 0.0  # fully open gap
    sig.close()
    assert dhd.calls[-1] == "close" and np.allclose(dhd.forces[-1], 0.0)


def test_sigma_errors_are_reported_and_centering_is_the_handshake_law():
    dc = DeviceConfig.from_config()
    sig = SigmaHapticBackend(FakeDhd(dc, 0.001, fail="getPosition"), 0, 0.001, dc)
    with pytest.raises(HardwareError, match="getPosition failed: fake: device unplugged"):
        sig.read(np.zeros(D_STATE))
    s = np.zeros(D_STATE)
    s[D_Q] = 1.0
    s[D_P:D_P + 3] = [0.01, -0.02, 0.0]
    s[D_V:D_V + 3] = [0.1, 0.0, 0.0]
    w = centering_wrench(s, dc)
    np.testing.assert_allclose(w[:3], -dc.centering_stiffness * s[D_P:D_P + 3] - dc.centering_damping * s[D_V:D_V + 3])
    np.testing.assert_allclose(w[3:], 0.0, atol=1e-15)
    assert ctypes is not None and MODE_HOLD == 0
