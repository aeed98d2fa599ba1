"""Analysis and report: effect sizes with intervals, honest readings, non-trivial figures,
NASA-TLX used when present, `teleonudge study analyze LOGDIR` on any logs in the formats."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from teleonudge.plant.logs import ARM_SCHEMA, RecommenderLogWriter, SensorLogWriter
from teleonudge.studies.analysis import analyze, arm_comparison, effects_vs, verdict


def cells(rng, n=6):
    rows = []
    for i in range(n):
        p = f"P{i}"
        manual = 100 + 10 * rng.standard_normal()
        for mode, t in (("manual", manual), ("base", manual + 0.5 * rng.standard_normal()), ("full", manual - 40 + rng.standard_normal())):
            for arm, shift in (("bandit", 0.0), ("stackelberg_discrete", 5.0 if mode == "full" else 0.0)):
                rows.append({"arm": arm, "participant": p, "task": "insertion", "mode": mode,
                             "completion_time": t + shift, "success": 1.0, "workload": 0.5})
    return pd.DataFrame(rows)


def test_effects_and_readings_follow_the_intervals():
    c = cells(np.random.default_rng(0))
    e = effects_vs(c, "manual", ["completion_time", "workload"], ["manual", "base", "full"])
    full = e[(e["mode"] == "full") & (e["metric"] == "completion_time") & (e["arm"] == "bandit")].iloc[0]
    base = e[(e["mode"] == "base") & (e["metric"] == "completion_time") & (e["arm"] == "bandit")].iloc[0]
    assert full["verdict"] == "better" and full["high"] < 0 and full["n"] == 6
    d = c[(c["arm"] == "bandit") & (c["mode"] == "full")].set_index("participant")["completion_time"] - \
        c[(c["arm"] == "bandit") & (c["mode"] == "manual")].set_index("participant")["completion_time"]
    assert full["mean_difference"] == pytest.approx(d.mean()) and full["dz"] == pytest.approx(d.mean() / d.std(ddof=1))
    assert base["low"] < 0 < base["high"] and base["verdict"].startswith("no detectable difference")
    a = arm_comparison(c, "bandit", "stackelberg_discrete", ["completion_time"], ["full"])
    assert a.iloc[0]["reading"] == "bandit better" and a.iloc[0]["mean_difference"] == pytest.approx(5.0)
    assert verdict("success", 0.1, 0.3, 5) == "better" and verdict("completion_time", 0.1, 0.3, 5) == "worse"
    assert verdict("force_p95", -1, 1, 1).startswith("too few") and verdict("force_p95", np.nan, np.nan, 0) == "not measured"


def write_trial(d, participant, mode, index, speed, force, duration, success=True):
    d.mkdir(parents=True, exist_ok=True)
    with SensorLogWriter(d / "arm.csv", ARM_SCHEMA) as w:
        for k in range(int(duration / 0.01) + 1):
            t = k * 0.01
            f = force * (0.5 + 0.5 * np.sin(7 * t)) if t > duration / 2 else 0.0
            w.write(t, global_state=5, local_state=5, q=np.zeros(7), dq=np.zeros(7), tau=np.zeros(7), tau_ext=np.zeros(7),
                    ee_position=[speed * t, 0, 0.2], ee_orientation=[1, 0, 0, 0], ee_twist=[speed * (1 + 0.3 * np.sin(5 * t)), 0, 0, 0, 0, 0],
                    ee_wrench=[0, 0, f, 0, 0, 0.02 * f], ref_position=[0, 0, 0], ref_orientation=[1, 0, 0, 0], gripper_width=0.0,
                    grasped=1)
    with RecommenderLogWriter(d / "recommender.jsonl") as r:
        r.trial(0.0, "start", trial_id=d.name, participant=participant, task="insertion", mode=mode, index=index,
                time_limit=180.0, recommender="none", training=False)
        if success:
            r.success(duration, True)
        r.trial(duration, "end")


def test_analyze_any_logdir_with_tlx_report_and_figures(tmp_path):
    rng = np.random.default_rng(1)
    logdir = tmp_path / "lab"
    tlx = ["trial;mode;mental;physical;temporal;performance;effort;frustration;operator"]
    for i in range(5):
        p = f"U{i}"
        for k, (mode, force, dur) in enumerate((("manual", 30.0, 6.0), ("full", 12.0, 4.0))):
            force += 2 * rng.standard_normal()
            write_trial(logdir / p / f"{p}-{k}", p, mode, k + 1, 0.05, force, dur + 0.2 * rng.standard_normal())
            load = 70 if mode == "manual" else 35
            tlx.append(f"{k + 1};{mode};{load + i};20;30;40;{load};{load - 5};{p}")
    (logdir / "tlx.csv").write_text("\n".join(tlx) + "\n")
    res = analyze(logdir, tmp_path / "out")
    assert res["trials"] == 10 and res["workload"] == "tlx_total"
    report = (tmp_path / "out" / "report.md").read_text()
    assert "NASA-TLX" in report and "model workload proxy" not in report.split("## Figures")[0].split("How to read")[0]
    assert "95% CI" in report and "Where nudging did not help" in report
    eff = pd.read_csv(tmp_path / "out" / "effects.csv")
    row = eff[(eff["mode"] == "full") & (eff["metric"] == "workload")].iloc[0]
    assert row["verdict"] == "better" and row["mean_difference"] == pytest.approx(((35 + 20 + 30 + 40 + 35 + 30) - (70 + 20 + 30 + 40 + 70 + 65)) / 6)
    force = eff[(eff["mode"] == "full") & (eff["metric"] == "force_p95")].iloc[0]
    assert force["verdict"] == "better"
    import matplotlib.image as mpimg

    pngs = [p for p in res["figures"]]
    assert len(pngs) >= 8
    for p in pngs:
        img = mpimg.imread(p)
        assert img.shape[0] > 100 and img.shape[1] > 100 and float(img[..., :3].std()) > 0.02  # not blank
    assert any("subscales" in p for p in pngs)  # TLX subscale figures exist only with TLX


def test_cli_analyze_and_schedule(tmp_path, teleonudge_cmd):
    import subprocess

    write_trial(tmp_path / "logs" / "A" / "A-1", "A", "base", 1, 0.05, 10.0, 3.0)
    out = subprocess.run([*teleonudge_cmd, "study", "analyze", str(tmp_path / "logs")], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "logs" / "analysis" / "report.md").is_file() and "analysed 1 trials" in out.stdout
    out = subprocess.run([*teleonudge_cmd, "study", "schedule", "--seed", "4", "--participants", "2", "--csv",
                          str(tmp_path / "s.csv")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "Participant P02" in out.stdout and (tmp_path / "s.csv").is_file()
    bad = subprocess.run([*teleonudge_cmd, "study", "analyze", str(tmp_path / "nothing")], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "not found" in bad.stderr
