"""Metrics from logs alone (thesis 5.5): hand-built logs with known trajectories, every metric
against its hand-computed value."""

from __future__ import annotations

import math

import numpy as np
import pytest

from teleonudge.models.config import ConfigError
from teleonudge.plant.logs import ARM_SCHEMA, RecommenderLogWriter, SensorLogWriter
from teleonudge.studies.metrics import (
    MetricsConfig,
    aggregate,
    attach_tlx,
    metrics_table,
    paired_difference,
    pearson,
    read_tlx,
    trial_metrics,
    within_participant_z,
)
from teleonudge.studies.participants import WorkloadConfig

DT = 0.005  # 200 Hz


def arm_row(t, x, v, f, m, state=5):
    return dict(global_state=state, local_state=state, q=np.zeros(7), dq=np.zeros(7), tau=np.zeros(7), tau_ext=np.zeros(7),
                ee_position=x, ee_orientation=[1, 0, 0, 0], ee_twist=[*v, 0, 0, 0], ee_wrench=[*f, *m],
                ref_position=x, ref_orientation=[1, 0, 0, 0], gripper_width=0.01, grasped=1)


def build_trial(d, engaged_at=None, planner=None, places=(), extra_records=(), end_success=None):
    """2 s at 200 Hz: 0.1 m/s along x until t = 1 s, then at rest in contact; the contact force
    ramps 2 -> 6 N over [1, 1.5] s (6 N after), the torque 0.1 -> 0.3 N m; success at 1.5 s,
    end mark at 2 s."""
    d.mkdir(parents=True, exist_ok=True)
    ts = np.round(np.arange(0, 401) * DT, 10)
    with SensorLogWriter(d / "arm.csv", ARM_SCHEMA) as w:
        for t in ts:
            moving = t < 1.0 - 1e-9
            x = [0.1 * min(t, 1.0), 0.0, 0.2]
            v = [0.1, 0.0, 0.0] if moving else [0.0, 0.0, 0.0]
            s = min(max((t - 1.0) / 0.5, 0.0), 1.0)
            f = [0.0, 0.0, 0.0] if moving else [0.0, 0.0, 2.0 + 4.0 * s]
            m = [0.0, 0.0, 0.0] if moving else [0.0, 0.0, 0.1 + 0.2 * s]
            state = 5 if engaged_at is None or t >= engaged_at - 1e-9 else 4
            w.write(t, **arm_row(t, x, v, f, m, state))
    start = dict(trial_id=d.name, participant="P01", task="gearbox" if planner else "insertion", mode="base",
                 recommender="none", index=3, time_limit=180.0, training=False)
    if planner:
        start["planner"] = planner
    recs = [("trial", 0.0, {"event": "start", **start})]
    if engaged_at is not None:
        recs.append(("transition", engaged_at, {"machine": "supervisor", "from": "awaiting_engagement", "to": "engaged",
                                                "reason": "engage"}))
    recs += [("note", 0.4, {"text": "task_event", "event": "inadmissible_attempt", "part": "gear_small"}),
             ("note", 0.6, {"text": "task_event", "event": "inadmissible_attempt", "part": "gear_small"})]
    recs += [("note", 0.7 + 0.1 * k, {"text": "task_event", "event": "place", "part": p}) for k, p in enumerate(places)]
    recs += list(extra_records)
    recs.append(("success", 1.5, {"success": True}))
    recs.append(("trial", 2.0, {"event": "end", **({} if end_success is None else {"success": end_success})}))
    with RecommenderLogWriter(d / "recommender.jsonl") as r:
        for kind, t, fields in sorted(recs, key=lambda rec: rec[1]):
            r.record(kind, t, **fields)
    return d


def test_every_metric_equals_its_hand_computed_value(tmp_path):
    row = trial_metrics(build_trial(tmp_path / "t1"))
    assert row["success"] is True and row["timeout"] is False
    assert row["completion_time"] == pytest.approx(1.5, abs=1e-12)
    # window [0, 1.5]: 301 samples; approach t < 1 (200 samples), contact t in [1, 1.5] (101)
    assert row["samples"] == 301
    assert row["contact_fraction"] == pytest.approx(101 / 301)
    assert row["contact_time"] == pytest.approx(101 * DT)
    assert row["path_length"] == pytest.approx(0.1, abs=1e-12)
    assert row["approach_speed_median"] == pytest.approx(0.1) and row["approach_speed_max"] == pytest.approx(0.1)
    assert row["contact_speed_median"] == 0.0 and row["contact_speed_max"] == 0.0
    # the velocity step 0.1 -> 0 between t = 0.995 and t = 1.0: central differences give
    # 0.1 / (2 dt) = 10 m/s^2 at both samples, 0 elsewhere
    assert row["approach_acc_max"] == pytest.approx(10.0) and row["approach_acc_median"] == 0.0
    assert row["contact_acc_max"] == pytest.approx(10.0) and row["contact_acc_p95"] == 0.0
    # the contact force 2 + 4 k / 100 for k = 0..100: linear percentile at index 0.95 * 100 = 95
    assert row["force_median"] == pytest.approx(4.0)
    assert row["force_p95"] == pytest.approx(2.0 + 4.0 * 0.95)
    assert row["force_max"] == pytest.approx(6.0)
    assert row["torque_p95"] == pytest.approx(0.1 + 0.2 * 0.95)
    assert row["torque_max"] == pytest.approx(0.3)
    assert row["inadmissible_attempts"] == 2
    assert math.isnan(row["detour"])  # insertion: no sequence
    assert math.isnan(row["workload_proxy"])  # no simulated-participant records: a real log


def test_engagement_starts_the_clock(tmp_path):
    row = trial_metrics(build_trial(tmp_path / "t2", engaged_at=0.2))
    assert row["completion_time"] == pytest.approx(1.3, abs=1e-12)
    # samples before engagement are excluded: x from 0.02 to 0.1
    assert row["path_length"] == pytest.approx(0.08, abs=1e-12)
    assert row["samples"] == 301 - 40


def test_detour_against_the_planner(tmp_path):
    # x0 = 0; A: pick (1,0,0) place (1,1,0); B: pick (0,1,0) place (0,2,0); no precedence.
    # A then B costs 1 + 1 + 1 + 1 = 4 (optimal); B then A costs 1 + 1 + sqrt(5) + 1.
    planner = {"parts": ["A", "B"], "pick": {"A": [1, 0, 0], "B": [0, 1, 0]},
               "place": {"A": [1, 1, 0], "B": [0, 2, 0]}, "predecessors": {}, "x0": [0, 0, 0]}
    row = trial_metrics(build_trial(tmp_path / "g1", planner=planner, places=("B", "A")))
    assert row["detour"] == pytest.approx(math.sqrt(5) - 1.0)
    assert row["parts_placed"] == 2
    row = trial_metrics(build_trial(tmp_path / "g2", planner=planner, places=("A", "B")))
    assert row["detour"] == pytest.approx(0.0, abs=1e-12)
    row = trial_metrics(build_trial(tmp_path / "g3", planner=planner, places=("A",)))
    assert math.isnan(row["detour"])  # incomplete


def test_timeout_is_a_failure_and_caps_the_time(tmp_path):
    d = build_trial(tmp_path / "t3")
    # rewrite the log without the success record and with a 1 s limit
    lines = [ln for ln in (d / "recommender.jsonl").read_text().splitlines() if '"kind":"success"' not in ln]
    lines = [ln.replace('"time_limit":180.0', '"time_limit":1.0') for ln in lines]
    (d / "recommender.jsonl").write_text("\n".join(lines) + "\n")
    row = trial_metrics(d)
    assert row["success"] is False and row["timeout"] is True
    assert row["completion_time"] == pytest.approx(1.0)


def test_workload_proxy_matches_its_formula(tmp_path):
    cfg = WorkloadConfig()
    extra = [("operator_input", 0.1 * k, {"human_force": [3.0, 4.0, 0.0], "max_force": 10.0, "belief_std": 0.005})
             for k in range(1, 10)]
    extra += [("cue", 0.5, {"cues": ["distance"]}), ("cue", 0.9, {"cues": []})]
    row = trial_metrics(build_trial(tmp_path / "w", extra_records=extra))
    effort, unc = 0.5, 0.5
    cues = min(1.0, 0.4 / 1.5 / cfg.cue_cost_rate_ref)  # distance costs 0.4 (cues.toml), over 1.5 s
    expected = cfg.w_effort * effort + cfg.w_cues * cues + cfg.w_uncertainty * unc + cfg.w_time * 1.5 / 180.0
    assert row["workload_proxy"] == pytest.approx(expected)
    assert row["cues_issued"] == 1


def test_tlx_reader_join_and_errors(tmp_path):
    metrics = metrics_table_of(tmp_path)
    p = tmp_path / "tlx.csv"
    p.write_text("trial;mode;mental;physical;temporal;performance;effort;frustration;operator\n"
                 "3;base;60;20;30;40;50;10;P01\n")
    tlx = read_tlx(p)
    assert tlx["tlx_total"].iloc[0] == pytest.approx((60 + 20 + 30 + 40 + 50 + 10) / 6)
    joined = attach_tlx(metrics, tlx)
    assert joined["tlx_total"].iloc[0] == pytest.approx(35.0)
    p.write_text("trial,mode,mental,physical,temporal,performance,effort,frustration,operator\n3,base,160,0,0,0,0,0,P01\n")
    with pytest.raises(ConfigError, match="mental_demand = 160.0 is outside"):
        read_tlx(p)
    p.write_text("trial,mode,mental,physical,temporal,performance,effort,operator\n3,base,1,0,0,0,0,P01\n")
    with pytest.raises(ConfigError, match="frustration"):
        read_tlx(p)
    p.write_text("trial,mode,mental,physical,temporal,performance,effort,frustration,operator\n3,full,1,0,0,0,0,0,P01\n")
    with pytest.raises(ConfigError, match="differs from the logged mode"):
        attach_tlx(metrics, read_tlx(p))


def metrics_table_of(tmp_path):
    build_trial(tmp_path / "logs" / "P01" / "t1")
    return metrics_table(tmp_path / "logs")


def test_missing_trial_mark_is_a_clear_error(tmp_path):
    d = build_trial(tmp_path / "t4")
    lines = [ln for ln in (d / "recommender.jsonl").read_text().splitlines() if '"event":"start"' not in ln]
    (d / "recommender.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.raises(ConfigError, match="no trial start mark"):
        trial_metrics(d)


def test_statistics_against_references():
    from scipy import stats

    rng = np.random.default_rng(0)
    x = rng.normal(size=30)
    y = 0.6 * x + rng.normal(size=30)
    res = pearson(x, y)
    ref = stats.pearsonr(x, y)
    ci = ref.confidence_interval(0.95)  # scipy's Fisher-z interval: an independent implementation
    assert res.r == pytest.approx(ref.statistic, abs=1e-12) and res.p == pytest.approx(ref.pvalue, rel=1e-9)
    assert (res.low, res.high) == pytest.approx((ci.low, ci.high), abs=1e-12)
    a, b = rng.normal(size=12), rng.normal(size=12) + 1.0
    d = paired_difference(a, b)
    t = stats.ttest_rel(b, a)
    tci = t.confidence_interval(0.95)
    assert d.mean == pytest.approx(np.mean(b - a)) and (d.low, d.high) == pytest.approx((tci.low, tci.high), abs=1e-12)
    assert d.dz == pytest.approx(np.mean(b - a) / np.std(b - a, ddof=1))


def test_aggregation_and_within_participant_z():
    import pandas as pd

    df = pd.DataFrame({
        "participant": ["P1"] * 4 + ["P2"] * 4, "task": ["gearbox"] * 8, "mode": ["manual", "manual", "full", "full"] * 2,
        "training": [False] * 8, "completion_time": [10, 20, 4, 6, 100, 100, 50, 70], "success": [1, 0, 1, 1, 0, 0, 1, 1],
    })
    agg = aggregate(df, ["completion_time", "success"])
    got = agg.set_index(["participant", "mode"])
    assert got.loc[("P1", "manual"), "completion_time"] == 15 and got.loc[("P2", "full"), "completion_time"] == 60
    assert got.loc[("P1", "manual"), "success"] == 0.5 and got.loc[("P1", "manual"), "n_trials"] == 2
    z = within_participant_z(agg, "completion_time")
    # each participant: two cells, mean m, sd (ddof 1) = |a - b| / sqrt(2): z = +-1/sqrt(2)
    assert np.allclose(np.abs(z), 1 / math.sqrt(2))


def test_config_validation():
    from teleonudge.models.config import ParameterError

    with pytest.raises(ParameterError, match="velocity_source"):
        MetricsConfig(velocity_source="guess")
    with pytest.raises(ParameterError, match="contact_force_threshold"):
        MetricsConfig(contact_force_threshold=0.0)
    assert MetricsConfig.load().percentile == 95.0
