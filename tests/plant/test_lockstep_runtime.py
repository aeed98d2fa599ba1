"""The lockstep runtime: the closed bilateral loop inserts the peg (follower; none / bandit),
logs parse and survive SIGKILL, same seed -> identical logs, fused == stepwise, the CLI."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from teleonudge.models.config import ParameterError
from teleonudge.plant.logs import read_recommender_log, read_sensor_log
from teleonudge.plant.runtime import LockstepRuntime, TrialSpec, run_trial


def _insertion(tmp_path: Path, recommender: str, seed: int = 0) -> dict:
    from teleonudge.plant.cli import recommender_for

    rt = LockstepRuntime(TrialSpec(recommender_name=recommender, operator="follower", duration=180.0, seed=seed,
                                   out=tmp_path / recommender))
    # as `teleonudge plant run`: a Stackelberg leader is built on this trial's follower model
    rt.host(recommender_for(rt, recommender, np.random.default_rng([seed, 1])), recommender)
    out = rt.run()
    arm = pd.read_csv(tmp_path / recommender / "arm.csv", sep=";")
    assert out["success"] and out["completion_time"] < 180.0  # the thesis's 3 min limit
    forces = np.linalg.norm(arm[["ee_fx", "ee_fy", "ee_fz"]].to_numpy(), axis=1)
    assert forces.max() > 1.0  # contact forces were logged (the peg touched the hole)
    print(f"{recommender}: inserted after {out['completion_time']:.2f} s, max |F_ext| {forces.max():.1f} N, "
          f"decisions {out['decisions']}, fallbacks {out['fallbacks']}")
    return out


def test_follower_inserts_the_peg_without_recommender(tmp_path):
    out = _insertion(tmp_path, "none")
    assert out["decisions"] == 0


def test_follower_inserts_the_peg_with_the_bandit(tmp_path):
    out = _insertion(tmp_path, "bandit")
    assert out["decisions"] > 0
    recs = read_recommender_log(tmp_path / "bandit" / "recommender.jsonl")
    kinds = {r["kind"] for r in recs}
    assert {"trial", "input", "decision", "transition", "success", "target"} <= kinds


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_follower_inserts_over_seeds(tmp_path, seed):
    _insertion(tmp_path, "none", seed)


@pytest.mark.slow  # a leader decision costs ~10 ms of CPU at 2 Hz; the trial's physics dominates
def test_follower_inserts_the_peg_with_the_stackelberg_leader(tmp_path):
    out = _insertion(tmp_path, "stackelberg")
    assert out["decisions"] > 0


def test_stackelberg_without_a_follower_model_is_refused():
    from teleonudge.models.config import ConfigError
    from teleonudge.studies.recommenders import make_recommender

    # the leader reasons through the trial's follower model: without one there is nothing to build
    with pytest.raises(ConfigError, match="recommender 'stackelberg'.*follower model"):
        make_recommender("stackelberg", np.random.default_rng(0))


def _scripted(tmp_path: Path, name: str, seed: int = 5, fused: bool | None = None) -> Path:
    spec = TrialSpec(operator="scripted", duration=3.0, seed=seed, out=tmp_path / name, stop_when_done=False)
    rt = LockstepRuntime(spec)
    if fused is False:
        rt.core.fused = False
    rt.run()
    return tmp_path / name


def test_logs_parse_and_same_seed_gives_identical_logs(tmp_path):
    a = _scripted(tmp_path, "a")
    b = _scripted(tmp_path, "b")
    for name in ("arm.csv", "head.csv", "haptic.csv", "recommender.jsonl"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    arm = pd.read_csv(a / "arm.csv", sep=";")
    assert len(arm) == 600 and np.allclose(np.diff(arm["t"]), 0.005)  # 200 Hz over 3 s
    for name in ("head.csv", "haptic.csv"):
        df = pd.read_csv(a / name, sep=";")
        assert len(df) >= 590 and df.notna().all().all()
    for line in (a / "recommender.jsonl").read_text().splitlines():
        json.loads(line)
    summary = json.loads((a / "summary.json").read_text())
    assert summary["simulated_time"] == pytest.approx(3.0)


def test_fused_and_stepwise_paths_agree(tmp_path):
    """The compiled loop with mj_step inside and the Python-stepped loop run the same tick:
    bit-identical logs."""
    a = _scripted(tmp_path, "fused")
    b = _scripted(tmp_path, "stepwise", fused=False)
    assert (a / "arm.csv").read_bytes() == (b / "arm.csv").read_bytes()
    assert (a / "haptic.csv").read_bytes() == (b / "haptic.csv").read_bytes()


_CHILD = r"""
import os, sys
from teleonudge.plant.runtime import LockstepRuntime, TrialSpec
progress = os.open(sys.argv[2], os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
class Rt(LockstepRuntime):
    def _drain_logs(self):  # rows up to now handed to the writers (the fast path's hand-over)
        super()._drain_logs()
        os.pwrite(progress, ("%.6f\n" % self.time).encode().ljust(20), 0)  # unbuffered: survives the kill
Rt(TrialSpec(operator="scripted", duration=120.0, seed=2, out=sys.argv[1], stop_when_done=False)).run()
"""


def test_sigkill_leaves_parseable_logs_missing_at_most_a_second(tmp_path):
    out = tmp_path / "killed"
    prog = tmp_path / "progress"
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(out), str(prog)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 240
        while time.time() < deadline:
            time.sleep(0.5)
            if prog.exists() and prog.read_text().strip() and float(prog.read_text().split()[0]) > 3.0:
                break
            assert proc.poll() is None, proc.stderr.read().decode()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    t_reached = float(prog.read_text().split()[0])
    assert t_reached > 3.0
    for name in ("arm.csv", "head.csv", "haptic.csv"):
        df = read_sensor_log(out / name)
        assert len(df) > 0 and df["t"].max() >= t_reached - 1.0, (name, df["t"].max(), t_reached)
        pd.read_csv(out / name, sep=";")  # plain pandas too (an unterminated tail would be NaN-padded)
    recs = read_recommender_log(out / "recommender.jsonl")
    assert recs and recs[0]["kind"] == "trial"


def test_cli_runs_a_trial(tmp_path, teleonudge_cmd):
    out = tmp_path / "cli"
    r = subprocess.run([*teleonudge_cmd, "plant", "run", "--task", "insertion", "--recommender", "none", "--operator", "scripted",
                        "--duration", "8", "--out", str(out), "--json"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["success"] and (out / "arm.csv").exists()
    # the Stackelberg leader is built by studies/recommenders.py on the trial's follower model
    r = subprocess.run([*teleonudge_cmd, "plant", "run", "--recommender", "stackelberg", "--duration", "1.5", "--json",
                        "--out", str(tmp_path / "x")], capture_output=True, text=True, timeout=900)
    if r.returncode == 0:
        summary = json.loads(r.stdout.strip().splitlines()[-1])
        assert summary["recommender"] == "stackelberg" and summary["fallbacks"] == 0
        recs = read_recommender_log(tmp_path / "x" / "recommender.jsonl")
        assert any(rec["kind"] == "input" for rec in recs)  # the leader was asked (engaged, not gated)
    else:  # the leader room not importable
        assert r.returncode == 2 and "stackelberg" in r.stderr, r.stderr[-2000:]


def test_compiled_contact_queries_equal_the_scene_loops():
    """MujocoPlant.fingers_on / part_contact_force (one compiled pass over d.contact.geom, then
    mj_contactForce on the part's non-finger contacts) against Scene.finger_contacts /
    contact_force (Python loops over d.contact): equal, exactly, along an insertion trial —
    the held peg (both fingers), pegs resting in the rack, the peg in the hole."""
    rt = LockstepRuntime(TrialSpec(operator="follower", duration=20.0, seed=0))
    rt.begin()
    plant, scene = rt.plant, rt.scene
    seen_fingers, seen_force = set(), 0
    for k in range(0, 12000, 250):
        rt.advance(k)
        for part in scene.parts:
            n = plant.fingers_on(part)
            f = plant.part_contact_force(part)
            assert n == scene.finger_contacts(part)
            assert f == scene.contact_force(part, exclude_fingers=True)  # same terms, same order
            seen_fingers.add(n)
            seen_force += f > 0.0
    assert seen_fingers >= {0, 2} and seen_force > 0  # both kinds of contact were queried
    with pytest.raises(ParameterError, match="unknown part name"):
        plant.fingers_on("no_such_part")


def test_observation_vectors_equal_the_numpy_formulas():
    """The operator observation's vectors (one compiled call, _runtime_kernels.observation_vectors)
    against numpy: handle state and mapping origin copied, the seen tool point from the delayed
    TCP pose's z axis, the true one from the site (as LockstepRuntime.tool_point), the delayed
    contact wrench — bit for bit, at states of a trial; and the observation holds its own arrays."""
    from teleonudge.models import geometry as G

    rt = LockstepRuntime(TrialSpec(operator="follower", duration=20.0, seed=0))
    rt.begin()
    for k in (3000, 5000, 7000):
        rt.advance(k)
        c = rt.core
        obs = rt.operator_observation()
        Rd = G.quat_to_matrix(c.fb_delayed[3:7])  # unit already: the formula's column equals this one's
        seen = c.fb_delayed[0:3] + rt.tool_offset * np.array([2.0 * (c.fb_delayed[4] * c.fb_delayed[6] + c.fb_delayed[3] * c.fb_delayed[5]),
                                                               2.0 * (c.fb_delayed[5] * c.fb_delayed[6] - c.fb_delayed[3] * c.fb_delayed[4]),
                                                               1.0 - 2.0 * (c.fb_delayed[4] ** 2 + c.fb_delayed[5] ** 2)])
        assert np.array_equal(obs.handle_position, c.handle[0:3]) and np.array_equal(obs.handle_velocity, c.handle[3:6])
        assert np.array_equal(obs.handle_origin, c.mapping[0:3]) and np.array_equal(obs.contact_wrench, c.fb_delayed[7:13])
        assert np.array_equal(obs.tool_seen, seen) and np.allclose(obs.tool_seen, c.fb_delayed[0:3] + rt.tool_offset * Rd[:, 2], atol=1e-15)
        assert np.array_equal(obs.tool_true, rt.tool_point())
        assert obs.t == rt.time and obs.handle_margin == rt._handle_margin()
        before = c.handle[0:3].copy()
        obs.handle_position[:] = 99.0  # the observation's arrays are its own
        assert np.array_equal(c.handle[0:3], before) and not np.shares_memory(rt.operator_observation().handle_position, obs.handle_position)
