"""Analysis of study logs (simulated or real) into tables, figures and a Markdown report
(thesis 5.5, 6).

:func:`analyze` works on any directory of trial logs in the plant's formats
(``teleonudge study analyze LOGDIR``): per-trial metrics (:mod:`teleonudge.studies.metrics`),
a NASA-TLX CSV when one is found (any ``*tlx*.csv`` below the directory; else the model
workload proxy of simulated participants, labelled as a model quantity), per participant x
task x mode [x arm] cells, within-participant z-scores, effect sizes of every mode against
Manual and Baseline (paired over participants: mean difference, 95% t interval, Cohen's d_z),
the arm comparison (e.g. bandit vs Stackelberg, paired over participants in the modes that use
a recommender), Pearson correlations with 95% intervals (6.3.3), the figures of
:mod:`teleonudge.studies.figures` and ``report.md``.

Nothing here asserts a result: every statement in the report is derived from a measured
interval — "lower/higher" only when the 95% interval excludes zero, otherwise "no detectable
difference" — and the report lists where nudging did *not* help.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from teleonudge.models.config import ConfigError

from . import figures as F
from .metrics import (
    TLX_ITEMS,
    WORKLOAD_PROXY_LABEL,
    MetricsConfig,
    attach_tlx,
    metrics_table,
    paired_difference,
    pearson,
    read_tlx,
    within_participant_z,
)
from .modes import MODE_NAMES, load_modes

__all__ = ["CELL_METRICS", "LOWER_IS_BETTER", "load_trials", "expand_arms", "cells_table", "effects_vs",
           "arm_comparison", "correlations", "analyze", "analyze_study", "verdict"]

#: Metrics aggregated per participant x task x mode (x arm).
CELL_METRICS: tuple[str, ...] = (
    "completion_time", "success", "timeout", "path_length", "approach_speed_median", "approach_speed_p95",
    "approach_acc_p95", "contact_speed_p95", "contact_acc_p95", "acc_p95", "force_median", "force_p95", "torque_p95",
    "contact_time", "inadmissible_attempts", "detour", "cues_issued", "parameter_changes", "workload_proxy",
    "tlx_total", *TLX_ITEMS,
)
#: Direction of "better" for the report's verdicts (success: higher is better).
LOWER_IS_BETTER = {"completion_time": True, "success": False, "timeout": True, "path_length": True, "force_p95": True,
                   "torque_p95": True, "approach_acc_p95": True, "approach_speed_p95": True, "inadmissible_attempts": True,
                   "detour": True, "workload": True, "acc_p95": True}
_UNITS = {"completion_time": "s", "path_length": "m", "force_p95": "N", "torque_p95": "N m", "approach_acc_p95": "m/s^2",
          "approach_speed_p95": "m/s", "acc_p95": "m/s^2", "detour": "m", "success": "", "timeout": "",
          "inadmissible_attempts": "", "workload": ""}


def load_trials(logdir: str | Path, config: MetricsConfig | None = None) -> tuple[Any, str]:
    """Per-trial metrics under ``logdir``, with NASA-TLX joined when a ``*tlx*.csv`` exists;
    returns (table, workload column: ``tlx_total`` or ``workload_proxy``)."""
    import pandas as pd

    df = metrics_table(logdir, config)
    tlx_files = sorted(Path(logdir).rglob("*tlx*.csv"))
    if tlx_files:
        tlx = pd.concat([read_tlx(p) for p in tlx_files], ignore_index=True)
        df = attach_tlx(df, tlx)
    fallback = df["recommender"].astype(str).replace("", "all")
    df["arm"] = df["arm"].where(df["arm"].astype(str) != "", fallback)
    workload = "tlx_total" if "tlx_total" in df and df["tlx_total"].notna().any() else "workload_proxy"
    return df, workload


def expand_arms(df: Any, shared: str = "shared") -> Any:
    """Trials of arm ``shared`` (modes without a recommender) counted in every other arm."""
    import pandas as pd

    arms = [a for a in sorted(set(df["arm"])) if a != shared]
    if not arms:
        return df.assign(arm=df["arm"].replace(shared, "all"))
    parts = [df[df["arm"] != shared]]
    s = df[df["arm"] == shared]
    for a in arms:
        parts.append(s.assign(arm=a))
    return pd.concat(parts, ignore_index=True)


def cells_table(df: Any, workload: str) -> Any:
    """Participant x task x mode x arm means of :data:`CELL_METRICS` (training excluded), with
    ``workload`` (the chosen workload column) and its within-participant z-score."""
    from .metrics import aggregate

    cells = aggregate(df, CELL_METRICS, by=("arm", "participant", "task", "mode"))
    cells["workload"] = cells[workload] if workload in cells else np.nan
    cells["workload_z"] = within_participant_z(cells, "workload", group=("arm", "participant", "task"))
    return cells


def verdict(metric: str, low: float, high: float, n: int) -> str:
    """Plain-language reading of a 95% interval of (mode - reference)."""
    if n == 0:
        return "not measured"
    if n < 2 or not (np.isfinite(low) and np.isfinite(high)):
        return "too few paired participants for an interval"
    lower_better = LOWER_IS_BETTER.get(metric, True)
    if low > 0:
        return "worse" if lower_better else "better"
    if high < 0:
        return "better" if lower_better else "worse"
    return "no detectable difference (interval includes 0)"


def _paired(cells: Any, metric: str, task: str, arm: str, a: str, b: str) -> Any:
    d = cells[(cells["task"] == task) & (cells["arm"] == arm)]
    pa = d[d["mode"] == a].set_index("participant")[metric]
    pb = d[d["mode"] == b].set_index("participant")[metric]
    common = sorted(set(pa.index) & set(pb.index))
    return paired_difference(pa.loc[common].to_numpy(dtype=float), pb.loc[common].to_numpy(dtype=float))


def effects_vs(cells: Any, reference: str, metrics: Sequence[str], modes: Sequence[str]) -> Any:
    """Every mode against ``reference``, per arm and task: paired (mode - reference)."""
    import pandas as pd

    rows = []
    for arm in sorted(set(cells["arm"])):
        for task in sorted(set(cells["task"])):
            for mode in modes:
                if mode == reference:
                    continue
                for metric in metrics:
                    if metric not in cells or not cells[metric].notna().any():
                        continue
                    r = _paired(cells, metric, task, arm, reference, mode)
                    if r.n == 0:
                        continue
                    rows.append({"arm": arm, "task": task, "mode": mode, "reference": reference, "metric": metric, "n": r.n,
                                 "mean_difference": r.mean, "low": r.low, "high": r.high, "dz": r.dz,
                                 "verdict": verdict(metric, r.low, r.high, r.n)})
    return pd.DataFrame(rows)


def arm_comparison(cells: Any, arm_a: str, arm_b: str, metrics: Sequence[str], modes: Sequence[str]) -> Any:
    """Paired over participants, per task and recommender mode: (arm_b - arm_a)."""
    import pandas as pd

    rows = []
    for task in sorted(set(cells["task"])):
        for mode in modes:
            for metric in metrics:
                if metric not in cells or not cells[metric].notna().any():
                    continue
                d = cells[(cells["task"] == task) & (cells["mode"] == mode)]
                pa = d[d["arm"] == arm_a].set_index("participant")[metric]
                pb = d[d["arm"] == arm_b].set_index("participant")[metric]
                common = sorted(set(pa.index) & set(pb.index))
                if not common:
                    continue
                r = paired_difference(pa.loc[common].to_numpy(dtype=float), pb.loc[common].to_numpy(dtype=float))
                v = verdict(metric, r.low, r.high, r.n)
                reading = {"better": f"{arm_b} better", "worse": f"{arm_a} better"}.get(v, v)
                rows.append({"task": task, "mode": mode, "metric": metric, "a": arm_a, "b": arm_b, "n": r.n,
                             "mean_difference": r.mean, "low": r.low, "high": r.high, "dz": r.dz, "reading": reading})
    return pd.DataFrame(rows)


def correlations(cells: Any, pairs: Sequence[tuple[str, str]]) -> dict:
    """Pearson r [95% CI] per task (and over both tasks, key ``"all"``) for (x, y) pairs of
    participant x mode cells (6.3.2, 6.3.3)."""
    out = {}
    for x, y in pairs:
        if x not in cells or y not in cells:
            continue
        for task, g in list(cells.groupby("task")) + [("all", cells)]:
            out[(task, x, y)] = pearson(g[x], g[y])
    return out


def _fmt(v: float, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.{digits}g}"


def _mode_table(cells: Any, task: str, arm: str, order: Sequence[str], labels: dict[str, str], wl_label: str) -> list[str]:
    d = cells[(cells["task"] == task) & (cells["arm"] == arm)]
    if d.empty:
        return []
    lines = [f"| mode | n | time [s] mean ± SD | success | p95 force [N] | p95 torque [N m] | p95 approach acc [m/s²] | "
             f"inadmissible | detour [m] | {wl_label} |", "|" + "---|" * 10]
    for m in order:
        g = d[d["mode"] == m]
        if g.empty:
            continue
        lines.append(
            f"| {labels.get(m, m)} | {g['participant'].nunique()} | {_fmt(g['completion_time'].mean())} ± "
            f"{_fmt(g['completion_time'].std(ddof=1))} | {_fmt(g['success'].mean())} | {_fmt(g['force_p95'].mean())} | "
            f"{_fmt(g['torque_p95'].mean())} | {_fmt(g['approach_acc_p95'].mean())} | "
            f"{_fmt(g['inadmissible_attempts'].mean())} | {_fmt(g['detour'].mean())} | {_fmt(g['workload'].mean())} |")
    return lines


def analyze(logdir: str | Path, out: str | Path, study: dict | None = None, config: MetricsConfig | None = None) -> dict[str, Any]:
    """Analyse every trial under ``logdir`` into ``out`` (metrics.csv, cells.csv, effects.csv,
    arms.csv, figures/, report.md); returns the paths and the headline numbers."""
    if not Path(logdir).is_dir():
        raise FileNotFoundError(f"log directory not found: {str(logdir)!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    figdir = out / "figures"
    df, wl_col = load_trials(logdir, config)
    df.to_csv(out / "metrics.csv", index=False)
    data = expand_arms(df)
    modes_cfg = load_modes()
    labels = modes_cfg.labels()
    present = [m for m in MODE_NAMES if m in set(data["mode"])] + sorted(set(data["mode"]) - set(MODE_NAMES) - {""})
    is_tlx = wl_col == "tlx_total"
    wl_label = "NASA-TLX total (0-100)" if is_tlx else WORKLOAD_PROXY_LABEL
    cells = cells_table(data, wl_col)
    cells.to_csv(out / "cells.csv", index=False)
    metrics = ["completion_time", "success", "path_length", "force_p95", "torque_p95", "approach_acc_p95",
               "inadmissible_attempts", "detour", "workload"]
    eff = [effects_vs(cells, ref, metrics, present) for ref in ("manual", "base") if ref in present]
    import pandas as pd

    effects = pd.concat(eff, ignore_index=True) if eff else pd.DataFrame()
    effects.to_csv(out / "effects.csv", index=False)
    arms = sorted(set(cells["arm"]))
    rec_modes = [m for m in present if m in modes_cfg.modes and modes_cfg[m].uses_recommender]
    armcmp = pd.DataFrame()
    if len(arms) >= 2:
        armcmp = pd.concat([arm_comparison(cells, arms[i], arms[j], metrics, rec_modes)
                            for i in range(len(arms)) for j in range(i + 1, len(arms))], ignore_index=True)
    armcmp.to_csv(out / "arms.csv", index=False)
    corr = correlations(cells, [("force_p95", "workload"), ("acc_p95", "workload"), ("completion_time", "workload")])

    figs: list[Path] = []
    main_arm = arms[0] if arms else "all"

    def keep(p: Path | None) -> None:
        if p is not None:
            figs.append(p)

    tasks = [t for t in ("gearbox", "insertion") if t in set(cells["task"])]
    # file names carry the thesis figure numbers without dots (Path.with_suffix would cut them)
    numbers = {"gearbox": ("6_01", "6_02", "6_03", "6_04", "6_05", "6_06", "6_07"),
               "insertion": ("6_08", "6_09", "6_10", "6_11", "6_11z", "6_12", "6_11p")}
    for arm in arms:
        c_arm = cells[cells["arm"] == arm]
        t_arm = data[data["arm"] == arm]
        suffix = f"_{arm}" if len(arms) > 1 else ""
        for task in tasks:
            n = numbers[task]
            tt = task.capitalize()
            keep(F.time_and_success(c_arm, task, present, labels, figdir / f"fig{n[0]}_{task}_time_success{suffix}",
                                    f"{tt} ({arm})"))
            keep(F.distributions_by_mode(t_arm, task, [("approach_speed_p95", "approach speed p95 [m/s]"),
                                                       ("approach_acc_p95", "approach acceleration p95 [m/s²]")],
                                         present, labels, figdir / f"fig{n[1]}_{task}_kinematics{suffix}",
                                         f"{tt}: approach kinematics by mode ({arm})"))
            keep(F.distributions_by_mode(t_arm, task, [("force_p95", "contact force p95 [N]"), ("torque_p95", "contact torque p95 [N m]")],
                                         present, labels, figdir / f"fig{n[2]}_{task}_forces{suffix}",
                                         f"{tt}: contact force and torque by mode ({arm})"))
            keep(F.workload_by_mode(c_arm, task, "workload", wl_label, present, labels,
                                    figdir / f"fig{n[3]}_{task}_workload{suffix}", f"{tt}: workload by mode ({arm})"))
            keep(F.workload_z(c_arm, task, "workload_z", f"{wl_label}, z within participant", present, labels,
                              figdir / f"fig{n[4]}_{task}_workload_z{suffix}", f"{tt}: workload z-scored within participants"))
            if is_tlx:
                keep(F.subscales(c_arm, task, TLX_ITEMS, present, labels, figdir / f"fig{n[5]}_{task}_tlx_subscales{suffix}",
                                 f"{tt}: NASA-TLX subscales"))
            keep(F.paired_lines(c_arm, task, "workload", wl_label, present, labels, figdir / f"fig{n[6]}_{task}_paired{suffix}",
                                f"{tt}: workload per participant"))
        keep(F.workload_by_task(c_arm, "workload", wl_label, present, labels, figdir / f"fig6_13_workload_by_task{suffix}",
                                f"Workload by task ({arm})"))
        if is_tlx:
            keep(F.subscales_by_task(c_arm, TLX_ITEMS, figdir / f"fig6_14_subscales_by_task{suffix}", "NASA-TLX subscales by task"))
        keep(F.scatter_modes(c_arm, "completion_time", "workload", "completion time [s]", wl_label, present, labels,
                             figdir / f"fig6_15_efficiency_workload{suffix}", f"Efficiency vs workload ({arm})"))
        c_corr = correlations(c_arm, [("force_p95", "workload"), ("acc_p95", "workload"), ("completion_time", "workload")])
        keep(F.scatter_points(c_arm, [("force_p95", "workload", "contact force p95 [N]", wl_label),
                                      ("acc_p95", "workload", "acceleration p95 [m/s²]", wl_label)], c_corr,
                              figdir / f"fig6_16_interaction_workload{suffix}", f"Workload vs interaction features ({arm})"))
        keep(F.scatter_points(c_arm, [("completion_time", "workload", "completion time [s]", wl_label)], c_corr,
                              figdir / f"fig6_17_time_workload{suffix}", f"Workload vs completion time ({arm})"))
    if len(arms) >= 2:
        for metric, lab in (("completion_time", "completion time [s]"), ("force_p95", "contact force p95 [N]"),
                            ("workload", wl_label)):
            keep(F.arms_by_mode(cells[cells["mode"].isin(rec_modes)], metric, lab, rec_modes, labels,
                                figdir / f"arms_{metric}", f"{metric} by recommender"))

    report = _report(df, data, cells, effects, armcmp, corr, figs, out, wl_label, is_tlx, labels, present, arms, study)
    (out / "report.md").write_text(report)
    return {"report": str(out / "report.md"), "figures": [str(p) for p in figs], "trials": int(len(df)),
            "workload": wl_col, "arms": arms, "main_arm": main_arm}


def _report(df: Any, data: Any, cells: Any, effects: Any, armcmp: Any, corr: dict, figs: list[Path], out: Path,
            wl_label: str, is_tlx: bool, labels: dict[str, str], modes: list[str], arms: list[str], study: dict | None) -> str:
    L: list[str] = ["# teleonudge study report", ""]
    n_trials = int((~df["training"].astype(bool)).sum())
    fid = sorted(set(df["fidelity"].astype(str)) - {""}) or ["unknown"]
    L += [f"Trials analysed: {n_trials} (training trials excluded) from {df['participant'].nunique()} participants; "
          f"fidelity: {', '.join(fid)}; arms: {', '.join(arms)}.", ""]
    if study:
        cfg = study.get("config", {})
        L += [f"Study `{cfg.get('name', '')}`: seed {cfg.get('seed')}, mismatch level {cfg.get('mismatch')}, "
              f"engine `{cfg.get('engine')}`, arms {cfg.get('arms')}.", ""]
    L += ["**How to read this report.** Every number below was measured from the logs; the report states no result "
          "it did not measure. Differences are paired over participants (mode minus reference, or arm B minus arm A) "
          "with 95% Student-t intervals and Cohen's d_z; a difference is called better or worse only when its interval "
          "excludes zero.", ""]
    if is_tlx:
        L += ["**Workload.** NASA-TLX ratings were found next to the logs; workload is the raw NASA-TLX total (the mean "
              "of the six items, 0-100; 6.1.3), joined to the trials by operator id and running trial index.", ""]
    else:
        L += [f"**Workload.** No NASA-TLX file was found, so workload is the *{WORKLOAD_PROXY_LABEL}*: a model quantity "
              "computed from the simulated participant's effort, belief uncertainty, cue load and time use. It is not a "
              "NASA-TLX score and is not comparable with the thesis's TLX values.", ""]
    if "model" in fid:
        L += ["**Model level.** Participants are simulated (the follower operator with drawn bounded-rationality traits); "
              "the gearbox world at model level has no contact geometry, so its force and torque columns are empty "
              "(n/a) there.", ""]
    for arm in arms:
        for task in ("gearbox", "insertion"):
            lines = _mode_table(cells, task, arm, modes, labels, "workload")
            if lines:
                L += [f"## {task.capitalize()} — arm `{arm}`", "", *lines, ""]
    if not effects.empty:
        L += ["## Effects against Manual and Baseline", "",
              "| arm | task | mode | vs | metric | n | mean diff | 95% CI | d_z | reading |", "|" + "---|" * 10]
        for _, r in effects.iterrows():
            L.append(f"| {r['arm']} | {r['task']} | {labels.get(r['mode'], r['mode'])} | {labels.get(r['reference'], r['reference'])} | "
                     f"{r['metric']} | {r['n']} | {_fmt(r['mean_difference'])} | [{_fmt(r['low'])}, {_fmt(r['high'])}] | "
                     f"{_fmt(r['dz'])} | {r['verdict']} |")
        L.append("")
        vs_manual = effects[effects["reference"] == "manual"]
        nohelp = vs_manual[vs_manual["verdict"] != "better"]
        L += ["### Where nudging did not help (vs Manual)", ""]
        for metric in ("completion_time", "success", "force_p95", "workload"):
            sub = nohelp[nohelp["metric"] == metric]
            if sub.empty:
                continue
            items = ", ".join(f"{labels.get(r['mode'], r['mode'])} ({r['task']}, {r['arm']}: {r['verdict']})" for _, r in sub.iterrows())
            L.append(f"- **{metric}**: {items}.")
        helped = vs_manual[vs_manual["verdict"] == "better"]
        if not helped.empty:
            L += ["", "Measured improvements over Manual (interval excludes zero): " + ", ".join(
                f"{labels.get(r['mode'], r['mode'])} {r['metric']} ({r['task']}, {r['arm']}: {_fmt(r['mean_difference'])} "
                f"[{_fmt(r['low'])}, {_fmt(r['high'])}])" for _, r in helped.iterrows()) + "."]
        L.append("")
    if not armcmp.empty:
        L += ["## Recommenders compared (modes with a recommender)", "",
              "| task | mode | metric | B − A | n | mean diff | 95% CI | d_z | reading |", "|" + "---|" * 9]
        for _, r in armcmp.iterrows():
            L.append(f"| {r['task']} | {labels.get(r['mode'], r['mode'])} | {r['metric']} | {r['b']} − {r['a']} | {r['n']} | "
                     f"{_fmt(r['mean_difference'])} | [{_fmt(r['low'])}, {_fmt(r['high'])}] | {_fmt(r['dz'])} | {r['reading']} |")
        wins = armcmp[armcmp["reading"].str.endswith(" better")]
        L += ["", "Where one recommender measurably beat the other: " +
              (", ".join(f"{r['reading']} on {r['metric']} ({r['task']}, {labels.get(r['mode'], r['mode'])})" for _, r in wins.iterrows())
               if not wins.empty else "nowhere — every interval includes zero at this sample size") + ".", ""]
    if corr:
        L += ["## Correlations (participant × mode cells)", "", "| task | x | y | n | r | 95% CI | p |", "|---|---|---|---|---|---|---|"]
        for (task, x, y), c in sorted(corr.items()):
            L.append(f"| {task} | {x} | {y} | {c.n} | {_fmt(c.r)} | [{_fmt(c.low)}, {_fmt(c.high)}] | {_fmt(c.p)} |")
        L.append("")
    if figs:
        L += ["## Figures", ""]
        for p in figs:
            rel = p.relative_to(out)
            L.append(f"- [{p.stem}]({rel}) (PDF: {rel.with_suffix('.pdf')})")
        L.append("")
    L += ["Tables: `metrics.csv` (one row per trial), `cells.csv` (participant × task × mode × arm), `effects.csv`, "
          "`arms.csv`.", ""]
    return "\n".join(L)


def analyze_study(root: str | Path) -> dict[str, Any]:
    """Analyse a study directory written by :func:`teleonudge.studies.study.run_study`."""
    root = Path(root)
    meta = json.loads((root / "study.json").read_text()) if (root / "study.json").is_file() else None
    if not (root / "logs").is_dir():
        raise ConfigError(f"{root} has no logs/ directory")
    return analyze(root / "logs", root / "analysis", meta)
