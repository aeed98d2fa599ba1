"""Figures like the thesis's 6.1-6.17 (matplotlib, Agg backend; PNG and PDF).

Every function takes tidy tables (see :mod:`teleonudge.studies.analysis`) and a path stem, and
writes ``<stem>.png`` and ``<stem>.pdf``; it returns the PNG path, or None when the data needed
are absent (e.g. NASA-TLX subscales without a TLX file). Workload axes say which quantity they
show: the NASA-TLX total when TLX ratings exist, else the model workload proxy (labelled as a
model quantity, never as NASA-TLX). Error bars are standard errors of the mean over
participants, as in the thesis (footnote to 6.1.1).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "time_and_success",
    "distributions_by_mode",
    "workload_by_mode",
    "workload_z",
    "subscales",
    "paired_lines",
    "workload_by_task",
    "subscales_by_task",
    "scatter_modes",
    "scatter_points",
    "arms_by_mode",
    "mismatch_sweep",
]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, stem: Path) -> Path:
    stem.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(stem.with_suffix(".png"), dpi=110, bbox_inches="tight")
    fig.savefig(stem.with_suffix(".pdf"), bbox_inches="tight")
    _plt().close(fig)
    return stem.with_suffix(".png")


def _sem(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.std(x, ddof=1) / math.sqrt(x.size)) if x.size > 1 else 0.0


def _mean(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else math.nan


def _modes(df: Any, order: Sequence[str]) -> list[str]:
    present = set(df["mode"])
    return [m for m in order if m in present]


def time_and_success(cells: Any, task: str, order: Sequence[str], labels: dict[str, str], stem: Path, title: str) -> Path | None:
    """Completion time (box over participant x mode means) and success rate (mean +- SE)."""
    d = cells[cells["task"] == task]
    if d.empty:
        return None
    plt = _plt()
    modes = _modes(d, order)
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
    data = [d[d["mode"] == m]["completion_time"].dropna().to_numpy() for m in modes]
    a.boxplot(data, tick_labels=[labels.get(m, m) for m in modes], showmeans=True)
    a.set_ylabel("completion time [s]")
    a.set_title(f"{title}: task time")
    rates = [d[d["mode"] == m]["success"].to_numpy(dtype=float) for m in modes]
    b.bar(range(len(modes)), [_mean(r) for r in rates], yerr=[_sem(r) for r in rates], capsize=3, color="tab:green")
    b.set_xticks(range(len(modes)), [labels.get(m, m) for m in modes])
    b.set_ylim(0, 1.05)
    b.set_ylabel("success rate")
    b.set_title(f"{title}: success")
    for ax in (a, b):
        ax.tick_params(axis="x", rotation=30)
    return _save(fig, stem)


def distributions_by_mode(trials: Any, task: str, columns: Sequence[tuple[str, str]], order: Sequence[str],
                          labels: dict[str, str], stem: Path, title: str) -> Path | None:
    """Box plots of per-trial features by mode, one panel per (column, axis label)."""
    d = trials[(trials["task"] == task) & ~trials["training"].astype(bool)]
    cols = [(c, lab) for c, lab in columns if c in d.columns and d[c].notna().any()]
    if d.empty or not cols:
        return None
    plt = _plt()
    modes = _modes(d, order)
    fig, axes = plt.subplots(1, len(cols), figsize=(5 * len(cols), 3.8), squeeze=False)
    for ax, (c, lab) in zip(axes[0], cols):
        data = [d[d["mode"] == m][c].dropna().to_numpy() for m in modes]
        data = [x if x.size else np.array([np.nan]) for x in data]
        ax.boxplot(data, tick_labels=[labels.get(m, m) for m in modes], showmeans=True)
        ax.set_ylabel(lab)
        ax.tick_params(axis="x", rotation=30)
    fig.suptitle(title)
    return _save(fig, stem)


def workload_by_mode(cells: Any, task: str, column: str, ylabel: str, order: Sequence[str], labels: dict[str, str],
                     stem: Path, title: str) -> Path | None:
    d = cells[cells["task"] == task]
    if d.empty or column not in d or not d[column].notna().any():
        return None
    plt = _plt()
    modes = _modes(d, order)
    vals = [d[d["mode"] == m][column].to_numpy(dtype=float) for m in modes]
    fig, ax = plt.subplots(figsize=(6, 3.8))
    ax.bar(range(len(modes)), [_mean(v) for v in vals], yerr=[_sem(v) for v in vals], capsize=3, color="tab:purple")
    ax.set_xticks(range(len(modes)), [labels.get(m, m) for m in modes], rotation=30)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    return _save(fig, stem)


def workload_z(cells: Any, task: str, column: str, ylabel: str, order: Sequence[str], labels: dict[str, str],
               stem: Path, title: str) -> Path | None:
    d = cells[cells["task"] == task]
    if d.empty or column not in d or not d[column].notna().any():
        return None
    plt = _plt()
    modes = _modes(d, order)
    data = [d[d["mode"] == m][column].dropna().to_numpy() for m in modes]
    fig, ax = plt.subplots(figsize=(6, 3.8))
    ax.boxplot([x if x.size else np.array([np.nan]) for x in data], tick_labels=[labels.get(m, m) for m in modes], showmeans=True)
    ax.axhline(0.0, color="grey", lw=0.8)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.tick_params(axis="x", rotation=30)
    return _save(fig, stem)


def subscales(cells: Any, task: str, items: Sequence[str], order: Sequence[str], labels: dict[str, str], stem: Path,
              title: str) -> Path | None:
    """Mode x subscale heat map of means (NASA-TLX items)."""
    d = cells[cells["task"] == task]
    if d.empty or not all(i in d and d[i].notna().any() for i in items):
        return None
    plt = _plt()
    modes = _modes(d, order)
    m = np.array([[d[d["mode"] == mo][i].mean() for i in items] for mo in modes])
    fig, ax = plt.subplots(figsize=(7, 0.5 * len(modes) + 1.5))
    im = ax.imshow(m, vmin=0, vmax=100, cmap="viridis", aspect="auto")
    ax.set_xticks(range(len(items)), [i.replace("_", " ") for i in items], rotation=30)
    ax.set_yticks(range(len(modes)), [labels.get(x, x) for x in modes])
    for r in range(m.shape[0]):
        for c in range(m.shape[1]):
            ax.text(c, r, f"{m[r, c]:.0f}", ha="center", va="center", color="w", fontsize=8)
    fig.colorbar(im, ax=ax, label="mean rating (0-100)")
    ax.set_title(title)
    return _save(fig, stem)


def paired_lines(cells: Any, task: str, column: str, ylabel: str, order: Sequence[str], labels: dict[str, str],
                 stem: Path, title: str) -> Path | None:
    d = cells[cells["task"] == task]
    if d.empty or column not in d or not d[column].notna().any():
        return None
    plt = _plt()
    modes = _modes(d, order)
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for pid, g in d.groupby("participant"):
        y = [g[g["mode"] == m][column].mean() if (g["mode"] == m).any() else np.nan for m in modes]
        ax.plot(range(len(modes)), y, marker="o", lw=1, alpha=0.7, label=str(pid))
    ax.set_xticks(range(len(modes)), [labels.get(m, m) for m in modes], rotation=30)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if d["participant"].nunique() <= 12:
        ax.legend(fontsize=7, ncol=2)
    return _save(fig, stem)


def workload_by_task(cells: Any, column: str, ylabel: str, order: Sequence[str], labels: dict[str, str], stem: Path,
                     title: str) -> Path | None:
    if column not in cells or not cells[column].notna().any():
        return None
    plt = _plt()
    modes = _modes(cells, order)
    tasks = sorted(set(cells["task"]))
    fig, ax = plt.subplots(figsize=(7, 3.8))
    w = 0.8 / max(1, len(tasks))
    for k, task in enumerate(tasks):
        d = cells[cells["task"] == task]
        vals = [d[d["mode"] == m][column].to_numpy(dtype=float) for m in modes]
        ax.bar(np.arange(len(modes)) + k * w, [_mean(v) for v in vals],
               yerr=[_sem(v) for v in vals], width=w, capsize=3, label=task)
    ax.set_xticks(np.arange(len(modes)) + w * (len(tasks) - 1) / 2, [labels.get(m, m) for m in modes], rotation=30)
    ax.set_ylabel(ylabel)
    ax.legend()
    ax.set_title(title)
    return _save(fig, stem)


def subscales_by_task(cells: Any, items: Sequence[str], stem: Path, title: str) -> Path | None:
    if not all(i in cells and cells[i].notna().any() for i in items):
        return None
    plt = _plt()
    tasks = sorted(set(cells["task"]))
    fig, ax = plt.subplots(figsize=(7, 3.8))
    w = 0.8 / max(1, len(tasks))
    for k, task in enumerate(tasks):
        d = cells[cells["task"] == task]
        ax.bar(np.arange(len(items)) + k * w, [d[i].mean() for i in items], yerr=[_sem(d[i].to_numpy(dtype=float)) for i in items],
               width=w, capsize=3, label=task)
    ax.set_xticks(np.arange(len(items)) + w * (len(tasks) - 1) / 2, [i.replace("_", " ") for i in items], rotation=30)
    ax.set_ylabel("mean rating (0-100)")
    ax.legend()
    ax.set_title(title)
    return _save(fig, stem)


def scatter_modes(cells: Any, x: str, y: str, xlabel: str, ylabel: str, order: Sequence[str], labels: dict[str, str],
                  stem: Path, title: str) -> Path | None:
    """Mode-wise means (+- SE in both directions), one panel per task (thesis Fig. 6.15)."""
    if y not in cells or not cells[y].notna().any():
        return None
    plt = _plt()
    tasks = sorted(set(cells["task"]))
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.8), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        d = cells[cells["task"] == task]
        for m in _modes(d, order):
            g = d[d["mode"] == m]
            ax.errorbar(g[x].mean(), g[y].mean(), xerr=_sem(g[x].to_numpy(dtype=float)), yerr=_sem(g[y].to_numpy(dtype=float)),
                        fmt="o", capsize=3, label=labels.get(m, m))
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(f"{title}: {task}")
        ax.legend(fontsize=7)
    return _save(fig, stem)


def scatter_points(cells: Any, pairs: Sequence[tuple[str, str, str, str]], correlations: dict, stem: Path, title: str) -> Path | None:
    """Participant x mode points coloured by task, one panel per (x, y, xlabel, ylabel), with
    Pearson r [CI] per task in the legend (thesis Figs. 6.16, 6.17)."""
    usable = [p for p in pairs if p[0] in cells and p[1] in cells and cells[p[1]].notna().any() and cells[p[0]].notna().any()]
    if not usable:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, len(usable), figsize=(5 * len(usable), 3.8), squeeze=False)
    for ax, (x, y, xl, yl) in zip(axes[0], usable):
        for task, g in cells.groupby("task"):
            c = correlations.get((task, x, y))
            lab = task if c is None or not np.isfinite(c.r) else f"{task}: r = {c.r:.2f} [{c.low:.2f}, {c.high:.2f}]"
            ax.scatter(g[x], g[y], s=18, alpha=0.75, label=lab)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.legend(fontsize=7)
    fig.suptitle(title)
    return _save(fig, stem)


def arms_by_mode(cells: Any, metric: str, ylabel: str, order: Sequence[str], labels: dict[str, str], stem: Path,
                 title: str) -> Path | None:
    """Per task: the metric's mean (+- SE) per mode for each arm (recommender)."""
    if metric not in cells or "arm" not in cells:
        return None
    plt = _plt()
    tasks = sorted(set(cells["task"]))
    arms = sorted(set(cells["arm"]))
    fig, axes = plt.subplots(1, len(tasks), figsize=(6 * len(tasks), 3.8), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        d = cells[cells["task"] == task]
        modes = _modes(d, order)
        w = 0.8 / max(1, len(arms))
        for k, arm in enumerate(arms):
            g = d[d["arm"] == arm]
            vals = [g[g["mode"] == m][metric].to_numpy(dtype=float) for m in modes]
            ax.bar(np.arange(len(modes)) + k * w, [_mean(v) for v in vals],
                   yerr=[_sem(v) for v in vals], width=w, capsize=3, label=arm)
        ax.set_xticks(np.arange(len(modes)) + w * (len(arms) - 1) / 2, [labels.get(m, m) for m in modes], rotation=30)
        ax.set_ylabel(ylabel)
        ax.set_title(f"{title}: {task}")
        ax.legend(fontsize=7)
    return _save(fig, stem)


def mismatch_sweep(table: Any, metric: str, ylabel: str, stem: Path, title: str) -> Path | None:
    """Per task: the metric's mean with its CI against the mismatch level, one line per arm."""
    if table is None or table.empty:
        return None
    plt = _plt()
    tasks = sorted(set(table["task"]))
    fig, axes = plt.subplots(1, len(tasks), figsize=(6 * len(tasks), 3.8), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        d = table[(table["task"] == task) & (table["metric"] == metric)]
        for arm, g in d.groupby("arm"):
            g = g.sort_values("mismatch")
            ax.errorbar(g["mismatch"], g["mean"], yerr=[g["mean"] - g["low"], g["high"] - g["mean"]], marker="o", capsize=3,
                        label=arm)
        ax.set_xlabel("mismatch level (0 = model-matched participants)")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{title}: {task}")
        ax.legend(fontsize=7)
    return _save(fig, stem)
