"""AprilTag perception for the hardware (thesis 3.4.1-3.4.2): camera images -> tag poses in the
camera frame -> object poses in {W}, behind the same interface as the simulator stand-in.

Pipeline (one call per camera image, clock-free: the caller passes the image time ``t``):

1. :class:`AprilTagDetector` finds and decodes tags with the AprilTag 3 library (the
   ``pupil-apriltags`` package of the ``hardware`` extra, imported only when a detector is
   made), re-locates the four corners from the black square's edges to ~0.02 px
   (:func:`refine_tag_corners`; the library's corners are ~0.1 px off, which for a 30 px tag
   is several mm of depth and up to tens of degrees of tilt), and estimates each tag's pose
   from its corners with our own planar PnP:
   IPPE (Collins & Bartoli 2014) gives the two candidate poses of the planar ambiguity, both
   are refined by Levenberg-Marquardt on the corner reprojection error, the better one is
   kept. Doing the pose ourselves allows a size per tag (large reference tags, small object
   tags), lens distortion, and the multi-tag camera fit of step 2 with the same code.
   Detections are rejected (and counted by reason) for a configured hamming distance,
   decision margin, apparent size or reprojection error, or an id nobody configured.
2. :func:`calibrate_camera` / :class:`AprilTagPerception`: the reference tags lying on the table
   at measured poses in {W} (3.4.2) give the camera pose ``T_WC`` by one PnP over all their
   corners (much better conditioned than a single tag). Without a given ``T_WC`` the first frame
   with enough reference tags initialises it; later frames re-estimate it and blend it in with a
   low-pass factor ("reference tags ... initialise and stabilise the workspace geometry").
3. Object tags become :class:`~teleonudge.plant.perception.Detection` records
   (``object_id`` = the configured object name, ``T_camera_tag``, ``t``) fed to a
   :class:`~teleonudge.plant.perception.PoseTracker` with the configured ``T_object_tag``
   offsets: the same low-pass filter, change thresholds, timestamps and freshness as the
   simulated detector, so downstream code cannot tell the two apart. A tag that is not seen
   (occluded, out of view, rejected) produces no detection: its object's pose goes stale; it
   never jumps to a guess.

Frames and conventions:

- **tag frame** (what ``T_camera_tag`` and ``T_object_tag`` refer to): origin at the tag's
  centre, z out of the printed face (its normal), x to the right and y to the top of the tag
  image as printed (row 0 is the top). The AprilTag library's own frame (y down, z into the
  tag) is this one turned by half a turn about x.
- **camera**: the OpenCV optical frame (z forward, x right, y down in the image), as
  :class:`~teleonudge.models.robot.CameraConfig`.
- **pixels**: continuous coordinates in which pixel ``(col, row)`` covers
  ``[col, col + 1) x [row, row + 1)``; the AprilTag library reports corners this way, a
  rendered image's optical axis passes through ``(width / 2, height / 2)``, and the tests'
  lateral errors of ~0.01 mm (a half-pixel slip would be ~0.6 mm) confirm the pairing. Intrinsics from
  an OpenCV calibration (pixel centres at integers) go through
  :meth:`CameraIntrinsics.from_opencv`, which adds the half pixel.
- **tag size**: the side of the black square (8 of the 10 cells of a tag36h11 tag; the
  outer cell is the white quiet zone).

Tag images for simulation: :data:`TAG36H11` holds the bit layout and the first 64 code words
of the tag36h11 family as data; :meth:`TagFamily.bitmap` draws a tag, and :class:`TagDecals`
puts textured tag cards on a scene's parts and the reference tags on its table
(``build_*_scene(..., tags=config.decals())`` in :mod:`teleonudge.plant.scenes`).
:class:`PerceptionRenderer` renders the overhead perception camera offscreen and returns the
matching intrinsics.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import types
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from teleonudge.models import geometry as G
from teleonudge.models.config import (
    ParameterError,
    build,
    load_toml,
    require_choice,
    require_finite,
    require_nonnegative,
    require_positive,
    require_range,
)
from teleonudge.models.robot import PERCEPTION_CAMERA, CameraConfig

from .perception import Detection, PerceptionConfig, PoseTracker

__all__ = [
    "TagFamily",
    "TAG36H11",
    "CameraIntrinsics",
    "DetectorSettings",
    "CalibrationSettings",
    "RenderSettings",
    "ObjectTag",
    "ReferenceTag",
    "AprilTagConfig",
    "TagPose",
    "TagObservation",
    "CameraCalibration",
    "FrameResult",
    "homography_dlt",
    "ippe_rotations",
    "planar_pose_candidates",
    "refine_pose",
    "estimate_tag_pose",
    "refine_tag_corners",
    "tag_corners",
    "calibrate_camera",
    "to_gray",
    "library_detector",
    "AprilTagDetector",
    "AprilTagPerception",
    "TagDecals",
    "PerceptionRenderer",
    "true_tag_poses",
    "TagError",
    "tag_error",
    "RenderedAccuracy",
    "rendered_accuracy",
    "HARDWARE_EXTRA_HINT",
]

HARDWARE_EXTRA_HINT = "install the 'hardware' extra: pip install 'teleonudge[hardware]' (it provides pupil-apriltags)"

# --------------------------------------------------------------------------------------------
# tag family data
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TagFamily:
    """Layout and code words of an AprilTag family (the fields of the C library's
    ``apriltag_family_t``). ``codes`` may be a prefix of the family: ``ncodes`` is the
    family's full size (valid ids for detection), ``len(codes)`` the ids we can draw."""

    name: str
    nbits: int
    width_at_border: int  # cells across the black border
    total_width: int  # cells across the tag including the white quiet zone
    min_hamming: int  # least Hamming distance between code words (under rotation)
    ncodes: int
    bit_x: tuple[int, ...]  # cell column of bit i inside the black border (MSB first)
    bit_y: tuple[int, ...]  # cell row of bit i
    codes: tuple[int, ...]

    @property
    def drawable(self) -> range:
        return range(len(self.codes))

    def check_id(self, tag_id: int, field: str) -> int:
        """``tag_id`` if it is an id of this family, else a ParameterError naming ``field``."""
        if isinstance(tag_id, bool) or not isinstance(tag_id, (int, np.integer)):
            raise ParameterError(f"{field} must be an integer tag id, got {tag_id!r}")
        if not 0 <= int(tag_id) < self.ncodes:
            raise ParameterError(f"{field} = {tag_id} is not a {self.name} tag id (0..{self.ncodes - 1})")
        return int(tag_id)

    def bitmap(self, tag_id: int) -> np.ndarray:
        """The tag as a ``(total_width, total_width)`` uint8 image (0 black, 255 white), row 0
        at the top: white quiet zone, black border, data cells; the same drawing as the C
        library's ``apriltag_to_image`` (bit i, MSB first, is white when set)."""
        self.check_id(tag_id, "tag id")
        if tag_id >= len(self.codes):
            raise ParameterError(
                f"tag id {tag_id}: only {self.name} ids 0..{len(self.codes) - 1} are included as data for drawing tags"
            )
        n, b = self.total_width, (self.total_width - self.width_at_border) // 2
        im = np.zeros((n, n), dtype=np.uint8)
        im[0, :] = im[-1, :] = im[:, 0] = im[:, -1] = 255  # quiet zone (b = 1 cell)
        code = self.codes[tag_id]
        for i in range(self.nbits):
            if (code >> (self.nbits - 1 - i)) & 1:
                im[self.bit_y[i] + b, self.bit_x[i] + b] = 255
        return im


#: tag36h11: bit layout and the first 64 code words, copied from ``tag36h11.c`` of the
#: AprilRobotics/apriltag library (BSD-2-Clause; the family of Olson 2011 / Wang & Olson 2016),
#: the same C code that the ``pupil-apriltags`` wheel compiles. tests/plant/test_apriltag.py
#: checks this transcription against the installed library's family record and decodes every
#: drawn tag with the library.
TAG36H11 = TagFamily(
    name="tag36h11",
    nbits=36,
    width_at_border=8,
    total_width=10,
    min_hamming=11,
    ncodes=587,
    bit_x=(1, 2, 3, 4, 5, 2, 3, 4, 3, 6, 6, 6, 6, 6, 5, 5, 5, 4, 6, 5, 4, 3, 2, 5, 4, 3, 4, 1, 1, 1, 1, 1, 2, 2, 2, 3),
    bit_y=(1, 1, 1, 1, 1, 2, 2, 2, 3, 1, 2, 3, 4, 5, 2, 3, 4, 3, 6, 6, 6, 6, 6, 5, 5, 5, 4, 6, 5, 4, 3, 2, 5, 4, 3, 4),
    codes=(
        0xD7E00984B, 0xDDA664CA7, 0xDC4A1C821, 0xE17B470E9,
        0xEF91D01B1, 0xF429CDD73, 0x05DA29225, 0x1106CBA43,
        0x223BED79D, 0x21F51213C, 0x33EB19CA6, 0x3F76EB0F8,
        0x469A97414, 0x45DCFE0B0, 0x4A6465F72, 0x51801DB96,
        0x5EB946B4E, 0x68A7CC2EC, 0x6F0BA2652, 0x78765559D,
        0x87B83D129, 0x86CC4A5C5, 0x8B64DF90F, 0x9C577B611,
        0xA3810F2F5, 0xAF4D75B83, 0xB59A03FEF, 0xBB1096F85,
        0xD1B92FC76, 0xD0DD509D2, 0xE2CFDA160, 0x2FF497C63,
        0x47240671B, 0x5047A2E55, 0x635CA87C7, 0x691254166,
        0x68F43D94A, 0x6EF24BDB6, 0x8CDD8F886, 0x9DE96B718,
        0xAFF6E5A8A, 0xBAE46F029, 0xD225B6D59, 0xDF8BA8C01,
        0xE3744A22F, 0xFBB59375D, 0x18A916828, 0x22F29C1BA,
        0x286887D58, 0x41392322E, 0x75D18ECD1, 0x87C302743,
        0x8C6317BA9, 0x9E40F36D7, 0xC0E5A806A, 0xCC78CB87C,
        0x12D2F2D01, 0x379F36A21, 0x6973F59AC, 0x7789EA9F4,
        0x8F1C73E84, 0x8DD287A20, 0x94A4EEE4C, 0xA455379B5,
    ),
)

FAMILIES: Mapping[str, TagFamily] = types.MappingProxyType({TAG36H11.name: TAG36H11})

# --------------------------------------------------------------------------------------------
# camera model
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole camera with OpenCV (Brown-Conrady) distortion ``(k1, k2, p1, p2, k3)``.

    ``fx, fy`` [px], principal point ``cx, cy`` [px] in continuous pixel coordinates (the
    module docstring), image ``width x height`` [px].
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise ParameterError(f"intrinsics.{name} must be a positive integer [px], got {v!r}")
        require_positive("intrinsics.fx", self.fx)
        require_positive("intrinsics.fy", self.fy)
        require_range("intrinsics.cx", self.cx, 0.0, float(self.width), lo_open=True, hi_open=True)
        require_range("intrinsics.cy", self.cy, 0.0, float(self.height), lo_open=True, hi_open=True)
        if len(self.distortion) != 5:
            raise ParameterError(f"intrinsics.distortion must be (k1, k2, p1, p2, k3), got {len(self.distortion)} values")
        for i, d in enumerate(self.distortion):
            require_range(f"intrinsics.distortion[{i}]", require_finite(f"intrinsics.distortion[{i}]", d), -10.0, 10.0)

    @classmethod
    def from_camera(cls, camera: CameraConfig, width: int | None = None, height: int | None = None) -> CameraIntrinsics:
        """The ideal (distortion-free) intrinsics of ``camera``, optionally at another image
        size with the same vertical field of view (how MuJoCo renders a camera)."""
        cam = dataclasses.replace(camera, width=width or camera.width, height=height or camera.height)
        K = cam.intrinsics
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(cam.width), int(cam.height))

    @classmethod
    def from_opencv(cls, K: np.ndarray, distortion: Sequence[float], width: int, height: int) -> CameraIntrinsics:
        """From an OpenCV calibration (3x3 ``K``, ``dist`` of 4, 5 or more coefficients of which
        the first five are used; pixel centres at integers, hence the +0.5)."""
        K = np.asarray(K, dtype=float)
        if K.shape != (3, 3):
            raise ParameterError(f"intrinsics K must be 3x3, got shape {K.shape}")
        d = [float(v) for v in distortion][:5]
        d += [0.0] * (5 - len(d))
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5, int(width), int(height), tuple(d))

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def camera_params(self) -> tuple[float, float, float, float]:
        """``(fx, fy, cx, cy)`` as the AprilTag library takes them."""
        return (self.fx, self.fy, self.cx, self.cy)

    @property
    def distorted(self) -> bool:
        return any(d != 0.0 for d in self.distortion)

    def _distort(self, xy: np.ndarray) -> np.ndarray:
        k1, k2, p1, p2, k3 = self.distortion
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def project(self, points_C: np.ndarray) -> np.ndarray:
        """Pixel coordinates (n, 2) of camera-frame points (n, 3) [m] (z > 0)."""
        P = np.atleast_2d(np.asarray(points_C, dtype=float))
        xy = P[:, :2] / P[:, 2:3]
        if self.distorted:
            xy = self._distort(xy)
        return np.stack([self.fx * xy[:, 0] + self.cx, self.fy * xy[:, 1] + self.cy], axis=1)

    def normalize(self, pixels: np.ndarray, iterations: int = 20) -> np.ndarray:
        """Undistorted normalised image coordinates (n, 2) of pixel coordinates (n, 2): the
        inverse of :meth:`project` up to depth (fixed-point inversion of the distortion, as
        OpenCV's ``undistortPoints``)."""
        px = np.atleast_2d(np.asarray(pixels, dtype=float))
        xd = np.stack([(px[:, 0] - self.cx) / self.fx, (px[:, 1] - self.cy) / self.fy], axis=1)
        if not self.distorted:
            return xd
        k1, k2, p1, p2, k3 = self.distortion
        xy = xd.copy()
        for _ in range(iterations):
            x, y = xy[:, 0], xy[:, 1]
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
            xy = np.stack([(xd[:, 0] - dx) / radial, (xd[:, 1] - dy) / radial], axis=1)
        return xy


# --------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DetectorSettings:
    """AprilTag library settings and the acceptance tests of a detection."""

    family: str = "tag36h11"
    quad_decimate: float = 1.0  # quads found on an image this many times smaller [-]; 1 = full resolution
    quad_sigma: float = 0.0  # Gaussian blur before quad search [px]
    refine_edges: bool = True
    decode_sharpening: float = 0.25  # [-]
    threads: int = 1  # library worker threads inside one call
    max_hamming: int = 1  # corrected bits accepted (tag36h11 code words differ in >= 11)
    min_decision_margin: float = 25.0  # mean |intensity - threshold| of the data cells [grey levels]
    min_side: float = 10.0  # [px] shortest quad side: smaller tags give unreliable poses
    max_reprojection_error: float = 1.0  # [px] RMS corner residual of the pose fit
    subpixel_corners: bool = True  # re-locate the corners from the edges (refine_tag_corners)
    min_edge_contrast: float = 20.0  # [grey levels] black/white contrast needed to refine
    max_corner_shift: float = 1.0  # [px] a refined corner further from the library's is not used

    def __post_init__(self) -> None:
        require_choice("detector.family", self.family, tuple(FAMILIES))
        require_range("detector.quad_decimate", self.quad_decimate, 1.0, 8.0)
        require_range("detector.quad_sigma", self.quad_sigma, 0.0, 5.0)
        require_range("detector.decode_sharpening", self.decode_sharpening, 0.0, 10.0)
        if not 1 <= self.threads <= 64:
            raise ParameterError(f"detector.threads = {self.threads} must be in [1, 64]")
        if not 0 <= self.max_hamming <= 2:  # the library corrects at most 2 bits (pupil-apriltags)
            raise ParameterError(f"detector.max_hamming = {self.max_hamming} must be in [0, 2]")
        require_nonnegative("detector.min_decision_margin", self.min_decision_margin)
        require_range("detector.min_side", self.min_side, 4.0, 1e4)
        require_positive("detector.max_reprojection_error", self.max_reprojection_error)
        require_nonnegative("detector.min_edge_contrast", self.min_edge_contrast)
        require_positive("detector.max_corner_shift", self.max_corner_shift)


@dataclasses.dataclass(frozen=True)
class CalibrationSettings:
    """Camera-to-{W} calibration from the reference tags (3.4.2)."""

    min_reference_tags: int = 2  # reference tags needed in a frame to estimate T_WC
    smoothing: float = 0.1  # per-frame blend of a new estimate into T_WC, [0, 1]; 0 = keep the first
    max_reprojection_error: float = 1.0  # [px] RMS over all reference corners of a frame's fit

    def __post_init__(self) -> None:
        if not 1 <= self.min_reference_tags <= 64:
            raise ParameterError(f"calibration.min_reference_tags = {self.min_reference_tags} must be in [1, 64]")
        require_range("calibration.smoothing", self.smoothing, 0.0, 1.0)
        require_positive("calibration.max_reprojection_error", self.max_reprojection_error)


@dataclasses.dataclass(frozen=True)
class RenderSettings:
    """How :class:`TagDecals` draws tags in a MuJoCo scene."""

    texels_per_cell: int = 16  # texture resolution: texels per tag cell
    card_thickness: float = 0.0005  # [m] the printed card under the tag face

    def __post_init__(self) -> None:
        if not 1 <= self.texels_per_cell <= 128:
            raise ParameterError(f"render.texels_per_cell = {self.texels_per_cell} must be in [1, 128]")
        require_range("render.card_thickness", self.card_thickness, 1e-5, 0.01)


def _check_vec(field: str, v: Sequence[float], n: int) -> None:
    if len(v) != n:
        raise ParameterError(f"{field} must have {n} values, got {len(v)}")
    for i, x in enumerate(v):
        require_finite(f"{field}[{i}]", x)


@dataclasses.dataclass(frozen=True)
class ObjectTag:
    """A tag on an object: its id, black-square side ``size`` [m] and pose in the object's
    frame (``xyz`` [m], URDF ``rpy`` [rad]); a face-up tag on top of a part is ``xyz = (0, 0,
    top)``, ``rpy = 0``."""

    id: int
    size: float
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        require_range("size", self.size, 0.005, 1.0)
        _check_vec("xyz", self.xyz, 3)
        _check_vec("rpy", self.rpy, 3)

    @property
    def T_object_tag(self) -> np.ndarray:
        return G.transform(G.rpy_to_matrix(self.rpy), self.xyz)


@dataclasses.dataclass(frozen=True)
class ReferenceTag:
    """A reference tag on the table: id, black-square side ``size`` [m] and its measured pose
    in {W} (``xyz`` [m] of the tag centre on its face, URDF ``rpy`` [rad])."""

    id: int
    size: float
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        require_range("size", self.size, 0.005, 1.0)
        _check_vec("xyz", self.xyz, 3)
        _check_vec("rpy", self.rpy, 3)

    @property
    def T_W_tag(self) -> np.ndarray:
        return G.transform(G.rpy_to_matrix(self.rpy), self.xyz)


@dataclasses.dataclass(frozen=True)
class AprilTagConfig:
    """Everything in configs/plant/apriltag.toml: detector, calibration, rendering, the
    reference tags on the table and the tag of each object (by object name)."""

    detector: DetectorSettings = DetectorSettings()
    calibration: CalibrationSettings = CalibrationSettings()
    render: RenderSettings = RenderSettings()
    reference_tags: tuple[ReferenceTag, ...] = ()
    objects: Mapping[str, ObjectTag] = dataclasses.field(default_factory=lambda: types.MappingProxyType({}))

    def __post_init__(self) -> None:
        fam = self.family
        object.__setattr__(self, "objects", types.MappingProxyType(dict(self.objects)))
        seen: dict[int, str] = {}
        for i, r in enumerate(self.reference_tags):
            where = f"reference_tags[{i}].id"
            fam.check_id(r.id, where)
            if r.id in seen:
                raise ParameterError(f"{where} = {r.id} is used twice (also by {seen[r.id]})")
            seen[r.id] = f"reference_tags[{i}]"
        for name, o in self.objects.items():
            where = f"objects.{name}.id"
            fam.check_id(o.id, where)
            if o.id in seen:
                raise ParameterError(f"{where} = {o.id} is used twice (also by {seen[o.id]})")
            seen[o.id] = f"objects.{name}"

    @property
    def family(self) -> TagFamily:
        return FAMILIES[self.detector.family]

    @classmethod
    def load(cls, source: str | Path = "plant/apriltag") -> AprilTagConfig:
        """From a TOML file or packaged name (default configs/plant/apriltag.toml)."""
        return build(cls, load_toml(source), str(source))

    # -- lookups -------------------------------------------------------------------------------

    @property
    def reference_by_id(self) -> Mapping[int, ReferenceTag]:
        return types.MappingProxyType({r.id: r for r in self.reference_tags})

    @property
    def object_by_id(self) -> Mapping[int, str]:
        return types.MappingProxyType({o.id: n for n, o in self.objects.items()})

    def tag_size(self, tag_id: int) -> float:
        """Black-square side [m] of a configured tag."""
        refs = self.reference_by_id
        if tag_id in refs:
            return refs[tag_id].size
        names = self.object_by_id
        if tag_id in names:
            return self.objects[names[tag_id]].size
        raise ParameterError(f"tag id {tag_id} is not configured; reference ids {sorted(refs)}, object ids {sorted(names)}")

    def tag_offsets(self) -> dict[str, np.ndarray]:
        """``object -> T_object_tag`` for :class:`~teleonudge.plant.perception.PoseTracker`
        (and the simulated detector)."""
        return {n: o.T_object_tag for n, o in self.objects.items()}

    def decals(self, objects: Iterable[str] | None = None, references: bool = True) -> TagDecals:
        """Tag cards for a MuJoCo scene: the reference tags (if ``references``) and the tags of
        ``objects`` (default: every configured object that the scene has)."""
        return TagDecals(self, None if objects is None else tuple(objects), references)


# --------------------------------------------------------------------------------------------
# planar pose estimation (functional core)
# --------------------------------------------------------------------------------------------


def tag_corners(size: float) -> np.ndarray:
    """The tag's corners (4, 3) in the tag frame, in the AprilTag library's corner order
    (``detection.corners``: counter-clockwise in the image, starting bottom left of the upright
    tag): (-s, -s), (s, -s), (s, s), (-s, s) with ``s = size / 2``, z = 0."""
    s = 0.5 * size
    return np.array([[-s, -s, 0.0], [s, -s, 0.0], [s, s, 0.0], [-s, s, 0.0]])


def _normalizing_transform(p: np.ndarray) -> np.ndarray:
    c = p.mean(axis=0)
    d = np.sqrt(((p - c) ** 2).sum(axis=1)).mean()
    s = math.sqrt(2.0) / d if d > 0 else 1.0
    return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])


def homography_dlt(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Homography H (3x3, ``H[2, 2] = 1``) with ``dst ~ H [src; 1]`` from n >= 4 point pairs
    (n, 2), by the normalised direct linear transform (Hartley & Zisserman, alg. 4.2)."""
    src = np.asarray(src, dtype=float)
    dst = np.asarray(dst, dtype=float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 2 or src.shape[0] < 4:
        raise ParameterError(f"homography needs matching (n >= 4, 2) point arrays, got {src.shape} and {dst.shape}")
    Ts, Td = _normalizing_transform(src), _normalizing_transform(dst)
    s = src @ Ts[:2, :2].T + Ts[:2, 2]
    d = dst @ Td[:2, :2].T + Td[:2, 2]
    n = len(s)
    A = np.zeros((2 * n, 9))
    for i, ((x, y), (u, v)) in enumerate(zip(s, d)):
        A[2 * i] = [-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u]
        A[2 * i + 1] = [0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v]
    Hn = np.linalg.svd(A)[2][-1].reshape(3, 3)
    H = np.linalg.solve(Td, Hn @ Ts)
    if abs(H[2, 2]) < 1e-12:
        raise ParameterError("degenerate homography (the plane's origin maps to infinity)")
    return H / H[2, 2]


def _rotation_z_to(v: np.ndarray) -> np.ndarray:
    """Smallest rotation taking (0, 0, 1) onto the direction of ``v``."""
    t = v / np.linalg.norm(v)
    axis = np.array([-t[1], t[0], 0.0])  # z x t
    s = np.linalg.norm(axis)
    if s < 1e-15:
        return np.eye(3)
    return G.exp_so3(axis / s * math.atan2(s, t[2]))


def ippe_rotations(H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two plane-to-camera rotations of IPPE (Collins & Bartoli, "Infinitesimal plane-based
    pose estimation", IJCV 2014, sec. 4; the formulas of OpenCV's ``IPPE::computeRotations``)
    from a homography H from plane coordinates centred on the tag (metres) to normalised image
    coordinates, ``H[2, 2] = 1``."""
    p, q = H[0, 2], H[1, 2]  # image of the plane's origin
    J = np.array([[H[0, 0] - H[2, 0] * p, H[0, 1] - H[2, 1] * p], [H[1, 0] - H[2, 0] * q, H[1, 1] - H[2, 1] * q]])
    Rv = _rotation_z_to(np.array([p, q, 1.0]))
    B = np.array([[1.0, 0.0, -p], [0.0, 1.0, -q]]) @ Rv[:, :2]
    A = np.linalg.solve(B, J)
    gamma = np.linalg.svd(A, compute_uv=False)[0]  # largest singular value
    if not np.isfinite(gamma) or gamma < 1e-12:
        raise np.linalg.LinAlgError("degenerate homography Jacobian")
    Rt = A / gamma
    b0 = math.sqrt(max(0.0, 1.0 - Rt[0, 0] ** 2 - Rt[1, 0] ** 2))
    b1 = math.sqrt(max(0.0, 1.0 - Rt[0, 1] ** 2 - Rt[1, 1] ** 2))
    if -(Rt[0, 0] * Rt[0, 1] + Rt[1, 0] * Rt[1, 1]) < 0.0:  # columns must be orthogonal
        b1 = -b1
    out = []
    for sign in (1.0, -1.0):
        c0 = np.array([Rt[0, 0], Rt[1, 0], sign * b0])
        c1 = np.array([Rt[0, 1], Rt[1, 1], sign * b1])
        out.append(Rv @ np.column_stack([c0, c1, np.cross(c0, c1)]))
    return out[0], out[1]


def _translation_given_rotation(R: np.ndarray, X: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Least-squares t with ``(R X_i + t)_xy = uv_i (R X_i + t)_z`` (linear in t)."""
    RX = X @ R.T
    n = len(X)
    A = np.zeros((2 * n, 3))
    b = np.zeros(2 * n)
    A[0::2, 0] = 1.0
    A[0::2, 2] = -uv[:, 0]
    A[1::2, 1] = 1.0
    A[1::2, 2] = -uv[:, 1]
    b[0::2] = uv[:, 0] * RX[:, 2] - RX[:, 0]
    b[1::2] = uv[:, 1] * RX[:, 2] - RX[:, 1]
    return np.linalg.lstsq(A, b, rcond=None)[0]


def planar_pose_candidates(points_plane: np.ndarray, uv: np.ndarray) -> list[np.ndarray]:
    """The two IPPE poses ``T_camera_plane`` (4x4) of coplanar points ``points_plane`` (n, 3)
    with z = 0, centred on the plane origin, seen at undistorted normalised coordinates ``uv``
    (n, 2). Candidates with the plane origin behind the camera are dropped; a degenerate
    point set (e.g. a self-intersecting quad) gives none."""
    try:
        H = homography_dlt(points_plane[:, :2], uv)
        rotations = ippe_rotations(H)
    except (ParameterError, np.linalg.LinAlgError):
        return []
    out = []
    for R in rotations:
        if not np.isfinite(R).all():
            continue
        t = _translation_given_rotation(R, points_plane, uv)
        if np.isfinite(t).all() and t[2] > 0.0:
            out.append(G.transform(R, t))
    return out


def _reprojection(R: np.ndarray, t: np.ndarray, X: np.ndarray, uv: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-scaled residuals (2n,) of points X seen at normalised uv, and the points in the camera."""
    P = X @ R.T + t
    return ((P[:, :2] / P[:, 2:3] - uv) * f).ravel(), P


def refine_pose(T: np.ndarray, X: np.ndarray, uv: np.ndarray, fx: float, fy: float, iterations: int = 30) -> tuple[np.ndarray, float]:
    """Levenberg-Marquardt on the reprojection error of points ``X`` (n, 3) in the object frame
    against undistorted normalised observations ``uv`` (n, 2), residuals scaled to pixels by
    ``fx, fy``. Steps ``(v, w)`` act on the right, ``R <- R exp(w)``, ``t <- t + R v`` (the same
    first-order model as ``T exp(xi)``). Returns (T, RMS error [px] per point)."""
    R, t = T[:3, :3].copy(), T[:3, 3].copy()
    f = np.array([fx, fy])
    n = len(X)
    r, P = _reprojection(R, t, X, uv, f)
    if (P[:, 2] <= 0).any():
        return T, math.inf
    cost = float(r @ r)
    lam = 1e-3
    for _ in range(iterations):
        iz = 1.0 / P[:, 2]
        DR = np.empty((n, 2, 3))  # d(pixel residual)/dP @ R = d residual / d v
        DR[:, 0, :] = fx * (R[0][None, :] * iz[:, None] - (P[:, 0] * iz * iz)[:, None] * R[2][None, :])
        DR[:, 1, :] = fy * (R[1][None, :] * iz[:, None] - (P[:, 1] * iz * iz)[:, None] * R[2][None, :])
        # d residual / d w = -a^T [X]x = (X x a)^T for each row a of DR
        x0, x1, x2 = X[:, 0:1], X[:, 1:2], X[:, 2:3]  # (n, 1) against DR rows (n, 2)
        a0, a1, a2 = DR[:, :, 0], DR[:, :, 1], DR[:, :, 2]
        Jw = np.stack([x1 * a2 - x2 * a1, x2 * a0 - x0 * a2, x0 * a1 - x1 * a0], axis=2)
        J = np.concatenate([DR, Jw], axis=2).reshape(2 * n, 6)
        JtJ, g = J.T @ J, J.T @ r
        improved = False
        cost_before = cost
        step = np.zeros(6)
        for _ in range(10):
            step = np.linalg.solve(JtJ + lam * np.diag(np.diag(JtJ) + 1e-12), -g)
            if np.abs(step).max() < 1e-7:  # [m, rad]: converged (0.1 um / 0.1 urad)
                break
            R_new, t_new = R @ G.exp_so3(step[3:]), t + R @ step[:3]
            r_new, P_new = _reprojection(R_new, t_new, X, uv, f)
            c_new = float(r_new @ r_new)
            if (P_new[:, 2] > 0).all() and c_new <= cost:
                R, t, r, P, cost = R_new, t_new, r_new, P_new, c_new
                lam = max(lam / 10.0, 1e-9)
                improved = True
                break
            lam *= 10.0
        if not improved or np.abs(step).max() < 1e-7 or cost_before - cost <= 1e-6 * cost_before:
            break
    return G.transform(R, t), math.sqrt(cost / n)


@dataclasses.dataclass(frozen=True)
class TagPose:
    """A tag's pose in the camera frame with its fit quality: ``error_px`` is the RMS corner
    reprojection error of the chosen pose, ``alternative_error_px`` that of the other branch of
    the planar ambiguity (inf if it had none); their ratio near 1 means the tag's tilt is
    poorly determined."""

    T_camera_tag: np.ndarray
    error_px: float
    alternative_error_px: float

    @property
    def ambiguity(self) -> float:
        """``error / alternative_error`` in [0, 1]; 1 = both branches fit equally well."""
        if not math.isfinite(self.alternative_error_px) or self.alternative_error_px <= 0.0:
            return 0.0
        return min(1.0, self.error_px / self.alternative_error_px)


def estimate_tag_pose(corners_px: np.ndarray, size: float, intrinsics: CameraIntrinsics) -> TagPose | None:
    """Pose ``T_camera_tag`` of a square tag of side ``size`` [m] from its four corners (4, 2)
    [px] in the library's order (:func:`tag_corners`): both IPPE branches refined, the better
    kept. None when no branch puts the tag in front of the camera."""
    corners_px = np.asarray(corners_px, dtype=float)
    if corners_px.shape != (4, 2) or not np.isfinite(corners_px).all():
        raise ParameterError(f"tag corners must be a finite (4, 2) array [px], got shape {corners_px.shape}")
    X = tag_corners(size)
    uv = intrinsics.normalize(corners_px)
    fits = []
    for T0 in planar_pose_candidates(X, uv):
        T, err = refine_pose(T0, X, uv, intrinsics.fx, intrinsics.fy)
        if math.isfinite(err):
            fits.append((err, T))
    if not fits:
        return None
    fits.sort(key=lambda f: f[0])
    alt = fits[1][0] if len(fits) > 1 else math.inf
    return TagPose(fits[0][1], fits[0][0], alt)


# --------------------------------------------------------------------------------------------
# sub-pixel corners
# --------------------------------------------------------------------------------------------


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``img`` (float, (H, W)) at continuous pixel coordinates (pixel
    centres at +0.5); callers keep the points at least one pixel inside the image."""
    u, v = x - 0.5, y - 0.5
    i0, j0 = np.floor(u).astype(int), np.floor(v).astype(int)
    a, b = u - i0, v - j0
    return (
        img[j0, i0] * (1 - a) * (1 - b)
        + img[j0, i0 + 1] * a * (1 - b)
        + img[j0 + 1, i0] * (1 - a) * b
        + img[j0 + 1, i0 + 1] * a * b
    )


def refine_tag_corners(
    gray: np.ndarray,
    corners: np.ndarray,
    border_cells: int = 8,
    min_contrast: float = 20.0,
    iterations: int = 2,
    step: float = 0.05,
    spacing: float = 0.5,
) -> np.ndarray | None:
    """Sub-pixel corners of a tag's black square from the image edges (4, 2) [px], or None.

    Each side's edge is located at points along it (the middle 76 %, every ``spacing`` px, at
    most 200) by the integral edge estimator: across the edge, over +-half a cell in steps of
    about ``step`` px (black border inside, white quiet zone outside),
    ``e = h - integral of (I - I_black) / (I_white - I_black)``, which is unbiased for a
    symmetric blur narrower than half a cell; a line is fitted to the edge points (total least
    squares) and adjacent lines are intersected. The library's corners are the start;
    ``border_cells`` cells span the black square. None when a side has less than
    ``min_contrast`` grey levels between black and white or the window leaves the image (then
    keep the library's corners). The four sides are processed together (one sampling call).
    """
    img = np.asarray(gray)  # sampled with float weights: no float copy of the whole image
    H, W = img.shape
    c = np.asarray(corners, dtype=float).copy()
    if c.shape != (4, 2) or not np.isfinite(c).all():
        return None
    for _ in range(iterations):
        if c[:, 0].min() < 1.0 or c[:, 1].min() < 1.0 or c[:, 0].max() > W - 1.0 or c[:, 1].max() > H - 1.0:
            return None  # (also bounds the work: every side is shorter than the image diagonal)
        p, q = c, np.roll(c, -1, axis=0)  # side i runs from corner i to corner i + 1
        L = np.linalg.norm(q - p, axis=1)  # (4,)
        if L.min() < 4.0:
            return None
        d = (q - p) / L[:, None]
        n = np.column_stack([d[:, 1], -d[:, 0]])
        outward = np.einsum("ij,ij->i", n, 0.5 * (p + q) - c.mean(axis=0)) >= 0.0
        n[~outward] *= -1.0
        h = 0.5 * L / border_cells  # (4,) half a cell
        ns = int(min(200, max(4, math.ceil(0.76 * L.max() / spacing))))
        nr = int(min(200, max(8, math.ceil(2.0 * h.max() / step) + 1)))
        sv = np.linspace(0.12, 0.88, ns)
        base = p[:, None, :] + sv[None, :, None] * (q - p)[:, None, :]  # (4, ns, 2)
        r = np.linspace(-1.0, 1.0, nr)[None, :] * h[:, None]  # (4, nr)
        X = base[:, :, None, 0] + r[:, None, :] * n[:, None, None, 0]  # (4, ns, nr)
        Y = base[:, :, None, 1] + r[:, None, :] * n[:, None, None, 1]
        if X.min() < 1.0 or Y.min() < 1.0 or X.max() > W - 1.0 or Y.max() > H - 1.0:
            return None
        prof = _bilinear(img, X, Y)
        black = np.median(prof[:, :, 0], axis=1)[:, None, None]  # (4, 1, 1)
        white = np.median(prof[:, :, -1], axis=1)[:, None, None]
        if (white - black).min() < min_contrast:
            return None
        f = (prof - black) / (white - black)
        dr = (r[:, 1] - r[:, 0])[:, None]  # (4, 1)
        area = 0.5 * (f[:, :, 1:] + f[:, :, :-1]).sum(axis=2) * dr  # (4, ns)
        edge = base + (h[:, None] - area)[:, :, None] * n[:, None, :]  # (4, ns, 2)
        m = edge.mean(axis=1)  # (4, 2)
        e0 = edge - m[:, None, :]
        cxx, cyy, cxy = (e0[:, :, 0] ** 2).sum(1), (e0[:, :, 1] ** 2).sum(1), (e0[:, :, 0] * e0[:, :, 1]).sum(1)
        angle = 0.5 * np.arctan2(2.0 * cxy, cxx - cyy)  # principal axis of each side's scatter
        normals = np.column_stack([np.sin(angle), -np.cos(angle)])
        offsets = np.einsum("ij,ij->i", normals, m)
        new = []
        for i in range(4):  # corner i joins side i - 1 and side i
            A = np.array([normals[i - 1], normals[i]])
            if abs(np.linalg.det(A)) < 1e-9:
                return None
            new.append(np.linalg.solve(A, np.array([offsets[i - 1], offsets[i]])))
        c = np.array(new)
    return c


# --------------------------------------------------------------------------------------------
# observations and calibration
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TagObservation:
    """One accepted tag in one image: id, role (``"reference"`` or ``"object"``), ``name``
    (object name, or ``"reference_<id>"``), corners (4, 2) [px] in the library's order, the
    library's hamming distance and decision margin, and the pose fit."""

    tag_id: int
    role: str
    name: str
    size: float
    corners: np.ndarray
    hamming: int
    decision_margin: float
    pose: TagPose

    @property
    def T_camera_tag(self) -> np.ndarray:
        return self.pose.T_camera_tag


@dataclasses.dataclass(frozen=True)
class CameraCalibration:
    """Camera pose ``T_WC`` in {W} fitted to reference-tag corners: RMS reprojection error
    [px], the reference ids used and the number of frames."""

    T_WC: np.ndarray
    error_px: float
    reference_ids: tuple[int, ...]
    frames: int


def _reference_points(obs: Iterable[TagObservation], refs: Mapping[int, ReferenceTag]) -> tuple[np.ndarray, np.ndarray, list[TagObservation]]:
    X, px, used = [], [], []
    for o in obs:
        r = refs.get(o.tag_id)
        if r is None:
            continue
        X.append(G.transform_point(r.T_W_tag, tag_corners(r.size)))
        px.append(o.corners)
        used.append(o)
    if not used:
        return np.zeros((0, 3)), np.zeros((0, 2)), used
    return np.concatenate(X), np.concatenate(px), used


def calibrate_camera(
    frames: Sequence[Sequence[TagObservation]],
    config: AprilTagConfig,
    intrinsics: CameraIntrinsics,
    T_WC_guess: np.ndarray | None = None,
) -> CameraCalibration | None:
    """Camera pose in {W} from the reference tags seen in ``frames`` (a static camera): one
    PnP over every reference corner of every frame, started from the best-fitting single tag
    chained with its configured pose (``T_WC = T_W_ref inv(T_C_ref)``) or from ``T_WC_guess``.
    None when fewer than ``calibration.min_reference_tags`` distinct reference tags were seen."""
    refs = config.reference_by_id
    Xs, pxs, used = [], [], []
    for f in frames:
        X, px, u = _reference_points(f, refs)
        if u:
            Xs.append(X)
            pxs.append(px)
            used.extend(u)
    ids = tuple(sorted({o.tag_id for o in used}))
    if len(ids) < config.calibration.min_reference_tags:
        return None
    X, px = np.concatenate(Xs), np.concatenate(pxs)
    uv = intrinsics.normalize(px)
    if T_WC_guess is not None:
        T_CW0 = G.transform_inverse(_checked_pose(T_WC_guess, "T_WC_guess"))
    else:
        best = min(used, key=lambda o: o.pose.error_px / max(o.size, 1e-9))
        T_CW0 = best.T_camera_tag @ G.transform_inverse(refs[best.tag_id].T_W_tag)
    T_CW, err = refine_pose(T_CW0, X, uv, intrinsics.fx, intrinsics.fy, iterations=50)
    if not math.isfinite(err):
        return None
    return CameraCalibration(G.transform_inverse(T_CW), err, ids, len(frames))


def _checked_pose(T: Any, field: str) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ParameterError(f"{field} must be a finite 4x4 homogeneous matrix, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise ParameterError(f"{field} rotation is not orthonormal")
    return T


def _blend(T_a: np.ndarray, T_b: np.ndarray, fraction: float) -> np.ndarray:
    """Low-pass step from ``T_a`` towards ``T_b``: linear in position, slerp in orientation."""
    p = T_a[:3, 3] + fraction * (T_b[:3, 3] - T_a[:3, 3])
    q = G.quat_slerp(G.matrix_to_quat(T_a[:3, :3]), G.matrix_to_quat(T_b[:3, :3]), fraction)
    return G.transform(G.quat_to_matrix(q), p)


# --------------------------------------------------------------------------------------------
# images and the detector
# --------------------------------------------------------------------------------------------


def to_gray(image: Any, intrinsics: CameraIntrinsics) -> np.ndarray:
    """A C-contiguous uint8 grey image from an (H, W) grey or (H, W, 3) RGB uint8 image whose
    size matches ``intrinsics``; ITU-R BT.601 luma, integer arithmetic."""
    if not isinstance(image, np.ndarray):
        raise ParameterError(f"image must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ParameterError(f"image dtype must be uint8, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 3:
        rgb = image.astype(np.uint16)
        gray = ((77 * rgb[..., 0] + 150 * rgb[..., 1] + 29 * rgb[..., 2] + 128) >> 8).astype(np.uint8)
    elif image.ndim == 2:
        gray = image
    else:
        raise ParameterError(f"image must be (height, width) grey or (height, width, 3) RGB, got shape {image.shape}")
    if gray.shape != (intrinsics.height, intrinsics.width):
        raise ParameterError(
            f"image shape {image.shape[:2]} (height, width) does not match the intrinsics "
            f"({intrinsics.height}, {intrinsics.width})"
        )
    return np.ascontiguousarray(gray)


def _import_apriltags() -> Any:
    try:
        import pupil_apriltags
    except ImportError as exc:
        raise ImportError(f"AprilTag detection needs the pupil-apriltags package: {HARDWARE_EXTRA_HINT}") from exc
    return pupil_apriltags


def _detach_families(backend: Any) -> None:
    """``apriltag_detector_clear_families`` on a pupil-apriltags detector: afterwards its own
    destructor order is harmless (see :func:`library_detector`)."""
    libc, ptr = getattr(backend, "libc", None), getattr(backend, "tag_detector_ptr", None)
    if libc is None or not ptr:
        return
    libc.apriltag_detector_clear_families.restype = None
    libc.apriltag_detector_clear_families(ptr)


_SAFE_DETECTOR: list[type] = []  # the patched Detector class, made on first use


def library_detector(settings: DetectorSettings | None = None) -> Any:
    """A ``pupil_apriltags.Detector`` for ``settings`` with two defects of pupil-apriltags
    1.0.4 worked around:

    - its ``Detector.__del__`` frees the tag family before the detector, whose destructor then
      writes into the freed family (a heap use-after-free, found with valgrind; the process
      aborts later at random, e.g. "malloc(): mismatching next->prev_size"): the subclass
      detaches the families first;
    - it stores ``int(decode_sharpening)`` (0 for the default 0.25): the C field is set to the
      configured value.
    """
    s = settings or DetectorSettings()
    pa = _import_apriltags()
    if not _SAFE_DETECTOR:

        class SafeDetector(pa.Detector):
            def __del__(self) -> None:
                _detach_families(self)
                super().__del__()

        _SAFE_DETECTOR.append(SafeDetector)
    det = _SAFE_DETECTOR[0](
        families=s.family,
        nthreads=s.threads,
        quad_decimate=s.quad_decimate,
        quad_sigma=s.quad_sigma,
        refine_edges=int(s.refine_edges),
        decode_sharpening=s.decode_sharpening,
    )
    det.tag_detector_ptr.contents.decode_sharpening = float(s.decode_sharpening)
    return det


class AprilTagDetector:
    """Tags in an image -> accepted :class:`TagObservation` records and object
    :class:`~teleonudge.plant.perception.Detection` records.

    ``rejected`` counts the tags not passed on, by reason: ``duplicate_id`` (an id seen more
    than once in an image), ``unknown_id``, ``hamming``, ``decision_margin``, ``small``,
    ``no_pose``, ``reprojection``. ``backend``: the tag finder,
    by default :func:`library_detector`; any object whose ``detect(gray)`` returns records with
    ``tag_id``, ``hamming``, ``decision_margin`` and ``corners`` (the pupil-apriltags fields).
    """

    def __init__(self, config: AprilTagConfig, intrinsics: CameraIntrinsics, backend: Any = None) -> None:
        if not isinstance(config, AprilTagConfig):
            raise ParameterError(f"config must be an AprilTagConfig, got {type(config).__name__}")
        if not isinstance(intrinsics, CameraIntrinsics):
            raise ParameterError(f"intrinsics must be CameraIntrinsics, got {type(intrinsics).__name__}")
        self.config = config
        self.intrinsics = intrinsics
        self._refs = config.reference_by_id
        self._names = config.object_by_id
        self.rejected: collections.Counter[str] = collections.Counter()
        self.refine_fallbacks = 0  # tags kept with the library's corners (refinement not usable)
        if backend is None:
            backend = library_detector(config.detector)
        self._backend = backend

    def observe(self, image: np.ndarray) -> list[TagObservation]:
        """Every accepted configured tag in ``image`` (sorted by id) with its camera-frame pose."""
        gray = to_gray(image, self.intrinsics)
        s = self.config.detector
        out = []
        found = list(self._backend.detect(gray))
        counts = collections.Counter(int(d.tag_id) for d in found)
        for d in found:
            tid = int(d.tag_id)
            if counts[tid] > 1:  # a tag seen twice: a copy or a false decode, cannot tell which
                self.rejected["duplicate_id"] += 1
                continue
            if tid in self._refs:
                role, name, size = "reference", f"reference_{tid}", self._refs[tid].size
            elif tid in self._names:
                role, name = "object", self._names[tid]
                size = self.config.objects[name].size
            else:
                self.rejected["unknown_id"] += 1
                continue
            if d.hamming > s.max_hamming:
                self.rejected["hamming"] += 1
                continue
            if d.decision_margin < s.min_decision_margin:
                self.rejected["decision_margin"] += 1
                continue
            corners = np.asarray(d.corners, dtype=float).reshape(4, 2)
            if np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1).min() < s.min_side:
                self.rejected["small"] += 1
                continue
            if s.subpixel_corners:
                refined = refine_tag_corners(gray, corners, self.config.family.width_at_border, s.min_edge_contrast)
                if refined is not None and np.linalg.norm(refined - corners, axis=1).max() <= s.max_corner_shift:
                    corners = refined
                else:
                    self.refine_fallbacks += 1
            pose = estimate_tag_pose(corners, size, self.intrinsics)
            if pose is None:
                self.rejected["no_pose"] += 1
                continue
            if pose.error_px > s.max_reprojection_error:
                self.rejected["reprojection"] += 1
                continue
            out.append(TagObservation(tid, role, name, size, corners, int(d.hamming), float(d.decision_margin), pose))
        out.sort(key=lambda o: o.tag_id)
        return out

    @staticmethod
    def detections(observations: Iterable[TagObservation], t: float) -> list[Detection]:
        """The object observations as tracker detections at time ``t`` [s]."""
        return [Detection(o.name, o.T_camera_tag, t) for o in observations if o.role == "object"]

    def detect(self, image: np.ndarray, t: float) -> list[Detection]:
        """Object-tag detections of ``image`` taken at time ``t`` [s] (the interface of
        :meth:`~teleonudge.plant.perception.SimulatedDetector.detect`)."""
        require_finite("t", t)
        return self.detections(self.observe(image), t)


@dataclasses.dataclass(frozen=True)
class FrameResult:
    """What one image gave: the accepted observations, the detections passed to the tracker,
    this frame's camera fit (None without enough reference tags) and ``T_WC`` after the
    frame (None while uncalibrated)."""

    t: float
    observations: tuple[TagObservation, ...]
    detections: tuple[Detection, ...]
    frame_calibration: CameraCalibration | None
    T_WC: np.ndarray | None


class AprilTagPerception:
    """The perception module of the central controller (3.4): images in, filtered object poses
    in {W} out through :attr:`tracker` (a :class:`~teleonudge.plant.perception.PoseTracker`).

    ``T_WC``: the camera pose from an offline calibration; None = take it from the reference
    tags of the first frame that shows ``calibration.min_reference_tags`` of them (object tags
    of earlier frames are dropped and counted as ``rejected["uncalibrated"]``). Each later frame
    with enough reference tags re-fits the camera and moves ``T_WC`` towards it by
    ``calibration.smoothing`` (frames whose fit is worse than
    ``calibration.max_reprojection_error`` are skipped and counted).
    """

    def __init__(
        self,
        config: AprilTagConfig,
        intrinsics: CameraIntrinsics,
        perception: PerceptionConfig | None = None,
        T_WC: np.ndarray | None = None,
        detector: AprilTagDetector | None = None,
    ) -> None:
        if detector is not None and (detector.config != config or detector.intrinsics != intrinsics):
            raise ParameterError("detector was made with another config or intrinsics than the ones given")
        self.config = config
        self.detector = detector or AprilTagDetector(config, intrinsics)
        self.intrinsics = self.detector.intrinsics
        self._T_WC = None if T_WC is None else _checked_pose(T_WC, "T_WC").copy()
        # the tracker needs a camera pose at construction; until calibrated nothing reaches it
        self.tracker = PoseTracker(np.eye(4) if self._T_WC is None else self._T_WC, perception, config.tag_offsets())
        self.rejected: collections.Counter[str] = collections.Counter()
        self.calibration: CameraCalibration | None = None  # the latest accepted frame fit

    @property
    def calibrated(self) -> bool:
        return self._T_WC is not None

    @property
    def T_WC(self) -> np.ndarray | None:
        return None if self._T_WC is None else self._T_WC.copy()

    def update(self, image: np.ndarray, t: float) -> FrameResult:
        """Process one camera image taken at time ``t`` [s]."""
        require_finite("t", t)
        obs = self.detector.observe(image)
        cal = calibrate_camera([obs], self.config, self.intrinsics, self._T_WC)
        if cal is not None and cal.error_px > self.config.calibration.max_reprojection_error:
            self.rejected["calibration_fit"] += 1
            cal = None
        if cal is not None:
            self.calibration = cal
            if self._T_WC is None:
                self._T_WC = cal.T_WC
            elif self.config.calibration.smoothing > 0.0:
                self._T_WC = _blend(self._T_WC, cal.T_WC, self.config.calibration.smoothing)
            self.tracker.T_WC = self._T_WC.copy()
        dets = self.detector.detections(obs, t)
        if self._T_WC is None:
            self.rejected["uncalibrated"] += len(dets)
            dets = []
        self.tracker.update(dets)
        return FrameResult(float(t), tuple(obs), tuple(dets), cal, self.T_WC)


# --------------------------------------------------------------------------------------------
# simulation: tag cards in MuJoCo scenes, offscreen rendering, ground truth
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TagDecals:
    """Textured tag cards for a MuJoCo scene (``build_*_scene(..., tags=...)``): each card is a
    thin visual-only box (no contacts; the parts' inertia is explicit, so no mass) whose top
    face is the tag plane at the configured pose, textured with the tag and its white quiet
    zone. Object tags go on the body of the same name, reference tags on the world body."""

    config: AprilTagConfig
    objects: tuple[str, ...] | None = None  # None: every configured object the scene has
    references: bool = True

    def add_to_spec(self, spec: Any) -> None:
        """Add the cards to an ``mujoco.MjSpec`` whose part bodies exist."""
        fam = self.config.family
        names = self.config.objects
        wanted = self.objects
        if wanted is not None:
            unknown = sorted(set(wanted) - set(names))
            if unknown:
                raise ParameterError(f"no tag configured for object(s) {unknown}; configured: {sorted(names)}")
            missing = sorted(n for n in wanted if spec.body(n) is None)
            if missing:
                raise ParameterError(f"object(s) {missing} have tags but no body in this scene")
        else:
            wanted = tuple(n for n in names if spec.body(n) is not None)
        for n in wanted:
            o = names[n]
            self._add_card(spec, spec.body(n), f"apriltag_{o.id}", fam, o.id, o.size, o.T_object_tag)
        if self.references:
            for r in self.config.reference_tags:
                self._add_card(spec, spec.worldbody, f"apriltag_{r.id}", fam, r.id, r.size, r.T_W_tag)

    def _add_card(self, spec: Any, body: Any, name: str, fam: TagFamily, tag_id: int, size: float, T_parent_tag: np.ndarray) -> None:
        import mujoco

        k = self.config.render.texels_per_cell
        img = np.kron(fam.bitmap(tag_id), np.ones((k, k), dtype=np.uint8))
        n = img.shape[0]
        tex = spec.add_texture(name=f"{name}_tex", type=mujoco.mjtTexture.mjTEXTURE_2D, width=n, height=n, nchannel=3)
        tex.data = np.repeat(img[:, :, None], 3, axis=2).tobytes()
        mat = spec.add_material(name=f"{name}_mat")
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"{name}_tex"
        mat.specular, mat.shininess, mat.reflectance = 0.0, 0.0, 0.0  # matte paper
        h = 0.5 * size * fam.total_width / fam.width_at_border  # half side of the card incl. quiet zone
        th = self.config.render.card_thickness
        verts = [[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0], [-h, -h, -th], [h, -h, -th], [h, h, -th], [-h, h, -th]]
        faces = [[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6], [0, 4, 5], [0, 5, 1], [1, 5, 6], [1, 6, 2], [2, 6, 7], [2, 7, 3], [3, 7, 4], [3, 4, 0]]
        mesh = spec.add_mesh(name=f"{name}_mesh")
        mesh.uservert = np.asarray(verts, dtype=float).ravel().tolist()
        # texture row 0 (v = 0) is the top of the tag image: at +y of the tag frame
        mesh.usertexcoord = [0.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]
        mesh.userface = np.asarray(faces).ravel().tolist()
        mesh.userfacetexcoord = np.asarray([[0, 1, 2], [0, 2, 3]] + [[0, 0, 0]] * 10).ravel().tolist()  # sides: white
        g = body.add_geom(
            name=f"{name}_card",
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=f"{name}_mesh",
            pos=T_parent_tag[:3, 3].tolist(),
            quat=G.matrix_to_quat(T_parent_tag[:3, :3]).tolist(),
        )
        g.material = f"{name}_mat"
        g.contype, g.conaffinity = 0, 0
        g.mass = 0.0


def true_tag_poses(scene: Any, config: AprilTagConfig) -> dict[str, np.ndarray]:
    """Ground truth ``name -> T_W_tag`` of the configured object tags of ``scene``'s parts
    (from the simulator's part poses) and of the reference tags (``reference_<id>``)."""
    out = {n: scene.part_pose(n) @ o.T_object_tag for n, o in config.objects.items() if n in scene.parts}
    for r in config.reference_tags:
        out[f"reference_{r.id}"] = r.T_W_tag
    return out


class PerceptionRenderer:
    """Offscreen RGB images of a scene's overhead perception camera at ``width x height`` [px]
    (default: the camera's configured size) with the matching ideal intrinsics (MuJoCo
    ``Renderer``; set ``MUJOCO_GL=egl`` or ``osmesa`` on a machine without a display). Use as
    a context manager or call :meth:`close`.

    Two choices make the images behave like a camera's rather than like a rasteriser's, both
    measured on the tag poses (see tests/plant/test_apriltag.py):

    - ``supersampling`` (default 2): the scene is rendered ``s`` times larger and each output
      pixel is the mean of its ``s x s`` block, as a sensor pixel integrates light over its
      area. MuJoCo samples the tag texture at pixel centres, so texture edges alias; along an
      edge near 45 deg all pixels alias alike and a 30 px tag's depth was off by up to 2.5 mm
      (0.4 mm with s = 2). The model's offscreen buffer is enlarged when needed (a visual
      setting only).
    - ``shadows`` off: MuJoCo's shadow map darkens the edges of tag cards above the table
      unevenly (shadow acne), moving the corners of a 30 px tag inwards by ~0.1 px, i.e. ~5 mm
      of depth at 1 m.
    """

    def __init__(self, scene: Any, width: int | None = None, height: int | None = None, *, supersampling: int = 2, shadows: bool = False) -> None:
        import mujoco

        if isinstance(supersampling, bool) or not isinstance(supersampling, int) or not 1 <= supersampling <= 4:
            raise ParameterError(f"supersampling = {supersampling!r} must be an integer in [1, 4]")
        self.intrinsics = CameraIntrinsics.from_camera(scene.robot.perception_camera, width, height)
        self.supersampling = supersampling
        self.shadows = bool(shadows)
        self.scene = scene
        self._shadow_flag = mujoco.mjtRndFlag.mjRND_SHADOW
        w, h = self.intrinsics.width * supersampling, self.intrinsics.height * supersampling
        vis = scene.model.vis.global_
        vis.offwidth, vis.offheight = max(vis.offwidth, w), max(vis.offheight, h)
        try:
            self._renderer = mujoco.Renderer(scene.model, h, w)
        except Exception as exc:
            raise RuntimeError(f"no offscreen OpenGL context (set MUJOCO_GL=egl or osmesa before importing mujoco): {exc}") from exc

    def render(self) -> np.ndarray:
        """(height, width, 3) uint8 RGB of the scene's current state (row 0 = image top)."""
        self._renderer.update_scene(self.scene.data, camera=PERCEPTION_CAMERA)
        self._renderer.scene.flags[self._shadow_flag] = self.shadows
        img = self._renderer.render()
        s = self.supersampling
        if s == 1:
            return img.copy()
        h, w = self.intrinsics.height, self.intrinsics.width
        block = img.reshape(h, s, w, s, 3).astype(np.uint32).sum(axis=(1, 3))
        return ((block + (s * s) // 2) // (s * s)).astype(np.uint8)  # rounded mean

    def close(self) -> None:
        self._renderer.close()

    def __enter__(self) -> PerceptionRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# accuracy against the simulator's ground truth
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TagError:
    """Error of one estimated tag pose against the truth: position [mm] in total, across and
    along the camera's line of sight; rotation [deg] about the tag's normal (in-plane; the yaw
    of a part lying flat) and of the normal itself (tilt, the poorly observable part of a small
    tag's pose)."""

    name: str
    position_mm: float
    lateral_mm: float
    depth_mm: float
    in_plane_deg: float
    tilt_deg: float


def tag_error(name: str, T_est: np.ndarray, T_true: np.ndarray, T_C_true: np.ndarray | None = None) -> TagError:
    """:class:`TagError` of ``T_est`` against ``T_true`` (same frame); the line of sight is that
    of ``T_C_true`` (the true pose in the camera frame; default ``T_true``)."""
    e = T_est[:3, 3] - T_true[:3, 3]
    ray = (T_true if T_C_true is None else T_C_true)[:3, 3]
    if T_C_true is not None:
        # express the error in the camera frame to split it along the ray
        e = G.transform_inverse(T_true)[:3, :3] @ e
        e = T_C_true[:3, :3] @ e
    los = ray / np.linalg.norm(ray)
    along = float(e @ los)
    w = G.log_so3(T_true[:3, :3].T @ T_est[:3, :3])  # in the tag frame: z = the normal
    return TagError(
        name,
        1e3 * float(np.linalg.norm(e)),
        1e3 * float(np.linalg.norm(e - along * los)),
        1e3 * abs(along),
        math.degrees(abs(float(w[2]))),
        math.degrees(float(np.linalg.norm(w[:2]))),
    )


@dataclasses.dataclass(frozen=True)
class RenderedAccuracy:
    """One rendered image of a scene through the pipeline: the object tags' errors in the
    camera frame and in {W} (through the reference-tag calibration), the calibration's
    position [mm] and angle [deg] errors against the scene's camera, and the configured
    objects of the scene that were not reported."""

    camera_frame: tuple[TagError, ...]
    world_frame: tuple[TagError, ...]
    calibration_mm: float
    calibration_deg: float
    missing: tuple[str, ...]


def rendered_accuracy(scene: Any, config: AprilTagConfig, width: int | None = None, height: int | None = None, detector: AprilTagDetector | None = None) -> RenderedAccuracy:
    """Render ``scene`` (decorated with ``config.decals()``) with :class:`PerceptionRenderer`,
    run the detector and the calibration, and compare with the simulator's poses."""
    with PerceptionRenderer(scene, width, height) as r:
        image = r.render()
        K = r.intrinsics
    det = detector or AprilTagDetector(config, K)
    obs = det.observe(image)
    T_WC = scene.robot.perception_camera.T_WC
    T_CW = G.transform_inverse(T_WC)
    truth = true_tag_poses(scene, config)
    cal = calibrate_camera([obs], config, K)
    objects = [o for o in obs if o.role == "object"]
    cam = tuple(tag_error(o.name, o.T_camera_tag, T_CW @ truth[o.name]) for o in objects)
    world = tuple(tag_error(o.name, cal.T_WC @ o.T_camera_tag, truth[o.name], T_CW @ truth[o.name]) for o in objects) if cal else ()
    # (the world-frame error includes the calibration's; its line of sight is the true one)
    missing = tuple(sorted(set(n for n in config.objects if n in scene.parts) - {o.name for o in objects}))
    if cal is None:
        return RenderedAccuracy(cam, (), math.nan, math.nan, missing)
    return RenderedAccuracy(
        cam,
        world,
        1e3 * float(np.linalg.norm(cal.T_WC[:3, 3] - T_WC[:3, 3])),
        math.degrees(G.rotation_angle(cal.T_WC[:3, :3].T @ T_WC[:3, :3])),
        missing,
    )


def _main(argv: Sequence[str] | None = None) -> None:
    """``python -m teleonudge.plant.apriltag``: the pose errors of the pipeline on rendered
    gearbox and training layouts (needs the hardware extra and MUJOCO_GL=egl/osmesa)."""
    import argparse

    from . import scenes

    ap = argparse.ArgumentParser(prog="python -m teleonudge.plant.apriltag", description=_main.__doc__)
    ap.add_argument("--width", type=int, default=960)
    ap.add_argument("--height", type=int, default=540)
    ap.add_argument("--layouts", type=int, default=10, help="seeded layouts per task (gearbox, training)")
    ap.add_argument("--library-corners", action="store_true", help="use the library's corners (subpixel_corners = false)")
    ap.add_argument("--config", default="plant/apriltag")
    args = ap.parse_args(argv)
    config = AprilTagConfig.load(args.config)
    if args.library_corners:
        config = dataclasses.replace(config, detector=dataclasses.replace(config.detector, subpixel_corners=False))
    cam, world, cal_mm, cal_deg, missing = [], [], [], [], []
    for task, builder in (("gearbox", scenes.build_gearbox_scene), ("training", scenes.build_training_scene)):
        for seed in range(args.layouts):
            scene = builder(rng=np.random.default_rng(seed), with_robot=False, tags=config.decals())
            acc = rendered_accuracy(scene, config, args.width, args.height)
            cam += acc.camera_frame
            world += acc.world_frame
            cal_mm.append(acc.calibration_mm)
            cal_deg.append(acc.calibration_deg)
            missing += [f"{task}/{seed}/{n}" for n in acc.missing]
    print(f"{len(cam)} object tags ({config.objects[next(iter(config.objects))].size * 1e3:.0f} mm) in {2 * args.layouts} layouts at {args.width}x{args.height}; missing: {missing or 'none'}")
    for label, errs in (("camera frame", cam), ("{W} via reference tags", world)):
        for f in ("position_mm", "lateral_mm", "depth_mm", "in_plane_deg", "tilt_deg"):
            v = np.array([getattr(e, f) for e in errs])
            print(f"  {label:24s} {f:13s} median {np.median(v):7.3f}  p95 {np.percentile(v, 95):7.3f}  max {v.max():7.3f}")
    print(f"  calibration T_WC: position max {max(cal_mm):.3f} mm, angle max {max(cal_deg):.4f} deg")


if __name__ == "__main__":
    _main()
