"""teleonudge.models — what the world is (ARCHITECTURE.md).

- :mod:`~teleonudge.models.config` — TOML configs into frozen, validated dataclasses.
- :mod:`~teleonudge.models.vocabulary` — AssistParams, Cue, Nudge, TaskSnapshot, Recommender.
- :mod:`~teleonudge.models.teleop` — the symbolic teleoperation model of thesis 4.1.2
  (CasADi, with a batched numpy path).
- :mod:`~teleonudge.models.observation` — the observation / information model (eq. 4.6).
- :mod:`~teleonudge.models.drake_teleop` — the same model as a Drake diagram (cross-check).

Nothing in this package imports another room.
"""

from .config import ConfigError, ParameterError
from .vocabulary import (
    ASSIST_FIELDS,
    AssistParams,
    AssistRanges,
    Cue,
    CueCatalogue,
    CueSpec,
    Modality,
    Nudge,
    Outcome,
    Recommender,
    TaskEvent,
    TaskSnapshot,
)

__all__ = [
    "ConfigError",
    "ParameterError",
    "ASSIST_FIELDS",
    "AssistParams",
    "AssistRanges",
    "Cue",
    "CueCatalogue",
    "CueSpec",
    "Modality",
    "Nudge",
    "Outcome",
    "Recommender",
    "TaskEvent",
    "TaskSnapshot",
]
