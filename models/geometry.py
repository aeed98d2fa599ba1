"""SE(3) / SO(3) helpers shared by the whole project (numpy only).

Conventions (the same everywhere in teleonudge):

- quaternions are unit ``(w, x, y, z)`` arrays, scalar first, as in
  :class:`~teleonudge.models.vocabulary.TaskSnapshot`;
- poses are 4x4 homogeneous matrices ``T_AB`` (frame B expressed in frame A), or, where a
  flat record is needed, 7-vectors ``(x, y, z, qw, qx, qy, qz)``;
- twists and pose errors are 6-vectors ``(linear, angular)`` — linear first, as the Jacobians
  of :mod:`teleonudge.models.robot` and pinocchio's ``log6``;
- roll-pitch-yaw follow URDF: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.

Numbers are checked against ``scipy.spatial.transform.Rotation`` and pinocchio's
``exp3/log3/exp6/log6`` in ``tests/models/test_geometry.py``.
"""

from __future__ import annotations

import math

import numpy as np

from .config import ParameterError

__all__ = [
    "hat",
    "vee",
    "quat_normalize",
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_multiply",
    "quat_conjugate",
    "quat_slerp",
    "quat_angle",
    "rpy_to_matrix",
    "matrix_to_rpy",
    "exp_so3",
    "log_so3",
    "exp_se3",
    "log_se3",
    "transform",
    "transform_inverse",
    "compose",
    "transform_point",
    "pose7_to_matrix",
    "matrix_to_pose7",
    "rotation_angle",
    "pose_error",
]

_EPS = 1e-12


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix of a 3-vector, ``hat(w) @ v == cross(w, v)``."""
    x, y, z = np.asarray(w, dtype=float).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def vee(S: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat` (uses the antisymmetric part)."""
    S = np.asarray(S, dtype=float)
    return 0.5 * np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]])


# --------------------------------------------------------------------------------------------
# quaternions (w, x, y, z)
# --------------------------------------------------------------------------------------------


def quat_normalize(q: np.ndarray, field: str = "quaternion") -> np.ndarray:
    """Unit quaternion with ``w >= 0``; raises :class:`ParameterError` on a zero or NaN input."""
    q = np.asarray(q, dtype=float).reshape(4)
    n = float(np.linalg.norm(q))
    if not math.isfinite(n) or n < _EPS:
        raise ParameterError(f"{field} must be a finite non-zero 4-vector (w, x, y, z), got {q.tolist()}")
    q = q / n
    return -q if q[0] < 0.0 else q


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion (normalised first)."""
    w, x, y, z = quat_normalize(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) quaternion of a rotation matrix, ``w >= 0`` (Shepperd's method)."""
    R = np.asarray(R, dtype=float).reshape(3, 3)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    return quat_normalize(q)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (rotation ``a`` after ``b``: R(a*b) = R(a) @ R(b))."""
    aw, ax, ay, az = np.asarray(a, dtype=float).reshape(4)
    bw, bx, by, bz = np.asarray(b, dtype=float).reshape(4)
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse rotation for a unit quaternion)."""
    q = np.asarray(q, dtype=float).reshape(4)
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Rotation angle [rad] between two orientations, in [0, pi]."""
    d = abs(float(np.dot(quat_normalize(a), quat_normalize(b))))
    return 2.0 * math.acos(min(1.0, d))


def quat_slerp(a: np.ndarray, b: np.ndarray, fraction: float) -> np.ndarray:
    """Spherical interpolation from ``a`` (fraction 0) to ``b`` (fraction 1), shortest path."""
    a = quat_normalize(a)
    b = quat_normalize(b)
    d = float(np.dot(a, b))
    if d < 0.0:
        b, d = -b, -d
    if d > 1.0 - 1e-12:
        return quat_normalize(a + fraction * (b - a))
    theta = math.acos(d)
    s = math.sin(theta)
    return quat_normalize((math.sin((1.0 - fraction) * theta) * a + math.sin(fraction * theta) * b) / s)


# --------------------------------------------------------------------------------------------
# rotation matrices
# --------------------------------------------------------------------------------------------


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """URDF roll-pitch-yaw [rad] to a rotation: ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    r, p, y = np.asarray(rpy, dtype=float).reshape(3)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def matrix_to_rpy(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rpy_to_matrix` (pitch in [-pi/2, pi/2])."""
    R = np.asarray(R, dtype=float).reshape(3, 3)
    pitch = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    if math.cos(pitch) < 1e-9:  # gimbal lock: put everything into yaw
        return np.array([0.0, pitch, math.atan2(-R[0, 1], R[1, 1])])
    return np.array([math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])])


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rotation matrix ``exp(hat(w))`` of a rotation vector [rad] (Rodrigues)."""
    w = np.asarray(w, dtype=float).reshape(3)
    th2 = float(w @ w)
    W = hat(w)
    if th2 < 1e-16:
        return np.eye(3) + W + 0.5 * W @ W
    th = math.sqrt(th2)
    return np.eye(3) + (math.sin(th) / th) * W + ((1.0 - math.cos(th)) / th2) * (W @ W)


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vector [rad] of a rotation matrix, angle in [0, pi]; stable near 0 and pi."""
    # Through the quaternion: accurate at every angle, unlike acos((tr-1)/2) near 0 and pi.
    q = matrix_to_quat(R)
    s = float(np.linalg.norm(q[1:]))
    if s < 1e-12:
        return 2.0 * q[1:]
    theta = 2.0 * math.atan2(s, q[0])
    return theta * q[1:] / s


def rotation_angle(R: np.ndarray) -> float:
    """Angle [rad] of a rotation matrix, in [0, pi]."""
    return float(np.linalg.norm(log_so3(R)))


def _left_jacobian_terms(th: float) -> tuple[float, float]:
    """Coefficients ``a = (1 - cos th)/th^2`` and ``b = (th - sin th)/th^3`` (series near 0)."""
    if th < 1e-4:
        t2 = th * th
        return 0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0
    return (1.0 - math.cos(th)) / (th * th), (th - math.sin(th)) / th**3


def exp_se3(xi: np.ndarray) -> np.ndarray:
    """Homogeneous matrix ``exp(xi)`` of a twist ``xi = (v, w)`` (linear first)."""
    xi = np.asarray(xi, dtype=float).reshape(6)
    v, w = xi[:3], xi[3:]
    th = float(np.linalg.norm(w))
    a, b = _left_jacobian_terms(th)
    W = hat(w)
    V = np.eye(3) + a * W + b * (W @ W)
    T = np.eye(4)
    T[:3, :3] = exp_so3(w)
    T[:3, 3] = V @ v
    return T


def log_se3(T: np.ndarray) -> np.ndarray:
    """Twist ``(v, w)`` (linear first) with ``exp_se3(log_se3(T)) == T``; the same as pinocchio's
    ``log6(T).vector``."""
    T = np.asarray(T, dtype=float).reshape(4, 4)
    w = log_so3(T[:3, :3])
    th = float(np.linalg.norm(w))
    W = hat(w)
    if th < 1e-4:
        # V^-1 = I - W/2 + W^2/12 + O(th^4)
        Vinv = np.eye(3) - 0.5 * W + (1.0 / 12.0 + th * th / 720.0) * (W @ W)
    else:
        half = 0.5 * th
        coef = (1.0 - half * math.cos(half) / math.sin(half)) / (th * th)
        Vinv = np.eye(3) - 0.5 * W + coef * (W @ W)
    return np.concatenate([Vinv @ T[:3, 3], w])


# --------------------------------------------------------------------------------------------
# homogeneous transforms
# --------------------------------------------------------------------------------------------


def transform(rotation: np.ndarray | None = None, translation: np.ndarray | None = None) -> np.ndarray:
    """4x4 homogeneous matrix from a rotation (3x3 matrix or (w,x,y,z) quaternion) and a
    translation [m]."""
    T = np.eye(4)
    if rotation is not None:
        r = np.asarray(rotation, dtype=float)
        T[:3, :3] = quat_to_matrix(r) if r.shape == (4,) else r.reshape(3, 3)
    if translation is not None:
        T[:3, 3] = np.asarray(translation, dtype=float).reshape(3)
    return T


def transform_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (uses R^T, not a general matrix inverse)."""
    T = np.asarray(T, dtype=float)
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def compose(*transforms: np.ndarray) -> np.ndarray:
    """Product ``T_1 @ T_2 @ ...`` of rigid transforms (``T_AB, T_BC -> T_AC``)."""
    out = np.eye(4)
    for T in transforms:
        out = out @ np.asarray(T, dtype=float)
    return out


def transform_point(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply ``T`` to a point (3,) or points (n, 3)."""
    T = np.asarray(T, dtype=float)
    p = np.asarray(p, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]


def pose7_to_matrix(pose: np.ndarray) -> np.ndarray:
    """``(x, y, z, qw, qx, qy, qz)`` -> 4x4."""
    pose = np.asarray(pose, dtype=float).reshape(7)
    return transform(quat_to_matrix(pose[3:]), pose[:3])


def matrix_to_pose7(T: np.ndarray) -> np.ndarray:
    """4x4 -> ``(x, y, z, qw, qx, qy, qz)`` with ``qw >= 0``."""
    T = np.asarray(T, dtype=float)
    return np.concatenate([T[:3, 3], matrix_to_quat(T[:3, :3])])


def pose_error(T_desired: np.ndarray, T_current: np.ndarray) -> np.ndarray:
    """World-aligned 6D pose error ``(p_d - p, log(R_d R^T))`` (linear first) — position error
    in metres and the rotation vector [rad] that turns the current orientation into the desired
    one, both in the frame the poses are expressed in."""
    Td = np.asarray(T_desired, dtype=float)
    Tc = np.asarray(T_current, dtype=float)
    return np.concatenate([Td[:3, 3] - Tc[:3, 3], log_so3(Td[:3, :3] @ Tc[:3, :3].T)])
