"""Metrics from logs alone (thesis 5.5), so that simulated and real study logs are analysed the
same way.

A *trial directory* holds the logs of :mod:`teleonudge.plant.logs` (``arm.csv``, ``haptic.csv``,
``head.csv`` — 200 Hz semicolon sensor logs — and ``recommender.jsonl``) and optionally a
``trial.json`` sidecar with the scheduled trial (participant, mode, time limit ...). Trial
boundaries, task and mode come from the ``trial`` start/end marks of the recommender log
(fields of the sidecar fill in what the marks lack); success from ``success`` records (or the
end mark's ``success``).

Per trial (:func:`trial_metrics`):

- ``completion_time`` [s]: from the start (the engagement, if the supervisor logged one, else
  the start mark) to the first success, else to the end mark, capped at the time limit;
  ``success``; ``timeout`` (no success within the time limit: a failure, 5.3);
- ``path_length`` [m]: sum of |p_{k+1} - p_k| of the end-effector position;
- approach/contact segmentation by a force threshold on |f_ext| (``contact`` at or above it);
  per segment the median, upper percentile and maximum of the linear speed and of the linear
  acceleration magnitude (from the logged twist, or finite differences of the position);
  ``contact_time`` [s] and ``contact_fraction``;
- in contact: median, upper percentile (``force_p95``) and maximum of |f_ext| [N] and |m_ext|
  [N m] (``torque_p95``);
- ``inadmissible_attempts``: task events ``inadmissible_attempt`` in the recommender log;
- ``detour`` [m]: cost (eq. 4.23) of the executed part sequence minus the planner's optimum, for
  a gearbox trial whose start mark carries the planner inputs (NaN otherwise);
- ``cues_issued``, ``parameter_changes``; ``workload_proxy`` (:data:`WORKLOAD_PROXY_LABEL`, a
  model quantity from simulated-participant records; NaN for real logs).

Percentiles are numpy's "linear" method. Then :func:`aggregate` (per participant x task x mode
[x recommender] means over repetitions/pegs), :func:`within_participant_z`, :func:`pearson`
(with the Fisher-z confidence interval), :func:`paired_difference` (paired mean difference,
t interval, Cohen's d_z) and :func:`read_tlx` (NASA-TLX CSV in the 5.4 format).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from teleonudge.models.config import ConfigError, ParameterError, load_section, require_choice, require_positive, require_range

from .participants import WORKLOAD_PROXY_LABEL, WorkloadConfig

__all__ = [
    "MetricsConfig",
    "TLX_ITEMS",
    "TRIAL_SIDECAR",
    "trial_metrics",
    "find_trial_dirs",
    "metrics_table",
    "workload_proxy",
    "read_tlx",
    "tlx_total",
    "attach_tlx",
    "aggregate",
    "within_participant_z",
    "pearson",
    "PearsonResult",
    "paired_difference",
    "PairedDifference",
    "WORKLOAD_PROXY_LABEL",
]

#: The six NASA-TLX items (canonical column names of :func:`read_tlx`).
TLX_ITEMS: tuple[str, ...] = ("mental_demand", "physical_demand", "temporal_demand", "performance", "effort", "frustration")
#: Optional per-trial sidecar with the scheduled trial.
TRIAL_SIDECAR = "trial.json"

_TLX_ALIASES = {
    "trial": "trial_index", "trial_index": "trial_index", "index": "trial_index", "trial_no": "trial_index",
    "mode": "mode", "feedback_mode": "mode", "condition": "mode",
    "operator": "operator_id", "operator_id": "operator_id", "participant": "operator_id", "user": "operator_id",
    "mental": "mental_demand", "mental_demand": "mental_demand",
    "physical": "physical_demand", "physical_demand": "physical_demand",
    "temporal": "temporal_demand", "temporal_demand": "temporal_demand",
    "performance": "performance", "effort": "effort", "frustration": "frustration",
    "task": "task",
}


@dataclasses.dataclass(frozen=True)
class MetricsConfig:
    """``configs/studies/metrics.toml``."""

    contact_force_threshold: float = 1.0  # [N]
    percentile: float = 95.0  # [%]
    velocity_source: str = "twist"  # "twist" | "position"
    min_segment_samples: int = 2

    def __post_init__(self) -> None:
        require_positive("contact_force_threshold", self.contact_force_threshold)
        require_range("percentile", self.percentile, 0.0, 100.0, lo_open=True)
        require_choice("velocity_source", self.velocity_source, ("twist", "position"))
        if isinstance(self.min_segment_samples, bool) or self.min_segment_samples < 1:
            raise ParameterError(f"min_segment_samples must be an integer >= 1, got {self.min_segment_samples!r}")

    @classmethod
    def load(cls, source: str | Path = "studies/metrics") -> MetricsConfig:
        return load_section(cls, source)


# --------------------------------------------------------------------------------------------
# one trial
# --------------------------------------------------------------------------------------------


def _records(directory: Path) -> list[dict[str, Any]]:
    from teleonudge.plant.logs import read_recommender_log

    return read_recommender_log(directory / "recommender.jsonl")


def _trial_info(records: list[dict[str, Any]], directory: Path) -> tuple[dict[str, Any], float, float | None, bool | None]:
    """(metadata, start t, end t or None, success from the end mark or None)."""
    starts = [r for r in records if r["kind"] == "trial" and r.get("event") == "start"]
    ends = [r for r in records if r["kind"] == "trial" and r.get("event") == "end"]
    if not starts:
        raise ConfigError(f"{directory}: recommender log has no trial start mark (kind 'trial', event 'start')")
    if len(starts) > 1:
        raise ConfigError(f"{directory}: recommender log has {len(starts)} trial start marks; one trial per directory")
    meta = {k: v for k, v in starts[0].items() if k not in ("kind", "t", "event")}
    side = directory / TRIAL_SIDECAR
    if side.is_file():
        try:
            extra = json.loads(side.read_text())
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{side}: not valid JSON: {exc}") from exc
        for k, v in extra.items():
            meta.setdefault(k, v)
    end = ends[-1] if ends else None
    success = None if end is None or "success" not in end else bool(end["success"])
    return meta, float(starts[0]["t"]), None if end is None else float(end["t"]), success


def _engaged_at(records: list[dict[str, Any]], start: float) -> float | None:
    """Time the supervisor entered ``engaged`` at or after ``start`` (None if never logged)."""
    for r in records:
        if (r["kind"] == "transition" and r["t"] >= start and r.get("machine") == "supervisor"
                and r.get("to") == "engaged" and r.get("from") != "engaged"):
            return float(r["t"])
    return None


def _percentile(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q, method="linear")) if x.size else math.nan


def _segment_stats(prefix: str, speed: np.ndarray, acc: np.ndarray, mask: np.ndarray, cfg: MetricsConfig) -> dict[str, float]:
    q = cfg.percentile
    ok = int(mask.sum()) >= cfg.min_segment_samples
    s, a = speed[mask], acc[mask]
    nan = math.nan
    return {
        f"{prefix}_speed_median": float(np.median(s)) if ok else nan,
        f"{prefix}_speed_p{q:g}": _percentile(s, q) if ok else nan,
        f"{prefix}_speed_max": float(np.max(s)) if ok else nan,
        f"{prefix}_acc_median": float(np.median(a)) if ok else nan,
        f"{prefix}_acc_p{q:g}": _percentile(a, q) if ok else nan,
        f"{prefix}_acc_max": float(np.max(a)) if ok else nan,
    }


def _columns(df: Any, names: Sequence[str]) -> np.ndarray:
    missing = [n for n in names if n not in df.columns]
    if missing:
        raise ConfigError(f"sensor log {df.attrs.get('path', '?')} lacks column(s) {missing}")
    return df[list(names)].to_numpy(dtype=float)


def _planner_detour(meta: Mapping[str, Any], placed_order: list[str]) -> float:
    info = meta.get("planner")
    if not isinstance(info, Mapping):
        return math.nan
    from teleonudge.models.planner import SequencePlanner

    try:
        planner = SequencePlanner(info["parts"], info["pick"], info["place"], {k: tuple(v) for k, v in info.get("predecessors", {}).items()})
        x0 = np.asarray(info["x0"], dtype=float)
    except (KeyError, TypeError, ValueError, ParameterError):
        return math.nan
    if sorted(placed_order) != sorted(planner.parts):
        return math.nan  # incomplete assembly: no complete sequence to compare
    try:
        return planner.sequence_cost(x0, (), placed_order) - planner.cost_to_go(x0, ())
    except ParameterError:
        return math.nan


def workload_proxy(records: Sequence[Mapping[str, Any]], start: float, end: float, completion_time: float,
                   time_limit: float, config: WorkloadConfig | None = None, cue_costs: Mapping[str, float] | None = None) -> float:
    """The model workload proxy (:data:`WORKLOAD_PROXY_LABEL`; a model quantity, never a NASA-TLX
    score) from the simulated participant's ``operator_input`` records (``human_force`` [N],
    ``max_force`` [N], ``belief_std`` [m]) and the ``cue`` records, see
    :class:`~teleonudge.studies.participants.WorkloadConfig`. NaN if the log has no
    ``operator_input`` records with these fields (real study logs)."""
    cfg = config or WorkloadConfig()
    if cue_costs is None:
        from teleonudge.models.vocabulary import CueCatalogue

        cue_costs = {spec.cue.value: spec.total_cost for spec in CueCatalogue.default()}
    ops = [r for r in records if r["kind"] == "operator_input" and start <= r["t"] <= end
           and "human_force" in r and "max_force" in r and "belief_std" in r]
    if not ops:
        return math.nan
    effort = np.mean([min(1.0, float(np.linalg.norm(r["human_force"])) / float(r["max_force"])) for r in ops])
    sig = np.array([float(r["belief_std"]) for r in ops])
    unc = float(np.mean(sig / (sig + cfg.sigma_ref)))
    cost, live = 0.0, set()
    for r in records:
        if r["kind"] != "cue" or not start <= r["t"] <= end:
            continue
        now = set(r.get("cues", ()))
        cost += sum(float(cue_costs.get(c, 0.0)) for c in now - live)
        live = now
    duration = max(end - start, 1e-9)
    cues = min(1.0, cost / duration / cfg.cue_cost_rate_ref)
    tp = min(1.0, completion_time / time_limit) if time_limit > 0 else 0.0
    return float(cfg.w_effort * effort + cfg.w_cues * cues + cfg.w_uncertainty * unc + cfg.w_time * tp)


def trial_metrics(directory: str | Path, config: MetricsConfig | None = None,
                  workload: WorkloadConfig | None = None) -> dict[str, Any]:
    """The metrics of one trial directory (module docstring) as one flat row."""
    from teleonudge.plant.logs import SCHEMAS, read_sensor_log

    cfg = config or MetricsConfig()
    directory = Path(directory)
    records = _records(directory)
    meta, t_start, t_end, end_success = _trial_info(records, directory)
    engaged = _engaged_at(records, t_start)
    start = engaged if engaged is not None else t_start
    succ = [r for r in records if r["kind"] == "success" and r["t"] >= t_start]
    success_t = next((float(r["t"]) for r in succ if r.get("success")), None)
    time_limit = float(meta.get("time_limit", meta.get("duration", math.inf)) or math.inf)
    arm = read_sensor_log(directory / "arm.csv", SCHEMAS["arm"])
    t = arm["t"].to_numpy(dtype=float)
    last_t = float(t[-1]) if t.size else start
    end = t_end if t_end is not None else last_t
    success = success_t is not None and success_t - start <= time_limit + 1e-9
    if success_t is None and end_success:
        success, success_t = True, end
    finish = success_t if success else end
    completion = min(max(finish - start, 0.0), time_limit)
    timeout = (not success) and (end - start >= time_limit - 1e-9)
    sel = (t >= start - 1e-12) & (t <= finish + 1e-12)
    if "global_state" in arm.columns and (arm["global_state"].to_numpy() == 5).any():
        sel &= arm["global_state"].to_numpy() == 5
    ts = t[sel]
    pos = _columns(arm, ("ee_x", "ee_y", "ee_z"))[sel]
    force = np.linalg.norm(_columns(arm, ("ee_fx", "ee_fy", "ee_fz"))[sel], axis=1)
    torque = np.linalg.norm(_columns(arm, ("ee_mx", "ee_my", "ee_mz"))[sel], axis=1)
    if cfg.velocity_source == "twist":
        vel = _columns(arm, ("ee_vx", "ee_vy", "ee_vz"))[sel]
        if not np.isfinite(vel).all():
            vel = np.gradient(pos, ts, axis=0) if ts.size > 1 else np.zeros_like(pos)
    else:
        vel = np.gradient(pos, ts, axis=0) if ts.size > 1 else np.zeros_like(pos)
    speed = np.linalg.norm(vel, axis=1)
    acc = np.linalg.norm(np.gradient(vel, ts, axis=0), axis=1) if ts.size > 1 else np.zeros(ts.size)
    contact = force >= cfg.contact_force_threshold
    approach = ~contact
    period = float(np.median(np.diff(ts))) if ts.size > 1 else 0.0
    q = cfg.percentile
    row: dict[str, Any] = {
        "trial_dir": str(directory),
        "trial_id": meta.get("trial_id", directory.name),
        "participant": str(meta.get("participant", meta.get("operator_id", ""))),
        "task": meta.get("task", ""),
        "mode": meta.get("mode", ""),
        "recommender": meta.get("recommender", ""),
        "arm": str(meta.get("arm", "") or ""),
        "fidelity": meta.get("fidelity", ""),
        "index": meta.get("index", math.nan),
        "task_trial": meta.get("task_trial", math.nan),
        "peg": meta.get("peg", ""),
        "training": bool(meta.get("training", False)),
        "time_limit": time_limit,
        "completion_time": completion,
        "success": bool(success),
        "timeout": bool(timeout),
        "path_length": float(np.sum(np.linalg.norm(np.diff(pos, axis=0), axis=1))) if len(pos) > 1 else 0.0,
        "samples": int(ts.size),
        "contact_time": float(contact.sum()) * period,
        "contact_fraction": float(contact.mean()) if ts.size else math.nan,
    }
    row.update(_segment_stats("approach", speed, acc, approach, cfg))
    row.update(_segment_stats("contact", speed, acc, contact, cfg))
    ok = int(contact.sum()) >= cfg.min_segment_samples
    fc, mc = force[contact], torque[contact]
    row.update({
        "force_median": float(np.median(fc)) if ok else math.nan,
        f"force_p{q:g}": _percentile(fc, q) if ok else math.nan,
        "force_max": float(np.max(fc)) if ok else math.nan,
        "torque_median": float(np.median(mc)) if ok else math.nan,
        f"torque_p{q:g}": _percentile(mc, q) if ok else math.nan,
        "torque_max": float(np.max(mc)) if ok else math.nan,
        "acc_p{:g}".format(q): _percentile(acc, q) if ts.size else math.nan,
    })
    window = [r for r in records if start - 1e-12 <= r["t"] <= finish + 1e-12]
    events = [r for r in window if r["kind"] == "note" and r.get("text") == "task_event"]
    row["inadmissible_attempts"] = sum(1 for r in events if r.get("event") == "inadmissible_attempt")
    placed_order = [str(r.get("part")) for r in events if r.get("event") == "place"]
    row["parts_placed"] = len(placed_order)
    row["detour"] = _planner_detour(meta, placed_order) if meta.get("task") == "gearbox" else math.nan
    cue_records = [r for r in window if r["kind"] == "cue"]
    live: set[str] = set()
    issued = 0
    for r in cue_records:
        now = set(r.get("cues", ()))
        issued += len(now - live)
        live = now
    row["cues_issued"] = issued
    row["parameter_changes"] = sum(1 for r in window if r["kind"] == "parameters")
    row["workload_proxy"] = workload_proxy(records, start, finish, completion, time_limit, workload)
    return row


def find_trial_dirs(root: str | Path) -> list[Path]:
    """Every directory below ``root`` (or ``root`` itself) holding a ``recommender.jsonl``
    and an ``arm.csv``, sorted — except those under a hidden directory (a study's ``.scratch``,
    where running trials write) or named ``*.partial`` (a trial's logs not yet fully in the
    study): both are left only by a run that was stopped, whose trials are re-run on resume."""
    root = Path(root)
    if not root.exists():
        raise FileNotFoundError(f"log directory not found: {str(root)!r}")
    dirs = set()
    for p in root.rglob("recommender.jsonl"):
        parts = p.parent.relative_to(root).parts
        if any(q.startswith(".") or q.endswith(".partial") for q in parts):
            continue
        if (p.parent / "arm.csv").is_file():
            dirs.add(p.parent)
    return sorted(dirs)


def metrics_table(root: str | Path, config: MetricsConfig | None = None, workload: WorkloadConfig | None = None) -> Any:
    """A pandas DataFrame with one row per trial directory under ``root``."""
    import pandas as pd

    rows = [trial_metrics(d, config, workload) for d in find_trial_dirs(root)]
    if not rows:
        raise ConfigError(f"no trial logs (recommender.jsonl + arm.csv) found under {str(root)!r}")
    return pd.DataFrame(rows)


# --------------------------------------------------------------------------------------------
# NASA-TLX (5.4)
# --------------------------------------------------------------------------------------------


def read_tlx(path: str | Path) -> Any:
    """A NASA-TLX CSV in the 5.4 format — a running trial index, the feedback mode, the six item
    ratings (0-100) and the anonymous operator id; comma or semicolon separated; common
    column names are recognised (e.g. ``trial``/``trial_index``, ``operator``/``operator_id``,
    ``mental``/``mental_demand``). Returns a DataFrame with canonical columns and the raw TLX
    total ``tlx_total`` (mean of the six items, as in 6.1.3). A rating outside [0, 100], a
    non-number or a missing column raises naming the line and column."""
    import pandas as pd

    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read NASA-TLX file {str(path)!r}: {exc}") from exc
    first = text.splitlines()[0] if text.strip() else ""
    sep = ";" if first.count(";") > first.count(",") else ","
    reader = csv.DictReader(io.StringIO(text), delimiter=sep)
    if reader.fieldnames is None:
        raise ConfigError(f"NASA-TLX file {str(path)!r} is empty")
    mapping = {}
    for name in reader.fieldnames:
        key = _TLX_ALIASES.get(name.strip().lower().replace(" ", "_").replace("-", "_"))
        if key:
            mapping[name] = key
    need = ("trial_index", "mode", "operator_id", *TLX_ITEMS)
    missing = [c for c in need if c not in mapping.values()]
    if missing:
        raise ConfigError(f"NASA-TLX file {str(path)!r} lacks column(s) {missing}; found {reader.fieldnames}")
    rows = []
    for line, raw in enumerate(reader, start=2):
        row: dict[str, Any] = {}
        for src, dst in mapping.items():
            value = (raw.get(src) or "").strip()
            if dst in TLX_ITEMS:
                try:
                    v = float(value)
                except ValueError:
                    raise ConfigError(f"{path} line {line}: {dst} = {value!r} is not a number") from None
                if not 0.0 <= v <= 100.0:
                    raise ConfigError(f"{path} line {line}: {dst} = {v} is outside [0, 100]")
                row[dst] = v
            elif dst == "trial_index":
                try:
                    row[dst] = int(float(value))
                except ValueError:
                    raise ConfigError(f"{path} line {line}: trial index {value!r} is not a number") from None
            else:
                row[dst] = value
        rows.append(row)
    df = pd.DataFrame(rows)
    df["tlx_total"] = tlx_total(df)
    return df


def tlx_total(df: Any) -> Any:
    """Raw TLX: the mean of the six item ratings (0-100)."""
    return df[list(TLX_ITEMS)].mean(axis=1)


def attach_tlx(metrics: Any, tlx: Any) -> Any:
    """Join TLX ratings onto trial metrics by (participant = operator_id, index = trial_index);
    a mode that disagrees with the trial's mode raises naming the trial."""
    m = metrics.copy()
    t = tlx.rename(columns={"operator_id": "participant", "trial_index": "index"})
    t = t[["participant", "index", "mode", *TLX_ITEMS, "tlx_total"]].rename(columns={"mode": "tlx_mode"})
    m["index"] = m["index"].astype(float)
    t["index"] = t["index"].astype(float)
    out = m.merge(t, on=["participant", "index"], how="left")
    bad = out[out["tlx_mode"].notna() & (out["tlx_mode"] != out["mode"])]
    if len(bad):
        r = bad.iloc[0]
        raise ConfigError(f"NASA-TLX mode {r['tlx_mode']!r} differs from the logged mode {r['mode']!r} "
                          f"for participant {r['participant']} trial {r['index']:.0f}")
    return out.drop(columns=["tlx_mode"])


# --------------------------------------------------------------------------------------------
# aggregation and statistics
# --------------------------------------------------------------------------------------------


def aggregate(df: Any, metrics: Iterable[str], by: Sequence[str] = ("participant", "task", "mode")) -> Any:
    """Per-group means of ``metrics`` (5.5: per participant and mode over repetitions/pegs);
    training trials are excluded; ``success`` becomes the success rate; ``n_trials`` counts."""
    d = df[~df["training"].astype(bool)].copy() if "training" in df.columns else df.copy()
    cols = [m for m in metrics if m in d.columns]
    for c in cols:
        d[c] = d[c].astype(float)
    g = d.groupby(list(by), sort=True)
    out = g[cols].mean()
    out["n_trials"] = g.size()
    return out.reset_index()


def within_participant_z(agg: Any, metric: str, group: Sequence[str] = ("participant", "task")) -> Any:
    """The metric z-scored within each participant (and task): (x - mean) / sd over that
    participant's cells (sd with ddof = 1; a participant whose cells are all equal gets 0)."""
    def z(x):
        sd = x.std(ddof=1)
        return (x - x.mean()) / sd if sd and np.isfinite(sd) and sd > 0 else x * 0.0

    return agg.groupby(list(group), sort=False)[metric].transform(z)


@dataclasses.dataclass(frozen=True)
class PearsonResult:
    r: float
    low: float
    high: float
    p: float
    n: int
    confidence: float


def pearson(x: Sequence[float], y: Sequence[float], confidence: float = 0.95) -> PearsonResult:
    """Pearson's r with a Fisher-z confidence interval, tanh(atanh r +- z_{(1+c)/2} / sqrt(n - 3)),
    and the two-sided p-value of the t test; pairs with a NaN are dropped. NaN for n < 4 or a
    constant variable."""
    from scipy import stats

    a, b = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    n = int(a.size)
    if n < 4 or np.std(a) == 0 or np.std(b) == 0:
        return PearsonResult(math.nan, math.nan, math.nan, math.nan, n, confidence)
    r = float(np.corrcoef(a, b)[0, 1])
    r = max(-1.0, min(1.0, r))
    zc = float(stats.norm.ppf(0.5 + confidence / 2))
    zr = math.atanh(max(-0.999999999999, min(0.999999999999, r)))
    half = zc / math.sqrt(n - 3)
    t = r * math.sqrt((n - 2) / max(1e-300, 1 - r * r))
    p = float(2 * stats.t.sf(abs(t), n - 2))
    return PearsonResult(r, math.tanh(zr - half), math.tanh(zr + half), p, n, confidence)


@dataclasses.dataclass(frozen=True)
class PairedDifference:
    """Mean of (b - a) over paired units, its t confidence interval and Cohen's d_z."""

    mean: float
    low: float
    high: float
    dz: float
    n: int
    confidence: float


def paired_difference(a: Sequence[float], b: Sequence[float], confidence: float = 0.95) -> PairedDifference:
    """Paired difference b - a (e.g. a mode minus manual, per participant): mean, Student-t
    interval mean +- t_{(1+c)/2, n-1} sd / sqrt(n), and d_z = mean / sd. Pairs with a NaN are
    dropped; NaN interval for n < 2."""
    from scipy import stats

    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.shape != y.shape:
        raise ParameterError(f"paired_difference needs equal lengths, got {x.shape} and {y.shape}")
    d = (y - x)[np.isfinite(x) & np.isfinite(y)]
    n = int(d.size)
    if n == 0:
        return PairedDifference(math.nan, math.nan, math.nan, math.nan, 0, confidence)
    mean = float(d.mean())
    if n < 2:
        return PairedDifference(mean, math.nan, math.nan, math.nan, n, confidence)
    sd = float(d.std(ddof=1))
    half = float(stats.t.ppf(0.5 + confidence / 2, n - 1)) * sd / math.sqrt(n)
    dz = mean / sd if sd > 0 else math.nan
    return PairedDifference(mean, mean - half, mean + half, float(dz), n, confidence)
