"""The in-process executor (workers = 0, the CLI's in-process path) runs BLAS on one thread, as
its pool and Ray workers do and as the study benchmark measures; the caller's setting is restored."""

from __future__ import annotations

import sys

import pytest

from teleonudge.studies import executors
from teleonudge.studies.executors import LocalExecutor, Progress, WorkUnit


@pytest.mark.parametrize("without_threadpoolctl", [False, True])
def test_in_process_units_run_blas_on_one_thread(monkeypatch, without_threadpoolctl):
    threadpoolctl = pytest.importorskip("threadpoolctl")
    import scipy.linalg  # noqa: F401 - both OpenBLAS builds loaded

    def blas_threads() -> list[int]:
        return [i["num_threads"] for i in threadpoolctl.threadpool_info() if i["internal_api"] == "openblas"]

    seen = []

    def fake_run_unit(unit, context, packed=True, owner=None, scratch_base=None):
        seen.append(blas_threads())
        return []

    monkeypatch.setattr(executors, "run_unit", fake_run_unit)
    if without_threadpoolctl:  # the fallback: OpenBLAS's own get/set functions
        monkeypatch.setitem(sys.modules, "threadpoolctl", None)
    with threadpoolctl.threadpool_limits(limits=2):  # the caller's setting (2 cores here)
        before = blas_threads()
        if not before or max(before) < 2:
            pytest.skip("OpenBLAS here runs one thread anyway")
        units = [WorkUnit((), "exact"), WorkUnit((), "exact")]
        LocalExecutor(workers=0, progress=False).map_units(units, None, lambda u, r: None,
                                                           Progress(0, enabled=False))
        after = blas_threads()
    assert seen == [[1] * len(before)] * 2
    assert after == before
