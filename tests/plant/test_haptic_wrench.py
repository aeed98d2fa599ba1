"""Haptic rendering (thesis 3.2.3): each component against its formula, the limited sum, the
mapping, the virtual device (eq. 4.3), and guidance reducing the follower's effort."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from teleonudge.models import geometry as G
from teleonudge.models.config import ParameterError
from teleonudge.models.vocabulary import AssistParams
from teleonudge.plant.device import DeviceConfig, VirtualHapticDevice
from teleonudge.plant.haptic import (
    HapticConfig,
    HapticGains,
    HapticRenderer,
    contact_feedback_wrench,
    coupling_wrench,
    guidance_wrench,
    insertion_nudge_wrench,
    limit_wrench,
    map_to_handle,
    map_to_robot,
)

CFG = HapticConfig()
GAINS = HapticGains.from_config(CFG)
RNG = np.random.default_rng(7)


def _rot(rng, scale=0.5):
    return G.exp_so3(rng.normal(0, scale, 3))


def test_coupling_matches_formula():
    for _ in range(20):
        p_h, p_v = RNG.normal(0, 0.05, 3), RNG.normal(0, 0.05, 3)
        R_h, R_v = _rot(RNG), _rot(RNG)
        v, w = RNG.normal(0, 0.2, 3), RNG.normal(0, 1, 3)
        s_hap = RNG.uniform(0, 2)
        out = np.zeros(6)
        coupling_wrench(p_h, R_h, v, w, p_v, R_v, s_hap, GAINS.packed, out)
        d_c = 2 * CFG.coupling_damping_ratio * np.sqrt(CFG.coupling_stiffness * CFG.handle_mass)
        d_cr = 2 * CFG.coupling_angular_damping_ratio * np.sqrt(CFG.coupling_angular_stiffness * CFG.handle_inertia)
        F = -CFG.coupling_stiffness * (p_h - p_v) - (d_c + s_hap * CFG.resistance_damping) * v
        tau = CFG.coupling_angular_stiffness * G.log_so3(R_v @ R_h.T) - (d_cr + s_hap * CFG.resistance_angular_damping) * w
        assert np.allclose(out, np.concatenate([F, tau]), atol=1e-12)


def test_contact_feedback_rotated_bounded_and_rate_limited():
    R_WH = _rot(RNG, 1.0)
    ext = np.array([3.0, -2.0, 1.0, 0.05, 0.02, -0.01])
    prev = np.zeros(6)
    out = np.zeros(6)
    big_dt = 1.0  # rate limit inactive
    contact_feedback_wrench(ext, R_WH, prev, big_dt, GAINS.packed, out)
    assert np.allclose(out[:3], CFG.feedback_gain * R_WH.T @ ext[:3])
    assert np.allclose(out[3:], CFG.feedback_torque_gain * R_WH.T @ ext[3:])
    # bounded in norm
    contact_feedback_wrench(ext * 100, R_WH, prev, big_dt, GAINS.packed, out)
    assert np.isclose(np.linalg.norm(out[:3]), CFG.feedback_max_force)
    assert np.isclose(np.linalg.norm(out[3:]), CFG.feedback_max_torque)
    assert np.allclose(out[:3] / np.linalg.norm(out[:3]), R_WH.T @ ext[:3] / np.linalg.norm(ext[:3]))
    # rate limited per component against the previous feedback
    dt = 0.001
    contact_feedback_wrench(ext * 100, R_WH, prev, dt, GAINS.packed, out)
    assert np.all(np.abs(out[:3]) <= CFG.feedback_rate_force * dt + 1e-12)
    assert np.all(np.abs(out[3:]) <= CFG.feedback_rate_torque * dt + 1e-12)


def test_guidance_matches_the_gradient_of_its_potential():
    """F = -grad V with V = s_g k e_sat^2 (sqrt(1 + |e|^2/e_sat^2) - 1), checked by central
    differences of V (1e-6 relative), and its saturation at s_g k e_sat far away."""
    s_g = 1.3
    k, es = CFG.guidance_stiffness, CFG.guidance_saturation

    def V(p_h, p_t):
        e = p_t - p_h
        return s_g * k * es**2 * (np.sqrt(1 + e @ e / es**2) - 1)

    for _ in range(10):
        p_h, p_t = RNG.normal(0, 0.05, 3), RNG.normal(0, 0.05, 3)
        R_h, R_t = _rot(RNG, 0.2), _rot(RNG, 0.2)
        out = np.zeros(6)
        guidance_wrench(p_h, R_h, p_t, R_t, s_g, GAINS.packed, out)
        h = 1e-7
        grad = np.array([(V(p_h + h * e, p_t) - V(p_h - h * e, p_t)) / (2 * h) for e in np.eye(3)])
        assert np.allclose(out[:3], -grad, rtol=1e-6, atol=1e-9)
        w = G.log_so3(R_t @ R_h.T)
        kr, ts = CFG.guidance_angular_stiffness, CFG.guidance_angular_saturation
        assert np.allclose(out[3:], s_g * kr * w / np.sqrt(1 + w @ w / ts**2), atol=1e-12)
    out = np.zeros(6)
    guidance_wrench(np.zeros(3), np.eye(3), np.array([100.0, 0, 0]), np.eye(3), s_g, GAINS.packed, out)
    assert np.isclose(out[0], s_g * k * es, rtol=1e-6)  # saturates: the operator can override it
    guidance_wrench(np.zeros(3), np.eye(3), np.array([0.01, 0, 0]), np.eye(3), 0.0, GAINS.packed, out)
    assert np.all(out == 0.0)


def test_insertion_nudge_depends_on_the_contact_wrench_only():
    R_WH = np.eye(3)
    axis = np.array([0.0, 0.0, -1.0])
    ext = np.array([2.0, -1.0, 8.0, 0.08, -0.02, 0.3])  # lateral force, moment mostly about x, axial moment
    out = np.zeros(6)
    insertion_nudge_wrench(ext, R_WH, axis, 0.7, GAINS.packed, out)
    assert np.allclose(out[:3], 0.7 * CFG.insertion_force_gain * np.array([2.0, -1.0, 0.0]))
    # dominant moment components perpendicular to the axis: |mx| = 0.08 >= 0.5 * 0.08, |my| = 0.02 < 0.04
    assert np.allclose(out[3:], 0.7 * CFG.insertion_torque_gain * np.array([0.08, 0.0, 0.0]))
    insertion_nudge_wrench(ext * 0.01, R_WH, axis, 0.7, GAINS.packed, out)  # below the contact threshold
    assert np.all(out == 0.0)
    insertion_nudge_wrench(ext, R_WH, axis, 0.0, GAINS.packed, out)  # helper off
    assert np.all(out == 0.0)


def test_sum_is_rate_limited_and_clamped():
    prev = np.zeros(6)
    out = np.zeros(6)
    raw = np.array([100.0, -50.0, 30.0, 2.0, -1.0, 0.5])
    flags = limit_wrench(raw, prev, 0.001, GAINS.packed, out)
    assert flags & 1
    assert np.all(np.abs(out[:3]) <= CFG.rate_force * 0.001 + 1e-12)
    flags = limit_wrench(raw, prev, 1.0, GAINS.packed, out)
    assert flags & 2
    assert np.isclose(np.linalg.norm(out[:3]), CFG.max_force) and np.isclose(np.linalg.norm(out[3:]), CFG.max_torque)
    # the renderer's total is the limited sum of the four components
    r = HapticRenderer(GAINS)
    res = r.render((np.zeros(3), np.eye(3)), np.zeros(6), (np.array([0.01, 0, 0]), np.eye(3)), np.array([1.0, 0, 0, 0, 0, 0]),
                   np.eye(3), np.array([0, 0, -1.0]), (np.array([0.02, 0, 0]), np.eye(3)), 1.0, 0.0, 1.0, 1.0)
    assert np.allclose(res["raw"], res["coupling"] + res["contact"] + res["guidance"] + res["insertion"])
    assert np.allclose(res["total"], res["raw"])  # inside every bound here


def test_mapping_round_trip_and_scaling():
    R_WH = _rot(RNG, 1.0)
    p_h0, R_h0 = RNG.normal(0, 0.02, 3), _rot(RNG, 0.3)
    p_r0, R_r0 = np.array([0.4, 0.4, 0.2]), _rot(RNG, 1.0)
    p_h, R_h = p_h0 + RNG.normal(0, 0.03, 3), _rot(RNG, 0.3) @ R_h0
    p, R, pb, Rb = np.zeros(3), np.zeros((3, 3)), np.zeros(3), np.zeros((3, 3))
    map_to_robot(p_h, R_h, p_h0, R_h0, p_r0, R_r0, R_WH, 1.5, p, R)
    assert np.allclose(p, p_r0 + 1.5 * R_WH @ (p_h - p_h0))
    assert np.allclose(R, R_WH @ R_h @ R_h0.T @ R_WH.T @ R_r0)
    map_to_handle(p, R, p_h0, R_h0, p_r0, R_r0, R_WH, 1.5, pb, Rb)
    assert np.allclose(pb, p_h) and np.allclose(Rb, R_h)


def test_virtual_device_matches_eq_4_3_and_its_workspace():
    """Constant force on the free handle: v(t) = F/D (1 - exp(-D t / m)) (semi-implicit Euler
    at 1 kHz: its recursion exactly, the ODE to 0.5 %); a push against the stop settles at F / k_wall beyond the wall."""
    cfg = DeviceConfig(wrist_stiffness=0.0, wrist_damping=0.0)
    dev = VirtualHapticDevice(cfg)
    F = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    for _ in range(100):  # 0.1 s: the handle stays well inside the workspace
        dev.step(np.zeros(6), F, 0.001)
    v_exact = 1.0 / cfg.damping * (1 - np.exp(-cfg.damping * 0.1 / cfg.mass))
    v_euler = 1.0 / cfg.damping * (1 - (1 - cfg.damping * 0.001 / cfg.mass) ** 100)  # the integrator's own recursion
    assert np.isclose(dev.velocity[0], v_euler, rtol=1e-12)
    assert np.isclose(dev.velocity[0], v_exact, rtol=5e-3)  # O(D dt / m) = 0.4 % discretisation error
    dev.reset()
    push = np.array([0.0, 0.0, 10.0, 0.0, 0.0, 0.0])
    for _ in range(4000):
        dev.step(np.zeros(6), push, 0.001)
    assert np.isclose(dev.position[2] - cfg.workspace_half_height, 10.0 / cfg.wall_stiffness, rtol=0.02)
    # a constant angular velocity integrates to exp(w t)
    dev.reset()
    dev.state[10:13] = [0.0, 0.0, 0.5]
    zero = np.zeros(6)
    free = dataclasses.replace(cfg, angular_damping=0.0)
    dev2 = VirtualHapticDevice(free)
    dev2.state[10:13] = [0.0, 0.0, 0.5]
    for _ in range(1000):
        dev2.step(zero, zero, 0.001)
    assert np.isclose(G.quat_angle(dev2.orientation, G.matrix_to_quat(G.exp_so3([0, 0, 0.5]))), 0.0, atol=1e-9)
    with pytest.raises(ParameterError, match="operator"):
        dev.step(np.zeros(6), np.full(6, np.nan), 0.001)
    with pytest.raises(ParameterError, match="mass"):
        DeviceConfig(mass=0.0)


def _reach(guidance: float) -> dict:
    from teleonudge.follower.lqg import PhaseSpec, TaskPhases, derive_gains
    from teleonudge.plant.operators import FollowerDriver
    from teleonudge.plant.runtime import LockstepRuntime, TrialSpec

    base = AssistParams.base().replace(guidance_scale=guidance)
    spec = TrialSpec(operator="scripted", duration=15.0, seed=3, initial_assist=base)
    rt = LockstepRuntime(spec)
    target = rt.tool_point() + np.array([0.0, 0.08, 0.0])  # 8 cm sideways, in free space
    spec.target_override = target
    # one phase: reach the target (the guidance target) within 4 mm
    phases = TaskPhases("reach", (PhaseSpec(name="reach", target="place", reference_offset=(0.0, 0.0, 0.0), tolerance=0.004),))
    template = LockstepRuntime(TrialSpec(operator="follower", duration=1.0, seed=3)).operator
    gains = derive_gains(template.params, phases, [base.replace(guidance_scale=0.0), base.replace(guidance_scale=1.0)])
    rt.operator = FollowerDriver(template.params, phases, gains, template.operator_params, np.random.default_rng(11))
    out = rt.run()
    out["reached"] = rt.operator.done
    return out


def test_guidance_reduces_the_followers_effort():
    """The follower reaches a target 8 cm away in free space in MuJoCo, with guidance s_g = 1
    towards it and without: the effort integral of |u_h| dt until it is within 4 mm is smaller
    with guidance (measured in the closed loop, not by construction: the follower's LQG gains
    and the plant's guidance field are separate code)."""
    off = _reach(0.0)
    on = _reach(1.0)
    assert off["reached"] and on["reached"]
    print(f"effort without guidance {off['operator_effort']:.3f} N s in {off['simulated_time']:.2f} s; "
          f"with guidance {on['operator_effort']:.3f} N s in {on['simulated_time']:.2f} s")
    assert on["operator_effort"] < off["operator_effort"]
