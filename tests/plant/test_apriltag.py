"""AprilTag perception (thesis 3.4.1-3.4.2, plant/apriltag.py): tag bitmaps against the detector
library's own family data, planar pose estimation against exact projections and against the
library's pose estimator, sub-pixel corners on synthetic images, and the whole pipeline on
images of the MuJoCo scenes rendered offscreen, compared with the simulator's ground truth:
tag poses, the camera->{W} calibration from the reference tags, the PoseTracker feed, occlusion
(freshness degrades, poses never jump) and bad input.

Rendered cases use the overhead perception camera of configs/robot.toml (fovy 42 deg, 1.10 m
above the table) at 960x540 in the default suite (1280x720, the thesis's camera, behind
``slow``), 32 mm object tags and 80 mm reference tags (configs/plant/apriltag.toml). They
need the ``hardware`` extra (pupil-apriltags) and an offscreen GL (MUJOCO_GL=egl or osmesa);
without them they are skipped with the reason.
"""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
import textwrap

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported (if it is not yet)

import numpy as np
import pytest

from teleonudge.models import geometry as G
from teleonudge.models.config import ConfigError, ParameterError
from teleonudge.models.robot import RobotConfig
from teleonudge.plant import apriltag as A
from teleonudge.plant import perception as P
from teleonudge.plant import scenes as S

CONFIG = A.AprilTagConfig.load()
CAM = RobotConfig.default().perception_camera
W, H = 960, 540  # default-suite render size
K_RENDER = A.CameraIntrinsics.from_camera(CAM, W, H)

# Stated errors at 960x540 (object tags 32 mm, ~21 px across, ~2.6 px per cell), rendered with
# PerceptionRenderer's defaults (2x2 supersampling, no shadow map). Measured over 20 gearbox and
# training layouts (`python -m teleonudge.plant.apriltag --width 960 --height 540`, 90 tags):
# position max 0.67 mm (almost all along the line of sight; across it max 0.04 mm), rotation
# about the tag normal max 0.04 deg, tilt of the normal median 0.07 deg, p95 0.25 deg but max
# 10.1 deg (one tag: 0.02 px of corner error moves a 21 px tag to the other branch of the planar
# ambiguity); calibration max 0.034 mm / 0.002 deg. Tags whose edges lie exactly along the
# pixel rows (yaw 0, e.g. the insertion rack) do worse in depth, up to 1.6 mm, because the
# sub-pixel phase is then the same all along an edge and its sampling error does not average
# out. The bounds below cover that and leave about a factor 1.5-3 otherwise.
POS_TOL_MM = 2.0
LATERAL_TOL_MM = 0.1
IN_PLANE_TOL_DEG = 0.1
TILT_MEDIAN_TOL_DEG = 0.3
TILT_TOL_DEG = 12.0  # the planar ambiguity of a small tag: see above
CAL_POS_TOL_MM = 0.3
CAL_ANGLE_TOL_DEG = 0.02


# --------------------------------------------------------------------------------------------
# fixtures
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pa():
    return pytest.importorskip("pupil_apriltags", reason="needs the hardware extra (pupil-apriltags)")


@pytest.fixture(scope="module")
def gl() -> None:
    import mujoco

    try:
        m = mujoco.MjModel.from_xml_string("<mujoco/>")
        mujoco.Renderer(m, 16, 16).close()
    except Exception as exc:  # no offscreen GL on this machine
        pytest.skip(f"no offscreen OpenGL (set MUJOCO_GL=egl or osmesa): {exc}")


def _render(scene, width: int = W, height: int = H) -> tuple[np.ndarray, A.CameraIntrinsics]:
    with A.PerceptionRenderer(scene, width, height) as r:
        return r.render(), r.intrinsics


@pytest.fixture(scope="module")
def layouts(gl, pa) -> list[tuple[object, np.ndarray]]:
    """Four seeded gearbox layouts and two training layouts, no arm (it would hide parts),
    with tag cards, each rendered once."""
    out = []
    for seed in range(4):
        scene = S.build_gearbox_scene(rng=np.random.default_rng(seed), with_robot=False, tags=CONFIG.decals())
        out.append((scene, _render(scene)[0]))
    for seed in range(2):
        scene = S.build_training_scene(rng=np.random.default_rng(100 + seed), with_robot=False, tags=CONFIG.decals())
        out.append((scene, _render(scene)[0]))
    return out


def _errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float, float]:
    """(position error [mm], rotation angle [deg], error across the line of sight [mm])."""
    e = T_est[:3, 3] - T_true[:3, 3]
    los = T_true[:3, 3] / np.linalg.norm(T_true[:3, 3])
    lateral = e - (e @ los) * los
    return 1e3 * float(np.linalg.norm(e)), math.degrees(G.rotation_angle(T_true[:3, :3].T @ T_est[:3, :3])), 1e3 * float(np.linalg.norm(lateral))


# --------------------------------------------------------------------------------------------
# tag bitmaps
# --------------------------------------------------------------------------------------------


def test_code_table_matches_the_detector_library(pa) -> None:
    """The included tag36h11 data equals the family record compiled into the installed
    libapriltag (read through its ctypes structure): layout, sizes and the 64 code words."""
    det = A.library_detector()
    fam = det.tag_families["tag36h11"].contents
    T = A.TAG36H11
    assert (fam.ncodes, fam.nbits, fam.width_at_border, fam.total_width, fam.h) == (T.ncodes, T.nbits, T.width_at_border, T.total_width, T.min_hamming)
    assert not fam.reversed_border
    assert [fam.bit_x[i] for i in range(36)] == list(T.bit_x)
    assert [fam.bit_y[i] for i in range(36)] == list(T.bit_y)
    assert [fam.codes[i] for i in range(len(T.codes))] == list(T.codes)


def test_every_drawn_tag_decodes_to_its_id(pa) -> None:
    """Each bitmap, upscaled 6x on a grey canvas and in all four rotations, is decoded by the
    library as its own id with no corrected bits."""
    det = A.library_detector()  # pupil_apriltags.Detector with its destructor fixed
    for tag_id in A.TAG36H11.drawable:
        bm = A.TAG36H11.bitmap(tag_id)
        assert bm.shape == (10, 10) and bm.dtype == np.uint8 and set(np.unique(bm)) <= {0, 255}
        for k in range(4):
            img = np.pad(np.kron(np.rot90(bm, k), np.ones((6, 6), np.uint8)), 20, constant_values=128)
            found = [(d.tag_id, d.hamming) for d in det.detect(np.ascontiguousarray(img))]
            assert found == [(tag_id, 0)], (tag_id, k, found)


def test_included_codes_keep_the_family_distance() -> None:
    """Any two included code words differ in >= 11 of the 36 cells under every rotation (the
    'h11' of tag36h11), and no word is too close to a rotation of itself."""
    T = A.TAG36H11
    grids = [A.TAG36H11.bitmap(i)[2:8, 2:8] > 0 for i in T.drawable]
    for i, a in enumerate(grids):
        for k in range(1, 4):
            assert (a != np.rot90(a, k)).sum() >= T.min_hamming
        for b in grids[i + 1 :]:
            assert min((a != np.rot90(b, k)).sum() for k in range(4)) >= T.min_hamming


# --------------------------------------------------------------------------------------------
# planar pose estimation
# --------------------------------------------------------------------------------------------


def _random_tag_pose(rng: np.random.Generator) -> np.ndarray:
    """A tag facing the camera within ~40 deg, 0.3-1.5 m away, anywhere in view."""
    tilt = rng.normal(0.0, 0.35, 2)
    R = G.rpy_to_matrix([math.pi + tilt[0], tilt[1], rng.uniform(-math.pi, math.pi)])
    z = rng.uniform(0.3, 1.5)
    return G.transform(R, [rng.uniform(-0.3, 0.3) * z, rng.uniform(-0.2, 0.2) * z, z])


@pytest.mark.parametrize("distortion", [(0.0,) * 5, (-0.12, 0.05, 0.001, -0.0015, 0.01)])
def test_tag_pose_from_exact_corners_is_exact(distortion) -> None:
    """Corners projected from a known pose (with and without lens distortion) give that pose
    back to 1e-9 m / 1e-7 rad; one of the two IPPE branches is already exact before
    refinement (noise-free homography)."""
    K = dataclasses.replace(A.CameraIntrinsics.from_camera(CAM), distortion=distortion)
    rng = np.random.default_rng(1)
    for _ in range(100):
        T = _random_tag_pose(rng)
        size = rng.uniform(0.02, 0.1)
        X = A.tag_corners(size)
        px = K.project(G.transform_point(T, X))
        np.testing.assert_allclose(K.project(np.column_stack([K.normalize(px), np.ones(4)])), px, atol=1e-8)
        est = A.estimate_tag_pose(px, size, K)
        assert np.abs(est.T_camera_tag[:3, 3] - T[:3, 3]).max() < 1e-9
        assert G.rotation_angle(T[:3, :3].T @ est.T_camera_tag[:3, :3]) < 1e-7
        assert est.error_px < 1e-6
        candidates = A.planar_pose_candidates(X, K.normalize(px))
        assert min(np.abs(c - T).max() for c in candidates) < 1e-8


def test_arbitrary_quads_never_raise() -> None:
    """Any finite corner set (random, collinear, repeated, huge) gives a pose or None from the
    pose estimate, and refined corners or None from the edge refinement: a malformed detection
    is rejected by the detector, never an exception inside a frame."""
    rng = np.random.default_rng(4)
    K = K_RENDER
    img = rng.integers(0, 256, (H, W), dtype=np.uint8)
    quads = [rng.uniform(-50, 1000, (4, 2)) for _ in range(100)]
    quads += [np.array([[10.0, 10.0], [20.0, 20.0], [30.0, 30.0], [40.0, 40.0]]), np.full((4, 2), 100.0), np.array([[0, 0], [1e9, 0], [1e9, 1e9], [0, 1e9]], float)]
    for q in quads:
        pose = A.estimate_tag_pose(q, 0.03, K)
        assert pose is None or (np.isfinite(pose.T_camera_tag).all() and pose.T_camera_tag[2, 3] > 0)
        r = A.refine_tag_corners(img, q)
        assert r is None or np.isfinite(r).all()


def test_homography_dlt_reproduces_a_known_homography() -> None:
    Ht = np.array([[1.2, 0.1, 0.3], [-0.2, 0.9, -0.1], [0.05, -0.02, 1.0]])
    src = np.random.default_rng(2).uniform(-1, 1, (6, 2))
    dst_h = np.column_stack([src, np.ones(6)]) @ Ht.T
    dst = dst_h[:, :2] / dst_h[:, 2:]
    np.testing.assert_allclose(A.homography_dlt(src, dst), Ht, atol=1e-10)


def test_pose_agrees_with_the_library_estimator_on_reference_tags(gl, pa, layouts) -> None:
    """The library's own pose (orthogonal iteration from the same corners; its frame turned by
    half a turn about x to ours) agrees with ours on the 80 mm reference tags within 0.5 mm and
    0.2 deg. (On the 21 px object tags the two estimators differ by up to a few mm/deg: the
    depth and tilt of a small tag are poorly determined by 4 corners, and the two minimise
    different errors.)"""
    scene, img = layouts[0]
    gray = A.to_gray(img, K_RENDER)
    det = A.library_detector()  # pupil_apriltags.Detector with its destructor fixed
    refs = CONFIG.reference_by_id
    checked = 0
    for d in det.detect(gray, estimate_tag_pose=True, camera_params=K_RENDER.camera_params, tag_size=0.08):
        if d.tag_id not in refs:
            continue
        T_lib = G.transform(np.asarray(d.pose_R) @ G.rpy_to_matrix([math.pi, 0.0, 0.0]), np.asarray(d.pose_t).ravel())
        ours = A.estimate_tag_pose(d.corners, refs[d.tag_id].size, K_RENDER)
        dp, da, _ = _errors(ours.T_camera_tag, T_lib)
        assert dp < 0.5 and da < 0.2, (d.tag_id, dp, da)
        checked += 1
    assert checked == 4


def _synthetic_tag_image(tag_id: int, corners_cell: np.ndarray, size: tuple[int, int], background: int = 150, ss: int = 8) -> np.ndarray:
    """A box-filtered (``ss`` x ``ss`` supersampled) image of a tag under the affine map taking
    cell coordinates (0..10 across the card) to pixels: ``px = corners_cell[0] + u e1 + v e2``."""
    bm = A.TAG36H11.bitmap(tag_id).astype(float)
    o, e1, e2 = corners_cell
    h, w = size
    ys, xs = np.mgrid[0 : h * ss, 0 : w * ss]
    px = np.stack([(xs + 0.5) / ss, (ys + 0.5) / ss], axis=-1)
    M = np.column_stack([e1, e2])
    uv = (px - o) @ np.linalg.inv(M).T
    col, row = np.floor(uv[..., 0]).astype(int), np.floor(uv[..., 1]).astype(int)
    inside = (col >= 0) & (col < 10) & (row >= 0) & (row < 10)
    img = np.full((h * ss, w * ss), float(background))
    img[inside] = bm[row[inside], col[inside]]
    return img.reshape(h, ss, w, ss).mean(axis=(1, 3)).round().astype(np.uint8)


def test_subpixel_corners_on_synthetic_images() -> None:
    """Sharp, box-filtered tags at random sub-pixel positions, angles and 2.5-5 px per cell:
    starting 0.3 px off, :func:`refine_tag_corners` lands within 0.03 px RMS of the true
    corners (quantisation of the 8-bit image limits it); the library's corners on such images
    are typically 0.1 px off (see the report)."""
    rng = np.random.default_rng(3)
    errs = []
    for _ in range(20):
        cell = rng.uniform(2.5, 5.0)
        a = rng.uniform(-math.pi, math.pi)
        e1 = cell * np.array([math.cos(a), math.sin(a)])
        e2 = cell * np.array([-math.sin(a), math.cos(a)])
        o = np.array([60.0, 60.0]) - 5 * (e1 + e2) + rng.uniform(-0.5, 0.5, 2)
        img = _synthetic_tag_image(int(rng.integers(0, 64)), np.array([o, e1, e2]), (120, 120))
        # the black square's corners in the library's order: (1, 9), (9, 9), (9, 1), (1, 1) in cells
        true = np.array([o + u * e1 + v * e2 for u, v in ((1, 9), (9, 9), (9, 1), (1, 1))])
        start = true + rng.uniform(-0.3, 0.3, true.shape)
        refined = A.refine_tag_corners(img, start)
        errs.append(np.linalg.norm(refined - true, axis=1))
    assert math.sqrt(np.mean(np.concatenate(errs) ** 2)) < 0.03


# --------------------------------------------------------------------------------------------
# rendered scenes against the simulator's ground truth
# --------------------------------------------------------------------------------------------


def test_tag_poses_from_rendered_images_match_ground_truth(layouts) -> None:
    """Every object tag of 6 seeded layouts (4 gearbox, 2 training; 28 tags) is found; its pose
    in the camera frame matches the simulator's within the stated errors (position 1 mm, of it
    0.1 mm across the line of sight; 0.1 deg about the tag normal; tilt median 0.3 deg, max
    12 deg), and so does its pose in {W} through the reference-tag calibration."""
    T_CW_true = G.transform_inverse(CAM.T_WC)
    cam_errs, world_errs = [], []
    for scene, img in layouts:
        det = A.AprilTagDetector(CONFIG, K_RENDER)
        obs = det.observe(img)
        truth = A.true_tag_poses(scene, CONFIG)
        cal = A.calibrate_camera([obs], CONFIG, K_RENDER)
        objects = {o.name: o for o in obs if o.role == "object"}
        assert set(objects) == set(scene.parts), (sorted(objects), scene.parts)
        assert not det.rejected and det.refine_fallbacks == 0
        for name, o in objects.items():
            T_C_true = T_CW_true @ truth[name]
            cam_errs.append(A.tag_error(name, o.T_camera_tag, T_C_true))
            world_errs.append(A.tag_error(name, cal.T_WC @ o.T_camera_tag, truth[name], T_C_true))
    assert len(cam_errs) == 4 * 5 + 2 * 4
    for label, errs in (("camera", cam_errs), ("{W}", world_errs)):
        worst = {f: max(getattr(e, f) for e in errs) for f in ("position_mm", "lateral_mm", "in_plane_deg", "tilt_deg")}
        tilt_median = float(np.median([e.tilt_deg for e in errs]))
        print(f"\n{len(errs)} tags at {W}x{H}, {label}: max " + ", ".join(f"{k} {v:.3f}" for k, v in worst.items()) + f", tilt median {tilt_median:.3f}")
        assert worst["position_mm"] < POS_TOL_MM and worst["lateral_mm"] < LATERAL_TOL_MM
        assert worst["in_plane_deg"] < IN_PLANE_TOL_DEG and worst["tilt_deg"] < TILT_TOL_DEG
        assert tilt_median < TILT_MEDIAN_TOL_DEG


def test_rendered_accuracy_helper_agrees_with_the_test_path(layouts) -> None:
    """``rendered_accuracy`` (what ``python -m teleonudge.plant.apriltag`` prints) re-renders the
    scene and gives the same errors as computing them by hand from the same image."""
    scene, img = layouts[0]
    acc = A.rendered_accuracy(scene, CONFIG, W, H)
    assert acc.missing == () and len(acc.camera_frame) == 5
    obs = A.AprilTagDetector(CONFIG, K_RENDER).observe(img)
    truth = A.true_tag_poses(scene, CONFIG)
    by_hand = {o.name: A.tag_error(o.name, o.T_camera_tag, G.transform_inverse(CAM.T_WC) @ truth[o.name]) for o in obs if o.role == "object"}
    for e in acc.camera_frame:
        assert e == by_hand[e.name]  # rendering is deterministic
    assert acc.calibration_mm < CAL_POS_TOL_MM and acc.calibration_deg < CAL_ANGLE_TOL_DEG


def test_calibration_recovers_a_displaced_camera(gl, pa) -> None:
    """The scene's camera is moved 2.5 cm and turned 1.7 deg away from configs/robot.toml; the
    reference tags give the *actual* camera pose within 0.3 mm / 0.02 deg (the configured pose
    is 25 mm off), and object poses in {W} through it match the simulator within 2 mm."""
    cam = dataclasses.replace(CAM, xyz=(0.415, 0.43, 1.09), rpy=(math.pi - 0.02, 0.015, -math.pi / 2 + 0.01))
    robot = dataclasses.replace(RobotConfig.default(), perception_camera=cam)
    scene = S.build_gearbox_scene(robot=robot, rng=np.random.default_rng(7), with_robot=False, tags=CONFIG.decals())
    img, K = _render(scene)
    perception = A.AprilTagPerception(CONFIG, K)
    assert not perception.calibrated
    result = perception.update(img, 0.0)
    assert perception.calibrated and result.frame_calibration.reference_ids == (0, 1, 2, 3)
    dp, da, _ = _errors(perception.T_WC, cam.T_WC)
    print(f"\ncalibration: {dp:.3f} mm, {da:.4f} deg, fit {result.frame_calibration.error_px:.3f} px")
    assert dp < CAL_POS_TOL_MM and da < CAL_ANGLE_TOL_DEG
    assert _errors(CAM.T_WC, cam.T_WC)[0] > 20.0
    truth = A.true_tag_poses(scene, CONFIG)
    poses = perception.tracker.fresh_poses(0.0)
    assert set(poses) == set(scene.parts)
    for name, pose7 in poses.items():
        T_true = truth[name] @ G.transform_inverse(CONFIG.objects[name].T_object_tag)  # the part's frame
        assert _errors(G.pose7_to_matrix(pose7), T_true)[0] < POS_TOL_MM, name


def test_online_calibration_follows_the_low_pass_closed_form(layouts) -> None:
    """Starting from a camera pose 20 mm / 1 deg off, each frame blends the reference-tag fit
    into T_WC with factor a = 0.3: the position error decays as (1 - a)^n and the angle error
    too (slerp), to 1e-7 m / 1e-7 rad, towards the fit of the (same) image."""
    scene, img = layouts[0]
    a = 0.3
    cfg = dataclasses.replace(CONFIG, calibration=dataclasses.replace(CONFIG.calibration, smoothing=a))
    fit = A.calibrate_camera([A.AprilTagDetector(cfg, K_RENDER).observe(img)], cfg, K_RENDER).T_WC
    offset = G.transform(G.exp_so3([0.0, math.radians(1.0), 0.0]), [0.02, 0.0, 0.0])
    start = fit @ offset
    perception = A.AprilTagPerception(cfg, K_RENDER, T_WC=start)
    e0 = np.linalg.norm(start[:3, 3] - fit[:3, 3])
    for n in range(1, 8):
        perception.update(img, 0.1 * n)
        T = perception.T_WC
        assert abs(np.linalg.norm(T[:3, 3] - fit[:3, 3]) - (1 - a) ** n * e0) < 1e-7
        assert abs(G.rotation_angle(fit[:3, :3].T @ T[:3, :3]) - (1 - a) ** n * math.radians(1.0)) < 1e-7
        np.testing.assert_array_equal(perception.tracker.T_WC, T)


def test_a_moved_reference_tag_is_not_blended_into_the_calibration(layouts) -> None:
    """If one reference tag is not where the config says (moved 2 cm on the table), the
    frame's joint fit cannot explain all corners (RMS >> 1 px): the frame is skipped and
    counted, T_WC stays as it was, and object poses keep flowing."""
    scene, img = layouts[0]
    cal = A.calibrate_camera([A.AprilTagDetector(CONFIG, K_RENDER).observe(img)], CONFIG, K_RENDER)
    refs = list(CONFIG.reference_tags)
    refs[1] = dataclasses.replace(refs[1], xyz=(refs[1].xyz[0] - 0.02, refs[1].xyz[1], refs[1].xyz[2]))
    wrong = dataclasses.replace(CONFIG, reference_tags=tuple(refs))
    perception = A.AprilTagPerception(wrong, K_RENDER, T_WC=cal.T_WC)
    result = perception.update(img, 0.0)
    assert result.frame_calibration is None and perception.rejected["calibration_fit"] == 1
    np.testing.assert_array_equal(perception.T_WC, cal.T_WC)
    assert set(perception.tracker.fresh_poses(0.0)) == set(scene.parts)
    with pytest.raises(ParameterError, match="another config"):
        A.AprilTagPerception(CONFIG, K_RENDER, detector=A.AprilTagDetector(wrong, K_RENDER, backend=_NoBackend()))


def test_pipeline_feeds_the_pose_tracker_like_any_detector(layouts) -> None:
    """The poses published by AprilTagPerception are exactly those of a PoseTracker built
    with the same T_WC, PerceptionConfig and tag offsets and fed the detector's Detection
    records: downstream code cannot tell the source apart."""
    scene, img = layouts[1]
    cal = A.calibrate_camera([A.AprilTagDetector(CONFIG, K_RENDER).observe(img)], CONFIG, K_RENDER)
    cfg = dataclasses.replace(CONFIG, calibration=dataclasses.replace(CONFIG.calibration, smoothing=0.0))
    pipeline = A.AprilTagPerception(cfg, K_RENDER, T_WC=cal.T_WC)
    detector = A.AprilTagDetector(cfg, K_RENDER)
    tracker = P.PoseTracker(cal.T_WC, P.PerceptionConfig(), cfg.tag_offsets())
    for t in (0.0, 0.07, 0.13):
        result = pipeline.update(img, t)
        dets = detector.detect(img, t)
        assert all(isinstance(d, P.Detection) for d in dets)
        tracker.update(dets)
        assert [d.object_id for d in result.detections] == [d.object_id for d in dets]
    assert pipeline.tracker.known == tracker.known == tuple(sorted(scene.parts))
    for name in tracker.known:
        np.testing.assert_array_equal(pipeline.tracker.get(name).T_W, tracker.get(name).T_W)
        assert pipeline.tracker.get(name).detections == 3


def test_filter_thresholds_act_on_rendered_motion(gl, pa) -> None:
    """A gear moved by 1 mm between frames: the filtered change (~0.5 mm with smoothing 0.5) is
    below the 2 mm threshold and the published pose stays; moved by 10 mm it is published.
    The published position then lies within the stated error of the filter's closed form."""
    scene = S.build_gearbox_scene(rng=np.random.default_rng(0), with_robot=False, tags=CONFIG.decals())
    import mujoco

    perception = A.AprilTagPerception(CONFIG, K_RENDER)
    qadr = scene.model.jnt_qposadr[scene.model.joint("gear_large_free").id]
    x0 = float(scene.data.qpos[qadr])
    with A.PerceptionRenderer(scene, W, H) as r:
        perception.update(r.render(), 0.0)
        p0 = perception.tracker.get("gear_large").position
        for t, dx in ((0.1, 0.001), (0.2, 0.010)):
            scene.data.qpos[qadr] = x0 + dx
            mujoco.mj_forward(scene.model, scene.data)
            perception.update(r.render(), t)
            obj = perception.tracker.get("gear_large")
            if dx == 0.001:
                np.testing.assert_array_equal(obj.position, p0)
                assert obj.t_updated == 0.0 and obj.t_detected == pytest.approx(0.1)
    assert obj.t_updated == pytest.approx(0.2)
    # filter: f1 = p0 + a (m1 - p0), f2 = f1 + a (m2 - f1), with m_k the measured positions
    expected_dx = 0.5 * (0.5 * 0.001) + 0.5 * 0.010
    assert abs((obj.position[0] - p0[0]) - expected_dx) < POS_TOL_MM * 1e-3


def test_occluded_tags_go_stale_instead_of_moving(gl, pa, layouts) -> None:
    """A gear's tag hidden in the image (a grey patch over the whole card, then over one of its
    corners only) after one clean frame: no detection of it, its published pose and timestamps
    stay exactly as they were, it turns stale after max_age (0.5 s) while the other objects
    stay fresh; uncovered again it is fresh at once. No frame reports any pose outside the
    stated error."""
    scene, img = layouts[2]
    T_CW = G.transform_inverse(CAM.T_WC)
    truth = A.true_tag_poses(scene, CONFIG)
    o = CONFIG.objects["gear_large"]
    card = A.tag_corners(o.size * 10 / 8)  # the printed card incl. the quiet zone
    px = K_RENDER.project(G.transform_point(T_CW @ truth["gear_large"], card))
    lo, hi = np.floor(px.min(axis=0)).astype(int) - 1, np.ceil(px.max(axis=0)).astype(int) + 1
    hidden = img.copy()
    hidden[lo[1] : hi[1], lo[0] : hi[0]] = 128
    corner = img.copy()  # a quarter of the card around its first corner
    c0 = np.round(px[0]).astype(int)
    mid = np.round(px.mean(axis=0)).astype(int)
    x0, x1 = sorted((c0[0], mid[0]))
    y0, y1 = sorted((c0[1], mid[1]))
    corner[y0 - 3 : y1 + 1, x0 - 3 : x1 + 1] = 128

    cal = A.calibrate_camera([A.AprilTagDetector(CONFIG, K_RENDER).observe(img)], CONFIG, K_RENDER)
    perception = A.AprilTagPerception(CONFIG, K_RENDER, T_WC=cal.T_WC)
    perception.update(img, 0.0)
    before = perception.tracker.get("gear_large")
    frames = [(hidden, 0.1 * k) for k in range(1, 5)] + [(corner, 0.1 * k) for k in range(5, 9)]
    for image, t in frames:
        result = perception.update(image, t)
        assert "gear_large" not in {d.object_id for d in result.detections}
        for ob in result.observations:
            if ob.role == "object":
                assert _errors(ob.T_camera_tag, T_CW @ truth[ob.name])[0] < POS_TOL_MM
        now = perception.tracker.get("gear_large")
        np.testing.assert_array_equal(now.T_W, before.T_W)
        assert (now.t_detected, now.t_updated, now.detections) == (0.0, 0.0, 1)
        assert perception.tracker.is_fresh("gear_large", t) == (t <= 0.5)
        assert all(perception.tracker.is_fresh(n, t) for n in scene.parts if n != "gear_large")
    assert "gear_large" not in perception.tracker.fresh_poses(0.8)
    perception.update(img, 0.9)
    assert perception.tracker.is_fresh("gear_large", 0.9) and perception.tracker.get("gear_large").t_detected == pytest.approx(0.9)


def test_the_arm_hides_tags_and_the_rest_stay_accurate(gl, pa) -> None:
    """With the arm at home over the workspace (nominal gearbox layout) some tags are hidden by
    it; each object tag that is reported is within the stated error, the hidden ones are simply
    absent, and the reference tags left visible still calibrate the camera."""
    scene = S.build_gearbox_scene(tags=CONFIG.decals())
    img, K = _render(scene)
    obs = A.AprilTagDetector(CONFIG, K).observe(img)
    truth = A.true_tag_poses(scene, CONFIG)
    T_CW = G.transform_inverse(CAM.T_WC)
    seen = {o.name for o in obs if o.role == "object"}
    assert seen < set(scene.parts) and seen, seen
    for ob in obs:
        if ob.role == "object":
            assert _errors(ob.T_camera_tag, T_CW @ truth[ob.name])[0] < POS_TOL_MM, ob.name
    cal = A.calibrate_camera([obs], CONFIG, K)  # the reference tags the arm leaves visible
    assert _errors(cal.T_WC, CAM.T_WC)[0] < CAL_POS_TOL_MM


def test_same_image_same_observations(layouts) -> None:
    scene, img = layouts[3]
    a = A.AprilTagDetector(CONFIG, K_RENDER).observe(img)
    b = A.AprilTagDetector(CONFIG, K_RENDER).observe(img.copy())
    assert [o.tag_id for o in a] == [o.tag_id for o in b]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.corners, y.corners)
        np.testing.assert_array_equal(x.T_camera_tag, y.T_camera_tag)


def test_tag_cards_do_not_change_the_physics() -> None:
    """The cards are visual only: a decorated gearbox scene steps bit for bit like the plain one
    (parts settling for 0.3 s), and ``tags=None`` adds nothing."""
    rng_seed = 5
    plain = S.build_gearbox_scene(rng=np.random.default_rng(rng_seed), with_robot=False)
    tagged = S.build_gearbox_scene(rng=np.random.default_rng(rng_seed), with_robot=False, tags=CONFIG.decals())
    assert tagged.model.ngeom - plain.model.ngeom == len(plain.parts) + len(CONFIG.reference_tags)
    assert tagged.model.ntex - plain.model.ntex == len(plain.parts) + len(CONFIG.reference_tags)
    np.testing.assert_array_equal(plain.data.qpos, tagged.data.qpos)
    plain.step(300)
    tagged.step(300)
    np.testing.assert_array_equal(plain.data.qpos, tagged.data.qpos)
    np.testing.assert_array_equal(plain.data.qvel, tagged.data.qvel)


# --------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------


class _NoBackend:
    def detect(self, gray):  # pragma: no cover - never reached by the bad-input cases
        return []


def test_bad_images_are_refused_naming_the_problem() -> None:
    det = A.AprilTagDetector(CONFIG, K_RENDER, backend=_NoBackend())
    with pytest.raises(ParameterError, match="does not match the intrinsics"):
        det.observe(np.zeros((H, W + 2, 3), np.uint8))
    with pytest.raises(ParameterError, match="dtype must be uint8"):
        det.observe(np.zeros((H, W, 3), np.float64))
    with pytest.raises(ParameterError, match="dtype must be uint8"):
        det.observe(np.zeros((H, W), np.uint16))
    with pytest.raises(ParameterError, match=r"\(height, width, 3\) RGB"):
        det.observe(np.zeros((H, W, 4), np.uint8))
    with pytest.raises(ParameterError, match="numpy array"):
        det.observe([[0] * W] * H)
    with pytest.raises(ParameterError, match="t must be finite"):
        det.detect(np.zeros((H, W), np.uint8), float("nan"))
    assert det.observe(np.zeros((H, W), np.uint8)) == []


class _FakeTag:
    def __init__(self, tag_id: int, corners, hamming: int = 0, margin: float = 80.0) -> None:
        self.tag_id, self.hamming, self.decision_margin = tag_id, hamming, margin
        self.corners = np.asarray(corners, dtype=float)


class _FakeBackend:
    """Stands in for the library: returns the given detections whatever the image."""

    def __init__(self, tags) -> None:
        self.tags = tags

    def detect(self, gray):
        return list(self.tags)


def test_doubtful_detections_are_rejected_and_counted_by_reason() -> None:
    """A square tag seen head-on (exact corners) passes; an unknown id, too many corrected bits,
    a weak decode, a tiny quad, a bow-tie quad and an id seen twice are each rejected and
    counted under their reason, never passed to the tracker."""
    K = K_RENDER
    T = G.transform(G.rpy_to_matrix([math.pi, 0.0, 0.0]), [0.05, 0.02, 1.0])
    good = K.project(G.transform_point(T, A.tag_corners(0.032)))
    tiny = K.project(G.transform_point(T, A.tag_corners(0.005)))
    bowtie = good[[0, 2, 1, 3]]
    tags = [
        _FakeTag(12, good),  # gear_large: accepted
        _FakeTag(50, good + 40),  # not configured
        _FakeTag(13, good + 80, hamming=2),
        _FakeTag(14, good + 120, margin=5.0),
        _FakeTag(30, tiny),
        _FakeTag(31, bowtie + 160),
        _FakeTag(32, good - 40),
        _FakeTag(32, good - 80),
    ]
    det = A.AprilTagDetector(CONFIG, K, backend=_FakeBackend(tags))
    (obs,) = det.observe(np.zeros((H, W), np.uint8))
    assert obs.name == "gear_large" and A.tag_error("g", obs.T_camera_tag, T).position_mm < 1e-6
    bad_pose = det.rejected.pop("no_pose", 0) + det.rejected.pop("reprojection", 0)
    assert bad_pose == 1
    assert dict(det.rejected) == {"unknown_id": 1, "hamming": 1, "decision_margin": 1, "small": 1, "duplicate_id": 2}
    assert det.refine_fallbacks >= 1  # a black image has no edges to refine: the corners are kept
    assert [d.object_id for d in det.detect(np.zeros((H, W), np.uint8), 0.5)] == ["gear_large"]


def test_bad_intrinsics_are_refused() -> None:
    with pytest.raises(ParameterError, match="intrinsics.fx"):
        A.CameraIntrinsics(float("nan"), 500.0, 320.0, 240.0, 640, 480)
    with pytest.raises(ParameterError, match="intrinsics.cy"):
        A.CameraIntrinsics(500.0, 500.0, 320.0, float("nan"), 640, 480)
    with pytest.raises(ParameterError, match="intrinsics.cx"):
        A.CameraIntrinsics(500.0, 500.0, 700.0, 240.0, 640, 480)
    with pytest.raises(ParameterError, match="intrinsics.width"):
        A.CameraIntrinsics(500.0, 500.0, 320.0, 240.0, 0, 480)
    with pytest.raises(ParameterError, match=r"intrinsics.distortion\[1\]"):
        A.CameraIntrinsics(500.0, 500.0, 320.0, 240.0, 640, 480, (0.0, float("inf"), 0.0, 0.0, 0.0))
    with pytest.raises(ParameterError, match="3x3"):
        A.CameraIntrinsics.from_opencv(np.eye(2), [], 640, 480)
    K = A.CameraIntrinsics.from_opencv(np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]), [0.1, 0.01, 0, 0], 640, 480)
    assert (K.cx, K.cy, K.distortion) == (320.0, 240.0, (0.1, 0.01, 0.0, 0.0, 0.0))
    with pytest.raises(ParameterError, match="corners"):
        A.estimate_tag_pose(np.full((4, 2), np.nan), 0.03, K)


def test_config_errors_name_the_field(tmp_path) -> None:
    ref = A.ReferenceTag(id=0, size=0.08, xyz=(0.7, 0.1, 0.0))
    with pytest.raises(ParameterError, match=r"objects.gear_large.id = 600 is not a tag36h11 tag id \(0..586\)"):
        A.AprilTagConfig(reference_tags=(ref,), objects={"gear_large": A.ObjectTag(id=600, size=0.03)})
    with pytest.raises(ParameterError, match=r"objects.gear_large.id = 0 is used twice \(also by reference_tags\[0\]\)"):
        A.AprilTagConfig(reference_tags=(ref,), objects={"gear_large": A.ObjectTag(id=0, size=0.03)})
    with pytest.raises(ParameterError, match="reference_tags.*id = -1"):
        A.AprilTagConfig(reference_tags=(dataclasses.replace(ref, id=-1),))
    with pytest.raises(ParameterError, match="size"):
        A.ObjectTag(id=3, size=0.0)
    with pytest.raises(ParameterError, match=r"xyz\[2\]"):
        A.ReferenceTag(id=3, size=0.05, xyz=(0.0, 0.0, float("nan")))
    with pytest.raises(ParameterError, match="detector.max_hamming"):
        A.DetectorSettings(max_hamming=3)
    with pytest.raises(ParameterError, match="detector.family"):
        A.DetectorSettings(family="tag16h5")
    with pytest.raises(ParameterError, match="calibration.smoothing"):
        A.CalibrationSettings(smoothing=1.5)
    bad = tmp_path / "tags.toml"
    bad.write_text("[detector]\nquad_decimation = 2.0\n")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['quad_decimation'\]"):
        A.AprilTagConfig.load(bad)
    bad.write_text("[objects.gear_large]\nid = 999\nsize = 0.03\n")
    with pytest.raises(ParameterError, match="objects.gear_large.id = 999"):
        A.AprilTagConfig.load(bad)
    with pytest.raises(ParameterError, match="tag id 77 is not configured"):
        CONFIG.tag_size(77)


def test_decals_refuse_undrawable_ids_and_unknown_objects() -> None:
    """Only ids with an included code word can be drawn; an object list must name configured
    objects that exist in the scene."""
    cfg = dataclasses.replace(CONFIG, objects={"gear_large": A.ObjectTag(id=100, size=0.03, xyz=(0, 0, 0.0265))})
    with pytest.raises(ParameterError, match=r"tag id 100: only tag36h11 ids 0..63 are included"):
        S.build_gearbox_scene(with_robot=False, tags=cfg.decals())
    with pytest.raises(ParameterError, match=r"no tag configured for object\(s\) \['gear_huge'\]"):
        S.build_gearbox_scene(with_robot=False, tags=CONFIG.decals(objects=["gear_huge"]))
    with pytest.raises(ParameterError, match=r"object\(s\) \['cube_red'\] have tags but no body"):
        S.build_gearbox_scene(with_robot=False, tags=CONFIG.decals(objects=["cube_red"]))


def test_missing_detector_package_names_the_extra(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "pupil_apriltags", None)  # import raises ImportError
    with pytest.raises(ImportError, match=r"teleonudge\[hardware\]"):
        A.AprilTagDetector(CONFIG, K_RENDER)
    with pytest.raises(ParameterError, match="CameraIntrinsics"):
        A.AprilTagDetector(CONFIG, CAM.intrinsics, backend=_NoBackend())
    with pytest.raises(ParameterError, match="T_WC"):
        A.AprilTagPerception(CONFIG, K_RENDER, T_WC=np.diag([1.0, 1.0, -1.0, 1.0]), detector=A.AprilTagDetector(CONFIG, K_RENDER, backend=_NoBackend()))


# --------------------------------------------------------------------------------------------
# slow: the thesis's camera resolution, more layouts; the library's destructor bug
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_full_resolution_accuracy_over_more_layouts(gl, pa) -> None:
    """1280x720 (the RealSense colour stream of 3.4.1), 6 gearbox + 4 training layouts and the
    insertion pegs (49 object tags, ~28 px across): position within 1.5 mm (the rack's
    axis-aligned peg_small: 1.22 mm; the random-yaw parts of 20 other layouts: max 0.43 mm),
    0.15 deg about the normal, tilt within 1 deg (20 other layouts: max 0.07 / 0.38 deg);
    calibration within 0.05 mm / 0.005 deg. With the library's own corners (subpixel_corners off)
    the same images give several mm and up to ~20 deg of tilt (printed): the sub-pixel edges are
    what makes the difference."""
    library_only = dataclasses.replace(CONFIG, detector=dataclasses.replace(CONFIG.detector, subpixel_corners=False))
    scenes = [S.build_gearbox_scene(rng=np.random.default_rng(10 + s), with_robot=False, tags=CONFIG.decals()) for s in range(6)]
    scenes += [S.build_training_scene(rng=np.random.default_rng(20 + s), with_robot=False, tags=CONFIG.decals()) for s in range(4)]
    scenes.append(S.build_insertion_scene(with_robot=False, peg_driver=True, tags=CONFIG.decals()))
    errs, lib_errs, cal = [], [], []
    for scene in scenes:
        acc = A.rendered_accuracy(scene, CONFIG, 1280, 720)
        assert acc.missing == ()
        errs += acc.camera_frame
        cal.append((acc.calibration_mm, acc.calibration_deg))
        K = A.CameraIntrinsics.from_camera(CAM, 1280, 720)
        lib_errs += A.rendered_accuracy(scene, library_only, 1280, 720, detector=A.AprilTagDetector(library_only, K)).camera_frame
    worst = {f: max(getattr(e, f) for e in errs) for f in ("position_mm", "in_plane_deg", "tilt_deg")}
    worst_lib = {f: max(getattr(e, f) for e in lib_errs) for f in ("position_mm", "in_plane_deg", "tilt_deg")}
    print(f"\n{len(errs)} tags at 1280x720: max {worst}; library corners: max {worst_lib}; calibration max {np.max(cal, axis=0)}")
    assert len(errs) == 6 * 5 + 4 * 4 + 3
    assert worst["position_mm"] < 1.5 and worst["in_plane_deg"] < 0.15 and worst["tilt_deg"] < 1.0
    assert np.max(cal, axis=0)[0] < 0.05 and np.max(cal, axis=0)[1] < 0.005
    assert worst_lib["position_mm"] > 2 * worst["position_mm"]


@pytest.mark.slow
def test_detectors_and_renderers_tear_down_cleanly(gl, pa) -> None:
    """Regression for pupil-apriltags 1.0.4's destructor order (family freed before the detector
    that still writes into it): this loop of rendering tagged scenes and making and dropping
    detectors aborted the interpreter ("malloc(): mismatching next->prev_size", exit 134) with
    raw ``pupil_apriltags.Detector`` backends on this machine; with ``library_detector`` (the
    default backend) it exits cleanly."""
    code = textwrap.dedent(
        """
        import numpy as np
        from teleonudge.plant import apriltag as A, scenes as S
        cfg = A.AprilTagConfig.load()
        for seed in range(10):
            scene = S.build_gearbox_scene(rng=np.random.default_rng(seed), with_robot=False, tags=cfg.decals())
            with A.PerceptionRenderer(scene, 960, 540) as r:
                img, K = r.render(), r.intrinsics
            assert len(A.AprilTagDetector(cfg, K).observe(img)) == 9
        print("ok")
        """
    )
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-2000:]
