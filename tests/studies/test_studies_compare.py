"""Stackelberg vs bandit (`teleonudge compare`): the per-level tables against hand-computed
means, t intervals and paired differences; config errors; and the quick sweep end to end."""

from __future__ import annotations

import math
import os
import subprocess

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from teleonudge.models.config import ParameterError
from teleonudge.studies.compare import CompareConfig, compare_tables, load_compare_config


def synthetic_trials() -> pd.DataFrame:
    """Two levels, one task, arms A/B, three participants, recommender modes m1/m2 (plus a
    base-mode trial and a training trial that must be ignored)."""
    rows = []
    times = {  # (level, arm, participant) -> (m1, m2) completion times
        (0.0, "A", "P1"): (10.0, 12.0), (0.0, "A", "P2"): (14.0, 16.0), (0.0, "A", "P3"): (9.0, 13.0),
        (0.0, "B", "P1"): (8.0, 10.0), (0.0, "B", "P2"): (13.0, 13.0), (0.0, "B", "P3"): (7.0, 9.0),
        (1.0, "A", "P1"): (20.0, 22.0), (1.0, "A", "P2"): (18.0, 18.0), (1.0, "A", "P3"): (25.0, 21.0),
        (1.0, "B", "P1"): (24.0, 26.0), (1.0, "B", "P2"): (20.0, 22.0), (1.0, "B", "P3"): (26.0, 30.0),
    }
    for (level, arm, p), (t1, t2) in times.items():
        for mode, t in (("m1", t1), ("m2", t2)):
            rows.append({"mismatch": level, "task": "insertion", "arm": arm, "participant": p, "mode": mode,
                         "training": False, "completion_time": t, "success": 1.0})
        rows.append({"mismatch": level, "task": "insertion", "arm": arm, "participant": p, "mode": "base",
                     "training": False, "completion_time": 1000.0, "success": 0.0})
        rows.append({"mismatch": level, "task": "insertion", "arm": arm, "participant": p, "mode": "m1",
                     "training": True, "completion_time": 1000.0, "success": 0.0})
    return pd.DataFrame(rows), times


def t_interval(x: np.ndarray) -> tuple[float, float, float]:
    m = float(np.mean(x))
    h = float(stats.t.ppf(0.975, len(x) - 1)) * float(np.std(x, ddof=1)) / math.sqrt(len(x))
    return m, m - h, m + h


def test_compare_tables_equal_hand_computed_means_intervals_and_differences():
    trials, times = synthetic_trials()
    table, diffs = compare_tables(trials, ("A", "B"), ["m1", "m2"])
    for level in (0.0, 1.0):
        per = {arm: np.array([np.mean(times[(level, arm, p)]) for p in ("P1", "P2", "P3")]) for arm in ("A", "B")}
        for arm in ("A", "B"):
            r = table[(table.mismatch == level) & (table.arm == arm) & (table.metric == "completion_time")].iloc[0]
            m, lo, hi = t_interval(per[arm])
            assert r["n"] == 3 and r["mean"] == pytest.approx(m) and r["low"] == pytest.approx(lo) and r["high"] == pytest.approx(hi)
        d = diffs[(diffs.mismatch == level) & (diffs.metric == "completion_time")].iloc[0]
        m, lo, hi = t_interval(per["B"] - per["A"])  # paired B - A over participants
        assert (d["a"], d["b"], d["n"]) == ("A", "B", 3)
        assert d["mean_difference"] == pytest.approx(m) and d["low"] == pytest.approx(lo) and d["high"] == pytest.approx(hi)
        sd = float(np.std(per["B"] - per["A"], ddof=1))
        assert d["dz"] == pytest.approx(m / sd)
    # level 0: B faster for everyone (differences -2, -2, -3: the interval excludes 0): B wins;
    # level 1: differences +4, +3, +5 (interval above 0): A wins on time
    read = {lv: diffs[(diffs.mismatch == lv) & (diffs.metric == "completion_time")]["reading"].iloc[0] for lv in (0.0, 1.0)}
    assert read == {0.0: "B better", 1.0: "A better"}
    # success is 1 everywhere in the recommender modes (base and training rows are excluded)
    s = table[table.metric == "success"]
    assert (s["mean"] == 1.0).all()
    ds = diffs[diffs.metric == "success"]
    assert (ds["mean_difference"] == 0.0).all() and ds["reading"].str.startswith("no detectable").all()


def test_compare_config_errors_name_the_field():
    with pytest.raises(ParameterError, match="levels"):
        CompareConfig(levels=())
    with pytest.raises(ParameterError, match="participants"):
        CompareConfig(participants=1)
    with pytest.raises(ParameterError, match="arms"):
        CompareConfig(arms=("oracle",))
    with pytest.raises(ParameterError, match="levels"):
        CompareConfig(levels=(0.0, -1.0))
    cfg = load_compare_config("studies/compare_quick", levels=(0.0, 2.0), participants=4)
    assert cfg.levels == (0.0, 2.0) and cfg.participants == 4 and cfg.protocol.participants == 4


@pytest.mark.slow
def test_quick_compare_sweep_writes_tables_report_and_figures(tmp_path, teleonudge_cmd):
    out = tmp_path / "cmp"
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    proc = subprocess.run([*teleonudge_cmd, "compare", "--quick", "--out", str(out), "--no-progress"], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = pd.read_csv(out / "compare.csv")
    diffs = pd.read_csv(out / "compare_differences.csv")
    assert set(table["mismatch"]) == {0.0, 1.0} and set(table["task"]) == {"gearbox", "insertion"}
    assert set(table["arm"]) == {"bandit", "stackelberg_discrete"}
    ct = table[table.metric == "completion_time"]
    assert (ct["n"] == 3).all() and np.isfinite(ct["low"]).all() and (ct["low"] <= ct["mean"]).all()
    assert len(diffs[diffs.metric == "completion_time"]) == 4  # 2 levels x 2 tasks, paired
    report = (out / "compare.md").read_text()
    assert "## Gearbox" in report and "## Insertion" in report and "Where each recommender won" in report
    import matplotlib.image as mpimg

    pngs = sorted((out / "figures").glob("*.png"))
    assert pngs
    for p in pngs:
        img = mpimg.imread(p)
        assert img.shape[0] > 100 and float(img[..., :3].std()) > 0.02, p.name
