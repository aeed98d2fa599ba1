"""Per-process caches of the expensive, reusable pieces of a model-level trial: CasADi-built
teleoperation and observation models (keyed by their parameters) and the follower's LQG gains
(derived once per internal model, task and grid, kept on disk with the parameters they were
derived for so that every worker — local or Ray — loads the same file instead of re-deriving).

The disk cache lives in ``$TELEONUDGE_CACHE`` (default ``~/.cache/teleonudge``); files are
written atomically (temporary file, then rename), so concurrent workers never read a partial
file, and :meth:`teleonudge.follower.lqg.GainSet.load` refuses a file derived for different
parameters.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

from teleonudge.follower.lqg import GainSet, TaskPhases, derive_gains
from teleonudge.models.observation import ObservationModel, ObservationParams
from teleonudge.models.params import TeleopParams
from teleonudge.models.teleop import TeleopModel
from teleonudge.models.vocabulary import AssistParams

__all__ = ["cache_dir", "scratch_root", "teleop_model", "observation_model", "task_phases", "gains_for", "config",
           "store_atomically"]


def cache_dir() -> Path:
    root = Path(os.environ.get("TELEONUDGE_CACHE", Path.home() / ".cache" / "teleonudge"))
    root.mkdir(parents=True, exist_ok=True)
    return root


def scratch_root() -> str | None:
    """A RAM-backed directory for trial scratch files when the machine has one (/dev/shm):
    the plant's log writers fsync on close, which costs milliseconds per file on a disk and
    nothing on tmpfs; the logs are copied into the study directory afterwards anyway."""
    shm = Path("/dev/shm")
    return str(shm) if shm.is_dir() and os.access(shm, os.W_OK) else None


_CONFIGS: dict[tuple, object] = {}


def config(loader, source=None):
    """``loader(source)`` (a config classmethod such as ``NudgeConfig.from_config``) once per
    process and source; config records are frozen, so sharing them is safe."""
    key = (getattr(loader, "__qualname__", repr(loader)), getattr(loader, "__module__", ""), source)
    if key not in _CONFIGS:
        _CONFIGS[key] = loader(source) if source is not None else loader()
    return _CONFIGS[key]


_MODELS: dict[str, TeleopModel] = {}
_OBS: dict[tuple[str, str], ObservationModel] = {}
_GAINS: dict[str, GainSet] = {}
_GRID_KEYS: dict[tuple, str] = {}


_FINGERPRINTS: dict[TeleopParams, str] = {}


def fingerprint(params: TeleopParams) -> str:
    """``params.fingerprint()`` computed once per distinct value: a record keeps its own once
    computed (:meth:`TeleopParams.fingerprint`; returned without hashing the record), an equal
    record built anew (e.g. per trial) finds it here by value."""
    if "_fingerprint" in params.__dict__:
        return params.fingerprint()
    hit = _FINGERPRINTS.get(params)
    if hit is None:
        hit = _FINGERPRINTS[params] = params.fingerprint()
    return hit


def teleop_model(params: TeleopParams) -> TeleopModel:
    """The :class:`TeleopModel` of ``params`` (built once per process)."""
    key = fingerprint(params)
    if key not in _MODELS:
        _MODELS[key] = TeleopModel(params)
    return _MODELS[key]


def observation_model(params: TeleopParams, obs: ObservationParams) -> ObservationModel:
    key = (fingerprint(params), repr(obs))
    if key not in _OBS:
        _OBS[key] = ObservationModel(teleop_model(params), obs)
    return _OBS[key]


@functools.cache
def task_phases(task: str) -> TaskPhases:
    return TaskPhases.from_config(task)


def _grid_key(params: TeleopParams, phases: TaskPhases, grid: Sequence[AssistParams]) -> str:
    blob = json.dumps({
        "params": fingerprint(params),
        "phases": repr(phases),
        "grid": [a.as_vector().tolist() for a in grid],
        "format": GainSet.FORMAT,
    }, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def gains_for(params: TeleopParams, task: str, grid: Sequence[AssistParams]) -> GainSet:
    """The follower gains of ``task`` for the internal model ``params`` on ``grid`` (memory,
    then disk cache, else derived and stored)."""
    phases = task_phases(task)
    memo = (params, task, tuple(a.as_vector().tobytes() for a in grid))
    key = _GRID_KEYS.get(memo)
    if key is None:
        key = _GRID_KEYS[memo] = _grid_key(params, phases, grid)
    if key in _GAINS:
        return _GAINS[key]
    path = cache_dir() / f"gains-{task}-{key}.npz"
    gains = None
    if path.is_file():
        try:
            gains = GainSet.load(path, expected=params)
        except Exception:  # noqa: BLE001 - a stale or torn cache file is re-derived
            gains = None
    if gains is None:
        gains = derive_gains(params, phases, list(grid))
        store_atomically(path, gains.save)
    _GAINS[key] = gains
    return gains


def store_atomically(path: Path, write: Callable[[str], object]) -> Path:
    """``write(name)`` into a temporary file beside ``path``, then rename it onto ``path``: a
    reader (another worker) never sees a partial file, and concurrent writers race harmlessly.
    The temporary file is removed if writing fails."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
