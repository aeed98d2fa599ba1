"""Executors: run a study's trials locally (a process pool) or on a Ray cluster, resumably.

A *work unit* is a list of :class:`~teleonudge.studies.trial.TrialJob` run together by one
worker (one trial for the exact engine; many for a batched engine). The worker runs each trial
into a scratch directory, packs the trial's log directory into bytes and returns
``(summary, packed logs)`` (or, on the same machine, the scratch directory's path); the driver
unpacks them (or renames / copies the directory) under the study's ``logs/`` and then writes
the trial's result file ``results/<arm>/<trial_id>.json`` atomically (temporary file, then
``os.replace``; fsync'd first, on a background thread during a run). A result file exists
only for a trial whose logs are complete, so after a crash of the process :func:`pending`
re-runs exactly the trials without one (their partial log directories are removed first). The
logs of a simulated trial are not fsync'd (they can be made again from the seed): after an OS
crash or power loss, a result file may outlive its trial's logs — delete that trial's result
to have it re-run. Trials are deterministic functions of their job (seeds, participant,
recommender), so the order, the executor and interruptions change nothing in the results; the
local and the Ray executor share this driver-side code and therefore write identical files.

Scratch directories (``teleonudge-trial-<owner pid>-<worker pid>-*``: under the study's hidden
``.scratch`` for the local executor, so that a finished trial is renamed into place, and under
/dev/shm when it exists for Ray workers) belong to the process that removes them: the worker when it packs the logs, else the
driver, which removes every handed-over one whatever happens (a failed store, Ctrl-C, results of
units not yet stored); those of a killed run are swept when the next run starts
(:func:`sweep_scratch`: only directories whose owner and worker processes are both gone).

Progress goes to stderr as one line per finished unit (done/total, rate, ETA).
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import errno
import io
import json
import os
import re
import shutil
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

from teleonudge.models.config import ConfigError, ParameterError

__all__ = [
    "WorkUnit",
    "result_path",
    "log_dir",
    "pending",
    "run_unit",
    "store",
    "sweep_scratch",
    "one_numeric_thread",
    "Progress",
    "LocalExecutor",
    "RayExecutor",
    "make_executor",
]


@dataclasses.dataclass(frozen=True)
class WorkUnit:
    """Trials one worker runs together; ``engine`` names the runner ("exact" or "batched"), or
    "prepare" (derive and cache what the trials need, run nothing)."""

    jobs: tuple[Any, ...]
    engine: str = "exact"

    @property
    def size(self) -> int:
        return len(self.jobs)


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def result_path(root: str | Path, job: Any) -> Path:
    return Path(root) / "results" / _safe(job.arm or job.recommender) / f"{_safe(job.spec.trial_id)}.json"


def log_dir(root: str | Path, job: Any) -> Path:
    return Path(root) / "logs" / _safe(job.arm or job.recommender) / _safe(job.spec.participant) / _safe(job.spec.trial_id)


def pending(root: str | Path, jobs: Iterable[Any]) -> list[Any]:
    """The jobs without a result file (finished trials are never re-run)."""
    return [j for j in jobs if not result_path(root, j).is_file()]


def _pack(directory: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz", compresslevel=1) as tar:
        for p in sorted(directory.iterdir()):
            info = tar.gettarinfo(str(p), arcname=p.name)
            info.mtime = 0  # packed bytes do not depend on when the trial ran
            with p.open("rb") as fh:
                tar.addfile(info, fh)
    return buf.getvalue()


def _unpack(data: bytes, directory: Path) -> None:
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
        for member in tar.getmembers():
            if not member.isfile() or "/" in member.name or member.name.startswith("."):
                raise ConfigError(f"packed trial logs hold an unexpected entry {member.name!r}")
        tar.extractall(directory, filter="data")


_SCRATCH_PREFIX = "teleonudge-trial-"
_STUDY_SCRATCH = ".scratch"  # a study's own scratch directory (hidden: the log readers skip it)
_SCRATCH_NAME = re.compile(r"^teleonudge-trial-(\d+)-(\d+)-[A-Za-z0-9_]+$")
_LEGACY_NAME = re.compile(r"^teleonudge-trial-[A-Za-z0-9_]{8}$")  # before owners were named: no pid


def _scratch_base() -> str:
    from .cache import scratch_root

    return scratch_root() or tempfile.gettempdir()


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def _newest_mtime(path: Path) -> float:
    newest = path.stat().st_mtime
    for dirpath, dirnames, filenames in os.walk(path):
        for name in dirnames + filenames:
            try:
                newest = max(newest, os.lstat(os.path.join(dirpath, name)).st_mtime)
            except OSError:
                pass
    return newest


def sweep_scratch(base: str | Path | None = None, legacy_age: float = 3600.0) -> list[Path]:
    """Remove the trial scratch directories under ``base`` (default: where :func:`run_unit` puts
    them) left by runs that were killed: those whose owner (the process that was to remove it)
    and worker processes are both gone — never a live process's. Directories named before owners
    were recorded (no pid) are removed when nothing in them changed for ``legacy_age`` seconds.
    Returns the directories removed. (Process ids are this machine's; a dead pid reused by another
    process only keeps a stale directory a while longer.)"""
    base = Path(_scratch_base() if base is None else base)
    removed = []
    try:
        entries = list(base.iterdir())
    except OSError:
        return removed
    now = time.time()
    for d in entries:
        if not d.name.startswith(_SCRATCH_PREFIX) or d.is_symlink() or not d.is_dir():
            continue
        m = _SCRATCH_NAME.match(d.name)
        try:
            if m:
                stale = not _alive(int(m.group(1))) and not _alive(int(m.group(2)))
            else:
                stale = bool(_LEGACY_NAME.match(d.name)) and now - _newest_mtime(d) > legacy_age
        except OSError:
            continue
        if stale:
            shutil.rmtree(d, ignore_errors=True)
            removed.append(d)
    return removed


def _discard(results: Iterable[tuple[Any, bytes | str]]) -> None:
    """Remove the scratch directories of handed-over logs (paths; packed bytes need nothing):
    the driver's cleanup for results it did not (or not completely) store."""
    for _, logs in results:
        if isinstance(logs, str):
            trial = Path(logs)
            unit = trial.parent
            shutil.rmtree(unit if unit.name.startswith(_SCRATCH_PREFIX) else trial, ignore_errors=True)


def run_unit(unit: WorkUnit, context: Any, packed: bool = True,
             owner: int | None = None, scratch_base: str | None = None) -> list[tuple[dict[str, Any], bytes | str]]:
    """Worker side: run every trial of ``unit`` in a scratch directory; return (summary, logs)
    per trial, in order: the logs packed as bytes (for a worker on another machine), or with
    ``packed = False`` the path of the trial's scratch directory, left for the driver on the same
    machine to move (rename, or copy across filesystems) into the study (:func:`store`) — no
    compression on either side. ``owner``:
    the pid of the process that removes the directory (default this one; with ``packed = False``
    the driver's), recorded in its name for :func:`sweep_scratch`. ``scratch_base``: where the
    scratch directory goes (default :func:`_scratch_base`; the local executor passes its study's
    ``.scratch``, on the study's filesystem, so that storing a trial is a rename)."""
    from .trial import run_model_trial

    out: list[tuple[dict[str, Any], bytes | str]] = []
    if unit.engine == "prepare":
        from .trial import prepare_trial

        for job in unit.jobs:
            prepare_trial(job, context)
        return out
    own = os.getpid() if (packed or owner is None) else int(owner)
    scratch = tempfile.mkdtemp(prefix=f"{_SCRATCH_PREFIX}{own}-{os.getpid()}-", dir=scratch_base or _scratch_base())
    try:
        dirs = [Path(scratch) / f"t{i}" for i in range(unit.size)]
        jobs = [dataclasses.replace(j, out=str(d)) for j, d in zip(unit.jobs, dirs)]
        if unit.engine == "batched":
            from .batch import run_batch

            summaries = run_batch(jobs, context)
        elif unit.engine == "plant":
            from .plant_level import run_plant_trial

            ctx, duration = context
            summaries = [run_plant_trial(job, ctx, duration) for job in jobs]
        elif unit.engine == "exact":
            summaries = [run_model_trial(job, context) for job in jobs]
        else:
            raise ParameterError(f"engine = {unit.engine!r} must be 'exact', 'batched' or 'plant'")
        out = [(s, _pack(d) if packed else str(d)) for s, d in zip(summaries, dirs)]
    except BaseException:
        shutil.rmtree(scratch, ignore_errors=True)
        raise
    if packed:
        shutil.rmtree(scratch, ignore_errors=True)
    return out


def store(root: str | Path, job: Any, summary: dict[str, Any], logs: bytes | str) -> Path:
    """Driver side: put a trial's logs into the study (unpacked from bytes, or the worker's
    scratch directory: renamed into place on one filesystem, else copied and removed) and write
    its result file atomically (fsync'd, then renamed; inside a run, on the run's committing
    thread, so the returned path may appear a little later). The trial's log directory appears only
    complete (one rename of a finished directory or of a ``.partial`` copy); a crash before the
    result file leaves a trial :func:`pending`, whose directories the next run removes."""
    final = log_dir(root, job)
    partial = final.with_name(final.name + ".partial")
    for d in (partial, final):
        if d.exists():
            shutil.rmtree(d)
    if isinstance(logs, (bytes, bytearray)):
        partial.mkdir(parents=True)
        _unpack(bytes(logs), partial)
        os.replace(partial, final)
    else:
        final.parent.mkdir(parents=True, exist_ok=True)
        try:
            # the worker's finished trial directory becomes the study's in one rename when both
            # are on one filesystem (the local executor's scratch is the study's .scratch): atomic,
            # so the final directory still only ever appears complete
            os.rename(logs, final)
        except OSError as exc:
            if exc.errno != errno.EXDEV:
                raise
            shutil.copytree(logs, partial)  # a scratch directory on another filesystem: copied
            shutil.rmtree(logs, ignore_errors=True)
            os.replace(partial, final)
        try:
            Path(logs).parent.rmdir()  # the unit's scratch directory, once its last trial is stored
        except OSError:
            pass
    res = result_path(root, job)
    res.parent.mkdir(parents=True, exist_ok=True)
    body = dict(summary)
    body["log_dir"] = str(final.relative_to(Path(root)))
    data = (json.dumps(body, sort_keys=True, indent=1) + "\n").encode()  # json.dump's text, written at once
    fd, tmp = tempfile.mkstemp(dir=res.parent, prefix=res.name, suffix=".tmp")
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
    except BaseException:
        os.close(fd)
        os.unlink(tmp)
        raise
    os.close(fd)
    committer = _COMMITTER.get()
    if committer is None:
        _commit_result(tmp, res)
    else:
        committer.submit(tmp, res)
    return res


def _commit_result(tmp: str, res: Path) -> None:
    """fsync the written temporary result file (opened again: fsync syncs the file, whichever
    descriptor names it; no descriptor changes hands between threads), then rename it onto its
    name: a result file is complete whenever it exists, after an OS crash too."""
    fd = os.open(tmp, os.O_WRONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, res)


class _ResultCommitter:
    """Commits result files (:func:`_commit_result`) on one background thread, in submission
    order, while the driver goes on (with the in-process executor: simulates the next trials).
    Why: the fsync is a wait for the disk, 0.3-1.1 ms per trial here on a shared disk (up to
    12 % of a 64-trial group's wall time in one profile), not work; the thread waits in fsync
    without the GIL. The guarantees are those of committing inline: a result file appears
    (renamed) only after its trial's logs are in place and its bytes are synced; a run killed
    before a commit leaves the trial pending (and a ``.tmp`` file, removed by the next run).
    Errors surface at the next submission or at :meth:`close`, which waits for every commit."""

    MAX_PENDING = 32  # uncommitted results at most: a killed run re-runs at most these finished trials

    def __init__(self) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="teleonudge-results")
        self._pending: list[Any] = []

    def submit(self, tmp: str, res: Path) -> None:
        """Commit ``tmp`` as ``res`` (after the earlier submissions); raises an earlier failure
        instead (then ``tmp`` stays uncommitted: the trial stays pending)."""
        self._collect(block=len(self._pending) >= self.MAX_PENDING)
        self._pending.append(self._pool.submit(_commit_result, tmp, res))

    def _collect(self, block: bool = False) -> None:
        """Drop finished commits, raising the first failure; with ``block`` wait for the oldest."""
        if block and self._pending:
            wait([self._pending[0]])
        keep = []
        for f in self._pending:
            if f.done():
                f.result()
            else:
                keep.append(f)
        self._pending = keep

    def close(self, raise_errors: bool = True) -> None:
        """Wait for every submitted commit; raise the first failure (``raise_errors``)."""
        try:
            wait(self._pending)
            if raise_errors:
                for f in self._pending:
                    f.result()
        finally:
            self._pending = []
            self._pool.shutdown(wait=True)


#: The committer of the running :func:`_drive` (None: :func:`store` commits inline).
_COMMITTER: contextvars.ContextVar[_ResultCommitter | None] = contextvars.ContextVar("_COMMITTER", default=None)


class Progress:
    """A plain progress line on stderr (no extra dependency)."""

    def __init__(self, total: int, label: str = "trials", enabled: bool = True, stream: Any = None) -> None:
        self.total, self.label, self.enabled = total, label, enabled
        self.done = 0
        self.stream = stream or sys.stderr
        self.t0 = time.perf_counter()

    def update(self, n: int = 1) -> None:
        self.done += n
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        rate = self.done / el if el > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("inf")
        pct = 100.0 * self.done / self.total if self.total else 100.0
        self.stream.write(f"\r[teleonudge] {self.done}/{self.total} {self.label} ({pct:5.1f}%) "
                          f"{rate:6.2f}/s  elapsed {el:6.0f} s  eta {eta:6.0f} s")
        if self.done >= self.total:
            self.stream.write("\n")
        self.stream.flush()


def _units(jobs: Sequence[Any], engine: str, batch_size: int) -> list[WorkUnit]:
    if engine in ("exact", "plant"):
        return [WorkUnit((j,), engine) for j in jobs]
    units: list[WorkUnit] = []
    groups: dict[tuple, list[Any]] = {}
    for j in jobs:
        groups.setdefault((j.spec.task, j.spec.peg, j.spec.mode, j.recommender), []).append(j)
    for key in sorted(groups):
        g = groups[key]
        for i in range(0, len(g), batch_size):
            units.append(WorkUnit(tuple(g[i:i + batch_size]), engine))
    return units


_PINNED: list[str] | None = None


def _pin_numeric_threads() -> None:
    """A worker process is one core: every OpenBLAS it loaded (numpy's and scipy's) set to one
    thread (:func:`teleonudge.plant.live.pin_numeric_threads`), once. Why: the engines' small
    matrix products (a 48 x 48 ``expm`` for the process noise, the steady-state Riccati solves,
    the recommenders' updates) ran ~25x slower with OpenBLAS threads spin-waiting for a core that
    the other worker is using (measured 5.7 ms vs 0.22 ms per expm on 2 busy cores)."""
    global _PINNED
    if _PINNED is None:
        import scipy.linalg  # noqa: F401 - scipy's own OpenBLAS is loaded, so it is pinned too

        from teleonudge.plant.live import pin_numeric_threads

        _PINNED = pin_numeric_threads()


@contextlib.contextmanager
def one_numeric_thread():
    """A context in which every loaded BLAS / OpenMP pool of this process runs one thread,
    restored afterwards; yields what was limited ("threadpoolctl", "openblas" or None when
    nothing could be). Why: the in-process executor (``workers = 0``) is one core, as a pool or
    Ray worker (:func:`_pin_numeric_threads`), so the CLI's in-process run gets the per-core speed
    the benchmark measures. threadpoolctl (``bench`` extra) when installed, else OpenBLAS's own
    get/set functions (the libraries :func:`teleonudge.plant.live.pin_numeric_threads` pins)."""
    import scipy.linalg  # noqa: F401 - scipy's own OpenBLAS is loaded, so it is limited too

    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        threadpool_limits = None
    if threadpool_limits is not None:
        with threadpool_limits(limits=1):
            yield "threadpoolctl"
        return
    from teleonudge.plant.live import openblas_thread_controls

    controls = [(get, put) for _, get, put in openblas_thread_controls() if get is not None]
    saved = [int(get()) for get, _ in controls]
    for _, put in controls:
        put(1)
    try:
        yield "openblas" if controls else None
    finally:
        for (_, put), n in zip(controls, saved):
            put(n)


def _unit_worker(unit: WorkUnit, context: Any, packed: bool = True, owner: int | None = None,
                 scratch_base: str | None = None) -> list[tuple[dict[str, Any], bytes | str]]:
    """The function a pool or Ray worker process runs (not used in this process)."""
    _pin_numeric_threads()
    return run_unit(unit, context, packed, owner, scratch_base)


class LocalExecutor:
    """A process pool of ``workers`` processes (default: the CPU count); ``workers = 0`` runs
    in this process (for debugging and tests)."""

    name = "local"

    def __init__(self, workers: int | None = None, progress: bool = True) -> None:
        n = (os.cpu_count() or 1) if workers is None else workers
        if isinstance(n, bool) or n < 0:
            raise ParameterError(f"workers must be >= 0, got {workers!r}")
        self.workers = n
        self.progress = progress

    def map_units(self, units: Sequence[WorkUnit], context: Any, on_result: Callable[[WorkUnit, list], None],
                  progress: Progress, scratch_base: str | None = None) -> None:
        """Run ``units``, handing each one's results to ``on_result``; the trials' scratch
        directories go under ``scratch_base`` (default :func:`_scratch_base`)."""
        if self.workers == 0:
            with one_numeric_thread():  # this process is the one worker: one core, as a pool worker
                for u in units:
                    on_result(u, run_unit(u, context, packed=False, scratch_base=scratch_base))
                    progress.update(u.size)
            return
        import multiprocessing as mp

        ctx = mp.get_context("spawn")  # no inherited CasADi/BLAS state; the same start as on any OS
        futures: dict[Any, WorkUnit] = {}
        try:
            with ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx) as pool:
                # the workers share this machine's scratch directory: logs are handed over as paths,
                # in directories this process owns (and removes, see _drive and the finally below)
                futures = {pool.submit(_unit_worker, u, context, False, os.getpid(), scratch_base): u for u in units}
                try:
                    while futures:
                        finished, _ = wait(futures, return_when=FIRST_COMPLETED)
                        for f in finished:
                            u = futures.pop(f)
                            on_result(u, f.result())
                            progress.update(u.size)
                except BaseException:
                    for f in futures:
                        f.cancel()  # pending ones; running ones finish while the pool shuts down
                    raise
        finally:
            # units that finished but were never stored (an error or Ctrl-C stopped the loop)
            for f in futures:
                if f.done() and not f.cancelled() and f.exception() is None:
                    _discard(f.result())

    def run(self, root: str | Path, jobs: Sequence[Any], context: Any, engine: str = "exact", batch_size: int = 64,
            label: str = "trials") -> dict[str, dict[str, Any]]:
        return _drive(self, root, jobs, context, engine, batch_size, label)


class RayExecutor:
    """Ray tasks on a cluster (``address`` of a running cluster, or a local one started with
    ``workers`` CPUs). Needs the ``dist`` extra (``pip install teleonudge[dist]``)."""

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None, progress: bool = True) -> None:
        try:
            import ray  # noqa: F401
        except ImportError as exc:
            raise ConfigError("the Ray executor needs ray: pip install 'teleonudge[dist]'") from exc
        self.address = address
        self.workers = workers
        self.progress = progress

    def _init(self) -> Any:
        import ray

        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"ignore_reinit_error": True, "log_to_driver": False,
                                      "include_dashboard": False, "configure_logging": False}
            if self.address:
                kwargs["address"] = self.address
            elif self.workers:
                kwargs["num_cpus"] = self.workers
            ray.init(**kwargs)
        return ray

    def map_units(self, units: Sequence[WorkUnit], context: Any, on_result: Callable[[WorkUnit, list], None],
                  progress: Progress, scratch_base: str | None = None) -> None:
        """Run ``units`` as Ray tasks; their logs come back packed (a worker may be on another
        machine), so ``scratch_base`` is not used: each worker uses its own machine's."""
        ray = self._init()
        remote = ray.remote(num_cpus=1)(_unit_worker)
        ctx_ref = ray.put(context)
        refs = {remote.remote(u, ctx_ref): u for u in units}
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1)
            for r in ready:
                u = refs.pop(r)
                on_result(u, ray.get(r))
                progress.update(u.size)

    def run(self, root: str | Path, jobs: Sequence[Any], context: Any, engine: str = "exact", batch_size: int = 64,
            label: str = "trials") -> dict[str, dict[str, Any]]:
        return _drive(self, root, jobs, context, engine, batch_size, label)

    def shutdown(self) -> None:
        import ray

        if ray.is_initialized():
            ray.shutdown()


def _drive(executor: Any, root: str | Path, jobs: Sequence[Any], context: Any, engine: str, batch_size: int,
           label: str) -> dict[str, dict[str, Any]]:
    """Run the pending jobs through ``executor`` and return every job's summary (finished
    earlier or now), keyed by ``job.key``."""
    root = Path(root)
    keys = [j.key for j in jobs]
    if len(set(keys)) != len(keys):
        raise ParameterError("study jobs must have distinct (arm, trial id) keys")
    # running trials write into the study's .scratch (the study's filesystem: a finished trial's
    # logs are renamed into place, not copied); a killed run's directories there and in the
    # machine's scratch are removed first
    scratch = root / _STUDY_SCRATCH
    sweep_scratch()
    sweep_scratch(scratch)
    todo = pending(root, jobs)
    for j in todo:  # partial logs of an interrupted run
        final = log_dir(root, j)
        for d in (final, final.with_name(final.name + ".partial")):
            if d.exists():
                shutil.rmtree(d)
    _remove_uncommitted(root, todo)
    units = _units(todo, engine, batch_size)
    progress = Progress(len(todo), label, enabled=executor.progress and bool(todo))

    def on_result(unit: WorkUnit, results: list) -> None:
        try:
            for job, (summary, packed) in zip(unit.jobs, results):
                store(root, job, summary, packed)
        finally:
            _discard(results)  # what store() did not remove (it failed partway, or was interrupted)

    if units:
        scratch.mkdir(parents=True, exist_ok=True)
        committer = _ResultCommitter()
        token = _COMMITTER.set(committer)
        try:
            executor.map_units(units, context, on_result, progress, scratch_base=str(scratch))
        except BaseException:
            committer.close(raise_errors=False)  # the results stored so far are committed
            raise
        else:
            committer.close()
        finally:
            _COMMITTER.reset(token)
            with contextlib.suppress(OSError):
                scratch.rmdir()  # empty once every trial is stored (a failed run's are swept next time)
    out = {}
    for j in jobs:
        p = result_path(root, j)
        out[j.key] = json.loads(p.read_text())
    return out


def _remove_uncommitted(root: Path, todo: Sequence[Any]) -> None:
    """Remove the temporary result files (``<trial>.json*.tmp``) of the pending trials: left by a
    run killed between writing a result and committing it."""
    names: dict[Path, set[str]] = {}
    for j in todo:
        res = result_path(root, j)
        names.setdefault(res.parent, set()).add(res.name)
    for directory, wanted in names.items():
        lengths = {len(w) for w in wanted}
        try:
            entries = list(os.scandir(directory))
        except OSError:
            continue
        for e in entries:  # mkstemp's names: the result's name, random characters, ".tmp"
            if e.name.endswith(".tmp") and any(e.name[:n] in wanted for n in lengths):
                with contextlib.suppress(OSError):
                    os.unlink(e.path)


def make_executor(name: str, workers: int | None = None, address: str | None = None, progress: bool = True) -> Any:
    """``local`` or ``ray``."""
    if name == "local":
        return LocalExecutor(workers, progress)
    if name == "ray":
        return RayExecutor(address, workers, progress)
    raise ParameterError(f"executor = {name!r} must be 'local' or 'ray'")
