"""The live plant end to end on loopback: central + MuJoCo avatar + virtual haptic device driven
by the follower + operator console as separate OS processes, through handshake ->
awaiting_engagement -> engaged -> a trial -> home -> stop; faults (loss, reordering,
duplication) injected in every endpoint's transport; a peer killed mid-trial and restarted.

Every run uses its own key file and free UDP ports. The processes run with SCHED_RR
(``live.process_priority = 10``): this machine is shared, and without it other programs can
starve a process past its 100 ms watchdog (the recovery path is then exercised instead — it
is what the fault and kill tests check explicitly). The default suite keeps one short run
(8 s trial); the 60 s trial, the four loss levels and the kill/restart run are ``slow``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

from teleonudge.plant.comms import write_key_file
from teleonudge.plant.live import free_udp_ports, write_topology
from teleonudge.plant.live_cli import device_command, launch
from teleonudge.plant.logs import ARM_SCHEMA, HAPTIC_SCHEMA, HEAD_SCHEMA, read_recommender_log, read_sensor_log



def live_config(tmp_path: Path, body: str) -> Path:
    """A live.toml with its own key, topology (free ports) and ``body`` (more TOML tables)."""
    key = write_key_file(tmp_path / "comms.key")
    topo = write_topology(tmp_path / "comms.toml", dict(zip(["central", "operator", "haptic", "avatar"], free_udp_ports(4))), key)
    text = f'[live]\ncomms = "{topo}"\nprocess_priority = 10\nshutdown_grace_s = 5.0\n' + body
    p = tmp_path / "live.toml"
    p.write_text(text)
    return p


def supervisor_path(records: list[dict]) -> list[str]:
    return [r["to"] for r in records if r["kind"] == "transition" and r["machine"] == "supervisor" and r["from"] != r["to"]]


def explain(out: Path) -> str:
    """The supervisor's transitions with reasons and every device's notes (assertion messages)."""
    lines = [f"{r['t']:.2f} {r['from']}->{r['to']}: {r['reason']}" for r in read_recommender_log(out / "recommender.jsonl")
             if r["kind"] == "transition" and r["machine"] == "supervisor" and r["from"] != r["to"]]
    for name in ("avatar", "haptic", "operator"):
        p = out / f"{name}_events.jsonl"
        if p.is_file():
            lines += [f"{name} {r['t']:.2f} {r.get('text', r.get('reason'))} {r.get('reason', '') if 'text' in r else ''}"
                      for r in read_recommender_log(p) if r["kind"] in ("note", "transition")][-25:]
    return "\n".join(lines)


def is_subsequence(wanted: list[str], seq: list[str]) -> bool:
    it = iter(seq)
    return all(any(s == w for s in it) for w in wanted)


def check_run(out: Path, summary: dict, duration: float) -> dict:
    """What every complete run must show; returns the parsed pieces."""
    assert summary["reason"] == "operator console finished", (summary["reason"], explain(out))
    assert all(c == 0 for c in summary["exit_codes"].values()), (summary["exit_codes"], explain(out))
    recs = read_recommender_log(out / "recommender.jsonl")
    path = supervisor_path(recs)
    assert is_subsequence(["handshake", "awaiting_engagement", "engaged", "home", "awaiting_engagement", "stop"], path), explain(out)
    trials = [r for r in recs if r["kind"] == "trial"]
    assert [t["event"] for t in trials][:2] == ["start", "end"]
    end = trials[1]
    assert end["end_reason"] in ("duration", "success")
    if end["end_reason"] == "duration":
        assert abs(end["trial_time"] - duration) < 0.05  # the trial clock counts engaged time (100 Hz ticks)
    logs = {"arm": read_sensor_log(out / "arm.csv", ARM_SCHEMA), "head": read_sensor_log(out / "head.csv", HEAD_SCHEMA),
            "haptic": read_sensor_log(out / "haptic.csv", HAPTIC_SCHEMA)}
    for name, df in logs.items():
        engaged = df[df["local_state"] == 5]
        assert len(engaged) > 100 * duration, (name, len(engaged))  # 200 Hz rows (half of them at least, under load)
        assert df["t"].is_monotonic_increasing
    a = summary["avatar"]
    assert a["journal"]["order_violations"] == 0  # no out-of-order setpoint was ever applied
    assert a["journal"]["max_age_s"] <= 0.1 + 1e-9  # none older than the watchdog
    for h in a["holds"] + summary["haptic"]["holds"]:
        assert h["hold_latency_s"] <= 0.05, h  # the hold within 50 ms of the watchdog firing
    assert summary["central_summary"]["final_global_state"] == "stop"
    return {"records": recs, "logs": logs, "path": path}


def test_live_set_runs_a_short_trial_end_to_end(tmp_path):
    duration = 8.0
    cfg = live_config(tmp_path, f"[central]\ntrial_duration = {duration}\nend_on_success = false\n"
                                "[operator]\nstatus_interval_s = 2.0\nstep_timeout_s = 30.0\n")
    out = tmp_path / "run"
    summary = launch(str(cfg), out, timeout=150.0)
    got = check_run(out, summary, duration)
    kinds = {r["kind"] for r in got["records"]}
    assert {"trial", "transition", "target", "sequence", "detection", "note"} <= kinds
    for name in ("central", "avatar", "haptic", "operator"):
        s = json.loads((out / f"{name}_stats.json").read_text()) if name != "central" else summary["central_summary"]
        assert s["comms"]["accepted"] > 0
    # the console's status line went to its output (headless)
    assert "engaged" in (out / "operator.out").read_text()


@pytest.mark.slow
def test_live_set_runs_a_60s_insertion_trial(tmp_path):
    duration = 60.0
    cfg = live_config(tmp_path, f"[central]\ntrial_duration = {duration}\nend_on_success = false\n"
                                "[operator]\nstatus_interval_s = 5.0\n")
    out = tmp_path / "run"
    summary = launch(str(cfg), out, timeout=300.0)
    got = check_run(out, summary, duration)
    arm = got["logs"]["arm"]
    e = arm[arm["local_state"] == 5]
    print(f"60 s trial: {len(e)} engaged arm rows, end {got['records'][-1]['kind']}, success "
          f"{summary['central_summary']['success']}, max contact {summary['central_summary']['max_contact_force']:.1f} N, "
          f"avatar control p99 {summary['avatar']['threads']['avatar-control']['p99_us']:.0f} us")
    assert e["ee_z"].min() < e["ee_z"].iloc[0] - 0.03  # the follower moved the peg down towards the hole


FAULTS = "[faults.{name}]\nloss = {loss}\nduplicate = 0.1\nreorder = 0.1\nreorder_delay_s = 0.004\n"


@pytest.mark.slow
@pytest.mark.parametrize("loss", [0.0, 0.1, 0.3, 0.5])
def test_live_set_under_loss_reordering_and_duplication(tmp_path, loss):
    duration = 10.0
    faults = "".join(FAULTS.format(name=n, loss=loss) for n in ("central", "avatar", "haptic", "operator"))
    cfg = live_config(tmp_path, f"[central]\ntrial_duration = {duration}\nend_on_success = false\n"
                                f"[operator]\nstatus_interval_s = 5.0\nmax_recoveries = 5\n{faults}")
    out = tmp_path / "run"
    summary = launch(str(cfg), out, timeout=240.0)
    check_run(out, summary, duration)
    a = summary["avatar"]
    # the injected duplicates and reordered frames reached the receivers and were refused there
    assert a["comms"]["replay"] + a["comms"]["out_of_order"] > 0
    assert summary["haptic"]["comms"]["replay"] + summary["haptic"]["comms"]["out_of_order"] > 0
    print(f"loss {loss}: avatar applied {a['journal']['applied']} setpoints, max age {1e3 * a['journal']['max_age_s']:.1f} ms, "
          f"refused replay {a['comms']['replay']} out_of_order {a['comms']['out_of_order']}, holds {len(a['holds'])}")


def _wait_for(path: Path, text: str, timeout: float) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if path.is_file() and text in path.read_text():
            return True
        time.sleep(0.2)
    return False


@pytest.mark.slow
def test_peer_killed_mid_trial_holds_and_the_trial_recovers(tmp_path):
    duration = 12.0
    cfg = live_config(tmp_path, f"[central]\ntrial_duration = {duration}\nend_on_success = false\n"
                                "[operator]\nstatus_interval_s = 5.0\nstep_timeout_s = 60.0\n")
    out = tmp_path / "run"
    events: dict[str, float] = {}

    def saboteur(procs: dict) -> None:
        def run() -> None:
            rec = out / "recommender.jsonl"
            if not _wait_for(rec, '"to":"engaged"', 120.0):
                return
            time.sleep(3.0)  # mid-trial
            procs["haptic"].send_signal(signal.SIGKILL)
            events["killed"] = time.time()
            procs["haptic"].wait()
            time.sleep(2.0)
            # restart it (a new session: the others must accept it without a handshake of their own)
            log = open(out / "haptic_restart.out", "w")
            procs["haptic"] = subprocess.Popen(device_command("haptic", str(cfg), str(out) + "/restart", summary_epoch(out), False),
                                               stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
            events["restarted"] = time.time()

        threading.Thread(target=run, daemon=True).start()

    summary = launch(str(cfg), out, timeout=300.0, on_started=saboteur)
    assert "killed" in events and "restarted" in events
    recs = read_recommender_log(out / "recommender.jsonl")
    path = supervisor_path(recs)
    drop = [r for r in recs if r["kind"] == "transition" and r["machine"] == "supervisor" and "haptic disconnected" in r["reason"]]
    assert drop, path
    # after the dropout the console re-ran the handshake, re-engaged and finished the trial
    after = path[path.index("standby", path.index("engaged")):]
    assert is_subsequence(["handshake", "awaiting_engagement", "engaged", "home", "awaiting_engagement", "stop"], after), explain(out)
    a = summary["avatar"]
    watchdog_holds = [h for h in a["holds"] if "watchdog" in h["reason"]]
    assert watchdog_holds, a["holds"]
    assert all(h["hold_latency_s"] <= 0.05 for h in a["holds"]), a["holds"]
    assert a["journal"]["order_violations"] == 0
    end = [r for r in recs if r["kind"] == "trial" and r["event"] == "end"]
    assert end and end[0]["end_reason"] == "duration"
    print(f"kill: avatar holds {a['holds']}; path {path}")


def summary_epoch(out: Path) -> float:
    """The run's epoch, from the central controller's first log line."""
    for r in read_recommender_log(out / "recommender.jsonl"):
        if "epoch" in r:
            return float(r["epoch"])
    return time.time()


_ = os


def test_ctrl_c_stops_the_whole_set_safely_and_flushes_the_logs(tmp_path, teleonudge_cmd):
    """``teleonudge live`` in its own process group, interrupted like a terminal's Ctrl-C (SIGINT
    to the whole group) while engaged: every process exits 0, the central controller
    broadcasts stop and ends the trial ("shutdown"), every log parses to its last line."""
    cfg = live_config(tmp_path, "[central]\ntrial_duration = 600.0\n[operator]\nstatus_interval_s = 5.0\n")
    out = tmp_path / "run"
    proc = subprocess.Popen([*teleonudge_cmd, "live", "--config", str(cfg), "--out", str(out), "--timeout", "300"],
                            start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert _wait_for(out / "recommender.jsonl", '"to":"engaged"', 120.0), "never engaged"
        time.sleep(2.0)
        os.killpg(proc.pid, signal.SIGINT)  # what the terminal does on Ctrl-C
        text, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, text[-3000:]
    assert "interrupted" in text
    summary = json.loads((out / "live_summary.json").read_text())
    assert all(c == 0 for c in summary["exit_codes"].values()), summary["exit_codes"]
    recs = read_recommender_log(out / "recommender.jsonl")
    end = [r for r in recs if r["kind"] == "trial" and r["event"] == "end"]
    assert end and end[0]["end_reason"] == "shutdown"
    assert supervisor_path(recs)[-1] == "stop"
    for name, schema in (("arm", ARM_SCHEMA), ("head", HEAD_SCHEMA), ("haptic", HAPTIC_SCHEMA)):
        df = read_sensor_log(out / f"{name}.csv", schema)
        assert not df.attrs["torn_tail"] and len(df) > 100  # closed cleanly: no partial last line
    notes = [r["text"] for r in read_recommender_log(out / "avatar_events.jsonl") if r["kind"] == "note"]
    assert notes[-1] == "device stopped"  # the avatar went through its safe-hold shutdown
