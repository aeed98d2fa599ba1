"""Perception stand-in of thesis 3.4.1: object poses in {W} with timestamps and freshness.

The real pipeline detects AprilTags in the overhead camera's images and reports, per tag, the
tag's pose in the camera frame. This module keeps that interface and replaces the images:

- :class:`Detection` — what a detector delivers: object id, ``T_camera_tag`` (4x4), time;
- :class:`SimulatedDetector` — produces detections from the simulator's true poses: only
  objects inside the camera's field of view, Gaussian position noise in the camera frame
  (Cholesky factor of the configured covariance), rotation-vector noise in the tag frame,
  random drop-outs, at the camera's frame rate; all randomness from an explicit Generator;
- :func:`filter_pose` — the functional core: low-pass filter of position (exponential
  smoothing) and orientation (slerp by the same kind of factor), and change thresholds below
  which the published pose is held (thesis: "changes below small thresholds are ignored");
- :class:`PoseTracker` — the thin stateful shell: converts detections into {W} with the
  calibrated ``T_WC`` and tag offsets, keeps per-object state, answers poses, ages and
  freshness. A later AprilTag pipeline feeds :meth:`PoseTracker.update` the same way.

Clock-free: every call takes the time ``t`` [s].
"""

from __future__ import annotations

import dataclasses
import math
import types
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from teleonudge.models import geometry as G
from teleonudge.models.config import ParameterError, build, load_toml, require_finite, require_positive, require_range
from teleonudge.models.robot import CameraConfig, RobotConfig

from ._jit import fma, njit

__all__ = [
    "PerceptionConfig",
    "Detection",
    "FilterState",
    "TrackedObject",
    "filter_pose",
    "PoseTracker",
    "SimulatedDetector",
    "default_perception",
]


@dataclasses.dataclass(frozen=True)
class PerceptionConfig:
    """Noise, filter and freshness parameters (``[perception]`` in configs/robot.toml)."""

    position_noise_std: tuple[float, float, float] = (0.0008, 0.0008, 0.0015)  # [m], camera x, y, z
    orientation_noise_std: float = 0.01  # [rad] rotation-vector std per axis
    dropout_probability: float = 0.02  # chance a visible tag is missed in a frame [-]
    position_smoothing: float = 0.5  # low-pass factor per detection in (0, 1]; 1 = no filter
    orientation_smoothing: float = 0.5  # slerp factor per detection in (0, 1]
    position_threshold: float = 0.002  # [m] smaller changes of the filtered pose are ignored
    angle_threshold: float = 0.02  # [rad]
    max_age: float = 0.5  # [s] a pose older than this is stale
    image_margin: int = 0  # [px] a tag this close to the image border is not detected

    def __post_init__(self) -> None:
        for i, v in enumerate(self.position_noise_std):
            require_range(f"perception.position_noise_std[{i}]", v, 0.0, 0.1)
        require_range("perception.orientation_noise_std", self.orientation_noise_std, 0.0, 1.0)
        require_range("perception.dropout_probability", self.dropout_probability, 0.0, 1.0, hi_open=True)
        require_range("perception.position_smoothing", self.position_smoothing, 0.0, 1.0, lo_open=True)
        require_range("perception.orientation_smoothing", self.orientation_smoothing, 0.0, 1.0, lo_open=True)
        require_range("perception.position_threshold", self.position_threshold, 0.0, 1.0)
        require_range("perception.angle_threshold", self.angle_threshold, 0.0, math.pi)
        require_positive("perception.max_age", self.max_age)
        if self.image_margin < 0:
            raise ParameterError(f"perception.image_margin = {self.image_margin} must be >= 0")

    @classmethod
    def load(cls, source: str | Path = "robot") -> PerceptionConfig:
        data = load_toml(source)
        return build(cls, data.get("perception", {}), f"{source} [perception]")


@njit
def _pose_fault(T):  # pragma: no cover - compiled
    """0: a valid pose; 1: NaN or infinite entries; 2: the rotation is not orthonormal (|R^T R - I|
    above 1e-6) or a reflection. Compiled: numpy costs ~30 us per check on a 4x4."""
    for i in range(4):
        for j in range(4):
            if not np.isfinite(T[i, j]):
                return 1
    for i in range(3):
        for j in range(3):
            s = T[0, i] * T[0, j] + T[1, i] * T[1, j] + T[2, i] * T[2, j]
            if abs(s - (1.0 if i == j else 0.0)) > 1e-6:
                return 2
    det = (T[0, 0] * (T[1, 1] * T[2, 2] - T[1, 2] * T[2, 1]) - T[0, 1] * (T[1, 0] * T[2, 2] - T[1, 2] * T[2, 0])
           + T[0, 2] * (T[1, 0] * T[2, 1] - T[1, 1] * T[2, 0]))
    return 2 if det < 0.0 else 0


def _pose(T: np.ndarray, field: str) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ParameterError(f"{field} must be a 4x4 homogeneous matrix, got shape {T.shape}")
    fault = _pose_fault(T)
    if fault == 1:
        raise ParameterError(f"{field} contains NaN or infinite values")
    if fault:
        raise ParameterError(f"{field} rotation is not orthonormal")
    return T


def _frozen_offsets(tag_offsets: Mapping[str, np.ndarray] | None) -> Mapping[str, np.ndarray]:
    """Checked copies of ``T_object_tag`` per object as a read-only mapping of read-only arrays:
    the detector and the tracker derive caches from them, so they cannot change afterwards."""
    frozen = {}
    for k, v in (tag_offsets or {}).items():
        T = _pose(v, f"tag_offsets[{k}]").copy()
        T.flags.writeable = False
        frozen[k] = T
    return types.MappingProxyType(frozen)


#: models.geometry's threshold for a zero quaternion (quat_normalize), for the compiled replica
_EPS = 1e-12
_EYE4 = np.eye(4)
_EYE4.flags.writeable = False


# Compiled forms of the detector's and the tracker's arithmetic, bit for bit the numpy code of
# models/geometry.py (exp_so3, transform, quat_normalize, matrix_to_quat, quat_slerp, quat_angle;
# tests/plant/test_perception.py compares them): the only replicas — the error path
# (filter_pose) calls the geometry functions themselves. numpy's small float64 matrix products
# (OpenBLAS gemm) sum the products in order with fused multiply-adds, its 1-D dot products
# add them in order without; elementwise operations and libm's sqrt/sin/cos/acos are the same
# in both. ~300 us of numpy calls per perception frame become a few compiled calls.


@njit
def _mm(A, B, out):  # pragma: no cover - compiled
    """out = A @ B as numpy computes it for small float64 matrices."""
    for i in range(A.shape[0]):
        for j in range(B.shape[1]):
            s = A[i, 0] * B[0, j]
            for k in range(1, A.shape[1]):
                s = fma(A[i, k], B[k, j], s)
            out[i, j] = s


@njit
def _unit_qc(q, out):  # pragma: no cover - compiled
    """G.quat_normalize into out; False for a zero or non-finite quaternion."""
    n = math.sqrt(((q[0] * q[0] + q[1] * q[1]) + q[2] * q[2]) + q[3] * q[3])
    if not math.isfinite(n) or n < _EPS:
        return False
    for i in range(4):
        out[i] = q[i] / n
    if out[0] < 0.0:
        for i in range(4):
            out[i] = -out[i]
    return True


@njit
def _quat_ofc(R, out):  # pragma: no cover - compiled
    """G.matrix_to_quat (Shepperd) of a 3x3 into out; False for a degenerate result."""
    q = np.empty(4)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q[0], q[1], q[2], q[3] = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q[0], q[1], q[2], q[3] = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q[0], q[1], q[2], q[3] = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q[0], q[1], q[2], q[3] = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    return _unit_qc(q, out)


@njit
def _dot4(a, b):  # pragma: no cover - compiled
    return ((a[0] * b[0] + a[1] * b[1]) + a[2] * b[2]) + a[3] * b[3]


@njit
def _noisy_tag_pose(T_CW, T_W_tag, dp, dw):  # pragma: no cover - compiled
    """The detector's noisy camera-frame pose: G.transform(T_C[:3, :3] @ exp_so3(dw),
    T_C[:3, 3] + dp) with T_C = T_CW @ T_W_tag."""
    T_C = np.empty((4, 4))
    _mm(T_CW, T_W_tag, T_C)
    th2 = (dw[0] * dw[0] + dw[1] * dw[1]) + dw[2] * dw[2]  # w @ w
    x, y, z = dw[0], dw[1], dw[2]
    W = np.empty((3, 3))
    W[0, 0], W[0, 1], W[0, 2] = 0.0, -z, y
    W[1, 0], W[1, 1], W[1, 2] = z, 0.0, -x
    W[2, 0], W[2, 1], W[2, 2] = -y, x, 0.0
    E = np.empty((3, 3))
    if th2 < 1e-16:  # I + W + (0.5 W) @ W
        H = 0.5 * W
        _mm(H, W, E)
        for i in range(3):
            for j in range(3):
                E[i, j] = ((1.0 if i == j else 0.0) + W[i, j]) + E[i, j]
    else:  # (I + a W) + b (W @ W)
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
        _mm(W, W, E)
        for i in range(3):
            for j in range(3):
                E[i, j] = ((1.0 if i == j else 0.0) + a * W[i, j]) + b * E[i, j]
    out = np.zeros((4, 4))
    out[3, 3] = 1.0
    _mm(T_C[:3, :3], E, out[:3, :3])
    for i in range(3):
        out[i, 3] = T_C[i, 3] + dp[i]
    return out


@njit
def _track(T_WC, T_cam, off, has_off, first, pos, quat, pub_p, pub_q, a_p, a_q, p_thr, ang_thr, out):  # pragma: no cover - compiled
    """PoseTracker.update's arithmetic for one detection: T = T_WC @ T_cam (@ off), then
    :func:`filter_pose`'s. ``out`` (14,) = measured p (3), q (4), filtered p (3), q (4).
    Returns 1 publish, 0 hold, 2 first detection (only the measurement), -1 a degenerate
    quaternion (the caller raises as filter_pose would)."""
    T = np.empty((4, 4))
    _mm(T_WC, T_cam, T)
    if has_off:
        T2 = np.empty((4, 4))
        _mm(T, off, T2)
        T = T2
    for i in range(3):
        out[i] = T[i, 3]
    qm = out[3:7]
    if not _quat_ofc(T[:3, :3], qm):
        return -1
    if first:
        return 2
    p = out[7:10]
    for i in range(3):
        p[i] = pos[i] + a_p * (out[i] - pos[i])
    # slerp(quat, qm, a_q)
    a = np.empty(4)
    b = np.empty(4)
    if not (_unit_qc(quat, a) and _unit_qc(qm, b)):
        return -1
    d = _dot4(a, b)
    if d < 0.0:
        for i in range(4):
            b[i] = -b[i]
        d = -d
    q = out[10:14]
    c = np.empty(4)
    if d > 1.0 - 1e-12:
        for i in range(4):
            c[i] = a[i] + a_q * (b[i] - a[i])
    else:
        theta = math.acos(d)
        s = math.sin(theta)
        s0 = math.sin((1.0 - a_q) * theta)
        s1 = math.sin(a_q * theta)
        for i in range(4):
            c[i] = (s0 * a[i] + s1 * b[i]) / s
    if not _unit_qc(c, q):
        return -1
    dx0, dx1, dx2 = p[0] - pub_p[0], p[1] - pub_p[1], p[2] - pub_p[2]
    moved = math.sqrt((dx0 * dx0 + dx1 * dx1) + dx2 * dx2) > p_thr
    # quat_angle(q, published)
    if not (_unit_qc(q, a) and _unit_qc(pub_q, b)):
        return -1
    dd = abs(_dot4(a, b))
    turned = 2.0 * math.acos(dd if dd < 1.0 else 1.0) > ang_thr
    return 1 if (moved or turned) else 0


@njit
def _tags_in_view(T_obj, offs, T_CW, K, lo_u, hi_u, lo_v, hi_v, faults, vis, T_tag):  # pragma: no cover - compiled
    """SimulatedDetector.detect's per-object geometry for a stack of object poses (n, 4, 4):
    ``faults[i]`` = :func:`_pose_fault` of pose i, ``T_tag[i]`` = ``T_obj[i] @ offs[i]`` (as
    numpy), ``vis[i]`` = 1 visible / 0 not (:meth:`SimulatedDetector.visible`'s test) / 2 too
    close to an edge of the test to decide here (the caller asks the numpy formula). The
    summation order of p differs from numpy's, so p differs by a few ulps of its terms' size
    ``mag``; the bands are 1e-9 of the magnitudes (~4.5e6 ulps). Dividing by p[2] amplifies the
    difference of u, v by ~mag / p[2], so points nearer the camera plane than
    p[2] < 1e-3 max(1 m, mag) (depth under 1 mm for magnitudes up to 1 m) go to the numpy
    formula too: elsewhere mag / p[2] <= 1e3 and the difference (~1e-12 of f + |u|) stays far
    inside the band, so the compiled decisions are numpy's bit for bit."""
    for i in range(T_obj.shape[0]):
        faults[i] = _pose_fault(T_obj[i])
        if faults[i]:
            vis[i] = 0
            continue
        _mm(T_obj[i], offs[i], T_tag[i])
        # p = R_CW t + t_CW, with the size of its terms for the ambiguity band
        p = np.empty(3)
        mag = np.empty(3)
        for r in range(3):
            s = T_CW[r, 3]
            a = abs(T_CW[r, 3])
            for k in range(3):
                s += T_tag[i, k, 3] * T_CW[r, k]
                a += abs(T_tag[i, k, 3] * T_CW[r, k])
            p[r] = s
            mag[r] = a
        band_z = 1e-9 * (mag[2] + 1e-6)
        if p[2] <= 1e-6 - band_z:
            vis[i] = 0
            continue
        if p[2] < 1e-3 * max(1.0, mag[0], mag[1], mag[2]):  # near the camera plane (incl. z = 1e-6 +- band)
            vis[i] = 2
            continue
        code = 1
        for r in range(2):
            lo, hi = (lo_u, hi_u) if r == 0 else (lo_v, hi_v)
            s = 0.0
            a = 0.0
            for k in range(3):
                term = K[r, k] * (p[k] / p[2])
                s += term
                a += abs(term)
            band = 1e-9 * (a + 1.0)
            if s < lo - band or s > hi + band:
                code = 0
                break
            if s < lo + band or s > hi - band:
                code = 2
        vis[i] = code


@njit
def _noisy_tag_poses(T_CW, tags, idx, dps, dws, out):  # pragma: no cover - compiled
    """out[j] = _noisy_tag_pose(T_CW, tags[idx[j]], dps[j], dws[j]) for the kept detections."""
    for j in range(idx.shape[0]):
        out[j] = _noisy_tag_pose(T_CW, tags[idx[j]], dps[j], dws[j])


@njit
def _noisy_tag_poses_diag(T_CW, tags, idx, Z, sigma, w_std, out):  # pragma: no cover - compiled
    """:func:`_noisy_tag_poses` from the draws ``Z[j]`` (6,) with dp = L @ Z[j, 0:3] for L =
    diag(sigma), every sigma > 0: each component of numpy's product is the one non-zero term
    sigma_i z_i plus exact zeros, whatever the summation order, so it is sigma_i z_i exactly
    (a draw of exactly 0.0 could differ in the sign of a zero only); dw = w_std Z[j, 3:6]."""
    dp = np.empty(3)
    dw = np.empty(3)
    for j in range(idx.shape[0]):
        for i in range(3):
            dp[i] = sigma[i] * Z[j, i]
            dw[i] = w_std * Z[j, 3 + i]
        out[j] = _noisy_tag_pose(T_CW, tags[idx[j]], dp, dw)


@njit
def _stack_faults(T, faults):  # pragma: no cover - compiled
    """faults[i] = _pose_fault(T[i]) for a stack of poses (n, 4, 4)."""
    for i in range(T.shape[0]):
        faults[i] = _pose_fault(T[i])


@njit
def _published_pose(q, p, T, pose7):  # pragma: no cover - compiled
    """T = G.transform(G.quat_to_matrix(q), p) and pose7 = G.matrix_to_pose7(T), bit for bit;
    False for a degenerate quaternion (the caller raises through the geometry functions)."""
    u = np.empty(4)
    if not _unit_qc(q, u):
        return False
    w, x, y, z = u[0], u[1], u[2], u[3]
    for i in range(4):
        for j in range(4):
            T[i, j] = 1.0 if i == j else 0.0
    T[0, 0], T[0, 1], T[0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    T[1, 0], T[1, 1], T[1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    T[2, 0], T[2, 1], T[2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    for i in range(3):
        T[i, 3] = p[i]
        pose7[i] = p[i]
    return _quat_ofc(T[:3, :3], pose7[3:7])


@dataclasses.dataclass(frozen=True)
class Detection:
    """One tag seen in one image: ``T_camera_tag`` (4x4, OpenCV optical frame) at time ``t``."""

    object_id: str
    T_camera_tag: np.ndarray
    t: float

    def __post_init__(self) -> None:
        T = np.asarray(self.T_camera_tag, dtype=float)
        if T.shape != (4, 4) or _pose_fault(T):  # the field names are formatted for the error only
            _pose(T, f"detection[{self.object_id}].T_camera_tag")
        object.__setattr__(self, "T_camera_tag", T)
        if not (type(self.t) is float and math.isfinite(self.t)):
            require_finite(f"detection[{self.object_id}].t", self.t)


@dataclasses.dataclass(frozen=True)
class FilterState:
    """Filter state of one object: filtered and published pose, times and detection count."""

    position: np.ndarray  # filtered (3,) in {W}
    quaternion: np.ndarray  # filtered (4,) (w, x, y, z)
    published_position: np.ndarray
    published_quaternion: np.ndarray
    t_detected: float  # time of the last detection [s]
    t_updated: float  # time the published pose last changed [s]
    detections: int


def filter_pose(state: FilterState | None, T_W_meas: np.ndarray, t: float, config: PerceptionConfig) -> FilterState:
    """One filter update with a measured pose in {W} at time ``t`` (pure function).

    Position: ``p <- p + a_p (p_meas - p)``; orientation: ``q <- slerp(q, q_meas, a_q)``. The
    published pose follows the filtered one only when it has moved by more than the position
    or angle threshold; the first measurement initialises everything.
    """
    T_W_meas = np.asarray(T_W_meas, dtype=float)
    p_m = T_W_meas[:3, 3].copy()
    q_m = G.matrix_to_quat(T_W_meas[:3, :3])
    if state is None:
        return FilterState(p_m, q_m, p_m.copy(), q_m.copy(), t, t, 1)
    if t < state.t_detected:
        raise ParameterError(f"detection time t = {t} is earlier than the last one ({state.t_detected})")
    p = state.position + config.position_smoothing * (p_m - state.position)
    q = G.quat_slerp(state.quaternion, q_m, config.orientation_smoothing)
    dp = p - state.published_position
    moved = math.sqrt(float(dp.dot(dp))) > config.position_threshold  # |dp| as np.linalg.norm
    turned = G.quat_angle(q, state.published_quaternion) > config.angle_threshold
    if moved or turned:
        return FilterState(p, q, p.copy(), q.copy(), t, t, state.detections + 1)
    return FilterState(p, q, state.published_position, state.published_quaternion, t, state.t_updated, state.detections + 1)


@dataclasses.dataclass(frozen=True)
class TrackedObject:
    """What the central controller and recommender read: the published pose in {W} with its
    timestamps."""

    object_id: str
    T_W: np.ndarray  # (4, 4)
    t_detected: float
    t_updated: float
    detections: int

    @property
    def position(self) -> np.ndarray:
        return self.T_W[:3, 3].copy()

    @property
    def quaternion(self) -> np.ndarray:
        return G.matrix_to_quat(self.T_W[:3, :3])

    def pose7(self) -> np.ndarray:
        """(x, y, z, qw, qx, qy, qz) as in TaskSnapshot.object_poses."""
        return G.matrix_to_pose7(self.T_W)

    def age(self, t: float) -> float:
        """Seconds since the last detection."""
        return t - self.t_detected


class PoseTracker:
    """Per-object filtered poses in {W} from camera-frame tag detections.

    ``T_WC`` is the calibrated camera pose in {W} (OpenCV optical frame); ``tag_offsets``
    gives ``T_object_tag`` per object (identity when missing: the tag sits at the object's
    frame).
    """

    def __init__(self, T_WC: np.ndarray, config: PerceptionConfig | None = None, tag_offsets: Mapping[str, np.ndarray] | None = None) -> None:
        self.T_WC = _pose(T_WC, "T_WC")
        self.config = config or PerceptionConfig()
        self._tag_offsets = _frozen_offsets(tag_offsets)
        self._T_tag_object = {k: G.transform_inverse(v) for k, v in self._tag_offsets.items()}
        self._states: dict[str, FilterState] = {}
        self._published_cache: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}

    @property
    def tag_offsets(self) -> Mapping[str, np.ndarray]:
        """``T_object_tag`` per object (read-only: the tracker's inverses are derived from it)."""
        return self._tag_offsets

    def update(self, detections: Iterable[Detection], t: float | None = None) -> None:
        """Fold in the detections of one frame (each carries its own time)."""
        T_WC = np.ascontiguousarray(self.T_WC, dtype=float)
        out = np.empty(14)
        for det in detections:
            self._fold(det.object_id, det.T_camera_tag, det.t, T_WC, out)

    def update_stack(self, names: Iterable[str], T_camera_tags: np.ndarray, t: float) -> None:
        """:meth:`update` with the detections of one frame at time ``t`` [s] as arrays: object
        ``names[j]`` seen at ``T_camera_tags[j]`` (k, 4, 4) — what
        :meth:`SimulatedDetector.detect_stack_arrays` returns; checked as :class:`Detection` checks."""
        names = list(names)
        T = np.asarray(T_camera_tags, dtype=float)
        if T.shape != (len(names), 4, 4):
            raise ParameterError(f"T_camera_tags must have shape ({len(names)}, 4, 4) for {len(names)} names, got {T.shape}")
        if not (type(t) is float and math.isfinite(t)):
            require_finite("detection t", t)
        faults = np.zeros(len(names), dtype=np.int64)
        _stack_faults(T, faults)
        # every check before the first fold: a bad frame leaves the tracker as it was
        for j, name in enumerate(names):
            if faults[j]:
                _pose(T[j], f"detection[{name}].T_camera_tag")  # raises, naming the fault
            st = self._states.get(name)
            if st is not None and t < st.t_detected:
                raise ParameterError(f"detection time t = {t} is earlier than the last one ({st.t_detected})")
        T_WC = np.ascontiguousarray(self.T_WC, dtype=float)
        out = np.empty(14)
        for j, name in enumerate(names):
            self._fold(name, T[j], t, T_WC, out)

    def _fold(self, object_id: str, T_cam: np.ndarray, t_det: float, T_WC: np.ndarray, out: np.ndarray) -> None:
        """One detection into the object's filter state (``out``: a (14,) scratch)."""
        c = self.config
        off = self._T_tag_object.get(object_id)
        st = self._states.get(object_id)
        if st is not None and t_det < st.t_detected:
            raise ParameterError(f"detection time t = {t_det} is earlier than the last one ({st.t_detected})")
        # filter_pose(st, T_WC @ T_camera_tag [@ off], t) in one compiled call (bit for bit)
        if st is None:
            code = _track(T_WC, T_cam, _EYE4 if off is None else off, off is not None, True, out[0:3], out[3:7],
                          out[0:3], out[3:7], 0.0, 0.0, 0.0, 0.0, out)
        else:
            code = _track(T_WC, T_cam, _EYE4 if off is None else off, off is not None, False, st.position,
                          st.quaternion, st.published_position, st.published_quaternion, c.position_smoothing,
                          c.orientation_smoothing, c.position_threshold, c.angle_threshold, out)
        if code < 0:  # a degenerate rotation: the numpy path raises the error naming it
            T = self.T_WC @ T_cam
            self._states[object_id] = filter_pose(st, T if off is None else T @ off, t_det, c)
            return
        if code == 2:
            p_m, q_m = out[0:3].copy(), out[3:7].copy()
            self._states[object_id] = FilterState(p_m, q_m, p_m.copy(), q_m.copy(), t_det, t_det, 1)
        elif code == 1:
            p, q = out[7:10].copy(), out[10:14].copy()
            self._states[object_id] = FilterState(p, q, p.copy(), q.copy(), t_det, t_det, st.detections + 1)
        else:
            self._states[object_id] = FilterState(out[7:10].copy(), out[10:14].copy(), st.published_position,
                                                  st.published_quaternion, t_det, st.t_updated, st.detections + 1)

    def reset(self) -> None:
        self._states.clear()
        self._published_cache.clear()

    @property
    def known(self) -> tuple[str, ...]:
        return tuple(sorted(self._states))

    def _published(self, object_id: str, s: FilterState) -> tuple[np.ndarray, np.ndarray]:
        """(T_W (4, 4), pose7 (7,)) of a state's published pose, computed once per published pose
        (the filter replaces the published arrays when the pose changes, never mutates them)."""
        c = self._published_cache.get(object_id)
        if c is None or c[0] is not s.published_quaternion or c[1] is not s.published_position:
            T, pose = np.empty((4, 4)), np.empty(7)
            if not _published_pose(s.published_quaternion, s.published_position, T, pose):  # the geometry functions name the fault
                T = G.transform(G.quat_to_matrix(s.published_quaternion), s.published_position)
                pose = G.matrix_to_pose7(T)
            c = self._published_cache[object_id] = (s.published_quaternion, s.published_position, T, pose)
        return c[2], c[3]

    def get(self, object_id: str) -> TrackedObject:
        if object_id not in self._states:
            raise ParameterError(f"object {object_id!r} has never been detected; known: {list(self.known)}")
        s = self._states[object_id]
        T, _ = self._published(object_id, s)
        return TrackedObject(object_id, T.copy(), s.t_detected, s.t_updated, s.detections)

    def objects(self) -> dict[str, TrackedObject]:
        return {k: self.get(k) for k in self.known}

    def is_fresh(self, object_id: str, t: float) -> bool:
        """Whether the object was detected within ``max_age`` before ``t``."""
        return object_id in self._states and t - self._states[object_id].t_detected <= self.config.max_age

    def age(self, object_id: str, t: float) -> float:
        """Seconds since the object's last detection (as ``get(object_id).age(t)``)."""
        if object_id not in self._states:
            raise ParameterError(f"object {object_id!r} has never been detected; known: {list(self.known)}")
        return t - self._states[object_id].t_detected

    def fresh_poses(self, t: float) -> dict[str, np.ndarray]:
        """``name -> (7,) pose`` of the fresh objects (the TaskSnapshot.object_poses format; new
        arrays, the caller may keep or change them)."""
        max_age = self.config.max_age
        out = {}
        for k in sorted(self._states):
            s = self._states[k]
            if t - s.t_detected <= max_age:
                out[k] = self._published(k, s)[1].copy()
        return out


class SimulatedDetector:
    """Tag detections from true poses in {W} (the simulator's), as the camera would see them.

    ``detect(true_poses, t)`` returns detections only when a frame is due (every
    ``1 / frame_rate`` s from the first call); objects whose tag projects outside the image
    (or behind the camera) are not seen; noise and drop-outs are drawn from ``rng``.
    """

    def __init__(
        self,
        camera: CameraConfig,
        rng: np.random.Generator,
        config: PerceptionConfig | None = None,
        tag_offsets: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        if not isinstance(rng, np.random.Generator):
            raise ParameterError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        self.camera = camera
        self.rng = rng
        self.config = config or PerceptionConfig()
        self._tag_offsets = _frozen_offsets(tag_offsets)
        self.T_CW = G.transform_inverse(camera.T_WC)
        self.K = camera.intrinsics
        self.period = 1.0 / camera.frame_rate
        self._L = np.diag(np.asarray(self.config.position_noise_std, dtype=float))  # Cholesky of the covariance
        self._sigma = np.ascontiguousarray(np.diag(self._L))  # its diagonal (L is diagonal)
        self._sigma_positive = bool(np.all(self._sigma > 0.0))
        self._next: float | None = None
        m = self.config.image_margin  # visible(): m <= u <= width - m and m <= v <= height - m
        self._image_box = (float(m), float(camera.width - m), float(m), float(camera.height - m))
        self._offsets: dict[tuple[str, ...], np.ndarray] = {}  # names -> their tag offsets (n, 4, 4)

    @property
    def tag_offsets(self) -> Mapping[str, np.ndarray]:
        """``T_object_tag`` per object (read-only: the detector caches stacks of them per name tuple)."""
        return self._tag_offsets

    def frame_due(self, t: float) -> bool:
        return self._next is None or t >= self._next - 1e-12

    def visible(self, T_W_tag: np.ndarray) -> bool:
        """Whether a tag at ``T_W_tag`` projects inside the image (minus the margin)."""
        T_CW = self.T_CW
        p = T_W_tag[:3, 3] @ T_CW[:3, :3].T + T_CW[:3, 3]  # G.transform_point
        if p[2] <= 1e-6:
            return False
        u, v, _ = self.K @ (p / p[2])
        m = self.config.image_margin
        return m <= u <= self.camera.width - m and m <= v <= self.camera.height - m

    def detect(self, true_poses: Mapping[str, np.ndarray], t: float) -> list[Detection]:
        """Noisy camera-frame detections of the visible objects, or [] between frames."""
        require_finite("t", t)
        if not self.frame_due(t):
            return []
        names = tuple(sorted(true_poses))
        stack = np.empty((len(names), 4, 4))
        for i, name in enumerate(names):
            stack[i] = _pose(true_poses[name], f"true_poses[{name}]")
        return self.detect_stack(names, stack, t)

    def detect_stack(self, names: tuple[str, ...], poses: np.ndarray, t: float) -> list[Detection]:
        """:meth:`detect` of objects ``names`` (sorted) at the true poses ``poses`` (n, 4, 4) in
        {W} (e.g. gathered straight from a simulator's arrays)."""
        seen, T_cam = self.detect_stack_arrays(names, poses, t)
        return [Detection(name, T_cam[j], t) for j, name in enumerate(seen)]

    def detect_stack_arrays(self, names: tuple[str, ...], poses: np.ndarray, t: float) -> tuple[list[str], np.ndarray]:
        """:meth:`detect_stack` as arrays: (the detected names, their noisy ``T_camera_tag``
        (k, 4, 4)) — what :meth:`PoseTracker.update_stack` takes; no detections between frames."""
        require_finite("t", t)
        if not self.frame_due(t):
            return [], np.empty((0, 4, 4))
        poses = np.ascontiguousarray(poses, dtype=float)
        n = len(names)
        if poses.shape != (n, 4, 4):
            raise ParameterError(f"poses must have shape ({n}, 4, 4) for {n} names, got {poses.shape}")
        offs = self._offsets.get(names)
        if offs is None:
            offs = self._offsets[names] = np.array([self._tag_offsets.get(name, _EYE4) for name in names]).reshape(n, 4, 4)
        faults, vis, tags = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64), np.empty((n, 4, 4))
        _tags_in_view(poses, offs, self.T_CW, self.K, *self._image_box, faults, vis, tags)
        # a bad pose raises before the frame clock advances or a random number is drawn: the
        # detector is left as it was
        for i, fault in enumerate(faults.tolist()):
            if fault:
                _pose(poses[i], f"true_poses[{names[i]}]")  # raises, naming the fault
        self._next = (t if self._next is None else self._next) + self.period
        while self._next <= t:  # caller skipped frames: resynchronise
            self._next += self.period
        found: list[str] = []
        kept = np.empty(n, dtype=np.int64)
        Z = np.empty((n, 6))  # the kept tags' draws
        rng = self.rng
        p_drop = self.config.dropout_probability
        for i, (name, seen) in enumerate(zip(names, vis.tolist())):
            if seen == 2:  # at an edge of the image or of the camera's front: the numpy test decides
                seen = self.visible(tags[i])
            if not seen:
                continue
            # draw noise for every visible tag before the drop-out decision: the random stream
            # does not depend on which tags are dropped. One draw of 6 normals (position, then
            # orientation) is the stream of two draws of 3: the Generator fills arrays one by one
            j = len(found)
            rng.standard_normal(out=Z[j])
            if rng.random() < p_drop:
                continue
            kept[j] = i
            found.append(name)
        k = len(found)
        # G.transform(T_C[:3, :3] @ exp_so3(dw), T_C[:3, 3] + dp), T_C = T_CW @ T_W_tag, dp = L z[0:3],
        # dw = w_std z[3:6] (compiled, bit for bit)
        T_cam = np.empty((k, 4, 4))
        w_std = self.config.orientation_noise_std
        if self._sigma_positive:
            _noisy_tag_poses_diag(self.T_CW, tags, kept[:k], Z[:k], self._sigma, w_std, T_cam)
        else:  # a zero standard deviation: numpy's product decides the sign of its zeros
            dps = np.array([self._L @ Z[j, 0:3] for j in range(k)]).reshape(k, 3)
            _noisy_tag_poses(self.T_CW, tags, kept[:k], dps, w_std * Z[:k, 3:6], T_cam)
        return found, T_cam


def default_perception(robot: RobotConfig | None, rng: np.random.Generator, config: PerceptionConfig | None = None) -> tuple[SimulatedDetector, PoseTracker]:
    """A detector and a tracker for the configured perception camera (same calibration)."""
    robot = robot or RobotConfig.default()
    config = config or PerceptionConfig.load()
    cam = robot.perception_camera
    return SimulatedDetector(cam, rng, config), PoseTracker(cam.T_WC, config)

