"""Receiver core without sockets: replay window, sessions (restarts), latest-packet-wins under
injected loss / reordering / duplication, loss estimates and the peer watchdog, on a simulated
clock (deterministic: same seed, same outcome).

The reference for admission is an independent set-based model of the rules in the module
docstring (a set of seen numbers instead of the shifting bitmap, a dict of latest numbers per
type); the reference for loss is the fault injector's own record of what it dropped.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from teleonudge.plant import comms
from teleonudge.plant.comms import (
    DeviceType,
    FaultConfig,
    FaultInjector,
    Frame,
    PeerSpec,
    Reason,
    ReceiverPolicy,
    ReceiverState,
    Received,
    Rejection,
    decode,
    encode,
)

KEY = b"\x5a" * 32
HAPTIC = PeerSpec("haptic", DeviceType.haptic, "127.0.0.1", 47102)
SRC = ("127.0.0.1", 47102)
WALL0 = 1_800_000_000.0
PERIOD = 1.0 / 800.0  # send period of the haptic link [s]


def make_state(window: int = 64, watchdog_s: float = 0.1) -> ReceiverState:
    pol = ReceiverPolicy(
        peers={"haptic": HAPTIC}, schemas=comms.DEFAULT_SCHEMAS, replay_window=window, watchdog_s=watchdog_s
    )
    return ReceiverState(pol)


def stream(n: int, rng: np.random.Generator, session: int = 11, types=("haptic_state", "device_status")):
    """n frames as a haptic device's send thread would produce them: one sequence space across
    message types, one frame per period, sample timestamps increasing. Payloads come from a
    pool of validated random messages (validation is tested elsewhere; this keeps it fast)."""
    pool = {
        t: [comms.validate_message(comms.random_message(t, rng, timestamp=0.0, device_type=DeviceType.haptic)) for _ in range(16)]
        for t in types
    }
    out = []
    for k in range(n):
        msg_type = types[k % len(types)]
        msg = dataclasses.replace(pool[msg_type][k % 16], timestamp=k * PERIOD)
        f = Frame("haptic", session, k + 1, WALL0 + k * PERIOD, msg)
        out.append((k * PERIOD, f, encode(f, KEY, validate=False)))
    return out


class Reference:
    """Set-based model of the admission rules (replay window W, latest-packet-wins per type)."""

    def __init__(self, window: int) -> None:
        self.window = window
        self.seen: set[int] = set()
        self.highest = 0
        self.latest: dict[str, int] = {}

    def outcome(self, seq: int, msg_type: str) -> str:
        if seq in self.seen or seq <= self.highest - self.window:
            return "replay"
        self.seen.add(seq)
        self.highest = max(self.highest, seq)
        if seq <= self.latest.get(msg_type, 0):
            return "out_of_order"
        self.latest[msg_type] = seq
        return "accepted"


def run_through_faults(faults: FaultConfig, seed: int, n: int = 4000, window: int = 64):
    rng = np.random.default_rng(seed)
    frames = stream(n, rng)
    inj = FaultInjector(faults, np.random.default_rng(seed + 1))
    st = make_state(window)
    ref = Reference(window)
    by_seq = {f.seq: f for _, f, _ in frames}
    returned: dict[str, list[Received]] = {"haptic_state": [], "device_status": []}
    mismatches = []
    delivered = []
    t_end = n * PERIOD + faults.delay_s + faults.jitter_s + faults.reorder_delay_s + PERIOD
    times = [t for t, _, _ in frames] + [t_end]
    for i, t in enumerate(times):
        if i < len(frames):
            inj.submit(t, (frames[i][1], frames[i][2]))
        for sent, data in inj.due(t):
            got = decode(data, KEY, st, t, wall=WALL0 + t, source=SRC)
            delivered.append(sent.seq)
            want = ref.outcome(sent.seq, sent.message.msg_type)
            have = "accepted" if isinstance(got, Received) else got.reason.value
            if want != have:
                mismatches.append((sent.seq, want, have))
            for msg_type in returned:
                r = st.latest("haptic", msg_type)
                if r is not None and (not returned[msg_type] or returned[msg_type][-1] is not r):
                    returned[msg_type].append(r)
            if isinstance(got, Received):
                assert got.frame == by_seq[sent.seq]  # bit-exact content of what was sent
    assert inj.pending() == 0
    return st, inj, returned, mismatches, delivered


FAULTS = {
    "clean": FaultConfig(),
    "loss10": FaultConfig(loss=0.10),
    "loss30_reorder": FaultConfig(loss=0.30, reorder=0.2, reorder_delay_s=4 * PERIOD, jitter_s=PERIOD),
    "loss50_reorder_dup": FaultConfig(loss=0.50, reorder=0.2, reorder_delay_s=4 * PERIOD, duplicate=0.2, jitter_s=2 * PERIOD),
    "dup_only": FaultConfig(duplicate=0.3),
    "heavy_reorder": FaultConfig(reorder=0.5, reorder_delay_s=10 * PERIOD, jitter_s=3 * PERIOD, duplicate=0.1),
}


@pytest.mark.parametrize("name", sorted(FAULTS))
def test_latest_packet_wins_under_faults(name):
    faults = FAULTS[name]
    st, inj, returned, mismatches, delivered = run_through_faults(faults, seed=sorted(FAULTS).index(name))
    # every decision agrees with the independent reference model
    assert mismatches == []
    # latest() never went backwards: sequence numbers and sample timestamps strictly increase
    for msg_type, seq_of in returned.items():
        seqs = [r.seq for r in seq_of]
        stamps = [r.message.timestamp for r in seq_of]
        assert seqs == sorted(set(seqs)), msg_type
        assert all(b > a for a, b in zip(stamps, stamps[1:])), msg_type
        assert all(r.msg_type == msg_type for r in seq_of)
    c = st.counters()
    n_delivered = len(delivered)
    assert c["accepted"] + c["replay"] + c["out_of_order"] == n_delivered
    assert sum(c[r.value] for r in Reason) - c["replay"] - c["out_of_order"] == 0  # nothing else rejected
    # duplicates are exactly the replays: every extra copy, and nothing else
    n_dups = n_delivered - len(set(delivered))
    assert c["replay"] == n_dups == inj.duplicated
    if faults.reorder == 0 and faults.jitter_s == 0:
        assert c["out_of_order"] == 0
    else:
        assert c["out_of_order"] > 0
    if faults == FaultConfig():
        assert c["accepted"] == 4000


@pytest.mark.parametrize("loss", [0.0, 0.1, 0.3, 0.5])
def test_loss_estimate_matches_the_injected_drops(loss):
    n = 4000
    st, inj, _, _, delivered = run_through_faults(FaultConfig(loss=loss), seed=int(loss * 100), n=n)
    status = st.peer_status("haptic", now=n * PERIOD)
    first, last = min(delivered), max(delivered)
    span = last - first + 1
    dropped_inside = span - len(set(delivered))  # the injector dropped these (no reordering here)
    assert inj.dropped >= dropped_inside
    # the estimator sees exactly the gaps between the first and highest number received
    assert status.loss_fraction == pytest.approx(dropped_inside / span, abs=1e-12)
    # and that is the injected rate within 4 binomial standard deviations
    sigma = np.sqrt(max(loss * (1 - loss), 1e-12) / n)
    assert abs(status.loss_fraction - loss) <= 4 * sigma + 1e-12
    assert status.highest_seq == last and status.accepted == len(set(delivered))
    # rate: one accepted frame per period on average, i.e. 800 Hz * (1 - loss), within 20 %
    # (an EWMA over ~50 inter-arrival times)
    assert status.rate_hz == pytest.approx(800.0 * (1 - loss), rel=0.2)


def test_same_seed_same_outcome():
    a = run_through_faults(FAULTS["loss50_reorder_dup"], seed=5, n=1500)
    b = run_through_faults(FAULTS["loss50_reorder_dup"], seed=5, n=1500)
    assert a[0].counters() == b[0].counters()
    assert a[4] == b[4]


def test_replay_window_edges():
    rng = np.random.default_rng(0)
    frames = stream(200, rng, types=("haptic_state",))
    st = make_state(window=16)
    data = {f.seq: d for _, f, d in frames}
    for s in (1, 2, 3, 50):
        assert isinstance(decode(data[s], KEY, st, 0.0, wall=WALL0, source=SRC), Received)
    # 50 is the highest; 50-15=35 is the oldest number still in a 16-wide window
    assert decode(data[35], KEY, st, 0.0, wall=WALL0, source=SRC).reason is Reason.out_of_order
    assert decode(data[35], KEY, st, 0.0, wall=WALL0, source=SRC).reason is Reason.replay
    assert decode(data[34], KEY, st, 0.0, wall=WALL0, source=SRC).reason is Reason.replay  # below window
    assert decode(data[50], KEY, st, 0.0, wall=WALL0, source=SRC).reason is Reason.replay
    # a jump by more than the window resets the bitmap; numbers just below are still tracked
    assert isinstance(decode(data[120], KEY, st, 0.0, wall=WALL0, source=SRC), Received)
    assert decode(data[119], KEY, st, 0.0, wall=WALL0, source=SRC).reason is Reason.out_of_order
    assert decode(data[119], KEY, st, 0.0, wall=WALL0, source=SRC).reason is Reason.replay


def test_a_late_frame_of_another_type_is_still_the_newest_of_its_type():
    rng = np.random.default_rng(1)
    frames = stream(4, rng)  # seq 1 haptic_state, 2 device_status, 3 haptic_state, 4 device_status
    st = make_state()
    order = [1, 3, 4, 2]
    results = [decode(frames[s - 1][2], KEY, st, 0.0, wall=WALL0, source=SRC) for s in order]
    assert [isinstance(r, Received) for r in results] == [True, True, True, False]
    assert results[3].reason is Reason.out_of_order
    assert st.latest("haptic", "device_status").seq == 4
    # but a late device_status (seq 2) before seq 4 arrived would have been accepted:
    st2 = make_state()
    for s in (1, 3, 2, 4):
        assert isinstance(decode(frames[s - 1][2], KEY, st2, 0.0, wall=WALL0, source=SRC), Received)


def test_restarted_sender_rejoins_with_a_new_session_and_old_session_is_replay():
    rng = np.random.default_rng(2)
    old = stream(30, rng, session=100)
    new = stream(5, rng, session=200)
    st = make_state()
    for _, _, d in old:
        decode(d, KEY, st, 0.0, wall=WALL0, source=SRC)
    assert st.latest("haptic", "device_status").session == 100
    # the restarted process starts again at seq 1 — accepted, because its session is newer
    r = decode(new[0][2], KEY, st, 0.1, wall=WALL0, source=SRC)
    assert isinstance(r, Received) and r.session == 200 and r.seq == 1
    status = st.peer_status("haptic", 0.1)
    assert status.restarts == 1 and status.session == 200
    # messages of the old process are gone (not served as if current)
    assert st.latest("haptic", "device_status") is None
    # anything from the old session is now a replay, even numbers never seen before
    for _, _, d in old[-3:]:
        assert decode(d, KEY, st, 0.1, wall=WALL0, source=SRC).reason is Reason.replay
    unseen_old = comms.encode(Frame("haptic", 100, 999, WALL0, old[0][1].message), KEY)
    assert decode(unseen_old, KEY, st, 0.1, wall=WALL0, source=SRC).reason is Reason.replay
    for _, _, d in new[1:]:
        assert isinstance(decode(d, KEY, st, 0.1, wall=WALL0, source=SRC), Received)


@pytest.mark.parametrize("loss", [0.0, 0.5])
def test_peer_loss_is_detected_within_the_watchdog_after_the_sender_stops(loss):
    """The sender streams at 800 Hz for 2 s, then stops. A state thread polling at 100 Hz sees the
    peer alive throughout the stream (no false alarm, even at 50 % loss) and gone at most
    watchdog_s + one poll period (10 ms) after the stop."""
    watchdog = 0.1
    rng = np.random.default_rng(3)
    n = 1600
    frames = stream(n, rng)
    t_stop = n * PERIOD
    inj = FaultInjector(FaultConfig(loss=loss), np.random.default_rng(4))
    st = make_state(watchdog_s=watchdog)
    poll_period = 0.01
    polls = np.arange(poll_period, t_stop + 1.0, poll_period)
    events = sorted([(t, 0, d) for t, _, d in frames] + [(float(t), 1, None) for t in polls], key=lambda e: (e[0], e[1]))
    alive_while_streaming = []
    detected_at = None
    for t, kind, d in events:
        if kind == 0:
            inj.submit(t, d)
            for data in inj.due(t):
                decode(data, KEY, st, t, wall=WALL0 + t, source=SRC)
        else:
            alive = st.peer_alive("haptic", t)
            if watchdog < t < t_stop:
                alive_while_streaming.append(alive)
            if t >= t_stop and not alive and detected_at is None:
                detected_at = t
    assert all(alive_while_streaming)
    assert detected_at is not None
    assert detected_at - t_stop <= watchdog + poll_period + 1e-9
    last = st.peer_status("haptic", t_stop).last_seen
    # (1e-9 s margins: last + watchdog - last is not exactly watchdog in floating point)
    assert st.peer_alive("haptic", last + watchdog - 1e-9) is True
    assert st.peer_alive("haptic", last + watchdog + 1e-9) is False
    assert st.peer_alive("haptic", last + 0.05, timeout=0.04) is False  # per-query override


def test_queries_on_unknown_peers_and_silent_peers():
    st = make_state()
    assert st.peer_alive("haptic", 0.0) is False
    s = st.peer_status("haptic", 0.0)
    assert (s.heard, s.alive, s.session, s.rate_hz) == (False, False, None, 0.0)
    assert st.latest("haptic", "haptic_state") is None
    with pytest.raises(KeyError, match="not an allow-listed peer"):
        st.peer_alive("mallory", 0.0)
    with pytest.raises(KeyError, match="peers: \\['haptic'\\]"):
        st.latest("mallory", "haptic_state")


def test_fault_injector_counts_and_orders():
    inj = FaultInjector(FaultConfig(loss=0.2, duplicate=0.3, reorder=0.3, reorder_delay_s=0.005), np.random.default_rng(9))
    for k in range(5000):
        inj.submit(k * 0.001, k)
    out = inj.due(100.0)
    assert inj.submitted == 5000 and len(out) == inj.delivered == 5000 - inj.dropped + inj.duplicated
    # rates within 4 binomial standard deviations of the configured ones
    assert abs(inj.dropped / 5000 - 0.2) < 4 * np.sqrt(0.2 * 0.8 / 5000)
    kept = 5000 - inj.dropped
    assert abs(inj.duplicated / kept - 0.3) < 4 * np.sqrt(0.3 * 0.7 / kept)
    inversions = sum(1 for a, b in zip(out, out[1:]) if b < a)
    assert inversions > 0  # reordering happened
    assert set(out) <= set(range(5000))


def test_decode_never_applies_a_frame_it_rejects():
    """A rejected frame (of any reason) leaves latest() untouched."""
    rng = np.random.default_rng(6)
    frames = stream(10, rng, types=("haptic_state",))
    st = make_state()
    decode(frames[5][2], KEY, st, 0.0, wall=WALL0, source=SRC)
    before = st.latest("haptic", "haptic_state")
    for _, _, d in frames[:5]:
        assert isinstance(decode(d, KEY, st, 0.0, wall=WALL0, source=SRC), Rejection)
    assert st.latest("haptic", "haptic_state") is before
    bad = comms.encode(frames[9][1], b"\x00" * 32)
    assert decode(bad, KEY, st, 0.0, wall=WALL0, source=SRC).reason is Reason.bad_mac
    assert st.latest("haptic", "haptic_state") is before
