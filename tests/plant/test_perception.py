"""Perception stand-in (thesis 3.4.1): noise statistics, low-pass filters against their
closed forms, change thresholds, timestamps/freshness, field of view, the simulator path."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from teleonudge.models import geometry as G
from teleonudge.models.config import ParameterError
from teleonudge.models.robot import RobotConfig
from teleonudge.plant import perception as P
from teleonudge.plant import scenes as S

CAM = RobotConfig.default().perception_camera
NO_NOISE = P.PerceptionConfig(position_noise_std=(0.0, 0.0, 0.0), orientation_noise_std=0.0, dropout_probability=0.0)


def _pose(x: float, y: float, z: float, rotvec=(0.0, 0.0, 0.0)) -> np.ndarray:
    return G.transform(G.exp_so3(rotvec), [x, y, z])


def test_detection_noise_has_the_configured_statistics() -> None:
    """Unfiltered camera-frame errors: per-axis std equals the config (2000 samples: the std of a
    sample std is ~1.6 %, so 6 % is a 3.5-sigma bound)."""
    cfg = P.PerceptionConfig(position_noise_std=(0.001, 0.002, 0.004), orientation_noise_std=0.02, dropout_probability=0.0)
    det = P.SimulatedDetector(CAM, np.random.default_rng(0), cfg)
    truth = _pose(0.4, 0.4, 0.02, (0.1, 0.0, 0.3))
    T_C = G.transform_inverse(CAM.T_WC) @ truth
    dp, dw = [], []
    t = 0.0
    for _ in range(2000):
        (d,) = det.detect({"part": truth}, t)
        dp.append(d.T_camera_tag[:3, 3] - T_C[:3, 3])
        dw.append(G.log_so3(T_C[:3, :3].T @ d.T_camera_tag[:3, :3]))
        t += det.period
    np.testing.assert_allclose(np.std(dp, axis=0), [0.001, 0.002, 0.004], rtol=0.06)
    np.testing.assert_allclose(np.std(dw, axis=0), [0.02] * 3, rtol=0.06)
    assert np.abs(np.mean(dp, axis=0)).max() < 4 * 0.004 / math.sqrt(2000)


def test_position_low_pass_matches_the_geometric_closed_form() -> None:
    cfg = dataclasses.replace(NO_NOISE, position_smoothing=0.3, position_threshold=0.0, angle_threshold=0.0)
    tracker = P.PoseTracker(np.eye(4), cfg)
    tracker.update([P.Detection("a", _pose(0, 0, 0), 0.0)])
    step = np.array([0.05, -0.02, 0.01])
    for n in range(1, 15):
        tracker.update([P.Detection("a", _pose(*step), n * 0.1)])
        expected = step * (1 - (1 - 0.3) ** n)  # e_n = (1 - a)^n e_0
        np.testing.assert_allclose(tracker.get("a").position, expected, atol=1e-15)


def test_orientation_low_pass_moves_along_the_geodesic() -> None:
    cfg = dataclasses.replace(NO_NOISE, orientation_smoothing=0.25, position_threshold=0.0, angle_threshold=0.0)
    tracker = P.PoseTracker(np.eye(4), cfg)
    tracker.update([P.Detection("a", _pose(0, 0, 0), 0.0)])
    axis = np.array([1.0, 2.0, -1.0]) / math.sqrt(6)
    target = _pose(0, 0, 0, 1.2 * axis)
    for n in range(1, 10):
        tracker.update([P.Detection("a", target, float(n))])
        R = tracker.get("a").T_W[:3, :3]
        w = G.log_so3(R)
        np.testing.assert_allclose(w, 1.2 * (1 - 0.75**n) * axis, atol=1e-12)


def test_changes_below_the_thresholds_are_ignored() -> None:
    cfg = dataclasses.replace(NO_NOISE, position_smoothing=1.0, orientation_smoothing=1.0, position_threshold=0.002, angle_threshold=0.02)
    tracker = P.PoseTracker(np.eye(4), cfg)
    tracker.update([P.Detection("a", _pose(0.1, 0.1, 0.0), 0.0)])
    tracker.update([P.Detection("a", _pose(0.1015, 0.1, 0.0), 0.1)])  # 1.5 mm: ignored
    tracker.update([P.Detection("a", _pose(0.1, 0.1, 0.0, (0.0, 0.0, 0.015)), 0.2)])  # 0.86 deg: ignored
    obj = tracker.get("a")
    np.testing.assert_allclose(obj.position, [0.1, 0.1, 0.0])
    assert obj.t_updated == 0.0 and obj.t_detected == pytest.approx(0.2) and obj.detections == 3
    tracker.update([P.Detection("a", _pose(0.1025, 0.1, 0.0), 0.3)])  # 2.5 mm: published
    assert tracker.get("a").position[0] == pytest.approx(0.1025) and tracker.get("a").t_updated == pytest.approx(0.3)
    tracker.update([P.Detection("a", _pose(0.1025, 0.1, 0.0, (0.03, 0.0, 0.0)), 0.4)])  # 1.7 deg
    assert tracker.get("a").t_updated == pytest.approx(0.4)


def test_timestamps_and_freshness() -> None:
    cfg = dataclasses.replace(NO_NOISE, max_age=0.5)
    det = P.SimulatedDetector(CAM, np.random.default_rng(1), cfg)
    tracker = P.PoseTracker(CAM.T_WC, cfg)
    poses = {"a": _pose(0.3, 0.3, 0.0), "b": _pose(0.5, 0.5, 0.0)}
    frames = 0
    t = 0.0
    while t < 1.0:
        dets = det.detect(poses if t < 0.4 else {"a": poses["a"]}, t)  # b leaves the view at 0.4 s
        frames += bool(dets)
        tracker.update(dets)
        t = round(t + 0.001, 6)
    assert frames == pytest.approx(CAM.frame_rate * 1.0, abs=1)  # 15 frames in 1 s
    assert tracker.is_fresh("a", 1.0) and not tracker.is_fresh("b", 1.0)
    assert tracker.get("b").age(1.0) > 0.5 and tracker.get("a").age(1.0) < 1.0 / CAM.frame_rate + 1e-9
    assert set(tracker.fresh_poses(1.0)) == {"a"}
    np.testing.assert_allclose(tracker.fresh_poses(1.0)["a"][:3], [0.3, 0.3, 0.0], atol=1e-12)


def test_objects_outside_the_field_of_view_are_not_detected() -> None:
    det = P.SimulatedDetector(CAM, np.random.default_rng(2), NO_NOISE)
    centre = CAM.T_WC[:3, 3] - [0, 0, CAM.T_WC[2, 3]]  # below the camera on the table
    far = centre + [3.0, 0.0, 0.0]
    dets = det.detect({"near": _pose(*centre), "far": _pose(*far), "above": _pose(*(CAM.T_WC[:3, 3] + [0, 0, 0.2]))}, 0.0)
    assert [d.object_id for d in dets] == ["near"]
    # the projection of the point below the optical centre is the principal point
    p = G.transform_point(G.transform_inverse(CAM.T_WC), centre)
    assert abs(p[0]) < 1e-12 and abs(p[1]) < 1e-12


def test_tag_offsets_are_undone_by_the_tracker() -> None:
    T_obj_tag = G.transform(G.exp_so3([0.0, 0.0, 0.5]), [0.0, 0.0, 0.03])  # tag on top of the part
    det = P.SimulatedDetector(CAM, np.random.default_rng(3), NO_NOISE, tag_offsets={"a": T_obj_tag})
    tracker = P.PoseTracker(CAM.T_WC, NO_NOISE, tag_offsets={"a": T_obj_tag})
    truth = _pose(0.35, 0.45, 0.0, (0.0, 0.0, 1.0))
    tracker.update(det.detect({"a": truth}, 0.0))
    np.testing.assert_allclose(tracker.get("a").T_W, truth, atol=1e-12)


def test_same_seed_same_detections() -> None:
    poses = {"a": _pose(0.3, 0.3, 0.0), "b": _pose(0.5, 0.5, 0.0)}

    def run(seed: int) -> np.ndarray:
        det = P.SimulatedDetector(CAM, np.random.default_rng(seed), P.PerceptionConfig.load())
        return np.array([d.T_camera_tag for k in range(40) for d in det.detect(poses, k * det.period)])

    assert np.array_equal(run(5), run(5))
    assert not np.array_equal(run(5), run(6))


def test_tracks_the_simulated_gearbox_within_the_noise() -> None:
    scene = S.build_gearbox_scene(rng=np.random.default_rng(4))
    det, tracker = P.default_perception(scene.robot, np.random.default_rng(5))
    truth = scene.part_poses()
    t = 0.0
    for _ in range(30):  # 2 s at 15 Hz with static parts
        tracker.update(det.detect(truth, t))
        t += det.period
    fresh = tracker.fresh_poses(t)
    assert set(fresh) == set(scene.parts)  # all parts in view
    for name, pose7 in fresh.items():
        # filtered static error: noise std / sqrt(~3 effective samples) plus the 2 mm
        # threshold; 5 mm bounds it with margin
        assert np.linalg.norm(pose7[:3] - truth[name][:3, 3]) < 0.005
        assert G.quat_angle(pose7[3:], G.matrix_to_quat(truth[name][:3, :3])) < 0.05


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(ParameterError, match="position_smoothing"):
        P.PerceptionConfig(position_smoothing=0.0)
    with pytest.raises(ParameterError, match="max_age"):
        P.PerceptionConfig(max_age=-1.0)
    with pytest.raises(ParameterError, match="NaN"):
        P.Detection("a", np.full((4, 4), np.nan), 0.0)
    with pytest.raises(ParameterError, match="4x4"):
        P.Detection("a", np.eye(3), 0.0)
    with pytest.raises(ParameterError, match="never been detected"):
        P.PoseTracker(np.eye(4)).get("gear_large")
    with pytest.raises(ParameterError, match="rng must be"):
        P.SimulatedDetector(CAM, 1)  # type: ignore[arg-type]
    tracker = P.PoseTracker(np.eye(4))
    tracker.update([P.Detection("a", np.eye(4), 1.0)])
    with pytest.raises(ParameterError, match="earlier than the last"):
        tracker.update([P.Detection("a", np.eye(4), 0.5)])


def test_compiled_detector_and_tracker_equal_the_numpy_formulas_bit_for_bit() -> None:
    """The compiled detector pose and tracker step (perception._noisy_tag_pose, _track; what
    detect() and PoseTracker.update() run) against the same formulas in numpy and the geometry
    module (G.exp_so3, G.transform, filter_pose over G.matrix_to_quat / quat_slerp / quat_angle):
    exact equality, random poses, noise, tag offsets, both branches of exp_so3 and slerp."""
    rng = np.random.default_rng(11)
    # numpy's small products are OpenBLAS gemm kernels: in-order FMAs on CPUs with FMA (the
    # machines this was built on); elsewhere they round differently and only closeness holds
    A, B = rng.normal(size=(4, 4)), rng.normal(size=(4, 4))
    C = np.empty((4, 4))
    P._mm(A, B, C)
    exact = np.array_equal(C, A @ B)
    # without in-order FMAs the two differ by rounding only: a few ulps of O(1) numbers
    # through <= 3 chained 4x4 products (1e-12 relative is ~5000 ulps: ample, yet far below
    # any formula error, which shows at 1e-3 and beyond)
    same = np.array_equal if exact else (lambda a, b: np.allclose(a, b, rtol=1e-12, atol=1e-14))
    T_CW = G.transform_inverse(CAM.T_WC)
    cfg = P.PerceptionConfig()
    for i in range(400):
        T_obj = _pose(*rng.uniform(-0.5, 0.5, 3), rng.normal(0.0, 1.0, 3))
        dp = rng.normal(0.0, 1e-3, 3)
        dw = rng.normal(0.0, 1e-2 if i % 4 else 1e-9, 3)  # every 4th: the small-angle branch
        T_C = T_CW @ T_obj
        want = G.transform(T_C[:3, :3] @ G.exp_so3(dw), T_C[:3, 3] + dp)
        assert same(P._noisy_tag_pose(T_CW, T_obj, dp, dw), want)
        # one tracker step from a random state (near: the slerp's linear branch)
        off = _pose(*rng.normal(0.0, 0.02, 3), rng.normal(0.0, 0.1, 3))
        q0 = G.quat_normalize(rng.normal(size=4))
        q_meas = G.matrix_to_quat((CAM.T_WC @ want @ off)[:3, :3])
        q_state = q_meas if i % 5 == 0 else G.quat_normalize(q0 + (0.0 if i % 3 else 1e3) * q_meas)
        st = P.FilterState(rng.normal(size=3), q_state, rng.normal(size=3), G.quat_normalize(rng.normal(size=4)), 0.0, 0.0, 3)
        ref = P.filter_pose(st, CAM.T_WC @ want @ off, 1.0, cfg)
        out = np.empty(14)
        code = P._track(CAM.T_WC, want, off, True, False, st.position, st.quaternion, st.published_position,
                        st.published_quaternion, cfg.position_smoothing, cfg.orientation_smoothing, cfg.position_threshold,
                        cfg.angle_threshold, out)
        assert code in (0, 1)
        assert same(out[7:10], ref.position) and same(out[10:14], ref.quaternion)
        # the publish decision compares with thresholds: exact only where the numbers are
        assert (code == 1) == (ref.published_position is not st.published_position) or not exact
        # and filter_pose itself equals the geometry module's functions
        p_m, q_m = (CAM.T_WC @ want @ off)[:3, 3], G.matrix_to_quat((CAM.T_WC @ want @ off)[:3, :3])
        assert np.array_equal(ref.position, st.position + cfg.position_smoothing * (p_m - st.position))
        assert np.array_equal(ref.quaternion, G.quat_slerp(st.quaternion, q_m, cfg.orientation_smoothing))


def _detect_reference(det: P.SimulatedDetector, true_poses: dict, t: float) -> list[tuple[str, np.ndarray]]:
    """SimulatedDetector.detect as numpy code (the per-object loop the compiled path replaced):
    T_W_tag = T_W_obj @ offset, the numpy visibility test, the same draws in the same order."""
    det._next = (t if det._next is None else det._next) + det.period
    while det._next <= t:
        det._next += det.period
    out = []
    for name in sorted(true_poses):
        T_W_tag = np.asarray(true_poses[name], dtype=float) @ det.tag_offsets.get(name, np.eye(4))
        if not det.visible(T_W_tag):
            continue
        dp = det._L @ det.rng.standard_normal(3)
        dw = det.config.orientation_noise_std * det.rng.standard_normal(3)
        if det.rng.random() < det.config.dropout_probability:
            continue
        T_C = det.T_CW @ T_W_tag
        out.append((name, G.transform(T_C[:3, :3] @ G.exp_so3(dw), T_C[:3, 3] + dp)))
    return out


def test_detect_equals_the_numpy_loop_bit_for_bit_at_the_image_edges() -> None:
    """detect() (compiled geometry and visibility, SimulatedDetector.detect_stack) against the
    numpy loop: the same objects seen, the same random stream, equal poses — with objects
    exactly on the image border and on the camera's z = 1e-6 plane (where the compiled test
    hands the decision to the numpy formula), behind the camera, and with tag offsets."""
    rng = np.random.default_rng(3)
    T_CW = G.transform_inverse(CAM.T_WC)
    K = CAM.intrinsics

    def at_pixel(u: float, v: float, depth: float) -> np.ndarray:
        """A pose whose frame projects to pixel (u, v) at ``depth`` [m] in front of the camera."""
        ray = np.linalg.solve(K, [u, v, 1.0]) * depth
        return G.transform(G.exp_so3(rng.normal(0.0, 0.5, 3)), CAM.T_WC[:3, :3] @ ray + CAM.T_WC[:3, 3])

    offsets = {"o1": _pose(0.0, 0.0, 0.01, (0.1, 0.0, 0.0))}
    for k in range(30):
        # every 4th: a zero position noise on one axis (the product L z is then numpy's own)
        cfg = P.PerceptionConfig(dropout_probability=0.2, image_margin=int(k % 3) * 4,
                                 position_noise_std=(0.0008, 0.0 if k % 4 == 0 else 0.0008, 0.0015))
        det_a = P.SimulatedDetector(CAM, np.random.default_rng(k), cfg, tag_offsets=offsets)
        det_b = P.SimulatedDetector(CAM, np.random.default_rng(k), cfg, tag_offsets=offsets)
        m = cfg.image_margin
        poses = {f"r{i}": at_pixel(*rng.uniform([-50, -50], [CAM.width + 50, CAM.height + 50]), rng.uniform(0.3, 2.0))
                 for i in range(6)}
        poses |= {"edge_u": at_pixel(CAM.width - m, rng.uniform(0, CAM.height), 1.0), "edge_v": at_pixel(m, m, 0.8),
                  "o1": at_pixel(CAM.width / 2, CAM.height / 2, 1.2),
                  "behind": G.transform(np.eye(3), CAM.T_WC[:3, 3] - 0.5 * CAM.T_WC[:3, 2]),
                  "plane": G.transform(np.eye(3), CAM.T_WC[:3, 3] + 1e-6 * CAM.T_WC[:3, 2])}
        t = 0.1 * k
        got = det_a.detect(poses, t)
        want = _detect_reference(det_b, poses, t)
        assert [d.object_id for d in got] == [n for n, _ in want]
        for d, (_, T) in zip(got, want):
            assert np.array_equal(d.T_camera_tag, T) and d.t == t
        assert det_a.rng.random() == det_b.rng.random()  # the same draws were made
    # the border cases were decided as numpy decides them (both sides of the border occur above)
    det = P.SimulatedDetector(CAM, np.random.default_rng(0), NO_NOISE)
    for u in (CAM.width * (1 - 1e-15), float(CAM.width), CAM.width * (1 + 1e-15), 0.0, -1e-13):
        T = at_pixel(u, CAM.height / 2, 1.0)
        assert bool(det.detect({"x": T}, det._next or 0.0)) == det.visible(T)
    with pytest.raises(ParameterError, match=r"true_poses\[bad\] contains NaN"):
        P.SimulatedDetector(CAM, np.random.default_rng(0)).detect({"bad": np.full((4, 4), np.nan)}, 0.0)
    with pytest.raises(ParameterError, match="shape"):
        P.SimulatedDetector(CAM, np.random.default_rng(0)).detect_stack(("a", "b"), np.zeros((1, 4, 4)), 0.0)


def test_published_pose_equals_the_geometry_functions_bit_for_bit() -> None:
    """PoseTracker's published pose (compiled _published_pose) against G.transform(G.quat_to_matrix(q), p)
    and G.matrix_to_pose7: exact, over random and near-degenerate (w ~ 0, negative w) quaternions."""
    rng = np.random.default_rng(5)
    for i in range(500):
        q = rng.normal(size=4) * (1e-3 if i % 7 == 0 else 1.0)
        if i % 5 == 0:
            q[0] = 0.0 if i % 10 == 0 else -abs(q[0])
        p = rng.normal(size=3)
        T, pose = np.empty((4, 4)), np.empty(7)
        assert P._published_pose(q, p, T, pose)
        want = G.transform(G.quat_to_matrix(q), p)
        assert np.array_equal(T, want) and np.array_equal(pose, G.matrix_to_pose7(want))
    assert not P._published_pose(np.zeros(4), np.zeros(3), np.empty((4, 4)), np.empty(7))


def test_array_path_equals_the_detection_path() -> None:
    """SimulatedDetector.detect_stack_arrays + PoseTracker.update_stack (the simulator's path:
    no Detection objects) give the same detections and filter states as detect + update, bit
    for bit, over frames of the gearbox (with tag offsets); bad input is named as before."""
    scene = S.build_gearbox_scene(with_robot=False)
    names = tuple(sorted(scene.parts))
    offsets = {names[0]: _pose(0.0, 0.01, 0.02, (0.0, 0.2, 0.0))}
    det_a = P.SimulatedDetector(CAM, np.random.default_rng(4), tag_offsets=offsets)
    det_b = P.SimulatedDetector(CAM, np.random.default_rng(4), tag_offsets=offsets)
    tr_a = P.PoseTracker(CAM.T_WC, tag_offsets=offsets)
    tr_b = P.PoseTracker(CAM.T_WC, tag_offsets=offsets)
    for k in range(25):
        t = k / CAM.frame_rate
        truth = scene.part_poses()
        dets = det_a.detect(truth, t)
        seen, T_cam = det_b.detect_stack_arrays(names, np.array([truth[n] for n in names]), t)
        assert [d.object_id for d in dets] == seen and all(np.array_equal(d.T_camera_tag, T) for d, T in zip(dets, T_cam))
        tr_a.update(dets, t)
        tr_b.update_stack(seen, T_cam, t)
        for n in names:
            assert (n in tr_a.known) == (n in tr_b.known)
            if n in tr_a.known:
                a, b = tr_a._states[n], tr_b._states[n]
                assert all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("position", "quaternion", "published_position", "published_quaternion"))
                assert (a.t_detected, a.t_updated, a.detections) == (b.t_detected, b.t_updated, b.detections)
    assert sum(len(tr_a._states[n].position) > 0 for n in tr_a.known) >= 2  # several parts were tracked
    bad = np.stack([np.eye(4), np.full((4, 4), np.nan)])
    with pytest.raises(ParameterError, match=r"detection\[b\].T_camera_tag contains NaN"):
        P.PoseTracker(CAM.T_WC).update_stack(["a", "b"], bad, 1.0)
    with pytest.raises(ParameterError, match="shape"):
        P.PoseTracker(CAM.T_WC).update_stack(["a"], bad, 1.0)
    with pytest.raises(ParameterError, match="finite"):
        P.PoseTracker(CAM.T_WC).update_stack(["a"], bad[:1], math.nan)


def test_tag_offsets_are_read_only() -> None:
    """The detector caches stacks of tag offsets and the tracker their inverses: both mappings and
    their arrays refuse changes (a change would otherwise be ignored silently), and they are
    copies (the caller's arrays stay writeable and are not aliased)."""
    given = {"a": _pose(0.0, 0.0, 0.01)}
    det = P.SimulatedDetector(CAM, np.random.default_rng(0), NO_NOISE, tag_offsets=given)
    tracker = P.PoseTracker(CAM.T_WC, NO_NOISE, tag_offsets=given)
    for offsets in (det.tag_offsets, tracker.tag_offsets):
        with pytest.raises(TypeError, match="does not support item assignment"):
            offsets["a"] = G.transform(np.eye(3), [0.05, 0.0, 0.0])
        with pytest.raises(TypeError, match="does not support item assignment"):
            offsets["b"] = np.eye(4)
        with pytest.raises(ValueError, match="read-only"):
            offsets["a"][0, 3] = 0.05
        assert offsets["a"] is not given["a"] and np.array_equal(offsets["a"], given["a"])
    with pytest.raises(AttributeError, match="tag_offsets"):
        det.tag_offsets = {}
    with pytest.raises(AttributeError, match="tag_offsets"):
        tracker.tag_offsets = {}
    given["a"][0, 3] = 0.05  # the caller's array is untouched by the detector and tracker
    assert det.tag_offsets["a"][0, 3] == 0.0 and tracker.tag_offsets["a"][0, 3] == 0.0


def test_a_bad_frame_leaves_detector_and_tracker_unchanged() -> None:
    """update_stack and detect_stack_arrays check every pose before changing state: after the
    error the tracker knows what it knew, the detector's clock and random stream have not
    moved, and the next good frame gives what a fresh detector/tracker fed only the good
    frames gives (bit for bit)."""
    cfg = P.PerceptionConfig(dropout_probability=0.2)
    good = np.array([_pose(0.4, 0.45, 0.02), _pose(0.42, 0.40, 0.03, (0.0, 0.0, 0.4))])
    bad = good.copy()
    bad[1] = np.nan
    names = ("a", "b")
    det, fresh_det = (P.SimulatedDetector(CAM, np.random.default_rng(7), cfg) for _ in range(2))
    tr, fresh_tr = P.PoseTracker(CAM.T_WC, cfg), P.PoseTracker(CAM.T_WC, cfg)
    for k in range(3):
        t = k * det.period
        if k == 1:  # a bad frame between good ones, at a due time
            with pytest.raises(ParameterError, match=r"true_poses\[b\] contains NaN"):
                det.detect_stack_arrays(names, bad, t)
            assert det._next == t  # the frame clock did not advance
            before = dict(tr._states)
            with pytest.raises(ParameterError, match=r"detection\[b\].T_camera_tag contains NaN"):
                tr.update_stack(["a", "b"], np.stack([np.eye(4), np.full((4, 4), np.nan)]), t)
            assert tr.known == tuple(sorted(before)) and all(tr._states[n] is before[n] for n in before)
            t = (k + 0.5) * det.period  # the next good frame is still due
        seen, T_cam = det.detect_stack_arrays(names, good, t)
        seen_f, T_cam_f = fresh_det.detect_stack_arrays(names, good, t)
        assert seen == seen_f
        assert np.array_equal(T_cam, T_cam_f)
        tr.update_stack(seen, T_cam, t)
        fresh_tr.update_stack(seen_f, T_cam_f, t)
        assert tr.known == fresh_tr.known
        for n in tr.known:
            a, b = tr._states[n], fresh_tr._states[n]
            assert all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("position", "quaternion", "published_position", "published_quaternion"))
            assert (a.t_detected, a.t_updated, a.detections) == (b.t_detected, b.t_updated, b.detections)
    assert tr.known and det.rng.random() == fresh_det.rng.random()
    # a fresh tracker: the first object is not folded in when the second is bad
    fresh = P.PoseTracker(CAM.T_WC)
    with pytest.raises(ParameterError, match=r"detection\[b\].T_camera_tag contains NaN"):
        fresh.update_stack(["a", "b"], [np.eye(4), np.full((4, 4), np.nan)], 1.0)
    assert fresh.known == ()
    # a detection older than the last one: also refused before anything is folded
    tr2 = P.PoseTracker(CAM.T_WC)
    tr2.update_stack(["b"], np.eye(4)[None], 2.0)
    with pytest.raises(ParameterError, match="earlier than the last one"):
        tr2.update_stack(["a", "b"], np.stack([np.eye(4), np.eye(4)]), 1.0)
    assert tr2.known == ("b",)


def test_points_near_the_camera_plane_are_decided_by_numpy() -> None:
    """Depths under 1 mm (where dividing by p[2] amplifies the compiled/numpy summation
    difference) are handed to the numpy visibility test (vis code 2); ordinary depths are not."""
    T_CW = np.ascontiguousarray(G.transform_inverse(CAM.T_WC))
    K = np.ascontiguousarray(CAM.intrinsics)
    depths = [1e-6, 2e-6, 1e-4, 9.9e-4, 5e-3, 0.5, 1.0]
    poses = np.array([G.transform(np.eye(3), CAM.T_WC[:3, 3] + d * CAM.T_WC[:3, 2]) for d in depths])
    n = len(depths)
    offs = np.array([np.eye(4)] * n)
    faults, vis, tags = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64), np.empty((n, 4, 4))
    P._tags_in_view(poses, offs, T_CW, K, 0.0, float(CAM.width), 0.0, float(CAM.height), faults, vis, tags)
    mag = np.abs(T_CW[:3, 3]) + np.abs(poses[:, None, :3, 3] * T_CW[None, :3, :3]).sum(axis=2)
    assert mag.max() < 3.0  # magnitudes ~2 m here: the cut-off 1e-3 max(1, mag) is under 3 mm
    assert vis[:4].tolist() == [2, 2, 2, 2] and vis[4:].tolist() == [1, 1, 1]
    det = P.SimulatedDetector(CAM, np.random.default_rng(0), NO_NOISE)
    for T, code in zip(poses, vis.tolist()):
        if code != 2:
            assert bool(code) == det.visible(T)
