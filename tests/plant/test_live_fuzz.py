"""Bad input at every receiver of the live plant: malformed, truncated, oversized, wrong-typed,
schema-violating, replayed, late, unauthenticated, wrongly signed, unknown-sender and
clock-skewed datagrams (:func:`teleonudge.plant.comms.hostile_packets`) against the receive
path of each live endpoint (central, avatar, haptic, operator) with the live schemas.

Pure core (``decode`` into each endpoint's ReceiverState): zero accepted, every rejection
for one of the reasons the packet allows, counted by reason, and the receiver still takes a
valid frame afterwards. Default: 5,000 packets per receiver; ``slow``: 100,000 per receiver.
Over real sockets (the endpoints' receive threads): 1,500 per endpoint, zero accepted, no
internal errors, valid traffic still accepted."""

from __future__ import annotations

import collections
import socket
import time

import numpy as np
import pytest

from teleonudge.plant import comms
from teleonudge.plant.comms import DeviceType, Frame, Reason, Rejection, decode, encode, hostile_packets, random_message
from teleonudge.plant.live import DEVICE_NAMES, LiveConfig, free_udp_ports, live_schemas, write_topology

SCHEMAS = live_schemas()
KEY = bytes(range(32))
#: what each endpoint's peers send it in a live run
SENDS = {
    "central": ("central_state", "assist_params", "cues", "task_target", "task_status", "console_relay"),
    "avatar": ("avatar_state", "device_status"),
    "haptic": ("haptic_state", "haptic_aux", "device_status"),
    "operator": ("operator_command", "operator_input", "device_status"),
}
TYPES = {"central": DeviceType.central, "avatar": DeviceType.avatar, "haptic": DeviceType.haptic, "operator": DeviceType.operator}



@pytest.fixture(scope="module")
def topology(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz")
    key = comms.write_key_file(d / "k.key")
    topo = write_topology(d / "comms.toml", dict(zip(DEVICE_NAMES, free_udp_ports(4))), key)
    cfg = d / "live.toml"
    cfg.write_text(f'[live]\ncomms = "{topo}"\n')
    return LiveConfig.load(cfg), comms.load_key(key)


def _accepted_frames(name: str, config: LiveConfig, state: comms.ReceiverState, rng: np.random.Generator, wall: float):
    ec = config.endpoint_config(name)
    out = []
    for peer in ec.peers:
        seq = 0
        for msg_type in SENDS[peer.name]:
            for _ in range(3):
                seq += 2  # gaps: unseen numbers inside the replay window make "late" packets possible
                msg = random_message(msg_type, rng, timestamp=wall, device_type=TYPES[peer.name], schemas=SCHEMAS)
                frame = Frame(peer.name, 1000 + DEVICE_NAMES.index(peer.name), seq, wall, msg)
                data = encode(frame, KEY, schemas=SCHEMAS, max_packet_bytes=state.policy.max_packet_bytes)
                r = decode(data, KEY, state, 0.0, wall=wall, source=state.policy.address_of(peer.name))
                assert not isinstance(r, Rejection), r
                out.append((frame, data))
    return out


def _fuzz_receiver(name: str, config: LiveConfig, n: int) -> collections.Counter:
    rng = np.random.default_rng(DEVICE_NAMES.index(name))
    policy = config.endpoint_config(name).policy(SCHEMAS)
    state = comms.ReceiverState(policy)
    wall = time.time()
    accepted = _accepted_frames(name, config, state, rng, wall)
    before = state.accepted
    latest_before = {(p.name, t): state.latest(p.name, t) for p in config.endpoint_config(name).peers for t in SENDS[p.name]}
    counts: collections.Counter = collections.Counter()
    for h in hostile_packets(accepted, KEY, policy, rng, n, wall=wall):
        r = decode(h.data, KEY, state, 1.0, wall=wall, source=h.source)
        assert isinstance(r, Rejection), (h.family, r)
        assert r.reason in h.expected, (h.family, r.reason, r.detail, h.expected)
        counts[r.reason.value] += 1
    assert state.accepted == before  # zero accepted
    for k, v in latest_before.items():
        assert state.latest(*k) is v  # nothing hostile became the latest message of any type
    # counters by reason match what we saw
    c = state.counters()
    for reason, k in counts.items():
        assert c[reason] >= k
    # the receiver still works: a fresh valid frame from a peer is accepted
    peer = config.endpoint_config(name).peers[0]
    msg = random_message(SENDS[peer.name][0], rng, timestamp=wall, device_type=TYPES[peer.name], schemas=SCHEMAS)
    top = max(f.seq for f, _ in accepted if f.sender == peer.name)
    ok = decode(encode(Frame(peer.name, 1000 + DEVICE_NAMES.index(peer.name), top + 10**7, wall, msg), KEY, schemas=SCHEMAS),
                KEY, state, 2.0, wall=wall, source=policy.address_of(peer.name))
    assert not isinstance(ok, Rejection), ok
    return counts


@pytest.mark.parametrize("name", DEVICE_NAMES)
def test_every_live_receiver_refuses_hostile_packets(topology, name):
    config, _ = topology
    counts = _fuzz_receiver(name, config, 5000)
    assert sum(counts.values()) == 5000
    # the families reach deep: authentication, schema and replay checks all fired
    for reason in ("bad_mac", "unauthenticated", "schema_violation", "wrong_type", "replay", "out_of_order", "truncated",
                   "oversized", "malformed", "unknown_peer", "clock_skew"):
        assert counts[reason] > 0, (reason, counts)


@pytest.mark.slow
@pytest.mark.parametrize("name", DEVICE_NAMES)
def test_every_live_receiver_refuses_100k_hostile_packets(topology, name):
    config, _ = topology
    counts = _fuzz_receiver(name, config, 100_000)
    assert sum(counts.values()) == 100_000
    print(name, dict(sorted(counts.items())))


def test_live_endpoints_refuse_hostile_datagrams_over_udp(topology):
    """The endpoints' receive threads on real sockets: hostile datagrams sent from the peers'
    own addresses (the strongest position an attacker on the loopback can take)."""
    config, key = topology
    endpoints = {n: comms.Endpoint(config.endpoint_config(n), key=key, schemas=SCHEMAS, session=1) for n in DEVICE_NAMES}
    try:
        for name, ep in endpoints.items():
            pol = ep._policy  # the endpoint's own policy
            peer = config.endpoint_config(name).peers[0]
            peer_ep = endpoints[peer.name]
            rng = np.random.default_rng(50 + DEVICE_NAMES.index(name))
            wall = time.time()
            # valid traffic from the peer's endpoint, then hostile datagrams from the same socket
            frames = []
            for seq, msg_type in enumerate(SENDS[peer.name], start=1):
                msg = random_message(msg_type, rng, timestamp=wall, device_type=TYPES[peer.name], schemas=SCHEMAS)
                f = Frame(peer.name, 7, seq, wall, msg)
                frames.append((f, encode(f, key, schemas=SCHEMAS)))
            sock = peer_ep._transport  # sending from the peer's bound address
            for _, d in frames:
                sock.send(d, ep.address)
            time.sleep(0.2)
            base = ep.counters()
            assert base["accepted"] >= len(frames)
            sent = 0
            for h in hostile_packets(frames, key, pol, rng, 1500, wall=time.time()):
                if len(h.data) > 65507 or h.family == "spoofed_source":
                    # a spoofed source cannot be spoofed from the peer's own address: there the
                    # frame is genuine (the pure test covers it with explicit sources)
                    continue
                sock.send(h.data, ep.address)
                sent += 1
                if sent % 200 == 0:
                    time.sleep(0.02)  # stay below the socket buffer
            time.sleep(0.5)
            c = ep.counters()
            rejected_now = c["rejected"] - base["rejected"]
            # everything hostile that arrived was refused: the peer has exactly its valid frames
            assert ep.peer_status(peer.name).accepted == len(frames), (name, ep.peer_status(peer.name))
            assert c["accepted"] == base["accepted"]
            assert rejected_now >= 0.95 * sent, (name, rejected_now, sent)  # loopback may drop a few under load
            assert c["internal_errors"] == 0
    finally:
        for ep in endpoints.values():
            ep.close()


_ = Reason


def test_publish_rate_limit_bounds_the_frames_of_a_type(topology):
    """publish(max_rate_hz=...) (comms, used for device_status, haptic_aux and the central's
    10 Hz messages): on the 800 Hz avatar link a status limited to 100 Hz is sent at most once
    per 10 ms less half a tick, while the unlimited type goes every tick. Counted on a raw socket
    at the central controller's address, by message type."""
    config, key = topology
    cc = config.endpoint_config("central")
    policy = cc.policy(SCHEMAS)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind((cc.host, cc.port))
    rx.settimeout(0.2)
    avatar = comms.Endpoint(config.endpoint_config("avatar"), key=key, schemas=SCHEMAS)
    rng = np.random.default_rng(3)
    counts: collections.Counter = collections.Counter()
    try:
        t0 = time.monotonic()
        for _ in range(40):  # ~0.4 s of publishing at 100 Hz, as the state and data threads do
            for mt, rate in (("device_status", 100.0), ("avatar_state", None)):
                m = random_message(mt, rng, timestamp=time.time(), device_type=DeviceType.avatar, schemas=SCHEMAS)
                avatar.publish(m, to=["central"], max_rate_hz=rate)
            time.sleep(0.01)
        avatar.unpublish("device_status")
        avatar.unpublish("avatar_state")
        elapsed = time.monotonic() - t0
        while True:
            try:
                data, src = rx.recvfrom(65536)
            except TimeoutError:
                break
            f = comms.parse(data, key, policy, source=src)
            assert not isinstance(f, Rejection), f
            counts[f.message.msg_type] += 1
    finally:
        avatar.close()
        rx.close()
    bound = elapsed / (0.01 - 0.5 / 800.0) + 2  # the limiter's guarantee (independent of load)
    assert 0 < counts["device_status"] <= bound, (counts, bound)
    assert counts["avatar_state"] > 2 * counts["device_status"], counts  # the unlimited type: every tick
