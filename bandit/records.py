"""Bandit decision records: the (x, a, r, propensity) of one completed episode, as JSONL.

One record is written when the reward of a decision is known (at the end of a dynamic
episode, or when an informational cue's reward window closes). The plant's JSONL recommender
log carries the same records among its other lines, so a log directory can be turned into a
prior (``teleonudge bandit prior``) or evaluated off-policy.

Record format (one JSON object per line; ``schema`` identifies it among other log lines):

==============  ============================================================================
key             meaning
==============  ============================================================================
schema          ``"teleonudge.bandit.record/1"``
policy          who decided: ``"bandit"``, ``"heuristic"``, ...
channel         ``"dynamic"`` or ``"info"``
phase           task phase whose model/action set was used
t               decision time [s]
t_end           time the reward was complete [s]
features        feature names, in the order of ``x``
x               the context vector (list of floats)
actions         the phase's action names, in model order
action          the chosen action (an element of ``actions``)
allowed         per action: was it allowed (budgets, cool-downs, saturation)?
propensity      P(action | x) under the deciding policy (Monte-Carlo for Thompson sampling)
propensities    the full vector P(. | x) over ``actions`` (may be null), plus for the info
                channel the probability of issuing no cue in ``propensity_none``
reward          the scalar reward credited to the decision
reward_terms    its parts (e.g. ``{"mean_instantaneous": ..., "ticks": ...}``)
config_digest   fingerprint of the bandit config that produced the record
==============  ============================================================================
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import IO, Any

from teleonudge.models.config import ConfigError

__all__ = ["SCHEMA", "BanditRecord", "JsonlRecordWriter", "read_records", "iter_log_files"]

SCHEMA = "teleonudge.bandit.record/1"


@dataclasses.dataclass(frozen=True)
class BanditRecord:
    policy: str
    channel: str
    phase: str
    t: float
    t_end: float
    features: tuple[str, ...]
    x: tuple[float, ...]
    actions: tuple[str, ...]
    action: str
    allowed: tuple[bool, ...]
    propensity: float
    reward: float
    propensities: tuple[float, ...] | None = None
    propensity_none: float | None = None
    reward_terms: Mapping[str, float] = dataclasses.field(default_factory=dict)
    config_digest: str = ""

    def __post_init__(self) -> None:
        if self.channel not in ("dynamic", "info"):
            raise ConfigError(f"record channel {self.channel!r} must be 'dynamic' or 'info'")
        if len(self.x) != len(self.features):
            raise ConfigError(f"record x has {len(self.x)} values for {len(self.features)} features")
        if self.action not in self.actions:
            raise ConfigError(f"record action {self.action!r} is not among actions {list(self.actions)}")
        if len(self.allowed) != len(self.actions):
            raise ConfigError("record allowed must have one entry per action")
        if not all(math.isfinite(v) for v in self.x):
            raise ConfigError("record x must be finite")
        if not math.isfinite(self.reward):
            raise ConfigError("record reward must be finite")
        if not 0.0 < self.propensity <= 1.0:
            raise ConfigError(f"record propensity {self.propensity} must lie in (0, 1]")
        if self.propensities is not None and len(self.propensities) != len(self.actions):
            raise ConfigError("record propensities must have one entry per action")

    @property
    def action_index(self) -> int:
        return self.actions.index(self.action)

    def to_json(self) -> str:
        d: dict[str, Any] = {"schema": SCHEMA}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            d[f.name] = list(v) if isinstance(v, tuple) else (dict(v) if isinstance(v, Mapping) else v)
        return json.dumps(d, separators=(",", ":"))

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any], where: str = "record") -> BanditRecord:
        if d.get("schema") != SCHEMA:
            raise ConfigError(f"{where}: schema {d.get('schema')!r} is not {SCHEMA!r}")
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - fields - {"schema"})
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(fields)}")
        try:
            return cls(
                policy=str(d["policy"]),
                channel=str(d["channel"]),
                phase=str(d["phase"]),
                t=float(d["t"]),
                t_end=float(d["t_end"]),
                features=tuple(str(v) for v in d["features"]),
                x=tuple(float(v) for v in d["x"]),
                actions=tuple(str(v) for v in d["actions"]),
                action=str(d["action"]),
                allowed=tuple(bool(v) for v in d["allowed"]),
                propensity=float(d["propensity"]),
                reward=float(d["reward"]),
                propensities=None if d.get("propensities") is None else tuple(float(v) for v in d["propensities"]),
                propensity_none=None if d.get("propensity_none") is None else float(d["propensity_none"]),
                reward_terms={str(k): float(v) for k, v in dict(d.get("reward_terms") or {}).items()},
                config_digest=str(d.get("config_digest", "")),
            )
        except KeyError as exc:
            raise ConfigError(f"{where}: missing key {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{where}: {exc}") from None


class JsonlRecordWriter:
    """Append records to a JSONL file (or an open text stream); use as the recommender's
    ``record_sink``. Clock-free and thread-free: each call writes one line."""

    def __init__(self, target: str | Path | IO[str]) -> None:
        if isinstance(target, (str, Path)):
            Path(target).parent.mkdir(parents=True, exist_ok=True)
            self._fh: IO[str] = open(target, "a", encoding="utf-8")  # noqa: SIM115
            self._owns = True
        else:
            self._fh = target
            self._owns = False
        self.count = 0

    def __call__(self, record: BanditRecord) -> None:
        self._fh.write(record.to_json() + "\n")
        self.count += 1

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        if self._owns:
            self._fh.close()

    def __enter__(self) -> JsonlRecordWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def iter_log_files(source: str | Path) -> list[Path]:
    """``*.jsonl`` files under a directory (recursively, sorted), or the file itself."""
    p = Path(source)
    if p.is_file():
        return [p]
    if not p.is_dir():
        raise FileNotFoundError(f"log directory or file not found: {str(p)!r}")
    files = sorted(p.rglob("*.jsonl"))
    if not files:
        raise FileNotFoundError(f"no *.jsonl files under {str(p)!r}")
    return files


def read_records(sources: str | Path | Iterable[str | Path]) -> Iterator[BanditRecord]:
    """Bandit records from JSONL files or directories. Lines without the record ``schema``
    are other log content and are skipped; a line with the schema that is malformed raises
    :class:`ConfigError` naming file and line."""
    if isinstance(sources, (str, Path)):
        sources = [sources]
    for src in sources:
        for path in iter_log_files(src):
            with path.open(encoding="utf-8") as fh:
                for lineno, line in enumerate(fh, 1):
                    line = line.strip()
                    if not line:
                        continue
                    try:
                        d = json.loads(line)
                    except json.JSONDecodeError as exc:
                        raise ConfigError(f"{path}:{lineno}: not valid JSON ({exc.msg})") from None
                    if not isinstance(d, dict) or d.get("schema") != SCHEMA:
                        continue
                    yield BanditRecord.from_mapping(d, f"{path}:{lineno}")
