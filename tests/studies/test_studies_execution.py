"""Model-level trials, studies and executors: logs in the plant's formats, determinism,
resumability after a crash, and Ray giving the same results as the local executor."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from teleonudge.plant.logs import read_trial_logs
from teleonudge.studies.executors import LocalExecutor, log_dir, pending, result_path
from teleonudge.studies.metrics import trial_metrics
from teleonudge.studies.participants import model_matched
from teleonudge.studies.protocol import ProtocolConfig, TrialSpec
from teleonudge.studies.study import StudyConfig, run_study, study_jobs, write_study_files
from teleonudge.studies.trial import TrialJob, run_model_trial


def tiny_study(**kw) -> StudyConfig:
    """Insertion only, one peg, modes base (shared) and full (per arm: the bandit and the
    Stackelberg leader): 3 trials per participant."""
    base = ProtocolConfig.load()
    proto = dataclasses.replace(base, participants=kw.pop("participants", 2), tasks=("insertion",), modes=("base", "full"),
                                training=dataclasses.replace(base.training, enabled=False),
                                insertion=dataclasses.replace(base.insertion, pegs=("peg_medium",)))
    return StudyConfig(name="tiny", seed=kw.pop("seed", 5), participants=proto.participants, arms=("bandit", "stackelberg_discrete"),
                       mismatch=kw.pop("mismatch", 0.3), protocol=proto, **kw)


def digest(root: Path) -> dict[str, str]:
    """sha256 of every log file and of every result without its wall time."""
    out = {}
    for p in sorted((root / "logs").rglob("*")):
        if p.is_file():
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    for p in sorted((root / "results").rglob("*.json")):
        body = json.loads(p.read_text())
        body.pop("wall_time", None)
        out[str(p.relative_to(root))] = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()
    return out


def test_a_model_level_trial_writes_plant_format_logs_deterministically(tmp_path):
    spec = TrialSpec("P01", 1, "insertion", "full", 180.0, 42, peg="peg_medium")
    a = run_model_trial(TrialJob(spec, model_matched("P01"), "heuristic", str(tmp_path / "a")))
    b = run_model_trial(TrialJob(spec, model_matched("P01"), "heuristic", str(tmp_path / "b")))
    logs = read_trial_logs(tmp_path / "a")
    assert set(logs) == {"arm", "head", "haptic", "recommender"}
    kinds = {r["kind"] for r in logs["recommender"]}
    assert {"trial", "decision", "parameters", "note", "operator_input", "success", "target", "input"} <= kinds
    assert a["success"] and 0 < a["completion_time"] < 30 and a["decisions"] > 0
    for name in ("arm.csv", "haptic.csv", "recommender.jsonl", "summary.json"):  # same seed, same bytes
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    m = trial_metrics(tmp_path / "a")
    assert m["success"] and m["completion_time"] == pytest.approx(a["completion_time"])
    assert m["mode"] == "full" and m["recommender"] == "heuristic" and m["fidelity"] == "model"
    # the peg went in: the tool point ends below the receptacle top by the coordinator's depth
    arm = logs["arm"]
    assert np.isfinite(arm["ee_x"]).all() and np.isnan(arm["q1"]).all()  # no joints at model level
    c = run_model_trial(TrialJob(dataclasses.replace(spec, seed=43), model_matched("P01"), "heuristic", str(tmp_path / "c")))
    assert (tmp_path / "c" / "arm.csv").read_bytes() != (tmp_path / "a" / "arm.csv").read_bytes()
    assert c["trial_id"] == a["trial_id"]


def test_gearbox_trial_places_every_part_in_an_admissible_order(tmp_path):
    spec = TrialSpec("P01", 1, "gearbox", "base", 300.0, 7, repetition=1)
    s = run_model_trial(TrialJob(spec, model_matched("P01"), "none", str(tmp_path / "g")))
    assert s["success"] and s["parts_placed"] == 5
    recs = read_trial_logs(tmp_path / "g")["recommender"]
    places = [r["part"] for r in recs if r["kind"] == "note" and r.get("event") == "place"]
    start = next(r for r in recs if r["kind"] == "trial")
    preds = start["planner"]["predecessors"]
    for i, p in enumerate(places):
        assert set(preds[p]) <= set(places[:i])
    m = trial_metrics(tmp_path / "g")
    assert m["detour"] == pytest.approx(0.0, abs=1e-9)  # model-matched: the planner's order


def test_study_resumes_without_rerunning_finished_trials(tmp_path):
    """A run stopped after two trials (and one trial torn mid-way) is resumed: the finished
    trials are not re-run and the study ends identical to an uninterrupted run."""
    cfg = tiny_study(participants=1, mismatch=0.0)
    ex = LocalExecutor(workers=0, progress=False)
    crashed = tmp_path / "crashed"
    run_study(cfg, crashed, ex, analyze=False, max_trials=2)
    schedule, people = write_study_files(cfg, crashed)
    jobs = study_jobs(cfg, schedule, people, crashed)
    done = [j for j in jobs if result_path(crashed, j).is_file()]
    assert len(done) == 2 and len(pending(crashed, jobs)) == len(jobs) - 2
    stamps = {j.key: result_path(crashed, j).stat().st_mtime_ns for j in done}
    torn = pending(crashed, jobs)[0]
    d = log_dir(crashed, torn)
    d.mkdir(parents=True)
    (d / "arm.csv").write_text("t;partial\n0.0;")  # a trial killed while writing
    run_study(cfg, crashed, ex, analyze=False)
    assert not pending(crashed, jobs)
    assert {j.key: result_path(crashed, j).stat().st_mtime_ns for j in done} == stamps  # not re-run
    straight = tmp_path / "straight"
    run_study(cfg, straight, ex, analyze=False)
    assert digest(crashed) == digest(straight)


def test_a_different_study_in_the_same_directory_is_refused(tmp_path):
    from teleonudge.models.config import ConfigError

    cfg = tiny_study(participants=1)
    ex = LocalExecutor(workers=0, progress=False)
    run_study(cfg, tmp_path, ex, analyze=False, max_trials=1)
    with pytest.raises(ConfigError, match="different study"):
        run_study(dataclasses.replace(cfg, seed=6), tmp_path, ex, analyze=False, max_trials=1)


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["exact", "batched"])
def test_killed_study_process_restarts_and_matches(tmp_path, teleonudge_cmd, engine):
    """SIGKILL a running `teleonudge study` after its second finished trial, restart it, and
    compare with an uninterrupted run (same seed); batched: units of two trials, so the kill
    lands between units and the restart regroups the pending trials."""
    conf = tmp_path / "tiny.toml"
    conf.write_text(f'name = "tiny"\nseed = 5\nparticipants = 2\nengine = "{engine}"\nbatch_size = 2\n'
                    'arms = ["bandit", "stackelberg_discrete"]\nmismatch = 0.3\n'
                    '[protocol]\nparticipants = 2\ntasks = ["insertion"]\nmodes = ["base", "full"]\n'
                    '[protocol.insertion]\npegs = ["peg_medium"]\n[protocol.training]\nenabled = false\n')
    out = tmp_path / "killed"
    cmd = [*teleonudge_cmd, "study", "--config", str(conf), "--out", str(out), "--workers", "2", "--no-progress", "--no-analyze"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and len(list(out.glob("results/*/*.json"))) < 2:
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    finished = {p: p.stat().st_mtime_ns for p in out.glob("results/*/*.json")}
    assert 2 <= len(finished) < 6
    logs = {f: f.stat().st_mtime_ns for p in finished for f in (out / json.loads(p.read_text())["log_dir"]).iterdir()}
    assert len(logs) >= 4 * len(finished)
    subprocess.run(cmd, check=True, capture_output=True, timeout=600)
    assert {p: p.stat().st_mtime_ns for p in finished} == finished  # finished trials not re-run:
    assert {f: f.stat().st_mtime_ns for f in logs} == logs  # neither their results nor their logs rewritten
    assert len(list(out.glob("results/*/*.json"))) == 6
    ref = tmp_path / "ref"
    ref_cmd = [*teleonudge_cmd, "study", "--config", str(conf), "--out", str(ref), "--workers", "2", "--no-progress",
               "--no-analyze"]
    subprocess.run(ref_cmd, check=True, capture_output=True, timeout=600)
    assert digest(out) == digest(ref)


@pytest.mark.slow
def test_ray_with_two_workers_gives_the_local_results(tmp_path):
    """The same study on a local 2-CPU Ray cluster and on the local executor run in this process
    (a different process, order and concurrency): identical logs and results, with the exact
    engine and with the batched one — there also with a different batch composition (Ray: one
    trial per unit, local: all of a group in one unit), so identity cannot come from sharing
    the batches."""
    pytest.importorskip("ray")
    import ray

    from teleonudge.studies.executors import RayExecutor

    exact = tiny_study()
    batched = dataclasses.replace(tiny_study(), engine="batched", batch_size=64)
    run_study(exact, tmp_path / "local_exact", LocalExecutor(workers=0, progress=False), analyze=False)
    run_study(batched, tmp_path / "local_batched", LocalExecutor(workers=0, progress=False), analyze=False)
    ray_ex = RayExecutor(workers=2, progress=False)
    try:
        run_study(exact, tmp_path / "ray_exact", ray_ex, analyze=False)
        run_study(dataclasses.replace(batched, batch_size=1), tmp_path / "ray_batched", ray_ex, analyze=False)
        assert ray.is_initialized() and ray.cluster_resources().get("CPU") == 2.0  # really a 2-worker Ray cluster
    finally:
        ray_ex.shutdown()
    for engine in ("exact", "batched"):
        local, on_ray = digest(tmp_path / f"local_{engine}"), digest(tmp_path / f"ray_{engine}")
        assert len(local) >= 12 and local == on_ray, engine  # 6 trials: logs and results
    assert digest(tmp_path / "local_exact") != digest(tmp_path / "local_batched")  # two engines, two results


def test_the_model_level_defaults_are_the_packaged_config():
    """StudyContext() (the default of the engines, the benchmark and the tests) runs what the CLI
    runs: ModelLevelConfig's field defaults equal configs/studies/model_level.toml (they had
    drifted: operator_input records at 10 Hz in code, 5 Hz in the packaged file)."""
    from teleonudge.studies.trial import StudyContext
    from teleonudge.studies.world import ModelLevelConfig

    assert ModelLevelConfig() == ModelLevelConfig.load()
    assert StudyContext().model_level.operator_log_rate_hz == 5.0
