"""Device logic of the live plant without sockets or threads: each device's ticks are driven by
hand through a fake endpoint on a simulated clock. Setpoint order and staleness, the watchdog's
hold within one control period, the local machine rejecting the central state, the haptic
device's feedback watchdog, and the central controller's supervisor, commands and trials."""

from __future__ import annotations

import os
import time
import types

import numpy as np
import pytest

from teleonudge.plant import comms
from teleonudge.plant.comms import DeviceType, Frame, Message, Received
from teleonudge.plant.live import LiveConfig, LogClock, live_schemas
from teleonudge.plant.state_machines import LocalState

SCHEMAS = live_schemas()


class FakeEndpoint:
    """The Endpoint API the devices use, fed by the test; ``clock`` is the simulated monotonic time."""

    def __init__(self, name: str, device_type: DeviceType, peers: tuple[str, ...], watchdog: float = 0.1) -> None:
        self.name, self.device_type, self.peers = name, device_type, peers
        self.config = types.SimpleNamespace(link=types.SimpleNamespace(watchdog_s=watchdog))
        self.session = 1
        self.address = ("127.0.0.1", 1)
        self.now = time.monotonic()
        self._latest: dict[tuple[str, str], Received] = {}
        self._seen: dict[str, float | None] = {p: None for p in peers}
        self._seq: dict[str, int] = {p: 0 for p in peers}
        self.published: list[Message] = []

    def put(self, peer: str, msg_type: str, payload: dict, state: str, *, seq: int | None = None, session: int = 1,
            timestamp: float | None = None) -> Received:
        dtype = {"central": DeviceType.central, "haptic": DeviceType.haptic, "avatar": DeviceType.avatar,
                 "operator": DeviceType.operator}[peer]
        msg = comms.validate_message(Message(msg_type, dtype, LocalState(state), time.time() if timestamp is None else timestamp,
                                             payload), SCHEMAS)
        if seq is None:
            self._seq[peer] += 1
            seq = self._seq[peer]
        r = Received(Frame(peer, session, seq, time.time(), msg), self.now)
        self._latest[(peer, msg_type)] = r
        self._seen[peer] = self.now
        return r

    def touch(self, *peers: str) -> None:
        for p in peers:
            self._seen[p] = self.now

    def latest(self, peer: str, msg_type: str) -> Received | None:
        return self._latest.get((peer, msg_type))

    def wait_for(self, peer: str, msg_type: str, timeout: float, *, after_seq: int = 0) -> Received | None:
        r = self.latest(peer, msg_type)
        return r if r is not None and r.seq > after_seq else None

    def peer_alive(self, peer: str, now: float | None = None, timeout: float | None = None) -> bool:
        last = self._seen[peer]
        t = self.now if now is None else now
        return last is not None and t - last <= (self.config.link.watchdog_s if timeout is None else timeout)

    def peer_status(self, peer: str, now: float | None = None) -> types.SimpleNamespace:
        return types.SimpleNamespace(last_seen=self._seen[peer], alive=self.peer_alive(peer, now), rate_hz=0.0,
                                     recent_loss_fraction=0.0)

    def connected(self, now: float | None = None) -> dict[str, bool]:
        return {p: self.peer_alive(p, now) for p in self.peers}

    def publish(self, message: Message, to=None, *, max_rate_hz=None) -> Message:
        msg = comms.validate_message(message, SCHEMAS)  # what the real endpoint does: the schema holds
        self.published.append(msg)
        return msg

    def last(self, msg_type: str) -> Message | None:
        for m in reversed(self.published):
            if m.msg_type == msg_type:
                return m
        return None

    def counters(self) -> dict[str, int]:
        return {}

    def close(self) -> None:
        pass


def _central(ep: FakeEndpoint, state: str) -> None:
    ep.put("central", "central_state", {"trial_index": 0, "task": "insertion", "target_part": -1, "recording": False}, state)


def _handle(ep: FakeEndpoint, p, *, seq=None, timestamp=None) -> Received:
    return ep.put("haptic", "haptic_state", {"handle_position": list(p), "handle_orientation": [1.0, 0.0, 0.0, 0.0],
                                             "handle_twist": [0.0] * 6, "rendered_wrench": [0.0] * 6,
                                             "gripper_command": 0.0, "clutch": False}, "engaged", seq=seq, timestamp=timestamp)


@pytest.fixture(scope="module")
def avatar_parts():
    return LiveConfig.load()


def _avatar(tmp_path, config):
    from teleonudge.plant.live_avatar import AvatarDevice

    ep = FakeEndpoint("avatar", DeviceType.avatar, ("central", "haptic"))
    dev = AvatarDevice(config, out=tmp_path, clock=LogClock(), endpoint=ep)
    return dev, ep


def _step(dev, ep, n: int = 1, *, dt: float = 0.001, state_every: int = 10, state_phase: int = 0, feed=None) -> None:
    """``n`` control ticks; a state tick on ticks ``k % state_every == state_phase``."""
    for k in range(n):
        ep.now += dt
        if feed is not None:
            feed(k)
        if k % state_every == state_phase:
            dev.state_tick(ep.now, 1)
        dev.control_tick(ep.now, 1)


def _engage(dev, ep) -> None:
    """Drive the avatar through handshake to engaged (central requests, haptic present)."""
    for s in ("idle", "standby", "handshake"):
        _central(ep, s)
        ep.touch("haptic")
        _step(dev, ep, 20, feed=lambda k: (ep.touch("central", "haptic"), _handle(ep, [0, 0, 0])))
    assert dev.machine.state is LocalState.awaiting_engagement  # at the start pose = its origin
    _central(ep, "engaged")
    _step(dev, ep, 20, feed=lambda k: (ep.touch("central"), _handle(ep, [0, 0, 0]), dev._store_setpoint(ep.latest("haptic", "haptic_state"), ep.now)))
    assert dev.machine.state is LocalState.engaged


def test_avatar_applies_only_newer_and_fresh_setpoints(tmp_path, avatar_parts):
    dev, ep = _avatar(tmp_path, avatar_parts)
    _engage(dev, ep)
    j = dev.journal
    n0 = j.n
    dev._store_setpoint(_handle(ep, [0.001, 0, 0], seq=1000), ep.now)
    _step(dev, ep, 1, state_every=1000)
    assert j.n == n0 + 1
    dev._store_setpoint(_handle(ep, [0.5, 0, 0], seq=999), ep.now)  # older: never stored
    _step(dev, ep, 1, state_every=1000)
    assert j.n == n0 + 1 and abs(dev.ctrl.b.handle[0] - 0.001) < 1e-12
    dev._store_setpoint(_handle(ep, [0.5, 0, 0], seq=1001, timestamp=time.time() - 1.0), ep.now)  # sampled 1 s ago
    _step(dev, ep, 1, state_every=1000)
    assert j.stale_rejected == 1 and j.n == n0 + 1 and abs(dev.ctrl.b.handle[0] - 0.001) < 1e-12
    dev._store_setpoint(_handle(ep, [0.002, 0, 0], seq=1002), ep.now)
    _step(dev, ep, 1, state_every=1000)
    assert j.n == n0 + 2 and j.violations == 0
    assert list(j.seq[j.n - 2:j.n]) == [1000, 1002]
    dev.stop()


def test_avatar_watchdog_holds_within_one_control_period(tmp_path, avatar_parts):
    dev, ep = _avatar(tmp_path, avatar_parts)
    _engage(dev, ep)
    b = dev.ctrl.b
    # the operator moves the handle: the reference follows
    feed = lambda k: (ep.touch("central"), dev._store_setpoint(_handle(ep, [0.0, 0.0, -0.0004 * k]), ep.now))
    _step(dev, ep, 50, feed=feed)
    assert b.ref[2] < dev.start_pose[2] - 0.005
    # the haptic setpoints stop (the central link stays): the watchdog fires 0.1 s after the last one
    last_rx = dev._applied_rx
    held_ref = None
    for k in range(200):
        ep.now += 0.001
        ep.touch("central")
        # state ticks half a period off the watchdog's fire tick (~k = 99): were one to land on
        # it, the state-machine path (which also sees the silent link) would take the hold
        # first, and which tick is first past the deadline depends on the rounding of ep.now
        if k % 10 == 5:
            dev.state_tick(ep.now, 1)
        dev.control_tick(ep.now, 1)
        if dev.holds and held_ref is None:
            held_ref = b.ref.copy()
    hold = dev.holds[0]
    assert hold["reason"].startswith("teleop watchdog")
    assert 0.0 <= hold["hold_latency_s"] <= 0.0011  # the first control tick after the fire time (1 ms ticks)
    assert abs(hold["fired_at"] - dev.clock.of_monotonic(last_rx + 0.1)) < 1e-9
    np.testing.assert_array_equal(b.ref, held_ref)  # the reference froze: nothing applied after the hold
    # the local machine left engaged on its own (teleop input lost -> safe hold in standby)
    assert dev.machine.state is LocalState.standby
    dev.stop()
    recs = [r for r in dev.machine.records if r.prev == "engaged"]
    assert recs and recs[0].reason == "peer lost: safe hold"


def test_avatar_rejects_engagement_away_from_its_origin(tmp_path, avatar_parts):
    dev, ep = _avatar(tmp_path, avatar_parts)
    for s in ("idle", "standby", "handshake"):
        _central(ep, s)
        _step(dev, ep, 20, feed=lambda k: ep.touch("central", "haptic"))
    assert dev.machine.state is LocalState.awaiting_engagement
    dev.origin = dev.origin.copy()
    dev.origin[0] += 0.05  # the origin pose moved (e.g. re-calibrated): the arm is not at it
    _central(ep, "engaged")
    _step(dev, ep, 11, feed=lambda k: ep.touch("central", "haptic"))
    assert dev.machine.state is LocalState.handshake
    rej = [r for r in dev.machine.records if r.requested == "engaged"]
    assert rej and "rejected" in rej[0].reason
    dev.stop()


def test_avatar_loses_central_and_holds(tmp_path, avatar_parts):
    dev, ep = _avatar(tmp_path, avatar_parts)
    _engage(dev, ep)
    # the haptic stream goes on, the central falls silent
    feed = lambda k: dev._store_setpoint(_handle(ep, [0.0, 0.0, 0.0]), ep.now)
    _step(dev, ep, 150, feed=feed)
    assert dev.machine.state is LocalState.standby
    assert dev.holds and dev.holds[-1]["hold_latency_s"] <= 0.011 + 0.001  # one state tick (10 ms) + one control tick
    dev.stop()


def test_published_state_satisfies_its_schema_and_logs_parse(tmp_path, avatar_parts):
    from teleonudge.plant.logs import ARM_SCHEMA, read_sensor_log

    dev, ep = _avatar(tmp_path, avatar_parts)
    _engage(dev, ep)
    for _ in range(3):
        dev.data_tick(ep.now, 1)
    for _ in range(8):
        dev._log_rows(dev._fb.copy())
    m = ep.last("avatar_state")
    assert m is not None and len(m.payload["ee_position"]) == 3
    dev.stop()
    df = read_sensor_log(tmp_path / "arm.csv", ARM_SCHEMA)
    assert len(df) >= 8 and (df["local_state"] == LocalState.engaged.code).all()


# --------------------------------------------------------------------------------------------
# haptic device
# --------------------------------------------------------------------------------------------


def _haptic(tmp_path, config, operator=None):
    from teleonudge.plant.live_haptic import HapticDevice

    ep = FakeEndpoint("haptic", DeviceType.haptic, ("central", "avatar"))
    dev = HapticDevice(config, out=tmp_path, clock=LogClock(), endpoint=ep, operator=operator)
    return dev, ep


def _avatar_state(ep, p=(0.36, 0.4, 0.165)):
    ep.put("avatar", "avatar_state", {"ee_position": list(p), "ee_orientation": [0.0, 1.0, 0.0, 0.0], "ee_twist": [0.0] * 6,
                                      "contact_wrench": [0.0] * 6, "gripper_width": 0.01, "grasped": True,
                                      "head_pan_tilt": [0.0, 0.0]}, "engaged")


def test_haptic_feedback_watchdog_stops_rendering(tmp_path):
    from teleonudge.plant.operators import ScriptedOperator

    config = LiveConfig.load()
    dev, ep = _haptic(tmp_path, config, operator=ScriptedOperator())
    feed = lambda k: (ep.touch("central"), _avatar_state(ep), dev.data_tick(ep.now, 1))
    for s in ("idle", "standby", "handshake"):
        _central(ep, s)
        _step(dev, ep, 300, feed=feed)  # the handshake centres the handle
    assert dev.machine.state is LocalState.awaiting_engagement
    _central(ep, "engaged")
    _step(dev, ep, 20, feed=feed)
    assert dev.machine.state is LocalState.engaged
    # the robot moves away from where the mapping expects it: coupling renders a force
    _step(dev, ep, 30, feed=lambda k: (ep.touch("central"), _avatar_state(ep, (0.37, 0.4, 0.165)), dev.data_tick(ep.now, 1)))
    from teleonudge.plant.teleop import R_TOTAL

    assert np.linalg.norm(dev.ctrl.hap[R_TOTAL][:3]) > 0.2  # ~k_c * 1 cm / s_ws, minus what the free handle followed
    # the avatar falls silent: after feedback_timeout_s the render stops and ramps to zero
    _step(dev, ep, 130, feed=lambda k: ep.touch("central"), state_phase=5)  # state ticks off the fire tick (as above)
    assert dev.holds and dev.holds[0]["reason"].startswith("feedback watchdog")
    assert dev.holds[0]["hold_latency_s"] <= 0.0011
    np.testing.assert_array_equal(dev.ctrl.hap[R_TOTAL], np.zeros(6))
    assert dev.machine.state is LocalState.standby
    dev.stop()


# --------------------------------------------------------------------------------------------
# central controller
# --------------------------------------------------------------------------------------------


def _status(ep, peer, state):
    ep.put(peer, "device_status", {"faults": [], "connected": ["central"], "at_origin": True, "at_home": False,
                                   "central_seq_seen": 0}, state)


def _command(ep, name, cid, cues=()):
    ep.put("operator", "operator_command", {"command": name, "command_id": cid, "cues": list(cues)}, "idle", seq=cid)


def test_central_supervises_commands_once_and_runs_a_trial(tmp_path):
    from teleonudge.plant.live_central import CentralController

    config = LiveConfig.load()
    ep = FakeEndpoint("central", DeviceType.central, ("operator", "haptic", "avatar"))
    class SimClock(LogClock):  # the supervisor's time is the simulated one (settle time, trial clock)
        def t(self) -> float:
            return ep.now - t0

    t0 = ep.now
    c = CentralController(config, out=tmp_path, clock=SimClock(), endpoint=ep)
    devices = {"operator": "offline", "avatar": "offline", "haptic": "offline"}

    def tick(n=1, dt=0.01):
        for _ in range(n):
            ep.now += dt
            for d, s in devices.items():
                _status(ep, d, s)
            c.supervisor_tick(ep.now, 1)

    _command(ep, "start", 1)
    tick()
    assert c.supervisor.state.value == "idle"
    tick(5)  # the same command_id again: acted on once (no refused duplicates in the log)
    assert sum(1 for r in c.supervisor.records if r.command == "start") == 1
    devices.update(operator="idle", avatar="idle", haptic="idle")
    _command(ep, "handshake", 2)
    tick()
    assert c.supervisor.state.value == "handshake"
    devices.update(operator="awaiting_engagement", avatar="awaiting_engagement", haptic="awaiting_engagement")
    tick(30)
    assert c.supervisor.state.value == "awaiting_engagement"
    _command(ep, "engage", 3)
    tick()
    devices.update(operator="engaged", avatar="engaged", haptic="engaged")
    tick(10)
    assert c.supervisor.state.value == "engaged" and c.trial_active and c.trial_index == 1
    _command(ep, "clutch", 4)
    tick()
    _command(ep, "nudge", 5, ("distance",))
    tick()
    _avatar_state(ep)
    ep.put("haptic", "haptic_state", {"handle_position": [0.0] * 3, "handle_orientation": [1.0, 0.0, 0.0, 0.0],
                                      "handle_twist": [0.0] * 6, "rendered_wrench": [0.0] * 6, "gripper_command": 0.0,
                                      "clutch": False}, "engaged")
    c.distribution_tick(ep.now, 1)
    assert ep.last("console_relay").payload["clutch"] is True
    assert "distance" in ep.last("cues").payload["active"]
    assert ep.last("task_target").payload["valid"] is True
    c.decision_tick(ep.now, 1)
    # the trial is done after central.trial_duration of engaged time
    c.trial_time = config.central.trial_duration
    tick()
    assert c.trial_done and ep.last("task_status") is not None
    devices["haptic"] = "standby"  # a device falls out of engaged: the supervisor settles back
    tick(40)
    assert c.supervisor.state.value == "standby"
    summary = c.stop()
    assert summary["trials"][0]["end_reason"] == "duration"
    from teleonudge.plant.logs import read_recommender_log

    kinds = {r["kind"] for r in read_recommender_log(tmp_path / "recommender.jsonl")}
    assert {"trial", "transition", "decision", "target", "cue", "note"} <= kinds
    assert (tmp_path / "summary.json").is_file()


def test_startup_heap_is_frozen_out_of_full_collections():
    """Device processes freeze their start-up heap before the loops start: a full collection
    then no longer traverses it (gc.get_stats counts what each pass collected; the frozen
    objects are reported by get_freeze_count and are not tracked in any generation)."""
    import gc

    from teleonudge.plant.live import freeze_startup_heap

    keep = [[i] for i in range(20_000)]  # long-lived start-up objects
    try:
        frozen = freeze_startup_heap()
        assert frozen >= len(keep) and gc.get_freeze_count() == frozen
        assert sum(gc.get_count()) < 1000  # nothing left in the young generations right after
        assert not any(gc.is_tracked(o) and any(o is x for x in gc.get_objects(2)) for o in keep[:3])
    finally:
        gc.unfreeze()


def test_device_processes_get_single_threaded_numerics():
    """The launcher pins the numerical thread pools of every device process to one thread
    (an idle OpenBLAS worker spin-waiting under SCHED_RR starved the other devices), without
    overriding what the user exported."""
    from teleonudge.plant.live_cli import SINGLE_THREADED_NUMERICS, device_environment

    env = device_environment({"PATH": "/bin", "OMP_NUM_THREADS": "2"})
    assert env["PATH"] == "/bin" and env["OMP_NUM_THREADS"] == "2"
    for k, v in SINGLE_THREADED_NUMERICS.items():
        if k != "OMP_NUM_THREADS":
            assert env[k] == v == "1"


def test_openblas_is_pinned_to_one_thread_at_device_start():
    """Devices started by hand (no launcher environment) pin the OpenBLAS numpy loaded: its
    own get_num_threads reports 1 afterwards."""
    import ctypes

    from teleonudge.plant.live import pin_numeric_threads

    def counts(paths):
        out = {}
        for path in paths:
            lib = ctypes.CDLL(path)
            names = [s.replace("set_", "get_") for s in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                                                          "openblas_set_num_threads64_", "openblas_set_num_threads")]
            name = next(n for n in names if hasattr(lib, n))
            out[path] = (getattr(lib, name), getattr(lib, name.replace("get_", "set_")))
        return out

    np.linalg.inv(np.eye(64) * 2.0)  # the library is loaded and initialised
    pinned = pin_numeric_threads()
    assert pinned, "numpy's OpenBLAS was not found in /proc/self/maps"
    fns = counts(pinned)
    try:
        for get, _ in fns.values():
            assert get() == 1
    finally:  # leave the test process as it was
        for _, put in fns.values():
            put(os.cpu_count() or 1)


def test_free_udp_ports_are_distinct_and_bindable():
    import socket

    from teleonudge.plant.live import free_udp_ports

    ports = free_udp_ports(4)
    assert len(set(ports)) == 4 and all(1024 <= p <= 65535 for p in ports)
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in ports]
    try:
        for s, p in zip(socks, ports):
            s.bind(("127.0.0.1", p))  # released again: a topology can use them
    finally:
        for s in socks:
            s.close()
