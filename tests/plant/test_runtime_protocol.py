"""The lockstep runtime's trial protocol beyond "engage and insert": home after the trial
(at_home from the arm reaching its home pose), pause / resume, the clutch, scripted events,
the head-camera video, and the pick-and-place tasks with the follower operator.

Checks read the trial's own logs (the 200 Hz sensor logs and the JSONL recommender log), so
they show what an analysis of real study data would see.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from teleonudge.models.config import ParameterError
from teleonudge.models.vocabulary import AssistParams, Nudge
from teleonudge.plant.logs import read_recommender_log
from teleonudge.plant.runtime import LockstepRuntime, RuntimeConfig, TrialSpec, run_trial

CFG = RuntimeConfig.from_config()


def _supervisor_path(recs: list[dict]) -> list[tuple[float, str, str]]:
    return [(r["t"], r["from"], r["to"]) for r in recs if r["kind"] == "transition" and r["machine"] == "supervisor" and r["from"] != r["to"]]


def _device_records(recs: list[dict], machine: str) -> list[dict]:
    return [r for r in recs if r["kind"] == "transition" and r["machine"] == machine]


class _FixedNudge:
    """A recommender that always asks for the same dynamic parameters."""

    def __init__(self, **assist: float) -> None:
        self.assist = AssistParams.base().replace(**assist)

    def decide(self, snapshot):  # noqa: ANN001
        return Nudge(assist=self.assist, cues=frozenset(), start_time=snapshot.t, duration=1.0, source="fixed")

    def observe(self, outcome):  # noqa: ANN001
        return None


def test_trial_ends_engaged_home_awaiting_engagement(tmp_path: Path) -> None:
    """Success -> the experimenter's home (5.1.3): the arm returns to its start pose, the handle
    to the device centre, the avatar reports at_home there, and the supervisor settles in
    awaiting_engagement, where the trial ends."""
    out = tmp_path / "home"
    rt = LockstepRuntime(TrialSpec(operator="scripted", duration=20.0, seed=0, out=out))
    start = rt.start_pose[:3, 3].copy()
    summary = rt.run()
    assert summary["success"] and summary["end_reason"] == "success"
    assert summary["final_global_state"] == "awaiting_engagement"
    recs = read_recommender_log(out / "recommender.jsonl")
    path = [(a, b) for _, a, b in _supervisor_path(recs)]
    i = path.index(("awaiting_engagement", "engaged"))
    assert path[i:] == [("awaiting_engagement", "engaged"), ("engaged", "home"), ("home", "awaiting_engagement")]
    t_home = next(t for t, a, b in _supervisor_path(recs) if (a, b) == ("engaged", "home"))
    t_back = next(t for t, a, b in _supervisor_path(recs) if (a, b) == ("home", "awaiting_engagement"))
    success_t = next(r["t"] for r in recs if r["kind"] == "success")
    assert success_t + CFG.success_hold <= t_home + 0.011  # home pressed once the success hold is over
    assert summary["homed_at"] == pytest.approx(t_back)
    # the avatar's own machine reported the home pose reached, i.e. at_home from the arm
    av = [r for r in _device_records(recs, "avatar") if r["from"] == "home"]
    assert av and av[-1]["to"] == "awaiting_engagement" and "home pose" in av[-1]["reason"]
    t_at_home = av[-1]["t"]
    arm = pd.read_csv(out / "arm.csv", sep=";")
    p = arm[["ee_x", "ee_y", "ee_z"]].to_numpy()
    v = np.linalg.norm(arm[["ee_vx", "ee_vy", "ee_vz"]].to_numpy(), axis=1)
    dist = np.linalg.norm(p - start, axis=1)
    during = (arm.t > t_home) & (arm.t < t_at_home - 0.02)
    assert dist[during.to_numpy()].max() > 0.01  # the peg was pulled out: the arm really travelled home
    at = arm.t.to_numpy() >= t_at_home
    # within the runtime's "at the origin pose" tolerances when it reported (one 10 ms state tick of slack)
    assert dist[at][0] < CFG.origin_position_tolerance + 0.01 * CFG.origin_speed_tolerance
    assert v[at][0] < 2 * CFG.origin_speed_tolerance
    hap = pd.read_csv(out / "haptic.csv", sep=";")
    h_end = hap[["h_x", "h_y", "h_z"]].to_numpy()[-1]
    assert np.linalg.norm(h_end) < CFG.origin_position_tolerance  # the handle is centred
    # nudging is off in home: the base parameters are in force from the home transition on
    base = AssistParams.base().as_vector()
    assist = hap[["guidance_scale", "workspace_scale", "haptic_resistance_scale", "insertion_helper_gain"]].to_numpy()
    assert np.allclose(assist[hap.t.to_numpy() > t_home + 0.1], base)


def test_pause_holds_the_arm_gates_nudging_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "pause"
    rec = _FixedNudge(insertion_helper_gain=0.7)  # acts only in contact: harmless on the way down
    summary = run_trial(TrialSpec(operator="scripted", recommender=rec, recommender_name="fixed", duration=20.0, seed=0,
                                  out=out, events=((1.5, "pause"), (2.5, "resume"))))
    recs = read_recommender_log(out / "recommender.jsonl")
    path = [(round(t, 3), a, b) for t, a, b in _supervisor_path(recs)]
    assert (1.5, "engaged", "pause") in path and (2.5, "pause", "engaged") in path
    arm = pd.read_csv(out / "arm.csv", sep=";")
    hap = pd.read_csv(out / "haptic.csv", sep=";")
    paused = ((arm.t > 1.52) & (arm.t < 2.5)).to_numpy()
    ref = arm[["ref_x", "ref_y", "ref_z"]].to_numpy()
    assert np.ptp(ref[paused], axis=0).max() == 0.0  # the arm holds its reference (no operator authority)
    before = ((arm.t > 1.0) & (arm.t < 1.5)).to_numpy()
    assert np.ptp(ref[before], axis=0).max() > 0.005  # ... which was moving before the pause
    assert np.abs(hap.loc[paused, ["fx", "fy", "fz"]].to_numpy()).max() == 0.0  # nothing rendered in pause
    gain = hap["insertion_helper_gain"].to_numpy()
    assert np.all(gain[paused] == AssistParams.base().insertion_helper_gain)  # gated: base parameters
    assert gain[before].max() == pytest.approx(0.7)
    decisions = [r["t"] for r in recs if r["kind"] == "decision"]
    assert decisions and not any(1.5 < t < 2.5 for t in decisions)  # no decisions while paused
    assert summary["success"]  # resumed and inserted
    assert any(r["kind"] == "note" and r["text"].startswith("resumed") for r in recs)


def test_clutch_freezes_the_command_and_release_reanchors_without_a_jump(tmp_path: Path) -> None:
    out = tmp_path / "clutch"
    summary = run_trial(TrialSpec(operator="scripted", duration=20.0, seed=0, out=out,
                                  events=((1.5, "clutch_on"), (2.5, "clutch_off"))))
    assert summary["clutch_events"] == 1 and summary["success"]
    arm = pd.read_csv(out / "arm.csv", sep=";")
    hap = pd.read_csv(out / "haptic.csv", sep=";")
    t = arm.t.to_numpy()
    held = (t > 1.55) & (t < 2.5)
    assert np.all(hap.loc[held, "clutch"] == 1) and np.all(hap.loc[t < 1.5, "clutch"] == 0)
    ref = arm[["ref_x", "ref_y", "ref_z"]].to_numpy()
    handle = hap[["h_x", "h_y", "h_z"]].to_numpy()
    # the reference settles on the frozen command (within the 20 ms channel delay) and stays there
    settled = (t > 1.6) & (t < 2.5)
    assert np.ptp(ref[settled], axis=0).max() < 1e-9
    moved = np.linalg.norm(handle[t < 2.5][-1] - handle[t >= 1.5][0])
    assert moved > 0.002  # the hand kept moving the (decoupled) handle
    assert np.abs(hap.loc[held, ["fx", "fy", "fz"]].to_numpy()).max() < 1e-9  # decoupled: nothing rendered
    # release re-anchors at the handle's pose: no jump of the command by the handle's travel
    s_ws = AssistParams.base().workspace_scale
    after = np.flatnonzero(t >= 2.5)[:10]  # the first 50 ms after the release
    step = np.abs(np.diff(ref[np.r_[after[0] - 1, after]], axis=0)).max()
    assert step < 0.2 * moved * s_ws  # a jump would be the full moved * s_ws


def test_scripted_events_are_validated() -> None:
    with pytest.raises(ParameterError, match="events\\[0\\].*'dance'"):
        LockstepRuntime(TrialSpec(operator="scripted", duration=1.0, events=((0.5, "dance"),)))
    with pytest.raises(ParameterError, match="events\\[0\\]: time"):
        LockstepRuntime(TrialSpec(operator="scripted", duration=1.0, events=((-1.0, "pause"),)))
    with pytest.raises(ParameterError, match="task = 'juggling'"):
        LockstepRuntime(TrialSpec(task="juggling", operator="scripted", duration=1.0))


def test_video_renders_the_head_camera_offscreen(tmp_path: Path) -> None:
    """A trial with ``video`` (``teleonudge plant run --video``): the head camera rendered
    offscreen (MUJOCO_GL = egl or osmesa, chosen in tests/conftest.py before mujoco is imported)
    at video_fps into an animated image of the configured size that changes as the arm moves."""
    import mujoco
    from PIL import Image

    from teleonudge.plant.scenes import build_arm_scene

    try:
        mujoco.Renderer(build_arm_scene().model, 16, 16).close()
    except Exception as exc:  # noqa: BLE001 - no GL context: EGL / OSMesa missing
        pytest.skip(f"no offscreen OpenGL backend (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): {exc}")
    out = tmp_path / "video"
    summary = run_trial(TrialSpec(operator="scripted", duration=1.0, seed=0, out=out, video=True))
    video = Path(summary["video"])
    assert video.exists() and video.parent == out and video.stem == "head_camera"
    img = Image.open(video)
    n = getattr(img, "n_frames", 1)
    assert n == int(np.ceil(1.0 * CFG.video_fps))  # frames at 0, 1/fps, ... < 1 s
    assert img.size == (CFG.video_width, CFG.video_height)
    frames = []
    for i in (0, n - 1):
        img.seek(i)
        frames.append(np.asarray(img.convert("RGB"), dtype=float))
    assert frames[0].std() > 5.0  # not a blank image
    assert np.abs(frames[-1] - frames[0]).mean() > 0.5  # the view changed as the arm moved down


def test_follower_places_a_training_cube(tmp_path: Path) -> None:
    """Pick and place with the follower: approach, grasp (gripper closed, both fingers on the
    cube), lift, transport (with clutching: the moves exceed the sigma.7's workspace), place
    (gripper opened) — the first cube ends up resting in the target area."""
    out = tmp_path / "training"
    rt = LockstepRuntime(TrialSpec(task="training", operator="follower", duration=12.0, seed=0, out=out))
    summary = rt.run()
    assert summary["placed"], summary
    notes = [r["text"] for r in read_recommender_log(out / "recommender.jsonl") if r["kind"] == "note"]
    placed = [n.split()[1] for n in notes if n.startswith("placed ")]
    first = placed[0]
    assert first == rt.coordinator.planner().plan(rt.start_pose[:3, 3]).sequence[0]  # the planner's first part
    pose = rt.scene.part_pose(first)
    assert rt.task.target_area.contains(pose[:2, 3]) and abs(pose[2, 3]) < 0.005  # still resting there
    assert rt.operator.clutch_cycles > 0
    assert notes.index("gripper closed") < notes.index("gripper opened") < notes.index(f"placed {first}")
    arm = pd.read_csv(out / "arm.csv", sep=";")
    assert arm["grasped"].max() == 1 and arm["gripper_width"].min() < 0.045  # squeezed a 40 mm cube


@pytest.mark.slow
def test_follower_grasps_lifts_and_inserts_a_shaft(tmp_path: Path) -> None:
    """Gearbox with the follower: the planner's first part (a shaft) is grasped out of its
    holder, lifted, carried to its seat and pushed into it."""
    rt = LockstepRuntime(TrialSpec(task="gearbox", operator="follower", duration=45.0, seed=0))
    rt.begin()
    lowest = np.inf
    lifted = False
    for k in range(1, 91):
        rt.advance(k * 500)
        st = rt.coordinator.state
        if rt.grasped == "shaft_large":
            z = rt.scene.part_pose("shaft_large")[2, 3]
            lifted |= z > 0.04
            seat_bottom = rt.task.place_pose("shaft_large")[2, 3]
            lowest = min(lowest, z - seat_bottom)
        if not st.placed:  # precedence: nothing but a shaft until one is seated (then its gears may follow)
            assert st.planner_next in ("shaft_large", "shaft_small", None)
    assert lifted
    assert lowest < 0.005  # within 5 mm of the seat's bottom, i.e. 13 mm deep in an 18 mm seat
