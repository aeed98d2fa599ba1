"""Priors from a deterministic policy's logs (thesis 4.3.3, eq. 4.32).

From logged records D = {(x, a, r)} of one channel and phase, the statistics are

    A_a = lambda I + w sum_{tau: a_tau = a} x x^T,    b_a = w sum_{tau: a_tau = a} r x,

(w = ``weight``, 1 in the thesis; smaller values count the logs as fewer pseudo-observations).
A prior file (``.npz``) holds, for every model ``"<channel>/<phase>"``, the arrays A, b and the
record counts, plus a JSON ``meta`` with the feature order, the action names, lambda, the
config digest and the sources they were derived from. Loading it into a model whose feature
order or dimension, action set or lambda differ is refused with a message naming the
difference (:class:`~teleonudge.bandit.lints.PriorMismatchError`).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from teleonudge.models.config import ConfigError

from .config import BanditConfig
from .lints import PriorMismatchError, compare_metadata, ridge_statistics
from .records import BanditRecord, read_records

__all__ = ["Prior", "build_prior", "configured_models"]

FORMAT = "teleonudge.bandit.prior/1"


def configured_models(config: BanditConfig) -> dict[str, dict[str, Any]]:
    """Model key -> metadata (features, actions, regularization) for ``config``."""
    out = {}
    for phase, spec in config.dynamic.phases.items():
        out[f"dynamic/{phase}"] = {"features": list(config.dynamic.features), "actions": list(spec.names),
                                   "regularization": config.lints.regularization}
    for phase, spec in config.info.phases.items():
        out[f"info/{phase}"] = {"features": list(config.info.features), "actions": [c.value for c in spec.cues],
                                "regularization": config.lints.regularization}
    return out


@dataclasses.dataclass
class Prior:
    models: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]
    meta: dict[str, Any]

    def meta_for(self, key: str) -> dict[str, Any]:
        m = self.meta["models"][key]
        return {"features": m["features"], "actions": m["actions"], "regularization": self.meta["regularization"]}

    @classmethod
    def from_models(cls, models: Mapping[str, Any], config: BanditConfig, sources: Iterable[str] = ()) -> Prior:
        """From live :class:`LinearTS` models (e.g. to save a learned state)."""
        out, meta_models = {}, {}
        for key, m in models.items():
            A, b = m.statistics()
            out[key] = (A, b, m.counts)
            meta_models[key] = {"features": list(m.features), "actions": list(m.actions),
                                "records": int(m.counts.sum())}
        return cls(out, _meta(config, meta_models, list(sources), 1.0))

    def save(self, path: str | Path) -> None:
        arrays: dict[str, Any] = {}
        for key, (A, b, counts) in self.models.items():
            arrays[f"{key}/A"] = A
            arrays[f"{key}/b"] = b
            arrays[f"{key}/counts"] = counts
        arrays["meta"] = np.array(json.dumps(self.meta))
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> Prior:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"prior file not found: {str(path)!r}")
        with np.load(path, allow_pickle=False) as z:
            if "meta" not in z:
                raise ConfigError(f"{str(path)!r} is not a teleonudge bandit prior (no meta)")
            meta = json.loads(str(z["meta"]))
            if meta.get("format") != FORMAT:
                raise ConfigError(f"{str(path)!r}: format {meta.get('format')!r} is not {FORMAT!r}")
            models = {key: (z[f"{key}/A"], z[f"{key}/b"], z[f"{key}/counts"]) for key in meta["models"]}
        return cls(models, meta)

    def check(self, config: BanditConfig) -> None:
        """Refuse (naming the differences) if this prior does not fit ``config``."""
        want = configured_models(config)
        problems = []
        for key in self.models:
            if key not in want:
                problems.append(f"{key}: not configured (configured: {sorted(want)})")
                continue
            diffs = compare_metadata(self.meta_for(key), want[key])
            if diffs:
                problems.append(f"{key}: " + "; ".join(diffs))
        if problems:
            raise PriorMismatchError("prior does not fit the configuration: " + " | ".join(problems))


def _meta(config: BanditConfig, models: dict[str, Any], sources: list[str], weight: float) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "regularization": config.lints.regularization,
        "weight": weight,
        "config_digest": config.digest(),
        "config_source": config.source,
        "features": {"dynamic": list(config.dynamic.features), "info": list(config.info.features)},
        "models": models,
        "records": int(sum(m.get("records", 0) for m in models.values())),
        "sources": sources,
    }


def build_prior(
    records: Iterable[BanditRecord],
    config: BanditConfig,
    weight: float = 1.0,
    sources: Iterable[str] = (),
) -> Prior:
    """Eq. 4.32 from records. Records must match the configured feature order and action
    sets of their channel/phase; a mismatch is refused naming the record's origin and what
    differs."""
    want = configured_models(config)
    grouped: dict[str, list[BanditRecord]] = {}
    for i, rec in enumerate(records):
        key = f"{rec.channel}/{rec.phase}"
        if key not in want:
            raise PriorMismatchError(
                f"record #{i} (t={rec.t}) is for model {key!r}, which the configuration lacks; configured: {sorted(want)}"
            )
        diffs = compare_metadata(
            {"features": list(rec.features), "actions": list(rec.actions), "regularization": config.lints.regularization},
            want[key],
        )
        if diffs:
            raise PriorMismatchError(f"record #{i} (t={rec.t}, {key}) was logged for another layout: " + "; ".join(diffs))
        grouped.setdefault(key, []).append(rec)
    if not grouped:
        raise ConfigError("no bandit records to build a prior from")
    models, meta_models = {}, {}
    for key, recs in grouped.items():
        K = len(want[key]["actions"])
        X = np.array([r.x for r in recs], dtype=float)
        a = np.array([r.action_index for r in recs], dtype=int)
        r = np.array([r.reward for r in recs], dtype=float)
        A, b, counts = ridge_statistics(X, a, r, K, config.lints.regularization, weight)
        models[key] = (A, b, counts)
        meta_models[key] = {**{k: want[key][k] for k in ("features", "actions")}, "records": len(recs),
                            "counts": counts.tolist(), "policies": sorted({x.policy for x in recs})}
    return Prior(models, _meta(config, meta_models, list(sources), weight))


def build_prior_from_logs(logs: str | Path | Iterable[str | Path], config: BanditConfig, weight: float = 1.0) -> Prior:
    """Read every record under ``logs`` (files or directories of ``*.jsonl``) and build the prior."""
    srcs = [logs] if isinstance(logs, (str, Path)) else list(logs)
    return build_prior(read_records(srcs), config, weight, sources=[str(s) for s in srcs])
