"""Stackelberg vs bandit (``teleonudge compare``): sweep the mismatch between the leader's
follower model and the simulated participants, from model-matched (level 0: every participant
*is* the leader's follower model) to increasingly bounded-rational (levels > 0 scale every
trait's deviation, :mod:`teleonudge.studies.participants`), on both tasks, and report each
recommender's metrics with 95% confidence intervals per level — where the model-based leader
wins and where the bandit does, the question the thesis could not settle (4.2, 7.5.1).

Each level is a study (:func:`teleonudge.studies.study.run_study`) with the same seed, so the
same people are drawn at every level (their deviations scaled) and the arms are paired (common
random numbers). Per level, task and arm, a participant's score is the mean over the
recommender modes; the table gives the mean over participants with its t interval, and the
paired arm difference with its interval and reading (an arm "wins" only when the interval
excludes zero).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from teleonudge.models.config import ParameterError, build, load_toml, require_range

from .protocol import ProtocolConfig
from .recommenders import STUDY_RECOMMENDERS, RecommenderSettings

__all__ = ["CompareConfig", "load_compare_config", "run_compare", "compare_tables"]

COMPARE_METRICS = ("completion_time", "success", "path_length", "force_p95", "inadmissible_attempts", "workload_proxy")


@dataclasses.dataclass(frozen=True)
class CompareConfig:
    """``configs/studies/compare.toml`` / ``compare_quick.toml``."""

    name: str = "compare"
    seed: int = 0
    levels: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0)
    participants: int = 8
    arms: tuple[str, ...] = ("bandit", "stackelberg_discrete")
    engine: str = "exact"
    batch_size: int = 64
    protocol: ProtocolConfig = ProtocolConfig()
    population: str = "studies/participants"
    model_level: str = "studies/model_level"
    modes_source: str = ""
    recommenders: RecommenderSettings = RecommenderSettings()

    def __post_init__(self) -> None:
        if not self.levels:
            raise ParameterError("levels must list at least one mismatch level")
        for lv in self.levels:
            require_range("levels[]", lv, 0.0, 10.0)
        if isinstance(self.participants, bool) or self.participants < 2:
            raise ParameterError(f"participants must be an integer >= 2 (intervals need pairs), got {self.participants!r}")
        bad = [a for a in self.arms if a not in STUDY_RECOMMENDERS or a == "none"]
        if bad or not self.arms:
            raise ParameterError(f"arms {list(self.arms)} must be recommenders from {[r for r in STUDY_RECOMMENDERS if r != 'none']}")


def load_compare_config(source: str | Path = "studies/compare", **overrides: Any) -> CompareConfig:
    data = dict(load_toml(source))
    base = load_toml("studies/protocol")
    proto = data.pop("protocol", {})
    merged = {**base, **{k: v for k, v in proto.items() if not isinstance(v, dict)}}
    for k, v in proto.items():
        if isinstance(v, dict):
            merged[k] = {**base.get(k, {}), **v}
    for k, v in overrides.items():
        if v is not None:
            data[k] = list(v) if isinstance(v, tuple) else v
    merged["participants"] = int(data.get("participants", 8))
    data["protocol"] = merged
    return build(CompareConfig, data, str(source))


def _study_config(cfg: CompareConfig, level: float) -> Any:
    from .study import PlantSample, StudyConfig

    return StudyConfig(name=f"{cfg.name}-mismatch-{level:g}", seed=cfg.seed, participants=cfg.participants, arms=cfg.arms,
                       mismatch=level, engine=cfg.engine, batch_size=cfg.batch_size, protocol=cfg.protocol,
                       population=cfg.population, model_level=cfg.model_level, modes=cfg.modes_source,
                       recommenders=cfg.recommenders, plant=PlantSample(trials=0))


def compare_tables(trials: Any, arms: tuple[str, ...], rec_modes: list[str]) -> tuple[Any, Any]:
    """(per level x task x arm x metric: mean and 95% CI over participants; paired arm
    differences per level x task x metric)."""
    import pandas as pd
    from scipy import stats

    from .metrics import paired_difference

    d = trials[~trials["training"].astype(bool) & trials["mode"].isin(rec_modes) & trials["arm"].isin(arms)]
    rows, diffs = [], []
    for (level, task), g in d.groupby(["mismatch", "task"]):
        per = g.groupby(["arm", "participant"])[[m for m in COMPARE_METRICS if m in g]].mean(numeric_only=True)
        for metric in COMPARE_METRICS:
            if metric not in per:
                continue
            for arm in arms:
                if arm not in per.index.get_level_values(0):
                    continue
                x = per.loc[arm][metric].to_numpy(dtype=float)
                x = x[np.isfinite(x)]
                n = x.size
                mean = float(x.mean()) if n else math.nan
                half = float(stats.t.ppf(0.975, n - 1) * x.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan
                rows.append({"mismatch": level, "task": task, "arm": arm, "metric": metric, "n": n, "mean": mean,
                             "low": mean - half, "high": mean + half})
            for i in range(len(arms)):
                for j in range(i + 1, len(arms)):
                    a, b = arms[i], arms[j]
                    if a not in per.index.get_level_values(0) or b not in per.index.get_level_values(0):
                        continue
                    pa, pb = per.loc[a][metric], per.loc[b][metric]
                    common = sorted(set(pa.index) & set(pb.index))
                    r = paired_difference(pa.loc[common].to_numpy(dtype=float), pb.loc[common].to_numpy(dtype=float))
                    from .analysis import verdict

                    v = verdict(metric if metric != "workload_proxy" else "workload", r.low, r.high, r.n)
                    diffs.append({"mismatch": level, "task": task, "metric": metric, "a": a, "b": b, "n": r.n,
                                  "mean_difference": r.mean, "low": r.low, "high": r.high, "dz": r.dz,
                                  "reading": {"better": f"{b} better", "worse": f"{a} better"}.get(v, v)})
    return pd.DataFrame(rows), pd.DataFrame(diffs)


def run_compare(cfg: CompareConfig, root: str | Path, executor: Any) -> dict[str, Any]:
    """Run every level into ``root/level_<x>`` (resumable), then the tables, figures and
    ``root/compare.md``."""
    import pandas as pd

    from . import figures as F
    from .analysis import _fmt
    from .metrics import metrics_table
    from .modes import load_modes
    from .study import run_study

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    frames = []
    total = 0
    for level in cfg.levels:
        sroot = root / f"level_{level:g}"
        res = run_study(_study_config(cfg, level), sroot, executor, analyze=False)
        total += res["trials"]
        df = metrics_table(sroot / "logs")
        df["mismatch"] = level
        frames.append(df)
    trials = pd.concat(frames, ignore_index=True)
    from .analysis import expand_arms

    trials["arm"] = trials["arm"].where(trials["arm"].astype(str) != "", trials["recommender"])
    trials = expand_arms(trials)
    modes = load_modes(cfg.modes_source or None)
    rec_modes = [m for m in cfg.protocol.modes if modes[m].uses_recommender]
    table, diffs = compare_tables(trials, cfg.arms, rec_modes)
    trials.to_csv(root / "trials.csv", index=False)
    table.to_csv(root / "compare.csv", index=False)
    diffs.to_csv(root / "compare_differences.csv", index=False)
    figs = []
    for metric, lab in (("completion_time", "completion time [s]"), ("success", "success rate"),
                        ("force_p95", "contact force p95 [N]"), ("workload_proxy", "model workload proxy (not NASA-TLX)")):
        p = F.mismatch_sweep(table, metric, lab, root / "figures" / f"compare_{metric}", f"{metric} vs mismatch")
        if p is not None:
            figs.append(p)
    L = ["# Stackelberg vs bandit: the mismatch sweep", "",
         f"Levels {list(cfg.levels)} (0 = every participant is the leader's follower model), {cfg.participants} participants "
         f"per level, arms {list(cfg.arms)}, recommender modes {rec_modes}, seed {cfg.seed}, engine `{cfg.engine}`; "
         f"{total} trials. A participant's score is its mean over the recommender modes; intervals are 95% t intervals over "
         "participants; an arm is said to win only when the paired interval excludes zero.", ""]
    for task in sorted(set(table["task"])) if not table.empty else []:
        L += [f"## {task.capitalize()}", "", "| mismatch | metric | " + " | ".join(f"{a} mean [95% CI]" for a in cfg.arms) +
              " | difference (B − A) [95% CI] | reading |", "|" + "---|" * (len(cfg.arms) + 4)]
        for level in cfg.levels:
            for metric in COMPARE_METRICS:
                cells = []
                for arm in cfg.arms:
                    r = table[(table["mismatch"] == level) & (table["task"] == task) & (table["arm"] == arm) & (table["metric"] == metric)]
                    cells.append("n/a" if r.empty else f"{_fmt(r['mean'].iloc[0])} [{_fmt(r['low'].iloc[0])}, {_fmt(r['high'].iloc[0])}]")
                dd = diffs[(diffs["mismatch"] == level) & (diffs["task"] == task) & (diffs["metric"] == metric)] if not diffs.empty else diffs
                diff = "n/a" if dd.empty else f"{dd['b'].iloc[0]} − {dd['a'].iloc[0]}: {_fmt(dd['mean_difference'].iloc[0])} [{_fmt(dd['low'].iloc[0])}, {_fmt(dd['high'].iloc[0])}]"
                reading = "n/a" if dd.empty else dd["reading"].iloc[0]
                L.append(f"| {level:g} | {metric} | " + " | ".join(cells) + f" | {diff} | {reading} |")
        L.append("")
    wins = diffs[diffs["reading"].str.endswith(" better")] if not diffs.empty else diffs
    L += ["## Where each recommender won", ""]
    if wins.empty:
        L.append("Nowhere: at this sample size every paired interval includes zero.")
    else:
        for _, r in wins.iterrows():
            L.append(f"- mismatch {r['mismatch']:g}, {r['task']}, {r['metric']}: {r['reading']} "
                     f"({_fmt(r['mean_difference'])} [{_fmt(r['low'])}, {_fmt(r['high'])}])")
    L += ["", "## Figures", ""] + [f"- [{p.stem}]({p.relative_to(root)})" for p in figs] + [""]
    (root / "compare.md").write_text("\n".join(L))
    (root / "compare.json").write_text(json.dumps({"config": json.loads(json.dumps(dataclasses.asdict(cfg), default=list)),
                                                   "trials": total}, indent=1, sort_keys=True) + "\n")
    return {"report": str(root / "compare.md"), "trials": total, "figures": [str(p) for p in figs]}
