"""Storing a trial handed over as a scratch directory (studies/executors.py ``store``): renamed
into the study on one filesystem, copied (shutil.copytree) across filesystems — the same bytes either way, the
final directory only ever complete, the result file as ``json.dump`` writes it."""

from __future__ import annotations

import errno
import json
import os
import shutil
import stat
from pathlib import Path

import pytest

from teleonudge.studies import executors
from teleonudge.studies.participants import model_matched
from teleonudge.studies.protocol import TrialSpec
from teleonudge.studies.trial import TrialJob

FILES = {"arm.csv": b"t;q1\n0.0;1.5\n" * 3000, "head.csv": b"t\n", "recommender.jsonl": b'{"kind":"note","t":0.0}\n',
         "summary.json": b"{}\n", "empty.txt": b""}


def _job(i: int = 0) -> TrialJob:
    spec = TrialSpec(f"M{i:03d}", 1, "insertion", "base", 180.0, 1000 + i, peg="peg_medium", repetition=1)
    return TrialJob(spec, model_matched(f"M{i:03d}"), "none", "", arm="none")


def _scratch_trial(base: Path, name: str = "t0") -> Path:
    unit = base / "teleonudge-trial-1-1-abc"
    d = unit / name
    d.mkdir(parents=True)
    for n, b in FILES.items():
        (d / n).write_bytes(b)
    os.chmod(d / "head.csv", 0o600)
    return d


def _check_stored(root: Path, job: TrialJob, summary: dict) -> Path:
    final = executors.log_dir(root, job)
    assert {p.name: p.read_bytes() for p in final.iterdir()} == FILES
    assert stat.S_IMODE((final / "head.csv").stat().st_mode) == 0o600  # permission bits kept
    assert not final.with_name(final.name + ".partial").exists()
    res = executors.result_path(root, job)
    body = {**summary, "log_dir": str(final.relative_to(root))}
    with open(res.with_suffix(".ref"), "w") as fh:  # the reference: json.dump, as store wrote before
        json.dump(body, fh, sort_keys=True, indent=1)
        fh.write("\n")
    assert res.read_bytes() == res.with_suffix(".ref").read_bytes()
    assert executors.pending(root, [job]) == []
    return final


SUMMARY = {"trial_id": "x", "simulated_time": 4.5, "nested": {"b": [1, 2.5], "a": None}, "success": True}


def test_same_filesystem_is_one_rename(tmp_path, monkeypatch):
    src = _scratch_trial(tmp_path / "shm")
    copies = []
    monkeypatch.setattr(executors.shutil, "copytree", lambda *a, **k: copies.append(a))
    executors.store(tmp_path / "study", _job(), SUMMARY, str(src))
    _check_stored(tmp_path / "study", _job(), SUMMARY)
    assert copies == [] and not src.exists() and not src.parent.exists()  # the unit's scratch went with its last trial


def test_across_filesystems_the_copy_is_byte_identical(tmp_path, monkeypatch):
    src = _scratch_trial(tmp_path / "shm")
    (src / "sub").mkdir()  # not written by today's engines; copied as copytree would
    (src / "sub" / "x.bin").write_bytes(b"\0\1\2")
    real_rename = os.rename

    def rename(a, b):
        if Path(a) == src:
            raise OSError(errno.EXDEV, "Invalid cross-device link")
        return real_rename(a, b)

    monkeypatch.setattr(os, "rename", rename)
    root = tmp_path / "study"
    executors.store(root, _job(), SUMMARY, str(src))
    final = executors.log_dir(root, _job())
    assert (final / "sub" / "x.bin").read_bytes() == b"\0\1\2"
    (final / "sub" / "x.bin").unlink()
    (final / "sub").rmdir()
    _check_stored(root, _job(), SUMMARY)
    assert not src.parent.exists()


@pytest.mark.skipif(not os.path.isdir("/dev/shm") or not os.access("/dev/shm", os.W_OK), reason="no /dev/shm")
def test_real_scratch_on_dev_shm_into_a_study_elsewhere(tmp_path):
    import tempfile

    base = Path(tempfile.mkdtemp(dir="/dev/shm"))
    try:
        src = _scratch_trial(base)
        executors.store(tmp_path / "study", _job(), SUMMARY, str(src))  # copied when tmp_path is on disk
        _check_stored(tmp_path / "study", _job(), SUMMARY)
        assert not src.exists()
    finally:
        shutil.rmtree(base, ignore_errors=True)


def test_a_failed_copy_leaves_no_final_directory_and_the_trial_pending(tmp_path, monkeypatch):
    src = _scratch_trial(tmp_path / "shm")
    monkeypatch.setattr(os, "rename", lambda a, b: (_ for _ in ()).throw(OSError(errno.EXDEV, "cross-device")))
    calls = []
    real_copytree = executors.shutil.copytree

    def failing_copy(a, b):  # the third file does not fit
        calls.append(b)
        if len(calls) == 3:
            raise OSError(errno.ENOSPC, "disk full")
        return shutil.copy2(a, b)

    monkeypatch.setattr(executors.shutil, "copytree", lambda a, b: real_copytree(a, b, copy_function=failing_copy))
    root = tmp_path / "study"
    with pytest.raises(OSError, match="disk full"):
        executors.store(root, _job(), SUMMARY, str(src))
    final = executors.log_dir(root, _job())
    assert not final.exists() and final.with_name(final.name + ".partial").is_dir()  # swept by the next run
    assert executors.pending(root, [_job()]) == [_job()]
    assert src.is_dir()  # the driver's _discard removes it (test_studies_scratch)


def test_other_rename_errors_are_not_taken_for_another_filesystem(tmp_path, monkeypatch):
    src = _scratch_trial(tmp_path / "shm")

    def rename(a, b):
        raise PermissionError(errno.EACCES, "denied")

    monkeypatch.setattr(os, "rename", rename)
    with pytest.raises(PermissionError):
        executors.store(tmp_path / "study", _job(), SUMMARY, str(src))
    assert not executors.log_dir(tmp_path / "study", _job()).exists()
    assert executors.pending(tmp_path / "study", [_job()]) == [_job()]


# --- result files committed in the background during a run -------------------------------------------------


def _fake_batch(jobs, context):  # a batched unit's trials: a log file each, no simulation
    for j in jobs:
        Path(j.out).mkdir(parents=True)
        (Path(j.out) / "arm.csv").write_text("t\n0\n")
    return [{"trial_id": j.spec.trial_id, "simulated_time": 1.0} for j in jobs]


@pytest.fixture
def fake_engine(tmp_path, monkeypatch):
    from teleonudge.studies import batch, cache

    base = tmp_path / "shm"
    base.mkdir()
    monkeypatch.setattr(cache, "scratch_root", lambda: str(base))
    monkeypatch.setattr(batch, "run_batch", _fake_batch)
    return [_job(i) for i in range(6)]


def test_a_run_commits_every_result_before_it_returns(tmp_path, fake_engine, monkeypatch):
    monkeypatch.setattr(executors._ResultCommitter, "MAX_PENDING", 2)  # the driver waits for the oldest
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd)))
    root = tmp_path / "study"
    res = executors.LocalExecutor(workers=0, progress=False).run(root, fake_engine, None, engine="batched", batch_size=4)
    assert sorted(res) == sorted(j.key for j in fake_engine) and executors.pending(root, fake_engine) == []
    assert len(synced) == len(fake_engine)  # one fsync per result file, as inline
    assert not list(root.rglob("*.tmp")) and executors._COMMITTER.get() is None


def test_a_failed_commit_fails_the_run_and_leaves_that_trial_pending(tmp_path, fake_engine, monkeypatch):
    real_fsync = os.fsync
    calls = []

    def fsync(fd):
        calls.append(fd)
        if len(calls) == 2:
            raise OSError(errno.EIO, "I/O error")
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    root = tmp_path / "study"
    with pytest.raises(OSError, match="I/O error"):
        executors.LocalExecutor(workers=0, progress=False).run(root, fake_engine, None, engine="batched", batch_size=6)
    left = executors.pending(root, fake_engine)
    assert fake_engine[1] in left and fake_engine[0] not in left
    assert list(root.rglob("*.tmp"))  # the uncommitted one (removed by the next run)
    monkeypatch.setattr(os, "fsync", real_fsync)
    executors.LocalExecutor(workers=0, progress=False).run(root, fake_engine, None, engine="batched", batch_size=6)
    assert executors.pending(root, fake_engine) == [] and not list(root.rglob("*.tmp"))


def test_stale_temporary_results_of_pending_trials_are_removed(tmp_path):
    root = tmp_path / "study"
    done, todo = _job(0), _job(1)
    for j in (done, todo):
        res = executors.result_path(root, j)
        res.parent.mkdir(parents=True, exist_ok=True)
        (res.parent / (res.name + "ab12_xyz.tmp")).write_text("{")
    executors._remove_uncommitted(root, [todo])
    names = sorted(p.name for p in executors.result_path(root, done).parent.iterdir())
    assert names == [executors.result_path(root, done).name + "ab12_xyz.tmp"]
