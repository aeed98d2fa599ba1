"""Device-local state machines and the supervisor (thesis 3.5.1, eq. 3.8).

The safety claims are checked three ways: exhaustively over every combination of previous
global state x local states x connectivity flags x operator command (x time in state) for the
pure transition function F; by breadth-first reachability over F; and by hypothesis-generated
event sequences run through the supervisor and three device machines, against invariants
tracked by an independent oracle (physical "at origin" reports and connectivity history,
not the supervisor's own bookkeeping).
"""

from __future__ import annotations

import itertools
import json

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from teleonudge.models.config import ConfigError, ParameterError, build
from teleonudge.plant.state_machines import (
    DEVICES,
    SESSION_STATES,
    STATE_CODES,
    Command,
    Device,
    DeviceInputs,
    DeviceStateMachine,
    GlobalState,
    LocalState,
    Supervisor,
    SupervisorConfig,
    device_transition,
    supervisor_transition,
)

G, L, C = GlobalState, LocalState, Command
CONFIG = SupervisorConfig.from_config()
DT = 1.0 / CONFIG.update_rate_hz  # 10 ms state-thread period
LOCALS = list(itertools.product(list(LocalState), repeat=3))
FLAGS = list(itertools.product((False, True), repeat=3))
COMMANDS = [None, *Command]
HS = CONFIG.handshake_index  # positions of the handshake devices in DEVICES


# --------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------


def test_packaged_config_loads_with_thesis_rate():
    assert CONFIG.update_rate_hz == 100.0
    assert Device.avatar in CONFIG.handshake_devices
    assert CONFIG.settle_time >= DT


@pytest.mark.parametrize(
    ("mapping", "field"),
    [
        ({"settle_time": 0.001}, "settle_time"),  # shorter than one 10 ms tick
        ({"handshake_devices": ["haptic"]}, "handshake_devices"),  # avatar must report
        ({"handshake_devices": ["avatar", "camera"]}, "handshake_devices"),
        ({"home_timeout": 0.01}, "home_timeout"),
        ({"update_rate_hz": -1.0}, "update_rate_hz"),
    ],
)
def test_bad_config_values_name_the_field(mapping, field):
    with pytest.raises((ParameterError, ConfigError), match=field):
        build(SupervisorConfig, mapping, "supervisor")


def test_unknown_config_key_is_refused():
    with pytest.raises(ConfigError, match="allowed keys"):
        build(SupervisorConfig, {"settle": 0.1}, "supervisor")


# --------------------------------------------------------------------------------------------
# exhaustive check of F (eq. 3.8)
# --------------------------------------------------------------------------------------------


class _Inputs:
    """Facts about one (local states, connectivity) combination, computed once and shared by
    all (previous state, command, elapsed) evaluations of F over it."""

    def __init__(self, lo, co, config):
        self.all_connected = all(co)
        self.start_connected = co[0] and co[1]  # operator and avatar
        self.error = any(c and s is L.error for s, c in zip(lo, co))
        self.stopped = any(c and s is L.stop for s, c in zip(lo, co))
        self.all_awaiting = all(s is L.awaiting_engagement for s in lo)
        self.all_awaiting_or_engaged = all(s in (L.awaiting_engagement, L.engaged) for s in lo)
        self.all_pause = all(s is L.pause for s in lo)
        self.handshake_reported = all(lo[i] is L.awaiting_engagement for i in config.handshake_index)


def _violation(prev, cmd, el, x, d, config):
    """The guarantees of 3.5.1 for one evaluation of F; a failure message or None."""
    nxt = d.next
    if cmd is C.stop:
        return None if nxt is G.stop else "stop command did not stop"
    if prev is G.stop:
        if cmd is C.reset:
            return None if nxt is G.standby else "reset did not go to standby"
        return None if nxt is G.stop else "left stop without reset"
    if x.stopped and nxt is not G.stop and not (prev is G.standby and el < config.settle_time):
        return "a connected device in local stop did not stop the system"
    if nxt is G.engaged:
        if not x.all_connected:
            return "engaged without all devices connected"
        if x.error or x.stopped:
            return "engaged with a device in error/stop"
        if prev is G.awaiting_engagement:
            if cmd is not C.engage or not x.all_awaiting:
                return "engaged from awaiting_engagement without engage command and handshake done"
        elif prev is G.pause:
            if not (config.allow_resume_from_pause and cmd is C.resume and x.all_pause):
                return "engaged from pause without a valid resume"
        elif prev is not G.engaged:
            return f"engaged entered from {prev.value}"
    elif nxt is G.awaiting_engagement and prev is not G.awaiting_engagement:
        if not x.all_connected:
            return "awaiting_engagement without all devices connected"
        if prev in (G.handshake, G.home):
            if not x.handshake_reported:
                return "awaiting_engagement before the handshake devices reported their pose"
        elif prev is G.engaged:  # settle-back: the session (handshake) is still valid
            if not x.all_awaiting_or_engaged:
                return "settled back to awaiting_engagement with a device elsewhere"
        else:
            return f"awaiting_engagement entered from {prev.value}"
    if prev is G.idle and (nxt is G.standby or nxt is G.handshake) and not x.start_connected:
        return "left idle without operator and avatar connected"
    if nxt in SESSION_STATES:
        if nxt is not G.home and not x.all_connected:
            return f"{nxt.value} with a device disconnected"
        if x.error:
            return f"{nxt.value} with a device in error"
    if nxt is not prev and not d.reason:
        return "transition without a reason"
    if cmd is None:
        if d.accepted is not None:
            return "accepted flag without a command"
    elif d.accepted is None or not d.reason:
        return "command without accepted flag / reason"
    return None


def _exhaustive(config, elapsed_values, prev_states=tuple(GlobalState)):
    """Evaluate F on every combination; return the successor sets (state name -> names)."""
    F = supervisor_transition
    succ = {s.value: set() for s in prev_states}
    n = 0
    stop = G.stop
    for lo in LOCALS:
        for co in FLAGS:
            x = _Inputs(lo, co, config)
            for prev in prev_states:
                seen = succ[prev.value]
                # staying put outside the session states, with nothing stopped, claims only
                # the bookkeeping below: skip the full check there (it is most of the calls)
                quiet = prev not in SESSION_STATES and prev is not stop and not x.stopped
                for cmd in COMMANDS:
                    for el in elapsed_values:
                        d = F(prev, lo, co, cmd, el, config)
                        n += 1
                        nxt = d.next
                        seen.add(nxt._value_)
                        if quiet and nxt is prev and cmd is not C.stop:
                            if (d.accepted is None) is (cmd is None) and (cmd is None or d.reason):
                                continue
                        msg = _violation(prev, cmd, el, x, d, config)
                        if msg:
                            raise AssertionError(
                                f"{msg}: prev={prev.value} local={[s.value for s in lo]} "
                                f"connected={co} command={cmd} elapsed={el} -> {d}"
                            )
    return n, succ


def test_exhaustive_guards_and_reachability_over_every_input_combination():
    # every previous state x local states x connectivity flags x command, 1 s after entering
    # the state (settled, before any timeout): the settle-time rules are then all active;
    # the same product inside the settle time (elapsed 0) runs in the slow test below
    n, succ = _exhaustive(CONFIG, (1.0,))
    assert n == len(GlobalState) * 10**3 * 2**3 * len(COMMANDS)  # 792 000 evaluations
    # reachability over F: every state from offline; stop in one step from every state
    seen, frontier = {"offline"}, ["offline"]
    while frontier:
        for nxt in succ[frontier.pop()]:
            if nxt not in seen:
                seen.add(nxt)
                frontier.append(nxt)
    assert seen == {s.value for s in GlobalState}
    for s in GlobalState:
        assert "stop" in succ[s.value], s
    assert succ["stop"] == {"stop", "standby"}  # left only by reset, to standby
    assert {s for s in succ if "engaged" in succ[s]} == {"awaiting_engagement", "pause", "engaged"}
    assert {s for s in succ if "awaiting_engagement" in succ[s]} == {
        "handshake",
        "home",
        "engaged",
        "awaiting_engagement",
    }


def test_exhaustive_guards_after_the_timeouts():
    late = max(CONFIG.handshake_timeout, CONFIG.home_timeout) + 1.0
    _exhaustive(CONFIG, (late,), prev_states=(G.handshake, G.home))
    # and the timeouts fire: a handshake that never completes goes back to standby
    stuck = (L.handshake,) * 3
    assert supervisor_transition(G.handshake, stuck, (True,) * 3, None, late, CONFIG).next is G.standby
    assert supervisor_transition(G.handshake, stuck, (True,) * 3, None, 1.0, CONFIG).next is G.handshake


@pytest.mark.slow
def test_exhaustive_guards_inside_the_settle_time_and_for_other_configs():
    _exhaustive(CONFIG, (0.0, 0.5 * CONFIG.settle_time, CONFIG.settle_time))
    for cfg in (
        build(SupervisorConfig, {"allow_resume_from_pause": False}, "t"),
        build(SupervisorConfig, {"handshake_devices": ["avatar"]}, "t"),
    ):
        _exhaustive(cfg, (0.0, cfg.settle_time, 1.0))


def test_resume_disabled_never_engages_from_pause():
    cfg = build(SupervisorConfig, {"allow_resume_from_pause": False}, "t")
    for lo in LOCALS:
        for cmd in COMMANDS:
            assert supervisor_transition(G.pause, lo, (True,) * 3, cmd, 1.0, cfg).next is not G.engaged


def test_local_states_of_disconnected_devices_are_ignored():
    # F must not act on stale reports: replacing the local state of every disconnected
    # device by 'offline' never changes the decision
    for prev in GlobalState:
        for lo in LOCALS[::7]:
            for co in FLAGS:
                canon = tuple(s if c else L.offline for s, c in zip(lo, co))
                for cmd in (None, C.engage, C.handshake, C.resume, C.reset):
                    a = supervisor_transition(prev, lo, co, cmd, 1.0, CONFIG)
                    b = supervisor_transition(prev, canon, co, cmd, 1.0, CONFIG)
                    assert a.next is b.next, (prev, lo, co, cmd)


# --------------------------------------------------------------------------------------------
# the device-local machine
# --------------------------------------------------------------------------------------------


def test_device_estop_fault_and_peer_loss_take_precedence():
    for cur in LocalState:
        assert device_transition(cur, DeviceInputs(G.engaged, estop=True)).next is L.stop
        if cur is not L.stop:
            assert device_transition(cur, DeviceInputs(G.engaged, fault=True, at_origin=True)).next is L.error
            # a device in error is already safe and stays there until its fault clears
            want = L.error if cur is L.error else L.stop
            assert device_transition(cur, DeviceInputs(G.stop, at_origin=True)).next is want
        if cur in (L.handshake, L.awaiting_engagement, L.engaged, L.pause, L.home):
            d = device_transition(cur, DeviceInputs(G.engaged, peer_connected=False, at_origin=True))
            assert d.next is L.standby, cur


def test_device_never_engages_unless_requested_from_awaiting_or_pause():
    for cur in LocalState:
        for req in [None, *GlobalState]:
            for flags in itertools.product((False, True), repeat=6):
                peer, fault, estop, origin, home, permit = flags
                inp = DeviceInputs(req, peer, fault, estop, origin, home, permit)
                d = device_transition(cur, inp)
                if d.next is L.engaged and cur is not L.engaged:
                    assert req is G.engaged and peer and permit and not (fault or estop)
                    assert cur in (L.awaiting_engagement, L.pause)
                    if cur is L.awaiting_engagement:
                        assert origin
                if d.next is L.engaged:
                    # a device holds engaged only while asked to (None: no packet this tick)
                    assert req in (G.engaged, None)
                if cur is L.stop and d.next is not L.stop:
                    assert req is G.standby and not estop  # left only after a global reset


def test_device_rejects_engagement_away_from_origin_and_records_once():
    m = DeviceStateMachine("avatar", initial=L.awaiting_engagement)
    for k in range(5):  # supervisor keeps asking: one record, not five
        assert m.update(DeviceInputs(G.engaged, at_origin=True, permit_engage=False), k * DT) is L.awaiting_engagement
    recs = m.pop_records()
    assert len(recs) == 1 and recs[0].accepted is False and "veto" in recs[0].reason
    assert recs[0].requested == "engaged"
    assert m.update(DeviceInputs(G.engaged, at_origin=True), 5 * DT) is L.engaged


# --------------------------------------------------------------------------------------------
# closed loop: supervisor + three device machines, the way the lockstep runtime wires them
# --------------------------------------------------------------------------------------------


class Loop:
    """Supervisor then devices at each 10 ms tick (the lockstep order): the supervisor reads
    the local states of the previous tick, the devices read the new global state."""

    def __init__(self, config=CONFIG):
        self.sup = Supervisor(config)
        self.dev = {d: DeviceStateMachine(d) for d in DEVICES}
        self.k = 0
        self.trace = []

    def tick(self, command=None, connected=None, **phys):
        connected = connected or {d: True for d in DEVICES}
        t = self.k * DT
        local = {d: m.state for d, m in self.dev.items()}
        g = self.sup.update(local, connected, command, t)
        for d, m in self.dev.items():
            p = {"at_origin": True, "at_home": True}
            p.update(phys.get(d.value, {}))
            m.update(
                DeviceInputs(g if connected[d] else None, peer_connected=connected[d], **p), t
            )
        self.trace.append((t, g, {d: m.state for d, m in self.dev.items()}))
        self.k += 1
        return g

    def run(self, n, command=None, **kw):
        g = self.tick(command, **kw)
        for _ in range(n - 1):
            g = self.tick(None, **kw)
        return g

    def engage(self):
        self.run(2, C.start)
        self.run(10, C.handshake)
        assert self.sup.state is G.awaiting_engagement
        return self.run(2, C.engage)


def test_happy_path_reaches_engaged_and_records_every_transition():
    lp = Loop()
    assert lp.engage() is G.engaged
    assert all(m.state is L.engaged for m in lp.dev.values())
    recs = lp.sup.records
    path = [r.next for r in recs if r.next != r.prev]
    assert path == ["idle", "handshake", "awaiting_engagement", "engaged"]
    assert all(r.reason for r in recs)
    for r in recs:
        json.dumps({"t": r.t, **r.as_dict()})  # JSONL-ready


def test_handshake_waits_for_the_avatar_pose():
    lp = Loop()
    lp.run(2, C.start)
    far = {"avatar": {"at_origin": False}}
    assert lp.run(50, C.handshake, **far) is G.handshake  # avatar still moving
    assert lp.tick(C.engage, **far) is G.handshake  # engage refused outside awaiting
    assert lp.sup.records[-1].accepted is False
    assert lp.run(10) is G.awaiting_engagement


def test_avatar_rejecting_engagement_settles_back():
    lp = Loop()
    lp.run(2, C.start)
    lp.run(10, C.handshake)
    veto = {"avatar": {"permit_engage": False}}
    assert lp.tick(C.engage, **veto) is G.engaged  # supervisor asks ...
    g = lp.run(int(CONFIG.settle_time / DT) + 2, **veto)  # ... the avatar refuses
    assert g is G.awaiting_engagement
    assert all(m.state is L.awaiting_engagement for m in lp.dev.values())
    assert any("settled back" in r.reason for r in lp.sup.records)


def test_dropout_during_engagement_goes_to_standby_and_device_holds():
    lp = Loop()
    lp.engage()
    lost = {Device.operator: True, Device.avatar: True, Device.haptic: False}
    assert lp.tick(connected=lost) is G.standby
    assert lp.dev[Device.haptic].state is L.standby  # peer lost: safe hold
    assert lp.dev[Device.avatar].state is L.standby
    assert lp.tick(C.engage) is G.standby


def test_deviation_in_awaiting_returns_to_handshake():
    lp = Loop()
    lp.run(2, C.start)
    lp.run(10, C.handshake)
    pushed = {"haptic": {"at_origin": False}}
    g = lp.run(int(CONFIG.settle_time / DT) + 3, **pushed)
    assert g is G.handshake
    assert lp.run(10) is G.awaiting_engagement


def test_estop_held_through_reset_bounces_back_to_stop():
    lp = Loop()
    lp.engage()
    press = {"haptic": {"estop": True}}
    lp.tick(**press)
    assert lp.tick(**press) is G.stop
    assert all(m.state is L.stop for m in lp.dev.values())
    assert lp.tick(C.reset, **press) is G.standby  # reset accepted ...
    g = lp.run(int(CONFIG.settle_time / DT) + 2, **press)  # ... but the e-stop is still held
    assert g is G.stop
    assert lp.run(20, C.engage) is G.stop  # nothing but reset leaves stop
    assert lp.tick(C.reset) is G.standby  # released: reset sticks
    assert lp.run(10) is G.standby
    assert all(m.state is L.standby for m in lp.dev.values())


def test_pause_resume_and_home():
    lp = Loop()
    lp.engage()
    assert lp.run(3, C.pause) is G.pause
    assert all(m.state is L.pause for m in lp.dev.values())
    assert lp.run(3, C.resume) is G.engaged
    far = {"avatar": {"at_home": False}}
    assert lp.run(30, C.home, **far) is G.home
    assert lp.run(10) is G.awaiting_engagement  # home reached -> awaiting_engagement
    cfg = build(SupervisorConfig, {"allow_resume_from_pause": False}, "t")
    lp2 = Loop(cfg)
    lp2.engage()
    lp2.run(3, C.pause)
    assert lp2.run(3, C.resume) is G.pause
    assert "disabled" in lp2.sup.records[-1].reason


def test_supervisor_input_validation():
    s = Supervisor(CONFIG)
    ok_local = {d: L.idle for d in DEVICES}
    ok_con = {d: True for d in DEVICES}
    with pytest.raises(ParameterError, match="haptic"):
        s.update({Device.operator: L.idle, Device.avatar: L.idle}, ok_con, None, 0.0)
    with pytest.raises(ParameterError, match="camera"):
        s.update({**ok_local, "camera": L.idle}, ok_con, None, 0.0)
    with pytest.raises(ParameterError, match="avatar"):
        s.update({**ok_local, Device.avatar: "flying"}, ok_con, None, 0.0)
    with pytest.raises(ParameterError, match="connected"):
        s.update(ok_local, {**ok_con, Device.avatar: "yes"}, None, 0.0)
    with pytest.raises(ParameterError, match="command"):
        s.update(ok_local, ok_con, "launch", 0.0)
    with pytest.raises(ParameterError, match="finite"):
        s.update(ok_local, ok_con, None, float("nan"))
    s.update(ok_local, ok_con, "start", 1.0)  # string names are accepted
    assert s.state is G.idle
    with pytest.raises(ParameterError, match="earlier"):
        s.update(ok_local, ok_con, None, 0.5)


def test_state_codes_are_shared_between_local_and_global():
    for s in GlobalState:
        assert s.code == L(s.value).code == STATE_CODES[s.value]
    assert sorted(STATE_CODES.values()) == list(range(10))


# --------------------------------------------------------------------------------------------
# property-based event sequences
# --------------------------------------------------------------------------------------------

# weighted command stream: mostly nothing, with the session commands often enough to get deep
_CMDS = [None] * 30 + [C.engage] * 3 + [C.handshake] * 3 + [C.start, C.standby, C.pause, C.pause, C.resume, C.resume]
_CMDS += [C.home, C.reset, C.reset, C.shutdown, C.stop]


@st.composite
def _device_tick(draw):
    r = draw(st.integers(0, 999))
    return {
        "connected": r >= 4,  # 0.4 % dropouts per device and tick
        "fault": 4 <= r < 8,  # 0.4 % faults
        "estop": 8 <= r < 10,  # 0.2 % e-stops
        "at_origin": draw(st.integers(0, 9)) > 0,
        "at_home": draw(st.integers(0, 3)) > 0,
        "permit_engage": draw(st.integers(0, 19)) > 0,
    }


_tick = st.tuples(st.sampled_from(_CMDS), _device_tick(), _device_tick(), _device_tick())

# a happy-path prelude so every example starts from an engaged system
_PRELUDE = [C.start, None, C.handshake] + [None] * 8 + [C.engage, None]
_CALM = {"connected": True, "fault": False, "estop": False, "at_origin": True, "at_home": True, "permit_engage": True}


def _run_sequence(events, config=CONFIG):
    sup = Supervisor(config)
    dev = {d: DeviceStateMachine(d) for d in DEVICES}
    history = []
    prev_g = sup.state
    aligned = False  # oracle: handshake devices physically at origin since the last (re)entry
    estop_held = {d: 0 for d in DEVICES}
    settle_ticks = int(round(config.settle_time / DT))
    last_phys = {d: _CALM for d in DEVICES}  # what the devices saw at the previous tick
    for k, (cmd, *phys) in enumerate(events):
        t = k * DT
        phys = dict(zip(DEVICES, phys))
        local = {d: m.state for d, m in dev.items()}
        connected = {d: phys[d]["connected"] for d in DEVICES}
        g = sup.update(local, connected, cmd, t)
        # ---- invariants on the supervisor's decision ----------------------------------------
        if cmd is C.stop:
            assert g is G.stop
        if prev_g is G.stop and g is not G.stop:
            assert cmd is C.reset and g is G.standby
        if not all(connected.values()):
            aligned = False
        if g is G.awaiting_engagement and prev_g in (G.handshake, G.home):
            # the oracle trusts the physical pose reports, not the supervisor's bookkeeping
            # (the home pose is an engagement origin: 3.5.1 home -> awaiting_engagement)
            aligned = all(
                local[d] is L.awaiting_engagement
                and (last_phys[d]["at_origin"] or (prev_g is G.home and last_phys[d]["at_home"]))
                for d in config.handshake_devices
            )
            assert aligned, "awaiting_engagement without the handshake pose"
        elif g is G.awaiting_engagement and prev_g is not G.engaged and prev_g is not g:
            raise AssertionError(f"awaiting_engagement entered from {prev_g.value}")
        elif g not in (G.awaiting_engagement, G.engaged, G.pause):
            aligned = False
        if g is G.engaged:
            assert all(connected.values()), "engaged with a device disconnected"
            assert aligned, "engaged without a completed handshake since the last dropout"
            assert not any(local[d] in (L.error, L.stop) for d in DEVICES)
            if prev_g is not G.engaged:
                assert prev_g in (G.awaiting_engagement, G.pause)
                assert cmd in (C.engage, C.resume)
        for d in DEVICES:
            estop_held[d] = estop_held[d] + 1 if (phys[d]["estop"] and phys[d]["connected"]) else 0
            if estop_held[d] > settle_ticks + 2:
                assert g is G.stop, "a held e-stop did not stop the system"
        # ---- devices follow -----------------------------------------------------------------
        for d, m in dev.items():
            p = phys[d]
            m.update(
                DeviceInputs(
                    g if p["connected"] else None,
                    peer_connected=p["connected"],
                    fault=p["fault"],
                    estop=p["estop"],
                    at_origin=p["at_origin"],
                    at_home=p["at_home"],
                    permit_engage=p["permit_engage"],
                ),
                t,
            )
            if m.state is L.engaged:
                assert g is G.engaged, "a device engaged while the system is not"
        last_phys = phys
        history.append(g)
        prev_g = g
    # the records replay the observed state sequence, each transition with a reason
    replay, state = [], G.offline
    by_time = {}
    for r in sup.records:
        by_time.setdefault(r.t, []).append(r)
        assert r.reason
    for k, g in enumerate(history):
        for r in by_time.get(k * DT, []):
            assert r.prev == state.value
            state = G(r.next)
        replay.append(state)
    assert replay == history
    return history, [r.as_dict() for r in sup.records]


def _with_prelude(events):
    return [(c, _CALM, _CALM, _CALM) for c in _PRELUDE] + list(events)


def test_prelude_reaches_engaged():
    history, _ = _run_sequence(_with_prelude([]))
    assert history[-1] is G.engaged


@settings(max_examples=80, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_tick, min_size=20, max_size=250))
def test_random_event_sequences_keep_the_invariants(events):
    _run_sequence(_with_prelude(events))


@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_tick, min_size=20, max_size=120))
def test_random_sequences_without_resume_or_haptic_handshake(events):
    _run_sequence(_with_prelude(events), build(SupervisorConfig, {"allow_resume_from_pause": False}, "t"))
    _run_sequence(_with_prelude(events), build(SupervisorConfig, {"handshake_devices": ["avatar"]}, "t"))


@settings(max_examples=10, deadline=None, derandomize=True)
@given(st.lists(_tick, min_size=10, max_size=150))
def test_same_events_same_records(events):
    a = _run_sequence(_with_prelude(events))
    b = _run_sequence(_with_prelude(events))
    assert a == b
