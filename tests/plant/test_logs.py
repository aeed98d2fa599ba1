"""Sensor and recommender logs (thesis 5.4).

Parsed back with the peers the thesis names (pandas ``read_csv(sep=";")``, ``json``); crash
safety shown by SIGKILLing a subprocess that writes at a known rate and parsing what is left.
"""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pandas as pd
import pytest

from teleonudge.models.config import ConfigError, ParameterError, build
from teleonudge.models.vocabulary import AssistParams, Cue, Nudge, TaskSnapshot
from teleonudge.plant.logs import (
    ARM_SCHEMA,
    HAPTIC_SCHEMA,
    HEAD_SCHEMA,
    RECORD_KINDS,
    SCHEMAS,
    LogConfig,
    LogError,
    RecommenderLogWriter,
    SensorLogWriter,
    TrialLogs,
    describe_schema,
    read_recommender_log,
    read_sensor_log,
    read_trial_logs,
    recommender_frame,
)
from teleonudge.plant.state_machines import DEVICES, Command, GlobalState, LocalState, Supervisor

CONFIG = LogConfig.from_config()
RATE = CONFIG.sensor_rate_hz  # 200 Hz


def test_config_and_bad_values():
    assert RATE == 200.0 and CONFIG.flush_interval <= 1.0
    with pytest.raises(ParameterError, match="flush_interval"):
        build(LogConfig, {"flush_interval": 2.0}, "logs")  # could lose more than a second
    with pytest.raises(ParameterError, match="float_digits"):
        build(LogConfig, {"float_digits": 3}, "logs")
    with pytest.raises(ConfigError, match="allowed keys"):
        build(LogConfig, {"flush": 0.5}, "logs")


def test_schemas_are_documented_with_units():
    assert ARM_SCHEMA.width == 2 + 4 * 7 + 3 + 4 + 6 + 6 + 3 + 4 + 2  # 58 values after t
    for schema in SCHEMAS.values():
        cols = schema.columns
        assert cols[0] == "t" and len(set(cols)) == len(cols)
        assert {"global_state", "local_state"} <= schema.integer_columns
        assert all(unit for _, unit in describe_schema(schema))
    assert HEAD_SCHEMA.group("q").columns == ("q_pan", "q_tilt")
    assert HAPTIC_SCHEMA.group("assist").columns[1] == "workspace_scale"


def _rows(schema, n, rng, nan_every=7):
    rows = rng.normal(size=(n, schema.width)) * 10.0 ** rng.integers(-6, 4, size=(n, schema.width))
    for j, c in enumerate(schema.columns[1:]):
        if c in schema.integer_columns:
            rows[:, j] = rng.integers(0, 10, n)
    floats = [j for j, c in enumerate(schema.columns[1:]) if c not in schema.integer_columns]
    rows[::nan_every, floats[0]] = np.nan  # a sensor dropout
    rows[1::nan_every, floats[1]] = np.inf
    rows[2::nan_every, floats[2]] = -np.inf
    return rows


@pytest.mark.parametrize("digits", [12, 17])
def test_sensor_logs_parse_with_plain_pandas_nan_included(tmp_path, digits):
    cfg = build(LogConfig, {"float_digits": digits}, "t")
    rng = np.random.default_rng(7)
    for schema in SCHEMAS.values():
        rows = _rows(schema, 300, rng)
        path = tmp_path / f"{schema.device}_{digits}.csv"
        with SensorLogWriter(path, schema, cfg) as w:
            for k, row in enumerate(rows):
                w.write_values(k / RATE, row)
        df = pd.read_csv(path, sep=";")  # the peer, as is (pandas 3 parses floats exactly)
        assert tuple(df.columns) == schema.columns and len(df) == 300
        np.testing.assert_array_equal(df["t"].to_numpy(), np.arange(300) / RATE)  # exact time
        got = df.to_numpy()[:, 1:]
        np.testing.assert_array_equal(np.isnan(got), np.isnan(rows))  # NaN written as 'nan'
        np.testing.assert_array_equal(np.isposinf(got), np.isposinf(rows))
        np.testing.assert_array_equal(np.isneginf(got), np.isneginf(rows))
        ok = np.isfinite(rows)
        if digits == 17:
            np.testing.assert_array_equal(got[ok], rows[ok])  # bit-exact
        else:
            # 12 significant digits: relative rounding at most half a unit in the 12th digit
            np.testing.assert_allclose(got[ok], rows[ok], rtol=5e-12, atol=0)
        ours = read_sensor_log(path, schema)
        for c in schema.integer_columns:
            assert ours[c].dtype == np.int64
        assert not ours.attrs["torn_tail"]


def test_grouped_write_and_its_errors(tmp_path):
    path = tmp_path / "head.csv"
    groups = dict(
        global_state=GlobalState.engaged,
        local_state=LocalState.engaged,
        q=[0.1, -0.2],
        dq=np.zeros(2),
        q_ref=(0.1, -0.2),
        q_goal=(0.2, -0.3),
        tau=(0.5, -0.25),
        stiffness=(40.0, 30.0),
        hmd=(float("nan"), float("nan")),  # tracking lost
        reference_held=True,
    )
    with SensorLogWriter(path, HEAD_SCHEMA) as w:
        w.write(0.0, **groups)
        with pytest.raises(LogError, match="stiffness"):
            w.write(0.005, **{k: v for k, v in groups.items() if k != "stiffness"})
        with pytest.raises(LogError, match="'q' needs 2"):
            w.write(0.005, **{**groups, "q": [1.0, 2.0, 3.0]})
        with pytest.raises(LogError, match="unknown group"):
            w.write(0.005, **groups, camera=1.0)
        with pytest.raises(LogError, match="reference_held"):
            w.write(0.005, **{**groups, "reference_held": 0.5})
        with pytest.raises(LogError, match="earlier"):
            w.write(-1.0, **groups)
        with pytest.raises(LogError, match="finite"):
            w.write(float("nan"), **groups)
        with pytest.raises(LogError, match="values after t"):
            w.write_values(0.01, [1.0, 2.0])
    df = read_sensor_log(path, HEAD_SCHEMA)
    assert len(df) == 1
    assert df["global_state"][0] == 5 and df["reference_held"][0] == 1
    assert np.isnan(df["hmd_yaw"][0]) and df["qgoal_tilt"][0] == -0.3
    with pytest.raises(LogError, match="exists"):
        SensorLogWriter(path, HEAD_SCHEMA)  # a participant's log is never clobbered silently
    SensorLogWriter(path, HEAD_SCHEMA, overwrite=True).close()
    with pytest.raises(LogError, match="missing columns"):
        read_sensor_log(path, ARM_SCHEMA)


def _supervisor_records():
    sup = Supervisor()
    local = {d: LocalState.idle for d in DEVICES}
    con = {d: True for d in DEVICES}
    sup.update(local, con, Command.start, 0.0)
    sup.update(local, con, Command.engage, 0.01)  # refused: recorded with its reason
    sup.update(local, con, Command.stop, 0.02)
    return sup.pop_records()


def _write_trial(directory, config=CONFIG, n=400, overwrite=False):
    """A deterministic trial's worth of every log and every record kind."""
    rng = np.random.default_rng(11)
    with TrialLogs(directory, config, overwrite=overwrite) as logs:
        for r in _supervisor_records():  # t = 0.00 .. 0.02
            logs.recommender.transition(r)
        logs.recommender.trial(0.02, "start", task="insertion", mode="full", trial=3, operator="P07")
        for k in range(n):
            t = k / RATE
            for schema, w in ((ARM_SCHEMA, logs.arm), (HEAD_SCHEMA, logs.head), (HAPTIC_SCHEMA, logs.haptic)):
                row = rng.normal(size=schema.width)
                for j, c in enumerate(schema.columns[1:]):
                    if c in schema.integer_columns:
                        row[j] = k % 3
                if k % 50 == 0:
                    row[5] = np.nan
                w.write_values(t, row)
            if k % 40 == 0 and k > 0:
                rec = logs.recommender
                snap = TaskSnapshot(t=t, task="insertion", phase="approach", ee_position=rng.normal(size=3),
                                    intent={"peg_a": 0.7, "peg_b": 0.3}, intent_entropy=0.61)
                rec.input(t, snap)
                rec.detection(t, {"peg_a": [0.1, 0.2, 0.0, 1, 0, 0, 0]}, {"peg_a": t - 0.03})
                rec.target(t, "peg_a", intent={"peg_a": 0.7, "peg_b": 0.3}, entropy=0.61)
                rec.sequence(t, ["peg_a", "peg_b"], cost=0.42)
                nudge = Nudge(assist=AssistParams(guidance_scale=1.2), cues={Cue.distance, Cue.target_highlight},
                              start_time=t, duration=2.0, source="bandit",
                              diagnostics={"theta": np.array([0.1, np.nan]), "reward": float("inf")})
                rec.decision(t, nudge)
                rec.cues(t, nudge.cues, modality="visual")
                params, clamped = AssistParams.clamped({"guidance_scale": 5.0, "workspace_scale": 1.5})
                rec.parameters(t, params, clamped, source="bandit")
                rec.fallback(t, "recommender raised", error="ValueError")
                rec.operator_input(t, clutch=False, grip=0.3)
        logs.recommender.success(n / RATE, True, duration=n / RATE)
        logs.recommender.trial(n / RATE, "end")
        logs.recommender.note(n / RATE, "done")


def test_recommender_log_parses_with_json_and_refuses_bad_records(tmp_path):
    path = tmp_path / "rec.jsonl"
    with RecommenderLogWriter(path) as rec:
        for r in _supervisor_records():
            rec.transition(r)
        rec.record("decision", 0.5, nudge=Nudge.none(0.5), extra={"nan": float("nan")})
        with pytest.raises(LogError, match="not one of"):
            rec.record("telemetry", 0.6)
        with pytest.raises(LogError, match="reserved"):
            rec.record("note", 0.6, kind="x")
        with pytest.raises(LogError, match="start"):
            rec.trial(0.6, "middle")
        with pytest.raises(LogError, match="earlier"):
            rec.note(0.1, "time never runs backwards in a log")
        with pytest.raises(LogError, match="cannot write"):
            rec.note(0.7, "x", handle=object())
    lines = path.read_text().splitlines()
    parsed = [json.loads(line) for line in lines]  # the peer, as is
    assert [p["kind"] for p in parsed] == ["transition"] * 3 + ["decision"]
    assert parsed[0]["from"] == "offline" and parsed[0]["to"] == "idle" and parsed[0]["reason"]
    assert parsed[1]["accepted"] is False and "refused" in parsed[1]["reason"]
    assert parsed[2]["to"] == "stop" and parsed[2]["command"] == "stop"
    assert parsed[3]["extra"]["nan"] is None  # JSON has no NaN: null
    assert lines[0] == json.dumps(parsed[0], sort_keys=True, separators=(",", ":"))


def test_whole_trial_reads_back(tmp_path):
    directory = tmp_path / "trial"
    _write_trial(directory)
    logs = read_trial_logs(directory)
    assert set(logs) == {"arm", "head", "haptic", "recommender"}
    assert len(logs["arm"]) == 400 and logs["arm"]["t"].iloc[-1] == 399 / RATE
    assert {r["kind"] for r in logs["recommender"]} == set(RECORD_KINDS)
    for r in logs["recommender"]:
        json.dumps(r, allow_nan=False)  # strict JSON throughout
    dec = recommender_frame(logs["recommender"], "decision")
    assert dec["nudge.assist.guidance_scale"].iloc[0] == 1.2
    assert dec["nudge.cues"].iloc[0] == ["distance", "target_highlight"]
    assert dec["nudge.diagnostics.theta"].iloc[0] == [0.1, None]
    par = recommender_frame(logs["recommender"], "parameters")
    assert par["params.guidance_scale"].iloc[0] == 2.0 and par["clamped"].iloc[0] == ["guidance_scale"]
    assert recommender_frame(logs["recommender"], "input")["snapshot.intent.peg_a"].iloc[0] == 0.7
    marks = recommender_frame(logs["recommender"], "trial")
    assert list(marks["event"]) == ["start", "end"] and marks["task"].iloc[0] == "insertion"


def test_same_input_gives_identical_bytes_whatever_the_flush_timing(tmp_path):
    _write_trial(tmp_path / "a")
    _write_trial(tmp_path / "b")
    _write_trial(tmp_path / "c", build(LogConfig, {"flush_interval": 0.01, "fsync_interval": 0.1}, "t"))
    for name in TrialLogs.FILES.values():
        a = (tmp_path / "a" / name).read_bytes()
        assert a == (tmp_path / "b" / name).read_bytes() == (tmp_path / "c" / name).read_bytes(), name
        assert len(a) > 1000


def test_flush_by_log_time_and_by_wall_clock(tmp_path):
    path = tmp_path / "head.csv"
    row = np.zeros(HEAD_SCHEMA.width)
    w = SensorLogWriter(path, HEAD_SCHEMA)  # flush_interval 0.5 s of log time
    header = path.read_bytes()
    assert header.endswith(b"\n") and header.count(b"\n") == 1  # header on disk at once
    for k in range(100):  # 0 .. 0.495 s: still buffered
        w.write_values(k / RATE, row)
    assert path.read_bytes() == header
    w.write_values(100 / RATE, row)  # spans 0.5 s: handed to the OS
    assert path.read_bytes().count(b"\n") == 102
    w.close()
    # wall clock injected (live runtime): flushes although the log time stands still
    now = [0.0]
    cfg = build(LogConfig, {"fsync_interval": 2.0}, "t")
    w = SensorLogWriter(tmp_path / "live.csv", HEAD_SCHEMA, cfg, clock=lambda: now[0])
    w.write_values(0.0, row)
    now[0] = 0.6
    w.write_values(0.0, row)
    assert (tmp_path / "live.csv").read_bytes().count(b"\n") == 3
    assert w._out.fsyncs == 0  # fsync is rate-limited separately ...
    now[0] = 2.1
    w.write_values(0.0, row)
    assert w._out.fsyncs == 1  # ... by its own interval
    w.close()


def test_fsync_on_close_is_the_default_and_can_be_turned_off(tmp_path, monkeypatch):
    """Closing fsyncs every file (a closed log survives an OS crash) unless the config says not
    to — the studies' simulated trials, whose logs can be made again — and the flag is a bool."""
    calls = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.append(fd), real(fd)))
    row = np.zeros(HEAD_SCHEMA.width)
    with TrialLogs(tmp_path / "kept") as logs:
        logs.head.write_values(0.0, row)
    assert len(calls) == 4  # arm, head, haptic, recommender
    calls.clear()
    quiet = build(LogConfig, {"fsync_on_close": False}, "t")
    with TrialLogs(tmp_path / "quiet", quiet) as logs:
        logs.head.write_values(0.0, row)
        logs.recommender.note(0.0, "x")
    assert calls == []
    assert (tmp_path / "quiet" / "head.csv").read_bytes().count(b"\n") == 2  # flushed all the same
    with pytest.raises(ParameterError, match="fsync_on_close"):
        LogConfig(fsync_on_close="no")


def test_torn_last_line_is_dropped_by_the_readers(tmp_path):
    sensor = tmp_path / "arm.csv"
    with SensorLogWriter(sensor, ARM_SCHEMA) as w:
        for k in range(3):
            row = np.full(ARM_SCHEMA.width, 1.25)
            row[[0, 1, -1]] = 1  # state codes, grasped flag
            w.write_values(k / RATE, row)
    data = sensor.read_bytes()
    sensor.write_bytes(data[:-40])  # a write cut by SIGKILL mid-line
    plain = pd.read_csv(sensor, sep=";")
    assert len(plain) == 3 and plain.iloc[-1].isna().any()  # pandas pads a torn line with NaN
    ours = read_sensor_log(sensor, ARM_SCHEMA)
    assert len(ours) == 2 and ours.attrs["torn_tail"] and not ours.isna().any().any()
    rec = tmp_path / "rec.jsonl"
    rec.write_text('{"kind":"note","t":0.0,"text":"a"}\n{"kind":"note","t":0.1,"te')
    assert [r["text"] for r in read_recommender_log(rec)] == ["a"]
    rec.write_text('{"kind":"note","t":0.0}\n{broken\n{"kind":"note","t":0.1}\n')
    with pytest.raises(LogError, match="line 2"):
        read_recommender_log(rec)  # a malformed *complete* line is corruption, not a crash


# --------------------------------------------------------------------------------------------
# SIGKILL mid-run
# --------------------------------------------------------------------------------------------

_WRITER = textwrap.dedent(
    r"""
    import os, sys, time
    from teleonudge.plant.logs import TrialLogs, SCHEMAS
    out, paced = sys.argv[1], sys.argv[2] == "paced"
    widths = {name: SCHEMAS[name].width for name in ("arm", "head", "haptic")}
    logs = TrialLogs(out)
    os.write(1, b"ready\n")
    start = time.monotonic()
    k = 0
    while True:
        t = k / 200.0
        if paced:  # a 200 Hz data thread on the wall clock
            lag = start + t - time.monotonic()
            if lag > 0:
                time.sleep(lag)
        for name, w in ((n, getattr(logs, n)) for n in ("arm", "head", "haptic")):
            # exactly representable values: what is on disk can be checked digit for digit
            row = [float(k % 7)] * widths[name]
            row[2] = k * 0.25
            w.write_values(t, row)
        logs.recommender.record("input", t, k=k, x=[k * 0.5, -k])
        os.write(1, b"%d\n" % k)
        k += 1
    """
)


def _kill_after(tmp_path, paced, rows_before_kill):
    tmp_path.mkdir(parents=True, exist_ok=True)
    out = tmp_path / ("paced" if paced else "burst")
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(out), "paced" if paced else "burst"],
        stdout=subprocess.PIPE,
        cwd=tmp_path,
    )
    try:
        assert proc.stdout.readline() == b"ready\n"
        last = -1
        while last < rows_before_kill:
            line = proc.stdout.readline()
            assert line, "writer died early"
            last = int(line)
        os.kill(proc.pid, signal.SIGKILL)  # no handler, no atexit, no flush
        rest = proc.stdout.read()
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    reported = max([last, *map(int, rest.split())])  # rows the writer handed to the logs
    return out, reported


def _check_survivors(out, reported):
    """Parse what a SIGKILL left; return how many rows of each log were lost."""
    lost = {}
    for name in ("arm", "head", "haptic"):
        path = out / f"{name}.csv"
        pd.read_csv(io.BytesIO(path.read_bytes()[: path.read_bytes().rfind(b"\n") + 1]), sep=";")
        df = read_sensor_log(path, SCHEMAS[name])
        n = len(df)
        k = np.arange(n)
        np.testing.assert_array_equal(df["t"].to_numpy(), k / 200.0)  # contiguous, exact
        np.testing.assert_array_equal(df.iloc[:, 1].to_numpy(), k % 7)
        np.testing.assert_array_equal(df.iloc[:, 3].to_numpy(), k * 0.25)
        lost[name] = reported + 1 - n
    recs = read_recommender_log(out / "recommender.jsonl")
    assert [r["k"] for r in recs] == list(range(len(recs)))
    assert all(r["x"] == [r["k"] * 0.5, -r["k"]] for r in recs)
    lost["recommender"] = reported + 1 - len(recs)
    return lost


def test_sigkill_mid_run_leaves_parseable_logs_missing_at_most_the_last_second(tmp_path):
    # 1.95 s at 200 Hz on the wall clock, then kill -9: 90 rows after the flush at row 300,
    # close to the worst case of the 0.5 s flush interval
    out, reported = _kill_after(tmp_path, paced=True, rows_before_kill=390)
    lost = _check_survivors(out, reported)
    for name, n in lost.items():
        # flush_interval 0.5 s: fewer than 0.5 s * 200 Hz + 1 rows can be pending; the
        # requirement is at most the last second (200 rows)
        assert -1 <= n <= CONFIG.flush_interval * 200 + 1 <= 200, (name, n, reported)


def test_sigkill_during_a_burst_of_writes(tmp_path):
    # unpaced: the writer spends most of its time inside write paths, so the kill lands
    # mid-row or mid-flush; a torn tail may or may not happen, the readers cope either way
    for i, rows in enumerate((1537, 4263)):  # not on a flush boundary (every 100 rows)
        out, reported = _kill_after(tmp_path / str(i), paced=False, rows_before_kill=rows)
        lost = _check_survivors(out, reported)
        for name, n in lost.items():
            assert -1 <= n <= CONFIG.flush_interval * 200 + 1, (name, n, reported)
