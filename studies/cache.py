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
from collections.abc import Sequence
from pathlib import Path

from teleonudge.follower.lqg import GainSet, TaskPhases, derive_gains
from teleonudge.models.observation import ObservationModel, ObservationParams
from teleonudge.models.params import TeleopParams
from teleonudge.models.teleop import TeleopModel
from teleonudge.models.vocabulary import AssistParams

__all__ = ["cache_dir", "teleop_model", "observation_model", "task_phases", "gains_for"]


def cache_dir() -> Path:
    root = Path(os.environ.get("TELEONUDGE_CACHE", Path.home() / ".cache" / "teleonudge"))
    root.mkdir(parents=True, exist_ok=True)
    return root


_MODELS: dict[str, TeleopModel] = {}
_OBS: dict[tuple[str, str], ObservationModel] = {}
_GAINS: dict[str, GainSet] = {}


def teleop_model(params: TeleopParams) -> TeleopModel:
    """The :class:`TeleopModel` of ``params`` (built once per process)."""
    key = params.fingerprint()
    if key not in _MODELS:
        _MODELS[key] = TeleopModel(params)
    return _MODELS[key]


def observation_model(params: TeleopParams, obs: ObservationParams) -> ObservationModel:
    key = (params.fingerprint(), json.dumps(obs.__dict__, sort_keys=True, default=repr))
    if key not in _OBS:
        _OBS[key] = ObservationModel(teleop_model(params), obs)
    return _OBS[key]


@functools.cache
def task_phases(task: str) -> TaskPhases:
    return TaskPhases.from_config(task)


def _grid_key(params: TeleopParams, phases: TaskPhases, grid: Sequence[AssistParams]) -> str:
    blob = json.dumps({
        "params": params.fingerprint(),
        "phases": repr(phases),
        "grid": [a.as_vector().tolist() for a in grid],
        "format": GainSet.FORMAT,
    }, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def gains_for(params: TeleopParams, task: str, grid: Sequence[AssistParams]) -> GainSet:
    """The follower gains of ``task`` for the internal model ``params`` on ``grid`` (memory,
    then disk cache, else derived and stored)."""
    phases = task_phases(task)
    key = _grid_key(params, phases, grid)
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
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        os.close(fd)
        try:
            gains.save(tmp)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    _GAINS[key] = gains
    return gains
