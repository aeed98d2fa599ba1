"""Storing a trial handed over as a scratch directory (studies/executors.py ``store``): renamed
into the study on one filesystem, copied across filesystems — the same bytes either way, the
final directory only ever complete, the result file as ``json.dump`` writes it."""

from __future__ import annotations

import errno
import json
import os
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
    spec = TrialSpec("M000", 1, "insertion", "base", 180.0, 1000 + i, peg="peg_medium", repetition=1)
    return TrialJob(spec, model_matched("M000"), "none", "", arm="none")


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
    monkeypatch.setattr(executors, "_copy_trial_dir", lambda *a: copies.append(a))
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
        import shutil

        shutil.rmtree(base, ignore_errors=True)


def test_copy_without_sendfile_reads_and_writes(tmp_path, monkeypatch):
    def no_sendfile(*a):
        raise OSError(errno.EINVAL, "not between these files")

    monkeypatch.setattr(os, "sendfile", no_sendfile)
    src = _scratch_trial(tmp_path / "shm")
    executors._copy_trial_dir(src, tmp_path / "copy")
    assert {p.name: p.read_bytes() for p in (tmp_path / "copy").iterdir()} == FILES


def test_a_failed_copy_leaves_no_final_directory_and_the_trial_pending(tmp_path, monkeypatch):
    src = _scratch_trial(tmp_path / "shm")
    monkeypatch.setattr(os, "rename", lambda a, b: (_ for _ in ()).throw(OSError(errno.EXDEV, "cross-device")))
    calls = []

    def failing_copy(a, b):
        calls.append(b)
        if len(calls) == 3:
            raise OSError(errno.ENOSPC, "disk full")
        return real_copy(a, b)

    real_copy = executors._copy_file
    monkeypatch.setattr(executors, "_copy_file", failing_copy)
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
