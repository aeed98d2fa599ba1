"""Trial scratch directories (/dev/shm) never outlive their run: the driver removes every
handed-over directory even when storing fails, and a killed run's are swept by the next one —
never a live process's."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from teleonudge.studies import executors
from teleonudge.studies.executors import LocalExecutor, sweep_scratch
from teleonudge.studies.participants import model_matched
from teleonudge.studies.protocol import TrialSpec
from teleonudge.studies.trial import TrialJob


def _dead_pid() -> int:
    """The pid of a process that has exited (and been reaped)."""
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _scratch(base: Path) -> list[str]:
    return sorted(p.name for p in base.iterdir() if p.name.startswith("teleonudge-trial-"))


@pytest.fixture
def shm(tmp_path, monkeypatch):
    """run_unit's scratch root moved to a directory of this test."""
    from teleonudge.studies import cache

    base = tmp_path / "shm"
    base.mkdir()
    monkeypatch.setattr(cache, "scratch_root", lambda: str(base))
    return base


def test_a_failing_store_leaves_no_scratch_directories(tmp_path, shm, monkeypatch):
    from teleonudge.studies import batch

    def fake_batch(jobs, context):  # a batched unit's trials: a log file each, no simulation
        for j in jobs:
            Path(j.out).mkdir(parents=True)
            (Path(j.out) / "arm.csv").write_text("t\n0\n")
        return [{"trial_id": j.spec.trial_id, "simulated_time": 1.0} for j in jobs]

    monkeypatch.setattr(batch, "run_batch", fake_batch)
    real_store = executors.store
    calls = []

    def failing_store(root, job, summary, logs):  # the unit's first trial is stored, the second fails
        calls.append(job.spec.trial_id)
        if len(calls) == 2:
            raise OSError("disk full")
        return real_store(root, job, summary, logs)

    monkeypatch.setattr(executors, "store", failing_store)
    jobs = [TrialJob(TrialSpec(f"P{i}", 1, "insertion", "base", 180.0, 10 + i, peg="peg_medium"), model_matched(f"P{i}"),
                     "none", "") for i in range(3)]
    dead = _dead_pid()
    (shm / f"teleonudge-trial-{dead}-{dead}-stale0").mkdir()  # a killed run's: swept when this run starts
    with pytest.raises(OSError, match="disk full"):
        LocalExecutor(workers=0, progress=False).run(tmp_path / "study", jobs, None, engine="batched", batch_size=3)
    assert len(calls) == 2 and _scratch(shm) == []
    own = tmp_path / "study" / ".scratch"  # where this run's trials were written
    assert not own.exists() or _scratch(own) == []
    assert len(executors.pending(tmp_path / "study", jobs)) == 2  # the stored trial stays done


def test_trials_are_written_in_the_studys_scratch_and_renamed_into_place(tmp_path, shm, monkeypatch):
    """Local runs write under the study's hidden .scratch (one filesystem with the study, so a
    finished trial is renamed, not copied); a killed run's directories there are swept by the next
    run, and the log readers never take them (nor a *.partial directory) for trials."""
    from teleonudge.studies import batch
    from teleonudge.studies.metrics import find_trial_dirs

    seen = []

    def fake_batch(jobs, context):
        for j in jobs:
            seen.append(Path(j.out))
            Path(j.out).mkdir(parents=True)
            for name in ("arm.csv", "recommender.jsonl"):
                (Path(j.out) / name).write_text("t\n0\n")
        return [{"trial_id": j.spec.trial_id, "simulated_time": 1.0} for j in jobs]

    monkeypatch.setattr(batch, "run_batch", fake_batch)
    root = tmp_path / "study"
    dead = _dead_pid()
    stale = root / ".scratch" / f"teleonudge-trial-{dead}-{dead}-stale0" / "t0"
    stale.mkdir(parents=True)
    for name in ("arm.csv", "recommender.jsonl"):
        (stale / name).write_text("t\n0\n")
    partial = root / "logs" / "none" / "X" / "X-01.partial"
    partial.mkdir(parents=True)
    for name in ("arm.csv", "recommender.jsonl"):
        (partial / name).write_text("t\n0\n")
    assert find_trial_dirs(root) == []  # neither a scratch nor a partial directory is a trial
    jobs = [TrialJob(TrialSpec(f"P{i}", 1, "insertion", "base", 180.0, 10 + i, peg="peg_medium"), model_matched(f"P{i}"),
                     "none", "") for i in range(2)]
    LocalExecutor(workers=0, progress=False).run(root, jobs, None, engine="batched", batch_size=2)
    assert all(root / ".scratch" in p.parents for p in seen) and _scratch(shm) == []
    assert not (root / ".scratch").exists()  # the stale directory swept, this run's renamed away
    assert [d.name for d in find_trial_dirs(root)] == sorted(executors.log_dir(root, j).name for j in jobs)


def test_the_sweep_removes_dead_runs_directories_and_keeps_live_ones(tmp_path):
    dead, live = _dead_pid(), os.getpid()
    names = {
        "dead": f"teleonudge-trial-{dead}-{dead}-abc123",
        "live_owner": f"teleonudge-trial-{live}-{dead}-def456",  # the driver lives: its worker's handover
        "live_worker": f"teleonudge-trial-{dead}-{live}-ghi789",  # still being written
        "legacy_old": "teleonudge-trial-1_yenh1b",  # named before owners were recorded
        "legacy_fresh": "teleonudge-trial-4doj2ohu",
        "other": "teleonudge-bench-xyz",
    }
    for n in names.values():
        (tmp_path / n / "t0").mkdir(parents=True)
        (tmp_path / n / "t0" / "arm.csv").write_text("t\n")
    old = time.time() - 2 * 3600
    for p in [tmp_path / names["legacy_old"], *(tmp_path / names["legacy_old"]).rglob("*")]:
        os.utime(p, (old, old))
    removed = sweep_scratch(tmp_path, legacy_age=3600.0)
    assert sorted(p.name for p in removed) == sorted([names["dead"], names["legacy_old"]])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        names[k] for k in ("live_owner", "live_worker", "legacy_fresh", "other"))


def test_scratch_directories_name_their_owner(shm, monkeypatch):
    from teleonudge.studies import batch

    seen = []

    def fake_batch(jobs, context):
        seen.append(Path(jobs[0].out).parent.name)
        for j in jobs:
            Path(j.out).mkdir(parents=True)
        return [{} for _ in jobs]

    monkeypatch.setattr(batch, "run_batch", fake_batch)
    job = TrialJob(TrialSpec("P0", 1, "insertion", "base", 180.0, 1, peg="peg_medium"), model_matched("P0"), "none", "")
    out = executors.run_unit(executors.WorkUnit((job,), "batched"), None, packed=False, owner=12345)
    assert seen[0].startswith(f"teleonudge-trial-12345-{os.getpid()}-")
    executors._discard(out)
    assert _scratch(shm) == []


def test_results_of_pool_units_never_stored_are_removed(tmp_path, shm, monkeypatch):
    """The pool's units that finished while the driver failed (or was interrupted) are not left in
    /dev/shm. A thread pool stands in for the process pool (same futures, same driver code)."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from teleonudge.studies import trial

    class Pool(ThreadPoolExecutor):
        def __init__(self, max_workers, mp_context=None):
            super().__init__(max_workers)

    all_ran = threading.Barrier(3, timeout=30)

    def fake_trial(job, context):
        Path(job.out).mkdir(parents=True)
        (Path(job.out) / "arm.csv").write_text("t\n")
        all_ran.wait()  # every unit has its scratch directory before the driver stores any
        return {"trial_id": job.spec.trial_id}

    def failing_store(root, job, summary, logs):
        raise KeyboardInterrupt  # Ctrl-C while storing the first unit

    monkeypatch.setattr(executors, "ProcessPoolExecutor", Pool)
    monkeypatch.setattr(executors, "_pin_numeric_threads", lambda: None)
    monkeypatch.setattr(trial, "run_model_trial", fake_trial)
    monkeypatch.setattr(executors, "store", failing_store)
    jobs = [TrialJob(TrialSpec(f"P{i}", 1, "insertion", "base", 180.0, 10 + i, peg="peg_medium"), model_matched(f"P{i}"),
                     "none", "") for i in range(3)]
    with pytest.raises(KeyboardInterrupt):
        LocalExecutor(workers=3, progress=False).run(tmp_path / "study", jobs, None, engine="exact")
    assert _scratch(shm) == []


def test_simulated_trials_close_their_logs_without_fsync(tmp_path, monkeypatch):
    """A simulated trial's logs are the plant's format and flush policy without the fsync on
    close (they can be made again from the seed; four fsyncs cost milliseconds on a disk)."""
    from teleonudge.studies.trial import StudyContext, _ModelTrial

    job = TrialJob(TrialSpec("P0", 1, "insertion", "base", 180.0, 3, peg="peg_medium"), model_matched("P0"), "none",
                   str(tmp_path / "t"))
    trial = _ModelTrial(job, StudyContext(), batched=True)
    trial.logs.recommender.note(0.0, "x")
    synced = []
    monkeypatch.setattr(os, "fsync", lambda fd: synced.append(fd))
    trial.logs.close()
    assert synced == [] and trial.logs.arm.config.fsync_on_close is False
    assert (tmp_path / "t" / "recommender.jsonl").read_bytes().endswith(b"\n")  # flushed on close all the same
