"""The central controller's perception modules: the simulated stand-in (held peg carried by the
reported TCP pose) and the AprilTag pipeline on rendered images of the insertion scene (the
held peg placed where the avatar reports it), both against the ground truth they were given.
The AprilTag case needs the hardware extra (pupil-apriltags) and an offscreen GL; it is
skipped with the reason otherwise."""

from __future__ import annotations

import os

import numpy as np
import pytest

from teleonudge.models.tasks import InsertionTask
from teleonudge.plant.live_central import SimulatedLivePerception, held_peg_transform


def test_simulated_perception_sees_the_held_peg_where_the_tcp_carries_it():
    task = InsertionTask.from_config()
    per = SimulatedLivePerception(task, np.random.default_rng(0))
    T_tcp = task.start_tcp_pose(task.active_peg)
    T_tcp[:3, 3] += [0.01, -0.02, -0.03]  # the avatar moved
    for k in range(30):
        per.update(k / 15.0, T_tcp, True)
    poses = per.object_poses(29 / 15.0)
    peg = poses[task.active_peg]
    truth = T_tcp @ held_peg_transform(task)
    # the stand-in's noise is ~1 mm per axis, low-passed; the change threshold holds 2 mm
    assert np.linalg.norm(peg[:3] - truth[:3, 3]) < 0.004
    assert "receptacle" in poses
    # not grasped: the peg is not seen, its pose goes stale
    for k in range(30, 60):
        per.update(k / 15.0, T_tcp, False)
    assert task.active_peg not in per.object_poses(59 / 15.0)
    assert per.data_age(59 / 15.0) < 0.2  # the receptacle is still fresh


APRILTAG_CHECK = """
import json, numpy as np
from teleonudge.models import geometry as G
from teleonudge.models.tasks import InsertionTask
from teleonudge.plant.live import LogClock
from teleonudge.plant.live_central import held_peg_transform, make_perception

class StepClock(LogClock):
    now = 0.0
    def t(self):
        return self.now

task = InsertionTask.from_config()
clock = StepClock()
per = make_perception("apriltag", task, clock, 0)
T_tcp = task.start_tcp_pose(task.active_peg)
T_tcp[:3, 3] += [0.02, 0.01, -0.02]
for k in range(6):
    clock.now = k * 0.1
    per.update(clock.now, T_tcp, True)
poses = per.object_poses(clock.now)
truth = T_tcp @ held_peg_transform(task)
peg = poses[task.active_peg]
per.camera.close()
print(json.dumps({"frames": per.frames, "calibrated": per.perception.calibrated,
                  "err_mm": 1e3 * float(np.linalg.norm(peg[:3] - truth[:3, 3])),
                  "deg": float(np.degrees(G.quat_angle(peg[3:], G.matrix_to_quat(truth[:3, :3])))),
                  "pegs": sorted(n for n in poses if n.startswith("peg_"))}))
"""


def test_apriltag_perception_on_rendered_frames_tracks_the_held_peg():
    """In a fresh interpreter (the offscreen GL must be chosen before mujoco is first imported,
    which other test modules may already have done here)."""
    import json
    import subprocess
    import sys

    pytest.importorskip("pupil_apriltags", reason="needs the hardware extra (pupil-apriltags)")
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    proc = subprocess.run([sys.executable, "-c", APRILTAG_CHECK], capture_output=True, text=True, env=env, timeout=300)
    if proc.returncode != 0 and ("OpenGL" in proc.stderr or "EGL" in proc.stderr or "mjr_makeContext" in proc.stderr):
        pytest.skip(f"no offscreen OpenGL (MUJOCO_GL=egl or osmesa): {proc.stderr[-300:]}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    print(f"held peg from rendered 640x360 frames: {r['err_mm']:.2f} mm, {r['deg']:.2f} deg")
    assert r["frames"] >= 5 and r["calibrated"]  # T_WC from the reference tags
    # 640x360 frames (half the thesis camera): within 3 mm and 2 deg of where it was placed (the
    # apriltag tests bound the pipeline at 1.5 mm at 1280x720)
    assert r["err_mm"] < 3.0 and r["deg"] < 2.0
    assert r["pegs"] == ["peg_large", "peg_medium", "peg_small"]  # the rack's pegs are seen too
