"""SE(3)/SO(3) helpers against scipy's Rotation and pinocchio's exp/log maps."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial.transform import Rotation

from teleonudge.models import geometry as G
from teleonudge.models.config import ParameterError

# Double-precision round-off of a few 3x3 products: 1e-12 leaves ample margin.
TOL = 1e-12


def _random_rotvecs(rng: np.random.Generator, n: int) -> np.ndarray:
    axes = rng.standard_normal((n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(0.0, math.pi, n)
    # include the hard cases: tiny angles and angles near pi
    angles[:3] = [0.0, 1e-9, 1e-5]
    angles[3:6] = [math.pi - 1e-9, math.pi - 1e-5, math.pi]
    return axes * angles[:, None]


def test_quaternion_matrix_round_trip_matches_scipy() -> None:
    rng = np.random.default_rng(1)
    for rv in _random_rotvecs(rng, 60):
        ref = Rotation.from_rotvec(rv)
        R = G.exp_so3(rv)
        np.testing.assert_allclose(R, ref.as_matrix(), atol=TOL)
        q = G.matrix_to_quat(R)
        q_ref = ref.as_quat(scalar_first=True)
        q_ref = -q_ref if q_ref[0] < 0 else q_ref
        # at exactly pi the sign of (x, y, z) with w = 0 is a free choice
        if abs(q_ref[0]) > 1e-9:
            np.testing.assert_allclose(q, q_ref, atol=TOL)
        np.testing.assert_allclose(G.quat_to_matrix(q), R, atol=TOL)


def test_log_so3_matches_scipy_and_pinocchio_including_near_pi() -> None:
    rng = np.random.default_rng(2)
    for rv in _random_rotvecs(rng, 60):
        R = Rotation.from_rotvec(rv).as_matrix()
        w = G.log_so3(R)
        np.testing.assert_allclose(G.exp_so3(w), R, atol=TOL)
        if np.linalg.norm(rv) < math.pi - 1e-6:
            np.testing.assert_allclose(w, rv, atol=1e-9)
            np.testing.assert_allclose(w, pin.log3(R), atol=1e-9)


def test_quaternion_product_and_slerp_match_scipy() -> None:
    rng = np.random.default_rng(3)
    a, b = Rotation.random(2, random_state=4)
    qa, qb = a.as_quat(scalar_first=True), b.as_quat(scalar_first=True)
    np.testing.assert_allclose(G.quat_to_matrix(G.quat_multiply(qa, qb)), (a * b).as_matrix(), atol=TOL)
    np.testing.assert_allclose(G.quat_to_matrix(G.quat_conjugate(qa)), a.inv().as_matrix(), atol=TOL)
    from scipy.spatial.transform import Slerp

    for f in rng.uniform(0, 1, 5):
        ref = Slerp([0, 1], Rotation.concatenate([a, b]))(f)
        np.testing.assert_allclose(G.quat_to_matrix(G.quat_slerp(qa, qb, f)), ref.as_matrix(), atol=1e-10)
    assert G.quat_angle(qa, qb) == pytest.approx((a.inv() * b).magnitude(), abs=1e-10)


def test_rpy_matches_urdf_convention_via_scipy_extrinsic_xyz() -> None:
    rng = np.random.default_rng(5)
    for rpy in rng.uniform([-math.pi, -1.5, -math.pi], [math.pi, 1.5, math.pi], (30, 3)):
        ref = Rotation.from_euler("xyz", rpy).as_matrix()  # extrinsic x, y, z == URDF rpy
        np.testing.assert_allclose(G.rpy_to_matrix(rpy), ref, atol=TOL)
        np.testing.assert_allclose(G.matrix_to_rpy(ref), rpy, atol=1e-9)
        np.testing.assert_allclose(G.rpy_to_matrix(rpy), pin.rpy.rpyToMatrix(rpy), atol=TOL)


def test_se3_exp_log_match_pinocchio() -> None:
    rng = np.random.default_rng(6)
    for i in range(40):
        v = rng.standard_normal(3)
        w = rng.standard_normal(3)
        w *= [1e-8, 1e-3, 1.0, 3.0][i % 4] / np.linalg.norm(w)
        xi = np.concatenate([v, w])
        T = G.exp_se3(xi)
        np.testing.assert_allclose(T, pin.exp6(pin.Motion(v, w)).homogeneous, atol=1e-11)
        np.testing.assert_allclose(G.log_se3(T), xi, atol=1e-9)
        np.testing.assert_allclose(G.log_se3(T), pin.log6(pin.SE3(T)).vector, atol=1e-9)


def test_transform_helpers_compose_and_invert() -> None:
    rng = np.random.default_rng(7)
    Ts = [G.transform(Rotation.random(random_state=i).as_matrix(), rng.standard_normal(3)) for i in range(3)]
    T = G.compose(*Ts)
    np.testing.assert_allclose(T, Ts[0] @ Ts[1] @ Ts[2], atol=TOL)
    np.testing.assert_allclose(G.compose(T, G.transform_inverse(T)), np.eye(4), atol=TOL)
    p = rng.standard_normal((4, 3))
    np.testing.assert_allclose(G.transform_point(T, p), (T @ np.c_[p, np.ones(4)].T).T[:, :3], atol=TOL)
    np.testing.assert_allclose(G.pose7_to_matrix(G.matrix_to_pose7(T)), T, atol=TOL)
    # pose error is zero at the target and recovers a small known offset
    dT = G.transform(G.exp_so3([0.01, -0.02, 0.03]), [0.001, 0.002, -0.003])
    e = G.pose_error(G.compose(dT, T), T)
    np.testing.assert_allclose(e[3:], [0.01, -0.02, 0.03], atol=1e-12)


def test_bad_quaternion_is_refused_with_field_name() -> None:
    with pytest.raises(ParameterError, match="orientation"):
        G.quat_normalize([0.0, 0.0, 0.0, 0.0], field="orientation")
    with pytest.raises(ParameterError, match="quaternion"):
        G.quat_to_matrix([np.nan, 0.0, 0.0, 1.0])
